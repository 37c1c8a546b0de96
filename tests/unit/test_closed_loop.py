"""Both examples in closed loop (reference simulation): formation reached, inputs in bounds, no NaN.

Thresholds and why they are fair (measured with seed 1, h = 20 ms, delay compensation on):
- Example 1 at 30 s: formation errors 2.5e-5, 2.4e-3, 4.5e-4 (follower 2's drift cos^2(x23) never vanishes,
  so sample-and-hold leaves a residual, Theorem 2's ultimate bound); we require < 1e-2 over the last 5 s.
- Example 2 at 60 s: formation errors 2.3e-4 for every UAV; we require < 2e-3 over the last 10 s.
- Estimation errors reach ~1e-12 (Theorem 1); we require < 1e-6.
- Early on the Lyapunov constraint (16g) is infeasible inside the bounds (DESIGN section 10): the fallback
  is used there and counted; it must stay a minority of instants and stop after the first seconds.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from agents.scenario import Scenario
from sim.world.reference import run_reference


def _check(scenario: Scenario, duration: float, tail_s: float, formation_bound: float, seed: int | None = None):
    result = run_reference(scenario, duration_s=duration, seed=seed)
    rows = result.log.rows
    summary = result.log.summary(duration)
    for agent in summary["agents"]:
        assert agent["input_bound_violations"] == 0
        assert agent["nan_values"] == 0
        assert agent["mpc_fallbacks"] < 0.1 * len([r for r in rows if r["agent"] == agent["id"]])
        assert agent["leader_state_error_final"] < 1e-6
        assert agent["dynamics_error_final"] < 1e-6
        assert agent["displacement_error_final"] < 1e-6
    for r in rows:
        assert all(math.isfinite(r[k]) for k in r if k.startswith(("u_", "x_", "formation")))
        if r["t_s"] >= duration - tail_s:
            assert r["formation_error"] < formation_bound, r
        if r["fallback"]:
            assert r["t_s"] < 5.0, "fallbacks only during the initial transient"
    initial = max(r["formation_error"] for r in rows if r["t_s"] == 0.0)
    assert initial > 50 * formation_bound  # the formation really had to be reached
    return result


def test_example_1_reaches_formation(ex1: Scenario) -> None:
    _check(ex1, 30.0, 5.0, 1e-2)


def test_example_2_reaches_formation(ex2: Scenario) -> None:
    _check(ex2, 60.0, 10.0, 2e-3)


@pytest.mark.parametrize("seed", [2, 3])
def test_example_1_other_seeds(ex1: Scenario, seed: int) -> None:
    _check(ex1, 30.0, 5.0, 1e-2, seed=seed)


# Sensitivity of the choices the paper leaves open (docs/paper-notes.md): each still converges.
@pytest.mark.parametrize(
    "change",
    [
        {"fault_hold_s": 0.02},
        {"fault_hold_s": 1.0},
        {"switching_gain": 0.0},
        {"switching_gain": 0.5, "saturation_lower": 0.2},
        {"initial_gain": 5.0},
        {"delay_compensation": False},
    ],
    ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()),
)
def test_example_1_is_insensitive_to_unstated_choices(ex1: Scenario, change: dict) -> None:  # type: ignore[type-arg]
    scenario = ex1
    if "fault_hold_s" in change:
        scenario = dataclasses.replace(
            scenario,
            weight_faults=tuple(dataclasses.replace(f, hold_s=change["fault_hold_s"]) for f in scenario.weight_faults),
        )
    if "switching_gain" in change:
        scenario = dataclasses.replace(scenario, mpc=dataclasses.replace(
            scenario.mpc, fallback_switching_gain=change["switching_gain"],
            fallback_saturation_lower=change.get("saturation_lower", scenario.mpc.fallback_saturation_lower)))
    if "initial_gain" in change:
        scenario = dataclasses.replace(scenario, agents=tuple(
            dataclasses.replace(a, initial_dynamics_gain=change["initial_gain"],
                                initial_displacement_gain=change["initial_gain"]) for a in scenario.agents))
    if "delay_compensation" in change:
        observer = dataclasses.replace(scenario.observer, delay_compensation=False)
        scenario = dataclasses.replace(scenario, observer=observer)
        # Holding neighbours constant over h leaves an O(h) leader-state error floor (~1e-4 in Example 1),
        # so only the formation bound is checked here.
        result = run_reference(scenario, duration_s=30.0)
        tail = [r for r in result.log.rows if r["t_s"] >= 25.0]
        assert max(r["formation_error"] for r in tail) < 1e-2
        return
    _check(scenario, 30.0, 5.0, 1e-2)


def test_reference_is_deterministic(ex1: Scenario) -> None:
    a = run_reference(ex1, duration_s=5.0).log.rows
    b = run_reference(ex1, duration_s=5.0).log.rows
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        for key, value in ra.items():
            if key not in ("solve_ms", "solve_cpu_ms"):  # measured, not computed
                assert value == rb[key] or (isinstance(value, float) and np.isnan(value) and np.isnan(rb[key]))


def test_solve_times_are_recorded_as_wall_and_cpu(ex1: Scenario) -> None:
    # Every solved instant carries both clocks; an instant decided without the solver (16g infeasible: the
    # Lemma-1 control) carries 0 for both. No bound between the two: on a VM the thread CPU clock can jump.
    result = run_reference(ex1, duration_s=3.0)
    rows = result.log.rows
    solved = [r for r in rows if r["source"] == "mpc"]
    assert solved and all(r["solve_ms"] > 0.0 and 0.0 < r["solve_cpu_ms"] < 1e4 for r in solved)
    assert all(r["solve_ms"] == 0.0 == r["solve_cpu_ms"] for r in rows if r["source"] == "infeasible")
    for agent in result.log.summary(3.0)["agents"]:
        assert agent["mpc_solve_cpu_ms_p50"] > 0.0 and math.isfinite(agent["mpc_solve_cpu_ms_p99"])
