"""Tests of pipeline/distributed/async_step_c.py: asynchronous randomised Gauss-Seidel."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.distributed.async_step_c import run_async
from pipeline.distributed.simulator import Clock, Faults
from pipeline.distributed.step_c import StopRule, iterate
from pipeline.graph.arrays import adjacency
from tests.pipeline.distributed.test_step_c import _setup


@pytest.mark.parametrize("faults", [Faults(), Faults(loss=0.3, activation=0.6, seed=5)])
def test_reaches_the_centralised_solution_oracle(rng, faults):
    g, prob, x0, x_ref = _setup(rng, n=6)
    run = run_async(prob, adjacency(g).eid, x0, x_ref, Clock(faults), max_rounds=200_000)
    assert run.reason is None and run.reached
    assert np.max(np.abs(run.x - x_ref)) <= 1e-9
    assert run.errors[0] > 1e-3  # the start is not the answer
    assert run.to_tolerance[1e-6] < run.to_tolerance[1e-9] == run.counts.rounds
    # Messages: every update goes to every neighbour (lost ones are not re-sent).
    assert run.counts.messages == run.messages[-1]
    if faults.loss:
        assert 0.6 < run.counts.delivered / run.counts.messages < 0.8  # 1 - loss, +-0.1


def test_reaches_the_centralised_solution_by_the_stop_rule_with_faults(rng):
    # Loss and random activation change the iterates (no synchroniser), not the limit: the
    # distributed rule with a 1e-13 rad update tolerance stops within 1e-9 rad of it.
    g, prob, x0, x_ref = _setup(rng, n=6)
    rule = StopRule(update_tol_rad=1e-13, window=10, diameter_bound=10)
    clean = run_async(prob, adjacency(g).eid, x0, x_ref, Clock(Faults()), stop=rule)
    faults = Faults(loss=0.25, activation=0.7, seed=11)
    noisy = run_async(prob, adjacency(g).eid, x0, x_ref, Clock(faults), stop=rule)
    for run in (clean, noisy):
        assert run.reason is None and run.reached
        assert np.max(np.abs(run.x - x_ref)) <= 1e-9
        assert run.first_done is not None and run.first_done <= run.counts.rounds
    assert not np.array_equal(clean.x, noisy.x)  # different iterates, same limit
    assert noisy.counts.rounds > clean.counts.rounds


def test_full_update_probability_without_faults_is_jacobi_rate(rng):
    # q = 1, no faults: every camera updates every round from its neighbours' last values,
    # i.e. Jacobi (after the first round, which uses the inferred theta_v - sigma y). Rounds to
    # 1e-9 within 2 of Jacobi's iterations; q = 0.5 takes about twice the rounds (in
    # expectation a round is Jacobi damped by q; measured 2.04-2.09x on 10 x 10 grids) for
    # about the same messages.
    g, prob, x0, x_ref = _setup(rng, n=6)
    jac = iterate(prob, x0, x_ref, method="jacobi", tolerance_rad=1e-9)
    eid = adjacency(g).eid
    full = run_async(prob, eid, x0, x_ref, Clock(Faults()), update_probability=1.0)
    half = run_async(prob, eid, x0, x_ref, Clock(Faults(seed=3)), update_probability=0.5)
    assert abs(full.to_tolerance[1e-9] - jac.to_tolerance[1e-9]) <= 2
    assert 1.7 < half.counts.rounds / full.counts.rounds < 2.5
    assert 0.8 < half.counts.messages / full.counts.messages < 1.25


def test_says_why_it_cannot_finish(rng):
    g, prob, x0, x_ref = _setup(rng, n=4)
    rule = StopRule(diameter_bound=6)
    faults = Faults(stop_camera=5, stop_round=3)
    run = run_async(prob, adjacency(g).eid, x0, x_ref, Clock(faults, g.camera_ids), stop=rule)
    assert run.reason is not None and "'5' stopped at round 3 and never rejoined" in run.reason
    assert not run.counts.complete and not run.reached
