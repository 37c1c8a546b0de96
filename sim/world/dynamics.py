"""Truth models of the followers, apart from the agents' prediction models on purpose.

The MPC plans with ``agents.models``; the world integrates these. They agree in the nominal case (a test
checks it), but a mismatch between the two stays visible instead of cancelling out.

Integration: Example 1's followers by classical RK4 with steps of at most ``max_step_s`` under the held input;
the UAV exactly, since with a held attitude and thrust its acceleration is constant between input changes.

Ground: a UAV plant may have a flat ground at its take-off height (``ground_altitude_m``), with the simulated
vehicle's contact rule (``sim.vehicle.physics.constant_acceleration_motion``: it rests while its net vertical
acceleration points down, stops at an impact, lifts off when the net acceleration points up). The paper's
Example 2 has none (``swarm reproduce``); every vehicle of ``swarm up`` has one, in every mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.scenario import AgentSpec
from sim.vehicle.physics import constant_acceleration_motion

_NWU_NED_SIGNS = np.array([1.0, -1.0, -1.0])
"""NWU -> NED (its own inverse): the contact rule is written in NED."""


def _ex1_follower1(x: np.ndarray, u: float) -> np.ndarray:
    return np.array([x[1], x[2], x[0] * x[1] + x[2] - x[0] ** 3 + u])


def _ex1_follower2(x: np.ndarray, u: float) -> np.ndarray:
    return np.array([x[1], x[2], x[0] * math.sin(x[1]) + math.cos(x[2]) ** 2 + u])


def _ex1_follower3(x: np.ndarray, u: float) -> np.ndarray:
    return np.array([x[1], x[2], -0.5 * (x[0] + x[1] - 1.0) ** 2 * (x[2] - 1.0) + u])


_EX1 = {"ex1_follower1": _ex1_follower1, "ex1_follower2": _ex1_follower2, "ex1_follower3": _ex1_follower3}


@dataclass
class Plant:
    """A follower's true state, advanced under a held input (sample and hold, eq. 18)."""

    model_name: str
    state: np.ndarray
    mass_kg: float = 2.618
    gravity_mps2: float = 9.81
    max_step_s: float = 0.01
    ground_altitude_m: float | None = None
    """World z (up) of a flat ground under a UAV; None: no ground (the paper's world)."""

    @staticmethod
    def for_agent(spec: AgentSpec, *, ground: bool = False) -> Plant:
        """The truth plant of follower i at its initial state; ``ground``: a UAV starts on the ground there."""
        # The scenario gives a UAV its mass and gravity (Example 2's unless set); other models have none.
        ground_altitude_m = float(spec.initial_state[2]) if ground and spec.model_name == "uav" else None
        return Plant(spec.model_name, spec.initial_state.astype(float).copy(),
                     **{k: float(v) for k, v in spec.model_params.items() if k in ("mass_kg", "gravity_mps2")},
                     ground_altitude_m=ground_altitude_m)

    def advance(self, u: np.ndarray, duration_s: float) -> None:
        """Integrate over duration_s with u held."""
        if duration_s <= 0.0:
            return
        if self.model_name == "uav":
            acceleration = self.uav_acceleration(u)
            position, velocity = self.state[:3], self.state[3:]
            if self.ground_altitude_m is None:
                self.state = np.concatenate([
                    position + velocity * duration_s + 0.5 * acceleration * duration_s**2,  # exact for constant a
                    velocity + acceleration * duration_s,
                ])
                return
            position_ned, velocity_ned, _ = constant_acceleration_motion(
                position * _NWU_NED_SIGNS, velocity * _NWU_NED_SIGNS, acceleration * _NWU_NED_SIGNS, duration_s,
                -self.ground_altitude_m)
            self.state = np.concatenate([position_ned * _NWU_NED_SIGNS, velocity_ned * _NWU_NED_SIGNS])
            return
        rhs = _EX1[self.model_name]
        steps = max(1, math.ceil(duration_s / self.max_step_s - 1e-9))
        tau = duration_s / steps
        x, u0 = self.state, float(u[0])
        for _ in range(steps):
            k1 = rhs(x, u0)
            k2 = rhs(x + 0.5 * tau * k1, u0)
            k3 = rhs(x + 0.5 * tau * k2, u0)
            k4 = rhs(x + tau * k3, u0)
            x = x + (tau / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        self.state = x

    def uav_acceleration(self, u: np.ndarray) -> np.ndarray:
        """v' = -g e3 + (m g + u_F) / m * (body z axis), NWU world frame, ZYX Euler angles (phi, theta, psi)."""
        thrust_n = float(u[0]) + self.mass_kg * self.gravity_mps2
        phi, theta, psi = float(u[1]), float(u[2]), float(u[3])
        rotation = _rot_z(psi) @ _rot_y(theta) @ _rot_x(phi)
        return rotation[:, 2] * (thrust_n / self.mass_kg) - np.array([0.0, 0.0, self.gravity_mps2])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
