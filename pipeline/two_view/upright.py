"""Route 3: the gravity-aware (upright) relative pose, and the gravity-prior refinement.

With both gravity vectors known, rotate each camera's bearings into its level frame
(``b = G x``, CONVENTIONS.md). The level frames differ by a rotation about z only,
``M = G_u R_vu G_v^T = Rz(eta)``, so with ``t_L = G_u t_vu`` the epipolar constraint
of a match reads

    b_u^T [t_L]_x Rz(eta) b_v = 0,   i.e.   t_L . (Rz(eta) b_v x b_u) = 0.       (U1)

Three unknowns remain (eta and the unit t_L): three matches fix them. Stacking the
three rows ``w_i(eta) = Rz(eta) b_v,i x b_u,i``, a solution exists iff

    det [w_1; w_2; w_3](eta) = 0,                                                 (U2)

and ``t_L`` spans the null space of that matrix. With ``x = tan(eta / 2)``,
``(1 + x^2) Rz(eta) b = ((1 - x^2) b_x - 2x b_y, 2x b_x + (1 - x^2) b_y, (1 + x^2) b_z)``
is quadratic in x, so (U2) times ``(1 + x^2)^3`` is a polynomial of degree 6 in x; its
real roots are the candidate yaws (at most 4 are real: the factor ``1 + x^2`` divides
it, [F], [S]). This is the constraint PoseLib's ``relpose_upright_3pt`` solves (with
gravity along y); the derivation and the code here are our own.

The minimal solver runs inside RANSAC (:func:`pipeline.two_view.ransac.ransac`), then
``(eta, t_L)`` is refined on all inliers by Levenberg-Marquardt on the pixel Sampson
error with the analytic Jacobian (:func:`refine_upright`), and ``var(eta)`` is read off
the Gauss-Newton Hessian ``sigma^2 (J^T J)^-1``.

When the gravity vectors are known only to ``sigma_v``, ``sigma_u`` (rad, per axis),
forcing (U1) turns gravity error into rotation error (issue 5: 0.2 deg of tilt/roll
error degrades the upright route to about 0.3 deg of yaw, worse than five-point).
:func:`refine_pose_gravity_prior` then estimates the full relative pose (3 + 2 DoF)
*and* the gravity (v's down vector ``d_v'``, 2 DoF; u's is ``R_vu d_v'``) on the
Sampson error whitened by the pixel noise, with the given gravity as a prior:

    r_v = P_v^T (d_v' - d_v) / sigma_v,   r_u = P_u^T (R_vu d_v' - d_u) / sigma_u   (U3)

(``P`` bases of the planes orthogonal to the given down vectors). This MAP estimate
tends to the upright model as sigma -> 0 and to the free essential refinement (plus
a fused gravity) as sigma grows. ``eta`` is then the yaw between the level frames of
the *estimated* gravity, a pure rotation about z, so the part of the gravity error
that the images see (the relative tilt) does not reach eta; its variance is read off
the inverse Gauss-Newton Hessian of the 7 parameters.

That holds only where the images do see the tilt. On a near-affine pair (a small object,
a narrow field of view, both cameras aimed at it, as on a turntable) the rotation about
the axis in the image plane is told from perspective alone, and the cue scales with the
focal length: the only tilt information left rides on that turn, so it is only as good
as the given focal lengths. The squirrel turntable (``realdata/voxelcarving_squirrel36``,
exact gravity stated as 0.3 deg) showed it: the five-point pose turns 5 % too far (about
right with 0.95 f), the gravity-prior pose followed it (eta error -1.36 deg mean over 162
pairs, against -0.22 deg with the gravity taken as exact), and its 7-parameter
covariance, correct for exact intrinsics, claimed 0.39 deg (z RMS 4.7). Hence the test

    kappa = sqrt(lambda_max(Cov_img(rho)) / (sigma_v^2 + sigma_u^2)) < kappa_max      (U4)

(:func:`tilt_information_ratio`): ``rho`` the relative tilt of the pose against the given
gravity, ``Cov_img`` its covariance from the images alone with a common focal scale of
the pair left free. Measured kappa: 2.3-142 on the squirrel pairs (median 11), 12-106 on
synthetic orbit pairs; 0.04-0.20 on the benchmark pairs at 0.5 deg, 0.18-1.9 at 0.1 deg
(2 of 150 at or above 1). Below ``two_view.tilt_information_ratio_max`` (1 when on; off by default, see the config) eta is the
gravity-prior estimate above; otherwise it is the upright fit with the *given* gravity on
the gravity-prior inliers, with ``var(eta) = var_fit + sum sigma_k^2 (d eta* / d g_k)^2``
(:func:`upright_eta_gravity_variance`: the fit re-aligned to a turned gravity, 4.6 rad/rad
median on the squirrel pairs, not the fixed-pose ``tan(pitch)`` = 0.14).

Where eta stays the gravity-prior estimate, its variance is raised to at least that of
the given-gravity fit on the same inliers (``two_view.prior_sigma_from_given_fit``):

    var(eta) = max(var_prior, var_fit + sum sigma_k^2 (d eta* / d g_k)^2)            (U5)

The 7-parameter covariance is the curvature of the basin the refinement landed in. On a
near-affine pair the joint cost is flat, within a few chi-square units, along a curved
valley in which eta moves 8-17 deg while the gravity moves by its prior sigma (on
``configs/object_ring_lowtex_48.yaml`` with 0.5 deg of gravity error, stated: the valley's
far end is the no-turn solution eta = 0 with the translation along the optical axis), and
the refinement, even started at the truth, ends anywhere in it with a sigma of 0.01-0.4
deg. Measured on the pairs of up to three ring steps (or all pairs of the grid) with the
gravity 0.5 deg off and stated, eta error over sigma (std; pairs with ``|z| > 5``):
low-texture ring 15.2 (13 of 142) with the prior's sigma, 1.04 (1) with (U5); 48-view
textured ring 19.9 (14 of 144) and 0.40 (0); ``grid_5x5`` 1.53 (3 of 104) and 0.30 (0).
(U5) is conservative where the images do see the tilt, as on the grid; the adjustment of
the refine stage then re-weights with the tracks. How much worse the given-gravity fit
explains the inliers is no test of the basin: the wrong ones fit better than it (chi-square
20-1200 above them on the rings).
Nor do two other tests separate the cases: the tilt information ratio (U4) is 0.05-0.11
on the 48-view ring's wrong pairs and 0.1-4 on the grid's, and a second refinement from
the given gravity's fit returns to the same basin.

What does separate them is the joint cost itself, searched over yaw. Its valley's far end
is where RANSAC (with the given gravity) seeds the refinement, and the refinement stays
there; started from the upright pose turned by ``k * step`` about the vertical
(``two_view.gravity_yaw_starts``), with the translation fitted as in (A1) of
:mod:`pipeline.two_view.ambiguity`, it ends in the true basin, which the MAP cost

    C = (sum_{inliers} r_i^2 + (n - n_in) thr^2) / sigma_px^2 + |r_g|^2              (U6)

(the truncated Sampson cost over all n matches, outliers and matches behind a camera at
the threshold, plus the priors of U3) prefers. The cheapest start is kept where it beats
the first by ``two_view.gravity_yaw_start_min_dchi2``. On the 48-view ring with 0.5 deg of
gravity error (stated) all 14 kept pairs whose eta was 8-24 deg off moved to within 2.5
deg of the truth, cheaper by 45-267, and the prior's sigmas then covered the errors of the
274 kept pairs (std of z 1.30 against 14.7, none above 5). The starts run only on pairs
with at least ``two_view.gravity_yaw_start_min_inliers`` inliers: with tens of matches the
truncated costs of two basins differ by which few matches fall under the threshold (one
match is ``(thr / sigma_px)^2``, about 9), and on the low-texture rings the cheaper basin
was the wrong one in 15 of 26 moves. U5's bound is applied only where the starts did not
run: where they did, the prior's covariance is the true basin's, and the bound was
conservative (the rendered ring's kept edges' std of z 0.25 with it).

What the bound had covered on photographs with a stated gravity sigma (squirrel36 at 0.091
deg: std of z 1.02 with it, 2.24 and 25 edges beyond 5 without) is an error that neither
fit models: the given focal lengths. Every fit holds ``K`` fixed; a common error ``e^s`` of
both focal lengths moves the refitted eta by ``beta s``, ``beta = d eta* / d s`` (the other
parameters refitted: ``beta = -g^T H_pp^-1 h_ps`` from the information ``H`` over the fit's
parameters and ``s``, ``g = d eta / d params``). With ``s`` known a priori to ``sigma_f``
(cameras.yaml's ``focal_sigma_percent``, default ``two_view.focal_sigma_percent``) the
pair's own data tell ``s`` to ``P = (I_s + 1 / sigma_f^2)^-1``, ``I_s = h_ss - h_sp H_pp^-1
h_ps``, about ``s_hat = -P (d C / d s)``; eta's error from the focal lengths then has the
second moment

    var_f(eta) = beta^2 (s_hat^2 + P),                                                (U7)

added to ``var(eta)`` of either fit (:func:`eta_focal_variance_of_upright`,
:func:`eta_focal_variance_of_prior_state`; for a pair, the larger of its cameras'
``sigma_f``). A pair that sees its focal length is covered by its own ``s_hat`` and not by
the prior; one that does not (near-affine) by ``beta^2 sigma_f^2``. The share is common to
a camera's pairs and all but cancels around a cycle, so verify's cycle checks and error
floor use the sigma without it (``eta_sigma_focal_rad``) and add it back. Measured on
near-affine orbit pairs whose focal lengths are off by a Gaussian 5 % (stated): z RMS 2.43
-> 1.06 with exact gravity, 2.90 -> 1.04 with 0.3 deg stated. The shared real sets' pairs
put their calibrations' focal lengths 0.2 % (fountain-P11, Herz-Jesu-P8) and 5-6 %
(squirrel36) off. What the starts buy is the eta: the two-step yaws of the ring at seeds
0-3 1.42, 1.71, 1.19, 4.67 -> 1.35, 1.44, 1.08, 2.51 deg RMS (1.33, 1.17, 1.21, 1.49 with
(U7), kept out of the SO(2) weights, and the bound only where the starts did not run).

References
----------
.. [F] F. Fraundorfer, P. Tanskanen, M. Pollefeys, "A minimal case solution to the
   calibrated relative pose problem for the case of two known orientation angles",
   ECCV 2010 (the 3-point upright problem, up to 4 solutions).
.. [S] C. Sweeney, J. Flynn, M. Turk, "Solving for relative pose with a partially known
   rotation is a quadratic eigenvalue problem", 3DV 2014.
.. [HZ] R. Hartley, A. Zisserman, *Multiple View Geometry*, 2nd ed., eq. (11.9).
.. [1] D. Borra et al., "Autonomous calibration algorithms for planar networks of
   cameras" (``../shared/paper.txt``), Sec. 4, eqs. (8)-(9): with exact tilt and roll
   the relative rotation between level frames is ``R(eta_vu)``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np

from pipeline.geometry.angles import wrap
from pipeline.geometry.gravity import (
    MIN_AXIS_ELEVATION_GAP_DEG,
    down_from_level_from_cam,
    level_from_cam_from_down,
)
from pipeline.geometry.rotation import rot_z
from pipeline.geometry.yaw import yaw_from_upright
from pipeline.two_view.ambiguity import translations_at_yaws
from pipeline.two_view.epipolar import (
    homogeneous,
    in_front_mask,
    normalized_from_pixel,
    sampson_error_batch_px,
    sampson_error_px,
    skew,
    triangulation_depths,
)
from pipeline.two_view.ransac import ransac
from pipeline.two_view.refine import (
    UprightRefinement,
    deleted_residuals_px,
    exp_so3,
    levenberg_marquardt,
    pose_focal_residuals_and_jacobian,
    pose_residuals_and_jacobian,
    safe_inverse,
    tangent_basis,
)
from pipeline.two_view.refine_kernels import (
    gravity_prior_lm,
    gravity_prior_normal_equations,
    upright_sampson,
)

__all__ = [
    "estimate_upright",
    "eta_gravity_sensitivity",
    "gravity_prior_residuals_and_jacobian",
    "refine_pose_gravity_prior",
    "refine_upright",
    "tilt_information_ratio",
    "upright_3pt",
    "upright_3pt_batch",
    "upright_essential",
    "upright_eta_gravity_variance",
    "upright_fundamentals",
    "upright_residuals_and_jacobian",
]


logger = logging.getLogger(__name__)


_EZ = np.array([0.0, 0.0, 1.0])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis (numpy.cross is slow on small arrays)."""
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


# --- the minimal solver -----------------------------------------------------------------


def upright_3pt(b_v: np.ndarray, b_u: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """All upright poses ``(eta, t_L)`` that satisfy (U1) for three matches.

    Parameters
    ----------
    b_v, b_u : (3, 3)
        Bearings (rows) of three matches in the level frames of cameras v and u
        (any positive scale; ``b = G x``).

    Returns
    -------
    list of (float, (3,) ndarray)
        ``eta`` in ``[-pi, pi)`` with ``Rz(eta) = G_u R_vu G_v^T`` and unit ``t_L``
        (sign arbitrary: fixed later by cheirality). Empty when (U2) has no real root.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1, 1, (3, 3)) + [0, 0, 5]
    >>> t = np.array([1.0, 0.2, 0.1]); R = rot_z(0.7)
    >>> sols = upright_3pt(X, X @ R.T + t)
    >>> any(abs(eta - 0.7) < 1e-9 for eta, _ in sols)
    True
    """
    bv, bu = np.asarray(b_v, dtype=np.float64), np.asarray(b_u, dtype=np.float64)
    zero = np.zeros(3)
    # Components of (1 + x^2) Rz(eta) b_v as ascending coefficients in x, (3 points, 3).
    px = np.stack([bv[:, 0], -2.0 * bv[:, 1], -bv[:, 0]], axis=1)
    py = np.stack([bv[:, 1], 2.0 * bv[:, 0], -bv[:, 1]], axis=1)
    pz = np.stack([bv[:, 2], zero, bv[:, 2]], axis=1)
    # Rows w_i = ((1 + x^2) Rz b_v,i) x b_u,i, each component a quadratic in x.
    wx = py * bu[:, 2:3] - pz * bu[:, 1:2]
    wy = pz * bu[:, 0:1] - px * bu[:, 2:3]
    wz = px * bu[:, 1:2] - py * bu[:, 0:1]
    a, b, c = (np.stack([wx[i], wy[i], wz[i]]) for i in range(3))
    cv = np.convolve
    det = (
        cv(a[0], cv(b[1], c[2]) - cv(b[2], c[1]))
        - cv(a[1], cv(b[0], c[2]) - cv(b[2], c[0]))
        + cv(a[2], cv(b[0], c[1]) - cv(b[1], c[0]))
    )
    scale = np.max(np.abs(det))
    if not np.isfinite(scale) or scale == 0.0:
        return []
    det = det / scale
    nz = np.nonzero(np.abs(det) > 1e-12)[0]
    if nz.size == 0 or nz[-1] < 1:
        return []
    solutions = []
    for x in np.roots(det[: nz[-1] + 1][::-1]):
        if abs(x.imag) > 1e-6 * (1.0 + abs(x.real)):
            continue
        eta = 2.0 * math.atan(x.real)  # in (-pi, pi)
        W = _cross(bv @ rot_z(eta).T, bu)
        # t spans the null space of W (rank 2): the cross product of two rows, or the
        # SVD when those two are nearly parallel.
        t = _cross(W[0], W[1])
        n = np.linalg.norm(t)
        if n < 1e-9 * max(np.linalg.norm(W[0]) * np.linalg.norm(W[1]), 1e-300):
            t = np.linalg.svd(W)[2][-1]
        else:
            t = t / n
        solutions.append((eta, t))
    return solutions


def _pmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise product of polynomials (ascending coefficients), (B, na) x (B, nb)."""
    out = np.zeros((a.shape[0], a.shape[1] + b.shape[1] - 1))
    for i in range(a.shape[1]):
        out[:, i : i + b.shape[1]] += a[:, i : i + 1] * b
    return out


def upright_3pt_batch(
    b_v: np.ndarray, b_u: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`upright_3pt` on B samples at once (vectorised; same constraint (U2)).

    Parameters
    ----------
    b_v, b_u : (B, 3, 3)
        Level-frame bearings of the three matches of each sample.

    Returns
    -------
    eta : (H,) float
    t_L : (H, 3) float, unit
    rows : (H,) int
        The sample each solution comes from. Samples whose sextic has a vanishing
        leading coefficient (a root at eta = pi) are solved by :func:`upright_3pt`.
    """
    bv, bu = np.asarray(b_v, dtype=np.float64), np.asarray(b_u, dtype=np.float64)
    zero = np.zeros(bv.shape[:2])
    px = np.stack([bv[..., 0], -2.0 * bv[..., 1], -bv[..., 0]], axis=-1)  # (B, 3, 3)
    py = np.stack([bv[..., 1], 2.0 * bv[..., 0], -bv[..., 1]], axis=-1)
    pz = np.stack([bv[..., 2], zero, bv[..., 2]], axis=-1)
    wx = py * bu[..., 2:3] - pz * bu[..., 1:2]
    wy = pz * bu[..., 0:1] - px * bu[..., 2:3]
    wz = px * bu[..., 1:2] - py * bu[..., 0:1]
    M = np.stack([wx, wy, wz], axis=2)  # (B, point, component, coefficient)
    a, b, c = M[:, 0], M[:, 1], M[:, 2]
    det = (
        _pmul(a[:, 0], _pmul(b[:, 1], c[:, 2]) - _pmul(b[:, 2], c[:, 1]))
        - _pmul(a[:, 1], _pmul(b[:, 0], c[:, 2]) - _pmul(b[:, 2], c[:, 0]))
        + _pmul(a[:, 2], _pmul(b[:, 0], c[:, 1]) - _pmul(b[:, 1], c[:, 0]))
    )  # (B, 7), ascending
    scale = np.abs(det).max(axis=1)
    ok = np.isfinite(scale) & (scale > 0)
    det = det / np.where(ok, scale, 1.0)[:, None]
    regular = ok & (np.abs(det[:, 6]) > 1e-9)
    etas, ts, rows = [], [], []
    idx = np.flatnonzero(regular)
    if idx.size:
        mon = det[idx, :6] / det[idx, 6:7]  # monic: x^6 + sum mon_k x^k
        C = np.zeros((idx.size, 6, 6))
        C[:, 0, :] = -mon[:, ::-1]
        C[:, np.arange(1, 6), np.arange(5)] = 1.0
        x = np.linalg.eigvals(C)  # (n, 6)
        real = np.abs(x.imag) <= 1e-6 * (1.0 + np.abs(x.real))
        r_row, r_col = np.nonzero(real)
        eta = 2.0 * np.arctan(x.real[r_row, r_col])
        row = idx[r_row]
        c_, s_ = np.cos(eta), np.sin(eta)
        Rz = np.zeros((eta.size, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c_, -s_, s_, c_, 1.0
        W = _cross(np.einsum("hij,hpj->hpi", Rz, bv[row]), bu[row])  # (H, 3, 3)
        t = _cross(W[:, 0], W[:, 1])
        n = np.linalg.norm(t, axis=1)
        weak = n < 1e-9 * np.maximum(
            np.linalg.norm(W[:, 0], axis=1) * np.linalg.norm(W[:, 1], axis=1), 1e-300
        )
        if weak.any():
            t[weak] = np.linalg.svd(W[weak])[2][:, -1]
            n[weak] = 1.0
        etas.append(eta)
        ts.append(t / n[:, None])
        rows.append(row)
    for r in np.flatnonzero(ok & ~regular):
        for eta1, t1 in upright_3pt(bv[r], bu[r]):
            etas.append(np.array([eta1]))
            ts.append(t1[None, :])
            rows.append(np.array([r]))
    if not etas:
        return np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(etas), np.concatenate(ts), np.concatenate(rows).astype(np.int64)


# --- models and their residuals ---------------------------------------------------------


def upright_fundamentals(models, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A [t]_x Rz(eta) B`` for every upright model ``(eta, t)``: (B, 3, 3) float64.

    With ``A = K_u^-T G_u^T`` and ``B = G_v K_v^-1`` these are the fundamental matrices of
    the upright hypotheses (what RANSAC scores in a batch).
    """
    eta = np.array([m[0] for m in models], np.float64)
    t = np.array([m[1] for m in models], np.float64).reshape(-1, 3)
    c_, s_ = np.cos(eta), np.sin(eta)
    Rz = np.zeros((eta.size, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c_, -s_, s_, c_, 1.0
    T = np.zeros((eta.size, 3, 3))
    T[:, 0, 1], T[:, 0, 2], T[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    T[:, 1, 0], T[:, 2, 0], T[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    return A @ T @ Rz @ B


def upright_essential(eta: float, t_L: np.ndarray, G_v: np.ndarray, G_u: np.ndarray):
    """``E_vu = G_u^T [t_L]_x Rz(eta) G_v`` on normalised optical coordinates."""
    return G_u.T @ skew(t_L) @ rot_z(eta) @ G_v


def upright_residuals_and_jacobian(
    eta: float,
    t_L: np.ndarray,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel Sampson errors of the upright model and their Jacobian, (N,), (N, 3).

    Parameters are ``(d eta, d1, d2)`` with ``t_L <- normalize(t_L + B (d1, d2))``,
    ``B = tangent_basis(t_L)``.
    """
    Kv_inv, Ku_inv_T = np.linalg.inv(K_v), np.linalg.inv(K_u).T
    return upright_sampson(eta, t_L, xh_v_px, xh_u_px, Kv_inv, Ku_inv_T, G_v, G_u)


def gravity_prior_residuals_and_jacobian(
    R_u_from_v: np.ndarray,
    down_v_est: np.ndarray,
    down_v: np.ndarray,
    down_u: np.ndarray,
    sigma_v_rad: float,
    sigma_u_rad: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The gravity priors (U3) and their Jacobian, shapes (4,), (4, 7).

    ``r = (P_v^T (d_v' - d_v) / sigma_v, P_u^T (R d_v' - d_u) / sigma_u)`` with ``d_v'``
    the estimated down vector of v (``R d_v'`` is then u's) and ``P`` bases of the
    planes orthogonal to the given ``d_v``, ``d_u``. Parameters ``(w, d, b)``: the pose's
    5 (as :func:`pose_residuals_and_jacobian`) and ``d_v' <- normalize(d_v' + B' b)``,
    ``B' = tangent_basis(d_v')``; ``d(exp([w]_x) a) / dw = -[a]_x``.
    """
    Pv, Pu = tangent_basis(down_v), tangent_basis(down_u)
    Bd = tangent_basis(down_v_est)
    a = R_u_from_v @ down_v_est
    r = np.concatenate(
        [Pv.T @ (down_v_est - down_v) / sigma_v_rad, Pu.T @ (a - down_u) / sigma_u_rad]
    )
    J = np.zeros((4, 7))
    J[:2, 5:] = Pv.T @ Bd / sigma_v_rad
    J[2:, :3] = Pu.T @ (-skew(a)) / sigma_u_rad
    J[2:, 5:] = Pu.T @ R_u_from_v @ Bd / sigma_u_rad
    return r, J


def refine_upright(
    eta: float,
    t_L: np.ndarray,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    *,
    max_iterations: int,
    tolerance: float,
    min_sigma_px: float = 0.0,
) -> UprightRefinement:
    """Refine ``(eta, t_L)`` on the pixel Sampson error (LM, analytic Jacobian).

    ``covariance = sigma^2 (J^T J)^-1`` with ``sigma^2 = rss / (n - 3)`` (floored at
    ``min_sigma_px``): its ``[0, 0]`` entry is ``var(eta)`` in rad^2.
    """

    Kv_inv, Ku_inv_T = np.linalg.inv(K_v), np.linalg.inv(K_u).T

    def fn(s):  # upright_residuals_and_jacobian, the inverses of K taken once
        return upright_sampson(s[0], s[1], xh_v_px, xh_u_px, Kv_inv, Ku_inv_T, G_v, G_u)

    def retract(s, d):
        B = tangent_basis(s[1])
        t = s[1] + B @ d[1:]
        return (wrap(s[0] + d[0]), t / np.linalg.norm(t))

    t_L = np.asarray(t_L, dtype=np.float64) / np.linalg.norm(t_L)
    (eta, t_L), r, J, it = levenberg_marquardt((eta, t_L), fn, retract, max_iterations, tolerance)
    n = r.size
    sigma = max(math.sqrt(float(r @ r) / max(n - 3, 1)), min_sigma_px)
    cov = sigma**2 * safe_inverse(J.T @ J)
    R = G_u.T @ rot_z(eta) @ G_v
    return UprightRefinement(R, G_u.T @ t_L, float(eta), cov, sigma, r, it)


def _eta_of_state(R: np.ndarray, down_v_est: np.ndarray) -> float:
    """Yaw between the level frames of the estimated gravity: ``d_v'`` and ``R d_v'``.

    ``yaw_from_upright(G_u R G_v^T)`` with ``G = level_from_cam_from_down`` of each, from
    the forward and left rows alone (eta_variance_of_prior_state calls it 14 times a
    refinement); the checked functions where an axis is near the vertical.
    """
    R = np.asarray(R, dtype=np.float64)
    rows = []
    for d in (down_v_est, R @ down_v_est):
        ux, uy, uz = (-float(v) for v in d / np.linalg.norm(d))  # up
        fx, fy, fz = -uz * ux, -uz * uy, 1.0 - uz * uz  # e_z minus its part along up
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        if n < _MIN_FORWARD_NORM:
            return _eta_of_state_checked(R, down_v_est)
        fx, fy, fz = fx / n, fy / n, fz / n
        rows.append(((fx, fy, fz), (uy * fz - uz * fy, uz * fx - ux * fz, ux * fy - uy * fx)))
    (fv, lv), (fu, lu) = rows
    Rf, Rl = R @ fv, R @ lv
    m00, m01 = float(np.dot(fu, Rf)), float(np.dot(fu, Rl))
    m10, m11 = float(np.dot(lu, Rf)), float(np.dot(lu, Rl))
    return wrap(math.atan2(m10 - m01, m00 + m11))


_MIN_FORWARD_NORM = math.sin(math.radians(MIN_AXIS_ELEVATION_GAP_DEG))


def _eta_of_state_checked(R: np.ndarray, down_v_est: np.ndarray) -> float:
    """:func:`_eta_of_state` through the checked gravity functions (the reference)."""
    Gv = level_from_cam_from_down(down_v_est / np.linalg.norm(down_v_est))
    a = R @ down_v_est
    Gu = level_from_cam_from_down(a / np.linalg.norm(a))
    return yaw_from_upright(Gu @ R @ Gv.T)[0]


def _retract_prior_state(s, d):
    R, t, dv = s
    t = t + tangent_basis(t) @ d[3:5]
    dv = dv + tangent_basis(dv) @ d[5:7]
    return (exp_so3(d[:3]) @ R, t / np.linalg.norm(t), dv / np.linalg.norm(dv))


def refine_pose_gravity_prior(
    R_u_from_v: np.ndarray,
    t_u_from_v: np.ndarray,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    sigma_v_rad: float,
    sigma_u_rad: float,
    *,
    sigma_px: float,
    max_iterations: int,
    tolerance: float,
    min_sigma_px: float = 0.0,
    rounds: int = 3,
    cauchy_scale_px: float | None = None,
) -> UprightRefinement:
    """MAP refinement of the relative pose and of the gravity, with the gravity priors.

    Minimises ``sum rho(r_i / sigma_px) + |r_g|^2`` (:func:`gravity_prior_residuals_and_jacobian`)
    over ``(R_vu, t_vu, d_v')`` (7 DoF): the relative pose and the gravity of v, u's
    being ``R_vu d_v'``. ``eta`` is the yaw between the level frames of the estimated
    gravity (:func:`pipeline.geometry.gravity.level_from_cam_from_down` of ``d_v'`` and
    ``R d_v'``), a pure rotation about z, so a gravity error that the images can
    correct does not reach eta.

    Parameters
    ----------
    sigma_v_rad, sigma_u_rad : float
        Per-axis standard deviations of the given gravity vectors (> 0).
    sigma_px : float
        Initial pixel noise; re-estimated from the Sampson residuals between
        ``rounds`` solves (``rss / (n - 5)``, floored at ``min_sigma_px``).
    cauchy_scale_px : float, optional
        If given, ``rho`` is the Cauchy loss of that scale (iteratively reweighted,
        for a start that may hold outliers) and ``sigma_px`` is kept fixed;
        otherwise plain least squares.

    Returns
    -------
    UprightRefinement
        ``covariance`` is 7 x 7 (``(w, d, b)``); ``eta_rad`` as described.
    """
    d_v = down_from_level_from_cam(G_v)
    d_u = down_from_level_from_cam(G_u)
    sig_px = max(sigma_px, min_sigma_px)
    state = (
        np.asarray(R_u_from_v, dtype=np.float64),
        np.asarray(t_u_from_v) / np.linalg.norm(t_u_from_v),
        d_v.copy(),
    )
    weights = np.ones(xh_v_px.shape[0])
    if cauchy_scale_px is not None:
        r0, _ = pose_residuals_and_jacobian(state[0], state[1], xh_v_px, xh_u_px, K_v, K_u)
        weights = 1.0 / (1.0 + (r0 / cauchy_scale_px) ** 2)
    total_it = 0
    # Compiled (pipeline.two_view.refine_kernels): the residuals of
    # pose_residuals_and_jacobian, scaled by sqrt(w) / sigma_px, and of
    # gravity_prior_residuals_and_jacobian, with _retract_prior_state.
    common = (xh_v_px, xh_u_px, K_v, K_u, d_v, d_u, sigma_v_rad, sigma_u_rad)
    for _ in range(rounds):
        state, r_px, it = gravity_prior_lm(
            state, *common, np.sqrt(weights) / sig_px, max_iterations, tolerance
        )
        total_it += it
        if cauchy_scale_px is not None:
            weights = 1.0 / (1.0 + (r_px / cauchy_scale_px) ** 2)
            continue
        n = r_px.size
        new_sig = max(math.sqrt(float(r_px @ r_px) / max(n - 5, 1)), min_sigma_px)
        converged = abs(new_sig - sig_px) <= 0.01 * sig_px
        sig_px = new_sig
        if converged:
            break
    _, H, _, r_px = gravity_prior_normal_equations(state, *common, np.sqrt(weights) / sig_px)
    cov = safe_inverse(H)
    R, t, dv = state
    return UprightRefinement(
        R, t, float(_eta_of_state(R, dv)), cov, sig_px, r_px, total_it, down_v_est=dv
    )


def _eta_gradient_of_prior_state(ref: UprightRefinement, step: float = 1e-6) -> np.ndarray:
    """``d eta / d(w, d, b)`` of :func:`refine_pose_gravity_prior`, shape (7,).

    Central differences of the closed-form ``eta(R, d_v')`` along the retraction (a
    cheap function, not a refined quantity).
    """
    state = (ref.R_u_from_v, ref.t_u_from_v, ref.down_v_est)
    g = np.zeros(7)
    for k in range(7):
        d = np.zeros(7)
        d[k] = step
        sp = _retract_prior_state(state, d)
        sm = _retract_prior_state(state, -d)
        g[k] = wrap(_eta_of_state(sp[0], sp[2]) - _eta_of_state(sm[0], sm[2])) / (2 * step)
    return g


def eta_variance_of_prior_state(ref: UprightRefinement, step: float = 1e-6) -> float:
    """``g^T Cov g`` with ``g = d eta / d(w, d, b)`` of :func:`refine_pose_gravity_prior`."""
    g = _eta_gradient_of_prior_state(ref, step)
    return float(g @ ref.covariance @ g)


def _focal_share(H: np.ndarray, grad: np.ndarray, g: np.ndarray, focal_sigma: float) -> float:
    """``beta^2 (s_hat^2 + P)`` of (U7), rad^2.

    ``H``, ``grad``: the information and the cost gradient over the fit's parameters and,
    last, the focal log-scale ``s``; ``g = d eta / d params``.
    """
    if not focal_sigma > 0.0:
        return 0.0
    Hpp, hps, hss = H[:-1, :-1], H[:-1, -1], float(H[-1, -1])
    try:
        a = np.linalg.solve(Hpp, hps)
    except np.linalg.LinAlgError:
        return 0.0
    beta = -float(g @ a)
    P = 1.0 / (max(hss - float(hps @ a), 0.0) + 1.0 / focal_sigma**2)
    s_hat = -P * (float(grad[-1]) - float(a @ grad[:-1]))
    share = beta**2 * (s_hat**2 + P)
    return share if math.isfinite(share) else 0.0


def eta_focal_variance_of_prior_state(
    ref: UprightRefinement,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    sigma_v_rad: float,
    sigma_u_rad: float,
    focal_sigma: float,
) -> float:
    """The focal lengths' share of ``var(eta)`` for the gravity-prior fit (U7), rad^2.

    Information over ``(w, d, b, s)``: the inliers' Sampson errors with a common focal
    log-scale ``s`` (:func:`pipeline.two_view.refine.pose_focal_residuals_and_jacobian`,
    at the fit's pixel noise) plus the gravity priors (U3).
    """
    if not focal_sigma > 0.0:
        return 0.0
    R, t = ref.R_u_from_v, ref.t_u_from_v
    r, J = pose_focal_residuals_and_jacobian(R, t, 0.0, xh_v_px, xh_u_px, K_v, K_u)
    r, J = r / ref.sigma_px, J / ref.sigma_px
    rg, Jg = gravity_prior_residuals_and_jacobian(
        R,
        ref.down_v_est,
        down_from_level_from_cam(G_v),
        down_from_level_from_cam(G_u),
        sigma_v_rad,
        sigma_u_rad,
    )
    H = np.zeros((8, 8))
    cols = [0, 1, 2, 3, 4, 7]
    H[np.ix_(cols, cols)] = J.T @ J
    H[:7, :7] += Jg.T @ Jg
    grad = np.zeros(8)
    grad[cols] = J.T @ r
    grad[:7] += Jg.T @ rg
    return _focal_share(H, grad, _eta_gradient_of_prior_state(ref), focal_sigma)


def eta_focal_variance_of_upright(
    ref: UprightRefinement,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    focal_sigma: float,
    step: float = 1e-6,
) -> float:
    """The focal lengths' share of ``var(eta)`` for the upright fit (U7), rad^2.

    Information over ``(eta, d1, d2, s)`` of :func:`refine_upright`'s Sampson errors, the
    column of ``s`` (both focal lengths scaled by ``e^s``) by central differences.
    """
    if not focal_sigma > 0.0:
        return 0.0
    eta, t_L = ref.eta_rad, G_u @ ref.t_u_from_v
    r, J = upright_residuals_and_jacobian(eta, t_L, xh_v_px, xh_u_px, K_v, K_u, G_v, G_u)
    r_s = []
    for sgn in (1.0, -1.0):
        D = np.diag([math.exp(sgn * step), math.exp(sgn * step), 1.0])
        r_d, _ = upright_residuals_and_jacobian(
            eta, t_L, xh_v_px, xh_u_px, K_v @ D, K_u @ D, G_v, G_u
        )
        r_s.append(r_d)
    Ja = np.column_stack([J, (r_s[0] - r_s[1]) / (2.0 * step)]) / ref.sigma_px
    grad = Ja.T @ (r / ref.sigma_px)
    return _focal_share(Ja.T @ Ja, grad, np.array([1.0, 0.0, 0.0]), focal_sigma)


def eta_gravity_sensitivity(
    R_u_from_v: np.ndarray, G_v: np.ndarray, G_u: np.ndarray, step_rad: float = 1e-6
) -> tuple[float, float]:
    """Squared gradients of ``eta = yaw(G_u R G_v^T)`` w.r.t. each camera's gravity.

    Central differences over two orthogonal small rotations of each down vector
    (the error of a gravity vector is 2-D); ``var(eta) += sigma_v^2 g_v + sigma_u^2 g_u``
    is then the first-order effect of independent gravity errors (per axis sigma).
    A tilt error moves eta by about ``sigma * tan(pitch)`` (issue 5).
    """
    out = []
    for which in (0, 1):
        G = G_v if which == 0 else G_u
        d = down_from_level_from_cam(G)
        g2 = 0.0
        for b in tangent_basis(d).T:
            vals = []
            for sgn in (1.0, -1.0):
                dd = d + sgn * step_rad * b
                Gp = level_from_cam_from_down(dd / np.linalg.norm(dd))
                Gv, Gu = (Gp, G_u) if which == 0 else (G_v, Gp)
                vals.append(yaw_from_upright(Gu @ R_u_from_v @ Gv.T)[0])
            g2 += (wrap(vals[0] - vals[1]) / (2.0 * step_rad)) ** 2
        out.append(g2)
    return out[0], out[1]


def tilt_information_ratio(
    ref: UprightRefinement,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    sigma_v_rad: float,
    sigma_u_rad: float,
) -> float:
    """How well the images alone know the relative tilt, over the prior: ``kappa`` (U4).

    The relative tilt of the pose against the given gravity is
    ``rho = P_u^T (R_vu d_v - d_u)`` (2-vector; 0 for an upright pose). Its covariance from
    the images alone is ``D Cov(w) D^T``, ``D = -P_u^T [R_vu d_v]_x``, with ``Cov(w)`` the
    rotation block of ``sigma_px^2 (J^T J)^-1`` over the 5 pose parameters *and* a common
    focal-length log-scale ``s`` (:func:`pipeline.two_view.refine.pose_focal_residuals_and_jacobian`),
    so that no tilt information that needs exact focal lengths is counted. The prior's is
    ``(sigma_v^2 + sigma_u^2) I``. Returns ``sqrt(lambda_max(D Cov(w) D^T) / (sigma_v^2 +
    sigma_u^2))``: below 1 the images know the tilt better than the prior in every direction.
    """
    R, t = ref.R_u_from_v, ref.t_u_from_v
    _, J = pose_focal_residuals_and_jacobian(R, t, 0.0, xh_v_px, xh_u_px, K_v, K_u)
    cov = ref.sigma_px**2 * safe_inverse(J.T @ J)
    if not np.all(np.isfinite(cov)):
        return math.inf
    d_v, d_u = down_from_level_from_cam(G_v), down_from_level_from_cam(G_u)
    D = tangent_basis(d_u).T @ (-skew(R @ d_v))
    lam = float(np.linalg.eigvalsh(D @ cov[:3, :3] @ D.T)[-1])
    return math.sqrt(max(lam, 0.0) / (sigma_v_rad**2 + sigma_u_rad**2))


def upright_eta_gravity_variance(
    ref: UprightRefinement,
    xh_v_px: np.ndarray,
    xh_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    sigma_v_rad: float,
    sigma_u_rad: float,
    step_rad: float = 1e-6,
) -> float:
    """Variance of the upright fit's eta from the gravity errors, rad^2 (first order).

    The upright optimum ``theta* = (eta, t_L)`` of :func:`refine_upright` moves with the
    gravity ``g`` as ``d theta* / d g = -(J^T J)^-1 J^T J_g`` (implicit function theorem,
    Gauss-Newton), ``J_g`` the residuals' derivatives along two orthogonal turns of each
    down vector (central differences). Unlike :func:`eta_gravity_sensitivity` (the pose
    held fixed), the fit re-aligns the pose with the wrong gravity: on a near-affine pair
    it reads a relative tilt error as a turn about the vertical, 30 times the fixed-pose
    figure on the squirrel turntable pairs (median 4.6 rad/rad against 0.14).
    """
    eta, t_L = ref.eta_rad, G_u @ ref.t_u_from_v
    _, J = upright_residuals_and_jacobian(eta, t_L, xh_v_px, xh_u_px, K_v, K_u, G_v, G_u)
    cols, sig = [], []
    for which, G, s in ((0, G_v, sigma_v_rad), (1, G_u, sigma_u_rad)):
        d = down_from_level_from_cam(G)
        for b in tangent_basis(d).T:
            r2 = []
            for sgn in (1.0, -1.0):
                dd = d + sgn * step_rad * b
                Gp = level_from_cam_from_down(dd / np.linalg.norm(dd))
                Gv, Gu = (Gp, G_u) if which == 0 else (G_v, Gp)
                r2.append(
                    upright_residuals_and_jacobian(eta, t_L, xh_v_px, xh_u_px, K_v, K_u, Gv, Gu)[0]
                )
            cols.append((r2[0] - r2[1]) / (2.0 * step_rad))
            sig.append(s)
    dtheta = -safe_inverse(J.T @ J) @ (J.T @ np.column_stack(cols))  # (3, 4)
    return float(np.sum((dtheta[0] * np.asarray(sig)) ** 2))


# --- the route --------------------------------------------------------------------------


def _orient_translation(R, t, x_v, x_u, mask):
    """Pick the sign of t that puts more inliers in front of both cameras."""
    best_t, best_n = t, -1
    for cand in (t, -t):
        lv, lu = triangulation_depths(R, cand, x_v[mask], x_u[mask])
        n = int(np.count_nonzero((lv > 0) & (lu > 0)))
        if n > best_n:
            best_t, best_n = cand, n
    return best_t


def _select_inliers(R, t, epipolar_ok, x_v, x_u, noise_rad):
    """Matches under the Sampson threshold that triangulate in front of both cameras.

    A random match that happens to lie near its epipolar line usually triangulates
    behind a camera; kept, one such match moved eta by 0.07 deg (3 sigma) in the
    benchmark's pairs, so inliers must pass the cheirality test too.
    """
    if not epipolar_ok.any():
        return epipolar_ok
    t = _orient_translation(R, t, x_v, x_u, epipolar_ok)
    return epipolar_ok & in_front_mask(R, t, x_v, x_u, noise_rad)


@dataclass(frozen=True)
class UprightResult:
    """What :func:`estimate_upright` returns (internal to pipeline.two_view.route)."""

    refinement: UprightRefinement | None
    inlier_mask: np.ndarray
    ransac_iterations: int
    score: float
    eta_variance_rad2: float
    #: Inexact gravity: kappa of :func:`tilt_information_ratio` (NaN with exact gravity).
    tilt_information_ratio: float = math.nan
    #: The focal lengths' share (U7), included in ``eta_variance_rad2``.
    eta_focal_variance_rad2: float = 0.0


class _GravityPriorFit:
    """The gravity-prior refinement of one pair from a start pose, and its MAP cost.

    :meth:`refine` is step 3 of :func:`estimate_upright`: a robust pass on all matches,
    then least squares on the re-selected inliers (Sampson threshold, cheirality, and the
    deleted residuals of leverage). :meth:`best_of_yaw_starts` runs it from starts turned
    about the vertical and keeps the cheapest by the MAP cost (U6).

    Built from what :func:`estimate_upright` holds: all matches in homogeneous pixels
    (``xh_v, xh_u``) and normalized (``x_v, x_u``), the intrinsics, the *given* gravity's
    ``G_v, G_u`` and per-axis sigmas ``sv, su`` (rad), the inlier threshold ``thr`` (px) and
    the noise angle below which rays count as parallel (``noise_rad``).
    """

    def __init__(self, xh_v, xh_u, x_v, x_u, K_v, K_u, G_v, G_u, sv, su, thr, noise_rad):
        self.xh_v, self.xh_u, self.x_v, self.x_u = xh_v, xh_u, x_v, x_u
        self.K_v, self.K_u, self.G_v, self.G_u = K_v, K_u, G_v, G_u
        self.sv, self.su, self.thr, self.noise_rad = sv, su, thr, noise_rad
        self.Kv_inv, self.Ku_inv_T = np.linalg.inv(K_v), np.linalg.inv(K_u).T

    def _sampson(self, ref):
        F = self.Ku_inv_T @ skew(ref.t_u_from_v) @ ref.R_u_from_v @ self.Kv_inv
        return sampson_error_px(F, self.xh_v, self.xh_u)

    def _inliers(self, ref, r):
        return _select_inliers(
            ref.R_u_from_v, ref.t_u_from_v, np.abs(r) < self.thr, self.x_v, self.x_u, self.noise_rad
        )

    def refine(self, R, t, sigma_px, common):
        """``(ref, mask)`` of the refinement from the pose ``(R, t)``."""
        xh_v, xh_u, K_v, K_u = self.xh_v, self.xh_u, self.K_v, self.K_u
        args = (K_v, K_u, self.G_v, self.G_u, self.sv, self.su)
        # Robust pass on all matches from the start (the upright pose's inliers were
        # chosen with the given gravity), then least squares on the re-selected inliers.
        ref = refine_pose_gravity_prior(
            R, t, xh_v, xh_u, *args, sigma_px=sigma_px, cauchy_scale_px=self.thr, **common
        )
        mask = self._inliers(ref, ref.residuals_px)
        for _ in range(3):
            if mask.sum() < 8:
                break
            ref = refine_pose_gravity_prior(
                ref.R_u_from_v,
                ref.t_u_from_v,
                xh_v[mask],
                xh_u[mask],
                *args,
                sigma_px=ref.sigma_px,
                **common,
            )
            new_mask = self._inliers(ref, self._sampson(ref))
            r_in, J_in = pose_residuals_and_jacobian(
                ref.R_u_from_v, ref.t_u_from_v, xh_v[mask], xh_u[mask], K_v, K_u
            )
            Jp = np.hstack([J_in, np.zeros((J_in.shape[0], 2))]) / ref.sigma_px
            leverage = np.einsum("ni,ij,nj->n", Jp, ref.covariance, Jp)
            new_mask[np.flatnonzero(mask)[deleted_residuals_px(r_in, leverage) >= self.thr]] = False
            if new_mask.sum() < 8 or np.array_equal(new_mask, mask):
                break
            mask = new_mask
        return ref, mask

    def map_cost(self, ref, sigma_px):
        """(U6) of a refinement, in units of the pixel noise ``sigma_px``."""
        r = self._sampson(ref)
        mask = self._inliers(ref, r)
        rg, _ = gravity_prior_residuals_and_jacobian(
            ref.R_u_from_v,
            ref.down_v_est,
            down_from_level_from_cam(self.G_v),
            down_from_level_from_cam(self.G_u),
            self.sv,
            self.su,
        )
        trunc = float(np.sum(r[mask] ** 2)) + (r.size - int(mask.sum())) * self.thr**2
        return trunc / sigma_px**2 + float(rg @ rg)

    def best_of_yaw_starts(
        self, ref, mask, pts_v_px, pts_u_px, common, *, step_rad, starts, min_dchi2, search_samples
    ):
        """The refinement from ``eta + k step`` (``k = +-1 .. +-starts``) where it ends
        cheaper than ``ref`` by ``min_dchi2`` by (U6); else ``(ref, mask)`` unchanged.

        Each start is the upright pose with the given gravity at that yaw, its translation
        fitted as in (A1) (:func:`pipeline.two_view.ambiguity.translations_at_yaws`). The
        starts are screened by the cost after the robust pass alone; only the cheapest is
        refined to the end (:meth:`refine`), which halves the starts' time and moved the
        same pairs of configs/object_ring_48.yaml.
        """
        sigma_px = max(ref.sigma_px, common["min_sigma_px"], 1e-6)
        k = np.concatenate([-np.arange(starts, 0, -1), np.arange(1, starts + 1)])
        etas = ref.eta_rad + k * step_rad
        ts = translations_at_yaws(
            pts_v_px,
            pts_u_px,
            self.K_v,
            self.K_u,
            self.G_v,
            self.G_u,
            etas,
            ref.t_u_from_v,
            threshold_px=self.thr,
            search_samples=search_samples,
        )
        args = (self.K_v, self.K_u, self.G_v, self.G_u, self.sv, self.su)
        screened = None
        for eta, t in zip(etas, ts, strict=True):
            R = self.G_u.T @ rot_z(float(eta)) @ self.G_v
            cand = refine_pose_gravity_prior(
                R, t, self.xh_v, self.xh_u, *args, sigma_px=ref.sigma_px,
                cauchy_scale_px=self.thr, **common,
            )  # fmt: skip
            cost = self.map_cost(cand, sigma_px)
            if screened is None or cost < screened[0]:
                screened = (cost, cand)
        if screened is None:
            return ref, mask
        cand, cand_mask = self.refine(
            screened[1].R_u_from_v, screened[1].t_u_from_v, ref.sigma_px, common
        )
        if cand_mask.sum() < 8 or not (
            self.map_cost(cand, sigma_px) < self.map_cost(ref, sigma_px) - min_dchi2
        ):
            return ref, mask
        return cand, cand_mask


def estimate_upright(
    pts_v_px: np.ndarray,
    pts_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    config,
    *,
    gravity_sigma_v_rad: float = 0.0,
    gravity_sigma_u_rad: float = 0.0,
    focal_sigma: float = 0.0,
    rng: np.random.Generator,
) -> UprightResult:
    """Route 3: upright 3-point RANSAC, Sampson refinement, gravity prior if inexact.

    Step 1: level bearings ``b = G x``; RANSAC with :func:`upright_3pt`. With
    ``config.sample_cheirality`` a hypothesis is kept only if, for one sign of
    ``t_L``, its three sample points triangulate in front of both cameras (points
    without parallax exempt, :func:`pipeline.two_view.epipolar.in_front_mask`): this removes
    the twisted pair ``(eta + pi, t_L = e_z)``, which fits a near-zero baseline as
    well as the truth (the +-pi flip of issue 5's Known traps) but puts the points
    behind one camera, and still accepts cameras facing each other. Step 2:
    :func:`refine_upright` on the inliers, inliers re-selected (Sampson threshold and
    cheirality) until they settle. Step 3, only
    when ``hypot(sigma_v, sigma_u) > config.exact_gravity_sigma_rad``:
    :func:`refine_pose_gravity_prior` from the upright pose, inliers re-selected with
    the plain threshold. The RANSAC threshold is inflated by
    ``config.gravity_threshold_factor * f * sigma`` in that case so that gravity
    error does not turn inliers into outliers.

    Parameters
    ----------
    config : pipeline.config.TwoViewConfig
    """
    n = pts_v_px.shape[0]
    x_v = normalized_from_pixel(pts_v_px, K_v)
    x_u = normalized_from_pixel(pts_u_px, K_u)
    xh_v, xh_u = homogeneous(pts_v_px), homogeneous(pts_u_px)
    b_v, b_u = x_v @ G_v.T, x_u @ G_u.T
    Kv_inv, Ku_inv_T = np.linalg.inv(K_v), np.linalg.inv(K_u).T
    sigma_g = math.hypot(gravity_sigma_v_rad, gravity_sigma_u_rad)
    exact = sigma_g <= config.exact_gravity_sigma_rad
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    thr = config.ransac_threshold_px
    thr_ransac = thr if exact else thr + config.gravity_threshold_factor * f_mean * sigma_g
    noise_rad = thr / f_mean  # rays closer than this have no known depth sign

    def solver(idx):
        return upright_3pt(b_v[idx], b_u[idx])

    def sample_in_front(model, idx):
        eta, t = model
        Rz = rot_z(eta)
        return any(in_front_mask(Rz, tt, b_v[idx], b_u[idx], noise_rad).all() for tt in (t, -t))

    def residuals(model):
        eta, t = model
        F = Ku_inv_T @ upright_essential(eta, t, G_v, G_u) @ Kv_inv
        return sampson_error_px(F, xh_v, xh_u)

    A_v = Ku_inv_T @ G_u.T  # F = A_v [t]_x Rz(eta) B_v
    B_v = G_v @ Kv_inv

    def batch_solver(samples):
        eta, t, rows = upright_3pt_batch(b_v[samples], b_u[samples])
        return list(zip(eta.tolist(), t, strict=True)), rows

    def batch_residuals(models):
        return sampson_error_batch_px(upright_fundamentals(models, A_v, B_v), xh_v, xh_u)

    res = ransac(
        n,
        3,
        solver,
        residuals,
        batch_size=config.ransac_batch_size,
        batch_solver=batch_solver,
        batch_residuals=batch_residuals,
        threshold=thr_ransac,
        confidence=config.ransac_confidence,
        max_iterations=config.ransac_max_iterations,
        min_iterations=config.ransac_min_iterations,
        rng=rng,
        accept=sample_in_front if config.sample_cheirality else None,
    )
    if res.model is None or res.inlier_mask.sum() < 3:
        return UprightResult(None, np.zeros(n, dtype=bool), res.iterations, res.score, math.inf)
    mask = res.inlier_mask
    eta, t_L = res.model
    ref = None
    # With inexact gravity one upright pass only seeds the gravity-prior refinement.
    for _ in range(3 if exact else 1):
        ref = refine_upright(
            eta,
            t_L,
            xh_v[mask],
            xh_u[mask],
            K_v,
            K_u,
            G_v,
            G_u,
            max_iterations=config.refine_max_iterations,
            tolerance=config.refine_tolerance,
            min_sigma_px=config.min_pixel_sigma_px,
        )
        eta, t_L = ref.eta_rad, G_u @ ref.t_u_from_v
        new_mask = _select_inliers(
            ref.R_u_from_v,
            ref.t_u_from_v,
            np.abs(residuals((eta, t_L))) < thr_ransac,
            x_v,
            x_u,
            noise_rad,
        )
        r_in, J_in = upright_residuals_and_jacobian(
            eta, t_L, xh_v[mask], xh_u[mask], K_v, K_u, G_v, G_u
        )
        leverage = np.einsum("ni,ij,nj->n", J_in, ref.covariance, J_in) / ref.sigma_px**2
        new_mask[np.flatnonzero(mask)[deleted_residuals_px(r_in, leverage) >= thr_ransac]] = False
        if new_mask.sum() < 3 or np.array_equal(new_mask, mask):
            break
        mask = new_mask
    var_eta = float(ref.covariance[0, 0])
    kappa = math.nan
    seed_ref = ref
    starts_ran = False
    if not exact:
        # A zero sigma next to a non-zero one: floor it (a near-hard prior).
        sv = max(gravity_sigma_v_rad, config.gravity_sigma_floor_rad)
        su = max(gravity_sigma_u_rad, config.gravity_sigma_floor_rad)
        common = dict(
            max_iterations=config.refine_max_iterations,
            tolerance=config.refine_tolerance,
            min_sigma_px=config.min_pixel_sigma_px,
        )
        fit = _GravityPriorFit(xh_v, xh_u, x_v, x_u, K_v, K_u, G_v, G_u, sv, su, thr, noise_rad)
        ref, mask = fit.refine(ref.R_u_from_v, ref.t_u_from_v, ref.sigma_px, common)
        # The starts only where enough matches back the pair: with tens of inliers the
        # truncated costs of two basins differ by which few matches fall under the
        # threshold, and the cheaper was the wrong one as often as not (U6).
        if config.gravity_yaw_starts > 0 and mask.sum() >= config.gravity_yaw_start_min_inliers:
            starts_ran = True
            ref, mask = fit.best_of_yaw_starts(
                ref,
                mask,
                pts_v_px,
                pts_u_px,
                common,
                step_rad=math.radians(config.gravity_yaw_start_step_deg),
                starts=config.gravity_yaw_starts,
                min_dchi2=config.gravity_yaw_start_min_dchi2,
                search_samples=config.ambiguity_search_samples,
            )
        var_eta = eta_variance_of_prior_state(ref)
        xm_v, xm_u = xh_v[mask], xh_u[mask]
        kappa = tilt_information_ratio(ref, xm_v, xm_u, K_v, K_u, G_v, G_u, sv, su)
        use_given = not kappa < config.tilt_information_ratio_max
        if (use_given or config.prior_sigma_from_given_fit) and mask.sum() >= 3:
            # eta from the given gravity on these inliers, plus the gravity's share (U4).
            up = refine_upright(
                seed_ref.eta_rad,
                G_u @ seed_ref.t_u_from_v,
                xm_v,
                xm_u,
                K_v,
                K_u,
                G_v,
                G_u,
                max_iterations=config.refine_max_iterations,
                tolerance=config.refine_tolerance,
                min_sigma_px=config.min_pixel_sigma_px,
            )
            var_g = upright_eta_gravity_variance(up, xm_v, xm_u, K_v, K_u, G_v, G_u, sv, su)
            var_given = float(up.covariance[0, 0]) + var_g
            if use_given:
                # The images cannot tell the relative tilt without trusting the focal
                # lengths: the given gravity's fit is the measurement.
                ref, var_eta = up, var_given
            elif not var_eta >= var_given and not starts_ran:
                # The prior's covariance is the curvature of the basin it landed in; on
                # near-affine pairs the cost is flat along a curved eta-tilt valley, so it
                # can claim 0.05 deg where eta is off by 8 (U5). Where the starts searched
                # the valley (U6) that covariance is the true basin's.
                var_eta = var_given
    var_focal = 0.0
    if focal_sigma > 0.0 and mask.sum() >= 4:
        if ref.down_v_est is None:
            var_focal = eta_focal_variance_of_upright(
                ref, xh_v[mask], xh_u[mask], K_v, K_u, G_v, G_u, focal_sigma
            )
        else:
            var_focal = eta_focal_variance_of_prior_state(
                ref, xh_v[mask], xh_u[mask], K_v, K_u, G_v, G_u, sv, su, focal_sigma
            )
    t = _orient_translation(ref.R_u_from_v, ref.t_u_from_v, x_v, x_u, mask)
    ref = dataclasses.replace(ref, t_u_from_v=t)
    return UprightResult(
        ref, mask, res.iterations, res.score, var_eta + var_focal, kappa, var_focal
    )
