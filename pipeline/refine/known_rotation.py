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

Robust sparse least squares: iteratively reweighted, each observation weighted by
``1 / depth^2`` (so its residual is an angle) times a Cauchy weight of its angular
residual in pixels (``scale_px``), with rays behind a camera given zero weight.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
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
        Reweighted solves.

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
    c = np.zeros((N, 3))
    X = np.zeros((M, 3))
    res = np.zeros(len(ci))
    depth = np.ones(len(ci))
    rcs = ReducedCameraSystem(ci, pj, N, M, 3, 3)
    it = 0
    while it < iterations:
        it += 1
        A = w[:, None, None] * P
        Hpp = scatter_add(pj, A, M)
        Hpp += 1e-12 * np.einsum("mii->m", Hpp)[:, None, None] * np.eye(3) + 1e-300 * np.eye(3)
        Hinv = np.linalg.inv(Hpp)
        # S = Hcc - Hcp Hpp^-1 Hpc (the signs of Hcp = -A cancel), sparse.
        S = rcs.matrix(scatter_add(ci, A, N), A, Hinv)
        fr = np.flatnonzero(np.repeat(free, 3))
        Sf = S[fr][:, fr]
        Sf = 0.5 * (Sf + Sf.T)
        if fr.size <= rcs.dense_max:
            vec = np.linalg.eigh(Sf.toarray())[1][:, :1]
        else:
            # Shift-invert just below 0: the smallest eigenvalue is ~0 (the scale).
            shift = -1e-9 * float(Sf.diagonal().mean())
            vec = spla.eigsh(Sf.tocsc(), k=1, sigma=shift, which="LM")[1]
        c = np.zeros(3 * N)
        c[fr] = vec[:, 0]
        c = c.reshape(N, 3)
        b = scatter_add(pj, np.einsum("nij,nj->ni", A, c[ci]), M)
        X = np.einsum("mij,mj->mi", Hinv, b)
        depth = np.einsum("ni,ni->n", d, X[pj] - c[ci])
        if np.sum(w * np.sign(depth)) < 0:  # the sign of the null vector
            c, X, depth = -c, -X, -depth
        perp = np.linalg.norm(np.einsum("nij,nj->ni", P, X[pj] - c[ci]), axis=1)
        res = f[ci] * perp / np.maximum(np.abs(depth), 1e-300)
        cauchy = 1.0 + (res / scale_px) ** 2
        dpos = np.where(depth > 0, depth, 1.0)
        w = np.where(depth > 0, 1.0 / (dpos**2 * cauchy), 0.0)
        # Normalise the weights (their scale is arbitrary) to keep the numbers tame.
        wm = np.median(w[w > 0]) if np.any(w > 0) else 1.0
        w = w / wm
    return KnownRotationSolution(c, X, res, depth, it)
