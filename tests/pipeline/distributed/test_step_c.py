"""Tests of pipeline/distributed/step_c.py: relaxation against the centralised step C."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import SO2Config
from pipeline.distributed.simulator import Clock, Faults
from pipeline.distributed.step_c import (
    StepCProblem,
    iterate,
    run_synchronised,
    spectral_bounds,
)
from pipeline.graph.arrays import laplacian
from pipeline.graph.spread import tree_spread
from pipeline.graph.trees import bfs_tree
from pipeline.so2.step_c import LaplacianSolver, solve_step_c
from pipeline.so2.two_step import k_tree_algorithm


def _setup(rng, n=8):
    from synth.graphs import make_measurements, square_grid

    g, _ = make_measurements(square_grid(n=n), rng=rng, eps_bar=0.2, flip_fraction=0.4)
    tree = bfs_tree(g)
    x0 = tree_spread(g, tree, g.eta_rad)
    k = k_tree_algorithm(g, x0)
    x_ref, _, _ = solve_step_c(g, k, LaplacianSolver(g, SO2Config(solver="direct")))
    return g, StepCProblem.build(g, k), x0, x_ref - x_ref[g.anchor]


@pytest.mark.parametrize("method", ["jacobi", "chebyshev"])
def test_converges_to_the_centralised_solution(rng, method):
    g, prob, x0, x_ref = _setup(rng)
    bounds = spectral_bounds(prob, g) if method == "chebyshev" else None
    res = iterate(prob, x0, x_ref, method=method, tolerance_rad=1e-9, bounds=bounds)
    assert res.reached and np.max(np.abs(res.x - x_ref)) <= 1e-9
    assert res.to_tolerance[1e-6] < res.to_tolerance[1e-9] == res.iterations
    assert res.errors[0] > 1e-3  # the start is not the answer


def test_jacobi_rate_is_the_spectral_radius(rng):
    # Jacobi's error contracts like the largest |1 - lambda| of D^-1 L_red (exact here, dense).
    g, prob, x0, x_ref = _setup(rng, n=6)
    keep = np.arange(g.num_cameras) != g.anchor
    lap = laplacian(g).toarray()[np.ix_(keep, keep)]
    d = np.diag(lap)
    ev = np.linalg.eigvalsh(lap / np.sqrt(np.outer(d, d)))
    rho = max(1 - ev[0], ev[-1] - 1)
    res = iterate(prob, x0, x_ref, method="jacobi", tolerance_rad=1e-11)
    e = res.errors
    k = e.size - 1
    measured = (e[k] / e[k - 200]) ** (1 / 200)
    assert measured == pytest.approx(rho, rel=2e-3)


def test_chebyshev_is_much_faster_than_jacobi(rng):
    # Theory: rate 1 - 2 sqrt(lambda_min / lambda_max) against 1 - lambda_min; on a 10 x 10
    # grid that is ~30x fewer iterations (measured 322 against 9232 to 1e-9).
    g, prob, x0, x_ref = _setup(rng, n=10)
    jac = iterate(prob, x0, x_ref, method="jacobi", tolerance_rad=1e-9)
    che = iterate(
        prob, x0, x_ref, method="chebyshev", tolerance_rad=1e-9, bounds=spectral_bounds(prob, g)
    )
    assert 10 * che.iterations < jac.iterations


@pytest.mark.parametrize("method", ["jacobi", "chebyshev"])
def test_synchronised_run_counts_and_faults(rng, method):
    g, prob, x0, x_ref = _setup(rng, n=5)
    bounds = spectral_bounds(prob, g) if method == "chebyshev" else None
    res = iterate(prob, x0, x_ref, method=method, tolerance_rad=1e-7, bounds=bounds)
    k = res.iterations
    # Fault-free: one round and 2M messages per iteration; the same bits as iterate().
    run = run_synchronised(prob, x0, k, Clock(Faults()), method=method, bounds=bounds)
    assert run.reason is None
    assert (run.counts.rounds, run.counts.messages) == (k, k * prob.num_entries)
    np.testing.assert_array_equal(run.x, res.x)
    # Loss, sleeping cameras, a camera that stops and rejoins: same iterates, later.
    faults = Faults(loss=0.3, activation=0.7, stop_camera=7, stop_round=5, rejoin_round=60)
    slow = run_synchronised(prob, x0, k, Clock(faults), method=method, bounds=bounds)
    assert slow.reason is None
    np.testing.assert_array_equal(slow.x, res.x)
    assert slow.counts.rounds > k + 55 and slow.counts.delivered == k * prob.num_entries
    assert slow.counts.messages > slow.counts.delivered


def test_synchronised_run_says_why_it_stops(rng):
    g, prob, x0, x_ref = _setup(rng, n=4)
    faults = Faults(stop_camera=5, stop_round=3)
    run = run_synchronised(prob, x0, 50, Clock(faults, g.camera_ids), method="jacobi")
    assert run.reason is not None and "'5' stopped at round 3 and never rejoined" in run.reason
    assert not run.counts.complete


@pytest.mark.parametrize("method", ["jacobi", "chebyshev"])
def test_stop_rule(rng, method):
    from pipeline.distributed.step_c import StopRule

    g, prob, x0, x_ref = _setup(rng, n=6)
    bounds = spectral_bounds(prob, g) if method == "chebyshev" else None
    rule = StopRule(update_tol_rad=1e-12, window=10, diameter_bound=10)
    res = iterate(prob, x0, x_ref, method=method, bounds=bounds, stop=rule)
    plain = iterate(prob, x0, x_ref, method=method, bounds=bounds, tolerance_rad=1e-9)
    assert res.reached and res.first_done is not None
    k = res.stop_iteration
    # Done floods one hop per iteration: every camera stops within the diameter bound.
    assert k.min() == res.first_done and k.max() - k.min() <= rule.diameter_bound
    assert res.first_done >= rule.threshold
    # The rule is not the oracle, but with 1e-12 rad updates it stops within 1e-9 rad.
    assert res.error_at_stop_rad == pytest.approx(np.max(np.abs(res.x - x_ref)))
    assert res.error_at_stop_rad <= 1e-9
    # The oracle figures are the plain iteration's, whatever the stop.
    assert res.to_tolerance == plain.to_tolerance
    np.testing.assert_array_equal(res.errors[: plain.errors.size], plain.errors)
    # Fault-free replay: rounds = last stop + 1, each camera sends iterations 0..k_v.
    deg = np.diff(prob.ptr)
    run = run_synchronised(
        prob, x0, k, Clock(Faults()), method=method, bounds=bounds, send_last=True
    )
    assert (run.counts.rounds, run.counts.messages) == (k.max() + 1, int(((k + 1) * deg).sum()))
    assert run.counts.values == 2 * run.counts.messages
    np.testing.assert_array_equal(run.x, res.x)
    # With faults: the same values bit for bit, later.
    faults = Faults(loss=0.3, activation=0.7, stop_camera=7, stop_round=5, rejoin_round=60)
    slow = run_synchronised(
        prob, x0, k, Clock(faults), method=method, bounds=bounds, send_last=True
    )
    assert slow.reason is None
    np.testing.assert_array_equal(slow.x, res.x)
    assert slow.counts.rounds > run.counts.rounds + 55


def test_stalled_tells_a_floor_from_slow_convergence():
    from pipeline.distributed.step_c import STALL_MIN_WINDOW, stalled

    k = np.arange(4 * STALL_MIN_WINDOW + 1)
    slow = list(0.5 * 0.99999**k)  # Jacobi-slow but converging: 2 % per 2000 iterations
    assert not any(stalled(slow[: i + 1]) for i in range(0, k.size, 500))
    floor = list(np.maximum(0.5 * 0.99**k, 1e-9 * (1 + 1e-6 * np.sin(k))))  # jitters at 1e-9
    hits = [i for i in range(k.size) if stalled(floor[: i + 1])]
    assert hits and hits[0] == 2 * STALL_MIN_WINDOW  # the first check with a full window


@pytest.mark.parametrize("method", ["jacobi", "chebyshev"])
def test_iterate_stops_at_a_floor_above_the_tolerance(rng, method):
    # A reference 1e-7 rad off the fixed point at one camera: the error floors at 1e-7, so
    # 1e-9 is never met; the oracle run and the stop rule's continuation both give up long
    # before the cap and say so, with no count for 1e-9.
    from pipeline.distributed.step_c import StopRule

    g, prob, x0, x_ref = _setup(rng, n=6)
    bad = x_ref.copy()
    bad[5] += 1e-7
    bounds = spectral_bounds(prob, g) if method == "chebyshev" else None
    for stop in (None, StopRule(update_tol_rad=1e-12, window=10, diameter_bound=10)):
        res = iterate(
            prob, x0, bad, method=method, bounds=bounds, stop=stop, max_iterations=200_000
        )
        assert res.stalled and res.errors.size < 20_000
        assert res.to_tolerance[1e-9] is None and res.to_tolerance[1e-6] is not None
        assert res.errors[-1] == pytest.approx(1e-7, rel=1e-3)  # the offset itself
        assert res.reached == (stop is not None)  # the rule still stops every camera
    good = iterate(prob, x0, x_ref, method=method, bounds=bounds, tolerance_rad=1e-9)
    assert good.reached and not good.stalled


@pytest.mark.skipif(np.finfo(np.longdouble).eps > 1e-18, reason="np.longdouble is plain double")
def test_centralised_solution_is_the_lu_solve_refined(rng):
    # One independent refinement step (residual in long double summed here, dense solve)
    # leaves the refined solution where it is and moves the plain LU solution onto it: the
    # LU's error is what the refinement removed. Measured on this 1024-camera lattice: LU
    # correction ~1e-12 rad, the refined solution's step ~1e-15 rad (|theta| ~30 rad).
    from pipeline.distributed.step_c import centralised_solution
    from synth.graphs import make_measurements, triangular_lattice

    g, _ = make_measurements(triangular_lattice(n=32), rng=rng, eps_bar=0.05, flip_fraction=0.3)
    k = k_tree_algorithm(g, tree_spread(g, bfs_tree(g), g.eta_rad))
    sol = centralised_solution(g, k)
    x_lu, _, _ = solve_step_c(g, k, LaplacianSolver(g, SO2Config(solver="direct")))
    x_lu = x_lu - x_lu[g.anchor]
    lap = laplacian(g).toarray()
    wy = g.weight * (g.eta_rad + 2 * np.pi * k)
    n = g.num_cameras
    rhs = np.bincount(g.source, weights=wy, minlength=n) - np.bincount(
        g.target, weights=wy, minlength=n
    )
    keep = np.arange(n) != g.anchor
    red = lap[keep][:, keep]

    def step(x):
        res = rhs.astype(np.longdouble) - lap.astype(np.longdouble) @ x.astype(np.longdouble)
        dx = np.zeros(n)
        dx[keep] = np.linalg.solve(red, res[keep].astype(np.float64))
        return dx

    assert sol.x[g.anchor] == 0.0 and sol.refinements == 3
    assert sol.lu_correction_rad == np.max(np.abs(sol.x - x_lu)) > 2e-13
    assert np.max(np.abs(step(sol.x))) < 2e-14
    assert np.max(np.abs(x_lu + step(x_lu) - sol.x)) < 2e-14
    assert sol.residual < 1e-15 * np.max(np.abs(rhs))
