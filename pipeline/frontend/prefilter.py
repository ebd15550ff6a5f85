"""Cheap geometric prefilter of a pair's matches before two-view geometry (OpenCV fundamental
matrix RANSAC).
"""

from __future__ import annotations

import logging

import numpy as np

__all__ = [
    "prefilter_inliers",
]


logger = logging.getLogger(__name__)


def prefilter_inliers(pts_v: np.ndarray, pts_u: np.ndarray, mcfg) -> int:
    """Inliers of a fundamental matrix (OpenCV USAC/MAGSAC, seeded) on undistorted pixels.

    A cheap upper bound on what the two-view routes can find: F has more freedom than
    the calibrated (and gravity-aware) models, so a pair short of inliers here is short
    there too, and is not worth the full RANSAC of the gravity-aware route. If OpenCV
    fails on the input, every match counts (the pair is not filtered out).
    """
    import cv2

    if len(pts_v) < 8:
        return 0
    cv2.setRNGSeed(0)
    try:
        _, mask = cv2.findFundamentalMat(
            pts_v,
            pts_u,
            cv2.USAC_MAGSAC,
            mcfg.prefilter_threshold_px,
            mcfg.prefilter_confidence,
            mcfg.prefilter_max_iterations,
        )
    except cv2.error as exc:
        # OpenCV 5.1's USAC asserts on some degenerate inputs (issue 5, "Known traps"):
        # the prefilter cannot decide, so it lets the pair through to the two-view stage.
        logger.debug("prefilter: OpenCV failed (%s); pair passed on", str(exc).splitlines()[-1])
        return len(pts_v)
    return 0 if mask is None else int(mask.sum())
