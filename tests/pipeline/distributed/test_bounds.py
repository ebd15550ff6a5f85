"""Tests of pipeline/distributed/bounds.py: Chebyshev's bounds by messages."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.distributed.bounds import local_bounds
from pipeline.distributed.simulator import Clock, Faults
from pipeline.distributed.step_c import StepCProblem, iterate
from pipeline.graph.arrays import laplacian
from pipeline.graph.trees import bfs_tree
from tests.pipeline.distributed.test_step_c import _setup
from tests.pipeline.graph_families import FAMILIES


def _exact_spectrum(g, prob):
    keep = np.arange(g.num_cameras) != g.anchor
    lap = laplacian(g).toarray()[np.ix_(keep, keep)]
    d = prob.d[keep]
    return np.linalg.eigvalsh(lap / np.sqrt(np.outer(d, d)))


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_bounds_contain_the_spectrum(rng, name):
    from synth.graphs import make_measurements

    g, _ = make_measurements(FAMILIES[name](rng), rng=rng, eps_bar=0.02)
    # Random positive weights: the bound must hold for weighted graphs too.
    g = type(g)(g.camera_ids, g.source, g.target, g.eta_rad, rng.uniform(0.2, 3.0, g.num_edges))
    prob = StepCProblem.build(g, np.zeros(g.num_edges, dtype=np.int64))
    tree = bfs_tree(g)
    lb = local_bounds(g, tree, prob.d, Clock(Faults()))
    ev = _exact_spectrum(g, prob)
    a, b = lb.bounds
    assert lb.reason is None
    assert 0 < a <= ev[0] and ev[-1] <= b == 2.0
    assert a > ev[0] / 1e4  # not vacuous (measured ratios 3-300 on these families)
    # Three passes over the tree: 3 (N - 1) messages, 3 x depth rounds without faults.
    n, h = g.num_cameras, int(tree.depth.max())
    assert (lb.counts.messages, lb.counts.rounds) == (3 * (n - 1), 3 * h)


def test_chebyshev_with_local_bounds_converges_and_costs_more(rng):
    g, prob, x0, x_ref = _setup(rng, n=8)
    lb = local_bounds(g, bfs_tree(g), prob.d, Clock(Faults(loss=0.3, seed=2)))
    assert lb.reason is None and lb.counts.messages > 3 * (g.num_cameras - 1)
    res = iterate(prob, x0, x_ref, method="chebyshev", tolerance_rad=1e-9, bounds=lb.bounds)
    ev = _exact_spectrum(g, prob)
    exact = iterate(prob, x0, x_ref, method="chebyshev", tolerance_rad=1e-9, bounds=(ev[0], ev[-1]))
    assert res.reached and np.max(np.abs(res.x - x_ref)) <= 1e-9
    # Theory: iterations ~ sqrt(b / a); a is below lambda_min, so more iterations.
    ratio = res.iterations / exact.iterations
    assert 1.2 < ratio < 1.5 * np.sqrt((2.0 / lb.bounds[0]) / (ev[-1] / ev[0]))
