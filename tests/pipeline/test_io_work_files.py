"""The work-folder records and their converters (pipeline/stages/records.py,
pipeline/io/work_files.py, data_schema/work_*.schema.json)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pipeline.errors import SchemaError
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io import work_files as wf
from pipeline.io.schema import validate
from pipeline.so2.types import NetworkEstimate
from pipeline.stages.records import (
    CameraFeatures,
    DroppedPair,
    EdgesOutput,
    EstimateOutput,
    FeaturesOutput,
    KeptEdge,
    MatchedPair,
    PairGeometry,
    PairsOutput,
    RefinedCamera,
    RefinedComponent,
    RefineGround,
    RefineOutput,
    RefineTracks,
    RunInputs,
    TwoViewOutput,
)
from pipeline.stages.workdir import WorkDir
from tests.pipeline.frontend_data import calibrated_room, make_room_dataset

KEPT = KeptEdge("a", "b", 0, 1, 0.25, 1e-3, 80, 0.8, 100, 1e-4, 1.0, True, 2e-3)
KEPT2 = KeptEdge("b", "c", 1, 2, -3.0, 2e-3, 40, 0.5, 80, 0.0, 0.95, False, None)
DROP = DroppedPair("a", "c", 0, 2, "cycle_consistency", "cycle error 3 deg", eta_rad=0.5)


def _estimate_record(yaw_std: bool) -> EstimateOutput:
    # Cameras a, b, c in one component, d isolated (NaN yaw, its own component).
    graph = MeasurementGraph(
        ("a", "b", "c", "d"),
        np.array([0, 1], np.int32),
        np.array([1, 2], np.int32),
        np.array([0.25, -3.0]),
        np.array([1e6, 2.5e5]),
        anchor=0,
    )
    net = NetworkEstimate(
        yaw_rad=np.array([0.0, -0.25, 2.75, np.nan]),
        yaw_std_rad=np.array([0.0, 1e-3, 2.2e-3, np.nan]) if yaw_std else None,
        component=np.array([0, 0, 0, 1], np.int32),
        status=("estimated", "estimated", "estimated", "not_connected"),
        component_anchor=np.array([0, 3], np.int64),
        k=np.array([0, -1], np.int64),
        residual_rad=np.array([1e-5, -2e-5]),
        method="minimal-cycles",
        infos=(),
        timing_s={"total": 0.01},
    )
    return EstimateOutput(
        graph=graph,
        network=net,
        variance_factor=(None, None),
        kept=(KEPT, KEPT2),
        dropped=(DroppedPair("c", "d", 2, 3, "residual", "SO(2) residual", eta_rad=1.0),),
        camera_status=("estimated", "estimated", "estimated", "no_image"),
        camera_reason=("", "", "", "camera 'd': image file d.png does not exist"),
        notes=("a note",),
    )


RECORDS = {
    "inputs": RunInputs("/d", "/d/cameras.yaml", None, 4, "0.1.0"),
    "features": FeaturesOutput(
        (
            CameraFeatures("a", "/d/a.png", "ok", "", "ab" * 32, "k" * 64, 4000),
            CameraFeatures("d", "/d/d.png", "no_image", "camera 'd': image file d.png missing"),
        ),
        ("/d/stray.png",),
    ),
    "pairs": PairsOutput(
        "retrieval",
        (
            MatchedPair(0, 1, "a", "b", 120, "m" * 64, 0.31),
            MatchedPair(0, 2, "a", "c", 3, "n", None),
        ),
    ),
    "two_view": TwoViewOutput(
        "upright",
        (
            PairGeometry(0, 2, "a", "c", 3, "matching", False, "3 matches < 20"),
            PairGeometry(
                0,
                1,
                "a",
                "b",
                120,
                "two_view",
                True,
                "",
                prefilter_inliers=110,
                route="upright",
                inliers=100,
                inlier_ratio=0.83,
                iterations=20,
                sampson_rms_px=None,
                eta_rad=0.25,
                eta_sigma_rad=1e-3,
                residual_tilt_rad=1e-4,
                cheirality_ratio=1.0,
                R_u_from_v=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
                t_u_from_v=(1.0, 0.0, 0.0),
                seconds=0.1,
                gravity_sigma_rad=0.0,
            ),
        ),
    ),  # fmt: skip
    "edges": EdgesOutput((KEPT, KEPT2), (DROP,), 3),
    "refine": RefineOutput(
        method="ba",
        positions_metric=True,
        cameras=(
            RefinedCamera("a", 0.0, 0.0, 0.0, False, (0.0, 0.0, 3.0), 40, "anchor: yaw held"),
            RefinedCamera("b", -0.25, -0.2501, 1e-4, True, (1.5, -2.0, 2.9), 38),
            RefinedCamera("d", None, None, None, False, None, 0, "not estimated"),
        ),
        components=(
            RefinedComponent(
                0, "a", True, "", 30, 29, 78, 120.5, 60.25, 0.9, 0.6, 7, True, ("a note",),
                RefineGround(25, 1.01, 2e-4, 3e-4, 2),
            ),
            RefinedComponent(
                1, "c", False, "5 tracks < refine.min_tracks = 20", 5, 0, 0,
                None, None, None, None, 0, False,
            ),
        ),
        tracks=RefineTracks(200, 35, 80, 1),
        colmap="/out/colmap",
        key="k" * 64,
    ),
}


def _same_estimate(x: EstimateOutput, y: EstimateOutput) -> None:
    for f in dataclasses.fields(MeasurementGraph):
        np.testing.assert_array_equal(getattr(x.graph, f.name), getattr(y.graph, f.name))
    for f in dataclasses.fields(NetworkEstimate):
        a, b = getattr(x.network, f.name), getattr(y.network, f.name)
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            np.testing.assert_array_equal(a, b)  # NaN == NaN here
            assert a is None or a.dtype == b.dtype
        else:
            assert a == b, f.name
    for f in ("variance_factor", "kept", "dropped", "camera_status", "camera_reason", "notes"):
        assert getattr(x, f) == getattr(y, f), f


@pytest.mark.parametrize("name", sorted(RECORDS))
def test_round_trip(name):
    _, to_json, from_json = wf.WORK_FILES[name]
    rec = RECORDS[name]
    data = json.loads(json.dumps(to_json(rec), allow_nan=False))  # as written and read
    validate(data, f"work_{name}", name)  # the full schema, not only the fast checks
    back = from_json(data)
    assert back == rec
    assert to_json(back) == data


@pytest.mark.parametrize("yaw_std", [True, False])
def test_estimate_round_trip(yaw_std):
    rec = _estimate_record(yaw_std)
    data = json.loads(json.dumps(wf.estimate_to_json(rec), allow_nan=False))
    validate(data, "work_estimate", "estimate")
    assert data["cameras"][3]["yaw_rad"] is None  # NaN written as null
    back = wf.estimate_from_json(data)
    _same_estimate(back, rec)
    assert wf.estimate_to_json(back) == data


def test_bad_file_is_refused_naming_file_and_key(tmp_path):
    wd = WorkDir(tmp_path)
    wf.save_work_file(wd, RECORDS["edges"])
    data = wd.load_json("edges")
    data["kept"][1]["inliers"] = -1
    wd.save_json("edges", data)
    with pytest.raises(SchemaError, match=r"edges\.json: at kept\[1\]\.inliers"):
        wf.load_work_file(wd, "edges")
    data["kept"][1]["inliers"] = 4
    data["kept"][0]["colour"] = "red"
    wd.save_json("edges", data)
    with pytest.raises(SchemaError, match="unknown key 'colour'"):
        wf.load_work_file(wd, "edges")


@pytest.mark.slow  # uses the calibrated room (~8 s, shared in a process)
def test_a_real_runs_work_files_validate_and_round_trip():
    _, run = calibrated_room()
    wd = run.workdir
    for name, (cls, to_json, _) in wf.WORK_FILES.items():
        data = wd.load_json(name)
        validate(data, f"work_{name}", str(wd.path(name)))  # full jsonschema
        rec = wf.load_work_file(wd, name)
        assert isinstance(rec, cls)
        assert to_json(rec) == data, name
    est = wf.load_work_file(wd, "estimate")
    kept = wf.load_work_file(wd, "edges").kept
    # No residual drop in the room: the estimate used every verified edge.
    assert est.kept == kept and est.graph.num_edges == len(kept)
    result = run.result
    # The result's yaws are the refined ones, beside the two-step yaws of the estimate.
    ref = wf.load_work_file(wd, "refine")
    assert [c["yaw_rad"] for c in result["cameras"]] == [c.yaw_rad for c in ref.cameras]
    assert [c.get("yaw_two_step_rad") for c in result["cameras"]] == [
        None if np.isnan(y) else float(y) for y in est.network.yaw_rad
    ]


@pytest.mark.slow  # a full calibrate run of a small room (a few seconds)
def test_cameras_file_parsed_once_per_run(tmp_path, monkeypatch):
    import pipeline.io.cameras as cameras_io
    from pipeline.config import CamnetConfig, ReportConfig
    from pipeline.stages.run import run_calibrate

    make_room_dataset(tmp_path / "ds", yaws_deg=[0.0, 30.0, 60.0])
    cameras_file = str(tmp_path / "ds" / "cameras.yaml")
    parses = []
    parse = cameras_io.load_yaml_file

    def counting(path, *a, **k):
        parses.append(str(path))
        return parse(path, *a, **k)

    monkeypatch.setattr(cameras_io, "load_yaml_file", counting)
    run = run_calibrate(
        tmp_path / "ds", tmp_path / "out", CamnetConfig(report=ReportConfig(plots=False))
    )
    assert parses == [cameras_file]
    assert sum(c["status"] == "estimated" for c in run.result["cameras"]) == 3
