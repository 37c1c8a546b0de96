"""Realtime sequence numbers follow time (``agents.runtime.RealtimeOrder``), senders are rate-limited
(``sim.network.ratelimit``), a clock offset is measured (``agents.realtime.ClockOffset``) and a status from the
run's future is not logged: pure, the clocks are arguments."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from agents import wire
from agents.errors import WireError
from agents.estimate import Estimate
from agents.realtime import ClockOffset
from agents.runtime import RealtimeOrder, incarnation_start_s
from agents.scenario import load_scenario
from sim.network.ratelimit import NodeRateLimit
from sim.results.recorder import Recorder, report_shape

H = 0.02
START = 1_700_000_000.0
INC = int(START * 1e8)  # incarnation() of a process started at START


class _Wall:
    def __init__(self, now: float) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


def _payload(inc: int, seq: int) -> bytes:
    estimate = Estimate(1, 0.0, np.zeros(2), np.zeros((2, 2)), np.zeros(2))
    return wire.encode_estimate(estimate, inc, seq, -1)


def test_a_senders_sequence_counts_steps_since_its_incarnation_started() -> None:
    wall = _Wall(START + 10.0)
    order = RealtimeOrder(H, wall_clock_s=wall)
    assert incarnation_start_s(INC) == pytest.approx(START)
    assert order.sequence(INC, 0) == 500  # 10 s / 20 ms
    assert order.sequence(INC, 700) == 701  # always after the last
    assert order(INC, 500) is None and order(INC, 500 + 100) is None  # within the 2 s slack
    assert "ahead of time" in order(INC, 500 + 101)
    assert "a replay" in order(INC, 500 - 251)  # more than 5 s old by its sequence
    assert "future" in order(int((START + 13.0) * 1e8), 0)  # a fake restart 3 s ahead


def test_a_flood_ahead_of_time_gives_way_to_the_genuine_sender_soon_after() -> None:
    wall = _Wall(START + 10.0)
    order = RealtimeOrder(H, wall_clock_s=wall)
    decoder = wire.EstimateDecoder(2, max_sequence=10**9)
    order.apply(decoder)
    decoder.decode(_payload(INC, order.sequence(INC, 0)), 1)
    with pytest.raises(WireError, match="ahead of time"):
        decoder.decode(_payload(INC, 10**6), 1)  # accepted under the static bound: 200 s of silence on main
    forged = order.sequence(INC, 0) + 100  # the most a forger can get in: 2 s ahead
    decoder.decode(_payload(INC, forged), 1)
    wall.now += 1.0
    with pytest.raises(WireError, match="stale"):
        decoder.decode(_payload(INC, order.sequence(INC, 0)), 1)
    wall.now += 1.1
    decoder.decode(_payload(INC, order.sequence(INC, 0)), 1)  # 2.1 s later the genuine one is after it


def test_a_remembered_order_nothing_advances_gives_way(monkeypatch: pytest.MonkeyPatch) -> None:
    wall, mono = _Wall(START + 10.0), _Wall(100.0)
    monkeypatch.setattr(wire.time, "monotonic", mono)
    order = RealtimeOrder(H, wall_clock_s=wall)
    decoder = wire.EstimateDecoder(2)
    order.apply(decoder)
    fake_restart = int((START + 10.0) * 1e8)  # a newer incarnation than the genuine sender's
    decoder.decode(_payload(fake_restart, 0), 1)
    with pytest.raises(WireError, match="stale"):
        decoder.decode(_payload(INC, order.sequence(INC, 0)), 1)
    mono.now += 2.5  # the forger stopped: nothing advanced its order for longer than the slack
    wall.now += 2.5
    decoder.decode(_payload(INC, order.sequence(INC, 0)), 1)


def test_the_rate_limit_admits_the_nominal_rate_and_drops_a_flood() -> None:
    limit = NodeRateLimit.for_step(H)  # 200/s, a burst of 200
    assert all(limit.admit(1, i * H) for i in range(1000))  # 50/s for 20 s: all
    admitted = sum(limit.admit(2, 30.0 + i / 6000) for i in range(6000))  # one second of 6000/s
    assert 390 <= admitted <= 410  # the burst and one second of the sustained rate
    assert limit.admit(1, 20.0)  # another node is not affected
    assert limit.report(2, 31.0) == 6000 - admitted and limit.report(2, 32.0) is None


def test_a_clock_offset_is_the_least_lag_of_the_proxys_forwarding_times() -> None:
    meter = ClockOffset(samples=4, span_s=1.0)
    for k, transit_s in enumerate((0.004, 0.0006, 0.030, 0.002)):  # a clock 3 s ahead, 0.6-30 ms in transit
        assert meter.offset_s() is None
        forwarded = 10.0 + 0.4 * k  # received over 1.2 s
        meter.add(forwarded + 3.0 + transit_s, forwarded)
    assert meter.offset_s() == pytest.approx(3.0006)
    assert meter.offset_s() is None  # a new estimate starts


def test_a_burst_of_what_queued_during_a_stall_is_not_taken_for_an_offset() -> None:
    # A process stopped for 5 s (SIGSTOP) receives the 500 deliveries queued meanwhile in 50 ms, each late by
    # 0.31 to 5.3 s: its clock is right, and the deliveries on time after them say so.
    meter = ClockOffset(samples=100, span_s=1.0)
    for k in range(500):
        meter.add(15.3 + k * 1e-4, 10.0 + k * 0.01)  # forwarded over 10.0-14.99 s, received at 15.3-15.35 s
    assert meter.offset_s() is None  # 500 samples, but received within 50 ms
    for k in range(100):  # then on time: 0.5 ms of transit, over 1 s
        meter.add(15.4 + 0.01 * k + 0.0005, 15.4 + 0.01 * k)
    assert meter.offset_s() == pytest.approx(0.0005, abs=1e-9)


def test_the_recorder_refuses_a_status_from_a_clock_ahead_of_the_runs() -> None:
    scenario = load_scenario(Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "ex1.toml")
    recorder = Recorder(scenario, 1, "realtime", 10.0)
    status = {name: None for name in wire.STATUS_FIELDS}
    shape = report_shape(scenario, 1)
    status.update(agent=1, t=5.0, tick=250, pid=1, instant=5.0, x=[0.0] * shape.state_dim,
                  xi=[0.0] * shape.state_dim, S=[0.0] * shape.state_dim ** 2, D=[0.0] * shape.state_dim,
                  u=[0.0] * shape.input_dim, source="mpc", lift_off=False, solve_ms=1.0, solve_cpu_ms=1.0,
                  sliding=0.0, feasible=True, cS=1.0, cD=1.0, weights={}, received=0, rejected={}, fallbacks=0,
                  missed_deadlines=0, late_ticks=0, superseded=0, silent_s=0.0, vehicle={})
    payload = wire.encode_report("status", wire.STATUS_FIELDS, status)
    assert not recorder.take("swarm/r/status/1", payload, received_run_s=2.0)  # 3 s in the run's future
    assert recorder.rejected == {"clock": 1}
    assert recorder.take("swarm/r/status/1", payload, received_run_s=5.01)  # 10 ms after its instant


def test_an_estimate_stamped_in_the_runs_future_is_refused_by_the_realtime_admission_and_remembers_nothing() -> None:
    # A leader whose host clock runs 3 s ahead stamps xi_0 of t + 3 at the run's t; receivers never take an age
    # below zero, so the followers would fly 3 s ahead of it. The proxy's admission bounds stamps by its clock.
    from sim.network.ratelimit import CLOCK_OFFSET_BOUND_S, realtime_admission

    run_now = _Wall(10.0)
    decoder = wire.EstimateDecoder(2)
    realtime_admission(decoder, H, run_now)

    inc = int(time.time() * 1e8)  # a sender started now (the admission's sequences follow the real wall clock)

    def stamped(t_s: float, seq: int) -> bytes:
        return wire.encode_estimate(Estimate(1, t_s, np.zeros(2), np.zeros((2, 2)), np.zeros(2)), inc, seq, -1)

    seq = 0
    with pytest.raises(WireError) as refused:
        decoder.decode(stamped(13.0, seq), 1)
    assert refused.value.reason == "clock" and "runs ahead" in str(refused.value)
    # Within the bound (network and scheduling jitter) it is taken; the refused one advanced no order.
    assert decoder.decode(stamped(10.0 + CLOCK_OFFSET_BOUND_S, seq), 1).estimate.stamp_s == 10.0 + CLOCK_OFFSET_BOUND_S
    run_now.now = 13.0  # once the run's clock is there, that stamp is fine
    assert decoder.decode(stamped(13.0, seq + 1), 1).sequence == seq + 1
