"""pipeline/io/json_codec.py: orjson output reads back to exactly what the json module writes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.errors import SchemaError
from pipeline.io import json_codec

from .test_io_results import sample_result


def _awkward_floats() -> list[float]:
    rng = np.random.default_rng(3)
    x = rng.standard_normal(2000) * 10.0 ** rng.integers(-30, 30, 2000)
    return [*x.tolist(), 0.0, -0.0, 5e-324, 1e-5, 1e-7, 1e16, 1.7976931348623157e308, math.pi]


def test_records_equal_the_json_modules_bit_for_bit():
    from pipeline.io.results import result_to_json

    data = result_to_json(sample_result())
    data["rows"] = [{"x": v, "s": "a,\"b\": c", "n": i} for i, v in enumerate(_awkward_floats())]
    ours = json.loads(json_codec.dumps_records(data))
    theirs = json.loads(json.dumps(data, allow_nan=False))
    assert ours == theirs
    # Equality of floats compares values; the bits too (the sign of -0.0 included).
    got = [r["x"] for r in ours["rows"]]
    assert [v.hex() for v in got] == [v.hex() for v in _awkward_floats()]


def test_one_record_per_line():
    text = json_codec.dumps_records({"a": 1, "rows": [{"x": 1.5}, {"x": -2}]}).decode()
    lines = text.splitlines()
    assert lines[3:5] == ['  {"x":1.5},', '  {"x":-2}']


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_refused_like_the_json_module(bad):
    with pytest.raises(ValueError):
        json.dumps({"v": bad}, allow_nan=False)
    with pytest.raises(ValueError, match="not JSON compliant"):
        json_codec.dumps_records({"rows": [{"x": 1.0}, {"x": bad}]})
    with pytest.raises(ValueError, match="not JSON compliant"):
        json_codec.dumps_records({"m": {"deep": [1.0, bad]}})
    with pytest.raises(ValueError, match="not JSON compliant"):
        json_codec.dumps_records({"rows": [{"x": {"y": [bad]}}]})


def test_large_finite_values_are_not_mistaken_for_overflow():
    big = 1.7976931348623157e308
    text = json_codec.dumps_records({"rows": [{"x": big}, {"x": big}]})  # their sum overflows
    assert json.loads(text)["rows"][1]["x"] == big


def test_loads_errors_name_the_file():
    with pytest.raises(SchemaError, match=r"^m.json: not valid JSON \(line 2, column 1: "):
        json_codec.loads(b'{"a": 1,\n}', "m.json")
    with pytest.raises(SchemaError, match=r"^m.json: not valid JSON \(not UTF-8"):
        json_codec.loads(b'{"a": "\xff"}', "m.json")
    # NaN tokens (Python's json writes them) are read, for the checks after parsing.
    assert math.isnan(json_codec.loads(b'{"a": NaN}', "m.json")["a"])
