"""Stage ``features``: detect and store keypoints and descriptors for every camera's image."""

from __future__ import annotations

import logging
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from pipeline.config import FeaturesConfig
from pipeline.errors import InputError
from pipeline.frontend.duplicates import find_duplicates, thumbnail
from pipeline.frontend.executor import Executor, LocalExecutor
from pipeline.frontend.features import (
    FEATURES_CODE_VERSION,
    ImageFeatures,
    detect_features,
    feature_settings,
    load_image,
)
from pipeline.frontend.store import Store, settings_key
from pipeline.io.cameras import resolve_path
from pipeline.io.work_files import save_work_file
from pipeline.scene.cameras import CameraSet
from pipeline.stages.common import (
    finish_stage,
    progress,
    stage_clock,
    worker_count,
)
from pipeline.stages.records import CameraFeatures, FeaturesOutput
from pipeline.stages.workdir import WorkDir

__all__ = [
    "IMAGE_SUFFIXES",
    "run_features",
]


logger = logging.getLogger(__name__)


#: File suffixes treated as images when looking for images that no camera names.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm")


# --- stage 1: features ----------------------------------------------------------


def _unreferenced_images(camera_set: CameraSet) -> list[str]:
    """Image files in the cameras' image folders that no camera names."""
    named = {resolve_path(c.image) for c in camera_set.cameras}
    folders = {resolve_path(c.image).parent for c in camera_set.cameras}
    extra = []
    for d in sorted(folders):
        if not d.is_dir():
            continue
        for p in sorted(d.iterdir()):
            if p.suffix.lower() in IMAGE_SUFFIXES and resolve_path(p) not in named:
                extra.append(str(p))
    return extra


def _timed_detect(
    gray: np.ndarray, fcfg, low_first: bool = False
) -> tuple[ImageFeatures, float, float]:
    t0, c0 = time.perf_counter(), time.thread_time()
    f = detect_features(gray, fcfg, low_texture_first=low_first)
    return f, time.perf_counter() - t0, time.thread_time() - c0


def _load(cam):
    """``load_image`` of a camera, or the InputError it raised (handled in order)."""
    try:
        return load_image(cam.image, camera_id=cam.id)
    except InputError as exc:
        return exc


def run_features(
    workdir: WorkDir,
    config: FeaturesConfig,
    cams: CameraSet,
    *,
    executor: Executor | None = None,
) -> FeaturesOutput:
    """Stage 1: read each camera's image, check it, detect (or load) its features.

    A camera whose image is missing, unreadable or corrupt gets status ``no_image``;
    one whose image size differs from its intrinsics gets ``rejected``; both carry a
    reason naming the camera and the file, and the run carries on with the rest.
    Images in the cameras' folders that no camera names are listed with a warning.
    Images are decoded in ``features.workers`` threads (OpenCV releases the GIL) and
    their features detected by ``executor`` (default: a ``LocalExecutor`` of
    ``features.workers`` threads; ``pipeline.frontend.executor``); the store is written
    from this thread.

    Writes ``OUT/features.json`` and ``OUT/reports/features.json``; returns the record.
    """
    t0 = stage_clock()
    fcfg = config
    workers = worker_count(fcfg.workers)
    entries = []
    computed = cached = 0
    seconds = []
    cpu_seconds = []
    n = len(cams.cameras)
    thumbs: list = [None] * n  # for the duplicate-image test
    bar = progress(range(n), n, "features")
    executor = executor or LocalExecutor(workers)
    with Store(workdir.store_path) as store, ThreadPoolExecutor(workers) as pool:
        loads: deque = deque()
        todo: list = []  # (entry, key, sha256) of the i-th detection task
        few = [0, 0]  # detected images with at most sift_min_features keypoints, and all

        def detections():
            """Load each image in order (threads), check it; yield what the store lacks."""
            nonlocal cached
            for i, cam in enumerate(cams.cameras):
                while len(loads) < workers and i + len(loads) < n:
                    loads.append(pool.submit(_load, cams.cameras[i + len(loads)]))
                img = loads.popleft().result()
                entry = {"id": cam.id, "image": str(cam.image), "status": "ok", "reason": ""}
                entries.append(entry)
                if isinstance(img, InputError):
                    entry.update(status="no_image", reason=str(img))
                    logger.warning("%s", img)
                    bar.update(1)
                    continue
                k = cam.intrinsics
                if (img.width_px, img.height_px) != (k.width, k.height):
                    entry.update(
                        status="rejected",
                        reason=(
                            f"camera {cam.id!r}: image {cam.image} is {img.width_px}x"
                            f"{img.height_px} px but its intrinsics say {k.width}x{k.height}"
                        ),
                    )
                    logger.warning("%s", entry["reason"])
                    bar.update(1)
                    continue
                thumbs[i] = thumbnail(img.gray)
                key = settings_key(
                    "features",
                    image=img.sha256,
                    features=feature_settings(fcfg),
                    code=FEATURES_CODE_VERSION,
                )
                entry.update(sha256=img.sha256, features_key=key)
                feats = store.get_features(key)
                if feats is None:
                    todo.append((entry, key, img.sha256))
                    # SIFT's low-texture pass first once three in four of four or more
                    # images so far needed it (detect_features: the same features, one
                    # detection instead of two; a rich image then costs one more).
                    low_first = few[1] >= 4 and 4 * few[0] >= 3 * few[1]
                    yield img.gray, fcfg, low_first  # the image travels once, to its worker
                else:
                    cached += 1
                    _feature_status(entry, feats)
                    bar.update(1)

        try:
            for j, (feats, dt, dc) in executor.map_unordered(_timed_detect, detections()):
                entry, key, sha = todo[j]
                store.put_features(key, sha, feats, dt)
                few[0] += feats.num_keypoints <= fcfg.sift_min_features
                few[1] += 1
                seconds.append(dt)
                cpu_seconds.append(dc)
                computed += 1
                _feature_status(entry, feats)
                bar.update(1)
        finally:
            for fut in loads:
                fut.cancel()
            bar.close()
    _reject_duplicates(entries, thumbs, fcfg.duplicate_max_rms_grey)
    extra = _unreferenced_images(cams)
    for p in extra:
        logger.warning("image %s has no camera in %s; ignored", p, cams.source)
    output = FeaturesOutput(tuple(CameraFeatures(**e) for e in entries), tuple(extra))
    save_work_file(workdir, output)
    ok = sum(e["status"] == "ok" for e in entries)
    decisions = [e["reason"] for e in entries if e["reason"]]
    decisions += [f"image {p} has no camera in {cams.source}; ignored" for p in extra]
    finish_stage(
        workdir,
        "features",
        t0,
        {
            "num_cameras": len(entries),
            "num_with_features": ok,
            "computed": computed,
            "from_store": cached,
            "detector": fcfg.detector,
            "workers": workers,
            "executor": executor.describe(),
            "seconds_per_image": float(np.mean(seconds)) if seconds else None,
            "cpu_seconds_per_image": float(np.mean(cpu_seconds)) if cpu_seconds else None,
            "keypoints_median": float(
                np.median([e.get("num_keypoints", 0) for e in entries if e["status"] == "ok"])
            )
            if ok
            else 0.0,
            "decisions": decisions,
        },
    )
    logger.info(
        "features: %d of %d cameras usable (%d computed, %d from the store)",
        ok,
        len(entries),
        computed,
        cached,
    )
    return output


def _reject_duplicates(entries: list[dict], thumbs: list, max_rms_grey: float) -> None:
    """Leave out both cameras of every identical or near-identical image pair, with a reason."""
    ok = [e["status"] == "ok" for e in entries]  # no keypoints: already left out, as such
    sha = [e.get("sha256") if k else None for e, k in zip(entries, ok, strict=True)]
    thumbs = [t if k else None for t, k in zip(thumbs, ok, strict=True)]
    for d in find_duplicates(sha, thumbs, max_rms_grey):
        how = (
            "the same file content (SHA-256)"
            if d.kind == "identical"
            else f"near-identical: RMS difference {d.rms_grey:.2f} grey levels on a 32 x 24 "
            f"thumbnail <= features.duplicate_max_rms_grey"
        )
        for me, other in ((entries[d.a], entries[d.b]), (entries[d.b], entries[d.a])):
            why = (
                f"camera {me['id']!r}: image {me['image']} and camera {other['id']!r}'s image "
                f"{other['image']} are one image ({how}); both cameras left out, since one "
                "image cannot give two cameras' yaws"
            )
            me["reason"] = why if me["status"] == "ok" else f"{me['reason']}; {why}"
            me["status"] = "rejected"
            logger.warning("%s", why)


def _feature_status(entry: dict, feats: ImageFeatures) -> None:
    """Record the keypoint count; a camera without keypoints gets ``no_matches``."""
    entry["num_keypoints"] = feats.num_keypoints
    if feats.num_keypoints == 0:
        entry.update(
            status="no_matches", reason=f"camera {entry['id']!r}: no keypoints in {entry['image']}"
        )
        logger.warning("%s", entry["reason"])
