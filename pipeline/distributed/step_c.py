"""Step C distributed: the anchored weighted Laplacian system by neighbour-only relaxation.

Step C (eq. 16, weighted as in :mod:`pipeline.so2`) solves ``L_w theta = A^T W y`` with
``y = eta + 2 pi K_hat`` and ``theta_anchor = 0``. Camera v's row reads

    theta_v = sum_{e at v} (w_e / d_v) theta_{other(e)} + b_v,
    b_v = (1 / d_v) sum_{e at v} sigma_{v,e} w_e y_e,

``d_v = sum w_e``, ``sigma = +1`` when v is ``s(e)`` (``theta_s - theta_t ~ y_e``) and -1 when
v is ``t(e)``. Each camera knows ``y_e`` and ``w_e`` of its incident edges after the K stage,
and in every iteration it needs only its neighbours' current values (one message of one value
per neighbour and iteration: ``2 M`` messages per iteration). The map is stored once as CSR
over the adjacency entries (``coef = w / d``, zero on the anchor's row, and ``b``) and applied
by one compiled sweep (numba, ``cache=True``): one sparse mat-vec per iteration, a few ms at
10^5 cameras.

Methods
-------
``"jacobi"``
    ``theta^{k+1} = J(theta^k)`` for every camera but the anchor (Barooah & Hespanha's Jacobi
    relaxation, the paper's ref. [4]). It converges since the grounded Laplacian is an
    irreducibly diagonally dominant M-matrix; its rate is ``1 - lambda_min(D^-1 L_red)``,
    which is ``O(1 / (N log N))`` on a grid anchored at a corner.
``"chebyshev"``
    Chebyshev semi-iteration on the same Jacobi map (Saad, *Iterative Methods for Sparse
    Linear Systems*, 2nd ed., Alg. 12.1, on ``D^-1 L_red``): ``r^k = J(theta^k) - theta^k``,
    ``d^k = alpha_k d^{k-1} + beta_k r^k``, ``theta^{k+1} = theta^k + d^k`` with scalars that
    depend only on ``k`` and on bounds ``[lambda_min, lambda_max]`` of the spectrum of
    ``D^-1 L_red``; rate ``1 - 2 sqrt(lambda_min / lambda_max)``. Same messages per iteration.
``"gauss-seidel"``
    Asynchronous randomised relaxation, :mod:`.async_step_c` (no synchroniser: stale values).

Spectral bounds for Chebyshev (``bounds``): ``"arpack"`` computes them once, centrally
(:func:`spectral_bounds`, ARPACK, 0.1 % margins) and gives them to every camera, as a designer
would configure them (not counted); ``"local"`` derives them by messages
(:mod:`.bounds`: ``lambda_max <= 2`` and a tree bound on ``lambda_min``), counted as a stage.

Stopping (``stop``)
-------------------
``None`` (the oracle): the simulator, which knows the centralised solution, stops at the first
``k`` with ``max_v |theta_v^k - theta_v^*| <= tol``. Used for the benchmark's "rounds to 1e-6
/ 1e-9 rad" figures. A :class:`StopRule` (the default of ``camnet simulate``): each camera
keeps a streak counter ``c_v``, sent with its value (a second number per message):
``c_v^{k+1} = 0`` if ``|theta_v^{k+1} - theta_v^k| > update_tol``, else
``1 + min(c_v^k, min_u c_u^k)`` over its neighbours. By induction ``c_v^k >= w + D`` implies
that every camera within ``D`` hops made updates ``<= update_tol`` in ``w`` consecutive
iterations; with ``D`` an upper bound on the diameter (twice the spanning tree's depth, which
bounds it) every camera did. Such a camera declares "done"; the flag travels with the next
value message (max-consensus: a camera is done when it or a neighbour was at the previous
iteration), and a done camera stops after sending its last value. Every camera therefore stops
within ``D`` iterations of the first. The error at the stop is measured (oracle) and reported,
never used: small updates bound it only through the contraction rate (``error <~ update_tol /
(1 - rate)``).

Accuracy: the iterates converge to the fixed point of ``J`` as stored, whose ``coef = w / d``
and ``b`` are rounded to double; their rows then sum to 1 only to rounding, a leak of ~1e-16
x ``|theta|`` per camera, amplified by the grounded system's condition number. On the
10^5-camera triangular lattice of ``bench distributed`` (``|theta|`` up to 92 rad unwrapped)
that fixed point is 3.2e-10 rad from the exact least-squares solution, and Chebyshev reaches
1.3e-11 rad of it; the plain sparse LU solve is itself 7.6e-10 rad off, so the reference is
refined (:func:`centralised_solution`). (An update in residual form, ``(c_v + sum_e w_e
(theta_u - theta_v)) / d_v``, has no leak: 6.6e-13 instead of 3.5e-11 rad on the 10^4
lattice, measured once; not adopted here.)

Faults: the local synchroniser (Jacobi and Chebyshev). A camera computes iteration ``k + 1``
only when it holds every neighbour's iteration-``k`` value; lost messages are re-sent, stopped
or sleeping cameras delay their neighbours. The iterates (and so the streak counters and the
stop iterations) are exactly those of the fault-free run (same floating-point operations in
the same order, tested), only later: loss costs rounds and messages, never accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from pipeline.config import SO2Config
from pipeline.distributed.simulator import Clock, StageCounts, stage_counts
from pipeline.errors import ConfigError
from pipeline.geometry.angles import TWO_PI
from pipeline.graph.arrays import adjacency, laplacian
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.so2.step_c import LaplacianSolver, solve_step_c

__all__ = [
    "STEP_C_METHODS",
    "CentralSolution",
    "IterationResult",
    "StepCProblem",
    "StepCRun",
    "StopRule",
    "centralised_solution",
    "chebyshev_coefficients",
    "iterate",
    "run_synchronised",
    "spectral_bounds",
    "stalled",
]

STEP_C_METHODS = ("jacobi", "chebyshev", "gauss-seidel")


@dataclass(frozen=True)
class StopRule:
    """The distributed stopping rule (module notes).

    Attributes
    ----------
    update_tol_rad : float
        A camera's update counts as small when ``|theta^{k+1} - theta^k| <=`` this (rad).
    window : int
        Consecutive small updates every camera must have made (count).
    diameter_bound : int
        Upper bound on the graph's diameter (hops) known to every camera.
    """

    update_tol_rad: float = 1e-11
    window: int = 10
    diameter_bound: int = 1

    def __post_init__(self):
        if not self.update_tol_rad > 0:
            raise ConfigError(
                f"stop update tolerance {self.update_tol_rad} rad: give a positive number"
            )
        if self.window < 1:
            raise ConfigError(f"stop window {self.window}: give 1 or more")
        if self.diameter_bound < 0:
            raise ConfigError(f"diameter bound {self.diameter_bound}: give 0 or more")

    @property
    def threshold(self) -> int:
        """Streak at which a camera declares done: ``window + diameter_bound``."""
        return int(self.window + self.diameter_bound)


@numba.njit(cache=True)
def _apply_gather(ptr, nbr, coef, b, x, out):
    """``out = P x + b`` with ``P`` the CSR (ptr, nbr, coef)."""
    for i in range(ptr.shape[0] - 1):
        acc = 0.0
        for j in range(ptr[i], ptr[i + 1]):
            acc += coef[j] * x[nbr[j]]
        out[i] = acc + b[i]


@numba.njit(cache=True)
def _apply_entries(ptr, coef, b, vals, out):
    """``out_i = sum_j coef_j vals_j + b_i`` over row i's entries (same order as the gather)."""
    for i in range(ptr.shape[0] - 1):
        acc = 0.0
        for j in range(ptr[i], ptr[i + 1]):
            acc += coef[j] * vals[j]
        out[i] = acc + b[i]


@numba.njit(cache=True)
def _sweep(ptr, nbr, coef, b, x, dvec, alpha, beta, cheb, frozen, x_ref, xn, upd):
    """One synchronous iteration for every camera not ``frozen``; returns the max error.

    ``xn`` gets the new iterate, ``upd`` the absolute update of each camera (0 if frozen).
    Chebyshev (``cheb``): ``d = alpha d + beta (J x - x)``, ``x + d``; else ``J x``.
    """
    err = 0.0
    for i in range(ptr.shape[0] - 1):
        if frozen[i]:
            v = x[i]
            upd[i] = 0.0
        else:
            acc = 0.0
            for j in range(ptr[i], ptr[i + 1]):
                acc += coef[j] * x[nbr[j]]
            jx = acc + b[i]
            if cheb:
                dvec[i] = alpha * dvec[i] + beta * (jx - x[i])
                v = x[i] + dvec[i]
            else:
                v = jx
            upd[i] = abs(v - x[i])
        xn[i] = v
        e = abs(v - x_ref[i])
        if e > err:
            err = e
    return err


@numba.njit(cache=True)
def _streak(ptr, nbr, small, c, frozen, c_new):
    """``c_new_v = 0`` if not small, else ``1 + min(c_v, min_u c_u)`` (frozen: unchanged)."""
    for i in range(ptr.shape[0] - 1):
        if frozen[i]:
            c_new[i] = c[i]
            continue
        if not small[i]:
            c_new[i] = 0
            continue
        lo = c[i]
        for j in range(ptr[i], ptr[i + 1]):
            if c[nbr[j]] < lo:
                lo = c[nbr[j]]
        c_new[i] = lo + 1


@dataclass(frozen=True)
class StepCProblem:
    """Per-camera data of step C, laid out over the adjacency entries (CSR by camera).

    Entry ``j`` of camera ``row[j]`` is the message from neighbour ``nbr[j]``; ``w[j] = w_e``,
    ``c[j] = sigma w_e y_e``, ``coef[j] = w_e / d_v`` (0 on the anchor's row) and
    ``b_v = sum_j c_j / d_v`` (0 at the anchor): ``J(x) = P x + b``.
    """

    n: int
    anchor: int
    ptr: np.ndarray
    row: np.ndarray
    nbr: np.ndarray
    w: np.ndarray
    c: np.ndarray
    d: np.ndarray
    coef: np.ndarray
    b: np.ndarray

    @classmethod
    def build(cls, graph: MeasurementGraph, k_hat: np.ndarray) -> StepCProblem:
        adj = adjacency(graph)
        n = graph.num_cameras
        eid = adj.eid
        row = np.repeat(np.arange(n, dtype=np.int64), np.diff(adj.ptr))
        w = np.asarray(graph.weight, dtype=np.float64)[eid]
        y = np.asarray(graph.eta_rad, dtype=np.float64) + TWO_PI * np.asarray(
            k_hat, dtype=np.float64
        )
        sigma = np.where(np.asarray(graph.source)[eid] == row, 1.0, -1.0)
        c = sigma * w * y[eid]
        d = np.add.reduceat(w, adj.ptr[:-1]) if eid.size else np.ones(n)
        anchor = int(graph.anchor)
        coef = w / d[row]
        coef[row == anchor] = 0.0
        b = (np.add.reduceat(c, adj.ptr[:-1]) if eid.size else np.zeros(n)) / d
        b[anchor] = 0.0
        ptr = np.ascontiguousarray(adj.ptr, dtype=np.int64)
        nbr = np.ascontiguousarray(adj.nbr, dtype=np.int64)
        return cls(n, anchor, ptr, row, nbr, w, c, d, coef, b)

    @property
    def num_entries(self) -> int:
        return int(self.nbr.shape[0])

    def jacobi(self, x_nbr: np.ndarray) -> np.ndarray:
        """``J`` from the neighbour values of every entry; 0 at the anchor."""
        out = np.empty(self.n)
        _apply_entries(self.ptr, self.coef, self.b, np.ascontiguousarray(x_nbr, np.float64), out)
        return out

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``J(x) = P x + b`` (the same bits as :meth:`jacobi` of ``x[nbr]``)."""
        out = np.empty(self.n)
        _apply_gather(
            self.ptr, self.nbr, self.coef, self.b, np.ascontiguousarray(x, np.float64), out
        )
        return out


@dataclass(frozen=True)
class CentralSolution:
    """The centralised step C the iterations are measured against (:func:`centralised_solution`).

    Attributes
    ----------
    x : (N,) float64
        ``theta*`` (rad, unwrapped), ``x[anchor] = 0``.
    lu_correction_rad : float
        ``max_v |x_v - x_LU,v|``: how far the refined solution moved from the plain sparse LU
        solve (rad; 7.6e-10 rad on the 10^5-camera triangular lattice of ``bench
        distributed``, 8.4e-11 rad on its 10^4 one).
    residual : float
        ``max_v |(A^T W y - L_w x)_v|`` over the cameras but the anchor after the last round
        (long double; ~1e-16 x the largest ``|A^T W y|`` entry is rounding).
    refinements : int
        Rounds of iterative refinement made.
    """

    x: np.ndarray
    lu_correction_rad: float
    residual: float
    refinements: int


#: :func:`centralised_solution`: rounds of iterative refinement (one already brings the
#: long-double residual to rounding, 1e-16, on the 10^5-camera lattices; the others check it).
REFINEMENTS = 3


def centralised_solution(
    graph: MeasurementGraph,
    k_hat: np.ndarray,
    x0: np.ndarray | None = None,
    refinements: int = REFINEMENTS,
) -> CentralSolution:
    """Step C solved centrally (eq. 16-18) to the accuracy the distributed iterations reach.

    A sparse LU solve (``so2.solver = "direct"``) alone is only as accurate as ``cond(L_w)
    x 1e-16``: 7.6e-10 rad off on the 10^5-camera triangular lattice (condition number ~1e7,
    ``|theta|`` up to 92 rad unwrapped), which the distributed Chebyshev iterate, converging
    to its own map's fixed point, passes (the "1.09e-9 rad floor" against the LU solution was
    the LU's error). So it is refined: ``x += solve(b - L_w x)``, the residual summed in long
    double (``np.longdouble``: 80-bit on x86-64; where it is plain double the refinement
    still removes the factorisation's error, not the residual's rounding), ``x`` kept in long
    double, ``refinements`` rounds. The same code path for every graph size.

    Parameters
    ----------
    graph : MeasurementGraph
    k_hat : (M,) int
    x0 : (N,) float64, optional
        Warm start (unused by the direct solver).
    refinements : int
    """
    solver = LaplacianSolver(graph, SO2Config(solver="direct"))
    x_lu, _, _ = solve_step_c(graph, k_hat, solver, x0=x0)
    x_lu = x_lu - x_lu[graph.anchor]
    n = graph.num_cameras
    y = np.asarray(graph.eta_rad, dtype=np.float64) + TWO_PI * np.asarray(k_hat, dtype=np.float64)
    wy = np.asarray(graph.weight, dtype=np.float64) * y
    rhs = (
        np.bincount(graph.source, weights=wy, minlength=n)
        - np.bincount(graph.target, weights=wy, minlength=n)
    ).astype(np.longdouble)
    lap = solver.lap.tocsr()
    data = lap.data.astype(np.longdouble)
    rows = np.repeat(np.arange(n), np.diff(lap.indptr))
    x = x_lu.astype(np.longdouble)

    def residual(x):
        # The anchor's row is not an equation of the anchored problem (its data's rows sum
        # to zero only to rounding: the grounded solve absorbs that there).
        res = rhs - _ld_rowsum(rows, data * x[lap.indices], n)
        res[graph.anchor] = 0.0
        return res

    res = residual(x)
    for _ in range(refinements):
        dx, _, _ = solver.solve(res.astype(np.float64))
        x = x + dx.astype(np.longdouble)
        x = x - x[graph.anchor]
        res = residual(x)
    x64 = x.astype(np.float64)
    return CentralSolution(
        x64,
        float(np.max(np.abs(x64 - x_lu))),
        float(np.max(np.abs(res))) if n else 0.0,
        int(refinements),
    )


def _ld_rowsum(rows: np.ndarray, vals: np.ndarray, n: int) -> np.ndarray:
    """Row sums of long-double ``vals`` (``np.bincount`` would round them to double)."""
    out = np.zeros(n, dtype=np.longdouble)
    np.add.at(out, rows, vals)
    return out


def spectral_bounds(problem: StepCProblem, graph: MeasurementGraph) -> tuple[float, float]:
    """``[lambda_min, lambda_max]`` of ``D^-1 L_red`` (anchor row and column removed), with
    0.1 % margins outwards (lambda_max capped at 2, Gershgorin's bound). Central (ARPACK)."""
    n = graph.num_cameras
    keep = np.flatnonzero(np.arange(n) != graph.anchor)
    lap = laplacian(graph).tocsr()[keep][:, keep]
    dinv = 1.0 / np.sqrt(problem.d[keep])
    S = (sp.diags(dinv) @ lap @ sp.diags(dinv)).tocsc()
    if keep.size <= 400:
        ev = np.linalg.eigvalsh(S.toarray())
        lo, hi = float(ev[0]), float(ev[-1])
    else:
        lo = float(spla.eigsh(S, k=1, sigma=0.0, which="LM", return_eigenvectors=False)[0])
        hi = float(spla.eigsh(S, k=1, which="LA", return_eigenvectors=False, tol=1e-8)[0])
    return 0.999 * lo, min(2.0, 1.001 * hi)


def chebyshev_coefficients(bounds: tuple[float, float], count: int) -> tuple[np.ndarray, ...]:
    """``alpha_k, beta_k`` of ``d^k = alpha_k d^{k-1} + beta_k r^k`` for ``k < count``
    (Saad, Alg. 12.1)."""
    a, b = bounds
    theta = 0.5 * (b + a)
    delta = 0.5 * (b - a)
    sigma = theta / delta
    alpha = np.zeros(count)
    beta = np.zeros(count)
    if count:
        beta[0] = 1.0 / theta
    rho = 1.0 / sigma
    for k in range(1, count):
        rho_new = 1.0 / (2.0 * sigma - rho)
        alpha[k] = rho_new * rho
        beta[k] = 2.0 * rho_new / delta
        rho = rho_new
    return alpha, beta


@dataclass(frozen=True)
class IterationResult:
    """Fault-free iterates measured against the centralised solution.

    Attributes
    ----------
    x : (N,) float64
        The cameras' values at the stop.
    iterations : int
        Oracle: first iteration with error <= the tolerance (or the cap). Stop rule: the last
        camera's stop iteration.
    reached : bool
        Oracle: the tolerance was met. Stop rule: every camera stopped before the cap.
    errors : (K + 1,) float64
        ``max_v |x_v^k - x_v^*|`` for ``k = 0 .. K`` (rad): the convergence curve of the plain
        iteration (with the stop rule too: continued without freezing until the smallest
        report tolerance, for the oracle figures).
    to_tolerance : dict
        ``{tol: first k with error <= tol, or None}`` for each tolerance asked.
    stop_iteration : (N,) int64 or None
        Stop rule: the iteration each camera stopped at (-1: never).
    first_done : int or None
        Stop rule: the first iteration at which a camera declared done.
    error_at_stop_rad : float or None
        Stop rule: ``max_v |x_v - x_v^*|`` of the values the cameras stopped with (rad).
    stalled : bool
        The error against ``x_ref`` stopped decreasing before the goal (:func:`stalled`): a
        floating-point floor, not slow convergence; the tolerances not met then have no
        count. Against the refined :func:`centralised_solution` the floor is the distance
        from the iteration's own fixed point (``J`` with ``coef = w / d`` and ``b`` rounded
        to double, module notes) to ``theta*``: 3.4e-10 rad on the 10^5-camera triangular
        lattice of ``bench distributed`` (against a plain LU solution it was 1.09e-9 rad,
        the LU's own error).
    """

    x: np.ndarray
    iterations: int
    reached: bool
    errors: np.ndarray
    to_tolerance: dict
    stop_iteration: np.ndarray | None = None
    first_done: int | None = None
    error_at_stop_rad: float | None = None
    stalled: bool = False


#: :func:`stalled`: checked every this many iterations, over at least twice this window.
STALL_CHECK_EVERY = 500
STALL_MIN_WINDOW = 2_000
#: A window whose best error is above this fraction of the best before it has stalled.
STALL_FACTOR = 0.999


def stalled(errors: list) -> bool:
    """True when the last half of the curve (at least :data:`STALL_MIN_WINDOW` iterations)
    has not improved the best error before it by 0.1 %.

    Checked every :data:`STALL_CHECK_EVERY` iterations. A converging iteration improves by far
    more over such a window (Jacobi at rate 0.99999 per iteration: 2 % over 2000); at the
    floating-point floor the error only jitters (relative 1e-6).
    """
    k = len(errors) - 1
    if k < 2 * STALL_MIN_WINDOW or k % STALL_CHECK_EVERY:
        return False
    split = k - max(STALL_MIN_WINDOW, k // 2)
    return min(errors[split:]) > STALL_FACTOR * min(errors[:split])


def _check_method(method: str, allowed=("jacobi", "chebyshev")) -> None:
    if method not in allowed:
        raise ConfigError(f"step C method {method!r} is not one of {', '.join(map(repr, allowed))}")


def _any_neighbour(problem: StepCProblem, flag: np.ndarray) -> np.ndarray:
    return np.maximum.reduceat(flag[problem.nbr].astype(np.int8), problem.ptr[:-1]) > 0


def iterate(
    problem: StepCProblem,
    x0: np.ndarray,
    x_ref: np.ndarray,
    *,
    method: str,
    tolerance_rad: float = 1e-9,
    report_tolerances: tuple[float, ...] = (1e-6, 1e-9),
    max_iterations: int = 200_000,
    bounds: tuple[float, float] | None = None,
    stop: StopRule | None = None,
) -> IterationResult:
    """Fault-free synchronous iterations: to the oracle tolerance, or by the stop rule.

    Parameters
    ----------
    problem : StepCProblem
    x0 : (N,) float64
        Start (the first estimate ``theta_FE``: the spread of ``eta + 2 pi K`` along the
        tree, since ``K = 0`` on tree edges); ``x0[anchor]`` must be 0.
    x_ref : (N,) float64
        The centralised solution (unwrapped): the oracle stop and the curve.
    method : {"jacobi", "chebyshev"}
    tolerance_rad : float
        Oracle (``stop`` None): the result is the first iterate within this of ``x_ref``
        (max norm, rad), and the run goes on until the smallest report tolerance is met.
    report_tolerances : tuple of float
        Iteration counts to report (rad).
    max_iterations : int
    bounds : (float, float), optional
        Spectral bounds for Chebyshev (:func:`spectral_bounds` or :mod:`.bounds`).
    stop : StopRule, optional
        The distributed rule (module notes): run until every camera has stopped; the result's
        ``x`` is what they stopped with. The curve and ``to_tolerance`` are still the plain
        iteration's (continued from the first "done" without freezing; ``tolerance_rad`` is
        then unused).
    """
    _check_method(method)
    if method == "chebyshev" and bounds is None:
        raise ConfigError("Chebyshev needs spectral bounds")
    n = problem.n
    x = np.array(x0, dtype=np.float64)
    x[problem.anchor] = 0.0
    x_ref = np.ascontiguousarray(x_ref, dtype=np.float64)
    errs = [float(np.max(np.abs(x - x_ref)))]
    cheb = method == "chebyshev"
    if cheb:
        alpha, beta = chebyshev_coefficients(bounds, max_iterations + 1)
    else:
        alpha = beta = np.zeros(max_iterations + 1)
    dvec = np.zeros(n)
    xn = np.empty(n)
    upd = np.empty(n)
    done = np.zeros(n, dtype=bool)
    none_done = np.zeros(n, dtype=bool)
    stop_it = np.full(n, -1, dtype=np.int64)
    c = np.zeros(n, dtype=np.int64)
    c_new = np.zeros(n, dtype=np.int64)
    first_done = None
    snap = None
    floor = False
    args = (problem.ptr, problem.nbr, problem.coef, problem.b)
    goal = min(report_tolerances) if stop is not None else min((tolerance_rad, *report_tolerances))
    x_at = x.copy() if stop is None and errs[0] <= tolerance_rad else None
    k_at = 0 if x_at is not None else None
    k = 0
    while k < max_iterations:
        if stop is None and errs[-1] <= goal:
            break
        if stop is not None and done.all():
            break
        err = _sweep(*args, x, dvec, alpha[k], beta[k], cheb, done, x_ref, xn, upd)
        x, xn = xn, x
        k += 1
        errs.append(float(err))
        if not np.isfinite(err):
            break
        if stop is None:
            if x_at is None and err <= tolerance_rad:
                x_at, k_at = x.copy(), k
            if stalled(errs):
                floor = True
                break
            continue
        _streak(problem.ptr, problem.nbr, upd <= stop.update_tol_rad, c, done, c_new)
        c, c_new = c_new, c
        newly = ~done & (c >= stop.threshold)
        if done.any():
            newly |= ~done & _any_neighbour(problem, done)
        if newly.any():
            if first_done is None:
                # Until here the frozen run is the plain one: keep it for the oracle figures.
                first_done = k
                snap = (x.copy(), dvec.copy(), k, len(errs))
            stop_it[newly] = k
            done |= newly
    if stop is not None:
        x_stop = x.copy()
        reached = bool(done.all())
        k_stop = int(stop_it.max()) if reached else k
        if snap is not None:
            # The oracle curve: the plain iteration from the first "done" on.
            x, dvec, k, keep = snap
            x, dvec = x.copy(), dvec.copy()
            del errs[keep:]
            while errs[-1] > goal and k < max_iterations and np.isfinite(errs[-1]):
                err = _sweep(*args, x, dvec, alpha[k], beta[k], cheb, none_done, x_ref, xn, upd)
                x, xn = xn, x
                k += 1
                errs.append(float(err))
                if stalled(errs):
                    floor = True
                    break
    errors = np.asarray(errs)
    to_tol = {}
    for tol in report_tolerances:
        hit = np.flatnonzero(errors <= tol)
        to_tol[tol] = int(hit[0]) if hit.size else None
    if stop is not None:
        return IterationResult(
            x_stop,
            k_stop,
            reached,
            errors,
            to_tol,
            stop_it,
            first_done,
            float(np.max(np.abs(x_stop - x_ref))),
            floor,
        )
    reached = x_at is not None
    if not reached:
        x_at, k_at = x.copy(), k
    return IterationResult(x_at, int(k_at), reached, errors, to_tol, stalled=floor)


@dataclass(frozen=True)
class StepCRun:
    """Outcome of :func:`run_synchronised`: the cameras' values, the counts, and why not."""

    x: np.ndarray
    iterations_done: np.ndarray
    counts: StageCounts
    reason: str | None = None


def run_synchronised(
    problem: StepCProblem,
    x0: np.ndarray,
    iterations,
    clock: Clock,
    *,
    method: str,
    bounds: tuple[float, float] | None = None,
    send_last: bool = False,
) -> StepCRun:
    """Run the iterations round by round under the clock's faults (module notes).

    Parameters
    ----------
    iterations : int or (N,) int
        The iteration each camera stops at: one count (the oracle's) or, for the stop rule,
        :attr:`IterationResult.stop_iteration` of the fault-free run (the synchroniser makes
        the iterates, hence the counters and the stop iterations, those of that run).
    send_last : bool
        The stop rule: each camera also sends its last value (with the done flag), and every
        message carries two values (value, streak counter).

    Each round: every message still owed (entry ``j`` lacks the next iteration of its
    neighbour) is transmitted by an awake, running sender; delivered unless lost or its
    receiver is stopped; then every awake, running camera that holds all its neighbours'
    values of its current iteration computes the next.
    """
    _check_method(method)
    n = problem.n
    target = np.broadcast_to(np.asarray(iterations, dtype=np.int64), (n,)).copy()
    last_sent = target if send_last else target - 1
    nbr, row, ptr = problem.nbr, problem.row, problem.ptr
    n_entries = problem.num_entries
    xs = np.zeros((n, 2))
    xs[:, 0] = x0
    xs[problem.anchor, :] = 0.0
    it = np.zeros(n, dtype=np.int64)
    buf = np.zeros((n_entries, 2))
    dlv = np.full(n_entries, -1, dtype=np.int64)
    dvec = np.zeros(n)
    top = int(target.max()) if n else 0
    if method == "chebyshev":
        alpha, beta = chebyshev_coefficients(bounds, max(top, 1))
    sent = np.zeros(n, dtype=np.int64)
    n_delivered = 0
    r = 0
    reason = None
    f = clock.faults
    entries = np.arange(n_entries)
    last_sent_nbr = last_sent[nbr]
    while True:
        owed = dlv + 1 <= np.minimum(it[nbr], last_sent_nbr)
        if not owed.any() and not (it < target).any():
            break
        if r >= f.max_rounds:
            reason = f"step C gave up after {f.max_rounds} rounds"
            break
        r += 1
        g = clock.round + r
        down = clock.down_at(g)
        awake = np.ones(n, dtype=bool) if f.activation >= 1 else clock.rng.random(n) < f.activation
        if down >= 0:
            awake[down] = False
        pend = entries[owed]
        snd = nbr[pend]
        tx = awake[snd]
        ok = tx & clock.delivered(pend.size)
        if down >= 0:
            ok &= row[pend] != down
        if tx.any():
            sent += np.bincount(snd[tx], minlength=n)
        got = pend[ok]
        if got.size:
            kk = dlv[got] + 1
            buf[got, kk % 2] = xs[nbr[got], kk % 2]
            dlv[got] = kk
            n_delivered += got.size
        have = np.minimum.reduceat(dlv, ptr[:-1]) >= it
        comp = awake & have & (it < target)
        if comp.any():
            jx = problem.jacobi(buf[entries, it[row] % 2])
            v = np.flatnonzero(comp)
            k = it[v]
            xk = xs[v, k % 2]
            if method == "jacobi":
                xn = jx[v]
            else:
                dvec[v] = alpha[k] * dvec[v] + beta[k] * (jx[v] - xk)
                xn = xk + dvec[v]
            xs[v, (k + 1) % 2] = xn
            it[v] = k + 1
        if clock.down_forever(g) and not comp.any() and not got.size:
            stuck = f.stop_camera
            if it[stuck] < target[stuck] or owed[row == stuck].any():
                late = int(np.sum(it < target))
                reason = (
                    f"camera {clock.name(stuck)} stopped at round {f.stop_round} and never "
                    f"rejoined: {late} camera(s) stuck below their last iteration (lowest "
                    f"{int(it.min())} of {top})"
                )
                break
    clock.round += r
    x = xs[np.arange(n), it % 2]
    total = int(sent.sum())
    counts = stage_counts(
        r,
        sent,
        n_delivered,
        total - n_delivered,
        complete=reason is None,
        values_per_message=2 if send_last else 1,
    )
    return StepCRun(x, it, counts, reason)
