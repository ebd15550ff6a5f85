"""The work-folder files of ``camnet calibrate``: converters between the stage records
(``pipeline/stages/records.py``) and JSON, checked against ``data_schema/work_*.schema.json``.

Each file has a ``<name>_to_json`` / ``<name>_from_json`` pair (a round-trip test guards
every pair); :func:`save_work_file` validates and writes a record, :func:`load_work_file`
reads, validates and converts one (``InputError`` naming the stage to rerun when the
file is missing). ``from_json`` refuses content that does not validate (``SchemaError``
naming the file and the key path).

Floats that are not finite (an isolated camera's yaw) are written as ``null``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io.results import validate_records
from pipeline.so2.types import NetworkEstimate
from pipeline.stages.records import (
    CameraFeatures,
    DroppedPair,
    EdgesOutput,
    EstimateOutput,
    FeaturesOutput,
    KeptEdge,
    MatchedPair,
    PairGeometry,
    PairsOutput,
    RefinedCamera,
    RefinedComponent,
    RefineGround,
    RefineOutput,
    RefineTracks,
    RunInputs,
    TwoViewOutput,
)

__all__ = [
    "WORK_FILES",
    "edges_from_json",
    "edges_to_json",
    "estimate_from_json",
    "estimate_to_json",
    "features_from_json",
    "features_to_json",
    "inputs_from_json",
    "inputs_to_json",
    "load_work_file",
    "pairs_from_json",
    "pairs_to_json",
    "refine_from_json",
    "refine_to_json",
    "save_work_file",
    "two_view_from_json",
    "two_view_to_json",
]


#: The record lists of each file, validated one compiled check per record (fast).
_RECORD_KEYS = {
    "inputs": (),
    "features": ("cameras",),
    "pairs": ("pairs",),
    "two_view": ("pairs",),
    "edges": ("kept", "dropped"),
    "estimate": ("cameras", "edges"),
    "refine": ("cameras",),
}


def _check(data: Any, name: str, source: str) -> None:
    """Validate against ``data_schema/work_<name>.schema.json`` (SchemaError naming ``source``)."""
    validate_records(data, f"work_{name}", source, _RECORD_KEYS[name])


def _record(obj) -> dict:
    """A flat record as a dict, optional fields that are None left out."""
    return {k: v for k, v in dataclasses.asdict(obj).items() if v is not None}


def _make(cls, d: dict):
    return cls(**d)


# --- inputs.json ------------------------------------------------------------------------


def inputs_to_json(inputs: RunInputs) -> dict:
    return dataclasses.asdict(inputs)


def inputs_from_json(data: Any, source: str = "inputs.json") -> RunInputs:
    _check(data, "inputs", source)
    return RunInputs(**data)


# --- features.json ----------------------------------------------------------------------


def features_to_json(features: FeaturesOutput) -> dict:
    return {
        "cameras": [_record(c) for c in features.cameras],
        "images_without_camera": list(features.images_without_camera),
    }


def features_from_json(data: Any, source: str = "features.json") -> FeaturesOutput:
    _check(data, "features", source)
    return FeaturesOutput(
        cameras=tuple(_make(CameraFeatures, c) for c in data["cameras"]),
        images_without_camera=tuple(data["images_without_camera"]),
    )


# --- pairs.json -------------------------------------------------------------------------


def pairs_to_json(pairs: PairsOutput) -> dict:
    return {"method": pairs.method, "pairs": [dataclasses.asdict(p) for p in pairs.pairs]}


def pairs_from_json(data: Any, source: str = "pairs.json") -> PairsOutput:
    _check(data, "pairs", source)
    return PairsOutput(data["method"], tuple(_make(MatchedPair, p) for p in data["pairs"]))


# --- two_view.json ----------------------------------------------------------------------


def _geometry_to_json(p: PairGeometry) -> dict:
    d = _record(p)
    if p.R_u_from_v is not None:
        d["R_u_from_v"] = [list(r) for r in p.R_u_from_v]
    if p.t_u_from_v is not None:
        d["t_u_from_v"] = list(p.t_u_from_v)
    if p.yaw_profile_dchi2 is not None:
        d["yaw_profile_dchi2"] = list(p.yaw_profile_dchi2)
    return d


def _geometry_from_json(d: dict) -> PairGeometry:
    d = dict(d)
    if d.get("R_u_from_v") is not None:
        d["R_u_from_v"] = tuple(tuple(float(x) for x in r) for r in d["R_u_from_v"])
    if d.get("t_u_from_v") is not None:
        d["t_u_from_v"] = tuple(float(x) for x in d["t_u_from_v"])
    if d.get("yaw_profile_dchi2") is not None:
        d["yaw_profile_dchi2"] = tuple(float(x) for x in d["yaw_profile_dchi2"])
    return PairGeometry(**d)


def two_view_to_json(two_view: TwoViewOutput) -> dict:
    return {"route": two_view.route, "pairs": [_geometry_to_json(p) for p in two_view.pairs]}


def two_view_from_json(data: Any, source: str = "two_view.json") -> TwoViewOutput:
    _check(data, "two_view", source)
    return TwoViewOutput(data["route"], tuple(_geometry_from_json(p) for p in data["pairs"]))


# --- edges.json -------------------------------------------------------------------------


def edges_to_json(edges: EdgesOutput) -> dict:
    return {
        "kept": [dataclasses.asdict(k) for k in edges.kept],
        "dropped": [_record(d) for d in edges.dropped],
        "num_cycles": edges.num_cycles,
        "error_floor_rad": edges.error_floor_rad,
    }


def edges_from_json(data: Any, source: str = "edges.json") -> EdgesOutput:
    _check(data, "edges", source)
    return EdgesOutput(
        kept=tuple(_make(KeptEdge, k) for k in data["kept"]),
        dropped=tuple(_make(DroppedPair, d) for d in data["dropped"]),
        num_cycles=data["num_cycles"],
        error_floor_rad=float(data.get("error_floor_rad", 0.0)),
    )


# --- estimate.json ----------------------------------------------------------------------


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def estimate_to_json(est: EstimateOutput) -> dict:
    g, net = est.graph, est.network
    std = net.yaw_std_rad
    cams = [
        {
            "id": g.camera_ids[i],
            "yaw_rad": _finite(net.yaw_rad[i]),
            "yaw_sigma_rad": None if std is None else _finite(std[i]),
            "component": int(net.component[i]),
            "so2_status": str(net.status[i]),
            "status": est.camera_status[i],
            "reason": est.camera_reason[i],
        }
        for i in range(g.num_cameras)
    ]
    edges = [
        {
            **dataclasses.asdict(k),
            "weight": float(g.weight[e]),
            "k": int(net.k[e]),
            "residual_rad": float(net.residual_rad[e]),
        }
        for e, k in enumerate(est.kept)
    ]
    components = [
        {
            "id": c,
            "anchor": g.camera_ids[int(net.component_anchor[c])],
            "variance_factor": est.variance_factor[c],
        }
        for c in range(net.num_components)
    ]
    return {
        "method": net.method,
        "anchor": g.camera_ids[g.anchor],
        "yaw_std_computed": std is not None,
        "cameras": cams,
        "edges": edges,
        "components": components,
        "dropped_edges": [_record(d) for d in est.dropped],
        "notes": list(est.notes),
        "timing_s": {k: float(v) for k, v in net.timing_s.items()},
    }


def estimate_from_json(data: Any, source: str = "estimate.json") -> EstimateOutput:
    _check(data, "estimate", source)
    cams, edges = data["cameras"], data["edges"]
    ids = tuple(c["id"] for c in cams)
    nan = float("nan")
    kept_names = {f.name for f in dataclasses.fields(KeptEdge)}
    kept = tuple(KeptEdge(**{k: v for k, v in e.items() if k in kept_names}) for e in edges)
    graph = MeasurementGraph(
        camera_ids=ids,
        source=np.array([e["a"] for e in edges], np.int32),
        target=np.array([e["b"] for e in edges], np.int32),
        eta_rad=np.array([e["eta_rad"] for e in edges], np.float64),
        weight=np.array([e["weight"] for e in edges], np.float64),
        anchor=ids.index(data["anchor"]),
    )

    def arr(key):
        return np.array([nan if c[key] is None else c[key] for c in cams], np.float64)

    network = NetworkEstimate(
        yaw_rad=arr("yaw_rad"),
        yaw_std_rad=arr("yaw_sigma_rad") if data["yaw_std_computed"] else None,
        component=np.array([c["component"] for c in cams], np.int32),
        status=tuple(c["so2_status"] for c in cams),
        component_anchor=np.array([ids.index(c["anchor"]) for c in data["components"]], np.int64),
        k=np.array([e["k"] for e in edges], np.int64),
        residual_rad=np.array([e["residual_rad"] for e in edges], np.float64),
        method=data["method"],
        infos=(),
        timing_s=dict(data["timing_s"]),
    )
    return EstimateOutput(
        graph=graph,
        network=network,
        variance_factor=tuple(c["variance_factor"] for c in data["components"]),
        kept=kept,
        dropped=tuple(_make(DroppedPair, d) for d in data["dropped_edges"]),
        camera_status=tuple(c["status"] for c in cams),
        camera_reason=tuple(c["reason"] for c in cams),
        notes=tuple(data["notes"]),
    )


# --- refine.json ------------------------------------------------------------------------


def refine_to_json(ref: RefineOutput) -> dict:
    cams = []
    for c in ref.cameras:
        d = dataclasses.asdict(c)
        d["position_m"] = None if c.position_m is None else list(c.position_m)
        d["gravity_refined"] = None if c.gravity_refined is None else list(c.gravity_refined)
        cams.append(d)
    comps = []
    for c in ref.components:
        d = dataclasses.asdict(c)
        d["notes"] = list(c.notes)
        comps.append(d)
    return {
        "method": ref.method,
        "positions_metric": ref.positions_metric,
        "reason": ref.reason,
        "key": ref.key,
        "colmap": ref.colmap,
        "tracks": None if ref.tracks is None else dataclasses.asdict(ref.tracks),
        "cameras": cams,
        "components": comps,
    }


def refine_from_json(data: Any, source: str = "refine.json") -> RefineOutput:
    _check(data, "refine", source)
    cams = tuple(
        RefinedCamera(
            **{
                **c,
                "position_m": None
                if c["position_m"] is None
                else tuple(float(x) for x in c["position_m"]),
                "gravity_refined": None
                if c.get("gravity_refined") is None
                else tuple(float(x) for x in c["gravity_refined"]),
            }
        )
        for c in data["cameras"]
    )
    comps = tuple(
        RefinedComponent(
            **{
                **c,
                "notes": tuple(c["notes"]),
                "ground": None if c["ground"] is None else RefineGround(**c["ground"]),
            }
        )
        for c in data["components"]
    )
    return RefineOutput(
        method=data["method"],
        positions_metric=data["positions_metric"],
        cameras=cams,
        components=comps,
        tracks=None if data["tracks"] is None else RefineTracks(**data["tracks"]),
        colmap=data["colmap"],
        reason=data["reason"],
        key=data["key"],
    )


# --- the files ------------------------------------------------------------------------

#: Work-folder file name -> (record type, to_json, from_json, schema name).
WORK_FILES = {
    "inputs": (RunInputs, inputs_to_json, inputs_from_json),
    "features": (FeaturesOutput, features_to_json, features_from_json),
    "pairs": (PairsOutput, pairs_to_json, pairs_from_json),
    "two_view": (TwoViewOutput, two_view_to_json, two_view_from_json),
    "edges": (EdgesOutput, edges_to_json, edges_from_json),
    "estimate": (EstimateOutput, estimate_to_json, estimate_from_json),
    "refine": (RefineOutput, refine_to_json, refine_from_json),
}
_NAME_OF = {cls: name for name, (cls, _, _) in WORK_FILES.items()}


def save_work_file(workdir, record) -> None:
    """Validate ``record`` (one of the records above) and write ``OUT/<name>.json``."""
    name = _NAME_OF[type(record)]
    data = WORK_FILES[name][1](record)
    _check(data, name, str(workdir.path(name)))  # a SchemaError here is a bug
    workdir.save_json(name, data)


def load_work_file(workdir, name: str):
    """Read, validate and convert ``OUT/<name>.json`` (e.g. ``"two_view"``)."""
    return WORK_FILES[name][2](workdir.load_json(name), str(workdir.path(name)))
