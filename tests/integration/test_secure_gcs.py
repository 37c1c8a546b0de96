"""A ground station without the run's signing key (QGroundControl, MAVProxy on UDP 14550) watches a signed
simulated vehicle read-only: it receives the signed telemetry, and its commands are refused."""

from __future__ import annotations

import json
import os
import secrets
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim.cli.process import free_port
from tests.integration.swarm_helpers import ROOT

pytestmark = pytest.mark.slow


def test_a_keyless_ground_station_sees_the_telemetry_but_cannot_arm(tmp_path: Path) -> None:
    key = tmp_path / "vehicle1.key"
    fd = os.open(key, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, secrets.token_bytes(32))
    os.close(fd)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.2)
    gcs_local = free_port(socket.SOCK_DGRAM)
    argv = [sys.executable, "-m", "sim.vehicle", "--instance", "1", "--sysid", "1",
            "--api-remote-port", str(free_port(socket.SOCK_DGRAM)), "--api-local-port",
            str(free_port(socket.SOCK_DGRAM)), "--gcs-remote-port", str(gcs.getsockname()[1]),
            "--gcs-local-port", str(gcs_local), "--signing-key", str(key), "--stats-file", str(tmp_path / "v.json")]
    vehicle = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    parser = mavlink2.MAVLink(None)  # no key: a MAVLink parser without signing accepts signed frames
    ground = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    seen: dict[str, int] = {}
    armed = False
    try:
        deadline = time.monotonic() + 8.0
        while time.monotonic() < deadline:
            # An unsigned heartbeat (accepted: the ground station becomes a peer), then an arm command.
            gcs.sendto(ground.heartbeat_encode(6, 8, 0, 0, 4).pack(ground), ("127.0.0.1", gcs_local))
            arm = ground.command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            gcs.sendto(arm.pack(ground), ("127.0.0.1", gcs_local))
            try:
                data = gcs.recv(65536)
            except TimeoutError:
                continue
            for msg in parser.parse_buffer(data) or []:
                seen[msg.get_type()] = seen.get(msg.get_type(), 0) + 1
                if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1:
                    armed |= bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            if seen.get("HEARTBEAT", 0) >= 3 and seen.get("LOCAL_POSITION_NED", 0) >= 10:
                break
    finally:
        vehicle.terminate()
        vehicle.wait(timeout=10)
        gcs.close()
    assert seen.get("HEARTBEAT", 0) >= 3 and seen.get("LOCAL_POSITION_NED", 0) >= 10, seen  # read: works
    assert not armed and "COMMAND_ACK" not in seen  # write: the unsigned command never got an answer
    counters = json.loads((tmp_path / "v.json").read_text())["counters"]
    assert counters.get("unsigned_rejected", 0) > 0 and not any(k.startswith("command_result") for k in counters)
