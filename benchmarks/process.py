"""``camnet bench process``: the whole ``camnet estimate`` process against one AMG solve.

For square grids of ``100^2``, ``300^2`` and ``1000^2`` cameras (``--sides``; noise
uniform on ``[-pi/8, pi/8]``, seed 0, :func:`synth.graphs.make_measurements`) the
measurements are written once per form, outside the measured processes (the 10^6 grid's
input takes a while to make); then each form is estimated by a fresh
``python -m pipeline estimate IN --out OUT --force --max-rows 0`` process, ``--repeats``
times (``--max-repeats-1000`` for sides >= 1000), timing the whole process: interpreter
start, imports (numpy, scipy, numba and its cached functions), reading and checking, the
estimate, building and writing the result. The forms (``--forms``):

* ``json``: JSON in, JSON out;
* ``npz``: ``.npz`` in, ``.npz`` out (:mod:`pipeline.io.columnar`);
* ``npz-no-edges``: ``.npz`` in and out with ``--no-edges`` (no per-edge records).

Before any timed process one untimed ``estimate`` of a small grid fills numba's cache
(``cache=True`` functions compile on the first run of a fresh checkout); its wall and CPU
are in ``meta.json`` (``warmup``). Each process's CPU time (user + system, from
``RUSAGE_CHILDREN``) and wall time are compared with a reference measured in the same
run: an AMG smoothed aggregation + CG solve of the same graph's anchored Laplacian
(:func:`benchmarks.references.laplacian_reference_solve`, the solve only, in the parent
process, after the graph is built; the median of ``--ref-repeats`` solves: one solve's
CPU time varied by 2x between runs on the loaded machine). ``ratio_cpu`` = process CPU / reference CPU is the
figure to compare on a shared machine; ``ratio_wall`` is stretched by other jobs (the
1-minute load average at the start of each process is in ``load_1min``). The result
files' own ``timing_s`` (read, estimate, build_result, total) are kept too.

Outputs in ``--out``: ``process.csv`` (one row per size, form and repeat), ``summary.csv``
(medians) and ``meta.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import _common

__all__ = ["FORMS", "SIZES", "add_arguments", "run", "run_process_bench", "warm_up"]

logger = logging.getLogger(__name__)

#: Grid sides measured by default.
SIZES = (100, 300, 1000)
#: (name, input suffix, output suffix, extra estimate arguments).
FORMS = (
    ("json", ".json", ".json", ()),
    ("npz", ".npz", ".npz", ()),
    ("npz-no-edges", ".npz", ".npz", ("--no-edges",)),
)


def _sides(values: list[str]) -> list[int]:
    """``--sides 100 300`` or ``--sides 100,300``."""
    return [int(v) for item in values for v in item.split(",") if v.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench process`` (after the common ``--out --seed --trials``)."""
    parser.add_argument(
        "--sides",
        nargs="+",
        default=[",".join(map(str, SIZES))],
        metavar="SIDE",
        help="grid sides, e.g. --sides 100 300 1000 (default 100 300 1000)",
    )
    parser.add_argument(
        "--forms",
        default=",".join(f[0] for f in FORMS),
        help="input/output forms: json, npz, npz-no-edges (default all three)",
    )
    parser.add_argument(
        "--repeats", type=int, default=3, help="processes per (side, form); median (default 3)"
    )
    parser.add_argument(
        "--max-repeats-1000",
        type=int,
        default=1,
        help="repeats for sides >= 1000 (default 1)",
    )
    parser.add_argument(
        "--ref-repeats",
        type=int,
        default=3,
        help="reference AMG solves per side; the median is the reference (default 3)",
    )
    parser.add_argument(
        "--timeout-s", type=float, default=900.0, help="budget per process (default 900 s)"
    )


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _time_process(cmd: list[str], timeout_s: float) -> tuple[float, float, int]:
    cpu0, t0 = _children_cpu(), time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
    if proc.returncode != 0:
        logger.warning("%s failed (%d): %s", " ".join(cmd), proc.returncode, proc.stderr[-500:])
    return wall, cpu, proc.returncode


def _result_timing(path: Path) -> dict:
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"]))["timing_s"]
    # The timings are near the top of the file: read only the head of a 200 MB result.
    with path.open("rb") as fh:
        head = fh.read(1 << 16).decode("utf-8", "replace")
    line = next(ln for ln in head.splitlines() if ln.startswith(' "timing_s": '))
    return json.loads(line.split(": ", 1)[1].rstrip(","))


def warm_up(data: Path, timeout_s: float) -> dict:
    """One untimed-for-the-table ``estimate`` of a 20 x 20 grid: fills numba's cache."""
    from pipeline.io.measurements import write_measurements
    from synth.graphs import make_measurements, square_grid

    g, _ = make_measurements(square_grid(n=20), rng=np.random.default_rng(0), eps_bar=np.pi / 8)
    src, dst = data / "warmup.npz", data / "warmup-result.npz"
    write_measurements(src, g)
    cmd = [sys.executable, "-m", "pipeline", "estimate", str(src), "--out", str(dst), "--force",
           "--max-rows", "0"]  # fmt: skip
    wall, cpu, rc = _time_process(cmd, timeout_s)
    for p in (src, dst):
        p.unlink(missing_ok=True)
    logger.info("warm-up estimate: %.2f s wall, %.2f s CPU (rc %d)", wall, cpu, rc)
    return {"wall_s": wall, "cpu_s": cpu, "returncode": rc}


def run_process_bench(
    out_dir: Path,
    sides=SIZES,
    forms=("json", "npz", "npz-no-edges"),
    repeats: int = 3,
    repeats_large: int = 1,
    seed: int = 0,
    timeout_s: float = 900.0,
    ref_repeats: int = 1,
) -> tuple[list[dict], list[dict]]:
    """Measure; return (rows, summary rows). Data files go to ``out_dir/data`` (deleted)."""
    from benchmarks.references import laplacian_reference_solve
    from pipeline.io.measurements import write_measurements
    from synth.graphs import make_measurements, square_grid

    data = out_dir / "data"
    data.mkdir(parents=True, exist_ok=True)
    rows, summary = [], []
    for n in sides:
        g, truth = make_measurements(
            square_grid(n=n), rng=np.random.default_rng(seed), eps_bar=np.pi / 8
        )
        laplacian_reference_solve(g, truth.k_bar, maxiter=1)  # imports pyamg: not timed
        ref_walls, ref_cpus = [], []
        for _ in range(max(ref_repeats, 1)):
            cpu0, t0 = time.process_time(), time.perf_counter()
            ref = laplacian_reference_solve(g, truth.k_bar)
            ref_walls.append(time.perf_counter() - t0)
            ref_cpus.append(time.process_time() - cpu0)
            del ref
        ref_wall, ref_cpu = statistics.median(ref_walls), statistics.median(ref_cpus)
        logger.info(
            "n=%d: reference AMG solve (median of %d) %.3f s wall, %.3f s CPU (CPU %s)",
            n, len(ref_cpus), ref_wall, ref_cpu, ", ".join(f"{c:.2f}" for c in ref_cpus),
        )  # fmt: skip
        reps = repeats if n < 1000 else repeats_large
        for form in forms:
            _, in_suffix, out_suffix, extra = next(f for f in FORMS if f[0] == form)
            src = data / f"m{n}{in_suffix}"
            if not src.exists():  # npz and npz-no-edges read the same input
                t0 = time.perf_counter()
                write_measurements(src, g)
                logger.info("n=%d: wrote %s in %.1f s", n, src.name, time.perf_counter() - t0)
            dst = data / f"r{n}-{form}{out_suffix}"
            cmd = [
                sys.executable, "-m", "pipeline", "estimate", str(src),
                "--out", str(dst), "--force", "--max-rows", "0", *extra,
            ]  # fmt: skip
            walls, cpus = [], []
            for rep in range(reps):
                load = os.getloadavg()[0]
                wall, cpu, rc = _time_process(cmd, timeout_s)
                timing = _result_timing(dst) if rc == 0 else {}
                row = {
                    "side": n,
                    "cameras": n * n,
                    "edges": g.num_edges,
                    "form": form,
                    "repeat": rep,
                    "returncode": rc,
                    "load_1min": load,
                    "wall_s": wall,
                    "cpu_s": cpu,
                    "ref_wall_s": ref_wall,
                    "ref_cpu_s": ref_cpu,
                    "ratio_wall": wall / ref_wall,
                    "ratio_cpu": cpu / ref_cpu,
                    "input_mb": src.stat().st_size / 2**20,
                    "output_mb": dst.stat().st_size / 2**20 if dst.exists() else None,
                    **{f"t_{k}": v for k, v in timing.items() if not k.startswith("so2.")},
                }
                rows.append(row)
                print(
                    f"{n:>5}^2 {form:<12} #{rep}: wall {wall:7.2f} s  cpu {cpu:7.2f} s  "
                    f"ref cpu {ref_cpu:6.3f} s  ratio_cpu {cpu / ref_cpu:6.1f}  "
                    f"ratio_wall {wall / ref_wall:6.1f}",
                    flush=True,
                )
                if rc == 0:
                    walls.append(wall)
                    cpus.append(cpu)
            if cpus:
                summary.append(
                    {
                        "side": n,
                        "form": form,
                        "runs": len(cpus),
                        "median_wall_s": statistics.median(walls),
                        "median_cpu_s": statistics.median(cpus),
                        "ref_cpu_s": ref_cpu,
                        "ref_wall_s": ref_wall,
                        "ref_runs": len(ref_cpus),
                        "ratio_cpu": statistics.median(cpus) / ref_cpu,
                        "ratio_wall": statistics.median(walls) / ref_wall,
                        "median_load_1min": statistics.median(
                            r["load_1min"] for r in rows if r["side"] == n and r["form"] == form
                        ),
                        "output_mb": rows[-1]["output_mb"],
                    }
                )
            dst.unlink(missing_ok=True)
        for p in data.glob(f"m{n}.*"):
            p.unlink(missing_ok=True)
    try:
        data.rmdir()
    except OSError:
        pass
    return rows, summary


def run(args: argparse.Namespace) -> int:
    """Run ``camnet bench process`` from parsed arguments; prints the table."""
    out = Path(args.out) if args.out else _common.default_out_dir("process")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    warm = warm_up(data, args.timeout_s)
    rows, summary = run_process_bench(
        out,
        sides=_sides(args.sides),
        forms=[f.strip() for f in args.forms.split(",")],
        repeats=args.repeats,
        repeats_large=args.max_repeats_1000,
        seed=args.seed,
        timeout_s=args.timeout_s,
        ref_repeats=args.ref_repeats,
    )
    _common.write_csv(out / "process.csv", rows)
    _common.write_csv(out / "summary.csv", summary)
    _common.write_meta(
        out,
        command=sys.argv,
        seeds={"graph": args.seed},
        timings_s={"total": time.perf_counter() - t0},
        extra={
            "load_average_end": os.getloadavg(),
            "load_1min_per_process": {
                "min": min((r["load_1min"] for r in rows), default=None),
                "max": max((r["load_1min"] for r in rows), default=None),
            },
            "warmup": warm,
        },
    )
    print("\nside form         runs median_wall_s median_cpu_s ref_cpu_s ratio_cpu ratio_wall")
    for s in summary:
        print(
            f"{s['side']:>4} {s['form']:<12} {s['runs']:>4} {s['median_wall_s']:>13.2f} "
            f"{s['median_cpu_s']:>12.2f} {s['ref_cpu_s']:>9.3f} {s['ratio_cpu']:>9.1f} "
            f"{s['ratio_wall']:>10.1f}"
        )
    print(f"wrote {out}")
    return 0
