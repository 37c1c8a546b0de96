"""Offboard setpoints and their way to the actuators: the delays of a profile (pure: time is an argument)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from sim.vehicle.profiles import ResponseProfile

ACT_TOLERANCE_S = 1e-12
"""A setpoint due within this of now acts now (float rounding of the due times)."""


@dataclass(frozen=True)
class OffboardSetpoint:
    """A latched SET_ATTITUDE_TARGET that counts as proof of life (attitude or rates, with thrust)."""

    attitude_q: np.ndarray
    """(4,) commanded attitude (for rates: where the rate integration starts)."""
    thrust: float
    """Normalized thrust in [0, 1]."""
    body_rates_radps: np.ndarray | None
    """(3,) body rates when the attitude is ignored (type_mask bit 128), else None."""
    type_mask: int
    """The message's type_mask, echoed in ATTITUDE_TARGET."""


class DelayedSetpoints:
    """The setpoints received, in effect ``profile.attitude_delay_s`` later; with a thrust delay of its own
    (``profile.thrust_delay_s``) the thrust in effect is the one received that much earlier, flown with the
    attitude in effect."""

    def __init__(self, profile: ResponseProfile) -> None:
        self.profile = profile
        self.flown: OffboardSetpoint | None = None
        """The setpoint in effect (its thrust the one in effect)."""
        self._pending: deque[tuple[float, OffboardSetpoint]] = deque()  # (time it acts, setpoint)
        self._thrust: float | None = None  # with a thrust delay of its own: the thrust in effect
        self._pending_thrust: deque[tuple[float, float]] = deque()  # (time it acts, thrust)

    def receive(self, t_s: float, setpoint: OffboardSetpoint, delayed: bool) -> None:
        """A setpoint received at ``t_s``; ``delayed`` False (disarmed): in effect at once."""
        p = self.profile
        if p.attitude_delay_s > 0.0 and delayed:
            self._pending.append((t_s + p.attitude_delay_s, setpoint))
        else:
            self._pending.clear()
            self.flown = setpoint
        if p.thrust_delay_s is not None:
            if p.thrust_delay_s > 0.0 and delayed:
                self._pending_thrust.append((t_s + p.thrust_delay_s, setpoint.thrust))
            else:
                self._pending_thrust.clear()
                self._thrust = setpoint.thrust
            self.activate(t_s)

    def activate(self, t_s: float) -> None:
        """Put into effect what is due at ``t_s``."""
        while self._pending and self._pending[0][0] <= t_s + ACT_TOLERANCE_S:
            self.flown = self._pending.popleft()[1]
        while self._pending_thrust and self._pending_thrust[0][0] <= t_s + ACT_TOLERANCE_S:
            self._thrust = self._pending_thrust.popleft()[1]
        if self._thrust is not None and self.flown is not None:
            self.flown = replace(self.flown, thrust=self._thrust)

    def next_due_s(self) -> float | None:
        """When the next received setpoint (or thrust) acts; None: nothing on its way."""
        due = [queue[0][0] for queue in (self._pending, self._pending_thrust) if queue]
        return min(due) if due else None
