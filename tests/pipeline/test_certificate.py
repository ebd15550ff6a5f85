"""The K-class certificate (pipeline/so2/certificate.py; paper Sec. 5.2, Remark 5.1)."""

from __future__ import annotations

import numpy as np

from pipeline.config import SO2Config
from pipeline.geometry.angles import wrap
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.so2.certificate import certify_k_class
from pipeline.so2.estimate import estimate_yaws
from pipeline.so2.metrics import k_class_equal
from synth.graphs import make_measurements, ring, square_grid


def test_small_noise_is_guaranteed():
    rng = np.random.default_rng(1)
    graph, truth = make_measurements(square_grid(n=6), rng=rng, eps_bar=np.pi / 16)
    est, _ = estimate_yaws(graph, SO2Config(method="minimal-cycles", yaw_std="none"))
    sigma = np.full(graph.num_edges, truth.sigma_rad)
    cert = certify_k_class(graph, est.k, sigma, noise_sigmas=np.sqrt(3.0))
    assert cert.guaranteed, cert.reason
    assert cert.num_cycles == graph.num_edges - graph.num_cameras + 1
    # Four edges of bound pi/16 each: the margin is at least 2 pi - 2 (pi / 4).
    assert cert.min_margin_rad >= 2 * np.pi - np.pi / 2 - 1e-12


def test_cycle_whose_noise_sum_nears_pi_is_ambiguous_and_named():
    """A 10-ring whose noise sums to 0.95 pi, sigmas giving a bound of 1.1 pi: the closure is
    0.95 pi, 2 pi - 0.95 pi = 1.05 pi < 1.1 pi: its lift could be off by one."""
    n = 10
    topo = ring(n=n)
    theta = np.linspace(0.0, 3.0, n)
    eps = np.full(n, 0.95 * np.pi / n)
    s, t = topo.source.astype(np.int32), topo.target.astype(np.int32)
    ids = tuple(f"c{i}" for i in range(n))
    graph = MeasurementGraph(ids, s, t, wrap(theta[s] - theta[t] + eps), np.ones(n))
    est, _ = estimate_yaws(graph, SO2Config(method="minimal-cycles", yaw_std="none"))
    sigma = np.full(n, 1.1 * np.pi / n / 3.0)
    cert = certify_k_class(graph, est.k, sigma, noise_sigmas=3.0)
    assert not cert.guaranteed
    assert cert.num_ambiguous == 1
    assert cert.cycles[0].status == "ambiguous"
    assert set(cert.cycles[0].cameras) == set(ids)
    assert "c0" in cert.reason and "ambiguous" in cert.reason
    # The same data with bounds summing to 1.0 pi (>= 0.95 pi, < 1.05 pi) is certified.
    ok = certify_k_class(graph, est.k, np.full(n, np.pi / n / 3.0), noise_sigmas=3.0)
    assert ok.guaranteed, ok.reason


def test_outlier_edge_is_inconsistent():
    rng = np.random.default_rng(4)
    graph, _ = make_measurements(square_grid(n=4), rng=rng, eps_bar=0.01)
    eta = graph.eta_rad.copy()
    eta[5] = wrap(eta[5] + 2.0)
    bad = MeasurementGraph(graph.camera_ids, graph.source, graph.target, eta, graph.weight)
    est, _ = estimate_yaws(bad, SO2Config(method="minimal-cycles", yaw_std="none"))
    cert = certify_k_class(bad, est.k, np.full(bad.num_edges, 0.01), noise_sigmas=3.0)
    assert not cert.guaranteed and cert.num_inconsistent >= 1
    # Leaving the edge out certifies the rest.
    used = np.ones(bad.num_edges, dtype=bool)
    used[5] = False
    cert2 = certify_k_class(bad, est.k, np.full(bad.num_edges, 0.01), used=used)
    assert cert2.guaranteed, cert2.reason


def test_guaranteed_is_never_wrong_under_its_assumption():
    """pi/3 uniform noise with the exact bound (n sigma = eps_bar): whenever the certificate
    holds, the Minimal cycles K is in the true class. Measured: 40 draws on 5 x 5 grids,
    some certified and some not (asserted, so that both branches are exercised)."""
    n_cert = n_fail = 0
    for seed in range(40):
        rng = np.random.default_rng([12, seed])
        graph, truth = make_measurements(square_grid(n=5), rng=rng, eps_bar=np.pi / 3)
        est, info = estimate_yaws(graph, SO2Config(method="minimal-cycles", yaw_std="none"))
        sigma = np.full(graph.num_edges, truth.sigma_rad)
        cert = certify_k_class(graph, est.k, sigma, noise_sigmas=np.sqrt(3.0))
        if cert.guaranteed:
            n_cert += 1
            assert k_class_equal(graph, info.k_hat, truth.k_bar)
        else:
            n_fail += 1
    assert n_cert > 0 and n_fail > 0


def test_tree_needs_no_certificate():
    g = MeasurementGraph(tuple("abc"), np.array([0, 1]), np.array([1, 2]), np.zeros(2), np.ones(2))
    cert = certify_k_class(g, np.zeros(2, int), np.full(2, 0.1))
    assert cert.guaranteed and cert.num_cycles == 0
