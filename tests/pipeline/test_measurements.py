"""Tests of pipeline/graph/build.py: checks, wrapping, merging of duplicate edges."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.config import MeasurementsConfig
from pipeline.errors import DegenerateInputError, InputError
from pipeline.geometry.angles import wrap
from pipeline.graph.build import MeasurementRecords, build_graph, records_from_graph


def rec(edges, cameras=("a", "b", "c"), anchor=None, lines=None, angle_key="eta_rad"):
    """Records from (source, target, eta[, weight]) tuples."""
    return MeasurementRecords(
        cameras=cameras,
        source=tuple(e[0] for e in edges),
        target=tuple(e[1] for e in edges),
        eta_rad=np.array([e[2] for e in edges], dtype=float),
        weight=np.array([e[3] if len(e) > 3 else 1.0 for e in edges], dtype=float),
        anchor=anchor,
        source_file="m.json",
        lines=lines,
        angle_key=angle_key,
    )


# --- clean input -----------------------------------------------------------------------


def test_clean_graph_arrays_and_default_anchor():
    g, info = build_graph(rec([("a", "b", 0.5, 2.0), ("c", "b", -1.0)]))
    assert g.camera_ids == ("a", "b", "c")
    assert g.source.dtype == np.int32 and g.target.dtype == np.int32
    assert g.source.tolist() == [0, 2] and g.target.tolist() == [1, 1]
    assert g.eta_rad.tolist() == [0.5, -1.0]  # bit for bit
    assert g.weight.tolist() == [2.0, 1.0]
    assert g.anchor == 0
    assert info.notes == () and info.num_merged_pairs == 0
    assert info.edge_of_input.tolist() == [0, 1]
    assert info.reversed_input.tolist() == [False, False]


def test_anchor_from_records_and_override():
    g, _ = build_graph(rec([("a", "b", 0.5), ("b", "c", 0.1)], anchor="c"))
    assert g.anchor == 2
    g, _ = build_graph(rec([("a", "b", 0.5), ("b", "c", 0.1)], anchor="c"), anchor="b")
    assert g.anchor == 1


def test_cameras_in_order_of_appearance_without_camera_list():
    g, _ = build_graph(rec([("z", "y", 0.1), ("x", "z", 0.2), ("y", "w", 0.3)], cameras=None))
    assert g.camera_ids == ("z", "y", "x", "w")
    assert g.anchor == 0
    assert g.source.tolist() == [0, 2, 1] and g.target.tolist() == [1, 0, 3]


def test_plus_pi_is_wrapped_to_minus_pi_and_slack_accepted():
    g, _ = build_graph(rec([("a", "b", math.pi), ("b", "c", -math.pi - 5e-10)]))
    assert g.eta_rad[0] == -math.pi
    # -pi - 5e-10 is within the 1e-9 slack: wrapped to just below +pi.
    assert math.pi - 1e-9 < g.eta_rad[1] < math.pi
    with pytest.raises(InputError, match=r"edges\[1\] \('b' -> 'c'\): eta_rad = -3.14159"):
        build_graph(
            rec([("a", "b", 0.0), ("b", "c", -math.pi - 5e-10)]),
            MeasurementsConfig(angle_slack_rad=1e-10),
        )


def test_records_round_trip_through_graph():
    g, _ = build_graph(rec([("a", "b", 0.5, 2.0), ("c", "b", -1.0)], anchor="b"))
    g2, _ = build_graph(records_from_graph(g))
    assert g2.camera_ids == g.camera_ids and g2.anchor == 1
    for name in ("source", "target", "eta_rad", "weight"):
        np.testing.assert_array_equal(getattr(g2, name), getattr(g, name))


# --- bad input: every message pinned ----------------------------------------------------


def test_no_cameras():
    with pytest.raises(InputError, match=r"^m.json: no cameras"):
        build_graph(rec([], cameras=()))


def test_no_edges():
    with pytest.raises(InputError, match=r"^m.json: no edges: 3 cameras but no relative yaw"):
        build_graph(rec([]))


def test_duplicate_camera_id():
    with pytest.raises(InputError, match=r"camera id 'b' is listed 2 times"):
        build_graph(rec([("a", "b", 0.1)], cameras=("a", "b", "b")))


def test_unknown_anchor():
    with pytest.raises(InputError, match=r"anchor 'q' is not a camera; cameras: a, b, c"):
        build_graph(rec([("a", "b", 0.1)], anchor="q"))


def test_unknown_camera_names_edge_index_and_ids():
    edges = [("a", "b", 0.1), ("a", "x", 0.2), ("y", "c", 0.3)]
    with pytest.raises(
        InputError,
        match=r"^m.json: edges\[1\] \('a' -> 'x'\): unknown camera 'x', not in the camera "
        r"list \(a, b, c\) \(1 more edges like it\)$",
    ):
        build_graph(rec(edges))


def test_self_loop():
    with pytest.raises(
        InputError, match=r"edges\[1\] \('c' -> 'c'\): self-loop, an edge must join two"
    ):
        build_graph(rec([("a", "b", 0.1), ("c", "c", 0.0)]))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_angle(bad):
    with pytest.raises(
        InputError, match=r"edges\[0\] \('a' -> 'b'\): eta_rad is (nan|inf|-inf), not a finite"
    ):
        build_graph(rec([("a", "b", bad), ("b", "c", 0.0)]))


def test_degrees_are_recognised():
    edges = [("a", "b", 10.0), ("b", "c", 57.2957795), ("a", "c", 0.5)]
    with pytest.raises(
        InputError,
        match=r"edges\[0\] \('a' -> 'b'\): eta_rad = 10 is outside \[-pi, pi\]; it is most "
        r"likely in degrees \(10 deg = 0.174533 rad\).*\(1 more edges like it\)",
    ):
        build_graph(rec(edges))


def test_zero_to_two_pi_range_is_recognised():
    with pytest.raises(InputError, match=r"eta_rad = 4 is outside .*radians in \[0, 2pi\)\?"):
        build_graph(rec([("a", "b", 4.0)]))


def test_huge_angle_is_not_an_angle():
    with pytest.raises(InputError, match=r"eta_rad = 1000 .*not an angle in radians, nor in"):
        build_graph(rec([("a", "b", 1000.0)]))


def test_degree_file_quotes_degrees():
    with pytest.raises(InputError, match=r"line 7 \('a' -> 'b'\): eta_deg = 200 is outside"):
        build_graph(rec([("a", "b", math.radians(200.0))], lines=[7], angle_key="eta_deg"))


@pytest.mark.parametrize("w", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_weight(w):
    with pytest.raises(
        InputError, match=r"line 3 \('b' -> 'c'\): weight = .*; weights must be positive"
    ):
        build_graph(rec([("a", "b", 0.1), ("b", "c", 0.2, w)], lines=[2, 3]))


# --- merging duplicates and reversed edges ------------------------------------------------


def test_duplicates_weighted_circular_mean_hand_worked():
    # 0.1 (w=1) and 0.3 (w=3): atan2(sin .1 + 3 sin .3, cos .1 + 3 cos .3).
    g, info = build_graph(rec([("a", "b", 0.1, 1.0), ("b", "c", 0.0), ("a", "b", 0.3, 3.0)]))
    assert g.num_edges == 2
    assert g.source.tolist() == [0, 1] and g.target.tolist() == [1, 2]
    expected = math.atan2(math.sin(0.1) + 3 * math.sin(0.3), math.cos(0.1) + 3 * math.cos(0.3))
    assert expected == pytest.approx(0.2501253, abs=1e-7)  # near the linear mean 0.25
    assert g.eta_rad[0] == pytest.approx(expected, abs=1e-15)
    assert g.weight.tolist() == [4.0, 1.0]
    assert info.edge_of_input.tolist() == [0, 1, 0]
    assert info.num_merged_pairs == 1
    (note,) = info.notes
    assert note.kind == "merged_duplicate" and note.level == "info"
    assert note.input_edges == (0, 2) and note.cameras == ("a", "b")
    assert str(note).startswith(
        "merged 2 edges of the pair 'a' - 'b' (edges[0], edges[2]) into one edge 'a' -> 'b'"
    )


def test_reversed_edge_is_negated_and_note_says_so():
    # (b, a, -0.3) measures theta_b - theta_a = -0.3, i.e. theta_a - theta_b = 0.3.
    g, info = build_graph(rec([("a", "b", 0.1), ("b", "a", -0.3)], ("a", "b"), lines=[2, 3]))
    assert g.num_edges == 1
    assert (g.source[0], g.target[0]) == (0, 1)  # orientation of the first edge
    assert g.eta_rad[0] == pytest.approx(0.2, abs=1e-15)
    assert g.weight[0] == 2.0
    assert info.reversed_input.tolist() == [False, True]
    (note,) = info.notes
    assert note.kind == "merged_reversed"
    assert str(note) == (
        "merged 2 edges of the pair 'a' - 'b' (line 2, line 3 reversed) into one edge "
        "'a' -> 'b': eta_rad 0.2 (weighted circular mean, reversed edges negated), "
        "weight 2 (sum); spread 5.73 deg"
    )


def test_merge_across_the_cut_at_pi():
    # 3.1 and -3.1 are 0.083 rad apart across +-pi: the mean is pi (wrapped: -pi), not 0.
    g, _ = build_graph(rec([("a", "b", 3.1), ("a", "b", -3.1)]))
    assert g.eta_rad[0] == -math.pi


def test_cancelling_duplicates_are_degenerate():
    with pytest.raises(
        DegenerateInputError,
        match=r"the 2 edges of the pair 'a' - 'b' \(edges\[0\], edges\[1\]\) cancel out",
    ):
        build_graph(rec([("a", "b", 0.0), ("a", "b", -math.pi)]))


def test_disagreeing_duplicates_warn():
    g, info = build_graph(rec([("a", "b", 0.0), ("b", "a", -0.6), ("b", "c", 0.0)]))
    (note,) = info.notes
    assert note.level == "warning"
    # members at 0 and 0.6, mean 0.3: spread 0.3 rad = 17.2 deg > 10 deg.
    assert "spread 17.2 deg > 10 deg: the measurements disagree" in str(note)
    _, info = build_graph(
        rec([("a", "b", 0.0), ("b", "a", -0.6)]),
        MeasurementsConfig(duplicate_spread_warn_deg=20.0),
    )
    assert info.notes[0].level == "info"


def test_duplicates_refused_when_configured():
    with pytest.raises(
        InputError,
        match=r"edges\[0\] \('a' -> 'b'\) and edges\[2\] \('b' -> 'a'\) \(reversed\) both "
        r"measure the pair 'a' - 'b'; set measurements.duplicate_edges=combine",
    ):
        build_graph(
            rec([("a", "b", 0.1), ("b", "c", 0.1), ("b", "a", -0.1)]),
            MeasurementsConfig(duplicate_edges="error"),
        )


def test_isolated_camera_note():
    _, info = build_graph(rec([("a", "b", 0.1)], cameras=("a", "b", "c", "d")))
    (note,) = info.notes
    assert note.kind == "isolated_cameras" and note.cameras == ("c", "d")
    assert str(note) == "2 camera(s) without any edge, not connected to the others: c, d"


def test_merge_matches_a_naive_reference(rng):
    """The vectorised merge against a per-pair loop on a random multigraph."""
    n, m = 30, 400
    ids = tuple(f"c{i}" for i in range(n))
    s = rng.integers(0, n, m)
    t = (s + rng.integers(1, n, m)) % n  # never a self-loop
    eta = rng.uniform(-np.pi, np.pi, m)
    w = rng.uniform(0.5, 2.0, m)
    records = MeasurementRecords(
        cameras=ids,
        source=tuple(ids[k] for k in s),
        target=tuple(ids[k] for k in t),
        eta_rad=eta,
        weight=w,
    )
    g, info = build_graph(records, MeasurementsConfig(duplicate_min_resultant=0.0))
    groups: dict = {}
    for i in range(m):
        groups.setdefault(frozenset((s[i], t[i])), []).append(i)
    assert g.num_edges == len(groups)
    assert info.num_merged_pairs == sum(len(v) > 1 for v in groups.values())
    for members in groups.values():
        first = members[0]
        e = info.edge_of_input[first]
        assert (g.source[e], g.target[e]) == (s[first], t[first])
        signed = [eta[i] if s[i] == s[first] else -eta[i] for i in members]
        cx = sum(w[i] * math.cos(a) for i, a in zip(members, signed, strict=True))
        sx = sum(w[i] * math.sin(a) for i, a in zip(members, signed, strict=True))
        expected = eta[first] if len(members) == 1 else wrap(math.atan2(sx, cx))
        assert abs(wrap(g.eta_rad[e] - expected)) < 1e-12
        assert g.weight[e] == pytest.approx(sum(w[i] for i in members), rel=1e-12)
    # Graph edges are in order of their first input edge.
    firsts = sorted(v[0] for v in groups.values())
    assert info.edge_of_input[firsts].tolist() == list(range(g.num_edges))
