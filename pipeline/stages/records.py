"""What each stage of ``camnet calibrate`` hands to the next: one frozen record per stage.

A stage ``run_<stage>`` returns its record; ``pipeline.stages.run`` passes it to the
stages that need it (in memory: nothing is re-read or re-parsed within a run), and the
stage writes it to the work folder through ``pipeline.io.work_files`` (``to_json`` /
``from_json`` and ``data_schema/work_<file>.schema.json``), so a later run or a test
can load it back. The JSON keys are the field names.

=========================  =====================  ==========================================
record                     work-folder file       produced by
=========================  =====================  ==========================================
:class:`RunInputs`         ``inputs.json``        ``run_calibrate`` (``stages/run.py``)
:class:`FeaturesOutput`    ``features.json``      ``run_features``
:class:`PairsOutput`       ``pairs.json``         ``run_matching``
:class:`TwoViewOutput`     ``two_view.json``      ``run_two_view``
:class:`EdgesOutput`       ``edges.json``         ``run_verify``
:class:`EstimateOutput`    ``estimate.json``      ``run_estimate``
:class:`RefineOutput`      ``refine.json``        ``run_refine``
``YawResult``              ``result.json``        ``run_report`` (``pipeline/io/results.py``)
=========================  =====================  ==========================================

Pair ``(a, b)`` indices are camera indices of the cameras file; the pair is the edge
``(s, t) = (v, u) = (a, b)`` with ``eta = theta_a - theta_b`` (CONVENTIONS.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.so2.types import NetworkEstimate

__all__ = [
    "CameraFeatures",
    "DroppedPair",
    "EdgesOutput",
    "EstimateOutput",
    "FeaturesOutput",
    "KeptEdge",
    "MatchedPair",
    "PairGeometry",
    "PairsOutput",
    "RefineGround",
    "RefineOutput",
    "RefineTracks",
    "RefinedCamera",
    "RefinedComponent",
    "RunInputs",
    "TwoViewOutput",
]


@dataclass(frozen=True)
class RunInputs:
    """What was calibrated (``OUT/inputs.json``); paths are absolute."""

    dataset_dir: str
    cameras: str
    ground_truth: str | None
    num_cameras: int
    camnet_version: str


@dataclass(frozen=True)
class CameraFeatures:
    """One camera's image and features.

    ``status`` is ``ok``, ``no_image`` (missing or unreadable), ``rejected`` (size
    differs from the intrinsics) or ``no_matches`` (no keypoints), with a ``reason``
    naming the camera and the file when not ``ok``. ``features_key`` is the store key
    of the keypoints and descriptors.
    """

    id: str
    image: str
    status: str
    reason: str = ""
    sha256: str | None = None
    features_key: str | None = None
    num_keypoints: int | None = None


@dataclass(frozen=True)
class FeaturesOutput:
    """Stage ``features``: one entry per camera in file order, and stray images."""

    cameras: tuple[CameraFeatures, ...]
    images_without_camera: tuple[str, ...] = ()


@dataclass(frozen=True)
class MatchedPair:
    """One candidate pair and its match count (``matches_key``: the store key)."""

    a: int
    b: int
    source: str
    target: str
    num_matches: int
    matches_key: str
    similarity: float | None = None
    #: 0: from the pair selection; r > 0: from round r of the pair expansion.
    selection_round: int = 0


@dataclass(frozen=True)
class PairsOutput:
    """Stage ``matching``: the pair selection (``all-pairs`` or retrieval) and its pairs."""

    method: str
    pairs: tuple[MatchedPair, ...]


@dataclass(frozen=True)
class PairGeometry:
    """One pair after the two-view stage.

    ``stage`` says how far it got: ``matching`` (too few matches), ``prefilter`` (too
    few fundamental-matrix inliers) or ``two_view`` (the route ran; ``ok`` says whether
    it gave a relative yaw, ``decision`` why not). Angles in radians; ``R_u_from_v`` and
    ``t_u_from_v`` map camera-v optical coordinates to camera-u ones;
    ``cheirality_ratio`` is the share of the inliers triangulated in front of both
    cameras; ``gravity_sigma_rad`` the combined gravity uncertainty of the two cameras.
    """

    a: int
    b: int
    source: str
    target: str
    num_matches: int
    stage: str
    ok: bool
    decision: str
    prefilter_inliers: int | None = None
    route: str | None = None
    inliers: int | None = None
    inlier_ratio: float | None = None
    iterations: int | None = None
    sampson_rms_px: float | None = None
    eta_rad: float | None = None
    eta_sigma_rad: float | None = None
    # The focal lengths' share of eta_sigma_rad (two_view/upright.py eq. U7), included in it.
    eta_sigma_focal_rad: float | None = None
    residual_tilt_rad: float | None = None
    cheirality_ratio: float | None = None
    R_u_from_v: tuple[tuple[float, ...], ...] | None = None
    t_u_from_v: tuple[float, ...] | None = None
    seconds: float | None = None
    gravity_sigma_rad: float | None = None
    # The cost profile over yaw offsets (pipeline/two_view/ambiguity.py): grid step and the
    # robust cost increase at each offset (chi^2 units), read by verify's honest sigmas.
    yaw_profile_step_rad: float | None = None
    yaw_profile_dchi2: tuple[float, ...] | None = None


@dataclass(frozen=True)
class TwoViewOutput:
    """Stage ``two_view``: the route used and one record per selected pair."""

    route: str
    pairs: tuple[PairGeometry, ...]


@dataclass(frozen=True)
class KeptEdge:
    """A verified edge: the measurement ``eta_rad`` (paper eq. 1) and its quality figures."""

    source: str
    target: str
    a: int
    b: int
    eta_rad: float
    eta_sigma_rad: float
    inliers: int
    inlier_ratio: float
    num_matches: int
    residual_tilt_rad: float
    cheirality_ratio: float
    cycle_checked: bool
    worst_cycle_error_rad: float | None = None
    # The two-view sigma before the ambiguity spread and the error floor (eta_sigma_rad
    # is the final one), and the profile's probability outside the estimate's basin.
    eta_sigma_two_view_rad: float | None = None
    ambiguity_mass: float | None = None
    # The focal lengths' share (two_view/upright.py U7), included in both sigmas above: it is
    # common to a camera's edges, so the SO(2) weights and residual checks leave it out.
    eta_sigma_focal_rad: float | None = None


@dataclass(frozen=True)
class DroppedPair:
    """A pair that gives no edge: the stage that dropped it and why."""

    source: str
    target: str
    a: int
    b: int
    stage: str
    reason: str
    eta_rad: float | None = None


@dataclass(frozen=True)
class EdgesOutput:
    """Stage ``verify``: kept edges, dropped pairs, and the short cycles checked."""

    kept: tuple[KeptEdge, ...]
    dropped: tuple[DroppedPair, ...]
    num_cycles: int
    # The error floor (rad) that verify added in quadrature to every kept edge's sigma.
    error_floor_rad: float = 0.0


@dataclass(frozen=True)
class EstimateOutput:
    """Stage ``estimate``: the SO(2) estimate of the verified graph after the residual check.

    Attributes
    ----------
    graph : MeasurementGraph
        The edges used (``kept``, in order) over every camera; weights ``1 / sigma^2``
        (``pipeline.stages.estimate.measurement_graph_from_edges``).
    network : NetworkEstimate
        ``estimate_network(graph)``; ``infos`` is empty when loaded from the file (the
        per-component ``variance_factor`` keeps what the result needs of it).
    variance_factor : tuple of float or None
        Per component of ``network``: the a posteriori variance of unit weight.
    kept : tuple of KeptEdge
        The edges of ``graph`` with their front-end figures.
    dropped : tuple of DroppedPair
        Edges dropped by the residual check (stage ``residual``).
    camera_status, camera_reason : tuple of str
        Per camera: ``network.status``, or the front-end status (``no_image`` ...) and
        its reason; ``no_matches`` for a camera with features but no verified edge.
    notes : tuple of str
    """

    graph: MeasurementGraph
    network: NetworkEstimate
    variance_factor: tuple[float | None, ...]
    kept: tuple[KeptEdge, ...]
    dropped: tuple[DroppedPair, ...]
    camera_status: tuple[str, ...]
    camera_reason: tuple[str, ...]
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class RefinedCamera:
    """One camera after stage ``refine``.

    ``yaw_two_step_rad`` is the SO(2) estimate; ``yaw_rad`` the refined yaw where
    ``yaw_refined``, else the two-step one; ``yaw_sigma_rad`` from the bundle
    adjustment's covariance where refined, else step C's. ``position_m`` is the optical
    centre in the result's world frame (CONVENTIONS.md "Positions"; metres when the
    output's ``positions_metric``), None when not placed. ``reason`` says why the
    two-step yaw was kept. ``gravity_refined`` is the adjusted gravity (unit down vector in
    the optical frame, as cameras.yaml's ``gravity``) where the adjustment estimated it,
    ``gravity_change_deg`` its angle to the given one. ``registered_component``: the
    component the refinement moved the camera into: a camera the SO(2) stage left out,
    resected, or one of a merged component (None otherwise; ``yaw_two_step_rad`` stays
    in the frame of the camera's own SO(2) component). ``rejected``: the SO(2) stage
    estimated the camera but the refinement found its yaw unsupported (``yaw_rad`` None,
    ``reason`` says why; the result reports it as ``rejected``).
    """

    id: str
    yaw_two_step_rad: float | None
    yaw_rad: float | None
    yaw_sigma_rad: float | None
    yaw_refined: bool
    position_m: tuple[float, float, float] | None
    num_observations: int
    reason: str = ""
    gravity_refined: tuple[float, float, float] | None = None
    gravity_change_deg: float | None = None
    registered_component: int | None = None
    rejected: bool = False


@dataclass(frozen=True)
class RefineGround:
    """The ground plane fit of a component (``pipeline.refine.ground.GroundFit``)."""

    num_points: int
    scale_m_per_unit: float | None
    height_rel_rms: float | None
    height_rel_max: float | None
    num_heights: int


@dataclass(frozen=True)
class RefinedComponent:
    """What the refinement of one connected component did, and why it was rejected.

    Costs are robust reprojection costs in px^2 with the two-step yaws held and refined;
    RMS figures are over the kept observations, px. ``gravity_prior``: how the given gravity
    entered the adjustment (``refine.gravity_prior``: "estimate", "given"); with
    "estimate", ``gravity_sigma_deg`` is the estimated prior sigma (RMS over the cameras)
    and ``gravity_redundancy`` the priors' share of the redundancy (of 2 per camera);
    ``gravity_refined``: the kept solution refines the gravity (under that prior, kept when
    it moved the yaws beyond the noise of the given-gravity one, or under stated sigmas).
    ``focal_scale``: with ``refine.focal = "estimate"``, the scale on every focal length
    the images prefer; ``focal_refined``: the solution at it was kept (same test).
    ``edge_sigma_floor_deg``: the error floor of the component's kept edges against its
    refined yaws (``pipeline.refine.edge_floor``, eq. F1; None when too few edges tie
    refined cameras), over ``edge_floor_edges`` edges. ``sigma_jackknife_factor``: the
    track jackknife's variance over the adjustment's (``pipeline.refine.jackknife``; the
    refined yaw sigmas are scaled by its square root where it is above 1; None: not run).
    """

    id: int
    anchor: str
    accepted: bool
    reason: str
    num_tracks: int
    num_points: int
    num_observations: int
    cost_two_step_px2: float | None
    cost_refined_px2: float | None
    reprojection_rms_two_step_px: float | None
    reprojection_rms_refined_px: float | None
    iterations: int
    positions_metric: bool
    notes: tuple[str, ...] = ()
    ground: RefineGround | None = None
    gravity_prior: str = "given"
    gravity_sigma_deg: float | None = None
    gravity_redundancy: float | None = None
    gravity_refined: bool = False
    focal_scale: float | None = None
    focal_refined: bool = False
    edge_sigma_floor_deg: float | None = None
    edge_floor_edges: int = 0
    sigma_jackknife_factor: float | None = None


@dataclass(frozen=True)
class RefineTracks:
    """Track counts: inlier matches in, tracks and observations out, tracks dropped; with
    ``refine.keypoint_adjustment``, the matches aligned and the observations' median move
    (None when off)."""

    num_inlier_matches: int
    num_tracks: int
    num_observations: int
    num_dropped_inconsistent: int
    num_matches_aligned: int | None = None
    keypoint_median_move_px: float | None = None


@dataclass(frozen=True)
class RefineOutput:
    """Stage ``refine``: refined yaws, positions, per component what was decided.

    Attributes
    ----------
    method : {"ba", "none"}
    positions_metric : bool
        Every accepted component has metric positions (from ``height_m``).
    cameras : tuple of RefinedCamera
        One per camera of the cameras file, in order.
    components : tuple of RefinedComponent
    tracks : RefineTracks or None
    colmap : str or None
        The COLMAP text model's folder (largest refined component).
    reason : str
        Why nothing was refined (``method = none``).
    key : str or None
        Key of the inputs; a rerun with the same key keeps the file.
    """

    method: str
    positions_metric: bool
    cameras: tuple[RefinedCamera, ...]
    components: tuple[RefinedComponent, ...] = ()
    tracks: RefineTracks | None = None
    colmap: str | None = None
    reason: str = ""
    key: str | None = None
