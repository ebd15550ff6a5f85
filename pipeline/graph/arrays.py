"""Array operations on the view graph: incidence matrix, CSR adjacency, components, BFS.

Everything here works on the edge arrays of :class:`pipeline.graph.measurement_graph.MeasurementGraph`
(``source``, ``target`` as node indices) and on ``scipy.sparse`` matrices, so that it scales
to millions of cameras. :func:`to_networkx` is a view for small inputs (reports, tests).

Conventions (CONVENTIONS.md, paper Sec. 2): the incidence matrix ``A`` (M x N) has
``A[e, s(e)] = +1`` and ``A[e, t(e)] = -1``, so ``(A theta)_e = theta_s - theta_t``.

Why compiled loops here and not ``scipy.sparse.csgraph`` (issue 10, measured on this
machine, loaded, medians of 5, same labels): connected components by union-find over the edge
arrays took 0.04 / 0.66 / 300 ms on 9 / 10^4 / 10^6 cameras, ``csgraph.connected_components``
2.5 / 27 / 2,190 ms, most of it building the CSR matrix it needs from the edge arrays.
The numba start-up cost (about 0.5 s of CPU in a fresh process) is paid anyway by the
T-minimal cycle search (:mod:`pipeline.graph.cycles`), which has no library equivalent.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp

from pipeline.errors import InputError
from pipeline.graph.measurement_graph import MeasurementGraph

__all__ = [
    "Adjacency",
    "adjacency",
    "bfs_arrays",
    "bfs_order",
    "check_graph",
    "connected_components",
    "incidence_matrix",
    "laplacian",
    "subgraph",
    "to_networkx",
    "union_find_root",
]

logger = logging.getLogger(__name__)


def check_graph(graph: MeasurementGraph) -> None:
    """Check shapes, index ranges and values of a measurement graph (once, at the boundary).

    Parameters
    ----------
    graph : MeasurementGraph

    Raises
    ------
    InputError
        On arrays of unequal length, node indices outside ``[0, N)``, a self-loop, a
        non-finite or out-of-range ``eta_rad`` (outside ``[-pi, pi]``: most likely degrees),
        a non-positive or non-finite weight, or an anchor outside ``[0, N)``. The message
        names the first offending edge index.

    Examples
    --------
    >>> g = MeasurementGraph(("a", "b"), np.array([0]), np.array([0]),
    ...                      np.array([0.1]), np.array([1.0]))
    >>> check_graph(g)
    Traceback (most recent call last):
    ...
    pipeline.errors.InputError: edge 0 is a self-loop on camera 'a' (node 0)
    """
    n = graph.num_cameras
    m = graph.num_edges
    for name in ("source", "target", "eta_rad", "weight"):
        arr = np.asarray(getattr(graph, name))
        if arr.ndim != 1 or arr.shape[0] != m:
            raise InputError(
                f"graph.{name} must have shape ({m},) like graph.source, got {arr.shape}"
            )
    if not 0 <= int(graph.anchor) < max(n, 1) or (n == 0 and graph.anchor != 0):
        raise InputError(f"anchor index {graph.anchor} is outside [0, {n})")
    if m == 0:
        return
    s = np.asarray(graph.source)
    t = np.asarray(graph.target)
    for name, arr in (("source", s), ("target", t)):
        if not np.issubdtype(arr.dtype, np.integer):
            raise InputError(f"graph.{name} must hold integer node indices, got {arr.dtype}")
        bad = np.flatnonzero((arr < 0) | (arr >= n))
        if bad.size:
            e = int(bad[0])
            raise InputError(f"edge {e}: {name} index {int(arr[e])} is outside [0, {n})")
    loops = np.flatnonzero(s == t)
    if loops.size:
        e = int(loops[0])
        raise InputError(
            f"edge {e} is a self-loop on camera {graph.camera_ids[s[e]]!r} (node {int(s[e])})"
        )
    eta = np.asarray(graph.eta_rad, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(eta))
    if bad.size:
        e = int(bad[0])
        raise InputError(
            f"edge {e}: eta_rad is {float(eta[e])}, expected a finite angle in radians"
        )
    bad = np.flatnonzero(np.abs(eta) > np.pi)
    if bad.size:
        e = int(bad[0])
        raise InputError(
            f"edge {e}: eta_rad = {float(eta[e])} is outside [-pi, pi] (degrees given as radians?)"
        )
    w = np.asarray(graph.weight, dtype=np.float64)
    bad = np.flatnonzero(~(np.isfinite(w) & (w > 0)))
    if bad.size:
        e = int(bad[0])
        raise InputError(f"edge {e}: weight {float(w[e])} must be finite and > 0")


def incidence_matrix(graph: MeasurementGraph, dtype=np.float64) -> sp.csr_matrix:
    """Incidence matrix ``A`` (M x N): ``A[e, s(e)] = +1``, ``A[e, t(e)] = -1`` (Sec. 2).

    Parameters
    ----------
    graph : MeasurementGraph
    dtype : numpy dtype
        Entry type (float64 for solves, an integer type for exact integer algebra).

    Returns
    -------
    scipy.sparse.csr_matrix, shape (M, N)

    Examples
    --------
    >>> g = MeasurementGraph(("a", "b", "c"), np.array([0, 1]), np.array([1, 2]),
    ...                      np.zeros(2), np.ones(2))
    >>> incidence_matrix(g, dtype=np.int64).toarray()
    array([[ 1, -1,  0],
           [ 0,  1, -1]])
    """
    m, n = graph.num_edges, graph.num_cameras
    cols = np.empty(2 * m, dtype=np.int64)
    cols[0::2] = graph.source
    cols[1::2] = graph.target
    data = np.tile(np.array([1, -1], dtype=dtype), m)
    indptr = np.arange(0, 2 * m + 1, 2, dtype=np.int64)
    return sp.csr_matrix((data, cols, indptr), shape=(m, n))


def laplacian(graph: MeasurementGraph, weight: np.ndarray | None = None) -> sp.csr_matrix:
    """Weighted graph Laplacian ``A^T W A`` (N x N), parallel edges summed.

    Parameters
    ----------
    graph : MeasurementGraph
    weight : (M,) float64, optional
        Edge weights; default ``graph.weight``.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (N, N), float64

    Examples
    --------
    >>> g = MeasurementGraph(("a", "b", "c"), np.array([0, 1]), np.array([1, 2]),
    ...                      np.zeros(2), np.array([1.0, 2.0]))
    >>> laplacian(g).toarray()
    array([[ 1., -1.,  0.],
           [-1.,  3., -2.],
           [ 0., -2.,  2.]])
    """
    n = graph.num_cameras
    w = np.asarray(graph.weight if weight is None else weight, dtype=np.float64)
    s = np.asarray(graph.source, dtype=np.int64)
    t = np.asarray(graph.target, dtype=np.int64)
    deg = np.bincount(s, weights=w, minlength=n) + np.bincount(t, weights=w, minlength=n)
    rows = np.concatenate([s, t, np.arange(n)])
    cols = np.concatenate([t, s, np.arange(n)])
    data = np.concatenate([-w, -w, deg])
    lap = sp.csr_matrix((data, (rows, cols)), shape=(n, n))
    lap.sum_duplicates()
    return lap


@dataclass(frozen=True)
class Adjacency:
    """Undirected CSR adjacency with edge ids: the neighbours of node ``v`` are
    ``nbr[ptr[v]:ptr[v+1]]``, reached through edges ``eid[ptr[v]:ptr[v+1]]``.

    Attributes
    ----------
    ptr : (N + 1,) int64
    nbr : (2M,) int64
        Neighbour node indices.
    eid : (2M,) int64
        Edge index of each adjacency entry (each edge appears twice, once per end).
    """

    ptr: np.ndarray
    nbr: np.ndarray
    eid: np.ndarray


def adjacency(graph: MeasurementGraph) -> Adjacency:
    """CSR adjacency of the undirected graph with the edge id of every entry.

    Neighbours of each node are sorted by edge index (stable), so results are deterministic.

    Examples
    --------
    >>> g = MeasurementGraph(("a", "b", "c"), np.array([0, 1]), np.array([1, 2]),
    ...                      np.zeros(2), np.ones(2))
    >>> adj = adjacency(g)
    >>> adj.nbr[adj.ptr[1]:adj.ptr[2]].tolist(), adj.eid[adj.ptr[1]:adj.ptr[2]].tolist()
    ([0, 2], [0, 1])
    """
    ptr, nbr, eid = _adjacency_arrays(
        graph.num_cameras,
        np.asarray(graph.source, dtype=np.int64),
        np.asarray(graph.target, dtype=np.int64),
    )
    return Adjacency(ptr=ptr, nbr=nbr, eid=eid)


@numba.njit(cache=True, nogil=True)
def _adjacency_arrays(n, source, target):
    """Counting sort of the 2M edge ends by node, in edge order within each node."""
    m = source.shape[0]
    ptr = np.zeros(n + 1, dtype=np.int64)
    for e in range(m):
        ptr[source[e] + 1] += 1
        ptr[target[e] + 1] += 1
    for v in range(n):
        ptr[v + 1] += ptr[v]
    fill = ptr[:-1].copy()
    nbr = np.empty(2 * m, dtype=np.int64)
    eid = np.empty(2 * m, dtype=np.int64)
    for e in range(m):
        a = source[e]
        b = target[e]
        k = fill[a]
        nbr[k] = b
        eid[k] = e
        fill[a] = k + 1
        k = fill[b]
        nbr[k] = a
        eid[k] = e
        fill[b] = k + 1
    return ptr, nbr, eid


def connected_components(graph: MeasurementGraph) -> tuple[int, np.ndarray]:
    """Connected components of the undirected view graph.

    Returns
    -------
    count : int
    labels : (N,) int32
        Component of each node, numbered by first appearance: component 0 contains node 0,
        the next new label goes to the lowest-index node not yet labelled, and so on.

    Examples
    --------
    >>> g = MeasurementGraph(tuple("abcde"), np.array([3, 1]), np.array([4, 2]),
    ...                      np.zeros(2), np.ones(2))
    >>> count, labels = connected_components(g)
    >>> count, labels.tolist()
    (3, [0, 1, 1, 2, 2])
    """
    n = graph.num_cameras
    if n == 0:
        return 0, np.zeros(0, dtype=np.int32)
    # Union-find over the edge arrays (compiled): no sparse matrix to build, which was most
    # of the time of a whole estimate on small graphs (0.24 of 1.5 ms for 9 cameras).
    labels = _component_labels(
        n, np.asarray(graph.source, dtype=np.int64), np.asarray(graph.target, dtype=np.int64)
    )
    return int(labels.max()) + 1, labels


@numba.njit(cache=True, nogil=True)
def union_find_root(parent, x):
    """Union-find root of ``x`` with path compression (also used by pipeline.graph.trees)."""
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:  # path compression
        parent[x], x = root, parent[x]
    return root


@numba.njit(cache=True, nogil=True)
def _component_labels(n, source, target):
    """Component labels numbered by first appearance (lowest node index first)."""
    parent = np.arange(n)
    for e in range(source.shape[0]):
        a = union_find_root(parent, source[e])
        b = union_find_root(parent, target[e])
        if a != b:
            if a < b:
                parent[b] = a
            else:
                parent[a] = b
    labels = np.full(n, -1, dtype=np.int32)
    root_label = np.full(n, -1, dtype=np.int32)
    count = 0
    for v in range(n):
        r = union_find_root(parent, v)
        if root_label[r] < 0:
            root_label[r] = count
            count += 1
        labels[v] = root_label[r]
    return labels


def subgraph(
    graph: MeasurementGraph, nodes: np.ndarray, anchor: int | None = None
) -> tuple[MeasurementGraph, np.ndarray, np.ndarray]:
    """The subgraph induced by ``nodes``, relabelled ``0..len(nodes)-1`` in the given order.

    Parameters
    ----------
    graph : MeasurementGraph
    nodes : (n,) int
        Node indices of ``graph`` to keep (distinct).
    anchor : int, optional
        Anchor as an index of ``graph``; must be in ``nodes``. Default: ``nodes[0]``.

    Returns
    -------
    sub : MeasurementGraph
        Edges with both ends in ``nodes``, orientation and measurement kept.
    node_map : (n,) int64
        ``node_map[i]`` is the index in ``graph`` of node ``i`` of ``sub``.
    edge_map : (m,) int64
        ``edge_map[j]`` is the index in ``graph`` of edge ``j`` of ``sub``.

    Examples
    --------
    >>> g = MeasurementGraph(tuple("abcd"), np.array([0, 2]), np.array([1, 3]),
    ...                      np.array([0.1, 0.2]), np.ones(2))
    >>> sub, nmap, emap = subgraph(g, np.array([2, 3]))
    >>> sub.camera_ids, sub.source.tolist(), sub.target.tolist(), emap.tolist()
    (('c', 'd'), [0], [1], [1])
    """
    nodes = np.asarray(nodes, dtype=np.int64)
    local = np.full(graph.num_cameras, -1, dtype=np.int64)
    local[nodes] = np.arange(nodes.size)
    ls = local[graph.source]
    lt = local[graph.target]
    keep = np.flatnonzero((ls >= 0) & (lt >= 0))
    if anchor is None:
        anchor_local = 0
    else:
        anchor_local = int(local[anchor])
        if anchor_local < 0:
            raise InputError(f"anchor {anchor} is not among the subgraph's nodes")
    sub = MeasurementGraph(
        camera_ids=tuple(graph.camera_ids[i] for i in nodes),
        source=ls[keep].astype(np.int32),
        target=lt[keep].astype(np.int32),
        eta_rad=np.asarray(graph.eta_rad, dtype=np.float64)[keep],
        weight=np.asarray(graph.weight, dtype=np.float64)[keep],
        anchor=anchor_local,
    )
    return sub, nodes, keep.astype(np.int64)


@numba.njit(cache=True, nogil=True)
def bfs_arrays(ptr, nbr, eid, root, edge_allowed):
    n = ptr.shape[0] - 1
    order = np.empty(n, dtype=np.int64)
    parent = np.full(n, -1, dtype=np.int64)
    parent_edge = np.full(n, -1, dtype=np.int64)
    depth = np.full(n, -1, dtype=np.int64)
    depth[root] = 0
    order[0] = root
    head = 0
    tail = 1
    while head < tail:
        v = order[head]
        head += 1
        for k in range(ptr[v], ptr[v + 1]):
            e = eid[k]
            if not edge_allowed[e]:
                continue
            u = nbr[k]
            if depth[u] < 0:
                depth[u] = depth[v] + 1
                parent[u] = v
                parent_edge[u] = e
                order[tail] = u
                tail += 1
    return order[:tail], parent, parent_edge, depth


def bfs_order(
    adj: Adjacency, root: int, edge_allowed: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Breadth-first search from ``root`` over the allowed edges (compiled with numba).

    Parameters
    ----------
    adj : Adjacency
    root : int
    edge_allowed : (M,) bool, optional
        Edges the search may use; default all.

    Returns
    -------
    order : (n_reached,) int64
        Reached nodes in BFS order, ``order[0] == root``; parents come before children.
    parent : (N,) int64
        BFS parent of each node, -1 for the root and for unreached nodes.
    parent_edge : (N,) int64
        Edge from each node to its parent, -1 for the root and unreached nodes.
    depth : (N,) int64
        Hop distance from the root, -1 if unreached.

    Examples
    --------
    >>> g = MeasurementGraph(tuple("abcd"), np.array([0, 1, 2]), np.array([1, 2, 0]),
    ...                      np.zeros(3), np.ones(3))
    >>> order, parent, pe, depth = bfs_order(adjacency(g), 0)
    >>> order.tolist(), parent.tolist(), pe.tolist(), depth.tolist()
    ([0, 1, 2], [-1, 0, 0, -1], [-1, 0, 2, -1], [0, 1, 1, -1])
    """
    m = adj.eid.shape[0] // 2
    if edge_allowed is None:
        edge_allowed = np.ones(m, dtype=np.bool_)
    return bfs_arrays(adj.ptr, adj.nbr, adj.eid, int(root), np.asarray(edge_allowed, dtype=np.bool_))


def to_networkx(graph: MeasurementGraph):
    """A ``networkx.MultiGraph`` view for small inputs (reports, tests), not for the core.

    Nodes are the camera ids; each edge keeps its index ``key``, its orientation
    (``source``, ``target`` ids), ``eta_rad`` and ``weight`` (pass ``weight="weight"`` to
    networkx algorithms).

    Examples
    --------
    >>> g = MeasurementGraph(("a", "b"), np.array([0]), np.array([1]),
    ...                      np.array([0.5]), np.array([2.0]))
    >>> nxg = to_networkx(g)
    >>> nxg.edges["a", "b", 0]["eta_rad"], nxg.edges["a", "b", 0]["source"]
    (0.5, 'a')
    """
    import networkx as nx

    g = nx.MultiGraph()
    ids = graph.camera_ids
    g.add_nodes_from(ids)
    for e in range(graph.num_edges):
        s, t = ids[int(graph.source[e])], ids[int(graph.target[e])]
        g.add_edge(
            s,
            t,
            key=e,
            source=s,
            target=t,
            eta_rad=float(graph.eta_rad[e]),
            weight=float(graph.weight[e]),
        )
    return g
