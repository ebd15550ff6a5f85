"""Integer lifts K of every edge from a yaw vector (the region of theta, paper eq. 10)."""

from __future__ import annotations

import logging

import numpy as np

from pipeline.geometry.angles import q
from pipeline.graph.measurement_graph import MeasurementGraph

__all__ = [
    "region_k",
]


logger = logging.getLogger(__name__)


def region_k(graph: MeasurementGraph, theta: np.ndarray) -> np.ndarray:
    s, t = graph.source, graph.target
    return q(theta[s] - theta[t] - np.asarray(graph.eta_rad))
