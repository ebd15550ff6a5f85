"""A synthetic multi-view scene for the bundle adjustment (tests/pipeline/refine, bench
refine): cameras on a grid looking down, points on and above the ground."""

from __future__ import annotations

import numpy as np

from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
from pipeline.refine.bundle import BundleProblem, BundleState, world_from_cam

__all__ = ["scene"]


def scene(
    seed=0, n_side=3, n_points=300, noise_px=0.0, gravity_sigma_rad=0.0, outlier_fraction=0.0
):
    """Cameras on an ``n_side`` square grid 3 m apart, 3 m up, tilted 35 deg, and points.

    Returns ``(problem, truth_state, K)``; only points seen in >= 2 cameras are kept.
    ``noise_px``: Gaussian pixel noise; ``outlier_fraction``: observations moved 5-20 px.
    """
    rng = np.random.default_rng(seed)
    N = n_side * n_side
    xs, ys = np.meshgrid(np.arange(n_side) * 3.0, np.arange(n_side) * 3.0)
    c = np.stack([xs.ravel(), ys.ravel(), 3.0 + 0.2 * rng.standard_normal(N)], -1)
    yaw = rng.uniform(-0.4, 0.4, N)
    G = np.stack(
        [
            level_from_cam_from_tilt_roll(np.radians(rng.uniform(30, 40)), rng.uniform(-0.05, 0.05))
            for _ in range(N)
        ]
    )
    K = np.array([[400.0, 0, 319.5], [0, 400.0, 239.5], [0, 0, 1]])
    Ks = np.repeat(K[None], N, 0)
    ext = 3.0 * (n_side - 1)
    X = np.column_stack(
        [
            rng.uniform(-2, ext + 8, n_points),
            rng.uniform(-4, ext + 4, n_points),
            rng.uniform(0, 1.5, n_points),
        ]
    )
    R = world_from_cam(yaw, np.zeros((N, 2)), G)
    cams, pts, uv = [], [], []
    for i in range(N):
        p = np.einsum("ji,nj->ni", R[i], X - c[i])
        ok = p[:, 2] > 0.5
        u = K[0, 0] * p[:, 0] / np.where(ok, p[:, 2], 1) + K[0, 2]
        v = K[1, 1] * p[:, 1] / np.where(ok, p[:, 2], 1) + K[1, 2]
        ok &= (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
        j = np.flatnonzero(ok)
        cams.append(np.full(len(j), i))
        pts.append(j)
        uv.append(np.column_stack([u[j], v[j]]))
    cams, pts, uv = np.concatenate(cams), np.concatenate(pts), np.concatenate(uv)
    seen = np.bincount(pts, minlength=n_points)
    keep_pt = seen >= 2
    keep = keep_pt[pts]
    new = -np.ones(n_points, np.int64)
    new[keep_pt] = np.arange(keep_pt.sum())
    cams, pts, uv = cams[keep], new[pts[keep]], uv[keep]
    uv = uv + noise_px * rng.standard_normal(uv.shape)
    bad = rng.random(len(uv)) < outlier_fraction  # gross outliers: 5-20 px off
    ang = rng.uniform(0, 2 * np.pi, bad.sum())
    uv[bad] += rng.uniform(5, 20, bad.sum())[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    problem = BundleProblem(
        K=Ks,
        G=G,
        gravity_sigma_rad=np.full(N, gravity_sigma_rad),
        obs_camera=cams.astype(np.int64),
        obs_point=pts.astype(np.int64),
        obs_px=uv,
    )
    truth = BundleState(yaw, c, np.zeros((N, 2)), X[keep_pt])
    return problem, truth, K
