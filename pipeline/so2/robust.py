"""The robust SO(2) estimator (``so2.method = "robust"``, the default): outlier edges are found
from the cycle closures and rejected, and the K class is decided jointly when it is ambiguous.

Beyond the paper. The two-step estimators take every measurement as ``eta_e = wrap(theta_s -
theta_t + eps_e)`` with ``|eps_e|`` small (Remark 5.1); one wrong edge (a mismatched pair, a
uniform random angle) corrupts ``q(r eta)`` on every basis cycle through it, and step C then
spreads the error over the network. This module:

1. **Closure test** (before any K is decided), on the T-minimal basis
   (:func:`pipeline.graph.cycles.minimal_cycles`) the Minimal cycles-algorithm builds anyway.
   ``r_h eta = r_h eps - 2 pi r_h K_bar`` (Sec. 5.2), so the closure ``c_h = wrap(r_h eta)``
   equals ``r_h eps`` while ``|r_h eps| < pi``; its noise scale is ``s b_h`` with ``b_h =
   sqrt(sum_{e in h} 1 / w_e)`` and ``s`` the noise of a weight-1 edge, estimated from the
   closures themselves (:func:`mixture_scale`: EM on clean normal plus uniform outlier
   closures). With ``t_C`` a Bonferroni threshold over the ``C`` cycles (at least
   ``robust_clean_sigmas``), a cycle is *bad* when ``|c_h| > t_C s b_h`` and *ambiguous*
   when ``|c_h| + t_C s b_h >= 2 pi`` (another lift is within the noise: the a posteriori
   form of Remark 5.1's ``||R||_inf eps_bar < pi``).
2. **Clean path** (exact, costs one sparse product more than Algorithm 2): no cycle bad or
   ambiguous, then the Minimal cycles-algorithm's estimate (K of eq. 14 by Algorithm 2, step
   C) is computed, and if no edge residual exceeds ``t_M s / sqrt(w_e)`` (Bonferroni over the
   ``M`` edges, at least ``robust_reject_sigmas``) it is returned as it is. Also required:
   EM's clean-cycle share at least ``robust_clean_share`` where clean closures stay inside
   ``+-pi`` (``t_C s median(b_h) < pi``): EM can widen ``s`` until no outlier cycle is bad.
3. **Outliers: iterated cycle votes.** Bad cycles (``|c_h| > robust_cycle_sigmas s b_h``)
   vote against their edges; greedily, the edges with the largest share of bad cycles (then
   the most bad cycles) that explain a bad cycle not yet explained are removed (a set cover
   of the bad cycles), keeping the rest connected. The T-minimal basis of the kept edges
   is rebuilt (a removed edge merges its cycles, so an outlier left in them shows again),
   ``s`` re-estimated from its closures (median), and repeated until no cycle is bad.
4. **Residual test.** The Minimal cycles-algorithm on the kept edges gives an estimate from
   clean-looking cycles only; every edge (removed ones included) is then kept when its
   wrapped residual is within ``t_M s / sqrt(w_e)`` and rejected otherwise (the cycle
   votes also remove good edges next to outliers: they come back here), and the estimate is
   recomputed on the new set, until it settles (``robust_max_rounds``). Run from the cycle
   votes' edges and from the residuals of Singer's spectral estimate of all edges
   (:func:`pipeline.so2.spectral.estimate_spectral`, up to ``robust_spectral_max_cameras``).
5. **Robust step C** (:func:`tls_descent`): the truncated least-squares cost
   ``sum_e min(u_e^2, c^2)``, ``u_e = wrap(A theta - eta)_e sqrt(w_e) / s``, ``c =
   robust_tls_sigmas`` (2.5), descended by IRLS re-deriving K per edge from the current
   estimate, plain and by graduated non-convexity (``c`` shrunk from pi sigmas, where every
   edge is in, by ``robust_gnc_factor`` per level). Starts: the two outcomes of step 4, the
   spectral estimate, and the residual test at ``c`` from each of these three (six starts,
   twelve descents). The lowest truncated cost wins; clusters of cameras joined to the rest
   mostly through outliers are then rotated as a whole where that lowers the cost
   (:func:`cluster_moves`), and the final estimate is step C on the edges within ``c``.
6. **Joint K decision** when a cycle of the kept basis is ambiguous (e.g. eps_bar = pi/3):
   the candidates are the estimate so far (the Minimal cycles estimate without outliers),
   the spectral estimate of the kept edges, and the descent of ``V(theta) = sum_e w_e
   wrap(theta_s - theta_t - eta_e)^2`` from each (:func:`descend_wrapped_cost`); the one of
   lowest V on the kept edges is returned.

Every rejected edge is reported with its reason (:class:`RobustInfo.rejected_pairs`;
``result.json``'s ``dropped_edges``, stage ``so2``): the residual in degrees and noise
sigmas, and the threshold it exceeds (``robust_tls_sigmas`` on the outlier path).

Why these steps (``camnet bench outliers``, benchmarks/results/outliers/: 10 x 10 grid,
triangular lattice and 100-camera random geometric graph, uniform noise pi/8, a fraction p of
the edges replaced by uniform angles, 20 draws each):

- The clean path (steps 1-2) keeps the paper's estimator bit for bit where it is exact, at
  1.3-1.4x its time on 100 cameras (best of 7 calls; a fixed 2.5-4 ms of Python) and 1.02x
  its CPU time on the 1000 x 1000 grid.
- Step 5 was chosen over the earlier version (steps 3-4 and the lowest truncated cost at
  ``t_M``) on the same draws: mean W_al at p = 0.1 grid 0.243 -> 0.153, triangular 0.068
  -> 0.048, random graph 0.418 -> 0.418; at p = 0.2: 1.23 -> 1.07, 0.282 -> 0.199, 1.10 ->
  0.97. ``c = 2.5`` against 2.0: lower on the grid and the lattice, mixed on the random
  graphs (10 draws each); the residual-test starts at ``c`` lowered p = 0.2 further on the
  grid and the random graphs. The spectral estimate reweighted by the robust weights, camera-wise
  moves, and a greedy growth by consensus of placed neighbours were measured as starts and
  dropped: no better, or worse on the grid.
- A global start was measured and dropped (commit 66c17d7, branch ``robustbp``;
  benchmarks/results/outliers/bp/): min-sum loopy belief propagation of this truncated cost
  (Felzenszwalb and Huttenlocher, IJCV 2006) with the yaws on 64 bins, then the TLS descent.
  It is a good search: the truncated cost reached the truth's basin (the descent from the true
  yaws) or lower in 16-19 of 20 draws per case, against 8-14 without it. But mean W_al rose
  on the grid at every p (p = 0.05 / 0.1 / 0.2: 0.071 -> 0.089, 0.151 -> 0.212, 1.07 -> 1.22;
  seeds with W_al > 1 at p = 0.1: 0 -> 1, at 0.2: 6 -> 10), fell on the random graphs at p <=
  0.1 (0.321 -> 0.205, 0.426 -> 0.341) and rose there at p = 0.2 (0.97 -> 1.07). The truncated
  cost's minimum is not the truth on those draws (with the true sigma as well): the wrong
  grid solutions wind by 2 pi around 1-7 unit squares, a twist that costs only truncated edges
  and lets outliers fit. No variant gained on every graph (32 or 72 bins, BP's table
  truncated at 3.5 or 5 sigmas): each was worse on the grid or on the random graphs at p = 0.2.
  As a start of step 6 at pi/3 (BP of V): grid W 1.080 -> 1.074 at p = 0, at about 20x the
  time of the whole estimate.
- The p = 0.2 target ("within 2x of clean") is out of reach for any estimator on these
  graphs: a reference that knows which edges are outliers and starts from the truth
  (``oracle`` in the benchmark) gives W_al 0.077 / 0.050 / 0.54 there, 2.0-8.2x the clean
  runs (parts of the network attached only through outliers cannot be placed; a corner of
  degree 2 with one outlier is a coin toss). The gap from this estimator to the oracle is
  still large (grid 1.07); in about half of the wrong draws examined (grid p = 0.2, random
  graphs p = 0.1) the truth's basin has the higher truncated cost (the wrong solution fits
  the outliers that cut a cluster off: no cost-based choice can pick the truth), in the
  others no start reached the truth's basin; the global start above reaches it or a lower
  cost in 16 of the 20 grid p = 0.2 draws, and W_al gets worse.
- The noise scale is not what limits the outlier path. On the benchmark's pi/8 draws (10
  each), EM on the closures gives 1.00-1.11x the true sigma on average (range 0.64-1.42 on
  the grid at p = 0.2, 0.86-1.36 elsewhere); scales measured after the robust solve are
  biased high by the kept outliers and no better at the low end (MAD of the kept edges'
  residuals with the ``sqrt(M / dof)`` finite-sample factor: mean 1.09-1.26x, minimum 0.63x;
  the kept edges' variance factor: 1.05-1.27x, minimum 0.66x; MAD or EM of the kept basis's
  closures: similar). Run with the *true* sigma in place of ``s`` (same draws), mean W_al
  at p = 0.1 / 0.2: grid 0.151 -> 0.158 / 0.943 -> 1.105, triangular 0.042 -> 0.048 /
  0.198 -> 0.181, random graphs 0.377 -> 0.326 / 0.724 -> 0.846: no consistent gain, so a
  better estimate of ``s`` cannot close the gap to the oracle either. What an estimate too
  small does harm is the certificate (:mod:`pipeline.so2.certificate`, which now takes an
  upper confidence limit and is only "conditional" where edges were rejected).
- At pi/3 the anchored W is dominated by draws whose V-optimal solution puts the anchor
  corner camera 1-2 rad off the rest; the K decision is not what limits it (the oracle's V
  descent from the truth: grid W 1.048, this estimator 1.060).

Scaling. Arrays and sparse matrices throughout; the closures are one sparse product. Each
round of step 3 rebuilds the minimal basis of the kept edges (compiled); step C and every
descent step use one :class:`pipeline.so2.step_c.LaplacianSolver` per kept edge set (one
factorisation, or one AMG hierarchy with warm-started CG), never one per iteration; step 5
builds a new one only when the set of edges within ``c`` changes. The spectral starts and
the cluster moves (networkx bridges) run up to ``robust_spectral_max_cameras`` cameras.

References
----------
D. Borra, E. Lovisari, R. Carli, F. Fagnani, S. Zampieri, "Autonomous Calibration Algorithms
for Planar Networks of Cameras" (``../shared/paper.txt``; eq. 10, 14-18, Remark 5.1).
A. Singer, "Angular synchronization by eigenvectors and semidefinite programming", Appl.
Comput. Harmon. Anal. 30 (2011) (the spectral candidate).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.special import ndtri

from pipeline.config import SO2Config
from pipeline.geometry.angles import TWO_PI, q, wrap
from pipeline.graph.arrays import Adjacency, adjacency, connected_components
from pipeline.graph.cycles import CycleBasis, minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.spread import tree_spread
from pipeline.graph.trees import spanning_tree
from pipeline.so2.spectral import estimate_spectral
from pipeline.so2.step_c import LaplacianSolver, finish_estimate, solve_step_c, yaw_std_rad
from pipeline.so2.two_step import k_from_cycles
from pipeline.so2.types import SO2Info, YawEstimate

__all__ = [
    "RobustInfo",
    "bonferroni_sigmas",
    "cluster_moves",
    "cycle_closures",
    "descend_wrapped_cost",
    "estimate_robust",
    "mixture_scale",
    "reconnect_edges",
    "robust_scale",
    "tls_cost",
    "tls_descent",
    "wrapped_cost",
]

logger = logging.getLogger(__name__)

#: MAD to standard deviation for a normal distribution.
_MAD_TO_SIGMA = 1.482602218505602


@dataclass(frozen=True)
class RobustInfo(SO2Info):
    """:class:`~pipeline.so2.types.SO2Info` of the robust estimator, plus what it rejected.

    Attributes
    ----------
    rejected : (M,) bool
        Edges left out of the final estimate.
    rejected_reason : tuple of str
        One reason per rejected edge, in edge order.
    rejected_pairs : tuple of (str, str, str)
        ``(source id, target id, reason)`` of each rejected edge (ids survive the
        per-component relabelling of :func:`pipeline.so2.estimate.estimate_network`).
    scale_rad : float
        Noise scale ``s`` of a weight-1 edge (rad), from the cycle closures.
    path : {"clean", "outliers", "ambiguous", "outliers+ambiguous"}
        Which steps of the module docstring ran.
    candidate : str
        The candidate returned (``"minimal-cycles"``; step 5: ``"<start>+tls"``,
        ``"<start>+gnc"``, ``"... +cluster moves"``; step 6: ``"spectral"``, ``"... +descent"``).
    candidate_costs : dict of str to float
        Step 6: V of every candidate on the kept edges (rad^2); otherwise step 5's truncated
        costs (dimensionless); empty on the clean path.
    cycles_bad, cycles_ambiguous : int
        Bad and ambiguous cycles of the first basis (step 1).
    rounds : int
        Cycle-vote rounds plus residual-test rounds.
    """

    rejected: np.ndarray | None = None
    rejected_reason: tuple = ()
    rejected_pairs: tuple = ()
    scale_rad: float = float("nan")
    path: str = ""
    candidate: str = ""
    candidate_costs: dict = dataclasses.field(default_factory=dict)
    cycles_bad: int = 0
    cycles_ambiguous: int = 0
    rounds: int = 0


# --- helpers ----------------------------------------------------------------------------------


def _edge_residual(graph: MeasurementGraph, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``K = q(A theta - eta)`` and ``r = A theta - eta - 2 pi K = wrap(A theta - eta)``."""
    d = theta[graph.source] - theta[graph.target] - graph.eta_rad
    k = q(d)
    return k, d - TWO_PI * k


def robust_scale(u: np.ndarray, quantile: float = 0.5) -> float:
    """Normal-consistent scale of ``u`` from a quantile of ``|u|`` (0 for no entries).

    ``quantile(|u|) / Phi^-1((1 + quantile) / 2)``: the MAD scale ``1.4826 median |u|`` at
    0.5; a lower quantile is robust to a larger contaminated share (0.25: up to 75 %).

    >>> robust_scale(np.array([-1.0, 0.5, 1.0]))
    1.482602218505602
    """
    u = np.abs(np.asarray(u, dtype=np.float64))
    if u.size == 0:
        return 0.0
    if quantile == 0.5:
        return float(_MAD_TO_SIGMA * np.median(u))
    return float(np.quantile(u, quantile) / ndtri((1.0 + quantile) / 2.0))


def bonferroni_sigmas(count: int, alpha: float, floor: float) -> float:
    """``max(floor, Phi^-1(1 - alpha / (2 count)))``: a two-sided normal threshold that ``count``
    independent clean values all pass with probability about ``1 - alpha``.

    >>> round(bonferroni_sigmas(81, 0.01, 3.0), 3), bonferroni_sigmas(1, 0.5, 3.0)
    (3.839, 3.0)
    """
    if count <= 0:
        return float(floor)
    return float(max(floor, ndtri(1.0 - alpha / (2.0 * count))))


def wrapped_cost(graph: MeasurementGraph, theta: np.ndarray, weight: np.ndarray) -> float:
    """``V(theta) = sum_e w_e wrap(theta_s - theta_t - eta_e)^2`` (the paper's V, weighted)."""
    _, r = _edge_residual(graph, theta)
    return float(np.sum(weight * r**2))


def cycle_closures(graph: MeasurementGraph, basis: CycleBasis) -> tuple[np.ndarray, np.ndarray]:
    """``c_h = wrap(r_h eta)`` and ``b_h = sqrt(sum_{e in h} 1 / w_e)`` of every basis cycle.

    Sec. 5.2: ``r_h eta = r_h eps - 2 pi r_h K_bar``, so ``c_h = r_h eps`` while ``|r_h eps|
    < pi``, with standard deviation ``sigma b_h`` for edge noise of variance ``sigma^2 / w_e``.
    """
    R = basis.R
    if R.shape[0] == 0:
        return np.zeros(0), np.zeros(0)
    closure = wrap(R @ np.asarray(graph.eta_rad, dtype=np.float64))
    spread = np.sqrt(abs(R).astype(np.float64) @ (1.0 / np.asarray(graph.weight, np.float64)))
    return closure, spread


def _edge_subgraph(graph: MeasurementGraph, keep: np.ndarray) -> MeasurementGraph:
    idx = np.flatnonzero(keep)
    return MeasurementGraph(
        graph.camera_ids,
        graph.source[idx],
        graph.target[idx],
        graph.eta_rad[idx],
        graph.weight[idx],
        anchor=graph.anchor,
    )


def reconnect_edges(graph: MeasurementGraph, keep: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Add back, in ``order`` (edge indices), removed edges joining different components of
    the kept edges, until the kept edges connect the graph again (Kruskal on the removed)."""
    count, labels = connected_components(_edge_subgraph(graph, keep))
    if count == 1:
        return keep
    keep = keep.copy()
    parent = np.arange(count)

    def root(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for e in order.tolist():
        if keep[e]:
            continue
        a, b = root(labels[graph.source[e]]), root(labels[graph.target[e]])
        if a != b:
            parent[a] = b
            keep[e] = True
            count -= 1
            if count == 1:
                break
    return keep


def descend_wrapped_cost(
    graph: MeasurementGraph,
    theta0: np.ndarray,
    solver: LaplacianSolver,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Descend ``V(theta) = sum_e w_e wrap(A theta - eta)_e^2`` by re-deriving K.

    ``K = q(A theta - eta)`` (the region of eq. 10 holding theta), then step C (eq. 16) with
    that K; repeated while V falls by more than a relative ``1e-12``. Monotone: after the
    re-derivation ``V_K(theta) = V(theta)``, step C gives ``V_K(theta') <= V_K(theta)``, and
    ``V(theta') <= V_K(theta')`` for any K. The weights are fixed, so ``solver`` (one
    factorisation or AMG hierarchy of ``graph``) serves every step, warm-started on CG.

    Returns
    -------
    theta : (N,) float64
        Unwrapped, anchored.
    k : (M,) int64
        The K of the last step C (``theta`` minimises ``V_k``).
    cost : float
        ``V(theta)``.
    iterations : int
        Step C solves.
    """
    w = np.asarray(graph.weight, dtype=np.float64)
    theta = np.asarray(theta0, dtype=np.float64) - theta0[graph.anchor]
    k, r = _edge_residual(graph, theta)
    cost = float(np.sum(w * r**2))
    it = 0
    for it in range(1, int(max_iterations) + 1):  # noqa: B007 (returned)
        new, _, _ = solve_step_c(graph, k, solver, x0=theta)
        k_new, r = _edge_residual(graph, new)
        new_cost = float(np.sum(w * r**2))
        if new_cost >= cost * (1.0 - 1e-12):
            if new_cost <= cost:
                theta = new
            break
        theta, k, cost = new, k_new, new_cost
    k, r = _edge_residual(graph, theta)
    return theta, k, float(np.sum(w * r**2)), it


def tls_cost(graph: MeasurementGraph, theta: np.ndarray, s: float, c: float) -> float:
    """Truncated least squares ``sum_e min(u_e^2, c^2)``, ``u_e = wrap(A theta - eta)_e
    sqrt(w_e) / s`` (residuals in noise sigmas)."""
    _, r = _edge_residual(graph, theta)
    u = r * np.sqrt(np.asarray(graph.weight, dtype=np.float64)) / s
    return float(np.sum(np.minimum(u * u, c * c)))


def tls_descent(
    graph: MeasurementGraph,
    theta0: np.ndarray,
    s: float,
    c: float,
    config: SO2Config,
    c_start: float | None = None,
) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Robust step C: descend the truncated least-squares cost :func:`tls_cost` from ``theta0``.

    IRLS with the truncated loss: the inliers ``S = {e: |u_e| <= c}`` and ``K = q(A theta -
    eta)`` (the region of eq. 10 holding theta) are re-derived from the current estimate, then
    step C (eq. 16) on ``S`` with that K; ``S`` is completed by the removed edges of smallest
    ``|u|`` that reconnect the graph (step C needs a connected graph). Without reconnection
    each step is monotone (``cost(theta) = V_{S,K}(theta) + |S^c| c^2``, step C minimises
    ``V_{S,K}``, and the truncation and re-derivation can only lower it again); a level stops
    when the cost no longer falls (relative ``1e-12``) or after ``robust_tls_max_iterations``.

    ``c_start`` (graduated non-convexity): levels ``c_start, c_start / f, ...`` down to ``c``
    (``f = robust_gnc_factor``), each started from the last; with ``c_start`` at ``pi``
    sigmas every edge is in and the first level is the descent of V (:func:`descend_wrapped_cost`).
    A factorisation or AMG hierarchy is built only when ``S`` changes.

    Returns
    -------
    theta : (N,) float64
        Unwrapped, anchored.
    keep : (M,) bool
        ``S`` of the last step.
    cost : float
        :func:`tls_cost` at ``c``.
    solves : int
        Step C solves.
    """
    sw = np.sqrt(np.asarray(graph.weight, dtype=np.float64))
    theta = np.asarray(theta0, dtype=np.float64) - theta0[graph.anchor]
    levels = [float(c)]
    if c_start is not None and c_start > c:
        levels = []
        lev = float(c_start)
        while lev > c:
            levels.append(lev)
            lev /= float(config.robust_gnc_factor)
        levels.append(float(c))
    keep, sub, solver = None, None, None
    solves = 0
    for lev in levels:
        cost = tls_cost(graph, theta, s, lev)
        for _ in range(int(config.robust_tls_max_iterations)):
            k, r = _edge_residual(graph, theta)
            u = np.abs(r) * sw / s
            new_keep = reconnect_edges(graph, u <= lev, np.argsort(u, kind="stable"))
            if keep is None or not np.array_equal(new_keep, keep):
                keep = new_keep
                sub = _edge_subgraph(graph, keep)
                solver = LaplacianSolver(sub, config)
            new, _, _ = solve_step_c(sub, k[keep], solver, x0=theta)
            solves += 1
            new_cost = tls_cost(graph, new, s, lev)
            if new_cost >= cost * (1.0 - 1e-12):
                if new_cost <= cost:
                    theta = new
                break
            theta, cost = new, new_cost
    _, r = _edge_residual(graph, theta)
    keep = reconnect_edges(
        graph, np.abs(r) * sw / s <= c, np.argsort(np.abs(r) * sw, kind="stable")
    )
    return theta, keep, tls_cost(graph, theta, s, c), solves


def cluster_moves(
    graph: MeasurementGraph, theta: np.ndarray, s: float, c: float
) -> tuple[np.ndarray, int]:
    """Rotate whole clusters of cameras where that lowers :func:`tls_cost` (a global move).

    A part of the network joined to the rest mostly through outliers settles, under any
    local descent, at the rotation those outliers give (on the 100-camera random geometric
    graphs at 10 % outliers, clusters of 12-30 cameras behind 3-12 edges). The clusters are
    the components of the inlier graph (``|u_e| <= c``) once its bridges are removed (an
    outlier taken as an inlier is often the one edge holding a wrong cluster); each one but
    the largest is rotated by the offset, among those that make one of its crossing edges
    exact, of lowest truncated cost over the crossing edges, if that is below the current one.

    Returns
    -------
    theta : (N,) float64
    moved : int
        Clusters rotated.
    """
    import networkx as nx

    n = graph.num_cameras
    sw = np.sqrt(np.asarray(graph.weight, dtype=np.float64)) / s
    _, r = _edge_residual(graph, theta)
    inl = np.abs(r) * sw <= c
    a = np.minimum(graph.source, graph.target)[inl].tolist()
    b = np.maximum(graph.source, graph.target)[inl].tolist()
    pairs: dict = {}
    for x, y in zip(a, b, strict=True):
        pairs[(x, y)] = pairs.get((x, y), 0) + 1
    g = nx.Graph()
    g.add_nodes_from(range(n))
    g.add_edges_from(pairs)
    cut = [e for e in nx.bridges(g) if pairs.get((min(e), max(e)), 0) == 1]
    g.remove_edges_from(cut)
    comps = sorted(nx.connected_components(g), key=len)
    theta = np.asarray(theta, dtype=np.float64).copy()
    moved = 0
    for comp in comps[:-1]:
        ins = np.zeros(n, dtype=bool)
        ins[list(comp)] = True
        if ins[graph.anchor]:
            ins = ~ins  # rotate the rest instead: the anchor stays
        cross = np.flatnonzero(ins[graph.source] ^ ins[graph.target])
        if cross.size == 0:
            continue
        _, r = _edge_residual(graph, theta)
        rc, wc = r[cross], sw[cross]
        sg = np.where(ins[graph.source[cross]], 1.0, -1.0)
        delta = wrap(-rc * sg)
        u = wrap(rc[None, :] + sg[None, :] * delta[:, None]) * wc[None, :]
        vals = np.minimum(u * u, c * c).sum(axis=1)
        now = float(np.minimum((rc * wc) ** 2, c * c).sum())
        j = int(np.argmin(vals))
        if vals[j] < now * (1.0 - 1e-9) - 1e-12:
            theta[ins] += delta[j]
            moved += 1
    return theta - theta[graph.anchor], moved


# --- the estimator ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _MC:
    """The Minimal cycles-algorithm on one edge set: basis, K, solver, estimate."""

    graph: MeasurementGraph
    basis: CycleBasis
    k: np.ndarray
    solver: LaplacianSolver
    theta: np.ndarray
    iterations: int
    residual: float
    tree_kind: str
    timing: dict


def _minimal_cycles_estimate(
    graph: MeasurementGraph,
    config: SO2Config,
    adj: Adjacency | None = None,
    basis: CycleBasis | None = None,
) -> _MC:
    """Algorithm 2 (tree, T-minimal cycles, K by eq. 14, step C), as ``two_step`` does."""
    t0 = time.perf_counter()
    timing = {}
    # Step C's AMG hierarchy depends on L_w only: built in a thread while K is found.
    solver = LaplacianSolver(graph, config)
    solver.prepare_in_background()
    if basis is None:
        adj = adjacency(graph) if adj is None else adj
        tree = spanning_tree(graph, config.tree, grid_cols=config.grid_cols, adj=adj)
        timing["tree"] = time.perf_counter() - t0
        basis = minimal_cycles(graph, tree, adj, exact_max_length=config.minimal_exact_max_length)
        timing["cycles"] = time.perf_counter() - t0 - timing["tree"]
    t1 = time.perf_counter()
    k = k_from_cycles(graph, basis)
    t2 = time.perf_counter()
    theta_fe = tree_spread(graph, basis.tree, graph.eta_rad)
    theta, iters, rel = solve_step_c(graph, k, solver, x0=theta_fe)
    timing["k"] = t2 - t1
    timing["step_c"] = time.perf_counter() - t2
    return _MC(graph, basis, k, solver, theta, iters, rel, basis.tree.kind, timing)


def mixture_scale(
    closure: np.ndarray, spread: np.ndarray, iterations: int = 50
) -> tuple[float, float]:
    """Noise scale ``s`` of the closures under a clean-plus-outlier mixture, by EM.

    A clean cycle's closure is ``N(0, (s b_h)^2)``; a cycle through an outlier closes at a
    uniform angle, density ``1 / (2 pi)``. The fixed point of EM for ``(s, pi_clean)``,
    started at the lower-quartile scale, is robust to the outlier share: a quantile of
    ``|c_h / b_h|`` is not, since the uniform closures put mass near 0 too (10 % outlier
    edges on the 10 x 10 grid, 34 % of its cycles bad: the lower-quartile scale came out
    1.3-2.2x the true one, EM within the sampling error).

    Returns
    -------
    s : float
        Scale of a weight-1 edge (rad).
    clean_share : float
        ``pi_clean``, the fraction of clean cycles.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> c = np.r_[rng.normal(0, 0.2, 800), rng.uniform(-np.pi, np.pi, 400)]
    >>> s, share = mixture_scale(c, np.ones(c.size))
    >>> round(s, 2), round(share, 2)
    (0.2, 0.67)
    """
    z = np.asarray(closure, np.float64) / np.asarray(spread, np.float64)
    if z.size == 0:
        return 0.0, 1.0
    s = max(robust_scale(z, 0.25), 1e-12)
    share = 0.5
    z2 = z**2
    for _ in range(iterations):
        p_in = share * np.exp(-0.5 * z2 / s**2) / (s * spread * np.sqrt(TWO_PI))
        p_out = (1.0 - share) / TWO_PI
        resp = p_in / (p_in + p_out)
        total = float(resp.sum())
        if total <= 0:
            break
        s_new = max(float(np.sqrt(np.sum(resp * z2) / total)), 1e-12)
        share = min(max(total / z.size, 1e-6), 1.0 - 1e-9)
        done = abs(s_new - s) <= 1e-6 * s
        s = s_new
        if done:
            break
    return float(s), float(share)


def _scale(closure: np.ndarray, spread: np.ndarray, config: SO2Config) -> tuple[float, float]:
    """``(s, clean share)`` from the closures (module step 1); ``(1, 1)`` (weights = inverse
    variances) with too few."""
    if closure.size < config.robust_min_cycles:
        return 1.0, 1.0
    scale, share = mixture_scale(closure, spread)
    return max(scale, float(config.robust_min_scale_rad)), share


def _cycle_votes(
    graph: MeasurementGraph,
    basis: CycleBasis,
    bad: np.ndarray,
) -> np.ndarray:
    """Edges to remove: a greedy cover of the bad cycles (module step 3). Returns a mask."""
    R = abs(basis.R).astype(np.float64).tocsc()
    count = np.asarray(R.sum(axis=0)).ravel()
    Rb = sp.csc_matrix(R.multiply(bad.astype(np.float64)[:, None]))
    n_bad = np.asarray(Rb.sum(axis=0)).ravel()
    frac = np.divide(n_bad, count, out=np.zeros_like(n_bad), where=count > 0)
    cand = np.flatnonzero(n_bad > 0)
    order = cand[np.lexsort((cand, -n_bad[cand], -frac[cand]))]
    explained = ~bad.copy()
    remove = np.zeros(graph.num_edges, dtype=bool)
    ptr, rows = Rb.indptr, Rb.indices
    for e in order.tolist():
        hs = rows[ptr[e] : ptr[e + 1]]
        if not explained[hs].all():
            explained[hs] = True
            remove[e] = True
    return remove


def _residual_test(
    graph: MeasurementGraph,
    keep: np.ndarray | None,
    theta: np.ndarray | None,
    s: float,
    t_m: float,
    config: SO2Config,
) -> tuple[_MC, np.ndarray, int]:
    """Module step 4: keep the edges whose residual is within ``t_m s / sqrt(w_e)`` of the
    Minimal cycles estimate of the kept edges, until the kept set settles.

    Starts from the edge set ``keep`` or from the residuals of the yaws ``theta``.
    Returns the last estimate, its edge set and the rounds.
    """
    sw = np.sqrt(np.asarray(graph.weight, dtype=np.float64))

    def test(th):
        _, r = _edge_residual(graph, th)
        u = np.abs(r) * sw / s
        return reconnect_edges(graph, u <= t_m, np.argsort(u, kind="stable"))

    if keep is None:
        keep = test(theta)
    cur = _minimal_cycles_estimate(_edge_subgraph(graph, keep), config)
    rounds = 1
    for _ in range(int(config.robust_max_rounds)):
        new_keep = test(cur.theta)
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
        cur = _minimal_cycles_estimate(_edge_subgraph(graph, keep), config)
        rounds += 1
    return cur, keep, rounds


def estimate_robust(
    graph: MeasurementGraph, config: SO2Config | None = None, *, adj: Adjacency | None = None
) -> tuple[YawEstimate, RobustInfo]:
    """The robust estimator (module docstring, steps 1-5) on a connected, checked graph.

    Parameters
    ----------
    graph : MeasurementGraph
        Connected (``pipeline.so2.estimate.estimate_network`` calls this per component).
    config : SO2Config, optional
    adj : Adjacency, optional

    Returns
    -------
    estimate : YawEstimate
        ``k`` and ``residual_rad`` on every edge, rejected ones included (their residual is
        the wrapped one the estimate leaves them); ``yaw_std_rad`` from the kept edges.
    info : RobustInfo
    """
    config = SO2Config(method="robust") if config is None else config
    t0 = time.perf_counter()
    m = graph.num_edges
    w = np.asarray(graph.weight, dtype=np.float64)
    sw = np.sqrt(w)
    alpha = float(config.robust_alpha)

    # 1. The closure test on the Minimal cycles-algorithm's own basis.
    mc = _minimal_cycles_estimate(graph, config, adj)
    timing = dict(mc.timing)
    t1 = time.perf_counter()
    closure, spread = cycle_closures(graph, mc.basis)
    n_cyc = closure.size
    t_c = bonferroni_sigmas(n_cyc, alpha, config.robust_clean_sigmas)
    t_m = bonferroni_sigmas(m, alpha, config.robust_reject_sigmas)
    s, share0 = _scale(closure, spread, config)
    s0 = s

    bad0 = np.abs(closure) > t_c * s * spread
    amb0 = ~bad0 & (np.abs(closure) + t_c * s * spread >= TWO_PI)
    # EM finds outlier cycles the scale hides: it can widen s until no closure is bad (8 x 8
    # grid, 11 outliers >= 1.5 rad: s 1.75x the true one, clean share 0.60). Only where clean
    # closures stay well inside +-pi: at pi/3 noise they wrap and look partly uniform.
    low_share = share0 < float(config.robust_clean_share) and (
        n_cyc > 0 and t_c * s * float(np.median(spread)) < np.pi
    )
    _, r = _edge_residual(graph, mc.theta)
    big = np.abs(r) * sw > t_m * s
    timing["closure_test"] = time.perf_counter() - t1

    keep = np.ones(m, dtype=bool)
    t_rej, rej_name = t_m, f"so2.robust_reject_sigmas, Bonferroni over {m} edges"
    cur = mc
    rounds = 0
    path = "clean"
    candidate, costs = "minimal-cycles", {}
    if bad0.any() or amb0.any() or big.any() or low_share:
        t2 = time.perf_counter()
        path = ""
        # 3. Iterated cycle votes.
        t_v = float(config.robust_cycle_sigmas)
        if bad0.any() or big.any() or low_share:
            path = "outliers"
            basis, g_cur, idx = mc.basis, graph, np.arange(m)
            s_v = s0
            for _ in range(int(config.robust_max_rounds)):
                c_cur, b_cur = cycle_closures(g_cur, basis)
                bad = np.abs(c_cur) > t_v * s_v * b_cur
                if not bad.any():
                    break
                rounds += 1
                rm = _cycle_votes(g_cur, basis, bad)
                new_keep = keep.copy()
                new_keep[idx[rm]] = False
                removed_order = idx[rm][::-1]
                new_keep = reconnect_edges(graph, new_keep, removed_order)
                if np.array_equal(new_keep, keep):
                    break
                keep = new_keep
                idx = np.flatnonzero(keep)
                g_cur = _edge_subgraph(graph, keep)
                g_adj = adjacency(g_cur)
                basis = minimal_cycles(
                    g_cur,
                    spanning_tree(g_cur, "bfs", adj=g_adj),
                    g_adj,
                    exact_max_length=config.minimal_exact_max_length,
                )
                c_cur, b_cur = cycle_closures(g_cur, basis)
            # 4. Residual test, from the cycle votes' edges and from the spectral estimate of
            # all edges; the one of lowest truncated cost is kept.
            outcomes = {"cycle-votes": _residual_test(graph, keep, None, s, t_m, config)}
            starts = {"cycle-votes": outcomes["cycle-votes"][0].theta}
            if graph.num_cameras <= config.robust_spectral_max_cameras:
                cfg = dataclasses.replace(config, method="spectral", yaw_std="none")
                th_sp = estimate_spectral(graph, cfg)[0].yaw_rad
                outcomes["spectral"] = _residual_test(graph, None, th_sp, s, t_m, config)
                starts["spectral-test"] = outcomes["spectral"][0].theta
                starts["spectral"] = th_sp
            rounds += sum(n for _, _, n in outcomes.values())
            timing["outliers"] = time.perf_counter() - t2
            # 5. Robust step C: truncated least squares from each outcome, plain and by GNC
            # from "every edge in"; the lowest truncated cost is kept.
            t5 = time.perf_counter()
            c_tls = float(config.robust_tls_sigmas)
            c_gnc = np.pi * float(np.sqrt(w.max())) / s
            runs = {}
            for name, th in list(starts.items()):
                th_c = _residual_test(graph, None, th, s, c_tls, config)[0].theta
                starts[name + "+test"] = th_c
            for name, th in starts.items():
                runs[name + "+tls"] = tls_descent(graph, th, s, c_tls, config)
                runs[name + "+gnc"] = tls_descent(graph, th, s, c_tls, config, c_gnc)
            costs = {name: float(v[2]) for name, v in runs.items()}
            candidate = min(costs, key=costs.get)
            theta_t, keep, best_cost, _ = runs[candidate]
            if graph.num_cameras <= config.robust_spectral_max_cameras:
                for _ in range(int(config.robust_max_rounds)):
                    th_m, moved = cluster_moves(graph, theta_t, s, c_tls)
                    if not moved:
                        break
                    th_m, keep_m, cost_m, _ = tls_descent(graph, th_m, s, c_tls, config)
                    if cost_m >= best_cost * (1.0 - 1e-12):
                        break
                    theta_t, keep, best_cost = th_m, keep_m, cost_m
                    candidate = candidate.split(" ")[0] + " +cluster moves"
                    costs[candidate] = best_cost
            # Step C on the kept edges with the K of the TLS estimate (its fixed point), the
            # kept edges' minimal basis for step 6 and the yaw standard deviations.
            cur = _minimal_cycles_estimate(_edge_subgraph(graph, keep), config)
            k_kept, _ = _edge_residual(cur.graph, theta_t)
            theta_k, iters, rel = solve_step_c(cur.graph, k_kept, cur.solver, x0=theta_t)
            cur = dataclasses.replace(cur, theta=theta_k, k=k_kept, iterations=iters, residual=rel)
            t_rej, rej_name = c_tls, "so2.robust_tls_sigmas, truncated least squares"
            timing["tls"] = time.perf_counter() - t5
        # 6. Joint K decision when the kept basis has an ambiguous cycle.
        t3 = time.perf_counter()
        g_cur = cur.graph
        c_cur, b_cur = cycle_closures(g_cur, cur.basis)
        if np.any(np.abs(c_cur) + t_c * s * b_cur >= TWO_PI):
            path = "ambiguous" if not path else path + "+ambiguous"
            starts = {"minimal-cycles": cur.theta}
            if g_cur.num_cameras <= config.robust_spectral_max_cameras:
                cfg = dataclasses.replace(config, method="spectral", yaw_std="none")
                starts["spectral"] = estimate_spectral(g_cur, cfg)[0].yaw_rad
            runs = {}
            for name, th in starts.items():
                runs[name] = (wrapped_cost(g_cur, th, g_cur.weight), th)
                th_d, _, v_d, _ = descend_wrapped_cost(
                    g_cur, th, cur.solver, config.robust_descent_max_iterations
                )
                runs[name + "+descent"] = (v_d, th_d)
            candidate = min(runs, key=lambda n: runs[n][0])
            costs = {n: float(v[0]) for n, v in runs.items()}
            theta = runs[candidate][1]
            k_kept, _ = _edge_residual(g_cur, theta)
            if candidate != "minimal-cycles":
                cur = dataclasses.replace(cur, theta=theta, k=k_kept)
        timing["joint"] = time.perf_counter() - t3

    # The estimate on every edge: kept edges with the K of the last step C, rejected ones with
    # the region of theta (their wrapped residual).
    t4 = time.perf_counter()
    theta = cur.theta
    k_full, _ = _edge_residual(graph, theta)
    if path == "clean":
        k_full = np.asarray(mc.k, dtype=np.int64)
    else:
        k_full[keep] = cur.k
    std, _ = yaw_std_rad(cur.graph, config, cur.solver)
    timing["yaw_std"] = time.perf_counter() - t4
    est, _ = finish_estimate(graph, theta, k_full, "robust", std)
    dof = int(keep.sum()) - graph.num_cameras + 1
    res = est.residual_rad
    vf = float(np.sum(w[keep] * res[keep] ** 2) / dof) if dof > 0 else None
    rejected = ~keep
    _, r_wrapped = _edge_residual(graph, theta)
    reasons = tuple(
        f"robust: residual {np.degrees(abs(x)):.2f} deg = {abs(x) * np.sqrt(we) / s:.1f} noise "
        f"sigmas (> {t_rej:.2f}: {rej_name})"
        for x, we in zip(r_wrapped[rejected].tolist(), w[rejected].tolist(), strict=True)
    )
    ids = graph.camera_ids
    pairs = tuple(
        (ids[a], ids[b], why)
        for a, b, why in zip(
            graph.source[rejected].tolist(), graph.target[rejected].tolist(), reasons, strict=True
        )
    )
    timing["total"] = time.perf_counter() - t0
    info = RobustInfo(
        method="robust",
        tree=mc.tree_kind,
        cycles="minimal",
        k_hat=k_full,
        tree_edge_mask=mc.basis.tree.edge_mask,
        num_cycles=m - graph.num_cameras + 1,
        max_cycle_length=cur.basis.max_length,
        solver=cur.solver.kind,
        iterations=int(cur.iterations),
        converged=cur.solver.kind != "amg-cg" or cur.residual <= cur.solver.rtol,
        solver_residual=float(cur.residual),
        variance_factor=vf,
        timing_s=timing,
        rejected=rejected,
        rejected_reason=reasons,
        rejected_pairs=pairs,
        scale_rad=float(s),
        path=path,
        candidate=candidate,
        candidate_costs=costs,
        cycles_bad=int(bad0.sum()),
        cycles_ambiguous=int(amb0.sum()),
        rounds=rounds,
    )
    logger.debug(
        "robust: %d cameras, %d edges; path %s (%d bad, %d ambiguous cycles); candidate %s; "
        "%d rejected",
        graph.num_cameras,
        m,
        path,
        info.cycles_bad,
        info.cycles_ambiguous,
        candidate,
        int(rejected.sum()),
    )
    return est, info
