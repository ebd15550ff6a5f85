"""Baselines: FL (Piovan et al., paper Sec. 8) and Singer's spectral synchronisation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from pipeline.config import SO2Config
from pipeline.errors import ConfigError
from pipeline.geometry.angles import wrap
from pipeline.graph.cycles import minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import bfs_tree
from pipeline.so2.estimate import estimate_yaws
from pipeline.so2.fl import estimate_fl, fl_kappa
from pipeline.so2.spectral import (
    _lobpcg_largest,
    _lobpcg_single,
    estimate_spectral,
    hermitian_measurement_matrix,
    leading_eigenpair,
)
from synth.graphs import (
    complete_graph,
    make_measurements,
    random_geometric,
    ring,
    square_grid,
)
from tests.pipeline.graph_families import FAMILIES

FAST = dict(yaw_std="none")


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_noise_free_recovery(rng, family):
    graph, truth = make_measurements(
        FAMILIES[family](rng), rng=rng, eps_bar=0.0, flip_fraction=0.5, anchor=2
    )
    for cycles in ("minimal", "fundamental"):
        est, info = estimate_fl(graph, SO2Config(method="fl", fl_cycles=cycles, **FAST))
        assert np.abs(wrap(est.yaw_rad - truth.theta_rad)).max() < 1e-9
        assert info.converged and (est.k == truth.k_bar).all()
    for solver, gauge in (
        ("dense", "none"),
        ("lobpcg", "none"),
        ("lobpcg", "minimal-cycles"),
        ("scipy-lobpcg", "none"),
    ):
        cfg = SO2Config(method="spectral", spectral_solver=solver, spectral_gauge=gauge, **FAST)
        est, info = estimate_spectral(graph, cfg)
        assert np.abs(wrap(est.yaw_rad - truth.theta_rad)).max() < 1e-7, solver
        assert est.yaw_rad[2] == 0.0 and info.converged


def test_dispatch_through_estimate_yaws(rng):
    graph, truth = make_measurements(square_grid(n=5), rng=rng, eps_bar=0.0)
    for method in ("fl", "spectral"):
        est, info = estimate_yaws(graph, SO2Config(method=method, **FAST))
        assert info.method == est.method == method
        assert np.abs(wrap(est.yaw_rad - truth.theta_rad)).max() < 1e-7


def test_fl_kappa_single_cycle():
    # One 3-cycle: R R^T = [[3]], kappa = 1/3; on a ring FL closes the cycle in one step and
    # spreads the misclosure evenly, which is the least-squares answer (Algorithm 2).
    g = MeasurementGraph(
        tuple("abc"),
        np.array([0, 1, 2], np.int32),
        np.array([1, 2, 0], np.int32),
        np.array([0.5, 0.4, -0.6]),
        np.ones(3),
    )
    basis = minimal_cycles(g, bfs_tree(g))
    kappa, lam = fl_kappa(basis.R)
    assert lam == pytest.approx(3.0) and kappa == pytest.approx(1 / 3)
    est, info = estimate_fl(g, SO2Config(method="fl", **FAST))
    ref, _ = estimate_yaws(g, SO2Config(**FAST))
    assert info.iterations == 1
    assert np.abs(wrap(est.yaw_rad - ref.yaw_rad)).max() < 1e-12
    # Hand-worked: the cycle sum 0.3 is shared, each edge gets -0.1: theta_b = -(0.5 - 0.1).
    assert est.yaw_rad.tolist() == pytest.approx([0.0, -0.4, -0.7])


def test_fl_on_ring_equals_least_squares(rng):
    graph, _ = make_measurements(ring(n=15), rng=rng, eps_bar=np.pi / 6, flip_fraction=0.5)
    est, info = estimate_fl(graph, SO2Config(method="fl", **FAST))
    ref, _ = estimate_yaws(graph, SO2Config(**FAST))
    assert info.iterations == 1
    assert np.abs(wrap(est.yaw_rad - ref.yaw_rad)).max() < 1e-12


def test_fl_noisy_grid_fixed_point_is_unweighted_least_squares(rng):
    graph, truth = make_measurements(square_grid(n=8), rng=rng, eps_bar=np.pi / 8)
    est, info = estimate_fl(graph, SO2Config(method="fl", **FAST))
    ref, _ = estimate_yaws(graph, SO2Config(**FAST))
    assert info.converged and 10 < info.iterations < 20000
    assert info.solver_residual <= 1e-12
    # All cycle sums closed: the output is consistent along every cycle of the basis.
    basis = minimal_cycles(graph, bfs_tree(graph))
    s, t = graph.source, graph.target
    psi = wrap(est.yaw_rad[s] - est.yaw_rad[t])
    assert np.abs(wrap(basis.R @ psi)).max() < 1e-9
    # Once the wrap settles, psi <- psi - kappa R^T (R psi - 2 pi k) converges to the
    # orthogonal projection of eta onto the consistent set: the unweighted least squares of
    # step C in the same K class (why Fig. 8's FL on minimal cycles overlaps Algorithm 2).
    assert np.abs(wrap(est.yaw_rad - ref.yaw_rad)).max() < 1e-8
    # FL ignores weights; the weighted least squares then differs.
    wg = MeasurementGraph(
        graph.camera_ids, s, t, graph.eta_rad, rng.uniform(0.2, 5.0, graph.num_edges)
    )
    est_w, _ = estimate_fl(wg, SO2Config(method="fl", **FAST))
    ref_w, _ = estimate_yaws(wg, SO2Config(**FAST))
    assert np.abs(wrap(est_w.yaw_rad - est.yaw_rad)).max() < 1e-8
    assert 1e-3 < np.abs(wrap(est_w.yaw_rad - ref_w.yaw_rad)).max() < 0.5


def test_fl_not_converged_and_bad_kappa(rng):
    graph, _ = make_measurements(square_grid(n=8), rng=rng, eps_bar=np.pi / 8)
    _, info = estimate_fl(graph, SO2Config(method="fl", fl_max_iterations=3, **FAST))
    assert not info.converged and info.iterations == 3 and info.solver_residual > 1e-6
    with pytest.raises(ConfigError, match=r"so2.fl_kappa = -1.0 is out of range: .* \(0, inf\)"):
        estimate_fl(graph, SO2Config(method="fl", fl_kappa=-1.0))
    with pytest.raises(ConfigError, match="so2.fl_cycles: 'short' is not one of"):
        estimate_fl(graph, SO2Config(method="fl", fl_cycles="short"))


def test_hermitian_matrix_convention():
    # eta_e ~ theta_s - theta_t, so H z = deg z for z = exp(i theta) when noise-free.
    theta = np.array([0.0, 1.0, -2.5, 2.0])
    s = np.array([0, 1, 2, 0], np.int32)
    t = np.array([1, 2, 3, 2], np.int32)
    g = MeasurementGraph(tuple("abcd"), s, t, wrap(theta[s] - theta[t]), np.array([1.0, 2, 3, 4]))
    H = hermitian_measurement_matrix(g)
    assert np.allclose(H.toarray(), H.toarray().conj().T)
    assert H[0, 1] == pytest.approx(np.exp(1j * (0.0 - 1.0)))
    z = np.exp(1j * theta)
    deg = np.array([5.0, 3.0, 9.0, 3.0])
    assert np.allclose(H @ z, deg * z)
    gauge = np.array([0.3, -0.2, 1.0, 0.0])
    Hg = hermitian_measurement_matrix(g, gauge).toarray()
    E = np.diag(np.exp(1j * gauge))
    assert np.allclose(Hg, E.conj().T @ H.toarray() @ E)


def test_spectral_normalisation_matters():
    # A dense cluster (K_25) with a 20-camera tail: the Perron vector of H decays along the
    # tail like 24^-k (entries down to 1e-28), so with Singer's H as is the sparse solver
    # leaves the tail's phases at rounding noise; the degree-normalised matrix is recovered
    # (Deviation note in estimate_spectral). LAPACK's MRRR (the dense path) resolves even
    # the raw tail to full relative accuracy here.
    k = complete_graph(n=25)
    tail = np.arange(25, 45)
    s = np.concatenate([k.source, [24], tail[:-1]]).astype(np.int32)
    t = np.concatenate([k.target, [25], tail[1:]]).astype(np.int32)
    rng = np.random.default_rng(3)
    theta = rng.uniform(-np.pi, np.pi, 45)
    theta[0] = 0.0
    g = MeasurementGraph(
        tuple(map(str, range(45))), s, t, wrap(theta[s] - theta[t]), np.ones(s.size)
    )
    for solver in ("dense", "lobpcg"):
        cfg = SO2Config(method="spectral", spectral_solver=solver, **FAST)
        norm, info = estimate_spectral(g, cfg)
        raw, info_raw = estimate_spectral(g, dataclasses.replace(cfg, spectral_normalized=False))
        assert info.converged and info_raw.converged
        assert np.abs(wrap(norm.yaw_rad - theta)).max() < 1e-9
        err_raw = np.abs(wrap(raw.yaw_rad - theta)).max()
        assert err_raw < 1e-9 if solver == "dense" else err_raw > 1e-3


def test_lobpcg_largest_against_eigh(rng):
    # A random sparse Hermitian matrix with complex entries: the k largest eigenpairs.
    n = 300
    a = sp.random(n, n, density=0.03, random_state=np.random.default_rng(5))
    phase = sp.random(n, n, density=0.03, random_state=np.random.default_rng(5))
    a = a.multiply(np.exp(1j * 2 * np.pi * phase.toarray()))
    A = sp.csr_matrix(a + a.conj().T)
    vals, vecs = np.linalg.eigh(A.toarray())
    for k in (1, 3):
        X = rng.standard_normal((n, k)) + 1j * rng.standard_normal((n, k))
        theta, V, it, rel = _lobpcg_largest(A, X, lambda R: R, 1e-12, 2000)
        assert rel <= 1e-12 and 5 < it < 2000
        assert np.allclose(theta, vals[::-1][:k], atol=1e-10)
        assert abs(np.vdot(vecs[:, -1], V[:, 0])) == pytest.approx(1.0, abs=1e-12)
        assert np.allclose(V.conj().T @ V, np.eye(k), atol=1e-12)
    # The single-vector form (Gram matrices, compiled loops): the same pair.
    x = rng.standard_normal((n, 1)) + 1j * rng.standard_normal((n, 1))
    x_in = x.copy()
    theta, V, it, rel = _lobpcg_single(A, x, lambda R: R, 1e-12, 2000)
    assert np.array_equal(x, x_in)  # the start is not overwritten
    assert rel <= 1e-12 and 5 < it < 2000 and theta[0] == pytest.approx(vals[-1], abs=1e-10)
    assert abs(np.vdot(vecs[:, -1], V[:, 0])) == pytest.approx(1.0, abs=1e-12)
    # Iterating past convergence (tol below the rounding floor) must not lose the vector.
    for solve in (_lobpcg_largest, _lobpcg_single):
        theta, V, it, rel = solve(A, x, lambda R: R, 1e-30, 150)
        assert it == 150 and rel < 1e-13 and theta[0] == pytest.approx(vals[-1], abs=1e-12)


def test_spectral_sparse_equals_dense_above_dense_threshold(rng):
    # "auto" with spectral_dense_max_cameras = 100: these graphs take the sparse path.
    # At the default spectral_tol 1e-13 the yaws equal the dense eigenvector's to 1e-7 rad
    # (these vectors are not localised: every entry is far above the rounding level).
    for topo in (square_grid(n=22), random_geometric(n=450, rng=rng)):
        graph, truth = make_measurements(topo, rng=rng, eps_bar=np.pi / 8, flip_fraction=0.5)
        dense_cfg = SO2Config(method="spectral", spectral_solver="dense", **FAST)
        sparse_cfg = SO2Config(method="spectral", spectral_dense_max_cameras=100, **FAST)
        dense, info_d = estimate_spectral(graph, dense_cfg)
        lob, info = estimate_spectral(graph, sparse_cfg)
        assert info_d.solver == "spectral-dense" and info.solver == "spectral-lobpcg"
        assert info.converged and 5 < info.iterations < 1000
        assert 0 < info.solver_residual <= 1e-13
        assert np.abs(wrap(dense.yaw_rad - lob.yaw_rad)).max() < 1e-7
        e_d = leading_eigenpair(graph, dense_cfg)
        e_s = leading_eigenpair(graph, sparse_cfg)
        assert e_s.eigenvalue == pytest.approx(e_d.eigenvalue, abs=1e-12)
        assert abs(np.vdot(e_d.vector, e_s.vector)) == pytest.approx(1.0, abs=1e-12)
        w_d = np.mean(wrap(dense.yaw_rad - truth.theta_rad) ** 2)
        w_s = np.mean(wrap(lob.yaw_rad - truth.theta_rad) ** 2)
        assert w_s == pytest.approx(w_d, rel=1e-6)
        # A loose tolerance stops early: a different vector (the sparse W is then wrong).
        loose, info_l = estimate_spectral(
            graph, SO2Config(method="spectral", spectral_solver="lobpcg", spectral_tol=1e-2)
        )
        assert info_l.converged and info_l.iterations < info.iterations
        assert np.abs(wrap(dense.yaw_rad - loose.yaw_rad)).max() > 1e-4


def test_spectral_gauge_is_the_same_eigenproblem(rng):
    # E^* M E with E = diag(exp(i g)): the same eigenvalue, and the vector mapped back
    # is the same one; only the iterations change.
    graph, _ = make_measurements(square_grid(n=25), rng=rng, eps_bar=np.pi / 8)
    base = SO2Config(method="spectral", spectral_solver="lobpcg", **FAST)
    e0 = leading_eigenpair(graph, base)
    e1 = leading_eigenpair(
        graph, SO2Config(**{**base.__dict__, "spectral_gauge": "minimal-cycles"})
    )
    assert (e0.gauge, e1.gauge) == ("none", "minimal-cycles")
    assert e1.eigenvalue == pytest.approx(e0.eigenvalue, abs=1e-12)
    assert abs(np.vdot(e0.vector, e1.vector)) == pytest.approx(1.0, abs=1e-12)
    assert e0.converged and e1.converged and e1.iterations < e0.iterations


def test_spectral_noise_free_large_graph_sparse(rng):
    # Noise-free: the leading eigenvector is D^1/2 exp(i theta) (eigenvalue 1), recovered
    # to rounding by the sparse path with either gauge, on 3600 cameras.
    graph, truth = make_measurements(square_grid(n=60), rng=rng, eps_bar=0.0, flip_fraction=0.3)
    deg = np.bincount(graph.source, minlength=3600) + np.bincount(graph.target, minlength=3600)
    for gauge in ("none", "minimal-cycles"):
        cfg = SO2Config(method="spectral", spectral_gauge=gauge, **FAST)
        est, info = estimate_spectral(graph, cfg)
        assert info.solver.startswith("spectral-lobpcg") and info.converged
        assert np.abs(wrap(est.yaw_rad - truth.theta_rad)).max() < 1e-9
        eig = leading_eigenpair(graph, cfg)
        assert eig.eigenvalue == pytest.approx(1.0, abs=1e-12)
        # Hand-worked localisation of D^1/2 1: N sum d^2 / (sum d)^2.
        assert eig.ipr_n == pytest.approx(3600 * np.sum(deg**2.0) / np.sum(deg) ** 2, rel=1e-9)
        assert 1.0 < eig.ipr_n < 1.02


def test_spectral_not_converged_is_reported(rng, caplog):
    graph, _ = make_measurements(square_grid(n=25), rng=rng, eps_bar=np.pi / 8)
    cfg = SO2Config(method="spectral", spectral_solver="lobpcg", spectral_max_iterations=3, **FAST)
    with caplog.at_level("WARNING", logger="pipeline.so2.spectral"):
        _, info = estimate_spectral(graph, cfg)
    assert not info.converged and info.iterations == 3 and info.solver_residual > 1e-6
    assert "LOBPCG stopped after 3 iterations" in caplog.text


def test_spectral_uses_weights(rng):
    # An edge with a gross error and a tiny weight hardly matters; with unit weight it does.
    graph, truth = make_measurements(square_grid(n=6), rng=rng, eps_bar=0.0)
    eta = graph.eta_rad.copy()
    eta[7] = wrap(eta[7] + 2.5)
    w = np.ones(graph.num_edges)
    bad = MeasurementGraph(graph.camera_ids, graph.source, graph.target, eta, w)
    w_small = w.copy()
    w_small[7] = 1e-9
    down = MeasurementGraph(graph.camera_ids, graph.source, graph.target, eta, w_small)
    e_bad, _ = estimate_spectral(bad, SO2Config(method="spectral", **FAST))
    e_down, _ = estimate_spectral(down, SO2Config(method="spectral", **FAST))
    assert np.abs(wrap(e_down.yaw_rad - truth.theta_rad)).max() < 1e-6
    assert np.abs(wrap(e_bad.yaw_rad - truth.theta_rad)).max() > 0.05


def test_spectral_bad_solver():
    g = MeasurementGraph(
        ("a", "b"), np.array([0], np.int32), np.array([1], np.int32), np.zeros(1), np.ones(1)
    )
    with pytest.raises(ConfigError, match="so2.spectral_solver: 'arpack' is not one of"):
        estimate_spectral(g, SO2Config(method="spectral", spectral_solver="arpack"))
    for key, value, match in (
        ("spectral_gauge", "tree", "so2.spectral_gauge: 'tree' is not one of 'none', 'minimal"),
        ("spectral_block_size", 0, r"so2.spectral_block_size = 0 is out of range: .* \[1, inf\)"),
        ("spectral_tol", 0.0, r"so2.spectral_tol = 0.0 is out of range: .* \(0, 1\)"),
        ("spectral_amg_shift", -1.0, r"so2.spectral_amg_shift = -1.0 is out of range"),
        ("spectral_amg_candidate_sweeps", -2, "so2.spectral_amg_candidate_sweeps = -2 is out of"),
    ):
        with pytest.raises(ConfigError, match=match):
            estimate_spectral(g, SO2Config(method="spectral", **{key: value}))


def test_scipy_lobpcg_equals_own_lobpcg(rng):
    # The library solver (benchmark: camnet bench lobpcg) finds the same eigenpair as the
    # own one from the same start and preconditioner: W, yaws and eigenvalue agree.
    graph, _ = make_measurements(square_grid(n=30), rng=rng, eps_bar=np.pi / 8)
    own_cfg = SO2Config(method="spectral", spectral_solver="lobpcg", **FAST)
    lib_cfg = dataclasses.replace(own_cfg, spectral_solver="scipy-lobpcg")
    own, lib = leading_eigenpair(graph, own_cfg), leading_eigenpair(graph, lib_cfg)
    assert own.solver == "lobpcg" and lib.solver == "scipy-lobpcg"
    assert lib.converged and lib.eigenvalue == pytest.approx(own.eigenvalue, abs=1e-12)
    a, _ = estimate_spectral(graph, own_cfg)
    b, _ = estimate_spectral(graph, lib_cfg)
    assert np.abs(wrap(a.yaw_rad - b.yaw_rad)).max() < 1e-7
