"""Calibration of the edge sigmas and coverage of the front end (issue 9, items 1 and 5).

For each work folder of ``camnet calibrate`` (or each dataset, calibrated here) with its
truth: ``z_e = wrap(eta_e - eta_true_e) / sigma_e`` over the verified edges, with
``eta_true = wrap(theta_s - theta_t)``; ``sigma_e`` is the verified (honest) sigma and,
beside it, the two-view Gauss-Newton sigma of the same edges (the reference measured in
the same run). Also the coverage: pairs matched, pairs that reached two-view geometry,
pairs with a yaw, edges kept by verify, and the drops per stage.

    camnet bench edge-sigma --workdir OUT [--workdir OUT2 ...]
    camnet bench edge-sigma --dataset DIR --truth FILE [--set key=value ...]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

__all__ = ["add_arguments", "edge_z", "run", "summarise"]


def _wrap(x):
    return (np.asarray(x) + math.pi) % (2 * math.pi) - math.pi


def edge_z(workdir: str | Path, truth_path: str | Path) -> dict:
    """z statistics and coverage of one calibrate work folder against its truth."""
    from pipeline.io.truth_yaws import load_truth_yaws

    workdir = Path(workdir)
    truth = load_truth_yaws(truth_path)
    edges = json.loads((workdir / "edges.json").read_text())
    tv = json.loads((workdir / "two_view.json").read_text())["pairs"]
    rows = []
    for k in edges["kept"]:
        true = _wrap(truth[k["source"]] - truth[k["target"]])
        err = float(_wrap(k["eta_rad"] - true))
        raw = k.get("eta_sigma_two_view_rad", k["eta_sigma_rad"])
        rows.append((err, k["eta_sigma_rad"], raw, k.get("inliers", 0)))
    a = np.array(rows, float).reshape(-1, 4)
    # Every pair with a yaw, verified or not, against its two-view sigma.
    ok = [r for r in tv if r.get("ok")]
    err_all = np.array(
        [float(_wrap(r["eta_rad"] - _wrap(truth[r["source"]] - truth[r["target"]]))) for r in ok]
    )
    sig_all = np.array([r["eta_sigma_rad"] for r in ok], float)
    by_stage: dict[str, int] = {}
    for d in edges["dropped"]:
        by_stage[d["stage"]] = by_stage.get(d["stage"], 0) + 1
    reasons = [
        f"{d['source']}-{d['target']} ({d['stage']}): {d['reason']}"
        for d in edges["dropped"]
        if d["stage"] not in ("matching", "prefilter")
    ]
    report = json.loads((workdir / "reports" / "verify.json").read_text())
    return {
        "workdir": str(workdir),
        "err_rad": a[:, 0],
        "sigma_rad": a[:, 1],
        "sigma_two_view_rad": a[:, 2],
        "all_err_rad": err_all,
        "all_sigma_rad": sig_all,
        "pairs": len(tv),
        "reached_two_view": sum(r.get("stage") == "two_view" for r in tv),
        "with_yaw": len(ok),
        "kept": len(edges["kept"]),
        "dropped_by_stage": by_stage,
        "drop_reasons": reasons,
        "error_floor": report.get("error_floor"),
    }


def _zstats(err, sig) -> str:
    if len(err) == 0:
        return "n 0"
    z = np.asarray(err) / np.asarray(sig)
    return (
        f"n {len(z)}, std(z) {np.std(z):.2f}, RMS(z) {np.sqrt(np.mean(z**2)):.2f}, "
        f"median |z| {np.median(np.abs(z)):.2f}, max |z| {np.max(np.abs(z)):.1f}, "
        f"|z| > 5: {int(np.sum(np.abs(z) > 5))}"
    )


def summarise(stats: list[dict]) -> str:
    """Per work folder and pooled: z of the verified edges (honest and two-view sigmas)."""
    lines = []
    for s in stats:
        ef = s["error_floor"] or {}
        lines.append(f"{s['workdir']}:")
        lines.append(
            f"  coverage: {s['pairs']} pairs, {s['reached_two_view']} reached two-view, "
            f"{s['with_yaw']} with a yaw, {s['kept']} kept by verify; dropped {s['dropped_by_stage']}"
        )
        if ef:
            lines.append(
                f"  error floor {ef.get('deg', float('nan')):.4f} deg from {ef.get('num_cycles')} "
                f"cycles (median z^2 with two-view sigmas {ef.get('median_z2_two_view_sigmas')})"
            )
        lines.append(f"  kept, honest sigma:   {_zstats(s['err_rad'], s['sigma_rad'])}")
        lines.append(f"  kept, two-view sigma: {_zstats(s['err_rad'], s['sigma_two_view_rad'])}")
        lines.append(
            f"  all with a yaw, two-view sigma: {_zstats(s['all_err_rad'], s['all_sigma_rad'])}"
        )
        err = np.degrees(np.abs(s["err_rad"]))
        if err.size:
            lines.append(
                f"  |eta error| of kept edges: median {np.median(err):.4f} deg, max {err.max():.3f} deg"
            )
    if len(stats) > 1:
        e = np.concatenate([s["err_rad"] for s in stats])
        lines.append(
            f"pooled, honest sigma:   {_zstats(e, np.concatenate([s['sigma_rad'] for s in stats]))}"
        )
        lines.append(
            f"pooled, two-view sigma: {_zstats(e, np.concatenate([s['sigma_two_view_rad'] for s in stats]))}"
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--workdir", action="append", default=[], help="calibrate OUT folder")
    parser.add_argument(
        "--truth",
        action="append",
        default=[],
        help="truth file per --workdir (default: OUT/ground_truth or the dataset's)",
    )
    parser.add_argument("--show-drops", action="store_true", help="print every drop reason")


def run(args: argparse.Namespace) -> int:
    stats = []
    for i, w in enumerate(args.workdir):
        truth = args.truth[i] if i < len(args.truth) else None
        if truth is None:
            inputs = json.loads((Path(w) / "inputs.json").read_text())
            truth = inputs.get("ground_truth")
        stats.append(edge_z(w, truth))
    print(summarise(stats))
    if args.show_drops:
        for s in stats:
            print("\n".join(s["drop_reasons"]))
    return 0
