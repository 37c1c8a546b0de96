"""bridge.profiles: each autopilot's quirks as data, and the state machine reading them instead of names.

Mode encodings checked against the autopilots' own definitions: PX4 px4_custom_mode.h packs
custom_mode = (sub_mode << 24) | (main_mode << 16) (OFFBOARD main 6; AUTO 4 with LOITER 3, LAND 6; POSCTL 3);
ArduCopter's custom_mode is the mode number (GUIDED_NOGPS 20, BRAKE 17, LAND 9). A disarmed PX4 in AUTO.LOITER
was seen to report custom_mode 0x03040000.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import pytest

from bridge._mavlink import mavutil
from bridge.profiles import ARDUPILOT, GUID_OPTIONS_THRUST_AS_THRUST, PROFILES, PX4, profile_for

MAV = mavutil.mavlink


def test_px4_modes_encode_and_match_the_heartbeat() -> None:
    offboard = PX4.control_mode
    assert (offboard.main_mode, offboard.sub_mode) == (6, 0)
    assert offboard.shown_by(6 << 16) and offboard.shown_by((6 << 16) | (1 << 24))  # any sub mode
    assert not offboard.shown_by(0x03040000) and not offboard.shown_by(3 << 16)  # AUTO.LOITER, POSCTL
    loiter, land = PX4.hold_modes
    assert (loiter.name, loiter.main_mode, loiter.sub_mode) == ("LOITER", 4, 3)
    assert loiter.shown_by(0x03040000) and not loiter.shown_by(0x06040000)  # AUTO.LAND is not AUTO.LOITER
    assert land.shown_by(0x06040000)
    assert PX4.mav_autopilot == MAV.MAV_AUTOPILOT_PX4 and PX4.hover_thrust_param == "MPC_THR_HOVER"
    assert PX4.requested_streams == () and PX4.required_param_bits == ()  # PX4 streams by itself


def test_ardupilot_modes_streams_and_parameters() -> None:
    assert ARDUPILOT.control_mode.main_mode == 20 and ARDUPILOT.control_mode.shown_by(20)
    assert not ARDUPILOT.control_mode.shown_by(4)  # GUIDED (with position control) is another mode
    assert [(m.name, m.main_mode) for m in ARDUPILOT.hold_modes] == [("BRAKE", 17), ("LAND", 9)]
    assert ARDUPILOT.mav_autopilot == MAV.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert set(ARDUPILOT.requested_streams) == {
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    }
    ((required),) = ARDUPILOT.required_param_bits
    assert (required.name, required.bits) == ("GUID_OPTIONS", GUID_OPTIONS_THRUST_AS_THRUST) == ("GUID_OPTIONS", 8)
    assert ARDUPILOT.angle_boost_param == "ATC_ANGLE_BOOST" and PX4.angle_boost_param is None


def test_names_follow_pymavlink_so_logs_and_status_agree() -> None:
    # status()["mode"] comes from mavutil.mode_string_v10; the profile's names must be the same strings.
    assert mavutil.px4_map["OFFBOARD"][1:] == (6, 0) and mavutil.px4_map["LOITER"][1:] == (4, 3)
    assert mavutil.mode_mapping_acm[20] == ARDUPILOT.control_mode.name
    assert [mavutil.mode_mapping_acm[m.main_mode] for m in ARDUPILOT.hold_modes] == ["BRAKE", "LAND"]


@pytest.mark.parametrize(
    ("param_type", "value"),
    [(MAV.MAV_PARAM_TYPE_INT32, -5), (MAV.MAV_PARAM_TYPE_UINT8, 8), (MAV.MAV_PARAM_TYPE_INT32, 8)],
)
def test_integer_parameters_are_decoded_per_autopilot(param_type: int, value: int) -> None:
    # PX4 sends integers byte-wise in the float field; ArduPilot casts them. Exact: integers and float32 casts.
    fmt = "<i" if param_type == MAV.MAV_PARAM_TYPE_INT32 else "<I"
    (bytewise,) = struct.unpack("<f", struct.pack(fmt, value))
    assert PX4.decode_param(bytewise, param_type) == float(value)
    assert ARDUPILOT.decode_param(float(value), param_type) == float(value)
    assert PX4.decode_param(0.42, MAV.MAV_PARAM_TYPE_REAL32) == 0.42  # floats pass through


def test_profiles_are_found_by_the_settings_name() -> None:
    assert profile_for("px4") is PX4 and profile_for("ardupilot") is ARDUPILOT and set(PROFILES) == {"px4", "ardupilot"}
    with pytest.raises(KeyError):
        profile_for("inav")


def test_the_state_machine_does_not_branch_on_the_autopilot_name() -> None:
    # An autopilot quirk belongs in its profile: outside profiles.py and settings.py no module of bridge/ compares
    # against an autopilot's name (the single-class link had six such branches).
    bridge_dir = Path(__file__).resolve().parents[2] / "bridge"
    pattern = re.compile(r"""(==|!=|\bin\b)\s*\(?\s*["'](px4|ardupilot)["']|["'](px4|ardupilot)["']\s*(==|!=)""")
    offenders = [
        f"{path.name}:{number}"
        for path in sorted(bridge_dir.glob("*.py"))
        if path.name not in ("profiles.py", "settings.py")
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert offenders == []
