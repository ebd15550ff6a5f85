"""Multi-view refinement of one connected component after the SO(2) estimate.

Order (issue 9): tracks (``tracks``) -> with every rotation fixed at
``Rz(two-step yaw) G``, positions and points from the linear known-rotation problem
(``known_rotation``) -> observations behind a camera or off by more than
``max_reprojection_px`` dropped -> a few iterations of bundle adjustment with the yaws
held (``screening_iterations``; the two-step figures) -> outliers dropped -> the full adjustment with the
given intrinsics and gravity -> one scale on the focal lengths from the images
(``estimate_focal_scale``, ``focal = "estimate"``, kept when tested significant) -> the prior
sigma of the given gravity estimated from the images (``estimate_gravity_sigma``, with
``gravity_prior = "estimate"``, the default) -> the gravity-constrained bundle adjustment
over yaw, position, points and gravity (held where its sigma is 0) from there (``bundle``)
at ``huber_px``, with its covariance
-> a final adjustment with Huber at ``final_huber_sigmas`` robust sigmas of the
residuals, kept only when it moves the yaws beyond the first solution's noise
(``final_pass_test``) -> the ground plane and the metric scale (``ground``).

Why the final pass is tested (measured, benchmarks/results/refine/README.md): the
residuals are heavier-tailed than Gaussian (grid_3x3, grid_5x5, Herz-Jesu: RMS 0.25-0.31
px per axis, 2.0-2.6x the robust sigma), so a tighter Huber should be more efficient; but
on all six measured sets (grid_3x3, grid_5x5, paper_grid_10, Herz-Jesu-P8, fountain-P11,
squirrel36) it moved the yaws by a chi-square per free yaw of only 0.16-0.64 in the first
solution's covariance, within that solution's own noise, and the truth went either way
(grid_3x3 0.0055 -> 0.014 deg RMS, worse than the two-step 0.0073, against stated yaw
sigmas of 0.007-0.021 deg; Herz-Jesu 0.0086 -> 0.0063; paper_grid_10 0.019 -> 0.013). A
change the data cannot tell from noise is not made: the first (near least-squares)
solution stays unless the test rejects it. ``final_pass_alpha`` near 1 keeps the pass
always.

Why the given gravity is refined, with a sigma from the images, and tested (real sets
in ../shared/realdata/ and rendered grids, same front end, refine stage rerun): a cameras
file that says nothing about its gravity's accuracy was taken as exact, and every tilt
error then bent the yaws. The real sets' gravity comes from their own calibrations (a
frame's -z, a ring's normal), good to 0.01-0.3 deg, not exactly. The estimated sigma is
0.22 deg on squirrel36 (COLMAP's own tilts disagree with the given ones by 0.35 deg
median) and the refined RMS went 0.240 -> 0.221 deg (max 0.545 -> 0.490; test chi2 1190
on 35 dof); fountain-P11 0.011 deg, 0.0243 -> 0.0207 (chi2 26.1 > 23.2 on 10 dof). On the
rendered grids, whose gravity is exact, the estimate is still 0.006-0.015 deg: the tilts
absorb feature-position errors, and keeping them bent grid_3x3's yaws 0.0055 -> 0.0200 deg
RMS. The test (the final pass's, against the given-gravity solution's covariance) holds
the given gravity there (chi2 4.7 on 8 dof; grid_5x5 0.8 on 24) and on Herz-Jesu-P8 (8.7
on 7: held at 0.0086 deg, where refining it would have given 0.0077). With gravity noise
rendered in (grid_5x5, 0.5 deg, stated in cameras.yaml) the estimate is 0.6 deg and the
stated-sigma solution is kept: 0.0116 deg RMS against the two-step 0.049 (the first 8
cameras of configs/object_ring_48.yaml: 0.456 deg estimated for its 0.5, refined 0.034 deg
against the two-step 1.01; all 48: 0.506 deg, 0.078 against 2.32). A fixed sigma of 0.1-1
deg gave 0.204-0.211 on squirrel36 (with the adjustment's yaw, before ``conventions_yaw``)
but would weaken a gravity that is exact. The reported yaws are those of CONVENTIONS.md
after the correction (``conventions_yaw``): reporting the adjustment's own yaw parameter
had given 0.3155 deg on that grid.

One focal-length scale for all cameras (``estimate_focal_scale``, ``refine.focal``), before
the gravity: squirrel36's images want its focal lengths x0.937 (robust cost 4441 -> 4016
px^2; the two-view stage finds the same 5-6 % on its pairs), and with it the refined RMS
went 0.221 -> 0.171 deg (max 0.490 -> 0.366): the second harmonic of its error around the
turntable, shared with COLMAP's (which holds the intrinsics fixed too), was that. On
fountain-P11 (x0.99943) and Herz-Jesu-P8 (x0.99847) the pull is the images' own systematic
error: the truth would want fountain's focal 0.1-0.15 % *longer* (0.0134 deg RMS at
x1.001), and Herz-Jesu's "significant" change (chi2 28.1 on 7 dof) made it 0.0086 ->
0.0097; a change below ``focal_min_change`` (1 %) is therefore not applied. Rendered grids
(exact intrinsics): x1.0013 and x1.0000, not kept.

The refinement never makes the result worse: it is rejected, and the two-step yaws
kept, when there are too few tracks, when the adjustment does not converge or moves a
yaw by more than ``max_yaw_change_deg``, when its cost is not lower than the cost with
the two-step yaws held (under the same loss), or, given the two-step yaws' sigmas, when
the refined yaws are not better determined than those (RMS of the stated sigmas over the
refined cameras: two estimates of the same yaws from the same matches, the one its own
covariance says is more precise is kept). A camera with fewer than
``min_camera_observations`` observations keeps its two-step yaw (held in the
adjustment) and says so.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.geometry.angles import wrap
from pipeline.geometry.rotation import rot_z
from pipeline.refine.bundle import (
    BundleGauge,
    BundleOptions,
    BundleProblem,
    BundleState,
    focal_scale_gradient,
    gravity_posterior_variance,
    residuals,
    robust_cost,
    solve_bundle,
    whitened_residuals,
    world_from_cam,
    yaw_focal_sensitivity,
)
from pipeline.refine.ground import GroundFit, fit_ground
from pipeline.refine.jackknife import TrackJackknife, track_jackknife
from pipeline.refine.known_rotation import solve_known_rotation

__all__ = [
    "ComponentRefinement",
    "FinalPassTest",
    "FocalScaleEstimate",
    "GravitySigmaEstimate",
    "RefineOptions",
    "estimate_focal_scale",
    "estimate_gravity_sigma",
    "final_pass_test",
    "focal_share_sigma",
    "jackknife_sigma",
    "refine_component",
]


@dataclass(frozen=True)
class RefineOptions:
    """Thresholds of ``refine_component`` (``pipeline.config.RefineConfig`` holds the same)."""

    min_triangulation_angle_deg: float = 1.0
    max_reprojection_px: float = 4.0
    huber_px: float = 1.0
    pixel_sigma_px: float = 1.0
    max_iterations: int = 15
    camera_step_sigmas: float = 0.01
    min_tracks: int = 20
    min_camera_observations: int = 20
    max_yaw_change_deg: float = 30.0
    ground_tolerance: float = 0.01
    screening_iterations: int = 5
    final_huber_sigmas: float = 1.5
    final_pass_alpha: float = 0.01
    gravity_prior: str = "estimate"
    gravity_vce_iterations: int = 8
    gravity_sigma_start_deg: float = 0.5
    gravity_test_alpha: float = 0.01
    focal: str = "estimate"
    focal_max_change: float = 0.2
    focal_min_change: float = 0.01
    focal_test_alpha: float = 0.01


@dataclass(frozen=True)
class FinalPassTest:
    """The test that keeps the tighter final adjustment (``final_pass_test``).

    Attributes
    ----------
    chi2 : float
        ``d^T C^-1 d`` of the yaw change ``d`` in the covariance ``C`` of the first
        solution (its free yaws).
    dof : int
        Free yaws (the rank of ``C`` used).
    bound : float
        The ``1 - alpha`` quantile of chi-square with ``dof`` degrees of freedom.
    significant : bool
        ``chi2 > bound``: the final pass is kept.
    """

    chi2: float
    dof: int
    bound: float
    significant: bool


def final_pass_test(
    d_yaw_rad: np.ndarray, covariance_rad2: np.ndarray, alpha: float
) -> FinalPassTest:
    """Is the change of the yaws by the tighter robust pass beyond the noise?

    A Hausman-type specification test (Hausman, *Specification Tests in Econometrics*,
    Econometrica 1978): under the model of the first adjustment (independent Gaussian
    pixel errors, no outliers left) its near-least-squares solution at ``huber_px`` is
    efficient and the tighter-Huber one consistent but less efficient, so the two differ
    only by noise whose covariance, ``C_tight - C_first``, is at most ``C_first`` while
    the tight pass keeps at least half the efficiency (Huber at 1.5 sigma keeps about
    95 % for Gaussian errors in 2D, by simulation). ``d^T C_first^-1 d`` beyond the chi-square quantile is then
    evidence against the model (heavy tails, outliers the first loss still weighs) and
    the robust solution is the one to keep; below it the data give no reason to trade the
    first solution's efficiency for robustness, and it stays. Taking ``C_first`` for the
    difference's covariance makes the test conservative: it keeps the final pass less
    often than a test at its exact covariance would.

    Parameters
    ----------
    d_yaw_rad : (N,) float
        Tight minus first yaws.
    covariance_rad2 : (N, N) float
        Yaw covariance of the first solution (0 rows/columns for held yaws).
    alpha : float
        Significance level.

    Examples
    --------
    >>> C = np.diag([0.0, 1e-8, 1e-8])
    >>> final_pass_test(np.array([0.0, 1e-4, 0.0]), C, 0.01).significant  # 1 sigma
    False
    >>> final_pass_test(np.array([0.0, 5e-4, 5e-4]), C, 0.01).significant  # 5 sigma each
    True
    """
    # scipy.special's inverse survival function, not scipy.stats (0.45 s to import).
    from scipy.special import chdtri

    free = np.diag(covariance_rad2) > 0
    dof = int(free.sum())
    if dof == 0:
        return FinalPassTest(0.0, 0, 0.0, False)
    d = np.asarray(d_yaw_rad, float)[free]
    C = np.asarray(covariance_rad2, float)[np.ix_(free, free)]
    t = float(d @ np.linalg.lstsq(C, d, rcond=None)[0])
    bound = float(chdtri(dof, alpha))  # the chi-square 1 - alpha quantile
    return FinalPassTest(t, dof, bound, bool(t > bound))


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
    final_pass : FinalPassTest or None
        The test of the tighter final adjustment (None: it did not run).
    gravity_sigma : GravitySigmaEstimate or None
        The gravity prior estimated from the data (``refine.gravity_prior = "estimate"``).
    gravity_refined : bool
        The kept solution has the gravity refined: under the estimated prior
        (``gravity_test`` significant), or under the stated sigmas of cameras.yaml;
        False: the given gravity held.
    gravity_test : FinalPassTest or None
        Its test against the solution with the given gravity (None: not run).
    world_from_cam : (N, 3, 3) float64 or None
        ``R_world_from_cam`` of the refined cameras in the frame of ``position_m``
        (``conventions_yaw``); None when rejected.
    focal : FocalScaleEstimate or None
        The focal-length scale estimated (``refine.focal = "estimate"``); applied to the
        refined solution when ``focal.kept``.
    jackknife : callable or None
        ``jackknife(groups)``: the delete-a-group jackknife of the kept adjustment over
        its tracks (``pipeline.refine.jackknife``; run on demand, by
        ``jackknife_sigma``). None when rejected.
    hold_variance_rad2 : float
        The held camera's two-step variance, added to every refined yaw's (0 when the
        anchor is held).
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
    final_pass: FinalPassTest | None = None
    gravity_sigma: GravitySigmaEstimate | None = None
    gravity_refined: bool = False
    gravity_test: FinalPassTest | None = None
    world_from_cam: np.ndarray | None = None
    focal: FocalScaleEstimate | None = None
    jackknife: Callable[[int], TrackJackknife] | None = None
    #: ``bundle.yaw_focal_sensitivity`` at the kept solution (``focal_share_sigma``).
    focal_sensitivity: Callable[[], np.ndarray] | None = None
    hold_variance_rad2: float = 0.0


@dataclass(frozen=True)
class FocalScaleEstimate:
    """One scale on every camera's focal lengths, from the images (``estimate_focal_scale``).

    Attributes
    ----------
    scale : float
        ``fx, fy`` times this minimise the robust reprojection cost (principal points and
        distortion as given).
    cost_given, cost : float
        That cost with the given focal lengths and at ``scale``, px^2 (the same
        observations and Levenberg-Marquardt budget).
    iterations : int
    at_bound : bool
        ``scale`` at ``1 +- focal_max_change``.
    kept : bool
        The solution at ``scale`` was kept (``test`` significant).
    test : FinalPassTest or None
    predicted : bool
        The search stopped at its first secant prediction, a change below ``settle_below``
        (``estimate_focal_scale``): ``scale`` is that prediction, ``cost`` the lower of the
        two costs evaluated.
    """

    scale: float
    cost_given: float
    cost: float
    iterations: int
    at_bound: bool
    kept: bool = False
    test: FinalPassTest | None = None
    predicted: bool = False


def _scaled_focal(K: np.ndarray, scale: float) -> np.ndarray:
    out = np.array(K, float, copy=True)
    out[:, 0, 0] *= scale
    out[:, 1, 1] *= scale
    return out


def estimate_focal_scale(
    problem: BundleProblem,
    state: BundleState,
    gauge: BundleGauge,
    options: BundleOptions,
    *,
    max_change: float,
    max_steps: int = 8,
    step: float = 0.01,
    tolerance: float = 5e-4,
    settle_below: float = 0.0,
) -> tuple[FocalScaleEstimate, BundleState]:
    """Self-calibration of one focal-length scale ``s`` (``fx, fy -> s fx, s fy``).

    The adjusted cost ``c(log s)`` (yaws, positions, gravity and points adjusted to each
    ``s``: ``options.max_iterations`` Levenberg-Marquardt iterations warm-started from the
    previous state) has the derivative ``bundle.focal_scale_gradient`` at the adjusted state
    (envelope theorem), so a secant search for its zero needs one adjustment per step; a
    step that does not lower the cost is halved. This is the adjustment with ``s`` as one
    more parameter, eliminated by a line search instead of a row of the reduced camera
    system. ``s`` stays within ``1 +- max_change``; the search stops when a step is below
    ``tolerance`` (in ``log s``), or, with ``settle_below > 0``, after the first two
    adjustments (``s = 1`` and ``1 +- step``) when the secant through their gradients has
    positive curvature and its zero is within ``settle_below`` of ``log s = 0``: a scale
    that close to 1 is not kept anyway (``refine.focal_min_change``), and the rest of the
    search cost 4 adjustments more on every set measured.

    Returns
    -------
    FocalScaleEstimate, BundleState
        The estimate and the adjusted state at ``scale``.
    """
    lo, hi = np.log1p(-max_change), np.log1p(max_change)

    def at(ls: float, st: BundleState) -> tuple[float, float, BundleState]:
        prob = dataclasses.replace(problem, K=_scaled_focal(problem.K, float(np.exp(ls))))
        r = solve_bundle(prob, st, gauge, options, compute_sigma=False)
        return float(r.cost), focal_scale_gradient(prob, r.state, options), r.state

    ls, (c0, g0, st0) = 0.0, at(0.0, state)
    c_given = c0
    prev = None  # (log s, gradient) of the step before
    steps = 0
    for _ in range(max_steps):
        steps += 1
        if prev is not None and g0 != prev[1]:
            d = -g0 * (ls - prev[0]) / (g0 - prev[1])
        else:
            d = -np.sign(g0) * step
        d = float(np.clip(d, -10 * step, 10 * step))
        new = float(np.clip(ls + d, lo, hi))
        moved = False
        while abs(new - ls) >= tolerance:
            c1, g1, st1 = at(new, st0)
            if settle_below > 0 and prev is None and ls == 0.0 and (g1 - g0) * new > 0:
                zero = -g0 * new / (g1 - g0)
                if abs(zero) < settle_below:
                    est = FocalScaleEstimate(
                        scale=float(np.exp(zero)),
                        cost_given=c_given,
                        cost=min(c0, c1),
                        iterations=steps,
                        at_bound=False,
                        predicted=True,
                    )
                    return est, st0
            if c1 < c0:
                prev = (ls, g0)
                ls, c0, g0, st0 = new, c1, g1, st1
                moved = True
                break
            new = ls + 0.5 * (new - ls)
        if not moved or abs(d) < tolerance:
            break
    est = FocalScaleEstimate(
        scale=float(np.exp(ls)),
        cost_given=c_given,
        cost=c0,
        iterations=steps,
        at_bound=bool(ls <= lo + 1e-9 or ls >= hi - 1e-9),
    )
    return est, st0


@dataclass(frozen=True)
class GravitySigmaEstimate:
    """The variance component of the gravity priors (``estimate_gravity_sigma``).

    Attributes
    ----------
    scale : float
        The estimated gravity sigma of the median camera, rad (the relative sigmas are
        normalised to median 1; with no sigma given in cameras.yaml every camera's).
    sigma_rad : (N,) float64
        The resulting prior sigma per camera (0 outside the component).
    pixel_sigma_px : float
        The pixel noise the prior was weighed against (robust sigma per axis).
    redundancy : float
        Sum of the prior observations' redundancy numbers (of ``2 x cameras``).
    num_priors : int
        Prior observations (two per camera).
    iterations : int
    converged : bool
    at_floor : bool
        The estimate went to ``GRAVITY_SIGMA_FLOOR_RAD``: the images agree with the given
        gravity to within their own noise.
    """

    scale: float
    sigma_rad: np.ndarray
    pixel_sigma_px: float
    redundancy: float
    num_priors: int
    iterations: int
    converged: bool
    at_floor: bool


#: Bounds of the estimated gravity sigma (rad): below the floor the gravity is as good as
#: exact for any pixel noise here; above the cap the images alone set the tilt.
GRAVITY_SIGMA_FLOOR_RAD = np.radians(1e-3)
GRAVITY_SIGMA_CAP_RAD = np.radians(10.0)


def robust_pixel_sigma(r: np.ndarray) -> float:
    """Per-axis sigma of 2D residuals from the median norm (Rayleigh: sigma sqrt(2 ln 2))."""
    return float(np.median(np.linalg.norm(r, axis=1))) / np.sqrt(2.0 * np.log(2.0))


def estimate_gravity_sigma(
    problem: BundleProblem,
    state: BundleState,
    gauge: BundleGauge,
    options: BundleOptions,
    relative_sigma: np.ndarray,
    *,
    start_rad: float,
    max_iterations: int,
) -> tuple[GravitySigmaEstimate, BundleState]:
    """How far to trust the given gravity: its prior sigma estimated from the images.

    Variance-component estimation (Foerstner, "Ein Verfahren zur Schaetzung von Varianz-
    und Kovarianzkomponenten", Allgemeine Vermessungs-Nachrichten 1979; Koch, *Parameter
    Estimation and Hypothesis Testing in Linear Models*, Sec. 3.6): two groups of
    observations, the pixels (noise ``sigma_p``) and the gravity priors ``0 = (a_i, b_i)
    + e`` (noise ``lambda s_i``, ``s_i`` the relative sigmas). Alternately the adjustment
    is solved at the current ``lambda`` and ``lambda^2 = sum (delta_i / s_i)^2 / r_g``,
    with ``delta`` the estimated corrections and ``r_g = sum_i (1 - k_i^2 H^-1_ii)`` the
    redundancy of the priors (``k_i = sigma_p / (lambda s_i)``, the prior weight in pixel
    units; ``bundle.gravity_posterior_variance``); ``sigma_p`` is the residuals' robust
    sigma. At the fixed point the priors' residuals are as large as their share of the
    redundancy says they should be: the given gravity is believed exactly as far as the
    images agree with it. ``lambda`` is kept within ``[GRAVITY_SIGMA_FLOOR_RAD,
    GRAVITY_SIGMA_CAP_RAD]`` (the median camera's sigma).

    Parameters
    ----------
    problem : BundleProblem
        Its ``gravity_sigma_rad`` is replaced.
    state : BundleState
        Start (yaws, positions, points; gravity corrections).
    gauge : BundleGauge
    options : BundleOptions
        Its ``max_iterations`` is the Levenberg-Marquardt budget of each round.
    relative_sigma : (N,) float
        Relative prior sigma per camera (> 0 where the gravity is estimated; normalised
        to median 1, so ``lambda`` is the median camera's sigma).
    start_rad : float
        ``lambda`` of the first round, rad.
    max_iterations : int
        Rounds.

    Returns
    -------
    GravitySigmaEstimate, BundleState
        The estimate and the adjustment's state at the last round.
    """
    rel = np.asarray(relative_sigma, float)
    on = rel > 0
    rel = rel / (float(np.median(rel[on])) if np.any(on) else 1.0)  # lambda: the median camera's
    lam = float(np.clip(start_rad, GRAVITY_SIGMA_FLOOR_RAD, GRAVITY_SIGMA_CAP_RAD))
    converged = False
    red = 0.0
    sig_p = robust_pixel_sigma(whitened_residuals(problem, state))
    rounds = 0
    for _ in range(max_iterations):
        rounds += 1
        prob = dataclasses.replace(problem, gravity_sigma_rad=np.where(on, lam * rel, 0.0))
        bo = dataclasses.replace(options, pixel_sigma_px=sig_p)
        state = solve_bundle(prob, state, gauge, bo, compute_sigma=False).state
        h = gravity_posterior_variance(prob, state, gauge, bo)
        k2 = np.where(on, (sig_p / np.where(on, lam * rel, 1.0)) ** 2, 0.0)
        free = h > 0
        red = float(np.sum((1.0 - k2[:, None] * h)[free]))
        q = float(np.sum(((state.gravity_rad / np.where(on, rel, 1.0)[:, None]) ** 2)[free]))
        sig_p = robust_pixel_sigma(whitened_residuals(prob, state))
        if red <= 0 or not np.isfinite(q):
            break
        new = float(np.clip(np.sqrt(q / red), GRAVITY_SIGMA_FLOOR_RAD, GRAVITY_SIGMA_CAP_RAD))
        done = abs(np.log(new / lam)) < 0.02
        lam = new
        if done:
            converged = True
            break
    est = GravitySigmaEstimate(
        scale=lam,
        sigma_rad=np.where(on, lam * rel, 0.0),
        pixel_sigma_px=sig_p,
        redundancy=red,
        num_priors=int(2 * np.count_nonzero(on)),
        iterations=rounds,
        converged=converged,
        at_floor=lam <= GRAVITY_SIGMA_FLOOR_RAD * (1 + 1e-9),
    )
    return est, state


def conventions_yaw(
    yaw_rad: np.ndarray,
    gravity_rad: np.ndarray,
    G: np.ndarray,
    anchor: int,
    anchor_yaw_rad: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The yaws of CONVENTIONS.md ("Poses") of the adjusted rotations, anchor kept.

    The adjustment writes ``R = Rz(yaw) Rx(a) Ry(b) G``; once the gravity is corrected
    (``a, b != 0``) its ``yaw`` is no longer the azimuth of the optical axis, which is what
    a yaw is (``R = Rz(theta) G'`` with ``G'`` the level frame of the corrected gravity,
    whose x axis is the optical axis projected on the horizontal): a correction ``a``
    about the level forward axis turns the axis of a camera pitched by ``p`` by about
    ``a tan p`` in azimuth (0.35 deg for 0.5 deg at 35 deg down). ``theta = atan2(R[1, 2],
    R[0, 2])``; the world is then turned about z by ``Q`` so that the anchor keeps
    ``anchor_yaw_rad`` (its heading is the x axis of the positions). Without corrections
    ``theta = yaw`` and ``Q = I``.

    Returns
    -------
    theta : (N,) float
        Continuous with ``yaw_rad`` (no wrap jumps).
    Q : (3, 3) float
        The turn of the world (apply to positions and points).
    R : (N, 3, 3) float
        ``Q R_world_from_cam``.

    Examples
    --------
    >>> from pipeline.geometry.gravity import level_from_cam_from_down
    >>> G = level_from_cam_from_down(np.array([0.0, np.cos(0.6), np.sin(0.6)]))[None]
    >>> th, Q, R = conventions_yaw(np.array([0.2]), np.zeros((1, 2)), G, 0, 0.2)
    >>> round(float(th[0]), 12), bool(np.allclose(Q, np.eye(3)))
    (0.2, True)
    """
    R = world_from_cam(yaw_rad, gravity_rad, G)
    az = np.arctan2(R[:, 1, 2], R[:, 0, 2])
    phi = float(wrap(az[anchor] - anchor_yaw_rad))
    Q = rot_z(-phi)
    theta = yaw_rad + wrap(az - phi - yaw_rad)
    return theta, Q, np.einsum("ij,njk->nik", Q, R)


def _reindex(keep, obs_cam, obs_pt, obs_kp, obs_px, obs_sig):
    """Keep observations ``keep``; drop points left with fewer than 2; compact indices.

    ``obs_sig`` (sigma factors) may be None.
    """
    sig = np.ones(len(obs_cam)) if obs_sig is None else obs_sig
    obs_cam, obs_pt, obs_kp, obs_px = obs_cam[keep], obs_pt[keep], obs_kp[keep], obs_px[keep]
    sig = sig[keep]
    cnt = np.bincount(obs_pt)
    ok = cnt[obs_pt] >= 2
    obs_cam, obs_pt, obs_kp, obs_px = obs_cam[ok], obs_pt[ok], obs_kp[ok], obs_px[ok]
    sig = None if obs_sig is None else sig[ok]
    uniq, new = np.unique(obs_pt, return_inverse=True)
    return obs_cam, new.astype(np.int64), obs_kp, obs_px, sig, uniq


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
    yaw_two_step_sigma_rad: np.ndarray | None = None,
    obs_sigma: np.ndarray | None = None,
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
    yaw_two_step_sigma_rad : (N,) float, optional
        Stated sigma of the two-step yaws (anchored, as the refined ones). Given, the
        refinement is kept only when its yaws are better determined (module docstring).
    obs_sigma : (n,) float, optional
        Relative pixel noise of each observation (e.g. its keypoint's size to a power,
        ``pipeline.stages.refine``). Divided by its median over the component's
        observations, it whitens the adjustment's residuals (``bundle``, "Per-observation
        noise"): Huber, cost, covariance and the gravity prior in pixels of the median
        observation; the reprojection RMS figures stay in true pixels. None, or a factor
        that is not finite and positive for every observation of the component: equal
        weights (with a note).
    """
    N = len(K)
    yaw0 = np.where(members, np.nan_to_num(yaw_two_step_rad), 0.0)
    nan_n = np.full(N, np.nan)
    m = members[obs_camera]
    oc, ot, ok_, opx = obs_camera[m], obs_track[m], obs_keypoint[m], obs_px[m]
    empty = np.zeros(0, np.int64)
    osg = None
    weigh_notes = []
    if obs_sigma is not None:
        osg = np.asarray(obs_sigma, np.float64)[m]
        if osg.size and np.all(np.isfinite(osg) & (osg > 0)):
            osg = osg / np.median(osg)
            lo, hi = np.percentile(osg, [5, 95])
            weigh_notes.append(
                f"observations weighted by their sigma factors (median 1, 5-95 % {lo:.2f}-"
                f"{hi:.2f}): Huber, cost and covariance in px at the median observation"
            )
        else:
            weigh_notes.append("observation sigmas unknown or not positive: equal weights")
            osg = None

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
    oc, op, ok_, opx, osg, _ = _reindex(keep, oc, tinv.astype(np.int64), ok_, opx, osg)
    focal = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    # The camera held in the adjustment: the anchor, unless it has no observations (then
    # the yaws are relative to the best-observed camera, whose two-step yaw ties them to
    # the anchor, and its two-step sigma is added to theirs).
    hold = anchor
    for _round in range(2):
        if not np.any(oc == hold):
            hold = int(np.argmax(np.bincount(oc, minlength=N)))
        rays = np.einsum(
            "nij,nj->ni", np.linalg.inv(K)[oc], np.column_stack([opx, np.ones(len(opx))])
        )
        sol = solve_known_rotation(
            R, rays, oc, op, int(op.max()) + 1, hold, focal_px=focal, scale_px=2.0
        )
        keep = (sol.depth > 0) & (sol.residual_px <= options.max_reprojection_px)
        oc, op, ok_, opx, osg, uniq = _reindex(keep, oc, op, ok_, opx, osg)
        X = sol.points[uniq]
        if len(uniq) < options.min_tracks:
            return reject(
                f"{len(uniq)} tracks consistent with the two-step rotations < "
                f"refine.min_tracks = {options.min_tracks}"
            )
    c = sol.position
    n_obs = np.bincount(oc, minlength=N)
    if n_obs[hold] == 0:
        return reject("no observations left at the camera held in the adjustment")
    hold_var = 0.0
    notes = weigh_notes
    if hold != anchor:
        ts = (
            np.full(N, np.nan)
            if yaw_two_step_sigma_rad is None
            else np.asarray(yaw_two_step_sigma_rad, float)
        )
        hold_var = float(ts[hold] ** 2) if np.isfinite(ts[hold]) else 0.0
        notes.append(
            f"the anchor has no observations: yaws adjusted relative to camera {hold} at its "
            f"two-step yaw, and its two-step sigma {np.degrees(np.sqrt(hold_var)):.3g} deg "
            "added to theirs"
        )
    few = [
        int(i)
        for i in np.flatnonzero(members)
        if n_obs[i] < options.min_camera_observations and i not in (anchor, hold)
    ]
    # Gauge: the held camera's yaw and position; one coordinate of the camera farthest
    # from it.
    dist = np.where(members & (n_obs > 0), np.linalg.norm(c - c[hold], axis=1), -1.0)
    dist[hold] = -1.0
    sc = int(np.argmax(dist))
    if dist[sc] <= 0:
        return reject("no camera with observations apart from the anchor")
    axis = int(np.argmax(np.abs(c[sc] - c[hold])))
    problem = BundleProblem(
        K=K,
        G=G,
        gravity_sigma_rad=np.where(members, gravity_sigma_rad, 0.0),
        obs_camera=oc,
        obs_point=op,
        obs_px=opx,
        obs_sigma=osg,
    )
    bopt = BundleOptions(
        huber_px=options.huber_px,
        pixel_sigma_px=options.pixel_sigma_px,
        max_iterations=options.max_iterations,
        camera_step_sigmas=options.camera_step_sigmas,
    )
    outside = tuple(int(i) for i in np.flatnonzero(~members))
    state = BundleState(yaw0.copy(), c.copy(), np.zeros((N, 2)), X.copy())
    held = BundleGauge(hold, sc, axis, fixed_yaw=tuple(range(N)))
    # The fixed-yaw adjustment only screens outliers and gives the two-step figures: a few
    # iterations (it converges slowly, linearly, in its Huber tail: 46 iterations for the
    # last 1.3 % of the cost on grid_5x5).
    bfix = dataclasses.replace(bopt, max_iterations=options.screening_iterations)
    r_fixed = solve_bundle(problem, state, held, bfix, compute_sigma=False)
    # Outliers under the two-step rotations, then the fixed-yaw cost on what remains. In
    # true px: the same observations are kept whatever the observation sigmas.
    res = np.linalg.norm(residuals(problem, r_fixed.state), axis=1)
    keep = res <= options.max_reprojection_px
    if not np.all(keep):
        oc, op, ok_, opx, osg, uniq = _reindex(keep, oc, op, ok_, opx, osg)
        problem = BundleProblem(K, G, problem.gravity_sigma_rad, oc, op, opx, osg)
        st = r_fixed.state
        state = BundleState(st.yaw_rad, st.position, st.gravity_rad, st.points[uniq])
        r_fixed = solve_bundle(problem, state, held, bfix, compute_sigma=False)
    rms_fixed = float(np.sqrt(np.mean(np.sum(residuals(problem, r_fixed.state) ** 2, 1))))
    gauge = BundleGauge(hold, sc, axis, fixed_yaw=tuple(sorted(set(few) | set(outside))))
    # The full adjustment at huber_px, to convergence (or max_iterations), with its
    # covariance: the solution the final pass has to improve on, and the scale of the test.
    r_full = solve_bundle(problem, r_fixed.state, gauge, bopt)
    f_est = None
    if options.focal == "estimate":
        # One scale on every focal length, from the images; kept only when it moves the
        # yaws beyond the noise of the given intrinsics' solution (module docstring).
        f_est, f_state = estimate_focal_scale(
            problem,
            r_full.state,
            gauge,
            dataclasses.replace(bopt, max_iterations=options.screening_iterations),
            max_change=options.focal_max_change,
            settle_below=0.5 * np.log1p(options.focal_min_change),
        )
        f_test = final_pass_test(
            f_state.yaw_rad - r_full.state.yaw_rad,
            r_full.yaw_covariance_rad2,
            options.focal_test_alpha,
        )
        big = abs(f_est.scale - 1.0) >= options.focal_min_change
        # A scale at the search's bound is no minimum of the cost but a direction it falls
        # along (object_ring_48 with 0.01-contrast SIFT: x 1.2, yaws 0.06 -> 2.4 deg RMS).
        f_est = dataclasses.replace(
            f_est, kept=f_test.significant and big and not f_est.at_bound, test=f_test
        )
        notes.append(
            f"focal lengths x {f_est.scale:.5g} from the images ({f_est.iterations} steps"
            f"{', the first secant prediction' if f_est.predicted else ''}, "
            f"robust cost {f_est.cost_given:.6g} -> {f_est.cost:.6g} px^2) "
            f"{'kept' if f_est.kept else 'not kept'}: it moved the yaws by chi2 = "
            f"{f_test.chi2:.3g} on {f_test.dof} dof in the covariance with the given "
            f"intrinsics, {'>' if f_test.significant else '<='} the "
            f"{1 - options.focal_test_alpha:g} quantile {f_test.bound:.3g}"
            + (
                ""
                if big
                else f"; a change below refine.focal_min_change = {options.focal_min_change:g}"
            )
            + (
                f"; at the bound 1 +- refine.focal_max_change = {options.focal_max_change:g}"
                ", no minimum: not kept"
                if f_est.at_bound
                else ""
            )
        )
        if f_est.kept:
            problem = dataclasses.replace(problem, K=_scaled_focal(problem.K, f_est.scale))
            r_full = solve_bundle(problem, f_state, gauge, bopt)
    start = r_full.state
    g_est = None
    g_kept = False
    g_test = None
    if options.gravity_prior == "estimate":
        # The given gravity is a measurement too: its sigma from the images (VCE).
        given = np.where(members, gravity_sigma_rad, 0.0)
        stated = bool(np.any(given > 0))
        rel = given if stated else (members & (n_obs > 0)).astype(float)
        g_est, start = estimate_gravity_sigma(
            problem,
            start,
            gauge,
            dataclasses.replace(bopt, max_iterations=options.screening_iterations),
            rel,
            start_rad=float(np.median(given[given > 0]))
            if stated
            else np.radians(options.gravity_sigma_start_deg),
            max_iterations=options.gravity_vce_iterations,
        )
        what = f"{np.degrees(g_est.scale):.3g} deg" + (
            f" for the median camera, x {g_est.scale / np.median(given[given > 0]):.3g} "
            "the stated sigmas"
            if stated
            else ""
        )
        notes.append(
            f"gravity prior sigma estimated from the images: {what} (variance components, "
            f"{g_est.iterations} rounds{'' if g_est.converged else ', not converged'}; "
            f"redundancy {g_est.redundancy:.1f} of {g_est.num_priors} priors; pixel sigma "
            f"{g_est.pixel_sigma_px:.3f} px)"
            + ("; the images agree with the given gravity" if g_est.at_floor else "")
        )
    if g_est is not None and not g_est.at_floor:
        p_est = dataclasses.replace(problem, gravity_sigma_rad=g_est.sigma_rad)
        b_est = dataclasses.replace(bopt, pixel_sigma_px=g_est.pixel_sigma_px)
        # Kept only when it moves the yaws beyond the given-gravity solution's noise (the
        # final pass's test): on rendered images, whose gravity is exact, the tilts absorb
        # feature-position errors and bend the yaws (module docstring). The yaws tested are
        # the estimate's last round (converged in lambda); only a kept one is solved on.
        g_test = final_pass_test(
            start.yaw_rad - r_full.state.yaw_rad,
            r_full.yaw_covariance_rad2,
            options.gravity_test_alpha,
        )
        g_kept = g_test.significant
        notes.append(
            f"gravity refined with that prior {'kept' if g_kept else 'not kept'}: it moved "
            f"the yaws by chi2 = {g_test.chi2:.3g} on {g_test.dof} dof in the covariance "
            f"with the given gravity, {'>' if g_kept else '<='} the "
            f"{1 - options.gravity_test_alpha:g} quantile {g_test.bound:.3g}"
        )
        if g_kept:
            problem, bopt = p_est, b_est
            r_full = solve_bundle(problem, start, gauge, bopt)
    cost_fixed = r_fixed.cost
    k_hub = options.final_huber_sigmas
    sigma_px = float("nan")
    test = None
    if k_hub > 0:
        # A tighter robust loss at the refined poses, on the residuals' own scale: the norm
        # of a 2D Gaussian residual is Rayleigh, median = sigma sqrt(2 ln 2); Huber at
        # k_hub sigma (never looser than refine.huber_px).
        res = np.linalg.norm(whitened_residuals(problem, r_full.state), axis=1)
        sigma_px = float(np.median(res)) / np.sqrt(2.0 * np.log(2.0))
        hub = k_hub * sigma_px
        if options.huber_px > 0:
            hub = min(options.huber_px, hub)
    if k_hub > 0 and (options.huber_px <= 0 or hub < options.huber_px):
        bt = dataclasses.replace(bopt, huber_px=hub)
        r_tight = solve_bundle(problem, r_full.state, gauge, bt)
        test = final_pass_test(
            r_tight.state.yaw_rad - r_full.state.yaw_rad,
            r_full.yaw_covariance_rad2,
            options.final_pass_alpha,
        )
        what = (
            f"final adjustment with Huber at {hub:.3f} px ({k_hub:g} x the residuals' "
            f"robust sigma {sigma_px:.3f} px) {{}}: it moved the yaws by "
            f"chi2 = {test.chi2:.3g} on {test.dof} dof in the covariance at huber_px, "
            f"{{}} the {1 - options.final_pass_alpha:g} quantile {test.bound:.3g}"
        )
        if test.significant:
            r_full = r_tight
            bopt = bt
            cost_fixed = robust_cost(problem, r_fixed.state, bopt)  # same loss, comparable
            notes.append(what.format("kept", ">"))
        else:
            notes.append(
                what.format("not kept", "<=")
                + f" (no evidence against the huber_px = {options.huber_px:g} px solution)"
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
    if not np.all(np.isfinite(r_full.state.yaw_rad)) or not np.isfinite(r_full.cost):
        return reject("bundle adjustment diverged (non-finite cost)", **common)
    yaw_c, Q, R_out = conventions_yaw(
        r_full.state.yaw_rad, r_full.state.gravity_rad, G, hold, yaw0[hold]
    )
    dyaw = np.abs(yaw_c - yaw0)[members]
    if not np.all(np.isfinite(yaw_c)):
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
    refined = members & (n_obs > 0)
    refined[list(gauge.fixed_yaw)] = False
    refined[anchor] = False
    refined[hold] = False
    yaw_sigma = np.sqrt(r_full.yaw_sigma_rad**2 + hold_var)
    if yaw_two_step_sigma_rad is not None and np.any(refined):
        # Two estimates of the same yaws from the same matches: keep the one its own
        # covariance says is better determined (mean variance over the refined cameras).
        v_ts = float(np.mean(np.asarray(yaw_two_step_sigma_rad, float)[refined] ** 2))
        v_ref = float(np.mean(yaw_sigma[refined] ** 2))
        if np.isfinite(v_ts) and not v_ref < v_ts:
            return reject(
                f"refined yaws not better determined than the two-step ones: RMS sigma "
                f"{np.degrees(np.sqrt(v_ref)):.4g} deg >= {np.degrees(np.sqrt(v_ts)):.4g} deg",
                **common,
            )
        notes.append(
            f"RMS yaw sigma {np.degrees(np.sqrt(v_ref)):.4g} deg refined, "
            + (
                f"{np.degrees(np.sqrt(v_ts)):.4g} deg two-step"
                if np.isfinite(v_ts)
                else "none before for some cameras (registered by the refinement)"
            )
        )
    if not r_full.converged:
        notes.append(f"bundle adjustment stopped after {r_full.iterations} iterations")
    # Positions: the anchor's frame (the held camera's), ground z = 0, metric from heights.
    st = r_full.state
    pos = st.position @ Q.T  # the world turned with the yaws (conventions_yaw)
    pts = st.points @ Q.T
    seen = members & (n_obs > 0)
    seen[hold] = True
    hm = np.where(members, height_m, np.nan)
    ground = fit_ground(pos[seen, 2], pts[:, 2], hm[seen], tolerance=options.ground_tolerance)
    origin = np.array([pos[hold, 0], pos[hold, 1], pos[hold, 2]])
    scale, metric = 1.0, False
    if ground is not None:
        origin[2] = ground.z_ground
        if ground.scale is not None:
            scale, metric = ground.scale, True
        else:
            scale = 1.0 / max(pos[hold, 2] - ground.z_ground, 1e-12)
            notes.append("no camera height known: positions in units of the anchor's height")
    else:
        notes.append("no ground plane found below the cameras: z = 0 at the anchor")
    pos = (pos - origin) * scale
    pts = (pts - origin) * scale
    pos[~seen] = np.nan
    sig = np.where(refined, yaw_sigma, np.nan)
    sig[anchor] = 0.0
    for i in few:
        notes.append(
            f"camera {i}: {int(n_obs[i])} observations < refine.min_camera_observations = "
            f"{options.min_camera_observations}; two-step yaw kept"
        )
    return ComponentRefinement(
        accepted=True,
        reason="",
        yaw_rad=np.where(members, yaw_c, np.nan),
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
        world_from_cam=R_out,
        focal=f_est,
        jackknife=functools.partial(track_jackknife, problem, r_full.state, gauge, bopt),
        focal_sensitivity=functools.partial(
            yaw_focal_sensitivity, problem, r_full.state, gauge, bopt
        ),
        hold_variance_rad2=hold_var,
        notes=tuple(notes),
        final_pass=test,
        gravity_sigma=g_est,
        gravity_refined=bool(np.any(problem.gravity_sigma_rad[members] > 0)),
        gravity_test=g_test,
        **common,
    )


def focal_share_sigma(
    r: ComponentRefinement, focal_sigma_rel: np.ndarray
) -> tuple[ComponentRefinement, np.ndarray | None]:
    """The refinement with the focal lengths' share added to its yaw variances.

    The adjustment holds each camera's focal length at its given value, so neither its
    covariance nor the jackknife sees a focal error, which turns the yaws of near-affine
    views (two_view/upright.py eq. U7, per pair) and is common to all of a camera's
    observations. With ``D = bundle.yaw_focal_sensitivity`` at the kept solution, camera
    c's yaw gets ``sum_i D[c, i]^2 focal_sigma_rel_i^2`` more variance (anchored, as its
    sigma). Returns the refinement and that share (None: not added: rejected, nothing
    refined).
    """
    if not r.accepted or r.focal_sensitivity is None or not np.any(r.yaw_refined):
        return r, None
    D = r.focal_sensitivity()
    share = (D**2) @ np.asarray(focal_sigma_rel, np.float64) ** 2
    share = np.where(r.yaw_refined, share, 0.0)
    sig = r.yaw_sigma_rad.copy()
    m = r.yaw_refined
    sig[m] = np.sqrt(sig[m] ** 2 + share[m])
    return dataclasses.replace(r, yaw_sigma_rad=sig), share


def jackknife_sigma(
    r: ComponentRefinement, groups: int, iterations: int, workers: int = 1
) -> tuple[ComponentRefinement, float | None]:
    """The refinement with its yaw sigmas raised to what the track jackknife says.

    ``f = sum var_J / sum var_model`` over the refined cameras (``TrackJackknife.factor``;
    ``var_model`` the adjustment's, without the held camera's two-step variance;
    ``iterations`` per delete-a-group adjustment). Each refined camera's variance becomes
    ``max(max(f, 1) var_model_i, var_J_i) + hold_variance_rad2``: the model covariance's
    shape (which cameras are weaker, along the ring or the chain) at the larger of the two
    overall sizes, and no less than the camera's own jackknife variance (a camera the
    tracks move more than the others; its ``G - 1`` degrees of freedom make it noisy, so
    it only raises). On the low-texture 48-view ring (configs/object_ring_lowtex_48.yaml,
    4 gravity variants, 8 groups) this took the refined cameras' z = anchored error /
    sigma from an RMS of 1.42-1.85 (12 of 185 cameras beyond 3 sigma) to 0.77-1.25 (one,
    at 3.0); on configs/grid_5x5.yaml, whose model holds, f = 1.01. ``f`` is returned (None: not run, rejected or
    nothing refined); the yaws are unchanged. ``workers``: threads (``track_jackknife``).
    """
    if groups < 2 or not r.accepted or r.jackknife is None or not np.any(r.yaw_refined):
        return r, None
    var = np.where(r.yaw_refined, r.yaw_sigma_rad**2 - r.hold_variance_rad2, 0.0)
    jk = r.jackknife(groups, iterations=iterations, workers=workers)
    f = jk.factor(var, r.yaw_refined)
    if not np.isfinite(f):
        return r, None
    sig = r.yaw_sigma_rad.copy()
    m = r.yaw_refined
    sig[m] = np.sqrt(np.maximum(max(f, 1.0) * var[m], jk.variance_rad2[m]) + r.hold_variance_rad2)
    return dataclasses.replace(r, yaw_sigma_rad=sig), f
