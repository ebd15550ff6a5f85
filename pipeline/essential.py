"""Essential matrices from matched keypoints: RANSAC, eight-point and five-point routes.

Routes 1 and 2 of stage 3 (issue 5). Route 1 is the relative pose the paper names
(Sec. 4, eq. 8: "the so-called eight points algorithm [14]"): the normalised
eight-point algorithm inside RANSAC, hypotheses scored on the Sampson error, the
winner projected onto the essential manifold, refitted on its inliers and
decomposed by cheirality. Route 2 is OpenCV's five-point solver inside USAC/MAGSAC
with ``cv2.recoverPose``.

References
----------
.. [1] D. Borra, E. Lovisari, R. Carli, F. Fagnani, S. Zampieri, "Autonomous
   calibration algorithms for planar networks of cameras" (text read:
   ``../shared/paper.txt``), Sec. 4, eq. (8) and its ref. [14].
.. [14] Y. Ma, S. Soatto, J. Kosecka, S. Sastry, *An Invitation to 3-D Vision*,
   Springer 2003, Sec. 5.2 (eight-point algorithm, projection onto the essential space).
.. [H] R. Hartley, "In defense of the eight-point algorithm", IEEE TPAMI 19(6), 1997
   (the normalisation: centroid to the origin, mean distance sqrt(2)).
.. [HZ] R. Hartley, A. Zisserman, *Multiple View Geometry*, 2nd ed., 2004,
   eq. (11.9) (Sampson error) and Sec. 9.6.2 (the four poses of an essential matrix).
.. [FB] M. Fischler, R. Bolles, "Random sample consensus", CACM 24(6), 1981 (the
   iteration count ``log(1 - p) / log(1 - w^s)``); P. Torr, A. Zisserman, "MLESAC",
   CVIU 78, 2000 (the truncated quadratic MSAC score used here).
.. [N] D. Nister, "An efficient solution to the five-point relative pose problem",
   IEEE TPAMI 26(6), 2004 (OpenCV's five-point solver).

Notation
--------
=====================  ==========================================================
paper / references     code
=====================  ==========================================================
``R_vu`` (eq. 8)        ``R_u_from_v``: ``p_u = R_vu p_v + t_vu`` (CONVENTIONS.md)
``E = [t]_x R``         ``E_u_from_v``: ``x_u^T E x_v = 0`` on normalised coordinates
``F = K_u^-T E K_v^-1`` the same constraint on pixels
=====================  ==========================================================
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

__all__ = [
    "RansacResult",
    "eight_point",
    "essential_from_pose",
    "estimate_essential_eight_point",
    "estimate_essential_five_point",
    "fundamental_from_essential",
    "hartley_normalization",
    "homogeneous",
    "in_front_mask",
    "normalized_from_pixel",
    "pose_from_essential",
    "project_to_essential",
    "ransac",
    "ransac_iterations",
    "sampson_error_and_jacobian_px",
    "sampson_error_px",
    "skew",
    "triangulation_depths",
]

logger = logging.getLogger(__name__)


# --- the RANSAC loop (model-agnostic) ---------------------------------------------


@dataclass(frozen=True)
class RansacResult:
    """Outcome of :func:`ransac`.

    Attributes
    ----------
    model : object or None
        Best hypothesis (None when no sample gave one).
    inlier_mask : (N,) bool
        ``residual(model) < threshold`` on all points.
    iterations : int
        Samples drawn.
    score : float
        MSAC score of ``model``: ``sum(min(r^2, threshold^2))`` (lower is better).
    """

    model: Any
    inlier_mask: np.ndarray
    iterations: int
    score: float


def ransac_iterations(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """Samples needed to draw one all-inlier sample with probability ``confidence``.

    ``k = log(1 - p) / log(1 - w^s)`` ([FB]); ``inf`` for ``w = 0`` and ``0`` for
    ``w = 1``. Not rounded, so callers can compare with ``ceil``.

    Examples
    --------
    >>> math.ceil(ransac_iterations(0.5, 8, 0.99))  # log(0.01) / log(255/256)
    1177
    >>> math.ceil(ransac_iterations(0.5, 3, 0.999))  # log(0.001) / log(7/8)
    52
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    w_s = float(inlier_ratio) ** sample_size
    if w_s <= 0.0:
        return math.inf
    if w_s >= 1.0:
        return 0.0
    return math.log(1.0 - confidence) / math.log1p(-w_s)


def ransac(
    num_points: int,
    sample_size: int,
    solver: Callable[[np.ndarray], Sequence[Any]],
    residuals: Callable[[Any], np.ndarray],
    *,
    threshold: float,
    confidence: float,
    max_iterations: int,
    min_iterations: int,
    rng: np.random.Generator,
    accept: Callable[[Any, np.ndarray], bool] | None = None,
    local_optimize: Callable[[Any, np.ndarray], Any] | None = None,
    batch_size: int = 1,
    batch_solver: Callable[[np.ndarray], tuple[list, np.ndarray]] | None = None,
    batch_residuals: Callable[[list], np.ndarray] | None = None,
) -> RansacResult:
    """MSAC-scored RANSAC with the adaptive stopping rule of [FB].

    Parameters
    ----------
    num_points : int
        Number of data points N.
    sample_size : int
        Points per minimal sample s.
    solver : callable
        ``solver(indices) -> list of models`` for an (s,) int array of sample
        indices; an empty list when the sample yields no model.
    residuals : callable
        ``residuals(model) -> (N,) float`` (any sign; compared by absolute value).
    threshold : float
        Inlier threshold on ``abs(residual)``.
    confidence, max_iterations, min_iterations
        Stop after ``max(min_iterations, ceil(ransac_iterations(w, s, confidence)))``
        samples (``w`` the best inlier ratio so far), and never after more than
        ``max_iterations``.
    rng : numpy.random.Generator
        Draws the samples (deterministic given its seed).
    accept : callable, optional
        ``accept(model, indices) -> bool``, a check (e.g. cheirality of the sample)
        run only on a hypothesis that would become the best, since it costs more
        than scoring; a rejected hypothesis is skipped.
    local_optimize : callable, optional
        ``local_optimize(model, inlier_mask) -> model or None``, run on each new best
        hypothesis (LO-RANSAC: O. Chum, J. Matas, J. Kittler, "Locally optimized
        RANSAC", DAGM 2003); its result replaces the hypothesis if it scores better.
        The stopping rule then sees the larger inlier ratio, so fewer samples run.
    batch_size : int
        Samples drawn, solved and scored together (vectorised solvers). The stopping
        rule is checked between batches, so up to ``batch_size - 1`` more samples
        than the rule asks for may run (never more than ``max_iterations``).
    batch_solver : callable, optional
        ``batch_solver(samples) -> (models, rows)`` for a (B, s) array of samples:
        every model with the row of the sample it came from. Default: ``solver``
        on each row.
    batch_residuals : callable, optional
        ``batch_residuals(models) -> (H, N)``. Default: ``residuals`` of each model.

    Returns
    -------
    RansacResult
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if batch_solver is None:

        def batch_solver(samples):
            models, rows = [], []
            for row, sample in enumerate(samples):
                got = list(solver(sample))
                models.extend(got)
                rows.extend([row] * len(got))
            return models, np.asarray(rows, dtype=np.int64)

    if batch_residuals is None:

        def batch_residuals(models):
            return np.stack([residuals(m) for m in models])

    best_model = None
    best_score = math.inf
    best_mask = np.zeros(num_points, dtype=bool)
    needed = max_iterations
    thr2 = threshold * threshold
    it = 0
    while it < min(needed, max_iterations):
        b = min(batch_size, min(needed, max_iterations) - it)
        it += b
        if b == 1:
            samples = rng.choice(num_points, size=sample_size, replace=False)[None, :]
        else:  # b samples without replacement within each: the s smallest random keys
            samples = np.argpartition(rng.random((b, num_points)), sample_size - 1, axis=1)
            samples = samples[:, :sample_size]
        models, rows = batch_solver(samples)
        if len(models) == 0:
            continue
        r2_all = np.square(batch_residuals(models))
        scores = np.minimum(r2_all, thr2).sum(axis=1)
        for h in np.argsort(scores, kind="stable"):
            if scores[h] >= best_score:
                break
            if accept is not None and not accept(models[h], samples[rows[h]]):
                continue
            best_score, best_model, best_mask = float(scores[h]), models[h], r2_all[h] < thr2
            if local_optimize is not None:
                lo = local_optimize(best_model, best_mask)
                if lo is not None:
                    r2 = np.square(residuals(lo))
                    lo_score = float(np.minimum(r2, thr2).sum())
                    if lo_score < best_score:
                        best_score, best_model, best_mask = lo_score, lo, r2 < thr2
            k = ransac_iterations(best_mask.mean(), sample_size, confidence)
            needed = max_iterations if not math.isfinite(k) else max(min_iterations, math.ceil(k))
            break
    return RansacResult(best_model, best_mask, it, best_score)


# --- small geometry helpers --------------------------------------------------------


def homogeneous(pts: np.ndarray) -> np.ndarray:
    """(N, 2) -> (N, 3) with a trailing 1."""
    pts = np.asarray(pts, dtype=np.float64)
    return np.hstack([pts, np.ones((pts.shape[0], 1))])


def normalized_from_pixel(pts_px: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Normalised image coordinates ``K^-1 (u, v, 1)``, shape (N, 3) with z = 1."""
    x = homogeneous(pts_px) @ np.linalg.inv(K).T
    return x / x[:, 2:3]


def skew(t: np.ndarray) -> np.ndarray:
    """``[t]_x`` with ``[t]_x y = t x y``, shape (3, 3)."""
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def essential_from_pose(R_u_from_v: np.ndarray, t_u_from_v: np.ndarray) -> np.ndarray:
    """``E = [t_vu]_x R_vu`` so that ``x_u^T E x_v = 0`` (normalised coordinates)."""
    return skew(np.asarray(t_u_from_v, dtype=np.float64)) @ np.asarray(R_u_from_v)


def fundamental_from_essential(E: np.ndarray, K_v: np.ndarray, K_u: np.ndarray) -> np.ndarray:
    """``F = K_u^-T E K_v^-1``: the epipolar constraint ``p_u^T F p_v = 0`` on pixels."""
    return np.linalg.inv(K_u).T @ E @ np.linalg.inv(K_v)


def sampson_error_px(F: np.ndarray, xh_v_px: np.ndarray, xh_u_px: np.ndarray) -> np.ndarray:
    """Signed Sampson error of pixel correspondences ([HZ] eq. 11.9), shape (N,), px.

    ``r = p_u^T F p_v / sqrt((F p_v)_1^2 + (F p_v)_2^2 + (F^T p_u)_1^2 + (F^T p_u)_2^2)``,
    the first-order distance of the 4-D point ``(p_v, p_u)`` to the epipolar variety.

    Parameters
    ----------
    F : (3, 3)
    xh_v_px, xh_u_px : (N, 3)
        Homogeneous pixel coordinates (last entry 1) in views v and u.
    """
    Fx = xh_v_px @ F.T
    Ftx = xh_u_px @ F
    num = np.einsum("ni,ni->n", xh_u_px, Fx)
    den = Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2
    return num / np.sqrt(np.maximum(den, 1e-300))


def sampson_error_and_jacobian_px(
    F: np.ndarray, dF: np.ndarray, xh_v_px: np.ndarray, xh_u_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Sampson error and its analytic derivative along given directions of F.

    Parameters
    ----------
    F : (3, 3)
    dF : (P, 3, 3)
        ``dF[k] = dF / d(param_k)``.
    xh_v_px, xh_u_px : (N, 3)

    Returns
    -------
    r : (N,) float64
        As :func:`sampson_error_px`.
    J : (N, P) float64
        ``dr / d(param)``: with ``r = n / sqrt(d)``, ``dr = dn / sqrt(d) - n dd / (2 d^1.5)``.
    """
    Fx = xh_v_px @ F.T
    Ftx = xh_u_px @ F
    num = np.einsum("ni,ni->n", xh_u_px, Fx)
    den = np.maximum(Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2, 1e-300)
    dFx = np.matmul(dF, xh_v_px.T).transpose(0, 2, 1)  # (P, N, 3): dF x_v
    dFtx = np.matmul(xh_u_px, dF)  # (P, N, 3): dF^T x_u
    dnum = (dFx * xh_u_px).sum(axis=2)
    dden = 2.0 * (
        Fx[:, 0] * dFx[:, :, 0]
        + Fx[:, 1] * dFx[:, :, 1]
        + Ftx[:, 0] * dFtx[:, :, 0]
        + Ftx[:, 1] * dFtx[:, :, 1]
    )
    sq = np.sqrt(den)
    r = num / sq
    J = dnum / sq - 0.5 * num * dden / (den * sq)
    return r, J.T


# --- route 1: normalised eight-point ------------------------------------------------


def hartley_normalization(x: np.ndarray) -> np.ndarray:
    """Similarity T moving the centroid of (N, 3) points (z = 1) to 0, mean distance sqrt 2.

    Hartley's normalisation [H]; returns (3, 3) T with ``T x`` the normalised points.
    """
    c = x[:, :2].mean(axis=0)
    d = np.linalg.norm(x[:, :2] - c, axis=1).mean()
    s = math.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def eight_point(x_v: np.ndarray, x_u: np.ndarray) -> np.ndarray | None:
    """Normalised eight-point estimate of E (rank 2, not yet projected), or None.

    Solves ``x_u^T E x_v = 0`` in the least-squares sense on Hartley-normalised
    coordinates ([14] Sec. 5.2 with [H]), enforces rank 2 by zeroing the smallest
    singular value and undoes the normalisation: ``E = T_u^T E_n T_v``.

    Parameters
    ----------
    x_v, x_u : (N, 3), N >= 8
        Normalised image coordinates (z = 1).

    Returns
    -------
    (3, 3) numpy.ndarray or None
        Scaled to unit Frobenius norm; None if the system is degenerate.
    """
    T_v, T_u = hartley_normalization(x_v), hartley_normalization(x_u)
    a = x_v @ T_v.T
    b = x_u @ T_u.T
    # Row n: kron(b_n, a_n) . vec_rowmajor(E) = b_n^T E a_n.
    A = (b[:, :, None] * a[:, None, :]).reshape(-1, 9)
    # Full U only when needed for the 9th right singular vector (8 rows): U is N x N.
    _, s, Vt = np.linalg.svd(A, full_matrices=A.shape[0] < 9)
    if s[7] < 1e-12 * s[0]:
        return None  # rank < 8: the sample does not fix E
    En = Vt[-1].reshape(3, 3)
    U, S, Vt2 = np.linalg.svd(En)
    En = U @ np.diag([S[0], S[1], 0.0]) @ Vt2
    E = T_u.T @ En @ T_v
    return E / np.linalg.norm(E)


def project_to_essential(E: np.ndarray) -> np.ndarray:
    """Nearest essential matrix: singular values (1, 1, 0) ([14] Thm. 5.9)."""
    U, _, Vt = np.linalg.svd(E)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Vt


def triangulation_depths(
    R_u_from_v: np.ndarray, t_u_from_v: np.ndarray, f_v: np.ndarray, f_u: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Depths ``(lambda_v, lambda_u)`` of the midpoint triangulation of bearings.

    Least squares of ``lambda_u f_u = lambda_v R f_v + t`` per point; shapes (N,).
    """
    a = f_v @ R_u_from_v.T  # R f_v, (N, 3)
    b = f_u
    aa = np.einsum("ni,ni->n", a, a)
    bb = np.einsum("ni,ni->n", b, b)
    ab = np.einsum("ni,ni->n", a, b)
    at = a @ t_u_from_v
    bt = b @ t_u_from_v
    det = aa * bb - ab * ab
    det = np.where(np.abs(det) < 1e-15, np.nan, det)
    # Normal equations of [a, -b] (lv, lu)^T = -t.
    lam_v = (-at * bb + ab * bt) / det
    lam_u = (aa * bt - ab * at) / det
    return lam_v, lam_u


def in_front_mask(
    R_u_from_v: np.ndarray,
    t_u_from_v: np.ndarray,
    x_v: np.ndarray,
    x_u: np.ndarray,
    noise_rad: float,
) -> np.ndarray:
    """Cheirality: matches that triangulate in front of both cameras, shape (N,) bool.

    A match whose rays are parallel within ``noise_rad`` (a point too far for the sign
    of its depth to be known, or a near-zero baseline) passes: its depth says nothing.
    """
    lv, lu = triangulation_depths(R_u_from_v, t_u_from_v, x_v, x_u)
    a = x_v @ R_u_from_v.T
    cos_par = np.einsum("ni,ni->n", a, x_u) / (
        np.linalg.norm(a, axis=1) * np.linalg.norm(x_u, axis=1)
    )
    no_parallax = np.arccos(np.clip(cos_par, -1.0, 1.0)) < noise_rad
    return ((lv > 0) & (lu > 0)) | no_parallax


def pose_from_essential(
    E: np.ndarray, x_v: np.ndarray, x_u: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """The one of the four poses of E that puts most points in front of both cameras.

    [HZ] Sec. 9.6.2: with ``E = U diag(1,1,0) V^T``, ``R = U W V^T`` or ``U W^T V^T``
    and ``t = +-u_3``. Returns ``(R_u_from_v, t_u_from_v, num_in_front)``.
    """
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    best = None
    for R in (U @ W @ Vt, U @ W.T @ Vt):
        for t in (U[:, 2], -U[:, 2]):
            lv, lu = triangulation_depths(R, t, x_v, x_u)
            n = int(np.count_nonzero((lv > 0) & (lu > 0)))
            if best is None or n > best[2]:
                best = (R, t.copy(), n)
    return best


def _check_points(pts_v_px: np.ndarray, pts_u_px: np.ndarray) -> None:
    if pts_v_px.ndim != 2 or pts_v_px.shape[1] != 2 or pts_v_px.shape != pts_u_px.shape:
        raise ValueError(
            f"points must be two (N, 2) arrays of equal shape, got {pts_v_px.shape} "
            f"and {pts_u_px.shape}"
        )


def estimate_essential_eight_point(
    pts_v_px: np.ndarray,
    pts_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    *,
    threshold_px: float,
    confidence: float,
    max_iterations: int,
    min_iterations: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray | None, np.ndarray | None, RansacResult]:
    """Route 1: normalised eight-point inside RANSAC (paper eq. 8, [14], [H]).

    Step 1: RANSAC over 8-point samples, each rank-2 hypothesis scored on the pixel
    Sampson error (MSAC), with local optimisation (a refit on the inliers of each
    new best). Step 2: project the winner onto the essential manifold and refit on
    its inliers. Step 3: the pose by cheirality; inliers must triangulate in front.
    A second vote scores every hypothesis after projecting it; the pose keeping
    more inliers wins (plane-dominated scenes, see the Deviation in the code).

    Returns
    -------
    R_u_from_v : (3, 3) or None
    t_u_from_v : (3,) unit, or None
    result : RansacResult
        Its inlier mask is re-evaluated on the final (projected) E; ``iterations``
        counts the samples of both votes.
    """
    _check_points(pts_v_px, pts_u_px)
    x_v = normalized_from_pixel(pts_v_px, K_v)
    x_u = normalized_from_pixel(pts_u_px, K_u)
    xh_v, xh_u = homogeneous(pts_v_px), homogeneous(pts_u_px)
    Kv_inv, Ku_inv_T = np.linalg.inv(K_v), np.linalg.inv(K_u).T

    def residuals(E):
        return sampson_error_px(Ku_inv_T @ E @ Kv_inv, xh_v, xh_u)

    def run(project: bool):
        def solver(idx):
            E = eight_point(x_v[idx], x_u[idx])
            return [] if E is None else [project_to_essential(E) if project else E]

        def local_optimize(E, mask):
            E_fit = eight_point(x_v[mask], x_u[mask]) if mask.sum() > 8 else None
            return project_to_essential(E_fit) if project and E_fit is not None else E_fit

        res = ransac(
            len(x_v),
            8,
            solver,
            residuals,
            local_optimize=local_optimize,
            threshold=threshold_px,
            confidence=confidence,
            max_iterations=max_iterations,
            min_iterations=min_iterations,
            rng=rng,
        )
        if res.model is None or res.inlier_mask.sum() < 8:
            return None
        # Step 2: project the winner; refit on its inliers, re-select, repeat; a refit
        # that loses more than a tenth of the inliers is refused (degenerate system).
        E = project_to_essential(res.model)
        mask = np.abs(residuals(E)) < threshold_px
        for _ in range(3):
            E_fit = eight_point(x_v[mask], x_u[mask]) if mask.sum() >= 8 else None
            if E_fit is None:
                break
            cand = project_to_essential(E_fit)
            new_mask = np.abs(residuals(cand)) < threshold_px
            if new_mask.sum() < 0.9 * mask.sum():
                break
            E, stop, mask = cand, np.array_equal(new_mask, mask), new_mask
            if stop:
                break
        return E, mask, res

    # Deviation: issue 5 asks for hypotheses scored before the projection. On scenes
    # dominated by one plane (the ground) rank-2 hypotheses of planar samples fit the
    # plane (a homography is compatible with many fundamental matrices), win the
    # vote, and once projected fit little: on rendered 3 x 3 grid pairs 0 of 812
    # matches were kept, and 6 of 26 pairs survived. Scoring projected hypotheses
    # fixes that but costs accuracy on general scenes (eta RMS 0.22 against 0.12 deg
    # on the benchmark pairs). So both votes run and the pose that keeps more
    # inliers (projected, in front of both cameras) wins.
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    best = None
    iterations = 0
    for project in (False, True):
        out = run(project)
        if out is None:
            iterations += max_iterations
            continue
        E, mask, res = out
        iterations += res.iterations
        R, t, _ = pose_from_essential(E, x_v[mask], x_u[mask])
        # Step 3: inliers must also triangulate in front of both cameras.
        mask = mask & in_front_mask(R, t, x_v, x_u, threshold_px / f_mean)
        if best is None or mask.sum() > best[3].sum():
            best = (R, t, E, mask, res)
    if best is None:
        n = len(x_v)
        return None, None, RansacResult(None, np.zeros(n, dtype=bool), iterations, math.inf)
    R, t, E, mask, res = best
    return R, t, RansacResult(E, mask, iterations, res.score)


# --- route 2: five-point (OpenCV, USAC/MAGSAC) -----------------------------------------


def estimate_essential_five_point(
    pts_v_px: np.ndarray,
    pts_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    *,
    threshold_px: float,
    confidence: float,
    max_iterations: int,
) -> tuple[np.ndarray | None, np.ndarray | None, RansacResult]:
    """Route 2: ``cv2.findEssentialMat`` with ``cv2.USAC_MAGSAC`` and ``cv2.recoverPose``.

    OpenCV takes one camera matrix; u's pixels are re-expressed in v's camera,
    ``p_u' = K_v K_u^-1 p_u`` (exact: the same rays), and ``K_v`` serves both views.

    Deviation: the points are not handed over in normalised coordinates with an
    identity K, the usual advice for two different cameras: MAGSAC's sigma-consensus
    works on pixel-scale residuals, and with normalised coordinates (threshold
    ``threshold_px / f``) its median eta error on the benchmark pairs was 0.17 deg
    against 0.03 deg in pixels (measured with 40 pairs of ``benchmarks.two_view``).

    Deviation: plain ``cv2.RANSAC`` is not used: in OpenCV 5.1 it raises a
    ``solvePoly`` assertion on about a fifth of calls and has no final refinement
    (issue 5, Known traps); USAC/MAGSAC has neither problem.

    Returns
    -------
    R_u_from_v, t_u_from_v, result
        As :func:`estimate_essential_eight_point`; ``result.iterations`` is -1
        (OpenCV does not report it) and ``result.score`` the inlier count.
    """
    _check_points(pts_v_px, pts_u_px)
    n = pts_v_px.shape[0]
    empty = RansacResult(None, np.zeros(n, dtype=bool), -1, 0.0)
    if n < 5:
        return None, None, empty
    x_v = np.ascontiguousarray(pts_v_px, dtype=np.float64)
    xh_u = homogeneous(pts_u_px) @ (K_v @ np.linalg.inv(K_u)).T
    x_u = np.ascontiguousarray(xh_u[:, :2] / xh_u[:, 2:3])
    try:
        E, mask = cv2.findEssentialMat(
            x_v,
            x_u,
            K_v,
            method=cv2.USAC_MAGSAC,
            prob=confidence,
            threshold=threshold_px,
            maxIters=max_iterations,
        )
    except cv2.error as exc:  # a degenerate sample set is an expected failure
        logger.debug("findEssentialMat failed: %s", exc)
        return None, None, empty
    if E is None or E.shape[0] < 3 or mask is None:
        return None, None, empty
    E = E[:3]
    mask = mask.ravel().astype(np.uint8)
    # recoverPose ignores, in its cheirality vote, points farther than distanceThresh
    # baselines (default 50): with a short baseline that is nearly all of them and it
    # picks the pose of E at random (the +-pi flip of issue 5's Known traps). All
    # points vote here; those without parallax have a random depth sign but cancel.
    _, R, t, _, _ = cv2.recoverPose(E, x_v, x_u, K_v, distanceThresh=1e12, mask=mask.copy())
    t = t.ravel() / np.linalg.norm(t)
    # recoverPose's own mask drops every match it cannot triangulate in front, also
    # those without parallax (far points, a near-zero baseline): keep those.
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    inliers = (mask > 0) & in_front_mask(
        R,
        t,
        normalized_from_pixel(pts_v_px, K_v),
        normalized_from_pixel(pts_u_px, K_u),
        threshold_px / f_mean,
    )
    return R, t, RansacResult(E, inliers, -1, float(inliers.sum()))
