"""Synthetic image datasets for the front-end tests, without OpenGL.

A textured box room (floor z = 0, ceiling z = H, four walls) is ray cast per pixel
with numpy and ``cv2.remap``: each face is a plane, so this is the textured-planes-
warped-by-homographies scene, with occlusion handled by taking the nearest face.
Cameras follow CONVENTIONS.md: ``R_world_from_cam = Rz(yaw) G(tilt, roll)``, pixel
``u = fx x/z + cx`` with (0, 0) the centre of the top-left pixel; optional OpenCV
distortion is applied by rendering each distorted pixel at its undistorted ray.

``make_room_dataset`` writes ``images/<id>.png``, ``cameras.yaml`` and
``ground_truth.yaml`` through the pipeline's own writers.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import cv2
import numpy as np

from pipeline.geometry.gravity import level_from_cam_from_tilt_roll
from pipeline.geometry.rotation import rot_z
from pipeline.io.cameras import make_camera, write_cameras
from pipeline.io.ground_truth import ground_truth_camera, write_ground_truth
from pipeline.scene.cameras import CameraIntrinsics, CameraSet
from pipeline.scene.ground_truth import GroundTruth

ROOM_HALF_M = 5.0
ROOM_HEIGHT_M = 3.0
TEXTURE_PX = 1024


@functools.lru_cache(maxsize=4)
def face_textures(seed: int = 0) -> tuple[np.ndarray, ...]:
    """Six grey textures (float32, 0..255), multi-scale noise plus random blobs (cached)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(6):
        tex = np.zeros((TEXTURE_PX, TEXTURE_PX), np.float32)
        for scale, amp in ((256, 60.0), (64, 50.0), (16, 40.0), (4, 25.0)):
            n = TEXTURE_PX // scale
            small = rng.random((n, n)).astype(np.float32)
            tex += amp * cv2.resize(small, (TEXTURE_PX, TEXTURE_PX), interpolation=cv2.INTER_CUBIC)
        for _ in range(120):
            c = tuple(int(v) for v in rng.integers(0, TEXTURE_PX, 2))
            r = int(rng.integers(5, 40))
            col = float(rng.uniform(0, 255))
            if rng.random() < 0.5:
                cv2.circle(tex, c, r, col, -1)
            else:
                cv2.rectangle(tex, c, (c[0] + r, c[1] + int(r * 1.7)), col, -1)
        tex = cv2.GaussianBlur(tex, (0, 0), 2.5)
        out.append(np.clip(tex, 0, 255).astype(np.float32))
    return tuple(out)


def render_room(
    K: np.ndarray,
    R_world_from_cam: np.ndarray,
    center_m: np.ndarray,
    size_px: tuple[int, int],
    textures,
    distortion=None,
) -> np.ndarray:
    """Grey uint8 image (H, W) of the room seen by one camera."""
    w, h = size_px
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1)
    if distortion is not None and np.any(distortion):
        und = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, np.asarray(distortion, float))
        xy = und.reshape(-1, 2)
    else:
        xy = (pix - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    rays_cam = np.column_stack([xy, np.ones(len(xy))])
    d = rays_cam @ np.asarray(R_world_from_cam).T  # (P, 3) world directions
    c = np.asarray(center_m, float)
    best_t = np.full(len(d), np.inf)
    face = np.full(len(d), -1)
    # Faces: 0 floor z=0, 1 ceiling z=H, 2 x=+L, 3 x=-L, 4 y=+L, 5 y=-L.
    planes = [
        (2, 0.0),
        (2, ROOM_HEIGHT_M),
        (0, ROOM_HALF_M),
        (0, -ROOM_HALF_M),
        (1, ROOM_HALF_M),
        (1, -ROOM_HALF_M),
    ]
    with np.errstate(divide="ignore", invalid="ignore"):
        for f, (axis, value) in enumerate(planes):
            t = (value - c[axis]) / d[:, axis]
            ok = (t > 1e-9) & (t < best_t)
            best_t[ok] = t[ok]
            face[ok] = f
    hit = c + best_t[:, None] * d
    img = np.zeros(len(d), np.float32)
    scale = (TEXTURE_PX - 1) / (2 * ROOM_HALF_M)
    for f, (axis, _) in enumerate(planes):
        sel = face == f
        if not sel.any():
            continue
        a, b = {0: (1, 2), 1: (0, 2), 2: (0, 1)}[axis]
        # remap wants maps shorter than 2^15 per side: sample the face's pixels in rows.
        n = int(sel.sum())
        rows = -(-n // 1024)
        pa = np.zeros(rows * 1024, np.float32)
        pb = np.zeros(rows * 1024, np.float32)
        pa[:n] = (hit[sel, a] + ROOM_HALF_M) * scale
        pb[:n] = (hit[sel, b] + ROOM_HALF_M) * scale
        sampled = cv2.remap(
            textures[f],
            pa.reshape(rows, 1024),
            pb.reshape(rows, 1024),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )
        img[sel] = sampled.ravel()[:n]
    return np.clip(img.reshape(h, w), 0, 255).astype(np.uint8)


def make_room_dataset(
    out_dir: str | Path,
    *,
    yaws_deg,
    positions_m=None,
    tilt_deg: float = 8.0,
    roll_deg: float = 0.0,
    size_px: tuple[int, int] = (320, 240),
    f_px: float = 240.0,
    distortion=None,
    gravity_sigma_deg: float = 0.0,
    seed: int = 0,
    write_images: bool = True,
) -> tuple[CameraSet, GroundTruth]:
    """Render cameras in the room and write a dataset folder camnet calibrate reads.

    Parameters
    ----------
    out_dir : path
        Gets ``images/cam_XX.png``, ``cameras.yaml``, ``ground_truth.yaml``.
    yaws_deg : sequence of float
        True yaw of each camera (CONVENTIONS.md: about +z, CCW, 0 along +x).
    positions_m : (N, 3), optional
        Camera centres; default on a small circle of radius 0.6 m at 1.5 m height.
    """
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    yaws = np.radians(np.asarray(yaws_deg, float))
    n = len(yaws)
    if positions_m is None:
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        positions_m = np.column_stack([0.6 * np.cos(ang), 0.6 * np.sin(ang), np.full(n, 1.5)])
    positions_m = np.asarray(positions_m, float)
    w, h = size_px
    intr = CameraIntrinsics(f_px, f_px, (w - 1) / 2.0, (h - 1) / 2.0, w, h)
    tex = face_textures(seed)
    tilt, roll = math.radians(tilt_deg), math.radians(roll_deg)
    G = level_from_cam_from_tilt_roll(tilt, roll)
    cams, truth = [], []
    for i in range(n):
        cid = f"cam_{i:02d}"
        R = rot_z(yaws[i]) @ G
        if write_images:
            img = render_room(intr.K, R, positions_m[i], size_px, tex, distortion)
            cv2.imwrite(str(out / "images" / f"{cid}.png"), img)
        cams.append(
            make_camera(
                cid,
                out / "images" / f"{cid}.png",
                intr,
                tilt_rad=tilt,
                roll_rad=roll,
                distortion=distortion or (),
                gravity_sigma_rad=math.radians(gravity_sigma_deg),
                focal_sigma_rel=0.0,  # rendered with the K it states
            )
        )
        truth.append(
            ground_truth_camera(
                cid, yaw_rad=yaws[i], position_m=positions_m[i], tilt_rad=tilt, roll_rad=roll
            )
        )
    cs = CameraSet(cameras=tuple(cams), anchor=cams[0].id, source=out / "cameras.yaml")
    gt = GroundTruth(cameras=tuple(truth))
    write_cameras(out / "cameras.yaml", cs)
    write_ground_truth(out / "ground_truth.yaml", gt)
    return cs, gt


#: Yaws of the room dataset shared by the stage, report and CLI tests.
ROOM_YAWS_DEG = (0.0, 25.0, 50.0, 75.0, 100.0, 125.0)


@functools.lru_cache(maxsize=1)
def calibrated_room():
    """A room dataset calibrated once per test process: ``(dataset_dir, CalibrationRun)``.

    Lives in a temporary folder removed at exit; tests must not modify it.
    """
    import atexit
    import shutil
    import tempfile

    from pipeline.config import CamnetConfig
    from pipeline.stages.run import run_calibrate

    root = Path(tempfile.mkdtemp(prefix="camnet-room-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    make_room_dataset(root / "dataset", yaws_deg=ROOM_YAWS_DEG)
    run = run_calibrate(root / "dataset", root / "out", CamnetConfig())
    return root / "dataset", run
