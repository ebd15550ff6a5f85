"""Tests of pipeline/io/truth_yaws.py: the minimal truth form and ground_truth.yaml."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from pipeline.errors import InputError, SchemaError
from pipeline.io.truth_yaws import load_truth_yaws, write_truth_yaws

EXAMPLES = Path(__file__).resolve().parents[2] / "data_schema/examples"


def test_minimal_example():
    truth = load_truth_yaws(EXAMPLES / "truth_yaws.example.yaml")
    assert list(truth) == ["north", "east", "south", "west"]
    assert truth["east"] == pytest.approx(math.pi / 2, abs=1e-15)
    assert truth["south"] == -math.pi  # +pi wrapped into [-pi, pi)
    assert truth["west"] == pytest.approx(-math.pi / 2, abs=1e-15)


def test_full_ground_truth_is_accepted():
    truth = load_truth_yaws(EXAMPLES / "ground_truth.example.yaml")
    assert truth["cam_00"] == 0.0
    assert truth["cam_01"] == pytest.approx(math.radians(30.0), abs=1e-12)


def test_json_form_and_round_trip(tmp_path):
    p = tmp_path / "t.json"
    p.write_text(
        json.dumps({"cameras": [{"id": "a", "yaw_rad": 7.0}, {"id": "b", "yaw_deg": -90}]})
    )
    truth = load_truth_yaws(p)
    assert truth["a"] == pytest.approx(7.0 - 2 * math.pi, abs=1e-15)
    assert truth["b"] == pytest.approx(-math.pi / 2, abs=1e-15)
    for name in ("back.json", "back.yaml"):
        back = load_truth_yaws(write_truth_yaws(tmp_path / name, truth, comment="x"))
        assert back == truth


@pytest.mark.parametrize(
    ("content", "error", "message"),
    [
        ("cameras: []\n", SchemaError, r"t.yaml: at cameras: \[\] should be non-empty"),
        (
            "cameras: [{id: a}]\n",
            SchemaError,
            r"t.yaml: at cameras\[0\]: .* is not valid under any of the given schemas",
        ),
        (
            "cameras: [{id: a, yaw_deg: 1, yaw_rad: 0.1}]\n",
            SchemaError,
            r"t.yaml: at cameras\[0\]",
        ),
        ("camera: []\n", SchemaError, r"unknown key 'camera'; allowed keys: cameras, comment"),
        (
            "cameras: [{id: a, yaw_deg: 1}, {id: a, yaw_deg: 2}]\n",
            InputError,
            r"t.yaml: cameras\[1\]: camera id 'a' is given twice",
        ),
        ("cameras: [unclosed\n", SchemaError, r"t.yaml: not valid YAML \("),
        # Extra keys make it the full ground_truth form, checked by its own schema.
        (
            "cameras: [{id: a, yaw_deg: 1, tilt_deg: 3}]\n",
            SchemaError,
            r"t.yaml: at \(top level\): 'pairs' is a required property",
        ),
    ],
)
def test_bad_truth_messages(tmp_path, content, error, message):
    p = tmp_path / "t.yaml"
    p.write_text(content)
    with pytest.raises(error, match=message):
        load_truth_yaws(p)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"gt.yaml: ground-truth file not found"):
        load_truth_yaws(tmp_path / "gt.yaml")
