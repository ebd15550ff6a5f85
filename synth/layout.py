"""Camera layouts: YAML (``data_schema/layout.schema.json``) to camera poses, seeded.

A layout gives the image format, the scene and render options, and the cameras:
either an explicit list (``cameras:``) or one generator (``generator:``) among
``grid``, ``ring``, ``line`` and ``random``. Angles follow CONVENTIONS.md: yaw about
+z counter-clockwise from above (0 looks along +x), tilt > 0 looks down, and
``R_world_from_cam = Rz(yaw) G`` with ``G = Ry(tilt) C0 Rz(roll)``.

Every number that changes a rendered dataset lives in :class:`SceneOptions`,
:class:`RenderOptions` or the layout itself; :func:`effective_layout` returns the
layout with every default filled in, which reproduces the dataset exactly.

Random draws use ``numpy.random.default_rng([seed, stream])`` with one fixed stream
per purpose (:data:`STREAM_LAYOUT`, ...), so changing, say, the image noise does not
move the cameras.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.config import apply_overrides, from_mapping, to_mapping
from pipeline.errors import ConfigError, DegenerateInputError, SchemaError
from pipeline.geometry.angles import wrap
from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
from pipeline.geometry.rotation import rot_z
from pipeline.io.schema import validate
from pipeline.io.yaml_file import load_yaml_file
from pipeline.scene.cameras import CameraIntrinsics

__all__ = [
    "STREAM_LAYOUT",
    "STREAM_NOISE",
    "STREAM_SCENE",
    "STREAM_SENSOR",
    "CameraPose",
    "Layout",
    "RenderOptions",
    "SceneOptions",
    "effective_layout",
    "intrinsics_from_image_spec",
    "layout_from_mapping",
    "load_layout",
    "option",
    "options_schema",
    "stream_rng",
]

logger = logging.getLogger(__name__)

#: Random streams, one per purpose: ``default_rng([seed, STREAM_*])``.
STREAM_LAYOUT = 1
STREAM_SCENE = 2
STREAM_NOISE = 3
STREAM_SENSOR = 4

#: Default image format: the default ``camnet demo`` network renders at 640 x 480.
DEFAULT_IMAGE = {"width": 640, "height": 480, "hfov_deg": 70.0}


def stream_rng(seed: int, stream: int) -> np.random.Generator:
    """The generator of one purpose (``STREAM_*``) for ``seed``."""
    return np.random.default_rng([int(seed), int(stream)])


def option(default, description: str, **limits):
    """A dataclass field carrying its schema description and limits in its metadata."""
    kw = {"default_factory": (lambda: default)} if isinstance(default, tuple) else {}
    if not kw:
        kw["default"] = default
    return field(metadata={"description": description, **limits}, **kw)


@dataclass(frozen=True)
class LightingOptions:
    """The sun, the ambient light and the sky: the part both scene kinds share."""

    sun_elevation_deg: float = option(55.0, "Sun elevation above the horizon, degrees.")
    sun_azimuth_deg: float = option(30.0, "Sun azimuth, degrees (0 along +x, CCW from above).")
    sun_intensity: float = option(
        1.7,
        "Sun (directional light) irradiance; a face lit at angle a gets "
        "ambient + sun_intensity cos(a) / pi.",
        minimum=0,
    )
    ambient: float = option(0.45, "Ambient light level in [0, 1].", minimum=0, maximum=1)
    sky_rgb: tuple[float, float, float] = option(
        (0.70, 0.78, 0.88), "Background (sky) colour, RGB in [0, 1]."
    )

    def sun_direction(self) -> np.ndarray:
        """Unit vector from the scene towards the sun, world frame."""
        el = math.radians(self.sun_elevation_deg)
        az = math.radians(self.sun_azimuth_deg)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


@dataclass(frozen=True)
class SceneOptions(LightingOptions):
    """Procedural scene (``synth/scene.py``); lengths in metres."""

    ground_margin_m: float = option(
        60.0, "The ground extends this far beyond the cameras' bounding box, metres.", minimum=1
    )
    detail_margin_m: float = option(
        16.0,
        "The finely textured ground patch extends this far beyond the cameras, metres; "
        "farther ground has a coarser texture.",
        minimum=1,
    )
    ground_texel_m: float = option(
        0.012,
        "Texel size of the fine ground texture, metres (grows if the patch needs more "
        "than max_texture_px texels).",
        exclusiveMinimum=0,
    )
    max_texture_px: int = option(
        4096, "Largest side of the fine ground texture, texels.", minimum=256, maximum=8192
    )
    far_texture_px: int = option(
        1024, "Side of the coarse far-ground texture, texels.", minimum=64, maximum=8192
    )
    shape_density_per_m2: float = option(
        12.0, "Random shapes drawn on the ground texture per square metre.", minimum=0
    )
    camo_wavelength_m: float = option(
        0.3,
        "Wavelength of the noise cut into sharp-edged colour bands on the ground, metres.",
        exclusiveMinimum=0,
    )
    camo_weight: float = option(
        0.6,
        "Weight of those colour bands against the smooth colour noise, in [0, 1].",
        minimum=0,
        maximum=1,
    )
    max_shape_m: float = option(
        1.5,
        "Largest random shape drawn on the ground, metres (the smallest: 3 texels).",
        exclusiveMinimum=0,
    )
    num_objects: int = option(40, "Boxes and pillars placed on the fine ground patch.", minimum=0)
    object_height_m: tuple[float, float] = option(
        (0.3, 2.5), "Height range of boxes, metres [low, high]; pillars are twice as tall."
    )
    object_size_m: tuple[float, float] = option(
        (0.3, 1.5), "Footprint size range of boxes and pillars, metres [low, high]."
    )
    pillar_fraction: float = option(
        0.35,
        "Fraction of the objects that are octagonal pillars (the rest: boxes).",
        minimum=0,
        maximum=1,
    )
    num_buildings: int = option(
        16, "Buildings placed around the cameras, outside keep_clear_m.", minimum=0
    )
    building_height_m: tuple[float, float] = option(
        (4.0, 14.0), "Height range of buildings, metres [low, high]."
    )
    building_size_m: tuple[float, float] = option(
        (3.0, 9.0), "Footprint size range of buildings, metres [low, high]."
    )
    keep_clear_m: float = option(
        2.5, "No object stands within this horizontal distance of a camera, metres.", minimum=0
    )
    building_clear_m: float = option(
        6.0,
        "No building stands within this distance of the cameras' bounding box, metres.",
        minimum=0,
    )
    building_ring_m: float = option(
        30.0,
        "Buildings stand within this distance outside the building_clear_m margin, metres.",
        exclusiveMinimum=0,
    )
    shading: Literal["baked", "lit", "flat"] = option(
        "baked",
        "baked: Lambert shading of the sun plus ambient light, computed per face and "
        "rendered unlit (fast, exact for a directional light without shadows); lit: "
        "pyrender's PBR lighting (about half the frame rate); flat: texture colours only.",
    )


@dataclass(frozen=True)
class RenderOptions:
    """Rendering, image degradations, and errors in what the cameras "know"."""

    image_format: Literal["png", "jpeg"] = option("png", "Image file format.")
    jpeg_quality: int = option(
        92, "JPEG quality (1-100), for image_format jpeg.", minimum=1, maximum=100
    )
    noise_sigma_grey: float = option(
        0.0, "Gaussian image noise, standard deviation in grey levels (0-255).", minimum=0
    )
    blur_sigma_px: float = option(0.0, "Gaussian blur, standard deviation in pixels.", minimum=0)
    gravity_noise_deg: float = option(
        0.0,
        "Error of the gravity written to cameras.yaml: an isotropic Gaussian tilt of the "
        "true down vector with this standard deviation per axis, degrees (seeded). Also "
        "written as gravity_sigma_deg.",
        minimum=0,
    )
    intrinsics_error_pct: float = option(
        0.0,
        "Error of the focal length written to cameras.yaml: fx and fy are both scaled by "
        "1 + e, e Gaussian with this standard deviation in percent (seeded).",
        minimum=0,
    )
    max_anisotropy: float = option(
        16.0,
        "Anisotropic texture filtering (1 = off): keeps ground at grazing angles sharp.",
        minimum=1,
        maximum=16,
    )
    znear_m: float = option(0.05, "Near clipping distance, metres.", exclusiveMinimum=0)
    zfar_m: float = option(600.0, "Far clipping distance, metres.", exclusiveMinimum=0)
    overlap_step_m: float = option(
        0.25,
        "Ground sampling step for the true overlap of two views, metres.",
        exclusiveMinimum=0,
    )
    overlap_range_m: float = option(
        15.0,
        "Ground farther than this from a camera does not count as seen (overlap).",
        exclusiveMinimum=0,
    )
    min_overlap: float = option(
        0.02,
        "Pairs whose overlap is below this are not listed in ground_truth.yaml.",
        minimum=0,
        maximum=1,
    )


def options_schema(cls: type, description: str) -> dict:
    """JSON Schema of an options dataclass from its fields' annotations and metadata.

    ``data_schema/layout.schema.json`` embeds these; a test checks they agree.
    """
    hints = typing.get_type_hints(cls)
    props = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        meta = dict(f.metadata)
        origin = typing.get_origin(tp)
        if origin is Literal:
            s: dict = {"enum": list(typing.get_args(tp))}
        elif origin is tuple:
            n = len(typing.get_args(tp))
            s = {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}
        else:
            s = {"type": {int: "integer", float: "number", str: "string", bool: "boolean"}[tp]}
        for key in ("minimum", "maximum", "exclusiveMinimum"):
            if key in meta:
                s[key] = meta[key]
        s["description"] = meta["description"]
        props[f.name] = s
    return {
        "type": "object",
        "additionalProperties": False,
        "description": description,
        "properties": props,
    }


@dataclass(frozen=True)
class CameraPose:
    """One camera of a layout: true pose and true intrinsics.

    Attributes
    ----------
    id : str
    position_m : (3,) float64
        Camera centre in world coordinates (z = height above the ground), metres.
    yaw_rad, tilt_rad, roll_rad : float
        CONVENTIONS.md; yaw in ``[-pi, pi)``.
    intrinsics : CameraIntrinsics
        True intrinsics (the renderer uses these).
    """

    id: str
    position_m: np.ndarray
    yaw_rad: float
    tilt_rad: float
    roll_rad: float
    intrinsics: CameraIntrinsics

    @property
    def R_level_from_cam(self) -> np.ndarray:
        """``G = Ry(tilt) C0 Rz(roll)``, (3, 3)."""
        return level_from_cam_from_tilt_roll(self.tilt_rad, self.roll_rad)

    @property
    def R_world_from_cam(self) -> np.ndarray:
        """``R = Rz(yaw) G`` (paper eq. 6 with CONVENTIONS.md), (3, 3)."""
        return rot_z(self.yaw_rad) @ self.R_level_from_cam


@dataclass(frozen=True)
class Layout:
    """A parsed layout: cameras expanded, options typed, the effective mapping kept.

    Attributes
    ----------
    name : str
    seed : int
    cameras : tuple of CameraPose
    scene : SceneOptions or synth.object_scene.ObjectSceneOptions
        The ground scene (``synth/scene.py``, the default) or the object scene.
    render : RenderOptions
    spec : dict
        The effective layout (every default filled in, seed included).
    source : str
        The file (or ``"layout"``) it came from, for messages.
    """

    name: str
    seed: int
    cameras: tuple[CameraPose, ...]
    scene: SceneOptions  # or ObjectSceneOptions (synth/object_scene.py)
    render: RenderOptions
    spec: dict
    source: str = "layout"

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(c.id for c in self.cameras)


def intrinsics_from_image_spec(spec: dict, where: str) -> CameraIntrinsics:
    """True intrinsics from an image-format mapping (``hfov_deg`` or ``fx``...).

    Examples
    --------
    >>> k = intrinsics_from_image_spec({"width": 640, "height": 480, "hfov_deg": 90}, "x")
    >>> round(k.fx, 9), k.cx, k.cy
    (320.0, 319.5, 239.5)
    """
    w, h = int(spec["width"]), int(spec["height"])
    has_fov, has_fx = "hfov_deg" in spec, "fx" in spec
    if has_fov == has_fx:
        raise ConfigError(f"{where}: give either hfov_deg or fx (pixels), not both or neither")
    if has_fov:
        fx = w / (2.0 * math.tan(math.radians(spec["hfov_deg"]) / 2.0))
        if "fy" in spec:
            raise ConfigError(f"{where}: fy needs fx; with hfov_deg, fy = fx")
    else:
        fx = float(spec["fx"])
    fy = float(spec.get("fy", fx))
    for name, f in (("fx", fx), ("fy", fy)):
        if not f > 0.0:
            raise ConfigError(f"{where}: {name} must be a positive focal length, got {f:g}")
    cx = float(spec.get("cx", (w - 1) / 2.0))
    cy = float(spec.get("cy", (h - 1) / 2.0))
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise ConfigError(f"{where}: principal point ({cx:g}, {cy:g}) lies outside the image")
    return CameraIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=w, height=h)


def _image_spec_checked(spec: dict, where: str) -> dict:
    """The image format, checked. The principal point is not filled in when absent:
    it derives from width and height, so ``--set image.width=...`` on an effective
    layout must still move it (the true intrinsics are in ``cameras.yaml``)."""
    intrinsics_from_image_spec(spec, where)
    return dict(spec)


def _draw(value, rng: np.random.Generator) -> float:
    """A fixed number, or a uniform draw in ``[low, high]``."""
    if isinstance(value, (list, tuple)):
        lo, hi = float(value[0]), float(value[1])
        return float(rng.uniform(min(lo, hi), max(lo, hi)))
    return float(value)


_GENERATOR_DEFAULTS = {
    "common": {
        "height_m": 3.0,
        "tilt_deg": 35.0,
        "roll_deg": 0.0,
        "yaw_jitter_deg": 0.0,
        "position_jitter_m": 0.0,
        "id_prefix": "cam_",
    },
    "grid": {"origin_m": [0.0, 0.0], "yaw_deg": 0.0},
    "ring": {"center_m": [0.0, 0.0], "facing": "inward", "start_deg": 0.0},
    "line": {"start_m": [0.0, 0.0], "direction_deg": 0.0, "heading_offset_deg": 0.0},
    "random": {"min_spacing_m": 0.0, "heading": "common", "yaw_deg": 0.0, "max_attempts": 1000},
}


def _generate(gen: dict, rng: np.random.Generator, where: str) -> list[dict]:
    """Expand a generator into explicit camera mappings (positions, degrees)."""
    kind = gen["type"]
    n = {"grid": lambda: gen["rows"] * gen["cols"]}.get(kind, lambda: gen["count"])()
    width = max(2, len(str(n - 1)))
    xy: list[tuple[float, float]] = []
    base_yaw_deg: list[float] = []
    if kind == "grid":
        sp = gen["spacing_m"]
        dx, dy = (sp, sp) if not isinstance(sp, list) else sp
        ox, oy = gen["origin_m"]
        for r in range(gen["rows"]):
            for c in range(gen["cols"]):
                xy.append(
                    (ox + (c - (gen["cols"] - 1) / 2) * dx, oy + ((gen["rows"] - 1) / 2 - r) * dy)
                )
                base_yaw_deg.append(gen["yaw_deg"])
    elif kind == "ring":
        cxr, cyr = gen["center_m"]
        for i in range(n):
            phi = math.radians(gen["start_deg"]) + 2 * math.pi * i / n
            xy.append(
                (cxr + gen["radius_m"] * math.cos(phi), cyr + gen["radius_m"] * math.sin(phi))
            )
            inward = math.degrees(phi) + 180.0
            base_yaw_deg.append(inward if gen["facing"] == "inward" else inward - 180.0)
    elif kind == "line":
        a = math.radians(gen["direction_deg"])
        sx, sy = gen["start_m"]
        for i in range(n):
            xy.append(
                (sx + i * gen["spacing_m"] * math.cos(a), sy + i * gen["spacing_m"] * math.sin(a))
            )
            base_yaw_deg.append(gen["direction_deg"] + gen["heading_offset_deg"])
    elif kind == "random":
        x0, y0, x1, y1 = gen["region_m"]
        if not (x1 > x0 and y1 > y0):
            raise ConfigError(f"{where}: generator.region_m must be [x_min, y_min, x_max, y_max]")
        pts: list[tuple[float, float]] = []
        for i in range(n):
            for _ in range(gen["max_attempts"]):
                p = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
                if all(math.dist(p, q) >= gen["min_spacing_m"] for q in pts):
                    pts.append(p)
                    break
            else:
                raise ConfigError(
                    f"{where}: generator could place only {i} of {n} cameras at least "
                    f"{gen['min_spacing_m']} m apart in region_m {gen['region_m']}; enlarge "
                    "the region or lower min_spacing_m"
                )
        xy = pts
        cx_, cy_ = (x0 + x1) / 2, (y0 + y1) / 2
        for p in pts:
            if gen["heading"] == "toward_center":
                base_yaw_deg.append(math.degrees(math.atan2(cy_ - p[1], cx_ - p[0])))
            else:
                base_yaw_deg.append(gen["yaw_deg"])
    cams = []
    for i, ((x, y), yaw) in enumerate(zip(xy, base_yaw_deg, strict=True)):
        j = gen["position_jitter_m"]
        if j > 0:
            x += float(rng.uniform(-j, j))
            y += float(rng.uniform(-j, j))
        if gen["yaw_jitter_deg"] > 0:
            yaw += float(rng.uniform(-gen["yaw_jitter_deg"], gen["yaw_jitter_deg"]))
        cams.append(
            {
                "id": f"{gen['id_prefix']}{i:0{width}d}",
                "position_m": [x, y, _draw(gen["height_m"], rng)],
                "yaw_deg": yaw,
                "tilt_deg": _draw(gen["tilt_deg"], rng),
                "roll_deg": _draw(gen["roll_deg"], rng),
            }
        )
    return cams


def _scene_options(data, where: str):
    """``SceneOptions`` (``type: ground``, the default; the key is dropped, so the
    effective layout of a ground scene is unchanged) or, for ``type: object``,
    ``synth.object_scene.ObjectSceneOptions`` (imported here: it builds on this module).
    """
    if isinstance(data, dict) and data.get("type") == "object":
        from synth.object_scene import ObjectSceneOptions, check_object_scene_options

        return check_object_scene_options(from_mapping(ObjectSceneOptions, data, where), where)
    if isinstance(data, dict) and "type" in data:
        if data["type"] != "ground":
            raise ConfigError(f"{where}.type: {data['type']!r}; allowed: ground, object")
        data = {k: v for k, v in data.items() if k != "type"}
    return from_mapping(SceneOptions, data, where)


def effective_layout(data: dict, source: str = "layout") -> dict:
    """``data`` (validated) with every default filled in: it reproduces the same dataset.

    The generator (if any) is kept, not expanded: with the recorded seed it yields
    the same cameras.
    """
    out = copy.deepcopy(data)
    out.setdefault("name", Path(source).stem if source != "layout" else "layout")
    out.setdefault("seed", 0)
    out["image"] = _image_spec_checked(out.get("image", DEFAULT_IMAGE), f"{source}: image")
    out["scene"] = to_mapping(_scene_options(out.get("scene"), f"{source}: scene"))
    out["render"] = to_mapping(from_mapping(RenderOptions, out.get("render"), f"{source}: render"))
    if "generator" in out:
        gen = out["generator"]
        for key, value in {
            **_GENERATOR_DEFAULTS["common"],
            **_GENERATOR_DEFAULTS[gen["type"]],
        }.items():
            gen.setdefault(key, copy.deepcopy(value))
    return out


def layout_from_mapping(data, source: str = "layout", *, seed: int | None = None) -> Layout:
    """Validate a layout mapping and expand it into cameras.

    Parameters
    ----------
    data : dict
        Parsed layout YAML.
    source : str
        File name for messages.
    seed : int, optional
        Overrides the layout's ``seed``.

    Raises
    ------
    SchemaError
        Not valid against ``data_schema/layout.schema.json`` (unknown key, ...).
    ConfigError
        Zero cameras, both or neither of ``cameras``/``generator``, an id twice, a
        bad image format, or a generator that cannot place its cameras.
    DegenerateInputError
        A camera looks (almost) straight down or up; the message names it.
    """
    validate(data, "layout", source)
    if ("cameras" in data) == ("generator" in data):
        raise ConfigError(
            f"{source}: give either cameras (an explicit list) or generator, not both or neither"
        )
    if "cameras" in data and not data["cameras"]:
        raise ConfigError(f"{source}: cameras is empty: a layout needs at least one camera")
    if seed is not None:
        data = {**data, "seed": int(seed)}
    spec = effective_layout(data, source)
    scene = _scene_options(spec["scene"], f"{source}: scene")
    render = from_mapping(RenderOptions, spec["render"], f"{source}: render")
    ranges = ("object_height_m", "object_size_m", "building_height_m", "building_size_m")
    for name in ranges if isinstance(scene, SceneOptions) else ():
        lo, hi = getattr(scene, name)
        if not 0 < lo <= hi:
            raise ConfigError(f"{source}: scene.{name} must be [low, high] with 0 < low <= high")
    if render.znear_m >= render.zfar_m:
        raise ConfigError(f"{source}: render.znear_m must be below render.zfar_m")
    rng = stream_rng(spec["seed"], STREAM_LAYOUT)
    entries = spec["cameras"] if "cameras" in spec else _generate(spec["generator"], rng, source)
    if not entries:
        raise ConfigError(f"{source}: the generator makes no cameras")
    default_k = intrinsics_from_image_spec(spec["image"], f"{source}: image")
    cameras = []
    seen: dict[str, int] = {}
    for i, e in enumerate(entries):
        cid = e["id"]
        where = f"{source}: camera {cid!r} (cameras[{i}])"
        if cid in seen:
            raise ConfigError(f"{where}: id {cid!r} is used twice (also cameras[{seen[cid]}])")
        seen[cid] = i
        # A per-camera image format replaces the layout's whole (no partial merge: a
        # new width with the old cx would silently move the principal point).
        k = intrinsics_from_image_spec(e["image"], f"{where}: image") if "image" in e else default_k
        if e["position_m"][2] <= 0:
            raise ConfigError(
                f"{where}: position_m z = {e['position_m'][2]} m: cameras must "
                "be above the ground (z > 0)"
            )
        tilt, roll = math.radians(e["tilt_deg"]), math.radians(e["roll_deg"])
        try:
            level_from_cam_from_tilt_roll(tilt, roll)
        except DegenerateInputError as exc:
            raise DegenerateInputError(f"{where}: {exc}") from None
        cameras.append(
            CameraPose(
                id=cid,
                position_m=np.asarray(e["position_m"], dtype=np.float64),
                yaw_rad=wrap(math.radians(e["yaw_deg"])),
                tilt_rad=tilt,
                roll_rad=roll,
                intrinsics=k,
            )
        )
    logger.info("%s: %d cameras (seed %d)", source, len(cameras), spec["seed"])
    return Layout(
        name=spec["name"],
        seed=spec["seed"],
        cameras=tuple(cameras),
        scene=scene,
        render=render,
        spec=spec,
        source=source,
    )


def load_layout(path: str | Path, overrides=(), *, seed: int | None = None) -> Layout:
    """Read a layout YAML file, apply ``--set key.path=value`` overrides, expand it.

    Raises
    ------
    ConfigError
        Unreadable file, bad override, or a bad value (see :func:`layout_from_mapping`).
    SchemaError
        Not YAML, or not valid against the layout schema.
    """
    path = Path(path)
    data = load_yaml_file(path, "layout", unreadable=ConfigError)
    if not isinstance(data, dict):
        raise SchemaError(f"{path}: a layout is a mapping of keys, got {type(data).__name__}")
    data = apply_overrides(data, list(overrides))
    return layout_from_mapping(data, str(path), seed=seed)
