"""Tests of pipeline/two_view/refine_kernels.py: the compiled gravity-prior LM against its
numpy reference (pose_residuals_and_jacobian, gravity_prior_residuals_and_jacobian,
_retract_prior_state, levenberg_marquardt), and the compiled upright model."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry.gravity import down_from_level_from_cam
from pipeline.two_view.epipolar import homogeneous
from pipeline.two_view.refine import levenberg_marquardt, pose_residuals_and_jacobian
from pipeline.two_view.refine_kernels import (
    _retract,
    _solve,
    gravity_prior_lm,
    gravity_prior_normal_equations,
)
from pipeline.two_view.upright import _retract_prior_state, gravity_prior_residuals_and_jacobian
from tests.pipeline.two_view_data import make_pair

S_V, S_U = np.radians(0.3), np.radians(0.5)


def _problem(rng, outliers=0.0):
    p = make_pair(
        rng, pixel_noise_px=0.5, outlier_ratio=outliers, num_points=120, gravity_sigma_rad=S_V
    )
    xv, xu = homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)
    dv, du = down_from_level_from_cam(p.G_v), down_from_level_from_cam(p.G_u)
    # A start off the truth in all 7 parameters.
    start = _retract_prior_state(
        (p.R_u_from_v, p.t_u_from_v / np.linalg.norm(p.t_u_from_v), dv),
        rng.normal(scale=[0.01] * 3 + [0.05] * 2 + [0.01] * 2),
    )
    scale = rng.uniform(0.2, 2.0, len(xv))  # sqrt(w) / sigma_px, unequal on purpose
    return p, xv, xu, dv, du, start, scale


def _reference_fn(p, xv, xu, dv, du, scale):
    def fn(s):
        r, J = pose_residuals_and_jacobian(s[0], s[1], xv, xu, p.K_v, p.K_u)
        rg, Jg = gravity_prior_residuals_and_jacobian(s[0], s[2], dv, du, S_V, S_U)
        Jp = np.hstack([J, np.zeros((len(r), 2))]) * scale[:, None]
        return np.concatenate([r * scale, rg]), np.vstack([Jp, Jg])

    return fn


def test_normal_equations_are_the_numpy_residuals_and_jacobian(rng):
    for _ in range(5):
        p, xv, xu, dv, du, start, scale = _problem(rng)
        r, J = _reference_fn(p, xv, xu, dv, du, scale)(start)
        cost, H, g, r_px = gravity_prior_normal_equations(
            start, xv, xu, p.K_v, p.K_u, dv, du, S_V, S_U, scale
        )
        np.testing.assert_allclose(cost, r @ r, rtol=1e-12)
        np.testing.assert_allclose(H, J.T @ J, rtol=1e-10, atol=1e-10 * np.abs(J.T @ J).max())
        np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-10 * np.abs(J.T @ r).max())
        raw, _ = pose_residuals_and_jacobian(start[0], start[1], xv, xu, p.K_v, p.K_u)
        np.testing.assert_allclose(r_px, raw, rtol=1e-12, atol=1e-12)


def test_retraction_is_retract_prior_state(rng):
    for _ in range(10):
        p, *_, dv, du, start, _ = _problem(rng)
        for d in (rng.normal(scale=0.05, size=7), np.zeros(7), np.r_[1e-14, 0, 0, 0.1, 0, 0, 0.2]):
            R2, t2, dv2 = np.empty((3, 3)), np.empty(3), np.empty(3)
            _retract(*start, d, R2, t2, dv2)
            ref = _retract_prior_state(start, d)
            np.testing.assert_allclose(R2, ref[0], atol=1e-15)
            np.testing.assert_allclose(t2, ref[1], atol=1e-15)
            np.testing.assert_allclose(dv2, ref[2], atol=1e-15)


@pytest.mark.parametrize("outliers", [0.0, 0.2])
def test_lm_follows_the_reference_loop(rng, outliers):
    """The same iterates as levenberg_marquardt on the numpy model: same iterations,
    the same state to rounding (1e-9), and the Sampson errors of that state."""
    for _ in range(4):
        p, xv, xu, dv, du, start, scale = _problem(rng, outliers)
        fn = _reference_fn(p, xv, xu, dv, du, scale)
        ref, _, _, it_ref = levenberg_marquardt(start, fn, _retract_prior_state, 30, 1e-12)
        state, r_px, it = gravity_prior_lm(
            start, xv, xu, p.K_v, p.K_u, dv, du, S_V, S_U, scale, 30, 1e-12
        )
        assert it == it_ref
        for a, b in zip(state, ref, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-9)
        raw, _ = pose_residuals_and_jacobian(state[0], state[1], xv, xu, p.K_v, p.K_u)
        np.testing.assert_allclose(r_px, raw, atol=1e-9)
        # It did move: the cost fell from the perturbed start (by half or more where no
        # outlier dominates it).
        c_end, c_start = fn(state)[0] @ fn(state)[0], fn(start)[0] @ fn(start)[0]
        assert c_end < (0.5 if outliers == 0 else 1.0) * c_start
        assert it >= 2


def test_lm_without_iterations_returns_the_start(rng):
    p, xv, xu, dv, du, start, scale = _problem(rng)
    state, r_px, it = gravity_prior_lm(
        start, xv, xu, p.K_v, p.K_u, dv, du, S_V, S_U, scale, 0, 1e-12
    )
    assert it == 0
    for a, b in zip(state, start, strict=True):
        np.testing.assert_array_equal(a, b)
    raw, _ = pose_residuals_and_jacobian(start[0], start[1], xv, xu, p.K_v, p.K_u)
    np.testing.assert_allclose(r_px, raw, atol=1e-12)


def test_solve_matches_numpy_and_reports_a_singular_matrix(rng):
    A = rng.normal(size=(7, 7))
    A = A @ A.T + np.eye(7)
    b = rng.normal(size=7)
    x = np.empty(7)
    assert _solve(A, b, x)
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10)
    # A row swap is needed (zero leading pivot).
    P = np.eye(7)[[1, 0, 2, 3, 4, 5, 6]]
    M = P @ np.diag(np.arange(1.0, 8.0))
    assert _solve(M, b, x)
    np.testing.assert_allclose(M @ x, b, atol=1e-12)
    assert not _solve(np.zeros((7, 7)), b, x)


def test_upright_sampson_is_the_numpy_upright_model(rng):
    """upright_residuals_and_jacobian (compiled) against E = G_u^T [t_L]_x Rz(eta) G_v and its
    derivatives through pixel_sampson."""
    from pipeline.geometry.rotation import rot_z
    from pipeline.two_view.epipolar import skew
    from pipeline.two_view.refine import pixel_sampson, tangent_basis
    from pipeline.two_view.upright import upright_residuals_and_jacobian

    for _ in range(5):
        p, xv, xu, *_ = _problem(rng, 0.2)
        eta = float(rng.uniform(-3, 3))
        t = rng.normal(size=3)
        t /= np.linalg.norm(t)
        c, s = np.cos(eta), np.sin(eta)
        dRz = np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])
        B = tangent_basis(t)
        Gv, Gu = p.G_v, p.G_u
        E = Gu.T @ skew(t) @ rot_z(eta) @ Gv
        dE = np.stack(
            [Gu.T @ skew(t) @ dRz @ Gv] + [Gu.T @ skew(B[:, k]) @ rot_z(eta) @ Gv for k in range(2)]
        )
        r_ref, J_ref = pixel_sampson(E, dE, xv, xu, p.K_v, p.K_u)
        r, J = upright_residuals_and_jacobian(eta, t, xv, xu, p.K_v, p.K_u, Gv, Gu)
        np.testing.assert_allclose(r, r_ref, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(J, J_ref, rtol=1e-9, atol=1e-9 * np.abs(J_ref).max())
