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

__all__ = [
    "add_arguments",
    "coverage_by_true_matches",
    "edge_z",
    "run",
    "summarise",
    "true_match_counts",
]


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
    # The part of the errors a per-camera offset explains (err_e = d_s - d_t: a camera's
    # intrinsics or gravity error shifts all its measurements alike) closes every cycle,
    # so no cycle-based floor can see it; z of the rest (weighted least squares, the
    # cycle-space part of the errors) says how well the sigmas cover what cycles see.
    ids = sorted({k["source"] for k in edges["kept"]} | {k["target"] for k in edges["kept"]})
    ix = {c: i for i, c in enumerate(ids)}
    z_cycle = math.nan
    per_camera_rms = math.nan
    if ids and len(edges["kept"]) >= len(ids):
        A = np.zeros((len(edges["kept"]), len(ids)))
        for r, k in enumerate(edges["kept"]):
            A[r, ix[k["source"]]], A[r, ix[k["target"]]] = 1.0, -1.0
        w = 1.0 / a[:, 1]
        d = np.linalg.lstsq(A * w[:, None], a[:, 0] * w, rcond=None)[0]
        res = (a[:, 0] - A @ d) * w
        z_cycle = float(np.sqrt(np.sum(res**2) / (len(res) - len(ids) + 1)))
        per_camera_rms = float(np.degrees(np.sqrt(np.mean((A @ d) ** 2))))
    return {
        "workdir": str(workdir),
        "z_cycle_space": z_cycle,
        "per_camera_part_rms_deg": per_camera_rms,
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
        lines.append(
            f"  RMS z of the cycle-space part (per-camera offsets removed): "
            f"{s['z_cycle_space']:.2f}; RMS of the per-camera part {s['per_camera_part_rms_deg']:.4f} deg"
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
    parser.add_argument(
        "--true-matches",
        action="store_true",
        help="coverage by true matches (the truth must be a rendered ground_truth.yaml)",
    )


def run(args: argparse.Namespace) -> int:
    stats = []
    for i, w in enumerate(args.workdir):
        truth = args.truth[i] if i < len(args.truth) else None
        if truth is None:
            inputs = json.loads((Path(w) / "inputs.json").read_text())
            truth = inputs.get("ground_truth")
        stats.append(edge_z(w, truth))
    print(summarise(stats))
    if args.true_matches:
        for i, s in enumerate(stats):
            truth = (
                args.truth[i]
                if i < len(args.truth)
                else json.loads((Path(s["workdir"]) / "inputs.json").read_text())["ground_truth"]
            )
            print(s["workdir"])
            print(coverage_by_true_matches(s["workdir"], truth))
    if args.show_drops:
        for s in stats:
            print("\n".join(s["drop_reasons"]))
    return 0


def true_match_counts(
    workdir: str | Path, ground_truth_yaml: str | Path, threshold_px: float = 3.0
):
    """Per pair: matches consistent with the true relative pose (rendered datasets only).

    The true ``E = [t]_x R`` from ``ground_truth.yaml`` (``R_world_from_cam``, ``position_m``)
    and the pair's stored matches (undistorted); a match is true when its Sampson error
    under the true F is below ``threshold_px``. Returns ``{(source, target): count}``.
    """
    from pipeline.frontend.features import undistort_points
    from pipeline.frontend.store import Store
    from pipeline.io.ground_truth import load_ground_truth
    from pipeline.stages.common import load_camera_set, load_features
    from pipeline.stages.workdir import WorkDir
    from pipeline.two_view.epipolar import homogeneous, sampson_error_px, skew

    wd = WorkDir(Path(workdir))
    gt = {c.id: c for c in load_ground_truth(ground_truth_yaml).cameras}
    cams = load_camera_set(wd)
    out = {}
    with Store(wd.store_path) as store:
        _, feats = load_features(wd, store)
        for p in wd.load_json("pairs")["pairs"]:
            m = store.get_matches(p["matches_key"]) if p.get("matches_key") else None
            if m is None or len(m) == 0:
                out[(p["source"], p["target"])] = 0
                continue
            cv, cu = cams.cameras[p["a"]], cams.cameras[p["b"]]
            gv, gu = gt[p["source"]], gt[p["target"]]
            R = gu.R_world_from_cam.T @ gv.R_world_from_cam  # R_u_from_v
            t = gu.R_world_from_cam.T @ (gv.position_m - gu.position_m)
            F = np.linalg.inv(cu.K).T @ skew(t) @ R @ np.linalg.inv(cv.K)
            pv = undistort_points(feats[p["a"]].keypoints_px, cv.K, cv.distortion)[m[:, 0]]
            pu = undistort_points(feats[p["b"]].keypoints_px, cu.K, cu.distortion)[m[:, 1]]
            r = sampson_error_px(F, homogeneous(pv), homogeneous(pu))
            out[(p["source"], p["target"])] = int(np.sum(np.abs(r) < threshold_px))
    return out


def coverage_by_true_matches(workdir, ground_truth_yaml, min_true: int = 30) -> str:
    """Pairs with at least ``min_true`` true matches: how many reached two-view, were kept."""
    counts = true_match_counts(workdir, ground_truth_yaml)
    tv = {
        (r["source"], r["target"]): r
        for r in json.loads((Path(workdir) / "two_view.json").read_text())["pairs"]
    }
    kept = {
        (k["source"], k["target"])
        for k in json.loads((Path(workdir) / "edges.json").read_text())["kept"]
    }
    good = [p for p, n in counts.items() if n >= min_true]
    reached = [p for p in good if tv[p].get("stage") == "two_view"]
    lost = {}
    for p in good:
        if p not in kept:
            st = tv[p].get("stage")
            lost[st] = lost.get(st, 0) + 1
    return (
        f"  pairs with >= {min_true} true matches: {len(good)}; reached two-view {len(reached)}, "
        f"kept {sum(p in kept for p in good)}; lost by stage {lost}"
    )
