"""The measurement graph: relative yaw measurements as edge arrays (paper Sec. 2-3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "MeasurementGraph",
]


# --- measurement graph (produced by io/measurements and the front end) -------------


@dataclass(frozen=True)
class MeasurementGraph:
    """Relative yaw measurements between cameras, as edge arrays (paper Sec. 2-3).

    Attributes
    ----------
    camera_ids : tuple of str, length N
        Camera ids; node ``i`` of the arrays is ``camera_ids[i]``.
    source, target : (M,) int32
        Edge orientation ``(s(e), t(e))`` as node indices. Incidence matrix:
        ``A[e, s(e)] = +1``, ``A[e, t(e)] = -1`` (CONVENTIONS.md).
    eta_rad : (M,) float64
        ``eta_e = wrap(theta_s - theta_t + eps_e)`` in ``[-pi, pi)`` (paper eq. 1).
    weight : (M,) float64
        Positive edge weights (inverse variances, rad^-2, up to a common scale).
    anchor : int
        Index of the camera whose yaw is fixed to 0 (the paper's node 1).
    """

    camera_ids: tuple[str, ...]
    source: np.ndarray
    target: np.ndarray
    eta_rad: np.ndarray
    weight: np.ndarray
    anchor: int = 0

    @property
    def num_cameras(self) -> int:
        return len(self.camera_ids)

    @property
    def num_edges(self) -> int:
        return int(self.source.shape[0])
