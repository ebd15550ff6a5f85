"""The result file ``result.json`` (``data_schema/result.schema.json``) and its converters.

``camnet estimate`` and ``camnet calibrate`` both write it. In memory it is a
:class:`YawResult` of frozen records (``camnet estimate``: its cameras and edges held as
columns, :class:`CameraColumns` / :class:`EdgeColumns`, which read as the same records); :func:`result_to_json` / :func:`result_from_json`
convert both ways (a round-trip test guards the pair), :func:`write_result` writes it
atomically (temporary file in the same folder, then rename) after validating it, and
:func:`load_result` reads and validates it.

Yaws follow CONVENTIONS.md: about world +z, counter-clockwise seen from above, 0 along
+x, radians in ``[-pi, pi)`` with each component's anchor at 0. Every angle is written
in radians and degrees (``yaw_rad`` and ``yaw_deg``); the degrees are derived from the
radians on writing and ignored on reading (the radians are the data).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pipeline.errors import InputError, SchemaError
from pipeline.geometry.angles import deg_half_open, wrap
from pipeline.io import json_codec
from pipeline.io.schema import validate

__all__ = [
    "CAMERA_STATUSES",
    "SCHEMA_VERSION",
    "CameraColumns",
    "CameraResult",
    "ComponentSummary",
    "DroppedEdge",
    "EdgeColumns",
    "EdgeResult",
    "ResultMetrics",
    "YawResult",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_columns",
    "dumps_records",
    "load_result",
    "os_error_message",
    "record_values",
    "result_from_json",
    "result_to_json",
    "validate_records",
    "write_result",
]

SCHEMA_VERSION = 1

#: Largest accepted difference between a ``_deg`` value and its ``_rad`` value (deg).
_DEG_TOLERANCE = 1e-6

CameraStatus = Literal["estimated", "not_connected", "no_image", "no_matches", "rejected"]
#: The values of ``cameras[].status``.
CAMERA_STATUSES = ("estimated", "not_connected", "no_image", "no_matches", "rejected")


def _deg(x: float | None) -> float | None:
    return None if x is None else math.degrees(x)


@dataclass(frozen=True)
class CameraResult:
    """One camera of the result.

    Attributes
    ----------
    id : str
    yaw_rad : float or None
        Estimated yaw in ``[-pi, pi)`` relative to the component's anchor; None when
        the camera has no estimate (front-end statuses).
    component : int or None
        Index into :attr:`YawResult.components`.
    status : {"estimated", "not_connected", "no_image", "no_matches", "rejected"}
        ``rejected``: left out by the image front end, or by the refinement when the
        points the other cameras place contradict the camera's yaw (``reason`` says).
    reason : str or None
    yaw_sigma_deg : float or None
        Standard deviation of the yaw from step C, degrees.
    true_yaw_rad : float or None
        Ground truth relative to the component anchor's true yaw, ``[-pi, pi)``.
    yaw_error_anchored_deg, yaw_error_aligned_deg : float or None
        ``wrap(yaw - true_yaw)`` in degrees, anchored / after the best offset.
    yaw_two_step_rad : float or None
        The SO(2) two-step yaw when a multi-view refinement ran (``yaw_rad`` is then the
        refined yaw where ``yaw_refined``).
    yaw_refined : bool or None
    position_m : (3,) tuple of float or None
        Optical centre in the result's world frame (CONVENTIONS.md "Positions").
    num_observations : int or None
        Track observations of the camera in the bundle adjustment.
    gravity_refined : (3,) tuple of float or None
        The gravity the adjustment estimated (unit down vector in the optical frame, as
        cameras.yaml's ``gravity``; ``refine.gravity_prior``); None where it was held.
    gravity_change_deg : float or None
        Angle between the given and the estimated gravity.
    """

    id: str
    yaw_rad: float | None
    component: int | None
    status: CameraStatus = "estimated"
    reason: str | None = None
    yaw_sigma_deg: float | None = None
    true_yaw_rad: float | None = None
    yaw_error_anchored_deg: float | None = None
    yaw_error_aligned_deg: float | None = None
    yaw_two_step_rad: float | None = None
    yaw_refined: bool | None = None
    position_m: tuple[float, float, float] | None = None
    num_observations: int | None = None
    gravity_refined: tuple[float, float, float] | None = None
    gravity_change_deg: float | None = None

    @property
    def yaw_deg(self) -> float | None:
        """``yaw_rad`` in degrees, ``[-180, 180)``."""
        return deg_half_open(self.yaw_rad)


@dataclass(frozen=True)
class EdgeResult:
    """One edge used by the estimator (one per camera pair).

    Attributes
    ----------
    source, target : str
        Camera ids of the orientation ``(s(e), t(e))``.
    eta_rad : float
        The measurement used, ``[-pi, pi)`` (paper eq. 1).
    k : int or None
        Estimated ``K_e`` (eq. 14-15); None for methods without an integer step.
    residual_rad : float or None
        ``wrap(theta_hat_s - theta_hat_t - eta_e)``.
    weight : float or None
        Weight used in step C.
    component : int or None
    inliers, inlier_ratio, residual_tilt_deg, eta_sigma_deg : optional
        Front-end quality figures of the pair.
    """

    source: str
    target: str
    eta_rad: float
    k: int | None
    residual_rad: float | None
    weight: float | None = None
    component: int | None = None
    inliers: int | None = None
    inlier_ratio: float | None = None
    residual_tilt_deg: float | None = None
    eta_sigma_deg: float | None = None


@dataclass(frozen=True)
class DroppedEdge:
    """A measurement or candidate pair that was not used, with the reason."""

    source: str
    target: str
    reason: str
    stage: str | None = None
    eta_rad: float | None = None


@dataclass(frozen=True)
class ComponentSummary:
    """A connected component of the measurement graph, estimated with its own anchor."""

    id: int
    anchor: str
    num_cameras: int
    num_edges: int
    num_cycles: int | None = None
    variance_factor: float | None = None
    certificate: dict | None = None  # pipeline.so2.certificate.KCertificate.to_json()


@dataclass(frozen=True)
class ResultMetrics:
    """Quality figures (``metrics`` in the file); None means not computed.

    ``W_rad2`` is paper eq. (3); ``theory_W_rad2`` the Sec. 5.3 value
    ``sigma^2/N sum_v R_v,anchor`` for ``noise_sigma_rad``; the yaw errors follow
    CONVENTIONS.md ("Errors against ground truth").
    """

    residual_rms_deg: float | None = None
    residual_max_deg: float | None = None
    W_rad2: float | None = None
    e_K: float | None = None
    e_K_aligned: float | None = None
    k_class_correct: bool | None = None
    theory_W_rad2: float | None = None
    noise_sigma_rad: float | None = None
    yaw_rms_anchored_deg: float | None = None
    yaw_max_anchored_deg: float | None = None
    yaw_rms_aligned_deg: float | None = None
    yaw_max_aligned_deg: float | None = None
    num_compared: int | None = None
    yaw_rms_anchored_two_step_deg: float | None = None
    yaw_rms_aligned_two_step_deg: float | None = None
    yaw_max_aligned_two_step_deg: float | None = None


# --- cameras and edges held as columns ----------------------------------------------------


def _nan_none(x: np.ndarray) -> list:
    """Python floats of ``x`` with NaN as None (NaN is "not given" in a column)."""
    return [None if v != v else v for v in x.tolist()]


def _deg_half_open_array(x: np.ndarray) -> np.ndarray:
    """:func:`~pipeline.geometry.angles.deg_half_open` per element (same floats)."""
    x = np.asarray(x, dtype=np.float64)
    outside = ~((x >= -np.pi) & (x < np.pi)) & np.isfinite(x)
    if outside.any():
        x = x.copy()
        x[outside] = wrap(x[outside])
    deg = np.degrees(x)
    deg[deg >= 180.0] = -180.0
    return deg


class _Columns(Sequence):
    """Records of a result held as one NumPy array per field (the ``.npz`` layout).

    A read-only sequence: ``len``, indexing and iteration give the records
    (:class:`CameraResult` / :class:`EdgeResult`), built on demand, so code written for
    a tuple of records works unchanged, while the writers
    (:func:`write_result`, :func:`pipeline.io.columnar.write_result_npz`) use the arrays
    directly and build no Python object per record. Optional float fields are NaN where
    not given; optional integer fields have a ``<name>_null`` bool array where some are
    not given (``data_schema/columnar.md``).
    """

    __slots__ = ("arrays", "_n")
    prefix = ""

    def __init__(self, arrays: dict[str, np.ndarray], length: int):
        self.arrays = arrays
        self._n = int(length)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return tuple(self._record(j) for j in range(*i.indices(self._n)))
        j = int(i) + self._n if int(i) < 0 else int(i)
        if not 0 <= j < self._n:
            raise IndexError(i)
        return self._record(j)

    def __eq__(self, other) -> bool:
        if isinstance(other, Sequence) and not isinstance(other, (str, bytes)):
            return len(other) == self._n and tuple(self) == tuple(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._n} records, arrays {sorted(self.arrays)})"

    def values(self, name: str) -> list:
        """Field ``name`` of every record as Python values (None where not given)."""
        key = self.prefix + name
        if key not in self.arrays:
            return [None] * self._n
        a = self.arrays[key]
        if a.dtype.kind == "f":
            return _nan_none(a)
        vals = a.tolist()
        null = self.arrays.get(key + "_null")
        if null is not None:
            vals = [None if z else v for v, z in zip(vals, null.tolist(), strict=True)]
        if a.dtype.kind == "U" and name == "reason":
            vals = [v or None for v in vals]
        return vals

    def _value(self, name: str, j: int):
        key = self.prefix + name
        a = self.arrays.get(key)
        if a is None:
            return None
        v = a[j].item()
        if a.dtype.kind == "f":
            return None if v != v else v
        null = self.arrays.get(key + "_null")
        if null is not None and bool(null[j]):
            return None
        return v


#: Float fields of the camera and edge columns (NaN = not given), in file order.
_CAMERA_FLOAT_FIELDS = (
    "yaw_rad",
    "yaw_sigma_deg",
    "true_yaw_rad",
    "yaw_error_anchored_deg",
    "yaw_error_aligned_deg",
)
_EDGE_FLOAT_FIELDS = (
    "residual_rad",
    "weight",
    "inlier_ratio",
    "residual_tilt_deg",
    "eta_sigma_deg",
)


class CameraColumns(_Columns):
    """The cameras of a result as columns (``camera_id``, ``camera_yaw_rad`` ...).

    Arrays (``data_schema/columnar.md``): ``camera_id``, ``camera_status`` and
    ``camera_reason`` (str, ``""`` = none), the float fields ``camera_yaw_rad``,
    ``camera_yaw_sigma_deg``, ``camera_true_yaw_rad``, ``camera_yaw_error_anchored_deg``,
    ``camera_yaw_error_aligned_deg`` (NaN = None) and ``camera_component`` (int64, with
    ``camera_component_null`` where some are None). The refinement's per-camera
    fields have no column (a refined result is built as records).
    """

    __slots__ = ()
    prefix = "camera_"

    def __init__(self, arrays: dict[str, np.ndarray]):
        super().__init__(arrays, arrays["camera_id"].shape[0])

    def _record(self, j: int) -> CameraResult:
        return CameraResult(
            id=str(self.arrays["camera_id"][j]),
            status=str(self.arrays["camera_status"][j]),
            reason=str(self.arrays["camera_reason"][j]) or None,
            component=self._value("component", j),
            **{k: self._value(k, j) for k in _CAMERA_FLOAT_FIELDS},
        )


class EdgeColumns(_Columns):
    """The edges of a result as columns (``edge_source``, ``edge_k`` ...).

    Arrays: ``edge_source``, ``edge_target`` (int64 indices into ``camera_id``, the
    camera ids given at construction), ``edge_eta_rad``, the float fields
    ``edge_residual_rad``, ``edge_weight``, ``edge_inlier_ratio``,
    ``edge_residual_tilt_deg``, ``edge_eta_sigma_deg`` (NaN = None), the integer fields
    ``edge_k``, ``edge_component``, ``edge_inliers`` (each with ``<name>_null`` where
    some are None; ``edge_inliers`` absent when none is given).
    """

    __slots__ = ("camera_id",)
    prefix = "edge_"

    def __init__(self, arrays: dict[str, np.ndarray], camera_id: np.ndarray):
        super().__init__(arrays, arrays["edge_source"].shape[0])
        self.camera_id = camera_id

    def values(self, name: str) -> list:
        if name in ("source", "target"):
            ids = self.camera_id
            return ids[self.arrays[f"edge_{name}"]].tolist() if self._n else []
        return super().values(name)

    def _record(self, j: int) -> EdgeResult:
        a = self.arrays
        return EdgeResult(
            source=str(self.camera_id[a["edge_source"][j]]),
            target=str(self.camera_id[a["edge_target"][j]]),
            eta_rad=float(a["edge_eta_rad"][j]),
            k=self._value("k", j),
            component=self._value("component", j),
            inliers=self._value("inliers", j),
            **{k: self._value(k, j) for k in _EDGE_FLOAT_FIELDS},
        )


def record_values(records: Sequence, name: str) -> list:
    """Field ``name`` of every record of ``records`` (a tuple of records or columns)."""
    if isinstance(records, _Columns):
        return records.values(name)
    return [getattr(r, name) for r in records]


@dataclass(frozen=True)
class YawResult:
    """The content of ``result.json``.

    Attributes
    ----------
    method : {"robust", "minimal-cycles", "tree", "fl", "spectral"}
    anchor : str
        Anchor (yaw 0) of component 0.
    cameras : tuple of CameraResult
        In input order.
    edges : tuple of EdgeResult
    dropped_edges : tuple of DroppedEdge
    components : tuple of ComponentSummary
    metrics : ResultMetrics
    timing_s : dict of str to float
        Wall time per stage, seconds.
    config : dict
        The effective config (``pipeline.config.to_mapping``).
    notes : tuple of str
    tree : str or None
    input : str or None
        Measurements file or dataset folder.
    ground_truth : str or None
    camnet_version : str or None
    positions_metric : bool or None
        Whether ``position_m`` is in metres (None: no refinement ran).
    refinement : dict or None
        What the multi-view refinement did (``refine.json`` without its cameras).
    edges_omitted : bool or None
        True when the per-edge records were left out on request
        (``camnet estimate --no-edges``): ``edges`` is then empty although the estimate
        used edges; the metrics and components still cover every edge.

    ``cameras`` and ``edges`` are tuples of records, or :class:`CameraColumns` /
    :class:`EdgeColumns` (the same records held as arrays, what ``camnet estimate``
    builds so that a 10^6-camera result needs no Python object per record).
    """

    method: str
    anchor: str
    cameras: tuple[CameraResult, ...]
    edges: tuple[EdgeResult, ...]
    dropped_edges: tuple[DroppedEdge, ...] = ()
    components: tuple[ComponentSummary, ...] = ()
    metrics: ResultMetrics = field(default_factory=ResultMetrics)
    timing_s: dict[str, float] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    tree: str | None = None
    input: str | None = None
    ground_truth: str | None = None
    camnet_version: str | None = None
    positions_metric: bool | None = None
    refinement: dict[str, Any] | None = None
    edges_omitted: bool | None = None

    def camera(self, camera_id: str) -> CameraResult:
        """The camera ``camera_id``; KeyError naming a few known ids."""
        for c in self.cameras:
            if c.id == camera_id:
                return c
        known = ", ".join(c.id for c in self.cameras[:5])
        raise KeyError(f"no camera {camera_id!r} in the result (cameras: {known}, ...)")

    @property
    def yaw_rad_by_id(self) -> dict[str, float | None]:
        """Estimated yaw (radians) of each camera, by id."""
        return {c.id: c.yaw_rad for c in self.cameras}


# --- validation of long record lists ------------------------------------------------------


def validate_records(data: Any, name: str, source: str, keys: tuple[str, ...] = ()) -> None:
    """Validate ``data`` against schema ``name``, fast enough for 10^6 records.

    The schema file is the only source: ``fastjsonschema`` compiles it and checks the
    whole content (about 5 us per record; 0.30 s for the 30 000 records of a 100 x 100
    grid's result), and ``jsonschema`` words the message of a failure, validating only
    the failing record (``source: at edges[3].k: ...``); see
    :func:`pipeline.io.schema.validate`. Below ``_FAST_MIN_RECORDS`` records in the
    lists ``keys`` ``jsonschema`` alone is faster (no compilation, ~0.05 s).

    Raises
    ------
    SchemaError
    """
    count = 0
    if isinstance(data, dict):
        count = sum(len(v) for k in keys if isinstance(v := data.get(k), list))
    validate(data, name, source, fast=count >= _FAST_MIN_RECORDS)


#: Record count from which the compiled validator pays for its compilation (measured:
#: jsonschema ~0.5 ms per record, fastjsonschema's compile of the result schema ~50 ms).
_FAST_MIN_RECORDS = 200


_RECORD_KEYS = ("cameras", "edges", "dropped_edges", "components")


def _drop_none(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


def _camera_to_json(c: CameraResult) -> dict:
    d = {
        "id": c.id,
        "yaw_rad": c.yaw_rad,
        "yaw_deg": c.yaw_deg,
        "component": c.component,
        "status": c.status,
    }
    d.update(
        _drop_none(
            {
                "reason": c.reason,
                "yaw_sigma_deg": c.yaw_sigma_deg,
                "true_yaw_rad": c.true_yaw_rad,
                "true_yaw_deg": deg_half_open(c.true_yaw_rad),
                "yaw_error_anchored_deg": c.yaw_error_anchored_deg,
                "yaw_error_aligned_deg": c.yaw_error_aligned_deg,
                "yaw_two_step_rad": c.yaw_two_step_rad,
                "yaw_two_step_deg": deg_half_open(c.yaw_two_step_rad),
                "yaw_refined": c.yaw_refined,
                "position_m": None if c.position_m is None else list(c.position_m),
                "num_observations": c.num_observations,
                "gravity_refined": None if c.gravity_refined is None else list(c.gravity_refined),
                "gravity_change_deg": c.gravity_change_deg,
            }
        )
    )
    return d


def _edge_to_json(e: EdgeResult) -> dict:
    d = {"source": e.source, "target": e.target, "eta_rad": e.eta_rad}
    d["eta_deg"] = deg_half_open(e.eta_rad)
    d.update(
        _drop_none(
            {
                "weight": e.weight,
                "component": e.component,
            }
        )
    )
    d["k"] = e.k
    d["residual_rad"] = e.residual_rad
    d["residual_deg"] = _deg(e.residual_rad)
    d.update(
        _drop_none(
            {
                "inliers": e.inliers,
                "inlier_ratio": e.inlier_ratio,
                "residual_tilt_deg": e.residual_tilt_deg,
                "eta_sigma_deg": e.eta_sigma_deg,
            }
        )
    )
    return d


def _dropped_to_json(e: DroppedEdge) -> dict:
    d = {"source": e.source, "target": e.target, "reason": e.reason}
    d.update(_drop_none({"stage": e.stage, "eta_rad": e.eta_rad}))
    if e.eta_rad is not None:
        d["eta_deg"] = deg_half_open(e.eta_rad)
    return d


def _rows(fields: list[tuple[str, list, bool]]) -> list[dict]:
    """Records from columns: ``(key, values, optional)`` in key order; an optional key is
    left out of a record where its value is None (as :func:`_drop_none`)."""
    present = [f for f in fields if not (f[2] and all(v is None for v in f[1]))]
    keys = [k for k, _, _ in present]
    rows = [dict(zip(keys, t, strict=True)) for t in zip(*(v for _, v, _ in present), strict=True)]
    for k, vals, optional in present:
        if optional and None in vals:
            for r, v in zip(rows, vals, strict=True):
                if v is None:
                    del r[k]
    return rows


def _camera_rows(cols: CameraColumns) -> list[dict]:
    """:func:`_camera_to_json` of every camera, from the columns (same keys and values)."""
    a = cols.arrays
    return _rows(
        [
            ("id", cols.values("id"), False),
            ("yaw_rad", cols.values("yaw_rad"), False),
            ("yaw_deg", _nan_none(_deg_half_open_array(a["camera_yaw_rad"])), False),
            ("component", cols.values("component"), False),
            ("status", cols.values("status"), False),
            ("reason", cols.values("reason"), True),
            ("yaw_sigma_deg", cols.values("yaw_sigma_deg"), True),
            ("true_yaw_rad", cols.values("true_yaw_rad"), True),
            (
                "true_yaw_deg",
                _nan_none(_deg_half_open_array(a["camera_true_yaw_rad"]))
                if "camera_true_yaw_rad" in a
                else [None] * len(cols),
                True,
            ),
            ("yaw_error_anchored_deg", cols.values("yaw_error_anchored_deg"), True),
            ("yaw_error_aligned_deg", cols.values("yaw_error_aligned_deg"), True),
        ]
    )


def _edge_rows(cols: EdgeColumns) -> list[dict]:
    """:func:`_edge_to_json` of every edge, from the columns (same keys and values)."""
    a = cols.arrays
    res = a.get("edge_residual_rad")
    return _rows(
        [
            ("source", cols.values("source"), False),
            ("target", cols.values("target"), False),
            ("eta_rad", a["edge_eta_rad"].tolist(), False),
            ("eta_deg", _deg_half_open_array(a["edge_eta_rad"]).tolist(), False),
            ("weight", cols.values("weight"), True),
            ("component", cols.values("component"), True),
            ("k", cols.values("k"), False),
            ("residual_rad", cols.values("residual_rad"), False),
            (
                "residual_deg",
                [None] * len(cols) if res is None else _nan_none(np.degrees(res)),
                False,
            ),
            ("inliers", cols.values("inliers"), True),
            ("inlier_ratio", cols.values("inlier_ratio"), True),
            ("residual_tilt_deg", cols.values("residual_tilt_deg"), True),
            ("eta_sigma_deg", cols.values("eta_sigma_deg"), True),
        ]
    )


def check_columns(result: YawResult, source: str) -> None:
    """The checks of the result schema on :class:`CameraColumns` / :class:`EdgeColumns`,
    one vectorised pass per array (a record-by-record validation of 3 x 10^6 records
    costs seconds; the columns' dtypes already fix the types).

    Raises
    ------
    SchemaError
        An empty camera id, an unknown status, an infinite number, a non-positive
        weight, a negative component, a non-finite ``eta_rad``; naming the first record.
    """

    def fail(where: str, i, what: str):
        raise SchemaError(f"{source}: at {where}[{int(i)}]: {what}")

    cams, edges = result.cameras, result.edges
    if isinstance(cams, CameraColumns):
        a = cams.arrays
        bad = np.flatnonzero(np.char.str_len(a["camera_id"]) == 0)
        if bad.size:
            fail("cameras", bad[0], "id: empty camera id")
        bad = np.flatnonzero(~np.isin(a["camera_status"], CAMERA_STATUSES))
        if bad.size:
            fail("cameras", bad[0], f"status: {str(a['camera_status'][bad[0]])!r} is not one "
                 f"of {', '.join(CAMERA_STATUSES)}")  # fmt: skip
        for k in _CAMERA_FLOAT_FIELDS:
            if f"camera_{k}" in a:
                bad = np.flatnonzero(np.isinf(a[f"camera_{k}"]))
                if bad.size:
                    fail("cameras", bad[0], f"{k}: not a finite number")
        bad = np.flatnonzero(a["camera_component"] < 0)
        if bad.size:
            fail("cameras", bad[0], "component: negative")
    if isinstance(edges, EdgeColumns):
        a = edges.arrays
        bad = np.flatnonzero(~np.isfinite(a["edge_eta_rad"]))
        if bad.size:
            fail("edges", bad[0], "eta_rad: not a finite number")
        for k in _EDGE_FLOAT_FIELDS:
            if f"edge_{k}" in a:
                bad = np.flatnonzero(np.isinf(a[f"edge_{k}"]))
                if bad.size:
                    fail("edges", bad[0], f"{k}: not a finite number")
        if "edge_weight" in a:
            bad = np.flatnonzero(a["edge_weight"] <= 0)
            if bad.size:
                fail("edges", bad[0], "weight: not positive")
        for k in ("component", "inliers"):
            if f"edge_{k}" in a:
                bad = np.flatnonzero(a[f"edge_{k}"] < 0)
                if bad.size:
                    fail("edges", bad[0], f"{k}: negative")


def result_to_json(result: YawResult) -> dict:
    """Plain-data form of ``result`` (what :func:`write_result` writes).

    Optional fields that are None are left out, except ``yaw_rad``/``yaw_deg``,
    ``component``, ``k`` and ``residual_rad``, which the schema requires (as null).
    """
    data: dict = {"schema_version": SCHEMA_VERSION}
    if result.camnet_version is not None:
        data["camnet_version"] = result.camnet_version
    data["method"] = result.method
    data["tree"] = result.tree
    data["anchor"] = result.anchor
    data.update(_drop_none({"input": result.input, "ground_truth": result.ground_truth}))
    data["components"] = [_drop_none(dataclasses.asdict(c)) for c in result.components]
    data["metrics"] = _drop_none(dataclasses.asdict(result.metrics))
    data["timing_s"] = {k: float(v) for k, v in result.timing_s.items()}
    data["notes"] = list(result.notes)
    if isinstance(result.cameras, CameraColumns):
        data["cameras"] = _camera_rows(result.cameras)
    else:
        data["cameras"] = [_camera_to_json(c) for c in result.cameras]
    if isinstance(result.edges, EdgeColumns):
        data["edges"] = _edge_rows(result.edges)
    else:
        data["edges"] = [_edge_to_json(e) for e in result.edges]
    if result.edges_omitted:
        data["edges_omitted"] = True
    data["dropped_edges"] = [_dropped_to_json(e) for e in result.dropped_edges]
    data["config"] = result.config
    data.update(
        _drop_none({"positions_metric": result.positions_metric, "refinement": result.refinement})
    )
    return data


@cache
def _field_names(cls) -> frozenset:
    return frozenset(f.name for f in dataclasses.fields(cls))


def _pick(cls, d: dict):
    """``cls`` from a validated record, dropping the derived keys (``yaw_deg`` ...)."""
    names = _field_names(cls)
    return cls(**{k: v for k, v in d.items() if k in names})


def _check_degrees(data: dict, source: str) -> None:
    """The derived ``_deg`` values must agree with the ``_rad`` ones (hand edits)."""
    pairs = (
        ("cameras", "yaw_rad", "yaw_deg"),
        ("cameras", "true_yaw_rad", "true_yaw_deg"),
        ("cameras", "yaw_two_step_rad", "yaw_two_step_deg"),
        ("edges", "eta_rad", "eta_deg"),
        ("edges", "residual_rad", "residual_deg"),
    )
    for key, rad, deg in pairs:
        for i, row in enumerate(data.get(key, [])):
            r, d = row.get(rad), row.get(deg)
            if r is None or d is None:
                if (r is None) != (d is None) and deg in row:
                    raise SchemaError(f"{source}: at {key}[{i}]: {rad} is {r}, {deg} is {d}")
                continue
            if abs(math.remainder(d - math.degrees(r), 360.0)) > _DEG_TOLERANCE:
                raise SchemaError(
                    f"{source}: at {key}[{i}]: {deg} = {d:g} disagrees with {rad} = {r:g} "
                    f"({math.degrees(r):g} deg)"
                )


def result_from_json(data: Any, source: str = "result.json") -> YawResult:
    """Build a :class:`YawResult` from parsed ``result.json`` content.

    Raises
    ------
    SchemaError
        The content does not validate against ``data_schema/result.schema.json``, or
        a ``_deg`` value disagrees with its ``_rad`` value.
    """
    validate_records(data, "result", source, _RECORD_KEYS)
    _check_degrees(data, source)
    return YawResult(
        method=data["method"],
        anchor=data["anchor"],
        cameras=tuple(_camera_from_json(c) for c in data["cameras"]),
        edges=tuple(_pick(EdgeResult, e) for e in data["edges"]),
        dropped_edges=tuple(_pick(DroppedEdge, e) for e in data.get("dropped_edges", [])),
        components=tuple(_pick(ComponentSummary, c) for c in data.get("components", [])),
        metrics=_pick(ResultMetrics, data["metrics"]),
        timing_s=dict(data["timing_s"]),
        config=data["config"],
        notes=tuple(data.get("notes", [])),
        tree=data.get("tree"),
        input=data.get("input"),
        ground_truth=data.get("ground_truth"),
        camnet_version=data.get("camnet_version"),
        positions_metric=data.get("positions_metric"),
        refinement=data.get("refinement"),
        edges_omitted=data.get("edges_omitted"),
    )


def _camera_from_json(c: dict) -> CameraResult:
    cam = _pick(CameraResult, c)
    if cam.position_m is not None:
        cam = dataclasses.replace(cam, position_m=tuple(float(x) for x in cam.position_m))
    if cam.gravity_refined is not None:
        cam = dataclasses.replace(cam, gravity_refined=tuple(float(x) for x in cam.gravity_refined))
    return cam


def dumps_records(data: dict) -> str:
    """JSON text of a mapping, with each record of a top-level list on one line.

    Readable by people and by ``git diff``, and a tenth of the size of ``indent=2``
    output for 10^6 cameras. Encoded by orjson
    (:func:`pipeline.io.json_codec.dumps_records`, which :func:`write_result` uses
    directly as bytes); ``ValueError`` on NaN or infinity.

    >>> print(dumps_records({"a": 1, "rows": [{"x": 1}, {"x": 2}], "c": {"d": []}}), end="")
    {
     "a": 1,
     "rows": [
      {"x":1},
      {"x":2}
     ],
     "c": {"d":[]}
    }
    """
    return json_codec.dumps_records(data).decode("utf-8")


def os_error_message(exc: OSError, path: str | Path | None = None) -> str:
    """One line for an OSError: the path it concerns and the system's reason.

    >>> os_error_message(OSError(28, "No space left on device"), "/out/result.json")
    '/out/result.json: No space left on device'
    """
    where = path if path is not None else exc.filename
    reason = exc.strerror or str(exc)
    return f"{os.fsdecode(where)}: {reason}" if where is not None else reason


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, flushed
    and fsynced, then ``os.replace``. Readers never see a half-written file; an
    interrupted write leaves the old file (if any) intact. Missing folders are created.

    Raises
    ------
    InputError
        On any filesystem error (a file where a folder should be, a read-only mount, a full
        disk), as one line naming the path.

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = atomic_write_bytes(Path(d) / "a.txt", b"hi")
    ...     p.read_bytes(), sorted(x.name for x in Path(d).iterdir())
    (b'hi', ['a.txt'])
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise InputError(f"cannot write {os_error_message(exc, path)}") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise InputError(f"cannot write {os_error_message(exc, path)}") from None
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_write_bytes`)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_result(path: str | Path, result: YawResult) -> Path:
    """Validate ``result`` against the schema and write it to ``path`` atomically.

    Raises
    ------
    SchemaError
        The result does not validate (a bug in the caller: e.g. NaN, unknown status).
    """
    path = Path(path)
    data = result_to_json(result)
    columns = isinstance(result.cameras, _Columns) or isinstance(result.edges, _Columns)
    if columns:
        # Column-backed records: the schema checks everything but the column records,
        # which get the vectorised checks; their floats are then known to be finite.
        validate_records(
            {**data, **{k: [] for k in ("cameras", "edges") if isinstance(
                getattr(result, k), _Columns)}},
            "result",
            str(path),
            _RECORD_KEYS,
        )  # fmt: skip
        check_columns(result, str(path))
    else:
        validate_records(data, "result", str(path), _RECORD_KEYS)
    try:
        text = json_codec.dumps_records(data, check_finite=not columns)
    except ValueError as exc:  # NaN or infinity somewhere
        raise SchemaError(f"{path}: result holds a non-finite number ({exc})") from None
    return atomic_write_bytes(path, text)


def load_result(path: str | Path) -> YawResult:
    """Read and validate ``result.json``.

    Raises
    ------
    InputError
        Missing or unreadable file.
    SchemaError
        Not JSON, or not valid against the schema.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: result file not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read result file ({exc.strerror})") from None
    return result_from_json(json_codec.loads(raw, str(path)), str(path))
