"""Smoke tests of ``camnet bench paper`` / ``bench scale`` and their harness (seconds in total).

The reference libraries' sign conventions are pinned by noise-free recoveries: a wrong sign
at a boundary (GTSAM's between-factor direction, COLMAP's +y gravity axis) turns ``theta``
into ``-theta`` and fails them.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import importlib.util
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks import _common
from benchmarks import references as refs
from pipeline.errors import ConfigError
from pipeline.geometry.angles import wrap
from pipeline.graph.measurement_graph import MeasurementGraph


def _grid(n: int, rng: np.random.Generator, eps_bar: float = 0.0, flip: bool = True):
    """n x n grid with mixed edge orientations; returns graph, theta_bar, K_bar."""
    idx = np.arange(n * n).reshape(n, n)
    s = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    t = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    if flip:  # reverse every other edge so both orientations occur
        sw = np.arange(s.size) % 2 == 1
        s[sw], t[sw] = t[sw].copy(), s[sw].copy()
    theta = rng.uniform(-np.pi, np.pi, n * n)
    theta[0] = 0.0
    eps = rng.uniform(-eps_bar, eps_bar, s.size)
    x = theta[s] - theta[t] + eps
    k_bar = np.floor((x + np.pi) / (2 * np.pi)).astype(np.int64)
    g = MeasurementGraph(
        tuple(f"c{i}" for i in range(n * n)),
        s.astype(np.int32),
        t.astype(np.int32),
        wrap(x),
        np.ones(s.size),
    )
    return g, theta, k_bar


def _case_sleep(seconds: float) -> dict:
    """A run_case target: sleeps, then reports."""
    time.sleep(seconds)
    return {"slept_s": seconds, "array": np.arange(3)}


def _case_fail() -> dict:
    raise RuntimeError("boom in the child")


# --- _common ---------------------------------------------------------------------------


def test_format_table_hand_case():
    rows = [{"a": 1, "b": 0.5, "c": None}, {"a": 22, "b": float("nan"), "c": "x"}]
    assert _common.format_table(rows, ["a", "b", "c"]).splitlines() == [
        "a   b    c",
        "--  ---  -",
        "1   0.5  -",
        "22  nan  x",
    ]


def test_write_csv_round_trip_plain_and_gzip(tmp_path):
    rows = [{"n": 3, "W": 0.1234567890123}, {"n": 4, "W": None, "extra": "e"}]
    p = _common.write_csv(tmp_path / "a.csv", rows)
    got = list(csv.DictReader(p.open()))
    assert got == [
        {"n": "3", "W": "0.1234567890123", "extra": ""},
        {"n": "4", "W": "", "extra": "e"},
    ]
    pz = _common.write_csv(tmp_path / "a.csv.gz", rows, ["W", "n"])
    with gzip.open(pz, "rt") as fh:
        assert fh.readline().strip() == "W,n"


def test_write_meta_records_machine_and_command(tmp_path):
    p = _common.write_meta(
        tmp_path,
        command=["camnet", "bench", "x"],
        seeds={"base": 3},
        timings_s={"total": 1.5},
        extra={"note": np.float64(2.0)},
    )
    meta = json.loads(p.read_text())
    assert meta["command"] == "camnet bench x"
    assert meta["seeds"] == {"base": 3} and meta["timings_s"] == {"total": 1.5}
    assert meta["note"] == 2.0
    assert meta["machine"]["cores_logical"] >= 1
    assert meta["machine"]["versions"]["numpy"] == np.__version__


def test_run_case_ok_timeout_and_error():
    target = "tests.benchmarks.test_bench_smoke:"
    ok = _common.run_case(target + "_case_sleep", {"seconds": 0.0}, budget_s=60)
    assert ok.status == "ok", ok.error
    assert ok.value == {"slept_s": 0.0, "array": [0, 1, 2]}
    # the child's peak RSS includes numpy: tens of MB, far below a GB
    assert 10e6 < ok.maxrss_bytes < 1e9 and ok.baseline_rss_bytes <= ok.maxrss_bytes
    t0 = time.perf_counter()
    late = _common.run_case(target + "_case_sleep", {"seconds": 30.0}, budget_s=0.5)
    assert late.status == "timeout" and late.value is None
    assert 0.5 <= time.perf_counter() - t0 < 10.0
    assert late.error == "did not finish within 0.5 s"
    bad = _common.run_case(target + "_case_fail", {}, budget_s=60)
    assert bad.status == "error" and "boom in the child" in bad.error
    with pytest.raises(ValueError, match="expected 'module:function'"):
        _common.run_case("no_colon", {}, budget_s=1)


# --- reference solvers -----------------------------------------------------------------


def test_tree_potential_hand_case():
    # path 0 -> 1 <- 2: edge (0,1) says x0 - x1 = 2, edge (2,1) says x2 - x1 = 5
    g = MeasurementGraph(
        ("a", "b", "c"),
        np.array([0, 2], np.int32),
        np.array([1, 1], np.int32),
        np.zeros(2),
        np.ones(2),
    )
    assert refs.tree_potential(g, np.array([2, 5])).tolist() == [0, -2, 3]
    g2 = MeasurementGraph(
        ("a", "b", "c"), np.array([0], np.int32), np.array([1], np.int32), np.zeros(1), np.ones(1)
    )
    with pytest.raises(ValueError, match="BFS reaches 2 of 3 cameras"):
        refs.tree_potential(g2, np.array([1.0]))


def test_same_k_class_on_grid(rng):
    g, _, _ = _grid(4, rng)
    h = rng.integers(-3, 4, g.num_cameras)
    k = rng.integers(-2, 3, g.num_edges)
    lifted = k + h[g.source] - h[g.target]
    assert refs.same_k_class(g, lifted, k)
    bumped = lifted.copy()
    bumped[7] += 1  # changes the sum over a cycle through edge 7
    assert not refs.same_k_class(g, bumped, k)


def test_laplacian_reference_solve_hand_and_noise_free(rng):
    g1 = MeasurementGraph(
        ("a", "b"), np.array([0], np.int32), np.array([1], np.int32), np.array([0.5]), np.ones(1)
    )
    r1 = refs.laplacian_reference_solve(g1)
    assert r1.theta.tolist() == pytest.approx([0.0, -0.5], abs=1e-12)  # theta_0 - theta_1 = 0.5
    g, theta, k_bar = _grid(12, rng)
    r = refs.laplacian_reference_solve(g, k_bar)
    assert np.max(np.abs(r.theta - theta)) < 1e-7
    assert r.rel_residual <= 1e-10 and 1 <= r.iterations <= 100
    assert r.total_s >= r.setup_s + r.solve_s > 0


def test_tree_chain_init_noise_free(rng):
    g, theta, _ = _grid(5, rng)
    assert np.max(np.abs(wrap(refs.tree_chain_init(g) - theta))) < 1e-12


@pytest.mark.parametrize("name", list(refs.REFERENCE_SOLVERS))
def test_reference_solver_noise_free_and_noisy(name, rng):
    module = refs.REFERENCE_SOLVERS[name][1]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed (bench extra)")
    fn = refs.REFERENCE_SOLVERS[name][0]
    g, theta, _ = _grid(5, rng)
    est = fn(g)
    assert est.shape == (25,) and est[0] == 0.0
    # Shonan stops at its LM tolerances (errors ~1e-4 rad); a sign error would give ~1 rad
    tol = 1e-3 if name == "shonan2" else 1e-6
    assert np.max(np.abs(wrap(est - theta))) < tol
    # negated measurements are the mirror problem: the estimate must follow (a test that can
    # fail on a sign error at the boundary)
    gm = MeasurementGraph(g.camera_ids, g.source, g.target, wrap(-g.eta_rad), g.weight)
    assert np.max(np.abs(wrap(fn(gm) + theta))) < tol
    gn, thn, _ = _grid(6, rng, eps_bar=math.pi / 8)
    w = float(np.mean(wrap(fn(gn) - thn) ** 2))
    assert 1e-4 < w < 1.0  # noise makes the error non-zero, the solver keeps it small


# --- bench paper -----------------------------------------------------------------------


def test_theory_w_hand_cases():
    from benchmarks.paper import theory_w

    # 2 x 2 grid = 4-ring, anchor 0: R = 0, 3/4, 3/4, 1 (unit resistors); sigma^2 = eps^2 / 3
    assert theory_w(2, 0.3) == pytest.approx(0.3**2 / 3 * 2.5 / 4, rel=1e-12)
    # 3 x 1 is not square; the 3 x 3 grid's sum of resistances from a corner, by hand with
    # symmetry and Kirchhoff (the solver here is independent of the estimators' metrics):
    # two-sided band around the series/parallel bounds 1 <= R_far <= 4 for the far corner
    w3 = theory_w(3, 1.0) * 3 * 9  # = sum_v R_v1
    assert 6.0 < w3 < 12.0


def test_align_k_and_metrics_perfect_estimate(rng):
    from benchmarks.paper import align_k, k_of_region, trial_metrics

    g, theta, k_bar = _grid(4, rng, eps_bar=0.2)
    # the truth itself, written with whole turns added at some cameras, is a perfect estimate
    turns = rng.integers(-2, 3, g.num_cameras)
    turns[0] = 0
    shifted = theta + 2 * np.pi * turns
    k_shift = k_of_region(g, shifted)
    assert np.sum((k_shift - k_bar) ** 2) > 0  # the raw comparison looks wrong...
    np.testing.assert_array_equal(align_k(g, k_shift, shifted, theta), k_bar)  # ...aligned not
    m = trial_metrics(g, theta, k_bar, wrap(shifted))
    assert m["W"] < 1e-25 and m["eK"] == 0.0 and m["k_class_ok"]


def test_run_paper_smoke(tmp_path):
    from benchmarks.paper import SUMMARY_COLUMNS, Sweep, run_paper

    methods = ["tree-comb", "minimal-cycles", "fl-fundamental", "fl-minimal", "spectral"]
    sweeps = (
        Sweep("pi8", math.pi / 8, (3, 5), 8),
        Sweep("pi3", math.pi / 3, (3,), 2),
        Sweep("zero", 0.0, (3,), 2),
    )
    res = run_paper(
        out_dir=tmp_path, seed=5, sweeps=sweeps, methods=methods, command="test", plots=False
    )
    for kind in ("summary", "trials", "meta"):
        assert res.files[kind].exists(), kind
    with res.files["summary"].open() as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == SUMMARY_COLUMNS
    assert len(res.summary) == (2 + 1 + 1) * len(methods)
    assert len(res.trials) == (2 * 8 + 2 + 2) * len(methods)
    by = {(r["sweep"], r["n"], r["method"]): r for r in res.summary}
    for n in (3, 5):
        mc = by[("pi8", n, "minimal-cycles")]
        # Remark 5.1: 4 * pi/8 < pi, so the minimal cycles always find the K class
        assert mc["k_class_ok"] == 8 and mc["eK_mean"] == 0.0
        # mean W near theory (8 trials: single-trial W varies ~100%): a two-sided band
        assert 0.3 * mc["theory_W"] < mc["W_mean"] < 2.0 * mc["theory_W"]
        assert by[("pi8", n, "fl-minimal")]["W_mean"] == pytest.approx(mc["W_mean"], rel=1e-6)
    for m in methods:  # noise free: every method exact, K class right
        r = by[("zero", 3, m)]
        assert r["W_mean"] < 1e-14 and r["k_class_ok"] == 2, m
    meta = json.loads(res.files["meta"].read_text())
    assert meta["command"] == "test" and meta["seeds"]["base_seed"] == 5
    assert set(meta["methods"]) == set(methods)


@pytest.mark.slow
def test_paper_figures_are_written(tmp_path):
    from benchmarks.paper import Sweep, _plot

    sweeps = (Sweep("pi8", 0.4, (3, 4), 1), Sweep("pi3", 1.0, (3,), 1))
    summary = [
        {
            "sweep": sw.name,
            "n": n,
            "N": n * n,
            "method": m,
            "W_mean": 0.1 * n,
            "W_se": 0.01,
            "theory_W": 0.09 * n,
            "eK_mean": 0.0,
        }
        for sw in sweeps
        for n in sw.sizes
        for m in ("tree-comb", "minimal-cycles", "fl-fundamental", "fl-minimal")
    ]
    files = _plot(tmp_path, summary, sweeps)
    for kind in ("fig7", "fig8", "all"):
        assert files[kind].stat().st_size > 10_000, kind  # a drawn PNG, not an empty file
        assert files[kind].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_merge_paper_runs_equals_one_run(tmp_path):
    from benchmarks.paper import Sweep, merge_paper_runs, run_paper
    from pipeline.errors import ConfigError

    sw = (Sweep("pi8", math.pi / 8, (3, 4), 3), Sweep("pi3", math.pi / 3, (3,), 2))
    kw = {"seed": 4, "sweeps": sw, "plots": False}
    one = run_paper(out_dir=tmp_path / "one", methods=["tree-comb", "spectral"], **kw)
    run_paper(out_dir=tmp_path / "a", methods=["spectral"], **kw)
    run_paper(out_dir=tmp_path / "b", methods=["tree-comb"], **kw)
    merged = merge_paper_runs(tmp_path / "m", [tmp_path / "a", tmp_path / "b"])
    keys = ("sweep", "n", "method", "trials", "W_mean", "W_se", "eK_mean", "k_class_ok")
    assert [tuple(r[k] for k in keys) for r in merged.summary] == [
        tuple(r[k] for k in keys) for r in one.summary
    ]
    assert sorted(r["W"] for r in merged.trials) == sorted(r["W"] for r in one.trials)
    assert (tmp_path / "m" / "fig7.png").exists()
    meta = json.loads((tmp_path / "m" / "meta.json").read_text())
    assert [Path(f["folder"]).name for f in meta["merged_from"]] == ["a", "b"]
    with pytest.raises(ConfigError, match=r"method\(s\) spectral twice"):
        merge_paper_runs(tmp_path / "x", [tmp_path / "a", tmp_path / "one"])
    run_paper(out_dir=tmp_path / "c", methods=["minimal-cycles"], **{**kw, "seed": 5})
    with pytest.raises(ConfigError, match=r"c: its base seed differs"):
        merge_paper_runs(tmp_path / "x", [tmp_path / "a", tmp_path / "c"])
    with pytest.raises(ConfigError, match=r"nothing: not a bench paper folder"):
        merge_paper_runs(tmp_path / "x", [tmp_path / "nothing"])


def test_run_paper_same_measurements_for_every_method(tmp_path):
    from benchmarks.paper import Sweep, run_paper

    sw = (Sweep("pi8", math.pi / 8, (4,), 3),)
    a = run_paper(
        out_dir=tmp_path / "a", seed=1, sweeps=sw, methods=["minimal-cycles"], plots=False
    )
    b = run_paper(
        out_dir=tmp_path / "b",
        seed=1,
        sweeps=sw,
        methods=["tree-comb", "minimal-cycles"],
        plots=False,
    )
    wa = [r["W"] for r in a.trials]
    wb = [r["W"] for r in b.trials if r["method"] == "minimal-cycles"]
    assert wa == wb  # seeds depend on (seed, sweep, n, trial), not on the method list
    c = run_paper(
        out_dir=tmp_path / "c", seed=2, sweeps=sw, methods=["minimal-cycles"], plots=False
    )
    assert [r["W"] for r in c.trials] != wa


def test_run_paper_rejects_unknown_method(tmp_path):
    from benchmarks.paper import run_paper

    with pytest.raises(ConfigError, match="--methods: unknown method 'magic'; choose from"):
        run_paper(out_dir=tmp_path, methods=["magic"])


# --- bench scale -----------------------------------------------------------------------


def test_measure_case_in_process():
    from benchmarks.scale import measure_case

    r = measure_case(family="grid", size=12, method="minimal-cycles", seed=0)
    assert (r["N"], r["M"]) == (144, 2 * 12 * 11)
    assert r["k_class_ok"] is True  # squares: 4 * pi/8 < pi
    assert r["W"] == pytest.approx(r["W_true_K"], rel=1e-6)  # right K: step C = reference
    for key in ("tree_s", "cycles_s", "k_s", "step_c_s", "estimate_s", "ref_s"):
        assert r[key] >= 0.0, key
    assert r["ref_rel_residual"] <= 1e-10
    assert r["estimate_s"] >= r["tree_s"] + r["cycles_s"] + r["k_s"] + r["step_c_s"]


@pytest.mark.slow
def test_run_scale_smoke(tmp_path):
    from benchmarks.scale import COLUMNS, run_scale

    rows = run_scale(
        out_dir=tmp_path,
        cases=["grid-20"],
        methods=["minimal-cycles"],
        budget_s=120,
        command="test",
    )
    assert len(rows) == 1
    r = rows[0]
    assert r["status"] == "ok", r.get("note")
    assert r["N"] == 400 and r["k_class_ok"] is True
    # T-minimal cycles of a grid are its unit squares; none carries |r eps| >= pi at pi/8.
    assert (r["cycles_max_length"], r["cycles_eps_ge_pi"], r["cycles_k_wrong"]) == (4, 0, 0)
    assert 0 < r["ratio_total"] and r["ratio_total"] == pytest.approx(r["estimate_s"] / r["ref_s"])
    assert 50 < r["peak_rss_mb"] < 4000
    with (tmp_path / "scale.csv").open() as fh:
        assert tuple(next(csv.reader(fh))) == COLUMNS
    assert (tmp_path / "scale_time.png").exists() and (tmp_path / "meta.json").exists()


def test_cycle_diagnosis_counts_the_cycle_the_rounding_cannot_unwrap():
    # A ring of 8 with eps = 0.45 rad on every edge: the one cycle's noise sum is 3.6 >= pi,
    # so its misclosure wraps to 3.6 - 2 pi and the rounding picks the other K.
    from benchmarks.scale import _cycle_diagnosis
    from pipeline.config import SO2Config
    from pipeline.graph.measurement_graph import MeasurementGraph
    from pipeline.so2.estimate import estimate_yaws
    from synth.graphs import SyntheticTruth

    n = 8
    s = np.arange(n)
    eps = np.full(n, 0.45)
    g = MeasurementGraph(tuple(f"c{i}" for i in range(n)), s, (s + 1) % n, eps, np.ones(n))
    truth = SyntheticTruth(np.zeros(n), eps, np.zeros(n, np.int64), 0.26)
    cfg = SO2Config(yaw_std="none")
    _, info = estimate_yaws(g, cfg)
    d = _cycle_diagnosis(g, truth, cfg, info.k_hat)
    assert d == {
        "cycles_max_length": 8,
        "cycles_long": 0,
        "cycles_eps_ge_pi": 1,
        "cycles_k_wrong": 1,
    }
    # With eps = 0.35 (sum 2.8 < pi) the same cycle is unwrapped right.
    g2 = MeasurementGraph(g.camera_ids, g.source, g.target, np.full(n, 0.35), g.weight)
    truth2 = SyntheticTruth(np.zeros(n), np.full(n, 0.35), np.zeros(n, np.int64), 0.2)
    _, info2 = estimate_yaws(g2, cfg)
    assert _cycle_diagnosis(g2, truth2, cfg, info2.k_hat)["cycles_k_wrong"] == 0


def test_merge_scale_runs_later_rows_replace_earlier(tmp_path):
    from benchmarks import _common
    from benchmarks.scale import COLUMNS, merge_scale_runs, read_scale_csv
    from pipeline.errors import ConfigError

    def run_dir(name, rows, seed=0):
        d = tmp_path / name
        _common.write_csv(d / "scale.csv", rows, COLUMNS)
        (d / "meta.json").write_text(json.dumps({"command": name, "seeds": {"base_seed": seed}}))
        return d

    base = {"family": "grid", "N": 400, "status": "ok", "estimate_s": 0.1, "ref_s": 0.2}
    a = run_dir(
        "a",
        [
            {**base, "case": "grid-20", "method": "minimal-cycles", "W": 0.5},
            {**base, "case": "grid-20", "method": "shonan2", "W": 0.7},
            {**base, "case": "grid-100", "family": "grid", "method": "minimal-cycles", "W": 0.4},
        ],
    )
    b = run_dir("b", [{**base, "case": "grid-20", "method": "minimal-cycles", "W": 0.25}])
    rows = merge_scale_runs(tmp_path / "m", [a, b])
    got = {(r["case"], r["method"]): (r["W"], Path(r["source"]).name) for r in rows}
    assert got == {
        ("grid-20", "minimal-cycles"): (0.25, "b"),
        ("grid-20", "shonan2"): (0.7, "a"),
        ("grid-100", "minimal-cycles"): (0.4, "a"),
    }
    assert [r["case"] for r in rows] == ["grid-20", "grid-20", "grid-100"]  # case order
    assert len(read_scale_csv(tmp_path / "m" / "scale.csv")) == 3
    meta = json.loads((tmp_path / "m" / "meta.json").read_text())
    assert [m["command"] for m in meta["merged_from"]] == ["a", "b"]
    with pytest.raises(ConfigError, match=r"c: base seed 3, not 0"):
        merge_scale_runs(tmp_path / "x", [a, run_dir("c", [], seed=3)])
    with pytest.raises(ConfigError, match=r"nothing: no scale.csv"):
        merge_scale_runs(tmp_path / "x", [tmp_path / "nothing"])


def test_run_scale_rejects_unknown_case_and_method(tmp_path):
    from benchmarks.scale import run_scale

    with pytest.raises(ConfigError, match="--sizes: unknown case 'grid-7'; choose from grid-100"):
        run_scale(out_dir=tmp_path, cases=["grid-7"])
    with pytest.raises(ConfigError, match="--methods: unknown method 'magic'"):
        run_scale(out_dir=tmp_path, cases=["grid-20"], methods=["magic"])


def test_run_scale_reports_did_not_finish_and_skips_larger(tmp_path, monkeypatch):
    from benchmarks import scale

    calls = []

    def fake_run_case(target, kwargs, *, budget_s, env=None):
        calls.append(kwargs["size"])
        return _common.CaseResult(
            "timeout", None, budget_s, None, None, f"did not finish within {budget_s:g} s"
        )

    monkeypatch.setattr(scale._common, "run_case", fake_run_case)
    rows = scale.run_scale(
        out_dir=tmp_path, cases=["grid-20", "grid-100"], methods=["tree"], budget_s=3, plots=False
    )
    assert calls == [20]  # the larger grid is not attempted
    assert [r["status"] for r in rows] == ["did not finish", "skipped"]
    assert rows[1]["note"] == "did not finish at grid-20"


# --- the command line ------------------------------------------------------------------


def _bench_parser():
    from pipeline.cli import bench

    p = argparse.ArgumentParser(prog="camnet")
    bench.add_parser(p.add_subparsers(dest="command"))
    return p


def test_cli_bench_paper_runs_and_prints_table(tmp_path, capsys):
    args = _bench_parser().parse_args(
        [
            "bench",
            "paper",
            "--trials",
            "2",
            "--sizes",
            "3..4",
            "--sizes-large-noise",
            "3",
            "--methods",
            "minimal-cycles,tree-comb",
            "--no-plots",
            "--out",
            str(tmp_path),
        ]
    )
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].split() == [
        "sweep",
        "n",
        "N",
        "method",
        "trials",
        "W_mean",
        "W_se",
        "theory_W",
        "eK_mean",
        "k_class_ok",
        "time_mean_s",
    ]
    assert "pi3" in out and (tmp_path / "summary.csv").exists()


def test_cli_bench_errors_are_one_line(tmp_path, capsys, monkeypatch):
    from pipeline.cli import bench

    p = _bench_parser()
    args = p.parse_args(["bench", "paper", "--trials", "0", "--out", str(tmp_path)])
    with pytest.raises(ConfigError, match="--trials 0: must be at least 1"):
        args.func(args)
    args = p.parse_args(["bench", "scale", "--trials", "3"])
    with pytest.raises(ConfigError, match="bench scale runs one trial per case"):
        args.func(args)
    with pytest.raises(SystemExit):
        p.parse_args(["bench", "paper", "--sizes", "1..3"])
    assert "grid sides must be integers >= 2" in capsys.readouterr().err
    monkeypatch.setitem(bench.BENCHMARKS, "ghost", ("benchmarks.no_such_bench", "missing"))
    p = _bench_parser()
    with pytest.raises(SystemExit) as exc:
        p.parse_args(["bench", "ghost"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "benchmark module benchmarks.no_such_bench is not available" in err
    args = p.parse_args(["bench"])
    with pytest.raises(ConfigError, match="bench: name a benchmark: paper, scale"):
        args.func(args)


def test_read_scale_csv_round_trip(tmp_path):
    from benchmarks.scale import COLUMNS, read_scale_csv

    rows = [
        {
            "case": "grid-20",
            "N": 400,
            "method": "tree",
            "status": "ok",
            "W": 0.25,
            "k_class_ok": False,
            "note": None,
        },
        {
            "case": "grid-100",
            "method": "tree",
            "status": "skipped",
            "note": "did not finish at grid-20",
        },
    ]
    _common.write_csv(tmp_path / "scale.csv", rows, COLUMNS)
    back = read_scale_csv(tmp_path / "scale.csv")
    assert back == [
        {
            "case": "grid-20",
            "N": 400,
            "method": "tree",
            "status": "ok",
            "W": 0.25,
            "k_class_ok": False,
        },
        {
            "case": "grid-100",
            "method": "tree",
            "status": "skipped",
            "note": "did not finish at grid-20",
        },
    ]


def test_run_paper_records_a_reference_failure_and_goes_on(tmp_path, monkeypatch):
    from benchmarks import paper

    def flaky(graph):
        raise RuntimeError("Shonan::run did not converge for given max_p")

    monkeypatch.setitem(refs.REFERENCE_SOLVERS, "shonan2", (flaky, "gtsam"))
    monkeypatch.setattr(refs, "available_references", lambda: ["shonan2"])
    res = paper.run_paper(
        out_dir=tmp_path,
        sweeps=(paper.Sweep("pi8", 0.3, (3,), 2),),
        methods=["minimal-cycles", "shonan2"],
        plots=False,
    )
    by = {r["method"]: r for r in res.summary}
    assert by["shonan2"]["failed"] == 2 and by["shonan2"]["trials"] == 2
    assert by["minimal-cycles"]["failed"] == 0 and by["minimal-cycles"]["k_class_ok"] == 2
    fails = [r["failure"] for r in res.trials if r["method"] == "shonan2"]
    assert fails == ["RuntimeError: Shonan::run did not converge for given max_p"] * 2


def test_small_grids_timing_rows():
    from benchmarks.small_grids import time_small_grids

    rows = time_small_grids((3, 4), draws=2, methods=["minimal-cycles", "tree-comb"])
    assert [(r["n"], r["method"]) for r in rows] == [
        (3, "minimal-cycles"),
        (3, "tree-comb"),
        (4, "minimal-cycles"),
        (4, "tree-comb"),
    ]
    assert all(r["median_ms"] > 0 for r in rows)
    assert [r["ratio"] for r in rows if r["method"] == "minimal-cycles"] == [1.0, 1.0]


def _tree_digest(folder: Path) -> dict:
    import hashlib

    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_bench_without_out_writes_a_fresh_folder_never_the_committed_results(
    tmp_path, monkeypatch, capsys
):
    """QA: the README's ``camnet bench paper --trials 20`` overwrote benchmarks/results/paper."""
    from pipeline.cli.main import main

    committed = _common.RESULTS_DIR / "paper"
    before = _tree_digest(committed)
    monkeypatch.chdir(tmp_path)
    argv = [
        "bench",
        "paper",
        "--trials",
        "1",
        "--sizes",
        "3",
        "--sizes-large-noise",
        "3",
        "--methods",
        "minimal-cycles",
        "--no-plots",
        "--no-references",
    ]
    assert main(argv) == 0
    assert main(argv) == 0  # a second run: another fresh folder, the first one kept
    capsys.readouterr()
    runs = sorted((tmp_path / "bench-out").iterdir())
    assert len(runs) == 2 and all(r.name.startswith("paper-2") for r in runs)
    assert all((r / "summary.csv").is_file() for r in runs)
    assert _tree_digest(committed) == before


def test_every_benchmark_defaults_to_the_fresh_folder():
    """Every ``camnet bench`` module takes its default from ``_common.default_out_dir``."""
    import datetime

    from pipeline.cli.bench import BENCHMARKS

    for name, (module, _) in BENCHMARKS.items():
        src = (Path(_common.__file__).parent / f"{module.split('.')[1]}.py").read_text()
        if name == "edge-sigma":  # reads calibrate folders and prints: writes no file
            assert "open(" not in src and "write_text(" not in src and "savefig(" not in src
            continue
        assert "_common.default_out_dir(" in src, name
        assert "RESULTS_DIR" not in src, name
    t = datetime.datetime(2026, 5, 1, 12, 0, 0, tzinfo=datetime.timezone.utc)
    out = _common.default_out_dir("scale", now=t)
    assert out == Path.cwd() / "bench-out" / "scale-20260501T120000Z"
    assert _common.RESULTS_DIR not in out.parents


def test_scale_replot_needs_an_explicit_out(capsys):
    from pipeline.cli.main import main

    assert main(["bench", "scale", "--replot"]) == 2
    assert "--replot needs --out" in capsys.readouterr().err


@pytest.mark.slow  # three fresh interpreters: ~15 s
def test_process_bench_sides_and_forms(tmp_path):
    """``camnet bench process``: --sides in both spellings; one tiny grid in every form
    (three fresh ``estimate`` processes), the no-edges result smaller than the full one."""
    from benchmarks import process

    assert process._sides(["100", "300", "1000"]) == process._sides(["100,300,1000"])
    assert process._sides(["100,300", "1000"]) == [100, 300, 1000]
    rows, summary = process.run_process_bench(
        tmp_path, sides=[6], forms=[f[0] for f in process.FORMS], repeats=1, timeout_s=300
    )
    assert [r["returncode"] for r in rows] == [0, 0, 0]
    by_form = {s["form"]: s for s in summary}
    assert set(by_form) == {"json", "npz", "npz-no-edges"}
    assert by_form["npz-no-edges"]["output_mb"] < by_form["npz"]["output_mb"]
    assert all(s["ratio_cpu"] > 0 and s["median_cpu_s"] > 0 for s in summary)
