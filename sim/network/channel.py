"""One edge of the in-process reference loop, in ticks: the proxy's lockstep channel without the bus.

What is sent in tick k arrives for tick ``due_tick(k, delay, h)``, its fate drawn by ``fate`` from the edge's
``edge_rng``, exactly as the proxy does in lockstep, so that an ideal or faulty lockstep run of the distributed
swarm reproduces the reference.
"""

from __future__ import annotations

import heapq
import itertools
from typing import Any

from agents.scenario import Edge
from sim.network.fate import due_tick, edge_rng, fate
from sim.network.faults import EdgeFaults


class LinkChannel:
    """One edge in the reference simulation, in ticks: what is sent in tick k arrives for tick k + 1 + delay."""

    def __init__(self, faults: EdgeFaults, seed: int, step_s: float) -> None:
        self.faults = faults
        self.edge: Edge = faults.edge
        self.step_s = step_s
        self.rng = edge_rng(seed, self.edge)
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
            heapq.heappush(self._queue, (due_tick(tick, delay_s, self.step_s), next(self._order), message))

    def deliver_due(self, tick: int) -> list[tuple[Any, float]]:
        """Messages due by ``tick``, each stamped with the edge weight at its forwarding time (tick - 1)."""
        out = []
        while self._queue and self._queue[0][0] <= tick:
            _, _, message = heapq.heappop(self._queue)
            self.delivered += 1
            out.append((message, self.faults.weight((tick - 1) * self.step_s)))
        return out
