"""The wall-time model of ``camnet bench dask`` (benchmarks/dask_executor.py)."""

from __future__ import annotations

import pytest

from benchmarks.dask_executor import estimate_wall_s

COMPUTE_S = {"features": 0.1, "matching": 0.01, "two_view": 0.02}


def test_estimate_splits_compute_over_the_workers():
    e = estimate_wall_s(
        n_cameras=1000,
        workers=10,
        pairs_per_camera=5.0,
        compute_s=COMPUTE_S,
        driver_s_per_task=1e-4,
        load_s_per_image=0.0,
        driver_threads=1,
        serial_s=2.0,
    )
    # 1000 x 0.1 / 10 + 5000 x 0.01 / 10 + 5000 x 0.02 / 10 + 2, all bound by the workers.
    assert e["pairs"] == 5000
    assert e["total_s"] == pytest.approx(10 + 5 + 10 + 2)
    assert {e[f"{s}_bound"] for s in COMPUTE_S} == {"workers"}


def test_estimate_is_bound_by_the_driver_with_many_workers():
    e = estimate_wall_s(
        n_cameras=1000,
        workers=10_000,
        pairs_per_camera=5.0,
        compute_s=COMPUTE_S,
        driver_s_per_task=1e-3,
        load_s_per_image=0.004,
        driver_threads=2,
        serial_s=0.0,
    )
    # The driver's 1 ms per task (plus 2 ms of decode per image) is the floor.
    assert e["features_s"] == pytest.approx(1000 * (1e-3 + 0.002))
    assert e["matching_s"] == pytest.approx(5000 * 1e-3)
    assert e["two_view_bound"] == "driver"
