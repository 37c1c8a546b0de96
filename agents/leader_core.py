"""The virtual leader (eq. 2): xi_0' = S_0 xi_0, pure (no I/O, no clock).

The leader's state at tick k is xi_0(k h) = exp(S_0 h)^k xi_0(0), computed by repeated multiplication with the
exact transition matrix so the reference simulation and the leader process produce the same numbers.
"""

from __future__ import annotations

import math

import numpy as np

from agents.estimate import Estimate
from agents.observer import expm, expm_action
from agents.scenario import LEADER_ID, Scenario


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


CHECKPOINT_TICKS = 1000
"""``LeaderTrajectory`` keeps xi_0 every this many ticks: going back costs at most this many products, and a
day at h = 10 ms keeps 8640 states (415 kB), where the whole grid would take 415 MB."""


class LeaderTrajectory:
    """xi_0(t) at any t (eq. 2), for whoever checks against the leader's truth (the recorder's formation error,
    the insider checks): on the tick grid by ``VirtualLeader``'s own recursion, so equal to what the leader
    process and the reference publish to the last bit; between ticks by exp(S_0 (t - k h)) from the nearest tick.
    t < 0 is taken as 0. Moving forward is one product per tick; back, at most ``CHECKPOINT_TICKS``."""

    def __init__(self, dynamics_matrix: np.ndarray, initial_state: np.ndarray, observer_step_s: float) -> None:
        self.dynamics_matrix = np.asarray(dynamics_matrix, dtype=float)
        self.observer_step_s = observer_step_s
        self._leader = VirtualLeader(self.dynamics_matrix, initial_state, observer_step_s)
        self._checkpoints = [self._leader.state]  # xi_0 at ticks 0, CHECKPOINT_TICKS, 2 CHECKPOINT_TICKS, ...

    @classmethod
    def of(cls, scenario: Scenario) -> LeaderTrajectory:
        """The scenario's leader."""
        return cls(scenario.leader_dynamics_matrix, scenario.leader_initial_state, scenario.timing.observer_step_s)

    def at(self, t_s: float) -> np.ndarray:
        """xi_0(t_s), (r*n,)."""
        t_s = max(0.0, t_s)
        tick = round(t_s / self.observer_step_s)
        state = self._state_at_tick(tick)
        rest_s = t_s - tick * self.observer_step_s
        return state if abs(rest_s) <= 1e-12 else expm_action(self.dynamics_matrix * rest_s, state)

    def largest_entry(self, until_s: float) -> float:
        """max |xi_0(t)| (largest entry) over the ticks of [0, until_s] (a pass over them)."""
        ticks = range(math.ceil(until_s / self.observer_step_s) + 1)
        return max(float(np.max(np.abs(self._state_at_tick(tick)))) for tick in ticks)

    def _state_at_tick(self, tick: int) -> np.ndarray:
        if tick < self._leader.tick:
            checkpoint = min(tick // CHECKPOINT_TICKS, len(self._checkpoints) - 1)
            self._leader.tick, self._leader.state = checkpoint * CHECKPOINT_TICKS, self._checkpoints[checkpoint]
        while self._leader.tick < tick:
            self._leader.advance()
            if self._leader.tick == len(self._checkpoints) * CHECKPOINT_TICKS:
                self._checkpoints.append(self._leader.state)
        return self._leader.state
