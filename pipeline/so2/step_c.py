"""Step C of the two-step estimators (paper eq. 16-18): the anchored weighted least squares,
its solver (dense Cholesky, sparse LU, AMG + CG), the yaw standard deviations and the finished
estimate; shared by the two-step methods and the baselines.
"""

from __future__ import annotations

import contextlib
import logging
import threading

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from pipeline.config import SO2Config
from pipeline.errors import ConfigError, NotConvergedError
from pipeline.geometry.angles import TWO_PI, q, wrap
from pipeline.graph.arrays import (
    laplacian,
)
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.so2.types import YawEstimate

__all__ = [
    "LaplacianSolver",
    "blas_limit",
    "finish_estimate",
    "solve_step_c",
    "yaw_std_rad",
]


logger = logging.getLogger(__name__)


# --- Step C: anchored weighted least squares (eq. 16-18) --------------------------------


#: Up to this many cameras the "direct" solver factors the grounded Laplacian densely
#: (LAPACK Cholesky): the same solution to rounding, without SuperLU's and scipy.sparse's
#: per-call costs (0.4 of 1.5 ms of a whole 9-camera estimate); the dense cost, N^3 / 3
#: flops, is still below them at this size.
_DENSE_CHOLESKY_MAX_CAMERAS = 64


class _DenseCholesky:
    """Cholesky factor of the grounded ``L' = L_w + d e_a e_a^T`` with SuperLU's ``solve``."""

    def __init__(self, lap: np.ndarray, anchor: int):
        d = lap[anchor, anchor]
        lap[anchor, anchor] += d if d > 0 else 1.0
        self._c = scipy.linalg.cho_factor(lap, lower=True, check_finite=False)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        return scipy.linalg.cho_solve(self._c, rhs, check_finite=False)


#: Held while a hierarchy is built: pyamg draws from NumPy's legacy global generator, which
#: two hierarchies built at once (two threads) would share.
_GLOBAL_RNG_LOCK = threading.Lock()


class _Background:
    """``fn()`` run in a daemon thread; :meth:`result` waits and returns it or re-raises."""

    def __init__(self, fn):
        self._out: list = []
        self._thread = threading.Thread(target=self._run, args=(fn,), daemon=True)
        self._thread.start()

    def _run(self, fn):
        try:
            self._out.append((True, fn()))
        except BaseException as exc:  # re-raised in the caller's thread by result()
            self._out.append((False, exc))

    def result(self):
        self._thread.join()
        ok, value = self._out[0]
        if not ok:
            raise value
        return value


class LaplacianSolver:
    """Solves ``L_w x = b`` with ``x_anchor = 0`` for one graph (the anchored Green matrix
    ``G`` of eq. 17, applied to right-hand sides ``b`` with zero sum).

    Grounding. With ``d`` the anchor's weighted degree, ``L' = L_w + d e_a e_a^T`` is symmetric
    positive definite, and for ``1^T b = 0`` its solution has ``x_a = 0`` (``1^T L' x = d x_a =
    1^T b``) and so solves ``L_w x = b``: the anchored solution, without removing a row.

    ``"direct"``: sparse LU of ``L'`` (symmetric mode, minimum-degree ordering on
    ``A^T + A``, no pivoting: a Cholesky in effect); a dense Cholesky up to
    ``_DENSE_CHOLESKY_MAX_CAMERAS`` cameras. ``"amg-cg"``: CG on ``L'`` preconditioned
    by one V-cycle of pyamg smoothed aggregation (of the diagonally scaled ``L'``:
    :meth:`_build_amg`), warm-started when an initial guess is given.
    The factorisation or hierarchy is built once and reused (step C, yaw standard deviations).

    :meth:`prepare_in_background` builds the AMG hierarchy in a thread while the caller
    computes ``K`` (the hierarchy depends on ``L_w`` only): the same hierarchy, bit for bit,
    so the same solution; it only overlaps two phases on a machine with a free core.
    """

    def __init__(
        self, graph: MeasurementGraph, config: SO2Config, lap: sp.csr_matrix | None = None
    ):
        self.n = graph.num_cameras
        self.anchor = int(graph.anchor)
        self.lap = laplacian(graph) if lap is None else lap
        self.rtol = float(config.cg_rtol)
        self.maxiter = int(config.cg_max_iterations)
        kind = config.solver
        if kind == "auto":
            kind = "direct" if self.n <= config.direct_max_cameras else "amg-cg"
        if kind not in ("direct", "amg-cg"):
            raise ConfigError(
                f"so2.solver: {config.solver!r} is not one of 'auto', 'direct', 'amg-cg'"
            )
        self.kind = kind
        self._grounded = None
        self._lu = None
        self._ml = None
        self._setup: _Background | None = None

    def grounded(self) -> sp.csr_matrix:
        """``L' = L_w + d e_a e_a^T`` (SPD for a connected graph with N >= 2)."""
        if self._grounded is None:
            lap = self.lap.tocsr(copy=True)
            a = self.anchor
            lo, hi = lap.indptr[a], lap.indptr[a + 1]
            pos = lo + np.flatnonzero(lap.indices[lo:hi] == a)
            d = float(lap.data[pos].sum()) if pos.size else 0.0
            bump = sp.csr_matrix(([d if d > 0 else 1.0], ([a], [a])), shape=lap.shape)
            self._grounded = (lap + bump).tocsr()
        return self._grounded

    def _factor(self):
        if self._lu is None and self.n <= _DENSE_CHOLESKY_MAX_CAMERAS:
            self._lu = _DenseCholesky(self.lap.toarray(), self.anchor)
        if self._lu is None:
            self._lu = spla.splu(
                self.grounded().tocsc(),
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        return self._lu

    def prepare_in_background(self) -> None:
        """Start building the AMG hierarchy in a thread (``"amg-cg"`` only; else nothing).

        The compiled cycle-basis and tree code release the GIL, and most of pyamg's setup runs
        in NumPy and scipy.sparse kernels that release it too: on 10^6 cameras the 5-6 s CPU
        of the hierarchy overlap the tree, the cycle basis and ``K`` (4-5 s). Only the first
        use of the hierarchy (:meth:`solve`) waits for it; an error in the thread is raised
        there.
        """
        if self.kind != "amg-cg" or self.n < 2 or self._ml is not None or self._setup is not None:
            return
        # Imports in this thread: a package imported by two threads at once can fail
        # (KeyError from importlib when solve's import of pyamg.krylov met the setup's).
        import pyamg  # noqa: F401
        import pyamg.krylov  # noqa: F401

        self.grounded()  # in this thread: the matrix is shared, built once
        self._setup = _Background(self._build_amg)

    def _amg(self):
        if self._ml is None and self._setup is not None:
            setup, self._setup = self._setup, None
            self._ml = setup.result()
        if self._ml is None:
            self._ml = self._build_amg()
        return self._ml

    def _build_amg(self):
        """The pyamg smoothed-aggregation hierarchy, on the diagonally scaled :meth:`grounded`.

        ``S = D^-1/2 L' D^-1/2`` (``D = diag(L')``, unit diagonal) with near-null vector
        ``D^1/2 1`` and Richardson prolongation smoothing ``P = (I - omega / rho(S) S) T``:
        in the unscaled basis that is pyamg's default Jacobi smoothing ``(I - omega / rho(D^-1
        L') D^-1 L') T`` (same spectrum), and the aggregation (symmetric strength) and the
        Gauss-Seidel smoothers are invariant under the scaling. What changes: ``rho(S)`` on
        the finest level is the Gershgorin bound (largest absolute row sum, about 2 on a
        Laplacian, an upper bound) instead of pyamg's restarted Arnoldi estimate, which was
        5 of the 6 s CPU of the setup at 10^6 cameras (90 products and a 15-vector Arnoldi
        basis of 10^6 entries); the coarse levels keep the estimate. Same CG iterations on
        the 10^6 grid (benchmarks/results/process/profile.md).

        Returns
        -------
        (hierarchy, d_inv_sqrt)
        """
        import pyamg

        mat = self.grounded()
        d = mat.diagonal()
        d_inv_sqrt = 1.0 / np.sqrt(d)
        rows = np.repeat(np.arange(self.n), np.diff(mat.indptr))
        scaled = sp.csr_array(
            (mat.data * d_inv_sqrt[rows] * d_inv_sqrt[mat.indices], mat.indices, mat.indptr),
            shape=mat.shape,
        )
        # approximate_spectral_radius returns a matrix's ``rho`` when it has one.
        scaled.rho = float(np.bincount(rows, weights=np.abs(scaled.data), minlength=self.n).max())
        # Point symmetric Gauss-Seidel smoothing (pyamg's default block variant was ~25%
        # slower on grids at equal iterations). pyamg's setup draws the coarse levels'
        # spectral-radius start vectors from NumPy's global generator: seed it for a
        # reproducible hierarchy and restore the caller's state.
        with _GLOBAL_RNG_LOCK:
            state = np.random.get_state()  # noqa: NPY002 (pyamg uses the legacy global)
            np.random.seed(0)  # noqa: NPY002
            try:
                ml = pyamg.smoothed_aggregation_solver(
                    scaled,
                    B=np.sqrt(d)[:, None],
                    symmetry="hermitian",
                    smooth=("richardson", {"omega": 4.0 / 3.0}),
                    presmoother=("gauss_seidel", {"sweep": "symmetric"}),
                    postsmoother=("gauss_seidel", {"sweep": "symmetric"}),
                )
            finally:
                np.random.set_state(state)  # noqa: NPY002
        # pyamg keeps the coarse operators and the transfers as BSR with 1 x 1 blocks; its
        # Gauss-Seidel and scipy's products run 3-6x slower per entry on those than on CSR
        # (10^6 grid: 1.6 of the 4.1 s of CG went to the coarse levels' Gauss-Seidel). The
        # same entries as CSR: the same V-cycle up to rounding.
        for level in ml.levels[1:]:
            level.A = level.A.tocsr()
        for level in ml.levels[:-1]:
            level.P = level.P.tocsr()
            level.R = level.R.tocsr()
        return ml, d_inv_sqrt

    def _preconditioner(self) -> spla.LinearOperator:
        """One V-cycle of :meth:`_build_amg`'s hierarchy, ``D^-1/2 V(D^-1/2 r)``: SPD."""
        ml, d_inv_sqrt = self._amg()
        cycle = ml.aspreconditioner(cycle="V")

        def apply(r):
            return d_inv_sqrt * (cycle @ (d_inv_sqrt * np.ravel(r)))

        return spla.LinearOperator((self.n, self.n), matvec=apply, dtype=np.float64)

    def solve(self, rhs: np.ndarray, x0: np.ndarray | None = None) -> tuple[np.ndarray, int, float]:
        """Anchored solution(s) of ``L_w x = rhs``.

        Parameters
        ----------
        rhs : (N,) or (N, k) float64
            Right-hand sides with zero column sums (``A^T W y`` always has).
        x0 : (N,) float64, optional
            Initial guess for CG with a single right-hand side (ignored by the direct solver).

        Returns
        -------
        x : same shape as rhs
            With ``x[anchor] = 0``.
        iterations : int
            CG iterations (summed over columns); 0 for the direct solver.
        rel_residual : float
            Largest ``||rhs - L x|| / ||rhs||`` over the columns.

        Raises
        ------
        NotConvergedError
            If CG stops above ``10 * cg_rtol``.
        """
        rhs = np.asarray(rhs, dtype=np.float64)
        one = rhs.ndim == 1
        cols = rhs.reshape(self.n, -1)
        out = np.zeros_like(cols)
        iters = 0
        if self.n == 1:
            pass
        elif self.kind == "direct":
            lu = self._factor()
            # Column by column: SuperLU's multi-right-hand-side solve was 10x slower here.
            for j in range(cols.shape[1]):
                out[:, j] = lu.solve(np.ascontiguousarray(cols[:, j]))
        else:
            from pyamg.krylov import cg

            mat = self.grounded()
            prec = self._preconditioner()
            for j in range(cols.shape[1]):
                b = cols[:, j]
                if not np.any(b):
                    continue
                count = [0]

                def tick(_x, count=count):
                    count[0] += 1

                start = x0 if (x0 is not None and one) else None
                x, _ = cg(
                    mat, b, x0=start, tol=self.rtol, maxiter=self.maxiter, M=prec, callback=tick
                )
                out[:, j] = x
                iters += count[0]
        out -= out[self.anchor]
        res = cols - self.lap @ out
        norms = np.linalg.norm(cols, axis=0)
        rel = np.linalg.norm(res, axis=0) / np.where(norms > 0, norms, 1.0)
        rel_max = float(rel.max()) if rel.size else 0.0
        if self.kind == "amg-cg" and rel_max > 10 * self.rtol:
            raise NotConvergedError(
                f"step C: CG stopped at relative residual {rel_max:.3g} after {iters} "
                f"iterations (so2.cg_rtol = {self.rtol:g}, so2.cg_max_iterations = "
                f"{self.maxiter}); raise so2.cg_max_iterations or use so2.solver=direct"
            )
        return (out[:, 0] if one else out), iters, rel_max


def solve_step_c(
    graph: MeasurementGraph,
    k_hat: np.ndarray,
    solver: LaplacianSolver,
    x0: np.ndarray | None = None,
) -> tuple[np.ndarray, int, float]:
    """Step C (eq. 16-18): ``argmin sum_e w_e (theta_s - theta_t - eta_e - 2 pi K_e)^2``,
    ``theta_anchor = 0``, unwrapped.

    Returns
    -------
    theta : (N,) float64
        Unwrapped minimiser (rad); wrap it for eq. (18).
    iterations : int
    rel_residual : float
    """
    y = np.asarray(graph.eta_rad, dtype=np.float64) + TWO_PI * np.asarray(k_hat, dtype=np.float64)
    wy = np.asarray(graph.weight, dtype=np.float64) * y
    n = graph.num_cameras
    rhs = np.bincount(graph.source, weights=wy, minlength=n) - np.bincount(
        graph.target, weights=wy, minlength=n
    )
    return solver.solve(rhs, x0=x0)


def yaw_std_rad(
    graph: MeasurementGraph, config: SO2Config, solver: LaplacianSolver | None = None
) -> tuple[np.ndarray | None, str]:
    """Per-camera yaw standard deviation ``sqrt(diag(L_w^-1))`` of the anchored weighted LS.

    With weights equal to inverse variances, ``Cov(theta_hat) = L_w^-1`` (anchored Green
    matrix, eq. 17; the weighted form of ``E||G A^T eps||^2`` in Sec. 5.3), so the variance of
    camera v is the effective resistance between v and the anchor with resistances
    ``1 / w_e``.

    - ``"exact"``: the diagonal from a sparse LU, solving identity blocks.
    - ``"sketch"``: Spielman-Srivastava effective-resistance sketch: ``Z = L^-1 A^T W^{1/2}
      Q^T`` with ``k = yaw_std_probes`` Rademacher rows ``Q``; ``R_v ~ mean_i Z_{v,i}^2``.
      Unbiased, relative standard error about ``sqrt(2 / k)`` on each variance. (Hutchinson's
      diagonal estimator is not used: Green-matrix off-diagonals do not decay, its error grows
      like ``sqrt(N / k)``.)
    - ``"none"``, or ``"auto"`` above ``yaw_std_sketch_max_cameras``: None.

    Returns
    -------
    std : (N,) float64 or None
        Radians, 0 at the anchor.
    how : str
        ``"exact"``, ``"sketch"`` or ``"none"``.
    """
    n = graph.num_cameras
    how = config.yaw_std
    if how == "auto":
        if n <= config.yaw_std_exact_max_cameras:
            how = "exact"
        elif n <= config.yaw_std_sketch_max_cameras:
            how = "sketch"
        else:
            how = "none"
    if how == "none":
        return None, "none"
    if n == 1:
        return np.zeros(1), how
    if how == "exact":
        exact = solver if (solver is not None and solver.kind == "direct") else None
        if exact is None:
            exact = LaplacianSolver(
                graph, SO2Config(solver="direct"), None if solver is None else solver.lap
            )
        lu = exact._factor()
        a = int(graph.anchor)
        var = np.zeros(n)
        rhs = np.zeros(n)
        for v in range(n):
            if v == a:
                continue
            # e_v - e_a sums to zero, so L'^-1 gives G (e_v - e_a), whose v-th entry minus
            # its anchor entry is G_vv (G's anchor row and column vanish, eq. 17).
            rhs[v], rhs[a] = 1.0, -1.0
            x = lu.solve(rhs)
            var[v] = x[v] - x[a]
            rhs[v], rhs[a] = 0.0, 0.0
        return np.sqrt(np.maximum(var, 0.0)), "exact"
    if how == "sketch":
        solver = LaplacianSolver(graph, config) if solver is None else solver
        rng = np.random.default_rng(config.yaw_std_seed)
        kp = int(config.yaw_std_probes)
        sq = np.sqrt(np.asarray(graph.weight, dtype=np.float64))
        Q = rng.choice(np.array([-1.0, 1.0]), size=(graph.num_edges, kp))
        Y = sq[:, None] * Q
        rhs = np.zeros((n, kp))
        np.add.at(rhs, graph.source, Y)
        np.subtract.at(rhs, graph.target, Y)
        Z, _, _ = solver.solve(rhs)
        return np.sqrt(np.mean(Z**2, axis=1)), "sketch"
    raise ConfigError(
        f"so2.yaw_std: {config.yaw_std!r} is not one of 'auto', 'exact', 'sketch', 'none'"
    )


def finish_estimate(
    graph: MeasurementGraph,
    theta_unwrapped: np.ndarray,
    k_hat: np.ndarray,
    method: str,
    yaw_std: np.ndarray | None,
) -> tuple[YawEstimate, float | None]:
    """Wrap an unwrapped anchored solution (eq. 18) and lift ``K_hat`` to match it.

    ``h = q(theta)``, ``yaw = theta - 2 pi h = wrap(theta)``, ``k = K_hat - A h``, so that
    ``yaw_s - yaw_t - eta - 2 pi k`` equals the least-squares residual of ``theta`` and
    ``K_hat``.

    Returns
    -------
    estimate : YawEstimate
    variance_factor : float or None
        ``sum w r^2 / (M - N + 1)``, None when ``M - N + 1 <= 0``.
    """
    s = np.asarray(graph.source)
    t = np.asarray(graph.target)
    theta = np.asarray(theta_unwrapped, dtype=np.float64) - theta_unwrapped[graph.anchor]
    h = q(theta)
    yaw = wrap(theta)
    k_hat = np.asarray(k_hat, dtype=np.int64)
    k = k_hat - (h[s] - h[t])
    residual = theta[s] - theta[t] - np.asarray(graph.eta_rad) - TWO_PI * k_hat
    dof = graph.num_edges - graph.num_cameras + 1
    vf = float(np.sum(np.asarray(graph.weight) * residual**2) / dof) if dof > 0 else None
    est = YawEstimate(
        yaw_rad=yaw,
        yaw_std_rad=yaw_std,
        k=k,
        residual_rad=residual,
        anchor=int(graph.anchor),
        method=method,
    )
    return est, vf


# --- Entry points --------------------------------------------------------------------------

_THREADPOOLS = []


def blas_limit(config: SO2Config):
    """Context manager capping BLAS threads at ``config.blas_threads`` (None: no cap).

    On a machine shared by busy processes multi-threaded OpenBLAS spin-waits; pyamg's setup
    (Arnoldi spectral-radius estimates on long vectors) ran 7x slower with 2 threads there.
    """
    if config.blas_threads is None:
        return contextlib.nullcontext()
    if not _THREADPOOLS:
        from threadpoolctl import ThreadpoolController

        _THREADPOOLS.append(ThreadpoolController())
    return _THREADPOOLS[0].limit(limits=int(config.blas_threads), user_api="blas")
