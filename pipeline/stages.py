"""Run order of ``camnet calibrate``: one ``run_<stage>(workdir, config)`` per stage.

Stages, in order (``pipeline.workdir.STAGES``)::

    features -> matching -> two_view -> verify -> estimate -> report

Each stage reads what the previous ones wrote into the work folder (through
``WorkDir``), writes its own outputs atomically, and writes ``OUT/reports/<stage>.json``
with its wall time, counts and decisions; it logs one INFO summary and shows a tqdm
progress bar (on a terminal). The expensive results (features, matches, two-view
geometry) live in the SQLite store (``pipeline/store.py``), keyed by image content and
settings, so rerunning after an interruption recomputes only what is missing.

``run_calibrate`` validates the inputs, records them in ``OUT/inputs.json`` with the
effective config, and runs every stage.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import __version__
from pipeline.config import CamnetConfig, to_mapping
from pipeline.errors import DegenerateInputError, InputError
from pipeline.features import (
    ImageFeatures,
    detect_features,
    feature_settings,
    load_image,
    undistort_points,
)
from pipeline.io.cameras import load_cameras
from pipeline.io.measurements import write_measurements
from pipeline.matching import match_pairs, match_settings, select_pairs
from pipeline.store import Store, settings_key
from pipeline.types import CameraSet, MeasurementGraph
from pipeline.verify import CandidateEdges, verify_edges
from pipeline.workdir import STAGES, WorkDir

__all__ = [
    "IMAGE_SUFFIXES",
    "CalibrationRun",
    "cheirality_ratio",
    "load_camera_set",
    "measurement_graph_from_edges",
    "run_calibrate",
    "run_estimate",
    "run_features",
    "run_matching",
    "run_report",
    "run_two_view",
    "run_verify",
]

logger = logging.getLogger(__name__)

#: File suffixes treated as images when looking for images that no camera names.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm")


@dataclass(frozen=True)
class CalibrationRun:
    """What ``run_calibrate`` did.

    Attributes
    ----------
    workdir : WorkDir
    result : dict
        The content of ``OUT/result.json``.
    stage_seconds : dict of str to float
        Wall time per stage.
    """

    workdir: WorkDir
    result: dict
    stage_seconds: dict


def _progress(iterable, total: int, desc: str):
    return tqdm(iterable, total=total, desc=f"camnet {desc}", unit="it", leave=False, disable=None)


def load_camera_set(workdir: WorkDir) -> CameraSet:
    """The cameras named in ``OUT/inputs.json``."""
    inputs = workdir.load_json("inputs")
    return load_cameras(inputs["cameras"])


def _start() -> tuple[float, float]:
    """Wall and CPU clocks at the start of a stage."""
    return time.perf_counter(), time.process_time()


def _finish(workdir: WorkDir, stage: str, t0: tuple[float, float], report: dict) -> dict:
    # CPU time beside wall time: on a shared machine the wall time mostly measures the load.
    report = {
        "stage": stage,
        "wall_s": round(time.perf_counter() - t0[0], 4),
        "cpu_s": round(time.process_time() - t0[1], 4),
        **report,
    }
    workdir.save_stage_report(stage, report)
    return report


# --- stage 1: features ----------------------------------------------------------


def _unreferenced_images(camera_set: CameraSet) -> list[str]:
    """Image files in the cameras' image folders that no camera names."""
    named = {Path(c.image).resolve() for c in camera_set.cameras}
    folders = {Path(c.image).resolve().parent for c in camera_set.cameras}
    extra = []
    for d in sorted(folders):
        if not d.is_dir():
            continue
        for p in sorted(d.iterdir()):
            if p.suffix.lower() in IMAGE_SUFFIXES and p.resolve() not in named:
                extra.append(str(p))
    return extra


def _workers(n: int) -> int:
    """Thread count of a ``workers`` setting (0: one per CPU)."""
    if n < 0:
        raise ValueError(f"workers must be >= 0 (0: one per CPU), got {n}")
    return n or os.cpu_count() or 1


def _timed_detect(gray: np.ndarray, fcfg) -> tuple[ImageFeatures, float, float]:
    t0, c0 = time.perf_counter(), time.thread_time()
    f = detect_features(gray, fcfg)
    return f, time.perf_counter() - t0, time.thread_time() - c0


def _load(cam):
    """``load_image`` of a camera, or the InputError it raised (handled in order)."""
    try:
        return load_image(cam.image, camera_id=cam.id)
    except InputError as exc:
        return exc


def run_features(workdir: WorkDir, config: CamnetConfig) -> dict:
    """Stage 1: read each camera's image, check it, detect (or load) its features.

    A camera whose image is missing, unreadable or corrupt gets status ``no_image``;
    one whose image size differs from its intrinsics gets ``rejected``; both carry a
    reason naming the camera and the file, and the run carries on with the rest.
    Images in the cameras' folders that no camera names are listed with a warning.
    Images are decoded and their features detected in ``features.workers`` threads
    (OpenCV releases the GIL); the store is written from this thread.

    Writes ``OUT/features.json`` and ``OUT/reports/features.json``; returns the report.
    """
    t0 = _start()
    cams = load_camera_set(workdir)
    fcfg = config.features
    workers = _workers(fcfg.workers)
    entries = []
    computed = cached = 0
    seconds = []
    cpu_seconds = []
    n = len(cams.cameras)
    bar = _progress(range(n), n, "features")
    with Store(workdir.store_path) as store, ThreadPoolExecutor(workers) as pool:
        loads: deque = deque()
        detects: deque = deque()  # (entry, key, sha256, future) in camera order

        def store_done(block: bool) -> None:
            nonlocal computed
            while detects and (block or detects[0][3].done() or len(detects) > workers):
                entry, key, sha, fut = detects.popleft()
                feats, dt, dc = fut.result()
                store.put_features(key, sha, feats, dt)
                seconds.append(dt)
                cpu_seconds.append(dc)
                computed += 1
                _feature_status(entry, feats)
                bar.update(1)

        try:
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
                key = settings_key("features", image=img.sha256, features=feature_settings(fcfg))
                entry.update(sha256=img.sha256, features_key=key)
                feats = store.get_features(key)
                if feats is None:
                    detects.append(
                        (entry, key, img.sha256, pool.submit(_timed_detect, img.gray, fcfg))
                    )
                else:
                    cached += 1
                    _feature_status(entry, feats)
                    bar.update(1)
                store_done(block=False)
            store_done(block=True)
        finally:
            for fut in [*loads, *(d[3] for d in detects)]:
                fut.cancel()
            bar.close()
    extra = _unreferenced_images(cams)
    for p in extra:
        logger.warning("image %s has no camera in %s; ignored", p, cams.source)
    workdir.save_json("features", {"cameras": entries, "images_without_camera": extra})
    ok = sum(e["status"] == "ok" for e in entries)
    decisions = [e["reason"] for e in entries if e["reason"]]
    decisions += [f"image {p} has no camera in {cams.source}; ignored" for p in extra]
    report = _finish(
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
    return report


def _feature_status(entry: dict, feats: ImageFeatures) -> None:
    """Record the keypoint count; a camera without keypoints gets ``no_matches``."""
    entry["num_keypoints"] = feats.num_keypoints
    if feats.num_keypoints == 0:
        entry.update(
            status="no_matches", reason=f"camera {entry['id']!r}: no keypoints in {entry['image']}"
        )
        logger.warning("%s", entry["reason"])


def _load_features(workdir: WorkDir, store: Store) -> tuple[list[dict], list]:
    entries = workdir.load_json("features")["cameras"]
    feats: list[ImageFeatures | None] = []
    for e in entries:
        f = store.get_features(e["features_key"]) if e["status"] == "ok" else None
        if e["status"] == "ok" and f is None:
            raise InputError(
                f"features of camera {e['id']!r} are missing from {store.path}: rerun "
                "the features stage (camnet calibrate resumes) or use --force"
            )
        feats.append(f)
    return entries, feats


# --- stage 2: matching ----------------------------------------------------------


def run_matching(workdir: WorkDir, config: CamnetConfig) -> dict:
    """Stage 2: select candidate pairs and match them (ratio test, mutual check).

    Pairs missing from the store are matched in ``matching.workers`` threads
    (``pipeline.matching.match_pairs``) and stored in pair order as they finish. The
    matches' store key holds both feature keys and ``match_settings`` (ratio, mutual,
    matcher, code version), so a changed matcher setting recomputes.

    Writes ``OUT/pairs.json`` and ``OUT/reports/matching.json``; returns the report.
    """
    t0 = _start()
    mcfg = config.matching
    settings = match_settings(mcfg)
    with Store(workdir.store_path) as store:
        entries, feats = _load_features(workdir, store)
        ts = time.perf_counter()
        sel = select_pairs(feats, mcfg)
        select_s = time.perf_counter() - ts
        keys = [
            settings_key(
                "matches",
                a=entries[int(a)]["features_key"],
                b=entries[int(b)]["features_key"],
                matching=settings,
            )
            for a, b in sel.pairs
        ]
        counts: list[int | None] = [None] * len(keys)
        for p, key in enumerate(keys):
            m = store.get_matches(key)
            if m is not None:
                counts[p] = len(m)
        todo = [p for p, c in enumerate(counts) if c is None]
        cached = len(keys) - len(todo)
        seconds, cpu_seconds = [], []
        results = match_pairs(feats, sel.pairs[todo], mcfg)
        for p, (m, dt, dc) in zip(todo, _progress(results, len(todo), "matching"), strict=True):
            store.put_matches(keys[p], m, dt)
            counts[p] = len(m)
            seconds.append(dt)
            cpu_seconds.append(dc)
        computed = len(todo)
        pairs = []
        for p, (a, b) in enumerate(sel.pairs):
            a, b = int(a), int(b)
            sim = float(sel.similarity[p])
            pairs.append(
                {
                    "a": a,
                    "b": b,
                    "source": entries[a]["id"],
                    "target": entries[b]["id"],
                    "num_matches": counts[p],
                    "matches_key": keys[p],
                    "similarity": None if np.isnan(sim) else sim,
                }
            )
    workdir.save_json("pairs", {"method": sel.method, "pairs": pairs})
    enough = sum(p["num_matches"] >= mcfg.min_matches for p in pairs)
    report = _finish(
        workdir,
        "matching",
        t0,
        {
            "pair_selection": sel.method,
            "matcher": mcfg.matcher,
            "workers": _workers(mcfg.workers),
            "num_pairs": len(pairs),
            "num_pairs_with_min_matches": enough,
            "computed": computed,
            "from_store": cached,
            "selection_s": round(select_s, 4),
            "seconds_per_pair": float(np.mean(seconds)) if seconds else None,
            "cpu_seconds_per_pair": float(np.mean(cpu_seconds)) if cpu_seconds else None,
            "decisions": [],
        },
    )
    logger.info(
        "matching: %d pairs (%s), %d with at least %d matches (%d computed, %d from the store)",
        len(pairs),
        sel.method,
        enough,
        mcfg.min_matches,
        computed,
        cached,
    )
    return report


# --- stage 3: two-view geometry ---------------------------------------------------


def cheirality_ratio(
    R_u_from_v: np.ndarray, t_u_from_v: np.ndarray, x_v: np.ndarray, x_u: np.ndarray
) -> float:
    """Fraction of correspondences triangulated in front of both cameras.

    Midpoint triangulation of ``lambda_u x_u = lambda_v R x_v + t`` (least squares in
    the two depths), on normalised homogeneous coordinates ``x = K^-1 (u, v, 1)``.

    Parameters
    ----------
    R_u_from_v : (3, 3)
    t_u_from_v : (3,)
    x_v, x_u : (N, 3)

    Examples
    --------
    >>> x = np.array([[0.1, 0.0, 1.0], [-0.2, 0.1, 1.0]])
    >>> t = np.array([-1.0, 0.0, 0.0])   # camera u one unit to the right of v
    >>> X = 4.0 * x                      # points 4 units in front of v
    >>> xu = (X + t) / (X + t)[:, 2:]
    >>> cheirality_ratio(np.eye(3), t, x, xu), cheirality_ratio(np.eye(3), -t, x, xu)
    (1.0, 0.0)
    """
    if len(x_v) == 0:
        return 0.0
    a = x_v @ np.asarray(R_u_from_v).T
    b = x_u
    t = np.asarray(t_u_from_v).reshape(3)
    aa = np.einsum("ni,ni->n", a, a)
    bb = np.einsum("ni,ni->n", b, b)
    ab = np.einsum("ni,ni->n", a, b)
    at = a @ t
    bt = b @ t
    det = aa * bb - ab * ab
    ok = np.abs(det) > 1e-15
    det = np.where(ok, det, 1.0)
    lam_v = (-at * bb + ab * bt) / det
    lam_u = (aa * bt - ab * at) / det
    return float(np.mean(ok & (lam_v > 0) & (lam_u > 0)))


def _two_view_key(match_key: str, cam_v, cam_u, two_view_cfg) -> str:
    return settings_key(
        "two_view",
        matches=match_key,
        K_v=cam_v.K,
        K_u=cam_u.K,
        dist_v=list(cam_v.distortion),
        dist_u=list(cam_u.distortion),
        G_v=cam_v.R_level_from_cam,
        G_u=cam_u.R_level_from_cam,
        sigma_v=cam_v.gravity_sigma_rad,
        sigma_u=cam_u.gravity_sigma_rad,
        two_view=to_mapping(two_view_cfg),
    )


def _two_view_payload(yaw, info, pts_v, pts_u, K_v, K_u, num_matches: int) -> dict:
    """Plain-data record of one pair's ``estimate_relative_yaw`` output (TwoViewInfo)."""
    ok = bool(info.ok) and yaw is not None
    out = {
        "ok": ok,
        "decision": "" if ok else (info.decision or "two-view geometry failed"),
        "num_matches": num_matches,
        "route": info.route,
        "inliers": int(info.num_inliers),
        "inlier_ratio": float(info.inlier_ratio),
        "iterations": int(info.ransac_iterations),
        "sampson_rms_px": None
        if not np.isfinite(info.sampson_rms_px)
        else float(info.sampson_rms_px),
    }
    if not ok:
        return out
    mask = np.asarray(info.inlier_mask, bool)
    R = np.asarray(yaw.R_u_from_v, float)
    t = np.asarray(yaw.t_u_from_v, float).reshape(3)
    hv = np.column_stack([pts_v[mask], np.ones(mask.sum())]) @ np.linalg.inv(K_v).T
    hu = np.column_stack([pts_u[mask], np.ones(mask.sum())]) @ np.linalg.inv(K_u).T
    out.update(
        eta_rad=float(yaw.eta_rad),
        eta_sigma_rad=float(yaw.eta_sigma_rad),
        residual_tilt_rad=float(yaw.residual_tilt_rad),
        cheirality_ratio=cheirality_ratio(R, t, hv, hu),
        R_u_from_v=R.tolist(),
        t_u_from_v=t.tolist(),
    )
    return out


def _prefilter_key(match_key: str, cam_v, cam_u, mcfg) -> str:
    return settings_key(
        "prefilter",
        matches=match_key,
        K_v=cam_v.K,
        K_u=cam_u.K,
        dist_v=list(cam_v.distortion),
        dist_u=list(cam_u.distortion),
        threshold_px=mcfg.prefilter_threshold_px,
        confidence=mcfg.prefilter_confidence,
        max_iterations=mcfg.prefilter_max_iterations,
    )


def _prefilter_inliers(pts_v: np.ndarray, pts_u: np.ndarray, mcfg) -> int:
    """Inliers of a fundamental matrix (OpenCV USAC/MAGSAC, seeded) on undistorted pixels.

    A cheap upper bound on what the two-view routes can find: F has more freedom than
    the calibrated (and gravity-aware) models, so a pair short of inliers here is short
    there too, and is not worth the full RANSAC of the gravity-aware route. If OpenCV
    fails on the input, every match counts (the pair is not filtered out).
    """
    import cv2

    if len(pts_v) < 8:
        return 0
    cv2.setRNGSeed(0)
    try:
        _, mask = cv2.findFundamentalMat(
            pts_v,
            pts_u,
            cv2.USAC_MAGSAC,
            mcfg.prefilter_threshold_px,
            mcfg.prefilter_confidence,
            mcfg.prefilter_max_iterations,
        )
    except cv2.error as exc:
        # OpenCV 5.1's USAC asserts on some degenerate inputs (issue 5, "Known traps"):
        # the prefilter cannot decide, so it lets the pair through to the two-view stage.
        logger.debug("prefilter: OpenCV failed (%s); pair passed on", str(exc).splitlines()[-1])
        return len(pts_v)
    return 0 if mask is None else int(mask.sum())


def run_two_view(workdir: WorkDir, config: CamnetConfig) -> dict:
    """Stage 3: relative yaw of every pair with enough matches (``pipeline.two_view``).

    Keypoints are undistorted with each camera's model before geometry. The pair
    ``(a, b)`` is the edge ``(s, t) = (v, u) = (a, b)``: ``eta = theta_a - theta_b``.
    Writes ``OUT/two_view.json`` and ``OUT/reports/two_view.json``.
    """
    from pipeline.two_view import estimate_relative_yaw

    t0 = _start()
    cams = load_camera_set(workdir)
    pairs_doc = workdir.load_json("pairs")
    mcfg = config.matching
    min_matches = mcfg.min_matches
    min_inliers = config.verify.min_inliers
    prefilter_computed = 0
    records = []
    computed = cached = 0
    seconds = []
    with Store(workdir.store_path) as store:
        entries, feats = _load_features(workdir, store)
        undist: dict[int, np.ndarray] = {}

        def pts(i: int) -> np.ndarray:
            if i not in undist:
                c = cams.cameras[i]
                undist[i] = undistort_points(feats[i].keypoints_px, c.K, c.distortion)
            return undist[i]

        for p in _progress(pairs_doc["pairs"], len(pairs_doc["pairs"]), "two-view"):
            a, b = p["a"], p["b"]
            rec = {
                "a": a,
                "b": b,
                "source": p["source"],
                "target": p["target"],
                "num_matches": p["num_matches"],
            }
            records.append(rec)
            if p["num_matches"] < min_matches:
                rec.update(
                    ok=False,
                    stage="matching",
                    decision=(f"{p['num_matches']} matches < matching.min_matches = {min_matches}"),
                )
                continue
            cv, cu = cams.cameras[a], cams.cameras[b]

            def matched(p=p, a=a, b=b):
                m = store.get_matches(p["matches_key"])
                if m is None:
                    raise InputError(
                        f"matches of pair {p['source']}-{p['target']} are "
                        f"missing from {store.path}: rerun or use --force"
                    )
                return m, pts(a)[m[:, 0]], pts(b)[m[:, 1]]

            if mcfg.prefilter_threshold_px > 0:
                pkey = _prefilter_key(p["matches_key"], cv, cu, mcfg)
                pre = store.get_two_view(pkey)
                if pre is None:
                    _, pv, pu = matched()
                    ts = time.perf_counter()
                    pre = {"inliers": _prefilter_inliers(pv, pu, mcfg)}
                    store.put_two_view(pkey, pre, time.perf_counter() - ts)
                    prefilter_computed += 1
                rec["prefilter_inliers"] = pre["inliers"]
                if pre["inliers"] < min_inliers:
                    rec.update(
                        ok=False,
                        stage="prefilter",
                        decision=(
                            f"prefilter: {pre['inliers']} fundamental-matrix inliers "
                            f"< verify.min_inliers = {min_inliers}"
                        ),
                    )
                    continue
            key = _two_view_key(p["matches_key"], cv, cu, config.two_view)
            payload = store.get_two_view(key)
            if payload is None:
                m, pv, pu = matched()
                ts = time.perf_counter()
                yaw, info = estimate_relative_yaw(
                    pv,
                    pu,
                    cv.K,
                    cu.K,
                    cv.R_level_from_cam,
                    cu.R_level_from_cam,
                    config.two_view,
                    gravity_sigma_v_rad=cv.gravity_sigma_rad,
                    gravity_sigma_u_rad=cu.gravity_sigma_rad,
                )
                payload = _two_view_payload(yaw, info, pv, pu, cv.K, cu.K, len(m))
                dt = time.perf_counter() - ts
                payload["seconds"] = dt
                store.put_two_view(key, payload, dt)
                seconds.append(dt)
                computed += 1
            else:
                cached += 1
            rec.update(payload, stage="two_view")
            rec.setdefault(
                "gravity_sigma_rad", float(np.hypot(cv.gravity_sigma_rad, cu.gravity_sigma_rad))
            )
    workdir.save_json("two_view", {"route": config.two_view.route, "pairs": records})
    n_ok = sum(bool(r.get("ok")) for r in records)
    tried = sum(r.get("stage") == "two_view" for r in records)
    report = _finish(
        workdir,
        "two_view",
        t0,
        {
            "route": config.two_view.route,
            "num_pairs_tried": tried,
            "num_pairs_prefiltered_out": sum(r.get("stage") == "prefilter" for r in records),
            "prefilter_computed": prefilter_computed,
            "num_pairs_ok": n_ok,
            "computed": computed,
            "from_store": cached,
            "seconds_per_pair": float(np.mean(seconds)) if seconds else None,
            "decisions": [
                f"{r['source']}-{r['target']}: {r['decision']}"
                for r in records
                if r.get("stage") == "two_view" and not r.get("ok")
            ],
        },
    )
    logger.info(
        "two-view (%s): %d of %d pairs gave a relative yaw (%d computed, %d from the store)",
        config.two_view.route,
        n_ok,
        tried,
        computed,
        cached,
    )
    return report


# --- stage 4: verification --------------------------------------------------------


def run_verify(workdir: WorkDir, config: CamnetConfig) -> dict:
    """Stage 4: local edge checks and cycle consistency (``pipeline.verify``).

    Writes ``OUT/edges.json`` (kept edges; dropped edges with stage and reason) and
    ``OUT/reports/verify.json``.
    """
    t0 = _start()
    cams = load_camera_set(workdir)
    recs = [r for r in workdir.load_json("two_view")["pairs"] if r.get("stage") == "two_view"]
    early = [r for r in workdir.load_json("two_view")["pairs"] if r.get("stage") != "two_view"]
    nan = float("nan")

    def col(name, default=nan):
        return np.array([r.get(name, default) for r in recs], dtype=np.float64)

    cand = CandidateEdges(
        source=np.array([r["a"] for r in recs], np.int64),
        target=np.array([r["b"] for r in recs], np.int64),
        eta_rad=col("eta_rad"),
        eta_sigma_rad=col("eta_sigma_rad"),
        inliers=np.array([r.get("inliers", 0) for r in recs], np.int64),
        inlier_ratio=col("inlier_ratio", 0.0),
        residual_tilt_rad=col("residual_tilt_rad"),
        cheirality_ratio=col("cheirality_ratio", 0.0),
        gravity_sigma_rad=col("gravity_sigma_rad", 0.0),
        failure=tuple("" if r.get("ok") else (r.get("decision") or "failed") for r in recs),
    )
    res = verify_edges(cand, len(cams.cameras), config.verify)
    kept, dropped = [], []
    for r in early:
        dropped.append(
            {
                "source": r["source"],
                "target": r["target"],
                "a": r["a"],
                "b": r["b"],
                "stage": r["stage"],
                "reason": r["decision"],
            }
        )
    for i, r in enumerate(recs):
        if res.kept[i]:
            w = float(res.worst_cycle_error_rad[i])
            kept.append(
                {
                    "source": r["source"],
                    "target": r["target"],
                    "a": r["a"],
                    "b": r["b"],
                    "eta_rad": r["eta_rad"],
                    "eta_sigma_rad": r["eta_sigma_rad"],
                    "inliers": r["inliers"],
                    "inlier_ratio": r["inlier_ratio"],
                    "num_matches": r["num_matches"],
                    "residual_tilt_rad": r["residual_tilt_rad"],
                    "cheirality_ratio": r["cheirality_ratio"],
                    "cycle_checked": bool(res.cycle_checked[i]),
                    "worst_cycle_error_rad": None if np.isnan(w) else w,
                }
            )
        else:
            stage = (
                "two_view"
                if cand.failure[i]
                else ("cycle_consistency" if res.reasons[i].startswith("cycle") else "verify")
            )
            d = {
                "source": r["source"],
                "target": r["target"],
                "a": r["a"],
                "b": r["b"],
                "stage": stage,
                "reason": res.reasons[i],
            }
            if r.get("eta_rad") is not None and np.isfinite(r.get("eta_rad", nan)):
                d["eta_rad"] = r["eta_rad"]
            dropped.append(d)
    workdir.save_json("edges", {"kept": kept, "dropped": dropped, "num_cycles": res.num_cycles})
    by_stage: dict[str, int] = {}
    for d in dropped:
        by_stage[d["stage"]] = by_stage.get(d["stage"], 0) + 1
    report = _finish(
        workdir,
        "verify",
        t0,
        {
            "num_candidates": len(recs),
            "num_kept": len(kept),
            "num_dropped": len(dropped),
            "dropped_by_stage": by_stage,
            "num_cycles": res.num_cycles,
            "cycle_rounds": res.cycle_rounds,
            "num_kept_unchecked_by_cycles": int(sum(not k["cycle_checked"] for k in kept)),
            "decisions": [
                f"{d['source']}-{d['target']} ({d['stage']}): {d['reason']}"
                for d in dropped
                if d["stage"] not in ("matching", "prefilter")
            ],
        },
    )
    logger.info(
        "verify: kept %d of %d edges; dropped %d by the local checks, %d by cycle "
        "consistency (%d short cycles)",
        len(kept),
        len(recs),
        by_stage.get("verify", 0) + by_stage.get("two_view", 0),
        by_stage.get("cycle_consistency", 0),
        res.num_cycles,
    )
    return report


# --- stage 5: the SO(2) estimator ----------------------------------------------------


def measurement_graph_from_edges(camera_set: CameraSet, kept: list[dict]) -> MeasurementGraph:
    """The verified edges as a ``MeasurementGraph`` over all cameras.

    Weights are inverse variances ``1 / eta_sigma^2`` (rad^-2), the paper's weighted
    least squares of step C (eq. 16-18).
    """
    sigma = np.array([k["eta_sigma_rad"] for k in kept], np.float64)
    return MeasurementGraph(
        camera_ids=camera_set.ids,
        source=np.array([k["a"] for k in kept], np.int32),
        target=np.array([k["b"] for k in kept], np.int32),
        eta_rad=np.array([k["eta_rad"] for k in kept], np.float64),
        weight=1.0 / np.maximum(sigma, 1e-9) ** 2,
        anchor=camera_set.anchor_index,
    )


def _network_to_plain(net, graph: MeasurementGraph) -> dict:
    """A ``NetworkEstimate`` as plain data; isolated cameras get component None."""
    ids = graph.camera_ids
    comp = np.asarray(net.component)
    src = np.asarray(graph.source)
    comp_edges = (
        np.bincount(comp[src], minlength=net.num_components)
        if len(src)
        else (np.zeros(net.num_components, int))
    )
    comp_size = np.bincount(comp, minlength=net.num_components)
    cams = []
    for i in range(graph.num_cameras):
        y = float(net.yaw_rad[i])
        sd = None if net.yaw_std_rad is None else float(net.yaw_std_rad[i])
        connected = net.status[i] == "estimated"
        cams.append(
            {
                "yaw_rad": y if connected and np.isfinite(y) else None,
                "yaw_sigma_rad": sd if connected and sd is not None and np.isfinite(sd) else None,
                "component": int(comp[i]) if connected else None,
                "status": str(net.status[i]),
                "reason": "",
            }
        )
    edges = [
        {
            "k": int(net.k[e]),
            "residual_rad": float(net.residual_rad[e]),
            "component": int(comp[src[e]]),
        }
        for e in range(graph.num_edges)
    ]
    components = [
        {
            "id": c,
            "anchor": ids[int(net.component_anchor[c])],
            "num_cameras": int(comp_size[c]),
            "num_edges": int(comp_edges[c]),
            "num_cycles": int(comp_edges[c] - comp_size[c] + 1),
        }
        for c in range(net.num_components)
        if comp_edges[c] > 0
    ]
    timing = {k: float(v) for k, v in net.timing_s.items()}
    return {"cameras": cams, "edges": edges, "components": components, "timing_s": timing}


def _estimate_components(graph: MeasurementGraph, so2_config) -> dict:
    """``estimate_network`` on the graph, as plain data (per camera, per edge, components)."""
    from pipeline.so2 import estimate_network

    n = graph.num_cameras
    if graph.num_edges == 0:
        cams = [
            {
                "yaw_rad": None,
                "yaw_sigma_rad": None,
                "component": None,
                "status": "not_connected",
                "reason": "",
            }
            for _ in range(n)
        ]
        return {"cameras": cams, "edges": [], "components": [], "timing_s": {}}
    net = estimate_network(graph, so2_config)
    return _network_to_plain(net, graph)


def _estimate_with_residual_check(cams: CameraSet, kept: list[dict], config: CamnetConfig):
    """Drop, one at a time, the edge the SO(2) fit contradicts most, and re-estimate.

    The filter step after the solve (STYLE.md sec. 3, after GLOMAP): while some edge has
    ``|residual| > verify.residual_floor_deg`` and ``|residual| / eta_sigma >
    verify.residual_sigma_factor``, the edge with the largest ratio is dropped (with its
    reason) and the network re-estimated. Catches wrong edges whose cycles close within
    the cycle tolerance but which the weighted fit cannot absorb.

    Returns
    -------
    kept : list of dict
        The edges that remain.
    dropped : list of dict
        Dropped edges (``stage = "residual"``) with their reasons.
    notes : list of str
    """
    vcfg = config.verify
    kept = list(kept)
    dropped: list[dict] = []
    notes: list[str] = []
    floor = np.radians(vcfg.residual_floor_deg)
    while kept:
        est = _estimate_components(measurement_graph_from_edges(cams, kept), config.so2)
        r = np.abs([e["residual_rad"] for e in est["edges"]])
        sig = np.array([k["eta_sigma_rad"] for k in kept])
        ratio = np.where(r > floor, r / np.maximum(sig, 1e-12), 0.0)
        e = int(np.argmax(ratio))
        if ratio[e] <= vcfg.residual_sigma_factor:
            break
        if len(dropped) >= vcfg.max_residual_drops:
            notes.append(
                f"residual check stopped after verify.max_residual_drops = "
                f"{vcfg.max_residual_drops} edges; the largest remaining residual is "
                f"{ratio[e]:.1f} eta sigmas"
            )
            break
        k = kept.pop(e)
        reason = (
            f"SO(2) residual {np.degrees(r[e]):.3f} deg = {ratio[e]:.1f} eta sigmas after the "
            f"estimate (> verify.residual_sigma_factor = {vcfg.residual_sigma_factor})"
        )
        dropped.append(
            {
                "source": k["source"],
                "target": k["target"],
                "a": k["a"],
                "b": k["b"],
                "stage": "residual",
                "reason": reason,
                "eta_rad": k["eta_rad"],
            }
        )
        logger.debug("estimate: %s-%s: %s", k["source"], k["target"], reason)
    return kept, dropped, notes


def run_estimate(workdir: WorkDir, config: CamnetConfig) -> dict:
    """Stage 5: the SO(2) estimator on the verified graph, every component.

    Writes ``OUT/estimate.json`` (per camera yaw, sigma, component, status, reason; per
    edge K and residual), ``OUT/measurements.json`` and ``OUT/reports/estimate.json``.
    """
    t0 = _start()
    cams = load_camera_set(workdir)
    feats = workdir.load_json("features")["cameras"]
    edges = workdir.load_json("edges")
    kept, res_dropped, notes = _estimate_with_residual_check(cams, edges["kept"], config)
    graph = measurement_graph_from_edges(cams, kept)
    write_measurements(
        workdir.measurements_path,
        graph,
        comment=f"verified relative yaws of camnet calibrate ({config.two_view.route} route)",
    )
    est = _estimate_components(graph, config.so2)
    est["kept_edges"] = kept
    est["dropped_edges"] = res_dropped
    est["notes"] = notes
    cameras = []
    for i, c in enumerate(cams.cameras):
        e = est["cameras"][i]
        status, reason = e["status"], e.get("reason", "")
        f = feats[i]
        if f["status"] != "ok":
            status, reason = f["status"], f["reason"]
        elif status == "not_connected":
            status = "no_matches"
            reason = f"camera {c.id!r}: no verified edge to any other camera (see dropped_edges)"
        cameras.append({**e, "id": c.id, "status": status, "reason": reason})
    est["cameras"] = cameras
    workdir.save_json("estimate", est)
    n_est = sum(c["status"] == "estimated" for c in cameras)
    report = _finish(
        workdir,
        "estimate",
        t0,
        {
            "method": config.so2.method,
            "num_cameras": len(cameras),
            "num_estimated": n_est,
            "num_edges": graph.num_edges,
            "num_dropped_by_residual": len(res_dropped),
            "num_components": len(est["components"]),
            "timing_s": est.get("timing_s", {}),
            "decisions": [f"{d['source']}-{d['target']}: {d['reason']}" for d in res_dropped]
            + [c["reason"] for c in cameras if c["status"] != "estimated"]
            + notes,
        },
    )
    logger.info(
        "estimate (%s): %d of %d cameras estimated in %d component(s) from %d edges",
        config.so2.method,
        n_est,
        len(cameras),
        len(est["components"]),
        graph.num_edges,
    )
    return report


# --- stage 6: report ----------------------------------------------------------------


def run_report(workdir: WorkDir, config: CamnetConfig) -> dict:
    """Stage 6: ``OUT/result.json``, ``OUT/report.md`` and the plots (``pipeline.report``)."""
    from pipeline.report import write_outputs

    t0 = _start()
    result = write_outputs(workdir, config)
    return _finish(
        workdir,
        "report",
        t0,
        {
            "num_plots": len(result.get("_plots", [])),
            "has_ground_truth": "ground_truth" in result,
            "decisions": [],
        },
    )


_RUNNERS = {
    "features": run_features,
    "matching": run_matching,
    "two_view": run_two_view,
    "verify": run_verify,
    "estimate": run_estimate,
    "report": run_report,
}


def run_calibrate(
    dataset_dir: str | Path,
    out: str | Path,
    config: CamnetConfig,
    *,
    cameras: str | Path | None = None,
    ground_truth: str | Path | None = None,
    force: bool = False,
) -> CalibrationRun:
    """Validate the inputs, then run every stage on the work folder ``out``.

    Parameters
    ----------
    dataset_dir : str or Path
        Folder with ``cameras.yaml`` (unless ``cameras`` is given) and the images.
    out : str or Path
        Output folder. An existing camnet output folder is resumed (nothing stored is
        recomputed); with ``force`` its outputs and store are cleared first. A
        non-empty folder that is not a camnet output folder is refused without ``force``.
    config : CamnetConfig
    cameras : str or Path, optional
        The cameras file (default ``dataset_dir/cameras.yaml``).
    ground_truth : str or Path, optional
        True yaws for the report (default ``dataset_dir/ground_truth.yaml`` if present).
    force : bool
        Recompute everything.

    Raises
    ------
    InputError
        A missing dataset folder, cameras or ground-truth file, or a foreign ``out``.
    DegenerateInputError
        No pair of images could be matched and verified (after writing the outputs,
        so the report says why).
    """
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise InputError(f"dataset folder {dataset_dir} does not exist")
    cameras = Path(cameras) if cameras is not None else dataset_dir / "cameras.yaml"
    if not cameras.is_file():
        raise InputError(f"cameras file {cameras} does not exist (give --cameras FILE)")
    cam_set = load_cameras(cameras)  # validates the file before any work
    if ground_truth is not None:
        ground_truth = Path(ground_truth)
        if not ground_truth.is_file():
            raise InputError(f"ground-truth file {ground_truth} does not exist")
    elif (dataset_dir / "ground_truth.yaml").is_file():
        ground_truth = dataset_dir / "ground_truth.yaml"
    if ground_truth is not None:
        from pipeline.report import load_truth_file

        load_truth_file(ground_truth)  # validate up front
    wd = WorkDir(out)
    if wd.root.exists() and not wd.root.is_dir():
        raise InputError(f"--out {wd.root} exists and is not a folder")
    if wd.root.is_dir() and any(wd.root.iterdir()) and not wd.is_camnet_folder() and not force:
        raise InputError(
            f"--out {wd.root} is not empty and not a camnet output folder; "
            "choose another folder or pass --force"
        )
    if force:
        wd.clear_outputs()
    wd.root.mkdir(parents=True, exist_ok=True)
    wd.save_json(
        "inputs",
        {
            "dataset_dir": str(dataset_dir.resolve()),
            "cameras": str(cameras.resolve()),
            "ground_truth": None if ground_truth is None else str(Path(ground_truth).resolve()),
            "num_cameras": len(cam_set.cameras),
            "camnet_version": __version__,
        },
    )
    wd.save_config(config)
    seconds = {}
    for stage in STAGES:
        ts = time.perf_counter()
        _RUNNERS[stage](wd, config)
        seconds[stage] = time.perf_counter() - ts
    result = wd.load_result()
    if not any(c["status"] == "estimated" for c in result["cameras"]) or not result["edges"]:
        raise DegenerateInputError(
            f"no pair of the {len(cam_set.cameras)} images could be matched and verified, "
            f"so no yaw could be estimated; see {wd.report_md_path} for each pair's reason"
        )
    return CalibrationRun(wd, result, seconds)
