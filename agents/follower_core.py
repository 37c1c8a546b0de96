"""One follower's local control system (Fig. 1): its observers and its MPC, with no I/O.

The reference simulation (``sim/world/reference.py``) and the follower process (``agents/follower.py``) both drive
this class, so the distributed run computes exactly what the reference computes. It knows only what the paper
lets follower i know: its own state, its in-neighbours' messages, and, if pinned, the leader's messages and its
own displacement Delta_i; otherwise the relative displacements Delta_ij to its in-neighbours. Beyond the paper, it
checks what its in-neighbours send against the scenario and leaves a liar out (``agents.insider``).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from agents.estimate import Estimate
from agents.ground import Ground, hold_altitude_input, lift_off_input
from agents.insider import InsiderMonitor, resilient_neighbours
from agents.models import UavTranslationalModel
from agents.mpc import ControlDecision, FormationMpc
from agents.observer import NeighbourEstimate, ObserverState, leader_prediction, message_age_s, observer_step
from agents.scenario import LEADER_ID, Scenario
from agents.state_prediction import TimedState, predicted_state
from agents.tracking import DisturbanceTracker, from_options

RESTING_TILT_RAD = 0.05
"""On the ground, a command tilted more than this (3 deg) starts the lift-off again: a vehicle resting on its legs
cannot fly a tilt (PX4 SIH freezes tilted; a real airframe tips)."""

LONG_STEP_SUBSTEPS = 4
"""Substeps of an observer step longer than h (``FollowerCore.step_observer``): its work stays bounded."""

log = logging.getLogger(__name__)


class FollowerCore:
    """Observers (eqs. 9-15) and MPC (problem 16) of follower i.

    ``ground``: the ground the follower starts on (``agents.ground``); None is the paper's world, which has none.
    A follower process learns its ground only when its vehicle is armed (``set_ground``: where the vehicle says
    it is). With a ground, the follower first lifts off vertically to ``Ground.clearance_m`` above it
    (``lift_off_input``: level, climbing) before the formation's commands apply, and the disturbance estimate
    learns nothing meanwhile (the contact force is not a disturbance of the flight model). The ground is also the
    altitude floor (``agents.control.altitude_guard``) unless the scenario sets ``[mpc] min_altitude_m``.
    """

    def __init__(self, scenario: Scenario, agent_id: int, *, mpc: FormationMpc | None = None,
                 ground: Ground | None = None, observers_only: bool = False,
                 time_budget_s: float | None = None) -> None:
        """``mpc``: a prebuilt MPC (default: built from the scenario, with ``time_budget_s``: see
        ``FormationMpc``); ``observers_only``: no MPC at all (the observers alone, e.g. the observer-only
        reference run): ``decide`` is then an error."""
        self.scenario = scenario
        self.id = agent_id
        self.spec = scenario.agent(agent_id)
        self.state_dim = self.spec.initial_state.shape[0]
        self.in_sources = tuple(e.source for e in scenario.in_edges(agent_id))
        # Delta_i if pinned, Delta_ij = Delta_i - Delta_j per follower in-neighbour: all i may know.
        self._relative_displacement = {
            j: (self.spec.displacement if j == LEADER_ID else self.spec.displacement - scenario.agent(j).displacement)
            for j in self.in_sources
        }
        self.observer = ObserverState.initial(
            self.state_dim, self.spec.initial_dynamics_gain, self.spec.initial_displacement_gain
        )
        self.observer_step_s = scenario.timing.observer_step_s
        self.insider = InsiderMonitor(scenario, agent_id)
        """The checks of the in-neighbours' messages and who is no longer trusted (``agents.insider``)."""
        self.holding = False
        """The last observer step had no trusted in-neighbour left (the safe hold, ``agents.insider``)."""
        self.observer_guards = 0
        """Observer steps whose result was not finite and was discarded (the estimates held instead)."""
        self.time_s = 0.0
        """The observers' time: the sum of their steps (t_k at an MPC instant, in both drivers)."""
        tracking = from_options(scenario.mpc)
        self.tracker = DisturbanceTracker(self.spec.model(), tracking, scenario.timing.mpc_period_s) \
            if tracking.active else None
        """Offset-free control and setpoint delay compensation (``agents.tracking``), when the scenario asks."""
        model = self._model = self.spec.model()
        self.position_dim = model.output_dim
        """n: x_{i,1}, the follower's position (the first n entries of x_i)."""
        self._uav_model = model if isinstance(model, UavTranslationalModel) else None
        self._mpc = mpc if mpc is not None or observers_only else FormationMpc(
            self.spec, scenario.timing, scenario.mpc, min_altitude_m=scenario.mpc.min_altitude_m,
            time_budget_s=time_budget_s)
        self.ground: Ground | None = None
        self.lifting = False
        """Lifting off: from a ground until ``Ground.clearance_m`` above it (again if it is back on the ground)."""
        self.lift_offs = 0
        """MPC instants whose input was the lift-off's, or shaped near the ground not to sink."""
        self._was_lifting = False  # at the previous MPC instant: its disturbance sample spans the lift-off
        self.set_ground(ground)

    def set_ground(self, ground: Ground | None) -> None:
        """The ground the follower starts on (before its first decision): it lifts off from there, and it is the
        altitude floor unless the scenario sets one. None: no ground (the paper's world, or a vehicle found
        flying), so no lift-off, and no floor but the scenario's."""
        self.ground = ground if self._uav_model is not None else None
        self.lifting = self.ground is not None
        floor_m = self.scenario.mpc.min_altitude_m
        if floor_m is None and self.ground is not None:
            # A vehicle that starts on a ground must never meet it at speed: the floor is the ground itself,
            # unless the scenario sets its own ([mpc] min_altitude_m; docs/paper-notes.md, "The ground").
            floor_m = self.ground.altitude_m
        if self._mpc is not None:
            self._mpc.min_altitude_m = floor_m

    @property
    def mpc(self) -> FormationMpc:
        """Problem (16) of this follower; RuntimeError for an observers-only core."""
        if self._mpc is None:
            raise RuntimeError(f"follower {self.id} runs its observers only: it has no MPC")
        return self._mpc

    def own_estimate(self, stamp_s: float) -> Estimate:
        """The message this follower sends on tx/<i>."""
        o = self.observer
        return Estimate(self.id, stamp_s, o.leader_state_estimate, o.dynamics_matrix_estimate, o.displacement_estimate)

    def neighbour(self, message: Estimate, weight: float, now_s: float, stamped_s: float | None = None, *,
                  max_lead_s: float = math.inf) -> NeighbourEstimate:
        """Turn a received message and its edge weight into the observer's held neighbour value (its age from
        ``stamped_s``, the router's timestamp when there is one: ``agents.observer.message_age_s``)."""
        if message.source == LEADER_ID:
            target = self._relative_displacement[LEADER_ID]  # b_i (Delta_hat_i - Delta_i)
        else:
            target = message.displacement_estimate + self._relative_displacement[message.source]
        age_s = message_age_s(now_s, message.stamp_s, stamped_s, max_lead_s=max_lead_s)
        detection = self.insider.check(message, now_s)
        if detection is not None:  # reported by the process in its status (``InsiderMonitor.counts``)
            log.warning("INSIDER: follower %d: %s", self.id, detection.text())
        return NeighbourEstimate(weight, message.leader_state_estimate, message.dynamics_matrix_estimate, target,
                                 age_s=age_s, source=message.source)

    def _trusted(self, neighbours: list[NeighbourEstimate]) -> list[NeighbourEstimate]:
        """The neighbour values the observers use: distrusted ones left out, the rest W-MSR-trimmed with what
        is left of F (a detected liar uses one up); no trusted one left is the safe hold (``agents.insider``)."""
        if not self.insider.distrusted and self.scenario.insider.trimmed_neighbours == 0:
            return neighbours  # the paper's sums, untouched
        kept = self.insider.leave_out(neighbours)
        self.holding = bool(neighbours) and not kept
        most = self.scenario.insider.trimmed_neighbours - len(self.insider.distrusted)
        return resilient_neighbours(self.observer, kept, most, self.scenario.observer.delay_compensation)

    def step_observer(self, neighbours: list[NeighbourEstimate], step_s: float | None = None) -> None:
        """Advance the observers by h (or by ``step_s``) with the given held neighbour values.

        The default step h is the nominal scheme, bit for bit what the reference computes. A longer step (a late
        realtime loop covering missed time at once) takes at most ``LONG_STEP_SUBSTEPS`` substeps (bounded work)
        of at most h where it can, and integrates the leader-state estimate exactly with S_hat held
        (``observer_step(exact_leader_state=True)``): RK4 is not stable for long substeps, this is for any.
        Beyond ``LONG_STEP_SUBSTEPS`` h the substeps are longer than h: stable, but less accurate (the adaptive
        gains' midpoint rule overestimates their growth over long substeps).
        """
        length, substeps, long = self.observer_step_s, self.scenario.observer.substeps, False
        if step_s is not None and step_s != self.observer_step_s:
            length, long = step_s, True
            substeps *= max(1, min(LONG_STEP_SUBSTEPS, math.ceil(step_s / self.observer_step_s - 1e-9)))
        stepped = observer_step(
            self.observer, self._trusted(neighbours), self.spec.leader_state_gain, length,
            substeps=substeps,
            delay_compensation=self.scenario.observer.delay_compensation,
            adaptive_gains=self.scenario.observer.adaptive_gains,
            exact_leader_state=long,
        )
        self.time_s += length
        if self.holding:
            stepped = self.insider.held_state(stepped, self.time_s)
        if stepped.is_finite():
            self.observer = stepped
        else:
            # Only values nothing genuine produces get here (received values are bounded first): keep the
            # estimates as they were rather than hand NaN to the MPC, and count it.
            self.observer_guards += 1

    def state_at(self, sample: TimedState, at_s: float | None) -> np.ndarray | None:
        """x_i at the MPC instant ``at_s`` (this host's monotonic time) from the link's sample, moved there with
        this follower's own model under the command the link streams (``agents.state_prediction``); None if the
        sample is too far from it."""
        return predicted_state(sample, at_s, self._model.highest_derivative, order=self._model.order)

    def decide(self, state: np.ndarray) -> ControlDecision:
        """The MPC decision at an MPC instant from the measured state x_i (the lift-off's input while lifting)."""
        o = self.observer
        if self.ground is not None and self.lifting and self.ground.cleared(state):
            self.lifting = False  # the formation's commands from now on
        lifting = self.lifting
        if self.tracker is None:
            decision = self.mpc.decide(state, o.leader_state_estimate, o.dynamics_matrix_estimate,
                                       o.displacement_estimate)
            return self._lift_off(state, decision, None) if lifting else self._near_ground(state, decision)
        # The sample spans the last period: a lift-off at either end of it (ground contact) explains the motion.
        plan = self.tracker.plan(self.time_s, state, sample_disturbance=not (lifting or self._was_lifting))
        self._was_lifting = lifting
        leader = o.leader_state_estimate if plan.lead_s <= 0.0 else \
            leader_prediction(o.dynamics_matrix_estimate, o.leader_state_estimate, plan.lead_s, 2)[1]  # (16d)
        decision = self.mpc.decide(plan.state, leader, o.dynamics_matrix_estimate, o.displacement_estimate,
                                   disturbance=plan.disturbance)
        decision = self._lift_off(state, decision, plan.disturbance) if lifting else \
            self._near_ground(state, decision)
        self.tracker.sent(self.time_s, decision.input)  # what is sent, lift-off included, is what will act
        return decision

    def _near_ground(self, state: np.ndarray, decision: ControlDecision) -> ControlDecision:
        """Within the low-altitude band, the decision's tilt scaled so it does not sink (``hold_altitude_input``);
        back on the ground with a tilted command (which would leave it there, or tip it), the lift-off again."""
        if self.ground is None or self._uav_model is None or not self.ground.low(state):
            return decision
        if self.ground.resting(state) and float(np.max(np.abs(decision.input[1:3]))) > RESTING_TILT_RAD:
            self.lifting = True  # a level hover at the ground (a formation down there) is left alone
            return self._lift_off(state, decision, None)
        shaped = hold_altitude_input(self._uav_model, decision.input)
        if shaped is None:
            return decision
        self.lift_offs += 1
        return dataclasses.replace(decision, input=shaped, lift_off=True)

    def _lift_off(self, state: np.ndarray, decision: ControlDecision,
                  disturbance: np.ndarray | None) -> ControlDecision:
        """The decision with the lift-off's level, climbing input in place of the formation's."""
        assert self.ground is not None and self._uav_model is not None
        self.lift_offs += 1
        return dataclasses.replace(decision, input=lift_off_input(self._uav_model, self.ground, state, disturbance),
                                   lift_off=True)
