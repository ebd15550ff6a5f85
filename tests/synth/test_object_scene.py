"""The object-centred scene: layout keys and schema, geometry, rendering, and the
measured failure of two-view yaws on a narrow-field object ring (configs/object_ring_48.yaml).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial import ConvexHull

from pipeline.errors import ConfigError, SchemaError
from pipeline.io.schema import SCHEMA_DIR, validate
from synth.edge_truth import edge_z_scores, summarize_z
from synth.layout import SceneOptions, layout_from_mapping, load_layout, options_schema
from synth.object_scene import (
    GROUND_TYPE_SCHEMA,
    ObjectSceneOptions,
    _outline,
    build_object_scene,
    facing_mask,
)
from synth.render import Renderer, project_points
from tests.synth.test_render import _polygon_moments

ROOT = Path(__file__).resolve().parents[2]
RING = ROOT / "configs" / "object_ring_48.yaml"


def _cams(n=3):
    return [
        {
            "id": f"c{i}",
            "position_m": [10 * math.cos(a), 10 * math.sin(a), 0.9],
            "yaw_deg": math.degrees(a) + 180,
            "tilt_deg": 3.0,
            "roll_deg": 0.0,
        }
        for i, a in enumerate(np.radians([0.0, 7.5, 15.0][:n]))
    ]


def test_object_ring_layout_validates_and_keeps_the_object_options():
    data = yaml.safe_load(RING.read_text())
    validate(data, "layout", str(RING))
    layout = load_layout(RING)
    assert isinstance(layout.scene, ObjectSceneOptions) and len(layout.cameras) == 48
    assert layout.scene.footprint_m == (0.6, 0.6) and layout.scene.height_m == 0.6
    validate(layout.spec, "layout", "effective")
    assert layout.spec["scene"]["type"] == "object"
    assert set(layout.spec["scene"]) == set(ObjectSceneOptions.__dataclass_fields__)
    # The effective layout reproduces itself.
    again = layout_from_mapping(yaml.safe_load(yaml.safe_dump(layout.spec)), "again")
    assert again.spec == layout.spec and again.scene == layout.scene
    for c in layout.cameras:
        k = c.intrinsics
        assert math.degrees(2 * math.atan(k.width / 2 / k.fx)) == pytest.approx(8.0)


def test_object_scene_schema_matches_the_dataclass():
    schema = json.loads((SCHEMA_DIR / "layout.schema.json").read_text())
    got = schema["$defs"]["object_scene"]
    assert got == options_schema(ObjectSceneOptions, got["description"])
    assert schema["$defs"]["scene"]["properties"]["type"] == GROUND_TYPE_SCHEMA


def test_ground_scene_is_the_default_and_type_ground_changes_nothing():
    plain = layout_from_mapping({"cameras": _cams()})
    typed = layout_from_mapping({"cameras": _cams(), "scene": {"type": "ground"}})
    assert typed.spec == plain.spec and "type" not in plain.spec["scene"]
    assert isinstance(typed.scene, SceneOptions) and typed.scene == SceneOptions()


@pytest.mark.parametrize(
    ("scene", "error", "match"),
    [
        ({"type": "object", "bogus": 1}, SchemaError, r"at scene: unknown key 'bogus'"),
        ({"type": "object", "num_objects": 3}, SchemaError, r"unknown key 'num_objects'"),
        ({"type": "ground", "shape": "box"}, SchemaError, r"unknown key 'shape'"),
        ({"type": "teapot"}, SchemaError, r"at scene\.type"),
        ({"type": "object", "shape": "cone"}, SchemaError, r"at scene\.shape"),
        (
            {"type": "object", "footprint_m": [0.5, 0.0]},
            ConfigError,
            r"scene\.footprint_m: both extents must be > 0 m",
        ),
        ({"type": "object", "ground_rgb": [0.5, 2.0, 0.5]}, ConfigError, r"scene\.ground_rgb"),
    ],
)
def test_bad_object_scene_keys_are_refused_with_one_line(scene, error, match):
    with pytest.raises(error, match=match):
        layout_from_mapping({"cameras": _cams(), "scene": scene}, "x.yaml")


@pytest.mark.parametrize("shape", ["cylinder", "box"])
def test_surface_samples_lie_on_the_object_with_outward_normals(shape):
    opts = ObjectSceneOptions(
        shape=shape,
        center_m=(1.0, -2.0),
        footprint_m=(0.8, 0.5),
        yaw_deg=30.0,
        base_m=0.2,
        height_m=0.7,
    )
    scene = build_object_scene(opts, seed=3)
    p, n = scene.surface_points_m, scene.surface_normals
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    assert p[:, 2].min() > 0.2 and p[:, 2].max() == pytest.approx(0.9)
    # In the object's own frame every side sample is on the outline (ellipse or box).
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    local = (p[:, :2] - [1.0, -2.0]) @ np.array([[c, -s], [s, c]])
    side = n[:, 2] == 0
    if shape == "box":
        on = np.isclose(np.abs(local[side, 0]), 0.4) | np.isclose(np.abs(local[side, 1]), 0.25)
        assert on.all()
    else:  # on the 64-gon inscribed in the ellipse: within its sagitta
        r = np.hypot(local[side, 0] / 0.4, local[side, 1] / 0.25)
        assert np.all((r <= 1 + 1e-9) & (r >= math.cos(math.pi / 64) - 1e-9))
    # Outward: the centre lies behind every side sample.
    centre = np.array([1.0, -2.0])
    assert np.all(np.einsum("ij,ij->i", p[side, :2] - centre, n[side, :2]) > 0)
    # A camera sees roughly half of the side wall (facing samples).
    seen = facing_mask(p, n, np.array([11.0, -2.0, 0.5]))
    assert 0.4 < seen[side].mean() < 0.6


def test_scene_is_seeded():
    a = build_object_scene(ObjectSceneOptions(), seed=1)
    b = build_object_scene(ObjectSceneOptions(), seed=1)
    c = build_object_scene(ObjectSceneOptions(), seed=2)
    assert all(np.array_equal(x.texture, y.texture) for x, y in zip(a.meshes, b.meshes, strict=True))
    assert not np.array_equal(a.meshes[0].texture, c.meshes[0].texture)


def test_the_whole_object_is_in_view_of_every_camera():
    """Every corner of the object (bottom and top outline) projects inside every image
    of the shipped ring, at least 10 px from the border."""
    layout = load_layout(RING)
    opts = layout.scene
    ring = _outline(opts)[:-1]
    corners = np.vstack(
        [np.column_stack([ring, np.full(len(ring), z)]) for z in (opts.base_m, opts.height_m)]
    )
    for cam in layout.cameras:
        k = cam.intrinsics
        uv, z = project_points(corners, cam.R_world_from_cam, cam.position_m, k)
        assert np.all(z > 0), cam.id
        assert uv[:, 0].min() > 10 and uv[:, 0].max() < k.width - 11, cam.id
        assert uv[:, 1].min() > 10 and uv[:, 1].max() < k.height - 11, cam.id


@pytest.mark.slow
@pytest.mark.render
def test_object_silhouette_matches_the_opencv_projection(require_gl):
    """Rendered flat in one colour over the plain ground, the object's outline has the
    area and centroid of the convex hull of its projected corners (the tolerances of
    tests/synth/test_render.py's box test)."""
    layout = load_layout(RING)
    opts = replace(
        layout.scene, shading="flat", ground_rgb=(0.5, 0.5, 0.5), sky_rgb=(0.5, 0.5, 0.5)
    )
    scene = build_object_scene(opts, layout.seed)
    dark = np.full((4, 4, 3), 40, np.uint8)
    meshes = tuple(replace(m, texture=dark) if m.name != "ground" else m for m in scene.meshes)
    scene = replace(scene, meshes=meshes)
    ring = _outline(opts)[:-1]
    corners = np.vstack(
        [np.column_stack([ring, np.full(len(ring), z)]) for z in (opts.base_m, opts.height_m)]
    )
    for cam in layout.cameras[::12]:
        k = cam.intrinsics
        with Renderer(scene, layout.render, k.width, k.height) as r:
            color, depth = r.render(cam)
        uv, z = project_points(corners, cam.R_world_from_cam, cam.position_m, k)
        area, centroid = _polygon_moments(uv[ConvexHull(uv).vertices])
        alpha = np.clip((128.0 - color.astype(float).mean(2)) / (128.0 - 40.0), 0.0, 1.0)
        rr, cc = np.mgrid[0 : k.height, 0 : k.width]
        got = np.array([(alpha * cc).sum(), (alpha * rr).sum()]) / alpha.sum()
        assert alpha.sum() == pytest.approx(area, rel=2e-3), cam.id
        assert np.hypot(*(got - centroid)) < 0.05, (cam.id, got - centroid)
        # Depth at the object's middle: its front surface, distance minus the radius.
        c = np.rint(
            project_points(np.array([[0.0, 0.0, 0.3]]), cam.R_world_from_cam, cam.position_m, k)[0][
                0
            ]
        ).astype(int)
        front = np.hypot(*cam.position_m[:2]) - 0.3
        assert depth[c[1], c[0]] == pytest.approx(front, rel=5e-3), cam.id


@pytest.mark.slow
@pytest.mark.render
def test_object_ring_dataset_truth(require_gl, object_ring_small):
    """The small ring's ground truth: yaws and positions of the layout, every pair of
    neighbours listed with a large overlap, no pair more than 180 deg apart."""
    gt = object_ring_small.ground_truth
    layout = load_layout(RING)
    for c, t in zip(layout.cameras[:8], gt.cameras, strict=True):
        assert c.id == t.id and t.yaw_rad == pytest.approx(c.yaw_rad, abs=1e-12)
        np.testing.assert_allclose(t.position_m, c.position_m, atol=1e-12)
    overlap = {(p.source, p.target): p.overlap for p in gt.pairs}
    ids = [c.id for c in gt.cameras]
    for a, b in zip(ids, ids[1:], strict=False):
        # Neighbours 7.5 deg apart see nearly the same half of the cylinder.
        assert overlap[(a, b)] > 0.85, (a, b)
    assert len(gt.pairs) == len(ids) * (len(ids) - 1) // 2  # 8 cameras span 52.5 deg


@pytest.mark.slow
@pytest.mark.render
def test_object_ring_two_view_sigmas_cover_their_errors(require_gl, object_ring_small):
    """No |z| above 5, std of z below 2, on the two-view sigmas alone.

    Measured on the first 8 cameras (28 two-view pairs) before the given fit's bound
    (pipeline/two_view/upright.py, U5) and the yaw starts (U6): std of z 48.8, 10 pairs
    with |z| > 5 (e.g. cam_02-cam_03, true -5.71 deg, measured +2.95 deg, sigma 0.20 deg,
    z = 44). Now: std of z 0.84 (the test below).
    """
    edges = edge_z_scores(object_ring_small.out_dir, object_ring_small.ground_truth)
    s = summarize_z(edges)
    assert s.count >= 20
    assert s.count_abs_z_gt_5 == 0 and s.std_z < 2.0


@pytest.mark.slow
@pytest.mark.render
def test_object_ring_kept_edges_have_honest_sigmas(require_gl, object_ring_small):
    """Issue 9 item 1 on the ring with exact truth: the verified edges' final sigmas cover
    their errors (gravity 0.5 deg off and focal lengths 2 % off, both stated).

    Measured on the first 8 cameras: 28 of 28 pairs kept, std of z 0.84, max |z| 2.46. The
    yaw starts (two_view/upright.py U6) put every pair in its true basin, so U5's bound is
    not applied and the prior's sigma, with the focal lengths' share (U7), stands; with
    the bound on every pair it was std 0.15 (sigmas 7-13 deg for errors up to 8 deg), and
    before it 48.8 (the test above).
    """
    import json

    from pipeline.geometry.angles import wrap

    truth = {c.id: c.yaw_rad for c in object_ring_small.ground_truth.cameras}
    edges = json.loads((object_ring_small.out_dir / "edges.json").read_text())
    z = np.array(
        [
            wrap(k["eta_rad"] - (truth[k["source"]] - truth[k["target"]])) / k["eta_sigma_rad"]
            for k in edges["kept"]
        ]
    )
    assert z.size >= 24
    assert 0.8 <= z.std() <= 1.25 and np.abs(z).max() < 5.0, (z.std(), np.abs(z).max())


@pytest.mark.slow
@pytest.mark.render
def test_object_ring_multi_view_refinement_cures_the_ambiguity(require_gl, object_ring_small):
    """Issue 9 item 6, the cure with exact truth: the tracks tie the views together and the
    gravity-constrained bundle adjustment recovers the ring that pairs cannot.

    Measured on the first 8 cameras: two-step RMS 1.01 deg aligned (max 1.83), refined
    0.034 deg (max 0.070); the gravity prior's sigma estimated from the images 0.456 deg
    for the 0.5 deg the layout's gravity noise has (and cameras.yaml states).
    """
    import json

    res = json.loads((object_ring_small.out_dir / "result.json").read_text())
    m = res["metrics"]
    (comp,) = res["refinement"]["components"]
    assert comp["accepted"], comp["reason"]
    assert m["yaw_rms_aligned_deg"] < 0.1 and m["yaw_max_aligned_deg"] < 0.2, m
    assert m["yaw_rms_aligned_deg"] < m["yaw_rms_aligned_two_step_deg"]
    # The gravity really is 0.5 deg off per axis (and stated so): the estimate finds it,
    # and the adjustment refines it.
    assert comp["gravity_refined"] and 0.3 < comp["gravity_sigma_deg"] < 0.75, comp
    # The reported sigmas went through the track jackknife (refine.sigma_jackknife_groups).
    assert comp["sigma_jackknife_factor"] is not None and comp["sigma_jackknife_factor"] > 0
    # Every estimated camera carries its refined gravity and a sigma that covers its error.
    for c in res["cameras"]:
        if c.get("yaw_refined"):
            assert c["gravity_change_deg"] is not None
            assert abs(c["yaw_error_aligned_deg"]) <= 4 * c["yaw_sigma_deg"] + 0.02, c
