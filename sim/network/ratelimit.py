"""Per-node rate limits on what the proxy accepts (realtime): a token bucket per sender, pure (time is an argument).

A node publishes one estimate per observer step h. A flood on its key (a stolen login: the router cannot tell the
forger from the node) costs the proxy validation and the followers deliveries for every message; beyond
``RATE_FACTOR`` times the nominal rate, sustained, or a burst of ``BURST_S`` of it, a node's messages are dropped
before they are even parsed, and counted (``rate``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

from agents.realtime import CLOCK_OFFSET_BOUND_S
from agents.runtime import RealtimeOrder
from agents.wire import EstimateDecoder

log = logging.getLogger(__name__)

RATE_FACTOR = 4.0
"""Accepted per node: this many times its nominal rate (1 / h), sustained."""
BURST_S = 1.0
"""... and a burst of that rate over this long (a loop catching up, a reconnection's queue)."""
WARN_EVERY_S = 5.0
"""A node over its rate is reported at most this often."""


@dataclass
class NodeRateLimit:
    """Token buckets by node: ``admit(node, now_s)`` takes a token if there is one."""

    rate_hz: float
    """Tokens per second per node."""
    burst: float
    """A bucket's capacity."""
    _buckets: dict[int, list[float]] = field(default_factory=dict)
    """node -> [tokens, last refill time (s)]."""
    _dropped: dict[int, int] = field(default_factory=dict)
    _warned_at: dict[int, float] = field(default_factory=dict)

    @classmethod
    def for_step(cls, step_s: float, factor: float = RATE_FACTOR, burst_s: float = BURST_S) -> NodeRateLimit:
        """The limits for senders that publish once per ``step_s``."""
        rate = factor / step_s
        return cls(rate_hz=rate, burst=rate * burst_s)

    def admit(self, node: int, now_s: float) -> bool:
        """Whether ``node`` may send one more message at ``now_s`` (monotonic seconds)."""
        bucket = self._buckets.get(node)
        if bucket is None:
            bucket = self._buckets[node] = [self.burst, now_s]
        tokens = min(self.burst, bucket[0] + max(0.0, now_s - bucket[1]) * self.rate_hz)
        bucket[1] = now_s
        if tokens >= 1.0:
            bucket[0] = tokens - 1.0
            return True
        bucket[0] = tokens
        self._dropped[node] = self._dropped.get(node, 0) + 1
        return False

    def check(self, node: int, now_s: float) -> bool:
        """``admit``, and a warning every ``WARN_EVERY_S`` while ``node`` is over its rate."""
        if self.admit(node, now_s):
            return True
        dropped = self.report(node, now_s)
        if dropped is not None:
            log.warning("node %d sends beyond %.0f messages/s (a flood with its login?): %d dropped unread", node,
                        self.rate_hz, dropped)
        return False

    def report(self, node: int, now_s: float) -> int | None:
        """Messages of ``node`` dropped since its last report, if one is due now (every ``WARN_EVERY_S``)."""
        dropped = self._dropped.get(node, 0)
        if dropped == 0 or now_s - self._warned_at.get(node, -WARN_EVERY_S) < WARN_EVERY_S:
            return None
        self._warned_at[node] = now_s
        self._dropped[node] = 0
        return dropped


def realtime_admission(decoder: EstimateDecoder, step_s: float, run_clock_s: Callable[[], float]) -> NodeRateLimit:
    """What a realtime receiver of estimates admits: ``decoder``'s sequences bounded by time instead of by a
    count (``agents.runtime.RealtimeOrder``: a flood cannot push a node's order ahead of its genuine sender), its
    stamps by the run's clock ``run_clock_s`` (no later than ``CLOCK_OFFSET_BOUND_S`` after its now: a sender
    whose clock runs ahead, the leader above all, which has no delivery to correct its own clock by, would
    have every follower fly that far ahead of the leader; refused, 'clock'), and the per-node rate limit to
    check before decoding."""
    RealtimeOrder(step_s).apply(decoder)
    decoder.latest_stamp = lambda: run_clock_s() + CLOCK_OFFSET_BOUND_S
    return NodeRateLimit.for_step(step_s)


__all__ = ["BURST_S", "RATE_FACTOR", "NodeRateLimit", "realtime_admission"]
