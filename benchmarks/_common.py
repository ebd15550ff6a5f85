"""Shared benchmark harness: machine metadata, tables, CSV/PNG/JSON output, subprocess runs.

Every ``camnet bench`` module (``paper``, ``scale``, ``render``, ``two_view``, ``frontend``)
writes the same three kinds of file into its output folder: CSV tables, PNG plots and a
``meta.json`` recording the machine, the library versions, the seeds, the timings and the
command line, so that any figure can be traced and re-made.

Public API (small on purpose; other benchmark modules may use it):

- :func:`machine_metadata` -- cpu model, core count, OS, Python and library versions.
- :func:`write_meta` -- ``meta.json`` = machine metadata + seeds + timings + command + extras.
- :func:`write_csv`, :func:`format_table` -- rows (list of dicts) to CSV / to a text table.
- :func:`plot_lines` -- line plot of several labelled series (matplotlib, Agg backend).
- :func:`run_case` -- call ``"module:function"(**kwargs)`` in a fresh Python subprocess with a
  wall-time budget; returns its JSON result, wall time and peak resident memory
  (the child's ``VmHWM``, or ``getrusage(RUSAGE_SELF).ru_maxrss`` where there is no
  ``/proc``; both see native allocations that ``tracemalloc`` misses).
- :func:`trial_rng` -- the generator of one trial, seeded from ``(seed, *keys)``.
- :func:`default_out_dir` -- a fresh ``./bench-out/<name>-<UTC timestamp>/`` of the current
  directory: a run without ``--out`` never writes into the committed ``benchmarks/results/``
  (regenerating those is an explicit ``--out benchmarks/results/<name>``).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import gzip
import importlib
import importlib.metadata
import json
import logging
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "RESULTS_DIR",
    "CaseResult",
    "default_out_dir",
    "format_table",
    "machine_metadata",
    "plot_lines",
    "read_csv",
    "run_case",
    "trial_rng",
    "write_csv",
    "write_meta",
]

logger = logging.getLogger(__name__)

#: Where committed benchmark results live: ``benchmarks/results/<benchmark name>/``.
RESULTS_DIR = Path(__file__).resolve().parent / "results"

#: Distributions whose versions ``machine_metadata`` records when installed.
_DEFAULT_PACKAGES = (
    "numpy",
    "scipy",
    "networkx",
    "numba",
    "pyamg",
    "matplotlib",
    "opencv-contrib-python-headless",
    "gtsam",
    "pycolmap",
    "camnet",
)


def default_out_dir(name: str, *, now: datetime.datetime | None = None) -> Path:
    """The output folder of benchmark ``name`` run without ``--out``: a fresh folder.

    ``./bench-out/<name>-<UTC timestamp>/`` of the current directory (``-2``, ``-3``, ...
    appended if that exists), never ``benchmarks/results/``: the committed results change
    only by an explicit ``--out benchmarks/results/<name>``.

    >>> t = datetime.datetime(2026, 1, 2, 3, 4, 5, tzinfo=datetime.timezone.utc)
    >>> default_out_dir("paper", now=t).relative_to(Path.cwd()).as_posix()
    'bench-out/paper-20260102T030405Z'
    """
    now = now or datetime.datetime.now(datetime.timezone.utc)
    stamp = now.astimezone(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    base = Path.cwd() / "bench-out"
    out = base / f"{name}-{stamp}"
    n = 2
    while out.exists():
        out = base / f"{name}-{stamp}-{n}"
        n += 1
    return out


def trial_rng(seed: int, *keys: int) -> np.random.Generator:
    """The generator of one trial, seeded from ``(seed, *keys)`` (e.g. ``(seed, n, trial)``).

    The same keys give the same draws in every run and every method, so all estimators see
    the same measurements.

    >>> a = trial_rng(1, 10, 3).uniform()
    >>> b = trial_rng(1, 10, 3).uniform()
    >>> a == b
    True
    >>> a == trial_rng(1, 10, 4).uniform()
    False
    """
    return np.random.default_rng([int(seed), *[int(k) for k in keys]])


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git_state() -> dict[str, Any]:
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "pipeline", "synth", "benchmarks"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": rev or None, "dirty": bool(dirty)}


def machine_metadata(packages: Iterable[str] = _DEFAULT_PACKAGES) -> dict[str, Any]:
    """The machine and software a benchmark ran on.

    Parameters
    ----------
    packages : iterable of str
        Distribution names whose installed versions to record (missing ones are ``None``).

    Returns
    -------
    dict
        ``cpu``, ``cores_logical``, ``cores_available`` (the affinity mask), ``memory_total_gb``,
        ``os``, ``python``, ``versions`` {dist: version or None}, ``git`` (commit of the
        work tree and whether pipeline/synth/benchmarks had uncommitted changes), ``utc``.
    """
    try:
        available = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        available = os.cpu_count()
    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_gb = round(int(line.split()[1]) / 2**20, 2)
                break
    except OSError:
        pass
    return {
        "cpu": _cpu_model(),
        "cores_logical": os.cpu_count(),
        "cores_available": available,
        "memory_total_gb": mem_gb,
        "os": platform.platform(),
        "python": platform.python_version(),
        "versions": {p: _version(p) for p in packages},
        "git": _git_state(),
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_meta(
    out_dir: str | Path,
    *,
    command: Sequence[str] | str,
    seeds: Any,
    timings_s: Mapping[str, float],
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``out_dir/meta.json``: machine metadata, command line, seeds, timings, extras.

    Parameters
    ----------
    out_dir : path
        Output folder (created if missing).
    command : sequence of str or str
        The command line that made the results (``sys.argv`` or an equivalent string).
    seeds : any JSON-able
        The base seed(s) and how each trial's seed derives from them.
    timings_s : mapping of str to float
        Wall times in seconds, by phase.
    extra : mapping, optional
        Anything else worth recording (parameters, notes).

    Returns
    -------
    pathlib.Path
        The path of the written file.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not isinstance(command, str):
        command = " ".join(command)
    meta = {
        "command": command,
        "seeds": seeds,
        "timings_s": dict(timings_s),
        "machine": machine_metadata(),
    }
    if extra:
        meta.update(extra)
    path = out / "meta.json"
    path.write_text(json.dumps(_jsonable(meta), indent=2, sort_keys=False) + "\n")
    return path


def write_csv(
    path: str | Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None
) -> Path:
    """Write ``rows`` (dicts) as CSV with a header; ``columns`` fixes order (default: keys
    of the first row, then any new keys in order of appearance). Floats keep full precision;
    missing values are empty cells. A ``.gz`` suffix writes gzip-compressed CSV."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if columns is None:
        columns = []
        for r in rows:
            columns.extend(k for k in r if k not in columns)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    return path


def read_csv(path: str | Path, int_columns: Iterable[str] = ()) -> list[dict]:
    """Rows written by :func:`write_csv`, numbers and booleans parsed back.

    Empty cells are dropped; ``int_columns`` are parsed as int, other numbers as float,
    ``True``/``False`` as bool, anything else kept as text. A ``.gz`` suffix reads gzip.
    """
    path = Path(path)
    ints = set(int_columns)
    opener = gzip.open if path.suffix == ".gz" else open
    rows = []
    with opener(path, "rt", newline="") as fh:
        for raw in csv.DictReader(fh):
            row: dict = {}
            for k, v in raw.items():
                if v == "":
                    continue
                if v in ("True", "False"):
                    row[k] = v == "True"
                    continue
                try:
                    row[k] = int(v) if k in ints else float(v)
                except ValueError:
                    row[k] = v
            rows.append(row)
    return rows


def _fmt(v: Any, floatfmt: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else str(v)
        return format(float(v), floatfmt)
    return str(v)


def format_table(
    rows: Sequence[Mapping[str, Any]], columns: Sequence[str], floatfmt: str = ".4g"
) -> str:
    """A fixed-width text table of ``rows`` restricted to ``columns``.

    >>> print(format_table([{"n": 3, "W": 0.01234}], ["n", "W"]))
    n  W
    -  -------
    3  0.01234
    """
    cells = [[_fmt(r.get(c), floatfmt) for c in columns] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    lines = [
        "  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)).rstrip(),
        "  ".join("-" * w for w in widths),
    ]
    lines += [
        "  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)).rstrip() for row in cells
    ]
    return "\n".join(lines)


def plot_lines(
    path: str | Path,
    series: Sequence[Mapping[str, Any]],
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    logx: bool = False,
    logy: bool = False,
    ax=None,
) -> Path | None:
    """Plot labelled series (each ``{"label", "x", "y", optional "yerr", "style"}``) to PNG.

    Parameters
    ----------
    path : path or None
        PNG file to write; ignored when ``ax`` is given (the caller saves the figure).
    series : sequence of mapping
        ``x``, ``y`` (same length), optional ``yerr`` (error bars), ``style`` (matplotlib
        format string such as ``"o-"``) and ``label``.
    xlabel, ylabel, title : str
    logx, logy : bool
        Logarithmic axes.
    ax : matplotlib Axes, optional
        Draw into this axes instead of a new figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for s in series:
        kw = {"label": s.get("label")}
        if s.get("yerr") is not None:
            ax.errorbar(
                s["x"],
                s["y"],
                yerr=s["yerr"],
                fmt=s.get("style", "o-"),
                capsize=2,
                markersize=4,
                **kw,
            )
        else:
            ax.plot(s["x"], s["y"], s.get("style", "o-"), markersize=4, **kw)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if own:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return path
    return None


@dataclass(frozen=True)
class CaseResult:
    """Outcome of one :func:`run_case` subprocess.

    Attributes
    ----------
    status : {"ok", "timeout", "error"}
        ``"timeout"`` means the case did not finish within its budget and was killed.
    value : dict or None
        The JSON-able dict the called function returned (``None`` unless ``status == "ok"``).
    wall_s : float
        Wall time of the whole subprocess, including interpreter start and imports.
    maxrss_bytes : int or None
        Peak resident set size of the child process (``ru_maxrss``), ``None`` on timeout.
    baseline_rss_bytes : int or None
        ``ru_maxrss`` of the child just before the call (after imports), to separate the
        case's memory from the interpreter's.
    error : str
        The child's last stderr lines on error, ``""`` otherwise.
    """

    status: str
    value: dict | None
    wall_s: float
    maxrss_bytes: int | None
    baseline_rss_bytes: int | None
    error: str = ""


def _maxrss_bytes() -> int:
    # Linux keeps ru_maxrss across fork + execve, so a child of a large process (a long
    # pytest run) would report its parent's peak; VmHWM is the peak of this process's own
    # address space, which starts afresh at execve.
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024  # kB
    except OSError:
        pass
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(rss) if sys.platform == "darwin" else int(rss) * 1024  # Linux reports KiB


def run_case(
    target: str, kwargs: Mapping[str, Any], *, budget_s: float, env: Mapping[str, str] | None = None
) -> CaseResult:
    """Call ``target(**kwargs)`` in a fresh Python subprocess with a wall-time budget.

    Parameters
    ----------
    target : str
        ``"package.module:function"``; the function takes JSON-able keyword arguments and
        returns a JSON-able dict.
    kwargs : mapping
        Its keyword arguments (must survive ``json.dumps``).
    budget_s : float
        Wall-time budget in seconds; past it the child's process group is killed and the case
        reported with ``status="timeout"`` ("did not finish").
    env : mapping, optional
        Extra environment variables for the child.

    Returns
    -------
    CaseResult
    """
    if ":" not in target:
        raise ValueError(f"target {target!r}: expected 'module:function'")
    with tempfile.TemporaryDirectory(prefix="camnet-bench-") as tmp:
        args_path = Path(tmp) / "kwargs.json"
        out_path = Path(tmp) / "result.json"
        args_path.write_text(json.dumps(_jsonable(dict(kwargs))))
        child_env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        child_env["PYTHONPATH"] = root + os.pathsep + child_env.get("PYTHONPATH", "")
        if env:
            child_env.update(env)
        cmd = [sys.executable, "-m", "benchmarks._common", target, str(args_path), str(out_path)]
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=child_env,
            start_new_session=True,
            text=True,
        )
        try:
            _, stderr = proc.communicate(timeout=budget_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, 9)
            except ProcessLookupError:
                pass
            proc.communicate()
            return CaseResult(
                "timeout",
                None,
                time.perf_counter() - t0,
                None,
                None,
                f"did not finish within {budget_s:g} s",
            )
        wall = time.perf_counter() - t0
        if proc.returncode != 0 or not out_path.exists():
            tail = "\n".join((stderr or "").strip().splitlines()[-5:])
            return CaseResult(
                "error", None, wall, None, None, f"exit code {proc.returncode}: {tail}"
            )
        payload = json.loads(out_path.read_text())
        return CaseResult(
            "ok", payload["value"], wall, payload["maxrss_bytes"], payload["baseline_rss_bytes"]
        )


def _child_main(argv: Sequence[str]) -> int:
    """Entry of the :func:`run_case` child: ``python -m benchmarks._common T ARGS OUT``."""
    p = argparse.ArgumentParser(prog="python -m benchmarks._common")
    p.add_argument("target")
    p.add_argument("kwargs_json")
    p.add_argument("out_json")
    a = p.parse_args(argv)
    module, func = a.target.split(":", 1)
    fn = getattr(importlib.import_module(module), func)
    kwargs = json.loads(Path(a.kwargs_json).read_text())
    baseline = _maxrss_bytes()
    value = fn(**kwargs)
    payload = {
        "value": _jsonable(value),
        "maxrss_bytes": _maxrss_bytes(),
        "baseline_rss_bytes": baseline,
    }
    Path(a.out_json).write_text(json.dumps(payload))
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
