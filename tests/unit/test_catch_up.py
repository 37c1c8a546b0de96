"""A late realtime follower covers missed time with one long observer step: it must be stable and accurate.

RK4 on eq. (9) is only stable for tau (|S_hat| + c_xi d) below ~2.8, so the long step integrates the leader-state
estimate exactly with S_hat held (``observer_step(exact_leader_state=True)``); the nominal step h stays RK4.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents.estimate import Estimate
from agents.follower_core import FollowerCore
from agents.observer import NeighbourEstimate, ObserverState, observer_step
from agents.scenario import Scenario


def _converged_dynamics(ex1: Scenario, xi: np.ndarray, *, delay_compensation: bool) -> tuple[ObserverState, list]:
    # S_hat already equals the neighbour's S_0: S_hat stays constant over the step, so "S_hat held" is exact and
    # the exact step is the exact solution; only eq. (9) for xi_hat has anything to do.
    s0 = ex1.leader_dynamics_matrix
    state = ObserverState(xi, s0.copy(), np.zeros(3), 1.0, 1.0)
    neighbours = [NeighbourEstimate(1.5, ex1.leader_initial_state, s0, np.zeros(3), 0.0)]
    return state, neighbours


@pytest.mark.parametrize("delay_compensation", [True, False])
def test_a_long_exact_step_matches_many_nominal_steps(ex1: Scenario, delay_compensation: bool) -> None:
    h, length = ex1.timing.observer_step_s, 2.0
    state, neighbours = _converged_dynamics(ex1, np.array([10.0, -3.0, 2.0]), delay_compensation=delay_compensation)
    long = observer_step(state, neighbours, 2.0, length, delay_compensation=delay_compensation,
                         exact_leader_state=True)
    many = state
    for k in range(round(length / h)):
        # As the follower's loop does: each step sees the held message one step older.
        aged = [dataclasses.replace(nb, age_s=k * h) for nb in neighbours]
        many = observer_step(many, aged, 2.0, h, delay_compensation=delay_compensation)
    # 100 RK4 steps with (|S| + c_xi d) h ~ 0.1 have a global error ~1e-7 of an O(10) state; the exact step has
    # none, so they agree to 1e-5 (measured: ~1e-8).
    np.testing.assert_allclose(long.leader_state_estimate, many.leader_state_estimate, atol=1e-5)
    np.testing.assert_allclose(long.dynamics_matrix_estimate, many.dynamics_matrix_estimate, atol=1e-12)


def test_one_long_rk4_step_diverges_where_the_exact_step_does_not(ex1: Scenario) -> None:
    # Why the long step is exact: with c_xi d = 3 a 2 s RK4 step amplifies the error (measured: |xi| ~ 1e3 from
    # 10); the true solution contracts towards the neighbour's value (|xi_0| = 1 here).
    state, neighbours = _converged_dynamics(ex1, np.array([10.0, 0.0, 0.0]), delay_compensation=True)
    rk4 = observer_step(state, neighbours, 2.0, 2.0)
    exact = observer_step(state, neighbours, 2.0, 2.0, exact_leader_state=True)
    assert np.linalg.norm(rk4.leader_state_estimate) > 100.0
    assert np.linalg.norm(exact.leader_state_estimate) < 2.0
    for length in (5.0, 30.0, 300.0):  # stable however long
        far = observer_step(state, neighbours, 2.0, length, exact_leader_state=True)
        assert np.all(np.isfinite(far.leader_state_estimate)) and np.linalg.norm(far.leader_state_estimate) < 2.0


def test_the_core_steps_h_exactly_as_before_and_a_long_step_close_to_many(ex1: Scenario) -> None:
    core = FollowerCore(ex1, 1)  # pinned: hears the leader
    h = core.observer_step_s
    leader = Estimate(0, 0.0, ex1.leader_initial_state, ex1.leader_dynamics_matrix, np.zeros(3))
    rng = np.random.default_rng(3)
    start = ObserverState(rng.standard_normal(3), rng.standard_normal((3, 3)), rng.standard_normal(3), 1.0, 1.0)
    neighbours = [core.neighbour(leader, 1.2, 0.01)]
    # Default and explicit h: bit for bit the nominal step (lockstep and the reference depend on it).
    nominal = observer_step(start, neighbours, core.spec.leader_state_gain, h, substeps=ex1.observer.substeps,
                            delay_compensation=ex1.observer.delay_compensation)
    for step_s in (None, h):
        core.observer = start
        core.step_observer(neighbours, step_s)
        assert np.array_equal(core.observer.leader_state_estimate, nominal.leader_state_estimate)
        assert np.array_equal(core.observer.dynamics_matrix_estimate, nominal.dynamics_matrix_estimate)
        assert core.observer.dynamics_gain == nominal.dynamics_gain


@pytest.mark.parametrize("missed, tolerance", [(5, 5e-3), (10, 3e-2)])
def test_a_long_catch_up_step_stays_close_to_the_nominal_steps(ex1: Scenario, missed: int, tolerance: float) -> None:
    # From the start-up state (zero estimates, the leader's first message), one step of `missed` h (at most
    # LONG_STEP_SUBSTEPS substeps, S_hat held per substep) against `missed` nominal steps with the message
    # aging as in the loop. Measured max differences: 1e-3 (5 h) and 1.3e-2 (10 h) on xi_hat and S_hat, whose
    # scale is ~1; the tolerances leave a few times that.
    core = FollowerCore(ex1, 1)
    h = core.observer_step_s
    leader = Estimate(0, 0.0, ex1.leader_initial_state, ex1.leader_dynamics_matrix, np.zeros(3))
    start = ObserverState.initial(3)
    core.observer = start
    core.step_observer([core.neighbour(leader, 1.0, 0.0)], missed * h)
    long = core.observer
    core.observer = start
    for k in range(missed):
        core.step_observer([core.neighbour(leader, 1.0, k * h)])
    many = core.observer
    np.testing.assert_allclose(long.leader_state_estimate, many.leader_state_estimate, atol=tolerance)
    np.testing.assert_allclose(long.dynamics_matrix_estimate, many.dynamics_matrix_estimate, atol=tolerance)
    assert long.dynamics_gain == pytest.approx(many.dynamics_gain, rel=0.05)  # measured 0.1 % / 2 %
