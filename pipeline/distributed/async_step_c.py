"""Step C by asynchronous randomised relaxation (``--step-c gauss-seidel``): no synchroniser.

The synchronous methods of :mod:`.step_c` make every camera wait for all its neighbours'
values of the same iteration, so faults only delay them. Here, as in Barooah & Hespanha's
asynchronous Jacobi (the paper's ref. [4]; "Estimation on graphs from relative
measurements", IEEE Control Systems 27(4), 2007), nobody waits:

- every camera keeps the latest value (and streak counter, :class:`.step_c.StopRule`) it
  received from each neighbour. Before anything arrives it uses what its own first estimate
  and the edge imply, ``theta_v - sigma_{v,e} y_e`` (exact on tree edges, where ``K = 0``), so
  there is no start-up round;
- in each round every running camera is awake with probability ``activation`` (the faults'
  random activation) and then updates with probability ``update_probability``: it sets
  ``theta_v = sum_e (w_e / d_v) theta_u^latest + b_v`` (its row of eq. 16) from the values it
  holds, possibly stale, and sends the new value to every neighbour (``deg_v`` messages, one
  value and its counter each). A lost message is not re-sent (the next update supersedes it);
  the receiver keeps the older value;
- updates of non-adjacent cameras in one round commute, so a round is a Gauss-Seidel sweep
  over an independent set plus Jacobi steps between adjacent updaters: randomised
  Gauss-Seidel as ``update_probability -> 0``, Jacobi at 1 without faults.

It converges to the centralised solution: the Jacobi matrix ``D^-1 A`` of the grounded
Laplacian is nonnegative with spectral radius < 1, and asynchronous iterations of such a map
converge for any schedule in which every camera updates, and every message gets through,
infinitely often (Chazan & Miranker, *Linear Algebra Appl.* 2 (1969); Bertsekas & Tsitsiklis,
*Parallel and Distributed Computation*, 1989, Sec. 6.2). Loss and random activation change
the iterates (not only their timing, unlike :func:`.step_c.run_synchronised`), never the
limit; tested to 1e-9 rad.

Stopping: the oracle (first round with ``max_v |theta_v - theta_v^*| <= tol``), or the stop
rule of :mod:`.step_c`, with "iteration" read as "own update" (a camera's counter changes only
when it updates, from the counters it last received). A camera that declares done, or hears
"done" from a neighbour, stops updating and sends "done" with its final value to each
neighbour that has not told it "done" (re-sent until delivered: these are the only re-sent
messages). The stage ends when every camera is done and every "done" is delivered.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from pipeline.distributed.simulator import Clock, StageCounts, stage_counts
from pipeline.distributed.step_c import StepCProblem, StopRule
from pipeline.errors import ConfigError

__all__ = ["AsyncRun", "run_async"]


@dataclass(frozen=True)
class AsyncRun:
    """Outcome of :func:`run_async`.

    Attributes
    ----------
    x : (N,) float64
        The cameras' values at the end (rad, unwrapped).
    counts : StageCounts
    errors : (R + 1,) float64
        ``max_v |x_v - x_v^*|`` after each round (rad); entry 0 is the start.
    messages : (R + 1,) int64
        Transmissions up to each round (cumulative; entry 0 is 0).
    to_tolerance : dict
        ``{tol: first round with error <= tol, or None}``.
    updates : int
        Camera updates made (count).
    reached : bool
        Oracle: the tolerance was met. Stop rule: every camera stopped.
    reason : str or None
        Why the stage did not finish.
    first_done : int or None
        Stop rule: the first round in which a camera declared done.
    """

    x: np.ndarray
    counts: StageCounts
    errors: np.ndarray
    messages: np.ndarray
    to_tolerance: dict
    updates: int
    reached: bool
    reason: str | None = None
    first_done: int | None = None


@numba.njit(cache=True)
def _round(
    ptr,
    nbr,
    rev,
    coef,
    b,
    x,
    xn,
    buf,
    cbuf,
    c,
    cn,
    upd,
    can_send,
    lost,
    tol,
    threshold,
    use_rule,
    done,
    told,
    heard,
    newly_heard,
    sent,
    x_ref,
):
    """One round; returns (max error, deliveries, cameras that declared done this round).

    ``buf[j]``/``cbuf[j]``: latest value/counter camera ``j``'s row holds from ``nbr[j]``;
    entry ``rev[j]`` is the same edge seen from the other end. ``told[j]``: "done" went from
    camera i (row of j) to ``nbr[j]``; ``heard[j]``: camera i heard "done" from ``nbr[j]``.
    ``lost[t]``: a transmission into entry ``t`` is lost this round (loss draw or receiver
    down).
    """
    n = ptr.shape[0] - 1
    declared = 0
    delivered = 0
    for i in range(n):
        if not upd[i]:
            continue
        acc = 0.0
        lo = c[i]
        for j in range(ptr[i], ptr[i + 1]):
            acc += coef[j] * buf[j]
            if cbuf[j] < lo:
                lo = cbuf[j]
        v = acc + b[i]
        xn[i] = v
        cn[i] = lo + 1 if abs(v - x[i]) <= tol else 0
    for i in range(n):
        if upd[i]:
            x[i] = xn[i]
            c[i] = cn[i]
            if use_rule and c[i] >= threshold and not done[i]:
                done[i] = True
                declared += 1
    for i in range(n):
        if upd[i]:
            # The update goes to every neighbour, with the done flag if just declared.
            for j in range(ptr[i], ptr[i + 1]):
                t = rev[j]
                sent[i] += 1
                if not lost[t]:
                    delivered += 1
                    buf[t] = x[i]
                    cbuf[t] = c[i]
                    if done[i]:
                        told[j] = True
                        heard[t] = True
                        newly_heard[nbr[j]] = True
        elif done[i] and can_send[i]:
            for j in range(ptr[i], ptr[i + 1]):
                if told[j] or heard[j]:
                    continue
                t = rev[j]
                sent[i] += 1
                if not lost[t]:
                    delivered += 1
                    buf[t] = x[i]
                    cbuf[t] = c[i]
                    told[j] = True
                    heard[t] = True
                    newly_heard[nbr[j]] = True
    err = 0.0
    for i in range(n):
        e = abs(x[i] - x_ref[i])
        if e > err:
            err = e
    return err, delivered, declared


def _reverse_entries(problem: StepCProblem, eid: np.ndarray) -> np.ndarray:
    """``rev[j]``: the adjacency entry of the same edge at the other end."""
    order = np.argsort(eid, kind="stable")
    rev = np.empty_like(order)
    rev[order[0::2]] = order[1::2]
    rev[order[1::2]] = order[0::2]
    return rev


def run_async(
    problem: StepCProblem,
    eid: np.ndarray,
    x0: np.ndarray,
    x_ref: np.ndarray,
    clock: Clock,
    *,
    update_probability: float = 0.5,
    stop: StopRule | None = None,
    tolerance_rad: float = 1e-9,
    report_tolerances: tuple[float, ...] = (1e-6, 1e-9),
    max_rounds: int | None = None,
) -> AsyncRun:
    """Asynchronous randomised step C under the clock's faults (module notes).

    Parameters
    ----------
    problem : StepCProblem
    eid : (2M,) int64
        Edge of each adjacency entry (``pipeline.graph.arrays.adjacency(graph).eid``).
    x0 : (N,) float64
        The first estimate (anchor 0).
    x_ref : (N,) float64
        The centralised solution: the oracle stop and the error curve.
    clock : Clock
        Faults (loss, activation, a stopped camera) and the random stream; advanced.
    update_probability : float
        Probability that an awake camera updates in a round, in ``(0, 1]``.
    stop : StopRule, optional
        The distributed rule; None: the oracle, stop at ``max error <= tolerance_rad`` (and
        the smallest report tolerance).
    max_rounds : int, optional
        Cap (default the clock's ``max_rounds``).
    """
    if not 0.0 < update_probability <= 1.0:
        raise ConfigError(f"update probability {update_probability}: give a probability in (0, 1]")
    f = clock.faults
    cap = f.max_rounds if max_rounds is None else int(max_rounds)
    n = problem.n
    ptr, nbr = problem.ptr, problem.nbr
    rev = _reverse_entries(problem, np.asarray(eid, dtype=np.int64))
    x = np.array(x0, dtype=np.float64)
    x[problem.anchor] = 0.0
    x_ref = np.ascontiguousarray(x_ref, dtype=np.float64)
    # What a camera infers of each neighbour before hearing from it: theta_v - sigma y_e.
    sigma_y = problem.c / problem.w
    buf = x[problem.row] - sigma_y
    cbuf = np.zeros(problem.num_entries, dtype=np.int64)
    c = np.zeros(n, dtype=np.int64)
    cn = np.zeros(n, dtype=np.int64)
    xn = np.zeros(n)
    done = np.zeros(n, dtype=bool)
    told = np.zeros(problem.num_entries, dtype=bool)
    heard = np.zeros(problem.num_entries, dtype=bool)
    newly_heard = np.zeros(n, dtype=bool)
    sent = np.zeros(n, dtype=np.int64)
    use_rule = stop is not None
    tol = stop.update_tol_rad if use_rule else 0.0
    threshold = stop.threshold if use_rule else 0
    goal = min((tolerance_rad, *report_tolerances))
    errs = [float(np.max(np.abs(x - x_ref)))]
    msgs = [0]
    n_delivered = 0
    updates = 0
    first_done = None
    reason = None
    no_loss = np.zeros(problem.num_entries, dtype=bool)
    row = problem.row
    patience = int(4 * max(threshold, 50) / (update_probability * f.activation)) + 100
    r = 0
    finished = (errs[0] <= goal) if not use_rule else False
    while not finished:
        if r >= cap:
            reason = f"step C gave up after {cap} rounds"
            break
        r += 1
        g = clock.round + r
        down = clock.down_at(g)
        awake = np.ones(n, dtype=bool) if f.activation >= 1 else clock.rng.random(n) < f.activation
        if down >= 0:
            awake[down] = False
        coin = (
            np.ones(n, dtype=bool)
            if update_probability >= 1
            else clock.rng.random(n) < update_probability
        )
        upd = awake & coin & ~done
        lost = ~clock.delivered(problem.num_entries) if f.loss > 0 else no_loss.copy()
        if down >= 0:
            lost |= row == down
        newly_heard[:] = False
        err, dl, declared = _round(
            ptr,
            nbr,
            rev,
            problem.coef,
            problem.b,
            x,
            xn,
            buf,
            cbuf,
            c,
            cn,
            upd,
            awake,
            lost,
            tol,
            threshold,
            use_rule,
            done,
            told,
            heard,
            newly_heard,
            sent,
            x_ref,
        )
        updates += int(upd.sum())
        n_delivered += int(dl)
        if declared and first_done is None:
            first_done = r
        if use_rule:
            done |= newly_heard
        errs.append(float(err))
        msgs.append(int(sent.sum()))
        if not use_rule:
            finished = err <= goal
        else:
            finished = bool(done.all()) and bool((told | heard).all())
        if not finished and clock.down_forever(g) and g - f.stop_round > patience:
            if not use_rule or not done[f.stop_camera]:
                reason = (
                    f"camera {clock.name(f.stop_camera)} stopped at round {f.stop_round} and "
                    f"never rejoined: step C cannot finish without it"
                )
                break
    clock.round += r
    errors = np.asarray(errs)
    to_tol = {}
    for tl in report_tolerances:
        hit = np.flatnonzero(errors <= tl)
        to_tol[tl] = int(hit[0]) if hit.size else None
    total = int(sent.sum())
    counts = stage_counts(
        r, sent, n_delivered, total - n_delivered, complete=reason is None, values_per_message=2
    )
    reached = reason is None and (use_rule or errors[-1] <= tolerance_rad)
    return AsyncRun(
        x=x,
        counts=counts,
        errors=errors,
        messages=np.asarray(msgs, dtype=np.int64),
        to_tolerance=to_tol,
        updates=updates,
        reached=bool(reached),
        reason=reason,
        first_done=first_done,
    )
