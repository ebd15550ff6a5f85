"""Tests of pipeline/two_view/route.py: the common interface of the three two-view routes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pipeline.config import CamnetConfig, TwoViewConfig
from pipeline.errors import ConfigError, InputError
from pipeline.geometry.angles import wrap
from pipeline.geometry.gravity import align_relative_rotation, level_from_cam_from_tilt_roll
from pipeline.geometry.rotation import geodesic_angle_rad, rot_x, rot_z
from pipeline.two_view.epipolar import (
    essential_from_pose,
    fundamental_from_essential,
    homogeneous,
    in_front_mask,
    sampson_error_px,
)
from pipeline.two_view.route import ROUTES, estimate_relative_yaw
from pipeline.two_view.upright import upright_3pt
from tests.pipeline.two_view_data import default_K, make_pair, perturb_gravity


def _run(p, route="upright", sigma_rad=0.0, **cfg):
    config = TwoViewConfig(route=route, **cfg)
    return estimate_relative_yaw(
        p.pts_v_px,
        p.pts_u_px,
        p.K_v,
        p.K_u,
        p.G_v,
        p.G_u,
        config,
        gravity_sigma_v_rad=sigma_rad,
        gravity_sigma_u_rad=sigma_rad,
    )


def _err_deg(model, p):
    return math.degrees(abs(wrap(model.eta_rad - p.eta_true_rad)))


# --- conventions ---------------------------------------------------------------------


def _true_sampson_px(p) -> np.ndarray:
    """Sampson error (px) of every match under the pair's true geometry."""
    F = fundamental_from_essential(essential_from_pose(p.R_u_from_v, p.t_u_from_v), p.K_v, p.K_u)
    return np.abs(sampson_error_px(F, homogeneous(p.pts_v_px), homogeneous(p.pts_u_px)))


def _separable_pair(rng, margin: float = 2.0, **kwargs):
    """``make_pair(rng, **kwargs)`` redrawn until no outlier fits the true geometry.

    A random wrong match that lands within the inlier threshold of its true epipolar
    line is an inlier by every route's definition (nothing tells it from a good match
    with noise), and the refinement then fits it: with 30 outliers and 1.5 px this
    happens on 22 % of the draws (measured over 400; it failed the exact test at
    suite seeds 1 and 8, outliers 0.14 px and 1.06 px off their lines, eta off by
    2e-5 and 2e-4 rad). Exactness is claimed for outliers the threshold separates:
    each at least ``margin`` thresholds from its epipolar line (Sampson error);
    with the default 2, 37 % of the draws are redrawn.
    """
    thr = TwoViewConfig().ransac_threshold_px
    for _ in range(50):
        p = make_pair(rng, **kwargs)
        if np.all(_true_sampson_px(p)[~p.is_inlier] >= margin * thr):
            return p
    raise AssertionError("no separable draw in 50")


@pytest.mark.parametrize("route", ROUTES)
def test_eta_exact_without_noise(rng, route):
    p = _separable_pair(rng, pixel_noise_px=0.0, outlier_ratio=0.25, num_points=120)
    model, info = _run(p, route)
    assert info.ok and info.decision == ""
    assert abs(wrap(model.eta_rad - p.eta_true_rad)) < 1e-9
    np.testing.assert_allclose(model.R_u_from_v, p.R_u_from_v, atol=1e-9)
    assert model.t_u_from_v @ p.t_u_from_v > 1 - 1e-9
    # M = G_u R G_v^T is Rz(eta) to rounding. residual_tilt_rad reads it through
    # geodesic_angle_rad, an arccos of the trace whose resolution near 0 is
    # sqrt(2 ulp(1)) = 1.5e-8 rad per ulp (seen: 2.1e-8 and 3.0e-8 for eight-point).
    M = align_relative_rotation(model.R_u_from_v, p.G_v, p.G_u)
    np.testing.assert_allclose(M, rot_z(model.eta_rad), atol=1e-12)
    assert model.residual_tilt_rad < 1e-7
    np.testing.assert_array_equal(info.inlier_mask, p.is_inlier)
    assert info.inlier_ratio == pytest.approx(90 / 120)


@pytest.mark.parametrize("route", ROUTES)
def test_wrong_match_on_its_epipolar_line_is_an_inlier(rng, route):
    """What ``_separable_pair`` excludes: a wrong match the geometry cannot reject.

    Outlier k moved onto its true epipolar line, at the image of the same ray of v at
    another depth (in front of both cameras): zero Sampson error, so every route
    keeps it and the estimate stays exact. Moved 1 px off the line (within the
    1.5 px threshold) it is still kept, and the noise-free fit is now off by a
    little, not exactly right (the seed-1 and seed-8 failures of the exact test).
    """
    p = _separable_pair(rng, pixel_noise_px=0.0, outlier_ratio=0.25, num_points=120)
    k = int(np.flatnonzero(~p.is_inlier)[0])
    ray = np.append((p.pts_v_px[k] - p.K_v[:2, 2]) / np.diag(p.K_v)[:2], 1.0)
    for depth in (5.0, 6.0, 7.0, 9.0, 12.0):
        # t is unit length: this is the point at depth * |t_true| on the same ray.
        X_u = p.R_u_from_v @ (depth * ray) + p.t_u_from_v
        q = p.K_u @ X_u
        if X_u[2] > 0.5 and np.all((q[:2] / q[2] >= 0) & (q[:2] / q[2] <= [639, 479])):
            break
    else:
        pytest.skip("no depth of the ray projects into u")  # not met with the suite seeds
    on_line = dataclasses.replace(p, pts_u_px=p.pts_u_px.copy())
    on_line.pts_u_px[k] = q[:2] / q[2]
    assert _true_sampson_px(on_line)[k] < 1e-9
    model, info = _run(on_line, route)
    assert info.inlier_mask[k] and info.num_inliers == 91
    assert abs(wrap(model.eta_rad - p.eta_true_rad)) < 1e-9
    # 1 px along the normal of its epipolar line in u.
    F = fundamental_from_essential(essential_from_pose(p.R_u_from_v, p.t_u_from_v), p.K_v, p.K_u)
    line = F @ np.append(p.pts_v_px[k], 1.0)
    off = dataclasses.replace(p, pts_u_px=on_line.pts_u_px.copy())
    off.pts_u_px[k] += line[:2] / np.linalg.norm(line[:2])
    assert 0.4 < _true_sampson_px(off)[k] < 1.0  # Sampson: about 1 px / sqrt(2)
    model, info = _run(off, route)
    assert info.inlier_mask[k] and info.num_inliers == 91
    assert 1e-9 < abs(wrap(model.eta_rad - p.eta_true_rad)) < 1e-3


@pytest.mark.parametrize("route", ROUTES)
def test_sign_convention_eta_is_theta_v_minus_theta_u(rng, route):
    # theta_v = 0.5, theta_u = 0.2: eta_vu = +0.3 (edge (s, t) = (v, u), paper eq. 1).
    p = make_pair(rng, yaw_v_rad=0.5, yaw_u_rad=0.2, pixel_noise_px=0.0, outlier_ratio=0.0)
    assert p.eta_true_rad == pytest.approx(0.3)
    model, _ = _run(p, route)
    assert model.eta_rad == pytest.approx(0.3, abs=1e-9)
    # The same pair as (u, v): the opposite measurement and the inverse rotation.
    model_uv, _ = estimate_relative_yaw(
        p.pts_u_px, p.pts_v_px, p.K_u, p.K_v, p.G_u, p.G_v, TwoViewConfig(route=route)
    )
    assert model_uv.eta_rad == pytest.approx(-0.3, abs=1e-9)
    np.testing.assert_allclose(model_uv.R_u_from_v, model.R_u_from_v.T, atol=1e-9)


def test_eta_wraps_across_pi(rng):
    # theta_v = 3.0, theta_u = -3.0: theta_v - theta_u = 6.0, wrapped to 6 - 2 pi.
    p = make_pair(rng, yaw_v_rad=3.0, yaw_u_rad=-3.0, pixel_noise_px=0.0, outlier_ratio=0.0)
    model, _ = _run(p)
    assert model.eta_rad == pytest.approx(-0.28318530717958623, abs=1e-9)


def test_camnet_config_is_accepted(rng):
    p = make_pair(rng, pixel_noise_px=0.0, outlier_ratio=0.0, num_points=40)
    cfg = CamnetConfig(two_view=TwoViewConfig(route="eight-point"))
    _, info = estimate_relative_yaw(p.pts_v_px, p.pts_u_px, p.K_v, p.K_u, p.G_v, p.G_u, cfg)
    assert info.route == "eight-point"


# --- noise bands ---------------------------------------------------------------------


@pytest.mark.parametrize("route", ROUTES)
def test_noise_bands(rng, route):
    """Median |eta error| with 0.5 px of noise and 20 % outliers lies in a two-sided band.

    Measured over 100 suite seeds x 12 pairs per route: pooled median 0.035 deg
    (upright), 0.037 (five-point), 0.038 (eight-point); the median of 12 pairs lay in
    0.011-0.073 deg for every route. The upright band was 0.005-0.06, tighter than the
    others' for no measured reason: it failed at 4 of 100 seeds (medians up to
    0.073); with exact gravity the upright route is no more precise in eta than the
    refined five-point one on these pairs. One band for all: 0.005-0.09.

    A random wrong match within the threshold of its true epipolar line is an inlier
    for every route (``_separable_pair``): 0.12-0.16 per pair are kept (750 pairs;
    3 on 1 pair in 250, which failed the earlier "at most 2" at seeds 74 and 82).
    Asserted instead: each kept one fits the true geometry within 1.5 thresholds
    (the threshold plus the estimate's own error; largest seen 1.71 px), and at most
    4 per pair (Poisson(0.16): 1e-6).
    """
    thr = TwoViewConfig().ransac_threshold_px
    errs = []
    for _ in range(12):
        p = make_pair(rng, pixel_noise_px=0.5, outlier_ratio=0.2)
        model, info = _run(p, route)
        assert info.ok
        kept = info.inlier_mask & ~p.is_inlier
        assert kept.sum() <= 4 and np.all(_true_sampson_px(p)[kept] < 1.5 * thr)
        # (Before its Sampson refinement the eight-point route kept only 60 %.)
        assert info.inlier_mask[p.is_inlier].mean() > 0.9
        assert 0.3 < info.sampson_rms_px < 0.8  # about sqrt(2) * 0.5 px, projected
        errs.append(_err_deg(model, p))
    assert 0.005 < float(np.median(errs)) < 0.09


def _rot_err_deg(model, p) -> float:
    return math.degrees(geodesic_angle_rad(model.R_u_from_v.T @ p.R_u_from_v))


def test_eight_point_recovers_the_rotation(rng):
    """Non-planar points, 0.5 px of noise, 20 % outliers: the eight-point route ends at
    the Sampson optimum, the five-point route's (both refined the same way), so its
    rotation error is that of the data (measured over 100 suite seeds x 10 pairs:
    medians of 10 in 0.036-0.092 deg, largest error 0.19; it was 0.2-0.9 deg on
    rendered pairs at the algebraic fit).

    Same optimum: over 300 pairs the two routes ended with the same inlier set on 286,
    and then within 2.4e-6 deg of each other; on the other 14 the sets differed by one
    or two matches at the threshold (once 16) and the rotations by 0.01-0.08 deg. So
    the gap is asserted per pair with equal sets, not as a count of small gaps (at
    least 9 of 10 below 1e-5 deg failed at 6 of 100 seeds, e.g. 10 and 13; a gap
    below 0.05 deg at 1, seed 21 with 0.06). At least 6 of 10 equal sets: binomial
    (10, 0.047) gives 5 or more differing with probability 6e-5.
    """
    errs, gaps, same = [], [], 0
    for _ in range(10):
        p = make_pair(rng, pixel_noise_px=0.5, outlier_ratio=0.2)
        m8, i8 = _run(p, "eight-point")
        m5, i5 = _run(p, "five-point")
        errs.append(_rot_err_deg(m8, p))
        gap = math.degrees(geodesic_angle_rad(m8.R_u_from_v.T @ m5.R_u_from_v))
        if np.array_equal(i8.inlier_mask, i5.inlier_mask):
            same += 1
            assert gap < 1e-5
        gaps.append(gap)
    assert 0.01 < float(np.median(errs)) < 0.1 and max(errs) < 0.25
    assert same >= 6 and max(gaps) < 0.15


def test_eight_point_plane_dominated_scenes(rng):
    """The rendered scenes' degeneracy: most matches on the ground plane (world z = 0).

    With 80 % on the plane the route finds every inlier and the rotation to the
    noise level, except on 1.2 % of the pairs (7 of 600 measured; the five-point
    route too, 1 of 300): there RANSAC stops on the pose of the plane homography's
    other decomposition, 61 deg off, which fits the plane's matches only (recall
    0.79-0.82) and is not level (residual tilt = its error), so verify drops it; it
    failed the earlier "every pair" form of this test at suite seed 40. On the other
    593: recall >= 0.9625, median error 0.089 deg, largest 0.47. With every match on the plane the essential matrix is fixed only by
    the calibrated constraint, and a plane admits two (the two decompositions of its
    homography): now and then the route (as the five-point one) returns the other,
    a rotation some 5-60 deg off that puts the inliers in front. Such a pose is not
    level: its residual tilt exceeds the verify stage's default limit
    (``verify.max_residual_tilt_deg`` = 2 deg), so the edge is dropped there. Measured
    over 60 pure-plane pairs: 35 within 0.5 deg (five-point: 30), 22 off by more than
    1 deg with a residual tilt above 2 deg (five-point: 28), one 1.03 deg off with a
    tilt of 0.89 deg. Over 1490 pure-plane pairs: 65.6 % within 0.5 deg, 451 off by
    more than 2 deg, of which 6 (0.4 %) with a tilt of at most 2 deg (2.2-5.0 deg
    off, eta 1.9-4.6 deg off): the gate misses those, and the "every pair off by 2 deg
    is not level" of this test failed at 5 of 200 suite seeds (e.g. 50). Asserted: at
    most one such pair in 12 (two or more: 1e-3), each within 6 deg.
    """
    from pipeline.config import VerifyConfig

    max_tilt_deg = VerifyConfig().max_residual_tilt_deg
    tilt = {"tilt_v_rad": math.radians(20.0), "tilt_u_rad": math.radians(18.0)}
    errs, flips = [], 0
    for _ in range(6):
        p = make_pair(rng, ground_fraction=0.8, pixel_noise_px=0.5, outlier_ratio=0.2, **tilt)
        model, info = _run(p, "eight-point")
        err = _rot_err_deg(model, p)
        if err > 10.0:  # the other decomposition: not level
            flips += 1
            assert math.degrees(model.residual_tilt_rad) > max_tilt_deg
            continue
        assert info.inlier_mask[p.is_inlier].mean() > 0.95
        errs.append(err)
    # 3 or more flips of 6 at a rate of 1.2 %: 3e-5. Median of 6 non-flipped pairs
    # at or above 0.2 deg: 0.2 % (bootstrap of the 593), 0.3: far rarer.
    assert flips <= 2 and 0.01 < float(np.median(errs)) < 0.3 and max(errs) < 0.75
    good = missed = 0
    for _ in range(12):
        p = make_pair(rng, ground_fraction=1.0, pixel_noise_px=0.5, outlier_ratio=0.2, **tilt)
        model, info = _run(p, "eight-point")
        if model is None:
            continue
        err = _rot_err_deg(model, p)
        good += err < 0.5
        if err > 2.0 and math.degrees(model.residual_tilt_rad) <= max_tilt_deg:
            missed += 1
            assert err < 6.0
    assert good >= 3  # binomial(12, 0.58): fewer with probability 0.4 %
    assert missed <= 1


def test_upright_eta_sigma_matches_the_errors(rng):
    z = []
    for _ in range(20):
        p = make_pair(rng, pixel_noise_px=0.5, outlier_ratio=0.2)
        model, _ = _run(p)
        assert 0 < model.eta_sigma_rad < math.radians(0.5)
        z.append(wrap(model.eta_rad - p.eta_true_rad) / model.eta_sigma_rad)
    assert 0.6 < float(np.sqrt(np.mean(np.square(z)))) < 1.5


def test_gravity_prior_beats_hard_gravity_and_five_point(rng):
    """Issue 5: with 0.5 deg of gravity noise, the default route must not lose to five-point.

    Measured over 100 suite seeds x 12 pairs (1200 pairs): RMS eta error 0.061 deg
    with the prior, 1.58 deg with hard gravity, 0.105 deg five-point; the prior wins on
    70 % of single pairs. The median of 12 pairs lost to five-point at 5 of 100 seeds
    (6, 16, 27, 55, 93; ratio up to 2.5), the RMS of 12 at 2 of 100. Over 24 pairs the
    RMS ratio prior / five-point was at most 0.86 (median 0.58) in 50 disjoint blocks of
    real draws, and a bootstrap of the 1200 pairs puts P(ratio >= 1) at 0.13 %. The
    hard-gravity median ratio was at most 0.36 (12 pairs) and 0.18 (24 pairs).
    """
    s = math.radians(0.5)
    e_prior, e_hard, e_five, tilt = [], [], [], []
    for _ in range(24):
        p = make_pair(rng, pixel_noise_px=0.5, outlier_ratio=0.2, gravity_sigma_rad=s)
        m, _ = _run(p, sigma_rad=s)
        e_prior.append(_err_deg(m, p))
        tilt.append(math.degrees(m.residual_tilt_rad))
        e_hard.append(_err_deg(_run(p, sigma_rad=0.0)[0], p))
        e_five.append(_err_deg(_run(p, "five-point", sigma_rad=s)[0], p))
    assert np.median(e_prior) < 0.5 * np.median(e_hard)
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in {"p": e_prior, "5": e_five}.items()}
    assert rms["p"] < rms["5"]
    # The given gravity disagrees with the images: the residual tilt shows it.
    assert 0.1 < float(np.median(tilt)) < 2.0


def test_eta_sigma_includes_gravity_noise(rng):
    p = make_pair(rng, pixel_noise_px=0.5, outlier_ratio=0.0)
    m0, _ = _run(p, "five-point", sigma_rad=0.0)
    m1, _ = _run(p, "five-point", sigma_rad=math.radians(0.5))
    # Five-point: var(eta) += sigma^2 (tan^2 pitch_v + tan^2 pitch_u); tilts 8 and 6 deg.
    extra = math.radians(0.5) ** 2 * (
        math.tan(math.radians(8)) ** 2 + math.tan(math.radians(6)) ** 2
    )
    assert m1.eta_sigma_rad**2 - m0.eta_sigma_rad**2 == pytest.approx(extra, rel=0.05)


# --- the +-pi ambiguity and the tiny baseline ---------------------------------------------


def test_pure_rotation_has_a_twisted_pair_that_cheirality_removes(rng):
    """Zero baseline: (eta + pi, t = e_z) fits every match exactly; it puts points behind."""
    X = rng.uniform([-2, -2, 4], [2, 2, 9], (3, 3))
    eta = 0.4
    sols = upright_3pt(X, X @ rot_z(eta).T)
    # At t = 0 every row of (U2) vanishes at the true eta: a triple root, found only to
    # about eps^(1/3); the twisted pair is a simple root.
    assert any(abs(wrap(e - eta)) < 1e-4 for e, _ in sols)
    twisted = [(e, t) for e, t in sols if abs(wrap(e - eta - np.pi)) < 1e-9]
    assert len(twisted) == 1 and abs(abs(twisted[0][1][2]) - 1.0) < 1e-9
    e, t = twisted[0]
    for tt in (t, -t):
        assert not in_front_mask(rot_z(e), tt, X, X @ rot_z(eta).T, 1e-3).all()


@pytest.mark.parametrize("route", ROUTES)
def test_zero_baseline_does_not_flip(rng, route):
    for _ in range(4):
        p = make_pair(rng, baseline_m=(0.0, 0.0, 0.0), pixel_noise_px=0.5, outlier_ratio=0.2)
        model, info = _run(p, route)
        assert info.ok, info.decision
        assert _err_deg(model, p) < 0.5


def test_cameras_facing_each_other(rng):
    """eta near pi with the scene between the cameras (parallax near 180 deg)."""
    p = make_pair(
        rng,
        yaw_v_rad=0.0,
        yaw_u_rad=np.pi - 0.1,
        baseline_m=(14.0, 1.0, 0.0),
        depth_m=(5.0, 9.0),
        tilt_v_rad=0.02,
        tilt_u_rad=0.03,
    )
    for route in ROUTES:
        model, info = _run(p, route)
        assert info.ok, (route, info.decision)
        assert _err_deg(model, p) < 0.5


def test_eight_point_eta_sigma_is_calibrated(rng):
    # Refined on the Sampson error, the eight-point estimate is the optimum whose
    # covariance eta_sigma describes (it was an xfail while the route stopped at the
    # algebraic fit: RMS z 1.3-1.6).
    # Over 100 suite seeds x 12 pairs the pooled RMS z was 1.035, but the RMS of 12
    # left (0.5, 1.4) at 5 seeds (e.g. 9: 1.42; up to 1.70): for exactly calibrated
    # normal z it is sqrt(chi2_12 / 12), above 1.4 with probability 2.4 %. Over 60
    # pairs, with RMS z 1.035, the band is left with probability about 1e-4
    # (chi-square, Wilson-Hilferty); band unchanged.
    z = []
    for _ in range(60):
        p = make_pair(rng, pixel_noise_px=0.5, outlier_ratio=0.0, num_points=100)
        model, _ = _run(p, "eight-point", ransac_max_iterations=300)
        z.append(wrap(model.eta_rad - p.eta_true_rad) / model.eta_sigma_rad)
    assert 0.5 < float(np.sqrt(np.mean(np.square(z)))) < 1.4


# --- expected failures are returned, bad input raises ----------------------------------


def test_too_few_matches_is_a_decision(rng):
    p = make_pair(rng, num_points=10, pixel_noise_px=0.0, outlier_ratio=0.0)
    model, info = _run(p)
    assert model is None and not info.ok
    assert info.decision == "too few matches: 10 < 15"
    assert info.inlier_mask.shape == (10,) and not info.inlier_mask.any()


@pytest.mark.parametrize("route", ROUTES)
def test_random_matches_are_rejected(rng, route):
    K = default_K()
    pv = rng.uniform([0, 0], [639, 479], (60, 2))
    pu = rng.uniform([0, 0], [639, 479], (60, 2))
    G = level_from_cam_from_tilt_roll(0.1, 0.0)
    model, info = estimate_relative_yaw(
        pv, pu, K, K, G, G, TwoViewConfig(route=route, min_inliers=30, ransac_max_iterations=300)
    )
    assert model is None and not info.ok
    assert info.decision.startswith(("too few inliers", "degenerate"))


def test_bad_inputs_raise():
    K = default_K()
    G = level_from_cam_from_tilt_roll(0.1, 0.0)
    pts = np.zeros((20, 2))
    cfg = TwoViewConfig()
    with pytest.raises(InputError, match=r"pts_v_px must have shape \(N, 2\), got \(20, 3\)"):
        estimate_relative_yaw(np.zeros((20, 3)), pts, K, K, G, G, cfg)
    with pytest.raises(InputError, match="pts_u_px contains NaN or inf"):
        bad = pts.copy()
        bad[3, 1] = np.nan
        estimate_relative_yaw(pts, bad, K, K, G, G, cfg)
    with pytest.raises(InputError, match=r"same shape, got \(20, 2\) and \(19, 2\)"):
        estimate_relative_yaw(pts, pts[:19], K, K, G, G, cfg)
    with pytest.raises(InputError, match="K_u must have fx, fy > 0"):
        estimate_relative_yaw(pts, pts, K, -K, G, G, cfg)
    with pytest.raises(InputError, match=r"K_v must be a finite \(3, 3\) camera matrix"):
        estimate_relative_yaw(pts, pts, np.eye(2), K, G, G, cfg)
    with pytest.raises(InputError, match="G_u is not a rotation matrix"):
        estimate_relative_yaw(pts, pts, K, K, G, 2 * G, cfg)
    with pytest.raises(InputError, match="gravity_sigma_u_rad must be a finite number >= 0"):
        estimate_relative_yaw(pts, pts, K, K, G, G, cfg, gravity_sigma_u_rad=-0.1)
    with pytest.raises(InputError, match="pts_v_px must be numeric"):
        estimate_relative_yaw(np.full((20, 2), "a"), pts, K, K, G, G, cfg)
    with pytest.raises(ConfigError, match="two_view.route 'seven-point' is not one of upright"):
        estimate_relative_yaw(pts, pts, K, K, G, G, dataclasses.replace(cfg, route="seven-point"))


def test_config_route_is_checked_on_load():
    from pipeline.config import load_config

    with pytest.raises(ConfigError, match="two_view.route: 'seven-point' is not one of"):
        load_config(overrides=["two_view.route=seven-point"])
    assert load_config(overrides=["two_view.route=five-point"]).two_view.route == "five-point"


def test_one_gravity_exact_the_other_not(rng):
    s = math.radians(0.3)
    p = make_pair(rng, pixel_noise_px=0.5, outlier_ratio=0.1)
    G_u_noisy = perturb_gravity(p.G_u, s, rng)
    model, info = estimate_relative_yaw(
        p.pts_v_px,
        p.pts_u_px,
        p.K_v,
        p.K_u,
        p.G_v,
        G_u_noisy,
        TwoViewConfig(),
        gravity_sigma_v_rad=0.0,
        gravity_sigma_u_rad=s,
    )
    assert info.ok and math.isfinite(model.eta_sigma_rad)
    assert _err_deg(model, p) < 0.3


def test_rolled_camera_frames(rng):
    # A strongly rolled and tilted pair (20 deg roll): conventions still hold exactly.
    p = make_pair(
        rng,
        roll_v_rad=math.radians(20),
        tilt_u_rad=math.radians(15),
        pixel_noise_px=0.0,
        outlier_ratio=0.0,
    )
    model, _ = _run(p)
    assert abs(wrap(model.eta_rad - p.eta_true_rad)) < 1e-9
    assert rot_x(0.0).shape == (3, 3)


@pytest.mark.parametrize("route", ROUTES)
def test_degenerate_inputs_are_decisions(rng, route):
    K = default_K()
    G = level_from_cam_from_tilt_roll(0.1, 0.0)
    cfg = TwoViewConfig(route=route, ransac_max_iterations=200)
    same = np.tile([[100.0, 200.0]], (30, 1))
    model, info = estimate_relative_yaw(same, same, K, K, G, G, cfg)
    assert model is None and info.decision.startswith("degenerate")
    # Two identical images: no motion at all. E is undefined (the essential routes
    # refuse), but the upright model is not: eta = 0.
    pts = rng.uniform([0, 0], [639, 479], (30, 2))
    model, info = estimate_relative_yaw(pts, pts, K, K, G, G, cfg)
    if route == "upright":
        assert info.ok and abs(model.eta_rad) < 1e-9
    else:
        assert model is None and info.decision == "degenerate: no essential matrix"


# --- the synthetic generator's dominant plane (benchmarks.two_view.make_pair) ------------


def _homography_residuals_px(pv, pu, fit) -> np.ndarray:
    """Residuals (px) of all matches under the DLT homography fitted to rows ``fit``."""
    A = []
    for (x, y), (u, v) in zip(pv[fit], pu[fit], strict=True):
        A.append([-x, -y, -1, 0, 0, 0, u * x, u * y, u])
        A.append([0, 0, 0, -x, -y, -1, v * x, v * y, v])
    H = np.linalg.svd(np.array(A))[2][-1].reshape(3, 3)
    q = np.column_stack([pv, np.ones(len(pv))]) @ H.T
    return np.linalg.norm(q[:, :2] / q[:, 2:] - pu, axis=1)


def test_make_pair_ground_points_lie_on_one_plane(rng):
    from benchmarks.two_view import run_two_view

    # ground_fraction = 0 draws the same points as before the option existed.
    a = make_pair(np.random.default_rng(3), num_points=50)
    b = make_pair(np.random.default_rng(3), num_points=50, ground_fraction=0.0)
    np.testing.assert_array_equal(a.pts_v_px, b.pts_v_px)
    # Noise-free matches of a plane are related by one homography; general ones are not.
    kw = {"num_points": 60, "pixel_noise_px": 0.0, "outlier_ratio": 0.0}
    kw |= {"tilt_v_rad": 0.35, "tilt_u_rad": 0.3}
    for gf, planar in ((1.0, True), (0.0, False)):
        p = make_pair(rng, ground_fraction=gf, **kw)
        err = _homography_residuals_px(p.pts_v_px, p.pts_u_px, slice(None)).max()
        assert (err < 1e-6) if planar else (err > 1.0)
    # 80 %: the first 12 of 60 points are off the plane, the last 48 on it.
    p = make_pair(rng, ground_fraction=0.8, **kw)
    res = _homography_residuals_px(p.pts_v_px, p.pts_u_px, slice(12, None))
    assert res[12:].max() < 1e-6 and np.all(res[:12] > 1e-3)
    rows, summary = run_two_view(
        out_dir=None,
        trials=2,
        gravity_noise_deg=(0.0,),
        routes=["eight-point"],
        references="none",
        ground_fraction=0.8,
    )
    assert len(rows) == 2 and summary[0]["route"] == "eight-point"
    assert summary[0]["failed"] == 0 and summary[0]["median_deg"] < 0.5


def test_the_inflated_ransac_threshold_with_inexact_gravity_is_warned_about(tmp_path):
    """two_view.gravity_threshold_factor > 0 with stated gravity noise: two-step yaws of
    configs/object_ring_48.yaml at 7.6 deg RMS against 1.1 at the default (46 deg after
    the refinement in the fourth session; 0.054 now): the stage says so, naming the option,
    in its log and its report; silent at the default and with exact gravity."""
    from pipeline.io.cameras import make_camera
    from pipeline.scene.cameras import CameraIntrinsics, CameraSet
    from pipeline.stages.two_view import _option_warnings

    k = CameraIntrinsics(fx=500.0, fy=500.0, cx=319.5, cy=239.5, width=640, height=480)

    def cams(sigma):
        return CameraSet(
            cameras=tuple(
                make_camera(f"c{i}", tmp_path / f"c{i}.png", k, tilt_rad=0.3, roll_rad=0.0,
                            gravity_sigma_rad=sigma)
                for i in range(2)
            ),
            anchor="c0",
        )  # fmt: skip

    on = dataclasses.replace(TwoViewConfig(), gravity_threshold_factor=1.0)
    (w,) = _option_warnings(on, cams(math.radians(0.5)))
    assert "two_view.gravity_threshold_factor = 1" in w and "'c0'" in w
    assert _option_warnings(TwoViewConfig(), cams(math.radians(0.5))) == []
    assert _option_warnings(on, cams(0.0)) == []
