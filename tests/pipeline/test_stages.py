"""Stage order, per-stage reports, resumption and bad input (pipeline/stages/)."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil

import cv2
import numpy as np
import pytest
import yaml

from pipeline.config import CamnetConfig, ReportConfig
from pipeline.errors import DegenerateInputError, InputError
from pipeline.geometry.angles import wrap
from pipeline.io.measurements import read_measurements
from pipeline.io.schema import validate
from pipeline.stages.run import run_calibrate
from pipeline.stages.workdir import STAGES
from pipeline.two_view.cheirality import cheirality_ratio
from tests.pipeline.frontend_data import ROOM_YAWS_DEG, calibrated_room, make_room_dataset

#: Plots cost about a second per run; only test_full_run_on_the_room checks them.
NO_PLOTS = CamnetConfig(report=ReportConfig(plots=False))


@pytest.mark.slow  # calibrates the room dataset (~8 s, shared in a process)
def test_full_run_on_the_room():
    dataset, run = calibrated_room()
    wd, res = run.workdir, run.result
    validate(res, "result", "result.json")
    assert [c["status"] for c in res["cameras"]] == ["estimated"] * 6
    m = res["metrics"]
    assert m["num_compared"] == 6
    # Two-sided: a real, small error (the room renders are 320 x 240 px, f = 240 px).
    assert 0.005 < m["yaw_rms_aligned_deg"] < 0.3
    assert m["yaw_max_aligned_deg"] < 0.5
    # Yaws follow CONVENTIONS.md: anchored at cam_00, yaw_deg = degrees(yaw_rad).
    for c, true in zip(res["cameras"], ROOM_YAWS_DEG, strict=True):
        assert c["yaw_deg"] == pytest.approx(np.degrees(c["yaw_rad"]))
        assert abs(wrap(np.radians(c["yaw_deg"] - true))) < np.radians(0.5)
    # Every edge is oriented (s, t) = (v, u) with eta = theta_s - theta_t.
    truth = {c["id"]: np.radians(t) for c, t in zip(res["cameras"], ROOM_YAWS_DEG, strict=True)}
    for e in res["edges"]:
        assert abs(wrap(e["eta_rad"] - (truth[e["source"]] - truth[e["target"]]))) < np.radians(1)
        assert e["inliers"] >= 30 and e["weight"] > 0
    assert len(res["edges"]) + len(res["dropped_edges"]) == 15
    for stage in STAGES:
        r = wd.load_stage_report(stage)
        assert r["stage"] == stage and r["wall_s"] > 0 and isinstance(r["decisions"], list)
    assert wd.load_stage_report("features")["num_cameras"] == 6
    assert wd.load_stage_report("matching")["num_pairs"] == 15
    assert wd.load_stage_report("matching")["pair_selection"] == "all-pairs"
    # measurements.json is what camnet estimate reads.
    recs = read_measurements(wd.measurements_path)
    assert len(recs.source) == len(res["edges"])
    cfg = yaml.safe_load(wd.config_path.read_text())
    assert cfg["two_view"]["route"] == "upright" and cfg["features"]["detector"] == "sift"
    for name in ("map", "graph", "errors"):
        assert wd.plot_path(name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_rerun_reads_everything_from_the_store(tmp_path):
    dataset, run = calibrated_room()
    out = tmp_path / "out"
    shutil.copytree(run.workdir.root, out)
    again = run_calibrate(dataset, out, NO_PLOTS)
    for stage in ("features", "matching", "two_view"):
        r = again.workdir.load_stage_report(stage)
        assert r["computed"] == 0 and r["from_store"] > 0, stage
    assert [c["yaw_rad"] for c in again.result["cameras"]] == [
        c["yaw_rad"] for c in run.result["cameras"]
    ]
    forced = run_calibrate(dataset, out, NO_PLOTS, force=True)
    assert forced.workdir.load_stage_report("features")["computed"] == 6


@pytest.mark.slow
def test_bad_images_are_reported_and_the_rest_goes_on(tmp_path):
    ds = tmp_path / "ds"
    make_room_dataset(ds, yaws_deg=np.arange(0.0, 201.0, 25.0))
    (ds / "images" / "cam_02.png").unlink()
    (ds / "images" / "cam_05.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    img = cv2.imread(str(ds / "images" / "cam_07.png"), 0)
    cv2.imwrite(str(ds / "images" / "cam_07.png"), cv2.resize(img, (300, 240)))
    cv2.imwrite(str(ds / "images" / "stray.png"), img)
    run = run_calibrate(ds, tmp_path / "out", NO_PLOTS)
    cams = {c["id"]: c for c in run.result["cameras"]}
    assert cams["cam_02"]["status"] == "no_image"
    assert cams["cam_02"]["reason"].startswith("camera 'cam_02': image file ")
    assert cams["cam_02"]["reason"].endswith("cam_02.png does not exist")
    assert cams["cam_05"]["status"] == "no_image"
    assert "cam_05.png is corrupt or not an image OpenCV can decode" in cams["cam_05"]["reason"]
    assert cams["cam_07"]["status"] == "rejected"
    assert cams["cam_07"]["reason"].endswith(
        "cam_07.png is 300x240 px but its intrinsics say 320x240"
    )
    for cid in ("cam_00", "cam_01", "cam_03", "cam_04", "cam_06", "cam_08"):
        assert cams[cid]["status"] == "estimated", cams[cid]
        assert cams[cid]["yaw_rad"] is not None
    for cid in ("cam_02", "cam_05", "cam_07"):
        assert cams[cid]["yaw_rad"] is None and cams[cid]["yaw_deg"] is None
    notes = "\n".join(run.result["notes"])
    assert "stray.png has no camera in" in notes
    md = run.workdir.load_report_md()
    assert "cam_07.png is 300x240 px" in md and "stray.png has no camera" in md


def test_no_matchable_pair_is_a_clear_error_after_the_report(tmp_path):
    ds = tmp_path / "ds"
    make_room_dataset(ds, yaws_deg=[0.0, 90.0, 180.0])
    for p in (ds / "images").iterdir():
        cv2.imwrite(str(p), np.full((240, 320), 120, np.uint8))
    with pytest.raises(
        DegenerateInputError, match=r"no pair of the 3 images could be matched and verified"
    ):
        run_calibrate(ds, tmp_path / "out", NO_PLOTS)
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    assert [c["status"] for c in res["cameras"]] == ["no_matches"] * 3
    assert "no keypoints" in res["cameras"][1]["reason"]


def test_views_that_share_nothing_are_no_matches(tmp_path):
    # Opposite walls: every pair is dropped (reason recorded), no camera is estimated.
    ds = tmp_path / "ds"
    make_room_dataset(ds, yaws_deg=[0.0, 120.0, 240.0])
    with pytest.raises(DegenerateInputError, match=r"no pair of the 3 images"):
        run_calibrate(ds, tmp_path / "out", NO_PLOTS)
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    assert [c["status"] for c in res["cameras"]] == ["no_matches"] * 3
    assert res["cameras"][0]["reason"] == (
        "camera 'cam_00': no verified edge to any other camera (see dropped_edges)"
    )
    assert len(res["dropped_edges"]) == 3 and all(d["reason"] for d in res["dropped_edges"])


def _edit_cameras(ds, edit):
    data = yaml.safe_load((ds / "cameras.yaml").read_text())
    edit(data["cameras"])
    (ds / "cameras.yaml").write_text(yaml.safe_dump(data))


@pytest.mark.parametrize(
    ("edit", "error", "message"),
    [
        (
            lambda c: c[1].update(image=c[0]["image"]),
            InputError,
            r"camera 'cam_01' \(cameras\[1\]\): image 'images/cam_00.png' is also the image of "
            r"camera 'cam_00'",
        ),
        (
            lambda c: c[2].update(gravity=[0.0, 0.0, 0.0]),
            InputError,
            r"camera 'cam_02' \(cameras\[2\]\): gravity \[0.0, 0.0, 0.0\] is zero",
        ),
        (
            lambda c: c[0].update(gravity=[0.0, 0.0, 1.0]),
            DegenerateInputError,
            r"camera 'cam_00' .*within 5.0 deg of the vertical",
        ),
        (
            lambda c: c[1]["intrinsics"].update(fx=2.4),
            InputError,
            r"camera 'cam_01' .*intrinsics.fx = 2.4 px gives a field of view",
        ),
    ],
)
def test_bad_cameras_file_refused_before_any_work(tmp_path, edit, error, message):
    ds = tmp_path / "ds"
    make_room_dataset(ds, yaws_deg=[0.0, 25.0, 50.0], write_images=False)
    _edit_cameras(ds, edit)
    with pytest.raises(error, match=message):
        run_calibrate(ds, tmp_path / "out", CamnetConfig())
    assert not (tmp_path / "out").exists()


def test_bad_paths(tmp_path):
    ds = tmp_path / "ds"
    make_room_dataset(ds, yaws_deg=[0.0, 25.0], write_images=False)
    with pytest.raises(InputError, match=r"dataset folder .*nope does not exist"):
        run_calibrate(tmp_path / "nope", tmp_path / "out", CamnetConfig())
    with pytest.raises(InputError, match=r"cameras file .*other.yaml does not exist"):
        run_calibrate(ds, tmp_path / "out", CamnetConfig(), cameras=ds / "other.yaml")
    with pytest.raises(InputError, match=r"ground-truth file .*gt.yaml does not exist"):
        run_calibrate(ds, tmp_path / "out", CamnetConfig(), ground_truth=tmp_path / "gt.yaml")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    with pytest.raises(InputError, match=r"--out .*foreign is not empty and not a camnet"):
        run_calibrate(ds, foreign, CamnetConfig())
    assert (foreign / "thesis.tex").read_text() == "precious"


def test_cheirality_ratio_signs():
    rng = np.random.default_rng(3)
    X = rng.uniform([-2, -1, 4], [2, 1, 8], (40, 3))  # in front of camera v
    R = np.eye(3)
    t = np.array([-0.5, 0.0, 0.0])
    Xu = X @ R.T + t
    xv, xu = X / X[:, 2:], Xu / Xu[:, 2:]
    assert cheirality_ratio(R, t, xv, xu) == 1.0
    assert cheirality_ratio(R, -t, xv, xu) == 0.0
    assert cheirality_ratio(R, t, xv[:0], xu[:0]) == 0.0


def _all_pair_edges(ids, yaws_rad, error_13_rad: float) -> list:
    """Verified edges between every pair of cameras, exact but for pair (1, 3)."""
    from pipeline.stages.records import KeptEdge

    kept = []
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            eta = float(
                wrap(yaws_rad[a] - yaws_rad[b] + (error_13_rad if (a, b) == (1, 3) else 0.0))
            )
            kept.append(
                KeptEdge(
                    source=ids[a],
                    target=ids[b],
                    a=a,
                    b=b,
                    eta_rad=eta,
                    eta_sigma_rad=float(np.radians(0.01)),
                    inliers=100,
                    inlier_ratio=1.0,
                    num_matches=100,
                    residual_tilt_rad=0.0,
                    cheirality_ratio=1.0,
                    cycle_checked=True,
                )
            )
    return kept


def test_residual_check_drops_the_edge_the_fit_contradicts(tmp_path, monkeypatch):
    import dataclasses

    import pipeline.so2.estimate as so2_estimate
    from pipeline.stages.estimate import _estimate_with_residual_check

    cs, _ = make_room_dataset(tmp_path, yaws_deg=[0.0, 20.0, 40.0, 60.0], write_images=False)
    th = np.radians([0.0, 20.0, 40.0, 60.0])
    kept = _all_pair_edges(cs.ids, th, np.radians(0.4))  # under the 0.5 deg cycle tolerance
    calls = []
    solve = so2_estimate.estimate_network
    monkeypatch.setattr(
        so2_estimate, "estimate_network", lambda g, c: calls.append(g) or solve(g, c)
    )
    # The residual check itself, on the paper's estimator (the robust default rejects this
    # edge on its own, stage "so2": test_robust_rejections_are_dropped_by_the_stage).
    cfg = CamnetConfig()
    cfg = dataclasses.replace(cfg, so2=dataclasses.replace(cfg.so2, method="minimal-cycles"))
    left, dropped, notes, graph, net = _estimate_with_residual_check(cs, kept, cfg.so2, cfg.verify)
    assert [(d.source, d.target) for d in dropped] == [("cam_01", "cam_03")]
    assert dropped[0].stage == "residual"
    assert re.match(
        r"SO\(2\) residual 0\.\d+ deg = \d+\.\d eta sigmas after the estimate "
        r"\(> verify.residual_sigma_factor = 5.0\)$",
        dropped[0].reason,
    )
    assert len(left) == 5 and notes == []
    # One solve per drop plus the one that passed: that last solve is the estimate
    # returned (not repeated), and it is the estimate of the returned graph.
    assert len(calls) == 2 and calls[-1] is graph and graph.num_edges == 5
    np.testing.assert_array_equal(net.yaw_rad, solve(graph, cfg.so2).yaw_rad)
    # Consistent edges: nothing dropped.
    kept[4] = dataclasses.replace(kept[4], eta_rad=kept[4].eta_rad - np.radians(0.4))
    left, dropped, _, _, _ = _estimate_with_residual_check(cs, kept, cfg.so2, cfg.verify)
    assert dropped == [] and len(left) == 6


def test_focal_share_is_left_out_of_the_weights_and_the_residual_check(tmp_path):
    """An edge's focal share (eta_sigma_focal_rad, two_view/upright.py U7) is common to a
    camera's edges: the SO(2) weight and the residual check use the sigma without it, so a
    0.4 deg error is dropped as with 0.01 deg sigmas, and the weights are those sigmas'."""
    from pipeline.stages.estimate import _estimate_with_residual_check, measurement_graph_from_edges

    cs, _ = make_room_dataset(tmp_path, yaws_deg=[0.0, 20.0, 40.0, 60.0], write_images=False)
    th = np.radians([0.0, 20.0, 40.0, 60.0])
    s, f = np.radians(0.01), np.radians(2.0)
    kept = [
        dataclasses.replace(
            k,
            eta_sigma_rad=float(np.hypot(s, f)),
            eta_sigma_two_view_rad=float(np.hypot(s, f)),
            eta_sigma_focal_rad=float(f),
        )  # fmt: skip
        for k in _all_pair_edges(cs.ids, th, np.radians(0.4))
    ]
    graph = measurement_graph_from_edges(cs, kept)
    np.testing.assert_allclose(graph.weight, 1.0 / s**2, rtol=1e-9)
    cfg = CamnetConfig()
    cfg = dataclasses.replace(cfg, so2=dataclasses.replace(cfg.so2, method="minimal-cycles"))
    _, dropped, _, _, _ = _estimate_with_residual_check(cs, kept, cfg.so2, cfg.verify)
    assert [(d.source, d.target, d.stage) for d in dropped] == [("cam_01", "cam_03", "residual")]


def test_robust_rejections_are_dropped_by_the_stage(tmp_path):
    from pipeline.stages.estimate import _estimate_with_residual_check

    cs, _ = make_room_dataset(tmp_path, yaws_deg=[0.0, 20.0, 40.0, 60.0], write_images=False)
    th = np.radians([0.0, 20.0, 40.0, 60.0])
    kept = _all_pair_edges(cs.ids, th, np.radians(30.0))
    cfg = CamnetConfig()
    assert cfg.so2.method == "robust"
    left, dropped, _, graph, net = _estimate_with_residual_check(cs, kept, cfg.so2, cfg.verify)
    assert [(d.source, d.target, d.stage) for d in dropped] == [("cam_01", "cam_03", "so2")]
    assert "robust" in dropped[0].reason and len(left) == 5 and graph.num_edges == 5
    np.testing.assert_allclose(wrap(net.yaw_rad - th), 0.0, atol=1e-9)


def test_verify_checks_cycles_without_the_focal_share_and_keeps_it(tmp_path):
    """The focal lengths' share of eta_sigma (two_view/upright.py U7) is common to a
    camera's pairs and cancels around a cycle: the cycle checks use the sigma without it
    (a 2 deg error is caught as with 0.05 deg sigmas), the kept edges carry it."""
    from pipeline.config import VerifyConfig
    from pipeline.stages.records import PairGeometry, TwoViewOutput
    from pipeline.stages.verify import run_verify
    from pipeline.stages.workdir import WorkDir

    cs, _ = make_room_dataset(tmp_path / "ds", yaws_deg=[0.0, 20.0, 40.0, 60.0], write_images=False)
    th = np.radians([0.0, 20.0, 40.0, 60.0])
    s_fit, s_focal = np.radians(0.05), np.radians(1.0)
    pairs = []
    for a in range(4):
        for b in range(a + 1, 4):
            eta = wrap(th[a] - th[b]) + (np.radians(2.0) if (a, b) == (1, 3) else 0.0)
            pairs.append(
                PairGeometry(
                    a,
                    b,
                    cs.ids[a],
                    cs.ids[b],
                    400,
                    "two_view",
                    True,
                    "",
                    route="upright",
                    inliers=300,
                    inlier_ratio=0.75,
                    eta_rad=float(eta),
                    eta_sigma_rad=float(np.hypot(s_fit, s_focal)),
                    eta_sigma_focal_rad=float(s_focal),
                    residual_tilt_rad=0.0,
                    cheirality_ratio=1.0,
                    gravity_sigma_rad=0.0,
                )  # fmt: skip
            )
    edges = run_verify(
        WorkDir(tmp_path / "out"), VerifyConfig(), cs, TwoViewOutput("upright", tuple(pairs))
    )
    dropped = {(d.source, d.target): d.stage for d in edges.dropped}
    assert dropped == {("cam_01", "cam_03"): "cycle_consistency"}
    assert len(edges.kept) == 5
    for k in edges.kept:
        # The verified sigma (two-view, floor, profile) with the focal share added back.
        assert k.eta_sigma_rad == pytest.approx(np.hypot(s_fit, s_focal), rel=1e-6)
        assert k.eta_sigma_two_view_rad == pytest.approx(np.hypot(s_fit, s_focal))
    # With the share in the cycle tolerance (5 x its sum over a triangle, 8.7 deg) the
    # wrong edge would pass: the same records with the share folded into the fit's sigma.
    folded = tuple(dataclasses.replace(p, eta_sigma_focal_rad=0.0) for p in pairs)
    edges = run_verify(
        WorkDir(tmp_path / "out2"), VerifyConfig(), cs, TwoViewOutput("upright", folded)
    )
    assert len(edges.kept) == 6


@pytest.mark.slow
def test_jpeg_images_and_a_hand_written_cameras_file(tmp_path):
    # What a user writes: JPEG files, tilt/roll instead of a down vector, ids of their own.
    src = tmp_path / "src"
    make_room_dataset(src, yaws_deg=[0.0, 25.0, 50.0, 75.0])
    ds = tmp_path / "shop"
    (ds / "pics").mkdir(parents=True)
    names = ["door", "till", "aisle", "back"]
    for i, name in enumerate(names):
        img = cv2.imread(str(src / "images" / f"cam_{i:02d}.png"))
        cv2.imwrite(str(ds / "pics" / f"{name}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    intr = "{fx: 240.0, fy: 240.0, cx: 159.5, cy: 119.5, width: 320, height: 240}"
    text = "cameras:\n" + "".join(
        f"  - id: {n}\n    image: pics/{n}.jpg\n    intrinsics: {intr}\n"
        f"    tilt_deg: 8.0\n    roll_deg: 0.0\n"
        for n in names
    )
    (ds / "cams.yaml").write_text(text)
    run = run_calibrate(ds, tmp_path / "out", NO_PLOTS, cameras=ds / "cams.yaml")
    res = run.result
    assert [c["id"] for c in res["cameras"]] == names and res["anchor"] == "door"
    assert all(c["status"] == "estimated" for c in res["cameras"])
    # Offset-aligned within 0.4 deg (JPEG at 320 x 240; the anchor's edge is the weakest).
    d = np.array([c["yaw_deg"] for c in res["cameras"]]) - [0.0, 25.0, 50.0, 75.0]
    assert np.abs(d - d.mean()).max() < 0.4
    assert "metrics" in res and res["metrics"].get("num_compared") is None


def test_prefilter_counts_fundamental_matrix_inliers():
    from pipeline.config import MatchingConfig
    from pipeline.frontend.prefilter import prefilter_inliers as _prefilter_inliers

    rng = np.random.default_rng(5)
    X = rng.uniform([-3, -2, 5], [3, 2, 12], (80, 3))
    R = cv2.Rodrigues(np.array([0.0, 0.2, 0.0]))[0]
    Xu = X @ R.T + [0.6, 0.0, 0.1]

    def px(P):
        return (P[:, :2] / P[:, 2:]) * 500.0 + [320.0, 240.0]

    pv, pu = px(X), px(Xu)
    cfg = MatchingConfig()
    assert _prefilter_inliers(pv, pu, cfg) == 80
    junk = rng.uniform([0, 0], [640, 480], (80, 2))
    assert _prefilter_inliers(pv, junk, cfg) < 30  # below verify.min_inliers
    assert _prefilter_inliers(pv[:7], pu[:7], cfg) == 0
    # Seeded: the same answer twice.
    assert _prefilter_inliers(pv, junk, cfg) == _prefilter_inliers(pv, junk, cfg)


@pytest.mark.slow  # uses the calibrated room (~8 s, shared in a process)
@pytest.mark.parametrize("offset_deg", [180.0, 60.0])
def test_confident_wrong_pair_is_dropped_by_the_cycles(tmp_path, offset_deg):
    # Issue 5, "Known traps": a confident wrong pair (all inliers, tiny sigma) among good
    # ones; it must be dropped, not averaged in.
    from pipeline.stages.run import run_stage
    from pipeline.stages.workdir import WorkDir

    _, run = calibrated_room()
    shutil.copytree(run.workdir.root, tmp_path / "out")
    wd = WorkDir(tmp_path / "out")
    doc = wd.load_json("two_view")
    target = next(
        p
        for p in doc["pairs"]
        if (p["source"], p["target"]) == ("cam_02", "cam_03") and p.get("ok")
    )
    target["eta_rad"] = float(wrap(target["eta_rad"] + np.radians(offset_deg)))
    target["eta_sigma_rad"] = np.radians(0.01)
    target["inliers"] = 500
    wd.save_json("two_view", doc)
    for stage in ("verify", "estimate", "report"):
        run_stage(wd, stage, NO_PLOTS)
    res = wd.load_result()
    dropped = {(d["source"], d["target"]): d for d in res["dropped_edges"]}
    assert dropped[("cam_02", "cam_03")]["stage"] == "cycle_consistency"
    assert all(c["status"] == "estimated" for c in res["cameras"])
    assert res["metrics"]["yaw_max_aligned_deg"] < 0.5


def test_prefilter_lets_a_pair_through_when_opencv_fails(monkeypatch):
    from pipeline.config import MatchingConfig
    from pipeline.frontend.prefilter import prefilter_inliers as _prefilter_inliers

    def boom(*a, **k):
        raise cv2.error("(-215:Assertion failed) !model.empty() in function 'setModelParameters'")

    monkeypatch.setattr(cv2, "findFundamentalMat", boom)
    pts = np.random.default_rng(0).uniform(0, 300, (40, 2))
    assert _prefilter_inliers(pts, pts + 1.0, MatchingConfig()) == 40
