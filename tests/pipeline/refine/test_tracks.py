"""Tests of pipeline/refine/tracks.py: union-find over (image, keypoint)."""

import numpy as np

from pipeline.refine.tracks import PairMatches, build_tracks


def test_chains_merge_into_one_track_across_three_views():
    p = [
        PairMatches(0, 1, np.array([3]), np.array([7])),
        PairMatches(1, 2, np.array([7]), np.array([1])),
        PairMatches(0, 2, np.array([3]), np.array([1])),
    ]
    t = build_tracks(p, np.array([5, 8, 2]))
    assert t.num_tracks == 1
    assert t.camera.tolist() == [0, 1, 2] and t.keypoint.tolist() == [3, 7, 1]


def test_a_track_with_two_keypoints_of_one_image_is_dropped():
    p = [
        PairMatches(0, 1, np.array([0, 1]), np.array([0, 1])),
        PairMatches(1, 2, np.array([0]), np.array([0])),
        PairMatches(2, 0, np.array([0]), np.array([2])),  # 0:0 and 0:2 end up together
    ]
    t = build_tracks(p, np.array([3, 2, 1]))
    assert t.num_dropped_inconsistent == 1
    assert t.num_tracks == 1 and t.keypoint.tolist() == [1, 1]


def test_no_pairs_gives_no_tracks():
    t = build_tracks([], np.array([4, 4]))
    assert t.num_tracks == 0 and t.num_observations == 0
