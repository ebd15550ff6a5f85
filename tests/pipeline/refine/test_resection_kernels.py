"""Tests of pipeline/refine/resection_kernels.py: the compiled polish cost against the
numpy formula of resection._centres and the angles it was written from."""

import numpy as np
import pytest

from pipeline.geometry.rotation import rot_z_many
from pipeline.refine.resection import _centres
from pipeline.refine.resection_kernels import polish_costs


def _scene(rng, n=60, theta=0.7):
    X = rng.uniform(-1.0, 1.0, (n, 3)) + [6.0, -1.0, 0.5]
    t = np.array([0.3, -0.2, 1.1])
    L = np.einsum("ji,nj->ni", rot_z_many(np.array(theta)), X - t)  # Rz^T (X - t)
    L += rng.normal(0, 2e-3, L.shape)
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    return L, X, t


def _numpy_costs(L, X, wgt, thetas):
    W = np.einsum("tij,nj->tni", rot_z_many(thetas), L)
    t = _centres(W, X, np.repeat(wgt[None], len(thetas), 0))
    D = X - t[:, None, :]
    D /= np.linalg.norm(D, axis=-1, keepdims=True)
    return np.sum((1.0 - np.einsum("tni,tni->tn", W, D)) * wgt, axis=1), t


@pytest.mark.parametrize("dropped", [0, 15])
def test_costs_and_centres_match_numpy(rng, dropped):
    L, X, _ = _scene(rng)
    wgt = np.ones(len(L))
    wgt[rng.choice(len(L), dropped, replace=False)] = 0.0
    thetas = 0.7 + np.radians(np.linspace(-3.0, 3.0, 13))
    cost, centres = polish_costs(L, X, wgt, thetas)
    ref_cost, ref_centres = _numpy_costs(L, X, wgt, thetas)
    np.testing.assert_allclose(cost, ref_cost, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(centres, ref_centres, rtol=0, atol=1e-9)


def test_minimum_at_the_true_pose_without_noise(rng):
    X = rng.uniform(-1.0, 1.0, (40, 3)) + [5.0, 0.0, 0.0]
    t, th = np.array([0.0, 0.5, 1.0]), 0.3
    L = np.einsum("ji,nj->ni", rot_z_many(np.array(th)), X - t)
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    thetas = th + np.radians(np.arange(-5, 6) * 0.1)
    cost, centres = polish_costs(L, X, np.ones(len(L)), thetas)
    assert int(np.argmin(cost)) == 5
    assert cost[5] < 1e-12 < cost[4] and cost[6] > 1e-12
    np.testing.assert_allclose(centres[5], t, atol=1e-9)
