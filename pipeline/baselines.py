"""Baseline SO(2) estimators on the interface of :mod:`pipeline.so2`: FL and Singer's
spectral synchronisation.

References
----------
- FL: G. Piovan, I. Shames, B. Fidan, F. Bullo, B. D. O. Anderson, "On frame and orientation
  localization for relative sensing networks", Automatica, 2011 ([8] of the paper), as
  restated in Sec. 8 of the paper (``../shared/paper.txt``, eq. 21 and the iteration below it).
- Spectral: A. Singer, "Angular synchronization by eigenvectors and semidefinite
  programming", Appl. Comput. Harmon. Anal. 30(1):20-36, 2011 ([9] of the paper).

Both return ``(YawEstimate, SO2Info)`` like :func:`pipeline.so2.estimate_yaws` (which
dispatches here for ``method="fl"`` and ``"spectral"``). Their per-edge ``k`` is the region
of the output (eq. 10): ``k = q(A theta_hat - eta)``, so ``residual = wrap(A theta_hat - eta)``.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from pipeline.angles import q, wrap
from pipeline.config import SO2Config
from pipeline.cycles import fundamental_cycles, minimal_cycles
from pipeline.errors import ConfigError
from pipeline.graph import Adjacency, adjacency, check_graph
from pipeline.so2 import LaplacianSolver, finish_estimate, tree_spread, yaw_std_rad
from pipeline.trees import bfs_tree, spanning_tree
from pipeline.types import MeasurementGraph, SO2Info, YawEstimate

__all__ = ["estimate_fl", "estimate_spectral", "fl_kappa", "hermitian_measurement_matrix"]

logger = logging.getLogger(__name__)


def _region_k(graph: MeasurementGraph, theta: np.ndarray) -> np.ndarray:
    s, t = graph.source, graph.target
    return q(theta[s] - theta[t] - np.asarray(graph.eta_rad))


def fl_kappa(R: sp.csr_matrix, scale: float = 1.0) -> tuple[float, float]:
    """FL step size ``kappa = scale / lambda_max(R R^T)``.

    The FL iteration moves the cycle sums ``x = R psi`` by ``x <- x - kappa R R^T wrap(x)``;
    near a fixed point (``wrap(x) = x``) that is the linear map ``I - kappa R R^T``, which
    contracts iff ``0 < kappa < 2 / lambda_max``. ``scale = 1`` keeps every mode monotone
    (no overshoot of the wrap), the safe choice for the nonlinear iteration (Theorem 12 of
    [8] asks for kappa small enough). ``lambda_max`` comes from ARPACK (``eigsh``), or from
    a dense ``eigvalsh`` when there are fewer than 50 cycles.

    Returns
    -------
    kappa : float
    lambda_max : float
    """
    RRt = (R @ R.T).astype(np.float64).tocsr()
    c = RRt.shape[0]
    if c == 0:
        return 0.0, 0.0
    if c < 50:
        lam = float(np.linalg.eigvalsh(RRt.toarray())[-1])
    else:
        lam = float(
            spla.eigsh(RRt, k=1, which="LA", tol=1e-6, return_eigenvectors=False, v0=np.ones(c))[0]
        )
    return scale / lam, lam


@numba.njit(cache=True)
def _fl_iterate(ptr, cols, vals, psi, kappa, tol, max_iterations):
    """FL steps ``psi <- psi - kappa R^T wrap(R psi)`` in place, from the CSR arrays of ``R``.

    Stops when ``max |wrap(R psi)| <= tol`` or after ``max_iterations`` steps; returns
    (steps taken, that maximum). Compiled because one step is two sparse products of a few
    thousand entries: NumPy's per-call overhead was most of the time (0.8 s per 20 x 20 comb
    trial). ``wrap`` is :func:`pipeline.angles.wrap`, written out for numba.
    """
    c = ptr.shape[0] - 1
    r = np.empty(c)
    two_pi = 2.0 * np.pi
    err = 0.0
    for it in range(max_iterations + 1):
        err = 0.0
        for i in range(c):
            acc = 0.0
            for k in range(ptr[i], ptr[i + 1]):
                acc += vals[k] * psi[cols[k]]
            w = acc - two_pi * np.floor((acc + np.pi) / two_pi)
            if w >= np.pi:
                w -= two_pi
            r[i] = w
            if abs(w) > err:
                err = abs(w)
        if err <= tol or it == max_iterations:
            return it, err
        for i in range(c):
            step = kappa * r[i]
            for k in range(ptr[i], ptr[i + 1]):
                psi[cols[k]] -= step * vals[k]
    return max_iterations, err


def estimate_fl(
    graph: MeasurementGraph, config: SO2Config | None = None, *, adj: Adjacency | None = None
) -> tuple[YawEstimate, SO2Info]:
    """FL (Sec. 8): ``psi(0) = eta``, ``psi(t+1) = psi(t) - kappa R^T wrap(R psi(t))``, then
    ``theta`` spread from the anchor along the tree like eq. (20), wrapped.

    The iteration stops when ``max |wrap(R psi)| <= fl_tol_rad`` (all cycle sums multiples
    of 2 pi, eq. 21's constraint) or after ``fl_max_iterations``; then the spread does not
    depend on the tree. Cycle basis: ``config.fl_cycles`` on ``config.tree``.
    ``kappa``: ``config.fl_kappa``, or :func:`fl_kappa`.

    Returns
    -------
    estimate : YawEstimate
    info : SO2Info
        ``iterations`` FL steps, ``converged``, ``solver_residual = max |wrap(R psi)|``
        (rad); ``k_hat`` is the region of the output (module notes).

    Examples
    --------
    >>> from pipeline.angles import wrap
    >>> theta = np.array([0.0, 3.0, -3.0])
    >>> s, t = np.array([0, 1, 2]), np.array([1, 2, 0])
    >>> g = MeasurementGraph(tuple("abc"), s, t, wrap(theta[s] - theta[t]), np.ones(3))
    >>> est, info = estimate_fl(g, SO2Config(method="fl"))
    >>> np.round(est.yaw_rad, 12).tolist(), info.converged
    ([0.0, 3.0, -3.0], True)
    """
    config = SO2Config(method="fl") if config is None else config
    check_graph(graph)
    t0 = time.perf_counter()
    adj = adjacency(graph) if adj is None else adj
    tree = spanning_tree(graph, config.tree, grid_cols=config.grid_cols, adj=adj)
    t_tree = time.perf_counter()
    if config.fl_cycles == "minimal":
        basis = minimal_cycles(graph, tree, adj, exact_max_length=config.minimal_exact_max_length)
    elif config.fl_cycles == "fundamental":
        basis = fundamental_cycles(graph, tree)
    else:
        raise ConfigError(
            f"so2.fl_cycles: {config.fl_cycles!r} is not one of 'fundamental', 'minimal'"
        )
    R = basis.R.astype(np.float64)
    t_cycles = time.perf_counter()
    if config.fl_kappa is not None:
        if not config.fl_kappa > 0:
            raise ConfigError(f"so2.fl_kappa must be > 0, got {config.fl_kappa!r}")
        kappa = float(config.fl_kappa)
    else:
        kappa, _ = fl_kappa(basis.R, config.fl_kappa_scale)
    psi = np.asarray(graph.eta_rad, dtype=np.float64).copy()
    it = 0
    err = 0.0
    converged = True
    if basis.num_cycles:
        it, err = _fl_iterate(
            R.indptr.astype(np.int64),
            R.indices.astype(np.int64),
            R.data,
            psi,
            kappa,
            float(config.fl_tol_rad),
            int(config.fl_max_iterations),
        )
        converged = err <= config.fl_tol_rad
    if not converged:
        logger.warning(
            "FL stopped after %d iterations at max |wrap(R psi)| = %.3g rad (tol %.3g)",
            it,
            err,
            config.fl_tol_rad,
        )
    theta = tree_spread(graph, tree, psi)
    t_k = time.perf_counter()
    theta = wrap(theta)
    k_hat = _region_k(graph, theta)
    std, _ = yaw_std_rad(graph, config, None)
    t_std = time.perf_counter()
    est, vf = finish_estimate(graph, theta, k_hat, "fl", std)
    t_end = time.perf_counter()
    info = SO2Info(
        method="fl",
        tree=tree.kind,
        cycles=basis.kind,
        k_hat=k_hat,
        tree_edge_mask=tree.edge_mask,
        num_cycles=basis.num_cycles,
        max_cycle_length=basis.max_length,
        solver=f"fl(kappa={kappa:.4g})",
        iterations=int(it),
        converged=bool(converged),
        solver_residual=err,
        variance_factor=vf,
        timing_s={
            "tree": t_tree - t0,
            "cycles": t_cycles - t_tree,
            "k": t_k - t_cycles,
            "step_c": 0.0,
            "yaw_std": t_std - t_k,
            "total": t_end - t0,
        },
    )
    return est, info


def hermitian_measurement_matrix(
    graph: MeasurementGraph, gauge_rad: np.ndarray | None = None
) -> sp.csr_matrix:
    """Singer's ``H``: ``H[s, t] = w_e exp(i eta_e)``, ``H[t, s] = conj``, parallel edges summed.

    With ``eta_e ~ theta_s - theta_t``, ``z = exp(i theta)`` satisfies ``H z ~ deg * z``.
    With ``gauge_rad = g``, returns ``D^* H D``, ``D = diag(exp(i g))`` (the same spectrum,
    eigenvectors multiplied by ``exp(-i g)``).

    Examples
    --------
    >>> g = MeasurementGraph(("a", "b"), np.array([0]), np.array([1]), np.array([0.5]),
    ...                      np.array([2.0]))
    >>> np.round(hermitian_measurement_matrix(g).toarray(), 3)
    array([[0.   +0.j   , 1.755+0.959j],
           [1.755-0.959j, 0.   +0.j   ]])
    """
    n = graph.num_cameras
    s = np.asarray(graph.source, dtype=np.int64)
    t = np.asarray(graph.target, dtype=np.int64)
    phase = np.asarray(graph.eta_rad, dtype=np.float64)
    if gauge_rad is not None:
        phase = phase - gauge_rad[s] + gauge_rad[t]
    val = np.asarray(graph.weight, dtype=np.float64) * np.exp(1j * phase)
    H = sp.csr_matrix(
        (np.concatenate([val, val.conj()]), (np.concatenate([s, t]), np.concatenate([t, s]))),
        shape=(n, n),
    )
    H.sum_duplicates()
    return H


def estimate_spectral(
    graph: MeasurementGraph, config: SO2Config | None = None, *, adj: Adjacency | None = None
) -> tuple[YawEstimate, SO2Info]:
    """Singer's spectral synchronisation: ``theta_v = arg z_v - arg z_anchor`` for the leading
    eigenvector ``z`` of the weighted Hermitian matrix ``H`` (:func:`hermitian_measurement_matrix`),
    degree-normalised by default.

    Deviation: with ``config.spectral_normalized`` (default) the eigenvector is that of
    ``D^-1/2 H D^-1/2`` (``D`` = weighted degrees), whose noise-free leading eigenvector is
    ``D^1/2 exp(i theta)``, spread over every camera. Singer's ``H`` as is (set it False)
    has the Perron vector of the weighted adjacency in its modulus, which on irregular graphs
    localises on dense clusters: at weakly attached cameras its entries are so small that
    their phases are rounding noise (a noise-free random geometric graph of 300 cameras gave
    errors of 8e-4 rad). On regular graphs the two coincide. Test:
    ``tests/pipeline/test_baselines.py::test_spectral_normalisation_matters``.

    Solver (``config.spectral_solver``): dense ``eigh`` up to
    ``spectral_dense_max_cameras``, else LOBPCG for the largest eigenpair. For LOBPCG the
    matrix is first gauge-transformed by ``g``, the Minimal cycles-algorithm's estimate:
    ``H' = E^* H E`` with ``E = diag(exp(i g))`` has the same eigenvalues and eigenvectors
    ``E^* z``, and its phases are noise-sized, so it is close to the real (normalised)
    weighted adjacency ``S``. LOBPCG starts from the noise-free eigenvector (``D^1/2 1``, or
    ones) and is preconditioned by pyamg smoothed aggregation for ``(lambda_S + delta) I - S``
    (``delta = 1e-3 lambda_S``, ``lambda_S`` = 1 normalised, the largest degree otherwise),
    applied to real and imaginary parts. (With the tree spread of ``eta`` as gauge the
    non-tree phases are whole fundamental-cycle misclosures and LOBPCG stalls on large
    grids.) The estimator is
    unchanged: the same eigenvector, computed in a better basis.

    Returns
    -------
    estimate : YawEstimate
    info : SO2Info
        ``k_hat`` is None; the estimate's ``k`` is the region of the output (module notes);
        ``iterations`` are LOBPCG's, ``solver_residual`` the relative eigen-residual
        ``||H z - lambda z|| / (|lambda| ||z||)``.

    Examples
    --------
    >>> from pipeline.angles import wrap
    >>> theta = np.array([0.0, 3.0, -3.0])
    >>> s, t = np.array([0, 1, 2]), np.array([1, 2, 0])
    >>> g = MeasurementGraph(tuple("abc"), s, t, wrap(theta[s] - theta[t]), np.ones(3))
    >>> est, info = estimate_spectral(g, SO2Config(method="spectral"))
    >>> np.round(est.yaw_rad, 12).tolist()
    [0.0, 3.0, -3.0]
    """
    config = SO2Config(method="spectral") if config is None else config
    check_graph(graph)
    t0 = time.perf_counter()
    n = graph.num_cameras
    adj = adjacency(graph) if adj is None else adj
    kind = config.spectral_solver
    if kind == "auto":
        kind = "dense" if n <= config.spectral_dense_max_cameras else "lobpcg"
    if kind not in ("dense", "lobpcg"):
        raise ConfigError(
            f"so2.spectral_solver: {config.spectral_solver!r} is not one of "
            "'auto', 'dense', 'lobpcg'"
        )
    tree = bfs_tree(graph, adj)
    t_tree = time.perf_counter()
    w = np.asarray(graph.weight, dtype=np.float64)
    deg = np.bincount(graph.source, weights=w, minlength=n) + np.bincount(
        graph.target, weights=w, minlength=n
    )
    scale = 1.0 / np.sqrt(deg) if config.spectral_normalized else np.ones(n)
    iters = 0
    converged = True
    gauge = np.zeros(n)
    if kind == "lobpcg" and n >= 3:
        from pipeline.so2 import estimate_yaws

        # Gauge: the Minimal cycles estimate, so that every phase of H' is noise-sized (a tree
        # spread leaves whole fundamental-cycle misclosures on the non-tree edges).
        first, _ = estimate_yaws(
            graph, dataclasses.replace(config, method="minimal-cycles", yaw_std="none"), adj=adj
        )
        gauge = first.yaw_rad
    H = hermitian_measurement_matrix(graph, gauge if kind == "lobpcg" else None)
    Dm = sp.diags(scale)
    H = (Dm @ H @ Dm).tocsr()
    if kind == "dense" or n < 3:
        vals, vecs = np.linalg.eigh(H.toarray())
        lam, z = float(vals[-1]), vecs[:, -1]
    else:
        import pyamg

        S = abs(H)
        lam_s = 1.0 if config.spectral_normalized else float(deg.max())
        P = (sp.identity(n, format="csr") * (1.001 * lam_s) - S).tocsr()
        x0 = (1.0 / scale).reshape(-1, 1)
        ml = pyamg.smoothed_aggregation_solver(P, B=x0, symmetry="hermitian")
        prec_real = ml.aspreconditioner(cycle="V")

        def prec(x):
            x = np.asarray(x)
            if x.ndim == 1:
                return prec_real @ x.real + 1j * (prec_real @ x.imag)
            out = np.empty_like(x)
            for j in range(x.shape[1]):
                out[:, j] = prec_real @ x[:, j].real + 1j * (prec_real @ x[:, j].imag)
            return out

        M = spla.LinearOperator((n, n), matvec=prec, matmat=prec, dtype=np.complex128)
        X = (x0 / np.linalg.norm(x0)).astype(np.complex128)
        lams, vecs, hist = spla.lobpcg(
            H,
            X,
            M=M,
            largest=True,
            tol=config.spectral_tol * lam_s,
            maxiter=config.spectral_max_iterations,
            retResidualNormsHistory=True,
        )
        lam, z = float(lams[0]), vecs[:, 0]
        iters = len(hist)
    Hz = H @ z
    rel = float(np.linalg.norm(Hz - lam * z) / (abs(lam) * np.linalg.norm(z))) if lam else 0.0
    if kind == "lobpcg":
        converged = rel <= 10 * config.spectral_tol
        if not converged:
            logger.warning(
                "LOBPCG stopped at eigen-residual %.3g (tol %.3g)", rel, config.spectral_tol
            )
    t_eig = time.perf_counter()
    theta = wrap(np.angle(z) - np.angle(z[graph.anchor]) + gauge - gauge[graph.anchor])
    k_hat = _region_k(graph, theta)
    solver = LaplacianSolver(graph, config)
    std, _ = yaw_std_rad(graph, config, solver)
    t_std = time.perf_counter()
    est, vf = finish_estimate(graph, theta, k_hat, "spectral", std)
    t_end = time.perf_counter()
    info = SO2Info(
        method="spectral",
        tree=tree.kind,
        cycles=None,
        k_hat=None,
        tree_edge_mask=tree.edge_mask,
        num_cycles=graph.num_edges - n + 1,
        max_cycle_length=None,
        solver=f"spectral-{kind}",
        iterations=int(iters),
        converged=bool(converged),
        solver_residual=rel,
        variance_factor=vf,
        timing_s={
            "tree": t_tree - t0,
            "cycles": 0.0,
            "k": 0.0,
            "step_c": t_eig - t_tree,
            "yaw_std": t_std - t_eig,
            "total": t_end - t0,
        },
    )
    return est, info
