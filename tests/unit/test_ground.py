"""The ground under a UAV follower: the truth plant's contact and the follower's lift-off rule (agents/ground.py)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from agents.follower_core import FollowerCore
from agents.ground import LIFT_MARGIN, Ground, lift_off_input, take_off_ground
from agents.models import UavTranslationalModel
from agents.mpc import FormationMpc
from agents.scenario import load_scenario
from sim.world.dynamics import Plant
from sim.world.reference import ClosedLoop
from tests.conftest import SCENARIOS

EX2 = SCENARIOS / "ex2.toml"
MODEL = load_scenario(EX2).agent(1).model()
assert isinstance(MODEL, UavTranslationalModel)
WEIGHT_N = MODEL.mass_kg * MODEL.gravity_mps2
AT_REST = np.zeros(6)
GROUND = Ground(0.0)


def _vertical_thrust(u: np.ndarray) -> float:
    return (WEIGHT_N + u[0]) * math.cos(u[1]) * math.cos(u[2])


def test_the_full_tilt_of_lemma_1_is_scaled_to_lift_at_the_margin() -> None:
    # Example 2's first fallback command: +4 N at roll and pitch 0.5 rad lifts only 22.9 N of the 25.7 N weight.
    u = np.array([4.0, 0.5, 0.5, 0.1])
    assert _vertical_thrust(u) < WEIGHT_N
    shaped = lift_off_input(MODEL, GROUND, AT_REST, u)
    assert shaped is not None
    # Bisection to 2^-50 of the tilt: the vertical thrust meets the margin within 1e-9 N.
    assert _vertical_thrust(shaped) == pytest.approx((1.0 + LIFT_MARGIN) * WEIGHT_N, abs=1e-9)
    assert shaped[0] == u[0] and shaped[3] == u[3]  # thrust and yaw kept
    assert shaped[1] / u[1] == pytest.approx(shaped[2] / u[2], rel=1e-12)  # one factor: the tilt keeps its direction
    assert 0.0 < shaped[1] < u[1]


def test_no_change_in_flight_when_not_climbing_or_already_lifting() -> None:
    tilted = np.array([4.0, 0.5, 0.5, 0.0])
    above = AT_REST.copy()
    above[2] = GROUND.contact_tolerance_m + 1e-3
    assert lift_off_input(MODEL, GROUND, above, tilted) is None  # flying: the MPC's command stands
    assert lift_off_input(MODEL, GROUND, AT_REST, np.array([-1.0, 0.5, 0.5, 0.0])) is None  # asks to stay down
    assert lift_off_input(MODEL, GROUND, AT_REST, np.array([0.0, 0.3, 0.0, 0.0])) is None  # F = m g: no climb
    assert lift_off_input(MODEL, GROUND, AT_REST, np.array([4.0, 0.1, 0.1, 0.0])) is None  # lifts as it is


def test_a_small_climb_wish_is_levelled_so_that_it_lifts() -> None:
    # F = m g + 0.5 N is less than (1 + margin) m g: only a level attitude puts all of it upward.
    shaped = lift_off_input(MODEL, GROUND, AT_REST, np.array([0.5, 0.4, -0.3, 0.05]))
    assert shaped is not None and _vertical_thrust(shaped) > WEIGHT_N
    assert abs(shaped[1]) < 1e-6 and abs(shaped[2]) < 1e-6


def test_over_the_whole_input_box_every_climb_wish_lifts_and_stays_in_the_box() -> None:
    grid = [np.linspace(lo, hi, 9) for lo, hi in zip(MODEL.input_lower, MODEL.input_upper, strict=True)]
    for values in itertools.product(*grid):
        u = np.array(values)
        shaped = lift_off_input(MODEL, GROUND, AT_REST, u)
        applied = u if shaped is None else shaped
        assert np.all(applied >= MODEL.input_lower) and np.all(applied <= MODEL.input_upper)
        if WEIGHT_N + u[0] > WEIGHT_N:  # it asks to climb: the applied command lifts off
            assert _vertical_thrust(applied) > WEIGHT_N - 1e-9
        else:
            assert shaped is None


def test_the_plant_rests_lifts_and_lands_on_its_ground() -> None:
    spec = load_scenario(EX2).agent(1)
    plant = Plant.for_agent(spec, ground=True)
    assert plant.ground_altitude_m == spec.initial_state[2]
    plant.advance(np.array([4.0, 0.5, 0.5, 0.0]), 1.0)  # vertical thrust below the weight: it rests, exactly
    np.testing.assert_array_equal(plant.state, spec.initial_state)
    plant.advance(np.array([2.0, 0.0, 0.0, 0.0]), 1.0)  # lifts: 2 N / 2.618 kg up for 1 s
    assert plant.state[2] == pytest.approx(0.5 * 2.0 / spec.model_params["mass_kg"], rel=1e-12)
    plant.advance(np.array([-4.0, 0.0, 0.0, 0.0]), 5.0)  # falls back and stops at the ground
    assert plant.state[2] == spec.initial_state[2] and np.all(plant.state[3:] == 0.0)
    free = Plant.for_agent(spec)
    free.advance(np.array([-4.0, 0.0, 0.0, 0.0]), 1.0)
    assert free.state[2] < -0.5  # the paper's world has no ground


def test_in_flight_the_plant_with_a_ground_is_the_plant_without() -> None:
    spec = load_scenario(EX2).agent(2)
    with_ground, without = Plant.for_agent(spec, ground=True), Plant.for_agent(spec)
    for plant in (with_ground, without):
        plant.state = plant.state + np.array([0.0, 0.0, 5.0, 0.3, -0.2, 0.1])
        plant.advance(np.array([1.0, 0.2, -0.1, 0.05]), 0.2)
    np.testing.assert_allclose(with_ground.state, without.state, rtol=0.0, atol=1e-12)  # frame flips: exact


def test_only_uav_followers_have_a_ground() -> None:
    ex1 = load_scenario(SCENARIOS / "ex1.toml")
    assert take_off_ground(ex1.agent(1)) is None
    assert take_off_ground(load_scenario(EX2).agent(3)) == Ground(0.0)


def _formation_error_at(loop: ClosedLoop, agent_index: int, t_s: float) -> tuple[float, float]:
    """Run the loop to t_s; the agent's position error to the leader + displacement, and its lowest altitude."""
    scenario = loop.scenario
    loop.start()
    lowest = math.inf
    while loop.t_s < t_s - 1e-9:
        loop.step()
        lowest = min(lowest, float(loop.plants[agent_index].state[2]))
    spec = scenario.agents[agent_index]
    wanted = loop.leader.state[:3] + spec.displacement[:3]
    return float(np.linalg.norm(loop.plants[agent_index].state[:3] - wanted)), lowest


def test_example_2_on_the_ground_lifts_off_instead_of_sitting_for_seconds() -> None:
    # Follower 1's first commands tilt 0.5 rad: with the ground and no lift-off rule it sits on the ground for ~9 s
    # (measured: 17 m from its place at t = 10 s); with the rule it is within centimetres by t = 10 s (measured
    # 5e-3 m; the paper's world without a ground: 4e-3 m). Bounds: 0.1 m and 1 m, far from both.
    scenario = load_scenario(EX2)
    lifted = ClosedLoop(scenario, seed=scenario.seed, ground=True)
    error, lowest = _formation_error_at(lifted, 0, 10.0)
    assert error < 0.1 and lowest >= 0.0
    assert lifted.followers[0].lift_offs >= 1
    sitting = ClosedLoop(scenario, seed=scenario.seed, ground=True)
    sitting.followers[0] = FollowerCore(scenario, 1)  # the plant's ground, but a follower that ignores it
    error, _ = _formation_error_at(sitting, 0, 10.0)
    assert error > 1.0


def _dive(follower: FollowerCore | None, duration_s: float) -> tuple[float, float]:
    """Example 2 on the ground with follower 1 started 60 m up and 40 m aside (its ground stays at 0 m).

    Returns follower 1's fastest sink within 0.5 m of the ground, and its formation error at the end.
    """
    scenario = load_scenario(EX2)
    loop = ClosedLoop(scenario, seed=scenario.seed, ground=True)
    if follower is not None:
        loop.followers[0] = follower
    loop.plants[0].state = np.array([50.0, 0.0, 60.0, 0.0, 0.0, 0.0])
    loop.start()
    fastest_sink = 0.0
    while loop.t_s < duration_s - 1e-9:
        before = loop.plants[0].state.copy()
        loop.step()
        if before[2] <= 0.5:
            fastest_sink = max(fastest_sink, -float(before[5]))
    wanted = loop.leader.state[:3] + scenario.agent(1).displacement[:3]
    return fastest_sink, float(np.linalg.norm(loop.plants[0].state[:3] - wanted))


def test_a_follower_on_a_ground_never_meets_it_at_speed() -> None:
    # The ground is the altitude floor by default (FollowerCore): the guard keeps every state one from which
    # full level thrust (u_F,max / m = 1.53 m/s^2) stops above the floor, so within 0.5 m of it the vehicle sinks
    # at most sqrt(2 * 1.53 * 0.5) = 1.24 m/s (the truth plant has the guard's model: no drag, no lag), and it
    # still reaches the formation. Measured: 1.11 m/s, and 0.8 mm from its place at 40 s; without the floor it
    # hits the ground at 9.4 m/s (bound: 3 m/s).
    scenario = load_scenario(EX2)
    spec = scenario.agent(1)
    floored = FollowerCore(scenario, 1, ground=take_off_ground(spec))
    assert floored.mpc.min_altitude_m == 0.0
    braking_mps2 = float(spec.input_upper[0]) / float(spec.model_params["mass_kg"])
    sink, error = _dive(floored, 40.0)
    assert sink <= math.sqrt(2.0 * braking_mps2 * 0.5) + 1e-6
    assert error < 0.1
    unfloored = FollowerCore(scenario, 1, ground=take_off_ground(spec),
                             mpc=FormationMpc(spec, scenario.timing, scenario.mpc, min_altitude_m=None))
    sink, _ = _dive(unfloored, 25.0)
    assert sink > 3.0


def test_the_scenario_floor_wins_over_the_ground() -> None:
    scenario = load_scenario(EX2)
    spec = scenario.agent(1)
    own = dataclasses.replace(scenario, mpc=dataclasses.replace(scenario.mpc, min_altitude_m=2.0))
    assert FollowerCore(own, 1, ground=take_off_ground(spec)).mpc.min_altitude_m == 2.0
    assert FollowerCore(scenario, 1).mpc.min_altitude_m is None  # the paper's world: no ground, no floor
