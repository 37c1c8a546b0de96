"""``swarm vehicle``: one simulated PX4-like multicopter on MAVLink 2 over UDP, like one PX4 SITL instance.

Layers, from pure to I/O:

* ``sim.vehicle_physics``: the truth model (translational dynamics under attitude and thrust), pure.
* ``ParamStore`` and ``Autopilot`` (this module): PX4's commander behaviour that a MAVLink client can observe:
  modes, arming rules, offboard setpoint handling, the offboard-loss failsafe, takeoff / hold / land / return
  with a small internal position controller, auto-disarm. Pure as well: time is an argument, no sockets.
* ``VehicleNode``: the MAVLink side: two UDP links (API/offboard and GCS, PX4 SITL ports), framing, signing,
  counters, telemetry scheduling, lockstep time, a single-threaded ``select`` loop.
* ``main(argv)``: parses the command line, builds the objects, runs the node until SIGINT/SIGTERM.

The PX4 behaviour emulated here, and every choice where this differs from PX4, is documented with PX4 source
references in ``docs/vehicle.md``. This module never imports ``bridge/`` (the agent side of the protocol is
written independently so a shared frame or thrust bug cannot cancel out).

pymavlink: the MAVLink 2 ``common`` dialect is imported directly (``pymavlink.dialects.v20.common``), which
is MAVLink 2 whatever the MAVLINK20 environment variable says; ``mavutil`` (which reads that variable at
import) is not used, so this module sets no process-wide state.
"""

from __future__ import annotations

import argparse
import contextlib
import enum
import hashlib
import hmac
import json
import logging
import math
import os
import select
import signal
import socket
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle_physics import (
    Actuation,
    PhysicsParams,
    VehicleState,
    advance,
    lag_body_rates,
    quat_from_euler,
    quat_from_rotation_matrix,
    quat_normalize,
    quat_to_euler,
)

logger = logging.getLogger(__name__)

MAV = mavlink2  # enum and message constants of the common dialect

COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1, as PX4's autopilot
EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH (flat-earth conversion around the origin)
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, MAVLink 2 signing timestamps count 10 us from here
UNSIGNED_ALLOWED_MSG_IDS = frozenset({MAV.MAVLINK_MSG_ID_HEARTBEAT, MAV.MAVLINK_MSG_ID_RADIO_STATUS})
CONTROL_DT_S = 0.01  # internal position controller period (auto modes), in physics time
OFFBOARD_CHUNK_S = 0.05  # longest physics chunk while no internal controller runs (exact integration anyway)
MAX_PEERS_PER_LINK = 16
MAX_DATAGRAM_BYTES = 1400  # frames sent in one tick share a datagram up to this size (below the Ethernet MTU)
MIN_TICK_S = 0.002
MAX_TICK_S = 0.02
MAX_LOCKSTEP_JUMP_MS = 60_000  # a lockstep setpoint may advance sim time by at most this much
HOUSEKEEPING_PERIOD_S = 0.05  # longest sleep: failsafe and timers are checked at least this often
PEER_EXPIRY_S = 30.0
FLIGHT_SW_VERSION = (
    (1 << 24) | (15 << 16) | (0 << 8) | 255
)  # reported as PX4 v1.15.0, FIRMWARE_VERSION_TYPE_OFFICIAL

# MAV_RESULT
ACCEPTED = MAV.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = MAV.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = MAV.MAV_RESULT_DENIED
UNSUPPORTED = MAV.MAV_RESULT_UNSUPPORTED
FAILED = MAV.MAV_RESULT_FAILED

SEVERITY_CRITICAL = MAV.MAV_SEVERITY_CRITICAL
SEVERITY_WARNING = MAV.MAV_SEVERITY_WARNING
SEVERITY_INFO = MAV.MAV_SEVERITY_INFO


# ==========================================================================================================
# PX4 modes
# ==========================================================================================================


class NavState(enum.Enum):
    """PX4 navigation states a MAVLink client can select; the value is PX4's (main_mode, sub_mode)."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    AUTO_FOLLOW_TARGET = (4, 8)
    AUTO_PRECLAND = (4, 9)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STAB = (7, 0)
    TERMINATION = (10, 0)

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode: (sub_mode << 24) | (main_mode << 16) (PX4 px4_custom_mode.h)."""
        main, sub = self.value
        return (sub << 24) | (main << 16)

    @property
    def label(self) -> str:
        """PX4's user-facing mode name (mode_util::nav_state_names)."""
        return _NAV_LABELS[self]


_NAV_LABELS = {
    NavState.MANUAL: "Manual",
    NavState.ALTCTL: "Altitude",
    NavState.POSCTL: "Position",
    NavState.AUTO_TAKEOFF: "Takeoff",
    NavState.AUTO_LOITER: "Hold",
    NavState.AUTO_MISSION: "Mission",
    NavState.AUTO_RTL: "Return",
    NavState.AUTO_LAND: "Land",
    NavState.AUTO_FOLLOW_TARGET: "Follow Target",
    NavState.AUTO_PRECLAND: "Precision Land",
    NavState.ACRO: "Acro",
    NavState.OFFBOARD: "Offboard",
    NavState.STAB: "Stabilized",
    NavState.TERMINATION: "Termination",
}

_MANUAL_CONTROL_MODES = frozenset(
    {NavState.MANUAL, NavState.ALTCTL, NavState.POSCTL, NavState.ACRO, NavState.STAB}
)
# PX4 mode_requirements.cpp: mode_req_prevent_arming
_PREVENT_ARMING_MODES = frozenset(
    {
        NavState.AUTO_RTL,
        NavState.AUTO_LAND,
        NavState.AUTO_FOLLOW_TARGET,
        NavState.AUTO_PRECLAND,
        NavState.TERMINATION,
    }
)
# modes PX4 has but this simulator does not fly: selectable while disarmed (as PX4 allows any change then),
# never runnable
_NOT_EMULATED_MODES = frozenset({NavState.AUTO_FOLLOW_TARGET, NavState.AUTO_PRECLAND})
_AUTO_MODES = frozenset(
    {
        NavState.AUTO_TAKEOFF,
        NavState.AUTO_LOITER,
        NavState.AUTO_MISSION,
        NavState.AUTO_RTL,
        NavState.AUTO_LAND,
        NavState.AUTO_PRECLAND,
    }
)


def nav_state_from_set_mode(base_mode: int, main_mode: int, sub_mode: int) -> tuple[NavState | None, bool]:
    """Decode MAV_CMD_DO_SET_MODE's params as PX4's commander does (Commander::handle_command).

    Returns (nav_state, rejected): (None, False) means "nothing to change, accept" (an unknown main mode is
    ACCEPTED without a change on real PX4); (None, True) an unsupported AUTO sub mode (rejected).
    """
    if base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        if main_mode == 4:  # AUTO
            if sub_mode == 0:
                return NavState.AUTO_MISSION, False
            for nav in NavState:
                if nav.value == (4, sub_mode):
                    return nav, False
            return None, True
        if main_mode == 3:  # POSCTL (its ORBIT / SLOW sub modes are not emulated: plain POSCTL)
            return NavState.POSCTL, False
        for nav in NavState:
            # Termination is only reached through MAV_CMD_DO_FLIGHTTERMINATION (not a DO_SET_MODE main mode)
            if nav.value[0] == main_mode and nav != NavState.TERMINATION:
                return nav, False
        return None, False
    if base_mode & MAV.MAV_MODE_FLAG_AUTO_ENABLED:
        return NavState.AUTO_MISSION, False
    if base_mode & MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
        if base_mode & MAV.MAV_MODE_FLAG_GUIDED_ENABLED:
            return NavState.POSCTL, False
        if base_mode & MAV.MAV_MODE_FLAG_STABILIZE_ENABLED:
            return NavState.STAB, False
        return NavState.MANUAL, False
    return None, False


# ==========================================================================================================
# Parameters
# ==========================================================================================================


@dataclass(frozen=True)
class ParamSpec:
    """One emulated PX4 parameter."""

    name: str
    """PX4 name (at most 16 characters)."""
    default: float
    """Default value (PX4's, unless the description says otherwise)."""
    is_int: bool
    """True for MAV_PARAM_TYPE_INT32 (sent bytewise, as PX4 does), False for MAV_PARAM_TYPE_REAL32."""
    description: str
    """What the simulator does with it."""


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_DISARM_LAND", 2.0, False, "auto-disarm delay after landing [s]; <= 0 disables"),
    ParamSpec(
        "COM_DISARM_PRFLT", 10.0, False, "auto-disarm delay when armed but not taking off [s]; <= 0 disables"
    ),
    ParamSpec(
        "COM_OBL_RC_ACT",
        5.0,
        True,
        "offboard-loss action: 0-2,5 Hold, 3 Return, 4 Land, 6 Terminate, 7 Disarm",
    ),
    ParamSpec("COM_OF_LOSS_T", 1.0, False, "offboard signal timeout [s]"),
    ParamSpec("LNDMC_TRIG_TIME", 1.0, False, "land detector: time the landed conditions must hold [s]"),
    ParamSpec("LNDMC_XY_VEL_MAX", 1.5, False, "land detector: horizontal speed limit [m/s]"),
    ParamSpec("LNDMC_Z_VEL_MAX", 0.5, False, "land detector: vertical speed limit [m/s]"),
    ParamSpec("MAV_SYS_ID", 1.0, True, "system id (read at start; a change needs a restart, as on PX4)"),
    ParamSpec("MAV_TYPE", 2.0, True, "MAV_TYPE_QUADROTOR"),
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, False, "default takeoff altitude above the current one [m]"),
    ParamSpec("MPC_ACC_HOR", 3.0, False, "horizontal acceleration limit of the internal controller [m/s^2]"),
    ParamSpec("MPC_LAND_ALT1", 10.0, False, "above this height, descend at MPC_Z_V_AUTO_DN [m]"),
    ParamSpec("MPC_LAND_ALT2", 5.0, False, "below this height, descend at MPC_LAND_SPEED [m]"),
    ParamSpec("MPC_LAND_SPEED", 0.7, False, "final landing descent speed [m/s]"),
    ParamSpec("MPC_MANTHR_MIN", 0.08, False, "land detector: minimal thrust outside climb-rate modes"),
    ParamSpec("MPC_THR_HOVER", 0.5, False, "hover thrust: the physics map F = m g u / MPC_THR_HOVER"),
    ParamSpec("MPC_THR_MIN", 0.12, False, "land detector: minimal thrust of climb-rate modes (with hover)"),
    ParamSpec("MPC_TILTMAX_AIR", 45.0, False, "tilt limit of the internal controller [deg]"),
    ParamSpec("MPC_TKO_SPEED", 1.5, False, "takeoff climb speed [m/s]"),
    ParamSpec("MPC_XY_CRUISE", 5.0, False, "horizontal speed limit in auto modes [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, False, "descent speed limit of hold [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, False, "climb speed limit of hold [m/s]"),
    ParamSpec("MPC_Z_V_AUTO_DN", 1.5, False, "landing descent speed above MPC_LAND_ALT1 [m/s]"),
    ParamSpec("NAV_MC_ALT_RAD", 0.8, False, "takeoff altitude acceptance radius [m]"),
    ParamSpec("SYS_AUTOSTART", 4001.0, True, "airframe id (4001: x500 quadrotor in PX4 SITL)"),
)


def _float_bits_from_int(value: int) -> float:
    """PX4's bytewise INT32 encoding: the int32's bytes reinterpreted as the float32 param_value field."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def _int_from_float_bits(value: float) -> int:
    """Inverse of the bytewise encoding: the float32 field's bytes read as an int32."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


class ParamStore:
    """The emulated PX4 parameters, indexed in name order (PX4 sorts its parameters by name)."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._specs = {spec.name: spec for spec in sorted(PARAM_SPECS, key=lambda s: s.name)}
        self._values: dict[str, float] = {name: spec.default for name, spec in self._specs.items()}
        for name, value in (overrides or {}).items():
            if name not in self._specs:
                raise KeyError(f"unknown parameter {name!r}")
            self._values[name] = float(int(value)) if self._specs[name].is_int else float(value)
        self.names: tuple[str, ...] = tuple(self._specs)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __len__(self) -> int:
        return len(self.names)

    def get(self, name: str) -> float:
        """Current value (ints as float)."""
        return self._values[name]

    def is_int(self, name: str) -> bool:
        """True for INT32 parameters."""
        return self._specs[name].is_int

    def index(self, name: str) -> int:
        """PARAM_VALUE param_index of a parameter."""
        return self.names.index(name)

    def set(self, name: str, value: float) -> None:
        """Store a value (callers validate); ints are truncated."""
        self._values[name] = float(int(value)) if self._specs[name].is_int else float(value)

    def wire_value(self, name: str) -> tuple[float, int]:
        """(param_value, param_type) as PX4 puts them in PARAM_VALUE (INT32 bytewise)."""
        if self.is_int(name):
            return _float_bits_from_int(int(self._values[name])), MAV.MAV_PARAM_TYPE_INT32
        return self._values[name], MAV.MAV_PARAM_TYPE_REAL32


# ==========================================================================================================
# Internal position controller (what PX4's multicopter position controller does, simplified)
# ==========================================================================================================

K_P_XY = 0.95  # MPC_XY_P
K_P_Z = 1.0  # MPC_Z_P
K_V_XY = 1.8  # MPC_XY_VEL_P_ACC
K_V_Z = 4.0  # MPC_Z_VEL_P_ACC
ACC_UP_MAX = 4.0  # MPC_ACC_UP_MAX [m/s^2]
ACC_DOWN_MAX = 3.0  # MPC_ACC_DOWN_MAX [m/s^2]


def velocity_control(
    velocity_cmd_ned: np.ndarray,
    state: VehicleState,
    yaw_rad: float,
    physics: PhysicsParams,
    acc_hor_max: float,
    tilt_max_rad: float,
) -> Actuation:
    """Attitude and thrust that track a velocity command (P on velocity, acceleration limits), pure.

    The commanded acceleration a_cmd is turned into the thrust acceleration f = a_cmd - g e_z; the body z axis
    is aligned with -f, the heading kept at yaw_rad, and the thrust is |f| u_hover / g.
    """
    g = physics.gravity_mps2
    err = velocity_cmd_ned - state.velocity_ned_mps
    a_xy = K_V_XY * err[:2]
    a_z = min(ACC_DOWN_MAX, max(-ACC_UP_MAX, K_V_Z * err[2]))
    f_up = g - a_z  # vertical thrust acceleration needed, >= g - ACC_DOWN_MAX > 0
    a_xy_limit = min(acc_hor_max, f_up * math.tan(tilt_max_rad))
    norm_xy = math.hypot(a_xy[0], a_xy[1])
    if norm_xy > a_xy_limit:
        a_xy = a_xy * (a_xy_limit / norm_xy)
    f = np.array([a_xy[0], a_xy[1], a_z - g])  # thrust acceleration in NED (points up: negative z)
    mag = math.sqrt(float(f @ f))
    b3 = -f / mag  # body down axis in NED
    heading = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    b2 = np.cross(b3, heading)
    b2 /= math.sqrt(float(b2 @ b2))
    b1 = np.cross(b2, b3)
    q = quat_from_rotation_matrix(np.column_stack((b1, b2, b3)))
    thrust = min(1.0, max(0.0, mag * physics.hover_thrust / g))
    return Actuation(q, thrust)


def position_velocity_command(
    target_ned: np.ndarray, state: VehicleState, max_xy: float, max_up: float, max_down: float
) -> np.ndarray:
    """Velocity command of the P position loop with PX4-like speed limits, shape (3,)."""
    err = target_ned - state.position_ned_m
    v_xy = K_P_XY * err[:2]
    norm_xy = math.hypot(v_xy[0], v_xy[1])
    if norm_xy > max_xy:
        v_xy = v_xy * (max_xy / norm_xy)
    v_z = min(max_down, max(-max_up, K_P_Z * err[2]))
    return np.array([v_xy[0], v_xy[1], v_z])


# ==========================================================================================================
# Autopilot: PX4 commander behaviour, pure (time is passed in)
# ==========================================================================================================


@dataclass(frozen=True)
class OffboardSetpoint:
    """A latched SET_ATTITUDE_TARGET that counts as proof of life (attitude or rates, with thrust)."""

    attitude_q: np.ndarray
    """(4,) commanded attitude (for rates: where the rate integration starts)."""
    thrust: float
    """Normalized thrust in [0, 1]."""
    body_rates_radps: np.ndarray | None
    """(3,) body rates when the attitude is ignored (type_mask bit 128), else None."""
    type_mask: int
    """The message's type_mask, echoed in ATTITUDE_TARGET."""


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic position of the local NED origin (PX4 SITL's PX4_HOME_LAT/LON/ALT)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def to_global(self, ned_m: np.ndarray) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) of a local NED point, flat-earth around the origin."""
        lat = self.lat_deg + math.degrees(float(ned_m[0]) / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(
            float(ned_m[1]) / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg)))
        )
        return lat, lon, self.alt_m - float(ned_m[2])


class Autopilot:
    """The observable part of PX4's commander + navigator + position controller for one multicopter.

    No clock and no socket: time enters only through ``advance_to(t_s)`` (physics time), and commands act at
    the current physics time ``self.t``. Texts for the user (STATUSTEXT) accumulate in ``messages``.
    """

    def __init__(
        self, physics: PhysicsParams, params: ParamStore, state: VehicleState, t0_s: float = 0.0
    ) -> None:
        self.physics = physics
        self.params = params
        self.state = state
        self.t = t0_s
        self.armed = False
        self.armed_t = 0.0
        self.user_mode = NavState.AUTO_LOITER  # PX4 UserModeIntention default
        self.mode_after_disarm = NavState.AUTO_LOITER
        self.nav = NavState.AUTO_LOITER
        self.failsafe_action: str | None = None  # active offboard-loss fallback: hold, land, rtl, terminate
        self.offboard_setpoint: OffboardSetpoint | None = None
        self.last_proof_t: float | None = None
        self.landed = True
        self.have_taken_off = False
        self.landed_since_t: float | None = self.t
        self.home_ned = state.position_ned_m.copy()
        self.applied = Actuation(state.attitude_q, 0.0)
        self.messages: list[tuple[int, str]] = []
        self.mode_changes: list[tuple[float, str]] = []
        self._hold_target = state.position_ned_m.copy()
        self._hold_idle = True
        self._hold_yaw = 0.0
        self._takeoff_alt_amsl = math.nan
        self._takeoff_target_d = state.position_ned_m[2]
        self._land_xy = state.position_ned_m[:2].copy()
        self._rtl_landing = False
        self._landing_candidate_since: float | None = None
        self._origin_alt_m = 0.0  # only for AMSL <-> NED conversions of takeoff altitudes
        self._enter_nav(self.nav)

    # ---------------------------------------------------------------- configuration

    def set_origin_altitude(self, alt_amsl_m: float) -> None:
        """AMSL altitude of the local origin, to convert NAV_TAKEOFF's AMSL altitude into NED."""
        self._origin_alt_m = alt_amsl_m

    def on_param_changed(self, name: str) -> None:
        """React to a parameter change (MPC_THR_HOVER changes the physics thrust mapping)."""
        if name == "MPC_THR_HOVER":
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
        return {3: "rtl", 4: "land", 6: "terminate", 7: "disarm"}.get(
            int(self.params.get("COM_OBL_RC_ACT")), "hold"
        )

    def arming_denied_reason(self, nav: NavState, signal_ok: bool) -> str | None:
        """Why arming in nav would be denied (PX4 HealthAndArmingChecks::canArm), or None."""
        if nav == NavState.OFFBOARD and not signal_ok:
            return "offboard control signal lost"
        if nav in _MANUAL_CONTROL_MODES:
            return "manual control lost"
        if nav == NavState.AUTO_MISSION:
            return "no valid mission available"
        if nav in _PREVENT_ARMING_MODES:
            return f"{nav.label} mode prevents arming"
        return None

    def can_run(self, nav: NavState, signal_ok: bool) -> bool:
        """PX4 HealthAndArmingChecks::canRun for an in-flight mode change."""
        if nav == NavState.OFFBOARD:
            return signal_ok
        if nav in _MANUAL_CONTROL_MODES or nav == NavState.AUTO_MISSION or nav in _NOT_EMULATED_MODES:
            return False
        return nav != NavState.TERMINATION

    @property
    def base_mode(self) -> int:
        """HEARTBEAT base_mode as PX4 builds it from vehicle_control_mode (HEARTBEAT.hpp, control_mode.cpp)"""
        flags = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            flags |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
        nav = self.nav
        if nav in _MANUAL_CONTROL_MODES:
            flags |= MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if nav != NavState.ACRO:
                flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED  # attitude control (MANUAL too on a multicopter)
        elif nav in _AUTO_MODES:
            flags |= MAV.MAV_MODE_FLAG_AUTO_ENABLED | MAV.MAV_MODE_FLAG_GUIDED_ENABLED
            flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif nav == NavState.AUTO_FOLLOW_TARGET:
            flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif nav == NavState.OFFBOARD:
            sp = self.offboard_setpoint
            if sp is not None and sp.body_rates_radps is None:
                flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED  # attitude offboard: attitude control enabled
        return flags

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
        if self.nav == NavState.AUTO_LAND or (self.nav == NavState.AUTO_RTL and self._rtl_landing):
            return MAV.MAV_LANDED_STATE_LANDING
        return MAV.MAV_LANDED_STATE_IN_AIR

    def body_rates(self) -> np.ndarray:
        """Body angular velocity reported in ATTITUDE (rad/s, FRD)."""
        applied = self.applied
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
        """Store a proof-of-life setpoint; it is applied only while the navigation state is OFFBOARD."""
        self.offboard_setpoint = setpoint
        self.last_proof_t = self.t
        self._update_modes()

    def change_mode(self, nav: NavState, signal_ok: bool) -> bool:
        """PX4 UserModeIntention::change: always allowed while disarmed, else only if the mode can run."""
        if self.nav == NavState.TERMINATION or self.user_mode == NavState.TERMINATION:
            return False  # PX4 never leaves termination
        if self.armed and not self.can_run(nav, signal_ok):
            return False
        self.user_mode = nav
        if nav not in _PREVENT_ARMING_MODES or nav == NavState.TERMINATION:
            self.mode_after_disarm = nav
        if nav == NavState.AUTO_TAKEOFF and self.nav == NavState.AUTO_TAKEOFF:
            self._set_takeoff_target()  # a new takeoff command while taking off updates the target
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
        self._takeoff_alt_amsl = alt_amsl_m
        return self.command_mode(NavState.AUTO_TAKEOFF, signal_ok)

    def arm(self, signal_ok: bool) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1; PX4 checks external commands even when forced."""
        if self.armed:
            return ACCEPTED
        reason = self.arming_denied_reason(self.nav, signal_ok)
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
        while self.t < t_s:
            self._update_modes()
            remaining = t_s - self.t
            dt = min(remaining, self._chunk_limit())
            deadline = self._next_deadline()
            if deadline is not None and self.t < deadline < self.t + dt:
                dt = deadline - self.t
            actuation = self._actuation()
            self.applied = actuation
            self.state, end_actuation = advance(self.state, actuation, dt, self.physics)
            sp = self.offboard_setpoint
            if (
                self.nav == NavState.OFFBOARD
                and self.armed
                and sp is not None
                and sp.body_rates_radps is not None
            ):
                # the rate integration continues from where it got to
                self.offboard_setpoint = replace(sp, attitude_q=end_actuation.attitude_q)
            self.t = t_s if dt >= remaining else self.t + dt
            self._after_step()
        self._update_modes()

    def _chunk_limit(self) -> float:
        uses_controller = self.armed and self.nav not in (NavState.OFFBOARD, NavState.TERMINATION)
        return CONTROL_DT_S if uses_controller else OFFBOARD_CHUNK_S

    def _next_deadline(self) -> float | None:
        """Physics time of the next offboard-loss or auto-disarm event, to end a chunk exactly there."""
        deadlines = []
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
        alt_error = abs(self.state.position_ned_m[2] - self._takeoff_target_d)
        if (
            self.nav == NavState.AUTO_TAKEOFF
            and not self.landed
            and alt_error < self.params.get("NAV_MC_ALT_RAD")
        ):
            # navigator reports the takeoff done; commander switches to Hold at the takeoff setpoint
            target = np.array([self._hold_target[0], self._hold_target[1], self._takeoff_target_d])
            self.change_mode(NavState.AUTO_LOITER, signal_ok=False)
            self._hold_target = target
        if self.nav == NavState.AUTO_RTL and not self._rtl_landing:
            p = self.state.position_ned_m
            if math.hypot(p[0] - self.home_ned[0], p[1] - self.home_ned[1]) < 1.0:
                self._rtl_landing = True
                self._land_xy = self.home_ned[:2].copy()

    def _landing_candidate(self) -> bool:
        """PX4 MulticopterLandDetector's conditions for "maybe landed" (without its timing).

        Thrust-based, not contact-based: the thrust being flown is at most the minimal throttle (climb-rate
        controlled modes: MPC_THR_MIN + 10 % of the range up to hover; others, e.g. offboard attitude:
        MPC_MANTHR_MIN + 0.01), no vertical (LNDMC_Z_VEL_MAX) or horizontal (LNDMC_XY_VEL_MAX) movement, and
        no free fall (specific force >= 2 m/s^2). A vehicle resting on the ground at hover thrust is "flying".
        """
        p = self.params
        if self.nav in _AUTO_MODES:
            thr_min = p.get("MPC_THR_MIN")
            min_thrust = thr_min + (self.physics.hover_thrust - thr_min) * 0.1
        else:
            min_thrust = p.get("MPC_MANTHR_MIN") + 0.01
        v = self.state.velocity_ned_mps
        if self.applied.thrust > min_thrust or abs(v[2]) > p.get("LNDMC_Z_VEL_MAX"):
            return False
        if math.hypot(v[0], v[1]) > p.get("LNDMC_XY_VEL_MAX"):
            return False
        # an accelerometer on the ground reads g; in the air it reads the thrust acceleration only
        specific_force = (
            self.physics.gravity_mps2
            if self.state.on_ground
            else (self.physics.gravity_mps2 * self.applied.thrust / self.physics.hover_thrust)
        )
        return specific_force >= 2.0

    def _update_landed(self) -> None:
        """PX4's land detector: landed while disarmed; armed, after the candidate held for LNDMC_TRIG_TIME
        (landed -> flying is immediate, as PX4's hysteresis only delays the way to "landed")."""
        if not self.armed:
            landed = True
            self._landing_candidate_since = None
        elif self._landing_candidate():
            if self._landing_candidate_since is None:
                self._landing_candidate_since = self.t
            landed = self.landed or self.t >= self._landing_candidate_since + self.params.get(
                "LNDMC_TRIG_TIME"
            )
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
            self._enter_nav(nav)

    def _enter_nav(self, nav: NavState) -> None:
        """Set the targets a mode starts from (navigator on_activation)."""
        p = self.state.position_ned_m
        _, _, yaw = quat_to_euler(self.state.attitude_q)
        self._hold_yaw = yaw
        if nav == NavState.AUTO_LOITER:
            self._hold_target = p.copy()
            self._hold_idle = self.landed  # Hold on the ground keeps the motors at idle
        elif nav == NavState.AUTO_LAND:
            self._land_xy = p[:2].copy()
        elif nav == NavState.AUTO_TAKEOFF:
            self._hold_target = p.copy()
            self._set_takeoff_target()
        elif nav == NavState.AUTO_RTL:
            self._rtl_landing = False
            self._hold_target = np.array([self.home_ned[0], self.home_ned[1], min(p[2], self.home_ned[2])])

    def _set_takeoff_target(self) -> None:
        """navigator takeoff.cpp set_takeoff_position: AMSL param7, else MIS_TAKEOFF_ALT above current."""
        current_amsl = self._origin_alt_m - float(self.state.position_ned_m[2])
        alt = self._takeoff_alt_amsl
        if not math.isfinite(alt):
            default = self.params.get("MIS_TAKEOFF_ALT")
            alt = current_amsl + default
            self.say(SEVERITY_INFO, f"Using default takeoff altitude: {default:.1f} m")
        if alt < current_amsl:
            alt = current_amsl
            self.say(SEVERITY_CRITICAL, "Already higher than takeoff altitude")
        self._takeoff_target_d = self._origin_alt_m - alt
        self._takeoff_alt_amsl = math.nan  # the command is consumed

    def _actuation(self) -> Actuation:
        """What the attitude controller holds during the next chunk, for the current mode."""
        level = quat_from_euler(0.0, 0.0, self._hold_yaw)
        if not self.armed or self.nav == NavState.TERMINATION:
            return Actuation(self.state.attitude_q, 0.0)
        if self.nav == NavState.OFFBOARD:
            sp = self.offboard_setpoint
            if sp is None:
                return Actuation(level, 0.0)
            return Actuation(sp.attitude_q, sp.thrust, sp.body_rates_radps)
        p = self.params
        tilt = math.radians(p.get("MPC_TILTMAX_AIR"))
        acc = p.get("MPC_ACC_HOR")
        cruise = p.get("MPC_XY_CRUISE")
        if self.nav == NavState.AUTO_LOITER and self._hold_idle:
            if self.landed:
                return Actuation(level, 0.0)
            self._hold_idle = False
            self._hold_target = self.state.position_ned_m.copy()
        if self.nav == NavState.AUTO_TAKEOFF:
            target = np.array([self._hold_target[0], self._hold_target[1], self._takeoff_target_d])
            v_cmd = position_velocity_command(
                target, self.state, cruise, p.get("MPC_TKO_SPEED"), p.get("MPC_Z_VEL_MAX_DN")
            )
        elif self.nav == NavState.AUTO_LAND or (self.nav == NavState.AUTO_RTL and self._rtl_landing):
            if self.state.on_ground:
                # touched down: PX4's position controller winds the thrust down to idle on ground contact,
                # which lets the land detector see "landed"
                return Actuation(level, 0.0)
            target = np.array([self._land_xy[0], self._land_xy[1], self.state.position_ned_m[2]])
            v_cmd = position_velocity_command(target, self.state, cruise, 0.0, 0.0)
            v_cmd[2] = self._landing_speed()
        else:  # Hold, Return (flying home), and any other mode a failsafe could leave armed
            v_cmd = position_velocity_command(
                self._hold_target, self.state, cruise, p.get("MPC_Z_VEL_MAX_UP"), p.get("MPC_Z_VEL_MAX_DN")
            )
        return velocity_control(v_cmd, self.state, self._hold_yaw, self.physics, acc, tilt)

    def _landing_speed(self) -> float:
        """PX4 landing speed profile over the height above home: MPC_Z_V_AUTO_DN down to MPC_LAND_SPEED."""
        p = self.params
        height = float(self.home_ned[2] - self.state.position_ned_m[2])
        fast, slow = p.get("MPC_Z_V_AUTO_DN"), p.get("MPC_LAND_SPEED")
        alt1, alt2 = p.get("MPC_LAND_ALT1"), p.get("MPC_LAND_ALT2")
        if height >= alt1:
            return fast
        if height <= alt2 or alt1 <= alt2:
            return slow
        return slow + (fast - slow) * (height - alt2) / (alt1 - alt2)


# ==========================================================================================================
# MAVLink framing and signing
# ==========================================================================================================


def split_frames(datagram: bytes) -> Iterator[tuple[str, bytes]]:
    """Cut a UDP datagram into candidate MAVLink frames.

    Yields ("frame", bytes) for each frame whose length fits, ("bad_prefix", junk) for bytes that do not
    start a frame, ("truncated", rest) for a frame cut short by the end of the datagram.
    """
    n = len(datagram)
    i = 0
    while i < n:
        magic = datagram[i]
        if magic == mavlink2.PROTOCOL_MARKER_V2:
            if n - i < 10:
                yield "truncated", datagram[i:]
                return
            length = 10 + datagram[i + 1] + 2
            if datagram[i + 2] & mavlink2.MAVLINK_IFLAG_SIGNED:
                length += mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
        elif magic == mavlink2.PROTOCOL_MARKER_V1:
            if n - i < 6:
                yield "truncated", datagram[i:]
                return
            length = 6 + datagram[i + 1] + 2
        else:
            j = i + 1
            while j < n and datagram[j] not in (mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2):
                j += 1
            yield "bad_prefix", datagram[i:j]
            i = j
            continue
        if i + length > n:
            yield "truncated", datagram[i:]
            return
        yield "frame", datagram[i : i + length]
        i += length


def load_signing_key(path: Path) -> bytes:
    """Read a MAVLink 2 signing key: a file of exactly 32 raw bytes, or a text file of 64 hex characters."""
    raw = path.read_bytes()
    if len(raw) == 32:
        return raw
    try:
        text = raw.decode("ascii").strip()
        if len(text) == 64:
            return bytes.fromhex(text)
    except (UnicodeDecodeError, ValueError):
        pass
    # never echo the content: it may be a (malformed) secret
    raise ValueError(f"signing key file {path} must hold 32 raw bytes or 64 hex characters")


def signing_timestamp_now() -> int:
    """Signing timestamp for now: 10 us units since 2015-01-01 (wall clock: restarts never go back)."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


class SignatureChecker:
    """Incoming MAVLink 2 signature verification for one link (one UDP socket, possibly many peers).

    The vehicle verifies signatures itself instead of through pymavlink's ``MAVLink.decode`` because pymavlink
    records a new stream's timestamp before checking the signature (a forged frame could then block the real
    sender) and cannot tell "unsigned" from "bad signature". Replay protection follows the MAVLink 2 spec: per
    stream (link_id, sysid, compid) the timestamp must increase; a new stream may be at most one minute behind
    our own timestamp.
    """

    def __init__(
        self, key: bytes, own_timestamp: Callable[[], int], bump_timestamp: Callable[[int], None]
    ) -> None:
        self._key = key
        self._own_timestamp = own_timestamp
        self._bump_timestamp = bump_timestamp
        self._streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes, sysid: int, compid: int) -> str | None:
        """None if the signed frame is authentic and fresh, else the counter name of the rejection."""
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return "bad_signature"
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, sysid, compid)
        last = self._streams.get(stream)
        if last is not None and timestamp <= last:
            return "signature_replayed"
        if last is None and timestamp + 6_000_000 < self._own_timestamp():
            return "signature_too_old"
        self._streams[stream] = timestamp
        self._bump_timestamp(timestamp)
        return None


# ==========================================================================================================
# The node: UDP links, dispatch, telemetry, lockstep
# ==========================================================================================================

# message id -> (default rate on the API link, on the GCS link) [Hz]; 0: on request / SET_MESSAGE_INTERVAL
STREAM_DEFAULT_HZ: dict[int, tuple[float, float]] = {
    MAV.MAVLINK_MSG_ID_HEARTBEAT: (1.0, 1.0),
    MAV.MAVLINK_MSG_ID_ATTITUDE: (100.0, 10.0),
    MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: (50.0, 0.0),
    MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (30.0, 5.0),
    MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (50.0, 5.0),
    MAV.MAVLINK_MSG_ID_GPS_RAW_INT: (8.0, 1.0),
    MAV.MAVLINK_MSG_ID_SYS_STATUS: (5.0, 1.0),
    MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (1.0, 1.0),
    MAV.MAVLINK_MSG_ID_HOME_POSITION: (0.5, 0.5),
    MAV.MAVLINK_MSG_ID_ALTITUDE: (10.0, 1.0),
    MAV.MAVLINK_MSG_ID_VFR_HUD: (10.0, 4.0),
    MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET: (10.0, 2.0),
    MAV.MAVLINK_MSG_ID_SYSTEM_TIME: (1.0, 1.0),
    MAV.MAVLINK_MSG_ID_BATTERY_STATUS: (0.0, 0.5),
    MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION: (0.0, 0.0),
}

_TARGETED_MSG_TYPES = frozenset(
    {
        "COMMAND_LONG",
        "COMMAND_INT",
        "SET_ATTITUDE_TARGET",
        "PARAM_REQUEST_LIST",
        "PARAM_REQUEST_READ",
        "PARAM_SET",
        "MISSION_REQUEST_LIST",
        "MISSION_COUNT",
        "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT",
        "SET_MODE",
    }
)


@dataclass(frozen=True)
class LinkConfig:
    """One UDP link of the vehicle."""

    name: str
    """'api' (offboard / MAVSDK, PX4 SITL 14540 + i) or 'gcs' (QGroundControl / MAVProxy, 14550)."""
    bind_addr: tuple[str, int]
    """Local (host, port) the vehicle sends from and listens on."""
    remote_addr: tuple[str, int]
    """Where the vehicle sends first (heartbeats and telemetry) before anyone talks to it."""
    link_id: int
    """MAVLink 2 signing link id of this link."""


@dataclass(frozen=True)
class NodeConfig:
    """Everything the node needs besides the autopilot."""

    sysid: int
    """Our MAVLink system id."""
    links: tuple[LinkConfig, ...]
    """The UDP links (API first)."""
    origin: GeoOrigin
    """Geodetic position of the local NED origin."""
    lockstep: bool = False
    """Physics time advances only with stamped SET_ATTITUDE_TARGETs (see docs/vehicle.md)."""
    signing_key: bytes | None = field(default=None, repr=False)
    """MAVLink 2 signing secret (never logged)."""
    noise_std: float = 0.0
    """Standard deviation of the reported position [m] and velocity [m/s] noise."""
    seed: int = 0
    """Seed of the measurement noise."""
    telemetry_rate_scale: float = 1.0
    """Multiplies every default stream rate except HEARTBEAT (for large swarms on small machines)."""
    stats_file: Path | None = None
    """Where to write the counters as JSON at exit."""
    instance: int = 0
    """PX4 SITL instance number (only reported)."""


SYS_STATUS_SENSORS = (
    MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | MAV.MAV_SYS_STATUS_SENSOR_3D_MAG
    | MAV.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | MAV.MAV_SYS_STATUS_SENSOR_GPS
    | MAV.MAV_SYS_STATUS_AHRS
    | MAV.MAV_SYS_STATUS_SENSOR_BATTERY
    | MAV.MAV_SYS_STATUS_PREARM_CHECK
)
"""SYS_STATUS present / enabled bits (and healthy, except PREARM_CHECK while not armable)."""


@dataclass(frozen=True)
class _Snapshot:
    """Telemetry values derived from one physics state (plain floats, shared by all messages of a tick)."""

    t_ms: int
    state: VehicleState
    applied: Actuation
    home: np.ndarray
    p: tuple[float, float, float]
    v: tuple[float, float, float]
    q: tuple[float, float, float, float]
    euler: tuple[float, float, float]
    rates: tuple[float, ...]
    lat: float
    lon: float
    alt: float
    home_alt: float


class _Stream:
    __slots__ = ("interval_s", "next_due")

    def __init__(self, interval_s: float, now: float) -> None:
        self.interval_s = interval_s
        self.next_due = now


class _Link:
    """Runtime state of one UDP link."""

    def __init__(self, config: LinkConfig, sock: socket.socket, sysid: int) -> None:
        self.config = config
        self.sock = sock
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT_ID)
        self.peers: dict[tuple[str, int], float] = {}
        self.streams: dict[int, _Stream] = {}
        self.checker: SignatureChecker | None = None

    def destinations(self) -> list[tuple[str, int]]:
        """The configured remote plus everyone who talked to us recently (deduplicated)."""
        out = [self.config.remote_addr]
        out.extend(addr for addr in self.peers if addr != self.config.remote_addr)
        return out


class VehicleNode:
    """The MAVLink face of one simulated vehicle: owns the sockets, the clock use and the main loop."""

    def __init__(
        self,
        config: NodeConfig,
        autopilot: Autopilot,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.autopilot = autopilot
        self.counters: Counter[str] = Counter()
        self.stop_reason: str | None = None
        self._clock = clock
        self._wall_clock = wall_clock
        self._t0 = clock()
        self._parser = mavlink2.MAVLink(None)  # decode only; signatures are checked by SignatureChecker
        self._links: list[_Link] = []
        self._last_proof_wall: float | None = None
        self._sim_ms = 0  # lockstep physics time [ms]
        self._noise_cache: tuple[int, np.ndarray, np.ndarray] | None = None
        self._snap: _Snapshot | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._outbox: dict[tuple[_Link, tuple[str, int]], list[bytes]] = {}
        autopilot.set_origin_altitude(config.origin.alt_m)

    # ---------------------------------------------------------------- lifecycle

    def open(self) -> None:
        """Bind the sockets (non-blocking) and the self-pipe that wakes the loop on a signal."""
        for link_cfg in self.config.links:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.setblocking(False)
                # room for bursts (the kernel caps this at net.core.rmem_max)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                sock.bind(link_cfg.bind_addr)
            except OSError:
                sock.close()
                self.close()
                raise
            link = _Link(link_cfg, sock, self.config.sysid)
            if self.config.signing_key is not None:
                self._setup_signing(link)
            self._links.append(link)
            now = self._now()
            for msg_id, rates in STREAM_DEFAULT_HZ.items():
                link.streams[msg_id] = _Stream(
                    self._default_interval(msg_id, link_cfg.name == "api", rates), now
                )
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)

    def _setup_signing(self, link: _Link) -> None:
        key = self.config.signing_key
        assert key is not None
        signing = link.mav.signing
        signing.secret_key = key
        signing.sign_outgoing = True
        signing.link_id = link.config.link_id
        signing.timestamp = signing_timestamp_now()

        def own() -> int:
            return max(lk.mav.signing.timestamp for lk in self._links) if self._links else signing.timestamp

        def bump(ts: int) -> None:
            # MAVLink 2: our next timestamp is at least the newest one seen
            for lk in [*self._links, link]:
                lk.mav.signing.timestamp = max(lk.mav.signing.timestamp, ts)

        link.checker = SignatureChecker(key, own, bump)

    def close(self) -> None:
        """Close every socket; idempotent."""
        for link in self._links:
            link.sock.close()
        self._links = []
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None

    def __enter__(self) -> VehicleNode:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wakeup_fd(self) -> int:
        """File descriptor for ``signal.set_wakeup_fd`` so a signal interrupts the select at once."""
        assert self._wake_w is not None, "open() first"
        return self._wake_w.fileno()

    def request_stop(self, reason: str) -> None:
        """Ask the loop to end after the current iteration (safe from a signal handler)."""
        if self.stop_reason is None:
            self.stop_reason = reason

    # ---------------------------------------------------------------- time

    def _default_interval(self, msg_id: int, api: bool, rates: tuple[float, float] | None = None) -> float:
        rates = rates if rates is not None else STREAM_DEFAULT_HZ.get(msg_id, (0.0, 0.0))
        hz = rates[0] if api else rates[1]
        if msg_id != MAV.MAVLINK_MSG_ID_HEARTBEAT:
            hz *= self.config.telemetry_rate_scale
        return 1.0 / hz if hz > 0.0 else 0.0

    def _now(self) -> float:
        """Seconds since the node started (wall, monotonic)."""
        return self._clock() - self._t0

    def time_boot_ms(self) -> int:
        """time_boot_ms of outgoing messages: physics time (lockstep: the sim time in ms)."""
        if self.config.lockstep:
            return self._sim_ms
        return int(self.autopilot.t * 1000.0)

    def _signal_ok(self) -> bool:
        """Offboard signal good enough to enter OFFBOARD / arm in it: a proof-of-life setpoint within
        COM_OF_LOSS_T of wall time (in lockstep this is what counts the stamped-0 handshake stream)."""
        if self._last_proof_wall is None:
            return False
        return self._now() < self._last_proof_wall + self.autopilot.loss_timeout_s

    # ---------------------------------------------------------------- main loop

    def run(self) -> str:
        """Serve until request_stop(); returns the stop reason."""
        assert self._links, "open() first"
        socks = [link.sock for link in self._links]
        assert self._wake_r is not None
        readers = [*socks, self._wake_r]
        by_sock = {link.sock: link for link in self._links}
        self._log_start()
        while self.stop_reason is None:
            now = self._now()
            if not self.config.lockstep:
                self.autopilot.advance_to(now)
            self._send_due_streams(now)
            self._flush_statustexts()
            self._flush_outbox()
            # wake on a grid of the fastest stream's period so that streams falling due within one tick go
            # out together (one wakeup, one datagram per peer): wakeups dominate the CPU use of a process
            # that mostly sleeps
            tick = self._tick_s()
            wake = min(math.ceil(self._next_due(now) / tick - 1e-9) * tick, now + HOUSEKEEPING_PERIOD_S)
            timeout = max(0.0, wake - self._now())
            try:
                readable, _, _ = select.select(readers, [], [], timeout)
            except InterruptedError:  # pragma: no cover - PEP 475 retries, kept for clarity
                continue
            for sock in readable:
                if sock is self._wake_r:
                    with contextlib.suppress(OSError):
                        self._wake_r.recv(4096)
                    continue
                self._drain_socket(by_sock[sock])
        self._flush_outbox()
        logger.info("stopping: %s", self.stop_reason)
        return self.stop_reason

    def _log_start(self) -> None:
        cfg = self.config
        for link in self._links:
            logger.info(
                "link %s: local %s:%d, sends to %s:%d",
                link.config.name,
                *link.config.bind_addr,
                *link.config.remote_addr,
            )
        logger.info(
            "vehicle instance %d sysid %d ready (%s, signing %s, noise std %.3g)",
            cfg.instance,
            cfg.sysid,
            "lockstep" if cfg.lockstep else "realtime clock",
            "on" if cfg.signing_key is not None else "off",
            cfg.noise_std,
        )

    def _tick_s(self) -> float:
        """Scheduling grid: the shortest active stream interval, kept within [2 ms, 20 ms]."""
        shortest = min(
            (st.interval_s for link in self._links for st in link.streams.values() if st.interval_s > 0.0),
            default=MAX_TICK_S,
        )
        return min(MAX_TICK_S, max(MIN_TICK_S, shortest))

    def _next_due(self, now: float) -> float:
        nxt = now + 1.0
        for link in self._links:
            for stream in link.streams.values():
                if stream.interval_s > 0.0 and stream.next_due < nxt:
                    nxt = stream.next_due
        return nxt

    def _drain_socket(self, link: _Link) -> None:
        for _ in range(256):  # bounded so one flooding peer cannot starve telemetry
            try:
                data, addr = link.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. an ICMP error surfaced on the socket
                self.counters["rx_socket_error"] += 1
                logger.debug("recv error on %s: %s", link.config.name, exc)
                return
            self.counters["rx_datagrams"] += 1
            self.handle_datagram(link, data, (addr[0], addr[1]))
            self._flush_outbox()  # answers leave at once (lockstep clients wait for them)

    # ---------------------------------------------------------------- receive path

    def handle_datagram(self, link: _Link, data: bytes, addr: tuple[str, int]) -> None:
        """Parse, authenticate and dispatch every frame of a datagram; nothing in it can raise out of here."""
        for kind, chunk in split_frames(data):
            if kind != "frame":
                self.counters[kind] += 1
                continue
            try:
                self._handle_frame(link, chunk, addr)
            except Exception:  # a bug in one handler must not take the vehicle down; count and log it
                self.counters["handler_error"] += 1
                logger.exception("error handling a frame from %s:%d", *addr)

    def _handle_frame(self, link: _Link, frame: bytes, addr: tuple[str, int]) -> None:
        if frame[0] == mavlink2.PROTOCOL_MARKER_V2 and frame[2] & ~mavlink2.MAVLINK_IFLAG_SIGNED:
            self.counters["bad_incompat_flags"] += 1
            return
        try:
            msg = self._parser.decode(bytearray(frame))
        except mavlink2.MAVError as exc:
            text = str(exc.message if hasattr(exc, "message") else exc)
            self.counters["bad_crc" if "CRC" in text else "decode_error"] += 1
            return
        except Exception:  # e.g. a string field that is not valid UTF-8 inside a frame with a valid CRC
            self.counters["decode_error"] += 1
            return
        if isinstance(msg, mavlink2.MAVLink_unknown):
            self.counters["unknown_message_id"] += 1
            return
        signed = frame[0] == mavlink2.PROTOCOL_MARKER_V2 and bool(frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED)
        if link.checker is not None:
            msg_id = msg.get_msgId()
            if signed:
                rejection = link.checker.check(frame, msg.get_srcSystem(), msg.get_srcComponent())
                if rejection is not None and msg_id not in UNSIGNED_ALLOWED_MSG_IDS:
                    self.counters[rejection] += 1
                    return
            elif msg_id not in UNSIGNED_ALLOWED_MSG_IDS:
                self.counters["unsigned_rejected"] += 1
                return
        self.counters["rx_messages"] += 1
        self._note_peer(link, addr)
        self._dispatch(link, msg, addr)

    def _note_peer(self, link: _Link, addr: tuple[str, int]) -> None:
        now = self._now()
        if addr in link.peers or len(link.peers) < MAX_PEERS_PER_LINK:
            link.peers[addr] = now
        stale = [a for a, seen in link.peers.items() if now - seen > PEER_EXPIRY_S]
        for a in stale:
            del link.peers[a]

    def _addressed_to_us(self, msg: Any) -> bool:
        target_system = getattr(msg, "target_system", 0)
        if target_system not in (0, self.config.sysid):
            return False
        return getattr(msg, "target_component", 0) in (0, COMPONENT_ID)

    def _dispatch(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        mtype = msg.get_type()
        if mtype in _TARGETED_MSG_TYPES and not self._addressed_to_us(msg):
            self.counters["wrong_target"] += 1
            return
        handler = {
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
        }.get(mtype)
        if handler is not None:
            handler(link, msg, addr)
        elif mtype == "HEARTBEAT":
            self.counters["rx_heartbeat"] += 1
        else:
            self.counters["unhandled_message"] += 1

    # ---------------------------------------------------------------- setpoints and lockstep

    def _on_set_attitude_target(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        mask = int(msg.type_mask)
        use_attitude = not mask & MAV.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
        use_rates = not mask & MAV.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE and not (
            mask & MAV.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
        )
        has_thrust = not mask & MAV.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
        setpoint = self._make_setpoint(msg, mask, use_attitude, use_rates, has_thrust)
        if setpoint == "invalid":
            self.counters["setpoint_invalid"] += 1
            return
        if self.config.lockstep:
            stamp = int(msg.time_boot_ms)
            if stamp < self._sim_ms:
                self.counters["setpoint_stale"] += 1
                return
            if stamp - self._sim_ms > MAX_LOCKSTEP_JUMP_MS:
                # a protocol error: integrating it could keep the vehicle busy for minutes
                self.counters["setpoint_jump_too_large"] += 1
                return
            if stamp > self._sim_ms:
                # integrate under the setpoint latched so far, then latch the new one at T
                self.autopilot.advance_to(stamp / 1000.0)
                self._sim_ms = stamp
                self.counters["lockstep_steps"] += 1
        self.counters["setpoints"] += 1
        if isinstance(setpoint, OffboardSetpoint):
            if not self.config.lockstep:
                self.autopilot.advance_to(self._now())  # the old setpoint held until this instant
            self._last_proof_wall = self._now()
            self.autopilot.latch_offboard_setpoint(setpoint)
            if not (self.autopilot.armed and self.autopilot.nav == NavState.OFFBOARD):
                self.counters["setpoint_not_applied"] += 1
        elif not has_thrust:
            self.counters["setpoint_no_thrust"] += 1  # current PX4: no proof of life without a thrust source
        else:
            self.counters["setpoint_no_attitude_or_rates"] += 1
        if self.config.lockstep:
            self._send_lockstep_reply(link, addr)

    def _make_setpoint(
        self, msg: Any, mask: int, use_attitude: bool, use_rates: bool, has_thrust: bool
    ) -> OffboardSetpoint | str | None:
        """Validate a SET_ATTITUDE_TARGET: an OffboardSetpoint, None (no proof of life), or 'invalid'."""
        thrust = float(msg.thrust)
        if has_thrust and not math.isfinite(thrust):
            return "invalid"
        if not (has_thrust and (use_attitude or use_rates)):
            return None
        if use_attitude:
            q = np.array(msg.q, dtype=float)
            if not np.all(np.isfinite(q)) or float(q @ q) < 1e-6:
                return "invalid"
            return OffboardSetpoint(quat_normalize(q), min(1.0, max(0.0, thrust)), None, mask)
        rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate], dtype=float)
        if mask & MAV.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE:
            rates[2] = 0.0
        if not np.all(np.isfinite(rates)):
            return "invalid"
        # body rates start from the attitude currently flown
        start = self.autopilot.state.attitude_q
        return OffboardSetpoint(start, min(1.0, max(0.0, thrust)), rates, mask)

    def _send_lockstep_reply(self, link: _Link, addr: tuple[str, int]) -> None:
        for msg_id in (
            MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
            MAV.MAVLINK_MSG_ID_ATTITUDE,
        ):
            msg = self._build(msg_id)
            if msg is not None:
                self._send(link, msg, [addr])

    # ---------------------------------------------------------------- commands

    def _on_command_long(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._handle_command(link, msg, addr, int(msg.command), params)

    def _on_command_int(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        # x, y are degE7 for global frames; only param1-4 and z (param7) matter to the commands emulated
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._handle_command(link, msg, addr, int(msg.command), params)

    def _on_set_mode(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        # PX4 turns the deprecated SET_MODE into MAV_CMD_DO_SET_MODE and acknowledges that command
        custom = int(msg.custom_mode)
        params = (
            float(msg.base_mode),
            float((custom >> 16) & 0xFF),
            float((custom >> 24) & 0xFF),
            0.0,
            0.0,
            0.0,
            0.0,
        )
        self._handle_command(link, msg, addr, MAV.MAV_CMD_DO_SET_MODE, params)

    def _handle_command(
        self, link: _Link, msg: Any, addr: tuple[str, int], command: int, p: Sequence[float]
    ) -> None:
        ap = self.autopilot
        if not self.config.lockstep:
            ap.advance_to(self._now())
        signal_ok = self._signal_ok()
        result = UNSUPPORTED
        if command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            action = _as_int(p[0])
            forced = _as_int(p[1]) == 21196
            if action == 1:
                result = ap.arm(signal_ok)
            elif action == 0:
                result = ap.disarm(forced)
            else:
                ap.say(SEVERITY_CRITICAL, f"Unsupported ARM_DISARM param: {p[0]:.3f}")
        elif command == MAV.MAV_CMD_DO_SET_MODE:
            # PX4 casts the params to uint8; a non-finite one reads as 0 here
            base, main, sub = ((_as_int(x) or 0) & 0xFF for x in p[:3])
            result = ap.set_mode(base, main, sub, signal_ok, msg.get_srcComponent() == 190)
        elif command == MAV.MAV_CMD_NAV_TAKEOFF:
            result = ap.takeoff(float(p[6]), signal_ok)
        elif command == MAV.MAV_CMD_NAV_LAND:
            result = ap.command_mode(NavState.AUTO_LAND, signal_ok)
        elif command == MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = ap.command_mode(NavState.AUTO_RTL, signal_ok)
        elif command == MAV.MAV_CMD_DO_FLIGHTTERMINATION:
            result = ap.flight_termination(p[0] > 0.5)
        elif command == MAV.MAV_CMD_RUN_PREARM_CHECKS:
            result = ACCEPTED
        elif command == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_message_interval(link, _as_int(p[0]), float(p[1]))
        elif command == MAV.MAV_CMD_GET_MESSAGE_INTERVAL:
            result = self._send_message_interval(link, addr, _as_int(p[0]))
        elif command == MAV.MAV_CMD_REQUEST_MESSAGE:
            msg_id = _as_int(p[0])
            if msg_id == MAV.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
                result = self._send_message_interval(link, addr, _as_int(p[1]))
            else:
                result = self._send_requested(link, addr, msg_id)
        elif command == MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = self._send_requested(link, addr, MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        elif command == MAV.MAV_CMD_GET_HOME_POSITION:
            result = self._send_requested(link, addr, MAV.MAVLINK_MSG_ID_HOME_POSITION)
        self.counters[f"command_result_{result}"] += 1
        if result == UNSUPPORTED:
            self.counters["command_unsupported"] += 1
            logger.debug("unsupported command %d from %s:%d", command, *addr)
        ack = link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self._send(link, ack, [addr])
        self._flush_statustexts()

    def _set_message_interval(self, link: _Link, msg_id: int | None, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL on the link it arrived on (PX4: per MAVLink instance)."""
        if (
            msg_id == MAV.MAVLINK_MSG_ID_HEARTBEAT
            or msg_id not in STREAM_DEFAULT_HZ
            or not math.isfinite(interval_us)
        ):
            return FAILED  # PX4 refuses to change the heartbeat and unknown streams
        stream = link.streams[msg_id]
        if interval_us < -0.00001:
            stream.interval_s = 0.0  # -1: stop the stream
        elif interval_us > 0.00001:
            # at most 1 kHz (the loop's tick floor is 2 ms anyway), at least once in ~11 days
            stream.interval_s = min(1e6, max(1e-3, interval_us / 1e6))
        else:
            stream.interval_s = self._default_interval(msg_id, link.config.name == "api")
        stream.next_due = self._now()
        return ACCEPTED

    def _send_message_interval(self, link: _Link, addr: tuple[str, int], msg_id: int | None) -> int:
        if msg_id is None or not 0 <= msg_id <= 0xFFFF:
            return FAILED
        stream = link.streams.get(msg_id)
        interval_us = (
            -1 if stream is None or stream.interval_s <= 0.0 else min(2**31 - 1, int(stream.interval_s * 1e6))
        )
        self._send(link, link.mav.message_interval_encode(msg_id, interval_us), [addr])
        return ACCEPTED

    def _send_requested(self, link: _Link, addr: tuple[str, int], msg_id: int | None) -> int:
        """MAV_CMD_REQUEST_MESSAGE: the message first, then ACCEPTED; DENIED for a message we cannot make."""
        if not self.config.lockstep:
            self.autopilot.advance_to(self._now())
        msg = self._build(msg_id) if msg_id is not None else None
        if msg is None:
            return DENIED
        self._send(link, msg, [addr])
        return ACCEPTED

    # ---------------------------------------------------------------- parameters

    def _send_param(self, link: _Link, addr: tuple[str, int], name: str) -> None:
        store = self.autopilot.params
        value, ptype = store.wire_value(name)
        msg = link.mav.param_value_encode(name.encode(), value, ptype, len(store), store.index(name))
        self._send(link, msg, [addr])

    def _on_param_request_list(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        for name in self.autopilot.params.names:
            self._send_param(link, addr, name)

    def _param_name(self, raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", errors="replace")
        return str(raw).rstrip("\x00")

    def _on_param_request_read(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        store = self.autopilot.params
        index = int(msg.param_index)
        if index >= 0:
            if index >= len(store):
                self.counters["param_unknown"] += 1
                return
            name = store.names[index]
        else:
            name = self._param_name(msg.param_id)
            if name not in store:
                self.counters["param_unknown"] += 1
                self._statustext(SEVERITY_INFO, f"[pm] unknown param: {name}")
                return
        self._send_param(link, addr, name)

    def _on_param_set(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        store = self.autopilot.params
        name = self._param_name(msg.param_id)
        if name not in store:
            self.counters["param_unknown"] += 1
            self._statustext(SEVERITY_INFO, f"[pm] unknown param: {name}")
            return
        expected = MAV.MAV_PARAM_TYPE_INT32 if store.is_int(name) else MAV.MAV_PARAM_TYPE_REAL32
        if int(msg.param_type) != expected:
            self.counters["param_type_mismatch"] += 1
            self._statustext(SEVERITY_INFO, f"[pm] param types mismatch param: {name}")
            return
        value = float(_int_from_float_bits(msg.param_value)) if store.is_int(name) else float(msg.param_value)
        if not math.isfinite(value) or (name == "MPC_THR_HOVER" and not 0.01 <= value <= 1.0):
            # the physics needs 0 < hover <= 1; answer with the unchanged value so the client sees the refusal
            self.counters["param_rejected"] += 1
            self._statustext(SEVERITY_WARNING, f"[pm] value rejected for {name}")
        else:
            if not self.config.lockstep:
                self.autopilot.advance_to(self._now())  # the old value applied until now
            store.set(name, value)
            self.autopilot.on_param_changed(name)
            logger.info("param %s set to %g", name, store.get(name))
        self._send_param(link, addr, name)

    # ---------------------------------------------------------------- mission (empty), timesync, ping

    def _on_mission_request_list(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        mission_type = int(getattr(msg, "mission_type", 0))
        reply = link.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0, mission_type)
        self._send(link, reply, [addr])

    def _on_mission_count(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        mission_type = int(getattr(msg, "mission_type", 0))
        result = MAV.MAV_MISSION_ACCEPTED if int(msg.count) == 0 else MAV.MAV_MISSION_UNSUPPORTED
        reply = link.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type)
        self._send(link, reply, [addr])

    def _on_mission_clear_all(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        mission_type = int(getattr(msg, "mission_type", 0))
        reply = link.mav.mission_ack_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), MAV.MAV_MISSION_ACCEPTED, mission_type
        )
        self._send(link, reply, [addr])

    def _on_timesync(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        if int(msg.tc1) == 0:  # a request: answer with our time in ns, echoing theirs
            now_ns = int(self._now() * 1e9)
            self._send(link, link.mav.timesync_encode(now_ns, int(msg.ts1)), [addr])

    def _on_ping(self, link: _Link, msg: Any, addr: tuple[str, int]) -> None:
        if int(msg.target_system) == 0 and int(msg.target_component) == 0:
            reply = link.mav.ping_encode(
                int(msg.time_usec), int(msg.seq), msg.get_srcSystem(), msg.get_srcComponent()
            )
            self._send(link, reply, [addr])

    # ---------------------------------------------------------------- send path

    def _send(self, link: _Link, msg: Any, destinations: Sequence[tuple[str, int]]) -> None:
        """Pack once (one sequence number, one signature) and queue the frame for each destination."""
        try:
            buf = msg.pack(link.mav)
        except Exception:  # a value out of a field's range: a bug, but never fatal
            self.counters["tx_pack_error"] += 1
            logger.exception("cannot pack %s", msg.get_type())
            return
        link.mav.seq = (link.mav.seq + 1) % 256
        for dest in destinations:
            self._outbox.setdefault((link, dest), []).append(buf)
            self.counters["tx_messages"] += 1

    def _flush_outbox(self) -> None:
        """Send the queued frames, several per UDP datagram (up to MAX_DATAGRAM_BYTES), as PX4 does on UDP."""
        if not self._outbox:
            return
        outbox, self._outbox = self._outbox, {}
        for (link, dest), frames in outbox.items():
            chunk: list[bytes] = []
            size = 0
            for frame in [*frames, b""]:
                if chunk and (not frame or size + len(frame) > MAX_DATAGRAM_BYTES):
                    try:
                        link.sock.sendto(b"".join(chunk), dest)
                        self.counters["tx_datagrams"] += 1
                    except OSError as exc:
                        self.counters["tx_error"] += 1
                        logger.debug("send to %s:%d failed: %s", *dest, exc)
                    chunk, size = [], 0
                if frame:
                    chunk.append(frame)
                    size += len(frame)

    def _statustext(self, severity: int, text: str) -> None:
        for link in self._links:
            self._send(link, link.mav.statustext_encode(severity, text[:50].encode()), link.destinations())

    def _flush_statustexts(self) -> None:
        for severity, text in self.autopilot.drain_messages():
            self._statustext(severity, text)

    def _send_due_streams(self, now: float) -> None:
        horizon = now + 1e-4  # due within rounding of the tick grid
        for link in self._links:
            dests: list[tuple[str, int]] | None = None
            for msg_id, stream in link.streams.items():
                if stream.interval_s <= 0.0 or stream.next_due > horizon:
                    continue
                # keep the phase but never try to catch up a backlog of missed slots
                stream.next_due = max(stream.next_due + stream.interval_s, now)
                msg = self._build(msg_id, link)
                if msg is None:
                    continue
                if dests is None:
                    dests = link.destinations()
                self._send(link, msg, dests)

    # ---------------------------------------------------------------- telemetry content

    def _measured(self) -> tuple[np.ndarray, np.ndarray]:
        """Reported position and velocity: truth plus seeded noise depending only on (seed, time_boot_ms)."""
        state = self.autopilot.state
        std = self.config.noise_std
        if std <= 0.0:
            return state.position_ned_m, state.velocity_ned_mps
        t_ms = self.time_boot_ms()
        cache = self._noise_cache
        if cache is None or cache[0] != t_ms:
            rng = np.random.default_rng([self.config.seed, t_ms])
            cache = (t_ms, rng.normal(0.0, std, 3), rng.normal(0.0, std, 3))
            self._noise_cache = cache
        return state.position_ned_m + cache[1], state.velocity_ned_mps + cache[2]

    def _snapshot(self) -> _Snapshot:
        """Derived telemetry values of the current state, computed once (many messages share them)."""
        ap = self.autopilot
        t_ms = self.time_boot_ms() & 0xFFFFFFFF
        snap = self._snap
        if (
            snap is not None
            and snap.t_ms == t_ms
            and snap.state is ap.state
            and snap.applied is ap.applied
            and snap.home is ap.home_ned
        ):
            return snap
        p, v = self._measured()
        q = ap.state.attitude_q
        roll, pitch, yaw = quat_to_euler(q)
        lat, lon, alt = self.config.origin.to_global(p)
        snap = _Snapshot(
            t_ms=t_ms,
            state=ap.state,
            applied=ap.applied,
            home=ap.home_ned,
            p=(float(p[0]), float(p[1]), float(p[2])),
            v=(float(v[0]), float(v[1]), float(v[2])),
            q=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            euler=(roll, pitch, yaw),
            rates=tuple(float(x) for x in ap.body_rates()),
            lat=lat,
            lon=lon,
            alt=alt,
            home_alt=self.config.origin.alt_m - float(ap.home_ned[2]),
        )
        self._snap = snap
        return snap

    def _build(self, msg_id: int, link: _Link | None = None) -> Any:
        """The current content of a telemetry message, or None if this vehicle cannot produce it."""
        mav = (link or self._links[0]).mav
        ap = self.autopilot
        if msg_id == MAV.MAVLINK_MSG_ID_HEARTBEAT:
            return mav.heartbeat_encode(
                MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, ap.base_mode, ap.custom_mode, ap.system_status
            )
        sn = self._snapshot()
        t_ms, p, v, q, w = sn.t_ms, sn.p, sn.v, sn.q, sn.rates
        lat, lon, alt = sn.lat, sn.lon, sn.alt
        if msg_id == MAV.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch, yaw = sn.euler
            return mav.attitude_encode(t_ms, roll, pitch, yaw, w[0], w[1], w[2])
        if msg_id == MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return mav.attitude_quaternion_encode(t_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2])
        if msg_id == MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(t_ms, p[0], p[1], p[2], v[0], v[1], v[2])
        if msg_id == MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            return mav.global_position_int_encode(
                t_ms,
                _clamp_i32(lat * 1e7),
                _clamp_i32(lon * 1e7),
                _clamp_i32(alt * 1000.0),
                _clamp_i32((alt - sn.home_alt) * 1000.0),
                _clamp_i16(v[0] * 100.0),
                _clamp_i16(v[1] * 100.0),
                _clamp_i16(v[2] * 100.0),
                round(math.degrees(sn.euler[2]) * 100.0) % 36000,
            )
        if msg_id == MAV.MAVLINK_MSG_ID_GPS_RAW_INT:
            ground_speed = math.hypot(v[0], v[1])
            cog = round(math.degrees(math.atan2(v[1], v[0])) * 100.0) % 36000 if ground_speed > 0.1 else 65535
            return mav.gps_raw_int_encode(
                int(ap.t * 1e6),
                MAV.GPS_FIX_TYPE_3D_FIX,
                _clamp_i32(lat * 1e7),
                _clamp_i32(lon * 1e7),
                _clamp_i32(alt * 1000.0),
                70,
                100,
                min(65534, round(ground_speed * 100.0)),
                cog,
                12,
                _clamp_i32(alt * 1000.0),
                500,
                800,
                200,
                0,
            )
        if msg_id == MAV.MAVLINK_MSG_ID_SYS_STATUS:
            health = SYS_STATUS_SENSORS
            armable = ap.arming_denied_reason(ap.nav, self._signal_ok()) is None
            if not armable or ap.nav == NavState.TERMINATION:
                health &= ~MAV.MAV_SYS_STATUS_PREARM_CHECK  # bit 28 healthy only while armable, as on PX4
            return mav.sys_status_encode(
                SYS_STATUS_SENSORS, SYS_STATUS_SENSORS, health, 100, 16200, 100, 100, 0, 0, 0, 0, 0, 0
            )
        if msg_id == MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mav.extended_sys_state_encode(MAV.MAV_VTOL_STATE_MC, ap.landed_state)
        if msg_id == MAV.MAVLINK_MSG_ID_HOME_POSITION:
            home = ap.home_ned
            home_lat, home_lon, home_alt = self.config.origin.to_global(home)
            return mav.home_position_encode(
                _clamp_i32(home_lat * 1e7),
                _clamp_i32(home_lon * 1e7),
                _clamp_i32(home_alt * 1000.0),
                home[0],
                home[1],
                home[2],
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int(ap.t * 1e6),
            )
        if msg_id == MAV.MAVLINK_MSG_ID_ALTITUDE:
            ground = ap.physics.ground_down_m
            clearance = -1.0 if ground is None else ground - p[2]
            return mav.altitude_encode(
                int(ap.t * 1e6), alt, alt, -p[2], alt - sn.home_alt, math.nan, clearance
            )
        if msg_id == MAV.MAVLINK_MSG_ID_VFR_HUD:
            return mav.vfr_hud_encode(
                0.0,
                math.hypot(v[0], v[1]),
                round(math.degrees(sn.euler[2])) % 360,
                round(100.0 * ap.applied.thrust) if ap.armed else 0,
                alt,
                -v[2],
            )
        if msg_id == MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            applied = ap.applied
            rates = applied.body_rates_radps if applied.body_rates_radps is not None else np.zeros(3)
            sp = ap.offboard_setpoint
            mask = sp.type_mask if (ap.nav == NavState.OFFBOARD and sp is not None) else 7
            return mav.attitude_target_encode(
                t_ms,
                mask,
                [float(x) for x in applied.attitude_q],
                rates[0],
                rates[1],
                rates[2],
                applied.thrust,
            )
        if msg_id == MAV.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mav.system_time_encode(int(self._wall_clock() * 1e6), t_ms)
        if msg_id == MAV.MAVLINK_MSG_ID_BATTERY_STATUS:
            cells = [4050] * 4 + [65535] * 6
            return mav.battery_status_encode(
                0, MAV.MAV_BATTERY_FUNCTION_ALL, MAV.MAV_BATTERY_TYPE_LIPO, 2500, cells, 100, -1, -1, 100
            )
        if msg_id == MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | MAV.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | MAV.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
                | MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
            )
            uid = (0x53494D00 << 16) | (self.config.sysid << 8) | (self.config.instance & 0xFF)
            return mav.autopilot_version_encode(
                caps,
                FLIGHT_SW_VERSION,
                FLIGHT_SW_VERSION,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0,
                0,
                uid,
            )
        return None

    # ---------------------------------------------------------------- stats

    def stats(self) -> dict[str, Any]:
        """Counters and a summary of the final state (what --stats-file writes)."""
        ap = self.autopilot
        return {
            "counters": dict(sorted(self.counters.items())),
            "stop_reason": self.stop_reason,
            "sim_time_s": ap.t,
            "armed": ap.armed,
            "nav_state": ap.nav.label,
            "position_ned_m": [float(x) for x in ap.state.position_ned_m],
            "velocity_ned_mps": [float(x) for x in ap.state.velocity_ned_mps],
            "mode_changes": [[t, label] for t, label in ap.mode_changes],
        }


def _as_int(value: float) -> int | None:
    """A command parameter as the nearest int, or None when not finite (NaN means "unset" in MAVLink)."""
    return round(value) if math.isfinite(value) else None


def _clamp_i16(value: float) -> int:
    """Nearest int16 (MAVLink velocity fields in cm/s)."""
    return max(-32768, min(32767, round(value)))


def _clamp_i32(value: float) -> int:
    """Nearest int32 (a vehicle falling for ever with --no-ground must not break the packing)."""
    return max(-(2**31), min(2**31 - 1, round(value)))


# ==========================================================================================================
# Command line
# ==========================================================================================================


def _triple(text: str) -> tuple[float, float, float]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}") from exc
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"values must be finite, got {text!r}")
    return values  # type: ignore[return-value]


def _port(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm vehicle`` command line."""
    p = argparse.ArgumentParser(
        prog="swarm vehicle",
        description=(
            "One simulated PX4-like multicopter on MAVLink 2 / UDP, like one PX4 SITL instance. "
            "The vehicle sends "
            "first (heartbeats, telemetry) to the remote ports and answers whoever sends to it. "
            "See docs/vehicle.md."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ids = p.add_argument_group("identity and ports (PX4 SITL multi-instance convention)")
    ids.add_argument("--instance", type=int, default=0, help="instance number I (sets the default ports)")
    ids.add_argument("--sysid", type=int, default=None, help="MAVLink system id (default: I + 1)")
    ids.add_argument("--bind-host", default="127.0.0.1", help="local address of both links")
    ids.add_argument("--remote-host", default="127.0.0.1", help="address the links send to first")
    ids.add_argument(
        "--api-remote-port", type=_port, default=None, help="API/offboard link remote (default 14540+I)"
    )
    ids.add_argument(
        "--api-local-port", type=_port, default=None, help="API/offboard link local (default 14580+I)"
    )
    ids.add_argument("--gcs-remote-port", type=_port, default=14550, help="GCS link remote port")
    ids.add_argument(
        "--gcs-local-port", type=_port, default=None, help="GCS link local port (default 18570+I)"
    )
    ids.add_argument("--no-gcs", action="store_true", help="do not open the GCS link")

    phy = p.add_argument_group("physics")
    phy.add_argument("--mass-kg", type=float, default=2.618, help="vehicle mass [kg]")
    phy.add_argument("--gravity", type=float, default=9.81, help="gravity [m/s^2]")
    phy.add_argument(
        "--hover-thrust", type=float, default=0.5, help="initial MPC_THR_HOVER; F = m g u / MPC_THR_HOVER"
    )
    phy.add_argument("--init-ned", type=_triple, default=(0.0, 0.0, 0.0), help="initial position N,E,D [m]")
    phy.add_argument(
        "--init-vel-ned", type=_triple, default=(0.0, 0.0, 0.0), help="initial velocity N,E,D [m/s]"
    )
    phy.add_argument(
        "--home",
        type=_triple,
        default=(47.397742, 8.545594, 488.0),
        help="LAT,LON,ALT [deg, deg, m AMSL] of the local NED origin (PX4 SITL's default home)",
    )
    phy.add_argument("--attitude-lag-s", type=float, default=0.0, help="attitude response time constant [s]")
    phy.add_argument("--noise-std", type=float, default=0.0, help="position [m] / velocity [m/s] noise std")
    phy.add_argument("--seed", type=int, default=None, help="noise seed (default: random, logged)")
    phy.add_argument("--ground-down-m", type=float, default=0.0, help="NED down coordinate of the ground [m]")
    phy.add_argument("--no-ground", action="store_true", help="no ground (free fall is unbounded)")

    beh = p.add_argument_group("behaviour")
    beh.add_argument(
        "--failsafe",
        choices=("hold", "land"),
        default="hold",
        help="offboard-loss action (sets COM_OBL_RC_ACT: hold=5, land=4)",
    )
    beh.add_argument(
        "--signing-key", type=Path, default=None, help="MAVLink 2 signing key file (32 bytes or 64 hex)"
    )
    beh.add_argument(
        "--lockstep", action="store_true", help="advance physics only by stamped SET_ATTITUDE_TARGETs"
    )
    beh.add_argument(
        "--telemetry-rate-scale",
        type=float,
        default=1.0,
        help="multiply the default telemetry rates (not HEARTBEAT)",
    )
    beh.add_argument(
        "--stats-file", type=Path, default=None, help="write counters and final state as JSON at exit"
    )
    beh.add_argument(
        "--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level"
    )
    return p


def build_node(args: argparse.Namespace) -> VehicleNode:
    """Build the autopilot and node from parsed arguments (raises ValueError on inconsistent values)."""
    instance = args.instance
    if not 0 <= instance <= 254:
        raise ValueError(f"--instance must be in 0..254, got {instance}")
    sysid = instance + 1 if args.sysid is None else args.sysid
    if not 1 <= sysid <= 255:
        raise ValueError(f"--sysid must be in 1..255, got {sysid}")
    if not (math.isfinite(args.telemetry_rate_scale) and args.telemetry_rate_scale > 0.0):
        raise ValueError("--telemetry-rate-scale must be > 0")
    if not (math.isfinite(args.noise_std) and args.noise_std >= 0.0):
        raise ValueError("--noise-std must be >= 0")
    physics = PhysicsParams(
        mass_kg=args.mass_kg,
        gravity_mps2=args.gravity,
        hover_thrust=args.hover_thrust,
        attitude_lag_s=args.attitude_lag_s,
        ground_down_m=None if args.no_ground else args.ground_down_m,
    )
    params = ParamStore(
        {
            "MPC_THR_HOVER": args.hover_thrust,
            "COM_OBL_RC_ACT": 5 if args.failsafe == "hold" else 4,
            "MAV_SYS_ID": sysid,
        }
    )
    state = VehicleState.initial(args.init_ned, args.init_vel_ned, 0.0, physics)
    autopilot = Autopilot(physics, params, state)
    signing_key = load_signing_key(args.signing_key) if args.signing_key is not None else None
    seed = args.seed if args.seed is not None else int.from_bytes(os.urandom(4), "little")
    if args.noise_std > 0.0:
        logger.info("measurement noise seed %d", seed)
    host, remote = args.bind_host, args.remote_host
    links = [
        LinkConfig(
            "api",
            (host, 14580 + instance if args.api_local_port is None else args.api_local_port),
            (remote, 14540 + instance if args.api_remote_port is None else args.api_remote_port),
            0,
        )
    ]
    if not args.no_gcs:
        links.append(
            LinkConfig(
                "gcs",
                (host, 18570 + instance if args.gcs_local_port is None else args.gcs_local_port),
                (remote, args.gcs_remote_port),
                1,
            )
        )
    lat, lon, alt = args.home
    config = NodeConfig(
        sysid=sysid,
        links=tuple(links),
        origin=GeoOrigin(lat, lon, alt),
        lockstep=args.lockstep,
        signing_key=signing_key,
        noise_std=args.noise_std,
        seed=seed,
        telemetry_rate_scale=args.telemetry_rate_scale,
        stats_file=args.stats_file,
        instance=instance,
    )
    return VehicleNode(config, autopilot)


def write_stats(node: VehicleNode, path: Path) -> None:
    """Write node.stats() as JSON, atomically (a reader never sees half a file)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(node.stats(), indent=2, sort_keys=True))
    os.replace(tmp, path)


def run(node: VehicleNode) -> str:
    """Open the node, serve until SIGINT/SIGTERM, close it; returns why it stopped."""
    with node:
        signal_names = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}

        def on_signal(signum: int, _frame: object) -> None:
            node.request_stop(f"received {signal_names.get(signum, signum)}")

        previous = {sig: signal.signal(sig, on_signal) for sig in signal_names}
        previous_fd = signal.set_wakeup_fd(node.wakeup_fd())
        try:
            return node.run()
        finally:
            signal.set_wakeup_fd(previous_fd)
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``swarm vehicle`` / ``python -m sim.vehicle``; returns the process exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format=f"%(asctime)s vehicle[{args.instance}] %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        node = build_node(args)
    except (ValueError, OSError) as exc:
        logger.error("cannot start: %s", exc)
        return 2
    try:
        reason = run(node)
    except OSError as exc:
        logger.error("cannot open the links: %s", exc)
        return 1
    counters = dict(sorted(node.counters.items()))
    logger.info("counters: %s", json.dumps(counters))
    if args.stats_file is not None:
        write_stats(node, args.stats_file)
    logger.info("stopped cleanly (%s)", reason)
    return 0


if __name__ == "__main__":
    sys.exit(main())
