"""Helpers every stage uses: timing and the stage report, progress bars, worker counts and
the stored features.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np
from tqdm import tqdm

from pipeline.errors import InputError
from pipeline.frontend.features import ImageFeatures, undistort_points
from pipeline.frontend.store import Store
from pipeline.stages.records import FeaturesOutput
from pipeline.stages.workdir import WorkDir

__all__ = [
    "finish_stage",
    "load_features",
    "progress",
    "stage_clock",
    "undistorted_keypoints",
    "without_focal_share",
    "worker_count",
]


logger = logging.getLogger(__name__)


def progress(iterable, total: int, desc: str):
    return tqdm(iterable, total=total, desc=f"camnet {desc}", unit="it", leave=False, disable=None)


def stage_clock() -> tuple[float, float]:
    """Wall and CPU clocks at the start of a stage."""
    return time.perf_counter(), time.process_time()


def finish_stage(workdir: WorkDir, stage: str, t0: tuple[float, float], report: dict) -> dict:
    # CPU time beside wall time: on a shared machine the wall time mostly measures the load.
    report = {
        "stage": stage,
        "wall_s": round(time.perf_counter() - t0[0], 4),
        "cpu_s": round(time.process_time() - t0[1], 4),
        **report,
    }
    workdir.save_stage_report(stage, report)
    return report


def worker_count(n: int) -> int:
    """Thread count of a ``workers`` setting (0: one per CPU; the config checks >= 0)."""
    return n or os.cpu_count() or 1


def load_features(features: FeaturesOutput, store: Store) -> list[ImageFeatures | None]:
    """The stored keypoints and descriptors of each camera (None when not ``ok``)."""
    feats: list[ImageFeatures | None] = []
    for e in features.cameras:
        f = store.get_features(e.features_key) if e.status == "ok" else None
        if e.status == "ok" and f is None:
            raise InputError(
                f"features of camera {e.id!r} are missing from {store.path}: rerun "
                "the features stage (camnet calibrate resumes) or use --force"
            )
        feats.append(f)
    return feats


def undistorted_keypoints(cams, feats: list[ImageFeatures | None]):
    """``pts(i)``: camera i's keypoints undistorted with its model, computed once each."""
    cache: dict[int, np.ndarray] = {}

    def pts(i: int) -> np.ndarray:
        if i not in cache:
            c = cams.cameras[i]
            cache[i] = undistort_points(feats[i].keypoints_px, c.K, c.distortion)
        return cache[i]

    return pts


def without_focal_share(eta_sigma_rad, focal_rad) -> np.ndarray:
    """``sqrt(eta_sigma^2 - focal^2)`` (>= 0): an edge's sigma without the focal lengths'
    share (two_view/upright.py U7), which is common to a camera's edges and all but cancels
    around a cycle, for the checks and weights that treat edges as independent."""
    s = np.asarray(eta_sigma_rad, np.float64)
    f = np.asarray(focal_rad, np.float64)
    return np.sqrt(np.maximum(s**2 - f**2, 0.0))
