"""The port between a follower and its vehicle.

A follower talks to its vehicle only through this protocol. Two implementations exist: the MAVLink bridge
(`bridge.link.MavlinkVehicleLink`, real or simulated autopilot) and the in-process plant of `sim/` (used for
Example 1's numerical followers, which have no vehicle). States and inputs are in the paper's frame and units:
the state is x_i = [x_{i,1}; ...; x_{i,r}] (r*n,) as in eq. (1); the input is u_i (m,) in the model's order
(Example 2: [u_F (N, deviation from hover thrust), phi, theta, psi (rad)]).

Time: in realtime mode the link runs on the wall clock and `tick` only says what time it is; in lockstep mode
the link's world advances only when `tick(t_s)` is called, which returns once the vehicle has reached t_s.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from agents.state_prediction import TimedState


class VehicleLink(Protocol):
    """What a follower needs from its vehicle."""

    def start(self, timeout_s: float) -> None:
        """Connect and make the vehicle ready to take commands, without arming it (for an autopilot: its control
        mode selected, a level setpoint streaming, disarmed on the ground)."""

    def arm(self, timeout_s: float) -> None:
        """Arm: called only when closed-loop control starts (just before the run's t = 0), so nothing flies open
        loop while the swarm gets ready. Returns once armed; a no-op for a vehicle that needs no arming."""

    def take_off_altitude(self) -> float | None:
        """The vehicle's altitude (the paper's z) when ``arm`` armed it on the ground: where it says its ground
        is (a real autopilot's altitude at rest is not the scenario's). None if it was not armed from the ground
        (found flying) or has no altitude (a model that is not a vehicle)."""

    def tick(self, t_s: float) -> None:
        """Advance to simulated time t_s (lockstep) under the held command; a no-op bookkeeping call otherwise."""

    def sample(self) -> TimedState | None:
        """The latest measured state x_i (r*n,) in the paper's frame, with when it was taken and the command in
        force, or None if none is fresh. The link measures; the follower moves it to its MPC instant
        (``agents.state_prediction``). A link advanced to the instant by ``tick`` (the in-process plant, a
        lockstep vehicle) gives no time: its state is the instant's."""

    def command(self, u: np.ndarray) -> None:
        """Hold u (m,) from now on, until the next call; the link keeps it applied (or streamed)."""

    def status(self) -> dict[str, Any]:
        """Health and counters for the status table (connected, mode, armed, lost, ...)."""

    def close(self) -> None:
        """Stop streaming and release sockets; idempotent."""
