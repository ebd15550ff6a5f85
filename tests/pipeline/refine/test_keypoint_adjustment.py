"""Track keypoints moved to one scene point each (pipeline/refine/keypoint_adjustment.py)."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.refine.keypoint_adjustment import adjust_track_keypoints
from pipeline.refine.patch_align import align_patches, local_affines
from pipeline.refine.tracks import PairMatches, build_tracks

#: Image c is image 0 warped by x_c = A_c [x_0; 1].
_WARPS = [
    np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    np.array([[1.04, 0.05, 7.2], [-0.03, 0.98, -4.1]]),
    np.array([[0.95, -0.06, -5.5], [0.04, 1.03, 6.3]]),
]


def _apply(A, x):
    return x @ A[:, :2].T + A[:, 2]


def _scene(n=150, noise_px=0.4, seed=0):
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur((rng.random((360, 480)) * 255).astype(np.float32), (0, 0), 2.0)
    ims = [cv2.warpAffine(base, A, (480, 360), flags=cv2.INTER_CUBIC) for A in _WARPS]
    x0 = np.c_[rng.uniform(50, 430, n), rng.uniform(50, 310, n)]
    true = [_apply(A, x0) for A in _WARPS]
    kps = [t + rng.normal(0, noise_px, t.shape) for t in true]  # detections, each off
    idx = np.arange(n)
    pairs = [PairMatches(0, 1, idx, idx), PairMatches(1, 2, idx, idx), PairMatches(0, 2, idx, idx)]
    return ims, kps, true, pairs


def _positions(tracks, kps, delta):
    xy = np.array([kps[c][k] for c, k in zip(tracks.camera, tracks.keypoint, strict=True)])
    return xy + delta


def test_a_tracks_observations_become_one_points_images():
    ims, kps, _, pairs = _scene()
    tracks = build_tracks(pairs, np.array([len(k) for k in kps]))
    adj = adjust_track_keypoints(tracks, pairs, kps, lambda c: ims[c])
    assert adj.num_edges == 3 * 150 and adj.num_aligned > 0.95 * adj.num_edges
    assert 0.2 < adj.median_move_px < 1.0
    xy = _positions(tracks, kps, adj.delta_px).reshape(-1, 3, 2)  # tracks of cameras 0, 1, 2
    before = _positions(tracks, kps, 0.0).reshape(-1, 3, 2)
    for c in (1, 2):
        # Image c's observation is the warp of image 0's: one scene point (gauge-free check).
        gap = np.linalg.norm(xy[:, c] - _apply(_WARPS[c], xy[:, 0]), axis=1)
        gap0 = np.linalg.norm(before[:, c] - _apply(_WARPS[c], before[:, 0]), axis=1)
        assert np.median(gap) < 0.04 and np.median(gap0) > 0.4
    # The scene point is where the detections put it on average: the corrections,
    # carried back into image 0, sum to about zero over each track.
    d = adj.delta_px.reshape(-1, 3, 2)
    back = d[:, 0] + sum(d[:, c] @ _WARPS[c][:, :2] for c in (1, 2))  # sum A_c^T d_c
    assert np.median(np.linalg.norm(back, axis=1)) < 0.05  # detections: about 0.7


def test_each_alignment_weighs_by_its_own_variance_against_the_prior():
    ims, kps, _, pairs = _scene(n=150)
    rng = np.random.default_rng(4)
    noisy = [im + rng.normal(0, 3.0, im.shape).astype(np.float32) for im in ims]
    pairs = pairs[:1]  # tracks of two observations: one edge each, solved in closed form
    tracks = build_tracks(pairs, np.array([len(k) for k in kps]))
    sigma = 0.5
    adj = adjust_track_keypoints(tracks, pairs, kps, lambda c: noisy[c], keypoint_sigma_px=sigma)
    xa, xb = kps[0][tracks.keypoint[0::2]], kps[1][tracks.keypoint[1::2]]
    al = align_patches(lambda c: noisy[c], np.zeros(150, int), xa, np.ones(150, int), xb,
                       local_affines(xa, xb, np.zeros(150, int)))  # fmt: skip
    ok = al.ok
    assert ok.mean() > 0.9 and np.ptp(np.log(al.var_px2[ok])) > 1.0  # variances differ
    da, db = adj.delta_px[0::2][ok], adj.delta_px[1::2][ok]
    c = al.xy_px[ok] - xb[ok]
    # Minimising |db - L da - c|^2 / v + (|da|^2 + |db|^2) / sigma^2 puts the residual
    # for L ~ I at r = -c v / (v + 2 sigma^2): a precise alignment is met, a weak one less.
    r = db - np.einsum("nij,nj->ni", al.linear[ok], da) - c
    v = np.maximum(al.var_px2[ok], 1e-4)
    expect = -c * (v / (v + 2 * sigma**2))[:, None]
    # The residuals left are up to about 0.02 px; the closed form holds to 0.0015 (L ~ I).
    assert np.abs(expect).max() > 0.01  # r = 0 (every alignment met exactly) would fail
    np.testing.assert_allclose(r, expect, atol=0.003)


def test_observations_no_accepted_alignment_reaches_stay():
    ims, kps, _, pairs = _scene(n=40)
    flat = [np.full_like(ims[0], 90.0)] * 3  # no texture: every alignment refused
    tracks = build_tracks(pairs, np.array([len(k) for k in kps]))
    adj = adjust_track_keypoints(tracks, pairs, kps, lambda c: flat[c])
    assert adj.num_aligned == 0 and adj.median_move_px == 0.0
    np.testing.assert_array_equal(adj.delta_px, 0.0)


def test_matches_outside_the_tracks_are_not_edges():
    ims, kps, _, pairs = _scene(n=30)
    # A second keypoint of camera 2 matched to the same camera-0 keypoint: that track is
    # contradictory and dropped by build_tracks; its matches must not enter.
    kps[2] = np.vstack([kps[2], kps[2][:1] + 3.0])
    pairs = [*pairs, PairMatches(0, 2, np.array([0]), np.array([30]))]
    tracks = build_tracks(pairs, np.array([len(k) for k in kps]))
    assert tracks.num_dropped_inconsistent == 1
    adj = adjust_track_keypoints(tracks, pairs, kps, lambda c: ims[c])
    assert adj.num_edges == 3 * 29
    assert adj.delta_px.shape == (tracks.num_observations, 2)
