"""`MavlinkVehicleLink`: a follower's `agents.vehicle_link.VehicleLink` to a PX4 or ArduPilot multicopter.

What goes over the wire (MAVLink 2):

- out: HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER for component 191, else GCS); SET_ATTITUDE_TARGET
  (type_mask 7: attitude quaternion + normalized thrust, body rates ignored) streamed at ``stream_rate_hz``
  (realtime) or sent per tick (lockstep); COMMAND_LONG for DO_SET_MODE (176), COMPONENT_ARM_DISARM (400),
  SET_MESSAGE_INTERVAL (511); PARAM_REQUEST_READ / PARAM_SET.
- in: HEARTBEAT (mode, armed), LOCAL_POSITION_NED (the follower state), ATTITUDE_QUATERNION / ATTITUDE
  (status only), COMMAND_ACK, PARAM_VALUE, STATUSTEXT (logged). Anything malformed is counted and dropped.

This module is the link's state machine: the handshake, the setpoint stream, telemetry -> state, the watchdog
(lost vehicle) and re-engage. Around it: `bridge.settings` (settings, errors), `bridge.profiles` (what differs
between autopilots, as data), `bridge.transport` (connection, parsing, signing, .tlog), `bridge.microservices`
(commands and parameters), `bridge.handshake` (set-up, mode and arming steps), `bridge.telemetry` (what the
vehicle said). All frame and thrust conversions are in `bridge.frames`.

Threads: one I/O thread (receives, sends the periodic heartbeat and setpoint, watches the vehicle's heartbeat)
and the caller's thread (start / tick / command / close, which send directly under the transport's send lock
and wait on the link's condition variable for what the I/O thread receives).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from agents.errors import SwarmError, VehicleLost
from bridge import frames
from bridge._mavlink import mavutil
from bridge.handshake import VehicleSetup
from bridge.health import LinkHealth
from bridge.microservices import CommandClient, ParameterClient
from bridge.profiles import profile_for
from bridge.settings import (
    MAV_COMP_ID_ONBOARD_COMPUTER,
    CommandRejected,
    HandshakeTimeout,
    LinkConfigError,
    LinkSettings,
    LinkSetupError,
)
from bridge.stream import SetpointStream
from bridge.sync import LinkSync
from bridge.telemetry import Telemetry, VehicleView, moved_state, neutral_setpoint
from bridge.transport import MavlinkTransport

_LOG = logging.getLogger(__name__)

_MAV = mavutil.mavlink

# Lockstep: the stamped replies carry the state, so the PX4 onboard streams above 1 Hz, paced by the wall
# clock, are only parsing work (~150 messages per wall second, more than the run's own traffic): stopped on
# this link (SET_MESSAGE_INTERVAL -1, per link as in PX4; a GCS link keeps its own). HEARTBEAT stays.
_LOCKSTEP_QUIET_STREAMS = (
    _MAV.MAVLINK_MSG_ID_ATTITUDE, _MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, _MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    _MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, _MAV.MAVLINK_MSG_ID_GPS_RAW_INT, _MAV.MAVLINK_MSG_ID_SYS_STATUS,
    _MAV.MAVLINK_MSG_ID_ALTITUDE, _MAV.MAVLINK_MSG_ID_VFR_HUD, _MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET,
)

_HEARTBEAT_PERIOD_S = 1.0
_IO_MAX_WAIT_S = 0.1
_STREAM_REREQUEST_PERIOD_S = 1.0
_LOCKSTEP_RESEND_S = 0.5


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
        self._profile = profile_for(settings.autopilot)
        self._log = logger if logger is not None else _LOG
        self._sync = LinkSync()
        self._lock = self._sync.lock
        self._cond = self._sync.cond
        self._transport = MavlinkTransport(settings, self._log, self._sync.stop)
        self._vehicle = VehicleView(system_id=settings.target_system)
        self._telemetry = Telemetry()
        target = self._target_system
        self._commands = CommandClient(self._transport, self._sync, settings, target)
        self._params = ParameterClient(self._transport, self._sync, settings, self._profile, target)
        self._setup = VehicleSetup(
            settings, self._profile, self._sync, self._vehicle, self._commands, self._params, self._log,
            lambda: self._last_statustext,
        )
        self._stream = SetpointStream(settings, self._transport, self._lock)
        self._health = LinkHealth(self._log, self._profile.control_mode.name, settings.auto_reengage)
        self._io_thread: threading.Thread | None = None
        self._reengage_thread: threading.Thread | None = None
        self._closed = False
        self._started = False

        self._hover_thrust: float | None = settings.hover_thrust
        self._hover_thrust_source = "configuration" if settings.hover_thrust is not None else "unknown"
        self._tilt_compensation = bool(settings.angle_boost_compensation)
        self._acceleration = acceleration

        # We flew it: armed in the control mode by start() / reengage() (a return out of it needs re-engage).
        self._engaged = False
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
        mode = self._profile.control_mode
        deadline = time.monotonic() + timeout_s
        if not self._transport.is_open:  # a start() that failed after connecting may be retried on the socket
            self._open(deadline)
        self._started = True
        try:
            self._setup.wait_heartbeat(deadline, lambda: self._transport.counters()["bad_signature"])
            self._setup.request_streams(deadline)
            self._setup.ensure_required_params(deadline)
            hover = self._setup.read_hover_thrust(deadline)
            if hover is not None:
                with self._lock:
                    self._hover_thrust, self._hover_thrust_source = hover
            if s.lockstep:
                self._setup.set_message_intervals(_LOCKSTEP_QUIET_STREAMS, -1.0, deadline)
            self._tilt_compensation = self._setup.tilt_compensation(deadline)
            self._begin_handshake_stream()
            self._wait_stream_and_telemetry(deadline)
            self._setup.set_mode(mode, deadline, step=f"set mode {mode.name}")
            self._setup.arm(deadline)
            with self._lock:
                self._engaged = True
                self._stream.handshake = False
        except BaseException:
            with self._lock:
                self._stream.stop_locked()
            raise
        self._log.info(
            "vehicle %s engaged: %s, armed, hover thrust %.3f (%s)%s",
            self._vehicle.system_id, mode.name, self._hover_thrust, self._hover_thrust_source,
            ", thrust tilt-compensated" if self._tilt_compensation else "",
        )

    def tick(self, t_s: float) -> None:
        """Realtime: bookkeeping only. Lockstep: send the held setpoint stamped round(t_s * 1000) ms and wait
        for LOCAL_POSITION_NED stamped the same (the vehicle has then simulated up to t_s); raises VehicleLost
        after ``lockstep_timeout_s``."""
        if not self.settings.lockstep:
            return
        stamp_ms = round(t_s * 1000.0)
        telemetry, stream = self._telemetry, self._stream
        with self._lock:
            if stamp_ms < stream.lockstep_stamp_ms:
                raise ValueError(f"lockstep time went back: {stamp_ms} ms < {stream.lockstep_stamp_ms} ms")
            stream.lockstep_stamp_ms = stamp_ms
            count_before = telemetry.local_position_count
            setpoint = stream.held if stream.held is not None else self._neutral_setpoint_locked()
        deadline = time.monotonic() + self.settings.lockstep_timeout_s

        def arrived() -> bool:
            return telemetry.local_position_count > count_before and telemetry.stamp_ms == stamp_ms

        while True:
            # Resending the same stamp is safe: a vehicle already at that time only re-latches and answers.
            stream.send(setpoint, stamp_ms, self._vehicle.system_id)
            if self._sync.wait_until(arrived, min(deadline, time.monotonic() + _LOCKSTEP_RESEND_S)):
                return
            if time.monotonic() >= deadline:
                with self._lock:
                    seen = telemetry.stamp_ms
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
        s = self.settings
        with self._lock:
            if self._telemetry.state_nwu is None or self._health.lost:
                return None
            if s.lockstep:
                return self._telemetry.state_nwu.copy()
            found = self._telemetry.realtime_state(
                time.monotonic(), at_s, max_age_s=s.state_max_age_s, align=s.align_state
            )
            held = self._stream.held_input
        if found is None or isinstance(found, np.ndarray):
            return found
        # The model's acceleration under the command flown since the sample: outside the lock (follower code).
        return moved_state(found, held, self._acceleration)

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
            raise LinkSetupError("command", "hover thrust unknown: call start() first or configure hover_thrust")
        setpoint = frames.setpoint_from_paper_input(
            u, mass_kg=s.mass_kg, gravity_mps2=s.gravity_mps2, hover_thrust_normalized=hover,
            tilt_compensation=self._tilt_compensation,
        )
        with self._transport.send_lock:
            now_s = time.monotonic()
            with self._lock:
                if not self._health.accept_command(self._telemetry, self._vehicle.system_id):
                    self._counts["commands_dropped"] += 1
                    return
                self._stream.hold_locked(setpoint, u, now_s, stream=self._started and not s.lockstep)
                if setpoint.thrust_clipped:
                    self._counts["thrust_clips"] += 1
                stamp_ms = self._stream.stamp_ms(now_s)
                target = self._vehicle.system_id if self._started else None
                worker = self._reengage_thread
                want_reengage = self._health.want_auto_reengage(now_s, worker is not None and worker.is_alive())
            self._stream.send(setpoint, stamp_ms, target)
        if want_reengage:
            thread = threading.Thread(target=self._reengage_worker, name="mavlink-reengage", daemon=True)
            with self._lock:
                self._reengage_thread = thread
            thread.start()

    def reengage(self, timeout_s: float) -> None:
        """Put the vehicle back under control (mode + arm) after a lost link, streaming the held command.

        Needs a command() accepted after the vehicle came back. Raises like start().
        """
        with self._lock:
            health = self._health
            if self._stream.held is None or health.awaiting_fresh_command or health.lost:
                raise LinkSetupError("re-engage", "needs the vehicle back, fresh telemetry and a new command()")
            if self.settings.lockstep:
                self._stream.handshake = True
        mode = self._profile.control_mode
        deadline = time.monotonic() + timeout_s
        try:
            self._sync.pause(min(deadline - time.monotonic(), self.settings.pre_stream_s))
            self._setup.set_mode(mode, deadline, step=f"re-engage: set mode {mode.name}")
            self._setup.arm(deadline)
            with self._lock:
                self._health.needs_reengage = False
                self._engaged = True
            self._log.warning("vehicle %s re-engaged after a lost link", self._vehicle.system_id)
        finally:
            with self._lock:
                self._stream.handshake = False

    def status(self) -> dict[str, Any]:
        """Health and counters: connected, lost, engaged, needs_reengage, mode, armed, counters (see docs)."""
        now_s = time.monotonic()
        transport = self._transport.counters()
        with self._lock:
            v, telemetry, health = self._vehicle, self._telemetry, self._health
            in_mode = v.in_mode(self._profile.control_mode)
            return {
                "connected": v.last_heartbeat_s is not None and not health.lost,
                "lost": health.lost,
                "engaged": self._engaged and in_mode and v.armed and not health.lost,
                "needs_reengage": health.needs_reengage,
                "awaiting_fresh_command": health.awaiting_fresh_command,
                "mode": v.mode_name,
                "in_control_mode": in_mode,
                "armed": v.armed,
                "autopilot": self.settings.autopilot,
                "target_system": v.system_id,
                "hover_thrust": self._hover_thrust,
                "hover_thrust_source": self._hover_thrust_source,
                "tilt_compensation": self._tilt_compensation,
                "lockstep": self.settings.lockstep,
                "sim_time_ms": telemetry.stamp_ms if self.settings.lockstep else None,
                "heartbeat_age_s": None if v.last_heartbeat_s is None else now_s - v.last_heartbeat_s,
                "state_age_s": None if telemetry.received_s is None else now_s - telemetry.received_s,
                "attitude_paper_rad": telemetry.attitude_paper_rad,
                "streaming": self._stream.streaming,
                "signing": self.settings.signing_key_path is not None,
                "setpoints_sent": self._stream.sent,
                "telemetry_received": self._counts["telemetry_received"],
                "local_position_received": telemetry.local_position_count,
                "heartbeats_received": v.heartbeats_received,
                "garbage": transport["garbage"],
                "bad_crc": transport["bad_crc"],
                "bad_signature": transport["bad_signature"],
                "malformed": transport["malformed"] + self._counts["malformed"],
                "truncated": transport["truncated"],
                "unknown_messages": transport["unknown_messages"],
                "thrust_clips": self._counts["thrust_clips"],
                "commands_dropped": self._counts["commands_dropped"],
                "send_errors": transport["send_errors"],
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
            self._stream.stop_locked()
            armed = self._vehicle.armed
        if self.settings.disarm_on_close and armed and self._transport.is_open:
            try:
                self._setup.disarm(time.monotonic() + self.settings.command_timeout_s * 2)
            except SwarmError as exc:
                self._log.warning("disarm on close failed: %s", exc)
        self._sync.stop.set()
        if self._io_thread is not None:
            self._io_thread.join(timeout=2.0)
        if self._reengage_thread is not None and self._reengage_thread is not threading.current_thread():
            self._reengage_thread.join(timeout=2.0)
        self._transport.close()

    def __enter__(self) -> MavlinkVehicleLink:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ---------------------------------------------------------------------------------------- start() steps

    def _open(self, deadline: float) -> None:
        self._transport.open(deadline)
        self._stream.set_origin(time.monotonic())
        self._io_thread = threading.Thread(target=self._io_loop, name="mavlink-io", daemon=True)
        self._io_thread.start()

    def _begin_handshake_stream(self) -> None:
        with self._lock:
            self._stream.begin_locked(time.monotonic(), self._neutral_setpoint_locked())

    def _wait_stream_and_telemetry(self, deadline: float) -> None:
        s = self.settings
        stream_start_s = time.monotonic()
        with self._lock:
            sent_before = self._stream.sent
        min_setpoints = max(1, int(s.pre_stream_s * s.stream_rate_hz * 0.8))

        def ready() -> bool:
            return (
                self._telemetry.state_nwu is not None
                and self._stream.sent - sent_before >= min_setpoints
                and time.monotonic() - stream_start_s >= s.pre_stream_s
            )

        if not self._sync.wait_until(ready, deadline):
            with self._lock:
                no_state = self._telemetry.state_nwu is None
            if no_state:
                raise HandshakeTimeout("telemetry", "no LOCAL_POSITION_NED from the vehicle (no position estimate?)")
            raise HandshakeTimeout("stream setpoints", f"start timeout before {s.pre_stream_s} s of stream")

    # ----------------------------------------------------------------------------------------- re-engage

    def _reengage_worker(self) -> None:
        try:
            self.reengage(timeout_s=max(10.0, 3 * self.settings.mode_confirm_timeout_s))
        except SwarmError as exc:
            self._log.error("automatic re-engage failed (will retry on a later command): %s", exc)

    # -------------------------------------------------------------------------------------------- helpers

    def _target_system(self) -> int:
        return self._vehicle.system_id or 0

    def _neutral_setpoint_locked(self) -> frames.AttitudeThrustSetpoint:
        return neutral_setpoint(self._hover_thrust, self._telemetry.attitude_paper_rad)

    def _send_heartbeat(self) -> None:
        mav_type = (
            _MAV.MAV_TYPE_ONBOARD_CONTROLLER
            if self.settings.source_component == MAV_COMP_ID_ONBOARD_COMPUTER
            else _MAV.MAV_TYPE_GCS
        )
        self._transport.send(
            self._transport.mav.heartbeat_encode(mav_type, _MAV.MAV_AUTOPILOT_INVALID, 0, 0, _MAV.MAV_STATE_ACTIVE)
        )

    # ------------------------------------------------------------------------------------------ I/O thread

    def _io_loop(self) -> None:
        next_heartbeat_s = next_stream_request_s = time.monotonic()
        while not self._sync.stop.is_set():
            try:
                now_s = time.monotonic()
                wake_s = min(next_heartbeat_s, now_s + _IO_MAX_WAIT_S)
                with self._lock:
                    if self._stream.streaming:
                        wake_s = min(wake_s, self._stream.next_s)
                messages = self._transport.poll(max(0.0, wake_s - now_s))
                if messages:
                    self._handle(messages)
                now_s = time.monotonic()
                if now_s >= next_heartbeat_s:
                    self._send_heartbeat()
                    next_heartbeat_s = now_s + _HEARTBEAT_PERIOD_S
                self._transport.save_signing_timestamp_if_due(now_s)
                self._watchdog(now_s)
                if now_s >= next_stream_request_s:
                    self._rerequest_streams_if_needed()
                    next_stream_request_s = now_s + _STREAM_REREQUEST_PERIOD_S
                self._stream_due(now_s)
            except Exception:  # the link must outlive any one bad input or transient socket error
                with self._lock:
                    self._counts["io_errors"] += 1
                    first = self._counts["io_errors"] == 1
                if first:
                    self._log.exception("MAVLink I/O error (further ones are only counted)")
                self._sync.pause(0.05)

    def _rerequest_streams_if_needed(self) -> None:
        """An autopilot that streams only when asked, back without telemetry (e.g. rebooted): ask again.

        Fire and forget (no ack wait on the I/O thread); repeated each second until telemetry flows.
        """
        if not self._profile.requested_streams:
            return
        with self._lock:
            needed = self._health.wants_streams(self._telemetry)
            target = self._vehicle.system_id
        if not needed or target is None:
            return
        interval_us = 1e6 / self.settings.telemetry_rate_hz
        for msg_id in self._profile.requested_streams:
            self._commands.fire(_MAV.MAV_CMD_SET_MESSAGE_INTERVAL, [float(msg_id), interval_us])

    def _stream_due(self, now_s: float) -> None:
        with self._transport.send_lock:  # held across choosing and sending: a newer command cannot overtake
            with self._lock:
                due = self._stream.due_locked(now_s, self._neutral_setpoint_locked)
                target = self._vehicle.system_id
            if due is not None:
                self._stream.send(*due, target)

    def _watchdog(self, now_s: float) -> None:
        with self._cond:
            last = self._vehicle.last_heartbeat_s
            if not self._health.check_timeout(last, now_s, self.settings.heartbeat_timeout_s):
                return
            assert last is not None
            # Nobody to command and nothing fresh to command with: stop, and forget the held command so that
            # nothing computed before the loss is sent after it.
            self._stream.forget_locked()
            self._telemetry.forget()
            self._cond.notify_all()
        self._log.error(
            "vehicle %s lost: no heartbeat for %.1f s; setpoint stream stopped", self._vehicle.system_id, now_s - last
        )

    def _handle(self, messages: list[Any]) -> None:
        with self._cond:
            for msg in messages:
                self._handle_locked(msg)
            self._cond.notify_all()

    def _handle_locked(self, msg: Any) -> None:
        """Update state from one valid parsed message (lock held)."""
        msg_type = msg.get_type()
        src_system, src_component = msg.get_srcSystem(), msg.get_srcComponent()
        if msg_type == "HEARTBEAT":
            if self._vehicle.is_autopilot_heartbeat(msg, src_system, src_component, self.settings.target_component):
                self._handle_heartbeat_locked(msg, src_system)
            return
        if self._vehicle.system_id is None or src_system != self._vehicle.system_id:
            return
        self._counts["telemetry_received"] += 1
        if msg_type == "LOCAL_POSITION_NED":
            if not self._telemetry.on_local_position(msg, time.monotonic()):
                self._counts["malformed"] += 1
        elif msg_type == "ATTITUDE_QUATERNION":
            self._telemetry.on_attitude_quaternion(msg)
        elif msg_type == "ATTITUDE":
            self._telemetry.on_attitude(msg)
        elif msg_type == "COMMAND_ACK":
            self._commands.on_ack_locked(msg)
        elif msg_type == "PARAM_VALUE":
            self._params.on_value_locked(msg, src_component)
        elif msg_type == "STATUSTEXT":
            self._handle_statustext_locked(msg, src_system)

    def _handle_statustext_locked(self, msg: Any, src_system: int) -> None:
        text = str(msg.text).rstrip("\x00")
        self._last_statustext = text
        if msg.severity <= 3:
            level = logging.ERROR
        elif msg.severity == 4:
            level = logging.WARNING
        else:
            level = logging.INFO if msg.severity <= 6 else logging.DEBUG
        self._log.log(level, "vehicle %d says: %s", src_system, text)

    def _handle_heartbeat_locked(self, msg: Any, src_system: int) -> None:
        v = self._vehicle
        if v.system_id is None:
            v.system_id = src_system
            self._log.info(
                "found autopilot: system %d, MAV_AUTOPILOT %d, MAV_TYPE %d", src_system, msg.autopilot, msg.type
            )
        now_s = time.monotonic()
        control_mode = self._profile.control_mode
        was_in_mode = v.in_mode(control_mode)
        v.update(msg, now_s)
        self._counts["telemetry_received"] += 1
        self._health.on_heartbeat(v, was_in_mode, v.in_mode(control_mode), self._engaged, now_s)

__all__ = [
    "CommandRejected",
    "HandshakeTimeout",
    "LinkConfigError",
    "LinkSettings",
    "LinkSetupError",
    "MavlinkVehicleLink",
]
