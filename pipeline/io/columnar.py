"""The columnar form of measurements and results: NumPy ``.npz`` archives.

Beside ``measurements.json``/``.csv`` and ``result.json`` (which stay the reference
forms), ``camnet estimate`` reads ``MEASUREMENTS.npz`` and writes ``--out RESULT.npz``:
one array per field instead of one JSON object per record, so a 10^6-camera network is
read and written without a Python object per camera or edge. The arrays, their dtypes
and units are described in ``data_schema/columnar.md``; the non-tabular part of a result
(method, components, metrics, timings, config, notes, dropped edges) is one JSON text
(``meta``) validated against ``data_schema/result.schema.json`` with the record lists
empty, so the JSON Schema stays the one source of the field names and meanings.

Why ``.npz`` and not Parquet: measured here (CPU time, one process) on 10^6 camera ids
and 2 x 10^6 edges (source, target, eta_rad, weight), ``np.savez`` 0.31 s and
``np.load`` 0.27 s; pyarrow's Parquet (uncompressed) 1.13 s to write and 0.76 s to read,
plus 0.12 s to import pyarrow, a ~100 MB dependency. NumPy is already a dependency.
Archives are read with ``allow_pickle=False``: no code runs from a file.

Checks on reading are per column (vectorised), each a one-line error naming the file
and the array (and the first bad index); the values of measurements are then checked by
:func:`pipeline.graph.build.build_graph` as for every other form.
"""

from __future__ import annotations

import dataclasses
import io
import math
import zipfile
from pathlib import Path

import numpy as np

from pipeline.errors import InputError, SchemaError
from pipeline.graph.build import IdsByIndex, MeasurementRecords
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io import json_codec
from pipeline.io.results import (
    SCHEMA_VERSION,
    CameraColumns,
    CameraResult,
    ComponentSummary,
    DroppedEdge,
    EdgeColumns,
    EdgeResult,
    ResultMetrics,
    YawResult,
    atomic_write_bytes,
    check_columns,
    result_to_json,
)
from pipeline.io.schema import validate

__all__ = [
    "MEASUREMENTS_FORMAT",
    "RESULT_FORMAT",
    "load_result_npz",
    "read_measurements_npz",
    "write_measurements_npz",
    "write_result_npz",
]

#: The ``format`` array of each kind of archive.
MEASUREMENTS_FORMAT = "camnet.measurements"
RESULT_FORMAT = "camnet.result"


def _save(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def _load(path: Path, what: str, kind: str) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputError(f"{path}: {what} file not found") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npz archive ({exc})") from None
    fmt = arrays.get("format")
    if fmt is None or fmt.shape != () or str(fmt) != kind:
        raise SchemaError(
            f"{path}: at format: expected the string {kind!r} (a camnet {what} archive), "
            f"got {None if fmt is None else fmt.tolist()!r}"
        )
    return arrays


def _column(arrays, name: str, kinds: str, source: Path, length: int | None = None):
    """The 1-D array ``name`` with a dtype kind in ``kinds`` (``"iu"``, ``"f"``, ``"U"``)."""
    if name not in arrays:
        raise SchemaError(f"{source}: at {name}: missing array")
    a = arrays[name]
    if a.ndim != 1:
        raise SchemaError(f"{source}: at {name}: expected a 1-D array, got shape {a.shape}")
    if a.dtype.kind not in kinds:
        names = {"i": "integer", "u": "integer", "f": "float", "U": "string", "b": "bool"}
        want = " or ".join(dict.fromkeys(names[k] for k in kinds))
        raise SchemaError(f"{source}: at {name}: expected {want} values, got dtype {a.dtype}")
    if length is not None and a.shape[0] != length:
        raise SchemaError(
            f"{source}: at {name}: {a.shape[0]} values, expected {length} (one per row)"
        )
    return a


def _scalar_str(arrays, name: str, source: Path) -> str | None:
    if name not in arrays:
        return None
    a = arrays[name]
    if a.shape != () or a.dtype.kind != "U" or not str(a):
        raise SchemaError(f"{source}: at {name}: expected a non-empty string")
    return str(a)


def _unknown(arrays, allowed: set[str], source: Path) -> None:
    extra = sorted(set(arrays) - allowed)
    if extra:
        raise SchemaError(
            f"{source}: at {extra[0]}: unknown array; allowed arrays: {', '.join(sorted(allowed))}"
        )


# --- measurements ------------------------------------------------------------------------

_MEAS_ARRAYS = {"format", "cameras", "anchor", "source", "target", "eta_rad", "eta_deg", "weight"}


def write_measurements_npz(path: str | Path, graph: MeasurementGraph) -> Path:
    """Write ``graph`` as a measurements archive (``data_schema/columnar.md``); atomic."""
    path = Path(path)
    if not (np.isfinite(graph.eta_rad).all() and np.isfinite(graph.weight).all()):
        raise InputError(f"{path}: refusing to write a non-finite angle or weight")
    arrays = {
        "format": np.array(MEASUREMENTS_FORMAT),
        "cameras": np.array(graph.camera_ids, dtype=str),
        "anchor": np.array(graph.camera_ids[graph.anchor]),
        "source": np.asarray(graph.source, dtype=np.int32 if graph.num_cameras < 2**31 else None),
        "target": np.asarray(graph.target, dtype=np.int32 if graph.num_cameras < 2**31 else None),
        "eta_rad": np.asarray(graph.eta_rad, dtype=np.float64),
        "weight": np.asarray(graph.weight, dtype=np.float64),
    }
    return _save(path, arrays)


def read_measurements_npz(path: str | Path) -> MeasurementRecords:
    """Unchecked records from a measurements archive (values checked by ``build_graph``).

    Raises
    ------
    InputError
        Missing file, not an ``.npz`` archive.
    SchemaError
        A missing, unknown or mistyped array, arrays of different lengths, an index
        outside the camera list, an empty or repeated camera id; naming the array.
    """
    path = Path(path)
    a = _load(path, "measurements", MEASUREMENTS_FORMAT)
    _unknown(a, _MEAS_ARRAYS, path)
    cams = _column(a, "cameras", "U", path)
    empty = np.flatnonzero(np.char.str_len(cams) == 0)
    if empty.size:
        raise SchemaError(f"{path}: at cameras[{empty[0]}]: empty camera id")
    ids = cams.tolist()
    src = _column(a, "source", "iu", path)
    m = src.shape[0]
    tgt = _column(a, "target", "iu", path, m)
    if ("eta_rad" in a) == ("eta_deg" in a):
        what = "both eta_rad and eta_deg" if "eta_rad" in a else "no angle array"
        raise SchemaError(f"{path}: {what}; give one of eta_rad (radians) or eta_deg (degrees)")
    key = "eta_rad" if "eta_rad" in a else "eta_deg"
    eta = _column(a, key, "fiu", path, m).astype(np.float64)
    weight = (
        _column(a, "weight", "fiu", path, m).astype(np.float64) if "weight" in a else np.ones(m)
    )
    for name, idx in (("source", src), ("target", tgt)):
        bad = np.flatnonzero((idx < 0) | (idx >= len(ids)))
        if bad.size:
            raise SchemaError(
                f"{path}: at {name}[{bad[0]}]: index {int(idx[bad[0]])} is not one of the "
                f"{len(ids)} cameras (0 .. {len(ids) - 1})"
            )
    if key == "eta_deg":
        eta = np.deg2rad(eta)
    cameras = tuple(ids)
    return MeasurementRecords(
        cameras=cameras,
        source=IdsByIndex(cameras, src),
        target=IdsByIndex(cameras, tgt),
        eta_rad=eta,
        weight=weight,
        anchor=_scalar_str(a, "anchor", path),
        source_file=str(path),
        angle_key=key,
    )


# --- results -----------------------------------------------------------------------------

#: Optional float fields per record kind: NaN in the archive means "not given" (null).
_CAMERA_FLOATS = (
    "yaw_rad",
    "yaw_sigma_deg",
    "true_yaw_rad",
    "yaw_error_anchored_deg",
    "yaw_error_aligned_deg",
)
_EDGE_FLOATS = ("residual_rad", "weight", "inlier_ratio", "residual_tilt_deg", "eta_sigma_deg")
#: Optional integer fields: an int64 array plus ``<name>_null`` (bool) where some are null.
_CAMERA_INTS = ("component",)
_EDGE_INTS = ("k", "component", "inliers")


def _floats(rows, name: str) -> np.ndarray:
    return np.fromiter(
        (math.nan if (v := getattr(r, name)) is None else v for r in rows), np.float64, len(rows)
    )


def _ints(rows, name: str, prefix: str, out: dict) -> None:
    vals = [getattr(r, name) for r in rows]
    null = np.fromiter((v is None for v in vals), np.bool_, len(vals))
    if null.all() and name == "inliers":  # a front-end figure: left out when absent
        return
    out[f"{prefix}_{name}"] = np.fromiter(
        (0 if v is None else v for v in vals), np.int64, len(vals)
    )
    if null.any():
        out[f"{prefix}_{name}_null"] = null


def write_result_npz(path: str | Path, result: YawResult) -> Path:
    """Write ``result`` as a result archive (``data_schema/columnar.md``), atomically.

    The ``meta`` JSON (everything but cameras and edges) is validated against the result
    schema; finite values are checked per column.

    Raises
    ------
    SchemaError
        A non-finite value where the schema wants a number, an invalid ``meta``.
    """
    path = Path(path)
    meta = result_to_json(dataclasses.replace(result, cameras=(), edges=()))
    try:
        validate(meta, "result", str(path))
        meta_text = json_codec.dumps(meta).decode("utf-8")
    except ValueError as exc:
        raise SchemaError(f"{path}: result holds a non-finite number ({exc})") from None
    cams, edges = result.cameras, result.edges
    if isinstance(cams, CameraColumns) and isinstance(edges, EdgeColumns):
        # Column-backed records: the arrays are the archive's (no object per record).
        check_columns(result, str(path))
        arrays = {
            "format": np.array(RESULT_FORMAT),
            "schema_version": np.array(SCHEMA_VERSION),
            "meta": np.array(meta_text),
            **cams.arrays,
            **edges.arrays,
        }
        return _save(path, arrays)
    ids = np.array([c.id for c in cams], dtype=str)
    index = {c: i for i, c in enumerate(ids.tolist())}
    arrays: dict[str, np.ndarray] = {
        "format": np.array(RESULT_FORMAT),
        "schema_version": np.array(SCHEMA_VERSION),
        "meta": np.array(meta_text),
        "camera_id": ids,
        "camera_status": np.array([c.status for c in cams], dtype=str),
        "camera_reason": np.array([c.reason or "" for c in cams], dtype=str),
        "edge_source": np.fromiter((index[e.source] for e in edges), np.int64, len(edges)),
        "edge_target": np.fromiter((index[e.target] for e in edges), np.int64, len(edges)),
        "edge_eta_rad": _floats(edges, "eta_rad"),
    }
    for name in _CAMERA_FLOATS:
        arrays[f"camera_{name}"] = _floats(cams, name)
    for name in _EDGE_FLOATS:
        arrays[f"edge_{name}"] = _floats(edges, name)
    for name in _CAMERA_INTS:
        _ints(cams, name, "camera", arrays)
    for name in _EDGE_INTS:
        _ints(edges, name, "edge", arrays)
    if not np.isfinite(arrays["edge_eta_rad"]).all():
        raise SchemaError(f"{path}: result holds a non-finite edge eta_rad")
    return _save(path, arrays)


def _nullable_ints(a, name: str, n: int, path: Path) -> list:
    if name not in a:
        return [None] * n
    vals = _column(a, name, "iu", path, n).tolist()
    if f"{name}_null" in a:
        null = _column(a, f"{name}_null", "b", path, n).tolist()
        vals = [None if z else v for v, z in zip(vals, null, strict=True)]
    return vals


def _nullable_floats(a, name: str, n: int, path: Path) -> list:
    if name not in a:
        return [None] * n
    x = _column(a, name, "f", path, n)
    return [None if v != v else v for v in x.tolist()]


def load_result_npz(path: str | Path) -> YawResult:
    """Read a result archive back into a :class:`~pipeline.io.results.YawResult`.

    Raises
    ------
    InputError
        Missing file, not an ``.npz`` archive.
    SchemaError
        A missing or mistyped array, an invalid ``meta``, a bad status, an edge index
        outside the camera list.
    """
    path = Path(path)
    a = _load(path, "result", RESULT_FORMAT)
    meta_text = _scalar_str(a, "meta", path)
    if meta_text is None:
        raise SchemaError(f"{path}: at meta: missing array")
    meta = json_codec.loads(meta_text.encode("utf-8"), f"{path} (meta)")
    validate(meta, "result", f"{path} (meta)")
    ids = _column(a, "camera_id", "U", path).tolist()
    n = len(ids)
    status = _column(a, "camera_status", "U", path, n).tolist()
    reason = [r or None for r in _column(a, "camera_reason", "U", path, n).tolist()]
    cam_cols = {k: _nullable_floats(a, f"camera_{k}", n, path) for k in _CAMERA_FLOATS}
    comp = _nullable_ints(a, "camera_component", n, path)
    cameras = tuple(
        CameraResult(
            id=ids[i],
            status=status[i],
            reason=reason[i],
            component=comp[i],
            **{k: cam_cols[k][i] for k in _CAMERA_FLOATS},
        )
        for i in range(n)
    )
    src = _column(a, "edge_source", "iu", path)
    m = src.shape[0]
    tgt = _column(a, "edge_target", "iu", path, m)
    for name, idx in (("edge_source", src), ("edge_target", tgt)):
        bad = np.flatnonzero((idx < 0) | (idx >= n))
        if bad.size:
            raise SchemaError(f"{path}: at {name}[{bad[0]}]: not a camera index (0 .. {n - 1})")
    eta = _column(a, "edge_eta_rad", "f", path, m).tolist()
    e_cols = {k: _nullable_floats(a, f"edge_{k}", m, path) for k in _EDGE_FLOATS}
    e_ints = {k: _nullable_ints(a, f"edge_{k}", m, path) for k in _EDGE_INTS}
    s_ids, t_ids = [ids[i] for i in src.tolist()], [ids[i] for i in tgt.tolist()]
    edges = tuple(
        EdgeResult(
            source=s_ids[j],
            target=t_ids[j],
            eta_rad=eta[j],
            **{k: e_cols[k][j] for k in _EDGE_FLOATS},
            **{k: e_ints[k][j] for k in _EDGE_INTS},
        )
        for j in range(m)
    )
    # Status values and the rest of the records: the schema, on the rebuilt JSON form.
    probe = result_to_json(
        YawResult(method=meta["method"], anchor=meta["anchor"], cameras=cameras, edges=edges)
    )
    validate(probe, "result", str(path), fast=True)
    return YawResult(
        method=meta["method"],
        anchor=meta["anchor"],
        cameras=cameras,
        edges=edges,
        dropped_edges=tuple(DroppedEdge(**d) for d in _strip(meta.get("dropped_edges", []))),
        components=tuple(ComponentSummary(**c) for c in meta.get("components", [])),
        metrics=ResultMetrics(**meta["metrics"]),
        timing_s=dict(meta["timing_s"]),
        config=meta["config"],
        notes=tuple(meta.get("notes", [])),
        tree=meta.get("tree"),
        input=meta.get("input"),
        ground_truth=meta.get("ground_truth"),
        camnet_version=meta.get("camnet_version"),
        edges_omitted=meta.get("edges_omitted"),
    )


def _strip(rows: list) -> list:
    """Dropped-edge records without their derived ``eta_deg``."""
    return [{k: v for k, v in r.items() if k != "eta_deg"} for r in rows]
