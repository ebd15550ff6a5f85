"""``camnet bench outliers`` (benchmarks/outliers.py): the oracle floor, the recall columns."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from benchmarks import _common
from benchmarks.outliers import draw_problem, oracle_estimate, run_outliers, w_aligned
from pipeline.graph.arrays import connected_components
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.so2.robust import reconnect_edges


def test_oracle_is_exact_without_noise_and_ignores_the_outliers():
    # Noise-free 6 x 6 grid, 20 % outliers: the known mask and the truth as start give the
    # truth wherever the inliers connect the graph; a part joined only by outliers is placed
    # by one of them (any estimator would be), so compare on the inliers' largest component.
    rng = np.random.default_rng(3)
    graph, theta_bar, mask = draw_problem("grid", 6, 0.0, 0.2, rng)
    assert mask.sum() == round(0.2 * graph.num_edges)
    theta = oracle_estimate(graph, theta_bar, mask)
    idx = np.flatnonzero(~mask)
    inl = MeasurementGraph(
        graph.camera_ids,
        graph.source[idx],
        graph.target[idx],
        graph.eta_rad[idx],
        graph.weight[idx],
        anchor=graph.anchor,
    )
    _, labels = connected_components(inl)
    main = labels == labels[graph.anchor]
    np.testing.assert_allclose(wrap_diff(theta, theta_bar)[main], 0.0, atol=1e-9)
    # The reconnection adds outliers only where the inliers are cut.
    keep = reconnect_edges(graph, ~mask, np.arange(graph.num_edges))
    assert (keep & mask).sum() == len(np.unique(labels)) - 1


def wrap_diff(a, b):
    d = np.asarray(a) - np.asarray(b)
    return (d + math.pi) % (2 * math.pi) - math.pi


def test_run_outliers_rows_and_detectable_recall(tmp_path):
    res = run_outliers(
        out_dir=tmp_path,
        methods=["robust", "minimal-cycles", "oracle"],
        topologies=["grid"],
        size=5,
        noises=["pi8"],
        ps=[0.0, 0.2],
        trials=2,
    )
    rows = list(csv.DictReader(open(res["files"]["trials"])))
    assert len(rows) == 2 * 2 * 3 and all(r["status"] == "ok" for r in rows)
    # Same draw for every method: the detectable count follows from the draw alone.
    for p in ("0.0", "0.2"):
        for t in ("0", "1"):
            got = {r["outliers_detectable"] for r in rows if r["p"] == p and r["trial"] == t}
            assert len(got) == 1
    rng = _common.trial_rng(0, 1, int(round(math.pi / 8 * 1e6)), 200, 0)
    graph, theta_bar, mask = draw_problem("grid", 5, math.pi / 8, 0.2, rng)
    err = np.abs(wrap_diff(graph.eta_rad, theta_bar[graph.source] - theta_bar[graph.target]))
    want = int(np.sum(mask & (err > math.pi / 8)))
    row = next(r for r in rows if r["p"] == "0.2" and r["trial"] == "0" and r["method"] == "oracle")
    assert int(row["outliers_detectable"]) == want
    summ = {(r["p"], r["method"]): r for r in res["summary"]}
    rb = summ[(0.2, "robust")]
    assert rb["recall_detectable"] is not None and 0.0 <= rb["recall_detectable"] <= 1.0
    # Without outliers at pi/8 the K of Minimal cycles is the true class on these draws, so the
    # descent of V from the truth ends at the same least-squares minimum.
    assert summ[(0.0, "oracle")]["W_al_mean"] == pytest.approx(
        summ[(0.0, "minimal-cycles")]["W_al_mean"], rel=1e-6
    )
    w, wal = w_aligned(theta_bar, theta_bar)
    assert w == wal == 0.0
    # The certificate columns: the clean draws take the clean path and are guaranteed; with
    # 20 % outliers the robust estimate rejects edges, so it is at best conditional.
    assert summ[(0.0, "robust")]["cert_guaranteed"] == 2
    assert summ[(0.2, "robust")]["cert_guaranteed"] == 0
    assert "cert_guaranteed" not in summ[(0.0, "oracle")]
    statuses = {r["certificate"] for r in rows if r["method"] == "robust" and r["p"] == "0.2"}
    assert statuses <= {"conditional", "not_guaranteed"}
