"""Multi-view refinement of one connected component after the SO(2) estimate.

Order (issue 9): tracks (``tracks``) -> with every rotation fixed at
``Rz(two-step yaw) G``, positions and points from the linear known-rotation problem
(``known_rotation``) -> observations behind a camera or off by more than
``max_reprojection_px`` dropped -> a few iterations of bundle adjustment with the yaws
held (``screening_iterations``; the two-step figures) -> outliers dropped -> the
gravity-constrained bundle adjustment over yaw, position, points (and gravity where
``gravity_sigma_rad > 0``) from there (``bundle``), first a few iterations at
``huber_px``, then to convergence with Huber at ``final_huber_sigmas`` robust sigmas of
the residuals -> the ground plane and the metric scale (``ground``).

The refinement never makes the result worse: it is rejected, and the two-step yaws
kept, when there are too few tracks, when the adjustment does not converge or moves a
yaw by more than ``max_yaw_change_deg``, or when its cost is not lower than the cost
with the two-step yaws held (under the same loss). A camera with fewer than
``min_camera_observations`` observations keeps its two-step yaw (held in the
adjustment) and says so.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pipeline.refine.bundle import (
    BundleGauge,
    BundleOptions,
    BundleProblem,
    BundleState,
    residuals,
    robust_cost,
    solve_bundle,
    world_from_cam,
)
from pipeline.refine.ground import GroundFit, fit_ground
from pipeline.refine.known_rotation import solve_known_rotation

__all__ = ["ComponentRefinement", "RefineOptions", "refine_component"]


@dataclass(frozen=True)
class RefineOptions:
    """Thresholds of ``refine_component`` (``pipeline.config.RefineConfig`` holds the same)."""

    min_triangulation_angle_deg: float = 1.0
    max_reprojection_px: float = 4.0
    huber_px: float = 1.0
    pixel_sigma_px: float = 1.0
    max_iterations: int = 15
    min_tracks: int = 20
    min_camera_observations: int = 20
    max_yaw_change_deg: float = 5.0
    ground_tolerance: float = 0.01
    screening_iterations: int = 5
    final_huber_sigmas: float = 1.5


@dataclass(frozen=True)
class ComponentRefinement:
    """The refinement of one component (arrays over all N cameras; NaN outside it).

    Attributes
    ----------
    accepted : bool
        False: rejected, ``reason`` says why; then ``yaw_rad`` is the two-step yaw.
    reason : str
    yaw_rad : (N,) float64
        Refined yaw (two-step where not refined), anchor at its two-step value.
    yaw_sigma_rad : (N,) float64
        From the refined covariance (NaN where not refined).
    yaw_refined : (N,) bool
        Cameras whose yaw the adjustment moved.
    position_m : (N, 3) float64
        Camera centres in the anchor's frame (module "Positions" of CONVENTIONS.md):
        ``x = y = 0`` below the anchor, ``z = 0`` the ground when it was found; metres
        when ``metric``. NaN for cameras without observations.
    metric : bool
    num_observations : (N,) int64
    num_tracks, num_points : int
    cost_two_step, cost_refined : float
        Robust reprojection cost with the two-step yaws held, and refined, px^2.
    rms_two_step_px, rms_refined_px : float
        RMS reprojection error of the kept observations.
    iterations : int
    ground : GroundFit or None
    points_m : (M, 3) float64
        The points, in the frame of ``position_m``.
    obs_camera, obs_point, obs_keypoint : (n,) int64
        Observations of ``points_m`` (keypoint index in the camera's keypoints).
    gravity_rad : (N, 2) float64
        Gravity corrections (``pipeline.refine.bundle``; 0 where gravity is exact).
    notes : tuple of str
    """

    accepted: bool
    reason: str
    yaw_rad: np.ndarray
    yaw_sigma_rad: np.ndarray
    yaw_refined: np.ndarray
    position_m: np.ndarray
    metric: bool
    num_observations: np.ndarray
    num_tracks: int
    num_points: int
    cost_two_step: float
    cost_refined: float
    rms_two_step_px: float
    rms_refined_px: float
    iterations: int
    ground: GroundFit | None
    points_m: np.ndarray
    obs_camera: np.ndarray
    obs_point: np.ndarray
    obs_keypoint: np.ndarray
    gravity_rad: np.ndarray
    notes: tuple[str, ...] = ()


def _reindex(keep, obs_cam, obs_pt, obs_kp, obs_px):
    """Keep observations ``keep``; drop points left with fewer than 2; compact indices."""
    obs_cam, obs_pt, obs_kp, obs_px = obs_cam[keep], obs_pt[keep], obs_kp[keep], obs_px[keep]
    cnt = np.bincount(obs_pt)
    ok = cnt[obs_pt] >= 2
    obs_cam, obs_pt, obs_kp, obs_px = obs_cam[ok], obs_pt[ok], obs_kp[ok], obs_px[ok]
    uniq, new = np.unique(obs_pt, return_inverse=True)
    return obs_cam, new.astype(np.int64), obs_kp, obs_px, uniq


def refine_component(
    K: np.ndarray,
    G: np.ndarray,
    gravity_sigma_rad: np.ndarray,
    height_m: np.ndarray,
    yaw_two_step_rad: np.ndarray,
    members: np.ndarray,
    anchor: int,
    obs_camera: np.ndarray,
    obs_track: np.ndarray,
    obs_keypoint: np.ndarray,
    obs_px: np.ndarray,
    options: RefineOptions = RefineOptions(),
) -> ComponentRefinement:
    """Refine the yaws of one component and place its cameras (module docstring).

    Parameters
    ----------
    K, G : (N, 3, 3)
        Camera matrices and ``R_level_from_cam`` of all cameras.
    gravity_sigma_rad, height_m : (N,)
        Gravity uncertainty (0: exact) and known height above ground (NaN: unknown).
    yaw_two_step_rad : (N,)
        The SO(2) estimate (NaN outside the component).
    members : (N,) bool
        Cameras of this component.
    anchor : int
        The component's anchor (its yaw is held).
    obs_camera, obs_track, obs_keypoint : (n,) int
        Track observations (``pipeline.refine.tracks.Tracks``).
    obs_px : (n, 2) float
        Undistorted pixel of each observation.
    options : RefineOptions
    """
    N = len(K)
    yaw0 = np.where(members, np.nan_to_num(yaw_two_step_rad), 0.0)
    nan_n = np.full(N, np.nan)
    m = members[obs_camera]
    oc, ot, ok_, opx = obs_camera[m], obs_track[m], obs_keypoint[m], obs_px[m]
    empty = np.zeros(0, np.int64)

    def reject(reason, **kw):
        base = dict(
            accepted=False,
            reason=reason,
            yaw_rad=np.where(members, yaw_two_step_rad, np.nan),
            yaw_sigma_rad=nan_n.copy(),
            yaw_refined=np.zeros(N, bool),
            position_m=np.full((N, 3), np.nan),
            metric=False,
            num_observations=np.bincount(oc, minlength=N),
            num_tracks=0,
            num_points=0,
            cost_two_step=float("nan"),
            cost_refined=float("nan"),
            rms_two_step_px=float("nan"),
            rms_refined_px=float("nan"),
            iterations=0,
            ground=None,
            points_m=np.zeros((0, 3)),
            obs_camera=empty,
            obs_point=empty,
            obs_keypoint=empty,
            gravity_rad=np.zeros((N, 2)),
        )
        base.update(kw)
        return ComponentRefinement(**base)

    # Rays and the triangulation angle of each track (rotations known).
    R = world_from_cam(yaw0, np.zeros((N, 2)), G)
    rays = np.column_stack([opx, np.ones(len(opx))])
    rays = np.einsum("nij,nj->ni", np.linalg.inv(K)[oc], rays)
    d = np.einsum("nij,nj->ni", R[oc], rays)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    if len(ot) == 0:
        return reject("no tracks")
    first = np.r_[True, ot[1:] != ot[:-1]]
    first_idx = np.maximum.accumulate(np.where(first, np.arange(len(ot)), 0))
    ang = np.arccos(np.clip(np.einsum("ni,ni->n", d, d[first_idx]), -1.0, 1.0))
    uniq_t, tinv = np.unique(ot, return_inverse=True)
    max_ang = np.zeros(len(uniq_t))
    np.maximum.at(max_ang, tinv, ang)
    good_t = max_ang >= np.radians(options.min_triangulation_angle_deg)
    keep = good_t[tinv]
    if good_t.sum() < options.min_tracks:
        return reject(
            f"{int(good_t.sum())} tracks with a triangulation angle >= "
            f"{options.min_triangulation_angle_deg} deg < refine.min_tracks = {options.min_tracks}"
        )
    oc, op, ok_, opx, _ = _reindex(keep, oc, tinv.astype(np.int64), ok_, opx)
    focal = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    for _round in range(2):
        rays = np.einsum(
            "nij,nj->ni", np.linalg.inv(K)[oc], np.column_stack([opx, np.ones(len(opx))])
        )
        sol = solve_known_rotation(
            R, rays, oc, op, int(op.max()) + 1, anchor, focal_px=focal, scale_px=2.0
        )
        keep = (sol.depth > 0) & (sol.residual_px <= options.max_reprojection_px)
        oc, op, ok_, opx, uniq = _reindex(keep, oc, op, ok_, opx)
        X = sol.points[uniq]
        if len(uniq) < options.min_tracks:
            return reject(
                f"{len(uniq)} tracks consistent with the two-step rotations < "
                f"refine.min_tracks = {options.min_tracks}"
            )
    c = sol.position
    n_obs = np.bincount(oc, minlength=N)
    few = [
        int(i)
        for i in np.flatnonzero(members)
        if n_obs[i] < options.min_camera_observations and i != anchor
    ]
    notes = []
    # Gauge: anchor yaw and position; one coordinate of the camera farthest from the anchor.
    dist = np.where(members & (n_obs > 0), np.linalg.norm(c - c[anchor], axis=1), -1.0)
    dist[anchor] = -1.0
    sc = int(np.argmax(dist))
    if dist[sc] <= 0:
        return reject("no camera with observations apart from the anchor")
    axis = int(np.argmax(np.abs(c[sc] - c[anchor])))
    problem = BundleProblem(
        K=K,
        G=G,
        gravity_sigma_rad=np.where(members, gravity_sigma_rad, 0.0),
        obs_camera=oc,
        obs_point=op,
        obs_px=opx,
    )
    bopt = BundleOptions(
        huber_px=options.huber_px,
        pixel_sigma_px=options.pixel_sigma_px,
        max_iterations=options.max_iterations,
    )
    outside = tuple(int(i) for i in np.flatnonzero(~members))
    state = BundleState(yaw0.copy(), c.copy(), np.zeros((N, 2)), X.copy())
    held = BundleGauge(anchor, sc, axis, fixed_yaw=tuple(range(N)))
    # The fixed-yaw adjustment only screens outliers and gives the two-step figures: a few
    # iterations (it converges slowly, linearly, in its Huber tail: 46 iterations for the
    # last 1.3 % of the cost on grid_5x5).
    bfix = dataclasses.replace(bopt, max_iterations=options.screening_iterations)
    r_fixed = solve_bundle(problem, state, held, bfix, compute_sigma=False)
    # Outliers under the two-step rotations, then the fixed-yaw cost on what remains.
    res = np.linalg.norm(residuals(problem, r_fixed.state), axis=1)
    keep = res <= options.max_reprojection_px
    if not np.all(keep):
        oc, op, ok_, opx, uniq = _reindex(keep, oc, op, ok_, opx)
        problem = BundleProblem(K, G, problem.gravity_sigma_rad, oc, op, opx)
        st = r_fixed.state
        state = BundleState(st.yaw_rad, st.position, st.gravity_rad, st.points[uniq])
        r_fixed = solve_bundle(problem, state, held, bfix, compute_sigma=False)
    rms_fixed = float(np.sqrt(np.mean(np.sum(residuals(problem, r_fixed.state) ** 2, 1))))
    gauge = BundleGauge(anchor, sc, axis, fixed_yaw=tuple(sorted(set(few) | set(outside))))
    k_hub = options.final_huber_sigmas
    # Before the tighter second adjustment the full one only has to place the cameras well
    # enough to measure the residuals' scale: a few iterations (with its Huber tail it
    # converges linearly: 50 iterations for the last 1 % of the cost on Herz-Jesu-P8).
    r_full = solve_bundle(
        problem, r_fixed.state, gauge, bfix if k_hub > 0 else bopt, compute_sigma=k_hub <= 0
    )
    cost_fixed = r_fixed.cost
    if k_hub > 0:
        # A tighter robust loss at the refined poses, on the residuals' own scale: the norm
        # of a 2D Gaussian residual is Rayleigh, median = sigma sqrt(2 ln 2); Huber at
        # k_hub sigma (never looser than refine.huber_px). Measured on grid_5x5,
        # Herz-Jesu-P8, fountain-P11 and squirrel36: it helps or holds on all four, while
        # dropping the observations beyond 3-6 sigma instead hurt squirrel36
        # (benchmarks/results/refine/README.md).
        res = np.linalg.norm(residuals(problem, r_full.state), axis=1)
        sigma_px = float(np.median(res)) / np.sqrt(2.0 * np.log(2.0))
        if options.huber_px > 0:
            hub = min(options.huber_px, k_hub * sigma_px)
        else:
            hub = k_hub * sigma_px
        bopt = dataclasses.replace(bopt, huber_px=hub)
        cost_fixed = robust_cost(problem, r_fixed.state, bopt)  # same loss, comparable
        r_full = solve_bundle(problem, r_full.state, gauge, bopt)
        notes.append(
            f"final adjustment with Huber at {hub:.3f} px ({k_hub:g} x the residuals' "
            f"robust sigma {sigma_px:.3f} px)"
        )
    n_obs = np.bincount(oc, minlength=N)
    rms_full = float(np.sqrt(np.mean(np.sum(residuals(problem, r_full.state) ** 2, 1))))
    common = dict(
        num_observations=n_obs,
        num_tracks=int(good_t.sum()),
        num_points=int(len(r_full.state.points)),
        cost_two_step=float(cost_fixed),
        cost_refined=float(r_full.cost),
        rms_two_step_px=rms_fixed,
        rms_refined_px=rms_full,
        iterations=int(r_full.iterations),
    )
    dyaw = np.abs(r_full.state.yaw_rad - yaw0)[members]
    if not np.all(np.isfinite(r_full.state.yaw_rad)) or not np.isfinite(r_full.cost):
        return reject("bundle adjustment diverged (non-finite cost)", **common)
    if np.max(dyaw) > np.radians(options.max_yaw_change_deg):
        return reject(
            f"bundle adjustment moved a yaw by {np.degrees(np.max(dyaw)):.2f} deg > "
            f"refine.max_yaw_change_deg = {options.max_yaw_change_deg}",
            **common,
        )
    if not r_full.cost < cost_fixed:
        return reject(
            f"refined cost {r_full.cost:.6g} px^2 not lower than with the two-step yaws "
            f"held ({cost_fixed:.6g})",
            **common,
        )
    if not r_full.converged:
        notes.append(f"bundle adjustment stopped after {r_full.iterations} iterations")
    # Positions: the anchor's frame, ground z = 0, metric from the heights.
    st = r_full.state
    pos = st.position.copy()
    pts = st.points.copy()
    seen = members & (n_obs > 0)
    seen[anchor] = True
    hm = np.where(members, height_m, np.nan)
    ground = fit_ground(pos[seen, 2], pts[:, 2], hm[seen], tolerance=options.ground_tolerance)
    origin = np.array([pos[anchor, 0], pos[anchor, 1], pos[anchor, 2]])
    scale, metric = 1.0, False
    if ground is not None:
        origin[2] = ground.z_ground
        if ground.scale is not None:
            scale, metric = ground.scale, True
        else:
            scale = 1.0 / max(pos[anchor, 2] - ground.z_ground, 1e-12)
            notes.append("no camera height known: positions in units of the anchor's height")
    else:
        notes.append("no ground plane found below the cameras: z = 0 at the anchor")
    pos = (pos - origin) * scale
    pts = (pts - origin) * scale
    pos[~seen] = np.nan
    refined = members & (n_obs > 0)
    refined[list(gauge.fixed_yaw)] = False
    refined[anchor] = False
    sig = np.where(refined, r_full.yaw_sigma_rad, np.nan)
    sig[anchor] = 0.0
    for i in few:
        notes.append(
            f"camera {i}: {int(n_obs[i])} observations < refine.min_camera_observations = "
            f"{options.min_camera_observations}; two-step yaw kept"
        )
    return ComponentRefinement(
        accepted=True,
        reason="",
        yaw_rad=np.where(members, st.yaw_rad, np.nan),
        yaw_sigma_rad=sig,
        yaw_refined=refined,
        position_m=pos,
        metric=metric,
        ground=ground,
        points_m=pts,
        obs_camera=oc,
        obs_point=op,
        obs_keypoint=ok_,
        gravity_rad=st.gravity_rad,
        notes=tuple(notes),
        **common,
    )
