"""What the two-view routes return: the relative yaw of a pair and its diagnostics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.two_view.ambiguity import YawProfile

__all__ = [
    "TwoViewInfo",
    "TwoViewYaw",
]


# --- features, matches, two-view geometry (produced by the front end) --------------


@dataclass(frozen=True)
class TwoViewYaw:
    """The relative pose of a pair of views and its yaw measurement (issue 5, stage 3).

    Edge orientation (s, t) = (v, u): ``eta_rad`` measures ``theta_v - theta_u``
    (paper eq. 1, CONVENTIONS.md "Relative rotations from images").

    Attributes
    ----------
    R_u_from_v : (3, 3) float64
        ``R_vu``: maps camera-v optical coordinates to camera-u optical coordinates,
        ``p_u = R_vu p_v + t_vu`` (what ``cv2.recoverPose(E, pts_v, pts_u, K)`` returns).
    t_u_from_v : (3,) float64
        Unit translation direction ``t_vu`` in camera-u optical coordinates (scale unknown).
    eta_rad : float
        Yaw of the gravity-aligned ``M = G_u R_vu G_v^T``, in ``[-pi, pi)``.
    residual_tilt_rad : float
        Geodesic angle between ``M`` and ``Rz(eta)`` (0 for the upright route with
        exact gravity); a large value flags a wrong pair or wrong gravity.
    eta_sigma_rad : float
        Standard deviation of ``eta_rad`` (Gauss-Newton covariance of the Sampson
        refinement plus the given gravity noise), radians; the edge weight is
        ``1 / eta_sigma_rad**2``.
    eta_sigma_focal_rad : float
        The focal lengths' share of ``eta_sigma_rad`` (as a standard deviation; upright
        route, :mod:`pipeline.two_view.upright` eq. U7), 0 where none was stated or computed.
    yaw_profile : YawProfile or None
        The robust cost over yaw offsets (competing hypotheses, issue 9;
        :mod:`pipeline.two_view.ambiguity`); None when ``two_view.ambiguity_check`` is off.
    """

    R_u_from_v: np.ndarray
    t_u_from_v: np.ndarray
    eta_rad: float
    residual_tilt_rad: float
    eta_sigma_rad: float
    yaw_profile: YawProfile | None = None
    eta_sigma_focal_rad: float = 0.0


@dataclass(frozen=True)
class TwoViewInfo:
    """Statistics of one two-view estimate (the ``info`` of ``(model, info)``).

    Attributes
    ----------
    route : str
        ``"upright"``, ``"five-point"`` or ``"eight-point"``.
    ok : bool
        True when a pose was estimated and accepted; False with ``decision`` set.
    decision : str
        Empty when ``ok``; otherwise why the pair was rejected (too few matches,
        too few inliers, degenerate configuration...).
    inlier_mask : (N,) bool
        Which input matches are inliers of the final model (all False on failure).
    num_inliers : int
    inlier_ratio : float
        ``num_inliers / N`` (0 when N is 0).
    ransac_iterations : int
        Hypothesis samples drawn (OpenCV's USAC does not report it: -1 there).
    score : float
        RANSAC score of the best hypothesis (MSAC: sum of truncated squared Sampson
        errors, px^2; lower is better); for five-point the final inlier count.
    sampson_rms_px : float
        RMS Sampson error of the final inliers under the final model, pixels.
    refine_iterations : int
        Iterations of the nonlinear refinement (0 when none ran).
    """

    route: str
    ok: bool
    decision: str
    inlier_mask: np.ndarray
    num_inliers: int
    inlier_ratio: float
    ransac_iterations: int
    score: float
    sampson_rms_px: float = float("nan")
    refine_iterations: int = 0
