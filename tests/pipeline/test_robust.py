"""The robust SO(2) estimator (pipeline/so2/robust.py): exact recovery, outliers found, never
worse than the Minimal cycles-algorithm on clean data, rejected edges in the result."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.config import CamnetConfig, SO2Config
from pipeline.geometry.angles import wrap
from pipeline.so2.estimate import estimate_network, estimate_yaws
from pipeline.so2.robust import (
    bonferroni_sigmas,
    cluster_moves,
    descend_wrapped_cost,
    estimate_robust,
    mixture_scale,
    robust_scale,
    tls_cost,
    tls_descent,
    wrapped_cost,
)
from pipeline.so2.step_c import LaplacianSolver
from synth.graphs import make_measurements, square_grid, triangular_lattice

FAST = dict(yaw_std="none")


def _with_outliers(graph, theta, rng, fraction, min_error_rad=0.0, interior=False):
    """Replace a fraction of the edges by uniform angles at least min_error_rad wrong.

    ``interior``: only edges between cameras of degree 4 (on a grid, a wrong edge at a corner
    camera is not identifiable: rejecting either of its two edges fits the data exactly).
    """
    m = graph.num_edges
    deg = np.bincount(np.r_[graph.source, graph.target], minlength=graph.num_cameras)
    pool = np.arange(m)
    if interior:
        pool = pool[(deg[graph.source] == 4) & (deg[graph.target] == 4)]
    idx = rng.choice(pool, size=int(round(fraction * m)), replace=False)
    true = wrap(theta[graph.source[idx]] - theta[graph.target[idx]])
    err = rng.uniform(min_error_rad, np.pi, idx.size) * rng.choice([-1.0, 1.0], idx.size)
    eta = graph.eta_rad.copy()
    eta[idx] = wrap(true + err)
    mask = np.zeros(m, dtype=bool)
    mask[idx] = True
    return dataclasses.replace(graph, eta_rad=eta), mask


def _w_al(theta_hat, theta):
    d = wrap(theta_hat - theta)
    off = np.arctan2(np.sin(d).mean(), np.cos(d).mean())
    return float(np.mean(wrap(d - off) ** 2))


def test_default_method_is_robust():
    assert SO2Config().method == "robust"
    assert CamnetConfig().so2.method == "robust"


@pytest.mark.parametrize("topo", [square_grid(n=6), triangular_lattice(n=5)])
def test_exact_recovery_without_noise(topo):
    rng = np.random.default_rng(11)
    graph, truth = make_measurements(topo, rng=rng, eps_bar=0.0, flip_fraction=0.3)
    est, info = estimate_yaws(graph, SO2Config(method="robust", **FAST))
    np.testing.assert_allclose(wrap(est.yaw_rad - truth.theta_rad), 0.0, atol=1e-9)
    assert not info.rejected.any()
    assert info.rejected_pairs == ()


def test_noise_free_outliers_all_found_and_yaws_exact():
    rng = np.random.default_rng(5)
    graph, truth = make_measurements(square_grid(n=8), rng=rng, eps_bar=0.0)
    bad, mask = _with_outliers(graph, truth.theta_rad, rng, 0.05, min_error_rad=0.5, interior=True)
    est, info = estimate_yaws(bad, SO2Config(method="robust", **FAST))
    np.testing.assert_array_equal(info.rejected, mask)
    np.testing.assert_allclose(wrap(est.yaw_rad - truth.theta_rad), 0.0, atol=1e-7)
    assert len(info.rejected_pairs) == mask.sum()
    assert all("noise sigmas" in why for _, _, why in info.rejected_pairs)
    assert info.path.startswith("outliers")


def test_outliers_found_statistically():
    """10 x 10 grid, pi/8 uniform noise, 10 % of the edges replaced by angles >= 1 rad wrong.

    Measured on these 12 seeds (closure EM scale, cycle votes, residual test, truncated least
    squares at 2.5 sigmas): 61 % of the outliers found, 5.6 inlier edges rejected per draw,
    mean W_al 0.34 (Minimal cycles 1.65; the version without step 5: 57 %, 4.3, 0.33).
    Tolerances: recall >= 45 %, <= 7 false rejects per draw on average, W_al below 1 / 3.5
    of Minimal cycles'. (Still short of issue 12: benchmarks/results/outliers/.)
    """
    found = total = false = 0
    w_r, w_mc = [], []
    for seed in range(12):
        rng = np.random.default_rng([7, seed])
        graph, truth = make_measurements(square_grid(n=10), rng=rng, eps_bar=np.pi / 8)
        bad, mask = _with_outliers(graph, truth.theta_rad, rng, 0.10, min_error_rad=1.0)
        est, info = estimate_yaws(bad, SO2Config(method="robust", **FAST))
        mc, _ = estimate_yaws(bad, SO2Config(method="minimal-cycles", **FAST))
        found += int(np.sum(info.rejected & mask))
        false += int(np.sum(info.rejected & ~mask))
        total += int(mask.sum())
        w_r.append(_w_al(est.yaw_rad, truth.theta_rad))
        w_mc.append(_w_al(mc.yaw_rad, truth.theta_rad))
    assert found / total >= 0.45
    assert false / 12 <= 7.0
    assert np.mean(w_r) < np.mean(w_mc) / 3.5
    assert np.mean(w_r) > 0.0  # noise is present: a zero would mean truth compared to itself


def test_clean_data_returns_the_minimal_cycles_estimate():
    """pi/8 uniform noise, no outliers: the closure test passes and the estimate is the
    Minimal cycles-algorithm's, bit for bit (the clean path runs the same computation)."""
    paths = []
    for seed in range(8):
        rng = np.random.default_rng([3, seed])
        graph, _ = make_measurements(square_grid(n=8), rng=rng, eps_bar=np.pi / 8)
        est, info = estimate_yaws(graph, SO2Config(method="robust", **FAST))
        mc, _ = estimate_yaws(graph, SO2Config(method="minimal-cycles", **FAST))
        paths.append(info.path)
        if info.path == "clean":
            np.testing.assert_array_equal(est.yaw_rad, mc.yaw_rad)
            np.testing.assert_array_equal(est.k, mc.k)
        assert not info.rejected.any()
    # Bonferroni at alpha = 1 %: a false alarm in about 1 % of clean draws.
    assert paths.count("clean") >= 7


def test_descent_never_raises_the_wrapped_cost():
    rng = np.random.default_rng(2)
    graph, _ = make_measurements(square_grid(n=6), rng=rng, eps_bar=np.pi / 3)
    solver = LaplacianSolver(graph, SO2Config())
    theta0 = rng.uniform(-np.pi, np.pi, graph.num_cameras)
    theta0[graph.anchor] = 0.0
    v0 = wrapped_cost(graph, theta0, graph.weight)
    theta, _, v, it = descend_wrapped_cost(graph, theta0, solver, 50)
    assert v < v0 and it >= 1
    assert v == pytest.approx(wrapped_cost(graph, theta, graph.weight))


def test_mixture_scale_is_robust_to_uniform_closures():
    # 3000 clean N(0, 0.2^2) closures and 1500 uniform ones (a third bad): EM recovers s to
    # 3 % (its relative standard error here is ~1.5 %) and the clean share to 0.03, where
    # the lower-quartile scale is biased up by more than 15 % (measured 0.235).
    rng = np.random.default_rng(1)
    c = np.r_[rng.normal(0.0, 0.2, 3000), rng.uniform(-np.pi, np.pi, 1500)]
    b = np.ones(c.size)
    s, share = mixture_scale(c, b)
    assert s == pytest.approx(0.2, rel=0.03)
    assert share == pytest.approx(2 / 3, abs=0.03)
    assert robust_scale(c, quantile=0.25) > 0.2 * 1.15
    # Spreads: clean closures of 4-edge cycles have sigma 2 s; s is per weight-1 edge.
    c4 = np.r_[rng.normal(0.0, 0.4, 3000), rng.uniform(-np.pi, np.pi, 1500)]
    s4, _ = mixture_scale(c4, 2.0 * b)
    assert s4 == pytest.approx(0.2, rel=0.03)


def test_bonferroni_threshold():
    from scipy.stats import norm

    t = bonferroni_sigmas(1000, 0.01, 3.0)
    assert 2 * norm.sf(t) * 1000 == pytest.approx(0.01, rel=1e-9)
    assert bonferroni_sigmas(3, 0.01, 4.0) == 4.0


def test_robust_scale_matches_normal_sigma():
    # 20000 normal draws: the MAD and lower-quartile scales are within 3 % of sigma (their
    # relative standard errors are ~1.1 % and ~1.6 % at this size).
    u = np.random.default_rng(0).standard_normal(20000) * 0.3
    assert robust_scale(u) == pytest.approx(0.3, rel=0.03)
    assert robust_scale(u, quantile=0.25) == pytest.approx(0.3, rel=0.03)


def test_rejected_edges_reach_the_result():
    from pipeline.io.result_builder import build_result

    rng = np.random.default_rng(5)
    graph, truth = make_measurements(square_grid(n=5), rng=rng, eps_bar=0.0)
    bad, mask = _with_outliers(graph, truth.theta_rad, rng, 0.1, min_error_rad=1.0, interior=True)
    net = estimate_network(bad, SO2Config(**FAST))
    result = build_result(bad, net, CamnetConfig())
    assert result.method == "robust"
    assert {d.stage for d in result.dropped_edges} == {"so2"}
    assert len(result.edges) == bad.num_edges - len(result.dropped_edges)
    got = {(d.source, d.target) for d in result.dropped_edges}
    ids = bad.camera_ids
    want = {(ids[s], ids[t]) for s, t in zip(bad.source[mask], bad.target[mask], strict=True)}
    # Plumbing: exactly the estimator's rejections are reported, with their ids.
    assert got == {(a, b) for info in net.infos for a, b, _ in info.rejected_pairs}
    assert len(got & want) >= 1


def test_estimate_robust_direct_call_matches_dispatch():
    rng = np.random.default_rng(9)
    graph, _ = make_measurements(square_grid(n=4), rng=rng, eps_bar=np.pi / 8)
    a, _ = estimate_robust(graph, SO2Config(method="robust", **FAST))
    b, _ = estimate_yaws(graph, SO2Config(method="robust", **FAST))
    np.testing.assert_array_equal(a.yaw_rad, b.yaw_rad)


@pytest.mark.parametrize("gnc", [False, True])
def test_tls_descent_noise_free_recovers_the_truth_and_its_inliers(gnc):
    # Noise-free 8 x 8 grid, 10 % interior outliers >= 0.5 rad wrong, started 0.3 rad off
    # per camera: the truncated least squares (scale 0.05 rad, c = 2.5: 0.125 rad) lands on
    # the truth exactly and keeps exactly the inliers; its cost is then 2.5^2 per outlier.
    # GNC from 8 sigmas (0.4 rad, levels 8, 5.7, 4.1, 2.9, 2.5). (From pi / s, where every
    # edge is in, this draw ends in another basin: the first level is the descent of V with
    # the outliers in; the estimator keeps GNC as one start among others for that reason.)
    rng = np.random.default_rng(4)
    graph, truth = make_measurements(square_grid(n=8), rng=rng, eps_bar=0.0)
    bad, mask = _with_outliers(graph, truth.theta_rad, rng, 0.1, min_error_rad=0.5, interior=True)
    theta0 = truth.theta_rad + rng.uniform(-0.3, 0.3, bad.num_cameras)
    cfg = SO2Config(**FAST)
    c_start = 8.0 if gnc else None
    theta, keep, cost, solves = tls_descent(bad, theta0, 0.05, 2.5, cfg, c_start)
    np.testing.assert_allclose(wrap(theta - truth.theta_rad), 0.0, atol=1e-9)
    np.testing.assert_array_equal(keep, ~mask)
    assert cost == pytest.approx(2.5**2 * mask.sum(), rel=1e-9)
    assert cost == pytest.approx(tls_cost(bad, theta, 0.05, 2.5))
    assert cost < tls_cost(bad, theta0, 0.05, 2.5)
    assert solves >= (5 if gnc else 1)


def test_cluster_moves_rotate_a_cut_off_block_back():
    # Noise-free 6 x 6 grid; the 3 x 3 corner block away from the anchor rotated by 2 rad: its
    # 6 crossing edges are 2 rad off (outside c), so the block is its own inlier cluster, and
    # the rotation that makes a crossing edge exact makes all six exact.
    rng = np.random.default_rng(8)
    graph, truth = make_measurements(square_grid(n=6), rng=rng, eps_bar=0.0)
    ij = np.arange(36)
    block = (ij // 6 >= 3) & (ij % 6 >= 3)
    assert not block[graph.anchor]
    theta0 = truth.theta_rad + 2.0 * block
    theta, moved = cluster_moves(graph, theta0, 0.05, 2.5)
    assert moved == 1
    np.testing.assert_allclose(wrap(theta - truth.theta_rad), 0.0, atol=1e-12)
    # Nothing to move at the truth.
    again, moved = cluster_moves(graph, truth.theta_rad, 0.05, 2.5)
    assert moved == 0
    np.testing.assert_array_equal(again, truth.theta_rad - truth.theta_rad[graph.anchor])


def test_outlier_path_rejections_carry_the_tls_threshold():
    rng = np.random.default_rng(21)
    graph, truth = make_measurements(square_grid(n=8), rng=rng, eps_bar=np.pi / 8)
    bad, mask = _with_outliers(graph, truth.theta_rad, rng, 0.1, min_error_rad=1.5, interior=True)
    est, info = estimate_yaws(bad, SO2Config(method="robust", **FAST))
    assert info.path.startswith("outliers")
    assert info.rejected.sum() == len(info.rejected_pairs) >= 1
    assert all("so2.robust_tls_sigmas" in why for _, _, why in info.rejected_pairs)
    # Every rejected edge is beyond the threshold it names; every kept one within it (edges
    # kept only to connect the graph aside: none here, the outliers are interior).
    u = np.abs(est.residual_rad) * np.sqrt(bad.weight) / info.scale_rad
    assert np.all(u[info.rejected] > 2.5) and np.all(u[~info.rejected] <= 2.5 + 1e-9)


def test_certificate_of_the_outlier_path_holds():
    # pi/8 noise, 10 % interior outliers >= 1.5 rad wrong, 8 x 8 grid: on the edges the robust
    # estimate keeps, its K agrees with the rounding of every certified cycle (no "wrong_k").
    # The guarantee itself assumes |eps_e| <= 3 sigma_e on the kept edges: here outliers that
    # step 5 keeps break it (kept-outlier counts 2-11 on these seeds; the closure scale is off
    # by 0.55-1.75x at 49 cycles, 40-55 % of them bad), so it is not asserted.
    from pipeline.so2.certificate import certify_k_class

    for seed in range(6):
        rng = np.random.default_rng([13, seed])
        graph, truth = make_measurements(square_grid(n=8), rng=rng, eps_bar=np.pi / 8)
        bad, _ = _with_outliers(graph, truth.theta_rad, rng, 0.1, min_error_rad=1.5, interior=True)
        est, info = estimate_yaws(bad, SO2Config(method="robust", **FAST))
        sigma = info.scale_rad / np.sqrt(bad.weight)
        cert = certify_k_class(bad, est.k, sigma, used=~info.rejected, noise_sigmas=3.0)
        assert cert.num_wrong_k == 0
        # Edges were rejected, so it is at best conditional on the kept ones.
        assert not cert.guaranteed and cert.status in ("conditional", "not_guaranteed")
        assert cert.num_cycles == int((~info.rejected).sum()) - bad.num_cameras + 1


def test_low_clean_share_leaves_the_clean_path():
    # 8 x 8 grid, pi/8, 11 interior outliers >= 1.5 rad: EM on the 49 closures fits s = 0.40
    # (true 0.227) with a clean share of 0.60, and at that s no closure is bad and no residual
    # large. The share sends it down the outlier path (measured W_al 0.23; the clean path
    # returned the Minimal cycles estimate, 0.84).
    rng = np.random.default_rng([13, 1])
    graph, truth = make_measurements(square_grid(n=8), rng=rng, eps_bar=np.pi / 8)
    bad, mask = _with_outliers(graph, truth.theta_rad, rng, 0.1, min_error_rad=1.5, interior=True)
    est, info = estimate_yaws(bad, SO2Config(method="robust", **FAST))
    mc, _ = estimate_yaws(bad, SO2Config(method="minimal-cycles", **FAST))
    assert info.cycles_bad == 0 and info.path.startswith("outliers")
    assert _w_al(est.yaw_rad, truth.theta_rad) < 0.5 * _w_al(mc.yaw_rad, truth.theta_rad)
    # With the share test off (0 < share always) the clean path is taken.
    off = SO2Config(method="robust", robust_clean_share=1e-9, **FAST)
    _, info_off = estimate_yaws(bad, off)
    assert info_off.path == "clean"
