"""The proxy's lockstep scheduler: one clock per participant, conservative synchronisation, no global barrier.

Participant i may do tick k + 1 once it and each of its in-neighbours still in the tick set have sent their
tick-k estimates: everything due to i by tick k + 1 was sent at tick k or before (delays only postpone). So what i
receives, hence the run's log, does not depend on the order in which the others answer. A participant runs at
most ``window_ticks`` ahead of the slowest one (that bounds the leader, which has no in-neighbour, and the
queues). Tick 0 waits for every participant's join and every awaited liveliness token; a participant that leaves
(its token goes, or it stops answering) is no longer waited for; a (re)starting one joins again at the slowest
participant's tick. While none but sources (participants without in-neighbours: the virtual leader) is in the
tick set and some other has not ended, the sources wait: alone, the leader would run to the end of the run in a
fraction of a second, and a restarted follower would rejoin a finished run.

``LockstepClock`` is pure: no bus, no threads, no clock reads. Its methods return the clocks to send
(``ClockTick``), in order, with the deliveries due in each; the proxy sends them and decides the fates.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Final

from agents.scenario import Scenario

LOCKSTEP_WINDOW_MPC_PERIODS: Final = 2
"""How far (in MPC periods) a participant may run ahead of the slowest one. Wider lets the ticks that solve the
MPC overlap with others' cheap ticks; it also bounds the proxy's queues."""


@dataclass(frozen=True)
class ClockTick:
    """A clock to send: participant ``node`` may do ``tick`` (``end``: the run is over for it).

    ``deliveries`` are (edge name, payload) pairs due to it by ``tick``, in the order they fell due.
    """

    node: int
    tick: int
    deliveries: tuple[tuple[str, Any], ...] = ()
    end: bool = False


@dataclass(frozen=True)
class SlowestMoved:
    """The slowest participant's tick moved from ``before`` to ``after`` (between the clocks around it)."""

    before: int
    after: int


Output = ClockTick | SlowestMoved


class LockstepClock:
    """Which participant may tick, who is left out or rejoins, and what is due to whom at which tick.

    Args:
        participants: the node ids (0: the leader).
        links: (source, target) of every edge: a target waits for its sources' estimates.
        total_ticks: the run's last tick; a participant that has done it gets its end clock.
        window_ticks: how far a participant may run ahead of the slowest one (>= 1).
        awaited: liveliness tokens (besides the participants' joins) that must be up before tick 0.
    """

    def __init__(self, participants: Iterable[int], links: Iterable[tuple[int, int]], *, total_ticks: int,
                 window_ticks: int, awaited: Iterable[str] = ()) -> None:
        if window_ticks < 1:
            raise ValueError(f"window_ticks must be >= 1, got {window_ticks}")
        self.participants = frozenset(participants)
        self.total_ticks = total_ticks
        self.window_ticks = window_ticks
        self.awaited = set(awaited)
        self.in_nodes: dict[int, list[int]] = {}
        self.out_nodes: dict[int, list[int]] = {}
        for source, target in links:
            self.out_nodes.setdefault(source, []).append(target)
            self.in_nodes.setdefault(target, []).append(source)
        self.sources = frozenset(n for n in self.participants if not self.in_nodes.get(n))
        """Participants without in-neighbours (the leader): they wait while nobody else is in the tick set."""
        self.tick = -1
        """The slowest participant's tick (-1 until tick 0 starts; ``total_ticks`` once finished)."""
        self.joined: set[int] = set()
        self.active: set[int] = set()
        """The tick set: participants that are waited for."""
        self.ended: set[int] = set()
        """Participants that were sent the end of the run."""
        self.node_tick: dict[int, int] = {}
        """Per participant, the tick of its last clock."""
        self.done_tick: dict[int, int] = {}
        """Per participant, the tick of its last estimate."""
        self.finished = False
        """Every participant has done the last tick or left: the end clocks are out."""
        self._queues: dict[int, list[tuple[int, int, str, Any]]] = {}  # per target: (due tick, order, edge, payload)
        self._order = itertools.count()

    @classmethod
    def for_scenario(cls, scenario: Scenario, total_ticks: int, awaited: Iterable[str] = ()) -> LockstepClock:
        """The clock of a scenario's nodes and edges, with the window of ``LOCKSTEP_WINDOW_MPC_PERIODS``."""
        return cls(range(scenario.num_followers + 1), [(e.source, e.target) for e in scenario.edges],
                   total_ticks=total_ticks, awaited=awaited,
                   window_ticks=max(1, LOCKSTEP_WINDOW_MPC_PERIODS * scenario.timing.ticks_per_mpc))

    @property
    def started(self) -> bool:
        """Whether tick 0 has been given."""
        return self.tick >= 0

    def missing(self) -> list[int]:
        """Participants that have not joined yet (sorted)."""
        return sorted(self.participants - self.joined)

    def awaiting(self) -> set[int]:
        """Participants in the tick set that owe the estimate of the tick they were given."""
        return {n for n in self.active - self.ended if self.done_tick[n] < self.node_tick[n]}

    # ------------------------------------------------------------------------------------- membership
    def join(self, node: int) -> list[Output]:
        """A participant says it is there: before tick 0 it is counted; after, it rejoins.

        A rejoining participant gets its next clock at its own tick if it is still in the tick set (its previous
        process died before its liveliness did), else at the slowest participant's tick with nothing queued for
        it; one that was sent the end gets the end again.
        """
        if not self.started:
            self.joined.add(node)
            return self._maybe_start()
        if self.finished or node in self.ended:
            return [self._clock(node, self.total_ticks, end=True)]
        if node not in self.active:
            self.active.add(node)
            self.node_tick[node] = self.tick
            self.done_tick[node] = self.tick - 1
        # The sources may have waited for someone to come back (``_ready``).
        return [self._clock(node, self.node_tick[node]), *self.advance(set(self.sources - {node}))]

    def token_up(self, name: str) -> list[Output]:
        """An awaited liveliness token came up; tick 0 may start."""
        if name not in self.awaited:
            return []
        self.awaited.discard(name)
        return self._maybe_start()

    def leave_out(self, nodes: set[int]) -> tuple[list[Output], int]:
        """Take ``nodes`` out of the tick set: nobody waits for them any more.

        Returns the clocks that become due, and how many deliveries queued for ``nodes`` were discarded (a
        restarted participant starts fresh).
        """
        self.active -= nodes
        waiting: set[int] = set()
        discarded = 0
        for node in nodes:
            waiting.update(self.out_nodes.get(node, ()))
            discarded += len(self._queues.pop(node, []))
        return self.advance(waiting), discarded

    # ---------------------------------------------------------------------------------------- estimates
    def accept(self, node: int, tick: int) -> str:
        """A participant's estimate of ``tick``: 'new' (taken: route it, then ``advance_from``), 'stale' (not
        its current tick, or it is out of the tick set) or 'duplicate' (its tick's estimate is already in)."""
        if node not in self.active or tick != self.node_tick[node]:
            return "stale"
        if self.done_tick[node] == tick:
            return "duplicate"
        self.done_tick[node] = tick
        return "new"

    def enqueue(self, target: int, due_tick: int, edge: str, payload: Any) -> bool:
        """Queue ``payload`` for ``target``'s clock of ``due_tick``; False (nothing queued) when ``target`` is out
        of the tick set: it gets no clock to carry it."""
        if target not in self.active:
            return False
        heapq.heappush(self._queues.setdefault(target, []), (due_tick, next(self._order), edge, payload))
        return True

    def advance_from(self, node: int) -> list[Output]:
        """The clocks made due by ``node``'s estimate: its own and its out-neighbours'."""
        return self.advance({node, *self.out_nodes.get(node, ())})

    def advance(self, candidates: set[int]) -> list[Output]:
        """Every clock that has become due among ``candidates`` and, when the slowest participant moves, among
        those the window held back; the end clocks once every participant has ended or left."""
        out: list[Output] = []
        while True:
            for node in sorted(candidates):
                if node not in self.active or node in self.ended or not self._ready(node):
                    continue
                if self.node_tick[node] >= self.total_ticks:
                    self.ended.add(node)
                    out.append(self._clock(node, self.total_ticks, end=True))
                    continue
                out.append(self._clock(node, self.node_tick[node] + 1))
            # Always: the slowest may have moved without any candidate (it left the tick set, or it ended).
            running = [self.node_tick[n] for n in self.active if n not in self.ended]
            slowest = min(running) if running else self.total_ticks
            if slowest <= self.tick:
                break
            out.append(SlowestMoved(self.tick, slowest))
            self.tick = slowest
            candidates = {n for n in self.active if n not in self.ended and self.done_tick[n] == self.node_tick[n]}
        if self.active <= self.ended and not self.finished:
            out.extend(self._clock(node, self.total_ticks, end=True) for node in sorted(self.participants - self.ended))
            self.tick = self.total_ticks
            self.finished = True
        return out

    # ------------------------------------------------------------------------------------------ helpers
    def _maybe_start(self) -> list[Output]:
        """Tick 0 once every participant has joined and every awaited token is up."""
        if self.started or self.joined != self.participants or self.awaited:
            return []
        self.tick = 0
        out: list[Output] = []
        for node in sorted(self.participants):
            self.active.add(node)
            self.done_tick[node] = -1
            out.append(self._clock(node, 0))
        return out

    def _ready(self, node: int) -> bool:
        """Whether ``node`` may do its next tick: it and its active in-neighbours are done with its current one,
        and the next is inside the window over the slowest participant."""
        tick = self.node_tick[node]
        if self.done_tick[node] < tick or tick + 1 > self.tick + self.window_ticks:
            return False
        if node in self.sources and self._sources_alone():
            return False
        return all(self.done_tick[j] >= tick for j in self.in_nodes.get(node, ()) if j in self.active)

    def _sources_alone(self) -> bool:
        """Nobody but sources is in the tick set, while some other participant has not ended (it may rejoin)."""
        others = self.participants - self.sources
        return not (self.active - self.ended) & others and bool(others - self.ended)

    def _clock(self, node: int, tick: int, end: bool = False) -> ClockTick:
        """``node``'s clock of ``tick``, with what is due to it by then (none at tick 0, a rejoin, or the end)."""
        due: list[tuple[str, Any]] = []
        if not end and tick > self.node_tick.get(node, -1):
            queue = self._queues.get(node, [])
            while queue and queue[0][0] <= tick:
                _, _, edge, payload = heapq.heappop(queue)
                due.append((edge, payload))
        self.node_tick[node] = tick
        return ClockTick(node, tick, tuple(due), end)
