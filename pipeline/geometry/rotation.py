"""Elementary right-handed rotations about the coordinate axes (radians)."""

from __future__ import annotations

import numpy as np

__all__ = ["geodesic_angle_rad", "rot_x", "rot_y", "rot_z", "rot_z_many"]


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


def rot_z_many(angle_rad: np.ndarray) -> np.ndarray:
    """``rot_z`` of every angle of an array, shape ``(*angle_rad.shape, 3, 3)``.

    >>> bool(np.allclose(rot_z_many(np.array([0.3, -1.0]))[1], rot_z(-1.0)))
    True
    """
    t = np.asarray(angle_rad, dtype=np.float64)
    c, s = np.cos(t), np.sin(t)
    z, o = np.zeros_like(t), np.ones_like(t)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def geodesic_angle_rad(R: np.ndarray) -> float:
    """Rotation angle of ``R`` (its geodesic distance to the identity), in [0, pi].

    ``atan2(|axis part|, cos part)`` from ``R - R^T = 2 sin(a) [u]_x`` and
    ``trace R = 1 + 2 cos(a)``: exact near 0 and near pi, where ``arccos`` of the trace alone
    cannot show angles below ~1.5e-8 rad (its slope is infinite at 1).

    >>> geodesic_angle_rad(rot_z(1e-12))
    1e-12
    >>> round(geodesic_angle_rad(rot_x(3.0)), 12)
    3.0
    """
    R = np.asarray(R, dtype=np.float64)
    sin_part = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos_part = 0.5 * (np.trace(R) - 1.0)
    return float(np.arctan2(sin_part, cos_part))
