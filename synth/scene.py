"""A procedural, seeded world for synthetic camera networks, built with trimesh.

- Ground (z = 0): a finely textured patch around the cameras and a coarser frame
  around it out to ``ground_margin_m``. Textures are not periodic at any scale a
  camera sees: multi-scale colour noise plus thousands of random shapes of
  log-uniform sizes and random colours, drawn once over the whole patch (never
  tiled), so features match uniquely.
- Objects: boxes and octagonal pillars on the patch, kept ``keep_clear_m`` away from
  every camera; buildings (tall boxes) around the cameras' bounding box. All objects
  share one texture atlas and form one mesh (one draw call).
- Lighting: one directional sun plus ambient light (``SceneOptions``), bright enough
  for contrast without clipping: texture colours stay in [0.08, 0.92].

The scene is a description (trimesh meshes + PIL textures); ``synth/render.py`` uploads
it to pyrender once.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh
from PIL import Image

from synth.layout import STREAM_SCENE, SceneOptions, stream_rng

__all__ = ["SceneObject", "SynthScene", "TexturedMesh", "build_scene", "random_texture"]

logger = logging.getLogger(__name__)

_ATLAS_CELLS = 8  # the object atlas is _ATLAS_CELLS x _ATLAS_CELLS cells
_ATLAS_CELL_PX = 128


@dataclass(frozen=True)
class TexturedMesh:
    """A trimesh mesh with per-vertex UVs into one texture image.

    Attributes
    ----------
    name : str
    mesh : trimesh.Trimesh
        World coordinates, metres; faces wound counter-clockwise seen from outside.
    uv : (V, 2) float64
        Texture coordinates (origin bottom-left, glTF/OpenGL convention of pyrender).
    texture : (H, W, 3) uint8
        RGB texture, row 0 at the top.
    """

    name: str
    mesh: trimesh.Trimesh
    uv: np.ndarray
    texture: np.ndarray

    def to_trimesh(self) -> trimesh.Trimesh:
        """A copy with ``TextureVisuals`` (for export/inspection)."""
        m = self.mesh.copy()
        m.visual = trimesh.visual.TextureVisuals(uv=self.uv, image=Image.fromarray(self.texture))
        return m


@dataclass(frozen=True)
class SceneObject:
    """An object standing on the ground: a prism with ``sides`` sides.

    Attributes
    ----------
    kind : str
        ``"box"``, ``"pillar"`` or ``"building"``.
    center_m : (2,) float64
        Footprint centre (x, y), metres.
    size_m : (2,) float64
        Footprint extent along the object's own x and y axes, metres.
    height_m : float
    yaw_rad : float
        Rotation of the footprint about +z.
    sides : int
        4 for boxes and buildings, 8 for pillars.
    """

    kind: str
    center_m: np.ndarray
    size_m: np.ndarray
    height_m: float
    yaw_rad: float
    sides: int

    def footprint_m(self) -> np.ndarray:
        """(sides, 2) footprint corners in world x, y, counter-clockwise from above."""
        n = self.sides
        if n == 4:
            hx, hy = self.size_m / 2
            local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        else:
            a = 2 * np.pi * (np.arange(n) + 0.5) / n
            local = np.stack([np.cos(a), np.sin(a)], 1) * (self.size_m / 2)
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return local @ np.array([[c, s], [-s, c]]) + self.center_m

    def corners_m(self) -> np.ndarray:
        """(2 * sides, 3) corners: the footprint at z = 0, then the top at z = height."""
        fp = self.footprint_m()
        z0, z1 = np.zeros((len(fp), 1)), np.full((len(fp), 1), self.height_m)
        return np.vstack([np.hstack([fp, z0]), np.hstack([fp, z1])])


@dataclass(frozen=True)
class SynthScene:
    """The whole world: ground pieces, objects, light.

    Attributes
    ----------
    meshes : tuple of TexturedMesh
    objects : tuple of SceneObject
    detail_bounds_m : (4,) float64
        ``[x_min, y_min, x_max, y_max]`` of the fine ground patch.
    ground_bounds_m : (4,) float64
        ``[x_min, y_min, x_max, y_max]`` of the whole ground.
    options : SceneOptions
    """

    meshes: tuple[TexturedMesh, ...]
    objects: tuple[SceneObject, ...]
    detail_bounds_m: np.ndarray
    ground_bounds_m: np.ndarray
    options: SceneOptions

    def sun_direction(self) -> np.ndarray:
        """Unit vector from the scene towards the sun, world frame."""
        return self.options.sun_direction()


def _value_noise(shape_hw, cells_hw, rng, channels=3) -> np.ndarray:
    """Smooth random field: random values on a coarse grid, bicubic upsampled. float32."""
    gh, gw = max(2, int(cells_hw[0])), max(2, int(cells_hw[1]))
    grid = rng.random((gh, gw, channels), dtype=np.float32)
    out = cv2.resize(grid, (shape_hw[1], shape_hw[0]), interpolation=cv2.INTER_CUBIC)
    return out.reshape(shape_hw[0], shape_hw[1], channels)


def random_texture(
    height_px: int,
    width_px: int,
    texel_m: float,
    rng: np.random.Generator,
    *,
    density_per_m2: float,
    camo_m: float = 0.3,
    camo_weight: float = 0.6,
    max_shape_m: float = 1.5,
) -> np.ndarray:
    """A non-periodic, multi-scale RGB texture, (height_px, width_px, 3) uint8.

    Colour noise at wavelengths of 16, 4 and 1 m, mixed (``camo_weight``) with a
    "camouflage" of sharp-edged colour bands cut from noise of wavelength ``camo_m``,
    then random filled ellipses, rotated rectangles, polygons and strokes whose sizes
    are log-uniform from 3 texels to ``max_shape_m``, with random colours, then a little
    per-texel grain.
    Colours are kept in [20, 235] so lighting neither clips nor crushes them.
    """
    h, w = int(height_px), int(width_px)
    ext_h, ext_w = h * texel_m, w * texel_m
    # Low octaves on a reduced grid, upsampled once (cheap); the finest octave at full size.
    small = (max(2, h // 8), max(2, w // 8))
    low = np.zeros((*small, 3), np.float32)
    for wavelength_m, weight in ((16.0, 0.45), (4.0, 0.3), (1.0, 0.25)):
        cells = (ext_h / wavelength_m + 2, ext_w / wavelength_m + 2)
        low += weight * _value_noise(small, cells, rng)
    img = cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
    # "Camouflage": a single-channel noise field cut into bands of random colours
    # (a 256-entry lookup table), sharp-edged blobs at every position, nothing periodic.
    camo_cells = (min(h / 6, ext_h / camo_m), min(w / 6, ext_w / camo_m))
    field = _value_noise((h, w), camo_cells, rng, channels=1)[..., 0]
    field = cv2.normalize(field, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    bands = np.repeat(rng.integers(30, 226, (256 // 24 + 1, 3)), 24, axis=0)[:256]
    lut = bands.astype(np.uint8).reshape(256, 1, 3)
    camo = cv2.LUT(cv2.merge([field, field, field]), lut)
    del field
    # 40 + 175 low-frequency colour, mixed with the camouflage, saturated to uint8.
    img = cv2.addWeighted(
        cv2.convertScaleAbs(img, alpha=175.0, beta=40.0), 1 - camo_weight, camo, camo_weight, 0.0
    )
    del camo
    area = ext_h * ext_w
    n_shapes = int(round(density_per_m2 * area))
    min_px, max_px = 3.0, max(4.0, max_shape_m / texel_m)
    sizes = np.exp(rng.uniform(math.log(min_px), math.log(max_px), n_shapes))
    xs, ys = rng.uniform(0, w, n_shapes), rng.uniform(0, h, n_shapes)
    kinds = rng.integers(0, 4, n_shapes)
    colours = rng.integers(20, 236, (n_shapes, 3))
    angles = rng.uniform(0, 180, n_shapes)
    aspect = rng.uniform(0.3, 1.0, n_shapes)
    # Geometry of every shape computed up front (vectorised); the loop only draws.
    t = np.radians(angles)
    ct, st = np.cos(t), np.sin(t)
    half_l, half_w = sizes / 2, sizes * aspect / 2
    # Rotated rectangles: corners (n, 4, 2).
    lx = np.array([-1.0, 1.0, 1.0, -1.0])[None] * half_l[:, None]
    ly = np.array([-1.0, -1.0, 1.0, 1.0])[None] * half_w[:, None]
    rects = np.stack(
        [
            xs[:, None] + lx * ct[:, None] - ly * st[:, None],
            ys[:, None] + lx * st[:, None] + ly * ct[:, None],
        ],
        2,
    )
    rects = np.rint(rects).astype(np.int32)
    # Polygons of 3-6 vertices at sorted random angles: (n, 6, 2), the first m used.
    n_vert = rng.integers(3, 7, n_shapes)
    pa = np.sort(rng.uniform(0, 2 * np.pi, (n_shapes, 6)), axis=1)
    pr = half_l[:, None] * rng.uniform(0.4, 1.0, (n_shapes, 6))
    polys = np.rint(
        np.stack([xs[:, None] + pr * np.cos(pa), ys[:, None] + pr * np.sin(pa)], 2)
    ).astype(np.int32)
    # Strokes: end points and widths.
    p0 = np.rint(np.stack([xs - ct * half_l, ys - st * half_l], 1)).astype(int).tolist()
    p1 = np.rint(np.stack([xs + ct * half_l, ys + st * half_l], 1)).astype(int).tolist()
    widths = np.maximum(1, (sizes * aspect / 6).astype(int)).tolist()
    centres = np.stack([xs.astype(int), ys.astype(int)], 1).tolist()
    axes = np.stack(
        [np.maximum(1, half_l.astype(int)), np.maximum(1, half_w.astype(int))], 1
    ).tolist()
    cols = colours.tolist()
    kinds_l, angles_l, n_vert_l = kinds.tolist(), angles.tolist(), n_vert.tolist()
    # Large shapes first so that small ones sit on top of them (detail at every scale).
    for i in np.argsort(-sizes).tolist():
        k, col = kinds_l[i], cols[i]
        if k == 0:
            cv2.ellipse(img, centres[i], axes[i], angles_l[i], 0, 360, col, -1, cv2.LINE_AA)
        elif k == 1:
            cv2.fillConvexPoly(img, rects[i], col, cv2.LINE_AA)
        elif k == 2:
            cv2.fillPoly(img, [polys[i, : n_vert_l[i]]], col, cv2.LINE_AA)
        else:
            cv2.line(img, p0[i], p1[i], col, widths[i], cv2.LINE_AA)
    # Per-texel grain, uniform in [-10, 10] grey levels (std 6), the same on R, G, B.
    grain = rng.integers(0, 21, (h, w), dtype=np.uint8)
    img = cv2.subtract(cv2.add(img, cv2.merge([grain, grain, grain])), (10.0, 10.0, 10.0, 0.0))
    return np.clip(img, 20, 235, out=img)


def _quad(x0, y0, x1, y1, uv_bounds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ground quad at z = 0 facing +z; UVs map world x, y linearly over ``uv_bounds``."""
    v = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    ux0, uy0, ux1, uy1 = uv_bounds
    uv = np.stack([(v[:, 0] - ux0) / (ux1 - ux0), (v[:, 1] - uy0) / (uy1 - uy0)], 1)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return v, f, uv


def _merge(parts):
    verts, faces, uvs, off = [], [], [], 0
    for v, f, uv in parts:
        verts.append(v)
        faces.append(f + off)
        uvs.append(uv)
        off += len(v)
    return np.vstack(verts), np.vstack(faces), np.vstack(uvs)


def _prism(obj: SceneObject, cells: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Side faces and top of a prism; each face mapped onto one atlas cell."""
    fp = obj.footprint_m()
    n = len(fp)
    h = obj.height_m
    parts = []

    def cell_uv(cell, uvs01):
        cx, cy = cell % _ATLAS_CELLS, cell // _ATLAS_CELLS
        inset = 2.0 / _ATLAS_CELL_PX  # keep clear of the neighbour cell under filtering
        u = (cx + inset + uvs01[:, 0] * (1 - 2 * inset)) / _ATLAS_CELLS
        v = (cy + inset + uvs01[:, 1] * (1 - 2 * inset)) / _ATLAS_CELLS
        return np.stack([u, v], 1)

    for i in range(n):
        a, b = fp[i], fp[(i + 1) % n]
        v = np.array([[a[0], a[1], 0.0], [b[0], b[1], 0.0], [b[0], b[1], h], [a[0], a[1], h]])
        uv01 = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        parts.append((v, np.array([[0, 1, 2], [0, 2, 3]]), cell_uv(cells[i % len(cells)], uv01)))
    top = np.hstack([fp, np.full((n, 1), h)])
    lo, hi = fp.min(0), fp.max(0)
    uv01 = (fp - lo) / np.maximum(hi - lo, 1e-9)
    tri = np.array([[0, i, i + 1] for i in range(1, n - 1)])
    parts.append((top, tri, cell_uv(cells[-1], uv01)))
    return _merge(parts)


def _place_objects(cams_xy, opts: SceneOptions, detail, rng) -> list[SceneObject]:
    objs: list[SceneObject] = []
    bx0, by0 = cams_xy.min(0)
    bx1, by1 = cams_xy.max(0)

    def clear_of_cameras(c, radius, margin):
        return np.all(np.hypot(*(cams_xy - c).T) >= radius + margin)

    def clear_of_objects(c, radius):
        return all(np.hypot(*(o.center_m - c)) >= radius + max(o.size_m) / 2 for o in objs)

    for _ in range(opts.num_objects):
        for _attempt in range(200):
            c = np.array([rng.uniform(detail[0], detail[2]), rng.uniform(detail[1], detail[3])])
            size = rng.uniform(*opts.object_size_m, 2)
            radius = float(np.hypot(*size) / 2)
            if clear_of_cameras(c, radius, opts.keep_clear_m) and clear_of_objects(c, radius):
                pillar = rng.random() < opts.pillar_fraction
                if pillar:
                    size = np.full(2, min(size) * 0.7)
                objs.append(
                    SceneObject(
                        kind="pillar" if pillar else "box",
                        center_m=c,
                        size_m=size,
                        height_m=float(rng.uniform(*opts.object_height_m))
                        * (2.0 if pillar else 1.0),
                        yaw_rad=float(rng.uniform(0, np.pi)),
                        sides=8 if pillar else 4,
                    )
                )
                break
    inner = (
        bx0 - opts.building_clear_m,
        by0 - opts.building_clear_m,
        bx1 + opts.building_clear_m,
        by1 + opts.building_clear_m,
    )
    outer_pad = opts.building_ring_m
    for _ in range(opts.num_buildings):
        for _attempt in range(200):
            c = np.array(
                [
                    rng.uniform(inner[0] - outer_pad, inner[2] + outer_pad),
                    rng.uniform(inner[1] - outer_pad, inner[3] + outer_pad),
                ]
            )
            size = rng.uniform(*opts.building_size_m, 2)
            radius = float(np.hypot(*size) / 2)
            inside = (
                inner[0] - radius < c[0] < inner[2] + radius
                and inner[1] - radius < c[1] < inner[3] + radius
            )
            if (
                not inside
                and clear_of_cameras(c, radius, opts.keep_clear_m)
                and clear_of_objects(c, radius)
            ):
                objs.append(
                    SceneObject(
                        kind="building",
                        center_m=c,
                        size_m=size,
                        height_m=float(rng.uniform(*opts.building_height_m)),
                        yaw_rad=float(rng.uniform(0, np.pi / 2)),
                        sides=4,
                    )
                )
                break
    return objs


def build_scene(camera_positions_m, options: SceneOptions, seed: int) -> SynthScene:
    """Build the seeded world around the cameras.

    Parameters
    ----------
    camera_positions_m : (N, 3) array_like
        Camera centres, world frame, metres.
    options : SceneOptions
    seed : int
        The layout seed; draws use its ``STREAM_SCENE`` stream.

    Returns
    -------
    SynthScene
    """
    rng = stream_rng(seed, STREAM_SCENE)
    cams = np.asarray(camera_positions_m, dtype=np.float64).reshape(-1, 3)
    xy = cams[:, :2]
    lo, hi = xy.min(0), xy.max(0)
    detail = np.concatenate([lo - options.detail_margin_m, hi + options.detail_margin_m])
    ground = np.concatenate([lo - options.ground_margin_m, hi + options.ground_margin_m])
    ground = np.concatenate(
        [np.minimum(ground[:2], detail[:2] - 1.0), np.maximum(ground[2:], detail[2:] + 1.0)]
    )
    ext = detail[2:] - detail[:2]
    texel = max(options.ground_texel_m, float(ext.max()) / options.max_texture_px)
    # Multiples of 4 texels: RGB rows then need no GL unpack padding (else: shear).
    w_px, h_px = (4 * int(math.ceil(e / texel / 4)) for e in ext)
    detail = np.concatenate([detail[:2], detail[:2] + np.array([w_px, h_px]) * texel])
    logger.info(
        "ground patch %.0f x %.0f m, texture %d x %d px (%.1f mm/texel)",
        *(detail[2:] - detail[:2]),
        w_px,
        h_px,
        1000 * texel,
    )
    look = {
        "camo_m": options.camo_wavelength_m,
        "camo_weight": options.camo_weight,
        "max_shape_m": options.max_shape_m,
    }
    tex = random_texture(
        h_px, w_px, texel, rng, density_per_m2=options.shape_density_per_m2, **look
    )
    v, f, uv = _quad(*detail, detail)
    meshes = [TexturedMesh("ground_detail", trimesh.Trimesh(v, f, process=False), uv, tex)]
    gext = ground[2:] - ground[:2]
    far_texel = float(gext.max()) / options.far_texture_px
    fw, fh = (max(4, 4 * int(math.ceil(e / far_texel / 4))) for e in gext)
    # The far texture holds few texels per metre: cap its shape count (cost, not look).
    far_density = min(options.shape_density_per_m2, 3000.0 / float(gext.prod()))
    far_tex = random_texture(fh, fw, far_texel, rng, density_per_m2=far_density, **look)
    gx0, gy0, gx1, gy1 = ground
    dx0, dy0, dx1, dy1 = detail
    frame = [(gx0, gy0, gx1, dy0), (gx0, dy1, gx1, gy1), (gx0, dy0, dx0, dy1), (dx1, dy0, gx1, dy1)]
    v, f, uv = _merge([_quad(*q, ground) for q in frame])
    meshes.append(TexturedMesh("ground_far", trimesh.Trimesh(v, f, process=False), uv, far_tex))
    objects = _place_objects(xy, options, detail, rng)
    if objects:
        cells = _ATLAS_CELLS * _ATLAS_CELLS
        atlas = random_texture(
            _ATLAS_CELLS * _ATLAS_CELL_PX,
            _ATLAS_CELLS * _ATLAS_CELL_PX,
            0.01,
            rng,
            density_per_m2=3000.0 / (_ATLAS_CELLS * _ATLAS_CELL_PX * 0.01) ** 2,
        )
        parts = []
        for obj in objects:
            parts.append(_prism(obj, [int(c) for c in rng.integers(0, cells, obj.sides + 1)]))
        v, f, uv = _merge(parts)
        meshes.append(TexturedMesh("objects", trimesh.Trimesh(v, f, process=False), uv, atlas))
    logger.info(
        "scene: %d objects (%d buildings)", len(objects), sum(o.kind == "building" for o in objects)
    )
    return SynthScene(
        meshes=tuple(meshes),
        objects=tuple(objects),
        detail_bounds_m=detail,
        ground_bounds_m=ground,
        options=options,
    )
