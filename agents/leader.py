"""The virtual leader (eq. 2): xi_0' = S_0 xi_0, and its process shell.

The leader's state at tick k is xi_0(k h) = exp(S_0 h)^k xi_0(0), computed by repeated multiplication with the
exact transition matrix so the reference simulation and the leader process produce the same numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.observer import expm


class VirtualLeader:
    """xi_0(t) on the tick grid t = k h."""

    def __init__(self, dynamics_matrix: np.ndarray, initial_state: np.ndarray, step_s: float) -> None:
        self.dynamics_matrix = np.asarray(dynamics_matrix, dtype=float)
        self._transition = expm(self.dynamics_matrix * step_s)
        self.tick = 0
        self.state = np.asarray(initial_state, dtype=float).copy()

    def advance(self) -> None:
        """Move to the next tick."""
        self.state = self._transition @ self.state
        self.tick += 1


def run_leader(scenario_path: str, bus: Any, settings: Any, stop: Any) -> str:
    """The leader process: publish xi_0 and S_0 on tx/0 every tick (the proxy forwards them to pinned followers).

    Realtime: it also reports its counters (``counters`` on status/0: late ticks, messages published) at every
    MPC instant and once at the end.
    """
    import math
    import os
    import time

    from agents import wire
    from agents.errors import WireError
    from agents.estimate import Estimate
    from agents.realtime import ticks_behind
    from agents.runtime import ClockDriven, incarnation, realtime_epoch
    from agents.scenario import LEADER_ID, load_scenario

    scenario = load_scenario(scenario_path)
    h = scenario.timing.observer_step_s
    leader = VirtualLeader(scenario.leader_dynamics_matrix, scenario.leader_initial_state, h)
    zeros = np.zeros_like(leader.state)
    keys = settings.keys
    inc, seq = incarnation(), 0
    bus.token(keys.alive(LEADER_ID))
    stop.in_setup = False

    def publish(tick: int) -> None:
        nonlocal seq
        seq += 1
        estimate = Estimate(LEADER_ID, leader.tick * h, leader.state, leader.dynamics_matrix, zeros)
        bus.put(keys.tx(LEADER_ID), wire.encode_estimate(estimate, inc, seq, tick))

    def seek(tick: int) -> None:
        while leader.tick < tick:
            leader.advance()

    if settings.mode == "lockstep":
        driver = ClockDriven(stop)

        def on_clock(_key: str, payload: bytes) -> None:
            try:
                clock = wire.decode_map(payload, "clock")
                tick = int(clock["tick"])
            except (WireError, KeyError, TypeError, ValueError):
                return
            if clock.get("inc") != inc:
                return  # not the proxy's answer to this process's join
            if clock.get("end"):
                stop.set("end of run")
                return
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
        body = {"agent": LEADER_ID, "t": t_s, "pid": os.getpid(), "final": final, "published": seq,
                "late_ticks": late_ticks}
        bus.put(keys.status(LEADER_ID), wire.encode_map("counters", body))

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


def main(argv: list[str] | None = None) -> int:
    """`swarm leader`: the virtual leader process."""
    import argparse
    import logging

    from agents.bus import DEFAULT_ENDPOINT, Bus, KeySpace
    from agents.errors import SwarmError
    from agents.runtime import EPOCH_HELP, RunSettings, StopFlag, epoch_argument, initial_epoch

    p = argparse.ArgumentParser(prog="swarm leader", description="The virtual leader (node 0) of a swarm.")
    p.add_argument("--scenario", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--prefix", default="swarm")
    p.add_argument("--router", default=DEFAULT_ENDPOINT)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--epoch", type=epoch_argument, help=EPOCH_HELP)
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s leader %(levelname)s %(message)s")
    log = logging.getLogger("swarm.leader")
    stop = StopFlag().install()
    settings = RunSettings(KeySpace(args.prefix, args.run), args.mode, args.duration, initial_epoch(args.epoch))
    try:
        with Bus(args.router) as bus:
            reason = run_leader(args.scenario, bus, settings, stop)
    except SwarmError as exc:  # e.g. --epoch launcher with no launcher: say so, no traceback
        log.error("leader: %s", exc)
        return 1
    log.info("leader stopping: %s", reason)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
