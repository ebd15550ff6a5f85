"""COLMAP text model: ``cameras.txt``, ``images.txt``, ``points3D.txt``.

Conventions converted at this boundary (COLMAP's "Output Format" page):

- poses are ``cam_from_world``: ``QW QX QY QZ`` (Hamilton, scalar first) of
  ``R_cam_from_world = R_world_from_cam^T`` and ``t = -R_cam_from_world c``; COLMAP's
  camera frame is OpenCV's (x right, y down, z forward), so no axis flip;
- pixels: COLMAP puts the *corner* of the top-left pixel at (0, 0), so the centre of
  that pixel is (0.5, 0.5), while OpenCV (and camnet) put its centre at (0, 0): keypoints
  and principal points get ``+ 0.5``;
- camera models: ``PINHOLE`` (fx fy cx cy) without distortion, ``OPENCV``
  (fx fy cx cy k1 k2 p1 p2) for up to four coefficients, ``FULL_OPENCV``
  (... k1 k2 p1 p2 k3 k4 k5 k6) otherwise; the 2D points are the recorded (distorted)
  keypoints, which the model's distortion maps onto the undistorted ones.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.scene.cameras import Camera

__all__ = ["COLMAP_PIXEL_OFFSET_PX", "camera_model", "colmap_text_files", "write_colmap_text"]

#: Added to OpenCV pixel coordinates to give COLMAP's (pixel centres at +0.5).
COLMAP_PIXEL_OFFSET_PX = 0.5


def camera_model(camera: Camera) -> tuple[str, list[float]]:
    """COLMAP model name and parameters of a camera (module docstring).

    Examples
    --------
    >>> from pipeline.scene.cameras import CameraIntrinsics
    >>> k = CameraIntrinsics(500.0, 510.0, 319.5, 239.5, 640, 480)
    >>> cam = Camera("a", Path("a.png"), k, (), np.zeros(3), np.eye(3))
    >>> camera_model(cam)
    ('PINHOLE', [500.0, 510.0, 320.0, 240.0])
    """
    k = camera.intrinsics
    base = [k.fx, k.fy, k.cx + COLMAP_PIXEL_OFFSET_PX, k.cy + COLMAP_PIXEL_OFFSET_PX]
    dist = [float(x) for x in camera.distortion]
    if not any(dist):
        return "PINHOLE", [float(x) for x in base]
    if len(dist) <= 4:
        return "OPENCV", [float(x) for x in base] + (dist + [0.0] * 4)[:4]
    return "FULL_OPENCV", [float(x) for x in base] + (dist + [0.0] * 8)[:8]


def write_colmap_text(folder: str | Path, *args, **kwargs) -> list[Path]:
    """Write :func:`colmap_text_files` into ``folder`` (created if missing).

    camnet calibrate writes through its work folder instead (``WorkDir.save_colmap_text``,
    so that the files are in its manifest); this is for a model written elsewhere.
    """
    from pipeline.io.results import atomic_write_text

    folder = Path(folder)
    return [atomic_write_text(folder / n, t) for n, t in colmap_text_files(*args, **kwargs).items()]


def colmap_text_files(
    cameras: list[Camera],
    R_world_from_cam: np.ndarray,
    position: np.ndarray,
    keypoints_px: list[np.ndarray],
    points: np.ndarray,
    obs_camera: np.ndarray,
    obs_point: np.ndarray,
    obs_keypoint: np.ndarray,
    point_error_px: np.ndarray | None = None,
) -> dict[str, str]:
    """The COLMAP text model of posed cameras and their points.

    Parameters
    ----------
    cameras : list of Camera
        The cameras to write (camera and image id ``i + 1`` for ``cameras[i]``).
    R_world_from_cam : (n, 3, 3)
    position : (n, 3)
        Camera centres (world).
    keypoints_px : list of (k_i, 2) arrays
        Recorded keypoints of each camera (OpenCV pixels).
    points : (M, 3)
        World points (point id ``j + 1``).
    obs_camera, obs_point, obs_keypoint : (n_obs,) int
        Observation: camera index (into ``cameras``), point index, keypoint index.
    point_error_px : (M,) float, optional
        Mean reprojection error per point (COLMAP's ``ERROR``); 0 if not given.

    Returns
    -------
    dict of str to str
        ``cameras.txt``, ``images.txt``, ``points3D.txt`` and their text.
    """
    obs_camera = np.asarray(obs_camera, np.int64)
    obs_point = np.asarray(obs_point, np.int64)
    obs_keypoint = np.asarray(obs_keypoint, np.int64)
    err = np.zeros(len(points)) if point_error_px is None else np.asarray(point_error_px, float)
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
    ]
    lines.append(f"# Number of cameras: {len(cameras)}")
    for i, cam in enumerate(cameras):
        model, params = camera_model(cam)
        k = cam.intrinsics
        lines.append(
            f"{i + 1} {model} {k.width} {k.height} " + " ".join(f"{p:.17g}" for p in params)
        )
    cameras_txt = "\n".join(lines) + "\n"
    # Per image: its 2D points are its observations in order; remember each one's index.
    point2d_idx = np.zeros(len(obs_camera), np.int64)
    img_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(cameras)}",
    ]
    for i, cam in enumerate(cameras):
        R_cw = np.asarray(R_world_from_cam[i], float).T
        t = -R_cw @ np.asarray(position[i], float)
        qx, qy, qz, qw = Rotation.from_matrix(R_cw).as_quat()
        head = [qw, qx, qy, qz, *t]
        img_lines.append(
            f"{i + 1} " + " ".join(f"{v:.17g}" for v in head) + f" {i + 1} {cam.image.name}"
        )
        sel = np.flatnonzero(obs_camera == i)
        point2d_idx[sel] = np.arange(len(sel))
        xy = np.asarray(keypoints_px[i], float)[obs_keypoint[sel]] + COLMAP_PIXEL_OFFSET_PX
        img_lines.append(
            " ".join(
                f"{x:.9g} {y:.9g} {int(j) + 1}"
                for (x, y), j in zip(xy, obs_point[sel], strict=True)
            )
        )
    images_txt = "\n".join(img_lines) + "\n"
    order = np.argsort(obs_point, kind="stable")
    starts = np.searchsorted(obs_point[order], np.arange(len(points) + 1))
    pt_lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(points)}",
    ]
    for j in range(len(points)):
        o = order[starts[j] : starts[j + 1]]
        track = " ".join(f"{int(obs_camera[k]) + 1} {int(point2d_idx[k])}" for k in o)
        x, y, z = points[j]
        pt_lines.append(f"{j + 1} {x:.17g} {y:.17g} {z:.17g} 128 128 128 {err[j]:.6g} {track}")
    return {
        "cameras.txt": cameras_txt,
        "images.txt": images_txt,
        "points3D.txt": "\n".join(pt_lines) + "\n",
    }
