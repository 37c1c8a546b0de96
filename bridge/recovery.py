"""Taking a vehicle back, and handing it over: re-engage after a failsafe, hold after a breach, hold at the end.

`bridge.link.MavlinkVehicleLink`'s recovery steps, apart from its state machine: each changes the autopilot's mode
and waits for the answer, so the I/O thread (which must keep receiving) never runs them; a background worker or
the caller's thread does.

- **Re-engage** (``reengage``): after a lost link or the autopilot's failsafe, the control mode and arming again,
  streaming the held command; never after a breach of the safety envelope.
- **Hold after a breach** (``on_breach``): the setpoint stream has stopped; the profile's hold modes in turn
  (PX4: Hold, then Land; ArduCopter: BRAKE, then LAND).
- **Hand-over at the end** (``hand_over``): a vehicle this link flies when the follower stops (end of run, a
  stop signal) is put into the same hold before the stream stops, not left to the offboard-loss failsafe (PX4
  fell to POSCTL and descended at 0.75 m/s unheld; ArduCopter's GUIDED timeout hovers and drifts).
"""

from __future__ import annotations

import time

from agents.errors import SwarmError
from bridge.handshake import VehicleSetup
from bridge.parts import LinkParts
from bridge.settings import LinkSetupError
from bridge.sync import Workers

WORKER_TIMEOUT_S = 10.0
"""Background re-engage / hold: at least this long for mode and arming answers."""


class Recovery:
    """Re-engage, hold after a breach, hand over at the end, for one link."""

    def __init__(self, parts: LinkParts, setup: VehicleSetup, workers: Workers) -> None:
        self._p, self._setup, self._workers = parts, setup, workers
        self.hold_mode: str | None = None
        """The hold mode the autopilot accepted after a breach or at the hand-over, or "failed"; None before."""

    def _worker_timeout_s(self) -> float:
        return max(WORKER_TIMEOUT_S, 3 * self._p.settings.mode_confirm_timeout_s)

    def reengage(self, timeout_s: float) -> None:
        """Put the vehicle back under control (mode + arm) after a lost link or a failsafe, streaming the held
        command. Needs a command() accepted after the vehicle came back. Raises like the link's start()."""
        p = self._p
        health, stream = p.health, p.stream
        with p.sync.lock:
            if health.breach is not None:
                raise LinkSetupError("re-engage", f"the safety envelope was breached ({health.breach})")
            if stream.held is None or health.awaiting_fresh_command or health.lost:
                raise LinkSetupError("re-engage", "needs the vehicle back, fresh telemetry and a new command()")
            if p.settings.lockstep:
                stream.handshake = True
        mode = p.profile.control_mode
        deadline = time.monotonic() + timeout_s
        try:
            p.sync.pause(min(deadline - time.monotonic(), p.settings.pre_stream_s))
            with p.sync.lock:
                if health.breach is not None:  # breached while the setpoints streamed: never retake it
                    raise LinkSetupError("re-engage", f"the safety envelope was breached ({health.breach})")
            self._setup.set_mode(mode, deadline, step=f"re-engage: set mode {mode.name}")
            self._setup.arm(deadline)
            with p.sync.lock:
                health.engage(p.telemetry.state_nwu)
                health.reengaged(time.monotonic())
            p.log.warning("vehicle %s re-engaged", p.vehicle.system_id)
        finally:
            with p.sync.lock:
                stream.handshake = False

    def reengage_worker(self) -> None:
        """``reengage`` with the worker's timeout; a failure is logged (a later command tries again)."""
        try:
            self.reengage(timeout_s=self._worker_timeout_s())
        except SwarmError as exc:
            self._p.log.error("automatic re-engage failed (will retry on a later command): %s", exc)

    def on_breach(self, reason: str) -> None:
        """The I/O thread found the vehicle outside the safety envelope (and stopped the stream): hold it."""
        p = self._p
        holds = ", ".join(mode.name for mode in p.profile.hold_modes)
        p.log.error("vehicle %s left the safety envelope: %s; setpoint stream stopped, handing it to the autopilot's "
                    "hold (%s)", p.vehicle.system_id, reason, holds)
        self._workers.start("hold", self._hold_worker)

    def _hold_worker(self) -> None:
        taken = self._setup.hold(time.monotonic() + self._worker_timeout_s())
        with self._p.sync.lock:
            self.hold_mode = taken or "failed"
        if taken is None:
            self._p.log.error("no hold mode taken: the autopilot's own stream-loss failsafe takes over")
        else:
            self._p.log.warning("vehicle %s handed to %s after the breach", self._p.vehicle.system_id, taken)

    def hand_over(self, timeout_s: float) -> str | None:
        """At the end: a vehicle armed and flown by this link is put into the profile's hold while the setpoints
        still stream (so the autopilot never sees the stream lost); the mode taken, or None (nothing to hand over,
        or no hold taken: then the autopilot's stream-loss failsafe takes over, as it would anyway)."""
        p = self._p
        with p.sync.lock:
            flying = p.vehicle.armed and p.vehicle.in_mode(p.profile.control_mode) and not p.health.lost
            if not flying or p.health.breach is not None or p.settings.lockstep:
                return None
            p.health.released = True  # the mode change that follows is ours, not a failsafe
        taken = self._setup.hold(time.monotonic() + timeout_s)
        with p.sync.lock:
            self.hold_mode = taken or "failed"
        if taken is None:
            p.log.error("end of run: no hold mode taken; the autopilot's stream-loss failsafe takes over")
        else:
            p.log.info("end of run: vehicle %s handed to %s", p.vehicle.system_id, taken)
        return taken


__all__ = ["WORKER_TIMEOUT_S", "Recovery"]
