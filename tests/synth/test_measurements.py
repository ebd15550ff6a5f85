"""Synthetic measurement graphs: topologies and the Sec. 8 measurement model (eq. 1, 2, 11)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from synth.graphs import (
    TOPOLOGIES,
    complete_graph,
    grid3d,
    grid_with_holes,
    hexagonal_lattice,
    make_measurements,
    random_geometric,
    ring,
    square_grid,
    topology,
    triangular_lattice,
)


def _connected(topo):
    n = topo.num_nodes
    mat = coo_matrix((np.ones(topo.num_edges), (topo.source, topo.target)), shape=(n, n))
    return connected_components(mat, directed=False)[0] == 1


def _degrees(topo):
    return np.bincount(np.concatenate([topo.source, topo.target]), minlength=topo.num_nodes)


def test_square_grid_is_row_major():
    topo = square_grid(n=3, cols=4)
    assert topo.num_nodes == 12 and topo.num_edges == 3 * 3 + 2 * 4 and topo.shape == (3, 4)
    pairs = set(zip(topo.source.tolist(), topo.target.tolist(), strict=True))
    assert (0, 1) in pairs and (0, 4) in pairs and (3, 7) in pairs and (3, 4) not in pairs
    assert (topo.positions[5] == [1.0, -1.0]).all()  # node 5 = row 1, col 1


@pytest.mark.parametrize(
    ("make", "n", "m"),
    [
        (lambda rng: grid_with_holes(n=10), 100 - 2 * 2 - 2 * 2, None),  # holes 2x2, 2x2
        (lambda rng: triangular_lattice(n=5), 25, 2 * 5 * 4 + 16),
        (lambda rng: hexagonal_lattice(rows=4, cols=6), 24, 4 * 5 + 9),
        (lambda rng: grid3d(n=3), 27, 3 * 3 * 2 * 3),
        (lambda rng: complete_graph(n=6), 6, 15),
        (lambda rng: ring(n=7), 7, 7),
        (lambda rng: random_geometric(n=500, rng=rng), 500, None),
    ],
)
def test_topologies_are_connected_with_expected_sizes(rng, make, n, m):
    topo = make(rng)
    assert topo.num_nodes == n
    if m is not None:
        assert topo.num_edges == m
    assert _connected(topo)
    assert not np.any(topo.source == topo.target)
    keys = np.minimum(topo.source, topo.target) * n + np.maximum(topo.source, topo.target)
    assert np.unique(keys).size == keys.size  # simple graphs


def test_hexagonal_degrees_and_rgg_mean_degree(rng):
    hexa = hexagonal_lattice(rows=8, cols=10)
    assert _degrees(hexa).max() == 3
    rgg = random_geometric(n=4000, rng=rng)
    mean_deg = 2 * rgg.num_edges / rgg.num_nodes
    assert 5.0 < mean_deg < 6.5  # 6 minus the border deficit


def test_grid_with_holes_rejects_border_holes():
    with pytest.raises(ValueError, match="touches the border"):
        grid_with_holes(n=10, holes=((0.0, 0.2, 0.3, 0.5),))


def test_measurement_model_uniform(rng):
    topo = square_grid(n=6)
    graph, truth = make_measurements(topo, rng=rng, eps_bar=np.pi / 8, anchor=4)
    assert truth.theta_rad[4] == 0.0 and graph.anchor == 4
    assert (np.abs(truth.eps_rad) <= np.pi / 8).all()
    assert truth.sigma_rad == pytest.approx(np.pi / 8 / np.sqrt(3))
    x = truth.theta_rad[graph.source] - truth.theta_rad[graph.target] + truth.eps_rad
    # eq. (2) and eq. (11): eta = wrap(A theta + eps) = A theta + eps - 2 pi K_bar.
    assert np.allclose(graph.eta_rad, x - 2 * np.pi * truth.k_bar, atol=1e-12)
    assert (graph.eta_rad >= -np.pi).all() and (graph.eta_rad < np.pi).all()
    assert (truth.k_bar != 0).any()
    assert (graph.weight == 1.0).all()
    assert graph.camera_ids[:3] == ("0", "1", "2")


def test_measurement_model_gaussian_and_weights(rng):
    topo = random_geometric(n=2000, rng=rng)
    sig = rng.uniform(0.01, 0.05, topo.num_edges)
    graph, truth = make_measurements(topo, rng=rng, sigma_rad=sig, weights="inverse_variance")
    assert graph.weight == pytest.approx(1 / sig**2)
    z = truth.eps_rad / sig
    assert abs(z.mean()) < 0.1 and 0.95 < z.std() < 1.05


def test_flipped_orientations(rng):
    topo = square_grid(n=10)
    graph, truth = make_measurements(topo, rng=rng, eps_bar=0.0, flip_fraction=0.5)
    flipped = graph.source != topo.source
    assert 0.35 < flipped.mean() < 0.65
    assert (graph.source[flipped] == topo.target[flipped]).all()
    x = truth.theta_rad[graph.source] - truth.theta_rad[graph.target]
    assert np.allclose(np.exp(1j * graph.eta_rad), np.exp(1j * x))


def test_determinism_and_bad_arguments():
    a = make_measurements(ring(n=9), rng=np.random.default_rng(5), eps_bar=0.3)
    b = make_measurements(ring(n=9), rng=np.random.default_rng(5), eps_bar=0.3)
    assert np.array_equal(a[0].eta_rad, b[0].eta_rad)
    with pytest.raises(ValueError, match="give exactly one of eps_bar"):
        make_measurements(ring(n=4), rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="give exactly one of eps_bar"):
        make_measurements(ring(n=4), rng=np.random.default_rng(0), eps_bar=0.1, sigma_rad=0.1)
    with pytest.raises(ValueError, match="weights must be 'unit' or 'inverse_variance'"):
        make_measurements(ring(n=4), rng=np.random.default_rng(0), eps_bar=0.1, weights="x")
    with pytest.raises(ValueError, match="unknown topology 'tree'"):
        topology("tree", size=3)
    assert all(topology(k, size=4, rng=np.random.default_rng(0)).num_nodes > 0 for k in TOPOLOGIES)
