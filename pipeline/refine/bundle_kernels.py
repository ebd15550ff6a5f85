"""Compiled inner loops of the bundle adjustment (:mod:`pipeline.refine.bundle`).

Each Levenberg-Marquardt iteration of ``solve_bundle`` forms the Gauss-Newton system of
the Huber-reweighted, whitened reprojection residuals and evaluates the robust cost of
its trial steps. In numpy both went through (n, 2, 6) Jacobian stacks, their products
and scatter-adds, a third of the refine stage's time on the low-texture ring. Here one
pass over the observations projects, differentiates (the formulas of
``bundle._linearize``, which stays the reference: tests compare the two), weights and
accumulates the blocks in place.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["accumulate_normal_equations", "robust_reprojection_cost"]


@numba.njit(cache=True, nogil=True)
def _observation(
    o, ci, pj, M, fx, fy, cx, cy, X, pos, obs, inv_sigma, d, p, r
):  # pragma: no cover - compiled
    """Fill ``d = X - c``, ``p = M d`` and the whitened residual ``r`` of observation ``o``;
    returns the camera."""
    c = ci[o]
    j = pj[o]
    for k in range(3):
        d[k] = X[j, k] - pos[c, k]
    for k in range(3):
        p[k] = M[c, k, 0] * d[0] + M[c, k, 1] * d[1] + M[c, k, 2] * d[2]
    iz = 1.0 / p[2]
    s = inv_sigma[o]
    r[0] = (fx[c] * p[0] * iz + cx[c] - obs[o, 0]) * s
    r[1] = (fy[c] * p[1] * iz + cy[c] - obs[o, 1]) * s
    return c


@numba.njit(cache=True, nogil=True)
def _huber(r0, r1, huber):  # pragma: no cover - compiled
    """IRLS weight and ``rho`` of a 2-vector residual (``bundle._robust_weights``)."""
    s2 = r0 * r0 + r1 * r1
    if huber <= 0.0:
        return 1.0, s2
    nrm = math.sqrt(s2)
    if nrm <= huber:
        return 1.0, s2
    return huber / max(nrm, 1e-300), 2.0 * huber * nrm - huber * huber


@numba.njit(cache=True, nogil=True)
def _normal_equations(
    ci, pj, M, Q, fx, fy, cx, cy, X, pos, obs, inv_sigma, huber, Hcc, Hcp, Hpp, gc, gp
):  # pragma: no cover - compiled
    nc = Hcc.shape[1]
    d, p, r = np.empty(3), np.empty(3), np.empty(2)
    A = np.empty((2, 3))
    Jc = np.empty((2, 6))
    e = np.empty(3)
    for o in range(ci.shape[0]):
        c = _observation(o, ci, pj, M, fx, fy, cx, cy, X, pos, obs, inv_sigma, d, p, r)
        j = pj[o]
        iz = 1.0 / p[2]
        s = inv_sigma[o]
        # Row k of dr/dX: f_k / z (M_k - p_k / z M_2), whitened.
        for k in range(2):
            fk = (fx[c] if k == 0 else fy[c]) * iz * s
            for m in range(3):
                A[k, m] = fk * (M[c, k, m] - p[k] * iz * M[c, 2, m])
        for k in range(2):
            Jc[k, 0] = A[k, 0] * d[1] - A[k, 1] * d[0]
            Jc[k, 1], Jc[k, 2], Jc[k, 3] = -A[k, 0], -A[k, 1], -A[k, 2]
        if nc == 6:
            # dp/da = M (d x Q e_x), dp/db = M (d x Q e_y) (bundle._linearize).
            for col in range(2):
                e[0] = d[1] * Q[c, 2, col] - d[2] * Q[c, 1, col]
                e[1] = d[2] * Q[c, 0, col] - d[0] * Q[c, 2, col]
                e[2] = d[0] * Q[c, 1, col] - d[1] * Q[c, 0, col]
                for k in range(2):
                    Jc[k, 4 + col] = A[k, 0] * e[0] + A[k, 1] * e[1] + A[k, 2] * e[2]
        w, _ = _huber(r[0], r[1], huber)
        for a in range(nc):
            ja0, ja1 = w * Jc[0, a], w * Jc[1, a]
            gc[c, a] += ja0 * r[0] + ja1 * r[1]
            for b in range(nc):
                Hcc[c, a, b] += ja0 * Jc[0, b] + ja1 * Jc[1, b]
            for b in range(3):
                Hcp[o, a, b] = ja0 * A[0, b] + ja1 * A[1, b]
        for a in range(3):
            wa0, wa1 = w * A[0, a], w * A[1, a]
            gp[j, a] += wa0 * r[0] + wa1 * r[1]
            for b in range(3):
                Hpp[j, a, b] += wa0 * A[0, b] + wa1 * A[1, b]


@numba.njit(cache=True, nogil=True)
def _cost(ci, pj, M, fx, fy, cx, cy, X, pos, obs, inv_sigma, huber):  # pragma: no cover - compiled
    d, p, r = np.empty(3), np.empty(3), np.empty(2)
    total = 0.0
    for o in range(ci.shape[0]):
        _observation(o, ci, pj, M, fx, fy, cx, cy, X, pos, obs, inv_sigma, d, p, r)
        total += _huber(r[0], r[1], huber)[1]
    return 0.5 * total


def _arguments(problem, M, state):
    f = np.float64
    K = np.asarray(problem.K, f)
    n = len(problem.obs_camera)
    inv = np.ones(n) if problem.obs_sigma is None else 1.0 / np.asarray(problem.obs_sigma, f)
    return (
        np.ascontiguousarray(problem.obs_camera, np.int64),
        np.ascontiguousarray(problem.obs_point, np.int64),
        np.ascontiguousarray(M, f),
        np.ascontiguousarray(K[:, 0, 0]),
        np.ascontiguousarray(K[:, 1, 1]),
        np.ascontiguousarray(K[:, 0, 2]),
        np.ascontiguousarray(K[:, 1, 2]),
        np.ascontiguousarray(state.points, f),
        np.ascontiguousarray(state.position, f),
        np.ascontiguousarray(problem.obs_px, f),
        np.ascontiguousarray(inv, f),
    )


def accumulate_normal_equations(problem, state, M, Q, huber_px: float, nc: int):
    """``(Hcc, Hcp_o, Hpp, gc, gp)`` of the reweighted Gauss-Newton step.

    ``M`` (N, 3, 3): ``R_cam_from_world`` per camera; ``Q`` (N, 3, 3): ``Rz Rx`` per camera
    (used with ``nc = 6``, the gravity corrections). Shapes as ``bundle._normal_equations``
    returns them, the gravity prior not yet added.
    """
    N, Mp, n = problem.num_cameras, len(state.points), len(problem.obs_camera)
    Hcc, gc = np.zeros((N, nc, nc)), np.zeros((N, nc))
    Hcp = np.empty((n, nc, 3))
    Hpp, gp = np.zeros((Mp, 3, 3)), np.zeros((Mp, 3))
    args = _arguments(problem, M, state)
    _normal_equations(
        *args[:3], np.ascontiguousarray(Q, np.float64), *args[3:], float(huber_px),
        Hcc, Hcp, Hpp, gc, gp,
    )  # fmt: skip
    return Hcc, Hcp, Hpp, gc, gp


def robust_reprojection_cost(problem, state, M, huber_px: float) -> float:
    """``sum rho(r_o) / 2`` of the whitened residuals (``bundle._robust_weights``' cost)."""
    return float(_cost(*_arguments(problem, M, state), float(huber_px)))
