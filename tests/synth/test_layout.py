"""Layouts: schema, generators (hand-worked), seeds, defaults, and every bad-layout message."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
import yaml

from pipeline.errors import ConfigError, DegenerateInputError, InputError, SchemaError
from pipeline.geometry.angles import wrap
from pipeline.io.schema import SCHEMA_DIR, validate
from synth.dataset import ground_samples, visible_ground_mask
from synth.layout import (
    RenderOptions,
    SceneOptions,
    effective_layout,
    layout_from_mapping,
    load_layout,
    options_schema,
)
from synth.object_scene import GROUND_TYPE_SCHEMA

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
EXPECTED_COUNTS = {
    "grid_3x3": 9,
    "grid_5x5": 25,
    "ring_12": 12,
    "corridor_10": 10,
    "plaza_random_20": 20,
    "explicit_4": 4,
    "paper_grid_4": 16,
    "paper_grid_6": 36,
    "paper_grid_10": 100,
    "object_ring_48": 48,
    "object_ring_lowtex_48": 48,
}


def test_every_shipped_layout_is_listed_and_documented():
    names = {p.stem for p in CONFIGS}
    assert set(EXPECTED_COUNTS) <= names
    readme = (ROOT / "configs" / "README.md").read_text()
    for name in names:
        assert f"{name}.yaml" in readme, f"configs/README.md does not describe {name}.yaml"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_layout_validates_and_expands(path):
    data = yaml.safe_load(path.read_text())
    validate(data, "layout", str(path))
    layout = load_layout(path)
    assert layout.name == path.stem
    assert len(layout.cameras) == EXPECTED_COUNTS.get(path.stem, len(layout.cameras))
    assert len(set(layout.ids)) == len(layout.ids)
    validate(layout.spec, "layout", "effective")
    for c in layout.cameras:
        assert c.position_m[2] > 0 and abs(math.degrees(c.tilt_rad)) < 85


def _geometric_graph(layout, min_iou=0.1, max_yaw_change_deg=45.0):
    """Pairs whose ground footprints overlap (no occlusion) and headings differ < 45 deg."""
    pts = ground_samples(layout.cameras, 0.5, layout.render.overlap_range_m)
    masks = np.array(
        [visible_ground_mask(pts, c, None, layout.render.overlap_range_m) for c in layout.cameras]
    )
    g = nx.Graph()
    g.add_nodes_from(range(len(layout.cameras)))
    inter = masks.astype(float) @ masks.T.astype(float)
    cnt = masks.sum(1)
    for i in range(len(masks)):
        for j in range(i + 1, len(masks)):
            iou = inter[i, j] / (cnt[i] + cnt[j] - inter[i, j])
            dyaw = abs(wrap(layout.cameras[i].yaw_rad - layout.cameras[j].yaw_rad))
            if iou >= min_iou and math.degrees(dyaw) <= max_yaw_change_deg:
                g.add_edge(i, j, weight=iou)
    return g


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_layout_views_form_a_connected_network(path):
    """Neighbours share ground and look within 45 deg of each other; the graph connects."""
    layout = load_layout(path)
    g = _geometric_graph(layout)
    assert nx.is_connected(g), f"{path.stem}: components {list(nx.connected_components(g))}"
    # Every camera has at least two such neighbours (a cycle, not a bare tree), if N > 2.
    if len(layout.cameras) > 2:
        assert min(d for _, d in g.degree()) >= 2


def test_grid_generator_hand_worked():
    layout = layout_from_mapping(
        {
            "generator": {
                "type": "grid",
                "rows": 2,
                "cols": 3,
                "spacing_m": [2.0, 4.0],
                "origin_m": [10.0, 0.0],
                "yaw_deg": 30.0,
                "height_m": 2.5,
                "tilt_deg": 20.0,
                "roll_deg": -3.0,
            }
        }
    )
    assert layout.ids == ("cam_00", "cam_01", "cam_02", "cam_03", "cam_04", "cam_05")
    xy = np.array([c.position_m for c in layout.cameras])
    np.testing.assert_allclose(
        xy,
        [[8, 2, 2.5], [10, 2, 2.5], [12, 2, 2.5], [8, -2, 2.5], [10, -2, 2.5], [12, -2, 2.5]],
    )
    for c in layout.cameras:
        assert math.degrees(c.yaw_rad) == pytest.approx(30.0)
        assert math.degrees(c.tilt_rad) == pytest.approx(20.0)
        assert math.degrees(c.roll_rad) == pytest.approx(-3.0)
        # R = Rz(yaw) G: the optical axis points along yaw, tilted 20 deg down.
        axis = c.R_world_from_cam[:, 2]
        t, y = math.radians(20.0), math.radians(30.0)
        expected = [math.cos(t) * math.cos(y), math.cos(t) * math.sin(y), -math.sin(t)]
        np.testing.assert_allclose(axis, expected, atol=1e-12)


def test_ring_generator_faces_the_centre():
    layout = layout_from_mapping(
        {"generator": {"type": "ring", "count": 4, "radius_m": 5.0, "center_m": [1.0, 2.0]}}
    )
    xy = np.array([c.position_m[:2] for c in layout.cameras])
    np.testing.assert_allclose(xy, [[6, 2], [1, 7], [-4, 2], [1, -3]], atol=1e-12)
    yaws = [math.degrees(c.yaw_rad) for c in layout.cameras]
    np.testing.assert_allclose(yaws, [-180.0, -90.0, 0.0, 90.0], atol=1e-9)
    out = layout_from_mapping(
        {"generator": {"type": "ring", "count": 4, "radius_m": 5.0, "facing": "outward"}}
    )
    np.testing.assert_allclose(
        [math.degrees(c.yaw_rad) for c in out.cameras], [0.0, 90.0, -180.0, -90.0], atol=1e-9
    )


def test_line_generator_hand_worked():
    layout = layout_from_mapping(
        {
            "generator": {
                "type": "line",
                "count": 3,
                "spacing_m": 2.0,
                "start_m": [1.0, 1.0],
                "direction_deg": 90.0,
                "heading_offset_deg": -90.0,
            }
        }
    )
    np.testing.assert_allclose(
        [c.position_m[:2] for c in layout.cameras], [[1, 1], [1, 3], [1, 5]], atol=1e-12
    )
    assert all(abs(c.yaw_rad) < 1e-12 for c in layout.cameras)


def test_random_generator_spacing_seed_and_heading():
    spec = {
        "generator": {
            "type": "random",
            "count": 15,
            "region_m": [0, 0, 10, 8],
            "min_spacing_m": 1.5,
            "yaw_deg": 45.0,
            "yaw_jitter_deg": 10.0,
        }
    }
    a = layout_from_mapping(spec, seed=3)
    b = layout_from_mapping(spec, seed=3)
    c = layout_from_mapping(spec, seed=4)
    pa = np.array([x.position_m for x in a.cameras])
    np.testing.assert_array_equal(pa, np.array([x.position_m for x in b.cameras]))
    assert not np.allclose(pa, np.array([x.position_m for x in c.cameras]))
    d = np.hypot(*(pa[:, None, :2] - pa[None, :, :2]).transpose(2, 0, 1))
    assert d[~np.eye(15, dtype=bool)].min() >= 1.5
    assert pa[:, 0].min() >= 0 and pa[:, 0].max() <= 10 and pa[:, 1].max() <= 8
    yaws = np.degrees([x.yaw_rad for x in a.cameras])
    assert yaws.min() >= 35.0 and yaws.max() <= 55.0 and yaws.std() > 2.0
    toward = layout_from_mapping(
        {"generator": {**spec["generator"], "heading": "toward_center", "yaw_jitter_deg": 0.0}},
        seed=3,
    )
    for cam in toward.cameras:
        to_centre = np.array([5.0, 4.0]) - cam.position_m[:2]
        assert wrap(cam.yaw_rad - math.atan2(to_centre[1], to_centre[0])) == pytest.approx(0.0)


def test_ranges_are_drawn_within_bounds_and_fixed_values_kept(rng):
    seed = int(rng.integers(0, 2**31))
    layout = layout_from_mapping(
        {
            "generator": {
                "type": "grid",
                "rows": 4,
                "cols": 4,
                "spacing_m": 3.0,
                "height_m": [2.0, 4.0],
                "tilt_deg": [10.0, 30.0],
                "roll_deg": [-5, 5],
            }
        },
        seed=seed,
    )
    h = np.array([c.position_m[2] for c in layout.cameras])
    t = np.degrees([c.tilt_rad for c in layout.cameras])
    r = np.degrees([c.roll_rad for c in layout.cameras])
    assert 2.0 <= h.min() and h.max() <= 4.0 and h.std() > 0.1
    assert 10.0 <= t.min() and t.max() <= 30.0 and t.std() > 1.0
    assert -5.0 <= r.min() and r.max() <= 5.0 and r.std() > 0.5


def test_image_format_from_fov_or_focal():
    a = layout_from_mapping(
        {"image": {"width": 800, "height": 600, "hfov_deg": 90.0}, "cameras": [_cam("a")]}
    )
    k = a.cameras[0].intrinsics
    assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx((400.0, 400.0, 399.5, 299.5))
    b = layout_from_mapping(
        {
            "image": {"width": 640, "height": 480, "fx": 500.0, "fy": 510.0, "cx": 300.0},
            "cameras": [
                _cam("a"),
                {**_cam("b"), "image": {"width": 320, "height": 240, "hfov_deg": 60.0}},
            ],
        }
    )
    ka, kb = b.cameras[0].intrinsics, b.cameras[1].intrinsics
    assert (ka.fx, ka.fy, ka.cx, ka.cy) == (500.0, 510.0, 300.0, 239.5)
    assert (kb.width, kb.height) == (320, 240) and kb.cx == 159.5
    assert kb.fx == pytest.approx(160.0 / math.tan(math.radians(30.0)))


def test_effective_layout_fills_defaults_and_reproduces_the_cameras(tmp_path):
    layout = load_layout(ROOT / "configs" / "plaza_random_20.yaml", seed=7)
    spec = layout.spec
    assert spec["seed"] == 7 and spec["name"] == "plaza_random_20"
    assert set(spec["scene"]) == set(SceneOptions.__dataclass_fields__)
    assert set(spec["render"]) == set(RenderOptions.__dataclass_fields__)
    assert spec["image"] == {"width": 640, "height": 480, "hfov_deg": 70.0}  # cx derived
    assert spec["generator"]["max_attempts"] == 1000
    path = tmp_path / "layout.yaml"
    path.write_text(yaml.safe_dump(spec))
    again = load_layout(path)  # no --seed: the recorded one
    assert again.spec == spec
    for a, b in zip(layout.cameras, again.cameras, strict=True):
        np.testing.assert_array_equal(a.position_m, b.position_m)
        assert (a.yaw_rad, a.tilt_rad, a.roll_rad) == (b.yaw_rad, b.tilt_rad, b.roll_rad)
    assert effective_layout(spec, str(path)) == spec  # idempotent


def test_overrides_reach_the_options_and_unknown_ones_are_refused():
    path = ROOT / "configs" / "grid_3x3.yaml"
    layout = load_layout(
        path,
        [
            "render.noise_sigma_grey=2.5",
            "image.width=320",
            "image.height=240",
            "scene.num_objects=3",
        ],
    )
    assert layout.render.noise_sigma_grey == 2.5 and layout.scene.num_objects == 3
    assert layout.cameras[0].intrinsics.width == 320
    with pytest.raises(SchemaError, match=r"grid_3x3\.yaml: at scene: unknown key 'bogus'"):
        load_layout(path, ["scene.bogus=1"])


def test_options_schema_matches_the_dataclasses():
    schema = json.loads((SCHEMA_DIR / "layout.schema.json").read_text())
    for name, cls in (("scene", SceneOptions), ("render", RenderOptions)):
        expected = options_schema(cls, schema["$defs"][name]["description"])
        if name == "scene":  # the scene kind (synth/object_scene.py), not a field
            expected["properties"] = {"type": GROUND_TYPE_SCHEMA, **expected["properties"]}
        assert schema["$defs"][name] == expected, (
            f"data_schema/layout.schema.json $defs.{name} is out of date with "
            f"synth.layout.{cls.__name__}; expected:\n{json.dumps(expected, indent=2)}"
        )


def _cam(cid, **kw):
    return {
        "id": cid,
        "position_m": [0.0, 0.0, 3.0],
        "yaw_deg": 0.0,
        "tilt_deg": 30.0,
        "roll_deg": 0.0,
        **kw,
    }


@pytest.mark.parametrize(
    "data, error, match",
    [
        (
            {"cameras": [_cam("a")], "colour": 1},
            SchemaError,
            r"lay\.yaml: at \(top level\): unknown key 'colour'; allowed keys: cameras, ",
        ),
        (
            {"cameras": [_cam("a", fov=3)]},
            SchemaError,
            r"at cameras\[0\]: unknown key 'fov'; allowed keys: id, image, position_m",
        ),
        (
            {"generator": {"type": "grid", "rows": 2, "cols": 2, "spacing_m": 1, "radius_m": 3}},
            SchemaError,
            r"at generator: unknown key 'radius_m'; allowed keys: .*rows",
        ),
        (
            {"generator": {"type": "spiral", "count": 3}},
            SchemaError,
            r"at generator\.type: 'spiral' is not one of",
        ),
        (
            {"cameras": [_cam("a")], "render": {"noise": 1}},
            SchemaError,
            r"at render: unknown key 'noise'; allowed keys: ",
        ),
        (
            {"cameras": [_cam("a", tilt_deg=90.0)]},
            DegenerateInputError,
            r"lay\.yaml: camera 'a' \(cameras\[0\]\): tilt 90\.00 deg .* vertical",
        ),
        (
            {"cameras": [_cam("a"), _cam("b", tilt_deg=-88.0)]},
            DegenerateInputError,
            r"camera 'b' \(cameras\[1\]\): tilt -88\.00 deg",
        ),
        (
            {"generator": {"type": "line", "count": 2, "spacing_m": 1, "tilt_deg": [80, 89]}},
            DegenerateInputError,
            r"camera 'cam_0\d'.*vertical",
        ),
        ({"cameras": []}, ConfigError, r"lay\.yaml: cameras is empty: a layout needs at least"),
        (
            {"generator": {"type": "ring", "count": 0, "radius_m": 3}},
            SchemaError,
            r"at generator\.count: 0 is less than the minimum of 1",
        ),
        ({}, ConfigError, r"give either cameras \(an explicit list\) or generator"),
        (
            {"cameras": [_cam("a")], "generator": {"type": "ring", "count": 3, "radius_m": 3}},
            ConfigError,
            r"give either cameras .* not both or neither",
        ),
        (
            {"image": {"width": 640, "height": 480, "fx": 0.0}, "cameras": [_cam("a")]},
            ConfigError,
            r"lay\.yaml: image: fx must be a positive focal length, got 0",
        ),
        (
            {
                "image": {"width": 640, "height": 480, "fx": 500.0, "fy": -1.0},
                "cameras": [_cam("a")],
            },
            ConfigError,
            r"image: fy must be a positive focal length",
        ),
        (
            {"cameras": [_cam("a", image={"width": 64, "height": 48, "fx": -5.0})]},
            ConfigError,
            r"camera 'a' \(cameras\[0\]\): image: fx must be a positive focal length, got -5",
        ),
        (
            {"image": {"width": 640, "height": 480, "hfov_deg": 0.0}, "cameras": [_cam("a")]},
            SchemaError,
            r"at image\.hfov_deg: 0\.0 is less than or equal to the minimum of 0",
        ),
        (
            {
                "image": {"width": 640, "height": 480, "hfov_deg": 60.0, "fx": 400.0},
                "cameras": [_cam("a")],
            },
            ConfigError,
            r"give either hfov_deg or fx",
        ),
        (
            {"image": {"width": 640, "height": 480}, "cameras": [_cam("a")]},
            ConfigError,
            r"give either hfov_deg or fx",
        ),
        (
            {"cameras": [_cam("a"), _cam("b"), _cam("a")]},
            ConfigError,
            r"camera 'a' \(cameras\[2\]\): id 'a' is used twice \(also cameras\[0\]\)",
        ),
        (
            {"cameras": [_cam("a", position_m=[0, 0, -1.0])]},
            ConfigError,
            r"camera 'a'.*position_m z = -1\.0 m: cameras must be above the ground",
        ),
        (
            {
                "generator": {
                    "type": "random",
                    "count": 50,
                    "region_m": [0, 0, 3, 3],
                    "min_spacing_m": 2.0,
                    "max_attempts": 50,
                }
            },
            ConfigError,
            r"could place only \d of 50 cameras at least 2\.0 m apart",
        ),
        (
            {"generator": {"type": "random", "count": 2, "region_m": [0, 0, -3, 3]}},
            ConfigError,
            r"region_m must be \[x_min, y_min, x_max, y_max\]",
        ),
        (
            {"cameras": [_cam("a")], "scene": {"object_height_m": [2.0, 1.0]}},
            ConfigError,
            r"scene\.object_height_m must be \[low, high\] with 0 < low <= high",
        ),
        (
            {"cameras": [_cam("a")], "render": {"znear_m": 5.0, "zfar_m": 1.0}},
            ConfigError,
            r"render\.znear_m must be below render\.zfar_m",
        ),
    ],
)
def test_bad_layouts_are_refused_with_a_clear_message(data, error, match):
    with pytest.raises(error, match=match):
        layout_from_mapping(data, "lay.yaml")


def test_bad_layout_files(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.yaml: cannot read layout"):
        load_layout(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("generator: [unclosed\n")
    with pytest.raises(SchemaError, match=r"bad\.yaml: not valid YAML"):
        load_layout(bad)
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(SchemaError, match=r"bad\.yaml: a layout is a mapping of keys, got list"):
        load_layout(bad)


def test_render_command_parses_and_refuses_a_non_empty_folder(tmp_path):
    from pipeline.cli.render import add_parser, run_render_command

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    (tmp_path / "keep.txt").write_text("x")
    args = parser.parse_args(
        [
            "render",
            str(ROOT / "configs" / "grid_3x3.yaml"),
            "--out",
            str(tmp_path),
            "--seed",
            "5",
            "--set",
            "scene.num_objects=2",
        ]
    )
    assert args.seed == 5 and args.overrides == ["scene.num_objects=2"] and not args.force
    with pytest.raises(InputError, match=r"folder is not empty; pass --force to overwrite"):
        run_render_command(args)
    assert (tmp_path / "keep.txt").read_text() == "x"
    args = parser.parse_args(
        [
            "render",
            str(ROOT / "configs" / "grid_3x3.yaml"),
            "--out",
            str(tmp_path / "o"),
            "--set",
            "scene.bogus=1",
        ]
    )
    with pytest.raises(SchemaError, match=r"unknown key 'bogus'"):
        run_render_command(args)
