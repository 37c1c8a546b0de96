"""What the follower and leader processes share: run settings, stop handling, the join handshake."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from dataclasses import dataclass

from agents.bus import KeySpace

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunSettings:
    """How a process takes part in a run."""

    keys: KeySpace
    mode: str
    """'lockstep' or 'realtime'."""
    duration_s: float
    epoch: float
    """The run's time origin on this host's monotonic clock (realtime)."""
    links: str = "proxy"
    """'proxy': read rx/<i>/<j> from the proxy; 'direct': read tx/<j> with nominal weights."""


class StopFlag:
    """SIGINT/SIGTERM set the flag and remember why; loops poll it."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.reason = "end of run"
        self.in_setup = True
        """Until a process's loop starts (connecting, a vehicle handshake) a signal exits at once."""

    def install(self) -> StopFlag:
        def handler(signum: int, _frame: object) -> None:
            self.reason = f"signal {signal.Signals(signum).name}"
            self.event.set()
            if self.in_setup:
                log.warning("stopping during set-up: %s", self.reason)
                raise SystemExit(0)

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
        return self

    def set(self, reason: str) -> None:
        self.reason = reason
        self.event.set()

    @property
    def stopped(self) -> bool:
        return self.event.is_set()


def incarnation() -> int:
    """A number that grows across restarts of a process (wall-clock ns at start, pid to break ties)."""
    return (time.time_ns() // 1000) * 100 + os.getpid() % 100  # < 2**63 until the year 2262
