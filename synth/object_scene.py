"""An object-centred scene: one compact textured object on a plain ground, seeded.

Selected by ``scene: {type: object, ...}`` in a layout (the default, ``type: ground``,
is the procedural world of ``synth/scene.py``). It reproduces what photographs of an
object on a turntable or from a ring of narrow-field cameras show: a small depth
range seen from far away, where two near-affine views hardly tell a turn around the
object from a change of distance (the bas-relief ambiguity), so a two-view estimate
of the relative yaw can be wrong and confident.

- The object: an upright prism, either an elliptic cylinder of ``sides`` facets with
  shared (smoothly shaded) vertices, or a box; footprint ``footprint_m`` centred at
  ``center_m``, from ``base_m`` to ``base_m + height_m``. Its sides carry one
  non-periodic texture (``synth.scene.random_texture``) wrapped once around it (never
  tiled), its top another.
- The background: the sky colour, and (``ground: plain``) an untextured ground plane
  of one colour, or (``ground: none``) nothing at all. Neither gives a feature.
- Overlap (``ground_truth.yaml`` pairs): the object's surface is sampled every
  ``surface_step_m``; a camera sees a sample when it faces the camera, projects into
  the image and is not hidden (rendered depth). The overlap of two cameras is the
  intersection over union of their seen samples.

All draws come from the layout seed's ``STREAM_SCENE`` stream.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import trimesh

from pipeline.errors import ConfigError
from synth.layout import STREAM_SCENE, LightingOptions, option, stream_rng
from synth.scene import TexturedMesh, random_texture

__all__ = [
    "GROUND_TYPE_SCHEMA",
    "ObjectScene",
    "ObjectSceneOptions",
    "build_object_scene",
    "check_object_scene_options",
    "facing_mask",
]

logger = logging.getLogger(__name__)

#: The ``type`` key of a ground scene (``$defs.scene`` of the layout schema).
GROUND_TYPE_SCHEMA = {
    "const": "ground",
    "description": "Scene kind: ground (the default, synth/scene.py) or object "
    "(synth/object_scene.py, the object_scene options).",
}

#: Largest side of an object texture, texels (the texel grows beyond it).
_MAX_TEXTURE_PX = 4096


@dataclass(frozen=True)
class ObjectSceneOptions(LightingOptions):
    """One compact textured object on a plain ground (``synth/object_scene.py``)."""

    type: Literal["object"] = option("object", "Scene kind: object (this one).")
    shape: Literal["cylinder", "box"] = option(
        "cylinder", "The object: an upright elliptic cylinder or a box."
    )
    center_m: tuple[float, float] = option(
        (0.0, 0.0), "Centre of the object's footprint [x, y], metres."
    )
    footprint_m: tuple[float, float] = option(
        (1.0, 1.0),
        "Footprint extent along the object's own x and y axes, metres (cylinder: the "
        "axes of its ellipse; box: its sides).",
    )
    height_m: float = option(1.2, "Height of the object, metres.", exclusiveMinimum=0)
    base_m: float = option(0.0, "Height of the object's bottom above the ground, metres.")
    yaw_deg: float = option(0.0, "Rotation of the footprint about +z, degrees.")
    sides: int = option(64, "Facets of the cylinder (a box has 4).", minimum=8, maximum=1024)
    texel_m: float = option(
        0.002,
        "Texel size of the object's texture, metres (grows if a side would need more "
        "than 4096 texels).",
        exclusiveMinimum=0,
    )
    shape_density_per_m2: float = option(
        2000.0, "Random shapes drawn on the object's texture per square metre.", minimum=0
    )
    camo_wavelength_m: float = option(
        0.05,
        "Wavelength of the noise cut into sharp-edged colour bands on the object, metres.",
        exclusiveMinimum=0,
    )
    camo_weight: float = option(
        0.6,
        "Weight of those colour bands against the smooth colour noise, in [0, 1].",
        minimum=0,
        maximum=1,
    )
    max_shape_m: float = option(
        0.25,
        "Largest random shape drawn on the object, metres (the smallest: 3 texels).",
        exclusiveMinimum=0,
    )
    ground: Literal["plain", "none"] = option(
        "plain", "plain: an untextured ground plane of ground_rgb; none: no ground."
    )
    ground_rgb: tuple[float, float, float] = option(
        (0.45, 0.45, 0.43), "Colour of the plain ground, RGB in [0, 1]."
    )
    ground_extent_m: float = option(
        400.0, "Half side of the plain ground square about the object, metres.", minimum=1
    )
    surface_step_m: float = option(
        0.02,
        "Sampling step of the object's surface for the true overlap of two views, metres.",
        exclusiveMinimum=0,
    )
    shading: Literal["baked", "lit", "flat"] = option(
        "baked",
        "baked: Lambert shading of the sun plus ambient light, computed per vertex and "
        "rendered unlit; lit: pyrender's PBR lighting; flat: texture colours only.",
    )


@dataclass(frozen=True)
class ObjectScene:
    """The object, the plain ground and the light (what ``synth.render.Renderer`` draws).

    Attributes
    ----------
    meshes : tuple of TexturedMesh
        ``object_sides``, ``object_top`` and (``ground: plain``) ``ground``.
    surface_points_m : (P, 3) float64
        Samples of the object's sides and top, world frame, metres.
    surface_normals : (P, 3) float64
        Outward unit normals at those samples.
    options : ObjectSceneOptions
    """

    meshes: tuple[TexturedMesh, ...]
    surface_points_m: np.ndarray
    surface_normals: np.ndarray
    options: ObjectSceneOptions

    def sun_direction(self) -> np.ndarray:
        """Unit vector from the scene towards the sun, world frame."""
        return self.options.sun_direction()


def check_object_scene_options(opts: ObjectSceneOptions, where: str) -> ObjectSceneOptions:
    """``opts`` if its sizes and colours make sense, else a ConfigError naming the key."""
    if not all(e > 0 for e in opts.footprint_m):
        raise ConfigError(
            f"{where}.footprint_m: both extents must be > 0 m, got {opts.footprint_m}"
        )
    for name in ("ground_rgb", "sky_rgb"):
        if not all(0.0 <= c <= 1.0 for c in getattr(opts, name)):
            raise ConfigError(f"{where}.{name}: RGB components must be in [0, 1]")
    return opts


def facing_mask(points_m: np.ndarray, normals: np.ndarray, position_m: np.ndarray) -> np.ndarray:
    """(P,) bool: the surface at each point faces the camera centre ``position_m``."""
    return np.einsum("ij,ij->i", np.asarray(position_m)[None] - points_m, normals) > 0.0


def _outline(opts: ObjectSceneOptions) -> np.ndarray:
    """(n + 1, 2) footprint corners in world x, y, counter-clockwise from above, closed
    (the first point repeated)."""
    a_half, b_half = opts.footprint_m[0] / 2, opts.footprint_m[1] / 2
    if opts.shape == "box":
        local = np.array(
            [[-a_half, -b_half], [a_half, -b_half], [a_half, b_half], [-a_half, b_half]]
        )
    else:
        t = 2 * np.pi * np.arange(opts.sides) / opts.sides
        local = np.stack([a_half * np.cos(t), b_half * np.sin(t)], 1)
    c, s = math.cos(math.radians(opts.yaw_deg)), math.sin(math.radians(opts.yaw_deg))
    rot = np.array([[c, s], [-s, c]])  # row vectors: p @ rot = Rz(yaw) p
    local = local @ rot
    return np.vstack([local, local[:1]]) + np.asarray(opts.center_m, dtype=np.float64)


def _texture_px(extent_m: float, texel_m: float) -> tuple[int, float]:
    """Texels (a multiple of 4: no GL unpack padding) for ``extent_m`` and the texel size."""
    texel = max(texel_m, extent_m / _MAX_TEXTURE_PX)
    return max(4, 4 * int(math.ceil(extent_m / texel / 4))), texel


def _sides_mesh(opts, outline) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The side wall: one quad per outline edge; texture u along the perimeter, v up.

    Cylinder: vertices shared between neighbouring facets (smooth shading); box:
    each face its own vertices (flat faces, sharp edges).
    """
    z0, z1 = opts.base_m, opts.base_m + opts.height_m
    seg = np.hypot(*np.diff(outline, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    n = len(outline) - 1
    if opts.shape == "box":
        verts, faces, uvs = [], [], []
        for i in range(n):
            a, b = outline[i], outline[i + 1]
            verts.append([[a[0], a[1], z0], [b[0], b[1], z0], [b[0], b[1], z1], [a[0], a[1], z1]])
            uvs.append([[arc[i], 0.0], [arc[i + 1], 0.0], [arc[i + 1], 1.0], [arc[i], 1.0]])
            faces.append(np.array([[0, 1, 2], [0, 2, 3]]) + 4 * i)
        return np.array(verts).reshape(-1, 3), np.vstack(faces), np.array(uvs).reshape(-1, 2)
    # Bottom ring 0..n, top ring n+1..2n+1 (the seam vertex doubled for its texture u).
    bottom = np.hstack([outline, np.full((n + 1, 1), z0)])
    top = np.hstack([outline, np.full((n + 1, 1), z1)])
    verts = np.vstack([bottom, top])
    uv = np.vstack([np.stack([arc, np.zeros(n + 1)], 1), np.stack([arc, np.ones(n + 1)], 1)])
    i = np.arange(n)
    faces = np.vstack([np.stack([i, i + 1, n + 2 + i], 1), np.stack([i, n + 2 + i, n + 1 + i], 1)])
    return verts, faces, uv


def _top_mesh(opts, outline) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The top: a fan over the outline, texture mapped by world x, y over its bounds."""
    pts = outline[:-1]
    z1 = opts.base_m + opts.height_m
    lo, hi = pts.min(0), pts.max(0)
    verts = np.hstack([pts, np.full((len(pts), 1), z1)])
    uv = (pts - lo) / np.maximum(hi - lo, 1e-9)
    faces = np.array([[0, k, k + 1] for k in range(1, len(pts) - 1)])
    return verts, faces, uv


def _surface_samples(opts, outline, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples of the side wall and the top every ``step_m``, with outward normals."""
    seg = np.hypot(*np.diff(outline, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(step_m / 2, arc[-1], step_m)
    k = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(seg) - 1)
    f = ((s - arc[k]) / seg[k])[:, None]
    xy = outline[k] * (1 - f) + outline[k + 1] * f
    edge = outline[k + 1] - outline[k]
    normal_xy = np.stack([edge[:, 1], -edge[:, 0]], 1)  # outward for a CCW outline
    normal_xy /= np.linalg.norm(normal_xy, axis=1, keepdims=True)
    zs = opts.base_m + np.arange(step_m / 2, opts.height_m, step_m)
    side_p = np.column_stack([np.repeat(xy, len(zs), 0), np.tile(zs, len(xy))])
    side_n = np.column_stack([np.repeat(normal_xy, len(zs), 0), np.zeros(len(side_p))])
    lo, hi = outline.min(0), outline.max(0)
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], step_m), np.arange(lo[1], hi[1], step_m))
    cand = np.stack([gx.ravel(), gy.ravel()], 1)
    # Inside a convex counter-clockwise outline: left of every edge.
    e = np.diff(outline, axis=0)
    rel = cand[:, None, :] - outline[None, :-1, :]
    inside = np.all(e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0] >= 0, axis=1)
    top_p = np.column_stack([cand[inside], np.full(inside.sum(), opts.base_m + opts.height_m)])
    top_n = np.tile([0.0, 0.0, 1.0], (len(top_p), 1))
    return np.vstack([side_p, top_p]), np.vstack([side_n, top_n])


def build_object_scene(options: ObjectSceneOptions, seed: int) -> ObjectScene:
    """Build the seeded object scene.

    Parameters
    ----------
    options : ObjectSceneOptions
    seed : int
        The layout seed; draws use its ``STREAM_SCENE`` stream.

    Returns
    -------
    ObjectScene
    """
    rng = stream_rng(seed, STREAM_SCENE)
    outline = _outline(options)
    look = {
        "camo_m": options.camo_wavelength_m,
        "camo_weight": options.camo_weight,
        "max_shape_m": options.max_shape_m,
    }
    perimeter = float(np.hypot(*np.diff(outline, axis=0).T).sum())
    w_px, texel = _texture_px(perimeter, options.texel_m)
    h_px, _ = _texture_px(options.height_m, texel)
    side_tex = random_texture(
        h_px, w_px, texel, rng, density_per_m2=options.shape_density_per_m2, **look
    )
    v, f, uv = _sides_mesh(options, outline)
    meshes = [TexturedMesh("object_sides", trimesh.Trimesh(v, f, process=False), uv, side_tex)]
    extent = outline.max(0) - outline.min(0)
    tw, _ = _texture_px(float(extent[0]), texel)
    th, _ = _texture_px(float(extent[1]), texel)
    top_tex = random_texture(
        th, tw, texel, rng, density_per_m2=options.shape_density_per_m2, **look
    )
    v, f, uv = _top_mesh(options, outline)
    meshes.append(TexturedMesh("object_top", trimesh.Trimesh(v, f, process=False), uv, top_tex))
    if options.ground == "plain":
        e = options.ground_extent_m
        cx, cy = options.center_m
        v = np.array(
            [
                [cx - e, cy - e, 0.0],
                [cx + e, cy - e, 0.0],
                [cx + e, cy + e, 0.0],
                [cx - e, cy + e, 0.0],
            ]
        )
        f = np.array([[0, 1, 2], [0, 2, 3]])
        uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        rgb = np.rint(255 * np.clip(options.ground_rgb, 0, 1)).astype(np.uint8)
        meshes.append(
            TexturedMesh(
                "ground", trimesh.Trimesh(v, f, process=False), uv, np.full((4, 4, 3), rgb)
            )
        )
    pts, nrm = _surface_samples(options, outline, options.surface_step_m)
    logger.info(
        "object scene: %s %.2f x %.2f x %.2f m, side texture %d x %d px (%.1f mm/texel), "
        "%d surface samples",
        options.shape,
        *options.footprint_m,
        options.height_m,
        w_px,
        h_px,
        1000 * texel,
        len(pts),
    )
    return ObjectScene(
        meshes=tuple(meshes), surface_points_m=pts, surface_normals=nrm, options=options
    )
