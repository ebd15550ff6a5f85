"""Ground truth of a rendered dataset: true yaws, positions, rotations, overlapping pairs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "GroundTruth",
    "GroundTruthCamera",
    "GroundTruthPair",
]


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
