"""Stage 3: the relative pose of a matched pair and its yaw measurement (issue 5).

One interface over three routes (``TwoViewConfig.route``):

* ``"upright"`` (default): gravity-aware 3-point solver in RANSAC, Sampson refinement of
  ``(eta, t)``, and with inexact gravity the full pose refined with the gravity prior
  (:mod:`pipeline.two_view.upright`);
* ``"five-point"``: OpenCV USAC/MAGSAC + ``recoverPose`` (:mod:`pipeline.two_view.essential`),
  then (``five_point_refine``) the pose polished on the Sampson error of its inliers;
* ``"eight-point"``: the normalised eight-point algorithm in RANSAC, the route the
  paper names (Sec. 4, eq. 8, ref. [14]) (:mod:`pipeline.two_view.essential`), then
  (``eight_point_refine``) the pose refined on the Sampson error of its inliers, the
  inliers re-selected between rounds (Hartley-Zisserman Algorithm 11.4).

Each route gives ``R_vu`` (``p_u = R_vu p_v + t_vu``, CONVENTIONS.md); the yaw
measurement of the edge (s, t) = (v, u) is the yaw of the gravity-aligned
``M = G_u R_vu G_v^T`` (paper eq. 9: ``M = R(eta_vu)``, ``eta_vu = theta_v - theta_u``).

Deviation: for the upright route with inexact gravity (``gravity_sigma_*_rad > 0``)
``eta_rad`` is not the alignment with the *given* ``G_v``, ``G_u`` but with the gravity
re-estimated jointly with the pose (:func:`pipeline.two_view.upright.refine_pose_gravity_prior`),
which the images correct in part; ``residual_tilt_rad`` still uses the given G's (and
is 0 where U4 below keeps the given gravity: the pose is then upright).
On the benchmark pairs with 0.5 deg of gravity noise and noise-free pixels this cut
the std of the eta error from 0.11 deg (given G's) to 0.03 deg (re-measured: 0.078 to
0.033 deg over 60 pairs, one pair with a 4.6 deg error left out; the same before and
after the tilt test below). With ``two_view.tilt_information_ratio_max`` at 1 (off by
default: pipeline/config.py says why), only where the images can tell the relative tilt
without trusting the focal lengths (upright.py, eq. U4): otherwise (near-affine pairs) eta is the
upright fit with the given gravity, its variance plus the gravity's share through that
fit. On the squirrel turntable with exact gravity stated as 0.3 deg (``camnet calibrate
realdata/voxelcarving_squirrel36 --cameras <0.3 deg> --refine none``) the per-edge error
mean went from -1.47 to -0.24 deg, |z| > 5 from 42 edges to 0, two-step yaw RMS from 5.74
to 0.76 deg (31 of 36 cameras: the honest sigmas, about 2 deg, exceed
``verify.max_eta_sigma_deg`` on some edges; with 4 deg, 36 of 36 and 0.46 deg against
0.45 deg with the gravity stated exact); with the gravity really 0.3 deg off, 5.74 to
1.31 deg (33 of 36; 1.26 deg and 36 of 36 with 4 deg; stated exact: 1.94 deg).
Figures and commands: ``benchmarks/results/two-view/near-affine/README.md``.

Its uncertainty ``eta_sigma_rad`` is first order: for the upright route with exact
gravity ``var(eta)`` is the ``[0, 0]`` entry of ``sigma_px^2 (J^T J)^-1`` of the
refinement, with inexact gravity ``g^T H^-1 g`` over the 7 parameters of the
gravity-prior refinement (pose and gravity; ``g = d eta / d params``; the cheapest of
the refinements from yaw starts, upright.py eq. U6), raised to the given gravity's fit's
(upright.py eq. U5: that covariance describes only the basin the refinement landed in),
or where U4 keeps
the given gravity that ``[0, 0]`` entry plus the gravity's share through the upright fit
(:func:`pipeline.two_view.upright.upright_eta_gravity_variance`); for the other
routes the 5-DoF Sampson Jacobian is evaluated at the estimate on its inliers and
``var(eta) = j^T Cov(w) j`` with ``j`` the row of ``G_u`` along up, plus the given
gravity noise through the extraction (``sigma^2 tan^2(pitch)`` per camera,
:func:`pipeline.two_view.upright.eta_gravity_sensitivity`). On the benchmark pairs the RMS of
``error / eta_sigma`` is 1.0-1.2 for the upright and five-point routes; for
eight-point it was 1.3-1.6 while that route stopped at the algebraic fit, which is
not the Sampson optimum the covariance describes, and is 0.6-1.2 since its
refinement (``test_eight_point_eta_sigma_is_calibrated``).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from pipeline.config import CamnetConfig, TwoViewConfig
from pipeline.errors import ConfigError, InputError
from pipeline.geometry.gravity import (
    align_relative_rotation,
    down_from_level_from_cam,
    level_from_cam_from_down,
)
from pipeline.geometry.yaw import yaw_from_upright
from pipeline.two_view.ambiguity import yaw_profile
from pipeline.two_view.epipolar import (
    essential_from_pose,
    fundamental_from_essential,
    homogeneous,
    in_front_mask,
    sampson_error_px,
)
from pipeline.two_view.essential import (
    estimate_essential_eight_point,
    estimate_essential_five_point,
)
from pipeline.two_view.refine import deleted_residuals_px, pose_residuals_and_jacobian, refine_pose
from pipeline.two_view.refine import safe_inverse as _safe_inverse
from pipeline.two_view.types import TwoViewInfo, TwoViewYaw
from pipeline.two_view.upright import estimate_upright, eta_gravity_sensitivity

__all__ = ["ROUTES", "estimate_relative_yaw"]

logger = logging.getLogger(__name__)

ROUTES = ("upright", "five-point", "eight-point")

#: Points per minimal sample of each route.
_MIN_POINTS = {"upright": 3, "five-point": 5, "eight-point": 8}


def _refine_with_leverage(R, t, mask, xh_v, xh_u, K_v, K_u, config):
    """Refine ``(R, t)`` on the Sampson error of the ``mask`` matches (:func:`refine_pose`).

    Returns ``(R, t, iterations, deleted)``: ``deleted`` (px) are the leave-one-out residuals
    of those matches (their residual divided by ``1 - leverage``), which expose wrong matches
    that pulled the fit onto themselves.
    """
    ref = refine_pose(
        R,
        t,
        xh_v[mask],
        xh_u[mask],
        K_v,
        K_u,
        max_iterations=config.refine_max_iterations,
        tolerance=config.refine_tolerance,
        min_sigma_px=config.min_pixel_sigma_px,
    )
    R, t = ref.R_u_from_v, ref.t_u_from_v
    _, J = pose_residuals_and_jacobian(R, t, xh_v[mask], xh_u[mask], K_v, K_u)
    h = np.einsum("ni,ij,nj->n", J, ref.covariance, J) / ref.sigma_px**2
    return R, t, ref.iterations, deleted_residuals_px(ref.residuals_px, h)


def _check_points(name: str, pts) -> np.ndarray:
    a = np.asarray(pts)
    if a.ndim != 2 or a.shape[1] != 2:
        raise InputError(f"{name} must have shape (N, 2), got {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise InputError(f"{name} must be numeric, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or inf")
    return a


def _check_K(name: str, K) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError(f"{name} must be a finite (3, 3) camera matrix, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise InputError(f"{name} must have fx, fy > 0 and last row (0, 0, 1), got {K.tolist()}")
    return K


def _check_G(name: str, G) -> np.ndarray:
    G = np.asarray(G, dtype=np.float64)
    if G.shape != (3, 3) or not np.all(np.isfinite(G)):
        raise InputError(f"{name} must be a finite (3, 3) rotation, got shape {G.shape}")
    if not np.allclose(G @ G.T, np.eye(3), atol=1e-6) or np.linalg.det(G) < 0:
        raise InputError(f"{name} is not a rotation matrix (G G^T != I or det < 0)")
    return G


def _check_sigma(name: str, value) -> float:
    s = float(value)
    if not math.isfinite(s) or s < 0:
        raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
    return s


def _failure(route: str, n: int, decision: str, iterations: int = 0, score: float = math.nan):
    info = TwoViewInfo(
        route=route,
        ok=False,
        decision=decision,
        inlier_mask=np.zeros(n, dtype=bool),
        num_inliers=0,
        inlier_ratio=0.0,
        ransac_iterations=iterations,
        score=score,
    )
    return None, info


def _pose_eta_variance(R, t, xh_v, xh_u, K_v, K_u, G_u, min_sigma_px: float) -> float:
    """``j^T Cov(w) j`` from the 5-DoF Sampson Gauss-Newton Hessian at (R, t)."""
    r, J = pose_residuals_and_jacobian(R, t, xh_v, xh_u, K_v, K_u)
    sigma2 = max(float(r @ r) / max(r.size - 5, 1), min_sigma_px**2)
    cov = sigma2 * _safe_inverse(J.T @ J)
    j = G_u[2, :]
    return float(j @ cov[:3, :3] @ j)


def _refine_with_reselection(R, t, mask, xh_v, xh_u, K_v, K_u, config: TwoViewConfig):
    """Eight-point route, last step: ``(R, t)`` polished on the Sampson error ([HZ]).

    Hartley and Zisserman's Algorithm 11.4 (*Multiple View Geometry*, 2nd ed.,
    Sec. 11.6), steps (iv) and (v): re-estimate the model from all its inliers by
    minimising the Sampson error ([HZ] eq. 11.9; Levenberg-Marquardt over the 5 DoF
    of ``(R, t)``, :func:`pipeline.two_view.refine.refine_pose`), then re-select the inliers
    among all matches (Sampson error below ``ransac_threshold_px`` and in front of
    both cameras) and repeat until the set is stable, at most
    ``eight_point_refine_rounds`` times. The algebraic eight-point fit is not the
    Sampson optimum: on plane-dominated pairs it is off by 0.2-0.9 deg of rotation
    and its inlier set misses up to a third of the true inliers, which the
    re-selection brings back. A match whose leave-one-out residual (leverage,
    :func:`pipeline.two_view.refine.deleted_residuals_px`) exceeds the threshold is dropped
    for good, as on the five-point route.

    Returns ``(R, t, mask, iterations)``.
    """
    thr = config.ransac_threshold_px
    x_v = xh_v @ np.linalg.inv(K_v).T
    x_u = xh_u @ np.linalg.inv(K_u).T
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    banned = np.zeros(mask.shape, dtype=bool)
    total = 0
    for _ in range(config.eight_point_refine_rounds):
        R, t, its, deleted = _refine_with_leverage(R, t, mask, xh_v, xh_u, K_v, K_u, config)
        total += its
        banned[np.flatnonzero(mask)[deleted >= thr]] = True
        F = fundamental_from_essential(essential_from_pose(R, t), K_v, K_u)
        new = (np.abs(sampson_error_px(F, xh_v, xh_u)) < thr) & ~banned
        new &= in_front_mask(R, t, x_v, x_u, thr / f_mean)
        if new.sum() <= 5 or np.array_equal(new, mask):
            break
        mask = new
    return R, t, mask, total


def _profile(route, res, R, t, rms_px, pts_v, pts_u, K_v, K_u, G_v, G_u, config):
    """The yaw profile of the estimate (:func:`pipeline.two_view.ambiguity.yaw_profile`).

    The profile is of the upright model, so it is taken about the gravity that makes the
    estimate upright: for the gravity-prior refinement its estimated gravity, for the
    other routes v's given gravity and u's as ``R_vu`` carries it (with exact gravity
    both are the given gravity).
    """
    if route == "upright" and res.refinement.down_v_est is not None:
        d_v = res.refinement.down_v_est
        G_v = level_from_cam_from_down(d_v / np.linalg.norm(d_v))
    d_u = R @ down_from_level_from_cam(G_v)
    G_u = level_from_cam_from_down(d_u / np.linalg.norm(d_u))
    eta_up = yaw_from_upright(G_u @ R @ G_v.T)[0]
    sigma_px = res.refinement.sigma_px if route == "upright" else rms_px
    n = len(pts_v)
    # An even subsample bounds the cost; the costs are sums over matches, so scale them.
    keep = np.linspace(0, n - 1, min(n, config.ambiguity_max_points)).round().astype(int)
    prof = yaw_profile(
        pts_v[keep],
        pts_u[keep],
        K_v,
        K_u,
        G_v,
        G_u,
        eta_up,
        t,
        sigma_px=max(float(sigma_px), config.min_pixel_sigma_px),
        threshold_px=config.ransac_threshold_px,
        range_rad=math.radians(config.ambiguity_range_deg),
        step_rad=math.radians(config.ambiguity_step_deg),
        search_samples=config.ambiguity_search_samples,
    )
    return dataclasses.replace(prof, dchi2=prof.dchi2 * (n / keep.size))


def estimate_relative_yaw(
    pts_v_px,
    pts_u_px,
    K_v,
    K_u,
    G_v,
    G_u,
    config: TwoViewConfig | CamnetConfig,
    *,
    gravity_sigma_v_rad: float = 0.0,
    gravity_sigma_u_rad: float = 0.0,
    focal_sigma_v: float | None = None,
    focal_sigma_u: float | None = None,
) -> tuple[TwoViewYaw | None, TwoViewInfo]:
    """Relative pose and yaw measurement ``eta_vu`` of one matched pair of views.

    Parameters
    ----------
    pts_v_px, pts_u_px : (N, 2) float64
        Undistorted pixel coordinates (``cv2.undistortPoints(..., P=K)``) of the
        matched keypoints; row i of both is one match; v is the edge's source.
    K_v, K_u : (3, 3)
        Camera matrices (the ``P`` used to undistort).
    G_v, G_u : (3, 3)
        ``R_level_from_cam`` of each camera (``pipeline.geometry.gravity``).
    config : TwoViewConfig or CamnetConfig
        Route and thresholds (a ``CamnetConfig`` is read at ``.two_view``).
    gravity_sigma_v_rad, gravity_sigma_u_rad : float, keyword-only
        Per-axis standard deviation of each camera's gravity direction, radians.
        Zero means exact (the upright model is then imposed exactly).
    focal_sigma_v, focal_sigma_u : float or None, keyword-only
        Relative standard deviation of each camera's focal lengths (0.02: 2 %); None:
        ``config.focal_sigma_percent``. The upright route adds their share to ``var(eta)``
        (:mod:`pipeline.two_view.upright`, eq. U7), for the pair's larger one.

    Returns
    -------
    model : TwoViewYaw or None
        None when the pair fails (then ``info.decision`` says why).
    info : TwoViewInfo

    Raises
    ------
    InputError
        On arrays of the wrong shape or values (NaN, a K or G that is not one).
    ConfigError
        On an unknown route.

    Examples
    --------
    A level pair 0.3 rad apart in yaw, looking at a wall of points:

    >>> from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
    >>> from pipeline.geometry.rotation import rot_z
    >>> rng = np.random.default_rng(1)
    >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> G = level_from_cam_from_tilt_roll(0.0, 0.0)
    >>> X_v = rng.uniform([-3, -2, 6], [3, 2, 12], (60, 3))   # points in camera v
    >>> R_vu = G.T @ rot_z(0.3) @ G                           # theta_v - theta_u = 0.3
    >>> X_u = X_v @ R_vu.T + [0.5, 0.0, 0.1]
    >>> px = lambda X: X[:, :2] / X[:, 2:] * 500 + [320, 240]
    >>> model, info = estimate_relative_yaw(px(X_v), px(X_u), K, K, G, G, TwoViewConfig())
    >>> info.ok, info.num_inliers, round(model.eta_rad, 9)
    (True, 60, 0.3)
    """
    if isinstance(config, CamnetConfig):
        config = config.two_view
    route = config.route
    if route not in ROUTES:
        raise ConfigError(f"two_view.route {route!r} is not one of {', '.join(ROUTES)}")
    pts_v = _check_points("pts_v_px", pts_v_px)
    pts_u = _check_points("pts_u_px", pts_u_px)
    if pts_v.shape != pts_u.shape:
        raise InputError(
            f"pts_v_px and pts_u_px must have the same shape, got {pts_v.shape} and {pts_u.shape}"
        )
    K_v, K_u = _check_K("K_v", K_v), _check_K("K_u", K_u)
    G_v, G_u = _check_G("G_v", G_v), _check_G("G_u", G_u)
    sv = _check_sigma("gravity_sigma_v_rad", gravity_sigma_v_rad)
    su = _check_sigma("gravity_sigma_u_rad", gravity_sigma_u_rad)
    default_focal = config.focal_sigma_percent / 100.0
    fv = _check_sigma("focal_sigma_v", default_focal if focal_sigma_v is None else focal_sigma_v)
    fu = _check_sigma("focal_sigma_u", default_focal if focal_sigma_u is None else focal_sigma_u)
    n = pts_v.shape[0]
    need = max(config.min_matches, _MIN_POINTS[route])
    if n < need:
        return _failure(route, n, f"too few matches: {n} < {need}")
    rng = np.random.default_rng(config.seed)
    xh_v, xh_u = homogeneous(pts_v), homogeneous(pts_u)
    refine_iterations = 0
    var_focal = 0.0  # the focal share (upright route only, upright.py U7)

    if route == "upright":
        res = estimate_upright(
            pts_v,
            pts_u,
            K_v,
            K_u,
            G_v,
            G_u,
            config,
            gravity_sigma_v_rad=sv,
            gravity_sigma_u_rad=su,
            focal_sigma=max(fv, fu),
            rng=rng,
        )
        if res.refinement is None:
            return _failure(route, n, "degenerate: no upright hypothesis", res.ransac_iterations)
        R, t = res.refinement.R_u_from_v, res.refinement.t_u_from_v
        mask, iterations, score = res.inlier_mask, res.ransac_iterations, res.score
        var_eta = res.eta_variance_rad2
        var_focal = res.eta_focal_variance_rad2
        refine_iterations = res.refinement.iterations
    else:
        if route == "five-point":
            R, t, res = estimate_essential_five_point(
                pts_v,
                pts_u,
                K_v,
                K_u,
                threshold_px=config.ransac_threshold_px,
                confidence=config.ransac_confidence,
                max_iterations=config.ransac_max_iterations,
            )
        else:
            R, t, res = estimate_essential_eight_point(
                pts_v,
                pts_u,
                K_v,
                K_u,
                threshold_px=config.ransac_threshold_px,
                confidence=config.ransac_confidence,
                max_iterations=config.ransac_max_iterations,
                min_iterations=config.ransac_min_iterations,
                rng=rng,
                score=config.eight_point_score,
                batch_size=config.eight_point_batch_size,
                preview_points=config.eight_point_preview_points,
                preview_z=config.eight_point_preview_z,
                refit_rounds=config.eight_point_refit_rounds,
                lo_max_iterations=config.eight_point_lo_max_iterations,
                lo_tolerance=config.refine_tolerance,
                lo_rounds=config.eight_point_lo_rounds,
            )
        if R is None:
            return _failure(route, n, "degenerate: no essential matrix", res.iterations)
        mask, iterations, score = res.inlier_mask, res.iterations, res.score
        if route == "five-point" and config.five_point_refine and mask.sum() > 5:
            for _ in range(3):
                R, t, its, deleted = _refine_with_leverage(R, t, mask, xh_v, xh_u, K_v, K_u, config)
                refine_iterations += its
                # Drop wrong matches that pulled the fit onto themselves (leverage).
                bad = deleted >= config.ransac_threshold_px
                if not bad.any() or mask.sum() - bad.sum() <= 5:
                    break
                mask = mask.copy()
                mask[np.flatnonzero(mask)[bad]] = False
        if route == "eight-point" and config.eight_point_refine and mask.sum() > 5:
            R, t, mask, it = _refine_with_reselection(R, t, mask, xh_v, xh_u, K_v, K_u, config)
            refine_iterations += it
        var_eta = math.inf
        if mask.sum() > 5:
            var_eta = _pose_eta_variance(
                R, t, xh_v[mask], xh_u[mask], K_v, K_u, G_u, config.min_pixel_sigma_px
            )
            gv, gu = eta_gravity_sensitivity(R, G_v, G_u)
            var_eta += sv**2 * gv + su**2 * gu

    num_inliers = int(mask.sum())
    F = fundamental_from_essential(essential_from_pose(R, t), K_v, K_u)
    r = sampson_error_px(F, xh_v[mask], xh_u[mask])
    rms = float(np.sqrt(np.mean(r**2))) if num_inliers else math.nan
    eta, tilt = yaw_from_upright(align_relative_rotation(R, G_v, G_u))
    if route == "upright":
        # With inexact gravity the refinement also estimates the gravity; eta is then
        # the yaw between the level frames of the estimated gravity (the given G's
        # still give the residual tilt, the quality signal). With exact gravity both
        # are the same number.
        eta = res.refinement.eta_rad
    ok = num_inliers >= config.min_inliers
    decision = "" if ok else f"too few inliers: {num_inliers} < {config.min_inliers}"
    info = TwoViewInfo(
        route=route,
        ok=ok,
        decision=decision,
        inlier_mask=mask,
        num_inliers=num_inliers,
        inlier_ratio=num_inliers / n,
        ransac_iterations=iterations,
        score=float(score),
        sampson_rms_px=rms,
        refine_iterations=refine_iterations,
    )
    if not ok:
        return None, info
    profile = None
    if config.ambiguity_check:
        up = res if route == "upright" else None
        profile = _profile(route, up, R, t, rms, pts_v, pts_u, K_v, K_u, G_v, G_u, config)
    model = TwoViewYaw(
        R_u_from_v=np.asarray(R, dtype=np.float64),
        t_u_from_v=np.asarray(t, dtype=np.float64).ravel(),
        eta_rad=float(eta),
        residual_tilt_rad=float(tilt),
        eta_sigma_rad=float(math.sqrt(var_eta)) if math.isfinite(var_eta) else math.inf,
        yaw_profile=profile,
        eta_sigma_focal_rad=float(math.sqrt(var_focal)),
    )
    logger.debug("%s: %d/%d inliers, eta %.5f rad", route, num_inliers, n, eta)
    return model, info
