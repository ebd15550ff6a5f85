"""Angle helpers: the paper's ``(x)_2pi`` and ``q_2pi(x)`` (Sec. 3, under eq. 1).

Every wrap in camnet goes through these two functions (CONVENTIONS.md, "Angles").
"""

from __future__ import annotations

import numpy as np

__all__ = ["TWO_PI", "deg_half_open", "q", "wrap"]

TWO_PI = 2.0 * np.pi


def q(x):
    """Quantiser ``q_2pi(x) = floor((x + pi) / 2pi)`` (paper Sec. 3, under eq. 1).

    Parameters
    ----------
    x : float or array_like
        Angles in radians.

    Returns
    -------
    int or numpy.ndarray of int64
        The integer ``k`` with ``x = wrap(x) + 2*pi*k``.

    Examples
    --------
    >>> int(q(np.pi))
    1
    >>> int(q(-np.pi))
    0
    """
    k = np.floor((np.asarray(x, dtype=np.float64) + np.pi) / TWO_PI).astype(np.int64)
    return int(k) if k.ndim == 0 else k


def wrap(x):
    """Wrap radians into ``[-pi, pi)``: ``x - 2*pi*q(x)`` (the paper's ``(x)_2pi``).

    Parameters
    ----------
    x : float or array_like
        Angles in radians.

    Returns
    -------
    float or numpy.ndarray of float64
        Same shape as ``x``, in ``[-pi, pi)``.

    Examples
    --------
    >>> float(wrap(np.pi))
    -3.141592653589793
    >>> float(wrap(3 * np.pi / 2))
    -1.5707963267948966
    """
    a = np.asarray(x, dtype=np.float64)
    w = a - TWO_PI * np.floor((a + np.pi) / TWO_PI)
    # Rounding can give exactly +pi for x just below pi; keep the half-open range.
    w = np.where(w >= np.pi, w - TWO_PI, w)
    return float(w) if w.ndim == 0 else w


def deg_half_open(angle_rad: float | None) -> float | None:
    """Degrees of ``wrap(angle_rad)`` in ``[-180, 180)`` (rounding can turn -pi's image
    into exactly 180); None stays None. What files for people carry as ``*_deg``.

    >>> deg_half_open(np.pi), deg_half_open(-np.pi / 2), deg_half_open(None)
    (-180.0, -90.0, None)
    """
    if angle_rad is None:
        return None
    x = float(angle_rad)
    if not -np.pi <= x < np.pi:  # wrap only what needs it: wrap(x) moves x near pi by an ulp
        x = float(wrap(x))
    deg = float(np.degrees(x))
    return -180.0 if deg >= 180.0 else deg
