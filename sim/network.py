"""Radio-like faults of one link, decided per message from a seeded generator: loss, delay with jitter,
duplication, reordering, outage and payload corruption.

``fate`` is the one place that decides what happens to a message; the reference simulation (``LinkChannel``,
in ticks) and the proxy (``sim/proxy.py``, in ticks in lockstep and in seconds in realtime) both call it, so
a fault means the same thing everywhere. Draws happen in a fixed order per message, so a seed reproduces a run.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.scenario import Edge, NetworkFault
from sim.faults import EdgeFaults


@dataclass(frozen=True)
class Fate:
    """What happens to one message: the delays (s) of the copies delivered (none: lost), and corruption."""

    delays_s: tuple[float, ...]
    corrupt: bool = False
    reason: str = ""
    """Why nothing was delivered: 'cut' or 'drop' (empty when delivered)."""


def fate(fault: NetworkFault | None, rng: np.random.Generator) -> Fate:
    """Decide a message's fate under ``fault`` (None: ideal link)."""
    if fault is None:
        return Fate((0.0,))
    if fault.cut:
        return Fate((), reason="cut")
    draws = rng.random(5)  # always five draws, so faults that differ in one knob keep the others' sequence
    if draws[0] < fault.drop:
        return Fate((), reason="drop")
    delay_s = max(0.0, (fault.delay_ms + fault.jitter_ms * (2.0 * draws[1] - 1.0)) / 1000.0)
    if draws[2] < fault.reorder:
        delay_s += 2.0 * (fault.delay_ms + fault.jitter_ms + 10.0) / 1000.0  # held back past its successor
    copies = (delay_s, delay_s) if draws[3] < fault.duplicate else (delay_s,)
    return Fate(copies, corrupt=bool(draws[4] < fault.corrupt))


class LinkChannel:
    """One edge in the reference simulation, in ticks: what is sent in tick k arrives for tick k + 1 + delay."""

    def __init__(self, faults: EdgeFaults, seed: int, step_s: float) -> None:
        self.faults = faults
        self.edge: Edge = faults.edge
        self.step_s = step_s
        self.rng = np.random.default_rng([seed, self.edge.source, self.edge.target, 7])
        self._queue: list[tuple[int, int, Any]] = []
        self._order = itertools.count()
        self.sent = 0
        self.delivered = 0
        self.dropped = 0

    def transmit(self, message: Any, t_s: float, tick: int) -> None:
        """Send a message in ``tick``; it is delivered by ``deliver_due`` once its delay has passed."""
        self.sent += 1
        outcome = fate(self.faults.network_at(t_s), self.rng)
        if not outcome.delays_s or outcome.corrupt:
            self.dropped += 1  # a corrupted payload fails validation at the receiver: lost to the observer
            return
        for delay_s in outcome.delays_s:
            due = tick + 1 + max(0, math.ceil(delay_s / self.step_s - 1e-9))
            heapq.heappush(self._queue, (due, next(self._order), message))

    def deliver_due(self, tick: int) -> list[tuple[Any, float]]:
        """Messages due by ``tick``, each stamped with the edge weight at its forwarding time (tick - 1)."""
        out = []
        while self._queue and self._queue[0][0] <= tick:
            _, _, message = heapq.heappop(self._queue)
            self.delivered += 1
            out.append((message, self.faults.weight((tick - 1) * self.step_s)))
        return out
