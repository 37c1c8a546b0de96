"""The realtime loops' accounting: missed MPC deadlines, no catch-up bursts, bounded observer catch-up, late ticks.

The pure helpers of ``agents/realtime.py`` alone, then the follower's and the leader's realtime loops driven by
a fake clock (no Zenoh, no sleeping): a decision that takes long advances the clock, so the loop is late exactly
as scripted and every count is known in advance.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents import wire
from agents.bus import KeySpace
from agents.estimate import Estimate
from agents.follower import Follower
from agents.insider import InsiderMonitor
from agents.leader import run_leader
from agents.mpc import ControlDecision
from agents.observer import ObserverState
from agents.realtime import (
    CATCH_UP_STEPS,
    catch_up_steps,
    deadline_missed,
    first_mpc_instant,
    instant_time,
    mpc_due,
    ticks_behind,
    undecided_until,
)
from agents.runtime import RunSettings
from agents.scenario import Scenario, load_scenario
from agents.state_prediction import TimedState

ROOT = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------------------------------ pure helpers
def test_mpc_due_decides_once_for_the_latest_instant_and_counts_the_skipped() -> None:
    assert mpc_due(0, 0, 10).instant == 0 and mpc_due(0, 0, 10).skipped == 0
    assert mpc_due(5, 1, 10).instant is None  # between instants: nothing owed
    assert mpc_due(10, 1, 10).instant == 1 and mpc_due(10, 1, 10).skipped == 0
    assert mpc_due(13, 1, 10).instant == 1  # a late tick still decides for the instant it passed
    late = mpc_due(42, 2, 10)  # instants 2, 3, 4 all due: decide for 4 only
    assert (late.instant, late.skipped) == (4, 2)


def test_every_mpc_instant_is_either_decided_once_or_counted_as_skipped() -> None:
    # Whatever ticks a late loop visits, instants 0..floor(end / P) are partitioned into decided and skipped.
    rng = random.Random(7)
    for _ in range(200):
        per_mpc = rng.choice([1, 3, 10])
        end_tick = rng.randint(0, 300)
        tick, next_instant, decided, skipped = 0, 0, [], 0
        while tick <= end_tick:
            due = mpc_due(tick, next_instant, per_mpc)
            if due.instant is not None:
                decided.append(due.instant)
                skipped += due.skipped
                next_instant = due.instant + 1
            tick += 1 + (rng.randint(0, 40) if rng.random() < 0.2 else 0)
        skipped += undecided_until(end_tick, next_instant, per_mpc)
        assert decided == sorted(set(decided))  # never twice, in order
        assert len(decided) + skipped == end_tick // per_mpc + 1


def test_deadline_is_measured_from_the_instant_not_the_late_tick() -> None:
    h, per_mpc = 0.02, 10
    period = per_mpc * h
    t_m = instant_time(3, per_mpc, h)
    assert t_m == 30 * h  # the loop's tick time, bit for bit
    assert not deadline_missed(t_m + period - 1e-6, t_m, period)
    assert deadline_missed(t_m + period + 1e-6, t_m, period)
    # Decided at a tick 3 h after the instant and issued 0.15 s later: inside the tick's time + delta (what the
    # old check measured), but after the instant's deadline.
    tick_s = t_m + 3 * h
    issued = tick_s + 0.15
    assert issued <= tick_s + period and deadline_missed(issued, t_m, period)


def test_first_instant_and_ticks_behind() -> None:
    assert [first_mpc_instant(k, 10) for k in (0, 1, 10, 11, 19, 20)] == [0, 1, 1, 2, 2, 2]
    assert ticks_behind(5, 0.095, 0.02) == 0  # t = 0.095 is still tick 4's time: on time
    assert ticks_behind(5, 0.105, 0.02) == 0
    assert ticks_behind(5, 0.165, 0.02) == 3  # ticks 5, 6, 7 are due: 3 late


@pytest.mark.parametrize("missed", [0, 1, 3, CATCH_UP_STEPS, CATCH_UP_STEPS + 1, 50, 10_000])
def test_catch_up_covers_the_missed_time_with_bounded_work(missed: int) -> None:
    steps = catch_up_steps(missed)
    assert sum(steps) == missed
    assert len(steps) <= CATCH_UP_STEPS + 1
    assert steps[-min(missed, CATCH_UP_STEPS):] == [1] * min(missed, CATCH_UP_STEPS)  # nominal steps last
    if missed <= CATCH_UP_STEPS:
        assert steps == [1] * missed  # a slightly late loop integrates exactly as before


# ----------------------------------------------------------------------------------- loops on a fake clock
class FakeClock:
    def __init__(self, start: float = 1000.0) -> None:
        self.now = start

    def monotonic(self) -> float:
        return self.now


class FakeEvent:
    """Stands in for the stop event: waiting advances the fake clock instead of sleeping."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.flag = False

    def wait(self, timeout: float | None = None) -> bool:
        if timeout is not None and not self.flag:
            self.clock.now += timeout
        return self.flag

    def is_set(self) -> bool:
        return self.flag

    def set(self) -> None:
        self.flag = True


class FakeStop:
    def __init__(self, clock: FakeClock) -> None:
        self.event = FakeEvent(clock)
        self.reason = "end of run"
        self.in_setup = True

    def set(self, reason: str) -> None:
        self.reason = reason
        self.event.set()

    @property
    def stopped(self) -> bool:
        return self.event.is_set()

    def sleep(self, seconds: float) -> bool:
        """StopFlag.sleep on the fake clock."""
        if seconds > 0.0:
            self.event.wait(seconds)
        return self.stopped


@dataclass
class FakeBus:
    """``agents.bus.BusPort``: what is put is kept; the proxy is alive."""

    clock: FakeClock
    on_put: Any = None
    puts: list[tuple[str, bytes]] = field(default_factory=list)
    endpoint: str = "fake"

    def put(self, key: str, payload: bytes, *, express: bool = True) -> None:
        self.puts.append((key, payload))
        if self.on_put is not None:
            self.on_put(key, payload)

    def subscribe(self, key: str, callback: Any) -> None:
        pass

    def subscribe_timed(self, key: str, callback: Any) -> None:
        pass

    def token(self, key: str) -> None:
        pass

    def watch_alive(self, key: str, callback: Any) -> None:
        callback(key.replace("*", "proxy"), True)  # the proxy is there: the follower may arm

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        return [key_expr.replace("*", "proxy")]

    def query(self, selector: str, payload: bytes = b"", timeout_s: float = 3.0) -> list[tuple[str, bytes]]:
        return []  # no launcher: the epoch is the settings'

    def messages(self, kind: str) -> list[dict[str, Any]]:
        out = []
        for _, payload in self.puts:
            k, obj = wire.peek_kind(payload)
            if k == kind:
                out.append(obj)
        return out


class FakeLink:
    """A vehicle whose command takes the scripted wall time (the decision's cost) on the fake clock."""

    def __init__(self, clock: FakeClock, costs: dict[int, float], state_dim: int) -> None:
        self.clock, self.costs, self.commands, self.state_dim = clock, costs, 0, state_dim

    def tick(self, t_s: float) -> None:
        pass

    def arm(self, timeout_s: float) -> None:
        self.armed_at = self.clock.now

    def take_off_altitude(self) -> float | None:
        return None  # Example 1's scalar followers have no ground

    def sample(self) -> TimedState:
        return TimedState(np.zeros(self.state_dim), None)

    def command(self, u: np.ndarray) -> None:
        self.clock.now += self.costs.get(self.commands, 0.001)
        self.commands += 1

    def status(self) -> dict[str, Any]:
        return {"kind": "fake"}


class FakeCore:
    """FollowerCore's interface, recording observer steps and decisions."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.id = 1
        self.observer_step_s = scenario.timing.observer_step_s
        self.state_dim = scenario.leader_initial_state.shape[0]
        self.in_sources: tuple[int, ...] = (0,)
        self.observer = ObserverState.initial(self.state_dim)
        self.steps: list[float | None] = []
        self.decisions = 0
        self.spec = scenario.agent(1)
        self.ground: Any = None
        self.insider = InsiderMonitor(scenario, self.id)  # the real checks: nothing is ever delivered here

    def set_ground(self, ground: Any) -> None:
        self.ground = ground

    def own_estimate(self, stamp_s: float) -> Estimate:
        o = self.observer
        return Estimate(self.id, stamp_s, o.leader_state_estimate, o.dynamics_matrix_estimate, o.displacement_estimate)

    def neighbour(self, *args: Any) -> Any:
        raise AssertionError("no neighbour ever delivers in these tests")

    def step_observer(self, neighbours: list[Any], step_s: float | None = None) -> None:
        self.steps.append(step_s)

    def state_at(self, sample: TimedState, at_s: float | None) -> np.ndarray:
        return sample.state  # the fake link's samples are untimed

    def decide(self, state: np.ndarray) -> ControlDecision:
        self.decisions += 1
        return ControlDecision(np.zeros(1), "mpc", 0.001, 2, True, True, 0.0)


def _run_follower(ex1: Scenario, costs: dict[int, float], duration_s: float,
                  monkeypatch: pytest.MonkeyPatch, phase: int = 0) -> tuple[FakeCore, FakeBus]:
    clock = FakeClock()
    monkeypatch.setattr(time, "monotonic", clock.monotonic)
    core = FakeCore(ex1)
    bus = FakeBus(clock)
    settings = RunSettings(KeySpace("t", "r"), "realtime", duration_s, clock.now, mpc_phase_ticks=phase)
    follower = Follower(core, bus, FakeLink(clock, costs, core.state_dim), settings, FakeStop(clock))  # type: ignore[arg-type]
    assert follower.run() == "end of run"
    return core, bus


def test_a_late_decision_is_counted_in_its_own_status_the_last_one_included(
        ex1: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    # Instants 0, 0.2, 0.4 (the end). The last decision takes 0.25 s: issued at 0.65 > 0.4 + 0.2.
    _, bus = _run_follower(ex1, {2: 0.25}, 0.4, monkeypatch)
    statuses = bus.messages("status")
    assert [s["t"] for s in statuses] == pytest.approx([0.0, 0.2, 0.4], abs=1e-12)
    assert [s["missed_deadlines"] for s in statuses] == [0, 0, 1]
    (final,) = bus.messages("counters")
    assert final["final"] and final["missed_deadlines"] == 1 and final["agent"] == 1


def test_a_loop_late_by_several_periods_decides_once_and_counts_the_skipped_instants(
        ex1: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    # The decision for t = 0.2 takes 0.65 s (issued at 0.85: missed). At 0.85 the instants 0.4, 0.6, 0.8 are due:
    # one decision, for 0.8 (issued at ~0.85, inside 0.8 + 0.2), and 0.4, 0.6 are counted as missed.
    core, bus = _run_follower(ex1, {1: 0.65}, 1.2, monkeypatch)
    statuses = bus.messages("status")
    assert [round(s["t"], 9) for s in statuses] == [0.0, 0.2, 0.84, 1.0, 1.2]
    assert [s["missed_deadlines"] for s in statuses] == [0, 1, 3, 3, 3]
    assert core.decisions == 5  # no burst: one decision per status
    # The late ticks: after tick 10 the loop resumed at tick 42 (31 ticks skipped).
    assert statuses[2]["late_ticks"] == 31
    # Observers from tick 10 to 42: 32 steps of h as one step of 28 h and 4 nominal ones, not 32 steps.
    h = ex1.timing.observer_step_s
    late_steps = core.steps[10:15]
    assert late_steps[0] == pytest.approx(28 * h) and late_steps[1:] == [None] * CATCH_UP_STEPS
    assert all(s is None for s in core.steps[:10] + core.steps[15:])
    (final,) = bus.messages("counters")
    assert final["missed_deadlines"] == 3 and final["late_ticks"] == 31


def test_instants_jumped_over_at_the_end_are_missed(ex1: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    # The decision for 0.2 takes 0.3 s: at 0.5 the run (0.4 s) is over; instant 0.4 was never decided.
    _, bus = _run_follower(ex1, {1: 0.3}, 0.4, monkeypatch)
    assert [s["missed_deadlines"] for s in bus.messages("status")] == [0, 1]
    (final,) = bus.messages("counters")
    assert final["missed_deadlines"] == 2


def test_the_leader_counts_and_reports_its_late_ticks(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = FakeClock()
    monkeypatch.setattr(time, "monotonic", clock.monotonic)
    published = []

    def on_put(key: str, payload: bytes) -> None:
        if key.endswith("/tx/0"):
            published.append(round((clock.now - 1000.0) / 0.02, 6))
            if len(published) == 6:
                clock.now += 0.105  # the sixth publication (tick 5, t = 0.1) stalls: ticks 6..9 are skipped

    bus = FakeBus(clock, on_put)
    stop = FakeStop(clock)
    settings = RunSettings(KeySpace("t", "r"), "realtime", 0.4, clock.now)
    assert run_leader(load_scenario(ROOT / "deploy" / "scenarios" / "ex1.toml"), bus, settings, stop) == "end of run"
    reports = bus.messages("counters")
    assert [round(r["t"], 9) for r in reports] == [0.0, 0.2, 0.4, 0.4]  # at MPC instants, then the final one
    assert [r["late_ticks"] for r in reports] == [0, 4, 4, 4]
    assert reports[-1]["final"] and not reports[0]["final"] and reports[0]["agent"] == 0
    assert len(published) == 21 - 4  # ticks 0..20 less the 4 skipped


def test_a_phased_follower_decides_on_its_own_instants_and_is_judged_against_them(
        ex1: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    # Example 1: h = 0.02 s, delta = 0.2 s (10 ticks). Phase 3: instants at 0.06, 0.26, 0.46; the run ends at
    # 0.5 s. The decision for 0.26 takes 0.25 s (issued at 0.51 > 0.26 + 0.2: missed, in its own status).
    h = ex1.timing.observer_step_s
    assert ex1.timing.ticks_per_mpc == 10
    _, bus = _run_follower(ex1, {1: 0.25}, 0.5, monkeypatch, phase=3)
    statuses = bus.messages("status")
    assert [round(s["instant"], 9) for s in statuses] == [round(k * h, 9) for k in (3, 13, 23)]
    # The loop resumes at 0.52 s (11 ticks late): the instant 0.46 is decided there, at t = 0.5, inside
    # 0.46 + 0.2, so it is off its instant but not missed. Only the decision for 0.26 missed.
    assert [round(s["t"], 9) for s in statuses] == [round(k * h, 9) for k in (3, 13, 25)]
    assert [s["missed_deadlines"] for s in statuses] == [0, 1, 1]
    (final,) = bus.messages("counters")
    assert final["missed_deadlines"] == 1 and final["late_ticks"] == 11


def test_mpc_phase_round_robin_spreads_the_followers_over_delta() -> None:
    from sim.cli.process import mpc_phase

    phases = [mpc_phase(i, 4) for i in range(1, 10)]
    assert phases == [0, 1, 2, 3, 0, 1, 2, 3, 0]
    assert {mpc_phase(i, 10) for i in range(1, 101)} == set(range(10))
