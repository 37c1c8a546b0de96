"""The observers of eqs. (9)-(15) alone (Theorem 1), on both examples' graphs under the paper's faults."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from agents.observer import NeighbourEstimate, ObserverState, expm, observer_step
from agents.scenario import Scenario
from sim.world.reference import run_reference


def _observers_only(scenario: Scenario, duration_s: float, step_s: float | None = None, **observer: object):
    if step_s is not None:
        # Keep delta a multiple of h: shrink both grids together only where needed.
        scenario = dataclasses.replace(scenario, timing=dataclasses.replace(scenario.timing, observer_step_s=step_s))
    if observer:
        scenario = dataclasses.replace(scenario, observer=dataclasses.replace(scenario.observer, **observer))
    return run_reference(scenario, duration_s=duration_s, closed_loop=False).log.rows


def _final(rows, column):
    last_t = rows[-1]["t_s"]
    return max(r[column] for r in rows if r["t_s"] == last_t)


@pytest.mark.parametrize("name", ["ex1", "ex2"])
def test_observers_converge_under_the_papers_faults(name: str, request: pytest.FixtureRequest) -> None:
    # Theorem 1: all three estimation errors go to zero. Initial errors are O(1)-O(10); after 40 s every
    # follower's errors must be below 1e-6 (measured: ~1e-11 and below; the margin covers other seeds).
    scenario = request.getfixturevalue(name)
    rows = _observers_only(scenario, 40.0)
    first = [r for r in rows if r["t_s"] == 0.0]
    assert max(r["leader_state_error"] for r in first) > 0.5  # there was something to converge
    for column in ("leader_state_error", "dynamics_error", "displacement_error"):
        assert _final(rows, column) < 1e-6, column
    for r in rows:
        assert np.isfinite(r["leader_state_error"]) and np.isfinite(r["c_S"])


@pytest.mark.parametrize("name", ["ex1", "ex2"])
def test_convergence_does_not_depend_on_the_observer_step(name: str, request: pytest.FixtureRequest) -> None:
    # h = 20 ms against h/10 = 2 ms: the error trajectories must agree. The difference is the
    # discretisation error of the held-neighbour scheme, O(h) in the transient; we require the log10 of each
    # error to agree within 0.3 (a factor 2) while errors are above 1e-8, and both runs below 1e-6 at 40 s.
    scenario = request.getfixturevalue(name)
    coarse = _observers_only(scenario, 40.0)
    fine = _observers_only(scenario, 40.0, step_s=scenario.timing.observer_step_s / 10)
    fine_by_key = {(r["t_s"], r["agent"]): r for r in fine}
    compared = 0
    for r in coarse:
        other = fine_by_key[(r["t_s"], r["agent"])]
        for column in ("leader_state_error", "dynamics_error", "displacement_error"):
            a, b = r[column], other[column]
            if min(a, b) > 1e-8:
                compared += 1
                assert abs(np.log10(a) - np.log10(b)) < 0.3, (r["t_s"], r["agent"], column, a, b)
    assert compared > 100
    assert _final(fine, "leader_state_error") < 1e-6


def test_adaptive_gains_grow_only_while_there_is_error(ex2: Scenario) -> None:
    # eqs. (12), (14): c' = |eps|^2 >= 0, so the gains never decrease, and they settle once the errors vanish.
    rows = _observers_only(ex2, 30.0)
    for agent in range(1, 6):
        gains = [r["c_S"] for r in rows if r["agent"] == agent]
        assert all(b >= a - 1e-12 for a, b in itertools.pairwise(gains))
        assert gains[-1] - gains[-10] < 1e-6
        assert gains[-1] >= 1.0


def test_adaptive_step_is_stable_for_huge_gains() -> None:
    # The exponential rule must not blow up where an explicit step would (rate * h >> 2).
    state = ObserverState(np.zeros(2), np.full((2, 2), 50.0), np.full(2, 30.0), 1e4, 1e4)
    target = NeighbourEstimate(1.0, np.ones(2), np.eye(2), np.ones(2))
    out = observer_step(state, [target], 1.0, 0.05)
    before = np.abs(state.dynamics_matrix_estimate - np.eye(2))
    assert np.all(np.abs(out.dynamics_matrix_estimate - np.eye(2)) <= before)
    assert np.all(np.abs(out.displacement_estimate - 1.0) < 1e-6)  # rate 1e4 over 50 ms: essentially converged


def test_step_with_everything_converged_is_a_fixed_point() -> None:
    s0 = np.array([[0.0, 1.0], [-1.0, -0.5]])
    xi = np.array([0.3, -0.2])
    state = ObserverState(xi, s0, np.array([1.0, 0.0]), 2.0, 3.0)
    leader = NeighbourEstimate(1.3, xi, s0, np.array([1.0, 0.0]))
    out = observer_step(state, [leader], 2.0, 0.02, delay_compensation=True)
    # The leader moves during the step; with the neighbour value propagated by S_hat (the default scheme) the
    # pinned estimate follows eq. (9)'s own dynamics, exp(S h) xi, to RK4's error (~(|S| h)^5 / 120 ~ 1e-11).
    np.testing.assert_allclose(out.leader_state_estimate, expm(s0 * 0.02) @ xi, atol=1e-10)
    # Held constant instead (zero-order hold), the estimate is pulled back toward the stale value: O(h) lag.
    held = observer_step(state, [leader], 2.0, 0.02, delay_compensation=False)
    assert 1e-5 < np.linalg.norm(held.leader_state_estimate - expm(s0 * 0.02) @ xi) < 1e-3
    np.testing.assert_allclose(out.dynamics_matrix_estimate, s0, atol=0)
    assert out.dynamics_gain == 2.0 and out.displacement_gain == 3.0


def test_expm_matches_a_closed_form() -> None:
    # exp of a rotation generator: [[cos, -sin], [sin, cos]].
    for angle in (1e-3, 0.7, 5.0, 40.0):
        generator = np.array([[0.0, -angle], [angle, 0.0]])
        expected = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        np.testing.assert_allclose(expm(generator), expected, atol=1e-11)


def test_expm_action_equals_the_matrix_exponential_times_the_vector() -> None:
    # The delay compensation's exp(S_hat age) xi: the series on the vector must agree with expm(.) @ v to
    # rounding (1e-14 relative to |v|, a few ulps over ~10 terms) below the norm limit, and above it (expm).
    from agents.observer import ACTION_NORM_LIMIT, expm_action

    rng = np.random.default_rng(3)
    for size in (2, 6, 12):
        for norm in (1e-6, 0.02, 0.3, ACTION_NORM_LIMIT, 2.0, 8.0):
            matrix = rng.standard_normal((size, size))
            matrix *= norm / np.max(np.sum(np.abs(matrix), axis=1))
            vector = rng.standard_normal(size) * 10.0
            expected = expm(matrix) @ vector
            np.testing.assert_allclose(expm_action(matrix, vector), expected, rtol=0,
                                       atol=1e-14 * np.max(np.abs(vector)) * max(1.0, np.exp(norm)))
    assert np.array_equal(expm_action(np.zeros((3, 3)), np.zeros(3)), np.zeros(3))
