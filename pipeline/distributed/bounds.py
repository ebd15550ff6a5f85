"""Chebyshev's spectral bounds by messages (``--chebyshev-bounds local``), with their cost.

Chebyshev (:mod:`.step_c`) needs ``[a, b]`` containing the spectrum of ``D^-1 L_red``.

- ``b = 2``: Gershgorin (every row of ``D^-1 L`` has diagonal 1 and off-diagonal row sum 1),
  known to every camera without a message.
- ``a``: a tree bound. With ``x_anchor = 0`` and ``P(v)`` the tree path from the anchor to v,
  Cauchy-Schwarz gives ``x_v^2 <= R_v sum_{e in P(v)} w_e (x_{s(e)} - x_{t(e)})^2`` with the
  path's resistance ``R_v = sum_{e in P(v)} 1 / w_e``; summing over v,
  ``|x|^2 <= max_e S_e x^T L_w x`` where ``S_e = sum_{v below e} R_v`` (tree edges only; the
  other edges only add to ``x^T L_w x``). Hence ``lambda_min(L_w,red) >= 1 / max_e S_e`` and
  ``lambda_min(D^-1 L_red) >= 1 / (d_max max_e S_e)``, ``d_max`` the largest weighted degree.
  For unit weights ``max_e S_e <= (N - 1) h``, h the tree depth.

Three passes over the spanning tree, by :func:`.simulator.run_dataflow` (faults apply):

1. down: the anchor starts with ``R = 0``; each camera sends ``R_v`` to its children, which add
   ``1 / w`` of their tree edge;
2. up (convergecast): a camera whose children have all reported sends its father
   ``S = R_v + sum_children S``, ``m = max(S, the children's m)`` and
   ``dmax = max(d_v, the children's dmax)`` (3 values);
3. down: the anchor computes ``a`` and floods it down the tree.

``3 (N - 1)`` messages, ``3 h`` rounds without faults. The bound is loose (``a`` about
``lambda_min / 5 .. / 60`` on the benchmark graphs up to 10^4 cameras), and Chebyshev's
iterations grow like ``sqrt(b / a)``: ``camnet bench distributed`` measures that cost.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pipeline.distributed.simulator import (
    Clock,
    StageCounts,
    csr_index,
    run_dataflow,
    stage_counts,
)
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import SpanningTree

__all__ = ["LocalBounds", "local_bounds"]


@dataclass(frozen=True)
class LocalBounds:
    """Outcome of :func:`local_bounds`.

    Attributes
    ----------
    bounds : (float, float)
        ``(a, 2)`` as every camera holds it (``a`` NaN if a pass did not complete).
    counts : StageCounts
        The three passes together.
    reason : str or None
    """

    bounds: tuple
    counts: StageCounts
    reason: str | None = None


def local_bounds(
    graph: MeasurementGraph, tree: SpanningTree, degree_w: np.ndarray, clock: Clock
) -> LocalBounds:
    """Run the three passes (module notes).

    Parameters
    ----------
    degree_w : (N,) float64
        Each camera's weighted degree ``d_v = sum_e w_e`` (it knows its edges' weights).
    """
    n = graph.num_cameras
    root = int(tree.root)
    parent = np.asarray(tree.parent, dtype=np.int64)
    pe = np.asarray(tree.parent_edge, dtype=np.int64)
    w = np.asarray(graph.weight, dtype=np.float64)
    child = np.flatnonzero(parent >= 0).astype(np.int64)
    kids_ptr, kids = csr_index(parent[child], n)
    kids = child[kids]
    resistance = np.full(n, np.nan)
    sub = np.full(n, np.nan)
    best = np.full(n, np.nan)
    dmax = np.full(n, np.nan)
    a_held = np.full(n, np.nan)
    runs = []

    # 1. Down: R_v (the child reads its father's payload once the message is delivered).
    def down_r(agents):
        top = agents == root
        resistance[agents[top]] = 0.0
        k = agents[~top]
        resistance[k] = resistance[parent[k]] + 1.0 / w[pe[k]]

    ready0 = np.zeros(n, dtype=bool)
    ready0[root] = True
    runs.append(run_dataflow(clock, n, parent[child], child, ready0, down_r))

    # 2. Up: subtree sums of R, their max over tree edges, max weighted degree.
    def up(agents):
        for v in agents.tolist():
            ks = kids[kids_ptr[v] : kids_ptr[v + 1]]
            sub[v] = resistance[v] + sub[ks].sum()
            dmax[v] = max(degree_w[v], dmax[ks].max()) if ks.size else degree_w[v]
            own = sub[v] if v != root else -np.inf
            best[v] = max(own, best[ks].max()) if ks.size else own

    leaves = np.diff(kids_ptr) == 0
    leaves[root] = n == 1
    if runs[-1].reason is None:
        runs.append(run_dataflow(clock, n, child, parent[child], leaves, up))

    # 3. Down: the anchor's a to everyone.
    def down_a(agents):
        top = agents == root
        if top.any():
            a_held[root] = 1.0 / (dmax[root] * best[root])
        k = agents[~top]
        a_held[k] = a_held[parent[k]]

    if runs[-1].reason is None:
        runs.append(run_dataflow(clock, n, parent[child], child, ready0, down_a))
    reason = next((r.reason for r in runs if r.reason), None)
    sent = sum(r.extra["sent_per_agent"] for r in runs)
    msgs = sum(r.counts.messages for r in runs)
    dlv = sum(r.counts.delivered for r in runs)
    counts = stage_counts(
        sum(r.counts.rounds for r in runs), sent, dlv, msgs - dlv, complete=reason is None
    )
    if len(runs) > 1:  # the up pass carries 3 values per message
        counts = replace(counts, values=counts.values + 2 * runs[1].counts.messages)
    a = float(a_held[root]) if reason is None else float("nan")
    return LocalBounds((a, 2.0), counts, reason)
