"""What the follower and leader processes share: run settings, stop handling, the join handshake, the epoch.

The realtime epoch (the run's t = 0 on the host's monotonic clock) comes from one of four places:
``--epoch 2026-12-13T17:30:00Z`` (a wall-clock time with its zone: how the hosts of a field run agree, their
wall clocks synchronised by chrony or PTP; ``epoch_argument``); ``--epoch SECONDS`` on the monotonic clock (a
process restarted by ``swarm up``, on the launcher's host); ``--epoch launcher`` (``swarm up`` starts every
realtime process this way: each asks the launcher once it is ready, see ``await_epoch``); or nothing, which
means "now" (a process running alone).
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from agents.bus import KeySpace
from agents.errors import SwarmError
from agents.kinds import Mode

if TYPE_CHECKING:
    from agents.bus import BusPort
    from agents.wire import EstimateDecoder

log = logging.getLogger(__name__)

ARM_LEAD_S = 2.5
"""Realtime: a follower arms its vehicle this long before t = 0 (PX4 confirms the mode and arming with its 1 Hz
heartbeat: ~1-2 s), so that it is armed when closed-loop control starts and not earlier (nothing flies open loop);
``swarm up`` fixes the epoch far enough ahead for it."""

EPOCH_FROM_LAUNCHER = "launcher"
"""The ``--epoch`` value that means: ask the launcher (``await_epoch``) once this process is ready."""


@dataclass(frozen=True)
class RunSettings:
    """How a process takes part in a run."""

    keys: KeySpace
    mode: Mode
    duration_s: float
    epoch: float | None
    """The run's time origin on this host's monotonic clock (realtime); None: ask the launcher when ready."""
    routing: str = "proxy"
    """'proxy': read rx/<i>/<j> from the proxy; 'direct': read tx/<j> with nominal weights."""
    mpc_phase_ticks: int = 0
    """Realtime: this follower's MPC instants are t_m = m delta + phase h (0 <= phase < delta / h). Spreading the
    followers' phases spreads their solves over delta instead of all landing on one tick; lockstep ignores it
    (the common grid is what equals the reference)."""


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

    def sleep(self, seconds: float) -> bool:
        """Sleep (a realtime loop's wait for its next tick); returns whether the process is stopping.

        ``time.sleep``, not ``self.event.wait``: on this VM a wake-up from it costs 150-270 us of CPU against
        280-970 us from ``Event.wait`` (a 20 Hz loop, measured alternately). A stop signal's handler runs during
        the sleep, which then ends at its time: a stop is seen at most one tick late.
        """
        if seconds > 0.0:
            time.sleep(seconds)
        return self.stopped


class ClockDriven:
    """A lockstep participant whose ticks run on Zenoh's delivery thread, in the clock's own callback.

    The proxy's clock paces a lockstep run, and a participant has nothing to do between two clocks. Stepping in
    the subscriber callback, rather than handing each clock to a loop on the main thread, saves a thread
    wake-up per tick, which on this VM costs 0.1-0.4 ms of CPU (docs/performance.md); the step's own ``put``
    is then written by the same Zenoh thread once the callback returns. The main thread announces the join
    until the first clock, then only waits for the end or a stop signal (``serve``).

    A step never overlaps the shutdown: ``serve`` takes the step lock before returning, so the caller may close
    the vehicle link at once; an exception raised by a step stops the process and is raised again by ``serve``.
    """

    SHUTDOWN_WAIT_S = 5.0
    """How long ``serve`` waits for a step in flight before giving up on it (a vehicle link stuck in a tick)."""

    def __init__(self, stop: StopFlag) -> None:
        self.stop = stop
        self.joined = threading.Event()
        self._step_lock = threading.Lock()
        self._closed = False
        self._failure: Exception | None = None

    def callback(self, step: Callable[[str, bytes], None]) -> Callable[[str, bytes], None]:
        """``step`` wrapped for ``Bus.subscribe``: serialised with the shutdown, its failures stop the process."""

        def on_sample(key: str, payload: bytes) -> None:
            with self._step_lock:
                if self._closed or self.stop.stopped:
                    return
                try:
                    step(key, payload)
                except Exception as exc:  # raised again on the main thread by serve
                    self._failure = exc
                    self.stop.set(f"error: {type(exc).__name__}: {exc}")

        return on_sample

    def serve(self, announce: Callable[[], None], announce_every_s: float = 0.2) -> str:
        """Call ``announce`` every ``announce_every_s`` until ``joined`` is set, then wait for the stop; returns
        the stop reason once no step can run any more."""
        while not self.stop.stopped:
            if self.joined.is_set():
                self.stop.event.wait(1.0)
            else:
                announce()  # the first samples after declaring a subscription can be lost: repeat until answered
                self.stop.event.wait(announce_every_s)
        self._closed = True
        if self._step_lock.acquire(timeout=self.SHUTDOWN_WAIT_S):
            self._step_lock.release()
        else:
            log.warning("a lockstep step still runs %.0f s after the stop: not waiting for it", self.SHUTDOWN_WAIT_S)
        if self._failure is not None:
            raise self._failure
        return self.stop.reason


def incarnation(wall_s: float | None = None) -> int:
    """A number that grows across restarts of a process (wall-clock us at start, x 100, pid to break ties);
    ``wall_s``: the wall-clock time to take instead of this host's (its clock corrected: ``agents.run_clock``)."""
    wall_us = time.time_ns() // 1000 if wall_s is None else round(wall_s * 1e6)
    return wall_us * 100 + os.getpid() % 100  # < 2**63 until the year 2262


def incarnation_start_s(value: int) -> float:
    """The wall-clock time (s) at which ``incarnation()`` gave ``value``."""
    return value / 1e8


ORDER_MAX_AGE_S = 5.0
"""How old, by its sequence, a realtime estimate may be when it arrives (network delays are well under it): an
older one is a replay, refused whatever the receiver remembers."""
ORDER_SLACK_S = 2.0
"""How far ahead of its time a realtime sender's order may be (``RealtimeOrder``): the hosts' wall clocks are
synchronised (chrony, PTP) to well within it, and it is what a flood with a stolen login can keep ahead of the
genuine sender, so at most this long after a flood stops the genuine sender is heard again."""


@dataclass(frozen=True)
class RealtimeOrder:
    """A realtime sender's sequence numbers follow time, and a receiver bounds them by it.

    The sender numbers its estimate ``max(last + 1, floor((now - start) / h))``, ``start`` its incarnation's
    wall-clock time (``sequence``); a receiver refuses an incarnation that starts more than ``slack_s`` in its
    future, a sequence beyond ``(now - start + slack_s) / h`` and one more than ``max_age_s`` behind the time
    (a replay) (``__call__``, the decoder's ``order_bound``). A static bound (4 per tick of the whole run) let
    360k forged messages at 6000/s push node 1's remembered order so far ahead that its genuine estimates were
    refused as stale for 200 s; under this one a forger can be at most ``slack_s`` ahead, and the genuine
    sender is heard again that long after the flood. Lockstep keeps its counts (its ticks are not the wall
    clock's).
    """

    step_s: float
    slack_s: float = ORDER_SLACK_S
    max_age_s: float = ORDER_MAX_AGE_S
    wall_clock_s: Callable[[], float] = time.time

    def apply(self, decoder: EstimateDecoder) -> None:
        """Bound ``decoder``'s orders by time instead of by a count; a remembered order that nothing has advanced
        for ``slack_s`` (a forger's incarnation that stopped, a sender that died) gives way to the live one."""
        decoder.max_sequence, decoder.order_bound, decoder.stale_after_s = None, self, self.slack_s

    def sequence(self, incarnation_value: int, last: int) -> int:
        """The sender's next sequence number after ``last``."""
        elapsed_s = self.wall_clock_s() - incarnation_start_s(incarnation_value)
        return max(last + 1, math.floor(elapsed_s / self.step_s))

    def __call__(self, incarnation_value: int, sequence: int) -> str | None:
        """Why (incarnation, sequence) cannot be a genuine sender's now (None if it can)."""
        ahead_s = incarnation_start_s(incarnation_value) - self.wall_clock_s()
        if ahead_s > self.slack_s:
            return f"incarnation starting {ahead_s:.1f} s in the future"
        most = math.floor((self.slack_s - ahead_s) / self.step_s)
        if sequence > most:
            return f"sequence {sequence} ahead of time (at most {most}: one per step since its incarnation started)"
        least = math.floor((-ahead_s - self.max_age_s) / self.step_s)
        if sequence < least:
            return f"sequence {sequence} older than {self.max_age_s:g} s (at least {least}): a replay"
        return None


EPOCH_HELP = ("realtime: the run's time origin: a wall-clock time with its zone, e.g. 2026-12-13T17:30:00Z (every "
              "host of a field run, clocks synchronised by chrony/PTP), seconds on this host's monotonic clock "
              "(processes of one host), or 'launcher' (ask `swarm up` once ready; how it starts its children); "
              "default: now")
"""The ``--epoch`` help of every process that takes one."""


def epoch_argument(text: str, *, wall_now: float | None = None, monotonic_now: float | None = None) -> float | str:
    """argparse type of ``--epoch``: the run's t = 0 as seconds on this host's monotonic clock, or ``launcher``.

    Accepts ``launcher``; a finite number (seconds on the monotonic clock: only meaningful on this host, whose
    clock the launcher and a restarted child share); or an ISO 8601 wall-clock time with a zone, converted to this
    host's monotonic clock once, at parse time. The last is how hosts agree on t = 0: their monotonic clocks have
    different origins, their wall clocks are synchronised (chrony, PTP), so a message's age in the delay
    compensation is as good as that synchronisation. ``wall_now``/``monotonic_now`` pin the clocks (tests).
    """
    if text == EPOCH_FROM_LAUNCHER:
        return text
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is not None:
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"--epoch must be finite, got {text!r}")
        return value
    try:
        when = datetime.datetime.fromisoformat(text.replace("Z", "+00:00") if text.endswith("Z") else text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--epoch {text!r} is none of: 'launcher', seconds on the monotonic clock, an ISO 8601 time with a "
            f"zone (e.g. 2026-12-13T17:30:00Z)") from None
    if when.tzinfo is None:
        raise argparse.ArgumentTypeError(
            f"--epoch {text!r} has no time zone: hosts would read it in their own zones; add one (Z for UTC)")
    wall = time.time() if wall_now is None else wall_now
    mono = time.monotonic() if monotonic_now is None else monotonic_now
    return mono + (when.timestamp() - wall)


def initial_epoch(argument: float | str | None) -> float | None:
    """``RunSettings.epoch`` from ``--epoch``: absent means now, ``launcher`` None (ask once ready), else it."""
    if argument is None:
        return time.monotonic()
    if argument == EPOCH_FROM_LAUNCHER:
        return None
    return float(argument)


def epoch_reply(epoch: float | None) -> bytes:
    """What the launcher answers (or publishes) on ``KeySpace.epoch``: ``{"epoch": seconds or null}``."""
    return json.dumps({"epoch": epoch}).encode()


EPOCH_MAX_LEAD_S = 60.0
"""A launcher's epoch lies at most this far ahead (it fixes t = 0 0.3 s ahead): a later one is not a launcher's
(a forged epoch 1e6 s ahead kept every process of a run waiting)."""
EPOCH_MAX_LAG_S = 30.0
"""... and at most this far behind when it is heard (the query is repeated every 0.5 s)."""


def _epoch_of(payload: bytes, now: float | None = None) -> tuple[bool, float | None]:
    """(well-formed launcher answer, its epoch or None if not fixed yet); an epoch outside
    [now - ``EPOCH_MAX_LAG_S``, now + ``EPOCH_MAX_LEAD_S``] on the monotonic clock is not well-formed."""
    try:
        value = json.loads(payload).get("epoch")
    except (ValueError, AttributeError):
        return False, None
    if value is None:
        return True, None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return False, None
    now = time.monotonic() if now is None else now
    if not now - EPOCH_MAX_LAG_S <= value <= now + EPOCH_MAX_LEAD_S:
        log.warning("ignoring an epoch %.1f s from now on the launcher's key: no launcher sends that", value - now)
        return False, None
    return True, float(value)


epoch_of = _epoch_of
"""The launcher's epoch answer parsed and bounded: (well-formed, epoch or None)."""


def await_epoch(bus: BusPort, keys: KeySpace, stop: threading.Event, *, silence_s: float = 15.0,
                poll_s: float = 0.5) -> float | None:
    """Wait for the launcher to fix the realtime epoch; returns it, or None if ``stop`` was set first.

    The launcher fixes it when every participant is ready and publishes it on ``KeySpace.epoch``; this subscribes
    there (it hears the epoch at once) and also queries the launcher's queryable every ``poll_s`` (it may
    have been published before the subscription existed). While the launcher answers "not yet" this waits;
    if no launcher has answered for ``silence_s``, raises ``SwarmError`` (started with ``--epoch launcher``
    and no ``swarm up`` behind it).
    """
    key = keys.epoch
    heard: list[float] = []
    arrived = threading.Event()

    def on_sample(_key: str, payload: bytes) -> None:
        ok, value = _epoch_of(payload)
        if ok and value is not None:
            heard.append(value)
            arrived.set()

    bus.subscribe(key, on_sample)
    last_answer = time.monotonic()
    while not stop.is_set():
        if heard:
            return heard[0]
        for _, payload in bus.query(key, timeout_s=poll_s):
            ok, value = _epoch_of(payload)
            if ok:
                last_answer = time.monotonic()
                if value is not None:
                    return value
        if heard:
            return heard[0]
        if time.monotonic() - last_answer > silence_s:
            raise SwarmError(f"no launcher answered on {key} for {silence_s:.0f} s: a process started with "
                             f"--epoch {EPOCH_FROM_LAUNCHER} needs `swarm up`; to run alone give --epoch SECONDS "
                             f"(the monotonic clock) or no --epoch (the run starts now)")
        arrived.wait(poll_s)
    return None


def realtime_epoch(settings: RunSettings, bus: BusPort, stop: StopFlag) -> float | None:
    """The realtime epoch: as given, or from the launcher once this process is ready (None if stopped first).

    Call it after declaring the process's liveliness token: the launcher fixes the epoch when it has seen every
    participant's token.
    """
    if settings.epoch is not None:
        return settings.epoch
    log.info("ready: waiting for the launcher's epoch on %s", settings.keys.epoch)
    epoch = await_epoch(bus, settings.keys, stop.event)
    if epoch is not None and time.monotonic() > epoch:
        log.warning("the epoch arrived %.3f s after it: starting late", time.monotonic() - epoch)
    return epoch
