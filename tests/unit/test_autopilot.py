"""The pure ``Autopilot`` (sim.vehicle.autopilot) driven directly, time passed as an argument: arming rules,
mode changes, the offboard-loss failsafe, the land detector and auto-disarm.

Expected behaviour is PX4's as docs/vehicle.md describes it (commander UserModeIntention, canArm / canRun,
offboardCheck, COM_OF_LOSS_T, COM_OBL_RC_ACT, COM_DISARM_LAND, COM_DISARM_PRFLT). Times that the autopilot
ends a physics chunk on exactly (deadlines) are compared to 1e-9 s: they are sums of a few floats.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.autopilot import Autopilot, OffboardSetpoint
from sim.vehicle.modes import NavState
from sim.vehicle.params import ParamStore
from sim.vehicle.physics import PhysicsParams, VehicleState, quat_from_euler

MAV = mavlink2
ACCEPTED = MAV.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = MAV.MAV_RESULT_TEMPORARILY_REJECTED
G = 9.81


def make_autopilot(**overrides: float) -> Autopilot:
    """A disarmed vehicle resting on the ground at the origin, in Hold (PX4's boot mode)."""
    physics = PhysicsParams(gravity_mps2=G)
    state = VehicleState.initial((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, physics)
    return Autopilot(physics, ParamStore(overrides), state)


def setpoint(thrust: float, roll_rad: float = 0.0) -> OffboardSetpoint:
    """An attitude + thrust setpoint (type_mask 7, what MAVSDK streams)."""
    return OffboardSetpoint(quat_from_euler(roll_rad, 0.0, 0.0), thrust, None, 7)


def texts(ap: Autopilot) -> list[str]:
    return [text for _, text in ap.drain_messages()]


def arm_in_offboard(ap: Autopilot, thrust: float) -> None:
    """The PX4 handshake: select OFFBOARD (allowed while disarmed), stream a setpoint, arm."""
    assert ap.change_mode(NavState.OFFBOARD, signal_ok=False)
    ap.latch_offboard_setpoint(setpoint(thrust))
    assert ap.arm(signal_ok=True) == ACCEPTED


# ---------------------------------------------------------------- arming


def test_arming_in_offboard_is_denied_without_a_setpoint_stream_and_accepted_with_one() -> None:
    ap = make_autopilot()
    assert ap.change_mode(NavState.OFFBOARD, signal_ok=False)  # selectable while disarmed, as on PX4
    assert ap.nav == NavState.OFFBOARD
    assert ap.arm(signal_ok=False) == TEMPORARILY_REJECTED
    assert not ap.armed
    assert "Arming denied: offboard control signal lost" in texts(ap)
    ap.latch_offboard_setpoint(setpoint(0.5))
    assert ap.arm(signal_ok=True) == ACCEPTED
    assert ap.armed
    assert ap.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert ap.system_status == MAV.MAV_STATE_ACTIVE


@pytest.mark.parametrize(
    ("nav", "reason"),
    [
        (NavState.POSCTL, "manual control lost"),
        (NavState.AUTO_MISSION, "no valid mission available"),
        (NavState.AUTO_LAND, "Land mode prevents arming"),
        (NavState.AUTO_RTL, "Return mode prevents arming"),
    ],
)
def test_modes_that_prevent_arming(nav: NavState, reason: str) -> None:
    ap = make_autopilot()
    assert ap.change_mode(nav, signal_ok=True)
    assert ap.arm(signal_ok=True) == TEMPORARILY_REJECTED
    assert not ap.armed
    assert f"Arming denied: {reason}" in texts(ap)


# ---------------------------------------------------------------- mode changes


def test_mode_changes_while_armed_need_a_mode_that_can_run() -> None:
    ap = make_autopilot()
    assert ap.arm(signal_ok=False) == ACCEPTED  # Hold arms without a stream
    assert not ap.change_mode(NavState.OFFBOARD, signal_ok=False)  # no stream: OFFBOARD cannot run
    assert not ap.change_mode(NavState.POSCTL, signal_ok=True)  # no RC here: manual modes never run
    assert ap.nav == NavState.AUTO_LOITER
    assert ap.set_mode(MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, False, from_qgc=True) == TEMPORARILY_REJECTED
    assert "Switching to Offboard is currently not available" in texts(ap)
    ap.latch_offboard_setpoint(setpoint(0.5))  # the stream the node's signal_ok stands for
    assert ap.change_mode(NavState.OFFBOARD, signal_ok=True)
    assert ap.nav == NavState.OFFBOARD
    assert ap.custom_mode == 6 << 16


def test_set_mode_decoding_unknown_main_mode_and_unsupported_sub_mode() -> None:
    ap = make_autopilot()
    custom = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert ap.set_mode(custom, 42, 0, False, from_qgc=False) == ACCEPTED  # accepted, no change (as PX4)
    assert ap.nav == NavState.AUTO_LOITER
    assert ap.set_mode(custom, 4, 7, False, from_qgc=False) == TEMPORARILY_REJECTED
    assert "Unsupported auto mode" in texts(ap)
    assert ap.set_mode(custom, 4, 6, False, from_qgc=False) == ACCEPTED
    assert ap.nav == NavState.AUTO_LAND
    assert ap.custom_mode == (6 << 24) | (4 << 16)


def test_disarm_returns_to_the_last_mode_that_does_not_prevent_arming() -> None:
    ap = make_autopilot()
    assert ap.arm(signal_ok=False) == ACCEPTED
    assert ap.command_mode(NavState.AUTO_LAND, signal_ok=False) == ACCEPTED
    assert ap.nav == NavState.AUTO_LAND
    assert ap.disarm(forced=False) == ACCEPTED  # on the ground: landed
    assert ap.nav == NavState.AUTO_LOITER  # UserModeIntention::onDisarm: Land -> Hold


# ---------------------------------------------------------------- offboard flight and failsafe


def test_offboard_climb_follows_the_closed_form_and_is_detected_as_takeoff() -> None:
    ap = make_autopilot()
    arm_in_offboard(ap, thrust=0.6)
    ap.advance_to(1.0)
    # v' = g (u / u_hover - 1) upwards: 1.962 m/s^2; exact integration, so rounding-level agreement
    a_up = G * (0.6 / 0.5 - 1.0)
    assert ap.state.position_ned_m[2] == pytest.approx(-0.5 * a_up, abs=1e-9)
    assert ap.state.velocity_ned_mps[2] == pytest.approx(-a_up, abs=1e-9)
    assert not ap.landed
    assert ap.landed_state == MAV.MAV_LANDED_STATE_IN_AIR
    assert "Takeoff detected" in texts(ap)


def test_offboard_loss_fails_safe_to_hold_exactly_com_of_loss_t_after_the_last_setpoint() -> None:
    ap = make_autopilot(COM_OF_LOSS_T=1.0)
    arm_in_offboard(ap, thrust=0.6)
    ap.advance_to(0.9)
    ap.latch_offboard_setpoint(setpoint(0.5))  # the last proof of life, at t = 0.9
    ap.advance_to(1.85)
    assert ap.nav == NavState.OFFBOARD and ap.failsafe_action is None
    ap.advance_to(2.5)
    assert ap.nav == NavState.AUTO_LOITER
    assert ap.failsafe_action == "hold"
    assert ap.system_status == MAV.MAV_STATE_CRITICAL
    t_switch, label = ap.mode_changes[-1]
    assert label == "Hold"
    assert t_switch == pytest.approx(1.9, abs=1e-9)  # the chunk ends on the deadline
    assert "Failsafe activated" in texts(ap)
    # a user mode change clears the failsafe (PX4: user takeover)
    assert ap.change_mode(NavState.AUTO_LAND, signal_ok=False)
    assert ap.failsafe_action is None and ap.nav == NavState.AUTO_LAND


def test_offboard_loss_action_land_follows_com_obl_rc_act() -> None:
    ap = make_autopilot(COM_OBL_RC_ACT=4)
    arm_in_offboard(ap, thrust=0.6)
    ap.advance_to(0.999)
    assert ap.nav == NavState.OFFBOARD
    ap.advance_to(1.2)
    assert ap.nav == NavState.AUTO_LAND
    assert ap.landed_state == MAV.MAV_LANDED_STATE_LANDING


def test_setpoints_stopping_while_disarmed_do_not_fail_safe() -> None:
    ap = make_autopilot()
    assert ap.change_mode(NavState.OFFBOARD, signal_ok=False)
    ap.latch_offboard_setpoint(setpoint(0.5))
    ap.advance_to(5.0)
    assert ap.nav == NavState.OFFBOARD and ap.failsafe_action is None


# ---------------------------------------------------------------- land detector and auto-disarm


def test_preflight_auto_disarm_after_com_disarm_prflt() -> None:
    ap = make_autopilot(COM_DISARM_PRFLT=10.0)
    assert ap.arm(signal_ok=False) == ACCEPTED  # Hold on the ground: motors idle, no takeoff
    ap.advance_to(9.99)
    assert ap.armed
    ap.advance_to(10.5)
    assert not ap.armed
    assert "Disarmed by auto preflight disarming" in texts(ap)


def test_takeoff_hold_land_detect_landing_and_auto_disarm() -> None:
    ap = make_autopilot(MIS_TAKEOFF_ALT=2.5, COM_DISARM_LAND=2.0, LNDMC_TRIG_TIME=1.0)
    assert ap.arm(signal_ok=False) == ACCEPTED
    assert ap.takeoff(math.nan, signal_ok=False) == ACCEPTED
    assert "Using default takeoff altitude: 2.5 m" in texts(ap)
    t = 0.0
    while ap.nav == NavState.AUTO_TAKEOFF and t < 20.0:
        t += 0.1
        ap.advance_to(t)
    # navigator: takeoff done within NAV_MC_ALT_RAD (0.8 m) of 2.5 m, then Hold at the takeoff altitude
    assert ap.nav == NavState.AUTO_LOITER
    assert ap.have_taken_off and not ap.landed
    assert -ap.state.position_ned_m[2] > 2.5 - 0.8
    ap.advance_to(t + 5.0)
    assert -ap.state.position_ned_m[2] == pytest.approx(2.5, abs=0.05)  # Hold settles on the target
    assert ap.command_mode(NavState.AUTO_LAND, signal_ok=False) == ACCEPTED
    t_land = ap.t
    touchdown_t = landed_t = None
    t = t_land
    while ap.armed and t < t_land + 30.0:
        t += 0.05
        ap.advance_to(t)
        if touchdown_t is None and ap.state.on_ground:
            touchdown_t = ap.t
        if landed_t is None and ap.landed:
            landed_t = ap.t
    assert touchdown_t is not None and landed_t is not None
    # below MPC_LAND_ALT2 the descent is MPC_LAND_SPEED (0.7 m/s): 2.5 m take at least 2.5 / 1.5 s
    assert touchdown_t - t_land > 2.5 / 1.5
    # landed after the candidate conditions held LNDMC_TRIG_TIME, disarmed COM_DISARM_LAND after that
    assert landed_t - touchdown_t == pytest.approx(1.0, abs=0.06)  # advance grid 50 ms, chunk 10 ms
    assert not ap.armed
    assert ap.t - landed_t == pytest.approx(2.0, abs=0.06)
    said = texts(ap)
    assert "Landing detected" in said and "Disarmed by landing" in said
    assert ap.nav == NavState.AUTO_LOITER  # back to the last mode that allows arming


def test_time_only_moves_forward() -> None:
    ap = make_autopilot()
    arm_in_offboard(ap, thrust=0.6)
    ap.advance_to(0.5)
    p = ap.state.position_ned_m.copy()
    ap.advance_to(0.2)  # earlier: nothing happens
    assert ap.t == 0.5
    np.testing.assert_array_equal(ap.state.position_ned_m, p)
