"""Stage 4 of the front end: edge verification before the SO(2) estimator (issue 5).

Every candidate edge (a pair whose two-view geometry succeeded) passes, in order:

1. the two-view stage's own decision (a failed pair carries its ``decision``);
2. at least ``min_inliers`` RANSAC inliers and an inlier ratio of ``min_inlier_ratio``;
3. cheirality: at least ``min_cheirality_ratio`` of the inliers triangulate in front of
   both cameras;
4. the residual tilt of ``M = G_u R_vu G_v^T`` (CONVENTIONS.md): at most
   ``max(max_residual_tilt_deg, residual_tilt_sigma_factor * sqrt(s_v^2 + s_u^2))``,
   where ``s`` are the cameras' gravity sigmas;
5. an eta standard deviation of at most ``max_eta_sigma_deg``;
6. cycle consistency. On the noise-free graph every cycle closes:
   ``sum_e r_e eta_e = 2 pi k`` (paper Sec. 3: ``R (A theta) = 0``, so
   ``R eta = R eps + 2 pi R K`` with ``eta`` from eq. (1)); with small noise
   ``|wrap(r . eta)|`` stays small. The short cycles checked are every triangle and,
   for every edge, the shortest cycle through it (breadth-first, at most
   ``max_cycle_length`` edges), plus every quadrilateral. A cycle is inconsistent when ``|wrap(r . eta)|`` exceeds
   ``max(cycle_tolerance_deg, cycle_sigma_factor * sqrt(sum_e sigma_e^2))``. While any
   cycle is inconsistent, the edge that best explains the inconsistent cycles is
   dropped and the cycles are recomputed. If edge e alone is off by d, every cycle
   through it is off by ``r_e d``; so each edge scores the largest number of its
   inconsistent cycles whose signed errors ``r_e wrap(r . eta)`` agree (one
   correction of eta_e would close them all), minus its consistent cycles (ties: the
   larger fraction of its inconsistent cycles so explained, the larger share of
   inconsistent cycles, then the larger summed closure error). Edges
   the cycles cannot tell apart from the chosen one (equal score, share and error: for
   example the two edges of a camera seen by two others only) are dropped with it:
   keeping either could keep the wrong one.

Every dropped edge carries its reason. An edge on no short cycle cannot be checked
(a bridge, or only long cycles): it is kept and marked ``cycle_checked = False``.

Why step 6 is required (issue 5, "Known traps"): confident wrong pairs (views more than
100 deg apart, or a near-zero baseline flipping yaw by about 180 deg) pass inlier
thresholds, and one such edge moved a camera by 60 deg in a 3 x 3 solve.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import networkx as nx
import numpy as np

from pipeline.config import VerifyConfig
from pipeline.geometry.angles import wrap

__all__ = [
    "CandidateEdges",
    "VerifyResult",
    "cycle_closure_rad",
    "short_cycles",
    "verify_edges",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CandidateEdges:
    """Two-view results of the matched pairs, as edge arrays.

    Attributes
    ----------
    source, target : (M,) int64
        Edge orientation ``(s, t) = (v, u)``: ``eta = theta_s - theta_t``.
    eta_rad : (M,) float64
        Relative yaw measurement, rad (nan where two-view failed).
    eta_sigma_rad : (M,) float64
        Standard deviation of eta, rad.
    inliers : (M,) int64
        RANSAC inlier count.
    inlier_ratio : (M,) float64
        Inliers / matches.
    residual_tilt_rad : (M,) float64
        Geodesic angle of ``Rz(eta)^T M``, rad.
    cheirality_ratio : (M,) float64
        Fraction of inliers in front of both cameras.
    gravity_sigma_rad : (M,) float64
        ``sqrt(s_v^2 + s_u^2)`` of the two cameras' gravity sigmas, rad.
    failure : tuple of str, length M
        The two-view stage's decision when it failed, else ``""``.
    """

    source: np.ndarray
    target: np.ndarray
    eta_rad: np.ndarray
    eta_sigma_rad: np.ndarray
    inliers: np.ndarray
    inlier_ratio: np.ndarray
    residual_tilt_rad: np.ndarray
    cheirality_ratio: np.ndarray
    gravity_sigma_rad: np.ndarray
    failure: tuple[str, ...]

    def __post_init__(self):
        m = len(self.source)
        for name in (
            "target",
            "eta_rad",
            "eta_sigma_rad",
            "inliers",
            "inlier_ratio",
            "residual_tilt_rad",
            "cheirality_ratio",
            "gravity_sigma_rad",
            "failure",
        ):
            if len(getattr(self, name)) != m:
                raise ValueError(
                    f"CandidateEdges.{name} has length {len(getattr(self, name))}, expected {m}"
                )

    @property
    def num_edges(self) -> int:
        return len(self.source)


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of ``verify_edges``.

    Attributes
    ----------
    kept : (M,) bool
        Edges that passed every check.
    reasons : tuple of str, length M
        Why each dropped edge was dropped (``""`` for kept edges).
    cycle_checked : (M,) bool
        Kept edges that lie on at least one short cycle of kept edges (all of which close).
    worst_cycle_error_rad : (M,) float64
        Largest ``|wrap(r . eta)|`` over the short cycles through each edge in the final
        graph (nan where none); for a dropped edge, at the time it was dropped.
    num_cycles : int
        Short cycles checked in the final graph.
    cycle_rounds : int
        Rounds of the cycle check (one edge, or one set of indistinguishable edges, each).
    """

    kept: np.ndarray
    reasons: tuple[str, ...]
    cycle_checked: np.ndarray
    worst_cycle_error_rad: np.ndarray
    num_cycles: int
    cycle_rounds: int


def cycle_closure_rad(
    cycle_edges: np.ndarray, cycle_signs: np.ndarray, eta_rad: np.ndarray
) -> float:
    """``wrap(sum_e r_e eta_e)``: how far a cycle is from closing, rad (paper Sec. 3).

    Examples
    --------
    Three cameras with yaws 0, 1, 2.5: edges (0, 1), (1, 2), (0, 2) measure
    ``theta_s - theta_t`` = -1, -1.5, -2.5. The cycle 0 -> 1 -> 2 -> 0 crosses the
    first two edges forwards and the third backwards:

    >>> eta = np.array([-1.0, -1.5, -2.5])
    >>> round(cycle_closure_rad(np.array([0, 1, 2]), np.array([1, 1, -1]), eta), 12)
    0.0
    """
    return float(wrap(np.sum(np.asarray(cycle_signs) * np.asarray(eta_rad)[cycle_edges])))


def short_cycles(
    num_nodes: int,
    source: np.ndarray,
    target: np.ndarray,
    active: np.ndarray,
    max_cycle_length: int,
    *,
    small: dict | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Triangles, quadrilaterals and, per edge, a shortest cycle through it.

    Only active edges are used. Triangles and quadrilaterals give every edge of a
    meshed network several nearly independent cycles, so that one wrong edge is
    outvoted by its neighbours' consistent cycles; the shortest cycle (up to
    ``max_cycle_length`` edges) covers edges on no short cycle (e.g. on a ring).

    Library use (issue 10, measured): the shortest cycle is networkx's bidirectional
    breadth-first search, run only for edges on no triangle or quadrilateral. Those two are
    own loops over plain dicts: ``networkx.simple_cycles(G, length_bound=4)`` finds the same
    set but took 2.4 s against 0.1 s (CPU) on a 20 x 20 grid, and its graph views double
    the loops' cost on a complete graph of 36 cameras.

    Parameters
    ----------
    num_nodes : int
    source, target : (M,) int
        Edge orientation.
    active : (M,) bool
        Edges to use.
    max_cycle_length : int
        Longest cycle searched (in edges), >= 3.
    small : dict, optional
        :func:`small_cycles` of a superset of ``active`` (with no two edges between the
        same cameras): this set's triangles and quadrilaterals are those of its cycles
        whose edges are all active, so they are filtered, not searched again (the verify
        loop, which drops edges round by round).

    Returns
    -------
    list of (edges, signs)
        Each cycle as edge indices and signs (+1 crossed along the edge's orientation,
        -1 against it); every cycle appears once.

    Examples
    --------
    A square 0-1-2-3 with the diagonal (0, 2): two triangles and the square.

    >>> s, t = np.array([0, 1, 2, 3, 0]), np.array([1, 2, 3, 0, 2])
    >>> sorted(sorted(c[0].tolist()) for c in short_cycles(4, s, t, np.ones(5, bool), 6))
    [[0, 1, 2, 3], [0, 1, 4], [2, 3, 4]]
    """
    if max_cycle_length < 3:
        raise ValueError(f"verify.max_cycle_length must be >= 3, got {max_cycle_length}")
    graph = _graph(num_nodes, source, target, active)
    if small is None:
        found = _small_cycles(graph, source, max_cycle_length)
    else:
        found = {k: c for k, c in small.items() if active[c[0]].all()}
    if max_cycle_length > 4:
        # A shortest cycle through each edge on no triangle or quadrilateral (networkx's
        # breadth-first search from both ends, the edge itself removed from view).
        on_short = set().union(*found) if found else set()
        for s, t, e in graph.edges(data="index"):
            if e in on_short:
                continue
            try:
                path = nx.bidirectional_shortest_path(nx.restricted_view(graph, [], [(s, t)]), t, s)
            except nx.NetworkXNoPath:
                continue
            if len(path) <= max_cycle_length:
                _add_cycle(found, graph, source, path)  # t -> ... -> s, closed by s -> t
    return list(found.values())


def _graph(num_nodes: int, source, target, active) -> nx.Graph:
    graph = nx.Graph()
    graph.add_nodes_from(range(num_nodes))
    for e in np.flatnonzero(active):
        s, t = int(source[e]), int(target[e])
        # A second edge between the same nodes (should not happen) keeps the first.
        if not graph.has_edge(s, t):
            graph.add_edge(s, t, index=int(e))
    return graph


def _add_cycle(found: dict, graph: nx.Graph, source, nodes: list[int]) -> None:
    steps = list(zip(nodes, nodes[1:] + nodes[:1], strict=True))
    edges = [graph.edges[a, b]["index"] for a, b in steps]
    key = frozenset(edges)
    if key not in found:
        signs = [1 if int(source[e]) == a else -1 for e, (a, _) in zip(edges, steps, strict=True)]
        found[key] = (np.array(edges, np.int64), np.array(signs, np.int64))


def _small_cycles(graph: nx.Graph, source, max_cycle_length: int) -> dict:
    """Triangles and (``max_cycle_length >= 4``) quadrilaterals of ``graph``, by edge set."""
    found: dict[frozenset, tuple[np.ndarray, np.ndarray]] = {}
    # Plain dicts for the triangle and quadrilateral loops (networkx's views cost 2x there).
    adjacent = {a: {b: d["index"] for b, d in nbrs.items()} for a, nbrs in graph.adj.items()}

    def add(nodes: list[int]) -> None:
        steps = list(zip(nodes, nodes[1:] + nodes[:1], strict=True))
        edges = [adjacent[a][b] for a, b in steps]
        key = frozenset(edges)
        if key not in found:
            signs = [
                1 if int(source[e]) == a else -1 for e, (a, _) in zip(edges, steps, strict=True)
            ]
            found[key] = (np.array(edges, np.int64), np.array(signs, np.int64))

    for s, t in graph.edges:
        # Triangles through (s, t): common neighbours of its ends.
        for w in adjacent[s].keys() & adjacent[t].keys():
            add([s, t, w])
        if max_cycle_length >= 4:
            # Quadrilaterals s -> t -> a -> b -> s.
            for a in adjacent[t]:
                if a != s:
                    for b in adjacent[a].keys() & adjacent[s].keys():
                        if b != t:
                            add([s, t, a, b])
    return found


def small_cycles(
    num_nodes: int, source: np.ndarray, target: np.ndarray, active: np.ndarray, max_len: int
) -> dict | None:
    """The triangles and quadrilaterals of the active edges, for :func:`short_cycles`'
    ``small``; None when two active edges join the same cameras (a subset could then use
    the other one)."""
    pairs = {frozenset((int(source[e]), int(target[e]))) for e in np.flatnonzero(active)}
    if len(pairs) < int(np.count_nonzero(active)):
        return None
    return _small_cycles(_graph(num_nodes, source, target, active), source, max_len)


def _local_reason(edges: CandidateEdges, e: int, config: VerifyConfig) -> str:
    if edges.failure[e]:
        return f"two-view: {edges.failure[e]}"
    n = int(edges.inliers[e])
    if n < config.min_inliers:
        return f"{n} inliers < verify.min_inliers = {config.min_inliers}"
    r = float(edges.inlier_ratio[e])
    if not r >= config.min_inlier_ratio:
        return f"inlier ratio {r:.3f} < verify.min_inlier_ratio = {config.min_inlier_ratio}"
    c = float(edges.cheirality_ratio[e])
    if not c >= config.min_cheirality_ratio:
        return (
            f"cheirality: {c:.3f} of inliers in front of both cameras < "
            f"verify.min_cheirality_ratio = {config.min_cheirality_ratio}"
        )
    tilt_deg = np.degrees(float(edges.residual_tilt_rad[e]))
    limit_deg = max(
        config.max_residual_tilt_deg,
        config.residual_tilt_sigma_factor * np.degrees(float(edges.gravity_sigma_rad[e])),
    )
    if not tilt_deg <= limit_deg:
        return f"residual tilt {tilt_deg:.3f} deg > {limit_deg:.3f} deg"
    if not np.isfinite(edges.eta_rad[e]):
        return "eta is not finite"
    sig_deg = np.degrees(float(edges.eta_sigma_rad[e]))
    if not (np.isfinite(sig_deg) and 0.0 < sig_deg <= config.max_eta_sigma_deg):
        return (
            f"eta sigma {sig_deg:.3g} deg outside (0, verify.max_eta_sigma_deg = "
            f"{config.max_eta_sigma_deg}]"
        )
    return ""


def verify_edges(edges: CandidateEdges, num_nodes: int, config: VerifyConfig) -> VerifyResult:
    """Apply the local checks and the iterative cycle-consistency rejection.

    Parameters
    ----------
    edges : CandidateEdges
    num_nodes : int
        Number of cameras (node indices are ``0 .. num_nodes - 1``).
    config : VerifyConfig

    Returns
    -------
    VerifyResult

    Examples
    --------
    A triangle of cameras with yaws 0, 0.5, 1.0 plus a fourth camera at 1.5 seen from
    all three, and one edge (0, 3) flipped by pi: the cycle check drops that edge.

    >>> th = np.array([0.0, 0.5, 1.0, 1.5])
    >>> s = np.array([0, 1, 0, 0, 1, 2]); t = np.array([1, 2, 2, 3, 3, 3])
    >>> eta = wrap(th[s] - th[t]); eta[3] = wrap(eta[3] + np.pi)
    >>> m = len(s); one = np.ones(m)
    >>> c = CandidateEdges(s, t, eta, one * 1e-3, one.astype(int) * 100, one, one * 0,
    ...                    one, one * 0, ("",) * m)
    >>> r = verify_edges(c, 4, VerifyConfig())
    >>> r.kept.tolist(), r.reasons[3][:17]
    ([True, True, True, False, True, True], 'cycle consistency')
    """
    m = edges.num_edges
    reasons = [_local_reason(edges, e, config) for e in range(m)]
    kept = np.array([not r for r in reasons], dtype=bool)
    worst = np.full(m, np.nan)
    checked = np.zeros(m, dtype=bool)
    rounds = 0
    cycles: list = []
    worst_at_drop: dict[int, float] = {}
    if not config.cycle_check:
        return VerifyResult(kept, tuple(reasons), checked, worst, 0, 0)
    tol_rad = np.radians(config.cycle_tolerance_deg)
    sigma2 = np.where(np.isfinite(edges.eta_sigma_rad), edges.eta_sigma_rad, 0.0) ** 2
    eta = np.where(np.isfinite(edges.eta_rad), edges.eta_rad, 0.0)
    small = small_cycles(num_nodes, edges.source, edges.target, kept, config.max_cycle_length)
    while True:
        cycles = short_cycles(
            num_nodes, edges.source, edges.target, kept, config.max_cycle_length, small=small
        )
        # Every cycle at once: rows of edge indices and signs, padded with sign 0.
        length = np.array([len(c[0]) for c in cycles], np.int64)
        pad = np.arange(int(length.max()) if len(cycles) else 0) < length[:, None]
        cyc_e = np.zeros(pad.shape, np.int64)
        cyc_r = np.zeros(pad.shape)
        if len(cycles):
            cyc_e[pad] = np.concatenate([c[0] for c in cycles])
            cyc_r[pad] = np.concatenate([c[1] for c in cycles])
        closure = wrap((cyc_r * eta[cyc_e]).sum(axis=1))  # cycle_closure_rad of each
        err = np.abs(closure)
        limit = np.maximum(
            tol_rad, config.cycle_sigma_factor * np.sqrt((sigma2[cyc_e] * pad).sum(axis=1))
        )
        on = cyc_e[pad]  # (edge, cycle) incidences, cycle by cycle
        of = np.repeat(np.arange(len(cycles)), length)
        total = np.bincount(on, minlength=m)
        worst = np.full(m, np.nan)
        np.fmax.at(worst, on, err[of])
        is_bad = (err > limit)[of]
        bad = np.bincount(on[is_bad], minlength=m)
        bad_error = np.bincount(on[is_bad], weights=err[of][is_bad], minlength=m)
        if not bad.any():
            break
        # explained[e]: the most bad cycles through e that one correction of eta_e would
        # close (their signed errors r_e * wrap(r . eta) agree: if edge e alone is off by
        # d, each of its cycles shows d); minus its consistent cycles, which speak for it.
        explained = np.zeros(m)
        e_bad = on[is_bad]
        d_all = cyc_r[pad][is_bad] * closure[of[is_bad]]
        lim_all = limit[of[is_bad]]
        order = np.argsort(e_bad, kind="stable")
        starts = np.flatnonzero(np.r_[True, np.diff(e_bad[order]) != 0])
        for seg in np.split(order, starts[1:]):
            d, lim = d_all[seg], lim_all[seg]
            agree = np.abs(wrap(d[:, None] - d[None, :])) <= lim[:, None] + lim[None, :]
            explained[e_bad[seg[0]]] = agree.sum(axis=1).max()
        # Only edges on an inconsistent cycle are candidates (others, and dropped edges,
        # could otherwise outrank edges whose consistent cycles outnumber their bad ones).
        score = np.where(bad > 0, explained - (total - bad), -np.inf)
        share = np.where(total > 0, bad / np.maximum(total, 1), 0.0)
        # Coherence: the fraction of its bad cycles that one correction would close.
        coherence = np.where(bad > 0, explained / np.maximum(bad, 1), 0.0)
        order = np.lexsort((-bad_error, -share, -coherence, -score))
        e0 = int(order[0])
        # Edges the cycles cannot tell apart from the worst one (the same score,
        # coherence, share and closure error: e.g. the two edges of a degree-2 camera).
        tied = np.flatnonzero(
            (score == score[e0])
            & (coherence == coherence[e0])
            & (share == share[e0])
            & np.isclose(bad_error, bad_error[e0], rtol=1e-9, atol=1e-12)
        )
        for e in tied:
            e = int(e)
            note = (
                ""
                if len(tied) == 1
                else (
                    f"; the cycles cannot tell it from {len(tied) - 1} other edge(s), dropped too"
                )
            )
            reasons[e] = (
                f"cycle consistency: {bad[e]} of {total[e]} short cycles through it do not "
                f"close (worst {np.degrees(worst[e]):.2f} deg; tolerance "
                f"{config.cycle_tolerance_deg} deg or {config.cycle_sigma_factor} sigma){note}"
            )
            kept[e] = False
            worst_at_drop[e] = float(worst[e])
            logger.debug("verify: %s", reasons[e])
        rounds += 1
    checked = kept & (total > 0)
    for e, w in worst_at_drop.items():
        worst[e] = w
    return VerifyResult(kept, tuple(reasons), checked, worst, len(cycles), rounds)
