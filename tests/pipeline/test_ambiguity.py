"""Tests of pipeline/two_view/ambiguity.py: the yaw profile of a pair (issue 9, item 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.config import TwoViewConfig
from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
from pipeline.geometry.rotation import rot_z
from pipeline.two_view.ambiguity import yaw_profile
from pipeline.two_view.route import estimate_relative_yaw
from pipeline.verify.error_floor import EdgeProfiles, edge_variances


def _project(R_world_from_cam, centre_m, X, K):
    p = (X - centre_m) @ R_world_from_cam
    return p[:, :2] / p[:, 2:] * K[0, 0] + K[:2, 2]


def _wide_pair(rng, n=200, noise_px=0.5):
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    G = level_from_cam_from_tilt_roll(0.0, 0.0)
    X_v = rng.uniform([-3, -2, 6], [3, 2, 12], (n, 3))
    R = G.T @ rot_z(0.3) @ G
    px = lambda X: X[:, :2] / X[:, 2:] * 500 + [320, 240]  # noqa: E731
    pv = px(X_v) + rng.normal(0, noise_px, (n, 2))
    pu = px(X_v @ R.T + [0.5, 0.0, 0.1]) + rng.normal(0, noise_px, (n, 2))
    return pv, pu, K, G


def _object_ring_pair(rng, step_deg=7.5, f_px=4000.0, n=300):
    """Two views of a cylinder (0.3 m radius) from 10 m, 7.5 deg apart on a ring, 9 deg fov.

    Near-affine views of a small depth range: the bas-relief ambiguity of issue 9.
    """
    K = np.array([[f_px, 0, 320], [0, f_px, 240], [0, 0, 1.0]])
    G = level_from_cam_from_tilt_roll(math.radians(3.0), 0.0)

    def cam(yaw):
        c = np.array([-10.0 * math.cos(yaw), -10.0 * math.sin(yaw), 0.5])
        return rot_z(yaw) @ G, c

    ang = rng.uniform(-1.2, 1.2, n) + math.pi
    X = np.c_[0.3 * np.cos(ang), 0.3 * np.sin(ang), rng.uniform(0, 0.6, n)]
    (Rv, cv), (Ru, cu) = cam(0.0), cam(math.radians(step_deg))
    pv = _project(Rv, cv, X, K) + rng.normal(0, 0.5, (n, 2))
    pu = _project(Ru, cu, X, K) + rng.normal(0, 0.5, (n, 2))
    return pv, pu, K, G, -math.radians(step_deg)


def test_profile_is_the_gauss_newton_parabola_near_the_estimate():
    # A well-conditioned pair: within 3 sigma the profile follows (delta / sigma)^2.
    # Measured: 0.8 / 3.1 / 6.8 at 0.88, 1.76, 2.63 sigma (squares 0.8, 3.1, 6.9).
    pv, pu, K, G = _wide_pair(np.random.default_rng(1))
    # The fit's own sigma: no focal share (upright.py U7), which the profile does not see.
    model, info = estimate_relative_yaw(
        pv, pu, K, K, G, G, TwoViewConfig(), focal_sigma_v=0.0, focal_sigma_u=0.0
    )
    s = model.eta_sigma_rad
    p = yaw_profile(
        pv,
        pu,
        K,
        K,
        G,
        G,
        model.eta_rad,
        model.t_u_from_v,
        sigma_px=0.5,
        threshold_px=1.5,
        range_rad=3 * s,
        step_rad=s,
    )
    assert p.offsets_rad.tolist() == pytest.approx([-3 * s, -2 * s, -s, 0, s, 2 * s, 3 * s])
    assert p.dchi2[3] == 0.0
    expected = (p.offsets_rad / s) ** 2
    # The pixel sigma of the profile (0.5) and the refinement's own estimate differ by a
    # few per cent; the band allows that and the second-order terms.
    assert np.all(np.abs(p.dchi2 - expected) <= 0.3 * expected + 0.2)


def test_route_attaches_the_profile_and_the_option_turns_it_off():
    pv, pu, K, G = _wide_pair(np.random.default_rng(2))
    cfg = TwoViewConfig()
    model, _ = estimate_relative_yaw(pv, pu, K, K, G, G, cfg)
    p = model.yaw_profile
    steps = round(cfg.ambiguity_range_deg / cfg.ambiguity_step_deg)
    assert p is not None and p.offsets_rad.size == 2 * steps + 1
    assert p.offsets_rad[-1] == pytest.approx(math.radians(cfg.ambiguity_range_deg))
    # No second basin: the honest variance (no floor) is the Gauss-Newton one.
    step = np.array([math.radians(cfg.ambiguity_step_deg)])
    prof = EdgeProfiles(np.array([model.eta_sigma_rad]), step, (p.dchi2,))
    var, mass, _, _ = edge_variances(prof, 0.0, math.radians(1.0))
    # (Measured: mass 2.6e-5, from the offsets just outside 3 sigma.)
    assert mass[0] < 1e-3
    assert math.sqrt(var[0]) == pytest.approx(model.eta_sigma_rad, rel=1e-2)
    off, _ = estimate_relative_yaw(pv, pu, K, K, G, G, TwoViewConfig(ambiguity_check=False))
    assert off.yaw_profile is None and off.eta_rad == model.eta_rad


def test_near_affine_pair_confidently_wrong_is_covered_by_its_profile():
    # Issue 9's failure, reproduced with exact gravity: the refinement lands about 0 deg
    # while the truth is -7.5 deg, with a Gauss-Newton sigma of hundredths of a degree.
    # Measured (seed 0): error 7.75 deg, sigma 0.070 deg (z = 111); the profile explains
    # the matches better 6.5 deg away (dchi2 -28), the honest sigma is 6.5 deg (z = 1.2)
    # and the alternative holds nearly all the probability.
    pv, pu, K, G, eta_true = _object_ring_pair(np.random.default_rng(0))
    model, info = estimate_relative_yaw(pv, pu, K, K, G, G, TwoViewConfig())
    err = model.eta_rad - eta_true
    assert abs(err) / model.eta_sigma_rad > 20  # the failure is there
    p = model.yaw_profile
    # The truth is inside the profile's range and explains the matches about as well.
    k = int(np.argmin(np.abs(p.offsets_rad + err)))
    assert p.dchi2[k] < 4.0
    prof = EdgeProfiles(
        np.array([model.eta_sigma_rad]), np.array([p.offsets_rad[1] - p.offsets_rad[0]]), (p.dchi2,)
    )
    var, mass, alt, _ = edge_variances(prof, 0.0, math.radians(1.0))
    assert abs(err) / math.sqrt(var[0]) < 3.0
    assert mass[0] > 0.1  # dropped as ambiguous by verify's default


def _reference_costs(b_v, b_u, P2, Q_v, eta_hat, offsets, t_hat, thr2, iterations, cos_noise):
    """(A1) at every offset in plain numpy, one yaw at a time: the batched numpy code the
    compiled kernel (``ambiguity._profile_costs``) replaced, kept as its reference."""
    from pipeline.geometry.rotation import rot_z

    def sampson2(t, w, a, Q2):
        S = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        fx, fu = a @ -(S @ P2.T), b_u @ (S @ Q2.T)
        den = (fx * fx).sum(-1) + (fu * fu).sum(-1)
        return (w @ t) ** 2 / np.maximum(den, 1e-300), den

    def cost_at(eta, t0):
        Rz = rot_z(eta)
        a = b_v @ Rz.T
        w = np.cross(a, b_u)
        Q2 = (Q_v.T @ Rz.T)[:2]
        t = t0 / np.linalg.norm(t0)
        r2, den = sampson2(t, w, a, Q2)
        best_c, best_t, best_r2 = np.minimum(r2, thr2).sum(), t, r2
        for _ in range(iterations):
            inl = r2 < thr2
            if inl.sum() < 3:
                break
            wt = np.where(inl, 1.0 / np.maximum(den, 1e-300), 0.0)
            tn = np.linalg.eigh((w * wt[:, None]).T @ w)[1][:, 0]
            r2n, denn = sampson2(tn, w, a, Q2)
            c = np.minimum(r2n, thr2).sum()
            if not c < best_c * (1.0 - 1e-9):
                break
            best_c, best_t, best_r2, r2, den = c, tn, r2n, r2n, denn
        t, r2 = best_t, best_r2
        inl = r2 < thr2
        vv, uu = (a * a).sum(1), (b_u * b_u).sum(1)
        ab, at, bt = (a * b_u).sum(1), a @ t, b_u @ t
        det = vv * uu - ab * ab
        det = np.where(np.abs(det) < 1e-15, np.nan, det)
        lv, lu = (-at * uu + ab * bt) / det, (vv * bt - ab * at) / det
        flat = ab / np.sqrt(vv * uu) > cos_noise
        plus = ((lv > 0) & (lu > 0)) | flat
        minus = ((lv < 0) & (lu < 0)) | flat
        front = plus if (plus & inl).sum() >= (minus & inl).sum() else minus
        return float(np.where(front & inl, r2, thr2).sum()), t

    half = len(offsets) // 2
    costs = np.empty(len(offsets))
    costs[half], t_mid = cost_at(eta_hat + offsets[half], t_hat)
    for step in (-1, 1):
        t = t_mid
        for k in range(half + step, len(offsets) if step > 0 else -1, step):
            costs[k], t = cost_at(eta_hat + offsets[k], t)
    return costs


@pytest.mark.parametrize("case", ["wide", "ring", "ring_outliers"])
def test_compiled_profile_matches_its_numpy_reference(case):
    from pipeline.two_view import ambiguity
    from pipeline.two_view.epipolar import normalized_from_pixel

    rng = np.random.default_rng(7)
    if case == "wide":
        pv, pu, K, G = _wide_pair(rng)
        eta, t = 0.3, np.array([0.5, 0.0, 0.1])
    else:
        pv, pu, K, G, _ = _object_ring_pair(rng)
        if case == "ring_outliers":
            pu[::3] = rng.uniform(0, [640, 480], (len(pu[::3]), 2))
        model, _ = estimate_relative_yaw(pv, pu, K, K, G, G, TwoViewConfig())
        eta, t = model.eta_rad, np.asarray(model.t_u_from_v)
    b_v = normalized_from_pixel(pv, K) @ G.T
    b_u = normalized_from_pixel(pu, K) @ G.T
    P2 = (np.linalg.inv(K).T @ G.T)[:2]
    Q_v = G @ np.linalg.inv(K)
    offsets = np.arange(-20, 21) * math.radians(1.0)
    args = (b_v, b_u, P2, Q_v, eta + 0.002, offsets, G @ (t / np.linalg.norm(t)), 2.25, 4)
    cos_noise = math.cos(1.5 / K[0, 0])
    got = ambiguity._profile_costs(*args, cos_noise, 0)  # the path only: no search
    ref = _reference_costs(*args, cos_noise)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    assert np.ptp(ref) > 1.0  # the profile is not flat: the comparison means something


def test_search_finds_the_basin_a_lost_path_never_reaches():
    # The estimate 12 deg off the truth with a translation that explains nothing there:
    # one step of yaw (1 deg) moves the matches of these narrow views by 70 px, so the
    # path from the estimate stays at the truncation over the whole range (the low-texture
    # ring's cam_34-cam_37 at seed 2: 26 deg off with a sigma of 1.6 deg, every offset of
    # its profile at the truncation). The two-match translations find the truth's basin.
    pv, pu, K, G, eta_true = _object_ring_pair(np.random.default_rng(3))
    eta_hat = eta_true + math.radians(12.0)
    t_bad = np.array([0.0, 1.0, 0.0])
    kw = dict(sigma_px=0.5, threshold_px=1.5, range_rad=math.radians(20), step_rad=math.radians(1))
    lost = yaw_profile(pv, pu, K, K, G, G, eta_hat, t_bad, **kw)
    found = yaw_profile(pv, pu, K, K, G, G, eta_hat, t_bad, search_samples=24, **kw)
    at_truth = int(np.argmin(np.abs(lost.offsets_rad + math.radians(12.0))))
    # Measured: the path only, dchi2 0 everywhere; searched, -2423 1 deg beside the truth
    # (300 matches, 0.5 px noise: nearly all of them inliers there).
    assert np.abs(lost.dchi2).max() < 1.0
    assert found.dchi2[at_truth] < -1000.0
    assert int(np.argmin(found.dchi2)) in range(at_truth - 2, at_truth + 3)
    # The search only ever lowers a cost (it replaces a fit when that ends cheaper).
    assert np.all(found.dchi2 <= lost.dchi2 + 1e-9)
