"""The simulated yaws equal ``camnet estimate``'s (pipeline.so2) on every graph family."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import SO2Config
from pipeline.distributed.run import simulate
from pipeline.distributed.simulator import Faults
from pipeline.geometry.angles import wrap
from pipeline.so2.estimate import estimate_yaws
from tests.pipeline.graph_families import FAMILIES


def _graph(name, rng):
    from synth.graphs import make_measurements

    # Small noise: both bases get the K class right (|r eps| < pi on every cycle).
    return make_measurements(FAMILIES[name](rng), rng=rng, eps_bar=0.02, flip_fraction=0.3)


@pytest.mark.parametrize("name", sorted(FAMILIES))
@pytest.mark.parametrize("algorithm", ["tree", "minimal-cycles"])
def test_equals_centralised_estimate(rng, name, algorithm):
    g, truth = _graph(name, rng)
    est, info = estimate_yaws(g, SO2Config(method=algorithm))
    res = simulate(g, algorithm=algorithm, tolerance_rad=1e-9)
    assert res.complete, res.reasons
    np.testing.assert_array_equal(res.k_hat, info.k_hat)
    assert np.max(np.abs(wrap(res.yaw_rad - est.yaw_rad))) < 1e-6
    # And both are near the truth (the K class is right): not a comparison of two wrongs.
    assert np.max(np.abs(wrap(res.yaw_rad - truth.theta_rad))) < 0.2


@pytest.mark.parametrize("name", ["grid", "triangular", "hexagonal", "ring"])
@pytest.mark.parametrize("algorithm", ["tree", "minimal-cycles"])
def test_equals_centralised_estimate_with_loss(rng, name, algorithm):
    g, _ = _graph(name, rng)
    est, info = estimate_yaws(g, SO2Config(method=algorithm))
    res = simulate(g, algorithm=algorithm, tolerance_rad=1e-8, faults=Faults(loss=0.25, seed=4))
    assert res.complete, res.reasons
    np.testing.assert_array_equal(res.k_hat, info.k_hat)
    assert np.max(np.abs(wrap(res.yaw_rad - est.yaw_rad))) < 1e-6
    assert sum(st.lost for st in res.stages.values()) > 0


def test_comb_tree_same_tree_as_estimate(rng):
    from synth.graphs import make_measurements, square_grid

    g, _ = make_measurements(square_grid(n=7), rng=rng, eps_bar=0.02)
    est, info = estimate_yaws(g, SO2Config(method="tree", tree="comb"))
    res = simulate(g, algorithm="tree", tree="comb")
    np.testing.assert_array_equal(res.k_hat, info.k_hat)
    assert np.max(np.abs(wrap(res.yaw_rad - est.yaw_rad))) < 1e-6
    assert res.info["tree_depth"] == 12  # comb of a 7 x 7 grid: spine 6 + tooth 6
