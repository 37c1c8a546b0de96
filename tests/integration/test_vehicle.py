"""The simulated vehicle (``python -m sim.vehicle``) as a real process, driven over loopback UDP.

The client here is written with pymavlink alone (mavutil connections, as a ground station or companion
computer would use them), independent of sim/ and bridge/; one test drives the vehicle with MAVSDK, a standard
client library. Expected behaviour is PX4's (docs/vehicle.md cites the PX4 sources): ports, heartbeat
encoding, command results, the offboard handshake and failsafe, parameters, message requests, signing, and
this project's lockstep protocol. Every test starts its own vehicle on free ports and always stops it.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: mavutil picks the wire version at import time
from pymavlink import mavutil

from sim.cli.process import free_port

MAV = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[2]
G = 9.81
PX4_OFFBOARD = 6 << 16
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)
PX4_AUTO_LAND = (4 << 16) | (6 << 24)
LEVEL = (1.0, 0.0, 0.0, 0.0)
ATTITUDE_AND_THRUST = 7  # ignore the three body rates (what MAVSDK sends)
NO_THRUST = 7 | 64  # thrust ignored: no proof of life on current PX4 (lockstep uses it to advance time)



def quat_roll(roll_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(roll_rad / 2.0), math.sin(roll_rad / 2.0), 0.0, 0.0)


class VehicleProcess:
    """One ``python -m sim.vehicle`` subprocess on free loopback ports; logs and stats go to tmp files."""

    def __init__(self, tmp_path: Path, name: str, *extra: str) -> None:
        self.api_remote = free_port(socket.SOCK_DGRAM)  # where the client listens (PX4 SITL: 14540 + i)
        self.api_local = free_port(socket.SOCK_DGRAM)  # where the vehicle listens (PX4 SITL: 14580 + i)
        self.gcs_remote = free_port(socket.SOCK_DGRAM)
        self.gcs_local = free_port(socket.SOCK_DGRAM)
        self.stats_path = tmp_path / f"{name}-stats.json"
        self.log_path = tmp_path / f"{name}.log"
        cmd = [
            sys.executable,
            "-m",
            "sim.vehicle",
            "--api-remote-port",
            str(self.api_remote),
            "--api-local-port",
            str(self.api_local),
            "--gcs-remote-port",
            str(self.gcs_remote),
            "--gcs-local-port",
            str(self.gcs_local),
            "--stats-file",
            str(self.stats_path),
            *extra,
        ]
        self._log = self.log_path.open("wb")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Signal the process and wait; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        self._log.close()
        return self.proc.returncode

    def stats(self) -> dict[str, Any]:
        return json.loads(self.stats_path.read_text())

    def counters(self) -> dict[str, int]:
        return self.stats()["counters"]

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Callable[..., VehicleProcess]]:
    started: list[VehicleProcess] = []

    def start(*extra: str, name: str = "vehicle") -> VehicleProcess:
        vehicle = VehicleProcess(tmp_path, f"{name}{len(started)}", *extra)
        started.append(vehicle)
        return vehicle

    yield start
    for vehicle in started:
        vehicle.stop()


class Client:
    """A pymavlink-only MAVLink peer listening where the vehicle sends first (``udpin``, like MAVSDK/QGC)."""

    def __init__(self, port: int, key: bytes | None = None, sysid: int = 245, compid: int = 190) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=sysid, source_component=compid
        )
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.statustexts: list[Any] = []
        self.heartbeat: Any = None

    def close(self) -> None:
        self.conn.close()

    def _note(self, msg: Any) -> None:
        if msg.get_type() == "STATUSTEXT":
            self.statustexts.append(msg)
        elif msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.heartbeat = msg

    def recv(self, timeout_s: float) -> Any:
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is not None:
            self._note(msg)
        return msg

    def wait(self, mtype: str, cond: Callable[[Any], bool] | None = None, timeout_s: float = 5.0) -> Any:
        """The next message of a type satisfying cond; fails the test on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.recv(max(0.01, deadline - time.monotonic()))
            if msg is not None and msg.get_type() == mtype and (cond is None or cond(msg)):
                return msg
        raise AssertionError(f"no {mtype} within {timeout_s} s")

    def drain(self, seconds: float) -> list[Any]:
        out = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            msg = self.recv(max(0.005, deadline - time.monotonic()))
            if msg is not None:
                out.append(msg)
        return out

    def command(self, command: int, *params: float, target: int = 1, timeout_s: float = 3.0) -> Any:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.conn.mav.command_long_send(target, 1, command, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout_s)

    def set_mode(self, main: int, sub: int = 0) -> Any:
        return self.command(MAV.MAV_CMD_DO_SET_MODE, 1, main, sub)

    def setpoint(
        self, thrust: float, q: tuple[float, ...] = LEVEL, mask: int = ATTITUDE_AND_THRUST, t_ms: int = 0
    ):
        self.conn.mav.set_attitude_target_send(t_ms, 1, 1, mask, list(q), 0.0, 0.0, 0.0, thrust)

    def stream(
        self, seconds: float, thrust: float, q: tuple[float, ...] = LEVEL, rate_hz: float = 20.0
    ) -> Any:
        """Stream setpoints for a while (receiving meanwhile); returns the last LOCAL_POSITION_NED."""
        last = None
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.setpoint(thrust, q)
            tick = time.monotonic() + 1.0 / rate_hz
            while time.monotonic() < tick:
                msg = self.recv(max(0.002, tick - time.monotonic()))
                if msg is not None and msg.get_type() == "LOCAL_POSITION_NED":
                    last = msg
        return last

    def wait_mode(self, custom_mode: int, timeout_s: float = 4.0) -> Any:
        return self.wait(
            "HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.custom_mode == custom_mode, timeout_s
        )


@pytest.fixture
def connect() -> Iterator[Callable[..., Client]]:
    clients: list[Client] = []

    def make(port: int, **kwargs: Any) -> Client:
        client = Client(port, **kwargs)
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.close()


# ------------------------------------------------------------------------------------------------------------


def test_heartbeat_identifies_a_px4_quadrotor_on_both_links(spawn, connect) -> None:
    vehicle = spawn("--instance", "3")
    api = connect(vehicle.api_remote)
    gcs = connect(vehicle.gcs_remote)
    hb = api.wait("HEARTBEAT", timeout_s=10.0)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (4, 1)  # sysid defaults to instance + 1
    assert hb.type == MAV.MAV_TYPE_QUADROTOR
    assert hb.autopilot == MAV.MAV_AUTOPILOT_PX4
    # disarmed in AUTO.LOITER, as PX4 boots: base_mode 29 (custom | auto | guided | stabilize), 0x03040000
    assert hb.base_mode == 29
    assert hb.custom_mode == 0x03040000
    assert hb.system_status == MAV.MAV_STATE_STANDBY
    assert gcs.wait("HEARTBEAT", timeout_s=5.0).get_srcSystem() == 4
    # the API link carries the high-rate telemetry
    kinds = {m.get_type() for m in api.drain(1.2)}
    assert {
        "ATTITUDE",
        "ATTITUDE_QUATERNION",
        "LOCAL_POSITION_NED",
        "GLOBAL_POSITION_INT",
        "SYS_STATUS",
    } <= kinds
    assert {"GPS_RAW_INT", "EXTENDED_SYS_STATE", "ALTITUDE", "VFR_HUD"} <= kinds
    assert vehicle.stop() == 0


def test_offboard_climb_roll_failsafe_and_setpoints_ignored_outside_offboard(spawn, connect) -> None:
    vehicle = spawn()
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    c.stream(0.5, 0.0)  # PX4 needs the stream before OFFBOARD is useful (and before arming in it)
    assert c.set_mode(6).result == MAV.MAV_RESULT_ACCEPTED
    assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    hb = c.wait_mode(PX4_OFFBOARD)
    assert hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == MAV.MAV_STATE_ACTIVE

    # thrust 0.6 against hover 0.5: a = 0.2 g up; 1.5 s gives about 2.2 m (we only need clearly climbing)
    lpn = c.stream(1.5, 0.6)
    assert lpn.z < -1.0 and lpn.vz < -1.0
    z_before = lpn.z

    # roll right 10 deg with thrust hover / cos(roll): pure sideways acceleration g tan(10 deg) to the East
    roll = math.radians(10.0)
    start = c.stream(0.2, 0.5 / math.cos(roll), quat_roll(roll))
    lpn = c.stream(1.5, 0.5 / math.cos(roll), quat_roll(roll))
    assert lpn.y - start.y > 1.0  # ~0.5 * 1.73 * 1.5^2 = 1.9 m plus the speed gained before
    assert abs(lpn.x) < 0.05
    assert lpn.vy > 1.5
    assert lpn.z < z_before  # still going up (the climb speed is kept, no vertical acceleration)

    # stop streaming: after COM_OF_LOSS_T (1 s) PX4 fails safe to Hold and says so
    c.statustexts.clear()
    hb = c.wait_mode(PX4_AUTO_LOITER, timeout_s=3.0)
    assert hb.system_status == MAV.MAV_STATE_CRITICAL  # vehicle_status.failsafe while armed
    c.drain(0.3)
    assert any("Failsafe" in m.text and m.severity <= MAV.MAV_SEVERITY_WARNING for m in c.statustexts)

    # choose Hold explicitly (the failsafe is over), then setpoints are ignored: it stays in Hold
    assert c.set_mode(4, 3).result == MAV.MAV_RESULT_ACCEPTED
    c.stream(1.0, 1.0)
    hb = c.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1)
    assert hb.custom_mode == PX4_AUTO_LOITER and hb.system_status == MAV.MAV_STATE_ACTIVE
    target = c.wait("ATTITUDE_TARGET")
    assert target.thrust < 0.99  # the hold controller flies, not the full-thrust setpoints
    assert vehicle.stop() == 0
    assert vehicle.counters()["setpoint_not_applied"] > 0


def test_arming_in_offboard_without_stream_is_refused(spawn, connect) -> None:
    vehicle = spawn()
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    # selecting OFFBOARD while disarmed and before any setpoint is accepted (observed on real PX4) ...
    assert c.set_mode(6).result == MAV.MAV_RESULT_ACCEPTED
    hb = c.wait_mode(PX4_OFFBOARD)
    assert hb.base_mode == MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # no offboard control mode yet
    status = c.wait("SYS_STATUS")
    assert status.onboard_control_sensors_present & MAV.MAV_SYS_STATUS_PREARM_CHECK
    assert not status.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_PREARM_CHECK  # not armable
    # ... but arming there is refused (PX4 answers TEMPORARILY_REJECTED for a denied arming transition)
    ack = c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result in (MAV.MAV_RESULT_TEMPORARILY_REJECTED, MAV.MAV_RESULT_DENIED)
    assert (ack.target_system, ack.target_component) == (245, 190)
    c.drain(0.2)
    assert any(m.text.startswith("Arming denied") for m in c.statustexts)
    assert not c.wait("HEARTBEAT").base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    # setpoints with thrust ignored are no proof of life: still refused
    for _ in range(5):
        c.setpoint(0.5, mask=NO_THRUST)
        time.sleep(0.05)
    assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result != MAV.MAV_RESULT_ACCEPTED
    # in Hold it is armable: the prearm bit comes back
    assert c.set_mode(4, 3).result == MAV.MAV_RESULT_ACCEPTED
    status = c.wait(
        "SYS_STATUS", lambda m: m.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_PREARM_CHECK
    )
    assert vehicle.stop() == 0


def test_every_command_is_acknowledged_to_its_sender(spawn, connect) -> None:
    vehicle = spawn()
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    ack = c.command(31999)  # no such command
    assert ack.result == MAV.MAV_RESULT_UNSUPPORTED
    assert (ack.target_system, ack.target_component) == (245, 190)
    # an unknown main mode is accepted without a change (observed on PX4)
    assert c.set_mode(9).result == MAV.MAV_RESULT_ACCEPTED
    assert c.wait("HEARTBEAT").custom_mode == PX4_AUTO_LOITER
    # an unsupported AUTO sub mode is rejected
    assert c.set_mode(4, 1).result == MAV.MAV_RESULT_TEMPORARILY_REJECTED
    # disarming a disarmed vehicle, broadcast target (0) included
    c.conn.mav.command_long_send(0, 0, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    assert c.wait("COMMAND_ACK", lambda m: m.command == 400).result == MAV.MAV_RESULT_ACCEPTED
    # a command for another system gets no answer
    c.conn.mav.command_long_send(77, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    assert not [m for m in c.drain(0.5) if m.get_type() == "COMMAND_ACK"]
    # COMMAND_INT is handled like COMMAND_LONG
    c.conn.mav.command_int_send(1, 1, 0, MAV.MAV_CMD_REQUEST_MESSAGE, 0, 0, 242, 0, 0, 0, 0, 0, 0)
    assert c.wait("COMMAND_ACK", lambda m: m.command == MAV.MAV_CMD_REQUEST_MESSAGE).result == 0
    assert vehicle.stop() == 0
    assert vehicle.counters()["wrong_target"] >= 1


def test_message_requests_and_intervals(spawn, connect) -> None:
    vehicle = spawn("--home", "47.0,8.0,500.0", "--init-ned", "10,0,0")
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    c.conn.mav.command_long_send(1, 1, MAV.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    version = c.wait("AUTOPILOT_VERSION")
    ack = c.wait("COMMAND_ACK", lambda m: m.command == MAV.MAV_CMD_REQUEST_MESSAGE)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED
    for cap in ("MAVLINK2", "COMMAND_INT", "SET_ATTITUDE_TARGET", "PARAM_FLOAT", "MISSION_INT"):
        assert version.capabilities & getattr(MAV, f"MAV_PROTOCOL_CAPABILITY_{cap}"), cap
    home = c.command(MAV.MAV_CMD_REQUEST_MESSAGE, 242) and c.wait("HOME_POSITION")
    # home is where the (disarmed, landed) vehicle is: 10 m North of the origin, flat earth
    assert home.latitude / 1e7 == pytest.approx(47.0 + math.degrees(10.0 / 6371000.0), abs=2e-7)
    assert home.longitude / 1e7 == pytest.approx(8.0, abs=1e-7)
    assert home.altitude == pytest.approx(500000, abs=2)
    assert c.command(MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == MAV.MAV_RESULT_ACCEPTED
    assert c.command(MAV.MAV_CMD_REQUEST_MESSAGE, 12345).result == MAV.MAV_RESULT_DENIED
    # per-message intervals: LOCAL_POSITION_NED from 30 Hz down to 5 Hz, then off; HEARTBEAT cannot change
    ack = c.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 200000)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED
    c.drain(0.3)
    n = sum(m.get_type() == "LOCAL_POSITION_NED" for m in c.drain(2.0))
    assert 7 <= n <= 13
    assert c.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 32, -1).result == MAV.MAV_RESULT_ACCEPTED
    c.drain(0.2)
    assert not [m for m in c.drain(0.6) if m.get_type() == "LOCAL_POSITION_NED"]
    assert c.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 100000).result == MAV.MAV_RESULT_FAILED
    global_pos = c.wait("GLOBAL_POSITION_INT")
    assert global_pos.relative_alt == 0 and global_pos.alt == pytest.approx(500000, abs=2)
    assert vehicle.stop() == 0


def test_parameters_read_set_and_hover_thrust_changes_the_physics(spawn, connect) -> None:
    vehicle = spawn("--lockstep", "--no-ground", "--init-ned", "0,0,-20", "--failsafe", "land")
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    c.conn.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == "MPC_THR_HOVER")
    assert pv.param_value == pytest.approx(0.5) and pv.param_type == MAV.MAV_PARAM_TYPE_REAL32
    count = pv.param_count
    # INT32 parameters travel bytewise (PX4): COM_OBL_RC_ACT = 4 (land) from --failsafe land
    c.conn.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert pv.param_type == MAV.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
    # the whole list, each index once
    c.conn.mav.param_request_list_send(1, 1)
    indices = set()
    deadline = time.monotonic() + 3.0
    while len(indices) < count and time.monotonic() < deadline:
        msg = c.recv(0.2)
        if msg is not None and msg.get_type() == "PARAM_VALUE":
            indices.add(msg.param_index)
    assert indices == set(range(count))
    # set MPC_THR_HOVER = 0.6: answered with the new value ...
    c.conn.mav.param_set_send(1, 1, b"MPC_THR_HOVER", 0.6, MAV.MAV_PARAM_TYPE_REAL32)
    pv = c.wait("PARAM_VALUE", lambda m: m.param_id == "MPC_THR_HOVER")
    assert pv.param_value == pytest.approx(0.6)
    # ... and thrust 0.6 now hovers exactly (lockstep: 2 s of physics, no altitude change)
    for _ in range(6):
        c.setpoint(0.6, t_ms=0)
        time.sleep(0.05)
    assert c.set_mode(6).result == MAV.MAV_RESULT_ACCEPTED
    assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    for t_ms in range(100, 2001, 100):
        c.setpoint(0.6, t_ms=t_ms)
        lpn = c.wait("LOCAL_POSITION_NED", lambda m, t=t_ms: m.time_boot_ms == t)
    assert lpn.z == pytest.approx(-20.0, abs=1e-6) and lpn.vz == pytest.approx(0.0, abs=1e-6)
    # an unknown parameter gets a STATUSTEXT and no value
    c.conn.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, MAV.MAV_PARAM_TYPE_REAL32)
    c.drain(0.3)
    assert any("unknown param" in m.text for m in c.statustexts)
    assert vehicle.stop() == 0


def test_lockstep_advances_time_exactly_and_measures_offboard_loss_in_sim_time(spawn, connect) -> None:
    vehicle = spawn("--lockstep", "--no-ground", "--init-ned", "0,0,-10")
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    # handshake on the wall clock: setpoints stamped 0 at 20 Hz, then OFFBOARD, then arm
    for _ in range(8):
        c.setpoint(0.5, t_ms=0)
        time.sleep(0.05)
    assert c.set_mode(6).result == MAV.MAV_RESULT_ACCEPTED
    assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    c.setpoint(0.55, t_ms=0)  # latch hover * 1.1 at T = 0 (no time passes)
    lpn0 = c.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == 0)
    assert lpn0.z == -10.0
    c.setpoint(0.55, t_ms=1000)  # integrate 1.0 s under the latched setpoint
    lpn = c.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == 1000, timeout_s=2.0)
    att = c.wait("ATTITUDE_QUATERNION", lambda m: m.time_boot_ms == 1000, timeout_s=2.0)
    # closed form: a = g (0.55 / 0.5 - 1) = 0.981 m/s^2 up; z = -10 - a / 2, vz = -a; float32 on the wire
    assert lpn.z == pytest.approx(-10.0 - 0.5 * 0.1 * G, abs=2e-6)
    assert lpn.vz == pytest.approx(-0.1 * G, abs=1e-6)
    assert (att.q1, att.q2, att.q3, att.q4) == pytest.approx(LEVEL, abs=1e-7)
    # a stale stamp is ignored (no reply), the same stamp only latches
    c.setpoint(1.0, t_ms=500)
    c.setpoint(0.5, t_ms=1000)
    same = c.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == 1000, timeout_s=2.0)
    assert same.z == pytest.approx(lpn.z, abs=1e-9)
    # a slow client (1.5 s of wall time, more than COM_OF_LOSS_T) does not trigger the failsafe
    c.drain(1.5)
    assert c.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1).custom_mode == PX4_OFFBOARD
    # hover latched at 1000; 1.1 s of sim time without proof of life (thrust ignored) -> failsafe at 2000
    c.setpoint(0.5, mask=NO_THRUST, t_ms=1500)
    c.setpoint(0.5, mask=NO_THRUST, t_ms=2100)
    last = c.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == 2100, timeout_s=2.0)
    assert last.z < lpn.z  # kept climbing until the failsafe, then the hold controller brakes
    c.wait_mode(PX4_AUTO_LOITER, timeout_s=3.0)
    c.drain(0.2)
    assert any("Failsafe" in m.text for m in c.statustexts)
    assert vehicle.stop() == 0
    stats = vehicle.stats()
    assert stats["counters"]["setpoint_stale"] == 1
    assert stats["sim_time_s"] == pytest.approx(2.1)
    assert stats["mode_changes"][-1] == [pytest.approx(2.0), "Hold"]  # exactly at 1000 ms + COM_OF_LOSS_T


def test_px4_profile_delays_and_lags_the_attitude_and_hovers_below_its_parameter(spawn, connect) -> None:
    # the profile's estimator noise off: this test checks the delay, lag and hover thrust to float32 precision
    vehicle = spawn(
        "--profile", "px4", "--lockstep", "--no-ground", "--init-ned", "0,0,-10", "--estimator-noise-scale", "0"
    )
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    c.conn.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "MPC_THR_HOVER").param_value == pytest.approx(0.5)
    for _ in range(8):
        c.setpoint(0.49, t_ms=0)  # the true hover thrust of the px4 profile (0.98 x MPC_THR_HOVER)
        time.sleep(0.05)
    assert c.set_mode(6).result == MAV.MAV_RESULT_ACCEPTED
    assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    c.setpoint(0.49, t_ms=1000)
    lpn = c.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == 1000, timeout_s=2.0)
    assert lpn.z == pytest.approx(-10.0, abs=1e-5) and lpn.vz == pytest.approx(0.0, abs=1e-6)  # 0.49 hovers
    roll = math.radians(20.0)
    c.setpoint(0.49, q=quat_roll(roll), t_ms=1000)  # latched at 1.0 s, acts 80 ms later
    c.setpoint(0.49, q=quat_roll(roll), t_ms=1080)
    att = c.wait("ATTITUDE", lambda m: m.time_boot_ms == 1080, timeout_s=2.0)
    assert att.roll == pytest.approx(0.0, abs=1e-6)  # still level after the delay
    c.setpoint(0.49, q=quat_roll(roll), t_ms=1160)
    att = c.wait("ATTITUDE", lambda m: m.time_boot_ms == 1160, timeout_s=2.0)
    # one lag time constant (80 ms) after the delay: 1 - e^-1 of the step (float32 on the wire)
    assert att.roll == pytest.approx(roll * (1.0 - math.exp(-1.0)), abs=1e-5)
    assert vehicle.stop() == 0


def test_lockstep_takeoff_hold_land_and_auto_disarm(spawn, connect) -> None:
    vehicle = spawn("--lockstep")
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    # armed in Hold on the ground: it stays there, motors idle
    assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    assert c.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result == 0

    def advance_to(t_end_ms: int, start_ms: int) -> Any:
        msg = None
        for t_ms in range(start_ms, t_end_ms + 1, 100):  # thrust ignored: time passes, nothing is commanded
            c.setpoint(0.0, mask=NO_THRUST, t_ms=t_ms)
            msg = c.wait("LOCAL_POSITION_NED", lambda m, t=t_ms: m.time_boot_ms == t)
        return msg

    lpn = advance_to(5000, 100)
    assert lpn.z == pytest.approx(-2.5, abs=0.3)  # MIS_TAKEOFF_ALT above the ground
    c.wait_mode(PX4_AUTO_LOITER)  # takeoff done -> Hold
    # in flight, OFFBOARD without a live stream is refused
    assert c.set_mode(6).result == MAV.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.command(MAV.MAV_CMD_NAV_LAND).result == MAV.MAV_RESULT_ACCEPTED
    c.wait_mode(PX4_AUTO_LAND)
    # 2.5 m at 0.7 m/s, idle at touchdown, landed after LNDMC_TRIG_TIME (1 s), disarmed 2 s later
    lpn = advance_to(14000, 5100)
    assert lpn.z == pytest.approx(0.0, abs=1e-9)
    hb = c.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and not m.base_mode & 128, timeout_s=3.0)
    assert hb.custom_mode == PX4_AUTO_LOITER  # back to the last mode that allows arming, as PX4
    c.drain(0.2)
    texts = [m.text for m in c.statustexts]
    assert "Landing detected" in texts and "Disarmed by landing" in texts
    assert vehicle.stop() == 0


def test_measurement_noise_is_seeded_and_depends_only_on_the_stamp(spawn, connect) -> None:
    args = ("--lockstep", "--no-ground", "--init-ned", "0,0,-10", "--noise-std", "0.2", "--seed", "42")
    readings = []
    for name in ("a", "b"):
        vehicle = spawn(*args, name=name)
        c = connect(vehicle.api_remote)
        c.wait("HEARTBEAT", timeout_s=10.0)
        zs = []
        for t_ms in (0, 0, 100):  # stamp 0 twice: the same noise; then a new stamp, new noise
            c.setpoint(0.0, mask=NO_THRUST, t_ms=t_ms)
            zs.append(c.wait("LOCAL_POSITION_NED", lambda m, t=t_ms: m.time_boot_ms == t).z)
        readings.append(zs)
        assert vehicle.stop() == 0
    assert readings[0] == readings[1]  # same seed, same stamps: the same numbers in another process
    z0, z0_again, z1 = readings[0]
    assert z0 == z0_again and z0 != -10.0 and z1 != z0
    assert abs(z0 + 10.0) < 1.0  # 5 sigma


def test_signing_rejects_unsigned_and_forged_traffic(spawn, connect, tmp_path: Path) -> None:
    key = bytes(range(32))
    key_file = tmp_path / "key.hex"
    key_file.write_text(key.hex() + "\n")
    vehicle = spawn("--signing-key", str(key_file))
    signed = connect(vehicle.api_remote, key=key)
    hb = signed.wait("HEARTBEAT", timeout_s=10.0)
    assert hb._signed  # the vehicle signs what it sends (the client rejects unsigned frames)
    # an unsigned peer: its commands and setpoints are ignored
    unsigned = mavutil.mavlink_connection(f"udpout:127.0.0.1:{vehicle.api_local}", source_system=246)
    forged = mavutil.mavlink_connection(f"udpout:127.0.0.1:{vehicle.api_local}", source_system=247)
    forged.setup_signing(bytes(32), sign_outgoing=True)  # the wrong key
    try:
        for peer in (unsigned, forged):
            peer.mav.command_long_send(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            for _ in range(5):
                peer.mav.set_attitude_target_send(0, 1, 1, 7, list(LEVEL), 0, 0, 0, 0.6)
            # The vehicle answers on the API link, where the signed client listens (not to the peer's port):
            # each peer in turn must get no ACK of its arm command there, and leave the vehicle disarmed.
            seen = signed.drain(1.2)  # > 1 s: at least one heartbeat after the attempt
            assert not [m for m in seen if m.get_type() == "COMMAND_ACK"], peer.source_system
            beats = [m for m in seen if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
            assert beats and not beats[-1].base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED, peer.source_system
    finally:
        unsigned.close()
        forged.close()
    # the signed client flies
    signed.stream(0.4, 0.0)
    assert signed.set_mode(6).result == MAV.MAV_RESULT_ACCEPTED
    assert signed.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    assert signed.stream(1.0, 0.6).z < -0.2
    assert vehicle.stop() == 0
    counters = vehicle.counters()
    assert counters["unsigned_rejected"] >= 6
    assert counters["bad_signature"] >= 6
    assert "0123456789abcdef" not in vehicle.log() and key.hex() not in vehicle.log()


def test_garbage_is_counted_and_never_crashes_the_vehicle(spawn, connect) -> None:
    vehicle = spawn()
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    rng = random.Random(1234)
    good = MAV.MAVLink(None, srcSystem=245, srcComponent=190)
    cmd = good.command_long_encode(1, 1, MAV.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0).pack(good)
    wrong_target = good.command_long_encode(99, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0).pack(good)
    bad_crc = bytearray(cmd)
    bad_crc[-1] ^= 0xFF
    unknown_id = bytes([0xFD, 1, 0, 0, 7, 245, 190, 0x60, 0xEA, 0x00, 0x55, 0x12, 0x34])  # msgid 60000
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        target = ("127.0.0.1", vehicle.api_local)
        for i in range(300):
            raw.sendto(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))), target)
            if i % 50 == 49:
                time.sleep(
                    0.02
                )  # paced: a loopback burst could overflow the socket buffer and drop datagrams
        for cut in (1, 5, 11, len(cmd) - 1):
            raw.sendto(cmd[:cut], target)
        raw.sendto(bytes(bad_crc), target)
        raw.sendto(wrong_target, target)
        raw.sendto(unknown_id, target)
        raw.sendto(b"", target)
        raw.sendto(b"\xfd" * 2000, target)
    # still alive and answering
    c.drain(0.3)
    ack = c.command(MAV.MAV_CMD_REQUEST_MESSAGE, 242)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED
    assert vehicle.proc.poll() is None
    assert vehicle.stop() == 0
    counters = vehicle.counters()
    assert counters["bad_prefix"] > 0
    assert counters["truncated"] >= 4
    assert counters["bad_crc"] >= 1
    assert counters["wrong_target"] == 1
    assert counters["unknown_message_id"] >= 1
    assert counters.get("handler_error", 0) == 0


def test_sigterm_and_sigint_stop_cleanly(spawn, connect) -> None:
    for sig, name in ((signal.SIGTERM, "SIGTERM"), (signal.SIGINT, "SIGINT")):
        vehicle = spawn()
        c = connect(vehicle.api_remote)
        c.wait("HEARTBEAT", timeout_s=10.0)
        t0 = time.monotonic()
        assert vehicle.stop(sig) == 0
        assert time.monotonic() - t0 < 2.0
        assert f"stopping: received {name}" in vehicle.log()
        assert vehicle.stats()["stop_reason"] == f"received {name}"


def test_mavsdk_discovers_arms_and_flies_offboard_attitude(spawn) -> None:
    pytest.importorskip("mavsdk", reason="MAVSDK 4.x (pip install mavsdk) is not installed")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import Attitude
    from mavsdk.plugins.telemetry import FlightMode, LandedState

    vehicle = spawn("--no-gcs")

    async def first(gen: Any) -> Any:
        async for item in gen:
            return item

    async def scenario() -> None:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{vehicle.api_remote}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None
            telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            health = await asyncio.wait_for(first(telemetry.subscribe_health()), 10.0)
            assert health.is_armable and health.is_global_position_ok and health.is_local_position_ok
            assert (
                await asyncio.wait_for(first(telemetry.subscribe_landed_state()), 5.0)
                == LandedState.ON_GROUND
            )
            position = await asyncio.wait_for(first(telemetry.subscribe_position()), 5.0)
            assert position.latitude_deg == pytest.approx(47.397742, abs=1e-6)
            euler = await asyncio.wait_for(first(telemetry.subscribe_attitude_euler()), 5.0)
            assert euler.roll_deg == pytest.approx(0.0, abs=1e-6)
            await action.arm()
            await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.6))
            await offboard.start()
            assert (
                await asyncio.wait_for(first(telemetry.subscribe_flight_mode()), 5.0) == FlightMode.OFFBOARD
            )
            await asyncio.sleep(1.5)
            pv = await asyncio.wait_for(first(telemetry.subscribe_position_velocity_ned()), 5.0)
            assert pv.position.down_m < -0.5 and pv.velocity.down_m_s < -0.5  # climbing
            assert await asyncio.wait_for(first(telemetry.subscribe_in_air()), 5.0)
            await offboard.stop()  # MAVSDK asks for Hold
            await asyncio.sleep(1.2)
            assert await asyncio.wait_for(first(telemetry.subscribe_flight_mode()), 5.0) == FlightMode.HOLD

    asyncio.run(asyncio.wait_for(scenario(), 60.0))
    assert vehicle.stop() == 0
