"""Tests of pipeline/io/results.py: converters both ways, atomic write, validation."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from pipeline.errors import InputError, SchemaError
from pipeline.io import results as rio
from pipeline.io.results import (
    CameraResult,
    ComponentSummary,
    DroppedEdge,
    EdgeResult,
    ResultMetrics,
    YawResult,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "data_schema/examples/result.example.json"


def sample_result(**overrides) -> YawResult:
    cams = (
        CameraResult(
            "a",
            0.0,
            0,
            yaw_sigma_deg=0.0,
            true_yaw_rad=0.0,
            yaw_error_anchored_deg=0.0,
            yaw_error_aligned_deg=0.1,
        ),
        CameraResult(
            "b",
            -math.pi,
            0,
            yaw_sigma_deg=0.5,
            true_yaw_rad=3.0,
            yaw_error_anchored_deg=-1.5,
            yaw_error_aligned_deg=-1.4,
        ),
        CameraResult("c", None, 1, status="not_connected", reason="no edge"),
        CameraResult("d", None, None, status="no_image", reason="d.png missing"),
    )
    edges = (
        EdgeResult(
            "a",
            "b",
            3.1,
            k=-1,
            residual_rad=-0.02,
            weight=2.0,
            component=0,
            inliers=120,
            inlier_ratio=0.8,
            residual_tilt_deg=0.3,
            eta_sigma_deg=0.2,
        ),
        EdgeResult("b", "a", -3.1, k=None, residual_rad=None),
    )
    kwargs = dict(
        method="minimal-cycles",
        anchor="a",
        cameras=cams,
        edges=edges,
        dropped_edges=(
            DroppedEdge("a", "d", "too few inliers (12 < 30)", stage="verify", eta_rad=0.4),
            DroppedEdge("b", "d", "no matches"),
        ),
        components=(ComponentSummary(0, "a", 2, 2, 1, 0.9), ComponentSummary(1, "c", 1, 0, 0)),
        metrics=ResultMetrics(
            residual_rms_deg=1.1,
            residual_max_deg=1.2,
            W_rad2=1e-4,
            k_class_correct=True,
            num_compared=2,
        ),
        timing_s={"read": 0.01, "total": 0.5},
        config={"so2": {"method": "minimal-cycles"}},
        notes=("merged 2 edges",),
        tree="bfs",
        input="m.json",
        ground_truth="gt.yaml",
        camnet_version="0.1.0",
    )
    kwargs.update(overrides)
    return YawResult(**kwargs)


def test_round_trip_objects(tmp_path):
    r = sample_result()
    p = rio.write_result(tmp_path / "r.json", r)
    assert rio.load_result(p) == r
    assert rio.result_from_json(rio.result_to_json(r)) == r


def test_round_trip_json_of_the_example():
    data = json.loads(EXAMPLE.read_text())
    assert rio.result_to_json(rio.result_from_json(data, str(EXAMPLE))) == data


def test_json_layout_degrees_and_nulls():
    data = rio.result_to_json(sample_result())
    a, b, c, d = data["cameras"]
    assert (b["yaw_rad"], b["yaw_deg"]) == (-math.pi, -180.0)
    assert b["true_yaw_deg"] == pytest.approx(math.degrees(3.0), abs=1e-12)
    # Required keys stay as null; optional ones that are None are left out.
    assert c == {
        "id": "c",
        "yaw_rad": None,
        "yaw_deg": None,
        "component": 1,
        "status": "not_connected",
        "reason": "no edge",
    }
    assert d["component"] is None and d["status"] == "no_image"
    e0, e1 = data["edges"]
    assert e0["eta_deg"] == pytest.approx(math.degrees(3.1)) and e0["inliers"] == 120
    assert e1 == {
        "source": "b",
        "target": "a",
        "eta_rad": -3.1,
        "eta_deg": pytest.approx(math.degrees(-3.1)),
        "k": None,
        "residual_rad": None,
        "residual_deg": None,
    }
    assert data["dropped_edges"][1] == {"source": "b", "target": "d", "reason": "no matches"}
    assert data["metrics"] == {
        "residual_rms_deg": 1.1,
        "residual_max_deg": 1.2,
        "W_rad2": 1e-4,
        "k_class_correct": True,
        "num_compared": 2,
    }


def test_yaw_deg_is_half_open():
    assert CameraResult("x", -math.pi, 0).yaw_deg == -180.0
    below_pi = math.nextafter(math.pi, 0.0)
    assert CameraResult("x", below_pi, 0).yaw_deg == 179.99999999999997
    from pipeline.geometry.angles import deg_half_open

    assert deg_half_open(math.pi) == -180.0  # +pi is outside [-pi, pi): maps to -180
    assert CameraResult("x", None, 0).yaw_deg is None


def test_file_is_one_record_per_line(tmp_path):
    p = rio.write_result(tmp_path / "r.json", sample_result())
    lines = p.read_text().splitlines()
    data = json.loads(p.read_text())
    rows = [json.loads(line.rstrip(",")) for line in lines if line.startswith('  {"id":"')]
    assert rows == data["cameras"] and len(rows) == 4  # one camera record per line
    assert data["anchor"] == "a"


def test_write_refuses_non_finite_and_bad_status(tmp_path):
    r = sample_result(cameras=(CameraResult("a", float("nan"), 0),))
    with pytest.raises(SchemaError, match=r"r.json: result holds a non-finite number"):
        rio.write_result(tmp_path / "r.json", r)
    assert not (tmp_path / "r.json").exists()
    r = sample_result(cameras=(CameraResult("a", 0.0, 0, status="lost"),))
    with pytest.raises(SchemaError, match=r"r.json: at cameras\[0\].status: 'lost' is not one"):
        rio.write_result(tmp_path / "r.json", r)


def test_write_is_atomic(tmp_path, monkeypatch):
    p = tmp_path / "r.json"
    p.write_text("old content")

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(InputError, match="cannot write .*r.json: No space left"):
        rio.write_result(p, sample_result())
    assert p.read_text() == "old content"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["r.json"]  # temp file removed


def test_write_into_missing_folder_creates_it_but_not_under_a_file(tmp_path):
    assert rio.write_result(tmp_path / "nope" / "r.json", sample_result()).is_file()
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match=r"cannot write .*file/r.json"):
        rio.write_result(tmp_path / "file" / "r.json", sample_result())


def test_load_errors(tmp_path):
    with pytest.raises(InputError, match=r"missing.json: result file not found"):
        rio.load_result(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(SchemaError, match=r"bad.json: not valid JSON \(line 1, column 2"):
        rio.load_result(bad)
    data = rio.result_to_json(sample_result())
    data["cameras"][0]["yaw"] = 1.0
    bad.write_text(json.dumps(data))
    with pytest.raises(SchemaError, match=r"bad.json: at cameras\[0\]: unknown key 'yaw'"):
        rio.load_result(bad)
    data = rio.result_to_json(sample_result())
    del data["method"]
    bad.write_text(json.dumps(data))
    with pytest.raises(SchemaError, match=r"at \(top level\): 'method' is a required property"):
        rio.load_result(bad)


def test_degrees_that_disagree_with_radians_are_refused():
    data = rio.result_to_json(sample_result())
    data["cameras"][1]["yaw_deg"] = 170.0  # yaw_rad is -pi
    with pytest.raises(
        SchemaError, match=r"r.json: at cameras\[1\]: yaw_deg = 170 disagrees with yaw_rad"
    ):
        rio.result_from_json(data, "r.json")
    data = rio.result_to_json(sample_result())
    data["cameras"][1]["yaw_deg"] = 180.0  # the same angle as -180: accepted
    rio.result_from_json(data, "r.json")
    data["edges"][0]["residual_deg"] = None
    with pytest.raises(SchemaError, match=r"at edges\[0\]: residual_rad is -0.02, residual_deg"):
        rio.result_from_json(data, "r.json")


def test_camera_lookup():
    r = sample_result()
    assert r.camera("b").yaw_rad == -math.pi
    assert r.yaw_rad_by_id == {"a": 0.0, "b": -math.pi, "c": None, "d": None}
    with pytest.raises(KeyError, match=r"no camera 'z' in the result \(cameras: a, b, c, d"):
        r.camera("z")


# --- the compiled record checks agree with jsonschema -------------------------------------

_POOL = [
    None,
    True,
    False,
    0,
    -1,
    1,
    0.5,
    -0.5,
    1.0,
    2.5,
    "",
    "x",
    "estimated",
    "no_image",
    [],
    {},
    [1],
    {"a": 1},
]


@pytest.mark.parametrize("key", ["cameras", "edges", "dropped_edges", "components"])
def test_fast_validator_agrees_with_jsonschema(key):
    """fastjsonschema (the fast path of validate_records) accepts exactly what jsonschema
    accepts, record by record, over variants of every field of the sample records."""
    import fastjsonschema
    import jsonschema

    from pipeline.io.schema import load_schema

    item_schema = load_schema("result")["properties"][key]["items"]
    fast = fastjsonschema.compile({"$schema": load_schema("result")["$schema"], **item_schema})
    validator = jsonschema.Draft202012Validator(item_schema)
    bases = rio.result_to_json(sample_result())[key]
    variants = []
    for base in bases:
        variants.append(base)
        for k in list(base) + list(item_schema["properties"]):
            for v in _POOL:
                variants.append({**base, k: v})
            variants.append({kk: vv for kk, vv in base.items() if kk != k})
        variants.append({**base, "unknown": 1})
    variants += _POOL
    seen = {True: 0, False: 0}
    for v in variants:
        expected = validator.is_valid(v)
        try:
            fast(v)
            got = True
        except fastjsonschema.JsonSchemaValueException:
            got = False
        assert got == expected, v
        seen[expected] += 1
    assert seen[True] > 10 and seen[False] > 50  # both outcomes exercised


def test_fast_path_message_names_the_row_of_a_long_list(tmp_path):
    """Above the fast-path threshold, the message still names file, record and field."""
    data = rio.result_to_json(sample_result())
    row = data["edges"][0]
    data["edges"] = [dict(row) for _ in range(rio._FAST_MIN_RECORDS + 5)]
    data["edges"][203]["residual_rad"] = "x"
    with pytest.raises(
        SchemaError, match=r"r.json: at edges\[203\].residual_rad: 'x' is not of type"
    ):
        rio.result_from_json(data, "r.json")
    data["edges"][203]["residual_rad"] = 0.0
    data["cameras"][1]["status"] = "lost"
    with pytest.raises(SchemaError, match=r"r.json: at cameras\[1\].status: 'lost' is not one"):
        rio.result_from_json(data, "r.json")
    del data["metrics"]
    with pytest.raises(SchemaError, match=r"r.json: at \(top level\): 'metrics' is a required"):
        rio.result_from_json(data, "r.json")


def test_bad_record_message_names_the_row(tmp_path):
    data = rio.result_to_json(sample_result())
    data["edges"][1]["k"] = 0.5
    with pytest.raises(SchemaError, match=r"r.json: at edges\[1\].k: 0.5 is not of type"):
        rio.result_from_json(data, "r.json")
