"""The pair expansion's two rules (pipeline/frontend/pair_expansion.py) and its rounds."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from pipeline.frontend.pair_expansion import expand_pairs


def _expand(n, tried, overlapping, sim=None, usable=None, *, min_partners=0, bridge_top_k=0):
    sim = np.zeros((n, n)) if sim is None else np.asarray(sim, float)
    usable = np.ones(n, bool) if usable is None else np.asarray(usable, bool)
    return expand_pairs(
        n,
        np.array(tried, np.int64).reshape(-1, 2),
        np.array(overlapping, np.int64).reshape(-1, 2),
        sim,
        usable,
        min_partners=min_partners,
        bridge_top_k=bridge_top_k,
    ).tolist()


def test_a_weak_camera_is_paired_with_its_partners_partners():
    # A star around 0 plus 3-4: camera 1 (one partner) gets 0's partners and 2 likewise;
    # camera 0 has 3 partners, at the bar, so its partners' partner 4 is not proposed for it.
    overlapping = [[0, 1], [0, 2], [0, 3], [3, 4]]
    got = _expand(5, overlapping, overlapping, min_partners=3)
    assert got == [[0, 4], [1, 2], [1, 3], [2, 3]]
    # 0-4 comes from camera 4 (one partner: 3, whose partners are 0 and 4).
    assert _expand(5, overlapping, overlapping, min_partners=1) == []


def test_tried_pairs_and_cameras_without_features_are_never_proposed():
    overlapping = [[0, 1], [1, 2], [2, 3]]
    tried = overlapping + [[0, 2]]
    got = _expand(4, tried, overlapping, min_partners=5)
    assert got == [[1, 3]]
    assert _expand(4, tried, overlapping, usable=[1, 1, 1, 0], min_partners=5) == []


def test_a_bridge_joins_pieces_with_the_most_similar_cameras():
    # Pieces {0, 1} and {2, 3, 4}; 1 is most like 3, then 4; 0 is like nobody.
    sim = np.zeros((5, 5))
    sim[1, 3] = sim[3, 1] = 0.9
    sim[1, 4] = sim[4, 1] = 0.5
    sim[0, 2] = sim[2, 0] = 0.1
    overlapping = [[0, 1], [2, 3], [3, 4]]
    got = _expand(5, overlapping, overlapping, sim, bridge_top_k=1)
    assert got == [[0, 2], [1, 3]]  # only the smaller piece's cameras look for bridges
    assert _expand(5, overlapping, overlapping, sim, bridge_top_k=2) == [
        [0, 2],
        [0, 3],  # ties at 0 similarity broken by index (stable sort)
        [1, 3],
        [1, 4],
    ]
    # A tried cross pair is skipped and the next most similar taken.
    assert _expand(5, overlapping + [[1, 3]], overlapping, sim, bridge_top_k=1) == [
        [0, 2],
        [1, 4],
    ]


def test_an_isolated_camera_gets_bridges_and_a_single_piece_none():
    sim = np.array([[1, 0.2, 0.7], [0.2, 1, 0.3], [0.7, 0.3, 1]])
    assert _expand(3, [[0, 1]], [], sim, bridge_top_k=1) == [[0, 2], [1, 2]]
    assert _expand(3, [[0, 1], [1, 2]], [[0, 1], [1, 2]], sim, bridge_top_k=3) == []


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rounds_connect_a_grid_that_retrieval_left_in_pieces(seed):
    """A 6 x 6 grid whose overlaps are the 8-neighbourhood; 'retrieval' found a random
    third of them plus as many wrong pairs. Rounds (a pair overlaps iff it is a grid
    neighbour, as the prefilter would say) reach one piece and propose nothing again."""
    rng = np.random.default_rng(seed)
    side = 6
    n = side * side
    grid = nx.grid_2d_graph(side, side)
    grid.add_edges_from(((r, c), (r + 1, c + 1)) for r in range(side - 1) for c in range(side - 1))
    grid.add_edges_from(((r, c + 1), (r + 1, c)) for r in range(side - 1) for c in range(side - 1))
    index = {v: i for i, v in enumerate(sorted(grid))}
    true = {tuple(sorted((index[u], index[v]))) for u, v in grid.edges}
    true_list = sorted(true)
    found = [true_list[i] for i in rng.choice(len(true_list), len(true_list) // 3, replace=False)]
    wrong = []
    while len(wrong) < len(found):
        a, b = sorted(rng.choice(n, 2, replace=False).tolist())
        if (a, b) not in true:
            wrong.append((a, b))
    # Similarity: grid neighbours a little more alike than the rest, with noise.
    sim = rng.uniform(0, 1, (n, n))
    for a, b in true:
        sim[a, b] += 0.5
    sim = (sim + sim.T) / 2
    tried = set(found) | set(wrong)
    before = nx.empty_graph(n)
    before.add_edges_from(tried & true)
    pieces_before = nx.number_connected_components(before)
    for _ in range(20):
        overlapping = sorted(tried & true)
        new = _expand(n, sorted(tried), overlapping, sim, min_partners=4, bridge_top_k=3)
        if not new:
            break
        assert not {tuple(p) for p in new} & tried
        tried |= {tuple(p) for p in new}
    else:
        pytest.fail("the rounds did not end")
    g = nx.Graph()
    g.add_nodes_from(range(n))
    g.add_edges_from(tried & true)
    assert pieces_before > 1 and nx.is_connected(g)
    assert len(tried) < n * (n - 1) // 2 * 0.6  # far from all pairs


@pytest.mark.parametrize("seed", range(6))
def test_settled_overlaps_give_the_weak_cameras_and_pieces_of_the_whole_graph(seed):
    from pipeline.frontend.pair_expansion import settle_overlaps

    rng = np.random.default_rng(seed)
    n, min_partners = 30, 3
    # Candidates: two dense clusters (0-14, 15-29), 60 % of their pairs overlapping, and
    # ten pairs across, 20 % overlapping: one or two pieces, most cameras not weak.
    cand, truth = {}, {}
    while len(cand) < 140:
        a, b = sorted(rng.choice(n, 2, replace=False).tolist())
        across = (a < 15) != (b < 15)
        if (a, b) in cand or (across and sum(((p < 15) != (q < 15)) for p, q in cand) >= 10):
            continue
        cand[a, b] = int(rng.integers(20, 300))
        truth[a, b] = bool(rng.random() < (0.2 if across else 0.6))
    asked = []

    def evaluate(pairs):
        assert not set(pairs) & set(asked), "a pair was asked twice"
        asked.extend(pairs)
        return {p: truth[p] for p in pairs}

    known = dict(list(truth.items())[:5])
    got = settle_overlaps(n, cand, known, evaluate, min_partners=min_partners)
    assert set(got) == set(known) | set(asked) and not set(asked) & set(known)
    assert all(got[p] == truth[p] for p in got)

    def graph(edges):
        g = nx.empty_graph(n)
        g.add_edges_from(edges)
        return g

    full = graph(p for p, v in truth.items() if v)
    part = graph(p for p, v in got.items() if v)
    weak = {i for i in full if full.degree(i) < min_partners}
    assert weak == {i for i in part if part.degree(i) < min_partners}
    pieces = {frozenset(c) for c in nx.connected_components(full)}
    assert pieces == {frozenset(c) for c in nx.connected_components(part)}
    assert len(asked) < len(cand) - len(known)  # it did not need every pair
