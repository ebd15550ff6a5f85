"""Gravity-aware prefilter of a pair's matches before two-view geometry (issue 9, item 5).

The fundamental-matrix prefilter (:mod:`pipeline.frontend.prefilter`) draws 7-8 point
samples: at an inlier ratio of 10 % one sample in 10^7 is clean, so on pairs with few
true matches among many wrong ones (a 16-view ring: 66 of 120 pairs) its 1000 samples
never find the model and a pair with enough true matches is dropped. With gravity known
the relative pose has 3 DoF (yaw and the translation direction, (U1) of
:mod:`pipeline.two_view.upright`) and three matches fix it: at 10 % one sample in 10^3
is clean. The model is also stricter (3 DoF instead of 7), so wrong matches agree with
it less often; a hypothesis counts only if its sample triangulates in front of both
cameras, and its inliers only where they do.

No refinement runs: the count is what the pair is worth, the two-view route does the
rest.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from pipeline.geometry.rotation import rot_z
from pipeline.two_view.epipolar import (
    homogeneous,
    in_front_mask,
    normalized_from_pixel,
    sampson_error_batch_px,
    sampson_error_px,
)
from pipeline.two_view.ransac import ransac, ransac_iterations
from pipeline.two_view.upright import (
    upright_3pt,
    upright_3pt_batch,
    upright_essential,
    upright_fundamentals,
)

__all__ = ["gravity_prefilter_inliers"]

logger = logging.getLogger(__name__)


def gravity_prefilter_inliers(
    pts_v: np.ndarray,
    pts_u: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    mcfg,
    *,
    gravity_sigma_rad: float = 0.0,
    seed: int = 0,
    min_inliers: int | None = None,
) -> int:
    """Inliers of the best upright 3-point hypothesis (quick RANSAC, no refinement).

    Parameters
    ----------
    pts_v, pts_u : (N, 2) float64
        Undistorted pixel coordinates of the matches.
    K_v, K_u, G_v, G_u : (3, 3)
        Camera matrices and ``R_level_from_cam`` of each camera.
    mcfg : pipeline.config.MatchingConfig
        ``prefilter_threshold_px`` (Sampson, px), ``prefilter_confidence`` and
        ``prefilter_max_iterations``.
    gravity_sigma_rad : float
        ``hypot`` of the two cameras' gravity sigmas: the threshold grows by
        ``f_px * sigma`` so that gravity error does not turn inliers into outliers.
    seed : int
        Seed of the sampler (deterministic).
    min_inliers : int, optional
        The count the caller needs. RANSAC then stops after the samples that find a clean
        one with ``prefilter_confidence`` if the pair has that many inliers,
        ``log(1 - p) / log(1 - (min_inliers / N)^3)``: a pair of 49 matches needs 27 for
        30 inliers, not 1000. The count returned may then fall short of the best model's.

    Returns
    -------
    int
        Matches within the threshold that triangulate in front of both cameras.

    Examples
    --------
    30 true matches of a level pair among 270 random ones (10 %):

    >>> from pipeline.config import MatchingConfig
    >>> from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
    >>> rng = np.random.default_rng(3)
    >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> G = level_from_cam_from_tilt_roll(0.0, 0.0)
    >>> X = rng.uniform([-3, -2, 6], [3, 2, 12], (30, 3))
    >>> R = G.T @ rot_z(0.3) @ G
    >>> px = lambda X: X[:, :2] / X[:, 2:] * 500 + [320, 240]
    >>> pv = np.vstack([px(X), rng.uniform(0, [640, 480], (270, 2))])
    >>> pu = np.vstack([px(X @ R.T + [0.5, 0, 0.1]), rng.uniform(0, [640, 480], (270, 2))])
    >>> 30 <= gravity_prefilter_inliers(pv, pu, K, K, G, G, MatchingConfig()) <= 45
    True
    """
    n = len(pts_v)
    if n < 3:
        return 0
    x_v, x_u = normalized_from_pixel(pts_v, K_v), normalized_from_pixel(pts_u, K_u)
    b_v, b_u = x_v @ G_v.T, x_u @ G_u.T
    xh_v, xh_u = homogeneous(pts_v), homogeneous(pts_u)
    Kv_inv, Ku_inv_T = np.linalg.inv(K_v), np.linalg.inv(K_u).T
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    thr = mcfg.prefilter_threshold_px + f_mean * float(gravity_sigma_rad)
    noise_rad = thr / f_mean
    A = Ku_inv_T @ G_u.T  # F = A [t]_x Rz(eta) B
    B = G_v @ Kv_inv

    def solver(idx):
        return upright_3pt(b_v[idx], b_u[idx])

    def residuals(model):
        eta, t = model
        return sampson_error_px(Ku_inv_T @ upright_essential(eta, t, G_v, G_u) @ Kv_inv, xh_v, xh_u)

    def batch_solver(samples):
        eta, t, rows = upright_3pt_batch(b_v[samples], b_u[samples])
        return list(zip(eta.tolist(), t, strict=True)), rows

    def batch_residuals(models):
        return sampson_error_batch_px(upright_fundamentals(models, A, B), xh_v, xh_u)

    def sample_in_front(model, idx):
        eta, t = model
        Rz = rot_z(eta)
        return any(in_front_mask(Rz, s, b_v[idx], b_u[idx], noise_rad).all() for s in (t, -t))

    cap = mcfg.prefilter_max_iterations
    if min_inliers is not None:
        w = min(min_inliers / n, 1.0)
        need = ransac_iterations(w, 3, mcfg.prefilter_confidence) if w < 1.0 else 0.0
        cap = int(min(cap, max(math.ceil(need), 20)))
    res = ransac(
        n,
        3,
        solver,
        residuals,
        batch_size=16,
        batch_solver=batch_solver,
        batch_residuals=batch_residuals,
        threshold=thr,
        confidence=mcfg.prefilter_confidence,
        max_iterations=cap,
        min_iterations=min(20, cap),
        rng=np.random.default_rng(seed),
        accept=sample_in_front,
    )
    if res.model is None:
        return 0
    eta, t = res.model
    mask = res.inlier_mask
    Rz = rot_z(eta)
    front = max(int((in_front_mask(Rz, s, b_v, b_u, noise_rad) & mask).sum()) for s in (t, -t))
    logger.debug("gravity prefilter: %d of %d matches (%d samples)", front, n, res.iterations)
    return front
