"""Executors of the front-end tasks (pipeline/frontend/executor.py): local threads and Dask.

The Dask tests run a ``LocalCluster`` of two single-threaded worker processes (the machine
is shared: no more), started once for the module and closed by its context manager, also
when a test fails. They are skipped with a reason when dask.distributed is not installed;
CI installs it (Makefile: ``pip install -e '.[test,distributed]'``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from pipeline.config import CamnetConfig, ReportConfig
from pipeline.errors import InputError
from pipeline.frontend.executor import (
    DaskExecutor,
    Executor,
    LocalExecutor,
    Shared,
    open_executor,
)
from pipeline.stages.run import run_calibrate
from tests.pipeline.frontend_data import calibrated_room

NO_PLOTS = CamnetConfig(report=ReportConfig(plots=False))


def square_plus(x, y=0):
    return x * x + y


def thread_name(_):
    time.sleep(0.02)
    return threading.current_thread().name


def boom(x):
    if x == 3:
        raise ValueError("task 3 failed")
    return x


def total(a, b):
    return float(np.sum(a) + np.sum(b))


# --- local ---------------------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 3])
def test_local_map_returns_every_item_once_with_its_index(workers):
    items = [(i, 1) for i in range(20)]
    out = dict(LocalExecutor(workers).map_unordered(square_plus, items))
    assert out == {i: i * i + 1 for i in range(20)}


def test_local_map_uses_its_threads_and_inline_for_one():
    names = {r for _, r in LocalExecutor(2).map_unordered(thread_name, [(i,) for i in range(8)])}
    assert len(names) == 2 and all(n.startswith("camnet-task") for n in names)
    one = {r for _, r in LocalExecutor(1).map_unordered(thread_name, [(i,) for i in range(3)])}
    assert one == {threading.current_thread().name}


def test_local_map_consumes_items_lazily_in_a_window():
    pulled = []

    def items():
        for i in range(100):
            pulled.append(i)
            yield (i,)

    it = LocalExecutor(2).map_unordered(square_plus, items())
    next(it)
    assert len(pulled) <= 2 * 2 + 1  # the window of 2 x threads, not the whole input
    it.close()


@pytest.mark.parametrize("workers", [1, 2])
def test_local_map_raises_the_task_error(workers):
    with pytest.raises(ValueError, match="task 3 failed"):
        list(LocalExecutor(workers).map_unordered(boom, [(i,) for i in range(6)]))


def worker_pid(_):
    return os.getpid()


def test_local_processes_map_equals_the_inline_map():
    items = [(i, 1) for i in range(12)]
    ex = LocalExecutor(2, processes=True)
    assert dict(ex.map_unordered(square_plus, items)) == {i: i * i + 1 for i in range(12)}
    pids = {r for _, r in ex.map_unordered(worker_pid, [(i,) for i in range(8)])}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2
    assert ex.describe() == {"executor": "local", "processes": 2}
    with pytest.raises(ValueError, match="task 3 failed"):
        list(ex.map_unordered(boom, [(i,) for i in range(6)]))


def test_local_processes_fall_back_inline_for_a_script_without_main_guard(tmp_path):
    # Each worker process imports the calling script again; without the guard it dies.
    script = tmp_path / "unguarded.py"
    script.write_text(
        "from pipeline.frontend.executor import LocalExecutor\n"
        "out = dict(LocalExecutor(2, processes=True).map_unordered(pow, [(i, 2) for i in range(7)]))\n"
        "print(sorted(out.items()))\n"
    )
    run = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == str([(i, i * i) for i in range(7)])
    assert "needs an `if __name__" in run.stderr


def test_local_shared_passes_the_values_themselves():
    ex = LocalExecutor(1)
    values = [np.arange(3), np.arange(4)]
    with ex.shared(values) as handles:
        assert handles[0] is values[0] and handles[1] is values[1]
        assert dict(ex.map_unordered(total, [tuple(handles)])) == {0: 9.0}


def test_open_executor_refuses_bad_choices():
    assert open_executor("local") is None
    with pytest.raises(InputError, match=r"--executor 'ray': not one of local, dask"):
        open_executor("ray")
    with pytest.raises(InputError, match="--scheduler needs --executor dask"):
        open_executor("local", "tcp://127.0.0.1:8786")
    with pytest.raises(ValueError, match="workers must be >= 1"):
        LocalExecutor(0)


# --- dask ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def dask_executor():
    pytest.importorskip("distributed", reason="dask.distributed is not installed (extra)")
    with DaskExecutor(n_workers=2, threads_per_worker=1) as ex:
        ex.client.wait_for_workers(2, timeout=60)
        yield ex


def _worker_pids(ex: DaskExecutor) -> dict:
    return ex.client.run(os.getpid)


def _kill_one_worker(ex: DaskExecutor) -> int:
    """SIGKILL one worker process (a busy one if any); its nanny starts a new one."""
    busy = [w for w, keys in ex.client.processing().items() if keys]
    pids = _worker_pids(ex)
    worker = busy[0] if busy else sorted(pids)[0]
    os.kill(pids[worker], signal.SIGKILL)
    return pids[worker]


def _two_workers_again(ex: DaskExecutor) -> None:
    deadline = time.monotonic() + 60
    while len(ex.client.scheduler_info()["workers"]) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    ex.client.wait_for_workers(2, timeout=60)


def test_unreachable_scheduler_is_one_line():
    pytest.importorskip("distributed", reason="dask.distributed is not installed (extra)")
    with pytest.raises(InputError, match=r"--scheduler tcp://127\.0\.0\.1:9: cannot reach"):
        DaskExecutor("tcp://127.0.0.1:9", timeout_s=2)


@pytest.mark.slow  # starts a two-process LocalCluster (about 5-10 s here)
def test_dask_map_equals_local_map(dask_executor):
    items = [(i, 2) for i in range(30)]
    assert dict(dask_executor.map_unordered(square_plus, items)) == dict(
        LocalExecutor(1).map_unordered(square_plus, items)
    )
    with pytest.raises(ValueError, match="task 3 failed"):
        list(dask_executor.map_unordered(boom, [(i,) for i in range(6)]))
    d = dask_executor.describe()
    assert d["executor"] == "dask" and d["local_cluster"] and d["threads"] == 2


@pytest.mark.slow
def test_dask_shared_values_travel_at_most_once_per_worker(dask_executor):
    ex = dask_executor
    n = 8
    values = [np.full(50_000, float(i)) for i in range(n)]
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    before = ex.client.run(lambda dask_worker: len(dask_worker.transfer_incoming_log))
    with ex.shared(values) as h:
        assert all(isinstance(x, Shared) for x in h)
        out = dict(ex.map_unordered(total, [(h[i], h[j]) for i, j in pairs]))
        logs = ex.client.run(
            lambda dask_worker: [list(t["keys"]) for t in dask_worker.transfer_incoming_log]
        )
        keys = {s: ex._futures[x.slot].key for s, x in enumerate(h)}
    assert out == {p: 50_000.0 * (i + j) for p, (i, j) in enumerate(pairs)}
    for w, log in logs.items():
        fetched = [k for t in log[before[w] :] for k in t]
        # Each shared value is fetched by a worker at most once, whatever its pair count
        # (every value is in 7 of the 28 pairs).
        assert len(fetched) == len(set(fetched)) <= n
        assert set(fetched) <= set(keys.values())


@pytest.mark.slow
def test_dask_lost_shared_values_are_scattered_again(dask_executor):
    ex = dask_executor
    values = [np.full(10, float(i)) for i in range(6)]
    pairs = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    resubmitted = ex.resubmitted
    try:
        with ex.shared(values) as h:
            # Half the scattered values die with the worker before any task has run.
            _kill_one_worker(ex)
            time.sleep(1.0)
            assert any(ex._futures[x.slot].status != "finished" for x in h)
            out = dict(ex.map_unordered(total, [(h[i], h[j]) for i, j in pairs]))
        assert out == {p: 10.0 * (i + j) for p, (i, j) in enumerate(pairs)}
        assert ex.resubmitted > resubmitted
    finally:
        _two_workers_again(ex)


class KillOneWorkerPerMap(Executor):
    """A DaskExecutor that SIGKILLs one worker process after the ``after``-th result of
    every map (features, matching, two-view), while the other tasks are in flight."""

    def __init__(self, inner: DaskExecutor, after: int):
        self.inner, self.after, self.killed = inner, after, []

    @property
    def slots(self):
        return self.inner.slots

    def shared(self, values):
        return self.inner.shared(values)

    def describe(self):
        return self.inner.describe()

    def map_unordered(self, fn, items):
        for n, out in enumerate(self.inner.map_unordered(fn, items)):
            if n == self.after:
                self.killed.append(_kill_one_worker(self.inner))
            yield out


def _yaws(result: dict) -> dict:
    return {c["id"]: c["yaw_rad"] for c in result["cameras"]}


def _geometry(workdir) -> list:
    keys = ("source", "target", "ok", "stage", "inliers", "eta_rad", "prefilter_inliers")
    return [{k: p.get(k) for k in keys} for p in workdir.load_json("two_view")["pairs"]]


@pytest.mark.slow  # the room (6 cameras, 15 pairs, 320 x 240 px) once locally, once on Dask
def test_calibrate_on_dask_gives_the_local_yaws(dask_executor, tmp_path):
    dataset, local = calibrated_room()
    run = run_calibrate(dataset, tmp_path / "out", NO_PLOTS, executor=dask_executor)
    a, b = _yaws(local.result), _yaws(run.result)
    assert a.keys() == b.keys() and len(a) == 6
    assert max(abs(a[k] - b[k]) for k in a) <= 1e-9
    assert _geometry(run.workdir) == _geometry(local.workdir)
    for stage in ("features", "matching", "two_view"):
        report = run.workdir.load_stage_report(stage)
        assert report["executor"]["executor"] == "dask" and report["computed"] > 0
    assert run.workdir.load_stage_report("matching")["computed"] == 15


@pytest.mark.slow  # the room once inline, once with the two-view pairs in 2 processes
def test_two_view_in_processes_gives_the_inline_pairs(tmp_path):
    dataset, local = calibrated_room()
    cfg = dataclasses.replace(
        NO_PLOTS,
        two_view=dataclasses.replace(
            NO_PLOTS.two_view, workers=2, parallel_min_pairs=1, parallel_min_seconds=0
        ),
    )
    run = run_calibrate(dataset, tmp_path / "out", cfg)
    report = run.workdir.load_stage_report("two_view")
    assert report["executor"] == {"executor": "local", "processes": 2}
    assert report["computed"] > 0
    assert _geometry(run.workdir) == _geometry(local.workdir)
    a, b = _yaws(local.result), _yaws(run.result)
    assert a.keys() == b.keys() and max(abs(a[k] - b[k]) for k in a) <= 1e-9


@pytest.mark.slow  # the room again, its pairs predicted cheap: they stay in this process
def test_two_view_stays_inline_when_its_first_pairs_predict_little_work(tmp_path):
    dataset, local = calibrated_room()
    cfg = dataclasses.replace(
        NO_PLOTS, two_view=dataclasses.replace(NO_PLOTS.two_view, workers=2, parallel_min_pairs=1)
    )
    run = run_calibrate(dataset, tmp_path / "out", cfg)
    report = run.workdir.load_stage_report("two_view")
    assert report["executor"] == {"executor": "local", "threads": 1}
    assert 0 < report["parallel_estimate_s"] < cfg.two_view.parallel_min_seconds
    assert _geometry(run.workdir) == _geometry(local.workdir)


@pytest.mark.slow
def test_calibrate_survives_killed_workers(dask_executor, tmp_path):
    dataset, local = calibrated_room()
    killer = KillOneWorkerPerMap(dask_executor, after=1)
    try:
        run = run_calibrate(dataset, tmp_path / "out", NO_PLOTS, executor=killer)
    finally:
        with contextlib.suppress(Exception):
            _two_workers_again(dask_executor)
    assert len(killer.killed) == 3  # one worker process killed in each of the three stages
    a, b = _yaws(local.result), _yaws(run.result)
    assert max(abs(a[k] - b[k]) for k in a) <= 1e-9
    assert _geometry(run.workdir) == _geometry(local.workdir)
    # Every task came back once and was stored once: the counts are the local run's.
    for stage in ("features", "matching", "two_view"):
        mine, theirs = run.workdir.load_stage_report(stage), local.workdir.load_stage_report(stage)
        assert mine["computed"] == theirs["computed"] and mine["from_store"] == 0
