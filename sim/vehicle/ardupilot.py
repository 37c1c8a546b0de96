"""ArduCopter's face on MAVLink, for the ``ardupilot`` profile: flight mode numbers, HEARTBEAT fields, DO_SET_MODE,
its parameters (C-cast integers), its stream groups. Pure tables and functions; the behaviour behind the modes
is the ``Autopilot``'s (each ArduCopter mode flies as the PX4 navigation state nearest to it).

Sources: ArduPilot ``ArduCopter/mode.h`` (``Mode::Number``), ``ArduCopter/GCS_Mavlink.cpp`` (``base_mode``,
``vehicle_system_status``), ``libraries/GCS_MAVLink/GCS_Common.cpp`` (``_set_mode_common``: MAV_RESULT_FAILED
for a mode it cannot enter, ``handle_request_data_stream``), ``ArduCopter/Parameters.cpp`` and
``ArduCopter/mode_guided.cpp`` (GUID_OPTIONS, GUID_TIMEOUT), and the recordings ``arducopter-ex2_one``,
``arducopter-field1-liftoff-breach`` (PARAM_VALUE types and indices, heartbeats).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.modes import NavState
from sim.vehicle.params import PARAM_ENCODE_C_CAST, ParamDialect, ParamSpec

MAV = mavlink2  # enum and message constants of the common dialect

INT8, INT16, INT32, REAL32 = (
    MAV.MAV_PARAM_TYPE_INT8, MAV.MAV_PARAM_TYPE_INT16, MAV.MAV_PARAM_TYPE_INT32, MAV.MAV_PARAM_TYPE_REAL32
)

GUID_OPTIONS_THRUST_AS_THRUST = 8
"""GUID_OPTIONS bit 3 (value 8): SET_ATTITUDE_TARGET's thrust is thrust, else a climb rate (0.5 = hold)."""
PILOT_SPEED_UP_MPS = 2.5
"""PILOT_SPEED_UP default (250 cm/s): the climb rate of thrust 1 when thrust is a climb-rate command."""
CLIMB_RATE_GAIN_PER_S = 2.0
"""Gain of the vertical-speed loop that flies a climb-rate command [1/s] (PSC_VELZ_P's order of magnitude)."""
FLIGHT_SW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | 0  # 4.7.0, FIRMWARE_VERSION_TYPE_DEV (0)


@dataclass(frozen=True)
class CopterMode:
    """One ArduCopter flight mode."""

    number: int
    """``Mode::Number``: the HEARTBEAT's custom_mode and DO_SET_MODE's param2."""
    name: str
    """ArduPilot's name."""
    flies_as: NavState
    """The internal navigation state that flies it."""
    guided_flag: bool
    """HEARTBEAT base_mode has MAV_MODE_FLAG_GUIDED_ENABLED in it (GCS_MAVLINK_Copter::base_mode)."""


COPTER_MODES: dict[int, CopterMode] = {
    m.number: m
    for m in (
        CopterMode(0, "STABILIZE", NavState.STAB, False),
        CopterMode(1, "ACRO", NavState.ACRO, False),
        CopterMode(2, "ALT_HOLD", NavState.ALTCTL, False),
        CopterMode(3, "AUTO", NavState.AUTO_MISSION, True),
        CopterMode(4, "GUIDED", NavState.AUTO_LOITER, True),  # no target yet: holds where it is
        CopterMode(5, "LOITER", NavState.AUTO_LOITER, True),
        CopterMode(6, "RTL", NavState.AUTO_RTL, True),
        CopterMode(9, "LAND", NavState.AUTO_LAND, False),
        CopterMode(16, "POSHOLD", NavState.POSCTL, True),
        CopterMode(17, "BRAKE", NavState.AUTO_LOITER, True),
        CopterMode(20, "GUIDED_NOGPS", NavState.OFFBOARD, False),
    )
}
"""The modes the simulated ArduCopter knows; another number is answered MAV_RESULT_FAILED, as ArduPilot does."""

BOOT_MODE = 0
"""STABILIZE: ArduCopter's mode at boot (INITIAL_MODE)."""
GUIDED_NOGPS = 20
LAND = 9


def base_mode(mode_number: int, armed: bool) -> int:
    """HEARTBEAT base_mode: STABILIZE_ENABLED and MANUAL_INPUT_ENABLED always, GUIDED_ENABLED in the position
    modes, SAFETY_ARMED when armed, CUSTOM_MODE_ENABLED (81 disarmed and 209 armed in GUIDED_NOGPS, recorded)."""
    flags = MAV.MAV_MODE_FLAG_STABILIZE_ENABLED | MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    flags |= MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    mode = COPTER_MODES.get(mode_number)
    if mode is not None and mode.guided_flag:
        flags |= MAV.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        flags |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
    return flags


def system_status(armed: bool, on_ground: bool) -> int:
    """ArduCopter's vehicle_system_status: STANDBY while disarmed or on the ground (also armed at near-hover
    thrust, as recorded: ACTIVE came ~1 s after the thrust rose, as the vehicle left), ACTIVE in the air."""
    return MAV.MAV_STATE_ACTIVE if armed and not on_ground else MAV.MAV_STATE_STANDBY


def requested_mode(base_mode_flags: int, custom_mode: int) -> CopterMode | None:
    """The mode DO_SET_MODE (param1 base mode with CUSTOM_MODE_ENABLED, param2 the number) or SET_MODE asks for;
    None for an unknown number or without CUSTOM_MODE_ENABLED (ArduPilot then answers FAILED)."""
    if not base_mode_flags & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None
    return COPTER_MODES.get(custom_mode)


def _int(name: str, default: float, low: float, high: float, wire: int, what: str, stands_for: str | None = None
         ) -> ParamSpec:
    return ParamSpec(name, float(default), True, float(low), float(high), "ArduCopter parameter docs", what, wire,
                     stands_for)


def _real(name: str, default: float, low: float, high: float, what: str, stands_for: str | None = None) -> ParamSpec:
    return ParamSpec(name, default, False, low, high, "ArduCopter parameter docs", what, REAL32, stands_for)


ARDUPILOT_PARAM_SPECS: tuple[ParamSpec, ...] = (
    _int("ATC_ANGLE_BOOST", 1, 0, 1, INT8, "1: thrust divided by the actual cos(tilt) (GUIDED_NOGPS thrust path)"),
    _int("DISARM_DELAY", 10, 0, 127, INT8, "auto-disarm delay on the ground [s]; 0 disables",
         stands_for="COM_DISARM_PRFLT"),
    _int("GUID_OPTIONS", 0, 0, 4095, INT32,
         "bitmask; 8: SET_ATTITUDE_TARGET thrust is thrust (else a climb rate, 0.5 = hold altitude)"),
    _real("GUID_TIMEOUT", 3.0, 0.1, 5.0, "setpoint timeout of GUIDED_NOGPS [s]; then it levels and holds",
          stands_for="COM_OF_LOSS_T"),
    _real("LAND_SPEED", 50.0, 30.0, 200.0, "final landing descent speed [cm/s] (read only here)"),
    _int("MOT_HOVER_LEARN", 2, 0, 2, INT8, "hover-thrust learning (the ardupilot profile learns; read only here)"),
    _real("MOT_THST_HOVER", 0.39, 0.125, 0.6875, "hover thrust: the controller's belief; learnt in flight",
          stands_for="MPC_THR_HOVER"),
    _real("PILOT_SPEED_UP", 250.0, 50.0, 500.0, "climb rate of thrust 1 without GUID_OPTIONS 8 [cm/s] (read only)"),
    _int("SYSID_THISMAV", 1, 1, 255, INT16, "system id (read at start; a change needs a restart)",
         stands_for="MAV_SYS_ID"),
)
"""ArduCopter's parameters the simulated one has (their ranges and types as ArduPilot documents them)."""

ARDUPILOT_PARAMS = ParamDialect(ARDUPILOT_PARAM_SPECS, PARAM_ENCODE_C_CAST, read_by_name_index=65535)
"""The ArduCopter parameter dialect: C-cast integers; a read by name answered with param_index 65535."""

POSITION_MESSAGES = frozenset(
    {
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        MAV.MAVLINK_MSG_ID_HOME_POSITION,
    }
)
"""Messages ArduCopter has only once its EKF uses GPS (it has no origin before)."""

DATA_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    MAV.MAV_DATA_STREAM_EXTENDED_STATUS: (
        MAV.MAVLINK_MSG_ID_SYS_STATUS, MAV.MAVLINK_MSG_ID_GPS_RAW_INT, MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET
    ),
    MAV.MAV_DATA_STREAM_POSITION: (MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    MAV.MAV_DATA_STREAM_EXTRA1: (MAV.MAVLINK_MSG_ID_ATTITUDE,),
    MAV.MAV_DATA_STREAM_EXTRA2: (MAV.MAVLINK_MSG_ID_VFR_HUD,),
    MAV.MAV_DATA_STREAM_EXTRA3: (MAV.MAVLINK_MSG_ID_SYSTEM_TIME, MAV.MAVLINK_MSG_ID_BATTERY_STATUS),
}
"""REQUEST_DATA_STREAM groups (GCS_MAVLINK_Copter's STREAM_* lists, the messages of them this vehicle makes)."""


def data_stream_messages(stream_id: int) -> tuple[int, ...]:
    """The messages of a REQUEST_DATA_STREAM group; MAV_DATA_STREAM_ALL: every group; unknown: none."""
    if stream_id == MAV.MAV_DATA_STREAM_ALL:
        return tuple(m for group in DATA_STREAM_GROUPS.values() for m in group)
    return DATA_STREAM_GROUPS.get(stream_id, ())


def climb_rate_thrust(thrust_cmd: float, climb_mps: float, hover_thrust: float, gravity_mps2: float) -> float:
    """The thrust that flies SET_ATTITUDE_TARGET's thrust as a climb-rate command (GUID_OPTIONS without 8):
    climb rate (2 thrust - 1) PILOT_SPEED_UP, held by a proportional vertical-speed loop around the hover
    thrust; before any tilt boost, clipped to [0, 1]."""
    wanted_mps = (2.0 * thrust_cmd - 1.0) * PILOT_SPEED_UP_MPS
    accel_up = CLIMB_RATE_GAIN_PER_S * (wanted_mps - climb_mps)
    return min(1.0, max(0.0, hover_thrust * (1.0 + accel_up / gravity_mps2)))
