"""Bounds on what may arrive from the network, derived from the scenario: meaning, not just types.

``agents.wire`` checks a message's form (types, shapes, finite values, order). A well-formed message with absurd
values (an estimate entry of 1e300, an edge weight of 1e300, an incarnation of 2^64 - 1) passes that and would
drive the observers to overflow, or make every later genuine message "stale". The bounds here are generous
(nothing a genuine run sends comes near them) and far below where the arithmetic breaks.
"""

from __future__ import annotations

import numpy as np

from agents import wire
from agents.estimate import Estimate
from agents.realtime import last_tick
from agents.runtime import incarnation
from agents.scenario import Scenario

INCARNATION_HORIZON = 86_400 * 10**6 * 100
"""How far ahead of this process's own incarnation a sender's may be: one day of clock difference between hosts
(incarnations count microseconds of wall time, x 100). A forged larger one is refused, not remembered."""

SEQUENCE_PER_TICK = 4
"""A sender publishes one estimate per tick (a restarted one starts again at 1): sequences beyond this many per
tick of the run are forged."""


PLAUSIBILITY_FACTOR = 1e3
"""How far beyond the scenario's own scale a received value may be (``FollowerCore.implausible``): generous, so
that no genuine estimate is ever refused, and far below where the observers' arithmetic would overflow."""


class Plausibility:
    """Bounds on what a neighbour may send, derived from the scenario (a well-formed 1e300 is still an attack).

    The scale of the states is the largest of the leader's and the followers' initial states and displacements
    (at least 1); the leader's state may grow over the run, so its bound grows with the run's duration. The
    dynamics-matrix estimates converge to S_0 from zero as a weighted average of the neighbours' (eqs. 11-12):
    their bound is S_0's largest entry's scale. Edge weights: the largest nominal one's (eq. 4's faults scale
    it by a bounded factor, Assumption 2).
    """

    def __init__(self, scenario: Scenario, duration_s: float) -> None:
        scale = max(1.0, float(np.max(np.abs(scenario.leader_initial_state))),
                    *(float(np.max(np.abs(a.initial_state))) for a in scenario.agents),
                    *(float(np.max(np.abs(a.displacement))) for a in scenario.agents))
        self.state_dim = scenario.leader_initial_state.shape[0]
        self.state_bound = PLAUSIBILITY_FACTOR * scale * (1.0 + duration_s)
        """|xi_hat_j|, |Delta_hat_j| entries may not exceed this."""
        self.matrix_bound = PLAUSIBILITY_FACTOR * max(1.0, float(np.max(np.abs(scenario.leader_dynamics_matrix))))
        """|S_hat_j| entries may not exceed this."""
        self.weight_bound = PLAUSIBILITY_FACTOR * max(1.0, *(e.weight for e in scenario.edges))
        """An edge weight a_ij, b_i may not exceed this."""

    def why_implausible(self, message: Estimate) -> str | None:
        """Which bound a received estimate breaks, or None (``agents.wire.EstimateDecoder``'s ``plausible``)."""
        for name, values, bound in (("xi", message.leader_state_estimate, self.state_bound),
                                    ("S", message.dynamics_matrix_estimate, self.matrix_bound),
                                    ("D", message.displacement_estimate, self.state_bound)):
            largest = float(np.abs(values).max())  # the method: np.max's dispatch doubles this per-message cost
            if largest > bound:
                return f"{name} entry {largest:.3g} beyond {bound:.3g}"
        return None


def estimate_decoder(plausibility: Plausibility, duration_s: float, step_s: float) -> wire.EstimateDecoder:
    """The decoder of a receiver of estimates (a follower, the proxy), with every bound above."""
    return wire.EstimateDecoder(
        plausibility.state_dim, plausible=plausibility.why_implausible,
        max_incarnation=incarnation() + INCARNATION_HORIZON,
        max_sequence=SEQUENCE_PER_TICK * (last_tick(duration_s, step_s) + 1))
