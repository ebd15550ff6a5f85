"""Build a validated :class:`~pipeline.graph.measurement_graph.MeasurementGraph` from parsed records.

Records come from a measurements file (``pipeline/io/measurements.py``: JSON or CSV) or
from the image front end. They name cameras by string ids and carry, per edge,
``eta_e = wrap(theta_s - theta_t + eps_e)`` in radians (paper eq. 1, CONVENTIONS.md)
and an optional positive weight. :func:`build_graph` checks them once, at the
boundary, and turns them into the edge arrays every estimator works on.

Checks (each a one-line error naming the file and the edge, never a traceback):

- no cameras, a camera id listed twice, an unknown anchor, no edges;
- an edge naming a camera that is not in the camera list;
- a self-loop (``source == target``);
- a NaN or infinite ``eta_rad``;
- ``eta_rad`` outside ``[-pi, pi]`` (the message says it most likely is in degrees);
- a NaN, infinite, zero or negative weight.

Treatments (documented, tested, reported as notes):

- ``eta_rad`` in ``[-pi, pi]`` is wrapped to ``[-pi, pi)`` (so ``+pi`` becomes ``-pi``).
- Several edges between one pair of cameras (same or opposite orientation) are merged
  into one edge with the orientation of the first of them. A reversed edge measures
  ``-eta`` (eq. 1 with source and target swapped). The merged ``eta`` is the weighted
  circular mean ``atan2(sum w sin eta, sum w cos eta)``, the merged weight the sum of
  the weights (inverse variances add). Set ``measurements.duplicate_edges=error`` to
  refuse such files instead.
- Cameras without any edge are kept; each is its own component (the estimators mark
  them ``not_connected``), and a note lists them.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pipeline.config import MeasurementsConfig
from pipeline.errors import DegenerateInputError, InputError
from pipeline.geometry.angles import wrap
from pipeline.graph.measurement_graph import MeasurementGraph

__all__ = [
    "GraphBuildInfo",
    "IdsByIndex",
    "MeasurementNote",
    "MeasurementRecords",
    "build_graph",
    "records_from_graph",
]

logger = logging.getLogger(__name__)

#: How many ids or edges a message lists before it says "and N more".
_LIST_MAX = 5


class IdsByIndex(Sequence):
    """Edge ends given as indices into a camera list: ``ids[i] = cameras[index[i]]``.

    What a columnar reader (``pipeline/io/columnar.py``) puts in
    :attr:`MeasurementRecords.source` / ``target``: :func:`build_graph` takes the
    indices as they are instead of looking up a string per edge (2 x 10^6 lookups on a
    10^6-camera grid), and messages still name the ids. An index outside the camera list
    reads as ``"#<index>"`` (:func:`build_graph` refuses it as an unknown camera).
    """

    __slots__ = ("cameras", "index")

    def __init__(self, cameras: tuple[str, ...], index: np.ndarray):
        self.cameras = cameras
        self.index = np.asarray(index).reshape(-1)

    def __len__(self) -> int:
        return self.index.shape[0]

    def __getitem__(self, i):
        if isinstance(i, slice):
            return tuple(self[j] for j in range(*i.indices(len(self))))
        k = int(self.index[i])
        return self.cameras[k] if 0 <= k < len(self.cameras) else f"#{k}"


@dataclass(frozen=True)
class MeasurementRecords:
    """Measurement records as parsed from a file, before any check.

    Attributes
    ----------
    cameras : tuple of str or None
        The camera list of the file, in order (node ``i`` of the graph is
        ``cameras[i]``). None when the file has none (CSV): the cameras are then
        taken in order of first appearance in the edges (source before target).
    source, target : tuple of str or IdsByIndex, length M
        Camera ids of each edge's orientation ``(s(e), t(e))`` (an :class:`IdsByIndex`
        of ``cameras`` holds them as indices).
    eta_rad : (M,) float64
        ``wrap(theta_s - theta_t + eps)`` in radians (paper eq. 1); may still hold
        NaN or out-of-range values: :func:`build_graph` checks them.
    weight : (M,) float64
        Edge weights (inverse variances up to a common scale); 1 where not given.
    anchor : str or None
        The anchor camera (yaw fixed to 0); None means the first camera.
    source_file : str
        Where the records came from, used in every message.
    lines : (M,) int64 or None
        For text formats (CSV), the 1-based line of each edge, used in messages
        instead of the ``edges[i]`` index.
    angle_key : {"eta_rad", "eta_deg"}
        The unit the file gave the angles in (``eta_rad`` holds radians either way);
        messages quote the value in that unit.
    """

    cameras: tuple[str, ...] | None
    source: tuple[str, ...]
    target: tuple[str, ...]
    eta_rad: np.ndarray
    weight: np.ndarray
    anchor: str | None = None
    source_file: str = "<measurements>"
    lines: np.ndarray | None = None
    angle_key: Literal["eta_rad", "eta_deg"] = "eta_rad"

    def __post_init__(self):
        m = len(self.source)
        eta = np.asarray(self.eta_rad, dtype=np.float64).reshape(-1)
        weight = np.asarray(self.weight, dtype=np.float64).reshape(-1)
        if len(self.target) != m or eta.shape[0] != m or weight.shape[0] != m:
            raise ValueError(
                f"MeasurementRecords: source, target, eta_rad and weight must have one "
                f"length, got {m}, {len(self.target)}, {eta.shape[0]}, {weight.shape[0]}"
            )
        for name in ("source", "target"):
            if not isinstance(getattr(self, name), IdsByIndex):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "eta_rad", eta)
        object.__setattr__(self, "weight", weight)
        if self.cameras is not None:
            object.__setattr__(self, "cameras", tuple(self.cameras))
        if self.lines is not None:
            object.__setattr__(self, "lines", np.asarray(self.lines, dtype=np.int64))

    @property
    def num_edges(self) -> int:
        return len(self.source)

    def edge_label(self, i: int) -> str:
        """How messages name input edge ``i``: ``edges[3] ('a' -> 'b')`` or ``line 5 (...)``."""
        where = f"line {int(self.lines[i])}" if self.lines is not None else f"edges[{i}]"
        return f"{where} ({self.source[i]!r} -> {self.target[i]!r})"


@dataclass(frozen=True)
class MeasurementNote:
    """Something :func:`build_graph` did to the input that the user should hear about.

    Attributes
    ----------
    kind : {"merged_duplicate", "merged_reversed", "isolated_cameras"}
        ``merged_duplicate``: edges of one pair with one orientation were merged;
        ``merged_reversed``: some of the merged edges ran the other way;
        ``isolated_cameras``: listed cameras that no edge touches.
    message : str
        One line for the CLI and the log.
    level : {"info", "warning"}
        ``warning`` when merged measurements disagree by more than
        ``measurements.duplicate_spread_warn_deg``.
    input_edges : tuple of int
        Indices of the input edges concerned (``edges[i]`` of the file).
    cameras : tuple of str
        Camera ids concerned.
    """

    kind: Literal["merged_duplicate", "merged_reversed", "isolated_cameras"]
    message: str
    level: Literal["info", "warning"] = "info"
    input_edges: tuple[int, ...] = ()
    cameras: tuple[str, ...] = ()

    def __str__(self) -> str:
        return self.message


@dataclass(frozen=True)
class GraphBuildInfo:
    """What :func:`build_graph` reports besides the graph.

    Attributes
    ----------
    notes : tuple of MeasurementNote
        Merged edges and isolated cameras, in input order.
    edge_of_input : (M_in,) int64
        For each input edge, the index of the graph edge it went into.
    reversed_input : (M_in,) bool
        True for input edges whose orientation is opposite to their graph edge
        (their ``eta`` entered the merge negated).
    num_input_edges : int
    num_merged_pairs : int
        Camera pairs that had more than one input edge.
    """

    notes: tuple[MeasurementNote, ...]
    edge_of_input: np.ndarray
    reversed_input: np.ndarray
    num_input_edges: int
    num_merged_pairs: int = 0
    isolated_cameras: tuple[str, ...] = field(default=())


def _listing(items: Sequence[str]) -> str:
    items = list(items)
    shown = ", ".join(items[:_LIST_MAX])
    if len(items) > _LIST_MAX:
        shown += f" and {len(items) - _LIST_MAX} more"
    return shown


def _first_bad(mask: np.ndarray) -> tuple[int, int]:
    """Index of the first True and the number of Trues."""
    bad = np.flatnonzero(mask)
    return (int(bad[0]), int(bad.size)) if bad.size else (-1, 0)


def _more(count: int, what: str) -> str:
    return f" ({count - 1} more {what} like it)" if count > 1 else ""


def _end_index(ids, cameras: tuple[str, ...], index: dict[str, int]) -> np.ndarray:
    """Camera index of each edge end (-1 for an unknown id)."""
    if isinstance(ids, IdsByIndex) and ids.cameras is cameras:
        idx = ids.index.astype(np.int64)
        return np.where((idx >= 0) & (idx < len(cameras)), idx, -1)
    return np.fromiter((index.get(s, -1) for s in ids), np.int64, len(ids))


def build_graph(
    records: MeasurementRecords,
    config: MeasurementsConfig | None = None,
    *,
    anchor: str | None = None,
) -> tuple[MeasurementGraph, GraphBuildInfo]:
    """Check measurement records and build the measurement graph (paper Sec. 2-3).

    Parameters
    ----------
    records : MeasurementRecords
        Parsed records; string camera ids, ``eta_rad`` in radians (paper eq. 1).
    config : MeasurementsConfig, optional
        Duplicate handling and the rounding slack of the angle range check.
    anchor : str, optional
        Anchor camera id; overrides ``records.anchor``. Default: the records' anchor,
        else the first camera (CONVENTIONS.md).

    Returns
    -------
    graph : MeasurementGraph
        ``N`` cameras in the order of ``records.cameras`` (or of first appearance),
        one edge per camera pair with ``eta_rad`` in ``[-pi, pi)`` and positive weight.
    info : GraphBuildInfo
        Notes on merged edges and isolated cameras, and the input-to-graph edge map.

    Raises
    ------
    InputError
        On any of the bad inputs in the module docstring; the message names the file
        and the first offending edge (``edges[i]`` or CSV line, with both ids).
    DegenerateInputError
        When merged measurements of one pair cancel out (no defined circular mean).

    Examples
    --------
    >>> rec = MeasurementRecords(cameras=("a", "b", "c"), source=("a", "b", "a"),
    ...     target=("b", "c", "b"), eta_rad=[0.1, 0.2, 0.3], weight=[1.0, 1.0, 1.0])
    >>> graph, info = build_graph(rec)
    >>> graph.num_edges, graph.anchor
    (2, 0)
    >>> round(float(graph.eta_rad[0]), 6), float(graph.weight[0])
    (0.2, 2.0)
    >>> print(info.notes[0])
    merged 2 edges of the pair 'a' - 'b' (edges[0], edges[2]) into one edge 'a' -> 'b': eta_rad 0.2 (weighted circular mean), weight 2 (sum); spread 5.73 deg
    """
    config = config or MeasurementsConfig()
    src = records.source_file
    m_in = records.num_edges

    # --- cameras and anchor ---------------------------------------------------------
    if records.cameras is None:
        seen: dict[str, None] = {}
        for s, t in zip(records.source, records.target, strict=True):
            seen.setdefault(s, None)
            seen.setdefault(t, None)
        cameras = tuple(seen)
    else:
        cameras = records.cameras
    if not cameras:
        raise InputError(f"{src}: no cameras: the file lists no camera and no edge")
    for c in cameras:
        if not isinstance(c, str) or not c:
            raise InputError(f"{src}: camera id {c!r} is not a non-empty string")
    index = {c: i for i, c in enumerate(cameras)}
    if len(index) != len(cameras):
        counts: dict[str, int] = {}
        for c in cameras:
            counts[c] = counts.get(c, 0) + 1
        dup = [c for c, k in counts.items() if k > 1]
        raise InputError(f"{src}: camera id {dup[0]!r} is listed {counts[dup[0]]} times")
    anchor_id = anchor if anchor is not None else records.anchor
    if anchor_id is None:
        anchor_index = 0
    elif anchor_id in index:
        anchor_index = index[anchor_id]
    else:
        raise InputError(
            f"{src}: anchor {anchor_id!r} is not a camera; cameras: {_listing(cameras)}"
        )
    if m_in == 0:
        raise InputError(
            f"{src}: no edges: {len(cameras)} cameras but no relative yaw measurement "
            "between them, nothing to estimate"
        )

    # --- per-edge checks, in input order ------------------------------------------------
    s_idx, t_idx = _end_index(records.source, cameras, index), _end_index(
        records.target, cameras, index
    )
    i, n = _first_bad((s_idx < 0) | (t_idx < 0))
    if n:
        unknown = records.source[i] if s_idx[i] < 0 else records.target[i]
        raise InputError(
            f"{src}: {records.edge_label(i)}: unknown camera {unknown!r}, not in the "
            f"camera list ({_listing(cameras)}){_more(n, 'edges')}"
        )
    i, n = _first_bad(s_idx == t_idx)
    if n:
        raise InputError(
            f"{src}: {records.edge_label(i)}: self-loop, an edge must join two different "
            f"cameras{_more(n, 'edges')}"
        )
    eta = records.eta_rad
    i, n = _first_bad(~np.isfinite(eta))
    if n:
        raise InputError(
            f"{src}: {records.edge_label(i)}: {records.angle_key} is {float(eta[i])!r}, not a "
            "finite angle"
            f"{_more(n, 'edges')}"
        )
    deg = records.angle_key == "eta_deg"
    limit = np.pi + config.angle_slack_rad
    i, n = _first_bad(np.abs(eta) > limit)
    if n:
        v = float(eta[i])
        largest = float(np.max(np.abs(eta)))
        if deg:
            shown, hint = (
                f"eta_deg = {np.rad2deg(v):g} is outside [-180, 180]",
                ("give the angle of theta_source - theta_target wrapped to [-180, 180)"),
            )
        else:
            shown = f"eta_rad = {v:g} is outside [-pi, pi]"
            if 2 * np.pi + config.angle_slack_rad < largest <= 360.0 + config.angle_slack_rad:
                hint = (
                    f"it is most likely in degrees ({v:g} deg = {np.deg2rad(v):.6g} rad): "
                    "give radians in eta_rad, or degrees in eta_deg"
                )
            elif largest <= 2 * np.pi + config.angle_slack_rad:
                hint = "radians in [0, 2pi)? wrap them to [-pi, pi); degrees? give them in eta_deg"
            else:
                hint = "not an angle in radians, nor in degrees"
        raise InputError(f"{src}: {records.edge_label(i)}: {shown}; {hint}{_more(n, 'edges')}")
    w = records.weight
    i, n = _first_bad(~np.isfinite(w) | ~(w > 0))
    if n:
        raise InputError(
            f"{src}: {records.edge_label(i)}: weight = {float(w[i])!r}; weights must be positive "
            f"finite numbers (inverse variances){_more(n, 'edges')}"
        )
    if len(w) and w.max() > config.max_weight_ratio * w.min():
        i, j = int(np.argmax(w)), int(np.argmin(w))
        raise InputError(
            f"{src}: {records.edge_label(i)}: weight = {float(w[i])!r} is "
            f"{w[i] / w[j]:.3g} times the weight of {records.edge_label(j)} "
            f"({float(w[j])!r}); at most measurements.max_weight_ratio = "
            f"{config.max_weight_ratio:g} apart (weights are inverse variances)"
        )
    eta = wrap(eta)

    # --- merge duplicate and reversed edges -------------------------------------------
    num_cameras = len(cameras)
    lo = np.minimum(s_idx, t_idx)
    hi = np.maximum(s_idx, t_idx)
    key = lo * num_cameras + hi
    _, first, inverse, counts = np.unique(
        key, return_index=True, return_inverse=True, return_counts=True
    )
    # Graph edges in the order of their first input edge.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    edge_of_input = rank[inverse.reshape(-1)]
    first_sorted = first[order]
    counts_sorted = counts[order]
    g_source = s_idx[first_sorted]
    g_target = t_idx[first_sorted]
    reversed_input = s_idx != g_source[edge_of_input]
    num_merged = int(np.count_nonzero(counts_sorted > 1))
    notes: list[MeasurementNote] = []

    if num_merged == 0:
        g_eta = eta[first_sorted]
        g_weight = w[first_sorted]
    else:
        multi = np.flatnonzero(counts_sorted > 1)
        if config.duplicate_edges == "error":
            e = int(multi[0])
            members = np.flatnonzero(edge_of_input == e)
            a, b = cameras[g_source[e]], cameras[g_target[e]]
            rev = " (reversed)" if reversed_input[members[1]] else ""
            raise InputError(
                f"{src}: {records.edge_label(int(members[0]))} and "
                f"{records.edge_label(int(members[1]))}{rev} both measure the pair "
                f"{a!r} - {b!r}; set measurements.duplicate_edges=combine to merge them"
                f"{_more(num_merged, 'pairs')}"
            )
        sign = np.where(reversed_input, -1.0, 1.0)
        eta_oriented = sign * eta
        m_out = order.size
        c = np.bincount(edge_of_input, w * np.cos(eta_oriented), minlength=m_out)
        s = np.bincount(edge_of_input, w * np.sin(eta_oriented), minlength=m_out)
        g_weight = np.bincount(edge_of_input, w, minlength=m_out)
        resultant = np.hypot(c, s) / g_weight
        # Singletons keep their value bit for bit; merged pairs get the circular mean.
        g_eta = eta[first_sorted].copy()
        g_eta[multi] = wrap(np.arctan2(s[multi], c[multi]))
        g_weight[counts_sorted == 1] = w[first_sorted[counts_sorted == 1]]
        dev = np.abs(wrap(eta_oriented - g_eta[edge_of_input]))
        spread = np.zeros(m_out)
        np.maximum.at(spread, edge_of_input, dev)
        bad = multi[resultant[multi] < config.duplicate_min_resultant]
        if bad.size:
            e = int(bad[0])
            members = np.flatnonzero(edge_of_input == e)
            raise DegenerateInputError(
                f"{src}: the {members.size} edges of the pair {cameras[g_source[e]]!r} - "
                f"{cameras[g_target[e]]!r} ("
                + ", ".join(records.edge_label(int(k)).split(" (")[0] for k in members)
                + ") cancel out: their weighted circular mean is undefined "
                f"(resultant length {resultant[e]:.3g}); remove the wrong ones"
            )
        # One note per merged pair: a short loop over the merged pairs only.
        members_of = np.argsort(edge_of_input, kind="stable")
        starts = np.concatenate([[0], np.cumsum(np.bincount(edge_of_input, minlength=m_out))])
        for e in multi:
            e = int(e)
            members = members_of[starts[e] : starts[e + 1]]
            a, b = cameras[g_source[e]], cameras[g_target[e]]
            labels = [records.edge_label(int(k)).split(" (")[0] for k in members]
            rev = [labels[j] for j, k in enumerate(members) if reversed_input[k]]
            shown = [
                f"{lab} reversed" if reversed_input[k] else lab
                for lab, k in zip(labels, members, strict=True)
            ]
            spread_deg = float(np.rad2deg(spread[e]))
            level = "warning" if spread_deg > config.duplicate_spread_warn_deg else "info"
            msg = (
                f"merged {members.size} edges of the pair {a!r} - {b!r} ("
                + ", ".join(shown)
                + f") into one edge {a!r} -> {b!r}: eta_rad {g_eta[e]:.6g} (weighted "
                + ("circular mean, reversed edges negated" if rev else "circular mean")
                + f"), weight {g_weight[e]:.6g} (sum); spread {spread_deg:.3g} deg"
            )
            if level == "warning":
                msg += (
                    f" > {config.duplicate_spread_warn_deg:g} deg: the measurements "
                    "disagree, check this pair"
                )
            notes.append(
                MeasurementNote(
                    kind="merged_reversed" if rev else "merged_duplicate",
                    message=msg,
                    level=level,
                    input_edges=tuple(int(k) for k in members),
                    cameras=(a, b),
                )
            )

    degree = np.bincount(g_source, minlength=num_cameras) + np.bincount(
        g_target, minlength=num_cameras
    )
    isolated = tuple(cameras[k] for k in np.flatnonzero(degree == 0))
    if isolated:
        notes.append(
            MeasurementNote(
                kind="isolated_cameras",
                message=f"{len(isolated)} camera(s) without any edge, not connected to the "
                f"others: {_listing(isolated)}",
                level="warning",
                cameras=isolated,
            )
        )

    graph = MeasurementGraph(
        camera_ids=tuple(cameras),
        source=g_source.astype(np.int32),
        target=g_target.astype(np.int32),
        eta_rad=np.ascontiguousarray(g_eta, dtype=np.float64),
        weight=np.ascontiguousarray(g_weight, dtype=np.float64),
        anchor=int(anchor_index),
    )
    for note in notes:
        (logger.warning if note.level == "warning" else logger.debug)("%s: %s", src, note)
    logger.info(
        "%s: %d cameras, %d edges (%d input edges, %d pairs merged), anchor %r",
        src,
        graph.num_cameras,
        graph.num_edges,
        m_in,
        num_merged,
        cameras[anchor_index],
    )
    info = GraphBuildInfo(
        notes=tuple(notes),
        edge_of_input=edge_of_input.astype(np.int64),
        reversed_input=reversed_input,
        num_input_edges=m_in,
        num_merged_pairs=num_merged,
        isolated_cameras=isolated,
    )
    return graph, info


def records_from_graph(graph: MeasurementGraph, source_file: str = "<graph>") -> MeasurementRecords:
    """The records of a graph (inverse of :func:`build_graph` on clean input).

    >>> g = MeasurementGraph(("a", "b"), np.array([0], np.int32), np.array([1], np.int32),
    ...     np.array([0.5]), np.array([2.0]), anchor=1)
    >>> r = records_from_graph(g)
    >>> r.cameras, r.source, r.target, r.anchor
    (('a', 'b'), ('a',), ('b',), 'b')
    """
    ids = graph.camera_ids
    return MeasurementRecords(
        cameras=tuple(ids),
        source=tuple(ids[k] for k in graph.source),
        target=tuple(ids[k] for k in graph.target),
        eta_rad=np.asarray(graph.eta_rad, dtype=np.float64),
        weight=np.asarray(graph.weight, dtype=np.float64),
        anchor=ids[graph.anchor],
        source_file=source_file,
    )
