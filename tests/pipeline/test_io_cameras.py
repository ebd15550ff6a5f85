"""cameras.yaml: schema, value checks with messages, gravity conventions, round trip."""

from __future__ import annotations

import copy
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.errors import DegenerateInputError, InputError, SchemaError
from pipeline.geometry.rotation import rot_y, rot_z
from pipeline.io.cameras import (
    cameras_from_mapping,
    load_cameras,
    make_camera,
    write_cameras,
)
from pipeline.io.schema import SCHEMA_DIR, validate
from pipeline.scene.cameras import CameraIntrinsics, CameraSet

INTR = {"fx": 500.0, "fy": 500.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}


def _doc(**overrides):
    doc = {
        "cameras": [
            {
                "id": "a",
                "image": "a.png",
                "intrinsics": dict(INTR),
                "tilt_deg": 10.0,
                "roll_deg": 0.0,
            },
            {"id": "b", "image": "b.png", "intrinsics": dict(INTR), "gravity": [0.0, 1.0, 0.0]},
        ]
    }
    doc.update(overrides)
    return doc


def _write(tmp_path: Path, doc) -> Path:
    path = tmp_path / "cameras.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_example_file_loads():
    cs = load_cameras(SCHEMA_DIR / "examples" / "cameras.example.yaml")
    assert cs.ids == ("cam_00", "cam_01")
    assert cs.anchor == "cam_00" and cs.anchor_index == 0
    assert cs["cam_00"].gravity_sigma_rad == pytest.approx(math.radians(0.5))
    assert cs["cam_01"].distortion == (-0.12, 0.03, 0.0, 0.0, 0.0)
    assert cs["cam_00"].height_m == 3.0 and cs["cam_01"].height_m is None


def test_intrinsics_K_hand_worked():
    k = CameraIntrinsics(fx=500.0, fy=510.0, cx=319.5, cy=239.5, width=640, height=480)
    np.testing.assert_array_equal(k.K, [[500.0, 0.0, 319.5], [0.0, 510.0, 239.5], [0, 0, 1]])
    assert math.degrees(k.hfov_rad) == pytest.approx(2 * math.degrees(math.atan(0.64)))


def test_image_paths_resolve_against_the_file_folder(tmp_path):
    sub = tmp_path / "data"
    sub.mkdir()
    cs = load_cameras(_write(sub, _doc()))
    assert cs["a"].image == (sub / "a.png").resolve()
    assert cs.anchor == "a"  # default anchor: the first camera (CONVENTIONS.md)


def test_tilt_roll_gives_the_conventional_down_vector():
    # d = G^T (0, 0, -1) with G = Ry(tilt) C0 Rz(roll):
    # d = (sin(roll) cos(tilt), cos(roll) cos(tilt), sin(tilt)), typed in for 20/10 deg.
    doc = _doc()
    doc["cameras"][0].update(tilt_deg=20.0, roll_deg=10.0)
    cam = cameras_from_mapping(doc)["a"]
    t, r = math.radians(20.0), math.radians(10.0)
    expected = [math.sin(r) * math.cos(t), math.cos(r) * math.cos(t), math.sin(t)]
    np.testing.assert_allclose(cam.down_cam, expected, atol=1e-12)
    np.testing.assert_allclose(cam.G @ cam.down_cam, [0.0, 0.0, -1.0], atol=1e-12)
    C0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    np.testing.assert_allclose(cam.G, rot_y(t) @ C0 @ rot_z(r), atol=1e-12)


def test_gravity_vector_and_tilt_roll_agree():
    t = math.radians(15.0)
    doc = _doc()
    doc["cameras"][1]["gravity"] = [0.0, math.cos(t), math.sin(t)]
    doc["cameras"][0].update(tilt_deg=15.0, roll_deg=0.0)
    cs = cameras_from_mapping(doc)
    np.testing.assert_allclose(cs["a"].G, cs["b"].G, atol=1e-12)


def test_slightly_non_unit_gravity_is_normalised_with_warning(caplog):
    doc = _doc()
    doc["cameras"][1]["gravity"] = [0.0, 1.03, 0.0]
    with caplog.at_level(logging.WARNING, logger="pipeline.io.cameras"):
        cam = cameras_from_mapping(doc, source="x/cameras.yaml")["b"]
    np.testing.assert_allclose(cam.down_cam, [0.0, 1.0, 0.0])
    assert "camera 'b'" in caplog.text and "normalised" in caplog.text


@pytest.mark.parametrize(
    "mutate, error, match",
    [
        (
            lambda d: d["cameras"][1].update(gravity=[0.0, 0.0, 0.0]),
            InputError,
            r"cams\.yaml: camera 'b' \(cameras\[1\]\): gravity .* is zero",
        ),
        (
            lambda d: d["cameras"][1].update(gravity=[0.0, 2.0, 0.0]),
            InputError,
            r"camera 'b'.*unit vector, got norm 2",
        ),
        (
            lambda d: d["cameras"][1].update(gravity=[0.0, 0.0, 1.0]),
            DegenerateInputError,
            r"camera 'b'.*vertical",
        ),
        (
            lambda d: d["cameras"][1].update(gravity=[0.0, 0.02, -0.9998]),
            DegenerateInputError,
            r"camera 'b'.*vertical",
        ),
        (
            lambda d: d["cameras"][0].update(tilt_deg=88.0),
            DegenerateInputError,
            r"camera 'a'.*vertical",
        ),
        (
            lambda d: d["cameras"][0]["intrinsics"].update(fx=0.0),
            SchemaError,
            r"cams\.yaml: at cameras\[0\]\.intrinsics\.fx",
        ),
        (
            lambda d: d["cameras"][0]["intrinsics"].update(fy=-3.0),
            SchemaError,
            r"at cameras\[0\]\.intrinsics\.fy",
        ),
        (
            lambda d: d["cameras"][0]["intrinsics"].update(fx=0.5),
            InputError,
            r"camera 'a'.*intrinsics\.fx = 0\.5 px gives a field of view",
        ),
        (
            lambda d: d["cameras"][0]["intrinsics"].update(fy=1e6),
            InputError,
            r"camera 'a'.*intrinsics\.fy = 1e\+06 px",
        ),
        (
            lambda d: d["cameras"][0]["intrinsics"].update(cx=700.0),
            InputError,
            r"camera 'a'.*intrinsics\.cx = 700\.0 lies outside",
        ),
        (
            lambda d: d["cameras"][1].update(id="a"),
            InputError,
            r"camera 'a' \(cameras\[1\]\): id 'a' is used twice \(also cameras\[0\]\)",
        ),
        (
            lambda d: d["cameras"][1].update(image="./a.png"),
            InputError,
            r"camera 'b'.*image './a.png' is also the image of camera 'a'",
        ),
        (
            lambda d: d.update(anchor="zz"),
            InputError,
            r"cams\.yaml: anchor 'zz' is not a camera id; known: a, b",
        ),
        (
            lambda d: d["cameras"][0].update(colour="red"),
            SchemaError,
            r"cams\.yaml: at cameras\[0\]: unknown key 'colour'; allowed keys: distortion, ",
        ),
        (
            lambda d: d["cameras"][0]["intrinsics"].update(f=3),
            SchemaError,
            r"at cameras\[0\]\.intrinsics: unknown key 'f'; allowed keys: cx, cy, fx",
        ),
        (lambda d: d.update(yaw_deg=3), SchemaError, r"unknown key 'yaw_deg'"),
        (lambda d: d.update(cameras=[]), SchemaError, r"at cameras: \[\] should be non-empty"),
        (
            lambda d: d["cameras"][1].update(tilt_deg=3.0),
            SchemaError,
            r"camera 'b'.*either gravity or tilt_deg and roll_deg, not both",
        ),
        (
            lambda d: d["cameras"][0].pop("roll_deg"),
            SchemaError,
            r"camera 'a'.*roll_deg is missing",
        ),
        (lambda d: d["cameras"][1].pop("gravity"), SchemaError, r"camera 'b'.*neither is given"),
        (
            lambda d: d["cameras"][0].update(distortion=[0.1, 0.0, 0.0, 0.0, 0.0, 0.0]),
            InputError,
            r"camera 'a'.*distortion has 6 values",
        ),
        (
            lambda d: d["cameras"][0].update(gravity_sigma_deg=-1.0),
            SchemaError,
            r"at cameras\[0\]\.gravity_sigma_deg",
        ),
        (
            lambda d: d["cameras"][0].update(focal_sigma_percent=60.0),
            SchemaError,
            r"at cameras\[0\]\.focal_sigma_percent: 60\.0 is greater than the maximum of 50",
        ),
    ],
)
def test_bad_cameras_files_are_refused_with_named_camera(tmp_path, mutate, error, match):
    doc = _doc()
    mutate(doc)
    path = tmp_path / "cams.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(error, match=match):
        load_cameras(path)


def test_unreadable_and_non_yaml_files(tmp_path):
    with pytest.raises(InputError, match=r"nope\.yaml: cannot read cameras file"):
        load_cameras(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("cameras: [unclosed\n")
    with pytest.raises(SchemaError, match=r"bad\.yaml: not valid YAML"):
        load_cameras(bad)
    binary = tmp_path / "image.yaml"  # e.g. a PNG given as the cameras file
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(SchemaError, match=r"image\.yaml: cameras file is not UTF-8 text"):
        load_cameras(binary)


def test_write_load_round_trip_is_exact(tmp_path, rng):
    cams = []
    for i in range(4):
        k = CameraIntrinsics(
            fx=float(rng.uniform(400, 600)),
            fy=float(rng.uniform(400, 600)),
            cx=float(rng.uniform(300, 340)),
            cy=float(rng.uniform(220, 260)),
            width=640,
            height=480,
        )
        cams.append(
            make_camera(
                f"c{i}",
                tmp_path / "images" / f"c{i}.png",
                k,
                tilt_rad=float(rng.uniform(-0.5, 1.0)),
                roll_rad=float(rng.uniform(-0.3, 0.3)),
                distortion=(0.01 * i, 0.0, 0.0, 0.0) if i % 2 else (),
                gravity_sigma_rad=0.01 * i,
                height_m=None if i == 3 else 2.5 + i,
                focal_sigma_rel=None if i == 1 else 0.01 * i,
            )
        )
    cs = CameraSet(cameras=tuple(cams), anchor="c2")
    path = write_cameras(tmp_path / "cameras.yaml", cs)
    text = path.read_text()
    assert "image: images/c0.png" in text  # relative to the file
    assert "yaw" not in text and "tilt_deg" not in text  # the contract: down vector only
    validate(yaml.safe_load(text), "cameras", str(path))
    back = load_cameras(path)
    assert back.ids == cs.ids and back.anchor == "c2"
    for a, b in zip(cs.cameras, back.cameras, strict=True):
        assert b.image == a.image.resolve()
        assert b.intrinsics == a.intrinsics
        assert b.distortion == a.distortion and b.height_m == a.height_m
        assert b.gravity_sigma_rad == pytest.approx(a.gravity_sigma_rad, abs=1e-15)
        # Not stated stays not stated (the config's default), 0 stays exact.
        assert (b.focal_sigma_rel is None) == (a.focal_sigma_rel is None)
        if a.focal_sigma_rel is not None:
            assert b.focal_sigma_rel == pytest.approx(a.focal_sigma_rel, abs=1e-15)
        np.testing.assert_allclose(b.down_cam, a.down_cam, rtol=0, atol=1e-15)
        np.testing.assert_allclose(b.G, a.G, rtol=0, atol=1e-12)


def test_camera_set_lookup_errors():
    cs = cameras_from_mapping(copy.deepcopy(_doc()))
    assert cs.index_of("b") == 1 and len(cs) == 2 and [c.id for c in cs] == ["a", "b"]
    with pytest.raises(KeyError, match=r"unknown camera id 'q'; known: a, b"):
        cs["q"]


def test_make_camera_needs_exactly_one_gravity_form():
    k = CameraIntrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)
    with pytest.raises(InputError, match=r"camera 'x': give either down_cam or tilt_rad"):
        make_camera("x", "x.png", k)
    with pytest.raises(InputError, match=r"camera 'x': give either"):
        make_camera("x", "x.png", k, down_cam=[0, 1, 0], tilt_rad=0.1, roll_rad=0.0)


# --- non-finite and out-of-range per-camera numbers (issue 10, item 3) -----------------

NAN = float("nan")


@pytest.mark.parametrize(
    "mutate, match",
    [
        (
            lambda d: d["cameras"][0].update(tilt_deg=NAN),
            r"camera 'a' \(cameras\[0\]\): tilt_deg = nan",
        ),
        (lambda d: d["cameras"][0].update(roll_deg=float("inf")), r"camera 'a'.*roll_deg = inf"),
        (
            lambda d: d["cameras"][1].update(gravity_sigma_deg=NAN),
            r"camera 'b' \(cameras\[1\]\): gravity_sigma_deg = nan is not a finite number",
        ),
        (
            lambda d: d["cameras"][1].update(gravity_sigma_deg=90.0),
            r"camera 'b'.*gravity_sigma_deg = 90\.0 is out of range: expected \[0, 45\] deg",
        ),
        (
            lambda d: d["cameras"][1].update(focal_sigma_percent=NAN),
            r"camera 'b'.*focal_sigma_percent = nan is not a finite number",
        ),
        (
            lambda d: d["cameras"][0].update(distortion=[NAN, 0.0, 0.0, 0.0]),
            r"camera 'a'.*distortion\[0\] = nan is not a finite number",
        ),
        (
            lambda d: d["cameras"][1].update(distortion=[0.0, 0.0, 0.0, float("-inf")]),
            r"camera 'b'.*distortion\[3\] = -inf",
        ),
        (
            lambda d: d["cameras"][0]["intrinsics"].update(fx=NAN),
            r"camera 'a'.*intrinsics\.fx = nan",
        ),
        (
            lambda d: d["cameras"][0]["intrinsics"].update(cy=NAN),
            r"camera 'a'.*intrinsics\.cy = nan",
        ),
        (lambda d: d["cameras"][1].update(height_m=NAN), r"camera 'b'.*height_m = nan"),
        (lambda d: d["cameras"][1].update(height_m=-2.0), r"camera 'b'.*height_m = -2\.0 must be"),
        (
            lambda d: d["cameras"][1].update(gravity=[0.0, NAN, 0.0]),
            r"camera 'b'.*gravity .* not finite",
        ),
    ],
)
def test_non_finite_per_camera_values_are_refused_naming_the_camera(tmp_path, mutate, match):
    doc = _doc()
    mutate(doc)
    path = tmp_path / "cams.yaml"
    path.write_text(yaml.safe_dump(doc))  # NaN and infinity as YAML's .nan / .inf
    with pytest.raises(InputError, match=r"cams\.yaml: " + match):
        load_cameras(path)


def test_nan_tilt_stops_calibrate_before_any_work_with_one_line(tmp_path, capsys):
    """QA: a NaN tilt on one camera used to abort after matching with an unnamed G_u error."""
    from pipeline.cli.main import main

    doc = _doc()
    doc["cameras"][0]["tilt_deg"] = NAN
    (tmp_path / "cameras.yaml").write_text(yaml.safe_dump(doc))
    out = tmp_path / "out"
    assert main(["calibrate", str(tmp_path), "--out", str(out)]) == 4
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "camera 'a' (cameras[0]): tilt_deg = nan" in err
    assert not out.exists()


def test_an_image_that_is_a_symlink_loop_is_left_out_with_a_reason(tmp_path):
    from pipeline.frontend.features import load_image
    from pipeline.io.cameras import resolve_path

    (tmp_path / "a.png").symlink_to(tmp_path / "b.png")
    (tmp_path / "b.png").symlink_to(tmp_path / "a.png")
    cams = cameras_from_mapping(_doc(), source=tmp_path / "cameras.yaml")  # no traceback
    assert cams["a"].image == tmp_path / "a.png" == resolve_path(tmp_path / "a.png")
    with pytest.raises(InputError, match=r"camera 'a': image file .*a\.png is a broken symlink"):
        load_image(cams["a"].image, camera_id="a")
