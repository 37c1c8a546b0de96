"""The pure ``Autopilot``: the observable part of PX4's commander for one multicopter.

Modes and user mode intention, arming and disarming rules, offboard setpoint handling, the offboard-loss
failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT), the land detector, auto-disarm (COM_DISARM_LAND, COM_DISARM_PRFLT),
and the integration of the world (``sim.vehicle.physics``) between events. The auto modes' targets are the
``Navigator``'s (``sim.vehicle.navigator``). No clock and no socket: time enters only as an argument of
``Autopilot.advance_to``; texts for the user (STATUSTEXT) accumulate in ``Autopilot.messages``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.ardupilot import GUID_OPTIONS_THRUST_AS_THRUST, climb_rate_thrust
from sim.vehicle.modes import (
    AUTO_MODES,
    PREVENT_ARMING_MODES,
    NavState,
    arming_denied_reason,
    base_mode_flags,
    can_run,
    nav_state_from_set_mode,
)
from sim.vehicle.navigator import Navigator
from sim.vehicle.params import ParamStore
from sim.vehicle.physics import (
    Actuation,
    PhysicsParams,
    VehicleState,
    advance,
    frozen_on_fake_ground,
    lag_body_rates,
    quat_multiply,
)
from sim.vehicle.profiles import (
    IDEAL,
    Dialect,
    ResponseProfile,
    angle_boost_factor,
    hover_learning_applies,
    learned_hover_thrust,
)
from sim.vehicle.setpoints import DelayedSetpoints, OffboardSetpoint

logger = logging.getLogger(__name__)

MAV = mavlink2  # enum and message constants of the common dialect

CONTROL_DT_S = 0.01  # internal position controller period (auto modes), in physics time
OFFBOARD_CHUNK_S = 0.05  # longest physics chunk while no internal controller runs (exact integration anyway)
BOOST_CHUNK_S = 0.0025  # angle boost re-evaluated at ArduCopter's 400 Hz loop (the tilt moves under the lag)

# MAV_RESULT
ACCEPTED = MAV.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = MAV.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = MAV.MAV_RESULT_DENIED

SEVERITY_CRITICAL = MAV.MAV_SEVERITY_CRITICAL
SEVERITY_INFO = MAV.MAV_SEVERITY_INFO


def landing_candidate(
    nav: NavState, state: VehicleState, applied: Actuation, params: ParamStore, physics: PhysicsParams
) -> bool:
    """PX4 MulticopterLandDetector's conditions for "maybe landed" (without its timing).

    Thrust-based, not contact-based: the thrust being flown is at most the minimal throttle (climb-rate
    controlled modes: MPC_THR_MIN + 10 % of the range up to hover; others, e.g. offboard attitude:
    MPC_MANTHR_MIN + 0.01), no vertical (LNDMC_Z_VEL_MAX) or horizontal (LNDMC_XY_VEL_MAX) movement, and
    no free fall (specific force >= 2 m/s^2). A vehicle resting on the ground at hover thrust is "flying".
    """
    p = params
    if nav in AUTO_MODES:
        thr_min = p.get("MPC_THR_MIN")
        min_thrust = thr_min + (p.get("MPC_THR_HOVER") - thr_min) * 0.1  # the controller's belief
    else:
        min_thrust = p.get("MPC_MANTHR_MIN") + 0.01
    v = state.velocity_ned_mps
    if applied.thrust > min_thrust or abs(v[2]) > p.get("LNDMC_Z_VEL_MAX"):
        return False
    if math.hypot(v[0], v[1]) > p.get("LNDMC_XY_VEL_MAX"):
        return False
    # an accelerometer on the ground reads g; in the air it reads the (true) thrust acceleration only
    specific_force = (
        physics.gravity_mps2 if state.on_ground else (physics.gravity_mps2 * applied.thrust / physics.hover_thrust)
    )
    return specific_force >= 2.0


def offboard_thrust(
    thrust: float, state: VehicleState, profile: ResponseProfile, params: ParamStore, physics: PhysicsParams
) -> float:
    """The thrust flown for an offboard setpoint's thrust: as is (PX4); ArduCopter: a climb-rate command unless
    GUID_OPTIONS has 8, then boosted by the *actual* tilt while ATC_ANGLE_BOOST is on."""
    if (profile.dialect == Dialect.ARDUPILOT
            and not int(params.get_or("GUID_OPTIONS", 8)) & GUID_OPTIONS_THRUST_AS_THRUST):
        thrust = climb_rate_thrust(
            thrust, -float(state.velocity_ned_mps[2]), physics.hover_thrust, physics.gravity_mps2
        )
    if profile.angle_boost and params.get_or("ATC_ANGLE_BOOST", 1.0) != 0.0:
        thrust = min(1.0, thrust * angle_boost_factor(state.attitude_q))  # by the actual tilt, not the commanded
    return thrust


class Autopilot:
    """The observable part of PX4's commander for one multicopter (auto-mode targets: ``self.navigator``).

    No clock and no socket: time enters only through ``advance_to(t_s)`` (physics time), and commands act at
    the current physics time ``self.t``. Texts for the user (STATUSTEXT) accumulate in ``messages``.
    ``profile`` says how the vehicle responds (``sim.vehicle.profiles``): the delay of offboard setpoints and
    whether the physics' hover thrust follows MPC_THR_HOVER; the attitude lag is ``physics.attitude_lag_s``.
    """

    def __init__(
        self,
        physics: PhysicsParams,
        params: ParamStore,
        state: VehicleState,
        t0_s: float = 0.0,
        profile: ResponseProfile = IDEAL,
    ) -> None:
        self.physics = physics
        self.params = params
        self.profile = profile
        self.state = state
        self.t = t0_s
        self.armed = False
        self.armed_t = 0.0
        self.user_mode = NavState.AUTO_LOITER  # PX4 UserModeIntention default
        self.mode_after_disarm = NavState.AUTO_LOITER
        self.nav = NavState.AUTO_LOITER
        self.failsafe_action: str | None = None  # active offboard-loss fallback: hold, land, rtl, terminate
        self.offboard_setpoint: OffboardSetpoint | None = None  # the newest one received
        self._setpoints = DelayedSetpoints(profile)  # the one in effect, profile.attitude_delay_s later
        self.last_proof_t: float | None = None
        self.landed = True
        self.have_taken_off = False
        self.landed_since_t: float | None = self.t
        self.home_ned = state.position_ned_m.copy()
        self.applied = Actuation(state.attitude_q, 0.0)
        self.messages: list[tuple[int, str]] = []
        self.mode_changes: list[tuple[float, str]] = []
        self._landing_candidate_since: float | None = None
        self.navigator = Navigator(state, params, self.say)
        self.navigator.enter(self.nav, self.state, self.landed, self.home_ned)
        self.mode_number: int | None = None  # ArduCopter's Mode::Number selected (dialect ardupilot), else None
        # the estimator's attitude error at t (a body rotation): believed wrongly, so the command is flown turned by it
        self.attitude_error: Callable[[float], np.ndarray] | None = None

    # ---------------------------------------------------------------- configuration

    def set_origin_altitude(self, alt_amsl_m: float) -> None:
        """AMSL altitude of the local origin, to convert NAV_TAKEOFF's AMSL altitude into NED."""
        self.navigator.origin_alt_amsl_m = alt_amsl_m

    def on_param_changed(self, name: str) -> None:
        """React to a parameter change (ideal profile: MPC_THR_HOVER changes the physics thrust mapping)."""
        name = self.params.internal_name(name)
        if name == "MPC_THR_HOVER" and self.profile.hover_thrust_ratio is None:
            self.physics = replace(self.physics, hover_thrust=self.params.get(name))

    # ---------------------------------------------------------------- derived status

    @property
    def loss_timeout_s(self) -> float:
        """COM_OF_LOSS_T."""
        return self.params.get("COM_OF_LOSS_T")

    def offboard_signal_lost(self) -> bool:
        """PX4 offboardCheck.cpp: lost unless a proof-of-life setpoint is younger than COM_OF_LOSS_T."""
        return self.last_proof_t is None or not (self.t < self.last_proof_t + self.loss_timeout_s)

    def _fallback_action(self) -> str:
        """COM_OBL_RC_ACT mapped to an action; the manual-mode fallbacks (0-2) become Hold (no RC here)."""
        return {3: "rtl", 4: "land", 6: "terminate", 7: "disarm"}.get(int(self.params.get("COM_OBL_RC_ACT")), "hold")

    @property
    def base_mode(self) -> int:
        """HEARTBEAT base_mode as PX4 builds it from vehicle_control_mode."""
        sp = self.offboard_setpoint
        return base_mode_flags(self.nav, self.armed, sp is not None and sp.body_rates_radps is None)

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode of the current navigation state."""
        return self.nav.custom_mode

    @property
    def in_failsafe(self) -> bool:
        """True while an offboard-loss fallback is active (vehicle_status.failsafe)."""
        return self.armed and self.failsafe_action is not None

    @property
    def system_status(self) -> int:
        """HEARTBEAT system_status (HEARTBEAT.hpp): STANDBY / ACTIVE / CRITICAL in failsafe / TERMINATION."""
        if self.nav == NavState.TERMINATION:
            return MAV.MAV_STATE_FLIGHT_TERMINATION
        if not self.armed:
            return MAV.MAV_STATE_STANDBY
        return MAV.MAV_STATE_CRITICAL if self.in_failsafe else MAV.MAV_STATE_ACTIVE

    @property
    def landed_state(self) -> int:
        """EXTENDED_SYS_STATE landed_state (PX4 EXTENDED_SYS_STATE.hpp)."""
        if self.landed:
            return MAV.MAV_LANDED_STATE_ON_GROUND
        if self.nav == NavState.AUTO_TAKEOFF:
            return MAV.MAV_LANDED_STATE_TAKEOFF
        if self.nav == NavState.AUTO_LAND or (self.nav == NavState.AUTO_RTL and self.navigator.rtl_landing):
            return MAV.MAV_LANDED_STATE_LANDING
        return MAV.MAV_LANDED_STATE_IN_AIR

    def body_rates(self) -> np.ndarray:
        """Body angular velocity reported in ATTITUDE (rad/s, FRD)."""
        applied = self.applied
        if frozen_on_fake_ground(self.state, applied.thrust, self.physics):
            return np.zeros(3)  # SIH zeroes the body rates on its ground
        if applied.body_rates_radps is not None:
            return applied.body_rates_radps
        return lag_body_rates(self.state.attitude_q, applied.attitude_q, self.physics.attitude_lag_s)

    # ---------------------------------------------------------------- messages

    def say(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT for the user (and log it)."""
        self.messages.append((severity, text))
        logger.info("statustext [%d] %s", severity, text)

    def drain_messages(self) -> list[tuple[int, str]]:
        """STATUSTEXTs produced since the last call."""
        out, self.messages = self.messages, []
        return out

    # ---------------------------------------------------------------- commands (act at self.t)

    def latch_offboard_setpoint(self, setpoint: OffboardSetpoint) -> None:
        """Store a proof-of-life setpoint; it is applied only while the navigation state is OFFBOARD, armed
        profile.attitude_delay_s after now (the offboard signal counts from now). While disarmed it is in
        effect at once: the stream that runs before arming is what the vehicle flies when it arms."""
        self.offboard_setpoint = setpoint
        self.last_proof_t = self.t
        self._setpoints.receive(self.t, setpoint, delayed=self.armed)
        self._update_modes()

    def change_mode(self, nav: NavState, signal_ok: bool) -> bool:
        """PX4 UserModeIntention::change: always allowed while disarmed, else only if the mode can run."""
        if self.nav == NavState.TERMINATION or self.user_mode == NavState.TERMINATION:
            return False  # PX4 never leaves termination
        if self.armed and not can_run(nav, signal_ok):
            return False
        self.user_mode = nav
        if nav not in PREVENT_ARMING_MODES or nav == NavState.TERMINATION:
            self.mode_after_disarm = nav
        if nav == NavState.AUTO_TAKEOFF and self.nav == NavState.AUTO_TAKEOFF:
            self.navigator.set_takeoff_target(self.state)  # a new takeoff while taking off: new target
        # a user mode change clears the offboard-loss fallback (PX4: user takeover / OnModeChangeOrDisarm)
        self.failsafe_action = None
        self._update_modes()
        return True

    def set_mode(self, base_mode: int, main_mode: int, sub_mode: int, signal_ok: bool, from_qgc: bool) -> int:
        """MAV_CMD_DO_SET_MODE; returns the MAV_RESULT PX4 would answer."""
        nav, rejected = nav_state_from_set_mode(base_mode, main_mode, sub_mode)
        if rejected:
            self.say(SEVERITY_CRITICAL, "Unsupported auto mode")
            return TEMPORARILY_REJECTED
        if nav is None:
            return ACCEPTED  # unknown main mode: accepted without a change (observed on PX4)
        if self.change_mode(nav, signal_ok):
            return ACCEPTED
        if from_qgc:
            self.say(SEVERITY_CRITICAL, f"Switching to {nav.label} is currently not available")
        return TEMPORARILY_REJECTED

    def command_mode(self, nav: NavState, signal_ok: bool) -> int:
        """NAV_TAKEOFF / NAV_LAND / NAV_RETURN_TO_LAUNCH style mode commands."""
        if self.change_mode(nav, signal_ok):
            if nav == NavState.AUTO_LAND:
                self.say(SEVERITY_INFO, "Landing at current position")
            elif nav == NavState.AUTO_RTL:
                self.say(SEVERITY_INFO, "Returning to launch")
            return ACCEPTED
        self.say(SEVERITY_CRITICAL, f"Switching to {nav.label} is currently not available")
        return TEMPORARILY_REJECTED

    def takeoff(self, alt_amsl_m: float, signal_ok: bool) -> int:
        """MAV_CMD_NAV_TAKEOFF: param7 is an AMSL altitude; NaN: MIS_TAKEOFF_ALT above the current one."""
        self.navigator.takeoff_alt_amsl_m = alt_amsl_m
        return self.command_mode(NavState.AUTO_TAKEOFF, signal_ok)

    def arm(self, signal_ok: bool) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1; PX4 checks external commands even when forced."""
        if self.armed:
            return ACCEPTED
        reason = arming_denied_reason(self.nav, signal_ok)
        if reason is not None:
            self.say(SEVERITY_CRITICAL, f"Arming denied: {reason}")
            return TEMPORARILY_REJECTED
        self.armed = True
        self.armed_t = self.t
        self.have_taken_off = False
        self.failsafe_action = None
        self.home_ned = self.state.position_ned_m.copy()  # PX4 sets home at arming
        self.say(SEVERITY_INFO, "Armed by external command")
        self._update_landed()
        self._update_modes()
        return ACCEPTED

    def disarm(self, forced: bool, reason: str = "external command") -> int:
        """Disarm; unless forced (param2 = 21196) only when landed (PX4 Commander::disarm)."""
        if not self.armed:
            return ACCEPTED
        if not forced and not self.landed:
            self.say(SEVERITY_CRITICAL, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self.armed = False
        self.have_taken_off = False
        self.failsafe_action = None
        self.user_mode = self.mode_after_disarm  # UserModeIntention::onDisarm
        self.say(SEVERITY_INFO, f"Disarmed by {reason}")
        self._update_landed()
        self._update_modes()
        return ACCEPTED

    def flight_termination(self, activate: bool) -> int:
        """MAV_CMD_DO_FLIGHTTERMINATION: param1 > 0.5 while armed terminates (motors off for good)."""
        if not activate or not self.armed:
            return DENIED
        self.user_mode = NavState.TERMINATION
        self.mode_after_disarm = NavState.TERMINATION
        self.failsafe_action = None
        self._update_modes()
        return ACCEPTED

    # ---------------------------------------------------------------- time

    def advance_to(self, t_s: float) -> None:
        """Integrate the world and run the autopilot up to physics time t_s (no-op if t_s <= t)."""
        if not self.armed and self.state.on_ground and self.t < t_s:
            self.t = t_s  # resting, disarmed: nothing moves (the common idle case, kept cheap)
            self._setpoints.activate(self.t)
        while self.t < t_s:
            self._setpoints.activate(self.t)
            self._update_modes()
            remaining = t_s - self.t
            dt = min(remaining, self._chunk_limit())
            deadline = self._next_deadline()
            if deadline is not None and self.t < deadline < self.t + dt:
                dt = deadline - self.t
            actuation = self._actuation()
            self.applied = actuation
            self.state, end_actuation = advance(self.state, actuation, dt, self.physics)
            sp = self._setpoints.flown
            if self.nav == NavState.OFFBOARD and self.armed and sp is not None and sp.body_rates_radps is not None:
                # the rate integration continues from where it got to
                self._setpoints.flown = replace(sp, attitude_q=end_actuation.attitude_q)
            self.t = t_s if dt >= remaining else self.t + dt
            if self.profile.hover_learning:
                self._learn_hover_thrust(dt)
            self._after_step()
        self._update_modes()

    def _chunk_limit(self) -> float:
        uses_controller = self.armed and self.nav not in (NavState.OFFBOARD, NavState.TERMINATION)
        if self.profile.angle_boost and self.armed and self.nav == NavState.OFFBOARD:
            return BOOST_CHUNK_S  # the boost (and a climb-rate loop) follows the tilt and speed
        return CONTROL_DT_S if uses_controller else OFFBOARD_CHUNK_S

    def _learn_hover_thrust(self, dt_s: float) -> None:
        """ArduPilot's hover-throttle learner, on MPC_THR_HOVER (the belief, never the physics' truth)."""
        if self.armed and not self.landed and self.applied.thrust > 0.0 and hover_learning_applies(self.state):
            hover = learned_hover_thrust(self.params.get("MPC_THR_HOVER"), self.applied.thrust, dt_s)
            self.params.set("MPC_THR_HOVER", hover)

    def _next_deadline(self) -> float | None:
        """Physics time of the next offboard-loss, auto-disarm or delayed-setpoint event, to end a chunk
        exactly there."""
        due = self._setpoints.next_due_s()
        deadlines = [] if due is None else [due]
        if self.armed and not self.landed and self._landing_candidate_since is not None:
            deadlines.append(self._landing_candidate_since + self.params.get("LNDMC_TRIG_TIME"))
        if self.armed and self.user_mode == NavState.OFFBOARD and self.last_proof_t is not None:
            deadlines.append(self.last_proof_t + self.loss_timeout_s)
        if self.armed:
            if self.have_taken_off and self.landed_since_t is not None:
                delay = self.params.get("COM_DISARM_LAND")
                if delay > 0.0:
                    deadlines.append(self.landed_since_t + delay)
            elif not self.have_taken_off:
                delay = self.params.get("COM_DISARM_PRFLT")
                if delay > 0.0:
                    deadlines.append(self.armed_t + delay)
        future = [d for d in deadlines if d > self.t]
        return min(future) if future else None

    def _after_step(self) -> None:
        self._update_landed()
        if not self.armed:
            if self.landed:
                self.home_ned = self.state.position_ned_m.copy()  # home follows a disarmed, landed vehicle
            return
        if self.have_taken_off:
            delay = self.params.get("COM_DISARM_LAND")
            if delay > 0.0 and self.landed_since_t is not None and self.t >= self.landed_since_t + delay:
                self.disarm(forced=True, reason="landing")
                return
        else:
            delay = self.params.get("COM_DISARM_PRFLT")
            if delay > 0.0 and self.t >= self.armed_t + delay:
                self.disarm(forced=True, reason="auto preflight disarming")
                return
        nav = self.navigator
        if self.nav == NavState.AUTO_TAKEOFF and not self.landed and nav.takeoff_reached(self.state):
            # navigator reports the takeoff done; commander switches to Hold at the takeoff setpoint
            target = nav.takeoff_hold_target()
            self.change_mode(NavState.AUTO_LOITER, signal_ok=False)
            nav.hold_target_ned = target
        if self.nav == NavState.AUTO_RTL:
            nav.update_return(self.state, self.home_ned)

    def _update_landed(self) -> None:
        """PX4's land detector: landed while disarmed; armed, after the candidate held for LNDMC_TRIG_TIME
        (landed -> flying is immediate, as PX4's hysteresis only delays the way to "landed")."""
        if not self.armed:
            landed = True
            self._landing_candidate_since = None
        elif landing_candidate(self.nav, self.state, self.applied, self.params, self.physics):
            if self._landing_candidate_since is None:
                self._landing_candidate_since = self.t
            landed = self.landed or self.t >= self._landing_candidate_since + self.params.get("LNDMC_TRIG_TIME")
        else:
            self._landing_candidate_since = None
            landed = False
        if self.armed and landed != self.landed:
            if landed:
                self.say(SEVERITY_INFO, "Landing detected")
            else:
                self.say(SEVERITY_INFO, "Takeoff detected")
                self.have_taken_off = True
                self.home_ned = self.state.position_ned_m.copy()  # PX4 sets home on takeoff
        if landed and not self.landed:
            self.landed_since_t = self.t
        elif not landed:
            self.landed_since_t = None
        self.landed = landed

    def _update_modes(self) -> None:
        """Failsafe state machine (offboard loss only) and the resulting navigation state."""
        want: str | None = None
        if self.armed and self.user_mode == NavState.OFFBOARD and self.offboard_signal_lost():
            want = self._fallback_action()
        if want != self.failsafe_action:
            if want is not None:
                self.say(SEVERITY_CRITICAL, "Failsafe activated")  # PX4 framework.cpp notifyUser
                logger.warning("offboard signal lost at t=%.3f s: failsafe action %s", self.t, want)
            elif self.failsafe_action is not None:
                logger.info("offboard signal back at t=%.3f s: failsafe cleared", self.t)
            self.failsafe_action = want
        if want == "disarm":
            self.failsafe_action = None
            self.disarm(forced=True, reason="failsafe")
            return
        nav = {
            None: self.user_mode,
            "hold": NavState.AUTO_LOITER,
            "land": NavState.AUTO_LAND,
            "rtl": NavState.AUTO_RTL,
            "terminate": NavState.TERMINATION,
        }[self.failsafe_action]
        if nav != self.nav:
            self.mode_changes.append((self.t, nav.label))
            logger.info("mode %s -> %s (t=%.3f s)", self.nav.label, nav.label, self.t)
            self.nav = nav
            self.navigator.enter(nav, self.state, self.landed, self.home_ned)

    def _actuation(self) -> Actuation:
        """What the attitude controller holds during the next chunk, for the current mode."""
        if not self.armed or self.nav == NavState.TERMINATION:
            return Actuation(self.state.attitude_q, 0.0)
        if self.nav == NavState.OFFBOARD:
            sp = self._setpoints.flown
            if sp is None:
                return Actuation(self.navigator.level_attitude(), 0.0)
            thrust = offboard_thrust(sp.thrust, self.state, self.profile, self.params, self.physics)
            actuation = Actuation(sp.attitude_q, thrust, sp.body_rates_radps)
        else:
            g = self.physics.gravity_mps2
            actuation = self.navigator.actuation(self.nav, self.state, self.landed, self.home_ned, g)
        if self.attitude_error is None or actuation.body_rates_radps is not None:
            return actuation
        return replace(actuation, attitude_q=quat_multiply(actuation.attitude_q, self.attitude_error(self.t)))
