"""The MAVLink command and parameter microservices, as a client: COMMAND_LONG with ACK matching, PARAM_*.

Both send like MAVSDK: wait ``command_timeout_s`` for the answer, resend up to ``command_retries`` times
(COMMAND_LONG with ``confirmation`` counting up), and treat COMMAND_ACK IN_PROGRESS as "keep waiting". The I/O
thread hands every COMMAND_ACK / PARAM_VALUE in with ``on_*_locked`` (under the link's lock); a waiter only
looks at answers that arrived after its request (each answer carries an arrival number).
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from typing import Any

from bridge._mavlink import mavutil
from bridge.profiles import AutopilotProfile
from bridge.settings import HandshakeTimeout, LinkSettings
from bridge.sync import LinkSync
from bridge.transport import MavlinkTransport

_MAV = mavutil.mavlink


class CommandClient:
    """COMMAND_LONG to the vehicle, matched with its COMMAND_ACK."""

    def __init__(
        self, transport: MavlinkTransport, sync: LinkSync, settings: LinkSettings, target_system: Callable[[], int]
    ) -> None:
        """``target_system()``: the vehicle's system id now (0 = broadcast until one is known)."""
        self._transport = transport
        self._sync = sync
        self._settings = settings
        self._target_system = target_system
        self._acks: collections.deque[tuple[int, Any]] = collections.deque(maxlen=64)
        self._ack_count = 0

    def on_ack_locked(self, msg: Any) -> None:
        """A COMMAND_ACK from the vehicle (lock held); kept if it is addressed to us or to everyone."""
        if msg.target_system in (0, self._settings.source_system):
            self._ack_count += 1
            self._acks.append((self._ack_count, msg))

    def send(self, command: int, params: list[float], *, step: str, deadline: float) -> int:
        """Send ``command`` with up to 7 params, resending as MAVSDK does; the MAV_RESULT of its ACK.

        Raises HandshakeTimeout (naming ``step``) if no final ACK comes before ``deadline`` or the retries end.
        """
        s = self._settings
        attempts = 1 + s.command_retries
        for attempt in range(attempts):
            if time.monotonic() >= deadline:
                break
            with self._sync.lock:
                count_before = self._ack_count
            self.fire(command, params, confirmation=min(attempt, 255))
            attempt_deadline = min(deadline, time.monotonic() + s.command_timeout_s)
            while True:
                found: list[tuple[int, Any]] = []

                def answered(count_before: int = count_before, found: list[tuple[int, Any]] = found) -> bool:
                    for count, ack in self._acks:
                        if count > count_before and ack.command == command:
                            found.append((count, ack))
                            return True
                    return False

                if not self._sync.wait_until(answered, attempt_deadline):
                    break
                count, ack = found[0]
                if ack.result == _MAV.MAV_RESULT_IN_PROGRESS:
                    # Still working: wait again on this attempt, for answers newer than this one.
                    count_before = count
                    attempt_deadline = min(deadline, time.monotonic() + s.command_timeout_s)
                    continue
                return int(ack.result)
        raise HandshakeTimeout(step, f"no COMMAND_ACK for command {command} after {attempts} attempt(s)")

    def fire(self, command: int, params: list[float], *, confirmation: int = 0) -> bool:
        """Send ``command`` once without waiting for its ACK (the I/O thread cannot wait); True if sent."""
        padded = (list(params) + [0.0] * 7)[:7]
        msg = self._transport.mav.command_long_encode(
            self._target_system(), self._settings.target_component, command, confirmation, *padded
        )
        return self._transport.send(msg)


class ParameterClient:
    """PARAM_REQUEST_READ / PARAM_SET by name, answered by PARAM_VALUE; values decoded for the autopilot."""

    def __init__(
        self,
        transport: MavlinkTransport,
        sync: LinkSync,
        settings: LinkSettings,
        profile: AutopilotProfile,
        target_system: Callable[[], int],
    ) -> None:
        self._transport = transport
        self._sync = sync
        self._settings = settings
        self._profile = profile
        self._target_system = target_system
        self._params: dict[str, tuple[int, float, int]] = {}  # name -> (arrival number, raw value, type)
        self._param_count = 0

    def on_value_locked(self, msg: Any, src_component: int) -> None:
        """A PARAM_VALUE (lock held); kept if it comes from the autopilot component."""
        if src_component == self._settings.target_component:
            self._param_count += 1
            self._params[str(msg.param_id)] = (self._param_count, float(msg.param_value), int(msg.param_type))

    def read(self, name: str, deadline: float) -> float | None:
        """The parameter's value (decoded), or None if no PARAM_VALUE came through the retries."""
        s = self._settings
        for _attempt in range(1 + s.command_retries):
            if time.monotonic() >= deadline:
                return None
            with self._sync.lock:
                count_before = self._param_count
            self._transport.send(
                self._transport.mav.param_request_read_encode(
                    self._target_system(), s.target_component, name.encode("ascii"), -1
                )
            )

            def answered(count_before: int = count_before) -> bool:
                entry = self._params.get(name)
                return entry is not None and entry[0] > count_before

            if self._sync.wait_until(answered, min(deadline, time.monotonic() + s.command_timeout_s)):
                with self._sync.lock:
                    _count, value, param_type = self._params[name]
                return self._profile.decode_param(value, param_type)
        return None

    def set(self, name: str, value: float, param_type: int, deadline: float) -> bool:
        """PARAM_SET, resent until a PARAM_VALUE shows the new value; True on success."""
        s = self._settings
        for _attempt in range(1 + s.command_retries):
            if time.monotonic() >= deadline:
                return False
            with self._sync.lock:
                count_before = self._param_count
            self._transport.send(
                self._transport.mav.param_set_encode(
                    self._target_system(), s.target_component, name.encode("ascii"), float(value), param_type
                )
            )

            def confirmed(count_before: int = count_before) -> bool:
                entry = self._params.get(name)
                return (
                    entry is not None
                    and entry[0] > count_before
                    and abs(self._profile.decode_param(entry[1], entry[2]) - float(value)) < 1e-6
                )

            if self._sync.wait_until(confirmed, min(deadline, time.monotonic() + s.command_timeout_s)):
                return True
        return False


__all__ = ["CommandClient", "ParameterClient"]
