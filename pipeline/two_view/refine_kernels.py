"""Compiled inner loops of the two-view refinements of :mod:`pipeline.two_view.upright`.

Written as numpy calls on 3 x 3 matrices, one evaluation of a refinement's residuals and
Jacobian cost about 0.2 ms of call overhead on a few hundred matches, and a pair needs
tens of them, so that the refinements took most of a pair's time.

- The gravity-prior model (U3): :func:`pipeline.two_view.upright.refine_pose_gravity_prior`
  minimises the whitened pixel Sampson errors of ``E = [t]_x R`` plus the gravity priors
  over ``(R, t, d_v')`` (7 DoF). Here the normal equations ``H = J^T J``, ``g = J^T r``
  are accumulated point by point and the whole damping loop runs compiled
  (:func:`gravity_prior_lm`). It is the loop of
  :func:`pipeline.two_view.refine.levenberg_marquardt` with the residuals and Jacobian of
  :func:`pipeline.two_view.refine.pose_residuals_and_jacobian` and
  :func:`pipeline.two_view.upright.gravity_prior_residuals_and_jacobian` and the
  retraction ``_retract_prior_state``, which stay the reference (tests compare the two).
- The upright model (U1): its residuals and Jacobian in one call (:func:`upright_sampson`),
  for :func:`pipeline.two_view.upright.refine_upright`'s numpy loop.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pipeline.two_view.epipolar import sampson_jacobian_into

__all__ = ["gravity_prior_lm", "gravity_prior_normal_equations", "upright_sampson"]


@numba.njit(cache=True, nogil=True)
def _basis(t, out):  # pragma: no cover - compiled
    """``pipeline.two_view.refine.tangent_basis`` into ``out`` (3, 2)."""
    x, y, z = t[0], t[1], t[2]
    if abs(x) < 0.9:
        b0, b1, b2 = 1.0 - x * x, -x * y, -x * z
    else:
        b0, b1, b2 = -y * x, 1.0 - y * y, -y * z
    n = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    b0, b1, b2 = b0 / n, b1 / n, b2 / n
    out[0, 0], out[1, 0], out[2, 0] = b0, b1, b2
    out[0, 1], out[1, 1], out[2, 1] = y * b2 - z * b1, z * b0 - x * b2, x * b1 - y * b0


@numba.njit(cache=True, nogil=True)
def _skew(v, out):  # pragma: no cover - compiled
    out[0, 0], out[0, 1], out[0, 2] = 0.0, -v[2], v[1]
    out[1, 0], out[1, 1], out[1, 2] = v[2], 0.0, -v[0]
    out[2, 0], out[2, 1], out[2, 2] = -v[1], v[0], 0.0


@numba.njit(cache=True, nogil=True)
def _mm(A, B, out):  # pragma: no cover - compiled
    """``out = A @ B`` for small dense matrices (no BLAS call)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            s = 0.0
            for k in range(A.shape[1]):
                s += A[i, k] * B[k, j]
            out[i, j] = s


@numba.njit(cache=True, nogil=True)
def _system(R, t, dv, model, r_px, J, H, g):  # pragma: no cover - compiled
    """Cost, ``H`` (7, 7) and ``g`` (7,) of the whitened residuals at ``(R, t, d_v')``.

    ``model``: ``(xv, xu, Kvi, KuiT, d_v, d_u, Pv, Pu, inv_sv, inv_su, scale)`` (:func:`_model`).

    ``r_px`` (N,) receives the raw pixel Sampson errors, ``J`` (N, 5) their Jacobian;
    point ``i`` is weighted by ``scale[i]`` (``sqrt(w_i) / sigma_px``).
    """
    xv, xu, Kvi, KuiT, d_v, d_u, Pv, Pu, inv_sv, inv_su, scale = model
    B = np.empty((3, 2))
    _basis(t, B)
    T = np.empty((3, 3))
    _skew(t, T)
    S = np.empty((3, 3))
    M = np.empty((3, 3))
    M2 = np.empty((3, 3))
    dE = np.empty((5, 3, 3))
    # dE/dw_k = [t]_x [e_k]_x R, dE/dd_j = [B_j]_x R (pose_residuals_and_jacobian).
    e = np.empty(3)
    for k in range(5):
        for i in range(3):
            e[i] = (1.0 if i == k else 0.0) if k < 3 else B[i, k - 3]
        _skew(e, S)
        if k < 3:
            _mm(T, S, M)
            _mm(M, R, dE[k])
        else:
            _mm(S, R, dE[k])
    E = np.empty((3, 3))
    _mm(T, R, E)
    F = np.empty((3, 3))
    _mm(KuiT, E, M)
    _mm(M, Kvi, F)
    dF = np.empty((5, 3, 3))
    for p in range(5):
        _mm(KuiT, dE[p], M2)
        _mm(M2, Kvi, dF[p])
    sampson_jacobian_into(F, dF, xv, xu, r_px, J)
    for a in range(7):
        g[a] = 0.0
        for b in range(7):
            H[a, b] = 0.0
    cost = 0.0
    for i in range(xv.shape[0]):
        s = scale[i]
        ri = r_px[i] * s
        cost += ri * ri
        for a in range(5):
            ja = J[i, a] * s
            g[a] += ja * ri
            for b in range(a + 1):
                H[a, b] += ja * J[i, b] * s
    # The priors (U3): gravity_prior_residuals_and_jacobian.
    Bd = np.empty((3, 2))
    _basis(dv, Bd)
    a3 = np.empty(3)
    for i in range(3):
        a3[i] = R[i, 0] * dv[0] + R[i, 1] * dv[1] + R[i, 2] * dv[2]
    rg = np.empty(4)
    Jg = np.empty((4, 7))
    for q in range(4):
        for a in range(5):
            Jg[q, a] = 0.0
    A = np.empty((3, 3))
    _skew(a3, A)
    RB = np.empty((3, 2))
    _mm(R, Bd, RB)
    for k in range(2):
        rv, ru = 0.0, 0.0
        for i in range(3):
            rv += Pv[i, k] * (dv[i] - d_v[i])
            ru += Pu[i, k] * (a3[i] - d_u[i])
        rg[k], rg[2 + k] = rv * inv_sv, ru * inv_su
        for c in range(2):
            sv, su = 0.0, 0.0
            for i in range(3):
                sv += Pv[i, k] * Bd[i, c]
                su += Pu[i, k] * RB[i, c]
            Jg[k, 5 + c] = sv * inv_sv
            Jg[2 + k, 5 + c] = su * inv_su
        for c in range(3):
            sw = 0.0
            for i in range(3):
                sw -= Pu[i, k] * A[i, c]
            Jg[2 + k, c] = sw * inv_su
    for q in range(4):
        cost += rg[q] * rg[q]
        for a in range(7):
            g[a] += Jg[q, a] * rg[q]
            for b in range(a + 1):
                H[a, b] += Jg[q, a] * Jg[q, b]
    for a in range(7):
        for b in range(a):
            H[b, a] = H[a, b]
    return cost


@numba.njit(cache=True, nogil=True)
def _solve(A, b, x):  # pragma: no cover - compiled
    """``A x = b`` by Gaussian elimination with partial pivoting; False if singular."""
    n = A.shape[0]
    M = A.copy()
    y = b.copy()
    for c in range(n):
        p = c
        for i in range(c + 1, n):
            if abs(M[i, c]) > abs(M[p, c]):
                p = i
        if M[p, c] == 0.0:
            return False
        if p != c:
            for j in range(n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            y[c], y[p] = y[p], y[c]
        for i in range(c + 1, n):
            f = M[i, c] / M[c, c]
            for j in range(c, n):
                M[i, j] -= f * M[c, j]
            y[i] -= f * y[c]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for j in range(i + 1, n):
            s -= M[i, j] * x[j]
        x[i] = s / M[i, i]
    return True


@numba.njit(cache=True, nogil=True)
def _retract(R, t, dv, d, R2, t2, dv2):  # pragma: no cover - compiled
    """``_retract_prior_state``: ``exp([w]_x) R``, ``t`` and ``d_v'`` moved on their spheres."""
    th = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    W = np.empty((3, 3))
    _skew(d, W)
    WW = np.empty((3, 3))
    _mm(W, W, WW)
    # Rodrigues (exp_so3); its first order below 1e-12 rad.
    a, b = (1.0, 0.0) if th < 1e-12 else (math.sin(th) / th, (1.0 - math.cos(th)) / (th * th))
    X = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            X[i, j] = (1.0 if i == j else 0.0) + a * W[i, j] + b * WW[i, j]
    _mm(X, R, R2)
    _on_sphere(t, d[3], d[4], t2)
    _on_sphere(dv, d[5], d[6], dv2)


@numba.njit(cache=True, nogil=True)
def _on_sphere(v, d0, d1, out):  # pragma: no cover - compiled
    """``normalize(v + tangent_basis(v) (d0, d1))`` into ``out``."""
    B = np.empty((3, 2))
    _basis(v, B)
    n = 0.0
    for i in range(3):
        out[i] = v[i] + B[i, 0] * d0 + B[i, 1] * d1
        n += out[i] * out[i]
    n = math.sqrt(n)
    for i in range(3):
        out[i] /= n


@numba.njit(cache=True, nogil=True)
def _lm(R, t, dv, model, max_iterations, tolerance, r_px):  # pragma: no cover - compiled
    """``levenberg_marquardt`` on :func:`_system`: ``(R, t, d_v', iterations)``, ``r_px`` at the end.

    Written without array expressions: each costs numba seconds of compilation.
    """
    n = model[0].shape[0]
    J = np.empty((n, 5))
    H, g = np.empty((7, 7)), np.empty(7)
    H2, g2 = np.empty((7, 7)), np.empty(7)
    r, r2 = np.empty(n), np.empty(n)
    R, t, dv = R.copy(), t.copy(), dv.copy()
    Rc, tc, dvc = np.empty((3, 3)), np.empty(3), np.empty(3)
    cost = _system(R, t, dv, model, r, J, H, g)
    lam = 1e-4
    iterations = 0
    A = np.empty((7, 7))
    minus_g = np.empty(7)
    delta = np.empty(7)
    for _ in range(max_iterations):
        iterations += 1
        accepted = False
        cost2 = cost
        for k in range(7):
            minus_g[k] = -g[k]
        for _ in range(10):
            for k in range(7):
                for m in range(7):
                    A[k, m] = H[k, m]
                A[k, k] += lam * max(H[k, k], 1e-12)
            if not _solve(A, minus_g, delta):
                lam *= 10.0
                continue
            _retract(R, t, dv, delta, Rc, tc, dvc)
            cost2 = _system(Rc, tc, dvc, model, r2, J, H2, g2)
            if np.isfinite(cost2) and cost2 <= cost:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            break
        decrease = cost - cost2
        R, Rc = Rc, R
        t, tc = tc, t
        dv, dvc = dvc, dv
        H, H2 = H2, H
        g, g2 = g2, g
        r, r2 = r2, r
        cost = cost2
        lam = max(lam / 10.0, 1e-12)
        if decrease <= tolerance * max(cost + decrease, 1e-300):
            break
    for i in range(n):
        r_px[i] = r[i]
    return R, t, dv, iterations


def _model(xh_v_px, xh_u_px, K_v, K_u, d_v, d_u, sigma_v_rad, sigma_u_rad, scale):
    """The constant arguments of :func:`_system`, as contiguous float64 arrays."""
    f = np.float64
    d_v, d_u = np.ascontiguousarray(d_v, dtype=f), np.ascontiguousarray(d_u, dtype=f)
    Pv, Pu = np.empty((3, 2)), np.empty((3, 2))
    _basis(d_v, Pv)
    _basis(d_u, Pu)
    return (
        np.ascontiguousarray(xh_v_px, dtype=f),
        np.ascontiguousarray(xh_u_px, dtype=f),
        np.ascontiguousarray(np.linalg.inv(K_v), dtype=f),
        np.ascontiguousarray(np.linalg.inv(K_u).T, dtype=f),
        d_v,
        d_u,
        Pv,
        Pu,
        1.0 / float(sigma_v_rad),
        1.0 / float(sigma_u_rad),
        np.ascontiguousarray(scale, dtype=f),
    )


def gravity_prior_normal_equations(
    state, xh_v_px, xh_u_px, K_v, K_u, d_v, d_u, sigma_v_rad, sigma_u_rad, scale
):
    """``(cost, H, g, r_px)`` of the whitened residuals at ``state = (R, t, d_v')``.

    ``cost = |r|^2``, ``H = J^T J`` (7, 7), ``g = J^T r`` over the Sampson errors times
    ``scale`` (N,) and the priors (U3); ``r_px`` the raw pixel Sampson errors (N,).
    """
    model = _model(xh_v_px, xh_u_px, K_v, K_u, d_v, d_u, sigma_v_rad, sigma_u_rad, scale)
    R, t, dv = (np.ascontiguousarray(s, dtype=np.float64) for s in state)
    n = len(model[0])
    r_px, J, H, g = np.empty(n), np.empty((n, 5)), np.empty((7, 7)), np.empty(7)
    cost = _system(R, t, dv, model, r_px, J, H, g)
    return float(cost), H, g, r_px


def gravity_prior_lm(
    state, xh_v_px, xh_u_px, K_v, K_u, d_v, d_u, sigma_v_rad, sigma_u_rad, scale,
    max_iterations: int, tolerance: float,
):  # fmt: skip
    """Levenberg-Marquardt from ``state = (R, t, d_v')``: ``(state, r_px, iterations)``.

    ``r_px``: the raw pixel Sampson errors at the returned state.
    """
    model = _model(xh_v_px, xh_u_px, K_v, K_u, d_v, d_u, sigma_v_rad, sigma_u_rad, scale)
    R, t, dv = (np.ascontiguousarray(s, dtype=np.float64) for s in state)
    r_px = np.empty(len(model[0]))
    R, t, dv, it = _lm(R, t, dv, model, int(max_iterations), float(tolerance), r_px)
    return (R, t, dv), r_px, int(it)


@numba.njit(cache=True, nogil=True)
def _upright_sampson(eta, t, xv, xu, Kvi, KuiT, Gv, Gu, r, J):  # pragma: no cover - compiled
    """Pixel Sampson errors of the upright model (U1) and their Jacobian into ``r``, ``J``
    (N, 3): ``upright.upright_residuals_and_jacobian``, parameters ``(d eta, d1, d2)``."""
    c, s = math.cos(eta), math.sin(eta)
    Rz = np.zeros((3, 3))
    dRz = np.zeros((3, 3))
    Rz[0, 0], Rz[0, 1], Rz[1, 0], Rz[1, 1], Rz[2, 2] = c, -s, s, c, 1.0
    dRz[0, 0], dRz[0, 1], dRz[1, 0], dRz[1, 1] = -s, -c, c, -s
    B = np.empty((3, 2))
    _basis(t, B)
    GuT = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            GuT[i, j] = Gu[j, i]
    S, M, M2 = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    F = np.empty((3, 3))
    dF = np.empty((3, 3, 3))
    e = np.empty(3)
    # E = G_u^T [t]_x Rz G_v; dE: [t]_x dRz, [B_0]_x Rz, [B_1]_x Rz in its place.
    for p in range(4):
        for i in range(3):
            e[i] = t[i] if p < 2 else B[i, p - 2]
        _skew(e, S)
        _mm(GuT, S, M)
        _mm(M, dRz if p == 1 else Rz, M2)
        _mm(M2, Gv, M)
        _mm(KuiT, M, M2)
        _mm(M2, Kvi, F if p == 0 else dF[p - 1])
    sampson_jacobian_into(F, dF, xv, xu, r, J)


def upright_sampson(eta, t_L, xh_v_px, xh_u_px, Kv_inv, Ku_inv_T, G_v, G_u):
    """``(r, J)``, (N,), (N, 3), of :func:`_upright_sampson` (inverses of K given)."""
    f = np.float64
    xv = np.ascontiguousarray(xh_v_px, dtype=f)
    n = len(xv)
    r, J = np.empty(n), np.empty((n, 3))
    _upright_sampson(
        float(eta), np.ascontiguousarray(t_L, dtype=f), xv,
        np.ascontiguousarray(xh_u_px, dtype=f), np.ascontiguousarray(Kv_inv, dtype=f),
        np.ascontiguousarray(Ku_inv_T, dtype=f), np.ascontiguousarray(G_v, dtype=f),
        np.ascontiguousarray(G_u, dtype=f), r, J,
    )  # fmt: skip
    return r, J
