"""One typed source of defaults: a frozen dataclass per stage, composed in ``CamnetConfig``.

YAML files and ``--set section.key=value`` overrides replace defaults; unknown keys and
wrongly typed values are refused with the file, the key path and the allowed keys.
Every number that can change a result lives here, with its unit in its name.

Every numeric field declares its allowed range next to it (``ranged(default, ge=..,
lt=..)``, kept in the field's metadata); ``from_mapping`` and each section's
``__post_init__`` check it, so every config file, ``--set`` override and direct
construction is checked once, before any work. A float must be finite (NaN and
infinity are refused) unless its field says ``finite=False``.

Each stage owns its section below; add fields with a one-line comment each.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from pipeline.errors import ConfigError
from pipeline.io.yaml_file import load_yaml_file

__all__ = [
    "MAX_PLOT_DPI",
    "MAX_WORKERS",
    "MIN_PLOT_DPI",
    "CamnetConfig",
    "FeaturesConfig",
    "MatchingConfig",
    "MeasurementsConfig",
    "Range",
    "RefineConfig",
    "ReportConfig",
    "SO2Config",
    "TwoViewConfig",
    "VerifyConfig",
    "apply_overrides",
    "config_json_schema",
    "from_mapping",
    "load_config",
    "ranged",
    "to_mapping",
]

#: Most threads a ``workers`` or ``blas_threads`` setting may ask for.
MAX_WORKERS = 256
#: Plot resolution range: below, the text is unreadable; above, a plot costs gigabytes.
MIN_PLOT_DPI = 20
MAX_PLOT_DPI = 600


@dataclass(frozen=True)
class Range:
    """Allowed values of a numeric config field: an interval, each end open or closed.

    Attributes
    ----------
    lo, hi : float or None
        The ends (None: unbounded on that side).
    lo_open, hi_open : bool
        Whether the end itself is excluded.
    finite : bool
        Refuse NaN and infinity (floats).

    Examples
    --------
    >>> r = Range(lo=0.0, hi=1.0, lo_open=True)
    >>> str(r), r.contains(1.0), r.contains(0.0), r.contains(float("nan"))
    ('(0, 1]', True, False, False)
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    finite: bool = True

    def contains(self, value: float) -> bool:
        """Whether ``value`` lies in the range (None, for an optional field, always does)."""
        if value is None:
            return True
        if isinstance(value, float) and math.isnan(value):
            return not self.finite
        if self.finite and not math.isfinite(value):
            return False
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        if self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi):
            return False
        return True

    def __str__(self) -> str:
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        left = "(" if self.lo_open or self.lo is None else "["
        right = ")" if self.hi_open or self.hi is None else "]"
        return f"{left}{lo}, {hi}{right}"


_FINITE = Range()


def ranged(default, *, ge=None, gt=None, le=None, lt=None, finite: bool = True):
    """A dataclass field with ``default`` whose values must lie in the given range.

    ``ge``/``gt`` give the lower end (closed/open), ``le``/``lt`` the upper end.
    """
    if ge is not None and gt is not None or le is not None and lt is not None:
        raise TypeError("give at most one of ge/gt and one of le/lt")
    r = Range(
        lo=ge if gt is None else gt,
        hi=le if lt is None else lt,
        lo_open=gt is not None,
        hi_open=lt is not None,
        finite=finite,
    )
    return field(default=default, metadata={"range": r})


def _check_value(f: dataclasses.Field, value: Any, where: str) -> None:
    """ConfigError naming ``where``, the value and the allowed range if out of range."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    r = f.metadata.get("range", _FINITE if isinstance(value, float) else None)
    if r is not None and not r.contains(value):
        kind = "an integer" if isinstance(value, int) else "a number"
        raise ConfigError(f"{where} = {value!r} is out of range: expected {kind} in {r}")


class _CheckedSection:
    """Mixin: check every field's range on construction (also ``dataclasses.replace``)."""

    def __post_init__(self) -> None:
        section = _SECTION_NAMES.get(type(self), type(self).__name__)
        for f in dataclasses.fields(self):
            _check_value(f, getattr(self, f.name), f"{section}.{f.name}")


# --- so2: the SO(2) estimators (pipeline/so2/, pipeline/so2/fl.py and pipeline/so2/spectral.py) -----------------


@dataclass(frozen=True)
class SO2Config(_CheckedSection):
    """Options of the SO(2) estimators (paper Sec. 5-6, 8)."""

    # Estimator: the robust estimator (pipeline/so2/robust.py: outlier rejection and a joint K
    # decision, beyond the paper), Algorithm 2, Algorithm 1, FL (Piovan et al., Sec. 8) or
    # Singer's eigenvector.
    method: Literal["robust", "minimal-cycles", "tree", "fl", "spectral"] = "robust"
    # Spanning tree (Sec. 6): BFS from the anchor, the comb of a row-major grid (Fig. 6),
    # or the maximum-weight tree (weights = edge weights).
    tree: Literal["bfs", "comb", "max-weight"] = "bfs"
    # Columns of the row-major grid for tree "comb" (count); None: inferred from the graph.
    grid_cols: int | None = ranged(None, ge=1)
    # T-minimal cycles are the paper's exact greedy up to this length (edges); longer ones
    # are chosen lazily (pipeline/graph/cycles.py, Deviation), which keeps large sparse graphs fast.
    minimal_exact_max_length: int = ranged(12, ge=3)
    # Step C linear solver: sparse Cholesky-like LU ("direct"), pyamg smoothed aggregation +
    # CG ("amg-cg"), or "auto" (direct up to direct_max_cameras cameras).
    solver: Literal["auto", "direct", "amg-cg"] = "auto"
    direct_max_cameras: int = ranged(50000, ge=0)  # cameras (count)
    # CG stops at ||b - L x|| <= cg_rtol * ||b|| (dimensionless); max iterations (count).
    cg_rtol: float = ranged(1e-10, gt=0, lt=1)
    cg_max_iterations: int = ranged(300, ge=1)
    # FL: cycle basis iterated on; step size kappa (None: fl_kappa_scale / lambda_max(R R^T)).
    fl_cycles: Literal["fundamental", "minimal"] = "minimal"
    fl_kappa: float | None = ranged(None, gt=0)
    fl_kappa_scale: float = ranged(1.0, gt=0)  # dimensionless; FL is stable for scale < 2
    fl_tol_rad: float = ranged(1e-12, gt=0)  # stop when max |wrap(R psi)| <= this (rad)
    fl_max_iterations: int = ranged(20000, ge=1)
    # Spectral: dense eigh up to spectral_dense_max_cameras, else LOBPCG (AMG-preconditioned);
    # "scipy-lobpcg": scipy.sparse.linalg.lobpcg with the same preconditioner and start.
    spectral_solver: Literal["auto", "dense", "lobpcg", "scipy-lobpcg"] = "auto"
    # Leading eigenvector of D^-1/2 H D^-1/2 (True) or of Singer's H as is (False).
    spectral_normalized: bool = True
    spectral_dense_max_cameras: int = ranged(2000, ge=0)  # cameras (count)
    # LOBPCG stops at ||M z - lambda z|| / |lambda| <= spectral_tol (unit z, dimensionless):
    # 1e-13 (rounding floor ~2e-14) gives the exact eigenvector's W to 0.1 % on a 300^2
    # grid (1e-12: 1 % off, 1e-10: 5x), its phases sit in entries ~1e-12 (results README).
    spectral_tol: float = ranged(1e-13, gt=0, lt=1)
    # LOBPCG iterations (count); 761 seen at 200^2, pi/32.
    spectral_max_iterations: int = ranged(2000, ge=1)
    # LOBPCG block (vectors); 1 was fastest here (results README).
    spectral_block_size: int = ranged(1, ge=1)
    spectral_seed: int = ranged(0, ge=0)  # seed of the random block columns beyond the first
    # LOBPCG basis: the measurements as given ("none"), or gauge-transformed by the Minimal
    # cycles estimate (the same eigenproblem, fewer iterations, runs that estimator first).
    spectral_gauge: Literal["none", "minimal-cycles"] = "none"
    # AMG preconditioner of (1 + shift) lambda_bound I - M (dimensionless, > 0).
    spectral_amg_shift: float = ranged(1e-3, gt=0)
    # Gauss-Seidel sweeps relaxing the AMG near-null candidate D^1/2 1 towards the phases of
    # M (count; pyamg's default 4 took 236 LOBPCG iterations on the 10^6 grid, 32 took 139).
    spectral_amg_candidate_sweeps: int = ranged(32, ge=0)
    # Per-camera yaw std: exact diag(L_w^-1), an effective-resistance sketch with
    # yaw_std_probes random probes (relative error ~ sqrt(2 / probes) on the variance), or
    # none; "auto": exact up to yaw_std_exact_max_cameras, sketch up to
    # yaw_std_sketch_max_cameras, else none.
    yaw_std: Literal["auto", "exact", "sketch", "none"] = "auto"
    yaw_std_exact_max_cameras: int = ranged(3000, ge=0)
    yaw_std_sketch_max_cameras: int = ranged(50000, ge=0)
    yaw_std_probes: int = ranged(64, ge=1)
    yaw_std_seed: int = ranged(0, ge=0)  # seed of the sketch's random probes
    # BLAS threads inside the solvers (count); 1 avoids multi-threaded BLAS spin-waiting on a
    # busy machine (pyamg's setup ran 7x slower with 2 threads there); None: library default.
    blas_threads: int | None = ranged(1, ge=1, le=MAX_WORKERS)
    # Robust estimator (pipeline/so2/robust.py). Thresholds in noise sigmas (dimensionless),
    # the noise scale estimated from the cycle closures. Clean / ambiguous cycles and large
    # residuals: Bonferroni thresholds Phi^-1(1 - robust_alpha / (2 count)) over the cycles or
    # edges, at least robust_clean_sigmas / robust_reject_sigmas.
    robust_alpha: float = ranged(0.01, gt=0, lt=1)
    robust_clean_sigmas: float = ranged(3.5, gt=0)
    robust_reject_sigmas: float = ranged(3.5, gt=0)
    # The clean path also needs the closures' EM clean-cycle share at least this (fraction).
    robust_clean_share: float = ranged(0.9, gt=0, le=1)
    # Cycle votes: a cycle closing beyond this many sigmas votes against its edges.
    robust_cycle_sigmas: float = ranged(3.0, gt=0)
    # Fewer cycles than this: the weights are taken as exact inverse variances (scale 1).
    robust_min_cycles: int = ranged(8, ge=0)
    # Floor of the noise scale (rad): noise-free data would give 0.
    robust_min_scale_rad: float = ranged(1e-6, gt=0)
    robust_max_rounds: int = ranged(10, ge=1)  # cycle-vote rounds and residual-test rounds (count)
    # Robust step C (outlier path only): truncated least squares at this many sigmas (an edge
    # beyond it is rejected), by IRLS with K re-derived per step, plain and by graduated
    # non-convexity (threshold shrunk by robust_gnc_factor per level from "every edge in").
    robust_tls_sigmas: float = ranged(2.5, gt=0)
    robust_gnc_factor: float = ranged(1.4, gt=1)
    robust_tls_max_iterations: int = ranged(30, ge=1)  # step C solves per TLS level (count)
    robust_descent_max_iterations: int = ranged(50, ge=1)  # step C solves per V descent (count)
    # The spectral candidate of the joint K decision up to this many cameras (count).
    robust_spectral_max_cameras: int = ranged(2000, ge=0)
    # K-class certificate (pipeline/so2/certificate.py): assumes |eps_e| <= certificate_sigmas
    # sigma_e on every used edge (dimensionless); skipped above certificate_max_cameras.
    certificate_sigmas: float = ranged(3.0, gt=0)
    # With relative weights the sigmas come from an estimated noise scale, which can be too
    # small: the bound takes its upper confidence limit at this level (fraction).
    certificate_confidence: float = ranged(0.99, gt=0, lt=1)
    certificate_max_cameras: int = ranged(200000, ge=0)


# --- measurements: validating relative-yaw files (pipeline/graph/build.py) -----------


@dataclass(frozen=True)
class MeasurementsConfig(_CheckedSection):
    """Checks and merging applied when a measurement graph is built from a file."""

    # Duplicate / reversed edges of one camera pair: merge them (weighted circular mean,
    # weights add) or refuse the file.
    duplicate_edges: Literal["combine", "error"] = "combine"
    # Rounding slack: eta_rad within [-pi - slack, pi + slack] is accepted (then wrapped).
    angle_slack_rad: float = ranged(1e-9, ge=0, lt=math.pi)
    # Merged edges whose members stray further than this from their mean get a warning note.
    duplicate_spread_warn_deg: float = ranged(10.0, ge=0, le=180)
    # Members whose weighted mean resultant length is below this have no defined mean
    # (e.g. two equal-weight edges 180 deg apart): refused as degenerate.
    duplicate_min_resultant: float = ranged(1e-6, ge=0, le=1)
    # What the weights of a measurements file mean for yaw_sigma_deg: "relative" (inverse
    # variances up to a common scale: sigmas scaled by the a posteriori variance factor of
    # their component, none on a tree) or "inverse_variance" (exact, in rad^-2).
    weight_scale: Literal["relative", "inverse_variance"] = "relative"
    # Largest ratio of two edge weights in one file: beyond it the least squares cannot
    # resolve the small weights in float64 and the sigmas lose meaning (a weight of 1e300
    # beside weights of 1 gave a sigma of 2e135 deg). Refused, naming the edge.
    max_weight_ratio: float = ranged(1e12, gt=1)


# --- front end: features, matching, verify, report (helper "frontend") ------------------


@dataclass(frozen=True)
class FeaturesConfig(_CheckedSection):
    """Local features (pipeline/frontend/features.py); keypoints are undistorted before geometry."""

    # Detector and descriptor: SIFT (default, float L2), ORB or AKAZE (binary, Hamming).
    detector: Literal["sift", "orb", "akaze"] = "sift"
    # Most keypoints kept per image, strongest first (0: no limit).
    max_features: int = ranged(4000, ge=0)
    # SIFT: contrast threshold (OpenCV default 0.04; lower finds more on smooth renders).
    sift_contrast_threshold: float = ranged(0.02, ge=0)
    # SIFT on low texture: an image with fewer keypoints than this is detected again at
    # sift_min_contrast_threshold and keeps its strongest this many (0: never). Textureless
    # objects give 70-140 keypoints at 0.02 and rings of them fall apart (configs/README.md).
    sift_min_features: int = ranged(500, ge=0)
    # SIFT: the lowest contrast threshold of that second detection.
    sift_min_contrast_threshold: float = ranged(0.005, ge=0)
    # SIFT: edge threshold (OpenCV default 10).
    sift_edge_threshold: float = ranged(10.0, gt=0)
    # SIFT: Gaussian sigma of the first octave, px (OpenCV default 1.6).
    sift_sigma_px: float = ranged(1.6, gt=0)
    # SIFT: exact first-octave upscaling (OpenCV's default is 0.25 px off; features.py).
    sift_precise_upscale: bool = True
    # SIFT: RootSIFT (L1 normalise, square root) before L2 matching (Arandjelovic 2012).
    root_sift: bool = True
    # ORB: pyramid scale factor between levels.
    orb_scale_factor: float = ranged(1.2, gt=1)
    # ORB: number of pyramid levels.
    orb_levels: int = ranged(8, ge=1)
    # AKAZE: detector response threshold.
    akaze_threshold: float = ranged(0.001, gt=0)
    # Threads detecting features of images in parallel (0: one per CPU); does not change
    # the features (and is not part of their store key).
    workers: int = ranged(0, ge=0, le=MAX_WORKERS)
    # Two images whose 32 x 24 thumbnails differ by at most this RMS (grey levels) are one
    # image given to two cameras: both are left out (pipeline/frontend/duplicates.py;
    # identical files always are). 0: identical files only. Not part of the store key.
    duplicate_max_rms_grey: float = ranged(2.0, ge=0, le=255)


@dataclass(frozen=True)
class MatchingConfig(_CheckedSection):
    """Pair selection and descriptor matching (pipeline/frontend/matching.py)."""

    # Lowe's ratio test: best / second-best descriptor distance below this.
    ratio: float = ranged(0.8, gt=0, le=1)
    # Keep a match only if it is also the best match in the reverse direction.
    mutual: bool = True
    # SIFT matcher, both exact brute force with the same matches (matching.py): "blas"
    # (blocked BLAS product and a compiled scan; 15x faster) or "opencv" (cv2.BFMatcher).
    matcher: Literal["blas", "opencv"] = "blas"
    # Threads matching pairs in parallel (0: one per CPU); does not change the matches.
    workers: int = ranged(0, ge=0, le=MAX_WORKERS)
    # Up to this many cameras every pair is matched; above, pairs come from retrieval.
    all_pairs_max_cameras: int = ranged(40, ge=0)
    # Retrieval: candidate partners per image (top-k by bag-of-words similarity).
    retrieval_top_k: int = ranged(10, ge=1)
    # Retrieval: visual words of the k-means vocabulary built on the dataset itself.
    vocabulary_size: int = ranged(256, ge=2)
    # Retrieval: descriptors sampled (over all images) to build the vocabulary.
    vocabulary_sample: int = ranged(40000, ge=1)
    # Retrieval: seed of the vocabulary's sampling and k-means initialisation.
    vocabulary_seed: int = ranged(0, ge=0)
    # Retrieval: rounds of pair expansion (pipeline/frontend/pair_expansion.py) after the
    # first matching, each proposing pairs from the pairs the prefilter passed. 0: off.
    expansion_rounds: int = ranged(4, ge=0)
    # Expansion: a camera with fewer overlapping partners is paired with their partners.
    expansion_min_partners: int = ranged(4, ge=0)
    # Expansion: a camera outside the largest overlapping piece is paired with this many
    # of its most similar cameras in the other pieces.
    expansion_bridge_top_k: int = ranged(5, ge=0)
    # Pairs with fewer matches are not sent to two-view geometry (dropped, reason recorded).
    min_matches: int = ranged(20, ge=0)
    # Prefilter before two-view geometry: a fundamental matrix by OpenCV's USAC/MAGSAC on
    # the undistorted matches; pairs with fewer than verify.min_inliers inliers are dropped
    # (a hopeless pair costs the gravity-aware RANSAC its full iteration budget). 0: off.
    prefilter_threshold_px: float = ranged(3.0, ge=0)
    # Prefilter: RANSAC confidence and iteration cap.
    prefilter_confidence: float = ranged(0.999, gt=0, lt=1)
    prefilter_max_iterations: int = ranged(1000, ge=1)
    # Prefilter model (issue 9): "gravity" (upright 3-point RANSAC, no refinement:
    # pipeline/frontend/gravity_prefilter.py) for pairs whose combined gravity sigma is at
    # most prefilter_gravity_max_sigma_deg, else the fundamental matrix; "fundamental": always F.
    prefilter_model: Literal["gravity", "fundamental"] = "gravity"
    prefilter_gravity_max_sigma_deg: float = ranged(2.0, ge=0, le=45)


@dataclass(frozen=True)
class VerifyConfig(_CheckedSection):
    """Edge verification before the SO(2) estimator (pipeline/verify/edges.py)."""

    # Fewest RANSAC inliers an edge of camnet calibrate needs, checked twice: by the
    # fundamental-matrix prefilter before two-view geometry (skips hopeless pairs) and on
    # the route's own inliers. Stricter than two_view.min_inliers (the estimator's floor).
    min_inliers: int = ranged(30, ge=0)
    # Lowest inlier ratio (inliers / matches) an edge needs.
    min_inlier_ratio: float = ranged(0.2, ge=0, le=1)
    # Lowest fraction of inliers triangulated in front of both cameras.
    min_cheirality_ratio: float = ranged(0.9, ge=0, le=1)
    # Largest residual tilt of M = G_u R_vu G_v^T away from a rotation about z, deg ...
    max_residual_tilt_deg: float = ranged(2.0, ge=0, le=180)
    # ... raised to this many combined gravity sigmas of the pair when gravity is inexact.
    residual_tilt_sigma_factor: float = ranged(5.0, ge=0)
    # Largest standard deviation of eta an edge may have, deg. Wide: with inexact gravity
    # and two_view.prior_sigma_from_given_fit on, a narrow-view pair's sigma is bounded
    # below by the given gravity's fit (two_view/upright.py U5), 7-13 deg on
    # configs/object_ring_48.yaml for errors up to 8 deg; such edges still tie the cameras
    # for the SO(2) estimate, at low weight. Measured there with 0.5 deg of gravity error,
    # refined RMS 0.057 deg at 20 (0.078 at 10, all of the first 8 cameras' edges but 6
    # dropped); the real sets' edges are the same at 2 and 20.
    max_eta_sigma_deg: float = ranged(20.0, gt=0)
    # Check that short cycles close near a multiple of 2 pi (required: see issue 5 traps).
    cycle_check: bool = True
    # Longest cycle (in edges) searched through each edge.
    max_cycle_length: int = ranged(6, ge=3)
    # A cycle is inconsistent if |wrap(sum of signed etas)| exceeds this, deg ...
    cycle_tolerance_deg: float = ranged(0.5, ge=0, lt=180)
    # ... or this many standard deviations of the sum (from the edges' eta sigmas), if larger.
    cycle_sigma_factor: float = ranged(5.0, ge=0)
    # After the SO(2) estimate, the edge with the largest |residual| / eta_sigma is dropped
    # (and the estimate redone) while that ratio exceeds this ...
    residual_sigma_factor: float = ranged(5.0, gt=0)
    # ... and its |residual| exceeds this, deg (sigmas of sharp pairs are optimistic).
    residual_floor_deg: float = ranged(0.1, ge=0)
    # Most edges the residual check may drop (then it stops, with a note).
    max_residual_drops: int = ranged(20, ge=0)
    # Honest eta sigmas (issue 9; pipeline/verify/error_floor.py): estimate the error floor of
    # photographs from how the short cycles close, added in quadrature to every edge.
    error_floor: bool = True
    # Fewest short cycles for the floor estimate (fewer: error_floor_default_deg is used).
    error_floor_min_cycles: int = ranged(3, ge=1)
    error_floor_default_deg: float = ranged(0.0, ge=0, le=90)
    # Drop a pair whose yaw profile puts more than this probability outside the basin of
    # the estimate (another yaw explains the matches almost as well).
    ambiguity_max_mass: float = ranged(0.1, ge=0, le=1)
    # Offsets closer than this to the estimate count as its own basin, deg.
    ambiguity_min_separation_deg: float = ranged(1.0, ge=0, le=180)


@dataclass(frozen=True)
class ReportConfig(_CheckedSection):
    """Report, result files and plots (pipeline/io/report.py, pipeline/io/plots.py)."""

    # Write the PNG plots (top-down map, measurement graph, error per camera).
    plots: bool = True
    # Dots per inch of the PNG plots.
    plot_dpi: int = ranged(110, ge=MIN_PLOT_DPI, le=MAX_PLOT_DPI)


@dataclass(frozen=True)
class RefineConfig(_CheckedSection):
    """Multi-view refinement after the SO(2) estimate (pipeline/refine/, stage refine)."""

    # "ba": tracks, known-rotation positions, gravity-constrained bundle adjustment; "none": skip.
    method: Literal["ba", "none"] = "ba"
    # Sampson distance under the pair's two-view pose for a match to enter the tracks (px).
    inlier_threshold_px: float = ranged(2.0, gt=0)
    # Tracks whose rays (two-step rotations) span less than this are not used (deg).
    min_triangulation_angle_deg: float = ranged(1.0, ge=0, lt=90)
    # Observations with a larger reprojection error are dropped as outliers (px).
    max_reprojection_px: float = ranged(4.0, gt=0)
    # Pixel noise of each track observation in the adjustment: "scale": proportional to
    # its keypoint's size (OpenCV KeyPoint.size) to the power observation_sigma_power,
    # residuals whitened to px at the median keypoint (localisation error grows with the
    # detection scale: Lowe 2004; ORB-SLAM's per-level sigma); "uniform": equal for all.
    # "scale" by default: the residuals grow with the size on every measured set; it is
    # better on the rendered grids and Herz-Jesu-P8 and within noise worse on fountain-P11
    # and squirrel36, whose errors are systematic (pipeline/refine/bundle.py).
    observation_sigma: Literal["scale", "uniform"] = "scale"
    observation_sigma_power: float = ranged(0.5, gt=0, le=2)  # (dimensionless)
    # Move each track's keypoints to one scene point by aligning the patches of its
    # matches (pipeline/refine/keypoint_adjustment.py): patches of (2 r + 1)^2 px, r =
    # keypoint_patch_radius_px (px); each alignment weighed by its own variance against
    # the detections' localisation error keypoint_sigma_px (px). Off by default: it
    # takes the textured ring's refined yaws 0.0491 -> 0.0384 deg (seeds 0-3; COLMAP
    # 0.0503) and squirrel36 0.175 -> 0.169, but the Strecha sets 0.0072 -> 0.0079 and
    # 0.0219 -> 0.0242, and the jackknife, which the keypoints' track-shared errors had
    # raised, no longer covers the low-texture ring's cameras (seed 6: 2 -> 9 cameras
    # more than 1 deg off beyond 3 sigma) (benchmarks/results/README.md,
    # real_keypoint_adjustment/).
    keypoint_adjustment: bool = False
    keypoint_patch_radius_px: int = ranged(7, ge=2, le=20)
    keypoint_sigma_px: float = ranged(0.5, gt=0, le=5)
    huber_px: float = ranged(1.0, ge=0)  # Huber threshold of the robust loss (px; 0: squares)
    pixel_sigma_px: float = ranged(1.0, gt=0)  # pixel noise assumed by the gravity prior (px)
    max_iterations: int = ranged(15, ge=1)  # Levenberg-Marquardt iterations (count)
    # Every adjustment stops early when an undamped step moved the cameras by less than
    # this many of their own sigmas (chi-square norm in the reduced camera system; the
    # points keep creeping in the Huber tail, the cameras are done): configs/grid_5x5.yaml
    # 15 -> 4 iterations, its yaws within 0.006 sigma of 60 iterations' (pipeline/refine/
    # bundle.py BundleOptions). 0: off (sigma).
    camera_step_sigmas: float = ranged(0.01, ge=0, le=1)
    min_tracks: int = ranged(20, ge=1)  # fewer usable tracks in a component: rejected (count)
    # A camera with fewer observations keeps its two-step yaw (count).
    min_camera_observations: int = ranged(20, ge=0)
    # A refined yaw further than this from the two-step one: refinement rejected, a guard
    # against divergence (deg). Not tighter: on configs/object_ring_48.yaml the adjustment
    # moves yaws by up to 7.6 deg, from 2.32 to 0.079 deg RMS.
    max_yaw_change_deg: float = ranged(30.0, gt=0, le=180)
    # Half-width of the ground layer, as a fraction of the camera height (dimensionless).
    ground_tolerance: float = ranged(0.01, gt=0, lt=1)
    # Levenberg-Marquardt iterations of the screening adjustments: with the two-step yaws
    # held (outliers, the two-step figures) and the first full one before the second
    # outlier pass (count).
    screening_iterations: int = ranged(5, ge=1)
    # After a first full adjustment, adjust again with Huber at this many robust sigmas of
    # the residuals (median of the norms / sqrt(2 ln 2)), if tighter than huber_px (0: one
    # adjustment at huber_px) (dimensionless).
    final_huber_sigmas: float = ranged(1.5, ge=0)
    # The final adjustment is kept only when it moves the yaws beyond the noise of the
    # first one: chi-square of the change in its covariance above the 1 - alpha quantile
    # (pipeline.refine.network.final_pass_test) (probability).
    final_pass_alpha: float = ranged(0.01, gt=0, lt=1)
    # The given gravity in the adjustment: "estimate" refines every camera's gravity with a
    # prior whose sigma is estimated from the images (variance components; stated
    # gravity_sigma_deg values are relative weights, cameras stated exact stay fixed when
    # others are not); "given": the cameras file's sigmas as they are (0: fixed).
    gravity_prior: Literal["estimate", "given"] = "estimate"
    # Rounds of that estimate (count) and its start when cameras.yaml states no sigma (deg).
    gravity_vce_iterations: int = ranged(8, ge=1)
    gravity_sigma_start_deg: float = ranged(0.5, gt=0, le=10)
    # The adjustment with the gravity refined is kept only when it moves the yaws beyond
    # the noise of the one with the given gravity (chi-square test, as final_pass_alpha)
    # (probability).
    gravity_test_alpha: float = ranged(0.01, gt=0, lt=1)
    # The focal lengths in the adjustment: "estimate" scales every camera's fx, fy by one
    # factor from the images (self-calibration), "fixed" keeps cameras.yaml's. The scaled
    # solution is kept only when it moves the yaws beyond the noise of the given one.
    focal: Literal["estimate", "fixed"] = "estimate"
    # Largest change of that scale (fraction) and the test's level (probability).
    focal_max_change: float = ranged(0.2, gt=0, lt=0.9)
    # A smaller change is not applied, significant or not: on photographs the images' own
    # systematic errors pull the scale by 0.05-0.15 % (fountain-P11 x0.99943, Herz-Jesu-P8
    # x0.99847, the latter "significant" and 0.0086 -> 0.0097 deg RMS against the truth);
    # squirrel36's intrinsics are 6.3 % off (x0.937, 0.221 -> 0.171 deg) (fraction).
    focal_min_change: float = ranged(0.01, ge=0, lt=0.9)
    # Cameras the SO(2) stage left out (no verified edge) are resected into the largest
    # refined component from their matches to its points, and the component is refined
    # again with them (pipeline/refine/resection.py).
    register_cameras: bool = True
    # Agreeing 2D-3D correspondences a resected camera needs (pipeline/refine/resection.py;
    # its yaw is then adjusted with the others only if it has min_camera_observations).
    register_min_inliers: int = ranged(20, ge=4)
    # The other components too: each one whose resected cameras agree on one yaw offset
    # (within merge_tolerance_deg) joins the largest with all its cameras, and the union is
    # refined (pipeline/stages/refine.py, "Merging components"); up to merge_rounds rounds.
    merge_components: bool = True
    merge_tolerance_deg: float = ranged(2.0, gt=0, le=30)
    merge_rounds: int = ranged(12, ge=1, le=100)
    # Each refined camera is resected (within 15 deg of its yaw) against the points other
    # cameras place; where that is more than merge_tolerance_deg off (a wrong two-view
    # yaw it inherited), the component is refined again from there and kept when that is
    # no worse (pipeline/stages/refine.py, _reseat). Where only the full-circle resection
    # finds that yaw, the camera and the cameras tied to the rest through it alone are
    # turned together by it and kept there when the truncated cost is lower by
    # AMBIGUITY_DCHI2 (_move_block; twelfth session: the low-texture ring at seed 3, 1.98 ->
    # 0.79 deg, two cameras off by more than 1 deg with sigmas that did not cover them ->
    # none).
    reseat_cameras: bool = True
    # Rounds of that check, until nothing moves.
    reseat_rounds: int = ranged(3, ge=1, le=20)
    # In each round, the stored matches of the grown component's pairs that gave no
    # verified inliers are checked against the refined poses (inlier_threshold_px Sampson)
    # and kept as tracks when guided_min_matches pass (pipeline/stages/refine.py). Off: it
    # did not pay where measured (configs/grid_10x10.yaml: 8 matches of 1 pair, the same
    # yaws, the refine stage 7 s longer; a low-texture 48-view object ring: no change).
    guided_matching: bool = False
    guided_min_matches: int = ranged(8, ge=2)
    focal_test_alpha: float = ranged(0.01, gt=0, lt=1)
    # Covisible pairs (pipeline/stages/refine.py): the pairs of each accepted component
    # without verified inliers (never matched, or dropped upstream) whose cameras share at least
    # covisible_min_points of its points (through other cameras' tracks) are matched after
    # the other steps; the matches within inlier_threshold_px (Sampson) of the refined
    # epipolar geometry that join or extend tracks without making one contradictory are
    # added, and the component is refined again, when they come to covisible_min_fraction
    # of its observations or more. Measured (ninth session, refine stage rerun):
    # object_ring_48 0.0574 -> 0.0475 deg with gravity stated, 0.0614 -> 0.0630 without;
    # the low-texture ring 0.257 -> 0.281, 0.391 -> 0.314, 0.345 -> 0.291, 0.431 -> 0.297
    # deg; the refine stage 0.5-5 s longer. Sets matched all-pairs have none. With the
    # dropped pairs too (eleventh session): 0.0498 -> 0.0479 and 0.0599 -> 0.0509; the
    # low-texture ring 0.291 -> 0.288, 0.281 -> 0.274, 0.314 -> 0.290; the shared real
    # sets unchanged (their additions under covisible_min_fraction). A pair matched and
    # dropped upstream is a candidate whatever its cameras share (twelfth session): on
    # object_ring_48 at seed 3 the SO(2) estimate dropped all 14 edges across one cut of
    # the ring, no point was shared across it, and the yaws went 0.197 -> 0.056 deg; the
    # other 16 stored sets (rings, shared real sets, grids) unchanged.
    covisible_pairs: bool = True
    covisible_min_points: int = ranged(15, ge=1)  # points two cameras share (count)
    covisible_min_fraction: float = ranged(0.02, ge=0, le=1)  # of the observations
    # A pair the front end matched but dropped (two-view or verify) comes back only with
    # this many matches on the refined epipolar geometry (count; verify.min_inliers'
    # default): on grid_5x5 and grid_10x10 such pairs have 0-29 of 50-90 and took the yaws
    # from 0.0048 to 0.0053 and 0.0504 to 0.0562 deg when taken at guided_min_matches;
    # on object_ring_48 without its sigma they have 109-577 of 121-585.
    covisible_dropped_min_matches: int = ranged(30, ge=2)
    # Add the focal lengths' share to the refined yaws' variances: each camera's focal
    # sigma (cameras.yaml focal_sigma_percent, else two_view.focal_sigma_percent) carried
    # through the adjustment (pipeline/refine/network.py focal_share_sigma). Off by
    # default: with the 2 % taken where cameras.yaml is silent it adds 0.44 / 0.33 deg RMS
    # to Herz-Jesu-P8's / fountain-P11's yaw sigmas (camera z RMS 1.89 -> 0.03, 10.4 ->
    # 0.15: their calibrations are far better than 2 %), 0.10 deg to squirrel36's (1.96 ->
    # 1.45), and only 0.03 deg on the low-texture ring at seed 6, whose uncovered cameras
    # it leaves uncovered (seventeenth session). State focal_sigma_percent to use it.
    focal_share: bool = False
    # Groups of tracks of the delete-a-group jackknife that scales the refined yaws'
    # covariance when the tracks move the yaws more than it says (pipeline/refine/
    # jackknife.py); 0: the bundle adjustment's covariance as it is.
    sigma_jackknife_groups: int = ranged(8, ge=0, le=64)
    # Levenberg-Marquardt iterations of each delete-a-group adjustment (warm-started).
    sigma_jackknife_iterations: int = ranged(5, ge=1, le=100)
    # Threads re-solving the jackknife's groups in parallel (0: one per CPU); does not
    # change the results.
    workers: int = ranged(0, ge=0, le=MAX_WORKERS)
    blas_threads: int | None = ranged(1, ge=1, le=MAX_WORKERS)  # BLAS threads (None: no cap)
    colmap_export: bool = True  # write OUT/colmap/{cameras,images,points3D}.txt


# --- two_view: two-view geometry and yaw measurements (pipeline/two_view/route.py) ------------


@dataclass(frozen=True)
class TwoViewConfig(_CheckedSection):
    """Options of the two-view routes (issue 5, stage 3; pipeline/two_view/route.py)."""

    # Route: gravity-aware upright solver (default), OpenCV five-point, or eight-point (eq. 8).
    route: Literal["upright", "five-point", "eight-point"] = "upright"
    # Processes estimating pairs in parallel (0: one per CPU), used when at least
    # parallel_min_pairs pairs are to be computed and the first few of them, timed in this
    # process, predict at least parallel_min_seconds for the rest (starting the processes
    # costs 1-1.5 s here: 50 pairs of fountain-P11 took 0.9-1.6 s inline, 2.5-2.9 s in
    # two processes); does not change the results (and is not part of their store key).
    workers: int = ranged(0, ge=0, le=MAX_WORKERS)
    parallel_min_pairs: int = ranged(48, ge=1)
    parallel_min_seconds: float = ranged(4.0, ge=0)
    # RANSAC inlier threshold on the Sampson error, in pixels.
    ransac_threshold_px: float = ranged(1.5, gt=0)
    # RANSAC confidence of having drawn one all-inlier sample.
    ransac_confidence: float = ranged(0.9999, gt=0, lt=1)
    # Hard caps on RANSAC iterations.
    ransac_max_iterations: int = ranged(2000, ge=1)
    ransac_min_iterations: int = ranged(20, ge=0)
    # Seed of the RANSAC sampler (deterministic runs).
    seed: int = ranged(0, ge=0)
    # Upright route: minimal samples solved and scored together (vectorised).
    ransac_batch_size: int = ranged(8, ge=1)
    # Fewest matches to attempt a pair.
    min_matches: int = ranged(15, ge=0)
    # Fewest final inliers for estimate_relative_yaw to return a yaw at all (info.ok): the
    # two-view estimator's own floor, for every caller (API, bench two-view). camnet
    # calibrate gates its edges by the stricter verify.min_inliers (fundamental-matrix
    # prefilter, then verify), so a pair with 15-29 inliers gets a yaw here and is dropped
    # in verify, with that reason.
    min_inliers: int = ranged(15, ge=0)
    # Keep an upright hypothesis only if its sample triangulates in front (the +/-pi flip).
    sample_cheirality: bool = True
    # Polish the five-point pose on the Sampson error of its inliers (LM).
    five_point_refine: bool = True
    # Eight-point route: score each hypothesis as its rank-2 estimate ("rank2", issue 5's
    # wording) or after projecting it onto the essential space ("essential"); either way
    # the winners seed a refined essential matrix (pipeline.two_view.essential, eight-point route).
    eight_point_score: Literal["rank2", "essential"] = "rank2"
    # Eight-point samples solved and scored together (vectorised).
    eight_point_batch_size: int = ranged(128, ge=1)
    # Eight-point RANSAC bail-out test: size of the preview subset (0: off), bound in sigmas.
    eight_point_preview_points: int = ranged(64, ge=0)
    eight_point_preview_z: float = ranged(3.0, gt=0)
    # Local optimisation of each new best eight-point hypothesis: rounds of (LM on the
    # Sampson error of its inliers, re-select), and LM iterations per round.
    eight_point_lo_rounds: int = ranged(2, ge=0)
    eight_point_lo_max_iterations: int = ranged(10, ge=0)
    # Least-squares eight-point refits of the RANSAC winner on its inliers.
    eight_point_refit_rounds: int = ranged(3, ge=0)
    # Polish the eight-point pose on the Sampson error of its inliers (LM), re-selecting
    # the inliers among all matches between rounds (Hartley-Zisserman Algorithm 11.4).
    eight_point_refine: bool = True
    eight_point_refine_rounds: int = ranged(5, ge=0)
    # Gauss-Newton / Levenberg-Marquardt refinement on the Sampson error.
    refine_max_iterations: int = ranged(30, ge=0)
    # Stop when the relative cost decrease is below this.
    refine_tolerance: float = ranged(1e-10, ge=0, lt=1)
    # Gravity noise (rad) below which gravity is treated as exact (upright model only).
    exact_gravity_sigma_rad: float = ranged(1e-9, ge=0)
    # Inlier threshold inflation of the upright RANSAC with inexact gravity: threshold +=
    # this * f_px * sigma_rad. Off (0) by default: at narrow fields of view f * sigma is tens
    # of pixels (34 px on configs/object_ring_lowtex_48.yaml at 0.5 deg), nearly every
    # match fits any model, and RANSAC picks the no-turn solution; the gravity-prior
    # refinement after it re-selects the inliers among all matches anyway.
    gravity_threshold_factor: float = ranged(0.0, ge=0)
    # Smallest gravity sigma (rad) used in the prior when the other camera's is larger.
    gravity_sigma_floor_rad: float = ranged(1e-5, gt=0)
    # Inexact gravity: eta from the gravity re-estimated with the pose only if the images,
    # with the focal lengths' scale left free, know the relative tilt to below this many
    # prior sigmas (kappa, two_view/upright.py eq. U4); else eta from the given gravity,
    # its variance plus the gravity's share. 0: always the given gravity. Off by default
    # (1e6): on configs/object_ring_48.yaml's first 8 cameras (8 deg field of view, gravity
    # 0.5 deg off and stated so, focal 2 % off) a ratio of 1 gave 8 kept edges and a
    # refined RMS of 15.8 deg against 0.019 deg off; on squirrel36 with its gravity stated
    # 0.3 deg it gave a two-step RMS of 0.76 deg against 5.74 (the refinement estimates the
    # gravity's sigma itself: refine.gravity_prior).
    tilt_information_ratio_max: float = ranged(1e6, ge=0)
    # Inexact gravity, eta from the gravity-prior estimate: raise its variance to at least
    # that of the given gravity's fit plus the gravity's share (two_view/upright.py eq. U5),
    # on the pairs the yaw starts below did not search (too few inliers). Where they did,
    # the prior's covariance is the true basin's and the bound was conservative (on
    # configs/object_ring_48.yaml, 0.5 deg of gravity error, std of z 0.25 with it); what
    # it covered on photographs is the focal lengths' share (focal_sigma_percent).
    prior_sigma_from_given_fit: bool = True
    # Relative sigma of the focal lengths, percent, for cameras whose cameras.yaml does not
    # state focal_sigma_percent, in its share of var(eta) (two_view/upright.py eq. U7); where
    # a pair's images tell the focal length, the share follows them instead. The shared real sets'
    # pairs put their calibrations' focal lengths 0.2 % (fountain-P11, Herz-Jesu-P8) and
    # 5-6 % (squirrel36) off; with 2 % the std of the kept edges' z went 2.93 -> 0.82 on
    # fountain-P11, 2.62 -> 1.82 on squirrel36 (exact gravity, stored matches).
    focal_sigma_percent: float = ranged(2.0, ge=0, le=50)
    # Inexact gravity: the gravity-prior refinement also runs from starts turned by
    # +-k * gravity_yaw_start_step_deg about the vertical (k = 1 .. gravity_yaw_starts; 0:
    # off), and the cheapest by the MAP cost is kept where it beats the first by
    # gravity_yaw_start_min_dchi2 (two_view/upright.py eq. U6). The given gravity's fit,
    # RANSAC's seed, can sit 8-24 deg off on narrow views (the eta-tilt valley, U5) and the
    # refinement stays in that basin: on configs/object_ring_48.yaml with 0.5 deg of gravity
    # error 14 of 274 kept pairs, every one cheaper by 45-267 from a start 4-16 deg away
    # (at seeds 2 and 5 one pair each, 9 deg off, by 19 and 24: hence 10, not 25; the
    # low-texture ring's moves by 7-9 went either way).
    gravity_yaw_starts: int = ranged(4, ge=0, le=90)
    gravity_yaw_start_step_deg: float = ranged(4.0, gt=0, le=90)
    gravity_yaw_start_min_dchi2: float = ranged(10.0, ge=0)
    # ... on pairs with at least this many inliers. The moved pairs of the low-texture
    # rings at 0.5 deg (17-85 inliers, seeds 2, 3, 7) went the wrong way in 15 of 26 (seed
    # 3 refined 0.79 -> 3.49 deg), grid_5x5's (25-70) in 2 of 4; the 48-view ring's
    # (364-611) in 1 of 15, by 0.4 deg, the others from 8-24 deg off to within 2.7.
    gravity_yaw_start_min_inliers: int = ranged(150, ge=0)
    # Lower bound of the pixel noise estimated from the inlier residuals, in pixels.
    min_pixel_sigma_px: float = ranged(0.05, gt=0)
    # Competing hypotheses (issue 9; pipeline/two_view/ambiguity.py): profile of the robust
    # cost over yaw offsets up to +-ambiguity_range_deg, every ambiguity_step_deg (1 deg:
    # at 0.5 the profiles were about half the two-view stage's time, 9.3 against 5.1 s on
    # configs/object_ring_lowtex_48.yaml, for the same refined yaws on the shared sets).
    # 30 deg: the low-texture ring's cam_34-cam_37 at seed 2 had its true pose 26 deg from
    # the estimate, and the profile (searched) falling to dchi2 2 at -30 deg.
    ambiguity_check: bool = True
    ambiguity_range_deg: float = ranged(30.0, gt=0, le=180)
    ambiguity_step_deg: float = ranged(1.0, gt=0, le=90)
    # ... on at most this many matches (an even subsample; its costs scaled to all).
    ambiguity_max_points: int = ranged(500, ge=8)
    # Two-match translations tried at each offset besides following the path from the
    # estimate (pipeline/two_view/ambiguity.py, yaw_profile; 0: the path only). 24: a
    # profile of 500 matches 1.3 -> 3.8 ms on one core; the low-texture ring's two-view
    # stage (seed 2, 244 pairs) 2.05-2.42 s with and without, within the machine's noise.
    ambiguity_search_samples: int = ranged(24, ge=0, le=10000)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.ransac_min_iterations > self.ransac_max_iterations:
            raise ConfigError(
                f"config.two_view.ransac_min_iterations = {self.ransac_min_iterations} is above "
                f"two_view.ransac_max_iterations = {self.ransac_max_iterations}"
            )


# --- the whole config -------------------------------------------------------------


@dataclass(frozen=True)
class CamnetConfig:
    """Every stage's options; the effective config is written next to each result."""

    so2: SO2Config = field(default_factory=SO2Config)
    two_view: TwoViewConfig = field(default_factory=TwoViewConfig)
    measurements: MeasurementsConfig = field(default_factory=MeasurementsConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    report: ReportConfig = field(default_factory=ReportConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)


#: Section name of each config dataclass (for messages).
_SECTION_NAMES = {
    typing.get_type_hints(CamnetConfig)[f.name]: f.name for f in dataclasses.fields(CamnetConfig)
}


# --- machinery ---------------------------------------------------------------------


#: A number in exponent form without a dot (``1e9``, ``-2E-3``), which YAML 1.1 reads as text.
_YAML11_EXPONENT = re.compile(r"[-+]?[0-9]+[eE][-+]?[0-9]+")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in canonical form."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(
            _coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if dataclasses.is_dataclass(tp):
        return from_mapping(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and _YAML11_EXPONENT.fullmatch(value.strip()):
            value = float(value)  # YAML 1.1 reads 1e9 (no dot) as a string
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config annotation {tp!r} at {where}")


def from_mapping(cls: type, data: Any, where: str = "config") -> Any:
    """Build the dataclass ``cls`` from a mapping, refusing unknown keys.

    Parameters
    ----------
    cls : dataclass type
    data : mapping or None
        Keys are field names; missing keys keep their defaults.
    where : str
        Prefix of error messages: the file name and the key path so far.

    Raises
    ------
    ConfigError
        On an unknown key (the message lists the allowed keys) or a bad value.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of keys, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; allowed keys: {', '.join(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k, v in kwargs.items():
        _check_value(fields[k], v, f"{where}.{k}")
    return cls(**kwargs)


def to_mapping(obj: Any) -> Any:
    """A dataclass as plain dicts and lists (for YAML/JSON output)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_mapping(v) for v in obj]
    return obj


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...]) -> dict:
    """Apply ``section.key=value`` overrides (values parsed as YAML) to a mapping.

    >>> apply_overrides({}, ["so2.method=tree"])
    {'so2': {'method': 'tree'}}
    """
    data = dict(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        path, raw = item.split("=", 1)
        keys = path.strip().split(".")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: value is not valid YAML ({exc})") from None
        node = data
        for k in keys[:-1]:
            child = node.get(k)
            child = dict(child) if isinstance(child, dict) else {}
            node[k] = child
            node = child
        node[keys[-1]] = value
    return data


def load_config(path: str | Path | None = None, overrides=()) -> CamnetConfig:
    """Defaults, then the YAML file at ``path`` (if any), then ``--set`` overrides."""
    data: dict = {}
    where = "config"
    if path is not None:
        path = Path(path)
        where = str(path)
        data = load_yaml_file(path, "config", unreadable=ConfigError, invalid=ConfigError) or {}
    data = apply_overrides(data, list(overrides))
    return from_mapping(CamnetConfig, data, where)


def config_json_schema(cls: type = CamnetConfig) -> dict:
    """JSON Schema (draft 2020-12) of a config dataclass, derived from its fields."""

    def schema_of(tp: Any) -> dict:
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if origin in (typing.Union, types.UnionType):
            return {"anyOf": [schema_of(a) for a in args]}
        if tp is type(None):
            return {"type": "null"}
        if origin is Literal:
            return {"enum": list(args)}
        if origin is tuple:
            if len(args) == 2 and args[1] is Ellipsis:
                return {"type": "array", "items": schema_of(args[0])}
            return {
                "type": "array",
                "prefixItems": [schema_of(a) for a in args],
                "minItems": len(args),
                "maxItems": len(args),
            }
        if dataclasses.is_dataclass(tp):
            hints = typing.get_type_hints(tp)
            props = {}
            for f in dataclasses.fields(tp):
                props[f.name] = _with_range(schema_of(hints[f.name]), f.metadata.get("range"))
            return {"type": "object", "additionalProperties": False, "properties": props}
        return {
            bool: {"type": "boolean"},
            int: {"type": "integer"},
            float: {"type": "number"},
            str: {"type": "string"},
        }[tp]

    def _with_range(sub: dict, r: Range | None) -> dict:
        if r is None:
            return sub
        bounds = {}
        if r.lo is not None:
            bounds["exclusiveMinimum" if r.lo_open else "minimum"] = r.lo
        if r.hi is not None:
            bounds["exclusiveMaximum" if r.hi_open else "maximum"] = r.hi
        if "anyOf" in sub:  # an optional number: the bounds apply to the number
            return {
                "anyOf": [{**a, **bounds} if a != {"type": "null"} else a for a in sub["anyOf"]]
            }
        return {**sub, **bounds}

    schema = schema_of(cls)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "camnet config (defaults in pipeline/config.py)"
    return schema
