"""A posteriori certificate of the K class: is the estimate's ``K`` the true one's class?

Derivation (paper Sec. 5.2 and Remark 5.1). For a cycle ``h`` with row ``r_h``, eq. (11)
and ``r_h A = 0`` give ``r_h eta = r_h eps - 2 pi r_h K_bar``. Let ``c_h = wrap(r_h eta)``
(the cycle's closure, in ``[-pi, pi)``) and ``m_hat = -q(r_h eta)``, so ``r_h eta + 2 pi
m_hat = c_h``; eq. (13) sets ``r_h K_hat = m_hat``.

**Assumption.** Every edge used satisfies ``|eps_e| <= b_e = n sigma_e``, ``n =
so2.certificate_sigmas`` and ``sigma_e`` the edge's noise standard deviation from its
weight (``sigma_e^2 = f / w_e``: ``f = 1`` when the weights are exact inverse variances,
``measurements.weight_scale = "inverse_variance"``; otherwise the component's a posteriori
variance factor, itself an estimate). Then ``|r_h eps| <= B_h = sum_{e in h} b_e``.

**Per cycle.** The true ``m = r_h K_bar`` satisfies ``|r_h eta + 2 pi m| = |r_h eps| <=
B_h``. Every integer ``m' != m_hat`` gives ``|r_h eta + 2 pi m'| >= 2 pi - |c_h|``. So

- if ``|c_h| > B_h``, the data contradict the assumption on some edge of ``h``
  (an outlier, or sigmas too small): *inconsistent*;
- if ``B_h < 2 pi - |c_h|``, then ``m = m_hat``: eq. (13) holds on ``h``, *certified*
  (margin ``2 pi - |c_h| - B_h``);
- otherwise ``m`` could also be ``m_hat +- 1``: *ambiguous*.

Remark 5.1's a priori condition ``B_h < pi`` (``||R||_inf eps_bar < pi``) implies the
second case for any data; the a posteriori test also certifies cycles with ``B_h >= pi``
whose closure is small enough.

**Per component.** The rows of a cycle basis form a Z-basis of the cycle space, so when
every basis cycle is certified, ``R K_bar = m_hat`` and the true class is known
(Remark 5.1: ``K_hat = K_bar + A h``). The certificate is *guaranteed* when, in addition,
the estimate's ``K`` satisfies ``R K = m_hat`` (true for the Minimal cycles-algorithm by
construction; checked for every method). The basis is the T-minimal one of the used edges
(:func:`pipeline.graph.cycles.minimal_cycles`), whose short cycles have the smallest bounds.
Edges an estimator rejected are left out; if the rest do not connect the component, the
component is not guaranteed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry.angles import TWO_PI, q, wrap
from pipeline.graph.arrays import adjacency, connected_components
from pipeline.graph.cycles import minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import bfs_tree

__all__ = ["CycleCheck", "KCertificate", "certify_k_class"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CycleCheck:
    """One basis cycle that is not certified.

    Attributes
    ----------
    cameras : tuple of str
        The cycle's cameras in order (the first is not repeated at the end).
    status : {"ambiguous", "inconsistent", "wrong_k"}
        ``wrong_k``: certified, but the estimate's ``K`` disagrees with ``m_hat``.
    closure_rad : float
        ``c_h = wrap(r_h eta)``.
    bound_rad : float
        ``B_h = sum_e n sigma_e``.
    margin_rad : float
        ``2 pi - |c_h| - B_h`` (negative: not certified).
    """

    cameras: tuple
    status: str
    closure_rad: float
    bound_rad: float
    margin_rad: float


@dataclass(frozen=True)
class KCertificate:
    """The K-class certificate of one connected component (module docstring).

    Attributes
    ----------
    guaranteed : bool
    reason : str
        One line: why, or why not.
    num_cycles : int
        Basis cycles checked.
    num_ambiguous, num_inconsistent, num_wrong_k : int
    min_margin_rad : float or None
        Smallest ``2 pi - |c_h| - B_h`` over the basis (None without cycles).
    noise_sigmas : float
        ``n`` of the assumption.
    cycles : tuple of CycleCheck
        The failing cycles, worst margin first (at most ``max_listed``).
    """

    guaranteed: bool
    reason: str
    num_cycles: int = 0
    num_ambiguous: int = 0
    num_inconsistent: int = 0
    num_wrong_k: int = 0
    min_margin_rad: float | None = None
    noise_sigmas: float = 3.0
    cycles: tuple = field(default_factory=tuple)

    def to_json(self) -> dict:
        """The ``certificate`` object of a component in ``result.json``."""
        out = {
            "guaranteed": bool(self.guaranteed),
            "reason": self.reason,
            "num_cycles": int(self.num_cycles),
            "num_ambiguous": int(self.num_ambiguous),
            "num_inconsistent": int(self.num_inconsistent),
            "num_wrong_k": int(self.num_wrong_k),
            "noise_sigmas": float(self.noise_sigmas),
            "failing_cycles": [
                {
                    "cameras": list(c.cameras),
                    "status": c.status,
                    "closure_deg": float(np.degrees(c.closure_rad)),
                    "bound_deg": float(np.degrees(c.bound_rad)),
                    "margin_deg": float(np.degrees(c.margin_rad)),
                }
                for c in self.cycles
            ],
        }
        if self.min_margin_rad is not None:
            out["min_margin_deg"] = float(np.degrees(self.min_margin_rad))
        return out


def _cycle_cameras(graph: MeasurementGraph, edges: np.ndarray, signs: np.ndarray) -> tuple:
    """Camera ids around a cycle given its edges and orientation signs (walk order)."""
    s = graph.source[edges]
    t = graph.target[edges]
    # Oriented steps: a forward edge goes s -> t, a backward one t -> s.
    start = np.where(signs > 0, s, t).tolist()
    end = np.where(signs > 0, t, s).tolist()
    nxt = dict(zip(start, range(len(start)), strict=False))
    order, v = [], start[0]
    for _ in range(len(start)):
        order.append(graph.camera_ids[v])
        i = nxt.get(v)
        if i is None:
            break
        v = end[i]
        if v == start[0]:
            break
    return tuple(order)


def certify_k_class(
    graph: MeasurementGraph,
    k: np.ndarray,
    sigma_rad: np.ndarray,
    *,
    used: np.ndarray | None = None,
    noise_sigmas: float = 3.0,
    max_listed: int = 10,
    exact_max_length: int = 12,
) -> KCertificate:
    """Certify the K class of one connected component (module docstring).

    Parameters
    ----------
    graph : MeasurementGraph
        One connected component.
    k : (M,) int
        The estimate's integer lift (``yaw_s - yaw_t = eta + 2 pi k + residual``).
    sigma_rad : (M,) float
        Noise standard deviation of each edge (rad).
    used : (M,) bool, optional
        Edges the estimate used (default all); the others are left out.
    noise_sigmas : float
        ``n``: the assumption is ``|eps_e| <= n sigma_e``.
    max_listed : int
        Failing cycles listed, worst margin first.

    Returns
    -------
    KCertificate

    Examples
    --------
    A noise-free triangle with sigmas of 0.1 rad: every bound is 0.9 rad, the closure 0.

    >>> g = MeasurementGraph(tuple("abc"), np.array([0, 1, 2]), np.array([1, 2, 0]),
    ...                      np.array([0.5, 0.5, -1.0]), np.ones(3))
    >>> cert = certify_k_class(g, np.zeros(3, int), np.full(3, 0.1))
    >>> cert.guaranteed, cert.num_cycles, round(cert.min_margin_rad, 4)
    (True, 1, 5.3832)
    """
    m = graph.num_edges
    used = np.ones(m, dtype=bool) if used is None else np.asarray(used, dtype=bool)
    k = np.asarray(k, dtype=np.int64)
    sigma = np.asarray(sigma_rad, dtype=np.float64)
    idx = np.flatnonzero(used)
    sub = MeasurementGraph(
        graph.camera_ids,
        graph.source[idx],
        graph.target[idx],
        graph.eta_rad[idx],
        graph.weight[idx],
        anchor=graph.anchor,
    )
    if graph.num_cameras > 1:
        count, _ = connected_components(sub)
        if count > 1:
            return KCertificate(
                False,
                f"the used edges split the component into {count} parts "
                f"({m - idx.size} edge(s) rejected): no common K class",
                noise_sigmas=noise_sigmas,
            )
    n_cyc = sub.num_edges - sub.num_cameras + 1
    if n_cyc <= 0:
        return KCertificate(
            True, "no cycles: every K gives the same yaws", noise_sigmas=noise_sigmas
        )
    if not np.all(np.isfinite(sigma[idx])):
        return KCertificate(
            False,
            "no noise sigmas for the edges (e.g. relative weights on a tree)",
            num_cycles=n_cyc,
            noise_sigmas=noise_sigmas,
        )
    adj = adjacency(sub)
    basis = minimal_cycles(sub, bfs_tree(sub, adj), adj, exact_max_length=exact_max_length)
    R = basis.R
    closure = wrap(R @ sub.eta_rad)
    m_hat = -q(R @ sub.eta_rad)
    bound = abs(R).astype(np.float64) @ (noise_sigmas * sigma[idx])
    margin = TWO_PI - np.abs(closure) - bound
    inconsistent = np.abs(closure) > bound
    ambiguous = ~inconsistent & (margin <= 0)
    certified = ~inconsistent & ~ambiguous
    wrong_k = certified & (np.asarray(R @ k[idx]).ravel() != m_hat)
    failing = np.flatnonzero(~certified | wrong_k)
    failing = failing[np.argsort(margin[failing], kind="stable")][:max_listed]
    checks = []
    for h in failing.tolist():
        lo, hi = R.indptr[h], R.indptr[h + 1]
        status = "inconsistent" if inconsistent[h] else "ambiguous" if ambiguous[h] else "wrong_k"
        checks.append(
            CycleCheck(
                cameras=_cycle_cameras(sub, R.indices[lo:hi], R.data[lo:hi]),
                status=status,
                closure_rad=float(closure[h]),
                bound_rad=float(bound[h]),
                margin_rad=float(margin[h]),
            )
        )
    n_amb, n_inc, n_wk = int(ambiguous.sum()), int(inconsistent.sum()), int(wrong_k.sum())
    ok = n_amb == 0 and n_inc == 0 and n_wk == 0
    if ok:
        reason = (
            f"all {n_cyc} basis cycles close within their noise bounds with margin "
            f"(|eps_e| <= {noise_sigmas:g} sigma_e assumed)"
        )
    else:
        parts = []
        if n_amb:
            parts.append(f"{n_amb} ambiguous")
        if n_inc:
            parts.append(f"{n_inc} inconsistent with the noise bounds")
        if n_wk:
            parts.append(f"{n_wk} where the estimate's K differs from the certified class")
        first = checks[0]
        reason = (
            f"{', '.join(parts)} of {n_cyc} basis cycles; first: "
            f"{'-'.join(first.cameras)} ({first.status}, closure "
            f"{np.degrees(first.closure_rad):.1f} deg, bound {np.degrees(first.bound_rad):.1f} deg)"
        )
    return KCertificate(
        guaranteed=ok,
        reason=reason,
        num_cycles=n_cyc,
        num_ambiguous=n_amb,
        num_inconsistent=n_inc,
        num_wrong_k=n_wk,
        min_margin_rad=float(margin.min()),
        noise_sigmas=noise_sigmas,
        cycles=tuple(checks),
    )
