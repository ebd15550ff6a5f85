"""Result, report and errors against truth (pipeline/io/report.py, pipeline/io/plots.py)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry.angles import wrap
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io.report import camera_table
from pipeline.io.result_builder import truth_errors
from pipeline.so2.types import NetworkEstimate
from tests.pipeline.frontend_data import ROOM_YAWS_DEG, calibrated_room


def _estimate(yaw_rad, component, anchors, status=None):
    """A NetworkEstimate of given yaws (edges do not matter to the truth comparison)."""
    n = len(yaw_rad)
    ids = tuple("abcdefgh"[:n])
    graph = MeasurementGraph(
        ids, np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0), np.zeros(0)
    )
    net = NetworkEstimate(
        yaw_rad=np.array([np.nan if y is None else y for y in yaw_rad], float),
        yaw_std_rad=None,
        component=np.array(component, np.int32),
        status=tuple(status or ["estimated"] * n),
        component_anchor=np.array(anchors, np.int64),
        k=np.zeros(0, np.int64),
        residual_rad=np.zeros(0),
        method="tree",
        infos=(),
        timing_s={},
    )
    return graph, net


def test_yaw_errors_hand_worked():
    # Estimates 0, 10, 21 deg; truth 5, 15, 25 deg: differences -5, -5, -4.
    g, est = _estimate(np.radians([0.0, 10.0, 21.0]), [0, 0, 0], [0])
    truth = dict(zip(g.camera_ids, np.radians([5.0, 15.0, 25.0]), strict=True))
    true_rel, anchored, aligned, m = truth_errors(g, est, truth)
    np.testing.assert_allclose(np.degrees(true_rel), [0.0, 10.0, 20.0], atol=1e-12)
    np.testing.assert_allclose(np.degrees(anchored), [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(np.degrees(aligned), [-1 / 3, -1 / 3, 2 / 3], atol=1e-4)
    # Anchored at camera 2 instead: the estimate is 0 there.
    g, est = _estimate(np.radians([-21.0, -11.0, 0.0]), [0, 0, 0], [2])
    _, anchored, _, _ = truth_errors(g, est, truth)
    np.testing.assert_allclose(np.degrees(anchored), [-1.0, -1.0, 0.0], atol=1e-12)


def test_yaw_errors_wrap_across_pi():
    # Truth -179.5 and 179.5 deg (1 deg apart through +-180); estimate 0 and -2 deg.
    g, est = _estimate(np.radians([0.0, -2.0]), [0, 0], [0])
    truth = dict(zip(g.camera_ids, np.radians([-179.5, 179.5]), strict=True))
    true_rel, anchored, aligned, _ = truth_errors(g, est, truth)
    np.testing.assert_allclose(np.degrees(true_rel), [0.0, -1.0], atol=1e-9)
    # Errors 0 and -1 deg: not 358.
    np.testing.assert_allclose(np.degrees(anchored), [0.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(np.degrees(aligned), [0.5, -0.5], atol=1e-9)


def test_truth_errors_per_component():
    # Two components anchored at a and d; c is not estimated; f has no true yaw.
    g, est = _estimate(
        [0.0, 0.5, None, 0.0, 1.0 + 0.01, 0.3],
        [0, 0, 2, 1, 1, 1],
        [0, 3, 2],
        status=["estimated", "estimated", "not_connected", "estimated", "estimated", "estimated"],
    )
    truth = {"a": 1.0, "b": 1.5, "c": 0.0, "d": -2.0, "e": -1.0}
    true_rel, anchored, aligned, m = truth_errors(g, est, truth)
    compared = [c for c, x in zip(g.camera_ids, anchored, strict=True) if np.isfinite(x)]
    assert compared == ["a", "b", "d", "e"]
    assert np.isnan(true_rel[5]) and np.isnan(aligned[2])
    assert anchored[4] == pytest.approx(0.01)
    assert anchored[1] == pytest.approx(0.0, abs=1e-12)
    assert m.num_compared == 4
    assert m.yaw_max_anchored_deg == pytest.approx(np.degrees(0.01))
    assert m.yaw_rms_anchored_deg == pytest.approx(np.degrees(0.01) / 2)
    assert m.W_rad2 == pytest.approx(0.01**2 / 4)
    assert m.yaw_max_aligned_deg == pytest.approx(np.degrees(0.005), rel=1e-4)
    # Without the true yaw of an anchor, its component is not compared.
    del truth["d"]
    _, anchored, _, m = truth_errors(g, est, truth)
    assert m.num_compared == 2 and np.isnan(anchored[3:]).all()


@pytest.mark.slow  # calibrates the room dataset (~8 s, shared in a process)
def test_result_and_report_of_the_room():
    _, run = calibrated_room()
    res, wd = run.result, run.workdir
    truth = dict(zip([c["id"] for c in res["cameras"]], np.radians(ROOM_YAWS_DEG), strict=True))
    for c in res["cameras"]:
        # Truth relative to the anchor's (data_schema/result.schema.json, CONVENTIONS.md).
        assert c["true_yaw_deg"] == pytest.approx(
            np.degrees(wrap(truth[c["id"]] - truth["cam_00"])), abs=1e-9
        )
        diff = wrap(c["yaw_rad"] - c["true_yaw_rad"])
        assert c["yaw_error_anchored_deg"] == pytest.approx(
            np.degrees(wrap(diff - wrap(res["cameras"][0]["yaw_rad"] - 0.0))), abs=1e-9
        )
        assert c["yaw_sigma_deg"] >= 0.0
    assert res["cameras"][0]["yaw_sigma_deg"] == 0.0  # the anchor
    m = res["metrics"]
    aligned = np.array([c["yaw_error_aligned_deg"] for c in res["cameras"]])
    assert m["yaw_rms_aligned_deg"] == pytest.approx(np.sqrt(np.mean(aligned**2)))
    assert m["yaw_rms_anchored_deg"] >= m["yaw_rms_aligned_deg"] - 1e-12
    for e in res["edges"]:
        assert e["eta_deg"] == pytest.approx(np.degrees(e["eta_rad"]))
        assert e["weight"] == pytest.approx(1.0 / np.radians(e["eta_sigma_deg"]) ** 2)
        assert e["residual_rad"] is not None and abs(e["residual_deg"]) < 1.0
    md = wd.load_report_md()
    for heading in (
        "# camnet calibration report",
        "## Errors against ground truth",
        "## Cameras",
        "## K class certificate",
        "## Edges used",
        "## Dropped pairs",
        "## Plots",
    ):
        assert heading in md
    cert = res["components"][0]["certificate"]
    escaped = cert["reason"].replace("|", "\\|")  # a "|" in a Markdown cell is escaped
    assert f"| {cert['status']} | {escaped} |" in md
    assert f"{m['yaw_rms_aligned_deg']:.4f}" in md
    assert "Per-edge eta error: median" in md
    assert md.count("| `cam_") >= 6 + len(res["edges"])


def test_camera_table_columns():
    res = {
        "cameras": [
            {
                "id": "a",
                "status": "estimated",
                "yaw_deg": 0.0,
                "yaw_sigma_deg": 0.0,
                "component": 0,
                "true_yaw_deg": 10.0,
                "yaw_error_aligned_deg": 0.01234,
            },
            {
                "id": "bb",
                "status": "no_image",
                "yaw_deg": None,
                "yaw_sigma_deg": None,
                "component": None,
                "true_yaw_deg": 20.0,
            },
        ]
    }
    lines = camera_table(res).splitlines()
    assert lines[0].split() == [
        "camera",
        "status",
        "yaw_deg",
        "sigma_deg",
        "comp",
        "true_deg",
        "err_aligned_deg",
    ]
    assert lines[1].split() == ["a", "estimated", "0.000", "0.0000", "0", "10.000", "0.0123"]
    assert lines[2].split() == ["bb", "no_image", "-", "-", "-", "20.000", "-"]
    no_truth = {
        "cameras": [
            {k: v for k, v in res["cameras"][0].items() if "true" not in k and "error" not in k}
        ]
    }
    assert camera_table(no_truth).splitlines()[0].split()[-1] == "comp"


def test_camera_table_and_summary_give_the_refined_positions():
    # Issue 9, "Done means": `camnet calibrate` prints the refined table with positions.
    from pipeline.cli.calibrate import format_summary

    cam = {
        "id": "a", "status": "estimated", "yaw_deg": 1.5, "yaw_sigma_deg": 0.01,
        "component": 0, "yaw_two_step_deg": 1.25, "position_m": [1.0, -2.5, 3.125],
    }  # fmt: skip
    lost = {"id": "b", "status": "no_image", "yaw_deg": None, "component": None}
    res = {"cameras": [cam, lost], "positions_metric": True}
    lines = camera_table(res).splitlines()
    assert lines[0].split() == [
        "camera", "status", "yaw_deg", "sigma_deg", "comp", "two_step_deg", "x_m", "y_m", "z_m",
    ]  # fmt: skip
    assert lines[1].split() == [
        "a", "estimated", "1.500", "0.0100", "0", "1.250", "1.000", "-2.500", "3.125",
    ]  # fmt: skip
    assert lines[2].split()[-4:] == ["-", "-", "-", "-"]
    res["positions_metric"] = False  # scale unknown: no unit in the header
    assert camera_table(res).splitlines()[0].split()[-3:] == ["x", "y", "z"]
    res.update(edges=[], dropped_edges=[], metrics={})
    text = format_summary(res, Path("out"), 1.0)
    assert "positions: camera centres from the refinement, in arbitrary units" in text
    res["positions_metric"] = True
    assert "in metres (scaled by cameras.yaml's height_m)" in format_summary(res, Path("out"), 1.0)


def test_truth_in_both_forms(tmp_path):
    from pipeline.errors import SchemaError
    from pipeline.io.report import load_truth_file
    from tests.pipeline.frontend_data import make_room_dataset

    make_room_dataset(tmp_path, yaws_deg=[0.0, 30.0], write_images=False)
    full = load_truth_file(tmp_path / "ground_truth.yaml")
    assert full.ids == ("cam_00", "cam_01")
    assert full.yaw_rad("cam_01") == pytest.approx(np.radians(30.0))
    assert full.position_m_by_id["cam_00"].shape == (3,)
    minimal = tmp_path / "truth.yaml"
    minimal.write_text(
        "cameras:\n  - {id: cam_00, yaw_deg: 0.0}\n  - {id: cam_01, yaw_deg: 30.0}\n"
    )
    m = load_truth_file(minimal)
    assert m.yaw_rad_by_id == pytest.approx(full.yaw_rad_by_id) and m.position_m_by_id is None
    bad = tmp_path / "bad.yaml"
    bad.write_text("cameras:\n  - {id: cam_00, heading: 3}\n")
    with pytest.raises(SchemaError, match="bad.yaml"):
        load_truth_file(bad)


@pytest.mark.slow  # calibrates the room dataset (~8 s, shared in a process)
def test_report_with_a_minimal_truth_file(tmp_path):
    import json
    import shutil

    from pipeline.config import CamnetConfig
    from pipeline.stages.run import run_stage
    from pipeline.stages.workdir import WorkDir

    _, run = calibrated_room()
    out = tmp_path / "out"
    shutil.copytree(run.workdir.root, out)
    wd = WorkDir(out)
    truth = tmp_path / "truth.yaml"
    truth.write_text(
        "cameras:\n"
        + "".join(f"  - {{id: cam_{i:02d}, yaw_deg: {y}}}\n" for i, y in enumerate(ROOM_YAWS_DEG))
    )
    inputs = wd.load_json("inputs")
    wd.save_json("inputs", {**inputs, "ground_truth": str(truth)})
    run_stage(wd, "report", CamnetConfig())
    res = json.loads(wd.result_path.read_text())
    assert res["metrics"]["yaw_rms_aligned_deg"] == pytest.approx(
        run.result["metrics"]["yaw_rms_aligned_deg"], abs=1e-9
    )
    assert wd.plot_path("map").is_file()


def test_report_lists_the_cycles_that_are_not_certified():
    from pipeline.io.report import report_md

    _, run = calibrated_room()
    res = copy.deepcopy(run.result)
    cycle = {
        "cameras": ["cam_00", "cam_01", "cam_02"],
        "status": "ambiguous",
        "closure_deg": 170.0,
        "bound_deg": 12.5,
        "margin_deg": -2.5,
    }
    res["components"][0]["certificate"] = {
        **res["components"][0]["certificate"],
        "guaranteed": False,
        "status": "not_guaranteed",
        "reason": "1 of 3 basis cycles is ambiguous",
        "assumption": "|eps_e| <= 3 sigma_e on each of the 3 kept edges",
        "failing_cycles": [cycle],
    }
    md = report_md(res, None, [])
    assert "| not_guaranteed | 1 of 3 basis cycles is ambiguous |" in md
    assert "- component 0: |eps_e| <= 3 sigma_e on each of the 3 kept edges" in md
    assert "| 0 | `cam_00` -> `cam_01` -> `cam_02` | ambiguous | 170.000 | 12.500 | -2.500 |" in md


def test_positions_section_states_the_refinements_sigma_decisions():
    from pipeline.io.report import _positions_md

    comp = {
        "id": 0, "accepted": True, "reprojection_rms_two_step_px": 0.98,
        "reprojection_rms_refined_px": 0.96, "num_observations": 8313, "num_points": 2041,
        "gravity_sigma_deg": 0.07, "gravity_redundancy": 71.5, "gravity_refined": False,
        "focal_scale": 0.9996, "focal_refined": False, "sigma_jackknife_factor": 1.79,
    }  # fmt: skip
    cam = {"id": "c0", "position_m": [0.0, 0.0, 2.0], "yaw_deg": 0.0, "yaw_refined": False}
    result = {"cameras": [cam], "metrics": {}, "refinement": {"components": [comp]}}
    text = "\n".join(_positions_md(result))
    assert "the track jackknife gives 1.79 x the adjustment's variance, so they are raised" in text
    assert "the given gravity held" in text and "not kept (within the noise)" in text
    comp["sigma_jackknife_factor"] = 0.97
    assert "(never lowered)" in "\n".join(_positions_md(result))
    comp["sigma_jackknife_factor"] = None
    assert "jackknife" not in "\n".join(_positions_md(result))


def test_report_names_the_prefilter_model_of_the_pairs_it_dropped():
    from pipeline.io.report import report_md

    _, run = calibrated_room()
    res = copy.deepcopy(run.result)

    def drop(reason, stage):
        return {"source": "cam_00", "target": "cam_04", "reason": reason, "stage": stage}

    res["dropped_edges"] = [
        drop("prefilter: 11 upright 3-point inliers < verify.min_inliers = 30", "prefilter"),
        drop("prefilter: 12 upright 3-point inliers < verify.min_inliers = 30", "prefilter"),
        drop("prefilter: 9 fundamental-matrix inliers < verify.min_inliers = 30", "prefilter"),
        drop("14 matches < matching.min_matches = 20", "matching"),
    ]
    md = report_md(res, None, [])
    assert (
        "4 pair(s) never reached two-view geometry: 1 with too few matches, 3 with too few "
        "prefilter inliers (2 upright 3-point, 1 fundamental-matrix)"
    ) in md


def test_plots_are_written_with_every_camera_drawn(tmp_path):
    """The three PNGs, with an estimated and a rejected camera, edges and dropped pairs
    (each drawn as one artist per kind, pipeline/io/plots.py)."""
    import matplotlib.image as mpimg

    from pipeline.config import ReportConfig
    from pipeline.io.plots import write_plots
    from pipeline.stages.workdir import WorkDir

    cams = [
        {"id": "a", "status": "estimated", "yaw_rad": 0.0, "position_m": [0.0, 0.0, 1.0],
         "true_yaw_rad": 0.1, "yaw_error_aligned_deg": -0.2, "yaw_sigma_deg": 0.1},
        {"id": "b", "status": "estimated", "yaw_rad": 1.0, "position_m": [2.0, 0.0, 1.0],
         "true_yaw_rad": 1.1, "yaw_error_aligned_deg": 0.3, "yaw_sigma_deg": 0.2},
        {"id": "c", "status": "rejected", "yaw_rad": None, "position_m": [1.0, 2.0, 1.0]},
    ]  # fmt: skip
    result = {
        "cameras": cams,
        "edges": [{"source": "a", "target": "b", "residual_deg": 0.5}],
        "dropped_edges": [{"source": "a", "target": "c", "stage": "verify"}],
        "positions_metric": True,
    }
    paths = write_plots(WorkDir(tmp_path), result, None, ReportConfig())
    assert sorted(p.name for p in paths) == ["errors.png", "graph.png", "map.png"]
    for p in paths:
        img = mpimg.imread(p)
        assert img.shape[0] > 200 and img.shape[1] > 200
        # Something besides the white background and black axes was drawn (colour).
        rgb = img[..., :3]
        assert np.any(np.ptp(rgb, axis=-1) > 0.2), p.name
