"""Tests of pipeline/refine/bundle.py, after PoseLib's solver tests: zero residual at the
truth, the analytic Jacobian against central differences, convergence from a perturbed
start, and the gauge (anchor yaw and position, one coordinate of a second camera) held;
and the per-observation sigmas (whitened residuals)."""

import dataclasses

import numpy as np
import pytest

from pipeline.refine.bundle import (
    BundleGauge,
    BundleOptions,
    BundleProblem,
    BundleState,
    inverse_3x3,
    jacobian,
    residuals,
    solve_bundle,
    whitened_residuals,
    world_from_cam,
)
from synth.bundle_scene import scene


def _perturbed(truth, rng, gauge):
    N = len(truth.yaw_rad)
    yaw = truth.yaw_rad + rng.normal(0, 0.01, N)
    pos = truth.position + rng.normal(0, 0.05, (N, 3))
    yaw[gauge.anchor] = truth.yaw_rad[gauge.anchor]
    pos[gauge.anchor] = truth.position[gauge.anchor]
    pos[gauge.scale_camera, gauge.scale_axis] = truth.position[gauge.scale_camera, gauge.scale_axis]
    return BundleState(
        yaw, pos, truth.gravity_rad.copy(), truth.points + rng.normal(0, 0.05, truth.points.shape)
    )


def test_convention_yaw_turns_the_optical_axis_counter_clockwise():
    G = np.array([[[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]])
    R = world_from_cam(np.array([0.3]), np.zeros((1, 2)), G)
    axis = R[0] @ [0.0, 0.0, 1.0]
    assert np.allclose(axis, [np.cos(0.3), np.sin(0.3), 0.0], atol=1e-15)


def test_zero_residual_at_the_truth():
    problem, truth, _ = scene(seed=0)
    assert np.abs(residuals(problem, truth)).max() < 1e-9


@pytest.mark.parametrize("sigmas", [False, True])
@pytest.mark.parametrize("gravity", [0.0, 0.02])
def test_analytic_jacobian_matches_central_differences(gravity, sigmas):
    problem, truth, _ = scene(seed=1)
    if sigmas:  # unequal per-observation sigmas: the Jacobian of the whitened residuals
        s = np.random.default_rng(5).uniform(0.3, 6.0, len(problem.obs_camera))
        problem = dataclasses.replace(problem, obs_sigma=s)
    residuals = whitened_residuals
    st = BundleState(truth.yaw_rad, truth.position, truth.gravity_rad + gravity, truth.points)
    Jc, Jx = jacobian(problem, st)
    h = 1e-6
    for cam in (0, 4):
        sel = problem.obs_camera == cam
        for k in range(6):

            def moved(step, k=k, cam=cam):
                y, c, g = st.yaw_rad.copy(), st.position.copy(), st.gravity_rad.copy()
                if k == 0:
                    y[cam] += step
                elif k < 4:
                    c[cam, k - 1] += step
                else:
                    g[cam, k - 4] += step
                return residuals(problem, BundleState(y, c, g, st.points))

            fd = (moved(h) - moved(-h)) / (2 * h)
            # central differences are exact to ~1e-7 px here (h^2 * third derivative)
            assert np.abs(fd[sel] - Jc[sel, :, k]).max() < 1e-5 * max(1.0, np.abs(fd[sel]).max())
    j = problem.obs_point[0]
    sel = problem.obs_point == j
    for k in range(3):
        X = st.points.copy()
        X[j, k] += h
        rp = residuals(problem, BundleState(st.yaw_rad, st.position, st.gravity_rad, X))
        X[j, k] -= 2 * h
        rm = residuals(problem, BundleState(st.yaw_rad, st.position, st.gravity_rad, X))
        fd = (rp - rm) / (2 * h)
        assert np.abs(fd[sel] - Jx[sel, :, k]).max() < 1e-5 * max(1.0, np.abs(fd[sel]).max())
    if sigmas:  # and it is the plain Jacobian divided by each observation's sigma
        plain = dataclasses.replace(problem, obs_sigma=None)
        Jc0, Jx0 = jacobian(plain, st)
        np.testing.assert_allclose(Jc * problem.obs_sigma[:, None, None], Jc0, rtol=1e-12)
        np.testing.assert_allclose(Jx * problem.obs_sigma[:, None, None], Jx0, rtol=1e-12)
        assert np.abs(Jc - Jc0).max() > 1.0


def test_obs_sigma_is_checked():
    problem, _, _ = scene(seed=0)
    n = len(problem.obs_camera)
    with pytest.raises(ValueError, match=rf"obs_sigma must have shape \({n},\)"):
        dataclasses.replace(problem, obs_sigma=np.ones(n - 1))
    with pytest.raises(ValueError, match="finite and > 0"):
        dataclasses.replace(problem, obs_sigma=np.r_[0.0, np.ones(n - 1)])
    assert isinstance(dataclasses.replace(problem, obs_sigma=np.ones(n)), BundleProblem)


def test_converges_from_a_perturbed_start_and_holds_the_gauge():
    problem, truth, _ = scene(seed=2)
    gauge = BundleGauge(anchor=0, scale_camera=8, scale_axis=0)
    start = _perturbed(truth, np.random.default_rng(3), gauge)
    res = solve_bundle(problem, start, gauge, BundleOptions(huber_px=0.0))
    assert res.converged
    assert res.initial_cost > 1e3 and res.cost < 1e-12
    # exact recovery without noise: the gauge fixes everything, so the truth is the solution
    assert np.abs(res.state.yaw_rad - truth.yaw_rad).max() < 1e-9
    assert np.abs(res.state.position - truth.position).max() < 1e-8
    # the gauge parameters never moved
    assert res.state.yaw_rad[0] == start.yaw_rad[0]
    assert np.array_equal(res.state.position[0], start.position[0])
    assert res.state.position[8, 0] == start.position[8, 0]
    assert res.yaw_sigma_rad[0] == 0.0


@pytest.mark.slow
def test_yaw_sigma_matches_the_scatter_under_pixel_noise():
    # 1 px noise; the covariance's yaw sigma against the RMS error over 12 scenes: a
    # first-order estimate from 12 samples, so a factor-2 band (the sample RMS alone
    # scatters by ~20 % at 12 samples).
    errs, sig = [], []
    for seed in range(12):
        problem, truth, _ = scene(seed=100 + seed, noise_px=1.0, n_points=250)
        gauge = BundleGauge(0, 8, 0)
        res = solve_bundle(problem, truth, gauge, BundleOptions(huber_px=0.0))
        errs.append(res.state.yaw_rad[4] - truth.yaw_rad[4])
        sig.append(res.yaw_sigma_rad[4])
    ratio = np.sqrt(np.mean(np.square(errs))) / np.mean(sig)
    assert 0.5 < ratio < 2.0


def test_gravity_is_refined_under_its_prior():
    problem, truth, _ = scene(seed=4, gravity_sigma_rad=np.radians(0.5))
    # the truth has gravity corrections 0; start the gravity 0.3 deg off: the data pull it back
    gauge = BundleGauge(0, 8, 0)
    st = BundleState(
        truth.yaw_rad, truth.position, truth.gravity_rad + np.radians(0.3), truth.points
    )
    res = solve_bundle(problem, st, gauge, BundleOptions(huber_px=0.0))
    assert np.abs(res.state.gravity_rad).max() < np.radians(0.01)
    assert np.abs(res.state.yaw_rad - truth.yaw_rad).max() < np.radians(0.01)


def _scale_noise_scene(seed, sigma0_px=0.15):
    """The scene with noise proportional to a known per-observation scale, SIFT-like:
    octaves 1, 2, 4, 8 (halving counts), a log-uniform spread within each."""
    problem, truth, _ = scene(seed=seed, n_points=300)
    rng = np.random.default_rng(1000 + seed)
    n = len(problem.obs_camera)
    octave = rng.choice(4, n, p=[0.53, 0.27, 0.13, 0.07])
    scale = 2.0 ** (octave + rng.random(n))
    noisy = problem.obs_px + sigma0_px * scale[:, None] * rng.standard_normal((n, 2))
    return dataclasses.replace(problem, obs_px=noisy), truth, scale


def test_scale_weighting_beats_uniform_and_its_sigma_is_calibrated():
    """Noise sigma0 * scale_o: weighing by 1 / scale^2 is the Gauss-Markov estimator, so its
    yaw error is lower than the uniform one's (summed over seeds, and in most seeds), and
    its covariance (scaled by the whitened residuals' variance) states that error: the
    std of z = error / sigma over 8 seeds x 8 free yaws is near 1 (sd of a 64-sample std
    about 0.09; 0.7-1.4 allowed)."""
    gauge = BundleGauge(0, 8, 0)
    opt = BundleOptions(huber_px=0.0)
    e_uni, e_sc, z, wins = [], [], [], 0
    for seed in range(8):
        problem, truth, scale = _scale_noise_scene(200 + seed)
        uni = solve_bundle(problem, truth, gauge, opt)
        sc = solve_bundle(dataclasses.replace(problem, obs_sigma=scale), truth, gauge, opt)
        assert uni.converged and sc.converged
        free = np.arange(1, len(truth.yaw_rad))
        du = uni.state.yaw_rad[free] - truth.yaw_rad[free]
        ds = sc.state.yaw_rad[free] - truth.yaw_rad[free]
        e_uni.append(np.mean(du**2))
        e_sc.append(np.mean(ds**2))
        wins += e_sc[-1] < e_uni[-1]
        z.extend(ds / sc.yaw_sigma_rad[free])
    rms_uni, rms_sc = np.sqrt(np.mean(e_uni)), np.sqrt(np.mean(e_sc))
    assert rms_sc < 0.8 * rms_uni, (rms_sc, rms_uni)
    assert wins >= 6, wins
    assert 0.7 < np.std(z) < 1.4, np.std(z)
    assert np.all(np.isfinite(z))


def test_focal_scale_gradient_matches_central_differences():
    import dataclasses

    from pipeline.refine.bundle import BundleOptions, focal_scale_gradient, robust_cost

    problem, truth, _ = scene(seed=3, noise_px=0.5, n_side=3, n_points=200)
    rng = np.random.default_rng(1)
    sig = rng.uniform(0.5, 2.0, len(problem.obs_camera))
    problem = dataclasses.replace(problem, obs_sigma=sig)
    opts = BundleOptions(huber_px=1.0)
    st = dataclasses.replace(
        truth, points=truth.points + 0.01 * rng.standard_normal(truth.points.shape)
    )

    def cost(ls):
        K = problem.K.copy()
        K[:, 0, 0] *= np.exp(ls)
        K[:, 1, 1] *= np.exp(ls)
        return robust_cost(dataclasses.replace(problem, K=K), st, opts)

    h = 1e-6
    fd = (cost(h) - cost(-h)) / (2 * h)
    g = focal_scale_gradient(problem, st, opts)
    assert g == pytest.approx(fd, rel=1e-5)
    assert abs(g) > 1.0  # not a trivially zero gradient


def test_inverse_3x3_matches_numpy_and_defers_a_singular_block():
    rng = np.random.default_rng(7)
    A = rng.standard_normal((500, 3, 3))
    A = np.einsum("mij,mkj->mik", A, A) + 1e-3 * np.eye(3)  # normal-equation blocks
    A[0] = np.diag([1e-6, 1.0, 1e6])  # badly conditioned
    expected = np.linalg.inv(A)
    assert np.allclose(inverse_3x3(A), expected, rtol=1e-9, atol=0)
    assert np.allclose(inverse_3x3(-A[:3]), -expected[:3], rtol=1e-9, atol=0)
    A[1] = 0.0
    with pytest.raises(np.linalg.LinAlgError):
        inverse_3x3(A)


def test_camera_step_rule_stops_once_the_cameras_are_done():
    # Outliers in the Huber tail keep the cost creeping down for tens of iterations after
    # the cameras have settled; the rule stops there, within a hundredth of a sigma.
    problem, truth, _ = scene(seed=6, noise_px=0.5, n_points=300, outlier_fraction=0.1)
    gauge = BundleGauge(0, 8, 0)
    start = _perturbed(truth, np.random.default_rng(7), gauge)
    full = solve_bundle(problem, start, gauge, BundleOptions(max_iterations=200))
    early = solve_bundle(problem, start, gauge, BundleOptions(camera_step_sigmas=0.01))
    assert early.message == "converged (camera step)", early.message
    assert early.iterations < full.iterations
    free = full.yaw_sigma_rad > 0
    off = np.abs(early.state.yaw_rad - full.state.yaw_rad)[free] / full.yaw_sigma_rad[free]
    assert off.max() < 0.05, off.max()
    # Off (the default), the same start runs to the cost rule.
    assert solve_bundle(problem, start, gauge, BundleOptions()).message != early.message


def test_yaw_focal_sensitivity_matches_readjusting_with_a_scaled_focal_length():
    from pipeline.refine.bundle import yaw_focal_sensitivity

    problem, truth, _ = scene(seed=4, noise_px=0.3)
    gauge = BundleGauge(anchor=0, scale_camera=8, scale_axis=0)
    opts = BundleOptions(huber_px=0.0, max_iterations=50, camera_step_sigmas=0.0)
    sol = solve_bundle(problem, truth, gauge, opts).state
    D = yaw_focal_sensitivity(problem, sol, gauge, opts)
    assert np.all(D[0] == 0.0)  # the anchor's yaw is held
    h = 1e-5
    for i in (0, 3, 7):
        moved = []
        for e in (h, -h):
            K = problem.K.copy()
            K[i, 0, 0] *= np.exp(e)
            K[i, 1, 1] *= np.exp(e)
            r = solve_bundle(dataclasses.replace(problem, K=K), sol, gauge, opts)
            moved.append(r.state.yaw_rad)
        fd = (moved[0] - moved[1]) / (2 * h)
        # Gauss-Newton's H leaves out the residuals' curvature terms: 0.1-0.2 % at 0.3 px.
        assert np.abs(D[:, i] - fd).max() <= 5e-3 * np.abs(fd).max()
        assert np.abs(D[:, i]).max() > 1e-3  # a focal length does turn the yaws
