"""Elementary right-handed rotations about the coordinate axes (radians)."""

from __future__ import annotations

import numpy as np

__all__ = ["geodesic_angle_rad", "rot_x", "rot_y", "rot_z"]


def rot_x(angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` about +x, shape (3, 3)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` about +y, shape (3, 3)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` about +z (counter-clockwise seen from above), (3, 3)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def geodesic_angle_rad(R: np.ndarray) -> float:
    """Rotation angle of ``R`` (its geodesic distance to the identity), in [0, pi]."""
    cos_angle = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.arccos(cos_angle))
