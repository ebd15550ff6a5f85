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
