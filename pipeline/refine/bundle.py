"""Gravity-constrained bundle adjustment: yaw, position and points (4 parameters a camera).

Model (CONVENTIONS.md "Poses"): camera ``i`` has ``R_world_from_cam = Rz(yaw_i) Rx(a_i)
Ry(b_i) G_i`` with ``G_i`` its given gravity alignment (``R_level_from_cam``) and
``(a_i, b_i)`` a small correction of gravity about the level frame's x and y axes, which
is estimated only for cameras whose ``gravity_sigma_rad > 0`` and then carries the prior
residual ``(a, b) * pixel_sigma_px / gravity_sigma_rad`` (the prior in pixel units, so
that the prior and the reprojection residuals share one scale). A point ``X_j`` seen by
camera ``i`` projects to ``p = R_i^T (X_j - c_i)``, ``u = fx p_x / p_z + cx``,
``v = fy p_y / p_z + cy`` (OpenCV pixels, on undistorted keypoints); the residual is
``(u, v) - observed``, pixels.

Per-observation noise (``BundleProblem.obs_sigma``): observation ``o`` may carry a sigma
factor ``s_o`` (its pixel noise relative to the others', e.g. from its keypoint's scale,
``pipeline.refine.network``). The solver then works on the whitened residuals ``r_o /
s_o`` (``whitened_residuals``; ``jacobian`` is theirs): the Huber threshold, the cost,
the gravity prior's ``pixel_sigma_px`` and the covariance's residual variance are all in
whitened units, pixels of an observation with ``s_o = 1``. ``residuals`` stays in true
pixels. Without it every ``s_o`` is 1 and the two coincide.

Keypoint scale as that sigma (``refine.observation_sigma = "scale"``: ``s_o = (size_o /
median size)^p``, ``size`` the OpenCV ``KeyPoint.size``), measured on the same front-end
output (features, matches, two-view, estimate from the store; the refine stage alone
rerun: ``camnet calibrate DATA --out OUT --set refine.observation_sigma=scale --set
refine.observation_sigma_power=P`` after a first calibrate into OUT, and ``python -m
benchmarks.refine_sigma OUT ...``; benchmarks/results/refine/observation_sigma.md has the
commands and all tables): the residuals do grow with the size, as a floor plus a
proportional part (robust sigma per size decile at the uniform solution: grid_5x5 0.10 px
at size 1.9 px, 0.32 at 10.4; fountain-P11 0.066 -> 0.29; Herz-Jesu 0.072 -> 0.40;
squirrel36 a floor of 0.30 px up to size 7, 0.56 at 17.9; fitted as ``sigma^2 = a^2 + (b
size)^2``, the slope ``b`` is 0.023-0.025 on every set, the floor ``a`` 0.04-0.28 px).
Offset-aligned yaw RMS / max (deg), the refine stage's CPU seconds and the refined
solution's reprojection RMS (true px), on main 686cd41 (focal self-calibration, camera
registration; one run each):

    set          uniform          scale, p = 0.5   scale, p = 1     CPU s          RMS px
    grid_5x5     0.0067 / 0.0171  0.0048 / 0.0121  0.0041 / 0.0084  8.0 10.6 10.5  .40 .42 .48
    grid_3x3     0.0055 / 0.0109  0.0042 / 0.0072  0.0040 / 0.0053  3.5 3.1 2.6    .35 .38 .43
    fountain-P11 0.0207 / 0.0352  0.0219 / 0.0367  0.0223 / 0.0375  11.8 10.6 9.5  .34 .34 .35
    Herz-Jesu-P8 0.0086 / 0.0130  0.0072 / 0.0094  0.0078 / 0.0124  5.2 4.7 6.5    .44 .43 .44
    squirrel36   0.1712 / 0.3664  0.1742 / 0.3755  0.1741 / 0.3723  11.8 13.2 12.9 .68 .69 .70

(On the earlier base f5a53ef, without the focal scale, the same pattern: fountain 0.0211 ->
0.0222 / 0.0226, squirrel36 0.2100 -> 0.2189 / 0.2251, the others as above.)

No rule is better or equal on every set. The default is ``"scale"`` with ``p = 0.5``: the
noise model (residual sigma growing with the size, the same slope on every set) holds
everywhere, so the weighted solution is the efficient one; the weights win clearly where
the pixel noise is the error (the rendered grids, whose truth is exact;
the synthetic test in tests/pipeline/refine/test_bundle.py, noise proportional to a known
scale: 0.016 against 0.037 deg) and lose on fountain-P11 and squirrel36, whose errors are
systematic (fountain's 0.021 deg is 5 of its stated 0.0045 deg sigmas). Every change is
within the uniform solution's own noise (diagonal chi2 of the yaw change 1.0-15.9 on 7-35
free yaws; earlier base). With the gravity held (``gravity_prior = "given"``) squirrel36
gains too (0.2402 -> 0.2243 at p = 1) and fountain still loses (0.0244 -> 0.0260); a
floor (``s = max(size, median)``, ``hypot(size, median)``) or a floor and slope fitted to
the uniform solution's residuals each lose on fountain and squirrel36 as well (earlier
base). ``p = 0.5``: of the two, better or equal on all three real sets. Those losses are
where the error is not the pixels' (fountain-P11's and squirrel36's errors correlate 0.986
and 0.975 with COLMAP's, camnet bench real), and within noise; the gains on the grids
(-28 %, -24 %) and Herz-Jesu-P8 (-16 %) are where it is.

Gauge (5 degrees of freedom: translation 3, rotation about z 1, scale 1; tilt is fixed by
gravity): the anchor's yaw and position are held at their starting values, and one
coordinate (``BundleGauge.scale_axis``) of one other camera (``scale_camera``) is held
too, which fixes the scale. The yaws of the other cameras are then yaws relative to the
anchor's, as the two-step estimate's are.

Solver: a Levenberg-Marquardt of its own that eliminates the points exactly (Schur
complement over the 3 x 3 point blocks: the sparse reduced camera system of
``pipeline.refine.schur``, 4 parameters a camera, 6 where gravity is refined), on the
analytic Jacobian (``jacobian``, checked against central differences in the tests); the
robust loss is Huber on each observation's 2-pixel residual norm (iteratively reweighted
inside LM). Chosen over ``scipy.optimize.least_squares`` by measurement (``camnet bench
refine``, benchmarks/results/refine/): on a synthetic 5 x 5 grid (28 598 observations,
0.5 px noise, 2 % outliers, the same start, gauge, Huber loss and analytic sparse
Jacobian) this solver took 12.9 s CPU to a yaw RMS of 0.0050 deg, scipy's ``trf`` with
``tr_solver="lsmr"`` 27.3 s for 200 evaluations (its cap) to 0.0063 deg, and with its
default tolerances stopped after 30 evaluations at 0.16 deg (2.5 s): the exact point
elimination gives exact steps where LSMR's inner iterations are inexact, and the same
factorisation gives the camera covariance (``yaw_sigma_rad``). pyceres is not installed
here and was not measured.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from pipeline.geometry.rotation import rot_z_many
from pipeline.refine.bundle_kernels import accumulate_normal_equations, robust_reprojection_cost
from pipeline.refine.schur import ReducedCameraSystem

__all__ = [
    "BundleGauge",
    "BundleOptions",
    "BundleProblem",
    "BundleResult",
    "BundleState",
    "focal_scale_gradient",
    "gravity_posterior_variance",
    "inverse_3x3",
    "jacobian",
    "residuals",
    "robust_cost",
    "scatter_add",
    "solve_bundle",
    "whitened_residuals",
    "world_from_cam",
    "yaw_focal_sensitivity",
]

logger = logging.getLogger(__name__)

#: Parameters per camera in the full vector: yaw, c_x, c_y, c_z, gravity a, gravity b.
CAM_PARAMS = 6


def scatter_add(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """``out[index[k]] += values[k]`` for (n, ...) values, by ``np.bincount`` per entry.

    Much faster than ``numpy.add.at`` for many small blocks.

    >>> scatter_add(np.array([0, 2, 0]), np.array([[1.0], [2.0], [3.0]]), 3).tolist()
    [[4.0], [0.0], [2.0]]
    """
    values = np.asarray(values, float)
    tail = values.shape[1:]
    flat = values.reshape(len(values), -1)
    if flat.shape[1] > 3:
        # One sparse product (the transposed one-hot matrix, CSC): 0.8 ms against 4.9 for
        # 36 bincounts of 30 000 camera blocks (the normal equations' 6 x 6 per camera).
        n = len(flat)
        onehot = sp.csr_array(
            (np.ones(n), np.asarray(index, np.int64), np.arange(n + 1)), shape=(n, size)
        )
        return np.asarray(onehot.T @ flat).reshape((size, *tail))
    out = np.empty((size, flat.shape[1]))
    for k in range(flat.shape[1]):
        out[:, k] = np.bincount(index, weights=flat[:, k], minlength=size)
    return out.reshape((size, *tail))


def inverse_3x3(A: np.ndarray) -> np.ndarray:
    """Inverses of a stack of 3 x 3 matrices, (m, 3, 3): the adjugate over the determinant.

    4-5x faster than ``np.linalg.inv`` on 10 000 point blocks; where a determinant is 0
    or not finite, ``np.linalg.inv`` decides (and raises for a singular block).

    >>> inverse_3x3(np.array([np.diag([2.0, 4.0, 8.0])]))[0].diagonal().tolist()
    [0.5, 0.25, 0.125]
    """
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 0], A[:, 1, 1], A[:, 1, 2]
    g, h, i = A[:, 2, 0], A[:, 2, 1], A[:, 2, 2]
    co = np.stack(
        [
            np.stack([e * i - f * h, c * h - b * i, b * f - c * e], -1),
            np.stack([f * g - d * i, a * i - c * g, c * d - a * f], -1),
            np.stack([d * h - e * g, b * g - a * h, a * e - b * d], -1),
        ],
        1,
    )
    det = a * co[:, 0, 0] + b * co[:, 1, 0] + c * co[:, 2, 0]
    if not np.all(np.isfinite(det) & (det != 0)):
        return np.linalg.inv(A)
    return co / det[:, None, None]


@dataclass(frozen=True)
class BundleProblem:
    """What is observed: intrinsics, gravity, and pixel observations of points.

    Attributes
    ----------
    K : (N, 3, 3) float64
        Camera matrices (the undistorted pinhole model).
    G : (N, 3, 3) float64
        ``R_level_from_cam`` of each camera (given gravity).
    gravity_sigma_rad : (N,) float64
        Gravity uncertainty per camera; 0 keeps the gravity fixed.
    obs_camera, obs_point : (n,) int64
        Camera and point of each observation.
    obs_px : (n, 2) float64
        Observed undistorted pixel ``(u, v)``.
    obs_sigma : (n,) float64 or None
        Sigma factor of each observation (> 0): its residual is whitened to ``r / s_o``
        (module docstring, "Per-observation noise"). None: 1 for all.
    """

    K: np.ndarray
    G: np.ndarray
    gravity_sigma_rad: np.ndarray
    obs_camera: np.ndarray
    obs_point: np.ndarray
    obs_px: np.ndarray
    obs_sigma: np.ndarray | None = None

    def __post_init__(self):
        if self.obs_sigma is not None:
            s = np.asarray(self.obs_sigma, dtype=np.float64)
            if s.shape != (len(self.obs_camera),):
                raise ValueError(
                    f"obs_sigma must have shape ({len(self.obs_camera)},), got {s.shape}"
                )
            if not np.all(np.isfinite(s) & (s > 0)):
                raise ValueError("obs_sigma must be finite and > 0 for every observation")
            object.__setattr__(self, "obs_sigma", s)

    @property
    def num_cameras(self) -> int:
        return int(len(self.K))


@dataclass(frozen=True)
class BundleState:
    """Parameters of the bundle adjustment.

    Attributes
    ----------
    yaw_rad : (N,) float64
    position : (N, 3) float64
        Camera centres ``c_i`` (world, gauge units).
    gravity_rad : (N, 2) float64
        Gravity corrections ``(a, b)`` (rotations about level x and y).
    points : (M, 3) float64
        World points.
    """

    yaw_rad: np.ndarray
    position: np.ndarray
    gravity_rad: np.ndarray
    points: np.ndarray


@dataclass(frozen=True)
class BundleGauge:
    """Which parameters are held fixed (module docstring, "Gauge").

    Attributes
    ----------
    anchor : int
        Camera whose yaw and position are fixed.
    scale_camera : int
        Camera one of whose position coordinates is fixed (the scale); -1: none (only
        for tests of a fixed-scale problem).
    scale_axis : int
        0, 1 or 2: which coordinate of ``scale_camera``.
    fixed_yaw : tuple of int
        Further cameras whose yaw is held (too few observations to refine it).
    """

    anchor: int
    scale_camera: int
    scale_axis: int
    fixed_yaw: tuple[int, ...] = ()


@dataclass(frozen=True)
class BundleOptions:
    """Options of ``solve_bundle``.

    Attributes
    ----------
    huber_px : float
        Huber threshold on an observation's residual norm, pixels (<= 0: plain squares).
    pixel_sigma_px : float
        Pixel noise assumed by the gravity prior, pixels.
    max_iterations : int
    tolerance : float
        Stop when the relative cost decrease and the relative step are below this.
    cost_tolerance : float
        Stop when the relative cost decrease alone is below this.
    camera_step_sigmas : float
        Stop when an undamped step (``lam <= 1e-2``) moved the cameras' parameters by less
        than this in their own covariance: ``dc^T S dc / s^2 < camera_step_sigmas^2``,
        ``S`` the reduced camera system (points marginalised), ``s^2`` the robust cost
        per degree of freedom. 0: off.
    """

    huber_px: float = 1.0
    pixel_sigma_px: float = 1.0
    max_iterations: int = 50
    tolerance: float = 1e-10
    cost_tolerance: float = 1e-8
    camera_step_sigmas: float = 0.0


@dataclass(frozen=True)
class BundleResult:
    """What ``solve_bundle`` returns.

    Attributes
    ----------
    state : BundleState
    initial_cost, cost : float
        Robust cost ``sum rho(|r_o / s_o|^2) / 2`` (+ the prior) at the start and the end,
        px^2 (whitened: module docstring).
    iterations : int
    converged : bool
    yaw_sigma_rad : (N,) float64
        Standard deviation of each yaw from the Gauss-Newton covariance at the solution
        (points marginalised, gauge fixed: 0 for the anchor and held yaws), scaled by the
        residual variance per degree of freedom.
    message : str
    yaw_covariance_rad2 : (N, N) float64
        The full yaw block of that covariance (positions, gravity and points
        marginalised; rows and columns of the anchor and held yaws 0); zeros when not
        computed. ``yaw_sigma_rad`` is the square root of its diagonal.
    """

    state: BundleState
    initial_cost: float
    cost: float
    iterations: int
    converged: bool
    yaw_sigma_rad: np.ndarray
    message: str
    yaw_covariance_rad2: np.ndarray | None = None


def _rx(t):
    c, s = np.cos(t), np.sin(t)
    z, o = np.zeros_like(t), np.ones_like(t)
    return np.stack(
        [np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2
    )


def _ry(t):
    c, s = np.cos(t), np.sin(t)
    z, o = np.zeros_like(t), np.ones_like(t)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


def world_from_cam(yaw_rad: np.ndarray, gravity_rad: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``R_world_from_cam = Rz(yaw) Rx(a) Ry(b) G`` per camera, (N, 3, 3).

    Examples
    --------
    >>> G = np.array([[[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]])  # level, looking along +x
    >>> R = world_from_cam(np.array([np.pi / 2]), np.zeros((1, 2)), G)
    >>> np.round(R[0] @ [0, 0, 1], 12).tolist()  # the optical axis then looks along +y
    [0.0, 1.0, 0.0]
    """
    return rot_z_many(yaw_rad) @ _rx(gravity_rad[:, 0]) @ _ry(gravity_rad[:, 1]) @ G


def _project(problem: BundleProblem, state: BundleState):
    """Optical-frame point ``p = R_cam_from_world (X - c)`` per observation, and ``d = X - c``."""
    ci, pj = problem.obs_camera, problem.obs_point
    R = world_from_cam(state.yaw_rad, state.gravity_rad, problem.G)  # (N, 3, 3), per camera
    d = state.points[pj] - state.position[ci]
    p = np.einsum("nji,nj->ni", R[ci], d)
    return p, d, R


def residuals(problem: BundleProblem, state: BundleState) -> np.ndarray:
    """Reprojection residuals ``projected - observed``, (n, 2) px."""
    p, _, _ = _project(problem, state)
    K = problem.K[problem.obs_camera]
    u = K[:, 0, 0] * p[:, 0] / p[:, 2] + K[:, 0, 2]
    v = K[:, 1, 1] * p[:, 1] / p[:, 2] + K[:, 1, 2]
    return np.stack([u, v], -1) - problem.obs_px


def whitened_residuals(problem: BundleProblem, state: BundleState) -> np.ndarray:
    """``residuals / obs_sigma``, (n, 2): what the solver minimises (module docstring)."""
    r = residuals(problem, state)
    return r if problem.obs_sigma is None else r / problem.obs_sigma[:, None]


def jacobian(
    problem: BundleProblem, state: BundleState, *, with_gravity: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobian blocks of ``whitened_residuals`` (``_linearize``)."""
    _, J_cam, J_point = _linearize(problem, state, with_gravity)
    return J_cam, J_point


def _linearize(
    problem: BundleProblem, state: BundleState, with_gravity: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``whitened_residuals`` and the analytic Jacobian blocks of ``whitened_residuals`` (of ``residuals`` without sigmas).

    With ``M = R_cam_from_world``, ``p = M (X - c)`` and ``Rz^T`` commuting with the
    generator of z rotations, ``dp/dyaw = M (d_y, -d_x, 0)`` (``d = X - c``); the
    gravity corrections enter between ``Rz`` and ``G`` (module docstring).

    Returns
    -------
    r : (n, 2) float64
        ``whitened_residuals`` (from the same projection).
    J_cam : (n, 2, 6) float64, or (n, 2, 4) without ``with_gravity``
        Derivatives by the observing camera's ``(yaw, c_x, c_y, c_z, a, b)``.
    J_point : (n, 2, 3) float64
        Derivatives by the observed point's ``(X, Y, Z)``.
    """
    ci = problem.obs_camera
    # Per camera first, then gathered per observation: Q = Rz Rx, R = Q Ry G.
    Q = rot_z_many(state.yaw_rad) @ _rx(state.gravity_rad[:, 0])
    # R_cam_from_world per observation, (n, 3, 3).
    M = np.swapaxes(Q @ _ry(state.gravity_rad[:, 1]) @ problem.G, 1, 2)[ci]
    d = state.points[problem.obs_point] - state.position[ci]
    p = _matvec(M, d)
    iz = 1.0 / p[:, 2]
    f = np.stack([problem.K[:, 0, 0], problem.K[:, 1, 1]], -1)[ci]  # (n, 2)
    # d r / d X = Jp M with Jp the pinhole derivative: row k is f_k / z (M_k - p_k / z M_2).
    A = (f * iz[:, None])[:, :, None] * (
        M[:, :2] - (p[:, :2] * iz[:, None])[:, :, None] * M[:, None, 2]
    )
    J_cam = np.empty((len(ci), 2, CAM_PARAMS if with_gravity else 4))
    J_cam[:, :, 0] = A[:, :, 0] * d[:, 1, None] - A[:, :, 1] * d[:, 0, None]
    J_cam[:, :, 1:4] = -A
    if with_gravity:
        # p = G^T Ry^T Rx^T Rz^T d: d/da of Rx^T is -[e_x]x, of Ry^T -[e_y]x, so with
        # m = Q^T d, dp/da = M Q (m x e_x) = M (d x Q e_x) (a rotation keeps cross
        # products, Q m = d), and dp/db = M Q Ry (l x e_y) = M (d x Q e_y) (l = Ry^T m,
        # Ry e_y = e_y); as A = Jp M, Jp M v = A v.
        Qo = Q[ci]
        J_cam[:, :, 4] = _matvec(A, np.cross(d, Qo[:, :, 0]))
        J_cam[:, :, 5] = _matvec(A, np.cross(d, Qo[:, :, 1]))
    c = np.stack([problem.K[:, 0, 2], problem.K[:, 1, 2]], -1)[ci]
    r = f * p[:, :2] * iz[:, None] + c - problem.obs_px
    if problem.obs_sigma is not None:
        inv = (1.0 / problem.obs_sigma)[:, None, None]
        J_cam *= inv
        A *= inv
        r = r * inv[:, :, 0]
    return r, J_cam, A


def _matvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``A_n x_n`` for stacks ``(n, r, c)`` and ``(n, c)`` (einsum: 2x matmul's speed here)."""
    return np.einsum("nij,nj->ni", A, x)


def _camera_params(problem: BundleProblem) -> int:
    """Parameters per camera in the solve: 6 when some gravity is refined, else 4."""
    return CAM_PARAMS if np.any(np.asarray(problem.gravity_sigma_rad) > 0) else 4


def _free_camera_mask(problem: BundleProblem, gauge: BundleGauge) -> np.ndarray:
    """Free parameters, (N, 4) or (N, 6) bool (``_camera_params``)."""
    free = np.ones((problem.num_cameras, _camera_params(problem)), bool)
    free[:, 4:] = (np.asarray(problem.gravity_sigma_rad) > 0)[:, None]
    free[np.bincount(problem.obs_camera, minlength=problem.num_cameras) == 0] = False
    free[gauge.anchor, :4] = False
    for i in gauge.fixed_yaw:
        free[i, 0] = False
    if gauge.scale_camera >= 0:
        free[gauge.scale_camera, 1 + gauge.scale_axis] = False
    return free


def _robust_weights(r: np.ndarray, huber_px: float) -> tuple[np.ndarray, float]:
    """Huber IRLS weight per observation and the robust cost ``sum rho / 2``."""
    s2 = np.sum(r**2, axis=1)
    if huber_px <= 0:
        return np.ones(len(r)), 0.5 * float(np.sum(s2))
    nrm = np.sqrt(s2)
    inl = nrm <= huber_px
    w = np.where(inl, 1.0, huber_px / np.maximum(nrm, 1e-300))
    rho = np.where(inl, s2, 2.0 * huber_px * nrm - huber_px**2)
    return w, 0.5 * float(np.sum(rho))


def _prior(problem, state, options):
    sig = np.asarray(problem.gravity_sigma_rad, float)
    k = np.where(sig > 0, options.pixel_sigma_px / np.where(sig > 0, sig, 1.0), 0.0)
    return k, 0.5 * float(np.sum((k[:, None] * state.gravity_rad) ** 2))


def robust_cost(problem: BundleProblem, state: BundleState, options: BundleOptions) -> float:
    """The cost ``solve_bundle`` minimises: ``sum rho(|r_o / s_o|^2) / 2`` plus the gravity
    prior, px^2 (whitened)."""
    return _cost(problem, state, options)


def _cost(problem, state, options) -> float:
    M, _ = _rotations(problem, state)
    c = robust_reprojection_cost(problem, state, M, options.huber_px)
    return c + _prior(problem, state, options)[1]


def _rotations(problem, state):
    """``R_cam_from_world`` and ``Q = Rz Rx`` per camera, (N, 3, 3) each (``_linearize``)."""
    Q = rot_z_many(state.yaw_rad) @ _rx(state.gravity_rad[:, 0])
    M = np.swapaxes(Q @ _ry(state.gravity_rad[:, 1]) @ problem.G, 1, 2)
    return M, Q


def _normal_equations(problem, state, options, free):
    """Camera Schur system of the reweighted Gauss-Newton step (points eliminated).

    Accumulated by ``pipeline.refine.bundle_kernels`` from the residuals and Jacobian of
    ``_linearize`` and the weights of ``_robust_weights``; the gravity prior added here.
    """
    nc = free.shape[1]
    M, Q = _rotations(problem, state)
    Hcc, Hcp_o, Hpp, gc, gp = accumulate_normal_equations(
        problem, state, M, Q, options.huber_px, nc
    )
    if nc == CAM_PARAMS:
        k, _ = _prior(problem, state, options)
        Hcc[:, 4, 4] += k**2
        Hcc[:, 5, 5] += k**2
        gc[:, 4:] += (k**2)[:, None] * state.gravity_rad
    return Hcc, Hcp_o, Hpp, gc, gp


def _reduced_camera_matrix(problem, Hcc, Hcp_o, Hpp, lam, rcs):
    """``S = Hcc - Hcp Hpp^-1 Hpc`` with Levenberg-Marquardt damping ``lam`` on both
    blocks' diagonals, and ``B = Hcp Hpp^-1`` (per observation) and ``Hpp^-1``."""
    eye3 = np.eye(3)
    Hpp_d = Hpp + lam * (np.einsum("mii->mi", Hpp)[:, :, None] * eye3 + 1e-12 * eye3)
    Hpp_inv = inverse_3x3(Hpp_d)
    nc = Hcc.shape[1]
    diag = Hcc.copy()
    diag[:, np.arange(nc), np.arange(nc)] *= 1.0 + lam
    B = Hcp_o @ Hpp_inv[problem.obs_point]  # Hcp Hpp^-1, (n, nc, 3)
    return rcs.matrix_from_products(diag, B, Hcp_o), B, Hpp_inv


def _reduced_rhs(problem, B, gc, gp) -> np.ndarray:
    """Right-hand side ``-gc + Hcp Hpp^-1 gp`` of the reduced camera system, flat."""
    ci, pj = problem.obs_camera, problem.obs_point
    N = problem.num_cameras
    return (-gc + scatter_add(ci, np.einsum("nij,nj->ni", B, gp[pj]), N)).reshape(-1)


def _schur_solve(problem, Hcc, Hcp_o, Hpp, gc, gp, free, lam, rcs):
    """Solve the damped system; return camera and point steps (and S, for covariance).

    Levenberg-Marquardt damping multiplies the diagonals of both blocks by ``1 + lam``;
    the points are eliminated exactly (``pipeline.refine.schur``).
    """
    N = problem.num_cameras
    ci, pj = problem.obs_camera, problem.obs_point
    nc = free.shape[1]
    S, B, Hpp_inv = _reduced_camera_matrix(problem, Hcc, Hcp_o, Hpp, lam, rcs)
    rhs = _reduced_rhs(problem, B, gc, gp)
    dc = rcs.solve(S, rhs, free.reshape(-1)).reshape(N, nc)
    dc6 = np.zeros((N, CAM_PARAMS))
    dc6[:, :nc] = dc
    # dp = -Hpp^-1 (gp + Hpc dc)
    t = gp + scatter_add(pj, np.einsum("nji,nj->ni", Hcp_o, dc[ci]), len(Hpp))
    dp = -np.einsum("mij,mj->mi", Hpp_inv, t)
    return dc6, dp, S


def _apply(state: BundleState, dc6, dp) -> BundleState:
    return BundleState(
        yaw_rad=state.yaw_rad + dc6[:, 0],
        position=state.position + dc6[:, 1:4],
        gravity_rad=state.gravity_rad + dc6[:, 4:],
        points=state.points + dp,
    )


def solve_bundle(
    problem: BundleProblem,
    state: BundleState,
    gauge: BundleGauge,
    options: BundleOptions = BundleOptions(),
    *,
    compute_sigma: bool = True,
) -> BundleResult:
    """Levenberg-Marquardt on the robust reprojection cost (module docstring).

    Parameters
    ----------
    problem : BundleProblem
    state : BundleState
        Start; its anchor yaw/position and the ``scale_camera`` coordinate are kept.
    gauge : BundleGauge
    options : BundleOptions
    compute_sigma : bool
        Compute ``yaw_sigma_rad`` (zeros otherwise: one Schur factorisation less).

    Returns
    -------
    BundleResult
    """
    free = _free_camera_mask(problem, gauge)
    rcs = ReducedCameraSystem(
        problem.obs_camera,
        problem.obs_point,
        problem.num_cameras,
        len(state.points),
        free.shape[1],
        3,
    )
    cost0 = cost = _cost(problem, state, options)
    dof = max(2 * len(problem.obs_camera) - int(free.sum()) - 3 * len(state.points), 1)
    lam = 1e-4
    it = 0
    converged = False
    message = "maximum iterations reached"
    while it < options.max_iterations:
        it += 1
        Hcc, Hcp_o, Hpp, gc, gp = _normal_equations(problem, state, options, free)
        accepted = False
        for _ in range(12):
            dc6, dp, S = _schur_solve(problem, Hcc, Hcp_o, Hpp, gc, gp, free, lam, rcs)
            trial = _apply(state, dc6, dp)
            c_new = _cost(problem, trial, options)
            if np.isfinite(c_new) and c_new <= cost:
                accepted = True
                break
            lam *= 10.0
        if accepted and options.camera_step_sigmas > 0 and lam <= 1e-2:
            dc = dc6[:, : free.shape[1]].reshape(-1)
            q = float(dc @ (S @ dc))
            s2 = 2.0 * c_new / dof
            if q < options.camera_step_sigmas**2 * s2:
                state, cost = trial, c_new
                converged = True
                message = "converged (camera step)"
                break
        if not accepted:
            converged = True
            message = "no decreasing step (at a minimum to rounding)"
            break
        step = max(np.max(np.abs(dc6)), np.max(np.abs(dp), initial=0.0))
        scale = max(np.max(np.abs(state.position)), np.max(np.abs(state.points), initial=0.0), 1.0)
        dec = (cost - c_new) / max(cost, 1e-300)
        state, cost = trial, c_new
        lam = max(lam / 10.0, 1e-12)
        if dec < options.tolerance and step < options.tolerance * scale + 1e-12:
            converged = True
            message = "converged"
            break
        if dec < options.cost_tolerance:
            converged = True
            message = "converged (cost)"
            break
    logger.debug("bundle: %d iterations, cost %.6g -> %.6g px^2 (%s)", it, cost0, cost, message)
    N = problem.num_cameras
    cov = _yaw_covariance(problem, state, options, free, rcs) if compute_sigma else np.zeros((N, N))
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return BundleResult(state, cost0, cost, it, converged, sigma, message, cov)


def _yaw_covariance(problem, state, options, free, rcs) -> np.ndarray:
    Hcc, Hcp_o, Hpp, gc, gp = _normal_equations(problem, state, options, free)
    _, _, S = _schur_solve(problem, Hcc, Hcp_o, Hpp, gc, gp, free, 0.0, rcs)
    N = problem.num_cameras
    out = np.zeros((N, N))
    fr = free.reshape(-1)
    nc = free.shape[1]
    yaw_idx = np.flatnonzero(fr & (np.arange(fr.size) % nc == 0))
    if yaw_idx.size == 0:
        return out
    r = whitened_residuals(problem, state)
    w, _ = _robust_weights(r, options.huber_px)
    dof = max(2 * len(r) - int(free.sum()) - 3 * len(state.points), 1)
    s2 = float(np.sum(w[:, None] * r**2)) / dof
    cam = yaw_idx // nc
    out[np.ix_(cam, cam)] = s2 * rcs.inverse_block(S, fr, yaw_idx)
    return out


def gravity_posterior_variance(
    problem: BundleProblem,
    state: BundleState,
    gauge: BundleGauge,
    options: BundleOptions = BundleOptions(),
) -> np.ndarray:
    """Diagonal of ``H^-1`` at the gravity corrections, (N, 2), rad^2 per px^2.

    ``H`` is the Gauss-Newton matrix of the cost ``solve_bundle`` minimises (Huber weights
    at ``state``, the gravity prior included; points, positions and yaws marginalised).
    ``pixel_sigma_px^2`` times it is the posterior variance of each correction when the
    pixels' noise is ``pixel_sigma_px``; with the prior weight ``k = pixel_sigma_px /
    gravity_sigma_rad`` the redundancy of that prior observation is ``1 - k^2 H^-1``
    (``pipeline.refine.network.estimate_gravity_sigma``). 0 where the gravity is fixed.
    """
    free = _free_camera_mask(problem, gauge)
    N = problem.num_cameras
    out = np.zeros((N, 2))
    if free.shape[1] != CAM_PARAMS:
        return out
    rcs = ReducedCameraSystem(
        problem.obs_camera, problem.obs_point, N, len(state.points), CAM_PARAMS, 3
    )
    Hcc, Hcp_o, Hpp, gc, gp = _normal_equations(problem, state, options, free)
    _, _, S = _schur_solve(problem, Hcc, Hcp_o, Hpp, gc, gp, free, 0.0, rcs)
    fr = free.reshape(-1)
    idx = np.flatnonzero(fr & (np.arange(fr.size) % CAM_PARAMS >= 4))
    if idx.size:
        out[idx // CAM_PARAMS, idx % CAM_PARAMS - 4] = rcs.inverse_diagonal(S, fr, idx)
    return out


def yaw_focal_sensitivity(
    problem: BundleProblem,
    state: BundleState,
    gauge: BundleGauge,
    options: BundleOptions = BundleOptions(),
) -> np.ndarray:
    """``D[c, i] = d yaw_c / d log f_i`` at the adjusted ``state``: how camera i's focal
    length (fx and fy scaled together) turns each camera's adjusted yaw, (N, N).

    By the implicit function theorem the adjusted parameters move by ``-H^-1 J^T W b_i``
    per unit of ``log f_i``, with ``b_i = (p_o - c_o) / sigma_o`` on camera i's
    observations (``focal_scale_gradient``'s derivative, one camera at a time), ``H`` the
    Gauss-Newton matrix of the robust cost and ``W`` its IRLS weights; the points are
    eliminated as in every step (``_schur_solve``). Held parameters (the gauge) do not
    move: the yaws are the anchored ones.
    """
    free = _free_camera_mask(problem, gauge)
    N, M, nc = problem.num_cameras, len(state.points), free.shape[1]
    out = np.zeros((N, N))
    if not free[:, 0].any():
        return out
    rcs = ReducedCameraSystem(problem.obs_camera, problem.obs_point, N, M, nc, 3)
    Hcc, Hcp_o, Hpp, _, _ = _normal_equations(problem, state, options, free)
    r, J_cam, J_pt = _linearize(problem, state, with_gravity=nc == CAM_PARAMS)
    w, _ = _robust_weights(r, options.huber_px)
    ci, pj = problem.obs_camera, problem.obs_point
    K = problem.K[ci]
    b = residuals(problem, state) + problem.obs_px - np.stack([K[:, 0, 2], K[:, 1, 2]], -1)
    if problem.obs_sigma is not None:
        b = b / problem.obs_sigma[:, None]
    wb = w[:, None] * b
    gc_all = np.einsum("nkj,nk->nj", J_cam[:, :, :nc], wb)  # per observation
    gp_all = np.einsum("nkj,nk->nj", J_pt, wb)
    # S once (undamped); one right-hand side per camera.
    S, B, _ = _reduced_camera_matrix(problem, Hcc, Hcp_o, Hpp, 0.0, rcs)
    fr = free.reshape(-1)
    for i in np.unique(ci):
        o = ci == i
        gc = np.zeros((N, nc))
        gc[i] = gc_all[o].sum(0)
        gp = scatter_add(pj[o], gp_all[o], M)
        rhs = _reduced_rhs(problem, B, gc, gp)
        out[:, i] = rcs.solve(S, rhs, fr).reshape(N, nc)[:, 0]
    return out


def focal_scale_gradient(
    problem: BundleProblem, state: BundleState, options: BundleOptions = BundleOptions()
) -> float:
    """``d cost / d log s`` of the robust cost when every focal length is scaled by ``s``.

    At ``s = 1`` (the problem's ``K``): ``u = s fx x / z + cx`` gives ``du / d log s = u -
    cx`` (and ``v - cy``), so the derivative is ``sum_o w_o r_o . (p_o - c_o) / sigma_o^2``
    with the Huber IRLS weights ``w_o`` of the whitened residuals (``rho'`` of the cost
    ``solve_bundle`` minimises; the gravity prior does not depend on ``s``). At a state
    adjusted for ``K`` this is also the derivative of the adjusted cost (the envelope
    theorem): what ``pipeline.refine.network.estimate_focal_scale`` searches a zero of.
    """
    r = residuals(problem, state)
    proj = r + problem.obs_px
    K = problem.K[problem.obs_camera]
    J = proj - np.stack([K[:, 0, 2], K[:, 1, 2]], -1)
    if problem.obs_sigma is not None:
        r = r / problem.obs_sigma[:, None]
        J = J / problem.obs_sigma[:, None]
    w, _ = _robust_weights(r, options.huber_px)
    return float(np.sum(w[:, None] * r * J))
