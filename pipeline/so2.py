"""Two-step SO(2) estimators: the Tree-algorithm (Algorithm 1) and the Minimal
cycles-algorithm (Algorithm 2), with their shared least-squares step C (eq. 16-18).

Reference
---------
D. Borra, E. Lovisari, R. Carli, F. Fagnani, S. Zampieri, "Autonomous Calibration Algorithms
for Planar Networks of Cameras" (the text read: ``../shared/paper.txt``; equation, section and
algorithm numbers below are that text's).

Notation
--------
==================  ===============================  =====================================
paper               code                             meaning
==================  ===============================  =====================================
``theta_v``         ``yaw_rad[v]``                   yaw of camera v (rad), anchor = 0
``eta_e``           ``graph.eta_rad[e]``             ``wrap(theta_s - theta_t + eps_e)``
``A``               :func:`pipeline.graph.incidence_matrix`  ``A[e,s]=+1, A[e,t]=-1``
``T``, ``f(v)``     ``tree.parent[v]``               spanning tree, father of v
``theta_FE``        :func:`tree_spread`              first estimate by eq. (20)
``R``, ``r_h``      ``CycleBasis.R``                 cycle basis, rows +-1 (Sec. 2)
``K_hat``           ``k_hat``                        integer lifts, eq. (14)-(15)
``b``               ``-q(R eta)``                    Algorithm 2, step A
``G A^T``           step C solve                     anchored least squares, eq. (16)-(18)
``(x)_2pi``, ``q``  :func:`pipeline.angles.wrap`, ``q``  wrap to [-pi, pi), its integer
==================  ===============================  =====================================

Step C. Both algorithms minimise ``V_K(theta) = sum_e w_e (theta_s - theta_t - eta_e -
2 pi K_e)^2`` with ``theta_anchor = 0`` (eq. 12, 16; weighted by ``graph.weight``; unit weights
give the paper's eq. 16) and wrap the result (eq. 18). The normal equations are the weighted
Laplacian ``L_w theta = A^T W (eta + 2 pi K)``; grounding the anchor (:class:`LaplacianSolver`)
makes the matrix positive definite with the same solution, which is found by a sparse LU
(up to ``SO2Config.direct_max_cameras``) or by CG preconditioned with one V-cycle of pyamg
smoothed aggregation, warm-started from the tree spread of ``eta + 2 pi K`` (large graphs).

Erratum: Sec. 6.1 prose. The prose computes ``r_{h_i} eta = theta_FE,s - theta_FE,t + eta_e``.
For the cycle that crosses ``e_i`` forwards and returns through the tree, ``r_{h_i} eta =
eta_e - (theta_FE,s - theta_FE,t)``: the theta difference has the opposite sign. With the
prose's sign K is random; with the right one ``-q(r eta) = q(theta_FE,s - theta_FE,t -
eta_e)`` (almost everywhere), which is Algorithm 1, step B, the formula used here.
Test: ``tests/pipeline/test_so2.py::test_erratum_sec61_prose_sign``.

Erratum: eq. (20). ``theta_FE,v = theta_FE,f(v) + eta_{v,f(v)}`` where ``eta_{v,f(v)}`` is
``eta_e`` when the tree edge is oriented ``(v, f(v))`` and ``-eta_e`` when it is oriented
``(f(v), v)`` (``eta_e`` measures source minus target). Test: ``test_erratum_eq20_orientation``.

Erratum: Algorithm 2, line 6. ``K`` with a bar on the left means ``K_hat_{e_i}``, the lift of
the cycle's own new edge; each cycle is oriented to cross ``e_i`` forwards
(``r_i(e_i) = +1``), which makes the sequential assignment the forward substitution of a
unit lower-triangular system. Test: ``test_k_from_cycles_solves_eq14``.

Erratum: Example 5.1. With eq. (10)'s sign (``A theta - eta - 2 pi K in [-pi, pi)``), the
region ``theta_2 - theta_3 >= pi`` of the 3-ring is ``K_23 = +1`` and ``< -pi`` is
``K_23 = -1``; the example prints them the other way round (eq. 5 agrees with eq. 10).
Test: ``test_example_3_1_regions_and_step_c``.
"""

from __future__ import annotations

import contextlib
import logging
import time

import numba
import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from pipeline.angles import TWO_PI, q, wrap
from pipeline.config import SO2Config
from pipeline.cycles import CycleBasis, minimal_cycles
from pipeline.errors import ConfigError, DegenerateInputError, NotConvergedError
from pipeline.graph import (
    Adjacency,
    adjacency,
    check_graph,
    connected_components,
    laplacian,
    subgraph,
)
from pipeline.trees import SpanningTree, spanning_tree
from pipeline.types import MeasurementGraph, NetworkEstimate, SO2Info, YawEstimate

__all__ = [
    "METHODS",
    "LaplacianSolver",
    "blas_limit",
    "estimate_network",
    "estimate_yaws",
    "finish_estimate",
    "k_from_cycles",
    "k_tree_algorithm",
    "solve_step_c",
    "tree_spread",
    "yaw_std_rad",
]

logger = logging.getLogger(__name__)

METHODS = ("minimal-cycles", "tree", "fl", "spectral")


# --- Step A: the first estimate along the tree (eq. 20) --------------------------------


@numba.njit(cache=True)
def _spread(order, parent, parent_edge, source, values):
    theta = np.zeros(order.shape[0], dtype=np.float64)
    for i in range(1, order.shape[0]):
        v = order[i]
        e = parent_edge[v]
        if source[e] == v:  # edge (v, f(v)): values_e ~ theta_v - theta_f(v)
            theta[v] = theta[parent[v]] + values[e]
        else:  # edge (f(v), v): eta_{v,f(v)} = -eta_e (erratum, eq. 20)
            theta[v] = theta[parent[v]] - values[e]
    return theta


def tree_spread(graph: MeasurementGraph, tree: SpanningTree, values: np.ndarray) -> np.ndarray:
    """Eq. (20): ``theta_v = theta_f(v) + values_{v,f(v)}`` from the root (Algorithm 1, step A).

    Parameters
    ----------
    graph : MeasurementGraph
    tree : SpanningTree
    values : (M,) float64
        Per-edge values measuring ``theta_s - theta_t`` (``eta``, or ``eta + 2 pi K``), rad.

    Returns
    -------
    (N,) float64
        Unwrapped ``theta_FE`` (rad), 0 at the root. Not wrapped: the sums are what
        Algorithm 1, step B, quantises.

    Examples
    --------
    Path a -> b <- c: eta = theta_a - theta_b = 0.5 and theta_c - theta_b = 0.25.

    >>> from pipeline.trees import bfs_tree
    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 2]), np.array([1, 1]),
    ...                      np.array([0.5, 0.25]), np.ones(2))
    >>> tree_spread(g, bfs_tree(g), g.eta_rad).tolist()
    [0.0, -0.5, -0.25]
    """
    return _spread(
        tree.order,
        tree.parent,
        tree.parent_edge,
        np.asarray(graph.source, dtype=np.int64),
        np.asarray(values, dtype=np.float64),
    )


# --- Step B: K_hat ----------------------------------------------------------------------


def k_tree_algorithm(graph: MeasurementGraph, theta_fe: np.ndarray) -> np.ndarray:
    """Algorithm 1, step B: ``K_hat_e = q(theta_FE,s - theta_FE,t - eta_e)`` for every edge.

    Zero on tree edges; on a non-tree edge ``e_i`` it equals ``-q(r_{h_i} eta)`` for its
    fundamental cycle (eq. 14 with the fundamental basis; see the Sec. 6.1 erratum above).

    Returns
    -------
    (M,) int64
    """
    s = np.asarray(graph.source)
    t = np.asarray(graph.target)
    return q(theta_fe[s] - theta_fe[t] - np.asarray(graph.eta_rad, dtype=np.float64))


@numba.njit(cache=True)
def _forward_substitution(ptr, cols, vals, new_edge, b, m):
    k_hat = np.zeros(m, dtype=np.int64)
    for i in range(new_edge.shape[0]):
        ei = new_edge[i]
        acc = b[i]
        for j in range(ptr[i], ptr[i + 1]):
            e = cols[j]
            if e != ei:
                acc -= vals[j] * k_hat[e]
        k_hat[ei] = acc  # r_i(e_i) = +1
    return k_hat


def k_from_cycles(graph: MeasurementGraph, basis: CycleBasis) -> np.ndarray:
    """Eq. (14)-(15) by Algorithm 2's sequential assignment: ``R K_hat = b = -q(R eta)``.

    Step A: ``b = -q(R eta)``. Step B: ``K_hat = 0`` on tree edges, then for ``i = 1..``:
    ``K_hat_{e_i} = b_i - sum_{j<i} r_i(e_j) K_hat_{e_j}`` (Algorithm 2, line 6, with the
    erratum above): forward substitution in the unit lower-triangular block of ``R``.
    This is the particular solution ``-X_R q(R eta)`` of eq. (15) with ``h`` chosen so that
    ``K_hat`` vanishes on the tree.

    Parameters
    ----------
    graph : MeasurementGraph
    basis : CycleBasis
        Rows in selection order, each crossing its own new edge forwards and otherwise using
        only tree edges and earlier new edges (both constructions of :mod:`pipeline.cycles`).

    Returns
    -------
    (M,) int64

    Examples
    --------
    The paper's Example 3.1 ring with a measurement that closes at -2 pi: K_hat = 1 on the
    non-tree edge.

    >>> from pipeline.trees import bfs_tree
    >>> from pipeline.cycles import fundamental_cycles
    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 1, 2]), np.array([1, 2, 0]),
    ...                      np.array([-2.0, -2.0, -2.0 + 6 - 2 * np.pi]), np.ones(3))
    >>> k_from_cycles(g, fundamental_cycles(g, bfs_tree(g))).tolist()
    [0, 1, 0]
    """
    b = -q(basis.R @ np.asarray(graph.eta_rad, dtype=np.float64))
    R = basis.R
    return _forward_substitution(
        R.indptr.astype(np.int64),
        R.indices.astype(np.int64),
        R.data.astype(np.int64),
        basis.new_edge,
        np.asarray(b, dtype=np.int64).reshape(-1),
        graph.num_edges,
    )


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


class LaplacianSolver:
    """Solves ``L_w x = b`` with ``x_anchor = 0`` for one graph (the anchored Green matrix
    ``G`` of eq. 17, applied to right-hand sides ``b`` with zero sum).

    Grounding. With ``d`` the anchor's weighted degree, ``L' = L_w + d e_a e_a^T`` is symmetric
    positive definite, and for ``1^T b = 0`` its solution has ``x_a = 0`` (``1^T L' x = d x_a =
    1^T b``) and so solves ``L_w x = b``: the anchored solution, without removing a row.

    ``"direct"``: sparse LU of ``L'`` (symmetric mode, minimum-degree ordering on
    ``A^T + A``, no pivoting: a Cholesky in effect); a dense Cholesky up to
    ``_DENSE_CHOLESKY_MAX_CAMERAS`` cameras. ``"amg-cg"``: CG on ``L'`` preconditioned
    by one V-cycle of pyamg smoothed aggregation, warm-started when an initial guess is given.
    The factorisation or hierarchy is built once and reused (step C, yaw standard deviations).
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

    def _amg(self):
        if self._ml is None:
            import pyamg

            # Point symmetric Gauss-Seidel smoothing (pyamg's default block variant was ~25%
            # slower on grids at equal iterations). pyamg's setup draws its spectral-radius
            # start vectors from NumPy's global generator: seed it for a reproducible
            # hierarchy and restore the caller's state.
            state = np.random.get_state()  # noqa: NPY002 (pyamg uses the legacy global)
            np.random.seed(0)  # noqa: NPY002
            try:
                self._ml = pyamg.smoothed_aggregation_solver(
                    self.grounded(),
                    symmetry="hermitian",
                    presmoother=("gauss_seidel", {"sweep": "symmetric"}),
                    postsmoother=("gauss_seidel", {"sweep": "symmetric"}),
                )
            finally:
                np.random.set_state(state)  # noqa: NPY002
        return self._ml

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
            prec = self._amg().aspreconditioner(cycle="V")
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


def _check_connected(graph: MeasurementGraph) -> None:
    if graph.num_cameras == 0:
        raise DegenerateInputError("the measurement graph is empty: no cameras")
    count, labels = connected_components(graph)
    if count > 1:
        sizes = np.bincount(labels)
        raise DegenerateInputError(
            f"the measurement graph has {count} connected components (sizes "
            f"{', '.join(map(str, sizes[:5]))}{', ...' if count > 5 else ''}); estimate_yaws "
            f"needs a connected graph: use estimate_network to estimate each component"
        )


def estimate_yaws(
    graph: MeasurementGraph, config: SO2Config | None = None, *, adj: Adjacency | None = None
) -> tuple[YawEstimate, SO2Info]:
    """Estimate the yaws of a connected measurement graph (anchor yaw = 0).

    Methods (``config.method``): ``"minimal-cycles"`` (Algorithm 2 on the T-minimal cycles),
    ``"tree"`` (Algorithm 1), ``"fl"`` and ``"spectral"`` (:mod:`pipeline.baselines`).

    Parameters
    ----------
    graph : MeasurementGraph
        Connected, no self-loops, ``eta_rad`` in ``[-pi, pi]``, positive weights.
    config : SO2Config, optional
        Defaults to ``SO2Config()``.
    adj : Adjacency, optional
        Precomputed adjacency (saves a little time when called repeatedly).

    Returns
    -------
    estimate : YawEstimate
    info : SO2Info

    Raises
    ------
    InputError
        On malformed arrays or values (:func:`pipeline.graph.check_graph`).
    DegenerateInputError
        If the graph is empty or not connected (the message says to use
        :func:`estimate_network`), or the comb tree does not fit.
    ConfigError
        On an unknown method, tree or solver.

    Examples
    --------
    A noise-free triangle: yaws (0, 3, -3) rad, eta = wrap(theta_s - theta_t); the edge
    (b, c) measures wrap(6) = 6 - 2 pi, so its lift is k = 1.

    >>> theta = np.array([0.0, 3.0, -3.0])
    >>> s, t = np.array([0, 1, 2]), np.array([1, 2, 0])
    >>> g = MeasurementGraph(tuple("abc"), s, t, wrap(theta[s] - theta[t]), np.ones(3))
    >>> est, info = estimate_yaws(g)
    >>> np.round(est.yaw_rad, 12).tolist(), est.k.tolist(), info.max_cycle_length
    ([0.0, 3.0, -3.0], [0, 1, 0], 3)
    """
    config = SO2Config() if config is None else config
    _check_method(config)
    check_graph(graph)
    _check_connected(graph)
    return _estimate_connected(graph, config, adj)


def _check_method(config: SO2Config) -> None:
    if config.method not in METHODS:
        raise ConfigError(
            f"so2.method: {config.method!r} is not one of {', '.join(map(repr, METHODS))}"
        )


def _estimate_connected(
    graph: MeasurementGraph, config: SO2Config, adj: Adjacency | None
) -> tuple[YawEstimate, SO2Info]:
    """:func:`estimate_yaws` on a graph already checked and known to be connected."""
    with blas_limit(config):
        if config.method in ("fl", "spectral"):
            from pipeline import baselines

            fn = baselines.estimate_fl if config.method == "fl" else baselines.estimate_spectral
            return fn(graph, config, adj=adj)
        return _two_step(graph, config, adj)


def _two_step(
    graph: MeasurementGraph, config: SO2Config, adj: Adjacency | None
) -> tuple[YawEstimate, SO2Info]:
    """Algorithms 1 and 2 with step C, on a checked connected graph."""
    t_start = time.perf_counter()
    adj = adjacency(graph) if adj is None else adj
    tree = spanning_tree(graph, config.tree, grid_cols=config.grid_cols, adj=adj)
    theta_fe = tree_spread(graph, tree, graph.eta_rad)
    t_tree = time.perf_counter()
    if config.method == "tree":
        k_hat = k_tree_algorithm(graph, theta_fe)
        cycles, max_len = None, None
        t_cycles = t_tree
    else:
        basis = minimal_cycles(graph, tree, adj, exact_max_length=config.minimal_exact_max_length)
        t_cycles = time.perf_counter()
        k_hat = k_from_cycles(graph, basis)
        cycles, max_len = "minimal", basis.max_length
    t_k = time.perf_counter()
    solver = LaplacianSolver(graph, config)
    # K_hat = 0 on the tree, so the tree spread of eta + 2 pi K_hat is theta_fe: a warm start.
    theta, iters, rel = solve_step_c(graph, k_hat, solver, x0=theta_fe)
    t_c = time.perf_counter()
    std, _ = yaw_std_rad(graph, config, solver)
    t_std = time.perf_counter()
    est, vf = finish_estimate(graph, theta, k_hat, config.method, std)
    t_end = time.perf_counter()
    info = SO2Info(
        method=config.method,
        tree=tree.kind,
        cycles=cycles,
        k_hat=k_hat,
        tree_edge_mask=tree.edge_mask,
        num_cycles=graph.num_edges - graph.num_cameras + 1,
        max_cycle_length=max_len,
        solver=solver.kind,
        iterations=iters,
        converged=True,
        solver_residual=rel,
        variance_factor=vf,
        timing_s={
            "tree": t_tree - t_start,
            "cycles": t_cycles - t_tree,
            "k": t_k - t_cycles,
            "step_c": t_c - t_k,
            "yaw_std": t_std - t_c,
            "total": t_end - t_start,
        },
    )
    logger.debug(
        "%s: %d cameras, %d edges, %d cycles (longest %s), step C %s in %.3f s",
        config.method,
        graph.num_cameras,
        graph.num_edges,
        info.num_cycles,
        max_len,
        solver.kind,
        t_c - t_k,
    )
    return est, info


def estimate_network(graph: MeasurementGraph, config: SO2Config | None = None) -> NetworkEstimate:
    """Estimate every connected component of a network, each with its own anchor.

    The component holding ``graph.anchor`` is anchored there (component 0); every other
    component is anchored at its lowest-index camera and numbered by it. Cameras without any
    edge get status ``"not_connected"`` and NaN yaw; the rest ``"estimated"``.

    This is what ``camnet estimate`` and ``camnet calibrate`` call.

    Parameters
    ----------
    graph : MeasurementGraph
    config : SO2Config, optional

    Returns
    -------
    NetworkEstimate

    Raises
    ------
    InputError
        On malformed arrays or values.
    DegenerateInputError
        If the graph has no cameras.

    Examples
    --------
    Two separate edges and an isolated camera ``e``:

    >>> g = MeasurementGraph(tuple("abcde"), np.array([0, 2]), np.array([1, 3]),
    ...                      np.array([0.5, -0.25]), np.ones(2), anchor=1)
    >>> net = estimate_network(g)
    >>> net.yaw_rad.round(12).tolist()
    [0.5, 0.0, 0.0, 0.25, nan]
    >>> net.component.tolist(), net.status[4], net.component_anchor.tolist()
    ([0, 0, 1, 1, 2], 'not_connected', [1, 2, 4])
    """
    config = SO2Config() if config is None else config
    t0 = time.perf_counter()
    _check_method(config)
    check_graph(graph)
    n, m = graph.num_cameras, graph.num_edges
    if n == 0:
        raise DegenerateInputError("the measurement graph is empty: no cameras")
    count, labels = connected_components(graph)
    # Renumber: the anchor's component first, the others by their lowest camera index.
    a_lab = labels[graph.anchor]
    lab = np.where(labels == a_lab, -1, labels)
    lab = np.where(labels < a_lab, labels + 1, lab)
    lab = np.where(lab == -1, 0, lab).astype(np.int32)
    order = np.argsort(lab, kind="stable")
    sizes = np.bincount(lab, minlength=count)
    bounds = np.concatenate([[0], np.cumsum(sizes)])
    anchors = np.empty(count, dtype=np.int64)
    yaw = np.full(n, np.nan)
    std = np.full(n, np.nan)
    have_std = True
    k = np.zeros(m, dtype=np.int64)
    res = np.zeros(m)
    status = np.array(["not_connected"] * n, dtype=object)
    infos = []
    timing = {"components": time.perf_counter() - t0}
    for c in range(count):
        nodes = order[bounds[c] : bounds[c + 1]]
        anchor = int(graph.anchor) if c == 0 else int(nodes[0])
        anchors[c] = anchor
        if nodes.size == 1:
            continue
        if count == 1:
            sub, node_map, edge_map = graph, np.arange(n), np.arange(m)
        else:
            sub, node_map, edge_map = subgraph(graph, nodes, anchor)
        est, info = _estimate_connected(sub, config, None)  # checked above, connected
        yaw[node_map] = est.yaw_rad
        if est.yaw_std_rad is None:
            have_std = False
        else:
            std[node_map] = est.yaw_std_rad
        k[edge_map] = est.k
        res[edge_map] = est.residual_rad
        status[node_map] = "estimated"
        infos.append(info)
        for key, val in info.timing_s.items():
            if key != "total":
                timing[key] = timing.get(key, 0.0) + val
    timing["total"] = time.perf_counter() - t0
    n_single = int(np.sum(sizes == 1))
    logger.debug(
        "%d cameras in %d components (%d not connected); anchor %r",
        n,
        count,
        n_single,
        graph.camera_ids[graph.anchor],
    )
    return NetworkEstimate(
        yaw_rad=yaw,
        yaw_std_rad=std if have_std else None,
        component=lab,
        status=tuple(status.tolist()),
        component_anchor=anchors,
        k=k,
        residual_rad=res,
        method=config.method,
        infos=tuple(infos),
        timing_s=timing,
    )
