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
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402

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


def write_plots(workdir: WorkDir, result: dict, gt, config: ReportConfig) -> list[Path]:
    """Write ``OUT/plots/{map,graph,errors}.png``; return their paths."""
    pos, true_pos = camera_positions(result, gt)
    estimated_pos = true_pos == "estimated"
    cams = result["cameras"]
    L = _scale(pos)
    paths = []

    # --- map ---
    fig, ax = plt.subplots(figsize=(6.4, 5.6), dpi=config.plot_dpi)
    for c in cams:
        p = pos[c["id"]]
        t = None
        if estimated_pos:
            t = c.get("true_yaw_rad")  # the estimate's frame: relative to the anchor
        elif gt is not None and c["id"] in gt.ids:
            t = gt.yaw_rad(c["id"])
        if t is not None:
            ax.annotate(
                "",
                xy=p + L * np.array([math.cos(t), math.sin(t)]),
                xytext=p,
                arrowprops={"arrowstyle": "-|>", "color": "0.6", "lw": 2.5},
            )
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
            ax.annotate(
                "",
                xy=p + L * np.array([math.cos(y), math.sin(y)]),
                xytext=p,
                arrowprops={"arrowstyle": "-|>", "color": "C0", "lw": 1.2},
            )
            ax.plot(*p, "o", color="C0", ms=4)
        else:
            ax.plot(*p, "x", color="C3", ms=7)
        ax.annotate(c["id"], p, textcoords="offset points", xytext=(4, -10), fontsize=7)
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
    for d in result["dropped_edges"]:
        if d.get("stage") in ("verify", "cycle_consistency", "two_view", "residual"):
            a, b = pos[d["source"]], pos[d["target"]]
            ax.plot([a[0], b[0]], [a[1], b[1]], "--", color="0.75", lw=0.8, zorder=1)
    res = [
        abs(e["residual_deg"]) if e["residual_deg"] is not None else 0.0 for e in result["edges"]
    ]
    vmax = max(max(res, default=0.0), 1e-3)
    cmap = plt.get_cmap("viridis")
    for e, r in zip(result["edges"], res, strict=True):
        a, b = pos[e["source"]], pos[e["target"]]
        ax.plot([a[0], b[0]], [a[1], b[1]], color=cmap(r / vmax), lw=1.8, zorder=2)
    for c in cams:
        p = pos[c["id"]]
        ax.plot(*p, "o", color="k" if c["status"] == "estimated" else "C3", ms=4, zorder=3)
        ax.annotate(c["id"], p, textcoords="offset points", xytext=(4, -10), fontsize=7)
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
