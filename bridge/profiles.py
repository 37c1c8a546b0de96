"""What differs between autopilots, as data: one frozen `AutopilotProfile` per autopilot.

The link's state machine reads these fields and never branches on the autopilot's name, so an autopilot quirk
(a parameter to set, a stream to ask for, a mode encoding) is a change here, not in `bridge.link`.

Mode encodings (MAV_CMD_DO_SET_MODE, and the HEARTBEAT's ``custom_mode`` that confirms it):

- PX4 packs ``custom_mode = (sub_mode << 24) | (main_mode << 16)`` (px4_custom_mode.h); DO_SET_MODE takes
  param2 = main mode, param3 = sub mode. OFFBOARD is main mode 6 (any sub mode); AUTO.LOITER (Hold) is 4 / 3.
- ArduCopter's ``custom_mode`` is the flight mode number itself; DO_SET_MODE takes param2 = that number.
  GUIDED_NOGPS (20) takes SET_ATTITUDE_TARGET without a position controller; BRAKE is 17, LAND 9.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from agents.kinds import Autopilot
from bridge._mavlink import mavutil

_MAV = mavutil.mavlink

_INTEGER_PARAM_TYPES = frozenset(
    {
        _MAV.MAV_PARAM_TYPE_INT8,
        _MAV.MAV_PARAM_TYPE_UINT8,
        _MAV.MAV_PARAM_TYPE_INT16,
        _MAV.MAV_PARAM_TYPE_UINT16,
        _MAV.MAV_PARAM_TYPE_INT32,
        _MAV.MAV_PARAM_TYPE_UINT32,
    }
)
_SIGNED_PARAM_TYPES = frozenset({_MAV.MAV_PARAM_TYPE_INT8, _MAV.MAV_PARAM_TYPE_INT16, _MAV.MAV_PARAM_TYPE_INT32})

PARAM_ENCODE_BYTEWISE = "bytewise"
"""Integer parameters travel byte-wise in PARAM_VALUE's float field (PX4's PARAM_ENCODE_BYTEWISE)."""
PARAM_ENCODE_C_CAST = "c_cast"
"""Integer parameters are cast to float (ArduPilot's PARAM_ENCODE_C_CAST)."""


@dataclass(frozen=True)
class FlightMode:
    """One flight mode: how DO_SET_MODE asks for it and how the heartbeat shows it."""

    name: str
    """The name pymavlink gives it (``mavutil.mode_string_v10``), used in logs and errors."""
    main_mode: int
    """DO_SET_MODE param2."""
    sub_mode: int
    """DO_SET_MODE param3 (0 where the autopilot has none)."""
    custom_mode: int
    """The HEARTBEAT's ``custom_mode`` in this mode, after ``custom_mode_mask``."""
    custom_mode_mask: int
    """The bits of ``custom_mode`` that identify the mode."""

    def shown_by(self, custom_mode: int) -> bool:
        """True if a HEARTBEAT with this ``custom_mode`` (and CUSTOM_MODE_ENABLED) is in this mode."""
        return custom_mode & self.custom_mode_mask == self.custom_mode


@dataclass(frozen=True)
class RequiredParamBits:
    """Bits a parameter must have set for the bridge's setpoints to mean what it sends; set at start if missing."""

    name: str
    """Parameter name."""
    bits: int
    """Bit values that must all be set."""
    param_type: int
    """MAV_PARAM_TYPE for PARAM_SET."""
    meaning: str
    """What the bits mean, for the log."""


@dataclass(frozen=True)
class AutopilotProfile:
    """Everything the link does differently for one autopilot."""

    name: Autopilot
    """The ``LinkSettings.autopilot`` value that selects this profile."""
    mav_autopilot: int
    """The MAV_AUTOPILOT the heartbeat must report (mode numbers and thrust semantics differ)."""
    control_mode: FlightMode
    """The mode that takes SET_ATTITUDE_TARGET (attitude + normalized thrust)."""
    hold_modes: tuple[FlightMode, ...]
    """The autopilot's own hold, tried in order when the safety envelope is breached."""
    hover_thrust_param: str
    """The parameter holding the normalized hover thrust."""
    param_encoding: str
    """How integer parameters are encoded in PARAM_VALUE (`PARAM_ENCODE_BYTEWISE` or `PARAM_ENCODE_C_CAST`)."""
    requested_streams: tuple[int, ...] = ()
    """Messages to ask for with SET_MESSAGE_INTERVAL at ``telemetry_rate_hz`` (and again after a return
    without telemetry); empty for an autopilot that streams on its own."""
    required_param_bits: tuple[RequiredParamBits, ...] = ()
    """Parameter bits checked (and set if missing) at start, before anything is streamed."""
    angle_boost_param: str | None = None
    """A parameter that, when non-zero, makes the autopilot divide thrust by cos(tilt); None = no such boost."""

    def decode_param(self, value: float, param_type: int) -> float:
        """A PARAM_VALUE's value as a number, undoing the autopilot's integer encoding."""
        if self.param_encoding == PARAM_ENCODE_BYTEWISE and param_type in _INTEGER_PARAM_TYPES:
            fmt = "<i" if param_type in _SIGNED_PARAM_TYPES else "<I"
            (as_int,) = struct.unpack(fmt, struct.pack("<f", value))
            return float(as_int)
        return float(value)


def _px4_mode(name: str, main_mode: int, sub_mode: int | None) -> FlightMode:
    # sub_mode None: any sub mode (OFFBOARD has none, and PX4 reports 0).
    mask = 0x00FF0000 if sub_mode is None else 0xFFFF0000
    return FlightMode(name, main_mode, sub_mode or 0, (main_mode << 16) | ((sub_mode or 0) << 24), mask)


def _ardupilot_mode(name: str, number: int) -> FlightMode:
    return FlightMode(name, number, 0, number, 0xFFFFFFFF)


PX4 = AutopilotProfile(
    name=Autopilot.PX4,
    mav_autopilot=_MAV.MAV_AUTOPILOT_PX4,
    control_mode=_px4_mode("OFFBOARD", 6, None),
    hold_modes=(_px4_mode("LOITER", 4, 3), _px4_mode("LAND", 4, 6)),
    hover_thrust_param="MPC_THR_HOVER",
    param_encoding=PARAM_ENCODE_BYTEWISE,
)
"""PX4 multicopter: OFFBOARD, hover MPC_THR_HOVER, streams by itself on its onboard link."""

GUID_OPTIONS_THRUST_AS_THRUST = 8
"""GUID_OPTIONS bit "SetAttitudeTarget interprets Thrust As Thrust" (else thrust is a climb-rate command)."""

ARDUPILOT = AutopilotProfile(
    name=Autopilot.ARDUPILOT,
    mav_autopilot=_MAV.MAV_AUTOPILOT_ARDUPILOTMEGA,
    control_mode=_ardupilot_mode("GUIDED_NOGPS", 20),
    hold_modes=(_ardupilot_mode("BRAKE", 17), _ardupilot_mode("LAND", 9)),
    hover_thrust_param="MOT_THST_HOVER",
    param_encoding=PARAM_ENCODE_C_CAST,
    # ArduPilot sends nothing on a link until asked; these are what the follower needs.
    requested_streams=(_MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, _MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION),
    required_param_bits=(
        RequiredParamBits("GUID_OPTIONS", GUID_OPTIONS_THRUST_AS_THRUST, _MAV.MAV_PARAM_TYPE_INT32, "thrust as thrust"),
    ),
    angle_boost_param="ATC_ANGLE_BOOST",
)
"""ArduCopter: GUIDED_NOGPS with GUID_OPTIONS 8, hover MOT_THST_HOVER, streams only when asked."""

PROFILES: dict[Autopilot, AutopilotProfile] = {p.name: p for p in (PX4, ARDUPILOT)}
"""The profiles by ``LinkSettings.autopilot`` name."""


def profile_for(autopilot: Autopilot | str) -> AutopilotProfile:
    """The profile of ``autopilot`` (an ``Autopilot``, or its string); KeyError for any other name."""
    return PROFILES[autopilot]


__all__ = [
    "ARDUPILOT",
    "GUID_OPTIONS_THRUST_AS_THRUST",
    "PARAM_ENCODE_BYTEWISE",
    "PARAM_ENCODE_C_CAST",
    "PROFILES",
    "PX4",
    "AutopilotProfile",
    "FlightMode",
    "RequiredParamBits",
    "profile_for",
]
