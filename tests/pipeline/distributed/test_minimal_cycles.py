"""Tests of pipeline/distributed/minimal_cycles.py: Algorithm 2 by messages, exact counts."""

from __future__ import annotations

import numpy as np

from pipeline.distributed.minimal_cycles import dependency_levels, minimal_cycles_k
from pipeline.distributed.run import simulate
from pipeline.distributed.simulator import Clock, Faults
from pipeline.graph.cycles import minimal_cycles
from pipeline.graph.trees import bfs_tree
from pipeline.so2.two_step import k_from_cycles
from tests.pipeline.distributed import helpers


def test_triangle_counts(rng):
    # One cycle of 3 edges: 3 measurements to its agent (round 1; cameras 0, 1, 2 are the
    # sources of (0,1), (1,2), (2,0)), then K to both ends of its new edge (round 2).
    g, _ = helpers.triangle(rng)
    res = simulate(g, algorithm="minimal-cycles")
    st = res.stages["k"]
    assert (st.messages, st.rounds, st.active_agents, st.max_per_agent) == (5, 2, 4, 2)
    assert res.info["dependency_chain_length"] == 1


def test_grid_2x2_counts(rng):
    g, _ = helpers.grid_2x2(rng)
    res = simulate(g, algorithm="minimal-cycles")
    assert (res.stages["k"].messages, res.stages["k"].rounds) == (6, 2)


def test_path_has_no_cycle_agent(rng):
    g, _ = helpers.path(rng, n=5)
    res = simulate(g, algorithm="minimal-cycles")
    assert (res.stages["k"].messages, res.stages["k"].rounds) == (0, 0)
    assert res.info["cycle_agents"] == 0


def test_two_triangles_wait_for_the_earlier_cycle(rng):
    # Basis (pipeline.graph.cycles doctest): h_1 = {0, 1, 2} with new edge 2 = (1, 2), h_2 = {2, 3, 4}
    # with new edge 4; h_2 must hear K_2 from h_1 (Algorithm 2, line 6). Messages: 3 + 3
    # measurements, 1 cycle-to-cycle, 2 + 2 to cameras = 11; rounds: measurements (1), h_1's
    # K (2), h_2's K (3): chain of 2 cycles.
    g, _ = helpers.two_triangles(rng)
    res = simulate(g, algorithm="minimal-cycles")
    st = res.stages["k"]
    assert (st.messages, st.rounds) == (11, 3)
    assert res.info["dependency_chain_length"] == 2
    assert res.info["cycle_to_cycle_messages"] == 1
    assert res.info["measurement_messages"] == 6


def test_k_equals_centralised_and_chain_sets_rounds(rng):
    from synth.graphs import make_measurements, square_grid

    g, _ = make_measurements(square_grid(n=9), rng=rng, eps_bar=0.3, flip_fraction=0.5)
    tree = bfs_tree(g)
    basis = minimal_cycles(g, tree)
    levels = dependency_levels(basis, g.num_edges)
    kst = minimal_cycles_k(g, basis, Clock(Faults()))
    np.testing.assert_array_equal(kst.k_hat, k_from_cycles(g, basis))
    # Fault-free: one round for the measurements and one per level of the chain.
    assert kst.run.counts.rounds == levels.max() + 2
    # Each cycle agent becomes ready at the end of round 1 + its level.
    np.testing.assert_array_equal(kst.run.ready_round[g.num_cameras :], levels + 1)
    # With loss and sleeping agents: same K, more transmissions, same deliveries.
    lossy = minimal_cycles_k(g, basis, Clock(Faults(loss=0.5, activation=0.5, seed=2)))
    np.testing.assert_array_equal(lossy.k_hat, kst.k_hat)
    assert lossy.run.counts.delivered == kst.run.counts.delivered
    assert lossy.run.counts.messages > kst.run.counts.messages
    assert lossy.run.counts.rounds > kst.run.counts.rounds
