"""Tests of pipeline/two_view/essential.py: the RANSAC loop, Sampson error, eight- and five-point."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.config import VerifyConfig
from pipeline.geometry.gravity import align_relative_rotation
from pipeline.geometry.rotation import geodesic_angle_rad, rot_x, rot_z
from pipeline.geometry.yaw import yaw_from_upright
from pipeline.two_view.epipolar import (
    PURE_ROTATION_TOL_RAD,
    _null_vectors_8x9,
    eight_point,
    eight_point_batch,
    essential_from_pose,
    fundamental_from_essential,
    hartley_normalization,
    homogeneous,
    in_front_mask,
    normalized_from_pixel,
    pose_from_essential,
    project_to_essential,
    pure_rotation_fit,
    sampson_error_and_jacobian_px,
    sampson_error_batch_px,
    sampson_error_px,
    skew,
    triangulation_depths,
)
from pipeline.two_view.essential import (
    _distinct_samples,
    estimate_essential_eight_point,
    estimate_essential_five_point,
)
from pipeline.two_view.ransac import RansacResult, ransac, ransac_iterations
from tests.pipeline.two_view_data import default_K, make_pair

#: Settings of the two robust routes in these tests (the two-view defaults).
_ROBUST = {"threshold_px": 1.5, "confidence": 0.9999, "max_iterations": 2000}


def _eight(p, rng, **kw):
    """Route 1 on a SyntheticPair; keywords override ``_ROBUST``."""
    kw = _ROBUST | {"min_iterations": 20} | kw
    return estimate_essential_eight_point(p.pts_v_px, p.pts_u_px, p.K_v, p.K_u, rng=rng, **kw)


def _five(p, **kw):
    """Route 2 on a SyntheticPair; keywords override ``_ROBUST``."""
    return estimate_essential_five_point(p.pts_v_px, p.pts_u_px, p.K_v, p.K_u, **(_ROBUST | kw))


def _rot_err_deg(R, p) -> float:
    return math.degrees(geodesic_angle_rad(R.T @ p.R_u_from_v))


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
        self.scored = 0  # models scored on all points

    def solver(self, idx):
        self.samples.append(np.array(idx))
        return ["good" if self.is_inlier[idx].all() else "bad"]

    def residuals(self, model):
        self.scored += 1
        if model == "good":
            return np.where(self.is_inlier, 0.0, 10.0)
        return np.full(self.is_inlier.size, 10.0)

    def run(self, s, rng, **kw):
        """:func:`ransac` on this mock; keywords override the defaults below."""
        kw = {"threshold": 1.0, "confidence": 0.99, "max_iterations": 10_000} | kw
        kw.setdefault("min_iterations", 1)
        return ransac(self.is_inlier.size, s, self.solver, self.residuals, rng=rng, **kw)

    def first_good(self) -> int:
        """1-based number of the first all-inlier sample."""
        return next(i for i, s in enumerate(self.samples) if self.is_inlier[s].all()) + 1


def _half_inliers(n: int = 200) -> _MockModel:
    return _MockModel(np.arange(n) % 2 == 0)


def test_ransac_stops_at_the_hand_worked_count(rng):
    # 50 % inliers, s = 3, p = 0.99: 35 samples once the all-inlier sample is found.
    mock = _half_inliers()
    res = mock.run(3, rng)
    assert res.iterations == max(35, mock.first_good())
    assert len(mock.samples) == res.iterations
    assert res.model == "good"
    np.testing.assert_array_equal(res.inlier_mask, mock.is_inlier)
    # MSAC score: 100 outliers, each truncated at threshold^2 = 1.
    assert res.score == pytest.approx(100.0)


def test_ransac_min_and_max_iterations(rng):
    mock = _MockModel(np.ones(50, dtype=bool))
    res = mock.run(3, rng, max_iterations=100, min_iterations=7)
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
    mock.run(8, rng, max_iterations=5, min_iterations=5)
    assert all(len(set(s.tolist())) == 8 for s in mock.samples)


def test_ransac_accept_and_local_optimize(rng):
    mock = _half_inliers(100)
    # A check that refuses every good hypothesis: only the bad ones can win.
    res = mock.run(3, rng, max_iterations=50, accept=lambda model, idx: model != "good")
    assert res.model == "bad" and res.iterations == 50 and not res.inlier_mask.any()
    # Local optimisation turning the first hypothesis into the good model: the
    # stopping rule then sees w = 0.5 at once, 35 samples (s = 3, p = 0.99).
    mock = _half_inliers(100)
    res = mock.run(3, rng, max_iterations=1000, local_optimize=lambda model, mask: "good")
    assert res.model == "good" and res.iterations == 35


def test_ransac_in_batches_keeps_the_stopping_rule(rng):
    mock = _half_inliers()
    res = mock.run(3, rng, batch_size=8)
    # The rule (35 samples) is checked between batches of 8, and the last batch is
    # cut to what the rule still asks for.
    assert res.iterations == max(35, 8 * math.ceil(mock.first_good() / 8))
    assert len(mock.samples) == res.iterations
    assert all(len(set(s.tolist())) == 3 for s in mock.samples)
    assert res.model == "good"
    with pytest.raises(ValueError, match="batch_size must be >= 1, got 0"):
        mock.run(3, rng, max_iterations=5, batch_size=0)


class _PlaneMock(_MockModel):
    """Hypotheses of samples holding an outlier are 'plane': they fit 60 % of the points
    (more than the truth, like a rank-2 matrix fitting a dominant plane) but are no
    valid model; locally optimised, a 'plane' hypothesis becomes the good model."""

    def solver(self, idx):
        self.samples.append(np.array(idx))
        return ["good" if self.is_inlier[idx].all() else "plane"]

    def residuals(self, model):
        if model == "plane":
            self.scored += 1
            return np.where(np.arange(self.is_inlier.size) % 5 < 3, 0.0, 10.0)
        return super().residuals(model)


def test_ransac_track_local_returns_only_optimised_models(rng):
    lo_calls = []

    def lo(model, mask):
        lo_calls.append(model)
        return "good"

    def sampler(b):  # first a sample with an outlier (a 'plane' hypothesis), then inliers
        first = not mock.samples
        return np.array([[0, 1, 2]] if first else [[0, 2, 4]] * b)

    # One track: the plane hypothesis (60 % fit) outscores its optimised model (50 %),
    # so it is kept, and the stopping rule sees w = 0.6: log(0.01) / log(1 - 0.216)
    # = 18.9, 19 samples.
    mock = _PlaneMock(np.arange(200) % 2 == 0)
    one = mock.run(3, rng, local_optimize=lo, sampler=sampler)
    assert one.model == "plane" and one.inlier_mask.mean() == pytest.approx(0.6)
    assert one.iterations == 19
    # Two tracks: the result is the optimised model and the stopping rule sees its
    # inlier ratio (w = 0.5: 35 samples for s = 3, p = 0.99).
    mock = _PlaneMock(np.arange(200) % 2 == 0)
    lo_calls.clear()
    two = mock.run(3, rng, local_optimize=lo, track_local=True, sampler=sampler)
    assert two.model == "good"
    np.testing.assert_array_equal(two.inlier_mask, mock.is_inlier)
    assert two.score == pytest.approx(100.0)  # the optimised model's score
    assert two.iterations == 35
    # Only hypotheses beating the best hypothesis so far are optimised: the first one
    # (the good hypotheses fit 50 %, less than the plane's 60 %).
    assert lo_calls == ["plane"]
    with pytest.raises(ValueError, match="track_local=True needs a local_optimize"):
        mock.run(3, rng, track_local=True)


def test_ransac_preview_skips_hopeless_hypotheses(rng):
    """The bail-out test scores on all points only the hypotheses that look as good as
    the best on the preview subset; the result is unchanged."""
    n, m = 400, 40
    is_inlier = np.arange(n) % 2 == 0

    def batch_solver_for(mock):
        def batch_solver(samples):
            models = [mock.solver(s)[0] for s in samples]
            return models, np.arange(len(models))

        return batch_solver

    def preview(models):  # the residuals on points 0..m-1
        return np.stack([np.where(is_inlier[:m] & (mo == "good"), 0.0, 10.0) for mo in models])

    runs = {}
    for name, pv in (("plain", None), ("preview", preview)):
        mock = _MockModel(is_inlier)
        res = mock.run(
            3,
            np.random.default_rng(5),
            confidence=0.999,
            batch_size=16,
            batch_solver=batch_solver_for(mock),
            preview_residuals=pv,
        )
        runs[name] = (res, mock.scored, len(mock.samples))
    (plain, scored_plain, drawn_plain), (prev, scored_prev, drawn_prev) = runs.values()
    assert prev.model == plain.model == "good" and prev.iterations == plain.iterations
    np.testing.assert_array_equal(prev.inlier_mask, plain.inlier_mask)
    assert drawn_prev == drawn_plain == plain.iterations
    # Without preview every model is scored; with it, after the first good one only
    # good ones (about 1 in 8 at w = 0.5, s = 3).
    assert scored_plain == plain.iterations
    assert scored_prev < 0.5 * scored_plain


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


def _normalized(p):
    return normalized_from_pixel(p.pts_v_px, p.K_v), normalized_from_pixel(p.pts_u_px, p.K_u)


def _same_up_to_sign(a, b) -> float:
    return min(np.abs(a - b).max(), np.abs(a + b).max())


def test_eight_point_recovers_exact_essential(rng):
    p = _exact_pair(rng)
    x_v, x_u = _normalized(p)
    E = eight_point(x_v[:8], x_u[:8])
    E_true = essential_from_pose(p.R_u_from_v, p.t_u_from_v)
    E_true /= np.linalg.norm(E_true)
    assert _same_up_to_sign(E, E_true) < 1e-9
    # Projected onto the essential space, exact data stay exact.
    assert _same_up_to_sign(eight_point(x_v[:8], x_u[:8], essential=True), E_true) < 1e-9
    Ep = project_to_essential(E)
    np.testing.assert_allclose(np.linalg.svd(Ep, compute_uv=False), [1, 1, 0], atol=1e-12)
    R, t, n_front = pose_from_essential(Ep, x_v, x_u)
    assert n_front == 40
    # (Eight exact points: the conditioning of the 8 x 9 system varies with the draw;
    # up to 2e-8 rad seen over ten suite seeds.)
    assert geodesic_angle_rad(R.T @ p.R_u_from_v) < 1e-7
    np.testing.assert_allclose(t, p.t_u_from_v, atol=1e-9)


def test_eight_point_degenerate_sample_returns_none():
    x = homogeneous(np.tile([[0.1, 0.2]], (8, 1)))
    assert eight_point(x, x) is None


def test_null_vectors_match_svd(rng):
    A = rng.normal(size=(50, 8, 9))
    v, ok = _null_vectors_8x9(A)
    assert ok.all()
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, rtol=1e-12)
    assert np.abs(np.einsum("bij,bj->bi", A, v)).max() < 1e-12
    v_svd = np.linalg.svd(A)[2][:, -1]
    assert max(_same_up_to_sign(a, b) for a, b in zip(v, v_svd, strict=True)) < 1e-10
    # Two equal rows: rank 7, no unique null vector.
    A[3, 5] = A[3, 2]
    assert _null_vectors_8x9(A)[1].tolist() == [i != 3 for i in range(50)]


@pytest.mark.parametrize("essential", [False, True])
def test_eight_point_batch_equals_one_at_a_time(rng, essential):
    p = make_pair(rng, num_points=60, outlier_ratio=0.0)  # 0.5 px of noise
    x_v, x_u = _normalized(p)
    samples = _distinct_samples(rng, 60, 8, 20)
    E, rows = eight_point_batch(x_v, x_u, samples, essential=essential)
    assert E.shape == (20, 3, 3) and rows.tolist() == list(range(20))
    for k in range(20):
        one = eight_point(x_v[samples[k]], x_u[samples[k]], essential=essential)
        assert _same_up_to_sign(E[k], one) < 1e-8
        sv = np.linalg.svd(E[k], compute_uv=False)
        assert sv[2] < 1e-12 and (not essential or sv[0] == pytest.approx(sv[1]))
    # A degenerate sample (one point eight times) is dropped, the others kept in order.
    samples[4] = 7
    E2, rows2 = eight_point_batch(x_v, x_u, samples, essential=essential)
    assert rows2.tolist() == [r for r in range(20) if r != 4]
    np.testing.assert_allclose(E2[4:], E[5:], atol=1e-12)


def test_sampson_batch_equals_one_at_a_time(rng):
    F = rng.normal(size=(5, 3, 3))
    xv = homogeneous(rng.uniform(0, 640, (30, 2)))
    xu = homogeneous(rng.uniform(0, 640, (30, 2)))
    r = sampson_error_batch_px(F, xv, xu)
    assert r.shape == (5, 30)
    for k in range(5):  # atol: a residual near 0 is a cancellation of ~100 px terms
        np.testing.assert_allclose(r[k], sampson_error_px(F[k], xv, xu), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("n", [12, 100])  # the key sort (n < 16) and the rejection path
def test_distinct_samples_are_uniform(rng, n):
    S = _distinct_samples(rng, n, 8, 4000)
    assert S.shape == (4000, 8) and S.min() >= 0 and S.max() < n
    assert all(len(set(row)) == 8 for row in S.tolist())
    # Each index appears 4000 * 8 / n times on average; binomial 5-sigma band.
    counts = np.bincount(S.ravel(), minlength=n)
    mean = 32000 / n
    assert np.abs(counts - mean).max() < 5 * math.sqrt(mean)


@pytest.mark.parametrize("route", ["eight", "five"])
def test_robust_routes_exact_with_outliers(rng, route):
    p = make_pair(rng, pixel_noise_px=0.0, outlier_ratio=0.3, num_points=150)
    kw = {"threshold_px": 1.0, "max_iterations": 3000}
    if route == "eight":
        R, t, res = _eight(p, rng, **kw)
        assert res.iterations > 0
    else:
        R, t, res = _five(p, **kw)
        assert res.iterations == -1
    # These are the RANSAC stages, before the two-view polishing. Measured on noise-free
    # draws like this one (600 five-point, 300 eight-point): the rotation is right to
    # rounding on most (medians 6e-7 and 6e-16 rad) but 1e-3 rad off or more on 1 %,
    # up to 1.5e-3 (five) and 1.7e-3 (eight), also with no wrong match kept: MAGSAC's
    # final E is a weighted fit (its weights reach matches outside the threshold), and
    # the eight-point local optimisation can end on a set that held one (seed 273
    # failed the earlier 1e-3 here at 1.1e-3). The two-view interface polishes either
    # to rounding (test_two_view.test_eta_exact_without_noise).
    tol = 3e-3
    assert geodesic_angle_rad(R.T @ p.R_u_from_v) < tol
    assert t @ p.t_u_from_v > 1 - tol
    # Every true inlier found. A wrong match within the threshold of its true epipolar
    # line is an inlier for any route: 0.12-0.13 kept per draw (at most 2 seen), each
    # fitting the true geometry within the threshold plus the raw estimate's error
    # (up to 1.7e-3 rad, 0.85 px at f = 500): 2 thresholds (largest seen 1.46).
    assert np.all(res.inlier_mask[p.is_inlier])
    kept = res.inlier_mask & ~p.is_inlier
    F = fundamental_from_essential(essential_from_pose(p.R_u_from_v, p.t_u_from_v), p.K_v, p.K_u)
    true_px = np.abs(sampson_error_px(F, homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)))
    assert kept.sum() <= 4 and np.all(true_px[kept] < 2.0 * kw["threshold_px"])


@pytest.mark.parametrize("score", ["rank2", "essential"])
def test_eight_point_exact_without_outliers(rng, score):
    p = make_pair(rng, pixel_noise_px=0.0, outlier_ratio=0.0, num_points=150)
    R, t, res = _eight(p, rng, score=score)
    # Rounding of the local optimisation's LM steps: up to 1.2e-6 deg seen.
    assert _rot_err_deg(R, p) < 1e-5 and t @ p.t_u_from_v > 1 - 1e-12
    assert res.inlier_mask.all()
    # All inliers: the stopping rule asks for min_iterations, run in one batch of 128.
    assert res.iterations == 128


def test_eight_point_noisy_general_scene(rng):
    """Non-planar points, 0.5 px of noise, 20 % outliers: nearly all inliers found and
    the rotation near the noise level before the two-view refinement. Measured over
    900 pairs: median error 0.063 deg, 99th percentile 0.28, largest 0.71 (the 6-pair
    "max < 0.5" failed at suite seed 23 with 0.66; by a bootstrap on 2 % of seeds);
    recall >= 0.875; wrong matches kept: at most 2 (on 6 of the 900). The median of 6 had
    its 0.1 % quantile at 0.14 deg."""
    errs = []
    for _ in range(6):
        p = make_pair(rng, pixel_noise_px=0.5, outlier_ratio=0.2)
        R, t, res = _eight(p, rng)
        assert res.inlier_mask[p.is_inlier].mean() > 0.85
        assert (res.inlier_mask & ~p.is_inlier).sum() <= 4
        errs.append(_rot_err_deg(R, p))
    assert 0.01 < float(np.median(errs)) < 0.2 and max(errs) < 1.0


def test_eight_point_bad_score_raises():
    with pytest.raises(ValueError, match="score must be 'essential' or 'rank2', got 'raw'"):
        estimate_essential_eight_point(
            np.zeros((10, 2)),
            np.zeros((10, 2)),
            np.eye(3),
            np.eye(3),
            rng=None,
            score="raw",
            **(_ROBUST | {"min_iterations": 1}),
        )


def test_eight_point_too_few_points_returns_none(rng):
    pts = np.zeros((7, 2))
    R, t, res = estimate_essential_eight_point(
        pts, pts, np.eye(3), np.eye(3), rng=rng, min_iterations=1, **_ROBUST
    )
    assert R is None and t is None and res.model is None and res.inlier_mask.shape == (7,)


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


def test_pure_rotation_fit_hand_worked(rng):
    R_true = rot_z(0.7) @ rot_x(-0.2)
    x_v = np.column_stack([rng.uniform(-0.5, 0.5, (20, 2)), np.ones(20)])
    x_u = x_v @ R_true.T
    x_u /= x_u[:, 2:]  # normalised coordinates of the same rays
    R, worst = pure_rotation_fit(x_v, x_u)
    np.testing.assert_allclose(R, R_true, atol=1e-14)
    assert worst < 1e-14  # atan2, not arccos: no 1.5e-8 floor
    # One ray turned by 1e-6 rad: the misfit reads it, less the share the fit absorbs
    # (0.78-1.0e-6 over the suite seeds).
    x_u[3] = rot_x(1e-6) @ x_u[3]
    assert 0.5e-6 < pure_rotation_fit(x_v, x_u)[1] < 1.01e-6
    # A translation of 0.5 m, points at depths 4-9 m: parallax up to asin(0.5 / 4) = 0.125.
    X = x_v * rng.uniform(4, 9, (20, 1))
    assert 0.01 < pure_rotation_fit(x_v, X @ R_true.T + [0.5, 0.0, 0.0])[1] < 0.25
    assert PURE_ROTATION_TOL_RAD == 1e-9


def test_exact_pure_rotation_fixes_no_essential_matrix(rng):
    """Identical images or a noise-free zero baseline: ``x_u^T [t]_x R x_v = 0`` for
    every t, so no E is fixed and both routes return None. Before the check, OpenCV's
    solver on identical images gave no E, the twisted pose (180 deg off, no inlier in
    front) or the identity, by the draw (test_two_view's degenerate-input test failed
    at suite seeds 3-6)."""
    K = default_K()
    for _ in range(12):
        pts = rng.uniform([0, 0], [639, 479], (30, 2))
        R, t, res = estimate_essential_five_point(pts, pts, K, K, **_ROBUST)
        assert R is None and t is None and res.model is None and not res.inlier_mask.any()
    for _ in range(3):
        p = make_pair(rng, baseline_m=(0, 0, 0), pixel_noise_px=0.0, outlier_ratio=0.0)
        assert _five(p)[0] is None and _eight(p, rng)[0] is None
    # A hair of noise (1e-4 px, 2e-7 rad): the check stays out and the rotation is
    # found, not its twisted pair (t fits the noise and OpenCV's E is unpolished:
    # median 3e-5 deg over 200 draws, largest 1.2e-3 deg over those and 16 suite
    # seeds; test_two_view.test_zero_baseline_does_not_flip has 0.5 px).
    for _ in range(3):
        p = make_pair(rng, baseline_m=(0, 0, 0), pixel_noise_px=1e-4, outlier_ratio=0.0)
        R, _, res = _five(p)
        assert res.inlier_mask.all() and _rot_err_deg(R, p) < 0.01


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


@pytest.mark.parametrize("score", ["rank2", "essential"])
def test_eight_point_on_a_plane_dominated_scene(rng, score):
    """80 % of the matches on the ground plane (as in rendered scenes). Rank-2
    hypotheses of planar samples fit the whole plane and outscore the truth; as seeds
    of the local optimisation they must not end as the result (they did: the pose
    then kept no inlier at all, or the algebraic fit was 1.5 deg off).

    Measured over 1200 such pairs per score (200 suite seeds x 6): median rotation
    error 0.115 deg (rank2) and 0.18 (essential). Two ways to end further off, which
    the two-view stage handles: (1) the stopping rule ends RANSAC while the local
    optimisation is 1-4.6 deg off with 56-99 % of the inliers (about 1 pair in 30;
    the two-view refinement, re-selecting the inliers, takes it to five-point's
    optimum: test_two_view.test_eight_point_plane_dominated_scenes); (2) the pose of
    the other decomposition of the plane's homography, about 60 deg off, fitting the
    plane's matches only (recall 0.78-0.83): 9 of 1200 pairs with rank2, 1 with
    essential (five-point's full route: 1 in 300). It is not level (its residual
    tilt equals its error), so the verify stage drops it. The 6-pair version of
    this test (median < 0.35 deg, every pair within 3 deg, recall > 0.8) failed at
    about 1 seed in 10; over 12 pairs the bounds below fail with probability about
    1e-4 by a bootstrap of those pairs.
    """
    errs, big = [], 0
    for _ in range(12):
        p = make_pair(
            rng,
            ground_fraction=0.8,
            tilt_v_rad=math.radians(20.0),
            tilt_u_rad=math.radians(18.0),
            pixel_noise_px=0.5,
            outlier_ratio=0.2,
        )
        R, t, res = _eight(p, rng, score=score)
        assert res.inlier_mask[p.is_inlier].mean() > 0.4  # lowest seen 0.556
        err = _rot_err_deg(R, p)
        if err > 10.0:  # (2): not level
            tilt = math.degrees(yaw_from_upright(align_relative_rotation(R, p.G_v, p.G_u))[1])
            assert tilt > VerifyConfig().max_residual_tilt_deg
        big += err > 3.0
        errs.append(err)
    # 12-pair median: 0.029-0.69 deg over bootstrap draws (0.1 % quantile 0.05).
    assert 0.01 < float(np.median(errs)) < 1.0 and big <= 2
