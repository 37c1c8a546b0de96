"""The optional altitude floor (``FormationMpc(min_altitude_m=...)``, ``agents.control.altitude_guard``).

Without it, Example 2's follower 1 started 60 m up and 40 m aside dives ~29 m below its take-off height (0 m) on
its way to the formation: the sliding surface asks for a descent speed equal to the height error and +4 N brakes
at only 1.5 m/s^2. The guard brakes (full level thrust) whenever the held input would leave the vehicle unable
to stop above the floor; a state it can stop from stays so, whatever the controller asks.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.control import altitude_guard
from agents.scenario import Scenario
from sim.world.dynamics import Plant
from sim.world.reference import run_reference


def _braking_mps2(spec) -> float:
    return float(spec.input_upper[0]) / float(spec.model_params["mass_kg"])  # u_F_max / m, level


def test_any_controller_behind_the_guard_stays_above_the_floor(ex2: Scenario) -> None:
    # An adversarial controller: random inputs anywhere in the box (including minimum thrust at full tilt, the
    # fastest way down), each held one MPC period, from random states it can still stop from.
    spec = ex2.agent(1)
    model = spec.model()
    hold_s = ex2.timing.mpc_period_s
    rng = np.random.default_rng(2026)
    floor_m = 0.0
    braked = 0
    for _ in range(40):
        sink = rng.uniform(0.0, 15.0)
        z0 = floor_m + sink**2 / (2.0 * _braking_mps2(spec)) + rng.uniform(0.0, 30.0)
        plant = Plant.for_agent(spec)
        plant.state = np.array([*rng.uniform(-50, 50, 2), z0, *rng.uniform(-5, 5, 2), -sink])
        lowest = z0
        for _ in range(150):
            u = spec.input_lower + (spec.input_upper - spec.input_lower) * rng.random(4)
            u[0] = spec.input_lower[0] if rng.random() < 0.5 else u[0]  # often as low as the box allows
            brake = altitude_guard(model, plant.state, u, floor_m, hold_s)
            braked += brake is not None
            # Fine steps: the lowest point inside a move counts, not only its end.
            for _ in range(10):
                plant.advance(u if brake is None else brake, hold_s / 10)
                lowest = min(lowest, plant.state[2])
        # 1e-9 m: the guard's check is exact for the truth model (constant acceleration over the move).
        assert lowest >= floor_m - 1e-9
    assert braked > 100  # the guard really had to act


def test_the_guard_lets_safe_inputs_through_and_needs_the_uav_model(ex1: Scenario, ex2: Scenario) -> None:
    spec = ex2.agent(1)
    model = spec.model()
    hover_high = np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0])
    assert altitude_guard(model, hover_high, np.zeros(4), 0.0, 0.2) is None
    falling_low = np.array([0.0, 0.0, 5.0, 0.0, 0.0, -5.0])  # needs 8.2 m to stop at 1.5 m/s^2
    brake = altitude_guard(model, falling_low, np.zeros(4), 0.0, 0.2)
    assert brake is not None and brake[0] == spec.input_upper[0] and np.all(brake[1:] == 0.0)
    with pytest.raises(ValueError, match="UAV"):
        altitude_guard(ex1.agent(1).model(), np.zeros(3), np.zeros(1), 0.0, 0.2)


def test_far_above_and_aside_the_closed_loop_stays_above_its_take_off_height(ex2: Scenario) -> None:
    import dataclasses

    far = dataclasses.replace(ex2.agent(1), initial_state=np.array([50.0, 0.0, 60.0, 0.0, 0.0, 0.0]))
    floored = dataclasses.replace(ex2.mpc, min_altitude_m=0.0)  # [mpc] min_altitude_m: the take-off height 0 m
    scenario = dataclasses.replace(ex2, agents=(far, *ex2.agents[1:]), mpc=floored)
    duration_s = 40.0  # measured: error < 0.1 at 31.6 s (without the floor: 27.6 s, and 28.6 m below 0 at worst)
    result = run_reference(scenario, duration_s=duration_s)
    rows = [r for r in result.log.rows if r["agent"] == 1]
    assert min(r["x_2"] for r in rows) >= -1e-6
    assert any(r["source"] == "altitude_guard" for r in rows)
    assert rows[-1]["formation_error"] < 0.1 < rows[0]["formation_error"] / 100
