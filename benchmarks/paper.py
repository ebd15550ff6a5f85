"""``camnet bench paper``: re-run Section 8 of the paper (Figures 7 and 8) on square grids.

Protocol (paper Sec. 8, exactly): square ``n x n`` grids (``N = n^2`` cameras, 4-neighbour
edges), ``theta_1 = 0`` and ``theta_v`` uniform on ``[-pi, pi)`` for ``v >= 2``, noise
``eps_e`` uniform on ``[-eps_bar, eps_bar]``, measurements ``eta = wrap(A theta + eps)``
(eq. 1-2), a new ``theta`` and ``eps`` for every trial, and the same measurements for every
method.

- Fig. 7: ``eps_bar = pi/8``, ``n = 3..20``, 200 trials: mean ``W`` (eq. 3) and ``e_K`` against
  ``N`` for the Tree-algorithm (Algorithm 1, comb tree of Fig. 6) and the Minimal
  cycles-algorithm (Algorithm 2), with the theory curve ``sigma^2 / N * sum_v R_v1``
  (Sec. 5.3; ``sigma^2 = eps_bar^2 / 3`` for the uniform noise), valid while ``K`` is right.
- Fig. 8 left: the same data plus FL (Piovan et al., eq. 21) on the fundamental cycles of the
  comb tree. Fig. 8 right: ``eps_bar = pi/3``, ``n = 3..10``, 100 trials, FL on fundamental
  and on minimal cycles.
- The same measurements also through Singer's spectral synchronisation and, when installed,
  the reference libraries of :mod:`benchmarks.references` (GTSAM ShonanAveraging2, GTSAM LM
  from a tree, GTSAM fastSyncRot2, pycolmap's gravity rotation averaging).

``e_K`` is reported twice: raw (``||K_bar - K_hat||^2 / M`` with the ``K_hat`` of step B) and
aligned (``K_hat`` shifted by its integer lift ``A h`` to the region of the wrapped estimate,
since ``K_hat`` is only defined up to ``A h``, eq. 15). For methods without a ``K_hat`` (FL,
spectral, references) the ``K`` of the region holding the estimate, ``q(A theta_hat - eta)``
(eq. 10), is used. ``k_class_ok`` counts trials with ``R K_hat = R K_bar`` (Remark 5.1).

Outputs in ``--out``: ``summary.csv`` (one row per sweep, ``n`` and method), ``trials.csv.gz``
(one row per trial and method), ``fig7.png``, ``fig8.png``, ``all_methods.png`` and
``meta.json``.

``--merge DIR DIR ...`` joins runs made with the same sweeps and seed but different methods
(say the camnet estimators and, separately, the slower reference libraries) into one folder,
as if made by one run: the trials draw the same measurements in both (seeds depend on sweep,
``n`` and trial only).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks import _common
from benchmarks import references as refs
from pipeline.geometry.angles import q, wrap

__all__ = [
    "CAMNET_METHODS",
    "DEFAULT_SWEEPS",
    "PaperResult",
    "Sweep",
    "add_arguments",
    "k_of_region",
    "merge_paper_runs",
    "run",
    "run_paper",
    "theory_w",
    "trial_metrics",
    "w_index",
]

logger = logging.getLogger(__name__)

#: camnet's own methods, in table order: name -> label.
CAMNET_METHODS = {
    "tree-comb": "Tree-algorithm (comb tree)",
    "minimal-cycles": "Minimal cycles-algorithm",
    "fl-fundamental": "FL, fundamental cycles",
    "fl-minimal": "FL, minimal cycles",
    "spectral": "Singer spectral",
}
_REFERENCE_LABELS = {
    "shonan2": "GTSAM ShonanAveraging2",
    "gtsam-lm": "GTSAM LM from tree",
    "gtsam-fastsync": "GTSAM fastSyncRot2",
    "pycolmap-gravity": "pycolmap gravity RA",
}

SUMMARY_COLUMNS = (
    "sweep",
    "eps_bar_rad",
    "n",
    "N",
    "M",
    "method",
    "trials",
    "failed",
    "W_mean",
    "W_se",
    "W_median",
    "theory_W",
    "eK_raw_mean",
    "eK_mean",
    "k_class_ok",
    "time_mean_s",
    "K_source",
)
TRIAL_COLUMNS = (
    "sweep",
    "eps_bar_rad",
    "n",
    "N",
    "M",
    "trial",
    "method",
    "W",
    "eK_raw",
    "eK",
    "k_class_ok",
    "time_s",
    "failure",
)
_INT_COLUMNS = ("n", "N", "M", "trials", "failed", "k_class_ok", "trial")
_TABLE_COLUMNS = (
    "sweep",
    "n",
    "N",
    "method",
    "trials",
    "W_mean",
    "W_se",
    "theory_W",
    "eK_mean",
    "k_class_ok",
    "time_mean_s",
)


@dataclass(frozen=True)
class Sweep:
    """One noise level of the paper's protocol.

    Attributes
    ----------
    name : str
        Short id used in file names and tables (``"pi8"``, ``"pi3"``).
    eps_bar_rad : float
        Noise bound: ``eps_e`` uniform on ``[-eps_bar, eps_bar]``, radians.
    sizes : tuple of int
        Grid sides ``n`` (``N = n^2``).
    trials : int
        Trials per ``n``.
    """

    name: str
    eps_bar_rad: float
    sizes: tuple[int, ...]
    trials: int


#: Sec. 8: Fig. 7 / Fig. 8 left, and Fig. 8 right.
DEFAULT_SWEEPS = (
    Sweep("pi8", math.pi / 8, tuple(range(3, 21)), 200),
    Sweep("pi3", math.pi / 3, tuple(range(3, 11)), 100),
)


@dataclass(frozen=True)
class PaperResult:
    """What :func:`run_paper` measured and wrote.

    Attributes
    ----------
    summary : list of dict
        One row per (sweep, n, method), keys :data:`SUMMARY_COLUMNS`.
    trials : list of dict
        One row per (sweep, n, trial, method), keys :data:`TRIAL_COLUMNS`.
    files : dict
        Written paths by kind (``summary``, ``trials``, ``fig7``, ``fig8``, ``all``, ``meta``).
    skipped : dict
        Methods not run, with the reason (a library not installed).
    """

    summary: list
    trials: list
    files: dict
    skipped: dict = field(default_factory=dict)


# --- the measurements and the methods ------------------------------------------------


def grid_problem(n: int, eps_bar_rad: float, rng: np.random.Generator):
    """One trial's ``(graph, truth)`` on the ``n x n`` grid (row-major ids, anchor 0).

    Edges run right and down, oriented from the lower to the higher index; draws in the
    order theta, then noise (:func:`synth.graphs.make_measurements`).
    """
    from synth.graphs import make_measurements, square_grid

    return make_measurements(square_grid(n=n), rng=rng, eps_bar=eps_bar_rad)


def camnet_runner(name: str, n: int) -> Callable:
    """A callable ``graph -> (theta_hat, K_hat or None)`` for a camnet method.

    ``n`` is the grid side, given to the comb tree as ``so2.grid_cols``. The Minimal
    cycles-algorithm and FL use the same comb tree (Sec. 6.0.0.2 fixes a tree; on a grid its
    T-minimal cycles are the unit squares for any tree). Per-camera yaw sigmas are not
    computed (``yaw_std = "none"``): they are not part of the paper's estimators.
    """
    from pipeline.config import SO2Config
    from pipeline.so2.estimate import estimate_yaws

    common = {"tree": "comb", "grid_cols": n, "yaw_std": "none"}
    configs = {
        "tree-comb": SO2Config(method="tree", **common),
        "minimal-cycles": SO2Config(method="minimal-cycles", **common),
        "fl-fundamental": SO2Config(method="fl", fl_cycles="fundamental", **common),
        "fl-minimal": SO2Config(method="fl", fl_cycles="minimal", **common),
        "spectral": SO2Config(method="spectral", yaw_std="none"),
    }
    cfg = configs[name]

    def solve(graph):
        est, info = estimate_yaws(graph, cfg)
        # Deviation: YawEstimate.k is not used; info.k_hat (step B, raw) is aligned here.
        return est.yaw_rad, info.k_hat

    return solve


def reference_runner(name: str) -> Callable:
    fn = refs.REFERENCE_SOLVERS[name][0]
    return lambda graph: (fn(graph), None)


def theory_w(n: int, eps_bar_rad: float) -> float:
    """Sec. 5.3: ``E[W] ~ sigma^2 / N * sum_v R_v1`` on the ``n x n`` grid, anchor 0.

    ``sigma^2 = eps_bar^2 / 3`` (uniform noise); ``R_v1`` is the effective resistance between
    camera ``v`` and the anchor with unit resistors, ``R_v1 = (L_a^{-1})_{vv}`` for the
    Laplacian ``L_a`` with the anchor's row and column removed (the Green matrix of eq. 17).
    Computed densely (grids of the paper's sizes only).

    >>> round(theory_w(2, math.pi / 8) / ((math.pi / 8) ** 2 / 3), 6)  # 4-ring: (0+.75+.75+1)/4
    0.625
    """
    nn = n * n
    lap = np.zeros((nn, nn))
    for i in range(n):
        for j in range(n):
            v = i * n + j
            for u in ([v + 1] if j + 1 < n else []) + ([v + n] if i + 1 < n else []):
                lap[v, v] += 1
                lap[u, u] += 1
                lap[u, v] -= 1
                lap[v, u] -= 1
    green = np.linalg.inv(lap[1:, 1:])
    return float(eps_bar_rad**2 / 3.0 * np.trace(green) / nn)


# --- metrics ---------------------------------------------------------------------------


def w_index(theta_hat: np.ndarray, theta_bar: np.ndarray) -> float:
    """Eq. (3): ``W = (1/N) sum_v wrap(theta_hat_v - theta_bar_v)^2`` (rad^2).

    >>> w_index(np.array([0.0, np.pi - 0.1]), np.array([0.0, -np.pi + 0.1]))  # 0.2 apart
    0.020000000000000035
    """
    d = wrap(np.asarray(theta_hat, dtype=np.float64) - np.asarray(theta_bar, dtype=np.float64))
    return float(np.mean(d**2))


def k_of_region(graph, theta_hat: np.ndarray) -> np.ndarray:
    """``q(A theta_hat - eta)``: the ``K`` whose region (eq. 10) holds ``theta_hat``."""
    return q(theta_hat[graph.source] - theta_hat[graph.target] - graph.eta_rad)


def ls_solution(graph, k: np.ndarray) -> np.ndarray:
    """Step C without the wrap: ``argmin ||W^(1/2) (A theta - eta - 2 pi k)||``, anchor 0.

    Eq. (16) solved directly (sparse LU of the anchored weighted Laplacian): the unwrapped
    solution that a ``K_hat`` stands for. Small graphs only (the paper's grids).
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    n, m = graph.num_cameras, graph.num_edges
    a = sp.csr_matrix(
        (
            np.r_[np.ones(m), -np.ones(m)],
            (np.r_[np.arange(m), np.arange(m)], np.r_[graph.source, graph.target]),
        ),
        shape=(m, n),
    )
    w = np.asarray(graph.weight, dtype=np.float64)
    lap = (a.T @ sp.diags(w) @ a).tocsc()
    b = a.T @ (w * (graph.eta_rad + 2 * np.pi * np.asarray(k, dtype=np.float64)))
    keep = np.arange(n) != graph.anchor
    theta = np.zeros(n)
    theta[keep] = spsolve(lap[keep][:, keep], b[keep])
    return theta


def align_k(graph, k: np.ndarray, theta_unwrapped: np.ndarray, theta_bar: np.ndarray) -> np.ndarray:
    """``K + A g`` with ``g = round((theta_bar - theta_unwrapped) / 2 pi)``.

    ``K`` is only defined up to ``A g`` (eq. 15): ``K + A g`` stands for the solution
    ``theta_unwrapped + 2 pi g``, the same angles modulo 2 pi, shifted by whole turns to lie
    nearest the truth. A correct estimate then has ``K + A g = K_bar`` exactly, so
    ``||K_bar - (K + A g)||^2`` counts only real errors (the raw comparison does not).

    >>> from pipeline.graph.measurement_graph import MeasurementGraph
    >>> g = MeasurementGraph(("a", "b"), np.array([0]), np.array([1]), np.array([3.0]),
    ...                      np.ones(1))
    >>> # truth (0, -3 + 2 pi): K_bar = q(3 + 3 - 2 pi) = 0; an estimate (0, -3) has K = 0
    >>> # as well, but written with theta_1 = -3 + 4 pi it would have K = -2:
    >>> align_k(g, np.array([-2]), np.array([0.0, -3.0 + 4 * np.pi]),
    ...         np.array([0.0, -3.0 + 2 * np.pi])).tolist()
    [-1]
    """
    gshift = np.rint((np.asarray(theta_bar) - theta_unwrapped) / (2 * np.pi)).astype(np.int64)
    return np.asarray(k, dtype=np.int64) + gshift[graph.source] - gshift[graph.target]


def trial_metrics(
    graph,
    theta_bar: np.ndarray,
    k_bar: np.ndarray,
    theta_hat: np.ndarray,
    k_hat: np.ndarray | None = None,
) -> dict:
    """W (eq. 3), raw and aligned ``e_K``, and the K-class check ``R K_hat == R K_bar``.

    Parameters
    ----------
    graph : MeasurementGraph
    theta_bar : (N,) float
        True yaws (rad), anchor 0.
    k_bar : (M,) int
        ``K_bar = q(A theta_bar + eps)`` (Sec. 5.1).
    theta_hat : (N,) float
        Estimate (rad), anchor 0.
    k_hat : (M,) int, optional
        The algorithm's ``K_hat`` of step B (raw: zero on the tree, eq. 14-15). None for
        methods that estimate no K; their ``K`` is then the one of the region holding
        ``theta_hat`` (:func:`k_of_region`).

    Returns
    -------
    dict
        ``W``; ``eK_raw`` = ``||K_bar - K_hat||^2 / M``; ``eK`` = the same after
        :func:`align_k` (``K_hat``'s own least-squares solution, eq. 16, shifted nearest the
        truth); ``k_class_ok`` = ``R K_hat == R K_bar``.
    """
    m = graph.num_edges
    k_bar = np.asarray(k_bar, dtype=np.int64)
    theta_hat = np.asarray(theta_hat, dtype=np.float64)
    if k_hat is None:
        k_est, theta_k = k_of_region(graph, theta_hat), theta_hat
    else:
        k_est = np.asarray(k_hat, dtype=np.int64)
        theta_k = ls_solution(graph, k_est)
    k_al = align_k(graph, k_est, theta_k, theta_bar)
    return {
        "W": w_index(theta_hat, theta_bar),
        "eK_raw": float(np.sum((k_bar - k_est) ** 2) / m),
        "eK": float(np.sum((k_bar - k_al) ** 2) / m),
        "k_class_ok": refs.same_k_class(graph, k_est, k_bar),
    }


# --- the benchmark ---------------------------------------------------------------------


def _method_list(methods: Sequence[str] | None, references: str) -> tuple[list[str], dict]:
    skipped: dict = {}
    if methods is None:
        chosen = list(CAMNET_METHODS)
        if references != "none":
            avail = refs.available_references()
            for name in refs.REFERENCE_SOLVERS:
                if name in avail:
                    chosen.append(name)
                else:
                    skipped[name] = f"{refs.REFERENCE_SOLVERS[name][1]} is not installed"
        return chosen, skipped
    known = list(CAMNET_METHODS) + list(refs.REFERENCE_SOLVERS)
    for m in methods:
        if m not in known:
            from pipeline.errors import ConfigError

            raise ConfigError(f"--methods: unknown method {m!r}; choose from {', '.join(known)}")
    avail = set(refs.available_references())
    chosen = []
    for m in methods:
        if m in refs.REFERENCE_SOLVERS and m not in avail:
            skipped[m] = f"{refs.REFERENCE_SOLVERS[m][1]} is not installed"
        else:
            chosen.append(m)
    return chosen, skipped


def _summarise(all_rows: list[dict], sweep: Sweep, n: int, graph, method: str, th: float) -> dict:
    rows = [r for r in all_rows if not r.get("failure")] or all_rows
    w = np.array([r["W"] for r in rows])
    return {
        "sweep": sweep.name,
        "eps_bar_rad": sweep.eps_bar_rad,
        "n": n,
        "N": graph.num_cameras,
        "M": graph.num_edges,
        "method": method,
        "trials": len(all_rows),
        "failed": sum(1 for r in all_rows if r.get("failure")),
        "W_mean": float(w.mean()),
        "W_se": float(w.std(ddof=1) / math.sqrt(len(w))) if len(w) > 1 else float("nan"),
        "W_median": float(np.median(w)),
        "theory_W": th,
        "eK_raw_mean": float(np.mean([r["eK_raw"] for r in rows])),
        "eK_mean": float(np.mean([r["eK"] for r in rows])),
        "k_class_ok": int(sum(r["k_class_ok"] for r in rows)),
        "time_mean_s": float(np.mean([r["time_s"] for r in rows])),
        "K_source": "step B"
        if method in ("tree-comb", "minimal-cycles")
        else "region of theta_hat",
    }


def run_paper(
    *,
    out_dir: str | Path,
    seed: int = 0,
    sweeps: Sequence[Sweep] = DEFAULT_SWEEPS,
    methods: Sequence[str] | None = None,
    references: str = "auto",
    command: Sequence[str] | str | None = None,
    plots: bool = True,
    progress: bool = False,
) -> PaperResult:
    """Run the paper's Section 8 protocol and write its tables, figures and metadata.

    Parameters
    ----------
    out_dir : path
        Output folder (created).
    seed : int
        Base seed; trial ``k`` of grid ``n`` in sweep ``j`` draws from
        ``default_rng([seed, j, n, k])``, the same draws for every method.
    sweeps : sequence of Sweep
        Noise levels, sizes and trial counts (default: the paper's, :data:`DEFAULT_SWEEPS`).
    methods : sequence of str, optional
        Subset of :data:`CAMNET_METHODS` and reference names; default all camnet methods plus
        the installed references (unless ``references == "none"``).
    references : {"auto", "none"}
        Whether the default method list includes the installed reference libraries.
    command : str or sequence of str, optional
        Command line recorded in ``meta.json`` (default ``sys.argv``).
    plots : bool
        Write the PNG figures.
    progress : bool
        Log one INFO line per (sweep, n).

    Returns
    -------
    PaperResult
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    chosen, skipped = _method_list(methods, references)
    t_start = time.perf_counter()
    trial_rows: list[dict] = []
    summary: list[dict] = []
    method_time: dict[str, float] = dict.fromkeys(chosen, 0.0)
    # Warm-up (numba compilation, library first calls) outside the timed trials.
    warm_graph, _ = grid_problem(3, math.pi / 8, _common.trial_rng(seed, 999_999))
    for m in chosen:
        try:
            (camnet_runner(m, 3) if m in CAMNET_METHODS else reference_runner(m))(warm_graph)
        except Exception:  # a reference library's failure is recorded per trial below
            if m in CAMNET_METHODS:
                raise
    for j, sweep in enumerate(sweeps):
        for n in sweep.sizes:
            runners = {
                m: (camnet_runner(m, n) if m in CAMNET_METHODS else reference_runner(m))
                for m in chosen
            }
            th = theory_w(n, sweep.eps_bar_rad)
            per_method: dict[str, list[dict]] = {m: [] for m in chosen}
            graph = None
            for k in range(sweep.trials):
                graph, truth = grid_problem(n, sweep.eps_bar_rad, _common.trial_rng(seed, j, n, k))
                for m in chosen:
                    t0 = time.perf_counter()
                    failure = None
                    try:
                        theta_hat, k_hat = runners[m](graph)
                    except Exception as exc:  # a reference library's own failure
                        if m in CAMNET_METHODS:
                            raise
                        failure = f"{type(exc).__name__}: {exc}"
                        logger.warning("%s failed on n=%d trial %d: %s", m, n, k, failure)
                    dt = time.perf_counter() - t0
                    method_time[m] += dt
                    row = {
                        "sweep": sweep.name,
                        "eps_bar_rad": sweep.eps_bar_rad,
                        "n": n,
                        "N": graph.num_cameras,
                        "M": graph.num_edges,
                        "trial": k,
                        "method": m,
                        "time_s": dt,
                    }
                    if failure is None:
                        row.update(
                            trial_metrics(graph, truth.theta_rad, truth.k_bar, theta_hat, k_hat)
                        )
                    else:
                        row.update(
                            W=float("nan"),
                            eK_raw=float("nan"),
                            eK=float("nan"),
                            k_class_ok=False,
                            failure=failure,
                        )
                    per_method[m].append(row)
                    trial_rows.append(row)
            for m in chosen:
                summary.append(_summarise(per_method[m], sweep, n, graph, m, th))
            _common.write_csv(out / "summary.csv", summary, SUMMARY_COLUMNS)  # partial results
            if progress:
                logger.info(
                    "sweep %s n=%d done (%.0f s so far)",
                    sweep.name,
                    n,
                    time.perf_counter() - t_start,
                )
    files = {
        "summary": _common.write_csv(out / "summary.csv", summary, SUMMARY_COLUMNS),
        "trials": _common.write_csv(out / "trials.csv.gz", trial_rows, TRIAL_COLUMNS),
    }
    if plots:
        files.update(_plot(out, summary, sweeps))
    elapsed = time.perf_counter() - t_start
    files["meta"] = _common.write_meta(
        out,
        command=command if command is not None else sys.argv,
        seeds={
            "base_seed": seed,
            "trial_seed": "numpy default_rng([base_seed, sweep_index, n, trial])",
            "sweep_index": {s.name: i for i, s in enumerate(sweeps)},
        },
        timings_s={"total": elapsed, **{f"method:{m}": t for m, t in method_time.items()}},
        extra={
            "sweeps": [
                {
                    "name": s.name,
                    "eps_bar_rad": s.eps_bar_rad,
                    "sizes": list(s.sizes),
                    "trials": s.trials,
                }
                for s in sweeps
            ],
            "methods": {m: CAMNET_METHODS.get(m, _REFERENCE_LABELS.get(m)) for m in chosen},
            "skipped": skipped,
            "protocol": "paper Sec. 8: theta_1 = 0, theta_v ~ U[-pi, pi), eps ~ "
            "U[-eps_bar, eps_bar], square n x n grids",
        },
    )
    return PaperResult(summary, trial_rows, files, skipped)


def merge_paper_runs(out_dir: str | Path, sources: Sequence[str | Path]) -> PaperResult:
    """Join ``camnet bench paper`` runs of different methods into ``out_dir`` (see module).

    The runs must have the same base seed, sweeps, sizes and trial counts (checked from their
    ``meta.json``) and no method in common. Writes ``summary.csv``, ``trials.csv.gz``, the
    figures and a ``meta.json`` that records each source's command and timings.

    Raises
    ------
    ConfigError
        A source folder lacks the files, or the runs do not match.
    """
    import json

    from pipeline.errors import ConfigError

    out = Path(out_dir)
    metas, summary, trials = [], [], []
    for src in map(Path, sources):
        try:
            meta = json.loads((src / "meta.json").read_text())
            rows = _common.read_csv(src / "summary.csv", int_columns=_INT_COLUMNS)
            trial_rows = _common.read_csv(src / "trials.csv.gz", int_columns=_INT_COLUMNS)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--merge {src}: not a bench paper folder ({exc})") from None
        if metas:
            for key in ("sweeps",):
                if meta.get(key) != metas[0].get(key):
                    raise ConfigError(f"--merge {src}: its {key} differ from {sources[0]}'s")
            if meta["seeds"].get("base_seed") != metas[0]["seeds"].get("base_seed"):
                raise ConfigError(f"--merge {src}: its base seed differs from {sources[0]}'s")
        common = {r["method"] for r in rows} & {r["method"] for r in summary}
        if common:
            raise ConfigError(f"--merge {src}: method(s) {', '.join(sorted(common))} twice")
        metas.append(meta)
        summary += rows
        trials += trial_rows
    if not metas:
        raise ConfigError("--merge: no folders given")
    sweeps = [
        Sweep(s["name"], s["eps_bar_rad"], tuple(s["sizes"]), s["trials"])
        for s in metas[0]["sweeps"]
    ]
    order = {m: i for i, m in enumerate(list(CAMNET_METHODS) + list(refs.REFERENCE_SOLVERS))}
    sweep_pos = {s.name: i for i, s in enumerate(sweeps)}
    summary.sort(key=lambda r: (sweep_pos[r["sweep"]], r["n"], order.get(r["method"], 99)))
    files = {
        "summary": _common.write_csv(out / "summary.csv", summary, SUMMARY_COLUMNS),
        "trials": _common.write_csv(out / "trials.csv.gz", trials, TRIAL_COLUMNS),
    }
    files.update(_plot(out, summary, sweeps))
    methods: dict = {}
    skipped: dict = {}
    for m in metas:
        methods.update(m.get("methods", {}))
        skipped.update(m.get("skipped", {}))
    files["meta"] = _common.write_meta(
        out,
        command=sys.argv,
        seeds=metas[0]["seeds"],
        timings_s={
            f"{src}:{k}": v
            for src, m in zip(map(str, sources), metas, strict=True)
            for k, v in m["timings_s"].items()
        },
        extra={
            "sweeps": metas[0]["sweeps"],
            "methods": methods,
            "skipped": {m: why for m, why in skipped.items() if m not in methods},
            "protocol": metas[0].get("protocol"),
            "merged_from": [
                {"folder": str(src), "command": m["command"], "machine": m.get("machine")}
                for src, m in zip(sources, metas, strict=True)
            ],
        },
    )
    return PaperResult(summary, trials, files, {})


# --- figures ---------------------------------------------------------------------------

_STYLE = {
    "tree-comb": "o-",
    "minimal-cycles": "x-",
    "fl-fundamental": "s-",
    "fl-minimal": "D-",
    "spectral": "^-",
    "shonan2": "v--",
    "gtsam-lm": "<--",
    "gtsam-fastsync": ">--",
    "pycolmap-gravity": "p--",
}


def _series(summary, sweep: str, method: str, key: str, err: str | None = None) -> dict | None:
    rows = [r for r in summary if r["sweep"] == sweep and r["method"] == method]
    if not rows:
        return None
    label = CAMNET_METHODS.get(method, _REFERENCE_LABELS.get(method, method))
    return {
        "label": label,
        "x": [r["N"] for r in rows],
        "y": [r[key] for r in rows],
        "yerr": [r[err] for r in rows] if err else None,
        "style": _STYLE.get(method, "o-"),
    }


def _theory_series(summary, sweep: str) -> dict | None:
    rows = [r for r in summary if r["sweep"] == sweep and r["method"] == summary[0]["method"]]
    if not rows:
        return None
    return {
        "label": "theory sigma^2/N sum R_v1",
        "x": [r["N"] for r in rows],
        "y": [r["theory_W"] for r in rows],
        "style": "k:",
    }


def _plot(out: Path, summary: list[dict], sweeps: Sequence[Sweep]) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = {}
    names = [s.name for s in sweeps]
    label = {s.name: f"eps_bar = {s.eps_bar_rad:.4g} rad" for s in sweeps}
    first = names[0]

    def draw(ax, sweep, methods, key, err, ylabel, theory=False):
        ser = [s for s in (_series(summary, sweep, m, key, err) for m in methods) if s]
        if theory:
            t = _theory_series(summary, sweep)
            if t:
                ser.append(t)
        if ser:
            _common.plot_lines(
                None, ser, xlabel="N (cameras)", ylabel=ylabel, title=label[sweep], ax=ax
            )

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
    draw(
        axes[0],
        first,
        ["tree-comb", "minimal-cycles"],
        "W_mean",
        "W_se",
        "mean W (rad^2)",
        theory=True,
    )
    draw(axes[1], first, ["tree-comb", "minimal-cycles"], "eK_mean", None, "mean e_K (aligned)")
    fig.suptitle("Fig. 7: Tree-algorithm (comb tree) vs Minimal cycles-algorithm")
    fig.tight_layout()
    files["fig7"] = out / "fig7.png"
    fig.savefig(files["fig7"], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
    draw(
        axes[0],
        first,
        ["tree-comb", "minimal-cycles", "fl-fundamental"],
        "W_mean",
        "W_se",
        "mean W (rad^2)",
    )
    if len(names) > 1:
        draw(
            axes[1],
            names[1],
            ["tree-comb", "minimal-cycles", "fl-fundamental", "fl-minimal"],
            "W_mean",
            "W_se",
            "mean W (rad^2)",
        )
    fig.suptitle("Fig. 8: comparison with FL (Piovan et al.)")
    fig.tight_layout()
    files["fig8"] = out / "fig8.png"
    fig.savefig(files["fig8"], dpi=120)
    plt.close(fig)

    methods = list(dict.fromkeys(r["method"] for r in summary))
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 4.4), squeeze=False)
    for ax, sw in zip(axes[0], names, strict=True):
        draw(ax, sw, methods, "W_mean", "W_se", "mean W (rad^2)", theory=True)
    fig.suptitle("All methods on the paper's protocol")
    fig.tight_layout()
    files["all"] = out / "all_methods.png"
    fig.savefig(files["all"], dpi=120)
    plt.close(fig)
    return files


# --- command line ----------------------------------------------------------------------


def _int_list(text: str) -> tuple[int, ...]:
    try:
        if ".." in text:
            lo, hi = text.split("..", 1)
            vals = tuple(range(int(lo), int(hi) + 1))
        else:
            vals = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'a..b' or 'a,b,c'") from None
    if not vals or min(vals) < 2:
        raise argparse.ArgumentTypeError(f"{text!r}: grid sides must be integers >= 2")
    return vals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench paper`` (the common ``--out --seed --trials`` come first)."""
    parser.add_argument(
        "--trials-large-noise",
        type=int,
        default=None,
        metavar="T",
        help="trials per n at eps_bar = pi/3 (default: --trials if given, "
        "else 100 as in the paper)",
    )
    parser.add_argument(
        "--sizes",
        type=_int_list,
        default=None,
        metavar="a..b",
        help="grid sides n at pi/8 (default 3..20)",
    )
    parser.add_argument(
        "--sizes-large-noise",
        type=_int_list,
        default=None,
        metavar="a..b",
        help="grid sides n at pi/3 (default 3..10)",
    )
    parser.add_argument(
        "--methods",
        default=None,
        help="comma-separated subset of: "
        + ", ".join(list(CAMNET_METHODS) + list(refs.REFERENCE_SOLVERS)),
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
        help="instead: join earlier runs of other methods (same sweeps and seed) into --out",
    )


def run(args: argparse.Namespace) -> int:
    """Run ``camnet bench paper`` from parsed arguments; prints the summary table."""
    from pipeline.errors import ConfigError

    if args.merge:
        if not args.out:
            raise ConfigError("--merge needs --out (the folder to write)")
        res = merge_paper_runs(args.out, args.merge)
        print(_common.format_table(res.summary, _TABLE_COLUMNS))
        print(f"wrote {args.out}")
        return 0
    trials = args.trials
    if trials is not None and trials < 1:
        raise ConfigError(f"--trials {trials}: must be at least 1")
    t_small = trials if trials is not None else DEFAULT_SWEEPS[0].trials
    t_large = args.trials_large_noise or (
        trials if trials is not None else DEFAULT_SWEEPS[1].trials
    )
    sweeps = (
        Sweep("pi8", math.pi / 8, args.sizes or DEFAULT_SWEEPS[0].sizes, t_small),
        Sweep("pi3", math.pi / 3, args.sizes_large_noise or DEFAULT_SWEEPS[1].sizes, t_large),
    )
    methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
    out = Path(args.out) if args.out else _common.default_out_dir("paper")
    res = run_paper(
        out_dir=out,
        seed=args.seed,
        sweeps=sweeps,
        methods=methods,
        references="none" if args.no_references else "auto",
        plots=not args.no_plots,
        progress=True,
    )
    print(_common.format_table(res.summary, _TABLE_COLUMNS))
    for m, why in res.skipped.items():
        print(f"skipped {m}: {why}")
    print(f"wrote {out}")
    return 0
