"""Tests of pipeline/io/measurements.py: JSON and CSV reading, writing, round trips."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.errors import InputError, SchemaError
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io import measurements as mio
from pipeline.io.schema import validate


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def jwrite(tmp_path, data, name="m.json"):
    return write(tmp_path, name, json.dumps(data))


def random_graph(rng, n=12, m=30) -> MeasurementGraph:
    s = rng.integers(0, n, m)
    t = (s + rng.integers(1, n, m)) % n
    return MeasurementGraph(
        camera_ids=tuple(f"cam {i}" for i in range(n)),  # a space, to exercise quoting
        source=s.astype(np.int32),
        target=t.astype(np.int32),
        eta_rad=rng.uniform(-np.pi, np.pi, m),
        weight=rng.uniform(0.1, 3.0, m),
        anchor=0,
    )


def assert_same_graph(a: MeasurementGraph, b: MeasurementGraph):
    assert a.camera_ids == b.camera_ids and a.anchor == b.anchor
    for name in ("source", "target", "eta_rad", "weight"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


# --- JSON --------------------------------------------------------------------------------


def test_json_minimal_file(tmp_path):
    p = jwrite(tmp_path, {"edges": [{"source": "b", "target": "a", "eta_rad": 0.5}]})
    g, info = mio.load_measurements(p)
    assert g.camera_ids == ("b", "a") and g.anchor == 0
    assert g.eta_rad.tolist() == [0.5] and g.weight.tolist() == [1.0]


def test_json_full_file_and_anchor_override(tmp_path):
    data = {
        "comment": "hand made",
        "cameras": ["a", "b", "c"],
        "anchor": "b",
        "edges": [
            {"source": "a", "target": "b", "eta_rad": 0.5, "weight": 2},
            {"source": "b", "target": "c", "eta_rad": -0.25},
        ],
    }
    p = jwrite(tmp_path, data)
    g, _ = mio.load_measurements(p)
    assert g.anchor == 1 and g.weight.tolist() == [2.0, 1.0]
    g, _ = mio.load_measurements(p, anchor="c")
    assert g.anchor == 2


def test_json_degrees(tmp_path):
    p = jwrite(tmp_path, {"edges": [{"source": "a", "target": "b", "eta_deg": 90}]})
    g, _ = mio.load_measurements(p)
    assert g.eta_rad[0] == pytest.approx(math.pi / 2, abs=1e-15)


def test_json_degrees_out_of_range_quotes_degrees(tmp_path):
    p = jwrite(tmp_path, {"edges": [{"source": "a", "target": "b", "eta_deg": 270}]})
    with pytest.raises(InputError, match=r"edges\[0\] \('a' -> 'b'\): eta_deg = 270 is outside"):
        mio.load_measurements(p)


def test_json_degrees_given_as_radians_names_the_edge(tmp_path):
    data = {
        "edges": [
            {"source": "a", "target": "b", "eta_rad": 0.1},
            {"source": "b", "target": "c", "eta_rad": 45.0},
        ]
    }
    with pytest.raises(
        InputError,
        match=r"m.json: edges\[1\] \('b' -> 'c'\): eta_rad = 45 is outside \[-pi, pi\]; it is "
        r"most likely in degrees",
    ):
        mio.load_measurements(jwrite(tmp_path, data))


@pytest.mark.parametrize(
    ("edge", "message"),
    [
        (
            {"source": "a", "target": "b", "eta_rad": 0.1, "eta_deg": 5},
            r"m.json: at edges\[1\]: give eta_rad or eta_deg, not both",
        ),
        (
            {"source": "a", "target": "b"},
            r"m.json: at edges\[1\]: no angle: give eta_rad \(radians, \[-pi, pi\]\) or eta_deg",
        ),
        (
            {"source": "a", "target": "b", "eta_rad": 0.1, "sigma": 1},
            r"m.json: at edges\[1\]: unknown key 'sigma'; allowed keys: eta_deg, eta_rad, "
            r"source, target, weight",
        ),
        (
            {"source": "a", "target": "b", "eta_rad": "0.1"},
            r"m.json: at edges\[1\].eta_rad: '0.1' is not of type 'number'",
        ),
        (
            {"source": "a", "target": "b", "eta_rad": True},
            r"m.json: at edges\[1\].eta_rad: True is not of type 'number'",
        ),
        (
            {"source": "", "target": "b", "eta_rad": 0.1},
            r"m.json: at edges\[1\].source: '' should be non-empty",
        ),
        (
            {"source": 3, "target": "b", "eta_rad": 0.1},
            r"m.json: at edges\[1\].source: 3 is not of type 'string'",
        ),
        (
            {"source": "a", "target": "b", "eta_rad": 0.1, "weight": None},
            r"m.json: at edges\[1\].weight: None is not of type 'number'",
        ),
        ([1, 2], r"m.json: at edges\[1\]: \[1, 2\] is not of type 'object'"),
    ],
)
def test_json_bad_edge_messages(tmp_path, edge, message):
    data = {"edges": [{"source": "a", "target": "b", "eta_rad": 0.0}, edge]}
    with pytest.raises(SchemaError, match=message):
        mio.load_measurements(jwrite(tmp_path, data))
    # The same message on the fast path (a long file: compiled by fastjsonschema), and
    # both libraries refuse the edge.
    long = {"edges": [data["edges"][0]] * 300 + [edge]}
    with pytest.raises(SchemaError, match=message.replace(r"edges\[1\]", r"edges\[300\]")):
        mio.load_measurements(jwrite(tmp_path, long))
    with pytest.raises(SchemaError):
        validate(data, "measurements", "m.json")
    with pytest.raises(SchemaError):
        validate(data, "measurements", "m.json", fast=True)


def test_fast_edge_check_accepts_what_the_schema_accepts():
    for edge in [
        {"source": "a", "target": "b", "eta_rad": 0},
        {"source": "a", "target": "b", "eta_deg": -3.5, "weight": 2},
        {"source": "a", "target": "a", "eta_rad": 9.0, "weight": -1},  # values: build_graph
    ]:
        validate({"edges": [edge]}, "measurements", "m.json", fast=True)
        validate({"edges": [edge]}, "measurements", "m.json")


def test_json_top_level_errors(tmp_path):
    with pytest.raises(SchemaError, match=r"m.json: at \(top level\): 'edges' is a required"):
        mio.load_measurements(jwrite(tmp_path, {"cameras": ["a"]}))
    with pytest.raises(SchemaError, match=r"unknown key 'edge'; allowed keys: anchor, cameras"):
        mio.load_measurements(jwrite(tmp_path, {"edge": []}))
    with pytest.raises(SchemaError, match=r"m.json: at cameras\[1\]: 5 is not of type 'string'"):
        mio.load_measurements(jwrite(tmp_path, {"cameras": ["a", 5], "edges": []}))


def test_json_mixed_units_refused(tmp_path):
    data = {
        "edges": [
            {"source": "a", "target": "b", "eta_rad": 0.1},
            {"source": "b", "target": "c", "eta_deg": 5.0},
        ]
    }
    with pytest.raises(SchemaError, match=r"edges mix eta_rad \(edges\[0\]\) and eta_deg"):
        mio.load_measurements(jwrite(tmp_path, data))


def test_json_not_json(tmp_path):
    p = write(tmp_path, "m.json", '{"edges": [}')
    with pytest.raises(SchemaError, match=r"m.json: not valid JSON \(line 1, column 12"):
        mio.load_measurements(p)


def test_json_empty_graph(tmp_path):
    with pytest.raises(InputError, match=r"m.json: no cameras"):
        mio.load_measurements(jwrite(tmp_path, {"edges": []}))
    with pytest.raises(InputError, match=r"m.json: no edges: 2 cameras"):
        mio.load_measurements(jwrite(tmp_path, {"cameras": ["a", "b"], "edges": []}))


def test_missing_file_and_bad_suffix(tmp_path):
    with pytest.raises(InputError, match=r"nope.json: measurements file not found"):
        mio.load_measurements(tmp_path / "nope.json")
    with pytest.raises(InputError, match=r"m.txt: unknown measurements file format '.txt'; use"):
        mio.load_measurements(write(tmp_path, "m.txt", ""))


def test_json_round_trip(tmp_path, rng):
    g = random_graph(rng)
    g = MeasurementGraph(g.camera_ids, g.source, g.target, g.eta_rad, g.weight, anchor=3)
    p = mio.write_measurements(tmp_path / "out.json", g, comment="test")
    data = json.loads(p.read_text())
    validate(data, "measurements", str(p))
    assert data["comment"] == "test" and data["anchor"] == "cam 3"
    back = mio.measurements_from_json(data, str(p))
    assert back.cameras == g.camera_ids and back.anchor == "cam 3"
    np.testing.assert_array_equal(back.eta_rad, g.eta_rad)
    np.testing.assert_array_equal(back.weight, g.weight)
    assert [g.camera_ids.index(s) for s in back.source] == g.source.tolist()
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left no temporary file


# --- CSV ---------------------------------------------------------------------------------


def test_csv_basic(tmp_path):
    p = write(tmp_path, "m.csv", "source,target,eta_rad,weight\nb,a,0.5,2\na,c,-1.25,\n")
    g, _ = mio.load_measurements(p)
    assert g.camera_ids == ("b", "a", "c") and g.anchor == 0
    assert g.source.tolist() == [0, 1] and g.target.tolist() == [1, 2]
    assert g.eta_rad.tolist() == [0.5, -1.25] and g.weight.tolist() == [2.0, 1.0]


def test_csv_columns_in_any_order_comments_bom_semicolons_degrees(tmp_path):
    text = "\ufeff# exported\n\neta_deg; target ;source\n90;b;a\n# mid\n-45;c;b\n"
    g, _ = mio.load_measurements(write(tmp_path, "m.csv", text))
    assert g.camera_ids == ("a", "b", "c")
    np.testing.assert_allclose(g.eta_rad, [math.pi / 2, -math.pi / 4], atol=1e-15)


def test_csv_quoted_ids(tmp_path):
    p = write(tmp_path, "m.csv", 'source,target,eta_rad\n"cam, 1",cam2,0.1\n')
    g, _ = mio.load_measurements(p)
    assert g.camera_ids == ("cam, 1", "cam2")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", r"m.csv: empty file: no header line source,target,eta_rad\[,weight\]"),
        ("a,b,0.5\n", r"m.csv: line 1: no header line; the first line must name the columns"),
        (
            "source,target,eta,weight\n",
            r"m.csv: line 1: unknown column 'eta'; allowed columns: source, target, eta_rad or",
        ),
        ("source,eta_rad\n", r"m.csv: line 1: missing column 'target'"),
        ("source,target,weight\n", r"m.csv: line 1: no angle column; give one of eta_rad"),
        ("source,target,eta_rad,eta_deg\n", r"line 1: both eta_rad and eta_deg; give one of"),
        ("source,target,eta_rad,eta_rad\n", r"m.csv: line 1: column 'eta_rad' appears twice"),
        (
            "source,target,eta_rad\na,b,0.1\na,c\n",
            r"m.csv: line 3: 2 fields, the header has 3 \(source,target,eta_rad\)",
        ),
        ("source,target,eta_rad\na,b,abc\n", r"m.csv: line 2: eta_rad 'abc' is not a number"),
        ("source,target,eta_rad,weight\na,b,0.1,x\n", r"line 2: weight 'x' is not a number"),
        ("source,target,eta_rad\n ,b,0.1\n", r"m.csv: line 2: empty source camera id"),
        ("source,target,eta_rad\n", r"m.csv: no cameras"),
    ],
)
def test_csv_bad_input_messages(tmp_path, text, message):
    with pytest.raises(InputError, match=message):
        mio.load_measurements(write(tmp_path, "m.csv", text))


def test_csv_value_errors_name_the_line(tmp_path):
    text = "source,target,eta_rad,weight\na,b,0.1,1\n\nb,c,30,1\nc,a,0.1,0\n"
    with pytest.raises(InputError, match=r"m.csv: line 4 \('b' -> 'c'\): eta_rad = 30 .*degrees"):
        mio.load_measurements(write(tmp_path, "m.csv", text))
    text = "source,target,eta_rad\na,b,0.1\nb,b,0.2\n"
    with pytest.raises(InputError, match=r"m.csv: line 3 \('b' -> 'b'\): self-loop"):
        mio.load_measurements(write(tmp_path, "m.csv", text))


def test_csv_round_trip(tmp_path, rng):
    g = random_graph(rng)
    # Reorder cameras by appearance, as a CSV reader sees them, so the round trip is exact.
    order = list(dict.fromkeys(np.stack([g.source, g.target], 1).reshape(-1).tolist()))
    assert len(order) == g.num_cameras
    remap = np.empty(g.num_cameras, np.int32)
    remap[order] = np.arange(len(order))
    g = MeasurementGraph(
        tuple(g.camera_ids[k] for k in order),
        remap[g.source],
        remap[g.target],
        g.eta_rad,
        g.weight,
        anchor=0,
    )
    p = mio.write_measurements(tmp_path / "out.csv", g)
    assert p.read_text().splitlines()[0] == "source,target,eta_rad,weight"
    back = mio.read_measurements(p)
    assert back.lines.tolist() == list(range(2, g.num_edges + 2))
    np.testing.assert_array_equal(back.eta_rad, g.eta_rad)  # repr floats: exact
    np.testing.assert_array_equal(back.weight, g.weight)
    from pipeline.graph.build import build_graph

    g2, _ = build_graph(back)
    # Duplicates in the random graph are merged on reading: compare with the merged input.
    g1, _ = build_graph(mio.measurements_from_json(mio.measurements_to_json(g)))
    assert_same_graph(g1, g2)


def test_csv_writer_warns_about_lost_anchor(tmp_path, caplog):
    g = MeasurementGraph(
        ("a", "b", "c"),
        np.array([0], np.int32),
        np.array([1], np.int32),
        np.array([0.1]),
        np.array([1.0]),
        anchor=1,
    )
    mio.write_measurements(tmp_path / "x.csv", g)
    text = caplog.text
    assert "CSV output drops 1 camera(s) without edges" in text
    assert "cannot name the anchor 'b'" in text


def test_nan_and_infinity_in_files(tmp_path):
    p = write(tmp_path, "m.json", '{"edges": [{"source": "a", "target": "b", "eta_rad": NaN}]}')
    with pytest.raises(InputError, match=r"m.json: edges\[0\] \('a' -> 'b'\): eta_rad is nan"):
        mio.load_measurements(p)
    p = write(tmp_path, "m.csv", "source,target,eta_rad,weight\na,b,0.1,1\nb,c,0.2,inf\n")
    with pytest.raises(InputError, match=r"m.csv: line 3 \('b' -> 'c'\): weight = inf; weights"):
        mio.load_measurements(p)
