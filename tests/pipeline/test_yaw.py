"""Pins the yaw extraction of CONVENTIONS.md "Relative rotations from images"."""

import numpy as np
import pytest

from pipeline.geometry.rotation import geodesic_angle_rad, rot_x, rot_y, rot_z
from pipeline.geometry.yaw import upright_from_yaw, yaw_from_upright


def test_round_trip(rng):
    for eta in np.concatenate([rng.uniform(-np.pi, np.pi, 100), [-np.pi, 0.0, np.pi / 2]]):
        got, tilt = yaw_from_upright(upright_from_yaw(eta))
        assert got == pytest.approx(eta, abs=1e-12)
        assert tilt == pytest.approx(0.0, abs=1e-7)


def test_yaw_sign_counter_clockwise_from_above():
    # Rz(+90 deg) takes +x to +y: counter-clockwise seen from above (z up).
    np.testing.assert_allclose(upright_from_yaw(np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_plus_pi_maps_to_minus_pi():
    assert yaw_from_upright(rot_z(np.pi))[0] == pytest.approx(-np.pi)


def test_residual_tilt_measures_the_non_yaw_part():
    M = rot_z(0.4) @ rot_x(np.radians(2.0))
    eta, tilt = yaw_from_upright(M)
    assert eta == pytest.approx(0.4, abs=1e-12)
    assert np.degrees(tilt) == pytest.approx(2.0, abs=1e-9)
    # The nearest yaw is optimal: no other yaw is closer to M.
    for d in (-1e-3, 1e-3):
        assert geodesic_angle_rad(rot_z(eta + d).T @ M) > tilt


def test_tilted_rotation_yaw_is_nearest_not_naive_atan():
    M = rot_y(0.3) @ rot_z(1.0) @ rot_x(-0.2)
    eta, _ = yaw_from_upright(M)
    etas = np.linspace(-np.pi, np.pi, 20001)
    best = etas[np.argmax([np.trace(rot_z(e).T @ M) for e in etas])]
    assert eta == pytest.approx(best, abs=1e-3)
