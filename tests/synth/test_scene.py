"""The procedural scene: texture statistics (rich, multi-scale, not periodic), placement."""

from __future__ import annotations

import math

import numpy as np
import pytest

from synth.layout import SceneOptions
from synth.scene import SceneObject, _prism, build_scene, random_texture

CAMS = np.array([[-3.0, 3.0, 3.0], [0.0, 3.0, 3.0], [3.0, 0.0, 3.0], [0.0, -3.0, 2.5]])
SMALL = SceneOptions(max_texture_px=512, far_texture_px=128, detail_margin_m=8.0)


def _grey(img):
    return img.astype(np.float64).mean(2)


def _max_offcentre_autocorrelation(grey, exclude_px=8):
    """Largest normalised circular autocorrelation of the detail (grey minus its blur)
    away from the zero shift: near 1 at the period of a tiled texture."""
    import cv2

    g = grey - cv2.GaussianBlur(grey, (0, 0), 4.0)
    f = np.fft.rfft2(g)
    ac = np.fft.irfft2(f * np.conj(f), s=g.shape)
    ac /= ac[0, 0]
    ac = np.fft.fftshift(ac)
    cy, cx = np.array(ac.shape) // 2
    ac[cy - exclude_px : cy + exclude_px + 1, cx - exclude_px : cx + exclude_px + 1] = 0
    return float(ac.max())


def test_texture_is_not_periodic_and_a_tiled_one_would_be_caught(rng):
    tex = random_texture(512, 512, 0.012, rng, density_per_m2=6.0)
    assert tex.shape == (512, 512, 3) and tex.dtype == np.uint8
    assert tex.min() >= 20 and tex.max() <= 235  # no clipping under lighting
    peak = _max_offcentre_autocorrelation(_grey(tex))
    assert peak < 0.1, f"autocorrelation peak {peak:.2f} away from zero shift"
    tile = np.tile(tex[:128, :128], (4, 4, 1))  # what a periodic texture looks like
    assert _max_offcentre_autocorrelation(_grey(tile)) > 0.9


def test_texture_has_contrast_at_every_scale(rng):
    import cv2

    tex = random_texture(1024, 1024, 0.012, rng, density_per_m2=6.0)
    g = _grey(tex)
    levels = [g] + [cv2.GaussianBlur(g, (0, 0), s) for s in (2.0, 8.0, 32.0)]
    # Energy in each octave band (texels: <2, 2-8, 8-32): a blank or single-scale
    # texture leaves some band empty.
    bands = [np.std(levels[i] - levels[i + 1]) for i in range(3)]
    assert all(b > 4.0 for b in bands), bands
    assert g.std() > 25.0


def test_texture_is_deterministic_per_seed():
    a = random_texture(256, 256, 0.02, np.random.default_rng(5), density_per_m2=6.0)
    b = random_texture(256, 256, 0.02, np.random.default_rng(5), density_per_m2=6.0)
    c = random_texture(256, 256, 0.02, np.random.default_rng(6), density_per_m2=6.0)
    np.testing.assert_array_equal(a, b)
    assert np.mean(a != c) > 0.5


def test_box_corners_and_footprint_hand_worked():
    box = SceneObject("box", np.array([1.0, 2.0]), np.array([2.0, 4.0]), 3.0, math.radians(90.0), 4)
    # Yaw 90: the box's own x axis (length 2) lies along world y.
    np.testing.assert_allclose(box.footprint_m(), [[3, 1], [3, 3], [-1, 3], [-1, 1]], atol=1e-12)
    corners = box.corners_m()
    assert corners.shape == (8, 3)
    np.testing.assert_array_equal(corners[:4, 2], 0.0)
    np.testing.assert_array_equal(corners[4:, 2], 3.0)


@pytest.mark.parametrize("sides", [4, 8])
def test_prism_faces_point_outward_and_are_closed(sides):
    obj = SceneObject("pillar", np.array([0.5, -1.0]), np.array([1.0, 1.0]), 2.0, 0.3, sides)
    import trimesh

    v, f, uv = _prism(obj, [0] * (sides + 1))
    mesh = trimesh.Trimesh(v, f, process=False)
    centre = np.array([0.5, -1.0, 1.0])
    outward = np.einsum("ij,ij->i", mesh.triangles_center - centre, mesh.face_normals)
    assert np.all(outward > 0)
    assert uv.shape == (len(v), 2) and uv.min() >= 0 and uv.max() <= 1
    # Sides plus top, no bottom: the area equals perimeter * height + footprint area.
    fp = obj.footprint_m()
    perim = np.linalg.norm(fp - np.roll(fp, 1, 0), axis=1).sum()
    x, y = fp[:, 0], fp[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert mesh.area == pytest.approx(perim * 2.0 + area)


def test_scene_placement_respects_the_options():
    s = build_scene(CAMS, SMALL, seed=3)
    lo, hi = CAMS[:, :2].min(0), CAMS[:, :2].max(0)
    d = s.detail_bounds_m
    assert np.all(d[:2] <= lo - SMALL.detail_margin_m + 1e-9)
    assert np.all(d[2:] >= hi + SMALL.detail_margin_m - 1e-9)
    g = s.ground_bounds_m
    assert np.all(g[:2] < d[:2]) and np.all(g[2:] > d[2:])
    names = [m.name for m in s.meshes]
    assert names == ["ground_detail", "ground_far", "objects"]
    for m in s.meshes:
        assert m.texture.shape[1] % 4 == 0  # RGB rows need no GL unpack padding
    boxes = [o for o in s.objects if o.kind != "building"]
    buildings = [o for o in s.objects if o.kind == "building"]
    assert 0.8 * SMALL.num_objects <= len(boxes) <= SMALL.num_objects
    assert 0.5 * SMALL.num_buildings <= len(buildings) <= SMALL.num_buildings
    for o in s.objects:
        fp = o.footprint_m()
        dist = np.hypot(*(CAMS[:, None, :2] - fp[None]).transpose(2, 0, 1)).min()
        assert dist >= SMALL.keep_clear_m - 1e-9, (o.kind, dist)
    lo_h, hi_h = SMALL.object_height_m
    for o in boxes:
        scale = 2.0 if o.kind == "pillar" else 1.0  # pillars are twice as tall
        assert lo_h * scale <= o.height_m <= hi_h * scale
    clear = SMALL.building_clear_m
    for o in buildings:
        fp = o.footprint_m()
        inside = (
            (fp[:, 0] > lo[0] - clear)
            & (fp[:, 0] < hi[0] + clear)
            & (fp[:, 1] > lo[1] - clear)
            & (fp[:, 1] < hi[1] + clear)
        )
        assert not inside.any()
        assert SMALL.building_height_m[0] <= o.height_m <= SMALL.building_height_m[1]
    assert s.sun_direction() @ [0, 0, 1] == pytest.approx(
        math.sin(math.radians(SMALL.sun_elevation_deg))
    )


def test_scene_is_deterministic_per_seed():
    a, b, c = (build_scene(CAMS, SMALL, seed=k) for k in (3, 3, 4))
    for x, y in zip(a.meshes, b.meshes, strict=True):
        np.testing.assert_array_equal(x.texture, y.texture)
        np.testing.assert_array_equal(x.mesh.vertices, y.mesh.vertices)
    assert not np.array_equal(a.meshes[0].texture, c.meshes[0].texture)
    assert [o.center_m.tolist() for o in a.objects] != [o.center_m.tolist() for o in c.objects]


def test_textured_mesh_exports_to_trimesh():
    s = build_scene(
        CAMS[:1],
        SceneOptions(max_texture_px=256, far_texture_px=64, num_objects=2, num_buildings=1),
        seed=0,
    )
    tm = s.meshes[2].to_trimesh()
    assert tm.visual.kind == "texture" and len(tm.visual.uv) == len(tm.vertices)
