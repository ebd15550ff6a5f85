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
