"""``camnet bench distributed``: rounds, messages and time of the Sec. 6 algorithms vs N.

Families: square grids, triangular lattices and random geometric graphs (mean degree 6),
from 10^2 to 10^5 cameras (``--sizes``), noise ``eps`` uniform on ``[-0.05, 0.05]`` rad (both
bases then get the K class right on grids and lattices), 30 % of edges reversed, BFS tree from
camera 0.

Per graph, on the simulator (:mod:`pipeline.distributed`), fault-free:

- ``first_estimate`` (eq. 20) and the K stage of both algorithms (Tree: Algorithm 1 step B;
  Minimal cycles: Algorithm 2), with their rounds, messages, messages per agent, and the
  K stage's ratio minimal-cycles / tree (the paper's Sec. 6.2 remark: "requires a greater
  amount of communication");
- step C from the first estimate, by Chebyshev (to 1e-9 rad of the centralised solution) and
  by Jacobi (capped at ``--jacobi-max`` iterations; beyond, the iterations to 1e-6 / 1e-9 are
  *predicted* from its measured asymptotic rate and marked so). Step C runs once per graph
  (the same system for both algorithms when their K classes agree, checked).
- one lossy run (loss 0.1 and 0.3, 400-camera grid) of each algorithm against its fault-free run.

The reference of the same run is the centralised step C (sparse LU, ``pipeline.so2``): every
time is also given as a ratio to it.

Outputs: ``distributed.csv`` (K stages), ``step_c.csv``, ``loss.csv``, ``curves.csv``,
``messages.png``, ``rounds.png``, ``step_c.png``, ``curves.png``, ``summary.txt``,
``meta.json``. Without ``--out`` they go to ``./bench-out/distributed-<timestamp>/``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import _common

__all__ = ["DEFAULT_SIZES", "add_arguments", "main", "measure_graph", "run"]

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
    family: str, size: int, seed: int, jacobi_max: int, step_c: bool = True
) -> tuple[list, list, list]:
    """K-stage rows, step-C rows and convergence-curve rows of one graph (step C only when
    ``step_c``)."""
    from pipeline.config import SO2Config
    from pipeline.distributed.minimal_cycles import minimal_cycles_k
    from pipeline.distributed.simulator import Clock, Faults
    from pipeline.distributed.step_c import StepCProblem, iterate, spectral_bounds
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
    k_hat = ks["minimal-cycles"]
    t0 = time.perf_counter()
    central = LaplacianSolver(g, SO2Config(solver="direct"))
    x_ref, _, _ = solve_step_c(g, k_hat, central, x0=theta_fe)
    x_ref = x_ref - x_ref[g.anchor]
    t_ref = time.perf_counter() - t0
    x_ref_tree, _, _ = solve_step_c(g, ks["tree"], central, x0=theta_fe)
    same_system = bool(np.max(np.abs(x_ref_tree - x_ref_tree[g.anchor] - x_ref)) < 1e-8)
    prob = StepCProblem.build(g, k_hat)
    c_rows, curves = [], []
    for method in ("chebyshev", "jacobi"):
        t0 = time.perf_counter()
        bounds = spectral_bounds(prob, g) if method == "chebyshev" else None
        cap = 400_000 if method == "chebyshev" else jacobi_max
        res = iterate(
            prob,
            theta_fe,
            x_ref,
            method=method,
            tolerance_rad=1e-9,
            max_iterations=cap,
            bounds=bounds,
        )
        t_c = time.perf_counter() - t0
        e = res.errors
        row = {
            **base,
            "method": method,
            "same_system_both_algorithms": same_system,
            "initial_error_rad": float(e[0]),
            "lambda_min": None if bounds is None else bounds[0] / 0.999,
            "iterations_done": e.size - 1,
            "time_s": round(t_c, 3),
            "reference_time_s": round(t_ref, 4),
            "ratio_to_reference": round(t_c / t_ref, 1),
        }
        k_last = e.size - 1
        span = min(200, k_last // 2)
        rate = (e[k_last] / e[k_last - span]) ** (1 / span) if span > 0 and e[k_last] > 0 else None
        row["asymptotic_rate"] = rate
        for tol, key in ((1e-6, "1e-6"), (1e-9, "1e-9")):
            it = res.to_tolerance[tol]
            predicted = False
            if it is None and rate is not None and 0 < rate < 1:
                it = int(k_last + np.ceil(np.log(tol / e[k_last]) / np.log(rate)))
                predicted = True
            row[f"iterations_to_{key}"] = it
            row[f"rounds_to_{key}"] = it  # one round per iteration (fault-free)
            row[f"messages_to_{key}"] = None if it is None else it * prob.num_entries
            row[f"predicted_{key}"] = predicted
        c_rows.append(row)
        idx = np.unique(np.round(np.geomspace(1, max(k_last, 1), 60)).astype(int))
        for i in np.concatenate([[0], idx[idx <= k_last]]):
            curves.append(
                {
                    "family": family,
                    "N": n,
                    "method": method,
                    "iteration": int(i),
                    "error_rad": float(e[i]),
                }
            )
    return k_rows, c_rows, curves


def _loss_rows(seed: int) -> list:
    from pipeline.distributed.run import simulate
    from pipeline.distributed.simulator import Faults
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
        default=5_000,
        help="Jacobi iteration cap (beyond: predicted from the measured rate)",
    )
    parser.add_argument(
        "--step-c-max-cameras",
        type=int,
        default=10_000,
        help="run step C only up to this many cameras (Chebyshev needs ~sqrt(N log N) "
        "rounds of 2M messages: 10^5 cameras took over 15 min on the shared machine)",
    )
    parser.add_argument("--no-loss", action="store_true", help="skip the lossy runs")


def _fmt_table(rows, cols) -> str:
    return _common.format_table([{c: r.get(c) for c in cols} for r in rows], cols)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; print the tables; write the outputs."""
    t_start = time.perf_counter()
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
                fam, size, args.seed, args.jacobi_max, n_est <= args.step_c_max_cameras
            )
            timings[f"{fam}-{size}"] = time.perf_counter() - t0
            k_rows += kr
            c_rows += cr
            curves += cu
            print(f"{fam} N={kr[0]['N']}: {timings[f'{fam}-{size}']:.1f} s", flush=True)
    loss_rows = [] if args.no_loss else _loss_rows(args.seed)
    _common.write_csv(out / "distributed.csv", k_rows)
    _common.write_csv(out / "step_c.csv", c_rows)
    _common.write_csv(out / "curves.csv", curves)
    if loss_rows:
        _common.write_csv(out / "loss.csv", loss_rows)
    k_cols = (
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
    c_cols = (
        "family",
        "N",
        "method",
        "iterations_to_1e-6",
        "predicted_1e-6",
        "iterations_to_1e-9",
        "predicted_1e-9",
        "messages_to_1e-9",
        "asymptotic_rate",
        "time_s",
        "ratio_to_reference",
        "same_system_both_algorithms",
    )
    text = [
        "K stage (fault-free; ratio = Minimal cycles / Tree messages):",
        _fmt_table(k_rows, k_cols),
        "",
        "Step C from the first estimate (one round and 2M messages per iteration):",
        _fmt_table(c_rows, c_cols),
    ]
    if loss_rows:
        text += ["", "Loss on the 20 x 20 grid:", _fmt_table(loss_rows, tuple(loss_rows[0]))]
    summary = "\n".join(text) + "\n"
    sys.stdout.write(summary)
    (out / "summary.txt").write_text(summary)
    series = []
    for fam in families:
        for alg in ("tree", "minimal-cycles"):
            rs = [r for r in k_rows if r["family"] == fam and r["algorithm"] == alg]
            if rs:
                series.append(
                    {
                        "label": f"{fam} {alg}",
                        "x": [r["N"] for r in rs],
                        "y": [r["k_messages"] for r in rs],
                    }
                )
    _common.plot_lines(
        out / "messages.png",
        series,
        xlabel="cameras N",
        ylabel="K-stage messages",
        title="K stage messages (fault-free)",
        logx=True,
        logy=True,
    )
    series = []
    for fam in families:
        for alg in ("tree", "minimal-cycles"):
            rs = [r for r in k_rows if r["family"] == fam and r["algorithm"] == alg]
            if rs:
                series.append(
                    {
                        "label": f"{fam} {alg}",
                        "x": [r["N"] for r in rs],
                        "y": [r["fe_rounds"] + r["k_rounds"] for r in rs],
                    }
                )
    _common.plot_lines(
        out / "rounds.png",
        series,
        xlabel="cameras N",
        ylabel="rounds (first estimate + K)",
        title="Rounds before step C",
        logx=True,
        logy=True,
    )
    series = []
    for fam in families:
        for method in ("chebyshev", "jacobi"):
            rs = [
                r
                for r in c_rows
                if r["family"] == fam and r["method"] == method and r["iterations_to_1e-9"]
            ]
            if rs:
                series.append(
                    {
                        "label": f"{fam} {method} (to 1e-9)",
                        "x": [r["N"] for r in rs],
                        "y": [r["iterations_to_1e-9"] for r in rs],
                    }
                )
    _common.plot_lines(
        out / "step_c.png",
        series,
        xlabel="cameras N",
        ylabel="rounds to 1e-9 rad (Jacobi beyond the cap: predicted)",
        title="Step C rounds",
        logx=True,
        logy=True,
    )
    series = []
    big = {}
    for r in curves:
        big[r["family"]] = max(big.get(r["family"], 0), r["N"])
    for fam, n in big.items():
        for method in ("chebyshev", "jacobi"):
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
    timings["total"] = time.perf_counter() - t_start
    _common.write_meta(
        out,
        command=sys.argv,
        seeds={"seed": args.seed},
        timings_s=timings,
        extra={"families": families, "sizes": DEFAULT_SIZES, "jacobi_max": args.jacobi_max},
    )
    print(f"wrote {out} in {timings['total']:.0f} s")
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
