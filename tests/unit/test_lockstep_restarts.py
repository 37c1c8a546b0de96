"""``LockstepClock`` when followers die and come back: the leader alone does not run the run to its end."""

from __future__ import annotations

from sim.network.lockstep import ClockTick, LockstepClock, Output


def _clocks(outputs: list[Output]) -> list[ClockTick]:
    return [o for o in outputs if isinstance(o, ClockTick)]


def _one_follower(total_ticks: int = 100) -> LockstepClock:
    """Example 2 with one follower: the leader 0 pins follower 1 (edge 0 -> 1), a window of 20 ticks."""
    clock = LockstepClock([0, 1], [(0, 1)], total_ticks=total_ticks, window_ticks=20)
    clock.join(0)
    clock.join(1)
    return clock


def _tick(clock: LockstepClock, node: int) -> list[ClockTick]:
    assert clock.accept(node, clock.node_tick[node]) == "new"
    return _clocks(clock.advance_from(node))


def test_the_leader_waits_while_its_only_follower_is_gone_and_goes_on_when_it_rejoins() -> None:
    clock = _one_follower()
    for _ in range(5):
        _tick(clock, 0)
        _tick(clock, 1)
    assert clock.tick == 5
    clocks = _clocks(clock.leave_out({1})[0])  # kill -9 of the follower: its liveliness token went
    # Before: the leader alone ran to tick 100 and the run ended under the restarted follower (it then
    # waited for a clock that never came, and `swarm up` for the 600 s timeout).
    for _ in range(200):
        assert all(c.node == 0 and not c.end for c in clocks)
        if 0 not in clock.awaiting():
            break
        clocks = _tick(clock, 0)
    assert not clock.finished and clock.node_tick[0] <= 6 and clock.awaiting() == set()
    rejoined = _clocks(clock.join(1))
    assert rejoined[0] == ClockTick(1, clock.tick)  # at the slowest tick, nothing queued for it
    # Both run to the end again.
    while not clock.finished:
        progressed = [c for node in (0, 1) if node in clock.awaiting() for c in _tick(clock, node)]
        assert progressed or clock.finished
    assert clock.node_tick == {0: 100, 1: 100} and clock.ended == {0, 1}


def test_with_two_followers_one_gone_the_others_go_on() -> None:
    clock = LockstepClock([0, 1, 2], [(0, 1), (0, 2)], total_ticks=30, window_ticks=5)
    for node in (0, 1, 2):
        clock.join(node)
    clock.leave_out({2})
    for _ in range(31):  # ticks 0..30, the last answered with the end
        _tick(clock, 0)
        _tick(clock, 1)
    assert clock.finished  # follower 1 is in the tick set: the leader is not alone


def test_a_participant_that_joins_after_the_end_gets_the_end() -> None:
    clock = _one_follower(total_ticks=3)
    clock.leave_out({0})  # the leader gone: the follower runs alone (it has an in-neighbour, it is no source)
    while not clock.finished:
        _tick(clock, 1)
    assert clock.join(0) == [ClockTick(0, 3, (), True)]
    assert clock.join(1) == [ClockTick(1, 3, (), True)]
