"""Baselines: FL (Piovan et al., paper Sec. 8) and Singer's spectral synchronisation."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.angles import wrap
from pipeline.baselines import (
    estimate_fl,
    estimate_spectral,
    fl_kappa,
    hermitian_measurement_matrix,
)
from pipeline.config import SO2Config
from pipeline.cycles import minimal_cycles
from pipeline.errors import ConfigError
from pipeline.so2 import estimate_yaws
from pipeline.trees import bfs_tree
from pipeline.types import MeasurementGraph
from synth.measurements import (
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
    for solver in ("dense", "lobpcg"):
        est, info = estimate_spectral(
            graph, SO2Config(method="spectral", spectral_solver=solver, **FAST)
        )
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
    with pytest.raises(ConfigError, match="so2.fl_kappa must be > 0"):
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
    # tail like 24^-k, so with Singer's H as is the tail's phases are rounding noise; the
    # degree-normalised matrix recovers them (Deviation note in estimate_spectral).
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
    norm, _ = estimate_spectral(g, SO2Config(method="spectral", **FAST))
    raw, _ = estimate_spectral(g, SO2Config(method="spectral", spectral_normalized=False, **FAST))
    assert np.abs(wrap(norm.yaw_rad - theta)).max() < 1e-9
    assert np.abs(wrap(raw.yaw_rad - theta)).max() > 1e-3


def test_spectral_lobpcg_equals_dense_on_noisy_graphs(rng):
    for topo in (square_grid(n=12), random_geometric(n=200, rng=rng)):
        graph, _ = make_measurements(topo, rng=rng, eps_bar=np.pi / 8, flip_fraction=0.5)
        dense, _ = estimate_spectral(
            graph, SO2Config(method="spectral", spectral_solver="dense", **FAST)
        )
        lob, info = estimate_spectral(
            graph, SO2Config(method="spectral", spectral_solver="lobpcg", **FAST)
        )
        assert info.converged and info.iterations > 2
        assert np.abs(wrap(dense.yaw_rad - lob.yaw_rad)).max() < 1e-6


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
