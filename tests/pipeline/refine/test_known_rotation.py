"""Tests of pipeline/refine/known_rotation.py: exact positions from exact rotations."""

import numpy as np

from pipeline.refine.bundle import world_from_cam
from pipeline.refine.known_rotation import solve_known_rotation
from synth.bundle_scene import scene


def test_exact_recovery_up_to_scale_with_the_anchor_at_the_origin():
    problem, truth, K = scene(seed=5)
    R = world_from_cam(truth.yaw_rad, truth.gravity_rad, problem.G)
    rays = np.column_stack([problem.obs_px, np.ones(len(problem.obs_px))]) @ np.linalg.inv(K).T
    sol = solve_known_rotation(
        R, rays, problem.obs_camera, problem.obs_point, len(truth.points), anchor=2
    )
    c_true = truth.position - truth.position[2]
    assert np.array_equal(sol.position[2], np.zeros(3))
    s = np.sum(sol.position * c_true) / np.sum(sol.position**2)
    assert s > 0  # the sign puts the points in front of the cameras
    assert np.abs(s * sol.position - c_true).max() < 1e-7
    assert np.abs(s * sol.points - (truth.points - truth.position[2])).max() < 1e-6
    assert np.all(sol.depth > 0) and sol.residual_px.max() < 1e-6


def test_a_wrong_yaw_shows_in_the_residuals():
    problem, truth, K = scene(seed=6)
    yaw = truth.yaw_rad.copy()
    yaw[4] += np.radians(2.0)
    R = world_from_cam(yaw, truth.gravity_rad, problem.G)
    rays = np.column_stack([problem.obs_px, np.ones(len(problem.obs_px))]) @ np.linalg.inv(K).T
    sol = solve_known_rotation(
        R,
        rays,
        problem.obs_camera,
        problem.obs_point,
        len(truth.points),
        0,
        focal_px=np.full(9, 400.0),
    )
    bad = np.median(sol.residual_px[problem.obs_camera == 4])
    good = np.median(sol.residual_px[problem.obs_camera != 4])
    assert bad > 3.0 * good and bad > 1.0
