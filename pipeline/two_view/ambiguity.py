"""Competing yaw hypotheses of one pair: the profile of the robust cost over yaw (issue 9, item 1).

The Gauss-Newton covariance of the two-view refinement (:mod:`pipeline.two_view.upright`)
describes the curvature of the basin the refinement landed in, nothing else. Narrow
fields of view and objects of small depth range make two views nearly affine; they then
hardly tell a turn around the object from a change of distance (the bas-relief
ambiguity), and a second basin with a clearly different yaw can explain the matches
almost as well as the first.

:func:`yaw_profile` measures that directly. For each yaw offset ``delta`` on a grid
(``eta = eta_hat + delta``) the upright model (U1) of :mod:`pipeline.two_view.upright`
is fitted over the translation direction only (2 DoF), on *all* matches with the
truncated (MSAC) pixel Sampson cost, matches that triangulate behind a camera counted
at the truncation:

    C(delta) = min_t sum_i min(r_i(eta_hat + delta, t)^2, thr^2),                    (A1)

and ``dchi2(delta) = (C(delta) - C(0)) / sigma_px^2``, the profile log-likelihood ratio
in units of the pixel noise (``sigma_px`` from the refinement's inlier residuals).
For fixed ``eta``, (U1) is linear in ``t`` and the Sampson denominator is a quadratic
form ``t^T D_i t``, so each fit is a few iteratively reweighted smallest-eigenvector
solves of ``sum_i w_i w_i^T / (t^T D_i t)`` (``w_i = Rz(eta) b_v,i x b_u,i``).

What the profile means for the uncertainty of eta (and when a pair is dropped) is
decided in :mod:`pipeline.verify.error_floor`, together with the error floor of
photographs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry.rotation import rot_z
from pipeline.two_view.epipolar import normalized_from_pixel, triangulation_depths

__all__ = ["YawProfile", "yaw_profile"]


@dataclass(frozen=True)
class YawProfile:
    """The robust cost (A1) of one pair against a yaw offset.

    Attributes
    ----------
    offsets_rad : (P,) float64
        Yaw offsets ``delta`` from the estimate, rad, ascending (0 included).
    dchi2 : (P,) float64
        ``(C(delta) - C(0)) / sigma_px^2`` (0 at ``delta = 0``; negative where an
        offset explains the matches better than the estimate).
    sigma_px : float
        Pixel noise the costs are scaled by.
    """

    offsets_rad: np.ndarray
    dchi2: np.ndarray
    sigma_px: float


def _cross(a, b):
    """``a x b`` over the last axis (numpy.cross is slow on small arrays)."""
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


def _sampson2(t, w, a, b_u, P2, Q2):
    """Squared pixel Sampson errors (n,) of the upright model with level translation t.

    Numerator ``b_u^T [t]_x a = t . w``; denominator the first two rows of
    ``F x_v = P (t x a)`` and ``F^T x_u = Q (b_u x t)``.
    """
    num = w @ t
    tt = np.broadcast_to(t, a.shape)
    fx = _cross(tt, a) @ P2.T
    fu = _cross(b_u, tt) @ Q2.T
    den = np.einsum("ni,ni->n", fx, fx) + np.einsum("ni,ni->n", fu, fu)
    return num**2 / np.maximum(den, 1e-300), den


def _fit_translation(t0, w, a, b_u, P2, Q2, thr2, iterations):
    """IRLS on (A1) at one yaw from the start t0: returns (t, squared errors)."""
    t = t0 / np.linalg.norm(t0)
    r2, den = _sampson2(t, w, a, b_u, P2, Q2)
    best = (float(np.minimum(r2, thr2).sum()), t, r2)
    for _ in range(iterations):
        inl = r2 < thr2
        if inl.sum() < 3:
            break
        wi = w[inl]
        M = (wi / np.maximum(den[inl], 1e-300)[:, None]).T @ wi
        t = np.linalg.eigh(M)[1][:, 0]
        r2, den = _sampson2(t, w, a, b_u, P2, Q2)
        c = float(np.minimum(r2, thr2).sum())
        if c >= best[0] * (1.0 - 1e-9):
            break
        best = (c, t, r2)
    return best[1], best[2]


def yaw_profile(
    pts_v_px: np.ndarray,
    pts_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    eta_hat_rad: float,
    t_u_from_v: np.ndarray,
    *,
    sigma_px: float,
    threshold_px: float,
    range_rad: float,
    step_rad: float,
    iterations: int = 4,
) -> YawProfile:
    """The profile (A1) of the pair's robust cost over yaw offsets in ``[-range, range]``.

    Parameters
    ----------
    pts_v_px, pts_u_px : (N, 2) float64
        Undistorted pixel coordinates of all matches (not only the inliers).
    K_v, K_u : (3, 3)
    G_v, G_u : (3, 3)
        ``R_level_from_cam`` of the two cameras (for inexact gravity, the gravity the
        refinement estimated, so that the estimate is an upright pose).
    eta_hat_rad : float
        The estimate, ``eta = theta_v - theta_u``.
    t_u_from_v : (3,)
        The estimate's translation direction (camera-u coordinates): the start of the
        fit at the estimate; each fit further out starts from its inner neighbour's.
    sigma_px, threshold_px : float
        Pixel noise (scale of ``dchi2``) and the truncation of (A1).
    range_rad, step_rad : float
        Grid half-width and spacing of the offsets.

    Returns
    -------
    YawProfile

    Examples
    --------
    A well-conditioned pair: every offset of 3 deg or more costs more than 25 sigma^2.

    >>> from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
    >>> rng = np.random.default_rng(1)
    >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> G = level_from_cam_from_tilt_roll(0.0, 0.0)
    >>> X_v = rng.uniform([-3, -2, 6], [3, 2, 12], (80, 3))
    >>> R = G.T @ rot_z(0.3) @ G; t = np.array([0.5, 0.0, 0.1])
    >>> px = lambda X: X[:, :2] / X[:, 2:] * 500 + [320, 240]
    >>> p = yaw_profile(px(X_v), px(X_v @ R.T + t), K, K, G, G, 0.3, t / np.linalg.norm(t),
    ...                 sigma_px=0.5, threshold_px=1.5, range_rad=0.1, step_rad=0.01)
    >>> p.dchi2[p.offsets_rad == 0].tolist(), bool(p.dchi2[np.abs(p.offsets_rad) > 0.05].min() > 25)
    ([0.0], True)
    """
    x_v = normalized_from_pixel(np.asarray(pts_v_px, float), K_v)
    x_u = normalized_from_pixel(np.asarray(pts_u_px, float), K_u)
    b_v, b_u = x_v @ G_v.T, x_u @ G_u.T
    P2 = (np.linalg.inv(K_u).T @ G_u.T)[:2]  # F = P [t]_x Rz Q, Q = G_v K_v^-1
    Q_v = G_v @ np.linalg.inv(K_v)
    thr2 = float(threshold_px) ** 2
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    noise_rad = threshold_px / f_mean
    half = max(int(round(range_rad / step_rad)), 1)
    offsets = np.arange(-half, half + 1) * step_rad
    t_hat_L = G_u @ (np.asarray(t_u_from_v, float) / np.linalg.norm(t_u_from_v))
    costs = np.empty(offsets.size)
    start_t = {half: t_hat_L}

    def cost_at(k: int) -> float:
        Rz = rot_z(eta_hat_rad + offsets[k])
        a = b_v @ Rz.T
        w = _cross(a, b_u)
        t, r2 = _fit_translation(start_t[k], w, a, b_u, P2, (Q_v.T @ Rz.T)[:2], thr2, iterations)
        inl = r2 < thr2
        # Cheirality: a match behind a camera (for the better sign of t) is an outlier.
        # Midpoint depths are linear in t, so -t flips both signs.
        lv, lu = triangulation_depths(Rz, t, b_v, b_u)
        cos_par = np.einsum("ni,ni->n", a, b_u) / (
            np.linalg.norm(a, axis=1) * np.linalg.norm(b_u, axis=1)
        )
        flat = np.arccos(np.clip(cos_par, -1.0, 1.0)) < noise_rad
        front = max(
            (((lv > 0) & (lu > 0)) | flat, ((lv < 0) & (lu < 0)) | flat),
            key=lambda m: int(m[inl].sum()),
        )
        # The next fit outwards starts here.
        start_t[k + (1 if k > half else -1)] = t
        if k == half:
            start_t[k + 1] = t
        return float(np.where(front & inl, r2, thr2).sum())

    # Outwards from the estimate, so that each fit can start from its inner neighbour.
    order = [half] + [half + s * j for j in range(1, half + 1) for s in (-1, 1)]
    for k in order:
        costs[k] = cost_at(k)
    s2 = max(float(sigma_px), 1e-6) ** 2
    return YawProfile(offsets, (costs - costs[half]) / s2, float(sigma_px))
