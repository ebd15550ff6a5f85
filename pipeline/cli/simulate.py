"""``camnet simulate``: the paper's Sec. 6 distributed algorithms on a message-passing simulator.

::

    camnet simulate MEASUREMENTS(.json|.csv) --algorithm {tree,minimal-cycles} --out R.json
        [--tree {bfs,comb,max-weight}] [--step-c {chebyshev,jacobi,gauss-seidel}]
        [--stop {local,oracle}] [--stop-update-rad U] [--stop-window W] [--tolerance-rad T]
        [--chebyshev-bounds {arpack,local}] [--update-probability Q]
        [--loss P] [--activation A] [--stop-camera ID --stop-round R [--rejoin-round R]]
        [--seed S] [--anchor ID] [--max-iterations K] [--max-rounds R] [--force]

Input as for ``camnet estimate`` (the same reader). The result
(``data_schema/simulation_result.schema.json``) has ``cameras[]`` with ``id``, ``yaw_rad`` and
``yaw_deg`` as ``camnet estimate`` writes them, ``edges[]`` with the K each edge's cameras
hold, and a ``simulation`` object: rounds, messages and values in total and per stage
(first estimate, K, Chebyshev's bounds when computed by messages, step C), step C's
convergence, and, when the run could not give the centralised answer, the reasons. Step C
stops by the distributed rule by default (``--stop local``: every camera's own update below
``U`` rad for ``W`` consecutive iterations, flooded as a "done" flag; the error it stopped at
is measured against the centralised solution and reported); ``--stop oracle`` stops at ``T``
rad from the centralised solution instead. The centralised solution is a sparse LU solve refined
to long-double residuals (:func:`pipeline.distributed.step_c.centralised_solution`). When step
C stalls at a double-precision floor or stops above ``T``, ``simulation.step_c`` says so and why
(``stalled``, ``error_floor_rad``, ``within_tolerance``, ``shortfall``) and so does the printed
report. An incomplete run still writes its file, prints its report and then exits with a
one-line error (exit code 6).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.config import MeasurementsConfig
from pipeline.errors import ConfigError, InputError, NotConvergedError
from pipeline.geometry.angles import deg_half_open
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.io.measurements import load_measurements
from pipeline.io.results import atomic_write_text
from pipeline.io.schema import validate
from pipeline.stages.estimate_file import check_result_path

__all__ = ["add_parser", "main", "result_to_json", "run_simulate"]

logger = logging.getLogger(__name__)


def result_to_json(graph: MeasurementGraph, result, input_path: str | None = None) -> dict:
    """The ``simulation_result`` document of a :class:`~pipeline.distributed.SimulationResult`."""
    ids = graph.camera_ids
    yaw = np.asarray(result.yaw_rad, dtype=np.float64)
    cameras = []
    for v in range(graph.num_cameras):
        y = float(yaw[v]) if np.isfinite(yaw[v]) else None
        cameras.append({"id": ids[v], "yaw_rad": y, "yaw_deg": deg_half_open(y)})
    k = np.asarray(result.k_hat, dtype=np.int64)
    known = k > -(2**61)
    edges = [
        {"source": ids[s], "target": ids[t], "k_hat": int(kk) if ok else None}
        for s, t, kk, ok in zip(
            graph.source.tolist(), graph.target.tolist(), k.tolist(), known.tolist(), strict=True
        )
    ]
    info = result.info
    stages = {}
    for name, st in result.stages.items():
        stages[name] = {**st.to_json(), "ends_at_round": int(info["round_ends"][name])}
    detail_keys = (
        "edge_agents",
        "non_tree_edges",
        "cycle_agents",
        "dependency_chain_length",
        "measurement_messages",
        "cycle_to_cycle_messages",
        "max_cycle_length",
    )
    sim = {
        "algorithm": info["algorithm"],
        "tree": info["tree"],
        "step_c_method": info["step_c_method"],
        "stop": info["stop"],
        "tolerance_rad": info["tolerance_rad"],
        "complete": bool(result.complete),
        "reasons": list(result.reasons),
        "rounds": result.rounds,
        "messages": result.messages,
        "values": result.values,
        "num_cameras": info["num_cameras"],
        "num_edges": info["num_edges"],
        "num_cycles": info["num_cycles"],
        "tree_depth": info["tree_depth"],
        "k_detail": {key: int(info[key]) for key in detail_keys if key in info},
        "faults": info["faults"],
        "stages": stages,
        "timing_s": {key: float(v) for key, v in info["timing_s"].items()},
    }
    if "step_c" in info:
        sim["step_c"] = info["step_c"]
    if "spectral_bounds" in info:
        sim["step_c"] = {**sim["step_c"], "spectral_bounds": info["spectral_bounds"]}
    if "max_abs_diff_to_centralised_rad" in info:
        sim["max_abs_diff_to_centralised_rad"] = info["max_abs_diff_to_centralised_rad"]
    return {
        "camnet_version": __version__,
        "input": input_path,
        "anchor": ids[graph.anchor],
        "cameras": cameras,
        "edges": edges,
        "simulation": sim,
    }


def run_simulate(
    measurements: str | Path,
    out: str | Path,
    *,
    algorithm: str,
    tree: str = "bfs",
    step_c: str = "chebyshev",
    tolerance_rad: float = 1e-9,
    stop: str = "local",
    stop_update_rad: float = 1e-11,
    stop_window: int = 10,
    chebyshev_bounds: str = "arpack",
    update_probability: float = 0.5,
    loss: float = 0.0,
    activation: float = 1.0,
    stop_camera: str | None = None,
    stop_round: int | None = None,
    rejoin_round: int | None = None,
    seed: int = 0,
    anchor: str | None = None,
    max_iterations: int = 200_000,
    max_rounds: int = 1_000_000,
    force: bool = False,
    report=None,
) -> dict:
    """Read, check, simulate and write: the whole ``camnet simulate``.

    report : file-like, optional
        Where to write :func:`format_report` once the file is written (before the error of
        an incomplete run, so that the report says how far step C got and why).

    Returns
    -------
    dict
        The document written to ``out``.

    Raises
    ------
    CamnetError
        Bad input or flags (before any work); NotConvergedError after writing the file of
        an incomplete run.
    """
    from pipeline.distributed.run import simulate
    from pipeline.distributed.simulator import Faults

    out = Path(out)
    check_result_path(out, force)
    if (
        Path(measurements).exists()
        and out.exists()
        and out.resolve() == Path(measurements).resolve()
    ):
        raise InputError(f"--out {out}: is the MEASUREMENTS file; write the result elsewhere")
    if (stop_camera is None) != (stop_round is None):
        raise ConfigError("--stop-camera and --stop-round go together")
    if rejoin_round is not None and stop_camera is None:
        raise ConfigError("--rejoin-round needs --stop-camera and --stop-round")
    graph, _ = load_measurements(measurements, MeasurementsConfig(), anchor=anchor)
    stop_index = None
    if stop_camera is not None:
        if stop_camera not in graph.camera_ids:
            raise InputError(f"--stop-camera {stop_camera!r}: no such camera in {measurements}")
        stop_index = graph.camera_ids.index(stop_camera)
    faults = Faults(
        loss=loss,
        activation=activation,
        stop_camera=stop_index,
        stop_round=stop_round if stop_round is not None else 1,
        rejoin_round=rejoin_round,
        seed=seed,
        max_rounds=max_rounds,
    )
    result = simulate(
        graph,
        algorithm=algorithm,
        tree=tree,
        step_c=step_c,
        tolerance_rad=tolerance_rad,
        faults=faults,
        max_iterations=max_iterations,
        stop=stop,
        stop_update_rad=stop_update_rad,
        stop_window=stop_window,
        chebyshev_bounds=chebyshev_bounds,
        update_probability=update_probability,
    )
    data = result_to_json(graph, result, str(measurements))
    validate(data, "simulation_result", str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(data, indent=1) + "\n")
    if report is not None:
        report.write(format_report(data, out))
    if not result.complete:
        raise NotConvergedError(
            f"{out} written, but the run is not the centralised answer: "
            + "; ".join(result.reasons)
        )
    return data


def format_report(data: dict, out) -> str:
    """The summary ``camnet simulate`` prints."""
    sim = data["simulation"]
    lines = [
        f"{sim['algorithm']} on {sim['num_cameras']} cameras, {sim['num_edges']} edges "
        f"(tree {sim['tree']}, depth {sim['tree_depth']}); step C {sim['step_c_method']}, "
        + (
            f"stopped by the oracle at {sim['tolerance_rad']:g} rad"
            if sim.get("stop") == "oracle"
            else "stopped by the distributed rule"
        ),
        f"{'stage':<16} {'rounds':>8} {'messages':>12} {'max/agent':>10} {'mean/agent':>10}",
    ]
    for name, st in sim["stages"].items():
        lines.append(
            f"{name:<16} {st['rounds']:>8} {st['messages']:>12} "
            f"{st['max_messages_per_agent']:>10.0f} {st['mean_messages_per_agent']:>10.2f}"
        )
    lines.append(f"{'total':<16} {sim['rounds']:>8} {sim['messages']:>12}")
    sc = sim.get("step_c")
    if sc:
        lines.append(
            f"step C iterations (messages) to 1e-6 rad: {sc['iterations_to_1e-6_rad']} "
            f"({sc['messages_to_1e-6_rad']}), to 1e-9 rad: {sc['iterations_to_1e-9_rad']} "
            f"({sc['messages_to_1e-9_rad']}) (oracle figures); stopped at "
            f"{sc['iterations']}, error {sc['final_error_rad']:.2e} rad"
        )
        if sc.get("stalled"):
            lines.append(f"step C stalled at an error floor of {sc['error_floor_rad']:.2e} rad")
        if not sc.get("within_tolerance", True):
            lines.append(
                f"step C stopped short of the tolerance {sim['tolerance_rad']:g} rad "
                f"(error {sc['final_error_rad']:.2e} rad)"
            )
        if sc.get("shortfall"):
            lines.append(f"why: {sc['shortfall']}")
    if "max_abs_diff_to_centralised_rad" in sim:
        lines.append(f"max |yaw - centralised| = {sim['max_abs_diff_to_centralised_rad']:.2e} rad")
    lines.append(f"wrote {out}")
    return "\n".join(lines) + "\n"


def main(args: argparse.Namespace) -> int:
    """The ``camnet simulate`` handler."""
    from pipeline.cli.calibrate import check_path_text

    check_path_text(args.measurements, "MEASUREMENTS")
    check_path_text(args.out, "--out")
    run_simulate(
        args.measurements,
        args.out,
        algorithm=args.algorithm,
        tree=args.tree,
        step_c=args.step_c,
        tolerance_rad=args.tolerance_rad,
        stop=args.stop,
        stop_update_rad=args.stop_update_rad,
        stop_window=args.stop_window,
        chebyshev_bounds=args.chebyshev_bounds,
        update_probability=args.update_probability,
        loss=args.loss,
        activation=args.activation,
        stop_camera=args.stop_camera,
        stop_round=args.stop_round,
        rejoin_round=args.rejoin_round,
        seed=args.seed,
        anchor=args.anchor,
        max_iterations=args.max_iterations,
        max_rounds=args.max_rounds,
        force=args.force,
        report=sys.stdout,
    )
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``camnet simulate``."""
    p = subparsers.add_parser(
        "simulate",
        help="run the paper's Sec. 6 distributed algorithms on a message-passing simulator",
        description="Simulate the Tree-algorithm (Sec. 6.1) or the Minimal cycles-algorithm "
        "(Sec. 6.2) with step C by neighbour-only relaxation, in synchronous rounds, and "
        "count rounds and messages per stage (data_schema/simulation_result.schema.json).",
    )
    p.add_argument("measurements", metavar="MEASUREMENTS", help="measurements .json or .csv")
    p.add_argument("--algorithm", required=True, choices=("tree", "minimal-cycles"))
    p.add_argument("--out", required=True, metavar="R.json", help="result file to write")
    p.add_argument("--tree", default="bfs", choices=("bfs", "comb", "max-weight"))
    p.add_argument(
        "--step-c",
        default="chebyshev",
        choices=("chebyshev", "jacobi", "gauss-seidel"),
        help="step C relaxation: synchronised Chebyshev or Jacobi, or asynchronous randomised "
        "Gauss-Seidel (stale values, no synchroniser; default chebyshev)",
    )
    p.add_argument(
        "--stop",
        default="local",
        choices=("local", "oracle"),
        help="step C stop: the distributed rule (default) or the oracle (--tolerance-rad)",
    )
    p.add_argument(
        "--stop-update-rad",
        type=float,
        default=1e-11,
        metavar="U",
        help="distributed rule: an update is small below U rad (default 1e-11)",
    )
    p.add_argument(
        "--stop-window",
        type=int,
        default=10,
        metavar="W",
        help="distributed rule: consecutive small updates of every camera (default 10)",
    )
    p.add_argument(
        "--tolerance-rad",
        type=float,
        default=1e-9,
        metavar="T",
        help="--stop oracle: step C stops within T rad of the centralised solution (default 1e-9)",
    )
    p.add_argument(
        "--chebyshev-bounds",
        default="arpack",
        choices=("arpack", "local"),
        help="Chebyshev's spectral bounds: computed centrally (default) or by messages over "
        "the tree (a loose bound, more iterations)",
    )
    p.add_argument(
        "--update-probability",
        type=float,
        default=0.5,
        metavar="Q",
        help="gauss-seidel: probability an awake camera updates in a round (default 0.5)",
    )
    p.add_argument("--loss", type=float, default=0.0, metavar="P", help="message loss probability")
    p.add_argument(
        "--activation",
        type=float,
        default=1.0,
        metavar="A",
        help="probability an agent is awake in a round (random activation; default 1)",
    )
    p.add_argument("--stop-camera", metavar="ID", help="a camera that stops")
    p.add_argument("--stop-round", type=int, metavar="R", help="global round it stops at")
    p.add_argument("--rejoin-round", type=int, metavar="R", help="round it rejoins (default never)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (default 0)")
    p.add_argument("--anchor", metavar="ID", help="anchor camera (default the file's)")
    p.add_argument("--max-iterations", type=int, default=200_000, metavar="K")
    p.add_argument("--max-rounds", type=int, default=1_000_000, metavar="R")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.set_defaults(func=main)
    return p
