"""The ground under a UAV follower: the plant's contact and the follower's vertical lift-off (agents/ground.py)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from agents.follower_core import FollowerCore
from agents.ground import (
    LOW_ALTITUDE_BAND_M,
    Ground,
    ground_at,
    hold_altitude_input,
    lift_off_input,
    slots_below_ground,
    take_off_ground,
)
from agents.leader_core import LeaderTrajectory
from agents.models import UavTranslationalModel
from agents.mpc import ControlDecision, FormationMpc
from agents.scenario import BUILTIN_SCENARIO_DIR, load_scenario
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


def test_the_lift_off_is_level_climbing_and_inside_the_box() -> None:
    # At rest the climb-rate loop asks for k_v v_climb = 2 m/s^2, more than the box's 4 N gives: full thrust, level.
    u = lift_off_input(MODEL, GROUND, AT_REST)
    np.testing.assert_array_equal(u, [MODEL.input_upper[0], 0.0, 0.0, 0.0])
    climbing = AT_REST.copy()
    climbing[5] = GROUND.climb_rate_mps
    assert lift_off_input(MODEL, GROUND, climbing)[0] == pytest.approx(0.0, abs=1e-12)  # at the climb rate: hover
    too_fast = AT_REST.copy()
    too_fast[5] = 3.0 * GROUND.climb_rate_mps
    np.testing.assert_array_equal(lift_off_input(MODEL, GROUND, too_fast), [MODEL.input_lower[0], 0.0, 0.0, 0.0])
    for vz in np.linspace(-5.0, 5.0, 41):
        state = AT_REST.copy()
        state[5] = vz
        applied = lift_off_input(MODEL, GROUND, state, np.array([0.0, 0.0, float(vz)]))
        assert np.all(applied >= MODEL.input_lower) and np.all(applied <= MODEL.input_upper)
        assert np.all(applied[1:] == 0.0)  # level, whatever the speed and the disturbance


def test_the_lift_off_beats_the_drag_and_the_known_disturbance() -> None:
    dragged = dataclasses.replace(MODEL, linear_drag_per_s=1.0)
    state = AT_REST.copy()
    state[5] = GROUND.climb_rate_mps  # at the climb rate the loop asks only for what holds it: k_d v_z - w_z
    assert lift_off_input(dragged, GROUND, state)[0] == pytest.approx(MODEL.mass_kg * 1.0, rel=1e-12)
    w = np.array([0.0, 0.0, 0.4])
    assert lift_off_input(dragged, GROUND, state, w)[0] == pytest.approx(MODEL.mass_kg * 0.6, rel=1e-12)


def _core_on(ground: Ground) -> FollowerCore:
    scenario = load_scenario(EX2)
    return FollowerCore(scenario, 1, ground=ground)


def test_a_follower_lifts_off_until_the_clearance_then_flies_the_formation() -> None:
    # A real autopilot's ground is where it says (+0.85 m seen on PX4 SIH): the lift-off starts from there.
    ground = Ground(0.85)
    core = _core_on(ground)
    state = np.array([10.0, 0.0, 0.85, 0.0, 0.0, 0.0])
    first = core.decide(state)
    assert first.lift_off and np.all(first.input[1:] == 0.0) and first.input[0] > 0.0
    state[2] = ground.altitude_m + ground.clearance_m - 1e-6
    assert core.decide(state).lift_off
    state[2] = ground.altitude_m + ground.clearance_m
    cleared = core.decide(state)
    assert not core.lifting
    # Still low (within the band): 10 m from its slot the formation asks for a tilt, but not one that sinks it.
    assert _vertical_thrust(cleared.input) >= WEIGHT_N * (1.0 - 1e-9) or cleared.input[0] <= 0.0
    assert np.max(np.abs(cleared.input[1:3])) > 0.05
    state[2] = ground.altitude_m + LOW_ALTITUDE_BAND_M + 1.0  # high enough: the formation's command as it is
    high = core.decide(state)
    assert not high.lift_off and np.max(np.abs(high.input[1:3])) > 0.1
    state[2] = ground.altitude_m  # back on the ground: it lifts off level again
    again = core.decide(state)
    assert again.lift_off and core.lifting and np.all(again.input[1:] == 0.0)


def test_near_the_ground_a_climbing_command_keeps_its_height_and_stays_in_the_box() -> None:
    # Lemma 1's first command, +4 N at roll and pitch 0.5 rad, lifts only 22.9 N of the 25.7 N weight.
    u = np.array([4.0, 0.5, 0.5, 0.1])
    assert _vertical_thrust(u) < WEIGHT_N
    shaped = hold_altitude_input(MODEL, u)
    assert shaped is not None
    # Bisection to 2^-50 of the tilt: the vertical thrust meets the weight within 1e-9 N.
    assert _vertical_thrust(shaped) == pytest.approx(WEIGHT_N, abs=1e-9)
    assert shaped[0] == u[0] and shaped[3] == u[3]  # thrust and yaw kept
    assert shaped[1] / u[1] == pytest.approx(shaped[2] / u[2], rel=1e-12)  # one factor: the tilt keeps its direction
    assert hold_altitude_input(MODEL, np.array([-1.0, 0.5, 0.5, 0.0])) is None  # asks to sink: the floor's business
    assert hold_altitude_input(MODEL, np.array([4.0, 0.1, 0.1, 0.0])) is None  # holds its height as it is
    grid = [np.linspace(lo, hi, 7) for lo, hi in zip(MODEL.input_lower, MODEL.input_upper, strict=True)]
    for values in itertools.product(*grid):
        u = np.array(values)
        applied = hold_altitude_input(MODEL, u)
        applied = u if applied is None else applied
        assert np.all(applied >= MODEL.input_lower) and np.all(applied <= MODEL.input_upper)
        if u[0] > 0.0:
            assert _vertical_thrust(applied) >= WEIGHT_N - 1e-9


def test_no_lift_off_for_a_vehicle_found_flying_or_the_paper_world() -> None:
    core = _core_on(Ground(0.0))
    core.set_ground(None)  # the vehicle was armed already: no ground known
    assert not core.decide(np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.0])).lift_off
    assert core.mpc.min_altitude_m is None
    assert ground_at(load_scenario(EX2).agent(1), None) is None
    assert ground_at(load_scenario(SCENARIOS / "ex1.toml").agent(1), 0.0) is None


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
    # Follower 1's first commands tilt 0.5 rad: with the ground and no lift-off it sits on the ground for ~9 s
    # (measured: 17 m from its place at t = 10 s); lifting off first it is within centimetres by t = 10 s
    # (measured 4.2e-3 m; the paper's world without a ground: 4e-3 m). Bounds: 0.1 m and 1 m, far from both.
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
                             mpc=FormationMpc(spec, scenario.timing, scenario.mpc))
    unfloored.mpc.min_altitude_m = None  # the ground without its floor
    sink, _ = _dive(unfloored, 25.0)
    assert sink > 3.0


def test_the_scenario_floor_wins_over_the_ground() -> None:
    scenario = load_scenario(EX2)
    spec = scenario.agent(1)
    own = dataclasses.replace(scenario, mpc=dataclasses.replace(scenario.mpc, min_altitude_m=2.0))
    assert FollowerCore(own, 1, ground=take_off_ground(spec)).mpc.min_altitude_m == 2.0
    assert FollowerCore(scenario, 1).mpc.min_altitude_m is None  # the paper's world: no ground, no floor


def test_a_level_command_at_the_ground_is_left_alone_and_a_tilted_one_lifts_off_again() -> None:
    # A formation whose slot is at the ground asks for a level hover there: no lift-off loop. A tilted command on
    # the ground (the vehicle touched down under one) would freeze PX4 SIH or tip a real airframe: lift off level.
    ground = Ground(0.0)
    core = _core_on(ground)
    core.lifting = False  # the first lift-off is over
    at_rest = np.zeros(6)
    level = ControlDecision(np.array([0.0, 0.0, 0.0, 0.02]), "mpc", 0.0, 1, True, True, 0.0)
    assert core._near_ground(at_rest, level) is level and not core.lifting
    tilted = dataclasses.replace(level, input=np.array([2.0, 0.2, 0.0, 0.0]))
    again = core._near_ground(at_rest, tilted)
    assert again.lift_off and core.lifting and np.all(again.input[1:] == 0.0)
    climbing = at_rest.copy()
    climbing[5] = 0.5  # leaving the ground: not resting
    core.lifting = False
    shaped = core._near_ground(climbing, tilted)
    assert not core.lifting and shaped.input[1] > 0.0  # the band's rule only: tilt kept, scaled to hold height


def test_the_slots_going_below_the_ground_are_found_from_the_first_instant_they_do() -> None:
    # Example 2's leader descends: xi_0's altitude is below 0 (every follower starts at z = 0, Delta_z = 0)
    # first at t = 64.2 s; a 64 s run stays above, and the paper's Example 1 has no UAV and no ground.
    ex2 = load_scenario(BUILTIN_SCENARIO_DIR / "ex2.toml")
    assert slots_below_ground(ex2, 64.1) is None
    found = slots_below_ground(ex2, 300.0)
    assert found is not None
    t_s, agents = found
    assert agents == [1, 2, 3, 4, 5] and t_s == pytest.approx(64.2, abs=1e-9)
    trajectory = LeaderTrajectory.of(ex2)
    assert trajectory.at(t_s)[2] < 0.0 <= trajectory.at(t_s - 0.1)[2]  # the first one, on the 0.1 s grid
    # Follower 3's slot 10 m higher: xi_0's lowest altitude over 300 s is -9.56 m, so it never goes below.
    up = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    lifted = dataclasses.replace(ex2, agents=tuple(
        dataclasses.replace(a, displacement=a.displacement + up) if a.id == 3 else a for a in ex2.agents))
    assert slots_below_ground(lifted, 300.0) == (t_s, [1, 2, 4, 5])
    assert slots_below_ground(load_scenario(BUILTIN_SCENARIO_DIR / "ex1.toml"), 300.0) is None
