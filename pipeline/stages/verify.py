"""Stage ``verify``: drop edges that fail the inlier, cheirality, tilt and cycle checks."""

from __future__ import annotations

import logging

import numpy as np

from pipeline.config import VerifyConfig
from pipeline.io.work_files import save_work_file
from pipeline.scene.cameras import CameraSet
from pipeline.stages.common import finish_stage, stage_clock, without_focal_share
from pipeline.stages.records import DroppedPair, EdgesOutput, KeptEdge, TwoViewOutput
from pipeline.stages.workdir import WorkDir
from pipeline.verify.edges import CandidateEdges, verify_edges
from pipeline.verify.error_floor import final_sigmas, honest_candidates

__all__ = [
    "run_verify",
]


logger = logging.getLogger(__name__)


# --- stage 4: verification --------------------------------------------------------


def run_verify(
    workdir: WorkDir, config: VerifyConfig, cams: CameraSet, two_view: TwoViewOutput
) -> EdgesOutput:
    """Stage 4: local edge checks and cycle consistency (``pipeline.verify.edges``).

    Writes ``OUT/edges.json`` (kept edges; dropped edges with stage and reason) and
    ``OUT/reports/verify.json``; returns the record.
    """
    t0 = stage_clock()
    recs = [r for r in two_view.pairs if r.stage == "two_view"]
    early = [r for r in two_view.pairs if r.stage != "two_view"]
    nan = float("nan")

    def col(name, default=nan):
        values = (getattr(r, name) for r in recs)
        return np.array([default if v is None else v for v in values], dtype=np.float64)

    # The focal lengths' share (two_view/upright.py U7) is common to a camera's pairs and
    # all but cancels around a cycle (the Strecha sets' short cycles close to a median z^2
    # of 0.02-0.05 with it): the checks and the floor of the cycles use the sigma without
    # it, and the kept edges get it back.
    focal = col("eta_sigma_focal_rad", 0.0)
    two_view_sigma = col("eta_sigma_rad")
    cand = CandidateEdges(
        source=np.array([r.a for r in recs], np.int64),
        target=np.array([r.b for r in recs], np.int64),
        eta_rad=col("eta_rad"),
        eta_sigma_rad=without_focal_share(two_view_sigma, focal),
        inliers=np.array([r.inliers or 0 for r in recs], np.int64),
        inlier_ratio=col("inlier_ratio", 0.0),
        residual_tilt_rad=col("residual_tilt_rad"),
        cheirality_ratio=col("cheirality_ratio", 0.0),
        gravity_sigma_rad=col("gravity_sigma_rad", 0.0),
        failure=tuple("" if r.ok else (r.decision or "failed") for r in recs),
    )
    cand, profiles = honest_candidates(cand, recs, config)
    res = verify_edges(cand, len(cams.cameras), config)
    sigma, floor2, amb, late = final_sigmas(cand, profiles, res.kept, len(cams.cameras), config)
    kept, dropped = [], []
    for r in early:
        dropped.append(DroppedPair(r.source, r.target, r.a, r.b, r.stage, r.decision))
    for i, r in enumerate(recs):
        if res.kept[i] and not late[i]:
            w = float(res.worst_cycle_error_rad[i])
            kept.append(
                KeptEdge(
                    source=r.source,
                    target=r.target,
                    a=r.a,
                    b=r.b,
                    eta_rad=r.eta_rad,
                    eta_sigma_rad=float(np.hypot(sigma[i], focal[i])),
                    inliers=r.inliers,
                    inlier_ratio=r.inlier_ratio,
                    num_matches=r.num_matches,
                    residual_tilt_rad=r.residual_tilt_rad,
                    cheirality_ratio=r.cheirality_ratio,
                    cycle_checked=bool(res.cycle_checked[i]),
                    worst_cycle_error_rad=None if np.isnan(w) else w,
                    eta_sigma_two_view_rad=float(two_view_sigma[i]),
                    ambiguity_mass=float(amb[i]),
                    eta_sigma_focal_rad=float(focal[i]),
                )
            )
        else:
            reason = res.reasons[i] or late[i]
            stage = (
                ("ambiguity" if cand.failure[i].startswith("ambiguous") else "two_view")
                if cand.failure[i]
                else ("cycle_consistency" if reason.startswith("cycle") else "verify")
            )
            if late[i].startswith("ambiguous"):
                stage = "ambiguity"
            eta = r.eta_rad if r.eta_rad is not None and np.isfinite(r.eta_rad) else None
            dropped.append(
                DroppedPair(r.source, r.target, r.a, r.b, stage, reason, eta_rad=eta)
            )
    output = EdgesOutput(tuple(kept), tuple(dropped), res.num_cycles, float(floor2.sigma_rad))
    save_work_file(workdir, output)
    by_stage: dict[str, int] = {}
    for d in dropped:
        by_stage[d.stage] = by_stage.get(d.stage, 0) + 1
    finish_stage(
        workdir,
        "verify",
        t0,
        {
            "num_candidates": len(recs),
            "num_kept": len(kept),
            "num_dropped": len(dropped),
            "dropped_by_stage": by_stage,
            "num_cycles": res.num_cycles,
            "cycle_rounds": res.cycle_rounds,
            "num_kept_unchecked_by_cycles": int(sum(not k.cycle_checked for k in kept)),
            "error_floor": {
                "deg": float(np.degrees(floor2.sigma_rad)),
                "num_cycles": floor2.num_cycles,
                "median_z2_two_view_sigmas": (
                    floor2.median_z2_before if np.isfinite(floor2.median_z2_before) else None
                ),
                "source": floor2.source,
            },
            "decisions": [
                f"{d.source}-{d.target} ({d.stage}): {d.reason}"
                for d in dropped
                if d.stage not in ("matching", "prefilter")
            ],
        },
    )
    logger.info(
        "verify: kept %d of %d edges; dropped %d by the local checks, %d by cycle "
        "consistency (%d short cycles)",
        len(kept),
        len(recs),
        by_stage.get("verify", 0) + by_stage.get("two_view", 0),
        by_stage.get("cycle_consistency", 0),
        res.num_cycles,
    )
    return output
