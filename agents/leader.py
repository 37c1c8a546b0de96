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
    """The leader process: publish xi_0 and S_0 on tx/0 every tick (the proxy forwards them to pinned followers)."""
    import queue
    import time

    from agents import wire
    from agents.estimate import Estimate
    from agents.runtime import incarnation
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
        inbox = bus.subscribe_queue(keys.rx_clock(LEADER_ID))
        last_join, joined = 0.0, False
        while not stop.stopped:
            if not joined and time.monotonic() - last_join > 0.2:
                bus.put(keys.tx(LEADER_ID), wire.encode_join(LEADER_ID, inc))
                last_join = time.monotonic()
            try:
                _, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                clock = wire.decode_map(payload, "clock")
                tick = int(clock["tick"])
            except Exception:
                continue
            if clock.get("inc") != inc:
                continue  # not the proxy's answer to this process's join
            if clock.get("end"):
                stop.set("end of run")
                break
            joined = True
            seek(tick)
            publish(tick)
        return stop.reason
    tick = 0
    while not stop.stopped:
        t_s = tick * h
        if t_s > settings.duration_s + 1e-9:
            stop.set("end of run")
            break
        wait = settings.epoch + t_s - time.monotonic()
        if wait > 0 and stop.event.wait(wait):
            break
        seek(tick)
        publish(-1)
        tick = max(tick + 1, int((time.monotonic() - settings.epoch) / h))
    return stop.reason


def main(argv: list[str] | None = None) -> int:
    """`swarm leader`: the virtual leader process."""
    import argparse
    import logging
    import time

    from agents.bus import DEFAULT_ENDPOINT, Bus, KeySpace
    from agents.runtime import RunSettings, StopFlag

    p = argparse.ArgumentParser(prog="swarm leader", description="The virtual leader (node 0) of a swarm.")
    p.add_argument("--scenario", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--prefix", default="swarm")
    p.add_argument("--router", default=DEFAULT_ENDPOINT)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--epoch", type=float)
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s leader %(levelname)s %(message)s")
    log = logging.getLogger("swarm.leader")
    stop = StopFlag().install()
    settings = RunSettings(KeySpace(args.prefix, args.run), args.mode, args.duration,
                           args.epoch if args.epoch is not None else time.monotonic())
    with Bus(args.router) as bus:
        reason = run_leader(args.scenario, bus, settings, stop)
    log.info("leader stopping: %s", reason)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
