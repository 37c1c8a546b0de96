"""agents.state_prediction: a measured sample moved to the MPC instant with the follower's model (pure math)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.follower_core import FollowerCore
from agents.models import UavTranslationalModel
from agents.scenario import BUILTIN_SCENARIO_DIR, load_scenario
from agents.state_prediction import MAX_PREDICTION_S, TimedState, predicted_state, state_at

SAMPLE = np.array([1.0, -2.0, 3.0, 0.5, 0.0, -1.0])


def test_state_at_moves_the_position_along_the_velocity_and_holds_the_velocity() -> None:
    moved = state_at(SAMPLE, 10.0, 10.03)
    np.testing.assert_allclose(moved, [1.015, -2.0, 2.97, 0.5, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(state_at(SAMPLE, 10.0, 9.98)[:3], [0.99, -2.0, 3.02], atol=1e-12)  # backwards
    np.testing.assert_array_equal(SAMPLE, [1.0, -2.0, 3.0, 0.5, 0.0, -1.0])  # the input is not modified


def test_state_at_with_the_models_acceleration_moves_the_velocity_too() -> None:
    # Constant acceleration (Example 2's UAV under a held input): the move is exact, forwards and backwards.
    a = np.array([0.2, -0.4, 1.0])
    for dt in (0.03, -0.02):
        moved = state_at(SAMPLE, 10.0, 10.0 + dt, acceleration=a)
        np.testing.assert_allclose(moved[:3], SAMPLE[:3] + SAMPLE[3:] * dt + 0.5 * a * dt * dt, atol=1e-12)
        np.testing.assert_allclose(moved[3:], SAMPLE[3:] + a * dt, atol=1e-12)


def test_state_at_refuses_a_state_of_another_order() -> None:
    with pytest.raises(ValueError, match="order 2"):
        state_at(np.zeros(3), 0.0, 1.0, order=3)


def test_a_timed_sample_is_moved_with_the_model_under_the_input_the_link_streams() -> None:
    def acceleration(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([u[0], 0.0, -2.0 * u[0]])

    held = predicted_state(TimedState(SAMPLE, 10.0, None), 10.3, acceleration)  # a neutral setpoint: v held
    assert held is not None
    np.testing.assert_allclose(held, state_at(SAMPLE, 10.0, 10.3), atol=1e-12)
    moved = predicted_state(TimedState(SAMPLE, 10.0, np.array([1.5, 0.0, 0.0, 0.0])), 10.3, acceleration)
    assert moved is not None
    np.testing.assert_allclose(moved, state_at(SAMPLE, 10.0, 10.3, np.array([1.5, 0.0, -3.0])), atol=1e-12)


def test_an_untimed_sample_or_no_instant_is_the_state_as_it_is() -> None:
    def never(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        raise AssertionError("an untimed sample is not moved")

    u = np.array([1.0, 0.0, 0.0, 0.0])
    for sample, at_s in ((TimedState(SAMPLE, None, u), 10.3), (TimedState(SAMPLE, 10.0, u), None)):
        found = predicted_state(sample, at_s, never)
        assert found is not None and found is not sample.state
        np.testing.assert_array_equal(found, SAMPLE)


def test_a_sample_too_far_from_the_instant_is_no_state() -> None:
    sample = TimedState(SAMPLE, 10.0, None)
    assert predicted_state(sample, 10.0 + MAX_PREDICTION_S + 0.01, None) is None
    assert predicted_state(sample, 10.0 - MAX_PREDICTION_S - 0.01, None) is None
    assert predicted_state(sample, 10.0 + MAX_PREDICTION_S - 0.01, None) is not None


def test_the_follower_moves_its_sample_with_its_own_model() -> None:
    # What the MAVLink follower predicts with is its MPC's model (Example 2's UAV): +1 N of thrust above hover
    # (u_F is the deviation) on its mass adds 1/m m/s^2 upward over the 0.1 s move.
    scenario = load_scenario(BUILTIN_SCENARIO_DIR / "ex2.toml")
    core = FollowerCore(scenario, 1)
    model = scenario.agent(1).model()
    assert isinstance(model, UavTranslationalModel)
    up = np.array([1.0, 0.0, 0.0, 0.0])
    moved = core.state_at(TimedState(SAMPLE, 10.0, up), 10.1)
    assert moved is not None
    expected = state_at(SAMPLE, 10.0, 10.1, np.asarray(model.highest_derivative(SAMPLE, up), dtype=float))
    np.testing.assert_allclose(moved, expected, atol=1e-12)
    assert model.linear_drag_per_s == 0.0  # the paper's model: the vertical gain is the thrust alone
    np.testing.assert_allclose(moved[5] - SAMPLE[5], 0.1 / model.mass_kg, atol=1e-9)
