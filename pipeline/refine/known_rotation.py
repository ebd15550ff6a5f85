"""Camera positions and points when every rotation is known: a linear problem.

With ``R_i = Rz(yaw_i) G_i`` fixed (the two-step yaws and the given gravity), the ray of
observation ``o`` (camera ``i``, point ``j``) has the world direction ``d_o = R_i x_o``
(``x_o = K^-1 (u, v, 1)``), and ``X_j - c_i`` must be parallel to it:
``P_o (X_j - c_i) = 0`` with ``P_o = I - d_o d_o^T``. That is linear and homogeneous in
the positions ``c`` and points ``X`` (no translation averaging is needed: the points tie
every camera of a track together). The points are eliminated exactly (each ``X_j``
appears in its own 3 x 3 block), leaving a ``3N x 3N`` system in the positions; with
``c_anchor = 0`` its null vector of unit norm (smallest eigenvector) is the solution up
to sign (chosen so that most points lie in front of the cameras) and scale.

Scale. The null vector is unique only when every part of the component is tied to the
rest by points seen from both sides. A component that is a chain of pairs (cameras
``u - v - w`` with no point seen by all three) has one free scale per link, and the least
eigenvector then puts all of its norm on one link and collapses the others onto their
cameras: on ``configs/grid_10x10.yaml`` (320 x 240 images, 108 edges for 96 cameras) two
components lost every track that way and a third 9 of its 52 cameras. So each pair of
cameras sharing ``min_shared`` tracks gets a spring ``b_ik . (c_k - c_i) = L_ik`` along
its baseline direction ``b_ik`` (from the shared rays, ``_pair_baselines``), weighted
``baseline_prior`` times the mean diagonal of the reduced system: ``L = 1`` in the first
solve, then each spring's current length, so the springs fix each link's scale and sign
and hardly bend the shape the points determine. The system is then an ordinary sparse
positive definite one.

Robust sparse least squares: iteratively reweighted, each observation weighted by
``1 / depth^2`` (so its residual is an angle; depths floored at a tenth of the median,
since near-zero depths would take all the weight) times a Cauchy weight of its angular
residual in pixels (``scale_px``), with rays behind a camera given zero weight. The
iterate with the most observations in front and within ``2 scale_px`` is returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from pipeline.refine.bundle import scatter_add
from pipeline.refine.schur import ReducedCameraSystem

__all__ = ["KnownRotationSolution", "solve_known_rotation"]


@dataclass(frozen=True)
class KnownRotationSolution:
    """Positions and points from known rotations.

    Attributes
    ----------
    position : (N, 3) float64
        Camera centres, anchor at 0, unit norm over all cameras (arbitrary scale).
    points : (M, 3) float64
    residual_px : (n,) float64
        Angular residual of each observation times the focal length, pixels.
    depth : (n,) float64
        ``d_o . (X_j - c_i)`` (positive in front of the camera).
    iterations : int
    """

    position: np.ndarray
    points: np.ndarray
    residual_px: np.ndarray
    depth: np.ndarray
    iterations: int


def _pair_baselines(d, ci, pj, N, min_shared):
    """Unit baseline ``c_k - c_i`` of camera pairs sharing ``min_shared`` tracks (pairs of
    observations at most 3 apart in a track's order; every neighbouring pair).

    With the rotations known, the rays of one point in cameras ``i`` and ``k`` and the
    baseline are coplanar: ``(d_i x d_k) . (c_k - c_i) = 0`` (the epipolar constraint,
    linear in the baseline); its direction is the least eigenvector of ``sum n n^T``,
    ``n = d_i x d_k`` (weighted by the parallax ``|n|``), its sign the one that puts most
    points in front of both cameras. A pair whose least two eigenvalues are within a
    factor 10 (a short baseline, or rays all in one plane) gives none.
    Returns ``(i, k, b)``: (m,), (m,) int and (m, 3) unit vectors, ``i < k``.
    """
    order = np.argsort(pj, kind="stable")
    ci_s, pj_s, d_s = ci[order], pj[order], d[order]
    start = np.flatnonzero(np.r_[True, pj_s[1:] != pj_s[:-1]])
    length = np.diff(np.r_[start, len(pj_s)])
    rows_i, rows_k = [], []
    # Observations up to 3 apart in each track (sorted by camera): linear in the track
    # length, and enough to tie every camera of a track to its neighbours.
    lmax = int(length.max(initial=0))
    for a in range(lmax):
        for b in range(a + 1, min(a + 4, lmax)):
            t = start[length > b]
            rows_i.append(t + a)
            rows_k.append(t + b)
    if not rows_i:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros((0, 3))
    oi, ok = np.concatenate(rows_i), np.concatenate(rows_k)
    swap = ci_s[oi] > ci_s[ok]
    oi, ok = np.where(swap, ok, oi), np.where(swap, oi, ok)
    di, dk = d_s[oi], d_s[ok]
    n = np.cross(di, dk)
    pair = ci_s[oi] * N + ci_s[ok]
    uq, inv = np.unique(pair, return_inverse=True)
    count = np.bincount(inv, minlength=len(uq))
    M = scatter_add(inv, n[:, :, None] * n[:, None, :], len(uq))
    w, V = np.linalg.eigh(M)
    b = V[:, :, 0]
    ok_pair = (count >= min_shared) & (w[:, 0] <= 0.1 * w[:, 1])
    # Depths of each point along the two rays for the baseline b: l_i d_i - l_k d_k = b.
    bb = b[inv]
    cos = np.einsum("ni,ni->n", di, dk)
    den = np.maximum(1.0 - cos**2, 1e-12)
    pi_, pk_ = np.einsum("ni,ni->n", di, bb), np.einsum("ni,ni->n", dk, bb)
    li = (pi_ - cos * pk_) / den
    lk = (cos * pi_ - pk_) / den
    vote = np.bincount(inv, weights=np.sign(li) + np.sign(lk), minlength=len(uq))
    b = np.where((vote < 0)[:, None], -b, b)
    keep = np.flatnonzero(ok_pair)
    return uq[keep] // N, uq[keep] % N, b[keep]


def solve_known_rotation(
    R_world_from_cam: np.ndarray,
    rays_cam: np.ndarray,
    obs_camera: np.ndarray,
    obs_point: np.ndarray,
    num_points: int,
    anchor: int,
    *,
    focal_px: np.ndarray | None = None,
    scale_px: float = 2.0,
    iterations: int = 5,
    baseline_prior: float = 1e-5,
    min_shared: int = 5,
) -> KnownRotationSolution:
    """Positions and points from known rotations (module docstring).

    Parameters
    ----------
    R_world_from_cam : (N, 3, 3)
    rays_cam : (n, 3)
        ``K^-1 (u, v, 1)`` of each observation (optical frame).
    obs_camera, obs_point : (n,) int
    num_points : int
    anchor : int
        Camera placed at the origin.
    focal_px : (N,) float, optional
        Focal length per camera, to express angular residuals in pixels (default 1).
    scale_px : float
        Cauchy scale of the reweighting, pixels.
    iterations : int
        Reweighted solves; the one with the most observations in front and within
        ``2 scale_px`` is returned.
    baseline_prior : float
        Weight of the baseline springs (module docstring, "Scale"), relative to the mean
        diagonal of the reduced position system; 0: the homogeneous problem's least
        eigenvector instead.
    min_shared : int
        Tracks two cameras must share for their baseline to get a spring.

    Returns
    -------
    KnownRotationSolution
    """
    R = np.asarray(R_world_from_cam, float)
    N = len(R)
    ci = np.asarray(obs_camera, np.int64)
    pj = np.asarray(obs_point, np.int64)
    M = int(num_points)
    d = np.einsum("nij,nj->ni", R[ci], np.asarray(rays_cam, float))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    f = np.ones(N) if focal_px is None else np.asarray(focal_px, float)
    w = np.ones(len(ci))
    # Cameras without observations (other components) would add exact null vectors.
    free = np.bincount(ci, minlength=N) > 0
    free[anchor] = False
    rcs = ReducedCameraSystem(ci, pj, N, M, 3, 3)
    fr = np.flatnonzero(np.repeat(free, 3))
    ei, ek, eb = (
        _pair_baselines(d, ci, pj, N, min_shared)
        if baseline_prior > 0
        else (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))
    )
    B = None
    if len(ei):
        # Row e: eb_e . (c_k - c_i), over the free position coordinates.
        rows = np.repeat(np.arange(len(ei)), 6)
        cols = np.column_stack([3 * ek[:, None] + np.arange(3), 3 * ei[:, None] + np.arange(3)])
        vals = np.column_stack([eb, -eb])
        B = sp.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(len(ei), 3 * N))[:, fr]
        target = np.ones(len(ei))
    best, best_score = None, -1
    it = 0
    while it < iterations:
        it += 1
        A = w[:, None, None] * P
        Hpp = scatter_add(pj, A, M)
        Hpp += 1e-12 * np.einsum("mii->m", Hpp)[:, None, None] * np.eye(3) + 1e-300 * np.eye(3)
        Hinv = np.linalg.inv(Hpp)
        # S = Hcc - Hcp Hpp^-1 Hpc (the signs of Hcp = -A cancel), sparse.
        S = rcs.matrix(scatter_add(ci, A, N), A, Hinv)
        Sf = S[fr][:, fr]
        Sf = 0.5 * (Sf + Sf.T)
        c = np.zeros(3 * N)
        if B is not None:
            mu = baseline_prior * float(Sf.diagonal().mean())
            lhs = (Sf + mu * (B.T @ B)).tocsc()
            c[fr] = spla.spsolve(lhs, mu * (B.T @ target))
        elif fr.size <= rcs.dense_max:
            c[fr] = np.linalg.eigh(Sf.toarray())[1][:, 0]
        else:
            # Shift-invert just below 0: the smallest eigenvalue is ~0 (the scale).
            shift = -1e-9 * float(Sf.diagonal().mean())
            c[fr] = spla.eigsh(Sf.tocsc(), k=1, sigma=shift, which="LM")[1][:, 0]
        c = c.reshape(N, 3)
        b = scatter_add(pj, np.einsum("nij,nj->ni", A, c[ci]), M)
        X = np.einsum("mij,mj->mi", Hinv, b)
        depth = np.einsum("ni,ni->n", d, X[pj] - c[ci])
        if B is None and np.sum(w * np.sign(depth)) < 0:  # the sign of the null vector
            c, X, depth = -c, -X, -depth
        perp = np.linalg.norm(np.einsum("nij,nj->ni", P, X[pj] - c[ci]), axis=1)
        res = f[ci] * perp / np.maximum(np.abs(depth), 1e-300)
        score = int(np.count_nonzero((depth > 0) & (res <= 2.0 * scale_px)))
        if score >= best_score:
            best, best_score = (c, X, res, depth), score
        cauchy = 1.0 + (res / scale_px) ** 2
        # The depth weight (residuals as angles) with a floor: near-zero depths would
        # otherwise take all the weight and pull points onto the cameras.
        pos_d = depth[depth > 0]
        floor = 0.1 * float(np.median(pos_d)) if pos_d.size else 1.0
        dpos = np.maximum(depth, floor)
        w = np.where(depth > 0, 1.0 / (dpos**2 * cauchy), 0.0)
        # Normalise the weights (their scale is arbitrary) to keep the numbers tame.
        wm = np.median(w[w > 0]) if np.any(w > 0) else 1.0
        w = w / wm
        if B is not None:
            # The springs at the current lengths: they hold each part's scale, not shape.
            length = B @ c.reshape(-1)[fr]
            pos_l = length[length > 0]
            lo = 0.1 * float(np.median(pos_l)) if pos_l.size else 1.0
            target = np.maximum(length, lo)
    c, X, res, depth = best
    nrm = max(float(np.linalg.norm(c)), 1e-300)
    return KnownRotationSolution(c / nrm, X / nrm, res, depth / nrm, it)
