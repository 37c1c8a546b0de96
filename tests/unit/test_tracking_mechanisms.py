"""Tracking real autopilots (agents/tracking.py): the disturbance estimate, the delay-compensated initial state,
the known disturbance in the MPC and Lemma 1, and the closed loop on an autopilot-like in-process plant.

The plant here is written for these tests, independently of ``agents/``: Example 2's UAV whose setpoint acts
``delay_s`` late, whose attitude follows it as a first-order lag, and whose thrust is ``thrust_gain`` times what
the model assumes (a hover-thrust parameter off the truth), the response the simulated vehicle's ``px4`` profile
identified from PX4 SIH (80 ms + 80 ms, true hover 0.98 x MPC_THR_HOVER; ``sim/vehicle/profiles.py``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from agents.control import lyapunov_margin, tracking_terms
from agents.errors import ScenarioError
from agents.models import FollowerModel, thrust_direction
from agents.mpc import FormationMpc
from agents.scenario import Scenario, load_scenario
from agents.tracking import DisturbanceTracker, TrackingSettings, propagate
from sim.world.reference import ClosedLoop
from tests.conftest import SCENARIOS

MASS_KG, GRAVITY = 2.618, 9.81
PX4_DELAY_S, PX4_LAG_S, PX4_THRUST_GAIN = 0.08, 0.08, 1.0 / 0.98


class AutopilotLikePlant:
    """Example 2's UAV (NWU, u = [u_F, phi, theta, psi]) as an autopilot flies it: delayed, lagged, mis-scaled."""

    def __init__(self, state: np.ndarray, delay_s: float, lag_s: float, thrust_gain: float,
                 disturbance: np.ndarray | None = None, dt_s: float = 0.002,
                 thrust_delay_s: float | None = None) -> None:
        self.state = np.asarray(state, dtype=float).copy()
        self.delay_s, self.lag_s, self.thrust_gain, self.dt_s = delay_s, lag_s, thrust_gain, dt_s
        self.thrust_delay_s = delay_s if thrust_delay_s is None else thrust_delay_s
        self.disturbance = np.zeros(3) if disturbance is None else np.asarray(disturbance, dtype=float)
        self.t_s = 0.0
        self._queue: list[tuple[float, np.ndarray]] = []  # (time the attitude acts, setpoint)
        self._thrust_queue: list[tuple[float, float]] = []  # (time the thrust acts, thrust)
        self._setpoint = np.zeros(4)
        self._thrust = 0.0
        self._attitude = np.zeros(3)
        self._last_sent: np.ndarray | None = None

    def advance(self, u: np.ndarray, duration_s: float) -> None:
        """Hold the setpoint u (sent now, if it is new) for ``duration_s``."""
        if self._last_sent is None or not np.array_equal(self._last_sent, u):
            self._last_sent = np.asarray(u, dtype=float).copy()
            self._queue.append((self.t_s + self.delay_s, self._last_sent))
            self._thrust_queue.append((self.t_s + self.thrust_delay_s, float(u[0])))
        steps = max(1, round(duration_s / self.dt_s))
        dt = duration_s / steps
        for _ in range(steps):
            while self._queue and self._queue[0][0] <= self.t_s + 1e-12:
                self._setpoint = self._queue.pop(0)[1]
            while self._thrust_queue and self._thrust_queue[0][0] <= self.t_s + 1e-12:
                self._thrust = self._thrust_queue.pop(0)[1]
            target = self._setpoint[1:]
            if self.lag_s > 0.0:  # the lag's exact response; the step's acceleration at its midpoint attitude
                mid = target + (self._attitude - target) * np.exp(-0.5 * dt / self.lag_s)
                self._attitude = target + (self._attitude - target) * np.exp(-dt / self.lag_s)
            else:
                mid = self._attitude = target.copy()
            thrust_n = self.thrust_gain * (MASS_KG * GRAVITY + self._thrust)
            a = np.array([0.0, 0.0, -GRAVITY]) + thrust_direction(*mid) * thrust_n / MASS_KG
            a = a + self.disturbance
            p, v = self.state[:3], self.state[3:]
            self.state = np.concatenate([p + v * dt + 0.5 * a * dt * dt, v + a * dt])  # exact for constant a
            self.t_s += dt


def _with_mpc(scenario: Scenario, **options: object) -> Scenario:
    return dataclasses.replace(scenario, mpc=dataclasses.replace(scenario.mpc, **options))


def _uav_model(scenario: Scenario) -> FollowerModel:
    return scenario.agents[0].model()


@pytest.fixture(scope="module")
def ex2_one() -> Scenario:
    return load_scenario(SCENARIOS / "ex2_one.toml")


# ----------------------------------------------------------------------------------------------- the estimate
@pytest.mark.parametrize(("delay_s", "lag_s", "tolerance"), [
    # The UAV's acceleration does not depend on its state and RK4 is exact for a constant acceleration: the
    # samples are exact to rounding (20 velocity differences of O(10) m/s over 0.2 s).
    (0.0, 0.0, 1e-9),
    # PX4's response: the prediction integrates the lagged attitude by RK4 in 20 ms steps and the plant in 2 ms
    # midpoint steps; both err by ~1e-7 m/s per period on the velocity, i.e. ~1e-6 m/s^2 on a sample.
    (PX4_DELAY_S, PX4_LAG_S, 1e-5),
])
def test_disturbance_estimate_follows_its_low_pass_law_to_an_injected_constant(
        ex2: Scenario, delay_s: float, lag_s: float, tolerance: float) -> None:
    """A constant w0 on a plant with the model's dynamics (and the autopilot's delay and lag, modelled): every
    sample is w0, so w_k = w0 (1 - (1 - alpha)^k), alpha = delta / (tau_w + delta)."""
    model = _uav_model(ex2)
    w0 = np.array([0.1, -0.2, 0.45])
    settings = TrackingSettings(bias_estimation=True, bias_time_constant_s=1.0, bias_limit=2.0, delay_s=delay_s,
                                lag_s=lag_s)
    tracker = DisturbanceTracker(model, settings, 0.2)
    plant = AutopilotLikePlant(np.zeros(6), delay_s, lag_s, 1.0, disturbance=w0)
    rng = np.random.default_rng(3)
    alpha = 0.2 / (1.0 + 0.2)
    for k in range(21):
        plan = tracker.plan(0.2 * k, plant.state)
        expected = w0 * (1.0 - (1.0 - alpha) ** k)
        assert np.allclose(plan.disturbance, expected, atol=tolerance), (k, plan.disturbance, expected)
        u = model.saturate(np.array([rng.uniform(-4, 4), *rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.1, 0.1)]))
        tracker.sent(0.2 * k, u)
        plant.advance(u, 0.2)
    assert np.linalg.norm(tracker.disturbance - w0) < 0.03 * np.linalg.norm(w0)  # (1 - alpha)^20 = 2.6 %


def test_disturbance_samples_beyond_the_bound_or_across_a_gap_are_not_taken(ex2: Scenario) -> None:
    """A kick beyond w_max for one period (a failsafe's thrust, a collision) leaves the estimate as it was; so does
    a measurement 5 s after the last (a lost vehicle); a disturbance within the bound is still followed."""
    model = _uav_model(ex2)
    settings = TrackingSettings(bias_estimation=True, bias_time_constant_s=0.2, bias_limit=0.5, delay_s=0.0,
                                lag_s=0.0)
    tracker = DisturbanceTracker(model, settings, 0.2)
    w0 = np.array([0.0, 0.3, -0.4])
    plant = AutopilotLikePlant(np.zeros(6), 0.0, 0.0, 1.0, disturbance=w0)
    t_s, before = 0.0, np.zeros(3)
    for k in range(30):
        if k == 20:
            plant.disturbance = np.array([0.0, 0.0, 3.0])  # one period of a kick
        if k == 21:
            plant.disturbance = w0
        plan = tracker.plan(t_s, plant.state)
        if k == 21:
            assert tracker.rejected_samples == 1
            assert np.allclose(plan.disturbance, before, atol=1e-12)
        before = plan.disturbance
        tracker.sent(t_s, np.zeros(4))
        plant.advance(np.zeros(4), 0.2)
        t_s += 0.2
    assert np.allclose(tracker.disturbance, w0, atol=1e-6)  # (1 - 0.2 / 0.4)^29 of w0 left, plus rounding
    samples = tracker.samples
    plant.advance(np.zeros(4), 5.0)
    tracker.plan(t_s + 5.0, plant.state)  # 5 s later: no sample
    assert tracker.samples == samples


def _peak_disturbance(model: FollowerModel, settings: TrackingSettings, plant: AutopilotLikePlant,
                      inputs: list[np.ndarray]) -> float:
    """The largest |w| component the tracker estimates while ``plant`` flies ``inputs``, one per 0.2 s period."""
    tracker = DisturbanceTracker(model, settings, 0.2)
    peak = 0.0
    for k, u in enumerate(inputs):
        tracker.plan(0.2 * k, plant.state)
        peak = max(peak, float(np.abs(tracker.disturbance).max()))
        tracker.sent(0.2 * k, u)
        plant.advance(u, 0.2)
    return peak


def test_delay_estimated_without_compensation_is_mistaken_for_a_disturbance(ex2: Scenario) -> None:
    """Against a plant whose setpoints act 160 ms late, the samples are exact only when the delay is modelled.

    With the delay: w stays 0 to 1e-9 (as above). Without: changing inputs leave residuals of O(|a| 0.16 / 0.2),
    far above 1e-2 m/s^2: the reason the two mechanisms share one input schedule.
    """
    model = _uav_model(ex2)
    rng = np.random.default_rng(5)
    inputs = [model.saturate(np.array([rng.uniform(-4, 4), *rng.uniform(-0.3, 0.3, 2), 0.0])) for _ in range(15)]
    estimates = {}
    for delay in (0.0, 0.16):
        settings = TrackingSettings(bias_estimation=True, bias_time_constant_s=0.2, bias_limit=5.0, delay_s=delay,
                                    lag_s=0.0)
        estimates[delay] = _peak_disturbance(model, settings, AutopilotLikePlant(np.zeros(6), 0.16, 0.0, 1.0),
                                             inputs)
    assert estimates[0.16] < 1e-9
    assert estimates[0.0] > 1e-2


def test_a_thrust_that_acts_before_the_attitude_is_no_disturbance_once_its_own_delay_is_modelled(
        ex2: Scenario) -> None:
    """ArduCopter: thrust at once, attitude 80 ms + 135 ms lag. With d_F = 0 modelled the samples stay 0 (to the
    lag's RK4 error, ~1e-7 m/s^2 a period); modelled as acting with the attitude, every thrust change leaves a
    residual of O(|du_F| / m 0.08 / 0.2), above 1e-2 m/s^2 for the changes here."""
    model = _uav_model(ex2)
    rng = np.random.default_rng(11)
    inputs = [model.saturate(np.array([rng.uniform(-4, 4), *rng.uniform(-0.3, 0.3, 2), 0.0])) for _ in range(15)]
    peaks = {}
    for direct_delay in (None, 0.0):
        settings = TrackingSettings(bias_estimation=True, bias_time_constant_s=0.2, bias_limit=5.0, delay_s=0.08,
                                    lag_s=0.135, direct_delay_s=direct_delay)
        plant = AutopilotLikePlant(np.zeros(6), 0.08, 0.135, 1.0, dt_s=0.001, thrust_delay_s=0.0)
        peaks[direct_delay] = _peak_disturbance(model, settings, plant, inputs)
    assert peaks[0.0] < 1e-5
    assert peaks[None] > 1e-2


# ------------------------------------------------------------------------------------- delay compensation
@pytest.mark.parametrize(("delay", "lag", "tolerance"), [
    # Pure delays below and above one MPC period (the second spans two sent inputs). The plant integrates in 1 ms
    # steps, exactly for a piecewise-constant acceleration, with the prediction's segment edges: rounding.
    (0.16, 0.0, 1e-9),
    (0.35, 0.0, 1e-9),
    # PX4's 80 ms + 80 ms and ArduPilot's 80 ms + 135 ms: the lagged attitude by RK4 (20 ms steps) against the
    # plant's 1 ms midpoint steps, ~1e-7 m per period, accumulated over the 12 periods checked.
    (PX4_DELAY_S, PX4_LAG_S, 1e-5),
    (0.08, 0.135, 1e-5),
])
def test_delay_compensated_state_is_the_delayed_plants_state_when_the_new_input_acts(
        ex2: Scenario, delay: float, lag: float, tolerance: float) -> None:
    """plan(t_k, x(t_k)).state = x(t_k + d) of a plant with setpoint delay d (and attitude lag), before the input
    decided at t_k acts, whatever that input is."""
    model = _uav_model(ex2)
    rng = np.random.default_rng(7)
    settings = TrackingSettings(bias_estimation=False, bias_time_constant_s=1.0, bias_limit=2.0, delay_s=delay,
                                lag_s=lag)
    tracker = DisturbanceTracker(model, settings, 0.2)
    plant = AutopilotLikePlant(np.array([1.0, 2.0, 3.0, 0.5, -0.2, 0.1]), delay, lag, 1.0, dt_s=0.001)
    for k in range(12):
        t_k = 0.2 * k
        plan = tracker.plan(t_k, plant.state)
        u = model.saturate(np.array([rng.uniform(-4, 4), *rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.1, 0.1)]))
        tracker.sent(t_k, u)
        ahead = _copy(plant)
        ahead.advance(u, delay)  # u only acts from t_k + delay: this is x(t_k + d) whatever u is
        assert plan.lead_s == pytest.approx(delay)
        assert np.allclose(plan.state, ahead.state, atol=tolerance), (k, plan.state - ahead.state)
        plant.advance(u, 0.2)


def _copy(plant: AutopilotLikePlant) -> AutopilotLikePlant:
    twin = AutopilotLikePlant(plant.state, plant.delay_s, plant.lag_s, plant.thrust_gain, plant.disturbance,
                              plant.dt_s, plant.thrust_delay_s)
    twin.t_s, twin._queue, twin._setpoint = plant.t_s, list(plant._queue), plant._setpoint.copy()
    twin._thrust_queue, twin._thrust, twin._last_sent = list(plant._thrust_queue), plant._thrust, plant._last_sent
    twin._attitude = plant._attitude.copy()
    return twin


def test_propagate_holds_the_initial_input_before_the_first_and_is_exact_for_constant_acceleration(
        ex2: Scenario) -> None:
    model = _uav_model(ex2)
    x0 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    u = np.array([2.0, 0.0, 0.0, 0.0])  # straight up: a_z = u_F / m
    x, _ = propagate(model, x0, 0.0, 0.5, [(0.2, u)], np.zeros(3), np.zeros(4))
    a_z = 2.0 / MASS_KG
    # 0.2 s at hover (u = 0), then 0.3 s at a_z: z = a_z 0.3^2 / 2, w = a_z 0.3; x = 1 m/s * 0.5 s
    assert np.allclose(x, [0.5, 0.0, 0.5 * a_z * 0.09, 1.0, 0.0, a_z * 0.3], atol=1e-12)


# ---------------------------------------------------------------------------------- the known disturbance
def test_mpc_and_fallback_meet_the_lyapunov_constraint_of_the_disturbed_plant(ex2_one: Scenario) -> None:
    """With w known, the applied input meets (16g) for x_r' = a(x, u) + w, i.e. for the plant that has w.

    Near formation (the true leader, displacement, and the follower 0.3 m above) with w = 0.6 m/s^2 up (ArduPilot's
    hover-thrust error): the MPC's first input, and Lemma 1's (forced by a tiny time budget), both give a margin
    <= 1e-7 (the MPC's own acceptance tolerance) in the disturbed dynamics; the MPC without w does not.
    """
    scenario = _with_mpc(ex2_one, bias_estimation=True)
    spec = scenario.agents[0]
    xi = scenario.leader_initial_state
    state = xi + spec.displacement + np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
    w = np.array([0.0, 0.0, 0.6])
    model = spec.model()
    terms = tracking_terms(model, state, xi, scenario.leader_dynamics_matrix, spec.displacement,
                           spec.sliding_lambdas)
    disturbed = dataclasses.replace(terms, drift=terms.drift + w)
    mpc = FormationMpc(spec, scenario.timing, scenario.mpc)
    decision = mpc.decide(state, xi, scenario.leader_dynamics_matrix, spec.displacement, disturbance=w)
    assert decision.source == "mpc"
    assert lyapunov_margin(model, state, decision.input, disturbed, spec.control_gain) <= 1e-7
    mpc.time_budget_s = 0.0  # every solve "times out": Lemma 1's control is applied
    fallback = mpc.decide(state, xi, scenario.leader_dynamics_matrix, spec.displacement, disturbance=w)
    assert fallback.source == "timeout"
    assert lyapunov_margin(model, state, fallback.input, disturbed, spec.control_gain) <= 1e-7
    blind = FormationMpc(spec, scenario.timing, ex2_one.mpc).decide(
        state, xi, scenario.leader_dynamics_matrix, spec.displacement)
    assert lyapunov_margin(model, state, blind.input, disturbed, spec.control_gain) > 1e-3


# --------------------------------------------------------------------------------------------- scenarios
def test_scenario_keys_default_off_and_the_paper_examples_keep_them_off(ex2: Scenario, ex1: Scenario) -> None:
    for scenario in (ex1, ex2):
        m = scenario.mpc
        assert (m.bias_estimation, m.attitude_delay_s, m.attitude_lag_s) == (False, 0.0, 0.0)
    from agents.follower_core import FollowerCore

    assert FollowerCore(ex2, 1).tracker is None  # the paper's closed loop is untouched


def test_scenario_keys_parse_and_are_validated(tmp_path: Path) -> None:
    text = (SCENARIOS / "ex2_one.toml").read_text()
    good = tmp_path / "good.toml"
    good.write_text(text + "\n[mpc]\nbias_estimation = true\nattitude_delay_s = 0.08\nattitude_lag_s = 0.08\n"
                    "bias_time_constant_s = 0.5\nbias_limit_mps2 = 1.5\nthrust_delay_s = 0.0\n")
    m = load_scenario(good).mpc
    assert (m.bias_estimation, m.attitude_delay_s, m.attitude_lag_s, m.bias_time_constant_s, m.bias_limit_mps2,
            m.thrust_delay_s) == (True, 0.08, 0.08, 0.5, 1.5, 0.0)
    assert load_scenario(SCENARIOS / "ex2_one.toml").mpc.thrust_delay_s is None  # the attitude's
    for bad in ("attitude_delay_s = -0.1", "thrust_delay_s = -0.01", "bias_time_constant_s = 0.0",
                "bias_estimation = 1"):
        path = tmp_path / "bad.toml"
        path.write_text(text + f"\n[mpc]\n{bad}\n")
        with pytest.raises(ScenarioError, match=bad.split(" ")[0]):
            load_scenario(path)


# ------------------------------------------------------------------------------------------- closed loop
def _median_error(scenario: Scenario, delay_s: float, lag_s: float, gain: float, duration_s: float = 30.0) -> float:
    loop = ClosedLoop(scenario, seed=scenario.seed)
    loop.plants = [AutopilotLikePlant(a.initial_state, delay_s, lag_s, gain) for a in scenario.agents]  # type: ignore[misc]
    loop.start()
    errors = []
    for _ in range(round(duration_s / scenario.timing.observer_step_s)):
        if loop.step() and loop.t_s >= 20.0:
            spec = scenario.agents[0]
            errors.append(float(np.linalg.norm(loop.plants[0].state - loop.leader.state - spec.displacement)))
    return float(np.median(errors))


@pytest.mark.slow
@pytest.mark.parametrize(("plant", "delay_s", "lag_s", "gain", "plain_above", "tracked_below"), [
    # Median formation error over t >= 20 s, measured with the shipped solver: plain / tracked
    # ideal 1.65e-3 / 1.9e-3, px4 9.8e-2 / 4.7e-3, ArduPilot (without its angle boost) 2.9e-1 / 1.1e-2. The bounds
    # leave 2.5-4x for solver or platform differences while each stays below the 5e-2 target; the plain
    # controller's figure shows what the mechanisms remove (on the ideal plant: that they cost little).
    ("ideal", 0.0, 0.0, 1.0, None, 5e-3),
    ("px4", PX4_DELAY_S, PX4_LAG_S, PX4_THRUST_GAIN, 5e-2, 2e-2),
    ("ardupilot", 0.08, 0.135, 0.39 / 0.367, 5e-2, 4e-2),
])
def test_closed_loop_on_autopilot_like_plants_reaches_the_tracking_target(
        ex2_one: Scenario, plant: str, delay_s: float, lag_s: float, gain: float, plain_above: float | None,
        tracked_below: float) -> None:
    """Example 2's follower 1, with the one setting recommended for autopilots (bias estimation, 80 ms + 80 ms)."""
    tracked = _median_error(_with_mpc(ex2_one, bias_estimation=True, attitude_delay_s=PX4_DELAY_S,
                                      attitude_lag_s=PX4_LAG_S), delay_s, lag_s, gain)
    assert tracked < tracked_below, plant
    if plain_above is not None:
        assert _median_error(ex2_one, delay_s, lag_s, gain) > plain_above, plant
