"""PX4 navigation states as MAVLink sees them: HEARTBEAT custom_mode encoding, base_mode flags, and the
decoding of MAV_CMD_DO_SET_MODE; plus PX4's per-mode arming and run requirements. Pure, no state.
"""

from __future__ import annotations

import enum

from pymavlink.dialects.v20 import common as mavlink2

MAV = mavlink2  # enum and message constants of the common dialect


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

MANUAL_CONTROL_MODES = frozenset({NavState.MANUAL, NavState.ALTCTL, NavState.POSCTL, NavState.ACRO, NavState.STAB})
# PX4 mode_requirements.cpp: mode_req_prevent_arming
PREVENT_ARMING_MODES = frozenset(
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
NOT_EMULATED_MODES = frozenset({NavState.AUTO_FOLLOW_TARGET, NavState.AUTO_PRECLAND})
AUTO_MODES = frozenset(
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


def arming_denied_reason(nav: NavState, signal_ok: bool) -> str | None:
    """Why arming in nav would be denied (PX4 HealthAndArmingChecks::canArm), or None.

    signal_ok: a live offboard setpoint stream (what OFFBOARD requires).
    """
    if nav == NavState.OFFBOARD and not signal_ok:
        return "offboard control signal lost"
    if nav in MANUAL_CONTROL_MODES:
        return "manual control lost"
    if nav == NavState.AUTO_MISSION:
        return "no valid mission available"
    if nav in PREVENT_ARMING_MODES:
        return f"{nav.label} mode prevents arming"
    return None


def can_run(nav: NavState, signal_ok: bool) -> bool:
    """PX4 HealthAndArmingChecks::canRun for an in-flight mode change."""
    if nav == NavState.OFFBOARD:
        return signal_ok
    if nav in MANUAL_CONTROL_MODES or nav == NavState.AUTO_MISSION or nav in NOT_EMULATED_MODES:
        return False
    return nav != NavState.TERMINATION


def base_mode_flags(nav: NavState, armed: bool, offboard_attitude: bool) -> int:
    """HEARTBEAT base_mode as PX4 builds it from vehicle_control_mode (HEARTBEAT.hpp, control_mode.cpp).

    offboard_attitude: OFFBOARD is flying an attitude setpoint (not body rates, not none yet).
    """
    flags = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        flags |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
    if nav in MANUAL_CONTROL_MODES:
        flags |= MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if nav != NavState.ACRO:
            flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED  # attitude control (MANUAL too on a multicopter)
    elif nav in AUTO_MODES:
        flags |= MAV.MAV_MODE_FLAG_AUTO_ENABLED | MAV.MAV_MODE_FLAG_GUIDED_ENABLED
        flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
    elif nav == NavState.AUTO_FOLLOW_TARGET:
        flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
    elif nav == NavState.OFFBOARD and offboard_attitude:
        flags |= MAV.MAV_MODE_FLAG_STABILIZE_ENABLED  # attitude offboard: attitude control enabled
    return flags
