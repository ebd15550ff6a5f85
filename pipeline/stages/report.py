"""Stage ``report``: result.json, report.md and the plots."""

from __future__ import annotations

import dataclasses
import logging
import math
import time

from pipeline.config import CamnetConfig, ReportConfig
from pipeline.io.report import Truth, write_report
from pipeline.io.result_builder import build_result
from pipeline.io.results import DroppedEdge, YawResult, result_to_json, write_result
from pipeline.stages.common import finish_stage, stage_clock
from pipeline.stages.records import (
    EdgesOutput,
    EstimateOutput,
    FeaturesOutput,
    RefineOutput,
    RunInputs,
)
from pipeline.stages.workdir import WorkDir

__all__ = [
    "run_report",
]


logger = logging.getLogger(__name__)


# --- stage 6: report ----------------------------------------------------------------


def run_report(
    workdir: WorkDir,
    config: ReportConfig,
    inputs: RunInputs,
    features: FeaturesOutput,
    edges: EdgesOutput,
    estimate: EstimateOutput,
    *,
    refine: RefineOutput | None = None,
    truth: Truth | None,
    run_config: CamnetConfig,
    timing_s: dict[str, float] | None = None,
) -> YawResult:
    """Stage 6: ``OUT/result.json`` (``pipeline.io.result_builder.build_result``, the
    builder of ``camnet estimate`` too), ``OUT/report.md`` and the plots.

    Parameters
    ----------
    config : ReportConfig
    inputs, features, edges, estimate
        The records of the run (``pipeline.stages.records``).
    refine : RefineOutput, optional
        The multi-view refinement: refined yaws, positions (``build_result``).
    truth : Truth or None
        The ground truth, read once by ``run_calibrate``.
    run_config : CamnetConfig
        The effective config, written into the result.
    timing_s : dict, optional
        Wall (``<stage>``) and CPU (``<stage>.cpu``) seconds of the earlier stages.

    Returns
    -------
    YawResult
        What was written to ``OUT/result.json``.
    """
    t0 = stage_clock()
    ts = time.perf_counter()
    notes = list(estimate.notes)
    notes += [
        f"image {p} has no camera in {inputs.cameras}; ignored"
        for p in features.images_without_camera
    ]
    for cid, s, r in zip(
        estimate.graph.camera_ids, estimate.camera_status, estimate.camera_reason, strict=True
    ):
        if s != "estimated":
            notes.append(f"camera {cid!r} {s}: {r}".rstrip(": "))
    dropped = [
        DroppedEdge(d.source, d.target, d.reason, d.stage, d.eta_rad)
        for d in (*edges.dropped, *estimate.dropped)
    ]
    details = [
        {
            "inliers": int(k.inliers),
            "inlier_ratio": float(k.inlier_ratio),
            "residual_tilt_deg": math.degrees(k.residual_tilt_rad),
            "eta_sigma_deg": math.degrees(k.eta_sigma_rad),
        }
        for k in estimate.kept
    ]
    result = build_result(
        estimate.graph,
        estimate.network,
        run_config,
        truth_rad_by_id=None if truth is None else truth.yaw_rad_by_id,
        timing_s=dict(timing_s or {}),
        notes=notes,
        input_path=inputs.cameras,
        ground_truth_path=inputs.ground_truth if truth is not None else None,
        camera_status=estimate.camera_status,
        camera_reason=estimate.camera_reason,
        edge_details=details,
        dropped_edges=dropped,
        variance_factor=estimate.variance_factor,
        weight_scale="inverse_variance",  # the weights are 1 / sigma^2 of the two-view stage
        refinement=refine,
    )
    data = result_to_json(result)
    plots = write_report(workdir, data, truth, config)
    result = dataclasses.replace(
        result, timing_s={**result.timing_s, "report": time.perf_counter() - ts}
    )
    workdir.record_outputs(workdir.result_path)
    write_result(workdir.result_path, result)
    finish_stage(
        workdir,
        "report",
        t0,
        {"num_plots": len(plots), "has_ground_truth": truth is not None, "decisions": []},
    )
    return result
