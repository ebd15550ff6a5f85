"""``camnet calibrate`` and ``camnet demo`` command lines (pipeline/cli/)."""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys

import pytest

from pipeline.cli import calibrate, demo
from pipeline.cli import main as cli
from pipeline.errors import ConfigError
from tests.pipeline.frontend_data import calibrated_room


def parse(argv):
    parser = argparse.ArgumentParser(prog="camnet")
    sub = parser.add_subparsers(dest="command")
    calibrate.add_parser(sub)
    demo.add_parser(sub)
    return parser.parse_args(argv)


def test_flags_map_onto_the_config_names():
    args = parse(
        [
            "calibrate",
            "ds",
            "--out",
            "o",
            "--solver",
            "five-point",
            "--method",
            "tree",
            "--set",
            "features.detector=orb",
            "--set",
            "verify.min_inliers=50",
        ]
    )
    cfg = calibrate.build_config(args)
    assert cfg.two_view.route == "five-point" and cfg.so2.method == "tree"
    assert cfg.features.detector == "orb" and cfg.verify.min_inliers == 50
    assert args.func is calibrate.run_calibrate_command
    # The flags win over --set of the same key (they come last).
    args = parse(
        [
            "calibrate",
            "ds",
            "--out",
            "o",
            "--solver",
            "upright",
            "--set",
            "two_view.route=eight-point",
        ]
    )
    assert calibrate.build_config(args).two_view.route == "upright"
    d = parse(["demo"])
    assert d.out == "out/demo" and d.layout.endswith("configs/grid_3x3.yaml") and not d.force


def test_bad_flags():
    with pytest.raises(SystemExit):
        parse(["calibrate", "ds", "--out", "o", "--solver", "seven-point"])
    with pytest.raises(SystemExit):
        parse(["calibrate", "ds"])  # --out is required
    args = parse(["calibrate", "ds", "--out", "o", "--set", "verify.min_inliers=many"])
    with pytest.raises(ConfigError, match=r"verify.min_inliers: expected an integer, got 'many'"):
        calibrate.build_config(args)
    args = parse(["calibrate", "ds", "--out", "o", "--set", "verify.min_inlier=3"])
    with pytest.raises(ConfigError, match=r"unknown key 'min_inlier'; allowed keys: min_inliers"):
        calibrate.build_config(args)


@pytest.mark.slow  # calibrates the room dataset (~8 s, shared in a process)
def test_calibrate_through_the_cli(tmp_path, capsys):
    dataset, run = calibrated_room()
    out = tmp_path / "out"
    shutil.copytree(run.workdir.root, out)  # resumes from the store: fast
    rc = cli.main(["calibrate", str(dataset), "--out", str(out), "--set", "report.plots=false"])
    assert rc == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    # The refinement ran: the two-step yaw beside the refined one (issue 9).
    assert lines[0].split() == [
        "camera",
        "status",
        "yaw_deg",
        "sigma_deg",
        "comp",
        "two_step_deg",
        "true_deg",
        "err_aligned_deg",
    ]
    assert [ln.split()[0] for ln in lines[1:7]] == [f"cam_{i:02d}" for i in range(6)]
    assert "6 of 6 cameras estimated" in text
    assert "yaw error vs truth (6 cameras): offset-aligned RMS" in text
    assert f"report: {out / 'report.md'}" in text


def test_cli_errors_are_one_line_with_exit_codes(tmp_path, capsys):
    rc = cli.main(["calibrate", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 4 and len(err) == 1
    assert err[0].startswith("camnet calibrate: error: dataset folder ")
    rc = cli.main(
        ["calibrate", str(tmp_path), "--out", str(tmp_path / "o"), "--set", "so2.method=magic"]
    )
    assert rc == 2
    assert "so2.method: 'magic' is not one of" in capsys.readouterr().err
    rc = cli.main(["demo", "--out", str(tmp_path / "d"), "--layout", str(tmp_path / "x.yaml")])
    assert rc == 4
    assert "layout " in capsys.readouterr().err


@pytest.mark.slow
def test_python_dash_m_calibrate(tmp_path):
    dataset, _ = calibrated_room()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "calibrate",
            str(dataset),
            "--out",
            str(tmp_path / "out"),
            "--solver",
            "five-point",
            "--set",
            "report.plots=false",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "6 of 6 cameras estimated" in proc.stdout
    cfg = (tmp_path / "out" / "config.yaml").read_text()
    assert "route: five-point" in cfg


def test_readme_cameras_example_loads(tmp_path):
    import math
    import re
    from pathlib import Path

    import yaml

    from pipeline.io.cameras import cameras_from_mapping

    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = text.split("## Calibrating a camera network from images", 1)[1]
    block = re.search(r"```yaml\n(.*?)```", section, re.S).group(1)
    cams = cameras_from_mapping(yaml.safe_load(block), source=tmp_path / "cameras.yaml")
    assert cams.ids == ("door", "till") and cams.anchor == "door"
    assert cams["door"].gravity_sigma_rad == pytest.approx(math.radians(0.2))
    assert cams["door"].distortion == (-0.11, 0.04, 0.0, 0.0, 0.0)
    assert str(cams["till"].image) == str((tmp_path / "images" / "till.jpg").resolve())
