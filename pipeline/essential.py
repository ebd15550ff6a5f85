"""Essential matrices from matched keypoints: RANSAC, eight-point and five-point routes.

Routes 1 and 2 of stage 3 (issue 5). Route 1 is the relative pose the paper names
(Sec. 4, eq. 8: "the so-called eight points algorithm [14]"): the normalised
eight-point algorithm inside RANSAC (vectorised, a batch of samples at a time),
hypotheses scored on the Sampson error, each new best one projected onto the
essential manifold and locally optimised on the Sampson error of its inliers, the
winner refitted on its inliers and decomposed by cheirality (then refined in
:mod:`pipeline.two_view`). Route 2 is OpenCV's five-point solver inside USAC/MAGSAC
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
    "PURE_ROTATION_TOL_RAD",
    "RansacResult",
    "eight_point",
    "eight_point_batch",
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
    "pure_rotation_fit",
    "ransac",
    "ransac_iterations",
    "sampson_error_and_jacobian_px",
    "sampson_error_batch_px",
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
    sampler: Callable[[int], np.ndarray] | None = None,
    preview_residuals: Callable[[Any], np.ndarray] | None = None,
    preview_z: float = 3.0,
    track_local: bool = False,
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
    sampler : callable, optional
        ``sampler(b) -> (b, s)`` int array of samples (distinct indices per row),
        drawn from ``rng`` by the caller. Default: the ``s`` smallest of ``N``
        uniform keys per row (exact, but O(N) per sample).
    preview_residuals : callable, optional
        ``preview_residuals(models) -> (H, m)``: the residuals of a batch's models on
        a fixed random subset of m points. Once a best model exists (inlier ratio
        ``w``), a model is scored on all N points only if its subset inlier count is
        at least ``m w - preview_z sqrt(m w (1 - w))``: a bail-out test in the
        spirit of D. Capel, "An effective bail-out test for RANSAC consensus
        scoring", BMVC 2005 (binomial bound; a model as good as the best is dropped
        with probability about 0.1 % at ``preview_z = 3``). Saves most of the
        scoring of bad hypotheses when N is large.
    preview_z : float
        Standard deviations of the bail-out bound.
    track_local : bool
        Keep two tracks: a hypothesis that beats the best *hypothesis* so far is
        handed to ``local_optimize``, and the result is the best *optimised* model
        (whose inlier ratio drives the stopping rule; the bail-out test compares with
        the best hypothesis). For hypotheses that are not valid models themselves
        (rank-2 estimates of an essential matrix, which can fit a dominant plane
        better than any essential matrix fits the scene). Requires ``local_optimize``.

    Returns
    -------
    RansacResult
        With ``track_local`` its model, mask and score are the best optimised model's.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if track_local and local_optimize is None:
        raise ValueError("track_local=True needs a local_optimize")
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
    # The hypotheses' own track (with track_local the best model is a refined one).
    hyp_score, hyp_mask = math.inf, best_mask
    needed = max_iterations
    thr2 = threshold * threshold
    it = 0
    while it < min(needed, max_iterations):
        b = min(batch_size, min(needed, max_iterations) - it)
        it += b
        if sampler is not None:
            samples = sampler(b)
        elif b == 1:
            samples = rng.choice(num_points, size=sample_size, replace=False)[None, :]
        else:  # b samples without replacement within each: the s smallest random keys
            samples = np.argpartition(rng.random((b, num_points)), sample_size - 1, axis=1)
            samples = samples[:, :sample_size]
        models, rows = batch_solver(samples)
        if len(models) > 0 and preview_residuals is not None and math.isfinite(hyp_score):
            r2_preview = np.square(preview_residuals(models))  # (H, m)
            hits = (r2_preview < thr2).sum(axis=1)
            m, w = r2_preview.shape[1], float(hyp_mask.mean())
            keep = np.flatnonzero(hits >= m * w - preview_z * math.sqrt(m * w * (1.0 - w)))
            models = models[keep] if isinstance(models, np.ndarray) else [models[i] for i in keep]
            rows = rows[keep]
        if len(models) == 0:
            continue
        r2_all = np.square(batch_residuals(models))
        scores = np.minimum(r2_all, thr2).sum(axis=1)
        for h in np.argsort(scores, kind="stable"):
            if scores[h] >= (hyp_score if track_local else best_score):
                break
            if accept is not None and not accept(models[h], samples[rows[h]]):
                continue
            if track_local:
                hyp_score, hyp_mask = float(scores[h]), r2_all[h] < thr2
                lo = local_optimize(models[h], hyp_mask)
                if lo is None:
                    break
                r2 = np.square(residuals(lo))
                lo_score = float(np.minimum(r2, thr2).sum())
                if lo_score >= best_score:
                    break
                best_score, best_model, best_mask = lo_score, lo, r2 < thr2
            else:
                best_score, best_model, best_mask = float(scores[h]), models[h], r2_all[h] < thr2
                hyp_mask = best_mask
            if local_optimize is not None and not track_local:
                lo = local_optimize(best_model, best_mask)
                if lo is not None:
                    r2 = np.square(residuals(lo))
                    lo_score = float(np.minimum(r2, thr2).sum())
                    if lo_score < best_score:
                        best_score, best_model, best_mask = lo_score, lo, r2 < thr2
            if not track_local:
                hyp_score = best_score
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


def eight_point(x_v: np.ndarray, x_u: np.ndarray, *, essential: bool = False) -> np.ndarray | None:
    """Normalised eight-point estimate of E, or None.

    Solves ``x_u^T E x_v = 0`` in the least-squares sense on Hartley-normalised
    coordinates ([14] Sec. 5.2 with [H]). With ``essential=False``: enforces rank 2
    by zeroing the smallest singular value and undoes the normalisation,
    ``E = T_u^T E_n T_v`` (not yet projected). With ``essential=True``: undoes the
    normalisation and projects onto the essential space (:func:`project_to_essential`,
    [14] Algorithm 5.1 step 2), as :func:`eight_point_batch` does.

    Parameters
    ----------
    x_v, x_u : (N, 3), N >= 8
        Normalised image coordinates (z = 1).
    essential : bool, keyword-only
        Return the projection onto the essential space instead of the rank-2 fit.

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
    if essential:
        E = project_to_essential(T_u.T @ En @ T_v)
        return E / np.linalg.norm(E)
    U, S, Vt2 = np.linalg.svd(En)
    En = U @ np.diag([S[0], S[1], 0.0]) @ Vt2
    E = T_u.T @ En @ T_v
    return E / np.linalg.norm(E)


def project_to_essential(E: np.ndarray) -> np.ndarray:
    """Nearest essential matrix: singular values (1, 1, 0) ([14] Thm. 5.9)."""
    U, _, Vt = np.linalg.svd(E)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Vt


def sampson_error_batch_px(F: np.ndarray, xh_v_px: np.ndarray, xh_u_px: np.ndarray) -> np.ndarray:
    """:func:`sampson_error_px` of H matrices at once, shape (H, N), px.

    Parameters
    ----------
    F : (H, 3, 3)
    xh_v_px, xh_u_px : (N, 3)
        Homogeneous pixel coordinates (last entry 1).
    """
    Fx = np.matmul(F, xh_v_px.T)  # (H, 3, N): F x_v
    Ftx = np.matmul(xh_u_px, F)  # (H, N, 3): F^T x_u
    num = np.einsum("ni,hin->hn", xh_u_px, Fx)
    den = Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, :, 0] ** 2 + Ftx[:, :, 1] ** 2
    return num / np.sqrt(np.maximum(den, 1e-300))


def _null_vectors_8x9(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Null vectors of a stack of 8 x 9 matrices by Gauss-Jordan elimination.

    Partial pivoting down the first 8 columns; the 9th coordinate of the null vector
    is then free and set to 1. About ten times faster than a batched SVD on these
    small matrices (numpy loops over LAPACK calls, this loops over 8 columns). An
    exact null vector exists for 8 rows, so no least squares is involved.

    Parameters
    ----------
    A : (B, 8, 9)

    Returns
    -------
    v : (B, 9)
        Unit null vectors (rows where ``ok`` is False hold garbage).
    ok : (B,) bool
        False where a pivot is below ``1e-10`` times its row's scale: the first 8
        columns are (near) singular, so the sample does not fix E up to scale with
        a nonzero last entry (a degenerate sample, or one with ``E_33 = 0``).
    """
    M = A / np.linalg.norm(A, axis=2, keepdims=True)
    B = M.shape[0]
    ok = np.ones(B, dtype=bool)
    ar = np.arange(B)
    for k in range(8):
        piv = k + np.argmax(np.abs(M[:, k:, k]), axis=1)
        row_k = M[ar, piv].copy()
        M[ar, piv] = M[:, k]
        p = row_k[:, k]
        ok &= np.abs(p) > 1e-10
        row_k /= np.where(ok, p, 1.0)[:, None]
        M[:, k] = row_k
        M -= M[:, :, k : k + 1] * row_k[:, None, :]
        M[:, k] = row_k
    v = np.concatenate([-M[:, :, 8], np.ones((B, 1))], axis=1)
    return v / np.linalg.norm(v, axis=1, keepdims=True), ok


def eight_point_batch(
    x_v: np.ndarray, x_u: np.ndarray, samples: np.ndarray, *, essential: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised eight-point estimates of E for many 8-point samples at once.

    The same algorithm as :func:`eight_point` ([14] Sec. 5.2 with [H]), vectorised:
    per sample, Hartley-normalise both views, solve the 8 x 9 system, then either
    enforce rank 2 in the normalised coordinates and undo the normalisation
    (``essential=False``: the fundamental-matrix estimate of [H]) or undo it and
    project onto the essential space (``essential=True``: singular values (1, 1, 0),
    step 2 of the eight-point algorithm of [14], Algorithm 5.1).

    Parameters
    ----------
    x_v, x_u : (N, 3)
        Normalised image coordinates (z = 1).
    samples : (B, 8) int
        Row indices into ``x_v`` / ``x_u``.
    essential : bool
        Project onto the essential space (True) or stop at rank 2 (False).

    Returns
    -------
    E : (H, 3, 3)
        Unit Frobenius norm, H <= B (degenerate samples are dropped).
    rows : (H,) int64
        The row of ``samples`` each estimate came from.
    """
    a = x_v[samples]  # (B, 8, 3)
    b = x_u[samples]
    T_v = _hartley_batch(a)
    T_u = _hartley_batch(b)
    an = np.matmul(a, T_v.transpose(0, 2, 1))
    bn = np.matmul(b, T_u.transpose(0, 2, 1))
    A = (bn[:, :, :, None] * an[:, :, None, :]).reshape(a.shape[0], 8, 9)
    v, ok = _null_vectors_8x9(A)
    rows = np.flatnonzero(ok)
    En = v[rows].reshape(-1, 3, 3)
    T_v, T_u = T_v[rows], T_u[rows]
    if essential:
        E = np.matmul(np.matmul(T_u.transpose(0, 2, 1), En), T_v)
        U, _, Vt = np.linalg.svd(E)
        E = np.matmul(U[:, :, :2], Vt[:, :2, :])  # U diag(1, 1, 0) V^T
    else:
        U, S, Vt = np.linalg.svd(En)
        En = np.matmul(U[:, :, :2] * S[:, None, :2], Vt[:, :2, :])
        E = np.matmul(np.matmul(T_u.transpose(0, 2, 1), En), T_v)
    E /= np.linalg.norm(E, axis=(1, 2), keepdims=True)
    return E, rows.astype(np.int64)


def _hartley_batch(x: np.ndarray) -> np.ndarray:
    """:func:`hartley_normalization` of each (8, 3) block of a (B, 8, 3) stack."""
    c = x[:, :, :2].mean(axis=1)  # (B, 2)
    d = np.linalg.norm(x[:, :, :2] - c[:, None, :], axis=2).mean(axis=1)
    s = np.where(d > 0, math.sqrt(2.0) / np.where(d > 0, d, 1.0), 1.0)
    T = np.zeros((x.shape[0], 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = s
    T[:, 0, 2] = -s * c[:, 0]
    T[:, 1, 2] = -s * c[:, 1]
    T[:, 2, 2] = 1.0
    return T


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


#: Largest angle (rad) between ``x_u`` and ``R x_v`` at which matches count as related
#: by a pure rotation *exactly*: 5e-7 px at f = 500, far below any pixel noise or the
#: float32 rounding of keypoints (about 2e-5 px), far above double rounding (1e-15).
PURE_ROTATION_TOL_RAD = 1e-9


def pure_rotation_fit(x_v: np.ndarray, x_u: np.ndarray) -> tuple[np.ndarray, float]:
    """The rotation best aligning the rays of v to those of u, and its worst misfit.

    Wahba's problem on unit bearings (``R = U diag(1, 1, det) V^T`` from the SVD of
    ``sum f_u f_v^T``). When every match fits it exactly (zero baseline, or two
    identical images), ``x_u^T [t]_x R x_v = 0`` holds for *every* t: the matches fix
    no essential matrix (the linear system of the eight-point algorithm has rank 6)
    and any E a solver returns is one arbitrary member of that family, decomposed
    into R or its twisted pair (R rotated by pi about t) at random.

    Parameters
    ----------
    x_v, x_u : (N, 3)
        Normalised image coordinates (z = 1) or bearings.

    Returns
    -------
    R_u_from_v : (3, 3)
    max_angle_rad : float
        Largest angle between ``x_u`` and ``R x_v`` (atan2 of the cross and dot
        products: exact near 0, unlike an arccos).

    Examples
    --------
    >>> from pipeline.rotation import rot_z
    >>> x_v = np.array([[0.1, 0.2, 1.0], [-0.3, 0.1, 1.0], [0.2, -0.2, 1.0]])
    >>> R, worst = pure_rotation_fit(x_v, x_v @ rot_z(0.2).T)
    >>> bool(np.allclose(R, rot_z(0.2))), worst < 1e-15
    (True, True)
    """
    f_v = x_v / np.linalg.norm(x_v, axis=1, keepdims=True)
    f_u = x_u / np.linalg.norm(x_u, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(f_u.T @ f_v)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    a = f_v @ R.T
    ang = np.arctan2(np.linalg.norm(np.cross(a, f_u), axis=1), np.einsum("ni,ni->n", a, f_u))
    return R, float(ang.max()) if ang.size else 0.0


def _no_essential_matrix(x_v, x_u, mask, tol_rad: float) -> bool:
    """True when the inliers ``mask`` fit one rotation within ``tol_rad`` (no E)."""
    if mask.sum() < 5:
        return False  # too few to decide: the inlier count fails the pair anyway
    worst = pure_rotation_fit(x_v[mask], x_u[mask])[1]
    if worst < tol_rad:
        logger.debug("%d inliers fit a pure rotation to %.1e rad: no E", mask.sum(), worst)
        return True
    return False


def _check_points(pts_v_px: np.ndarray, pts_u_px: np.ndarray) -> None:
    if pts_v_px.ndim != 2 or pts_v_px.shape[1] != 2 or pts_v_px.shape != pts_u_px.shape:
        raise ValueError(
            f"points must be two (N, 2) arrays of equal shape, got {pts_v_px.shape} "
            f"and {pts_u_px.shape}"
        )


def _distinct_samples(rng: np.random.Generator, n: int, s: int, b: int) -> np.ndarray:
    """``b`` uniform samples of ``s`` distinct indices out of ``n``, shape (b, s).

    Rejection: draw with replacement, redraw the rows holding a repeat (uniform over
    the ordered s-tuples of distinct indices). O(b s) instead of the O(b n) of
    sorting random keys; for ``n < 2 s`` (many repeats) the keys are used.
    """
    if n < 2 * s:
        return np.argpartition(rng.random((b, n)), s - 1, axis=1)[:, :s]
    S = rng.integers(0, n, size=(b, s))
    while True:
        srt = np.sort(S, axis=1)
        dup = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
        if dup.size == 0:
            return S
        S[dup] = rng.integers(0, n, size=(dup.size, s))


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
    score: str = "rank2",
    batch_size: int = 128,
    preview_points: int = 64,
    preview_z: float = 3.0,
    refit_rounds: int = 3,
    lo_max_iterations: int = 10,
    lo_tolerance: float = 1e-10,
    track_local: bool = True,
    lo_rounds: int = 2,
) -> tuple[np.ndarray | None, np.ndarray | None, RansacResult]:
    """Route 1: normalised eight-point inside RANSAC (paper eq. 8, [14], [H]).

    Step 1: RANSAC over 8-point samples (:func:`eight_point_batch`, ``batch_size``
    at a time), each hypothesis scored on the pixel Sampson error ([HZ] eq. 11.9,
    MSAC) before it is projected onto the essential space (``score="rank2"``, as
    issue 5 words the route; ``"essential"`` scores the projection), with the
    adaptive stopping rule of [FB] capped at ``max_iterations`` and a bail-out test
    on ``preview_points`` points (see :func:`ransac`). Each hypothesis that beats the
    best hypothesis so far is locally optimised (LO-RANSAC): projected, its pose
    taken by cheirality and refined on the Sampson error of its inliers
    (:func:`pipeline.upright.refine_pose`, at most ``lo_max_iterations`` LM steps),
    inliers re-selected, ``lo_rounds`` times. The RANSAC result is the best
    *optimised* model (``track_local``); its inlier ratio drives the stopping rule.
    Step 2: the winner refitted by least-squares eight-point on its inliers,
    re-selected, up to ``refit_rounds`` times while the MSAC score improves (rarely,
    on plane-dominated pairs: see below). Step 3: the pose by cheirality; inliers
    must triangulate in front of both cameras. The full nonlinear refinement of
    ``(R, t)`` on the Sampson error of all inliers ([HZ] Algorithm 11.4 steps (iv)
    and (v)) follows in :mod:`pipeline.two_view`.

    Why two tracks: on scenes dominated by one plane (the rendered ground: 25-95 % of
    a pair's inliers) a sample with 7 or 8 points on the plane gives a rank-2 matrix
    of the family ``[e']_x H`` compatible with the plane's homography H ([HZ]
    Sec. 13.3; O. Chum, T. Werner, J. Matas, "Two-view geometry estimation
    unaffected by a dominant plane", CVPR 2005): it fits every point of the plane,
    so it outscores every valid essential matrix, and its projection fits little.
    Kept as the result (as before) it failed or gave a wrong pose on most rendered
    pairs (15 of 26 failed on a 3 x 3 grid); as a seed of the local optimisation
    it is harmless, because the optimised model competes on its own score.

    Deviation: the local optimisation is nonlinear, not the least-squares
    eight-point refit of Chum et al.'s LO-RANSAC: with most inliers on one plane the
    linear system over the inliers has three small singular values and its solution
    is poor (on a rendered pair with 581 inliers, 83 % on the ground, the refit of
    a 283-inlier hypothesis kept 283 or fewer), so the stopping rule never saw the
    true inlier ratio and RANSAC ran to its cap of 2000 samples; refined on the
    Sampson error the same hypothesis gathered all 581 (then 128 samples, one batch).

    Parameters
    ----------
    pts_v_px, pts_u_px : (N, 2)
        Undistorted pixel coordinates of the matches, row i of both one match.
    K_v, K_u : (3, 3)
    threshold_px : float
        Inlier threshold on the pixel Sampson error.
    confidence, max_iterations, min_iterations, rng
        The stopping rule and the sampler of :func:`ransac`.
    score : {"essential", "rank2"}
        Which form of each hypothesis is scored (see the Deviation).
    batch_size, preview_points, preview_z
        Samples solved together; bail-out subset size (0: none; also none when
        ``N < 2 preview_points``) and bound.
    refit_rounds : int
        Least-squares eight-point refits of step 2.
    lo_rounds, lo_max_iterations, lo_tolerance
        Rounds (refine, re-select) of the local optimisation, Levenberg-Marquardt
        iterations and relative cost decrease of each.
    track_local : bool
        Two tracks in :func:`ransac` (see above); False keeps the best hypothesis
        itself when it outscores its optimised model (the earlier behaviour).

    Returns
    -------
    R_u_from_v : (3, 3) or None
    t_u_from_v : (3,) unit, or None
    result : RansacResult
        Its model is the final (projected) E, its inlier mask is evaluated on it
        (Sampson threshold and cheirality), ``score`` is the MSAC score of the
        RANSAC winner.
    """
    _check_points(pts_v_px, pts_u_px)
    if score not in ("essential", "rank2"):
        raise ValueError(f"score must be 'essential' or 'rank2', got {score!r}")
    n = pts_v_px.shape[0]
    if n < 8:
        return None, None, RansacResult(None, np.zeros(n, dtype=bool), 0, math.inf)
    x_v = normalized_from_pixel(pts_v_px, K_v)
    x_u = normalized_from_pixel(pts_u_px, K_u)
    xh_v, xh_u = homogeneous(pts_v_px), homogeneous(pts_u_px)
    Kv_inv, Ku_inv_T = np.linalg.inv(K_v), np.linalg.inv(K_u).T
    thr2 = threshold_px * threshold_px
    essential = score == "essential"

    def residuals(E):
        return sampson_error_px(Ku_inv_T @ E @ Kv_inv, xh_v, xh_u)

    def batch_residuals(Es):
        return sampson_error_batch_px(np.matmul(np.matmul(Ku_inv_T, Es), Kv_inv), xh_v, xh_u)

    preview = None
    if preview_points > 0 and n >= 2 * preview_points:
        sub = rng.choice(n, size=preview_points, replace=False)
        xh_v_sub, xh_u_sub = xh_v[sub], xh_u[sub]

        def preview(Es):
            F = np.matmul(np.matmul(Ku_inv_T, Es), Kv_inv)
            return sampson_error_batch_px(F, xh_v_sub, xh_u_sub)

    def msac(E):
        r2 = np.square(residuals(E))
        return float(np.minimum(r2, thr2).sum()), r2 < thr2

    def refit(E):
        """Least-squares eight-point refits on the inliers while the score improves."""
        best, best_mask = msac(E)
        for _ in range(refit_rounds):
            if best_mask.sum() <= 8:
                break
            E_fit = eight_point(x_v[best_mask], x_u[best_mask], essential=True)
            if E_fit is None:
                break
            cand, cand_mask = msac(E_fit)
            if cand >= best:
                break
            E, best, best_mask = E_fit, cand, cand_mask
        return E, best_mask

    from pipeline.upright import refine_pose  # lazy: pipeline.upright imports this module

    def local_optimize(E, mask):
        """The hypothesis's pose refined on the Sampson error of its inliers."""
        E = project_to_essential(E)
        for k in range(lo_rounds):
            if k > 0:
                mask = np.square(residuals(E)) < thr2
            if mask.sum() < 8:
                return None
            R, t, _ = pose_from_essential(E, x_v[mask], x_u[mask])
            ref = refine_pose(
                R,
                t,
                xh_v[mask],
                xh_u[mask],
                K_v,
                K_u,
                max_iterations=lo_max_iterations,
                tolerance=lo_tolerance,
            )
            E = essential_from_pose(ref.R_u_from_v, ref.t_u_from_v)
        return E / np.linalg.norm(E)

    res = ransac(
        n,
        8,
        lambda idx: [],  # unused: batch_solver solves every sample
        residuals,
        threshold=threshold_px,
        confidence=confidence,
        max_iterations=max_iterations,
        min_iterations=min_iterations,
        rng=rng,
        local_optimize=local_optimize,
        batch_size=batch_size,
        batch_solver=lambda samples: eight_point_batch(x_v, x_u, samples, essential=essential),
        batch_residuals=batch_residuals,
        sampler=lambda b: _distinct_samples(rng, n, 8, b),
        preview_residuals=preview,
        preview_z=preview_z,
        track_local=track_local,
    )
    fail = RansacResult(None, np.zeros(n, dtype=bool), res.iterations, res.score)
    if res.model is None:
        return None, None, fail
    # Step 2: the winner on the essential space, refitted on its inliers.
    E = project_to_essential(res.model)
    E, mask = refit(E / np.linalg.norm(E))
    if mask.sum() < 8:
        return None, None, fail
    # Step 3: the pose; inliers must also triangulate in front of both cameras.
    R, t, _ = pose_from_essential(E, x_v[mask], x_u[mask])
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    mask = mask & in_front_mask(R, t, x_v, x_u, threshold_px / f_mean)
    return R, t, RansacResult(E, mask, res.iterations, res.score)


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
    pure_rotation_tol_rad: float = PURE_ROTATION_TOL_RAD,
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

    Matches that fit a pure rotation exactly (all of OpenCV's inliers within
    ``pure_rotation_tol_rad``, :func:`pure_rotation_fit`) fix no essential matrix:
    None, as the eight-point route returns for them. Without this check two
    identical images gave, over 100 draws of 30 points, no E (67), an E of
    singular values (1e18, 1e18, 1) decomposed to the twisted pose, 180 deg off,
    with no inlier in front (21), or the identity (12): three outcomes, two of them
    wrong, none of them saying why. Limitation: with wrong matches among exact
    pure-rotation ones, OpenCV's inliers take in the odd wrong match that a free t
    puts on its epipolar line, the check stays out and the route returns the
    rotation (right, in 38 of 40 draws) with a t fitted to those matches.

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
    x_v_n = normalized_from_pixel(pts_v_px, K_v)
    x_u_n = normalized_from_pixel(pts_u_px, K_u)
    if _no_essential_matrix(x_v_n, x_u_n, mask > 0, pure_rotation_tol_rad):
        return None, None, empty
    # recoverPose ignores, in its cheirality vote, points farther than distanceThresh
    # baselines (default 50): with a short baseline that is nearly all of them and it
    # picks the pose of E at random (the +-pi flip of issue 5's Known traps). All
    # points vote here; those without parallax have a random depth sign but cancel.
    _, R, t, _, _ = cv2.recoverPose(E, x_v, x_u, K_v, distanceThresh=1e12, mask=mask.copy())
    t = t.ravel() / np.linalg.norm(t)
    # recoverPose's own mask drops every match it cannot triangulate in front, also
    # those without parallax (far points, a near-zero baseline): keep those.
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    inliers = (mask > 0) & in_front_mask(R, t, x_v_n, x_u_n, threshold_px / f_mean)
    return R, t, RansacResult(E, inliers, -1, float(inliers.sum()))
