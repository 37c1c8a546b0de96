"""The virtual leader's process (node 0): publishes xi_0 and S_0 on tx/0 every tick.

The math is ``agents.leader_core.VirtualLeader``; this is its shell, as ``agents.follower`` is the follower's.
Lockstep: one estimate per proxy clock; realtime: one per tick of the run's epoch, skipping ahead when late.
"""

from __future__ import annotations

import math
import os
import time

from agents import wire
from agents.bus import Bus
from agents.errors import WireError
from agents.leader_core import VirtualLeader
from agents.realtime import last_tick, ticks_behind
from agents.runtime import ClockDriven, RealtimeOrder, RunSettings, StopFlag, incarnation, realtime_epoch
from agents.scenario import LEADER_ID, Scenario


def run_leader(scenario: Scenario, bus: Bus, settings: RunSettings, stop: StopFlag) -> str:
    """The leader process: publish xi_0 and S_0 on tx/0 every tick (the proxy forwards them to pinned followers).

    Realtime: it also reports its counters (``counters`` on status/0: late ticks, messages published) at every
    MPC instant and once at the end.
    """
    h = scenario.timing.observer_step_s
    leader = VirtualLeader(scenario.leader_dynamics_matrix, scenario.leader_initial_state, h)
    keys = settings.keys
    inc, seq, published = incarnation(), 0, 0
    order = RealtimeOrder(h) if settings.mode == "realtime" else None  # realtime sequences follow time
    bus.token(keys.alive(LEADER_ID))
    stop.in_setup = False

    def publish(tick: int) -> None:
        nonlocal seq, published
        seq = seq + 1 if order is None else order.sequence(inc, seq)
        published += 1
        bus.put(keys.tx(LEADER_ID), wire.encode_estimate(leader.estimate(leader.tick * h), inc, seq, tick))

    def seek(tick: int) -> None:
        while leader.tick < tick:
            leader.advance()

    if settings.mode == "lockstep":
        driver = ClockDriven(stop)
        final_tick = last_tick(settings.duration_s, h)  # a clock beyond it would make seek() loop for ever

        def on_clock(_key: str, payload: bytes) -> None:
            try:
                clock = wire.decode_clock(payload, final_tick)
            except WireError:
                return
            if clock.incarnation != inc:
                return  # not the proxy's answer to this process's join
            if clock.end:
                stop.set("end of run")
                return
            tick = clock.tick
            driver.joined.set()
            seek(tick)
            publish(tick)

        bus.subscribe(keys.rx_clock(LEADER_ID), driver.callback(on_clock))
        return driver.serve(lambda: bus.put(keys.tx(LEADER_ID), wire.encode_join(LEADER_ID, inc)))
    epoch = realtime_epoch(settings, bus, stop)  # alive (ready): the launcher may now fix it
    if epoch is None:
        return stop.reason
    late_ticks = 0

    def report(t_s: float, final: bool = False) -> None:
        # The leader's status: its real-time counters (it has no decision to log).
        body = {"agent": LEADER_ID, "t": t_s, "pid": os.getpid(), "final": final, "published": published,
                "late_ticks": late_ticks}
        bus.put(keys.status(LEADER_ID), wire.encode_report("counters", wire.LEADER_COUNTER_FIELDS, body))

    tick = max(0, math.floor((time.monotonic() - epoch) / h))  # a restarted leader joins at the current tick
    t_s = tick * h
    while not stop.stopped:
        t_s = tick * h
        if t_s > settings.duration_s + 1e-9:
            stop.set("end of run")
            break
        wait = epoch + t_s - time.monotonic()
        if stop.sleep(wait):
            break
        seek(tick)
        publish(-1)
        if tick % scenario.timing.ticks_per_mpc == 0:
            report(t_s)
        tick += 1
        behind = ticks_behind(tick, time.monotonic() - epoch, h)
        if behind > 0:
            # Late: skip to now (xi_0 is exact at any tick), counted like a follower's late ticks.
            tick += behind
            late_ticks += behind
    report(min(t_s, settings.duration_s), final=True)
    return stop.reason
