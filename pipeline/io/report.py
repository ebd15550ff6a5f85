"""``OUT/report.md`` and the plots of ``camnet calibrate``, the yaw table it prints, and the
ground truth as the report reads it.

The result itself is built by ``pipeline.io.result_builder.build_result`` (the builder
``camnet estimate`` uses too). With ground truth (``ground_truth.yaml`` in the dataset
folder, or ``--ground-truth``), the report shows the errors against truth
(CONVENTIONS.md, "Errors against ground truth"):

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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.config import ReportConfig
from pipeline.geometry.angles import wrap
from pipeline.stages.workdir import STAGES, WorkDir

__all__ = [
    "Truth",
    "camera_table",
    "load_truth_file",
    "report_md",
    "write_report",
]

logger = logging.getLogger(__name__)


def _fmt(x, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def camera_table(result: dict) -> str:
    """A plain-text table of the cameras of a result (what ``camnet calibrate`` prints).

    Columns: id, status, yaw_deg, yaw_sigma_deg, component; where the refinement ran the
    two-step yaw (``two_step_deg``) and the camera centre (``x_m y_m z_m``, or ``x y z``
    where the scale is unknown: the anchor's yaw frame, CONVENTIONS.md); with truth the
    true yaw and the aligned error, all angles in degrees.
    """
    cams = result["cameras"]
    truth = any("true_yaw_deg" in c for c in cams)
    two_step = any(c.get("yaw_two_step_deg") is not None for c in cams)
    placed = any(c.get("position_m") is not None for c in cams)
    head = ["camera", "status", "yaw_deg", "sigma_deg", "comp"]
    if two_step:
        head += ["two_step_deg"]
    if placed:
        head += ["x_m", "y_m", "z_m"] if result.get("positions_metric") else ["x", "y", "z"]
    if truth:
        head += ["true_deg", "err_aligned_deg"]
    rows = []
    for c in cams:
        row = [
            c["id"],
            c["status"],
            _fmt(c.get("yaw_deg")),
            _fmt(c.get("yaw_sigma_deg"), 4),
            _fmt(c.get("component")),
        ]
        if two_step:
            row += [_fmt(c.get("yaw_two_step_deg"))]
        if placed:
            row += [_fmt(v, 3) for v in (c.get("position_m") or [None] * 3)]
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
        # A "|" inside a cell is escaped (Markdown tables; e.g. |eps_e| in a certificate).
        out.append("| " + " | ".join(str(v).replace("|", "\\|") for v in r) + " |")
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
    from pipeline.io.truth_yaws import load_truth

    t = load_truth(path)  # the file parsed and checked once, either form
    yaws = t.yaw_rad_by_id
    positions = None
    if t.position_m_by_id is not None:
        positions = {k: np.asarray(v, float) for k, v in t.position_m_by_id.items()}
    return Truth(dict(yaws), positions)


def _edge_eta_errors_deg(result: dict, truth_rad: dict) -> list:
    out = []
    for e in result["edges"]:
        if e["source"] in truth_rad and e["target"] in truth_rad:
            true = truth_rad[e["source"]] - truth_rad[e["target"]]
            out.append(math.degrees(wrap(e["eta_rad"] - true)))
        else:
            out.append(None)
    return out


def report_md(result: dict, gt, plots: list[str]) -> str:
    """The text of ``OUT/report.md`` from the result (``result_to_json`` form)."""
    timing = result["timing_s"]
    stage_times = {s: timing[s] for s in STAGES if s != "report" and s in timing}
    cams = result["cameras"]
    n_est = sum(c["status"] == "estimated" for c in cams)
    m = result["metrics"]
    lines = [
        "# camnet calibration report",
        "",
        f"- cameras file: `{result.get('input')}`",
        f"- cameras estimated: **{n_est} of {len(cams)}** in "
        f"{len(result['components'])} component(s); anchor `{result['anchor']}`",
        f"- features: {result['config']['features']['detector']}; two-view route: "
        f"{result['config']['two_view']['route']}; SO(2) method: {result['method']}",
        f"- edges used: {len(result['edges'])}; pairs dropped: {len(result['dropped_edges'])}",
        f"- residual RMS / max: {_fmt(m.get('residual_rms_deg'), 4)} / "
        f"{_fmt(m.get('residual_max_deg'), 4)} deg",
        "- wall (CPU) time per stage, s: "
        + ", ".join(
            f"{s} {w:.2f} ({timing.get(f'{s}.cpu', float('nan')):.2f})"
            for s, w in stage_times.items()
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
            _fmt(c.get("yaw_sigma_deg"), 4),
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
    lines += [_md_table(head, rows), ""]
    lines += _positions_md(result)
    lines += _certificate_md(result)
    lines += ["## Edges used", ""]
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
        pre = [d for d in few if d.get("stage") == "prefilter"]
        # The prefilter's model is in each reason (pipeline/stages/pair_prefilter.py).
        n_up = sum("upright 3-point" in (d.get("reason") or "") for d in pre)
        models = ", ".join(
            f"{n} {name}"
            for n, name in ((n_up, "upright 3-point"), (len(pre) - n_up, "fundamental-matrix"))
            if n
        )
        lines += [
            f"{len(few)} pair(s) never reached two-view geometry: {len(few) - len(pre)} with "
            f"too few matches, {len(pre)} with too few prefilter inliers"
            + (f" ({models})" if models else "")
            + " (listed in result.json, `dropped_edges`, stages `matching` and `prefilter`).",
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


def _certificate_md(result: dict, max_cycles: int = 10) -> list[str]:
    """The K class certificate of each component (issue 12): status, why, its assumption,
    and the cycles that keep it from being guaranteed."""
    rows, cycles = [], []
    for comp in result["components"]:
        cert = comp.get("certificate") or {}
        rows.append(
            [
                comp["id"],
                f"`{comp['anchor']}`",
                comp["num_cameras"],
                cert.get("status", "not computed"),
                cert.get("reason", ""),
            ]
        )
        for c in cert.get("failing_cycles", []):
            cycles.append(
                [
                    comp["id"],
                    " -> ".join(f"`{v}`" for v in c["cameras"]),
                    c["status"],
                    _fmt(c["closure_deg"], 3),
                    _fmt(c["bound_deg"], 3),
                    _fmt(c["margin_deg"], 3),
                ]
            )
    if not rows:
        return []
    lines = [
        "## K class certificate",
        "",
        _md_table(["component", "anchor", "cameras", "status", "why"], rows),
        "",
    ]
    assumptions = [
        f"- component {comp['id']}: {comp['certificate']['assumption']}"
        for comp in result["components"]
        if (comp.get("certificate") or {}).get("assumption")
    ]
    if assumptions:
        lines += ["Assumptions:", "", *assumptions, ""]
    if cycles:
        head = ["component", "cycle", "status", "closure (deg)", "bound (deg)", "margin (deg)"]
        lines += [
            f"Cycles that are not certified ({len(cycles)}; the first {min(len(cycles), max_cycles)}):",
            "",
            _md_table(head, cycles[:max_cycles]),
            "",
        ]
    return lines


def _positions_md(result: dict) -> list[str]:
    """The Positions section (multi-view refinement), or nothing without positions."""
    cams = result["cameras"]
    if not any(c.get("position_m") is not None for c in cams):
        return []
    unit = "m" if result.get("positions_metric") else "arbitrary units"
    grav = any(c.get("gravity_change_deg") is not None for c in cams)
    rows = [
        [
            f"`{c['id']}`",
            *(_fmt(v, 3) for v in (c.get("position_m") or [None] * 3)),
            _fmt(c.get("yaw_two_step_deg"), 4),
            _fmt(c.get("yaw_deg"), 4),
            "yes" if c.get("yaw_refined") else "no",
            _fmt(c.get("num_observations")),
            *([_fmt(c.get("gravity_change_deg"), 4)] if grav else []),
        ]
        for c in cams
    ]
    head = ["camera", "x", "y", "z", "yaw two-step (deg)", "yaw refined (deg)", "refined", "obs"]
    head += ["gravity change (deg)"] if grav else []
    lines = [
        "## Positions",
        "",
        f"Camera centres from the multi-view refinement ({unit}; x along the anchor's "
        "heading, x = y = 0 below the anchor, z = 0 the fitted ground; CONVENTIONS.md).",
        "",
        _md_table(head, rows),
        "",
    ]
    m = result["metrics"]
    if m.get("yaw_rms_aligned_two_step_deg") is not None:
        lines += [
            f"Offset-aligned yaw error RMS / max: two-step "
            f"{_fmt(m['yaw_rms_aligned_two_step_deg'], 4)} / "
            f"{_fmt(m.get('yaw_max_aligned_two_step_deg'), 4)} deg, refined "
            f"{_fmt(m.get('yaw_rms_aligned_deg'), 4)} / {_fmt(m.get('yaw_max_aligned_deg'), 4)} deg.",
            "",
        ]
    for comp in (result.get("refinement") or {}).get("components", []):
        if not comp["accepted"]:
            lines += [f"Refinement of component {comp['id']} rejected: {comp['reason']}.", ""]
        else:
            lines += [
                f"Component {comp['id']}: reprojection RMS "
                f"{_fmt(comp.get('reprojection_rms_two_step_px'), 3)} px with the two-step "
                f"yaws, {_fmt(comp.get('reprojection_rms_refined_px'), 3)} px refined "
                f"({comp['num_observations']} observations of {comp['num_points']} points)."
                + (
                    f" Gravity prior sigma estimated from the images: "
                    f"{_fmt(comp['gravity_sigma_deg'], 4)} deg (redundancy "
                    f"{_fmt(comp.get('gravity_redundancy'), 3)} of the priors, 2 per camera); "
                    + (
                        "the gravity refined in the adjustment (column gravity change)."
                        if comp.get("gravity_refined")
                        else "the given gravity held (refining it did not move the yaws "
                        "beyond their noise)."
                    )
                    if comp.get("gravity_sigma_deg") is not None
                    else ""
                )
                + (
                    f" Focal lengths x {_fmt(comp['focal_scale'], 5)} from the images: "
                    + ("kept." if comp.get("focal_refined") else "not kept (within the noise).")
                    if comp.get("focal_scale") is not None
                    else ""
                )
                + (
                    f" Yaw sigmas: the track jackknife gives "
                    f"{comp['sigma_jackknife_factor']:.3g} x the adjustment's variance"
                    + (
                        ", so they are raised to it."
                        if comp["sigma_jackknife_factor"] > 1
                        else "; they are the adjustment's (never lowered)."
                    )
                    if comp.get("sigma_jackknife_factor") is not None
                    else ""
                ),
                "",
            ]
    return lines


def write_report(workdir: WorkDir, result: dict, gt, config: ReportConfig) -> list[str]:
    """Write ``OUT/report.md`` and, with ``config.plots``, the plots; return the plot paths.

    ``result`` is the result as written (``pipeline.io.results.result_to_json``).
    """
    plots: list[str] = []
    if config.plots:
        from pipeline.io.plots import write_plots

        plots = [str(p) for p in write_plots(workdir, result, gt, config)]
    workdir.save_report_md(report_md(result, gt, plots))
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
    return plots
