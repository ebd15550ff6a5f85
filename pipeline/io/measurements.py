"""Read and write relative yaw measurements: ``measurements.json`` and CSV.

JSON (``data_schema/measurements.schema.json``)::

    {"cameras": ["c00", "c01", "c02"],          # optional: default order of appearance
     "anchor": "c00",                           # optional: default the first camera
     "edges": [{"source": "c00", "target": "c01", "eta_rad": 0.52, "weight": 1.0},
               {"source": "c01", "target": "c02", "eta_deg": -30.0}]}

CSV, for spreadsheets and other tools: a header line, then one edge per line::

    source,target,eta_rad,weight
    c00,c01,0.52,1.0

The columns are ``source``, ``target``, ``eta_rad`` (or ``eta_deg``) and an optional
``weight`` (an empty cell means 1), in any order; ``;`` or tab separators are accepted
when the header uses them, lines starting with ``#`` and blank lines are skipped. A CSV
has no camera list: the cameras are taken in order of appearance (source before
target), and the anchor is the first of them.

``eta`` is ``wrap(theta_source - theta_target + noise)`` (paper eq. 1, CONVENTIONS.md).
Reading validates the structure (schema); :func:`load_measurements` then checks the
values and builds the graph with :func:`pipeline.graph.build.build_graph`.
"""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path

import numpy as np

from pipeline.config import MeasurementsConfig
from pipeline.errors import InputError, SchemaError
from pipeline.graph.build import GraphBuildInfo, MeasurementRecords, build_graph
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io import columnar, json_codec
from pipeline.io.results import atomic_write_bytes, atomic_write_text
from pipeline.io.schema import load_schema, validate

__all__ = [
    "CSV_COLUMNS",
    "load_measurements",
    "measurements_from_csv_text",
    "measurements_from_json",
    "measurements_to_csv_text",
    "measurements_to_json",
    "read_measurements",
    "write_measurements",
]

logger = logging.getLogger(__name__)

#: CSV columns: required, one of the angle columns, optional.
CSV_COLUMNS = ("source", "target", "eta_rad | eta_deg", "weight")
_SUFFIXES = (".json", ".csv", ".npz")


def _edge_keys() -> frozenset:
    """The keys an edge may have: the schema's (one source, no copy here)."""
    return frozenset(load_schema("measurements")["properties"]["edges"]["items"]["properties"])


def measurements_from_json(data, source: str = "measurements.json") -> MeasurementRecords:
    """Records from parsed ``measurements.json`` content (validated against the schema).

    The whole content is checked by the schema compiled with ``fastjsonschema``
    (:func:`pipeline.io.schema.validate` with ``fast=True``; about 5 us per edge); the
    message of a failing edge comes from ``jsonschema``, except that an edge with both
    or neither of ``eta_rad``/``eta_deg`` gets a plain sentence.

    Raises
    ------
    SchemaError
        Naming the file and the key path (``edges[3].eta_rad``).
    """
    big = isinstance(data, dict) and len(data.get("edges") or ()) >= 200
    try:
        validate(data, "measurements", source, fast=big)
    except SchemaError as exc:
        raise _plain_angle_error(data, source) or exc from None
    edges = data["edges"]
    units = {"eta_deg" if "eta_deg" in e else "eta_rad" for e in edges}
    if len(units) > 1:
        first_deg = next(i for i, e in enumerate(edges) if "eta_deg" in e)
        first_rad = next(i for i, e in enumerate(edges) if "eta_rad" in e)
        raise SchemaError(
            f"{source}: edges mix eta_rad (edges[{first_rad}]) and eta_deg "
            f"(edges[{first_deg}]): use one unit for all edges"
        )
    key = units.pop() if units else "eta_rad"
    eta = np.fromiter((e[key] for e in edges), np.float64, len(edges))
    if key == "eta_deg":
        eta = np.deg2rad(eta)
    return MeasurementRecords(
        cameras=tuple(data["cameras"]) if "cameras" in data else None,
        source=tuple(e["source"] for e in edges),
        target=tuple(e["target"] for e in edges),
        eta_rad=eta,
        weight=np.fromiter((e.get("weight", 1.0) for e in edges), np.float64, len(edges)),
        anchor=data.get("anchor"),
        source_file=source,
        angle_key=key,
    )


def _plain_angle_error(data, source: str) -> SchemaError | None:
    """A sentence for the first edge with both or neither angle key (else None)."""
    if not (isinstance(data, dict) and isinstance(data.get("edges"), list)):
        return None
    keys = _edge_keys()
    for i, e in enumerate(data["edges"]):
        if not (type(e) is dict and e.keys() <= keys):
            return None
        where = f"{source}: at edges[{i}]"
        if "eta_rad" in e and "eta_deg" in e:
            return SchemaError(f"{where}: give eta_rad or eta_deg, not both")
        if "eta_rad" not in e and "eta_deg" not in e and "source" in e and "target" in e:
            return SchemaError(
                f"{where}: no angle: give eta_rad (radians, [-pi, pi]) or eta_deg (degrees)"
            )
    return None


def _parse_float(text: str, column: str, line: int, source: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise InputError(f"{source}: line {line}: {column} {text!r} is not a number") from None


def measurements_from_csv_text(text: str, source: str = "measurements.csv") -> MeasurementRecords:
    """Records from CSV text ``source,target,eta_rad[,weight]`` with a header line.

    Raises
    ------
    InputError
        No header, an unknown or missing column, a line with the wrong number of
        fields, a cell that is not a number; the message names the file and line.

    Examples
    --------
    >>> r = measurements_from_csv_text("source,target,eta_rad\\nb,a,0.5\\na,c,-1\\n")
    >>> r.cameras, r.source, r.target, r.eta_rad.tolist(), r.weight.tolist()
    (None, ('b', 'a'), ('a', 'c'), [0.5, -1.0], [1.0, 1.0])
    """
    if text.startswith("\ufeff"):  # a byte order mark from a spreadsheet
        text = text[1:]
    rows = []
    header = None
    header_line = 0
    delimiter = ","
    for lineno, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if header is None:
            if "," not in stripped:
                delimiter = ";" if ";" in stripped else ("\t" if "\t" in raw else ",")
            header = [h.strip() for h in next(csv.reader([raw], delimiter=delimiter))]
            header_line = lineno
            continue
        rows.append((lineno, raw))
    if header is None:
        raise InputError(f"{source}: empty file: no header line source,target,eta_rad[,weight]")
    allowed = ("source", "target", "eta_rad", "eta_deg", "weight")
    if len(header) >= 3 and all(_looks_numeric(h) for h in header[2:3]):
        raise InputError(
            f"{source}: line {header_line}: no header line; the first line must name the "
            "columns: source,target,eta_rad[,weight]"
        )
    for h in header:
        if h not in allowed:
            raise InputError(
                f"{source}: line {header_line}: unknown column {h!r}; allowed columns: "
                "source, target, eta_rad or eta_deg, weight"
            )
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise InputError(f"{source}: line {header_line}: column {dup!r} appears twice")
    for h in ("source", "target"):
        if h not in header:
            raise InputError(f"{source}: line {header_line}: missing column {h!r}")
    if ("eta_rad" in header) == ("eta_deg" in header):
        what = "both eta_rad and eta_deg" if "eta_rad" in header else "no angle column"
        raise InputError(
            f"{source}: line {header_line}: {what}; give one of eta_rad (radians) or "
            "eta_deg (degrees)"
        )
    key = "eta_rad" if "eta_rad" in header else "eta_deg"
    col = {h: j for j, h in enumerate(header)}
    n = len(rows)
    src, tgt = [], []
    eta = np.empty(n)
    weight = np.ones(n)
    lines = np.empty(n, dtype=np.int64)
    reader = csv.reader((raw for _, raw in rows), delimiter=delimiter)
    for k, ((lineno, _), fields) in enumerate(zip(rows, reader, strict=True)):
        if len(fields) != len(header):
            raise InputError(
                f"{source}: line {lineno}: {len(fields)} fields, the header has "
                f"{len(header)} ({delimiter.join(header)})"
            )
        s = fields[col["source"]].strip()
        t = fields[col["target"]].strip()
        for name, v in (("source", s), ("target", t)):
            if not v:
                raise InputError(f"{source}: line {lineno}: empty {name} camera id")
        src.append(s)
        tgt.append(t)
        eta[k] = _parse_float(fields[col[key]].strip(), key, lineno, source)
        if "weight" in col:
            cell = fields[col["weight"]].strip()
            if cell:
                weight[k] = _parse_float(cell, "weight", lineno, source)
        lines[k] = lineno
    if key == "eta_deg":
        eta = np.deg2rad(eta)
    return MeasurementRecords(
        cameras=None,
        source=tuple(src),
        target=tuple(tgt),
        eta_rad=eta,
        weight=weight,
        anchor=None,
        source_file=source,
        lines=lines,
        angle_key=key,
    )


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _check_suffix(path: Path, flag: str = "measurements file") -> str:
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise InputError(
            f"{path}: unknown {flag} format {path.suffix or '(no suffix)'!r}; "
            f"use {' or '.join(_SUFFIXES)}"
        )
    return suffix


def read_measurements(path: str | Path) -> MeasurementRecords:
    """Parse a ``.json``, ``.csv`` or ``.npz`` measurements file into unchecked records.

    ``.npz`` is the columnar form (:mod:`pipeline.io.columnar`,
    ``data_schema/columnar.md``).

    Raises
    ------
    InputError
        Missing or unreadable file, unknown suffix, bad CSV or npz.
    SchemaError
        JSON that is not valid JSON or not valid against the schema.
    """
    path = Path(path)
    suffix = _check_suffix(path)
    if suffix == ".npz":
        return columnar.read_measurements_npz(path)
    try:
        raw = path.read_bytes()
        text = raw.decode("utf-8") if suffix == ".csv" else None
    except FileNotFoundError:
        raise InputError(f"{path}: measurements file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise InputError(f"{path}: cannot read measurements file ({reason})") from None
    if text is not None:
        return measurements_from_csv_text(text, str(path))
    return measurements_from_json(json_codec.loads(raw, str(path)), str(path))


def load_measurements(
    path: str | Path,
    config: MeasurementsConfig | None = None,
    *,
    anchor: str | None = None,
) -> tuple[MeasurementGraph, GraphBuildInfo]:
    """Read a measurements file and build the checked graph.

    Parameters
    ----------
    path : str or Path
        ``.json`` (``data_schema/measurements.schema.json``) or ``.csv``.
    config : MeasurementsConfig, optional
    anchor : str, optional
        Overrides the file's anchor.

    Returns
    -------
    graph : MeasurementGraph
    info : GraphBuildInfo
        ``info.notes``: merged duplicate/reversed edges, cameras without edges.
    """
    return build_graph(read_measurements(path), config, anchor=anchor)


def measurements_to_json(graph: MeasurementGraph, *, comment: str | None = None) -> dict:
    """The ``measurements.json`` content of ``graph`` (inverse of the reader).

    >>> g = MeasurementGraph(("a", "b"), np.array([0], np.int32), np.array([1], np.int32),
    ...                      np.array([0.25]), np.array([1.0]))
    >>> measurements_to_json(g)
    {'cameras': ['a', 'b'], 'anchor': 'a', 'edges': [{'source': 'a', 'target': 'b', \
'eta_rad': 0.25, 'weight': 1.0}]}
    """
    ids = graph.camera_ids
    data: dict = {}
    if comment is not None:
        data["comment"] = comment
    data["cameras"] = list(ids)
    data["anchor"] = ids[graph.anchor]
    data["edges"] = [
        {"source": ids[s], "target": ids[t], "eta_rad": e, "weight": w}
        for s, t, e, w in zip(
            graph.source.tolist(),
            graph.target.tolist(),
            graph.eta_rad.tolist(),
            graph.weight.tolist(),
            strict=True,
        )
    ]
    return data


def measurements_to_csv_text(graph: MeasurementGraph) -> str:
    """CSV text ``source,target,eta_rad,weight`` (floats written to round-trip exactly).

    A CSV has no camera list: cameras without edges, and an anchor that is not the
    first camera to appear, are lost (a warning is logged).
    """
    ids = graph.camera_ids
    appearing = dict.fromkeys(np.stack([graph.source, graph.target], axis=1).reshape(-1).tolist())
    if len(appearing) != graph.num_cameras:
        logger.warning(
            "CSV output drops %d camera(s) without edges", graph.num_cameras - len(appearing)
        )
    if graph.num_edges and next(iter(appearing)) != graph.anchor:
        logger.warning(
            "CSV output cannot name the anchor %r: reading it back anchors the first camera",
            ids[graph.anchor],
        )
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["source", "target", "eta_rad", "weight"])
    for s, t, e, w in zip(
        graph.source.tolist(),
        graph.target.tolist(),
        graph.eta_rad.tolist(),
        graph.weight.tolist(),
        strict=True,
    ):
        writer.writerow([ids[s], ids[t], repr(e), repr(w)])
    return out.getvalue()


def write_measurements(
    path: str | Path, graph: MeasurementGraph, *, comment: str | None = None
) -> Path:
    """Write ``graph`` as ``.json``, ``.csv`` or ``.npz`` (by suffix), atomically; returns
    the path.

    The JSON is validated against the schema before it is written; it has one edge per
    line (:func:`pipeline.io.json_codec.dumps_records`).
    """
    path = Path(path)
    suffix = _check_suffix(path)
    if suffix == ".csv":
        atomic_write_text(path, measurements_to_csv_text(graph))
        return path
    if suffix == ".npz":
        return columnar.write_measurements_npz(path, graph)
    data = measurements_to_json(graph, comment=comment)
    if not (np.isfinite(graph.eta_rad).all() and np.isfinite(graph.weight).all()):
        bad = int(np.flatnonzero(~(np.isfinite(graph.eta_rad) & np.isfinite(graph.weight)))[0])
        raise InputError(
            f"{path}: refusing to write a non-finite angle or weight: {data['edges'][bad]}"
        )
    measurements_from_json(data, str(path))
    atomic_write_bytes(path, json_codec.dumps_records(data))
    return path
