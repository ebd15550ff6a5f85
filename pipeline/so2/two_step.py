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
``A``               :func:`pipeline.graph.arrays.incidence_matrix`  ``A[e,s]=+1, A[e,t]=-1``
``T``, ``f(v)``     ``tree.parent[v]``               spanning tree, father of v
``theta_FE``        :func:`tree_spread`              first estimate by eq. (20)
``R``, ``r_h``      ``CycleBasis.R``                 cycle basis, rows +-1 (Sec. 2)
``K_hat``           ``k_hat``                        integer lifts, eq. (14)-(15)
``b``               ``-q(R eta)``                    Algorithm 2, step A
``G A^T``           step C solve                     anchored least squares, eq. (16)-(18)
``(x)_2pi``, ``q``  :func:`pipeline.geometry.angles.wrap`, ``q``  wrap to [-pi, pi), its integer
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

import logging
import time

import numba
import numpy as np

from pipeline.config import SO2Config
from pipeline.geometry.angles import q
from pipeline.graph.arrays import (
    Adjacency,
    adjacency,
)
from pipeline.graph.cycles import CycleBasis, minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.spread import tree_spread
from pipeline.graph.trees import spanning_tree
from pipeline.so2.step_c import LaplacianSolver, finish_estimate, solve_step_c, yaw_std_rad
from pipeline.so2.types import SO2Info, YawEstimate

__all__ = [
    "k_from_cycles",
    "k_tree_algorithm",
    "two_step",
]


logger = logging.getLogger(__name__)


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


@numba.njit(cache=True, nogil=True)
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
        only tree edges and earlier new edges (both constructions of :mod:`pipeline.graph.cycles`).

    Returns
    -------
    (M,) int64

    Examples
    --------
    The paper's Example 3.1 ring with a measurement that closes at -2 pi: K_hat = 1 on the
    non-tree edge.

    >>> from pipeline.graph.trees import bfs_tree
    >>> from pipeline.graph.cycles import fundamental_cycles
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


def two_step(
    graph: MeasurementGraph, config: SO2Config, adj: Adjacency | None
) -> tuple[YawEstimate, SO2Info]:
    """Algorithms 1 and 2 with step C, on a checked connected graph."""
    t_start = time.perf_counter()
    # Step C's AMG hierarchy depends on L_w only: built in a thread while K is found.
    solver = LaplacianSolver(graph, config)
    solver.prepare_in_background()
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
        # Direct solvers are exact; CG may stop between cg_rtol and the 10 x cg_rtol it accepts.
        converged=solver.kind != "amg-cg" or rel <= solver.rtol,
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
