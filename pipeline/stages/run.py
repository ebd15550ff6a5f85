"""Run order of ``camnet calibrate``, and the pattern every stage follows.

Stages, in order (``pipeline.stages.workdir.STAGES``)::

    features -> matching -> two_view -> verify -> estimate -> refine -> report

``run_calibrate`` reads and validates the inputs once (the cameras file is parsed here
and the ``CameraSet`` passed on; the ground truth too), records them in
``OUT/inputs.json`` (:class:`~pipeline.stages.records.RunInputs`) with the effective
config, and calls the stages in order, handing each one its own config section and the
records it reads. Nothing is re-read from the work folder within a run. The expensive
results (features, matches, two-view geometry) live in the SQLite store
(``pipeline/frontend/store.py``), keyed by image content and settings, so rerunning after
an interruption recomputes only what is missing.

The stage pattern
-----------------
A stage is a function in its own module ``pipeline/stages/<stage>.py``::

    def run_<stage>(workdir, config.<section>, *records_it_reads, **borrowed) -> <Stage>Output

- it receives its own config section (``config.features`` ...); a value it borrows
  from another section is a named keyword (``min_inliers=config.verify.min_inliers``),
  so the signature lists everything the stage reads;
- it returns a frozen record defined in ``pipeline/stages/records.py`` and writes it
  with ``pipeline.io.work_files.save_work_file`` (validated against its schema), plus
  ``OUT/reports/<stage>.json`` through ``finish_stage`` (wall and CPU time, counts,
  decisions); it logs one INFO summary;
- a later stage takes that record as an argument; a test or a rerun of one stage loads
  it with ``load_work_file(workdir, "<file>")``.

To add a stage (``refine`` after ``estimate`` was added this way): (1) a frozen ``RefineOutput`` in
``records.py``; (2) ``refine_to_json`` / ``refine_from_json`` in ``pipeline/io/work_files.py``
and an entry in its ``WORK_FILES``; (3) ``data_schema/work_refine.schema.json`` and an
example in ``data_schema/examples/``; (4) ``"refine"`` in ``workdir.STAGES`` and the
file in ``workdir._PRODUCED_BY``; (5) ``pipeline/stages/refine.py`` with
``run_refine(workdir, config.refine, cameras, estimate, ...) -> RefineOutput``; (6) one
call below, in order, and its record handed to ``run_report`` if the result shows it;
(7) a case in ``tests/pipeline/test_io_work_files.py`` (round trip, schema of a real run).
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline import __version__
from pipeline.config import CamnetConfig
from pipeline.errors import DegenerateInputError, InputError
from pipeline.frontend.executor import Executor
from pipeline.io.cameras import load_cameras
from pipeline.io.report import load_truth_file
from pipeline.io.results import result_to_json
from pipeline.io.work_files import load_work_file, save_work_file
from pipeline.stages.estimate import run_estimate
from pipeline.stages.features import run_features
from pipeline.stages.matching import run_matching
from pipeline.stages.records import RunInputs
from pipeline.stages.refine import run_refine
from pipeline.stages.report import run_report
from pipeline.stages.two_view import run_two_view
from pipeline.stages.verify import run_verify
from pipeline.stages.workdir import STAGES, WorkDir

__all__ = [
    "CalibrationRun",
    "run_calibrate",
    "run_stage",
]


logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CalibrationRun:
    """What ``run_calibrate`` did.

    Attributes
    ----------
    workdir : WorkDir
    result : dict
        The content of ``OUT/result.json`` (``result_to_json`` of the report's
        ``YawResult``).
    stage_seconds : dict of str to float
        Wall time per stage.
    """

    workdir: WorkDir
    result: dict
    stage_seconds: dict


def run_calibrate(
    dataset_dir: str | Path,
    out: str | Path,
    config: CamnetConfig,
    *,
    cameras: str | Path | None = None,
    ground_truth: str | Path | None = None,
    force: bool = False,
    executor: Executor | None = None,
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
    executor : Executor, optional
        Runs the features, matching and two-view tasks
        (``pipeline.frontend.executor``); default: each stage's local threads.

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
    truth = load_truth_file(ground_truth) if ground_truth is not None else None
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
        return _run_locked(
            wd, dataset_dir, cameras, cam_set, ground_truth, truth, config, force, executor
        )


def _run_locked(wd, dataset_dir, cameras, cam_set, ground_truth, truth, config, force, executor):
    if force:
        wd.clear_outputs()  # only what camnet recorded in its manifest
    wd.root.mkdir(parents=True, exist_ok=True)
    wd.record_outputs(*wd.store_paths, wd.measurements_path)
    inputs = RunInputs(
        dataset_dir=str(dataset_dir.resolve()),
        cameras=str(cameras.resolve()),
        ground_truth=None if ground_truth is None else str(Path(ground_truth).resolve()),
        num_cameras=len(cam_set.cameras),
        camnet_version=__version__,
    )
    save_work_file(wd, inputs)
    wd.save_config(config)
    clock = _StageClock()
    with clock("features"):
        features = run_features(wd, config.features, cam_set, executor=executor)
    with clock("matching"):
        pairs = run_matching(
            wd,
            config.matching,
            features,
            cam_set,
            min_inliers=config.verify.min_inliers,
            executor=executor,
        )
    with clock("two_view"):
        two_view = run_two_view(
            wd,
            config.two_view,
            cam_set,
            features,
            pairs,
            matching=config.matching,
            min_inliers=config.verify.min_inliers,
            executor=executor,
        )
    with clock("verify"):
        edges = run_verify(wd, config.verify, cam_set, two_view)
    with clock("estimate"):
        estimate = run_estimate(
            wd,
            config.so2,
            cam_set,
            features,
            edges,
            verify=config.verify,
            route=config.two_view.route,
        )
    with clock("refine"):
        refine = run_refine(
            wd, config.refine, cam_set, features, pairs, two_view, estimate, config.matching,
            focal_sigma_default_rel=config.two_view.focal_sigma_percent / 100.0,
        )  # fmt: skip
    with clock("report"):
        result = run_report(
            wd,
            config.report,
            inputs,
            features,
            edges,
            estimate,
            refine=refine,
            truth=truth,
            run_config=config,
            timing_s=dict(clock.timing_s),
        )
    result_json = result_to_json(result)
    if not any(c.status == "estimated" for c in result.cameras) or not result.edges:
        raise DegenerateInputError(
            f"no pair of the {len(cam_set.cameras)} images could be matched and verified, "
            f"so no yaw could be estimated; see {wd.report_md_path} for each pair's reason"
        )
    seconds = {k: v for k, v in clock.timing_s.items() if not k.endswith(".cpu")}
    return CalibrationRun(wd, result_json, seconds)


def run_stage(workdir: WorkDir, stage: str, config: CamnetConfig):
    """Run one stage on an existing work folder, its inputs loaded from the folder.

    For reruns and tests: the cameras file named in ``OUT/inputs.json`` is read once
    and the records the stage reads are loaded (``load_work_file``); the ground truth
    too for ``report``. Returns the stage's record.
    """
    inputs = load_work_file(workdir, "inputs")
    cam_set = load_cameras(inputs.cameras)

    def rec(name):
        return load_work_file(workdir, name)

    if stage == "features":
        return run_features(workdir, config.features, cam_set)
    if stage == "matching":
        return run_matching(
            workdir,
            config.matching,
            rec("features"),
            cam_set,
            min_inliers=config.verify.min_inliers,
        )
    if stage == "two_view":
        return run_two_view(
            workdir,
            config.two_view,
            cam_set,
            rec("features"),
            rec("pairs"),
            matching=config.matching,
            min_inliers=config.verify.min_inliers,
        )
    if stage == "verify":
        return run_verify(workdir, config.verify, cam_set, rec("two_view"))
    if stage == "estimate":
        return run_estimate(
            workdir,
            config.so2,
            cam_set,
            rec("features"),
            rec("edges"),
            verify=config.verify,
            route=config.two_view.route,
        )
    if stage == "refine":
        return run_refine(
            workdir,
            config.refine,
            cam_set,
            rec("features"),
            rec("pairs"),
            rec("two_view"),
            rec("estimate"),
            config.matching,
            focal_sigma_default_rel=config.two_view.focal_sigma_percent / 100.0,
        )
    if stage == "report":
        truth = load_truth_file(inputs.ground_truth) if inputs.ground_truth else None
        return run_report(
            workdir,
            config.report,
            inputs,
            rec("features"),
            rec("edges"),
            rec("estimate"),
            refine=rec("refine") if workdir.json_exists("refine") else None,
            truth=truth,
            run_config=config,
        )
    raise ValueError(f"unknown stage {stage!r}; known: {', '.join(STAGES)}")


class _StageClock:
    """Wall and CPU seconds per stage (``timing_s``: ``<stage>`` and ``<stage>.cpu``)."""

    def __init__(self):
        self.timing_s: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, stage: str):
        t0, c0 = time.perf_counter(), time.process_time()
        yield
        self.timing_s[stage] = time.perf_counter() - t0
        self.timing_s[f"{stage}.cpu"] = time.process_time() - c0
