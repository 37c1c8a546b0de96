"""The proxy's lockstep clocks alone (no Zenoh): conservative synchronisation, no global barrier.

Participant i gets clock k + 1 once it and its in-neighbours have sent their tick-k estimates, never more than
the window ahead of the slowest; what each participant receives is the same whatever the order the others
answer in, faults included.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents import wire
from agents.bus import KeySpace
from agents.estimate import Estimate
from agents.scenario import load_scenario
from sim.proxy import Proxy

ROOT = Path(__file__).resolve().parents[2]
EX2 = load_scenario(ROOT / "deploy" / "scenarios" / "ex2.toml")  # 0 -> 1 -> {2, 3}; 2, 3 -> 4; 3, 4 -> 5
KEYS = KeySpace("swarm", "sync")


class ClockBus:
    """Keeps every put; clocks are decoded per participant."""

    endpoint = "test"

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes, express: bool = True) -> None:
        self.puts.append((key, payload))

    def clocks(self, node: int) -> list[dict[str, Any]]:
        key = KEYS.rx_clock(node)
        return [wire.decode_map(p, "clock") for k, p in self.puts if k == key]


def _proxy(duration_s: float = 1.0) -> tuple[Proxy, ClockBus]:
    bus = ClockBus()
    proxy = Proxy(EX2, bus, KEYS, mode="lockstep", seed=3, duration_s=duration_s, epoch=0.0)  # type: ignore[arg-type]
    return proxy, bus


def _join_all(proxy: Proxy) -> None:
    for node in sorted(proxy.participants):
        proxy.on_tx_lockstep(KEYS.tx(node), wire.encode_join(node, 1))


def _estimate(node: int, tick: int) -> bytes:
    rn = EX2.leader_initial_state.shape[0]
    value = np.full(rn, node + tick / 100.0)
    return wire.encode_estimate(Estimate(node, tick * 0.02, value, np.eye(rn), value), 1, tick + 1, tick)


def _answer(proxy: Proxy, node: int, tick: int) -> None:
    proxy.on_tx_lockstep(KEYS.tx(node), _estimate(node, tick))


def _ticks(bus: ClockBus, node: int) -> list[int]:
    return [c["tick"] for c in bus.clocks(node)]


def test_a_clock_waits_for_the_participant_and_its_in_neighbours_only() -> None:
    proxy, bus = _proxy()
    _join_all(proxy)
    assert all(_ticks(bus, n) == [0] for n in range(6))
    for node in (2, 4):
        _answer(proxy, node, 0)
    assert _ticks(bus, 4) == [0]  # its in-neighbour 3 has not answered
    assert _ticks(bus, 2) == [0]  # nor has its in-neighbour 1
    _answer(proxy, 3, 0)
    assert _ticks(bus, 4) == [0, 1] and _ticks(bus, 5) == [0]  # 5 has not answered tick 0 itself
    assert set(bus.clocks(4)[1]["rx"]) == {"2", "3"}  # the tick-0 estimates of 4's in-neighbours, inside
    _answer(proxy, 0, 0)
    assert _ticks(bus, 0) == [0, 1] and _ticks(bus, 2) == [0] and _ticks(bus, 3) == [0]
    _answer(proxy, 1, 0)
    assert _ticks(bus, 1) == [0, 1] and _ticks(bus, 2) == [0, 1] and _ticks(bus, 3) == [0, 1]
    assert proxy.tick == 0  # 5 is still at tick 0: the slowest participant's tick


def test_the_window_bounds_how_far_the_leader_runs_ahead() -> None:
    proxy, bus = _proxy()
    _join_all(proxy)
    for tick in range(3 * proxy.window_ticks):
        if _ticks(bus, 0)[-1] == tick:
            _answer(proxy, 0, tick)
    # The others are all at tick 0: the leader (no in-neighbour) stops at the window's edge.
    assert _ticks(bus, 0)[-1] == proxy.window_ticks
    for node in range(1, 6):
        _answer(proxy, node, 0)
    # Now all of them are at tick 1: the window moves by one, and so does the leader.
    assert proxy.tick == 1 and _ticks(bus, 0)[-1] == proxy.window_ticks + 1
    assert all(_ticks(bus, n) == [0, 1] for n in range(1, 6))


def test_a_participant_left_out_is_not_waited_for_and_rejoins_at_the_slowest_tick() -> None:
    proxy, bus = _proxy(duration_s=4.0)
    _join_all(proxy)
    for node in (0, 1, 2, 4, 5):
        _answer(proxy, node, 0)
    assert _ticks(bus, 4) == [0] and _ticks(bus, 5) == [0]  # both wait for 3
    proxy.on_alive(KEYS.alive(3), False)
    assert _ticks(bus, 4) == [0, 1] and _ticks(bus, 5) == [0, 1]
    _answer(proxy, 3, 0)
    assert _ticks(bus, 3) == [0]  # out of the tick set: its estimate is not taken
    assert proxy.stats.rejected == {"stale": 1}
    # Its restart: a join with a newer incarnation puts it back at the slowest participant's tick, and its
    # out-neighbours wait for it again from there.
    # Meanwhile the others run on for longer than the window; what 1 sent 3 is not kept for it (a clock
    # carrying every delivery of a long absence would be refused as oversized).
    for tick in range(1, 3 * proxy.window_ticks):
        for node in (0, 1, 2, 4, 5):
            if _ticks(bus, node)[-1] == tick:
                _answer(proxy, node, tick)
    assert proxy.stats.undeliverable >= 2 * proxy.window_ticks
    proxy.on_tx_lockstep(KEYS.tx(3), wire.encode_join(3, 2))
    rejoined = proxy.tick
    assert rejoined > proxy.window_ticks and _ticks(bus, 3) == [0, rejoined] and 3 in proxy.active
    assert bus.clocks(3)[-1]["rx"] == {}  # a fresh start
    ahead = {n: _ticks(bus, n)[-1] for n in (4, 5)}
    for node in (0, 1, 2, 4, 5):
        if _ticks(bus, node)[-1] == rejoined:
            _answer(proxy, node, rejoined)
    assert {n: _ticks(bus, n)[-1] for n in (4, 5)} == ahead  # they wait for 3 again
    _answer(proxy, 3, rejoined)
    assert _ticks(bus, 3)[-1] == rejoined + 1 and set(bus.clocks(3)[-1]["rx"]) == {"1"}


def test_when_the_slowest_leaves_the_window_moves_even_if_nobody_waited_for_it() -> None:
    # 5 has no out-neighbour: leaving, it unblocks nobody directly, but it was the slowest.
    proxy, bus = _proxy(duration_s=4.0)
    _join_all(proxy)
    for tick in range(2 * proxy.window_ticks):
        for node in range(5):
            if _ticks(bus, node)[-1] == tick:
                _answer(proxy, node, tick)
    assert proxy.tick == 0 and max(_ticks(bus, n)[-1] for n in range(5)) == proxy.window_ticks
    proxy.on_alive(KEYS.alive(5), False)
    # All of 0..4 had answered tick W: they move on, and so does the slowest.
    assert proxy.tick == proxy.window_ticks + 1 and all(_ticks(bus, n)[-1] == proxy.window_ticks + 1 for n in range(5))


def _drive(seed: int, duration_s: float, network: dict[str, Any] | None) -> dict[int, list[dict[str, Any]]]:
    """Every participant answers each clock, in an order drawn from ``seed``; returns each one's clocks."""
    proxy, bus = _proxy(duration_s)
    if network:
        reply = json.loads(proxy.handle_admin(json.dumps({"op": "set", **network}).encode()))
        assert reply["ok"], reply
    _join_all(proxy)
    rng = random.Random(seed)
    answered: dict[int, int] = {n: -1 for n in proxy.participants}
    while not proxy.finished.is_set():
        pending = [n for n in sorted(proxy.participants)
                   if not bus.clocks(n)[-1]["end"] and _ticks(bus, n)[-1] > answered[n]]
        assert pending, "no participant has a clock to answer: the clocks deadlocked"
        node = rng.choice(pending)
        answered[node] = _ticks(bus, node)[-1]
        _answer(proxy, node, answered[node])
    return {n: bus.clocks(n) for n in proxy.participants}


@pytest.mark.parametrize("network", [None, {"edge": "all", "drop": 0.3, "delay_ms": 30.0, "jitter_ms": 20.0,
                                            "duplicate": 0.2, "corrupt": 0.2}])
def test_what_each_participant_receives_does_not_depend_on_the_order_of_answers(network: dict | None) -> None:
    runs = [_drive(seed, 0.4, network) for seed in (1, 2, 3)]
    for node in runs[0]:
        ticks = [c["tick"] for c in runs[0][node]]
        assert ticks == [*range(21), 20]  # every tick once, then the end
        for other in runs[1:]:
            # Same clocks with the same deliveries (per source, in order); the map's order may differ.
            assert [(c["tick"], c["end"], c["rx"]) for c in other[node]] == \
                   [(c["tick"], c["end"], c["rx"]) for c in runs[0][node]]


def test_tick_0_waits_for_the_awaited_tokens_too() -> None:
    # `swarm up` makes the proxy await the recorder: a fast run's first statuses would otherwise go unheard.
    bus = ClockBus()
    proxy = Proxy(EX2, bus, KEYS, mode="lockstep", seed=3, duration_s=1.0, epoch=0.0,  # type: ignore[arg-type]
                  awaited=frozenset({"recorder"}))
    _join_all(proxy)
    assert all(_ticks(bus, n) == [] for n in range(6))
    proxy.on_alive(KEYS.alive("launcher"), True)  # not awaited
    assert all(_ticks(bus, n) == [] for n in range(6))
    proxy.on_alive(KEYS.alive("recorder"), True)
    assert all(_ticks(bus, n) == [0] for n in range(6))
