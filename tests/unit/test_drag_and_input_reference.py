"""A linear drag in the UAV model, and (16a)'s input cost about the reference trajectory's input (beyond the paper)."""

from __future__ import annotations

import dataclasses

import numpy as np

from agents.control import altitude_guard
from agents.models import UavTranslationalModel
from agents.mpc import FormationMpc
from agents.scenario import load_scenario
from tests.conftest import SCENARIOS

EX2 = load_scenario(SCENARIOS / "ex2.toml")
PAPER = EX2.agent(1).model()
assert isinstance(PAPER, UavTranslationalModel)
DRAG = dataclasses.replace(PAPER, linear_drag_per_s=1.0)


def test_the_drag_slows_the_model_and_invert_beats_it() -> None:
    state = np.array([0.0, 0.0, 5.0, 1.0, -0.5, 0.2])
    hover = np.zeros(4)
    np.testing.assert_allclose(DRAG.highest_derivative(state, hover), -1.0 * state[3:], atol=1e-12)
    np.testing.assert_array_equal(PAPER.highest_derivative(state, hover), np.zeros(3))  # the paper's: no drag
    wanted = np.array([0.3, -0.2, 0.1])
    u = DRAG.invert(state, wanted)
    np.testing.assert_allclose(DRAG.highest_derivative(state, u), wanted, atol=1e-9)  # exact inverse with drag


def test_the_altitude_guard_brakes_as_if_there_were_no_drag() -> None:
    # Climbing at 5 m/s the drag (5 m/s^2) exceeds the box's 1.53 m/s^2 of extra thrust: the braking estimate
    # must not come out negative (it would read "cannot brake" and refuse), and a sinking vehicle is braked at
    # the drag-free rate (the drag only helps it stop: conservative).
    climbing = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 5.0])
    assert altitude_guard(DRAG, climbing, np.zeros(4), 0.0, 0.2) is None
    sinking = np.array([0.0, 0.0, 1.0, 0.0, 0.0, -3.0])
    assert altitude_guard(DRAG, sinking, np.zeros(4), 0.0, 0.2) is not None


def _scenario(drag: float, input_reference: bool):  # type: ignore[no-untyped-def]
    agents = tuple(dataclasses.replace(a, model_params={**a.model_params, "linear_drag_per_s": drag})
                   for a in EX2.agents)
    return dataclasses.replace(EX2, agents=agents, mpc=dataclasses.replace(EX2.mpc, input_reference=input_reference))


def test_the_reference_input_holds_a_steady_flight_against_the_drag() -> None:
    # The leader flying straight at 1 m/s (S = chained integrators): holding its velocity needs a tilt that
    # beats k_d v = 1 m/s^2, i.e. atan(1 / 9.81) = 0.1017 rad of pitch toward the flight, at the hover's thrust
    # plus m (sqrt(g^2 + 1) - g). reference_inputs gives exactly that (invert: 1e-9).
    scenario = _scenario(1.0, True)
    mpc = FormationMpc(scenario.agent(1), scenario.timing, scenario.mpc)
    s_matrix = np.zeros((6, 6))
    s_matrix[:3, 3:] = np.eye(3)
    leader = np.array([[t, 0.0, 5.0, 1.0, 0.0, 0.0] for t in np.linspace(0.0, 0.8, mpc.grid_points)])
    u_ref = mpc.reference_inputs(leader, s_matrix, np.zeros(6), None)
    assert u_ref.shape == (4, mpc.moves)
    np.testing.assert_allclose(u_ref[2], np.arctan(1.0 / 9.81), atol=1e-9)
    np.testing.assert_allclose(u_ref[1], 0.0, atol=1e-12)
    np.testing.assert_allclose(u_ref[0], PAPER.mass_kg * (np.hypot(9.81, 1.0) - 9.81), atol=1e-9)


def _decided_pitch_shortfall(input_reference: bool) -> float:
    """Follower 1 in its slot behind a leader flying straight at 1 m/s on a model with drag 1 1/s (PX4 SIH's):
    how far the decided pitch falls short of the atan(1 / g) that holds the flight."""
    scenario = _scenario(1.0, input_reference)
    spec = scenario.agent(1)
    mpc = FormationMpc(spec, scenario.timing, scenario.mpc)
    s_matrix = np.zeros((6, 6))
    s_matrix[:3, 3:] = np.eye(3)
    leader = np.array([0.0, 0.0, 5.0, 1.0, 0.0, 0.0])
    decision = mpc.decide(leader + spec.displacement, leader, s_matrix, spec.displacement)
    assert decision.source == "mpc"
    return float(np.arctan(1.0 / 9.81) - decision.input[2])


def test_with_a_drag_the_paper_s_input_cost_falls_short_and_the_reference_input_does_not() -> None:
    # The paper's |u|_R^2 pulls the pitch the drag needs toward 0: measured 0.0063 rad short (the follower then
    # lags until its error pays for the tilt); about u_ref the decision is the needed pitch (measured 1e-9).
    # Bounds: more than 0.003 rad short, and within 1e-6 rad.
    assert _decided_pitch_shortfall(False) > 0.003
    assert abs(_decided_pitch_shortfall(True)) < 1e-6
