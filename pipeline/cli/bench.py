"""``camnet bench {paper,scale,render,two-view,frontend,outliers}``: the benchmarks.

Each benchmark lives in ``benchmarks/<module>.py`` and offers ``add_arguments(parser)`` and
``run(args) -> int``; this command only wires them in. The modules are imported lazily, when
the subcommand runs or its ``--help`` is built, so a missing one gives a one-line error
instead of breaking ``camnet``. Common options: ``--out DIR`` (default: a fresh
``./bench-out/<name>-<UTC timestamp>/`` of the current directory, never the committed
``benchmarks/results/``; regenerate those with an explicit ``--out benchmarks/results/<name>``),
``--seed``, ``--trials``.
"""

from __future__ import annotations

import argparse
import importlib

from pipeline.errors import ConfigError

__all__ = ["BENCHMARKS", "add_parser", "run_bench"]

#: subcommand -> (module, one-line help).
BENCHMARKS = {
    "paper": ("benchmarks.paper", "re-run the paper's Sec. 8 (Figures 7 and 8) on square grids"),
    "scale": (
        "benchmarks.scale",
        "time and memory per stage on grids and random geometric "
        "graphs up to 10^6 cameras, against one AMG+CG Laplacian solve",
    ),
    "process": (
        "benchmarks.process",
        "the whole camnet estimate process (JSON and npz) on grids up to 10^6 cameras, "
        "against one AMG+CG Laplacian solve",
    ),
    "lobpcg": (
        "benchmarks.lobpcg",
        "the spectral baseline's own LOBPCG against scipy's (same matrix, preconditioner)",
    ),
    "render": ("benchmarks.render", "renderer frames per second and memory"),
    "two-view": ("benchmarks.two_view", "relative-yaw accuracy and time of the two-view routes"),
    "frontend": ("benchmarks.frontend", "front-end yaw accuracy over the shipped layouts"),
    "refine": (
        "benchmarks.refine",
        "the bundle adjustment's own Schur LM against scipy least_squares (sparse Jacobian)",
    ),
    "distributed": (
        "benchmarks.distributed",
        "rounds, messages and time of the Sec. 6 distributed algorithms vs N (simulated)",
    ),
    "real": ("benchmarks.real", "camnet (and --colmap: COLMAP) on the real photographs"),
    "outliers": (
        "benchmarks.outliers",
        "every SO(2) estimator on graphs with outlier edges (pi/8, pi/3)",
    ),
    "edge-sigma": ("benchmarks.edge_sigma", "edge z = eta error / sigma and coverage of runs"),
    "dask": (
        "benchmarks.dask_executor",
        "the front end on local threads vs a two-worker Dask cluster; 10^4-camera estimate",
    ),
}


class _LazyBenchParser(argparse.ArgumentParser):
    """Parser of one benchmark that imports its module only when it parses arguments.

    ``camnet --help`` and ``camnet bench --help`` import no benchmark module; ``camnet bench
    NAME ...`` imports ``benchmarks.NAME`` and adds its ``add_arguments`` options just before
    parsing. A missing module is reported as one line (``parser.error``, exit code 2).
    """

    def __init__(self, *args, bench_module: str = "", **kwargs):
        super().__init__(*args, **kwargs)
        self._bench_module = bench_module
        self._loaded = False

    def parse_known_args(self, args=None, namespace=None):
        if not self._loaded:
            self._loaded = True
            try:
                mod = importlib.import_module(self._bench_module)
            except ModuleNotFoundError as exc:
                self.error(f"benchmark module {self._bench_module} is not available ({exc})")
            if not (hasattr(mod, "add_arguments") and hasattr(mod, "run")):
                self.error(f"benchmark module {self._bench_module} lacks add_arguments/run")
            mod.add_arguments(self)
            self.set_defaults(bench_run=mod.run)
        return super().parse_known_args(args, namespace)


def run_bench(args: argparse.Namespace) -> int:
    """Dispatch to ``benchmarks.<module>.run(args)``."""
    if not getattr(args, "bench_run", None):
        raise ConfigError("bench: name a benchmark: " + ", ".join(BENCHMARKS))
    return int(args.bench_run(args) or 0)


def add_parser(subparsers) -> None:
    """Register ``camnet bench`` and its five subcommands."""
    p = subparsers.add_parser(
        "bench",
        help="run a benchmark (paper, scale, render, two-view, frontend)",
        description=__doc__.split("\n\n")[0],
    )
    sub = p.add_subparsers(dest="bench", metavar="BENCHMARK", parser_class=_LazyBenchParser)
    p.set_defaults(func=run_bench)
    for name, (module, helptext) in BENCHMARKS.items():
        sp = sub.add_parser(name, help=helptext, description=helptext, bench_module=module)
        sp.add_argument(
            "--out",
            default=None,
            metavar="DIR",
            help=f"output folder (default: a fresh ./bench-out/{name}-<UTC time>/; the "
            f"committed results are rewritten only by --out benchmarks/results/{name})",
        )
        sp.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
        sp.add_argument(
            "--trials",
            type=int,
            default=None,
            help="trials per case (default: the benchmark's own)",
        )
        sp.set_defaults(func=run_bench, bench=name)
