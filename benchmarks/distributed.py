"""``camnet bench distributed``: rounds, messages and time of the Sec. 6 algorithms vs N.

Families: square grids, triangular lattices and random geometric graphs (mean degree 6),
from 10^2 to 10^5 cameras (``DEFAULT_SIZES``; those above ``--max-cameras`` are skipped),
noise ``eps`` uniform on ``[-0.05, 0.05]`` rad (both bases then get the K class right on grids
and lattices), 30 % of edges reversed, BFS tree from camera 0.

Per graph, on the simulator (:mod:`pipeline.distributed`), fault-free:

- ``first_estimate`` (eq. 20) and the K stage of both algorithms (Tree: Algorithm 1 step B;
  Minimal cycles: Algorithm 2), with their rounds, messages, messages per agent, and the
  K stage's ratio minimal-cycles / tree (the paper's Sec. 6.2 remark: "requires a greater
  amount of communication");
- step C from the first estimate (once per graph: the same system for both algorithms when
  their K classes agree, checked), by four solvers: Chebyshev with ARPACK bounds (central,
  not counted), Chebyshev with the bounds computed by messages (:mod:`pipeline.distributed.
  bounds`, its stage counted; capped at ``--cheb-local-max`` iterations), Jacobi and the
  asynchronous randomised Gauss-Seidel (update probability 0.5; both capped at
  ``--jacobi-max``). Rounds and messages to 1e-6 / 1e-9 rad are *oracle* figures (first
  round within the tolerance of the centralised solution); past a cap they are *predicted*
  from the error at the cap and a theoretical rate, and marked so: Jacobi's spectral radius
  ``max(1 - lambda_min, lambda_max - 1)``, Gauss-Seidel's expected slow-mode rate
  ``1 - q lambda_min`` (in expectation a round is Jacobi damped by ``q``), Chebyshev's
  ``(sqrt(k) - 1) / (sqrt(k) + 1)``, ``k = b / a`` (``lambda_min`` by ARPACK). Where the
  error stops decreasing above a tolerance (the double-precision floor, ``error_floor_rad``),
  that tolerance has no figure. (Against the plain LU solution the 10^5 triangular lattice
  floored at 1.09e-9 rad: that was the LU's error, 7.6e-10 rad; against the refined
  reference Chebyshev reaches 1e-9 rad and floors at ~3.4e-10 rad, the distance of the
  iteration's own fixed point, coefficients rounded to double, from the exact solution.) Next to them,
  the distributed stop rule (update 1e-11 rad, window 10, diameter bound 2 x tree depth):
  the rounds and messages at which every camera stopped and the error it stopped at
  (measured).
- whole runs: first estimate + K + step C (Chebyshev, distributed stop), per algorithm.
- one lossy run (loss 0.1 and 0.3, 400-camera grid) of each algorithm against its fault-free
  run, and the asynchronous Gauss-Seidel with loss and random activation.

The reference of the same run is the centralised step C (sparse LU, ``pipeline.so2``, refined
by :func:`pipeline.distributed.step_c.centralised_solution`: rounds of ``x += solve(b - L x)``
with the residual in long double; column ``reference`` ``lu+3``, with the LU's error it
removed, ``reference_lu_correction_rad``): the errors are measured against it and every time
is also given as a ratio to it (the time includes the refinement).

Outputs: ``distributed.csv`` (K stages), ``step_c.csv``, ``loss.csv``, ``curves.csv``,
``messages.png``, ``rounds.png``, ``step_c.png``, ``curves.png``, ``time.png``,
``summary.txt``, ``meta.json``. Without ``--out`` they go to ``./bench-out/distributed-<timestamp>/``.
``--merge DIR [DIR ...]`` measures nothing: it joins earlier runs' tables (a later folder's
graphs replace an earlier one's), then prints and plots them, so that one family's 10^5 run,
made alone, completes a run of every family to 10^4.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import _common

__all__ = [
    "DEFAULT_SIZES",
    "add_arguments",
    "main",
    "measure_graph",
    "merge_runs",
    "run",
    "summary_text",
    "write_outputs",
]

METHODS = ("chebyshev", "chebyshev-local-bounds", "jacobi", "gauss-seidel")

#: family -> sizes (grid/lattice side, or camera count for rgg).
DEFAULT_SIZES = {
    "grid": (10, 32, 100, 316),
    "triangular": (10, 32, 100, 316),
    "rgg": (100, 1000, 10_000, 100_000),
}


def _topology(family: str, size: int, rng):
    from synth.graphs import random_geometric, square_grid, triangular_lattice

    if family == "grid":
        return square_grid(n=size)
    if family == "triangular":
        return triangular_lattice(n=size)
    return random_geometric(n=size, rng=rng)


def measure_graph(
    family: str,
    size: int,
    seed: int,
    jacobi_max: int,
    step_c: bool = True,
    cheb_max: int = 400_000,
    cheb_local_max: int = 5_000,
) -> tuple[list, list, list]:
    """K-stage rows, step-C rows and convergence-curve rows of one graph (step C only when
    ``step_c``)."""
    from pipeline.config import SO2Config
    from pipeline.distributed.minimal_cycles import minimal_cycles_k
    from pipeline.distributed.simulator import Clock, Faults
    from pipeline.distributed.step_c import (
        StepCProblem,
        centralised_solution,
        iterate,
        spectral_bounds,
    )
    from pipeline.distributed.tree_algorithm import first_estimate, tree_k
    from pipeline.graph.arrays import adjacency
    from pipeline.graph.cycles import minimal_cycles
    from pipeline.graph.trees import bfs_tree
    from pipeline.so2.step_c import LaplacianSolver, solve_step_c
    from synth.graphs import make_measurements

    rng = _common.trial_rng(seed, {"grid": 1, "triangular": 2, "rgg": 3}[family], size)
    g, _ = make_measurements(_topology(family, size, rng), rng=rng, eps_bar=0.05, flip_fraction=0.3)
    n, m = g.num_cameras, g.num_edges
    adj = adjacency(g)
    tree = bfs_tree(g, adj)
    base = {
        "family": family,
        "N": n,
        "M": m,
        "cycles": m - n + 1,
        "tree_depth": int(tree.depth.max()),
    }
    k_rows = []
    ks = {}
    t0 = time.perf_counter()
    theta_fe, run_a = first_estimate(g, tree, Clock(Faults()))
    t_fe = time.perf_counter() - t0
    for alg in ("tree", "minimal-cycles"):
        t0 = time.perf_counter()
        if alg == "tree":
            kst = tree_k(g, tree, theta_fe, Clock(Faults()))
            t_basis = 0.0
            chain = None
        else:
            basis = minimal_cycles(g, tree, adj)
            t_basis = time.perf_counter() - t0
            t0 = time.perf_counter()
            kst = minimal_cycles_k(g, basis, Clock(Faults()))
            chain = kst.extra["dependency_chain_length"]
        t_k = time.perf_counter() - t0
        ks[alg] = kst.k_hat
        c = kst.run.counts
        a = run_a.counts
        k_rows.append(
            {
                **base,
                "algorithm": alg,
                "fe_rounds": a.rounds,
                "fe_messages": a.messages,
                "k_rounds": c.rounds,
                "k_messages": c.messages,
                "k_max_per_agent": c.max_per_agent,
                "k_mean_per_agent": round(c.mean_per_agent, 3),
                "k_active_agents": c.active_agents,
                "dependency_chain": chain,
                "max_cycle_length": kst.extra.get("max_cycle_length"),
                "fe_time_s": round(t_fe, 4),
                "k_time_s": round(t_k, 4),
                "basis_time_s": round(t_basis, 4),
            }
        )
    ratio = k_rows[1]["k_messages"] / max(k_rows[0]["k_messages"], 1)
    ratio_fe_k = (k_rows[1]["k_messages"] + k_rows[1]["fe_messages"]) / (
        k_rows[0]["k_messages"] + k_rows[0]["fe_messages"]
    )
    for row in k_rows:
        row["k_ratio_mc_over_tree"] = round(ratio, 4)
        row["fe_k_ratio_mc_over_tree"] = round(ratio_fe_k, 4)

    if not step_c:
        return k_rows, [], []
    # Step C: once per graph, with the Minimal cycles K (the tree's when the classes agree).
    from pipeline.distributed.async_step_c import run_async
    from pipeline.distributed.bounds import local_bounds
    from pipeline.distributed.step_c import StopRule

    k_hat = ks["minimal-cycles"]
    t0 = time.perf_counter()
    # The reference: sparse LU refined to long-double residuals (the plain LU solve is
    # 7.6e-10 rad off on the 10^5 triangular lattice, the old "1.09e-9 rad floor").
    ref = centralised_solution(g, k_hat, x0=theta_fe)
    x_ref = ref.x
    t_ref = time.perf_counter() - t0
    central = LaplacianSolver(g, SO2Config(solver="direct"))
    x_ref_tree, _, _ = solve_step_c(g, ks["tree"], central, x0=theta_fe)
    same_system = bool(np.max(np.abs(x_ref_tree - x_ref_tree[g.anchor] - x_ref)) < 1e-8)
    prob = StepCProblem.build(g, k_hat)
    rule = StopRule(diameter_bound=2 * int(tree.depth.max()))
    t0 = time.perf_counter()
    arpack = spectral_bounds(prob, g)
    t_arpack = time.perf_counter() - t0
    t0 = time.perf_counter()
    lb = local_bounds(g, tree, prob.d, Clock(Faults()))
    t_local = time.perf_counter() - t0
    # Jacobi's asymptotic rate is the spectral radius of D^-1 A on the grounded system.
    rho_jacobi = max(1 - arpack[0] / 0.999, min(arpack[1] / 1.001, 2.0) - 1)
    c_rows, curves = [], []
    per_iteration = prob.num_entries
    plans = (
        ("chebyshev", "chebyshev", arpack, cheb_max),
        ("chebyshev-local-bounds", "chebyshev", lb.bounds, cheb_local_max),
        ("jacobi", "jacobi", None, jacobi_max),
        ("gauss-seidel", "gauss-seidel", None, jacobi_max),
    )
    for label, method, bounds, cap in plans:
        t0 = time.perf_counter()
        row = {
            **base,
            "method": label,
            "same_system_both_algorithms": same_system,
            "reference": f"lu+{ref.refinements}",
            "reference_lu_correction_rad": ref.lu_correction_rad,
            "reference_residual": ref.residual,
        }
        if method == "gauss-seidel":
            arun = run_async(
                prob, adj.eid, theta_fe, x_ref, Clock(Faults(seed=seed)), max_rounds=cap
            )
            e, cum = arun.errors, arun.messages
            stop_res = None
            if arun.to_tolerance[1e-9] is not None:
                stop_res = run_async(
                    prob,
                    adj.eid,
                    theta_fe,
                    x_ref,
                    Clock(Faults(seed=seed)),
                    stop=rule,
                    max_rounds=4 * cap,
                )
        else:
            res = iterate(
                prob,
                theta_fe,
                x_ref,
                method=method,
                max_iterations=cap,
                bounds=bounds,
                stop=rule,
            )
            e = res.errors
            cum = np.arange(e.size, dtype=np.int64) * per_iteration
        # At the floating-point floor the error stops decreasing: no count, no prediction.
        floor = method != "gauss-seidel" and res.stalled
        t_c = time.perf_counter() - t0
        k_last = e.size - 1
        span = min(200, k_last // 2)
        rate = (e[k_last] / e[k_last - span]) ** (1 / span) if span > 0 and e[k_last] > 0 else None
        lam = arpack[0] / 0.999
        if method == "jacobi":
            rate_pred = rho_jacobi
        elif method == "gauss-seidel":
            # In expectation a round is damped Jacobi with factor q = 0.5: slow mode 1 - q lam.
            rate_pred = 1 - 0.5 * lam
        else:
            # Chebyshev on [a, b]: (sqrt(k) - 1) / (sqrt(k) + 1), k = b / a (a <= lam here).
            kappa = bounds[1] / bounds[0]
            rate_pred = (np.sqrt(kappa) - 1) / (np.sqrt(kappa) + 1)
        row.update(
            {
                "initial_error_rad": float(e[0]),
                "lambda_min": None if bounds is None else float(bounds[0]),
                "lambda_max": None if bounds is None else float(bounds[1]),
                "iterations_done": k_last,
                "asymptotic_rate": rate,
                "prediction_rate": rate_pred,
            }
        )
        for tol, key in ((1e-6, "1e-6"), (1e-9, "1e-9")):
            hit = np.flatnonzero(e <= tol)
            it = int(hit[0]) if hit.size else None
            predicted = False
            msgs = None if it is None else int(cum[it])
            if (
                it is None
                and not floor
                and rate_pred is not None
                and 0 < rate_pred < 1
                and e[k_last] > 0
            ):
                extra = int(np.ceil(np.log(tol / e[k_last]) / np.log(rate_pred)))
                it = k_last + extra
                tail = max(1, min(200, k_last))
                per_round = (cum[k_last] - cum[k_last - tail]) / tail
                msgs = int(cum[k_last] + extra * per_round)
                predicted = True
            row[f"rounds_to_{key}"] = it  # one round per iteration (fault-free)
            row[f"messages_to_{key}"] = msgs
            row[f"predicted_{key}"] = predicted
        row["error_floor_rad"] = float(e.min()) if floor else None
        # The distributed stop rule (fault-free): rounds, messages, error it stopped at.
        if method == "gauss-seidel":
            ok = stop_res is not None and stop_res.reason is None
            row["rule_rounds"] = stop_res.counts.rounds if ok else None
            row["rule_messages"] = stop_res.counts.messages if ok else None
            row["rule_error_rad"] = float(np.max(np.abs(stop_res.x - x_ref))) if ok else None
        else:
            ok = res.reached
            deg = np.diff(prob.ptr)
            row["rule_rounds"] = res.iterations + 1 if ok else None
            row["rule_messages"] = int(((res.stop_iteration + 1) * deg).sum()) if ok else None
            row["rule_error_rad"] = res.error_at_stop_rad if ok else None
        if label == "chebyshev-local-bounds":
            row["bounds_rounds"] = lb.counts.rounds
            row["bounds_messages"] = lb.counts.messages
            row["bounds_time_s"] = round(t_local, 3)
        elif label == "chebyshev":
            row["bounds_time_s"] = round(t_arpack, 3)  # central ARPACK, not counted
        row["time_s"] = round(t_c, 3)
        row["ms_per_round"] = round(1e3 * t_c / max(k_last, 1), 3)
        row["reference_time_s"] = round(t_ref, 4)
        row["ratio_to_reference"] = round(t_c / t_ref, 1)
        c_rows.append(row)
        idx = np.unique(np.round(np.geomspace(1, max(k_last, 1), 60)).astype(int))
        for i in np.concatenate([[0], idx[idx <= k_last]]):
            curves.append(
                {
                    "family": family,
                    "N": n,
                    "method": label,
                    "iteration": int(i),
                    "error_rad": float(e[i]),
                }
            )
    # Whole runs: first estimate + K + step C (Chebyshev, ARPACK bounds, distributed stop).
    che = c_rows[0]
    for row in k_rows:
        row["step_c_rounds"] = che["rule_rounds"]
        row["step_c_messages"] = che["rule_messages"]
        if che["rule_rounds"] is not None:
            row["total_rounds"] = row["fe_rounds"] + row["k_rounds"] + che["rule_rounds"]
            row["total_messages"] = row["fe_messages"] + row["k_messages"] + che["rule_messages"]
    return k_rows, c_rows, curves


def _loss_rows(seed: int) -> list:
    from pipeline.distributed.run import simulate
    from pipeline.distributed.simulator import Faults
    from pipeline.geometry.angles import wrap
    from synth.graphs import make_measurements, square_grid

    rng = _common.trial_rng(seed, 77)
    g, _ = make_measurements(square_grid(n=20), rng=rng, eps_bar=0.05, flip_fraction=0.3)
    rows = []
    for alg in ("tree", "minimal-cycles"):
        base = simulate(g, algorithm=alg, tolerance_rad=1e-9)
        for loss in (0.1, 0.3):
            res = simulate(
                g, algorithm=alg, tolerance_rad=1e-9, faults=Faults(loss=loss, seed=seed)
            )
            for st in ("first_estimate", "k", "step_c"):
                rows.append(
                    {
                        "algorithm": alg,
                        "loss": loss,
                        "stage": st,
                        "rounds": res.stages[st].rounds,
                        "rounds_lossless": base.stages[st].rounds,
                        "messages": res.stages[st].messages,
                        "messages_lossless": base.stages[st].messages,
                        "same_yaws_bitwise": bool(np.array_equal(res.yaw_rad, base.yaw_rad)),
                        "max_diff_to_lossless_rad": float(
                            np.max(np.abs(wrap(res.yaw_rad - base.yaw_rad)))
                        ),
                    }
                )
    # The asynchronous solver: loss and random activation change its iterates, not the limit.
    base = simulate(g, algorithm="minimal-cycles", step_c="gauss-seidel")
    for loss, act in ((0.1, 1.0), (0.3, 0.7)):
        res = simulate(
            g,
            algorithm="minimal-cycles",
            step_c="gauss-seidel",
            faults=Faults(loss=loss, activation=act, seed=seed),
        )
        st, b0 = res.stages["step_c"], base.stages["step_c"]
        rows.append(
            {
                "algorithm": f"minimal-cycles gauss-seidel activation {act}",
                "loss": loss,
                "stage": "step_c",
                "rounds": st.rounds,
                "rounds_lossless": b0.rounds,
                "messages": st.messages,
                "messages_lossless": b0.messages,
                "same_yaws_bitwise": bool(np.array_equal(res.yaw_rad, base.yaw_rad)),
                "max_diff_to_lossless_rad": float(np.max(np.abs(wrap(res.yaw_rad - base.yaw_rad)))),
            }
        )
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench distributed`` (the common ``--out --seed --trials`` first)."""
    parser.add_argument(
        "--families", default="grid,triangular,rgg", help="comma-separated: grid,triangular,rgg"
    )
    parser.add_argument(
        "--max-cameras", type=int, default=100_000, help="skip graphs larger than this"
    )
    parser.add_argument(
        "--jacobi-max",
        type=int,
        default=2_000,
        help="Jacobi and Gauss-Seidel round cap (beyond: predicted)",
    )
    parser.add_argument(
        "--step-c-max-cameras",
        type=int,
        default=1_000_000,
        help="run step C only up to this many cameras (default: every size)",
    )
    parser.add_argument(
        "--cheb-local-max",
        type=int,
        default=5_000,
        help="iteration cap of Chebyshev with the bounds by messages (beyond: predicted)",
    )
    parser.add_argument("--no-loss", action="store_true", help="skip the lossy runs")
    parser.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="DIR",
        help="instead: join the tables of these earlier runs into --out (a later folder's "
        "graphs replace an earlier one's of the same family and N), print and plot them",
    )


#: Columns of the summary's tables.
K_COLS = (
    "family",
    "N",
    "M",
    "algorithm",
    "tree_depth",
    "dependency_chain",
    "fe_rounds",
    "fe_messages",
    "k_rounds",
    "k_messages",
    "k_max_per_agent",
    "k_mean_per_agent",
    "k_ratio_mc_over_tree",
    "fe_k_ratio_mc_over_tree",
    "k_time_s",
)
TOTAL_COLS = (
    "family",
    "N",
    "algorithm",
    "fe_rounds",
    "k_rounds",
    "step_c_rounds",
    "total_rounds",
    "fe_messages",
    "k_messages",
    "step_c_messages",
    "total_messages",
)
C_COLS = (
    "family",
    "N",
    "method",
    "rounds_to_1e-6",
    "predicted_1e-6",
    "messages_to_1e-6",
    "rounds_to_1e-9",
    "predicted_1e-9",
    "messages_to_1e-9",
    "error_floor_rad",
    "reference_lu_correction_rad",
    "rule_rounds",
    "rule_messages",
    "rule_error_rad",
    "asymptotic_rate",
    "time_s",
    "ms_per_round",
    "ratio_to_reference",
)
#: The output tables (``loss.csv`` only when the lossy runs ran).
CSVS = ("distributed.csv", "step_c.csv", "curves.csv", "loss.csv")


def summary_text(k_rows: list, c_rows: list, loss_rows: list) -> str:
    """The printed summary: one titled table per section, a blank line between them."""
    sections = [
        ("K stage (fault-free; ratio = Minimal cycles / Tree messages):", k_rows, K_COLS),
        (
            "Step C from the first estimate (oracle figures to 1e-6 / 1e-9 rad, predicted past "
            "the caps where marked; rule_*: the distributed stop rule):",
            c_rows,
            C_COLS,
        ),
        (
            "Whole runs (first estimate + K + step C by Chebyshev with the distributed stop):",
            k_rows,
            TOTAL_COLS,
        ),
    ]
    if loss_rows:
        sections.append(("Loss on the 20 x 20 grid:", loss_rows, tuple(loss_rows[0])))
    blocks = [
        title + "\n" + _common.format_table([{c: r.get(c) for c in cols} for r in rows], cols)
        for title, rows, cols in sections
    ]
    return "\n\n".join(blocks) + "\n"


def _series_vs_n(rows, families, kind_key, kinds, y, label) -> list:
    """One line per (family, kind) of ``y(row)`` against N."""
    series = []
    for fam in families:
        for kind in kinds:
            rs = [r for r in rows if r["family"] == fam and r[kind_key] == kind]
            if rs:
                series.append(
                    {
                        "label": label.format(fam=fam, kind=kind),
                        "x": [r["N"] for r in rs],
                        "y": [y(r) for r in rs],
                    }
                )
    return series


def _plot_vs_n(path, series, **plot_kw) -> None:
    _common.plot_lines(path, series, xlabel="cameras N", logx=True, logy=True, **plot_kw)


def write_outputs(
    out: Path,
    families: list,
    k_rows: list,
    c_rows: list,
    curves: list,
    loss_rows: list,
    plots: bool = True,
) -> str:
    """Write the CSVs, ``summary.txt`` and (``plots``) the plots of measured rows; return the
    summary."""
    _common.write_csv(out / "distributed.csv", k_rows)
    _common.write_csv(out / "step_c.csv", c_rows)
    _common.write_csv(out / "curves.csv", curves)
    if loss_rows:
        _common.write_csv(out / "loss.csv", loss_rows)
    summary = summary_text(k_rows, c_rows, loss_rows)
    (out / "summary.txt").write_text(summary)
    if not plots:
        return summary
    algorithms = ("tree", "minimal-cycles")
    _plot_vs_n(
        out / "messages.png",
        _series_vs_n(
            k_rows, families, "algorithm", algorithms, lambda r: r["k_messages"], "{fam} {kind}"
        ),
        ylabel="K-stage messages",
        title="K stage messages (fault-free)",
    )
    _plot_vs_n(
        out / "rounds.png",
        _series_vs_n(
            k_rows,
            families,
            "algorithm",
            algorithms,
            lambda r: r["fe_rounds"] + r["k_rounds"],
            "{fam} {kind}",
        ),
        ylabel="rounds (first estimate + K)",
        title="Rounds before step C",
    )
    _plot_vs_n(
        out / "step_c.png",
        _series_vs_n(
            [r for r in c_rows if r.get("rounds_to_1e-9")],
            families,
            "method",
            METHODS,
            lambda r: r["rounds_to_1e-9"],
            "{fam} {kind} (to 1e-9)",
        ),
        ylabel="rounds to 1e-9 rad (beyond the caps: predicted)",
        title="Step C rounds",
    )
    # Simulation time: the K stages, step C per solver (to its cap or stop), and the
    # centralised step C of the same run (the reference).
    timed = _series_vs_n(
        k_rows, families, "algorithm", algorithms, lambda r: r["k_time_s"], "{fam} K {kind}"
    )
    timed += _series_vs_n(
        c_rows, families, "method", ("chebyshev",), lambda r: r["time_s"], "{fam} step C {kind}"
    )
    timed += _series_vs_n(
        c_rows,
        families,
        "method",
        ("chebyshev",),
        lambda r: r["reference_time_s"],
        "{fam} centralised step C (reference)",
    )
    _plot_vs_n(
        out / "time.png",
        timed,
        ylabel="wall time (s)",
        title="Simulation time (step C: Chebyshev, ARPACK bounds, to the stop rule)",
    )
    series = []
    big = {}
    for r in curves:
        big[r["family"]] = max(big.get(r["family"], 0), r["N"])
    for fam, n in big.items():
        for method in METHODS:
            rs = [r for r in curves if r["family"] == fam and r["N"] == n and r["method"] == method]
            series.append(
                {
                    "label": f"{fam} N={n} {method}",
                    "x": [max(r["iteration"], 1) for r in rs],
                    "y": [max(r["error_rad"], 1e-16) for r in rs],
                }
            )
    _common.plot_lines(
        out / "curves.png",
        series,
        xlabel="iteration (= round)",
        ylabel="max |theta - theta*| (rad)",
        title="Step C convergence",
        logx=True,
        logy=True,
    )
    return summary


def _read_rows(path: Path) -> list:
    """Rows of a CSV this benchmark wrote, integer columns back as int (as measured)."""
    with open(path, newline="") as fh:
        raw = list(csv.DictReader(fh))
    cols = raw[0].keys() if raw else ()
    ints = [
        c
        for c in cols
        if any(r[c] != "" for r in raw)
        and all(r[c] == "" or r[c].lstrip("-").isdigit() for r in raw)
    ]
    return _common.read_csv(path, int_columns=ints)


def merge_runs(sources) -> tuple:
    """Families, K rows, step-C rows, curve rows and loss rows of several earlier runs.

    A graph (family, N) of a later folder replaces an earlier folder's in every table, so
    one family's run up to 10^5 cameras updates a fuller run that stopped at 10^4. Families
    keep their first order, graphs go by N. The loss rows are the last folder's that has them.
    Every folder must have the same seed and caps (the predicted figures depend on the caps).

    Returns
    -------
    tuple
        ``(families, k_rows, c_rows, curves, loss_rows, sources, settings)``: ``sources`` one
        dict per folder (its command, time and commit), ``settings`` the common
        ``(seeds, jacobi_max, cheb_local_max)``.

    Raises
    ------
    ConfigError
        A folder without the CSVs of this benchmark, or another seed or cap.
    """
    from pipeline.errors import ConfigError

    by_graph: dict = {}
    loss_rows: list = []
    sources_meta = []
    settings = None
    for src in map(Path, sources):
        missing = [name for name in CSVS[:3] if not (src / name).is_file()]
        if missing:
            raise ConfigError(f"--merge {src}: no {missing[0]} (not a bench distributed folder)")
        meta_path = src / "meta.json"
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        these = (meta.get("seeds"), meta.get("jacobi_max"), meta.get("cheb_local_max"))
        if settings is not None and these != settings:
            raise ConfigError(
                f"--merge {src}: seed / --jacobi-max / --cheb-local-max {these}, not {settings} "
                "as in the first folder"
            )
        settings = these if settings is None else settings
        sources_meta.append(
            {
                "folder": str(src),
                "command": meta.get("command"),
                "utc": meta.get("machine", {}).get("utc"),
                "git": meta.get("machine", {}).get("git"),
            }
        )
        tables = [_read_rows(src / name) for name in CSVS[:3]]
        graphs = dict.fromkeys((r["family"], r["N"]) for r in tables[0])
        for key in graphs:
            by_graph[key] = [[r for r in rows if (r["family"], r["N"]) == key] for rows in tables]
        if (src / "loss.csv").is_file():
            loss_rows = _read_rows(src / "loss.csv")
    families = list(dict.fromkeys(fam for fam, _ in by_graph))
    order = sorted(by_graph, key=lambda key: (families.index(key[0]), key[1]))
    k_rows = [r for key in order for r in by_graph[key][0]]
    c_rows = [r for key in order for r in by_graph[key][1]]
    curves = [r for key in order for r in by_graph[key][2]]
    return families, k_rows, c_rows, curves, loss_rows, sources_meta, settings


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; print the tables; write the outputs."""
    t_start = time.perf_counter()
    if args.merge:
        return _run_merge(args, t_start)
    out = _common.default_out_dir("distributed") if args.out is None else Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    families = [f.strip() for f in args.families.split(",") if f.strip()]
    k_rows, c_rows, curves = [], [], []
    timings = {}
    for fam in families:
        for size in DEFAULT_SIZES[fam]:
            n_est = size if fam == "rgg" else size * size
            if n_est > args.max_cameras:
                continue
            t0 = time.perf_counter()
            kr, cr, cu = measure_graph(
                fam,
                size,
                args.seed,
                args.jacobi_max,
                n_est <= args.step_c_max_cameras,
                cheb_local_max=args.cheb_local_max,
            )
            timings[f"{fam}-{size}"] = time.perf_counter() - t0
            k_rows += kr
            c_rows += cr
            curves += cu
            print(f"{fam} N={kr[0]['N']}: {timings[f'{fam}-{size}']:.1f} s", flush=True)
    loss_rows = [] if args.no_loss else _loss_rows(args.seed)
    summary = write_outputs(out, families, k_rows, c_rows, curves, loss_rows)
    sys.stdout.write(summary)
    timings["total"] = time.perf_counter() - t_start
    _common.write_meta(
        out,
        command=sys.argv,
        seeds={"seed": args.seed},
        timings_s=timings,
        extra={
            "families": families,
            "sizes": DEFAULT_SIZES,
            "jacobi_max": args.jacobi_max,
            "cheb_local_max": args.cheb_local_max,
        },
    )
    print(f"wrote {out} in {timings['total']:.0f} s")
    return 0


def _run_merge(args: argparse.Namespace, t_start: float) -> int:
    """``--merge``: the tables and plots of earlier runs together, in ``--out``."""
    from pipeline.errors import ConfigError

    if args.out is None:
        raise ConfigError("--merge needs --out (the folder to write)")
    out = Path(args.out)
    families, k_rows, c_rows, curves, loss_rows, sources, settings = merge_runs(args.merge)
    out.mkdir(parents=True, exist_ok=True)
    sys.stdout.write(write_outputs(out, families, k_rows, c_rows, curves, loss_rows))
    seeds, jacobi_max, cheb_local_max = settings
    _common.write_meta(
        out,
        command=sys.argv,
        seeds=seeds,
        timings_s={"total": time.perf_counter() - t_start},
        extra={
            "families": families,
            "sizes": DEFAULT_SIZES,
            "jacobi_max": jacobi_max,
            "cheb_local_max": cheb_local_max,
            "merged_from": sources,
        },
    )
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.distributed")
    parser.add_argument("--out", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trials", type=int, default=None)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
