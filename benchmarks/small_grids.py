"""Per-call time on the paper's small grids, every estimator in one process on the same draws.

``python -m benchmarks.small_grids [--sizes 3,4,5,8,10,20] [--draws 30]`` prints, per grid
side n, the median wall time of one call of each estimator (after a warm-up call) and its
ratio to the Minimal cycles-algorithm's. ``camnet bench paper`` times each method in its own
run, so its per-trial times are not comparable across runs on a shared machine; this one
measures them side by side. The reference libraries are included when installed.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

from benchmarks import _common
from benchmarks import references as refs
from benchmarks.paper import camnet_runner, grid_problem, reference_runner

__all__ = ["time_small_grids"]


def time_small_grids(
    sizes=(3, 4, 5, 8, 10, 20), draws: int = 30, seed: int = 0, methods=None
) -> list[dict]:
    """Rows ``{n, N, method, median_ms, ratio}`` (ratio: median / Minimal cycles' median)."""
    methods = methods or ["minimal-cycles", "tree-comb", *refs.available_references()]
    rows = []
    for n in sizes:
        graphs = [
            grid_problem(n, math.pi / 8, _common.trial_rng(seed, 0, n, k))[0] for k in range(draws)
        ]
        medians = {}
        for m in methods:
            run = (
                camnet_runner(m, n)
                if m in ("minimal-cycles", "tree-comb")
                else (reference_runner(m))
            )
            run(graphs[0])
            times = []
            for g in graphs:
                t0 = time.perf_counter()
                run(g)
                times.append(time.perf_counter() - t0)
            medians[m] = statistics.median(times) * 1e3
        for m in methods:
            rows.append(
                {
                    "n": n,
                    "N": n * n,
                    "method": m,
                    "median_ms": medians[m],
                    "ratio": medians[m] / medians["minimal-cycles"],
                }
            )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="3,4,5,8,10,20", help="grid sides, comma-separated")
    p.add_argument("--draws", type=int, default=30, help="draws per size (default 30)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    rows = time_small_grids(tuple(int(s) for s in a.sizes.split(",")), draws=a.draws, seed=a.seed)
    print(_common.format_table(rows, ["n", "N", "method", "median_ms", "ratio"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
