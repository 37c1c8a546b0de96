"""`MavlinkVehicleLink`: a follower's `agents.vehicle_link.VehicleLink` to a PX4 or ArduPilot multicopter.

What goes over the wire (MAVLink 2):

- out: HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER for component 191, else GCS); SET_ATTITUDE_TARGET
  (type_mask 7: attitude quaternion + normalized thrust, body rates ignored) streamed at ``stream_rate_hz``
  (realtime) or sent per tick (lockstep); COMMAND_LONG for DO_SET_MODE (176), COMPONENT_ARM_DISARM (400),
  SET_MESSAGE_INTERVAL (511); PARAM_REQUEST_READ / PARAM_SET.
- in: HEARTBEAT (mode, armed), LOCAL_POSITION_NED (the follower state), ATTITUDE_QUATERNION / ATTITUDE
  (status only), COMMAND_ACK, PARAM_VALUE, STATUSTEXT (logged). Anything malformed is counted and dropped.

All frame and thrust conversions are in `bridge.frames`; this module only moves values.

Threads: one I/O thread (select on the link's socket; receives, sends the periodic heartbeat and setpoint,
watches the vehicle's heartbeat) and the caller's thread (start / tick / command / close, which send directly
under a send lock and wait on a condition variable for what the I/O thread receives).
"""

from __future__ import annotations

import collections
import contextlib
import errno
import logging
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.errors import SwarmError, VehicleLost
from bridge import frames
from bridge._mavlink import mavutil
from bridge.sample_time import SampleClock, state_at
from bridge.signing import SigningTimestampStore, load_signing_key
from bridge.tlog import DIRECTION_RECEIVED, DIRECTION_SENT, TlogWriter

_LOG = logging.getLogger(__name__)

_MAV = mavutil.mavlink

# PX4 custom_mode = (sub_mode << 24) | (main_mode << 16) (px4_custom_mode.h); OFFBOARD is main mode 6.
PX4_MAIN_MODE_OFFBOARD = 6
# ArduCopter flight mode number of GUIDED_NOGPS, the mode that takes SET_ATTITUDE_TARGET without a position.
ARDUCOPTER_MODE_GUIDED_NOGPS = 20
# GUID_OPTIONS bit "SetAttitudeTarget interprets Thrust As Thrust" (else thrust is a climb-rate command).
GUID_OPTIONS_THRUST_AS_THRUST = 8
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
_MSG_ID_RADIO_STATUS = 109  # injected unsigned by SiK radios; accepted unsigned, as ArduPilot does

_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}
_NOT_A_VEHICLE_TYPES = frozenset(
    {
        _MAV.MAV_TYPE_GCS,
        _MAV.MAV_TYPE_ONBOARD_CONTROLLER,
        _MAV.MAV_TYPE_GIMBAL,
        _MAV.MAV_TYPE_ADSB,
    }
)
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
_EXPECTED_AUTOPILOT = {"px4": _MAV.MAV_AUTOPILOT_PX4, "ardupilot": _MAV.MAV_AUTOPILOT_ARDUPILOTMEGA}
# What the follower needs from ArduPilot, which sends nothing on a link until asked.
_ARDUPILOT_STREAMS = (_MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, _MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
# Lockstep: the stamped replies carry the state, so the PX4 onboard streams above 1 Hz, paced by the wall
# clock, are only parsing work (~150 messages per wall second, more than the run's own traffic): stopped on
# this link (SET_MESSAGE_INTERVAL -1, per link as in PX4; a GCS link keeps its own). HEARTBEAT stays.
_LOCKSTEP_QUIET_STREAMS = (
    _MAV.MAVLINK_MSG_ID_ATTITUDE, _MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, _MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    _MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, _MAV.MAVLINK_MSG_ID_GPS_RAW_INT, _MAV.MAVLINK_MSG_ID_SYS_STATUS,
    _MAV.MAVLINK_MSG_ID_ALTITUDE, _MAV.MAVLINK_MSG_ID_VFR_HUD, _MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET,
)
_HOVER_PARAM = {"px4": "MPC_THR_HOVER", "ardupilot": "MOT_THST_HOVER"}
_CONTROL_MODE_NAME = {"px4": "OFFBOARD", "ardupilot": "GUIDED_NOGPS"}

_HEARTBEAT_PERIOD_S = 1.0
_SIGNING_SAVE_PERIOD_S = 5.0
_IO_MAX_WAIT_S = 0.1
_REENGAGE_BACKOFF_S = 2.0
_TCP_RECONNECT_PERIOD_S = 1.0
_LOCKSTEP_RESEND_S = 0.5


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
        detail = f"autopilot answered {_RESULT_NAMES.get(result, str(result))}"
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
    autopilot: str
    """``"px4"`` or ``"ardupilot"``: selects mode numbers, parameters and thrust semantics."""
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
    """After a lost link, put the vehicle back in OFFBOARD / GUIDED_NOGPS and arm by itself (see docs)."""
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
    disarm_on_close: bool = False
    """Send a disarm in close(); off by default: disarming a flying multicopter drops it."""

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, rule: str) -> None:
            if not ok:
                raise LinkConfigError(name, rule)

        need(isinstance(self.url, str) and bool(self.url.strip()), "url", "must be a non-empty string")
        need(self.autopilot in _EXPECTED_AUTOPILOT, "autopilot", "must be 'px4' or 'ardupilot'")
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
        for name in ("signing_key_path", "signing_timestamp_path", "tlog_path"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                object.__setattr__(self, name, Path(value))


@dataclass
class _VehicleView:
    """What the vehicle's heartbeats said last (mutated by the I/O thread under the link's lock)."""

    system_id: int | None = None
    autopilot_type: int | None = None
    mav_type: int | None = None
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    mode_name: str = "UNKNOWN"
    armed: bool = False
    last_heartbeat_s: float | None = None  # time.monotonic()
    heartbeats_received: int = 0


def _result_name(result: int) -> str:
    return _RESULT_NAMES.get(result, str(result))


class MavlinkVehicleLink:
    """A follower's vehicle over MAVLink: PX4 OFFBOARD or ArduPilot GUIDED_NOGPS, attitude + thrust setpoints.

    Construct with a `LinkSettings` or with its fields as keywords::

        link = MavlinkVehicleLink(url="udpin:0.0.0.0:14541", autopilot="px4", mass_kg=2.618)
        link.start(timeout_s=30.0)
        link.command(np.array([u_F_n, phi_rad, theta_rad, psi_rad]))
        x_nwu = link.state()        # (6,) [position (m); velocity (m/s)] in NWU, or None
        link.close()

    Implements `agents.vehicle_link.VehicleLink`; also a context manager (close() on exit).
    """

    def __init__(
        self,
        settings: LinkSettings | None = None,
        /,
        *,
        logger: logging.Logger | None = None,
        acceleration: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        **fields_: Any,
    ) -> None:
        """``acceleration(x, u)``: the follower model's x_i'' in the paper's frame (the MPC's own model). With it,
        realtime ``state(at_s)`` moves the velocity too, under the held command; without, the velocity is held."""
        if settings is None:
            settings = LinkSettings(**fields_)
        elif fields_:
            raise TypeError("pass either a LinkSettings or its fields as keywords, not both")
        self.settings: LinkSettings = settings
        self._log = logger if logger is not None else _LOG
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        # Held across choosing a setpoint and sending it, so an older setpoint never goes out after a newer
        # one (command() and the stream thread both send). Order: _send_lock, then _lock.
        self._send_lock = threading.RLock()
        self._stop = threading.Event()
        self._io_thread: threading.Thread | None = None
        self._reengage_thread: threading.Thread | None = None
        self._conn: Any = None  # a pymavlink mavfile
        self._tcp_address: tuple[str, int] | None = None
        self._tcp_down_since_s: float | None = None
        self._tlog: TlogWriter | None = None
        self._signing_store: SigningTimestampStore | None = None
        self._t0_s = time.monotonic()
        self._closed = False
        self._started = False

        self._vehicle = _VehicleView(system_id=settings.target_system)
        self._hover_thrust: float | None = settings.hover_thrust
        self._hover_thrust_source = "configuration" if settings.hover_thrust is not None else "unknown"
        self._tilt_compensation = bool(settings.angle_boost_compensation)

        # Telemetry (the follower state in NWU) and attitude (the paper's angles), with their arrival times.
        self._state_nwu: np.ndarray | None = None
        self._state_received_s: float | None = None
        self._state_stamp_ms: int | None = None
        self._sample_clock = SampleClock()  # the vehicle's time_boot_ms on our monotonic clock
        self._acceleration = acceleration
        self._held_input: np.ndarray | None = None  # the paper-frame u behind _held (None: neutral or nothing)
        self._local_position_count = 0
        self._attitude_paper_rad: tuple[float, float, float] | None = None

        # Command/parameter answers, each with an arrival counter so a waiter sees only newer ones.
        self._acks: collections.deque[tuple[int, Any]] = collections.deque(maxlen=64)
        self._ack_count = 0
        self._params: dict[str, tuple[int, float, int]] = {}
        self._param_count = 0

        # The held setpoint and who may stream it.
        self._held: frames.AttitudeThrustSetpoint | None = None
        self._held_is_neutral = False  # level hover at the vehicle's current yaw, until the first command()
        self._stream_active = False  # realtime: the I/O thread streams _held
        self._handshake_stream = False  # lockstep: stream during start()/re-engage only
        self._next_setpoint_s = 0.0
        self._lockstep_stamp_ms = 0
        self._last_tick_s: float | None = None

        # Link health.
        self._engaged = False
        self._lost = False
        self._lost_since_s: float | None = None
        self._returned_s: float | None = None
        self._awaiting_fresh_command = False
        self._needs_reengage = False
        self._override_logged = False
        self._next_reengage_s = 0.0
        self._last_statustext: str | None = None
        self._counts: collections.Counter[str] = collections.Counter()

    # ------------------------------------------------------------------------------------------------ public

    def start(self, timeout_s: float) -> None:
        """Connect, find the autopilot, read hover thrust, stream, set OFFBOARD / GUIDED_NOGPS, arm.

        Raises HandshakeTimeout (a VehicleLost) naming the step that got no answer, LinkSetupError /
        CommandRejected if a step was refused, LinkConfigError / SigningKeyError for local problems. On
        failure the stream stops; call close(). A vehicle that is already armed (e.g. took off under a
        pilot) is not re-armed, only switched to the control mode.
        """
        if self._closed:
            raise LinkSetupError("start", "the link is closed")
        if self._engaged:
            return
        s = self.settings
        deadline = time.monotonic() + timeout_s
        if self._conn is None:  # a start() that failed after connecting may be retried on the same socket
            self._open(deadline)
        self._started = True
        try:
            self._wait_heartbeat(deadline)
            mode_name = _CONTROL_MODE_NAME[s.autopilot]
            if s.autopilot == "ardupilot":
                self._request_ardupilot_streams(deadline)
                self._ensure_guid_options(deadline)
            self._read_hover_thrust(deadline)
            if s.lockstep:
                self._set_message_intervals(_LOCKSTEP_QUIET_STREAMS, -1.0, deadline)
            if s.autopilot == "ardupilot" and s.angle_boost_compensation is None:
                self._read_angle_boost(deadline)
            self._begin_handshake_stream()
            self._wait_stream_and_telemetry(deadline)
            self._set_control_mode(deadline, step=f"set mode {mode_name}")
            self._arm(deadline)
            with self._lock:
                self._engaged = True
                self._handshake_stream = False
        except BaseException:
            with self._lock:
                self._stream_active = False
                self._handshake_stream = False
            raise
        self._log.info(
            "vehicle %s engaged: %s, armed, hover thrust %.3f (%s)%s",
            self._vehicle.system_id,
            mode_name,
            self._hover_thrust,
            self._hover_thrust_source,
            ", thrust tilt-compensated" if self._tilt_compensation else "",
        )

    def tick(self, t_s: float) -> None:
        """Realtime: bookkeeping only. Lockstep: send the held setpoint stamped round(t_s * 1000) ms and wait
        for LOCAL_POSITION_NED stamped the same (the vehicle has then simulated up to t_s); raises VehicleLost
        after ``lockstep_timeout_s``."""
        if not self.settings.lockstep:
            with self._lock:
                self._last_tick_s = t_s
            return
        stamp_ms = round(t_s * 1000.0)
        with self._lock:
            if stamp_ms < self._lockstep_stamp_ms:
                raise ValueError(f"lockstep time went back: {stamp_ms} ms < {self._lockstep_stamp_ms} ms")
            self._lockstep_stamp_ms = stamp_ms
            self._last_tick_s = t_s
            count_before = self._local_position_count
            setpoint = self._held if self._held is not None else self._neutral_setpoint_locked()
        deadline = time.monotonic() + self.settings.lockstep_timeout_s

        def arrived() -> bool:
            return self._local_position_count > count_before and self._state_stamp_ms == stamp_ms

        while True:
            # Resending the same stamp is safe: a vehicle already at that time only re-latches and answers.
            self._send_setpoint(setpoint, stamp_ms)
            if self._wait_until(arrived, min(deadline, time.monotonic() + _LOCKSTEP_RESEND_S)):
                return
            if time.monotonic() >= deadline:
                with self._lock:
                    seen = self._state_stamp_ms
                raise VehicleLost(
                    f"lockstep tick t={t_s:.3f} s: no LOCAL_POSITION_NED stamped {stamp_ms} ms within "
                    f"{self.settings.lockstep_timeout_s} s (last stamp seen: {seen})"
                )

    def state(self, at_s: float | None = None) -> np.ndarray | None:
        """The follower state x_i (6,) = [position (m); velocity (m/s)] in NWU, or None if none is fresh.

        Realtime: fresh = LOCAL_POSITION_NED received within ``state_max_age_s``. With ``at_s`` (this host's
        monotonic time, the MPC instant) and ``align_state``, the sample is moved from when the vehicle took it
        to ``at_s`` (``bridge.sample_time``; the velocity with ``acceleration`` under the held command); None if
        that is more than ``state_max_age_s`` away. Lockstep: the state of the last stamped telemetry (``at_s``
        is ignored: the stamp is the instant). None while the vehicle is lost.
        """
        with self._lock:
            if self._state_nwu is None or self._lost:
                return None
            if self.settings.lockstep:
                return self._state_nwu.copy()
            assert self._state_received_s is not None and self._state_stamp_ms is not None
            if time.monotonic() - self._state_received_s > self.settings.state_max_age_s:
                return None
            if at_s is None or not self.settings.align_state:
                return self._state_nwu.copy()
            sample_s = self._sample_clock.local(self._state_stamp_ms / 1000.0)
            assert sample_s is not None  # the sample itself went into the clock
            if abs(at_s - sample_s) > self.settings.state_max_age_s:
                return None
            state, held = self._state_nwu, self._held_input
        # The model's acceleration under the command the vehicle has been flying since the sample (outside the
        # lock: it is the follower's code).
        acceleration = None if self._acceleration is None or held is None else self._acceleration(state, held)
        return state_at(state, sample_s, at_s, None if acceleration is None else np.asarray(acceleration, float))

    def command(self, u: np.ndarray) -> None:
        """Hold u (4,) = [u_F (N), phi, theta, psi (rad)] from now on and send it at once.

        Raises ValueError for a malformed u. Dropped (counted in ``commands_dropped``) while the vehicle is
        lost, and after it returns until fresh telemetry has arrived: a command computed from an old state is
        never sent to a vehicle that has been out of contact.
        """
        s = self.settings
        with self._lock:
            hover = self._hover_thrust  # the vehicle's value once start() read it, else the configured one
        if hover is None:
            raise LinkSetupError(
                "command", "hover thrust unknown: call start() first or configure hover_thrust"
            )
        setpoint = frames.setpoint_from_paper_input(
            u,
            mass_kg=s.mass_kg,
            gravity_mps2=s.gravity_mps2,
            hover_thrust_normalized=hover,
            tilt_compensation=self._tilt_compensation,
        )
        with self._send_lock:
            now_s = time.monotonic()
            with self._lock:
                if not self._accept_command_locked():
                    self._counts["commands_dropped"] += 1
                    return
                self._held = setpoint
                self._held_input = np.array(u, dtype=float)
                self._held_is_neutral = False
                if setpoint.thrust_clipped:
                    self._counts["thrust_clips"] += 1
                if self._started and not s.lockstep:
                    self._stream_active = True
                    self._next_setpoint_s = now_s + 1.0 / s.stream_rate_hz
                stamp_ms = self._lockstep_stamp_ms if s.lockstep else self._time_boot_ms(now_s)
                can_send = self._started and self._vehicle.system_id is not None
                want_reengage = (
                    self._needs_reengage
                    and s.auto_reengage
                    and now_s >= self._next_reengage_s
                    and (self._reengage_thread is None or not self._reengage_thread.is_alive())
                )
                if want_reengage:
                    self._next_reengage_s = now_s + _REENGAGE_BACKOFF_S
            if can_send:
                self._send_setpoint(setpoint, stamp_ms)
        if want_reengage:
            thread = threading.Thread(target=self._reengage_worker, name="mavlink-reengage", daemon=True)
            with self._lock:
                self._reengage_thread = thread
            thread.start()

    def _accept_command_locked(self) -> bool:
        """False while lost, and after a return until telemetry newer than the return has arrived."""
        if self._lost:
            return False
        if self._awaiting_fresh_command:
            fresh = (
                self._state_received_s is not None
                and self._returned_s is not None
                and self._state_received_s > self._returned_s
            )
            if not fresh:
                return False
            self._awaiting_fresh_command = False
            self._log.info(
                "vehicle %s: fresh telemetry and a new command; streaming resumes", self._vehicle.system_id
            )
        return True

    def reengage(self, timeout_s: float) -> None:
        """Put the vehicle back under control (mode + arm) after a lost link, streaming the held command.

        Needs a command() accepted after the vehicle came back. Raises like start().
        """
        with self._lock:
            if self._held is None or self._awaiting_fresh_command or self._lost:
                raise LinkSetupError(
                    "re-engage", "needs the vehicle back, fresh telemetry and a new command()"
                )
            if self.settings.lockstep:
                self._handshake_stream = True
        deadline = time.monotonic() + timeout_s
        try:
            self._wait_until(lambda: False, min(deadline, time.monotonic() + self.settings.pre_stream_s))
            self._set_control_mode(
                deadline, step=f"re-engage: set mode {_CONTROL_MODE_NAME[self.settings.autopilot]}"
            )
            self._arm(deadline)
            with self._lock:
                self._needs_reengage = False
                self._engaged = True
            self._log.warning("vehicle %s re-engaged after a lost link", self._vehicle.system_id)
        finally:
            with self._lock:
                self._handshake_stream = False

    def status(self) -> dict[str, Any]:
        """Health and counters: connected, lost, engaged, needs_reengage, mode, armed, counters (see docs)."""
        now_s = time.monotonic()
        with self._lock:
            v = self._vehicle
            in_mode = self._in_control_mode_locked()
            return {
                "connected": v.last_heartbeat_s is not None and not self._lost,
                "lost": self._lost,
                "engaged": self._engaged and in_mode and v.armed and not self._lost,
                "needs_reengage": self._needs_reengage,
                "awaiting_fresh_command": self._awaiting_fresh_command,
                "mode": v.mode_name,
                "in_control_mode": in_mode,
                "armed": v.armed,
                "autopilot": self.settings.autopilot,
                "target_system": v.system_id,
                "hover_thrust": self._hover_thrust,
                "hover_thrust_source": self._hover_thrust_source,
                "tilt_compensation": self._tilt_compensation,
                "lockstep": self.settings.lockstep,
                "sim_time_ms": self._state_stamp_ms if self.settings.lockstep else None,
                "heartbeat_age_s": None if v.last_heartbeat_s is None else now_s - v.last_heartbeat_s,
                "state_age_s": None if self._state_received_s is None else now_s - self._state_received_s,
                "attitude_paper_rad": self._attitude_paper_rad,
                "streaming": self._stream_active or self._handshake_stream,
                "signing": self.settings.signing_key_path is not None,
                "setpoints_sent": self._counts["setpoints_sent"],
                "telemetry_received": self._counts["telemetry_received"],
                "local_position_received": self._local_position_count,
                "heartbeats_received": v.heartbeats_received,
                "garbage": self._counts["garbage"],
                "bad_crc": self._counts["bad_crc"],
                "bad_signature": self._counts["bad_signature"],
                "malformed": self._counts["malformed"],
                "truncated": self._counts["truncated"],
                "unknown_messages": self._counts["unknown_messages"],
                "thrust_clips": self._counts["thrust_clips"],
                "commands_dropped": self._counts["commands_dropped"],
                "send_errors": self._counts["send_errors"],
                "io_errors": self._counts["io_errors"],
                "last_statustext": self._last_statustext,
            }

    def close(self) -> None:
        """Stop streaming and the I/O thread, persist the signing timestamp, close tlog and socket.

        Idempotent.

        Does not disarm unless ``disarm_on_close``: a flying multicopter would fall. When the stream stops the
        autopilot's own failsafe takes over (PX4: COM_OF_LOSS_T then COM_OBL_RC_ACT; ArduPilot: GUID_TIMEOUT).
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._stream_active = False
            self._handshake_stream = False
            armed = self._vehicle.armed
        if self.settings.disarm_on_close and armed and self._conn is not None:
            try:
                self._command_long(
                    _MAV.MAV_CMD_COMPONENT_ARM_DISARM,
                    [0.0],
                    step="disarm",
                    deadline=time.monotonic() + self.settings.command_timeout_s * 2,
                )
            except SwarmError as exc:
                self._log.warning("disarm on close failed: %s", exc)
        self._stop.set()
        if self._io_thread is not None:
            self._io_thread.join(timeout=2.0)
        if self._reengage_thread is not None and self._reengage_thread is not threading.current_thread():
            self._reengage_thread.join(timeout=2.0)
        self._save_signing_timestamp()
        if self._tlog is not None:
            self._tlog.close()
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()

    def __enter__(self) -> MavlinkVehicleLink:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ---------------------------------------------------------------------------------------- start() steps

    def _open(self, deadline: float) -> None:
        s = self.settings
        url = s.url
        # Local problems (key file) before any socket is opened.
        key = load_signing_key(s.signing_key_path) if s.signing_key_path is not None else None
        if url.startswith("tcp:"):
            host, _, port = url[4:].rpartition(":")
            self._tcp_address = (host, int(port))
        ids = {"source_system": s.source_system, "source_component": s.source_component}
        while True:
            try:
                if url.startswith("tcp:"):
                    # retries=0: one attempt, no pymavlink sleeps or prints; we retry until the deadline.
                    conn = mavutil.mavlink_connection(url, retries=0, **ids)
                elif url.startswith(("udpin:", "udpout:", "udp:", "udpbcast:")):
                    conn = mavutil.mavlink_connection(url, **ids)
                else:
                    conn = mavutil.mavlink_connection(url, baud=s.baud, **ids)  # a serial device
                break
            except ImportError as exc:  # pyserial is an optional dependency of pymavlink
                raise LinkSetupError("connect", f"cannot open {url}: {exc}") from exc
            except (OSError, ValueError) as exc:
                if not url.startswith("tcp:") or isinstance(exc, ValueError):
                    raise LinkSetupError("connect", f"cannot open {url}: {exc}") from exc
                if time.monotonic() >= deadline:
                    raise HandshakeTimeout("connect", f"cannot connect to {url}: {exc}") from exc
                time.sleep(0.5)
        conn.mav.robust_parsing = True  # malformed input becomes BAD_DATA (counted), never an exception
        self._conn = conn
        if key is not None:
            assert s.signing_key_path is not None
            ts_path = s.signing_timestamp_path or s.signing_key_path.with_name(
                s.signing_key_path.name + ".timestamp"
            )
            self._signing_store = SigningTimestampStore(ts_path)
            accept_unsigned = s.accept_unsigned
            conn.setup_signing(
                key,
                sign_outgoing=True,
                allow_unsigned_callback=lambda _mav, msg_id: (
                    accept_unsigned or msg_id == _MSG_ID_RADIO_STATUS
                ),
                initial_timestamp=self._signing_store.initial_timestamp(),
                link_id=s.signing_link_id,
            )
            del key
        if s.tlog_path is not None:
            self._tlog = TlogWriter(s.tlog_path)
        self._t0_s = time.monotonic()
        self._io_thread = threading.Thread(target=self._io_loop, name="mavlink-io", daemon=True)
        self._io_thread.start()

    def _wait_heartbeat(self, deadline: float) -> None:
        if not self._wait_until(lambda: self._vehicle.last_heartbeat_s is not None, deadline):
            with self._lock:
                bad_sig = self._counts["bad_signature"]
            hint = f" ({bad_sig} frames with a bad or missing signature were dropped)" if bad_sig else ""
            raise HandshakeTimeout(
                "heartbeat",
                f"no autopilot heartbeat (component {self.settings.target_component}) "
                f"on {self.settings.url}{hint}",
            )
        with self._lock:
            autopilot_type = self._vehicle.autopilot_type
        expected = _EXPECTED_AUTOPILOT[self.settings.autopilot]
        if autopilot_type != expected:
            raise LinkSetupError(
                "heartbeat",
                f"configured autopilot '{self.settings.autopilot}' (MAV_AUTOPILOT {expected}) but the "
                f"vehicle reports MAV_AUTOPILOT {autopilot_type}; mode numbers and thrust semantics would be "
                "wrong",
            )

    def _read_hover_thrust(self, deadline: float) -> None:
        name = _HOVER_PARAM[self.settings.autopilot]
        value = self._read_param(name, deadline)
        if value is None:
            if self.settings.hover_thrust is None:
                raise HandshakeTimeout(f"read {name}", "no PARAM_VALUE and no hover_thrust configured")
            self._log.warning(
                "%s not answered; using configured hover_thrust %.3f", name, self.settings.hover_thrust
            )
            return
        if not 0.05 <= value <= 0.95:
            raise LinkSetupError(f"read {name}", f"implausible hover thrust {value!r} (expected 0.05..0.95)")
        if self.settings.hover_thrust is not None and abs(value - self.settings.hover_thrust) > 0.05:
            self._log.warning(
                "vehicle %s = %.3f differs from configured hover_thrust %.3f; using the vehicle's",
                name,
                value,
                self.settings.hover_thrust,
            )
        with self._lock:
            self._hover_thrust = value
            self._hover_thrust_source = name

    def _read_angle_boost(self, deadline: float) -> None:
        value = self._read_param("ATC_ANGLE_BOOST", deadline)
        if value is None:
            self._log.warning("ATC_ANGLE_BOOST not answered; assuming ArduPilot's default (enabled)")
            value = 1.0
        self._tilt_compensation = value != 0.0

    def _ensure_guid_options(self, deadline: float) -> None:
        step = "GUID_OPTIONS"
        value = self._read_param("GUID_OPTIONS", deadline)
        if value is None:
            raise HandshakeTimeout(f"read {step}", "no PARAM_VALUE; cannot know how ArduPilot reads thrust")
        options = round(value)
        if options & GUID_OPTIONS_THRUST_AS_THRUST:
            return
        wanted = options | GUID_OPTIONS_THRUST_AS_THRUST
        self._log.warning(
            "GUID_OPTIONS=%d lacks %d (thrust as thrust); setting it to %d",
            options,
            GUID_OPTIONS_THRUST_AS_THRUST,
            wanted,
        )
        if not self._set_param("GUID_OPTIONS", wanted, _MAV.MAV_PARAM_TYPE_INT32, deadline):
            raise HandshakeTimeout(f"set {step}", f"no PARAM_VALUE confirming GUID_OPTIONS={wanted}")

    def _request_ardupilot_streams(self, deadline: float) -> None:
        # ArduPilot sends nothing on a link until asked; these are the messages the follower needs.
        self._set_message_intervals(_ARDUPILOT_STREAMS, 1e6 / self.settings.telemetry_rate_hz, deadline)

    def _set_message_intervals(self, msg_ids: Sequence[int], interval_us: float, deadline: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for each message (-1: stop it); a refusal is logged, not fatal."""
        for msg_id in msg_ids:
            result = self._command_long(
                _MAV.MAV_CMD_SET_MESSAGE_INTERVAL,
                [float(msg_id), interval_us],
                step=f"SET_MESSAGE_INTERVAL {msg_id}",
                deadline=deadline,
            )
            if result != _MAV.MAV_RESULT_ACCEPTED:
                self._log.warning("SET_MESSAGE_INTERVAL(%d) answered %s", msg_id, _result_name(result))

    def _begin_handshake_stream(self) -> None:
        with self._lock:
            if self._held is None:
                self._held = self._neutral_setpoint_locked()
                self._held_is_neutral = True
            if self.settings.lockstep:
                self._handshake_stream = True
            else:
                self._stream_active = True
            self._next_setpoint_s = time.monotonic()

    def _wait_stream_and_telemetry(self, deadline: float) -> None:
        stream_start_s = time.monotonic()
        with self._lock:
            sent_before = self._counts["setpoints_sent"]
        min_setpoints = max(1, int(self.settings.pre_stream_s * self.settings.stream_rate_hz * 0.8))

        def ready() -> bool:
            return (
                self._state_nwu is not None
                and self._counts["setpoints_sent"] - sent_before >= min_setpoints
                and time.monotonic() - stream_start_s >= self.settings.pre_stream_s
            )

        if not self._wait_until(ready, deadline):
            with self._lock:
                no_state = self._state_nwu is None
            if no_state:
                raise HandshakeTimeout(
                    "telemetry", "no LOCAL_POSITION_NED from the vehicle (no position estimate?)"
                )
            raise HandshakeTimeout(
                "stream setpoints", f"start timeout before {self.settings.pre_stream_s} s of stream"
            )

    def _set_control_mode(self, deadline: float, *, step: str) -> None:
        with self._lock:
            if self._in_control_mode_locked():
                return
            armed = self._vehicle.armed
        if self.settings.autopilot == "px4":
            main_mode, sub_mode = PX4_MAIN_MODE_OFFBOARD, 0
        else:
            main_mode, sub_mode = ARDUCOPTER_MODE_GUIDED_NOGPS, 0
        # param1 = base mode: custom mode enabled, plus SAFETY_ARMED when armed (as MAVSDK sends it).
        base_mode = _MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (_MAV.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        result = self._command_long(
            _MAV.MAV_CMD_DO_SET_MODE,
            [float(base_mode), float(main_mode), float(sub_mode)],
            step=step,
            deadline=deadline,
        )
        if result != _MAV.MAV_RESULT_ACCEPTED:
            raise CommandRejected(step, result, self._last_statustext)
        confirm_by = min(deadline, time.monotonic() + self.settings.mode_confirm_timeout_s)
        if not self._wait_until(self._in_control_mode_locked, confirm_by):
            raise HandshakeTimeout(f"confirm {step}", f"heartbeat still shows {self._vehicle.mode_name}")

    def _arm(self, deadline: float) -> None:
        step = "arm"
        while True:
            with self._lock:
                if self._vehicle.armed:
                    return
            result = self._command_long(
                _MAV.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], step=step, deadline=deadline
            )
            if result == _MAV.MAV_RESULT_ACCEPTED:
                confirm_by = min(deadline, time.monotonic() + self.settings.mode_confirm_timeout_s)
                if self._wait_until(lambda: self._vehicle.armed, confirm_by):
                    return
                raise HandshakeTimeout("confirm armed", "ACCEPTED but the heartbeat does not show armed")
            # Pre-arm checks fail for a while after boot (EKF settling): retry until the deadline.
            if result == _MAV.MAV_RESULT_UNSUPPORTED or time.monotonic() + 1.0 >= deadline:
                raise CommandRejected(step, result, self._last_statustext)
            self._log.info("arming answered %s (%s); retrying", _result_name(result), self._last_statustext)
            self._wait_until(lambda: False, time.monotonic() + 1.0)

    # ---------------------------------------------------------------------------- commands and parameters

    def _command_long(self, command: int, params: list[float], *, step: str, deadline: float) -> int:
        """Send COMMAND_LONG, resending like MAVSDK (timeout, retries, confirmation += 1); the MAV_RESULT."""
        s = self.settings
        padded = (list(params) + [0.0] * 7)[:7]
        target = self._vehicle.system_id or 0
        attempts = 1 + s.command_retries
        for attempt in range(attempts):
            if time.monotonic() >= deadline:
                break
            with self._lock:
                count_before = self._ack_count
            msg = self._conn.mav.command_long_encode(
                target, s.target_component, command, min(attempt, 255), *padded
            )
            self._send(msg)
            attempt_deadline = min(deadline, time.monotonic() + s.command_timeout_s)
            while True:
                found: list[Any] = []

                def answered(count_before: int = count_before, found: list[Any] = found) -> bool:
                    for count, ack in self._acks:
                        if count > count_before and ack.command == command:
                            found.append(ack)
                            return True
                    return False

                if not self._wait_until(answered, attempt_deadline):
                    break
                ack = found[0]
                if ack.result == _MAV.MAV_RESULT_IN_PROGRESS:
                    # Still working: wait again on this attempt, for answers newer than this one.
                    with self._lock:
                        count_before = max(c for c, a in self._acks if a is ack)
                    attempt_deadline = min(deadline, time.monotonic() + s.command_timeout_s)
                    continue
                return int(ack.result)
        raise HandshakeTimeout(step, f"no COMMAND_ACK for command {command} after {attempts} attempt(s)")

    def _read_param(self, name: str, deadline: float) -> float | None:
        """PARAM_REQUEST_READ by name, with retries; the value (decoded for the autopilot) or None."""
        s = self.settings
        for _attempt in range(1 + s.command_retries):
            if time.monotonic() >= deadline:
                return None
            with self._lock:
                count_before = self._param_count
            msg = self._conn.mav.param_request_read_encode(
                self._vehicle.system_id or 0, s.target_component, name.encode("ascii"), -1
            )
            self._send(msg)

            def answered(count_before: int = count_before) -> bool:
                entry = self._params.get(name)
                return entry is not None and entry[0] > count_before

            if self._wait_until(answered, min(deadline, time.monotonic() + s.command_timeout_s)):
                with self._lock:
                    _count, value, param_type = self._params[name]
                return self._decode_param(value, param_type)
        return None

    def _set_param(self, name: str, value: int | float, param_type: int, deadline: float) -> bool:
        """PARAM_SET, retried until a PARAM_VALUE shows the new value; True on success."""
        s = self.settings
        for _attempt in range(1 + s.command_retries):
            if time.monotonic() >= deadline:
                return False
            with self._lock:
                count_before = self._param_count
            msg = self._conn.mav.param_set_encode(
                self._vehicle.system_id or 0,
                s.target_component,
                name.encode("ascii"),
                float(value),
                param_type,
            )
            self._send(msg)

            def confirmed(count_before: int = count_before) -> bool:
                entry = self._params.get(name)
                return (
                    entry is not None
                    and entry[0] > count_before
                    and abs(self._decode_param(entry[1], entry[2]) - float(value)) < 1e-6
                )

            if self._wait_until(confirmed, min(deadline, time.monotonic() + s.command_timeout_s)):
                return True
        return False

    def _decode_param(self, value: float, param_type: int) -> float:
        # PX4 sends integer parameters byte-wise in the float field (PARAM_ENCODE_BYTEWISE capability);
        # ArduPilot casts them to float (PARAM_ENCODE_C_CAST).
        if self.settings.autopilot == "px4" and param_type in _INTEGER_PARAM_TYPES:
            signed = param_type in (
                _MAV.MAV_PARAM_TYPE_INT8,
                _MAV.MAV_PARAM_TYPE_INT16,
                _MAV.MAV_PARAM_TYPE_INT32,
            )
            (as_int,) = struct.unpack("<i" if signed else "<I", struct.pack("<f", value))
            return float(as_int)
        return float(value)

    # ----------------------------------------------------------------------------------------- re-engage

    def _reengage_worker(self) -> None:
        try:
            self.reengage(timeout_s=max(10.0, 3 * self.settings.mode_confirm_timeout_s))
        except SwarmError as exc:
            self._log.error("automatic re-engage failed (will retry on a later command): %s", exc)

    # -------------------------------------------------------------------------------------------- helpers

    def _neutral_setpoint_locked(self) -> frames.AttitudeThrustSetpoint:
        hover = self._hover_thrust if self._hover_thrust is not None else 0.5
        yaw_paper_rad = self._attitude_paper_rad[2] if self._attitude_paper_rad is not None else 0.0
        return frames.level_hover_setpoint(hover, yaw_paper_rad)

    def _in_control_mode_locked(self) -> bool:
        v = self._vehicle
        if v.last_heartbeat_s is None or not v.base_mode & _MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return False
        if self.settings.autopilot == "px4":
            return (v.custom_mode >> 16) & 0xFF == PX4_MAIN_MODE_OFFBOARD
        return v.custom_mode == ARDUCOPTER_MODE_GUIDED_NOGPS

    def _wait_until(self, predicate: Callable[[], bool], deadline: float) -> bool:
        """Wait (predicate evaluated under the lock) until it holds or the monotonic deadline passes."""
        with self._cond:
            while True:
                if predicate():
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0.0 or self._stop.is_set():
                    return False
                self._cond.wait(min(remaining, _IO_MAX_WAIT_S))

    def _time_boot_ms(self, now_s: float) -> int:
        return int((now_s - self._t0_s) * 1000.0) & 0xFFFFFFFF

    def _send(self, msg: Any) -> bool:
        with self._send_lock:
            try:
                self._conn.mav.send(msg)
            except (OSError, ValueError) as exc:
                with self._lock:
                    self._counts["send_errors"] += 1
                self._log.debug("send failed: %s", exc)
                return False
            frame = msg.get_msgbuf()
        if self._tlog is not None:
            self._tlog.write(frame, DIRECTION_SENT)
        return True

    def _send_setpoint(self, setpoint: frames.AttitudeThrustSetpoint, time_boot_ms: int) -> None:
        target = self._vehicle.system_id
        if target is None:
            return
        msg = self._conn.mav.set_attitude_target_encode(
            time_boot_ms & 0xFFFFFFFF,
            target,
            self.settings.target_component,
            frames.TYPE_MASK_ATTITUDE_THRUST,
            list(setpoint.q_ned_frd),
            0.0,
            0.0,
            0.0,
            setpoint.thrust_normalized,
        )
        if self._send(msg):
            with self._lock:
                self._counts["setpoints_sent"] += 1

    def _send_heartbeat(self) -> None:
        mav_type = (
            _MAV.MAV_TYPE_ONBOARD_CONTROLLER
            if self.settings.source_component == MAV_COMP_ID_ONBOARD_COMPUTER
            else _MAV.MAV_TYPE_GCS
        )
        self._send(
            self._conn.mav.heartbeat_encode(mav_type, _MAV.MAV_AUTOPILOT_INVALID, 0, 0, _MAV.MAV_STATE_ACTIVE)
        )

    def _save_signing_timestamp(self) -> None:
        if self._signing_store is not None and self._conn is not None:
            self._signing_store.save(self._conn.mav.signing.timestamp)

    # ------------------------------------------------------------------------------------------ I/O thread

    def _io_loop(self) -> None:
        next_heartbeat_s = time.monotonic()
        next_signing_save_s = time.monotonic() + _SIGNING_SAVE_PERIOD_S
        next_stream_request_s = time.monotonic()
        while not self._stop.is_set():
            try:
                now_s = time.monotonic()
                wake_s = min(next_heartbeat_s, now_s + _IO_MAX_WAIT_S)
                with self._lock:
                    if self._stream_active or self._handshake_stream:
                        wake_s = min(wake_s, self._next_setpoint_s)
                self._receive(max(0.0, wake_s - now_s))
                now_s = time.monotonic()
                if now_s >= next_heartbeat_s:
                    self._send_heartbeat()
                    next_heartbeat_s = now_s + _HEARTBEAT_PERIOD_S
                if now_s >= next_signing_save_s:
                    self._save_signing_timestamp()
                    next_signing_save_s = now_s + _SIGNING_SAVE_PERIOD_S
                self._watchdog(now_s)
                if now_s >= next_stream_request_s:
                    self._rerequest_streams_if_needed()
                    next_stream_request_s = now_s + 1.0
                self._stream_due(now_s)
            except Exception:  # the link must outlive any one bad input or transient socket error
                with self._lock:
                    self._counts["io_errors"] += 1
                    first = self._counts["io_errors"] == 1
                if first:
                    self._log.exception("MAVLink I/O error (further ones are only counted)")
                self._stop.wait(0.05)

    def _rerequest_streams_if_needed(self) -> None:
        """ArduPilot after a return without telemetry (e.g. it rebooted): ask for the streams again.

        Fire and forget (no ack wait on the I/O thread); repeated each second until telemetry flows.
        """
        if self.settings.autopilot != "ardupilot":
            return
        with self._lock:
            needed = (
                self._awaiting_fresh_command
                and not self._lost
                and self._returned_s is not None
                and (self._state_received_s is None or self._state_received_s <= self._returned_s)
            )
            target = self._vehicle.system_id
        if not needed or target is None:
            return
        interval_us = 1e6 / self.settings.telemetry_rate_hz
        for msg_id in _ARDUPILOT_STREAMS:
            self._send(
                self._conn.mav.command_long_encode(
                    target,
                    self.settings.target_component,
                    _MAV.MAV_CMD_SET_MESSAGE_INTERVAL,
                    0,
                    float(msg_id),
                    interval_us,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                )
            )

    def _stream_due(self, now_s: float) -> None:
        with self._send_lock:
            self._stream_due_send_locked(now_s)

    def _stream_due_send_locked(self, now_s: float) -> None:
        period_s = 1.0 / self.settings.stream_rate_hz
        with self._lock:
            streaming = self._stream_active or self._handshake_stream
            if not streaming or self._held is None or now_s < self._next_setpoint_s:
                return
            # Keep the schedule (no drift: the mean rate stays stream_rate_hz through a short stall, by
            # catching up one extra setpoint); after a longer stall, restart it rather than send a burst.
            self._next_setpoint_s += period_s
            if self._next_setpoint_s < now_s - period_s:
                self._next_setpoint_s = now_s + period_s
            if self._held_is_neutral:
                # Face where the vehicle faces (known once attitude telemetry arrives): a level setpoint at a
                # fixed yaw would turn a vehicle sitting on the ground, or one taken over in flight.
                self._held = self._neutral_setpoint_locked()
            setpoint = self._held
            stamp_ms = self._lockstep_stamp_ms if self.settings.lockstep else self._time_boot_ms(now_s)
        self._send_setpoint(setpoint, stamp_ms)

    def _watchdog(self, now_s: float) -> None:
        with self._cond:
            last = self._vehicle.last_heartbeat_s
            if last is None or self._lost or now_s - last <= self.settings.heartbeat_timeout_s:
                return
            self._lost = True
            self._lost_since_s = now_s
            # Nobody to command and nothing fresh to command with: stop, and forget the held command so that
            # nothing computed before the loss is sent after it.
            self._stream_active = False
            self._held = None
            self._held_input = None
            self._held_is_neutral = False
            self._state_nwu = None
            self._sample_clock.reset()  # what answers next may be a rebooted autopilot: a new clock
            self._cond.notify_all()
        self._log.error(
            "vehicle %s lost: no heartbeat for %.1f s; setpoint stream stopped",
            self._vehicle.system_id,
            now_s - last,
        )

    def _receive(self, timeout_s: float) -> None:
        conn = self._conn
        port = getattr(conn, "port", None)
        if self._tcp_address is not None and port is None:
            self._tcp_reconnect()
            self._stop.wait(timeout_s)
            return
        fd = port.fileno() if isinstance(port, socket.socket) else getattr(conn, "fd", None)
        if fd is None:
            self._stop.wait(min(timeout_s, 0.01))  # serial port without a file descriptor: poll
        else:
            readable, _, _ = select.select([fd], [], [], timeout_s)
            if not readable:
                return
        if isinstance(conn, mavutil.mavudp):
            self._receive_datagrams(conn)
        elif self._tcp_address is not None:
            self._receive_tcp(conn)
        else:
            data = conn.recv(4096)
            if data:
                self._ingest(bytes(data), datagram=False, address=None)

    def _receive_datagrams(self, conn: Any) -> None:
        for _ in range(256):  # bounded, so periodic sends stay on time under a flood
            try:
                data, address = conn.port.recvfrom(65535)
            except BlockingIOError:
                return
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED, errno.EINVAL):
                    return
                raise
            self._ingest(data, datagram=True, address=address)

    def _receive_tcp(self, conn: Any) -> None:
        try:
            data = conn.port.recv(65536)
        except BlockingIOError:
            return
        except OSError as exc:
            data = b""
            self._log.warning("TCP link error: %s", exc)
        if not data:
            self._log.warning("TCP link to %s:%d closed; reconnecting", *self._tcp_address)
            try:
                conn.port.close()
            finally:
                conn.port = None
                conn.fd = None
            return
        self._ingest(data, datagram=False, address=None)

    def _tcp_reconnect(self) -> None:
        now_s = time.monotonic()
        if self._tcp_down_since_s is not None and now_s - self._tcp_down_since_s < _TCP_RECONNECT_PERIOD_S:
            return
        self._tcp_down_since_s = now_s
        assert self._tcp_address is not None
        try:
            sock = socket.create_connection(self._tcp_address, timeout=1.0)
        except OSError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn.port = sock
        self._conn.fd = sock.fileno()
        self._tcp_down_since_s = None
        self._log.info("TCP link to %s:%d reconnected", *self._tcp_address)

    def _ingest(self, data: bytes, *, datagram: bool, address: Any) -> None:
        conn = self._conn
        messages = conn.mav.parse_buffer(data) or []
        if datagram and conn.mav.buf_len() > 0:
            # A datagram carries whole frames: a tail is garbage, and must not swallow the next datagram.
            self._reset_parser(conn.mav)
            with self._lock:
                self._counts["truncated"] += 1
        valid = False
        for msg in messages:
            if msg.get_type() != "BAD_DATA" and self._tlog is not None:
                self._tlog.write(msg.get_msgbuf(), DIRECTION_RECEIVED)
        with self._cond:
            for msg in messages:
                valid = self._handle_locked(msg) or valid
            self._cond.notify_all()
        if valid and address is not None and getattr(conn, "udp_server", False):
            # udpin answers every peer it heard from; only peers that sent valid MAVLink are peers.
            conn.clients.add(address)
            conn.clients_last_alive[address] = time.time()

    @staticmethod
    def _reset_parser(mav: Any) -> None:
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = _MAV.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def _handle_locked(self, msg: Any) -> bool:
        """Update state from one parsed message (lock held); True if it was a valid MAVLink message."""
        msg_type = msg.get_type()
        if msg_type == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if reason.startswith("Bad prefix"):
                self._counts["garbage"] += 1
            elif "CRC" in reason:
                self._counts["bad_crc"] += 1
            elif "signature" in reason:
                self._counts["bad_signature"] += 1
            else:
                self._counts["malformed"] += 1
            return False
        if msg_type.startswith("UNKNOWN_"):
            self._counts["unknown_messages"] += 1
            return True
        src_system, src_component = msg.get_srcSystem(), msg.get_srcComponent()
        if msg_type == "HEARTBEAT":
            self._handle_heartbeat_locked(msg, src_system, src_component)
            return True
        if self._vehicle.system_id is None or src_system != self._vehicle.system_id:
            return True
        self._counts["telemetry_received"] += 1
        now_s = time.monotonic()
        if msg_type == "LOCAL_POSITION_NED":
            state = frames.follower_state_nwu_from_local_position_ned(
                msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz
            )
            if np.all(np.isfinite(state)):
                self._state_nwu = state
                self._state_received_s = now_s
                self._state_stamp_ms = int(msg.time_boot_ms)
                self._sample_clock.add(self._state_stamp_ms / 1000.0, now_s)
                self._local_position_count += 1
            else:
                self._counts["malformed"] += 1
        elif msg_type == "ATTITUDE_QUATERNION":
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
            if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5:
                self._attitude_paper_rad = frames.paper_euler_from_quaternion_ned_frd(q)
        elif msg_type == "ATTITUDE":
            self._attitude_paper_rad = frames.paper_euler_from_ned_frd(msg.roll, msg.pitch, msg.yaw)
        elif msg_type == "COMMAND_ACK":
            if msg.target_system in (0, self.settings.source_system):
                self._ack_count += 1
                self._acks.append((self._ack_count, msg))
        elif msg_type == "PARAM_VALUE":
            if src_component == self.settings.target_component:
                self._param_count += 1
                self._params[str(msg.param_id)] = (
                    self._param_count,
                    float(msg.param_value),
                    int(msg.param_type),
                )
        elif msg_type == "STATUSTEXT":
            text = str(msg.text).rstrip("\x00")
            self._last_statustext = text
            level = (
                logging.ERROR
                if msg.severity <= 3
                else logging.WARNING
                if msg.severity == 4
                else logging.INFO
                if msg.severity <= 6
                else logging.DEBUG
            )
            self._log.log(level, "vehicle %d says: %s", src_system, text)
        return True

    def _handle_heartbeat_locked(self, msg: Any, src_system: int, src_component: int) -> None:
        v = self._vehicle
        if src_component != self.settings.target_component or msg.autopilot == _MAV.MAV_AUTOPILOT_INVALID:
            return
        if msg.type in _NOT_A_VEHICLE_TYPES:
            return
        if v.system_id is None:
            v.system_id = src_system
            self._log.info(
                "found autopilot: system %d, MAV_AUTOPILOT %d, MAV_TYPE %d",
                src_system,
                msg.autopilot,
                msg.type,
            )
        elif src_system != v.system_id:
            return
        now_s = time.monotonic()
        was_in_mode = self._in_control_mode_locked()
        v.autopilot_type = msg.autopilot
        v.mav_type = msg.type
        v.base_mode = msg.base_mode
        v.custom_mode = msg.custom_mode
        v.system_status = msg.system_status
        v.armed = bool(msg.base_mode & _MAV.MAV_MODE_FLAG_SAFETY_ARMED)
        v.mode_name = mavutil.mode_string_v10(msg)
        v.last_heartbeat_s = now_s
        v.heartbeats_received += 1
        self._counts["telemetry_received"] += 1
        in_mode = self._in_control_mode_locked()
        if self._lost:
            self._lost = False
            self._returned_s = now_s
            self._awaiting_fresh_command = True
            self._log.warning(
                "vehicle %d back after %.1f s (mode %s, %s); streaming waits for fresh telemetry and a new "
                "command",
                src_system,
                now_s - (self._lost_since_s or now_s),
                v.mode_name,
                "armed" if v.armed else "disarmed",
            )
            if self._engaged and not (in_mode and v.armed):
                self._needs_reengage = True
                self._log.warning(
                    "vehicle %d needs re-engage (%s)",
                    src_system,
                    "automatic" if self.settings.auto_reengage else "call reengage()",
                )
        elif self._engaged and was_in_mode and not in_mode and not self._override_logged:
            self._log.warning(
                "vehicle %d left %s for %s while the link was up (pilot/GCS/failsafe); "
                "the bridge does not take control back",
                src_system,
                _CONTROL_MODE_NAME[self.settings.autopilot],
                v.mode_name,
            )
            self._override_logged = True
        if in_mode:
            self._override_logged = False
        if self._needs_reengage and in_mode and v.armed:
            self._needs_reengage = False
