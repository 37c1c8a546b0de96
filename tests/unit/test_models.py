"""Prediction models (agents/) against truth models (sim/): written apart, they agree in the nominal case."""

from __future__ import annotations

import numpy as np
import pytest

from agents.models import CasadiOps, thrust_direction
from agents.scenario import Scenario
from sim.world.dynamics import Plant


@pytest.mark.parametrize("name", ["ex1", "ex2"])
def test_prediction_and_truth_models_agree(name: str, request: pytest.FixtureRequest) -> None:
    scenario: Scenario = request.getfixturevalue(name)
    rng = np.random.default_rng(11)
    for spec in scenario.agents:
        model = spec.model()
        for _ in range(50):
            x = spec.initial_state + rng.normal(size=spec.initial_state.shape)
            u = spec.input_lower + (spec.input_upper - spec.input_lower) * rng.random(spec.input_lower.shape)
            plant = Plant.for_agent(spec)
            plant.state = x.copy()
            # One tiny step of the truth model gives its highest derivative by finite difference.
            dt = 1e-6
            plant.advance(u, dt)
            r, n = model.order, model.output_dim
            truth = (plant.state[(r - 1) * n:] - x[(r - 1) * n:]) / dt
            np.testing.assert_allclose(model.highest_derivative(x, u), truth, rtol=1e-4, atol=1e-4)


def test_casadi_and_numpy_spellings_agree(ex2: Scenario) -> None:
    import casadi as ca

    ops = CasadiOps()
    angles = ca.SX.sym("a", 3)
    f = ca.Function("r", [angles], [thrust_direction(angles[0], angles[1], angles[2], ops)])
    rng = np.random.default_rng(5)
    for _ in range(20):
        a = rng.uniform(-0.6, 0.6, 3)
        np.testing.assert_allclose(np.asarray(f(a)).ravel(), thrust_direction(*a), atol=1e-14)


def test_uav_inversion_round_trip(ex2: Scenario) -> None:
    model = ex2.agent(1).model()
    rng = np.random.default_rng(9)
    for _ in range(100):
        u = np.array([rng.uniform(-4, 4), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 0.0])
        a = model.highest_derivative(np.zeros(6), u)
        np.testing.assert_allclose(model.invert(np.zeros(6), a), u, atol=1e-9)


def test_pitch_forward_accelerates_along_x_and_roll_along_minus_y(ex2: Scenario) -> None:
    # Paper frame x North, y West, z Up: theta > 0 tilts thrust toward +x; phi > 0 toward -y.
    model = ex2.agent(1).model()
    a_pitch = model.highest_derivative(np.zeros(6), np.array([0.0, 0.0, 0.2, 0.0]))
    a_roll = model.highest_derivative(np.zeros(6), np.array([0.0, 0.2, 0.0, 0.0]))
    assert a_pitch[0] > 1.0 and abs(a_pitch[1]) < 1e-12
    assert a_roll[1] < -1.0 and abs(a_roll[0]) < 1e-12
    np.testing.assert_allclose(model.highest_derivative(np.zeros(6), np.zeros(4)), 0.0, atol=1e-12)  # hover


def test_uav_inversion_of_a_downward_wish_lowers_thrust_and_stays_upright(ex2: Scenario) -> None:
    # A wanted vertical acceleration below -g asks for a thrust vector pointing down, which a multirotor cannot
    # produce. The old G^{-1} took that vector's norm as thrust (more thrust the further down the wish, with
    # |theta| > pi/2 before saturation): the vehicle climbed. Now the thrust falls as the wish points further
    # down, the body axis stays in the upper half space (|phi|, |theta| < pi/2), tilted toward the horizontal
    # part of the wish, and the map is continuous where the wish crosses -g.
    model = ex2.agent(1).model()
    g = model.gravity_mps2
    for horizontal in ([0.0, 0.0], [3.0, 0.0], [0.0, -2.0], [4.0, 5.0], [40.0, -30.0]):
        previous_thrust = np.inf
        for a_z in np.linspace(-g + 1.0, -20.0 * g, 80):
            u = model.invert(np.zeros(6), np.array([*horizontal, a_z]))
            assert u[0] <= previous_thrust + 1e-12  # never more thrust for a wish further down
            previous_thrust = u[0]
            assert abs(u[1]) < np.pi / 2 and abs(u[2]) < np.pi / 2
            if horizontal != [0.0, 0.0]:
                # The achieved horizontal acceleration points the way the wish does (positive thrust).
                achieved = model.highest_derivative(np.zeros(6), model.saturate(u))[:2]
                assert achieved @ np.array(horizontal) > 0.0
        assert previous_thrust < model.input_lower[0]  # at -20 g the unsaturated thrust is below its bound
        # Continuity across a_z = -g: 1e-7 m/s^2 on either side gives inputs 1e-6 apart (first order in the step).
        above = model.invert(np.zeros(6), np.array([*horizontal, -g + 1e-7]))
        below = model.invert(np.zeros(6), np.array([*horizontal, -g - 1e-7]))
        np.testing.assert_allclose(above, below, atol=1e-6)
    # Far below -g the saturated thrust sits on its lower bound.
    u = model.saturate(model.invert(np.zeros(6), np.array([0.5, 0.5, -100.0])))
    assert u[0] == model.input_lower[0]
