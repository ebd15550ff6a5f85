"""The prefilter of a matched pair, keyed in the store: shared by two stages.

The matching stage's pair expansion (``pipeline.stages.matching``) asks which pairs
overlap, the two-view stage which pairs to hand to the two-view route; both read and
write the same row (``prefilter_key``), so a pair's prefilter runs once per run.
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.config import MatchingConfig
from pipeline.frontend.gravity_prefilter import gravity_prefilter_inliers
from pipeline.frontend.prefilter import prefilter_inliers
from pipeline.frontend.store import settings_key

__all__ = [
    "lens_key_fields",
    "prefilter_key",
    "prefilter_row",
    "prefilter_task",
]


def lens_key_fields(cam_v, cam_u) -> dict:
    """The two cameras' intrinsics and distortion, as parts of a pair's store key."""
    return dict(
        K_v=cam_v.K, K_u=cam_u.K, dist_v=list(cam_v.distortion), dist_u=list(cam_u.distortion)
    )


def prefilter_key(match_key: str, cam_v, cam_u, mcfg, min_inliers: int) -> str:
    """Store key of a pair's prefilter row: its matches, both cameras, the prefilter settings."""
    return settings_key(
        "prefilter",
        matches=match_key,
        **lens_key_fields(cam_v, cam_u),
        threshold_px=mcfg.prefilter_threshold_px,
        confidence=mcfg.prefilter_confidence,
        max_iterations=mcfg.prefilter_max_iterations,
        **_gravity_key(cam_v, cam_u, mcfg, min_inliers),
    )


def _use_gravity_prefilter(cam_v, cam_u, mcfg) -> bool:
    sigma = float(np.hypot(cam_v.gravity_sigma_rad, cam_u.gravity_sigma_rad))
    return mcfg.prefilter_model == "gravity" and sigma <= np.radians(
        mcfg.prefilter_gravity_max_sigma_deg
    )


def _gravity_key(cam_v, cam_u, mcfg, min_inliers: int) -> dict:
    # The fundamental-matrix prefilter keeps its old key (stores stay valid).
    if not _use_gravity_prefilter(cam_v, cam_u, mcfg):
        return {}
    return dict(
        model="gravity",
        min_inliers=min_inliers,
        G_v=cam_v.R_level_from_cam,
        G_u=cam_u.R_level_from_cam,
        sigma_v=cam_v.gravity_sigma_rad,
        sigma_u=cam_u.gravity_sigma_rad,
    )


def _prefilter(pv, pu, cv, cu, mcfg, min_inliers: int) -> tuple[int, str]:
    """Inliers of the pair's prefilter and the name of its model."""
    if not _use_gravity_prefilter(cv, cu, mcfg):
        return prefilter_inliers(pv, pu, mcfg), "fundamental-matrix"
    sigma = float(np.hypot(cv.gravity_sigma_rad, cu.gravity_sigma_rad))
    n = gravity_prefilter_inliers(
        pv,
        pu,
        cv.K,
        cu.K,
        cv.R_level_from_cam,
        cu.R_level_from_cam,
        mcfg,
        gravity_sigma_rad=sigma,
        min_inliers=min_inliers,
    )
    return n, "upright 3-point"


def prefilter_row(
    pv: np.ndarray, pu: np.ndarray, cv, cu, mcfg: MatchingConfig, min_inliers: int
) -> dict:
    """The stored prefilter result of one pair: its inliers and the model that counted them."""
    n, model = _prefilter(pv, pu, cv, cu, mcfg, min_inliers)
    return {"inliers": n, "model": model}


def prefilter_task(pv: np.ndarray, pu: np.ndarray, cv, cu, mcfg: MatchingConfig, min_inliers: int):
    """:func:`prefilter_row` of one pair and its seconds (an executor task)."""
    ts = time.perf_counter()
    row = prefilter_row(pv, pu, cv, cu, mcfg, min_inliers)
    return row, time.perf_counter() - ts
