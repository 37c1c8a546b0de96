"""The explicit-Euler counterfactual of the observers (eqs. 9-14): what a naive discretisation of the same
equations does at the observer steps the benchmark sweeps. Not the product's scheme (``agents.observer``), and
pure: the step h is an argument.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agents.observer import NeighbourEstimate, ObserverState, expm_action, observer_step


def euler_observer_step(state: ObserverState, neighbours: Sequence[NeighbourEstimate], leader_state_gain: float,
                        step_s: float, *, adaptive: bool, delay_compensation: bool) -> ObserverState:
    """Counterfactual (not the product): one explicit Euler step of eqs. (9)-(14) with neighbours held.

        xi  <- xi + h (S_hat xi - c_xi eps_xi)
        S   <- S - h (c_S + |eps_S|^2) eps_S,     c_S <- c_S + h |eps_S|^2     (fixed: S <- S - h c_S eps_S)
        Delta likewise. Stable only while h d (c + |eps|^2) < 2 (d: the in-degree sum_j a_ij + b_i).
    """
    if not neighbours:
        return observer_step(state, [], leader_state_gain, step_s)
    degree = sum(nb.weight for nb in neighbours)
    s_hat, xi, delta_hat = state.dynamics_matrix_estimate, state.leader_state_estimate, state.displacement_estimate
    w_leader = sum(nb.weight * (expm_action(s_hat * nb.age_s, nb.leader_state_estimate)
                                if delay_compensation and nb.age_s > 0.0 else nb.leader_state_estimate)
                   for nb in neighbours)
    eps_xi = degree * xi - w_leader
    eps_s = degree * s_hat - sum(nb.weight * nb.dynamics_matrix_estimate for nb in neighbours)
    eps_d = degree * delta_hat - sum(nb.weight * nb.displacement_target for nb in neighbours)
    e_s, e_d = float(np.sum(eps_s * eps_s)), float(eps_d @ eps_d)
    rate_s = state.dynamics_gain + (e_s if adaptive else 0.0)
    rate_d = state.displacement_gain + (e_d if adaptive else 0.0)
    return ObserverState(
        xi + step_s * (s_hat @ xi - leader_state_gain * eps_xi),
        s_hat - step_s * rate_s * eps_s,
        delta_hat - step_s * rate_d * eps_d,
        state.dynamics_gain + (step_s * e_s if adaptive else 0.0),
        state.displacement_gain + (step_s * e_d if adaptive else 0.0),
    )

