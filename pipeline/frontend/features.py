"""Stage 1 of the front end: local features per image (issue 5, "Stages" 1).

SIFT (Lowe 2004) is the default, with ORB (Rublee et al. 2011) and AKAZE (Alcantarilla
et al. 2013) selectable, all from OpenCV. Keypoints are detected on the image as
recorded (distorted) and undistorted with the camera's OpenCV model
(``cv2.undistortPoints(..., P=K)``) before any geometry, so the two-view solvers see
ideal pinhole pixels ``u = fx x/z + cx`` (CONVENTIONS.md, "Camera frame and pixels").

Deviation: OpenCV's SIFT upsamples the first octave and, by default, maps the doubled
image back with ``x / 2`` instead of ``(x - 0.5) / 2``, which puts every keypoint
+0.25 px off in u and v (measured here: +0.245, +0.251 px on Gaussian blobs). A shift
common to both views tilts the gravity alignment, so ``sift_precise_upscale`` (default
on) uses OpenCV's ``enable_precise_upscale``; ``tests/pipeline/test_features.py`` pins
keypoint positions to 0.05 px.

The paper (Sec. 7) takes the relative rotations from an essential matrix estimated on
matched image points; this module produces those points.

References
----------
.. [1] D. G. Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 2004.
.. [2] R. Arandjelovic, A. Zisserman, "Three things everyone should know to improve object
   retrieval", CVPR 2012 (RootSIFT).
.. [3] E. Rublee et al., "ORB: an efficient alternative to SIFT or SURF", ICCV 2011.
.. [4] P. F. Alcantarilla, J. Nuevo, A. Bartoli, "Fast explicit diffusion for accelerated
   features in nonlinear scale spaces", BMVC 2013 (AKAZE).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.config import FeaturesConfig, to_mapping
from pipeline.errors import ConfigError, InputError

__all__ = [
    "FEATURES_CODE_VERSION",
    "ImageFeatures",
    "LoadedImage",
    "descriptor_norm",
    "detect_features",
    "feature_settings",
    "load_image",
    "make_detector",
    "undistort_points",
]

logger = logging.getLogger(__name__)

#: Part of the features' store key: bumped when what a stored row holds changes (2: the
#: keypoint sizes added), so rows written before miss and are recomputed, never misread.
FEATURES_CODE_VERSION = 2


@dataclass(frozen=True)
class LoadedImage:
    """A decoded grey image and the hash of its file's bytes.

    Attributes
    ----------
    gray : (H, W) uint8
        Grey levels; row ``v``, column ``u`` (pixel (0, 0) is the top-left centre).
    sha256 : str
        Hex digest of the file's bytes: the store keys features by image content.
    width_px, height_px : int
        Image size.
    """

    gray: np.ndarray
    sha256: str
    width_px: int
    height_px: int


@dataclass(frozen=True)
class ImageFeatures:
    """Keypoints and descriptors of one image.

    Attributes
    ----------
    keypoints_px : (N, 2) float64
        Keypoint positions ``(u, v)`` in the recorded (distorted) image, px.
    descriptors : (N, D) float32 (SIFT, D = 128) or uint8 (ORB D = 32, AKAZE D = 61)
        One row per keypoint, strongest keypoint first.
    detector : str
        ``"sift"``, ``"orb"`` or ``"akaze"``; decides the descriptor distance.
    width_px, height_px : int
        Size of the image the keypoints come from.
    sizes_px : (N,) float64
        OpenCV ``KeyPoint.size`` of each keypoint: the diameter of its neighbourhood in
        the recorded image, px, proportional to the scale it was detected at (SIFT: its
        octave and layer; ORB: its pyramid level; AKAZE: its nonlinear scale). NaN
        where unknown; not given: all NaN.
    """

    keypoints_px: np.ndarray
    descriptors: np.ndarray
    detector: str
    width_px: int
    height_px: int
    sizes_px: np.ndarray | None = None

    def __post_init__(self):
        k = np.asarray(self.keypoints_px)
        d = np.asarray(self.descriptors)
        if k.ndim != 2 or k.shape[1] != 2:
            raise ValueError(f"keypoints_px must have shape (N, 2), got {k.shape}")
        if d.ndim != 2 or d.shape[0] != k.shape[0]:
            raise ValueError(f"descriptors must have shape ({k.shape[0]}, D), got {d.shape}")
        if self.sizes_px is None:
            object.__setattr__(self, "sizes_px", np.full(k.shape[0], np.nan))
        s = np.asarray(self.sizes_px, dtype=np.float64)
        if s.shape != (k.shape[0],):
            raise ValueError(f"sizes_px must have shape ({k.shape[0]},), got {s.shape}")
        object.__setattr__(self, "sizes_px", s)

    @property
    def num_keypoints(self) -> int:
        return int(self.keypoints_px.shape[0])


def descriptor_norm(detector: str) -> int:
    """OpenCV norm for the descriptors of ``detector`` (L2 for SIFT, Hamming otherwise)."""
    return cv2.NORM_L2 if detector == "sift" else cv2.NORM_HAMMING


def load_image(path: str | Path, *, camera_id: str = "?") -> LoadedImage:
    """Read an image file (any format OpenCV decodes) as grey levels.

    Parameters
    ----------
    path : str or Path
        Image file.
    camera_id : str
        The camera the image belongs to, named in error messages.

    Raises
    ------
    InputError
        If the file is missing, unreadable, or not a decodable image; the message
        names the camera and the file.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a broken symlink or a symlink loop" if path.is_symlink() else "does not exist"
        raise InputError(f"camera {camera_id!r}: image file {path} {what}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(
            f"camera {camera_id!r}: image file {path} cannot be read ({exc.strerror})"
        ) from None
    buf = np.frombuffer(data, dtype=np.uint8)
    gray = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
    if gray is None or gray.size == 0:
        raise InputError(
            f"camera {camera_id!r}: image file {path} is corrupt or not an image "
            f"OpenCV can decode ({len(data)} bytes)"
        )
    return LoadedImage(
        gray=gray,
        sha256=hashlib.sha256(data).hexdigest(),
        width_px=int(gray.shape[1]),
        height_px=int(gray.shape[0]),
    )


#: ``FeaturesConfig`` fields that do not change the features (kept out of their store key).
_NOT_IN_KEY = ("workers", "duplicate_max_rms_grey")


def feature_settings(config: FeaturesConfig) -> dict:
    """The settings that decide an image's features: part of the features' store key.

    Every ``FeaturesConfig`` field except the thread count ``workers``.

    Examples
    --------
    >>> s = feature_settings(FeaturesConfig())
    >>> s["detector"], s["max_features"], "workers" in s
    ('sift', 4000, False)
    """
    return {k: v for k, v in to_mapping(config).items() if k not in _NOT_IN_KEY}


#: OpenCV SIFT's layers per octave (``nOctaveLayers``, its default; make_detector keeps it).
_SIFT_OCTAVE_LAYERS = 3


def make_detector(config: FeaturesConfig, *, low_texture: bool = False):
    """The OpenCV detector; ``low_texture``: SIFT's second pass (``sift_min_features``)."""
    n = max(int(config.max_features), 0)
    if config.detector == "sift":
        if low_texture:
            n = min(n, config.sift_min_features) if n else config.sift_min_features
        return cv2.SIFT_create(
            nfeatures=n,
            contrastThreshold=(
                config.sift_min_contrast_threshold
                if low_texture
                else config.sift_contrast_threshold
            ),
            edgeThreshold=config.sift_edge_threshold,
            sigma=config.sift_sigma_px,
            enable_precise_upscale=config.sift_precise_upscale,
        )
    if config.detector == "orb":
        return cv2.ORB_create(
            nfeatures=n if n > 0 else 100000,
            scaleFactor=config.orb_scale_factor,
            nlevels=config.orb_levels,
        )
    if config.detector == "akaze":
        # OpenCV 5 moved AKAZE to the contrib module xfeatures2d.
        create = getattr(cv2, "AKAZE_create", None) or cv2.xfeatures2d.AKAZE_create
        return create(threshold=config.akaze_threshold)
    raise ConfigError(
        f"features.detector: {config.detector!r} is not one of 'sift', 'orb', 'akaze'"
    )


def _low_texture_pass_applies(config: FeaturesConfig) -> bool:
    return (
        config.detector == "sift"
        and config.sift_min_features > 0
        and config.sift_min_contrast_threshold < config.sift_contrast_threshold
    )


def _sift_passes(gray: np.ndarray, config: FeaturesConfig, low_texture_first: bool):
    """SIFT's keypoints and descriptors, the second pass where the first finds fewer than
    ``sift_min_features``; with ``low_texture_first`` that pass runs first, and the first
    only when the answer still depends on it (the same result either way).

    The contrast threshold enters OpenCV's detection twice only: as a candidate prefilter
    and as the final ``response >= contrastThreshold / nOctaveLayers`` test. Every keypoint
    of the first pass is therefore one of the second pass's (before its cap), with the same
    response. If fewer than ``sift_min_features`` of the second pass's strongest reach the
    first pass's response, the first pass finds fewer too, and the second pass is the
    result: a low-texture set pays one detection an image instead of two.
    """
    if not low_texture_first:
        kps, desc = make_detector(config).detectAndCompute(gray, None)
        if len(kps) < config.sift_min_features:
            kps, desc = make_detector(config, low_texture=True).detectAndCompute(gray, None)
        return kps, desc
    low = make_detector(config, low_texture=True).detectAndCompute(gray, None)
    bar = config.sift_contrast_threshold / _SIFT_OCTAVE_LAYERS
    if sum(k.response >= bar for k in low[0]) < config.sift_min_features:
        return low
    kps, desc = make_detector(config).detectAndCompute(gray, None)
    return (kps, desc) if len(kps) >= config.sift_min_features else low


def detect_features(
    gray: np.ndarray, config: FeaturesConfig, *, low_texture_first: bool = False
) -> ImageFeatures:
    """Detect keypoints and compute descriptors on a grey image.

    Parameters
    ----------
    gray : (H, W) uint8
        Grey image.
    config : FeaturesConfig
        Detector choice and its parameters.
    low_texture_first : bool
        SIFT: try the low-texture pass first (the images before this one needed it); the
        result is the same, only its cost differs (``_sift_passes``).

    Returns
    -------
    ImageFeatures
        Keypoints sorted by decreasing response, at most ``config.max_features``
        (when positive), with their sizes (``KeyPoint.size``). A SIFT image with fewer
        than ``config.sift_min_features`` keypoints is detected again at
        ``config.sift_min_contrast_threshold`` and keeps its strongest
        ``sift_min_features`` (textureless objects). For SIFT with
        ``root_sift`` the descriptors are RootSIFT [2]_: L1-normalised, then
        square-rooted, so that L2 distance compares Hellinger kernels.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> img = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (0, 0), 2)
    >>> f = detect_features(img, FeaturesConfig(max_features=50))
    >>> f.keypoints_px.shape[1], f.descriptors.shape[1], f.num_keypoints <= 50
    (2, 128, True)
    >>> bool(np.all(f.sizes_px > 0))
    True
    """
    gray = np.asarray(gray)
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"gray must be a (H, W) uint8 image, got {gray.shape} {gray.dtype}")
    if _low_texture_pass_applies(config):
        # Low texture: the strongest sift_min_features at the lower threshold, a superset
        # of the first pass's keypoints (SIFT's response is its contrast).
        kps, desc = _sift_passes(gray, config, low_texture_first)
    else:
        kps, desc = make_detector(config).detectAndCompute(gray, None)
    h, w = gray.shape
    dim = {"sift": 128, "orb": 32, "akaze": 61}[config.detector]
    dtype = np.float32 if config.detector == "sift" else np.uint8
    if desc is None or len(kps) == 0:
        return ImageFeatures(
            np.zeros((0, 2)), np.zeros((0, dim), dtype), config.detector, w, h, np.zeros(0)
        )
    response = np.array([k.response for k in kps])
    order = np.argsort(-response, kind="stable")
    if config.max_features > 0:
        order = order[: config.max_features]
    pts = np.array([kps[i].pt for i in order], dtype=np.float64).reshape(-1, 2)
    sizes = np.array([kps[i].size for i in order], dtype=np.float64)
    desc = np.ascontiguousarray(desc[order])
    if config.detector == "sift" and config.root_sift:
        desc = desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
        desc = np.sqrt(desc).astype(np.float32)
    return ImageFeatures(pts, desc.astype(dtype, copy=False), config.detector, w, h, sizes)


def undistort_points(
    points_px: np.ndarray, K: np.ndarray, distortion: np.ndarray | None
) -> np.ndarray:
    """Undistort pixel points with the OpenCV model, keeping pixel units (``P = K``).

    Parameters
    ----------
    points_px : (N, 2) float
        Points in the recorded image, px.
    K : (3, 3)
        Camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
    distortion : (k,) or None
        OpenCV coefficients ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``; None or all zero: no distortion.

    Returns
    -------
    (N, 2) float64
        Ideal pinhole pixels ``(fx x/z + cx, fy y/z + cy)``.

    Examples
    --------
    >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> undistort_points(np.array([[320.0, 240.0]]), K, np.array([0.1, 0, 0, 0])).tolist()
    [[320.0, 240.0]]
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if distortion is None or pts.shape[0] == 0 or not np.any(np.asarray(distortion)):
        return pts.copy()
    dist = np.asarray(distortion, dtype=np.float64).ravel()
    out = cv2.undistortPoints(
        pts.reshape(-1, 1, 2),
        np.asarray(K, dtype=np.float64),
        dist,
        P=np.asarray(K, dtype=np.float64),
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10),
    )
    return out.reshape(-1, 2).astype(np.float64)
