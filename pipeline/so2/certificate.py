"""A posteriori certificate of the K class: is the estimate's ``K`` the true one's class?

What it guarantees, exactly: **if** every edge the estimate used (the kept edges) has noise
within its bound, ``|eps_e| <= n sigma_e``, **then** the estimate's integer lift ``K`` is in
the true class (Remark 5.1: ``K_hat = K_bar + A h``), so the yaws are the paper's step C
solution with the true K on those edges. It says nothing about an edge that breaks the
assumption: an outlier that agrees with the estimate (for example the one edge holding a
part of the network that the estimate placed wrongly) leaves every cycle closing within its
bound, and no test on the data can tell it from an inlier. Hence three statuses:

- ``guaranteed``: every basis cycle certified, the estimate's K in that class, and no edge
  of the component rejected by the estimator (nothing in the data points to an outlier);
- ``conditional``: the same on the kept edges, but the estimator rejected edges as outliers:
  outliers are present, the detector is not perfect (``camnet bench outliers``: 26-70 % of
  the outliers found at p = 0.2), and the certificate holds only if none of the kept edges
  is one. Measured on the benchmark's draws: most wrong outlier-path estimates pass every
  cycle check (their kept outliers fit the estimate), so this is not ``guaranteed``;
- ``not_guaranteed``: a basis cycle is ambiguous or inconsistent, the estimate's K differs
  from the certified class, or the kept edges do not connect the component.

Derivation (paper Sec. 5.2 and Remark 5.1). For a cycle ``h`` with row ``r_h``, eq. (11)
and ``r_h A = 0`` give ``r_h eta = r_h eps - 2 pi r_h K_bar``. Let ``c_h = wrap(r_h eta)``
(the cycle's closure, in ``[-pi, pi)``) and ``m_hat = -q(r_h eta)``, so ``r_h eta + 2 pi
m_hat = c_h``; eq. (13) sets ``r_h K_hat = m_hat``.

**Assumption.** Every edge used satisfies ``|eps_e| <= b_e = n sigma_e``, ``n =
so2.certificate_sigmas``. ``sigma_e^2 = f / w_e``: ``f = 1`` when the weights are exact
inverse variances (``measurements.weight_scale = "inverse_variance"``); otherwise ``f`` is
estimated, and an estimate can be too small (the closure scale of the robust estimator was
0.64x the true one on a 10 x 10 grid with 20 % outliers, where the estimate that it led to
was wrong), so the bound uses an upper confidence limit instead (:func:`noise_sigma_bound`):
the larger of the kept edges' a posteriori variance factor and the robust estimator's
closure scale squared, times ``dof / chi2_{1 - confidence}(dof)``. Then ``|r_h eps| <= B_h
= sum_{e in h} b_e``.

**Per cycle.** The true ``m = r_h K_bar`` satisfies ``|r_h eta + 2 pi m| = |r_h eps| <=
B_h``. Every integer ``m' != m_hat`` gives ``|r_h eta + 2 pi m'| >= 2 pi - |c_h|``. So

- if ``|c_h| > B_h``, the data contradict the assumption on some edge of ``h``
  (an outlier, or sigmas too small): *inconsistent*;
- if ``B_h < 2 pi - |c_h|``, then ``m = m_hat``: eq. (13) holds on ``h``, *certified*
  (margin ``2 pi - |c_h| - B_h``);
- otherwise ``m`` could also be ``m_hat +- 1``: *ambiguous*.

Remark 5.1's a priori condition ``B_h < pi`` (``||R||_inf eps_bar < pi``) implies the
second case for any data; the a posteriori test also certifies cycles with ``B_h >= pi``
whose closure is small enough. The hard bound is loose for a consistency test (a 4-cycle of
pi/8 uniform noise, ``sigma = 0.227`` rad, has ``B_h = 2.7`` rad at ``n = 3``): an outlier
inside a cycle is rarely *inconsistent*, which is why rejected edges make the certificate
``conditional`` rather than a check of the kept edges.

**Per component.** The rows of a cycle basis form a Z-basis of the cycle space, so when
every basis cycle is certified, ``R K_bar = m_hat`` and the true class is known
(Remark 5.1: ``K_hat = K_bar + A h``). The certificate requires, in addition, that the
estimate's ``K`` satisfies ``R K = m_hat`` (true for the Minimal cycles-algorithm by
construction; checked for every method). The basis is the T-minimal one of the used edges
(:func:`pipeline.graph.cycles.minimal_cycles`), whose short cycles have the smallest bounds.
Edges an estimator rejected are left out; if the rest do not connect the component, it is
not guaranteed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.special import chdtri  # not scipy.stats: 0.45 s to import

from pipeline.config import SO2Config
from pipeline.geometry.angles import TWO_PI, q, wrap
from pipeline.graph.arrays import adjacency, connected_components
from pipeline.graph.cycles import minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import bfs_tree

__all__ = [
    "STATUSES",
    "CycleCheck",
    "KCertificate",
    "certify_estimate",
    "certify_k_class",
    "noise_sigma_bound",
]

logger = logging.getLogger(__name__)

#: The certificate statuses (module docstring); only the first sets ``guaranteed``.
STATUSES = ("guaranteed", "conditional", "not_guaranteed")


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
        ``status == "guaranteed"``.
    reason : str
        One line: what holds, under which assumption, or why not.
    num_cycles : int
        Basis cycles checked.
    num_ambiguous, num_inconsistent, num_wrong_k : int
    min_margin_rad : float or None
        Smallest ``2 pi - |c_h| - B_h`` over the basis (None without cycles).
    noise_sigmas : float
        ``n`` of the assumption.
    cycles : tuple of CycleCheck
        The failing cycles, worst margin first (at most ``max_listed``).
    status : {"guaranteed", "conditional", "not_guaranteed"}
        :data:`STATUSES` (module docstring).
    assumption : str
        The assumption the K class rests on: the bound and where its sigmas come from.
    num_rejected : int
        Edges of the component left out (rejected by the estimator).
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
    status: str = ""
    assumption: str = ""
    num_rejected: int = 0

    def __post_init__(self):
        if not self.status:
            object.__setattr__(
                self, "status", "guaranteed" if self.guaranteed else "not_guaranteed"
            )

    def to_json(self) -> dict:
        """The ``certificate`` object of a component in ``result.json``."""
        out = {
            "guaranteed": bool(self.guaranteed),
            "status": self.status,
            "reason": self.reason,
            "assumption": self.assumption,
            "num_rejected": int(self.num_rejected),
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


def noise_sigma_bound(
    weight: np.ndarray,
    *,
    exact: bool,
    variance_factor: float | None = None,
    scale_rad: float | None = None,
    dof: int = 0,
    confidence: float = 0.99,
) -> tuple[np.ndarray, str]:
    """Edge noise sigmas for the certificate's bound, and where they come from (one line).

    ``sigma_e = sqrt(f / w_e)``. ``exact`` (inverse-variance weights): ``f = 1``. Otherwise
    ``f`` is estimated, from the kept edges' a posteriori variance factor and the robust
    estimator's closure scale ``s`` (``f = s^2`` for it); either can come out too small on a
    small contaminated graph, so ``f`` is the upper ``confidence`` limit of the larger one,
    ``f_hat dof / chi2_{1 - confidence}(dof)`` (a normal sample's variance with ``dof``
    degrees of freedom: 1.22x on sigma at ``dof = 81``, the 10 x 10 grid, and 0.99).

    Parameters
    ----------
    weight : (M,) float
    exact : bool
    variance_factor, scale_rad : float, optional
        Estimates of ``f`` and ``sqrt(f)`` (NaN or None: not available).
    dof : int
        Kept edges minus cameras plus one.
    confidence : float

    Returns
    -------
    sigma : (M,) float64
        NaN when ``f`` is neither exact nor estimated.
    source : str

    Examples
    --------
    >>> sigma, why = noise_sigma_bound(np.ones(2), exact=False, variance_factor=0.04, dof=81)
    >>> round(float(sigma[0]) / 0.2, 2)
    1.22
    """
    w = np.asarray(weight, dtype=np.float64)
    if exact:
        return np.sqrt(1.0 / w), "sigma_e^2 = 1 / w_e (inverse-variance weights)"
    cands = []
    if variance_factor is not None and np.isfinite(variance_factor):
        cands.append(("the kept edges' variance factor", float(variance_factor)))
    if scale_rad is not None and np.isfinite(scale_rad):
        cands.append(("the robust closure scale squared", float(scale_rad) ** 2))
    if not cands or dof <= 0:
        return np.full(w.shape, np.nan), "no estimate of the noise scale (no redundancy)"
    name, f_hat = max(cands, key=lambda c: c[1])
    factor = dof / float(chdtri(dof, confidence))  # the 1 - confidence quantile
    f = f_hat * factor
    source = (
        f"sigma_e^2 = f / w_e, f = {f:.4g} rad^2: the {100 * confidence:g} % upper confidence "
        f"limit (x{factor:.3g} on f, x{np.sqrt(factor):.3g} on sigma, {dof} dof) of {name} "
        f"({f_hat:.4g})"
    )
    return np.sqrt(f / w), source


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
    sigma_source: str = "sigma_e given",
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
    sigma_source : str
        Where ``sigma_rad`` comes from (:func:`noise_sigma_bound`), quoted in ``assumption``.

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

    The same triangle with one edge rejected: the other two form no cycle, nothing is checked.

    >>> cert = certify_k_class(g, np.zeros(3, int), np.full(3, 0.1), used=np.array([1, 1, 0]))
    >>> cert.status, cert.guaranteed
    ('conditional', False)
    """
    m = graph.num_edges
    used = np.ones(m, dtype=bool) if used is None else np.asarray(used, dtype=bool)
    k = np.asarray(k, dtype=np.int64)
    sigma = np.asarray(sigma_rad, dtype=np.float64)
    idx = np.flatnonzero(used)
    n_rej = m - idx.size
    assumption = (
        f"|eps_e| <= {noise_sigmas:g} sigma_e on each of the {idx.size} "
        f"{'kept ' if n_rej else ''}edges ({sigma_source})"
    )
    if n_rej:
        assumption += (
            f"; {n_rej} edge(s) were rejected as outliers, so outliers are present and a kept "
            "one that agrees with the estimate would break this without showing"
        )
    common = dict(noise_sigmas=noise_sigmas, assumption=assumption, num_rejected=n_rej)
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
                f"({n_rej} edge(s) rejected): no common K class",
                **common,
            )
    n_cyc = sub.num_edges - sub.num_cameras + 1
    if n_cyc <= 0:
        if n_rej:
            return KCertificate(
                False,
                f"conditional: the {idx.size} kept edges form no cycle (every K gives the same "
                f"yaws), but {n_rej} edge(s) were rejected: the yaws rest on the kept ones",
                status="conditional",
                **common,
            )
        return KCertificate(True, "no cycles: every K gives the same yaws", **common)
    if not np.all(np.isfinite(sigma[idx])):
        return KCertificate(
            False,
            "no noise sigmas for the edges (e.g. relative weights on a tree)",
            num_cycles=n_cyc,
            **common,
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
    status = "not_guaranteed" if not ok else "conditional" if n_rej else "guaranteed"
    if ok:
        kept = "kept " if n_rej else ""
        reason = (
            f"all {n_cyc} basis cycles of the {idx.size} {kept}edges close within their noise "
            f"bounds with margin: the K class is the true one if |eps_e| <= "
            f"{noise_sigmas:g} sigma_e on every {kept}edge"
        )
        if n_rej:
            reason = (
                f"conditional: {reason}; not guaranteed, {n_rej} edge(s) were rejected as "
                "outliers and a kept outlier that agrees with the estimate would not show"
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
        guaranteed=status == "guaranteed",
        reason=reason,
        num_cycles=n_cyc,
        num_ambiguous=n_amb,
        num_inconsistent=n_inc,
        num_wrong_k=n_wk,
        min_margin_rad=float(margin.min()),
        cycles=tuple(checks),
        status=status,
        assumption=assumption,
        num_rejected=n_rej,
        noise_sigmas=noise_sigmas,
    )


def certify_estimate(
    graph: MeasurementGraph,
    k: np.ndarray,
    config: SO2Config,
    *,
    used: np.ndarray | None = None,
    exact_weights: bool = False,
    variance_factor: float | None = None,
    scale_rad: float | None = None,
) -> KCertificate:
    """The certificate ``result.json`` gives one connected component: the sigmas of
    :func:`noise_sigma_bound`, then :func:`certify_k_class` with the ``so2.certificate_*``
    settings (also what ``camnet bench outliers`` counts).

    Parameters
    ----------
    graph : MeasurementGraph
        One connected component.
    k : (M,) int
    config : SO2Config
    used : (M,) bool, optional
        Edges the estimate kept (default all).
    exact_weights : bool
        The weights are inverse variances (``measurements.weight_scale``).
    variance_factor, scale_rad : float, optional
        The estimate's a posteriori variance factor and, for the robust estimator, its
        closure scale (:attr:`pipeline.so2.robust.RobustInfo.scale_rad`).
    """
    used = np.ones(graph.num_edges, bool) if used is None else np.asarray(used, dtype=bool)
    sigma, source = noise_sigma_bound(
        graph.weight,
        exact=exact_weights,
        variance_factor=variance_factor,
        scale_rad=scale_rad,
        dof=int(used.sum()) - graph.num_cameras + 1,
        confidence=config.certificate_confidence,
    )
    return certify_k_class(
        graph,
        k,
        sigma,
        used=used,
        noise_sigmas=config.certificate_sigmas,
        exact_max_length=config.minimal_exact_max_length,
        sigma_source=source,
    )
