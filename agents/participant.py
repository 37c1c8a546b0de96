"""The skeleton the leader and the follower processes share: how a participant keeps the run's time, not what it
computes at each tick (no math here; ``agents/leader.py`` and ``agents/follower.py`` put theirs in).

- Realtime, ``RealtimeTicker``: the tick grid t_k = k h from the run's epoch on this host's monotonic clock. It
  sleeps to each tick; a loop that comes back late skips ahead to the tick now due and counts the skipped ticks
  (``late_ticks``); a process (re)started mid-run joins at the current tick, not at 0; past the run's duration
  it ends the run. A follower that corrects its clock offset moves the epoch (``rebase``).
- Lockstep, ``LockstepParticipant``: announce the join on ``tx/<i>`` until the proxy's first clock answers it,
  then step on every clock of this incarnation in the clock's own callback (``agents.runtime.ClockDriven``),
  and stop at the clock that says the run is over.

The schedule accounting these use (which MPC instant is due, how to catch up) is ``agents/realtime.py``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from agents import wire
from agents.errors import WireError
from agents.realtime import last_tick, ticks_behind
from agents.runtime import ClockDriven, RunSettings, StopFlag

if TYPE_CHECKING:
    from agents.bus import BusPort

log = logging.getLogger(__name__)

END_OF_RUN = "end of run"
"""The stop reason of a participant that ran to the end (what ``swarm up`` and the tests expect)."""


def _ignore(_reason: str) -> None:
    """The default for a rejection nobody counts (the leader's)."""


class RealtimeTicker:
    """The realtime tick grid of one participant: iterate it to run one body per tick.

    ``for tick in ticker`` sleeps until t_k = epoch + k h, yields k, and after the body moves to k + 1, or, if
    the body (or the host) made it late, to the tick that is due now, adding the ticks passed over to
    ``late_ticks``. The iteration ends when the stop flag is set (a signal during the sleep ends it at that tick)
    or at the first tick past the run's duration, which sets the stop flag with ``END_OF_RUN`` (``ended``).
    ``t_s`` is the time of the tick last reached (the one past the end when the run ran out).

    Time is ``time.monotonic()``, looked up at each call (the tests move a fake clock under it), and the sleep is
    ``StopFlag.sleep`` (its cost is measured there).
    """

    def __init__(self, epoch: float, step_s: float, duration_s: float, stop: StopFlag) -> None:
        self.epoch = epoch
        """The run's t = 0 on this host's monotonic clock."""
        self.step_s = step_s
        self.duration_s = duration_s
        self.stop = stop
        self.late_ticks = 0
        """Ticks skipped because the loop came back after they were due: a real-time miss each."""
        self.ended = False
        """Whether the iteration stopped at the end of the run (not a stop signal)."""
        self.tick = self.current_tick()  # a restarted process joins at the current tick, not at 0
        self.t_s = self.tick * step_s
        self._rebased = False

    def current_tick(self) -> int:
        """The tick whose time has come on this clock now (0 before the epoch)."""
        return max(0, math.floor((time.monotonic() - self.epoch) / self.step_s))

    @property
    def end_tick(self) -> int:
        """The run's last tick: the last k with t_k <= duration (the follower counts its undecided instants to it)."""
        return math.floor(self.duration_s / self.step_s + 1e-9)

    def rebase(self, shift_s: float) -> int:
        """Move t = 0 by ``shift_s`` (a corrected clock offset) and go on from the tick due now on the new clock.

        Call it inside the loop's body and ``continue``: the next tick is that one, reached without counting the
        jump as late (the clock was wrong, not the loop). Returns it.
        """
        self.epoch += shift_s
        self.tick = self.current_tick()
        self._rebased = True
        return self.tick

    def __iter__(self) -> Iterator[int]:
        """The ticks to run, each yielded at its time (class docstring)."""
        h = self.step_s
        while not self.stop.stopped:
            self.t_s = self.tick * h
            if self.t_s > self.duration_s + 1e-9:
                self.ended = True
                self.stop.set(END_OF_RUN)
                return
            if self.stop.sleep(self.epoch + self.t_s - time.monotonic()):
                return
            yield self.tick
            if self._rebased:
                self._rebased = False
                continue
            self.tick += 1
            behind = ticks_behind(self.tick, time.monotonic() - self.epoch, h)
            if behind > 0:
                self.tick += behind  # go on from now: a burst of overdue ticks would only make it later
                self.late_ticks += behind


LockstepStep = Callable[[int, bool], None]
"""A participant's lockstep tick: ``step(tick, first)``; ``first`` for the clock that answered its join."""


class LockstepParticipant:
    """Node ``node`` in a lockstep run: joins on the proxy's clock and steps once per clock of this incarnation.

    The clock key is ``rx/<node>/clock``. A clock is decoded with the run's last tick as its bound; one that does
    not decode, or that answers another incarnation's join, is rejected (``reject(reason)``: the follower counts
    them); its deliveries (the rx messages of tick k - 1) go to ``take`` first, then a clock that ends the run
    stops the participant, and any other goes to ``step``: the first one this incarnation is answered with (a
    restarted process joins mid-run), then only the tick after the last stepped. A clock of a tick already
    stepped is the proxy's answer to a repeated join (``serve`` repeats it until answered, so one can cross the
    first clock) and is ignored; one that skips a tick is rejected ('sequence'). Steps run in the clock's
    callback (``ClockDriven``).

    Args:
        bus: the participant's bus.
        settings: the run (its key space and duration).
        node: this participant's id (0: the leader).
        incarnation: this process's incarnation (``agents.runtime.incarnation``), sent with the join.
        step_s: h, to bound the clock's tick by the run's last.
        stop: the process's stop flag.
        reject: told why a clock was refused.
        no_clock_warning_s: after this long without a clock, say once that none came (None: never).
    """

    def __init__(self, bus: BusPort, settings: RunSettings, node: int, incarnation: int, step_s: float,
                 stop: StopFlag, *, reject: Callable[[str], None] = _ignore,
                 no_clock_warning_s: float | None = None) -> None:
        self.bus = bus
        self.keys = settings.keys
        self.node = node
        self.incarnation = incarnation
        self.stop = stop
        self.final_tick = last_tick(settings.duration_s, step_s)
        """No clock beyond it is of this run (a forged one would make a participant step for ever)."""
        self.driver = ClockDriven(stop)
        self._reject = reject
        self._no_clock_warning_s = no_clock_warning_s
        self._stepped_tick = -1

    @property
    def joined(self) -> threading.Event:
        """Set once a clock answered this incarnation's join."""
        return self.driver.joined

    def on_clock(self, payload: bytes, step: LockstepStep,
                 take: Callable[[wire.Clock], None] | None = None) -> None:
        """One clock, as its subscription delivers it (on Zenoh's thread, inside ``ClockDriven``'s lock)."""
        try:
            clock = wire.decode_clock(payload, self.final_tick)
        except WireError as exc:
            self._reject(exc.reason)
            return
        if clock.incarnation != self.incarnation:
            self._reject("source")  # not the proxy's answer to this process's join
            return
        if take is not None:
            take(clock)  # the last tick's deliveries count even in the clock that ends the run
        if clock.end:
            self.stop.set(END_OF_RUN)
            return
        first = not self.joined.is_set()
        if not first and clock.tick != self._stepped_tick + 1:
            if clock.tick > self._stepped_tick:
                self._reject("sequence")  # the proxy's clock only ever moves by one tick
            # else: stepping it again would publish an estimate of a tick the proxy has moved past (it counts
            # it 'stale'), or move a follower's observers twice
            return
        self.joined.set()
        step(clock.tick, first)
        self._stepped_tick = clock.tick

    def run(self, step: LockstepStep, *, take: Callable[[wire.Clock], None] | None = None,
            subscription: str | None = None, other: Callable[[str, bytes], None] | None = None) -> str:
        """Subscribe, announce the join until a clock answers it, step until the end; returns why it stopped.

        ``subscription`` (default: the clock key alone) may cover more keys; a sample on any key but the clock
        goes to ``other`` (the follower counts them: in lockstep everything comes inside the clock).
        """
        def on_sample(key: str, payload: bytes) -> None:
            if not key.endswith("/clock"):
                if other is not None:
                    other(key, payload)
                return
            self.on_clock(payload, step, take)

        self.bus.subscribe(subscription or self.keys.rx_clock(self.node), self.driver.callback(on_sample))
        since = time.monotonic()
        warned = False

        def announce() -> None:
            nonlocal warned
            if (self._no_clock_warning_s is not None and not warned
                    and time.monotonic() - since > self._no_clock_warning_s):
                warned = True
                log.error("no lockstep clock %.0f s after joining: is the proxy up on this router, and in lockstep "
                          "(every process of a run needs the same --mode)?", self._no_clock_warning_s)
            self.bus.put(self.keys.tx(self.node), wire.encode_join(self.node, self.incarnation))

        return self.driver.serve(announce)


__all__ = ["END_OF_RUN", "LockstepParticipant", "LockstepStep", "RealtimeTicker"]
