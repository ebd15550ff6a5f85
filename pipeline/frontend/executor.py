"""Where the front end's per-image and per-pair tasks run: local threads or a Dask cluster.

The stages ``features``, ``matching`` and ``two_view`` hand their expensive work to an
:class:`Executor` through one call, ``map_unordered(fn, items)``: ``fn`` is a top-level
(picklable) function, each item a tuple of its arguments, and results come back to the
caller, in completion order, as ``(i, result)`` with ``i`` the item's position. The
caller (the driver) writes every result into the SQLite store itself, one transaction per
row (``pipeline/frontend/store.py``): the store keeps a single writer, so a killed run
resumes exactly as with local threads, whatever ran the tasks.

:class:`LocalExecutor`
    ``workers`` threads of this process (OpenCV and the compiled matcher release the
    GIL), one item at a time when ``workers == 1``; or ``workers`` processes for tasks
    that hold the GIL (the two-view stage).
:class:`DaskExecutor`
    A ``dask.distributed`` client: of a running cluster (``dask scheduler`` and one
    ``dask worker ADDRESS`` per machine), or of a ``LocalCluster`` of worker processes
    started for the run and closed after it. Needs the ``distributed`` extra
    (``pip install -e '.[distributed]'``).

Data many tasks read (each camera's features, read by every pair of that camera) is
handed over once with :meth:`Executor.shared`: the local executor passes the objects
themselves; the Dask one scatters each value to one worker (``Client.scatter``), and a
task on another worker fetches it from there once and keeps the copy for the later tasks
that need it, so a camera's features travel to a worker at most once per stage, not once
per pair, and the workers need no shared file system (Dask's active memory manager, which
would drop such copies between windows of tasks, is stopped during the run). Every task runs with one BLAS
thread (threadpoolctl) in both executors, so the float results do not depend on where
they were computed.

Lost workers: Dask re-runs the unfinished tasks of a worker that dies. A shared value
whose only copy was on that worker cannot be recomputed by Dask (its dependent tasks are
cancelled for "lost dependencies"): the executor then scatters it again from the
driver's copy and resubmits those tasks, so a lost worker costs only its unfinished
tasks (and the transfer of what it alone held).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import multiprocessing
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import (
    FIRST_COMPLETED,
    CancelledError,
    ProcessPoolExecutor,
    ThreadPoolExecutor,
    wait,
)
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from threadpoolctl import threadpool_info, threadpool_limits

from pipeline import __version__
from pipeline.errors import InputError

__all__ = [
    "EXECUTORS",
    "DaskExecutor",
    "Executor",
    "LocalExecutor",
    "Shared",
    "code_fingerprint",
    "open_executor",
]

logger = logging.getLogger(__name__)

#: Names of the executors (``camnet calibrate --executor``).
EXECUTORS = ("local", "dask")

#: Times a task whose shared inputs were lost with a worker is resubmitted before failing.
_MAX_RESUBMITS = 5


@dataclass(frozen=True)
class Shared:
    """Handle of a value given to :meth:`Executor.shared`; pass it as a task argument.

    The executor replaces it by the value (on the worker) before calling the task.
    """

    slot: int


class Executor(ABC):
    """Runs top-level functions on argument tuples and hands the results back.

    Attributes
    ----------
    slots : int
        Tasks that run at once (threads, or the cluster's worker threads).
    """

    slots: int = 1

    @abstractmethod
    def map_unordered(self, fn: Callable, items: Iterable[tuple]) -> Iterator[tuple[int, Any]]:
        """Yield ``(i, fn(*items[i]))`` for every item, in completion order.

        ``items`` is consumed lazily (at most a bounded window of tasks is in flight), so
        it may be a generator doing the driver's own work between items. An exception of
        ``fn`` is raised here; closing the iterator early cancels the tasks in flight.
        """

    @abstractmethod
    def shared(self, values: Sequence) -> contextlib.AbstractContextManager[list]:
        """Context manager: handles of ``values`` to pass as task arguments (see module)."""

    @abstractmethod
    def describe(self) -> dict:
        """What ran the tasks, for the stage reports (plain data)."""

    def close(self) -> None:  # noqa: B027 - nothing to release by default
        """Release what the executor holds (threads, client, cluster)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _one_blas_thread() -> None:
    """Limit BLAS to one thread in this process (a worker: its tasks are the parallelism)."""
    if any(i.get("num_threads", 1) != 1 for i in threadpool_info() if i["user_api"] == "blas"):
        threadpool_limits(limits=1, user_api="blas")


class LocalExecutor(Executor):
    """``workers`` threads (or processes) of this machine; inline when ``workers == 1``.

    Parameters
    ----------
    workers : int
        Threads or processes, >= 1 (a stage passes ``worker_count(config.workers)``).
    processes : bool
        Worker processes instead of threads, for tasks that hold the GIL (the two-view
        geometry: many small numpy operations). They are started by a fork server (a
        clean process: no fork of the driver's threads), one BLAS thread each; ``fn`` and
        the items must pickle.
    """

    def __init__(self, workers: int = 1, *, processes: bool = False):
        if int(workers) < 1:
            raise ValueError(f"LocalExecutor: workers must be >= 1, got {workers}")
        self.slots = int(workers)
        self.processes = bool(processes)

    def _pool(self):
        if self.processes:
            ctx = multiprocessing.get_context("forkserver")
            # No import of the caller's __main__ in the server: a script without a
            # ``__name__ == "__main__"`` guard would run again there.
            ctx.set_forkserver_preload([])
            return ProcessPoolExecutor(self.slots, mp_context=ctx, initializer=_one_blas_thread)
        return ThreadPoolExecutor(self.slots, thread_name_prefix="camnet-task")

    def map_unordered(self, fn, items):
        # Process-wide BLAS limit for the whole map: per task it would race between threads.
        with threadpool_limits(limits=1, user_api="blas"):
            if self.slots == 1:
                for i, args in enumerate(items):
                    yield i, fn(*args)
                return
            pool = self._pool()
            pending: dict = {}  # future -> (index, args)
            it = enumerate(items)
            broken = False
            try:
                exhausted = False
                while True:
                    while not exhausted and len(pending) < 2 * self.slots:
                        try:
                            i, args = next(it)
                        except StopIteration:
                            exhausted = True
                            break
                        pending[pool.submit(fn, *args)] = (i, args)
                    if not pending:
                        return
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in sorted(done, key=lambda f: pending[f][0]):
                        try:
                            value = fut.result()
                        except BrokenProcessPool:
                            broken = True
                            break
                        yield pending.pop(fut)[0], value
                    if broken:
                        break
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
            # Reached only through ``broken`` (the loop returns otherwise): worker processes
            # that died at start (a calling script without the main guard runs again in
            # each). The rest runs inline.
            logger.warning(
                "worker processes failed to start (a script calling camnet needs an "
                '`if __name__ == "__main__":` guard); computing the remaining tasks in this '
                "process"
            )
            for i, args in sorted(pending.values(), key=lambda v: v[0]):
                yield i, fn(*args)
            for i, args in it:
                yield i, fn(*args)

    @contextlib.contextmanager
    def shared(self, values):
        yield list(values)

    def describe(self) -> dict:
        return {"executor": "local", ("processes" if self.processes else "threads"): self.slots}


def _call(fn: Callable, *args):
    """What a Dask worker runs: ``fn(*args)`` with one BLAS thread."""
    _one_blas_thread()
    return fn(*args)


def code_fingerprint() -> str:
    """camnet's version and a SHA-256 of its ``pipeline`` sources (driver = workers?).

    Examples
    --------
    >>> code_fingerprint() == code_fingerprint()
    True
    """
    h = hashlib.sha256(__version__.encode())
    root = Path(__file__).resolve().parents[1]
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return f"{__version__}+{h.hexdigest()[:12]}"


def _worker_fingerprint() -> str:
    return code_fingerprint()


class DaskExecutor(Executor):
    """Tasks on a ``dask.distributed`` cluster (see the module docstring).

    Use :func:`open_executor` (or this class as a context manager): it connects to
    ``scheduler`` or starts a ``LocalCluster`` of ``n_workers`` processes with
    ``threads_per_worker`` threads each, checks that every worker runs the same camnet
    code as the driver, and closes the client (and the cluster it started) on exit, also
    on error.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://HOST:8786``); None: a ``LocalCluster``.
    n_workers, threads_per_worker : int
        Size of the ``LocalCluster`` (ignored with ``scheduler``).
    timeout_s : float
        How long to wait for the scheduler and for a first worker.
    """

    def __init__(
        self,
        scheduler: str | None = None,
        *,
        n_workers: int = 2,
        threads_per_worker: int = 1,
        timeout_s: float = 30.0,
    ):
        try:
            import distributed
        except ImportError:
            raise InputError(
                "--executor dask needs dask.distributed, which is not installed: "
                "pip install -e '.[distributed]'"
            ) from None
        self._distributed = distributed
        self._cluster = None
        self._client = None
        self._values: dict[int, Any] = {}
        self._futures: dict[int, Any] = {}
        self._next_slot = 0
        self.resubmitted = 0
        try:
            if scheduler is None:
                self._cluster = distributed.LocalCluster(
                    n_workers=int(n_workers),
                    threads_per_worker=int(threads_per_worker),
                    processes=True,
                    dashboard_address=None,
                )
                address = self._cluster.scheduler_address
            else:
                address = scheduler
            try:
                self._client = distributed.Client(address, timeout=timeout_s)
            except (OSError, TimeoutError) as exc:
                raise InputError(
                    f"--scheduler {address}: cannot reach a Dask scheduler there ({exc})"
                ) from None
            try:
                self._client.wait_for_workers(1, timeout=timeout_s)
            except TimeoutError:
                raise InputError(
                    f"--scheduler {address}: no Dask worker joined within {timeout_s:g} s "
                    f"(start one with: dask worker {address})"
                ) from None
            self.address = address
            self._check_code()
            # The active memory manager drops a replica no *submitted* task needs, so a
            # shared value would travel again to a worker for the next window of tasks.
            # Stopped while camnet runs (and restarted on close if it was running).
            self._amm_was_running = bool(self._client.amm.running())
            if self._amm_was_running:
                self._client.amm.stop()
        except BaseException:
            self.close()
            raise

    def _check_code(self) -> None:
        mine = code_fingerprint()
        try:
            theirs_by_worker = self._client.run(_worker_fingerprint)
        except Exception as exc:  # a worker that cannot even import camnet
            raise InputError(
                f"Dask scheduler {self.address}: a worker cannot run camnet "
                f"({type(exc).__name__}: {exc}); install camnet on every machine"
            ) from None
        for worker, theirs in theirs_by_worker.items():
            if theirs != mine:
                raise InputError(
                    f"Dask worker {worker} runs camnet {theirs}, the driver {mine}: install "
                    "the same camnet code on every machine"
                )

    @property
    def slots(self) -> int:  # the cluster's threads, read now (workers come and go)
        return max(1, sum(self._client.nthreads().values()))

    @property
    def client(self):
        """The ``distributed.Client`` (for benchmarks and tests)."""
        return self._client

    @contextlib.contextmanager
    def shared(self, values):
        slots = []
        try:
            for v in values:
                slots.append(self._next_slot)
                self._values[self._next_slot] = v
                self._next_slot += 1
            self._scatter(slots)
            yield [Shared(s) for s in slots]
        finally:
            for s in slots:
                self._values.pop(s, None)
                fut = self._futures.pop(s, None)
                if fut is not None:
                    fut.release()

    def _scatter(self, slots: list[int]) -> None:
        if not slots:
            return
        futs = self._client.scatter([self._values[s] for s in slots], hash=False)
        for s, f in zip(slots, futs, strict=True):
            old = self._futures.get(s)
            self._futures[s] = f
            if old is not None:
                old.release()

    def _submit(self, fn, args):
        real = [self._futures[a.slot] if isinstance(a, Shared) else a for a in args]
        return self._client.submit(_call, fn, *real, pure=False)

    def _submit_many(self, fn, jobs: list) -> list:
        """Futures of ``fn(*args)`` for ``(i, args)`` in ``jobs``: one graph per call."""
        if not jobs:
            return []
        if len({len(args) for _, args in jobs}) != 1:
            return [self._submit(fn, args) for _, args in jobs]
        cols = zip(
            *(
                [self._futures[a.slot] if isinstance(a, Shared) else a for a in args]
                for _, args in jobs
            ),
            strict=True,
        )
        return self._client.map(_call, [fn] * len(jobs), *cols, pure=False)

    def _reshare_lost(self, args) -> None:
        mine = [a.slot for a in args if isinstance(a, Shared)]
        lost = [s for s in mine if self._futures[s].status != "finished"]
        # The client may not have heard of the loss yet: then all of this task's values.
        lost = lost or mine
        if lost:
            logger.warning(
                "dask: %d shared value(s) lost with a worker; scattering again", len(lost)
            )
            self._scatter(lost)

    def map_unordered(self, fn, items):
        ac = self._distributed.as_completed()
        pending: dict = {}  # future -> (i, args, resubmits)
        it = enumerate(items)
        window = 8 * self.slots
        exhausted = False

        def resubmit(fut) -> None:
            # Its shared inputs died with a worker (Dask reruns lost tasks itself).
            i, args, n = pending.pop(fut)
            if n >= _MAX_RESUBMITS:
                fut.result()  # raises the CancelledError
            self._reshare_lost(args)
            self.resubmitted += 1
            again = self._submit(fn, args)
            pending[again] = (i, args, n + 1)
            ac.add(again)

        try:
            while True:
                new = []
                while not exhausted and len(pending) + len(new) < window:
                    try:
                        new.append(next(it))
                    except StopIteration:
                        exhausted = True
                for fut, (i, args) in zip(self._submit_many(fn, new), new, strict=True):
                    pending[fut] = (i, args, 0)
                    ac.add(fut)
                if not pending:
                    return
                # One gather per batch of finished tasks: a result() per task would cost a
                # round trip to the client's event loop each.
                batch = ac.next_batch(block=True)
                for fut in batch:
                    if fut.status == "error":
                        fut.result()  # the task's own exception is raised here
                done = [f for f in batch if f.status == "finished"]
                for fut in batch:
                    if fut.status != "finished":
                        resubmit(fut)
                try:
                    results = self._client.gather(done) if done else []
                except CancelledError:  # lost between the status check and the gather
                    results = None
                if results is None:
                    for fut in done:
                        resubmit(fut)
                    continue
                for fut, result in zip(done, results, strict=True):
                    i = pending.pop(fut)[0]
                    fut.release()
                    yield i, result
        finally:
            for fut in pending:
                fut.cancel()

    def describe(self) -> dict:
        info = self._client.scheduler_info()
        return {
            "executor": "dask",
            "scheduler": self.address,
            "local_cluster": self._cluster is not None,
            "workers": len(info.get("workers", {})),
            "threads": self.slots,
            "resubmitted_tasks": self.resubmitted,
        }

    def close(self) -> None:
        for fut in self._futures.values():
            with contextlib.suppress(Exception):
                fut.release()
        self._futures.clear()
        self._values.clear()
        if self._client is not None:
            if getattr(self, "_amm_was_running", False) and self._cluster is None:
                with contextlib.suppress(Exception):
                    self._client.amm.start()
            with contextlib.suppress(Exception):
                self._client.close()
            self._client = None
        if self._cluster is not None:
            with contextlib.suppress(Exception):
                self._cluster.close()
            self._cluster = None


def open_executor(
    kind: str = "local",
    scheduler: str | None = None,
    *,
    n_workers: int | None = None,
    threads_per_worker: int = 1,
) -> Executor | None:
    """The executor of ``camnet calibrate --executor KIND [--scheduler ADDRESS]``.

    ``"local"`` gives None: each stage then runs on a :class:`LocalExecutor` of its own
    ``workers`` setting. ``"dask"`` gives a connected :class:`DaskExecutor` (use it as a
    context manager); without ``scheduler`` its ``LocalCluster`` has ``n_workers``
    processes (default: one per CPU).

    Raises
    ------
    InputError
        An unknown kind, a scheduler address with the local executor, dask not
        installed, or an unreachable scheduler.
    """
    if kind not in EXECUTORS:
        raise InputError(f"--executor {kind!r}: not one of {', '.join(EXECUTORS)}")
    if kind == "local":
        if scheduler is not None:
            raise InputError("--scheduler needs --executor dask")
        return None
    if n_workers is None:
        n_workers = os.cpu_count() or 1
    return DaskExecutor(scheduler, n_workers=n_workers, threads_per_worker=threads_per_worker)
