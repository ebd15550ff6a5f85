"""pipeline/io/columnar.py: .npz measurements and results, round trips and errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.errors import InputError, SchemaError
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io import columnar
from pipeline.io.measurements import load_measurements, write_measurements
from pipeline.io.results import EdgeResult, load_result, result_to_json, write_result

from .test_io_results import sample_result


def _graph() -> MeasurementGraph:
    rng = np.random.default_rng(1)
    s = np.array([0, 1, 2, 3, 0], np.int32)
    t = np.array([1, 2, 3, 0, 2], np.int32)
    return MeasurementGraph(
        ("a", "b", "c", "d", "lonely"), s, t, rng.uniform(-np.pi, np.pi, 5), rng.uniform(1, 2, 5)
    )


def test_measurements_round_trip_equals_json(tmp_path):
    g = _graph()
    write_measurements(tmp_path / "m.npz", g)
    write_measurements(tmp_path / "m.json", g)
    gz, iz = load_measurements(tmp_path / "m.npz")
    gj, ij = load_measurements(tmp_path / "m.json")
    assert gz.camera_ids == gj.camera_ids == g.camera_ids  # the isolated camera is kept
    for name in ("source", "target", "eta_rad", "weight"):
        np.testing.assert_array_equal(getattr(gz, name), getattr(g, name))
        np.testing.assert_array_equal(getattr(gz, name), getattr(gj, name))
    assert gz.anchor == gj.anchor == 0
    assert [str(n) for n in iz.notes] == [str(n).replace("m.json", "m.npz") for n in ij.notes]


def _save(tmp_path, **arrays):
    p = tmp_path / "m.npz"
    np.savez(p, **arrays)
    return p


def _base():
    return dict(
        format=np.array("camnet.measurements"),
        cameras=np.array(["a", "b", "c"]),
        source=np.array([0, 1]),
        target=np.array([1, 2]),
        eta_rad=np.array([0.1, -0.2]),
    )


@pytest.mark.parametrize(
    "change, message",
    [
        ({"format": np.array("camnet.result")}, r"m.npz: at format: expected the string"),
        ({"target": np.array([1, 3])}, r"m.npz: at target\[1\]: index 3 is not one of the 3"),
        ({"source": np.array([0.0, 1.0])}, r"m.npz: at source: expected integer values"),
        ({"eta_rad": np.array([0.1])}, r"m.npz: at eta_rad: 1 values, expected 2"),
        ({"cameras": np.array(["a", "", "c"])}, r"m.npz: at cameras\[1\]: empty camera id"),
        ({"eta_deg": np.array([1.0, 2.0])}, r"m.npz: both eta_rad and eta_deg"),
        ({"extra": np.array([1])}, r"m.npz: at extra: unknown array; allowed arrays: anchor"),
    ],
)
def test_measurement_archive_errors_name_file_and_array(tmp_path, change, message):
    p = _save(tmp_path, **{**_base(), **change})
    with pytest.raises(SchemaError, match=message):
        load_measurements(p)


def test_measurement_values_checked_as_for_json(tmp_path):
    p = _save(tmp_path, **{**_base(), "eta_rad": np.array([0.1, 90.0])})
    with pytest.raises(InputError, match=r"m.npz: edges\[1\] \('b' -> 'c'\): eta_rad"):
        load_measurements(p)
    with pytest.raises(InputError, match=r"not a readable .npz archive"):
        (tmp_path / "x.npz").write_text("no zip")
        load_measurements(tmp_path / "x.npz")


def test_result_round_trip(tmp_path):
    r = sample_result()
    r = dataclasses.replace(r, edges=(*r.edges, EdgeResult("a", "c", 0.5, None, None)))
    columnar.write_result_npz(tmp_path / "r.npz", r)
    back = columnar.load_result_npz(tmp_path / "r.npz")
    assert result_to_json(back) == result_to_json(r)
    write_result(tmp_path / "r.json", r)
    assert result_to_json(load_result(tmp_path / "r.json")) == result_to_json(back)


def test_result_archive_refuses_non_finite(tmp_path):
    r = sample_result()
    bad = dataclasses.replace(r, edges=(dataclasses.replace(r.edges[0], eta_rad=np.nan),))
    with pytest.raises(SchemaError, match=r"r.npz: result holds a non-finite edge eta_rad"):
        columnar.write_result_npz(tmp_path / "r.npz", bad)
    assert not (tmp_path / "r.npz").exists()


def test_estimate_npz_in_and_out_gives_the_json_yaws(tmp_path):
    from pipeline.stages.estimate_file import estimate_file as run_estimate

    src = "configs/examples/measurements_grid4.json"
    g, _ = load_measurements(src)
    write_measurements(tmp_path / "m.npz", g)
    rj = run_estimate(src, tmp_path / "r.json")
    rz = run_estimate(tmp_path / "m.npz", tmp_path / "r.npz")
    back = columnar.load_result_npz(tmp_path / "r.npz")
    yj = [c.yaw_rad for c in load_result(tmp_path / "r.json").cameras]
    assert [c.yaw_rad for c in rz.cameras] == [c.yaw_rad for c in back.cameras] == yj
    assert [c.yaw_rad for c in rj.cameras] == yj
    assert [e.k for e in back.edges] == [e.k for e in rj.edges]


def test_npz_edge_ends_are_indices_and_messages_name_the_ids(tmp_path):
    """The reader hands build_graph the index arrays (graph.build.IdsByIndex), and a bad
    edge is still named by its camera ids."""
    from pipeline.graph.build import IdsByIndex

    rec = columnar.read_measurements_npz(_save(tmp_path, **_base()))
    assert isinstance(rec.source, IdsByIndex) and rec.source.cameras is rec.cameras
    assert list(rec.source) == ["a", "b"] and list(rec.target) == ["b", "c"]
    p = _save(tmp_path, **dict(_base(), target=np.array([1, 1])))
    with pytest.raises(InputError, match=r"edges\[1\] \('b' -> 'b'\): self-loop"):
        load_measurements(p)
