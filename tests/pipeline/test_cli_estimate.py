"""Tests of ``camnet estimate`` (pipeline/cli/estimate.py): via the functions, the
parser, ``cli.main`` and a subprocess ``python -m pipeline estimate``."""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import estimate as cmd
from pipeline.config import CamnetConfig, load_config
from pipeline.errors import ConfigError, InputError, SchemaError
from pipeline.geometry.angles import wrap
from pipeline.io.results import load_result
from pipeline.io.schema import validate
from pipeline.stages.estimate_file import estimate_file

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "data_schema" / "examples"
RING = EXAMPLES / "measurements.example.json"
RING_TRUTH = EXAMPLES / "truth_yaws.example.yaml"


def grid_files(tmp_path, rng, n=4, noise_rad=0.0, name="grid"):
    """A noise-free (or noisy) n x n grid: measurements JSON and truth YAML."""
    ids = [f"c{r}{c}" for r in range(n) for c in range(n)]
    theta = rng.uniform(-np.pi, np.pi, n * n)
    theta[0] = 0.0
    edges = []
    for r in range(n):
        for c in range(n):
            v = r * n + c
            for u in ([v + 1] if c + 1 < n else []) + ([v + n] if r + 1 < n else []):
                eps = rng.uniform(-noise_rad, noise_rad) if noise_rad else 0.0
                edges.append(
                    {"source": ids[v], "target": ids[u], "eta_rad": wrap(theta[v] - theta[u] + eps)}
                )
    m = tmp_path / f"{name}.json"
    m.write_text(json.dumps({"cameras": ids, "edges": edges}))
    t = tmp_path / f"{name}_truth.json"
    t.write_text(
        json.dumps(
            {"cameras": [{"id": i, "yaw_rad": y} for i, y in zip(ids, theta.tolist(), strict=True)]}
        )
    )
    return m, t, dict(zip(ids, theta.tolist(), strict=True))


def parse(argv):
    parser = argparse.ArgumentParser(prog="camnet")
    sub = parser.add_subparsers(dest="command")
    cmd.add_parser(sub)
    return parser.parse_args(["estimate", *argv])


# --- the happy path --------------------------------------------------------------------


def test_ring_example_with_truth(tmp_path):
    out = tmp_path / "r.json"
    # The paper's estimator (its timing keys are checked below); robust: test_robust.py
    config = load_config(overrides=["so2.method=minimal-cycles"])
    r = estimate_file(RING, out, ground_truth=RING_TRUTH, config=config)
    validate(json.loads(out.read_text()), "result", str(out))
    assert load_result(out) == r
    assert [c.id for c in r.cameras] == ["north", "east", "south", "west"]
    assert r.anchor == "north" and r.camera("north").yaw_rad == 0.0
    # Noisy data (eps ~ 0.01 rad): errors are non-zero but well below one degree.
    assert 0.05 < r.metrics.yaw_rms_anchored_deg < 1.0
    assert 0.0 < r.metrics.yaw_rms_aligned_deg <= r.metrics.yaw_rms_anchored_deg
    assert r.metrics.W_rad2 == pytest.approx(
        np.mean([math.radians(c.yaw_error_anchored_deg) ** 2 for c in r.cameras]), rel=1e-12
    )
    assert 0.0 < r.metrics.residual_rms_deg < 1.0
    assert r.camera("east").yaw_deg == pytest.approx(90.0, abs=1.0)
    assert r.camera("south").true_yaw_rad == -math.pi
    assert all(c.status == "estimated" and c.component == 0 for c in r.cameras)
    assert [e.k for e in r.edges] == [0, 0, 1, 0, 0]  # south -> west: 3pi/2 = -pi/2 + 2pi
    assert r.components[0].num_cycles == 2
    # Relative weights: sigmas scaled by the a posteriori variance factor (about 0.2 deg
    # here, from residuals of about 0.2 deg), 0 at the anchor.
    assert r.camera("north").yaw_sigma_deg == 0.0
    assert 0.05 < r.camera("east").yaw_sigma_deg < 1.0
    assert r.config == json.loads(json.dumps(r.config))  # plain data
    assert set(r.timing_s) >= {"read", "estimate", "total", "so2.step_c"}


@pytest.mark.parametrize(
    ("method", "tree", "tol"),
    [
        ("minimal-cycles", "bfs", 1e-9),
        ("tree", "bfs", 1e-9),
        ("tree", "max-weight", 1e-9),
        ("fl", "bfs", 1e-9),
        ("spectral", "bfs", 1e-7),
    ],
)
def test_noise_free_grid_every_method(tmp_path, rng, method, tree, tol):
    m, t, theta = grid_files(tmp_path, rng)
    args = parse(
        [
            str(m),
            "--out",
            str(tmp_path / "r.json"),
            "--method",
            method,
            "--tree",
            tree,
            "--ground-truth",
            str(t),
        ]
    )
    assert args.func(args) == 0
    r = load_result(tmp_path / "r.json")
    assert (r.method, r.tree) == (method, tree)
    assert r.config["so2"]["method"] == method
    for c in r.cameras:
        assert abs(wrap(c.yaw_rad - theta[c.id])) < tol
    assert r.metrics.yaw_max_anchored_deg < math.degrees(tol)


def test_printed_table_and_summary(tmp_path, rng, capsys):
    m, t, _ = grid_files(tmp_path, rng)
    args = parse(
        [str(m), "--out", str(tmp_path / "r.json"), "--ground-truth", str(t), "--max-rows", "3"]
    )
    args.func(args)
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert lines[0].split() == [
        "camera",
        "yaw_deg",
        "comp",
        "status",
        "true_deg",
        "err_deg",
        "err_aligned",
    ]
    assert re.match(r"c00 +0\.000 +0 estimated +0\.000 +0\.000 +-?0\.000$", lines[2])
    assert "... 13 more camera(s) in the result file" in text
    assert (
        "16 cameras, 24 edges, 1 component(s); method robust (tree bfs); anchor 'c00'"
        in text
    )
    assert re.search(r"yaw error vs truth \(16 cameras\): RMS 0\.000 deg anchored", text)
    assert f"wrote {tmp_path / 'r.json'}" in text


def test_disconnected_graph_duplicates_and_isolated_camera(tmp_path, capsys):
    data = {
        "cameras": ["a", "b", "c", "d", "e", "f"],
        "anchor": "b",
        "edges": [
            {"source": "a", "target": "b", "eta_rad": 0.5},
            {"source": "b", "target": "a", "eta_rad": -0.5},  # reversed duplicate
            {"source": "c", "target": "d", "eta_rad": -1.0},
            {"source": "d", "target": "e", "eta_rad": 0.25},
        ],
    }
    m = tmp_path / "m.json"
    m.write_text(json.dumps(data))
    args = parse([str(m), "--out", str(tmp_path / "r.json")])
    args.func(args)
    text = capsys.readouterr().out
    r = load_result(tmp_path / "r.json")
    by = {c.id: c for c in r.cameras}
    assert [by[x].component for x in "abcdef"] == [0, 0, 1, 1, 1, 2]
    assert [(c.anchor, c.num_cameras, c.num_edges) for c in r.components] == [
        ("b", 2, 1),
        ("c", 3, 2),
        ("f", 1, 0),
    ]
    assert by["b"].yaw_rad == 0.0 and by["a"].yaw_rad == pytest.approx(0.5, abs=1e-12)
    assert by["c"].yaw_rad == 0.0 and by["d"].yaw_rad == pytest.approx(1.0, abs=1e-12)
    assert by["e"].yaw_rad == pytest.approx(0.75, abs=1e-12)
    assert by["f"].status == "not_connected" and by["f"].yaw_rad is None
    assert by["f"].reason == "no measurement edge touches this camera"
    assert len(r.edges) == 3 and r.edges[0].weight == 2.0
    # Relative weights on trees: no a posteriori sigma.
    assert all(c.yaw_sigma_deg is None for c in r.cameras)
    assert any(n.startswith("merged 2 edges of the pair 'a' - 'b'") for n in r.notes)
    assert any("3 connected components (2 with edges, 1 isolated camera(s))" in n for n in r.notes)
    assert "component 1: 3 cameras, yaws relative to its anchor 'c'" in text
    assert "not connected (1): f" in text
    assert "note: merged 2 edges of the pair 'a' - 'b'" in text
    assert re.search(r"^f +- +2 not_connected", text, re.M)


def test_anchor_flag(tmp_path):
    r = estimate_file(RING, tmp_path / "r.json", anchor="east", ground_truth=RING_TRUTH)
    assert r.anchor == "east" and r.camera("east").yaw_rad == 0.0
    assert r.camera("north").yaw_deg == pytest.approx(-90.0, abs=1.0)
    assert r.camera("east").true_yaw_rad == 0.0


def test_csv_input(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("source,target,eta_deg,weight\na,b,10,1\nb,c,20,1\nc,a,-30,1\n")
    r = estimate_file(p, tmp_path / "r.json")
    assert [c.yaw_deg for c in r.cameras] == pytest.approx([0.0, -10.0, -30.0], abs=1e-9)


# --- config resolution ----------------------------------------------------------------


def test_method_and_tree_flags_set_so2(tmp_path):
    cfg = cmd.resolve_config(None, [], method="tree", tree="comb")
    assert (cfg.so2.method, cfg.so2.tree) == ("tree", "comb")
    y = tmp_path / "c.yaml"
    y.write_text("so2:\n  method: spectral\n")
    assert cmd.resolve_config(y).so2.method == "spectral"
    assert cmd.resolve_config(y, ["so2.method=fl"]).so2.method == "fl"
    assert cmd.resolve_config(y, ["so2.method=fl"], method="fl").so2.method == "fl"
    assert cmd.resolve_config(y, [], method="tree").so2.method == "tree"


def test_flag_contradicting_set_is_refused():
    with pytest.raises(
        ConfigError, match=r"^--method tree contradicts --set so2.method=fl; give so2.method once$"
    ):
        cmd.resolve_config(None, ["so2.method=fl"], method="tree")


def test_bad_config_and_choices(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"config.so2: unknown key 'mthod'"):
        cmd.resolve_config(None, ["so2.mthod=tree"])
    with pytest.raises(SystemExit):
        parse([str(RING), "--out", "r.json", "--method", "magic"])
    assert "invalid choice: 'magic'" in capsys.readouterr().err


# --- checks before work ------------------------------------------------------------------


def test_existing_out_refused_without_force(tmp_path):
    out = tmp_path / "r.json"
    out.write_text("precious")
    with pytest.raises(InputError, match=r"--out .*r.json: exists; use --force to overwrite it"):
        estimate_file(RING, out)
    assert out.read_text() == "precious"
    estimate_file(RING, out, force=True)
    assert json.loads(out.read_text())["anchor"] == "north"


def test_out_paths(tmp_path):
    with pytest.raises(InputError, match=r"--out .*r.txt: the result is a .json or .npz file"):
        estimate_file(RING, tmp_path / "r.txt")
    (tmp_path / "d.json").mkdir()
    with pytest.raises(InputError, match=r"--out .*d.json: is a folder"):
        estimate_file(RING, tmp_path / "d.json")
    # A missing output folder is created.
    estimate_file(RING, tmp_path / "new" / "sub" / "r.json")
    assert (tmp_path / "new" / "sub" / "r.json").is_file()


def test_out_must_not_be_an_input(tmp_path):
    m = tmp_path / "m.json"
    m.write_text(RING.read_text())
    with pytest.raises(InputError, match=r"--out .*m.json: is the MEASUREMENTS file"):
        estimate_file(m, m, force=True)
    t = tmp_path / "t.json"
    t.write_text("{}")
    with pytest.raises(InputError, match=r"--out .*t.json: is the --ground-truth file"):
        estimate_file(m, t, ground_truth=t, force=True)
    assert m.read_text() == RING.read_text() and t.read_text() == "{}"


def test_bad_measurements_write_nothing(tmp_path):
    m = tmp_path / "m.json"
    m.write_text(json.dumps({"edges": [{"source": "a", "target": "b", "eta_rad": 90.0}]}))
    out = tmp_path / "r.json"
    with pytest.raises(
        InputError, match=r"m.json: edges\[0\] \('a' -> 'b'\): eta_rad = 90 .*degrees"
    ):
        estimate_file(m, out)
    assert not out.exists()
    with pytest.raises(InputError, match=r"nope.json: measurements file not found"):
        estimate_file(tmp_path / "nope.json", out)


def test_truth_must_cover_the_cameras(tmp_path):
    t = tmp_path / "t.yaml"
    t.write_text("cameras: [{id: north, yaw_deg: 0}, {id: east, yaw_deg: 90}]\n")
    with pytest.raises(
        InputError, match=r"t.yaml: no true yaw for 2 of the 4 cameras: south, west"
    ):
        estimate_file(RING, tmp_path / "r.json", ground_truth=t)
    t.write_text(RING_TRUTH.read_text() + "  - {id: extra, yaw_deg: 5}\n")
    r = estimate_file(RING, tmp_path / "r.json", ground_truth=t)
    assert any("1 camera(s) of the ground truth are not in the measurements" in n for n in r.notes)
    with pytest.raises(SchemaError, match=r"t.yaml: not valid YAML"):
        t.write_text("cameras: [")
        estimate_file(RING, tmp_path / "r2.json", ground_truth=t)


def test_negative_max_rows(tmp_path):
    args = parse([str(RING), "--out", str(tmp_path / "r.json"), "--max-rows", "-1"])
    with pytest.raises(ConfigError, match=r"--max-rows -1: give 0 or more"):
        args.func(args)


def test_measurement_config_reaches_the_reader(tmp_path):
    data = {
        "edges": [
            {"source": "a", "target": "b", "eta_rad": 0.1},
            {"source": "a", "target": "b", "eta_rad": 0.2},
        ]
    }
    m = tmp_path / "m.json"
    m.write_text(json.dumps(data))
    cfg = load_config(overrides=["measurements.duplicate_edges=error"])
    with pytest.raises(InputError, match=r"both measure the pair 'a' - 'b'"):
        estimate_file(m, tmp_path / "r.json", config=cfg)
    r = estimate_file(m, tmp_path / "r.json", config=CamnetConfig())
    assert r.edges[0].eta_rad == pytest.approx(0.15, abs=1e-12)


# --- the real entry points ---------------------------------------------------------------


def test_cli_main_exit_codes(tmp_path, capsys):
    from pipeline.cli import main as cli

    out = tmp_path / "r.json"
    assert cli.main(["estimate", str(RING), "--out", str(out)]) == 0
    assert cli.main(["estimate", str(RING), "--out", str(out)]) == 4  # InputError
    err = capsys.readouterr().err
    assert re.search(r"camnet estimate: error: --out .*r.json: exists; use --force", err)
    assert (
        cli.main(["estimate", str(RING), "--out", str(out), "--force", "--set", "so2.x=1"]) == 2
    )  # ConfigError
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert cli.main(["estimate", str(bad), "--out", str(out), "--force"]) == 3  # SchemaError
    assert "'edges' is a required property" in capsys.readouterr().err


@pytest.mark.slow  # two fresh interpreters: ~5 s of imports and JIT
def test_subprocess_python_m_pipeline(tmp_path):
    out = tmp_path / "r.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "estimate",
            str(RING),
            "--out",
            str(out),
            "--ground-truth",
            str(RING_TRUTH),
            "--method",
            "tree",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "4 cameras, 5 edges, 1 component(s); method tree (tree bfs)" in proc.stdout
    assert load_result(out).method == "tree"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "estimate",
            str(tmp_path / "none.csv"),
            "--out",
            str(tmp_path / "x.json"),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 4
    assert proc.stderr.strip().endswith("none.csv: measurements file not found")
    assert "Traceback" not in proc.stderr


# --- the README's example -----------------------------------------------------------------


def _readme_section() -> str:
    text = (ROOT / "README.md").read_text()
    start = text.index("## Estimating yaws from relative measurements")
    end = text.find("\n## ", start + 3)
    return text[start : end if end > 0 else None]


def test_readme_example_runs_and_prints_what_the_readme_shows(tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"```(\w*)\n(.*?)```", _readme_section(), re.S)
    (example,) = [b for _, b in blocks if b.startswith("$ camnet estimate")]
    command, *expected = example.rstrip("\n").splitlines()
    argv = shlex.split(command)[3:]  # after "$ camnet estimate"
    readme_out = argv[argv.index("--out") + 1]
    out = tmp_path / "result.json"
    argv[argv.index("--out") + 1] = str(out)
    monkeypatch.chdir(ROOT)
    args = parse(argv)
    assert args.func(args) == 0
    actual = capsys.readouterr().out.rstrip("\n").splitlines()
    assert len(actual) == len(expected)
    timing = re.compile(r"\(\d+\.\d+ s\)$")
    for got, want in zip(actual, expected, strict=True):
        got = timing.sub("(t s)", got.replace(str(out), readme_out))
        assert got == timing.sub("(t s)", want)
    validate(json.loads(out.read_text()), "result", str(out))


def test_readme_json_snippet_is_a_valid_measurements_file():
    (snippet,) = [
        b
        for lang, b in re.findall(r"```(\w*)\n(.*?)```", _readme_section(), re.S)
        if lang == "json"
    ]
    from pipeline.graph.build import build_graph
    from pipeline.io.measurements import measurements_from_json

    graph, _ = build_graph(measurements_from_json(json.loads(snippet), "README.md"))
    assert graph.camera_ids == ("c00", "c01", "c10") and graph.num_edges == 2


# --- K class, e_K and the theory value against ground truth -------------------------------


def test_k_identity_holds_in_the_result(tmp_path):
    r = estimate_file(
        ROOT / "configs/examples/measurements_grid4.json",
        tmp_path / "r.json",
        ground_truth=ROOT / "configs/examples/truth_grid4.json",
    )
    yaw = {c.id: c.yaw_rad for c in r.cameras}
    for e in r.edges:
        lhs = yaw[e.source] - yaw[e.target] - e.eta_rad - 2 * math.pi * e.k
        assert abs(lhs - e.residual_rad) < 1e-9
    assert r.metrics.k_class_correct is True
    assert r.metrics.e_K == 0.0 and r.metrics.e_K_aligned == 0.0


def test_theory_value_matches_pipeline_metrics(tmp_path, rng):
    """On a 10 x 10 grid with eps uniform on +-pi/8, the written theory value is the
    independent effective-resistance computation of pipeline.so2.metrics, K is recovered."""
    from pipeline.io.measurements import write_measurements
    from pipeline.io.truth_yaws import write_truth_yaws
    from pipeline.so2.metrics import theory_w
    from synth.graphs import make_measurements, square_grid

    graph, truth = make_measurements(square_grid(n=10), rng=rng, eps_bar=np.pi / 8)
    m = write_measurements(tmp_path / "m.json", graph)
    t = write_truth_yaws(
        tmp_path / "t.yaml",
        dict(zip(graph.camera_ids, truth.theta_rad.tolist(), strict=True)),
        noise_sigma_rad=truth.sigma_rad,
    )
    r = estimate_file(m, tmp_path / "r.json", ground_truth=t)
    expected = theory_w(graph, truth.sigma_rad)
    assert expected == pytest.approx((np.pi / 8) ** 2 / 3 * 2.0, rel=0.5)  # sum R / N ~ 2
    assert r.metrics.theory_W_rad2 == pytest.approx(expected, rel=1e-9)
    assert r.metrics.noise_sigma_rad == truth.sigma_rad
    assert r.metrics.k_class_correct is True and r.metrics.e_K_aligned == 0.0
    # One trial: W is of the order of the theory value (ratio 0.2 .. 5).
    assert 0.2 < r.metrics.W_rad2 / expected < 5.0


def test_wrong_k_class_is_reported(tmp_path):
    # A 3-ring whose noise sums to 3.6 rad > pi around the cycle: no estimator can get
    # the K class, and the result says so.
    truth = {"a": 0.0, "b": 0.0, "c": 0.0}
    eps = 1.2
    data = {
        "edges": [
            {"source": "a", "target": "b", "eta_rad": eps},
            {"source": "b", "target": "c", "eta_rad": eps},
            {"source": "c", "target": "a", "eta_rad": eps},
        ]
    }
    m = tmp_path / "m.json"
    m.write_text(json.dumps(data))
    t = tmp_path / "t.json"
    t.write_text(json.dumps({"cameras": [{"id": k, "yaw_rad": v} for k, v in truth.items()]}))
    r = estimate_file(m, tmp_path / "r.json", ground_truth=t)
    assert r.metrics.k_class_correct is False
    assert r.metrics.e_K_aligned > 0.0
    assert r.metrics.theory_W_rad2 is None  # no noise_sigma_rad in the truth


def test_inconsistent_estimator_k_is_corrected_and_logged(tmp_path, caplog, monkeypatch):
    import dataclasses

    import pipeline.so2.estimate as so2

    real = so2.estimate_network

    def flipped(graph, config=None):
        net = real(graph, config)
        return dataclasses.replace(net, k=-net.k)

    monkeypatch.setattr(so2, "estimate_network", flipped)
    r = estimate_file(RING, tmp_path / "r.json")
    assert [e.k for e in r.edges] == [0, 0, 1, 0, 0]
    assert (
        "the estimator's k disagrees with yaw_s - yaw_t - eta - 2 pi k = residual on 1 of 5"
        in caplog.text
    )


def test_isolated_anchor(tmp_path):
    data = {
        "cameras": ["a", "b", "c", "f"],
        "anchor": "f",
        "edges": [
            {"source": "a", "target": "b", "eta_rad": 0.5},
            {"source": "b", "target": "c", "eta_rad": 0.5},
        ],
    }
    m = tmp_path / "m.json"
    m.write_text(json.dumps(data))
    r = estimate_file(m, tmp_path / "r.json")
    assert r.anchor == "f" and r.camera("f").status == "not_connected"
    assert [(c.id, c.anchor, c.num_cameras) for c in r.components] == [(0, "f", 1), (1, "a", 3)]
    assert r.camera("a").yaw_rad == 0.0 and r.camera("c").yaw_rad == pytest.approx(-1.0)
    text = cmd.format_report(r)
    assert "component 1: 3 cameras, yaws relative to its anchor 'a'" in text
    assert "not connected (1): f" in text


def test_yaw_sigma_with_inverse_variance_weights(tmp_path):
    # Chain a - b - c, weights 4 rad^-2 (sigma 0.5 rad): Var(b) = 1/4, Var(c) = 1/2.
    data = {
        "edges": [
            {"source": "a", "target": "b", "eta_rad": 0.1, "weight": 4.0},
            {"source": "b", "target": "c", "eta_rad": 0.2, "weight": 4.0},
        ]
    }
    m = tmp_path / "m.json"
    m.write_text(json.dumps(data))
    cfg = cmd.resolve_config(None, ["measurements.weight_scale=inverse_variance"])
    r = estimate_file(m, tmp_path / "r.json", config=cfg)
    sig = [c.yaw_sigma_deg for c in r.cameras]
    assert sig == pytest.approx([0.0, math.degrees(0.5), math.degrees(math.sqrt(0.5))], rel=1e-9)
    # Relative weights on a tree have no redundancy to scale them with: no sigma.
    r = estimate_file(m, tmp_path / "r.json", force=True)
    assert [c.yaw_sigma_deg for c in r.cameras] == [None, None, None]
    assert r.components[0].variance_factor is None


def test_a_weight_1e300_beside_weights_of_1_is_refused_naming_the_edge(tmp_path, capsys):
    """QA: such a weight gave a sigma of 2e135 deg without complaint."""
    import json

    from pipeline.cli.main import main

    m = tmp_path / "m.json"
    edges = [
        {"source": "a", "target": "b", "eta_rad": 0.1, "weight": 1e300},
        {"source": "b", "target": "c", "eta_rad": 0.2},
        {"source": "c", "target": "a", "eta_rad": -0.3},
    ]
    m.write_text(json.dumps({"cameras": ["a", "b", "c"], "edges": edges}))
    assert main(["estimate", str(m), "--out", str(tmp_path / "r.json")]) == 4
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "edges[0] ('a' -> 'b'): weight = 1e+300 is 1e+300 times the weight of edges[1]" in err
    assert "measurements.max_weight_ratio = 1e+12" in err
    edges[0]["weight"] = 1e11  # within the ratio: estimated
    m.write_text(json.dumps({"cameras": ["a", "b", "c"], "edges": edges}))
    assert main(["estimate", str(m), "--out", str(tmp_path / "r.json")]) == 0


def test_fl_stopped_by_its_iteration_cap_says_so_in_the_result(tmp_path, capsys):
    """QA: FL at its cap left only a log line, nothing in result.json."""
    import json
    from pathlib import Path

    from pipeline.cli.main import main

    m = Path(__file__).resolve().parents[2] / "configs" / "examples" / "measurements_grid4.json"
    out = tmp_path / "r.json"
    argv = ["estimate", str(m), "--out", str(out), "--method", "fl"]
    assert main([*argv, "--set", "so2.fl_max_iterations=3"]) == 0
    notes = json.loads(out.read_text())["notes"]
    capped = [n for n in notes if "without converging" in n]
    assert len(capped) == 1 and capped[0].startswith("component 0: the ")
    assert "stopped after 3 iterations" in capped[0] and "so2.fl_max_iterations" in capped[0]
    assert "without converging" in capsys.readouterr().out  # printed with the notes
    assert main([*argv, "--force"]) == 0  # the default cap converges: no such note
    assert not [n for n in json.loads(out.read_text())["notes"] if "without converging" in n]


# --- columns and --no-edges ------------------------------------------------------------


def _load_any(path):
    from pipeline.io.columnar import load_result_npz

    return load_result_npz(path) if str(path).endswith(".npz") else load_result(path)


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_no_edges_result_validates_and_keeps_the_yaws(tmp_path, rng, suffix):
    m, t, _ = grid_files(tmp_path, rng, n=6, noise_rad=0.3)
    full = estimate_file(m, tmp_path / f"full{suffix}", ground_truth=t)
    lean = estimate_file(m, tmp_path / f"lean{suffix}", ground_truth=t, edges=False)
    a, b = _load_any(tmp_path / f"full{suffix}"), _load_any(tmp_path / f"lean{suffix}")
    assert len(a.edges) == 60 and b.edges == () and len(lean.edges) == 0
    assert (a.edges_omitted, b.edges_omitted) == (None, True)
    # Exactly the same estimate: the yaws (and everything computed from every edge).
    assert [c.yaw_rad for c in b.cameras] == [c.yaw_rad for c in a.cameras]
    assert b.cameras == a.cameras == full.cameras
    assert b.metrics == a.metrics and b.components == a.components
    assert any("--no-edges" in n for n in b.notes) and not any("--no-edges" in n for n in a.notes)
    if suffix == ".json":
        data = json.loads((tmp_path / "lean.json").read_text())
        validate(data, "result", "lean.json")  # the schema knows edges_omitted
        assert data["edges_omitted"] is True and data["edges"] == []
        data["edges_omitted"] = "yes"
        with pytest.raises(SchemaError, match="edges_omitted"):
            validate(data, "result", "lean.json")
    text = cmd.format_report(lean)
    assert "36 cameras, 60 edges (not written: --no-edges), 1 component(s)" in text


def test_no_edges_flag(tmp_path, rng, capsys):
    m, _, _ = grid_files(tmp_path, rng)
    args = parse([str(m), "--out", str(tmp_path / "r.json"), "--no-edges"])
    assert args.no_edges and args.func(args) == 0
    assert "24 edges (not written: --no-edges)" in capsys.readouterr().out
    r = load_result(tmp_path / "r.json")
    assert r.edges == () and r.edges_omitted
    assert not parse([str(m), "--out", "x.json"]).no_edges


def test_column_result_equals_the_record_result(tmp_path, rng):
    """build_result_columns (what estimate writes) and build_result (what calibrate writes)
    give the same records and the same result.json, with an isolated camera, truth and a
    relative-weight variance factor; the JSON text from the columns is the same bytes."""
    from pipeline.graph.measurement_graph import MeasurementGraph
    from pipeline.io.result_builder import build_result, build_result_columns
    from pipeline.io.results import CameraColumns, EdgeColumns, result_to_json, write_result
    from pipeline.so2.estimate import estimate_network

    n = 5
    theta = rng.uniform(-np.pi, np.pi, n * n + 1)
    src, tgt = [], []
    for v in range(n * n):
        if v % n + 1 < n:
            src.append(v), tgt.append(v + 1)
        if v + n < n * n:
            src.append(v), tgt.append(v + n)
    s, t = np.array(src, np.int32), np.array(tgt, np.int32)
    eta = wrap(theta[s] - theta[t] + rng.uniform(-0.2, 0.2, s.size))
    ids = tuple(f"c{i}" for i in range(n * n)) + ("alone",)
    g = MeasurementGraph(ids, s, t, eta, rng.uniform(0.5, 2.0, s.size))
    config = CamnetConfig()
    est = estimate_network(g, config.so2)
    truth = dict(zip(ids, theta.tolist(), strict=True))
    kw = dict(truth_rad_by_id=truth, noise_sigma_rad=0.1, timing_s={"read": 0.5})
    cols = build_result_columns(g, est, config, **kw)
    recs = build_result(g, est, config, **kw)
    assert isinstance(cols.cameras, CameraColumns) and isinstance(cols.edges, EdgeColumns)
    assert type(recs.cameras) is tuple and type(recs.edges) is tuple
    assert cols.cameras == recs.cameras and cols.edges == recs.edges
    assert tuple(cols.cameras) == recs.cameras and cols.cameras[-1].status == "not_connected"
    assert cols.cameras[-1].reason == "no measurement edge touches this camera"
    assert result_to_json(cols) == result_to_json(recs)
    write_result(tmp_path / "c.json", cols)
    write_result(tmp_path / "r.json", recs)
    assert (tmp_path / "c.json").read_bytes() == (tmp_path / "r.json").read_bytes()


def test_column_checks_name_the_record(tmp_path, rng):
    import dataclasses

    from pipeline.io.columnar import write_result_npz
    from pipeline.io.results import CameraColumns, write_result

    m, _, _ = grid_files(tmp_path, rng)
    r = estimate_file(m, tmp_path / "r.json")
    arrays = dict(r.cameras.arrays)
    arrays["camera_yaw_sigma_deg"] = arrays["camera_yaw_sigma_deg"].copy()
    arrays["camera_yaw_sigma_deg"][3] = np.inf
    bad = dataclasses.replace(r, cameras=CameraColumns(arrays))
    with pytest.raises(SchemaError, match=r"at cameras\[3\]: yaw_sigma_deg: not a finite"):
        write_result(tmp_path / "bad.json", bad)
    arrays = dict(r.cameras.arrays, camera_status=r.cameras.arrays["camera_status"].copy())
    arrays["camera_status"][5] = "lost"
    bad = dataclasses.replace(r, cameras=CameraColumns(arrays))
    with pytest.raises(SchemaError, match=r"at cameras\[5\]: status: 'lost' is not one of"):
        write_result_npz(tmp_path / "bad.npz", bad)
    assert not (tmp_path / "bad.json").exists() and not (tmp_path / "bad.npz").exists()
