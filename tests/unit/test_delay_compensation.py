"""Delay compensation (issue 5, beyond the paper) against closed forms.

With ``delay_compensation`` the observer propagates a neighbour's leader-state estimate over the message's age
with exp(S_hat_i age), and with S_hat_i during the step. For a constant-velocity leader

    S_0 = [[0, 1], [0, 0]],    xi_0(t) = [p0 + v t, v],    exp(S_0 a) = I + S_0 a   (S_0 is nilpotent),

so a message of age a, propagated, is exactly xi_0(now): an observer that already knows S_0 tracks the leader
with zero error however old the message. Without compensation the held value lags; for one pinned edge of
weight b and gain c (k = c b), messages delayed by a and held over steps of h, the position error at the
ticks settles to the periodic solution of e' = -k (e + v (a + s)), s in [0, h) the time since the last update:

    e_tick = -v (a + h / (1 - exp(-k h)) - 1 / k)          (-> -v (a + h/2) as h -> 0)

and the velocity error goes to zero (the held velocity is exact).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.follower_core import Estimate, FollowerCore
from agents.observer import NeighbourEstimate, ObserverState, observer_step
from agents.scenario import NetworkFault, Scenario
from sim.network.channel import LinkChannel
from sim.network.faults import EdgeFaults

S0 = np.array([[0.0, 1.0], [0.0, 0.0]])
P0, V = 10.0, 3.0  # m, m/s


def leader(t_s: float) -> np.ndarray:
    return np.array([P0 + V * t_s, V])


def converged_state(t_s: float) -> ObserverState:
    return ObserverState(leader(t_s), S0.copy(), np.zeros(2), 1.0, 1.0)


def leader_message(sent_s: float, age_s: float, weight: float = 1.0) -> NeighbourEstimate:
    return NeighbourEstimate(weight, leader(sent_s), S0.copy(), np.zeros(2), age_s=age_s)


@pytest.mark.parametrize("age_s", [0.0, 0.02, 0.2, 1.0])
def test_compensated_step_tracks_a_constant_velocity_leader_exactly(age_s: float) -> None:
    # Closed form: exp(S_0 a) xi_0(t - a) = xi_0(t); RK4 is exact on this linear, polynomial motion, so one step
    # from xi_0(t) lands on xi_0(t + h) up to rounding (|xi| ~ 10: 1e-12 is a few ulps times the step count).
    t, h = 5.0, 0.02
    out = observer_step(converged_state(t), [leader_message(t - age_s, age_s, weight=1.3)], 1.2, h,
                        delay_compensation=True)
    assert np.max(np.abs(out.leader_state_estimate - leader(t + h))) < 1e-12


@pytest.mark.parametrize("age_s", [0.02, 0.2, 1.0])
def test_uncompensated_step_lags_by_the_age(age_s: float) -> None:
    # Without compensation the pull -c b (xi - w) points back along the leader's path by v (a + s): over one step
    # the position moves off by about c b v (a + h/2) h (first order in h), the velocity stays exact.
    t, h, c, b = 5.0, 0.02, 1.2, 1.3
    out = observer_step(converged_state(t), [leader_message(t - age_s, age_s, weight=b)], c, h,
                        delay_compensation=False)
    error = out.leader_state_estimate - leader(t + h)
    expected = -c * b * V * (age_s + h / 2.0) * h
    assert error[0] == pytest.approx(expected, rel=0.05)
    assert abs(error[1]) < 1e-12


def _steady_error(delay_compensation: bool, delay_ticks: int, h: float, c: float, b: float,
                  duration_s: float = 30.0) -> np.ndarray:
    """Run one follower pinned to the leader with every message delayed by ``delay_ticks`` (the reference sim's
    rule: sent in tick k, used in the step from tick k + delay to k + delay + 1, age delay * h)."""
    state = ObserverState(np.zeros(2), S0.copy(), np.zeros(2), 1.0, 1.0)  # S_0 known: isolate eq. (9)
    ticks = round(duration_s / h)
    for step in range(delay_ticks, ticks):
        sent = (step - delay_ticks) * h
        state = observer_step(state, [leader_message(sent, delay_ticks * h, weight=b)], c, h,
                              delay_compensation=delay_compensation)
    return state.leader_state_estimate - leader(ticks * h)


def test_uncompensated_floor_matches_the_closed_form() -> None:
    # Example 2's numbers: h = 20 ms, 200 ms delay (10 ticks), c_xi = 1.2, b = 1; after 30 s (36 time constants)
    # the transient is gone. Tolerance 1e-6 relative: RK4's error on exp(-k h) is (k h)^5 / 120 ~ 7e-11 per step.
    h, c, b, delay_ticks = 0.02, 1.2, 1.0, 10
    k, a = c * b, delay_ticks * h
    expected = -V * (a + h / (1.0 - math.exp(-k * h)) - 1.0 / k)
    error = _steady_error(False, delay_ticks, h, c, b)
    assert error[0] == pytest.approx(expected, rel=1e-6)
    assert abs(expected) > 0.6  # ~ v (a + h/2) = 0.63 m: the floor the issue measures near 0.4 on Example 2
    assert abs(error[1]) < 1e-9


def test_compensated_floor_is_zero() -> None:
    error = _steady_error(True, 10, 0.02, 1.2, 1.0)
    assert np.max(np.abs(error)) < 1e-10  # from an O(10) initial error: the floor is rounding


def test_compensation_is_exact_for_an_oscillating_leader() -> None:
    # A harmonic leader, S_0 = [[0, 1], [-w^2, 0]]: exp(S_0 a) is a rotation; expm (degree-12 Taylor with
    # squaring) is accurate to ~1e-15 here, and RK4 over h = 20 ms to (w h)^5 / 120 ~ 1e-12.
    omega, t, h, age = 0.8, 3.0, 0.02, 0.6
    s0 = np.array([[0.0, 1.0], [-omega**2, 0.0]])

    def xi(time_s: float) -> np.ndarray:
        return np.array([math.cos(omega * time_s), -omega * math.sin(omega * time_s)])

    state = ObserverState(xi(t), s0, np.zeros(2), 1.0, 1.0)
    nb = NeighbourEstimate(1.0, xi(t - age), s0, np.zeros(2), age_s=age)
    out = observer_step(state, [nb], 2.0, h, delay_compensation=True)
    assert np.max(np.abs(out.leader_state_estimate - xi(t + h))) < 1e-10
    held = observer_step(state, [nb], 2.0, h, delay_compensation=False)
    assert np.max(np.abs(held.leader_state_estimate - xi(t + h))) > 1e-4


def test_the_reference_channel_gives_the_message_its_delay_as_age(ex2: Scenario) -> None:
    # Product fact: sent in tick k with delay d, a message arrives for tick k + 1 + ceil(d / h) and is used in the
    # step starting at (k + ceil(d / h)) h, so its age at use is d (rounded up to ticks).
    h = ex2.timing.observer_step_s
    edge = ex2.edge("0-1")
    channel = LinkChannel(EdgeFaults(edge, network=[NetworkFault(edge="all", delay_ms=200.0)]), 1, h)
    sent_tick = 7
    message = Estimate(0, sent_tick * h, ex2.leader_initial_state, ex2.leader_dynamics_matrix,
                       np.zeros_like(ex2.leader_initial_state))
    channel.transmit(message, sent_tick * h, sent_tick)
    due = sent_tick + 1 + 10
    assert channel.deliver_due(due - 1) == []
    [(delivered, weight)] = channel.deliver_due(due)
    follower = FollowerCore(ex2, 1, observers_only=True)
    nb = follower.neighbour(delivered, weight, now_s=(due - 1) * h)
    assert nb.age_s == pytest.approx(0.2, abs=1e-12)


def test_compensation_is_the_default(ex1: Scenario, ex2: Scenario) -> None:
    # The benchmark (docs/resilience.md) shows it lowers the leader-state floor on both examples even without
    # delay (the zero-order hold alone costs 2e-2 on Example 2), so it ships on.
    assert ex1.observer.delay_compensation and ex2.observer.delay_compensation
