"""``camnet estimate``: yaws of a camera network from relative yaw measurements.

::

    camnet estimate MEASUREMENTS(.json|.csv) --out RESULT.json
        [--method {minimal-cycles,tree,fl,spectral}] [--tree {bfs,comb,max-weight}]
        [--anchor ID] [--config YAML] [--set section.key=value ...]
        [--ground-truth TRUTH(.yaml|.json)] [--force] [--max-rows N]

Everything is checked before any work: the config and overrides, the output path
(an existing ``--out`` is refused without ``--force``), the measurements (schema and
values: unknown ids, self-loops, NaN, degrees, weights, empty graph) and the ground
truth. ``--method`` and ``--tree`` set ``so2.method`` and ``so2.tree`` (the config's
own names; giving both a flag and a different ``--set`` for one key is an error).

The estimate covers every connected component, each with its own anchor (the given
anchor for its component, the first camera of each other one); the result
(``data_schema/result.schema.json``) is written atomically and a short table and
summary are printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import time
import typing
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.config import CamnetConfig, SO2Config, load_config, to_mapping
from pipeline.errors import ConfigError, InputError
from pipeline.geometry.angles import wrap
from pipeline.graph.build import GraphBuildInfo
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io.measurements import load_measurements
from pipeline.io.results import (
    CameraResult,
    ComponentSummary,
    EdgeResult,
    ResultMetrics,
    YawResult,
    write_result,
)
from pipeline.so2.types import NetworkEstimate

__all__ = [
    "add_parser",
    "build_result",
    "format_report",
    "main",
    "resolve_config",
    "run_estimate",
    "truth_errors",
]

logger = logging.getLogger(__name__)

_HINTS = typing.get_type_hints(SO2Config)
METHODS = typing.get_args(_HINTS["method"])
TREES = typing.get_args(_HINTS["tree"])


# --- configuration and checks before work ----------------------------------------------


def resolve_config(
    config_path: str | Path | None = None,
    overrides: typing.Sequence[str] = (),
    *,
    method: str | None = None,
    tree: str | None = None,
) -> CamnetConfig:
    """Defaults, ``--config``, ``--set``, then ``--method``/``--tree`` (as ``so2.*``).

    Raises
    ------
    ConfigError
        A bad file or override, or a flag that contradicts a ``--set`` of the same key.
    """
    extra = []
    for flag, key, value in (("--method", "method", method), ("--tree", "tree", tree)):
        if value is None:
            continue
        for item in overrides:
            path, _, given = item.partition("=")
            if path.strip() == f"so2.{key}" and given.strip() != value:
                raise ConfigError(f"{flag} {value} contradicts --set {item}; give so2.{key} once")
        extra.append(f"so2.{key}={value}")
    return load_config(config_path, [*overrides, *extra])


def _check_out(out: Path, force: bool) -> None:
    if out.suffix.lower() not in (".json", ".npz"):
        raise InputError(f"--out {out}: the result is a .json file (or .npz, columnar)")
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


# --- errors against ground truth -------------------------------------------------------


def truth_errors(
    graph: MeasurementGraph, estimate: NetworkEstimate, truth_rad_by_id: dict[str, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, ResultMetrics]:
    """Per-camera errors against ground truth, per component with its own anchor.

    Parameters
    ----------
    graph : MeasurementGraph
    estimate : NetworkEstimate
        ``yaw_rad`` relative to each component's anchor (NaN if not connected).
    truth_rad_by_id : dict
        True yaw (rad) of every camera of ``graph``.

    Returns
    -------
    true_rel_rad : (N,) float64
        ``wrap(theta_v - theta_anchor(v))``: truth with the component anchor at 0.
    err_anchored_rad, err_aligned_rad : (N,) float64
        ``wrap(theta_hat_v - true_rel_v)``, and the same after removing the component's
        circular-mean offset (CONVENTIONS.md, "Errors against ground truth"); NaN for
        cameras that are not estimated.
    metrics : ResultMetrics
        ``W_rad2`` (paper eq. 3, over the estimated cameras, anchors included with
        their zero error) and RMS/max of both errors in degrees.

    Examples
    --------
    >>> from pipeline.graph.measurement_graph import MeasurementGraph
    >>> g = MeasurementGraph(("a", "b", "c"), np.array([0, 1], np.int32),
    ...     np.array([1, 2], np.int32), np.zeros(2), np.ones(2))
    >>> est = NetworkEstimate(yaw_rad=np.array([0.0, 0.1, 0.3]), yaw_std_rad=None,
    ...     component=np.zeros(3, np.int32), status=("estimated",) * 3,
    ...     component_anchor=np.array([0]), k=np.zeros(2, np.int64),
    ...     residual_rad=np.zeros(2), method="tree", infos=(), timing_s={})
    >>> t, ea, eb, m = truth_errors(g, est, {"a": 1.0, "b": 1.0, "c": 1.2})
    >>> np.round(np.rad2deg(ea), 4).tolist()   # errors 0, 0.1, 0.1 rad
    [0.0, 5.7296, 5.7296]
    >>> round(m.W_rad2, 6)                     # (0 + 0.01 + 0.01) / 3
    0.006667
    """
    n = graph.num_cameras
    truth = np.array([truth_rad_by_id[c] for c in graph.camera_ids], dtype=np.float64)
    comp = np.asarray(estimate.component, dtype=np.int64)
    anchors = np.asarray(estimate.component_anchor, dtype=np.int64)
    true_rel = wrap(truth - truth[anchors[comp]])
    estimated = np.array([s == "estimated" for s in estimate.status], dtype=bool)
    err = np.full(n, np.nan)
    err[estimated] = wrap(estimate.yaw_rad[estimated] - true_rel[estimated])
    aligned = np.full(n, np.nan)
    if estimated.any():
        c_est = comp[estimated]
        sin_sum = np.bincount(c_est, np.sin(err[estimated]), minlength=anchors.size)
        cos_sum = np.bincount(c_est, np.cos(err[estimated]), minlength=anchors.size)
        offset = np.arctan2(sin_sum, cos_sum)
        aligned[estimated] = wrap(err[estimated] - offset[c_est])
    e = err[estimated]
    a = aligned[estimated]
    if e.size:
        metrics = ResultMetrics(
            W_rad2=float(np.mean(e**2)),
            yaw_rms_anchored_deg=float(np.rad2deg(np.sqrt(np.mean(e**2)))),
            yaw_max_anchored_deg=float(np.rad2deg(np.max(np.abs(e)))),
            yaw_rms_aligned_deg=float(np.rad2deg(np.sqrt(np.mean(a**2)))),
            yaw_max_aligned_deg=float(np.rad2deg(np.max(np.abs(a)))),
            num_compared=int(e.size),
        )
    else:
        metrics = ResultMetrics(num_compared=0)
    return true_rel, err, aligned, metrics


def k_and_theory_metrics(
    graph: MeasurementGraph,
    estimate: NetworkEstimate,
    true_rel_rad: np.ndarray,
    noise_sigma_rad: float | None = None,
    k_hat: np.ndarray | None = None,
) -> tuple[dict, list[str]]:
    """e_K, the K-class check and the theory value E[W] against ground truth.

    Parameters
    ----------
    graph : MeasurementGraph
    estimate : NetworkEstimate
    true_rel_rad : (N,) float64
        Truth with each component's anchor at 0 (from :func:`truth_errors`).
    noise_sigma_rad : float, optional
        Noise standard deviation of a measurement of weight 1 (weights are inverse
        variances up to this scale), for ``theory_W_rad2``.
    k_hat : (M,) int, optional
        The edges' integer lift; default ``estimate.k``.

    Returns
    -------
    metrics : dict
        ``e_K`` (CONVENTIONS.md, ``K_bar = q(A theta_bar + eps)`` with the noise implied
        by the truth, ``eps = wrap(eta - A theta_bar)``), ``e_K_aligned`` and
        ``k_class_correct`` (per component, :mod:`pipeline.so2.metrics`), and
        ``theory_W_rad2`` = ``sigma^2 / N sum_v R_v,anchor(v)`` (Sec. 5.3) over the
        estimated cameras, ``R`` the effective resistance with resistors ``1 / w_e``,
        read off the step C standard deviations (``R_v = yaw_std_v^2``); with unit
        weights this is the paper's value.
    notes : list of str
        Why a figure could not be computed.
    """
    from pipeline.graph.arrays import subgraph
    from pipeline.so2.metrics import e_k, e_k_aligned, k_bar, k_class_equal

    out: dict = {}
    notes: list[str] = []
    if graph.num_edges:
        eps = wrap(graph.eta_rad - (true_rel_rad[graph.source] - true_rel_rad[graph.target]))
        kb = k_bar(graph, true_rel_rad, eps)
        k_hat = np.asarray(estimate.k if k_hat is None else k_hat, dtype=np.int64)
        out["e_K"] = e_k(k_hat, kb)
        comp = np.asarray(estimate.component, dtype=np.int64)
        sq_sum, class_ok = 0.0, True
        for c, anchor in enumerate(np.asarray(estimate.component_anchor).tolist()):
            nodes = np.flatnonzero(comp == c)
            if nodes.size < 2:
                continue
            sub, _, emap = subgraph(graph, nodes, int(anchor))
            aligned, _ = e_k_aligned(sub, k_hat[emap], kb[emap])
            sq_sum += aligned * emap.size
            class_ok = class_ok and k_class_equal(sub, k_hat[emap], kb[emap])
        out["e_K_aligned"] = sq_sum / graph.num_edges
        out["k_class_correct"] = bool(class_ok)
    if noise_sigma_rad is not None:
        estimated = np.array([s == "estimated" for s in estimate.status], dtype=bool)
        if estimate.yaw_std_rad is None:
            notes.append("theory E[W] not computed: no yaw standard deviations (so2.yaw_std)")
        elif estimated.any():
            # yaw_std^2 = diag of the anchored weighted Laplacian's inverse = R_v,anchor
            # with resistances 1/w_e; a weight-w measurement has variance sigma^2 / w.
            r = np.asarray(estimate.yaw_std_rad, dtype=np.float64)[estimated] ** 2
            out["theory_W_rad2"] = float(noise_sigma_rad**2 * np.sum(r) / r.size)
            out["noise_sigma_rad"] = float(noise_sigma_rad)
    return out, notes


# --- building the result ---------------------------------------------------------------


def _opt(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _consistent_k(graph: MeasurementGraph, estimate: NetworkEstimate, res: np.ndarray):
    """The integer lift with ``yaw_s - yaw_t - eta - 2 pi k = residual`` (schema's ``k``).

    Deviation: ``k`` is recomputed from the written yaws and residuals instead of taken
    from ``estimate.k``, so that the file is consistent whatever the estimator's lift
    convention; a disagreement is logged as a warning (it means the estimator's ``k``
    does not satisfy its documented identity).
    """
    yaw = np.nan_to_num(np.asarray(estimate.yaw_rad, dtype=np.float64))
    s, t = graph.source, graph.target
    lift = (yaw[s] - yaw[t] - graph.eta_rad - res) / (2 * np.pi)
    k = np.rint(lift).astype(np.int64)
    given = np.asarray(estimate.k, dtype=np.int64)
    bad = np.flatnonzero(k != given)
    if bad.size:
        logger.warning(
            "the estimator's k disagrees with yaw_s - yaw_t - eta - 2 pi k = residual on "
            "%d of %d edges (first: edge %d, k %d instead of %d); writing the consistent k",
            bad.size,
            k.size,
            int(bad[0]),
            int(given[bad[0]]),
            int(k[bad[0]]),
        )
    return k


def build_result(
    graph: MeasurementGraph,
    estimate: NetworkEstimate,
    config: CamnetConfig,
    *,
    build_info: GraphBuildInfo | None = None,
    truth_rad_by_id: dict[str, float] | None = None,
    noise_sigma_rad: float | None = None,
    timing_s: dict[str, float] | None = None,
    notes: typing.Sequence[str] = (),
    input_path: str | None = None,
    ground_truth_path: str | None = None,
) -> YawResult:
    """The :class:`~pipeline.io.results.YawResult` of an estimate (what is written).

    Parameters
    ----------
    graph : MeasurementGraph
    estimate : NetworkEstimate
        From :func:`pipeline.so2.estimate.estimate_network`.
    config : CamnetConfig
        The effective config (written into the result).
    build_info : GraphBuildInfo, optional
        Its notes (merged edges, isolated cameras) go into ``notes``.
    truth_rad_by_id : dict, optional
        True yaws (rad) by id: adds per-camera truth/errors and the metrics against it.
    noise_sigma_rad : float, optional
        Noise standard deviation of the truth, for the theory value E[W].
    timing_s, notes, input_path, ground_truth_path : optional
        Stage times (``estimate.timing_s`` is added with an ``so2.`` prefix), extra
        notes, and the paths recorded in the result.
    """
    ids = graph.camera_ids
    comp = np.asarray(estimate.component, dtype=np.int64)
    anchors = np.asarray(estimate.component_anchor, dtype=np.int64)
    num_comp = int(anchors.size)
    edge_comp = comp[graph.source]
    cams_per = np.bincount(comp, minlength=num_comp)
    edges_per = np.bincount(edge_comp, minlength=num_comp)

    truth = truth_rad_by_id is not None
    if truth:
        true_rel, err, aligned, truth_metrics = truth_errors(graph, estimate, truth_rad_by_id)
    # Per-component variance factors (infos: one per component with >= 2 cameras).
    multi = [c for c in range(num_comp) if cams_per[c] > 1]
    vf = np.full(num_comp, np.nan)
    for c, info in zip(multi, estimate.infos, strict=False):
        if info.variance_factor is not None:
            vf[c] = info.variance_factor
    std = estimate.yaw_std_rad
    if std is not None:
        std = np.asarray(std, dtype=np.float64)
        if config.measurements.weight_scale == "relative":
            # Deviation: weights are inverse variances only up to a common scale here,
            # so the sigmas get the a posteriori unit-weight variance (NaN on a tree).
            std = std * np.sqrt(vf[comp])
    cameras = []
    yaw = estimate.yaw_rad.tolist()
    for v in range(graph.num_cameras):
        status = estimate.status[v]
        est_ok = status == "estimated"
        reason = None
        if status == "not_connected":
            reason = "no measurement edge touches this camera"
        cameras.append(
            CameraResult(
                id=ids[v],
                yaw_rad=yaw[v] if est_ok else None,
                component=int(comp[v]),
                status=status,
                reason=reason,
                yaw_sigma_deg=(_opt(np.rad2deg(std[v])) if (std is not None and est_ok) else None),
                true_yaw_rad=float(true_rel[v]) if truth else None,
                yaw_error_anchored_deg=_opt(np.rad2deg(err[v])) if truth else None,
                yaw_error_aligned_deg=_opt(np.rad2deg(aligned[v])) if truth else None,
            )
        )
    res = np.asarray(estimate.residual_rad, dtype=np.float64)
    k_arr = _consistent_k(graph, estimate, res)
    k = k_arr.tolist()
    edges = tuple(
        EdgeResult(
            source=ids[s],
            target=ids[t],
            eta_rad=e,
            k=int(kk),
            residual_rad=r,
            weight=w,
            component=c,
        )
        for s, t, e, kk, r, w, c in zip(
            graph.source.tolist(),
            graph.target.tolist(),
            graph.eta_rad.tolist(),
            k,
            res.tolist(),
            graph.weight.tolist(),
            edge_comp.tolist(),
            strict=True,
        )
    )
    components = []
    for c in range(num_comp):
        num_cycles = int(edges_per[c] - cams_per[c] + 1) if cams_per[c] > 1 else 0
        components.append(
            ComponentSummary(
                id=c,
                anchor=ids[int(anchors[c])],
                num_cameras=int(cams_per[c]),
                num_edges=int(edges_per[c]),
                num_cycles=num_cycles,
                variance_factor=_opt(vf[c]),
            )
        )
    finite = res[np.isfinite(res)]
    metrics = ResultMetrics(
        residual_rms_deg=float(np.rad2deg(np.sqrt(np.mean(finite**2)))) if finite.size else None,
        residual_max_deg=float(np.rad2deg(np.max(np.abs(finite)))) if finite.size else None,
    )
    all_notes = [str(n) for n in (build_info.notes if build_info else ())]
    if truth:
        k_metrics, k_notes = k_and_theory_metrics(
            graph, estimate, true_rel, noise_sigma_rad, k_hat=k_arr
        )
        all_notes += k_notes
        metrics = dataclasses.replace(
            truth_metrics,
            residual_rms_deg=metrics.residual_rms_deg,
            residual_max_deg=metrics.residual_max_deg,
            **k_metrics,
        )
    if len(multi) > 1 or num_comp > len(multi):
        isolated = num_comp - len(multi)
        all_notes.append(
            f"{num_comp} connected components ({len(multi)} with edges"
            + (f", {isolated} isolated camera(s)" if isolated else "")
            + "), each with its own anchor: yaws of different components are not comparable"
        )
    all_notes.extend(notes)
    timing = dict(timing_s or {})
    for key, value in estimate.timing_s.items():
        timing[f"so2.{key}"] = float(value)
    return YawResult(
        method=config.so2.method,
        tree=config.so2.tree,
        anchor=ids[graph.anchor],
        cameras=tuple(cameras),
        edges=edges,
        components=tuple(components),
        metrics=metrics,
        timing_s=timing,
        config=to_mapping(config),
        notes=tuple(all_notes),
        input=input_path,
        ground_truth=ground_truth_path,
        camnet_version=__version__,
    )


# --- the command -----------------------------------------------------------------------


def run_estimate(
    measurements: str | Path,
    out: str | Path,
    *,
    config: CamnetConfig | None = None,
    anchor: str | None = None,
    ground_truth: str | Path | None = None,
    force: bool = False,
) -> YawResult:
    """Read, check, estimate and write: the whole ``camnet estimate``.

    Parameters
    ----------
    measurements : path
        ``.json`` (``data_schema/measurements.schema.json``) or ``.csv``.
    out : path
        The result file (``.json``); refused if it exists, unless ``force``.
    config : CamnetConfig, optional
        Effective config (defaults if None); ``so2`` selects the estimator.
    anchor : str, optional
        Anchor camera id (overrides the file's).
    ground_truth : path, optional
        True yaws (``truth_yaws`` or ``ground_truth`` schema) for errors and metrics.
    force : bool

    Returns
    -------
    YawResult
        What was written to ``out``.

    Raises
    ------
    CamnetError
        Any bad input, before the estimation starts.
    """
    t_start = time.perf_counter()
    config = config or CamnetConfig()
    out = Path(out)
    _check_out(out, force)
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
    timing = {"read": time.perf_counter() - t0}

    t0 = time.perf_counter()  # the import counts: numba and scipy load with so2
    from pipeline.so2.estimate import estimate_network

    estimate, *_ = _as_tuple(estimate_network(graph, config.so2))
    timing["estimate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    result = build_result(
        graph,
        estimate,
        config,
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
        from pipeline.io.columnar import write_result_npz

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


def _as_tuple(value):
    return value if isinstance(value, tuple) else (value,)


def _fmt(x, spec=".3f") -> str:
    return "-" if x is None else format(x, spec)


def format_report(result: YawResult, out: str | Path | None = None, max_rows: int = 20) -> str:
    """The text ``camnet estimate`` prints: a camera table and a summary.

    At most ``max_rows`` cameras are listed (all of them are in the result file).
    """
    truth = any(c.true_yaw_rad is not None for c in result.cameras)
    head = f"{'camera':<12} {'yaw_deg':>9} {'comp':>4} {'status':<14}"
    if truth:
        head += f" {'true_deg':>9} {'err_deg':>8} {'err_aligned':>11}"
    lines = [head, "-" * len(head)]
    for c in result.cameras[: max(max_rows, 0)]:
        row = f"{c.id:<12} {_fmt(c.yaw_deg, '9.3f'):>9} {_fmt(c.component, 'd'):>4} {c.status:<14}"
        if truth:
            true_deg = None if c.true_yaw_rad is None else math.degrees(c.true_yaw_rad)
            row += (
                f" {_fmt(true_deg, '9.3f'):>9} {_fmt(c.yaw_error_anchored_deg, '8.3f'):>8}"
                f" {_fmt(c.yaw_error_aligned_deg, '11.3f'):>11}"
            )
        lines.append(row)
    hidden = len(result.cameras) - max(max_rows, 0)
    if hidden > 0:
        lines.append(f"... {hidden} more camera(s) in the result file")
    n_edges = len(result.edges)
    not_conn = [c.id for c in result.cameras if c.status == "not_connected"]
    lines.append("")
    lines.append(
        f"{len(result.cameras)} cameras, {n_edges} edges, {len(result.components)} "
        f"component(s); method {result.method} (tree {result.tree}); anchor {result.anchor!r}"
    )
    multi = [c for c in result.components if c.num_cameras > 1 and c.id != 0]
    if len(result.components) > 1:
        for c in multi:
            lines.append(
                f"  component {c.id}: {c.num_cameras} cameras, yaws relative to its anchor "
                f"{c.anchor!r}"
            )
    if not_conn:
        shown = ", ".join(not_conn[:10]) + (" ..." if len(not_conn) > 10 else "")
        lines.append(f"  not connected ({len(not_conn)}): {shown}")
    notes = [n for n in result.notes if not n.startswith(("merged ",))]
    merged = [n for n in result.notes if n.startswith("merged ")]
    for n in merged[:5]:
        lines.append(f"  note: {n}")
    if len(merged) > 5:
        lines.append(f"  note: ... {len(merged) - 5} more merged pairs (notes in the result)")
    for n in notes:
        if not n.startswith(f"{len(result.components)} connected components"):
            lines.append(f"  note: {n}")
    m = result.metrics
    if m.residual_rms_deg is not None:
        lines.append(
            f"residuals: RMS {m.residual_rms_deg:.3f} deg, max {m.residual_max_deg:.3f} deg"
        )
    if m.num_compared:
        lines.append(
            f"yaw error vs truth ({m.num_compared} cameras): RMS {m.yaw_rms_anchored_deg:.3f} deg"
            f" anchored, {m.yaw_rms_aligned_deg:.3f} deg aligned; max "
            f"{m.yaw_max_anchored_deg:.3f} / {m.yaw_max_aligned_deg:.3f} deg; "
            f"W = {m.W_rad2:.3e} rad^2"
        )
    if m.k_class_correct is not None:
        lines.append(
            f"K class vs truth: {'correct' if m.k_class_correct else 'WRONG'}; "
            f"e_K = {m.e_K:.4g}, aligned {m.e_K_aligned:.4g}"
            + (
                f"; theory E[W] = {m.theory_W_rad2:.3e} rad^2 (sigma {m.noise_sigma_rad:.4g} rad)"
                if m.theory_W_rad2 is not None
                else ""
            )
        )
    total = result.timing_s.get("total")
    if out is not None:
        lines.append(f"wrote {out}" + (f" ({total:.2f} s)" if total is not None else ""))
    return "\n".join(lines) + "\n"


def main(args: argparse.Namespace) -> int:
    """The ``camnet estimate`` handler (``args`` from :func:`add_parser`'s parser)."""
    if args.max_rows < 0:
        raise ConfigError(f"--max-rows {args.max_rows}: give 0 or more")
    config = resolve_config(args.config, args.overrides, method=args.method, tree=args.tree)
    result = run_estimate(
        args.measurements,
        args.out,
        config=config,
        anchor=args.anchor,
        ground_truth=args.ground_truth,
        force=args.force,
    )
    sys.stdout.write(format_report(result, args.out, args.max_rows))
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``camnet estimate`` on the ``camnet`` subparsers."""
    p = subparsers.add_parser(
        "estimate",
        help="estimate camera yaws from relative yaw measurements (JSON or CSV)",
        description="Estimate the yaw of every camera from relative yaw measurements "
        "eta = wrap(theta_source - theta_target + noise) (radians), per connected "
        "component with its own anchor, and write a result file "
        "(data_schema/result.schema.json).",
    )
    p.add_argument(
        "measurements",
        metavar="MEASUREMENTS",
        help="measurements .json (data_schema/measurements.schema.json), .csv "
        "with header source,target,eta_rad[,weight], or .npz (data_schema/columnar.md)",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="RESULT.json",
        help="result file to write (.json, or .npz: columnar, data_schema/columnar.md)",
    )
    p.add_argument(
        "--method",
        choices=METHODS,
        help="SO(2) estimator (sets so2.method; default from the config: minimal-cycles)",
    )
    p.add_argument("--tree", choices=TREES, help="spanning tree (sets so2.tree; default bfs)")
    p.add_argument(
        "--anchor", metavar="ID", help="anchor camera (default the file's, else the first)"
    )
    p.add_argument("--config", metavar="YAML", help="config file (data_schema/config.schema.json)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a config value, e.g. --set so2.method=tree (repeatable)",
    )
    p.add_argument(
        "--ground-truth",
        metavar="TRUTH",
        help="true yaws (.yaml/.json: cameras: [{id, yaw_deg|yaw_rad}], or camnet render's "
        "ground_truth.yaml) to report errors against",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.add_argument(
        "--max-rows",
        type=int,
        default=20,
        metavar="N",
        help="cameras listed in the table (default 20)",
    )
    p.set_defaults(func=main)
    return p
