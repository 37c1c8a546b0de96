"""The in-process reference closed loop: leader, every follower's observers and MPC, the truth plants, faults.

It uses the distributed runtime's discrete-time scheme (docs/architecture.md, "Time"), so an ideal-network
lockstep run of the distributed swarm reproduces it:

  tick 0: every node publishes its initial estimate; every follower decides u_i(0) from x_i(0).
  tick k >= 1 (t = k h): each follower advances its observers from t - h to t holding what its in-neighbours
  sent in tick k - 1, stamped with the edge weight at t - h; each plant advances from t - h to t under its held
  input; at MPC instants (t a multiple of delta) each follower measures x_i(t) and decides u_i(t).

Network faults (loss, delay, outage) are applied per link through ``sim.network.LinkChannel`` where a scenario
has them, with neighbour values held between deliveries, as on the real network.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from agents.estimate import Estimate
from agents.follower_core import FollowerCore
from agents.ground import take_off_ground
from agents.leader_core import VirtualLeader
from agents.mpc import ControlDecision
from agents.observer import NeighbourEstimate
from agents.scenario import LEADER_ID, Scenario
from sim.network.channel import LinkChannel
from sim.network.faults import EdgeFaults, LinkFaults
from sim.results.runlog import RunLog
from sim.world.dynamics import Plant


@dataclass
class ReferenceResult:
    """What a reference run produced."""

    log: RunLog
    followers: list[FollowerCore] = field(default_factory=list)


ObserverStepper = Callable[[FollowerCore, list[NeighbourEstimate]], None]


class ClosedLoop:
    """The whole multi-agent system in one process, advanced one tick at a time (the scheme above).

    The one implementation of the reference loop: ``run_reference`` logs it; the resilience benchmark
    (``sim/resilience/engine.py``) drives it with its own link faults and hooks.

    Args:
        scenario: the validated scenario.
        seed: faults' seed.
        closed_loop: False runs the observers alone (no MPC, no plants): Theorem 1 on its own.
        edge_faults: per-edge faults to use instead of the scenario's (benchmarks sweep them).
        transmit: ``transmit(edge_name, message) -> message`` changes what goes onto an edge (e.g. a bias attack).
        observer_step: replaces ``FollowerCore.step_observer`` (a counterfactual integration scheme).
        ground: every UAV starts on a ground at its take-off height, and its follower lifts off from it
            (``agents.ground``), as in ``swarm up``; False is the paper's world, which has no ground.
    """

    def __init__(self, scenario: Scenario, *, seed: int, closed_loop: bool = True,
                 edge_faults: Mapping[str, EdgeFaults] | None = None,
                 transmit: Callable[[str, Estimate], Estimate] | None = None,
                 observer_step: ObserverStepper | None = None, ground: bool = False) -> None:
        self.scenario = scenario
        self.observer_step_s = scenario.timing.observer_step_s
        self.closed_loop = closed_loop
        self.faults = LinkFaults(scenario, seed)
        self.leader = VirtualLeader(scenario.leader_dynamics_matrix, scenario.leader_initial_state,
                                    self.observer_step_s)
        self.followers = [FollowerCore(scenario, a.id, observers_only=not closed_loop,
                                       ground=take_off_ground(a) if ground else None)
                          for a in scenario.agents]
        self.plants = [Plant.for_agent(a, ground=ground) for a in scenario.agents] if closed_loop else []
        self.channels = {name: LinkChannel(f, seed, self.observer_step_s)
                         for name, f in (edge_faults if edge_faults is not None else self.faults.edges).items()}
        self.in_edges = {f.id: [e.name for e in scenario.in_edges(f.id)] for f in self.followers}
        self.held: dict[str, tuple[Estimate, float]] = {}  # per edge: the last delivered message and its weight
        self.inputs = [np.zeros(a.input_lower.shape) for a in scenario.agents]
        self.decisions: list[ControlDecision | None] = [None] * len(self.followers)
        self.tick = 0
        self._transmit = transmit
        self._observer_step = observer_step

    @property
    def t_s(self) -> float:
        return self.tick * self.observer_step_s

    def start(self) -> None:
        """Tick 0: publish the initial estimates; decide u_i(0)."""
        self._publish()
        if self.closed_loop:
            self._control()

    def step(self) -> bool:
        """Advance one tick; returns whether it was an MPC instant (the followers decided)."""
        self.tick += 1
        for name, channel in self.channels.items():
            for message, weight in channel.deliver_due(self.tick):
                held = self.held.get(name)
                if held is None or message.stamp_s >= held[0].stamp_s:  # stale copies (reordering) are dropped
                    self.held[name] = (message, weight)
        now_s = (self.tick - 1) * self.observer_step_s
        for f in self.followers:
            neighbours = [f.neighbour(*self.held[name], now_s=now_s) for name in self.in_edges[f.id]
                          if name in self.held]
            if self._observer_step is None:
                f.step_observer(neighbours)
            else:
                self._observer_step(f, neighbours)
        for index, plant in enumerate(self.plants):
            plant.advance(self.inputs[index], self.observer_step_s)
        self.leader.advance()
        self._publish()
        mpc_instant = self.tick % self.scenario.timing.ticks_per_mpc == 0
        if self.closed_loop and mpc_instant:
            self._control()
        return mpc_instant

    def _publish(self) -> None:
        t = self.t_s
        messages = {LEADER_ID: self.leader.estimate()}  # stamped at its tick: t
        for f in self.followers:
            messages[f.id] = f.own_estimate(t)
        for name, channel in self.channels.items():
            message = messages[channel.edge.source]
            if self._transmit is not None:
                message = self._transmit(name, message)
            channel.transmit(message, t, self.tick)

    def _control(self) -> None:
        for index, f in enumerate(self.followers):
            decision = f.decide(self.plants[index].state)
            self.inputs[index] = decision.input
            self.decisions[index] = decision


def run_reference(
    scenario: Scenario,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    progress: Callable[[float], None] | None = None,
    closed_loop: bool = True,
    ground: bool = False,
) -> ReferenceResult:
    """Run the whole multi-agent system in one process and log it.

    Args:
        scenario: the validated scenario.
        seed: overrides the scenario's seed (faults).
        duration_s: overrides the scenario's duration.
        progress: called with the fraction done, now and then.
        closed_loop: False runs the observers alone (no MPC, no plants): Theorem 1 on its own.
        ground: the UAVs start on the ground, as in ``swarm up`` (``ClosedLoop``); the paper's world has none.
    """
    seed = scenario.seed if seed is None else seed
    h = scenario.timing.observer_step_s
    ticks = round((duration_s if duration_s is not None else scenario.timing.duration_s) / h)
    loop = ClosedLoop(scenario, seed=seed, closed_loop=closed_loop, ground=ground)
    log = RunLog(scenario, seed, mode="reference")

    def record() -> None:
        if not closed_loop:
            log.record_observers(loop.t_s, loop.followers, loop.leader.state, loop.faults)
            return
        for index, f in enumerate(loop.followers):
            decision = loop.decisions[index]
            assert decision is not None
            log.record(loop.t_s, f, loop.plants[index].state, loop.leader.state, decision, loop.faults, loop.held)

    loop.start()
    record()
    for k in range(1, ticks + 1):
        if loop.step():
            record()
        if progress is not None and k % 50 == 0:
            progress(k / ticks)
    if progress is not None:
        progress(1.0)
    return ReferenceResult(log, loop.followers)
