"""Lockstep synchronisation: conservative, per participant, no global barrier.

Participant i gets clock k + 1 once it and its in-neighbours have sent their tick-k estimates, never more than
the window ahead of the slowest; what each participant receives is the same whatever the order the others
answer in, faults included. The scheduler (``LockstepClock``) is driven directly; the last tests drive the whole
proxy (fates, weights, the clock messages) through a fake bus, and tie its deliveries to the reference loop's.
"""

from __future__ import annotations

import json
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents import wire
from agents.bus import KeySpace
from agents.estimate import Estimate
from agents.scenario import load_scenario
from sim.network.channel import LinkChannel
from sim.network.fate import CORRUPTION_STREAM, edge_rng
from sim.network.lockstep import ClockTick, LockstepClock, Output
from sim.network.proxy import Proxy

ROOT = Path(__file__).resolve().parents[2]
EX2 = load_scenario(ROOT / "deploy" / "scenarios" / "ex2.toml")  # 0 -> 1 -> {2, 3}; 2, 3 -> 4; 3, 4 -> 5
KEYS = KeySpace("swarm", "sync")

DelayTicks = Callable[[str, int], int | None]
"""``delay(edge, sent_tick)``: the extra ticks a message waits, or None when it is lost."""


class Driver:
    """Plays the proxy around a ``LockstepClock``: routes each new estimate to the out-neighbours (the payload is
    (source, sent tick)) and keeps every clock each participant was given."""

    def __init__(self, total_ticks: int = 50, delay: DelayTicks = lambda edge, tick: 0,
                 awaited: tuple[str, ...] = ()) -> None:
        self.clock = LockstepClock.for_scenario(EX2, total_ticks, awaited)
        self.delay = delay
        self.clocks: dict[int, list[ClockTick]] = {n: [] for n in self.clock.participants}
        self.undeliverable = 0

    def take(self, outputs: list[Output]) -> None:
        for output in outputs:
            if isinstance(output, ClockTick):
                self.clocks[output.node].append(output)

    def join_all(self) -> None:
        for node in sorted(self.clock.participants):
            self.take(self.clock.join(node))

    def answer(self, node: int, tick: int) -> str:
        verdict = self.clock.accept(node, tick)
        if verdict == "new":
            for target in self.clock.out_nodes.get(node, []):
                edge = f"{node}-{target}"
                extra = self.delay(edge, tick)
                if extra is not None and not self.clock.enqueue(target, tick + 1 + extra, edge, (node, tick)):
                    self.undeliverable += 1
            self.take(self.clock.advance_from(node))
        return verdict

    def leave_out(self, nodes: set[int]) -> None:
        outputs, discarded = self.clock.leave_out(nodes)
        self.undeliverable += discarded
        self.take(outputs)

    def ticks(self, node: int) -> list[int]:
        return [c.tick for c in self.clocks[node]]

    def last(self, node: int) -> int:
        return self.clocks[node][-1].tick

    def answer_all_at(self, tick: int, nodes: tuple[int, ...]) -> None:
        for node in nodes:
            if self.last(node) == tick:
                self.answer(node, tick)


def test_a_clock_waits_for_the_participant_and_its_in_neighbours_only() -> None:
    d = Driver()
    d.join_all()
    assert all(d.ticks(n) == [0] for n in range(6))
    for node in (2, 4):
        d.answer(node, 0)
    assert d.ticks(4) == [0]  # its in-neighbour 3 has not answered
    assert d.ticks(2) == [0]  # nor has its in-neighbour 1
    d.answer(3, 0)
    assert d.ticks(4) == [0, 1] and d.ticks(5) == [0]  # 5 has not answered tick 0 itself
    assert {edge for edge, _ in d.clocks[4][1].deliveries} == {"2-4", "3-4"}  # their tick-0 estimates, inside
    d.answer(0, 0)
    assert d.ticks(0) == [0, 1] and d.ticks(2) == [0] and d.ticks(3) == [0]
    d.answer(1, 0)
    assert d.ticks(1) == [0, 1] and d.ticks(2) == [0, 1] and d.ticks(3) == [0, 1]
    assert d.clock.tick == 0  # 5 is still at tick 0: the slowest participant's tick


def test_the_window_bounds_how_far_the_leader_runs_ahead() -> None:
    d = Driver()
    d.join_all()
    window = d.clock.window_ticks
    assert window == 2 * EX2.timing.ticks_per_mpc  # two MPC periods
    for tick in range(3 * window):
        d.answer_all_at(tick, (0,))
    # The others are all at tick 0: the leader (no in-neighbour) stops at the window's edge.
    assert d.last(0) == window
    for node in range(1, 6):
        d.answer(node, 0)
    # Now all of them are at tick 1: the window moves by one, and so does the leader.
    assert d.clock.tick == 1 and d.last(0) == window + 1
    assert all(d.ticks(n) == [0, 1] for n in range(1, 6))


def test_a_participant_left_out_is_not_waited_for_and_rejoins_at_the_slowest_tick() -> None:
    d = Driver(total_ticks=200)
    d.join_all()
    window = d.clock.window_ticks
    for node in (0, 1, 2, 4, 5):
        d.answer(node, 0)
    assert d.ticks(4) == [0] and d.ticks(5) == [0]  # both wait for 3
    d.leave_out({3})
    assert d.ticks(4) == [0, 1] and d.ticks(5) == [0, 1]
    assert d.answer(3, 0) == "stale" and d.ticks(3) == [0]  # out of the tick set: its estimate is not taken
    # Meanwhile the others run on for longer than the window; what 1 sent 3 is not kept for it (a clock
    # carrying every delivery of a long absence would be refused as oversized).
    for tick in range(1, 3 * window):
        d.answer_all_at(tick, (0, 1, 2, 4, 5))
    assert d.undeliverable >= 2 * window
    # Its restart: a join puts it back at the slowest participant's tick, with nothing queued, and its
    # out-neighbours wait for it again from there.
    d.take(d.clock.join(3))
    rejoined = d.clock.tick
    assert rejoined > window and d.ticks(3) == [0, rejoined] and 3 in d.clock.active
    assert d.clocks[3][-1].deliveries == ()  # a fresh start
    ahead = {n: d.last(n) for n in (4, 5)}
    d.answer_all_at(rejoined, (0, 1, 2, 4, 5))
    assert {n: d.last(n) for n in (4, 5)} == ahead  # they wait for 3 again
    d.answer(3, rejoined)
    assert d.last(3) == rejoined + 1 and [e for e, _ in d.clocks[3][-1].deliveries] == ["1-3"]


def test_when_the_slowest_leaves_the_window_moves_even_if_nobody_waited_for_it() -> None:
    # 5 has no out-neighbour: leaving, it unblocks nobody directly, but it was the slowest.
    d = Driver(total_ticks=200)
    d.join_all()
    window = d.clock.window_ticks
    for tick in range(2 * window):
        d.answer_all_at(tick, (0, 1, 2, 3, 4))
    assert d.clock.tick == 0 and max(d.last(n) for n in range(5)) == window
    d.leave_out({5})
    # All of 0..4 had answered tick W: they move on, and so does the slowest.
    assert d.clock.tick == window + 1 and all(d.last(n) == window + 1 for n in range(5))


def test_tick_0_waits_for_the_awaited_tokens_too() -> None:
    # `swarm up` makes the proxy await the recorder: a fast run's first statuses would otherwise go unheard.
    d = Driver(awaited=("recorder",))
    d.join_all()
    assert all(d.ticks(n) == [] for n in range(6)) and not d.clock.started
    d.take(d.clock.token_up("launcher"))  # not awaited
    assert all(d.ticks(n) == [] for n in range(6))
    d.take(d.clock.token_up("recorder"))
    assert all(d.ticks(n) == [0] for n in range(6))


def _lossy_delay(edge: str, tick: int) -> int | None:
    """A deterministic stand-in for fates: a loss in 5, delays of 0..3 ticks, by edge and tick."""
    code = (tick * 7 + sum(map(ord, edge))) % 20
    return None if code % 5 == 0 else code % 4


def _drive_clock(seed: int) -> dict[int, list[ClockTick]]:
    d = Driver(total_ticks=30, delay=_lossy_delay)
    d.join_all()
    rng = random.Random(seed)
    answered = {n: -1 for n in d.clock.participants}
    while not d.clock.finished:
        pending = [n for n in sorted(d.clock.participants)
                   if not d.clocks[n][-1].end and d.last(n) > answered[n]]
        assert pending, "no participant has a clock to answer: the clocks deadlocked"
        node = rng.choice(pending)
        answered[node] = d.last(node)
        d.answer(node, answered[node])
    return d.clocks


def test_the_scheduler_gives_the_same_clocks_whatever_the_order_of_answers() -> None:
    runs = [_drive_clock(seed) for seed in (1, 2, 3)]
    for node, clocks in runs[0].items():
        assert [c.tick for c in clocks] == [*range(31), 30]  # every tick once, then the end
        assert any(c.deliveries for c in clocks) or node == 0  # the leader has no in-edge
        for other in runs[1:]:
            assert other[node] == clocks


# ------------------------------------------------------------------------------------- the whole proxy
class ClockBus:
    """Keeps every put; clocks are decoded per participant as they are put."""

    endpoint = "test"

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.clocks: dict[str, list[dict[str, Any]]] = {}

    def put(self, key: str, payload: bytes, express: bool = True) -> None:
        self.puts.append((key, payload))
        if key.endswith("/clock"):
            self.clocks.setdefault(key, []).append(wire.decode_map(payload, "clock"))

    def clocks_of(self, node: int) -> list[dict[str, Any]]:
        return self.clocks.get(KEYS.rx_clock(node), [])


def _estimate(node: int, tick: int) -> bytes:
    rn = EX2.leader_initial_state.shape[0]
    value = np.full(rn, node + tick / 100.0)
    return wire.encode_estimate(Estimate(node, tick * 0.02, value, np.eye(rn), value), 1, tick + 1, tick)


def drive_proxy(seed: int, duration_s: float, network: dict[str, Any] | None) -> tuple[Proxy, ClockBus]:
    """A lockstep proxy whose participants answer each clock, in an order drawn from ``seed``."""
    bus = ClockBus()
    proxy = Proxy(EX2, bus, KEYS, mode="lockstep", seed=3, duration_s=duration_s, epoch=0.0)  # type: ignore[arg-type]
    if network:
        reply = json.loads(proxy.handle_admin(json.dumps({"op": "set", **network}).encode()))
        assert reply["ok"], reply
    for node in sorted(proxy.participants):
        proxy.on_tx_lockstep(KEYS.tx(node), wire.encode_join(node, 1))
    rng = random.Random(seed)
    answered: dict[int, int] = {n: -1 for n in proxy.participants}
    while not proxy.finished.is_set():
        pending = [n for n in sorted(proxy.participants)
                   if not bus.clocks_of(n)[-1]["end"] and bus.clocks_of(n)[-1]["tick"] > answered[n]]
        assert pending, "no participant has a clock to answer: the clocks deadlocked"
        node = rng.choice(pending)
        answered[node] = bus.clocks_of(node)[-1]["tick"]
        proxy.on_tx_lockstep(KEYS.tx(node), _estimate(node, answered[node]))
    return proxy, bus


@pytest.mark.parametrize("network", [None, {"edge": "all", "drop": 0.3, "delay_ms": 30.0, "jitter_ms": 20.0,
                                            "duplicate": 0.2, "corrupt": 0.2}])
def test_what_each_participant_receives_does_not_depend_on_the_order_of_answers(network: dict | None) -> None:
    runs = [drive_proxy(seed, 0.4, network)[1] for seed in (1, 2, 3)]
    for node in range(6):
        ticks = [c["tick"] for c in runs[0].clocks_of(node)]
        assert ticks == [*range(21), 20]  # every tick once, then the end
        for other in runs[1:]:
            # Same clocks with the same deliveries (per source, in order); the map's order may differ.
            assert [(c["tick"], c["end"], c["rx"]) for c in other.clocks_of(node)] == \
                   [(c["tick"], c["end"], c["rx"]) for c in runs[0].clocks_of(node)]


def test_the_proxy_reports_its_status_as_the_slowest_enters_each_mpc_period() -> None:
    # 20 ticks, 10 per MPC period: the slowest enters periods 1 (tick 10) and 2 (tick 20), and each status is
    # the proxy's view at the tick before, as the run's log has it.
    proxy, bus = drive_proxy(1, 0.4, None)
    statuses = [wire.decode_map(p, "proxy") for k, p in bus.puts if k == KEYS.status("proxy")]
    assert [s["tick"] for s in statuses] == [9, 19] and proxy.tick == 20
    assert statuses[-1]["stats"]["received"] < proxy.stats.received  # a snapshot, not the final counters


# ------------------------------------------------------------------------------- lockstep = reference
@pytest.mark.parametrize("network", [
    {"drop": 0.2, "delay_ms": 30.0, "jitter_ms": 25.0, "duplicate": 0.2, "reorder": 0.2},
    {"delay_ms": 140.0},  # exactly 7 ticks, but 0.14 / 0.02 = 7.000000000000001: the rounding's edge case
])
def test_the_proxy_and_the_reference_channel_deliver_the_same_messages_at_the_same_ticks(network: dict) -> None:
    # The same edge, seed and fault through both paths: the proxy in lockstep (fates from its per-edge streams,
    # due ticks from its queues) and the reference loop's LinkChannel (sim/reference.py). If either built its
    # stream or rounded its delays its own way, the arrivals would differ: two independent streams agree on
    # whether each of 30 messages is dropped at p = 0.2 with probability 0.68^30 ~ 1e-5, jitter aside.
    proxy, bus = drive_proxy(1, 0.6, {"edge": "0-1", **network})
    assert _arrivals_at_1(bus) == _reference_arrivals(proxy, edge_rng(proxy.seed, EX2.edge("0-1")))
    assert len(_arrivals_at_1(bus)) > 10  # something arrived: not a vacuous equality


def test_the_tie_fails_when_the_reference_draws_from_another_stream() -> None:
    # The check above can fail: the same run with the channel's stream one purpose off differs.
    proxy, bus = drive_proxy(1, 0.6, {"edge": "0-1", "drop": 0.2, "delay_ms": 30.0, "jitter_ms": 25.0})
    other = edge_rng(proxy.seed, EX2.edge("0-1"), CORRUPTION_STREAM)
    assert _arrivals_at_1(bus) != _reference_arrivals(proxy, other)


def _arrivals_at_1(bus: ClockBus) -> list[tuple[int, int, float]]:
    """What the proxy delivered to follower 1 from the leader: (clock tick, sent tick, weight)."""
    out = []
    for clock in bus.clocks_of(1):
        for delivery in clock["rx"].get("0", []):
            rx = wire.decode_map(delivery, "rx")
            out.append((clock["tick"], wire.decode_map(rx["est"], "est")["tick"], rx["w"]))
    return out


def _reference_arrivals(proxy: Proxy, rng: np.random.Generator) -> list[tuple[int, int, float]]:
    """The same for the reference loop's channel of edge 0-1 (the proxy's own faults, so the same fault)."""
    step_s = EX2.timing.observer_step_s
    channel = LinkChannel(proxy.faults.edges["0-1"], proxy.seed, step_s)
    channel.rng = rng
    out = []
    for tick in range(proxy.total_ticks + 1):
        out += [(tick, sent, weight) for sent, weight in channel.deliver_due(tick)]
        channel.transmit(tick, tick * step_s, tick)  # the leader's tick-k estimate, sent in tick k
    return out
