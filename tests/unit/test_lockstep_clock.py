"""``LockstepClock`` on small graphs of its own: what is due at which tick, duplicates, the end of the run.

A chain 0 -> 1 -> 2 keeps the expected clocks short enough to write out by hand.
"""

from __future__ import annotations

import pytest

from sim.network.lockstep import ClockTick, LockstepClock, Output, SlowestMoved


def _chain(total_ticks: int = 5, window_ticks: int = 3) -> LockstepClock:
    clock = LockstepClock([0, 1, 2], [(0, 1), (1, 2)], total_ticks=total_ticks, window_ticks=window_ticks)
    for node in (0, 1, 2):
        clock.join(node)
    return clock


def _clocks(outputs: list[Output]) -> list[ClockTick]:
    return [o for o in outputs if isinstance(o, ClockTick)]


def test_tick_0_goes_to_everyone_once_all_have_joined() -> None:
    clock = LockstepClock([0, 1, 2], [(0, 1), (1, 2)], total_ticks=5, window_ticks=3)
    assert clock.join(2) == [] and clock.join(0) == [] and clock.missing() == [1]
    assert clock.join(1) == [ClockTick(0, 0), ClockTick(1, 0), ClockTick(2, 0)]
    assert clock.started and clock.tick == 0 and clock.awaiting() == {0, 1, 2}


def test_a_delivery_rides_in_the_clock_of_the_tick_it_is_due_for_and_not_before() -> None:
    clock = _chain(total_ticks=10)
    assert clock.accept(0, 0) == "new"
    assert clock.enqueue(1, 3, "0-1", "late") and clock.enqueue(1, 1, "0-1", "first") \
        and clock.enqueue(1, 1, "0-1", "second")
    out = _clocks(clock.advance_from(0))
    assert ClockTick(0, 1) in out
    assert clock.accept(1, 0) == "new"
    [one] = [c for c in _clocks(clock.advance_from(1)) if c.node == 1]
    # Due at tick 1, in the order they were queued; the one due at tick 3 waits.
    assert one == ClockTick(1, 1, (("0-1", "first"), ("0-1", "second")))
    later: list[ClockTick] = []
    for tick in (1, 2):
        for node in (0, 1):  # 2 never answers: the window lets 0 and 1 run to tick 3
            clock.accept(node, tick)
            later += [c for c in _clocks(clock.advance_from(node)) if c.node == 1]
    assert later == [ClockTick(1, 2), ClockTick(1, 3, (("0-1", "late"),))]


def test_a_duplicate_or_stale_estimate_changes_nothing() -> None:
    clock = _chain()
    assert clock.accept(1, 0) == "new"
    assert clock.accept(1, 0) == "duplicate"
    assert clock.accept(1, 1) == "stale"  # not its tick yet
    assert clock.done_tick[1] == 0 and clock.node_tick[1] == 0


def test_the_end_every_tick_once_then_one_end_clock_each() -> None:
    clock = _chain(total_ticks=3)
    got: dict[int, list[tuple[int, bool]]] = {n: [(0, False)] for n in (0, 1, 2)}
    moved: list[tuple[int, int]] = []
    while not clock.finished:
        node = min(clock.awaiting())
        clock.accept(node, clock.node_tick[node])
        for output in clock.advance_from(node):
            if isinstance(output, SlowestMoved):
                moved.append((output.before, output.after))
            else:
                got[output.node].append((output.tick, output.end))
    assert all(ticks == [(0, False), (1, False), (2, False), (3, False), (3, True)] for ticks in got.values())
    assert moved == [(0, 1), (1, 2), (2, 3)] and clock.tick == 3
    # A participant restarted after its end is told the run is over.
    assert clock.join(1) == [ClockTick(1, 3, end=True)]


def test_a_rejoin_still_in_the_tick_set_resumes_its_own_tick_and_keeps_its_queue() -> None:
    # Its previous process died before its liveliness token went: the proxy never left it out.
    clock = _chain(total_ticks=10)
    clock.accept(0, 0)
    clock.enqueue(1, 1, "0-1", "kept")
    clock.advance_from(0)
    assert clock.join(1) == [ClockTick(1, 0)]  # its own tick again, nothing popped
    clock.accept(1, 0)
    assert ClockTick(1, 1, (("0-1", "kept"),)) in clock.advance_from(1)


def test_nothing_is_queued_for_a_participant_out_of_the_tick_set() -> None:
    clock = _chain(total_ticks=10)
    clock.enqueue(2, 1, "1-2", "dropped with it")
    outputs, discarded = clock.leave_out({2})
    assert discarded == 1 and 2 not in clock.active
    assert not clock.enqueue(2, 2, "1-2", "nobody carries it")
    assert outputs == []  # 2 is a sink: its leaving unblocks nobody, and 0 and 1 have not answered


def test_when_everyone_leaves_the_run_ends_for_all() -> None:
    clock = _chain()
    outputs, _ = clock.leave_out({0, 1, 2})
    assert clock.finished and clock.tick == 5
    assert _clocks(outputs) == [ClockTick(n, 5, end=True) for n in (0, 1, 2)]


def test_a_window_under_one_tick_is_refused() -> None:
    with pytest.raises(ValueError, match="window_ticks"):
        LockstepClock([0], [], total_ticks=1, window_ticks=0)
