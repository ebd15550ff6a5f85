"""Array view-graph operations: incidence sign convention, Laplacian, adjacency, components,
subgraphs, BFS, input checks, networkx view."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.graph.arrays import (
    adjacency,
    bfs_order,
    check_graph,
    connected_components,
    incidence_matrix,
    laplacian,
    subgraph,
    to_networkx,
)
from pipeline.graph.measurement_graph import MeasurementGraph
from synth.graphs import make_measurements, random_geometric


def _g(s, t, n=None, eta=None, w=None, anchor=0):
    s = np.asarray(s, dtype=np.int32)
    t = np.asarray(t, dtype=np.int32)
    n = int(max(s.max(), t.max()) + 1) if n is None else n
    m = s.size
    eta = np.zeros(m) if eta is None else np.asarray(eta, dtype=float)
    w = np.ones(m) if w is None else np.asarray(w, dtype=float)
    return MeasurementGraph(tuple(f"c{i}" for i in range(n)), s, t, eta, w, anchor)


def test_incidence_sign_convention():
    # CONVENTIONS.md: A[e, s] = +1, A[e, t] = -1, so (A theta)_e = theta_s - theta_t.
    g = _g([0, 2, 1], [1, 1, 3])
    A = incidence_matrix(g).toarray()
    assert A.tolist() == [[1, -1, 0, 0], [0, -1, 1, 0], [0, 1, 0, -1]]
    theta = np.array([0.1, 0.7, -0.4, 2.0])
    assert (A @ theta).tolist() == pytest.approx([0.1 - 0.7, -0.4 - 0.7, 0.7 - 2.0])
    assert not np.any(A.sum(axis=1))


def test_laplacian_is_at_w_a_with_parallel_edges():
    g = _g([0, 1, 1, 2], [1, 0, 2, 0], w=[1.0, 2.0, 0.5, 4.0])
    A = incidence_matrix(g).toarray()
    L = laplacian(g).toarray()
    assert np.allclose(L, A.T @ np.diag(g.weight) @ A)
    assert L[0, 1] == -3.0 and L[0, 0] == 7.0


def test_adjacency_lists_each_edge_at_both_ends():
    g = _g([0, 2, 1, 0], [1, 1, 3, 2])
    adj = adjacency(g)
    assert adj.ptr.tolist() == [0, 2, 5, 7, 8]  # degrees 2, 3, 2, 1
    nbrs = {
        v: sorted(
            zip(
                adj.nbr[adj.ptr[v] : adj.ptr[v + 1]].tolist(),
                adj.eid[adj.ptr[v] : adj.ptr[v + 1]].tolist(),
                strict=True,
            )
        )
        for v in range(4)
    }
    assert nbrs == {
        0: [(1, 0), (2, 3)],
        1: [(0, 0), (2, 1), (3, 2)],
        2: [(0, 3), (1, 1)],
        3: [(1, 2)],
    }


def test_connected_components_numbered_by_first_camera():
    g = _g([4, 1, 5], [2, 3, 6], n=8)
    count, labels = connected_components(g)
    assert count == 5
    assert labels.tolist() == [0, 1, 2, 1, 2, 3, 3, 4]
    empty = MeasurementGraph(
        (), np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0), np.zeros(0)
    )
    assert connected_components(empty)[0] == 0


def test_connected_components_agree_with_networkx(rng):
    topo = random_geometric(n=400, rng=rng, mean_degree=1.5)  # many pieces before the fix-up
    g, _ = make_measurements(topo, rng=rng, eps_bar=0.1)
    keep = rng.random(g.num_edges) < 0.5
    sub = _g(g.source[keep], g.target[keep], n=g.num_cameras)
    count, labels = connected_components(sub)
    ref = nx.Graph()
    ref.add_nodes_from(range(sub.num_cameras))
    ref.add_edges_from(zip(sub.source.tolist(), sub.target.tolist(), strict=True))
    comps = list(nx.connected_components(ref))
    assert count == len(comps)
    for comp in comps:
        assert len({labels[v] for v in comp}) == 1


def test_subgraph_maps():
    g = _g([0, 1, 2, 3], [1, 2, 3, 4], eta=[0.1, 0.2, 0.3, 0.4], w=[1, 2, 3, 4])
    sub, nmap, emap = subgraph(g, np.array([3, 2, 4]), anchor=2)
    assert sub.camera_ids == ("c3", "c2", "c4")
    assert nmap.tolist() == [3, 2, 4] and emap.tolist() == [2, 3]
    assert sub.source.tolist() == [1, 0] and sub.target.tolist() == [0, 2]
    assert sub.eta_rad.tolist() == [0.3, 0.4] and sub.weight.tolist() == [3.0, 4.0]
    assert sub.anchor == 1
    with pytest.raises(InputError, match="anchor 0 is not among the subgraph's nodes"):
        subgraph(g, np.array([3, 4]), anchor=0)


def test_bfs_order_depths_match_networkx(rng):
    g, _ = make_measurements(random_geometric(n=300, rng=rng), rng=rng, eps_bar=0.1)
    order, parent, parent_edge, depth = bfs_order(adjacency(g), 7)
    ref = nx.single_source_shortest_path_length(to_networkx(g), "7")  # synth ids "0", "1"..
    assert {str(v): int(depth[v]) for v in range(g.num_cameras)} == ref
    assert order[0] == 7 and parent[7] == -1 and parent_edge[7] == -1
    pos = np.empty(g.num_cameras, int)
    pos[order] = np.arange(order.size)
    others = order[1:]
    assert (pos[parent[others]] < pos[others]).all()  # parents first
    e = parent_edge[others]
    ends = np.stack([g.source[e], g.target[e]], 1)
    assert ((ends == others[:, None]).any(1) & (ends == parent[others][:, None]).any(1)).all()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(target=np.array([1], np.int32)), r"graph.target must have shape \(2,\)"),
        (dict(source=np.array([0, 5], np.int32)), r"edge 1: source index 5 is outside \[0, 3\)"),
        (dict(target=np.array([1, -1], np.int32)), r"edge 1: target index -1 is outside"),
        (dict(source=np.array([0.0, 1.0])), "graph.source must hold integer node indices"),
        (dict(target=np.array([1, 1], np.int32)), r"edge 1 is a self-loop on camera 'c1'"),
        (dict(eta_rad=np.array([0.1, np.nan])), "edge 1: eta_rad is nan, expected a finite"),
        (dict(eta_rad=np.array([np.inf, 0.1])), "edge 0: eta_rad is inf"),
        (
            dict(eta_rad=np.array([45.0, 0.1])),
            r"edge 0: eta_rad = 45.0 is outside \[-pi, pi\] "
            r"\(degrees given as radians\?\)",
        ),
        (dict(weight=np.array([1.0, 0.0])), r"edge 1: weight 0.0 must be finite and > 0"),
        (dict(weight=np.array([-2.0, 1.0])), r"edge 0: weight -2.0 must be finite and > 0"),
        (dict(anchor=3), r"anchor index 3 is outside \[0, 3\)"),
    ],
)
def test_check_graph_messages(change, message):
    base = dict(
        camera_ids=("c0", "c1", "c2"),
        source=np.array([0, 1], np.int32),
        target=np.array([1, 2], np.int32),
        eta_rad=np.array([0.1, -0.2]),
        weight=np.ones(2),
        anchor=0,
    )
    check_graph(MeasurementGraph(**base))
    base.update(change)
    with pytest.raises(InputError, match=message):
        check_graph(MeasurementGraph(**base))


def test_check_graph_accepts_plus_minus_pi():
    check_graph(_g([0, 1], [1, 2], eta=[np.pi, -np.pi]))


def test_to_networkx_view():
    g = _g([0, 1, 1], [1, 0, 2], eta=[0.5, -0.4, 0.2], w=[1.0, 2.0, 3.0])
    nxg = to_networkx(g)
    assert nxg.number_of_nodes() == 3 and nxg.number_of_edges() == 3
    assert nxg.edges["c1", "c0", 1] == {
        "source": "c1",
        "target": "c0",
        "eta_rad": -0.4,
        "weight": 2.0,
    }
    assert nx.is_connected(nxg)


def test_connected_components_agree_with_scipy(rng):
    # Random sparse graphs with many components, isolated nodes and parallel edges: the same
    # partition as scipy's, labelled by first appearance.
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as scipy_components

    for n, m in ((1, 0), (7, 3), (50, 30), (400, 380), (400, 900)):
        s = rng.integers(0, n, m)
        t = (s + 1 + rng.integers(0, max(n - 1, 1), m)) % n if n > 1 else s
        g = MeasurementGraph(tuple(map(str, range(n))), s, t, np.zeros(m), np.ones(m))
        count, labels = connected_components(g)
        ref_count, ref = scipy_components(coo_matrix((np.ones(m), (s, t)), shape=(n, n)))
        assert count == ref_count
        # same partition: a bijection between the two labellings
        pairs = set(zip(labels.tolist(), ref.tolist(), strict=True))
        assert len(pairs) == count
        # first appearance: the first node of label k comes before the first of label k+1
        first = [int(np.flatnonzero(labels == k)[0]) for k in range(count)]
        assert first == sorted(first) and labels[0] == 0
