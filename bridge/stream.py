"""The held setpoint and its stream: what SET_ATTITUDE_TARGET goes out, when, and stamped how.

Realtime: the I/O thread streams the held setpoint at ``stream_rate_hz`` on a fixed schedule (no drift through a
short stall; after a longer one the schedule restarts rather than sending a burst). Lockstep: there is no
background stream except during a handshake; each tick sends the held setpoint stamped with the tick's time.
Before the first command the held setpoint is level at the vehicle's current yaw (``neutral``): a hover, or the
ground idle once the link has armed the vehicle on the ground.

The ``*_locked`` methods run under the link's lock; `send` takes it only to count.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from bridge import frames
from bridge.settings import LinkSettings
from bridge.transport import MavlinkTransport


class SetpointStream:
    """The held setpoint, the stream schedule and the setpoint counter of one link."""

    def __init__(self, settings: LinkSettings, transport: MavlinkTransport, lock: threading.Lock) -> None:
        self._settings = settings
        self._transport = transport
        self._lock = lock
        self.held: frames.AttitudeThrustSetpoint | None = None
        """The setpoint streamed (None: nothing to stream)."""
        self.held_input: np.ndarray | None = None
        """The paper-frame u behind ``held`` (None: the neutral setpoint, or nothing)."""
        self.held_is_neutral = False
        """Level hover at the vehicle's current yaw, re-made at every send until the first command()."""
        self.idle_on_ground = False
        """The link armed the vehicle on the ground and has not commanded it since: the neutral setpoint is the
        ground idle, not a hover (``bridge.telemetry.neutral_setpoint``), as it is for a disarmed vehicle."""
        self.active = False
        """Realtime: the I/O thread streams ``held``."""
        self.handshake = False
        """Lockstep: stream during a handshake (start / re-engage) only."""
        self.next_s = 0.0
        """When the next streamed setpoint is due (monotonic)."""
        self.lockstep_stamp_ms = 0
        """Lockstep: the current tick's time, the stamp of everything sent."""
        self.sent = 0
        """SET_ATTITUDE_TARGETs sent."""
        self._t0_s = 0.0

    @property
    def streaming(self) -> bool:
        """True while setpoints go out by themselves (realtime stream, or a lockstep handshake)."""
        return self.active or self.handshake

    def set_origin(self, t0_s: float) -> None:
        """Our ``time_boot_ms`` counts from ``t0_s`` (monotonic, when the link opened)."""
        self._t0_s = t0_s

    def stamp_ms(self, now_s: float) -> int:
        """The stamp for a setpoint sent at ``now_s``: the tick's time in lockstep, our boot time otherwise."""
        if self._settings.lockstep:
            return self.lockstep_stamp_ms
        return int((now_s - self._t0_s) * 1000.0) & 0xFFFFFFFF

    def hold_locked(
        self, setpoint: frames.AttitudeThrustSetpoint, u: np.ndarray, now_s: float, *, stream: bool
    ) -> None:
        """Hold ``setpoint`` (made from u); with ``stream`` (realtime, started) the schedule restarts from now."""
        self.held = setpoint
        self.held_input = np.array(u, dtype=float)
        self.held_is_neutral = False
        self.idle_on_ground = False
        if stream:
            self.active = True
            self.next_s = now_s + 1.0 / self._settings.stream_rate_hz

    def begin_locked(self, now_s: float, neutral: frames.AttitudeThrustSetpoint) -> None:
        """Start streaming (a handshake): the held command, or ``neutral`` if there is none."""
        if self.held is None:
            self.held = neutral
            self.held_is_neutral = True
        if self._settings.lockstep:
            self.handshake = True
        else:
            self.active = True
        self.next_s = now_s

    def stop_locked(self) -> None:
        """No more setpoints by themselves (the held one is kept)."""
        self.active = False
        self.handshake = False

    def forget_locked(self) -> None:
        """Stop and forget the held command: nothing computed before now may be sent later."""
        self.active = False
        self.held = None
        self.held_input = None
        self.held_is_neutral = False

    def due_locked(
        self, now_s: float, neutral: Callable[[], frames.AttitudeThrustSetpoint]
    ) -> tuple[frames.AttitudeThrustSetpoint, int] | None:
        """The setpoint and stamp to stream now, if one is due (the schedule moves on); else None."""
        if not self.streaming or self.held is None or now_s < self.next_s:
            return None
        period_s = 1.0 / self._settings.stream_rate_hz
        # Keep the schedule (no drift: the mean rate stays stream_rate_hz through a short stall, by catching up
        # one extra setpoint); after a longer stall, restart it rather than send a burst.
        self.next_s += period_s
        if self.next_s < now_s - period_s:
            self.next_s = now_s + period_s
        if self.held_is_neutral:
            # Face where the vehicle faces (known once attitude telemetry arrives): a level setpoint at a fixed
            # yaw would turn a vehicle sitting on the ground, or one taken over in flight.
            self.held = neutral()
        return self.held, self.stamp_ms(now_s)

    def send(self, setpoint: frames.AttitudeThrustSetpoint, stamp_ms: int, target_system: int | None) -> None:
        """Send one SET_ATTITUDE_TARGET (type_mask 7: attitude + thrust, rates ignored) to the vehicle."""
        if target_system is None:
            return
        msg = self._transport.mav.set_attitude_target_encode(
            stamp_ms & 0xFFFFFFFF, target_system, self._settings.target_component,
            frames.TYPE_MASK_ATTITUDE_THRUST, list(setpoint.q_ned_frd), 0.0, 0.0, 0.0, setpoint.thrust_normalized,
        )
        if self._transport.send(msg):
            with self._lock:
                self.sent += 1


__all__ = ["SetpointStream"]
