"""The run of ``camnet estimate``: a measurements file to a result file.

Read and check everything before any work (the output path, the measurements, the
ground truth), estimate every component (``pipeline.so2.estimate.estimate_network``),
build the result with the builder ``camnet calibrate`` uses too
(``pipeline.io.result_builder.build_result_columns``: the cameras and edges as
columns, no Python object per record) and write it atomically. ``edges=False``
(``--no-edges``) leaves the per-edge records out of the result.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from pipeline.config import CamnetConfig
from pipeline.errors import InputError
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io.columnar import write_result_npz
from pipeline.io.measurements import load_measurements
from pipeline.io.result_builder import build_result_columns
from pipeline.io.results import YawResult, write_result

__all__ = [
    "estimate_file",
]

logger = logging.getLogger(__name__)


def check_result_path(out: Path, force: bool, suffixes: tuple[str, ...] = (".json",)) -> None:
    """One-line InputError unless ``out`` is a writable result path with one of ``suffixes``."""
    if out.suffix.lower() not in suffixes:
        kinds = " or ".join(suffixes)
        raise InputError(f"--out {out}: the result is a {kinds} file")
    if out.is_dir():
        raise InputError(f"--out {out}: is a folder; give the result file's path")
    if out.exists() and not force:
        raise InputError(f"--out {out}: exists; use --force to overwrite it")
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"--out {out}: {parent} is not a folder")


def _check_truth(truth_rad: dict[str, float], graph: MeasurementGraph, source: str) -> list[str]:
    """Every camera needs a true yaw; extra truth cameras are noted, not refused."""
    missing = [c for c in graph.camera_ids if c not in truth_rad]
    if missing:
        shown = ", ".join(missing[:5]) + (
            f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        )
        raise InputError(
            f"{source}: no true yaw for {len(missing)} of the {graph.num_cameras} cameras: {shown}"
        )
    extra = len(truth_rad) - graph.num_cameras
    if extra > 0:
        return [f"{source}: {extra} camera(s) of the ground truth are not in the measurements"]
    return []


def estimate_file(
    measurements: str | Path,
    out: str | Path,
    *,
    config: CamnetConfig | None = None,
    anchor: str | None = None,
    ground_truth: str | Path | None = None,
    force: bool = False,
    edges: bool = True,
) -> YawResult:
    """Read, check, estimate and write: the whole ``camnet estimate`` (without printing).

    Parameters
    ----------
    measurements : path
        ``.json`` (``data_schema/measurements.schema.json``), ``.csv`` or ``.npz``.
    out : path
        The result file (``.json``, or ``.npz``: ``data_schema/columnar.md``); refused
        if it exists, unless ``force``.
    config : CamnetConfig, optional
        Effective config (defaults if None); ``so2`` selects the estimator.
    anchor : str, optional
        Anchor camera id (overrides the file's).
    ground_truth : path, optional
        True yaws (``truth_yaws`` or ``ground_truth`` schema) for errors and metrics.
    force : bool
    edges : bool
        False writes the result without its per-edge records (``edges_omitted``; the
        metrics and components still cover every edge): ``camnet estimate --no-edges``.

    Returns
    -------
    YawResult
        What was written to ``out``; its cameras and edges are
        :class:`~pipeline.io.results.CameraColumns` / ``EdgeColumns`` (sequences of
        records held as arrays).

    Raises
    ------
    CamnetError
        Any bad input, before the estimation starts.
    """
    t_start = time.perf_counter()
    config = config or CamnetConfig()
    out = Path(out)
    check_result_path(out, force, (".json", ".npz"))
    for flag, path in (("MEASUREMENTS", measurements), ("--ground-truth", ground_truth)):
        if path is not None and Path(path).exists() and out.exists():
            if out.resolve() == Path(path).resolve():
                raise InputError(f"--out {out}: is the {flag} file; write the result elsewhere")
    t0 = time.perf_counter()
    graph, build_info = load_measurements(measurements, config.measurements, anchor=anchor)
    truth = None
    notes: list[str] = []
    if ground_truth is not None:
        from pipeline.io.truth_yaws import load_truth

        truth = load_truth(ground_truth)
        notes += _check_truth(truth.yaw_rad_by_id, graph, str(ground_truth))
    if not edges:
        notes.append(
            f"the {graph.num_edges} per-edge records (k, residuals) are left out of this "
            "result on request (camnet estimate --no-edges)"
        )
    timing = {"read": time.perf_counter() - t0}

    t0 = time.perf_counter()  # the import counts: numba and scipy load with so2
    from pipeline.so2.estimate import estimate_network

    estimate = estimate_network(graph, config.so2)
    timing["estimate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    result = build_result_columns(
        graph,
        estimate,
        config,
        edges=edges,
        build_info=build_info,
        truth_rad_by_id=truth.yaw_rad_by_id if truth else None,
        noise_sigma_rad=truth.noise_sigma_rad if truth else None,
        timing_s=timing,
        notes=notes,
        input_path=str(measurements),
        ground_truth_path=str(ground_truth) if ground_truth is not None else None,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    # "total" covers reading, checking, estimating and building, not the write itself.
    result = dataclasses.replace(
        result,
        timing_s={
            **result.timing_s,
            "build_result": time.perf_counter() - t0,
            "total": time.perf_counter() - t_start,
        },
    )
    t0 = time.perf_counter()
    if out.suffix.lower() == ".npz":
        write_result_npz(out, result)
    else:
        write_result(out, result)
    logger.info("estimate: wrote %s in %.3f s", out, time.perf_counter() - t0)
    logger.info(
        "estimate: %d cameras, %d edges, %d component(s), %s in %.3f s; wrote %s",
        graph.num_cameras,
        graph.num_edges,
        len(result.components),
        config.so2.method,
        time.perf_counter() - t_start,
        out,
    )
    return result
