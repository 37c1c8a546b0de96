"""The steps that set a vehicle up and change what it does: find it, configure it, select a mode, arm it.

Each step reads the autopilot's `AutopilotProfile` (no branches on its name), runs on the caller's thread, and
raises `HandshakeTimeout` (naming the step) for silence, `CommandRejected` / `LinkSetupError` for a refusal.
The order they run in, and when, is `bridge.link`'s.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

import numpy as np

from agents.errors import SwarmError
from bridge import frames
from bridge._mavlink import mavutil
from bridge.microservices import CommandClient, ParameterClient
from bridge.profiles import AutopilotProfile, FlightMode
from bridge.settings import CommandRejected, HandshakeTimeout, LinkSettings, LinkSetupError, result_name
from bridge.sync import LinkSync
from bridge.telemetry import Telemetry, VehicleView

_MAV = mavutil.mavlink
_ARM_RETRY_S = 1.0  # pre-arm checks fail for a while after boot (EKF settling): ask again this often


class VehicleSetup:
    """Set-up, mode and arming steps against one vehicle."""

    def __init__(
        self,
        settings: LinkSettings,
        profile: AutopilotProfile,
        sync: LinkSync,
        vehicle: VehicleView,
        commands: CommandClient,
        params: ParameterClient,
        log: logging.Logger,
        last_statustext: Callable[[], str | None],
    ) -> None:
        """``vehicle`` is read under ``sync.lock``; ``last_statustext()`` goes into refusals' messages."""
        self._settings = settings
        self._profile = profile
        self._sync = sync
        self._vehicle = vehicle
        self._commands = commands
        self._params = params
        self._log = log
        self._last_statustext = last_statustext

    def wait_heartbeat(self, deadline: float, bad_signatures: Callable[[], int]) -> None:
        """Wait for the autopilot's heartbeat and check it is the configured autopilot."""
        s = self._settings
        if not self._sync.wait_until(lambda: self._vehicle.last_heartbeat_s is not None, deadline):
            bad_sig = bad_signatures()
            hint = f" ({bad_sig} frames with a bad or missing signature were dropped)" if bad_sig else ""
            raise HandshakeTimeout(
                "heartbeat", f"no autopilot heartbeat (component {s.target_component}) on {s.url}{hint}"
            )
        with self._sync.lock:
            autopilot_type = self._vehicle.autopilot_type
        expected = self._profile.mav_autopilot
        if autopilot_type != expected:
            raise LinkSetupError(
                "heartbeat",
                f"configured autopilot '{s.autopilot}' (MAV_AUTOPILOT {expected}) but the vehicle reports "
                f"MAV_AUTOPILOT {autopilot_type}; mode numbers and thrust semantics would be wrong",
            )

    def request_streams(self, deadline: float) -> None:
        """Ask for the profile's streams at ``telemetry_rate_hz`` (an autopilot that sends nothing unasked)."""
        if self._profile.requested_streams:
            self.set_message_intervals(
                self._profile.requested_streams, 1e6 / self._settings.telemetry_rate_hz, deadline
            )

    def set_message_intervals(self, msg_ids: Sequence[int], interval_us: float, deadline: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for each message (-1: stop it); a refusal is logged, not fatal."""
        for msg_id in msg_ids:
            result = self._commands.send(
                _MAV.MAV_CMD_SET_MESSAGE_INTERVAL,
                [float(msg_id), interval_us],
                step=f"SET_MESSAGE_INTERVAL {msg_id}",
                deadline=deadline,
            )
            if result != _MAV.MAV_RESULT_ACCEPTED:
                self._log.warning("SET_MESSAGE_INTERVAL(%d) answered %s", msg_id, result_name(result))

    def common_frame_offset(self, telemetry: Telemetry, common: tuple[float, float, float],
                            deadline: float) -> np.ndarray:
        """Where the vehicle's local origin lies in the common frame (NED, m): its GPS_GLOBAL_ORIGIN (asked for
        with MAV_CMD_REQUEST_MESSAGE, once a second) against ``common``. HandshakeTimeout if it never comes (no
        EKF origin yet: no GPS fix, or SET_GPS_GLOBAL_ORIGIN never sent)."""
        while True:
            with self._sync.lock:
                origin = telemetry.global_origin
            if origin is not None:
                return frames.ned_offset_m(origin, common)
            if time.monotonic() >= deadline:
                raise HandshakeTimeout("origin", "no GPS_GLOBAL_ORIGIN from the vehicle: it has no EKF origin (no "
                                                 "GPS fix yet?); [vehicles] origin needs one to place it")
            self._commands.send(_MAV.MAV_CMD_REQUEST_MESSAGE, [float(_MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)],
                                step="request GPS_GLOBAL_ORIGIN", deadline=deadline)
            self._sync.wait_until(lambda: telemetry.global_origin is not None, min(deadline, time.monotonic() + 1.0))

    def ensure_required_params(self, deadline: float) -> None:
        """Check the profile's required parameter bits and set the missing ones (confirmed by PARAM_VALUE)."""
        for required in self._profile.required_param_bits:
            value = self._params.read(required.name, deadline)
            if value is None:
                raise HandshakeTimeout(
                    f"read {required.name}", f"no PARAM_VALUE; cannot know whether it has {required.meaning}"
                )
            current = round(value)
            if current & required.bits == required.bits:
                continue
            wanted = current | required.bits
            self._log.warning(
                "%s=%d lacks %d (%s); setting it to %d", required.name, current, required.bits, required.meaning,
                wanted,
            )
            if not self._params.set(required.name, wanted, required.param_type, deadline):
                raise HandshakeTimeout(
                    f"set {required.name}", f"no PARAM_VALUE confirming {required.name}={wanted}"
                )

    def read_hover_thrust(self, deadline: float) -> tuple[float, str] | None:
        """The vehicle's hover thrust and the parameter it came from; None (with a warning) if it did not
        answer and ``hover_thrust`` is configured. Raises if neither, or for an implausible value."""
        s = self._settings
        name = self._profile.hover_thrust_param
        value = self._params.read(name, deadline)
        if value is None:
            if s.hover_thrust is None:
                raise HandshakeTimeout(f"read {name}", "no PARAM_VALUE and no hover_thrust configured")
            self._log.warning("%s not answered; using configured hover_thrust %.3f", name, s.hover_thrust)
            return None
        if not 0.05 <= value <= 0.95:
            raise LinkSetupError(f"read {name}", f"implausible hover thrust {value!r} (expected 0.05..0.95)")
        if s.hover_thrust is not None and abs(value - s.hover_thrust) > 0.05:
            self._log.warning(
                "vehicle %s = %.3f differs from configured hover_thrust %.3f; using the vehicle's",
                name, value, s.hover_thrust,
            )
        return value, name

    def tilt_compensation(self, deadline: float) -> bool:
        """Whether to pre-divide thrust by the autopilot's 1/cos(tilt) boost: the setting, else the profile's
        boost parameter (read; unanswered = the autopilot's default, on)."""
        if self._settings.angle_boost_compensation is not None:
            return self._settings.angle_boost_compensation
        name = self._profile.angle_boost_param
        if name is None:
            return False
        value = self._params.read(name, deadline)
        if value is None:
            self._log.warning("%s not answered; assuming the autopilot's default (enabled)", name)
            return True
        return value != 0.0

    def set_mode(self, mode: FlightMode, deadline: float, *, step: str) -> None:
        """DO_SET_MODE to ``mode`` (unless the heartbeat already shows it); ACCEPTED, then the heartbeat."""
        with self._sync.lock:
            if self._vehicle.in_mode(mode):
                return
            armed = self._vehicle.armed
        # param1 = base mode: custom mode enabled, plus SAFETY_ARMED when armed (as MAVSDK sends it).
        base_mode = _MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (_MAV.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        result = self._commands.send(
            _MAV.MAV_CMD_DO_SET_MODE,
            [float(base_mode), float(mode.main_mode), float(mode.sub_mode)],
            step=step,
            deadline=deadline,
        )
        if result != _MAV.MAV_RESULT_ACCEPTED:
            raise CommandRejected(step, result, self._last_statustext())
        confirm_by = min(deadline, time.monotonic() + self._settings.mode_confirm_timeout_s)
        if not self._sync.wait_until(lambda: self._vehicle.in_mode(mode), confirm_by):
            raise HandshakeTimeout(f"confirm {step}", f"heartbeat still shows {self._vehicle.mode_name}")

    def arm(self, deadline: float, *, step: str = "arm") -> None:
        """COMPONENT_ARM_DISARM(1) unless armed; refusals retried every second until ``deadline``."""
        while True:
            with self._sync.lock:
                if self._vehicle.armed:
                    return
            result = self._commands.send(_MAV.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], step=step, deadline=deadline)
            if result == _MAV.MAV_RESULT_ACCEPTED:
                confirm_by = min(deadline, time.monotonic() + self._settings.mode_confirm_timeout_s)
                if self._sync.wait_until(lambda: self._vehicle.armed, confirm_by):
                    return
                raise HandshakeTimeout(
                    "confirm armed" if step == "arm" else f"confirm {step}",
                    "ACCEPTED but the heartbeat does not show armed",
                )
            if result == _MAV.MAV_RESULT_UNSUPPORTED or time.monotonic() + _ARM_RETRY_S >= deadline:
                raise CommandRejected(step, result, self._last_statustext())
            self._log.info("arming answered %s (%s); retrying", result_name(result), self._last_statustext())
            self._sync.pause(_ARM_RETRY_S)

    def refuse_armed_elsewhere(self, step: str, *, may_take: bool) -> None:
        """LinkSetupError if the vehicle is armed outside the control mode (a pilot, or the autopilot's failsafe
        after a follower stopped, flies it) and ``may_take`` is False."""
        mode = self._profile.control_mode
        with self._sync.lock:
            v = self._vehicle
            flown_elsewhere = v.armed and not v.in_mode(mode)
            system, mode_name = v.system_id, v.mode_name
        if flown_elsewhere and not may_take:
            raise LinkSetupError(
                step,
                f"vehicle {system} is armed in {mode_name}, not {mode.name}: a pilot or the autopilot (a failsafe, "
                "e.g. after a follower stopped) is flying it; refusing to take it (take_armed_vehicle=True "
                "takes an armed vehicle)",
            )

    def hold(self, deadline: float) -> str | None:
        """Hand the vehicle to the autopilot's own hold: the profile's hold modes in turn; the one taken, or None."""
        for mode in self._profile.hold_modes:
            try:
                self.set_mode(mode, deadline, step=f"hold: set mode {mode.name}")
            except SwarmError as exc:
                self._log.error("hold mode %s not taken: %s", mode.name, exc)
                continue
            return mode.name
        return None

    def disarm(self, deadline: float) -> int:
        """COMPONENT_ARM_DISARM(0), never forced (PX4 refuses it in flight); the MAV_RESULT."""
        return self._commands.send(_MAV.MAV_CMD_COMPONENT_ARM_DISARM, [0.0], step="disarm", deadline=deadline)


__all__ = ["VehicleSetup"]
