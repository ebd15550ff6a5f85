"""Tests of the refinement's registration of cameras the SO(2) stage left out
(pipeline/stages/refine.py ``_resect_left_out`` and ``_refine_with_registered``) and of its
re-seating of cameras in a wrong basin (``_reseat``)."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.config import RefineConfig
from pipeline.geometry.rotation import rot_z_many
from pipeline.refine.network import RefineOptions, refine_component
from pipeline.refine.tracks import PairMatches, build_tracks
from pipeline.stages.refine import (
    _grow_largest,
    _refine_with_registered,
    _reseat,
    _resect_left_out,
)
from synth.bundle_scene import scene


class _Store:
    def __init__(self, matches):
        self.matches = matches

    def get_matches(self, key):
        return self.matches.get(key)


def _network(seed, left_out):
    problem, truth, K1 = scene(seed=seed, noise_px=0.3, n_side=3, n_points=600)
    N = len(truth.yaw_rad)
    K = np.repeat(K1[None], N, 0)
    # Keypoints: each camera's observations in order; matches: pairs seeing one point.
    kp_of = {}
    pts = []
    for i in range(N):
        s = np.flatnonzero(problem.obs_camera == i)
        pts.append(problem.obs_px[s])
        kp_of[i] = dict(zip(problem.obs_point[s].tolist(), range(len(s)), strict=True))
    matches, mk, pm = {}, {}, []
    for a in range(N):
        for b in range(a + 1, N):
            common = sorted(set(kp_of[a]) & set(kp_of[b]))
            if len(common) < 10:
                continue
            m = np.array([[kp_of[a][p], kp_of[b][p]] for p in common], np.int64)
            matches[f"{a}-{b}"] = m
            mk[(a, b)] = f"{a}-{b}"
            if left_out not in (a, b):
                pm.append(PairMatches(a, b, m[:, 0], m[:, 1]))
    num_kp = np.array([len(p) for p in pts])
    return problem, truth, K, pts, matches, mk, pm, num_kp


def _refined_without(seed, c):
    """The network of ``_network`` refined without camera ``c`` (the one left out)."""
    problem, truth, K, pts, matches, mk, pm, num_kp = _network(seed, c)
    members = np.arange(len(K)) != c
    r, _ = _refine_from_truth(problem, truth, K, pts, pm, num_kp, members)
    return problem, K, pts, matches, mk, pm, num_kp, members, r


def _refine_from_truth(problem, truth, K, pts, pm, num_kp, members):
    """``refine_component`` of the ``members`` from their true yaws (anchor camera 0)."""
    N = len(K)
    tracks = build_tracks(pm, num_kp)
    px = np.zeros((tracks.num_observations, 2))
    for i in range(N):
        s = tracks.camera == i
        px[s] = pts[i][tracks.keypoint[s]]
    yaw_true = truth.yaw_rad - truth.yaw_rad[0]
    r = refine_component(
        K, problem.G, np.zeros(N), np.full(N, np.nan), np.where(members, yaw_true, np.nan),
        members, 0, tracks.camera, tracks.track, tracks.keypoint, px, RefineOptions(),
    )  # fmt: skip
    return r, yaw_true


def test_a_left_out_camera_is_registered_with_its_true_yaw():
    c = 4  # the middle camera of the 3 x 3 grid: the SO(2) stage "left it out"
    problem, truth, K, pts, matches, mk, pm, num_kp = _network(5, c)
    N = len(K)
    G, yaw_true = problem.G, truth.yaw_rad - truth.yaw_rad[0]
    members = np.ones(N, bool)
    members[c] = False
    tracks = build_tracks(pm, num_kp)
    obs_px = np.concatenate([pts[i][tracks.keypoint[tracks.camera == i]] for i in range(N)])
    order = np.concatenate([np.flatnonzero(tracks.camera == i) for i in range(N)])
    px = np.zeros((tracks.num_observations, 2))
    px[order] = obs_px
    opts = RefineOptions(max_iterations=30)
    start = np.where(members, yaw_true, np.nan)
    r = refine_component(
        K, G, np.zeros(N), np.full(N, np.nan), start, members, 0,
        tracks.camera, tracks.track, tracks.keypoint, px, opts,
    )  # fmt: skip
    assert r.accepted, r.reason

    def upts(i):
        return pts[i]

    cand = ~members
    new_pm, res, notes = _resect_left_out(
        _Store(matches), mk, upts, num_kp, K, G, members, cand, r, opts
    )
    assert set(res) == {c} and not notes
    # The resected pose alone is in the truth's basin (0.3 px noise: hundredths of a deg).
    assert np.degrees(abs(np.angle(np.exp(1j * (res[c].yaw_rad - yaw_true[c]))))) < 0.1
    r2, members2 = _refine_with_registered(
        K, G, np.zeros(N), np.full(N, np.nan), members, 0, r, {c: res[c].yaw_rad},
        pm + new_pm, num_kp, upts, opts,
    )  # fmt: skip
    assert r2.accepted, r2.reason
    assert members2.all() and r2.yaw_refined[c]
    err = np.degrees(np.angle(np.exp(1j * (r2.yaw_rad - yaw_true))))
    assert np.abs(err).max() < 0.05, err
    assert r2.yaw_sigma_rad[c] > 0 and abs(err[c]) < 5 * np.degrees(r2.yaw_sigma_rad[c]) + 0.005


def test_a_camera_whose_matches_disagree_on_the_points_is_not_registered():
    c = 4
    problem, K, pts, matches, mk, pm, num_kp, members, r = _refined_without(6, c)
    # Its matches scrambled: keypoints paired with the wrong points, no pose agrees.
    rng = np.random.default_rng(0)
    bad = {k: np.column_stack([rng.permutation(m[:, 0]), m[:, 1]]) if "4" in k.split("-") else m
           for k, m in matches.items()}  # fmt: skip
    new_pm, res, notes = _resect_left_out(
        _Store(bad), mk, lambda i: pts[i], num_kp, K, problem.G, members, ~members, r,
        RefineOptions(),
    )  # fmt: skip
    assert not res and not new_pm
    assert len(notes) == 1 and "not registered" in notes[0][0] and notes[0][1] == c, notes


def test_a_camera_whose_matches_reach_no_point_is_skipped():
    # Its stored matches all go to a keypoint in no track of the component (they once
    # crashed the resection with an empty correspondence set).
    c = 4
    problem, K, pts, matches, mk, pm, num_kp, members, r = _refined_without(6, c)
    num_kp = num_kp + 1  # one more keypoint per camera, untracked
    off = {}
    for key, m in matches.items():
        a, b = map(int, key.split("-"))
        m = m.copy()
        if a == c:
            m[:, 1] = num_kp[b] - 1
        elif b == c:
            m[:, 0] = num_kp[a] - 1
        off[key] = m
    new_pm, res, notes = _resect_left_out(
        _Store(off), mk, lambda i: pts[i], num_kp, K, problem.G, members, ~members, r,
        RefineOptions(),
    )  # fmt: skip
    assert not res and not new_pm and not notes


def _two_components(seed, scramble_cross=False):
    """The 3 x 3 grid as two SO(2) components, rows 0-1 (anchor 0) and row 2 (anchor 6):
    no verified pair between them, but the store holds the matches across."""
    problem, truth, K, pts, matches, mk, _, num_kp = _network(seed, left_out=-1)
    N = len(K)
    comp = np.array([0] * 6 + [1] * 3)
    pm = [
        PairMatches(a, b, m[:, 0], m[:, 1])
        for (a, b), key in mk.items()
        if comp[a] == comp[b]
        for m in [matches[key]]
    ]
    if scramble_cross:
        rng = np.random.default_rng(1)
        matches = {
            k: np.column_stack([rng.permutation(m[:, 0]), m[:, 1]])
            if comp[int(k.split("-")[0])] != comp[int(k.split("-")[1])]
            else m
            for k, m in matches.items()
        }
    yaw_true = truth.yaw_rad - truth.yaw_rad[0]
    # Each component's yaws in its own frame: row 2 relative to camera 6.
    yaw_own = np.where(comp == 0, yaw_true, truth.yaw_rad - truth.yaw_rad[6])
    tracks = build_tracks([p for p in pm if comp[p.camera_a] == 0], num_kp)
    px = np.zeros((tracks.num_observations, 2))
    for i in range(N):
        s = tracks.camera == i
        px[s] = pts[i][tracks.keypoint[s]]
    members = comp == 0
    r = refine_component(
        K, problem.G, np.zeros(N), np.full(N, np.nan), np.where(members, yaw_true, np.nan),
        members, 0, tracks.camera, tracks.track, tracks.keypoint, px, RefineOptions(),
    )  # fmt: skip
    assert r.accepted, r.reason
    return problem, K, pts, matches, mk, pm, num_kp, comp, yaw_own, yaw_true, r


def _grow(seed, scramble_cross=False, **config):
    problem, K, pts, matches, mk, pm, num_kp, comp, yaw_own, yaw_true, r = _two_components(
        seed, scramble_cross
    )
    N = len(K)
    out = _grow_largest(
        _Store(matches), mk, lambda i: pts[i], num_kp, K, problem.G, np.zeros(N),
        np.full(N, np.nan), comp, np.ones(N, bool), 0, 0, r, yaw_own, pm, RefineOptions(),
        RefineConfig(**config), [f"cam_{i}" for i in range(N)], None,
    )  # fmt: skip
    return out, yaw_true


def test_a_second_component_is_merged_into_the_first_with_its_true_yaws():
    (r2, joined, merged, notes, _), yaw_true = _grow(5)
    assert merged == [1] and joined.tolist() == [False] * 6 + [True] * 3, notes
    assert any("merged component 1 (3 camera(s))" in n for n in notes), notes
    assert r2.accepted and r2.yaw_refined[6:].all()
    # Row 2 now in camera 0's frame: the offset of its own frame (yaw_true[6]) is gone.
    err = np.degrees(np.angle(np.exp(1j * (r2.yaw_rad - yaw_true))))
    assert np.abs(err).max() < 0.05, err
    assert np.all(np.abs(err[6:]) < 5 * np.degrees(r2.yaw_sigma_rad[6:]) + 0.005)


def test_a_component_whose_cross_matches_are_wrong_is_not_merged():
    (r2, joined, merged, notes, _), _ = _grow(5, scramble_cross=True)
    assert merged == [] and not joined.any()
    (_, joined, merged, _, _), _ = _grow(5, merge_components=False)
    assert merged == [] and not joined.any()


def test_guided_pairs_keep_the_stored_matches_that_agree_with_the_refined_poses():
    from pipeline.stages.refine import _guided_pairs

    problem, K, pts, matches, mk, pm, num_kp, comp, yaw_own, yaw_true, r = _two_components(5)
    members = comp == 0
    have = {(p.camera_a, p.camera_b) for p in pm if p.camera_a != 0}  # pairs of camera 0: none
    out = _guided_pairs(_Store(matches), mk, lambda i: pts[i], K, r, members, have, 2.0, 8)
    pairs = {(p.camera_a, p.camera_b) for p in out}
    assert pairs == {(a, b) for (a, b) in mk if a == 0 and members[b]}
    for p in out:  # every true match of the pair is kept (0.3 px noise)
        assert len(p.keypoints_a) == len(matches[mk[(p.camera_a, p.camera_b)]])
    # Scrambled matches disagree with the poses: none kept.
    rng = np.random.default_rng(2)
    bad = {k: np.column_stack([rng.permutation(m[:, 0]), m[:, 1]]) for k, m in matches.items()}
    assert _guided_pairs(_Store(bad), mk, lambda i: pts[i], K, r, members, have, 2.0, 8) == []


def test_guided_pairs_check_with_the_focal_lengths_the_refinement_kept():
    # The given focal lengths 10 % short, the refinement's kept scale restoring them: the
    # epipolar check must use the scaled intrinsics (a 10 % focal error at these views'
    # parallax moves the epipolar lines by more than the 2 px threshold).
    from pipeline.refine.network import FocalScaleEstimate
    from pipeline.stages.refine import _guided_pairs

    problem, K, pts, matches, mk, pm, num_kp, comp, yaw_own, yaw_true, r = _two_components(5)
    members = comp == 0
    have = {(p.camera_a, p.camera_b) for p in pm if p.camera_a != 0}
    K_given = np.array(K, float, copy=True)
    K_given[:, 0, 0] /= 1.1
    K_given[:, 1, 1] /= 1.1
    args = (_Store(matches), mk, lambda i: pts[i])
    expected = {(a, b) for (a, b) in mk if a == 0 and members[b]}
    assert {
        (p.camera_a, p.camera_b) for p in _guided_pairs(*args, K, r, members, have, 2.0, 8)
    } == expected
    kept = FocalScaleEstimate(
        scale=1.1, cost_given=1.0, cost=0.5, iterations=3, at_bound=False, kept=True
    )
    scaled = _guided_pairs(
        *args, K_given, dataclasses.replace(r, focal=kept), members, have, 2.0, 8
    )
    assert {(p.camera_a, p.camera_b) for p in scaled} == expected
    for p in scaled:
        assert len(p.keypoints_a) == len(matches[mk[(p.camera_a, p.camera_b)]])
    # Not kept: the given (wrong) focal lengths are used, and most true matches fail.
    unkept = dataclasses.replace(kept, kept=False)
    lost = _guided_pairs(
        *args, K_given, dataclasses.replace(r, focal=unkept), members, have, 2.0, 8
    )
    assert sum(len(p.keypoints_a) for p in lost) < 0.6 * sum(len(p.keypoints_a) for p in scaled)


def test_a_resected_camera_too_weakly_observed_to_adjust_is_not_registered():
    # Camera 4 resects (its matches are right), but with refine.min_camera_observations
    # above its observations its yaw could not be adjusted: held at the resected yaw it
    # would bend the others, so it stays out, with the reason.
    c = 4
    problem, K, pts, matches, mk, pm, num_kp, members, r = _refined_without(5, c)
    N = len(K)
    n_c = int(np.sum(np.concatenate([m for k, m in matches.items() if str(c) in k.split("-")])
                     [:, 0] >= 0))  # fmt: skip
    opts = RefineOptions(min_camera_observations=n_c + 1)
    comp = np.where(members, 0, 1)
    estimated = members.copy()
    r2, joined, merged, notes, _ = _grow_largest(
        _Store(matches), mk, lambda i: pts[i], num_kp, K, problem.G, np.zeros(N),
        np.full(N, np.nan), comp, estimated, 0, 0, r, np.where(members, r.yaw_rad, 0.0), pm,
        opts, RefineConfig(), [f"cam_{i}" for i in range(N)], None,
    )  # fmt: skip
    assert not joined.any() and merged == []
    assert any("cam_4" in n and "after the adjustment" in n for n in notes), notes


def _reseat_grid(r, seed=5, matches=None):
    problem, truth, K, pts, stored, mk, pm, num_kp = _network(seed, left_out=-1)
    matches = stored if matches is None else matches
    N = len(K)
    return _reseat(
        _Store(matches), mk, lambda i: pts[i], num_kp, K, problem.G, np.zeros(N),
        np.full(N, np.nan), np.ones(N, bool), 0, r, pm, RefineOptions(), RefineConfig(),
        [f"cam_{i}" for i in range(N)], None,
    )  # fmt: skip


def _refined_grid(seed=5):
    """The whole 3 x 3 grid of ``_network`` refined from the true yaws."""
    problem, truth, K, pts, matches, mk, pm, num_kp = _network(seed, left_out=-1)
    r, yaw_true = _refine_from_truth(problem, truth, K, pts, pm, num_kp, np.ones(len(K), bool))
    assert r.accepted, r.reason
    return r, yaw_true, matches


def test_a_camera_in_a_wrong_basin_is_moved_to_its_resected_yaw():
    r, yaw_true, _ = _refined_grid()
    N = len(yaw_true)
    # A right solution: nobody moves, nothing said.
    same, notes, contradicted = _reseat_grid(r)
    assert same is r and notes == [] and contradicted == {}
    # Camera 4's yaw 8 deg off with a tight sigma, as a wrong basin leaves it: its
    # resection against the points the others place finds it, and the refinement from
    # there is kept.
    turn = np.where(np.arange(N) == 4, 0.14, 0.0)
    bad = dataclasses.replace(
        r,
        yaw_rad=r.yaw_rad + turn,
        world_from_cam=np.einsum("nij,njk->nik", rot_z_many(turn), r.world_from_cam),
    )
    r2, notes, _ = _reseat_grid(bad)
    assert r2 is not bad and len(notes) == 1, notes
    assert "wrong basin moved: cam_4 (-8.0" in notes[0], notes
    err = np.degrees(np.angle(np.exp(1j * (r2.yaw_rad - yaw_true))))
    assert np.abs(err).max() < 0.05, err


def test_a_camera_whose_matches_to_the_others_points_fit_no_yaw_is_kept_with_a_note():
    # Camera 4's tracks are right (its refined pose too), but the stored matches that tie
    # its keypoints to the points the others place are scrambled: no yaw near its own
    # explains them, nor any other. Matches that agree with nothing are no evidence
    # against the yaw (configs/grid_10x10.yaml matched all-pairs: edge cameras 0.005-0.12
    # deg off were rejected so): it stays, and the note says why.
    r, _, matches = _refined_grid()
    rng = np.random.default_rng(3)
    bad = {k: np.column_stack([rng.permutation(m[:, 0]), m[:, 1]]) if "4" in k.split("-") else m
           for k, m in matches.items()}  # fmt: skip
    same, notes, contradicted = _reseat_grid(r, matches=bad)
    assert same is r and contradicted == {}
    assert len(notes) == 1 and notes[0].startswith("cam_4: its ") and "kept" in notes[0], notes
    assert "nor with one pose anywhere" in notes[0], notes


def test_a_camera_its_matches_place_elsewhere_is_contradicted():
    # Camera 4's refined yaw 40 deg off (outside the 15 deg the check searches), its
    # matches right: no yaw near its own explains them, and the full circle finds where
    # they do put it, the true yaw. Returned with its correspondences and that pose.
    r, yaw_true, _ = _refined_grid()
    N = len(yaw_true)
    turn = np.where(np.arange(N) == 4, np.radians(40.0), 0.0)
    bad = dataclasses.replace(
        r,
        yaw_rad=r.yaw_rad + turn,
        world_from_cam=np.einsum("nij,njk->nik", rot_z_many(turn), r.world_from_cam),
    )
    same, notes, contradicted = _reseat_grid(bad)
    assert same is bad and notes == [], notes
    assert list(contradicted) == [4], contradicted
    n, rz, why = contradicted[4]
    assert why == "elsewhere" and n >= 40 and rz.num_inliers >= 20
    err = np.degrees(np.angle(np.exp(1j * (rz.yaw_rad - yaw_true[4]))))
    assert abs(err) < 0.1, err


@pytest.mark.parametrize(
    ("off_deg", "runner_up", "dchi2", "why"),
    [
        (40.0, 10, 100.0, "elsewhere"),  # placed outside the window
        (1.3, 61, -7.5, "ambiguous"),  # another yaw alike, with as many agreeing
        (1.3, 5, -7.5, None),  # the other yaw has too few agreeing to count
        (0.1, 30, 80.0, None),  # unambiguous, inside: the check's samples missed it
        (8.79, 25, 60.3, "inside"),  # unambiguous, inside, 17 sigma off: _move_block tries it
    ],
)
def test_the_full_circle_decides_a_refused_camera(monkeypatch, off_deg, runner_up, dchi2, why):
    import pipeline.stages.refine as stage
    from pipeline.refine.resection import Resection

    N = 3
    r = SimpleNamespace(yaw_rad=np.zeros(N), yaw_sigma_rad=np.full(N, np.radians(0.5)))
    rz = Resection(np.radians(off_deg), np.zeros(3), np.ones(70, bool), 70, runner_up, dchi2)
    monkeypatch.setattr(stage, "_resect_left_out", lambda *a, **k: ([], {2: rz}, []))
    confirmed, notes = stage._confirm_contradicted(
        None, {}, None, None, None, None, np.ones(N, bool), r, RefineOptions(), RefineConfig(),
        ["a", "b", "c"], {2: 120},
    )  # fmt: skip
    if why is None:
        assert confirmed == {} and len(notes) == 1 and notes[0].endswith("kept"), notes
    else:
        assert notes == [] and confirmed == {2: (120, rz, why)}


_R = (0.0, 0.960, 8378)  # the refined solution: cam c's yaw (deg), rms (px), observations


@pytest.mark.parametrize(
    ("fits", "settled", "which", "ends"),
    [
        # (yaw of c, rms, observations) from its own yaw, from the best's, the runner-up's
        (((0.5, 0.957, 8380), (0.6, 0.955, 8379), (-9.0, 0.961, 8359)), True, 2,
         "the solution from the best kept"),
        (((0.5, 0.970, 8380), (0.6, 0.970, 8379), (-9.0, 0.990, 8359)), True, 0,
         "its refined solution kept"),
        (((-8.0, 0.962, 8370), (-8.5, 0.961, 8372), (-9.0, 0.950, 8380)), True, 3,
         "the solution from the runner-up kept"),  # a camera the adjustment moves
        (((0.5, 0.9601, 8378), (0.6, 0.9600, 8378), (-9.0, 0.9610, 8378)), False, 0,
         "to another basin, not settled"),  # dchi2 about 17
        (((0.5, 0.957, 8380), (0.6, 0.955, 8379), (1.0, 0.961, 8359)), False, 0,
         "one basin, not settled"),
        (((0.5, 0.957, 8380), None, None), False, 0, "was rejected, not settled"),
    ],
)  # fmt: skip
def test_the_whole_adjustment_settles_an_ambiguous_camera(monkeypatch, fits, settled, which, ends):
    """Three refinements (from the camera's own yaw, the best pose's, the runner-up's) and
    the refined solution; the truncated costs (a dropped observation costs
    max_reprojection_px^2) decide across basins by AMBIGUITY_DCHI2."""
    import pipeline.stages.refine as stage
    from pipeline.refine.resection import Resection

    N = 3

    def sol(fit):
        if fit is None:
            return SimpleNamespace(accepted=False, yaw_rad=np.zeros(N))
        y, rms, n = fit
        return SimpleNamespace(
            accepted=True, yaw_rad=np.array([0.0, 0.0, np.radians(y)]), rms_refined_px=rms,
            num_observations=np.array([n - 200, 100, 100]),
        )  # fmt: skip

    r = sol(_R)
    sols = [sol(f) for f in fits]
    y1, y2 = np.radians(0.6), np.radians(-9.0)
    order = [0.0, y1, y2]  # from its yaw, the best's, the runner-up's
    starts = []

    def refine_with_registered(*args, **kwargs):
        # Called from threads, in any order: the solution is the start's.
        (y,) = args[7].values()
        starts.append(dict(args[7]))
        return sols[order.index(y)], None

    monkeypatch.setattr(stage, "_refine_with_registered", refine_with_registered)
    monkeypatch.setattr(stage, "_kept_self_calibration", lambda opts, r, gsig: opts)
    rz = Resection(y1, np.zeros(3), np.ones(82, bool), 82, 67, 4.9, y2)
    out, ok, note = stage._settle_ambiguous(
        None, None, None, None, np.ones(N, bool), 0, r, [], None, None, RefineOptions(),
        RefineConfig(), None, ["a", "b", "c"], 2, rz,
    )  # fmt: skip
    assert ok is settled and note.endswith(ends), note
    assert out is ([r, *sols][which] if settled else r)
    # From its yaw, the best's and the runner-up's, each once.
    assert sorted(starts, key=lambda d: order.index(d[2])) == [{2: 0.0}, {2: y1}, {2: y2}]


def test_a_resection_names_its_runner_up_yaw():
    # Two clusters of correspondences 30 deg apart: the best and the runner-up poses.
    rng = np.random.default_rng(3)
    from pipeline.geometry.rotation import rot_z_many
    from pipeline.refine.resection import resect_known_gravity

    X = rng.uniform(-1, 1, (60, 3)) + [6.0, 0.0, 0.0]
    L = np.einsum("ji,nj->ni", rot_z_many(np.array(0.2)), X)
    L[40:] = np.einsum("ji,nj->ni", rot_z_many(np.array(0.2 + np.radians(30))), X[40:])
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    rz = resect_known_gravity(L, X, threshold_rad=1e-3, min_inliers=10, ambiguity_dchi2=-np.inf)
    assert abs(rz.yaw_rad - 0.2) < 1e-6
    assert rz.runner_up >= 2 and np.isfinite(rz.runner_up_yaw_rad)
    assert abs(np.degrees(rz.runner_up_yaw_rad - rz.yaw_rad)) >= 10.0


def test_the_cameras_tied_through_one_pair_alone_are_its_bridged_side():
    import pipeline.stages.refine as stage

    one = np.arange(3)
    # 0 - 1 - 2, and the triangle 2 - 3 - 4; pair (0, 4) matched but without inliers, and
    # camera 5 outside the component.
    pairs = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 2), (1, 5)]
    pm = [PairMatches(a, b, one, one) for a, b in pairs] + [PairMatches(0, 4, one[:0], one[:0])]
    members = np.array([True] * 5 + [False])
    assert stage._bridged_side(pm, members, 0, 2) == {2, 3, 4}
    assert stage._bridged_side(pm, members, 0, 1) == {1, 2, 3, 4}
    assert stage._bridged_side(pm, members, 0, 3) == {3}  # no bridge at 3
    assert stage._bridged_side(pm, members, 4, 2) == {2}  # the anchor's side is never moved


@pytest.mark.parametrize(
    ("fit", "moved", "ends"),
    [
        ((0.7006, 379), True, "moved"),  # the low-texture ring at seed 3: dchi2 707
        ((0.8480, 362), False, "kept"),  # about as good: dchi2 3
        (None, False, "kept"),  # the refinement from there rejected
    ],
)
def test_a_camera_and_the_cameras_tied_through_it_are_turned_together(monkeypatch, fit, moved, ends):
    """``_move_block``: the component refined again with the camera and its bridged side
    started turned by its resection's offset; kept by the truncated costs."""
    import pipeline.stages.refine as stage
    from pipeline.refine.resection import Resection

    N = 5
    one = np.arange(3)
    pm = [PairMatches(a, b, one, one) for a, b in [(0, 1), (1, 2), (0, 2), (2, 3), (3, 4)]]

    def sol(f, yaw):
        if f is None:
            return SimpleNamespace(accepted=False, reason="diverged", yaw_rad=yaw)
        rms, n = f
        return SimpleNamespace(
            accepted=True, yaw_rad=yaw, rms_refined_px=rms,
            num_observations=np.array([n - 4 * 50, 50, 50, 50, 50]),
        )  # fmt: skip

    r = sol((0.8491, 362), np.radians([0.0, 10.0, 20.0, 30.0, 40.0]))
    starts = []

    def refine_with_registered(*args, **kwargs):
        starts.append(dict(args[7]))
        return sol(fit, np.radians([0.0, 10.0, 20.0, 38.8, 48.8])), None

    monkeypatch.setattr(stage, "_refine_with_registered", refine_with_registered)
    monkeypatch.setattr(stage, "_kept_self_calibration", lambda opts, r, gsig: opts)
    rz = Resection(np.radians(38.79), np.zeros(3), np.ones(27, bool), 27, 25, 60.3, np.nan)
    out, block, note = stage._move_block(
        None, None, None, None, np.ones(N, bool), 0, r, pm, None, None, RefineOptions(),
        RefineConfig(), None, [f"c{i}" for i in range(N)], 3, rz,
    )  # fmt: skip
    assert block == {3, 4}
    # Camera 3 and the camera beyond it started turned by the same 8.79 deg.
    (start,) = starts
    assert sorted(start) == [3, 4]
    assert np.degrees(start[3] - r.yaw_rad[3]) == pytest.approx(8.79)
    assert np.degrees(start[4] - r.yaw_rad[4]) == pytest.approx(8.79)
    assert note.endswith(ends), note
    assert (out is not r) == moved
