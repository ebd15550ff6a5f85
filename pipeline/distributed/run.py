"""One distributed run: first estimate, K, step C, with the counts of every stage.

:func:`simulate` chains the stages of Sec. 6 on the simulator (:mod:`.simulator`):

1. ``first_estimate``: Algorithm 1, step A (eq. 20) along the spanning tree. The
   Tree-algorithm needs it for K; both algorithms use it as step C's start (``K = 0`` on tree
   edges in both, so it is the tree spread of ``eta + 2 pi K``, as the centralised
   :func:`pipeline.so2.estimate.estimate_yaws` warm-starts its solver). The Minimal cycles-algorithm's
   K stage does not depend on it; the stages still run one after the other.
2. ``k``: Algorithm 1, step B (:mod:`.tree_algorithm`) or Algorithm 2, steps A-B
   (:mod:`.minimal_cycles`).
3. ``bounds`` (Chebyshev with ``chebyshev_bounds="local"`` only): the spectral bounds by
   messages over the tree (:mod:`.bounds`).
4. ``step_c``: relaxation (:mod:`.step_c`, or :mod:`.async_step_c` for ``"gauss-seidel"``)
   until the distributed stop rule ends it (``stop="local"``, the default) or to the oracle
   tolerance (``stop="oracle"``), then eq. (18)'s wrap.

The stop rule needs a diameter bound known to every camera: twice the spanning tree's depth
(every camera is within ``h`` tree hops of the anchor), a property of the tree the algorithms
are given.

Spanning tree and T-minimal cycles are the algorithms' inputs (Algorithm 1 line 1, Algorithm
2 lines 2-3): they are built centrally with the same functions as ``camnet estimate``
(:func:`pipeline.graph.trees.spanning_tree`, :func:`pipeline.graph.cycles.minimal_cycles`), so the same
tree and basis give the same K.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.config import SO2Config
from pipeline.distributed.async_step_c import run_async
from pipeline.distributed.bounds import local_bounds
from pipeline.distributed.minimal_cycles import minimal_cycles_k
from pipeline.distributed.simulator import Clock, Faults, StageCounts, stage_counts
from pipeline.distributed.step_c import (
    STALL_MIN_WINDOW,
    STEP_C_METHODS,
    StepCProblem,
    StopRule,
    centralised_solution,
    iterate,
    run_synchronised,
    spectral_bounds,
)
from pipeline.distributed.tree_algorithm import first_estimate, tree_k
from pipeline.errors import ConfigError, DegenerateInputError
from pipeline.geometry.angles import wrap
from pipeline.graph.arrays import adjacency, check_graph, connected_components
from pipeline.graph.cycles import minimal_cycles
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import spanning_tree

__all__ = ["ALGORITHMS", "SimulationResult", "simulate"]

logger = logging.getLogger(__name__)

ALGORITHMS = ("tree", "minimal-cycles")
STAGES = ("first_estimate", "k", "bounds", "step_c")
STOPS = ("local", "oracle")
BOUNDS = ("arpack", "local")


@dataclass(frozen=True)
class SimulationResult:
    """A distributed run.

    Attributes
    ----------
    yaw_rad : (N,) float64
        Eq. (18): ``wrap`` of the cameras' step-C values, anchor 0; NaN if incomplete.
    theta_rad : (N,) float64
        The unwrapped step-C values.
    k_hat : (M,) int64
        ``K_hat`` as the cameras hold it after the K stage.
    theta_fe_rad : (N,) float64
        The first estimate (eq. 20).
    stages : dict of str -> StageCounts
        ``first_estimate``, ``k``, ``step_c`` (those that ran).
    complete : bool
    reasons : tuple of str
        Why the result is not the centralised answer, when it is not.
    info : dict
        Everything else written into the result's ``simulation`` object.
    """

    yaw_rad: np.ndarray
    theta_rad: np.ndarray
    k_hat: np.ndarray
    theta_fe_rad: np.ndarray
    stages: dict
    complete: bool
    reasons: tuple
    info: dict = field(default_factory=dict)

    @property
    def rounds(self) -> int:
        return int(sum(s.rounds for s in self.stages.values()))

    @property
    def messages(self) -> int:
        return int(sum(s.messages for s in self.stages.values()))

    @property
    def values(self) -> int:
        return int(sum(s.values for s in self.stages.values()))


def _curve(errors: np.ndarray, points: int = 120) -> list:
    """``[[iteration, error], ...]`` at about ``points`` log-spaced iterations (and the last)."""
    k = errors.size - 1
    idx = np.unique(
        np.concatenate([[0], np.round(np.geomspace(1, max(k, 1), points)).astype(int), [k]])
    )
    idx = idx[idx <= k]
    return [[int(i), float(errors[i])] for i in idx]


def _messages_at(cumulative: np.ndarray, round_: int | None) -> int | None:
    """Transmissions up to round ``round_`` (None when the tolerance was not reached)."""
    return None if round_ is None else int(cumulative[round_])


def _times(iterations: int | None, per_iteration: int) -> int | None:
    return None if iterations is None else int(iterations) * int(per_iteration)


def _shortfall(conv: dict, tolerance_rad: float, rule, stalled_at: float | None) -> dict:
    """``stalled``, ``error_floor_rad``, ``within_tolerance`` and ``shortfall`` (why the
    error at the stop is above ``tolerance_rad``, or None) of step C's ``conv``."""
    err = conv["final_error_rad"]
    out = {
        "stalled": stalled_at is not None,
        "error_floor_rad": stalled_at,
        "within_tolerance": bool(err <= tolerance_rad),
        "shortfall": None,
    }
    if stalled_at is not None:
        out["shortfall"] = (
            f"the error against the centralised solution stopped decreasing at "
            f"{stalled_at:.3g} rad (under 0.1 % gain over the last {STALL_MIN_WINDOW} or more "
            f"iterations): the double-precision floor of the iteration (its fixed point, with "
            f"the per-camera coefficients w/d rounded to double, differs from the centralised "
            f"solution by rounding amplified by the condition number), not slow convergence"
        )
    elif err > tolerance_rad and rule is not None:
        out["shortfall"] = (
            f"the distributed rule stopped at {err:.3g} rad, above {tolerance_rad:g} rad: "
            f"updates below {rule.update_tol_rad:g} rad bound the error only through the "
            f"contraction rate (error <~ update / (1 - rate)); lower --stop-update-rad or use "
            f"--stop oracle"
        )
    elif err > tolerance_rad:
        out["shortfall"] = (
            f"the iteration cap came first: {err:.3g} rad, above {tolerance_rad:g} rad; "
            f"raise --max-iterations"
        )
    return out


def simulate(
    graph: MeasurementGraph,
    *,
    algorithm: str = "minimal-cycles",
    tree: str = "bfs",
    grid_cols: int | None = None,
    step_c: str = "chebyshev",
    tolerance_rad: float = 1e-9,
    faults: Faults | None = None,
    max_iterations: int = 200_000,
    minimal_exact_max_length: int = SO2Config.minimal_exact_max_length,
    stop: str = "local",
    stop_update_rad: float = 1e-11,
    stop_window: int = 10,
    chebyshev_bounds: str = "arpack",
    update_probability: float = 0.5,
) -> SimulationResult:
    """Run a distributed algorithm of Sec. 6 on ``graph`` and count its communication.

    Parameters
    ----------
    graph : MeasurementGraph
        Connected.
    algorithm : {"tree", "minimal-cycles"}
    tree : {"bfs", "comb", "max-weight"}
        Spanning tree rooted at the anchor (as ``so2.tree``).
    grid_cols : int, optional
        Columns of the row-major grid for ``tree="comb"``.
    step_c : {"jacobi", "chebyshev", "gauss-seidel"}
    tolerance_rad : float
        ``stop="oracle"``: step C stops at ``max_v |theta_v - theta_v^*| <= tolerance_rad``
        against the centralised solution ``theta^*`` (rad). Iterations to 1e-6 and 1e-9 rad
        (oracle figures of the plain iteration) are reported whatever the stop.
    faults : Faults, optional
        Loss, activation, a stopped camera, the seed.
    max_iterations : int
        Step C iteration (round, for gauss-seidel) cap.
    stop : {"local", "oracle"}
        The distributed stop rule (:class:`.step_c.StopRule`) or the oracle.
    stop_update_rad, stop_window : float, int
        The rule's update tolerance (rad) and window (consecutive small updates).
    chebyshev_bounds : {"arpack", "local"}
        Chebyshev's spectral bounds: central and exact, or by messages (:mod:`.bounds`).
    update_probability : float
        Gauss-Seidel: probability that an awake camera updates in a round.

    Returns
    -------
    SimulationResult

    Raises
    ------
    InputError, DegenerateInputError, ConfigError
        Bad graph (not connected, empty), unknown algorithm, tree or step C method.

    Examples
    --------
    A noise-free triangle, yaws (0, 3, -3) rad: one non-tree edge, K = 1 on it.

    >>> theta = np.array([0.0, 3.0, -3.0])
    >>> s, t = np.array([0, 1, 2]), np.array([1, 2, 0])
    >>> g = MeasurementGraph(tuple("abc"), s, t, wrap(theta[s] - theta[t]), np.ones(3))
    >>> res = simulate(g, algorithm="tree")
    >>> np.round(res.yaw_rad, 9).tolist(), res.k_hat.tolist()
    ([0.0, 3.0, -3.0], [0, 1, 0])
    >>> [(k, s.messages, s.rounds) for k, s in res.stages.items()][:2]
    [('first_estimate', 2, 1), ('k', 4, 2)]
    """
    t_start = time.perf_counter()
    if algorithm not in ALGORITHMS:
        raise ConfigError(
            f"algorithm {algorithm!r} is not one of {', '.join(map(repr, ALGORITHMS))}"
        )
    if step_c not in STEP_C_METHODS:
        raise ConfigError(
            f"step C method {step_c!r} is not one of {', '.join(map(repr, STEP_C_METHODS))}"
        )
    if not tolerance_rad > 0:
        raise ConfigError(f"tolerance {tolerance_rad} rad: give a positive number")
    if stop not in STOPS:
        raise ConfigError(f"stop {stop!r} is not one of {', '.join(map(repr, STOPS))}")
    if chebyshev_bounds not in BOUNDS:
        raise ConfigError(
            f"Chebyshev bounds {chebyshev_bounds!r} are not one of {', '.join(map(repr, BOUNDS))}"
        )
    if not 0.0 < update_probability <= 1.0:
        raise ConfigError(f"update probability {update_probability}: give a probability in (0, 1]")
    faults = Faults() if faults is None else faults
    check_graph(graph)
    n, m = graph.num_cameras, graph.num_edges
    if n < 2:
        raise DegenerateInputError("the measurement graph needs at least 2 cameras")
    count, labels = connected_components(graph)
    if count > 1:
        raise DegenerateInputError(
            f"the measurement graph has {count} connected components; the simulator needs a "
            f"connected graph (camnet estimate handles each component separately)"
        )
    if faults.stop_camera is not None and not 0 <= faults.stop_camera < n:
        raise ConfigError(f"stopped camera index {faults.stop_camera} is outside [0, {n})")
    adj = adjacency(graph)
    sp_tree = spanning_tree(graph, tree, grid_cols=grid_cols, adj=adj)
    clock = Clock(faults, graph.camera_ids)
    timing = {}
    info: dict = {
        "algorithm": algorithm,
        "tree": sp_tree.kind,
        "step_c_method": step_c,
        "stop": stop,
        "tolerance_rad": float(tolerance_rad),
        "num_cameras": int(n),
        "num_edges": int(m),
        "num_cycles": int(m - n + 1),
        "tree_depth": int(np.max(sp_tree.depth)),
        "faults": {
            "loss": float(faults.loss),
            "activation": float(faults.activation),
            "stop_camera": None
            if faults.stop_camera is None
            else graph.camera_ids[faults.stop_camera],
            "stop_round": int(faults.stop_round) if faults.stop_camera is not None else None,
            "rejoin_round": faults.rejoin_round,
            "seed": int(faults.seed),
        },
    }
    stages: dict[str, StageCounts] = {}
    reasons: list[str] = []
    nan_n = np.full(n, np.nan)

    def done(theta, k_hat, theta_fe, yaw=None):
        info["timing_s"] = {**timing, "total": time.perf_counter() - t_start}
        info["round_ends"] = {}
        acc = 0
        for name, st in stages.items():
            acc += st.rounds
            info["round_ends"][name] = acc
        return SimulationResult(
            yaw_rad=nan_n if yaw is None else yaw,
            theta_rad=theta,
            k_hat=k_hat,
            theta_fe_rad=theta_fe,
            stages=stages,
            complete=not reasons,
            reasons=tuple(reasons),
            info=info,
        )

    t0 = time.perf_counter()
    theta_fe, run_a = first_estimate(graph, sp_tree, clock)
    stages["first_estimate"] = run_a.counts
    timing["first_estimate"] = time.perf_counter() - t0
    empty_k = np.zeros(m, dtype=np.int64)
    if run_a.reason:
        reasons.append(f"first estimate: {run_a.reason}")
        return done(nan_n, empty_k, theta_fe)

    t0 = time.perf_counter()
    if algorithm == "tree":
        kst = tree_k(graph, sp_tree, theta_fe, clock)
    else:
        basis = minimal_cycles(graph, sp_tree, adj, exact_max_length=minimal_exact_max_length)
        timing["cycle_basis"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        kst = minimal_cycles_k(graph, basis, clock)
    stages["k"] = kst.run.counts
    info.update(kst.extra)
    timing["k"] = time.perf_counter() - t0
    if kst.run.reason:
        reasons.append(f"K: {kst.run.reason}")
        return done(nan_n, kst.k_hat, theta_fe)
    if not kst.copies_agree:
        reasons.append("K: the two ends of an edge hold different K (internal error)")
        return done(nan_n, kst.k_hat, theta_fe)
    k_hat = kst.k_hat

    t0 = time.perf_counter()
    problem = StepCProblem.build(graph, k_hat)
    central = centralised_solution(graph, k_hat, x0=theta_fe)
    x_ref = central.x
    timing["centralised_step_c"] = time.perf_counter() - t0
    rule = None
    if stop == "local":
        rule = StopRule(
            update_tol_rad=stop_update_rad,
            window=stop_window,
            diameter_bound=2 * int(np.max(sp_tree.depth)),
        )
    conv: dict = {
        "stop": stop,
        "reference": {
            "refinements": central.refinements,
            "lu_correction_rad": central.lu_correction_rad,
            "residual": central.residual,
        },
    }
    if rule is not None:
        conv.update(
            {
                "stop_update_rad": float(rule.update_tol_rad),
                "stop_window": int(rule.window),
                "diameter_bound": int(rule.diameter_bound),
            }
        )
    t0 = time.perf_counter()
    bounds = None
    if step_c == "chebyshev" and chebyshev_bounds == "arpack":
        bounds = spectral_bounds(problem, graph)
    elif step_c == "chebyshev":
        lb = local_bounds(graph, sp_tree, problem.d, clock)
        stages["bounds"] = lb.counts
        if lb.reason:
            reasons.append(f"bounds: {lb.reason}")
            return done(nan_n, k_hat, theta_fe)
        bounds = lb.bounds
    timing["bounds"] = time.perf_counter() - t0
    if bounds is not None:
        conv["bounds_kind"] = chebyshev_bounds
        info["spectral_bounds"] = [float(bounds[0]), float(bounds[1])]
    t0 = time.perf_counter()
    if step_c == "gauss-seidel":
        arun = run_async(
            problem,
            adj.eid,
            theta_fe,
            x_ref,
            clock,
            update_probability=update_probability,
            stop=rule,
            tolerance_rad=tolerance_rad,
            max_rounds=max_iterations,
        )
        timing["step_c_simulate"] = time.perf_counter() - t0
        stages["step_c"] = arun.counts
        x = arun.x
        conv.update(
            {
                "iterations": int(arun.counts.rounds),
                "reached_tolerance": bool(arun.reached),
                "final_error_rad": float(np.max(np.abs(x - x_ref))),
                "iterations_to_1e-6_rad": arun.to_tolerance.get(1e-6),
                "iterations_to_1e-9_rad": arun.to_tolerance.get(1e-9),
                "messages_to_1e-6_rad": _messages_at(arun.messages, arun.to_tolerance.get(1e-6)),
                "messages_to_1e-9_rad": _messages_at(arun.messages, arun.to_tolerance.get(1e-9)),
                "messages_per_iteration": int(problem.num_entries),
                "update_probability": float(update_probability),
                "updates": int(arun.updates),
                "curve": _curve(arun.errors),
            }
        )
        if rule is not None and arun.first_done is not None:
            conv["first_done_iteration"] = int(arun.first_done)
        conv.update(_shortfall(conv, tolerance_rad, rule, stalled_at=None))
        if arun.reason:
            reasons.append(f"step C: {arun.reason}")
        elif not arun.reached:
            reasons.append(
                f"step C (gauss-seidel) did not reach {tolerance_rad:g} rad in "
                f"{arun.counts.rounds} rounds (error {conv['final_error_rad']:.3g} rad)"
            )
        info["step_c"] = conv
        if reasons:
            return done(x, k_hat, theta_fe)
        yaw = wrap(x - x[graph.anchor])
        info["max_abs_diff_to_centralised_rad"] = float(np.max(np.abs(wrap(yaw - wrap(x_ref)))))
        return done(x, k_hat, theta_fe, yaw)
    res = iterate(
        problem,
        theta_fe,
        x_ref,
        method=step_c,
        tolerance_rad=tolerance_rad,
        max_iterations=max_iterations,
        bounds=bounds,
        stop=rule,
    )
    timing["step_c_iterate"] = time.perf_counter() - t0
    conv.update(
        {
            "iterations": int(res.iterations),
            "reached_tolerance": bool(res.reached),
            "final_error_rad": float(np.max(np.abs(res.x - x_ref))),
            "iterations_to_1e-6_rad": res.to_tolerance.get(1e-6),
            "iterations_to_1e-9_rad": res.to_tolerance.get(1e-9),
            # Synchronous: one message per adjacency entry per iteration (fault-free count).
            "messages_to_1e-6_rad": _times(res.to_tolerance.get(1e-6), problem.num_entries),
            "messages_to_1e-9_rad": _times(res.to_tolerance.get(1e-9), problem.num_entries),
            "messages_per_iteration": int(problem.num_entries),
            "curve": _curve(res.errors),
        }
    )
    if rule is not None and res.first_done is not None:
        conv["first_done_iteration"] = int(res.first_done)
    floor = float(np.min(res.errors)) if res.stalled else None
    conv.update(_shortfall(conv, tolerance_rad, rule, stalled_at=floor))
    if not res.reached:
        what = (
            "every camera did not stop"
            if rule is not None
            else f"did not reach {tolerance_rad:g} rad"
        )
        why = f": {conv['shortfall']}" if res.stalled else ""
        reasons.append(
            f"step C ({step_c}) {what} in {res.iterations} iterations (error "
            f"{conv['final_error_rad']:.3g} rad){why}"
        )
    t0 = time.perf_counter()
    send_last = rule is not None
    target = res.stop_iteration if rule is not None else res.iterations
    if faults.any:
        run_c = run_synchronised(
            problem, theta_fe, target, clock, method=step_c, bounds=bounds, send_last=send_last
        )
        stages["step_c"] = run_c.counts
        x = run_c.x
        if run_c.reason:
            reasons.append(f"step C: {run_c.reason}")
        else:
            conv["matches_fault_free_iterates"] = bool(np.array_equal(x, res.x))
    else:
        # Fault-free: the synchronised run's counts in closed form (tested against it): one
        # round per iteration, one message per adjacency entry per iteration (the stop rule:
        # each camera also sends its last value, with the done flag: one more round).
        deg = np.diff(problem.ptr)
        if rule is None:
            per = res.iterations * deg
            rounds_c = res.iterations
        else:
            per = (np.maximum(res.stop_iteration, 0) + 1) * deg
            rounds_c = res.iterations + 1
        stages["step_c"] = stage_counts(
            rounds_c, per, int(per.sum()), 0, values_per_message=2 if send_last else 1
        )
        x = res.x
        clock.round += rounds_c
    timing["step_c_simulate"] = time.perf_counter() - t0
    info["step_c"] = conv
    if reasons:
        return done(x, k_hat, theta_fe)
    yaw = wrap(x - x[graph.anchor])
    info["max_abs_diff_to_centralised_rad"] = float(np.max(np.abs(wrap(yaw - wrap(x_ref)))))
    return done(x, k_hat, theta_fe, yaw)
