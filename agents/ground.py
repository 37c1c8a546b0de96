"""The ground under a UAV follower and the vertical lift-off from it (pure math, no I/O).

The paper's Example 2 has no ground: its followers start at z = 0 and follower 1 dips ~2 cm below it early on.
Real multirotors start on the ground, and the formation's first commands (Lemma 1's control, the MPC far from
the formation) ask for full tilt, e.g. u_F = +4 N at roll and pitch 0.5 rad. A vehicle on the ground cannot fly
that: on PX4 SIH it freezes tilted (its ground zeroes the body rates while the vertical thrust is below the
weight) and never lifts off; ArduCopter tips on its legs and breaks free late and violently (61 deg at lift-off,
seen); a real airframe tips over.

So a follower that starts on the ground first **lifts off vertically** (docs/paper-notes.md, "The ground"):
level (roll = pitch = yaw = 0), its thrust from a climb-rate loop, until it is ``clearance_m`` above the
take-off point; only then do the formation's commands apply (a vehicle that later comes near the ground is kept
off it by the altitude floor, ``agents.control.altitude_guard``, and the rules below). The climb-rate
loop asks for the vertical acceleration k_v (v_climb - v_z); the thrust that gives it level is
    F = m (g + k_v (v_climb - v_z) + k_d v_z - w_z)
(k_d the model's linear drag, w_z the disturbance estimate when there is one), clipped to the input box, so the
lift-off command is always admissible. At rest the wish is k_v v_climb = 2 m/s^2, more than the box's 4 N on
2.618 kg gives (1.53 m/s^2): the vehicle lifts at full thrust, level.

Near the ground the formation's commands are still watched (``hold_altitude_input``): Lemma 1's full tilt at
+4 N lifts 22.9 N of the 25.7 N weight, so a vehicle that has just lifted off sinks back under it (on real
PX4 SIH it touched down again and sat frozen tilted; the altitude floor brakes, but only after the autopilot's
delay and lag). Within ``LOW_ALTITUDE_BAND_M`` of the ground, a command that asks for more than the weight
(F = m g + u_F > m g) but tilts so far that its vertical thrust is below it gets roll and pitch scaled by one
common factor until the vertical thrust is the weight: it keeps its height while it moves,
and the scaled angles lie between the command's and zero, inside the box. And a vehicle found back on the
ground (within ``REST_M`` of it) with a tilted command lifts off level again.

The take-off point is where the *vehicle* says it is when it is armed on the ground, not the scenario's initial
state: a real autopilot's altitude at rest is off by -0.68 to +0.85 m (PX4 SIH's EKF) or +0.05 to +0.12 m
(ArduCopter, as its thrust unloads the legs), far beyond any contact tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.leader_core import LeaderTrajectory
from agents.models import UavTranslationalModel
from agents.scenario import AgentSpec, Scenario

CLEARANCE_M = 0.8
"""Height above the take-off point at which the formation's commands take over: above the 0.5 m within which a
tilt would catch a leg, with margin for the attitude lag (0.2 s at 1 m/s)."""

CLIMB_RATE_MPS = 1.0
"""v_climb, the lift-off's vertical speed: reached 0.8 m up in ~1 s, slow enough to stop within the box."""

CLIMB_GAIN_PER_S = 2.0
"""k_v, the climb-rate loop's gain [1/s]: a 0.5 s time constant, slower than any autopilot's thrust response."""


LOW_ALTITUDE_BAND_M = 2.0
"""Height above the ground within which a command may not trade height for tilt (``hold_altitude_input``)."""

REST_M = 0.1
"""Within this height of the ground (or below it) a vehicle is back on it (``FollowerCore``: the lift-off starts
again when its command tilts)."""

REST_CLIMB_MPS = 0.2
"""... unless it climbs faster than this (it is leaving the ground, not resting on it)."""

_BISECTION_STEPS = 50
"""Halvings of the tilt scale: 2^-50 of the command's tilt, far below any attitude loop's resolution."""


@dataclass(frozen=True)
class Ground:
    """A flat ground at the follower's take-off point (world z, up; the paper's frame), and how to leave it."""

    altitude_m: float
    """The take-off point's altitude."""
    clearance_m: float = CLEARANCE_M
    climb_rate_mps: float = CLIMB_RATE_MPS
    climb_gain_per_s: float = CLIMB_GAIN_PER_S

    def cleared(self, state: np.ndarray) -> bool:
        """Whether the follower (state [p; v], NWU) is ``clearance_m`` or more above the take-off point."""
        return float(state[2]) >= self.altitude_m + self.clearance_m

    def resting(self, state: np.ndarray) -> bool:
        """Whether the follower is back on the ground: within ``REST_M`` of the take-off point (or below it) and
        not climbing away from it."""
        return float(state[2]) <= self.altitude_m + REST_M and float(state[5]) < REST_CLIMB_MPS

    def low(self, state: np.ndarray) -> bool:
        """Whether the follower is within ``LOW_ALTITUDE_BAND_M`` of the ground (or below it)."""
        return float(state[2]) < self.altitude_m + LOW_ALTITUDE_BAND_M


def take_off_ground(spec: AgentSpec) -> Ground | None:
    """The ground under follower i at its scenario's initial altitude (a simulated world, where the vehicle
    starts exactly there); None for non-UAV models. A real vehicle's ground is its own: ``ground_at``."""
    return ground_at(spec, float(spec.initial_state[2]))


def ground_at(spec: AgentSpec, altitude_m: float | None) -> Ground | None:
    """The ground at the altitude the vehicle reported when armed on it; None (no lift-off) for non-UAV models
    or when the vehicle was not on the ground (``altitude_m`` None: it was found flying)."""
    if spec.model_name != "uav" or altitude_m is None or not np.isfinite(altitude_m):
        return None
    return Ground(float(altitude_m))


def slots_below_ground(scenario: Scenario, duration_s: float, step_s: float = 0.1) -> tuple[float, list[int]] | None:
    """When the formation first puts a UAV follower's slot, xi_0(t) + Delta_i (eq. 5), below its ground, over
    [0, ``duration_s``] every ``step_s`` (on the leader's tick grid), and whose; None if never. The ground is
    the scenario's initial altitude, where a simulated vehicle starts (a real one's is off by its estimator's
    error at rest). A vehicle is then held at its altitude floor, off formation (``agents.control``): Example
    2's leader descends below it from t = 64.2 s."""
    grounded = [(spec.id, float(spec.initial_state[2]), float(spec.displacement[2])) for spec in scenario.agents
                if spec.model_name == "uav"]
    if not grounded:
        return None
    trajectory = LeaderTrajectory.of(scenario)
    every = max(1, round(step_s / scenario.timing.observer_step_s))
    last = math.floor(duration_s / scenario.timing.observer_step_s + 1e-9)
    for tick in range(0, last + 1, every):
        t_s = tick * scenario.timing.observer_step_s
        leader_altitude = float(trajectory.at(t_s)[2])
        below = [agent for agent, ground, offset in grounded if leader_altitude + offset < ground - 1e-9]
        if below:
            return t_s, below
    return None


def lift_off_input(model: UavTranslationalModel, ground: Ground, state: np.ndarray,
                   disturbance: np.ndarray | None = None) -> np.ndarray:
    """The level, climbing command of the lift-off (module docstring), inside the input box.

    ``state`` = [p; v] (NWU); ``disturbance``: w (3,) of the offset-free control, or None.
    """
    vertical_speed = float(state[5])
    wanted_mps2 = ground.climb_gain_per_s * (ground.climb_rate_mps - vertical_speed)
    wanted_mps2 += model.linear_drag_per_s * vertical_speed  # the drag the thrust must beat (climbing: downward)
    if disturbance is not None:
        wanted_mps2 -= float(disturbance[2])
    u = np.zeros(model.input_dim)
    u[0] = model.mass_kg * wanted_mps2  # F - m g, level: u_F = m (k_v (v_climb - v_z) + k_d v_z - w_z)
    return model.saturate(u)


def hold_altitude_input(model: UavTranslationalModel, u: np.ndarray) -> np.ndarray | None:
    """The command with its tilt scaled so that its vertical thrust is the weight (module docstring), or None when
    ``u`` needs no change: it does not ask for more than the weight, or its vertical thrust already holds it.

    ``u`` = [u_F, phi, theta, psi]; only phi and theta are changed, by one common factor in [0, 1).
    """
    weight_n = model.mass_kg * model.gravity_mps2
    thrust_n = weight_n + float(u[0])
    if thrust_n <= weight_n:
        return None  # it asks to sink or hover: the altitude floor keeps it off the ground

    def vertical_thrust(scale: float) -> float:
        return thrust_n * math.cos(scale * float(u[1])) * math.cos(scale * float(u[2]))

    if vertical_thrust(1.0) >= weight_n:
        return None
    # The vertical thrust falls monotonically as the tilt grows (|angles| <= pi/2): bisect for the largest scale.
    holding, too_far = 0.0, 1.0
    for _ in range(_BISECTION_STEPS):
        middle = 0.5 * (holding + too_far)
        if vertical_thrust(middle) >= weight_n:
            holding = middle
        else:
            too_far = middle
    shaped = np.array(u, dtype=float)
    shaped[1] *= holding
    shaped[2] *= holding
    return shaped
