"""``python -m sim.vehicle --profile ardupilot`` speaks as ArduCopter: a pymavlink ground station and the real
bridge (``bridge.link.MavlinkVehicleLink`` with ``autopilot="ardupilot"``) talk to it over UDP.

What ArduCopter does is taken from the recordings ``arducopter-ex2_one`` and ``arducopter-field1-liftoff-breach``
(HEARTBEAT 81 / 209 in GUIDED_NOGPS, PARAM_VALUE types and index 65535, nothing streamed before
SET_MESSAGE_INTERVAL) and from ArduPilot's sources (``docs/vehicle.md``, ArduCopter profile).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.integration.test_vehicle import MAV, Client, VehicleProcess

ARDUPILOT_ARGS = ("--profile", "ardupilot", "--ekf-gps-delay-s", "1.5", "--no-gcs")
GUIDED_NOGPS, STABILIZE = 20, 0
ARDUCOPTER_TRUE_HOVER = 0.367  # the profile's true hover thrust (identified on arducopter-ex2_one)


@pytest.fixture
def closer() -> Iterator[contextlib.ExitStack]:
    with contextlib.ExitStack() as stack:
        yield stack


def _read(client: Client, name: str):
    client.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
    return client.wait("PARAM_VALUE", lambda m: m.param_id == name)


def test_heartbeat_params_streams_and_modes_are_arducopters(tmp_path: Path, closer: contextlib.ExitStack) -> None:
    started = time.monotonic()
    vehicle = VehicleProcess(tmp_path, "copter", *ARDUPILOT_ARGS)
    closer.callback(vehicle.stop)
    gcs = Client(vehicle.api_remote)
    closer.callback(gcs.close)
    hb = gcs.wait("HEARTBEAT", timeout_s=10.0)
    assert hb.autopilot == MAV.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == MAV.MAV_TYPE_QUADROTOR
    assert (hb.custom_mode, hb.base_mode, hb.system_status) == (STABILIZE, 81, MAV.MAV_STATE_STANDBY)  # boots there
    # nothing but the heartbeat until asked
    assert {m.get_type() for m in gcs.drain(1.2)} <= {"HEARTBEAT", "STATUSTEXT"}
    # parameters as ArduPilot names and encodes them: C-cast integers of their own types; a read by name is
    # answered with param_index 65535 (recorded)
    guid = _read(gcs, "GUID_OPTIONS")
    assert (guid.param_value, guid.param_type, guid.param_index) == (0.0, MAV.MAV_PARAM_TYPE_INT32, 65535)
    boost = _read(gcs, "ATC_ANGLE_BOOST")
    assert (boost.param_value, boost.param_type) == (1.0, MAV.MAV_PARAM_TYPE_INT8)
    hover = _read(gcs, "MOT_THST_HOVER")
    assert hover.param_type == MAV.MAV_PARAM_TYPE_REAL32 and hover.param_value == pytest.approx(0.39)
    gcs.conn.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)  # PX4's name is not there
    gcs.wait("STATUSTEXT", lambda m: "unknown param: MPC_THR_HOVER" in m.text)
    for bad in (8.5, 1e30, math.nan, -1.0):  # not an integer, out of range, not finite: refused, unchanged
        gcs.conn.mav.param_set_send(1, 1, b"GUID_OPTIONS", bad, MAV.MAV_PARAM_TYPE_INT32)
        assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_OPTIONS").param_value == 0.0
    gcs.conn.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, MAV.MAV_PARAM_TYPE_INT32)  # what the bridge sets
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_OPTIONS").param_value == 8.0
    # the position exists only once the EKF uses GPS (--ekf-gps-delay-s 1.5; real ArduCopter SITL ~41 s)
    assert gcs.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 20000).result == MAV.MAV_RESULT_ACCEPTED
    gcs.wait("STATUSTEXT", lambda m: m.text == "EKF3 IMU0 is using GPS", timeout_s=5.0)
    lpn = gcs.wait("LOCAL_POSITION_NED", timeout_s=2.0)
    assert time.monotonic() - started >= 1.5 and abs(lpn.z) < 1e-6
    # REQUEST_DATA_STREAM (the older way) starts a group: EXTRA1 carries ATTITUDE
    gcs.conn.mav.request_data_stream_send(1, 1, MAV.MAV_DATA_STREAM_EXTRA1, 10, 1)
    gcs.wait("ATTITUDE", timeout_s=2.0)
    # DO_SET_MODE: param2 is the mode number; an unknown one FAILS, as on ArduPilot
    assert gcs.command(MAV.MAV_CMD_DO_SET_MODE, 1, 99).result == MAV.MAV_RESULT_FAILED
    # bad input is refused and counted, never a crash: a NaN mode, no CUSTOM_MODE_ENABLED, an unknown stream
    # group at an absurd rate, a quaternion that is not unit length (ArduPilot's 1e-3 rule)
    assert gcs.command(MAV.MAV_CMD_DO_SET_MODE, 1, math.nan).result == MAV.MAV_RESULT_FAILED
    assert gcs.command(MAV.MAV_CMD_DO_SET_MODE, 0, GUIDED_NOGPS).result == MAV.MAV_RESULT_FAILED
    gcs.conn.mav.request_data_stream_send(1, 1, 200, 65535, 1)
    gcs.conn.mav.set_attitude_target_send(0, 1, 1, 7, [1.01, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5)
    assert gcs.command(MAV.MAV_CMD_DO_SET_MODE, 1, GUIDED_NOGPS).result == MAV.MAV_RESULT_ACCEPTED
    hb = gcs.wait_mode(GUIDED_NOGPS)
    assert hb.base_mode == 81  # recorded: GUIDED_NOGPS disarmed
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    assert gcs.wait("HEARTBEAT", lambda m: m.base_mode == 209 and m.custom_mode == GUIDED_NOGPS)  # armed, recorded
    assert vehicle.stop() == 0
    counters = vehicle.counters()
    assert counters["data_stream_unknown"] == 1 and counters["setpoint_invalid"] == 1, counters


def test_guided_nogps_ground_unloading_flight_and_setpoint_timeout(
    tmp_path: Path, closer: contextlib.ExitStack
) -> None:
    vehicle = VehicleProcess(tmp_path, "copter", *ARDUPILOT_ARGS, "--ekf-gps-delay-s", "0")
    closer.callback(vehicle.stop)
    c = Client(vehicle.api_remote)
    closer.callback(c.close)
    c.wait("HEARTBEAT", timeout_s=10.0)
    c.conn.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, MAV.MAV_PARAM_TYPE_INT32)
    c.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_OPTIONS")
    assert c.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 20000).result == MAV.MAV_RESULT_ACCEPTED
    assert c.set_mode(GUIDED_NOGPS).result == MAV.MAV_RESULT_ACCEPTED
    assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    # armed on the ground just below the true hover (0.367): the EKF altitude rises as the thrust unloads the
    # ground, by up to 0.12 m (recorded +0.05 to +0.12 m before lift-off); the vehicle itself does not move
    on_ground = c.stream(1.0, 0.36)
    assert on_ground is not None and -0.12 <= on_ground.z <= -0.10, on_ground
    assert c.heartbeat.system_status == MAV.MAV_STATE_STANDBY  # ArduCopter: STANDBY until it is in the air
    climbing = c.stream(1.0, 0.42)  # 0.42 / 0.367 of the weight: ~1.4 m/s^2 up
    assert climbing.z < -0.3 and climbing.vz < -0.8, climbing
    c.stream(1.0, ARDUCOPTER_TRUE_HOVER)  # climbs on at that speed
    # the stream stops: GUID_TIMEOUT (3 s) later it levels and holds, armed, still in GUIDED_NOGPS
    c.drain(4.5)
    held = c.drain(1.5)
    positions = [m for m in held if m.get_type() == "LOCAL_POSITION_NED"]
    assert positions and abs(positions[-1].vz) < 0.2, positions[-1:]
    assert c.heartbeat.custom_mode == GUIDED_NOGPS and c.heartbeat.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert c.heartbeat.system_status == MAV.MAV_STATE_ACTIVE
    assert vehicle.stop() == 0


def test_the_bridge_flies_the_ardupilot_profile_unchanged(tmp_path: Path, closer: contextlib.ExitStack) -> None:
    from bridge.link import MavlinkVehicleLink

    vehicle = VehicleProcess(tmp_path, "copter", *ARDUPILOT_ARGS)
    closer.callback(vehicle.stop)
    link = MavlinkVehicleLink(
        url=f"udpin:127.0.0.1:{vehicle.api_remote}", autopilot="ardupilot", mass_kg=2.0, pre_stream_s=0.5
    )
    closer.callback(link.close)
    link.start(timeout_s=20.0)  # heartbeat check, streams asked for, GUID_OPTIONS set, GUIDED_NOGPS
    status = link.status()
    assert status["mode"] == "GUIDED_NOGPS" and not status["armed"], (status, vehicle.log())
    link.arm(timeout_s=10.0)
    assert link.status()["armed"]
    start = link.state()
    assert start is not None
    link.command(np.array([2.0, 0.0, 0.0, 0.0]))  # u_F = +2 N: climb

    def climbed() -> bool:
        s = link.state()
        return s is not None and s[2] > start[2] + 0.5  # NWU: z up

    deadline = time.monotonic() + 6.0
    while not climbed() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert climbed(), (link.state(), vehicle.log())
    link.command(np.array([0.0, 0.0, 0.0, 0.0]))
    link.close()
    assert "param GUID_OPTIONS set to 8" in vehicle.log()  # the bridge made thrust mean thrust
