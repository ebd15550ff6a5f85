"""``camnet bench dask``: the front end on local threads against a two-worker Dask cluster.

Renders ``--layout`` (default ``configs/grid_10x10.yaml``: 100 cameras, 320 x 240 px;
``--dataset`` reuses a rendered one), then calibrates it twice in this process: with the
local executor (``features.workers`` / ``matching.workers`` threads, two-view inline) and
with a ``LocalCluster`` of ``--workers`` single-threaded worker processes
(``pipeline.frontend.executor.DaskExecutor``). It reports, per stage and executor, the
wall time, the tasks and their summed compute time (each task times itself; the sums
are the store's ``seconds`` columns) and the overhead per task,
``(wall x slots - compute) / tasks``: the time a slot spent on anything but computing
(driver work, serialisation, scheduling, idling). It also times empty tasks through each
executor (the round trip of one task), counts the features each Dask worker fetched in
the matching stage (each camera's at most once per worker), checks the yaws agree to
1e-9 rad, and turns the measured per-task costs into a paper estimate of the wall time
for 10,000 cameras on 10 and 100 workers (pairs from retrieval, top-k per image).

Outputs (``--out``, default a fresh ``./bench-out/dask-<UTC time>/``): ``stages.csv``,
``estimate.csv``, ``meta.json``.
"""

from __future__ import annotations

import argparse
import math
import os
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import _common

__all__ = ["add_arguments", "estimate_wall_s", "run"]

ROOT = Path(__file__).resolve().parents[1]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--layout", default=str(ROOT / "configs" / "grid_10x10.yaml"))
    p.add_argument("--dataset", default=None, help="a rendered dataset (skips rendering)")
    p.add_argument("--workers", type=int, default=2, help="Dask worker processes (default 2)")
    p.add_argument("--noop-tasks", type=int, default=400, help="empty tasks timed per executor")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="S.K=V")


def _noop(x):
    return x


def _time_noop(ex, n: int) -> float:
    """Seconds per empty task through ``ex.map_unordered`` (round trip, window kept full)."""
    t0 = time.perf_counter()
    got = sum(1 for _ in ex.map_unordered(_noop, ((i,) for i in range(n))))
    assert got == n
    return (time.perf_counter() - t0) / n


def _store_seconds(path: Path) -> dict:
    con = sqlite3.connect(path)
    try:
        out = {}
        for table in ("features", "matches", "two_view"):
            n, s = con.execute(
                f"SELECT COUNT(*), COALESCE(SUM(seconds), 0) FROM {table}"
            ).fetchone()
            out[table] = (int(n), float(s))
        return out
    finally:
        con.close()


def _stage_rows(name: str, run, slots: dict) -> list[dict]:
    wd = run.workdir
    st = _store_seconds(wd.store_path)
    rows = []
    for stage, table in (
        ("features", "features"),
        ("matching", "matches"),
        ("two_view", "two_view"),
    ):
        rep = wd.load_stage_report(stage)
        tasks, compute = st[table]
        wall = rep["wall_s"]
        if stage == "matching":
            wall -= rep["selection_s"]  # pair selection runs on the driver, not in tasks
        rows.append(
            {
                "executor": name,
                "stage": stage,
                "slots": slots[stage],
                "wall_s": round(wall, 3),
                "driver_cpu_s": rep["cpu_s"],
                "tasks": tasks,
                "compute_s": round(compute, 3),
                "compute_ms_per_task": round(1000 * compute / max(tasks, 1), 3),
                "overhead_ms_per_task": round(
                    1000 * (wall * slots[stage] - compute) / max(tasks, 1), 3
                ),
            }
        )
    return rows


def estimate_wall_s(
    *,
    n_cameras: int,
    workers: int,
    pairs_per_camera: float,
    compute_s: dict,
    driver_s_per_task: float,
    load_s_per_image: float,
    driver_threads: int,
    serial_s: float,
) -> dict:
    """Paper estimate of the front end's wall time on ``workers`` single-threaded workers.

    Each stage takes the longer of its compute spread over the workers and what the single
    driver does per task (round trip of a task, its store transaction, and for features the
    image decode on ``driver_threads`` threads); stages run one after the other, plus the
    driver-only parts (``serial_s``: pair selection, verify, estimate, report).

    >>> e = estimate_wall_s(n_cameras=100, workers=2, pairs_per_camera=5, compute_s={
    ...     "features": 0.1, "matching": 0.01, "two_view": 0.01}, driver_s_per_task=0.001,
    ...     load_s_per_image=0.0, driver_threads=1, serial_s=1.0)
    >>> round(e["total_s"], 3)  # 100 * 0.1 / 2 + 500 * 0.01 / 2 * 2 + 1
    11.0
    """
    n_pairs = pairs_per_camera * n_cameras
    tasks = {"features": n_cameras, "matching": n_pairs, "two_view": n_pairs}
    out = {"pairs": n_pairs}
    total = serial_s
    for stage, n in tasks.items():
        workers_s = n * compute_s[stage] / workers
        driver = n * driver_s_per_task
        if stage == "features":
            driver += n * load_s_per_image / driver_threads
        out[f"{stage}_s"] = max(workers_s, driver)
        out[f"{stage}_bound"] = "workers" if workers_s >= driver else "driver"
        total += out[f"{stage}_s"]
    out["total_s"] = total
    return out


def run(args: argparse.Namespace) -> int:
    from pipeline.config import load_config
    from pipeline.frontend.executor import DaskExecutor, LocalExecutor
    from pipeline.frontend.features import load_image
    from pipeline.frontend.store import Store
    from pipeline.io.cameras import load_cameras
    from pipeline.stages.common import worker_count
    from pipeline.stages.run import run_calibrate

    out = Path(args.out) if args.out else _common.default_out_dir("dask")
    out.mkdir(parents=True, exist_ok=True)
    timings: dict = {}
    tmp = tempfile.TemporaryDirectory(prefix="camnet-bench-dask-")
    with tmp:
        if args.dataset:
            dataset = Path(args.dataset)
        else:
            import synth  # noqa: F401  (selects the GL platform before OpenGL is imported)
            from synth.dataset import render_dataset
            from synth.layout import load_layout

            t0 = time.perf_counter()
            dataset = Path(tmp.name) / "dataset"
            render_dataset(load_layout(args.layout), dataset, progress=False)
            timings["render_s"] = time.perf_counter() - t0
        config = load_config(None, args.overrides)
        cams = load_cameras(dataset / "cameras.yaml")
        n = len(cams.cameras)

        t0 = time.perf_counter()
        local = run_calibrate(dataset, Path(tmp.name) / "local", config, force=True)
        timings["local_s"] = time.perf_counter() - t0
        lw = {
            "features": worker_count(config.features.workers),
            "matching": worker_count(config.matching.workers),
            "two_view": 1,
        }
        rows = _stage_rows("local", local, lw)
        noop_local = _time_noop(LocalExecutor(2), args.noop_tasks)

        t0 = time.perf_counter()
        with DaskExecutor(n_workers=args.workers, threads_per_worker=1) as ex:
            ex.client.wait_for_workers(args.workers, timeout=120)
            timings["cluster_start_s"] = time.perf_counter() - t0
            before = ex.client.run(lambda dask_worker: len(dask_worker.transfer_incoming_log))
            t1 = time.perf_counter()
            dask = run_calibrate(dataset, Path(tmp.name) / "dask", config, force=True, executor=ex)
            timings["dask_s"] = time.perf_counter() - t1
            logs = ex.client.run(
                lambda dask_worker: [dict(t["keys"]) for t in dask_worker.transfer_incoming_log]
            )
            noop_dask = _time_noop(ex, args.noop_tasks)
            slots = ex.slots
        timings["dask_with_cluster_s"] = time.perf_counter() - t0
        rows += _stage_rows("dask", dask, dict.fromkeys(lw, slots))

        fetched = {}
        for w, log in logs.items():
            keys = [k for t in log[before[w] :] for k in t]
            fetched[w] = {"keys": len(keys), "distinct": len(set(keys))}

        ya = {c["id"]: c["yaw_rad"] for c in local.result["cameras"]}
        yb = {c["id"]: c["yaw_rad"] for c in dask.result["cameras"]}
        if any((ya[k] is None) != (yb[k] is None) for k in ya):
            max_diff = math.inf  # one executor placed a camera the other did not
        else:
            max_diff = max(abs(ya[k] - yb[k]) for k in ya if ya[k] is not None)

        # Driver costs per task measured here: one image decode, one store transaction.
        t0 = time.perf_counter()
        for c in cams.cameras[:20]:
            load_image(c.image, camera_id=c.id)
        load_s = (time.perf_counter() - t0) / 20
        with Store(Path(tmp.name) / "dask" / "camnet.sqlite") as st:
            m = np.zeros((300, 2), np.int32)
            t0 = time.perf_counter()
            for i in range(200):
                st.put_matches(f"bench-{i}", m, 0.0)
            put_s = (time.perf_counter() - t0) / 200
            sizes = [
                f.descriptors.nbytes + f.keypoints_px.nbytes
                for f in (
                    st.get_features(e["features_key"])
                    for e in dask.workdir.load_json("features")["cameras"]
                    if e["status"] == "ok"
                )
            ]
        feat_mb = float(np.mean(sizes)) / 1e6
        pairs = dask.workdir.load_stage_report("matching")["num_pairs"]
        selection = local.workdir.load_stage_report("matching")["pair_selection"]
        reps = {s: dask.workdir.load_stage_report(s) for s in ("matching", "verify", "estimate")}
        serial_100 = reps["matching"]["selection_s"] + reps["verify"]["wall_s"]
        serial_100 += reps["estimate"]["wall_s"]

    by = {(r["executor"], r["stage"]): r for r in rows}
    compute = {s: by[("dask", s)]["compute_ms_per_task"] / 1000 for s in lw}
    # two_view tasks are one per pair given to the stage; per pair of the selection:
    compute["two_view"] = by[("dask", "two_view")]["compute_s"] / pairs
    driver_task_s = noop_dask + put_s
    est_rows = []
    for workers in (10, 100):
        n_big = 10_000
        # Driver-only stages grown linearly (selection's N x N product is V = 256 floats
        # per pair: 10^8 x 256 x 2 flops, ~5 s at 10 GFLOP/s, added).
        serial = serial_100 * n_big / n + 2 * n_big**2 * config.matching.vocabulary_size / 1e10
        e = estimate_wall_s(
            n_cameras=n_big,
            workers=workers,
            pairs_per_camera=pairs / n,
            compute_s=compute,
            driver_s_per_task=driver_task_s,
            load_s_per_image=load_s,
            driver_threads=worker_count(config.features.workers),
            serial_s=serial,
        )
        est_rows.append({"cameras": n_big, "workers": workers, **e, "serial_s": serial})

    print(f"{n} cameras, {pairs} pairs ({selection})")
    print(_common.format_table(rows, list(rows[0]), ".4g"))
    print(
        f"\nwall: local {timings['local_s']:.1f} s, dask {timings['dask_s']:.1f} s "
        f"(+ {timings['cluster_start_s']:.1f} s cluster start); ratio dask/local "
        f"{timings['dask_s'] / timings['local_s']:.2f}"
    )
    print(
        f"empty task round trip: local threads {1e3 * noop_local:.3f} ms, dask "
        f"{1e3 * noop_dask:.3f} ms; store transaction {1e3 * put_s:.3f} ms; image load "
        f"{1e3 * load_s:.2f} ms"
    )
    print(
        f"features fetched by each worker in the run (keys, distinct): {fetched}; "
        f"{feat_mb:.2f} MB of features per camera"
    )
    print(f"max |yaw local - yaw dask| = {max_diff:.3g} rad over {len(ya)} cameras")
    print("\npaper estimate, 10,000 cameras (retrieval top-k, pairs per camera as measured):")
    print(_common.format_table(est_rows, list(est_rows[0]), ".4g"))

    _common.write_csv(out / "stages.csv", rows)
    _common.write_csv(out / "estimate.csv", est_rows)
    _common.write_meta(
        out,
        command=sys.argv,
        seeds={"layout": args.layout},
        timings_s=timings,
        extra={
            "cameras": n,
            "pairs": pairs,
            "pairs_per_camera": pairs / n,
            "pair_selection": selection,
            "retrieval_top_k": config.matching.retrieval_top_k,
            "max_yaw_diff_rad": max_diff,
            "noop_task_s": {"local_2_threads": noop_local, "dask": noop_dask},
            "store_put_s": put_s,
            "image_load_s": load_s,
            "feature_mb_per_camera": float(feat_mb),
            "fetched_by_worker": fetched,
            "dask_workers": args.workers,
            "cpu_count": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
            "compute_s_per_task": compute,
        },
    )
    print(f"\nwrote {out}")
    if not math.isfinite(max_diff) or max_diff > 1e-9:
        print("FAIL: the executors disagree", file=sys.stderr)
        return 1
    return 0
