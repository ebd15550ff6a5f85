"""Tests of pipeline/refine/network.py: the whole refinement of one component."""

import numpy as np

from pipeline.refine.network import RefineOptions, refine_component
from synth.bundle_scene import scene


def _inputs(seed, noise_px=0.0, **kw):
    problem, truth, K = scene(seed=seed, noise_px=noise_px, **kw)
    order = np.argsort(problem.obs_point, kind="stable")  # observations grouped by track
    N = len(truth.yaw_rad)
    return (
        np.repeat(K[None], N, 0),
        problem.G,
        problem.obs_camera[order],
        problem.obs_point[order],
        problem.obs_px[order],
        truth,
    )


def test_exact_yaws_recovered_from_a_wrong_two_step_start():
    K, G, oc, ot, opx, truth = _inputs(seed=7)
    N = len(K)
    yaw_true = truth.yaw_rad - truth.yaw_rad[0]  # anchor 0 at 0
    rng = np.random.default_rng(8)
    two_step = yaw_true + np.r_[0.0, rng.normal(0, np.radians(0.3), N - 1)]
    r = refine_component(
        K, G, np.zeros(N), np.full(N, np.nan), two_step, np.ones(N, bool), 0,
        oc, ot, np.arange(len(oc)), opx, RefineOptions(max_iterations=50),
    )  # fmt: skip
    assert r.accepted, r.reason
    # Without noise the truth is the minimum: yaws exact to rounding, 0.3 deg off at the start.
    assert np.abs(r.yaw_rad - yaw_true).max() < 1e-7
    assert r.yaw_refined[1:].all() and not r.yaw_refined[0]
    assert r.rms_refined_px < 1e-5 < r.rms_two_step_px
    # Positions in the anchor's frame: x = y = 0 below the anchor; up to scale the truth.
    c = truth.position - truth.position[0]
    Rz = np.array([[np.cos(-truth.yaw_rad[0]), -np.sin(-truth.yaw_rad[0])],
                   [np.sin(-truth.yaw_rad[0]), np.cos(-truth.yaw_rad[0])]])  # fmt: skip
    xy = c[:, :2] @ Rz.T
    assert np.abs(r.position_m[0, :2]).max() < 1e-9
    s = np.sum(r.position_m[:, :2] * xy) / np.sum(r.position_m[:, :2] ** 2)
    assert np.abs(s * r.position_m[:, :2] - xy).max() < 1e-5


def test_too_few_tracks_is_rejected_with_the_reason_and_the_two_step_yaws_kept():
    K, G, oc, ot, opx, truth = _inputs(seed=9, n_points=40)
    N = len(K)
    yaw = truth.yaw_rad - truth.yaw_rad[0]
    r = refine_component(
        K, G, np.zeros(N), np.full(N, np.nan), yaw, np.ones(N, bool), 0,
        oc, ot, np.arange(len(oc)), opx, RefineOptions(min_tracks=1000),
    )  # fmt: skip
    assert not r.accepted and "refine.min_tracks = 1000" in r.reason
    assert np.array_equal(r.yaw_rad, yaw)


def test_final_pass_test_rejects_at_its_level_under_the_null():
    """Statistics against theory: d ~ N(0, C) exceeds the chi2 quantile with probability
    alpha. 2000 draws: the binomial sd of the rate at alpha = 0.05 is 0.0049; 4 sd allowed."""
    from pipeline.refine.network import final_pass_test

    rng = np.random.default_rng(3)
    N = 6
    A = rng.normal(size=(N, N)) * 1e-4
    C = A @ A.T
    C[0, :] = C[:, 0] = 0.0  # the anchor: held, not tested
    L = np.linalg.cholesky(C[1:, 1:])
    hits = 0
    for _ in range(2000):
        d = np.r_[0.0, L @ rng.standard_normal(N - 1)]
        t = final_pass_test(d, C, 0.05)
        assert t.dof == N - 1
        hits += t.significant
    assert abs(hits / 2000 - 0.05) < 4 * 0.0049
    # A move of 5 sigma along one yaw is always beyond the noise.
    d = np.zeros(N)
    d[2] = 5 * np.sqrt(C[2, 2])
    assert final_pass_test(d, C, 0.01).significant


def test_final_pass_is_not_kept_when_the_noise_is_gaussian():
    """Gaussian pixel noise, no outliers: the tighter Huber pass moves the yaws only by
    noise, the test keeps the first adjustment (yaws exactly those of one adjustment)."""
    K, G, oc, ot, opx, truth = _inputs(seed=11, noise_px=0.5)
    N = len(K)
    yaw = truth.yaw_rad - truth.yaw_rad[0]
    common = (K, G, np.zeros(N), np.full(N, np.nan), yaw, np.ones(N, bool), 0,
              oc, ot, np.arange(len(oc)), opx)  # fmt: skip
    r = refine_component(*common, RefineOptions(final_huber_sigmas=1.5))
    r0 = refine_component(*common, RefineOptions(final_huber_sigmas=0.0))
    assert r.accepted and r0.accepted
    assert r.final_pass is not None and not r.final_pass.significant
    assert r0.final_pass is None
    assert any("not kept" in n for n in r.notes), r.notes
    assert np.array_equal(r.yaw_rad, r0.yaw_rad)
    # Theory: the change has covariance (1/eff - 1) C with eff ~ 0.95 for Huber at 1.5
    # sigma, so E[chi2] ~ 0.05 dof = 0.4 here (measured 0.44); far below the bound 20.1.
    assert r.final_pass.dof == N - 1 and r.final_pass.chi2 < 2.0
    # With the test's level at 1 - 1e-9 the final pass is kept and moves the yaws.
    opt = RefineOptions(final_huber_sigmas=1.5, final_pass_alpha=1 - 1e-9)
    r1 = refine_component(*common, opt)
    assert r1.final_pass.significant and any(") kept" in n for n in r1.notes), r1.notes
    assert not np.array_equal(r1.yaw_rad, r0.yaw_rad)


def test_two_step_yaws_kept_when_they_are_better_determined():
    K, G, oc, ot, opx, truth = _inputs(seed=12, noise_px=0.5)
    N = len(K)
    yaw = truth.yaw_rad - truth.yaw_rad[0]
    common = (K, G, np.zeros(N), np.full(N, np.nan), yaw, np.ones(N, bool), 0,
              oc, ot, np.arange(len(oc)), opx, RefineOptions())  # fmt: skip
    # Stated two-step sigmas far above the refined ones: refined kept.
    r = refine_component(*common, np.r_[0.0, np.full(N - 1, np.radians(1.0))])
    assert r.accepted, r.reason
    assert any("RMS yaw sigma" in n for n in r.notes)
    # Far below: the two-step yaws are better determined and are kept, with the reason.
    r = refine_component(*common, np.r_[0.0, np.full(N - 1, 1e-9)])
    assert not r.accepted and "not better determined" in r.reason
    assert np.array_equal(r.yaw_rad, yaw)


def _tilted_gravity(G_true, sigma_rad, seed):
    """Given gravity: the true down vectors turned by ``(a, b) ~ N(0, sigma)`` about the
    level x, y axes, and its level frames as cameras.yaml's down vector gives them."""
    from pipeline.geometry.gravity import level_from_cam_from_down
    from pipeline.refine.bundle import world_from_cam

    ab = np.random.default_rng(seed).normal(0.0, sigma_rad, (len(G_true), 2))
    M = world_from_cam(np.zeros(len(G_true)), ab, np.repeat(np.eye(3)[None], len(G_true), 0))
    down = np.einsum("nji,njk,k->ni", G_true, M, np.array([0.0, 0.0, -1.0]))
    G_given = np.stack([level_from_cam_from_down(d / np.linalg.norm(d)) for d in down])
    true_down = np.einsum("nji,j->ni", G_true, np.array([0.0, 0.0, -1.0]))
    return G_given, true_down


def _refine_tilted(seed, sigma_deg, prior, noise_px=0.3, stated_deg=None):
    K, G, oc, ot, opx, truth = _inputs(seed=seed, noise_px=noise_px, n_side=4, n_points=800)
    N = len(K)
    G_given, true_down = _tilted_gravity(G, np.radians(sigma_deg), seed + 100)
    yaw_true = truth.yaw_rad - truth.yaw_rad[0]
    stated = np.zeros(N) if stated_deg is None else np.radians(np.asarray(stated_deg, float))
    r = refine_component(
        K, G_given, stated, np.full(N, np.nan), yaw_true, np.ones(N, bool), 0,
        oc, ot, np.arange(len(oc)), opx,
        RefineOptions(max_iterations=30, gravity_prior=prior, final_huber_sigmas=0),
    )  # fmt: skip
    assert r.accepted, r.reason
    err = r.yaw_rad - yaw_true
    return r, float(np.degrees(np.sqrt(np.mean(err**2)))), (G_given, true_down)


def test_gravity_sigma_estimate_recovers_the_given_gravitys_error():
    # Given gravity off by 0.3 deg per axis (16 cameras, 32 priors): the variance-component
    # estimate is unbiased to its own spread (about 1 / sqrt(2 * 32) = 13 % per draw).
    ratios = []
    for seed in range(4):
        r, _, _ = _refine_tilted(seed, 0.3, "estimate")
        g = r.gravity_sigma
        assert g is not None and g.converged and not g.at_floor
        assert 0.5 * g.num_priors < g.redundancy <= g.num_priors
        ratios.append(np.degrees(g.scale) / 0.3)
    assert 0.5 < min(ratios) and max(ratios) < 2.0, ratios
    assert 0.8 < np.mean(ratios) < 1.25, ratios


def test_estimated_gravity_prior_beats_trusting_a_tilted_gravity():
    # Trusting a gravity that is 0.3 deg off bends the yaws; estimating its sigma and the
    # corrections recovers them (the corrections themselves close to the true tilts).
    from pipeline.stages.refine import _down_of

    worse, better = [], []
    for seed in range(3):
        _, e_given, _ = _refine_tilted(seed, 0.3, "given")
        r, e_est, (G_given, true_down) = _refine_tilted(seed, 0.3, "estimate")
        worse.append(e_given)
        better.append(e_est)
        assert r.gravity_refined and r.gravity_test.significant

        # The refined down vectors are nearer the truth than the given ones (their common
        # tilt, a turn of the whole scene, is held by the priors alone).
        def ang(d, t=true_down):
            return np.degrees(np.arccos(np.clip(np.sum(d * t, 1), -1, 1)))

        given_down = np.einsum("nji,j->ni", G_given, np.array([0.0, 0.0, -1.0]))
        a_ref = np.sqrt(np.mean(ang(_down_of(r.world_from_cam)) ** 2))
        a_giv = np.sqrt(np.mean(ang(given_down) ** 2))
        assert a_ref < 0.4 * a_giv, (a_ref, a_giv)
    assert np.mean(better) < 0.5 * np.mean(worse), (better, worse)


def test_gravity_sigma_estimate_goes_to_the_floor_when_the_gravity_is_exact():
    for seed in range(2):
        r_est, e_est, _ = _refine_tilted(seed, 0.0, "estimate")
        _, e_given, _ = _refine_tilted(seed, 0.0, "given")
        g = r_est.gravity_sigma
        # Exact gravity: only the pixel noise moves the corrections, and the estimate says so.
        assert np.degrees(g.scale) < 0.02, np.degrees(g.scale)
        # ... and the given gravity is held: refining it does not move the yaws beyond noise.
        assert not r_est.gravity_refined
        assert np.isclose(e_est, e_given, rtol=1e-6, atol=1e-9), (e_est, e_given)


def test_refined_gravity_is_written_in_the_cameras_file_convention():
    from pipeline.geometry.gravity import level_from_cam_from_down
    from pipeline.refine.bundle import world_from_cam
    from pipeline.stages.refine import _down_of, _given_down

    d = np.array([0.1, 0.9, 0.3])
    d /= np.linalg.norm(d)
    G = level_from_cam_from_down(d)
    # No correction: the cameras file's own down vector (unit, optical frame).
    assert np.allclose(_given_down(G), d)
    R0 = world_from_cam(np.array([0.7]), np.zeros((1, 2)), G[None])
    assert np.allclose(_down_of(R0)[0], d)
    # A correction a about the level x axis (forward) tilts down by exactly a, sideways.
    a = np.radians(0.4)
    R = world_from_cam(np.array([0.7]), np.array([[a, 0.0]]), G[None])
    d2 = _down_of(R)[0]
    assert np.isclose(np.linalg.norm(d2), 1.0)
    assert np.isclose(np.arccos(d2 @ d), a)
    assert np.allclose(R[0].T @ np.array([0.0, 0.0, -1.0]), d2)


def test_refined_yaw_is_the_optical_axis_azimuth_after_a_gravity_correction():
    from pipeline.geometry.gravity import level_from_cam_from_down
    from pipeline.refine.bundle import world_from_cam
    from pipeline.refine.network import conventions_yaw

    # Two cameras pitched 35 deg down; camera 1's gravity corrected by 0.5 deg about its
    # level forward axis: its adjustment yaw is no longer its heading (about 0.35 deg off).
    d = np.array([0.0, np.cos(np.radians(35)), np.sin(np.radians(35))])
    G = np.stack([level_from_cam_from_down(d)] * 2)
    yaw = np.array([0.0, 0.3])
    ab = np.array([[0.0, 0.0], [np.radians(0.5), 0.0]])
    theta, Q, R = conventions_yaw(yaw, ab, G, 0, 0.0)
    assert np.allclose(Q, np.eye(3)) and theta[0] == 0.0
    R1 = world_from_cam(yaw, ab, G)[1]
    # CONVENTIONS.md: R = Rz(theta) G' with G' the level frame of the corrected gravity.
    G1 = level_from_cam_from_down(R1.T @ np.array([0.0, 0.0, -1.0]))
    c, s = np.cos(theta[1]), np.sin(theta[1])
    assert np.allclose(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ G1, R1, atol=1e-12)
    assert 0.3 < np.degrees(abs(theta[1] - yaw[1])) < 0.4
    # An anchor with a corrected gravity keeps its yaw: the world turns instead.
    theta2, Q2, R2 = conventions_yaw(yaw, ab[::-1], G, 0, 0.0)
    assert theta2[0] == 0.0 and not np.allclose(Q2, np.eye(3))
    assert np.allclose(R2, np.einsum("ij,njk->nik", Q2, world_from_cam(yaw, ab[::-1], G)))


def test_stated_gravity_sigmas_are_relative_weights_of_the_estimate():
    # cameras.yaml says 0.5 deg for every camera; the tilts are 0.3 deg off: the estimate
    # is the images' 0.3 deg, not the stated 0.5 (nor clipped at a bound).
    N = 16
    ratios = []
    for seed in range(3):
        r, e_est, _ = _refine_tilted(seed, 0.3, "estimate", stated_deg=np.full(N, 0.5))
        g = r.gravity_sigma
        assert g.converged and not g.at_floor
        assert np.allclose(g.sigma_rad, g.scale)  # equal stated sigmas: one sigma for all
        ratios.append(np.degrees(g.scale) / 0.3)
    assert 0.8 < np.mean(ratios) < 1.25, ratios


def _refine_focal(seed, focal_error, focal="estimate", max_change=0.2):
    K, G, oc, ot, opx, truth = _inputs(seed=seed, noise_px=0.3, n_side=4, n_points=800)
    N = len(K)
    Kg = K.copy()
    Kg[:, 0, 0] *= 1 + focal_error
    Kg[:, 1, 1] *= 1 + focal_error
    yaw_true = truth.yaw_rad - truth.yaw_rad[0]
    r = refine_component(
        Kg, G, np.zeros(N), np.full(N, np.nan), yaw_true, np.ones(N, bool), 0,
        oc, ot, np.arange(len(oc)), opx,
        RefineOptions(
            max_iterations=30, focal=focal, final_huber_sigmas=0, focal_max_change=max_change
        ),
    )  # fmt: skip
    assert r.accepted, r.reason
    return r, float(np.degrees(np.sqrt(np.mean((r.yaw_rad - yaw_true) ** 2))))


def test_focal_scale_is_recovered_and_kept_when_the_intrinsics_are_off():
    for seed in range(2):
        r, e_est = _refine_focal(seed, 0.05)
        _, e_fixed = _refine_focal(seed, 0.05, focal="fixed")
        f = r.focal
        # The images want fx / 1.05: recovered to a fraction of the 5 % error, and kept.
        assert abs(f.scale * 1.05 - 1.0) < 0.005, f.scale
        assert f.kept and f.test.significant and f.cost < f.cost_given
        assert e_est < 0.5 * e_fixed, (e_est, e_fixed)


def test_focal_scale_at_the_search_bound_is_not_kept():
    # The images want fx / 1.05 but the search stops at 1 - 0.03: no minimum there, and
    # a significant move of the yaws does not make it one.
    r, e_est = _refine_focal(0, 0.05, max_change=0.03)
    _, e_fixed = _refine_focal(0, 0.05, focal="fixed")
    assert r.focal.at_bound and np.isclose(r.focal.scale, 0.97)
    assert r.focal.test.significant and not r.focal.kept
    assert any("at the bound" in n for n in r.notes), r.notes
    assert np.isclose(e_est, e_fixed, rtol=1e-6, atol=1e-9)


def test_focal_scale_is_not_applied_when_the_intrinsics_are_right():
    for seed in range(2):
        r, e_est = _refine_focal(seed, 0.0)
        _, e_fixed = _refine_focal(seed, 0.0, focal="fixed")
        assert abs(r.focal.scale - 1.0) < 0.005 and not r.focal.kept
        assert np.isclose(e_est, e_fixed, rtol=1e-6, atol=1e-9)


def test_observation_sigmas_weigh_the_adjustment_and_rms_stays_in_true_px():
    """Noise proportional to a per-observation scale: the weighted refinement is nearer
    the truth than the uniform one, both report the reprojection RMS in true pixels (the
    weighted one's is not the whitened one's), and unknown sigmas fall back to uniform."""
    K, G, oc, ot, opx, truth = _inputs(seed=21)
    N = len(K)
    rng = np.random.default_rng(22)
    scale = 2.0 ** (rng.choice(4, len(oc), p=[0.53, 0.27, 0.13, 0.07]) + rng.random(len(oc)))
    opx = opx + 0.15 * scale[:, None] * rng.standard_normal(opx.shape)
    yaw = truth.yaw_rad - truth.yaw_rad[0]
    common = (K, G, np.zeros(N), np.full(N, np.nan), yaw, np.ones(N, bool), 0,
              oc, ot, np.arange(len(oc)), opx, RefineOptions(max_iterations=30), None)  # fmt: skip
    uni = refine_component(*common)
    sc = refine_component(*common, 3.0 * scale)  # any common factor: divided by the median
    assert uni.accepted and sc.accepted, (uni.reason, sc.reason)
    assert any("weighted by their sigma factors" in n for n in sc.notes), sc.notes
    err_u = np.sqrt(np.mean((uni.yaw_rad - yaw) ** 2))
    err_s = np.sqrt(np.mean((sc.yaw_rad - yaw) ** 2))
    assert err_s < 0.8 * err_u, (err_s, err_u)
    # True px: the noise's RMS per observation is 0.15 sqrt(2 E[scale^2]) (0.84 px here;
    # the largest are dropped at max_reprojection_px); the whitened residuals' would be
    # 0.15 sqrt(2) median(scale) = 0.40, below the band.
    true_rms = 0.15 * np.sqrt(2 * np.mean(scale**2))
    for r in (uni, sc):
        assert 0.6 * true_rms < r.rms_refined_px < 1.1 * true_rms, (r.rms_refined_px, true_rms)
    bad = scale.copy()
    bad[3] = np.nan
    nan = refine_component(*common, bad)
    assert any("equal weights" in n for n in nan.notes), nan.notes
    assert np.array_equal(nan.yaw_rad, uni.yaw_rad)


def test_an_anchor_without_observations_holds_another_camera_and_widens_the_sigmas():
    # The anchor's observations are gone (its tracks failed): the yaws are adjusted relative
    # to the best-observed camera at its two-step yaw, whose two-step sigma is added.
    K, G, oc, ot, opx, truth = _inputs(seed=12, noise_px=0.5)
    N = len(K)
    yaw = truth.yaw_rad - truth.yaw_rad[0]
    keep = oc != 0
    best = int(np.argmax(np.bincount(oc[keep], minlength=N)))
    # Two-step sigmas: 0.5 deg, 0.05 at the best-observed camera (e.g. the anchor's neighbour).
    ts_sigma = np.r_[0.0, np.full(N - 1, np.radians(0.5))]
    ts_sigma[best] = np.radians(0.05)
    rng = np.random.default_rng(3)
    two_step = yaw + np.r_[0.0, rng.normal(0, np.radians(0.05), N - 1)]
    common = (K, G, np.zeros(N), np.full(N, np.nan), two_step, np.ones(N, bool), 0,
              oc[keep], ot[keep], np.arange(keep.sum()), opx[keep], RefineOptions())  # fmt: skip
    r = refine_component(*common, ts_sigma)
    assert r.accepted, r.reason
    note = next(n for n in r.notes if "the anchor has no observations" in n)
    hold = int(note.split("camera ")[1].split()[0])
    assert hold == best
    assert r.num_observations[0] == 0 and not r.yaw_refined[0] and not r.yaw_refined[hold]
    assert r.yaw_rad[0] == 0.0 and r.yaw_rad[hold] == two_step[hold]
    others = r.yaw_refined
    assert others.sum() == N - 2
    # Every sigma at least the held camera's two-step one, and finite (the unobserved anchor
    # left the yaws' common turn free: sigmas of 1e-23 deg before this was handled).
    assert np.all(r.yaw_sigma_rad[others] >= ts_sigma[hold])
    assert np.all(r.yaw_sigma_rad[others] < 2 * ts_sigma[hold])
    # Relative to the held camera the errors are within the adjustment's own sigmas.
    rel = (r.yaw_rad - r.yaw_rad[hold]) - (yaw - yaw[hold])
    own = np.sqrt(np.clip(r.yaw_sigma_rad[others] ** 2 - ts_sigma[hold] ** 2, 0, None))
    assert np.all(np.abs(rel[others]) < 4 * own)
