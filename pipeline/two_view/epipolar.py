"""Epipolar geometry helpers: normalisation, essential/fundamental matrices, Sampson errors,
the eight-point solvers, pose decomposition, triangulation depths.
"""

from __future__ import annotations

import logging
import math

import numba
import numpy as np

__all__ = [
    "PURE_ROTATION_TOL_RAD",
    "eight_point",
    "eight_point_batch",
    "essential_from_pose",
    "fundamental_from_essential",
    "hartley_normalization",
    "homogeneous",
    "in_front_mask",
    "normalized_from_pixel",
    "pose_from_essential",
    "project_to_essential",
    "pure_rotation_fit",
    "sampson_error_and_jacobian_px",
    "sampson_error_batch_px",
    "sampson_error_px",
    "sampson_jacobian_into",
    "skew",
    "triangulation_depths",
]


logger = logging.getLogger(__name__)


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


@numba.njit(cache=True, nogil=True)
def sampson_jacobian_into(F, dF, xv, xu, r, J):  # pragma: no cover - compiled
    """:func:`sampson_error_and_jacobian_px` point by point into ``r`` (N,), ``J`` (N, P)."""
    for i in range(xv.shape[0]):
        x0, x1, x2 = xv[i, 0], xv[i, 1], xv[i, 2]
        u0, u1, u2 = xu[i, 0], xu[i, 1], xu[i, 2]
        fx0 = F[0, 0] * x0 + F[0, 1] * x1 + F[0, 2] * x2  # F x_v
        fx1 = F[1, 0] * x0 + F[1, 1] * x1 + F[1, 2] * x2
        fx2 = F[2, 0] * x0 + F[2, 1] * x1 + F[2, 2] * x2
        ft0 = F[0, 0] * u0 + F[1, 0] * u1 + F[2, 0] * u2  # F^T x_u
        ft1 = F[0, 1] * u0 + F[1, 1] * u1 + F[2, 1] * u2
        num = u0 * fx0 + u1 * fx1 + u2 * fx2
        den = max(fx0 * fx0 + fx1 * fx1 + ft0 * ft0 + ft1 * ft1, 1e-300)
        sq = math.sqrt(den)
        r[i] = num / sq
        for p in range(dF.shape[0]):
            D = dF[p]
            d0 = D[0, 0] * x0 + D[0, 1] * x1 + D[0, 2] * x2
            d1 = D[1, 0] * x0 + D[1, 1] * x1 + D[1, 2] * x2
            d2 = D[2, 0] * x0 + D[2, 1] * x1 + D[2, 2] * x2
            e0 = D[0, 0] * u0 + D[1, 0] * u1 + D[2, 0] * u2
            e1 = D[0, 1] * u0 + D[1, 1] * u1 + D[2, 1] * u2
            dnum = u0 * d0 + u1 * d1 + u2 * d2
            dden = 2.0 * (fx0 * d0 + fx1 * d1 + ft0 * e0 + ft1 * e1)
            J[i, p] = dnum / sq - 0.5 * num * dden / (den * sq)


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
        Compiled (numba): the two-view refinements call it thousands of times a run on a
        few hundred points, where numpy's per-call cost dominated.
    """
    n = len(xh_v_px)
    r, J = np.empty(n), np.empty((n, len(dF)))
    sampson_jacobian_into(
        np.ascontiguousarray(F, dtype=np.float64),
        np.ascontiguousarray(dF, dtype=np.float64),
        np.ascontiguousarray(xh_v_px, dtype=np.float64),
        np.ascontiguousarray(xh_u_px, dtype=np.float64),
        r,
        J,
    )
    return r, J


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
    >>> from pipeline.geometry.rotation import rot_z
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
