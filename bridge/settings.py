"""The link's settings (`LinkSettings`, validated on construction) and its errors.

Errors: `LinkConfigError` (a setting breaks a rule; names the field), `LinkSetupError` (a step was refused or
found the vehicle unfit), `CommandRejected` (a command answered other than ACCEPTED), `HandshakeTimeout` (a step
got no answer; a `VehicleLost`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from agents.errors import SwarmError, VehicleLost
from agents.kinds import Autopilot
from bridge.consistency import BANDWIDTH_RAD_S
from bridge.profiles import PROFILES

MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191

RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}


def result_name(result: int) -> str:
    """MAV_RESULT's name (``"DENIED"``), or the number for an unknown one."""
    return RESULT_NAMES.get(result, str(result))


class LinkConfigError(SwarmError, ValueError):
    """A link setting breaks a rule; the message names the field."""

    def __init__(self, field_name: str, rule: str) -> None:
        super().__init__(f"link setting '{field_name}': {rule}")
        self.field_name = field_name


class LinkSetupError(SwarmError, RuntimeError):
    """A start() step failed other than by silence (refused command, wrong autopilot, bad parameter)."""

    def __init__(self, step: str, detail: str) -> None:
        super().__init__(f"{step}: {detail}")
        self.step = step


class CommandRejected(LinkSetupError):
    """The autopilot answered a command with a result other than ACCEPTED."""

    def __init__(self, step: str, result: int, last_statustext: str | None) -> None:
        detail = f"autopilot answered {result_name(result)}"
        if last_statustext:
            detail += f" (last STATUSTEXT: {last_statustext!r})"
        super().__init__(step, detail)
        self.result = result


class HandshakeTimeout(VehicleLost):
    """The vehicle did not answer within the time a start() step allows; ``step`` names the step."""

    def __init__(self, step: str, detail: str) -> None:
        super().__init__(f"{step}: {detail}")
        self.step = step


@dataclass(frozen=True)
class LinkSettings:
    """Configuration of one `MavlinkVehicleLink`; validated on construction (errors name the field)."""

    url: str
    """pymavlink connection string: ``udpin:0.0.0.0:14540``, ``udpout:host:port``, ``tcp:host:port``, or a
    serial device such as ``/dev/ttyACM0`` (see ``baud``)."""
    autopilot: Autopilot
    """Selects mode numbers, parameters and thrust semantics (its string, ``"px4"``, is as good: a StrEnum)."""
    mass_kg: float
    """Vehicle mass m in kg (maps u_F in N to normalized thrust)."""
    gravity_mps2: float = 9.81
    """g in m/s^2, as in the paper's model."""
    baud: int = 57600
    """Serial baud rate (serial devices only)."""
    source_system: int = 255
    """Our MAVLink system id (e.g. 255, or 190 + agent id to tell followers apart)."""
    source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER
    """Our MAVLink component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)."""
    target_system: int | None = None
    """The vehicle's system id; None = the first autopilot heartbeat seen."""
    target_component: int = MAV_COMP_ID_AUTOPILOT1
    """The autopilot's component id (1)."""
    stream_rate_hz: float = 20.0
    """SET_ATTITUDE_TARGET stream rate in Hz (realtime mode)."""
    min_stream_rate_hz: float = 20.0
    """Lowest stream_rate_hz accepted; may be lowered, never to 2 Hz or below (PX4 leaves OFFBOARD)."""
    heartbeat_timeout_s: float = 2.0
    """No vehicle heartbeat for this long (wall time) = vehicle lost."""
    state_max_age_s: float = 0.5
    """Realtime: state() returns None once the last LOCAL_POSITION_NED is older than this."""
    align_state: bool = True
    """Realtime: state(at_s) moves the last LOCAL_POSITION_NED from when it was taken (its ``time_boot_ms`` on
    our clock, ``bridge.sample_time``) to ``at_s``: the position along the velocity, the velocity with the
    ``acceleration`` model given to the link (else held); False hands the sample over as it is."""
    velocity_consistency_rad_s: float | None = BANDWIDTH_RAD_S
    """Realtime: the reported velocity is corrected so that it integrates to the reported position, with this
    bandwidth (``bridge.consistency``: a real autopilot's estimator reports the two inconsistently, and the
    follower would fly the difference as a position error); None hands the velocity over as it is. Lockstep
    never corrects (the simulated vehicle's velocity is its position's derivative, and lockstep must equal the
    reference)."""
    hover_thrust: float | None = None
    """Normalized hover thrust used if the autopilot has no MPC_THR_HOVER / MOT_THST_HOVER parameter."""
    signing_key_path: Path | None = None
    """MAVLink 2 signing key file (32 raw bytes or 64 hex chars); None = no signing."""
    signing_timestamp_path: Path | None = None
    """Where the last signing timestamp is persisted; default: the key path + ``.timestamp``."""
    signing_link_id: int = 1
    """link_id written in our signatures."""
    accept_unsigned: bool = False
    """With signing on, also accept unsigned incoming frames (only RADIO_STATUS is accepted otherwise)."""
    tlog_path: Path | None = None
    """Write a .tlog of both directions here; None = no tlog."""
    lockstep: bool = False
    """Lockstep with the project's simulated vehicle (see module `docs/field.md`); False = realtime."""
    lockstep_timeout_s: float = 5.0
    """Lockstep: tick() raises VehicleLost if the stamped telemetry does not come within this time."""
    auto_reengage: bool = False
    """Take the vehicle back by itself (control mode, and arming if it was armed before): after a lost link,
    after leaving the control mode while armed (a failsafe), and at start() if it is armed in another mode.
    For simulation: after a failsafe a person should decide."""
    take_armed_vehicle: bool = False
    """start() may take a vehicle that is already armed outside the control mode (a pilot flying it, or an
    autopilot failsafe after a crashed follower); off: start() refuses with LinkSetupError naming its mode."""
    max_altitude_m: float | None = 30.0
    """Safety envelope: highest height above the take-off point (where the link armed or took the vehicle),
    m; above it the link hands the vehicle to the autopilot's hold. None = no limit."""
    max_distance_m: float | None = 100.0
    """Safety envelope: largest horizontal distance from the take-off point, m. None = no limit."""
    max_tilt_deg: float | None = 60.0
    """Safety envelope: largest tilt of the body up axis from vertical, degrees. None = no limit."""
    command_timeout_s: float = 0.5
    """Wait for each COMMAND_ACK / PARAM_VALUE (MAVSDK: 0.5 s)."""
    command_retries: int = 3
    """Resends after the first attempt (MAVSDK: 3)."""
    mode_confirm_timeout_s: float = 3.0
    """Time for the heartbeat to show the new mode / armed state after an ACCEPTED ack (MAVSDK: 3 s)."""
    pre_stream_s: float = 1.0
    """Stream setpoints this long before asking for the mode (PX4 wants > 1 s of proof of life)."""
    telemetry_rate_hz: float = 50.0
    """Rate asked of ArduPilot for LOCAL_POSITION_NED and ATTITUDE_QUATERNION (SET_MESSAGE_INTERVAL)."""
    angle_boost_compensation: bool | None = None
    """Multiply thrust by cos(tilt); None = only for ArduPilot with ATC_ANGLE_BOOST on (read at start)."""
    common_origin: tuple[float, float, float] | None = None
    """The common frame's origin (lat, lon deg, alt AMSL m): start() reads the vehicle's GPS_GLOBAL_ORIGIN and
    moves every position into that frame (several real vehicles, one frame); None: the vehicle's own frame."""
    local_origin_nwu_m: tuple[float, float, float] | None = None
    """Where the vehicle's local origin lies in the scenario frame (NWU, m), given rather than read from GPS
    (``[vehicles] placement``): added to every position; None: at the scenario's origin (or by common_origin)."""
    hold_on_close: bool = True
    """Realtime: close() first hands a vehicle this link flies to the autopilot's hold (PX4 Hold, ArduCopter
    BRAKE; ``bridge.recovery``), instead of leaving it to the stream-loss failsafe."""
    disarm_on_close: bool = False
    """Send a disarm in close(); off by default: disarming a flying multicopter drops it."""

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, rule: str) -> None:
            if not ok:
                raise LinkConfigError(name, rule)

        need(isinstance(self.url, str) and bool(self.url.strip()), "url", "must be a non-empty string")
        need(self.autopilot in PROFILES, "autopilot", f"must be one of {sorted(map(str, PROFILES))}")
        need(math.isfinite(self.mass_kg) and self.mass_kg > 0.0, "mass_kg", "must be a positive number")
        need(math.isfinite(self.gravity_mps2) and self.gravity_mps2 > 0.0, "gravity_mps2", "must be positive")
        need(1 <= self.source_system <= 255, "source_system", "must be in 1..255")
        need(0 <= self.source_component <= 255, "source_component", "must be in 0..255")
        need(self.target_system is None or 1 <= self.target_system <= 255, "target_system", "must be 1..255")
        need(0 <= self.target_component <= 255, "target_component", "must be in 0..255")
        need(self.min_stream_rate_hz > 2.0, "min_stream_rate_hz", "must be above 2 Hz (PX4 offboard minimum)")
        need(
            self.min_stream_rate_hz <= self.stream_rate_hz <= 200.0,
            "stream_rate_hz",
            f"must be in [{self.min_stream_rate_hz}, 200] Hz",
        )
        need(0.2 <= self.heartbeat_timeout_s <= 60.0, "heartbeat_timeout_s", "must be in [0.2, 60] s")
        need(self.state_max_age_s > 0.0, "state_max_age_s", "must be positive")
        need(
            self.hover_thrust is None or 0.05 <= self.hover_thrust <= 0.95,
            "hover_thrust",
            "must be in [0.05, 0.95] (normalized thrust)",
        )
        need(0 <= self.signing_link_id <= 255, "signing_link_id", "must be in 0..255")
        need(self.lockstep_timeout_s > 0.0, "lockstep_timeout_s", "must be positive")
        need(self.command_timeout_s > 0.0, "command_timeout_s", "must be positive")
        need(self.command_retries >= 0, "command_retries", "must be >= 0")
        need(self.mode_confirm_timeout_s > 0.0, "mode_confirm_timeout_s", "must be positive")
        need(self.pre_stream_s >= 0.0, "pre_stream_s", "must be >= 0")
        need(0.0 < self.telemetry_rate_hz <= 400.0, "telemetry_rate_hz", "must be in (0, 400] Hz")
        for name in ("max_altitude_m", "max_distance_m"):
            value = getattr(self, name)
            need(value is None or (math.isfinite(value) and value > 0.0), name, "must be positive or None")
        need(
            self.max_tilt_deg is None or 0.0 < self.max_tilt_deg <= 90.0,
            "max_tilt_deg",
            "must be in (0, 90] degrees or None",
        )
        placed = self.local_origin_nwu_m
        need(placed is None or (len(placed) == 3 and all(math.isfinite(v) and abs(v) <= 1e5 for v in placed)),
             "local_origin_nwu_m", "must be 3 finite coordinates within 100 km, or None")
        need(placed is None or self.common_origin is None, "local_origin_nwu_m",
             "a given local origin and a common GPS origin place the vehicle twice: set one")
        for name in ("signing_key_path", "signing_timestamp_path", "tlog_path"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                object.__setattr__(self, name, Path(value))
