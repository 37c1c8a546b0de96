"""PX4's navigator for the auto modes this vehicle flies: Takeoff, Hold (loiter), Land and Return.

It keeps the targets each mode starts from (navigator ``on_activation``) and turns them into what the attitude
controller holds, through the position controller of ``sim.vehicle.position_control``. Pure: the commander
(``sim.vehicle.autopilot.Autopilot``) passes the state in; time does not enter here.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.modes import NavState
from sim.vehicle.params import ParamStore
from sim.vehicle.physics import Actuation, VehicleState, quat_from_euler, quat_to_euler
from sim.vehicle.position_control import landing_speed, position_velocity_command, velocity_control

SEVERITY_CRITICAL = mavlink2.MAV_SEVERITY_CRITICAL
SEVERITY_INFO = mavlink2.MAV_SEVERITY_INFO

RTL_ARRIVAL_RADIUS_M = 1.0
"""Horizontal distance to home at which Return starts landing."""


class Navigator:
    """Targets and set-points of the auto modes for one vehicle.

    ``params`` is the vehicle's (shared, changed at run time) store; ``say(severity, text)`` queues a
    STATUSTEXT for the user (the commander's ``Autopilot.say``).
    """

    def __init__(self, state: VehicleState, params: ParamStore, say: Callable[[int, str], None]) -> None:
        self._params = params
        self._say = say
        self.hold_target_ned = state.position_ned_m.copy()
        """(3,) where Hold holds (and Return flies to) [m, NED]."""
        self.hold_idle = True
        """Hold entered on the ground: the motors idle until the vehicle flies."""
        self.hold_yaw_rad = 0.0
        """Heading held in the auto modes (the one the mode was entered with)."""
        self.takeoff_alt_amsl_m = math.nan
        """Pending NAV_TAKEOFF altitude (AMSL); NaN: none (MIS_TAKEOFF_ALT above the current one)."""
        self.takeoff_target_down_m = float(state.position_ned_m[2])
        """Down coordinate Takeoff climbs to [m, NED]."""
        self.land_xy_ned = state.position_ned_m[:2].copy()
        """(2,) where Land (and Return's landing) descends [m, NED]."""
        self.rtl_landing = False
        """Return has reached home and is landing."""
        self.origin_alt_amsl_m = 0.0
        """AMSL altitude of the local origin, to convert NAV_TAKEOFF's AMSL altitude into NED."""

    def enter(self, nav: NavState, state: VehicleState, landed: bool, home_ned: np.ndarray) -> None:
        """Set the targets a mode starts from (navigator on_activation)."""
        p = state.position_ned_m
        _, _, yaw = quat_to_euler(state.attitude_q)
        self.hold_yaw_rad = yaw
        if nav == NavState.AUTO_LOITER:
            self.hold_target_ned = p.copy()
            self.hold_idle = landed  # Hold on the ground keeps the motors at idle
        elif nav == NavState.AUTO_LAND:
            self.land_xy_ned = p[:2].copy()
        elif nav == NavState.AUTO_TAKEOFF:
            self.hold_target_ned = p.copy()
            self.set_takeoff_target(state)
        elif nav == NavState.AUTO_RTL:
            self.rtl_landing = False
            self.hold_target_ned = np.array([home_ned[0], home_ned[1], min(p[2], home_ned[2])])

    def set_takeoff_target(self, state: VehicleState) -> None:
        """navigator takeoff.cpp set_takeoff_position: AMSL param7, else MIS_TAKEOFF_ALT above current."""
        params = self._params
        current_amsl = self.origin_alt_amsl_m - float(state.position_ned_m[2])
        alt = self.takeoff_alt_amsl_m
        if not math.isfinite(alt):
            default = params.get("MIS_TAKEOFF_ALT")
            alt = current_amsl + default
            self._say(SEVERITY_INFO, f"Using default takeoff altitude: {default:.1f} m")
        if alt < current_amsl:
            alt = current_amsl
            self._say(SEVERITY_CRITICAL, "Already higher than takeoff altitude")
        self.takeoff_target_down_m = self.origin_alt_amsl_m - alt
        self.takeoff_alt_amsl_m = math.nan  # the command is consumed

    def takeoff_reached(self, state: VehicleState) -> bool:
        """Within NAV_MC_ALT_RAD of the takeoff altitude (navigator reports the takeoff done)."""
        alt_error = abs(state.position_ned_m[2] - self.takeoff_target_down_m)
        return alt_error < self._params.get("NAV_MC_ALT_RAD")

    def takeoff_hold_target(self) -> np.ndarray:
        """(3,) where Hold holds after the takeoff: above the takeoff point at the takeoff altitude."""
        return np.array([self.hold_target_ned[0], self.hold_target_ned[1], self.takeoff_target_down_m])

    def update_return(self, state: VehicleState, home_ned: np.ndarray) -> None:
        """Return: start landing once within RTL_ARRIVAL_RADIUS_M of home (horizontally)."""
        if self.rtl_landing:
            return
        p = state.position_ned_m
        if math.hypot(p[0] - home_ned[0], p[1] - home_ned[1]) < RTL_ARRIVAL_RADIUS_M:
            self.rtl_landing = True
            self.land_xy_ned = home_ned[:2].copy()

    def level_attitude(self) -> np.ndarray:
        """(4,) level attitude at the held heading."""
        return quat_from_euler(0.0, 0.0, self.hold_yaw_rad)

    def actuation(
        self,
        nav: NavState,
        state: VehicleState,
        landed: bool,
        home_ned: np.ndarray,
        gravity_mps2: float,
    ) -> Actuation:
        """What the attitude controller holds in an auto mode (and in any other armed, non-offboard one)."""
        params = self._params
        level = self.level_attitude()
        tilt = math.radians(params.get("MPC_TILTMAX_AIR"))
        acc = params.get("MPC_ACC_HOR")
        cruise = params.get("MPC_XY_CRUISE")
        if nav == NavState.AUTO_LOITER and self.hold_idle:
            if landed:
                return Actuation(level, 0.0)
            self.hold_idle = False
            self.hold_target_ned = state.position_ned_m.copy()
        if nav == NavState.AUTO_TAKEOFF:
            target = np.array([self.hold_target_ned[0], self.hold_target_ned[1], self.takeoff_target_down_m])
            v_cmd = position_velocity_command(
                target, state, cruise, params.get("MPC_TKO_SPEED"), params.get("MPC_Z_VEL_MAX_DN")
            )
        elif nav == NavState.AUTO_LAND or (nav == NavState.AUTO_RTL and self.rtl_landing):
            if state.on_ground:
                # touched down: PX4's position controller winds the thrust down to idle on ground contact,
                # which lets the land detector see "landed"
                return Actuation(level, 0.0)
            target = np.array([self.land_xy_ned[0], self.land_xy_ned[1], state.position_ned_m[2]])
            v_cmd = position_velocity_command(target, state, cruise, 0.0, 0.0)
            v_cmd[2] = landing_speed(float(home_ned[2] - state.position_ned_m[2]), params)
        else:  # Hold, Return (flying home), and any other mode a failsafe could leave armed
            v_cmd = position_velocity_command(
                self.hold_target_ned,
                state,
                cruise,
                params.get("MPC_Z_VEL_MAX_UP"),
                params.get("MPC_Z_VEL_MAX_DN"),
            )
        hover = params.get("MPC_THR_HOVER")  # the controller's belief, not the physics' truth
        return velocity_control(v_cmd, state, self.hold_yaw_rad, gravity_mps2, hover, acc, tilt)
