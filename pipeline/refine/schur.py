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
(SuperLU). For small enough systems ``matrix_from_products`` also builds ``S`` dense, by
one dense matrix product.
"""

from __future__ import annotations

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
        Largest number of free camera parameters solved densely.
    dense_entries : int
        Largest ``N b_c x M b_p`` for which ``matrix_from_products`` lays ``W`` out dense
        (80 MB at the default).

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
        dense_entries: int = 10_000_000,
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
        self.dense_entries = int(dense_entries)
        self._flat = None
        self._dense = None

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
        """``S = U - B W^T`` with ``B`` the blocks ``W_o V_j^-1`` already formed: one
        sparse product instead of two (the Gauss-Newton step needs ``B`` for its
        right-hand side anyway).

        When ``S`` has at most ``dense_max`` rows, ``B`` at most ``dense_entries``
        entries and the dense product costs fewer than 25 times the sparse one's flops,
        ``B`` and ``W`` are laid out dense and ``S`` is one matrix product (an
        ``ndarray``; ``solve`` and ``inverse_block`` take either): 3.5x faster than the
        sparse product on fountain-P11 (11 cameras, 25 000 observations, long tracks);
        on configs/grid_10x10.yaml (52 cameras, short tracks) it was 3x slower, hence the
        cost test.
        """
        n, m = self.N * self.bc, self.M * self.bp
        if self._dense is None:
            # Flops of the dense product against those of the sparse one (a b_c x b_c
            # block per pair of observations of a point), at the measured ~25x lower cost
            # per flop of the dense product (BLAS against scipy's sparse kernels).
            pairs = float(np.sum(np.bincount(self._obs_point, minlength=self.M) ** 2.0))
            sparse_flops = pairs * self.bc * self.bc * self.bp
            self._dense = (
                n <= self.dense_max
                and n * m <= self.dense_entries
                and n * n * m < 25.0 * sparse_flops
            )
        if not self._dense:
            Bm = self.W(B_obs).tocsr()
            return (
                self._blockdiag(U, self.N, self.bc).tocsr() - Bm @ self.W(H_cp_obs).tocsr().T
            ).tocsr()
        if self._flat is None:
            rows = self._obs_camera[:, None, None] * self.bc + np.arange(self.bc)[:, None]
            cols = self._obs_point[:, None, None] * self.bp + np.arange(self.bp)[None, :]
            self._flat = (rows * m + cols).ravel()
        Bd = np.zeros(n * m)
        Wd = np.zeros(n * m)
        Bd[self._flat] = B_obs.ravel()
        Wd[self._flat] = H_cp_obs.ravel()
        S = -(Bd.reshape(n, m) @ Wd.reshape(n, m).T)
        for i in range(self.N):
            S[i * self.bc : (i + 1) * self.bc, i * self.bc : (i + 1) * self.bc] += U[i]
        return S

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
