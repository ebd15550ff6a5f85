"""The first estimate along a spanning tree (paper eq. 20): spread edge values from the root."""

from __future__ import annotations

import logging

import numba
import numpy as np

from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import SpanningTree

__all__ = [
    "tree_spread",
]


logger = logging.getLogger(__name__)


# --- Step A: the first estimate along the tree (eq. 20) --------------------------------


@numba.njit(cache=True, nogil=True)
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

    >>> from pipeline.graph.trees import bfs_tree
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
