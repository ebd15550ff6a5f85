"""FL, a baseline SO(2) estimator: the iteration of Piovan, Shames, Fidan, Bullo, Anderson,
"On frame and orientation localization for relative sensing networks", Automatica 2011 ([8]
of the paper), as restated in Sec. 8 of the paper (eq. 21 and the iteration below it).

It returns ``(YawEstimate, SO2Info)`` like :func:`pipeline.so2.estimate.estimate_yaws`; its
per-edge ``k`` is the region of the output (eq. 10), :func:`pipeline.so2.k_from_yaw.region_k`.
"""

from __future__ import annotations

import logging
import time

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from pipeline.config import SO2Config
from pipeline.errors import ConfigError
from pipeline.geometry.angles import wrap
from pipeline.graph.arrays import Adjacency, adjacency, check_graph
from pipeline.graph.cycles import fundamental_cycles, minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.spread import tree_spread
from pipeline.graph.trees import spanning_tree
from pipeline.so2.k_from_yaw import region_k
from pipeline.so2.step_c import finish_estimate, yaw_std_rad
from pipeline.so2.types import SO2Info, YawEstimate

__all__ = [
    "estimate_fl",
    "fl_kappa",
]


logger = logging.getLogger(__name__)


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
    trial). ``wrap`` is :func:`pipeline.geometry.angles.wrap`, written out for numba.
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
    >>> from pipeline.geometry.angles import wrap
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
    if config.fl_kappa is not None:  # > 0: checked when the config is built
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
    k_hat = region_k(graph, theta)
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
