"""Two-view pose refinement shared by every route: Levenberg-Marquardt on Sampson residuals
over (R, t on the sphere), leave-one-out residuals.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from pipeline.two_view.epipolar import (
    sampson_error_and_jacobian_px,
    skew,
)

__all__ = [
    "UprightRefinement",
    "deleted_residuals_px",
    "exp_so3",
    "levenberg_marquardt",
    "pixel_sampson",
    "pose_focal_residuals_and_jacobian",
    "pose_residuals_and_jacobian",
    "refine_pose",
    "safe_inverse",
    "tangent_basis",
]


logger = logging.getLogger(__name__)


# --- small helpers --------------------------------------------------------------------


def tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane orthogonal to the unit vector ``t``."""
    x, y, z = (float(v) for v in t)
    # Seed e_x (or e_y when t is near e_x), minus its component along t.
    if abs(x) < 0.9:
        b = (1.0 - x * x, -x * y, -x * z)
    else:
        b = (-y * x, 1.0 - y * y, -y * z)
    n = math.sqrt(b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
    b1 = (b[0] / n, b[1] / n, b[2] / n)
    b2 = (y * b1[2] - z * b1[1], z * b1[0] - x * b1[2], x * b1[1] - y * b1[0])
    return np.array([[b1[0], b2[0]], [b1[1], b2[1]], [b1[2], b2[2]]])


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation ``exp([w]_x)``, shape (3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    W = skew(w)
    if th < 1e-12:
        return np.eye(3) + W
    return np.eye(3) + math.sin(th) / th * W + (1.0 - math.cos(th)) / th**2 * (W @ W)


def pixel_sampson(E, dE, xh_v_px, xh_u_px, K_v, K_u):
    """Sampson errors (px) of ``F = K_u^-T E K_v^-1`` and their Jacobian from ``dE/dp``."""
    Kv_inv, Ku_inv_T = np.linalg.inv(K_v), np.linalg.inv(K_u).T
    F = Ku_inv_T @ E @ Kv_inv
    dF = np.einsum("ij,pjk,kl->pil", Ku_inv_T, dE, Kv_inv)
    return sampson_error_and_jacobian_px(F, dF, xh_v_px, xh_u_px)


def pose_residuals_and_jacobian(
    R_u_from_v: np.ndarray,
    t_u_from_v: np.ndarray,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel Sampson errors of ``E = [t]_x R`` and their Jacobian, (N,), (N, 5).

    Parameters are ``(w, d)``: ``R <- exp([w]_x) R`` (w in camera-u coordinates) and
    ``t <- normalize(t + B d)``, ``B = tangent_basis(t)``; so
    ``dE/dw_k = [t]_x [e_k]_x R`` and ``dE/dd_j = [B_j]_x R``.
    """
    R, t = R_u_from_v, t_u_from_v
    B = tangent_basis(t)
    T = skew(t)
    E = T @ R
    dE = np.stack([T @ skew(e) @ R for e in np.eye(3)] + [skew(B[:, 0]) @ R, skew(B[:, 1]) @ R])
    return pixel_sampson(E, dE, xh_v_px, xh_u_px, K_v, K_u)


def pose_focal_residuals_and_jacobian(
    R_u_from_v: np.ndarray,
    t_u_from_v: np.ndarray,
    log_focal_scale: float,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pose_residuals_and_jacobian` with both focal lengths scaled by ``e^s``, (N,), (N, 6).

    Parameters ``(w, d, s)``. With ``K(s) = K D(s)``, ``D(s) = diag(e^s, e^s, 1)``, the pixel
    fundamental matrix is ``K_u^-T E' K_v^-1`` with ``E' = D^-1 [t]_x R D^-1``, so
    ``dE'/ds = -(P E' + E' P)``, ``P = diag(1, 1, 0)``, and the pose derivatives are
    ``D^-1 dE D^-1``.
    """
    R, t = R_u_from_v, t_u_from_v
    B = tangent_basis(t)
    T = skew(t)
    Di = np.diag([math.exp(-log_focal_scale), math.exp(-log_focal_scale), 1.0])
    P = np.diag([1.0, 1.0, 0.0])
    E = Di @ T @ R @ Di
    dE = [Di @ T @ skew(e) @ R @ Di for e in np.eye(3)]
    dE += [Di @ skew(B[:, 0]) @ R @ Di, Di @ skew(B[:, 1]) @ R @ Di, -(P @ E + E @ P)]
    return pixel_sampson(E, np.stack(dE), xh_v_px, xh_u_px, K_v, K_u)


# --- Levenberg-Marquardt ---------------------------------------------------------------


def levenberg_marquardt(state, fn, retract, max_iterations: int, tolerance: float):
    """Minimise ``|r|^2`` with ``fn(state) -> (r, J)`` and ``retract(state, delta)``.

    Returns ``(state, r, J, iterations)`` at the last accepted state.
    """
    r, J = fn(state)
    cost = float(r @ r)
    lam = 1e-4
    iterations = 0
    for _ in range(max_iterations):
        iterations += 1
        H = J.T @ J
        g = J.T @ r
        accepted = False
        for _ in range(10):
            A = H + lam * np.diag(np.maximum(np.diag(H), 1e-12))
            try:
                delta = np.linalg.solve(A, -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            cand = retract(state, delta)
            r2, J2 = fn(cand)
            cost2 = float(r2 @ r2)
            if np.isfinite(cost2) and cost2 <= cost:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            break
        decrease = cost - cost2
        state, r, J, cost = cand, r2, J2, cost2
        lam = max(lam / 10.0, 1e-12)
        if decrease <= tolerance * max(cost + decrease, 1e-300):
            break
    return state, r, J, iterations


@dataclass(frozen=True)
class UprightRefinement:
    """Outcome of a refinement.

    Attributes
    ----------
    R_u_from_v : (3, 3)
    t_u_from_v : (3,) unit, camera-u coordinates
    eta_rad : float
        Yaw of the level-frame rotation (the refined parameter for the upright model,
        ``yaw_from_upright(G_u R G_v^T)`` for the gravity-prior model).
    covariance : (P, P)
        Gauss-Newton covariance of the parameters (upright: ``(eta, d1, d2)``;
        pose: ``(w, d)``; gravity prior: ``(w, d, b)``), already
        scaled by the estimated pixel noise.
    sigma_px : float
        Pixel noise estimated from the residuals (``sqrt(rss / (n - P))``).
    residuals_px : (n,)
        Final Sampson errors of the points refined on.
    iterations : int
    down_v_est : (3,) or None
        The gravity prior model's estimate of v's down vector (None otherwise).
    """

    R_u_from_v: np.ndarray
    t_u_from_v: np.ndarray
    eta_rad: float
    covariance: np.ndarray
    sigma_px: float
    residuals_px: np.ndarray
    iterations: int
    down_v_est: np.ndarray | None = None


def safe_inverse(H: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.full(H.shape, np.inf)


def refine_pose(
    R_u_from_v: np.ndarray,
    t_u_from_v: np.ndarray,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    *,
    max_iterations: int,
    tolerance: float,
    min_sigma_px: float = 0.0,
) -> UprightRefinement:
    """Refine a relative pose (5 DoF) on the pixel Sampson error, no gravity (LM).

    Used to polish the five-point route; ``covariance`` is ``sigma^2 (J^T J)^-1`` over
    ``(w, d)`` of :func:`pose_residuals_and_jacobian`, ``eta_rad`` is NaN (no gravity).
    """

    def fn(s):
        return pose_residuals_and_jacobian(s[0], s[1], xh_v_px, xh_u_px, K_v, K_u)

    def retract(s, d):
        t = s[1] + tangent_basis(s[1]) @ d[3:]
        return (exp_so3(d[:3]) @ s[0], t / np.linalg.norm(t))

    state = (np.asarray(R_u_from_v, dtype=np.float64), np.asarray(t_u_from_v, dtype=np.float64))
    (R, t), r, J, it = levenberg_marquardt(state, fn, retract, max_iterations, tolerance)
    sigma = max(math.sqrt(float(r @ r) / max(r.size - 5, 1)), min_sigma_px)
    cov = sigma**2 * safe_inverse(J.T @ J)
    return UprightRefinement(R, t, math.nan, cov, sigma, r, it)


def deleted_residuals_px(residuals_px: np.ndarray, leverage: np.ndarray) -> np.ndarray:
    """Leave-one-out residuals ``|r_i| / (1 - h_i)`` of a least-squares fit, shape (N,).

    ``h_i = J_i (J^T J)^-1 J_i^T`` is the leverage of point i (the diagonal of the hat
    matrix, whitened as the fit was). A wrong match that happens to lie near its
    epipolar line but has a large Jacobian (it triangulates very close, say) pulls
    the fit onto itself: small ``r_i``, ``h_i`` near 1. Its residual had it been left
    out, ``r_i / (1 - h_i)`` to first order, shows it (D. Belsley, E. Kuh, R. Welsch,
    *Regression Diagnostics*, Wiley 1980, Sec. 2.1). In the benchmark one such match
    (h = 0.79 against a median of 0.02, 0.9 px residual, 4.4 px deleted residual)
    moved eta by 0.1 deg, five standard deviations.
    """
    return np.abs(residuals_px) / np.maximum(1.0 - leverage, 1e-12)
