"""Cycle bases of the view graph as sparse integer matrices ``R`` (paper Sec. 2, 6, Lemma 6.1).

A cycle ``h`` is stored as its row vector ``r_h``: ``+1`` on an edge crossed along its
orientation, ``-1`` against it, 0 elsewhere (CONVENTIONS.md). ``R`` stacks ``M - N + 1`` such
rows; ``R A = 0``. Two constructions, both from a spanning tree ``T``:

- :func:`fundamental_cycles` (Sec. 6.0.0.1): row ``i`` closes the non-tree edge ``e_i``
  through the tree.
- :func:`minimal_cycles` (Sec. 6.0.0.2), for general graphs: repeatedly, among all cycles
  made of tree edges, already chosen edges and exactly one new edge, take a shortest one.

In both, row ``i`` crosses its own new edge ``e_i`` forwards (``r_i(e_i) = +1``) and uses
only tree edges and ``e_1 .. e_{i-1}``, so the columns of the new edges, in selection order,
form a unit lower-triangular block: ``R = [R_T | L]`` with ``L`` unit lower-triangular. That
makes ``R`` a Z-basis of the cycle space (Lemma 6.1: ``R`` has full row rank and every integer
cycle vector ``r`` equals ``c R`` with the integer ``c`` read off, by forward substitution,
from ``r``'s entries on the new edges), and makes the sequential K assignment of Algorithm 2
a unit lower-triangular solve (:func:`pipeline.so2.two_step.k_from_cycles`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp

from pipeline.graph.arrays import Adjacency, adjacency, bfs_arrays
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import SpanningTree

__all__ = ["CycleBasis", "fundamental_cycles", "minimal_cycles"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CycleBasis:
    """A Z-basis of the cycle space, one row per non-tree edge.

    Attributes
    ----------
    kind : str
        ``"fundamental"`` or ``"minimal"``.
    R : scipy.sparse.csr_matrix, shape (M - N + 1, M), int32
        Cycle row vectors (+1 along, -1 against the edge orientation).
    new_edge : (M - N + 1,) int64
        ``e_i``, the edge row ``i`` adds to the tree and earlier rows; ``R[i, e_i] = +1``.
    lengths : (M - N + 1,) int64
        Number of edges of each cycle.
    tree : SpanningTree
        The tree the basis was built from.
    """

    kind: str
    R: sp.csr_matrix
    new_edge: np.ndarray
    lengths: np.ndarray
    tree: SpanningTree

    @property
    def num_cycles(self) -> int:
        return int(self.new_edge.shape[0])

    @property
    def max_length(self) -> int:
        """``||R||_inf``, the longest cycle (Remark 5.1: K is right if this < pi/eps_bar)."""
        return int(self.lengths.max()) if self.lengths.size else 0


# --- fundamental cycles (Sec. 6.0.0.1) ------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _tree_cycle_length(source, target, parent, depth, e):
    a = source[e]
    b = target[e]
    ln = 1
    while a != b:
        if depth[a] >= depth[b]:
            a = parent[a]
        else:
            b = parent[b]
        ln += 1
    return ln


@numba.njit(cache=True, nogil=True)
def _write_tree_row(source, parent, parent_edge, depth, target, e, cols, vals, nnz):
    """Write the row of ``e`` closed through the tree at ``cols/vals[nnz:]``; return the end.

    The cycle goes s -> t along e, then t -> s through the tree. Walking up from a node x on
    the t side crosses parent_edge[x] from x to its parent: +1 iff x is that edge's source.
    On the s side the walk goes down (parent to x): the sign flips.
    """
    cols[nnz] = e
    vals[nnz] = 1
    nnz += 1
    a = source[e]
    b = target[e]
    while a != b:
        if depth[a] >= depth[b]:
            pe = parent_edge[a]
            cols[nnz] = pe
            vals[nnz] = -1 if source[pe] == a else 1
            a = parent[a]
        else:
            pe = parent_edge[b]
            cols[nnz] = pe
            vals[nnz] = 1 if source[pe] == b else -1
            b = parent[b]
        nnz += 1
    return nnz


@numba.njit(cache=True, nogil=True)
def _fundamental_rows(source, target, parent, parent_edge, depth, candidates):
    c = candidates.shape[0]
    lengths = np.empty(c, dtype=np.int64)
    for i in range(c):
        lengths[i] = _tree_cycle_length(source, target, parent, depth, candidates[i])
    ptr = np.zeros(c + 1, dtype=np.int64)
    for i in range(c):
        ptr[i + 1] = ptr[i] + lengths[i]
    cols = np.empty(ptr[c], dtype=np.int64)
    vals = np.empty(ptr[c], dtype=np.int32)
    for i in range(c):
        _write_tree_row(
            source, parent, parent_edge, depth, target, candidates[i], cols, vals, ptr[i]
        )
    return ptr, cols, vals, lengths


def fundamental_cycles(graph: MeasurementGraph, tree: SpanningTree) -> CycleBasis:
    """The T-fundamental cycles (Sec. 6.0.0.1), rows in increasing non-tree edge index.

    Memory is the total cycle length, which grows like ``N^{3/2}`` on grids with a BFS tree:
    the Tree-algorithm itself never builds this matrix (it uses eq. 20 instead).

    Examples
    --------
    The 3-ring 0 -> 1 -> 2 -> 0 with the tree {(0,1), (2,0)}: the cycle closes (1,2).

    >>> from pipeline.graph.trees import bfs_tree
    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 1, 2]), np.array([1, 2, 0]),
    ...                      np.zeros(3), np.ones(3))
    >>> basis = fundamental_cycles(g, bfs_tree(g))
    >>> basis.R.toarray(), basis.new_edge.tolist()
    (array([[1, 1, 1]], dtype=int32), [1])
    """
    candidates = np.flatnonzero(~tree.edge_mask).astype(np.int64)
    ptr, cols, vals, lengths = _fundamental_rows(
        np.asarray(graph.source, dtype=np.int64),
        np.asarray(graph.target, dtype=np.int64),
        tree.parent,
        tree.parent_edge,
        tree.depth,
        candidates,
    )
    R = sp.csr_matrix((vals, cols, ptr), shape=(candidates.size, graph.num_edges))
    R.sort_indices()
    return CycleBasis("fundamental", R, candidates, lengths, tree)


# --- T-minimal cycles (Sec. 6.0.0.2) ---------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _heap_push(heap, size, item):
    if size == heap.shape[0]:
        bigger = np.empty(2 * heap.shape[0] + 16, dtype=np.int64)
        bigger[:size] = heap[:size]
        heap = bigger
    i = size
    heap[i] = item
    while i > 0:
        p = (i - 1) >> 1
        if heap[p] <= heap[i]:
            break
        heap[p], heap[i] = heap[i], heap[p]
        i = p
    return heap, size + 1


@numba.njit(cache=True, nogil=True)
def _heap_pop(heap, size):
    top = heap[0]
    size -= 1
    heap[0] = heap[size]
    i = 0
    while True:
        lo = 2 * i + 1
        if lo >= size:
            break
        if lo + 1 < size and heap[lo + 1] < heap[lo]:
            lo += 1
        if heap[i] <= heap[lo]:
            break
        heap[i], heap[lo] = heap[lo], heap[i]
        i = lo
    return top, size


@numba.njit(cache=True, nogil=True)
def _bfs_ball(ptr, nbr, eid, in_h, root, radius, stamp, cur, dist, pred_e, pred_v, queue, goal):
    """BFS in H from ``root`` to depth ``radius``; stops early when ``goal`` is reached.

    Returns (number of nodes in ``queue``, distance of ``goal`` or -1).
    """
    stamp[root] = cur
    dist[root] = 0
    pred_e[root] = -1
    queue[0] = root
    head = 0
    tail = 1
    if root == goal:
        return tail, 0
    while head < tail:
        x = queue[head]
        head += 1
        dx = dist[x]
        if dx >= radius:
            continue
        for k in range(ptr[x], ptr[x + 1]):
            e = eid[k]
            if not in_h[e]:
                continue
            y = nbr[k]
            if stamp[y] == cur:
                continue
            stamp[y] = cur
            dist[y] = dx + 1
            pred_e[y] = e
            pred_v[y] = x
            queue[tail] = y
            tail += 1
            if y == goal:
                return tail, dx + 1
    return tail, -1


@numba.njit(cache=True, nogil=True)
def _grow(cols, vals, nnz, extra):
    size = 2 * cols.shape[0] + extra
    c2 = np.empty(size, dtype=np.int64)
    v2 = np.empty(size, dtype=np.int32)
    c2[:nnz] = cols[:nnz]
    v2[:nnz] = vals[:nnz]
    return c2, v2


@numba.njit(cache=True, nogil=True)
def _minimal_cycles(n, source, target, ptr, nbr, eid, tree_mask, exact_max, root):
    m = source.shape[0]
    big = np.int64(1) << 40
    in_h = tree_mask.copy()
    key = np.full(m, big, dtype=np.int64)
    n_cand = 0
    for e in range(m):
        if not in_h[e]:
            n_cand += 1
    # BFS workspaces: two independent stamp sets for the two balls of an update.
    # (int32 where the values allow: half the memory traffic of these random accesses.)
    stamp_a = np.zeros(n, dtype=np.int64)
    dist_a = np.zeros(n, dtype=np.int32)
    pe_a = np.zeros(n, dtype=np.int64)
    pv_a = np.zeros(n, dtype=np.int32)
    q_a = np.zeros(n, dtype=np.int32)
    stamp_b = np.zeros(n, dtype=np.int64)
    dist_b = np.zeros(n, dtype=np.int32)
    pe_b = np.zeros(n, dtype=np.int64)
    pv_b = np.zeros(n, dtype=np.int32)
    q_b = np.zeros(n, dtype=np.int32)
    cur_a = 0
    cur_b = 0
    heap = np.empty(max(16, 2 * n_cand), dtype=np.int64)
    hsize = 0
    # Output, in selection order.
    new_edge = np.empty(n_cand, dtype=np.int64)
    lengths = np.empty(n_cand, dtype=np.int64)
    cap = 4 * n_cand + 16
    cols = np.empty(cap, dtype=np.int64)
    vals = np.empty(cap, dtype=np.int32)
    nnz = 0
    n_done = 0
    level = 1
    n_sweeps = 0
    tree_mode = False
    t_parent = np.zeros(1, dtype=np.int64)
    t_pe = np.zeros(1, dtype=np.int64)
    t_depth = np.zeros(1, dtype=np.int64)
    t_order = np.zeros(0, dtype=np.int64)
    t_pos = 0
    while n_done < n_cand:
        # Pop the smallest valid key not above the level (lazy deletion of stale entries).
        popped = -1
        while hsize > 0:
            item = heap[0]
            k_item = item // m
            f = item - k_item * m
            if in_h[f] or key[f] != k_item:
                item, hsize = _heap_pop(heap, hsize)
                continue
            if k_item > level:
                break
            item, hsize = _heap_pop(heap, hsize)
            popped = f
            break
        if popped < 0 and level >= exact_max:
            # Past exact_max (Deviation in minimal_cycles): close the remaining candidate with
            # the shortest path in one BFS tree of H (built once), then keep updating so that
            # cycles it makes short again are taken exactly first.
            if not tree_mode:
                tree_mode = True
                _, t_parent, t_pe, t_depth = bfs_arrays(ptr, nbr, eid, root, in_h)
                rest = np.flatnonzero(~in_h)
                t_len = np.empty(rest.shape[0], dtype=np.int64)
                for i in range(rest.shape[0]):
                    t_len[i] = _tree_cycle_length(source, target, t_parent, t_depth, rest[i])
                t_order = rest[np.argsort(t_len, kind="mergesort")]
                t_pos = 0
            while in_h[t_order[t_pos]]:
                t_pos += 1
            f = t_order[t_pos]
            t_pos += 1
            lam = _tree_cycle_length(source, target, t_parent, t_depth, f)
            if nnz + lam > cols.shape[0]:
                cols, vals = _grow(cols, vals, nnz, lam)
            nnz = _write_tree_row(source, t_parent, t_pe, t_depth, target, f, cols, vals, nnz)
        elif popped < 0:
            # Sweep: exact lengths of all remaining candidates up to depth d (lambda <= d+1),
            # d growing by half each time (1, 2, 3, 5, 8, 12, ...) up to exact_max - 1; then
            # every candidate with lambda <= level = d + 1 has its exact key.
            n_sweeps += 1
            found = False
            while not found and level < exact_max:
                d = min(max(level, (3 * (level - 1)) // 2), exact_max - 1)
                for g in range(m):
                    if in_h[g]:
                        continue
                    cur_a += 1
                    _, dd = _bfs_ball(
                        ptr,
                        nbr,
                        eid,
                        in_h,
                        target[g],
                        d,
                        stamp_a,
                        cur_a,
                        dist_a,
                        pe_a,
                        pv_a,
                        q_a,
                        source[g],
                    )
                    if dd >= 0:
                        key[g] = dd + 1
                        heap, hsize = _heap_push(heap, hsize, (dd + 1) * m + g)
                        found = True
                level = d + 1
            continue
        else:
            f = popped
            lam = key[f]
            # The shortest path t(f) -> s(f) in H; the cycle is s -> t along f, then that path.
            cur_a += 1
            _, dd = _bfs_ball(
                ptr,
                nbr,
                eid,
                in_h,
                target[f],
                lam - 1,
                stamp_a,
                cur_a,
                dist_a,
                pe_a,
                pv_a,
                q_a,
                source[f],
            )
            if dd != lam - 1:
                raise RuntimeError("minimal cycles: key out of date (internal error)")
            if nnz + lam > cols.shape[0]:
                cols, vals = _grow(cols, vals, nnz, lam)
            cols[nnz] = f
            vals[nnz] = 1
            nnz += 1
            x = source[f]
            tf = target[f]
            while x != tf:
                e = pe_a[x]
                p = pv_a[x]
                # The walk goes ... p -> x ... (towards s(f)): +1 iff p is e's source.
                cols[nnz] = e
                vals[nnz] = 1 if source[e] == p else -1
                nnz += 1
                x = p
        new_edge[n_done] = f
        lengths[n_done] = lam
        n_done += 1
        in_h[f] = True
        # Update: a candidate g = (x, y) whose cycle now gets to length <= level passes
        # through f with x within level-2 of one end of f and y within level-2 of the other.
        r = level - 2
        if r < 0:
            continue
        cur_a += 1
        na, _ = _bfs_ball(
            ptr, nbr, eid, in_h, source[f], r, stamp_a, cur_a, dist_a, pe_a, pv_a, q_a, -1
        )
        cur_b += 1
        _, _ = _bfs_ball(
            ptr, nbr, eid, in_h, target[f], r, stamp_b, cur_b, dist_b, pe_b, pv_b, q_b, -1
        )
        for ia in range(na):
            xa = q_a[ia]
            for k in range(ptr[xa], ptr[xa + 1]):
                g = eid[k]
                if in_h[g]:
                    continue
                y = nbr[k]
                if stamp_b[y] != cur_b:
                    continue
                lam_g = dist_a[xa] + dist_b[y] + 2
                if lam_g < key[g]:
                    key[g] = lam_g
                    heap, hsize = _heap_push(heap, hsize, lam_g * m + g)
    ptr_out = np.zeros(n_cand + 1, dtype=np.int64)
    for i in range(n_cand):
        ptr_out[i + 1] = ptr_out[i] + lengths[i]
    return ptr_out, cols[:nnz].copy(), vals[:nnz].copy(), new_edge, lengths, n_sweeps


def minimal_cycles(
    graph: MeasurementGraph,
    tree: SpanningTree,
    adj: Adjacency | None = None,
    *,
    exact_max_length: int = 12,
) -> CycleBasis:
    """The T-minimal cycles (Sec. 6.0.0.2) of a general graph, in selection order.

    Each step takes, among all cycles made of edges of ``H = T + {e_1..e_i}`` plus exactly
    one edge ``g`` outside ``H``, one of least length ``lambda(g) = d_H(s_g, t_g) + 1``
    (ties: smallest edge index), then adds ``g`` to ``H``. Exactly this greedy, computed
    incrementally (compiled with numba):

    - Keys. Every candidate ``g`` has a key ``key[g] >= lambda(g)``; a heap orders them.
      Adding edges to ``H`` only shortens distances, so keys can only go stale upwards.
    - Invariant at level ``L``: every candidate with ``lambda(g) <= L`` has
      ``key[g] = lambda(g)``. So when the smallest key ``k <= L`` is popped, ``k`` is exact
      and no candidate is shorter: the greedy choice.
    - Keeping it. When ``f = (a, b)`` joins ``H``, a candidate ``g = (x, y)`` whose length
      drops to ``lambda' <= L`` has a new shortest cycle through ``f``, of length
      ``d(x, a) + d(b, y) + 2`` with both distances ``<= L - 2``: breadth-first balls of
      radius ``L - 2`` around ``a`` and ``b`` find every such ``g`` with its exact new length
      (other walks through them only give upper bounds).
    - Advancing. When no key ``<= L`` is left, no candidate has ``lambda <= L``; a sweep
      computes ``lambda`` exactly for every candidate with ``lambda <= d + 1`` (one BFS of
      depth ``d`` each), which re-establishes the invariant at the new level ``L = d + 1``.
      ``d`` grows by about half per sweep (1, 2, 3, 4, 6, 9, ...), so there are few sweeps,
      and the updates use radius ``L - 2`` in between.

    Deviation: beyond ``exact_max_length`` (``SO2Config.minimal_exact_max_length``). Once
    no candidate closes a cycle of at most that length, the remaining candidate with the
    shortest cycle through one breadth-first tree of ``H`` (built then, rooted at the anchor)
    is closed through that tree; the updates go on, so any cycle this makes short again
    (``<= exact_max_length``) is taken exactly before the next tree closure. Each row still
    uses only edges of ``H`` and its own new edge, so the basis keeps its unit
    lower-triangular structure (a Z-basis), but the long cycles are tree paths, not
    shortest ones. Why: exact global minima at every long level need, per level, a
    breadth-first search per remaining candidate whose balls cover most of the graph; random
    geometric graphs have faces of length 100 and more around their sparse patches (77 s for
    20 000 cameras with the exact rule throughout, 4 minutes for 100 000 even with a lazy
    exact variant). Below the threshold the construction is exactly the paper's; cycles that
    long carry no guarantee of Remark 5.1 for any useful noise level (``eps_bar * length >=
    pi``). Test: ``tests/pipeline/test_cycles.py::test_long_cycles_past_the_exact_threshold``.

    Note that the selected lengths need not be non-decreasing: closing a long cycle can
    create a short one next to it, which the greedy takes next (a plain sweep in rounds of
    increasing length would miss that). Cost: one bounded BFS per candidate per level plus
    two balls per selected edge, fast when cycles are short (grids, lattices, geometric
    graphs); one level per distinct cycle length in the worst case.

    Parameters
    ----------
    graph : MeasurementGraph
        Connected; parallel edges allowed (they close cycles of length 2).
    tree : SpanningTree
    adj : Adjacency, optional
        Precomputed :func:`pipeline.graph.arrays.adjacency` of ``graph``.
    exact_max_length : int
        Longest cycle length (edges) up to which the greedy is exact (Deviation above).

    Examples
    --------
    Two triangles sharing the edge (1, 2). The BFS tree from 0 is {(0,1), (0,2), (1,3)};
    edge (2,3) first closes a 4-cycle through the tree, then a triangle once (1,2) is chosen.

    >>> from pipeline.graph.trees import bfs_tree
    >>> s, t = np.array([0, 0, 1, 1, 2]), np.array([1, 2, 2, 3, 3])
    >>> g = MeasurementGraph(tuple("abcd"), s, t, np.zeros(5), np.ones(5))
    >>> basis = minimal_cycles(g, bfs_tree(g))
    >>> basis.new_edge.tolist(), basis.lengths.tolist()
    ([2, 4], [3, 3])
    >>> basis.R.toarray()
    array([[ 1, -1,  1,  0,  0],
           [ 0,  0,  1, -1,  1]], dtype=int32)
    """
    adj = adjacency(graph) if adj is None else adj
    ptr, cols, vals, new_edge, lengths, n_sweeps = _minimal_cycles(
        graph.num_cameras,
        np.asarray(graph.source, dtype=np.int64),
        np.asarray(graph.target, dtype=np.int64),
        adj.ptr,
        adj.nbr,
        adj.eid,
        np.asarray(tree.edge_mask, dtype=np.bool_),
        int(exact_max_length),
        int(tree.root),
    )
    R = sp.csr_matrix((vals, cols, ptr), shape=(new_edge.size, graph.num_edges))
    R.sort_indices()
    logger.debug("minimal cycles: %d cycles, %d sweeps", new_edge.size, n_sweeps)
    return CycleBasis("minimal", R, new_edge, lengths, tree)
