"""The Minimal cycles-algorithm (paper Sec. 6.2, Algorithm 2) as message passing.

Agents are the cameras (``0 .. N-1``) and one agent per T-minimal cycle ``h_i`` (agent
``N + i``), as in Sec. 6.2 ("an agent is associated with each cycle, and it must know all
the measurements along the edges of its cycle"). What each holds at the start:

- camera v: the measurements ``eta_e`` of its incident edges and, for each edge it is the
  source of, the cycle agents whose cycle contains it;
- cycle agent i: its row ``r_i`` (edges, signs), its own new edge ``e_i``
  (``r_i(e_i) = +1``), and which earlier cycle owns each of its other non-tree edges
  (the T-minimal cycle set is Algorithm 2's input, line 3).

Stage "k" (Algorithm 2, steps A and B):

1. Measurements: for each edge ``e`` of each cycle ``h_i``, camera ``s(e)`` sends ``eta_e``
   to agent ``i`` (one message per edge of each cycle: ``sum_i |h_i|`` messages).
2. Agent ``i`` waits for exactly these messages and for ``K_{e_j}`` from the agent of every
   earlier cycle ``h_j`` whose new edge ``e_j`` lies on ``h_i`` (Algorithm 2, line 6), then
   sets ``b_i = -q(r_i eta)`` and ``K_{e_i} = b_i - sum_j r_i(e_j) K_{e_j}``, and sends it to
   every later cycle agent containing ``e_i`` and to both ends of ``e_i`` (for step C).

Rounds follow the longest dependency chain of cycles (reported as
``dependency_chain_length``, in cycles): without faults the stage takes exactly
``chain + 1`` rounds, one for the measurements and one per level of the chain (each level's
K messages go to the next level's agents and to the cameras in the same round).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from pipeline.distributed.simulator import Clock, csr_index, expand_ranges, run_dataflow
from pipeline.distributed.tree_algorithm import KStage
from pipeline.geometry.angles import q
from pipeline.graph.cycles import CycleBasis
from pipeline.graph.measurement_graph import MeasurementGraph

__all__ = ["dependency_levels", "minimal_cycles_k"]


def _row_of_nnz(R: sp.csr_matrix) -> np.ndarray:
    return np.repeat(np.arange(R.shape[0], dtype=np.int64), np.diff(R.indptr))


def _dependencies(basis: CycleBasis, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Per nonzero ``j`` of ``R``: the cycle owning its edge (-1: tree edge), and a mask of
    the nonzeros that are another cycle's new edge (Algorithm 2, line 6's ``e_j``)."""
    R = basis.R
    owner = np.full(m, -1, dtype=np.int64)
    owner[basis.new_edge] = np.arange(basis.num_cycles)
    own = owner[R.indices]
    dep = (own >= 0) & (own != _row_of_nnz(R))
    return own, dep


def dependency_levels(basis: CycleBasis, m: int) -> np.ndarray:
    """Level of each cycle in the dependency DAG: 0 when it needs no other cycle's K, else
    ``1 + max`` over the cycles it waits for. ``levels.max() + 1`` is the longest chain."""
    own, dep = _dependencies(basis, m)
    row = _row_of_nnz(basis.R)
    a, b = own[dep], row[dep]  # a must come before b (a < b in selection order)
    level = np.zeros(basis.num_cycles, dtype=np.int64)
    if a.size == 0:
        return level
    # Cycles are in selection order (a < b): one pass over the dependencies sorted by b.
    order = np.argsort(b, kind="stable")
    a, b = a[order], b[order]
    ptr = np.searchsorted(b, np.arange(basis.num_cycles + 1))
    for i in np.unique(b).tolist():
        level[i] = level[a[ptr[i] : ptr[i + 1]]].max() + 1
    return level


def minimal_cycles_k(graph: MeasurementGraph, basis: CycleBasis, clock: Clock) -> KStage:
    """Algorithm 2, steps A-B by messages (module notes).

    Parameters
    ----------
    graph : MeasurementGraph
    basis : CycleBasis
        The T-minimal cycles (:func:`pipeline.graph.cycles.minimal_cycles`), rows in selection
        order, each crossing its new edge forwards.
    clock : Clock

    Returns
    -------
    KStage
        ``k_hat`` equals :func:`pipeline.so2.two_step.k_from_cycles` exactly when complete;
        ``extra["dependency_chain_length"]`` is the longest chain of cycles.
    """
    n, m = graph.num_cameras, graph.num_edges
    s = np.asarray(graph.source, dtype=np.int64)
    t = np.asarray(graph.target, dtype=np.int64)
    eta = np.asarray(graph.eta_rad, dtype=np.float64)
    R = basis.R
    c = basis.num_cycles
    nnz = R.nnz
    cols = R.indices.astype(np.int64)
    sign = R.data.astype(np.int64)
    row = _row_of_nnz(R)
    own, dep = _dependencies(basis, m)
    dep_nnz = np.flatnonzero(dep)
    d = dep_nnz.size
    ei = basis.new_edge.astype(np.int64)
    cyc = n + np.arange(c, dtype=np.int64)
    # Messages: [0, nnz) eta of each cycle edge, s(e) -> cycle; [nnz, nnz + d) K from the
    # owning cycle to each cycle that waits for it; then K_{e_i} to s(e_i) and to t(e_i).
    src = np.concatenate([s[cols], n + own[dep_nnz], cyc, cyc])
    dst = np.concatenate([n + row, n + row[dep_nnz], s[ei], t[ei]])
    n_agents = n + c
    value = np.full(src.shape[0], np.nan)
    out_ptr, out_ids = csr_index(src, n_agents)
    dep_msg = np.full(nnz, -1, dtype=np.int64)
    dep_msg[dep_nnz] = nnz + np.arange(d)
    k_cycle = np.zeros(c, dtype=np.int64)
    nnz_ids = np.arange(nnz, dtype=np.int64)

    def on_ready(agents: np.ndarray) -> None:
        cams = agents[agents < n]
        if cams.size:  # the measurements each camera sends (round 0: all cameras)
            msgs = expand_ranges(out_ptr, out_ids, cams)
            value[msgs] = eta[cols[msgs]]
        i = agents[agents >= n] - n
        if i.size == 0:
            return
        j = expand_ranges(R.indptr, nnz_ids, i)
        lengths = R.indptr[i + 1] - R.indptr[i]
        ptr = np.concatenate([[0], np.cumsum(lengths)])
        # r_i eta in R's nonzero order, summed in sequence (as R @ eta is): same bits.
        prod = R.data[j].astype(np.float64) * value[j]
        r_eta = sp.csr_matrix(
            (prod, np.zeros(j.size, dtype=np.int64), ptr), shape=(i.size, 1)
        ) @ np.ones(1)
        b = -q(r_eta)
        k_in = np.where(dep_msg[j] >= 0, np.rint(np.nan_to_num(value[dep_msg[j]])), 0)
        acc = np.add.reduceat(sign[j] * k_in.astype(np.int64), ptr[:-1])
        k = np.asarray(b, dtype=np.int64) - acc
        k_cycle[i] = k
        msgs = expand_ranges(out_ptr, out_ids, agents[agents >= n])
        value[msgs] = k_cycle[src[msgs] - n]

    ready0 = np.zeros(n_agents, dtype=bool)
    ready0[:n] = True

    def describe(never: np.ndarray) -> str:
        waits = never[(never >= nnz) & (never < nnz + d)]
        parts = []
        if waits.size:
            pairs = np.stack([own[dep_nnz[waits - nnz]], row[dep_nnz[waits - nnz]]], axis=1)
            shown = ", ".join(f"h_{b + 1} never heard K from h_{a + 1}" for a, b in pairs[:5])
            parts.append(f"{waits.size} cycle-to-cycle K message(s): {shown}")
        gathers = never[never < nnz]
        if gathers.size:
            parts.append(
                f"{gathers.size} measurement(s) never reached their cycle agent (first: "
                f"h_{row[gathers[0]] + 1} missing eta of edge "
                f"{clock.name(int(s[cols[gathers[0]]]))}-{clock.name(int(t[cols[gathers[0]]]))})"
            )
        to_cams = never[never >= nnz + d]
        if to_cams.size:
            parts.append(f"{to_cams.size} K message(s) to cameras")
        return "; ".join(parts)

    run = run_dataflow(clock, n_agents, src, dst, ready0, on_ready, describe=describe)
    missing = np.int64(-(2**62))
    base = nnz + d
    k_s = np.zeros(m, dtype=np.int64)
    k_t = np.zeros(m, dtype=np.int64)
    got_s = run.delivered_round[base : base + c] >= 0
    got_t = run.delivered_round[base + c : base + 2 * c] >= 0
    k_s[ei] = np.where(got_s, np.rint(np.nan_to_num(value[base : base + c])), missing)
    k_t[ei] = np.where(got_t, np.rint(np.nan_to_num(value[base + c : base + 2 * c])), missing)
    levels = dependency_levels(basis, m)
    return KStage(
        k_hat=k_s,
        run=run,
        copies_agree=bool(np.array_equal(k_s, k_t)),
        extra={
            "cycle_agents": int(c),
            "dependency_chain_length": int(levels.max() + 1) if c else 0,
            "measurement_messages": int(nnz),
            "cycle_to_cycle_messages": int(d),
            "max_cycle_length": int(basis.max_length),
        },
    )
