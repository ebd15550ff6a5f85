"""PNG plots of a calibration (matplotlib, Agg backend; no display needed).

- ``map``: top-down view (world x right, y up; CONVENTIONS.md "World frame") of the
  cameras with their estimated headings (arrows at yaw, CCW from +x) and, with ground
  truth, the true headings. The cameras stand at the positions the multi-view
  refinement estimated (stage refine, in the anchor's frame) when it placed every
  camera, else at the true positions, else at a spring layout of the measurement
  graph, and the plot says which.
- ``graph``: the measurement graph at the same positions, edges coloured by the
  absolute residual of the SO(2) fit (deg), dropped pairs that reached two-view
  geometry dashed grey.
- ``errors``: per camera, the offset-aligned yaw error against truth (deg), or
  without truth the estimated yaw standard deviation (deg).
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.transforms as mtransforms  # noqa: E402
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from pipeline.config import ReportConfig  # noqa: E402
from pipeline.stages.workdir import WorkDir  # noqa: E402

__all__ = ["camera_positions", "write_plots"]


def camera_positions(result: dict, gt) -> tuple[dict[str, np.ndarray], bool | str]:
    """Top-down (x, y) position of each camera, and where they come from.

    The second value is ``"estimated"`` for the refinement's ``position_m`` (when every
    camera was placed), True for true positions, False for the schematic graph layout.
    """
    ids = [c["id"] for c in result["cameras"]]
    if ids and all(c.get("position_m") is not None for c in result["cameras"]):
        est = {c["id"]: np.asarray(c["position_m"][:2], float) for c in result["cameras"]}
        return est, "estimated"
    known = gt.position_m_by_id if gt is not None else None
    if known is not None and all(i in known for i in ids):
        return {i: np.asarray(known[i][:2], float) for i in ids}, True
    g = nx.Graph()
    g.add_nodes_from(ids)
    g.add_edges_from((e["source"], e["target"]) for e in result["edges"])
    pos = nx.spring_layout(g, seed=0)
    return {i: np.asarray(p, float) for i, p in pos.items()}, False


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _scale(pos: dict) -> float:
    pts = np.array(list(pos.values()))
    span = float(np.max(np.ptp(pts, axis=0))) if len(pts) > 1 else 1.0
    return 0.12 * (span if span > 0 else 1.0)


def _arrows(ax, pos: dict, yaw: dict, length: float, *, color: str, width: float) -> None:
    """Arrows of ``length`` from each camera's position along its yaw (one artist)."""
    if not yaw:
        return
    at = np.array([pos[i] for i in yaw])
    y = np.array(list(yaw.values()))
    ax.quiver(
        at[:, 0], at[:, 1], length * np.cos(y), length * np.sin(y), angles="xy",
        scale_units="xy", scale=1.0, color=color, width=0.0025 * width, headwidth=4,
        headlength=5, headaxislength=4.5, zorder=2,
    )  # fmt: skip


def _labels(ax, cams: list, pos: dict) -> None:
    """Each camera's id below right of its position, 7 pt."""
    off = mtransforms.offset_copy(ax.transData, fig=ax.figure, x=4, y=-10, units="points")
    for c in cams:
        p = pos[c["id"]]
        ax.text(p[0], p[1], c["id"], fontsize=7, transform=off)


def write_plots(workdir: WorkDir, result: dict, gt, config: ReportConfig) -> list[Path]:
    """Write ``OUT/plots/{map,graph,errors}.png``; return their paths."""
    pos, true_pos = camera_positions(result, gt)
    estimated_pos = true_pos == "estimated"
    cams = result["cameras"]
    L = _scale(pos)
    paths = []

    # --- map --- (arrows, markers and labels each one artist: per-camera artists made the
    # plots most of the report stage's time on 48-100 cameras)
    fig, ax = plt.subplots(figsize=(6.4, 5.6), dpi=config.plot_dpi)
    true_yaw, est_yaw, est_at, rejected_at = {}, {}, [], []
    for c in cams:
        if estimated_pos:
            t = c.get("true_yaw_rad")  # the estimate's frame: relative to the anchor
        elif gt is not None and c["id"] in gt.ids:
            t = gt.yaw_rad(c["id"])
        else:
            t = None
        if t is not None:
            true_yaw[c["id"]] = t
        if c["status"] == "estimated" and c["yaw_rad"] is not None:
            y = c["yaw_rad"]
            if (
                not estimated_pos
                and gt is not None
                and c["id"] in gt.ids
                and "yaw_error_aligned_deg" in c
            ):
                # Draw the estimate in the truth's frame: remove the aligned error only
                # (the result's true_yaw_rad is relative to the anchor: use the truth's).
                y = gt.yaw_rad(c["id"]) + math.radians(c["yaw_error_aligned_deg"])
            est_yaw[c["id"]] = y
            est_at.append(pos[c["id"]])
        else:
            rejected_at.append(pos[c["id"]])
    _arrows(ax, pos, true_yaw, L, color="0.6", width=2.5)
    _arrows(ax, pos, est_yaw, L, color="C0", width=1.2)
    if est_at:
        ax.plot(*np.array(est_at).T, "o", color="C0", ms=4, ls="none")
    if rejected_at:
        ax.plot(*np.array(rejected_at).T, "x", color="C3", ms=7, ls="none")
    _labels(ax, cams, pos)
    ax.set_aspect("equal")
    ax.margins(0.15)
    title = "estimated headings (blue)"
    if gt is not None:
        title += ", true (grey; estimate offset-aligned)"
    unit = "m" if (true_pos is True or result.get("positions_metric")) else "arbitrary units"
    if estimated_pos:
        title += f"\nestimated positions ({unit}; the anchor's frame, truth anchored)"
    elif not true_pos:
        title += "\npositions schematic (graph layout): no estimated positions"
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(f"x ({unit})" if true_pos else "")
    ax.set_ylabel(f"y ({unit})" if true_pos else "")
    fig.tight_layout()
    paths.append(workdir.save_plot("map", _png(fig)))

    # --- graph ---
    fig, ax = plt.subplots(figsize=(6.4, 5.6), dpi=config.plot_dpi)
    dropped = [
        (pos[d["source"]], pos[d["target"]])
        for d in result["dropped_edges"]
        if d.get("stage") in ("verify", "cycle_consistency", "two_view", "residual")
    ]
    if dropped:
        ax.add_collection(
            LineCollection(dropped, colors="0.75", linestyles="--", linewidths=0.8, zorder=1)
        )
    res = [
        abs(e["residual_deg"]) if e["residual_deg"] is not None else 0.0 for e in result["edges"]
    ]
    vmax = max(max(res, default=0.0), 1e-3)
    cmap = plt.get_cmap("viridis")
    if result["edges"]:
        segments = [(pos[e["source"]], pos[e["target"]]) for e in result["edges"]]
        colors = cmap(np.asarray(res) / vmax)
        ax.add_collection(LineCollection(segments, colors=colors, linewidths=1.8, zorder=2))
    for ok, color in ((True, "k"), (False, "C3")):
        at = [pos[c["id"]] for c in cams if (c["status"] == "estimated") == ok]
        if at:
            ax.plot(*np.array(at).T, "o", color=color, ms=4, ls="none", zorder=3)
    _labels(ax, cams, pos)
    ax.autoscale_view()
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0.0, vmax))
    fig.colorbar(sm, ax=ax, label="|residual| (deg)")
    ax.set_aspect("equal")
    ax.margins(0.15)
    ax.set_title(
        f"measurement graph: {len(result['edges'])} edges used (dashed: dropped after two-view)",
        fontsize=9,
    )
    fig.tight_layout()
    paths.append(workdir.save_plot("graph", _png(fig)))

    # --- errors per camera ---
    fig, ax = plt.subplots(figsize=(max(4.0, 0.3 * len(cams) + 2), 3.4), dpi=config.plot_dpi)
    ids = [c["id"] for c in cams]
    x = np.arange(len(ids))
    if gt is not None:
        val = [c.get("yaw_error_aligned_deg", np.nan) for c in cams]
        ax.bar(x, np.nan_to_num(val), color="C0")
        ax.set_ylabel("yaw error, offset-aligned (deg)")
        ax.axhline(0.0, color="k", lw=0.6)
    else:
        val = [c.get("yaw_sigma_deg") for c in cams]
        val = [np.nan if v is None else v for v in val]
        ax.bar(x, np.nan_to_num(val), color="C1")
        ax.set_ylabel("yaw sigma (deg)")
    ax.set_xticks(x, ids, rotation=90, fontsize=7)
    fig.tight_layout()
    paths.append(workdir.save_plot("errors", _png(fig)))
    return paths
