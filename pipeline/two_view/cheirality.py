"""Share of a pair's inliers that triangulate in front of both cameras."""

from __future__ import annotations

import logging

import numpy as np

from pipeline.two_view.epipolar import triangulation_depths

__all__ = [
    "cheirality_ratio",
]


logger = logging.getLogger(__name__)


# --- stage 3: two-view geometry ---------------------------------------------------


def cheirality_ratio(
    R_u_from_v: np.ndarray, t_u_from_v: np.ndarray, x_v: np.ndarray, x_u: np.ndarray
) -> float:
    """Fraction of correspondences triangulated in front of both cameras.

    Midpoint triangulation of ``lambda_u x_u = lambda_v R x_v + t`` (least squares in
    the two depths), on normalised homogeneous coordinates ``x = K^-1 (u, v, 1)``.

    Parameters
    ----------
    R_u_from_v : (3, 3)
    t_u_from_v : (3,)
    x_v, x_u : (N, 3)

    Examples
    --------
    >>> x = np.array([[0.1, 0.0, 1.0], [-0.2, 0.1, 1.0]])
    >>> t = np.array([-1.0, 0.0, 0.0])   # camera u one unit to the right of v
    >>> X = 4.0 * x                      # points 4 units in front of v
    >>> xu = (X + t) / (X + t)[:, 2:]
    >>> cheirality_ratio(np.eye(3), t, x, xu), cheirality_ratio(np.eye(3), -t, x, xu)
    (1.0, 0.0)
    """
    if len(x_v) == 0:
        return 0.0
    # The one triangulation-depth computation (the routes' in_front_mask uses it too).
    lam_v, lam_u = triangulation_depths(
        np.asarray(R_u_from_v, float), np.asarray(t_u_from_v, float).reshape(3), x_v, x_u
    )
    return float(np.mean((lam_v > 0) & (lam_u > 0)))
