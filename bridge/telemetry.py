"""What the vehicle last said: its heartbeat (mode, armed) and its telemetry (the follower state, attitude).

Pure bookkeeping: the I/O thread feeds messages in with their arrival time (this host's monotonic clock, passed
in), under the link's lock; nothing here reads a clock or does I/O. Frame conversions are `bridge.frames`'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bridge import frames
from bridge._mavlink import mavutil
from bridge.consistency import VelocityConsistency
from bridge.profiles import FlightMode
from bridge.sample_time import SampleClock

_MAV = mavutil.mavlink

MAX_LOCAL_POSITION_M = 100_000.0
"""A local position farther than this from the estimator's origin (per axis) is not a multicopter's."""
MAX_SPEED_MPS = 100.0
"""Nor a speed above this (the fastest racing quads fly ~50 m/s)."""

_NOT_A_VEHICLE_TYPES = frozenset(
    {_MAV.MAV_TYPE_GCS, _MAV.MAV_TYPE_ONBOARD_CONTROLLER, _MAV.MAV_TYPE_GIMBAL, _MAV.MAV_TYPE_ADSB}
)


@dataclass
class VehicleView:
    """What the vehicle's heartbeats said last."""

    system_id: int | None = None
    autopilot_type: int | None = None
    mav_type: int | None = None
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    mode_name: str = "UNKNOWN"
    armed: bool = False
    last_heartbeat_s: float | None = None  # arrival, this host's monotonic clock
    heartbeats_received: int = 0
    last_statustext: str | None = None  # what the autopilot said last (refusals quote it)

    def is_autopilot_heartbeat(self, msg: Any, src_system: int, src_component: int, target_component: int) -> bool:
        """True if this HEARTBEAT is our vehicle's autopilot (component, type, and system once known)."""
        if src_component != target_component or msg.autopilot == _MAV.MAV_AUTOPILOT_INVALID:
            return False
        if msg.type in _NOT_A_VEHICLE_TYPES:
            return False
        return self.system_id is None or src_system == self.system_id

    def identity_change(self, msg: Any) -> str | None:
        """How this heartbeat's autopilot or vehicle type differs from what the vehicle said it was; None: the same
        (or nothing known yet). A vehicle does not turn into another mid-flight: such a heartbeat is a forgery, a
        second vehicle on the system id, or a reflashed autopilot, and it is not ours to fly."""
        if self.autopilot_type is None or (msg.autopilot, msg.type) == (self.autopilot_type, self.mav_type):
            return None
        return (f"MAV_AUTOPILOT {self.autopilot_type} -> {msg.autopilot}, MAV_TYPE {self.mav_type} -> {msg.type}")

    def update(self, msg: Any, now_s: float) -> None:
        """Take one of our autopilot's heartbeats, received at ``now_s``."""
        self.autopilot_type = msg.autopilot
        self.mav_type = msg.type
        self.base_mode = msg.base_mode
        self.custom_mode = msg.custom_mode
        self.system_status = msg.system_status
        self.armed = bool(msg.base_mode & _MAV.MAV_MODE_FLAG_SAFETY_ARMED)
        self.mode_name = mavutil.mode_string_v10(msg)
        self.last_heartbeat_s = now_s
        self.heartbeats_received += 1

    def in_mode(self, mode: FlightMode) -> bool:
        """True if the last heartbeat shows ``mode``."""
        if self.last_heartbeat_s is None or not self.base_mode & _MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return False
        return mode.shown_by(self.custom_mode)


class Telemetry:
    """The follower state from LOCAL_POSITION_NED (NWU) and the attitude, with when they were taken."""

    def __init__(self, velocity_consistency_rad_s: float | None = None,
                 local_origin_nwu_m: tuple[float, float, float] | None = None) -> None:
        """``velocity_consistency_rad_s``: correct the reported velocity to integrate to the reported position
        (``bridge.consistency``) with this bandwidth; None: the velocity as reported. ``local_origin_nwu_m``: where
        the vehicle's local origin lies in the scenario frame (``[vehicles] placement``); None: at its origin."""
        self.state_nwu: np.ndarray | None = None
        """(6,) [position (m); velocity (m/s)] in NWU, the last finite LOCAL_POSITION_NED; None once forgotten."""
        self.received_s: float | None = None
        """When that sample arrived (this host's monotonic clock)."""
        self.stamp_ms: int | None = None
        """Its ``time_boot_ms`` (the vehicle's clock; in lockstep the simulated time)."""
        self.local_position_count = 0
        self.attitude_paper_rad: tuple[float, float, float] | None = None
        """(phi, theta, psi) of the paper from ATTITUDE_QUATERNION / ATTITUDE."""
        self._sample_clock = SampleClock()  # the vehicle's time_boot_ms on our monotonic clock
        self.frame_offset_nwu = np.zeros(3) if local_origin_nwu_m is None else np.array(local_origin_nwu_m, float)
        """Added to every reported position: where the vehicle's local origin lies in the common frame (NWU)."""
        self.global_origin: tuple[float, float, float] | None = None
        """The vehicle's EKF origin (lat, lon deg, alt AMSL m) from its GPS_GLOBAL_ORIGIN, once it sent one."""
        self.consistency = None if velocity_consistency_rad_s is None else \
            VelocityConsistency(velocity_consistency_rad_s)
        """The velocity's bias estimate, or None when the velocity is handed over as reported."""

    def on_local_position(self, msg: Any, now_s: float) -> bool:
        """Take a LOCAL_POSITION_NED received at ``now_s``; False if it is not finite or not plausible for a
        multicopter (beyond ``MAX_LOCAL_POSITION_M`` or ``MAX_SPEED_MPS``): dropped, so no absurd value reaches
        the follower, its log or its status (a position of 1e9 m once showed as a formation error)."""
        state = frames.follower_state_nwu_from_local_position_ned(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        if not np.all(np.isfinite(state)):
            return False
        if np.max(np.abs(state[:3])) > MAX_LOCAL_POSITION_M or np.linalg.norm(state[3:]) > MAX_SPEED_MPS:
            return False
        stamp_ms = int(msg.time_boot_ms)
        state[:3] += self.frame_offset_nwu
        if self.consistency is not None:
            state[3:] = self.consistency.update(stamp_ms / 1000.0, state[:3], state[3:])
        self.state_nwu = state
        self.received_s = now_s
        self.stamp_ms = stamp_ms
        self._sample_clock.add(self.stamp_ms / 1000.0, now_s)
        self.local_position_count += 1
        return True

    def on_global_origin(self, msg: Any) -> None:
        """Take a GPS_GLOBAL_ORIGIN (degE7, degE7, mm); one outside the Earth's ranges is ignored."""
        lat, lon, alt = msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
        if -90.0 < lat < 90.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 10000.0:
            self.global_origin = (float(lat), float(lon), float(alt))

    def on_attitude_quaternion(self, msg: Any) -> None:
        """Take an ATTITUDE_QUATERNION (q = [w, x, y, z], NED to FRD); a non-unit one is ignored."""
        q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
        if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5:
            self.attitude_paper_rad = frames.paper_euler_from_quaternion_ned_frd(q)

    def on_attitude(self, msg: Any) -> None:
        """Take an ATTITUDE (roll, pitch, yaw in NED/FRD); a non-finite one is ignored (a NaN tilt would switch
        the safety envelope's tilt limit off)."""
        angles = (msg.roll, msg.pitch, msg.yaw)
        if all(math.isfinite(a) for a in angles):
            self.attitude_paper_rad = frames.paper_euler_from_ned_frd(*angles)

    def forget(self) -> None:
        """The vehicle was lost: no state until a new sample; what answers next may be a rebooted autopilot."""
        self.state_nwu = None
        self._sample_clock.reset()
        if self.consistency is not None:
            self.consistency.reset()

    def fresh_since(self, since_s: float | None) -> bool:
        """True if a sample arrived after ``since_s``."""
        return self.received_s is not None and since_s is not None and self.received_s > since_s

    def realtime_state(
        self, now_s: float, *, max_age_s: float, timed: bool
    ) -> tuple[np.ndarray, float | None] | None:
        """Realtime: (a copy of the sample, when it was taken on this host's monotonic clock), or None if there is
        no sample or it arrived more than ``max_age_s`` before ``now_s``. The time is None unless ``timed``."""
        if self.state_nwu is None or self.received_s is None or self.stamp_ms is None:
            return None
        if now_s - self.received_s > max_age_s:
            return None
        taken_s = self._sample_clock.local(self.stamp_ms / 1000.0) if timed else None
        return self.state_nwu.copy(), taken_s


def neutral_setpoint(
    hover_thrust: float | None, attitude_paper_rad: tuple[float, float, float] | None, *,
    on_ground_weight_n: float | None = None,
) -> frames.AttitudeThrustSetpoint:
    """Level at the vehicle's current yaw (a fixed yaw would turn a vehicle on the ground or in flight): hover,
    or, for a vehicle this link armed on the ground and has not commanded yet (``on_ground_weight_n``, its
    weight m g), zero thrust. A hover setpoint there would fly it open loop until closed-loop control starts:
    the autopilots' hover thrust parameters are not their true hover thrusts (PX4 SIH 0.5 against ~0.49,
    ArduCopter 0.39 against ~0.37), so it would climb (0.6 m in the 2.5 s arming lead on the px4 profile)."""
    yaw_paper_rad = attitude_paper_rad[2] if attitude_paper_rad is not None else 0.0
    if on_ground_weight_n is not None:
        return frames.ground_idle_setpoint(on_ground_weight_n, yaw_paper_rad)
    hover = hover_thrust if hover_thrust is not None else 0.5
    return frames.level_hover_setpoint(hover, yaw_paper_rad)


__all__ = ["Telemetry", "VehicleView", "neutral_setpoint"]

