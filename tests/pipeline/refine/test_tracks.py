"""Tests of pipeline/refine/tracks.py: union-find over (image, keypoint)."""

import numpy as np

from pipeline.refine.tracks import PairMatches, build_tracks, consistent_additions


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


def _tracks_of(pairs, num_kp):
    t = build_tracks(pairs, np.asarray(num_kp))
    return {
        frozenset(
            zip(t.camera[t.track == k].tolist(), t.keypoint[t.track == k].tolist(), strict=True)
        )
        for k in range(t.num_tracks)
    }, t.num_dropped_inconsistent


def test_consistent_additions_merge_extend_and_refuse():
    num_kp = [4, 4, 4, 4]
    pairs = [
        PairMatches(0, 1, np.array([0, 1]), np.array([0, 1])),  # A = {0:0, 1:0}, B = {0:1, 1:1}
        PairMatches(2, 3, np.array([0]), np.array([0])),  # C = {2:0, 3:0}
    ]
    more = [
        PairMatches(1, 2, np.array([0, 1, 2]), np.array([0, 0, 3])),
        # 1:0-2:0 merges A and C (cameras 0, 1 and 2, 3); 1:1-2:0 would join B to that
        # (camera 0 and 1 twice): refused; 1:2-2:3, two free keypoints: a new track.
        PairMatches(0, 3, np.array([0, 2]), np.array([0, 1])),
        # 0:0-3:0: already one track, left out; 0:2-3:1: new.
        PairMatches(3, 0, np.array([1]), np.array([3])),  # 3:1 has camera 0 already: refused
    ]
    kept = consistent_additions(pairs, more, num_kp)
    got = [(p.camera_a, p.camera_b, p.keypoints_a.tolist(), p.keypoints_b.tolist()) for p in kept]
    assert got == [(1, 2, [0, 2], [0, 3]), (0, 3, [2], [1])]
    tracks, dropped = _tracks_of(pairs + kept, num_kp)
    assert dropped == 0
    assert frozenset({(0, 0), (1, 0), (2, 0), (3, 0)}) in tracks
    assert frozenset({(0, 1), (1, 1)}) in tracks and len(tracks) == 4
    # Everything offered, unfiltered: the merged track and B become one contradictory track.
    _, dropped_all = _tracks_of(pairs + more, num_kp)
    assert dropped_all >= 1


def test_consistent_additions_leave_contradictory_tracks_alone():
    # 0:0 and 0:2 are one track of ``pairs`` (dropped by build_tracks): no addition touches it.
    pairs = [
        PairMatches(0, 1, np.array([0]), np.array([0])),
        PairMatches(1, 2, np.array([0]), np.array([0])),
        PairMatches(2, 0, np.array([0]), np.array([2])),
    ]
    more = [PairMatches(0, 3, np.array([0, 1]), np.array([0, 1]))]
    kept = consistent_additions(pairs, more, [3, 1, 1, 2])
    assert [(p.keypoints_a.tolist(), p.keypoints_b.tolist()) for p in kept] == [([1], [1])]
    assert consistent_additions(pairs, [], [3, 1, 1, 2]) == []
