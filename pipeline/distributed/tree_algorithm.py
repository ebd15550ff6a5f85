"""The Tree-algorithm (paper Sec. 6.1, Algorithm 1) as message passing.

Agents are the cameras (``0 .. N-1``) and the edges (agent ``N + e``), as in Sec. 6.1. What
each holds at the start (what the paper gives it):

- camera v: its father ``f(v)`` and children in the spanning tree ``T`` rooted at the anchor,
  the measurement ``eta_e`` of each incident edge (the pair measured it together), which of
  its incident edges are tree edges; the anchor knows ``theta_1 = 0``;
- edge agent e: its ends ``s(e), t(e)``, ``eta_e``, whether it is in ``T``.

Stage "first_estimate" (Algorithm 1, step A; eq. 20): the root starts with
``theta_FE = 0``; a camera that knows ``theta_FE,v`` sends it to each child (one message per
child), and the child sets ``theta_FE,c = theta_FE,v + eta_{c,v}`` (``eta_{c,v} = eta_e`` for
an edge oriented ``(c, v)``, ``-eta_e`` for ``(v, c)``: the eq. (20) erratum of
:mod:`pipeline.so2`). ``N - 1`` messages; rounds = the tree's depth without faults.

Stage "k" (Algorithm 1, step B): each camera sends ``theta_FE`` to the agents of its incident
non-tree edges; edge agent ``e`` sets ``K_e = q(theta_FE,s - theta_FE,t - eta_e) =
-q(r_h eta)`` (the Sec. 6.1 prose-sign erratum of :mod:`pipeline.so2`) and sends it to both
ends, which need it for step C. Tree edges have ``K_e = 0``, known to their ends without a
message. ``4 (M - N + 1)`` messages, 2 rounds without faults.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.distributed.simulator import Clock, StageRun, csr_index, expand_ranges, run_dataflow
from pipeline.geometry.angles import q
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import SpanningTree

__all__ = ["KStage", "first_estimate", "tree_k"]


@dataclass(frozen=True)
class KStage:
    """Outcome of a distributed K stage.

    Attributes
    ----------
    k_hat : (M,) int64
        ``K_hat`` as the cameras hold it after the stage (the copy at ``s(e)``; a copy that
        never arrived is -2**62, and the stage is incomplete).
    run : StageRun
    copies_agree : bool
        Both ends of every edge hold the same ``K_e``.
    extra : dict
        Algorithm-specific figures (numbers of agents, dependency chain length).
    """

    k_hat: np.ndarray
    run: StageRun
    copies_agree: bool
    extra: dict


class _Payloads:
    """Payload array of a stage, written by senders when they become ready."""

    def __init__(self, src: np.ndarray, n_agents: int, dtype=np.float64):
        self.src = src
        self.out_ptr, self.out_ids = csr_index(src, n_agents)
        self.value = (
            np.full(src.shape[0], np.nan)
            if dtype == np.float64
            else np.zeros(src.shape[0], dtype=dtype)
        )

    def send(self, agents: np.ndarray, per_agent_value: np.ndarray) -> None:
        """Agents put their value on all their outgoing messages."""
        msgs = expand_ranges(self.out_ptr, self.out_ids, agents)
        self.value[msgs] = per_agent_value[self.src[msgs]]


def first_estimate(
    graph: MeasurementGraph, tree: SpanningTree, clock: Clock
) -> tuple[np.ndarray, StageRun]:
    """Algorithm 1, step A (eq. 20), by messages from fathers to children.

    Returns
    -------
    theta_fe : (N,) float64
        What each camera computed (NaN where its father's message never arrived); equal,
        bit for bit, to :func:`pipeline.graph.spread.tree_spread` of ``eta``.
    run : StageRun
    """
    n = graph.num_cameras
    source = np.asarray(graph.source, dtype=np.int64)
    eta = np.asarray(graph.eta_rad, dtype=np.float64)
    child = np.flatnonzero(np.asarray(tree.parent) >= 0).astype(np.int64)
    msg_of = np.full(n, -1, dtype=np.int64)
    msg_of[child] = np.arange(child.size)
    src = np.asarray(tree.parent, dtype=np.int64)[child]
    pay = _Payloads(src, n)
    theta = np.full(n, np.nan)
    root = int(tree.root)
    pe = np.asarray(tree.parent_edge, dtype=np.int64)

    def on_ready(agents: np.ndarray) -> None:
        kids = agents[agents != root]
        if agents.size > kids.size:
            theta[root] = 0.0
        if kids.size:
            got = pay.value[msg_of[kids]]
            e = pe[kids]
            theta[kids] = np.where(source[e] == kids, got + eta[e], got - eta[e])
        pay.send(agents, theta)

    ready0 = np.zeros(n, dtype=bool)
    ready0[root] = True

    def describe(never: np.ndarray) -> str:
        cams = child[never]
        shown = ", ".join(clock.name(int(v)) for v in cams[:5])
        return f"{cams.size} camera(s) never received theta_FE from their father: {shown}"

    run = run_dataflow(clock, n, src, child, ready0, on_ready, describe=describe)
    return theta, run


def tree_k(
    graph: MeasurementGraph, tree: SpanningTree, theta_fe: np.ndarray, clock: Clock
) -> KStage:
    """Algorithm 1, step B by messages: cameras -> non-tree edge agents -> cameras.

    Parameters
    ----------
    theta_fe : (N,) float64
        Each camera's first estimate (from :func:`first_estimate`).

    Returns
    -------
    KStage
        ``k_hat`` equals :func:`pipeline.so2.two_step.k_tree_algorithm` exactly when complete.
    """
    n, m = graph.num_cameras, graph.num_edges
    s = np.asarray(graph.source, dtype=np.int64)
    t = np.asarray(graph.target, dtype=np.int64)
    eta = np.asarray(graph.eta_rad, dtype=np.float64)
    f = np.flatnonzero(~np.asarray(tree.edge_mask)).astype(np.int64)
    c = f.size
    agent = n + f
    # Messages: [0, c) s -> e, [c, 2c) t -> e, [2c, 3c) e -> s, [3c, 4c) e -> t.
    src = np.concatenate([s[f], t[f], agent, agent])
    dst = np.concatenate([agent, agent, s[f], t[f]])
    n_agents = n + m
    pay = _Payloads(src, n_agents)
    value = np.full(n_agents, np.nan)
    value[:n] = theta_fe
    k_edge = np.zeros(m, dtype=np.int64)
    slot = np.full(m, -1, dtype=np.int64)
    slot[f] = np.arange(c)

    def on_ready(agents: np.ndarray) -> None:
        edges = agents[agents >= n] - n
        if edges.size:
            i = slot[edges]
            th_s = pay.value[i]
            th_t = pay.value[c + i]
            k = q(th_s - th_t - eta[edges])
            k_edge[edges] = k
            value[n + edges] = k
        pay.send(agents, value)

    ready0 = np.zeros(n_agents, dtype=bool)
    ready0[:n] = True

    def describe(never: np.ndarray) -> str:
        e = np.unique(f[never % c]) if c else np.zeros(0, np.int64)
        shown = ", ".join(
            f"{clock.name(int(s[x]))}-{clock.name(int(t[x]))}" for x in e[:5].tolist()
        )
        return f"K of {e.size} non-tree edge(s) never reached both ends: {shown}"

    run = run_dataflow(clock, n_agents, src, dst, ready0, on_ready, describe=describe)
    missing = np.int64(-(2**62))
    k_s = np.zeros(m, dtype=np.int64)
    k_t = np.zeros(m, dtype=np.int64)
    got_s = run.delivered_round[2 * c : 3 * c] >= 0
    got_t = run.delivered_round[3 * c : 4 * c] >= 0
    k_s[f] = np.where(got_s, np.rint(np.nan_to_num(pay.value[2 * c : 3 * c])), missing)
    k_t[f] = np.where(got_t, np.rint(np.nan_to_num(pay.value[3 * c : 4 * c])), missing)
    return KStage(
        k_hat=k_s,
        run=run,
        copies_agree=bool(np.array_equal(k_s, k_t)),
        extra={"edge_agents": int(m), "non_tree_edges": int(c)},
    )
