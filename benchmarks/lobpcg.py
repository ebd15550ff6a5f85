"""``camnet bench lobpcg``: camnet's own LOBPCG against ``scipy.sparse.linalg.lobpcg``.

Issue 10 asks for scipy's solver in the spectral baseline unless the own one is measurably
better. Both run inside :func:`pipeline.so2.spectral.estimate_spectral` on the same matrix
(``D^-1/2 H D^-1/2``), the same AMG preconditioner, the same start ``D^1/2 1`` and the same
tolerance (``so2.spectral_tol``); only ``so2.spectral_solver`` differs (``lobpcg`` /
``scipy-lobpcg``). Graphs: square grids with noise uniform on ``[-pi/8, pi/8]``
(:func:`synth.graphs.make_measurements`, seed = the side). The two solvers alternate,
``--repeats`` times each, in one process; the table gives the median CPU seconds of the
whole spectral estimate (matrix, AMG set-up and solve; the set-up is the same for both),
the iterations, the relative eigen-residual, ``W`` (paper eq. 3, anchored) and the ratio
scipy / own of the median CPU time.

Outputs in ``--out``: ``lobpcg.csv`` (one row per run), ``summary.csv`` and ``meta.json``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import _common

__all__ = ["SIDES", "SOLVERS", "add_arguments", "run", "run_lobpcg_bench"]

#: Grid sides measured by default (10^4, 10^5 cameras; add 1000 for 10^6).
SIDES = (100, 316)
#: Values of ``so2.spectral_solver`` compared.
SOLVERS = ("lobpcg", "scipy-lobpcg")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench lobpcg`` (after the common ``--out --seed --trials``)."""
    parser.add_argument(
        "--sides", default=",".join(map(str, SIDES)), help="grid sides (default 100,316)"
    )
    parser.add_argument("--repeats", type=int, default=2, help="runs per solver (default 2)")


def run_lobpcg_bench(sides=SIDES, repeats: int = 2) -> tuple[list[dict], list[dict]]:
    """Measure; return (rows, summary rows)."""
    from pipeline.config import SO2Config
    from pipeline.geometry.angles import wrap
    from pipeline.so2.spectral import estimate_spectral
    from synth.graphs import make_measurements, square_grid

    rows, summary = [], []
    # Warm-up (imports, numba's cached functions, pyamg): not timed.
    small, _ = make_measurements(square_grid(n=20), rng=np.random.default_rng(0), eps_bar=0.1)
    for solver in SOLVERS:
        estimate_spectral(small, SO2Config(method="spectral", spectral_solver=solver))
    for n in sides:
        graph, truth = make_measurements(
            square_grid(n=n), rng=np.random.default_rng(n), eps_bar=np.pi / 8
        )
        for rep in range(repeats):
            for solver in SOLVERS:
                cfg = SO2Config(method="spectral", spectral_solver=solver, yaw_std="none")
                cpu0, t0 = time.process_time(), time.perf_counter()
                est, info = estimate_spectral(graph, cfg)
                cpu, wall = time.process_time() - cpu0, time.perf_counter() - t0
                err = wrap(est.yaw_rad - truth.theta_rad)
                rows.append(
                    {
                        "side": n,
                        "N": n * n,
                        "solver": solver,
                        "repeat": rep,
                        "cpu_s": cpu,
                        "wall_s": wall,
                        "iterations": info.iterations,
                        "rel_residual": info.solver_residual,
                        "W_rad2": float(np.mean(wrap(err - err[0]) ** 2)),
                    }
                )
                print(
                    f"side {n} {solver:<13} cpu {cpu:7.2f} s  wall {wall:7.2f} s  "
                    f"{info.iterations:4d} iterations  W {rows[-1]['W_rad2']:.6g}",
                    flush=True,
                )
        own = statistics.median(
            r["cpu_s"] for r in rows if r["side"] == n and r["solver"] == SOLVERS[0]
        )
        for solver in SOLVERS:
            mine = [r for r in rows if r["side"] == n and r["solver"] == solver]
            cpu = statistics.median(r["cpu_s"] for r in mine)
            summary.append(
                {
                    "side": n,
                    "N": n * n,
                    "solver": solver,
                    "runs": len(mine),
                    "median_cpu_s": cpu,
                    "median_wall_s": statistics.median(r["wall_s"] for r in mine),
                    "iterations": mine[0]["iterations"],
                    "W_rad2": mine[0]["W_rad2"],
                    "ratio_cpu_to_own": cpu / own,
                }
            )
    return rows, summary


def run(args: argparse.Namespace) -> int:
    """Run ``camnet bench lobpcg`` from parsed arguments; prints the table."""
    out = Path(args.out) if args.out else _common.default_out_dir("lobpcg")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows, summary = run_lobpcg_bench(
        sides=[int(s) for s in args.sides.split(",")], repeats=args.repeats
    )
    _common.write_csv(out / "lobpcg.csv", rows)
    _common.write_csv(out / "summary.csv", summary)
    _common.write_meta(
        out,
        command=sys.argv,
        seeds={"graph": "the grid side"},
        timings_s={"total": time.perf_counter() - t0},
        extra={"load_average": os.getloadavg()},
    )
    cols = [
        "side",
        "N",
        "solver",
        "runs",
        "median_cpu_s",
        "iterations",
        "W_rad2",
        "ratio_cpu_to_own",
    ]
    print(_common.format_table(summary, cols))
    print(f"written to {out}")
    return 0
