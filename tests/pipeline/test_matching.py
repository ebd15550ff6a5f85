"""Pair selection and descriptor matching (pipeline/frontend/matching.py)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import FeaturesConfig, MatchingConfig
from pipeline.errors import ConfigError
from pipeline.frontend.features import ImageFeatures, detect_features
from pipeline.frontend.matching import (
    MATCHER_VERSION,
    bag_of_words,
    match_descriptors,
    match_pairs,
    match_settings,
    select_pairs,
)
from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
from pipeline.geometry.rotation import rot_z
from tests.pipeline.frontend_data import face_textures, render_room

K = np.array([[240.0, 0.0, 159.5], [0.0, 240.0, 119.5], [0.0, 0.0, 1.0]])
YAWS_DEG = np.arange(0.0, 360.0, 40.0)


@pytest.fixture(scope="module")
def ring_features() -> list[ImageFeatures]:
    """9 cameras near the room's centre, 40 deg apart in yaw."""
    G = level_from_cam_from_tilt_roll(np.radians(8.0), 0.0)
    tex = face_textures(0)
    out = []
    for i, y in enumerate(np.radians(YAWS_DEG)):
        c = 0.3 * np.array([np.cos(y), np.sin(y), 0.0]) + [0.0, 0.0, 1.5]
        img = render_room(K, rot_z(y) @ G, c, (320, 240), tex)
        out.append(detect_features(img, FeaturesConfig(max_features=1500)))
        assert out[-1].num_keypoints > 200, i
    return out


def test_ratio_and_mutual_checks_hand_worked():
    a = np.array([[0, 0], [10, 0], [0, 10], [5, 5]], np.float32)
    b = np.array([[0, 0.5], [10, 0.2], [0.1, 10], [0.12, 10]], np.float32)
    cfg = MatchingConfig(ratio=0.8, mutual=False)
    # a0 -> b0 (0.5 vs 10.0) and a1 -> b1 (0.2 vs 10.0) pass; a2 is 0.10 from b2 and 0.12
    # from b3 (ratio 0.83) and a3 (5, 5) is 6.73 from b0 and 6.93 from b1 (0.97): rejected.
    assert match_descriptors(a, b, "sift", cfg).tolist() == [[0, 0], [1, 1]]
    # Mutual check: a 5th descriptor near b1 is b1's best match, so a1 -> b1 loses.
    a5 = np.vstack([a, [[10, 0.21]]]).astype(np.float32)
    assert match_descriptors(a5, b, "sift", cfg).tolist() == [[0, 0], [1, 1], [4, 1]]
    mutual = match_descriptors(a5, b, "sift", MatchingConfig(ratio=0.8, mutual=True))
    assert mutual.tolist() == [[0, 0], [4, 1]]
    assert mutual.dtype == np.int32


def test_hamming_matching_of_binary_descriptors(rng):
    a = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    perm = rng.permutation(40)
    b = a[perm].copy()
    b[:, 0] ^= 1  # one bit off each
    m = match_descriptors(a, b, "orb", MatchingConfig())
    assert len(m) == 40
    np.testing.assert_array_equal(perm[m[:, 1]], m[:, 0])


def test_empty_and_bad_inputs():
    z = np.zeros((0, 128), np.float32)
    one = np.zeros((1, 128), np.float32)
    assert match_descriptors(z, one, "sift", MatchingConfig()).shape == (0, 2)
    assert match_descriptors(one, one, "sift", MatchingConfig()).shape == (0, 2)
    with pytest.raises(ConfigError, match=r"matching.ratio = 1.5 is out of range: .* \(0, 1\]"):
        match_descriptors(one, one, "sift", MatchingConfig(ratio=1.5))


def test_matching_neighbours_in_the_room(ring_features):
    f = ring_features
    near = match_descriptors(f[0].descriptors, f[1].descriptors, "sift", MatchingConfig())
    far = match_descriptors(f[0].descriptors, f[4].descriptors, "sift", MatchingConfig())
    assert len(near) > 50  # 40 deg apart: much shared (77 measured)
    assert len(far) < 30  # opposite walls: little, all chance
    # Matches are one-to-one with the mutual check.
    assert len(np.unique(near[:, 0])) == len(near) == len(np.unique(near[:, 1]))


def test_all_pairs_below_the_threshold():
    f = ImageFeatures(np.zeros((3, 2)), np.zeros((3, 128), np.float32), "sift", 4, 4)
    empty = ImageFeatures(np.zeros((0, 2)), np.zeros((0, 128), np.float32), "sift", 4, 4)
    sel = select_pairs([f, None, f, empty, f, f], MatchingConfig(all_pairs_max_cameras=4))
    assert sel.method == "all-pairs"
    assert sel.pairs.tolist() == [[0, 2], [0, 4], [0, 5], [2, 4], [2, 5], [4, 5]]
    assert np.isnan(sel.similarity).all()


def test_retrieval_keeps_top_k_and_finds_neighbours(ring_features):
    n = len(ring_features)
    found = []
    # Over vocabulary seeds: which neighbours one seed's vocabulary finds turns on small
    # differences in the descriptors (seed 0 with 64 words found 7 or more of the 9 where
    # this test passed before, 6 on a fresh install on an AMD EPYC machine).
    for seed in range(8):
        cfg = MatchingConfig(
            all_pairs_max_cameras=5, retrieval_top_k=2, vocabulary_seed=seed,
            vocabulary_sample=8000,
        )  # fmt: skip
        sel = select_pairs(list(ring_features), cfg)
        assert sel.method == "retrieval"
        # At most N k pairs (the symmetrised union), at least N k / 2; every image in >= k.
        assert n * 2 // 2 <= len(sel.pairs) <= n * 2
        assert (sel.pairs[:, 0] < sel.pairs[:, 1]).all()
        deg = np.bincount(sel.pairs.ravel(), minlength=n)
        assert (deg >= 2).all()
        assert np.all(np.isfinite(sel.similarity)) and (sel.similarity <= 1.0 + 1e-9).all()
        gap = np.abs(sel.pairs[:, 0] - sel.pairs[:, 1]) % n
        found.append(int(np.count_nonzero(np.minimum(gap, n - gap) == 1)))
    # Neighbours (40 deg apart, ring-adjacent) make up most of the selection: 9 of the 36
    # pairs, so 12-18 pairs drawn at random hold 3-4.5 of them; measured 7-9 a seed
    # (mean 8.1) with the default 256 words.
    assert min(found) >= 6 and np.mean(found) >= 0.75 * n, found


def test_bag_of_words_is_normalised_and_seeded(ring_features):
    cfg = MatchingConfig(vocabulary_size=32, vocabulary_sample=4000)
    h = bag_of_words([*ring_features[:4], None], cfg)
    assert h.shape == (5, 32)
    np.testing.assert_allclose(np.linalg.norm(h[:4], axis=1), 1.0)
    assert not h[4].any()
    np.testing.assert_array_equal(h, bag_of_words([*ring_features[:4], None], cfg))


def test_l2_matching_equals_opencv_bfmatcher(rng):
    import cv2

    a = rng.random((300, 128)).astype(np.float32)
    b = np.vstack(
        [
            a[:150] + 0.05 * rng.random((150, 128)).astype(np.float32),
            rng.random((200, 128)).astype(np.float32),
        ]
    )[rng.permutation(350)]
    for ratio, mutual in ((0.8, True), (0.9, False)):
        ours = match_descriptors(a, b, "sift", MatchingConfig(ratio=ratio, mutual=mutual))
        bf = cv2.BFMatcher(cv2.NORM_L2)
        ref = {
            (m[0].queryIdx, m[0].trainIdx)
            for m in bf.knnMatch(a, b, k=2)
            if m[0].distance < ratio * m[1].distance
        }
        if mutual:
            back = {m.queryIdx: m.trainIdx for m in bf.match(b, a)}
            ref = {(i, j) for i, j in ref if back[j] == i}
        assert set(map(tuple, ours.tolist())) == ref
        assert 100 < len(ref) <= 300


def test_blas_and_opencv_matchers_agree_on_rendered_views(ring_features):
    from pipeline.frontend.prefilter import prefilter_inliers as _prefilter_inliers

    f0, f1 = ring_features[0], ring_features[1]
    cfg = MatchingConfig()
    ours = match_descriptors(f0.descriptors, f1.descriptors, "sift", cfg)
    ref = match_descriptors(
        f0.descriptors, f1.descriptors, "sift", MatchingConfig(matcher="opencv")
    )
    a, b = set(map(tuple, ours.tolist())), set(map(tuple, ref.tolist()))
    # Both exact: they may differ only at float-rounding ties (none measured here).
    assert len(a) > 50
    assert len(a ^ b) <= 0.01 * len(b)
    # The pair's geometry sees the same support.
    n_ours = _prefilter_inliers(f0.keypoints_px[ours[:, 0]], f1.keypoints_px[ours[:, 1]], cfg)
    n_ref = _prefilter_inliers(f0.keypoints_px[ref[:, 0]], f1.keypoints_px[ref[:, 1]], cfg)
    assert 30 < n_ref and abs(n_ours - n_ref) <= 0.02 * n_ref


def test_blocks_of_rows_give_the_same_matches(ring_features, monkeypatch):
    import pipeline.frontend.matching as matching

    f0, f1 = ring_features[0], ring_features[1]
    whole = match_descriptors(f0.descriptors, f1.descriptors, "sift", MatchingConfig())
    nb = f1.num_keypoints
    # 7 rows per block: many blocks and (unless 7 divides Na) a ragged last one.
    monkeypatch.setattr(matching, "_CHUNK_ELEMENTS", 7 * nb + 3)
    assert f0.num_keypoints % 7 != 0
    blocked = match_descriptors(f0.descriptors, f1.descriptors, "sift", MatchingConfig())
    np.testing.assert_array_equal(blocked, whole)
    assert len(whole) > 50


def test_mutual_check_across_blocks_keeps_the_first_of_tied_rows(monkeypatch):
    import pipeline.frontend.matching as matching

    # a0 and a2 are the same descriptor, both nearest to b0: b0's best row is the first
    # (numpy's argmin convention), so only (0, 0) survives the mutual check, whether or
    # not the two rows fall into the same block.
    a = np.array([[0, 0], [10, 10], [0, 0]], np.float32)
    b = np.array([[0, 0.5], [10, 10.5], [20, 0]], np.float32)
    cfg = MatchingConfig(ratio=0.8, mutual=True)
    expected = [[0, 0], [1, 1]]
    assert match_descriptors(a, b, "sift", cfg).tolist() == expected
    monkeypatch.setattr(matching, "_CHUNK_ELEMENTS", 3)  # one row per block
    assert match_descriptors(a, b, "sift", cfg).tolist() == expected
    no_mutual = MatchingConfig(ratio=0.8, mutual=False)
    assert match_descriptors(a, b, "sift", no_mutual).tolist() == [[0, 0], [1, 1], [2, 0]]


def test_match_pairs_in_threads_equals_one_thread(ring_features):
    pairs = np.array([[0, 1], [0, 2], [1, 2], [3, 4], [0, 8]])
    one = list(match_pairs(ring_features, pairs, MatchingConfig(workers=1)))
    two = list(match_pairs(ring_features, pairs, MatchingConfig(workers=2)))
    assert len(one) == len(two) == 5
    for (m1, w1, c1), (m2, _, _), (a, b) in zip(one, two, pairs, strict=True):
        np.testing.assert_array_equal(m1, m2)
        ref = match_descriptors(
            ring_features[a].descriptors, ring_features[b].descriptors, "sift", MatchingConfig()
        )
        np.testing.assert_array_equal(m1, ref)
        assert w1 > 0 and c1 >= 0
    assert list(match_pairs(ring_features, np.zeros((0, 2), int), MatchingConfig())) == []


def test_match_settings_name_every_setting_that_changes_matches():
    import dataclasses

    s = match_settings(MatchingConfig())
    assert s == {"ratio": 0.8, "mutual": True, "matcher": "blas", "version": MATCHER_VERSION}
    # Every other field decides which pairs are matched or what happens to them later,
    # never a pair's matches; a new field must be placed on one side or the other.
    elsewhere = {
        "workers",
        "all_pairs_max_cameras",
        "retrieval_top_k",
        "vocabulary_size",
        "vocabulary_sample",
        "vocabulary_seed",
        "expansion_rounds",
        "expansion_min_partners",
        "expansion_bridge_top_k",
        "min_matches",
        "prefilter_threshold_px",
        "prefilter_confidence",
        "prefilter_max_iterations",
        "prefilter_model",
        "prefilter_gravity_max_sigma_deg",
    }
    fields = {f.name for f in dataclasses.fields(MatchingConfig)}
    assert fields == (set(s) - {"version"}) | elsewhere
    assert match_settings(MatchingConfig(matcher="opencv"))["matcher"] == "opencv"
    assert match_settings(MatchingConfig(workers=1)) == s


def test_bad_matcher_settings():
    one = np.zeros((2, 128), np.float32)
    with pytest.raises(ValueError, match=r"matching.matcher: 'flann' is not one of 'blas', "):
        match_descriptors(one, one, "sift", MatchingConfig(matcher="flann"))
    with pytest.raises(ConfigError, match=r"matching.workers = -1 is out of range"):
        list(match_pairs([None], np.zeros((0, 2), int), MatchingConfig(workers=-1)))
    from pipeline.config import load_config

    with pytest.raises(ConfigError, match="matcher"):
        load_config(None, ["matching.matcher=flann"])
