"""The virtual leader (eq. 2): xi_0' = S_0 xi_0, pure (no I/O, no clock).

The leader's state at tick k is xi_0(k h) = exp(S_0 h)^k xi_0(0), computed by repeated multiplication with the
exact transition matrix so the reference simulation and the leader process produce the same numbers.
"""

from __future__ import annotations

import numpy as np

from agents.estimate import Estimate
from agents.observer import expm
from agents.scenario import LEADER_ID


class VirtualLeader:
    """xi_0(t) on the tick grid t = k h."""

    def __init__(self, dynamics_matrix: np.ndarray, initial_state: np.ndarray, observer_step_s: float) -> None:
        self.dynamics_matrix = np.asarray(dynamics_matrix, dtype=float)
        self.observer_step_s = observer_step_s
        self._transition = expm(self.dynamics_matrix * observer_step_s)
        self.tick = 0
        self.state = np.asarray(initial_state, dtype=float).copy()

    def advance(self) -> None:
        """Move to the next tick."""
        self.state = self._transition @ self.state
        self.tick += 1

    def seek(self, tick: int) -> None:
        """Move forward to ``tick`` (a late or (re)joining process skips ticks: xi_0 is exact at any of them)."""
        while self.tick < tick:
            self.advance()

    def estimate(self) -> Estimate:
        """The leader's message on tx/0 at its tick: its state, S_0 and a zero displacement (node 0 has none),
        stamped t_k = k h. The one place it is built: the leader process, the reference and the benches use it."""
        return Estimate(LEADER_ID, self.tick * self.observer_step_s, self.state, self.dynamics_matrix,
                        np.zeros_like(self.state))
