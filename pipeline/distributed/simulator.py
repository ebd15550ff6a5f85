"""Synchronous-round message-passing simulator: rounds, message accounting, loss and faults.

The distributed algorithms of the paper's Sec. 6 run on it (:mod:`.tree_algorithm`,
:mod:`.minimal_cycles`, :mod:`.step_c`). Everything is arrays: one entry per agent and one per
message, one numpy pass per round over the messages in flight; no Python object per agent, so
that 10^5 cameras fit.

Model
-----
- Agents are integers ``0 .. n_agents - 1``; agents ``0 .. N - 1`` are the cameras (the other
  agents, edges or cycles, are numbered after them by each algorithm).
- A stage is a fixed set of messages ``(src[m], dst[m])``, each carrying one value. An agent
  either starts the stage knowing what it sends (``ready0``) or becomes ready at the end of
  the round in which the last message it waits for (``need[a]`` of them) is delivered; it then
  computes its value (the stage's ``on_ready`` callback, which reads only the payloads of the
  agent's delivered messages and writes the payloads of its outgoing ones) and sends from the
  next round on. A message sent in round ``r`` and not lost is read at the end of round ``r``.
- Loss: every transmission is lost with probability ``loss``; the sender notices (no
  acknowledgement: acknowledgements are not counted) and re-sends in a later round, until it
  is delivered. ``messages`` counts transmissions (re-sends included).
- Activation: in each round an agent is awake with probability ``activation``; only awake
  agents send (random activation order: who goes first is random).
- A stopped camera (``stop_camera`` from global round ``stop_round`` until ``rejoin_round``,
  never if None) neither sends nor receives; transmissions to it are lost. It keeps its state
  (crash-recovery with stable storage).
- Stages run one after another (a synchroniser between stages); the global round counter
  carries the fault window across stages. A stage that cannot finish (a camera that never
  rejoins) stops as soon as every message still in flight involves it, or after
  ``max_rounds``, and says what was never delivered.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import ConfigError

__all__ = [
    "Clock",
    "Faults",
    "StageCounts",
    "StageRun",
    "csr_index",
    "expand_ranges",
    "run_dataflow",
    "stage_counts",
]


@dataclass(frozen=True)
class Faults:
    """Message loss, activation and a stopped camera (seeded).

    Attributes
    ----------
    loss : float
        Probability that one transmission is lost, in ``[0, 1)``.
    activation : float
        Probability that an agent is awake in a round, in ``(0, 1]``.
    stop_camera : int or None
        Index of a camera that stops.
    stop_round : int
        First global round (1-based) in which it is down.
    rejoin_round : int or None
        First global round in which it is up again; None: it never rejoins.
    seed : int
        Seed of every random draw of the simulation.
    max_rounds : int
        Rounds after which a stage gives up (count).
    """

    loss: float = 0.0
    activation: float = 1.0
    stop_camera: int | None = None
    stop_round: int = 1
    rejoin_round: int | None = None
    seed: int = 0
    max_rounds: int = 1_000_000

    def __post_init__(self):
        if not 0.0 <= self.loss < 1.0:
            raise ConfigError(f"loss {self.loss}: give a probability in [0, 1)")
        if not 0.0 < self.activation <= 1.0:
            raise ConfigError(f"activation {self.activation}: give a probability in (0, 1]")
        if self.stop_round < 1:
            raise ConfigError(f"stop round {self.stop_round}: rounds start at 1")
        if self.rejoin_round is not None and self.rejoin_round <= self.stop_round:
            raise ConfigError(
                f"rejoin round {self.rejoin_round} must come after the stop round {self.stop_round}"
            )
        if self.max_rounds < 1:
            raise ConfigError(f"max rounds {self.max_rounds}: give 1 or more")

    @property
    def any(self) -> bool:
        """True when anything can delay a message (else counts follow from the topology)."""
        return self.loss > 0 or self.activation < 1 or self.stop_camera is not None


class Clock:
    """The global round counter, the random stream and the fault model shared by the stages."""

    def __init__(self, faults: Faults, camera_ids: tuple[str, ...] | None = None):
        self.faults = faults
        self.camera_ids = camera_ids
        self.rng = np.random.default_rng(faults.seed)
        self.round = 0  # global rounds completed

    def down_at(self, g: int) -> int:
        """The stopped camera's index in global round ``g``, or -1 if every camera is up."""
        f = self.faults
        if f.stop_camera is None or g < f.stop_round:
            return -1
        if f.rejoin_round is not None and g >= f.rejoin_round:
            return -1
        return int(f.stop_camera)

    def name(self, v: int) -> str:
        """Camera ``v`` as the user knows it (its id when given)."""
        return repr(self.camera_ids[v]) if self.camera_ids is not None else str(v)

    def down_forever(self, g: int) -> bool:
        f = self.faults
        return f.stop_camera is not None and f.rejoin_round is None and g >= f.stop_round

    def awake(self, agents: np.ndarray) -> np.ndarray:
        """Activation draw of this round for the given agents (one draw per distinct agent)."""
        if self.faults.activation >= 1.0:
            return np.ones(agents.shape[0], dtype=bool)
        uniq, inv = np.unique(agents, return_inverse=True)
        return (self.rng.random(uniq.shape[0]) < self.faults.activation)[inv]

    def delivered(self, n: int) -> np.ndarray:
        """Loss draw for ``n`` transmissions."""
        if self.faults.loss <= 0.0:
            return np.ones(n, dtype=bool)
        return self.rng.random(n) >= self.faults.loss


@dataclass(frozen=True)
class StageCounts:
    """Communication of one stage.

    Attributes
    ----------
    rounds : int
        Rounds from the stage's start to its last delivery (count).
    messages : int
        Transmissions, re-sends included (count).
    values : int
        Numbers carried by those transmissions (one each, two in step C with the stop rule).
    delivered : int
        Messages delivered (each once).
    lost : int
        Transmissions lost (``messages - delivered`` when the stage completes).
    max_per_agent, mean_per_agent : float
        Transmissions per agent, over the agents that sent at least one (``active_agents``).
    active_agents : int
    complete : bool
        Every message of the stage was delivered.
    """

    rounds: int
    messages: int
    values: int
    delivered: int
    lost: int
    max_per_agent: float
    mean_per_agent: float
    active_agents: int
    complete: bool = True

    def to_json(self) -> dict:
        return {
            "rounds": int(self.rounds),
            "messages": int(self.messages),
            "values": int(self.values),
            "delivered": int(self.delivered),
            "lost": int(self.lost),
            "max_messages_per_agent": float(self.max_per_agent),
            "mean_messages_per_agent": float(self.mean_per_agent),
            "active_agents": int(self.active_agents),
            "complete": bool(self.complete),
        }


def stage_counts(
    rounds: int,
    sent_per_agent: np.ndarray,
    delivered: int,
    lost: int,
    complete: bool = True,
    values_per_message: int = 1,
) -> StageCounts:
    """:class:`StageCounts` from per-agent transmission counts."""
    sent = np.asarray(sent_per_agent, dtype=np.int64)
    active = sent[sent > 0]
    total = int(sent.sum())
    return StageCounts(
        rounds=int(rounds),
        messages=total,
        values=total * int(values_per_message),
        delivered=int(delivered),
        lost=int(lost),
        max_per_agent=float(active.max()) if active.size else 0.0,
        mean_per_agent=float(active.mean()) if active.size else 0.0,
        active_agents=int(active.size),
        complete=bool(complete),
    )


@dataclass(frozen=True)
class StageRun:
    """Outcome of :func:`run_dataflow`.

    Attributes
    ----------
    counts : StageCounts
    delivered_round : (K,) int64
        Stage round in which each message was delivered, -1 if never.
    ready_round : (n_agents,) int64
        Stage round at whose end each agent became ready (0: at the start), -1 if never.
    reason : str or None
        Why the stage did not complete.
    extra : dict
        ``sent_per_agent``: (n_agents,) int64 transmissions of each agent.
    """

    counts: StageCounts
    delivered_round: np.ndarray
    ready_round: np.ndarray
    reason: str | None = None
    extra: dict = field(default_factory=dict)


def csr_index(keys: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Message ids grouped by ``keys`` (stable): ``ids[ptr[a]:ptr[a+1]]`` have key ``a``."""
    order = np.argsort(keys, kind="stable")
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(keys, minlength=n), out=ptr[1:])
    return ptr, order


def expand_ranges(ptr: np.ndarray, ids: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """The concatenation of ``ids[ptr[a]:ptr[a+1]]`` over ``agents``."""
    lo = ptr[agents]
    ln = ptr[agents + 1] - lo
    total = int(ln.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.repeat(lo - np.concatenate([[0], np.cumsum(ln)[:-1]]), ln)
    return ids[np.arange(total) + starts]


def run_dataflow(
    clock: Clock,
    n_agents: int,
    src: np.ndarray,
    dst: np.ndarray,
    ready0: np.ndarray,
    on_ready: Callable[[np.ndarray], None],
    *,
    describe: Callable[[np.ndarray], str] | None = None,
) -> StageRun:
    """Run one stage of one-shot messages to completion (model in the module notes).

    Parameters
    ----------
    clock : Clock
        Advanced by the stage's rounds.
    n_agents : int
    src, dst : (K,) int
        Sender and receiver agent of each message.
    ready0 : (n_agents,) bool
        Agents that know what they send at the start. Every other agent that sends waits for
        all of its incoming messages; messages to a ``ready0`` agent are terminal.
    on_ready : callable(agents)
        Called with the agents that became ready (the ``ready0`` ones first, at round 0),
        before their messages go out.
    describe : callable(undelivered message ids) -> str, optional
        Names what was never delivered, for the reason of an incomplete stage.

    Returns
    -------
    StageRun
    """
    src = np.asarray(src, dtype=np.int64)
    dst = np.asarray(dst, dtype=np.int64)
    k_msgs = src.shape[0]
    out_ptr, out_ids = csr_index(src, n_agents)
    ready0 = np.asarray(ready0, dtype=bool)
    need = np.bincount(dst, minlength=n_agents).astype(np.int64)
    need[ready0] = 0  # deliveries to them are terminal
    remaining = need.copy()
    waiting = ~ready0
    ready_round = np.full(n_agents, -1, dtype=np.int64)
    delivered_round = np.full(k_msgs, -1, dtype=np.int64)
    sent = np.zeros(n_agents, dtype=np.int64)

    first = np.flatnonzero(ready0)
    ready_round[first] = 0
    on_ready(first)
    pending = expand_ranges(out_ptr, out_ids, first)
    r = 0
    last = 0
    n_delivered = 0
    reason = None
    max_rounds = clock.faults.max_rounds
    while pending.size:
        if r >= max_rounds:
            reason = f"gave up after {max_rounds} rounds"
            break
        r += 1
        g = clock.round + r
        down = clock.down_at(g)
        s = src[pending]
        d = dst[pending]
        tx = clock.awake(s)
        if down >= 0:
            tx &= s != down
        ok = tx & clock.delivered(pending.shape[0])
        if down >= 0:
            ok &= d != down
        if tx.any():
            sent += np.bincount(s[tx], minlength=n_agents)
        got = pending[ok]
        if got.size:
            last = r
            n_delivered += got.size
            delivered_round[got] = r
            recv, cnt = np.unique(dst[got], return_counts=True)
            wait = waiting[recv]
            recv, cnt = recv[wait], cnt[wait]
            remaining[recv] -= cnt
            newly = recv[remaining[recv] == 0]
            pending = pending[~ok]
            if newly.size:
                waiting[newly] = False
                ready_round[newly] = r
                on_ready(newly)
                pending = np.concatenate([pending, expand_ranges(out_ptr, out_ids, newly)])
        if pending.size and clock.down_forever(g):
            stuck = clock.faults.stop_camera
            if np.all((src[pending] == stuck) | (dst[pending] == stuck)):
                reason = (
                    f"camera {clock.name(stuck)} stopped at round {clock.faults.stop_round} and never "
                    f"rejoined"
                )
                break
    clock.round += last if reason is None else r
    never = np.flatnonzero(delivered_round < 0)
    if never.size:
        lost_words = f"{never.size} of {k_msgs} messages never delivered"
        more = describe(never) if describe is not None else ""
        reason = f"{reason or 'agents waiting for messages never sent'}: {lost_words}" + (
            f" ({more})" if more else ""
        )
    total_sent = int(sent.sum())
    counts = stage_counts(
        last if reason is None else r,
        sent,
        n_delivered,
        total_sent - n_delivered,
        complete=reason is None,
    )
    return StageRun(counts, delivered_round, ready_round, reason, {"sent_per_agent": sent})
