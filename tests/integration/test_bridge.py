"""MavlinkVehicleLink against a scripted MAVLink peer on loopback UDP (real sockets, free ports).

The peer (`FakeAutopilot`, written here with pymavlink, independent of bridge/ and sim/) behaves like the
parts of PX4 / ArduPilot the bridge relies on (docs/field.md): heartbeats from component
1 with PX4's or ArduCopter's mode encoding, COMMAND_ACK for every COMMAND_LONG, PARAM_VALUE answers, PX4's
offboard-loss failsafe (leave OFFBOARD for AUTO.LOITER once setpoints stop for COM_OF_LOSS_T while armed),
ArduPilot's silence until SET_MESSAGE_INTERVAL, and the project's lockstep protocol. It records everything
the bridge sends. Its heartbeat is 4 Hz instead of 1 Hz only to keep the file fast.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import random
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: it picks the wire version at import time
from pymavlink import mavutil

from agents.errors import VehicleLost
from bridge.link import HandshakeTimeout, LinkSetupError, MavlinkVehicleLink
from sim.cli.process import free_port

MAV = mavutil.mavlink
MASS_KG = 2.618
G_MPS2 = 9.81
PX4_OFFBOARD = 6 << 16
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)
PX4_AUTO_LAND = (4 << 16) | (6 << 24)
PX4_POSCTL = 3 << 16
PX4_POSITION_NED = ((1.0, 2.0, -3.0), (0.1, 0.2, -0.3))  # (x, y, z) m, (vx, vy, vz) m/s, fixed in realtime



def wait_for(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def lockstep_position_ned(t_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The fake's lockstep trajectory: constant velocity (0.5, -0.2, -0.1) m/s NED from (0, 0, -1) m."""
    return (0.5 * t_s, -0.2 * t_s, -1.0 - 0.1 * t_s), (0.5, -0.2, -0.1)


def rotate_by_quaternion(q: list[float], v: np.ndarray) -> np.ndarray:
    """v' = q v q* (Hamilton), body FRD -> NED for SET_ATTITUDE_TARGET.q; written out independently."""
    w, x, y, z = (float(c) for c in q)
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r @ v


def paper_r(phi: float, theta: float, psi: float) -> np.ndarray:
    """r(phi, theta, psi) of the paper (NWU), straight from its formula."""
    return np.array(
        [
            math.cos(psi) * math.sin(theta) * math.cos(phi) + math.sin(psi) * math.sin(phi),
            math.sin(psi) * math.sin(theta) * math.cos(phi) - math.cos(psi) * math.sin(phi),
            math.cos(theta) * math.cos(phi),
        ]
    )


def setpoints_since_command(fake: FakeAutopilot, t_command_s: float, count: int) -> list[Any]:
    """The SET_ATTITUDE_TARGETs of a new (tilted) command, after the level ones still in flight at the call.

    Frames sent just before command() may be received just after it; none may follow the first new one.
    """
    assert wait_for(lambda: len(fake.messages("SET_ATTITUDE_TARGET", since_s=t_command_s)) >= count + 2, 1.0)
    msgs = [m for _, m in fake.messages("SET_ATTITUDE_TARGET", since_s=t_command_s)]
    is_level = [bool(np.allclose(m.q, [1, 0, 0, 0], atol=1e-6)) for m in msgs]
    first_new = is_level.index(False)
    assert not any(is_level[first_new:]), "a setpoint older than the command was sent after it"
    return msgs[first_new:]


class FakeAutopilot:
    """A scripted PX4 / ArduPilot on udpout toward the bridge, which listens (as on PX4's API port)."""

    def __init__(
        self,
        bridge_port: int,
        *,
        url: str | None = None,
        autopilot: str = "px4",
        params: dict[str, tuple[float, int]] | None = None,
        lockstep: bool = False,
        signing_key: bytes | None = None,
        heartbeat_hz: float = 4.0,
        telemetry_hz: float = 30.0,
        offboard_loss_s: float = 1.0,
        armed: bool = False,
        custom_mode: int = 0,
    ) -> None:
        self.autopilot = autopilot
        self.params = dict(params or {})
        self.lockstep = lockstep
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.telemetry_period_s = 1.0 / telemetry_hz
        self.offboard_loss_s = offboard_loss_s
        self.conn = mavutil.mavlink_connection(
            url or f"udpout:127.0.0.1:{bridge_port}", source_system=1, source_component=1
        )
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None, link_id=7)
        self.lock = threading.Lock()
        self.received: list[tuple[float, Any]] = []
        self.bad_data: list[Any] = []
        self.custom_mode = custom_mode  # 0: PX4 no main mode yet; ArduCopter STABILIZE
        self.armed = armed
        self.position_ned = PX4_POSITION_NED  # realtime telemetry; a test may move the vehicle
        self.attitude_q = (1.0, 0.0, 0.0, 0.0)  # ATTITUDE_QUATERNION [w, x, y, z], NED -> FRD
        self.heartbeats_on = True
        self.telemetry_on = autopilot == "px4"  # ArduPilot streams nothing until asked
        self.mute = False  # lockstep: receive but do not answer
        self.sim_time_ms = 0
        self.sent_stamps_ms: list[int] = []  # realtime LOCAL_POSITION_NED stamps, on this host's monotonic clock
        self.last_setpoint_s: float | None = None
        self.failsafes = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    # What the bridge sent.
    def messages(self, msg_type: str, since_s: float = 0.0) -> list[tuple[float, Any]]:
        with self.lock:
            return [(t, m) for t, m in self.received if m.get_type() == msg_type and t >= since_s]

    def commands(self, command: int) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in self.messages("COMMAND_LONG") if m.command == command]

    def drop_tcp_client(self) -> None:
        """tcpin only: close the accepted connection, as a restarting SITL does; it accepts again later."""
        port, self.conn.port = self.conn.port, None
        self.conn.fd = self.conn.listen.fileno()
        port.close()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)
        self.conn.close()

    # The vehicle.
    def _in_control_mode(self) -> bool:
        if self.autopilot == "px4":
            return (self.custom_mode >> 16) & 0xFF == 6
        return self.custom_mode == 20

    def _send_heartbeat(self) -> None:
        base_mode = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            MAV.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        )
        autopilot = MAV.MAV_AUTOPILOT_PX4 if self.autopilot == "px4" else MAV.MAV_AUTOPILOT_ARDUPILOTMEGA
        self.conn.mav.heartbeat_send(
            MAV.MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode,
            self.custom_mode,
            MAV.MAV_STATE_ACTIVE if self.armed else MAV.MAV_STATE_STANDBY,
        )

    def _send_telemetry(self) -> None:
        if self.lockstep:
            (x, y, z), (vx, vy, vz) = lockstep_position_ned(self.sim_time_ms / 1000.0)
            stamp_ms = self.sim_time_ms
        else:
            (x, y, z), (vx, vy, vz) = self.position_ned
            stamp_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
            self.sent_stamps_ms.append(stamp_ms)
        self.conn.mav.local_position_ned_send(stamp_ms, x, y, z, vx, vy, vz)
        self.conn.mav.attitude_quaternion_send(stamp_ms, *self.attitude_q, 0.0, 0.0, 0.0)

    def _ack(self, msg: Any, result: int) -> None:
        self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _param_value(self, name: str) -> None:
        value, param_type = self.params[name]
        self.conn.mav.param_value_send(name.encode(), value, param_type, len(self.params), 0)

    def _on_message(self, msg: Any) -> None:
        msg_type = msg.get_type()
        if msg_type == "BAD_DATA":
            self.bad_data.append(msg)
            return
        now_s = time.monotonic()
        with self.lock:
            self.received.append((now_s, msg))
        if msg_type == "COMMAND_LONG":
            if msg.command == MAV.MAV_CMD_DO_SET_MODE:
                if self.autopilot == "px4":
                    self.custom_mode = (int(msg.param2) << 16) | (int(msg.param3) << 24)
                else:
                    self.custom_mode = int(msg.param2)
                self._ack(msg, MAV.MAV_RESULT_ACCEPTED)
            elif msg.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = msg.param1 == 1.0
                self._ack(msg, MAV.MAV_RESULT_ACCEPTED)
            elif msg.command == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
                if int(msg.param1) == MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                    self.telemetry_period_s = msg.param2 / 1e6
                    self.telemetry_on = True
                self._ack(msg, MAV.MAV_RESULT_ACCEPTED)
            else:
                self._ack(msg, MAV.MAV_RESULT_UNSUPPORTED)
        elif msg_type == "PARAM_REQUEST_READ":
            if msg.param_id in self.params:
                self._param_value(msg.param_id)
        elif msg_type == "PARAM_SET":
            self.params[msg.param_id] = (msg.param_value, msg.param_type)
            self._param_value(msg.param_id)
        elif msg_type == "SET_ATTITUDE_TARGET":
            self.last_setpoint_s = now_s
            if self.lockstep and not self.mute:
                # Advance from sim time to the stamp under the latched setpoint, latch, answer stamped.
                self.sim_time_ms = max(self.sim_time_ms, msg.time_boot_ms)
                self._send_telemetry()

    def _run(self) -> None:
        next_heartbeat_s = next_telemetry_s = time.monotonic()
        while not self.stop.is_set():
            readable, _, _ = select.select([self.conn.fd], [], [], 0.005)
            if readable:
                while (msg := self.conn.recv_msg()) is not None:
                    self._on_message(msg)
            now_s = time.monotonic()
            if self.heartbeats_on and now_s >= next_heartbeat_s:
                self._send_heartbeat()
                next_heartbeat_s = now_s + self.heartbeat_period_s
            if self.telemetry_on and not self.lockstep and now_s >= next_telemetry_s:
                self._send_telemetry()
                next_telemetry_s = now_s + self.telemetry_period_s
            # PX4: armed in OFFBOARD and no setpoint for COM_OF_LOSS_T -> failsafe to AUTO.LOITER (Hold).
            stream_lost = self.last_setpoint_s is None or now_s - self.last_setpoint_s > self.offboard_loss_s
            if self.autopilot == "px4" and self.armed and self._in_control_mode() and stream_lost:
                self.custom_mode = PX4_AUTO_LOITER
                self.failsafes += 1


@pytest.fixture
def closer() -> Iterator[contextlib.ExitStack]:
    with contextlib.ExitStack() as stack:
        yield stack


def make_pair(
    closer: contextlib.ExitStack, *, peer: dict[str, Any] | None = None, **link_settings: Any
) -> tuple[MavlinkVehicleLink, FakeAutopilot]:
    port = free_port(socket.SOCK_DGRAM)
    settings: dict[str, Any] = {
        "url": f"udpin:127.0.0.1:{port}",
        "autopilot": "px4",
        "mass_kg": MASS_KG,
        "gravity_mps2": G_MPS2,
        "pre_stream_s": 0.3,
        # The fake's position does not integrate its velocity (a fixed sample): the consistency filter would
        # correct the velocity toward zero, as it should; these tests check the conversions, so it is off here
        # (tests/unit/test_velocity_consistency.py and the simulated-vehicle tests run it).
        "velocity_consistency_rad_s": None,
    }
    settings.update(link_settings)
    link = MavlinkVehicleLink(**settings)
    closer.callback(link.close)
    peer_args: dict[str, Any] = {"params": {"MPC_THR_HOVER": (0.42, MAV.MAV_PARAM_TYPE_REAL32)}}
    peer_args.update(peer or {})
    fake = FakeAutopilot(port, autopilot=settings["autopilot"], **peer_args)
    closer.callback(fake.close)
    return link, fake


def test_start_without_a_vehicle_times_out_naming_the_step(closer: contextlib.ExitStack) -> None:
    link = MavlinkVehicleLink(url=f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}", autopilot="px4", mass_kg=MASS_KG)
    closer.callback(link.close)
    with pytest.raises(HandshakeTimeout) as excinfo:
        link.start(timeout_s=0.5)
    assert excinfo.value.step == "heartbeat"
    assert isinstance(excinfo.value, VehicleLost)


def test_px4_handshake_order_stream_rate_and_conventions(closer: contextlib.ExitStack) -> None:
    link, fake = make_pair(closer, pre_stream_s=1.0)  # the default, PX4's > 1 s of proof of life
    link.start(timeout_s=10.0)
    # start() selects OFFBOARD (PX4 accepts it disarmed) and streams, but does not arm: arm() does, when the
    # follower's closed loop is about to start.
    assert fake.commands(MAV.MAV_CMD_COMPONENT_ARM_DISARM) == []
    status = link.status()
    assert status["ready"] and status["mode"] == "OFFBOARD" and not status["armed"] and not status["engaged"]
    assert status["streaming"]
    link.arm(timeout_s=5.0)

    # Order: setpoints streamed (for pre_stream_s) before DO_SET_MODE(1, 6, 0), then ARM(1).
    setpoints = fake.messages("SET_ATTITUDE_TARGET")
    ((t_mode, set_mode),) = fake.commands(MAV.MAV_CMD_DO_SET_MODE)
    ((t_arm, arm),) = fake.commands(MAV.MAV_CMD_COMPONENT_ARM_DISARM)
    assert setpoints and setpoints[0][0] < t_mode < t_arm
    assert (set_mode.param1, set_mode.param2, set_mode.param3) == (1.0, 6.0, 0.0)
    assert arm.param1 == 1.0
    assert fake.commands(MAV.MAV_CMD_SET_MESSAGE_INTERVAL) == []  # PX4 streams by itself: nothing to ask
    before_mode = [t for t, _ in setpoints if t < t_mode]
    assert before_mode[-1] - before_mode[0] >= 0.9 and len(before_mode) >= 18
    status = link.status()
    assert status["engaged"] and status["mode"] == "OFFBOARD" and status["armed"]
    assert status["hover_thrust"] == pytest.approx(0.42, abs=1e-7)  # a float32 parameter
    assert status["hover_thrust_source"] == "MPC_THR_HOVER"
    # The bridge announces itself as an onboard computer, component 191.
    hb = [m for _, m in fake.messages("HEARTBEAT")]
    assert hb and hb[0].type == MAV.MAV_TYPE_ONBOARD_CONTROLLER and hb[0].get_srcComponent() == 191

    # u_F = 0, level: hover thrust, identity quaternion, type_mask 7, at >= 20 Hz.
    link.command(np.zeros(4))
    t0 = time.monotonic()
    time.sleep(2.1)
    window = fake.messages("SET_ATTITUDE_TARGET", since_s=t0 + 0.05)
    window = [(t, m) for t, m in window if t <= t0 + 2.05]  # a 2 s window of receive times
    msgs = [m for _, m in window]
    # The bridge's schedule is 20 Hz on a fixed grid (stamps = send times): a late frame is followed by an early
    # one, and after a stall longer than a period the missed slots are skipped, never sent in a burst. This VM
    # stalls a process for 10-180 ms now and then (DESIGN section 10; a 176 ms one failed a 19 Hz floor in CI),
    # so the median interval pins the schedule at 50 ms, the rate over the window only has to stay within
    # 17-20.5 Hz (up to ~300 ms of stalls in 2 s, no bursts), and no gap may come near PX4's 0.5 s timeout.
    stamps = [m.time_boot_ms for m in msgs]
    assert stamps == sorted(stamps)
    intervals = np.diff(stamps)
    assert np.median(intervals) == pytest.approx(50.0, abs=1.0), intervals
    assert 17.0 <= (len(stamps) - 1) / (stamps[-1] - stamps[0]) * 1000.0 <= 20.5, intervals
    assert len(window) >= 34
    assert max(np.diff([t for t, _ in window])) < 0.25
    assert all(m.type_mask == 7 for m in msgs)
    assert all(m.thrust == pytest.approx(0.42, abs=1e-6) for m in msgs)  # float32 on the wire
    assert all(np.allclose(m.q, [1, 0, 0, 0], atol=1e-7) for m in msgs)

    # A tilted command: q rotates body -z (FRD) onto r() mapped to NED; thrust = T_hover (mg + u_F) / mg.
    u = np.array([1.5, 0.1, 0.2, 0.3])
    t1 = time.monotonic()
    link.command(u)
    for m in setpoints_since_command(fake, t1, 3):
        assert np.linalg.norm(m.q) == pytest.approx(1.0, abs=1e-6)
        r_ned = paper_r(*u[1:]) * np.array([1.0, -1.0, -1.0])
        np.testing.assert_allclose(rotate_by_quaternion(m.q, np.array([0.0, 0.0, -1.0])), r_ned, atol=1e-6)
        assert m.thrust == pytest.approx(0.42 * (MASS_KG * G_MPS2 + 1.5) / (MASS_KG * G_MPS2), abs=1e-6)

    # Telemetry: LOCAL_POSITION_NED (1, 2, -3), (0.1, 0.2, -0.3) is NWU (1, -2, 3), (0.1, -0.2, 0.3).
    np.testing.assert_allclose(link.state(), [1.0, -2.0, 3.0, 0.1, -0.2, 0.3], atol=1e-6)


def test_realtime_sample_says_when_it_was_taken_and_what_is_streamed(closer: contextlib.ExitStack) -> None:
    # The fake stamps LOCAL_POSITION_NED with this host's monotonic clock (in ms), so when each sample was taken
    # is known here. sample() must say it, on this host's clock: the bridge learns the vehicle's clock from the
    # samples' arrivals, within the ms the stamps are truncated to plus the loopback transit (3 ms). The follower
    # moves it to its instant (tests/unit/test_state_prediction.py): 3 ms x |v| ~ 1.1 mm off there.
    link, fake = make_pair(closer)
    link.start(timeout_s=10.0)
    assert wait_for(lambda: len(fake.sent_stamps_ms) > 10, 2.0)
    fake.telemetry_on = False
    time.sleep(0.1)  # the last sample has arrived; no other comes
    last_s = fake.sent_stamps_ms[-1] / 1000.0
    sampled = np.array([1.0, -2.0, 3.0, 0.1, -0.2, 0.3])  # PX4_POSITION_NED in the paper's NWU
    found = link.sample()
    assert found is not None and found.taken_s is not None
    np.testing.assert_allclose(found.state, sampled, atol=1e-6)
    assert found.taken_s == pytest.approx(last_s, abs=3e-3)
    assert found.input_held is None  # the neutral hover setpoint: no paper-frame input behind it
    u = np.array([1.5, 0.0, 0.0, 0.0])
    link.command(u)
    found = link.sample()
    assert found is not None and found.input_held is not None
    np.testing.assert_array_equal(found.input_held, u)
    found.input_held[0] = 99.0  # a copy: the follower cannot change what the link streams
    again = link.sample()
    assert again is not None and again.input_held is not None and again.input_held[0] == 1.5


def test_realtime_sample_is_untimed_with_align_state_off(closer: contextlib.ExitStack) -> None:
    link, _fake = make_pair(closer, align_state=False)
    link.start(timeout_s=10.0)
    assert wait_for(lambda: link.sample() is not None, 2.0)
    found = link.sample()
    assert found is not None and found.taken_s is None
    np.testing.assert_allclose(found.state, [1.0, -2.0, 3.0, 0.1, -0.2, 0.3], atol=1e-6)


def test_lost_vehicle_stops_the_stream_and_sends_no_stale_command(closer: contextlib.ExitStack) -> None:
    link, fake = make_pair(closer, heartbeat_timeout_s=0.6)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    u_old = np.array([2.0, 0.05, 0.0, 0.0])
    link.command(u_old)

    fake.heartbeats_on = fake.telemetry_on = False  # the vehicle falls silent
    assert wait_for(lambda: link.status()["lost"], 1.5)
    t_lost = time.monotonic()
    assert link.state() is None
    link.command(u_old)  # dropped: nobody to send to
    assert wait_for(lambda: fake.failsafes > 0, 1.5)  # PX4 left OFFBOARD: the stream stopped for > 1 s
    assert fake.messages("SET_ATTITUDE_TARGET", since_s=t_lost + 0.06) == []

    fake.heartbeats_on = True  # back, but no position telemetry yet
    assert wait_for(lambda: not link.status()["lost"], 1.0)
    assert link.status()["needs_reengage"]  # not re-engaged by itself (auto_reengage=False)
    link.command(u_old)  # dropped: no fresh state since the vehicle came back
    time.sleep(0.4)
    assert fake.messages("SET_ATTITUDE_TARGET", since_s=t_lost + 0.06) == []
    assert link.status()["commands_dropped"] >= 2

    fake.telemetry_on = True
    assert wait_for(lambda: link.state() is not None, 1.0)
    time.sleep(0.2)
    assert fake.messages("SET_ATTITUDE_TARGET", since_s=t_lost + 0.06) == []  # still nothing until command()
    u_new = np.array([-1.0, 0.0, 0.1, 0.0])
    link.command(u_new)
    assert wait_for(lambda: len(fake.messages("SET_ATTITUDE_TARGET", since_s=t_lost + 0.06)) >= 5, 1.0)
    expected = 0.42 * (MASS_KG * G_MPS2 - 1.0) / (MASS_KG * G_MPS2)
    assert all(
        m.thrust == pytest.approx(expected, abs=1e-6)
        for _, m in fake.messages("SET_ATTITUDE_TARGET", since_s=t_lost + 0.06)
    )
    assert len(fake.commands(MAV.MAV_CMD_DO_SET_MODE)) == 1  # no re-engage behind the operator's back
    assert link.status()["needs_reengage"] and not link.status()["engaged"]


def test_auto_reengage_after_the_failsafe(closer: contextlib.ExitStack) -> None:
    link, fake = make_pair(closer, heartbeat_timeout_s=0.6, auto_reengage=True)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    fake.heartbeats_on = fake.telemetry_on = False
    assert wait_for(lambda: link.status()["lost"], 1.5)
    assert wait_for(lambda: fake.failsafes > 0, 1.5)
    fake.heartbeats_on = fake.telemetry_on = True
    assert wait_for(lambda: link.state() is not None, 1.5)
    link.command(np.zeros(4))
    assert wait_for(lambda: link.status()["engaged"], 3.0)
    modes = fake.commands(MAV.MAV_CMD_DO_SET_MODE)
    assert len(modes) == 2 and modes[1][1].param2 == 6.0
    # Setpoints were streaming again before the second mode request, as PX4 requires.
    resumed = [t for t, _ in fake.messages("SET_ATTITUDE_TARGET") if modes[0][0] < t < modes[1][0]]
    assert resumed and modes[1][0] - resumed[-1] < 0.2
    assert not link.status()["needs_reengage"]


def test_ardupilot_guided_nogps_path(closer: contextlib.ExitStack) -> None:
    params = {
        "GUID_OPTIONS": (0.0, MAV.MAV_PARAM_TYPE_INT32),
        "MOT_THST_HOVER": (0.35, MAV.MAV_PARAM_TYPE_REAL32),
        "ATC_ANGLE_BOOST": (1.0, MAV.MAV_PARAM_TYPE_INT8),
    }
    link, fake = make_pair(closer, autopilot="ardupilot", peer={"params": params})
    link.start(timeout_s=10.0)
    assert fake.commands(MAV.MAV_CMD_COMPONENT_ARM_DISARM) == []  # GUIDED_NOGPS is selected disarmed
    link.arm(timeout_s=5.0)

    reads = [m.param_id for _, m in fake.messages("PARAM_REQUEST_READ")]
    assert "GUID_OPTIONS" in reads and "MOT_THST_HOVER" in reads
    ((_, param_set),) = fake.messages("PARAM_SET")
    assert (param_set.param_id, param_set.param_value, param_set.param_type) == (
        "GUID_OPTIONS",
        8.0,
        MAV.MAV_PARAM_TYPE_INT32,
    )
    intervals = {int(m.param1): m.param2 for _, m in fake.commands(MAV.MAV_CMD_SET_MESSAGE_INTERVAL)}
    assert intervals[MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(1e6 / 50.0)
    ((t_mode, set_mode),) = fake.commands(MAV.MAV_CMD_DO_SET_MODE)
    ((t_arm, _),) = fake.commands(MAV.MAV_CMD_COMPONENT_ARM_DISARM)
    assert (set_mode.param1, set_mode.param2) == (1.0, 20.0) and t_mode < t_arm
    status = link.status()
    assert status["mode"] == "GUIDED_NOGPS" and status["armed"]
    assert status["hover_thrust"] == pytest.approx(0.35, abs=1e-7)
    assert status["tilt_compensation"]

    u = np.array([1.0, 0.2, -0.1, 0.4])
    t1 = time.monotonic()
    link.command(u)
    for m in setpoints_since_command(fake, t1, 3):
        assert m.type_mask & 0b111 == 0b111 and not m.type_mask & (
            64 | 128
        )  # all rates ignored; thrust, q used
        assert abs(np.linalg.norm(m.q) - 1.0) < 1e-3  # ArduPilot's is_unit_length()
        # Thrust as thrust, hover MOT_THST_HOVER, pre-divided by ArduPilot's 1/cos(tilt) angle boost.
        weight = MASS_KG * G_MPS2
        assert m.thrust == pytest.approx(
            0.35 * (weight + 1.0) / weight * math.cos(0.2) * math.cos(-0.1), abs=1e-6
        )


def test_ardupilot_over_tcp_reconnects(closer: contextlib.ExitStack) -> None:
    # ArduPilot SITL serves MAVLink on TCP 5760 + 10 i; the bridge is the TCP client.
    port = free_port(socket.SOCK_DGRAM)  # also free for TCP in practice on loopback; the fake binds it first
    params = {
        "GUID_OPTIONS": (8.0, MAV.MAV_PARAM_TYPE_INT32),  # already thrust-as-thrust: no PARAM_SET
        "MOT_THST_HOVER": (0.4, MAV.MAV_PARAM_TYPE_REAL32),
        "ATC_ANGLE_BOOST": (0.0, MAV.MAV_PARAM_TYPE_INT8),
    }
    fake = FakeAutopilot(port, url=f"tcpin:127.0.0.1:{port}", autopilot="ardupilot", params=params)
    closer.callback(fake.close)
    link = MavlinkVehicleLink(
        url=f"tcp:127.0.0.1:{port}", autopilot="ardupilot", mass_kg=MASS_KG, pre_stream_s=0.3
    )
    closer.callback(link.close)
    link.start(timeout_s=10.0)
    assert fake.messages("PARAM_SET") == []
    assert not link.status()["tilt_compensation"]  # ATC_ANGLE_BOOST = 0
    link.command(np.zeros(4))
    fake.drop_tcp_client()
    t_drop = time.monotonic()
    assert wait_for(lambda: len(fake.messages("SET_ATTITUDE_TARGET", since_s=t_drop + 0.1)) >= 3, 4.0)
    assert link.state() is not None and link.status()["io_errors"] == 0


def test_lockstep_tick_sends_stamped_setpoints_and_waits_for_stamped_telemetry(
    closer: contextlib.ExitStack,
) -> None:
    link, fake = make_pair(closer, lockstep=True, lockstep_timeout_s=0.6, peer={"lockstep": True})
    link.start(timeout_s=10.0)
    assert {m.time_boot_ms for _, m in fake.messages("SET_ATTITUDE_TARGET")} == {0}  # handshake at sim time 0
    # The stamped replies carry the state: the wall-clock telemetry streams are stopped on this link.
    intervals = {int(m.param1): m.param2 for _, m in fake.commands(MAV.MAV_CMD_SET_MESSAGE_INTERVAL)}
    assert intervals[MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == -1.0
    assert intervals[MAV.MAVLINK_MSG_ID_ATTITUDE] == -1.0 and MAV.MAVLINK_MSG_ID_HEARTBEAT not in intervals
    assert fake.commands(MAV.MAV_CMD_COMPONENT_ARM_DISARM) == [] and not fake.armed
    link.arm(timeout_s=5.0)  # the lockstep vehicle arms while the handshake stream (stamped 0) runs
    assert link.status()["engaged"]
    assert {m.time_boot_ms for _, m in fake.messages("SET_ATTITUDE_TARGET")} == {0}

    # No background stream in lockstep (a 20 Hz stream would put ~6 setpoints in the window). The window opens
    # 0.2 s after start() so a last handshake setpoint still in flight on a loaded machine is not counted.
    time.sleep(0.2)
    t_idle = time.monotonic()
    time.sleep(0.3)
    assert fake.messages("SET_ATTITUDE_TARGET", since_s=t_idle) == []

    t1 = time.monotonic()
    link.tick(0.05)
    ((_, sent),) = fake.messages("SET_ATTITUDE_TARGET", since_s=t1)
    assert sent.time_boot_ms == 50 and fake.sim_time_ms == 50
    (x, y, z), (vx, vy, vz) = lockstep_position_ned(0.05)
    np.testing.assert_allclose(link.state(), [x, -y, -z, vx, -vy, -vz], atol=1e-6)

    # command() latches at the current stamp without advancing the vehicle.
    t2 = time.monotonic()
    link.command(np.array([2.0, 0.0, 0.0, 0.0]))
    assert wait_for(lambda: len(fake.messages("SET_ATTITUDE_TARGET", since_s=t2)) == 1, 1.0)
    ((_, latched),) = fake.messages("SET_ATTITUDE_TARGET", since_s=t2)
    assert latched.time_boot_ms == 50 and fake.sim_time_ms == 50
    assert latched.thrust == pytest.approx(0.42 * (MASS_KG * G_MPS2 + 2.0) / (MASS_KG * G_MPS2), abs=1e-6)

    link.tick(0.1)
    assert fake.sim_time_ms == 100
    assert fake.messages("SET_ATTITUDE_TARGET")[-1][1].thrust == pytest.approx(latched.thrust)
    np.testing.assert_allclose(link.state()[:3], [0.05, 0.02, 1.01], atol=1e-6)

    fake.mute = True  # the vehicle stops answering: the tick must not hang
    with pytest.raises(VehicleLost):
        link.tick(0.15)


def test_signing_outgoing_frames_verify_with_the_shared_key(
    closer: contextlib.ExitStack, tmp_path: Path
) -> None:
    key = bytes(random.Random(1).getrandbits(8) for _ in range(32))
    key_path = tmp_path / "swarm.key"
    key_path.write_text(key.hex() + "\n")
    key_path.chmod(0o600)
    link, fake = make_pair(closer, signing_key_path=key_path, peer={"signing_key": key})
    link.start(timeout_s=10.0)  # the peer rejects unsigned frames, so the handshake itself proves signing
    link.command(np.zeros(4))
    time.sleep(0.2)
    sent = fake.messages("SET_ATTITUDE_TARGET") + fake.messages("COMMAND_LONG") + fake.messages("HEARTBEAT")
    assert sent and all(m.get_signed() for _, m in sent)
    assert fake.bad_data == []
    link.close()
    assert int((tmp_path / "swarm.key.timestamp").read_text()) > 0


def test_signing_with_a_wrong_key_is_rejected(closer: contextlib.ExitStack, tmp_path: Path) -> None:
    key_path = tmp_path / "swarm.key"
    key_path.write_bytes(bytes(range(32)))  # 32 raw bytes
    key_path.chmod(0o600)
    link, fake = make_pair(closer, signing_key_path=key_path, peer={"signing_key": bytes(32)})
    with pytest.raises(HandshakeTimeout) as excinfo:
        link.start(timeout_s=0.8)
    assert excinfo.value.step == "heartbeat"
    assert link.status()["bad_signature"] > 0
    # The bridge never took the unverifiable sender for a peer, so it sent it nothing at all.
    assert fake.received == []


def test_garbage_input_is_counted_and_harmless(closer: contextlib.ExitStack) -> None:
    link, fake = make_pair(closer)
    port = int(link.settings.url.rsplit(":", 1)[1])
    link.start(timeout_s=10.0)
    encoder = MAV.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytearray(encoder.heartbeat_encode(2, 12, 0, 0, 0).pack(encoder))
    bad_crc = bytearray(frame)
    bad_crc[-1] ^= 0xFF
    rng = random.Random(3)
    noise = bytes(b for b in (rng.getrandbits(8) for _ in range(400)) if b not in (0xFD, 0xFE))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
        for datagram in (
            noise,
            bytes(bad_crc),
            bytes(frame[:8]),
            b"\xfd" + bytes(30),
            bytes(rng.getrandbits(8) for _ in range(2000)),
        ):
            attacker.sendto(datagram, ("127.0.0.1", port))
        time.sleep(0.3)
    status = link.status()
    assert status["garbage"] >= 1 and status["bad_crc"] >= 1 and status["truncated"] >= 1
    assert status["io_errors"] == 0 and not status["lost"] and link.state() is not None
    # The link keeps working: a command still reaches the vehicle.
    t1 = time.monotonic()
    link.command(np.zeros(4))
    assert wait_for(lambda: len(fake.messages("SET_ATTITUDE_TARGET", since_s=t1)) >= 2, 1.0)


def test_tlog_has_both_directions_and_reads_back_with_pymavlink(
    closer: contextlib.ExitStack, tmp_path: Path
) -> None:
    tlog_path = tmp_path / "follower1.tlog"
    t_before = time.time()
    link, _fake = make_pair(closer, tlog_path=tlog_path)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    link.command(np.zeros(4))
    time.sleep(0.2)
    link.close()
    t_after = time.time()

    log = mavutil.mavlink_connection(str(tlog_path))
    seen: dict[tuple[str, int, int], int] = {}
    while (msg := log.recv_msg()) is not None:
        assert msg.get_type() != "BAD_DATA"
        assert t_before - 0.01 <= msg._timestamp <= t_after + 0.01
        key = (msg.get_type(), msg.get_srcSystem(), msg._link)
        seen[key] = seen.get(key, 0) + 1
    log.close()
    assert seen[("HEARTBEAT", 1, 0)] >= 1  # from the vehicle, received
    assert seen[("LOCAL_POSITION_NED", 1, 0)] >= 1
    assert seen[("SET_ATTITUDE_TARGET", 255, 1)] >= 5  # from the bridge, sent
    assert seen[("COMMAND_LONG", 255, 1)] >= 2


@pytest.mark.parametrize(
    ("custom_mode", "mode_name"), [(PX4_AUTO_LOITER, "LOITER"), (PX4_POSCTL, "POSCTL"), (PX4_AUTO_LAND, "LAND")]
)
def test_start_refuses_a_vehicle_armed_in_another_mode(
    closer: contextlib.ExitStack, custom_mode: int, mode_name: str
) -> None:
    # A restarted follower finds its vehicle armed in PX4's offboard-loss failsafe: it must not retake it.
    link, fake = make_pair(closer, peer={"armed": True, "custom_mode": custom_mode})
    with pytest.raises(LinkSetupError) as excinfo:
        link.start(timeout_s=5.0)
    assert excinfo.value.step == "start" and mode_name in str(excinfo.value)
    assert fake.commands(MAV.MAV_CMD_DO_SET_MODE) == [] and fake.messages("SET_ATTITUDE_TARGET") == []
    assert fake.custom_mode == custom_mode and not link.status()["streaming"]


def test_a_restarted_link_does_not_retake_the_vehicle_from_its_failsafe(closer: contextlib.ExitStack) -> None:
    # kill -9 of the follower: its stream stops, PX4 fails safe to AUTO.LOITER after COM_OF_LOSS_T; the
    # restarted follower's new link (same port) must refuse, and never send OFFBOARD.
    # (close() without its hand-over to the hold: what a kill -9 leaves)
    link, fake = make_pair(closer, peer={"offboard_loss_s": 0.3}, hold_on_close=False)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    link.command(np.zeros(4))
    link.close()
    assert wait_for(lambda: fake.failsafes > 0, 2.0)
    restarted = MavlinkVehicleLink(link.settings)
    closer.callback(restarted.close)
    t_restart = time.monotonic()
    with pytest.raises(LinkSetupError, match="armed in LOITER"):
        restarted.start(timeout_s=5.0)
    assert [t for t, _ in fake.commands(MAV.MAV_CMD_DO_SET_MODE) if t > t_restart] == []
    assert fake.custom_mode == PX4_AUTO_LOITER and fake.armed


def test_take_armed_vehicle_switches_an_armed_vehicle_without_arming(closer: contextlib.ExitStack) -> None:
    link, fake = make_pair(closer, take_armed_vehicle=True, peer={"armed": True, "custom_mode": PX4_POSCTL})
    link.start(timeout_s=10.0)
    ((_, set_mode),) = fake.commands(MAV.MAV_CMD_DO_SET_MODE)
    assert set_mode.param1 == 129.0  # custom mode enabled | SAFETY_ARMED, as MAVSDK sends it to an armed vehicle
    assert link.status()["engaged"]  # flown on at once; arm() has nothing to do
    link.arm(timeout_s=2.0)
    assert fake.commands(MAV.MAV_CMD_COMPONENT_ARM_DISARM) == []


def test_a_failsafe_while_the_link_is_up_is_reported_once_and_not_fought(
    closer: contextlib.ExitStack, caplog: pytest.LogCaptureFixture
) -> None:
    link, fake = make_pair(closer)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    link.command(np.zeros(4))
    caplog.set_level(logging.WARNING)
    fake.custom_mode = PX4_AUTO_LOITER  # PX4 says it only in the heartbeat's custom_mode (no STATUSTEXT)
    assert wait_for(lambda: link.status()["failsafe_mode"] == "LOITER", 1.5)
    for _ in range(10):  # the follower keeps commanding: still no re-entry
        link.command(np.array([0.5, 0.0, 0.0, 0.0]))
        time.sleep(0.1)
    status = link.status()
    assert status["needs_reengage"] and not status["engaged"] and status["armed"]
    assert len(fake.commands(MAV.MAV_CMD_DO_SET_MODE)) == 1 and fake.custom_mode == PX4_AUTO_LOITER
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and "LOITER" in r.getMessage()]
    assert len(warnings) == 1 and "OFFBOARD" in warnings[0]
    fake.custom_mode = PX4_OFFBOARD  # a pilot hands it back: reported as under control again
    assert wait_for(lambda: link.status()["engaged"], 1.5)
    assert link.status()["failsafe_mode"] is None


def test_auto_reengage_takes_the_vehicle_back_after_a_failsafe_with_the_link_up(closer: contextlib.ExitStack) -> None:
    link, fake = make_pair(closer, auto_reengage=True)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    fake.custom_mode = PX4_AUTO_LOITER
    assert wait_for(lambda: link.status()["needs_reengage"], 1.5)
    link.command(np.zeros(4))
    assert wait_for(lambda: link.status()["engaged"], 3.0)
    modes = fake.commands(MAV.MAV_CMD_DO_SET_MODE)
    assert len(modes) == 2 and modes[1][1].param2 == 6.0 and modes[1][1].param1 == 129.0


def _roll_quaternion(roll_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(roll_rad / 2), math.sin(roll_rad / 2), 0.0, 0.0)


@pytest.mark.parametrize(
    ("move", "reason"),
    [
        ({"position_ned": ((1.0, 2.0, -5.5), (0.0, 0.0, -1.0))}, "above the take-off point"),  # 2.5 m up
        ({"position_ned": ((4.0, 6.0, -3.0), (1.0, 1.0, 0.0))}, "horizontally"),  # 5 m away
        ({"attitude_q": _roll_quaternion(math.radians(50.0))}, "tilted 50.0 deg"),
    ],
)
def test_an_envelope_breach_hands_the_vehicle_to_hold_and_stops_the_stream(
    closer: contextlib.ExitStack, move: dict[str, Any], reason: str
) -> None:
    link, fake = make_pair(closer, max_altitude_m=2.0, max_distance_m=4.0, max_tilt_deg=45.0)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)  # the take-off point: PX4_POSITION_NED, level
    link.command(np.zeros(4))
    time.sleep(0.3)
    assert link.status()["envelope_breach"] is None  # inside the envelope: nothing happens
    for name, value in move.items():
        setattr(fake, name, value)
    assert wait_for(lambda: link.status()["hold_mode"] == "LOITER", 3.0)
    status = link.status()
    assert reason in status["envelope_breach"] and not status["streaming"]
    set_mode = fake.commands(MAV.MAV_CMD_DO_SET_MODE)[-1][1]
    assert (set_mode.param2, set_mode.param3) == (4.0, 3.0) and fake.custom_mode == PX4_AUTO_LOITER
    t_hold = time.monotonic()
    link.command(np.zeros(4))  # dropped: the follower no longer flies it
    with pytest.raises(LinkSetupError):
        link.reengage(timeout_s=1.0)
    time.sleep(0.3)
    assert fake.messages("SET_ATTITUDE_TARGET", since_s=t_hold + 0.05) == []
    assert link.status()["commands_dropped"] >= 1 and len(fake.commands(MAV.MAV_CMD_DO_SET_MODE)) == 2


def test_an_ardupilot_breach_hands_the_vehicle_to_brake(closer: contextlib.ExitStack) -> None:
    params = {
        "GUID_OPTIONS": (8.0, MAV.MAV_PARAM_TYPE_INT32),
        "MOT_THST_HOVER": (0.35, MAV.MAV_PARAM_TYPE_REAL32),
        "ATC_ANGLE_BOOST": (1.0, MAV.MAV_PARAM_TYPE_INT8),
    }
    link, fake = make_pair(closer, autopilot="ardupilot", max_altitude_m=2.0, peer={"params": params})
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    fake.position_ned = ((1.0, 2.0, -5.5), (0.0, 0.0, -1.0))  # 2.5 m above the take-off point
    assert wait_for(lambda: link.status()["hold_mode"] == "BRAKE", 3.0)
    set_mode = fake.commands(MAV.MAV_CMD_DO_SET_MODE)[-1][1]
    assert set_mode.param2 == 17.0 and fake.custom_mode == 17 and not link.status()["streaming"]


def test_the_envelope_does_not_override_the_autopilots_own_failsafe(closer: contextlib.ExitStack) -> None:
    # Out of the control mode the autopilot flies (e.g. PX4's RTL from far away): a breach then is not ours.
    link, fake = make_pair(closer, max_distance_m=4.0)
    link.start(timeout_s=10.0)
    link.arm(timeout_s=5.0)
    fake.custom_mode = PX4_AUTO_LAND
    assert wait_for(lambda: link.status()["failsafe_mode"] == "LAND", 1.5)
    fake.position_ned = ((40.0, 2.0, -3.0), (0.0, 0.0, 0.0))  # 39 m away
    time.sleep(0.5)
    assert link.status()["envelope_breach"] is None and len(fake.commands(MAV.MAV_CMD_DO_SET_MODE)) == 1


def _start_simulated_vehicle(closer: contextlib.ExitStack, log_path: Path, *args: str) -> int:
    """`python -m sim.vehicle` with ``args``, stopped at the end of the test; the port its follower talks to."""
    api_remote, api_local = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    log_file = closer.enter_context(log_path.open("wb"))
    root = Path(__file__).resolve().parents[2]
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "sim.vehicle", "--no-gcs", *args, "--api-remote-port",
         str(api_remote), "--api-local-port", str(api_local)],
        cwd=root, stdout=log_file, stderr=subprocess.STDOUT,
    )

    def stop_vehicle() -> None:
        vehicle.terminate()
        try:
            vehicle.wait(10.0)
        except subprocess.TimeoutExpired:
            vehicle.kill()
            vehicle.wait(5.0)

    closer.callback(stop_vehicle)
    return api_remote


def test_an_armed_vehicle_idles_on_the_ground_until_the_first_command(
    closer: contextlib.ExitStack, tmp_path: Path
) -> None:
    # The px4 profile's true hover thrust is 0.98 of MPC_THR_HOVER, as PX4 SIH's: a level hover setpoint from
    # arming to t = 0 flew it open loop (measured: 0.62 m up after the 2.5 s arming lead of `swarm up`). From
    # arming to the first command the link streams the ground idle: it stays down, armed.
    log_path = tmp_path / "vehicle.log"
    # estimator noise off: the assertion is about the vehicle staying down, to the centimetre
    port = _start_simulated_vehicle(closer, log_path, "--profile", "px4", "--estimator-noise-scale", "0")
    link = MavlinkVehicleLink(url=f"udpin:127.0.0.1:{port}", autopilot="px4", mass_kg=MASS_KG, pre_stream_s=0.5)
    closer.callback(link.close)
    link.start(timeout_s=20.0)
    link.arm(timeout_s=10.0)
    time.sleep(3.0)
    idle = link.state()
    assert idle is not None and abs(idle[2]) < 0.01 and abs(idle[5]) < 0.01, (idle, log_path.read_text())
    assert link.status()["armed"]
    link.command(np.array([2.0, 0.0, 0.0, 0.0]))  # the first command lifts it at once
    assert wait_for(lambda: (s := link.state()) is not None and s[2] > 0.2, 5.0), log_path.read_text()


def test_the_simulated_px4_stays_in_its_failsafe_when_the_follower_restarts(
    closer: contextlib.ExitStack, tmp_path: Path
) -> None:
    # The field incident, against the project's PX4-like vehicle (its own offboard-loss failsafe, COM_OF_LOSS_T
    # 1 s, COM_OBL_RC_ACT hold = AUTO.LOITER): start() leaves it disarmed on the ground; arm() arms; the follower
    # dies mid-flight (its stream stops, as after kill -9); the restarted follower's link must leave it in LOITER.
    log_path = tmp_path / "vehicle.log"
    api_remote = _start_simulated_vehicle(closer, log_path, "--failsafe", "hold")
    settings = {"url": f"udpin:127.0.0.1:{api_remote}", "autopilot": "px4", "mass_kg": MASS_KG, "pre_stream_s": 0.5}
    link = MavlinkVehicleLink(**settings)
    closer.callback(link.close)
    link.start(timeout_s=20.0)
    time.sleep(1.0)
    status = link.status()
    assert status["mode"] == "OFFBOARD" and not status["armed"], (status, log_path.read_text())
    on_ground = link.state()
    assert on_ground is not None and abs(on_ground[2]) < 0.05 and abs(on_ground[5]) < 0.05  # not moving at all
    link.arm(timeout_s=10.0)
    link.command(np.array([3.0, 0.0, 0.0, 0.0]))  # climb at ~1.1 m/s^2 for 1.5 s: airborne when it dies
    time.sleep(1.5)
    link.command(np.zeros(4))
    airborne = link.state()
    assert airborne is not None and airborne[2] > 0.5
    link.close()  # the follower is gone; close() does not disarm
    restarted = MavlinkVehicleLink(**settings)
    closer.callback(restarted.close)
    time.sleep(2.0)  # > COM_OF_LOSS_T: the vehicle is in its failsafe
    with pytest.raises(LinkSetupError, match="armed in LOITER"):
        restarted.start(timeout_s=10.0)
    time.sleep(1.5)  # nothing the refused link does puts it back in OFFBOARD
    status = restarted.status()
    assert status["mode"] == "LOITER" and status["armed"] and not status["streaming"]


def test_settings_are_validated_and_name_the_field(tmp_path: Path) -> None:
    from bridge.link import LinkConfigError, LinkSettings

    settings = LinkSettings(
        url="udpin:0.0.0.0:14540", autopilot="px4", mass_kg=2.0, tlog_path=str(tmp_path / "a")
    )
    assert isinstance(settings.tlog_path, Path)  # strings are accepted for paths
    for bad, field_name in (
        ({"autopilot": "inav"}, "autopilot"),
        ({"mass_kg": 0.0}, "mass_kg"),
        ({"stream_rate_hz": 10.0}, "stream_rate_hz"),  # below the 20 Hz floor unless lowered
        ({"min_stream_rate_hz": 2.0, "stream_rate_hz": 2.0}, "min_stream_rate_hz"),  # PX4 needs > 2 Hz
        ({"hover_thrust": 1.2}, "hover_thrust"),
        ({"max_altitude_m": 0.0}, "max_altitude_m"),
        ({"max_tilt_deg": 120.0}, "max_tilt_deg"),
    ):
        fields = {"url": "udpin:0.0.0.0:14540", "autopilot": "px4", "mass_kg": 2.0, **bad}
        with pytest.raises(LinkConfigError) as excinfo:
            LinkSettings(**fields)
        assert excinfo.value.field_name == field_name
    # A lowered floor lets a lower rate through, kept as given (an instance is always truthy: check the values).
    lowered = LinkSettings(url="x", autopilot="px4", mass_kg=1.0, min_stream_rate_hz=5.0, stream_rate_hz=5.0)
    assert (lowered.min_stream_rate_hz, lowered.stream_rate_hz) == (5.0, 5.0)
    with pytest.raises(TypeError):
        MavlinkVehicleLink(url="x", autopilot="px4", mass_kg=1.0, no_such_setting=1)


def test_signing_key_files_and_timestamp_store(tmp_path: Path) -> None:
    from bridge.signing import (
        SigningKeyError,
        SigningTimestampStore,
        load_signing_key,
        signing_timestamp_from_unix,
    )

    key = bytes(range(32))
    (tmp_path / "raw").write_bytes(key)
    (tmp_path / "hex").write_text(" " + key.hex().upper() + "\n")
    (tmp_path / "short").write_text("abcd")
    assert load_signing_key(tmp_path / "raw") == key
    assert load_signing_key(tmp_path / "hex") == key
    with pytest.raises(SigningKeyError) as excinfo:
        load_signing_key(tmp_path / "short")
    assert "abcd" not in str(excinfo.value)  # the message names the file, never the content
    with pytest.raises(SigningKeyError):
        load_signing_key(tmp_path / "missing")

    store = SigningTimestampStore(tmp_path / "ts")
    now_ticks = signing_timestamp_from_unix(time.time())
    assert store.load() is None and store.initial_timestamp() >= now_ticks
    future = now_ticks + 10**9  # as if the clock went back by ~3 h after the last run
    store.save(future)
    assert store.initial_timestamp() > future  # resumes above everything used before
    store.save(future - 5)
    assert store.load() >= future  # never lowered
