"""Gravity: the level frame of a camera and the alignment of relative rotations.

CONVENTIONS.md, "Poses": ``G_v = R_level_from_cam`` maps optical coordinates to the
level frame (z up, x forward = optical axis projected on the horizontal plane,
y left). The contract is the unit down vector ``d_v = G_v^T (0, 0, -1)`` in optical
coordinates; ``G_v = Ry(tilt) C0 Rz(roll)`` is a convenience, tilt > 0 looking down.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import DegenerateInputError, InputError
from pipeline.geometry.rotation import rot_y, rot_z

__all__ = [
    "C0_LEVEL_FROM_OPTICAL",
    "MIN_AXIS_ELEVATION_GAP_DEG",
    "align_relative_rotation",
    "down_from_level_from_cam",
    "level_from_cam_from_down",
    "level_from_cam_from_tilt_roll",
    "tilt_roll_from_down",
]

#: A level camera looking along +x: optical (x right, y down, z forward) to level.
C0_LEVEL_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

#: An optical axis closer than this to the vertical has no defined forward direction.
MIN_AXIS_ELEVATION_GAP_DEG = 5.0


def level_from_cam_from_tilt_roll(tilt_rad: float, roll_rad: float) -> np.ndarray:
    """``G = Ry(tilt) C0 Rz(roll)`` (CONVENTIONS.md), shape (3, 3).

    Raises
    ------
    DegenerateInputError
        If the optical axis is within ``MIN_AXIS_ELEVATION_GAP_DEG`` of the vertical.
    """
    if abs(np.degrees(tilt_rad)) > 90.0 - MIN_AXIS_ELEVATION_GAP_DEG:
        raise DegenerateInputError(
            f"tilt {np.degrees(tilt_rad):.2f} deg puts the optical axis within "
            f"{MIN_AXIS_ELEVATION_GAP_DEG} deg of the vertical: no forward direction"
        )
    return rot_y(tilt_rad) @ C0_LEVEL_FROM_OPTICAL @ rot_z(roll_rad)


def level_from_cam_from_down(down_cam: np.ndarray) -> np.ndarray:
    """Level-from-optical rotation ``G`` from the unit down vector in optical coordinates.

    Parameters
    ----------
    down_cam : (3,) array_like
        Unit vector towards the ground, in camera optical coordinates.

    Returns
    -------
    (3, 3) numpy.ndarray
        ``G`` with ``G @ down_cam = (0, 0, -1)``; its rows are the level axes
        (forward, left, up) in optical coordinates.

    Raises
    ------
    InputError
        If ``down_cam`` is not a finite 3-vector of unit length (within 1e-6).
    DegenerateInputError
        If the optical axis is within ``MIN_AXIS_ELEVATION_GAP_DEG`` of the vertical.

    Examples
    --------
    >>> np.allclose(level_from_cam_from_down([0.0, 1.0, 0.0]), C0_LEVEL_FROM_OPTICAL)
    True
    """
    d = np.asarray(down_cam, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)):
        raise InputError(f"gravity must be a finite 3-vector, got {down_cam!r}")
    if abs(np.linalg.norm(d) - 1.0) > 1e-6:
        raise InputError(f"gravity must have unit length, got norm {np.linalg.norm(d):.6g}")
    up = -d
    axis = np.array([0.0, 0.0, 1.0])
    forward = axis - (axis @ up) * up
    norm = np.linalg.norm(forward)
    if norm < np.sin(np.radians(MIN_AXIS_ELEVATION_GAP_DEG)):
        raise DegenerateInputError(
            "the optical axis is within "
            f"{MIN_AXIS_ELEVATION_GAP_DEG} deg of the vertical: no forward direction"
        )
    forward /= norm
    left = np.cross(up, forward)
    return np.stack([forward, left, up])


def down_from_level_from_cam(G: np.ndarray) -> np.ndarray:
    """The down vector ``d = G^T (0, 0, -1)`` in optical coordinates, shape (3,)."""
    return np.asarray(G, dtype=np.float64).T @ np.array([0.0, 0.0, -1.0])


def tilt_roll_from_down(down_cam: np.ndarray) -> tuple[float, float]:
    """Tilt and roll (radians) of ``G = Ry(tilt) C0 Rz(roll)`` from the down vector.

    ``d = (sin(roll) cos(tilt), cos(roll) cos(tilt), sin(tilt))``, so
    ``tilt = asin(d_z)`` and ``roll = atan2(d_x, d_y)``.
    """
    d = np.asarray(down_cam, dtype=np.float64)
    d = d / np.linalg.norm(d)
    return float(np.arcsin(np.clip(d[2], -1.0, 1.0))), float(np.arctan2(d[0], d[1]))


def align_relative_rotation(R_u_from_v: np.ndarray, G_v: np.ndarray, G_u: np.ndarray) -> np.ndarray:
    """Gravity alignment ``M = G_u R_vu G_v^T`` = ``Rz(theta_v - theta_u)`` (CONVENTIONS.md).

    Parameters
    ----------
    R_u_from_v : (3, 3)
        Relative rotation mapping camera-v optical coordinates to camera u's.
    G_v, G_u : (3, 3)
        Level-from-optical rotations of cameras v and u.

    Returns
    -------
    (3, 3) numpy.ndarray
        ``M``, the relative rotation expressed between the two level frames.
    """
    return np.asarray(G_u) @ np.asarray(R_u_from_v) @ np.asarray(G_v).T
