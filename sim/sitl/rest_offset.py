"""Offset a resting SITL vehicle's altitude: its estimator reads the ground ``offset_m`` above (or below) where it is.

A real vehicle's estimator rarely reads 0 on the ground: PX4 SIH's EKF wanders -0.7 to +0.5 m at rest, ArduCopter's
baro drifts with the weather. The follower takes its ground from the vehicle (``agents.ground``), and this is how
the test kit forces such an offset on real SITL, after the estimator has its origin and before the follower arms:

- **PX4 SIH**: ``SIH_LOC_H0`` (the simulated world's altitude) raised by ``offset_m``: its GPS and baro climb, the
  EKF follows within ~5 s (measured: +1 m gives -0.8 to -1.5 m of NED z at rest, with SIH's wander on top).
- **ArduCopter**: ``SIM_BARO_GLITCH`` and ``SIM_BAR2_GLITCH`` set to ``offset_m`` (its baros read that much higher);
  EKF3 follows within ~6 s (measured: +1 m gives z = -0.99 m at rest).

Both are set over the instance's ground-station link (``fleet.GCS_PORT``, system id instance + 1), where no
follower listens.
"""

from __future__ import annotations

import logging
import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported

from pymavlink import mavutil

from sim.sitl.fleet import GCS_PORT, PX4, SitlError, SitlFleet
from sim.sitl.fleet import Autopilot as SitlAutopilot

log = logging.getLogger("swarm.sitl")

MAX_OFFSET_M = 10.0
"""Larger offsets are not a resting estimator's error but another airfield."""
SETTLE_FRACTION = 0.7
"""The offset counts as taken once the estimator's altitude has moved by this share of it."""


def _wait(link: mavutil.mavfile, kinds: list[str], system: int, deadline: float) -> object:
    while time.monotonic() < deadline:
        msg = link.recv_match(type=kinds, blocking=True, timeout=0.5)
        if msg is not None and msg.get_srcSystem() == system:
            return msg
    raise SitlError(f"no {'/'.join(kinds)} from system {system} on UDP {GCS_PORT} in time")


def _altitude_m(link: mavutil.mavfile, system: int, deadline: float) -> float:
    """The estimator's altitude above its origin (z up) [m]."""
    msg = _wait(link, ["LOCAL_POSITION_NED"], system, deadline)
    return -float(msg.z)  # type: ignore[attr-defined]


def _set(link: mavutil.mavfile, system: int, name: str, value: float, deadline: float) -> None:
    link.mav.param_set_send(system, 1, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    while True:
        msg = _wait(link, ["PARAM_VALUE"], system, deadline)
        if msg.param_id == name and math.isclose(msg.param_value, value, abs_tol=1e-3):  # type: ignore[attr-defined]
            return


def _read(link: mavutil.mavfile, system: int, name: str, deadline: float) -> float:
    link.mav.param_request_read_send(system, 1, name.encode(), -1)
    while True:
        msg = _wait(link, ["PARAM_VALUE"], system, deadline)
        if msg.param_id == name:  # type: ignore[attr-defined]
            return float(msg.param_value)  # type: ignore[attr-defined]


def offset_rest_altitude(autopilot: SitlAutopilot, instance: int, offset_m: float, *,
                         timeout_s: float = 120.0) -> float:
    """Make instance ``instance``'s estimator read its resting altitude ``offset_m`` higher; returns the altitude
    it reads afterwards [m, z up]. Waits for the estimator's first position (ArduCopter: ~41 s after boot) first.
    SitlError if the vehicle does not answer or its altitude does not follow."""
    if not (math.isfinite(offset_m) and abs(offset_m) <= MAX_OFFSET_M):
        raise ValueError(f"rest altitude offset must be within +-{MAX_OFFSET_M:g} m, got {offset_m!r}")
    deadline = time.monotonic() + timeout_s
    system = instance + 1
    try:
        link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{GCS_PORT}", source_system=250)
    except OSError as exc:
        raise SitlError(f"cannot listen on the ground-station port UDP {GCS_PORT} to set the offset "
                        f"({exc.strerror}): close the ground station until the instances are up") from None
    try:
        _wait(link, ["HEARTBEAT"], system, deadline)
        link.mav.request_data_stream_send(system, 1, mavutil.mavlink.MAV_DATA_STREAM_POSITION, 10, 1)
        link.mav.command_long_send(system, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000, 0, 0, 0, 0, 0)
        before = _altitude_m(link, system, deadline)
        if autopilot is PX4:
            _set(link, system, "SIH_LOC_H0", _read(link, system, "SIH_LOC_H0", deadline) + offset_m, deadline)
        else:
            for name in ("SIM_BARO_GLITCH", "SIM_BAR2_GLITCH"):
                _set(link, system, name, offset_m, deadline)
        settle_by = min(deadline, time.monotonic() + 20.0)
        after = before
        while time.monotonic() < settle_by:
            after = _altitude_m(link, system, deadline)
            if abs(after - before) >= SETTLE_FRACTION * abs(offset_m):
                time.sleep(3.0)  # let the estimator finish its step
                after = _altitude_m(link, system, deadline)
                break
        log.info("%s instance %d: resting altitude %.2f m -> %.2f m (offset %+.2f m asked)", autopilot.name,
                 instance, before, after, offset_m)
        return after
    finally:
        link.close()


def offset_fleet_rest_altitude(fleet: SitlFleet, offset_m: float, *, timeout_s: float = 120.0) -> list[float]:
    """``offset_rest_altitude`` for every instance of a started fleet, in turn (one ground-station port); returns
    the altitudes they read afterwards. An offset of 0 sets nothing."""
    if offset_m == 0.0:
        return []
    return [offset_rest_altitude(fleet.autopilot, instance.number, offset_m, timeout_s=timeout_s)
            for instance in fleet.instances]
