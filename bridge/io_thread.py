"""The link's I/O thread: receive and dispatch, our heartbeat, the setpoint stream, the watchdog, the envelope.

It never waits for an answer (it is the one that receives them): anything that needs one, such as handing the
vehicle to the autopilot's hold after a breach of the safety envelope, is handed to the link (``on_breach``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from bridge import frames
from bridge._mavlink import mavutil
from bridge.parts import LinkParts
from bridge.settings import MAV_COMP_ID_ONBOARD_COMPUTER

_MAV = mavutil.mavlink
_HEARTBEAT_PERIOD_S = 1.0
_IO_MAX_WAIT_S = 0.1
_STREAM_REREQUEST_PERIOD_S = 1.0


class LinkIO:
    """The I/O thread of one link."""

    def __init__(
        self,
        parts: LinkParts,
        neutral_locked: Callable[[], frames.AttitudeThrustSetpoint],
        on_breach: Callable[[str], None],
    ) -> None:
        """``neutral_locked()``: the level hover setpoint now (lock held); ``on_breach(reason)``: called (lock not
        held) once the envelope is breached and the stream stopped."""
        self._p = parts
        self._neutral_locked = neutral_locked
        self._on_breach = on_breach
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the thread (daemon: a forgotten close() must not keep the process alive)."""
        self._thread = threading.Thread(target=self._run, name="mavlink-io", daemon=True)
        self._thread.start()

    def join(self, timeout_s: float) -> None:
        """Wait for the thread to end after the link's stop flag was set."""
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def _run(self) -> None:
        p = self._p
        next_heartbeat_s = next_stream_request_s = time.monotonic()
        while not p.sync.stop.is_set():
            try:
                now_s = time.monotonic()
                wake_s = min(next_heartbeat_s, now_s + _IO_MAX_WAIT_S)
                with p.sync.lock:
                    if p.stream.streaming:
                        wake_s = min(wake_s, p.stream.next_s)
                messages = p.transport.poll(max(0.0, wake_s - now_s))
                if messages:
                    self._handle(messages)
                now_s = time.monotonic()
                if now_s >= next_heartbeat_s:
                    self._send_heartbeat()
                    next_heartbeat_s = now_s + _HEARTBEAT_PERIOD_S
                p.transport.save_signing_timestamp_if_due(now_s)
                self._watchdog(now_s)
                if now_s >= next_stream_request_s:
                    self._rerequest_streams_if_needed()
                    next_stream_request_s = now_s + _STREAM_REREQUEST_PERIOD_S
                self._stream_due(now_s)
            except Exception:  # the link must outlive any one bad input or transient socket error
                with p.sync.lock:
                    p.counts["io_errors"] += 1
                    first = p.counts["io_errors"] == 1
                if first:
                    p.log.exception("MAVLink I/O error (further ones are only counted)")
                p.sync.pause(0.05)

    def _send_heartbeat(self) -> None:
        p = self._p
        mav_type = (
            _MAV.MAV_TYPE_ONBOARD_CONTROLLER
            if p.settings.source_component == MAV_COMP_ID_ONBOARD_COMPUTER
            else _MAV.MAV_TYPE_GCS
        )
        p.transport.send(
            p.transport.mav.heartbeat_encode(mav_type, _MAV.MAV_AUTOPILOT_INVALID, 0, 0, _MAV.MAV_STATE_ACTIVE)
        )

    def _rerequest_streams_if_needed(self) -> None:
        """An autopilot that streams only when asked, back without telemetry (e.g. rebooted): ask again.

        Fire and forget (no ack wait on the I/O thread); repeated each second until telemetry flows.
        """
        p = self._p
        if not p.profile.requested_streams:
            return
        with p.sync.lock:
            needed = p.health.wants_streams(p.telemetry) and p.vehicle.system_id is not None
        if needed:
            interval_us = 1e6 / p.settings.telemetry_rate_hz
            for msg_id in p.profile.requested_streams:
                p.commands.fire(_MAV.MAV_CMD_SET_MESSAGE_INTERVAL, [float(msg_id), interval_us])

    def _stream_due(self, now_s: float) -> None:
        p = self._p
        with p.transport.send_lock:  # held across choosing and sending: a newer command cannot overtake
            with p.sync.lock:
                due = p.stream.due_locked(now_s, self._neutral_locked)
                target = p.vehicle.system_id
            if due is not None:
                p.stream.send(*due, target)

    def _watchdog(self, now_s: float) -> None:
        p = self._p
        with p.sync.cond:
            last = p.vehicle.last_heartbeat_s
            if last is None or not p.health.check_timeout(last, now_s, p.settings.heartbeat_timeout_s):
                return
            # Nobody to command and nothing fresh to command with: stop, and forget the held command so that
            # nothing computed before the loss is sent after it.
            p.stream.forget_locked()
            p.telemetry.forget()
            p.sync.cond.notify_all()
        p.log.error("vehicle %s lost: no heartbeat for %.1f s; setpoint stream stopped", p.vehicle.system_id,
                    now_s - last)

    def _handle(self, messages: list[Any]) -> None:
        p = self._p
        with p.sync.cond:
            breach = None
            for msg in messages:
                breach = self._handle_locked(msg) or breach
            p.sync.cond.notify_all()
        if breach is not None:
            self._on_breach(breach)

    def _handle_locked(self, msg: Any) -> str | None:
        """Update state from one valid message (lock held); a breach of the envelope it revealed, if any."""
        p = self._p
        msg_type = msg.get_type()
        src_system, src_component = msg.get_srcSystem(), msg.get_srcComponent()
        if msg_type == "HEARTBEAT":
            if p.vehicle.is_autopilot_heartbeat(msg, src_system, src_component, p.settings.target_component):
                change = p.vehicle.identity_change(msg)
                if change is None:
                    self._handle_heartbeat_locked(msg, src_system)
                else:
                    # Not taken as our vehicle's: if only such heartbeats come, the vehicle is lost and the
                    # setpoint stream stops (the autopilot's own failsafe takes over).
                    p.counts["identity_changed"] += 1
                    if p.counts["identity_changed"] in (1, 10, 100, 1000):
                        p.log.error("a heartbeat of system %d says another vehicle (%s): ignored (%d so far); "
                                    "without our vehicle's own the link declares it lost", src_system, change,
                                    p.counts["identity_changed"])
            return None
        if p.vehicle.system_id is None or src_system != p.vehicle.system_id:
            return None
        p.counts["telemetry_received"] += 1
        if msg_type == "LOCAL_POSITION_NED":
            if not p.telemetry.on_local_position(msg, time.monotonic()):
                p.counts["malformed"] += 1
            return self._check_envelope_locked()
        if msg_type == "GPS_GLOBAL_ORIGIN":
            p.telemetry.on_global_origin(msg)
            return None
        if msg_type == "ATTITUDE_QUATERNION":
            p.telemetry.on_attitude_quaternion(msg)
            return self._check_envelope_locked()
        if msg_type == "ATTITUDE":
            p.telemetry.on_attitude(msg)
            return self._check_envelope_locked()
        if msg_type == "COMMAND_ACK":
            p.commands.on_ack_locked(msg)
        elif msg_type == "PARAM_VALUE":
            p.params.on_value_locked(msg, src_component)
        elif msg_type == "STATUSTEXT":
            self._handle_statustext_locked(msg, src_system)
        return None

    def _check_envelope_locked(self) -> str | None:
        p = self._p
        health = p.health
        if not health.engaged or health.breach is not None or health.lost:
            return None
        if not (p.vehicle.armed and p.vehicle.in_mode(p.profile.control_mode)):
            return None  # the autopilot flies it (a failsafe, a pilot): taking it to a hold would fight it
        state = p.telemetry.state_nwu
        reason = p.envelope.breach(
            None if state is None else state[:3], health.origin_nwu_m, p.telemetry.attitude_paper_rad
        )
        if reason is None:
            return None
        health.on_breach(reason)
        p.stream.forget_locked()  # no setpoint after a breach (lockstep ticks send the level hover only)
        return reason

    def _handle_statustext_locked(self, msg: Any, src_system: int) -> None:
        text = str(msg.text).rstrip("\x00")
        self._p.vehicle.last_statustext = text
        if msg.severity <= 3:
            level = logging.ERROR
        elif msg.severity == 4:
            level = logging.WARNING
        else:
            level = logging.INFO if msg.severity <= 6 else logging.DEBUG
        self._p.log.log(level, "vehicle %d says: %s", src_system, text)

    def _handle_heartbeat_locked(self, msg: Any, src_system: int) -> None:
        p = self._p
        v = p.vehicle
        if v.system_id is None:
            v.system_id = src_system
            p.log.info("found autopilot: system %d, MAV_AUTOPILOT %d, MAV_TYPE %d", src_system, msg.autopilot,
                       msg.type)
        now_s = time.monotonic()
        control_mode = p.profile.control_mode
        was_in_mode = v.in_mode(control_mode)
        v.update(msg, now_s)
        p.counts["telemetry_received"] += 1
        p.health.on_heartbeat(v, was_in_mode, v.in_mode(control_mode), now_s)


__all__ = ["LinkIO"]
