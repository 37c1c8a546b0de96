"""Response profiles of the simulated vehicle (sim.vehicle.profiles) in the pure Autopilot, against closed forms.

Tolerances: the delay and lag are exact to rounding (chunks end on the delayed setpoint's time, the lag is
integrated in closed form per substep), so 1e-9; the angle boost is evaluated at the start of each 2.5 ms
chunk (ArduCopter's 400 Hz) while the lag still turns the vehicle, which leaves ~1 mm/s of vertical speed
after a 25 deg step (bounded at 5e-3 m/s; without the boost it is > 1 m/s).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from sim.vehicle.ardupilot import ARDUPILOT_PARAMS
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


def test_px4_profile_is_sih_with_drag_fake_ground_and_estimator_noise() -> None:
    # SIH_KDV 1.0 N/(m/s) on SIH_MASS 1 kg; identified 0.89-1.04 1/s on N, E and D (docs/vehicle.md)
    assert 0.89 <= PX4.drag_per_s <= 1.04 and PX4.fake_ground and PX4.estimator_noise is not None
    assert IDEAL.drag_per_s == 0.0 and not IDEAL.fake_ground and IDEAL.estimator_noise is None
    assert PX4.dialect == "px4" and ARDUPILOT.dialect == "ardupilot" and IDEAL.dialect == "px4"


def ardupilot_flying(guid_options: int, angle_boost: int) -> Autopilot:
    """The ardupilot profile with ArduPilot's parameter table, flying level at rest in the air."""
    true_hover = ARDUPILOT.true_hover_thrust(0.39)
    physics = PhysicsParams(gravity_mps2=G, hover_thrust=true_hover, attitude_lag_s=ARDUPILOT.attitude_lag_s,
                            ground_down_m=None)
    params = ParamStore({"GUID_OPTIONS": guid_options, "ATC_ANGLE_BOOST": angle_boost}, ARDUPILOT_PARAMS)
    state = VehicleState(np.array([0.0, 0.0, -10.0]), np.zeros(3), quat_from_euler(0.0, 0.0, 0.0))
    ap = Autopilot(physics, params, state, profile=ARDUPILOT)
    ap.latch_offboard_setpoint(OffboardSetpoint(quat_from_euler(0.0, 0.0, 0.0), 0.5 if guid_options == 0 else
                                                true_hover, None, 7))
    assert ap.change_mode(NavState.OFFBOARD, signal_ok=True) and ap.arm(signal_ok=True) == 0
    return ap


def test_ardupilot_thrust_is_a_climb_rate_without_guid_options_8() -> None:
    # GUID_OPTIONS 0: thrust 0.5 holds the altitude, 0.7 climbs at (2 * 0.7 - 1) PILOT_SPEED_UP = 1 m/s
    # (a proportional speed loop of 2 /s: within 1 % of the rate after 3 s, e^-6)
    ap = ardupilot_flying(0, 1)
    stream(ap, quat_from_euler(0.0, 0.0, 0.0), 0.5, 2.0)
    assert abs(ap.state.velocity_ned_mps[2]) < 1e-6
    stream(ap, quat_from_euler(0.0, 0.0, 0.0), 0.7, 5.0)
    assert -ap.state.velocity_ned_mps[2] == pytest.approx(1.0, abs=0.01)
    # GUID_OPTIONS 8: thrust is thrust, 0.5 is far above the true hover 0.367 and accelerates up at ~3.6 m/s^2
    ap8 = ardupilot_flying(8, 1)
    stream(ap8, quat_from_euler(0.0, 0.0, 0.0), 0.5, 1.0)
    assert -ap8.state.velocity_ned_mps[2] > 3.0


def test_ardupilot_angle_boost_follows_its_parameter() -> None:
    true_hover = ARDUPILOT.true_hover_thrust(0.39)
    tilted = quat_from_euler(math.radians(25.0), 0.0, 0.0)
    for boost, sinks in ((1, False), (0, True)):
        ap = ardupilot_flying(8, boost)
        stream(ap, quat_from_euler(0.0, 0.0, 0.0), true_hover, 1.0)
        stream(ap, tilted, true_hover, 3.0)
        assert (ap.state.velocity_ned_mps[2] > 1.0) == sinks, (boost, ap.state.velocity_ned_mps)


def test_thrust_with_a_delay_of_its_own_acts_before_the_attitude() -> None:
    # ArduCopter's thrust acts at once, its attitude 80 ms later: a thrust step changes the vertical acceleration
    # at the next instant while a roll step sent with it has not moved the vehicle yet.
    profile = replace(PX4, name="split", thrust_delay_s=0.0, estimator_noise=None, drag_per_s=0.0)
    assert profile.setpoint_thrust_delay_s == 0.0 and PX4.setpoint_thrust_delay_s == PX4.attitude_delay_s
    ap = flying(profile, 0.5, 0.49)
    stream(ap, quat_from_euler(0.0, 0.0, 0.0), 0.49, 1.0)  # settled, level
    q_cmd = quat_from_euler(math.radians(20.0), 0.0, 0.0)
    step = angle_between(ap.state.attitude_q, q_cmd)
    t_step, vz_before = ap.t, ap.state.velocity_ned_mps[2]
    ap.latch_offboard_setpoint(OffboardSetpoint(q_cmd, 0.6, None, 7))
    ap.advance_to(t_step + 0.5 * profile.attitude_delay_s)
    assert angle_between(ap.state.attitude_q, q_cmd) == pytest.approx(step, abs=1e-9)  # attitude: not yet
    assert ap.applied.thrust > 0.55  # thrust: already flown (angle boost off: as sent)
    assert ap.state.velocity_ned_mps[2] < vz_before - 0.05  # and climbing
    with pytest.raises(ValueError, match="thrust_delay_s"):
        replace(PX4, thrust_delay_s=-0.1)
