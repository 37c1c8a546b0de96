"""The realtime loops' schedule accounting, pure: which MPC instant is due, what counts as a miss, how to catch up.

Time is counted in ticks (t_k = k h) and MPC instants (t_m = m delta + phase h, delta = P h with P ticks per MPC
period, 0 <= phase < P), all integers, so the accounting has no rounding. The helpers below take ticks counted
from the follower's phase (``tick - phase``); ``instant_time`` adds it back. The follower's loop
(``agents/follower.py``) and the leader's use these; nothing here reads a clock.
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


__all__ = [
    "CATCH_UP_STEPS", "MpcDue", "catch_up_steps", "deadline_missed", "first_mpc_instant", "instant_time",
    "mpc_due", "ticks_behind", "undecided_until",
]
