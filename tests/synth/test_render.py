"""Rendering: the OpenCV <-> OpenGL boundary, determinism, the written dataset, matchability.

All tests here render (pyrender, offscreen EGL/OSMesa): marked slow, and skipped with
the reason when no offscreen GL context can be made (``require_gl``).
"""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import networkx as nx
import numpy as np
import pytest
import trimesh
import yaml
from scipy.spatial import ConvexHull

import synth.render as render_mod
from pipeline.errors import InputError
from pipeline.geometry.angles import wrap
from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
from pipeline.geometry.rotation import rot_z
from pipeline.io.cameras import load_cameras
from pipeline.io.ground_truth import load_ground_truth
from pipeline.io.schema import validate
from pipeline.scene.cameras import CameraIntrinsics
from synth.dataset import perturb_down, render_dataset
from synth.layout import CameraPose, RenderOptions, SceneOptions, layout_from_mapping, load_layout
from synth.render import Renderer, degrade_image, project_points
from synth.scene import SceneObject, SynthScene, TexturedMesh, _prism, build_scene

pytestmark = [pytest.mark.slow, pytest.mark.render]

ROOT = Path(__file__).resolve().parents[2]

MARKER_RGB = (255, 0, 0)  # over a grey background: coverage = (R - G) / 255
GROUND_RGB, BOX_RGB = (128, 128, 128), (40, 40, 40)
BOX = SceneObject(
    kind="box",
    center_m=np.array([0.3, -0.2]),
    size_m=np.array([1.0, 1.6]),
    height_m=1.2,
    yaw_rad=math.radians(20.0),
    sides=4,
)


def _solid(rgb):
    return np.full((4, 4, 3), rgb, np.uint8)


def _ground_mesh():
    v = np.array([[-30.0, -30, 0], [30, -30, 0], [30, 30, 0], [-30, 30, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = (v[:, :2] + 30) / 60
    return TexturedMesh("ground", trimesh.Trimesh(v, f, process=False), uv, _solid(GROUND_RGB))


def _box_mesh():
    v, f, uv = _prism(BOX, [0] * 5)
    return TexturedMesh("box", trimesh.Trimesh(v, f, process=False), uv, _solid(BOX_RGB))


def _marker_meshes(cam: CameraPose, points, radius_px=6.0, sides=32):
    """Red discs facing the camera, each on the ray from the camera to a point.

    A disc parallel to the image plane projects to an exact disc centred on the
    projection of the point (it sits 0.6 of the way along the ray, so in front of
    the box). Rendered one at a time over grey, its coverage per pixel (pyrender
    renders with 4x MSAA) is ``(R - G) / 255``; the coverage-weighted centroid
    estimates the centre to a few hundredths of a pixel.
    """
    C = cam.position_m
    out = []
    forward = cam.R_world_from_cam[:, 2]
    for i, p in enumerate(points):
        m = C + 0.6 * (p - C)
        depth = float((m - C) @ forward)
        r = radius_px * depth / cam.intrinsics.fx
        e1, e2 = cam.R_world_from_cam[:, 0], cam.R_world_from_cam[:, 1]  # image right, down
        a = 2 * np.pi * np.arange(sides) / sides
        ring = m + r * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
        v = np.vstack([m, ring])
        # Seen from the camera (x right, y down), this fan winds counter-clockwise in
        # OpenGL's y-up window: front facing.
        f = np.array([[0, 1 + (k + 1) % sides, 1 + k] for k in range(sides)])
        uv = np.full((len(v), 2), 0.5)
        out.append(
            TexturedMesh(f"marker{i}", trimesh.Trimesh(v, f, process=False), uv, _solid(MARKER_RGB))
        )
    return out


def _coverage_centroid(color, centre, radius_px):
    """Coverage-weighted centroid of the red marker within ``radius_px`` of ``centre``."""
    h, w = color.shape[:2]
    rr, cc = np.mgrid[0:h, 0:w]
    near = np.hypot(cc - centre[0], rr - centre[1]) <= radius_px
    c = color.astype(float)
    alpha = np.clip((c[..., 0] - c[..., 1]) / 255.0, 0.0, 1.0) * near
    total = alpha.sum()
    if total < 20:
        return np.array([np.nan, np.nan])
    return np.array([(alpha * cc).sum() / total, (alpha * rr).sum() / total])


def _scene(meshes):
    opts = SceneOptions(shading="flat", sky_rgb=(0.6, 0.6, 0.6))  # grey, not the ground
    b = np.array([-30.0, -30.0, 30.0, 30.0])
    return SynthScene(
        meshes=tuple(meshes), objects=(BOX,), detail_bounds_m=b, ground_bounds_m=b, options=opts
    )


def _cameras():
    """Cameras around the box with tilt, roll, off-centre principal points, fx != fy."""
    specs = [  # (azimuth of the camera seen from the box, distance, height, roll, K, size)
        (200.0, 5.0, 2.5, -12.0, (520.0, 515.0, 311.3, 247.8), (640, 480)),
        (110.0, 6.0, 3.2, 7.0, (480.0, 482.0, 322.6, 236.1), (640, 480)),
        (-30.0, 4.5, 2.0, 15.0, (450.0, 450.0, 250.4, 190.2), (500, 380)),
        (20.0, 7.0, 4.0, -4.0, (600.0, 610.0, 330.9, 229.4), (640, 480)),
    ]
    cams = []
    target = np.array([*BOX.center_m, 0.6])
    for i, (az, dist, h, roll, (fx, fy, cx, cy), (w, hh)) in enumerate(specs):
        a = math.radians(az)
        pos = np.array([target[0] + dist * math.cos(a), target[1] + dist * math.sin(a), h])
        d = target - pos
        yaw = math.atan2(d[1], d[0])
        tilt = math.atan2(-d[2], math.hypot(d[0], d[1]))
        cams.append(
            CameraPose(
                f"c{i}", pos, yaw, tilt, math.radians(roll), CameraIntrinsics(fx, fy, cx, cy, w, hh)
            )
        )
    return cams


def _marker_offsets(cams):
    """Rendered marker centre minus OpenCV projection of each box corner, (K, 2) px."""
    corners = BOX.corners_m()
    offsets = []
    for cam in cams:
        markers = _marker_meshes(cam, corners)
        scene = _scene([_ground_mesh(), _box_mesh(), *markers])
        uv, z = project_points(corners, cam.R_world_from_cam, cam.position_m, cam.intrinsics)
        assert np.all(z > 0)
        with Renderer(scene, RenderOptions(), cam.intrinsics.width, cam.intrinsics.height) as r:
            for m in markers:
                r.set_visible(m.name, False)
            for i, m in enumerate(markers):
                r.set_visible(m.name, True)
                color, _ = r.render(cam)
                r.set_visible(m.name, False)
                assert color.shape == (cam.intrinsics.height, cam.intrinsics.width, 3)
                found = _coverage_centroid(color, uv[i], 10.0)
                assert np.isfinite(found).all(), f"{cam.id}: marker {i} is missing"
                offsets.append(found - uv[i])
    return np.array(offsets)


def test_box_corners_project_onto_their_rendered_pixels(require_gl):
    offsets = _marker_offsets(_cameras())
    err = np.hypot(*offsets.T)
    assert err.max() < 0.5, f"max projection error {err.max():.3f} px"  # the bound
    # Measured: max 0.05 px, mean 0.02 px, mean offset (0.003, 0.003) px.
    assert err.max() < 0.15 and err.mean() < 0.05
    assert np.all(np.abs(offsets.mean(0)) < 0.02), offsets.mean(0)


def test_dropping_the_half_pixel_shift_is_caught(require_gl, monkeypatch):
    """Without the +0.5 px shift every pixel lands 0.5 px up-left: the test above fails."""
    monkeypatch.setattr(render_mod, "gl_intrinsics_from_cv", lambda k: (k.fx, k.fy, k.cx, k.cy))
    offsets = _marker_offsets(_cameras()[:2])
    np.testing.assert_allclose(offsets.mean(0), [-0.5, -0.5], atol=0.05)
    assert np.hypot(*offsets.T).max() > 0.5


def _silhouette_moments(color):
    """Area and coverage-weighted centroid of the dark box over the grey ground (4x MSAA)."""
    c = color.astype(float).mean(2)
    alpha = np.clip((GROUND_RGB[0] - c) / (GROUND_RGB[0] - BOX_RGB[0]), 0.0, 1.0)
    rr, cc = np.mgrid[0 : c.shape[0], 0 : c.shape[1]]
    a = alpha.sum()
    return a, np.array([(alpha * cc).sum() / a, (alpha * rr).sum() / a])


def _polygon_moments(poly):
    """Area and centroid of a simple polygon (shoelace), (K, 2) vertices in order."""
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    return abs(area), np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * area)


def test_box_silhouette_and_ground_depth_match_the_opencv_model(require_gl):
    """The rendered box outline has the area and centroid of its OpenCV projection."""
    scene = _scene([_ground_mesh(), _box_mesh()])
    corners = BOX.corners_m()
    for cam in _cameras():
        k = cam.intrinsics
        with Renderer(scene, RenderOptions(), k.width, k.height) as r:
            color, depth = r.render(cam)
        uv, _ = project_points(corners, cam.R_world_from_cam, cam.position_m, k)
        area, centroid = _polygon_moments(uv[ConvexHull(uv).vertices])
        got_area, got_centroid = _silhouette_moments(color)
        assert got_area == pytest.approx(area, rel=2e-3), cam.id
        assert np.hypot(*(got_centroid - centroid)) < 0.05, (cam.id, got_centroid - centroid)
        # Ground depth: the ray through pixel (u, v) meets z = 0 at OpenCV z-depth
        # -h / (R (x, y, 1))_z, tilt and roll included. pyrender's depth comes from one
        # MSAA sample, a fraction of a pixel off the centre: a coarse check (measured
        # median 0.16 %), used only for occlusion in the overlap computation.
        rr, cc = np.mgrid[0 : k.height, 0 : k.width]
        ground = np.all(color == np.array(GROUND_RGB, np.uint8), axis=2)
        ground &= cv2.erode(ground.astype(np.uint8), np.ones((5, 5))) > 0
        x = (cc - k.cx) / k.fx
        y = (rr - k.cy) / k.fy
        rays_z = (np.stack([x, y, np.ones_like(x)], -1) @ cam.R_world_from_cam.T)[..., 2]
        expected = -cam.position_m[2] / rays_z
        rel = np.abs(depth[ground] - expected[ground]) / expected[ground]
        assert ground.sum() > 10000 and np.median(rel) < 5e-3 and rel.max() < 2e-2


def test_one_camera_node_moved_per_view(require_gl):
    """pyrender renders from the first camera ever added unless managed: ours is."""
    cams = _cameras()
    scene = _scene([_ground_mesh(), _box_mesh()])
    with Renderer(scene, RenderOptions(), 640, 480) as r:
        a1, _ = r.render(cams[0])
        b, _ = r.render(cams[1])
        c, _ = r.render(cams[2])  # another image size: the viewport follows
        a2, _ = r.render(cams[0])
        assert len(r._scene.camera_nodes) == 1
        assert r.stats.frames == 4
    assert c.shape == (380, 500, 3)
    np.testing.assert_array_equal(a1, a2)
    assert np.mean(a1 != b) > 0.1


def _small_layout(seed=11, **render):
    return layout_from_mapping(
        {
            "name": "tiny",
            "image": {"width": 320, "height": 240, "hfov_deg": 70.0},
            "scene": {
                "max_texture_px": 1024,
                "far_texture_px": 256,
                "num_objects": 8,
                "num_buildings": 4,
                "detail_margin_m": 10.0,
            },
            "render": render,
            "generator": {
                "type": "grid",
                "rows": 1,
                "cols": 3,
                "spacing_m": 3.0,
                "tilt_deg": [25, 40],
                "roll_deg": [-8, 8],
                "yaw_jitter_deg": 20,
            },
        },
        "tiny.yaml",
        seed=seed,
    )


def _digest(folder: Path) -> dict:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted((folder / "images").iterdir())
    }


def test_dataset_files_determinism_and_conventions(require_gl, tmp_path):
    layout = _small_layout(noise_sigma_grey=2.0)
    res = render_dataset(layout, tmp_path / "a", progress=False)
    # Another process, through the CLI, from the effective layout written next to the
    # images: byte-identical images (no hidden state, no draw-order or hash effects).
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "render",
            str(tmp_path / "a" / "layout.yaml"),
            "--out",
            str(tmp_path / "b"),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "rendered 3 cameras of tiny (seed 11)" in proc.stdout
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    other = render_dataset(
        _small_layout(seed=12, noise_sigma_grey=2.0), tmp_path / "c", progress=False
    )
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c") and other.report["seed"] == 12
    out = tmp_path / "a"
    for name, schema in (
        ("cameras.yaml", "cameras"),
        ("ground_truth.yaml", "ground_truth"),
        ("layout.yaml", "layout"),
    ):
        validate(yaml.safe_load((out / name).read_text()), schema, str(out / name))
    assert "yaw" not in (out / "cameras.yaml").read_text()
    cams = load_cameras(out / "cameras.yaml")
    gt = load_ground_truth(out / "ground_truth.yaml")
    assert cams.ids == gt.ids == layout.ids and cams.anchor == "cam_00"
    for cam, truth, pose in zip(cams, gt.cameras, layout.cameras, strict=True):
        assert cam.image == (out / "images" / f"{cam.id}.png").resolve() and cam.image.exists()
        G = level_from_cam_from_tilt_roll(truth.tilt_rad, truth.roll_rad)
        np.testing.assert_allclose(cam.down_cam, G.T @ [0.0, 0.0, -1.0], atol=1e-12)
        np.testing.assert_allclose(truth.R_world_from_cam, rot_z(truth.yaw_rad) @ G, atol=1e-12)
        np.testing.assert_allclose(cam.G, G, atol=1e-12)
        assert truth.yaw_rad == pytest.approx(pose.yaw_rad, abs=1e-12)
        np.testing.assert_allclose(truth.position_m, pose.position_m)
        assert cam.height_m == pytest.approx(pose.position_m[2])
        assert cam.intrinsics == pose.intrinsics
        img = cv2.imread(str(cam.image))
        assert img.shape == (240, 320, 3) and img.std() > 20
    ids = {(p.source, p.target): p.overlap for p in gt.pairs}
    assert ("cam_00", "cam_01") in ids and 0.05 < ids[("cam_00", "cam_01")] < 1.0
    assert res.report["cameras"] == 3 and res.report["first_frame_s"] > 0
    assert load_layout(out / "layout.yaml").spec == layout.spec
    with pytest.raises(InputError, match=r"folder is not empty; pass --force"):
        render_dataset(layout, out, progress=False)
    # --force deletes what a render wrote (an image of a camera no longer in the layout,
    # as an earlier render recorded it), never the user's own photo or notes.
    from pipeline.stages.workdir import Manifest

    (out / "images" / "stale.png").write_bytes(b"x")
    Manifest(out).record(out / "images" / "stale.png")
    (out / "images" / "my_photo.jpg").write_bytes(b"the user's photo")
    (out / "notes.txt").write_text("mine")
    render_dataset(layout, out, force=True, progress=False)
    assert not (out / "images" / "stale.png").exists() and (out / "notes.txt").exists()
    assert (out / "images" / "my_photo.jpg").read_bytes() == b"the user's photo"
    assert (out / "images" / "cam_00.png").is_file()
    foreign = tmp_path / "foreign"
    (foreign / "images").mkdir(parents=True)
    (foreign / "images" / "cam_01.png").write_bytes(b"the user's")
    with pytest.raises(InputError, match=r"holds images/cam_01\.png, which camnet did not write"):
        render_dataset(layout, foreign, force=True, progress=False)
    assert (foreign / "images" / "cam_01.png").read_bytes() == b"the user's"


def test_image_degradations(require_gl, rng):
    layout = _small_layout()
    scene = build_scene(np.array([c.position_m for c in layout.cameras]), layout.scene, 11)
    with Renderer(scene, layout.render, 320, 240) as r:
        clean, _ = r.render(layout.cameras[0])
    a = clean.astype(float)
    same = degrade_image(clean, RenderOptions(), rng)
    np.testing.assert_array_equal(same, clean)
    noisy = degrade_image(clean, RenderOptions(noise_sigma_grey=4.0), rng).astype(float)
    assert 3.6 < (noisy - a).std() < 4.4  # Gaussian noise of 4 grey levels (little clipping)
    assert abs((noisy - a).mean()) < 0.1
    blurred = degrade_image(clean, RenderOptions(blur_sigma_px=1.5), rng).astype(float)
    lap = [cv2.Laplacian(x.mean(2), cv2.CV_64F).var() for x in (a, blurred)]
    assert lap[1] < 0.5 * lap[0]
    assert np.abs(blurred - a).mean() < 15.0  # blurred, not replaced


def test_jpeg_output_and_sensor_errors(require_gl, tmp_path):
    layout = _small_layout(
        image_format="jpeg", jpeg_quality=80, gravity_noise_deg=2.0, intrinsics_error_pct=3.0
    )
    res = render_dataset(layout, tmp_path / "errs", progress=False)
    path = res.cameras.cameras[0].image
    assert path.suffix == ".jpg" and path.read_bytes()[:2] == b"\xff\xd8"
    assert cv2.imread(str(path)).shape == (240, 320, 3)
    for cam, truth, pose in zip(res.cameras, res.ground_truth.cameras, layout.cameras, strict=True):
        G = level_from_cam_from_tilt_roll(truth.tilt_rad, truth.roll_rad)
        angle = math.degrees(math.acos(np.clip(cam.down_cam @ (G.T @ [0, 0, -1.0]), -1, 1)))
        assert 0.0 < angle < 10.0
        assert cam.gravity_sigma_rad == pytest.approx(math.radians(2.0))
        assert cam.intrinsics.fx != pose.intrinsics.fx
        assert cam.intrinsics.fx / cam.intrinsics.fy == pytest.approx(1.0)
        assert abs(cam.intrinsics.fx / pose.intrinsics.fx - 1) < 0.15
        assert (cam.intrinsics.cx, cam.intrinsics.width) == (pose.intrinsics.cx, 320)
    # The true poses are untouched by the sensor errors.
    np.testing.assert_allclose(
        res.ground_truth.cameras[0].R_world_from_cam, layout.cameras[0].R_world_from_cam, atol=1e-12
    )
    text = (tmp_path / "errs" / "cameras.yaml").read_text()
    assert "gravity_sigma_deg: 2.0" in text


def test_gravity_perturbation_statistics(rng):
    """Isotropic tangent-plane noise: the angle is Rayleigh with scale sigma."""
    d = np.array([0.1, 0.9, 0.3])
    d /= np.linalg.norm(d)
    sigma = math.radians(1.0)
    ang = np.array(
        [math.acos(np.clip(perturb_down(d, sigma, rng) @ d, -1, 1)) for _ in range(4000)]
    )
    assert math.sqrt(np.mean(ang**2) / 2) == pytest.approx(sigma, rel=0.05)
    assert np.allclose(perturb_down(d, 0.0, rng), d)


SHIPPED = [
    "grid_3x3",
    "grid_5x5",
    "ring_12",
    "corridor_10",
    "plaza_random_20",
    "explicit_4",
    "paper_grid_4",
    "paper_grid_6",
    "paper_grid_10",
]
#: The larger grids repeat grid_3x3's camera model: their top-left 3 x 3 block is
#: rendered here (the whole networks in ``benchmarks/render.py``), to keep CI short.
BLOCK_3X3 = {"grid_5x5": 5, "paper_grid_4": 4, "paper_grid_6": 6, "paper_grid_10": 10}
#: Layouts whose whole network is matched here (one per generator, plus the explicit
#: one); the grid blocks above get the feature check only (grid_3x3 is matched).
MATCHED = {"grid_3x3", "ring_12", "corridor_10", "plaza_random_20", "explicit_4"}


def _verified_matches(feat_a, feat_b) -> int:
    """SIFT ratio-test matches that a RANSAC fundamental matrix keeps (1 px)."""
    (kp_a, des_a), (kp_b, des_b) = feat_a, feat_b
    if des_a is None or des_b is None or len(kp_a) < 8 or len(kp_b) < 8:
        return 0
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    pairs = matcher.knnMatch(des_a, des_b, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(good) < 8:
        return len(good)
    pa = np.float64([kp_a[m.queryIdx].pt for m in good])
    pb = np.float64([kp_b[m.trainIdx].pt for m in good])
    F, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0, 0.999)
    return 0 if F is None or mask is None else int(mask.sum())


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_layout_renders_a_connected_matchable_network(require_gl, tmp_path, name):
    """SIFT finds features in every view; verified matches between each camera and its
    best-overlapping partners (ground truth) connect the whole network (MATCHED)."""
    layout = load_layout(ROOT / "configs" / f"{name}.yaml")
    if name in BLOCK_3X3:
        n = BLOCK_3X3[name]
        keep = [r * n + c for r in range(3) for c in range(3)]
        layout = replace(layout, cameras=tuple(layout.cameras[i] for i in keep))
    res = render_dataset(layout, tmp_path / name, progress=False)
    sift = cv2.SIFT_create(nfeatures=4000)
    feats = []
    for cam in res.cameras:
        grey = cv2.imread(str(cam.image), cv2.IMREAD_GRAYSCALE)
        if name in MATCHED:
            kp, des = sift.detectAndCompute(grey, None)
        else:
            kp, des = sift.detect(grey, None), None
        assert len(kp) >= 500, f"{name}/{cam.id}: only {len(kp)} SIFT features"
        feats.append((kp, des))
    if name not in MATCHED:
        return
    index = {c: i for i, c in enumerate(res.cameras.ids)}
    yaw = [c.yaw_rad for c in res.ground_truth.cameras]
    # Candidates: true overlapping pairs within 45 deg of viewpoint change; per camera
    # its 4 best-overlapping ones, verified by a fundamental matrix.
    partners: dict[int, list] = {i: [] for i in range(len(feats))}
    for p in res.ground_truth.pairs:
        i, j = index[p.source], index[p.target]
        if p.overlap >= 0.1 and abs(wrap(yaw[i] - yaw[j])) <= math.radians(45.0):
            partners[i].append((p.overlap, j))
            partners[j].append((p.overlap, i))
    g = nx.Graph()
    g.add_nodes_from(range(len(feats)))
    tried = {}
    for i, cand in partners.items():
        for _, j in sorted(cand, reverse=True)[:4]:
            key = (min(i, j), max(i, j))
            if key not in tried:
                tried[key] = _verified_matches(feats[key[0]], feats[key[1]])
                if tried[key] >= 30:
                    g.add_edge(*key)
    assert nx.is_connected(g), (
        f"{name}: components {list(nx.connected_components(g))}; verified matches {tried}"
    )
