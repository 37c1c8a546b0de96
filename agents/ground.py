"""The ground under a UAV follower: lift-off from it (pure math, no I/O).

The paper's Example 2 has no ground: its followers start at z = 0 and follower 1 dips ~2 cm below it early on.
Real multirotors start on the ground, and a vehicle resting there cannot follow a command whose vertical
thrust is below its weight: it stays where it is, whatever the command's tilt asks. Lemma 1's control (and the
MPC far from the formation) asks for full tilt, e.g. u_F = +4 N at roll and pitch 0.5 rad: vertical thrust
(m g + u_F) cos(phi) cos(theta) = 22.9 N, below Example 2's weight 25.7 N, so the vehicle sat on the ground
for ~9 s (formation error 17 m at t = 10 s) until the tilt eased.

The lift-off rule (docs/paper-notes.md, "The ground"): near the ground (at most ``contact_tolerance_m`` above
the take-off height), a command that asks for more thrust than the weight (F = m g + u_F > m g, i.e. it wants
to climb) but tilts so far that its vertical part would not lift the vehicle gets its roll and pitch scaled
down by one common factor, so that the vertical thrust is ``(1 + lift_margin) m g`` (or F, when F is smaller).
The thrust and the yaw are kept; the scaled angles lie between the command's and zero, so inside the input box
whenever the box contains zero attitude (it does in every scenario: the hover must be an admissible input).
A command that does not ask to climb (F <= m g) is kept: the vehicle rests, as asked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.models import UavTranslationalModel
from agents.scenario import AgentSpec

CONTACT_TOLERANCE_M = 0.05
"""Height above the take-off height within which a follower counts as on (or at) the ground: larger than a
real autopilot's position noise on the ground (a few cm), small against any formation displacement."""

LIFT_MARGIN = 0.05
"""Vertical thrust of a lifting command, as a fraction above the weight: 5 % lifts at 0.49 m/s^2."""

_BISECTION_STEPS = 50
"""Halvings of the tilt scale: 2^-50 of the command's tilt, far below any attitude loop's resolution."""


@dataclass(frozen=True)
class Ground:
    """A flat ground at the follower's take-off height (world z, up; the paper's frame)."""

    altitude_m: float
    contact_tolerance_m: float = CONTACT_TOLERANCE_M
    lift_margin: float = LIFT_MARGIN

    def near(self, state: np.ndarray) -> bool:
        """Whether the follower is on the ground or within ``contact_tolerance_m`` of it (state [p; v], NWU)."""
        return float(state[2]) <= self.altitude_m + self.contact_tolerance_m


def take_off_ground(spec: AgentSpec) -> Ground | None:
    """The ground under follower i: at its initial altitude (it starts on the ground); None for non-UAV models."""
    return Ground(float(spec.initial_state[2])) if spec.model_name == "uav" else None


def lift_off_input(model: UavTranslationalModel, ground: Ground, state: np.ndarray,
                   u: np.ndarray) -> np.ndarray | None:
    """The command with its tilt scaled so it lifts off (module docstring), or None when ``u`` needs no change.

    ``u`` = [u_F, phi, theta, psi]; only phi and theta are changed, by one common factor in [0, 1).
    """
    if not ground.near(state):
        return None
    weight_n = model.mass_kg * model.gravity_mps2
    thrust_n = weight_n + float(u[0])
    if thrust_n <= weight_n:
        return None  # it does not ask to climb: resting is what it asks for

    def vertical_thrust(scale: float) -> float:
        return thrust_n * math.cos(scale * float(u[1])) * math.cos(scale * float(u[2]))

    wanted_n = min((1.0 + ground.lift_margin) * weight_n, thrust_n)
    if vertical_thrust(1.0) >= wanted_n:
        return None
    # The vertical thrust falls monotonically as the tilt grows (|angles| <= pi/2): bisect for the largest scale.
    lifting, too_far = 0.0, 1.0
    for _ in range(_BISECTION_STEPS):
        middle = 0.5 * (lifting + too_far)
        if vertical_thrust(middle) >= wanted_n:
            lifting = middle
        else:
            too_far = middle
    shaped = np.array(u, dtype=float)
    shaped[1] *= lifting
    shaped[2] *= lifting
    return shaped
