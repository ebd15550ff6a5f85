"""A robust SO(2) estimator (``so2.method = "robust"``, the default): outlier edges are
found and rejected, and the K class is decided jointly over several candidates.

Beyond the paper. The two-step estimators (:mod:`pipeline.so2`) take every measurement as
``eta_e = wrap(theta_s - theta_t + eps_e)`` with ``|eps_e|`` small (Remark 5.1); one wrong
edge (a mismatched pair, a uniform random angle) corrupts ``q(r eta)`` on every basis cycle
through it, and step C then spreads the error over the network (``camnet bench outliers``:
at 5 % outliers a third of the 10 x 10 grids end with ``W_al > 1``). This module:

1. **Cycle votes** (before any K is decided). For each cycle ``h`` of the T-minimal basis
   (:func:`pipeline.graph.cycles.minimal_cycles`), ``z_h = wrap(r_h eta) / sqrt(sum_{e in h}
   1 / w_e)`` is the cycle's closure in units of its own noise (``r_h eta = r_h eps -
   2 pi r_h K_bar``, Sec. 5.2, so ``wrap(r_h eta) = r_h eps`` while ``|r_h eps| < pi``).
   A cycle with ``|z_h| > robust_cycle_sigmas * s`` (``s`` a MAD scale of the ``z_h``)
   votes against its edges; an edge's start weight is ``w_e (1 - f_e)^2`` with ``f_e`` the
   fraction of its basis cycles that vote against it.
2. **Candidates.** The Minimal cycles-algorithm's K (Algorithm 2) solved with the start
   weights, and Singer's spectral estimate (:func:`pipeline.baselines.estimate_spectral`)
   on the start weights (up to ``robust_spectral_max_cameras`` cameras; the dense
   eigensolver is cheap there, LOBPCG is not at 10^6 cameras).
3. **Robust step C** from each candidate: iteratively reweighted least squares on the
   wrapped residuals with the Geman-McClure loss. Each iteration re-derives ``K_e =
   q(theta_s - theta_t - eta_e)`` from the current estimate (the region of eq. 10 it lies
   in, so ``r_e = wrap(theta_s - theta_t - eta_e)``), rescales ``u_e = r_e sqrt(w_e) / s``
   with a MAD scale ``s`` of the current residuals, sets ``omega_e = w_e / (1 +
   (u_e / c)^2)^2`` (``c = robust_loss_scale``) and solves eq. (16) with the weights
   ``omega`` and that K.
4. **Rejection and descent.** Edges with ``|u_e| > robust_reject_sigmas`` are rejected;
   on the kept edges ``V(theta) = sum_e w_e wrap(theta_s - theta_t - eta_e)^2`` is
   descended by re-deriving K from theta and solving step C until V stops falling (each
   step cannot raise V: the new K makes ``V_K(theta) = V(theta)``, step C minimises
   ``V_K``, and ``V <= V_K`` everywhere).
   Fast path: when no cycle votes against its edges and the best plain descent (step 5)
   leaves no residual beyond ``robust_reject_sigmas``, steps 3-4 are skipped.
5. **Joint decision.** Among the candidates, the one with the lowest truncated cost
   ``sum_e w_e min(r_e^2, (t s)^2)`` (``t = robust_reject_sigmas``, ``s`` the smallest of
   the candidates' scales): on the kept edges it is V, and each rejected edge pays a fixed
   price.

Every rejected edge is reported with its reason (:class:`RobustInfo.rejected`;
``camnet estimate`` writes them to ``result.json``'s ``dropped_edges``).

Scaling. Arrays and sparse matrices throughout; the cycle votes are one sparse product;
each robust iteration is one step C solve: a fresh factorisation on the direct path (up to
``direct_max_cameras``) and, on the AMG path, CG preconditioned by the hierarchy of the
unweighted Laplacian, built once (the weights stay within ``robust_min_weight`` of it).

References
----------
D. Borra, E. Lovisari, R. Carli, F. Fagnani, S. Zampieri, "Autonomous Calibration Algorithms
for Planar Networks of Cameras" (``../shared/paper.txt``; eq. 10, 14-18, Remark 5.1).
S. Geman, D. E. McClure, "Statistical methods for tomographic image reconstruction", Bull.
Int. Stat. Inst. 52 (1987) (the loss ``rho(u) = u^2 / (2 (1 + u^2))``).
A. Singer, "Angular synchronization by eigenvectors and semidefinite programming", Appl.
Comput. Harmon. Anal. 30 (2011) (the spectral candidate).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np

from pipeline.config import SO2Config
from pipeline.geometry.angles import TWO_PI, q, wrap
from pipeline.graph.arrays import Adjacency, adjacency, connected_components, laplacian
from pipeline.graph.cycles import CycleBasis, minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import spanning_tree
from pipeline.so2.types import SO2Info, YawEstimate

__all__ = [
    "RobustInfo",
    "cycle_votes",
    "descend_wrapped_cost",
    "estimate_robust",
    "irls",
    "robust_scale",
    "wrapped_cost",
]

logger = logging.getLogger(__name__)

#: MAD to standard deviation for a normal distribution.
_MAD_TO_SIGMA = 1.482602218505602


@dataclass(frozen=True)
class RobustInfo(SO2Info):
    """:class:`~pipeline.types.SO2Info` of the robust estimator, plus what it rejected.

    Attributes
    ----------
    rejected : (M,) bool
        Edges left out of the final step C.
    rejected_reason : tuple of str
        One reason per rejected edge, in edge order.
    rejected_pairs : tuple of (str, str, str)
        ``(source id, target id, reason)`` of each rejected edge (ids survive the
        per-component relabelling of :func:`pipeline.so2.estimate_network`).
    scale_rad : float
        Robust noise scale ``s`` of a weight-1 edge at the end (rad).
    candidate : str
        The candidate kept (``"minimal-cycles"`` or ``"spectral"``).
    candidate_costs : dict of str to float
        Truncated cost of every candidate (rad^2).
    cycle_votes_against : int
        Basis cycles that voted against their edges.
    irls_iterations : int
        Robust iterations of the kept candidate.
    """

    rejected: np.ndarray | None = None
    rejected_reason: tuple = ()
    rejected_pairs: tuple = ()
    scale_rad: float = float("nan")
    candidate: str = ""
    candidate_costs: dict = dataclasses.field(default_factory=dict)
    cycle_votes_against: int = 0
    irls_iterations: int = 0


# --- helpers ----------------------------------------------------------------------------------


def _edge_residual(graph: MeasurementGraph, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``K = q(A theta - eta)`` and ``r = A theta - eta - 2 pi K = wrap(A theta - eta)``."""
    d = theta[graph.source] - theta[graph.target] - graph.eta_rad
    k = q(d)
    return k, d - TWO_PI * k


def robust_scale(u: np.ndarray, dof_ratio: float = 1.0, quantile: float = 0.5) -> float:
    """MAD scale ``1.4826 median |u|`` times ``sqrt(dof_ratio)`` (0 for no entries).

    ``quantile`` other than 0.5: the normal-consistent scale from that quantile of ``|u|``
    (``quantile(|u|) / Phi^-1((1 + quantile) / 2)``), robust to a larger contaminated share.

    ``dof_ratio = M / (M - N + 1)`` turns least-squares residuals, which are shrunk by the
    fit (their sum of squares has ``M - N + 1`` degrees of freedom), into the noise scale.

    >>> robust_scale(np.array([-1.0, 0.5, 1.0]))
    1.482602218505602
    """
    u = np.abs(np.asarray(u, dtype=np.float64))
    if u.size == 0:
        return 0.0
    if quantile == 0.5:
        return float(_MAD_TO_SIGMA * np.median(u) * np.sqrt(dof_ratio))
    from scipy.special import ndtri

    z = float(ndtri((1.0 + quantile) / 2.0))
    return float(np.quantile(u, quantile) / z * np.sqrt(dof_ratio))


def wrapped_cost(graph: MeasurementGraph, theta: np.ndarray, weight: np.ndarray) -> float:
    """``V(theta) = sum_e w_e wrap(theta_s - theta_t - eta_e)^2`` (the paper's V, weighted)."""
    _, r = _edge_residual(graph, theta)
    return float(np.sum(weight * r**2))


#: Up to this many cameras step C with changing weights factors a dense Laplacian (LAPACK
#: Cholesky, ~0.1 ms at 100 cameras); scipy.sparse's per-call costs were 10 ms per solve.
_DENSE_MAX_CAMERAS = 400


class _StepC:
    """Eq. (16) with changing weights on one graph: ``L_omega theta = A^T omega (eta + 2 pi K)``.

    The anchor is grounded as in :class:`pipeline.so2.LaplacianSolver` (``L + d e_a e_a^T``,
    the same solution with ``theta_anchor = 0``). Dense path (up to ``_DENSE_MAX_CAMERAS``):
    Cholesky of the dense matrix. Sparse direct path: the nonzero pattern of ``L`` is fixed,
    so ``L.data`` is one sparse product ``P omega``, then SuperLU. AMG path (above
    ``direct_max_cameras``): CG on the grounded ``L_omega`` preconditioned by the hierarchy of
    ``L_w`` (built once), which stays a good preconditioner while ``omega / w`` is bounded
    below (``robust_min_weight``).
    """

    def __init__(self, graph: MeasurementGraph, config: SO2Config):
        import scipy.sparse as sp

        from pipeline.so2.step_c import LaplacianSolver

        self.graph = graph
        self.config = config
        self._cls = LaplacianSolver
        n, m = graph.num_cameras, graph.num_edges
        self.n = n
        self.s = np.asarray(graph.source, dtype=np.int64)
        self.t = np.asarray(graph.target, dtype=np.int64)
        self.a = int(graph.anchor)
        self.base = None
        if n <= _DENSE_MAX_CAMERAS:
            self.kind = "dense"
            return
        self.base = LaplacianSolver(graph, config)
        self.kind = self.base.kind
        if self.kind == "direct":
            e = np.arange(m)
            rows = np.concatenate([self.s, self.t, self.s, self.t])
            cols = np.concatenate([self.s, self.t, self.t, self.s])
            coef = np.concatenate([np.ones(2 * m), -np.ones(2 * m)])
            key = rows * n + cols
            uniq, pos = np.unique(key, return_inverse=True)
            # CSC order: by column, then row.
            ur, uc = uniq // n, uniq % n
            order = np.lexsort((ur, uc))
            rank = np.empty_like(order)
            rank[order] = np.arange(order.size)
            self._P = sp.csr_matrix(
                (coef, (rank[pos], np.concatenate([e, e, e, e]))), shape=(uniq.size, m)
            )
            self._indices = ur[order].astype(np.int32)
            self._indptr = np.searchsorted(uc[order], np.arange(n + 1)).astype(np.int32)
            self._diag_a = int(rank[np.searchsorted(uniq, self.a * n + self.a)])

    def _rhs(self, omega: np.ndarray, k: np.ndarray) -> np.ndarray:
        y = self.graph.eta_rad + TWO_PI * np.asarray(k, dtype=np.float64)
        wy = omega * y
        return np.bincount(self.s, weights=wy, minlength=self.n) - np.bincount(
            self.t, weights=wy, minlength=self.n
        )

    def solve(self, omega: np.ndarray, k: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """The anchored minimiser of ``sum_e omega_e (theta_s - theta_t - eta_e - 2 pi k_e)^2``."""
        import scipy.linalg
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        rhs = self._rhs(omega, k)
        n, a = self.n, self.a
        if n == 1:
            return np.zeros(1)
        if self.kind == "dense":
            lap = np.zeros((n, n))
            np.add.at(lap, (self.s, self.s), omega)
            np.add.at(lap, (self.t, self.t), omega)
            np.add.at(lap, (self.s, self.t), -omega)
            np.add.at(lap, (self.t, self.s), -omega)
            lap[a, a] *= 2.0
            x = scipy.linalg.cho_solve(
                scipy.linalg.cho_factor(lap, lower=True, check_finite=False),
                rhs,
                check_finite=False,
            )
        elif self.kind == "direct":
            data = self._P @ omega
            data[self._diag_a] *= 2.0
            mat = sp.csc_matrix((data, self._indices, self._indptr), shape=(n, n))
            lu = spla.splu(
                mat,
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
            x = lu.solve(rhs)
        else:
            solver = self._cls(self.graph, self.config, laplacian(self.graph, omega))
            solver._ml = self.base._amg()  # same sparsity, weights within a bounded ratio
            x, _, _ = solver.solve(rhs, x0=x0)
        return x - x[a]


# --- 1. cycle votes -------------------------------------------------------------------------


def cycle_votes(
    graph: MeasurementGraph, basis: CycleBasis, sigmas: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Cycle consistency before K: the fraction of each edge's basis cycles that do not close.

    ``z_h = wrap(r_h eta) / sqrt(sum_{e in h} 1 / w_e)`` (Sec. 5.2: ``wrap(r_h eta) = r_h eps``
    while ``|r_h eps| < pi``); a cycle is against its edges when ``|z_h| > sigmas * s``,
    ``s`` the MAD scale of the ``z_h``.

    Returns
    -------
    against : (M,) float64
        Fraction in [0, 1] of the basis cycles through each edge that are against it (0 for
        edges on no basis cycle).
    bad_cycle : (C,) bool
    scale : float
        ``s`` (rad, for a weight-1 edge).
    """
    R = basis.R
    if R.shape[0] == 0:
        return np.zeros(graph.num_edges), np.zeros(0, dtype=bool), 0.0
    absR = abs(R).astype(np.float64)
    closure = wrap(R @ graph.eta_rad)
    spread = np.sqrt(absR @ (1.0 / graph.weight))
    z = closure / spread
    s = robust_scale(z, quantile=0.25)
    bad = np.abs(z) > sigmas * max(s, 1e-12)
    count = np.asarray(absR.sum(axis=0)).ravel()
    n_bad = absR.T @ bad.astype(np.float64)
    against = np.divide(n_bad, count, out=np.zeros_like(n_bad), where=count > 0)
    return against, bad, s


# --- 3-4. robust step C and descent -------------------------------------------------------------


def irls(
    graph: MeasurementGraph,
    theta0: np.ndarray,
    config: SO2Config,
    step: _StepC | None = None,
) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Robust step C by iteratively reweighted least squares (Geman-McClure), module step 3.

    The scale is fixed per stage, not re-estimated every iteration: re-estimating it at each
    reweighting let it shrink onto a tight subset of the inliers (short-tailed uniform noise
    on the 10 x 10 grid rejected 3-35 good edges of 180 that way). Stage 1 takes the scale
    ``s0`` of the start's residuals, stage 2 the scale of stage 1's result, each iterated to
    convergence (GNC-like: a wide loss first, then the right one).

    Parameters
    ----------
    graph : MeasurementGraph
        Connected; ``weight`` are the base weights ``w``.
    theta0 : (N,) float64
        Start (rad), anchored.
    config : SO2Config
        ``robust_loss_scale`` (``c``), ``robust_max_iterations``, ``robust_tol_rad``,
        ``robust_min_weight``, ``robust_min_scale_rad``.

    Returns
    -------
    theta : (N,) float64
        Unwrapped, anchored.
    u : (M,) float64
        Normalised residuals ``wrap(A theta - eta) sqrt(w) / s``.
    scale : float
        ``s`` (rad for a weight-1 edge).
    iterations : int
    """
    step = _StepC(graph, config) if step is None else step
    w = graph.weight
    dof = graph.num_edges - graph.num_cameras + 1
    ratio = graph.num_edges / dof if dof > 0 else 1.0
    c = float(config.robust_loss_scale)
    floor = float(config.robust_min_scale_rad)
    theta = np.asarray(theta0, dtype=np.float64) - theta0[graph.anchor]
    sw = np.sqrt(w)
    total = 0

    def iterate(theta, s, max_it):
        nonlocal total
        for _ in range(max_it):
            total += 1
            k, r = _edge_residual(graph, theta)
            u = r * sw / s
            omega = w * np.maximum(1.0 / (1.0 + (u / c) ** 2) ** 2, config.robust_min_weight)
            new = step.solve(omega, k, x0=theta)
            change = float(np.max(np.abs(wrap(new - theta)))) if new.size else 0.0
            theta = new
            if change < config.robust_tol_rad:
                break
        return theta

    # Graduated non-convexity: the loss starts wide (c s = the largest residual) and
    # narrows by robust_gnc_factor per stage to c s_target, s_target from the lower quartile
    # of the start's residuals (robust to 75 % contamination).
    _, r = _edge_residual(graph, theta)
    ur = np.abs(r * sw)
    s_target = max(robust_scale(ur, ratio, quantile=0.25), floor)
    s = max(float(ur.max()) / c if ur.size else floor, s_target)
    while s > s_target:
        theta = iterate(theta, s, int(config.robust_gnc_iterations))
        s = max(s / float(config.robust_gnc_factor), s_target)
    theta = iterate(theta, s_target, int(config.robust_max_iterations))
    # Final stage at the scale of the converged residuals (median).
    _, r = _edge_residual(graph, theta)
    s = max(robust_scale(r * sw, ratio), floor)
    theta = iterate(theta, s, int(config.robust_max_iterations))
    _, r = _edge_residual(graph, theta)
    return theta, r * sw / s, s, total


def descend_wrapped_cost(
    graph: MeasurementGraph,
    theta0: np.ndarray,
    weight: np.ndarray,
    config: SO2Config,
    step: _StepC | None = None,
) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Descend ``V(theta) = sum_e weight_e wrap(A theta - eta)_e^2`` by re-deriving K.

    ``K = q(A theta - eta)`` (the region of eq. 10 holding theta), then step C (eq. 16) with
    that K; repeated while V falls by more than a relative ``1e-12``. Monotone: after the
    re-derivation ``V_K(theta) = V(theta)``, step C gives ``V_K(theta') <= V_K(theta)``, and
    ``V(theta') <= V_K(theta')`` for any K.

    Returns
    -------
    theta : (N,) float64
        Unwrapped, anchored.
    k : (M,) int64
        The K of the last step C (``theta`` minimises ``V_k``).
    cost : float
        ``V(theta)``.
    iterations : int
    """
    step = _StepC(graph, config) if step is None else step
    theta = np.asarray(theta0, dtype=np.float64) - theta0[graph.anchor]
    k, r = _edge_residual(graph, theta)
    cost = float(np.sum(weight * r**2))
    it = 0
    for it in range(1, int(config.robust_max_iterations) + 1):  # noqa: B007 (returned)
        new = step.solve(weight, k, x0=theta)
        k_new, r = _edge_residual(graph, new)
        new_cost = float(np.sum(weight * r**2))
        if new_cost >= cost * (1.0 - 1e-12):
            if new_cost <= cost:
                theta = new
            break
        theta, k, cost = new, k_new, new_cost
    k, r = _edge_residual(graph, theta)
    return theta, k, float(np.sum(weight * r**2)), it


# --- the estimator ------------------------------------------------------------------------------


def _spectral_start(graph: MeasurementGraph, weight: np.ndarray, config: SO2Config) -> np.ndarray:
    from pipeline.so2.spectral import estimate_spectral

    g = dataclasses.replace(graph, weight=weight)
    cfg = dataclasses.replace(config, method="spectral", yaw_std="none")
    est, _ = estimate_spectral(g, cfg)
    return est.yaw_rad


def estimate_robust(
    graph: MeasurementGraph, config: SO2Config | None = None, *, adj: Adjacency | None = None
) -> tuple[YawEstimate, RobustInfo]:
    """The robust estimator (module docstring, steps 1-5) on a connected, checked graph.

    Parameters
    ----------
    graph : MeasurementGraph
        Connected (``pipeline.so2.estimate_network`` calls this per component).
    config : SO2Config, optional
    adj : Adjacency, optional

    Returns
    -------
    estimate : YawEstimate
        ``k`` and ``residual_rad`` on every edge, rejected ones included (their residual is
        what the estimate leaves them); ``yaw_std_rad`` from the kept edges' Laplacian.
    info : RobustInfo
    """
    from pipeline.so2.step_c import finish_estimate, yaw_std_rad
    from pipeline.so2.two_step import k_from_cycles

    config = SO2Config(method="robust") if config is None else config
    t0 = time.perf_counter()
    adj = adjacency(graph) if adj is None else adj
    tree = spanning_tree(graph, config.tree, grid_cols=config.grid_cols, adj=adj)
    basis = minimal_cycles(graph, tree, adj, exact_max_length=config.minimal_exact_max_length)
    t_cycles = time.perf_counter()
    w = np.asarray(graph.weight, dtype=np.float64)
    against, bad_cycle, _ = cycle_votes(graph, basis, config.robust_cycle_sigmas)
    w0 = w * np.maximum((1.0 - against) ** 2, config.robust_min_weight)
    step = _StepC(graph, config)
    t_votes = time.perf_counter()

    starts: dict[str, np.ndarray] = {}
    k_mc = k_from_cycles(graph, basis)
    starts["minimal-cycles"] = step.solve(w0, k_mc)
    voted_out = against >= 1.0
    if voted_out.any():
        # Keep the voted-out edges a maximum spanning tree on the vote (1 - f) needs, so the
        # rest stays connected (a corner camera's two edges share one cycle).
        from pipeline.graph.trees import max_weight_tree

        g_vote = dataclasses.replace(graph, weight=1.0 - against + 1e-3)
        voted_out &= ~max_weight_tree(g_vote, adj).edge_mask
        # Outliers from cycle consistency before K is decided: the Minimal cycles-algorithm
        # on the edges not voted out by all of their basis cycles (if they stay connected).
        idx = np.flatnonzero(~voted_out)
        sub = MeasurementGraph(
            graph.camera_ids,
            graph.source[idx],
            graph.target[idx],
            graph.eta_rad[idx],
            graph.weight[idx],
            anchor=graph.anchor,
        )
        if connected_components(sub)[0] == 1:
            sub_adj = adjacency(sub)
            sub_tree = spanning_tree(sub, "bfs", adj=sub_adj)
            sub_basis = minimal_cycles(
                sub, sub_tree, sub_adj, exact_max_length=config.minimal_exact_max_length
            )
            k_v = np.zeros(graph.num_edges, dtype=np.int64)
            k_v[idx] = k_from_cycles(sub, sub_basis)
            wv = np.where(voted_out, w * config.robust_rejected_weight, w)
            starts["minimal-cycles-voted"] = step.solve(wv, k_v)
    if graph.num_cameras <= config.robust_spectral_max_cameras:
        starts["spectral"] = _spectral_start(graph, w0, config)
    t_starts = time.perf_counter()

    # Fast path, no evidence of outliers: descend V from every candidate (the joint K
    # decision) and keep the lowest V, unless a cycle voted against its edges or the best
    # descent leaves a residual beyond robust_reject_sigmas robust scales.
    dof = graph.num_edges - graph.num_cameras + 1
    ratio = graph.num_edges / dof if dof > 0 else 1.0
    t_rej = float(config.robust_reject_sigmas)
    sw = np.sqrt(w)
    plain = {}
    for name, theta0 in starts.items():
        theta_d, k_d, v, d_it = descend_wrapped_cost(graph, theta0, w, config, step)
        plain[name] = (v, theta_d, k_d, d_it)
    best = min(plain, key=lambda n: plain[n][0])
    _, r_best = _edge_residual(graph, plain[best][1])
    s_best = max(robust_scale(r_best * sw, ratio), float(config.robust_min_scale_rad))
    outliers_seen = bool(bad_cycle.any()) or bool(np.any(np.abs(r_best * sw) > t_rej * s_best))
    t_irls = time.perf_counter()
    if not outliers_seen:
        cost, theta, k_hat, iters = plain[best]
        keep = np.ones(graph.num_edges, dtype=bool)
        scale = s_best
        finals = {n: (f[0],) for n, f in plain.items()}
    else:
        runs = {}
        for name, theta0 in starts.items():
            # Each start as it is (a voted-out start may already be right: IRLS's wide first
            # stages could pull it away) and after the robust step C.
            _, r0 = _edge_residual(graph, theta0)
            s0 = max(robust_scale(r0 * sw, ratio), float(config.robust_min_scale_rad))
            runs[name] = (theta0 - theta0[graph.anchor], r0 * sw / s0, s0, 0)
            runs[name + "+irls"] = irls(graph, theta0, config, step)
        t_irls = time.perf_counter()
        finals = {}
        for name, (theta, u, s, iters) in runs.items():
            keep = np.abs(u) <= t_rej
            theta_f = theta
            # Reject, descend on the kept edges, re-test at the kept edges' scale; until the
            # kept set settles (the IRLS residuals still carry the outliers' floor weight).
            for _ in range(3):
                wk = np.where(keep, w, w * config.robust_rejected_weight)
                theta_f, k_f, _, d_it = descend_wrapped_cost(graph, theta_f, wk, config, step)
                iters += d_it
                _, r = _edge_residual(graph, theta_f)
                # The kept residuals' own scale, without the M / (M - N + 1) correction:
                # the test is on residuals, which the fit shrinks alike.
                s = max(robust_scale(r[keep] * sw[keep]), float(config.robust_min_scale_rad))
                new_keep = np.abs(r * sw) <= t_rej * s
                if np.array_equal(new_keep, keep):
                    break
                keep = new_keep
            finals[name] = [None, theta_f, k_f, keep, s, iters]
        s_common = min(f[4] for f in finals.values())
        for f in finals.values():
            _, r = _edge_residual(graph, f[1])
            f[0] = float(np.sum(np.minimum(w * r**2, (t_rej * s_common) ** 2)))
        best = min(finals, key=lambda n: finals[n][0])
        cost, theta, k_hat, keep, scale, iters = finals[best]
    t_final = time.perf_counter()

    kept_graph = dataclasses.replace(graph, weight=np.where(keep, w, w * 1e-9))
    std, _ = yaw_std_rad(kept_graph, config)
    t_std = time.perf_counter()
    est, vf = finish_estimate(graph, theta, k_hat, "robust", std)
    dof = int(keep.sum()) - graph.num_cameras + 1
    r = est.residual_rad
    if dof > 0 and not keep.all():
        vf = float(np.sum(w[keep] * r[keep] ** 2) / dof)
    rejected = ~keep
    _, r_wrapped = _edge_residual(graph, theta)
    reasons = tuple(
        f"robust: residual {np.degrees(abs(x)):.2f} deg = {abs(x) * np.sqrt(we) / scale:.1f} "
        f"robust sigmas (> so2.robust_reject_sigmas = {t_rej:g})"
        for x, we in zip(r_wrapped[rejected].tolist(), w[rejected].tolist(), strict=True)
    )
    ids = graph.camera_ids
    pairs = tuple(
        (ids[a], ids[b], why)
        for a, b, why in zip(
            graph.source[rejected].tolist(), graph.target[rejected].tolist(), reasons, strict=True
        )
    )
    t_end = time.perf_counter()
    info = RobustInfo(
        method="robust",
        tree=tree.kind,
        cycles="minimal",
        k_hat=k_hat,
        tree_edge_mask=tree.edge_mask,
        num_cycles=graph.num_edges - graph.num_cameras + 1,
        max_cycle_length=basis.max_length,
        solver=step.kind,
        iterations=int(iters),
        converged=True,
        solver_residual=0.0,
        variance_factor=vf if dof > 0 else None,
        timing_s={
            "cycles": t_cycles - t0,
            "votes": t_votes - t_cycles,
            "starts": t_starts - t_votes,
            "irls": t_irls - t_starts,
            "descent": t_final - t_irls,
            "yaw_std": t_std - t_final,
            "total": t_end - t0,
        },
        rejected=rejected,
        rejected_reason=reasons,
        rejected_pairs=pairs,
        scale_rad=float(scale),
        candidate=best,
        candidate_costs={n: float(f[0]) for n, f in finals.items()},
        cycle_votes_against=int(bad_cycle.sum()),
        irls_iterations=int(iters),
    )
    logger.debug(
        "robust: %d cameras, %d edges; %d cycles against; candidate %s; %d rejected",
        graph.num_cameras,
        graph.num_edges,
        info.cycle_votes_against,
        best,
        int(rejected.sum()),
    )
    return est, info
