"""Realtime sequence numbers follow time (``agents.runtime.RealtimeOrder``) and senders are rate-limited
(``sim.network.ratelimit``): pure, the clocks are arguments."""

from __future__ import annotations

import numpy as np
import pytest

from agents import wire
from agents.errors import WireError
from agents.estimate import Estimate
from agents.runtime import RealtimeOrder, incarnation_start_s
from sim.network.ratelimit import NodeRateLimit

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
