"""Tests of pipeline/distributed/simulator.py and the whole run under faults (run.py)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.distributed.run import simulate
from pipeline.distributed.simulator import Clock, Faults, run_dataflow
from pipeline.errors import ConfigError, DegenerateInputError
from pipeline.graph.measurement_graph import MeasurementGraph
from tests.pipeline.distributed import helpers


def _grid(rng, n=6, noise=0.1):
    from synth.graphs import make_measurements, square_grid

    return make_measurements(square_grid(n=n), rng=rng, eps_bar=noise, flip_fraction=0.3)[0]


def test_chain_dataflow_rounds_and_loss():
    # A chain 0 -> 1 -> ... -> 9: 9 rounds without loss; with loss p the delays are
    # geometric: mean transmissions per message 1 / (1 - p) (tolerance: 5 sigma over 9 x 400).
    src, dst = np.arange(9), np.arange(1, 10)
    ready0 = np.zeros(10, dtype=bool)
    ready0[0] = True
    run = run_dataflow(Clock(Faults()), 10, src, dst, ready0, lambda a: None)
    assert (run.counts.rounds, run.counts.messages) == (9, 9)
    np.testing.assert_array_equal(run.ready_round, np.arange(10))
    tx = []
    for seed in range(400):
        r = run_dataflow(Clock(Faults(loss=0.5, seed=seed)), 10, src, dst, ready0, lambda a: None)
        assert r.counts.delivered == 9 and r.counts.rounds >= 9
        tx.append(r.counts.messages)
    mean = np.mean(tx) / 9
    sd = np.sqrt(0.5 / 0.25) / np.sqrt(9 * 400)  # geometric: var = p / (1 - p)^2
    assert abs(mean - 2.0) < 5 * sd


@pytest.mark.parametrize("algorithm", ["tree", "minimal-cycles"])
def test_faults_give_the_same_answer(rng, algorithm):
    g = _grid(rng)
    base = simulate(g, algorithm=algorithm, tolerance_rad=1e-9)
    for faults in (
        Faults(loss=0.3, seed=1),
        Faults(activation=0.5, seed=2),
        Faults(stop_camera=8, stop_round=4, rejoin_round=30, seed=3),
    ):
        res = simulate(g, algorithm=algorithm, tolerance_rad=1e-9, faults=faults)
        assert res.complete, res.reasons
        # Issue 11: "still the centralised answer to 1e-9 rad" (the stop rule's own error).
        assert res.info["max_abs_diff_to_centralised_rad"] < 1e-9
        np.testing.assert_array_equal(res.yaw_rad, base.yaw_rad)
        np.testing.assert_array_equal(res.k_hat, base.k_hat)
        assert res.info["step_c"]["matches_fault_free_iterates"]
        assert res.rounds > base.rounds
        for name, st in res.stages.items():
            assert st.delivered == base.stages[name].delivered
            assert st.messages >= base.stages[name].messages


def test_same_seed_same_run_other_seed_other_run(rng):
    g = _grid(rng, n=4)
    a = simulate(g, algorithm="tree", faults=Faults(loss=0.3, seed=7))
    b = simulate(g, algorithm="tree", faults=Faults(loss=0.3, seed=7))
    c = simulate(g, algorithm="tree", faults=Faults(loss=0.3, seed=8))
    assert (a.rounds, a.messages) == (b.rounds, b.messages)
    assert (a.rounds, a.messages) != (c.rounds, c.messages)


def test_cycle_agent_that_never_hears_says_so(rng):
    # Camera 7 stops after the first estimate (depth 6 on a 4 x 4 grid) and never rejoins:
    # its measurements never reach their cycle agents, which never send K to the cycles that
    # wait for them.
    g = _grid(rng, n=4)
    res = simulate(g, algorithm="minimal-cycles", faults=Faults(stop_camera=7, stop_round=7))
    assert not res.complete
    text = " ".join(res.reasons)
    assert text.startswith("K: camera '7' stopped at round 7 and never rejoined")
    assert "measurement(s) never reached their cycle agent" in text
    assert "never heard K from h_" in text
    assert np.isnan(res.yaw_rad).all()


def test_tree_stage_a_stall_names_the_cut_off_cameras(rng):
    g, _ = helpers.path(rng, n=5)
    res = simulate(g, algorithm="tree", faults=Faults(stop_camera=2, stop_round=1))
    assert not res.complete
    assert (
        "3 camera(s) never received theta_FE from their father: 'c2', 'c3', 'c4'"
        in (res.reasons[0])
    )


def test_bad_input():
    g = MeasurementGraph(tuple("abcd"), np.array([0, 2]), np.array([1, 3]), np.zeros(2), np.ones(2))
    with pytest.raises(DegenerateInputError, match="2 connected components"):
        simulate(g)
    tri = MeasurementGraph(
        tuple("abc"), np.array([0, 1]), np.array([1, 2]), np.zeros(2), np.ones(2)
    )
    with pytest.raises(ConfigError, match="algorithm 'ring' is not one of"):
        simulate(tri, algorithm="ring")
    with pytest.raises(ConfigError, match="loss 1.5"):
        Faults(loss=1.5)
    with pytest.raises(ConfigError, match="step C method 'sor'"):
        simulate(tri, step_c="sor")
