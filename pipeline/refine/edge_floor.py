"""An error floor of the pairwise yaws, estimated against the refined yaws.

The two-view sigma of ``eta`` (with verify's floor from the closure of short cycles,
``pipeline.verify.error_floor``) cannot see errors that the cycles do not see: a
camera's focal length or gravity shared by all of its edges, the per-point errors of
photographs that are not independent. The refined yaws, from every track at once, are a
reference those errors do not share to first order. Against it each kept edge has the
residual ``r_e = eta_e - (theta_a - theta_b)`` (paper eq. 1; ``theta`` refined) with the
variance ``v_e = sigma_e^2 + sigma_a^2 + sigma_b^2`` (its stated sigma and the refined
yaws'), and one common floor ``f`` is estimated so that the residuals' normalised squares
average one (a variance-component estimate of one extra group, Foerstner 1979):

    mean_e( r_e^2 / (v_e + f^2) ) = 1,        f = 0 when mean_e( r_e^2 / v_e ) <= 1.    (F1)

``sqrt(sigma_e^2 + f^2)`` is then the edge's sigma the data support. It is reported
(``refine.json`` per component, ``camnet bench real``'s ``z_std_floor``), not fed back into
the SO(2) estimate, whose weights stay the two-view ones (the paper's method).
"""

from __future__ import annotations

import numpy as np

__all__ = ["edge_sigma_floor"]


def edge_sigma_floor(
    residual_rad: np.ndarray, variance_rad2: np.ndarray, *, min_edges: int = 5
) -> float | None:
    """The floor ``f`` of (F1), rad; None with fewer than ``min_edges`` finite edges.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> r = rng.normal(0.0, np.hypot(0.01, 0.05), 4000)  # stated 0.01, really 0.051
    >>> round(edge_sigma_floor(r, np.full(4000, 0.01**2)), 3)
    0.05
    >>> edge_sigma_floor(rng.normal(0.0, 0.01, 100), np.full(100, 0.01**2)) < 0.003
    True
    """
    r = np.asarray(residual_rad, float)
    v = np.asarray(variance_rad2, float)
    ok = np.isfinite(r) & np.isfinite(v) & (v > 0)
    if ok.sum() < min_edges:
        return None
    r2, v = r[ok] ** 2, v[ok]
    if np.mean(r2 / v) <= 1.0:
        return 0.0
    lo, hi = 0.0, float(np.sqrt(np.max(r2)))  # at f^2 = max r^2 the mean is below 1
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if np.mean(r2 / (v + mid**2)) > 1.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
