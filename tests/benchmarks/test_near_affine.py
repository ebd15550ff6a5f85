"""Tests of benchmarks/near_affine.py: the summary (hand-worked) and one measured pair."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.near_affine import VARIANTS, measure_pairs, summarise
from benchmarks.two_view import orbit_pair


def test_summarise_hand_worked():
    rows = [
        {"set": "a", "variant": "exact", "err_deg": 1.0, "sigma_deg": 0.5},
        {"set": "a", "variant": "exact", "err_deg": -3.0, "sigma_deg": 0.5},
        {"set": "a", "variant": "stated", "err_deg": 2.0, "sigma_deg": 4.0},
    ]
    out = {(r["set"], r["variant"]): r for r in summarise(rows)}
    ex = out[("a", "exact")]
    assert ex["pairs"] == 2
    assert ex["mean_deg"] == pytest.approx(-1.0)
    assert ex["rms_deg"] == pytest.approx(math.sqrt(5.0))
    assert ex["median_abs_deg"] == pytest.approx(2.0)
    assert ex["z_rms"] == pytest.approx(math.sqrt((4.0 + 36.0) / 2))
    assert ex["z_gt5"] == 1  # |z| = 6
    assert out[("a", "stated")]["z_rms"] == pytest.approx(0.5)


def test_measure_pairs_one_orbit_pair(rng):
    p, K = orbit_pair(rng, gravity_sigma_rad=0.0, focal_error=-0.05)
    pair = dict(
        set="orbit", pair="v-u", pv=p.pts_v_px, pu=p.pts_u_px, Kv=K, Ku=K, Gv=p.G_v, Gu=p.G_u,
        eta_true=p.eta_true_rad, sigma=math.radians(0.3),
    )  # fmt: skip
    rows = {r["variant"]: r for r in measure_pairs([pair])}
    assert set(rows) == set(VARIANTS)
    assert math.isnan(rows["exact"]["kappa"])  # exact gravity: no tilt test
    assert rows["U4"]["kappa"] > 1.0  # near-affine: with the tilt test on, the given gravity
    # ... so U4 and exact agree to well within the stated sigma, which is larger.
    assert abs(rows["U4"]["err_deg"] - rows["exact"]["err_deg"]) < 0.1
    assert rows["U4"]["sigma_deg"] > 3 * rows["exact"]["sigma_deg"]
    # The yaw starts searched this pair (U6, 270 inliers), so U5's bound is not applied.
    assert rows["stated"]["err_deg"] == pytest.approx(rows["no-U5"]["err_deg"], abs=1e-6)
    assert rows["stated"]["sigma_deg"] == pytest.approx(rows["no-U5"]["sigma_deg"], rel=1e-9)
    # The focal lengths' share (U7, 2 % by default; they are 5 % off): the same eta, a
    # larger sigma, which covers the error where the prior's own does not.
    assert rows["stated"]["err_deg"] == pytest.approx(rows["no-U7"]["err_deg"], abs=1e-6)
    assert rows["stated"]["sigma_deg"] > 1.2 * rows["no-U7"]["sigma_deg"]
    z = {v: abs(rows[v]["err_deg"]) / rows[v]["sigma_deg"] for v in ("stated", "no-U7")}
    assert z["stated"] < 3.0 and z["stated"] < z["no-U7"], z
    assert np.isfinite(rows["prior-only"]["err_deg"])
