"""Response profiles of the simulated vehicle (sim.vehicle.profiles) in the pure Autopilot, against closed forms.

Tolerances: the delay and lag are exact to rounding (chunks end on the delayed setpoint's time, the lag is
integrated in closed form per substep), so 1e-9; the angle boost is evaluated at the start of each 2.5 ms
chunk (ArduCopter's 400 Hz) while the lag still turns the vehicle, which leaves ~1 mm/s of vertical speed
after a 25 deg step (bounded at 5e-3 m/s; without the boost it is > 1 m/s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.vehicle.autopilot import Autopilot, OffboardSetpoint
from sim.vehicle.modes import NavState
from sim.vehicle.params import ParamStore
from sim.vehicle.physics import (
    PhysicsParams,
    VehicleState,
    quat_conjugate,
    quat_from_euler,
    quat_multiply,
    quat_to_rotvec,
)
from sim.vehicle.profiles import ARDUPILOT, IDEAL, PX4, ResponseProfile, angle_boost_factor

G = 9.81


def flying(profile: ResponseProfile, hover_param: float, thrust: float) -> Autopilot:
    """Armed in OFFBOARD, level, at rest in the air (no ground), flying a level setpoint at `thrust` latched
    before arming (in effect at once: the delay applies to setpoints received while armed)."""
    physics = PhysicsParams(
        gravity_mps2=G,
        hover_thrust=profile.true_hover_thrust(hover_param),
        attitude_lag_s=profile.attitude_lag_s,
        ground_down_m=None,
    )
    state = VehicleState(np.array([0.0, 0.0, -10.0]), np.zeros(3), quat_from_euler(0.0, 0.0, 0.0))
    ap = Autopilot(physics, ParamStore({"MPC_THR_HOVER": hover_param}), state, profile=profile)
    ap.latch_offboard_setpoint(OffboardSetpoint(quat_from_euler(0.0, 0.0, 0.0), thrust, None, 7))
    assert ap.change_mode(NavState.OFFBOARD, signal_ok=True)
    assert ap.arm(signal_ok=True) == 0
    return ap


def stream(ap: Autopilot, q: np.ndarray, thrust: float, until_s: float, period_s: float = 0.05) -> None:
    """Stream the same setpoint at 20 Hz until until_s (keeps the offboard signal alive)."""
    while ap.t < until_s - 1e-12:
        ap.latch_offboard_setpoint(OffboardSetpoint(q, thrust, None, 7))
        ap.advance_to(min(until_s, ap.t + period_s))


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(quat_to_rotvec(quat_multiply(quat_conjugate(a), b))))


def test_ideal_is_the_historical_vehicle() -> None:
    assert IDEAL.attitude_delay_s == 0.0 and IDEAL.attitude_lag_s == 0.0
    assert IDEAL.hover_thrust_ratio is None and not IDEAL.angle_boost and not IDEAL.hover_learning
    ap = flying(IDEAL, 0.5, 0.5)
    ap.params.set("MPC_THR_HOVER", 0.6)
    ap.on_param_changed("MPC_THR_HOVER")
    assert ap.physics.hover_thrust == 0.6  # ideal: the physics follow the parameter


def test_px4_hover_parameter_does_not_change_the_physics() -> None:
    ap = flying(PX4, 0.5, 0.5)
    assert ap.physics.hover_thrust == pytest.approx(0.49)
    ap.params.set("MPC_THR_HOVER", 0.6)
    ap.on_param_changed("MPC_THR_HOVER")
    assert ap.physics.hover_thrust == pytest.approx(0.49)
    # at the parameter's hover thrust the vehicle climbs at g (0.5 / 0.49 - 1) = 0.2 m/s^2
    ap2 = flying(PX4, 0.5, 0.5)
    ap2.advance_to(0.9)  # within COM_OF_LOSS_T of the one setpoint
    assert -ap2.state.velocity_ned_mps[2] == pytest.approx(G * (0.5 / 0.49 - 1.0) * 0.9, abs=1e-9)


def test_px4_setpoint_acts_after_the_delay_then_lags_with_its_time_constant() -> None:
    ap = flying(PX4, 0.5, 0.49)
    stream(ap, quat_from_euler(0.0, 0.0, 0.0), 0.49, 1.0)  # settled, level
    q_cmd = quat_from_euler(math.radians(20.0), 0.0, 0.0)
    step = angle_between(ap.state.attitude_q, q_cmd)
    t_step = ap.t
    ap.latch_offboard_setpoint(OffboardSetpoint(q_cmd, 0.49, None, 7))
    ap.advance_to(t_step + PX4.attitude_delay_s)
    assert angle_between(ap.state.attitude_q, q_cmd) == pytest.approx(step, abs=1e-9)  # not moved yet
    ap.latch_offboard_setpoint(OffboardSetpoint(q_cmd, 0.49, None, 7))
    ap.advance_to(t_step + PX4.attitude_delay_s + PX4.attitude_lag_s)
    # first-order lag on the rotation: the error is exp(-1) of the step one time constant later
    assert angle_between(ap.state.attitude_q, q_cmd) == pytest.approx(step * math.exp(-1.0), abs=1e-9)


def test_angle_boost_factor_is_one_over_cos_tilt() -> None:
    assert angle_boost_factor(quat_from_euler(0.0, 0.0, 1.0)) == pytest.approx(1.0, abs=1e-12)
    q = quat_from_euler(math.radians(20.0), math.radians(15.0), 0.3)
    cos_tilt = math.cos(math.radians(20.0)) * math.cos(math.radians(15.0))
    assert angle_boost_factor(q) == pytest.approx(1.0 / cos_tilt, abs=1e-12)
    # beyond ~84 deg ArduPilot fades the boost out (inverted_factor = 10 cos(tilt) / 0.1 floor)
    assert angle_boost_factor(quat_from_euler(math.radians(89.0), 0.0, 0.0)) == pytest.approx(
        10.0 * math.cos(math.radians(89.0)) / 0.1, abs=1e-9
    )


@pytest.mark.parametrize(("profile", "holds_altitude"), [(ARDUPILOT, True), (PX4, False)])
def test_ardupilot_boost_by_actual_tilt_holds_altitude_in_a_tilted_hover(
    profile: ResponseProfile, holds_altitude: bool
) -> None:
    true_hover = profile.true_hover_thrust(0.39)
    ap = flying(profile, 0.39, true_hover)
    stream(ap, quat_from_euler(0.0, 0.0, 0.0), true_hover, 1.0)
    vz_before = ap.state.velocity_ned_mps[2]
    stream(ap, quat_from_euler(math.radians(25.0), 0.0, 0.0), true_hover, 4.0)
    dvz = ap.state.velocity_ned_mps[2] - vz_before
    if holds_altitude:
        assert abs(dvz) < 5e-3
    else:
        # without boost it sinks at up to g (1 - cos 25 deg) = 0.92 m/s^2 once tilted: well over 1 m/s in 3 s
        assert dvz > 1.0


def test_ardupilot_hover_learning_converges_with_its_time_constant() -> None:
    true_hover = ARDUPILOT.true_hover_thrust(0.39)  # 0.367
    ap = flying(ARDUPILOT, 0.39, true_hover)
    stream(ap, quat_from_euler(0.0, 0.0, 0.0), true_hover, 10.0)
    # d hover / dt = (throttle - hover) / 10 s, throttle = true hover in level hover (boost 1): e^-1 left at 10 s
    # (chunks of 2.5 ms: dt / (dt + TC) per chunk differs from the continuous filter by < 1e-5 over 10 s)
    expected = true_hover + (0.39 - true_hover) * math.exp(-1.0)
    assert ap.params.get("MPC_THR_HOVER") == pytest.approx(expected, abs=1e-4)
    assert ap.physics.hover_thrust == pytest.approx(true_hover)  # the truth never moves


def test_ardupilot_hover_learning_pauses_while_tilted() -> None:
    true_hover = ARDUPILOT.true_hover_thrust(0.39)
    ap = flying(ARDUPILOT, 0.39, true_hover)
    stream(ap, quat_from_euler(math.radians(10.0), 0.0, 0.0), true_hover, 0.5)  # tilts past 5 deg quickly
    hover = ap.params.get("MPC_THR_HOVER")
    stream(ap, quat_from_euler(math.radians(10.0), 0.0, 0.0), true_hover, 3.0)
    assert ap.params.get("MPC_THR_HOVER") == hover
