"""Tree-algorithm and Minimal cycles-algorithm (paper Sec. 5-6, Algorithms 1-2, eq. 14-20)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.config import SO2Config
from pipeline.errors import ConfigError, DegenerateInputError, InputError
from pipeline.geometry.angles import TWO_PI, q, wrap
from pipeline.graph.arrays import incidence_matrix, laplacian
from pipeline.graph.cycles import fundamental_cycles, minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.spread import tree_spread
from pipeline.graph.trees import bfs_tree, comb_tree
from pipeline.so2.estimate import estimate_network, estimate_yaws
from pipeline.so2.metrics import k_class_equal, theory_w, w_index
from pipeline.so2.step_c import LaplacianSolver, yaw_std_rad
from pipeline.so2.two_step import k_from_cycles, k_tree_algorithm
from synth.graphs import (
    make_measurements,
    random_geometric,
    square_grid,
    triangular_lattice,
)
from tests.pipeline.graph_families import FAMILIES

FAST = dict(yaw_std="none")


def _green(graph, weighted=False):
    """Anchored Green matrix G (eq. 17), dense and independent of the code under test."""
    A = incidence_matrix(graph).toarray()
    w = graph.weight if weighted else np.ones(graph.num_edges)
    L = A.T @ (w[:, None] * A)
    keep = np.arange(graph.num_cameras) != graph.anchor
    G = np.zeros_like(L)
    G[np.ix_(keep, keep)] = np.linalg.inv(L[np.ix_(keep, keep)])
    return G, A, w


@pytest.mark.parametrize("method", ["minimal-cycles", "tree"])
@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_noise_free_recovery(rng, family, method):
    graph, truth = make_measurements(
        FAMILIES[family](rng), rng=rng, eps_bar=0.0, flip_fraction=0.5, anchor=3
    )
    for solver in ("direct", "amg-cg"):
        est, info = estimate_yaws(graph, SO2Config(method=method, solver=solver, **FAST))
        err = np.abs(wrap(est.yaw_rad - truth.theta_rad))
        assert err.max() < 1e-9, (family, method, solver, err.max())
        assert est.yaw_rad[3] == 0.0
        assert k_class_equal(graph, info.k_hat, truth.k_bar)
        # The output lift is the true region exactly (eq. 10): k = K_bar.
        assert (est.k == truth.k_bar).all()
        assert np.abs(est.residual_rad).max() < 1e-9


@pytest.mark.parametrize("tree", ["comb", "max-weight"])
def test_noise_free_recovery_other_trees(rng, tree):
    graph, truth = make_measurements(square_grid(n=9), rng=rng, eps_bar=0.0, weights="unit")
    graph = MeasurementGraph(
        graph.camera_ids,
        graph.source,
        graph.target,
        graph.eta_rad,
        rng.uniform(0.5, 2.0, graph.num_edges),
    )
    for method in ("minimal-cycles", "tree"):
        est, _ = estimate_yaws(graph, SO2Config(method=method, tree=tree, **FAST))
        assert np.abs(wrap(est.yaw_rad - truth.theta_rad)).max() < 1e-9


def _example_31_cost(th2, th3):
    # Eq. (5): ring 1 -> 2 -> 3 -> 1 with zero measurements, theta_1 = 0.
    return th2**2 + th3**2 + wrap(th2 - th3) ** 2


def test_example_3_1_three_local_minima():
    # The three local minima of V on the 3-ring (Example 3.1), by a fine grid search.
    # 1-degree grid on [-pi, pi)^2, which contains +-2 pi / 3 (+-120 deg) exactly.
    x = np.radians(np.arange(-180, 180))
    t2, t3 = np.meshgrid(x, x, indexing="ij")
    V = t2**2 + t3**2 + wrap(t2 - t3) ** 2
    nb = [np.roll(np.roll(V, i, 0), j, 1) for i in (-1, 0, 1) for j in (-1, 0, 1) if i or j]
    is_min = np.all([other > V for other in nb], axis=0)
    # Exclude the artificial border of the square (V is not periodic in theta_2, theta_3).
    is_min[[0, -1], :] = False
    is_min[:, [0, -1]] = False
    found = sorted(
        (int(round(np.degrees(t2[i, j]))), int(round(np.degrees(t3[i, j]))))
        for i, j in zip(*np.nonzero(is_min), strict=True)
    )
    assert found == [(-120, 120), (0, 0), (120, -120)]
    assert _example_31_cost(0.0, 0.0) == 0.0
    v_local = _example_31_cost(2 * np.pi / 3, -2 * np.pi / 3)
    assert v_local == pytest.approx(4 * np.pi**2 / 3, rel=1e-12)
    assert _example_31_cost(-2 * np.pi / 3, 2 * np.pi / 3) == pytest.approx(v_local)


def test_example_3_1_regions_and_step_c():
    # Each local minimum is step C's answer in its region R_K (Example 5.1). Erratum: with
    # eq. (10)'s sign (A theta - eta - 2 pi K in [-pi, pi)), theta_2 - theta_3 >= pi is
    # K_23 = +1 and < -pi is K_23 = -1; Example 5.1 prints the two the other way round.
    g = MeasurementGraph(
        ("1", "2", "3"), np.array([0, 1, 2]), np.array([1, 2, 0]), np.zeros(3), np.ones(3)
    )
    solver = LaplacianSolver(g, SO2Config())
    from pipeline.so2.step_c import solve_step_c

    for k23, expected in (
        (0, (0.0, 0.0)),
        (1, (2 * np.pi / 3, -2 * np.pi / 3)),
        (-1, (-2 * np.pi / 3, 2 * np.pi / 3)),
    ):
        theta, _, _ = solve_step_c(g, np.array([0, k23, 0]), solver)
        assert theta[1:] == pytest.approx(expected, abs=1e-12)
        A_theta = theta[g.source] - theta[g.target]
        assert (q(A_theta - g.eta_rad) == [0, k23, 0]).all()
    # The estimator itself finds the global minimum.
    est, _ = estimate_yaws(g, SO2Config(**FAST))
    assert np.abs(est.yaw_rad).max() < 1e-15


@pytest.mark.parametrize("method", ["minimal-cycles", "tree"])
@pytest.mark.parametrize("weighted", [False, True])
def test_equation_19_exact(rng, method, weighted):
    # theta_hat = theta_bar + G A^T eps + 2 pi G A^T (K_hat - K_bar)  (mod 2 pi), with G the
    # anchored Green matrix built here from a dense inverse. When R K_hat = R K_bar the last
    # term is 2 pi (h - h_anchor) and drops out: theta_hat = theta_bar + G A^T eps.
    seen = {True: 0, False: 0}
    for eps_bar in (np.pi / 8, np.pi / 3, np.pi / 2):
        graph, truth = make_measurements(
            square_grid(n=6), rng=rng, eps_bar=eps_bar, flip_fraction=0.3
        )
        if weighted:
            graph = MeasurementGraph(
                graph.camera_ids,
                graph.source,
                graph.target,
                graph.eta_rad,
                rng.uniform(0.3, 3.0, graph.num_edges),
            )
        G, A, w = _green(graph, weighted)
        est, info = estimate_yaws(graph, SO2Config(method=method, tree="comb", **FAST))
        same = k_class_equal(graph, info.k_hat, truth.k_bar)
        seen[same] += 1
        dk = (info.k_hat - truth.k_bar).astype(float)
        rhs = truth.theta_rad + G @ A.T @ (w * truth.eps_rad) + TWO_PI * G @ A.T @ (w * dk)
        assert np.abs(wrap(est.yaw_rad - rhs)).max() < 1e-9
        if same:
            rhs0 = truth.theta_rad + G @ A.T @ (w * truth.eps_rad)
            assert np.abs(wrap(est.yaw_rad - rhs0)).max() < 1e-9
    assert seen[True] >= 1


def test_equation_19_class_right_and_wrong_both_seen(rng):
    # Make sure the statement is exercised on both sides: large noise on the comb tree.
    graph, truth = make_measurements(square_grid(n=8), rng=rng, eps_bar=np.pi / 2)
    est, info = estimate_yaws(graph, SO2Config(method="tree", tree="comb", **FAST))
    assert not k_class_equal(graph, info.k_hat, truth.k_bar)
    G, A, _ = _green(graph)
    rhs0 = truth.theta_rad + G @ A.T @ truth.eps_rad
    assert np.abs(wrap(est.yaw_rad - rhs0)).max() > 0.1


def test_statistics_n10_minimal_cycles_matches_theory():
    # Sec. 8 protocol: 200 seeded trials on the 10 x 10 grid, eps uniform on [-pi/8, pi/8].
    topo = square_grid(n=10)
    rng = np.random.default_rng(20121)
    W, same = [], []
    for _ in range(200):
        graph, truth = make_measurements(topo, rng=rng, eps_bar=np.pi / 8)
        est, info = estimate_yaws(graph, SO2Config(**FAST))
        W.append(w_index(est.yaw_rad, truth.theta_rad))
        same.append(k_class_equal(graph, info.k_hat, truth.k_bar))
    assert all(same)  # Remark 5.1: 4 * pi/8 < pi
    theory = theory_w(graph, (np.pi / 8) / np.sqrt(3.0))
    assert 0.09 < theory < 0.11  # sigma^2 / N * sum_v R_v1 on the 10 x 10 grid
    mean, se = np.mean(W), np.std(W, ddof=1) / np.sqrt(len(W))
    assert abs(mean - theory) < 3 * se, (mean, se, theory)
    # Single-trial W varies by about its own size, so se ~ theory / sqrt(200).
    assert 0.3 * theory / np.sqrt(200) < se < 2.0 * theory / np.sqrt(200)


def test_statistics_n20_comb_tree_misses_k_class():
    # Fig. 7 right: on the 20 x 20 grid the comb Tree-algorithm often gets K wrong, the
    # Minimal cycles-algorithm never (on the same measurements).
    topo = square_grid(n=20)
    rng = np.random.default_rng(20122)
    miss_tree, miss_min = 0, 0
    trials = 60
    for _ in range(trials):
        graph, truth = make_measurements(topo, rng=rng, eps_bar=np.pi / 8)
        _, info_t = estimate_yaws(graph, SO2Config(method="tree", tree="comb", **FAST))
        _, info_m = estimate_yaws(graph, SO2Config(method="minimal-cycles", **FAST))
        miss_tree += not k_class_equal(graph, info_t.k_hat, truth.k_bar)
        miss_min += not k_class_equal(graph, info_m.k_hat, truth.k_bar)
    assert miss_min == 0
    assert 0.35 * trials < miss_tree < 0.85 * trials, miss_tree


def test_tree_algorithm_equals_eq14_on_fundamental_cycles(rng):
    graph, _ = make_measurements(
        random_geometric(n=150, rng=rng), rng=rng, eps_bar=np.pi / 4, flip_fraction=0.5
    )
    tree = bfs_tree(graph)
    k_alg1 = k_tree_algorithm(graph, tree_spread(graph, tree, graph.eta_rad))
    k_eq14 = k_from_cycles(graph, fundamental_cycles(graph, tree))
    assert (k_alg1 == k_eq14).all()
    assert not k_alg1[tree.edge_mask].any()
    assert k_alg1.any()


def test_k_from_cycles_solves_eq14(rng):
    # R K_hat = -q(R eta) exactly, K_hat = 0 on the tree; and the orientation matters: a row
    # crossing its new edge backwards breaks the sequential assignment (Algorithm 2, line 6).
    graph, _ = make_measurements(
        triangular_lattice(n=7), rng=rng, eps_bar=np.pi / 2, flip_fraction=0.5
    )
    tree = bfs_tree(graph)
    basis = minimal_cycles(graph, tree)
    k_hat = k_from_cycles(graph, basis)
    b = -q(basis.R @ graph.eta_rad)
    assert (basis.R @ k_hat == b).all()
    assert not k_hat[tree.edge_mask].any()
    assert np.any(b != 0)
    flipped = type(basis)(
        "minimal", basis.R.multiply(-1).tocsr(), basis.new_edge, basis.lengths, tree
    )
    k_bad = k_from_cycles(graph, flipped)
    assert np.any(flipped.R @ k_bad != -q(flipped.R @ graph.eta_rad))


def test_k_from_cycles_hand_worked():
    # Square a-b-c-d with diagonal a-c; eta chosen so the cycle sums are -2 pi + 0.3 and
    # 2 pi - 0.2. Tree {ab, bc, cd} (BFS from a also uses ad? no: see mask below).
    s = np.array([0, 1, 2, 3, 0], dtype=np.int32)  # ab, bc, cd, da, ac
    t = np.array([1, 2, 3, 0, 2], dtype=np.int32)
    eta = np.array([-2.0, -2.0, 2.5, 0.0, 0.0])
    g = MeasurementGraph(tuple("abcd"), s, t, eta, np.ones(5))
    tree = bfs_tree(g)  # from a: ab (0), da (3), ac (4)
    assert tree.edge_mask.tolist() == [True, False, False, True, True]
    basis = minimal_cycles(g, tree)
    # bc closes b -> c -> a -> b: r = (+1 ab, +1 bc, -1 ac): sum -4.0 -> q = -1 -> K = 1.
    # cd closes c -> d -> a -> c: r = (+1 cd, +1 da, +1 ac): sum 2.5 -> q = 0 -> K = 0.
    assert basis.new_edge.tolist() == [1, 2]
    assert basis.R.toarray().tolist() == [[1, 1, 0, 0, -1], [0, 0, 1, 1, 1]]
    assert k_from_cycles(g, basis).tolist() == [0, 1, 0, 0, 0]


def test_erratum_sec61_prose_sign(rng):
    # Noise-free: Algorithm 1's K recovers theta exactly; the prose's r eta = theta_s -
    # theta_t + eta (sign of the theta difference flipped), used literally, does not.
    graph, truth = make_measurements(square_grid(n=6), rng=rng, eps_bar=0.0, flip_fraction=0.5)
    tree = comb_tree(graph)
    fe = tree_spread(graph, tree, graph.eta_rad)
    s, t = graph.source, graph.target
    k_prose = -q(fe[s] - fe[t] + graph.eta_rad)
    k_prose[tree.edge_mask] = 0
    k_alg1 = k_tree_algorithm(graph, fe)
    assert k_class_equal(graph, k_alg1, truth.k_bar)
    assert not k_class_equal(graph, k_prose, truth.k_bar)


def test_erratum_eq20_orientation(rng):
    # eta_{v,f(v)} = -eta_e for a tree edge oriented (f(v), v): ignoring it breaks step A.
    graph, truth = make_measurements(square_grid(n=5), rng=rng, eps_bar=0.0, flip_fraction=0.5)
    tree = bfs_tree(graph)
    fe = tree_spread(graph, tree, graph.eta_rad)
    assert np.abs(wrap(fe - truth.theta_rad)).max() < 1e-12
    naive = np.zeros(graph.num_cameras)
    for v in tree.order[1:]:
        naive[v] = naive[tree.parent[v]] + graph.eta_rad[tree.parent_edge[v]]
    assert np.abs(wrap(naive - truth.theta_rad)).max() > 0.1


def test_tree_spread_hand_worked():
    # a -> b (eta 0.5 = theta_a - theta_b), c -> b (0.25), c -> d (-1.0): theta_a = 0.
    g = MeasurementGraph(
        tuple("abcd"),
        np.array([0, 2, 2]),
        np.array([1, 1, 3]),
        np.array([0.5, 0.25, -1.0]),
        np.ones(3),
    )
    assert tree_spread(g, bfs_tree(g), g.eta_rad).tolist() == [0.0, -0.5, -0.25, 0.75]


def test_outputs_are_consistent(rng):
    graph, truth = make_measurements(
        square_grid(n=7), rng=rng, eps_bar=np.pi / 6, flip_fraction=0.5, anchor=10
    )
    est, info = estimate_yaws(graph, SO2Config(method="minimal-cycles"))
    assert est.yaw_rad[10] == 0.0
    assert (est.yaw_rad >= -np.pi).all() and (est.yaw_rad < np.pi).all()
    s, t = graph.source, graph.target
    res = est.yaw_rad[s] - est.yaw_rad[t] - graph.eta_rad - TWO_PI * est.k
    assert np.abs(res - est.residual_rad).max() < 1e-12
    # Residuals estimate -eps; weighted sum of squares over the redundancy ~ variance.
    assert 0.3 < info.variance_factor / ((np.pi / 6) ** 2 / 3) < 1.7
    assert info.max_cycle_length == 4 and info.num_cycles == 36 * 2 + 12 - 49 + 1
    assert set(info.timing_s) == {"tree", "cycles", "k", "step_c", "yaw_std", "total"}
    # Normal equations of step C hold: A^T W r = 0.
    A = incidence_matrix(graph)
    assert np.abs(A.T @ (graph.weight * est.residual_rad)).max() < 1e-9


def test_direct_and_amg_agree(rng):
    graph, _ = make_measurements(random_geometric(n=500, rng=rng), rng=rng, eps_bar=np.pi / 8)
    a, _ = estimate_yaws(graph, SO2Config(solver="direct", **FAST))
    b, info = estimate_yaws(graph, SO2Config(solver="amg-cg", cg_rtol=1e-12, **FAST))
    assert np.abs(wrap(a.yaw_rad - b.yaw_rad)).max() < 1e-8
    assert info.solver == "amg-cg" and 0 < info.iterations < 100


def test_yaw_std_exact_and_sketch(rng):
    graph, _ = make_measurements(square_grid(n=8), rng=rng, eps_bar=0.1)
    graph = MeasurementGraph(
        graph.camera_ids,
        graph.source,
        graph.target,
        graph.eta_rad,
        rng.uniform(0.5, 4.0, graph.num_edges),
        anchor=5,
    )
    G, _, _ = _green(graph, weighted=True)
    exact, how = yaw_std_rad(graph, SO2Config(yaw_std="exact"))
    assert how == "exact"
    assert exact == pytest.approx(np.sqrt(np.diag(G)), rel=1e-10, abs=1e-14)
    assert exact[5] == 0.0
    sketch, how = yaw_std_rad(graph, SO2Config(yaw_std="sketch", yaw_std_probes=400))
    ratio = (sketch[exact > 0] / exact[exact > 0]) ** 2
    # Variance ratio ~ 1 +- sqrt(2/400) = 7% per camera; allow 4 standard errors.
    assert np.abs(ratio - 1).max() < 0.3 and abs(ratio.mean() - 1) < 0.03
    assert yaw_std_rad(graph, SO2Config(yaw_std="none")) == (None, "none")


def test_yaw_std_matches_monte_carlo():
    # With inverse-variance weights, the reported std is the std of the estimate.
    rng = np.random.default_rng(7)
    topo = square_grid(n=4)
    sig = rng.uniform(0.02, 0.1, topo.num_edges)
    graph, _ = make_measurements(topo, rng=rng, sigma_rad=sig, weights="inverse_variance")
    std = estimate_yaws(graph, SO2Config())[0].yaw_std_rad
    errs = []
    for _ in range(400):
        graph, truth = make_measurements(topo, rng=rng, sigma_rad=sig, weights="inverse_variance")
        est, _ = estimate_yaws(graph, SO2Config(**FAST))
        errs.append(wrap(est.yaw_rad - truth.theta_rad))
    emp = np.std(np.array(errs), axis=0)
    ok = std > 0
    # Sample std of 400 Gaussian draws: relative se ~ 3.5%; allow 15%.
    assert np.abs(emp[ok] / std[ok] - 1).max() < 0.15


def test_estimate_network_components(rng):
    # Three components (a grid, a triangle, a pair) and two isolated cameras; anchor in the
    # triangle, which becomes component 0.
    g1, t1 = make_measurements(square_grid(n=3), rng=rng, eps_bar=0.0)
    ids = [f"g{i}" for i in range(9)] + ["x", "t0", "t1", "t2", "y", "p0", "p1"]
    off = {"t": 10, "p": 14}
    s = list(g1.source) + [off["t"], off["t"] + 1, off["t"] + 2, off["p"]]
    t = list(g1.target) + [off["t"] + 1, off["t"] + 2, off["t"], off["p"] + 1]
    theta = np.zeros(16)
    theta[:9] = t1.theta_rad + 0.7  # component 1 is anchored at g0, so this offset vanishes
    theta[10:13] = [0.4, 2.9, -2.5]
    theta[14:16] = [-1.0, 2.0]
    s, t = np.array(s, dtype=np.int32), np.array(t, dtype=np.int32)
    g = MeasurementGraph(tuple(ids), s, t, wrap(theta[s] - theta[t]), np.ones(s.size), anchor=11)
    net = estimate_network(g, SO2Config())
    assert net.num_components == 5
    assert net.component.tolist() == [1] * 9 + [2, 0, 0, 0, 3, 4, 4]
    assert net.component_anchor.tolist() == [11, 0, 9, 13, 14]
    assert net.status[9] == net.status[13] == "not_connected"
    assert net.status.count("estimated") == 14
    assert np.isnan(net.yaw_rad[[9, 13]]).all()
    expect = np.concatenate(
        [
            theta[:9] - theta[0],
            [np.nan],
            theta[10:13] - theta[11],
            [np.nan],
            theta[14:16] - theta[14],
        ]
    )
    ok = ~np.isnan(expect)
    assert np.abs(wrap(net.yaw_rad[ok] - expect[ok])).max() < 1e-9
    assert len(net.infos) == 3
    assert (net.k == q(net.yaw_rad[s] - net.yaw_rad[t] - g.eta_rad)).all()
    # A connected graph goes through unchanged.
    single = estimate_network(g1, SO2Config())
    est, _ = estimate_yaws(g1, SO2Config())
    assert np.array_equal(single.yaw_rad, est.yaw_rad)
    assert single.status == ("estimated",) * 9


def test_disconnected_and_empty_graphs_are_refused():
    g = MeasurementGraph(
        tuple("abcd"),
        np.array([0, 2], dtype=np.int32),
        np.array([1, 3], dtype=np.int32),
        np.zeros(2),
        np.ones(2),
    )
    with pytest.raises(DegenerateInputError, match=r"2 connected components .*estimate_network"):
        estimate_yaws(g)
    empty = MeasurementGraph(
        (), np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0), np.zeros(0)
    )
    with pytest.raises(DegenerateInputError, match="empty: no cameras"):
        estimate_yaws(empty)
    with pytest.raises(DegenerateInputError, match="empty: no cameras"):
        estimate_network(empty)
    lone = MeasurementGraph(
        ("a",), np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0), np.zeros(0)
    )
    net = estimate_network(lone)
    assert net.status == ("not_connected",) and np.isnan(net.yaw_rad[0])
    est, _ = estimate_yaws(lone)
    assert est.yaw_rad.tolist() == [0.0]


def test_bad_inputs_and_options():
    g = MeasurementGraph(
        tuple("abc"),
        np.array([0, 1], dtype=np.int32),
        np.array([1, 2], dtype=np.int32),
        np.array([0.1, 20.0]),
        np.ones(2),
    )
    with pytest.raises(InputError, match=r"edge 1: eta_rad = 20.0 is outside \[-pi, pi\]"):
        estimate_network(g)
    ok = MeasurementGraph(tuple("abc"), g.source, g.target, np.array([0.1, 0.2]), np.ones(2))
    with pytest.raises(ConfigError, match="so2.method: 'newton' is not one of"):
        estimate_yaws(ok, SO2Config(method="newton"))
    with pytest.raises(ConfigError, match="unknown tree 'dfs'"):
        estimate_yaws(ok, SO2Config(tree="dfs"))
    with pytest.raises(ConfigError, match="so2.solver: 'qr' is not one of"):
        estimate_yaws(ok, SO2Config(solver="qr"))
    with pytest.raises(ConfigError, match="so2.yaw_std: 'maybe' is not one of"):
        estimate_yaws(ok, SO2Config(yaw_std="maybe"))


def test_cg_not_converged_is_reported(rng):
    from pipeline.errors import NotConvergedError

    graph, _ = make_measurements(square_grid(n=30), rng=rng, eps_bar=np.pi / 8)
    with pytest.raises(NotConvergedError, match=r"step C: CG stopped at relative residual"):
        estimate_yaws(graph, SO2Config(solver="amg-cg", cg_max_iterations=1, **FAST))


def test_laplacian_solver_grounding(rng):
    graph, _ = make_measurements(triangular_lattice(n=5), rng=rng, eps_bar=0.1)
    solver = LaplacianSolver(graph, SO2Config(solver="direct"))
    b = rng.standard_normal(graph.num_cameras)
    b -= b.mean()
    x, iters, rel = solver.solve(b)
    assert x[graph.anchor] == 0.0 and iters == 0 and rel < 1e-12
    L = laplacian(graph).toarray()
    assert np.abs(L @ x - b).max() < 1e-12


@pytest.mark.parametrize("n_side", [3, 8, 9])  # 9, 64 cameras: dense Cholesky; 81: SuperLU
def test_direct_solver_dense_and_sparse_paths_agree_with_the_green_matrix(n_side, rng):
    from pipeline.so2 import step_c as so2

    graph, _ = make_measurements(square_grid(n=n_side), rng=rng, eps_bar=0.3, anchor=2)
    graph = dataclasses.replace(graph, weight=rng.uniform(0.5, 2.0, graph.num_edges))
    G, A, w = _green(graph, weighted=True)
    y = rng.normal(size=graph.num_edges)
    b = A.T @ (w * y)
    x, _, rel = LaplacianSolver(graph, SO2Config(solver="direct")).solve(b)
    np.testing.assert_allclose(x, G @ b, atol=1e-11)
    assert x[graph.anchor] == 0.0 and rel < 1e-12
    std, how = yaw_std_rad(graph, SO2Config(yaw_std="exact"))
    np.testing.assert_allclose(std, np.sqrt(np.diag(G)), atol=1e-12)
    dense = graph.num_cameras <= so2._DENSE_CHOLESKY_MAX_CAMERAS
    assert isinstance(LaplacianSolver(graph, SO2Config())._factor(), so2._DenseCholesky) == dense


def test_amg_hierarchy_built_in_background_gives_the_same_solution(rng):
    # The background build must be the same hierarchy (pyamg's seeded start vectors), so the
    # CG iterates, and the solution, are the same bit for bit.
    graph, _ = make_measurements(square_grid(n=40), rng=rng, eps_bar=np.pi / 8)
    b = rng.standard_normal(graph.num_cameras)
    b -= b.mean()
    x0 = rng.standard_normal(graph.num_cameras)
    inline = LaplacianSolver(graph, SO2Config(solver="amg-cg"))
    x_a, it_a, rel_a = inline.solve(b, x0=x0)
    background = LaplacianSolver(graph, SO2Config(solver="amg-cg"))
    background.prepare_in_background()
    x_b, it_b, rel_b = background.solve(b, x0=x0)
    assert np.array_equal(x_a, x_b) and it_a == it_b and rel_a == rel_b
    assert rel_b <= 1e-10 and x_b[graph.anchor] == 0.0
    # The direct solver has no hierarchy: nothing is started.
    direct = LaplacianSolver(graph, SO2Config(solver="direct"))
    direct.prepare_in_background()
    assert direct._setup is None


def test_amg_background_error_is_raised_by_solve(rng, monkeypatch):
    graph, _ = make_measurements(square_grid(n=20), rng=rng, eps_bar=0.1)
    solver = LaplacianSolver(graph, SO2Config(solver="amg-cg"))

    def broken():
        raise MemoryError("hierarchy")

    monkeypatch.setattr(solver, "_build_amg", broken)
    solver.prepare_in_background()
    b = np.zeros(graph.num_cameras)
    b[0], b[1] = 1.0, -1.0
    with pytest.raises(MemoryError, match="hierarchy"):
        solver.solve(b)


def test_amg_cg_on_weighted_grid_matches_direct_in_few_iterations(rng):
    # Weights spread over 25x: the diagonally scaled hierarchy (Gershgorin rho on the finest
    # level) must still give the direct solution, with CG iterations of a good preconditioner
    # (measured on this 60 x 60 grid, zero start, 1e-10, 4 seeds: 13; pyamg's default Jacobi
    # smoothing with the Arnoldi rho: 12; no prolongation smoothing: 40-41).
    graph, _ = make_measurements(square_grid(n=60), rng=rng, eps_bar=np.pi / 8)
    graph = dataclasses.replace(graph, weight=rng.uniform(0.2, 5.0, graph.num_edges))
    G, A, w = _green(graph, weighted=True)
    b = A.T @ (w * rng.normal(size=graph.num_edges))
    solver = LaplacianSolver(graph, SO2Config(solver="amg-cg"))
    x, iters, rel = solver.solve(b)
    np.testing.assert_allclose(x, G @ b, atol=1e-8 * np.abs(G @ b).max())
    assert rel <= 1e-10 and 0 < iters <= 16, iters
    levels = solver._amg()[0].levels
    assert len(levels) >= 2
    # Coarse operators and transfers as CSR (pyamg's 1 x 1 BSR was 3-6x slower per entry).
    assert {lv.A.format for lv in levels} == {"csr"}
    assert {lv.P.format for lv in levels[:-1]} == {lv.R.format for lv in levels[:-1]} == {"csr"}
    # The preconditioner is symmetric positive definite (CG needs it).
    prec = solver._preconditioner()
    r1, r2 = rng.normal(size=(2, graph.num_cameras))
    assert abs(r1 @ (prec @ r2) - r2 @ (prec @ r1)) < 1e-10 * abs(r1 @ (prec @ r2))
    assert r1 @ (prec @ r1) > 0
