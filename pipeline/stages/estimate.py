"""Stage ``estimate``: the SO(2) estimate of the verified measurement graph, with the residual
check.
"""

from __future__ import annotations

import logging

import numpy as np

from pipeline.config import CamnetConfig
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io.measurements import write_measurements
from pipeline.scene.cameras import CameraSet
from pipeline.stages.common import finish_stage, load_camera_set, stage_clock
from pipeline.stages.workdir import WorkDir

__all__ = [
    "measurement_graph_from_edges",
    "run_estimate",
]


logger = logging.getLogger(__name__)


# --- stage 5: the SO(2) estimator ----------------------------------------------------


def measurement_graph_from_edges(camera_set: CameraSet, kept: list[dict]) -> MeasurementGraph:
    """The verified edges as a ``MeasurementGraph`` over all cameras.

    Weights are inverse variances ``1 / eta_sigma^2`` (rad^-2), the paper's weighted
    least squares of step C (eq. 16-18).
    """
    sigma = np.array([k["eta_sigma_rad"] for k in kept], np.float64)
    return MeasurementGraph(
        camera_ids=camera_set.ids,
        source=np.array([k["a"] for k in kept], np.int32),
        target=np.array([k["b"] for k in kept], np.int32),
        eta_rad=np.array([k["eta_rad"] for k in kept], np.float64),
        weight=1.0 / np.maximum(sigma, 1e-9) ** 2,
        anchor=camera_set.anchor_index,
    )


def _network_to_plain(net, graph: MeasurementGraph) -> dict:
    """A ``NetworkEstimate`` as plain data; isolated cameras get component None."""
    ids = graph.camera_ids
    comp = np.asarray(net.component)
    src = np.asarray(graph.source)
    comp_edges = (
        np.bincount(comp[src], minlength=net.num_components)
        if len(src)
        else (np.zeros(net.num_components, int))
    )
    comp_size = np.bincount(comp, minlength=net.num_components)
    cams = []
    for i in range(graph.num_cameras):
        y = float(net.yaw_rad[i])
        sd = None if net.yaw_std_rad is None else float(net.yaw_std_rad[i])
        connected = net.status[i] == "estimated"
        cams.append(
            {
                "yaw_rad": y if connected and np.isfinite(y) else None,
                "yaw_sigma_rad": sd if connected and sd is not None and np.isfinite(sd) else None,
                "component": int(comp[i]) if connected else None,
                "status": str(net.status[i]),
                "reason": "",
            }
        )
    edges = [
        {
            "k": int(net.k[e]),
            "residual_rad": float(net.residual_rad[e]),
            "component": int(comp[src[e]]),
        }
        for e in range(graph.num_edges)
    ]
    components = [
        {
            "id": c,
            "anchor": ids[int(net.component_anchor[c])],
            "num_cameras": int(comp_size[c]),
            "num_edges": int(comp_edges[c]),
            "num_cycles": int(comp_edges[c] - comp_size[c] + 1),
        }
        for c in range(net.num_components)
        if comp_edges[c] > 0
    ]
    timing = {k: float(v) for k, v in net.timing_s.items()}
    return {
        "cameras": cams,
        "edges": edges,
        "components": components,
        "timing_s": timing,
        "solver_notes": net.convergence_notes(),
    }


def _estimate_components(graph: MeasurementGraph, so2_config) -> dict:
    """``estimate_network`` on the graph, as plain data (per camera, per edge, components)."""
    from pipeline.so2.estimate import estimate_network

    n = graph.num_cameras
    if graph.num_edges == 0:
        cams = [
            {
                "yaw_rad": None,
                "yaw_sigma_rad": None,
                "component": None,
                "status": "not_connected",
                "reason": "",
            }
            for _ in range(n)
        ]
        return {"cameras": cams, "edges": [], "components": [], "timing_s": {}}
    net = estimate_network(graph, so2_config)
    return _network_to_plain(net, graph)


def _estimate_with_residual_check(cams: CameraSet, kept: list[dict], config: CamnetConfig):
    """Drop, one at a time, the edge the SO(2) fit contradicts most, and re-estimate.

    The filter step after the solve (STYLE.md sec. 3, after GLOMAP): while some edge has
    ``|residual| > verify.residual_floor_deg`` and ``|residual| / eta_sigma >
    verify.residual_sigma_factor``, the edge with the largest ratio is dropped (with its
    reason) and the network re-estimated. Catches wrong edges whose cycles close within
    the cycle tolerance but which the weighted fit cannot absorb.

    Returns
    -------
    kept : list of dict
        The edges that remain.
    dropped : list of dict
        Dropped edges (``stage = "residual"``) with their reasons.
    notes : list of str
    """
    vcfg = config.verify
    kept = list(kept)
    dropped: list[dict] = []
    notes: list[str] = []
    floor = np.radians(vcfg.residual_floor_deg)
    while kept:
        est = _estimate_components(measurement_graph_from_edges(cams, kept), config.so2)
        r = np.abs([e["residual_rad"] for e in est["edges"]])
        sig = np.array([k["eta_sigma_rad"] for k in kept])
        ratio = np.where(r > floor, r / np.maximum(sig, 1e-12), 0.0)
        e = int(np.argmax(ratio))
        if ratio[e] <= vcfg.residual_sigma_factor:
            break
        if len(dropped) >= vcfg.max_residual_drops:
            notes.append(
                f"residual check stopped after verify.max_residual_drops = "
                f"{vcfg.max_residual_drops} edges; the largest remaining residual is "
                f"{ratio[e]:.1f} eta sigmas"
            )
            break
        k = kept.pop(e)
        reason = (
            f"SO(2) residual {np.degrees(r[e]):.3f} deg = {ratio[e]:.1f} eta sigmas after the "
            f"estimate (> verify.residual_sigma_factor = {vcfg.residual_sigma_factor})"
        )
        dropped.append(
            {
                "source": k["source"],
                "target": k["target"],
                "a": k["a"],
                "b": k["b"],
                "stage": "residual",
                "reason": reason,
                "eta_rad": k["eta_rad"],
            }
        )
        logger.debug("estimate: %s-%s: %s", k["source"], k["target"], reason)
    return kept, dropped, notes


def run_estimate(workdir: WorkDir, config: CamnetConfig) -> dict:
    """Stage 5: the SO(2) estimator on the verified graph, every component.

    Writes ``OUT/estimate.json`` (per camera yaw, sigma, component, status, reason; per
    edge K and residual), ``OUT/measurements.json`` and ``OUT/reports/estimate.json``.
    """
    t0 = stage_clock()
    cams = load_camera_set(workdir)
    feats = workdir.load_json("features")["cameras"]
    edges = workdir.load_json("edges")
    kept, res_dropped, notes = _estimate_with_residual_check(cams, edges["kept"], config)
    graph = measurement_graph_from_edges(cams, kept)
    write_measurements(
        workdir.measurements_path,
        graph,
        comment=f"verified relative yaws of camnet calibrate ({config.two_view.route} route)",
    )
    est = _estimate_components(graph, config.so2)
    est["kept_edges"] = kept
    est["dropped_edges"] = res_dropped
    est["notes"] = notes + est.pop("solver_notes", [])
    cameras = []
    for i, c in enumerate(cams.cameras):
        e = est["cameras"][i]
        status, reason = e["status"], e.get("reason", "")
        f = feats[i]
        if f["status"] != "ok":
            status, reason = f["status"], f["reason"]
        elif status == "not_connected":
            status = "no_matches"
            reason = f"camera {c.id!r}: no verified edge to any other camera (see dropped_edges)"
        cameras.append({**e, "id": c.id, "status": status, "reason": reason})
    est["cameras"] = cameras
    workdir.save_json("estimate", est)
    n_est = sum(c["status"] == "estimated" for c in cameras)
    report = finish_stage(
        workdir,
        "estimate",
        t0,
        {
            "method": config.so2.method,
            "num_cameras": len(cameras),
            "num_estimated": n_est,
            "num_edges": graph.num_edges,
            "num_dropped_by_residual": len(res_dropped),
            "num_components": len(est["components"]),
            "timing_s": est.get("timing_s", {}),
            "decisions": [f"{d['source']}-{d['target']}: {d['reason']}" for d in res_dropped]
            + [c["reason"] for c in cameras if c["status"] != "estimated"]
            + notes,
        },
    )
    logger.info(
        "estimate (%s): %d of %d cameras estimated in %d component(s) from %d edges",
        config.so2.method,
        n_est,
        len(cameras),
        len(est["components"]),
        graph.num_edges,
    )
    return report
