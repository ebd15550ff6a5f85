"""Read and write ``cameras.yaml``: what a user with real cameras knows (no yaw).

File layout (``data_schema/cameras.schema.json``)::

    anchor: cam_00                # optional; default: the first camera
    cameras:
      - id: cam_00
        image: images/cam_00.png  # relative to the folder of cameras.yaml
        intrinsics: {fx: 500.0, fy: 500.0, cx: 319.5, cy: 239.5, width: 640, height: 480}
        distortion: [k1, k2, p1, p2, k3]  # optional, OpenCV order
        gravity: [0.0, 0.966, 0.259]      # unit down vector, optical frame
        # or instead of gravity:  tilt_deg: 15.0, roll_deg: 0.0
        gravity_sigma_deg: 0.5            # optional, default 0 (exact)
        focal_sigma_percent: 1.0          # optional, default two_view.focal_sigma_percent
        height_m: 3.0                     # optional

Loading validates the schema first, then the values: every number finite (NaN and
infinity refused in tilt, roll, gravity sigma, distortion, height and intrinsics), the
gravity vector (zero, far from unit length, or along the optical axis), the gravity
sigma (``[0, MAX_GRAVITY_SIGMA_DEG]``), the focal-length sigma, the focal length, duplicate ids, two cameras
sharing one image, an unknown anchor. Every error names the file and camera.
Frames and signs: CONVENTIONS.md ("Camera frame and pixels", "Poses").
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np
import yaml

from pipeline.errors import DegenerateInputError, InputError, SchemaError
from pipeline.geometry.gravity import (
    down_from_level_from_cam,
    level_from_cam_from_down,
    level_from_cam_from_tilt_roll,
)
from pipeline.io.schema import validate
from pipeline.io.yaml_file import load_yaml_file
from pipeline.scene.cameras import Camera, CameraIntrinsics, CameraSet

__all__ = [
    "GRAVITY_NORM_TOLERANCE",
    "MAX_GRAVITY_SIGMA_DEG",
    "MAX_HFOV_DEG",
    "MIN_HFOV_DEG",
    "cameras_from_mapping",
    "cameras_to_mapping",
    "load_cameras",
    "make_camera",
    "resolve_path",
    "write_cameras",
]

logger = logging.getLogger(__name__)

#: A gravity vector whose norm differs from 1 by less than this is normalised (with a
#: warning); a larger difference means the vector is not a direction and is refused.
GRAVITY_NORM_TOLERANCE = 0.05

#: Field-of-view range a pinhole model can describe sensibly; a focal length giving a
#: horizontal or vertical field of view outside it is refused as a unit mistake.
MIN_HFOV_DEG = 0.5
MAX_HFOV_DEG = 170.0

#: Largest gravity sigma accepted: beyond it the gravity input carries no information.
MAX_GRAVITY_SIGMA_DEG = 45.0

#: Largest focal-length sigma accepted, percent: beyond it the intrinsics are not known.
MAX_FOCAL_SIGMA_PERCENT = 50.0

_DISTORTION_LENGTHS = (4, 5, 8, 12, 14)


def _check_numbers(entry: dict, where: str) -> None:
    """InputError naming the camera and key of the first non-finite or out-of-range number."""
    for key in ("tilt_deg", "roll_deg", "gravity_sigma_deg", "focal_sigma_percent", "height_m"):
        v = entry.get(key)
        if v is not None and not math.isfinite(float(v)):
            raise InputError(f"{where}: {key} = {v!r} is not a finite number")
    for i, v in enumerate(entry.get("distortion", ())):
        if not math.isfinite(float(v)):
            raise InputError(
                f"{where}: distortion[{i}] = {v!r} is not a finite number "
                "(OpenCV order k1 k2 p1 p2 [k3 ...])"
            )
    for key, v in entry.get("intrinsics", {}).items():
        if isinstance(v, float) and not math.isfinite(v):
            raise InputError(f"{where}: intrinsics.{key} = {v!r} is not a finite number")
    sigma = float(entry.get("gravity_sigma_deg", 0.0))
    if not 0.0 <= sigma <= MAX_GRAVITY_SIGMA_DEG:
        raise InputError(
            f"{where}: gravity_sigma_deg = {sigma!r} is out of range: expected "
            f"[0, {MAX_GRAVITY_SIGMA_DEG:g}] deg"
        )
    f = entry.get("focal_sigma_percent")
    if f is not None and not 0.0 <= float(f) <= MAX_FOCAL_SIGMA_PERCENT:
        raise InputError(
            f"{where}: focal_sigma_percent = {f!r} is out of range: expected "
            f"[0, {MAX_FOCAL_SIGMA_PERCENT:g}] percent"
        )
    h = entry.get("height_m")
    if h is not None and not float(h) > 0.0:
        raise InputError(f"{where}: height_m = {h!r} must be positive (metres above the ground)")


def resolve_path(image: str | Path) -> Path:
    """``image`` resolved through symlinks; a symlink loop stays as given (absolute).

    The features stage then reports the unreadable image for its camera, as for any
    other unreadable file, instead of a traceback here.
    """
    try:
        return Path(image).resolve()
    except (OSError, RuntimeError):  # RuntimeError: "Symlink loop" (Python < 3.13)
        return Path(os.path.abspath(image))


def make_camera(
    camera_id: str,
    image: str | Path,
    intrinsics: CameraIntrinsics,
    *,
    down_cam=None,
    tilt_rad: float | None = None,
    roll_rad: float | None = None,
    distortion=(),
    gravity_sigma_rad: float = 0.0,
    height_m: float | None = None,
    focal_sigma_rel: float | None = None,
) -> Camera:
    """Build a checked ``Camera`` from a down vector or from tilt and roll.

    Parameters
    ----------
    camera_id : str
    image : str or Path
        The image file (kept as given).
    intrinsics : CameraIntrinsics
    down_cam : (3,) array_like, optional
        Unit down vector in optical coordinates. Give it or ``tilt_rad``/``roll_rad``.
    tilt_rad, roll_rad : float, optional
        ``G = Ry(tilt) C0 Rz(roll)`` (CONVENTIONS.md), radians.
    distortion : sequence of float
        OpenCV order; empty for none.
    gravity_sigma_rad : float
    height_m : float, optional
    focal_sigma_rel : float, optional
        Relative sigma of the focal lengths (0.02: 2 %); None: not stated.

    Returns
    -------
    Camera

    Raises
    ------
    InputError
        Neither or both gravity forms given, or a bad value.
    DegenerateInputError
        The optical axis is (almost) vertical.
    """
    if (down_cam is None) == (tilt_rad is None or roll_rad is None):
        raise InputError(f"camera {camera_id!r}: give either down_cam or tilt_rad and roll_rad")
    if down_cam is not None:
        down = np.asarray(down_cam, dtype=np.float64).reshape(3)
        G = level_from_cam_from_down(down)
    else:
        G = level_from_cam_from_tilt_roll(tilt_rad, roll_rad)
        down = down_from_level_from_cam(G)
    return Camera(
        id=camera_id,
        image=Path(image),
        intrinsics=intrinsics,
        distortion=tuple(float(k) for k in distortion),
        down_cam=down,
        R_level_from_cam=G,
        gravity_sigma_rad=float(gravity_sigma_rad),
        height_m=None if height_m is None else float(height_m),
        focal_sigma_rel=None if focal_sigma_rel is None else float(focal_sigma_rel),
    )


def _check_intrinsics(k: CameraIntrinsics, where: str) -> None:
    for name, size, focal in (("fx", k.width, k.fx), ("fy", k.height, k.fy)):
        if not math.isfinite(focal) or focal <= 0.0:
            raise InputError(f"{where}: intrinsics.{name} must be positive, got {focal!r}")
        fov_deg = math.degrees(2.0 * math.atan(size / (2.0 * focal)))
        if not MIN_HFOV_DEG <= fov_deg <= MAX_HFOV_DEG:
            raise InputError(
                f"{where}: intrinsics.{name} = {focal:g} px gives a field of view of "
                f"{fov_deg:.3g} deg over {size} px; expected {MIN_HFOV_DEG}-{MAX_HFOV_DEG} deg "
                "(is the focal length in pixels?)"
            )
    for name, size, c in (("cx", k.width, k.cx), ("cy", k.height, k.cy)):
        if not (math.isfinite(c) and -0.5 <= c <= size - 0.5):
            raise InputError(
                f"{where}: intrinsics.{name} = {c!r} lies outside the image [-0.5, {size - 0.5}]"
            )


def _down_from_entry(entry: dict, where: str) -> np.ndarray | None:
    if "gravity" not in entry:
        return None
    d = np.asarray(entry["gravity"], dtype=np.float64)
    norm = float(np.linalg.norm(d))
    if not np.all(np.isfinite(d)) or norm == 0.0:
        raise InputError(f"{where}: gravity {entry['gravity']!r} is zero or not finite")
    if abs(norm - 1.0) >= GRAVITY_NORM_TOLERANCE:
        raise InputError(
            f"{where}: gravity must be a unit vector, got norm {norm:.4g} "
            f"(accepted: within {GRAVITY_NORM_TOLERANCE} of 1, then normalised)"
        )
    if abs(norm - 1.0) > 1e-9:
        logger.warning("%s: gravity norm %.6f normalised to 1", where, norm)
    # Keep a vector that is unit to rounding bit-exact, so write/load round-trips.
    return d / norm if abs(norm - 1.0) > 1e-12 else d


def _check_gravity_form(data, source: Path) -> None:
    """Name the camera whose gravity is given twice or not at all (clearer than oneOf)."""
    cams = data.get("cameras") if isinstance(data, dict) else None
    if not isinstance(cams, list):
        return
    for i, entry in enumerate(cams):
        if not isinstance(entry, dict):
            continue
        has_g = "gravity" in entry
        angles = [k for k in ("tilt_deg", "roll_deg") if k in entry]
        cid = entry.get("id", "?")
        if has_g and angles:
            raise SchemaError(
                f"{source}: at cameras[{i}] (camera {cid!r}): give either gravity or "
                f"tilt_deg and roll_deg, not both (found gravity and {', '.join(angles)})"
            )
        if not has_g and len(angles) != 2:
            missing = "roll_deg" if angles == ["tilt_deg"] else "tilt_deg" if angles else None
            detail = f"{missing} is missing" if missing else "neither is given"
            raise SchemaError(
                f"{source}: at cameras[{i}] (camera {cid!r}): gravity (unit down vector) "
                f"or tilt_deg and roll_deg is required; {detail}"
            )


def cameras_from_mapping(data, source: str | Path = "cameras.yaml") -> CameraSet:
    """Build a ``CameraSet`` from parsed ``cameras.yaml`` content.

    Parameters
    ----------
    data : dict
        Parsed YAML content.
    source : str or Path
        The file it came from: image paths are resolved against its folder, and
        error messages name it.

    Returns
    -------
    CameraSet

    Raises
    ------
    SchemaError
        The content does not validate against ``cameras.schema.json``.
    InputError, DegenerateInputError
        A bad value; the message names the file and the camera.

    Examples
    --------
    >>> cs = cameras_from_mapping({"cameras": [{"id": "a", "image": "a.png",
    ...     "intrinsics": {"fx": 500, "fy": 500, "cx": 319.5, "cy": 239.5,
    ...                    "width": 640, "height": 480},
    ...     "tilt_deg": 0.0, "roll_deg": 0.0}]}, source="/data/cameras.yaml")
    >>> cs.anchor, str(cs["a"].image), cs["a"].down_cam.tolist()
    ('a', '/data/a.png', [0.0, 1.0, 0.0])
    """
    source = Path(source)
    _check_gravity_form(data, source)
    validate(data, "cameras", str(source))
    base = source.parent
    cameras: list[Camera] = []
    seen_ids: dict[str, int] = {}
    seen_images: dict[Path, str] = {}
    for i, entry in enumerate(data["cameras"]):
        cid = entry["id"]
        where = f"{source}: camera {cid!r} (cameras[{i}])"
        if cid in seen_ids:
            raise InputError(f"{where}: id {cid!r} is used twice (also cameras[{seen_ids[cid]}])")
        seen_ids[cid] = i
        _check_numbers(entry, where)
        intr = entry["intrinsics"]
        k = CameraIntrinsics(
            fx=float(intr["fx"]),
            fy=float(intr["fy"]),
            cx=float(intr["cx"]),
            cy=float(intr["cy"]),
            width=int(intr["width"]),
            height=int(intr["height"]),
        )
        _check_intrinsics(k, where)
        distortion = tuple(float(v) for v in entry.get("distortion", ()))
        if distortion and len(distortion) not in _DISTORTION_LENGTHS:
            raise InputError(
                f"{where}: distortion has {len(distortion)} values; OpenCV takes "
                f"{', '.join(map(str, _DISTORTION_LENGTHS))}"
            )
        image = Path(entry["image"])
        image = resolve_path(image if image.is_absolute() else base / image)
        if image in seen_images:
            raise InputError(
                f"{where}: image {entry['image']!r} is also the image of camera "
                f"{seen_images[image]!r}"
            )
        seen_images[image] = cid
        sigma_deg = float(entry.get("gravity_sigma_deg", 0.0))
        try:
            down = _down_from_entry(entry, where)
            camera = make_camera(
                cid,
                image,
                k,
                down_cam=down,
                tilt_rad=None if down is not None else math.radians(entry["tilt_deg"]),
                roll_rad=None if down is not None else math.radians(entry["roll_deg"]),
                distortion=distortion,
                gravity_sigma_rad=math.radians(sigma_deg),
                height_m=entry.get("height_m"),
                focal_sigma_rel=(
                    None
                    if entry.get("focal_sigma_percent") is None
                    else float(entry["focal_sigma_percent"]) / 100.0
                ),
            )
        except DegenerateInputError as exc:
            raise DegenerateInputError(f"{where}: {exc}") from None
        cameras.append(camera)
    anchor = data.get("anchor", cameras[0].id)
    if anchor not in seen_ids:
        raise InputError(
            f"{source}: anchor {anchor!r} is not a camera id; known: {', '.join(seen_ids)}"
        )
    return CameraSet(cameras=tuple(cameras), anchor=anchor, source=source)


def load_cameras(path: str | Path) -> CameraSet:
    """Read and check ``cameras.yaml``.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    CameraSet
        Image paths resolved against the file's folder (existence is not checked
        here; the stage that reads the images reports a missing one).

    Raises
    ------
    InputError
        The file cannot be read or a value is bad (names the file and camera).
    SchemaError
        Not valid YAML, or not valid against ``data_schema/cameras.schema.json``.
    DegenerateInputError
        A camera looks (almost) straight up or down.
    """
    path = Path(path)
    return cameras_from_mapping(load_yaml_file(path, "cameras file"), source=path)


def _relative(image: Path, base: Path) -> str:
    try:
        return Path(image).resolve().relative_to(base.resolve()).as_posix()
    except ValueError:
        return str(Path(image).resolve())


def cameras_to_mapping(camera_set: CameraSet, base: str | Path) -> dict:
    """The plain-data form of ``camera_set``, image paths relative to ``base`` if inside.

    Gravity is written as the down vector (the contract), never as tilt/roll, so the
    file does not depend on the angle convention.
    """
    base = Path(base)
    entries = []
    for c in camera_set.cameras:
        k = c.intrinsics
        entry = {
            "id": c.id,
            "image": _relative(c.image, base),
            "intrinsics": {
                "fx": float(k.fx),
                "fy": float(k.fy),
                "cx": float(k.cx),
                "cy": float(k.cy),
                "width": int(k.width),
                "height": int(k.height),
            },
        }
        if c.distortion:
            entry["distortion"] = [float(v) for v in c.distortion]
        entry["gravity"] = [float(v) for v in c.down_cam]
        if c.gravity_sigma_rad:
            entry["gravity_sigma_deg"] = math.degrees(c.gravity_sigma_rad)
        if c.height_m is not None:
            entry["height_m"] = float(c.height_m)
        if c.focal_sigma_rel is not None:
            entry["focal_sigma_percent"] = 100.0 * float(c.focal_sigma_rel)
        entries.append(entry)
    return {"anchor": camera_set.anchor, "cameras": entries}


def write_cameras(path: str | Path, camera_set: CameraSet) -> Path:
    """Write ``camera_set`` to ``path`` as ``cameras.yaml`` (validated before writing).

    Image paths inside the file's folder are written relative to it. Floats keep
    full precision (YAML ``repr``), so a write/load round trip is exact.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    data = cameras_to_mapping(camera_set, path.parent)
    validate(data, "cameras", str(path))
    header = (
        "# cameras.yaml (data_schema/cameras.schema.json): what is known about each camera.\n"
        "# gravity: unit down vector in the optical frame (x right, y down, z forward).\n"
    )
    path.write_text(header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    return path
