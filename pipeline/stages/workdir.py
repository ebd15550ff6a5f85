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
      result.json        the result (data_schema/result.schema.json)
      report.md          tables per camera and per edge, errors vs truth when known
      plots/*.png        top-down map, measurement graph, error per camera
      reports/<stage>.json  per stage: wall time, counts, decisions

Every file is written atomically: to a temporary file in the same folder, flushed and
fsynced, then renamed over the target, so an interrupted run never leaves a torn file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import yaml

from pipeline.config import CamnetConfig, to_mapping
from pipeline.errors import InputError
from pipeline.io.results import atomic_write_bytes

__all__ = ["STAGES", "WorkDir"]

#: Stage names in run order; each has ``OUT/reports/<name>.json``.
STAGES = ("features", "matching", "two_view", "verify", "estimate", "report")


def _write_bytes(path: Path, data: bytes) -> Path:
    """``pipeline.io.results.atomic_write_bytes``, creating the folder (``reports/`` ...)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, data)


def _write_text(path: Path, text: str) -> Path:
    return _write_bytes(path, text.encode("utf-8"))


def _json_dumps(obj: Any) -> str:
    return json.dumps(obj, indent=1, allow_nan=False) + "\n"


class WorkDir:
    """Paths and paired load/save/exists methods of one output folder.

    Parameters
    ----------
    root : str or Path
        The output folder (created on the first save).
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)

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

    def save_json(self, name: str, data: Any) -> Path:
        """Write ``OUT/<name>.json`` atomically."""
        return _write_text(self.path(name), _json_dumps(data))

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
        return _write_text(self.stage_report_path(stage), _json_dumps(report))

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
        return _write_text(self.config_path, text)

    # -- result -----------------------------------------------------------------

    def save_result(self, result: dict) -> Path:
        """Write ``OUT/result.json`` atomically (the caller validates it)."""
        return _write_text(self.result_path, _json_dumps(result))

    def load_result(self) -> dict:
        try:
            return json.loads(self.result_path.read_text())
        except FileNotFoundError:
            raise InputError(f"{self.result_path} is missing: run the report stage") from None

    def result_exists(self) -> bool:
        return self.result_path.is_file()

    # -- text outputs -----------------------------------------------------------

    def save_report_md(self, text: str) -> Path:
        return _write_text(self.report_md_path, text)

    def load_report_md(self) -> str:
        return self.report_md_path.read_text()

    def report_md_exists(self) -> bool:
        return self.report_md_path.is_file()

    def save_plot(self, name: str, png: bytes) -> Path:
        """Write ``OUT/plots/<name>.png`` atomically."""
        return _write_bytes(self.plot_path(name), png)

    # -- clearing ---------------------------------------------------------------

    def clear_outputs(self) -> None:
        """Remove every file this class owns (``--force``); the folder itself stays."""
        for name in _JSON_FILES:
            self.path(name).unlink(missing_ok=True)
        for p in (self.config_path, self.result_path, self.measurements_path, self.report_md_path):
            p.unlink(missing_ok=True)
        for suffix in ("", "-wal", "-shm", "-journal"):
            Path(str(self.store_path) + suffix).unlink(missing_ok=True)
        for d in (self.reports_dir, self.plots_dir):
            if d.is_dir():
                for p in d.iterdir():
                    if p.suffix in (".json", ".png", ".tmp"):
                        p.unlink()

    def is_camnet_folder(self) -> bool:
        """Whether the folder looks like one this class wrote (has inputs.json)."""
        return self.path("inputs").is_file()


_PRODUCED_BY = {
    "inputs": "calibrate",
    "features": "features",
    "pairs": "matching",
    "two_view": "two_view",
    "edges": "verify",
    "estimate": "estimate",
}
_JSON_FILES = tuple(_PRODUCED_BY)
