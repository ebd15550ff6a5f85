"""``camnet calibrate DATASET_DIR --out OUT``: yaws of a camera network from its images.

Runs the front end stage by stage (``pipeline/stages/``: features, matching,
two-view geometry, verification, SO(2) estimate, report) on a folder of images and a
``cameras.yaml`` (data_schema/cameras.schema.json), then prints a table of yaws (with
errors when ground truth is known) and where the report is. An interrupted run resumes
from the store in OUT; ``--force`` recomputes everything.

``--solver`` sets ``two_view.route`` and ``--method`` sets ``so2.method``: the config's own
names, so ``--solver five-point`` equals ``--set two_view.route=five-point``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
import typing
from pathlib import Path

from pipeline.cli.options import add_config_options
from pipeline.config import CamnetConfig, SO2Config, TwoViewConfig, load_config
from pipeline.errors import InputError

__all__ = [
    "add_parser",
    "build_config",
    "check_path_text",
    "format_summary",
    "run_calibrate_command",
]

METHODS = typing.get_args(typing.get_type_hints(SO2Config)["method"])
SOLVERS = typing.get_args(typing.get_type_hints(TwoViewConfig)["route"])


def add_common_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``calibrate`` and ``demo``: config, overrides, method, solver."""
    p.add_argument(
        "--method",
        choices=METHODS,
        default=None,
        help="SO(2) estimator (so2.method; default robust)",
    )
    p.add_argument(
        "--solver",
        choices=SOLVERS,
        default=None,
        help="two-view route (two_view.route; default upright, the gravity-aware one)",
    )
    add_config_options(
        p,
        config_help="config file overriding the defaults (pipeline/config.py)",
        set_help="override one config value (repeatable)",
    )
    p.add_argument(
        "--force", action="store_true", help="recompute everything (clears OUT's store and outputs)"
    )


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "calibrate",
        help="estimate every camera's yaw from a folder of images and cameras.yaml",
        description="Estimate every camera's yaw from a folder of images (one per camera) "
        "and cameras.yaml; writes result.json, report.md and plots into OUT. An interrupted "
        "run resumes from OUT's store; --force recomputes.",
    )
    p.add_argument(
        "dataset", metavar="DATASET_DIR", help="folder with cameras.yaml and the images it names"
    )
    p.add_argument(
        "--cameras",
        metavar="FILE",
        default=None,
        help="cameras file (default DATASET_DIR/cameras.yaml)",
    )
    p.add_argument(
        "--ground-truth",
        metavar="FILE",
        default=None,
        help="true yaws for the report (default DATASET_DIR/ground_truth.yaml if present)",
    )
    add_common_options(p)
    p.add_argument("--out", metavar="OUT", required=True, help="output folder")
    p.add_argument(
        "--refine",
        choices=("ba", "none"),
        default=None,
        help="multi-view refinement after the SO(2) estimate (refine.method; default ba: "
        "gravity-constrained bundle adjustment, positions, COLMAP export; none: keep the "
        "two-step yaws)",
    )
    p.add_argument(
        "--executor",
        choices=("local", "dask"),
        default="local",
        help="where the feature, matching and two-view tasks run: local threads (default) "
        "or a Dask cluster (needs the 'distributed' extra)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="with --executor dask: a running scheduler (tcp://HOST:8786); default: a "
        "LocalCluster of one single-threaded worker process per CPU, started for the run",
    )
    p.set_defaults(func=run_calibrate_command)
    return p


def build_config(args: argparse.Namespace) -> CamnetConfig:
    """Defaults, then ``--config``, then ``--set``, then ``--method`` / ``--solver``."""
    overrides = list(getattr(args, "overrides", []) or [])
    if getattr(args, "method", None):
        overrides.append(f"so2.method={args.method}")
    if getattr(args, "solver", None):
        overrides.append(f"two_view.route={args.solver}")
    if getattr(args, "refine", None):
        overrides.append(f"refine.method={args.refine}")
    return load_config(getattr(args, "config", None), overrides)


def format_summary(result: dict, out: Path, seconds: float) -> str:
    """The text ``camnet calibrate`` prints: the yaw table, metrics and the report path."""
    from pipeline.io.report import camera_table

    cams = result["cameras"]
    n_est = sum(c["status"] == "estimated" for c in cams)
    lines = [camera_table(result), ""]
    lines.append(
        f"{n_est} of {len(cams)} cameras estimated; {len(result['edges'])} edges used, "
        f"{len(result['dropped_edges'])} pairs dropped; {seconds:.1f} s"
    )
    m = result["metrics"]
    if m.get("num_compared"):
        lines.append(
            f"yaw error vs truth ({m['num_compared']} cameras): offset-aligned RMS "
            f"{m['yaw_rms_aligned_deg']:.4f} deg, max {m['yaw_max_aligned_deg']:.4f} deg; "
            f"anchored RMS {m['yaw_rms_anchored_deg']:.4f} deg, max "
            f"{m['yaw_max_anchored_deg']:.4f} deg"
        )
    if any(c.get("position_m") is not None for c in cams):
        lines.append(
            "positions: camera centres from the refinement, "
            + (
                "in metres (scaled by cameras.yaml's height_m)"
                if result.get("positions_metric")
                else "in arbitrary units (the scale unknown: report.md says why)"
            )
            + ", x along the anchor's heading, z up (CONVENTIONS.md)"
        )
    for c in cams:
        if c["status"] != "estimated" and c.get("reason"):
            lines.append(f"  {c['id']}: {c['status']}: {c['reason']}")
    lines.append(f"report: {out / 'report.md'}  (result: {out / 'result.json'})")
    return "\n".join(lines)


def check_path_text(path: str | os.PathLike | None, flag: str) -> None:
    """InputError if ``path`` is not valid UTF-8 (result.json and report.md name it).

    A name with a byte that is not UTF-8 reaches Python as a lone surrogate; found
    here, before any work, instead of when the report is written at the end.
    """
    if path is None:
        return
    text = os.fsdecode(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        bad = exc.object[exc.start].encode("utf-8", "surrogateescape")
        raise InputError(
            f"{flag} {os.fsencode(text)!r}: the path is not valid UTF-8 (byte {bad!r} at "
            f"character {exc.start}); rename it"
        ) from None


def run_calibrate_command(args: argparse.Namespace) -> int:
    """Handler of ``camnet calibrate``: validate, run every stage, print the summary."""
    from pipeline.frontend.executor import open_executor
    from pipeline.stages.run import run_calibrate

    for value, flag in (
        (args.dataset, "DATASET_DIR"),
        (args.out, "--out"),
        (args.cameras, "--cameras"),
        (args.ground_truth, "--ground-truth"),
        (args.config, "--config"),
    ):
        check_path_text(value, flag)
    if args.dataset:
        check_path_text(Path(args.dataset).resolve(), "DATASET_DIR")
    config = build_config(args)
    t0 = time.perf_counter()
    executor = open_executor(getattr(args, "executor", "local"), getattr(args, "scheduler", None))
    with executor or contextlib.nullcontext():  # a cluster started here is closed here
        run = run_calibrate(
            args.dataset,
            args.out,
            config,
            cameras=args.cameras,
            ground_truth=args.ground_truth,
            force=args.force,
            executor=executor,
        )
    print(format_summary(run.result, Path(args.out), time.perf_counter() - t0))
    return 0
