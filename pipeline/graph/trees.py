"""Spanning trees of the view graph, rooted at the anchor (paper Sec. 6, Fig. 6).

Three kinds, all returned as a :class:`SpanningTree` (parent arrays plus a tree-edge mask):

- ``"bfs"``: breadth-first tree from the anchor (the default; shallow, so its fundamental
  cycles are short on well-connected graphs).
- ``"comb"``: the paper's comb-shaped tree of a square (or rectangular) grid, used in its
  Sec. 8 simulations (Fig. 6): row 0 is the spine and every column hangs from it as a tooth.
  Its fundamental cycles grow like ``2 n`` on an ``n x n`` grid (Sec. 7).
- ``"max-weight"``: maximum-weight spanning tree (Kruskal), weights = edge weights, as
  GLOMAP initialises from the strongest pairs (STYLE.md, "Data between stages").

The grid of the comb tree. Nodes must be numbered row-major, ``node = row * cols + col``
(what :func:`synth.graphs.square_grid` produces); ``cols`` is given as ``grid_cols``
(``SO2Config.grid_cols``) or, when that is ``None``, inferred as the smallest neighbour
``c > 1`` of node 0 that divides ``N`` and for which every comb edge exists (``N`` itself,
one row, is tried last). Any extra edges of the graph are allowed; missing comb edges raise.

Why not ``scipy.sparse.csgraph`` (issue 10, measured on this machine under load, medians of
3): on 10^4 / 10^6 cameras :func:`bfs_tree` took 20 / 4,700 ms and :func:`max_weight_tree`
73 / 17,300 ms, against 38 / 2,500 ms for ``breadth_first_order`` and 52 / 11,700 ms for
``minimum_spanning_tree`` alone, which return neither the tree-edge ids nor a rooted order:
these are what the estimators need, and recovering them costs another pass over the
edges. The BFS tree (the default) is not slower on a whole estimate; the max-weight tree
might gain from scipy's MST at 10^6 cameras (not done).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numba
import numpy as np

from pipeline.errors import ConfigError, DegenerateInputError
from pipeline.graph.arrays import Adjacency, adjacency, bfs_order, union_find_root
from pipeline.graph.measurement_graph import MeasurementGraph

__all__ = [
    "TREE_KINDS",
    "SpanningTree",
    "bfs_tree",
    "comb_tree",
    "max_weight_tree",
    "spanning_tree",
]

logger = logging.getLogger(__name__)

TREE_KINDS = ("bfs", "comb", "max-weight")


@dataclass(frozen=True)
class SpanningTree:
    """A spanning tree rooted at ``root`` (the anchor).

    Attributes
    ----------
    kind : str
        ``"bfs"``, ``"comb"`` or ``"max-weight"``.
    root : int
        Root node (the anchor).
    parent : (N,) int64
        Father ``f(v)`` of each node (paper eq. 20); -1 for the root.
    parent_edge : (N,) int64
        Index of the tree edge between ``v`` and ``f(v)``; -1 for the root.
    order : (N,) int64
        Nodes with every parent before its children, ``order[0] == root``.
    depth : (N,) int64
        Number of tree edges between ``v`` and the root.
    edge_mask : (M,) bool
        True on the ``N - 1`` tree edges.
    """

    kind: str
    root: int
    parent: np.ndarray
    parent_edge: np.ndarray
    order: np.ndarray
    depth: np.ndarray
    edge_mask: np.ndarray

    @property
    def num_nodes(self) -> int:
        return int(self.parent.shape[0])


def _rooted(kind: str, graph: MeasurementGraph, adj: Adjacency, mask: np.ndarray) -> SpanningTree:
    """Root the tree given by its edge mask at the anchor (BFS over tree edges only)."""
    order, parent, parent_edge, depth = bfs_order(adj, graph.anchor, mask)
    if order.shape[0] != graph.num_cameras:
        raise DegenerateInputError(
            f"the graph is not connected: a spanning tree from the anchor "
            f"{graph.camera_ids[graph.anchor]!r} reaches {order.shape[0]} of "
            f"{graph.num_cameras} cameras"
        )
    return SpanningTree(kind, int(graph.anchor), parent, parent_edge, order, depth, mask)


def bfs_tree(graph: MeasurementGraph, adj: Adjacency | None = None) -> SpanningTree:
    """Breadth-first spanning tree from the anchor (edges tried in index order).

    Raises
    ------
    DegenerateInputError
        If the graph is not connected.

    Examples
    --------
    >>> g = MeasurementGraph(tuple("abcd"), np.array([0, 1, 2, 3]), np.array([1, 2, 3, 0]),
    ...                      np.zeros(4), np.ones(4))
    >>> tree = bfs_tree(g)
    >>> tree.parent.tolist(), tree.edge_mask.tolist()
    ([-1, 0, 1, 0], [True, True, False, True])
    """
    adj = adjacency(graph) if adj is None else adj
    order, parent, parent_edge, depth = bfs_order(adj, graph.anchor)
    mask = np.zeros(graph.num_edges, dtype=np.bool_)
    mask[parent_edge[parent_edge >= 0]] = True
    return _rooted("bfs", graph, adj, mask)


@numba.njit(cache=True, nogil=True)
def _kruskal(n, source, target, order):
    uf = np.arange(n)
    rank = np.zeros(n, dtype=np.int64)
    mask = np.zeros(source.shape[0], dtype=np.bool_)
    taken = 0
    for e in order:
        a = union_find_root(uf, source[e])
        b = union_find_root(uf, target[e])
        if a == b:
            continue
        if rank[a] < rank[b]:
            a, b = b, a
        uf[b] = a
        if rank[a] == rank[b]:
            rank[a] += 1
        mask[e] = True
        taken += 1
        if taken == n - 1:
            break
    return mask


def max_weight_tree(graph: MeasurementGraph, adj: Adjacency | None = None) -> SpanningTree:
    """Maximum-weight spanning tree (Kruskal on decreasing weight; ties by edge index).

    Raises
    ------
    DegenerateInputError
        If the graph is not connected.

    Examples
    --------
    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 1, 2]), np.array([1, 2, 0]),
    ...                      np.zeros(3), np.array([1.0, 5.0, 3.0]))
    >>> max_weight_tree(g).edge_mask.tolist()
    [False, True, True]
    """
    adj = adjacency(graph) if adj is None else adj
    order = np.argsort(-np.asarray(graph.weight, dtype=np.float64), kind="stable")
    mask = _kruskal(
        graph.num_cameras,
        np.asarray(graph.source, dtype=np.int64),
        np.asarray(graph.target, dtype=np.int64),
        order.astype(np.int64),
    )
    return _rooted("max-weight", graph, adj, mask)


def _edge_lookup(graph: MeasurementGraph, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Index of an edge joining ``u[i]`` and ``v[i]`` (either orientation), -1 if none."""
    n = np.int64(graph.num_cameras)
    s = np.asarray(graph.source, dtype=np.int64)
    t = np.asarray(graph.target, dtype=np.int64)
    keys = np.minimum(s, t) * n + np.maximum(s, t)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    want = np.minimum(u, v).astype(np.int64) * n + np.maximum(u, v)
    pos = np.searchsorted(sorted_keys, want)
    pos_c = np.minimum(pos, max(sorted_keys.size - 1, 0))
    found = (pos < sorted_keys.size) & (sorted_keys[pos_c] == want) if keys.size else pos < 0
    out = np.full(want.shape, -1, dtype=np.int64)
    out[found] = order[pos_c[found]]
    return out


def _comb_edges(graph: MeasurementGraph, cols: int) -> np.ndarray:
    n = graph.num_cameras
    rows = n // cols
    ids = np.arange(n, dtype=np.int64).reshape(rows, cols)
    u = np.concatenate([ids[0, :-1], ids[:-1, :].ravel()])  # spine, then the teeth
    v = np.concatenate([ids[0, 1:], ids[1:, :].ravel()])
    return _edge_lookup(graph, u, v)


def comb_tree(
    graph: MeasurementGraph, grid_cols: int | None = None, adj: Adjacency | None = None
) -> SpanningTree:
    """The paper's comb tree of a row-major grid (Fig. 6): spine = row 0, teeth = columns.

    Parameters
    ----------
    graph : MeasurementGraph
        A grid with nodes numbered ``row * cols + col`` (extra edges allowed).
    grid_cols : int, optional
        Number of columns; inferred from the neighbours of node 0 when None (module notes).

    Raises
    ------
    ConfigError
        If ``grid_cols`` does not divide N, or no grid shape fits the graph.
    DegenerateInputError
        If a comb edge is missing from the graph.

    Examples
    --------
    A 2 x 3 grid: nodes 0 1 2 / 3 4 5; the comb drops the edges (3,4) and (4,5).

    >>> s = np.array([0, 1, 3, 4, 0, 1, 2])
    >>> t = np.array([1, 2, 4, 5, 3, 4, 5])
    >>> g = MeasurementGraph(tuple("abcdef"), s, t, np.zeros(7), np.ones(7))
    >>> comb_tree(g).edge_mask.tolist()
    [True, True, False, False, True, True, True]
    """
    adj = adjacency(graph) if adj is None else adj
    n = graph.num_cameras
    if grid_cols is not None:
        if grid_cols < 1 or n % grid_cols:
            raise ConfigError(
                f"so2.grid_cols = {grid_cols} does not divide the number of cameras {n}"
            )
        edges = _comb_edges(graph, int(grid_cols))
        if (edges < 0).any():
            k = int(np.flatnonzero(edges < 0)[0])
            raise DegenerateInputError(
                f"tree 'comb': the graph is not a row-major grid with {grid_cols} columns "
                f"(comb edge {k} of {edges.size} is missing)"
            )
    else:
        nb0 = np.unique(adj.nbr[adj.ptr[0] : adj.ptr[1]]) if n else np.zeros(0, np.int64)
        candidates = [int(c) for c in nb0 if c > 1 and n % c == 0] + [n]
        edges = None
        for c in candidates:
            e = _comb_edges(graph, c)
            if (e >= 0).all():
                edges, grid_cols = e, c
                break
        if edges is None:
            raise ConfigError(
                "tree 'comb' needs a row-major grid (node = row * cols + col); no grid shape "
                "fits this graph (set so2.grid_cols, or use tree 'bfs' or 'max-weight')"
            )
    mask = np.zeros(graph.num_edges, dtype=np.bool_)
    mask[edges] = True
    logger.debug("comb tree on a %d x %d grid", n // grid_cols, grid_cols)
    return _rooted("comb", graph, adj, mask)


def spanning_tree(
    graph: MeasurementGraph,
    kind: str = "bfs",
    *,
    grid_cols: int | None = None,
    adj: Adjacency | None = None,
) -> SpanningTree:
    """Spanning tree of the given kind, rooted at the anchor.

    Raises
    ------
    ConfigError
        On an unknown ``kind`` (the message lists the choices).

    Examples
    --------
    >>> g = MeasurementGraph(("a", "b"), np.array([0]), np.array([1]), np.zeros(1), np.ones(1))
    >>> spanning_tree(g, "dfs")
    Traceback (most recent call last):
    ...
    pipeline.errors.ConfigError: unknown tree 'dfs'; choose one of 'bfs', 'comb', 'max-weight'
    """
    if kind == "bfs":
        return bfs_tree(graph, adj)
    if kind == "max-weight":
        return max_weight_tree(graph, adj)
    if kind == "comb":
        return comb_tree(graph, grid_cols, adj)
    raise ConfigError(
        f"unknown tree {kind!r}; choose one of {', '.join(repr(k) for k in TREE_KINDS)}"
    )
