"""Read and write ``ground_truth.yaml``: true poses and overlapping pairs (synthetic data).

File layout (``data_schema/ground_truth.schema.json``)::

    cameras:
      - id: cam_00
        yaw_deg: 30.0              # [-180, 180), about +z, CCW from above, 0 along +x
        position_m: [0.0, 0.0, 3.0]
        R_world_from_cam: [[...], [...], [...]]   # = Rz(yaw) Ry(tilt) C0 Rz(roll)
        tilt_deg: 20.0
        roll_deg: 0.0
    pairs:
      - {source: cam_00, target: cam_01, overlap: 0.62}

Loading checks, beyond the schema, that every ``R_world_from_cam`` is a rotation equal
to ``Rz(yaw) G(tilt, roll)`` (CONVENTIONS.md, "Poses"), that ids are unique, and that
pairs name known, distinct cameras once each.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml

from pipeline.errors import InputError
from pipeline.geometry.angles import deg_half_open, wrap
from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
from pipeline.geometry.rotation import rot_z
from pipeline.io.schema import validate
from pipeline.io.yaml_file import load_yaml_file
from pipeline.scene.ground_truth import GroundTruth, GroundTruthCamera, GroundTruthPair

__all__ = [
    "POSE_TOLERANCE",
    "ground_truth_camera",
    "ground_truth_from_mapping",
    "ground_truth_to_mapping",
    "load_ground_truth",
    "write_ground_truth",
]

#: Largest entry-wise difference accepted between ``R_world_from_cam`` and
#: ``Rz(yaw) G(tilt, roll)`` (and between ``R^T R`` and I) in a file.
POSE_TOLERANCE = 1e-6


def ground_truth_camera(
    camera_id: str, *, yaw_rad: float, position_m, tilt_rad: float, roll_rad: float
) -> GroundTruthCamera:
    """A ``GroundTruthCamera`` with ``R_world_from_cam = Rz(yaw) G(tilt, roll)``.

    Examples
    --------
    >>> c = ground_truth_camera("a", yaw_rad=np.pi / 2, position_m=[0, 0, 3],
    ...                         tilt_rad=0.0, roll_rad=0.0)
    >>> np.round(c.R_world_from_cam[:, 2], 12).tolist()   # the optical axis looks along +y
    [0.0, 1.0, 0.0]
    """
    yaw = wrap(float(yaw_rad))
    G = level_from_cam_from_tilt_roll(tilt_rad, roll_rad)
    return GroundTruthCamera(
        id=camera_id,
        yaw_rad=yaw,
        position_m=np.asarray(position_m, dtype=np.float64).reshape(3),
        R_world_from_cam=rot_z(yaw) @ G,
        tilt_rad=float(tilt_rad),
        roll_rad=float(roll_rad),
    )


def ground_truth_from_mapping(data, source: str | Path = "ground_truth.yaml") -> GroundTruth:
    """Build a checked ``GroundTruth`` from parsed ``ground_truth.yaml`` content.

    Raises
    ------
    SchemaError
        The content does not validate against ``ground_truth.schema.json``.
    InputError
        Inconsistent poses, duplicate ids, or a pair naming an unknown camera.
    """
    source = Path(source)
    validate(data, "ground_truth", str(source))
    cameras = []
    index: dict[str, int] = {}
    for i, e in enumerate(data["cameras"]):
        cid = e["id"]
        where = f"{source}: camera {cid!r} (cameras[{i}])"
        if cid in index:
            raise InputError(f"{where}: id {cid!r} is used twice (also cameras[{index[cid]}])")
        index[cid] = i
        yaw = math.radians(e["yaw_deg"])
        tilt = math.radians(e["tilt_deg"])
        roll = math.radians(e["roll_deg"])
        R = np.asarray(e["R_world_from_cam"], dtype=np.float64)
        if np.abs(R.T @ R - np.eye(3)).max() > POSE_TOLERANCE or np.linalg.det(R) < 0:
            raise InputError(f"{where}: R_world_from_cam is not a rotation matrix")
        expected = rot_z(yaw) @ level_from_cam_from_tilt_roll(tilt, roll)
        err = float(np.abs(R - expected).max())
        if err > POSE_TOLERANCE:
            raise InputError(
                f"{where}: R_world_from_cam differs from Rz(yaw) Ry(tilt) C0 Rz(roll) by "
                f"{err:.3g} (tolerance {POSE_TOLERANCE}); yaw/tilt/roll and R disagree"
            )
        cameras.append(
            GroundTruthCamera(
                id=cid,
                yaw_rad=wrap(yaw),
                position_m=np.asarray(e["position_m"], dtype=np.float64),
                R_world_from_cam=R,
                tilt_rad=tilt,
                roll_rad=roll,
            )
        )
    pairs = []
    seen: set[frozenset] = set()
    for j, p in enumerate(data["pairs"]):
        where = f"{source}: pairs[{j}]"
        for key in ("source", "target"):
            if p[key] not in index:
                raise InputError(
                    f"{where}: {key} {p[key]!r} is not a camera id; known: {', '.join(index)}"
                )
        if p["source"] == p["target"]:
            raise InputError(f"{where}: source and target are both {p['source']!r}")
        key = frozenset((p["source"], p["target"]))
        if key in seen:
            raise InputError(f"{where}: pair {p['source']!r}-{p['target']!r} is listed twice")
        seen.add(key)
        pairs.append(GroundTruthPair(p["source"], p["target"], float(p["overlap"])))
    return GroundTruth(cameras=tuple(cameras), pairs=tuple(pairs), source=source)


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read and check ``ground_truth.yaml``.

    Returns
    -------
    GroundTruth
        ``yaw_rad_by_id`` / ``yaw_rad(id)`` give the true yaws in radians.

    Raises
    ------
    InputError
        Unreadable file or inconsistent content (names the file and camera).
    SchemaError
        Not YAML, or not valid against ``data_schema/ground_truth.schema.json``.
    """
    path = Path(path)
    return ground_truth_from_mapping(load_yaml_file(path, "ground truth file"), source=path)


def ground_truth_to_mapping(ground_truth: GroundTruth, anchor: str | None = None) -> dict:
    """The plain-data form of ``ground_truth`` (degrees, lists)."""
    data: dict = {}
    if anchor is not None:
        data["anchor"] = anchor
    data["cameras"] = [
        {
            "id": c.id,
            "yaw_deg": deg_half_open(c.yaw_rad),
            "position_m": [float(v) for v in c.position_m],
            "R_world_from_cam": [[float(v) for v in row] for row in c.R_world_from_cam],
            "tilt_deg": float(math.degrees(c.tilt_rad)),
            "roll_deg": float(math.degrees(c.roll_rad)),
        }
        for c in ground_truth.cameras
    ]
    data["pairs"] = [
        {"source": p.source, "target": p.target, "overlap": float(p.overlap)}
        for p in ground_truth.pairs
    ]
    return data


def write_ground_truth(
    path: str | Path, ground_truth: GroundTruth, *, anchor: str | None = None
) -> Path:
    """Write ``ground_truth`` to ``path`` (validated before writing); returns ``path``."""
    path = Path(path)
    data = ground_truth_to_mapping(ground_truth, anchor=anchor)
    validate(data, "ground_truth", str(path))
    header = (
        "# ground_truth.yaml (data_schema/ground_truth.schema.json): true poses.\n"
        "# R_world_from_cam = Rz(yaw) Ry(tilt) C0 Rz(roll); world z up, ground z = 0.\n"
    )
    path.write_text(header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    return path
