"""Tests of pipeline/io/colmap.py: the text model reads back in pycolmap, poses and
pixels in COLMAP's conventions (cam_from_world, pixel centres at +0.5)."""

from pathlib import Path

import numpy as np
import pytest

from pipeline.io.colmap import camera_model, colmap_text_files, write_colmap_text
from pipeline.refine.bundle import world_from_cam
from pipeline.scene.cameras import Camera, CameraIntrinsics
from synth.bundle_scene import scene


def _cameras(problem, dist=()):
    out = []
    for i, K in enumerate(problem.K):
        k = CameraIntrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], 640, 480)
        out.append(Camera(f"c{i}", Path(f"c{i}.png"), k, tuple(dist), np.zeros(3), problem.G[i]))
    return out


def test_camera_models_and_the_half_pixel():
    problem, _, _ = scene(seed=0)
    cam = _cameras(problem)[0]
    assert camera_model(cam) == ("PINHOLE", [400.0, 400.0, 320.0, 240.0])
    cam = _cameras(problem, (0.1, -0.01, 0.0, 0.0))[0]
    assert camera_model(cam)[0] == "OPENCV" and camera_model(cam)[1][4:] == [0.1, -0.01, 0, 0]
    cam = _cameras(problem, (0.1, -0.01, 0.0, 0.0, 0.001))[0]
    assert camera_model(cam)[0] == "FULL_OPENCV" and len(camera_model(cam)[1]) == 12


def test_pycolmap_reads_the_model_back(tmp_path):
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap (test extra) not installed")
    problem, truth, _ = scene(seed=1)
    cams = _cameras(problem)
    R = world_from_cam(truth.yaw_rad, truth.gravity_rad, problem.G)
    # keypoints: each observation is its own keypoint index per camera
    kps, kp_idx = [], np.zeros(len(problem.obs_camera), np.int64)
    for i in range(len(cams)):
        sel = np.flatnonzero(problem.obs_camera == i)
        kps.append(problem.obs_px[sel])
        kp_idx[sel] = np.arange(len(sel))
    write_colmap_text(
        tmp_path, cams, R, truth.position, kps, truth.points,
        problem.obs_camera, problem.obs_point, kp_idx,
    )  # fmt: skip
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert rec.num_images() == len(cams) and rec.num_points3D() == len(truth.points)
    for i in range(len(cams)):
        img = rec.images[i + 1]
        cfw = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        M = np.asarray(cfw.matrix())
        assert np.allclose(M[:, :3], R[i].T, atol=1e-12)
        assert np.allclose(M[:, 3], -R[i].T @ truth.position[i], atol=1e-9)
        # a point projects (COLMAP's camera model) onto its 2D point, OpenCV pixel + 0.5
        cam = rec.cameras[img.camera_id]
        for p2d in list(img.points2D)[:5]:
            X = rec.points3D[p2d.point3D_id].xyz
            uv = cam.img_from_cam(M[:, :3] @ X + M[:, 3])
            assert np.allclose(np.asarray(uv).ravel()[:2], np.asarray(p2d.xy), atol=1e-6)
    # and the 2D points are the OpenCV pixels + 0.5
    img = rec.images[1]
    sel = np.flatnonzero(problem.obs_camera == 0)
    xy = np.array([p.xy for p in img.points2D])
    assert np.allclose(xy, problem.obs_px[sel] + 0.5, atol=1e-6)


def test_the_work_folder_records_the_colmap_files_in_its_manifest(tmp_path):
    from pipeline.stages.workdir import COLMAP_FILES, WorkDir

    problem, truth, _ = scene(seed=2)
    cams = _cameras(problem)
    R = world_from_cam(truth.yaw_rad, truth.gravity_rad, problem.G)
    kp = np.zeros(len(problem.obs_camera), np.int64)
    kps = []
    for i in range(len(cams)):
        sel = np.flatnonzero(problem.obs_camera == i)
        kps.append(problem.obs_px[sel])
        kp[sel] = np.arange(len(sel))
    files = colmap_text_files(
        cams, R, truth.position, kps, truth.points, problem.obs_camera, problem.obs_point, kp
    )
    assert tuple(files) == COLMAP_FILES
    wd = WorkDir(tmp_path)
    for name, text in files.items():
        wd.save_colmap_text(name, text)
    assert {f"colmap/{n}" for n in COLMAP_FILES} <= wd.manifest.files
    # --force removes them (and nothing of the user's)
    (tmp_path / "colmap" / "mine.txt").write_text("mine")
    wd.clear_outputs()
    assert sorted(p.name for p in (tmp_path / "colmap").iterdir()) == ["mine.txt"]
    # the first line of images.txt after the header is image 1 with its quaternion
    line = [x for x in files["images.txt"].splitlines() if not x.startswith("#")][0]
    assert line.split()[0] == "1" and line.split()[-1] == "c0.png"
