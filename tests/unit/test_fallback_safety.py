"""The fallback (Lemma 1, eq. 17) never pushes a UAV further from its target, across Example 2's state space.

Found against ArduCopter SITL: a vehicle 57 m above its target got u_F = +4 N (the bound) at every instant and
climbed to 131 m, because the UAV's G^{-1} took the norm of a thrust vector that pointed down. Here every case
places follower 1 of ``deploy/scenarios/ex2.toml`` somewhere in its state space (far above, far below, far
aside, fast, or all at once) and checks, under the input the fallback applies:

- d|s|^2/dt < 0 whenever some input of the box makes it negative (V = |s|^2 / 2 of (16b) never rises when it
  could fall), with the rate derived here from the truth model (``sim/world/dynamics.py``) and the leader's motion,
  independently of ``agents/control.py``'s terms;
- far above (at rest or climbing), the vertical part of the thrust is below the weight; far below (at rest or
  sinking), above it.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from agents.control import feasible_control, tracking_terms
from agents.scenario import AgentSpec, Scenario
from sim.world.dynamics import Plant

FAR_ABOVE_M = (10.0, 20.0, 57.0, 100.0)
FAR_BELOW_M = (-10.0, -20.0, -57.0, -100.0)
ASIDE_M = (-100.0, -30.0, 30.0, 100.0)
SPEEDS_MPS = (-30.0, -10.0, 10.0, 30.0)
# A case counts as "V could fall" only when the box's best rate is clearly negative: far from the formation the
# rates here are O(1..1e4) (m/s)^2/s, so 1e-3 separates a real descent direction from rounding.
CLEAR_RATE = 1e-3


def _estimates(scenario: Scenario, spec: AgentSpec, which: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xi_hat, S_hat, Delta_hat): converged (the true leader at t = 0) or the run's start (all zero)."""
    rn = spec.initial_state.shape[0]
    if which == "converged":
        return scenario.leader_initial_state.copy(), scenario.leader_dynamics_matrix.copy(), spec.displacement.copy()
    return np.zeros(rn), np.zeros((rn, rn)), np.zeros(rn)


def _rate_of_squared_sliding(spec: AgentSpec, state: np.ndarray, u: np.ndarray, xi_hat: np.ndarray,
                             s_hat: np.ndarray, delta_hat: np.ndarray) -> float:
    """d|s|^2/dt with s = (v - v_ref) + lambda (p - p_ref), ref = xi_hat + Delta_hat moving as xi_hat' = S_hat xi_hat.

    The acceleration is the truth model's (sim/world/dynamics.py), not the prediction model's.
    """
    plant = Plant.for_agent(spec)
    plant.state = state.copy()
    acceleration = plant.uav_acceleration(u)
    lam = float(spec.sliding_lambdas[0])
    reference = xi_hat + delta_hat
    reference_rate = s_hat @ xi_hat  # Delta_hat is held: only the leader estimate moves
    error_p, error_v = state[:3] - reference[:3], state[3:] - reference[3:]
    s = error_v + lam * error_p
    s_rate = (acceleration - reference_rate[3:]) + lam * (state[3:] - reference_rate[:3])
    return float(2.0 * s @ s_rate)


def _box_samples(spec: AgentSpec) -> np.ndarray:
    """A dense grid of the input box (5 values per axis, corners included) plus seeded random points."""
    lo, hi = spec.input_lower, spec.input_upper
    grid = np.array(list(itertools.product(*[np.linspace(lo[j], hi[j], 5) for j in range(4)])))
    rng = np.random.default_rng(57)
    return np.vstack([grid, lo + (hi - lo) * rng.random((400, 4))])


def _cases() -> list[tuple[str, np.ndarray]]:
    """(label, offset of [position; velocity] from the target) over Example 2's state space."""
    cases: list[tuple[str, np.ndarray]] = []
    for dz in FAR_ABOVE_M + FAR_BELOW_M:
        cases.append((f"dz={dz:+.0f}", np.array([0.0, 0.0, dz, 0.0, 0.0, 0.0])))
        cases.append((f"dz={dz:+.0f},vz=+5", np.array([0.0, 0.0, dz, 0.0, 0.0, 5.0])))
        cases.append((f"dz={dz:+.0f},vz=-5", np.array([0.0, 0.0, dz, 0.0, 0.0, -5.0])))
    for axis, d in itertools.product((0, 1), ASIDE_M):
        offset = np.zeros(6)
        offset[axis] = d
        cases.append((f"aside{'xy'[axis]}={d:+.0f}", offset))
    for axis, v in itertools.product((3, 4, 5), SPEEDS_MPS):
        offset = np.zeros(6)
        offset[axis] = v
        cases.append((f"v{'xyz'[axis - 3]}={v:+.0f}", offset))
    # Wishes that would need an upside-down attitude: far above and far aside, or diving fast far below.
    for dz, d in itertools.product((20.0, 57.0, 100.0), (30.0, -100.0)):
        cases.append((f"dz={dz:+.0f},dx={d:+.0f}", np.array([d, 0.0, dz, 0.0, 0.0, 0.0])))
        cases.append((f"dz={dz:+.0f},dy={d:+.0f},vx=+10", np.array([0.0, d, dz, 10.0, 0.0, 0.0])))
    for dz in (-57.0, -100.0):
        cases.append((f"dz={dz:+.0f},vz=-30,dx=+30", np.array([30.0, 0.0, dz, 0.0, 0.0, -30.0])))
    return cases


CASES = _cases()


@pytest.mark.parametrize("estimates", ["converged", "initial"])
def test_fallback_never_makes_the_sliding_variable_grow_when_it_could_shrink(ex2: Scenario, estimates: str) -> None:
    spec = ex2.agent(1)
    model = spec.model()
    xi_hat, s_hat, delta_hat = _estimates(ex2, spec, estimates)
    samples = _box_samples(spec)
    descending = rising = 0
    for label, offset in CASES:
        state = xi_hat + delta_hat + offset
        terms = tracking_terms(model, state, xi_hat, s_hat, delta_hat, spec.sliding_lambdas)
        result = feasible_control(model, state, terms, spec.control_gain, ex2.mpc.fallback_switching_gain,
                                  ex2.mpc.fallback_saturation_lower)
        assert np.all(result.input >= spec.input_lower) and np.all(result.input <= spec.input_upper), label
        applied = _rate_of_squared_sliding(spec, state, result.input, xi_hat, s_hat, delta_hat)
        best_sampled = min(_rate_of_squared_sliding(spec, state, u, xi_hat, s_hat, delta_hat) for u in samples)
        if best_sampled < -CLEAR_RATE:
            descending += 1
            assert applied < 0.0, (label, result.input, applied, best_sampled)
        else:
            # No input makes V fall (e.g. moving away fast: s = e_v + lambda e_p grows with e_p whatever the
            # thrust): then V rises no faster than under the best sampled input (rounding aside).
            rising += 1
            assert applied <= best_sampled + 1e-9 * (1.0 + abs(best_sampled)), (label, applied, best_sampled)
        if result.repaired:  # (17) replaced by the box's steepest descent of V: no sampled input does better
            assert applied <= best_sampled + 1e-9 * (1.0 + abs(best_sampled)), label
    assert descending > 20 and rising > 5  # both regimes were exercised


def _vertical_thrust_n(spec: AgentSpec, u: np.ndarray) -> float:
    """The world-z component of the thrust, (m g + u_F) cos(phi) cos(theta) (r_z of Example 2)."""
    mass, g = float(spec.model_params["mass_kg"]), float(spec.model_params["gravity_mps2"])
    return (mass * g + u[0]) * np.cos(u[1]) * np.cos(u[2])


@pytest.mark.parametrize("estimates", ["converged", "initial"])
@pytest.mark.parametrize("dz", FAR_ABOVE_M + FAR_BELOW_M)
@pytest.mark.parametrize("vz", [0.0, 5.0, 20.0])
@pytest.mark.parametrize("dxy", [(0.0, 0.0), (5.0, -5.0)])
def test_far_above_thrust_is_below_the_weight_and_far_below_above_it(
    ex2: Scenario, estimates: str, dz: float, vz: float, dxy: tuple[float, float]
) -> None:
    # Velocity away from the target (climbing when above, sinking when below): the SITL case climbed at ~2 m/s.
    spec = ex2.agent(1)
    model = spec.model()
    xi_hat, s_hat, delta_hat = _estimates(ex2, spec, estimates)
    offset = np.array([dxy[0], dxy[1], dz, 0.0, 0.0, np.sign(dz) * vz])
    state = xi_hat + delta_hat + offset
    terms = tracking_terms(model, state, xi_hat, s_hat, delta_hat, spec.sliding_lambdas)
    result = feasible_control(model, state, terms, spec.control_gain, ex2.mpc.fallback_switching_gain,
                              ex2.mpc.fallback_saturation_lower)
    weight = float(spec.model_params["mass_kg"]) * float(spec.model_params["gravity_mps2"])
    vertical = _vertical_thrust_n(spec, result.input)
    if dz > 0.0:
        assert vertical < weight, (result.input, vertical)
        assert result.input[0] == spec.input_lower[0]  # the thrust at its lower bound, not its upper one
    else:
        assert vertical > weight, (result.input, vertical)


def test_the_sitl_case_no_longer_climbs(ex2: Scenario) -> None:
    # The reported numbers: u_F = -4 N at 3-5 m above, +1.39 N at 10 m, +4 N at 20 m and 57 m (converged
    # estimates, vehicle at rest). Now u_F = -4 N at every height from 5 m up, and never rises with height.
    spec = ex2.agent(1)
    model = spec.model()
    xi_hat, s_hat, delta_hat = _estimates(ex2, spec, "converged")
    thrusts = []
    for dz in (3.0, 4.0, 5.0, 10.0, 20.0, 57.0, 100.0, 131.0):
        state = xi_hat + delta_hat + np.array([0.0, 0.0, dz, 0.0, 0.0, 0.0])
        terms = tracking_terms(model, state, xi_hat, s_hat, delta_hat, spec.sliding_lambdas)
        result = feasible_control(model, state, terms, spec.control_gain, ex2.mpc.fallback_switching_gain,
                                  ex2.mpc.fallback_saturation_lower)
        thrusts.append(result.input[0])
        if dz >= 5.0:
            assert result.input[0] == spec.input_lower[0], (dz, result.input)
    assert all(later <= earlier for earlier, later in itertools.pairwise(thrusts))
