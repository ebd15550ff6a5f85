"""Step C distributed: the anchored weighted Laplacian system by neighbour-only relaxation.

Step C (eq. 16, weighted as in :mod:`pipeline.so2`) solves ``L_w theta = A^T W y`` with
``y = eta + 2 pi K_hat`` and ``theta_anchor = 0``. Camera v's row reads

    theta_v = (1 / d_v) sum_{e at v} w_e (theta_{other(e)} + sigma_{v,e} y_e),

``d_v = sum w_e``, ``sigma = +1`` when v is ``s(e)`` (``theta_s - theta_t ~ y_e``) and -1 when
v is ``t(e)``. Each camera knows ``y_e`` and ``w_e`` of its incident edges after the K stage,
and in every iteration it needs only its neighbours' current values (one message of one value
per neighbour and iteration: ``2 M`` messages per iteration).

Methods
-------
``"jacobi"``
    ``theta^{k+1} = J(theta^k)``, the map above for every camera but the anchor (Barooah &
    Hespanha's Jacobi relaxation, the paper's ref. [4]). It converges since the grounded
    Laplacian is an irreducibly diagonally dominant M-matrix; its rate is
    ``1 - lambda_min(D^-1 L_red)``, which is ``O(1 / (N log N))`` on a grid anchored at a
    corner: hopeless beyond a few thousand cameras.
``"chebyshev"``
    Chebyshev semi-iteration on the same Jacobi map (Saad, *Iterative Methods for Sparse
    Linear Systems*, 2nd ed., Alg. 12.1, on ``D^-1 L_red``): ``r^k = J(theta^k) - theta^k``,
    ``d^k = alpha_k d^{k-1} + beta_k r^k``, ``theta^{k+1} = theta^k + d^k`` with scalars that
    depend only on ``k`` and on bounds ``[lambda_min, lambda_max]`` of the spectrum of
    ``D^-1 L_red``; rate ``1 - 2 sqrt(lambda_min / lambda_max)``. Same messages per iteration.

Deviation: spectral bounds. Chebyshev needs the bounds; here they are computed once, centrally
(:func:`spectral_bounds`, ARPACK, with 0.1 % margins) and given to every camera, as a
designer would configure them; a distributed estimate (power iterations) would cost extra
rounds that are not counted.

Stopping. The iteration count is chosen by the simulator, which knows the centralised
solution: the first ``k`` with ``max_v |theta_v^k - theta_v^*| <= tol`` (an oracle; a deployed
network would run a number of iterations fixed in advance from the bounds).

Faults: the local synchroniser. A camera computes iteration ``k + 1`` only when it holds every
neighbour's iteration-``k`` value; lost messages are re-sent, stopped or sleeping cameras
delay their neighbours. The iterates are then exactly those of the fault-free run (same
floating-point operations in the same order, tested), only later: loss costs rounds and
messages, never accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from pipeline.distributed.simulator import Clock, StageCounts, stage_counts
from pipeline.errors import ConfigError
from pipeline.geometry.angles import TWO_PI
from pipeline.graph.arrays import adjacency, laplacian
from pipeline.graph.measurement_graph import MeasurementGraph

__all__ = [
    "STEP_C_METHODS",
    "StepCProblem",
    "StepCRun",
    "chebyshev_coefficients",
    "iterate",
    "run_synchronised",
    "spectral_bounds",
]

STEP_C_METHODS = ("jacobi", "chebyshev")


@dataclass(frozen=True)
class StepCProblem:
    """Per-camera data of step C, laid out over the adjacency entries (CSR by camera).

    Entry ``j`` of camera ``row[j]`` is the message from neighbour ``nbr[j]`` over edge
    ``eid[j]``; ``w[j] = w_e`` and ``c[j] = sigma w_e y_e``.
    """

    n: int
    anchor: int
    ptr: np.ndarray
    row: np.ndarray
    nbr: np.ndarray
    w: np.ndarray
    c: np.ndarray
    d: np.ndarray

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
        return cls(n, int(graph.anchor), adj.ptr, row, adj.nbr, w, c, d)

    @property
    def num_entries(self) -> int:
        return int(self.nbr.shape[0])

    def jacobi(self, x_nbr: np.ndarray) -> np.ndarray:
        """``J`` from the neighbour values of every entry; 0 at the anchor."""
        out = np.add.reduceat(self.w * x_nbr + self.c, self.ptr[:-1]) / self.d
        out[self.anchor] = 0.0
        return out


def spectral_bounds(problem: StepCProblem, graph: MeasurementGraph) -> tuple[float, float]:
    """``[lambda_min, lambda_max]`` of ``D^-1 L_red`` (anchor row and column removed), with
    0.1 % margins outwards (lambda_max capped at 2, Gershgorin's bound)."""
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
        The iterate at ``iterations``.
    iterations : int
        First iteration with error <= the requested tolerance (or the cap).
    reached : bool
    errors : (K + 1,) float64
        ``max_v |x_v^k - x_v^*|`` for ``k = 0 .. K`` (rad): the convergence curve.
    to_tolerance : dict
        ``{tol: first k with error <= tol, or None}`` for each tolerance asked.
    """

    x: np.ndarray
    iterations: int
    reached: bool
    errors: np.ndarray
    to_tolerance: dict


def _check_method(method: str) -> None:
    if method not in STEP_C_METHODS:
        raise ConfigError(
            f"step C method {method!r} is not one of {', '.join(map(repr, STEP_C_METHODS))}"
        )


def iterate(
    problem: StepCProblem,
    x0: np.ndarray,
    x_ref: np.ndarray,
    *,
    method: str,
    tolerance_rad: float,
    report_tolerances: tuple[float, ...] = (1e-6, 1e-9),
    max_iterations: int = 200_000,
    bounds: tuple[float, float] | None = None,
) -> IterationResult:
    """Fault-free synchronous iterations until every tolerance asked is met (or the cap).

    Parameters
    ----------
    problem : StepCProblem
    x0 : (N,) float64
        Start (the first estimate ``theta_FE``: the spread of ``eta + 2 pi K`` along the
        tree, since ``K = 0`` on tree edges); ``x0[anchor]`` must be 0.
    x_ref : (N,) float64
        The centralised solution (unwrapped), for the oracle stop and the curve.
    method : {"jacobi", "chebyshev"}
    tolerance_rad : float
        The result is the first iterate within this of ``x_ref`` (max norm, rad).
    report_tolerances : tuple of float
        Iteration counts to report (rad); the run goes on until the smallest is met.
    max_iterations : int
    bounds : (float, float), optional
        Spectral bounds for Chebyshev (:func:`spectral_bounds`).
    """
    _check_method(method)
    goal = min((tolerance_rad, *report_tolerances))
    x = np.array(x0, dtype=np.float64)
    x[problem.anchor] = 0.0
    errs = [float(np.max(np.abs(x - x_ref)))]
    if method == "chebyshev":
        alpha, beta = chebyshev_coefficients(bounds, max_iterations)
        dvec = np.zeros_like(x)
    x_at = x.copy() if errs[0] <= tolerance_rad else None
    k_at = 0 if x_at is not None else None
    k = 0
    while errs[-1] > goal and k < max_iterations:
        jx = problem.jacobi(x[problem.nbr])
        if method == "jacobi":
            x = jx
        else:
            dvec = alpha[k] * dvec + beta[k] * (jx - x)
            x = x + dvec
        k += 1
        errs.append(float(np.max(np.abs(x - x_ref))))
        if x_at is None and errs[-1] <= tolerance_rad:
            x_at, k_at = x.copy(), k
        if not np.isfinite(errs[-1]):
            break
    errors = np.asarray(errs)
    to_tol = {}
    for tol in report_tolerances:
        hit = np.flatnonzero(errors <= tol)
        to_tol[tol] = int(hit[0]) if hit.size else None
    reached = x_at is not None
    if not reached:
        x_at, k_at = x, k
    return IterationResult(x_at, int(k_at), reached, errors, to_tol)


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
    iterations: int,
    clock: Clock,
    *,
    method: str,
    bounds: tuple[float, float] | None = None,
) -> StepCRun:
    """Run ``iterations`` iterations round by round under the clock's faults (module notes).

    Each round: every message still owed (entry ``j`` lacks the next iteration of its
    neighbour) is transmitted by an awake, running sender; delivered unless lost or its
    receiver is stopped; then every awake, running camera that holds all its neighbours'
    values of its current iteration computes the next.
    """
    _check_method(method)
    n = problem.n
    target = int(iterations)
    nbr, row, ptr = problem.nbr, problem.row, problem.ptr
    n_entries = problem.num_entries
    xs = np.zeros((n, 2))
    xs[:, 0] = x0
    xs[problem.anchor, :] = 0.0
    it = np.zeros(n, dtype=np.int64)
    buf = np.zeros((n_entries, 2))
    dlv = np.full(n_entries, -1, dtype=np.int64)
    dvec = np.zeros(n)
    if method == "chebyshev":
        alpha, beta = chebyshev_coefficients(bounds, max(target, 1))
    sent = np.zeros(n, dtype=np.int64)
    n_delivered = 0
    r = 0
    reason = None
    f = clock.faults
    entries = np.arange(n_entries)
    while target > 0 and it.min() < target:
        if r >= f.max_rounds:
            reason = f"step C gave up after {f.max_rounds} rounds"
            break
        r += 1
        g = clock.round + r
        down = clock.down_at(g)
        awake = np.ones(n, dtype=bool) if f.activation >= 1 else clock.rng.random(n) < f.activation
        if down >= 0:
            awake[down] = False
        owed = dlv + 1 <= np.minimum(it[nbr], target - 1)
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
            if it[stuck] < target:
                late = int(np.sum(it < target))
                reason = (
                    f"camera {clock.name(stuck)} stopped at round {f.stop_round} and never "
                    f"rejoined: {late} camera(s) stuck below iteration {target} (lowest "
                    f"{int(it.min())})"
                )
                break
    clock.round += r
    x = xs[np.arange(n), it % 2]
    total = int(sent.sum())
    counts = stage_counts(r, sent, n_delivered, total - n_delivered, complete=reason is None)
    return StepCRun(x, it, counts, reason)
