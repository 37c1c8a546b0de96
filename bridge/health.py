"""Link health: lost vehicle, its return, fresh telemetry before commands, re-engage, mode changes.

Rules (pure: time is an argument; called under the link's lock):

- No vehicle heartbeat for ``heartbeat_timeout_s``: lost. The link stops streaming and forgets the held command.
- When heartbeats return: commands are dropped until telemetry newer than the return has arrived and a command
  is given after that. A vehicle we flew that came back out of the control mode or disarmed needs re-engage,
  done only by ``reengage()`` or, with ``auto_reengage``, on the next accepted command.
- A mode change away from the control mode while the link is up is logged once and respected.
"""

from __future__ import annotations

import logging

from bridge.telemetry import Telemetry, VehicleView

_REENGAGE_BACKOFF_S = 2.0


class LinkHealth:
    """The lost / returned / re-engage state of one link."""

    def __init__(self, log: logging.Logger, control_mode_name: str, auto_reengage: bool) -> None:
        self._log = log
        self._control_mode_name = control_mode_name
        self._auto_reengage = auto_reengage
        self.lost = False
        self.lost_since_s: float | None = None
        self.returned_s: float | None = None
        self.awaiting_fresh_command = False
        self.needs_reengage = False
        self._override_logged = False
        self._next_reengage_s = 0.0

    def check_timeout(self, last_heartbeat_s: float | None, now_s: float, timeout_s: float) -> bool:
        """True if the vehicle is lost as of now (it was not before)."""
        if last_heartbeat_s is None or self.lost or now_s - last_heartbeat_s <= timeout_s:
            return False
        self.lost = True
        self.lost_since_s = now_s
        return True

    def on_heartbeat(self, vehicle: VehicleView, was_in_mode: bool, in_mode: bool, engaged: bool, now_s: float) -> None:
        """A heartbeat of our vehicle arrived at ``now_s`` (``vehicle`` already updated with it)."""
        system = vehicle.system_id
        if self.lost:
            self.lost = False
            self.returned_s = now_s
            self.awaiting_fresh_command = True
            self._log.warning(
                "vehicle %s back after %.1f s (mode %s, %s); streaming waits for fresh telemetry and a new "
                "command",
                system, now_s - (self.lost_since_s or now_s), vehicle.mode_name,
                "armed" if vehicle.armed else "disarmed",
            )
            if engaged and not (in_mode and vehicle.armed):
                self.needs_reengage = True
                self._log.warning(
                    "vehicle %s needs re-engage (%s)",
                    system, "automatic" if self._auto_reengage else "call reengage()",
                )
        elif engaged and was_in_mode and not in_mode and not self._override_logged:
            self._log.warning(
                "vehicle %s left %s for %s while the link was up (pilot/GCS/failsafe); "
                "the bridge does not take control back",
                system, self._control_mode_name, vehicle.mode_name,
            )
            self._override_logged = True
        if in_mode:
            self._override_logged = False
        if self.needs_reengage and in_mode and vehicle.armed:
            self.needs_reengage = False

    def accept_command(self, telemetry: Telemetry, system: int | None) -> bool:
        """False while lost, and after a return until telemetry newer than the return has arrived."""
        if self.lost:
            return False
        if self.awaiting_fresh_command:
            if not telemetry.fresh_since(self.returned_s):
                return False
            self.awaiting_fresh_command = False
            self._log.info("vehicle %s: fresh telemetry and a new command; streaming resumes", system)
        return True

    def want_auto_reengage(self, now_s: float, worker_running: bool) -> bool:
        """True if an accepted command should start an automatic re-engage now (at most every 2 s)."""
        if not (self.needs_reengage and self._auto_reengage and not worker_running and now_s >= self._next_reengage_s):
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
