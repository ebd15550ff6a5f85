"""Tests of pipeline/frontend/gravity_prefilter.py (issue 9, item 5)."""

from __future__ import annotations

import numpy as np

from pipeline.config import MatchingConfig
from pipeline.frontend.gravity_prefilter import gravity_prefilter_inliers
from pipeline.frontend.prefilter import prefilter_inliers
from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
from pipeline.geometry.rotation import rot_z


def _pair(rng, n_true, n_wrong, noise_px=0.5):
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    G = level_from_cam_from_tilt_roll(np.radians(10.0), 0.0)
    X = rng.uniform([-3, -2, 6], [3, 2, 12], (n_true, 3))
    R = G.T @ rot_z(0.3) @ G
    px = lambda X: X[:, :2] / X[:, 2:] * 500 + [320, 240]  # noqa: E731
    pv = np.vstack([px(X), rng.uniform(0, [640, 480], (n_wrong, 2))])
    pu = np.vstack([px(X @ R.T + [0.5, 0, 0.1]), rng.uniform(0, [640, 480], (n_wrong, 2))])
    pv[:n_true] += rng.normal(0, noise_px, (n_true, 2))
    pu[:n_true] += rng.normal(0, noise_px, (n_true, 2))
    return pv, pu, K, G


def test_gravity_prefilter_keeps_pairs_the_fundamental_matrix_loses():
    # 40 true matches among 400 (10 %): 7-point samples are clean once in 10^7, 3-point
    # ones once in 10^3. Measured over seeds 0-4: F 26, 21, 22, 52, 21 inliers (below
    # verify.min_inliers = 30 in four), upright 43-48 (all true ones, few random).
    cfg = MatchingConfig()
    lost_by_f = 0
    for seed in range(5):
        pv, pu, K, G = _pair(np.random.default_rng(seed), 40, 360)
        assert 40 <= gravity_prefilter_inliers(pv, pu, K, K, G, G, cfg) <= 50
        lost_by_f += prefilter_inliers(pv, pu, cfg) < 30
    assert lost_by_f >= 3


def test_gravity_prefilter_is_stricter_on_random_matches():
    # No true match: the 3-DoF model agrees with fewer random matches than F's 7 DoF
    # (measured over 5 seeds: upright 8-15, F 15-20).
    g, f = [], []
    for seed in range(5):
        pv, pu, K, G = _pair(np.random.default_rng(10 + seed), 0, 300)
        g.append(gravity_prefilter_inliers(pv, pu, K, K, G, G, MatchingConfig()))
        f.append(prefilter_inliers(pv, pu, MatchingConfig()))
    assert max(g) < 20 and np.mean(g) < np.mean(f)
