"""Stage ``estimate``: the SO(2) estimate of the verified measurement graph, with the residual
check.
"""

from __future__ import annotations

import logging
import typing

import numpy as np

from pipeline.config import SO2Config, VerifyConfig
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io.measurements import write_measurements
from pipeline.io.work_files import save_work_file
from pipeline.scene.cameras import CameraSet
from pipeline.so2.types import NetworkEstimate
from pipeline.stages.common import finish_stage, stage_clock, without_focal_share
from pipeline.stages.records import (
    DroppedPair,
    EdgesOutput,
    EstimateOutput,
    FeaturesOutput,
    KeptEdge,
)
from pipeline.stages.workdir import WorkDir

__all__ = [
    "inverse_variance_weights",
    "measurement_graph_from_edges",
    "run_estimate",
]


logger = logging.getLogger(__name__)


# --- stage 5: the SO(2) estimator ----------------------------------------------------


def inverse_variance_weights(eta_sigma_rad: np.ndarray) -> np.ndarray:
    """Step C weights ``1 / sigma^2`` (rad^-2) of measurements with standard deviations
    ``eta_sigma_rad`` (floored at 1e-9 rad): the paper's weighted least squares
    (eq. 16-18) with exact inverse variances. The one place weights come from sigmas.

    >>> inverse_variance_weights(np.array([0.5, 0.0])).tolist()
    [4.0, 9.999999999999999e+17]
    """
    return 1.0 / np.maximum(np.asarray(eta_sigma_rad, np.float64), 1e-9) ** 2


def _independent_sigmas(kept: typing.Sequence[KeptEdge]) -> tuple[np.ndarray, np.ndarray]:
    """The final and the two-view sigma of each edge without its focal share (U7)."""
    focal = [k.eta_sigma_focal_rad or 0.0 for k in kept]
    final = np.array([k.eta_sigma_rad for k in kept], np.float64)
    two_view = np.array(
        [
            k.eta_sigma_rad if k.eta_sigma_two_view_rad is None else k.eta_sigma_two_view_rad
            for k in kept
        ],
        np.float64,
    )
    return without_focal_share(final, focal), without_focal_share(two_view, focal)


def _weight_sigmas(kept: typing.Sequence[KeptEdge], error_floor_rad: float) -> np.ndarray:
    """``sqrt(eta_sigma^2 - floor^2 - focal^2)``, never below the edge's two-view sigma
    without its focal share (rounding)."""
    final, two_view = _independent_sigmas(kept)
    return np.sqrt(
        np.maximum(final**2 - float(error_floor_rad) ** 2, np.minimum(two_view, final) ** 2)
    )


def measurement_graph_from_edges(
    camera_set: CameraSet, kept: typing.Sequence[KeptEdge], error_floor_rad: float = 0.0
) -> MeasurementGraph:
    """The verified edges as a ``MeasurementGraph`` over all cameras.

    Weights are :func:`inverse_variance_weights` of the edges' ``eta_sigma_rad`` with the
    verify stage's common ``error_floor_rad`` taken back out: the floor keeps the stated
    sigmas honest, but as a weight it flattens the strong edges into the weak ones
    (measured on the rendered grid_3x3: offset-aligned RMS 0.027 deg with it in the
    weights, 0.0073 deg without; the real sets' yaws hardly change either way). So is each
    edge's focal share (``eta_sigma_focal_rad``, two_view/upright.py U7): an error common
    to a camera's edges, not one that independent weights average out (with it in the
    weights the two-step yaws were 0.0342 -> 0.0361 deg on fountain-P11, 0.457 -> 0.519 on
    squirrel36).
    """
    return MeasurementGraph(
        camera_ids=camera_set.ids,
        source=np.array([k.a for k in kept], np.int32),
        target=np.array([k.b for k in kept], np.int32),
        eta_rad=np.array([k.eta_rad for k in kept], np.float64),
        weight=inverse_variance_weights(_weight_sigmas(kept, error_floor_rad)),
        anchor=camera_set.anchor_index,
    )


def _estimate_with_residual_check(
    cams: CameraSet,
    kept: typing.Sequence[KeptEdge],
    so2: SO2Config,
    vcfg: VerifyConfig,
    error_floor_rad: float = 0.0,
):
    """Drop, one at a time, the edge the SO(2) fit contradicts most, and re-estimate.

    First the edges the robust estimator rejected (``RobustInfo.rejected_pairs``) are
    dropped and the network re-estimated without them.

    The filter step after the solve (STYLE.md sec. 3, after GLOMAP): while some edge has
    ``|residual| > verify.residual_floor_deg`` and ``|residual| / eta_sigma >
    verify.residual_sigma_factor``, the edge with the largest ratio is dropped (with its
    reason) and the network re-estimated. Catches wrong edges whose cycles close within
    the cycle tolerance but which the weighted fit cannot absorb.

    Returns
    -------
    kept : list of KeptEdge
        The edges that remain.
    dropped : list of DroppedPair
        Dropped edges with their reasons: ``stage = "so2"`` (rejected by the robust
        estimator) or ``"residual"``.
    notes : list of str
    graph : MeasurementGraph
        The graph of ``kept``.
    network : NetworkEstimate
        Its estimate: the last solve of the loop, not repeated.
    """
    from pipeline.so2.estimate import estimate_network

    kept = list(kept)
    dropped: list[DroppedPair] = []
    notes: list[str] = []
    floor = np.radians(vcfg.residual_floor_deg)
    while True:
        graph = measurement_graph_from_edges(cams, kept, error_floor_rad)
        net: NetworkEstimate = estimate_network(graph, so2)
        if not kept:
            break
        rejected = {
            frozenset(p[:2]): p[2]
            for info in net.infos
            for p in getattr(info, "rejected_pairs", ())
        }
        if rejected:
            # The robust estimator's own rejections (pipeline/so2/robust.py): dropped with its
            # reason (stage "so2"), then the network is re-estimated without them.
            for k in [k for k in kept if frozenset((k.source, k.target)) in rejected]:
                kept.remove(k)
                reason = rejected[frozenset((k.source, k.target))]
                dropped.append(
                    DroppedPair(k.source, k.target, k.a, k.b, "so2", reason, eta_rad=k.eta_rad)
                )
                logger.debug("estimate: %s-%s: %s", k.source, k.target, reason)
            continue
        r = np.abs(np.asarray(net.residual_rad, np.float64))
        # A residual of the fit is in the cycle space, where the focal share cancels.
        sig = _independent_sigmas(kept)[0]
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
            DroppedPair(k.source, k.target, k.a, k.b, "residual", reason, eta_rad=k.eta_rad)
        )
        logger.debug("estimate: %s-%s: %s", k.source, k.target, reason)
    return kept, dropped, notes, graph, net


def _variance_factors(net: NetworkEstimate) -> tuple[float | None, ...]:
    """Per component: the ``variance_factor`` of its ``SO2Info`` (None for isolated cameras)."""
    sizes = np.bincount(np.asarray(net.component), minlength=net.num_components)
    multi = [c for c in range(net.num_components) if sizes[c] > 1]
    vf: list[float | None] = [None] * net.num_components
    for c, info in zip(multi, net.infos, strict=False):
        vf[c] = None if info.variance_factor is None else float(info.variance_factor)
    return tuple(vf)


def run_estimate(
    workdir: WorkDir,
    config: SO2Config,
    cams: CameraSet,
    features: FeaturesOutput,
    edges: EdgesOutput,
    *,
    verify: VerifyConfig,
    route: str,
) -> EstimateOutput:
    """Stage 5: the SO(2) estimator on the verified graph, every component.

    Besides its own section it reads ``verify`` (the residual check's settings) and the
    two-view ``route`` (for the measurements file's comment). Writes
    ``OUT/estimate.json`` (per camera yaw, sigma, component, status, reason; per edge K
    and residual), ``OUT/measurements.json`` and ``OUT/reports/estimate.json``; returns
    the record.
    """
    t0 = stage_clock()
    kept, res_dropped, notes, graph, net = _estimate_with_residual_check(
        cams, edges.kept, config, verify, edges.error_floor_rad
    )
    write_measurements(
        workdir.measurements_path,
        graph,
        comment=f"verified relative yaws of camnet calibrate ({route} route)",
    )
    status, reasons = [], []
    for i, c in enumerate(cams.cameras):
        s, reason = str(net.status[i]), ""
        f = features.cameras[i]
        if f.status != "ok":
            s, reason = f.status, f.reason
        elif s == "not_connected":
            s = "no_matches"
            reason = f"camera {c.id!r}: no verified edge to any other camera (see dropped_edges)"
        status.append(s)
        reasons.append(reason)
    output = EstimateOutput(
        graph=graph,
        network=net,
        variance_factor=_variance_factors(net),
        kept=tuple(kept),
        dropped=tuple(res_dropped),
        camera_status=tuple(status),
        camera_reason=tuple(reasons),
        notes=tuple(notes),
    )
    save_work_file(workdir, output)
    n_est = sum(s == "estimated" for s in status)
    # Components with edges (isolated cameras are components of their own).
    edge_comp = np.asarray(net.component)[graph.source]
    n_comp = int(np.count_nonzero(np.bincount(edge_comp, minlength=net.num_components)))
    finish_stage(
        workdir,
        "estimate",
        t0,
        {
            "method": config.method,
            "num_cameras": len(status),
            "num_estimated": n_est,
            "num_edges": graph.num_edges,
            "num_dropped_by_residual": len(res_dropped),
            "num_components": n_comp,
            "timing_s": {k: float(v) for k, v in net.timing_s.items()},
            "decisions": [f"{d.source}-{d.target}: {d.reason}" for d in res_dropped]
            + [r for s, r in zip(status, reasons, strict=True) if s != "estimated"]
            + notes,
        },
    )
    logger.info(
        "estimate (%s): %d of %d cameras estimated in %d component(s) from %d edges",
        config.method,
        n_est,
        len(status),
        n_comp,
        graph.num_edges,
    )
    return output
