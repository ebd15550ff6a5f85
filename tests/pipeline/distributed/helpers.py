"""Small hand-countable graphs for the distributed tests."""

from __future__ import annotations

import numpy as np

from pipeline.geometry.angles import wrap
from pipeline.graph.measurement_graph import MeasurementGraph


def graph_from(s, t, rng, n=None, noise_rad=0.0) -> tuple[MeasurementGraph, np.ndarray]:
    """Measurements ``wrap(theta_s - theta_t + eps)`` on the given edges, anchor 0."""
    s = np.asarray(s, dtype=np.int32)
    t = np.asarray(t, dtype=np.int32)
    n = int(max(s.max(), t.max()) + 1) if n is None else n
    theta = rng.uniform(-np.pi, np.pi, n)
    theta[0] = 0.0
    eps = rng.uniform(-noise_rad, noise_rad, s.size) if noise_rad else np.zeros(s.size)
    eta = wrap(theta[s] - theta[t] + eps)
    ids = tuple(f"c{i}" for i in range(n))
    return MeasurementGraph(ids, s, t, eta, np.ones(s.size)), theta


def path(rng, n=4):
    return graph_from(np.arange(n - 1), np.arange(1, n), rng)


def triangle(rng):
    return graph_from([0, 1, 2], [1, 2, 0], rng)


def grid_2x2(rng):
    # 0 1 / 2 3: edges right (0,1), (2,3); down (0,2), (1,3).
    return graph_from([0, 2, 0, 1], [1, 3, 2, 3], rng)


def two_triangles(rng):
    # Triangles 0-1-2 and 1-2-3 sharing the edge (1, 2) (pipeline.graph.cycles' doctest graph).
    return graph_from([0, 0, 1, 1, 2], [1, 2, 2, 3, 3], rng)
