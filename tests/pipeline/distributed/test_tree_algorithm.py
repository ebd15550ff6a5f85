"""Tests of pipeline/distributed/tree_algorithm.py: Algorithm 1 by messages, exact counts."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.distributed.run import simulate
from pipeline.distributed.simulator import Clock, Faults
from pipeline.distributed.tree_algorithm import first_estimate, tree_k
from pipeline.graph.spread import tree_spread
from pipeline.graph.trees import bfs_tree
from pipeline.so2.two_step import k_tree_algorithm
from tests.pipeline.distributed import helpers


def _counts(res, stage):
    st = res.stages[stage]
    return st.messages, st.rounds, st.active_agents, st.max_per_agent


def test_path_counts(rng):
    # Path 0-1-2-3 anchored at 0: one message per child, one round per hop; no cycle, no K
    # message; step C has nothing to do (on a tree theta_FE is the least-squares solution).
    g, theta = helpers.path(rng, n=4)
    res = simulate(g, algorithm="tree", stop="oracle")
    assert _counts(res, "first_estimate") == (3, 3, 3, 1)
    assert _counts(res, "k") == (0, 0, 0, 0)
    assert res.stages["step_c"].messages == 0 and res.stages["step_c"].rounds == 0
    assert res.complete
    np.testing.assert_allclose(np.cos(res.yaw_rad - theta), 1.0, atol=1e-12)
    # The distributed rule has to find that out: every update is 0, so every streak counter
    # is k after iteration k and all cameras declare done at window + diameter bound
    # (10 + 2 * depth 3 = 16); they send iterations 0..16: 17 rounds of 2M = 6 messages.
    ruled = simulate(g, algorithm="tree")
    assert (ruled.stages["step_c"].rounds, ruled.stages["step_c"].messages) == (17, 102)
    assert ruled.stages["step_c"].values == 204  # value and counter in each message
    np.testing.assert_array_equal(ruled.yaw_rad, res.yaw_rad)


def test_triangle_counts(rng):
    # BFS tree from 0: edges (0,1), (2,0); the non-tree edge (1,2) is an agent. Step A: the
    # root sends 2 messages in 1 round. Step B: cameras 1 and 2 send theta_FE to it (2), it
    # sends K back to both (2): 4 messages, 2 rounds, 3 active agents, the edge sends 2.
    g, _ = helpers.triangle(rng)
    res = simulate(g, algorithm="tree")
    assert _counts(res, "first_estimate") == (2, 1, 1, 2)
    assert _counts(res, "k") == (4, 2, 3, 2)
    assert res.stages["k"].mean_per_agent == pytest.approx(4 / 3)
    # Step C: 6 messages (2M) per iteration, one round per iteration.
    sc = res.stages["step_c"]
    assert sc.messages == 6 * sc.rounds


def test_grid_2x2_counts(rng):
    # BFS from 0 reaches 1, 2 in round 1 and 3 in round 2: 3 messages, 2 rounds. One
    # non-tree edge: 4 K messages in 2 rounds.
    g, _ = helpers.grid_2x2(rng)
    res = simulate(g, algorithm="tree")
    assert _counts(res, "first_estimate")[:2] == (3, 2)
    assert _counts(res, "k")[:2] == (4, 2)
    assert res.info["tree_depth"] == 2


def test_stages_equal_centralised_bitwise(rng):
    # The messages carry exactly what the centralised code computes: theta_FE and K equal.
    from synth.graphs import make_measurements, random_geometric

    g, _ = make_measurements(
        random_geometric(n=150, rng=rng), rng=rng, eps_bar=0.3, flip_fraction=0.5
    )
    tree = bfs_tree(g)
    for faults in (Faults(), Faults(loss=0.4, activation=0.6, seed=5)):
        clock = Clock(faults)
        theta_fe, run = first_estimate(g, tree, clock)
        assert run.reason is None
        np.testing.assert_array_equal(theta_fe, tree_spread(g, tree, g.eta_rad))
        kst = tree_k(g, tree, theta_fe, clock)
        assert kst.copies_agree
        np.testing.assert_array_equal(kst.k_hat, k_tree_algorithm(g, theta_fe))
