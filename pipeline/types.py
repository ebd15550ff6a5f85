"""Dataclasses that pass between stages. Each field gives shape, dtype, frame, unit.

Sections are owned by the stage that produces them; add new types to your section.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "Camera",
    "CameraIntrinsics",
    "CameraSet",
    "GroundTruth",
    "GroundTruthCamera",
    "GroundTruthPair",
    "MeasurementGraph",
    "NetworkEstimate",
    "SO2Info",
    "TwoViewInfo",
    "TwoViewYaw",
    "YawEstimate",
]


# --- measurement graph (produced by io/measurements and the front end) -------------


@dataclass(frozen=True)
class MeasurementGraph:
    """Relative yaw measurements between cameras, as edge arrays (paper Sec. 2-3).

    Attributes
    ----------
    camera_ids : tuple of str, length N
        Camera ids; node ``i`` of the arrays is ``camera_ids[i]``.
    source, target : (M,) int32
        Edge orientation ``(s(e), t(e))`` as node indices. Incidence matrix:
        ``A[e, s(e)] = +1``, ``A[e, t(e)] = -1`` (CONVENTIONS.md).
    eta_rad : (M,) float64
        ``eta_e = wrap(theta_s - theta_t + eps_e)`` in ``[-pi, pi)`` (paper eq. 1).
    weight : (M,) float64
        Positive edge weights (inverse variances, rad^-2, up to a common scale).
    anchor : int
        Index of the camera whose yaw is fixed to 0 (the paper's node 1).
    """

    camera_ids: tuple[str, ...]
    source: np.ndarray
    target: np.ndarray
    eta_rad: np.ndarray
    weight: np.ndarray
    anchor: int = 0

    @property
    def num_cameras(self) -> int:
        return len(self.camera_ids)

    @property
    def num_edges(self) -> int:
        return int(self.source.shape[0])


# --- SO(2) estimates (produced by so2 / baselines) ------------------------------------


@dataclass(frozen=True)
class YawEstimate:
    """Yaws of one connected component, anchored (paper eq. 18 / Algorithms 1-2).

    Attributes
    ----------
    yaw_rad : (N,) float64
        ``theta_hat_v`` in ``[-pi, pi)``, rotation about world +z (CONVENTIONS.md), with
        ``yaw_rad[anchor] == 0``.
    yaw_std_rad : (N,) float64 or None
        Standard deviation of each yaw from the weighted least squares of step C, taking the
        weights as inverse variances (rad^-2): ``sqrt(diag(L_w^-1))`` of the anchored
        weighted Laplacian, 0 at the anchor; None when not computed (``SO2Config.yaw_std``).
    k : (M,) int64
        Integer lift consistent with ``yaw_rad``:
        ``yaw_s - yaw_t - eta_e - 2 pi k_e = residual_rad_e`` exactly (it equals the
        algorithm's ``K_hat - A h`` for the ``h`` that wraps the output, eq. 18).
    residual_rad : (M,) float64
        ``theta_hat_s - theta_hat_t - eta_e - 2 pi k_e`` (rad), the fitted noise with its
        sign flipped (``-eps_e`` for a perfect fit, eq. 11).
    anchor : int
        Node index of the anchor.
    method : str
        ``"minimal-cycles"``, ``"tree"``, ``"fl"`` or ``"spectral"``.
    """

    yaw_rad: np.ndarray
    yaw_std_rad: np.ndarray | None
    k: np.ndarray
    residual_rad: np.ndarray
    anchor: int
    method: str


@dataclass(frozen=True)
class SO2Info:
    """How one SO(2) estimate was obtained (the ``info`` of ``(model, info)``).

    Attributes
    ----------
    method, tree : str
        Estimator and spanning-tree kind used.
    cycles : str or None
        Cycle basis used (``"minimal"``, ``"fundamental"``, or None if the method built none).
    k_hat : (M,) int64 or None
        The algorithm's ``K_hat`` (eq. 14-15; zero on tree edges) before the output wrap;
        None for the spectral method, which estimates no K.
    tree_edge_mask : (M,) bool
        Edges of the spanning tree.
    num_cycles : int
        ``M - N + 1``.
    max_cycle_length : int or None
        ``||R||_inf`` (Remark 5.1: K is recovered when ``eps_bar * max_cycle_length < pi``);
        None when no cycle matrix was built (the Tree-algorithm uses eq. 20 instead).
    solver : str
        Linear solver of step C (``"direct"``, ``"amg-cg"``), or the method's own solver.
    iterations : int
        Iterations of the iterative solver (CG, FL or LOBPCG); 0 for direct solves.
    converged : bool
        Whether the iterative part reached its tolerance.
    solver_residual : float
        Relative residual of step C (``||b - L x|| / ||b||``), or FL's ``max |wrap(R psi)|``
        (rad), or the eigen-residual of the spectral method.
    variance_factor : float or None
        ``sum_e w_e r_e^2 / (M - N + 1)``: a posteriori variance of unit weight (1 when the
        weights are exact inverse variances); None on a tree (no redundancy).
    timing_s : dict of str to float
        Wall time per stage: ``tree``, ``cycles``, ``k``, ``step_c``, ``yaw_std``, ``total``.
    """

    method: str
    tree: str
    cycles: str | None
    k_hat: np.ndarray | None
    tree_edge_mask: np.ndarray
    num_cycles: int
    max_cycle_length: int | None
    solver: str
    iterations: int
    converged: bool
    solver_residual: float
    variance_factor: float | None
    timing_s: dict


@dataclass(frozen=True)
class NetworkEstimate:
    """Yaws of a whole (possibly disconnected) network, one anchor per component.

    Attributes
    ----------
    yaw_rad : (N,) float64
        In ``[-pi, pi)`` relative to the anchor of the camera's component; NaN for
        ``not_connected`` cameras (no measurement touches them).
    yaw_std_rad : (N,) float64 or None
        As :attr:`YawEstimate.yaw_std_rad`; NaN for ``not_connected`` cameras.
    component : (N,) int32
        Connected component of each camera: 0 holds the graph's anchor, the others are
        numbered by their lowest camera index.
    status : tuple of str, length N
        ``"estimated"`` or ``"not_connected"`` (an isolated camera).
    component_anchor : (C,) int64
        Anchor (node index) of each component: the graph's anchor for its component, the
        lowest-index camera of every other component.
    k : (M,) int64
        Integer lift per edge, as :attr:`YawEstimate.k`.
    residual_rad : (M,) float64
        As :attr:`YawEstimate.residual_rad`.
    method : str
    infos : tuple of SO2Info
        One per component with at least two cameras, in component order.
    timing_s : dict of str to float
        Stage times summed over components, plus ``components`` (the split) and ``total``.
    """

    yaw_rad: np.ndarray
    yaw_std_rad: np.ndarray | None
    component: np.ndarray
    status: tuple
    component_anchor: np.ndarray
    k: np.ndarray
    residual_rad: np.ndarray
    method: str
    infos: tuple
    timing_s: dict

    @property
    def num_components(self) -> int:
        return int(self.component_anchor.shape[0])


# --- cameras (produced by io/cameras) ---------------------------------------------


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in the OpenCV convention (CONVENTIONS.md, "Camera frame").

    ``u = fx * x / z + cx``, ``v = fy * y / z + cy``; pixel (0, 0) is the centre of
    the top-left pixel.

    Attributes
    ----------
    fx, fy : float
        Focal lengths in pixels (> 0).
    cx, cy : float
        Principal point in pixels.
    width, height : int
        Image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (float64).

        Examples
        --------
        >>> CameraIntrinsics(500.0, 500.0, 319.5, 239.5, 640, 480).K[0].tolist()
        [500.0, 0.0, 319.5]
        """
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_rad(self) -> float:
        """Horizontal field of view ``2 atan(width / (2 fx))`` in radians."""
        return float(2.0 * np.arctan(self.width / (2.0 * self.fx)))


@dataclass(frozen=True)
class Camera:
    """One camera as a user knows it: no yaw (that is what camnet estimates).

    Attributes
    ----------
    id : str
        Camera id, unique in its ``CameraSet``.
    image : pathlib.Path
        The image file, resolved against the folder of ``cameras.yaml``.
    intrinsics : CameraIntrinsics
    distortion : tuple of float
        OpenCV order ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``; empty for none.
    down_cam : (3,) float64
        Unit vector towards the ground in optical coordinates, ``d = G^T (0, 0, -1)``.
    R_level_from_cam : (3, 3) float64
        ``G``, optical to level frame (CONVENTIONS.md, "Poses"); depends on gravity only.
    gravity_sigma_rad : float
        Standard deviation of the gravity direction error per axis (isotropic, in the
        plane orthogonal to gravity), radians (0: exact).
    height_m : float or None
        Height of the camera centre above the ground, metres, if known.
    """

    id: str
    image: Path
    intrinsics: CameraIntrinsics
    distortion: tuple[float, ...]
    down_cam: np.ndarray
    R_level_from_cam: np.ndarray
    gravity_sigma_rad: float = 0.0
    height_m: float | None = None

    @property
    def G(self) -> np.ndarray:
        """Alias of ``R_level_from_cam`` (the paper-side name ``G_v``), (3, 3)."""
        return self.R_level_from_cam

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix of ``intrinsics``."""
        return self.intrinsics.K


@dataclass(frozen=True)
class CameraSet:
    """The cameras of one network, as read from ``cameras.yaml``.

    Attributes
    ----------
    cameras : tuple of Camera
        In file order; node ``i`` of the measurement graph is ``cameras[i]``.
    anchor : str
        Id of the camera whose yaw is fixed to 0 (the first one unless the file names one).
    source : pathlib.Path or None
        The file the set was read from.
    """

    cameras: tuple[Camera, ...]
    anchor: str
    source: Path | None = None

    @property
    def ids(self) -> tuple[str, ...]:
        """Camera ids in order."""
        return tuple(c.id for c in self.cameras)

    @property
    def anchor_index(self) -> int:
        """Index of the anchor camera in ``cameras``."""
        return self.ids.index(self.anchor)

    def index_of(self, camera_id: str) -> int:
        """Index of camera ``camera_id``; KeyError naming the known ids otherwise."""
        try:
            return self.ids.index(camera_id)
        except ValueError:
            known = ", ".join(self.ids)
            raise KeyError(f"unknown camera id {camera_id!r}; known: {known}") from None

    def __getitem__(self, camera_id: str) -> Camera:
        return self.cameras[self.index_of(camera_id)]

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        return iter(self.cameras)


@dataclass(frozen=True)
class GroundTruthCamera:
    """True pose of one camera (synthetic data: ``ground_truth.yaml``).

    Attributes
    ----------
    id : str
    yaw_rad : float
        True yaw in ``[-pi, pi)``, about +z, CCW from above, 0 looking along +x.
    position_m : (3,) float64
        Camera centre ``g_v`` in world coordinates (z = height above the ground).
    R_world_from_cam : (3, 3) float64
        ``R_v = Rz(yaw) G_v`` (paper eq. 6, CONVENTIONS.md).
    tilt_rad, roll_rad : float
        ``G_v = Ry(tilt) C0 Rz(roll)``; tilt > 0 looks down.
    """

    id: str
    yaw_rad: float
    position_m: np.ndarray
    R_world_from_cam: np.ndarray
    tilt_rad: float
    roll_rad: float


@dataclass(frozen=True)
class GroundTruthPair:
    """Two cameras whose views truly overlap.

    Attributes
    ----------
    source, target : str
        Camera ids (``source`` before ``target`` in camera order).
    overlap : float
        Fraction in [0, 1] of the ground area seen by either view that both see
        (intersection over union of the visible ground, sampled on a grid).
    """

    source: str
    target: str
    overlap: float


@dataclass(frozen=True)
class GroundTruth:
    """True poses and overlapping pairs of a synthetic network.

    Attributes
    ----------
    cameras : tuple of GroundTruthCamera
    pairs : tuple of GroundTruthPair
    source : pathlib.Path or None
        The file it was read from.
    """

    cameras: tuple[GroundTruthCamera, ...]
    pairs: tuple[GroundTruthPair, ...] = ()
    source: Path | None = None

    @property
    def ids(self) -> tuple[str, ...]:
        """Camera ids in order."""
        return tuple(c.id for c in self.cameras)

    @property
    def yaw_rad_by_id(self) -> dict[str, float]:
        """True yaw (radians, ``[-pi, pi)``) of each camera, by id."""
        return {c.id: c.yaw_rad for c in self.cameras}

    def yaw_rad(self, camera_id: str) -> float:
        """True yaw of camera ``camera_id`` in radians; KeyError naming known ids."""
        return self[camera_id].yaw_rad

    def __getitem__(self, camera_id: str) -> GroundTruthCamera:
        for c in self.cameras:
            if c.id == camera_id:
                return c
        raise KeyError(f"unknown camera id {camera_id!r}; known: {', '.join(self.ids)}")

    def __len__(self) -> int:
        return len(self.cameras)


# --- features, matches, two-view geometry (produced by the front end) --------------


@dataclass(frozen=True)
class TwoViewYaw:
    """The relative pose of a pair of views and its yaw measurement (issue 5, stage 3).

    Edge orientation (s, t) = (v, u): ``eta_rad`` measures ``theta_v - theta_u``
    (paper eq. 1, CONVENTIONS.md "Relative rotations from images").

    Attributes
    ----------
    R_u_from_v : (3, 3) float64
        ``R_vu``: maps camera-v optical coordinates to camera-u optical coordinates,
        ``p_u = R_vu p_v + t_vu`` (what ``cv2.recoverPose(E, pts_v, pts_u, K)`` returns).
    t_u_from_v : (3,) float64
        Unit translation direction ``t_vu`` in camera-u optical coordinates (scale unknown).
    eta_rad : float
        Yaw of the gravity-aligned ``M = G_u R_vu G_v^T``, in ``[-pi, pi)``.
    residual_tilt_rad : float
        Geodesic angle between ``M`` and ``Rz(eta)`` (0 for the upright route with
        exact gravity); a large value flags a wrong pair or wrong gravity.
    eta_sigma_rad : float
        Standard deviation of ``eta_rad`` (Gauss-Newton covariance of the Sampson
        refinement plus the given gravity noise), radians; the edge weight is
        ``1 / eta_sigma_rad**2``.
    """

    R_u_from_v: np.ndarray
    t_u_from_v: np.ndarray
    eta_rad: float
    residual_tilt_rad: float
    eta_sigma_rad: float


@dataclass(frozen=True)
class TwoViewInfo:
    """Statistics of one two-view estimate (the ``info`` of ``(model, info)``).

    Attributes
    ----------
    route : str
        ``"upright"``, ``"five-point"`` or ``"eight-point"``.
    ok : bool
        True when a pose was estimated and accepted; False with ``decision`` set.
    decision : str
        Empty when ``ok``; otherwise why the pair was rejected (too few matches,
        too few inliers, degenerate configuration...).
    inlier_mask : (N,) bool
        Which input matches are inliers of the final model (all False on failure).
    num_inliers : int
    inlier_ratio : float
        ``num_inliers / N`` (0 when N is 0).
    ransac_iterations : int
        Hypothesis samples drawn (OpenCV's USAC does not report it: -1 there).
    score : float
        RANSAC score of the best hypothesis (MSAC: sum of truncated squared Sampson
        errors, px^2; lower is better); for five-point the final inlier count.
    sampson_rms_px : float
        RMS Sampson error of the final inliers under the final model, pixels.
    refine_iterations : int
        Iterations of the nonlinear refinement (0 when none ran).
    """

    route: str
    ok: bool
    decision: str
    inlier_mask: np.ndarray
    num_inliers: int
    inlier_ratio: float
    ransac_iterations: int
    score: float
    sampson_rms_px: float = float("nan")
    refine_iterations: int = 0
