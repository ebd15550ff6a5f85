"""Tests of ``camnet simulate`` (pipeline/commands/simulate.py): round trip, schema, errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main as cli
from pipeline.config import CamnetConfig, SO2Config
from pipeline.geometry.angles import wrap
from pipeline.io.measurements import write_measurements
from pipeline.io.schema import validate
from pipeline.stages.estimate_file import estimate_file as run_estimate

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def grid_file(tmp_path, rng):
    from synth.graphs import make_measurements, square_grid

    g, _ = make_measurements(square_grid(n=5), rng=rng, eps_bar=0.05, flip_fraction=0.3)
    path = tmp_path / "m.json"
    write_measurements(path, g)
    return path


@pytest.mark.parametrize(
    "algorithm, extra",
    [
        ("tree", []),
        ("minimal-cycles", []),
        ("tree", ["--step-c", "gauss-seidel"]),
        ("minimal-cycles", ["--step-c", "jacobi"]),
        ("minimal-cycles", ["--chebyshev-bounds", "local", "--loss", "0.2"]),
        ("tree", ["--stop", "oracle"]),
    ],
)
def test_round_trip_equals_estimate(tmp_path, grid_file, algorithm, extra, capsys):
    # The defaults (and each solver, stop and bound option) give camnet estimate's yaws.
    out = tmp_path / "sim.json"
    rc = cli.main(["simulate", str(grid_file), "--algorithm", algorithm, "--out", str(out), *extra])
    assert rc == 0
    assert "max |yaw - centralised|" in capsys.readouterr().out
    data = json.loads(out.read_text())
    validate(data, "simulation_result", str(out))
    est = run_estimate(
        grid_file,
        tmp_path / "est.json",
        config=CamnetConfig(so2=SO2Config(method=algorithm)),
    )
    yaw_sim = np.array([c["yaw_rad"] for c in data["cameras"]])
    yaw_est = np.array([c.yaw_rad for c in est.cameras])
    assert [c["id"] for c in data["cameras"]] == [c.id for c in est.cameras]
    assert np.max(np.abs(wrap(yaw_sim - yaw_est))) < 1e-6
    assert data["cameras"][3]["yaw_deg"] == pytest.approx(np.rad2deg(yaw_sim[3]))
    sim = data["simulation"]
    assert sim["rounds"] == sum(s["rounds"] for s in sim["stages"].values())
    assert sim["messages"] == sum(s["messages"] for s in sim["stages"].values())
    assert sim["complete"] and sim["reasons"] == []
    assert sim["stop"] == ("oracle" if "oracle" in extra else "local")
    assert ("bounds" in sim["stages"]) == ("local" in extra)
    assert sim["step_c"]["final_error_rad"] < 1e-6
    sc = sim["step_c"]
    if "gauss-seidel" in extra:  # the run's own transmissions: fewer than all-updates rounds
        assert (
            0 < sc["messages_to_1e-9_rad"] < sc["iterations_to_1e-9_rad"] * 2 * len(data["edges"])
        )
    else:  # synchronous: one message per adjacency entry (2M) per iteration
        assert sc["messages_to_1e-9_rad"] == sc["iterations_to_1e-9_rad"] * 2 * len(data["edges"])
    assert sc["messages_to_1e-6_rad"] < sc["messages_to_1e-9_rad"]


@pytest.mark.parametrize("family", ["triangular", "rgg", "grid-holes"])
@pytest.mark.parametrize("loss", ["0", "0.3"])
def test_equals_estimate_method_on_graph_families(tmp_path, rng, family, loss, capsys):
    # Issue 11: on several graph families, with and without loss, the file camnet simulate
    # writes has the yaws of camnet estimate --method of the same algorithm (small noise:
    # every basis gets the K class right), to 1e-6 rad; both near the truth.
    from synth.graphs import make_measurements
    from tests.pipeline.graph_families import FAMILIES

    g, truth = make_measurements(FAMILIES[family](rng), rng=rng, eps_bar=0.02, flip_fraction=0.3)
    path = tmp_path / "m.json"
    write_measurements(path, g)
    for algorithm in ("tree", "minimal-cycles"):
        sim_out, est_out = tmp_path / f"sim-{algorithm}.json", tmp_path / f"est-{algorithm}.json"
        args = ["--out", str(sim_out), "--loss", loss, "--seed", "2"]
        assert cli.main(["simulate", str(path), "--algorithm", algorithm, *args]) == 0
        assert cli.main(["estimate", str(path), "--method", algorithm, "--out", str(est_out)]) == 0
        sim, est = json.loads(sim_out.read_text()), json.loads(est_out.read_text())
        assert [c["id"] for c in sim["cameras"]] == [c["id"] for c in est["cameras"]]
        yaw_sim = np.array([c["yaw_rad"] for c in sim["cameras"]])
        yaw_est = np.array([c["yaw_rad"] for c in est["cameras"]])
        assert np.max(np.abs(wrap(yaw_sim - yaw_est))) < 1e-6
        assert np.max(np.abs(wrap(yaw_sim - truth.theta_rad))) < 0.2
        lost = sum(st["lost"] for st in sim["simulation"]["stages"].values())
        assert (lost > 0) == (loss != "0")
    capsys.readouterr()


def test_refuses_overwrite_and_bad_input(tmp_path, grid_file, capsys):
    out = tmp_path / "sim.json"
    out.write_text("{}")
    args = ["simulate", str(grid_file), "--algorithm", "tree", "--out", str(out)]
    assert cli.main(args) == 4
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "exists; use --force" in err
    assert cli.main([*args, "--force", "--loss", "0.2", "--seed", "3"]) == 0
    assert json.loads(out.read_text())["simulation"]["faults"]["loss"] == 0.2
    bad = tmp_path / "bad.json"
    bad.write_text('{"edges": [{"source": "a", "target": "b"}]}')
    assert (
        cli.main(["simulate", str(bad), "--algorithm", "tree", "--out", str(out), "--force"]) == 3
    )
    assert capsys.readouterr().err.count("\n") == 1
    assert cli.main([*args, "--force", "--stop-camera", "zz", "--stop-round", "2"]) == 4
    assert "--stop-camera 'zz': no such camera" in capsys.readouterr().err
    assert (
        cli.main([*args, "--force", "--step-c", "gauss-seidel", "--update-probability", "0"]) == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "update probability 0.0" in err
    assert cli.main([*args, "--force", "--stop-window", "0"]) == 2
    assert "stop window 0" in capsys.readouterr().err


def test_incomplete_run_writes_and_says_why(tmp_path, grid_file, capsys):
    out = tmp_path / "sim.json"
    rc = cli.main(
        [
            "simulate",
            str(grid_file),
            "--algorithm",
            "minimal-cycles",
            "--out",
            str(out),
            "--stop-camera",
            "6",
            "--stop-round",
            "1",
        ]
    )
    assert rc == 6
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'6' stopped at round 1 and never rejoined" in err
    data = json.loads(out.read_text())
    validate(data, "simulation_result", str(out))
    assert data["simulation"]["complete"] is False
    assert all(c["yaw_rad"] is None for c in data["cameras"])


def test_subprocess(tmp_path, grid_file):
    out = tmp_path / "sim.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "simulate",
            str(grid_file),
            "--algorithm",
            "tree",
            "--step-c",
            "jacobi",
            "--tolerance-rad",
            "1e-6",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    sim = json.loads(out.read_text())["simulation"]
    assert sim["step_c_method"] == "jacobi" and sim["step_c"]["final_error_rad"] <= 1e-6


def test_stalled_or_short_step_c_says_so_and_why(tmp_path, grid_file, capsys):
    # Oracle at 1e-20 rad: below double precision, so the error stalls at a floor (rounding,
    # ~1e-14 rad on this grid, measured 5e-15..8e-15) long before the cap: incomplete, exit 6,
    # and the file, the report and the error say stalled, at what error and why.
    out = tmp_path / "floor.json"
    args = ["simulate", str(grid_file), "--algorithm", "tree", "--out", str(out)]
    rc = cli.main([*args, "--stop", "oracle", "--tolerance-rad", "1e-20"])
    assert rc == 6
    cap = capsys.readouterr()
    data = json.loads(out.read_text())
    validate(data, "simulation_result", str(out))
    sim, sc = data["simulation"], data["simulation"]["step_c"]
    assert not sim["complete"] and sc["stalled"] and not sc["within_tolerance"]
    assert 1e-20 < sc["error_floor_rad"] <= sc["final_error_rad"] < 1e-13
    assert sc["iterations"] < 10_000  # the stall check, not the 200 000 cap, ended it
    assert "stopped decreasing" in sc["shortfall"] and sc["shortfall"] in sim["reasons"][0]
    assert "stalled at an error floor" in cap.out and "why: " in cap.out
    assert "stopped decreasing" in cap.err and cap.err.count("\n") == 1
    # The distributed rule with a coarse update tolerance stops short of 1e-9 rad: a complete
    # run (the rule stopped every camera) whose file and report say so and why.
    out2 = tmp_path / "short.json"
    rc = cli.main([*args[:-1], str(out2), "--stop-update-rad", "1e-3"])
    assert rc == 0
    text = capsys.readouterr().out
    sc = json.loads(out2.read_text())["simulation"]["step_c"]
    assert sc["final_error_rad"] > 1e-9 and not sc["within_tolerance"] and not sc["stalled"]
    assert sc["error_floor_rad"] is None and "--stop-update-rad" in sc["shortfall"]
    assert "stopped short of the tolerance 1e-09 rad" in text and "why: " in text
    # The default run: within the tolerance, nothing to explain; the reference is refined.
    out3 = tmp_path / "ok.json"
    assert cli.main([*args[:-1], str(out3)]) == 0
    assert "why: " not in capsys.readouterr().out
    sc = json.loads(out3.read_text())["simulation"]["step_c"]
    assert sc["within_tolerance"] and not sc["stalled"] and sc["shortfall"] is None
    assert sc["reference"]["refinements"] == 3
