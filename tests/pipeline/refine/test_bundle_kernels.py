"""Tests of pipeline/refine/bundle_kernels.py: the compiled normal equations and robust
cost against the numpy Jacobian of bundle._linearize and bundle._robust_weights."""

import dataclasses

import numpy as np
import pytest

from pipeline.refine.bundle import (
    BundleOptions,
    BundleState,
    _cost,
    _linearize,
    _normal_equations,
    _prior,
    _robust_weights,
    scatter_add,
    whitened_residuals,
)
from synth.bundle_scene import scene


def _reference(problem, state, huber_px, nc):
    """The normal equations from the numpy residuals, Jacobian and Huber weights."""
    r, Jc, Jx = _linearize(problem, state, with_gravity=nc == 6)
    w, _ = _robust_weights(r, huber_px)
    N, M = problem.num_cameras, len(state.points)
    ci, pj = problem.obs_camera, problem.obs_point
    JcT = np.swapaxes(Jc, 1, 2) * w[:, None, None]
    Hcc = scatter_add(ci, JcT @ Jc, N)
    Hcp = JcT @ Jx
    Hpp = scatter_add(pj, (np.swapaxes(Jx, 1, 2) * w[:, None, None]) @ Jx, M)
    gc = scatter_add(ci, np.einsum("nki,nk->ni", Jc, w[:, None] * r), N)
    gp = scatter_add(pj, np.einsum("nki,nk->ni", Jx, w[:, None] * r), M)
    return Hcc, Hcp, Hpp, gc, gp


def _problem(seed, sigmas, gravity_sigma_rad):
    problem, truth, _ = scene(
        seed=seed, noise_px=0.5, gravity_sigma_rad=gravity_sigma_rad, outlier_fraction=0.05
    )
    rng = np.random.default_rng(seed)
    if sigmas:
        s = rng.uniform(0.3, 3.0, len(problem.obs_camera))
        problem = dataclasses.replace(problem, obs_sigma=s)
    N = problem.num_cameras
    state = BundleState(
        truth.yaw_rad + rng.normal(0, 0.01, N),
        truth.position + rng.normal(0, 0.05, (N, 3)),
        truth.gravity_rad + rng.normal(0, 0.01, (N, 2)),
        truth.points + rng.normal(0, 0.05, truth.points.shape),
    )
    return problem, state


@pytest.mark.parametrize("huber_px", [0.0, 1.0])
@pytest.mark.parametrize("sigmas", [False, True])
@pytest.mark.parametrize("nc", [4, 6])
def test_normal_equations_are_the_numpy_jacobians(huber_px, sigmas, nc):
    problem, state = _problem(3, sigmas, 0.01 if nc == 6 else 0.0)
    free = np.ones((problem.num_cameras, nc), bool)
    options = BundleOptions(huber_px=huber_px)
    got = _normal_equations(problem, state, options, free)
    want = list(_reference(problem, state, huber_px, nc))
    if nc == 6:  # the gravity prior, added in bundle.py
        k, _ = _prior(problem, state, options)
        want[0][:, 4, 4] += k**2
        want[0][:, 5, 5] += k**2
        want[3][:, 4:] += (k**2)[:, None] * state.gravity_rad
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * np.abs(b).max())
    # Huber's weights did bite (outliers, a 1 px threshold).
    if huber_px > 0:
        w, _ = _robust_weights(whitened_residuals(problem, state), huber_px)
        assert (w < 1).sum() > 10


@pytest.mark.parametrize("huber_px", [0.0, 1.0])
@pytest.mark.parametrize("sigmas", [False, True])
def test_robust_cost_is_the_numpy_cost(huber_px, sigmas):
    problem, state = _problem(4, sigmas, 0.01)
    options = BundleOptions(huber_px=huber_px)
    _, c = _robust_weights(whitened_residuals(problem, state), huber_px)
    want = c + _prior(problem, state, options)[1]
    np.testing.assert_allclose(_cost(problem, state, options), want, rtol=1e-12)
