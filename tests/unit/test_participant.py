"""agents.participant: the realtime ticker and the lockstep participant the leader and the follower share.

No network and no sleeping: the ticker runs on a fake monotonic clock that its sleeps advance (and a body that
"takes long" advances by hand), the lockstep participant on a fake bus whose proxy answers the join at once.
The leader's process is driven through both at the end.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from agents import wire
from agents.bus import KeySpace
from agents.kinds import Mode
from agents.leader import run_leader
from agents.leader_core import VirtualLeader
from agents.participant import END_OF_RUN, LockstepParticipant, RealtimeTicker
from agents.runtime import RunSettings, StopFlag
from agents.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
H = 0.02
KEYS = KeySpace("t", "r")


class FakeClock:
    """time.monotonic, moved only by sleeps and by the test."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = start
        self.slept: list[float] = []

    def monotonic(self) -> float:
        return self.now


class ClockStop(StopFlag):
    """A StopFlag whose sleep advances the fake clock instead of sleeping (and may be told to stop at a time)."""

    def __init__(self, clock: FakeClock, stop_at: float | None = None) -> None:
        super().__init__()
        self.clock = clock
        self.stop_at = stop_at

    def sleep(self, seconds: float) -> bool:
        if seconds > 0.0:
            self.clock.slept.append(seconds)
            self.clock.now += seconds
        if self.stop_at is not None and self.clock.now >= self.stop_at:
            self.set("signal SIGTERM")
        return self.stopped


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    fake = FakeClock()
    monkeypatch.setattr(time, "monotonic", fake.monotonic)
    return fake


# ------------------------------------------------------------------------------------------ RealtimeTicker
def test_the_ticker_sleeps_to_every_tick_and_ends_the_run_after_the_last(clock: FakeClock) -> None:
    stop = ClockStop(clock)
    ticker = RealtimeTicker(clock.now, H, 0.1, stop)
    seen = []
    for tick in ticker:
        assert clock.now == pytest.approx(1000.0 + tick * H, abs=1e-9)  # woken at t_k, not before
        assert ticker.t_s == tick * H
        seen.append(tick)
    assert seen == [0, 1, 2, 3, 4, 5]  # t = 0.1 is the last tick: t_k <= duration
    assert ticker.ended and stop.stopped and stop.reason == END_OF_RUN
    assert ticker.late_ticks == 0 and ticker.end_tick == 5
    assert ticker.t_s == pytest.approx(6 * H)  # the tick past the end, where the run ran out


def test_a_late_body_skips_the_ticks_already_due_and_counts_them(clock: FakeClock) -> None:
    # The body at tick 3 (t = 0.06) takes 3.5 h: back at 6.5 h, ticks 4 and 5 are gone, tick 6 runs at once.
    stop = ClockStop(clock)
    ticker = RealtimeTicker(clock.now, H, 0.2, stop)
    seen = []
    for tick in ticker:
        seen.append(tick)
        if tick == 3:
            clock.now += 3.5 * H
        if tick == 6:
            assert ticker.late_ticks == 2  # counted before the next tick's body reads it (its status)
    assert seen == [0, 1, 2, 3, 6, 7, 8, 9, 10]
    assert ticker.late_ticks == 2 and ticker.ended


def test_whatever_the_bodies_cost_each_tick_runs_once_on_time_or_is_counted_late(clock: FakeClock) -> None:
    # Random body costs up to 3.3 h: every tick the loop reaches is the latest one due (no burst of overdue
    # ticks), and every tick before the end is either run or counted as late, never both.
    rng = random.Random(11)
    for _ in range(50):
        epoch = clock.now
        ticker = RealtimeTicker(epoch, H, rng.uniform(0.1, 1.0), ClockStop(clock))
        seen = []
        for tick in ticker:
            elapsed = clock.now - epoch
            assert tick * H - 1e-9 <= elapsed < (tick + 1) * H, (tick, elapsed / H)
            seen.append(tick)
            clock.now += rng.uniform(0.0, 3.3 * H) if rng.random() < 0.3 else 0.0
        assert seen == sorted(set(seen))
        assert ticker.tick == len(seen) + ticker.late_ticks  # one step per tick run, one count per tick skipped
        assert ticker.ended


def test_a_restarted_process_joins_at_the_current_tick(clock: FakeClock) -> None:
    # The epoch is 7.5 h in the past (a process restarted mid-run with --epoch SECONDS): tick 7, at once, and
    # the ticks before it are not late (this process was not there for them).
    epoch = clock.now - 7.5 * H
    stop = ClockStop(clock)
    ticker = RealtimeTicker(epoch, H, 0.2, stop)
    assert ticker.tick == 7 and ticker.t_s == pytest.approx(7 * H)
    seen = list(ticker)
    assert seen == list(range(7, 11))
    assert ticker.late_ticks == 0
    assert clock.slept[0] == pytest.approx(0.5 * H)  # tick 7 was due 0.5 h ago: it ran at once, then slept to 8


def test_before_the_epoch_it_waits_for_t0(clock: FakeClock) -> None:
    ticker = RealtimeTicker(clock.now + 0.3, H, 0.04, ClockStop(clock))
    assert ticker.tick == 0
    assert list(ticker) == [0, 1, 2]
    assert clock.slept[0] == pytest.approx(0.3)


def test_a_stop_during_the_sleep_ends_the_iteration_at_that_tick(clock: FakeClock) -> None:
    stop = ClockStop(clock, stop_at=1000.0 + 4 * H - 1e-9)
    ticker = RealtimeTicker(clock.now, H, 1.0, stop)
    assert list(ticker) == [0, 1, 2, 3]
    assert not ticker.ended and stop.reason == "signal SIGTERM"
    assert ticker.t_s == pytest.approx(4 * H)  # the tick it was sleeping to


def test_rebase_moves_t0_and_goes_on_from_the_tick_due_on_the_new_clock_without_counting_it_late(
        clock: FakeClock) -> None:
    # At tick 2 the follower finds its clock 5.5 h behind the run's: t = 0 moves 5.5 h earlier, the next tick
    # is the run's tick 7 (7.5 h since the new t = 0), and the jump over 3..6 is no late tick.
    ticker = RealtimeTicker(clock.now, H, 0.2, ClockStop(clock))
    seen = []
    for tick in ticker:
        seen.append(tick)
        if tick == 2 and len(seen) == 3:
            assert ticker.rebase(-5.5 * H) == 7
            continue
    assert seen == [0, 1, 2, 7, 8, 9, 10]
    assert ticker.late_ticks == 0
    assert ticker.epoch == pytest.approx(1000.0 - 5.5 * H)


# ------------------------------------------------------------------------------------ LockstepParticipant
class FakeProxyBus:
    """A bus whose proxy answers a join on tx/<node> with the scripted clocks, delivered at once."""

    def __init__(self, answer: Callable[[int], list[tuple[str, bytes]]]) -> None:
        self.answer = answer
        self.puts: list[tuple[str, bytes]] = []
        self.subscriptions: dict[str, Callable[[str, bytes], None]] = {}

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> None:
        self.subscriptions[key] = callback

    def token(self, key: str) -> None:
        pass

    def put(self, key: str, payload: bytes) -> None:
        self.puts.append((key, payload))
        kind, obj = wire.peek_kind(payload)
        if kind == "join":
            for sample_key, sample in self.answer(obj["inc"]):
                for callback in list(self.subscriptions.values()):
                    callback(sample_key, sample)

    def joins(self) -> int:
        return sum(wire.peek_kind(p)[0] == "join" for _, p in self.puts)


def _clock(tick: int, inc: int | None, *, end: bool = False, rx: dict[str, list[bytes]] | None = None) -> bytes:
    return wire.encode_clock(tick, tick * H, inc, rx, end=end)


def test_lockstep_steps_once_per_clock_of_its_incarnation_and_ends_on_the_end_clock() -> None:
    clock_key = KEYS.rx_clock(2)

    def answer(inc: int) -> list[tuple[str, bytes]]:
        return [(clock_key, _clock(0, inc + 1)),  # another incarnation's answer
                (clock_key, b"\x93garbage"),  # not a clock at all
                (clock_key, _clock(0, inc)), (clock_key, _clock(1, inc)), (clock_key, _clock(2, inc)),
                (clock_key, _clock(3, inc, end=True, rx={"1": [b"last"]})),
                (clock_key, _clock(4, inc))]  # after the end: never stepped

    bus = FakeProxyBus(answer)
    stop = StopFlag()
    rejected: list[str] = []
    steps: list[tuple[int, bool]] = []
    taken: list[dict[str, list[bytes]]] = []
    settings = RunSettings(KEYS, "lockstep", 10 * H, None)
    participant = LockstepParticipant(bus, settings, 2, 77, H, stop, reject=rejected.append)  # type: ignore[arg-type]
    reason = participant.run(lambda tick, first: steps.append((tick, first)), take=lambda c: taken.append(c.deliveries))
    assert reason == END_OF_RUN
    assert steps == [(0, True), (1, False), (2, False)]
    assert rejected[0] == "source" and len(rejected) == 2  # the other incarnation's and the garbage
    assert taken[-1] == {"1": [b"last"]}  # the end clock's deliveries still reach the participant
    assert bus.joins() == 1 and bus.puts[0][0] == KEYS.tx(2)
    assert wire.peek_kind(bus.puts[0][1])[1]["inc"] == 77
    assert participant.joined.is_set()


def test_lockstep_refuses_a_clock_beyond_the_runs_last_tick() -> None:
    # 0.1 s at h = 0.02: ticks 0..6 (last_tick's bound); a forged tick 10**6 would make a leader seek for ever.
    def answer(inc: int) -> list[tuple[str, bytes]]:
        return [(KEYS.rx_clock(0), _clock(10**6, inc)), (KEYS.rx_clock(0), _clock(6, inc)),
                (KEYS.rx_clock(0), _clock(7, inc, end=True))]

    stop = StopFlag()
    rejected: list[str] = []
    steps: list[int] = []
    settings = RunSettings(KEYS, "lockstep", 0.1, None)
    participant = LockstepParticipant(FakeProxyBus(answer), settings, 0, 5, H, stop,  # type: ignore[arg-type]
                                      reject=rejected.append)
    assert participant.final_tick == 6
    assert participant.run(lambda tick, _first: steps.append(tick)) == END_OF_RUN
    assert rejected == ["range"] and steps == [6]


def test_lockstep_hands_other_keys_of_its_subscription_elsewhere_and_announces_until_answered() -> None:
    answers = {"n": 0}

    def answer(inc: int) -> list[tuple[str, bytes]]:
        answers["n"] += 1
        if answers["n"] < 3:
            return [(KEYS.rx(1, 0), b"a direct delivery")]  # lockstep takes nothing outside the clock
        return [(KEYS.rx_clock(1), _clock(0, inc)), (KEYS.rx_clock(1), _clock(1, inc, end=True))]

    bus = FakeProxyBus(answer)
    others: list[str] = []
    settings = RunSettings(KEYS, "lockstep", 1.0, None)
    participant = LockstepParticipant(bus, settings, 1, 9, H, StopFlag())  # type: ignore[arg-type]
    reason = participant.run(lambda tick, first: None, subscription=KEYS.rx(1, "*"),
                             other=lambda key, _payload: others.append(key))
    assert reason == END_OF_RUN
    assert others == [KEYS.rx(1, 0)] * 2
    assert bus.joins() == 3  # repeated until a clock answered (the first samples after subscribing can be lost)
    assert list(bus.subscriptions) == [KEYS.rx(1, "*")]


def test_a_clock_answering_a_repeated_join_is_not_stepped_again() -> None:
    # The join is repeated until a clock answers; one repeat can cross the first clock, and the proxy answers it
    # with the participant's current tick again. Stepping that tick twice made the leader publish an estimate of
    # a tick the proxy had moved past (counted 'stale' in CI's ACL run) and would move a follower's observers
    # twice; its deliveries still reach ``take``.
    def answer(inc: int) -> list[tuple[str, bytes]]:
        return [(KEYS.rx_clock(0), _clock(0, inc)), (KEYS.rx_clock(0), _clock(1, inc)),
                (KEYS.rx_clock(0), _clock(1, inc, rx={"2": [b"late"]})), (KEYS.rx_clock(0), _clock(0, inc)),
                (KEYS.rx_clock(0), _clock(2, inc)), (KEYS.rx_clock(0), _clock(3, inc, end=True))]

    steps: list[int] = []
    taken: list[dict[str, list[bytes]]] = []
    rejected: list[str] = []
    participant = LockstepParticipant(FakeProxyBus(answer), RunSettings(KEYS, "lockstep", 10 * H, None), 0, 3, H,
                                      StopFlag(), reject=rejected.append)  # type: ignore[arg-type]
    assert participant.run(lambda tick, _first: steps.append(tick), take=lambda c: taken.append(c.deliveries)) \
        == END_OF_RUN
    assert steps == [0, 1, 2] and rejected == []
    assert {"2": [b"late"]} in taken


# ------------------------------------------------------------------------------------ the leader through both
def test_the_lockstep_leader_rejoining_mid_run_publishes_the_exact_state_of_the_clocks_tick() -> None:
    ex1 = load_scenario(ROOT / "deploy" / "scenarios" / "ex1.toml")
    h = ex1.timing.observer_step_s

    def answer(inc: int) -> list[tuple[str, bytes]]:
        return [(KEYS.rx_clock(0), wire.encode_clock(k, k * h, inc)) for k in (7, 8)] + [
            (KEYS.rx_clock(0), wire.encode_clock(9, 9 * h, inc, end=True))]

    bus = FakeProxyBus(answer)
    settings = RunSettings(KEYS, "lockstep", 1.0, None)
    assert run_leader(ex1, bus, settings, StopFlag()) == END_OF_RUN  # type: ignore[arg-type]
    decoder = wire.EstimateDecoder(ex1.leader_initial_state.shape[0])
    published = [decoder.decode(p, 0) for key, p in bus.puts if key == KEYS.tx(0) and wire.peek_kind(p)[0] == "est"]
    truth = VirtualLeader(ex1.leader_dynamics_matrix, ex1.leader_initial_state, h)
    truth.seek(7)
    assert [m.tick for m in published] == [7, 8]
    assert published[0].estimate.stamp_s == 7 * h
    np.testing.assert_array_equal(published[0].estimate.leader_state_estimate, truth.state)  # bit for bit


def test_the_leaders_estimate_is_stamped_at_its_own_tick() -> None:
    ex1 = load_scenario(ROOT / "deploy" / "scenarios" / "ex1.toml")
    h = ex1.timing.observer_step_s
    leader = VirtualLeader(ex1.leader_dynamics_matrix, ex1.leader_initial_state, h)
    leader.seek(3)
    leader.seek(2)  # never backwards
    message = leader.estimate()
    assert leader.tick == 3 and message.stamp_s == 3 * h and message.source == 0
    assert not message.displacement_estimate.any()


# ---------------------------------------------------------------------------------- the follower in lockstep
def test_the_lockstep_follower_rejoins_fresh_steps_once_per_tick_and_refuses_what_is_not_the_next_tick() -> None:
    from agents.follower import Follower
    from tests.unit.test_realtime import FakeClock as LinkClock
    from tests.unit.test_realtime import FakeCore, FakeLink

    ex1 = load_scenario(ROOT / "deploy" / "scenarios" / "ex1.toml")
    h = ex1.timing.observer_step_s

    def answer(inc: int) -> list[tuple[str, bytes]]:
        def clock(k: int, *, end: bool = False) -> tuple[str, bytes]:
            return KEYS.rx_clock(1), wire.encode_clock(k, k * h, inc, end=end)

        return [(KEYS.rx(1, 0), b"outside the clock"),  # lockstep delivers only inside the clock: unexpected
                clock(5),  # a restarted follower: it joins at tick 5 with fresh estimates (no observer step)
                clock(6), clock(8),  # 8 is not the tick after 6: refused
                clock(7), clock(7),  # the second 7: an answer to a repeated join, not stepped again
                clock(8, end=True)]

    class Bus(FakeProxyBus):
        def watch_alive(self, key: str, callback: Callable[[str, bool], None]) -> None:
            pass

    bus = Bus(answer)
    core = FakeCore(ex1)
    settings = RunSettings(KEYS, Mode.LOCKSTEP, 1.0, None)
    follower = Follower(core, bus, FakeLink(LinkClock(), {}, core.state_dim), settings, StopFlag())  # type: ignore[arg-type]
    assert follower.run() == END_OF_RUN
    published = [wire.peek_kind(p)[1]["tick"] for key, p in bus.puts if key == KEYS.tx(1)
                 and wire.peek_kind(p)[0] == "est"]
    assert published == [5, 6, 7]
    assert core.steps == [None, None]  # ticks 6 and 7: one nominal observer step each, none for the join
    assert core.decisions == 1  # tick 5 (no decision yet); 6 and 7 are no MPC instants
    assert follower.rejected == {"unexpected": 1, "sequence": 1} and follower.received == 1
    assert follower.late_ticks == 0  # lockstep has no ticker
