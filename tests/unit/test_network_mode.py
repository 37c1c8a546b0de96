"""Every process of a run must run in the same mode: the proxy refuses (and counts, and says once) a participant
started in the other one, instead of forwarding nothing while the follower flies without leader information."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from agents import wire
from agents.bus import KeySpace
from agents.estimate import Estimate
from agents.runtime import incarnation
from agents.scenario import Scenario
from sim.network.proxy import Proxy

KEYS = KeySpace("t", "mode")


class _Bus:
    endpoint = "test"

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes, express: bool = True) -> None:
        self.puts.append((key, payload))


def _estimate(scenario: Scenario, node: int, seq: int, tick: int) -> bytes:
    n = scenario.leader_initial_state.shape[0]
    return wire.encode_estimate(Estimate(node, 0.0, np.zeros(n), np.zeros((n, n)), np.zeros(n)), incarnation(), seq,
                                tick)


def _proxy(scenario: Scenario, mode: str) -> tuple[Proxy, _Bus]:
    bus = _Bus()
    proxy: Any = Proxy(scenario, bus, KEYS, mode=mode, seed=1, duration_s=2.0, epoch=0.0)  # type: ignore[arg-type]
    return proxy, bus


def test_a_realtime_proxy_refuses_lockstep_participants(ex1: Scenario) -> None:
    proxy, _ = _proxy(ex1, "realtime")
    proxy.on_tx_realtime(KEYS.tx(1), wire.encode_join(1, incarnation()))
    proxy.on_tx_realtime(KEYS.tx(2), _estimate(ex1, 2, 1, tick=5))
    assert proxy.stats.rejected == {"mode": 2} and proxy.stats.forwarded == 0
    proxy.on_tx_realtime(KEYS.tx(2), _estimate(ex1, 2, 2, tick=-1))  # the same node, now in the run's mode
    assert proxy.stats.received == 3 and proxy.stats.rejected == {"mode": 2}  # accepted, routed


def test_a_lockstep_proxy_refuses_realtime_estimates(ex1: Scenario) -> None:
    proxy, _ = _proxy(ex1, "lockstep")
    proxy.on_tx_lockstep(KEYS.tx(1), _estimate(ex1, 1, 1, tick=-1))
    assert proxy.stats.rejected == {"mode": 1}
    assert proxy._said == {(1, "mode")}


def test_a_realtime_proxy_ends_by_itself_after_the_run(ex1: Scenario) -> None:
    # A field run has no launcher to stop it: it ends REALTIME_END_GRACE_S after the run, not never.
    import time

    from sim.network.proxy import REALTIME_END_GRACE_S

    bus = _Bus()
    proxy: Any = Proxy(ex1, bus, KEYS, mode="realtime", seed=1, duration_s=2.0,  # type: ignore[arg-type]
                       epoch=time.monotonic() - 2.0 - REALTIME_END_GRACE_S - 0.5)
    started = time.monotonic()
    proxy._run_realtime()
    assert proxy.stop_reason == "end of run" and time.monotonic() - started < 1.0
    running: Any = Proxy(ex1, _Bus(), KEYS, mode="realtime", seed=1, duration_s=2.0,  # type: ignore[arg-type]
                         epoch=time.monotonic())
    threading.Timer(0.3, running.stop_event.set).start()
    started = time.monotonic()
    running._run_realtime()  # still in the run: only the stop ends it
    assert time.monotonic() - started >= 0.25
