"""Pins CONVENTIONS.md "Poses" and "Gravity input" (pipeline/geometry/gravity.py)."""

import numpy as np
import pytest

from pipeline.errors import DegenerateInputError, InputError
from pipeline.geometry.gravity import (
    C0_LEVEL_FROM_OPTICAL,
    align_relative_rotation,
    down_from_level_from_cam,
    level_from_cam_from_down,
    level_from_cam_from_tilt_roll,
    tilt_roll_from_down,
)
from pipeline.geometry.rotation import rot_z
from pipeline.geometry.yaw import yaw_from_upright


def test_level_camera_axes():
    G = level_from_cam_from_tilt_roll(0.0, 0.0)
    np.testing.assert_allclose(G, C0_LEVEL_FROM_OPTICAL)
    # optical z (forward) -> level +x; optical x (right) -> level -y (y is left);
    # optical y (down) -> level -z.
    np.testing.assert_allclose(G @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(G @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_allclose(G @ [0, 1, 0], [0, 0, -1])
    np.testing.assert_allclose(down_from_level_from_cam(G), [0, 1, 0])


def test_positive_tilt_looks_down():
    G = level_from_cam_from_tilt_roll(np.radians(20.0), 0.0)
    axis_level = G @ [0, 0, 1]
    assert axis_level[2] == pytest.approx(-np.sin(np.radians(20.0)))
    assert axis_level[0] > 0 and abs(axis_level[1]) < 1e-15  # still forward, no sideways


def test_down_vector_formula_and_inverse(rng):
    for _ in range(50):
        tilt, roll = rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi)
        G = level_from_cam_from_tilt_roll(tilt, roll)
        np.testing.assert_allclose(G @ G.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(G) == pytest.approx(1.0)
        d = down_from_level_from_cam(G)
        expected = [np.sin(roll) * np.cos(tilt), np.cos(roll) * np.cos(tilt), np.sin(tilt)]
        np.testing.assert_allclose(d, expected, atol=1e-12)
        np.testing.assert_allclose(level_from_cam_from_down(d), G, atol=1e-12)
        assert tilt_roll_from_down(d) == pytest.approx((tilt, roll), abs=1e-12)


def test_G_does_not_depend_on_yaw(rng):
    # The same physical tilt/roll at two yaws gives the same G: R_v = Rz(theta) G.
    G = level_from_cam_from_tilt_roll(0.3, -0.1)
    for yaw in rng.uniform(-np.pi, np.pi, 5):
        R_world_from_cam = rot_z(yaw) @ G
        d_world_in_cam = R_world_from_cam.T @ [0, 0, -1]
        np.testing.assert_allclose(level_from_cam_from_down(d_world_in_cam), G, atol=1e-12)


def test_alignment_gives_yaw_difference(rng):
    for _ in range(50):
        theta_v, theta_u = rng.uniform(-np.pi, np.pi, 2)
        G_v = level_from_cam_from_tilt_roll(rng.uniform(-0.5, 0.8), rng.uniform(-0.3, 0.3))
        G_u = level_from_cam_from_tilt_roll(rng.uniform(-0.5, 0.8), rng.uniform(-0.3, 0.3))
        R_v, R_u = rot_z(theta_v) @ G_v, rot_z(theta_u) @ G_u
        R_u_from_v = R_u.T @ R_v
        M = align_relative_rotation(R_u_from_v, G_v, G_u)
        eta, tilt = yaw_from_upright(M)
        assert eta == pytest.approx(np.angle(np.exp(1j * (theta_v - theta_u))), abs=1e-12)
        assert tilt < 1e-7


def test_bad_gravity_inputs():
    with pytest.raises(InputError, match="unit length"):
        level_from_cam_from_down([0.0, 0.0, 0.0])
    with pytest.raises(InputError, match="finite 3-vector"):
        level_from_cam_from_down([0.0, np.nan, 1.0])
    with pytest.raises(DegenerateInputError, match="vertical"):
        level_from_cam_from_down([0.0, 0.0, 1.0])  # looking straight down
    with pytest.raises(DegenerateInputError, match="vertical"):
        level_from_cam_from_tilt_roll(np.radians(88.0), 0.0)
