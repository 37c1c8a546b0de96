"""Lemma 1's feasible control (17) and the Lyapunov constraint (16g), on seeded random states and estimates."""

from __future__ import annotations

import numpy as np
import pytest

from agents.control import feasible_control, lyapunov_margin, tracking_terms
from agents.mpc import FormationMpc
from agents.scenario import Scenario

CASES = 400


def _random_instant(rng: np.random.Generator, scenario: Scenario, agent_id: int, scale: float):
    spec = scenario.agent(agent_id)
    rn = spec.initial_state.shape[0]
    state = spec.initial_state + scale * rng.normal(size=rn)
    xi_hat = scenario.leader_initial_state + scale * rng.normal(size=rn)
    s_hat = scenario.leader_dynamics_matrix + 0.3 * scale * rng.normal(size=(rn, rn))
    delta_hat = spec.displacement + 0.3 * scale * rng.normal(size=rn)
    return spec, state, xi_hat, s_hat, delta_hat


@pytest.mark.parametrize("name", ["ex1", "ex2"])
def test_fallback_meets_bounds_always_and_lyapunov_wherever_feasible(name: str, request: pytest.FixtureRequest) -> None:
    scenario = request.getfixturevalue(name)
    rng = np.random.default_rng(20261213)
    feasible_cases = infeasible_cases = repaired = 0
    for _ in range(CASES):
        agent_id = int(rng.integers(1, scenario.num_followers + 1))
        scale = float(rng.choice([0.05, 0.5, 3.0]))
        spec, state, xi_hat, s_hat, delta_hat = _random_instant(rng, scenario, agent_id, scale)
        model = spec.model()
        terms = tracking_terms(model, state, xi_hat, s_hat, delta_hat, spec.sliding_lambdas)
        result = feasible_control(model, state, terms, spec.control_gain, scenario.mpc.fallback_switching_gain,
                                  scenario.mpc.fallback_saturation_lower)
        assert np.all(result.input >= spec.input_lower) and np.all(result.input <= spec.input_upper)
        margin = lyapunov_margin(model, state, result.input, terms, spec.control_gain)
        # Independent feasibility check: the smallest left side of (16g) over a dense grid of the box.
        grid_best = _grid_minimum(model, state, terms, spec.control_gain, rng)
        if result.lyapunov_feasible:
            feasible_cases += 1
            repaired += result.repaired
            assert result.meets_lyapunov and margin <= 1e-9
        else:
            infeasible_cases += 1
            # Declared infeasible: no sampled input of the box may meet (16g) either.
            assert grid_best > -1e-9
    assert feasible_cases > 20 and infeasible_cases > 5  # both regimes were exercised
    if name == "ex1":
        assert repaired == 0  # affine scalar input: saturating (17) never breaks a feasible (16g)


def _grid_minimum(model, state, terms, control_gain, rng) -> float:
    lo, hi = model.input_lower, model.input_upper
    if model.input_dim == 1:
        candidates = np.linspace(lo[0], hi[0], 201)[:, None]
    else:
        corners = np.array(np.meshgrid(*[np.linspace(lo[j], hi[j], 7) for j in range(model.input_dim)])).reshape(
            model.input_dim, -1).T
        candidates = np.vstack([corners, lo + (hi - lo) * rng.random((500, model.input_dim))])
    return min(lyapunov_margin(model, state, u, terms, control_gain) for u in candidates)


def test_uav_steepest_input_is_the_box_minimiser(ex2: Scenario) -> None:
    # model.steepest_input decides feasibility; check it against dense sampling of the box.
    rng = np.random.default_rng(7)
    model = ex2.agent(1).model()
    lo, hi = model.input_lower, model.input_upper
    samples = lo + (hi - lo) * rng.random((20000, 4))
    for _ in range(30):
        s = rng.normal(size=3)
        best = model.steepest_input(np.zeros(6), s)
        value = s @ model.highest_derivative(np.zeros(6), best)
        sampled = min(s @ model.highest_derivative(np.zeros(6), u) for u in samples[:2000])
        assert value <= sampled + 1e-12


def test_mpc_never_returns_an_input_outside_the_box(ex2: Scenario) -> None:
    rng = np.random.default_rng(3)
    spec = ex2.agent(2)
    mpc = FormationMpc(spec, ex2.timing, ex2.mpc)
    sources = set()
    for _ in range(60):
        _, state, xi_hat, s_hat, delta_hat = _random_instant(rng, ex2, 2, float(rng.choice([0.1, 2.0])))
        decision = mpc.decide(state, xi_hat, s_hat, delta_hat)
        sources.add(decision.source)
        assert np.all(decision.input >= spec.input_lower) and np.all(decision.input <= spec.input_upper)
        assert np.all(np.isfinite(decision.input))
        if decision.source == "mpc":
            model = spec.model()
            terms = tracking_terms(model, state, xi_hat, s_hat, delta_hat, spec.sliding_lambdas)
            assert lyapunov_margin(model, state, decision.input, terms, spec.control_gain) <= 1e-6
    assert "mpc" in sources and "infeasible" in sources
