"""Tests of ``camnet bench distributed`` (benchmarks/distributed.py) on small graphs.

The counts of the fault-free stages follow from the topology (Algorithm 1: ``N - 1``
first-estimate messages in ``depth`` rounds, ``4 (M - N + 1)`` K messages in 2 rounds), the
oracle figures from the measured curve; ``--merge`` reprints exactly what the runs printed.
"""

from __future__ import annotations

import argparse
import json

import pytest

from benchmarks import distributed as bench
from pipeline.cli import main as cli
from pipeline.errors import ConfigError


@pytest.fixture(scope="module")
def small():
    """Rows of a 5 x 5 grid and a 4 x 4 triangular lattice (seed 0, Jacobi cap 3000)."""
    return {
        (fam, size): bench.measure_graph(fam, size, 0, 3000, cheb_local_max=3000)
        for fam, size in (("grid", 5), ("triangular", 4))
    }


def test_k_stage_counts_follow_the_topology(small):
    for k_rows, _, _ in small.values():
        tree, mc = k_rows
        n, m = tree["N"], tree["M"]
        assert (tree["algorithm"], mc["algorithm"]) == ("tree", "minimal-cycles")
        assert tree["fe_messages"] == n - 1 and tree["fe_rounds"] == tree["tree_depth"]
        assert tree["k_messages"] == 4 * (m - n + 1) and tree["k_rounds"] == 2
        # Algorithm 2: one round for the measurements, then the chain of cycle dependencies.
        assert mc["k_rounds"] == mc["dependency_chain"] + 1
        assert mc["k_ratio_mc_over_tree"] == round(mc["k_messages"] / tree["k_messages"], 4)
        assert mc["k_ratio_mc_over_tree"] > 1  # Sec. 6.2: "a greater amount of communication"
        assert tree["total_rounds"] == tree["fe_rounds"] + 2 + tree["step_c_rounds"]


def test_step_c_oracle_figures_and_stop_rule(small):
    for k_rows, c_rows, curves in small.values():
        m = k_rows[0]["M"]
        by = {r["method"]: r for r in c_rows}
        assert list(by) == list(bench.METHODS)
        for method in ("chebyshev", "jacobi"):
            r = by[method]
            assert r["same_system_both_algorithms"]
            # The reference is the LU solve refined (centralised_solution): small correction.
            assert r["reference"] == "lu+3" and 0 <= r["reference_lu_correction_rad"] < 1e-12
            assert not r["predicted_1e-6"] and not r["predicted_1e-9"]
            assert r["rounds_to_1e-6"] < r["rounds_to_1e-9"] <= r["iterations_done"]
            # Synchronous: one message per adjacency entry (2M) per round.
            assert r["messages_to_1e-9"] == r["rounds_to_1e-9"] * 2 * m
            # The stop rule stops after the oracle's 1e-9 and closer than it.
            assert r["rule_rounds"] > r["rounds_to_1e-9"] and r["rule_error_rad"] < 1e-9
            curve = [c for c in curves if c["method"] == method]
            assert curve[0]["iteration"] == 0 and curve[0]["error_rad"] == r["initial_error_rad"]
        assert by["chebyshev"]["rounds_to_1e-9"] < by["jacobi"]["rounds_to_1e-9"]


def test_prediction_past_the_cap_matches_the_measured_rounds(small):
    # Jacobi capped at 60 rounds: the figure to 1e-9 is predicted from the error at the cap
    # and the spectral radius; within 5 % of the one measured without a cap (measured: the
    # slow mode dominates after a few dozen rounds on these graphs; seen < 2 %).
    _, c_rows, _ = bench.measure_graph("grid", 5, 0, 60, cheb_local_max=3000)
    capped = {r["method"]: r for r in c_rows}["jacobi"]
    full = {r["method"]: r for r in small[("grid", 5)][1]}["jacobi"]
    assert capped["predicted_1e-9"] and capped["iterations_done"] == 60
    assert capped["rounds_to_1e-9"] == pytest.approx(full["rounds_to_1e-9"], rel=0.05)


def test_merge_round_trip_keeps_the_printed_figures(small, tmp_path):
    # Through the CSVs and back: ints stay ints, bools bools, None "-" (same summary).
    grid, tri = small[("grid", 5)], small[("triangular", 4)]
    rows = (grid[0] + tri[0], grid[1] + tri[1], grid[2] + tri[2], [])
    bench.write_outputs(tmp_path, ["grid", "triangular"], *rows, plots=False)
    families, k_rows, c_rows, curves, loss_rows, _, _ = bench.merge_runs([tmp_path])
    assert families == ["grid", "triangular"] and curves == rows[2] and loss_rows == []
    assert bench.summary_text(k_rows, c_rows, []) == bench.summary_text(rows[0], rows[1], [])


@pytest.mark.slow  # five plots through the CLI: ~40 s on the loaded 2-core machine
def test_merge_reprints_the_runs_and_later_graphs_replace_earlier(small, tmp_path):
    grid, tri = small[("grid", 5)], small[("triangular", 4)]
    a, b = tmp_path / "a", tmp_path / "b"
    rows_a = (grid[0] + tri[0], grid[1] + tri[1], grid[2] + tri[2], [])
    bench.write_outputs(a, ["grid", "triangular"], *rows_a, plots=False)
    # b re-measured the triangular lattice (marked by its K time): its rows win.
    tri_b = [{**r, "k_time_s": 99.0} for r in tri[0]]
    # ... and its Jacobi stalled above 1e-9 (a floor: no count, an empty cell in the CSV).
    tri_c = [
        {**r, "rounds_to_1e-9": None, "error_floor_rad": 2e-9} if r["method"] == "jacobi" else r
        for r in tri[1]
    ]
    bench.write_outputs(b, ["triangular"], tri_b, tri_c, tri[2], [], plots=False)
    for d, cmd in ((a, "run a"), (b, "run b")):
        (d / "meta.json").write_text(
            json.dumps({"command": cmd, "seeds": {"seed": 0}, "jacobi_max": 3000})
        )
    out = tmp_path / "m"
    assert cli.main(["bench", "distributed", "--merge", str(a), str(b), "--out", str(out)]) == 0
    expected = bench.summary_text(grid[0] + tri_b, grid[1] + tri_c, [])
    assert (out / "summary.txt").read_text() == expected
    assert expected.splitlines()[5].endswith("  99")  # triangular (from b) after the grid
    meta = json.loads((out / "meta.json").read_text())
    assert [s["command"] for s in meta["merged_from"]] == ["run a", "run b"]
    assert meta["families"] == ["grid", "triangular"] and meta["jacobi_max"] == 3000
    for name in ("messages.png", "rounds.png", "step_c.png", "curves.png", "time.png"):
        assert (out / name).stat().st_size > 0


def test_merge_refuses_other_settings_and_foreign_folders(small, tmp_path):
    grid = small[("grid", 5)]
    dirs = []
    for name, cap in (("a", 3000), ("b", 1000)):
        d = tmp_path / name
        bench.write_outputs(d, ["grid"], *grid, [], plots=False)
        (d / "meta.json").write_text(json.dumps({"seeds": {"seed": 0}, "jacobi_max": cap}))
        dirs.append(d)
    with pytest.raises(ConfigError, match=r"--merge .*b: seed / --jacobi-max"):
        bench.merge_runs(dirs)
    with pytest.raises(ConfigError, match=r"no distributed.csv"):
        bench.merge_runs([tmp_path / "nothing"])
    args = argparse.Namespace(merge=[str(dirs[0])], out=None, seed=0)
    with pytest.raises(ConfigError, match="--merge needs --out"):
        bench.run(args)
