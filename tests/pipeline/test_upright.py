"""Tests of pipeline/two_view/upright.py: the 3-point upright solver and the refiners (PoseLib's triad)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.geometry.angles import wrap
from pipeline.geometry.gravity import (
    down_from_level_from_cam,
    level_from_cam_from_down,
    level_from_cam_from_tilt_roll,
)
from pipeline.geometry.rotation import rot_z
from pipeline.two_view.epipolar import (
    fundamental_from_essential,
    homogeneous,
    sampson_error_batch_px,
    sampson_error_px,
)
from pipeline.two_view.refine import (
    deleted_residuals_px,
    exp_so3,
    pose_focal_residuals_and_jacobian,
    pose_residuals_and_jacobian,
    refine_pose,
    tangent_basis,
)
from pipeline.two_view.upright import (
    _retract_prior_state,
    estimate_upright,
    eta_gravity_sensitivity,
    eta_variance_of_prior_state,
    gravity_prior_residuals_and_jacobian,
    refine_pose_gravity_prior,
    refine_upright,
    upright_3pt,
    upright_3pt_batch,
    upright_essential,
    upright_eta_gravity_variance,
    upright_residuals_and_jacobian,
)
from tests.pipeline.two_view_data import make_pair, orbit_pair, random_pair


def _rotation_gap_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle between two rotations, exact near 0: ``||R_a - R_b||_F / sqrt 2 = 2 sin(a/2)``.

    ``geodesic_angle_rad`` takes an arccos of the trace, whose resolution near 0 is
    ``sqrt(2 ulp(1))`` = 1.5e-8 rad per ulp: a rotation right to 1e-16 reads as
    1.5e-8, 2.1e-8 or 3.0e-8 (the triad tests below failed so at suite seeds 10, 12).
    """
    return float(np.linalg.norm(R_a - R_b) / math.sqrt(2.0))


# --- helpers ---------------------------------------------------------------------------


def test_tangent_basis_is_orthonormal(rng):
    for _ in range(20):
        t = rng.normal(size=3)
        t /= np.linalg.norm(t)
        B = tangent_basis(t)
        np.testing.assert_allclose(B.T @ B, np.eye(2), atol=1e-14)
        np.testing.assert_allclose(t @ B, 0.0, atol=1e-14)
    # Also along the axes, where the helper switches its seed vector.
    for t in np.eye(3):
        np.testing.assert_allclose(tangent_basis(t).T @ tangent_basis(t), np.eye(2), atol=1e-15)


def test_exp_so3_about_z_is_rot_z():
    np.testing.assert_allclose(exp_so3([0.0, 0.0, 0.7]), rot_z(0.7), atol=1e-15)
    np.testing.assert_allclose(exp_so3([0.0, 0.0, 0.0]), np.eye(3), atol=0)


# --- the minimal solver ----------------------------------------------------------------


def test_upright_3pt_hand_worked_case():
    # Level frames, eta = 90 deg, t_L = (1, 0, 0); three points typed in.
    X = np.array([[1.0, 0.5, 4.0], [-1.0, 0.2, 6.0], [0.3, -0.7, 5.0]])
    R = rot_z(np.pi / 2)
    sols = upright_3pt(X, X @ R.T + [1.0, 0.0, 0.0])
    hits = [(eta, t) for eta, t in sols if abs(wrap(eta - np.pi / 2)) < 1e-10]
    assert len(hits) == 1
    assert abs(abs(hits[0][1] @ [1.0, 0.0, 0.0]) - 1.0) < 1e-10


def test_upright_3pt_rate_of_containing_the_true_pose(rng):
    """PoseLib counts how often the truth is among the solutions; we assert it."""
    trials, hits, counts = 300, 0, []
    for _ in range(trials):
        eta = rng.uniform(-np.pi, np.pi)
        t = rng.normal(size=3)
        t /= np.linalg.norm(t)
        X = rng.uniform([-2, -2, 3], [2, 2, 10], (3, 3))
        sols = upright_3pt(X, X @ rot_z(eta).T + t)
        counts.append(len(sols))
        hits += any(
            abs(wrap(e - eta)) < 1e-7 and min(np.linalg.norm(s - t), np.linalg.norm(s + t)) < 1e-6
            for e, s in sols
        )
    assert hits / trials >= 0.995
    # (U2) is sextic with the factor 1 + x^2: at most 4 real solutions, an even number.
    assert max(counts) <= 4 and all(c % 2 == 0 for c in counts)


def test_upright_3pt_solutions_satisfy_the_constraint(rng):
    b_v = rng.normal(size=(3, 3))
    b_u = rng.normal(size=(3, 3))  # not from any pose: whatever comes out must fit (U1)
    for eta, t in upright_3pt(b_v, b_u):
        res = np.einsum("ni,ni->n", np.cross(b_v @ rot_z(eta).T, b_u), np.tile(t, (3, 1)))
        assert np.abs(res).max() < 1e-9
        assert abs(np.linalg.norm(t) - 1.0) < 1e-12


def test_upright_3pt_degenerate_input_gives_no_solution():
    assert upright_3pt(np.zeros((3, 3)), np.zeros((3, 3))) == []


# --- PoseLib's triad for the three refiners --------------------------------------------


def _exact(rng, **kw):
    return make_pair(rng, pixel_noise_px=0.0, outlier_ratio=0.0, num_points=60, **kw)


def _fd_jacobian(fn, state, retract, n_params, h=1e-7):
    cols = []
    for k in range(n_params):
        d = np.zeros(n_params)
        d[k] = h
        cols.append((fn(retract(state, d)) - fn(retract(state, -d))) / (2 * h))
    return np.stack(cols, axis=1)


def test_upright_triad(rng):
    p = _exact(rng)
    xv, xu = homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)
    tL = p.G_u @ p.t_u_from_v
    args = (xv, xu, p.K_v, p.K_u, p.G_v, p.G_u)
    # 1. zero residual at the truth
    r, J = upright_residuals_and_jacobian(p.eta_true_rad, tL, *args)
    assert np.abs(r).max() < 1e-9
    # 2. analytic Jacobian = finite differences (same retraction as the refiner)
    eta0, t0 = p.eta_true_rad + 0.01, tL + [0.05, -0.02, 0.03]
    t0 /= np.linalg.norm(t0)
    _, J = upright_residuals_and_jacobian(eta0, t0, *args)

    B0 = tangent_basis(t0)

    def fn(s):
        return upright_residuals_and_jacobian(s[0], s[1], *args)[0]

    def retract_fixed_basis(s, d):  # the Jacobian is taken w.r.t. the basis at t0
        t = t0 + B0 @ d[1:]
        return (eta0 + d[0], t / np.linalg.norm(t))

    Jn = _fd_jacobian(fn, (eta0, t0), retract_fixed_basis, 3)
    np.testing.assert_allclose(J, Jn, rtol=1e-5, atol=1e-6)
    # 3. convergence from a perturbed start
    ref = refine_upright(eta0, t0, *args, max_iterations=30, tolerance=1e-14)
    assert abs(wrap(ref.eta_rad - p.eta_true_rad)) < 1e-10
    assert ref.t_u_from_v @ p.t_u_from_v > 1 - 1e-12
    assert 1 <= ref.iterations <= 30


def test_pose_triad(rng):
    p = _exact(rng)
    xv, xu = homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)
    args = (xv, xu, p.K_v, p.K_u)
    r, _ = pose_residuals_and_jacobian(p.R_u_from_v, p.t_u_from_v, *args)
    assert np.abs(r).max() < 1e-9
    R0 = exp_so3([0.01, -0.02, 0.015]) @ p.R_u_from_v
    t0 = p.t_u_from_v + [0.05, 0.0, -0.04]
    t0 /= np.linalg.norm(t0)
    _, J = pose_residuals_and_jacobian(R0, t0, *args)
    B0 = tangent_basis(t0)

    def retract(s, d):
        t = t0 + B0 @ d[3:]
        return (exp_so3(d[:3]) @ R0, t / np.linalg.norm(t))

    Jn = _fd_jacobian(
        lambda s: pose_residuals_and_jacobian(s[0], s[1], *args)[0],
        None,
        lambda _, d: retract(None, d),
        5,
    )
    np.testing.assert_allclose(J, Jn, rtol=1e-5, atol=1e-6)
    ref = refine_pose(R0, t0, *args, max_iterations=30, tolerance=1e-14)
    assert _rotation_gap_rad(ref.R_u_from_v, p.R_u_from_v) < 1e-10
    assert ref.t_u_from_v @ p.t_u_from_v > 1 - 1e-12


def test_gravity_prior_triad(rng):
    p = _exact(rng)
    xv, xu = homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)
    dv, du = down_from_level_from_cam(p.G_v), down_from_level_from_cam(p.G_u)
    s_v, s_u = np.radians(0.2), np.radians(0.3)
    # 1. zero residual at the truth (given gravity = true gravity here)
    rg, _ = gravity_prior_residuals_and_jacobian(p.R_u_from_v, dv, dv, du, s_v, s_u)
    assert np.abs(rg).max() < 1e-12
    # 2. Jacobian against finite differences along the refiner's retraction
    state = (
        exp_so3([0.003, 0.001, -0.002]) @ p.R_u_from_v,
        p.t_u_from_v,
        (dv + [0.004, -0.003, 0.002]) / np.linalg.norm(dv + [0.004, -0.003, 0.002]),
    )
    _, Jg = gravity_prior_residuals_and_jacobian(state[0], state[2], dv, du, s_v, s_u)
    Jn = _fd_jacobian(
        lambda s: gravity_prior_residuals_and_jacobian(s[0], s[2], dv, du, s_v, s_u)[0],
        state,
        _retract_prior_state,
        7,
        h=1e-8,
    )
    np.testing.assert_allclose(Jg, Jn, rtol=1e-5, atol=1e-4)
    # 3. convergence from a perturbed start to the truth (exact data, exact gravity)
    ref = refine_pose_gravity_prior(
        state[0],
        p.t_u_from_v + [0.03, 0.0, 0.0],
        xv,
        xu,
        p.K_v,
        p.K_u,
        p.G_v,
        p.G_u,
        s_v,
        s_u,
        sigma_px=0.5,
        max_iterations=50,
        tolerance=1e-15,
        min_sigma_px=0.05,
    )
    assert abs(wrap(ref.eta_rad - p.eta_true_rad)) < 1e-9
    assert _rotation_gap_rad(ref.R_u_from_v, p.R_u_from_v) < 1e-9
    assert ref.covariance.shape == (7, 7)
    assert 0 < eta_variance_of_prior_state(ref) < np.radians(0.3) ** 2


def test_gravity_prior_corrects_gravity_the_images_see(rng):
    """With sharp images the estimated gravity moves toward the truth (relative part).

    The RMS ratio over 8 pairs left (0.4, 0.95) at 19 of 200 suite seeds (2, 3, 13,
    ...; up to 1.15); pooled it is 0.71, as predicted. Over 48 pairs it lay in
    0.59-0.89 at 200 of 200 seeds (5th-95th percentile 0.62-0.80).
    """
    s = np.radians(0.5)
    errs_given, errs_est = [], []
    for _ in range(48):
        p = make_pair(rng, pixel_noise_px=0.1, outlier_ratio=0.0, gravity_sigma_rad=s)
        xv, xu = homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)
        ref = refine_pose_gravity_prior(
            p.R_u_from_v,
            p.t_u_from_v,
            xv,
            xu,
            p.K_v,
            p.K_u,
            p.G_v,
            p.G_u,
            s,
            s,
            sigma_px=0.1,
            max_iterations=30,
            tolerance=1e-12,
        )
        true_dv = down_from_level_from_cam(p.G_v_true)
        errs_given.append(np.arccos(np.clip(down_from_level_from_cam(p.G_v) @ true_dv, -1, 1)))
        errs_est.append(np.arccos(np.clip(ref.down_v_est @ true_dv, -1, 1)))
    # Fusing two equally noisy vectors halves the variance: ~0.71 of the error.
    ratio = np.sqrt(np.mean(np.square(errs_est)) / np.mean(np.square(errs_given)))
    assert 0.4 < ratio < 0.95


# --- uncertainty -------------------------------------------------------------------


def test_upright_eta_sigma_is_calibrated(rng):
    z = []
    for _ in range(30):
        p = make_pair(rng, pixel_noise_px=0.5, outlier_ratio=0.0, num_points=120)
        xv, xu = homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)
        ref = refine_upright(
            p.eta_true_rad,
            p.G_u @ p.t_u_from_v,
            xv,
            xu,
            p.K_v,
            p.K_u,
            p.G_v,
            p.G_u,
            max_iterations=30,
            tolerance=1e-12,
        )
        z.append(wrap(ref.eta_rad - p.eta_true_rad) / math.sqrt(ref.covariance[0, 0]))
    z_rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.6 < z_rms < 1.5


@pytest.mark.parametrize("pitch_deg", [0.0, 10.0, 30.0])
def test_eta_gravity_sensitivity_is_tan_squared_of_pitch(pitch_deg):
    """A tilt/roll error moves eta by sigma * tan(pitch) (issue 5): both axes summed."""
    G1 = level_from_cam_from_tilt_roll(np.radians(pitch_deg), 0.0)
    G2 = level_from_cam_from_tilt_roll(np.radians(pitch_deg), np.radians(5.0))
    R = G2.T @ rot_z(0.3) @ G1
    gv, gu = eta_gravity_sensitivity(R, G1, G2)
    expected = math.tan(math.radians(pitch_deg)) ** 2
    assert gv == pytest.approx(expected, abs=1e-8)
    assert gu == pytest.approx(expected, abs=1e-8)


# --- influential matches -------------------------------------------------------------


def test_deleted_residual_hand_worked():
    # y = a x through (1, 1), (1, 1), (1, 1), (10, 20): a = 203 / 103, and the last
    # point has leverage h = 100 / 103. Its residual 20 - 10 a = 0.29126; left out, the
    # fit is a = 1 and it misses by 20 - 10 = 10 = r / (1 - h) exactly (linear LS).
    x = np.array([1.0, 1.0, 1.0, 10.0])
    y = np.array([1.0, 1.0, 1.0, 20.0])
    a = (x @ y) / (x @ x)
    r = y - a * x
    h = x**2 / (x @ x)
    d = deleted_residuals_px(r, h)
    assert d[3] == pytest.approx(10.0, rel=1e-12)
    # The three low-leverage points keep about their residual: 0.97 / (1 - 1/103).
    assert d[0] == pytest.approx(abs(1 - 203 / 103) / (1 - 1 / 103), rel=1e-12)
    assert r[3] == pytest.approx(20 - 2030 / 103, rel=1e-12)


def test_high_leverage_wrong_match_is_dropped():
    """Regression: benchmark pair (seed 0, level 2, pair 16), gravity noise 0.2 deg.

    Match 54 is a wrong match 0.9 px from its epipolar line, in front of both cameras,
    with leverage 0.79: kept, it moved eta by 0.1 deg (5 sigma).
    """
    from benchmarks.two_view import random_pair
    from pipeline.config import TwoViewConfig
    from pipeline.two_view.route import estimate_relative_yaw

    s = math.radians(0.2)
    p = random_pair(np.random.default_rng([0, 2, 16]), gravity_sigma_rad=s)
    assert not p.is_inlier[54]
    m, info = estimate_relative_yaw(
        p.pts_v_px,
        p.pts_u_px,
        p.K_v,
        p.K_u,
        p.G_v,
        p.G_u,
        TwoViewConfig(),
        gravity_sigma_v_rad=s,
        gravity_sigma_u_rad=s,
    )
    assert not info.inlier_mask[54]
    err = abs(wrap(m.eta_rad - p.eta_true_rad))
    assert err < 3 * m.eta_sigma_rad
    assert math.degrees(err) < 0.08


def test_upright_3pt_batch_matches_the_single_solver(rng):
    b_v = rng.normal(size=(40, 3, 3))
    b_u = rng.normal(size=(40, 3, 3))
    eta, t, rows = upright_3pt_batch(b_v, b_u)
    assert eta.shape == rows.shape and t.shape == (eta.size, 3)
    for r in range(40):
        single = sorted(e for e, _ in upright_3pt(b_v[r], b_u[r]))
        batch = sorted(eta[rows == r].tolist())
        np.testing.assert_allclose(batch, single, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-12)
    empty = upright_3pt_batch(np.zeros((2, 3, 3)), np.zeros((2, 3, 3)))
    assert empty[0].size == 0 and empty[1].shape == (0, 3)


def test_upright_batch_residuals_are_the_public_sampson_batch(rng):
    """The upright RANSAC scores its hypotheses with ``sampson_error_batch_px`` (it had
    a private copy, equal bit for bit): on upright models it is the per-model Sampson
    error of ``upright_essential``, and the routes' residual at the true pose is 0."""
    p = make_pair(rng, pixel_noise_px=0.0, outlier_ratio=0.0, num_points=50)
    xh_v, xh_u = homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)
    eta = rng.uniform(-np.pi, np.pi, 6)
    t = rng.normal(size=(6, 3))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    F = np.stack(
        [
            fundamental_from_essential(upright_essential(e, tt, p.G_v, p.G_u), p.K_v, p.K_u)
            for e, tt in zip(eta, t, strict=True)
        ]
    )
    batch = sampson_error_batch_px(F, xh_v, xh_u)
    assert batch.shape == (6, 50)
    for h in range(6):  # equal to rounding (the products run in another order)
        np.testing.assert_allclose(
            batch[h], sampson_error_px(F[h], xh_v, xh_u), rtol=1e-12, atol=1e-9
        )
    t_L = p.G_u @ p.t_u_from_v  # the translation in u's level frame
    F_true = fundamental_from_essential(
        upright_essential(p.eta_true_rad, t_L, p.G_v, p.G_u), p.K_v, p.K_u
    )
    assert np.abs(sampson_error_batch_px(F_true[None], xh_v, xh_u)).max() < 1e-9
    r, _ = upright_residuals_and_jacobian(
        p.eta_true_rad, t_L, xh_v, xh_u, p.K_v, p.K_u, p.G_v, p.G_u
    )
    assert np.abs(r).max() < 1e-9


# --- near-affine pairs: the tilt the images cannot tell (U4) -------------------------


def _route_eta(p, K, G_v, G_u, sigma_rad, ratio=1.0):
    # ratio: two_view.tilt_information_ratio_max; 1 turns the U4 test on (off by default).
    from pipeline.config import TwoViewConfig
    from pipeline.two_view.route import estimate_relative_yaw

    m, info = estimate_relative_yaw(
        p.pts_v_px,
        p.pts_u_px,
        K,
        K,
        G_v,
        G_u,
        TwoViewConfig(tilt_information_ratio_max=ratio),
        gravity_sigma_v_rad=sigma_rad,
        gravity_sigma_u_rad=sigma_rad,
    )
    assert info.ok
    return wrap(m.eta_rad - p.eta_true_rad), m.eta_sigma_rad


def test_pose_focal_triad(rng):
    p = _exact(rng)
    xv, xu = homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)
    # At s = 0 the residuals and pose columns are those of the 5-DoF model.
    r5, J5 = pose_residuals_and_jacobian(p.R_u_from_v, p.t_u_from_v, xv, xu, p.K_v, p.K_u)
    r6, J6 = pose_focal_residuals_and_jacobian(
        p.R_u_from_v, p.t_u_from_v, 0.0, xv, xu, p.K_v, p.K_u
    )
    np.testing.assert_allclose(r6, r5, atol=1e-12)
    np.testing.assert_allclose(J6[:, :5], J5, rtol=1e-9, atol=1e-9)
    assert np.abs(r6).max() < 1e-9  # zero at the truth
    # Jacobian against finite differences away from the truth, s != 0.
    state = (exp_so3([0.002, -0.001, 0.003]) @ p.R_u_from_v, p.t_u_from_v, 0.03)
    B = tangent_basis(state[1])

    def retract(s, d):
        t = s[1] + B @ d[3:5]
        return (exp_so3(d[:3]) @ s[0], t / np.linalg.norm(t), s[2] + d[5])

    def fn(s):
        return pose_focal_residuals_and_jacobian(s[0], s[1], s[2], xv, xu, p.K_v, p.K_u)[0]

    _, J = pose_focal_residuals_and_jacobian(*state, xv, xu, p.K_v, p.K_u)
    np.testing.assert_allclose(J, _fd_jacobian(fn, state, retract, 6), rtol=1e-5, atol=1e-6)
    # A focal scale moves the points off their epipolar lines (it is not a gauge).
    assert np.abs(fn((p.R_u_from_v, p.t_u_from_v, 0.05))).max() > 0.1


def test_upright_eta_gravity_variance_is_the_refit_sensitivity(rng):
    """The implicit derivative matches re-fitting the upright pose with turned gravity."""
    p, K = orbit_pair(rng, gravity_sigma_rad=0.0)
    keep = p.is_inlier
    xv, xu = homogeneous(p.pts_v_px[keep]), homogeneous(p.pts_u_px[keep])
    kw = dict(max_iterations=50, tolerance=1e-15)
    ref = refine_upright(p.eta_true_rad, p.G_u @ p.t_u_from_v, xv, xu, K, K, p.G_v, p.G_u, **kw)
    s = math.radians(0.3)
    var = upright_eta_gravity_variance(ref, xv, xu, K, K, p.G_v, p.G_u, s, s)
    h = 1e-5
    g2 = 0.0
    for which in (0, 1):
        d = down_from_level_from_cam(p.G_v if which == 0 else p.G_u)
        for b in tangent_basis(d).T:
            etas = []
            for sgn in (1, -1):
                Gp = level_from_cam_from_down((d + sgn * h * b) / np.linalg.norm(d + sgn * h * b))
                Gv, Gu = (Gp, p.G_u) if which == 0 else (p.G_v, Gp)
                etas.append(
                    refine_upright(
                        ref.eta_rad, Gu @ ref.t_u_from_v, xv, xu, K, K, Gv, Gu, **kw
                    ).eta_rad
                )
            g2 += (wrap(etas[0] - etas[1]) / (2 * h)) ** 2
    assert var == pytest.approx(s**2 * g2, rel=0.02)
    # Near-affine: far above the fixed-pose figure sigma^2 (g_v + g_u) ~ (sigma tan 7.5 deg)^2.
    gv, gu = eta_gravity_sensitivity(ref.R_u_from_v, p.G_v, p.G_u)
    assert var > 100 * s**2 * (gv + gu)


def test_tilt_information_ratio_separates_near_affine_from_deep_pairs(rng):
    """kappa (U4): above 1 for the orbit pair, below 1 for the benchmark's deep scenes."""
    from pipeline.config import TwoViewConfig

    s = math.radians(0.3)
    cfg = TwoViewConfig(tilt_information_ratio_max=1.0)
    near, deep = [], []
    for _ in range(4):
        p, K = orbit_pair(rng, gravity_sigma_rad=s)
        res = estimate_upright(
            p.pts_v_px,
            p.pts_u_px,
            K,
            K,
            p.G_v,
            p.G_u,
            cfg,
            gravity_sigma_v_rad=s,
            gravity_sigma_u_rad=s,
            rng=rng,
        )
        near.append(res.tilt_information_ratio)
        s5 = math.radians(0.5)
        q = random_pair(rng, gravity_sigma_rad=s5, pixel_noise_px=0.5)
        res = estimate_upright(
            q.pts_v_px,
            q.pts_u_px,
            q.K_v,
            q.K_u,
            q.G_v,
            q.G_u,
            cfg,
            gravity_sigma_v_rad=s5,
            gravity_sigma_u_rad=s5,
            rng=rng,
        )
        deep.append(res.tilt_information_ratio)
    # Measured: orbit pairs 12-106 (20 pairs); benchmark pairs at 0.5 px and 0.5 deg median
    # 0.05, max 0.20 of 150 (0.52 at one draw here); at 0.1 deg, a prior 5 times tighter,
    # 2 of 150 reach 1.
    assert min(near) > 3.0
    assert 0.0 < max(deep) < 1.0


def test_stated_gravity_sigma_is_no_worse_than_exact_on_near_affine_pairs(rng):
    """Regression: the squirrel turntable with ``gravity_sigma_deg: 0.3`` and exact gravity.

    The focal length handed over is 5 % off, as the squirrel set's images imply. Before
    U4 the gravity re-estimated with the pose followed the images' tilt, which rests on
    the focal length: -0.47 deg mean error at 10 deg apart (z RMS 2.9) against -0.26 deg
    for the given gravity (20 pairs, benchmarks/results/two-view/near-affine; on the real
    set -1.36 against -0.22 deg).
    """
    s = math.radians(0.3)
    e_exact, e_stated, z = [], [], []
    for _ in range(5):
        p, K = orbit_pair(rng, gravity_sigma_rad=0.0, focal_error=-0.05)
        e0, _ = _route_eta(p, K, p.G_v, p.G_u, 0.0)
        e1, sd1 = _route_eta(p, K, p.G_v, p.G_u, s)
        e_exact.append(e0)
        e_stated.append(e1)
        z.append(e1 / sd1)
    rms = lambda e: math.degrees(math.sqrt(np.mean(np.square(e))))  # noqa: E731
    assert rms(e_stated) < rms(e_exact) + 0.05
    assert rms(e_stated) > 0.1  # the focal error still shows (not compared with itself)
    assert max(np.abs(z)) < 3.0


def test_stated_gravity_sigma_covers_the_error_on_near_affine_pairs(rng):
    """Gravity really 0.3 deg off: eta_sigma covers the error, the error no worse than exact.

    Measured on 20 pairs (benchmarks/results/two-view/near-affine): given gravity treated
    as exact 2.0 deg RMS, z RMS 11; stated 2.0 deg RMS, z RMS 1.1. Before U4: 0.54 deg RMS
    but all of it bias (mean -0.53 deg), z RMS 3.1.
    """
    s = math.radians(0.3)
    e_exact, e_stated, z = [], [], []
    for _ in range(8):
        p, K = orbit_pair(rng, gravity_sigma_rad=s, focal_error=-0.05)
        e0, _ = _route_eta(p, K, p.G_v, p.G_u, 0.0)
        e1, sd1 = _route_eta(p, K, p.G_v, p.G_u, s)
        e_exact.append(e0)
        e_stated.append(e1)
        z.append(e1 / sd1)
    z_rms = math.sqrt(np.mean(np.square(z)))
    assert 0.2 < z_rms < 2.0
    assert np.sqrt(np.mean(np.square(e_stated))) < 1.2 * np.sqrt(np.mean(np.square(e_exact)))


def test_gravity_prior_gain_on_the_benchmark_pairs(rng):
    """The images correct the gravity where they can (route docstring): kappa < 1 there."""
    s = math.radians(0.5)
    e_exact, e_stated, z = [], [], []
    for _ in range(12):
        p = random_pair(rng, gravity_sigma_rad=s, pixel_noise_px=0.5)
        e0, _ = _route_eta(p, p.K_v, p.G_v, p.G_u, 0.0)
        e1, sd1 = _route_eta(p, p.K_v, p.G_v, p.G_u, s)
        e_exact.append(e0)
        e_stated.append(e1)
        z.append(e1 / sd1)
    rms0 = np.sqrt(np.mean(np.square(e_exact)))
    rms1 = np.sqrt(np.mean(np.square(e_stated)))
    # Measured over 60 pairs: 2.4 deg treated as exact, 0.096 deg with the prior.
    assert 0.005 < rms1 / rms0 < 0.25
    # The sigma covers the error. The yaw starts searched these pairs (U6), so it is the
    # prior's own plus the focal share (U7, the default 2 % for these exact focal lengths):
    # z RMS 0.64, max 1.91 over 40 pairs (with U5's bound it was 0.096, conservative).
    assert max(np.abs(z)) < 4.0
    assert 0.3 < math.sqrt(np.mean(np.square(z))) < 1.5


def test_prior_sigma_is_at_least_the_given_fits_on_near_affine_pairs(rng):
    """(U5): where the yaw starts did not search the pair, the gravity-prior eta's variance
    is at least the given gravity's fit's; where they did, the prior's own stands.

    The ring pairs' prior covariance claims 0.01-0.4 deg where eta is 8-17 deg off; the
    given fit's variance, with the gravity's share, covers it. Off, the prior's own sigma
    is smaller on these pairs.
    """
    from pipeline.config import TwoViewConfig
    from pipeline.two_view.route import estimate_relative_yaw

    s = math.radians(0.5)
    for _ in range(4):
        p, K = orbit_pair(rng, gravity_sigma_rad=s, focal_error=0.0)
        sig = {}
        for on, min_inliers in ((True, 10**6), (False, 10**6), ("searched", 150)):
            m, info = estimate_relative_yaw(
                p.pts_v_px,
                p.pts_u_px,
                K,
                K,
                p.G_v,
                p.G_u,
                TwoViewConfig(
                    prior_sigma_from_given_fit=on is not False,
                    gravity_yaw_start_min_inliers=min_inliers,
                ),
                gravity_sigma_v_rad=s,
                gravity_sigma_u_rad=s,
                focal_sigma_v=0.0,
                focal_sigma_u=0.0,
            )
            assert info.ok
            sig[on] = m.eta_sigma_rad
        assert info.num_inliers >= 150
        assert sig[True] >= sig[False]
        # The given fit's sensitivity to the gravity: far above the prior's sigma here.
        assert sig[True] > 2.0 * sig[False]
        # Searched (U6): the bound is not applied.
        assert sig["searched"] < 0.5 * sig[True]


@pytest.mark.parametrize("gravity_sigma_deg", [0.0, 0.3])
def test_focal_share_covers_a_focal_error(rng, gravity_sigma_deg):
    """(U7): on near-affine pairs whose given focal lengths are off by a Gaussian 5 %,
    stated, eta_sigma covers the error; not stated, it does not.

    Measured over 24 pairs: exact gravity z RMS 2.43 (max 6.7) without the share, 1.06
    (2.65) with it; gravity stated 0.3 deg, 2.90 and 1.04.
    """
    from pipeline.config import TwoViewConfig
    from pipeline.two_view.route import estimate_relative_yaw

    s = math.radians(gravity_sigma_deg)
    z = {0.0: [], 0.05: []}
    for _ in range(16):
        p, K = orbit_pair(rng, gravity_sigma_rad=0.0, focal_error=rng.normal(0.0, 0.05))
        for f, zs in z.items():
            m, info = estimate_relative_yaw(
                p.pts_v_px,
                p.pts_u_px,
                K,
                K,
                p.G_v,
                p.G_u,
                TwoViewConfig(),
                gravity_sigma_v_rad=s,
                gravity_sigma_u_rad=s,
                focal_sigma_v=f,
                focal_sigma_u=f,
            )
            assert info.ok
            zs.append(wrap(m.eta_rad - p.eta_true_rad) / m.eta_sigma_rad)
    rms = {f: math.sqrt(np.mean(np.square(v))) for f, v in z.items()}
    assert 0.6 < rms[0.05] < 1.5 and max(np.abs(z[0.05])) < 4.0, rms
    assert rms[0.0] > 1.5 * rms[0.05], rms


def test_focal_share_is_the_propagated_focal_error(rng):
    """(U7) against brute force: ``beta`` is the change of the refitted eta per unit
    focal log-scale (refit with both K scaled), and with an uninformative pair and a
    zero gradient the share is ``beta^2 sigma_f^2``."""
    from pipeline.two_view.upright import _focal_share, eta_focal_variance_of_upright

    p, K = orbit_pair(rng, gravity_sigma_rad=0.0, focal_error=0.0)
    from pipeline.config import TwoViewConfig

    cfg = TwoViewConfig()
    res = estimate_upright(
        p.pts_v_px, p.pts_u_px, K, K, p.G_v, p.G_u, cfg, rng=np.random.default_rng(0)
    )
    ref, m = res.refinement, res.inlier_mask
    xv, xu = homogeneous(p.pts_v_px)[m], homogeneous(p.pts_u_px)[m]
    h = 1e-3
    etas = []
    for sgn in (1.0, -1.0):
        D = np.diag([math.exp(sgn * h), math.exp(sgn * h), 1.0])
        r = refine_upright(
            ref.eta_rad,
            p.G_u @ ref.t_u_from_v,
            xv,
            xu,
            K @ D,
            K @ D,
            p.G_v,
            p.G_u,
            max_iterations=50,
            tolerance=1e-12,
        )
        etas.append(r.eta_rad)
    beta_fd = wrap(etas[0] - etas[1]) / (2 * h)
    # The share at a tiny sigma_f: beta^2 sigma_f^2 (the pair's own information and its
    # focal estimate negligible against the prior).
    sf = 1e-5
    share = eta_focal_variance_of_upright(ref, xv, xu, K, K, p.G_v, p.G_u, sf)
    assert math.sqrt(share) / sf == pytest.approx(abs(beta_fd), rel=0.05)
    # The algebra on a toy information matrix: eta = p0, s coupled to p0.
    H = np.array([[4.0, 1.0], [1.0, 2.0]])
    share = _focal_share(H, np.zeros(2), np.array([1.0]), 0.1)
    beta = -1.0 / 4.0
    assert share == pytest.approx(beta**2 / (2.0 - 0.25 + 100.0))
    assert _focal_share(H, np.zeros(2), np.array([1.0]), 0.0) == 0.0


def test_eta_of_state_is_the_checked_gravity_path(rng):
    """The lean eta of the gravity-prior state against level_from_cam_from_down."""
    from pipeline.two_view.upright import _eta_of_state, _eta_of_state_checked

    for _ in range(200):
        R = exp_so3(rng.normal(scale=1.0, size=3))
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if abs(d[2]) > 0.99 or abs((R @ d)[2]) > 0.99:
            continue  # an axis within 8 deg of the vertical: both raise
        assert abs(wrap(_eta_of_state(R, d) - _eta_of_state_checked(R, d))) < 1e-13
    # Near the vertical the lean path defers to the checked one, which refuses.
    with pytest.raises(Exception, match="vertical"):
        _eta_of_state(np.eye(3), np.array([0.0, 0.0, 1.0]))


def test_yaw_starts_leave_a_wrong_basin_for_the_cheaper_true_one(rng):
    """(U6): handed a refinement 10 deg off, the starts about the vertical end in the true
    basin, which the MAP cost prefers by far; with a margin no start can meet, the
    refinement handed in comes back unchanged."""
    from benchmarks.two_view import orbit_pair
    from pipeline.config import TwoViewConfig
    from pipeline.two_view.ambiguity import translations_at_yaws
    from pipeline.two_view.epipolar import normalized_from_pixel
    from pipeline.two_view.upright import _GravityPriorFit, refine_pose_gravity_prior

    cfg = TwoViewConfig()
    s = math.radians(0.5)
    thr = cfg.ransac_threshold_px
    common = dict(max_iterations=30, tolerance=1e-10, min_sigma_px=cfg.min_pixel_sigma_px)
    for _ in range(3):
        p, K = orbit_pair(rng, gravity_sigma_rad=s)
        x_v, x_u = normalized_from_pixel(p.pts_v_px, K), normalized_from_pixel(p.pts_u_px, K)
        xh_v, xh_u = homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)
        fit = _GravityPriorFit(xh_v, xh_u, x_v, x_u, K, K, p.G_v, p.G_u, s, s, thr, thr / K[0, 0])
        R0 = p.G_u.T @ rot_z(p.eta_true_rad) @ p.G_v
        good, _ = fit.refine(R0, p.t_u_from_v, 0.5, common)
        assert abs(wrap(good.eta_rad - p.eta_true_rad)) < math.radians(1.0)
        eta_off = p.eta_true_rad + math.radians(10.0)
        (t_off,) = translations_at_yaws(
            p.pts_v_px, p.pts_u_px, K, K, p.G_v, p.G_u, [eta_off], p.t_u_from_v, threshold_px=thr
        )
        R_off = p.G_u.T @ rot_z(eta_off) @ p.G_v
        off_common = dict(common, max_iterations=0)
        wrong = refine_pose_gravity_prior(
            R_off,
            t_off,
            xh_v,
            xh_u,
            K,
            K,
            p.G_v,
            p.G_u,
            s,
            s,
            sigma_px=0.5,
            cauchy_scale_px=thr,
            **off_common,
        )  # the Cauchy pass keeps sigma_px, the costs' unit
        wrong_mask = np.ones(len(xh_v), bool)
        assert fit.map_cost(wrong, 0.5) > fit.map_cost(good, 0.5) + 100.0
        kw = dict(step_rad=math.radians(4.0), starts=4, search_samples=24)
        best, _ = fit.best_of_yaw_starts(
            wrong, wrong_mask, p.pts_v_px, p.pts_u_px, common, min_dchi2=25.0, **kw
        )
        assert abs(wrap(best.eta_rad - good.eta_rad)) < math.radians(0.2)
        same, same_mask = fit.best_of_yaw_starts(
            wrong, wrong_mask, p.pts_v_px, p.pts_u_px, common, min_dchi2=1e12, **kw
        )
        assert same is wrong and same_mask is wrong_mask
