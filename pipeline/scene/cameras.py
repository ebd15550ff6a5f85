"""What the user knows of each camera: intrinsics, gravity, image (read from cameras.yaml)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "Camera",
    "CameraIntrinsics",
    "CameraSet",
]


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
    focal_sigma_rel : float or None
        Relative standard deviation of the focal lengths (0.02: 2 %), if stated; None:
        the two-view stage's default (``two_view.focal_sigma_percent``).
    """

    id: str
    image: Path
    intrinsics: CameraIntrinsics
    distortion: tuple[float, ...]
    down_cam: np.ndarray
    R_level_from_cam: np.ndarray
    gravity_sigma_rad: float = 0.0
    height_m: float | None = None
    focal_sigma_rel: float | None = None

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
