"""Compiled cost of the resection's yaw polish (:mod:`pipeline.refine.resection`).

``_polish`` evaluates, for trial yaws ``theta``, the centre (R1) on the inliers and the
angular cost ``sum_j wgt_j (1 - cos(angle_j))`` of the rays ``Rz(theta) l_j`` against
their points' directions: two grids of 21 yaws and a bounded 1-D search of some 25 more.
In numpy each evaluation was a dozen small array operations (a quarter of the refine
stage on the low-texture ring, where every camera is resected twice a round); here one
pass over the correspondences accumulates (R1), a second sums the cost.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["polish_costs"]


@numba.njit(cache=True, nogil=True)
def _cost_at(L, X, wgt, theta, t):  # pragma: no cover - compiled
    """The cost at ``theta``; its centre (R1) written to ``t``."""
    c, s = math.cos(theta), math.sin(theta)
    A = np.zeros((3, 3))
    b = np.zeros(3)
    wsum = 0.0
    w = np.empty(3)
    for j in range(L.shape[0]):
        g = wgt[j]
        if g == 0.0:
            continue
        w[0] = c * L[j, 0] - s * L[j, 1]
        w[1] = s * L[j, 0] + c * L[j, 1]
        w[2] = L[j, 2]
        wx = w[0] * X[j, 0] + w[1] * X[j, 1] + w[2] * X[j, 2]
        wsum += g
        for p in range(3):
            b[p] += g * (X[j, p] - wx * w[p])
            for q in range(3):
                A[p, q] -= g * w[p] * w[q]
    for p in range(3):
        A[p, p] += wsum + 1e-12
    t[:] = np.linalg.solve(A, b)
    cost = 0.0
    for j in range(L.shape[0]):
        g = wgt[j]
        if g == 0.0:
            continue
        w0 = c * L[j, 0] - s * L[j, 1]
        w1 = s * L[j, 0] + c * L[j, 1]
        d0, d1, d2 = X[j, 0] - t[0], X[j, 1] - t[1], X[j, 2] - t[2]
        nd = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        cost += g * (1.0 - (w0 * d0 + w1 * d1 + L[j, 2] * d2) / nd)
    return cost


@numba.njit(cache=True, nogil=True)
def _costs(L, X, wgt, thetas, centres):  # pragma: no cover - compiled
    out = np.empty(thetas.shape[0])
    for k in range(thetas.shape[0]):
        out[k] = _cost_at(L, X, wgt, thetas[k], centres[k])
    return out


def polish_costs(
    rays_level: np.ndarray, points: np.ndarray, weight: np.ndarray, thetas: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The weighted angular cost and the centre (R1) at each yaw of ``thetas``.

    Parameters
    ----------
    rays_level : (n, 3) unit rays in the camera's level frame
    points : (n, 3)
    weight : (n,) float, 0 for correspondences left out
    thetas : (T,) yaws, rad

    Returns
    -------
    cost : (T,)
        ``sum_j weight_j (1 - w_j . (X_j - t) / |X_j - t|)``, ``w_j = Rz(theta) l_j``.
    centres : (T, 3)
    """
    L = np.ascontiguousarray(rays_level, dtype=np.float64)
    X = np.ascontiguousarray(points, dtype=np.float64)
    g = np.ascontiguousarray(weight, dtype=np.float64)
    th = np.ascontiguousarray(np.atleast_1d(thetas), dtype=np.float64)
    centres = np.empty((len(th), 3))
    return _costs(L, X, g, th, centres), centres
