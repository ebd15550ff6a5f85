"""Spanning trees rooted at the anchor: BFS, the comb of Fig. 6, maximum weight."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from pipeline.errors import ConfigError, DegenerateInputError
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import bfs_tree, comb_tree, max_weight_tree, spanning_tree
from synth.graphs import make_measurements, random_geometric, square_grid


def _check_tree(graph, tree):
    n = graph.num_cameras
    assert tree.edge_mask.sum() == n - 1
    assert tree.root == graph.anchor and tree.order[0] == graph.anchor
    assert sorted(tree.order.tolist()) == list(range(n))
    others = np.setdiff1d(np.arange(n), [graph.anchor])
    pe = tree.parent_edge[others]
    assert tree.edge_mask[pe].all()
    assert sorted(pe.tolist()) == np.flatnonzero(tree.edge_mask).tolist()
    ends = np.stack([graph.source[pe], graph.target[pe]], 1)
    assert ((ends == others[:, None]).any(1) & (ends == tree.parent[others][:, None]).any(1)).all()
    pos = np.empty(n, int)
    pos[tree.order] = np.arange(n)
    assert (pos[tree.parent[others]] < pos[others]).all()
    assert (tree.depth[others] == tree.depth[tree.parent[others]] + 1).all()


def _random_graph(rng, n=200):
    g, _ = make_measurements(
        random_geometric(n=n, rng=rng), rng=rng, eps_bar=0.1, flip_fraction=0.5, anchor=5
    )
    return MeasurementGraph(
        g.camera_ids, g.source, g.target, g.eta_rad, rng.uniform(0.1, 5.0, g.num_edges), anchor=5
    )


@pytest.mark.parametrize("kind", ["bfs", "max-weight"])
def test_trees_are_spanning_and_rooted(rng, kind):
    g = _random_graph(rng)
    _check_tree(g, spanning_tree(g, kind))


def test_bfs_tree_is_shortest_path_tree(rng):
    g = _random_graph(rng)
    tree = bfs_tree(g)
    nxg = nx.Graph()
    nxg.add_edges_from(zip(g.source.tolist(), g.target.tolist(), strict=True))
    ref = nx.single_source_shortest_path_length(nxg, g.anchor)
    assert all(tree.depth[v] == d for v, d in ref.items())


def test_bfs_tree_hand_worked():
    # Square 0-1-2-3-0 plus chord 1-3, anchor 2: BFS from 2 takes (1,2) and (2,3), then 0.
    s = np.array([0, 1, 2, 3, 1], np.int32)
    t = np.array([1, 2, 3, 0, 3], np.int32)
    g = MeasurementGraph(tuple("abcd"), s, t, np.zeros(5), np.ones(5), anchor=2)
    tree = bfs_tree(g)
    assert tree.parent.tolist() == [1, 2, -1, 2]
    assert tree.parent_edge.tolist() == [0, 1, -1, 2]
    assert tree.depth.tolist() == [2, 1, 0, 1]
    assert tree.edge_mask.tolist() == [True, True, True, False, False]


def test_max_weight_tree_matches_networkx(rng):
    g = _random_graph(rng)
    tree = max_weight_tree(g)
    nxg = nx.Graph()
    for e in range(g.num_edges):
        nxg.add_edge(int(g.source[e]), int(g.target[e]), weight=float(g.weight[e]))
    ref = nx.maximum_spanning_tree(nxg, weight="weight")
    assert g.weight[tree.edge_mask].sum() == pytest.approx(ref.size(weight="weight"), rel=1e-12)


def test_max_weight_tree_hand_worked():
    # Kruskal textbook case: weights 4 (ab), 1 (bc), 3 (ca), 2 (cd), 5 (bd).
    s = np.array([0, 1, 2, 2, 1], np.int32)
    t = np.array([1, 2, 0, 3, 3], np.int32)
    g = MeasurementGraph(tuple("abcd"), s, t, np.zeros(5), np.array([4.0, 1, 3, 2, 5]))
    assert max_weight_tree(g).edge_mask.tolist() == [True, False, True, False, True]


def test_comb_tree_shape():
    # 3 x 4 grid: spine = row 0, teeth = all vertical edges; no horizontal edge below row 0.
    g, _ = make_measurements(square_grid(n=3, cols=4), rng=np.random.default_rng(0), eps_bar=0.0)
    tree = comb_tree(g)
    _check_tree(g, tree)
    rows_s, rows_t = g.source // 4, g.target // 4
    horizontal = rows_s == rows_t
    assert tree.edge_mask[horizontal].tolist() == [True] * 3 + [False] * 6
    assert tree.edge_mask[~horizontal].all()
    assert tree.depth.reshape(3, 4).tolist() == [[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5]]


def test_comb_tree_with_other_anchor_and_orientation(rng):
    g, _ = make_measurements(square_grid(n=5), rng=rng, eps_bar=0.0, flip_fraction=0.5, anchor=12)
    tree = comb_tree(g, grid_cols=5)
    _check_tree(g, tree)
    assert tree.root == 12


def test_comb_tree_errors(rng):
    g, _ = make_measurements(square_grid(n=4), rng=rng, eps_bar=0.0)
    with pytest.raises(
        ConfigError, match="so2.grid_cols = 3 does not divide the number of cameras 16"
    ):
        comb_tree(g, grid_cols=3)
    with pytest.raises(DegenerateInputError, match="not a row-major grid with 8 columns"):
        comb_tree(g, grid_cols=8)
    rgg = _random_graph(rng, n=50)
    with pytest.raises(ConfigError, match="tree 'comb' needs a row-major grid"):
        comb_tree(rgg)


def test_disconnected_graph_has_no_spanning_tree():
    g = MeasurementGraph(
        tuple("abcd"),
        np.array([0, 2], np.int32),
        np.array([1, 3], np.int32),
        np.zeros(2),
        np.ones(2),
    )
    for kind in ("bfs", "max-weight"):
        with pytest.raises(DegenerateInputError, match="reaches 2 of 4 cameras"):
            spanning_tree(g, kind)


def test_unknown_tree_kind():
    g = MeasurementGraph(
        ("a", "b"), np.array([0], np.int32), np.array([1], np.int32), np.zeros(1), np.ones(1)
    )
    with pytest.raises(ConfigError, match="unknown tree 'dfs'; choose one of 'bfs', 'comb'"):
        spanning_tree(g, "dfs")
