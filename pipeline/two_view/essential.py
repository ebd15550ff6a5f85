"""Essential matrices from matched keypoints: RANSAC, eight-point and five-point routes.

Routes 1 and 2 of stage 3 (issue 5). Route 1 is the relative pose the paper names
(Sec. 4, eq. 8: "the so-called eight points algorithm [14]"): the normalised
eight-point algorithm inside RANSAC (vectorised, a batch of samples at a time),
hypotheses scored on the Sampson error, each new best one projected onto the
essential manifold and locally optimised on the Sampson error of its inliers, the
winner refitted on its inliers and decomposed by cheirality (then refined in
:mod:`pipeline.two_view.route`). Route 2 is OpenCV's five-point solver inside USAC/MAGSAC
with ``cv2.recoverPose``.

References
----------
.. [1] D. Borra, E. Lovisari, R. Carli, F. Fagnani, S. Zampieri, "Autonomous
   calibration algorithms for planar networks of cameras" (text read:
   ``../shared/paper.txt``), Sec. 4, eq. (8) and its ref. [14].
.. [14] Y. Ma, S. Soatto, J. Kosecka, S. Sastry, *An Invitation to 3-D Vision*,
   Springer 2003, Sec. 5.2 (eight-point algorithm, projection onto the essential space).
.. [H] R. Hartley, "In defense of the eight-point algorithm", IEEE TPAMI 19(6), 1997
   (the normalisation: centroid to the origin, mean distance sqrt(2)).
.. [HZ] R. Hartley, A. Zisserman, *Multiple View Geometry*, 2nd ed., 2004,
   eq. (11.9) (Sampson error) and Sec. 9.6.2 (the four poses of an essential matrix).
.. [FB] M. Fischler, R. Bolles, "Random sample consensus", CACM 24(6), 1981 (the
   iteration count ``log(1 - p) / log(1 - w^s)``); P. Torr, A. Zisserman, "MLESAC",
   CVIU 78, 2000 (the truncated quadratic MSAC score used here).
.. [N] D. Nister, "An efficient solution to the five-point relative pose problem",
   IEEE TPAMI 26(6), 2004 (OpenCV's five-point solver).

Notation
--------
=====================  ==========================================================
paper / references     code
=====================  ==========================================================
``R_vu`` (eq. 8)        ``R_u_from_v``: ``p_u = R_vu p_v + t_vu`` (CONVENTIONS.md)
``E = [t]_x R``         ``E_u_from_v``: ``x_u^T E x_v = 0`` on normalised coordinates
``F = K_u^-T E K_v^-1`` the same constraint on pixels
=====================  ==========================================================
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from pipeline.two_view.epipolar import (
    PURE_ROTATION_TOL_RAD,
    eight_point,
    eight_point_batch,
    essential_from_pose,
    homogeneous,
    in_front_mask,
    normalized_from_pixel,
    pose_from_essential,
    project_to_essential,
    pure_rotation_fit,
    sampson_error_batch_px,
    sampson_error_px,
)
from pipeline.two_view.ransac import RansacResult, ransac
from pipeline.two_view.refine import refine_pose

__all__ = [
    "estimate_essential_eight_point",
    "estimate_essential_five_point",
]


logger = logging.getLogger(__name__)


def _no_essential_matrix(x_v, x_u, mask, tol_rad: float) -> bool:
    """True when the inliers ``mask`` fit one rotation within ``tol_rad`` (no E)."""
    if mask.sum() < 5:
        return False  # too few to decide: the inlier count fails the pair anyway
    worst = pure_rotation_fit(x_v[mask], x_u[mask])[1]
    if worst < tol_rad:
        logger.debug("%d inliers fit a pure rotation to %.1e rad: no E", mask.sum(), worst)
        return True
    return False


def _check_points(pts_v_px: np.ndarray, pts_u_px: np.ndarray) -> None:
    if pts_v_px.ndim != 2 or pts_v_px.shape[1] != 2 or pts_v_px.shape != pts_u_px.shape:
        raise ValueError(
            f"points must be two (N, 2) arrays of equal shape, got {pts_v_px.shape} "
            f"and {pts_u_px.shape}"
        )


def _distinct_samples(rng: np.random.Generator, n: int, s: int, b: int) -> np.ndarray:
    """``b`` uniform samples of ``s`` distinct indices out of ``n``, shape (b, s).

    Rejection: draw with replacement, redraw the rows holding a repeat (uniform over
    the ordered s-tuples of distinct indices). O(b s) instead of the O(b n) of
    sorting random keys; for ``n < 2 s`` (many repeats) the keys are used.
    """
    if n < 2 * s:
        return np.argpartition(rng.random((b, n)), s - 1, axis=1)[:, :s]
    S = rng.integers(0, n, size=(b, s))
    while True:
        srt = np.sort(S, axis=1)
        dup = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
        if dup.size == 0:
            return S
        S[dup] = rng.integers(0, n, size=(dup.size, s))


def estimate_essential_eight_point(
    pts_v_px: np.ndarray,
    pts_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    *,
    threshold_px: float,
    confidence: float,
    max_iterations: int,
    min_iterations: int,
    rng: np.random.Generator,
    score: str = "rank2",
    batch_size: int = 128,
    preview_points: int = 64,
    preview_z: float = 3.0,
    refit_rounds: int = 3,
    lo_max_iterations: int = 10,
    lo_tolerance: float = 1e-10,
    track_local: bool = True,
    lo_rounds: int = 2,
) -> tuple[np.ndarray | None, np.ndarray | None, RansacResult]:
    """Route 1: normalised eight-point inside RANSAC (paper eq. 8, [14], [H]).

    Step 1: RANSAC over 8-point samples (:func:`eight_point_batch`, ``batch_size``
    at a time), each hypothesis scored on the pixel Sampson error ([HZ] eq. 11.9,
    MSAC) before it is projected onto the essential space (``score="rank2"``, as
    issue 5 words the route; ``"essential"`` scores the projection), with the
    adaptive stopping rule of [FB] capped at ``max_iterations`` and a bail-out test
    on ``preview_points`` points (see :func:`ransac`). Each hypothesis that beats the
    best hypothesis so far is locally optimised (LO-RANSAC): projected, its pose
    taken by cheirality and refined on the Sampson error of its inliers
    (:func:`pipeline.two_view.refine.refine_pose`, at most ``lo_max_iterations`` LM steps),
    inliers re-selected, ``lo_rounds`` times. The RANSAC result is the best
    *optimised* model (``track_local``); its inlier ratio drives the stopping rule.
    Step 2: the winner refitted by least-squares eight-point on its inliers,
    re-selected, up to ``refit_rounds`` times while the MSAC score improves (rarely,
    on plane-dominated pairs: see below). Step 3: the pose by cheirality; inliers
    must triangulate in front of both cameras. The full nonlinear refinement of
    ``(R, t)`` on the Sampson error of all inliers ([HZ] Algorithm 11.4 steps (iv)
    and (v)) follows in :mod:`pipeline.two_view.route`.

    Why two tracks: on scenes dominated by one plane (the rendered ground: 25-95 % of
    a pair's inliers) a sample with 7 or 8 points on the plane gives a rank-2 matrix
    of the family ``[e']_x H`` compatible with the plane's homography H ([HZ]
    Sec. 13.3; O. Chum, T. Werner, J. Matas, "Two-view geometry estimation
    unaffected by a dominant plane", CVPR 2005): it fits every point of the plane,
    so it outscores every valid essential matrix, and its projection fits little.
    Kept as the result (as before) it failed or gave a wrong pose on most rendered
    pairs (15 of 26 failed on a 3 x 3 grid); as a seed of the local optimisation
    it is harmless, because the optimised model competes on its own score.

    Deviation: the local optimisation is nonlinear, not the least-squares
    eight-point refit of Chum et al.'s LO-RANSAC: with most inliers on one plane the
    linear system over the inliers has three small singular values and its solution
    is poor (on a rendered pair with 581 inliers, 83 % on the ground, the refit of
    a 283-inlier hypothesis kept 283 or fewer), so the stopping rule never saw the
    true inlier ratio and RANSAC ran to its cap of 2000 samples; refined on the
    Sampson error the same hypothesis gathered all 581 (then 128 samples, one batch).

    Parameters
    ----------
    pts_v_px, pts_u_px : (N, 2)
        Undistorted pixel coordinates of the matches, row i of both one match.
    K_v, K_u : (3, 3)
    threshold_px : float
        Inlier threshold on the pixel Sampson error.
    confidence, max_iterations, min_iterations, rng
        The stopping rule and the sampler of :func:`ransac`.
    score : {"essential", "rank2"}
        Which form of each hypothesis is scored (see the Deviation).
    batch_size, preview_points, preview_z
        Samples solved together; bail-out subset size (0: none; also none when
        ``N < 2 preview_points``) and bound.
    refit_rounds : int
        Least-squares eight-point refits of step 2.
    lo_rounds, lo_max_iterations, lo_tolerance
        Rounds (refine, re-select) of the local optimisation, Levenberg-Marquardt
        iterations and relative cost decrease of each.
    track_local : bool
        Two tracks in :func:`ransac` (see above); False keeps the best hypothesis
        itself when it outscores its optimised model (the earlier behaviour).

    Returns
    -------
    R_u_from_v : (3, 3) or None
    t_u_from_v : (3,) unit, or None
    result : RansacResult
        Its model is the final (projected) E, its inlier mask is evaluated on it
        (Sampson threshold and cheirality), ``score`` is the MSAC score of the
        RANSAC winner.
    """
    _check_points(pts_v_px, pts_u_px)
    if score not in ("essential", "rank2"):
        raise ValueError(f"score must be 'essential' or 'rank2', got {score!r}")
    n = pts_v_px.shape[0]
    if n < 8:
        return None, None, RansacResult(None, np.zeros(n, dtype=bool), 0, math.inf)
    x_v = normalized_from_pixel(pts_v_px, K_v)
    x_u = normalized_from_pixel(pts_u_px, K_u)
    xh_v, xh_u = homogeneous(pts_v_px), homogeneous(pts_u_px)
    Kv_inv, Ku_inv_T = np.linalg.inv(K_v), np.linalg.inv(K_u).T
    thr2 = threshold_px * threshold_px
    essential = score == "essential"

    def residuals(E):
        return sampson_error_px(Ku_inv_T @ E @ Kv_inv, xh_v, xh_u)

    def batch_residuals(Es):
        return sampson_error_batch_px(np.matmul(np.matmul(Ku_inv_T, Es), Kv_inv), xh_v, xh_u)

    preview = None
    if preview_points > 0 and n >= 2 * preview_points:
        sub = rng.choice(n, size=preview_points, replace=False)
        xh_v_sub, xh_u_sub = xh_v[sub], xh_u[sub]

        def preview(Es):
            F = np.matmul(np.matmul(Ku_inv_T, Es), Kv_inv)
            return sampson_error_batch_px(F, xh_v_sub, xh_u_sub)

    def msac(E):
        r2 = np.square(residuals(E))
        return float(np.minimum(r2, thr2).sum()), r2 < thr2

    def refit(E):
        """Least-squares eight-point refits on the inliers while the score improves."""
        best, best_mask = msac(E)
        for _ in range(refit_rounds):
            if best_mask.sum() <= 8:
                break
            E_fit = eight_point(x_v[best_mask], x_u[best_mask], essential=True)
            if E_fit is None:
                break
            cand, cand_mask = msac(E_fit)
            if cand >= best:
                break
            E, best, best_mask = E_fit, cand, cand_mask
        return E, best_mask


    def local_optimize(E, mask):
        """The hypothesis's pose refined on the Sampson error of its inliers."""
        E = project_to_essential(E)
        for k in range(lo_rounds):
            if k > 0:
                mask = np.square(residuals(E)) < thr2
            if mask.sum() < 8:
                return None
            R, t, _ = pose_from_essential(E, x_v[mask], x_u[mask])
            ref = refine_pose(
                R,
                t,
                xh_v[mask],
                xh_u[mask],
                K_v,
                K_u,
                max_iterations=lo_max_iterations,
                tolerance=lo_tolerance,
            )
            E = essential_from_pose(ref.R_u_from_v, ref.t_u_from_v)
        return E / np.linalg.norm(E)

    res = ransac(
        n,
        8,
        None,  # batch_solver solves every sample
        residuals,
        threshold=threshold_px,
        confidence=confidence,
        max_iterations=max_iterations,
        min_iterations=min_iterations,
        rng=rng,
        local_optimize=local_optimize,
        batch_size=batch_size,
        batch_solver=lambda samples: eight_point_batch(x_v, x_u, samples, essential=essential),
        batch_residuals=batch_residuals,
        sampler=lambda b: _distinct_samples(rng, n, 8, b),
        preview_residuals=preview,
        preview_z=preview_z,
        track_local=track_local,
    )
    fail = RansacResult(None, np.zeros(n, dtype=bool), res.iterations, res.score)
    if res.model is None:
        return None, None, fail
    # Step 2: the winner on the essential space, refitted on its inliers.
    E = project_to_essential(res.model)
    E, mask = refit(E / np.linalg.norm(E))
    if mask.sum() < 8:
        return None, None, fail
    # Step 3: the pose; inliers must also triangulate in front of both cameras.
    R, t, _ = pose_from_essential(E, x_v[mask], x_u[mask])
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    mask = mask & in_front_mask(R, t, x_v, x_u, threshold_px / f_mean)
    return R, t, RansacResult(E, mask, res.iterations, res.score)


# --- route 2: five-point (OpenCV, USAC/MAGSAC) -----------------------------------------


def estimate_essential_five_point(
    pts_v_px: np.ndarray,
    pts_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    *,
    threshold_px: float,
    confidence: float,
    max_iterations: int,
    pure_rotation_tol_rad: float = PURE_ROTATION_TOL_RAD,
) -> tuple[np.ndarray | None, np.ndarray | None, RansacResult]:
    """Route 2: ``cv2.findEssentialMat`` with ``cv2.USAC_MAGSAC`` and ``cv2.recoverPose``.

    OpenCV takes one camera matrix; u's pixels are re-expressed in v's camera,
    ``p_u' = K_v K_u^-1 p_u`` (exact: the same rays), and ``K_v`` serves both views.

    Deviation: the points are not handed over in normalised coordinates with an
    identity K, the usual advice for two different cameras: MAGSAC's sigma-consensus
    works on pixel-scale residuals, and with normalised coordinates (threshold
    ``threshold_px / f``) its median eta error on the benchmark pairs was 0.17 deg
    against 0.03 deg in pixels (measured with 40 pairs of ``benchmarks.two_view``).

    Deviation: plain ``cv2.RANSAC`` is not used: in OpenCV 5.1 it raises a
    ``solvePoly`` assertion on about a fifth of calls and has no final refinement
    (issue 5, Known traps); USAC/MAGSAC has neither problem.

    Matches that fit a pure rotation exactly (all of OpenCV's inliers within
    ``pure_rotation_tol_rad``, :func:`pure_rotation_fit`) fix no essential matrix:
    None, as the eight-point route returns for them. Without this check two
    identical images gave, over 100 draws of 30 points, no E (67), an E of
    singular values (1e18, 1e18, 1) decomposed to the twisted pose, 180 deg off,
    with no inlier in front (21), or the identity (12): three outcomes, two of them
    wrong, none of them saying why. Limitation: with wrong matches among exact
    pure-rotation ones, OpenCV's inliers take in the odd wrong match that a free t
    puts on its epipolar line, the check stays out and the route returns the
    rotation (right, in 38 of 40 draws) with a t fitted to those matches.

    Returns
    -------
    R_u_from_v, t_u_from_v, result
        As :func:`estimate_essential_eight_point`; ``result.iterations`` is -1
        (OpenCV does not report it) and ``result.score`` the inlier count.
    """
    _check_points(pts_v_px, pts_u_px)
    n = pts_v_px.shape[0]
    empty = RansacResult(None, np.zeros(n, dtype=bool), -1, 0.0)
    if n < 5:
        return None, None, empty
    x_v = np.ascontiguousarray(pts_v_px, dtype=np.float64)
    xh_u = homogeneous(pts_u_px) @ (K_v @ np.linalg.inv(K_u)).T
    x_u = np.ascontiguousarray(xh_u[:, :2] / xh_u[:, 2:3])
    try:
        E, mask = cv2.findEssentialMat(
            x_v,
            x_u,
            K_v,
            method=cv2.USAC_MAGSAC,
            prob=confidence,
            threshold=threshold_px,
            maxIters=max_iterations,
        )
    except cv2.error as exc:  # a degenerate sample set is an expected failure
        logger.debug("findEssentialMat failed: %s", exc)
        return None, None, empty
    if E is None or E.shape[0] < 3 or mask is None:
        return None, None, empty
    E = E[:3]
    mask = mask.ravel().astype(np.uint8)
    x_v_n = normalized_from_pixel(pts_v_px, K_v)
    x_u_n = normalized_from_pixel(pts_u_px, K_u)
    if _no_essential_matrix(x_v_n, x_u_n, mask > 0, pure_rotation_tol_rad):
        return None, None, empty
    # recoverPose ignores, in its cheirality vote, points farther than distanceThresh
    # baselines (default 50): with a short baseline that is nearly all of them and it
    # picks the pose of E at random (the +-pi flip of issue 5's Known traps). All
    # points vote here; those without parallax have a random depth sign but cancel.
    _, R, t, _, _ = cv2.recoverPose(E, x_v, x_u, K_v, distanceThresh=1e12, mask=mask.copy())
    t = t.ravel() / np.linalg.norm(t)
    # recoverPose's own mask drops every match it cannot triangulate in front, also
    # those without parallax (far points, a near-zero baseline): keep those.
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    inliers = (mask > 0) & in_front_mask(R, t, x_v_n, x_u_n, threshold_px / f_mean)
    return R, t, RansacResult(E, inliers, -1, float(inliers.sum()))
