"""``camnet estimate``: yaws of a camera network from relative yaw measurements.

::

    camnet estimate MEASUREMENTS(.json|.csv|.npz) --out RESULT(.json|.npz)
        [--method {robust,minimal-cycles,tree,fl,spectral}] [--tree {bfs,comb,max-weight}]
        [--anchor ID] [--config YAML] [--set section.key=value ...]
        [--ground-truth TRUTH(.yaml|.json)] [--force] [--max-rows N] [--no-edges]

Everything is checked before any work: the config and overrides, the output path
(an existing ``--out`` is refused without ``--force``), the measurements (schema and
values: unknown ids, self-loops, NaN, degrees, weights, empty graph) and the ground
truth. ``--method`` and ``--tree`` set ``so2.method`` and ``so2.tree`` (the config's
own names; giving both a flag and a different ``--set`` for one key is an error).

The estimate covers every connected component, each with its own anchor (the given
anchor for its component, the first camera of each other one); the result
(``data_schema/result.schema.json``) is written atomically and a short table and
summary are printed. ``--no-edges`` leaves the per-edge records (k, residuals) out of
the result (``edges_omitted``: true), for networks where they are most of the file.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import typing
from pathlib import Path

from pipeline.cli.options import add_config_options
from pipeline.config import CamnetConfig, SO2Config, load_config
from pipeline.errors import ConfigError
from pipeline.io.results import YawResult, record_values

__all__ = [
    "add_parser",
    "format_report",
    "main",
    "resolve_config",
]

logger = logging.getLogger(__name__)

_HINTS = typing.get_type_hints(SO2Config)
METHODS = typing.get_args(_HINTS["method"])
TREES = typing.get_args(_HINTS["tree"])


# --- configuration and checks before work ----------------------------------------------


def resolve_config(
    config_path: str | Path | None = None,
    overrides: typing.Sequence[str] = (),
    *,
    method: str | None = None,
    tree: str | None = None,
) -> CamnetConfig:
    """Defaults, ``--config``, ``--set``, then ``--method``/``--tree`` (as ``so2.*``).

    Raises
    ------
    ConfigError
        A bad file or override, or a flag that contradicts a ``--set`` of the same key.
    """
    extra = []
    for flag, key, value in (("--method", "method", method), ("--tree", "tree", tree)):
        if value is None:
            continue
        for item in overrides:
            path, _, given = item.partition("=")
            if path.strip() == f"so2.{key}" and given.strip() != value:
                raise ConfigError(f"{flag} {value} contradicts --set {item}; give so2.{key} once")
        extra.append(f"so2.{key}={value}")
    return load_config(config_path, [*overrides, *extra])


def _fmt(x, spec=".3f") -> str:
    return "-" if x is None else format(x, spec)


def format_report(result: YawResult, out: str | Path | None = None, max_rows: int = 20) -> str:
    """The text ``camnet estimate`` prints: a camera table and a summary.

    At most ``max_rows`` cameras are listed (all of them are in the result file).
    """
    truth = any(v is not None for v in record_values(result.cameras, "true_yaw_rad"))
    head = f"{'camera':<12} {'yaw_deg':>9} {'comp':>4} {'status':<14}"
    if truth:
        head += f" {'true_deg':>9} {'err_deg':>8} {'err_aligned':>11}"
    lines = [head, "-" * len(head)]
    for c in result.cameras[: max(max_rows, 0)]:
        row = f"{c.id:<12} {_fmt(c.yaw_deg, '9.3f'):>9} {_fmt(c.component, 'd'):>4} {c.status:<14}"
        if truth:
            true_deg = None if c.true_yaw_rad is None else math.degrees(c.true_yaw_rad)
            row += (
                f" {_fmt(true_deg, '9.3f'):>9} {_fmt(c.yaw_error_anchored_deg, '8.3f'):>8}"
                f" {_fmt(c.yaw_error_aligned_deg, '11.3f'):>11}"
            )
        lines.append(row)
    hidden = len(result.cameras) - max(max_rows, 0)
    if hidden > 0:
        lines.append(f"... {hidden} more camera(s) in the result file")
    so2_dropped = [d for d in result.dropped_edges if d.stage == "so2"]
    if result.edges_omitted:
        n_edges = sum(c.num_edges for c in result.components) - len(so2_dropped)
        edges_text = f"{n_edges} edges (not written: --no-edges)"
    else:
        edges_text = f"{len(result.edges)} edges"
    status = record_values(result.cameras, "status")
    not_conn = (
        [i for i, s in zip(record_values(result.cameras, "id"), status, strict=True)
         if s == "not_connected"]
        if "not_connected" in status
        else []
    )  # fmt: skip
    lines.append("")
    lines.append(
        f"{len(result.cameras)} cameras, {edges_text}, {len(result.components)} "
        f"component(s); method {result.method} (tree {result.tree}); anchor {result.anchor!r}"
    )
    multi = [c for c in result.components if c.num_cameras > 1 and c.id != 0]
    if len(result.components) > 1:
        for c in multi:
            lines.append(
                f"  component {c.id}: {c.num_cameras} cameras, yaws relative to its anchor "
                f"{c.anchor!r}"
            )
    if not_conn:
        shown = ", ".join(not_conn[:10]) + (" ..." if len(not_conn) > 10 else "")
        lines.append(f"  not connected ({len(not_conn)}): {shown}")
    notes = [n for n in result.notes if not n.startswith(("merged ",))]
    merged = [n for n in result.notes if n.startswith("merged ")]
    for n in merged[:5]:
        lines.append(f"  note: {n}")
    if len(merged) > 5:
        lines.append(f"  note: ... {len(merged) - 5} more merged pairs (notes in the result)")
    for n in notes:
        if not n.startswith(f"{len(result.components)} connected components"):
            lines.append(f"  note: {n}")
    if so2_dropped:
        lines.append(f"  rejected by the estimator: {len(so2_dropped)} edge(s)")
        for d in so2_dropped[:5]:
            lines.append(f"    {d.source} - {d.target}: {d.reason}")
        if len(so2_dropped) > 5:
            lines.append(f"    ... {len(so2_dropped) - 5} more (dropped_edges)")
    certs = [(c.id, c.certificate) for c in result.components if c.certificate]
    if certs:
        n_ok = sum(bool(x["guaranteed"]) for _, x in certs)
        n_cond = sum(x.get("status") == "conditional" for _, x in certs)
        cond = f" (conditional on the kept edges in {n_cond})" if n_cond else ""
        lines.append(
            f"K class certificate: guaranteed in {n_ok} of {len(certs)} component(s){cond}"
        )
        for cid, x in certs:
            if not x["guaranteed"] or len(certs) == 1:
                lines.append(f"  component {cid}: {x['reason']}")
    m = result.metrics
    if m.residual_rms_deg is not None:
        lines.append(
            f"residuals: RMS {m.residual_rms_deg:.3f} deg, max {m.residual_max_deg:.3f} deg"
        )
    if m.num_compared:
        lines.append(
            f"yaw error vs truth ({m.num_compared} cameras): RMS {m.yaw_rms_anchored_deg:.3f} deg"
            f" anchored, {m.yaw_rms_aligned_deg:.3f} deg aligned; max "
            f"{m.yaw_max_anchored_deg:.3f} / {m.yaw_max_aligned_deg:.3f} deg; "
            f"W = {m.W_rad2:.3e} rad^2"
        )
    if m.k_class_correct is not None:
        lines.append(
            f"K class vs truth: {'correct' if m.k_class_correct else 'WRONG'}; "
            f"e_K = {m.e_K:.4g}, aligned {m.e_K_aligned:.4g}"
            + (
                f"; theory E[W] = {m.theory_W_rad2:.3e} rad^2 (sigma {m.noise_sigma_rad:.4g} rad)"
                if m.theory_W_rad2 is not None
                else ""
            )
        )
    total = result.timing_s.get("total")
    if out is not None:
        lines.append(f"wrote {out}" + (f" ({total:.2f} s)" if total is not None else ""))
    return "\n".join(lines) + "\n"


def main(args: argparse.Namespace) -> int:
    """The ``camnet estimate`` handler (``args`` from :func:`add_parser`'s parser)."""
    if args.max_rows < 0:
        raise ConfigError(f"--max-rows {args.max_rows}: give 0 or more")
    from pipeline.cli.calibrate import check_path_text

    for value, flag in (
        (args.measurements, "MEASUREMENTS"),
        (args.out, "--out"),
        (args.ground_truth, "--ground-truth"),
        (args.config, "--config"),
    ):
        check_path_text(value, flag)
    config = resolve_config(args.config, args.overrides, method=args.method, tree=args.tree)
    from pipeline.stages.estimate_file import estimate_file

    result = estimate_file(
        args.measurements,
        args.out,
        config=config,
        anchor=args.anchor,
        ground_truth=args.ground_truth,
        force=args.force,
        edges=not args.no_edges,
    )
    sys.stdout.write(format_report(result, args.out, args.max_rows))
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``camnet estimate`` on the ``camnet`` subparsers."""
    p = subparsers.add_parser(
        "estimate",
        help="estimate camera yaws from relative yaw measurements (JSON or CSV)",
        description="Estimate the yaw of every camera from relative yaw measurements "
        "eta = wrap(theta_source - theta_target + noise) (radians), per connected "
        "component with its own anchor, and write a result file "
        "(data_schema/result.schema.json).",
    )
    p.add_argument(
        "measurements",
        metavar="MEASUREMENTS",
        help="measurements .json (data_schema/measurements.schema.json), .csv "
        "with header source,target,eta_rad[,weight], or .npz (data_schema/columnar.md)",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="RESULT.json",
        help="result file to write (.json, or .npz: columnar, data_schema/columnar.md)",
    )
    p.add_argument(
        "--method",
        choices=METHODS,
        help="SO(2) estimator (sets so2.method; default from the config: robust)",
    )
    p.add_argument("--tree", choices=TREES, help="spanning tree (sets so2.tree; default bfs)")
    p.add_argument(
        "--anchor", metavar="ID", help="anchor camera (default the file's, else the first)"
    )
    add_config_options(
        p,
        config_help="config file (data_schema/config.schema.json)",
        set_help="override a config value, e.g. --set so2.method=tree (repeatable)",
    )
    p.add_argument(
        "--ground-truth",
        metavar="TRUTH",
        help="true yaws (.yaml/.json: cameras: [{id, yaw_deg|yaw_rad}], or camnet render's "
        "ground_truth.yaml) to report errors against",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.add_argument(
        "--no-edges",
        action="store_true",
        help="leave the per-edge records (k, residuals) out of the result "
        "(edges_omitted: true; the metrics still cover every edge)",
    )
    p.add_argument(
        "--max-rows",
        type=int,
        default=20,
        metavar="N",
        help="cameras listed in the table (default 20)",
    )
    p.set_defaults(func=main)
    return p
