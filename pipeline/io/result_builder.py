"""The one builder of ``result.json`` and the one comparison with ground truth.

``camnet estimate`` (``pipeline.stages.estimate_file``) and ``camnet calibrate``
(the report stage) both turn a :class:`~pipeline.graph.measurement_graph.MeasurementGraph`
and its :class:`~pipeline.so2.types.NetworkEstimate` into a
:class:`~pipeline.io.results.YawResult` with :func:`build_result`; calibrate adds the
front-end statuses, the edges' quality figures and the dropped pairs. Errors against
truth follow CONVENTIONS.md ("Errors against ground truth"): both sides with each
component's anchor at 0, anchored and offset-aligned, ``W`` of paper eq. (3).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import typing

import numpy as np

from pipeline import __version__
from pipeline.config import CamnetConfig, to_mapping
from pipeline.geometry.angles import wrap
from pipeline.graph.build import GraphBuildInfo
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io.results import (
    CameraColumns,
    ComponentSummary,
    DroppedEdge,
    EdgeColumns,
    ResultMetrics,
    YawResult,
)
from pipeline.so2.types import NetworkEstimate
from pipeline.stages.records import RefineOutput

__all__ = [
    "build_result",
    "build_result_columns",
    "certificates",
    "component_subgraph",
    "k_and_theory_metrics",
    "rejected_edges",
    "truth_errors",
]

logger = logging.getLogger(__name__)


# --- errors against ground truth -------------------------------------------------------


def truth_errors(
    graph: MeasurementGraph, estimate: NetworkEstimate, truth_rad_by_id: dict[str, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, ResultMetrics]:
    """Per-camera errors against ground truth, per component with its own anchor.

    Parameters
    ----------
    graph : MeasurementGraph
    estimate : NetworkEstimate
        ``yaw_rad`` relative to each component's anchor (NaN if not connected).
    truth_rad_by_id : dict
        True yaw (rad) by camera id. A camera without a true yaw, or whose component's
        anchor has none, is not compared (NaN errors and ``true_rel_rad``).

    Returns
    -------
    true_rel_rad : (N,) float64
        ``wrap(theta_v - theta_anchor(v))``: truth with the component anchor at 0.
        The one comparison with truth of ``camnet estimate`` and ``camnet calibrate``.
    err_anchored_rad, err_aligned_rad : (N,) float64
        ``wrap(theta_hat_v - true_rel_v)``, and the same after removing the component's
        circular-mean offset (CONVENTIONS.md, "Errors against ground truth"); NaN for
        cameras that are not estimated.
    metrics : ResultMetrics
        ``W_rad2`` (paper eq. 3, over the estimated cameras, anchors included with
        their zero error) and RMS/max of both errors in degrees.

    Examples
    --------
    >>> from pipeline.graph.measurement_graph import MeasurementGraph
    >>> g = MeasurementGraph(("a", "b", "c"), np.array([0, 1], np.int32),
    ...     np.array([1, 2], np.int32), np.zeros(2), np.ones(2))
    >>> est = NetworkEstimate(yaw_rad=np.array([0.0, 0.1, 0.3]), yaw_std_rad=None,
    ...     component=np.zeros(3, np.int32), status=("estimated",) * 3,
    ...     component_anchor=np.array([0]), k=np.zeros(2, np.int64),
    ...     residual_rad=np.zeros(2), method="tree", infos=(), timing_s={})
    >>> t, ea, eb, m = truth_errors(g, est, {"a": 1.0, "b": 1.0, "c": 1.2})
    >>> np.round(np.rad2deg(ea), 4).tolist()   # errors 0, 0.1, 0.1 rad
    [0.0, 5.7296, 5.7296]
    >>> round(m.W_rad2, 6)                     # (0 + 0.01 + 0.01) / 3
    0.006667
    """
    n = graph.num_cameras
    nan = float("nan")
    truth = np.array([truth_rad_by_id.get(c, nan) for c in graph.camera_ids], dtype=np.float64)
    comp = np.asarray(estimate.component, dtype=np.int64)
    anchors = np.asarray(estimate.component_anchor, dtype=np.int64)
    true_rel = wrap(truth - truth[anchors[comp]])
    estimated = np.array([s == "estimated" for s in estimate.status], dtype=bool)
    estimated &= np.isfinite(true_rel)
    err = np.full(n, np.nan)
    err[estimated] = wrap(estimate.yaw_rad[estimated] - true_rel[estimated])
    aligned = np.full(n, np.nan)
    if estimated.any():
        c_est = comp[estimated]
        sin_sum = np.bincount(c_est, np.sin(err[estimated]), minlength=anchors.size)
        cos_sum = np.bincount(c_est, np.cos(err[estimated]), minlength=anchors.size)
        offset = np.arctan2(sin_sum, cos_sum)
        aligned[estimated] = wrap(err[estimated] - offset[c_est])
    e = err[estimated]
    a = aligned[estimated]
    if e.size:
        metrics = ResultMetrics(
            W_rad2=float(np.mean(e**2)),
            yaw_rms_anchored_deg=float(np.rad2deg(np.sqrt(np.mean(e**2)))),
            yaw_max_anchored_deg=float(np.rad2deg(np.max(np.abs(e)))),
            yaw_rms_aligned_deg=float(np.rad2deg(np.sqrt(np.mean(a**2)))),
            yaw_max_aligned_deg=float(np.rad2deg(np.max(np.abs(a)))),
            num_compared=int(e.size),
        )
    else:
        metrics = ResultMetrics(num_compared=0)
    return true_rel, err, aligned, metrics


def k_and_theory_metrics(
    graph: MeasurementGraph,
    estimate: NetworkEstimate,
    true_rel_rad: np.ndarray,
    noise_sigma_rad: float | None = None,
    k_hat: np.ndarray | None = None,
) -> tuple[dict, list[str]]:
    """e_K, the K-class check and the theory value E[W] against ground truth.

    Parameters
    ----------
    graph : MeasurementGraph
    estimate : NetworkEstimate
    true_rel_rad : (N,) float64
        Truth with each component's anchor at 0 (from :func:`truth_errors`).
    noise_sigma_rad : float, optional
        Noise standard deviation of a measurement of weight 1 (weights are inverse
        variances up to this scale), for ``theory_W_rad2``.
    k_hat : (M,) int, optional
        The edges' integer lift; default ``estimate.k``.

    Returns
    -------
    metrics : dict
        ``e_K`` (CONVENTIONS.md, ``K_bar = q(A theta_bar + eps)`` with the noise implied
        by the truth, ``eps = wrap(eta - A theta_bar)``), ``e_K_aligned`` and
        ``k_class_correct`` (per component, :mod:`pipeline.so2.metrics`), and
        ``theory_W_rad2`` = ``sigma^2 / N sum_v R_v,anchor(v)`` (Sec. 5.3) over the
        estimated cameras, ``R`` the effective resistance with resistors ``1 / w_e``,
        read off the step C standard deviations (``R_v = yaw_std_v^2``); with unit
        weights this is the paper's value.
    notes : list of str
        Why a figure could not be computed.
    """
    from pipeline.so2.metrics import e_k, e_k_aligned, k_bar, k_class_equal

    out: dict = {}
    notes: list[str] = []
    if graph.num_edges:
        eps = wrap(graph.eta_rad - (true_rel_rad[graph.source] - true_rel_rad[graph.target]))
        kb = k_bar(graph, true_rel_rad, eps)
        k_hat = np.asarray(estimate.k if k_hat is None else k_hat, dtype=np.int64)
        out["e_K"] = e_k(k_hat, kb)
        comp = np.asarray(estimate.component, dtype=np.int64)
        sq_sum, class_ok = 0.0, True
        for c, anchor in enumerate(np.asarray(estimate.component_anchor).tolist()):
            nodes = np.flatnonzero(comp == c)
            if nodes.size < 2:
                continue
            sub, emap = component_subgraph(graph, nodes, int(anchor))
            aligned, _ = e_k_aligned(sub, k_hat[emap], kb[emap])
            sq_sum += aligned * emap.size
            class_ok = class_ok and k_class_equal(sub, k_hat[emap], kb[emap])
        out["e_K_aligned"] = sq_sum / graph.num_edges
        out["k_class_correct"] = bool(class_ok)
    if noise_sigma_rad is not None:
        estimated = np.array([s == "estimated" for s in estimate.status], dtype=bool)
        if estimate.yaw_std_rad is None:
            notes.append("theory E[W] not computed: no yaw standard deviations (so2.yaw_std)")
        elif estimated.any():
            # yaw_std^2 = diag of the anchored weighted Laplacian's inverse = R_v,anchor
            # with resistances 1/w_e; a weight-w measurement has variance sigma^2 / w.
            r = np.asarray(estimate.yaw_std_rad, dtype=np.float64)[estimated] ** 2
            out["theory_W_rad2"] = float(noise_sigma_rad**2 * np.sum(r) / r.size)
            out["noise_sigma_rad"] = float(noise_sigma_rad)
    return out, notes


# --- the robust estimator's rejections and the K-class certificate ---------------------


def component_subgraph(
    graph: MeasurementGraph, nodes: np.ndarray, anchor: int
) -> tuple[MeasurementGraph, np.ndarray]:
    """:func:`pipeline.graph.arrays.subgraph` of a component: ``(sub, edge_map)``.

    A component that is the whole graph (``nodes`` = every camera, in order) is the
    graph itself with ``anchor``: the same arrays, without the relabelling pass.
    """
    if nodes.size == graph.num_cameras and graph.num_cameras and int(nodes[-1]) == nodes.size - 1:
        sub = dataclasses.replace(
            graph,
            source=np.asarray(graph.source, dtype=np.int32),
            target=np.asarray(graph.target, dtype=np.int32),
            anchor=int(anchor),
        )
        return sub, np.arange(graph.num_edges, dtype=np.int64)
    from pipeline.graph.arrays import subgraph

    sub, _, emap = subgraph(graph, nodes, anchor)
    return sub, emap


def rejected_edges(
    graph: MeasurementGraph, estimate: NetworkEstimate
) -> tuple[np.ndarray, tuple[DroppedEdge, ...]]:
    """Edges the estimator rejected (``RobustInfo.rejected_pairs``): mask and records.

    Returns
    -------
    mask : (M,) bool
    dropped : tuple of DroppedEdge
        ``stage = "so2"``, with the estimator's reason.
    """
    if not any(getattr(info, "rejected_pairs", ()) for info in estimate.infos):
        return np.zeros(graph.num_edges, dtype=bool), ()
    index = {
        (a, b): e
        for e, (a, b) in enumerate(zip(graph.source.tolist(), graph.target.tolist(), strict=True))
    }
    pos = {c: i for i, c in enumerate(graph.camera_ids)}
    mask = np.zeros(graph.num_edges, dtype=bool)
    dropped = []
    for info in estimate.infos:
        for src, dst, why in getattr(info, "rejected_pairs", ()):
            e = index[(pos[src], pos[dst])]
            mask[e] = True
            dropped.append(
                DroppedEdge(
                    source=src, target=dst, reason=why, stage="so2", eta_rad=float(graph.eta_rad[e])
                )
            )
    return mask, tuple(dropped)


def certificates(
    graph: MeasurementGraph,
    estimate: NetworkEstimate,
    config: CamnetConfig,
    k: np.ndarray,
    rejected: np.ndarray,
    variance_factor: np.ndarray,
    weight_scale: str | None = None,
) -> dict[int, dict]:
    """:func:`pipeline.so2.certificate.certify_k_class` of every component with edges.

    The noise sigma of an edge is ``sqrt(f / w_e)``: ``f = 1`` for inverse-variance weights;
    for relative ones, an upper confidence limit of the component's variance factor or the
    robust estimator's closure scale, whichever is larger
    (:func:`pipeline.so2.certificate.noise_sigma_bound`).

    Returns
    -------
    dict
        Component id -> the ``certificate`` object of ``result.json``.
    """
    from pipeline.so2.certificate import certify_estimate

    cfg = config.so2
    scale_kind = weight_scale or config.measurements.weight_scale
    comp = np.asarray(estimate.component, dtype=np.int64)
    multi = [c for c in range(len(estimate.component_anchor)) if np.sum(comp == c) > 1]
    scale = {c: getattr(i, "scale_rad", None) for c, i in zip(multi, estimate.infos, strict=False)}
    out: dict[int, dict] = {}
    for c, anchor in enumerate(np.asarray(estimate.component_anchor).tolist()):
        nodes = np.flatnonzero(comp == c)
        if nodes.size < 2:
            continue
        if nodes.size > cfg.certificate_max_cameras:
            out[c] = {
                "guaranteed": False,
                "status": "not_guaranteed",
                "reason": f"not computed: {nodes.size} cameras > so2.certificate_max_cameras",
            }
            continue
        sub, emap = component_subgraph(graph, nodes, int(anchor))
        cert = certify_estimate(
            sub,
            np.asarray(k)[emap],
            cfg,
            used=~rejected[emap],
            exact_weights=scale_kind == "inverse_variance",
            variance_factor=float(variance_factor[c]),
            scale_rad=scale.get(c),
        )
        out[c] = cert.to_json()
    return out


# --- building the result ---------------------------------------------------------------


def _opt(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _consistent_k(graph: MeasurementGraph, estimate: NetworkEstimate, res: np.ndarray):
    """The integer lift with ``yaw_s - yaw_t - eta - 2 pi k = residual`` (schema's ``k``).

    Deviation: ``k`` is recomputed from the written yaws and residuals instead of taken
    from ``estimate.k``, so that the file is consistent whatever the estimator's lift
    convention; a disagreement is logged as a warning (it means the estimator's ``k``
    does not satisfy its documented identity).
    """
    yaw = np.nan_to_num(np.asarray(estimate.yaw_rad, dtype=np.float64))
    s, t = graph.source, graph.target
    lift = (yaw[s] - yaw[t] - graph.eta_rad - res) / (2 * np.pi)
    k = np.rint(lift).astype(np.int64)
    given = np.asarray(estimate.k, dtype=np.int64)
    bad = np.flatnonzero(k != given)
    if bad.size:
        logger.warning(
            "the estimator's k disagrees with yaw_s - yaw_t - eta - 2 pi k = residual on "
            "%d of %d edges (first: edge %d, k %d instead of %d); writing the consistent k",
            bad.size,
            k.size,
            int(bad[0]),
            int(given[bad[0]]),
            int(k[bad[0]]),
        )
    return k


def _build(
    graph: MeasurementGraph,
    estimate: NetworkEstimate,
    config: CamnetConfig,
    *,
    build_info: GraphBuildInfo | None = None,
    truth_rad_by_id: dict[str, float] | None = None,
    noise_sigma_rad: float | None = None,
    timing_s: dict[str, float] | None = None,
    notes: typing.Sequence[str] = (),
    input_path: str | None = None,
    ground_truth_path: str | None = None,
    camera_status: typing.Sequence[str] | None = None,
    camera_reason: typing.Sequence[str] | None = None,
    dropped_edges: typing.Sequence[DroppedEdge] = (),
    variance_factor: typing.Sequence[float | None] | None = None,
    weight_scale: str | None = None,
    refinement: RefineOutput | None = None,
    edges_wanted: bool = True,
) -> tuple[YawResult, np.ndarray]:
    """The :class:`~pipeline.io.results.YawResult` of an estimate, records as columns,
    and the mask of the graph edges the estimator rejected.

    Parameters and notes: :func:`build_result_columns`.
    """
    ids = graph.camera_ids
    comp = np.asarray(estimate.component, dtype=np.int64)
    anchors = np.asarray(estimate.component_anchor, dtype=np.int64)
    num_comp = int(anchors.size)
    edge_comp = comp[graph.source]
    cams_per = np.bincount(comp, minlength=num_comp)
    edges_per = np.bincount(edge_comp, minlength=num_comp)

    truth = truth_rad_by_id is not None
    ref = refinement if refinement is not None and refinement.method != "none" else None
    cam_est = estimate  # what the cameras report: the refined yaws when refined
    registered = np.zeros(len(ids), bool)
    rejected = np.zeros(len(ids), bool)
    if ref is not None:
        yaw_ref = np.array(
            [np.nan if c.yaw_rad is None else c.yaw_rad for c in ref.cameras], np.float64
        )
        # Cameras the refinement resected into a component (pipeline/refine/resection.py):
        # estimated there, by the refinement alone.
        registered = np.array([c.registered_component is not None for c in ref.cameras], bool)
        # Estimated by the SO(2) stage, but the refinement found the yaw unsupported.
        rejected = np.array([c.rejected for c in ref.cameras], bool)
        cam_status = tuple(
            "rejected" if x else s for x, s in zip(rejected, estimate.status, strict=True)
        )
        if registered.any():
            comp = comp.copy()
            comp[registered] = [
                c.registered_component for c in ref.cameras if c.registered_component is not None
            ]
            cam_status = tuple(
                "estimated" if g and not x else s
                for g, x, s in zip(registered, rejected, cam_status, strict=True)
            )
        cam_est = dataclasses.replace(estimate, yaw_rad=yaw_ref, component=comp, status=cam_status)
        cams_per = np.bincount(comp, minlength=num_comp)
    if truth:
        true_rel, err, aligned, truth_metrics = truth_errors(graph, cam_est, truth_rad_by_id)
        if ref is not None:
            m2 = truth_errors(graph, estimate, truth_rad_by_id)[3]
            truth_metrics = dataclasses.replace(
                truth_metrics,
                yaw_rms_anchored_two_step_deg=m2.yaw_rms_anchored_deg,
                yaw_rms_aligned_two_step_deg=m2.yaw_rms_aligned_deg,
                yaw_max_aligned_two_step_deg=m2.yaw_max_aligned_deg,
            )
    # Per-component variance factors (infos: one per component with >= 2 cameras).
    multi = [c for c in range(num_comp) if cams_per[c] > 1]
    vf = np.full(num_comp, np.nan)
    if variance_factor is not None:
        vf[:] = [np.nan if v is None else v for v in variance_factor]
    else:
        for c, info in zip(multi, estimate.infos, strict=False):
            if info.variance_factor is not None:
                vf[c] = info.variance_factor
    std = estimate.yaw_std_rad
    if std is not None:
        std = np.asarray(std, dtype=np.float64)
        if (weight_scale or config.measurements.weight_scale) == "relative":
            # Deviation: weights are inverse variances only up to a common scale here,
            # so the sigmas get the a posteriori unit-weight variance (NaN on a tree).
            std = std * np.sqrt(vf[comp])
    if ref is not None:
        # The bundle adjustment's covariance replaces step C's where the yaw was refined.
        std = np.full(graph.num_cameras, np.nan) if std is None else std.copy()
        for v, rc in enumerate(ref.cameras):
            if rc.yaw_refined and rc.yaw_sigma_rad is not None:
                std[v] = rc.yaw_sigma_rad
            elif rc.registered_component is not None:
                # Moved into another component but not adjusted there: its two-step sigma
                # is relative to its own component's anchor, so none is known here.
                std[v] = np.nan
    # The cameras and edges as columns (pipeline.io.results.CameraColumns, EdgeColumns).
    n = graph.num_cameras
    status = np.array(estimate.status if camera_status is None else camera_status, dtype=str)
    if status.shape != (n,):
        status = status.reshape(n)
    reason = (
        np.array([r or "" for r in camera_reason], dtype=str)
        if camera_reason is not None
        else np.zeros(n, dtype="<U1")
    )
    registered &= ~rejected  # a registered camera the reseat check then rejected
    # The refinement's word on these cameras: status and its reason.
    for mask, value in ((registered, "estimated"), (rejected, "rejected")):
        if mask.any():
            status = status.astype(f"<U{max(status.dtype.itemsize // 4, 9)}")
            status[mask] = value
            why = [ref.cameras[v].reason for v in np.flatnonzero(mask)]
            reason = reason.astype(f"<U{max(reason.dtype.itemsize // 4, *map(len, why))}")
            reason[mask] = why
    est_ok = status == "estimated"
    if n and (status == "not_connected").any():
        if reason.dtype.itemsize < 4 * len(_NOT_CONNECTED):
            reason = reason.astype(f"<U{len(_NOT_CONNECTED)}")
        reason[(status == "not_connected") & (reason == "")] = _NOT_CONNECTED
    nan = np.full(n, np.nan)
    ids_arr = np.array(ids, dtype=str) if n else np.zeros(0, dtype="<U1")
    cam_arrays = {
        "camera_id": ids_arr,
        "camera_status": status,
        "camera_reason": reason,
        "camera_yaw_rad": np.where(est_ok, np.asarray(cam_est.yaw_rad, np.float64), np.nan),
        "camera_yaw_sigma_deg": (
            _finite_or_nan(np.where(est_ok, np.rad2deg(std), np.nan)) if std is not None else nan
        ),
        "camera_true_yaw_rad": _finite_or_nan(true_rel) if truth else nan,
        "camera_yaw_error_anchored_deg": _finite_or_nan(np.rad2deg(err)) if truth else nan,
        "camera_yaw_error_aligned_deg": _finite_or_nan(np.rad2deg(aligned)) if truth else nan,
        "camera_component": comp.copy(),
    }
    res = np.asarray(estimate.residual_rad, dtype=np.float64)
    k_arr = _consistent_k(graph, estimate, res)
    rejected, so2_dropped = rejected_edges(graph, estimate)
    certs = certificates(graph, estimate, config, k_arr, rejected, vf, weight_scale)
    m = graph.num_edges
    edge_arrays = {
        "edge_source": np.asarray(graph.source, dtype=np.int64),
        "edge_target": np.asarray(graph.target, dtype=np.int64),
        "edge_eta_rad": np.asarray(graph.eta_rad, dtype=np.float64),
        "edge_residual_rad": res,
        "edge_weight": np.asarray(graph.weight, dtype=np.float64),
        "edge_inlier_ratio": np.full(m, np.nan),
        "edge_residual_tilt_deg": np.full(m, np.nan),
        "edge_eta_sigma_deg": np.full(m, np.nan),
        "edge_k": k_arr,
        "edge_component": edge_comp.astype(np.int64),
    }
    if edges_wanted and rejected.any():
        # Edges the robust estimator rejected go to dropped_edges (stage "so2"), not edges.
        keep = ~rejected
        edge_arrays = {k: v[keep] for k, v in edge_arrays.items()}
    if not edges_wanted:
        edge_arrays = {k: v[:0] for k, v in edge_arrays.items()}
    cameras = CameraColumns(cam_arrays)
    edges = EdgeColumns(edge_arrays, ids_arr)
    if rejected.any():
        res = np.where(rejected, np.nan, res)
    components = []
    graph_cams = np.bincount(np.asarray(estimate.component, np.int64), minlength=num_comp)
    for c in range(num_comp):
        if cams_per[c] == 0:
            continue  # its one camera was registered into another component by the refinement
        n_graph = graph_cams[c]  # the cycles are those of the measurement graph
        num_cycles = int(edges_per[c] - n_graph + 1) if n_graph > 1 else 0
        components.append(
            ComponentSummary(
                id=c,
                anchor=ids[int(anchors[c])],
                num_cameras=int(cams_per[c]),
                num_edges=int(edges_per[c]),
                num_cycles=num_cycles,
                variance_factor=_opt(vf[c]),
                certificate=certs.get(c),
            )
        )
    finite = res[np.isfinite(res)]
    metrics = ResultMetrics(
        residual_rms_deg=float(np.rad2deg(np.sqrt(np.mean(finite**2)))) if finite.size else None,
        residual_max_deg=float(np.rad2deg(np.max(np.abs(finite)))) if finite.size else None,
    )
    all_notes = [str(n) for n in (build_info.notes if build_info else ())]
    all_notes += estimate.convergence_notes()
    anchor = ids[graph.anchor]
    if camera_status is not None and multi and comp[graph.anchor] not in multi:
        # The named anchor is in no estimated component (e.g. it has no image): the yaws of
        # the first component are relative to its own anchor; name that one, and say why.
        anchor = ids[int(anchors[multi[0]])]
        why = camera_status[graph.anchor]
        all_notes.insert(
            0,
            f"anchor {ids[graph.anchor]!r}"
            + (f" (named in {input_path})" if input_path else "")
            + f" is {why}, so the yaws are relative to camera {anchor!r} instead",
        )
    if truth:
        k_metrics: dict = {}
        if np.isfinite(true_rel).all():
            k_metrics, k_notes = k_and_theory_metrics(
                graph, estimate, true_rel, noise_sigma_rad, k_hat=k_arr
            )
            all_notes += k_notes
        metrics = dataclasses.replace(
            truth_metrics,
            residual_rms_deg=metrics.residual_rms_deg,
            residual_max_deg=metrics.residual_max_deg,
            **k_metrics,
        )
    if len(multi) > 1 or num_comp > len(multi):
        isolated = num_comp - len(multi)
        all_notes.append(
            f"{num_comp} connected components ({len(multi)} with edges"
            + (f", {isolated} isolated camera(s)" if isolated else "")
            + "), each with its own anchor: yaws of different components are not comparable"
        )
    all_notes.extend(notes)
    timing = dict(timing_s or {})
    for key, value in estimate.timing_s.items():
        timing[f"so2.{key}"] = float(value)
    result = YawResult(
        method=config.so2.method,
        tree=config.so2.tree,
        anchor=anchor,
        cameras=cameras,
        edges=edges,
        dropped_edges=tuple(dropped_edges) + so2_dropped,
        components=tuple(components),
        metrics=metrics,
        timing_s=timing,
        config=to_mapping(config),
        notes=tuple(all_notes),
        input=input_path,
        ground_truth=ground_truth_path,
        camnet_version=__version__,
        positions_metric=None if refinement is None else bool(refinement.positions_metric),
        refinement=None if refinement is None else _refinement_summary(refinement),
        edges_omitted=None if edges_wanted else True,
    )
    return result, rejected


def build_result(graph: MeasurementGraph, estimate: NetworkEstimate, config: CamnetConfig,
                 **kwargs) -> YawResult:  # fmt: skip
    """:func:`build_result_columns` with the cameras and edges as tuples of records.

    What ``camnet calibrate`` writes (parameters as :func:`build_result_columns`, plus
    ``edge_details``: per graph edge, extra :class:`~pipeline.io.results.EdgeResult`
    fields ``inliers``, ``inlier_ratio``, ``residual_tilt_deg``, ``eta_sigma_deg``);
    the refined cameras get their refinement fields (``yaw_two_step_rad``,
    ``yaw_refined``, ``position_m``, ``num_observations``).
    """
    edge_details = kwargs.pop("edge_details", None)
    result, rejected = _build(graph, estimate, config, **kwargs)
    cameras = tuple(result.cameras)
    ref = kwargs.get("refinement")
    if ref is not None and ref.method != "none":
        cameras = tuple(
            dataclasses.replace(c, **_refined_camera_fields(ref, v)) for v, c in enumerate(cameras)
        )
    edges = tuple(result.edges)
    if edge_details is not None:
        kept = [d for d, rej in zip(edge_details, rejected.tolist(), strict=True) if not rej]
        edges = tuple(dataclasses.replace(e, **d) for e, d in zip(edges, kept, strict=True))
    return dataclasses.replace(result, cameras=cameras, edges=edges)


def build_result_columns(
    graph: MeasurementGraph,
    estimate: NetworkEstimate,
    config: CamnetConfig,
    *,
    edges: bool = True,
    **kwargs,
) -> YawResult:
    """The result with its cameras and edges as columns (no Python object per record).

    ``cameras`` is a :class:`~pipeline.io.results.CameraColumns`, ``edges`` an
    :class:`~pipeline.io.results.EdgeColumns`; both read as sequences of records, and
    the writers use the arrays directly. What ``camnet estimate`` writes.

    Parameters
    ----------
    graph : MeasurementGraph
    estimate : NetworkEstimate
        From :func:`pipeline.so2.estimate.estimate_network`.
    config : CamnetConfig
        The effective config (written into the result).
    refinement : RefineOutput, optional
        The multi-view refinement: the cameras report its yaws and sigmas where refined.
    build_info : GraphBuildInfo, optional
        Its notes (merged edges, isolated cameras) go into ``notes``.
    truth_rad_by_id : dict, optional
        True yaws (rad) by id: adds per-camera truth/errors and the metrics against it.
    noise_sigma_rad : float, optional
        Noise standard deviation of the truth, for the theory value E[W].
    timing_s, notes, input_path, ground_truth_path : optional
        Stage times (``estimate.timing_s`` is added with an ``so2.`` prefix), extra
        notes, and the paths recorded in the result.
    camera_status, camera_reason : sequence of str, optional
        Per camera, replace ``estimate.status`` and the default reason (the front-end
        statuses of ``camnet calibrate``: ``no_image``, ``no_matches`` ...).
    dropped_edges : sequence of DroppedEdge
    variance_factor : sequence of float or None, optional
        Per component; default from ``estimate.infos`` (one per component with >= 2
        cameras).
    edges : bool
        False leaves the per-edge records out (``edges_omitted`` is then True; the
        components, metrics and notes still cover every edge): ``--no-edges``.
    weight_scale : {"relative", "inverse_variance"}, optional
        How to read the weights (default ``config.measurements.weight_scale``): relative
        weights scale the yaw sigmas by the square root of the variance factor.

    Notes
    -----
    The errors against truth (:func:`truth_errors`) cover the cameras with a true yaw;
    e_K and the K class (:func:`k_and_theory_metrics`) need a true yaw for every camera.
    """
    return _build(graph, estimate, config, edges_wanted=edges, **kwargs)[0]


def _finite_or_nan(x: np.ndarray) -> np.ndarray:
    """NaN where ``x`` is not finite (an infinite error or sigma is written as null)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(np.isfinite(x), x, np.nan)


#: The reason of a camera no edge touches.
_NOT_CONNECTED = "no measurement edge touches this camera"


def _refined_camera_fields(ref: RefineOutput, v: int) -> dict:
    c = ref.cameras[v]
    return {
        "yaw_two_step_rad": c.yaw_two_step_rad,
        "yaw_refined": c.yaw_refined,
        "position_m": c.position_m,
        "num_observations": c.num_observations,
        "gravity_refined": c.gravity_refined,
        "gravity_change_deg": c.gravity_change_deg,
    }


def _refinement_summary(ref: RefineOutput) -> dict:
    """``result.json``'s ``refinement``: ``refine.json`` without its cameras and key."""
    from pipeline.io.work_files import refine_to_json

    data = refine_to_json(ref)
    del data["cameras"], data["key"]
    return data
