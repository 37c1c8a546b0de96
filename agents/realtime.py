"""The realtime loops' schedule accounting, pure: which MPC instant is due, what counts as a miss, how to catch up.

Time is counted in ticks (t_k = k h) and MPC instants (t_m = m delta + phase h, delta = P h with P ticks per MPC
period, 0 <= phase < P), all integers, so the accounting has no rounding. The helpers below take ticks counted
from the follower's phase (``tick - phase``); ``instant_time`` adds it back. The participant skeleton
(``agents/participant.py``: the tick grid, late ticks) and the follower's loop (``agents/follower.py``: MPC
instants, catch-up) use these; nothing here reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

CATCH_UP_STEPS = 4
"""At most this many observer steps of h per late tick; more missed time is covered by one longer step."""


@dataclass(frozen=True)
class MpcDue:
    """What the realtime loop owes at a tick: at most one decision, and the instants it passed over."""

    instant: int | None
    """Index m of the MPC instant to decide for now (the latest due one), or None if none is due."""
    skipped: int
    """Due instants before ``instant`` that get no decision: each is a missed deadline."""


def last_tick(duration_s: float, step_s: float) -> int:
    """The last tick of a run of ``duration_s`` at step h (a clock or status beyond it is not of this run)."""
    return math.floor(duration_s / step_s + 1e-9) + 1


def first_mpc_instant(tick: int, ticks_per_mpc: int) -> int:
    """The first MPC instant at or after tick (a loop starting or restarting mid-period waits for it)."""
    return -(-tick // ticks_per_mpc)


def mpc_due(tick: int, next_instant: int, ticks_per_mpc: int) -> MpcDue:
    """The MPC decision owed at ``tick`` when instants before ``next_instant`` are already decided.

    A loop late by several MPC periods decides once, for the latest due instant m = floor(tick / P), and the
    instants next_instant..m-1 are skipped (a burst of solves when already late would make it later still).
    """
    latest = tick // ticks_per_mpc
    if latest < next_instant:
        return MpcDue(None, 0)
    return MpcDue(latest, latest - next_instant)


def undecided_until(end_tick: int, next_instant: int, ticks_per_mpc: int) -> int:
    """MPC instants in [next_instant, end_tick] never decided when the run ends there: missed deadlines."""
    return max(0, end_tick // ticks_per_mpc - next_instant + 1)


def instant_time(instant: int, ticks_per_mpc: int, step_s: float, phase: int = 0) -> float:
    """t_m of MPC instant m, computed as the loop computes tick times (tick * h), so the two compare exactly."""
    return (instant * ticks_per_mpc + phase) * step_s


def deadline_missed(issued_s: float, instant_s: float, period_s: float) -> bool:
    """True if the decision for the MPC instant t_m was issued after t_m + delta (run time, from the epoch).

    Measured against the instant the decision was due at, not the (possibly later) tick that computed it.
    """
    return issued_s > instant_s + period_s


def catch_up_steps(missed: int, max_steps: int = CATCH_UP_STEPS) -> list[int]:
    """Observer steps, in units of h, that cover ``missed`` steps of h with bounded work.

    Up to ``max_steps`` steps: one step of h each (the nominal scheme). Beyond that, one step of
    ``missed - max_steps`` h first (the older part of the interval), then ``max_steps`` steps of h, so the
    estimate the MPC reads next comes out of nominal steps. At most ``max_steps + 1`` steps whatever ``missed``.
    """
    if missed <= 0:
        return []
    if missed <= max_steps:
        return [1] * missed
    return [missed - max_steps] + [1] * max_steps


def ticks_behind(next_tick: int, elapsed_s: float, step_s: float) -> int:
    """How many ticks after ``next_tick`` are already due at run time ``elapsed_s`` (0 if on time): late ticks."""
    return max(0, math.floor(elapsed_s / step_s) - next_tick)


CLOCK_OFFSET_BOUND_S = 0.25
"""How far a process's run clock may be from the run's (the proxy's) before it is corrected: beyond what a LAN's
transit plus chrony's synchronisation leave, and beyond the least transit of ``CLOCK_SAMPLES`` deliveries on
this 2-core machine under a load average of 35 (with 50 ms and 20 deliveries, a follower there took 90 ms of
queueing for an offset), far below what the formation notices (a 3 s offset flew a follower 2.7 m off while
its own log said 1.8 mm)."""
CLOCK_SAMPLES = 100
"""Deliveries a clock-offset estimate needs (2 s of one in-neighbour at 50 Hz)."""
CLOCK_SPAN_S = 1.0
"""... received over at least this long: a process that was stalled (SIGSTOP, a swap storm) may receive what
queued meanwhile in one burst, every one of them late by the stall, which is no offset of its clock; the
deliveries after the burst, on time again, are then in the same estimate."""


class ClockOffset:
    """How far this process's run clock is ahead of the run's, from the proxy's forwarding times: pure.

    Each delivery carries ``ft``, the run time at which the proxy forwarded it (the run's clock: the proxy's).
    ``lag = (this process's run time at receipt) - ft`` is this clock's offset plus the transit (>= 0); the
    minimum over ``CLOCK_SAMPLES`` deliveries received over ``CLOCK_SPAN_S`` or more is the offset plus the least
    transit (well under a millisecond on loopback). ``offset_s`` gives it once enough deliveries are in, then
    starts a new estimate.
    """

    def __init__(self, samples: int = CLOCK_SAMPLES, span_s: float = CLOCK_SPAN_S) -> None:
        self.samples = samples
        self.span_s = span_s
        self._lags: list[float] = []
        self._first_received_s: float | None = None
        self._last_received_s: float | None = None

    def add(self, received_run_s: float, forwarded_run_s: float) -> None:
        """One delivery: when it arrived on this clock, when the proxy forwarded it on the run's."""
        if self._first_received_s is None:
            self._first_received_s = received_run_s
        self._last_received_s = received_run_s
        self._lags.append(received_run_s - forwarded_run_s)

    def offset_s(self) -> float | None:
        """This clock's offset from the run's (s, > 0: ahead) once ``samples`` deliveries received over ``span_s``
        are in, else None."""
        if len(self._lags) < self.samples or self._first_received_s is None or self._last_received_s is None \
                or self._last_received_s - self._first_received_s < self.span_s:
            return None
        offset, self._lags = min(self._lags), []
        self._first_received_s = self._last_received_s = None
        return offset


__all__ = [
    "CATCH_UP_STEPS",
    "CLOCK_OFFSET_BOUND_S",
    "CLOCK_SAMPLES",
    "CLOCK_SPAN_S",
    "ClockOffset",
    "MpcDue",
    "catch_up_steps",
    "deadline_missed",
    "first_mpc_instant",
    "instant_time",
    "mpc_due",
    "ticks_behind",
    "undecided_until",
]
