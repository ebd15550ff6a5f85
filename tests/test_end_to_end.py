"""End to end: render configs/grid_3x3.yaml at 640 x 480, calibrate it, compare with truth.

Issue 5, "Accuracy and speed": every camera estimated, offset-aligned yaw error at most
0.1 deg RMS and 0.3 deg max with the default (gravity-aware) route; tightened here to
what the pipeline reaches with a margin (measured: see the bounds' comments).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.config import CamnetConfig
from pipeline.geometry.angles import wrap
from pipeline.io.ground_truth import load_ground_truth
from pipeline.io.schema import validate

REPO = Path(__file__).resolve().parents[1]

#: Measured on this machine: RMS 0.0073 deg, max 0.0154 deg (default config, layout seed
#: 0, commit cda5ec6; 0.012 / 0.020 and 0.023 / 0.036 with earlier two-view stages). The
#: bounds keep a 4x margin.
MAX_RMS_ALIGNED_DEG = 0.03
MAX_MAX_ALIGNED_DEG = 0.06


@pytest.mark.slow
def test_grid_3x3_end_to_end(tmp_path, require_gl):
    from pipeline.cli.render import run_render
    from pipeline.stages.run import run_calibrate

    run_render(REPO / "configs" / "grid_3x3.yaml", tmp_path / "ds")
    run = run_calibrate(tmp_path / "ds", tmp_path / "out", CamnetConfig())
    res = run.result
    validate(res, "result", "result.json")
    assert len(res["cameras"]) == 9
    assert all(c["status"] == "estimated" for c in res["cameras"]), res["notes"]
    m = res["metrics"]
    assert m["num_compared"] == 9
    # Two-sided: a real estimate has a small but nonzero error.
    assert 0.002 < m["yaw_rms_aligned_deg"] <= MAX_RMS_ALIGNED_DEG
    assert m["yaw_max_aligned_deg"] <= MAX_MAX_ALIGNED_DEG
    # Independent check of the reported errors against the rendered truth.
    gt = load_ground_truth(tmp_path / "ds" / "ground_truth.yaml")
    est = np.array([c["yaw_rad"] for c in res["cameras"]])
    true = np.array([gt.yaw_rad(c["id"]) for c in res["cameras"]])
    d = wrap(est - true)
    d = wrap(d - np.arctan2(np.sin(d).mean(), np.cos(d).mean()))
    assert np.degrees(np.sqrt(np.mean(d**2))) == pytest.approx(m["yaw_rms_aligned_deg"], abs=1e-9)
    # The grid's neighbours are matched: at least the 12 row/column neighbour edges.
    assert len(res["edges"]) >= 12
    # Nothing wrong survived verification: every used edge agrees with truth to 0.5 deg.
    for e in res["edges"]:
        true_eta = gt.yaw_rad(e["source"]) - gt.yaw_rad(e["target"])
        assert abs(np.degrees(wrap(e["eta_rad"] - true_eta))) < 0.5
    # The multi-view refinement ran and placed every camera: metric positions (the layout
    # gives height_m) that match the rendered centres after a rigid alignment about z to
    # 2 cm (measured: grid_5x5 positions agree to 2 mm RMS, benchmarks/results/refine).
    assert res["refinement"]["components"][0]["accepted"], res["refinement"]
    assert res["positions_metric"] is True
    pos = np.array([c["position_m"] for c in res["cameras"]])
    true_pos = np.array([gt[c["id"]].position_m for c in res["cameras"]])
    a = gt.yaw_rad(res["anchor"])  # the result's frame: x along the anchor's heading
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    p_world = pos @ Rz.T
    t = (true_pos - p_world).mean(0)
    assert np.abs(p_world + t - true_pos).max() < 0.02
    assert sorted(p.name for p in (tmp_path / "out" / "colmap").iterdir()) == [
        "cameras.txt",
        "images.txt",
        "points3D.txt",
    ]


@pytest.mark.slow  # renders and calibrates 48 cameras (~30 s)
def test_object_ring_48_is_tied_across_a_cut_the_so2_estimate_left(tmp_path, require_gl):
    """configs/object_ring_48.yaml at seed 3: gravity known to 0.5 deg makes the narrow
    pairs' yaws uncertain by degrees, the two-step estimate comes out 19 deg apart across
    cam_19|cam_20 and its robust stage drops all 14 edges across that cut, so no track
    crosses it. Measured (twelfth session): 0.197 deg RMS, max 0.41, cam_20..cam_31 0.4-0.5
    deg off with sigmas of 0.1 deg, while the matched pairs across the cut were never
    checked again; with them (``_covisible_candidates``) 0.056 deg, max 0.131, against
    COLMAP's global mapper at 0.057 on the same images."""
    from pipeline.cli.render import run_render
    from pipeline.stages.run import run_calibrate

    run_render(REPO / "configs" / "object_ring_48.yaml", tmp_path / "ds", seed=3, progress=False)
    res = run_calibrate(tmp_path / "ds", tmp_path / "out", CamnetConfig()).result
    assert all(c["status"] == "estimated" for c in res["cameras"]), res["notes"]
    assert len(res["components"]) == 1
    m = res["metrics"]
    assert m["num_compared"] == 48
    assert m["yaw_rms_aligned_deg"] < 0.1 and m["yaw_max_aligned_deg"] < 0.25, m
    # Every camera's stated sigma covers its anchored error to 4 sigma.
    z = [
        c["yaw_error_anchored_deg"] / c["yaw_sigma_deg"]
        for c in res["cameras"]
        if c.get("yaw_sigma_deg") and c.get("yaw_error_anchored_deg") is not None
    ]
    assert len(z) == 47 and max(map(abs, z)) < 4.0, z


@pytest.mark.slow  # renders and calibrates 48 low-texture cameras (~15 s each)
@pytest.mark.parametrize(("seed", "rms_max_deg"), [(3, 1.2), (7, 0.65)])
def test_low_texture_ring_reports_no_camera_off_beyond_its_sigma(
    tmp_path, require_gl, seed, rms_max_deg
):
    """configs/object_ring_lowtex_48.yaml with gravity 0.5 deg off (stated).

    Seed 3: COLMAP registers 29 or 35 of its 48 cameras. A 7-camera chain of camnet's
    (cam_26-cam_33) was held 9-13 deg off with sigmas of 1.6-2.2 deg (1.98 deg RMS, five
    cameras more than 1 deg off beyond 3 sigma) until ``_move_block`` turned cam_29 with
    the cameras tied through it alone: 0.787 deg RMS, none uncovered (twelfth session).

    Seed 7: cam_28 was held 2.9 deg off with a sigma of 0.67 deg (0.715 deg RMS); its
    resection against the others' points put it 0.4 deg from the truth only once the
    covisible pairs had tied it to them, and the check did not run again after them. Now
    it does (``run_refine``), and keeps the move by the truncated cost: 0.515 deg RMS, max
    1.88 (thirteenth session).

    Issue 9: no camera more than 1 deg off may be reported with a sigma that does not
    cover it."""
    from benchmarks.real import uncovered_cameras
    from pipeline.cli.render import run_render
    from pipeline.stages.run import run_calibrate

    run_render(
        REPO / "configs" / "object_ring_lowtex_48.yaml", tmp_path / "ds", seed=seed,
        overrides=("render.gravity_noise_deg=0.5",), progress=False,
    )  # fmt: skip
    res = run_calibrate(tmp_path / "ds", tmp_path / "out", CamnetConfig()).result
    m = res["metrics"]
    assert m["num_compared"] >= 40, m
    assert uncovered_cameras(res["cameras"]) == 0
    assert m["yaw_rms_aligned_deg"] < rms_max_deg, m
