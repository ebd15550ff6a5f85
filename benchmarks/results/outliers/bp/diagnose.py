"""Diagnostics of the min-sum BP start (branch robustbp); run at commit 66c17d7, where
``pipeline.so2.robust.min_sum_bp`` and the ``so2.robust_bp_*`` keys exist:

    git checkout 66c17d7
    python benchmarks/results/outliers/bp/diagnose.py off  /tmp/bp/off.json
    python benchmarks/results/outliers/bp/diagnose.py on   /tmp/bp/on.json [--bp-c 3.5] \
        [--tls-c 2.0] [--bins 32]
    python benchmarks/results/outliers/bp/diagnose.py compare /tmp/bp/off.json /tmp/bp/on.json
    python benchmarks/results/outliers/bp/diagnose.py true-sigma -
    python benchmarks/results/outliers/bp/diagnose.py step6 -

Per draw of ``camnet bench outliers`` (pi/8; grid, triangular, rgg; p = 0.05, 0.1, 0.2; 20
trials; the same seeds): the robust estimate's W_al and truncated cost, and the truncated
cost of the truth's basin (``tls_descent`` from the true yaws at the same ``s`` and ``c``).
"""

import argparse
import json

import numpy as np

import pipeline.so2.robust as R
from benchmarks import _common
from benchmarks.outliers import NOISES, TOPOLOGIES, draw_problem, w_aligned
from pipeline.config import SO2Config
from pipeline.geometry.angles import wrap

CASES = [(t, p) for t in ("grid", "triangular", "rgg") for p in (0.05, 0.1, 0.2)]


def problem(topo, p, trial, noise="pi8"):
    rng = _common.trial_rng(
        0, TOPOLOGIES[topo], int(round(NOISES[noise] * 1e6)), int(round(p * 1000)), trial
    )
    return draw_problem(topo, 10, NOISES[noise], p, rng)


def vortices(theta_hat, theta, n=10):
    """Grid only: unit squares around which the error ``wrap(theta_hat - theta)`` winds
    (camera ``i n + j`` at row i, column j)."""
    d = wrap(theta_hat - theta).reshape(n, n)
    loop = [d[:-1, :-1], d[:-1, 1:], d[1:, 1:], d[1:, :-1], d[:-1, :-1]]
    turns = sum(wrap(loop[k + 1] - loop[k]) for k in range(4)) / (2 * np.pi)
    return int(np.abs(np.rint(turns)).sum())


def measure(args):
    if args.bp_c is not None:  # BP on another truncation than step 5's descent
        bp = R.min_sum_bp
        R.min_sum_bp = lambda g, s, c, *a: bp(g, s, args.bp_c, *a)
    cfg = SO2Config(
        method="robust",
        yaw_std="none",
        robust_tls_sigmas=args.tls_c,
        robust_bp_bins=args.bins,
        robust_bp_max_cameras=0 if args.mode == "off" else 2000,
    )
    rows = []
    for topo, p in CASES:
        for trial in range(20):
            graph, theta, _ = problem(topo, p, trial)
            est, info = R.estimate_robust(graph, cfg)
            s = info.scale_rad
            cost_truth = R.tls_descent(graph, theta, s, args.tls_c, cfg)[2]
            rows.append(
                dict(
                    topo=topo,
                    p=p,
                    trial=trial,
                    W_al=w_aligned(est.yaw_rad, theta)[1],
                    cost=R.tls_cost(graph, est.yaw_rad, s, args.tls_c),
                    cost_truth_basin=cost_truth,
                    candidate=info.candidate,
                    vortices=vortices(est.yaw_rad, theta) if topo == "grid" else None,
                )
            )
    json.dump(rows, open(args.out, "w"))


def true_sigma():
    """BP + TLS alone with the true sigma (uniform noise: eps_bar / sqrt(3)) at c = 2, 2.5,
    3: draws whose cost is below the truth's basin with W_al > 0.5, and the mean W_al."""
    cfg = SO2Config(method="robust", yaw_std="none")
    sigma = NOISES["pi8"] / np.sqrt(3.0)
    for topo, p in (("grid", 0.2), ("rgg", 0.1), ("rgg", 0.2)):
        for c in (2.0, 2.5, 3.0):
            wrong, w_al = 0, []
            for trial in range(20):
                graph, theta, _ = problem(topo, p, trial)
                cost_truth = R.tls_descent(graph, theta, sigma, c, cfg)[2]
                start, _ = R.min_sum_bp(graph, sigma, c, 64, 60, 0.5)
                est, _, cost, _ = R.tls_descent(graph, start, sigma, c, cfg)
                w_al.append(w_aligned(est, theta)[1])
                wrong += cost < cost_truth - 1e-6 and w_al[-1] > 0.5
            print(
                f"{topo} p {p} c {c}: below the truth's basin with W_al > 0.5 in {wrong} / 20, "
                f"mean W_al {np.mean(w_al):.3f}"
            )


def step6():
    """pi/3: BP of the untruncated wrapped cost V (every edge within c) on the kept edges as
    one more start of step 6's descent, taken where its V is lower; W and W_al before and
    after, and BP's time."""
    import time

    from pipeline.so2.step_c import LaplacianSolver

    cfg = SO2Config(method="robust", yaw_std="none")
    for topo in ("grid", "triangular", "rgg"):
        for p in (0.0, 0.1):
            before, after, seconds, taken = [], [], [], 0
            for trial in range(20):
                graph, theta, _ = problem(topo, p, trial, "pi3")
                est, info = R.estimate_robust(graph, cfg)
                new = est.yaw_rad
                if "ambiguous" in info.path:
                    sub = R._edge_subgraph(graph, ~info.rejected)
                    s = info.scale_rad
                    c_all = np.pi * np.sqrt(sub.weight.max()) / s * 1.0001
                    t0 = time.perf_counter()
                    start, _ = R.min_sum_bp(sub, s, c_all, 64, 60, 0.5)
                    th_d, _, v_d, _ = R.descend_wrapped_cost(
                        sub, start, LaplacianSolver(sub, cfg), 50
                    )
                    seconds.append(time.perf_counter() - t0)
                    if v_d < R.wrapped_cost(sub, est.yaw_rad, sub.weight):
                        new, taken = th_d, taken + 1
                before.append(w_aligned(est.yaw_rad, theta))
                after.append(w_aligned(new, theta))
            b, a = np.array(before), np.array(after)
            d = a[:, 1] - b[:, 1]
            print(
                f"{topo} pi/3 p {p}: W {b[:, 0].mean():.3f} -> {a[:, 0].mean():.3f}, W_al "
                f"{b[:, 1].mean():.3f} -> {a[:, 1].mean():.3f} (paired {d.mean():+.3f} +- "
                f"{d.std(ddof=1) / np.sqrt(d.size):.3f}); taken in {taken} of {len(seconds)} "
                f"ambiguous draws; BP + descent median {np.median(seconds or [0]):.3f} s"
            )


def compare(a_path, b_path):
    a, b = json.load(open(a_path)), json.load(open(b_path))
    for topo, p in CASES:
        ra = [r for r in a if (r["topo"], r["p"]) == (topo, p)]
        rb = [r for r in b if (r["topo"], r["p"]) == (topo, p)]
        wa, wb = np.array([r["W_al"] for r in ra]), np.array([r["W_al"] for r in rb])
        ca, cb = np.array([r["cost"] for r in ra]), np.array([r["cost"] for r in rb])
        ct = np.array([r["cost_truth_basin"] for r in ra])
        d = wb - wa
        print(
            f"{topo:10s} p {p:4}: W_al {wa.mean():.3f} ({(wa > 1).sum()}) -> {wb.mean():.3f} "
            f"({(wb > 1).sum()}), paired {d.mean():+.3f} +- {d.std(ddof=1) / np.sqrt(d.size):.3f}; "
            f"cost <= truth's basin {(ca <= ct + 1e-6).sum()} -> {(cb <= ct + 1e-6).sum()} / 20, "
            f"below it with W_al > 0.5 {((ca < ct - 1e-6) & (wa > 0.5)).sum()} -> "
            f"{((cb < ct - 1e-6) & (wb > 0.5)).sum()}"
        )
        if topo == "grid":
            va = [r["vortices"] for r in ra if r["W_al"] > 0.5]
            vb = [r["vortices"] for r in rb if r["W_al"] > 0.5]
            print(f"    vortices of the draws with W_al > 0.5: {va} -> {vb}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["off", "on", "compare", "true-sigma", "step6"])
    ap.add_argument("out")
    ap.add_argument("other", nargs="?")
    ap.add_argument("--bp-c", type=float, default=None)
    ap.add_argument("--tls-c", type=float, default=2.5)
    ap.add_argument("--bins", type=int, default=64)
    args = ap.parse_args()
    if args.mode == "compare":
        compare(args.out, args.other)
    elif args.mode == "true-sigma":
        true_sigma()
    elif args.mode == "step6":
        step6()
    else:
        measure(args)
