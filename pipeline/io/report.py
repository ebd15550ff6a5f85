"""Stage 6 of the front end: ``OUT/result.json``, ``OUT/report.md`` and the plots.

``result.json`` follows ``data_schema/result.schema.json`` (validated before it is
written, atomically). With ground truth (``ground_truth.yaml`` in the dataset folder,
or ``--ground-truth``), the report adds the errors against truth (CONVENTIONS.md,
"Errors against ground truth"):

- per camera ``wrap(theta_hat_v - theta_v)`` in degrees, *anchored* (both expressed
  with the component's anchor at 0) and *aligned* (after removing the best global
  offset of the component, the circular mean of the differences);
- RMS and max of both over the estimated cameras, and ``W`` (paper eq. 3, rad^2) on
  the anchored errors;
- per edge the eta error ``wrap(eta_e - (theta_s - theta_t))`` in degrees.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.config import CamnetConfig, to_mapping
from pipeline.errors import CamnetError
from pipeline.geometry.angles import wrap
from pipeline.io.schema import validate
from pipeline.stages.workdir import STAGES, WorkDir

__all__ = [
    "Truth",
    "camera_table",
    "load_truth_file",
    "truth_errors",
    "write_outputs",
    "yaw_errors_deg",
]

logger = logging.getLogger(__name__)


def yaw_errors_deg(
    est_rad: np.ndarray, true_rad: np.ndarray, anchor: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-camera yaw errors in degrees, anchored and offset-aligned.

    Parameters
    ----------
    est_rad, true_rad : (n,) float
        Estimated and true yaws of the cameras of one component, radians.
    anchor : int
        Index (into these arrays) of the component's anchor.

    Returns
    -------
    anchored_deg, aligned_deg : (n,) float64
        ``wrap((est - est[a]) - (true - true[a]))`` and ``wrap(est - true - c)`` with
        ``c`` the circular mean of ``wrap(est - true)``.

    Examples
    --------
    >>> est = np.radians([0.0, 10.0, 21.0]); true = np.radians([5.0, 15.0, 25.0])
    >>> a, b = yaw_errors_deg(est, true, 0)
    >>> np.round(a, 9).tolist(), np.round(b, 4).tolist()
    ([0.0, 0.0, 1.0], [-0.3333, -0.3333, 0.6667])
    """
    est = np.asarray(est_rad, float)
    true = np.asarray(true_rad, float)
    d = wrap(est - true)
    anchored = wrap(d - d[anchor])
    offset = math.atan2(np.mean(np.sin(d)), np.mean(np.cos(d)))
    aligned = wrap(d - offset)
    return np.degrees(anchored), np.degrees(aligned)


def truth_errors(estimate: dict, ids: tuple[str, ...], truth_rad: dict[str, float]) -> dict:
    """Per-camera errors and summary metrics of the estimated cameras against truth.

    Parameters
    ----------
    estimate : dict
        Content of ``OUT/estimate.json`` (per camera yaw_rad, component, status; and
        the components with their anchors).
    ids : tuple of str
        Camera ids in order.
    truth_rad : dict
        True yaw by camera id, radians.

    Returns
    -------
    dict
        ``anchored_deg`` and ``aligned_deg`` (dicts by id) and ``metrics`` (RMS/max in
        deg, ``W_rad2``, ``num_compared``), over cameras with truth and status estimated.
    """
    anchored, aligned = {}, {}
    cams = estimate["cameras"]
    for comp in estimate["components"]:
        members = [
            i
            for i, c in enumerate(cams)
            if c["component"] == comp["id"] and c["status"] == "estimated" and ids[i] in truth_rad
        ]
        if comp["anchor"] not in ids:
            continue
        a_idx = ids.index(comp["anchor"])
        if a_idx not in members or len(members) == 0:
            continue
        est = np.array([cams[i]["yaw_rad"] for i in members])
        true = np.array([truth_rad[ids[i]] for i in members])
        an, al = yaw_errors_deg(est, true, members.index(a_idx))
        for j, i in enumerate(members):
            anchored[ids[i]] = float(an[j])
            aligned[ids[i]] = float(al[j])
    metrics: dict = {"num_compared": len(anchored)}
    if anchored:
        an = np.array(list(anchored.values()))
        al = np.array(list(aligned.values()))
        metrics.update(
            yaw_rms_anchored_deg=float(np.sqrt(np.mean(an**2))),
            yaw_max_anchored_deg=float(np.max(np.abs(an))),
            yaw_rms_aligned_deg=float(np.sqrt(np.mean(al**2))),
            yaw_max_aligned_deg=float(np.max(np.abs(al))),
            W_rad2=float(np.mean(np.radians(an) ** 2)),
        )
    return {"anchored_deg": anchored, "aligned_deg": aligned, "metrics": metrics}


def _fmt(x, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def camera_table(result: dict) -> str:
    """A plain-text table of the cameras of a result (what ``camnet calibrate`` prints).

    Columns: id, status, yaw_deg, yaw_sigma_deg, component, and with truth the true yaw
    and the aligned error, both in degrees.
    """
    truth = any("true_yaw_deg" in c for c in result["cameras"])
    head = ["camera", "status", "yaw_deg", "sigma_deg", "comp"]
    if truth:
        head += ["true_deg", "err_aligned_deg"]
    rows = []
    for c in result["cameras"]:
        row = [
            c["id"],
            c["status"],
            _fmt(c.get("yaw_deg")),
            _fmt(c.get("yaw_sigma_deg"), 4),
            _fmt(c.get("component")),
        ]
        if truth:
            row += [_fmt(c.get("true_yaw_deg")), _fmt(c.get("yaw_error_aligned_deg"), 4)]
        rows.append(row)
    widths = [
        max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(head)
    ]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def _md_table(head: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        out.append("| " + " | ".join(str(v).replace("|", "/") for v in r) + " |")
    return "\n".join(out)


@dataclass(frozen=True)
class Truth:
    """Ground truth as the report uses it: true yaws, and positions when known.

    Attributes
    ----------
    yaw_rad_by_id : dict of str to float
        True yaw by camera id, radians.
    position_m_by_id : dict of str to (3,) ndarray, or None
        Camera centres (world, metres) from a full ``ground_truth.yaml``; None for the
        minimal ``cameras: [{id, yaw_deg}]`` form (data_schema/truth_yaws.schema.json).
    """

    yaw_rad_by_id: dict
    position_m_by_id: dict | None = None

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(self.yaw_rad_by_id)

    def yaw_rad(self, camera_id: str) -> float:
        return self.yaw_rad_by_id[camera_id]


def load_truth_file(path: str | Path) -> Truth:
    """Read ``ground_truth.yaml`` (full form) or a minimal true-yaw file.

    Raises
    ------
    InputError, SchemaError
        As ``pipeline.io.truth_yaws.load_truth`` (names the file).
    """
    from pipeline.io.ground_truth import load_ground_truth
    from pipeline.io.truth_yaws import load_truth

    yaws = load_truth(path).yaw_rad_by_id
    positions = None
    try:
        gt = load_ground_truth(path)
        positions = {c.id: np.asarray(c.position_m, float) for c in gt.cameras}
    except CamnetError:
        pass  # the minimal form has no positions
    return Truth(dict(yaws), positions)


def _load_truth(workdir: WorkDir):
    inputs = workdir.load_json("inputs")
    path = inputs.get("ground_truth")
    if not path:
        return None, None
    return load_truth_file(path), path


def _build_result(workdir: WorkDir, config: CamnetConfig, gt, gt_path) -> dict:
    inputs = workdir.load_json("inputs")
    est = workdir.load_json("estimate")
    edges = workdir.load_json("edges")
    from pipeline.io.cameras import load_cameras

    cams = load_cameras(inputs["cameras"])
    ids = cams.ids
    truth_rad = gt.yaw_rad_by_id if gt is not None else {}
    errs = truth_errors(est, ids, truth_rad) if gt is not None else None
    cameras = []
    for c, e in zip(cams.cameras, est["cameras"], strict=True):
        y = e.get("yaw_rad")
        s = e.get("yaw_sigma_rad")
        entry = {
            "id": c.id,
            "yaw_rad": None if y is None else float(y),
            "yaw_deg": None if y is None else math.degrees(y),
            "component": e.get("component"),
            "status": e["status"],
            "yaw_sigma_deg": None if s is None else math.degrees(s),
        }
        if e.get("reason"):
            entry["reason"] = e["reason"]
        if c.id in truth_rad:
            entry["true_yaw_rad"] = float(truth_rad[c.id])
            entry["true_yaw_deg"] = math.degrees(truth_rad[c.id])
            if c.id in errs["anchored_deg"]:
                entry["yaw_error_anchored_deg"] = errs["anchored_deg"][c.id]
                entry["yaw_error_aligned_deg"] = errs["aligned_deg"][c.id]
        cameras.append(entry)
    out_edges = []
    kept = est.get("kept_edges", edges["kept"])
    for k, e in zip(kept, est["edges"], strict=True):
        sig = float(k["eta_sigma_rad"])
        entry = {
            "source": k["source"],
            "target": k["target"],
            "eta_rad": float(k["eta_rad"]),
            "eta_deg": math.degrees(k["eta_rad"]),
            "weight": 1.0 / max(sig, 1e-9) ** 2,
            "k": e.get("k"),
            "residual_rad": e.get("residual_rad"),
            "residual_deg": None
            if e.get("residual_rad") is None
            else math.degrees(e["residual_rad"]),
            "inliers": int(k["inliers"]),
            "inlier_ratio": float(k["inlier_ratio"]),
            "residual_tilt_deg": math.degrees(k["residual_tilt_rad"]),
            "eta_sigma_deg": math.degrees(sig),
        }
        if e.get("component") is not None:
            entry["component"] = int(e["component"])
        out_edges.append(entry)
    dropped = []
    for d in edges["dropped"] + est.get("dropped_edges", []):
        entry = {
            "source": d["source"],
            "target": d["target"],
            "reason": d["reason"],
            "stage": d["stage"],
        }
        if d.get("eta_rad") is not None:
            entry["eta_rad"] = float(d["eta_rad"])
            entry["eta_deg"] = math.degrees(d["eta_rad"])
        dropped.append(entry)
    res_rad = [e["residual_rad"] for e in out_edges if e["residual_rad"] is not None]
    metrics = {
        "residual_rms_deg": math.degrees(math.sqrt(np.mean(np.square(res_rad))))
        if res_rad
        else None,
        "residual_max_deg": math.degrees(max(abs(r) for r in res_rad)) if res_rad else None,
    }
    if errs is not None:
        metrics.update(errs["metrics"])
    timing = {}
    for stage in STAGES:
        if stage != "report" and workdir.stage_report_exists(stage):
            rep = workdir.load_stage_report(stage)
            timing[stage] = float(rep["wall_s"])
            if "cpu_s" in rep:
                timing[f"{stage}.cpu"] = float(rep["cpu_s"])
    for k, v in est.get("timing_s", {}).items():
        timing[f"estimate.{k}"] = float(v)
    notes = list(est.get("notes", []))
    feats = workdir.load_json("features")
    for p in feats.get("images_without_camera", []):
        notes.append(f"image {p} has no camera in {inputs['cameras']}; ignored")
    for c in cameras:
        if c["status"] != "estimated":
            notes.append(f"camera {c['id']!r} {c['status']}: {c.get('reason', '')}".rstrip(": "))
    anchor = cams.anchor
    if est["components"] and est["components"][0]["anchor"] != cams.anchor:
        # The named anchor is in no estimated component (e.g. it has no image): the yaws
        # are relative to the first component's anchor; name that one, and say why.
        anchor = est["components"][0]["anchor"]
        named = next(c for c in cameras if c["id"] == cams.anchor)
        notes.insert(
            0,
            f"anchor {cams.anchor!r} (named in {inputs['cameras']}) is {named['status']}, so "
            f"the yaws are relative to camera {anchor!r} instead",
        )
    if len(est["components"]) > 1:
        notes.append(
            f"{len(est['components'])} components, each with its own anchor "
            "(yaws of different components are not comparable)"
        )
    result = {
        "schema_version": 1,
        "camnet_version": __version__,
        "method": config.so2.method,
        "tree": config.so2.tree,
        "anchor": anchor,
        "input": str(inputs["cameras"]),
        "cameras": cameras,
        "edges": out_edges,
        "dropped_edges": dropped,
        "components": est["components"],
        "metrics": metrics,
        "timing_s": timing,
        "config": to_mapping(config),
        "notes": notes,
    }
    if gt_path:
        result["ground_truth"] = str(gt_path)
    return result


def _edge_eta_errors_deg(result: dict, truth_rad: dict) -> list:
    out = []
    for e in result["edges"]:
        if e["source"] in truth_rad and e["target"] in truth_rad:
            true = truth_rad[e["source"]] - truth_rad[e["target"]]
            out.append(math.degrees(wrap(e["eta_rad"] - true)))
        else:
            out.append(None)
    return out


def _report_md(workdir: WorkDir, result: dict, gt, plots: list[str]) -> str:
    inputs = workdir.load_json("inputs")
    stage_reports = {
        s: workdir.load_stage_report(s)
        for s in STAGES
        if s != "report" and workdir.stage_report_exists(s)
    }
    cams = result["cameras"]
    n_est = sum(c["status"] == "estimated" for c in cams)
    m = result["metrics"]
    lines = [
        "# camnet calibration report",
        "",
        f"- cameras file: `{inputs['cameras']}`",
        f"- cameras estimated: **{n_est} of {len(cams)}** in "
        f"{len(result['components'])} component(s); anchor `{result['anchor']}`",
        f"- features: {result['config']['features']['detector']}; two-view route: "
        f"{result['config']['two_view']['route']}; SO(2) method: {result['method']}",
        f"- edges used: {len(result['edges'])}; pairs dropped: {len(result['dropped_edges'])}",
        f"- residual RMS / max: {_fmt(m.get('residual_rms_deg'), 4)} / "
        f"{_fmt(m.get('residual_max_deg'), 4)} deg",
        "- wall (CPU) time per stage, s: "
        + ", ".join(
            f"{s} {r['wall_s']:.2f} ({r.get('cpu_s', float('nan')):.2f})"
            for s, r in stage_reports.items()
        ),
        "",
    ]
    if gt is not None and m.get("num_compared"):
        lines += [
            "## Errors against ground truth",
            "",
            f"Ground truth: `{result.get('ground_truth')}`; {m['num_compared']} cameras "
            "compared (estimated and in the truth file).",
            "",
            _md_table(
                ["", "RMS (deg)", "max (deg)"],
                [
                    [
                        "anchored",
                        _fmt(m["yaw_rms_anchored_deg"], 4),
                        _fmt(m["yaw_max_anchored_deg"], 4),
                    ],
                    [
                        "offset-aligned",
                        _fmt(m["yaw_rms_aligned_deg"], 4),
                        _fmt(m["yaw_max_aligned_deg"], 4),
                    ],
                ],
            ),
            "",
            f"W (paper eq. 3) = {m['W_rad2']:.3e} rad^2.",
            "",
        ]
    lines += ["## Cameras", ""]
    head = ["camera", "status", "yaw (deg)", "sigma (deg)", "component"]
    truth = gt is not None
    if truth:
        head += ["true (deg)", "error anchored (deg)", "error aligned (deg)"]
    head += ["reason"]
    rows = []
    for c in cams:
        r = [
            f"`{c['id']}`",
            c["status"],
            _fmt(c["yaw_deg"]),
            _fmt(c["yaw_sigma_deg"], 4),
            _fmt(c["component"]),
        ]
        if truth:
            r += [
                _fmt(c.get("true_yaw_deg")),
                _fmt(c.get("yaw_error_anchored_deg"), 4),
                _fmt(c.get("yaw_error_aligned_deg"), 4),
            ]
        r += [c.get("reason", "")]
        rows.append(r)
    lines += [_md_table(head, rows), "", "## Edges used", ""]
    eta_err = _edge_eta_errors_deg(result, gt.yaw_rad_by_id) if truth else None
    head = [
        "source",
        "target",
        "eta (deg)",
        "sigma (deg)",
        "inliers",
        "ratio",
        "tilt (deg)",
        "K",
        "residual (deg)",
    ]
    if truth:
        head += ["eta error (deg)"]
    rows = []
    for i, e in enumerate(result["edges"]):
        r = [
            f"`{e['source']}`",
            f"`{e['target']}`",
            _fmt(e["eta_deg"]),
            _fmt(e["eta_sigma_deg"], 4),
            e["inliers"],
            _fmt(e["inlier_ratio"], 2),
            _fmt(e["residual_tilt_deg"], 3),
            _fmt(e["k"]),
            _fmt(e["residual_deg"], 4),
        ]
        if truth:
            r += [_fmt(eta_err[i], 4)]
        rows.append(r)
    lines += [_md_table(head, rows), ""]
    if truth and any(x is not None for x in eta_err):
        ee = np.abs([x for x in eta_err if x is not None])
        lines += [
            f"Per-edge eta error: median {np.median(ee):.4f} deg, 90th percentile "
            f"{np.percentile(ee, 90):.4f} deg, max {ee.max():.4f} deg.",
            "",
        ]
    drop = result["dropped_edges"]
    early = ("matching", "prefilter")
    few = [d for d in drop if d.get("stage") in early]
    other = [d for d in drop if d.get("stage") not in early]
    lines += ["## Dropped pairs", ""]
    if few:
        n_pre = sum(d.get("stage") == "prefilter" for d in few)
        lines += [
            f"{len(few)} pair(s) never reached two-view geometry: {len(few) - n_pre} with too "
            f"few matches, {n_pre} with too few fundamental-matrix inliers (listed in "
            "result.json, `dropped_edges`, stages `matching` and `prefilter`).",
            "",
        ]
    if other:
        rows = [
            [
                f"`{d['source']}`",
                f"`{d['target']}`",
                d.get("stage", ""),
                _fmt(d.get("eta_deg")),
                d["reason"],
            ]
            for d in other
        ]
        lines += [_md_table(["source", "target", "stage", "eta (deg)", "reason"], rows), ""]
    elif not few:
        lines += ["None.", ""]
    if result["notes"]:
        lines += ["## Notes", ""] + [f"- {n}" for n in result["notes"]] + [""]
    if plots:
        lines += ["## Plots", ""] + [f"![{Path(p).stem}](plots/{Path(p).name})" for p in plots]
        lines += [""]
    return "\n".join(lines)


def write_outputs(workdir: WorkDir, config: CamnetConfig) -> dict:
    """Write ``OUT/result.json`` (validated), ``OUT/report.md`` and the plots.

    Returns
    -------
    dict
        The result (as written), plus a private ``_plots`` list of the PNG paths.
    """
    t0 = time.perf_counter()
    gt, gt_path = _load_truth(workdir)
    result = _build_result(workdir, config, gt, gt_path)
    plots: list[str] = []
    if config.report.plots:
        from pipeline.io.plots import write_plots

        plots = [str(p) for p in write_plots(workdir, result, gt, config.report)]
    result["timing_s"]["report"] = time.perf_counter() - t0
    validate(result, "result", str(workdir.result_path))
    workdir.save_result(result)
    workdir.save_report_md(_report_md(workdir, result, gt, plots))
    m = result["metrics"]
    if m.get("num_compared"):
        logger.info(
            "report: yaw error vs truth RMS %.4f deg, max %.4f deg (offset-aligned, %d cameras)",
            m["yaw_rms_aligned_deg"],
            m["yaw_max_aligned_deg"],
            m["num_compared"],
        )
    else:
        logger.info("report: %s written", workdir.result_path)
    return {**result, "_plots": plots}
