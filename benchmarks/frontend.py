"""``camnet bench frontend``: the image front end over the shipped layouts (issue 5).

For each layout (rendered once with ``camnet render`` into ``OUT/<layout>/dataset``),
each gravity noise level (the cameras' down vectors tilted by an isotropic Gaussian of
that many degrees per axis, seeded, and ``gravity_sigma_deg`` set to it) and each
two-view route, ``camnet calibrate`` runs in a fresh subprocess (so its wall time and
peak memory are its own), and the benchmark records:

- per-pair eta error ``wrap(eta - (theta_s - theta_t))`` in degrees (median, 90th
  percentile, max) over every pair the route accepted (``two_view.json``, before
  verification) and over the edges used (after verification);
- the final yaw error, offset-aligned RMS and max in degrees, and the cameras estimated;
- the time per image of the features, per pair of matching and of two-view geometry
  (from the stage reports), the CPU time of the features, matching and two-view stages
  and of all stages (``cpu_s``; on a shared machine the wall times mostly measure the
  load), the whole run's wall time and peak resident memory;
- as the reference, when ``pycolmap`` imports (bench extra): its calibrated two-view
  geometry (``estimate_calibrated_two_view_geometry``, 1.5 px, one thread) on the same
  undistorted matches of every pair that reached geometry, eta by the same gravity
  alignment, over its pairs with at least 30 inliers (once per noise level, with the
  first route's case).

The features and matches of a layout are computed once: every later case starts from a
copy of the first case's store (``camnet.sqlite``), so its features and matching times
are those of the first case, and the run's wall time is mostly geometry and the rest.

``--matcher-study CASE`` instead times the SIFT matchers on the features and matches
stored in a calibration folder (e.g. ``out/bench-frontend/grid_5x5/upright_g0``): the
exact ``blas`` and ``opencv`` matchers, OpenCV FLANN kd-trees (the index built once per
image, both directions queried) and pre-emptive top-k matching (Wu 2013), and writes
``matcher_study.csv`` (the figures quoted in ``pipeline/frontend/matching.py``).

Writes ``frontend.csv``, ``frontend_summary.txt`` and ``meta.json`` into ``--out``
(default a fresh ``./bench-out/frontend-<UTC time>/``); the rendered datasets and the calibration
folders go to ``--work`` (default ``out/bench-frontend``, not committed).
``python -m benchmarks.frontend`` works too.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["DEFAULT_LAYOUTS", "add_arguments", "run", "run_one_case"]

logger = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_LAYOUTS = ("grid_3x3", "grid_5x5", "ring_12", "corridor_10", "plaza_random_20")
DEFAULT_GRAVITY_NOISE_DEG = (0.0, 0.1, 0.2, 0.5)
ROUTES = ("upright", "five-point", "eight-point")
STAGE_NAMES = ("features", "matching", "two_view", "verify", "estimate", "report")

COLUMNS = [
    "layout",
    "route",
    "gravity_noise_deg",
    "status",
    "cameras",
    "estimated",
    "yaw_rms_aligned_deg",
    "yaw_max_aligned_deg",
    "yaw_rms_anchored_deg",
    "pairs_ok",
    "pair_eta_median_deg",
    "pair_eta_p90_deg",
    "pair_eta_max_deg",
    "edges_used",
    "edge_eta_median_deg",
    "edge_eta_p90_deg",
    "edge_eta_max_deg",
    "features_s_per_image",
    "matching_s_per_pair",
    "geometry_s_per_pair",
    "features_cpu_s",
    "matching_cpu_s",
    "two_view_cpu_s",
    "cpu_s",
    "wall_s",
    "peak_rss_mb",
    "pycolmap_pairs",
    "pycolmap_eta_median_deg",
    "pycolmap_eta_p90_deg",
    "pycolmap_eta_max_deg",
    "pycolmap_cpu_s_per_pair",
]


def _float_list(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers a,b,..., got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench frontend`` (beside the common ``--out --seed --trials``)."""
    parser.add_argument(
        "--layouts",
        default=",".join(DEFAULT_LAYOUTS),
        help="comma-separated layouts of configs/ (default: " + ",".join(DEFAULT_LAYOUTS) + ")",
    )
    parser.add_argument(
        "--gravity-noise-deg",
        type=_float_list,
        default=DEFAULT_GRAVITY_NOISE_DEG,
        metavar="a,b,...",
        help="gravity noise levels, deg per axis (default 0,0.1,0.2,0.5)",
    )
    parser.add_argument(
        "--routes",
        default=",".join(ROUTES),
        help="comma-separated two-view routes (default: all three)",
    )
    parser.add_argument(
        "--work",
        default=str(REPO / "out" / "bench-frontend"),
        metavar="DIR",
        help="rendered datasets and calibration folders (default out/bench-frontend)",
    )
    parser.add_argument(
        "--budget-s",
        type=float,
        default=900.0,
        help="wall-time budget of one calibration (default 900 s)",
    )
    parser.add_argument(
        "--collect",
        action="store_true",
        help="only gather the rows of the calibration folders already in --work "
        "(after an interrupted run)",
    )
    parser.add_argument(
        "--no-references",
        action="store_true",
        help="skip pycolmap's two-view geometry on the same pairs",
    )
    parser.add_argument(
        "--matcher-study",
        default=None,
        metavar="CASE",
        help="time the SIFT matchers (blas, opencv, FLANN, pre-emptive top-k) on the "
        "features and matches stored in calibration folder CASE, instead of calibrating",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override passed to every calibration (repeatable)",
    )


def _noisy_cameras(dataset: Path, out: Path, noise_deg: float, seed: int) -> Path:
    """Write ``out/cameras.yaml``: the dataset's cameras with their gravity tilted."""
    from pipeline.io.cameras import load_cameras, make_camera, write_cameras
    from pipeline.scene.cameras import CameraSet
    from synth.dataset import perturb_down

    cams = load_cameras(dataset / "cameras.yaml")
    rng = np.random.default_rng([seed, int(round(noise_deg * 1000))])
    sigma = math.radians(noise_deg)
    new = []
    for c in cams.cameras:
        down = perturb_down(c.down_cam, sigma, rng)
        new.append(
            make_camera(
                c.id,
                c.image,
                c.intrinsics,
                down_cam=down / np.linalg.norm(down),
                distortion=c.distortion,
                gravity_sigma_rad=sigma,
                height_m=c.height_m,
            )
        )
    out.mkdir(parents=True, exist_ok=True)
    path = out / "cameras.yaml"
    write_cameras(path, CameraSet(cameras=tuple(new), anchor=cams.anchor, source=path))
    return path


def _eta_errors_deg(pairs, truth: dict) -> np.ndarray:
    out = []
    for p in pairs:
        true = truth[p["source"]] - truth[p["target"]]
        d = (p["eta_rad"] - true + math.pi) % (2 * math.pi) - math.pi
        out.append(abs(math.degrees(d)))
    return np.array(out)


def _stats(x: np.ndarray) -> tuple:
    if len(x) == 0:
        return (None, None, None)
    return (float(np.median(x)), float(np.percentile(x, 90)), float(np.max(x)))


def _pycolmap_reference(wd, cams_path: str, truth: dict) -> dict:
    """pycolmap's calibrated two-view geometry on the pairs that reached geometry.

    Same undistorted matches, same (possibly noisy) gravity for the alignment, eta by
    CONVENTIONS.md; returns the eta-error statistics and CPU time per pair, or a
    ``pycolmap_status`` saying why not.
    """
    try:
        import pycolmap
    except Exception as exc:  # optional reference
        return {"pycolmap_status": f"unavailable ({type(exc).__name__})"}
    from pipeline.frontend.features import undistort_points
    from pipeline.frontend.store import Store
    from pipeline.geometry.gravity import align_relative_rotation
    from pipeline.geometry.yaw import yaw_from_upright
    from pipeline.io.cameras import load_cameras

    cams = load_cameras(cams_path)
    feats = wd.load_json("features")["cameras"]
    pairs = {(p["a"], p["b"]): p for p in wd.load_json("pairs")["pairs"]}
    tried = [r for r in wd.load_json("two_view")["pairs"] if r.get("stage") == "two_view"]

    def cam(c):
        k = c.intrinsics
        return pycolmap.Camera(
            model="PINHOLE", width=k.width, height=k.height, params=[k.fx, k.fy, k.cx, k.cy]
        )

    opts = pycolmap.TwoViewGeometryOptions()
    opts.compute_relative_pose = True
    opts.ransac.max_error = 1.5
    opts.ransac.random_seed = 0
    opts.ransac.num_threads = 1
    errs, ours, cpu = [], [], 0.0
    with Store(wd.store_path) as store:
        for r in tried:
            a, b = r["a"], r["b"]
            m = store.get_matches(pairs[(a, b)]["matches_key"])
            fa = store.get_features(feats[a]["features_key"])
            fb = store.get_features(feats[b]["features_key"])
            ca, cb = cams.cameras[a], cams.cameras[b]
            pa = undistort_points(fa.keypoints_px, ca.K, ca.distortion)[m[:, 0]]
            pb = undistort_points(fb.keypoints_px, cb.K, cb.distortion)[m[:, 1]]
            idx = np.column_stack([np.arange(len(m)), np.arange(len(m))]).astype(np.uint32)
            t0 = time.process_time()
            geo = pycolmap.estimate_calibrated_two_view_geometry(
                cam(ca), pa, cam(cb), pb, idx, opts
            )
            cpu += time.process_time() - t0
            if geo.inlier_matches is None or len(geo.inlier_matches) < 30:
                continue
            R = np.asarray(geo.cam2_from_cam1.rotation.matrix())
            eta = yaw_from_upright(align_relative_rotation(R, ca.G, cb.G))[0]
            errs.append(
                _eta_errors_deg(
                    [{"source": r["source"], "target": r["target"], "eta_rad": eta}], truth
                )[0]
            )
            if r.get("ok"):
                ours.append(_eta_errors_deg([r], truth)[0])
    st = _stats(np.array(errs))
    return {
        "pycolmap_status": "ok",
        "pycolmap_pairs": len(errs),
        "pycolmap_eta_median_deg": st[0],
        "pycolmap_eta_p90_deg": st[1],
        "pycolmap_eta_max_deg": st[2],
        "pycolmap_cpu_s_per_pair": cpu / max(len(tried), 1),
    }


def run_one_case(
    *,
    dataset: str,
    cameras: str,
    out: str,
    route: str,
    overrides: list,
    store_from: str | None = None,
    reference: bool = False,
) -> dict:
    """One calibration (called in a subprocess by :func:`run`); returns its figures."""
    from pipeline.config import load_config
    from pipeline.errors import CamnetError
    from pipeline.stages.run import run_calibrate
    from pipeline.stages.workdir import WorkDir

    logging.basicConfig(level=logging.WARNING)
    out_p = Path(out)
    if out_p.exists():
        shutil.rmtree(out_p)
    out_p.mkdir(parents=True)
    if store_from:
        shutil.copy2(store_from, WorkDir(out_p).store_path)
        # Mark the folder as a camnet folder so the copied store is kept.
        WorkDir(out_p).save_json("inputs", {})
    config = load_config(None, [*overrides, f"two_view.route={route}", "report.plots=false"])
    t0 = time.perf_counter()
    status = "ok"
    try:
        run_calibrate(
            dataset,
            out_p,
            config,
            cameras=cameras,
            ground_truth=Path(dataset) / "ground_truth.yaml",
        )
    except CamnetError as exc:  # e.g. nothing matched: still report what was written
        status = f"error: {exc}"
    wall = time.perf_counter() - t0
    figures = case_figures(out_p, dataset, cameras, reference=reference)
    figures.update(status=status, calibrate_s=wall)
    (out_p / "bench_case.json").write_text(json.dumps(figures, indent=1))
    return figures


def case_figures(out: str | Path, dataset: str, cameras: str, *, reference: bool) -> dict:
    """The benchmark's figures of one calibration folder (see the module docstring)."""
    from pipeline.io.ground_truth import load_ground_truth
    from pipeline.stages.workdir import WorkDir

    wd = WorkDir(out)
    truth = load_ground_truth(Path(dataset) / "ground_truth.yaml").yaw_rad_by_id
    res = json.loads(wd.result_path.read_text()) if wd.result_exists() else None
    tv = wd.load_json("two_view")["pairs"] if wd.json_exists("two_view") else []
    pairs_ok = [p for p in tv if p.get("ok")]
    pe = _stats(_eta_errors_deg(pairs_ok, truth))
    ee = _stats(_eta_errors_deg(res["edges"], truth) if res else np.array([]))
    m = res["metrics"] if res else {}

    def rep(stage, key):
        return wd.load_stage_report(stage).get(key) if wd.stage_report_exists(stage) else None

    ref = _pycolmap_reference(wd, cameras, truth) if reference and tv else {}
    return {
        **ref,
        "status": "ok" if res else "no result",
        "cameras": len(res["cameras"]) if res else None,
        "estimated": sum(c["status"] == "estimated" for c in res["cameras"]) if res else 0,
        "yaw_rms_aligned_deg": m.get("yaw_rms_aligned_deg"),
        "yaw_max_aligned_deg": m.get("yaw_max_aligned_deg"),
        "yaw_rms_anchored_deg": m.get("yaw_rms_anchored_deg"),
        "pairs_ok": len(pairs_ok),
        "pair_eta_median_deg": pe[0],
        "pair_eta_p90_deg": pe[1],
        "pair_eta_max_deg": pe[2],
        "edges_used": len(res["edges"]) if res else 0,
        "edge_eta_median_deg": ee[0],
        "edge_eta_p90_deg": ee[1],
        "edge_eta_max_deg": ee[2],
        "features_s_per_image": rep("features", "seconds_per_image"),
        "matching_s_per_pair": rep("matching", "seconds_per_pair"),
        "geometry_s_per_pair": rep("two_view", "seconds_per_pair"),
        "features_cpu_s": rep("features", "cpu_s"),
        "matching_cpu_s": rep("matching", "cpu_s"),
        "two_view_cpu_s": rep("two_view", "cpu_s"),
        "cpu_s": sum(
            wd.load_stage_report(st)["cpu_s"] for st in STAGE_NAMES if wd.stage_report_exists(st)
        ),
        "calibrate_s": sum(
            wd.load_stage_report(st)["wall_s"] for st in STAGE_NAMES if wd.stage_report_exists(st)
        ),
    }


def collect(work: Path, layouts, routes, noises, *, references: bool) -> list[dict]:
    """Rows from the calibration folders already in ``work`` (no calibration is run).

    For folders written by an interrupted benchmark: ``wall_s`` is then the sum of the
    stage wall times and the peak memory is unknown.
    """
    rows = []
    for name in layouts:
        dataset = work / name / "dataset"
        for noise in noises:
            for route in routes:
                case = work / name / f"{route}_g{noise:g}"
                if not (case / "result.json").is_file():
                    continue
                cams = work / name / f"cameras_g{noise:g}" / "cameras.yaml"
                saved = case / "bench_case.json"
                if saved.is_file():
                    fig = json.loads(saved.read_text())
                else:
                    fig = case_figures(
                        case, str(dataset), str(cams), reference=references and route == routes[0]
                    )
                rows.append(
                    {
                        "layout": name,
                        "route": route,
                        "gravity_noise_deg": noise,
                        "wall_s": fig.get("calibrate_s"),
                        "peak_rss_mb": None,
                        **fig,
                    }
                )
    return rows


STUDY_COLUMNS = [
    "method",
    "setting",
    "pairs",
    "cpu_ms_per_pair",
    "index_cpu_ms_per_image",
    "matches",
    "shared_with_exact",
    "verified_min",
    "verified_max",
    "dropped_min",
    "dropped_max",
    "dropped_skipped_at_verified_min",
]


def matcher_study(case: str | Path, *, timing_pairs: int = 12) -> list[dict]:
    """Rows of ``matcher_study.csv`` for one calibration folder (see the module docstring).

    Timing: CPU time (``time.process_time``) per pair with one BLAS and one OpenCV
    thread, over the ``timing_pairs`` pairs with most matches; ``shared_with_exact`` is
    the fraction of the exact matches a method also returns. Pre-emptive rows: matches
    among the top-k features of both images (by detector response, the stored order, or
    by keypoint scale, re-detected), over the pairs that verified and over those the
    prefilter dropped, and how many dropped pairs a threshold at the verified minimum
    would skip.
    """
    import cv2
    from threadpoolctl import threadpool_limits

    from pipeline.config import MatchingConfig, load_config
    from pipeline.frontend.features import load_image, make_detector
    from pipeline.frontend.matching import match_descriptors
    from pipeline.frontend.store import Store
    from pipeline.stages.workdir import WorkDir

    wd = WorkDir(case)
    config = load_config(wd.root / "config.yaml", [])
    ratio = config.matching.ratio
    entries = wd.load_json("features")["cameras"]
    pairs = wd.load_json("pairs")["pairs"]
    tv = {(r["a"], r["b"]): r for r in wd.load_json("two_view")["pairs"]}
    kept = {(k["a"], k["b"]) for k in wd.load_json("edges")["kept"]}
    with Store(wd.store_path) as store:
        feats = [store.get_features(e["features_key"]) for e in entries]
        exact = {(p["a"], p["b"]): store.get_matches(p["matches_key"]) for p in pairs}
    timed = sorted(pairs, key=lambda p: -p["num_matches"])[:timing_pairs]
    rows = []
    old_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            for matcher in ("blas", "opencv"):
                cfg = MatchingConfig(ratio=ratio, matcher=matcher)
                match_descriptors(feats[0].descriptors[:8], feats[1].descriptors[:8], "sift", cfg)
                cpu, shared, n = 0.0, 0, 0
                for p in timed:
                    da, db = feats[p["a"]].descriptors, feats[p["b"]].descriptors
                    t0 = time.process_time()
                    m = match_descriptors(da, db, "sift", cfg)
                    cpu += time.process_time() - t0
                    ref = set(map(tuple, exact[(p["a"], p["b"])].tolist()))
                    shared += len(ref & set(map(tuple, m.tolist())))
                    n += len(ref)
                rows.append(
                    {
                        "method": matcher,
                        "setting": "exact",
                        "pairs": len(timed),
                        "cpu_ms_per_pair": 1e3 * cpu / len(timed),
                        "matches": n,
                        "shared_with_exact": shared / max(n, 1),
                    }
                )
            for trees, checks in ((1, 32), (4, 32), (4, 64), (4, 128)):
                t0 = time.process_time()
                index = {}
                for i in sorted({p[k] for p in timed for k in ("a", "b")}):
                    index[i] = cv2.flann_Index(
                        feats[i].descriptors, {"algorithm": 1, "trees": trees}
                    )
                build = (time.process_time() - t0) / len(index)
                cpu, shared, n = 0.0, 0, 0
                for p in timed:
                    a, b = p["a"], p["b"]
                    t0 = time.process_time()
                    j, d = index[b].knnSearch(feats[a].descriptors, 2, params={"checks": checks})
                    back, _ = index[a].knnSearch(feats[b].descriptors, 1, params={"checks": checks})
                    ok = np.sqrt(d[:, 0]) < ratio * np.sqrt(d[:, 1])
                    i = np.flatnonzero(ok)
                    i = i[back[j[i, 0], 0] == i]
                    cpu += time.process_time() - t0
                    ref = set(map(tuple, exact[(a, b)].tolist()))
                    shared += len(ref & set(zip(i.tolist(), j[i, 0].tolist(), strict=True)))
                    n += len(ref)
                rows.append(
                    {
                        "method": "flann-kdtree",
                        "setting": f"trees={trees} checks={checks}",
                        "pairs": len(timed),
                        "cpu_ms_per_pair": 1e3 * cpu / len(timed),
                        "index_cpu_ms_per_image": 1e3 * build,
                        "matches": n,
                        "shared_with_exact": shared / max(n, 1),
                    }
                )
            # Pre-emptive matching: keypoint scales are not stored, so re-detect them
            # (same detector and order as pipeline.frontend.features.detect_features).
            fcfg = config.features
            sizes = []
            for e, f in zip(entries, feats, strict=True):
                kps = make_detector(fcfg).detect(load_image(e["image"]).gray, None)
                resp = np.array([k.response for k in kps])
                order = np.argsort(-resp, kind="stable")[: f.num_keypoints]
                sizes.append(np.array([kps[i].size for i in order]))
            verified = [k for k in exact if k in kept]
            dropped = [k for k in exact if tv.get(k, {}).get("stage") == "prefilter"]
            for k_top in (200, 500, 1000):
                for r in (0.7, 0.8):
                    for by in ("response", "scale"):
                        cfg = MatchingConfig(ratio=r)
                        counts = {}
                        for a, b in exact:
                            if by == "scale":
                                ia = np.argsort(-sizes[a], kind="stable")[:k_top]
                                ib = np.argsort(-sizes[b], kind="stable")[:k_top]
                            else:
                                ia = np.arange(min(k_top, feats[a].num_keypoints))
                                ib = np.arange(min(k_top, feats[b].num_keypoints))
                            counts[(a, b)] = len(
                                match_descriptors(
                                    feats[a].descriptors[ia], feats[b].descriptors[ib], "sift", cfg
                                )
                            )
                        v = np.array([counts[k] for k in verified])
                        d = np.array([counts[k] for k in dropped])
                        rows.append(
                            {
                                "method": "pre-emptive",
                                "setting": f"top {k_top} by {by}, ratio {r}",
                                "pairs": len(counts),
                                "verified_min": int(v.min()) if len(v) else None,
                                "verified_max": int(v.max()) if len(v) else None,
                                "dropped_min": int(d.min()) if len(d) else None,
                                "dropped_max": int(d.max()) if len(d) else None,
                                "dropped_skipped_at_verified_min": int((d < v.min()).sum())
                                if len(v) and len(d)
                                else None,
                            }
                        )
    finally:
        cv2.setNumThreads(old_threads)
    return rows


def run(args: argparse.Namespace) -> int:
    """Run ``camnet bench frontend``; prints the summary table."""
    from benchmarks import _common
    from pipeline.cli.render import run_render
    from pipeline.errors import ConfigError

    out = Path(args.out) if getattr(args, "out", None) else _common.default_out_dir("frontend")
    seed = int(getattr(args, "seed", 0) or 0)
    layouts = [s.strip() for s in args.layouts.split(",") if s.strip()]
    routes = [s.strip() for s in args.routes.split(",") if s.strip()]
    for r in routes:
        if r not in ROUTES:
            raise ConfigError(f"--routes: {r!r} is not one of {', '.join(ROUTES)}")
    for name in layouts:
        if not (REPO / "configs" / f"{name}.yaml").is_file():
            raise ConfigError(f"--layouts: no configs/{name}.yaml")
    work = Path(args.work)
    if args.matcher_study:
        rows = matcher_study(args.matcher_study)
        _common.write_csv(out / "matcher_study.csv", rows, STUDY_COLUMNS)
        table = _common.format_table(rows, STUDY_COLUMNS)
        (out / "matcher_study.txt").write_text(table + "\n")
        print(table)
        return 0
    if args.collect:
        rows = collect(
            work, layouts, routes, args.gravity_noise_deg, references=not args.no_references
        )
        extra = {"collected_from": str(work)}
        _write_outputs(out, rows, layouts, routes, args.gravity_noise_deg, seed, {}, extra)
        return 0
    rows = []
    t_all = time.perf_counter()
    timings = {}
    for name in layouts:
        dataset = work / name / "dataset"
        if not (dataset / "cameras.yaml").is_file():
            t0 = time.perf_counter()
            run_render(REPO / "configs" / f"{name}.yaml", dataset, force=True, progress=False)
            timings[f"render.{name}"] = time.perf_counter() - t0
        base_store = None
        for noise in args.gravity_noise_deg:
            cams = _noisy_cameras(dataset, work / name / f"cameras_g{noise:g}", noise, seed)
            for route in routes:
                case_out = work / name / f"{route}_g{noise:g}"
                res = _common.run_case(
                    "benchmarks.frontend:run_one_case",
                    {
                        "dataset": str(dataset),
                        "cameras": str(cams),
                        "out": str(case_out),
                        "route": route,
                        "overrides": list(args.overrides),
                        "store_from": base_store,
                        "reference": not args.no_references and route == routes[0],
                    },
                    budget_s=args.budget_s,
                )
                row = {
                    "layout": name,
                    "route": route,
                    "gravity_noise_deg": noise,
                    "wall_s": res.wall_s,
                    "peak_rss_mb": None if res.maxrss_bytes is None else res.maxrss_bytes / 2**20,
                }
                if res.status == "ok":
                    row.update(res.value)
                    if base_store is None:
                        base_store = str(case_out / "camnet.sqlite")
                else:
                    row["status"] = f"{res.status}: {res.error}"
                rows.append(row)
                # Written after every case, so an interrupted benchmark keeps its rows.
                _common.write_csv(out / "frontend.csv", rows, COLUMNS)
                print(
                    _common.format_table(
                        [row], COLUMNS[:8] + ["edge_eta_median_deg", "wall_s"]
                    ).splitlines()[-1],
                    flush=True,
                )
    timings["total"] = time.perf_counter() - t_all
    extra = {"overrides": list(args.overrides)}
    _write_outputs(out, rows, layouts, routes, args.gravity_noise_deg, seed, timings, extra)
    print(f"wrote {out / 'frontend.csv'}")
    return 0


def _write_outputs(out, rows, layouts, routes, noise_deg, seed, timings, extra) -> None:
    """``frontend.csv``, ``frontend_summary.txt`` and ``meta.json``; prints the table."""
    from benchmarks import _common

    _common.write_csv(out / "frontend.csv", rows, COLUMNS)
    table = _common.format_table(rows, COLUMNS)
    (out / "frontend_summary.txt").write_text(table + "\n")
    _common.write_meta(
        out,
        command=sys.argv,
        seeds={"gravity_noise": seed},
        timings_s=timings,
        extra={
            **extra,
            "layouts": layouts,
            "routes": routes,
            "gravity_noise_deg": list(noise_deg),
        },
    )
    print(table)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.frontend", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trials", type=int, default=None, help="unused (one run per case)")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
