"""Honest eta sigmas: competing yaw basins and the error floor of photographs (issue 9, item 1).

A two-view eta sigma from the Gauss-Newton covariance (``s_e``, with the gravity prior's
share) falls as ``1 / sqrt(inliers)``: it treats the per-match errors as independent.
The errors of photographs are not (calibration, lens and feature-location errors shared
by many matches), and real eta errors stay at 0.05-0.2 deg on pairs whose ``s_e`` says
0.001 deg. Nor does ``s_e`` know of another basin of the cost with a clearly different
yaw (:mod:`pipeline.two_view.ambiguity`). This module gives every edge a variance

    v_e = mixture variance, about the estimate, of the pair's tempered yaw profile,    (F1)

with the central basin a Gaussian of variance ``s_e^2 + f^2`` (``f`` the error floor,
added in quadrature) and every profile offset ``delta_i`` outside it a mass

    m_i = exp(-tau dchi2_i / 2) w_i / sqrt(2 pi (s_e^2 + f^2)),   tau = s_e^2 / (s_e^2 + f^2),

(``w_i`` the grid step, or the Laplace width of a basin narrower than the step)

so ``v_e = (s_e^2 + f^2 + sum_i m_i delta_i^2) / (1 + sum_i m_i)``. ``tau`` tempers the
profile's evidence as the floor tempers the curvature: with correlated errors the
matches are worth fewer independent ones, for the far offsets as for the near ones.
A pair whose alternative mass ``sum m_i`` (offsets beyond ``ambiguity_min_separation_deg``)
exceeds ``ambiguity_max_mass`` is dropped, with the offset and cost of its best
alternative in the reason.

The floor ``f`` is estimated from the short cycles of the measurement graph
(:func:`pipeline.verify.edges.short_cycles`): on a cycle ``c`` the misclosure
``wrap(r . eta)`` has variance ``sum_{e in c} v_e(f)`` (paper Sec. 3: ``R eta = R eps``
up to multiples of 2 pi), so ``z_c^2 = wrap(r . eta)^2 / sum_e v_e(f)`` is chi-square
with one degree of freedom. ``f`` is the smallest value with

    median_c z_c^2(f) <= 0.4549 (the median of chi-square with 1 DoF),                (F2)

found by bisection (``v_e`` grows with ``f``), on the cycles of the edges the cycle check
kept (before it, wrong edges spoil most cycles of a dense graph); the median keeps the
few left from setting the floor. One floor for the whole network.

Order in the verify stage: (F1) without floor and the ambiguity drop
(:func:`honest_candidates`), the local and cycle checks
(:func:`pipeline.verify.edges.verify_edges`), then the floor and the final sigmas, with
the ambiguity and sigma checks again (:func:`final_sigmas`).

Deviation (not identifiable here): errors common to all edges of one camera (its
intrinsics, its gravity) shift that camera's measurements alike; every cycle through it
still closes, so no floor estimated from cycles sees them. On the real sets they were
most of what the truth shows (issue 9 report).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from pipeline.config import VerifyConfig
from pipeline.geometry.angles import wrap
from pipeline.verify.edges import CandidateEdges, short_cycles

__all__ = [
    "CHI2_1_MEDIAN",
    "EdgeProfiles",
    "ErrorFloor",
    "edge_variances",
    "estimate_error_floor",
    "final_sigmas",
    "honest_candidates",
]

#: Median of the chi-square distribution with one degree of freedom.
CHI2_1_MEDIAN = 0.454936423119572


@dataclass(frozen=True)
class EdgeProfiles:
    """The inputs of (F1) for M edges.

    Attributes
    ----------
    sigma_rad : (M,) float64
        Two-view eta sigma ``s_e`` (Gauss-Newton, with the gravity prior's share), rad.
    step_rad : (M,) float64
        Spacing of each edge's profile offsets (nan where it has none).
    dchi2 : tuple of (P_e,) arrays or None
        Each edge's profile ``dchi2`` on the offsets ``(i - (P_e - 1) / 2) * step``
        (:class:`pipeline.two_view.ambiguity.YawProfile`); None where absent.
    """

    sigma_rad: np.ndarray
    step_rad: np.ndarray
    dchi2: tuple


@dataclass(frozen=True)
class ErrorFloor:
    """Outcome of :func:`estimate_error_floor`.

    Attributes
    ----------
    sigma_rad : float
        The floor ``f`` (rad), added in quadrature to every edge.
    num_cycles : int
        Short cycles used.
    median_z2_before : float
        ``median z_c^2`` with ``f = 0`` (nan without cycles): how far the two-view
        sigmas alone were from covering the misclosures (0.45 is calibrated).
    source : str
        ``"cycles"`` or ``"default"`` (too few cycles).
    """

    sigma_rad: float
    num_cycles: int
    median_z2_before: float
    source: str


def edge_variances(
    profiles: EdgeProfiles, floor_rad: float, min_separation_rad: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(F1) per edge: variance, alternative mass, best alternative offset and its dchi2.

    Returns
    -------
    var_rad2 : (M,) float64
    alt_mass : (M,) float64
        ``sum m_i`` over offsets at least ``min_separation_rad`` from the estimate.
    alt_offset_rad, alt_dchi2 : (M,) float64
        The offset beyond the separation with the largest tempered likelihood, and its
        untempered ``dchi2`` (nan without a profile).

    Examples
    --------
    A sharp edge (0.01 deg) with a second basin 8 deg away whose cost is 4 sigma^2 above
    the estimate's; no floor: the pair is ambiguous, and its sigma covers the alternative.

    >>> step = math.radians(0.5)
    >>> off = np.arange(-20, 21) * step
    >>> d = np.minimum((off / 1.7e-4) ** 2, 4.0 + ((off - 16 * step) / 1.7e-4) ** 2)
    >>> p = EdgeProfiles(np.array([1.7e-4]), np.array([step]), (d,))
    >>> v, mass, alt, _ = edge_variances(p, 0.0, math.radians(1.0))
    >>> round(math.degrees(alt[0]), 1), bool(mass[0] > 0.1), round(math.degrees(v[0] ** 0.5), 2)
    (8.0, True, 2.76)
    """
    s2 = np.where(np.isfinite(profiles.sigma_rad), profiles.sigma_rad, np.inf) ** 2
    f2 = float(floor_rad) ** 2
    m = len(s2)
    var = s2 + f2
    mass = np.zeros(m)
    alt_off = np.full(m, np.nan)
    alt_d = np.full(m, np.nan)
    for e in range(m):
        d = profiles.dchi2[e]
        if d is None or not np.isfinite(var[e]) or var[e] <= 0:
            continue
        d = np.asarray(d, float)
        step = float(profiles.step_rad[e])
        off = (np.arange(d.size) - (d.size - 1) / 2) * step
        v0 = var[e]
        tau = s2[e] / v0
        outside = np.abs(off) > max(3.0 * math.sqrt(v0), 1.5 * step)
        logl = -0.5 * tau * d
        # Width of each offset's cell, or of its basin where that is narrower (Laplace:
        # the tempered likelihood exp(-tau c x^2 / 4) of the profile's second difference c
        # has variance 2 / (tau c); exact for a quadratic basin).
        c = np.full(d.size, np.inf)
        c[1:-1] = (d[:-2] - 2.0 * d[1:-1] + d[2:]) / step**2
        with np.errstate(over="ignore", divide="ignore"):  # a flat basin: width inf, as meant
            basin = np.where(c > 0, np.sqrt(4 * math.pi / (tau * np.maximum(c, 1e-300))), np.inf)
        width = np.minimum(step, basin)
        mi = np.where(outside, np.exp(np.minimum(logl, 50.0)), 0.0) * width
        mi /= math.sqrt(2 * math.pi * v0)
        var[e] = (v0 + float(mi @ off**2)) / (1.0 + float(mi.sum()))
        far = np.abs(off) >= min_separation_rad
        mass[e] = float(mi[far].sum())
        if far.any():
            k = int(np.flatnonzero(far)[np.argmax(logl[far])])
            alt_off[e], alt_d[e] = off[k], d[k]
    return var, mass, alt_off, alt_d


def estimate_error_floor(
    num_nodes: int,
    source: np.ndarray,
    target: np.ndarray,
    eta_rad: np.ndarray,
    profiles: EdgeProfiles,
    active: np.ndarray,
    *,
    max_cycle_length: int,
    min_cycles: int,
    default_rad: float,
    min_separation_rad: float,
    max_floor_rad: float = math.radians(10.0),
) -> ErrorFloor:
    """The error floor ``f`` of (F2) from the short cycles of the ``active`` edges.

    Parameters
    ----------
    num_nodes : int
    source, target : (M,) int
        Edge orientation (``eta = theta_s - theta_t``).
    eta_rad : (M,) float64
    profiles : EdgeProfiles
    active : (M,) bool
        Edges whose cycles are used (those that passed the local checks).
    max_cycle_length, min_cycles : int
        Longest cycle searched; fewest cycles for an estimate (else ``default_rad``).
    default_rad, min_separation_rad, max_floor_rad : float

    Returns
    -------
    ErrorFloor

    Examples
    --------
    A ring of 40 triangles whose edges err by 0.1 deg while their sigmas say 0.001 deg:
    the floor comes out near 0.1 deg.

    >>> rng = np.random.default_rng(0)
    >>> n = 41; s = np.r_[np.arange(n - 1), np.arange(n - 2)]
    >>> t = np.r_[np.arange(1, n), np.arange(2, n)]
    >>> eta = rng.normal(0, math.radians(0.1), s.size)
    >>> p = EdgeProfiles(np.full(s.size, 1.7e-5), np.full(s.size, np.nan), (None,) * s.size)
    >>> f = estimate_error_floor(n, s, t, eta, p, np.ones(s.size, bool), max_cycle_length=3,
    ...                          min_cycles=3, default_rad=0.0, min_separation_rad=0.02)
    >>> 0.06 < math.degrees(f.sigma_rad) < 0.16, f.num_cycles
    (True, 39)
    """
    cycles = short_cycles(num_nodes, source, target, active, max_cycle_length)
    if len(cycles) < min_cycles:
        return ErrorFloor(float(default_rad), len(cycles), math.nan, "default")
    eta = np.where(np.isfinite(eta_rad), eta_rad, 0.0)
    close2 = np.array([float(wrap(np.sum(sg * eta[ed]))) ** 2 for ed, sg in cycles])

    def median_z2(f: float) -> float:
        var = edge_variances(profiles, f, min_separation_rad)[0]
        pred = np.array([var[ed].sum() for ed, _ in cycles])
        return float(np.median(close2 / np.maximum(pred, 1e-30)))

    before = median_z2(0.0)
    if before <= CHI2_1_MEDIAN:
        return ErrorFloor(0.0, len(cycles), before, "cycles")
    lo, hi = 1e-7, float(max_floor_rad)  # geometric bisection: the floor spans decades
    if median_z2(hi) > CHI2_1_MEDIAN:
        return ErrorFloor(hi, len(cycles), before, "cycles")
    while hi > 1.001 * lo:
        mid = math.sqrt(lo * hi)
        if median_z2(mid) > CHI2_1_MEDIAN:
            lo = mid
        else:
            hi = mid
    return ErrorFloor(hi, len(cycles), before, "cycles")


def _field(record, name: str):
    """``record.name`` of a two-view record (``PairGeometry``) or ``record[name]`` of a dict."""
    if isinstance(record, dict):
        return record.get(name)
    return getattr(record, name, None)


def _profiles_from_records(records, sigma_rad: np.ndarray) -> EdgeProfiles:
    steps = (_field(r, "yaw_profile_step_rad") for r in records)
    step = np.array([np.nan if v is None else v for v in steps], np.float64)
    d = tuple(
        None
        if _field(r, "yaw_profile_dchi2") is None
        else np.asarray(_field(r, "yaw_profile_dchi2"), float)
        for r in records
    )
    return EdgeProfiles(np.asarray(sigma_rad, np.float64), step, d)


def _floor(cand: CandidateEdges, profiles, active, num_nodes: int, config: VerifyConfig):
    if not config.error_floor:
        return ErrorFloor(float(np.radians(config.error_floor_default_deg)), 0, math.nan, "off")
    return estimate_error_floor(
        num_nodes,
        cand.source,
        cand.target,
        cand.eta_rad,
        profiles,
        active,
        max_cycle_length=config.max_cycle_length,
        min_cycles=config.error_floor_min_cycles,
        default_rad=math.radians(config.error_floor_default_deg),
        min_separation_rad=math.radians(config.ambiguity_min_separation_deg),
    )


def _ambiguity_reason(mass, alt, alt_d, config: VerifyConfig) -> str:
    return (
        f"ambiguous: a yaw {math.degrees(alt):+.2f} deg away explains the matches "
        f"almost as well (cost {alt_d:.1f} sigma_px^2 above the estimate's; "
        f"{mass:.2f} of the probability outside its basin > "
        f"verify.ambiguity_max_mass = {config.ambiguity_max_mass})"
    )


def honest_candidates(
    cand: CandidateEdges, records, config: VerifyConfig
) -> tuple[CandidateEdges, EdgeProfiles]:
    """The candidates with the sigmas of (F1) without floor, ambiguous pairs marked failed.

    Before the cycle check the floor is not known (wrong edges spoil most cycles of a
    dense graph: on a 12-camera object ring the median misclosure of its short cycles was
    23 deg), so the profile is taken untempered; edges whose alternative mass already
    exceeds ``config.ambiguity_max_mass`` get the failure ``"ambiguous: ..."`` (dropped by
    :func:`pipeline.verify.edges.verify_edges` with that reason). A floor only raises the
    mass (``tau < 1``), so no edge dropped here would be kept with it.

    Parameters
    ----------
    cand : CandidateEdges
        With the two-view sigmas.
    records : sequence of PairGeometry (or dict)
        The two-view records of the same edges (``yaw_profile_step_rad``,
        ``yaw_profile_dchi2`` where the profile was computed).
    config : VerifyConfig
    """
    profiles = _profiles_from_records(records, cand.eta_sigma_rad)
    sep = math.radians(config.ambiguity_min_separation_deg)
    var, mass, alt, alt_d = edge_variances(profiles, 0.0, sep)
    failure = list(cand.failure)
    for e in range(cand.num_edges):
        if not failure[e] and mass[e] > config.ambiguity_max_mass:
            failure[e] = _ambiguity_reason(mass[e], alt[e], alt_d[e], config)
    honest = dataclasses.replace(cand, eta_sigma_rad=np.sqrt(var), failure=tuple(failure))
    return honest, profiles


def final_sigmas(
    cand: CandidateEdges,
    profiles: EdgeProfiles,
    kept: np.ndarray,
    num_nodes: int,
    config: VerifyConfig,
) -> tuple[np.ndarray, ErrorFloor, np.ndarray, tuple[str, ...]]:
    """(F1) with the floor (F2) estimated on the short cycles of the ``kept`` edges.

    Returns ``(sigma_rad, floor, alt_mass, reasons)``, per edge: ``reasons`` is non-empty
    for a kept edge that the tempered profile makes ambiguous or whose sigma now exceeds
    ``config.max_eta_sigma_deg`` (dropped after the cycle check, with that reason).
    """
    floor = _floor(cand, profiles, kept, num_nodes, config)
    sep = math.radians(config.ambiguity_min_separation_deg)
    var, mass, alt, alt_d = edge_variances(profiles, floor.sigma_rad, sep)
    sigma = np.sqrt(var)
    reasons = []
    for e in range(cand.num_edges):
        r = ""
        if kept[e] and mass[e] > config.ambiguity_max_mass:
            r = _ambiguity_reason(mass[e], alt[e], alt_d[e], config)
        elif kept[e] and not np.degrees(sigma[e]) <= config.max_eta_sigma_deg:
            r = (
                f"eta sigma {np.degrees(sigma[e]):.3g} deg with the error floor "
                f"{np.degrees(floor.sigma_rad):.3g} deg > verify.max_eta_sigma_deg = "
                f"{config.max_eta_sigma_deg}"
            )
        reasons.append(r)
    return sigma, floor, mass, tuple(reasons)
