"""Tests of pipeline/refine/resection.py: a camera of known gravity from 2D-3D matches."""

import numpy as np
import pytest

from pipeline.geometry.rotation import rot_z_many
from pipeline.refine.resection import resect_known_gravity


def _scene(rng, n=300, theta=-2.4, t=(1.0, -2.0, 3.0), noise_rad=0.0, outliers=0.0):
    t = np.asarray(t, float)
    # Points 5-15 m ahead of the camera along its heading, within +-20 deg.
    az = theta + rng.uniform(-0.35, 0.35, n)
    r = rng.uniform(5, 15, n)
    X = t + np.column_stack([r * np.cos(az), r * np.sin(az), rng.uniform(-3, 0, n)])
    L = np.einsum("ji,nj->ni", rot_z_many(np.array(theta)), X - t)
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    L += noise_rad * rng.standard_normal(L.shape)
    bad = rng.random(n) < outliers
    L[bad] = rng.standard_normal((bad.sum(), 3))
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    return L, X, bad


def test_exact_pose_from_noiseless_correspondences():
    rng = np.random.default_rng(1)
    L, X, _ = _scene(rng)
    r = resect_known_gravity(L, X, threshold_rad=1e-3, min_inliers=20)
    assert abs(np.angle(np.exp(1j * (r.yaw_rad + 2.4)))) < 1e-7
    assert np.allclose(r.centre, [1.0, -2.0, 3.0], atol=1e-5)
    assert r.num_inliers == 300


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pose_with_noise_and_half_outliers(seed):
    rng = np.random.default_rng(seed)
    L, X, bad = _scene(rng, noise_rad=np.radians(0.02), outliers=0.5)
    r = resect_known_gravity(L, X, threshold_rad=np.radians(0.1), min_inliers=20, seed=seed)
    assert r is not None
    assert np.degrees(abs(np.angle(np.exp(1j * (r.yaw_rad + 2.4))))) < 0.02
    assert np.linalg.norm(r.centre - [1.0, -2.0, 3.0]) < 0.05
    # The inliers are the good correspondences (a few outliers fall inside by chance).
    assert r.inliers[~bad].mean() > 0.95 and r.inliers[bad].mean() < 0.05


def test_refused_with_too_few_agreeing_correspondences():
    rng = np.random.default_rng(3)
    L, X, _ = _scene(rng, n=60, outliers=0.9)
    assert resect_known_gravity(L, X, threshold_rad=np.radians(0.1), min_inliers=20) is None


def test_refused_when_another_yaw_explains_the_matches_as_well():
    # Every point on one vertical line through the camera's axis: any heading towards it
    # fits, and so does the opposite side after moving the centre: the search must say so.
    rng = np.random.default_rng(4)
    n = 80
    X = np.column_stack([np.full(n, 8.0), np.zeros(n), rng.uniform(-2, 2, n)])
    t = np.zeros(3)
    L = np.einsum("ji,nj->ni", rot_z_many(np.array(0.0)), X - t)
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    assert resect_known_gravity(L, X, threshold_rad=np.radians(0.1), min_inliers=20) is None


def test_centres_solve_r1_for_every_leading_index(rng):
    """(R1): ``sum_j w_j (I - r_j r_j^T) t = sum_j w_j (I - r_j r_j^T) X_j``, the projectors
    summed explicitly here, for stacks of rays with and without weights."""
    from pipeline.refine.resection import _centres

    for shape in [(40,), (21, 40), (3, 5, 12)]:
        W = rng.normal(size=(*shape, 3))
        W /= np.linalg.norm(W, axis=-1, keepdims=True)
        X = rng.normal(size=(shape[-1], 3))
        for weight in (None, rng.uniform(0.0, 1.0, shape)):
            wt = np.ones(shape) if weight is None else weight
            P = (np.eye(3) - W[..., :, None] * W[..., None, :]) * wt[..., None, None]
            t = np.linalg.solve(P.sum(-3), np.einsum("...nij,nj->...i", P, X)[..., None])[..., 0]
            np.testing.assert_allclose(_centres(W, X, weight), t, atol=1e-12)
