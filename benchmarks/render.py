"""``camnet bench render``: renderer frames per second, first-frame cost and peak memory.

For each shipped layout (``configs/*.yaml``) and image size (default 640 x 480 and
1280 x 960; the field of view is kept, so fx scales with the width), one fresh
subprocess (``benchmarks._common.run_case``, which also measures its peak resident
memory) builds the scene, creates one renderer (reused for every camera), renders
the first frame (shader compilation and texture upload: a one-off cost), then renders
the cameras in turn until at least ``--frames`` frames are timed. Frames per second
count ``Renderer.render`` calls (colour and depth read back), not the PNG writing.
With ``--dataset``, the case also times a whole ``render_dataset`` (scene, renders,
overlap, PNG files); with ``--check-matches`` (640 x 480 only), SIFT features per view
and whether verified matches between true neighbours (within 45 deg of heading)
connect the whole network.

Outputs in ``--out`` (default a fresh ``./bench-out/render-<UTC time>/``): ``render.csv`` and
``meta.json``. Also runnable as ``python -m benchmarks.render``.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["DEFAULT_SIZES", "add_arguments", "render_case", "run", "run_render_bench"]

logger = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SIZES = ((640, 480), (1280, 960))
COLUMNS = [
    "layout",
    "width",
    "height",
    "cameras",
    "status",
    "scene_build_s",
    "renderer_setup_s",
    "first_frame_s",
    "frames_timed",
    "frames_per_s",
    "ms_per_frame",
    "cpu_ms_per_frame",
    "dataset_s",
    "peak_rss_mb",
    "case_wall_s",
    "load_avg_1min",
    "min_features",
    "median_features",
    "verified_pairs",
    "connected",
]


def _verified_matches(feat_a, feat_b, ratio=0.8, threshold_px=1.0) -> int:
    import cv2
    import numpy as np

    (kp_a, des_a), (kp_b, des_b) = feat_a, feat_b
    if des_a is None or des_b is None or len(kp_a) < 8 or len(kp_b) < 8:
        return 0
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    pairs = matcher.knnMatch(des_a, des_b, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < 8:
        return len(good)
    pa = np.float64([kp_a[m.queryIdx].pt for m in good])
    pb = np.float64([kp_b[m.trainIdx].pt for m in good])
    F, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, threshold_px, 0.999)
    return 0 if F is None or mask is None else int(mask.sum())


def _check_matches(result, min_inliers=30) -> dict:
    """SIFT per view; verified matches over true neighbouring pairs; connectivity."""
    import cv2
    import networkx as nx
    import numpy as np

    from pipeline.geometry.angles import wrap

    sift = cv2.SIFT_create(nfeatures=4000)
    feats = []
    for cam in result.cameras:
        grey = cv2.imread(str(cam.image), cv2.IMREAD_GRAYSCALE)
        feats.append(sift.detectAndCompute(grey, None))
    counts = [len(k) for k, _ in feats]
    index = {c: i for i, c in enumerate(result.cameras.ids)}
    yaw = [c.yaw_rad for c in result.ground_truth.cameras]
    g = nx.Graph()
    g.add_nodes_from(range(len(feats)))
    partners: dict[int, list] = {i: [] for i in range(len(feats))}
    for p in result.ground_truth.pairs:
        i, j = index[p.source], index[p.target]
        if p.overlap >= 0.1 and abs(wrap(yaw[i] - yaw[j])) <= math.radians(45.0):
            partners[i].append((p.overlap, j))
            partners[j].append((p.overlap, i))
    tried = set()
    for i, cand in partners.items():
        for _, j in sorted(cand, reverse=True)[:4]:
            key = (min(i, j), max(i, j))
            if key not in tried:
                tried.add(key)
                if _verified_matches(feats[key[0]], feats[key[1]]) >= min_inliers:
                    g.add_edge(*key)
    return {
        "min_features": int(min(counts)),
        "median_features": float(np.median(counts)),
        "verified_pairs": g.number_of_edges(),
        "connected": bool(nx.is_connected(g)),
    }


def render_case(
    *,
    layout: str,
    width: int,
    height: int,
    frames: int = 30,
    seed: int = 0,
    dataset: bool = False,
    check_matches: bool = False,
) -> dict:
    """One benchmark case (runs in a subprocess via ``run_case``); JSON-able dict out."""
    import numpy as np

    import synth  # noqa: F401  (GL platform first)
    from synth.dataset import render_dataset
    from synth.layout import load_layout
    from synth.render import Renderer
    from synth.scene import build_scene

    path = Path(layout)
    if not path.exists():
        path = ROOT / "configs" / f"{layout}.yaml"
    lay = load_layout(path, [f"image.width={width}", f"image.height={height}"], seed=seed)
    t0 = time.perf_counter()
    scene = build_scene(np.array([c.position_m for c in lay.cameras]), lay.scene, lay.seed)
    scene_s = time.perf_counter() - t0
    k0 = lay.cameras[0].intrinsics
    with Renderer(scene, lay.render, k0.width, k0.height) as r:
        r.render(lay.cameras[0])
        cpu0 = time.process_time()
        i = 1
        while r.stats.frames < frames + 1:
            r.render(lay.cameras[i % len(lay.cameras)])
            i += 1
        cpu_s = time.process_time() - cpu0
        stats = r.stats
    out = {
        "layout": lay.name,
        "width": width,
        "height": height,
        "cameras": len(lay.cameras),
        "scene_build_s": scene_s,
        "renderer_setup_s": stats.setup_s,
        "first_frame_s": stats.first_frame_s,
        "frames_timed": stats.frames - 1,
        "frames_per_s": stats.fps,
        "ms_per_frame": 1000.0 / stats.fps,
        # CPU time of all threads (Mesa's llvmpipe renders on every core): robust to a
        # loaded machine; an idle machine with c cores needs about cpu_ms / c per frame.
        "cpu_ms_per_frame": 1000.0 * cpu_s / frames,
    }
    if dataset or check_matches:
        with tempfile.TemporaryDirectory(prefix="camnet-render-bench-") as tmp:
            t1 = time.perf_counter()
            res = render_dataset(lay, Path(tmp) / "ds", progress=False)
            out["dataset_s"] = time.perf_counter() - t1
            if check_matches:
                out.update(_check_matches(res))
    return out


def _parse_sizes(text: str) -> tuple[tuple[int, int], ...]:
    from pipeline.errors import ConfigError

    sizes = []
    for item in text.split(","):
        try:
            w, h = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise ConfigError(f"--sizes {text!r}: expected WxH[,WxH...], e.g. 640x480") from None
        sizes.append((w, h))
    return tuple(sizes)


def shipped_layouts() -> list[str]:
    """Names of the layouts in ``configs/``."""
    return sorted(p.stem for p in (ROOT / "configs").glob("*.yaml"))


def run_render_bench(
    *,
    out_dir,
    layouts=None,
    sizes=DEFAULT_SIZES,
    frames=30,
    seed=0,
    dataset=False,
    check_matches=False,
    budget_s=900.0,
) -> list[dict]:
    """Run every (layout, size) case; write ``render.csv`` and ``meta.json``; rows out."""
    from benchmarks import _common

    layouts = list(layouts or shipped_layouts())
    rows = []
    t0 = time.perf_counter()
    for name in layouts:
        for w, h in sizes:
            check = check_matches and (w, h) == (640, 480)
            res = _common.run_case(
                "benchmarks.render:render_case",
                {
                    "layout": name,
                    "width": w,
                    "height": h,
                    "frames": frames,
                    "seed": seed,
                    "dataset": dataset,
                    "check_matches": check,
                },
                budget_s=budget_s,
            )
            row = {
                "layout": name,
                "width": w,
                "height": h,
                "status": res.status,
                "case_wall_s": res.wall_s,
                "load_avg_1min": os.getloadavg()[0],
            }
            if res.value:
                row.update(res.value)
            if res.maxrss_bytes:
                row["peak_rss_mb"] = res.maxrss_bytes / 2**20
            if res.error:
                logger.warning("%s %dx%d: %s", name, w, h, res.error)
            rows.append(row)
            logger.info("%s %dx%d: %s", name, w, h, row.get("frames_per_s"))
    if out_dir is not None:
        out = Path(out_dir)
        _common.write_csv(out / "render.csv", rows, COLUMNS)
        _common.write_meta(
            out,
            command=sys.argv,
            seeds={"layout_seed": seed},
            timings_s={"total": time.perf_counter() - t0},
            extra={
                "frames_per_case": frames,
                "sizes": [list(s) for s in sizes],
                "note": "frames/s after the first frame; peak RSS of the case subprocess",
            },
        )
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench render`` (the common ``--out --seed --trials`` first)."""
    parser.add_argument(
        "--layouts",
        default=None,
        help="comma-separated layout names or paths (default: all configs/)",
    )
    parser.add_argument("--sizes", default="640x480,1280x960", help="WxH[,WxH...]")
    parser.add_argument(
        "--frames", type=int, default=30, help="frames timed after the first one (default 30)"
    )
    parser.add_argument(
        "--dataset",
        action="store_true",
        help="also time a whole render_dataset (PNG files, overlaps)",
    )
    parser.add_argument(
        "--check-matches",
        action="store_true",
        help="at 640x480: SIFT features and verified-match connectivity",
    )


def run(args: argparse.Namespace) -> int:
    """Run ``camnet bench render`` from parsed arguments; prints the table."""
    from benchmarks import _common

    out = Path(args.out) if args.out else _common.default_out_dir("render")
    layouts = [s.strip() for s in args.layouts.split(",")] if args.layouts else None
    rows = run_render_bench(
        out_dir=out,
        layouts=layouts,
        sizes=_parse_sizes(args.sizes),
        frames=args.frames,
        seed=args.seed,
        dataset=args.dataset,
        check_matches=args.check_matches,
    )
    cols = [
        "layout",
        "width",
        "height",
        "cameras",
        "status",
        "frames_per_s",
        "cpu_ms_per_frame",
        "first_frame_s",
        "scene_build_s",
        "peak_rss_mb",
        "load_avg_1min",
    ]
    if args.dataset or args.check_matches:
        cols.append("dataset_s")
    if args.check_matches:
        cols += ["min_features", "verified_pairs", "connected"]
    print(_common.format_table(rows, cols, floatfmt=".3g"))
    print(f"wrote {out / 'render.csv'}")
    return 0 if all(r["status"] == "ok" for r in rows) else 1


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.render", description=__doc__)
    parser.add_argument("--out", default=None, metavar="DIR")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trials", type=int, default=None, help="unused (one run per case)")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from pipeline.errors import CamnetError

    try:
        return run(args)
    except CamnetError as exc:
        print(f"benchmarks.render: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(_main())
