"""Metrics: W (eq. 3), K_bar and e_K (raw, aligned, class), yaw errors, E[W] theory (Sec. 5.3)."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from pipeline.config import SO2Config
from pipeline.graph.arrays import incidence_matrix
from pipeline.graph.cycles import fundamental_cycles, minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import bfs_tree
from pipeline.so2.estimate import estimate_yaws
from pipeline.so2.metrics import (
    e_k,
    e_k_aligned,
    k_bar,
    k_class_equal,
    resistance_to_anchor,
    theory_w,
    w_index,
    yaw_errors,
)
from synth.graphs import make_measurements, random_geometric, ring, square_grid


def _g(s, t, n, anchor=0, w=None):
    s, t = np.asarray(s, np.int32), np.asarray(t, np.int32)
    w = np.ones(s.size) if w is None else np.asarray(w, float)
    return MeasurementGraph(tuple(map(str, range(n))), s, t, np.zeros(s.size), w, anchor)


def test_w_index_wraps():
    # Errors 0, 0.2 (across the +-pi seam) and -0.1: W = (0 + 0.04 + 0.01) / 3.
    est = np.array([0.0, np.pi - 0.1, 1.0])
    truth = np.array([0.0, -np.pi + 0.1, 1.1])
    assert w_index(est, truth) == pytest.approx(0.05 / 3, rel=1e-12)
    assert w_index(truth, truth) == 0.0


def test_k_bar_and_raw_e_k():
    g = _g([0, 1, 2], [1, 2, 0], 3)
    theta = np.array([0.0, 3.0, -3.0])
    eps = np.array([0.0, 0.3, -0.2])
    # A theta + eps = (-3, 6.3, -3.2): q = (0, 1, -1).
    assert k_bar(g, theta, eps).tolist() == [0, 1, -1]
    assert e_k(np.array([0, 0, 0]), np.array([0, 1, -1])) == pytest.approx(2 / 3)


def test_k_class_and_aligned_error(rng):
    graph, truth = make_measurements(random_geometric(n=80, rng=rng), rng=rng, eps_bar=0.2)
    A = incidence_matrix(graph, dtype=np.int64)
    basis_f = fundamental_cycles(graph, bfs_tree(graph))
    basis_m = minimal_cycles(graph, bfs_tree(graph))
    h = rng.integers(-3, 4, graph.num_cameras)
    same = truth.k_bar + A @ h
    assert e_k(same, truth.k_bar) > 0.5  # a raw comparison looks wrong...
    for basis in (None, basis_f, basis_m):
        assert k_class_equal(graph, same, truth.k_bar, basis)
    err, h_found = e_k_aligned(graph, same, truth.k_bar)
    assert err == 0.0  # ...the aligned one is exact
    assert (h_found == h - h[graph.anchor]).all()
    wrong = same.copy()
    wrong[5] += 1
    for basis in (None, basis_f, basis_m):
        assert not k_class_equal(graph, wrong, truth.k_bar, basis)
    err_w, _ = e_k_aligned(graph, wrong, truth.k_bar)
    assert 0 < err_w <= 1.0 / graph.num_edges + 1e-12


def test_minimal_cycles_estimate_has_aligned_e_k_zero(rng):
    graph, truth = make_measurements(square_grid(n=8), rng=rng, eps_bar=np.pi / 8)
    _, info = estimate_yaws(graph, SO2Config(yaw_std="none"))
    assert e_k(info.k_hat, truth.k_bar) > 0  # K_hat is zero on the tree, K_bar is not
    assert e_k_aligned(graph, info.k_hat, truth.k_bar)[0] == 0.0


def test_yaw_errors_anchored_and_aligned():
    # Truth given in another frame (anchor at 0.5); the estimate is off by a constant 0.1
    # except camera 3 (+0.3): anchored errors carry the anchor's offset, aligned ones do not.
    truth = np.array([0.5, 1.0, -3.0, 3.0])
    est = np.array([0.0, 0.5 + 0.1, -3.5 + 0.1, 2.5 + 0.3])
    err = yaw_errors(est, truth, anchor=0)
    assert err.anchored_deg == pytest.approx(np.degrees([0.0, 0.1, 0.1, 0.3]), abs=1e-9)
    offset = np.angle(np.mean(np.exp(1j * np.array([0.0, 0.1, 0.1, 0.3]))))
    assert err.offset_deg == pytest.approx(np.degrees(offset))
    assert err.aligned_deg == pytest.approx(np.degrees([0.0, 0.1, 0.1, 0.3]) - err.offset_deg)
    assert err.max_anchored_deg == pytest.approx(np.degrees(0.3))
    assert err.rms_aligned_deg < err.rms_anchored_deg
    with_nan = yaw_errors(np.array([0.0, np.nan, 0.2]), np.zeros(3), anchor=0)
    assert with_nan.max_anchored_deg == pytest.approx(np.degrees(0.2))


def test_resistances_hand_worked():
    # Path 0-1-2: (0, 1, 2). Two parallel edges: 1/2. Ring of 4: d (4 - d) / 4.
    assert resistance_to_anchor(_g([0, 1], [1, 2], 3)).tolist() == pytest.approx([0, 1, 2])
    assert resistance_to_anchor(_g([0, 1], [1, 0], 2)).tolist() == pytest.approx([0, 0.5])
    r4 = resistance_to_anchor(_g([0, 1, 2, 3], [1, 2, 3, 0], 4))
    assert r4.tolist() == pytest.approx([0, 0.75, 1.0, 0.75])
    # Weighted: resistances 1 / w in series: 1/2 + 1/4.
    wg = _g([0, 1], [1, 2], 3, w=[2.0, 4.0])
    assert resistance_to_anchor(wg, weighted=True)[2] == pytest.approx(0.75)
    assert resistance_to_anchor(wg)[2] == pytest.approx(2.0)


def test_resistances_match_networkx(rng):
    graph, _ = make_measurements(square_grid(n=5), rng=rng, eps_bar=0.0, anchor=6)
    r = resistance_to_anchor(graph)
    nxg = nx.Graph()
    nxg.add_edges_from(zip(graph.source.tolist(), graph.target.tolist(), strict=True))
    for v in (0, 7, 24):
        assert r[v] == pytest.approx(nx.resistance_distance(nxg, v, 6), rel=1e-10)
    sketch = resistance_to_anchor(graph, how="sketch", probes=800, seed=1)
    ok = r > 0
    assert np.abs(sketch[ok] / r[ok] - 1).max() < 0.25  # ~ 4 sd of sqrt(2/800)


def test_theory_w_values():
    # Ring of 4, sigma 0.1: sum R = 2.5, E[W] = 0.01 * 2.5 / 4.
    assert theory_w(_g([0, 1, 2, 3], [1, 2, 3, 0], 4), 0.1) == pytest.approx(0.00625)
    # Grows like log N on square grids (Sec. 5.3), linearly on rings.
    sig = 1.0
    grid = [
        theory_w(
            make_measurements(square_grid(n=n), rng=np.random.default_rng(0), eps_bar=0.1)[0], sig
        )
        for n in (4, 8, 16)
    ]
    assert 0.2 < grid[1] - grid[0] < 0.8 and 0.2 < grid[2] - grid[1] < 0.8
    rings = [
        theory_w(make_measurements(ring(n=n), rng=np.random.default_rng(0), eps_bar=0.1)[0], sig)
        for n in (10, 20)
    ]
    # (1/N) sum_d d (N - d) / N = (N^2 - 1) / (6 N) for a ring.
    assert rings == pytest.approx([99 / 60, 399 / 120])
