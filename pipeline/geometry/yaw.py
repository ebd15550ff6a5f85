"""Upright rotation <-> yaw (CONVENTIONS.md, "Relative rotations from images")."""

from __future__ import annotations

import numpy as np

from pipeline.geometry.angles import wrap
from pipeline.geometry.rotation import geodesic_angle_rad, rot_z

__all__ = ["upright_from_yaw", "yaw_from_upright"]


def upright_from_yaw(yaw_rad: float) -> np.ndarray:
    """``Rz(yaw)``, the upright rotation of a yaw angle, shape (3, 3)."""
    return rot_z(yaw_rad)


def yaw_from_upright(M: np.ndarray) -> tuple[float, float]:
    """Yaw of the rotation about z nearest to ``M``, and how far ``M`` is from it.

    ``eta = atan2(M[1,0] - M[0,1], M[0,0] + M[1,1])`` maximises ``trace(Rz(eta)^T M)``.

    Parameters
    ----------
    M : (3, 3)
        A rotation, ideally ``Rz(eta)`` (the gravity-aligned ``G_u R_vu G_v^T``).

    Returns
    -------
    eta_rad : float
        In ``[-pi, pi)``.
    residual_tilt_rad : float
        Geodesic angle of ``Rz(eta)^T M``: zero for a pure rotation about z; a
        large value means the pair or the gravity input is wrong.

    Examples
    --------
    >>> eta, tilt = yaw_from_upright(upright_from_yaw(0.3))
    >>> round(eta, 12), round(tilt, 12)
    (0.3, 0.0)
    """
    M = np.asarray(M, dtype=np.float64)
    eta = wrap(float(np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])))
    return eta, geodesic_angle_rad(rot_z(eta).T @ M)
