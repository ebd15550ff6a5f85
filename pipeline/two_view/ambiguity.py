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

from pipeline.geometry.rotation import rot_z_many
from pipeline.two_view.epipolar import normalized_from_pixel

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


def _skew(t: np.ndarray) -> np.ndarray:
    """``[t]_x`` of each row of ``t`` (B, 3) -> (B, 3, 3)."""
    S = np.zeros(t.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -t[..., 2], t[..., 1]
    S[..., 1, 0], S[..., 1, 2] = t[..., 2], -t[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -t[..., 1], t[..., 0]
    return S


def _sampson2(t, w, a, b_u, P2, Q2):
    """Squared pixel Sampson errors (B, n) of the upright model at B yaws, translations t.

    ``t`` (B, 3), ``w, a`` (B, n, 3), ``b_u`` (n, 3), ``P2`` (2, 3), ``Q2`` (B, 2, 3).
    Numerator ``b_u^T [t]_x a = t . w``; denominator the first two rows of
    ``F x_v = P (t x a)`` and ``F^T x_u = Q (b_u x t)``, as rows ``-a [t]_x P^T`` and
    ``b_u [t]_x Q^T`` (a 3 x 2 product per yaw instead of n cross products).
    """
    num = (w @ t[:, :, None])[..., 0]
    S = _skew(t)
    fx = a @ -(S @ P2.T)
    fu = b_u @ (S @ Q2.transpose(0, 2, 1))
    den = (fx * fx).sum(-1) + (fu * fu).sum(-1)
    return num**2 / np.maximum(den, 1e-300), den


def _fit_translation(t0, w, a, b_u, P2, Q2, thr2, iterations):
    """IRLS on (A1) at B yaws at once from the starts t0 (B, 3): (t (B, 3), r2 (B, n)).

    Each yaw stops at its first step that does not lower its cost, or with fewer than
    3 inliers, and keeps its best (the same as one yaw at a time).
    """
    t = t0 / np.linalg.norm(t0, axis=1, keepdims=True)
    r2, den = _sampson2(t, w, a, b_u, P2, Q2)
    best_c = np.minimum(r2, thr2).sum(1)
    best_t, best_r2 = t.copy(), r2.copy()
    active = np.ones(len(t), bool)
    for _ in range(iterations):
        inl = r2 < thr2
        active &= inl.sum(1) >= 3
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        wt = np.where(inl[idx], 1.0 / np.maximum(den[idx], 1e-300), 0.0)
        wi = w[idx]
        M = (wi * wt[..., None]).transpose(0, 2, 1) @ wi
        tn = np.linalg.eigh(M)[1][..., 0]
        r2n, denn = _sampson2(tn, w[idx], a[idx], b_u, P2, Q2[idx])
        c = np.minimum(r2n, thr2).sum(1)
        better = c < best_c[idx] * (1.0 - 1e-9)
        up = idx[better]
        best_c[up], best_t[up], best_r2[up] = c[better], tn[better], r2n[better]
        r2[up], den[up] = r2n[better], denn[better]
        active[idx[~better]] = False
    return best_t, best_r2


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
    >>> from pipeline.geometry.rotation import rot_z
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
    vv = (b_v * b_v).sum(1)  # |a|^2 = |b_v|^2 at every yaw
    uu = (b_u * b_u).sum(1)
    cos_noise = np.cos(noise_rad)

    def costs_at(ks: list[int]) -> None:
        Rz = rot_z_many(eta_hat_rad + offsets[ks])  # (B, 3, 3)
        a = b_v @ Rz.transpose(0, 2, 1)  # Rz b_v, (B, n, 3)
        w = np.cross(a, b_u)
        Q2 = (Q_v.T @ Rz.transpose(0, 2, 1))[:, :2]  # (Q_v^T Rz^T)[:2]
        t, r2 = _fit_translation(
            np.stack([start_t[k] for k in ks]), w, a, b_u, P2, Q2, thr2, iterations
        )
        inl = r2 < thr2
        # Cheirality: a match behind a camera (for the better sign of t) is an outlier.
        # Midpoint depths (epipolar.triangulation_depths) are linear in t, so -t flips
        # both signs; near-parallel rays (within the noise) count as in front.
        ab = (a * b_u).sum(-1)
        at = (a @ t[:, :, None])[..., 0]
        bt = (b_u @ t.T).T
        det = vv * uu - ab * ab
        det = np.where(np.abs(det) < 1e-15, np.nan, det)
        lv = (-at * uu + ab * bt) / det
        lu = (vv * bt - ab * at) / det
        flat = ab / np.sqrt(vv * uu) > cos_noise
        plus = ((lv > 0) & (lu > 0)) | flat
        minus = ((lv < 0) & (lu < 0)) | flat
        front = np.where(((plus & inl).sum(1) >= (minus & inl).sum(1))[:, None], plus, minus)
        for j, k in enumerate(ks):
            # The next fit outwards starts here.
            start_t[k + (1 if k > half else -1)] = t[j]
            if k == half:
                start_t[k + 1] = t[j]
            costs[k] = float(np.where(front[j] & inl[j], r2[j], thr2).sum())

    # Outwards from the estimate, so that each fit can start from its inner neighbour;
    # the two sides at once.
    costs_at([half])
    for j in range(1, half + 1):
        costs_at([half - j, half + j])
    s2 = max(float(sigma_px), 1e-6) ** 2
    return YawProfile(offsets, (costs - costs[half]) / s2, float(sigma_px))
