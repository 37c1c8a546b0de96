"""The in-process reference closed loop: leader, every follower's observers and MPC, the truth plants, faults.

It uses the distributed runtime's discrete-time scheme (DESIGN section 3), so an ideal-network lockstep run of the
distributed swarm reproduces it:

  tick 0: every node publishes its initial estimate; every follower decides u_i(0) from x_i(0).
  tick k >= 1 (t = k h): each follower advances its observers from t - h to t holding what its in-neighbours
  sent in tick k - 1, stamped with the edge weight at t - h; each plant advances from t - h to t under its held
  input; at MPC instants (t a multiple of delta) each follower measures x_i(t) and decides u_i(t).

Network faults (loss, delay, outage) are applied per link through ``sim.network.LinkChannel`` where a scenario
has them, with neighbour values held between deliveries, as on the real network.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agents.estimate import Estimate
from agents.follower_core import FollowerCore
from agents.leader import VirtualLeader
from agents.scenario import LEADER_ID, Scenario
from sim.dynamics import Plant
from sim.faults import LinkFaults
from sim.network import LinkChannel
from sim.report import RunLog


@dataclass
class ReferenceResult:
    """What a reference run produced."""

    log: RunLog
    followers: list[FollowerCore] = field(default_factory=list)


def run_reference(
    scenario: Scenario,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    progress: Callable[[float], None] | None = None,
    closed_loop: bool = True,
) -> ReferenceResult:
    """Run the whole multi-agent system in one process.

    Args:
        scenario: the validated scenario.
        seed: overrides the scenario's seed (faults).
        duration_s: overrides the scenario's duration.
        progress: called with the fraction done, now and then.
        closed_loop: False runs the observers alone (no MPC, no plants): Theorem 1 on its own.
    """
    seed = scenario.seed if seed is None else seed
    timing = scenario.timing
    h = timing.observer_step_s
    ticks = round((duration_s if duration_s is not None else timing.duration_s) / h)
    faults = LinkFaults(scenario, seed)
    leader = VirtualLeader(scenario.leader_dynamics_matrix, scenario.leader_initial_state, h)
    followers = [FollowerCore(scenario, a.id, mpc=None if closed_loop else _NoMpc()) for a in scenario.agents]
    plants = [Plant.for_agent(a) for a in scenario.agents] if closed_loop else []
    channels = {name: LinkChannel(edge_faults, seed, h) for name, edge_faults in faults.edges.items()}
    held: dict[str, tuple[Estimate, float]] = {}  # per edge: the last delivered message and its weight
    log = RunLog(scenario, seed, mode="reference")
    inputs = [np.zeros(a.input_lower.shape) for a in scenario.agents]

    def publish(k: int) -> None:
        t = k * h
        messages = {LEADER_ID: Estimate(LEADER_ID, t, leader.state, leader.dynamics_matrix,
                                        np.zeros_like(leader.state))}
        for f in followers:
            messages[f.id] = f.own_estimate(t)
        for channel in channels.values():
            channel.transmit(messages[channel.edge.source], t, k)

    def control(k: int) -> None:
        t = k * h
        for index, f in enumerate(followers):
            decision = f.decide(plants[index].state)
            inputs[index] = decision.input
            log.record(t, f, plants[index].state, leader.state, decision, faults, held)

    publish(0)
    if closed_loop:
        control(0)
    else:
        log.record_observers(0.0, followers, leader.state, faults)
    for k in range(1, ticks + 1):
        for name, channel in channels.items():
            for message, weight in channel.deliver_due(k):
                held[name] = (message, weight)
        for f in followers:
            neighbours = [
                f.neighbour(*held[e.name], now_s=(k - 1) * h) for e in scenario.in_edges(f.id) if e.name in held
            ]
            f.step_observer(neighbours)
        for index, plant in enumerate(plants):
            plant.advance(inputs[index], h)
        leader.advance()
        publish(k)
        if closed_loop and k % timing.ticks_per_mpc == 0:
            control(k)
        elif not closed_loop and k % timing.ticks_per_mpc == 0:
            log.record_observers(k * h, followers, leader.state, faults)
        if progress is not None and k % 50 == 0:
            progress(k / ticks)
    if progress is not None:
        progress(1.0)
    return ReferenceResult(log, followers)


class _NoMpc:
    """Stands in for the MPC when only the observers run (nothing is ever asked of it)."""
