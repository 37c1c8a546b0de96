"""Link health: who flies the vehicle, lost vehicle and its return, failsafes, the safety envelope's breach.

Rules (pure: time is an argument; everything runs under the link's lock):

- ``engaged``: the link flies the vehicle (it armed it, or took it armed, in the control mode).
- No vehicle heartbeat for ``heartbeat_timeout_s``: lost. The link stops streaming and forgets the held command.
- When heartbeats return: commands are dropped until telemetry newer than the return has arrived and a command
  is given after that.
- A vehicle we flew that is out of the control mode (it came back out of it, or left it while the link was up:
  PX4 shows its failsafes only by the HEARTBEAT's mode on the API link) is reported (``failsafe_mode``, one
  WARNING with the mode's name) and needs re-engage: by ``reengage()``, or with ``auto_reengage`` on the next
  accepted command (realtime: in a background worker; lockstep: within that command's tick, which the
  simulated world waits for, so it costs no simulated time). Nothing else takes it back.
- A breach of the safety envelope is final for the link: no command, no re-engage.
- Automatic re-engage gives up after ``MAX_REENGAGES`` within ``REENGAGE_WINDOW_S``: a vehicle whose mode flaps
  (a failing autopilot, a pilot or GCS that keeps taking it) is left to its autopilot, said once (``gave_up``).
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np

from bridge.telemetry import Telemetry, VehicleView

_REENGAGE_BACKOFF_S = 2.0
MAX_REENGAGES = 3
"""Automatic re-engagements allowed within ``REENGAGE_WINDOW_S``; one more wanted is given up."""
REENGAGE_WINDOW_S = 60.0


class LinkHealth:
    """Who flies the vehicle, and the lost / returned / failsafe / breach state of one link."""

    def __init__(self, log: logging.Logger, control_mode_name: str, auto_reengage: bool) -> None:
        self._log = log
        self._control_mode_name = control_mode_name
        self._auto_reengage = auto_reengage
        self.engaged = False
        self.released = False
        """The link handed the vehicle to the autopilot on purpose (its hold at the end): not a failsafe."""
        """The link flies the vehicle (armed it, or took it armed, in the control mode)."""
        self.origin_nwu_m: np.ndarray | None = None
        """(3,) NWU position where the link started flying the vehicle: the envelope's take-off point."""
        self.lost = False
        self.lost_since_s: float | None = None
        self.returned_s: float | None = None
        """When heartbeats last came back after a loss (monotonic)."""
        self.awaiting_fresh_command = False
        self.needs_reengage = False
        self.failsafe_mode: str | None = None
        """The mode a vehicle we flew is in instead of the control mode (None while in it)."""
        self.breach: str | None = None
        """Why the safety envelope was breached (None: it was not)."""
        self._next_reengage_s = 0.0
        self._reengaged_s: deque[float] = deque(maxlen=MAX_REENGAGES)  # when the last re-engagements succeeded
        self.gave_up: str | None = None
        """Why automatic re-engage was given up (None: it was not)."""

    def engage(self, position_nwu_m: np.ndarray | None) -> None:
        """The link now flies the vehicle; the take-off point is where it is (kept from a first engage)."""
        self.engaged = True
        self.needs_reengage = False
        self.failsafe_mode = None
        if self.origin_nwu_m is None and position_nwu_m is not None:
            self.origin_nwu_m = np.array(position_nwu_m[:3], dtype=float)

    def check_timeout(self, last_heartbeat_s: float | None, now_s: float, timeout_s: float) -> bool:
        """True if the vehicle is lost as of now (it was not before)."""
        if last_heartbeat_s is None or self.lost or now_s - last_heartbeat_s <= timeout_s:
            return False
        self.lost = True
        self.lost_since_s = now_s
        return True

    def on_heartbeat(self, vehicle: VehicleView, was_in_mode: bool, in_mode: bool, now_s: float) -> None:
        """A heartbeat of our vehicle arrived at ``now_s`` (``vehicle`` already updated with it)."""
        system = vehicle.system_id
        returned = self.lost
        if returned:
            self.lost = False
            self.returned_s = now_s
            self.awaiting_fresh_command = True
            self._log.warning(
                "vehicle %s back after %.1f s (mode %s, %s); streaming waits for fresh telemetry and a new "
                "command",
                system, now_s - (self.lost_since_s or now_s), vehicle.mode_name,
                "armed" if vehicle.armed else "disarmed",
            )
        ours = self.engaged and self.breach is None  # after a breach we handed it to the hold ourselves
        if in_mode:
            self.failsafe_mode = None
            if vehicle.armed:
                self.needs_reengage = False
            elif returned and ours:
                self.needs_reengage = True  # back in the mode but disarmed: re-engage arms it
                self._log.warning("vehicle %s came back disarmed; it needs re-engage", system)
            return
        if not ours or self.released:
            return
        if self.failsafe_mode is None and (returned or was_in_mode):
            self.needs_reengage = True
            self._log.warning(
                "vehicle %s %s %s for %s (%s): an autopilot failsafe, a pilot or a GCS has it; %s",
                system, "came back out of" if returned else "left", self._control_mode_name, vehicle.mode_name,
                "armed" if vehicle.armed else "disarmed",
                "re-engaging on the next command (auto_reengage)" if self._auto_reengage
                else "the bridge does not take it back (reengage() does)",
            )
        if self.failsafe_mode is not None or self.needs_reengage:
            self.failsafe_mode = vehicle.mode_name

    def on_breach(self, reason: str) -> None:
        """The safety envelope was breached: the link stops flying the vehicle for good."""
        self.breach = reason
        self.needs_reengage = False

    def accept_command(self, telemetry: Telemetry, system: int | None) -> bool:
        """False while lost, after a breach, and after a return until telemetry newer than the return arrived."""
        if self.lost or self.breach is not None:
            return False
        if self.awaiting_fresh_command:
            if not telemetry.fresh_since(self.returned_s):
                return False
            self.awaiting_fresh_command = False
            self._log.info("vehicle %s: fresh telemetry and a new command; streaming resumes", system)
        return True

    def reengaged(self, now_s: float) -> None:
        """A re-engage succeeded at ``now_s``."""
        self._reengaged_s.append(now_s)

    def want_auto_reengage(self, now_s: float, worker_running: bool) -> bool:
        """True if an accepted command should start an automatic re-engage now (at most every 2 s, and not after
        ``MAX_REENGAGES`` within ``REENGAGE_WINDOW_S``: then it gives up, once and for the link)."""
        if not (self.needs_reengage and self._auto_reengage and not worker_running and now_s >= self._next_reengage_s):
            return False
        if self.gave_up is not None:
            return False
        if len(self._reengaged_s) == MAX_REENGAGES and now_s - self._reengaged_s[0] <= REENGAGE_WINDOW_S:
            self.gave_up = (f"it left {self._control_mode_name} again after {MAX_REENGAGES} re-engagements within "
                            f"{now_s - self._reengaged_s[0]:.0f} s")
            self._log.error("automatic re-engage given up: %s; the autopilot keeps the vehicle (in %s)",
                            self.gave_up, self.failsafe_mode)
            return False
        self._next_reengage_s = now_s + _REENGAGE_BACKOFF_S
        return True

    def wants_streams(self, telemetry: Telemetry) -> bool:
        """True if the vehicle is back but no telemetry came since (an autopilot that rebooted and needs asking)."""
        return (
            self.awaiting_fresh_command
            and not self.lost
            and self.returned_s is not None
            and not telemetry.fresh_since(self.returned_s)
        )


__all__ = ["LinkHealth"]
