"""Tests of pipeline/verify/error_floor.py: honest eta sigmas (issue 9, item 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.config import VerifyConfig
from pipeline.verify.edges import CandidateEdges
from pipeline.verify.error_floor import (
    EdgeProfiles,
    edge_variances,
    estimate_error_floor,
    honest_candidates,
)


def _strip(n):
    """A strip of triangles: edges (i, i+1) and (i, i+2), n nodes."""
    s = np.r_[np.arange(n - 1), np.arange(n - 2)]
    t = np.r_[np.arange(1, n), np.arange(2, n)]
    return s, t


def _no_profiles(sigma):
    m = len(sigma)
    return EdgeProfiles(np.asarray(sigma, float), np.full(m, np.nan), (None,) * m)


def test_floor_recovers_an_injected_floor():
    # Edges err by N(0, 0.1 deg) on top of N(0, s_e) while their sigmas say s_e (0.001 to
    # 0.02 deg). Over 20 seeds the estimate's mean is 0.1 deg within 10 %, each within
    # 0.07-0.15 deg (measured: mean 0.106, range 0.081-0.134 deg; the median of 58 cycles).
    floors = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        s, t = _strip(60)
        sig = np.radians(rng.uniform(0.001, 0.02, s.size))
        theta = rng.uniform(-np.pi, np.pi, 60)
        eta = theta[s] - theta[t] + rng.normal(0, sig) + rng.normal(0, math.radians(0.1), s.size)
        eta = (eta + np.pi) % (2 * np.pi) - np.pi
        f = estimate_error_floor(
            60,
            s,
            t,
            eta,
            _no_profiles(sig),
            np.ones(s.size, bool),
            max_cycle_length=3,
            min_cycles=3,
            default_rad=0.0,
            min_separation_rad=math.radians(1.0),
        )
        assert f.source == "cycles" and f.num_cycles == 58
        assert f.median_z2_before > 10  # the two-view sigmas alone were far off
        floors.append(math.degrees(f.sigma_rad))
    assert np.mean(floors) == pytest.approx(0.1, rel=0.10)
    assert 0.07 < min(floors) and max(floors) < 0.15


def test_no_floor_when_the_sigmas_are_honest():
    # Errors drawn with the stated sigmas: the floor inflates them little. Measured over 20
    # seeds: no floor in 13, the median inflation sqrt(s^2 + f^2) / s at most 1.28, mean
    # 1.055 (the median of 58 cycles' z^2 scatters around 0.45).
    ratios = []
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        s, t = _strip(60)
        sig = np.radians(rng.uniform(0.05, 0.2, s.size))
        eta = rng.normal(0, sig)
        f = estimate_error_floor(
            60,
            s,
            t,
            eta,
            _no_profiles(sig),
            np.ones(s.size, bool),
            max_cycle_length=3,
            min_cycles=3,
            default_rad=0.0,
            min_separation_rad=math.radians(1.0),
        )
        ratios.append(np.median(np.sqrt(sig**2 + f.sigma_rad**2) / sig))
    assert max(ratios) < 1.35 and np.mean(ratios) < 1.1
    assert sum(r == 1.0 for r in ratios) >= 8


def test_too_few_cycles_take_the_default():
    s, t = np.array([0, 1]), np.array([1, 2])  # a path: no cycle
    f = estimate_error_floor(
        3,
        s,
        t,
        np.zeros(2),
        _no_profiles([1e-3, 1e-3]),
        np.ones(2, bool),
        max_cycle_length=6,
        min_cycles=3,
        default_rad=0.01,
        min_separation_rad=0.02,
    )
    assert (f.sigma_rad, f.num_cycles, f.source) == (0.01, 0, "default")


def test_edge_variances_without_profile_add_the_floor_in_quadrature():
    var, mass, alt, _ = edge_variances(_no_profiles([3e-4, 1e-3]), 4e-4, 0.02)
    assert var.tolist() == pytest.approx([5e-4**2, 1e-3**2 + 4e-4**2], rel=1e-12)
    assert mass.tolist() == [0.0, 0.0] and np.isnan(alt).all()


def test_floor_tempers_a_second_basin():
    # A second basin 8 deg away 20 sigma_px^2 above the estimate: negligible for a pair whose
    # sigma is its own (mass e^-10 times the width ratio), but once a floor of 10 times the
    # two-view sigma says the matches are worth 1 % of independent ones (tau = 1 / 101) it
    # holds a share of the probability (exp(-20 / 202) ~ 0.9 at the peak; its Laplace
    # width grows by the same factor 10).
    step = math.radians(0.5)
    off = np.arange(-20, 21) * step
    s = 1.7e-4
    d = np.minimum((off / s) ** 2, 20.0 + ((off - 16 * step) / s) ** 2)
    prof = EdgeProfiles(np.array([s]), np.array([step]), (d,))
    _, m0, _, _ = edge_variances(prof, 0.0, math.radians(1.0))
    _, m1, alt, _ = edge_variances(prof, 10 * s, math.radians(1.0))
    assert m0[0] == pytest.approx(math.exp(-10.0), rel=1e-6)
    assert m1[0] == pytest.approx(math.exp(-20.0 / 202.0), rel=1e-4)
    assert math.degrees(alt[0]) == pytest.approx(8.0)


def test_ambiguous_pair_is_dropped_with_its_reason():
    # Triangle 0-1-2; edge 0 has a second basin 4 deg away as good as its estimate.
    step = math.radians(0.5)
    off = np.arange(-20, 21) * step
    d_amb = np.minimum((off / 1e-3) ** 2, ((off - 8 * step) / 1e-3) ** 2)
    d_ok = (off / 1e-3) ** 2
    m = 3
    cand = CandidateEdges(
        np.array([0, 1, 0]),
        np.array([1, 2, 2]),
        np.array([-0.1, -0.1, -0.2]),
        np.full(m, 1e-3),
        np.full(m, 100),
        np.ones(m),
        np.zeros(m),
        np.ones(m),
        np.zeros(m),
        ("",) * m,
    )
    recs = [
        {"yaw_profile_step_rad": step, "yaw_profile_dchi2": d.tolist()} for d in (d_amb, d_ok, d_ok)
    ]
    honest, _ = honest_candidates(cand, recs, VerifyConfig())
    assert honest.failure[0].startswith("ambiguous: a yaw +4.00 deg away")
    assert honest.failure[1:] == ("", "")
    assert honest.eta_sigma_rad[1] == pytest.approx(1e-3, rel=1e-6)
