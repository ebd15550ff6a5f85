"""The K-class certificate (pipeline/so2/certificate.py; paper Sec. 5.2, Remark 5.1)."""

from __future__ import annotations

import numpy as np

from pipeline.config import SO2Config
from pipeline.geometry.angles import wrap
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.so2.certificate import certify_k_class
from pipeline.so2.estimate import estimate_yaws
from pipeline.so2.metrics import k_class_equal
from synth.graphs import make_measurements, ring, square_grid


def test_small_noise_is_guaranteed():
    rng = np.random.default_rng(1)
    graph, truth = make_measurements(square_grid(n=6), rng=rng, eps_bar=np.pi / 16)
    est, _ = estimate_yaws(graph, SO2Config(method="minimal-cycles", yaw_std="none"))
    sigma = np.full(graph.num_edges, truth.sigma_rad)
    cert = certify_k_class(graph, est.k, sigma, noise_sigmas=np.sqrt(3.0))
    assert cert.guaranteed, cert.reason
    assert cert.num_cycles == graph.num_edges - graph.num_cameras + 1
    # Four edges of bound pi/16 each: the margin is at least 2 pi - 2 (pi / 4).
    assert cert.min_margin_rad >= 2 * np.pi - np.pi / 2 - 1e-12


def test_cycle_whose_noise_sum_nears_pi_is_ambiguous_and_named():
    """A 10-ring whose noise sums to 0.95 pi, sigmas giving a bound of 1.1 pi: the closure is
    0.95 pi, 2 pi - 0.95 pi = 1.05 pi < 1.1 pi: its lift could be off by one."""
    n = 10
    topo = ring(n=n)
    theta = np.linspace(0.0, 3.0, n)
    eps = np.full(n, 0.95 * np.pi / n)
    s, t = topo.source.astype(np.int32), topo.target.astype(np.int32)
    ids = tuple(f"c{i}" for i in range(n))
    graph = MeasurementGraph(ids, s, t, wrap(theta[s] - theta[t] + eps), np.ones(n))
    est, _ = estimate_yaws(graph, SO2Config(method="minimal-cycles", yaw_std="none"))
    sigma = np.full(n, 1.1 * np.pi / n / 3.0)
    cert = certify_k_class(graph, est.k, sigma, noise_sigmas=3.0)
    assert not cert.guaranteed
    assert cert.num_ambiguous == 1
    assert cert.cycles[0].status == "ambiguous"
    assert set(cert.cycles[0].cameras) == set(ids)
    assert "c0" in cert.reason and "ambiguous" in cert.reason
    # The same data with bounds summing to 1.0 pi (>= 0.95 pi, < 1.05 pi) is certified.
    ok = certify_k_class(graph, est.k, np.full(n, np.pi / n / 3.0), noise_sigmas=3.0)
    assert ok.guaranteed, ok.reason


def test_outlier_edge_is_inconsistent():
    rng = np.random.default_rng(4)
    graph, _ = make_measurements(square_grid(n=4), rng=rng, eps_bar=0.01)
    eta = graph.eta_rad.copy()
    eta[5] = wrap(eta[5] + 2.0)
    bad = MeasurementGraph(graph.camera_ids, graph.source, graph.target, eta, graph.weight)
    est, _ = estimate_yaws(bad, SO2Config(method="minimal-cycles", yaw_std="none"))
    cert = certify_k_class(bad, est.k, np.full(bad.num_edges, 0.01), noise_sigmas=3.0)
    assert not cert.guaranteed and cert.num_inconsistent >= 1
    # Leaving the edge out certifies the cycles of the rest, conditionally: an edge was
    # rejected, so the certificate holds only if no kept edge is an outlier too.
    used = np.ones(bad.num_edges, dtype=bool)
    used[5] = False
    cert2 = certify_k_class(bad, est.k, np.full(bad.num_edges, 0.01), used=used)
    assert cert2.num_ambiguous == cert2.num_inconsistent == cert2.num_wrong_k == 0
    assert cert2.status == "conditional" and not cert2.guaranteed, cert2.reason
    assert cert2.num_rejected == 1 and "1 edge(s) were rejected" in cert2.assumption


def test_guaranteed_is_never_wrong_under_its_assumption():
    """pi/3 uniform noise with the exact bound (n sigma = eps_bar): whenever the certificate
    holds, the Minimal cycles K is in the true class. Measured: 40 draws on 5 x 5 grids,
    some certified and some not (asserted, so that both branches are exercised)."""
    n_cert = n_fail = 0
    for seed in range(40):
        rng = np.random.default_rng([12, seed])
        graph, truth = make_measurements(square_grid(n=5), rng=rng, eps_bar=np.pi / 3)
        est, info = estimate_yaws(graph, SO2Config(method="minimal-cycles", yaw_std="none"))
        sigma = np.full(graph.num_edges, truth.sigma_rad)
        cert = certify_k_class(graph, est.k, sigma, noise_sigmas=np.sqrt(3.0))
        if cert.guaranteed:
            n_cert += 1
            assert k_class_equal(graph, info.k_hat, truth.k_bar)
        else:
            n_fail += 1
    assert n_cert > 0 and n_fail > 0


def test_tree_needs_no_certificate():
    g = MeasurementGraph(tuple("abc"), np.array([0, 1]), np.array([1, 2]), np.zeros(2), np.ones(2))
    cert = certify_k_class(g, np.zeros(2, int), np.full(2, 0.1))
    assert cert.guaranteed and cert.num_cycles == 0


# --- the certificate as result.json gives it (pipeline.io.result_builder.certificates) ------


def _benchmark_draw(topology, p, trial):
    """One draw of ``camnet bench outliers`` at pi/8 (benchmarks/outliers.py, seed 0)."""
    from benchmarks import _common
    from benchmarks.outliers import NOISES, TOPOLOGIES, draw_problem

    rng = _common.trial_rng(
        0, TOPOLOGIES[topology], int(round(NOISES["pi8"] * 1e6)), int(round(p * 1000)), trial
    )
    return draw_problem(topology, 10, NOISES["pi8"], p, rng)


def _pipeline_certificate(graph):
    """The robust default's estimate and its component-0 certificate, as ``camnet estimate``."""
    import dataclasses

    from pipeline.config import CamnetConfig
    from pipeline.io.result_builder import certificates
    from pipeline.so2.estimate import estimate_network

    cfg = CamnetConfig()
    cfg = dataclasses.replace(cfg, so2=dataclasses.replace(cfg.so2, yaw_std="none"))
    est = estimate_network(graph, cfg.so2)
    info = est.infos[0]
    rejected = info.rejected if getattr(info, "rejected", None) is not None else None
    rejected = np.zeros(graph.num_edges, bool) if rejected is None else rejected
    vf = np.array([np.nan if info.variance_factor is None else info.variance_factor])
    return est, info, rejected, certificates(graph, est, cfg, est.k, rejected, vf)[0]


def test_guaranteed_but_wrong_outlier_draw_is_now_conditional():
    """``camnet bench outliers`` draw (grid, pi/8, p = 0.2, trial 3): the robust estimate is
    wrong (W_al 0.62), with 17 outliers among the kept edges that it fits, and the closure
    scale 0.64x the true sigma. The previous certificate (sigmas from the kept edges' variance
    factor, every cycle of the kept edges checked) said "guaranteed"; now it is
    "conditional", names the rejected edges, and states the assumption that failed."""
    from benchmarks.outliers import w_aligned

    graph, theta, mask = _benchmark_draw("grid", 0.2, 3)
    est, info, rejected, cert = _pipeline_certificate(graph)
    assert w_aligned(est.yaw_rad, theta)[1] > 0.5
    kept_outliers = int(np.sum(mask & ~rejected))
    assert kept_outliers >= 10 and rejected.sum() > 0
    true_sigma = np.pi / 8 / np.sqrt(3.0)
    assert info.scale_rad < 0.7 * true_sigma
    # The previous bound: every basis cycle of the kept edges certified (its "guaranteed").
    old = certify_k_class(
        graph, est.k, np.sqrt(info.variance_factor / graph.weight), used=~rejected
    )
    assert old.num_ambiguous == old.num_inconsistent == old.num_wrong_k == 0
    # Now: not guaranteed; the reason and the assumption say on what it rests.
    assert not cert["guaranteed"] and cert["status"] == "conditional"
    n_rej = int(rejected.sum())
    assert f"{n_rej} edge(s) were rejected" in cert["reason"]
    assert cert["num_rejected"] == n_rej
    assert f"each of the {graph.num_edges - n_rej} kept edges" in cert["assumption"]
    assert "upper confidence limit" in cert["assumption"]
    # The assumption is what failed: kept outliers far beyond 3 sigma of the truth.
    eps = wrap(graph.eta_rad - theta[graph.source] + theta[graph.target])
    assert np.sum(~rejected & (np.abs(eps) > 3 * true_sigma)) >= 5


def test_clean_benchmark_lattices_are_guaranteed():
    """``camnet bench outliers`` clean draws (pi/8, p = 0) on the grid and the triangular
    lattice: the upper-confidence bound leaves every one guaranteed (measured: 20 of 20 each;
    the random geometric graphs' long cycles are not, with or without the confidence limit:
    4-5 of 20)."""
    for topology in ("grid", "triangular"):
        for trial in range(4):
            graph, _, _ = _benchmark_draw(topology, 0.0, trial)
            _, info, rejected, cert = _pipeline_certificate(graph)
            assert info.path == "clean" and not rejected.any()
            assert cert["guaranteed"] and cert["status"] == "guaranteed", cert["reason"]
            assert "upper confidence limit" in cert["assumption"]


def test_upper_confidence_bound_against_chi_square():
    """``noise_sigma_bound``: the 0.99 upper limit covers the true variance factor in about
    99 % of normal samples (400 samples of 81 values: 4 misses expected, at most 10 allowed,
    P = 0.997 under the binomial; measured 4). A bound without the limit misses half."""
    from pipeline.so2.certificate import noise_sigma_bound

    rng = np.random.default_rng(5)
    misses = 0
    for _ in range(400):
        f_hat = float(np.mean(rng.normal(0.0, 0.3, 81) ** 2))
        sigma, _ = noise_sigma_bound(np.ones(1), exact=False, variance_factor=f_hat, dof=81)
        misses += sigma[0] < 0.3
    assert misses <= 10
    # Exact weights: sigma = 1 / sqrt(w); nothing estimated: NaN.
    sigma, why = noise_sigma_bound(np.array([4.0]), exact=True)
    assert sigma[0] == 0.5 and "inverse-variance" in why
    sigma, _ = noise_sigma_bound(np.ones(1), exact=False, variance_factor=None, dof=0)
    assert np.isnan(sigma[0])
