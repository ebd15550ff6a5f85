"""Edge verification: local checks and cycle consistency (pipeline/verify/edges.py)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from pipeline.config import VerifyConfig
from pipeline.geometry.angles import wrap
from pipeline.verify.edges import CandidateEdges, cycle_closure_rad, short_cycles, verify_edges


def grid_edges(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-major n x n grid: right and down neighbours, plus the down-right diagonals."""
    s, t = [], []
    for r in range(n):
        for c in range(n):
            i = r * n + c
            if c + 1 < n:
                s.append(i), t.append(i + 1)
            if r + 1 < n:
                s.append(i), t.append(i + n)
            if r + 1 < n and c + 1 < n:
                s.append(i), t.append(i + n + 1)
    return np.array(s), np.array(t)


def candidates(
    s, t, eta, *, sigma=1e-3, inliers=200, ratio=0.9, tilt=0.0, cheir=1.0, grav=0.0, failure=None
) -> CandidateEdges:
    m = len(s)

    def arr(v):
        return np.broadcast_to(np.asarray(v, float), (m,)).copy()

    return CandidateEdges(
        source=np.asarray(s),
        target=np.asarray(t),
        eta_rad=np.asarray(eta, float),
        eta_sigma_rad=arr(sigma),
        inliers=arr(inliers).astype(int),
        inlier_ratio=arr(ratio),
        residual_tilt_rad=arr(tilt),
        cheirality_ratio=arr(cheir),
        gravity_sigma_rad=arr(grav),
        failure=tuple(failure) if failure is not None else ("",) * m,
    )


def test_cycle_closure_sign_convention():
    # Yaws 0, 1, 2.5 (rad); edges (0,1), (2,1), (0,2): eta = theta_s - theta_t.
    th = np.array([0.0, 1.0, 2.5])
    s, t = np.array([0, 2, 0]), np.array([1, 1, 2])
    eta = wrap(th[s] - th[t])
    # Cycle 0 -> 1 -> 2 -> 0: edge 0 forwards, edge 1 (2,1) backwards, edge 2 (0,2) backwards.
    assert cycle_closure_rad(np.array([0, 1, 2]), np.array([1, -1, -1]), eta) == pytest.approx(
        0.0, abs=1e-12
    )
    # All signs +1 is not that cycle: eta0 + eta1 + eta2 = -1 + 1.5 - 2.5 = -2.
    assert cycle_closure_rad(np.array([0, 1, 2]), np.array([1, 1, 1]), eta) == pytest.approx(-2.0)


def test_cycle_closure_wraps_multiples_of_two_pi():
    # A ring of 4 cameras a quarter turn apart: the signed sum is -2 pi, which closes.
    th = np.array([0.0, 0.5, 1.0, 1.5]) * np.pi
    s, t = np.array([0, 1, 2, 3]), np.array([1, 2, 3, 0])
    eta = wrap(th[s] - th[t])
    # Typed in: eta = -pi/2, -pi/2, -pi/2, wrap(1.5 pi) = -pi/2; the sum is -2 pi.
    assert np.allclose(eta, -np.pi / 2) and np.sum(eta) == pytest.approx(-2 * np.pi)
    assert abs(cycle_closure_rad(np.arange(4), np.ones(4, int), eta)) < 1e-12


def test_short_cycles_square_with_diagonal_and_a_bridge():
    # Square 0-1-2-3 with diagonal (0,2), and a bridge (3,4).
    s, t = np.array([0, 1, 2, 3, 0, 3]), np.array([1, 2, 3, 0, 2, 4])
    cyc = short_cycles(5, s, t, np.ones(6, bool), 6)
    assert sorted(sorted(c[0].tolist()) for c in cyc) == [[0, 1, 2, 3], [0, 1, 4], [2, 3, 4]]
    for edges, signs in cyc:
        # Walking the cycle: each step's signed edge leaves the node the previous one reached.
        assert set(np.abs(signs).tolist()) == {1}
        assert 5 not in edges.tolist()


def test_short_cycles_respects_max_length_and_active_mask():
    ring = np.arange(7), (np.arange(7) + 1) % 7
    assert short_cycles(7, *ring, np.ones(7, bool), 6) == []
    assert len(short_cycles(7, *ring, np.ones(7, bool), 7)) == 1
    active = np.ones(7, bool)
    active[3] = False
    assert short_cycles(7, *ring, active, 7) == []
    with pytest.raises(ValueError, match="verify.max_cycle_length must be >= 3, got 2"):
        short_cycles(7, *ring, active, 2)


def test_flipped_and_confident_wrong_edges_dropped_on_a_3x3_grid(rng):
    th = rng.uniform(-np.pi, np.pi, 9)
    s, t = grid_edges(3)
    eta = wrap(th[s] - th[t] + rng.normal(0.0, np.radians(0.05), len(s)))
    # Edges 4 = (1, 4) and 7 = (3, 4): a 180 deg flip and a 60 deg wrong pair.
    bad = {4: np.pi, 7: np.radians(60.0)}
    for e, d in bad.items():
        eta[e] = wrap(eta[e] + d)
    res = verify_edges(candidates(s, t, eta, sigma=np.radians(0.05)), 9, VerifyConfig())
    assert set(np.flatnonzero(~res.kept).tolist()) == set(bad)
    assert res.cycle_rounds == 2
    for e in bad:
        assert res.reasons[e].startswith("cycle consistency: ")
        assert "short cycles through it do not close" in res.reasons[e]
        assert np.degrees(res.worst_cycle_error_rad[e]) > 50.0
    assert all(r == "" for i, r in enumerate(res.reasons) if i not in bad)
    # All kept edges are checked by a triangle, and every final cycle closes within tolerance.
    assert res.cycle_checked[res.kept].all()
    assert np.nanmax(res.worst_cycle_error_rad[res.kept]) < np.radians(1.0)


@pytest.mark.parametrize(("with_diagonals", "min_exact"), [(True, 11), (False, 1)])
def test_random_wrong_edges_always_dropped(rng, with_diagonals, min_exact):
    # 20 seeded trials on a 5 x 5 grid: 3 wrong edges (25, 70, 130 deg off, random signs:
    # two wrong edges off by the same amount around one good edge look like that one
    # edge off, which no cycle test can tell apart) among good ones
    # with 0.1 deg noise. No wrong edge survives, and what is kept closes. Good edges
    # go too where the cycles cannot tell them from a wrong one: the two edges of a
    # degree-2 corner, or a good edge all of whose squares hold wrong edges (measured:
    # about 2/3-9/10 and 1/8-1/4 of the trials, over suite seeds, drop exactly the wrong edges, with and without diagonals:
    # the plain grid has few cycles per edge, so ambiguity is common there).
    s, t = grid_edges(5)
    if not with_diagonals:
        keep = np.abs(s - t) != 6
        s, t = s[keep], t[keep]
    exact = 0
    off_deg = np.array([25.0, 70.0, 130.0])
    for _ in range(20):
        th = rng.uniform(-np.pi, np.pi, 25)
        eta = wrap(th[s] - th[t] + rng.normal(0.0, np.radians(0.1), len(s)))
        bad = rng.choice(len(s), 3, replace=False)
        eta[bad] = wrap(eta[bad] + rng.choice([-1, 1], 3) * np.radians(rng.permutation(off_deg)))
        res = verify_edges(candidates(s, t, eta, sigma=np.radians(0.1)), 25, VerifyConfig())
        dropped = set(np.flatnonzero(~res.kept).tolist())
        assert set(bad.tolist()) <= dropped
        assert len(dropped) <= 9
        exact += dropped == set(bad.tolist())
        assert np.nanmax(res.worst_cycle_error_rad[res.kept], initial=0.0) < np.radians(1.0)
    assert min_exact <= exact <= 20


@pytest.mark.xfail(
    strict=True,
    reason="two pi-flipped edges on one cycle cancel: a plain "
    "square grid has no other cycle to catch them",
)
def test_two_flips_on_one_square_of_a_plain_grid():
    # 3 x 3 grid without diagonals; edges (0,1) and (3,4) both flipped by pi: the square
    # 0-1-4-3 closes (pi - pi = 0); squares 1-2-5-4 and 3-4-7-6 do not.
    s, t = grid_edges(3)
    keep = np.abs(s - t) != 4
    s, t = s[keep], t[keep]
    th = np.linspace(0.0, 1.6, 9)
    eta = wrap(th[s] - th[t])
    flip = [
        int(np.flatnonzero((s == 0) & (t == 1))[0]),
        int(np.flatnonzero((s == 3) & (t == 4))[0]),
    ]
    eta[flip] = wrap(eta[flip] + np.pi)
    res = verify_edges(candidates(s, t, eta), 9, VerifyConfig())
    assert set(np.flatnonzero(~res.kept).tolist()) == set(flip)


def test_noise_within_tolerance_drops_nothing(rng):
    th = rng.uniform(-np.pi, np.pi, 16)
    s, t = grid_edges(4)
    eta = wrap(th[s] - th[t] + rng.normal(0.0, np.radians(0.3), len(s)))
    res = verify_edges(candidates(s, t, eta, sigma=np.radians(0.3)), 16, VerifyConfig())
    assert res.kept.all() and res.cycle_rounds == 0
    # Two-sided: the closures are noisy but nonzero.
    assert np.radians(0.05) < np.nanmax(res.worst_cycle_error_rad) < np.radians(2.0)


def test_cycle_check_off_keeps_the_wrong_edge():
    th = np.array([0.0, 0.4, 0.9])
    s, t = np.array([0, 1, 0]), np.array([1, 2, 2])
    eta = wrap(th[s] - th[t])
    eta[2] += np.pi
    res = verify_edges(candidates(s, t, eta), 3, VerifyConfig(cycle_check=False))
    assert res.kept.all() and res.num_cycles == 0


def test_single_triangle_drops_all_three_edges():
    # One triangle cannot say which edge is wrong: all three go, each saying so.
    th = np.array([0.0, 0.4, 0.9])
    s, t = np.array([0, 1, 0]), np.array([1, 2, 2])
    eta = wrap(th[s] - th[t])
    eta[0] += 0.5
    sigma = np.radians([0.1, 0.1, 0.3])
    res = verify_edges(candidates(s, t, eta, sigma=sigma), 3, VerifyConfig())
    assert res.kept.tolist() == [False, False, False] and res.cycle_rounds == 1
    for r in res.reasons:
        assert r.startswith("cycle consistency: 1 of 1 short cycles through it do not close")
        assert r.endswith("the cycles cannot tell it from 2 other edge(s), dropped too")


def test_sigma_scaled_tolerance():
    # Closure 3 deg: inconsistent at sigma 0.1 deg per edge, consistent at 1 deg
    # (5 sigma * sqrt(3) * 1 deg = 8.7 deg > 3 deg).
    th = np.array([0.0, 0.4, 0.9])
    s, t = np.array([0, 1, 0]), np.array([1, 2, 2])
    eta = wrap(th[s] - th[t])
    eta[1] += np.radians(3.0)
    assert not verify_edges(
        candidates(s, t, eta, sigma=np.radians(0.1)), 3, VerifyConfig()
    ).kept.all()
    assert verify_edges(candidates(s, t, eta, sigma=np.radians(1.0)), 3, VerifyConfig()).kept.all()


def test_bridge_is_kept_but_not_cycle_checked():
    s, t = np.array([0, 1, 0, 2]), np.array([1, 2, 2, 3])
    th = np.array([0.0, 0.3, 0.6, 2.0])
    eta = wrap(th[s] - th[t])
    eta[3] += 1.0  # wrong, but nothing can tell
    res = verify_edges(candidates(s, t, eta), 4, VerifyConfig())
    assert res.kept.all()
    assert res.cycle_checked.tolist() == [True, True, True, False]
    assert np.isnan(res.worst_cycle_error_rad[3])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"failure": ["too few inliers: 5 < 15", "", ""]}, r"^two-view: too few inliers: 5 < 15$"),
        ({"inliers": [12, 200, 200]}, r"^12 inliers < verify.min_inliers = 30$"),
        ({"ratio": [0.1, 0.9, 0.9]}, r"^inlier ratio 0.100 < verify.min_inlier_ratio = 0.2$"),
        (
            {"cheir": [0.5, 1.0, 1.0]},
            r"^cheirality: 0.500 of inliers in front of both cameras < "
            r"verify.min_cheirality_ratio = 0.9$",
        ),
        ({"tilt": np.radians([3.0, 0.0, 0.0])}, r"^residual tilt 3.000 deg > 2.000 deg$"),
        (
            {"sigma": np.radians([25.0, 0.1, 0.1])},
            r"^eta sigma 25 deg outside \(0, verify.max_eta_sigma_deg = 20.0\]$",
        ),
        ({"sigma": [np.inf, 1e-3, 1e-3]}, r"^eta sigma inf deg outside"),
    ],
)
def test_local_check_reasons(kwargs, message):
    th = np.array([0.0, 0.4, 0.9])
    s, t = np.array([0, 1, 0]), np.array([1, 2, 2])
    res = verify_edges(candidates(s, t, wrap(th[s] - th[t]), **kwargs), 3, VerifyConfig())
    assert res.kept.tolist() == [False, True, True]
    assert re.search(message, res.reasons[0]), res.reasons[0]


def test_residual_tilt_limit_grows_with_gravity_sigma():
    th = np.array([0.0, 0.4, 0.9])
    s, t = np.array([0, 1, 0]), np.array([1, 2, 2])
    eta = wrap(th[s] - th[t])
    tilt = np.radians([3.0, 0.0, 0.0])
    # 5 * 0.7 deg = 3.5 deg > 3 deg: accepted with inexact gravity, refused with exact.
    c = candidates(s, t, eta, tilt=tilt, grav=np.radians(0.7))
    assert verify_edges(c, 3, VerifyConfig()).kept.all()
    c = candidates(s, t, eta, tilt=tilt, grav=0.0)
    assert not verify_edges(c, 3, VerifyConfig()).kept[0]


def test_candidate_edges_checks_lengths():
    with pytest.raises(ValueError, match=r"CandidateEdges.eta_rad has length 1, expected 2"):
        CandidateEdges(
            np.zeros(2),
            np.zeros(2),
            np.zeros(1),
            np.zeros(2),
            np.zeros(2),
            np.zeros(2),
            np.zeros(2),
            np.zeros(2),
            np.zeros(2),
            ("", ""),
        )


def test_terminates_when_every_suspect_has_more_good_cycles_than_bad():
    # Regression: (0,1) +0.3 deg and (3,4) -0.3 deg each close their triangles (under the
    # 0.5 deg tolerance) but together break the square 0-1-4-3 (0.6 deg). Each suspect then
    # has more consistent cycles than inconsistent ones; the loop once picked an edge on
    # no inconsistent cycle and never ended.
    s, t = grid_edges(3)
    th = np.linspace(0.0, 1.2, 9)
    eta = wrap(th[s] - th[t])
    e01 = int(np.flatnonzero((s == 0) & (t == 1))[0])
    e34 = int(np.flatnonzero((s == 3) & (t == 4))[0])
    eta[e01] += np.radians(0.3)
    eta[e34] -= np.radians(0.3)
    res = verify_edges(candidates(s, t, eta, sigma=1e-5), 9, VerifyConfig())
    dropped = set(np.flatnonzero(~res.kept).tolist())
    # Below the tolerance in their triangles, the two errors cannot be told from one on
    # another edge of the square: what goes is on the square, and little of it.
    square = {e01, e34} | {int(np.flatnonzero((s == a) & (t == b))[0]) for a, b in ((0, 3), (1, 4))}
    assert dropped and dropped <= square and len(dropped) <= 2
    assert res.cycle_rounds <= 2
    assert np.nanmax(res.worst_cycle_error_rad[res.kept]) <= np.radians(0.5)


def test_short_cycles_match_networkx_on_random_graphs(rng):
    # Reference: every simple cycle of <= 4 edges (networkx), and per edge the length of
    # a shortest cycle through it (shortest path between its ends with the edge removed).
    import networkx as nx

    for _ in range(40):
        n = int(rng.integers(4, 25))
        g = nx.gnp_random_graph(n, rng.uniform(0.1, 0.5), seed=int(rng.integers(1 << 30)))
        if g.number_of_edges() == 0:
            continue
        ends = np.array(g.edges())
        flip = rng.random(len(ends)) < 0.5
        ends[flip] = ends[flip][:, ::-1]
        index = {frozenset(map(int, st)): e for e, st in enumerate(ends)}
        max_len = int(rng.integers(4, 8))
        found = short_cycles(n, ends[:, 0], ends[:, 1], np.ones(len(ends), bool), max_len)
        keys = [frozenset(c[0].tolist()) for c in found]
        assert len(keys) == len(set(keys))
        expected = {
            frozenset(index[frozenset((a, b))] for a, b in zip(c, c[1:] + c[:1], strict=True))
            for c in nx.simple_cycles(g, length_bound=4)
        }
        assert {k for k in keys if len(k) <= 4} == expected
        for edges, signs in found:
            # The signed edges chain head to tail: each step leaves where the last arrived.
            heads = np.where(signs > 0, ends[edges, 1], ends[edges, 0])
            tails = np.where(signs > 0, ends[edges, 0], ends[edges, 1])
            assert np.array_equal(tails, np.roll(heads, 1))
        shortest = {
            e: min((len(k) for k in keys if e in k), default=None) for e in range(len(ends))
        }
        for e, (s, t) in enumerate(ends):
            h = g.copy()
            h.remove_edge(int(s), int(t))
            try:
                length = nx.shortest_path_length(h, int(s), int(t)) + 1
            except nx.NetworkXNoPath:
                length = None
            assert shortest[e] == (length if length is not None and length <= max_len else None)


def test_worst_cycle_errors_are_the_closures_of_each_edges_cycles(rng):
    """The verify loop closes every cycle at once: its worst error per edge is the largest
    ``|cycle_closure_rad|`` of the edge's short cycles, cycle by cycle."""
    n = 12
    pairs = sorted({tuple(sorted(rng.choice(n, 2, replace=False).tolist())) for _ in range(40)})
    s, t = np.array(pairs).T
    th = rng.uniform(-np.pi, np.pi, n)
    eta = wrap(th[s] - th[t] + rng.normal(0, 0.002, len(s)))
    m = len(s)
    one = np.ones(m)
    edges = CandidateEdges(
        s, t, eta, one * 1e-3, one.astype(int) * 100, one, one * 0, one, one * 0, ("",) * m
    )
    r = verify_edges(edges, n, VerifyConfig())
    assert r.kept.all() and r.num_cycles > 20
    worst = np.full(m, np.nan)
    for cyc_e, cyc_r in short_cycles(n, s, t, np.ones(m, bool), VerifyConfig().max_cycle_length):
        worst[cyc_e] = np.fmax(worst[cyc_e], abs(cycle_closure_rad(cyc_e, cyc_r, eta)))
    np.testing.assert_array_equal(r.worst_cycle_error_rad, worst)


def test_short_cycles_of_a_subset_from_its_supersets_small_cycles(rng):
    """The verify loop's shortcut: a subset's triangles and quadrilaterals filtered from
    the full set's (``small``) are the ones a fresh search finds, and so is the rest."""
    import networkx as nx

    from pipeline.verify.edges import small_cycles

    for _ in range(30):
        n = int(rng.integers(5, 25))
        g = nx.gnp_random_graph(n, rng.uniform(0.15, 0.5), seed=int(rng.integers(1 << 30)))
        if g.number_of_edges() < 3:
            continue
        ends = np.array(g.edges())
        full = np.ones(len(ends), bool)
        max_len = int(rng.integers(3, 8))
        small = small_cycles(n, ends[:, 0], ends[:, 1], full, max_len)
        for _ in range(3):
            sub = full & (rng.random(len(ends)) < 0.8)
            fresh = short_cycles(n, ends[:, 0], ends[:, 1], sub, max_len)
            fast = short_cycles(n, ends[:, 0], ends[:, 1], sub, max_len, small=small)

            def edge_sets(cycles):
                return sorted(sorted(c[0].tolist()) for c in cycles)

            assert edge_sets(fast) == edge_sets(fresh)
    # Two edges between the same cameras: no shortcut (a subset may use the other one).
    s, t = np.array([0, 1, 2, 0]), np.array([1, 2, 0, 1])
    assert small_cycles(3, s, t, np.ones(4, bool), 6) is None
