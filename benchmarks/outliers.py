"""``camnet bench outliers``: every estimator on the same draws with outlier edges.

Draws (camnet issue 12): a topology (``grid``: the n x n grid; ``triangular``: the n x n
triangular lattice; ``rgg``: a random geometric graph of n^2 cameras, mean degree 6), true
yaws uniform on ``[-pi, pi)`` (anchor 0), uniform noise on ``[-eps_bar, eps_bar]`` (paper
Sec. 8), then a fraction ``p`` of the edges (``round(p M)``, drawn without replacement)
replaced by uniform random angles on ``[-pi, pi)``. Seeds depend on (base seed, topology,
noise, p, trial) only (:func:`benchmarks._common.trial_rng`), so every method sees the same
measurements.

Figures per (topology, eps_bar, p, method): mean W (eq. 3, anchored) and W_al (the mean
squared wrapped error after the best common offset, the circular mean of the differences),
each with its standard error, the trials with ``W_al > 1``, the median time per trial, and
for the robust estimator the outliers found (``outlier_recall``; ``recall_detectable``: among
the outliers outside the inlier noise's support ``[-eps_bar, eps_bar]``, the others being
draws an inlier could have given) and inlier edges rejected. References
(``benchmarks/references.py``): GTSAM Shonan2 and pycolmap's gravity rotation averaging,
where installed (left out by ``--no-references``), and ``oracle`` (:func:`oracle_estimate`:
the known outlier mask and a start at the truth; a floor, not a method). For the camnet
methods, the K-class certificate ``result.json`` would give
(:func:`pipeline.so2.certificate.certify_estimate`, relative weights): ``cert_guaranteed`` and
``cert_conditional`` count the trials of each status, ``cert_guaranteed_W_al_max`` is the
largest W_al among the guaranteed ones (a certificate that says guaranteed on a wrong
estimate shows here).

Outputs: ``trials.csv`` (one row per trial and method), ``summary.csv``, ``summary.txt``
(the table and the issue's targets checked), ``meta.json``, in ``--out`` (default
``./bench-out/outliers-<timestamp>/``). Also runnable as ``python -m benchmarks.outliers``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from benchmarks import _common
from pipeline.geometry.angles import wrap

__all__ = [
    "CAMNET_METHODS",
    "ORACLE",
    "add_arguments",
    "certificate_status",
    "draw_problem",
    "oracle_estimate",
    "run",
    "run_outliers",
    "w_aligned",
]

logger = logging.getLogger(__name__)

CAMNET_METHODS = ("robust", "minimal-cycles", "tree", "fl", "spectral")
TOPOLOGIES = {"grid": 1, "triangular": 2, "rgg": 3}
NOISES = {"pi8": math.pi / 8, "pi3": math.pi / 3}
DEFAULT_PS = (0.0, 0.05, 0.1, 0.2, 0.3)
#: The known-mask reference (:func:`oracle_estimate`).
ORACLE = "oracle"


def draw_problem(topology: str, size: int, eps_bar_rad: float, p: float, rng):
    """One trial: ``(graph, theta_bar, outlier_mask)``.

    Draw order: topology (rgg only), theta, noise (:func:`synth.graphs.make_measurements`),
    then the outlier edges and their angles.
    """
    from synth.graphs import make_measurements, random_geometric
    from synth.graphs import topology as topo_of

    if topology == "rgg":
        topo = random_geometric(n=size * size, rng=rng)
    else:
        topo = topo_of(topology, size=size)
    graph, truth = make_measurements(topo, rng=rng, eps_bar=eps_bar_rad)
    m = graph.num_edges
    n_out = int(round(p * m))
    mask = np.zeros(m, dtype=bool)
    if n_out:
        idx = rng.choice(m, size=n_out, replace=False)
        mask[idx] = True
        eta = graph.eta_rad.copy()
        eta[idx] = rng.uniform(-np.pi, np.pi, n_out)
        graph = dataclasses.replace(graph, eta_rad=eta)
    return graph, truth.theta_rad, mask


def w_aligned(theta_hat: np.ndarray, theta_bar: np.ndarray) -> tuple[float, float]:
    """``(W, W_al)``: eq. (3) anchored, and after the best common offset (circular mean).

    >>> w, wal = w_aligned(np.array([0.0, 1.1, 2.1]), np.array([0.0, 1.0, 2.0]))
    >>> round(w, 6), round(wal, 6)
    (0.006667, 0.002222)
    """
    d = wrap(np.asarray(theta_hat, dtype=np.float64) - np.asarray(theta_bar, dtype=np.float64))
    off = math.atan2(float(np.mean(np.sin(d))), float(np.mean(np.cos(d))))
    return float(np.mean(d**2)), float(np.mean(wrap(d - off) ** 2))


def oracle_estimate(graph, theta_bar: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The ``oracle`` reference (not a method): what a perfect outlier detector and a perfect
    K decision leave.

    The true inlier edges (``~mask``), completed by outlier edges in edge order where the
    inliers do not connect the graph (a part joined only by outliers cannot be placed from
    the data: any estimator puts it where an outlier says), then the descent of ``V`` on those
    edges (:func:`pipeline.so2.robust.descend_wrapped_cost`) from the true yaws: the local
    minimum of the wrapped least-squares cost in the truth's basin.
    """
    from pipeline.config import SO2Config
    from pipeline.graph.measurement_graph import MeasurementGraph
    from pipeline.so2.robust import descend_wrapped_cost, reconnect_edges
    from pipeline.so2.step_c import LaplacianSolver

    keep = reconnect_edges(graph, ~mask, np.arange(graph.num_edges))
    idx = np.flatnonzero(keep)
    sub = MeasurementGraph(
        graph.camera_ids,
        graph.source[idx],
        graph.target[idx],
        graph.eta_rad[idx],
        graph.weight[idx],
        anchor=graph.anchor,
    )
    cfg = SO2Config(yaw_std="none")
    theta0 = np.asarray(theta_bar, dtype=np.float64)
    theta, _, _, _ = descend_wrapped_cost(sub, theta0, LaplacianSolver(sub, cfg), 200)
    return theta


def _camnet_runner(method: str) -> Callable:
    from pipeline.config import SO2Config
    from pipeline.so2.estimate import estimate_yaws

    cfg = SO2Config(method=method, yaw_std="none")

    def solve(graph):
        est, info = estimate_yaws(graph, cfg)
        rejected = getattr(info, "rejected", None)
        return est.yaw_rad, rejected, (est.k, info)

    return solve


def certificate_status(graph, k: np.ndarray, info) -> str:
    """The status of the K-class certificate ``camnet estimate`` writes for this estimate
    (relative weights, default settings; :func:`pipeline.so2.certificate.certify_estimate`)."""
    from pipeline.config import SO2Config
    from pipeline.so2.certificate import certify_estimate

    rejected = getattr(info, "rejected", None)
    cert = certify_estimate(
        graph,
        k,
        SO2Config(),
        used=None if rejected is None else ~rejected,
        variance_factor=info.variance_factor,
        scale_rad=getattr(info, "scale_rad", None),
    )
    return cert.status


def _reference_runner(name: str) -> Callable:
    from benchmarks import references as refs

    fn = refs.REFERENCE_SOLVERS[name][0]
    return lambda graph: (fn(graph), None, None)


def _runner(method: str) -> Callable:
    if method == ORACLE:
        return None
    return _camnet_runner(method) if method in CAMNET_METHODS else _reference_runner(method)


def run_outliers(
    *,
    out_dir: str | Path,
    methods: Sequence[str],
    topologies: Sequence[str] = ("grid", "triangular", "rgg"),
    size: int = 10,
    noises: Sequence[str] = ("pi8", "pi3"),
    ps: Sequence[float] = DEFAULT_PS,
    trials: int = 50,
    seed: int = 0,
    pi3_ps: Sequence[float] | None = None,
    command: str = "",
) -> dict:
    """Run every (topology, noise, p) case with ``trials`` draws and every method.

    ``pi3_ps`` restricts the outlier fractions at pi/3 (default: all of ``ps``).

    Returns
    -------
    dict
        ``{"trials": rows, "summary": rows, "files": {...}}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runners = {m: _runner(m) for m in methods}
    rows: list[dict] = []
    t_start = time.perf_counter()
    for topo in topologies:
        for noise in noises:
            for p in ps if (noise != "pi3" or pi3_ps is None) else pi3_ps:
                for trial in range(trials):
                    rng = _common.trial_rng(
                        seed,
                        TOPOLOGIES[topo],
                        int(round(NOISES[noise] * 1e6)),
                        int(round(p * 1000)),
                        trial,
                    )
                    graph, theta_bar, mask = draw_problem(topo, size, NOISES[noise], p, rng)
                    # Outliers outside the inlier noise's support [-eps_bar, eps_bar]: the
                    # others are draws an inlier could have given (no test can find them).
                    err = np.abs(
                        wrap(graph.eta_rad - theta_bar[graph.source] + theta_bar[graph.target])
                    )
                    detectable = mask & (err > NOISES[noise])
                    for m in methods:
                        t0 = time.perf_counter()
                        status = "ok"
                        extra = None
                        try:
                            if m == ORACLE:
                                theta, rejected = oracle_estimate(graph, theta_bar, mask), None
                            else:
                                theta, rejected, extra = runners[m](graph)
                        except Exception as exc:  # a reference library may raise
                            status = f"failed: {type(exc).__name__}: {exc}"[:200]
                            theta, rejected = None, None
                        dt = time.perf_counter() - t0
                        row = {
                            "topology": topo,
                            "noise": noise,
                            "p": p,
                            "trial": trial,
                            "method": m,
                            "N": graph.num_cameras,
                            "M": graph.num_edges,
                            "outliers": int(mask.sum()),
                            "status": status,
                            "time_s": dt,
                            "W": None,
                            "W_al": None,
                            "outliers_detectable": int(detectable.sum()),
                            "found": None,
                            "found_detectable": None,
                            "false_rejects": None,
                            "certificate": None,
                        }
                        if extra is not None:
                            row["certificate"] = certificate_status(graph, *extra)
                        if theta is not None:
                            row["W"], row["W_al"] = w_aligned(theta, theta_bar)
                        if rejected is not None:
                            row["found"] = int(np.sum(rejected & mask))
                            row["found_detectable"] = int(np.sum(rejected & detectable))
                            row["false_rejects"] = int(np.sum(rejected & ~mask))
                        rows.append(row)
                logger.info(
                    "outliers: %s %s p=%g done (%.0f s)",
                    topo,
                    noise,
                    p,
                    time.perf_counter() - t_start,
                )
    summary = _summarise(rows, methods)
    files = _write(
        out, rows, summary, methods, command, seed, trials, size, time.perf_counter() - t_start
    )
    return {"trials": rows, "summary": summary, "files": files}


def _se(x: np.ndarray) -> float:
    return float(np.std(x, ddof=1) / np.sqrt(x.size)) if x.size > 1 else float("nan")


def _summarise(rows: list[dict], methods: Sequence[str]) -> list[dict]:
    keys = []
    for r in rows:
        k = (r["topology"], r["noise"], r["p"], r["method"])
        if k not in keys:
            keys.append(k)
    out = []
    for topo, noise, p, m in keys:
        sel = [
            r
            for r in rows
            if (r["topology"], r["noise"], r["p"], r["method"]) == (topo, noise, p, m)
        ]
        ok = [r for r in sel if r["status"] == "ok"]
        w = np.array([r["W"] for r in ok])
        wal = np.array([r["W_al"] for r in ok])
        n = len(ok)
        row = {
            "topology": topo,
            "noise": noise,
            "p": p,
            "method": m,
            "trials": len(sel),
            "failed": len(sel) - n,
            "W_mean": float(w.mean()) if n else None,
            "W_se": _se(w) if n else None,
            "W_al_mean": float(wal.mean()) if n else None,
            "W_al_se": _se(wal) if n else None,
            "W_al_gt1": int(np.sum(wal > 1)) if n else None,
            "time_median_s": float(np.median([r["time_s"] for r in ok])) if n else None,
        }
        if ok and ok[0]["found"] is not None:
            out_n = sum(r["outliers"] for r in ok)
            row["outlier_recall"] = (sum(r["found"] for r in ok) / out_n) if out_n else None
            det_n = sum(r["outliers_detectable"] for r in ok)
            row["recall_detectable"] = (
                (sum(r["found_detectable"] for r in ok) / det_n) if det_n else None
            )
            row["false_rejects_mean"] = float(np.mean([r["false_rejects"] for r in ok]))
        if ok and ok[0].get("certificate") is not None:
            g = [r for r in ok if r["certificate"] == "guaranteed"]
            row["cert_guaranteed"] = len(g)
            row["cert_conditional"] = sum(r["certificate"] == "conditional" for r in ok)
            row["cert_guaranteed_W_al_max"] = max(r["W_al"] for r in g) if g else None
        out.append(row)
    return out


def check_targets(summary: list[dict]) -> list[str]:
    """The issue's targets for the robust estimator, one line each with PASS / FAIL."""
    by = {(r["topology"], r["noise"], r["p"], r["method"]): r for r in summary}
    lines = []
    for topo in dict.fromkeys(r["topology"] for r in summary):

        def rb(noise, p, topo=topo):
            return by.get((topo, noise, p, "robust"))

        def mc(noise, p, topo=topo):
            return by.get((topo, noise, p, "minimal-cycles"))

        clean, r20 = rb("pi8", 0.0), rb("pi8", 0.2)
        if clean and r20:
            ok = r20["W_al_mean"] <= 2 * clean["W_al_mean"]
            lines.append(
                f"{topo}: pi/8 p=0.2 mean W_al {r20['W_al_mean']:.4f} <= 2 x clean "
                f"{clean['W_al_mean']:.4f}: {'PASS' if ok else 'FAIL'}"
            )
        for p in (0.0, 0.05, 0.1):
            r = rb("pi8", p)
            if r:
                lines.append(
                    f"{topo}: pi/8 p={p:g} seeds with W_al > 1: {r['W_al_gt1']}: "
                    f"{'PASS' if r['W_al_gt1'] == 0 else 'FAIL'}"
                )
        certs = [
            r
            for r in summary
            if r["topology"] == topo and r["method"] == "robust" and "cert_guaranteed" in r
        ]
        if certs:
            n_g = sum(r["cert_guaranteed"] for r in certs)
            n_c = sum(r["cert_conditional"] for r in certs)
            worst = [r["cert_guaranteed_W_al_max"] for r in certs if r["cert_guaranteed"]]
            lines.append(
                f"{topo}: certificate of the robust default: guaranteed in {n_g}, conditional "
                f"in {n_c} of {sum(r['trials'] - r['failed'] for r in certs)} trials; largest "
                f"W_al among the guaranteed {max(worst) if worst else float('nan'):.4f}"
            )
        r3 = rb("pi3", 0.0)
        if r3 and topo == "grid":
            lines.append(
                f"{topo}: pi/3 p=0 mean W {r3['W_mean']:.4f} <= 0.75: "
                f"{'PASS' if r3['W_mean'] <= 0.75 else 'FAIL'}"
            )
        if clean and mc("pi8", 0.0):
            m0 = mc("pi8", 0.0)
            dw = clean["W_mean"] - m0["W_mean"]
            ratio = clean["time_median_s"] / m0["time_median_s"]
            lines.append(
                f"{topo}: pi/8 p=0 W {clean['W_mean']:.5f} vs Minimal cycles {m0['W_mean']:.5f} "
                f"(difference {dw:+.2e}, 1 s.e. {m0['W_se']:.2e}): "
                f"{'PASS' if abs(dw) <= m0['W_se'] else 'FAIL'}; time ratio {ratio:.2f} (<= 3: "
                f"{'PASS' if ratio <= 3 else 'FAIL'})"
            )
    return lines


def _table(summary: list[dict]) -> str:
    cols = [
        "topology",
        "noise",
        "p",
        "method",
        "trials",
        "failed",
        "W_mean",
        "W_se",
        "W_al_mean",
        "W_al_se",
        "W_al_gt1",
        "time_median_s",
        "outlier_recall",
        "recall_detectable",
        "false_rejects_mean",
        "cert_guaranteed",
        "cert_conditional",
        "cert_guaranteed_W_al_max",
    ]
    return _common.format_table(summary, cols)


def _write(out: Path, rows, summary, methods, command, seed, trials, size, wall_s) -> dict:
    files = {
        "trials": out / "trials.csv",
        "summary": out / "summary.csv",
        "text": out / "summary.txt",
        "meta": out / "meta.json",
    }
    _common.write_csv(files["trials"], rows)
    _common.write_csv(files["summary"], summary)
    text = (
        _table(summary)
        + "\n\nTargets (camnet issue 12):\n"
        + "\n".join(check_targets(summary))
        + "\n"
    )
    files["text"].write_text(text)
    _common.write_meta(
        out,
        command=command,
        seeds={"base": seed, "trial": "trial_rng(base, topology, eps_bar*1e6, p*1000, trial)"},
        timings_s={"wall": wall_s},
        extra={"trials": trials, "size": size, "methods": list(methods)},
    )
    return files


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench outliers`` (``--out``, ``--seed``, ``--trials`` are common)."""
    parser.add_argument(
        "--methods",
        default=None,
        help="comma-separated methods (default: every camnet method, oracle, and the "
        "installed references shonan2, pycolmap-gravity)",
    )
    parser.add_argument(
        "--topologies",
        default="grid,triangular,rgg",
        help="comma-separated: grid, triangular, rgg (default all)",
    )
    parser.add_argument(
        "--size", type=int, default=10, help="side n (n x n cameras; rgg: n^2 cameras), default 10"
    )
    parser.add_argument("--noises", default="pi8,pi3", help="pi8 and/or pi3 (default both)")
    parser.add_argument(
        "--ps",
        default=",".join(map(str, DEFAULT_PS)),
        help="outlier fractions (default 0,0.05,0.1,0.2,0.3)",
    )
    parser.add_argument(
        "--pi3-ps", default=None, help="outlier fractions at pi/3 (default: those of --ps)"
    )
    parser.add_argument(
        "--no-references",
        action="store_true",
        help="leave out GTSAM / pycolmap even where installed",
    )


def run(args: argparse.Namespace) -> int:
    """``camnet bench outliers``: run, print the table and the targets."""
    from benchmarks import references as refs

    if args.methods:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    else:
        methods = [*CAMNET_METHODS, ORACLE]
        if not args.no_references:
            methods += [
                m for m in ("shonan2", "pycolmap-gravity") if m in refs.available_references()
            ]
    unknown = [
        m
        for m in methods
        if m not in CAMNET_METHODS and m not in refs.REFERENCE_SOLVERS and m != ORACLE
    ]
    if unknown:
        raise SystemExit(f"bench outliers: unknown method(s) {', '.join(unknown)}")
    out = Path(args.out) if args.out else _common.default_out_dir("outliers")
    res = run_outliers(
        out_dir=out,
        methods=methods,
        topologies=[t.strip() for t in args.topologies.split(",")],
        size=args.size,
        noises=[n.strip() for n in args.noises.split(",")],
        ps=[float(x) for x in args.ps.split(",")],
        pi3_ps=None if args.pi3_ps is None else [float(x) for x in args.pi3_ps.split(",")],
        trials=args.trials or 50,
        seed=args.seed,
        command=" ".join(sys.argv),
    )
    sys.stdout.write(res["files"]["text"].read_text())
    sys.stdout.write(f"wrote {out}\n")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.outliers")
    p.add_argument("--out", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trials", type=int, default=None)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    raise SystemExit(main())
