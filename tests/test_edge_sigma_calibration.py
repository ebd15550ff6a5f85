"""Calibration of the verified edge sigmas against rendered truth (issue 9, item 1).

``z = wrap(eta - eta_true) / eta_sigma`` over the edges that verify keeps, on
``configs/ring_12.yaml`` rendered at 320 x 240 (seed 0). Measured at this commit: the
two-view (Gauss-Newton) sigmas give std(z) 1.51 (max |z| 3.5); with the error floor of
the short cycles (0.16 deg here) and the yaw profiles, std(z) 0.86, max |z| 1.9, over 33
edges. Over the other renders measured (grid_3x3, corridor_10, ring_12 seed 1,
explicit_4 at 320 x 240 and the room of tests/pipeline/frontend_data.py): pooled std(z)
0.91 (1.28 with the two-view sigmas), no |z| > 5 (benchmarks/results/edge_sigma/).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import CamnetConfig
from pipeline.geometry.angles import wrap
from pipeline.io.ground_truth import load_ground_truth

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_ring_12_edge_sigmas_cover_their_errors(tmp_path, require_gl):
    from pipeline.cli.render import run_render
    from pipeline.stages.run import run_calibrate

    run_render(
        REPO / "configs" / "ring_12.yaml",
        tmp_path / "ds",
        seed=0,
        overrides=["image.width=320", "image.height=240"],
    )
    run = run_calibrate(tmp_path / "ds", tmp_path / "out", CamnetConfig())
    gt = load_ground_truth(tmp_path / "ds" / "ground_truth.yaml")
    kept = run.workdir.load_json("edges")["kept"]
    assert len(kept) >= 25
    err = np.array(
        [wrap(k["eta_rad"] - (gt.yaw_rad(k["source"]) - gt.yaw_rad(k["target"]))) for k in kept]
    )
    z = err / np.array([k["eta_sigma_rad"] for k in kept])
    z_two_view = err / np.array([k["eta_sigma_two_view_rad"] for k in kept])
    assert 0.8 <= np.std(z) <= 1.25
    assert np.max(np.abs(z)) < 5
    # The two-view sigmas alone were optimistic here; the floor is what fixed it.
    assert np.std(z_two_view) > 1.3
    report = json.loads(run.workdir.stage_report_path("verify").read_text())
    floor = report["error_floor"]
    assert floor["source"] == "cycles" and 0.05 < floor["deg"] < 0.4
