"""Synthetic two-view correspondences for the stage-tier tests of stage 3 (no rendering).

Two cameras with known yaw, tilt and roll (CONVENTIONS.md: ``R_v = Rz(theta_v) G_v``,
``p_world = R_v p_v + g_v``) look at random 3-D points seen by both; pixels get
Gaussian noise, a share of the matches is replaced by random outliers, and the
gravity handed to the estimator can be perturbed per axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.angles import wrap
from pipeline.gravity import (
    down_from_level_from_cam,
    level_from_cam_from_down,
    level_from_cam_from_tilt_roll,
)
from pipeline.rotation import rot_z

__all__ = ["SyntheticPair", "default_K", "make_pair", "perturb_gravity"]


def default_K(width_px: int = 640, height_px: int = 480, f_px: float = 500.0) -> np.ndarray:
    """Pinhole K with the principal point at the image centre (pixel-centre convention)."""
    return np.array(
        [[f_px, 0.0, (width_px - 1) / 2.0], [0.0, f_px, (height_px - 1) / 2.0], [0.0, 0.0, 1.0]]
    )


@dataclass(frozen=True)
class SyntheticPair:
    """A generated pair; ``G_v``/``G_u`` are what the estimator is given (maybe noisy)."""

    pts_v_px: np.ndarray
    pts_u_px: np.ndarray
    K_v: np.ndarray
    K_u: np.ndarray
    G_v: np.ndarray
    G_u: np.ndarray
    G_v_true: np.ndarray
    G_u_true: np.ndarray
    R_u_from_v: np.ndarray
    t_u_from_v: np.ndarray
    eta_true_rad: float
    is_inlier: np.ndarray
    pitch_v_rad: float


def perturb_gravity(G: np.ndarray, sigma_rad: float, rng: np.random.Generator) -> np.ndarray:
    """``G`` rebuilt from its down vector turned by N(0, sigma^2) about two orthogonal axes."""
    if sigma_rad == 0.0:
        return G
    d = down_from_level_from_cam(G)
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = a - (a @ d) * d
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(d, b1)
    w = rng.normal(0.0, sigma_rad, 2)
    axis = w[0] * b1 + w[1] * b2
    angle = np.linalg.norm(axis)
    k = axis / angle
    d2 = d * np.cos(angle) + np.cross(k, d) * np.sin(angle) + k * (k @ d) * (1 - np.cos(angle))
    return level_from_cam_from_down(d2 / np.linalg.norm(d2))


def _project(X_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    return X_cam[:, :2] / X_cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def make_pair(
    rng: np.random.Generator,
    *,
    yaw_v_rad: float = 0.0,
    yaw_u_rad: float = 0.4,
    tilt_v_rad: float = np.radians(8.0),
    roll_v_rad: float = np.radians(1.0),
    tilt_u_rad: float = np.radians(6.0),
    roll_u_rad: float = np.radians(-2.0),
    baseline_m: np.ndarray | tuple = (1.0, 1.5, 0.05),
    num_points: int = 200,
    depth_m: tuple[float, float] = (4.0, 15.0),
    pixel_noise_px: float = 0.5,
    outlier_ratio: float = 0.2,
    gravity_sigma_rad: float = 0.0,
    width_px: int = 640,
    height_px: int = 480,
    f_px: float = 500.0,
) -> SyntheticPair:
    """A pair of cameras and ``num_points`` matches (``outlier_ratio`` of them random).

    Camera v sits at the world origin at 1.5 m height, camera u at ``baseline_m``
    (world coordinates) from it. Points are drawn in v's frustum at depths
    ``depth_m`` and kept when they project inside u's image in front of it.
    """
    K = default_K(width_px, height_px, f_px)
    Gv = level_from_cam_from_tilt_roll(tilt_v_rad, roll_v_rad)
    Gu = level_from_cam_from_tilt_roll(tilt_u_rad, roll_u_rad)
    Rv = rot_z(yaw_v_rad) @ Gv
    Ru = rot_z(yaw_u_rad) @ Gu
    gv = np.array([0.0, 0.0, 1.5])
    gu = gv + np.asarray(baseline_m, dtype=np.float64)
    R_vu = Ru.T @ Rv
    t_vu = Ru.T @ (gv - gu)  # p_u = Ru^T (Rv p_v + gv - gu)
    pts = []
    size = np.array([width_px, height_px])
    for _ in range(200):
        uv = rng.uniform([0, 0], size, (4 * num_points, 2))
        z = rng.uniform(*depth_m, 4 * num_points)
        Xv = np.column_stack([(uv - K[:2, 2]) / [K[0, 0], K[1, 1]] * z[:, None], z])
        Xu = Xv @ R_vu.T + t_vu
        ok = Xu[:, 2] > 0.5
        pu = _project(Xu, K)
        ok &= np.all((pu >= 0) & (pu <= size - 1), axis=1)
        pts.append(Xv[ok])
        if sum(len(p) for p in pts) >= num_points:
            break
    Xv = np.concatenate(pts)[:num_points]
    if len(Xv) < num_points:
        raise ValueError("the two views do not overlap enough for num_points points")
    Xu = Xv @ R_vu.T + t_vu
    pv = _project(Xv, K) + rng.normal(0.0, pixel_noise_px, (num_points, 2))
    pu = _project(Xu, K) + rng.normal(0.0, pixel_noise_px, (num_points, 2))
    n_out = int(round(outlier_ratio * num_points))
    is_inlier = np.ones(num_points, dtype=bool)
    if n_out:
        idx = rng.choice(num_points, n_out, replace=False)
        pu[idx] = rng.uniform([0, 0], size - 1, (n_out, 2))
        is_inlier[idx] = False
    tn = np.linalg.norm(t_vu)
    return SyntheticPair(
        pts_v_px=pv,
        pts_u_px=pu,
        K_v=K,
        K_u=K.copy(),
        G_v=perturb_gravity(Gv, gravity_sigma_rad, rng),
        G_u=perturb_gravity(Gu, gravity_sigma_rad, rng),
        G_v_true=Gv,
        G_u_true=Gu,
        R_u_from_v=R_vu,
        t_u_from_v=t_vu / tn if tn > 0 else t_vu,
        eta_true_rad=float(wrap(yaw_v_rad - yaw_u_rad)),
        is_inlier=is_inlier,
        pitch_v_rad=float(tilt_v_rad),
    )
