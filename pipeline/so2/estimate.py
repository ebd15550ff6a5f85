"""Entry points of the SO(2) estimators: :func:`estimate_yaws` (one connected graph) and
:func:`estimate_network` (each connected component with its own anchor). They check the input
once and dispatch on ``SO2Config.method`` to the two-step methods (:mod:`pipeline.so2.two_step`)
or the baselines (:mod:`pipeline.so2.fl`, :mod:`pipeline.so2.spectral`).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from pipeline.config import SO2Config
from pipeline.errors import ConfigError, DegenerateInputError
from pipeline.graph.arrays import (
    Adjacency,
    check_graph,
    connected_components,
    subgraph,
)
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.so2.fl import estimate_fl
from pipeline.so2.robust import estimate_robust
from pipeline.so2.spectral import estimate_spectral
from pipeline.so2.step_c import blas_limit
from pipeline.so2.two_step import two_step
from pipeline.so2.types import NetworkEstimate, SO2Info, YawEstimate

__all__ = [
    "METHODS",
    "estimate_network",
    "estimate_yaws",
]


logger = logging.getLogger(__name__)


METHODS = ("robust", "minimal-cycles", "tree", "fl", "spectral")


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

    Methods (``config.method``): ``"robust"`` (:mod:`pipeline.so2.robust`, the default:
    outlier rejection and a joint K decision), ``"minimal-cycles"`` (Algorithm 2 on the
    T-minimal cycles),
    ``"tree"`` (Algorithm 1), ``"fl"`` and ``"spectral"`` (:mod:`pipeline.so2.fl`, :mod:`pipeline.so2.spectral`).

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
        On malformed arrays or values (:func:`pipeline.graph.arrays.check_graph`).
    DegenerateInputError
        If the graph is empty or not connected (the message says to use
        :func:`estimate_network`), or the comb tree does not fit.
    ConfigError
        On an unknown method, tree or solver.

    Examples
    --------
    A noise-free triangle: yaws (0, 3, -3) rad, eta = wrap(theta_s - theta_t); the edge
    (b, c) measures wrap(6) = 6 - 2 pi, so its lift is k = 1.

    >>> from pipeline.geometry.angles import wrap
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
        if config.method == "robust":
            return estimate_robust(graph, config, adj=adj)
        if config.method in ("fl", "spectral"):
            fn = estimate_fl if config.method == "fl" else estimate_spectral
            return fn(graph, config, adj=adj)
        return two_step(graph, config, adj)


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
