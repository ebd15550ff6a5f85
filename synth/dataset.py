"""Render a layout into a dataset folder, the layout a user with real cameras writes.

``DIR/`` receives:

- ``images/<id>.png`` (or ``.jpg``), one per camera;
- ``cameras.yaml`` (``pipeline.io.cameras``): what a real user knows, i.e. intrinsics
  and gravity (with the configured sensor errors), never the yaw;
- ``ground_truth.yaml`` (``pipeline.io.ground_truth``): the true poses and the pairs
  whose views overlap, with the overlap fraction;
- ``layout.yaml``: the effective layout (every default and the seed filled in), which
  renders the same dataset again;
- ``render_report.json``: timings and counts;
- ``camnet-manifest.json`` (``pipeline.stages.workdir.Manifest``): every file written
  here, so that ``--force`` deletes these and never a file of the user's (a photo put
  in ``DIR/images`` stays).

Overlap of two views (``ground_truth.yaml`` pairs): the ground (z = 0) is sampled on a
grid of step ``overlap_step_m``; a sample is seen by a camera when it projects inside
the image, lies within ``overlap_range_m`` of the camera, and is not hidden (the
rendered depth at its pixel agrees with its own depth). The overlap is the
intersection over union of the two cameras' seen samples.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from pipeline.errors import InputError
from pipeline.geometry.gravity import down_from_level_from_cam
from pipeline.io.cameras import make_camera, write_cameras
from pipeline.io.ground_truth import ground_truth_camera, write_ground_truth
from pipeline.scene.cameras import CameraSet
from pipeline.scene.ground_truth import GroundTruth, GroundTruthPair
from pipeline.stages.workdir import Manifest
from synth.layout import STREAM_NOISE, STREAM_SENSOR, CameraPose, Layout, stream_rng
from synth.object_scene import ObjectSceneOptions, build_object_scene, facing_mask
from synth.render import Renderer, degrade_image, project_points
from synth.scene import build_scene

__all__ = [
    "OUTPUT_FILES",
    "DatasetResult",
    "ground_samples",
    "overlap_pairs",
    "perturb_down",
    "render_dataset",
    "visible_ground_mask",
]

logger = logging.getLogger(__name__)

#: Files (besides ``images/``) that ``render_dataset`` writes.
OUTPUT_FILES = ("cameras.yaml", "ground_truth.yaml", "layout.yaml", "render_report.json")

#: Depth agreement for "not hidden": relative, plus an absolute floor in metres.
_DEPTH_REL_TOL = 0.02
_DEPTH_ABS_TOL_M = 0.05


@dataclass(frozen=True)
class DatasetResult:
    """What ``render_dataset`` wrote.

    Attributes
    ----------
    out_dir : Path
    cameras : CameraSet
        As written to ``cameras.yaml`` (with the sensor errors).
    ground_truth : GroundTruth
    report : dict
        Timings (seconds) and counts, as in ``render_report.json``.
    """

    out_dir: Path
    cameras: CameraSet
    ground_truth: GroundTruth
    report: dict


def perturb_down(down: np.ndarray, sigma_rad: float, rng: np.random.Generator) -> np.ndarray:
    """Tilt a unit vector by an isotropic Gaussian error of ``sigma_rad`` per axis.

    The error lies in the plane orthogonal to ``down`` (two independent Gaussian
    components), so the angle between input and output is Rayleigh distributed with
    scale ``sigma_rad`` (mean ``sigma_rad * sqrt(pi/2)``).
    """
    d = np.asarray(down, dtype=np.float64)
    if sigma_rad <= 0:
        return d.copy()
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    g = rng.normal(0.0, sigma_rad, 2)
    angle = float(np.hypot(*g))
    if angle == 0.0:
        return d.copy()
    axis_dir = (g[0] * e1 + g[1] * e2) / angle
    return math.cos(angle) * d + math.sin(angle) * axis_dir


def ground_samples(cams, step_m: float, range_m: float, bounds_m=None) -> np.ndarray:
    """(P, 3) grid of ground points within ``range_m`` of the cameras' bounding box.

    ``bounds_m`` (``[x_min, y_min, x_max, y_max]``, e.g. the scene's ground) clips it.
    """
    xy = np.array([c.position_m[:2] for c in cams])
    lo, hi = xy.min(0) - range_m, xy.max(0) + range_m
    if bounds_m is not None:
        lo, hi = np.maximum(lo, bounds_m[:2]), np.minimum(hi, bounds_m[2:])
    xs = np.arange(lo[0] + step_m / 2, hi[0], step_m)
    ys = np.arange(lo[1] + step_m / 2, hi[1], step_m)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)


def visible_ground_mask(
    points_m: np.ndarray, camera: CameraPose, depth_m: np.ndarray | None, range_m: float
) -> np.ndarray:
    """Which ground samples the camera sees (inside the image, in range, not hidden).

    Parameters
    ----------
    points_m : (P, 3) world points on the ground.
    camera : CameraPose
    depth_m : (H, W) rendered depth of the camera (0 = nothing hit), or None to
        ignore occlusion (geometry only, no rendering).
    range_m : float

    Returns
    -------
    (P,) bool
    """
    k = camera.intrinsics
    uv, z = project_points(points_m, camera.R_world_from_cam, camera.position_m, k)
    dist = np.linalg.norm(points_m - camera.position_m, axis=1)
    ok = (z > 0) & (dist <= range_m)
    c = np.rint(np.nan_to_num(uv[:, 0], nan=-1.0)).astype(np.int64)
    r = np.rint(np.nan_to_num(uv[:, 1], nan=-1.0)).astype(np.int64)
    ok &= (c >= 0) & (c < k.width) & (r >= 0) & (r < k.height)
    if depth_m is None:
        return ok
    seen = np.zeros(len(points_m), bool)
    idx = np.flatnonzero(ok)
    d = depth_m[r[idx], c[idx]]
    seen[idx] = (d > 0) & (np.abs(d - z[idx]) <= _DEPTH_REL_TOL * z[idx] + _DEPTH_ABS_TOL_M)
    return seen


def overlap_pairs(ids, masks: np.ndarray, min_overlap: float) -> tuple[GroundTruthPair, ...]:
    """Pairs (i < j in camera order) whose seen-ground IoU is at least ``min_overlap``.

    Parameters
    ----------
    ids : sequence of str, length N
    masks : (N, P) bool
    min_overlap : float
    """
    m = masks.astype(np.float32)
    inter = m @ m.T
    count = m.sum(1)
    union = count[:, None] + count[None, :] - inter
    pairs = []
    n = len(ids)
    for i in range(n):
        for j in range(i + 1, n):
            iou = float(inter[i, j] / union[i, j]) if union[i, j] > 0 else 0.0
            if iou >= min_overlap and iou > 0:
                pairs.append(GroundTruthPair(ids[i], ids[j], round(iou, 6)))
    return tuple(pairs)


def _prepare_out_dir(out_dir: Path, force: bool, targets: list[Path]) -> Manifest:
    """Check ``out_dir``, clear what an earlier render recorded (``force``), record ``targets``.

    Only files in the folder's manifest are deleted, so a stale image of an earlier
    render cannot linger and a file of the user's is never touched. In a folder without
    a manifest, ``force`` refuses to overwrite a file at one of ``targets`` unless the
    folder is an older render (it holds ``render_report.json``).
    """
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir}: exists and is not a folder")
    manifest = Manifest(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        if not force:
            raise InputError(f"--out {out_dir}: folder is not empty; pass --force to overwrite it")
        if manifest.exists():
            manifest.delete_recorded()
        elif not (out_dir / "render_report.json").is_file():
            clash = next((p for p in targets if p.exists()), None)
            if clash is not None:
                raise InputError(
                    f"--out {out_dir} holds {clash.relative_to(out_dir)}, which camnet did not "
                    "write; --force would overwrite it: move it or choose another folder"
                )
    try:
        (out_dir / "images").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {out_dir}: cannot create the folder ({exc.strerror})") from None
    return manifest.record(*targets)


def _write_image(path: Path, rgb: np.ndarray, fmt: str, quality: int) -> None:
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
        if fmt == "jpeg"
        else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    )
    ok, buf = cv2.imencode(path.suffix, bgr, params)
    if not ok:
        raise InputError(f"{path}: cannot encode image")
    path.write_bytes(buf.tobytes())


def render_dataset(
    layout: Layout, out_dir: str | Path, *, force: bool = False, progress: bool | None = None
) -> DatasetResult:
    """Render every camera of ``layout`` and write the dataset folder.

    Parameters
    ----------
    layout : Layout
    out_dir : str or Path
        Created if missing; must be empty unless ``force``.
    force : bool
        Overwrite a non-empty folder: removes the files an earlier render recorded in
        the folder's manifest, nothing else.
    progress : bool, optional
        Show a tqdm progress bar (default: when there are more than 8 cameras).

    Returns
    -------
    DatasetResult

    Raises
    ------
    InputError
        ``out_dir`` is not empty and ``force`` is false, or is a file.
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    ro = layout.render
    cams = layout.cameras
    ext = "jpg" if ro.image_format == "jpeg" else "png"
    targets = [out_dir / name for name in OUTPUT_FILES]
    targets += [out_dir / "images" / f"{cam.id}.{ext}" for cam in cams]
    _prepare_out_dir(out_dir, force, targets)
    t0 = time.perf_counter()
    if isinstance(layout.scene, ObjectSceneOptions):
        # Overlap on the object's surface (facing samples), at any range.
        scene = build_object_scene(layout.scene, layout.seed)
        samples, normals, range_m = scene.surface_points_m, scene.surface_normals, math.inf
    else:
        scene = build_scene(np.array([c.position_m for c in cams]), layout.scene, layout.seed)
        samples = ground_samples(cams, ro.overlap_step_m, ro.overlap_range_m, scene.ground_bounds_m)
        normals, range_m = None, ro.overlap_range_m
    t_scene = time.perf_counter() - t0
    noise_rng = stream_rng(layout.seed, STREAM_NOISE)
    sensor_rng = stream_rng(layout.seed, STREAM_SENSOR)
    masks = np.zeros((len(cams), len(samples)), bool)
    known = []
    t_write = 0.0
    k0 = cams[0].intrinsics
    show = progress if progress is not None else len(cams) > 8
    with Renderer(scene, ro, k0.width, k0.height) as renderer:
        for i, cam in enumerate(
            tqdm(cams, desc=f"render {layout.name}", unit="img", disable=not show)
        ):
            color, depth = renderer.render(cam)
            t1 = time.perf_counter()
            masks[i] = visible_ground_mask(samples, cam, depth, range_m)
            if normals is not None:
                masks[i] &= facing_mask(samples, normals, cam.position_m)
            image = degrade_image(color, ro, noise_rng)
            path = out_dir / "images" / f"{cam.id}.{ext}"
            _write_image(path, image, ro.image_format, ro.jpeg_quality)
            known.append(_known_camera(cam, path, ro, sensor_rng))
            t_write += time.perf_counter() - t1
        stats = renderer.stats
    camera_set = CameraSet(cameras=tuple(known), anchor=cams[0].id, source=out_dir / "cameras.yaml")
    write_cameras(out_dir / "cameras.yaml", camera_set)
    gt = GroundTruth(
        cameras=tuple(
            ground_truth_camera(
                c.id,
                yaw_rad=c.yaw_rad,
                position_m=c.position_m,
                tilt_rad=c.tilt_rad,
                roll_rad=c.roll_rad,
            )
            for c in cams
        ),
        pairs=overlap_pairs([c.id for c in cams], masks, ro.min_overlap),
        source=out_dir / "ground_truth.yaml",
    )
    write_ground_truth(out_dir / "ground_truth.yaml", gt, anchor=camera_set.anchor)
    header = (
        f"# Effective layout of this dataset (defaults and seed filled in).\n"
        f"# Re-render: camnet render {out_dir / 'layout.yaml'} --out NEW_DIR\n"
    )
    (out_dir / "layout.yaml").write_text(
        header + yaml.safe_dump(layout.spec, sort_keys=False, default_flow_style=None)
    )
    report = {
        "layout": layout.name,
        "seed": layout.seed,
        "cameras": len(cams),
        "pairs": len(gt.pairs),
        "scene_build_s": round(t_scene, 4),
        "renderer_setup_s": round(stats.setup_s, 4),
        "first_frame_s": round(stats.first_frame_s, 4),
        "frames_per_s": round(stats.fps, 3) if math.isfinite(stats.fps) else None,
        "postprocess_write_s": round(t_write, 4),
        "total_s": round(time.perf_counter() - t_start, 4),
    }
    (out_dir / "render_report.json").write_text(json.dumps(report, indent=2) + "\n")
    logger.info(
        "rendered %d cameras of %s into %s (%d overlapping pairs, %.1f s)",
        len(cams),
        layout.name,
        out_dir,
        len(gt.pairs),
        report["total_s"],
    )
    return DatasetResult(out_dir=out_dir, cameras=camera_set, ground_truth=gt, report=report)


def _known_camera(cam: CameraPose, image: Path, ro, rng: np.random.Generator):
    """What the user "knows": intrinsics and gravity with the configured errors."""
    k = cam.intrinsics
    scale = 1.0 + (
        rng.normal(0.0, ro.intrinsics_error_pct / 100.0) if ro.intrinsics_error_pct > 0 else 0.0
    )
    k_known = replace(k, fx=k.fx * scale, fy=k.fy * scale) if scale != 1.0 else k
    sigma = math.radians(ro.gravity_noise_deg)
    down = perturb_down(down_from_level_from_cam(cam.R_level_from_cam), sigma, rng)
    return make_camera(
        cam.id,
        image,
        k_known,
        down_cam=down,
        gravity_sigma_rad=sigma,
        height_m=float(cam.position_m[2]),
        focal_sigma_rel=ro.intrinsics_error_pct / 100.0,
    )
