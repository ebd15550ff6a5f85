"""Competing yaw hypotheses of one pair: the profile of the robust cost over yaw (issue 9, item 1).

The Gauss-Newton covariance of the two-view refinement (:mod:`pipeline.two_view.upright`)
describes the curvature of the basin the refinement landed in, nothing else. Narrow
fields of view and objects of small depth range make two views nearly affine; they then
hardly tell a turn around the object from a change of distance (the bas-relief
ambiguity), and a second basin with a clearly different yaw can explain the matches
almost as well as the first.

:func:`yaw_profile` measures that directly. For each yaw offset ``delta`` on a grid
(``eta = eta_hat + delta``) the upright model (U1) of :mod:`pipeline.two_view.upright`
is fitted over the translation direction only (2 DoF), on *all* matches with the
truncated (MSAC) pixel Sampson cost, matches that triangulate behind a camera counted
at the truncation:

    C(delta) = min_t sum_i min(r_i(eta_hat + delta, t)^2, thr^2),                    (A1)

and ``dchi2(delta) = (C(delta) - C(0)) / sigma_px^2``, the profile log-likelihood ratio
in units of the pixel noise (``sigma_px`` from the refinement's inlier residuals).
For fixed ``eta``, (U1) is linear in ``t`` and the Sampson denominator is a quadratic
form ``t^T D_i t``, so each fit is a few iteratively reweighted smallest-eigenvector
solves of ``sum_i w_i w_i^T / (t^T D_i t)`` (``w_i = Rz(eta) b_v,i x b_u,i``).
Each fit starts from its inner neighbour's translation, and also from the best of
``search_samples`` two-match translations ``w_i x w_j`` where that ends cheaper: with a
narrow field of view one step of yaw moves the matches by tens of pixels, and a path
that loses its basin would stay at the truncation over the whole range.

What the profile means for the uncertainty of eta (and when a pair is dropped) is
decided in :mod:`pipeline.verify.error_floor`, together with the error floor of
photographs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from pipeline.two_view.epipolar import normalized_from_pixel

__all__ = ["YawProfile", "translations_at_yaws", "yaw_profile"]


@dataclass(frozen=True)
class YawProfile:
    """The robust cost (A1) of one pair against a yaw offset.

    Attributes
    ----------
    offsets_rad : (P,) float64
        Yaw offsets ``delta`` from the estimate, rad, ascending (0 included).
    dchi2 : (P,) float64
        ``(C(delta) - C(0)) / sigma_px^2`` (0 at ``delta = 0``; negative where an
        offset explains the matches better than the estimate).
    sigma_px : float
        Pixel noise the costs are scaled by.
    """

    offsets_rad: np.ndarray
    dchi2: np.ndarray
    sigma_px: float


@numba.njit(cache=True, nogil=True)
def _sampson2_one(t, w, a, b_u, P2, Q2, r2, den):  # pragma: no cover - compiled
    """Squared pixel Sampson errors ``r2`` (n,) and denominators ``den`` of the upright model
    at one yaw and translation ``t`` (3,).

    ``w, a`` (n, 3) at that yaw, ``b_u`` (n, 3), ``P2`` (2, 3), ``Q2`` (2, 3). Numerator
    ``b_u^T [t]_x a = t . w``; denominator the first two rows of ``F x_v = P (t x a)`` and
    ``F^T x_u = Q (b_u x t)``: ``-a [t]_x P^T`` and ``b_u [t]_x Q^T``, each a 3 x 2 product
    formed once.
    """
    S = np.zeros((3, 3))
    S[0, 1], S[0, 2] = -t[2], t[1]
    S[1, 0], S[1, 2] = t[2], -t[0]
    S[2, 0], S[2, 1] = -t[1], t[0]
    X = np.zeros((3, 2))  # -S P2^T
    Y = np.zeros((3, 2))  # S Q2^T
    for i in range(3):
        for k in range(2):
            for j in range(3):
                X[i, k] -= S[i, j] * P2[k, j]
                Y[i, k] += S[i, j] * Q2[k, j]
    for i in range(w.shape[0]):
        num = w[i, 0] * t[0] + w[i, 1] * t[1] + w[i, 2] * t[2]
        d = 0.0
        for k in range(2):
            fx = a[i, 0] * X[0, k] + a[i, 1] * X[1, k] + a[i, 2] * X[2, k]
            fu = b_u[i, 0] * Y[0, k] + b_u[i, 1] * Y[1, k] + b_u[i, 2] * Y[2, k]
            d += fx * fx + fu * fu
        den[i] = d
        r2[i] = num * num / max(d, 1e-300)


@numba.njit(cache=True, nogil=True)
def _least_eigenvector(M):  # pragma: no cover - compiled
    """Unit eigenvector of the least eigenvalue of a symmetric 3 x 3 matrix (cyclic Jacobi:
    machine precision in a few sweeps, and fast to compile, unlike LAPACK's binding)."""
    A = np.empty((3, 3))
    V = np.zeros((3, 3))
    for i in range(3):
        V[i, i] = 1.0
        for j in range(3):
            A[i, j] = M[i, j]
    for _ in range(50):
        off = A[0, 1] ** 2 + A[0, 2] ** 2 + A[1, 2] ** 2
        if off <= 1e-300 or off <= 1e-32 * (A[0, 0] ** 2 + A[1, 1] ** 2 + A[2, 2] ** 2):
            break
        for r in range(3):
            p, q = (0, 1) if r == 0 else ((0, 2) if r == 1 else (1, 2))
            if A[p, q] == 0.0:
                continue
            theta = (A[q, q] - A[p, p]) / (2.0 * A[p, q])
            tan = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
            c = 1.0 / np.sqrt(tan * tan + 1.0)
            s = tan * c
            for k in range(3):  # A <- A J
                akp, akq = A[k, p], A[k, q]
                A[k, p], A[k, q] = c * akp - s * akq, s * akp + c * akq
            for k in range(3):  # A <- J^T A
                apk, aqk = A[p, k], A[q, k]
                A[p, k], A[q, k] = c * apk - s * aqk, s * apk + c * aqk
            for k in range(3):  # V <- V J
                vkp, vkq = V[k, p], V[k, q]
                V[k, p], V[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    k = 0
    for j in range(1, 3):
        if A[j, j] < A[k, k]:
            k = j
    norm = np.sqrt(V[0, k] ** 2 + V[1, k] ** 2 + V[2, k] ** 2)
    v = np.empty(3)
    for j in range(3):
        v[j] = V[j, k] / norm
    return v


@numba.njit(cache=True, nogil=True)
def _truncated(r2, thr2):  # pragma: no cover - compiled
    c = 0.0
    for v in r2:
        c += min(v, thr2)
    return c


@numba.njit(cache=True, nogil=True)
def _fit_translation(t0, w, a, b_u, P2, Q2, thr2, iterations):  # pragma: no cover - compiled
    """IRLS on (A1) at one yaw from the start ``t0`` (3,): ``(t (3,), r2 (n,))``.

    Stops at the first step that does not lower the cost, or with fewer than 3 inliers,
    and keeps the best.
    """
    # Loops rather than array expressions here: each of those costs seconds to compile.
    n = w.shape[0]
    norm = np.sqrt(t0[0] ** 2 + t0[1] ** 2 + t0[2] ** 2)
    t = np.empty(3)
    for k in range(3):
        t[k] = t0[k] / norm
    r2, den = np.empty(n), np.empty(n)
    _sampson2_one(t, w, a, b_u, P2, Q2, r2, den)
    best_c = _truncated(r2, thr2)
    best_t, best_r2 = t.copy(), r2.copy()
    r2n, denn = np.empty(n), np.empty(n)
    M = np.empty((3, 3))
    for _ in range(iterations):
        M[:] = 0.0
        count = 0
        for i in range(n):
            if r2[i] < thr2:
                count += 1
                wt = 1.0 / max(den[i], 1e-300)
                for p in range(3):
                    for q in range(3):
                        M[p, q] += wt * w[i, p] * w[i, q]
        if count < 3:
            break
        tn = _least_eigenvector(M)
        _sampson2_one(tn, w, a, b_u, P2, Q2, r2n, denn)
        c = _truncated(r2n, thr2)
        if not c < best_c * (1.0 - 1e-9):
            break
        best_c = c
        for k in range(3):
            best_t[k] = tn[k]
        for i in range(n):
            best_r2[i], r2[i], den[i] = r2n[i], r2n[i], denn[i]
    return best_t, best_r2


@numba.njit(cache=True, nogil=True)
def _rotated(eta, b_v, b_u, Q_v):  # pragma: no cover - compiled
    """``a = Rz(eta) b_v``, ``w = a x b_u`` (n, 3) and ``Q2`` (2, 3), rows 0, 1 of
    ``Q_v^T Rz^T``, at one yaw."""
    n = b_v.shape[0]
    c, s = np.cos(eta), np.sin(eta)
    a = np.empty((n, 3))
    w = np.empty((n, 3))
    for i in range(n):
        a[i, 0] = c * b_v[i, 0] - s * b_v[i, 1]
        a[i, 1] = s * b_v[i, 0] + c * b_v[i, 1]
        a[i, 2] = b_v[i, 2]
        w[i, 0] = a[i, 1] * b_u[i, 2] - a[i, 2] * b_u[i, 1]
        w[i, 1] = a[i, 2] * b_u[i, 0] - a[i, 0] * b_u[i, 2]
        w[i, 2] = a[i, 0] * b_u[i, 1] - a[i, 1] * b_u[i, 0]
    Q2 = np.empty((2, 3))  # Q2[k, j] = sum_m Q_v[m, k] Rz[j, m]
    for k in range(2):
        Q2[k, 0] = c * Q_v[0, k] - s * Q_v[1, k]
        Q2[k, 1] = s * Q_v[0, k] + c * Q_v[1, k]
        Q2[k, 2] = Q_v[2, k]
    return a, w, Q2


@numba.njit(cache=True, nogil=True)
def _searched_start(t0, w, a, b_u, P2, Q2, thr2, samples, seed):  # pragma: no cover
    """The best of ``t0`` and ``samples`` two-match translations ``w_i x w_j`` by the
    truncated cost (for a known rotation each match is one linear constraint ``w_i . t =
    0``, so two fix ``t``), scored on an even subsample of at most 100 matches (the IRLS
    fit from the winner uses them all). Deterministic: the pairs come from an LCG seeded
    by ``seed``."""
    every = max(1, w.shape[0] // 100)
    w, a, b_u = w[::every], a[::every], b_u[::every]
    n = w.shape[0]
    r2, den = np.empty(n), np.empty(n)
    _sampson2_one(t0, w, a, b_u, P2, Q2, r2, den)
    best_c = _truncated(r2, thr2)
    best = t0.copy()
    if n < 2:
        return best
    state = np.uint64(seed) * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
    t = np.empty(3)
    for _ in range(samples):
        state = state * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
        i = int((state >> np.uint64(33)) % np.uint64(n))
        state = state * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
        j = int((state >> np.uint64(33)) % np.uint64(n))
        if i == j:
            continue
        t[0] = w[i, 1] * w[j, 2] - w[i, 2] * w[j, 1]
        t[1] = w[i, 2] * w[j, 0] - w[i, 0] * w[j, 2]
        t[2] = w[i, 0] * w[j, 1] - w[i, 1] * w[j, 0]
        norm = np.sqrt(t[0] ** 2 + t[1] ** 2 + t[2] ** 2)
        if norm < 1e-12:
            continue
        for k in range(3):
            t[k] /= norm
        _sampson2_one(t, w, a, b_u, P2, Q2, r2, den)
        c = _truncated(r2, thr2)
        if c < best_c:
            best_c = c
            best[:] = t
    return best


@numba.njit(cache=True, nogil=True)
def _cost_at(
    eta, t0, b_v, b_u, P2, Q_v, thr2, iterations, cos_noise, samples, seed
):  # pragma: no cover - compiled
    """Cost (A1) at yaw ``eta`` and the fitted translation: the fit from ``t0``, or from
    the best of ``samples`` two-match translations where that ends cheaper."""
    a, w, Q2 = _rotated(eta, b_v, b_u, Q_v)
    cost, t = _fitted_cost(t0, a, w, b_u, P2, Q2, thr2, iterations, cos_noise)
    if samples > 0:
        # Searched from the fit's end, so the search only replaces it with a better start.
        t1 = _searched_start(t, w, a, b_u, P2, Q2, thr2, samples, seed)
        if np.any(t1 != t):
            c1, t1 = _fitted_cost(t1, a, w, b_u, P2, Q2, thr2, iterations, cos_noise)
            if c1 < cost:
                return c1, t1
    return cost, t


@numba.njit(cache=True, nogil=True)
def _fitted_cost(t0, a, w, b_u, P2, Q2, thr2, iterations, cos_noise):  # pragma: no cover
    """(A1) of the IRLS fit from ``t0`` at one yaw (``_rotated``), cheirality counted:
    ``(cost, t)``."""
    n = a.shape[0]
    t, r2 = _fit_translation(t0, w, a, b_u, P2, Q2, thr2, iterations)
    # Cheirality: a match behind a camera (for the better sign of t) is an outlier.
    # Midpoint depths (epipolar.triangulation_depths) are linear in t, so -t flips both
    # signs; near-parallel rays (within the noise) count as in front.
    side = np.empty(n, np.int8)  # bit 0: in front for +t, bit 1: for -t
    n_plus = n_minus = 0
    for i in range(n):
        vv = a[i, 0] ** 2 + a[i, 1] ** 2 + a[i, 2] ** 2
        uu = b_u[i, 0] ** 2 + b_u[i, 1] ** 2 + b_u[i, 2] ** 2
        ab = a[i, 0] * b_u[i, 0] + a[i, 1] * b_u[i, 1] + a[i, 2] * b_u[i, 2]
        at = a[i, 0] * t[0] + a[i, 1] * t[1] + a[i, 2] * t[2]
        bt = b_u[i, 0] * t[0] + b_u[i, 1] * t[1] + b_u[i, 2] * t[2]
        det = vv * uu - ab * ab
        flat = ab / np.sqrt(vv * uu) > cos_noise
        p = m = flat
        if abs(det) >= 1e-15:
            lv = (-at * uu + ab * bt) / det
            lu = (vv * bt - ab * at) / det
            p = (lv > 0 and lu > 0) or flat
            m = (lv < 0 and lu < 0) or flat
        side[i] = (1 if p else 0) + (2 if m else 0)
        if r2[i] < thr2:
            n_plus += 1 if p else 0
            n_minus += 1 if m else 0
    bit = 1 if n_plus >= n_minus else 2
    cost = 0.0
    for i in range(n):
        cost += r2[i] if ((side[i] & bit) and r2[i] < thr2) else thr2
    return cost, t


@numba.njit(cache=True, nogil=True)
def _profile_costs(
    b_v, b_u, P2, Q_v, eta_hat, offsets, t_hat, thr2, iterations, cos_noise, samples
):  # pragma: no cover - compiled
    """(A1) at every offset, outwards from the estimate (index ``half``): each fit starts
    from its inner neighbour's translation, so a basin is followed, or from the best of
    ``samples`` two-match translations where that is cheaper (a basin the path lost)."""
    m = offsets.shape[0]
    half = m // 2
    costs = np.empty(m)
    costs[half], t_mid = _cost_at(
        eta_hat + offsets[half], t_hat, b_v, b_u, P2, Q_v, thr2, iterations, cos_noise, 0, 0
    )
    for step in (-1, 1):
        t = t_mid
        for k in range(half + step, m if step > 0 else -1, step):
            costs[k], t = _cost_at(
                eta_hat + offsets[k], t, b_v, b_u, P2, Q_v, thr2, iterations, cos_noise,
                samples, k,
            )  # fmt: skip
    return costs


def _level_inputs(pts_v_px, pts_u_px, K_v, K_u, G_v, G_u, threshold_px):
    """What the compiled fits of (A1) take: level bearings ``b_v, b_u`` (n, 3), ``P2``
    (2, 3) and ``Q_v`` (3, 3) of ``F = P [t]_x Rz Q`` with ``Q = G_v K_v^-1``, the squared
    truncation and the cosine of the noise angle below which rays count as parallel."""
    x_v = normalized_from_pixel(np.asarray(pts_v_px, float), K_v)
    x_u = normalized_from_pixel(np.asarray(pts_u_px, float), K_u)
    b_v = np.ascontiguousarray(x_v @ G_v.T)
    b_u = np.ascontiguousarray(x_u @ G_u.T)
    P2 = np.ascontiguousarray((np.linalg.inv(K_u).T @ G_u.T)[:2])
    Q_v = np.ascontiguousarray(G_v @ np.linalg.inv(K_v))
    f_mean = 0.25 * (K_v[0, 0] + K_v[1, 1] + K_u[0, 0] + K_u[1, 1])
    cos_noise = float(np.cos(threshold_px / f_mean))
    return b_v, b_u, P2, Q_v, float(threshold_px) ** 2, cos_noise


def yaw_profile(
    pts_v_px: np.ndarray,
    pts_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    eta_hat_rad: float,
    t_u_from_v: np.ndarray,
    *,
    sigma_px: float,
    threshold_px: float,
    range_rad: float,
    step_rad: float,
    iterations: int = 4,
    search_samples: int = 0,
) -> YawProfile:
    """The profile (A1) of the pair's robust cost over yaw offsets in ``[-range, range]``.

    Parameters
    ----------
    pts_v_px, pts_u_px : (N, 2) float64
        Undistorted pixel coordinates of all matches (not only the inliers).
    K_v, K_u : (3, 3)
    G_v, G_u : (3, 3)
        ``R_level_from_cam`` of the two cameras (for inexact gravity, the gravity the
        refinement estimated, so that the estimate is an upright pose).
    eta_hat_rad : float
        The estimate, ``eta = theta_v - theta_u``.
    t_u_from_v : (3,)
        The estimate's translation direction (camera-u coordinates): the start of the
        fit at the estimate; each fit further out starts from its inner neighbour's.
    sigma_px, threshold_px : float
        Pixel noise (scale of ``dchi2``) and the truncation of (A1).
    range_rad, step_rad : float
        Grid half-width and spacing of the offsets.
    iterations : int
        IRLS steps of each fit.
    search_samples : int
        Two-match translations tried at each offset besides the inner neighbour's fit
        (0: the path only). With a narrow field of view one step of yaw moves the matches
        by tens of pixels, so a path that loses its basin stays lost: the low-texture
        ring's cam_34-cam_37 at seed 2, whose matches the true pose 26 deg away explains
        (42 of 51 within 2 px) as well as the estimate (36), had every offset at the
        truncation.

    Returns
    -------
    YawProfile

    Examples
    --------
    A well-conditioned pair: every offset of 3 deg or more costs more than 25 sigma^2.

    >>> from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
    >>> from pipeline.geometry.rotation import rot_z
    >>> rng = np.random.default_rng(1)
    >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> G = level_from_cam_from_tilt_roll(0.0, 0.0)
    >>> X_v = rng.uniform([-3, -2, 6], [3, 2, 12], (80, 3))
    >>> R = G.T @ rot_z(0.3) @ G; t = np.array([0.5, 0.0, 0.1])
    >>> px = lambda X: X[:, :2] / X[:, 2:] * 500 + [320, 240]
    >>> p = yaw_profile(px(X_v), px(X_v @ R.T + t), K, K, G, G, 0.3, t / np.linalg.norm(t),
    ...                 sigma_px=0.5, threshold_px=1.5, range_rad=0.1, step_rad=0.01)
    >>> p.dchi2[p.offsets_rad == 0].tolist(), bool(p.dchi2[np.abs(p.offsets_rad) > 0.05].min() > 25)
    ([0.0], True)
    """
    b_v, b_u, P2, Q_v, thr2, cos_noise = _level_inputs(
        pts_v_px, pts_u_px, K_v, K_u, G_v, G_u, threshold_px
    )
    half = max(int(round(range_rad / step_rad)), 1)
    offsets = np.arange(-half, half + 1) * step_rad
    t_hat_L = G_u @ (np.asarray(t_u_from_v, float) / np.linalg.norm(t_u_from_v))
    costs = _profile_costs(
        b_v, b_u, P2, Q_v, float(eta_hat_rad), offsets, t_hat_L, thr2, int(iterations),
        cos_noise, int(search_samples),
    )  # fmt: skip
    s2 = max(float(sigma_px), 1e-6) ** 2
    return YawProfile(offsets, (costs - costs[half]) / s2, float(sigma_px))


def translations_at_yaws(
    pts_v_px: np.ndarray,
    pts_u_px: np.ndarray,
    K_v: np.ndarray,
    K_u: np.ndarray,
    G_v: np.ndarray,
    G_u: np.ndarray,
    etas_rad: np.ndarray,
    t_u_from_v: np.ndarray,
    *,
    threshold_px: float,
    iterations: int = 4,
    search_samples: int = 0,
) -> np.ndarray:
    """The translation of the upright model fitted at each of several yaws, as in (A1).

    Each fit starts from ``t_u_from_v`` and from the best of ``search_samples`` two-match
    translations (:func:`yaw_profile`); returns the unit translations in camera-u
    coordinates, shape (K, 3): the starts of a refinement at those yaws
    (:meth:`pipeline.two_view.upright._GravityPriorFit.best_of_yaw_starts`).
    """
    b_v, b_u, P2, Q_v, thr2, cos_noise = _level_inputs(
        pts_v_px, pts_u_px, K_v, K_u, G_v, G_u, threshold_px
    )
    t0 = G_u @ (np.asarray(t_u_from_v, float) / np.linalg.norm(t_u_from_v))
    out = np.empty((len(etas_rad), 3))
    for k, eta in enumerate(np.asarray(etas_rad, float)):
        _, t_L = _cost_at(
            float(eta), t0, b_v, b_u, P2, Q_v, thr2, int(iterations), cos_noise,
            int(search_samples), k,
        )  # fmt: skip
        out[k] = G_u.T @ t_L
    return out
