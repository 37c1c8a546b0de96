"""Signed MAVLink links under attack (issue 19, items 1-4): real UDP sockets, real MAVLink 2 bytes.

The vehicle is the project's simulated PX4 (`python -m sim.vehicle`, its own signing code); the bridge is
`bridge.MavlinkVehicleLink`, or its transport where the test injects the wall clock. Each attack is made the
way a local process without the key could make it, and each test checks that the genuine link keeps working.

- A forged frame (wrong key) stamped 2^48 - 2 once made pymavlink record that timestamp for the vehicle's
  stream before checking the signature: the bridge then refused every genuine frame (96 delivered before, 0
  after). Now only a frame whose signature verifies changes any state, on both sides; forgeries are counted.
- Signing timestamps follow the wall clock (max(last + 1, now)); pymavlink's +1 per frame fell ~1 s behind
  per second, so a follower restarted after ~60 s took its vehicle for a "bad new stream".
- Replay state belongs to the key and the stream: a signed setpoint read from the follower's tlog and sent
  to the vehicle's other (GCS) link is refused, counted and logged. The tlog is private (0600).
- Local sockets are exclusive: no second socket binds a running follower's or vehicle's port (not even with
  SO_REUSEADDR / SO_REUSEPORT), and a port taken first is a one-line error.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge.link import LinkSetupError, MavlinkVehicleLink
from bridge.settings import LinkSettings
from bridge.signing import SIGNING_TIMESTAMP_SAVE_MARGIN_TICKS
from bridge.tlog import DIRECTION_SENT, read_frames
from bridge.transport import MavlinkTransport
from sim.cli.common import ERROR_EXIT_CODE, run_command
from sim.cli.process import free_port
from sim.vehicle.links import LinkConfig, LinkSet
from tests.integration.swarm_helpers import ROOT
from tests.integration.test_bridge import wait_for

from pymavlink.dialects.v20 import common as mavlink2  # isort: skip  (after bridge: MAVLink 2 is chosen)

pytestmark = pytest.mark.slow
MASS_KG = 2.618
FAR_FUTURE_TICKS = 2**48 - 2  # the largest timestamp a stream could still be followed by (one more)
VEHICLE_API_LINK_ID = 0  # the simulated vehicle signs its API link's frames with link_id 0, its GCS link's with 1
BRIDGE_LINK_ID = 1  # LinkSettings.signing_link_id's default
BRIDGE_SYSTEM, BRIDGE_COMPONENT = 255, 191  # LinkSettings' defaults: the bridge's stream on the vehicle


def _udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def _write_key(path: Path) -> bytes:
    key = secrets.token_bytes(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.write(fd, key.hex().encode() + b"\n")
    os.close(fd)
    return key


@dataclass
class Vehicle:
    """A `python -m sim.vehicle` process: its ports (the bridge listens on ``api_remote``)."""

    process: subprocess.Popen[bytes]
    api_remote: int
    api_local: int
    gcs_local: int | None
    stats: Path
    log: Path

    def stop(self) -> int:
        """SIGTERM (the stats file is written at exit); the exit code."""
        if self.process.poll() is None:
            self.process.terminate()
        try:
            return self.process.wait(10.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait(5.0)

    def counters(self) -> Counter[str]:
        """The vehicle's counters (after stop())."""
        return Counter(json.loads(self.stats.read_text())["counters"])


@pytest.fixture
def closer() -> Iterator[contextlib.ExitStack]:
    with contextlib.ExitStack() as stack:
        yield stack


def _start_vehicle(closer: contextlib.ExitStack, tmp_path: Path, key_path: Path | None, *, gcs: bool = False,
                   api_local: int | None = None, wait: bool = True) -> Vehicle:
    api_remote, gcs_local = _udp_port(), _udp_port() if gcs else None
    api_local = _udp_port() if api_local is None else api_local
    log = tmp_path / f"vehicle-{api_local}.log"
    argv = [sys.executable, "-m", "sim.vehicle", "--instance", "0", "--sysid", "1", "--api-remote-port",
            str(api_remote), "--api-local-port", str(api_local), "--stats-file", str(tmp_path / f"v{api_local}.json")]
    argv += ["--gcs-local-port", str(gcs_local), "--gcs-remote-port", str(_udp_port())] if gcs else ["--no-gcs"]
    if key_path is not None:
        argv += ["--signing-key", str(key_path)]
    handle = closer.enter_context(log.open("wb"))
    process = subprocess.Popen(argv, cwd=ROOT, stdout=handle, stderr=subprocess.STDOUT)
    vehicle = Vehicle(process, api_remote, api_local, gcs_local, tmp_path / f"v{api_local}.json", log)
    closer.callback(vehicle.stop)
    if wait:
        assert wait_for(lambda: "ready" in log.read_text() or process.poll() is not None, 20.0), log.read_text()
    return vehicle


def _link(closer: contextlib.ExitStack, vehicle: Vehicle, key_path: Path, **settings: object) -> MavlinkVehicleLink:
    link = MavlinkVehicleLink(url=f"udpin:127.0.0.1:{vehicle.api_remote}", autopilot="px4", mass_kg=MASS_KG,
                              signing_key_path=key_path, pre_stream_s=0.3, **settings)
    closer.callback(link.close)
    return link


def _linked_pair(closer: contextlib.ExitStack, tmp_path: Path, **settings: object
                 ) -> tuple[Vehicle, MavlinkVehicleLink]:
    """A signed vehicle process and its started link (a fresh key for the two)."""
    key_path = tmp_path / "vehicle1.key"
    _write_key(key_path)
    vehicle = _start_vehicle(closer, tmp_path, key_path)
    link = _link(closer, vehicle, key_path, **settings)
    link.start(timeout_s=20.0)
    return vehicle, link


def _forged(sysid: int, compid: int, link_id: int, build: Callable[[mavlink2.MAVLink], mavlink2.MAVLink_message]
            ) -> bytes:
    """A frame signed with a key that is not the run's, stamped 2^48 - 2 (what an attacker without the key can
    send: the signature cannot verify, the timestamp is whatever it likes)."""
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.signing.secret_key = secrets.token_bytes(32)
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = FAR_FUTURE_TICKS
    return bytes(build(mav).pack(mav))


# ----------------------------------------------------------------------------------------------------- item 1


def test_a_forged_frame_stamped_far_ahead_deafens_neither_the_bridge_nor_the_vehicle(
    closer: contextlib.ExitStack, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    vehicle, link = _linked_pair(closer, tmp_path)
    assert wait_for(lambda: link.status()["local_position_received"] > 20, 5.0)
    # To the bridge, as the vehicle's API stream (link 0, system 1, component 1): its position, 45 m up.
    to_bridge = [_forged(1, 1, VEHICLE_API_LINK_ID,
                         lambda m: m.local_position_ned_encode(0, 0.0, 0.0, -45.0, 0.0, 0.0, 0.0)),
                 _forged(1, 1, VEHICLE_API_LINK_ID, lambda m: m.heartbeat_encode(2, 12, 1, 6 << 16, 4))]
    # To the vehicle, as the bridge's stream: a heartbeat, a disarm, a full-thrust setpoint.
    to_vehicle = [
        _forged(BRIDGE_SYSTEM, BRIDGE_COMPONENT, BRIDGE_LINK_ID, lambda m: m.heartbeat_encode(18, 8, 0, 0, 4)),
        _forged(BRIDGE_SYSTEM, BRIDGE_COMPONENT, BRIDGE_LINK_ID, lambda m: m.command_long_encode(
            1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)),
        _forged(BRIDGE_SYSTEM, BRIDGE_COMPONENT, BRIDGE_LINK_ID, lambda m: m.set_attitude_target_encode(
            0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 1.0)),
    ]
    before = link.status()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
        for frame in to_bridge:
            attacker.sendto(frame, ("127.0.0.1", vehicle.api_remote))
        for frame in to_vehicle:
            attacker.sendto(frame, ("127.0.0.1", vehicle.api_local))
    time.sleep(1.0)
    after = link.status()
    # The vehicle streams LOCAL_POSITION_NED at 30 Hz: a deafened bridge would have received none in 1 s.
    assert after["local_position_received"] - before["local_position_received"] >= 20, (before, after)
    assert not after["lost"] and link.state() is not None
    state = link.state()
    assert state is not None and abs(state[2]) < 1.0  # the forged 45 m never reached the MPC's state
    # Every forgery counted, nothing else dropped (the vehicle's genuine frames all verify).
    assert after["bad_signature"] - before["bad_signature"] == len(to_bridge)
    assert "refused by signing: signature_forged" in caplog.text  # the warning names the reason
    # The vehicle still obeys its follower: arming is acknowledged, and the forged disarm never arrived.
    link.arm(timeout_s=10.0)
    assert wait_for(lambda: link.status()["armed"], 3.0)
    link.close()
    assert vehicle.stop() == 0
    counters = vehicle.counters()
    assert counters["bad_signature"] == len(to_vehicle), counters  # the heartbeat too: never taken as unsigned
    assert counters["signature_replayed"] == 0 and counters["signature_too_old"] == 0
    assert "refused a signed frame (bad_signature)" in vehicle.log.read_text()


# ----------------------------------------------------------------------------------------------------- item 2


class SteppedWallClock:
    """A wall clock (Unix s) that tests move by hand: the vehicle's and the bridge's shared time source."""

    def __init__(self) -> None:
        self.now_s = time.time()

    def __call__(self) -> float:
        return self.now_s


def test_a_bridge_restarted_after_a_long_uptime_relinks_with_its_vehicle_simulated_time(tmp_path: Path) -> None:
    # The vehicle's link layer (sim.vehicle.links.LinkSet) and the bridge's transport on real loopback sockets,
    # both on one injected wall clock. The vehicle sends its 150 frames per second for 70 simulated seconds;
    # with a +1-per-frame timestamp it would then be ~70 s behind the clock, and the restarted bridge, whose
    # own timestamp starts at the clock, would refuse the vehicle as a stream more than a minute old.
    clock = SteppedWallClock()
    key_path = tmp_path / "vehicle1.key"
    key = _write_key(key_path)
    bridge_port, vehicle_port = _udp_port(), _udp_port()
    counters: Counter[str] = Counter()
    vehicle = LinkSet([LinkConfig("api", ("127.0.0.1", vehicle_port), ("127.0.0.1", bridge_port), 0)], 1, key,
                      counters, time.monotonic, wall_clock_s=clock)
    vehicle.open()
    api = vehicle.links[0]
    received: list[Any] = []

    def vehicle_sends(frames: int) -> None:
        for i in range(frames):
            vehicle.send(api, api.mav.heartbeat_encode(2, 12, 1, 0, 3), api.destinations())
            if i % 10 == 9:
                vehicle.flush()
        vehicle.flush()

    def bridge(name: str) -> MavlinkTransport:
        settings = LinkSettings(url=f"udpin:127.0.0.1:{bridge_port}", autopilot="px4", mass_kg=MASS_KG,
                                signing_key_path=key_path, signing_timestamp_path=tmp_path / "bridge.ts")
        transport = MavlinkTransport(settings, logging.getLogger(name), threading.Event(), wall_clock_s=clock)
        transport.open(time.monotonic() + 5.0)
        return transport

    try:
        first = bridge("first")
        for _ in range(70):  # 70 simulated seconds of uptime, 150 frames each
            clock.now_s += 1.0
            vehicle_sends(150)
            while batch := first.poll(0.05):
                received.extend(batch)
        assert len(received) >= 70 * 150 * 0.9 and first.counters()["bad_signature"] == 0
        first.close()
        restarted = bridge("restarted")
        try:
            vehicle_sends(5)
            heard = restarted.poll(1.0)
            assert [m.get_type() for m in heard] == ["HEARTBEAT"] * 5, restarted.counters()
            assert restarted.counters()["signature_too_old"] == 0 and restarted.counters()["bad_signature"] == 0
            # And back: the restarted bridge's frames are a fresh stream the vehicle accepts.
            restarted.send(restarted.mav.heartbeat_encode(18, 8, 0, 0, 4))
            handled: list[Any] = []
            deadline = time.monotonic() + 2.0
            while not handled and time.monotonic() < deadline:
                time.sleep(0.02)
                vehicle.drain(api, lambda _link, msg, _addr: handled.append(msg))
            assert [m.get_type() for m in handled] == ["HEARTBEAT"], counters
            assert counters["signature_too_old"] == 0 and counters["bad_signature"] == 0
            # The bridge's follow the clock too, never behind it; ahead by at most the margin it persists above
            # its last timestamp (a restart resumes above every timestamp the last session may have used).
            ahead_s = _signed_at_unix_s(handled[0]) - clock.now_s
            assert 0.0 <= ahead_s <= SIGNING_TIMESTAMP_SAVE_MARGIN_TICKS / 1e5 + 0.01, ahead_s
        finally:
            restarted.close()
    finally:
        vehicle.close()
    # The timestamps followed the clock: 70 s later the vehicle's newest is the clock's, not 70 s behind it.
    assert abs(_signed_at_unix_s(received[-1]) - clock.now_s) < 0.01


def _signed_at_unix_s(msg: Any) -> float:
    """The Unix time of a received message's signing timestamp (10 us units since 2015-01-01 00:00 UTC)."""
    return int.from_bytes(bytes(msg.get_msgbuf())[-12:-6], "little") / 1e5 + 1_420_070_400


def test_a_follower_restarted_after_70_s_flies_its_vehicle_again(
    closer: contextlib.ExitStack, tmp_path: Path
) -> None:
    # The issue's own case in real time: a real vehicle process up for 70 s, its follower's link restarted.
    started = time.monotonic()
    vehicle, first = _linked_pair(closer, tmp_path)
    time.sleep(max(0.0, 70.0 - (time.monotonic() - started)))
    assert not first.status()["lost"]
    first.close()
    restarted = _link(closer, vehicle, tmp_path / "vehicle1.key")
    restarted.start(timeout_s=10.0)  # failed here: "heartbeat: no heartbeat ... frames with a bad signature"
    restarted.arm(timeout_s=10.0)
    restarted.command(np.array([3.0, 0.0, 0.0, 0.0]))
    assert wait_for(lambda: (s := restarted.state()) is not None and s[2] > 0.1, 5.0)  # it flies
    assert restarted.status()["bad_signature"] == 0


# ----------------------------------------------------------------------------------------------------- item 3


def _tlog_frames(path: Path, msg_id: int, direction: int) -> list[bytes]:
    """Raw frames of one message id and direction from a .tlog (as the bridge wrote them)."""
    return [frame for _, way, frame in read_frames(path)
            if way == direction and int.from_bytes(frame[7:10], "little") == msg_id]


def test_a_setpoint_replayed_from_the_tlog_to_the_vehicles_other_link_is_refused(
    closer: contextlib.ExitStack, tmp_path: Path
) -> None:
    key_path = tmp_path / "vehicle1.key"
    _write_key(key_path)
    vehicle = _start_vehicle(closer, tmp_path, key_path, gcs=True)
    tlog = tmp_path / "run" / "follower1.tlog"
    link = _link(closer, vehicle, key_path, tlog_path=tlog)
    old_umask = os.umask(0)  # whatever the umask: the tlog and the directory it makes are private
    try:
        link.start(timeout_s=20.0)
    finally:
        os.umask(old_umask)
    assert tlog.stat().st_mode & 0o777 == 0o600 and tlog.parent.stat().st_mode & 0o777 == 0o700
    link.arm(timeout_s=10.0)
    link.command(np.array([3.0, 0.0, 0.0, 0.0]))  # climbing: the setpoints the attacker will replay
    time.sleep(1.5)  # the tlog is flushed once a second
    replayed = _tlog_frames(tlog, mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, DIRECTION_SENT)
    assert len(replayed) >= 20 and all(f[2] & 1 for f in replayed)  # signed setpoints, as the bridge sent them
    link.command(np.array([-3.0, 0.0, 0.0, 0.0]))
    assert vehicle.gcs_local is not None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
        for port in (vehicle.gcs_local, vehicle.api_local):  # the other link, then the same one
            for frame in replayed:
                attacker.sendto(frame, ("127.0.0.1", port))
                time.sleep(0.01)
    status = link.status()
    assert not status["lost"] and status["armed"] and status["mode"] == "OFFBOARD"  # the genuine link flies on
    link.close()
    assert vehicle.stop() == 0
    counters = vehicle.counters()
    assert counters["signature_replayed"] == 2 * len(replayed), counters
    # Exactly the follower's own setpoints were applied (every one it sent, as its complete tlog lists them).
    sent = _tlog_frames(tlog, mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, DIRECTION_SENT)
    assert counters["setpoints"] == len(sent), (counters["setpoints"], len(sent))
    log = vehicle.log.read_text()
    assert "refused a signed frame (signature_replayed) on link gcs" in log, log


# ----------------------------------------------------------------------------------------------------- item 4


_BIND_PROBE = """
import errno, json, socket, sys
shared = []
for host in ("127.0.0.1", "0.0.0.0"):
    for name in ("none", "SO_REUSEADDR", "SO_REUSEPORT"):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            if name != "none":
                sock.setsockopt(socket.SOL_SOCKET, getattr(socket, name), 1)
            try:
                sock.bind((host, int(sys.argv[1])))
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise
                continue
            shared.append(f"{host} {name}")
print(json.dumps(shared))
"""
NOBODY = 65534


def _second_binds(port: int, *, as_nobody: bool = False) -> list[str]:
    """Every way another socket could try to share a UDP port (this user's, or ``nobody``'s): the ones that
    succeeded."""
    prefix = ["setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups"] if as_nobody else []
    probe = subprocess.run([*prefix, sys.executable, "-I", "-S", "-c", _BIND_PROBE, str(port)],
                           capture_output=True, text=True, timeout=20)
    assert probe.returncode == 0, probe.stderr
    return json.loads(probe.stdout)


def _can_run_as_nobody() -> bool:
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        return False
    check = subprocess.run(["setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", sys.executable,
                            "-I", "-S", "-c", "import os; print(os.getuid())"], capture_output=True, text=True)
    return check.returncode == 0 and check.stdout.strip() == str(NOBODY)


@pytest.mark.parametrize("as_nobody", [False, True], ids=["same-user", "nobody"])
def test_no_second_socket_binds_a_running_follower_or_vehicle_port(
    closer: contextlib.ExitStack, tmp_path: Path, as_nobody: bool
) -> None:
    # The attack: `nobody` bound the follower's port with SO_REUSEADDR and took its datagrams.
    if as_nobody and not _can_run_as_nobody():
        pytest.skip("needs root and setpriv to run the attacker as nobody")
    vehicle, link = _linked_pair(closer, tmp_path)
    assert _second_binds(vehicle.api_local, as_nobody=as_nobody) == []
    # The follower's udpin port: pymavlink's own udpin would have shared it.
    assert _second_binds(vehicle.api_remote, as_nobody=as_nobody) == []
    received = link.status()["local_position_received"]
    assert wait_for(lambda: link.status()["local_position_received"] > received + 10, 2.0)  # undisturbed


_HOLD_PORT = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # what pymavlink's udpin does
s.bind(("127.0.0.1", int(sys.argv[1])))
print("bound", flush=True)
time.sleep(60)
"""


def _hold_port(closer: contextlib.ExitStack, port: int) -> None:
    """Another process binds ``port`` first (with SO_REUSEADDR, as a pymavlink udpin would)."""
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_PORT, str(port)], stdout=subprocess.PIPE)
    closer.callback(holder.wait, 5.0)
    closer.callback(holder.kill)
    assert holder.stdout is not None and holder.stdout.readline().strip() == b"bound"


def test_a_port_taken_first_is_a_one_line_error_for_the_vehicle_and_the_follower(
    closer: contextlib.ExitStack, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    taken = _udp_port()
    _hold_port(closer, taken)
    vehicle = _start_vehicle(closer, tmp_path, None, api_local=taken, wait=False)
    assert vehicle.process.wait(20.0) == 1  # the vehicle's exit status for links it cannot open
    errors = [line for line in vehicle.log.read_text().splitlines() if " ERROR " in line]
    assert len(errors) == 1 and f"api link, UDP 127.0.0.1:{taken}: Address already in use" in errors[0], errors
    assert "Traceback" not in vehicle.log.read_text()

    follower_port = _udp_port()
    _hold_port(closer, follower_port)
    link = MavlinkVehicleLink(url=f"udpin:127.0.0.1:{follower_port}", autopilot="px4", mass_kg=MASS_KG)
    closer.callback(link.close)
    with pytest.raises(LinkSetupError, match=f"cannot bind UDP 127.0.0.1:{follower_port}.*already in use"):
        link.start(timeout_s=2.0)
    # Through the command line's error path (`swarm agent` runs its body so): one line on stderr, exit 2.
    again = MavlinkVehicleLink(url=f"udpin:127.0.0.1:{follower_port}", autopilot="px4", mass_kg=MASS_KG)
    closer.callback(again.close)
    assert run_command("swarm agent", lambda: again.start(timeout_s=2.0) or 0) == ERROR_EXIT_CODE
    stderr = capsys.readouterr().err.strip().splitlines()
    assert len(stderr) == 1 and "swarm agent: error: connect: cannot bind UDP" in stderr[0], stderr
