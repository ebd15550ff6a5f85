"""Reference solvers the benchmarks stand the camnet estimators beside.

These are reference points for ``camnet bench paper`` and ``camnet bench scale`` only; the
pipeline never imports this module, and the optional libraries (the ``bench`` extra:
``gtsam``, ``pycolmap``) are imported lazily inside each function.

- :func:`shonan2` -- GTSAM's ShonanAveraging2 (Riemannian staircase, certifiable).
- :func:`gtsam_lm` -- GTSAM Levenberg-Marquardt on ``BetweenFactorRot2`` from a BFS-tree
  initialisation (chained measurements as in paper eq. 20).
- :func:`gtsam_fastsync` -- GTSAM's ``fastSyncRot2`` (linear chordal synchronisation).
- :func:`pycolmap_gravity` -- pycolmap's (GLOMAP) rotation averaging with gravity priors.
- :func:`laplacian_reference_solve` -- one solve of the anchored weighted graph Laplacian with
  pyamg smoothed aggregation + CG to a relative residual of 1e-10: the yardstick of
  ``bench scale`` (a good general sparse solver on the same graph).

Conventions at the boundaries (CONVENTIONS.md): an edge ``e = (s, t)`` measures
``eta_e = wrap(theta_s - theta_t + eps_e)``.

* GTSAM ``BetweenFactor(i, j, z)`` measures ``x_i^{-1} x_j``, i.e. ``theta_j - theta_i``; we
  therefore add ``BetweenFactor(t, s, Rot2(eta_e))``.
* COLMAP cameras have x right, y down, z forward, like ours, and its gravity axis is +y of the
  camera frame (``RotationEstimatorOptions.gravity_dir = [0, 1, 0]``). A level camera with our
  yaw ``theta`` (``R_world_from_cam`` = rotation by ``theta`` about world up) has, in a
  world frame whose down axis is +y, ``R_cam_from_world = Ry(theta)`` (up = -y, so a
  counter-clockwise turn about up is ``Ry(-theta)`` for world-from-cam). The edge rotation
  ``cam_t_from_cam_s = R_t R_s^T = Ry(theta_t - theta_s) = Ry(-eta_e)``; yaw is read back as
  ``atan2(R[0, 2], R[0, 0])`` of ``R_cam_from_world``. The noise-free tests in
  ``tests/benchmarks/test_bench_smoke.py`` pin all of these signs.

Every solver returns ``theta_hat`` of shape (N,), radians, anchored (``theta_hat[anchor] = 0``)
and wrapped to ``[-pi, pi)``.
"""

from __future__ import annotations

import importlib.util
import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order

from pipeline.geometry.angles import wrap
from pipeline.graph.measurement_graph import MeasurementGraph

__all__ = [
    "REFERENCE_SOLVERS",
    "LaplacianSolve",
    "available_references",
    "gtsam_fastsync",
    "gtsam_lm",
    "laplacian_reference_solve",
    "pycolmap_gravity",
    "same_k_class",
    "shonan2",
    "tree_chain_init",
    "tree_potential",
]

logger = logging.getLogger(__name__)


def _anchored(theta: np.ndarray, anchor: int) -> np.ndarray:
    return wrap(np.asarray(theta, dtype=np.float64) - theta[anchor])


def tree_potential(graph: MeasurementGraph, values: np.ndarray) -> np.ndarray:
    """``x`` with ``x_anchor = 0`` and ``x_s - x_t = values_e`` on the edges of a BFS tree.

    The chaining of paper eq. 20 (there with ``values = eta``): a tree edge ``e = (s, t)``
    reached from ``s`` gives ``x_t = x_s - values_e``, reached from ``t`` gives
    ``x_s = x_t + values_e``. No wrapping.

    Parameters
    ----------
    graph : MeasurementGraph
        Connected.
    values : (M,) float or int
        One value per edge.

    Returns
    -------
    (N,) array of the dtype of ``values``

    Raises
    ------
    ValueError
        If the graph is not connected.
    """
    n = graph.num_cameras
    m = graph.num_edges
    values = np.asarray(values)
    s = graph.source.astype(np.int64)
    t = graph.target.astype(np.int64)
    adj = sp.csr_matrix(
        (
            np.concatenate([np.arange(m), np.arange(m)]) + 1,
            (np.concatenate([s, t]), np.concatenate([t, s])),
        ),
        shape=(n, n),
    )
    order, pred = breadth_first_order(adj, graph.anchor, directed=False)
    if order.shape[0] != n:
        raise ValueError(f"graph is not connected: BFS reaches {order.shape[0]} of {n} cameras")
    child = order[1:]
    parent = pred[child]
    e = np.asarray(adj[parent, child]).ravel() - 1  # an edge joining parent and child
    inc = np.where(s[e] == parent, -values[e], values[e])
    # BFS order puts each parent before its children; a plain loop over Python lists is
    # O(N) and about 0.3 s per million cameras.
    xs = [0] * n if values.dtype.kind in "iu" else [0.0] * n
    for c, p, d in zip(child.tolist(), parent.tolist(), inc.tolist(), strict=True):
        xs[c] = xs[p] + d
    x = np.asarray(xs, dtype=values.dtype)
    return x


def tree_chain_init(graph: MeasurementGraph) -> np.ndarray:
    """Chain the measurements along a BFS tree from the anchor (paper eq. 20), wrapped.

    Returns
    -------
    (N,) float64
        Radians, anchor 0, in ``[-pi, pi)``.
    """
    return wrap(tree_potential(graph, np.asarray(graph.eta_rad, dtype=np.float64)))


def same_k_class(graph: MeasurementGraph, k1: np.ndarray, k2: np.ndarray) -> bool:
    """Whether ``R k1 = R k2`` for a cycle basis ``R``: ``k1 - k2 = A h`` for an integer ``h``.

    By Proposition 2.2 (``ker R = Im A``) this needs no cycle basis: chain ``d = k1 - k2``
    along a spanning tree and check every edge (Remark 5.1's condition for a right K).

    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 1, 2]), np.array([1, 2, 0]),
    ...                      np.zeros(3), np.ones(3))
    >>> same_k_class(g, np.array([1, -1, 0]), np.zeros(3, int))  # A h with h = (0, -1, 0)
    True
    >>> same_k_class(g, np.array([1, 0, 0]), np.zeros(3, int))  # the cycle sums to 1
    False
    """
    d = np.asarray(k1, dtype=np.int64) - np.asarray(k2, dtype=np.int64)
    h = tree_potential(graph, d)
    return bool(np.array_equal(h[graph.source] - h[graph.target], d))


def shonan2(
    graph: MeasurementGraph, *, min_p: int = 2, max_p: int = 10, seed_init: bool = True
) -> np.ndarray:
    """GTSAM ShonanAveraging2 (Rosen et al. SE-Sync / Dellaert et al. Shonan averaging).

    Isotropic noise ``sigma_e = 1 / sqrt(weight_e)`` per edge; random initialisation
    (GTSAM's fixed seed); staircase from ``p = min_p`` to ``max_p``.
    """
    import gtsam

    factors = []
    for s, t, eta, w in zip(graph.source, graph.target, graph.eta_rad, graph.weight, strict=True):
        noise = gtsam.noiseModel.Isotropic.Sigma(3, float(1.0 / np.sqrt(w)))
        factors.append(
            gtsam.BetweenFactorPose2(int(t), int(s), gtsam.Pose2(0.0, 0.0, float(eta)), noise)
        )
    params = gtsam.ShonanAveragingParameters2(gtsam.LevenbergMarquardtParams.CeresDefaults())
    params.setAnchor(int(graph.anchor), gtsam.Rot2(0.0))
    sa = gtsam.ShonanAveraging2(factors, params)
    init = sa.initializeRandomly()
    values, _min_eig = sa.run(init, min_p, max_p)
    theta = np.array([values.atRot2(v).theta() for v in range(graph.num_cameras)])
    return _anchored(theta, graph.anchor)


def _rot2_graph(graph: MeasurementGraph):
    import gtsam

    g = gtsam.NonlinearFactorGraph()
    for s, t, eta, w in zip(graph.source, graph.target, graph.eta_rad, graph.weight, strict=True):
        noise = gtsam.noiseModel.Isotropic.Sigma(1, float(1.0 / np.sqrt(w)))
        g.add(gtsam.BetweenFactorRot2(int(t), int(s), gtsam.Rot2(float(eta)), noise))
    return g


def gtsam_lm(graph: MeasurementGraph) -> np.ndarray:
    """GTSAM Levenberg-Marquardt on the geodesic-type Rot2 cost from a BFS-tree start.

    A tight prior holds the anchor at 0. Default ``LevenbergMarquardtParams``.
    """
    import gtsam

    g = _rot2_graph(graph)
    g.add(
        gtsam.PriorFactorRot2(
            int(graph.anchor), gtsam.Rot2(0.0), gtsam.noiseModel.Isotropic.Sigma(1, 1e-6)
        )
    )
    init = tree_chain_init(graph)
    values = gtsam.Values()
    for v in range(graph.num_cameras):
        values.insert(v, gtsam.Rot2(float(init[v])))
    result = gtsam.LevenbergMarquardtOptimizer(
        g, values, gtsam.LevenbergMarquardtParams()
    ).optimize()
    theta = np.array([result.atRot2(v).theta() for v in range(graph.num_cameras)])
    return _anchored(theta, graph.anchor)


def gtsam_fastsync(graph: MeasurementGraph) -> np.ndarray:
    """GTSAM ``fastSyncRot2``: linear (chordal) synchronisation, METIS ordering."""
    import gtsam

    values = gtsam.fastSyncRot2(_rot2_graph(graph))
    theta = np.array([values.atRot2(v).theta() for v in range(graph.num_cameras)])
    return _anchored(theta, graph.anchor)


def _ry(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 2] = s
    out[..., 1, 1] = 1.0
    out[..., 2, 0] = -s
    out[..., 2, 2] = c
    return out


def pycolmap_gravity(
    graph: MeasurementGraph, *, irls_loss_parameter_sigma_deg: float = 5.0
) -> np.ndarray:
    """pycolmap's rotation averaging with gravity (GLOMAP), driven without images.

    One trivial camera and rig, one image per camera, a ``PoseGraph`` whose edges carry
    ``cam_t_from_cam_s = Ry(-eta_e)``, one ``PosePrior`` per image with gravity ``[0, 1, 0]``
    (+y of the COLMAP camera frame), ``use_gravity = True`` and ``max_rotation_error_deg = 0``
    so that its post-filter drops no frame. Edge weights are not passed (uniform).

    Parameters
    ----------
    graph : MeasurementGraph
    irls_loss_parameter_sigma_deg : float
        pycolmap's ``irls_loss_parameter_sigma`` (degrees; its default 5).
    """
    import pycolmap

    pycolmap.logging.minloglevel = 2  # glog: warnings and errors only
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.SIMPLE_PINHOLE, 100.0, 100, 100
    )
    rec.add_camera_with_trivial_rig(cam)
    priors = []
    for v in range(graph.num_cameras):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"c{v}", camera_id=1, image_id=v + 1))
        prior = pycolmap.PosePrior()
        prior.pose_prior_id = v + 1
        prior.corr_data_id = rec.image(v + 1).data_id
        prior.gravity = np.array([0.0, 1.0, 0.0])
        priors.append(prior)
    pg = pycolmap.PoseGraph()
    rots = _ry(-np.asarray(graph.eta_rad, dtype=np.float64))
    zero = np.zeros(3)
    for s, t, r in zip(graph.source, graph.target, rots, strict=True):
        edge = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(pycolmap.Rotation3d(r), zero))
        pg.add_edge(int(s) + 1, int(t) + 1, edge)
    opts = pycolmap.RotationEstimatorOptions()
    opts.use_gravity = True
    opts.max_rotation_error_deg = 0.0
    opts.irls_loss_parameter_sigma = float(irls_loss_parameter_sigma_deg)
    if not pycolmap.run_rotation_averaging(opts, pg, rec, priors):
        raise RuntimeError("pycolmap.run_rotation_averaging returned False")
    rmat = np.array(
        [rec.image(v + 1).cam_from_world().rotation.matrix() for v in range(graph.num_cameras)]
    )
    theta = np.arctan2(rmat[:, 0, 2], rmat[:, 0, 0])
    return _anchored(theta, graph.anchor)


#: name -> (solver, the importable module it needs).
REFERENCE_SOLVERS = {
    "shonan2": (shonan2, "gtsam"),
    "gtsam-lm": (gtsam_lm, "gtsam"),
    "gtsam-fastsync": (gtsam_fastsync, "gtsam"),
    "pycolmap-gravity": (pycolmap_gravity, "pycolmap"),
}


def available_references() -> list[str]:
    """Names in :data:`REFERENCE_SOLVERS` whose library is installed."""
    return [
        name
        for name, (_, mod) in REFERENCE_SOLVERS.items()
        if importlib.util.find_spec(mod) is not None
    ]


@dataclass(frozen=True)
class LaplacianSolve:
    """One anchored weighted-Laplacian solve (the ``bench scale`` yardstick).

    Attributes
    ----------
    assemble_s, setup_s, solve_s, total_s : float
        Wall seconds: building ``A^T W A`` and the right side, pyamg hierarchy set-up, CG.
    iterations : int
        CG iterations.
    rel_residual : float
        ``||b - L x|| / ||b||`` at the end.
    theta : (N,) float64
        The solution (anchor 0), not wrapped.
    """

    assemble_s: float
    setup_s: float
    solve_s: float
    total_s: float
    iterations: int
    rel_residual: float
    theta: np.ndarray


def laplacian_reference_solve(
    graph: MeasurementGraph, k: np.ndarray | None = None, *, tol: float = 1e-10, maxiter: int = 500
) -> LaplacianSolve:
    """Solve ``min sum_e w_e (theta_s - theta_t - eta_e - 2 pi K_e)^2`` with theta_anchor = 0.

    The normal equations (paper eq. 16, weighted) restricted to the non-anchor cameras, by
    pyamg smoothed aggregation as a preconditioner of CG, to ``||r|| / ||b|| <= tol``.

    Parameters
    ----------
    graph : MeasurementGraph
    k : (M,) int, optional
        Integer lift ``K`` (default zeros; the benchmark passes the true ``K_bar``).
    tol : float
        Relative residual tolerance of CG.
    maxiter : int
        CG iteration cap.
    """
    import pyamg

    t0 = time.perf_counter()
    n, m = graph.num_cameras, graph.num_edges
    s = graph.source.astype(np.int64)
    t = graph.target.astype(np.int64)
    a = sp.csr_matrix(
        (
            np.concatenate([np.ones(m), -np.ones(m)]),
            (np.concatenate([np.arange(m)] * 2), np.concatenate([s, t])),
        ),
        shape=(m, n),
    )
    w = np.asarray(graph.weight, dtype=np.float64)
    y = np.asarray(graph.eta_rad, dtype=np.float64)
    if k is not None:
        y = y + 2.0 * np.pi * np.asarray(k, dtype=np.float64)
    lap = (a.T @ sp.diags(w) @ a).tocsr()
    b = a.T @ (w * y)
    keep = np.ones(n, dtype=bool)
    keep[graph.anchor] = False
    lap = lap[keep][:, keep].tocsr()
    b = b[keep]
    t1 = time.perf_counter()
    ml = pyamg.smoothed_aggregation_solver(lap, symmetry="symmetric")
    t2 = time.perf_counter()
    residuals: list[float] = []
    x = ml.solve(b, tol=tol, accel="cg", maxiter=maxiter, residuals=residuals)
    t3 = time.perf_counter()
    rel = float(np.linalg.norm(b - lap @ x) / max(np.linalg.norm(b), 1e-300))
    theta = np.zeros(n)
    theta[keep] = x
    return LaplacianSolve(
        t1 - t0, t2 - t1, t3 - t2, t3 - t0, max(len(residuals) - 1, 0), rel, theta
    )
