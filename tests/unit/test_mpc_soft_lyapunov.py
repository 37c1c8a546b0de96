"""Soft (16g): a slack with an exact L1 penalty (``[mpc] lyapunov = "soft"``), against the paper's hard form.

- Far from the formation, where (16g) cannot hold in the box, the soft MPC still solves: from 57 m above its
  target (the ArduCopter SITL case) it returns a solution, not Lemma 1's control, and its first input lowers
  the thrust.
- The penalty is exact where (16g) is feasible: there the soft solution is the hard one (same first input to
  the solver's tolerance) and meets (16g).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from agents.control import feasible_control, lyapunov_margin, lyapunov_rate, tracking_terms
from agents.errors import ScenarioError
from agents.mpc import FormationMpc
from agents.scenario import Scenario, load_scenario

# The SQP stops at 1e-6 (agents/mpc.py: SQP_TOLERANCE); warm-started solves of the same problem agree with a
# tight IPOPT solve to ~1e-5 of the input range (bench/mpc.py). Two forms of one problem: 1e-4 of the range.
SAME_SOLUTION = 1e-4


def _mpc(scenario: Scenario, agent_id: int, lyapunov: str) -> FormationMpc:
    spec = scenario.agent(agent_id)
    return FormationMpc(spec, scenario.timing, dataclasses.replace(scenario.mpc, lyapunov=lyapunov))


def _fresh(mpc: FormationMpc) -> FormationMpc:
    """Forget the warm start, so each decision depends only on its own instant."""
    mpc._warm_u = mpc._warm_lam_x = mpc._warm_lam_g = None
    return mpc


def _converged(scenario: Scenario, agent_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    spec = scenario.agent(agent_id)
    return scenario.leader_initial_state, scenario.leader_dynamics_matrix, spec.displacement


@pytest.mark.parametrize("height_m", [10.0, 20.0, 57.0, 100.0])
def test_soft_solves_far_above_and_lowers_thrust_where_hard_falls_back(ex2: Scenario, height_m: float) -> None:
    spec = ex2.agent(1)
    xi_hat, s_hat, delta_hat = _converged(ex2, 1)
    state = xi_hat + delta_hat + np.array([0.0, 0.0, height_m, 0.0, 0.0, 0.0])
    hard = _fresh(_mpc(ex2, 1, "hard")).decide(state, xi_hat, s_hat, delta_hat)
    soft = _fresh(_mpc(ex2, 1, "soft")).decide(state, xi_hat, s_hat, delta_hat)
    assert hard.source == "infeasible" and not hard.lyapunov_feasible  # the paper's form: Lemma 1's control
    assert soft.source == "mpc" and not soft.fallback and not soft.lyapunov_feasible
    assert soft.input[0] < 0.0  # less thrust than hover: the vehicle is sent down, not up
    assert soft.input[0] == pytest.approx(spec.input_lower[0], abs=1e-6)  # as low as the box allows
    model = spec.model()
    terms = tracking_terms(model, state, xi_hat, s_hat, delta_hat, spec.sliding_lambdas)
    assert lyapunov_rate(model, state, soft.input, terms) < 0.0  # V = |s|^2 / 2 falls


def test_soft_solutions_make_v_fall_far_from_the_formation(ex2: Scenario) -> None:
    # Where (16g) is infeasible a soft solution is applied only if V falls whenever some input makes it fall
    # (as the fallback guarantees); check it over offsets in every direction, at rest and moving.
    rng = np.random.default_rng(16)
    spec = ex2.agent(3)
    model = spec.model()
    mpc = _mpc(ex2, 3, "soft")
    xi_hat, s_hat, delta_hat = _converged(ex2, 3)
    solved = 0
    for _ in range(40):
        offset = np.concatenate([rng.uniform(-60.0, 60.0, 3), rng.uniform(-5.0, 5.0, 3)])
        state = xi_hat + delta_hat + offset
        decision = _fresh(mpc).decide(state, xi_hat, s_hat, delta_hat)
        assert np.all(decision.input >= spec.input_lower) and np.all(decision.input <= spec.input_upper)
        terms = tracking_terms(model, state, xi_hat, s_hat, delta_hat, spec.sliding_lambdas)
        fallback = feasible_control(model, state, terms, spec.control_gain, ex2.mpc.fallback_switching_gain,
                                    ex2.mpc.fallback_saturation_lower)
        if lyapunov_rate(model, state, fallback.input, terms) < 0.0:  # some input of the box makes V fall
            assert lyapunov_rate(model, state, decision.input, terms) < 0.0
        solved += decision.source == "mpc"
    assert solved >= 36  # the soft MPC acts nearly everywhere out there (hard: at none of these instants)


@pytest.mark.parametrize("name", ["ex1", "ex2"])
def test_soft_equals_hard_where_the_lyapunov_constraint_is_feasible(name: str, request: pytest.FixtureRequest) -> None:
    scenario: Scenario = request.getfixturevalue(name)
    rng = np.random.default_rng(1613)
    compared = 0
    for agent_id in range(1, scenario.num_followers + 1):
        spec = scenario.agent(agent_id)
        hard, soft = _mpc(scenario, agent_id, "hard"), _mpc(scenario, agent_id, "soft")
        model = spec.model()
        span = spec.input_upper - spec.input_lower
        for _ in range(20):
            xi_hat, s_hat, delta_hat = _converged(scenario, agent_id)
            rn = xi_hat.shape[0]
            # Near the formation (0.05-0.5 off): (16g) is feasible there, active or not.
            state = xi_hat + delta_hat + float(rng.choice([0.05, 0.2, 0.5])) * rng.normal(size=rn)
            h = _fresh(hard).decide(state, xi_hat, s_hat, delta_hat)
            if h.source != "mpc":
                continue
            s = _fresh(soft).decide(state, xi_hat, s_hat, delta_hat)
            assert s.source == "mpc" and s.lyapunov_feasible and s.meets_lyapunov
            terms = tracking_terms(model, state, xi_hat, s_hat, delta_hat, spec.sliding_lambdas)
            assert lyapunov_margin(model, state, s.input, terms, spec.control_gain) <= 1e-6 * (1.0 + h.sliding_norm**2)
            np.testing.assert_allclose(s.input / span, h.input / span, atol=SAME_SOLUTION)
            compared += 1
    assert compared >= 10 * scenario.num_followers


def test_the_scenario_key_selects_the_form_and_rejects_others(tmp_path: Path) -> None:
    source = (Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "ex2.toml").read_text()
    assert load_scenario_text(tmp_path, source).mpc.lyapunov == "hard"  # the paper's form by default
    assert load_scenario_text(tmp_path, source + '\n[mpc]\nlyapunov = "soft"\n').mpc.lyapunov == "soft"
    with pytest.raises(ScenarioError, match="lyapunov"):
        load_scenario_text(tmp_path, source + '\n[mpc]\nlyapunov = "medium"\n')


def load_scenario_text(directory: Path, text: str) -> Scenario:
    path = directory / "scenario.toml"
    path.write_text(text)
    return load_scenario(path)
