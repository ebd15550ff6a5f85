"""Tests of pipeline/refine/ground.py: ground plane and metric scale."""

import numpy as np

from pipeline.refine.ground import fit_ground


def test_ground_and_scale_from_heights_with_objects_above_the_ground():
    rng = np.random.default_rng(0)
    z = np.r_[0.7 + 0.001 * rng.standard_normal(500), rng.uniform(0.8, 1.2, 200)]
    cam_z = np.array([1.7, 1.75, 1.8])  # heights 1.0, 1.05, 1.1 units above z = 0.7
    g = fit_ground(cam_z, z, np.array([3.0, 3.15, 3.3]))
    assert abs(g.z_ground - 0.7) < 1e-3
    assert abs(g.scale - 3.0) < 0.01
    assert g.height_rel_rms < 3e-3 and g.num_heights == 3


def test_without_heights_there_is_no_scale_and_without_points_no_ground():
    g = fit_ground(np.array([2.0]), np.zeros(40), np.array([np.nan]))
    assert g.scale is None and g.z_ground == 0.0
    assert fit_ground(np.array([2.0]), np.zeros(5), np.array([1.0])) is None
