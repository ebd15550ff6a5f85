"""ground_truth.yaml: conventions, consistency checks with messages, round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from pipeline.errors import InputError, SchemaError
from pipeline.io.ground_truth import (
    ground_truth_camera,
    ground_truth_from_mapping,
    ground_truth_to_mapping,
    load_ground_truth,
    write_ground_truth,
)
from pipeline.io.schema import SCHEMA_DIR, validate
from pipeline.scene.ground_truth import GroundTruth, GroundTruthPair


def _gt():
    return GroundTruth(
        cameras=(
            ground_truth_camera("a", yaw_rad=0.0, position_m=[0, 0, 3], tilt_rad=0.0, roll_rad=0.0),
            ground_truth_camera(
                "b",
                yaw_rad=math.radians(90),
                position_m=[5, 0, 2],
                tilt_rad=math.radians(30),
                roll_rad=math.radians(5),
            ),
            ground_truth_camera(
                "c", yaw_rad=-math.pi, position_m=[0, 5, 4], tilt_rad=0.2, roll_rad=-0.1
            ),
        ),
        pairs=(GroundTruthPair("a", "b", 0.25), GroundTruthPair("b", "c", 0.5)),
    )


def test_hand_worked_poses():
    gt = _gt()
    # Level camera, yaw 0: optical axis along +x, image right along -y, image down along -z.
    np.testing.assert_allclose(
        gt["a"].R_world_from_cam, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-15
    )
    # Yaw 90, tilt 30 down: optical axis (0, cos 30, -sin 30).
    axis = gt["b"].R_world_from_cam[:, 2]
    np.testing.assert_allclose(axis, [0.0, math.cos(math.radians(30)), -0.5], atol=1e-12)
    assert gt.yaw_rad("c") == -math.pi  # wrapped into [-pi, pi)


def test_round_trip_and_yaw_by_id(tmp_path):
    gt = _gt()
    path = write_ground_truth(tmp_path / "ground_truth.yaml", gt, anchor="a")
    data = yaml.safe_load(path.read_text())
    validate(data, "ground_truth", str(path))
    assert data["cameras"][2]["yaw_deg"] == -180.0 and data["anchor"] == "a"
    back = load_ground_truth(path)
    assert back.ids == ("a", "b", "c") and back.source == path
    for name, yaw in gt.yaw_rad_by_id.items():
        assert back.yaw_rad_by_id[name] == pytest.approx(yaw, abs=1e-14)
    for x, y in zip(gt.cameras, back.cameras, strict=True):
        np.testing.assert_allclose(y.R_world_from_cam, x.R_world_from_cam, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(y.position_m, x.position_m)
    assert back.pairs == gt.pairs


def test_example_file_loads():
    gt = load_ground_truth(SCHEMA_DIR / "examples" / "ground_truth.example.yaml")
    assert gt.ids == ("cam_00", "cam_01")
    assert math.degrees(gt.yaw_rad("cam_01")) == pytest.approx(30.0, abs=1e-9)


def _bad(mutate):
    data = yaml.safe_load(yaml.safe_dump(ground_truth_to_mapping(_gt())))
    mutate(data)
    return data


@pytest.mark.parametrize(
    "mutate, error, match",
    [
        (
            lambda d: d["cameras"][1].update(yaw_deg=91.0),
            InputError,
            r"gt\.yaml: camera 'b' \(cameras\[1\]\): R_world_from_cam differs from Rz\(yaw\)",
        ),
        (lambda d: d["cameras"][1].update(roll_deg=-5.0), InputError, r"camera 'b'.*differs"),
        (
            lambda d: d["cameras"][0].update(R_world_from_cam=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]),
            InputError,
            r"camera 'a'.*not a rotation",
        ),
        (lambda d: d["cameras"][2].update(id="a"), InputError, r"id 'a' is used twice"),
        (
            lambda d: d["pairs"].append({"source": "a", "target": "q", "overlap": 0.1}),
            InputError,
            r"pairs\[2\]: target 'q' is not a camera id; known: a, b, c",
        ),
        (
            lambda d: d["pairs"].append({"source": "c", "target": "b", "overlap": 0.1}),
            InputError,
            r"pairs\[2\]: pair 'c'-'b' is listed twice",
        ),
        (
            lambda d: d["pairs"].append({"source": "c", "target": "c", "overlap": 0.1}),
            InputError,
            r"pairs\[2\]: source and target are both 'c'",
        ),
        (lambda d: d["pairs"][0].update(overlap=1.5), SchemaError, r"at pairs\[0\]\.overlap"),
        (lambda d: d["cameras"][0].update(yaw_deg=180.0), SchemaError, r"at cameras\[0\]\.yaw_deg"),
        (
            lambda d: d["cameras"][0].update(heading=1),
            SchemaError,
            r"at cameras\[0\]: unknown key 'heading'; allowed keys: R_world_from_cam, id, ",
        ),
        (lambda d: d.pop("pairs"), SchemaError, r"'pairs' is a required property"),
    ],
)
def test_bad_ground_truth_is_refused(mutate, error, match):
    with pytest.raises(error, match=match):
        ground_truth_from_mapping(_bad(mutate), source="gt.yaml")


def test_unreadable_file(tmp_path):
    with pytest.raises(InputError, match=r"cannot read ground truth file"):
        load_ground_truth(tmp_path / "missing.yaml")
    with pytest.raises(KeyError, match=r"unknown camera id 'z'; known: a, b, c"):
        _gt().yaw_rad("z")
