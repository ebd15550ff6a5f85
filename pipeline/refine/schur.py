"""The reduced camera system of a bundle problem, sparse (points eliminated exactly).

A Gauss-Newton system over cameras ``c`` (``b_c`` parameters each) and points ``p``
(``b_p`` each) whose point block is block-diagonal,

    [ U    W ] [dc]   [g_c]
    [ W^T  V ] [dp] = [g_p],     V = blockdiag(V_j),

is solved by the Schur complement ``S = U - W V^-1 W^T`` (Triggs et al., *Bundle
Adjustment - A Modern Synthesis*, 2000, Sec. 6.1; the "reduced camera system"):
``S dc = g_c - W V^-1 g_p``, then ``dp = V^-1 (g_p - W^T dc)``. Here ``W`` is a
``scipy.sparse`` BSR matrix with one ``b_c x b_p`` block per observation (a camera sees
a point at most once), so building ``S`` is two sparse products in compiled code and
its memory grows with the camera pairs that share points, not with ``N^2``. The system
is solved densely (Cholesky) up to ``dense_max`` free parameters, else by a sparse LU
(SuperLU). Up to ``dense_max`` rows ``matrix_from_products`` builds ``S`` dense instead,
from the pairs of observations of each point (``_CameraPairs``).
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["ReducedCameraSystem"]


class ReducedCameraSystem:
    """The structure of ``W`` for fixed observations, reused across iterations.

    Parameters
    ----------
    obs_camera, obs_point : (n,) int
        Camera and point of each observation (no camera-point pair twice).
    num_cameras, num_points : int
    camera_block, point_block : int
        Parameters per camera (``b_c``) and per point (``b_p``).
    dense_max : int
        Largest number of free camera parameters solved densely, and of rows of ``S``
        that ``matrix_from_products`` builds dense.
    max_pairs : int
        Most pairs of observations of one point (camera of the first <= of the second)
        that ``matrix_from_products`` gathers for the dense build (each holds two
        ``b_c x b_p`` blocks: 290 MB at the default with 6 x 3); beyond, the sparse
        product.

    Examples
    --------
    One camera parameter, one point parameter, two observations of one point: the
    reduced system of ``U = 2 I``, ``W = [1, 1]^T``, ``V = 2`` is ``2 I - 0.5``.

    >>> rcs = ReducedCameraSystem(np.array([0, 1]), np.array([0, 0]), 2, 1, 1, 1)
    >>> S = rcs.matrix(np.full((2, 1, 1), 2.0), np.ones((2, 1, 1)), np.full((1, 1, 1), 0.5))
    >>> S.toarray().tolist()
    [[1.5, -0.5], [-0.5, 1.5]]
    """

    def __init__(
        self,
        obs_camera: np.ndarray,
        obs_point: np.ndarray,
        num_cameras: int,
        num_points: int,
        camera_block: int,
        point_block: int,
        dense_max: int = 2000,
        max_pairs: int = 1_000_000,
    ):
        ci = np.asarray(obs_camera, np.int64)
        pj = np.asarray(obs_point, np.int64)
        self.order = np.argsort(ci, kind="stable")
        self.indices = pj[self.order]
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(ci, minlength=num_cameras))])
        self.N, self.M = int(num_cameras), int(num_points)
        self.bc, self.bp = int(camera_block), int(point_block)
        self.dense_max = int(dense_max)
        self._obs_camera, self._obs_point = ci, pj
        self.max_pairs = int(max_pairs)
        self._pairs: _CameraPairs | bool | None = None  # False: the sparse product

    def W(self, H_cp_obs: np.ndarray) -> sp.bsr_matrix:
        """``W`` (``N b_c x M b_p``) from one ``(b_c, b_p)`` block per observation."""
        return sp.bsr_matrix(
            (np.ascontiguousarray(H_cp_obs[self.order]), self.indices, self.indptr),
            shape=(self.N * self.bc, self.M * self.bp),
        )

    def _blockdiag(self, blocks: np.ndarray, n: int, b: int) -> sp.bsr_matrix:
        return sp.bsr_matrix(
            (np.ascontiguousarray(blocks), np.arange(n), np.arange(n + 1)), shape=(n * b, n * b)
        )

    def matrix(self, U: np.ndarray, H_cp_obs: np.ndarray, V_inv: np.ndarray) -> sp.csr_matrix:
        """``S = U - W V^-1 W^T`` (CSR), ``U`` (N, b_c, b_c), ``V_inv`` (M, b_p, b_p)."""
        W = self.W(H_cp_obs).tocsr()
        WV = W @ self._blockdiag(V_inv, self.M, self.bp).tocsr()
        return (self._blockdiag(U, self.N, self.bc).tocsr() - WV @ W.T).tocsr()

    def matrix_from_products(
        self, U: np.ndarray, B_obs: np.ndarray, H_cp_obs: np.ndarray
    ) -> sp.csr_matrix | np.ndarray:
        """``S = U - B W^T`` with ``B`` the blocks ``W_o V_j^-1`` already formed (the
        Gauss-Newton step needs them for its right-hand side anyway).

        ``S`` is symmetric (``V_j`` is). Up to ``dense_max`` rows and ``max_pairs`` pairs
        it is an ``ndarray`` (``solve`` and ``inverse_block`` take either) built by
        ``_CameraPairs``: 2.7-4.8x faster than the sparse product on squirrel36 and
        configs/grid_5x5.yaml, 1.6x on the low-texture ring, 1.25x faster than the dense
        product of all of ``B`` and ``W`` that fountain-P11's long tracks used to take.
        Else one sparse product.
        """
        if self._pairs is None:
            dense = (
                self.N * self.bc <= self.dense_max
                and _CameraPairs.count(self._obs_point, self.M) <= self.max_pairs
            )
            self._pairs = (
                _CameraPairs(self._obs_camera, self._obs_point, self.N, self.M) if dense else False
            )
        if self._pairs is False:
            Bm = self.W(B_obs).tocsr()
            return (
                self._blockdiag(U, self.N, self.bc).tocsr() - Bm @ self.W(H_cp_obs).tocsr().T
            ).tocsr()
        return self._pairs.reduced_matrix(U, B_obs, H_cp_obs)

    def solve(self, S: sp.csr_matrix | np.ndarray, rhs: np.ndarray, free: np.ndarray) -> np.ndarray:
        """``S_ff x_f = rhs_f`` over the free parameters (``free``: (N b_c,) bool); 0 elsewhere."""
        x = np.zeros(len(rhs))
        idx = np.flatnonzero(free)
        if idx.size == 0:
            return x
        if isinstance(S, np.ndarray):
            A = S[np.ix_(idx, idx)]
            try:
                x[idx] = scipy.linalg.cho_solve(scipy.linalg.cho_factor(A), rhs[idx])
            except (np.linalg.LinAlgError, ValueError):
                x[idx] = np.linalg.lstsq(A, rhs[idx], rcond=None)[0]
            return x
        Sf = S[idx][:, idx]
        if idx.size <= self.dense_max:
            A = Sf.toarray()
            try:
                x[idx] = scipy.linalg.cho_solve(scipy.linalg.cho_factor(A), rhs[idx])
            except (np.linalg.LinAlgError, ValueError):
                x[idx] = np.linalg.lstsq(A, rhs[idx], rcond=None)[0]
            return x
        x[idx] = spla.splu(Sf.tocsc()).solve(rhs[idx])
        return x

    def inverse_diagonal(self, S: sp.csr_matrix, free: np.ndarray, which: np.ndarray) -> np.ndarray:
        """Diagonal of ``S_ff^-1`` at the free parameters ``which`` (indices into N b_c)."""
        return np.diag(self.inverse_block(S, free, which)).copy()

    def inverse_block(self, S: sp.csr_matrix, free: np.ndarray, which: np.ndarray) -> np.ndarray:
        """The block ``(S_ff^-1)[which, which]`` (``which``: free indices into N b_c).

        With ``S`` the Gauss-Newton information of the cameras (points marginalised),
        this is the covariance of the parameters ``which`` up to the residual variance,
        the other cameras' parameters marginalised too.
        """
        idx = np.flatnonzero(free)
        pos = np.searchsorted(idx, which)
        E = np.zeros((idx.size, len(pos)))
        E[pos, np.arange(len(pos))] = 1.0
        dense = isinstance(S, np.ndarray)
        Sf = S[np.ix_(idx, idx)] if dense else S[idx][:, idx]
        if dense or idx.size <= self.dense_max:
            A = Sf if dense else Sf.toarray()
            try:
                X = scipy.linalg.cho_solve(scipy.linalg.cho_factor(A), E)
            except (np.linalg.LinAlgError, ValueError):
                X = np.linalg.pinv(A) @ E
        else:
            X = spla.splu(Sf.tocsc()).solve(E)
        B = X[pos]
        return 0.5 * (B + B.T)


class _CameraPairs:
    """The observation pairs of ``S``'s blocks, grouped by the pair of cameras.

    Block ``(c, d)`` of ``B W^T`` is ``sum_j B_cj W_dj^T`` over the points ``j`` both
    cameras see. The pairs ``(o, o')`` of observations of one point with ``camera(o) <=
    camera(o')`` are sorted by camera pair once; each build subtracts ``B_o W_o'^T`` of
    every pair from its camera pair's block in one compiled loop
    (``_subtract_pair_products``), and mirrors the upper blocks (transposed) below.
    """

    def __init__(self, obs_camera: np.ndarray, obs_point: np.ndarray, N: int, M: int):
        ci, pj = obs_camera, obs_point
        self.N = N
        order = np.argsort(pj, kind="stable")
        count = np.bincount(pj, minlength=M)
        # Every observation (in point order) with each observation of its point.
        k = count[pj[order]]
        first = np.repeat(order, k)
        start = np.concatenate([[0], np.cumsum(count)])[:-1]
        within = np.arange(first.size) - np.repeat(np.cumsum(k) - k, k)
        second = order[np.repeat(start[pj[order]], k) + within]
        # Each pair once; a camera sees a point once, so a same-camera pair is an
        # observation with itself.
        upper = ci[first] <= ci[second]
        first, second = first[upper], second[upper]
        key = ci[first] * N + ci[second]
        s = np.argsort(key, kind="stable")
        self.first, self.second, key = first[s], second[s], key[s]
        pair_key = np.unique(key)
        self.cam_a, self.cam_b = pair_key // N, pair_key % N
        # The cameras of each observation pair (a <= b).
        self.pair_cam_a, self.pair_cam_b = ci[self.first], ci[self.second]

    @staticmethod
    def count(obs_point: np.ndarray, M: int) -> int:
        """Pairs a ``_CameraPairs`` would hold: ``(k^2 + k) / 2`` per point of ``k`` views."""
        k = np.bincount(obs_point, minlength=M).astype(np.int64)
        return int(np.sum(k * k + k) // 2)

    def reduced_matrix(self, U: np.ndarray, B_obs: np.ndarray, H_cp_obs: np.ndarray) -> np.ndarray:
        """Dense ``U - B W^T`` (``ReducedCameraSystem.matrix_from_products``)."""
        N = self.N
        bc = B_obs.shape[1]
        S = np.zeros((N, N, bc, bc))
        _subtract_pair_products(
            np.ascontiguousarray(B_obs, dtype=np.float64),
            np.ascontiguousarray(H_cp_obs, dtype=np.float64),
            self.first,
            self.second,
            self.pair_cam_a,
            self.pair_cam_b,
            S,
        )
        off = self.cam_a != self.cam_b
        S[self.cam_b[off], self.cam_a[off]] = np.swapaxes(S[self.cam_a[off], self.cam_b[off]], 1, 2)
        S[np.arange(N), np.arange(N)] += U
        return S.transpose(0, 2, 1, 3).reshape(N * bc, N * bc)


@numba.njit(cache=True, nogil=True)
def _subtract_pair_products(B, W, first, second, cam_a, cam_b, S):  # pragma: no cover - compiled
    """``S[a, b] -= B[o] W[o']^T`` for every observation pair ``(o, o')`` of a point.

    Compiled: numpy's version gathered both blocks of every pair (``np.take``, 50-60 %
    of its time) and looped over the camera pairs in Python.
    """
    bc, bp = B.shape[1], B.shape[2]
    for p in range(first.shape[0]):
        o, q, a, b = first[p], second[p], cam_a[p], cam_b[p]
        for i in range(bc):
            for j in range(bc):
                s = 0.0
                for k in range(bp):
                    s += B[o, i, k] * W[q, j, k]
                S[a, b, i, j] -= s
