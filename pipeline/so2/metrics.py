"""Error measures of SO(2) estimates against ground truth (paper Sec. 3, 5.3, 8; CONVENTIONS.md).

- :func:`w_index`: ``W = (1/N) sum_v wrap(theta_hat_v - theta_bar_v)^2`` (eq. 3), rad^2.
- :func:`k_bar`, :func:`e_k`: ``K_bar = q(A theta_bar + eps)`` (Sec. 5.1) and the paper's
  ``e_K = ||K_bar - K_hat||^2 / M`` (Sec. 8), raw.
- :func:`k_class_equal`, :func:`e_k_aligned`: K is only defined up to ``A h`` (eq. 15), so
  a raw ``e_K`` can be large for a perfect estimate. The class check is ``R K_hat == R K_bar``
  and the aligned error removes the best integer lift first.
- :func:`yaw_errors`: per-camera errors in degrees, anchored and offset-aligned.
- :func:`resistance_to_anchor`, :func:`theory_w`: ``E[W] ~ sigma^2 / N * sum_v R_{v,anchor}``
  (Sec. 5.3, effective resistance, unit resistors) for ``R K_hat = R K_bar``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.config import SO2Config
from pipeline.geometry.angles import q, wrap
from pipeline.graph.arrays import adjacency
from pipeline.graph.cycles import CycleBasis
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import bfs_tree
from pipeline.so2.step_c import LaplacianSolver, yaw_std_rad

__all__ = [
    "YawErrors",
    "e_k",
    "e_k_aligned",
    "k_bar",
    "k_class_equal",
    "resistance_to_anchor",
    "theory_w",
    "w_index",
    "yaw_errors",
]


def w_index(theta_hat_rad: np.ndarray, theta_bar_rad: np.ndarray) -> float:
    """Eq. (3): ``W = (1/N) ||(theta_hat - theta_bar)_2pi||^2`` in rad^2.

    Both inputs anchored at the same camera (value 0 there).

    >>> round(w_index(np.array([0.0, np.pi - 0.1]), np.array([0.0, -np.pi + 0.1])), 12)
    0.02
    """
    d = wrap(np.asarray(theta_hat_rad, dtype=np.float64) - np.asarray(theta_bar_rad))
    return float(np.mean(d**2))


def k_bar(graph: MeasurementGraph, theta_bar_rad: np.ndarray, eps_rad: np.ndarray) -> np.ndarray:
    """``K_bar = q(A theta_bar + eps)`` (Sec. 5.1): the lifts with ``eta = A theta_bar + eps -
    2 pi K_bar`` (eq. 11).

    >>> g = MeasurementGraph(("a", "b"), np.array([0]), np.array([1]), np.zeros(1), np.ones(1))
    >>> k_bar(g, np.array([3.0, -3.0]), np.array([0.0])).tolist()
    [1]
    """
    th = np.asarray(theta_bar_rad, dtype=np.float64)
    return q(th[graph.source] - th[graph.target] + np.asarray(eps_rad, dtype=np.float64))


def e_k(k_hat: np.ndarray, k_bar_: np.ndarray) -> float:
    """The paper's raw ``e_K = ||K_bar - K_hat||^2 / M`` (Sec. 8).

    >>> e_k(np.array([0, 1, 0, 2]), np.array([0, 0, 0, 0]))
    1.25
    """
    d = np.asarray(k_bar_, dtype=np.int64) - np.asarray(k_hat, dtype=np.int64)
    return float(np.sum(d * d) / max(d.size, 1))


def k_class_equal(
    graph: MeasurementGraph,
    k_hat: np.ndarray,
    k_bar_: np.ndarray,
    basis: CycleBasis | None = None,
) -> bool:
    """Whether ``R K_hat == R K_bar`` (the same K class, Remark 5.1 / eq. 19).

    With ``basis`` given, checks ``R (K_hat - K_bar) = 0`` with its matrix; otherwise with the
    fundamental cycles of a BFS tree, computed as ``d - A h = 0`` for ``h`` integrated along
    the tree (the same test: ``r_h d`` for a fundamental cycle is ``(d - A h)`` on its edge).
    Any Z-basis gives the same answer (Prop. 2.2: ``ker R = Im A``).

    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 1, 2]), np.array([1, 2, 0]),
    ...                      np.zeros(3), np.ones(3))
    >>> k_class_equal(g, np.array([1, -1, 0]), np.zeros(3, int))  # = A h, h = (1, 0, 1)
    True
    >>> k_class_equal(g, np.array([1, 0, 0]), np.zeros(3, int))
    False
    """
    d = np.asarray(k_hat, dtype=np.int64) - np.asarray(k_bar_, dtype=np.int64)
    if basis is not None:
        return bool(not np.any(basis.R.astype(np.int64) @ d))
    from pipeline.graph.spread import tree_spread

    tree = bfs_tree(graph, adjacency(graph))
    h = np.rint(tree_spread(graph, tree, d.astype(np.float64))).astype(np.int64)
    return bool(np.all(d == h[graph.source] - h[graph.target]))


def e_k_aligned(
    graph: MeasurementGraph, k_hat: np.ndarray, k_bar_: np.ndarray
) -> tuple[float, np.ndarray]:
    """``e_K`` after removing the integer lift: ``min_h ||K_hat - K_bar - A h||^2 / M``
    over ``h = round(G A^T (K_hat - K_bar))`` (the anchored least-squares lift, rounded).

    When ``R K_hat = R K_bar`` this ``h`` is exact and the result is 0; otherwise it is
    positive (no integer ``h`` can close a wrong cycle sum). Returns the error and ``h``.

    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 1, 2]), np.array([1, 2, 0]),
    ...                      np.zeros(3), np.ones(3))
    >>> e_k_aligned(g, np.array([1, -1, 0]), np.zeros(3, int))[0]
    0.0
    >>> round(e_k_aligned(g, np.array([3, 0, 0]), np.zeros(3, int))[0], 6)
    1.0
    """
    d = np.asarray(k_hat, dtype=np.int64) - np.asarray(k_bar_, dtype=np.int64)
    unit = MeasurementGraph(
        graph.camera_ids,
        graph.source,
        graph.target,
        graph.eta_rad,
        np.ones(graph.num_edges),
        graph.anchor,
    )
    n = graph.num_cameras
    rhs = np.bincount(graph.source, weights=d, minlength=n) - np.bincount(
        graph.target, weights=d, minlength=n
    )
    solver = LaplacianSolver(unit, SO2Config(solver="auto"))
    h_real, _, _ = solver.solve(rhs.astype(np.float64))
    h = np.rint(h_real).astype(np.int64)
    r = d - (h[graph.source] - h[graph.target])
    return float(np.sum(r * r) / max(r.size, 1)), h


@dataclass(frozen=True)
class YawErrors:
    """Per-camera yaw errors against truth (CONVENTIONS.md, "Errors against ground truth").

    Attributes
    ----------
    anchored_deg : (N,) float64
        ``wrap(theta_hat_v - theta_bar_v)`` in degrees, both anchored at the anchor.
    aligned_deg : (N,) float64
        The same after removing the best global offset (circular mean of the differences).
    offset_deg : float
        That offset.
    rms_anchored_deg, max_anchored_deg, rms_aligned_deg, max_aligned_deg : float
    """

    anchored_deg: np.ndarray
    aligned_deg: np.ndarray
    offset_deg: float
    rms_anchored_deg: float
    max_anchored_deg: float
    rms_aligned_deg: float
    max_aligned_deg: float


def yaw_errors(theta_hat_rad: np.ndarray, theta_bar_rad: np.ndarray, anchor: int) -> YawErrors:
    """Anchored and offset-aligned per-camera errors (degrees), with RMS and max.

    The truth is re-anchored first (``theta_bar - theta_bar[anchor]``), so truth given in any
    frame works. NaN estimates (cameras not connected) are ignored in the summaries.

    >>> err = yaw_errors(np.array([0.0, 0.1, 0.2]), np.array([0.5, 0.5, 0.5]), anchor=0)
    >>> np.round(err.anchored_deg, 3).tolist(), round(err.rms_aligned_deg, 3)
    ([0.0, 5.73, 11.459], 4.678)
    """
    est = np.asarray(theta_hat_rad, dtype=np.float64)
    truth = np.asarray(theta_bar_rad, dtype=np.float64)
    d = wrap((est - est[anchor]) - (truth - truth[anchor]))
    ok = np.isfinite(d)
    offset = float(np.angle(np.mean(np.exp(1j * d[ok])))) if ok.any() else 0.0
    al = wrap(d - offset)
    an_deg, al_deg = np.degrees(d), np.degrees(al)

    def rms(x):
        return float(np.sqrt(np.mean(x[ok] ** 2))) if ok.any() else float("nan")

    def mx(x):
        return float(np.max(np.abs(x[ok]))) if ok.any() else float("nan")

    return YawErrors(
        an_deg,
        al_deg,
        float(np.degrees(offset)),
        rms(an_deg),
        mx(an_deg),
        rms(al_deg),
        mx(al_deg),
    )


def resistance_to_anchor(
    graph: MeasurementGraph,
    *,
    weighted: bool = False,
    how: str = "exact",
    probes: int = 64,
    seed: int = 0,
) -> np.ndarray:
    """Effective resistance ``R_{v,anchor}`` of every camera (Sec. 5.3).

    Unit resistors by default (the paper's setting); ``weighted=True`` uses resistances
    ``1 / w_e``. ``R_{v,anchor} = G_vv``, the diagonal of the anchored Green matrix (eq. 17),
    from sparse solves (``how="exact"``) or the effective-resistance sketch of
    :func:`pipeline.so2.step_c.yaw_std_rad` (``how="sketch"``, ``probes`` solves).

    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 1]), np.array([1, 2]),
    ...                      np.zeros(2), np.ones(2))
    >>> resistance_to_anchor(g).round(12).tolist()
    [0.0, 1.0, 2.0]
    """
    w = np.asarray(graph.weight, dtype=np.float64) if weighted else np.ones(graph.num_edges)
    g = MeasurementGraph(
        graph.camera_ids, graph.source, graph.target, graph.eta_rad, w, graph.anchor
    )
    cfg = SO2Config(yaw_std=how, yaw_std_probes=probes, yaw_std_seed=seed)
    std, _ = yaw_std_rad(g, cfg)
    return std**2


def theory_w(
    graph: MeasurementGraph, sigma_rad: float, *, weighted: bool = False, how: str = "exact"
) -> float:
    """``E[W] ~ sigma^2 / N * sum_v R_{v,anchor}`` (Sec. 5.3), rad^2.

    This is ``(1/N) E||G A^T eps||^2`` for i.i.d. zero-mean noise of variance ``sigma^2``;
    it is the expected W of the two-step estimators when ``R K_hat = R K_bar`` and the wrap
    of the output error is inactive. For uniform noise on ``[-eps_bar, eps_bar]``,
    ``sigma^2 = eps_bar^2 / 3``.

    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 1]), np.array([1, 2]),
    ...                      np.zeros(2), np.ones(2))
    >>> round(theory_w(g, 0.1), 12)  # (0 + 1 + 2) / 3 * 0.01
    0.01
    """
    r = resistance_to_anchor(graph, weighted=weighted, how=how)
    return float(sigma_rad**2 * np.sum(r) / graph.num_cameras)
