"""Telemetry the vehicle sends: one encoder per MAVLink message, in the table ``ENCODERS`` (message id ->
encoder), with PX4's default stream rates per link in ``STREAM_DEFAULT_HZ``.

To add a streamed or requestable message: write ``_encode_<name>(tm, mav)`` below, add it to ``ENCODERS``, and
give it a default rate in ``STREAM_DEFAULT_HZ`` (0 for "on request only"). An encoder reads the autopilot
(``tm.autopilot``) and the derived values of the current state (``tm.snapshot()``: noise, Euler angles,
geodetic position, computed once per state and shared by the messages of a tick). Pure except for the clocks
the node passes in (``time_boot_ms``, ``wall_time_s``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle import ardupilot
from sim.vehicle.autopilot import Autopilot
from sim.vehicle.modes import NavState, arming_denied_reason
from sim.vehicle.noise import EstimatorNoise
from sim.vehicle.physics import (
    Actuation,
    VehicleState,
    acceleration_ned,
    quat_conjugate,
    quat_from_euler,
    quat_multiply,
    quat_to_euler,
)
from sim.vehicle.profiles import Dialect, ground_unload_height_m

MAV = mavlink2  # enum and message constants of the common dialect

EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH (flat-earth conversion around the origin)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0, FIRMWARE_VERSION_TYPE_OFFICIAL

# message id -> (default rate on the API link, on the GCS link) [Hz]; 0: on request / SET_MESSAGE_INTERVAL
STREAM_DEFAULT_HZ: dict[int, tuple[float, float]] = {
    MAV.MAVLINK_MSG_ID_HEARTBEAT: (1.0, 1.0),
    MAV.MAVLINK_MSG_ID_ATTITUDE: (100.0, 10.0),
    MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: (50.0, 0.0),
    MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (30.0, 5.0),
    MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (50.0, 5.0),
    MAV.MAVLINK_MSG_ID_GPS_RAW_INT: (8.0, 1.0),
    MAV.MAVLINK_MSG_ID_SYS_STATUS: (5.0, 1.0),
    MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (1.0, 1.0),
    MAV.MAVLINK_MSG_ID_HOME_POSITION: (0.5, 0.5),
    MAV.MAVLINK_MSG_ID_ALTITUDE: (10.0, 1.0),
    MAV.MAVLINK_MSG_ID_VFR_HUD: (10.0, 4.0),
    MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET: (10.0, 2.0),
    MAV.MAVLINK_MSG_ID_SYSTEM_TIME: (1.0, 1.0),
    MAV.MAVLINK_MSG_ID_BATTERY_STATUS: (0.0, 0.5),
    MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION: (0.0, 0.0),
}

SYS_STATUS_SENSORS = (
    MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | MAV.MAV_SYS_STATUS_SENSOR_3D_MAG
    | MAV.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | MAV.MAV_SYS_STATUS_SENSOR_GPS
    | MAV.MAV_SYS_STATUS_AHRS
    | MAV.MAV_SYS_STATUS_SENSOR_BATTERY
    | MAV.MAV_SYS_STATUS_PREARM_CHECK
)
"""SYS_STATUS present / enabled bits (and healthy, except PREARM_CHECK while not armable)."""


def default_interval_s(msg_id: int, api: bool, rate_scale: float = 1.0, silent: bool = False) -> float:
    """Default stream interval [s] of a message on the API (or GCS) link; 0 means not streamed.

    rate_scale multiplies every rate except HEARTBEAT's (``--telemetry-rate-scale``); silent: only HEARTBEAT
    streams unasked (ArduPilot sends nothing else on a link until asked).
    """
    if silent and msg_id != MAV.MAVLINK_MSG_ID_HEARTBEAT:
        return 0.0
    rates = STREAM_DEFAULT_HZ.get(msg_id, (0.0, 0.0))
    hz = rates[0] if api else rates[1]
    if msg_id != MAV.MAVLINK_MSG_ID_HEARTBEAT:
        hz *= rate_scale
    return 1.0 / hz if hz > 0.0 else 0.0


class Stream:
    """Schedule of one periodic message on one link (interval 0: stopped)."""

    __slots__ = ("interval_s", "next_due")

    def __init__(self, interval_s: float, now: float) -> None:
        self.interval_s = interval_s
        self.next_due = now


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic position of the local NED origin (PX4 SITL's PX4_HOME_LAT/LON/ALT)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def to_global(self, ned_m: np.ndarray) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) of a local NED point, flat-earth around the origin."""
        lat = self.lat_deg + math.degrees(float(ned_m[0]) / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(float(ned_m[1]) / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_m - float(ned_m[2])


@dataclass(frozen=True)
class Snapshot:
    """Telemetry values derived from one physics state (plain floats, shared by all messages of a tick)."""

    t_ms: int
    state: VehicleState
    applied: Actuation
    home: np.ndarray
    p: tuple[float, float, float]
    v: tuple[float, float, float]
    q: tuple[float, float, float, float]
    euler: tuple[float, float, float]
    rates: tuple[float, ...]
    lat: float
    lon: float
    alt: float
    home_alt: float


class Telemetry:
    """The vehicle's telemetry content: encodes any message of ``ENCODERS`` from the autopilot's state.

    time_boot_ms() is the stamp of outgoing messages (physics time, or the lockstep sim time), signal_ok() the
    node's "live offboard stream" test (for the prearm bit), wall_time_s() the wall clock (SYSTEM_TIME).
    Reported position and velocity carry seeded Gaussian noise of std noise_std that depends only on
    (seed, time_boot_ms), so a lockstep run is reproducible whatever the wall-clock timing; with an ``estimator``
    (the profile's coloured EKF errors, ``sim.vehicle.noise``) also its errors on position, velocity and
    attitude; the reported altitude is ``altitude_offset_m`` (and the profile's ground unloading) above the
    truth. position_valid() says whether the position messages exist yet (ArduCopter: once its EKF uses GPS).
    """

    def __init__(
        self,
        autopilot: Autopilot,
        origin: GeoOrigin,
        sysid: int,
        instance: int,
        noise_std: float,
        seed: int,
        time_boot_ms: Callable[[], int],
        signal_ok: Callable[[], bool],
        wall_time_s: Callable[[], float],
        estimator: EstimatorNoise | None = None,
        altitude_offset_m: float = 0.0,
        position_valid: Callable[[], bool] = lambda: True,
    ) -> None:
        self.autopilot = autopilot
        self.estimator = estimator
        self.altitude_offset_m = altitude_offset_m
        self.position_valid = position_valid
        self.origin = origin
        self.sysid = sysid
        self.instance = instance
        self.noise_std = noise_std
        self.seed = seed
        self.time_boot_ms = time_boot_ms
        self.signal_ok = signal_ok
        self.wall_time_s = wall_time_s
        self._noise_cache: tuple[int, np.ndarray, np.ndarray] | None = None
        self._snap: Snapshot | None = None

    def build(self, msg_id: int, mav: Any) -> Any:
        """The current content of a message (packed with mav, a link's pymavlink encoder), or None if this
        vehicle cannot produce it."""
        encoder = ENCODERS.get(msg_id)
        if encoder is None:
            return None
        if msg_id in ardupilot.POSITION_MESSAGES and not self.position_valid():
            return None  # no EKF origin yet
        return encoder(self, mav)

    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        """Reported position and velocity: truth plus seeded noise depending only on (seed, time_boot_ms)."""
        state = self.autopilot.state
        std = self.noise_std
        p, v = state.position_ned_m, state.velocity_ned_mps
        if self.estimator is not None:
            dp, dv, _ = self.estimator.at(self.time_boot_ms() / 1000.0)
            p, v = p + dp, v + dv
        up = self.altitude_offset_m + self.ground_unload_m()
        if up != 0.0:
            p = p - np.array([0.0, 0.0, up])  # reported higher than the truth: smaller down coordinate
        if std <= 0.0:
            return p, v
        t_ms = self.time_boot_ms()
        cache = self._noise_cache
        if cache is None or cache[0] != t_ms:
            rng = np.random.default_rng([self.seed, t_ms])
            cache = (t_ms, rng.normal(0.0, std, 3), rng.normal(0.0, std, 3))
            self._noise_cache = cache
        return p + cache[1], v + cache[2]

    def ground_unload_m(self) -> float:
        """The profile's altitude error from the ground (ArduCopter SITL): on the ground ``ground_unload_m`` times
        the vertical thrust / weight, in the air all of it (the estimate's zero is the loaded rest)."""
        ap = self.autopilot
        full = ap.profile.ground_unload_m
        if full <= 0.0:
            return 0.0
        if not ap.state.on_ground:
            return full if ap.have_taken_off or not ap.landed else 0.0
        g = ap.physics.gravity_mps2
        vertical = g - float(acceleration_ned(ap.state.attitude_q, ap.applied.thrust, ap.physics)[2])
        return ground_unload_height_m(ap.profile, vertical / g)

    def reported_attitude(self) -> np.ndarray:
        """The attitude the estimator reports (4,): the truth turned back by its attitude error."""
        q = self.autopilot.state.attitude_q
        if self.estimator is None:
            return q
        _, _, euler = self.estimator.at(self.time_boot_ms() / 1000.0)
        return quat_multiply(q, quat_conjugate(quat_from_euler(*euler)))

    def snapshot(self) -> Snapshot:
        """Derived telemetry values of the current state, computed once (many messages share them)."""
        ap = self.autopilot
        t_ms = self.time_boot_ms() & 0xFFFFFFFF
        snap = self._snap
        if (
            snap is not None
            and snap.t_ms == t_ms
            and snap.state is ap.state
            and snap.applied is ap.applied
            and snap.home is ap.home_ned
        ):
            return snap
        p, v = self.measured()
        q = self.reported_attitude()
        roll, pitch, yaw = quat_to_euler(q)
        lat, lon, alt = self.origin.to_global(p)
        snap = Snapshot(
            t_ms=t_ms,
            state=ap.state,
            applied=ap.applied,
            home=ap.home_ned,
            p=(float(p[0]), float(p[1]), float(p[2])),
            v=(float(v[0]), float(v[1]), float(v[2])),
            q=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            euler=(roll, pitch, yaw),
            rates=tuple(float(x) for x in ap.body_rates()),
            lat=lat,
            lon=lon,
            alt=alt,
            home_alt=self.origin.alt_m - float(ap.home_ned[2]) + self.altitude_offset_m,  # home from the estimate
        )
        self._snap = snap
        return snap


def clamp_i16(value: float) -> int:
    """Nearest int16 (MAVLink velocity fields in cm/s)."""
    return max(-32768, min(32767, round(value)))


def clamp_i32(value: float) -> int:
    """Nearest int32 (a vehicle falling for ever with --no-ground must not break the packing)."""
    return max(-(2**31), min(2**31 - 1, round(value)))


# ----------------------------------------------------------------------------------------------------------
# Encoders: (tm, mav) -> message
# ----------------------------------------------------------------------------------------------------------


def _encode_heartbeat(tm: Telemetry, mav: Any) -> Any:
    ap = tm.autopilot
    if ap.profile.dialect == Dialect.ARDUPILOT:
        number = ap.mode_number or 0
        return mav.heartbeat_encode(
            MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_ARDUPILOTMEGA, ardupilot.base_mode(number, ap.armed), number,
            ardupilot.system_status(ap.armed, ap.state.on_ground),
        )
    return mav.heartbeat_encode(
        MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, ap.base_mode, ap.custom_mode, ap.system_status
    )


def _encode_attitude(tm: Telemetry, mav: Any) -> Any:
    sn = tm.snapshot()
    roll, pitch, yaw = sn.euler
    w = sn.rates
    return mav.attitude_encode(sn.t_ms, roll, pitch, yaw, w[0], w[1], w[2])


def _encode_attitude_quaternion(tm: Telemetry, mav: Any) -> Any:
    sn = tm.snapshot()
    q, w = sn.q, sn.rates
    return mav.attitude_quaternion_encode(sn.t_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2])


def _encode_local_position_ned(tm: Telemetry, mav: Any) -> Any:
    sn = tm.snapshot()
    p, v = sn.p, sn.v
    return mav.local_position_ned_encode(sn.t_ms, p[0], p[1], p[2], v[0], v[1], v[2])


def _encode_global_position_int(tm: Telemetry, mav: Any) -> Any:
    sn = tm.snapshot()
    v = sn.v
    return mav.global_position_int_encode(
        sn.t_ms,
        clamp_i32(sn.lat * 1e7),
        clamp_i32(sn.lon * 1e7),
        clamp_i32(sn.alt * 1000.0),
        clamp_i32((sn.alt - sn.home_alt) * 1000.0),
        clamp_i16(v[0] * 100.0),
        clamp_i16(v[1] * 100.0),
        clamp_i16(v[2] * 100.0),
        round(math.degrees(sn.euler[2]) * 100.0) % 36000,
    )


def _encode_gps_raw_int(tm: Telemetry, mav: Any) -> Any:
    sn = tm.snapshot()
    v = sn.v
    ground_speed = math.hypot(v[0], v[1])
    cog = round(math.degrees(math.atan2(v[1], v[0])) * 100.0) % 36000 if ground_speed > 0.1 else 65535
    return mav.gps_raw_int_encode(
        int(tm.autopilot.t * 1e6),
        MAV.GPS_FIX_TYPE_3D_FIX,
        clamp_i32(sn.lat * 1e7),
        clamp_i32(sn.lon * 1e7),
        clamp_i32(sn.alt * 1000.0),
        70,
        100,
        min(65534, round(ground_speed * 100.0)),
        cog,
        12,
        clamp_i32(sn.alt * 1000.0),
        500,
        800,
        200,
        0,
    )


def _encode_sys_status(tm: Telemetry, mav: Any) -> Any:
    ap = tm.autopilot
    health = SYS_STATUS_SENSORS
    armable = arming_denied_reason(ap.nav, tm.signal_ok()) is None
    if not armable or ap.nav == NavState.TERMINATION:
        health &= ~MAV.MAV_SYS_STATUS_PREARM_CHECK  # bit 28 healthy only while armable, as on PX4
    return mav.sys_status_encode(SYS_STATUS_SENSORS, SYS_STATUS_SENSORS, health, 100, 16200, 100, 100, 0, 0, 0, 0, 0, 0)


def _encode_extended_sys_state(tm: Telemetry, mav: Any) -> Any:
    return mav.extended_sys_state_encode(MAV.MAV_VTOL_STATE_MC, tm.autopilot.landed_state)


def _encode_home_position(tm: Telemetry, mav: Any) -> Any:
    ap = tm.autopilot
    home = ap.home_ned - np.array([0.0, 0.0, tm.altitude_offset_m])  # PX4 sets home from its (offset) estimate
    home_lat, home_lon, home_alt = tm.origin.to_global(home)
    return mav.home_position_encode(
        clamp_i32(home_lat * 1e7),
        clamp_i32(home_lon * 1e7),
        clamp_i32(home_alt * 1000.0),
        home[0],
        home[1],
        home[2],
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        int(ap.t * 1e6),
    )


def _encode_gps_global_origin(tm: Telemetry, mav: Any) -> Any:
    # The EKF origin: the geodetic point of the local NED origin (PX4 and ArduPilot send it on request).
    return mav.gps_global_origin_encode(clamp_i32(tm.origin.lat_deg * 1e7), clamp_i32(tm.origin.lon_deg * 1e7),
                                        clamp_i32(tm.origin.alt_m * 1000.0), int(tm.autopilot.t * 1e6))


def _encode_altitude(tm: Telemetry, mav: Any) -> Any:
    sn = tm.snapshot()
    ap = tm.autopilot
    ground = ap.physics.ground_down_m
    clearance = -1.0 if ground is None else ground - sn.p[2]
    return mav.altitude_encode(int(ap.t * 1e6), sn.alt, sn.alt, -sn.p[2], sn.alt - sn.home_alt, math.nan, clearance)


def _encode_vfr_hud(tm: Telemetry, mav: Any) -> Any:
    sn = tm.snapshot()
    ap = tm.autopilot
    v = sn.v
    return mav.vfr_hud_encode(
        0.0,
        math.hypot(v[0], v[1]),
        round(math.degrees(sn.euler[2])) % 360,
        round(100.0 * ap.applied.thrust) if ap.armed else 0,
        sn.alt,
        -v[2],
    )


def _encode_attitude_target(tm: Telemetry, mav: Any) -> Any:
    sn = tm.snapshot()
    ap = tm.autopilot
    applied = ap.applied
    rates = applied.body_rates_radps if applied.body_rates_radps is not None else np.zeros(3)
    sp = ap.offboard_setpoint
    mask = sp.type_mask if (ap.nav == NavState.OFFBOARD and sp is not None) else 7
    return mav.attitude_target_encode(
        sn.t_ms,
        mask,
        [float(x) for x in applied.attitude_q],
        rates[0],
        rates[1],
        rates[2],
        applied.thrust,
    )


def _encode_system_time(tm: Telemetry, mav: Any) -> Any:
    sn = tm.snapshot()
    return mav.system_time_encode(int(tm.wall_time_s() * 1e6), sn.t_ms)


def _encode_battery_status(tm: Telemetry, mav: Any) -> Any:
    cells = [4050] * 4 + [65535] * 6
    return mav.battery_status_encode(
        0, MAV.MAV_BATTERY_FUNCTION_ALL, MAV.MAV_BATTERY_TYPE_LIPO, 2500, cells, 100, -1, -1, 100
    )


def _encode_autopilot_version(tm: Telemetry, mav: Any) -> Any:
    caps = (
        MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
        | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | MAV.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        | MAV.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
        | MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
        | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    )
    version = FLIGHT_SW_VERSION
    if tm.autopilot.profile.dialect == Dialect.ARDUPILOT:
        caps |= MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        version = ardupilot.FLIGHT_SW_VERSION
    uid = (0x53494D00 << 16) | (tm.sysid << 8) | (tm.instance & 0xFF)
    return mav.autopilot_version_encode(
        caps,
        version,
        version,
        0,
        0,
        [0] * 8,
        [0] * 8,
        [0] * 8,
        0,
        0,
        uid,
    )


ENCODERS: dict[int, Callable[[Telemetry, Any], Any]] = {
    MAV.MAVLINK_MSG_ID_HEARTBEAT: _encode_heartbeat,
    MAV.MAVLINK_MSG_ID_ATTITUDE: _encode_attitude,
    MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _encode_attitude_quaternion,
    MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _encode_local_position_ned,
    MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _encode_global_position_int,
    MAV.MAVLINK_MSG_ID_GPS_RAW_INT: _encode_gps_raw_int,
    MAV.MAVLINK_MSG_ID_SYS_STATUS: _encode_sys_status,
    MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _encode_extended_sys_state,
    MAV.MAVLINK_MSG_ID_HOME_POSITION: _encode_home_position,
    MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: _encode_gps_global_origin,
    MAV.MAVLINK_MSG_ID_ALTITUDE: _encode_altitude,
    MAV.MAVLINK_MSG_ID_VFR_HUD: _encode_vfr_hud,
    MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET: _encode_attitude_target,
    MAV.MAVLINK_MSG_ID_SYSTEM_TIME: _encode_system_time,
    MAV.MAVLINK_MSG_ID_BATTERY_STATUS: _encode_battery_status,
    MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _encode_autopilot_version,
}
"""Message id -> encoder; a message not listed here is answered DENIED to MAV_CMD_REQUEST_MESSAGE."""
