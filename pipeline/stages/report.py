"""Stage ``report``: result.json, report.md and the plots."""

from __future__ import annotations

import logging

from pipeline.config import CamnetConfig
from pipeline.stages.common import finish_stage, stage_clock
from pipeline.stages.workdir import WorkDir

__all__ = [
    "run_report",
]


logger = logging.getLogger(__name__)


# --- stage 6: report ----------------------------------------------------------------


def run_report(workdir: WorkDir, config: CamnetConfig) -> dict:
    """Stage 6: ``OUT/result.json``, ``OUT/report.md`` and the plots (``pipeline.io.report``)."""
    from pipeline.io.report import write_outputs

    t0 = stage_clock()
    result = write_outputs(workdir, config)
    return finish_stage(
        workdir,
        "report",
        t0,
        {
            "num_plots": len(result.get("_plots", [])),
            "has_ground_truth": "ground_truth" in result,
            "decisions": [],
        },
    )
