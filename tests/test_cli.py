"""The ``camnet`` entry point: commands listed, errors as one line, dependency direction."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pipeline.cli.main import COMMAND_MODULES, build_parser, main


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pipeline", *args], capture_output=True, text=True, timeout=120
    )


def test_help_lists_every_command():
    proc = _run("--help")
    assert proc.returncode == 0, proc.stderr
    for name in ("demo", "render", "calibrate", "estimate", "simulate", "bench"):
        assert name in proc.stdout
    assert len(COMMAND_MODULES) == 6


def test_no_command_prints_help_and_fails(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_unknown_command_says_how_to_list():
    proc = _run("frobnicate")
    assert proc.returncode == 2
    assert "invalid choice: 'frobnicate'" in proc.stderr


def test_camnet_error_is_one_line_not_a_traceback(tmp_path):
    proc = _run("estimate", str(tmp_path / "missing.json"), "--out", str(tmp_path / "r.json"))
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    assert proc.stderr.startswith("camnet estimate: error: ")
    assert "missing.json" in proc.stderr


@pytest.mark.parametrize("command", ["render", "calibrate", "estimate", "bench", "demo"])
def test_each_command_has_help(command):
    parser = build_parser()
    with pytest.raises(SystemExit) as exc:
        parser.parse_args([command, "--help"])
    assert exc.value.code == 0


def test_pipeline_library_never_imports_synth():
    # STYLE.md: dependencies point one way. Only the render/demo handlers import synth lazily.
    code = (
        "import importlib, pkgutil, sys, pipeline\n"
        "for m in pkgutil.walk_packages(pipeline.__path__, 'pipeline.'):\n"
        "    if m.name != 'pipeline.__main__':\n"
        "        importlib.import_module(m.name)\n"
        "bad = sorted(n for n in sys.modules if n == 'synth' or n.startswith('synth.'))\n"
        "assert not bad, bad\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
