"""Run order of ``camnet calibrate``: one ``run_<stage>(workdir, config)`` per stage.

Stages, in order (``pipeline.stages.workdir.STAGES``)::

    features -> matching -> two_view -> verify -> estimate -> report

Each stage reads what the previous ones wrote into the work folder (through
``WorkDir``), writes its own outputs atomically, and writes ``OUT/reports/<stage>.json``
with its wall time, counts and decisions; it logs one INFO summary and shows a tqdm
progress bar (on a terminal). The expensive results (features, matches, two-view
geometry) live in the SQLite store (``pipeline/frontend/store.py``), keyed by image content and
settings, so rerunning after an interruption recomputes only what is missing.

``run_calibrate`` validates the inputs, records them in ``OUT/inputs.json`` with the
effective config, and runs every stage.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline import __version__
from pipeline.config import CamnetConfig
from pipeline.errors import DegenerateInputError, InputError
from pipeline.io.cameras import load_cameras
from pipeline.stages.estimate import run_estimate
from pipeline.stages.features import run_features
from pipeline.stages.matching import run_matching
from pipeline.stages.report import run_report
from pipeline.stages.two_view import run_two_view
from pipeline.stages.verify import run_verify
from pipeline.stages.workdir import STAGES, WorkDir

__all__ = [
    "CalibrationRun",
    "run_calibrate",
]


logger = logging.getLogger(__name__)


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
        from pipeline.io.report import load_truth_file

        load_truth_file(ground_truth)  # validate up front
    wd = WorkDir(out)
    if wd.root.exists() and not wd.root.is_dir():
        raise InputError(f"--out {wd.root} exists and is not a folder")
    if wd.root.is_dir() and any(wd.root.iterdir()) and not wd.is_camnet_folder() and not force:
        raise InputError(
            f"--out {wd.root} is not empty and not a camnet output folder; "
            "choose another folder or pass --force"
        )
    if force and wd.foreign_outputs():
        first = wd.foreign_outputs()[0].relative_to(wd.root)
        raise InputError(
            f"--out {wd.root} holds {first}, which camnet did not write; --force would "
            "overwrite it: move it or choose another folder"
        )
    with wd.lock():  # a second run on this folder refuses at once, naming this one
        return _run_locked(wd, dataset_dir, cameras, cam_set, ground_truth, config, force)


def _run_locked(wd, dataset_dir, cameras, cam_set, ground_truth, config, force):
    if force:
        wd.clear_outputs()  # only what camnet recorded in its manifest
    wd.record_outputs(*wd.store_paths, wd.measurements_path)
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
