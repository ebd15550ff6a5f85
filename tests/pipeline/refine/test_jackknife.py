"""Tests of pipeline/refine/jackknife.py and network.jackknife_sigma: the delete-a-group
jackknife of the refined yaws over tracks agrees with the adjustment's covariance where
its noise model holds, finds the camera whose pixels are noisier than the pooled
residuals say, and only ever raises the reported sigmas."""

import dataclasses

import numpy as np
import pytest

from pipeline.refine.bundle import BundleGauge, BundleOptions, solve_bundle
from pipeline.refine.jackknife import track_jackknife
from pipeline.refine.network import RefineOptions, jackknife_sigma, refine_component
from synth.bundle_scene import scene

GAUGE = BundleGauge(0, 8, 0)
LSQ = BundleOptions(huber_px=0.0)
FREE = np.r_[False, np.ones(8, bool)]  # the 3 x 3 grid's cameras but the anchor


def _noisy(seed, sigma_px):
    """The scene with Gaussian pixel noise of ``sigma_px(obs_camera)`` per observation."""
    problem, truth, _ = scene(seed=seed, n_points=300)
    rng = np.random.default_rng(10_000 + seed)
    s = sigma_px(problem.obs_camera)
    px = problem.obs_px + s[:, None] * rng.standard_normal(problem.obs_px.shape)
    return dataclasses.replace(problem, obs_px=px), truth


def test_groups_are_checked_and_the_split_is_reproducible():
    problem, truth = _noisy(1, lambda c: np.full(len(c), 0.3))
    r = solve_bundle(problem, truth, GAUGE, LSQ)
    with pytest.raises(ValueError, match="at least 2"):
        track_jackknife(problem, r.state, GAUGE, LSQ, 1)
    a = track_jackknife(problem, r.state, GAUGE, LSQ, 4, iterations=3)
    b = track_jackknife(problem, r.state, GAUGE, LSQ, 4, iterations=3)
    threads = track_jackknife(problem, r.state, GAUGE, LSQ, 4, iterations=3, workers=3)
    assert a.yaw_rad.shape == (4, 9) and np.array_equal(a.yaw_rad, b.yaw_rad)
    assert np.array_equal(a.yaw_rad, threads.yaw_rad)  # group order kept, the same solves
    # The held yaw never moves; the others do, by the noise.
    assert a.variance_rad2[0] == 0.0 and np.all(a.variance_rad2[1:] > 0)
    dev = a.yaw_rad - a.yaw_rad.mean(0)
    assert np.allclose(a.variance_rad2, 3 / 4 * np.sum(dev**2, 0))


def test_factor_is_near_one_where_the_pixel_noise_is_independent_and_equal():
    """The adjustment's covariance is right here, and the jackknife agrees with it: the
    mean factor over 8 scenes (single factors 0.6-1.4, measured; its sd of the mean about
    0.1)."""
    f = []
    for seed in range(8):
        problem, truth = _noisy(300 + seed, lambda c: np.full(len(c), 0.3))
        r = solve_bundle(problem, truth, GAUGE, LSQ)
        jk = track_jackknife(problem, r.state, GAUGE, LSQ, 8, iterations=5)
        f.append(jk.factor(r.yaw_sigma_rad**2, FREE))
    assert 0.7 < np.mean(f) < 1.35, f


def test_the_camera_with_noisier_pixels_gets_a_larger_jackknife_variance():
    """Camera 4 at 2 px, the others at 0.3 px: the pooled residual variance understates
    camera 4's yaw variance and overstates the others'; the jackknife sees both (median
    ratio var_J / var_model 2.0 against 0.4, measured), and the larger of the two covers
    camera 4's error better than the model does (z RMS over 24 scenes 1.09 against the
    model's 1.48, measured; sd of such an RMS about 0.15)."""
    r4, ro, z4, zm = [], [], [], []
    for seed in range(24):
        problem, truth = _noisy(400 + seed, lambda c: np.where(c == 4, 2.0, 0.3))
        r = solve_bundle(problem, truth, GAUGE, LSQ)
        jk = track_jackknife(problem, r.state, GAUGE, LSQ, 8, iterations=5)
        var = r.yaw_sigma_rad**2
        r4.append(jk.variance_rad2[4] / var[4])
        ro.extend(jk.variance_rad2[[1, 2, 3, 5, 6, 7]] / var[[1, 2, 3, 5, 6, 7]])
        v4 = max(max(jk.factor(var, FREE), 1.0) * var[4], jk.variance_rad2[4])
        e4 = r.state.yaw_rad[4] - truth.yaw_rad[4]
        z4.append(e4 / np.sqrt(v4))
        zm.append(e4 / np.sqrt(var[4]))
    assert np.median(r4) > 2.5 * np.median(ro), (np.median(r4), np.median(ro))
    rms, rms_model = np.sqrt(np.mean(np.square(z4))), np.sqrt(np.mean(np.square(zm)))
    assert 0.6 < rms < 1.3 and rms < rms_model, (rms, rms_model)


def _refined(seed, noise_px, **kw):
    problem, truth, K = scene(seed=seed, noise_px=noise_px, **kw)
    order = np.argsort(problem.obs_point, kind="stable")  # observations grouped by track
    N = len(truth.yaw_rad)
    yaw = truth.yaw_rad - truth.yaw_rad[0]
    return refine_component(
        np.repeat(K[None], N, 0), problem.G, np.zeros(N), np.full(N, np.nan), yaw,
        np.ones(N, bool), 0, problem.obs_camera[order], problem.obs_point[order],
        np.arange(len(order)), problem.obs_px[order], RefineOptions(),
    )  # fmt: skip


def test_jackknife_sigma_only_raises_the_refined_sigmas_and_keeps_the_yaws():
    r = _refined(5, 0.5)
    assert r.accepted, r.reason
    out, f = jackknife_sigma(r, 8, 5)
    assert f is not None and f > 0
    assert np.array_equal(out.yaw_rad, r.yaw_rad)
    m = r.yaw_refined
    assert np.all(out.yaw_sigma_rad[m] >= r.yaw_sigma_rad[m] * (1 - 1e-12))
    assert out.yaw_sigma_rad[0] == r.yaw_sigma_rad[0] == 0.0  # the anchor
    # Each refined camera at least the larger of the scaled model and its own jackknife.
    jk = r.jackknife(8, iterations=5)
    want = np.sqrt(np.maximum(max(f, 1.0) * r.yaw_sigma_rad[m] ** 2, jk.variance_rad2[m]))
    assert np.allclose(out.yaw_sigma_rad[m], want, rtol=1e-12)
    # Off, or nothing to do: unchanged, no factor.
    assert jackknife_sigma(r, 0, 5) == (r, None)
    rej = _refined(9, 0.0, n_points=40)
    rej = dataclasses.replace(rej, accepted=False, jackknife=None)
    assert jackknife_sigma(rej, 8, 5) == (rej, None)
