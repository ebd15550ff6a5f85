"""Tests of pipeline/essential.py: the RANSAC loop, Sampson error, eight- and five-point."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.essential import (
    RansacResult,
    eight_point,
    essential_from_pose,
    estimate_essential_eight_point,
    estimate_essential_five_point,
    fundamental_from_essential,
    hartley_normalization,
    homogeneous,
    in_front_mask,
    normalized_from_pixel,
    pose_from_essential,
    project_to_essential,
    ransac,
    ransac_iterations,
    sampson_error_and_jacobian_px,
    sampson_error_px,
    skew,
    triangulation_depths,
)
from pipeline.rotation import geodesic_angle_rad
from tests.pipeline.two_view_data import make_pair

# --- the iteration count, worked by hand ----------------------------------------------


@pytest.mark.parametrize(
    ("w", "s", "p", "expected"),
    [
        # log(0.01) / log(1 - 1/256) = -4.60517 / -0.0039139 = 1176.6
        (0.5, 8, 0.99, 1177),
        # log(0.001) / log(7/8) = -6.90776 / -0.133531 = 51.7
        (0.5, 3, 0.999, 52),
        # log(0.01) / log(0.875) = 34.5
        (0.5, 3, 0.99, 35),
        # log(0.05) / log(1 - 0.9^5 = 0.40951) = -2.99573 / -0.89279 = 3.36
        (0.9, 5, 0.95, 4),
    ],
)
def test_ransac_iterations_hand_worked(w, s, p, expected):
    assert math.ceil(ransac_iterations(w, s, p)) == expected


def test_ransac_iterations_edges():
    assert ransac_iterations(1.0, 8, 0.99) == 0.0
    assert ransac_iterations(0.0, 8, 0.99) == math.inf
    with pytest.raises(ValueError, match=r"confidence must be in \(0, 1\), got 1.0"):
        ransac_iterations(0.5, 3, 1.0)


# --- the RANSAC loop with a mock estimator ---------------------------------------------


class _MockModel:
    """A 'model' is good when its sample held only inliers: it then fits every inlier."""

    def __init__(self, is_inlier: np.ndarray):
        self.is_inlier = is_inlier
        self.samples: list[np.ndarray] = []

    def solver(self, idx):
        self.samples.append(np.array(idx))
        return ["good" if self.is_inlier[idx].all() else "bad"]

    def residuals(self, model):
        if model == "good":
            return np.where(self.is_inlier, 0.0, 10.0)
        return np.full(self.is_inlier.size, 10.0)


def test_ransac_stops_at_the_hand_worked_count(rng):
    # 50 % inliers, s = 3, p = 0.99: 35 samples once the all-inlier sample is found.
    is_inlier = np.arange(200) % 2 == 0
    mock = _MockModel(is_inlier)
    res = ransac(
        200,
        3,
        mock.solver,
        mock.residuals,
        threshold=1.0,
        confidence=0.99,
        max_iterations=10_000,
        min_iterations=1,
        rng=rng,
    )
    first_good = next(i for i, s in enumerate(mock.samples) if is_inlier[s].all()) + 1
    assert res.iterations == max(35, first_good)
    assert len(mock.samples) == res.iterations
    assert res.model == "good"
    np.testing.assert_array_equal(res.inlier_mask, is_inlier)
    # MSAC score: 100 outliers, each truncated at threshold^2 = 1.
    assert res.score == pytest.approx(100.0)


def test_ransac_min_and_max_iterations(rng):
    is_inlier = np.ones(50, dtype=bool)
    mock = _MockModel(is_inlier)
    res = ransac(
        50,
        3,
        mock.solver,
        mock.residuals,
        threshold=1.0,
        confidence=0.99,
        max_iterations=100,
        min_iterations=7,
        rng=rng,
    )
    assert res.iterations == 7  # all inliers: k = 0, min_iterations rule
    none = ransac(
        50,
        3,
        lambda idx: [],
        mock.residuals,
        threshold=1.0,
        confidence=0.99,
        max_iterations=13,
        min_iterations=1,
        rng=rng,
    )
    assert none == RansacResult(None, none.inlier_mask, 13, math.inf)
    assert not none.inlier_mask.any()


def test_ransac_samples_are_distinct_indices(rng):
    mock = _MockModel(np.ones(10, dtype=bool))
    ransac(
        10,
        8,
        mock.solver,
        mock.residuals,
        threshold=1.0,
        confidence=0.99,
        max_iterations=5,
        min_iterations=5,
        rng=rng,
    )
    assert all(len(set(s.tolist())) == 8 for s in mock.samples)


# --- geometry primitives -------------------------------------------------------------


def test_skew_is_the_cross_product(rng):
    a, b = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-15)


def test_sampson_error_hand_worked():
    # Pure x translation, K = I: epipolar lines are horizontal. A vertical disparity d
    # is split between the two images: distance in 4-D = d / sqrt(2).
    E = essential_from_pose(np.eye(3), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(E, [[0, 0, 0], [0, 0, -1], [0, 1, 0]])
    d = 0.3
    r = sampson_error_px(E, np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, d, 1.0]]))
    assert r[0] == pytest.approx(-d / math.sqrt(2.0), abs=1e-15)
    # A horizontal disparity costs nothing.
    r0 = sampson_error_px(E, np.array([[0.0, 0.0, 1.0]]), np.array([[0.7, 0.0, 1.0]]))
    assert r0[0] == 0.0


def test_sampson_jacobian_matches_finite_differences(rng):
    F = rng.normal(size=(3, 3))
    dF = rng.normal(size=(4, 3, 3))
    xv = homogeneous(rng.uniform(0, 640, (20, 2)))
    xu = homogeneous(rng.uniform(0, 640, (20, 2)))
    r, J = sampson_error_and_jacobian_px(F, dF, xv, xu)
    np.testing.assert_allclose(r, sampson_error_px(F, xv, xu), rtol=1e-12)
    h = 1e-6
    for k in range(4):
        num = sampson_error_px(F + h * dF[k], xv, xu) - sampson_error_px(F - h * dF[k], xv, xu)
        np.testing.assert_allclose(J[:, k], num / (2 * h), rtol=1e-5, atol=1e-7)


def test_hartley_normalization(rng):
    x = homogeneous(rng.uniform([-3, 5], [1, 9], (30, 2)))
    y = x @ hartley_normalization(x).T
    np.testing.assert_allclose(y[:, :2].mean(axis=0), 0.0, atol=1e-12)
    assert np.linalg.norm(y[:, :2], axis=1).mean() == pytest.approx(math.sqrt(2.0))


def test_triangulation_depths_hand_worked():
    # Camera u one unit along +x of v: p_u = p_v - (1, 0, 0). The point (0, 0, 5) of v
    # is seen at bearing (0, 0, 1) in v and (-0.2, 0, 1) in u; both depths are 5.
    lv, lu = triangulation_depths(
        np.eye(3),
        np.array([-1.0, 0.0, 0.0]),
        np.array([[0.0, 0.0, 1.0]]),
        np.array([[-0.2, 0.0, 1.0]]),
    )
    assert lv[0] == pytest.approx(5.0) and lu[0] == pytest.approx(5.0)
    # Seen the other way round, the point is behind the cameras.
    mask = in_front_mask(
        np.eye(3),
        np.array([1.0, 0.0, 0.0]),
        np.array([[0.0, 0.0, 1.0]]),
        np.array([[-0.2, 0.0, 1.0]]),
        noise_rad=1e-3,
    )
    assert not mask[0]
    # Without parallax the depth sign is unknown: the match is kept.
    mask = in_front_mask(
        np.eye(3),
        np.array([1.0, 0.0, 0.0]),
        np.array([[0.0, 0.0, 1.0]]),
        np.array([[1e-5, 0.0, 1.0]]),
        noise_rad=1e-3,
    )
    assert mask[0]


# --- eight-point ----------------------------------------------------------------------


def _exact_pair(rng, **kw):
    kw = {"pixel_noise_px": 0.0, "outlier_ratio": 0.0, "num_points": 40} | kw
    return make_pair(rng, **kw)


def test_eight_point_recovers_exact_essential(rng):
    p = _exact_pair(rng)
    x_v = normalized_from_pixel(p.pts_v_px, p.K_v)
    x_u = normalized_from_pixel(p.pts_u_px, p.K_u)
    E = eight_point(x_v[:8], x_u[:8])
    E_true = essential_from_pose(p.R_u_from_v, p.t_u_from_v)
    E_true /= np.linalg.norm(E_true)
    assert min(np.abs(E - E_true).max(), np.abs(E + E_true).max()) < 1e-9
    Ep = project_to_essential(E)
    np.testing.assert_allclose(np.linalg.svd(Ep, compute_uv=False), [1, 1, 0], atol=1e-12)
    R, t, n_front = pose_from_essential(Ep, x_v, x_u)
    assert n_front == 40
    assert geodesic_angle_rad(R.T @ p.R_u_from_v) < 1e-9
    np.testing.assert_allclose(t, p.t_u_from_v, atol=1e-9)


def test_eight_point_degenerate_sample_returns_none():
    x = homogeneous(np.tile([[0.1, 0.2]], (8, 1)))
    assert eight_point(x, x) is None


@pytest.mark.parametrize("route", ["eight", "five"])
def test_robust_routes_exact_with_outliers(rng, route):
    p = make_pair(rng, pixel_noise_px=0.0, outlier_ratio=0.3, num_points=150)
    kw = {"threshold_px": 1.0, "confidence": 0.9999, "max_iterations": 3000}
    if route == "eight":
        R, t, res = estimate_essential_eight_point(
            p.pts_v_px, p.pts_u_px, p.K_v, p.K_u, min_iterations=20, rng=rng, **kw
        )
        assert res.iterations > 0
    else:
        R, t, res = estimate_essential_five_point(p.pts_v_px, p.pts_u_px, p.K_v, p.K_u, **kw)
        assert res.iterations == -1
    # OpenCV's own polishing stops near 1e-7 rad on exact data; our eight-point's local
    # optimisation is a least-squares fit that includes the odd random match lying
    # within the threshold of its epipolar line (1e-4 rad measured). The two-view
    # interface polishes both to rounding (test_two_view.test_eta_exact_without_noise).
    tol = 1e-3 if route == "eight" else 2e-6
    assert geodesic_angle_rad(R.T @ p.R_u_from_v) < tol
    assert t @ p.t_u_from_v > 1 - tol
    # Every true inlier found, at most a couple of lucky outliers kept.
    assert np.all(res.inlier_mask[p.is_inlier])
    assert (res.inlier_mask & ~p.is_inlier).sum() <= 2


def test_five_point_short_baseline_does_not_flip(rng):
    # recoverPose's default distanceThresh (50 baselines) makes it vote with almost no
    # point here and pick the twisted pair (~180 deg); all points vote in our call.
    for _ in range(5):
        p = make_pair(rng, baseline_m=(0.05, 0.0, 0.0), pixel_noise_px=0.5, outlier_ratio=0.2)
        R, t, res = estimate_essential_five_point(
            p.pts_v_px,
            p.pts_u_px,
            p.K_v,
            p.K_u,
            threshold_px=1.5,
            confidence=0.9999,
            max_iterations=2000,
        )
        assert np.degrees(geodesic_angle_rad(R.T @ p.R_u_from_v)) < 2.0
        assert res.inlier_mask.sum() >= 0.9 * p.is_inlier.sum()


def test_five_point_too_few_points_returns_none():
    pts = np.zeros((4, 2))
    K = np.eye(3)
    R, t, res = estimate_essential_five_point(
        pts, pts, K, K, threshold_px=1.0, confidence=0.99, max_iterations=10
    )
    assert R is None and t is None and res.model is None and res.inlier_mask.shape == (4,)


def test_fundamental_from_essential_maps_pixels(rng):
    p = _exact_pair(rng)
    F = fundamental_from_essential(essential_from_pose(p.R_u_from_v, p.t_u_from_v), p.K_v, p.K_u)
    r = sampson_error_px(F, homogeneous(p.pts_v_px), homogeneous(p.pts_u_px))
    assert np.abs(r).max() < 1e-9


def test_points_shape_checked():
    with pytest.raises(ValueError, match=r"two \(N, 2\) arrays of equal shape"):
        estimate_essential_five_point(
            np.zeros((8, 2)),
            np.zeros((7, 2)),
            np.eye(3),
            np.eye(3),
            threshold_px=1.0,
            confidence=0.99,
            max_iterations=10,
        )


def test_ransac_accept_and_local_optimize(rng):
    is_inlier = np.arange(100) % 2 == 0
    mock = _MockModel(is_inlier)
    # A check that refuses every good hypothesis: only the bad ones can win.
    res = ransac(
        100,
        3,
        mock.solver,
        mock.residuals,
        threshold=1.0,
        confidence=0.99,
        max_iterations=50,
        min_iterations=1,
        rng=rng,
        accept=lambda model, idx: model != "good",
    )
    assert res.model == "bad" and res.iterations == 50 and not res.inlier_mask.any()
    # Local optimisation turning the first hypothesis into the good model: the
    # stopping rule then sees w = 0.5 at once, 35 samples (s = 3, p = 0.99).
    mock = _MockModel(is_inlier)
    res = ransac(
        100,
        3,
        mock.solver,
        mock.residuals,
        threshold=1.0,
        confidence=0.99,
        max_iterations=1000,
        min_iterations=1,
        rng=rng,
        local_optimize=lambda model, mask: "good",
    )
    assert res.model == "good" and res.iterations == 35


def test_ransac_in_batches_keeps_the_stopping_rule(rng):
    is_inlier = np.arange(200) % 2 == 0
    mock = _MockModel(is_inlier)
    res = ransac(
        200,
        3,
        mock.solver,
        mock.residuals,
        threshold=1.0,
        confidence=0.99,
        max_iterations=10_000,
        min_iterations=1,
        rng=rng,
        batch_size=8,
    )
    first_good = next(i for i, s in enumerate(mock.samples) if is_inlier[s].all()) + 1
    # The rule (35 samples) is checked between batches of 8, and the last batch is
    # cut to what the rule still asks for.
    assert res.iterations == max(35, 8 * math.ceil(first_good / 8))
    assert len(mock.samples) == res.iterations
    assert all(len(set(s.tolist())) == 3 for s in mock.samples)
    assert res.model == "good"
    with pytest.raises(ValueError, match="batch_size must be >= 1, got 0"):
        ransac(
            10,
            3,
            mock.solver,
            mock.residuals,
            threshold=1.0,
            confidence=0.99,
            max_iterations=5,
            min_iterations=1,
            rng=rng,
            batch_size=0,
        )


def test_eight_point_on_a_plane_dominated_scene(rng):
    """80 % of the matches on the ground plane (as in rendered scenes): hypotheses of
    planar samples fit the plane before projection; projected, they must not win."""
    from pipeline.gravity import level_from_cam_from_tilt_roll
    from pipeline.rotation import rot_z

    K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    G = level_from_cam_from_tilt_roll(np.radians(8.0), 0.0)
    R_vu = G.T @ rot_z(0.2) @ G
    t_vu = np.array([-1.0, 0.05, 0.3])
    n_plane, n_free = 240, 60
    # Ground 1.5 m below camera v: level coordinates (forward, left, up) -> optical.
    ground = (
        np.column_stack(
            [rng.uniform(5, 25, n_plane), rng.uniform(-6, 6, n_plane), np.full(n_plane, -1.5)]
        )
        @ G
    )
    free = np.column_stack(
        [rng.uniform(-4, 4, n_free), rng.uniform(-3, 1, n_free), rng.uniform(6, 20, n_free)]
    )
    X_v = np.vstack([ground, free])
    X_u = X_v @ R_vu.T + t_vu
    keep = (X_v[:, 2] > 1) & (X_u[:, 2] > 1)
    X_v, X_u = X_v[keep], X_u[keep]

    def px(X):
        return X[:, :2] / X[:, 2:] * 500.0 + [319.5, 239.5] + rng.normal(0, 0.5, (len(X), 2))

    R, t, res = estimate_essential_eight_point(
        px(X_v),
        px(X_u),
        K,
        K,
        threshold_px=1.5,
        confidence=0.9999,
        max_iterations=2000,
        min_iterations=20,
        rng=rng,
    )
    # Coarse bounds: the failure this pins kept no inlier at all. (The algebraic fit
    # is poor on such a scene: 1.5 deg of rotation error where five-point has 0.2.)
    assert res.inlier_mask.mean() > 0.5
    assert np.degrees(geodesic_angle_rad(R.T @ R_vu)) < 3.0
