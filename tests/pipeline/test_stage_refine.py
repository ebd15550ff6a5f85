"""The refine stage (pipeline/stages/refine.py): what it hands the refinement."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import pipeline.stages.refine as stage_refine
from pipeline.config import load_config
from pipeline.frontend.store import Store
from pipeline.geometry.angles import wrap
from pipeline.io.work_files import load_work_file
from pipeline.stages.common import load_features
from pipeline.stages.run import run_stage
from pipeline.stages.workdir import STAGES, WorkDir
from tests.pipeline.frontend_data import make_room_dataset


def _room_before_refine(d, yaws_deg, overrides=()):
    """A room dataset in ``d`` run through the stages before refine."""
    make_room_dataset(d / "room", yaws_deg=yaws_deg)
    wd = WorkDir(d / "out")
    wd.root.mkdir()
    wd.save_json(
        "inputs",
        {
            "dataset_dir": str(d / "room"),
            "cameras": str(d / "room" / "cameras.yaml"),
            "ground_truth": None,
            "num_cameras": len(yaws_deg),
            "camnet_version": "test",
        },
    )
    cfg = load_config(overrides=list(overrides))
    for stage in STAGES[: STAGES.index("refine")]:
        run_stage(wd, stage, cfg)
    return wd


@pytest.fixture(scope="module")
def front_end(tmp_path_factory):
    """A room dataset run through the stages before refine (about 2 s)."""
    return _room_before_refine(tmp_path_factory.mktemp("room"), [0, 25, 50, 75, 100])


def _refine_inputs(wd, monkeypatch, overrides):
    """The arguments of each ``refine_component`` call of one refine stage run."""
    calls = []
    orig = stage_refine.refine_component

    def spy(*args):
        calls.append(args)
        return orig(*args)

    monkeypatch.setattr(stage_refine, "refine_component", spy)
    (wd.root / "refine.json").unlink(missing_ok=True)
    run_stage(wd, "refine", load_config(overrides=overrides))
    assert calls
    return calls


def test_observation_sigma_is_the_tracks_keypoint_size_to_the_power(front_end, monkeypatch):
    wd = front_end
    over = ["refine.observation_sigma=scale", "refine.observation_sigma_power=0.5"]
    args = _refine_inputs(wd, monkeypatch, over)[0]
    obs_camera, obs_keypoint, obs_sigma = args[7], args[9], args[13]
    with Store(wd.store_path) as s:
        feats = load_features(load_work_file(wd, "features"), s)
    size = np.array([feats[c].sizes_px[k] for c, k in zip(obs_camera, obs_keypoint, strict=True)])
    assert np.all(size > 0) and len(np.unique(size)) > 10
    np.testing.assert_array_equal(obs_sigma, size**0.5)
    refined = wd.load_json("refine")["components"][0]
    assert refined["accepted"], refined["reason"]
    assert any("weighted by their sigma factors" in n for n in refined["notes"])


def test_uniform_passes_no_sigma(front_end, monkeypatch):
    args = _refine_inputs(front_end, monkeypatch, ["refine.observation_sigma=uniform"])[0]
    assert args[13] is None
    notes = front_end.load_json("refine")["components"][0]["notes"]
    assert not any("sigma factors" in n for n in notes)


def test_a_merged_camera_reports_the_refined_sigma_or_none():
    # Two SO(2) components (c0-c1-c2 and c3-c4); the refinement merged the second into the
    # first and adjusted c3 there, not c4: c3 reports its refined sigma, c4 none (its
    # two-step sigma is relative to c3, the anchor of the component it came from).
    from pipeline.config import CamnetConfig
    from pipeline.graph.measurement_graph import MeasurementGraph
    from pipeline.io.result_builder import build_result
    from pipeline.so2.estimate import estimate_network
    from pipeline.stages.records import RefinedCamera, RefineOutput, RefineTracks

    ids = ("c0", "c1", "c2", "c3", "c4", "c5")
    # Each component a triangle, so its two-step sigmas are finite.
    s, t = np.array([0, 1, 0, 3, 4, 3], np.int32), np.array([1, 2, 2, 4, 5, 5], np.int32)
    eta = np.array([0.1, 0.2, 0.31, 0.3, 0.2, 0.51])
    g = MeasurementGraph(ids, s, t, eta, np.ones(6))
    config = CamnetConfig()
    est = estimate_network(g, config.so2)
    assert est.num_components == 2
    res0 = build_result(g, est, config)
    assert {c.id: c for c in res0.cameras}["c4"].yaw_sigma_deg > 0

    def cam(i, refined, sigma, moved):
        return RefinedCamera(
            id=ids[i], yaw_two_step_rad=float(est.yaw_rad[i]), yaw_rad=0.1 * i,
            yaw_sigma_rad=sigma, yaw_refined=refined, position_m=None, num_observations=30,
            registered_component=0 if moved else None,
        )  # fmt: skip

    ref = RefineOutput(
        method="ba",
        positions_metric=False,
        cameras=(cam(0, False, 0.0, False), cam(1, True, 1e-3, False), cam(2, True, 2e-3, False),
                 cam(3, True, 3e-3, True), cam(4, False, None, True),
                 cam(5, True, 4e-3, True)),  # fmt: skip
        components=(),
        tracks=RefineTracks(0, 0, 0, 0),
        colmap=None,
        key="k",
    )
    res = build_result(g, est, config, refinement=ref)
    by = {c.id: c for c in res.cameras}
    assert by["c3"].component == 0 and by["c4"].component == 0
    assert by["c3"].yaw_sigma_deg == pytest.approx(np.degrees(3e-3))
    assert by["c4"].yaw_sigma_deg is None and by["c4"].status == "estimated"


def test_a_camera_the_refinement_rejected_is_reported_rejected_with_its_reason():
    # c3 was also registered into component 0 before it was rejected: rejected wins (it
    # once came out "estimated" with no yaw, and the result's truth RMS NaN).
    from pipeline.config import CamnetConfig
    from pipeline.graph.measurement_graph import MeasurementGraph
    from pipeline.io.result_builder import build_result
    from pipeline.so2.estimate import estimate_network
    from pipeline.stages.records import RefinedCamera, RefineOutput, RefineTracks

    ids = ("c0", "c1", "c2", "c3")
    s, t = np.array([0, 1, 0, 2], np.int32), np.array([1, 2, 2, 3], np.int32)
    g = MeasurementGraph(ids, s, t, np.array([0.1, 0.2, 0.3, 0.4]), np.ones(4))
    config = CamnetConfig()
    est = estimate_network(g, config.so2)
    why = "rejected by the refinement: its yaw is not supported by the images"
    cams = tuple(
        RefinedCamera(
            id=ids[i], yaw_two_step_rad=float(est.yaw_rad[i]),
            yaw_rad=None if i == 3 else float(est.yaw_rad[i]),
            yaw_sigma_rad=None if i == 3 else 1e-3, yaw_refined=i in (1, 2),
            position_m=None, num_observations=30, reason=why if i == 3 else "",
            rejected=i == 3, registered_component=0 if i == 3 else None,
        )
        for i in range(4)
    )  # fmt: skip
    ref = RefineOutput("ba", False, cams, (), RefineTracks(0, 0, 0, 0), None, "k")
    truth = {i: float(-y) for i, y in zip(ids, est.yaw_rad, strict=True)}
    res = build_result(g, est, config, refinement=ref, truth_rad_by_id=truth)
    by = {c.id: c for c in res.cameras}
    assert by["c3"].status == "rejected" and by["c3"].reason == why
    assert by["c3"].yaw_rad is None and by["c3"].yaw_sigma_deg is None
    assert [by[i].status for i in ids[:3]] == ["estimated"] * 3
    assert res.metrics.num_compared == 3  # errors over the estimated cameras only


def test_edge_floor_of_a_component_against_its_refined_yaws():
    # Ten cameras, every pair an edge; the edges' errors 0.05 deg, stated 0.01: the floor
    # is what the stated sigma misses, from the edges between refined cameras only.
    import types

    from pipeline.stages.records import KeptEdge

    rng = np.random.default_rng(4)
    n = 10
    yaw = rng.uniform(-1, 1, n)
    kept = []
    for a in range(n):
        for b in range(a + 1, n):
            eta = yaw[a] - yaw[b] + np.radians(rng.normal(0.0, 0.05))
            kept.append(KeptEdge(f"c{a}", f"c{b}", a, b, float(eta), np.radians(0.01),
                                 50, 0.5, 100, 0.0, 1.0, True))  # fmt: skip
    refined = np.ones(n, bool)
    refined[0] = False  # the anchor
    refined[9] = False  # not adjusted: its edges are not used
    r = types.SimpleNamespace(
        yaw_rad=yaw, yaw_sigma_rad=np.full(n, np.radians(1e-4)), yaw_refined=refined
    )
    floor, used = stage_refine._edge_floor(kept, r, np.ones(n, bool), 0)
    assert used == 36  # the pairs among cameras 0-8
    assert 0.035 < np.degrees(floor) < 0.065
    # Errors as stated: no floor.
    ok = [dataclasses.replace(k, eta_rad=float(yaw[k.a] - yaw[k.b])) for k in kept]
    assert stage_refine._edge_floor(ok, r, np.ones(n, bool), 0)[0] == 0.0


@pytest.fixture(scope="module")
def retrieval_front_end(tmp_path_factory):
    """Eight room cameras whose pairs come from top-2 retrieval (most pairs unmatched)."""
    over = [
        "matching.all_pairs_max_cameras=0",
        "matching.retrieval_top_k=2",
        "matching.expansion_rounds=0",
    ]
    yaws = [0, 12, 24, 36, 48, 60, 72, 84]
    return _room_before_refine(tmp_path_factory.mktemp("room8"), yaws, over), over


def test_covisible_pairs_are_matched_and_join_the_tracks(retrieval_front_end, monkeypatch):
    wd, over = retrieval_front_end
    matched = {(p["a"], p["b"]) for p in wd.load_json("pairs")["pairs"]}
    assert len(matched) < 28  # of the 8 cameras' 28 pairs
    calls = _refine_inputs(wd, monkeypatch, [*over, "refine.covisible_min_fraction=0"])
    out = wd.load_json("refine")
    notes = [n for n in out["components"][0]["notes"] if n.startswith("covisible pairs")]
    assert len(notes) == 1 and notes[0].endswith("the component refined again with them")
    # The last adjustment has observations of pairs no earlier stage matched.
    first, last = calls[0], calls[-1]
    assert len(last[7]) > len(first[7])
    cams_of_track = {}
    for c, t in zip(last[7], last[8], strict=True):
        cams_of_track.setdefault(int(t), set()).add(int(c))
    linked = {(a, b) for cs in cams_of_track.values() for a in cs for b in cs if a < b}
    assert linked - matched
    n_on = len(calls)
    true = np.radians([0, 12, 24, 36, 48, 60, 72, 84])
    err_on = np.degrees(wrap(np.array([c["yaw_rad"] for c in out["cameras"]]) - true))
    # Off: no such pass, one adjustment fewer, and the yaws no closer to the truth.
    calls_off = _refine_inputs(wd, monkeypatch, [*over, "refine.covisible_pairs=false"])
    off = wd.load_json("refine")
    assert not any(n.startswith("covisible pairs") for n in off["components"][0]["notes"])
    assert len(calls_off) == n_on - 1
    err_off = np.degrees(wrap(np.array([c["yaw_rad"] for c in off["cameras"]]) - true))
    assert np.sqrt(np.mean(err_on**2)) <= np.sqrt(np.mean(err_off**2)) + 0.005


def test_covisible_candidates_are_the_pairs_without_verified_inliers_that_share_points():
    # Four cameras; every point seen by cameras 0-3 except camera 3 sees only half of them.
    # Pair (0, 1) gave inliers; (0, 2) was matched but dropped upstream (no inliers left);
    # (1, 2) was never matched; camera 3 shares 10 points with each, under the 15 asked,
    # and (2, 3) was matched but dropped: the pairs across a cut in the tracks, where every
    # edge across was dropped (configs/object_ring_48.yaml at seed 3), share no point.
    import types

    from pipeline.refine.tracks import PairMatches

    n_pts = 20
    cam = np.concatenate([np.full(n_pts, c) for c in range(3)] + [np.full(10, 3)])
    pt = np.concatenate([np.arange(n_pts)] * 3 + [np.arange(10)])
    r = types.SimpleNamespace(
        obs_camera=cam, obs_point=pt, points_m=np.zeros((n_pts, 3)), position_m=np.zeros((4, 3))
    )
    some = np.arange(5)
    pm = [PairMatches(1, 0, some, some), PairMatches(0, 2, some[:0], some[:0])]
    members = np.ones(4, bool)
    assert stage_refine._covisible_candidates(r, members, set(), pm, 4, 15) == [(0, 2), (1, 2)]
    assert stage_refine._covisible_candidates(r, members, set(), pm, 4, 10) == [
        (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)
    ]  # fmt: skip
    # A pair the matching stage matched comes back whatever it shares: (2, 3) shares 10.
    # (0, 1) has inliers already.
    matched = [(0, 1), (0, 2), (2, 3)]
    assert stage_refine._covisible_candidates(r, members, set(), pm, 4, 15, matched) == [
        (0, 2), (1, 2), (2, 3)
    ]  # fmt: skip
    # A rejected camera, a camera outside the component and one not placed take no part.
    assert stage_refine._covisible_candidates(r, members, {2}, pm, 4, 10) == [(0, 3), (1, 3)]
    members[3] = False
    assert stage_refine._covisible_candidates(r, members, set(), pm, 4, 10, matched) == [
        (0, 2), (1, 2)
    ]  # fmt: skip
    r.position_m[2] = np.nan
    assert stage_refine._covisible_candidates(r, members, set(), pm, 4, 10, matched) == []


def test_a_dropped_pair_comes_back_only_with_as_many_matches_as_verify_asks():
    # Two cameras 1 m apart, looking along +z; n true matches and as many wrong ones.
    from pipeline.config import RefineConfig

    rng = np.random.default_rng(7)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    R = np.stack([np.eye(3), np.eye(3)])  # world from camera
    C = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    config = RefineConfig()

    def pair(n):
        X = rng.uniform([-2, -2, 5], [2, 2, 9], (n, 3))
        x = [(X - c) @ K.T for c in C]
        pts = [np.vstack([xi[:, :2] / xi[:, 2:], rng.uniform(0, 480, (n, 2))]) for xi in x]
        m = np.column_stack([np.arange(2 * n), np.r_[np.arange(n), n + rng.permutation(n)]])
        return pts, m

    need = config.covisible_dropped_min_matches
    for n, dropped, kept in [(need - 5, False, True), (need - 5, True, False), (need, True, True)]:
        pts, m = pair(n)
        out = stage_refine._covisible_matches(
            m, 0, 1, dropped, R, C, np.stack([K, K]), pts.__getitem__, config
        )
        assert (out is not None) == kept, (n, dropped)
        if kept:  # the true matches, and at most a few wrong ones near an epipolar line
            assert n <= len(out.keypoints_a) <= n + 3
            assert np.all(out.keypoints_a[:n] == np.arange(n))


def test_keypoint_adjustment_moves_the_tracks_observations_and_says_so(front_end, monkeypatch):
    wd = front_end
    with Store(wd.store_path) as s:
        feats = load_features(load_work_file(wd, "features"), s)
    moves = {}
    for on in (False, True):
        args = _refine_inputs(wd, monkeypatch, [f"refine.keypoint_adjustment={str(on).lower()}"])
        obs_camera, obs_keypoint, obs_px = args[0][7], args[0][9], args[0][10]
        pairs = zip(obs_camera, obs_keypoint, strict=True)
        kp = np.array([feats[c].keypoints_px[k] for c, k in pairs])
        moves[on] = np.linalg.norm(obs_px - kp, axis=1)  # the room has no distortion
        tracks = wd.load_json("refine")["tracks"]
        if on:
            assert tracks["num_matches_aligned"] > 0.5 * tracks["num_inlier_matches"]
            assert 0.0 < tracks["keypoint_median_move_px"] < 1.0
        else:
            assert tracks["num_matches_aligned"] is None
            assert tracks["keypoint_median_move_px"] is None
    assert np.all(moves[False] < 1e-9)
    assert np.mean(moves[True] > 1e-3) > 0.3 and np.all(moves[True] <= 2.0 + 1e-9)
    assert wd.load_json("refine")["components"][0]["accepted"]


def test_focal_share_raises_the_sigmas_and_leaves_the_yaws(tmp_path):
    import yaml

    # The room states its focal lengths exact (0 %): with 1 % stated they get a share.
    make_room_dataset(tmp_path / "room", yaws_deg=[0, 25, 50, 75, 100])
    f = tmp_path / "room" / "cameras.yaml"
    data = yaml.safe_load(f.read_text())
    for c in data["cameras"]:
        c["focal_sigma_percent"] = 1.0
    f.write_text(yaml.safe_dump(data))
    wd = WorkDir(tmp_path / "out")
    wd.root.mkdir()
    wd.save_json(
        "inputs",
        {"dataset_dir": str(tmp_path / "room"), "cameras": str(f), "ground_truth": None,
         "num_cameras": 5, "camnet_version": "test"},
    )  # fmt: skip
    out = {}
    for on in (False, True):
        cfg = load_config(overrides=[f"refine.focal_share={str(on).lower()}"])
        for stage in STAGES[: STAGES.index("refine") + 1]:
            run_stage(wd, stage, cfg)
        out[on] = wd.load_json("refine")
    cams = [{c["id"]: c for c in out[on]["cameras"]} for on in (False, True)]
    refined = [k for k, c in cams[0].items() if c["yaw_refined"] and c["yaw_sigma_rad"]]
    assert len(refined) >= 3
    for k in refined:
        assert cams[1][k]["yaw_rad"] == cams[0][k]["yaw_rad"]
        assert cams[1][k]["yaw_sigma_rad"] > 1.05 * cams[0][k]["yaw_sigma_rad"]
    notes = out[True]["components"][0]["notes"]
    assert any("focal lengths' share" in n for n in notes)
    assert not any("focal lengths' share" in n for n in out[False]["components"][0]["notes"])
