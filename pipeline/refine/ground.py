"""The ground plane under the cameras and the metric scale from the cameras' heights.

Gravity is known, so the ground (world ``z = 0``, CONVENTIONS.md "World frame") is a
horizontal plane ``z = z_g``: the densest horizontal layer of the triangulated points
below the cameras (a window of half-width ``tolerance`` times the median camera height
above the lowest points, slid over the sorted heights). The scale that makes the
cameras' heights above it agree with the given ``height_m`` is their least-squares
ratio; the relative residuals say how well they agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GroundFit", "fit_ground"]


@dataclass(frozen=True)
class GroundFit:
    """The ground plane and the scale.

    Attributes
    ----------
    z_ground : float
        Height of the ground plane in the input's frame (input units).
    num_ground_points : int
        Points in the densest layer.
    scale : float or None
        Metres per input unit from the heights; None without heights.
    height_rel_rms : float or None
        RMS of ``(scale * h_v - height_m_v) / height_m_v`` over cameras with a height.
    height_rel_max : float or None
    num_heights : int
        Cameras whose ``height_m`` entered the scale.
    """

    z_ground: float
    num_ground_points: int
    scale: float | None
    height_rel_rms: float | None
    height_rel_max: float | None
    num_heights: int


def fit_ground(
    camera_z: np.ndarray,
    point_z: np.ndarray,
    height_m: np.ndarray,
    *,
    tolerance: float = 0.01,
    min_points: int = 20,
) -> GroundFit | None:
    """Fit the ground under the cameras and the metric scale (module docstring).

    Parameters
    ----------
    camera_z : (N,) float
        Camera centre heights (input frame and units).
    point_z : (M,) float
        Point heights.
    height_m : (N,) float
        Known height above the ground per camera, metres; NaN where unknown.
    tolerance : float
        Half-width of the layer, as a fraction of the median camera height above it.
    min_points : int
        Fewest points in the layer for a fit.

    Returns
    -------
    GroundFit or None
        None when fewer than ``min_points`` points lie below the cameras.

    Examples
    --------
    >>> z = np.r_[np.zeros(50), np.full(10, 0.8)]
    >>> g = fit_ground(np.array([2.0, 2.2]), z, np.array([4.0, 4.4]))
    >>> round(g.z_ground, 9), round(g.scale, 9), g.num_ground_points
    (0.0, 2.0, 50)
    """
    cz = np.asarray(camera_z, float)
    z = np.sort(np.asarray(point_z, float)[np.asarray(point_z) < np.min(cz)])
    if len(z) < min_points:
        return None
    h_med = float(np.median(cz) - np.percentile(z, 5))
    tau = tolerance * max(h_med, 1e-12)
    hi = np.searchsorted(z, z + 2 * tau, side="right")
    counts = hi - np.arange(len(z))
    k = int(np.argmax(counts))
    layer = z[k : hi[k]]
    if len(layer) < min_points:
        return None
    zg = float(np.median(layer))
    h = cz - zg
    known = np.isfinite(np.asarray(height_m, float)) & (h > 0)
    if not np.any(known):
        return GroundFit(zg, len(layer), None, None, None, 0)
    ht = np.asarray(height_m, float)[known]
    s = float(np.sum(ht * h[known]) / np.sum(h[known] ** 2))
    rel = (s * h[known] - ht) / ht
    return GroundFit(
        zg,
        len(layer),
        s,
        float(np.sqrt(np.mean(rel**2))),
        float(np.max(np.abs(rel))),
        int(known.sum()),
    )
