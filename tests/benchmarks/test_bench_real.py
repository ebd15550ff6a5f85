"""Tests of ``benchmarks/real.py``: the COLMAP-to-camnet yaw conversion, the edge z
statistics, the offset alignment, finding the data, and the smallest real set end to end."""

from __future__ import annotations

import argparse
import csv
import json
import math

import numpy as np
import pytest

from benchmarks import real
from benchmarks.real import (
    CAMNET_COLUMNS,
    aligned_yaw_errors_deg,
    colmap_yaws_from_rotations,
    edge_z_statistics,
    find_realdata,
    find_sets,
)
from pipeline.geometry.angles import wrap
from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
from pipeline.geometry.rotation import rot_x, rot_y, rot_z


def _random_network(rng, n):
    """True yaws, gravities and ``R_world_from_cam = Rz(theta) G`` of ``n`` cameras."""
    theta = rng.uniform(-math.pi, math.pi, n)
    G = np.array(
        [
            level_from_cam_from_tilt_roll(rng.uniform(-0.4, 0.6), rng.uniform(-0.2, 0.2))
            for _ in range(n)
        ]
    )
    down = np.einsum("nji,j->ni", G, [0.0, 0.0, -1.0])  # d_v = G_v^T (0, 0, -1)
    R_world_from_cam = np.array([rot_z(t) @ g for t, g in zip(theta, G, strict=True)])
    return theta, down, R_world_from_cam


def test_colmap_yaws_exact_in_glomap_world():
    """COLMAP's gravity-aligned world (down = +y, ``P = Rx(90 deg)`` from ours): the smallest
    rotation back to z up is ``P^T`` itself, so the yaws come back exactly, no offset."""
    rng = np.random.default_rng(11)
    theta, down, R_wc = _random_network(rng, 7)
    P = rot_x(math.pi / 2)  # colmap_world_from_world
    assert np.allclose(P @ [0.0, 0.0, -1.0], [0.0, 1.0, 0.0])
    R_cam_from_colmap = np.array([(P @ r).T for r in R_wc])
    got = colmap_yaws_from_rotations(R_cam_from_colmap, down)
    assert np.allclose(got.down_world, [0.0, 1.0, 0.0], atol=1e-12)
    assert np.allclose(got.world_from_colmap, P.T, atol=1e-12)
    assert np.max(np.abs(wrap(got.yaw_rad - theta))) < 1e-12
    assert np.max(got.tilt_disagreement_rad) < 1e-7


def test_colmap_yaws_any_world_frame_one_offset():
    """Any rotation of COLMAP's world changes the yaws by one common offset only."""
    rng = np.random.default_rng(12)
    theta, down, R_wc = _random_network(rng, 9)
    P = rot_z(0.7) @ rot_y(2.1) @ rot_x(-0.4)
    got = colmap_yaws_from_rotations(np.array([(P @ r).T for r in R_wc]), down)
    d = wrap(got.yaw_rad - theta)
    assert np.max(np.abs(wrap(d - d[0]))) < 1e-12
    errs = aligned_yaw_errors_deg(dict(enumerate(got.yaw_rad)), dict(enumerate(theta)), None)
    assert max(abs(e) for e in errs.values()) < 1e-9


def test_colmap_yaws_one_camera_off_by_known_yaw():
    """Camera 2 turned by delta about the vertical: with c the circular mean of (delta, 0,
    ..., 0), its aligned error is delta - c and every other camera's is -c (c ~ delta / N)."""
    rng = np.random.default_rng(13)
    n, delta = 6, math.radians(3.0)
    theta, down, R_wc = _random_network(rng, n)
    R_wc[2] = rot_z(delta) @ R_wc[2]
    P = rot_x(math.pi / 2)
    got = colmap_yaws_from_rotations(np.array([(P @ r).T for r in R_wc]), down)
    assert np.max(got.tilt_disagreement_rad) < 1e-7
    errs = aligned_yaw_errors_deg(dict(enumerate(got.yaw_rad)), dict(enumerate(theta)))
    c = math.atan2(math.sin(delta), math.cos(delta) + n - 1)
    assert errs[2] == pytest.approx(math.degrees(delta - c), abs=1e-9)
    for v in (0, 1, 3, 4, 5):
        assert errs[v] == pytest.approx(-math.degrees(c), abs=1e-9)
    assert math.degrees(c) == pytest.approx(3.0 / n, rel=1e-3)  # 2.5e-4 off at 3 deg


def test_colmap_yaws_pin_references_convention():
    """benchmarks/references.py: a level camera of yaw theta in GLOMAP's world has
    ``R_cam_from_world = Ry(theta)``; the conversion returns theta plus one offset."""
    th = np.array([0.0, 0.3, -1.2, 2.9])
    R = np.array([rot_y(t) for t in th])
    got = colmap_yaws_from_rotations(R, np.tile([0.0, 1.0, 0.0], (4, 1)))
    assert np.allclose(wrap(got.yaw_rad - got.yaw_rad[0]), wrap(th), atol=1e-12)


def test_colmap_yaws_disagreeing_gravity_is_measured():
    """A COLMAP rotation tilted away from the stated gravity shows in tilt_disagreement."""
    rng = np.random.default_rng(14)
    theta, down, R_wc = _random_network(rng, 5)
    R_wc[0] = rot_x(math.radians(2.0)) @ R_wc[0]
    got = colmap_yaws_from_rotations(np.array([r.T for r in R_wc]), down)
    tilt_deg = np.degrees(got.tilt_disagreement_rad)
    # The fitted down is the mean of the five, so camera 0 is off by about 2 * 4/5 deg.
    assert 1.4 < tilt_deg[0] < 1.8
    assert np.all(tilt_deg[1:] < 0.5)


def test_colmap_yaws_bad_shapes():
    with pytest.raises(ValueError, match="expected R_cam_from_world"):
        colmap_yaws_from_rotations(np.eye(3), np.array([0.0, 1.0, 0.0]))


def test_edge_z_statistics_hand_case():
    """Four edges with typed-in errors and sigmas; one without truth, one without sigma."""
    truth = {"a": 0.0, "b": 0.2, "c": -3.0}
    edges = [
        # eta - (theta_s - theta_t) = +0.001 rad, sigma 0.001 rad: z = +1
        {"source": "a", "target": "b", "eta_rad": -0.2 + 0.001, "eta_sigma_rad": 0.001},
        # across the +-pi cut: theta_b - theta_c = 3.2 wraps to 3.2 - 2 pi; error -0.004, z -2
        {
            "source": "b",
            "target": "c",
            "eta_rad": 3.2 - 2 * math.pi - 0.004,
            "eta_sigma_deg": math.degrees(0.002),
        },
        # error 0.07 rad with sigma 0.01: z = +7
        {"source": "c", "target": "a", "eta_rad": -3.0 + 0.07, "eta_sigma_rad": 0.01},
        {"source": "a", "target": "x", "eta_rad": 0.0, "eta_sigma_rad": 0.01},  # no truth
        {"source": "a", "target": "c", "eta_rad": 3.0, "eta_sigma_rad": 0.0},  # no sigma
    ]
    s = edge_z_statistics(edges, truth, worst=2)
    assert s.num_edges == 3
    assert s.z_std == pytest.approx(math.sqrt((1 + 4 + 49) / 3), rel=1e-9)
    assert s.z_median_abs == pytest.approx(2.0, rel=1e-9)
    assert s.num_abs_over_5 == 1
    assert [w[:2] for w in s.worst] == [("c", "a"), ("b", "c")]
    assert s.worst[0][2] == pytest.approx(7.0, rel=1e-9)
    assert s.worst[1][2] == pytest.approx(-2.0, rel=1e-9)
    assert s.worst[0][3] == pytest.approx(math.degrees(0.07), rel=1e-9)
    assert "c-a z=+7.0" in s.worst_text()


def test_edge_z_statistics_gaussian_against_theory():
    """z drawn as N(0, 1): std 1 and median |z| 0.6745; 4000 edges give a standard error of
    about 0.011 on the std and 0.016 on the median, so the bands are 4 standard errors."""
    rng = np.random.default_rng(15)
    n = 4000
    sig = rng.uniform(0.001, 0.02, n)
    truth = {str(i): float(rng.uniform(-3, 3)) for i in range(n + 1)}
    edges = [
        {
            "source": str(i),
            "target": str(i + 1),
            "eta_rad": float(wrap(truth[str(i)] - truth[str(i + 1)] + sig[i] * rng.normal())),
            "eta_sigma_rad": float(sig[i]),
        }
        for i in range(n)
    ]
    s = edge_z_statistics(edges, truth)
    assert abs(s.z_std - 1.0) < 0.045
    assert abs(s.z_median_abs - 0.6745) < 0.065
    assert s.num_abs_over_5 == 0


def test_edge_z_statistics_empty():
    s = edge_z_statistics([], {"a": 0.0})
    assert s.num_edges == 0 and math.isnan(s.z_std) and s.worst == ()


def test_aligned_errors_per_component_and_missing():
    truth = {"a": 1.0, "b": 2.0, "c": 0.5, "d": -1.0, "e": 0.0}
    est = {"a": 1.3, "b": 2.3 + 0.002, "c": -2.0, "d": None, "e": float("nan")}
    comp = {"a": 0, "b": 0, "c": 1, "d": 1, "e": 1}
    errs = aligned_yaw_errors_deg(est, truth, comp)
    assert set(errs) == {"a", "b", "c"}
    assert errs["a"] == pytest.approx(-math.degrees(0.001), abs=1e-9)
    assert errs["b"] == pytest.approx(math.degrees(0.001), abs=1e-9)
    assert errs["c"] == pytest.approx(0.0, abs=1e-12)  # alone in its component


def test_find_sets_and_realdata(tmp_path):
    good = tmp_path / "sets" / "s1"
    good.mkdir(parents=True)
    (good / "truth_yaws.json").write_text("{}")
    (tmp_path / "sets" / "no_truth").mkdir()
    render = tmp_path / "sets" / "s2"  # a render: its ground_truth.yaml is the truth
    render.mkdir()
    (render / "ground_truth.yaml").write_text("{}")
    both = tmp_path / "both"  # the minimal file wins
    both.mkdir()
    (both / "truth_yaws.json").write_text("{}")
    (both / "ground_truth.yaml").write_text("{}")
    sets, skipped = find_sets([tmp_path / "sets", good, tmp_path / "absent", both])
    assert sets == [good, render, good, both]
    assert real.truth_file(render).name == "ground_truth.yaml"
    assert real.truth_file(both).name == "truth_yaws.json"
    assert real.truth_file(tmp_path / "sets" / "no_truth") is None
    assert any("no_truth: no truth_yaws.json" in s for s in skipped)
    assert any("absent: not a folder" in s for s in skipped)
    path, why = find_realdata({real.ENV_VAR: str(tmp_path / "absent")})
    assert path is None and "is not a folder" in why
    assert find_realdata({real.ENV_VAR: str(tmp_path / "sets")}) == (tmp_path / "sets", "")


def test_run_without_sets_says_so(tmp_path, capsys):
    args = argparse.Namespace(
        data=[str(tmp_path)],
        colmap=False,
        colmap_threads=-1,
        overrides=[],
        work=None,
        out=str(tmp_path / "out"),
        seed=0,
    )
    assert real.run(args) == 0
    assert "no image set with a truth_yaws.json" in capsys.readouterr().out
    assert not (tmp_path / "out").exists()


def _smallest_set():
    root, why = find_realdata()
    if root is None:
        pytest.skip(f"real photographs absent: {why}")
    sets, _ = find_sets([root])
    if not sets:
        pytest.skip(f"no set with truth_yaws.json in {root}")
    from pipeline.io.cameras import load_cameras

    return min(sets, key=lambda s: (len(load_cameras(s / "cameras.yaml").cameras), s.name))


@pytest.mark.slow
def test_bench_real_smallest_set_end_to_end(tmp_path):
    """camnet on the smallest shared set (Herz-Jesu-P8, 8 cameras: 40-65 s on this
    machine under load, most of it SIFT), through ``run``."""
    set_dir = _smallest_set()
    out = tmp_path / "out"
    args = argparse.Namespace(
        data=[str(set_dir)],
        colmap=False,
        colmap_threads=-1,
        overrides=[],
        work=str(tmp_path / "work"),
        out=str(out),
        seed=0,
    )
    assert real.run(args) == 0
    with open(out / "camnet.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == CAMNET_COLUMNS
        rows = list(reader)
    assert len(rows) == 1
    row = rows[0]
    assert row["set"] == set_dir.name
    assert int(row["cameras_estimated"]) == int(row["cameras_total"])
    rms = float(row["yaw_rms_deg"])
    # Measured on Herz-Jesu-P8 with the defaults: 0.0166 deg RMS (max 0.036). The band is
    # 3x that above; below, a floor that comparing the truth with itself would fail.
    if set_dir.name == "strecha_herz_jesus_p8":
        assert 0.002 < rms < 0.05
    else:  # another smallest set: the worst real figure is 0.455 deg (squirrel)
        assert 0.0 < rms < 1.0
    # The alignment here is the report's own (one component: the same circular-mean offset).
    result = json.loads((tmp_path / "work" / set_dir.name / "camnet" / "result.json").read_text())
    if len(result["components"]) == 1:
        assert rms == pytest.approx(result["metrics"]["yaw_rms_aligned_deg"], rel=1e-9)
    assert int(row["edges"]) == len(result["edges"])
    assert float(row["z_std"]) > 0 and row["worst_edges"].count(" z=") == 3
    # Camera z: anchored error over the stated refined sigma, as result.json has them.
    cz = [
        c["yaw_error_anchored_deg"] / c["yaw_sigma_deg"]
        for c in result["cameras"]
        if c.get("yaw_sigma_deg") and c.get("yaw_error_anchored_deg") is not None
    ]
    assert cz and float(row["camera_z_rms"]) == pytest.approx(
        math.sqrt(sum(z * z for z in cz) / len(cz)), rel=1e-9
    )
    assert int(row["camera_z_over_3"]) == sum(abs(z) > 3 for z in cz)
    for s in real.STAGE_NAMES:
        assert float(row[f"{s}_s"]) >= 0
    assert float(row["total_s"]) >= sum(float(row[f"{s}_s"]) for s in real.STAGE_NAMES) - 0.01
    for name in ("results.md", "comparison.csv", "stages.csv", "cameras.csv", "yaw_errors.png"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "meta.json").read_text())
    assert len(meta["load_average_start"]) == 3 and meta["colmap"] is False


def test_two_step_yaws_are_aligned_in_their_own_so2_component(monkeypatch):
    # A camera the refinement merged into component 0 keeps its two-step yaw in the frame
    # of its SO(2) component 1: that is the component its two-step error is aligned in.
    class _Net:
        component = np.array([0, 0, 1])

    class _Est:
        network = _Net()

    class _WD:
        def json_exists(self, name):
            return name == "estimate"

    monkeypatch.setattr("pipeline.io.work_files.load_work_file", lambda wd, name: _Est())
    comp = {"a": 0, "b": 0, "c": 0}  # the result's components, after the merge
    assert real._two_step_components(_WD(), comp) == {"a": 0, "b": 0, "c": 1}

    class _NoEstimate(_WD):
        def json_exists(self, name):
            return False

    assert real._two_step_components(_NoEstimate(), comp) == comp


def test_edge_sigmas_raised_by_their_components_floor():
    result = {
        "edges": [
            {"component": 0, "eta_sigma_deg": 0.03, "eta_sigma_rad": math.radians(0.03)},
            {"component": 1, "eta_sigma_deg": 0.03},
            {"component": 2, "eta_sigma_deg": None},
        ],
        "refinement": {
            "components": [
                {"id": 0, "edge_sigma_floor_deg": 0.04},
                {"id": 1, "edge_sigma_floor_deg": None},
                {"id": 2, "edge_sigma_floor_deg": 0.04},
            ]
        },
    }
    out = real.with_edge_floor(result)
    assert out[0]["eta_sigma_deg"] == pytest.approx(0.05) and "eta_sigma_rad" not in out[0]
    assert out[1] == result["edges"][1] and out[2]["eta_sigma_deg"] is None
    assert result["edges"][0]["eta_sigma_deg"] == 0.03  # the result itself untouched
    assert real.with_edge_floor({"edges": result["edges"]}) == result["edges"]


def test_compare_rows_edge_z_against_each_colmap_reconstruction():
    truth = {"a": 0.0, "b": 0.5, "c": -0.4}
    # Edges exact against yaws truth + (0.01, 0.03, 0.0) deg, sigma 0.01 deg each.
    off = {"a": 0.01, "b": 0.03, "c": 0.0}
    edges = [
        {"source": s, "target": t, "eta_sigma_deg": 0.01,
         "eta_rad": truth[s] - truth[t] + math.radians(off[s] - off[t])}
        for s, t in (("a", "b"), ("b", "c"), ("a", "c"))
    ]  # fmt: skip
    cam = {
        "row": {"cameras_estimated": 3, "cameras_total": 3, "yaw_rms_deg": 0.02,
                "yaw_max_deg": 0.03, "total_s": 1.0, "cpu_s": 1.0},
        "errors_deg": {"a": 0.0, "b": 0.0, "c": 0.0},
        "truth_rad": truth,
        "edges_floor": edges,
    }  # fmt: skip
    same = {k: v + 5.0 for k, v in off.items()}  # its own offset: cancels
    other = {"a": 0.0, "b": 0.0, "c": 0.0}  # the truth's yaws: edges off by 2, 3, 1 sigma
    col = {
        "num_cameras": 3,
        "incremental": {"registered": 3, "errors_deg": same, "wall_s": 2.0, "cpu_s": 2.0},
        "global": {"registered": 3, "errors_deg": other, "wall_s": 2.0, "cpu_s": 2.0},
    }
    rows = {r["method"]: r for r in real._compare_rows("s", cam, col)}
    assert "edge_z_std_floor" not in rows["camnet"]
    assert rows["colmap-incremental"]["edge_z_std_floor"] == pytest.approx(0.0, abs=1e-9)
    assert rows["colmap-global"]["edge_z_std_floor"] == pytest.approx(math.sqrt(14 / 3))
    assert "edge_z_std_floor" in real.COMPARE_COLUMNS
    # A results.json of a run before the column: no edges, no figure.
    del cam["edges_floor"]
    assert real._compare_rows("s", cam, col)[1]["edge_z_std_floor"] is None
