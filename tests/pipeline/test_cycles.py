"""Cycle bases (paper Sec. 2, 6.0.0.1-2, Lemma 6.1): Z-basis property, orientation, the
unit lower-triangular structure, and the exact T-minimal greedy against a brute force."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from pipeline.graph.arrays import incidence_matrix
from pipeline.graph.cycles import fundamental_cycles, minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import bfs_tree, comb_tree, max_weight_tree
from synth.graphs import (
    complete_graph,
    grid3d,
    grid_with_holes,
    hexagonal_lattice,
    make_measurements,
    random_geometric,
    ring,
    square_grid,
    triangular_lattice,
)


def _graph(topo, rng, flip=0.5):
    g, _ = make_measurements(topo, rng=rng, eps_bar=0.0, flip_fraction=flip)
    return g


def _multigraph():
    # A 4-cycle with a doubled edge (parallel, opposite orientation) and a chord.
    s = np.array([0, 1, 2, 3, 1, 0], dtype=np.int32)
    t = np.array([1, 2, 3, 0, 0, 2], dtype=np.int32)
    return MeasurementGraph(tuple("abcd"), s, t, np.zeros(6), np.ones(6))


FAMILIES = {
    "grid-holes": lambda rng: grid_with_holes(n=9),
    "triangular": lambda rng: triangular_lattice(n=6),
    "hexagonal": lambda rng: hexagonal_lattice(rows=6, cols=7),
    "complete": lambda rng: complete_graph(n=7),
    "rgg": lambda rng: random_geometric(n=60, rng=rng),
    "grid3d": lambda rng: grid3d(n=3),
    "ring": lambda rng: ring(n=9),
    "grid": lambda rng: square_grid(n=6),
}


def _check_z_basis(graph, basis):
    """Rank M-N+1, R A = 0, +-1 simple cycles, unit lower-triangular on the new edges."""
    n, m = graph.num_cameras, graph.num_edges
    R = basis.R.toarray().astype(np.int64)
    c = m - n + 1
    assert R.shape == (c, m)
    assert np.linalg.matrix_rank(R.astype(float)) == c
    A = incidence_matrix(graph, dtype=np.int64).toarray()
    assert not np.any(R @ A)
    assert set(np.unique(R).tolist()) <= {-1, 0, 1}
    assert (np.abs(R).sum(axis=1) == basis.lengths).all()
    # Every node of a row's support has degree 2 in it: a simple cycle.
    for i in range(c):
        sup = np.flatnonzero(R[i])
        ends = np.concatenate([graph.source[sup], graph.target[sup]])
        _, counts = np.unique(ends, return_counts=True)
        assert (counts == 2).all()
    # The new-edge block, in selection order, is unit lower-triangular (Lemma 6.1 proof).
    T = R[:, basis.new_edge]
    assert (np.diag(T) == 1).all()
    assert not np.any(np.triu(T, 1))
    # The new edges are exactly the non-tree edges.
    assert sorted(basis.new_edge.tolist()) == np.flatnonzero(~basis.tree.edge_mask).tolist()
    return R, T


def _integer_coordinates(R, T, new_edge, r):
    """Solve c R = r over the integers by forward substitution on T (exists iff Z-basis)."""
    coeff = np.zeros(R.shape[0], dtype=np.int64)
    rest = r.copy()
    for i in range(R.shape[0] - 1, -1, -1):
        # Column new_edge[i] has entries only in rows >= i (lower-triangular): peel from last.
        coeff[i] = rest[new_edge[i]]
        rest = rest - coeff[i] * R[i]
    return coeff, rest


@pytest.mark.parametrize("kind", ["fundamental", "minimal"])
@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_z_basis_on_varied_graphs(rng, family, kind):
    graph = _graph(FAMILIES[family](rng), rng)
    tree = bfs_tree(graph)
    basis = minimal_cycles(graph, tree) if kind == "minimal" else fundamental_cycles(graph, tree)
    R, T = _check_z_basis(graph, basis)
    # Integer solvability: any integer combination of cycles is recovered exactly, and any
    # integer cycle vector (here: the other construction's rows) has integer coordinates.
    coeff = rng.integers(-3, 4, size=R.shape[0])
    got, rest = _integer_coordinates(R, T, basis.new_edge, coeff @ R)
    assert (got == coeff).all() and not rest.any()
    other = (fundamental_cycles if kind == "minimal" else minimal_cycles)(graph, tree)
    for r in other.R.toarray().astype(np.int64)[:25]:
        _, rest = _integer_coordinates(R, T, basis.new_edge, r)
        assert not rest.any()


def test_z_basis_with_parallel_edges_and_other_trees(rng):
    graph = _multigraph()
    for tree in (bfs_tree(graph), max_weight_tree(graph)):
        basis = minimal_cycles(graph, tree)
        _check_z_basis(graph, basis)
        assert sorted(basis.lengths.tolist()) == [2, 3, 3]
    grid = _graph(square_grid(n=5), rng, flip=0.0)
    _check_z_basis(grid, minimal_cycles(grid, comb_tree(grid)))
    _check_z_basis(grid, fundamental_cycles(grid, comb_tree(grid)))


@pytest.mark.parametrize(
    ("make", "length"),
    [
        (lambda: square_grid(n=7), 4),
        (lambda: triangular_lattice(n=6), 3),
        (lambda: hexagonal_lattice(rows=7, cols=8), 6),
        (lambda: complete_graph(n=8), 3),
        (lambda: grid3d(n=3), 4),
        (lambda: ring(n=11), 11),
    ],
)
def test_minimal_cycle_lengths_are_the_faces(rng, make, length):
    graph = _graph(make(), rng)
    basis = minimal_cycles(graph, bfs_tree(graph))
    assert (basis.lengths == length).all()
    assert basis.max_length == length


def test_comb_fundamental_cycles_grow_like_2n(rng):
    # Comb on the n x n grid: the non-tree edges of row r close cycles of length 2 r + 2
    # (Sec. 7: the longest grows like sqrt(N)); minimal cycles stay at 4.
    n = 5
    graph = _graph(square_grid(n=n), rng, flip=0.5)
    tree = comb_tree(graph, grid_cols=n)
    fund = fundamental_cycles(graph, tree)
    expected = sorted([2 * r + 2 for r in range(1, n) for _ in range(n - 1)])
    assert sorted(fund.lengths.tolist()) == expected
    assert fund.max_length == 2 * n
    assert minimal_cycles(graph, tree).max_length == 4


def test_cycle_orientation_crosses_own_edge_forwards():
    # Triangle a -> b, c -> b (reversed), c -> a; BFS tree {0, 2}; cycle closes edge 1.
    s = np.array([0, 2, 2], dtype=np.int32)
    t = np.array([1, 1, 0], dtype=np.int32)
    g = MeasurementGraph(tuple("abc"), s, t, np.zeros(3), np.ones(3))
    tree = bfs_tree(g)
    assert tree.edge_mask.tolist() == [True, False, True]
    for basis in (fundamental_cycles(g, tree), minimal_cycles(g, tree)):
        # c -> b along edge 1 (+1), b -> a against edge 0 (-1), a -> c against edge 2 (-1).
        assert basis.R.toarray().tolist() == [[-1, 1, -1]]
        assert basis.new_edge.tolist() == [1]


def _brute_force_minimal(graph, tree_mask):
    """Paper's definition literally: each step, BFS for every candidate; take min (len, e)."""
    n, m = graph.num_cameras, graph.num_edges
    in_h = tree_mask.copy()
    adj = [[] for _ in range(n)]
    for e in range(m):
        adj[graph.source[e]].append((graph.target[e], e))
        adj[graph.target[e]].append((graph.source[e], e))

    def dist(a, b):
        seen = {a: 0}
        dq = deque([a])
        while dq:
            x = dq.popleft()
            for y, e in adj[x]:
                if in_h[e] and y not in seen:
                    seen[y] = seen[x] + 1
                    dq.append(y)
        return seen[b]

    chosen, lengths = [], []
    while not in_h.all():
        best = min((dist(graph.target[e], graph.source[e]) + 1, e) for e in np.flatnonzero(~in_h))
        lengths.append(best[0])
        chosen.append(best[1])
        in_h[best[1]] = True
    return chosen, lengths


@pytest.mark.parametrize("seed", range(6))
def test_minimal_cycles_equal_the_brute_force_greedy(seed):
    rng = np.random.default_rng(seed)
    topo = [
        random_geometric(n=60, rng=rng, mean_degree=4.0),
        grid_with_holes(n=7, holes=((0.3, 0.3, 0.7, 0.7),)),
        hexagonal_lattice(rows=5, cols=6),
    ][seed % 3]
    graph = _graph(topo, rng)
    tree = (
        bfs_tree(graph)
        if seed < 3
        else max_weight_tree(
            MeasurementGraph(
                graph.camera_ids,
                graph.source,
                graph.target,
                graph.eta_rad,
                rng.random(graph.num_edges) + 0.1,
            )
        )
    )
    basis = minimal_cycles(graph, tree, exact_max_length=10_000)  # exact at every length
    chosen, lengths = _brute_force_minimal(graph, tree.edge_mask)
    assert basis.new_edge.tolist() == chosen
    assert basis.lengths.tolist() == lengths


def test_minimal_lengths_can_decrease_after_a_long_cycle():
    # Path 0-1-...-5 plus pendants u=6 (at 0) and w=7 (at 5), all tree edges; candidate
    # e = (0, 5) closes a 6-cycle, f = (6, 7) an 8-cycle. The greedy takes e (6), after which
    # f closes the 4-cycle 6-0-5-7: lengths [6, 4], not sorted (rounds of increasing length
    # would be wrong here).
    path = [(i, i + 1) for i in range(5)]
    edges = path + [(6, 0), (5, 7), (0, 5), (6, 7)]
    s = np.array([a for a, _ in edges], dtype=np.int32)
    t = np.array([b for _, b in edges], dtype=np.int32)
    g = MeasurementGraph(tuple(str(i) for i in range(8)), s, t, np.zeros(9), np.ones(9))
    mask = np.array([True] * 7 + [False, False])
    from pipeline.graph.arrays import adjacency
    from pipeline.graph.trees import _rooted

    tree = _rooted("given", g, adjacency(g), mask)
    basis = minimal_cycles(g, tree)
    assert basis.new_edge.tolist() == [7, 8]
    assert basis.lengths.tolist() == [6, 4]


def test_long_cycles_past_the_exact_threshold(rng):
    # A grid with a large hole: its boundary is a long cycle. Past exact_max_length the
    # remaining candidates close through a BFS tree of H (Deviation): still a Z-basis with the
    # triangular structure, the short faces unchanged, the long one no shorter than exact.
    topo = grid_with_holes(n=12, holes=((0.25, 0.25, 0.75, 0.75),))
    graph = _graph(topo, rng)
    tree = bfs_tree(graph)
    exact = minimal_cycles(graph, tree, exact_max_length=10_000)
    short = minimal_cycles(graph, tree, exact_max_length=4)
    _check_z_basis(graph, exact)
    _check_z_basis(graph, short)
    assert np.sort(exact.lengths)[:-1].tolist() == [4] * (exact.num_cycles - 1)
    assert np.sort(short.lengths)[:-1].tolist() == [4] * (short.num_cycles - 1)
    hole = exact.lengths.max()
    assert hole == 4 * 6 + 4  # perimeter of the 6 x 6 hole plus its corners: 28 edges
    assert short.lengths.max() >= hole
