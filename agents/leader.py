"""The virtual leader's process (node 0): publishes xi_0 and S_0 on tx/0 every tick.

The math is ``agents.leader_core.VirtualLeader``; this is its shell, as ``agents.follower`` is the follower's.
Lockstep: one estimate per proxy clock; realtime: one per tick of the run's epoch, skipping ahead when late
(both from ``agents.participant``).
"""

from __future__ import annotations

import os

from agents import wire
from agents.bus import BusPort
from agents.kinds import Mode
from agents.leader_core import VirtualLeader
from agents.participant import LockstepParticipant, RealtimeTicker
from agents.runtime import RealtimeOrder, RunSettings, StopFlag, incarnation, realtime_epoch
from agents.scenario import LEADER_ID, Scenario


def run_leader(scenario: Scenario, bus: BusPort, settings: RunSettings, stop: StopFlag) -> str:
    """The leader process: publish xi_0 and S_0 on tx/0 every tick (the proxy forwards them to pinned followers).

    Its time is the participant skeleton's (``agents.participant``): the proxy's clock in lockstep, the tick grid
    of the run's epoch in realtime. Realtime: it also reports its counters (``counters`` on status/0: late ticks,
    messages published) at every MPC instant and once at the end.
    """
    h = scenario.timing.observer_step_s
    leader = VirtualLeader(scenario.leader_dynamics_matrix, scenario.leader_initial_state, h)
    keys = settings.keys
    inc, seq, published = incarnation(), 0, 0
    order = RealtimeOrder(h) if settings.mode == Mode.REALTIME else None  # realtime sequences follow time
    bus.token(keys.alive(LEADER_ID))
    stop.in_setup = False

    def publish(tick: int) -> None:
        nonlocal seq, published
        seq = seq + 1 if order is None else order.sequence(inc, seq)
        published += 1
        bus.put(keys.tx(LEADER_ID), wire.encode_estimate(leader.estimate(), inc, seq, tick))

    if settings.mode == Mode.LOCKSTEP:
        participant = LockstepParticipant(bus, settings, LEADER_ID, inc, h, stop)

        def on_tick(tick: int, _first: bool) -> None:
            leader.seek(tick)  # xi_0 is exact at any tick: a (re)joining leader starts where the clock is
            publish(tick)

        return participant.run(on_tick)
    epoch = realtime_epoch(settings, bus, stop)  # alive (ready): the launcher may now fix it
    if epoch is None:
        return stop.reason
    ticker = RealtimeTicker(epoch, h, settings.duration_s, stop)  # a restarted leader joins at the current tick

    def report(t_s: float, final: bool = False) -> None:
        # The leader's status: its real-time counters (it has no decision to log).
        body = {"agent": LEADER_ID, "t": t_s, "pid": os.getpid(), "final": final, "published": published,
                "late_ticks": ticker.late_ticks}
        bus.put(keys.status(LEADER_ID), wire.encode_report("counters", wire.LEADER_COUNTER_FIELDS, body))

    for tick in ticker:
        leader.seek(tick)  # late ticks are skipped: xi_0 is exact at any tick
        publish(-1)
        if tick % scenario.timing.ticks_per_mpc == 0:
            report(ticker.t_s)
    report(min(ticker.t_s, settings.duration_s), final=True)
    return stop.reason
