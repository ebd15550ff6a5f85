"""``camnet bench scale``: time and memory per stage up to a million cameras.

Cases: square grids of ``100^2``, ``300^2``, ``1000^2`` cameras and random geometric graphs of
``10^4``, ``10^5``, ``10^6`` cameras (mean degree about 6, connected), noise ``eps_e`` uniform on
``[-pi/8, pi/8]``, ``theta`` uniform with the anchor at 0 (the paper's Sec. 8 protocol at scale).

Each (case, estimator) runs in a fresh Python subprocess (:func:`benchmarks._common.run_case`)
that builds the graph from the seed, runs the estimator, and then, on the same graph in the
same process, one reference solve: the anchored weighted Laplacian (the step-C normal equations,
paper eq. 16, with the true ``K_bar``) by pyamg smoothed aggregation + CG to a relative residual
of 1e-10 (:func:`benchmarks.references.laplacian_reference_solve`). Every stage time is printed
as a ratio to that reference (``ratio_*``, wall time), and the whole estimate also as a ratio
of process CPU times (``ratio_cpu``, ``time.process_time``), which is the steadier figure on a
shared machine where other jobs stretch wall times. Peak memory is the child's ``ru_maxrss`` right after the estimator
(it includes the interpreter, imports and the graph; the ``rss_graph_mb`` column is the same
figure right after building the graph). A case that exceeds ``--budget-s`` is killed and
reported as "did not finish"; larger cases of the same family are then skipped for that
estimator.

Outputs in ``--out``: ``scale.csv``, ``scale_time.png`` (end-to-end time vs N per estimator),
``scale_ratio.png`` (time / reference) and ``meta.json``.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import resource
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks import _common
from benchmarks import references as refs
from pipeline.geometry.angles import wrap

__all__ = [
    "CAMNET_METHODS",
    "CASES",
    "SMOKE_CASES",
    "SPECTRAL_LOCALISATION_DIVISORS",
    "SPECTRAL_LOCALISATION_SIDES",
    "SPECTRAL_TOLERANCES",
    "SPECTRAL_TOLERANCE_CASES",
    "add_arguments",
    "measure_case",
    "merge_scale_runs",
    "read_scale_csv",
    "run",
    "run_scale",
    "spectral_tolerance_study",
]

logger = logging.getLogger(__name__)

#: case name -> (family, size): ``size`` is the grid side or the number of cameras.
CASES = {
    "grid-100": ("grid", 100),
    "grid-300": ("grid", 300),
    "grid-1000": ("grid", 1000),
    "rgg-1e4": ("rgg", 10_000),
    "rgg-1e5": ("rgg", 100_000),
    "rgg-1e6": ("rgg", 1_000_000),
}
#: Tiny cases for smoke tests (``--sizes grid-20,rgg-500``); not run by default.
SMOKE_CASES = {"grid-20": ("grid", 20), "rgg-500": ("rgg", 500)}
_ALL_CASES = {**CASES, **SMOKE_CASES}

#: camnet estimators measured here: name -> SO2Config keyword arguments.
CAMNET_METHODS = {
    "minimal-cycles": {"method": "minimal-cycles"},
    "robust": {"method": "robust"},
    "tree": {"method": "tree"},
    "spectral": {"method": "spectral"},
    "fl-minimal": {"method": "fl", "fl_cycles": "minimal"},
}

COLUMNS = (
    "case",
    "family",
    "N",
    "M",
    "method",
    "status",
    "W",
    "W_true_K",
    "k_class_ok",
    "cycles_max_length",
    "cycles_long",
    "cycles_eps_ge_pi",
    "cycles_k_wrong",
    "tree_s",
    "cycles_s",
    "k_s",
    "step_c_s",
    "estimate_s",
    "ref_s",
    "ratio_tree",
    "ratio_cycles",
    "ratio_k",
    "ratio_step_c",
    "ratio_total",
    "estimate_cpu_s",
    "ref_cpu_s",
    "ratio_cpu",
    "ref_setup_s",
    "ref_solve_s",
    "ref_iterations",
    "ref_rel_residual",
    "build_s",
    "warmup_s",
    "rss_graph_mb",
    "peak_rss_mb",
    "wall_s",
    "solver",
    "iterations",
    "converged",
    "solver_residual",
    "note",
    "source",
)
_TABLE = (
    "case",
    "N",
    "method",
    "status",
    "W",
    "W_true_K",
    "k_class_ok",
    "cycles_eps_ge_pi",
    "cycles_k_wrong",
    "tree_s",
    "cycles_s",
    "k_s",
    "step_c_s",
    "estimate_s",
    "ref_s",
    "ratio_total",
    "ratio_cpu",
    "peak_rss_mb",
)

EPS_BAR_RAD = math.pi / 8


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _build(family: str, size: int, seed: int):
    """The case's ``(graph, truth)``: grid side ``size`` or ``size`` RGG cameras."""
    from synth.graphs import make_measurements, random_geometric, square_grid

    rng = _common.trial_rng(seed, 0 if family == "grid" else 1, size)
    if family == "grid":
        topo = square_grid(n=size)
    else:
        topo = random_geometric(n=size, rng=rng, mean_degree=6.0)
    return make_measurements(topo, rng=rng, eps_bar=EPS_BAR_RAD)


def _cycle_diagnosis(graph, truth, cfg, k_hat: np.ndarray) -> dict:
    """Why a K class is wrong: per cycle of the estimator's T-minimal basis (rebuilt, untimed).

    ``cycles_eps_ge_pi`` counts the cycles whose noise sum ``|r_h eps|`` is at least pi: on
    them the rounding of Algorithm 2 cannot find ``r_h K_bar`` (Remark 5.1; the cycle's
    misclosure is ``r_h eps`` mod 2 pi, which rounds to the other integer). A method that
    weighs all cycles jointly can still be right there (GTSAM's fastSync keeps the K class on
    RGG 10^4). ``cycles_k_wrong`` counts the cycles with ``r_h K_hat != r_h K_bar``; when the
    two are equal the rounding went wrong only where Remark 5.1 says it must.
    """
    from pipeline.graph.arrays import adjacency
    from pipeline.graph.cycles import minimal_cycles
    from pipeline.graph.trees import spanning_tree

    adj = adjacency(graph)
    tree = spanning_tree(graph, cfg.tree, grid_cols=cfg.grid_cols, adj=adj)
    basis = minimal_cycles(graph, tree, adj, exact_max_length=cfg.minimal_exact_max_length)
    r_eps = basis.R @ np.asarray(truth.eps_rad, dtype=np.float64)
    dk = basis.R @ (np.asarray(k_hat, dtype=np.int64) - np.asarray(truth.k_bar, dtype=np.int64))
    return {
        "cycles_max_length": basis.max_length,
        "cycles_long": int(np.count_nonzero(basis.lengths > cfg.minimal_exact_max_length)),
        "cycles_eps_ge_pi": int(np.count_nonzero(np.abs(r_eps) >= math.pi)),
        "cycles_k_wrong": int(np.count_nonzero(dk)),
    }


def measure_case(*, family: str, size: int, method: str, seed: int = 0) -> dict:
    """Build one case's graph, run one estimator and the reference solve; return figures.

    Runs inside the :func:`benchmarks._common.run_case` subprocess; all times in seconds.

    Parameters
    ----------
    family : {"grid", "rgg"}
    size : int
        Grid side (``N = size^2``) or number of cameras of the random geometric graph.
    method : str
        A :data:`CAMNET_METHODS` name, a :data:`benchmarks.references.REFERENCE_SOLVERS`
        name, or ``"reference"`` (the Laplacian solve alone, for its memory).
    seed : int
        Base seed of the graph (the same graph for every method).

    Returns
    -------
    dict
        N, M, W, k_class_ok, stage times, reference times, rss figures.
    """
    from benchmarks.paper import k_of_region, w_index
    from pipeline.config import SO2Config
    from pipeline.so2.estimate import estimate_yaws

    cfg = SO2Config(yaw_std="none", **CAMNET_METHODS.get(method, {}))
    # Warm-up on a small graph of the same family: numba compilation and first-call costs
    # are paid once per process, not per solve, and are reported apart (warmup_s).
    t0 = time.perf_counter()
    if method != "reference":
        small, _ = _build(family, 8 if family == "grid" else 64, seed)
        if method in CAMNET_METHODS:
            estimate_yaws(small, cfg)
        else:
            refs.REFERENCE_SOLVERS[method][0](small)
    warmup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    graph, truth = _build(family, size, seed)
    build_s = time.perf_counter() - t0
    out: dict = {
        "N": graph.num_cameras,
        "M": graph.num_edges,
        "build_s": build_s,
        "warmup_s": warmup_s,
        "rss_graph_mb": _rss_mb(),
    }
    if method != "reference":
        t1 = time.perf_counter()
        c1 = time.process_time()
        k_hat = None
        if method in CAMNET_METHODS:
            est, info = estimate_yaws(graph, cfg)
            theta_hat = np.asarray(est.yaw_rad)
            k_hat = info.k_hat
            for stage in ("tree", "cycles", "k", "step_c"):
                if stage in info.timing_s:
                    out[f"{stage}_s"] = float(info.timing_s[stage])
            out["solver"] = info.solver
            out["iterations"] = info.iterations
            out["converged"] = info.converged
            out["solver_residual"] = info.solver_residual
        else:
            theta_hat = refs.REFERENCE_SOLVERS[method][0](graph)
        out["estimate_s"] = time.perf_counter() - t1
        out["estimate_cpu_s"] = time.process_time() - c1
        out["peak_rss_mb"] = _rss_mb()
        out["W"] = w_index(theta_hat, truth.theta_rad)
        kk = k_hat if k_hat is not None else k_of_region(graph, theta_hat)
        out["k_class_ok"] = refs.same_k_class(graph, kk, truth.k_bar)
        if method == "minimal-cycles":
            out.update(_cycle_diagnosis(graph, truth, cfg, kk))
    c2 = time.process_time()
    ref = refs.laplacian_reference_solve(graph, truth.k_bar)
    out["ref_cpu_s"] = time.process_time() - c2
    out["W_true_K"] = w_index(wrap(ref.theta), truth.theta_rad)  # step C with K = K_bar
    out.update(
        {
            "ref_s": ref.total_s,
            "ref_setup_s": ref.setup_s,
            "ref_solve_s": ref.solve_s,
            "ref_iterations": ref.iterations,
            "ref_rel_residual": ref.rel_residual,
        }
    )
    if method == "reference":
        out["peak_rss_mb"] = _rss_mb()
    return out


def _row(case: str, method: str, res: _common.CaseResult) -> dict:
    family, _size = _ALL_CASES[case]
    row: dict = {"case": case, "family": family, "method": method, "wall_s": res.wall_s}
    if res.status == "timeout":
        row.update(status="did not finish", note=res.error)
        return row
    if res.status == "error":
        row.update(status="error", note=res.error.replace("\n", " | ")[-300:])
        return row
    row.update(res.value)
    row["status"] = "ok"
    row["peak_rss_mb"] = row.get("peak_rss_mb", (res.maxrss_bytes or 0) / 2**20)
    ref = row.get("ref_s")
    if ref:
        for stage in ("tree", "cycles", "k", "step_c"):
            if row.get(f"{stage}_s") is not None:
                row[f"ratio_{stage}"] = row[f"{stage}_s"] / ref
        if row.get("estimate_s") is not None:
            row["ratio_total"] = row["estimate_s"] / ref
        if row.get("estimate_cpu_s") is not None and row.get("ref_cpu_s"):
            row["ratio_cpu"] = row["estimate_cpu_s"] / row["ref_cpu_s"]
    return row


def run_scale(
    *,
    out_dir: str | Path,
    cases: Sequence[str] = tuple(CASES),
    methods: Sequence[str] | None = None,
    seed: int = 0,
    budget_s: float = 300.0,
    command: Sequence[str] | str | None = None,
    plots: bool = True,
) -> list[dict]:
    """Run every (case, method) in its own subprocess; write ``scale.csv``, plots, meta.

    Parameters
    ----------
    out_dir : path
    cases : sequence of str
        Keys of :data:`CASES`, run in the given order.
    methods : sequence of str, optional
        Default: every camnet method, the installed references, and ``"reference"``.
    seed : int
    budget_s : float
        Wall-time budget per (case, method) subprocess, seconds.
    command : str or sequence, optional
        Recorded in ``meta.json`` (default ``sys.argv``).
    plots : bool

    Returns
    -------
    list of dict
        One row per (case, method), keys :data:`COLUMNS`.
    """
    from pipeline.errors import ConfigError

    for c in cases:
        if c not in _ALL_CASES:
            raise ConfigError(f"--sizes: unknown case {c!r}; choose from {', '.join(_ALL_CASES)}")
    if methods is None:
        methods = ["reference", *CAMNET_METHODS, *refs.available_references()]
    known = {"reference", *CAMNET_METHODS, *refs.REFERENCE_SOLVERS}
    for m in methods:
        if m not in known:
            raise ConfigError(
                f"--methods: unknown method {m!r}; choose from {', '.join(sorted(known))}"
            )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    rows: list[dict] = []
    failed: dict[tuple[str, str], str] = {}  # (family, method) -> first case that failed
    for case in cases:
        family, size = _ALL_CASES[case]
        for m in methods:
            if (family, m) in failed:
                rows.append(
                    {
                        "case": case,
                        "family": family,
                        "method": m,
                        "status": "skipped",
                        "note": f"did not finish at {failed[(family, m)]}",
                    }
                )
                continue
            res = _common.run_case(
                "benchmarks.scale:measure_case",
                {"family": family, "size": size, "method": m, "seed": seed},
                budget_s=budget_s,
            )
            row = _row(case, m, res)
            rows.append(row)
            if row["status"] != "ok":
                failed[(family, m)] = case
            logger.info("%s %s: %s (%.1f s)", case, m, row["status"], res.wall_s)
        _common.write_csv(out / "scale.csv", rows, COLUMNS)  # keep partial results
        _write_scale_meta(
            out,
            command,
            seed,
            cases,
            methods,
            budget_s,
            t_start,
            completed=[r["case"] for r in rows],
        )
    if plots:
        _plot(out, rows)
    _write_scale_meta(out, command, seed, cases, methods, budget_s, t_start, completed=list(cases))
    return rows


def _write_scale_meta(out, command, seed, cases, methods, budget_s, t_start, completed):
    done = list(dict.fromkeys(completed))
    _common.write_meta(
        out,
        command=command if command is not None else sys.argv,
        seeds={"base_seed": seed, "graph_seed": "default_rng([base_seed, 0 grid | 1 rgg, size])"},
        timings_s={"total": time.perf_counter() - t_start},
        extra={
            "cases": {c: {"family": _ALL_CASES[c][0], "size": _ALL_CASES[c][1]} for c in cases},
            "completed_cases": done,
            "finished": len(done) == len(list(cases)),
            "methods": list(methods),
            "budget_s": budget_s,
            "eps_bar_rad": EPS_BAR_RAD,
            "reference": "anchored weighted Laplacian, pyamg smoothed_aggregation_solver "
            "+ CG, tol 1e-10 (relative residual), set-up included",
            "memory": "ru_maxrss of the fresh subprocess after the estimator (includes "
            "interpreter, imports and the graph)",
        },
    )


def read_scale_csv(path: str | Path) -> list[dict]:
    """Rows of a ``scale.csv`` with numbers and booleans parsed back (empty cells dropped)."""
    return _common.read_csv(path, int_columns=("N", "M", "iterations", "ref_iterations"))


def merge_scale_runs(out_dir: str | Path, sources: Sequence[str | Path]) -> list[dict]:
    """Join the ``scale.csv`` of several runs (folders) into ``out_dir``, then plot.

    A (case, method) row of a later source replaces an earlier one, so a re-run of some
    estimators updates an older, fuller run. Every row's ``source`` names its folder, and
    ``meta.json`` records each source's command and machine. The graphs are the same in
    every run with the same base seed (checked).

    Raises
    ------
    ConfigError
        A source has no ``scale.csv`` or another base seed.
    """
    import json

    from pipeline.errors import ConfigError

    out = Path(out_dir)
    by_key: dict = {}
    merged_from = []
    seeds = None
    for src in map(Path, sources):
        try:
            rows = read_scale_csv(src / "scale.csv")
        except OSError as exc:
            raise ConfigError(f"--merge {src}: no scale.csv ({exc.strerror})") from None
        meta_path = src / "meta.json"
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        seed = meta.get("seeds", {}).get("base_seed")
        if seeds is not None and seed is not None and seed != seeds:
            raise ConfigError(f"--merge {src}: base seed {seed}, not {seeds} as before")
        seeds = seed if seeds is None else seeds
        merged_from.append(
            {"folder": str(src), "command": meta.get("command"), "machine": meta.get("machine")}
        )
        for r in rows:
            r["source"] = r.get("source") or str(src)
            by_key[(r["case"], r["method"])] = r
    rows = sorted(by_key.values(), key=lambda r: (r["family"], _ALL_CASES[r["case"]][1]))
    _common.write_csv(out / "scale.csv", rows, COLUMNS)
    _plot(out, rows)
    _common.write_meta(
        out,
        command=sys.argv,
        seeds={"base_seed": seeds},
        timings_s={},
        extra={"merged_from": merged_from, "eps_bar_rad": EPS_BAR_RAD},
    )
    return rows


def _plot(out: Path, rows: list[dict]) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r.get("status") == "ok" and r.get("method") != "reference"]
    methods = list(dict.fromkeys(r["method"] for r in ok))
    files = {}
    for key, fname, ylabel in (
        ("estimate_s", "scale_time.png", "estimator wall time (s)"),
        ("ratio_total", "scale_ratio.png", "estimator time / AMG+CG reference solve"),
    ):
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
        for ax, fam in zip(axes, ("grid", "rgg"), strict=True):
            ser = []
            for m in methods:
                rs = [
                    r
                    for r in ok
                    if r["family"] == fam and r["method"] == m and r.get(key) is not None
                ]
                if rs:
                    ser.append(
                        {
                            "label": m,
                            "x": [r["N"] for r in rs],
                            "y": [r[key] for r in rs],
                            "style": "o-",
                        }
                    )
            if key == "estimate_s":
                rs = [
                    r
                    for r in rows
                    if r.get("status") == "ok" and r["family"] == fam and r["method"] == "reference"
                ]
                if rs:
                    ser.append(
                        {
                            "label": "AMG+CG reference",
                            "x": [r["N"] for r in rs],
                            "y": [r["ref_s"] for r in rs],
                            "style": "k--",
                        }
                    )
            if ser:
                _common.plot_lines(
                    None,
                    ser,
                    xlabel="N (cameras)",
                    ylabel=ylabel,
                    title="square grids" if fam == "grid" else "random geometric graphs",
                    logx=True,
                    logy=True,
                    ax=ax,
                )
        fig.tight_layout()
        files[fname] = out / fname
        fig.savefig(files[fname], dpi=120)
        plt.close(fig)
    return files


SPECTRAL_TOLERANCES = (1e-2, 1e-4, 1e-6, 1e-8, 1e-10, 1e-12, 1e-13)
#: Tolerance study cases: name -> (family, size, reference eigensolver).
SPECTRAL_TOLERANCE_CASES = {
    "grid-40": ("grid", 40, "dense"),
    "rgg-1500": ("rgg", 1500, "dense"),
    "grid-100": ("grid", 100, "arpack-shift-invert"),
    "grid-300": ("grid", 300, "arpack-shift-invert"),
}
#: Localisation study: grid sides and noise bounds eps_bar = pi / divisor.
SPECTRAL_LOCALISATION_SIDES = (50, 100, 200, 300)
SPECTRAL_LOCALISATION_DIVISORS = (8, 16, 32)


def _reference_eigenvector(graph, kind: str) -> tuple[float, np.ndarray, float]:
    """The exact leading eigenpair of the normalised ``H``: ``(lambda, z, rel_residual)``.

    ``"dense"``: :func:`pipeline.so2.spectral.leading_eigenpair` with the dense solver (LAPACK
    MRRR). ``"arpack-shift-invert"``: ARPACK Lanczos on ``(M - I)^-1`` by a sparse LU (the
    normalised spectrum lies in ``[-1, 1]``, so the eigenvalues nearest 1 are the largest),
    a different algorithm from LOBPCG; residuals ~1e-16.
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from pipeline.config import SO2Config
    from pipeline.so2.spectral import hermitian_measurement_matrix, leading_eigenpair

    if kind == "dense":
        e = leading_eigenpair(graph, SO2Config(method="spectral", spectral_solver="dense"))
        return e.eigenvalue, e.vector, e.rel_residual
    n = graph.num_cameras
    deg = np.bincount(graph.source, minlength=n) + np.bincount(graph.target, minlength=n)
    d = sp.diags(1.0 / np.sqrt(deg.astype(np.float64)))
    H = (d @ hermitian_measurement_matrix(graph) @ d).tocsc()
    lu = spla.splu((H - sp.identity(n, format="csc")).tocsc())
    op = spla.LinearOperator((n, n), matvec=lu.solve, dtype=np.complex128)
    v0 = np.full(n, 1.0 / np.sqrt(n), dtype=np.complex128)  # ARPACK's default start is random
    vals, vecs = spla.eigsh(H, k=2, sigma=1.0, which="LM", OPinv=op, tol=1e-14, v0=v0)
    j = int(np.argmax(vals))
    z = vecs[:, j] / np.linalg.norm(vecs[:, j])
    lam = float(vals[j])
    return lam, z, float(np.linalg.norm(H @ z - lam * z) / abs(lam))


def spectral_tolerance_study(
    *,
    out_dir: str | Path,
    seed: int = 0,
    tolerances: Sequence[float] = SPECTRAL_TOLERANCES,
    cases: Sequence[str] = tuple(SPECTRAL_TOLERANCE_CASES),
    sides: Sequence[int] = SPECTRAL_LOCALISATION_SIDES,
    divisors: Sequence[int] = SPECTRAL_LOCALISATION_DIVISORS,
    trials: int = 3,
) -> tuple[list[dict], list[dict]]:
    """At what tolerance does the sparse spectral W equal the exact eigenvector's, and why
    does that get harder with N? (eps_bar = pi/8 unless stated.)

    Tolerance part, per case of :data:`SPECTRAL_TOLERANCE_CASES`: the exact leading
    eigenvector (dense MRRR up to 1500 cameras, ARPACK shift-invert on the 100^2 and
    300^2 grids, :func:`_reference_eigenvector`) against LOBPCG
    (``so2.spectral_solver = "lobpcg"``, default gauge) at each ``spectral_tol``, and at the
    default tolerance with ``spectral_gauge = "minimal-cycles"``: eigenvalue difference,
    ``|<z_ref, z>|``, W of both, ``max |theta - theta_ref|``, iterations, CPU time.

    Localisation part, per grid side, ``eps_bar = pi / divisor`` and trial (``trials``
    graphs each; single graphs vary a lot): the sparse eigenvector at the default tolerance: ``N * IPR`` (1 spread evenly, N on one camera), the share of
    cameras with ``|z_v| sqrt(N) < 1e-12`` (entries whose phases the last digits decide),
    that of the anchor, W of the spectral method and of the Minimal cycles-algorithm.

    Writes ``spectral_tolerance.csv``, ``spectral_localisation.csv`` and ``meta.json``;
    returns both lists of rows.
    """
    import dataclasses
    import itertools

    from benchmarks.paper import w_index
    from pipeline.config import SO2Config
    from pipeline.so2.estimate import estimate_yaws
    from pipeline.so2.spectral import leading_eigenpair
    from synth.graphs import make_measurements, random_geometric, square_grid

    def theta_of(z, graph):
        return wrap(np.angle(z) - np.angle(z[graph.anchor]))

    t_start = time.perf_counter()
    base = SO2Config(method="spectral", spectral_solver="lobpcg", yaw_std="none")
    rows = []
    for name in cases:
        family, size, ref_kind = SPECTRAL_TOLERANCE_CASES[name]
        rng = _common.trial_rng(seed, 2, size)
        topo = square_grid(n=size) if family == "grid" else random_geometric(n=size, rng=rng)
        graph, truth = make_measurements(topo, rng=rng, eps_bar=EPS_BAR_RAD)
        c0 = time.process_time()
        lam_ref, z_ref, res_ref = _reference_eigenvector(graph, ref_kind)
        ref_cpu = time.process_time() - c0
        th_ref = theta_of(z_ref, graph)
        w_ref = w_index(th_ref, truth.theta_rad)
        runs = [(tol, "none") for tol in tolerances] + [(base.spectral_tol, "minimal-cycles")]
        for tol, gauge in runs:
            cfg = dataclasses.replace(base, spectral_tol=tol, spectral_gauge=gauge)
            c0 = time.process_time()
            e = leading_eigenpair(graph, cfg)
            cpu = time.process_time() - c0
            th = theta_of(e.vector, graph)
            w = w_index(th, truth.theta_rad)
            rows.append(
                {
                    "case": name,
                    "N": graph.num_cameras,
                    "reference": ref_kind,
                    "ref_rel_residual": res_ref,
                    "ref_cpu_s": ref_cpu,
                    "gauge": gauge,
                    "spectral_tol": tol,
                    "rel_residual": e.rel_residual,
                    "converged": e.converged,
                    "iterations": e.iterations,
                    "lambda_diff": e.eigenvalue - lam_ref,
                    "overlap": float(abs(np.vdot(z_ref, e.vector))),
                    "W_ref": w_ref,
                    "W": w,
                    "rel_diff": abs(w - w_ref) / w_ref,
                    "max_yaw_diff_rad": float(np.max(np.abs(wrap(th - th_ref)))),
                    "ipr_n_ref": float(graph.num_cameras * np.sum(np.abs(z_ref) ** 4)),
                    "cpu_s": cpu,
                }
            )
            logger.info("spectral tolerance %s tol %g gauge %s: W %.4g", name, tol, gauge, w)
    loc = []
    for div, side, trial in itertools.product(divisors, sides, range(trials)):
        rng = _common.trial_rng(seed, 3, side, div, trial)
        graph, truth = make_measurements(square_grid(n=side), rng=rng, eps_bar=np.pi / div)
        n = graph.num_cameras
        c0 = time.process_time()
        e = leading_eigenpair(graph, base)
        cpu = time.process_time() - c0
        a = np.abs(e.vector) * np.sqrt(n)
        mc, _ = estimate_yaws(graph, SO2Config(yaw_std="none"))
        loc.append(
            {
                "case": f"grid-{side}",
                "N": n,
                "eps_bar": f"pi/{div}",
                "trial": trial,
                "ipr_n": e.ipr_n,
                "frac_below_1e-12": float(np.mean(a < 1e-12)),
                "median_abs_z_sqrtN": float(np.median(a)),
                "anchor_abs_z_sqrtN": float(a[graph.anchor]),
                "W_spectral": w_index(theta_of(e.vector, graph), truth.theta_rad),
                "W_minimal_cycles": w_index(mc.yaw_rad, truth.theta_rad),
                "lambda": e.eigenvalue,
                "iterations": e.iterations,
                "rel_residual": e.rel_residual,
                "cpu_s": cpu,
            }
        )
        logger.info("spectral localisation grid-%d pi/%d: N*IPR %.3g", side, div, e.ipr_n)
    _common.write_csv(Path(out_dir) / "spectral_tolerance.csv", rows)
    _common.write_csv(Path(out_dir) / "spectral_localisation.csv", loc)
    _common.write_meta(
        out_dir,
        command=sys.argv,
        seeds={
            "base_seed": seed,
            "tolerance_graphs": "default_rng([base_seed, 2, size])",
            "localisation_graphs": "default_rng([base_seed, 3, side, divisor, trial])",
        },
        timings_s={"total": time.perf_counter() - t_start},
        extra={
            "cases": {c: list(SPECTRAL_TOLERANCE_CASES[c]) for c in cases},
            "tolerances": list(tolerances),
            "sides": list(sides),
            "eps_bar_divisors": list(divisors),
            "trials": trials,
            "load_average_end": list(os.getloadavg()),
        },
    )
    return rows, loc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench scale`` (the common ``--out --seed --trials`` come first)."""
    parser.add_argument(
        "--sizes",
        default=None,
        help="comma-separated cases (default: the six of the issue): " + ", ".join(_ALL_CASES),
    )
    parser.add_argument(
        "--methods",
        default=None,
        help="comma-separated subset of: reference, "
        + ", ".join(list(CAMNET_METHODS) + list(refs.REFERENCE_SOLVERS)),
    )
    parser.add_argument(
        "--budget-s",
        type=float,
        default=300.0,
        help="wall-time budget per case and estimator, seconds (default 300)",
    )
    parser.add_argument(
        "--no-references",
        action="store_true",
        help="skip the optional reference libraries (gtsam, pycolmap)",
    )
    parser.add_argument("--no-plots", action="store_true", help="write no PNG files")
    parser.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="DIR",
        help="instead: join the scale.csv of these runs into --out (a later run's rows "
        "replace an earlier one's for the same case and estimator) and plot",
    )
    parser.add_argument(
        "--replot",
        action="store_true",
        help="instead: redraw the plots and reprint the table from OUT/scale.csv (a partial run)",
    )
    parser.add_argument(
        "--spectral-tolerance",
        action="store_true",
        help="instead: compare the LOBPCG spectral estimate with the exact eigenvector "
        "at tolerances " + ", ".join(f"{t:g}" for t in SPECTRAL_TOLERANCES) + ", and measure "
        "the eigenvector's localisation on grids",
    )


def run(args: argparse.Namespace) -> int:
    """Run ``camnet bench scale`` from parsed arguments; prints the table."""
    from pipeline.errors import ConfigError

    if args.trials not in (None, 1):
        raise ConfigError(f"--trials {args.trials}: bench scale runs one trial per case")
    if args.budget_s <= 0:
        raise ConfigError(f"--budget-s {args.budget_s}: must be positive")
    if args.replot and not args.out:
        raise ConfigError("--replot needs --out (the folder holding scale.csv)")
    out = Path(args.out) if args.out else _common.default_out_dir("scale")
    if args.merge:
        if not args.out:
            raise ConfigError("--merge needs --out (the folder to write)")
        rows = merge_scale_runs(out, args.merge)
        print(_common.format_table(rows, _TABLE, floatfmt=".3g"))
        print(f"wrote {out}")
        return 0
    if args.replot:
        rows = read_scale_csv(out / "scale.csv")
        _plot(out, rows)
        print(_common.format_table(rows, _TABLE, floatfmt=".3g"))
        return 0
    if args.spectral_tolerance:
        rows, loc = spectral_tolerance_study(out_dir=out, seed=args.seed)
        print(
            _common.format_table(
                rows,
                [
                    "case",
                    "N",
                    "gauge",
                    "spectral_tol",
                    "iterations",
                    "rel_residual",
                    "lambda_diff",
                    "overlap",
                    "W_ref",
                    "W",
                    "rel_diff",
                    "max_yaw_diff_rad",
                    "cpu_s",
                ],
            )
        )
        print(
            _common.format_table(
                loc,
                [
                    "case",
                    "N",
                    "eps_bar",
                    "trial",
                    "ipr_n",
                    "frac_below_1e-12",
                    "anchor_abs_z_sqrtN",
                    "W_spectral",
                    "W_minimal_cycles",
                    "iterations",
                    "cpu_s",
                ],
            )
        )
        print(f"wrote {out / 'spectral_tolerance.csv'}, {out / 'spectral_localisation.csv'}")
        return 0
    cases = [c.strip() for c in args.sizes.split(",")] if args.sizes else list(CASES)
    if args.methods:
        methods = [m.strip() for m in args.methods.split(",")]
    else:
        methods = ["reference", *CAMNET_METHODS]
        if not args.no_references:
            methods += refs.available_references()
    rows = run_scale(
        out_dir=out,
        cases=cases,
        methods=methods,
        seed=args.seed,
        budget_s=args.budget_s,
        plots=not args.no_plots,
    )
    print(_common.format_table(rows, _TABLE, floatfmt=".3g"))
    print(f"wrote {out}")
    return 0
