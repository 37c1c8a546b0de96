"""A realtime follower's run clock against the run's, and what its neighbours' stamps may be.

The run's clock is the proxy's (each delivery carries ``ft``, when the proxy forwarded it, on the run's clock)
or, over direct links, the Zenoh router's (each sample carries the router's timestamp of when it took it in, on
the router's wall clock). From either, the follower measures how far its own run clock is off
(``agents.realtime.ClockOffset``) and corrects its t = 0 beyond ``CLOCK_OFFSET_BOUND_S``. Over direct links the
router's timestamp also bounds a neighbour's stamp: a sender stamps before it publishes, so a stamp later than
the router's time plus the bound is from a clock that runs ahead (the leader's above all, which has no delivery
to correct itself by), refused as 'clock' by the decoder (``EstimateDecoder.latest_stamp``). Through the proxy,
the proxy refuses those (``sim.network.ratelimit.realtime_admission``).

The host's wall clock is measured too, against the router's (both routings: every delivery carries the
router's timestamp), because the realtime order of the messages is on the wall clock
(``agents.runtime.RealtimeOrder``: an incarnation is the wall time a process started, its sequence the steps
since): a host 3 s ahead starts incarnations 3 s in its receivers' future, refused for good even once its run
clock is corrected. ``wall_s`` is this host's wall clock corrected by what was measured; the follower numbers
its messages and bounds its neighbours' by it, and takes a new incarnation when it is corrected.
"""

from __future__ import annotations

import logging
import math
import time

from agents.bus import Arrival
from agents.realtime import CLOCK_OFFSET_BOUND_S, ClockOffset

log = logging.getLogger(__name__)


class RunClock:
    """One realtime follower's view of the run's clock. Its callers hold the follower's delivery lock."""

    def __init__(self, direct: bool) -> None:
        self.direct = direct
        self.corrections = 0
        """Times this process's t = 0 was corrected."""
        self._offset = ClockOffset()
        self._wall = ClockOffset()  # this host's wall clock (corrected so far) against the router's
        self.wall_error_s = 0.0
        """How far this host's wall clock was measured ahead of the router's (s; corrected by ``wall_s``)."""
        self._wall_minus_monotonic_s: float | None = None
        self._epoch: float | None = None  # this process's t = 0, corrected
        self._converted_epoch: float | None = None  # its t = 0 as converted with this host's clock, not corrected
        self._router_run_s: float | None = None  # the router's timestamp of the delivery being validated
        self._said: set[int] = set()

    def start(self, epoch: float, *, wall_minus_monotonic_s: float | None = None) -> None:
        """The run's t = 0 on this host's monotonic clock is known, and with it this host's wall clock less its
        monotonic one (now, unless given): the router's wall-clock timestamps are taken with the offset the epoch
        was converted with, so a host whose wall clock is off makes the same error in both and they cancel."""
        self._wall_minus_monotonic_s = time.time() - time.monotonic() if wall_minus_monotonic_s is None \
            else wall_minus_monotonic_s
        self._epoch = self._converted_epoch = epoch

    def rebase(self, epoch: float) -> None:
        """t = 0 was moved to ``epoch``: what was measured on the old clock is forgotten. (The router's times are
        still taken with the t = 0 as converted: its error and the wall clock's are the ones that cancel.)"""
        self._epoch = epoch
        self._offset = ClockOffset()

    def before(self, arrival: Arrival) -> None:
        """A delivery is about to be validated: its router timestamp on the run's clock bounds its stamp."""
        self._router_run_s = None
        if self.direct and arrival.stamp_wall_s is not None and self._converted_epoch is not None \
                and self._wall_minus_monotonic_s is not None:
            self._router_run_s = arrival.stamp_wall_s - self._wall_minus_monotonic_s - self._converted_epoch

    def latest_stamp(self) -> float:
        """The latest stamp the delivery being validated may carry (``EstimateDecoder.latest_stamp``)."""
        return math.inf if self._router_run_s is None else self._router_run_s + CLOCK_OFFSET_BOUND_S

    def accepted(self, arrival: Arrival, forward_s: float | None) -> None:
        """A delivery was accepted: one more sample of this clock's offset (the proxy's forwarding time, or the
        router's timestamp over direct links), and of this host's wall clock's (the router's timestamp)."""
        reference_s = forward_s if forward_s is not None else self._router_run_s
        if reference_s is not None and self._epoch is not None:
            self._offset.add(arrival.monotonic_s - self._epoch, reference_s)
        if arrival.stamp_wall_s is not None and arrival.received_wall_s is not None:
            self._wall.add(arrival.received_wall_s - self.wall_error_s, arrival.stamp_wall_s)

    def wall_s(self) -> float:
        """This host's wall clock, corrected by what was measured against the router's (``RealtimeOrder``)."""
        return time.time() - self.wall_error_s

    def wall_correction(self) -> float | None:
        """How far this host's wall clock (as corrected so far) was found off the router's, if beyond
        ``CLOCK_OFFSET_BOUND_S``: ``wall_s`` is corrected by it from now (said loudly); else None."""
        offset_s = _beyond_bound(self._wall)
        if offset_s is None:
            return None
        self.wall_error_s += offset_s
        log.error("CLOCK OFFSET: this host's wall clock is %.3f s %s the router's (bound %.2f s): the order of this "
                  "process's messages is corrected by it (synchronise this host's clock: chrony, PTP)",
                  abs(offset_s), "ahead of" if offset_s > 0 else "behind", CLOCK_OFFSET_BOUND_S)
        return offset_s

    def refused(self, source: int, why: str) -> None:
        """A delivery was refused as 'clock': said once per source, loudly (a misconfigured host)."""
        if source not in self._said:
            self._said.add(source)
            log.error("refusing node %d: %s (CLOCK OFFSET: synchronise its host's clock; refused while over %.2f s "
                      "ahead of the router's timestamps)", source, why, CLOCK_OFFSET_BOUND_S)

    def correction(self) -> float | None:
        """The correction of this process's t = 0 if its run clock is off the run's by more than
        ``CLOCK_OFFSET_BOUND_S`` (said loudly), else None."""
        offset_s = _beyond_bound(self._offset)
        if offset_s is None:
            return None
        self.corrections += 1
        log.error("CLOCK OFFSET: this process's run clock is %.3f s %s the run's (the %s; bound %.2f s): "
                  "correcting its t = 0 by it (synchronise this host's clock: chrony, PTP)",
                  abs(offset_s), "ahead of" if offset_s > 0 else "behind",
                  "router's timestamps" if self.direct else "proxy's forwarding times", CLOCK_OFFSET_BOUND_S)
        return offset_s


def _beyond_bound(meter: ClockOffset) -> float | None:
    """``meter``'s estimate when it has one and it is beyond ``CLOCK_OFFSET_BOUND_S``, else None."""
    offset_s = meter.offset_s()
    return None if offset_s is None or abs(offset_s) <= CLOCK_OFFSET_BOUND_S else offset_s


__all__ = ["RunClock"]
