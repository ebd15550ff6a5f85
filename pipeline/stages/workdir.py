"""The output folder of ``camnet calibrate``: one class owns every path in it.

Stages never build paths themselves (STYLE.md sec. 3, after OpenSfM's ``DataSet``);
they call the paired ``load_*`` / ``save_*`` / ``*_exists`` methods here. Layout::

    OUT/
      inputs.json        what was calibrated: dataset folder, cameras file, ground truth
      config.yaml        the effective config (defaults + file + --set overrides)
      camnet.sqlite      store of features, matches, two-view results (pipeline/frontend/store.py)
      features.json      per camera: image status, content hash, feature count
      pairs.json         selected pairs and their match counts
      two_view.json      per matched pair: eta, sigma, inliers, residual tilt, decision
      edges.json         verified edges and dropped edges with their reasons
      estimate.json      per-camera yaw, sigma, component, status (SO(2) estimator)
      measurements.json  the verified measurement graph (input of ``camnet estimate``)
      refine.json        per camera the refined yaw, sigma, position (multi-view refinement)
      colmap/*.txt       COLMAP text model of the refined cameras and points
      result.json        the result (data_schema/result.schema.json)
      report.md          tables per camera and per edge, errors vs truth when known
      plots/*.png        top-down map, measurement graph, error per camera
      reports/<stage>.json  per stage: wall time, counts, decisions
      camnet-manifest.json  every file camnet wrote here (what --force may delete)
      .camnet.lock       the run's exclusive lock: pid, host and command of its holder

Every file is written atomically: to a temporary file in the same folder, flushed and
fsynced, then renamed over the target, so an interrupted run never leaves a torn file.
A write that fails (read-only mount, full disk, ``OUT`` under a file) raises InputError
naming the path.

Nothing the user has is lost or mixed up: a run holds an exclusive ``flock`` on
``OUT/.camnet.lock`` (``WorkDir.lock``), so a second run on the same folder refuses at once
and names the holder; every file camnet writes is recorded in ``camnet-manifest.json``
before it is written, and ``--force`` deletes only the files listed there, never a file
of the user's (``plots/my_holiday.png`` stays).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
from pathlib import Path
from typing import Any

import yaml

from pipeline.config import CamnetConfig, to_mapping
from pipeline.errors import InputError
from pipeline.io.results import atomic_write_bytes, atomic_write_text, os_error_message

__all__ = [
    "COLMAP_FILES",
    "LOCK_NAME",
    "MANIFEST_NAME",
    "STAGES",
    "FolderLock",
    "Manifest",
    "WorkDir",
]

#: Stage names in run order; each has ``OUT/reports/<name>.json``.
STAGES = ("features", "matching", "two_view", "verify", "estimate", "refine", "report")


#: The lock file of a folder camnet writes into (held with ``flock`` for a whole run).
LOCK_NAME = ".camnet.lock"
#: The manifest of a folder camnet writes into: the files it wrote (relative paths).
MANIFEST_NAME = "camnet-manifest.json"


def _json_dumps(obj: Any) -> str:
    return json.dumps(obj, indent=1, allow_nan=False) + "\n"


class FolderLock:
    """An exclusive, non-blocking ``flock`` on ``FOLDER/.camnet.lock`` (a context manager).

    The holder writes its pid, host and command line into the lock file; a second
    process that tries to take the lock gets InputError at once, naming the holder.
    The kernel releases the lock when the holder exits, even if it is killed, so a
    stale lock file never blocks a later run.

    Parameters
    ----------
    folder : str or Path
        Created if missing.
    what : str
        How messages name the folder (e.g. ``"--out"``).
    """

    def __init__(self, folder: str | Path, what: str = "--out"):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        """Take the lock or raise InputError naming its holder (never waits)."""
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(
                f"{self.what} {self.folder}: cannot create the folder ({exc.strerror})"
            ) from None
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise InputError(f"{self.what} {os_error_message(exc, self.path)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise InputError(
                f"{self.what} {self.folder} is in use by another camnet run ({holder}); "
                "wait for it to finish or choose another folder"
            ) from None
        except OSError as exc:
            os.close(fd)
            raise InputError(f"{self.what} {os_error_message(exc, self.path)}") from None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": _command_line()}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        except OSError:
            pass  # the lock holds even where its note cannot be written (full disk)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _command_line() -> str:
    return " ".join([os.path.basename(sys.argv[0] or "python"), *sys.argv[1:]])[:500]


def _read_holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return f"pid {info['pid']} on {info['host']}: {info['command']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "holder unknown"


class Manifest:
    """The files camnet wrote into a folder: ``FOLDER/camnet-manifest.json``.

    A path is recorded before its file is written, so an interrupted write is still
    listed; ``delete_recorded`` removes the listed files (and nothing else) and the
    folders that held them once empty. Paths are relative to the folder; one outside
    it is never recorded.

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     m = Manifest(d).record(Path(d) / "a.json", Path(d) / "plots" / "map.png")
    ...     _ = (Path(d) / "mine.txt").write_text("the user's")
    ...     _ = atomic_write_text(Path(d) / "a.json", "{}")
    ...     removed = m.delete_recorded()
    ...     removed, sorted(p.name for p in Path(d).iterdir())
    (['a.json'], ['camnet-manifest.json', 'mine.txt'])
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.path = self.folder / MANIFEST_NAME
        self._files: set[str] | None = None

    def exists(self) -> bool:
        return self.path.is_file()

    @property
    def files(self) -> set[str]:
        """The recorded paths, relative to the folder."""
        if self._files is None:
            self._files = set()
            if self.path.is_file():
                try:
                    data = json.loads(self.path.read_text())
                    self._files = {str(p) for p in data["files"]}
                except (OSError, ValueError, KeyError, TypeError):
                    raise InputError(
                        f"{self.path}: not a camnet manifest (corrupt?); remove it and "
                        "choose another folder or clear this one yourself"
                    ) from None
        return self._files

    def _relative(self, path: str | Path) -> str | None:
        p = Path(path)
        p = p if p.is_absolute() else self.folder / p
        try:
            rel = Path(os.path.normpath(p)).relative_to(os.path.normpath(self.folder))
        except ValueError:
            return None
        return None if rel.parts[:1] == ("..",) or rel == Path(".") else rel.as_posix()

    def record(self, *paths: str | Path) -> Manifest:
        """Add ``paths`` (inside the folder) and rewrite the manifest if it changed."""
        new = {r for r in map(self._relative, paths) if r is not None} - self.files
        if new or not self.exists():
            self._files = self.files | new
            self._write()
        return self

    def _write(self) -> None:
        data = {
            "about": "files camnet wrote in this folder; --force deletes these and nothing else",
            "files": sorted(self.files),
        }
        atomic_write_text(self.path, json.dumps(data, indent=1) + "\n")

    def delete_recorded(self) -> list[str]:
        """Delete every recorded file; returns the paths removed. The manifest stays."""
        removed = []
        dirs = set()
        for rel in sorted(self.files):
            p = self.folder / rel
            try:
                if p.is_file() or p.is_symlink():
                    p.unlink()
                    removed.append(rel)
            except OSError as exc:
                raise InputError(f"--force cannot remove {os_error_message(exc, p)}") from None
            dirs.update(d for d in p.parents if self.folder in d.parents)
        for d in sorted(dirs, key=lambda d: len(d.parts), reverse=True):
            with contextlib.suppress(OSError):
                d.rmdir()  # only if empty: a folder holding a user's file stays
        self._files = set()
        self._write()
        return removed


class WorkDir:
    """Paths and paired load/save/exists methods of one output folder.

    Parameters
    ----------
    root : str or Path
        The output folder (created on the first save).
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.manifest = Manifest(self.root)

    def __repr__(self) -> str:
        return f"WorkDir({str(self.root)!r})"

    # -- paths ------------------------------------------------------------------

    @property
    def store_path(self) -> Path:
        return self.root / "camnet.sqlite"

    @property
    def reports_dir(self) -> Path:
        return self.root / "reports"

    @property
    def plots_dir(self) -> Path:
        return self.root / "plots"

    def path(self, name: str) -> Path:
        """Path of one of the JSON files of the layout (e.g. ``"pairs"``)."""
        if name not in _JSON_FILES:
            raise ValueError(f"unknown work-folder file {name!r}; known: {', '.join(_JSON_FILES)}")
        return self.root / f"{name}.json"

    def stage_report_path(self, stage: str) -> Path:
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; known: {', '.join(STAGES)}")
        return self.reports_dir / f"{stage}.json"

    def plot_path(self, name: str) -> Path:
        return self.plots_dir / f"{name}.png"

    @property
    def config_path(self) -> Path:
        return self.root / "config.yaml"

    @property
    def result_path(self) -> Path:
        return self.root / "result.json"

    @property
    def measurements_path(self) -> Path:
        return self.root / "measurements.json"

    @property
    def report_md_path(self) -> Path:
        return self.root / "report.md"

    # -- JSON files -------------------------------------------------------------

    def _write(self, path: Path, data: bytes | str) -> Path:
        """Record ``path`` in the manifest, then write it atomically."""
        self.manifest.record(path)
        if isinstance(data, str):
            return atomic_write_text(path, data)
        return atomic_write_bytes(path, data)

    def save_json(self, name: str, data: Any) -> Path:
        """Write ``OUT/<name>.json`` atomically."""
        return self._write(self.path(name), _json_dumps(data))

    def load_json(self, name: str) -> Any:
        """Read ``OUT/<name>.json``; InputError naming the stage to run if missing."""
        p = self.path(name)
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            stage = _PRODUCED_BY[name]
            raise InputError(
                f"{p} is missing: run the {stage!r} stage first (camnet calibrate runs all)"
            ) from None
        except json.JSONDecodeError as exc:
            raise InputError(f"{p}: not valid JSON ({exc}); rerun with --force") from None

    def json_exists(self, name: str) -> bool:
        return self.path(name).is_file()

    # -- stage reports ----------------------------------------------------------

    def save_stage_report(self, stage: str, report: dict) -> Path:
        """Write ``OUT/reports/<stage>.json`` (wall time, counts, decisions)."""
        return self._write(self.stage_report_path(stage), _json_dumps(report))

    def load_stage_report(self, stage: str) -> dict:
        p = self.stage_report_path(stage)
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            raise InputError(f"{p} is missing: stage {stage!r} has not run") from None

    def stage_report_exists(self, stage: str) -> bool:
        return self.stage_report_path(stage).is_file()

    # -- effective config -------------------------------------------------------

    def save_config(self, config: CamnetConfig) -> Path:
        """Write the effective config as ``OUT/config.yaml``."""
        text = (
            "# Effective camnet config of this run (defaults + config file + --set).\n"
            + yaml.safe_dump(to_mapping(config), sort_keys=False)
        )
        return self._write(self.config_path, text)

    # -- result -----------------------------------------------------------------

    def save_result(self, result: dict) -> Path:
        """Write ``OUT/result.json`` atomically (the caller validates it)."""
        return self._write(self.result_path, _json_dumps(result))

    def load_result(self) -> dict:
        try:
            return json.loads(self.result_path.read_text())
        except FileNotFoundError:
            raise InputError(f"{self.result_path} is missing: run the report stage") from None

    def result_exists(self) -> bool:
        return self.result_path.is_file()

    # -- text outputs -----------------------------------------------------------

    def save_report_md(self, text: str) -> Path:
        return self._write(self.report_md_path, text)

    def load_report_md(self) -> str:
        return self.report_md_path.read_text()

    def report_md_exists(self) -> bool:
        return self.report_md_path.is_file()

    def save_plot(self, name: str, png: bytes) -> Path:
        """Write ``OUT/plots/<name>.png`` atomically."""
        return self._write(self.plot_path(name), png)

    @property
    def colmap_dir(self) -> Path:
        return self.root / "colmap"

    def save_colmap_text(self, name: str, text: str) -> Path:
        """Write ``OUT/colmap/<name>`` (``cameras.txt``, ``images.txt``, ``points3D.txt``)."""
        if name not in COLMAP_FILES:
            raise ValueError(f"unknown COLMAP file {name!r}; known: {', '.join(COLMAP_FILES)}")
        return self._write(self.colmap_dir / name, text)

    # -- clearing ---------------------------------------------------------------

    @property
    def store_paths(self) -> tuple[Path, ...]:
        """The store and SQLite's side files (written by ``pipeline.frontend.store``)."""
        return tuple(Path(str(self.store_path) + s) for s in ("", "-wal", "-shm", "-journal"))

    def output_paths(self) -> tuple[Path, ...]:
        """Every path of the fixed layout (plots by the names ``pipeline.io.plots`` uses)."""
        return (
            *(self.path(name) for name in _JSON_FILES),
            self.config_path,
            self.result_path,
            self.measurements_path,
            self.report_md_path,
            *self.store_paths,
            *(self.stage_report_path(s) for s in STAGES),
            *(self.plot_path(n) for n in _PLOT_NAMES),
            *(self.colmap_dir / n for n in COLMAP_FILES),
        )

    def record_outputs(self, *paths: Path) -> None:
        """Record files written outside this class (the store, measurements.json)."""
        self.manifest.record(*paths)

    def lock(self) -> FolderLock:
        """The exclusive lock of this folder (``with wd.lock(): ...``); see ``FolderLock``."""
        return FolderLock(self.root, "--out")

    def foreign_outputs(self) -> list[Path]:
        """Files at camnet's output paths in a folder camnet did not write (a user's own)."""
        if self.is_camnet_folder():
            return []
        return [p for p in self.output_paths() if p.exists()]

    def clear_outputs(self) -> list[str]:
        """Remove every file camnet recorded in the manifest (``--force``), nothing else.

        A folder of an older camnet (``inputs.json``, no manifest) has its fixed-layout
        files recorded first. Returns the removed paths, relative to the folder.
        """
        if not self.manifest.exists() and self.path("inputs").is_file():
            self.manifest.record(*(p for p in self.output_paths() if p.exists()))
        if not self.manifest.exists():
            return []
        # Written by other modules at paths this class names (a stage run alone records
        # nothing for them); in camnet's own folder they are camnet's.
        self.manifest.record(
            *(p for p in (*self.store_paths, self.measurements_path) if p.exists())
        )
        return self.manifest.delete_recorded()

    def is_camnet_folder(self) -> bool:
        """Whether camnet wrote this folder (its manifest, inputs.json or lock is there)."""
        return (
            self.manifest.exists()
            or self.path("inputs").is_file()
            or (self.root / LOCK_NAME).is_file()
        )


_PRODUCED_BY = {
    "inputs": "calibrate",
    "features": "features",
    "pairs": "matching",
    "two_view": "two_view",
    "edges": "verify",
    "estimate": "estimate",
    "refine": "refine",
}
_JSON_FILES = tuple(_PRODUCED_BY)
#: Names of the plots ``pipeline.io.plots`` writes (``OUT/plots/<name>.png``).
_PLOT_NAMES = ("map", "graph", "errors")
#: The files of the COLMAP text model (``OUT/colmap/``, ``pipeline.io.colmap``).
COLMAP_FILES = ("cameras.txt", "images.txt", "points3D.txt")
