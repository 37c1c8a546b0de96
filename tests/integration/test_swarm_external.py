"""`swarm up --vehicles external` (issue 18 item 6): it waits for a vehicle that comes up late, saying whom it
waits for, and gives up at once on a follower its vehicle refuses while the run goes on (8 refused restarts of
such a follower starved the others of CPU).

The vehicles are real MAVLink vehicle processes (``sim.vehicle``, which speaks as PX4) that the test starts itself,
as a SITL instance would be.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from agents.scenario import BUILTIN_SCENARIO_DIR
from sim.cli.admin import runs_registry
from sim.cli.common import ERROR_EXIT_CODE, VEHICLE_REFUSED_EXIT_CODE
from sim.cli.process import free_port
from sim.cli.up import WAITING_REPORT_S
from tests.integration.swarm_helpers import ROOT, Swarm, run_ids_alive


def _scenario(tmp_path: Path, api_port: int, autopilot: str) -> Path:
    """ex2_one flying an external vehicle at ``api_port``, said to be ``autopilot``."""
    text = (BUILTIN_SCENARIO_DIR / "ex2_one.toml").read_text()
    text = text.replace("[[agents]]\nid = 1\n", f'[[agents]]\nid = 1\nvehicle_url = "udpin:127.0.0.1:{api_port}"\n')
    text = text.replace('[vehicles]\nkind = "sim"\n', f'[vehicles]\nkind = "external"\nautopilot = "{autopilot}"\n')
    path = tmp_path / f"{autopilot}.toml"
    path.write_text(text)
    return path


def _vehicle(api_port: int) -> subprocess.Popen[bytes]:
    """A PX4-speaking vehicle on the ground at ex2_one's follower's initial state, sending to ``api_port``."""
    return subprocess.Popen(
        [sys.executable, "-m", "sim.vehicle", "--instance", "1", "--sysid", "1", "--api-remote-port", str(api_port),
         "--api-local-port", str(free_port(socket.SOCK_DGRAM)), "--no-gcs", "--init-ned", "10.0,0.0,0.0",
         "--ground-down-m", "0.0"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_a_vehicle_that_comes_up_late_is_waited_for_saying_whom_the_launcher_waits_for(tmp_path: Path) -> None:
    api_port = free_port(socket.SOCK_DGRAM)
    swarm = Swarm(tmp_path / "run", str(_scenario(tmp_path, api_port, "px4")), "--mode", "realtime",
                  "--duration", "3", "--start-timeout", "40")
    vehicle = None
    try:
        time.sleep(WAITING_REPORT_S + 5.0)  # the follower listens; nothing answers yet
        vehicle = _vehicle(api_port)
        text = swarm.wait(150)
    finally:
        swarm.kill()
        if vehicle is not None:
            vehicle.terminate()
            vehicle.wait(timeout=10)
    waiting = text.index("swarm up: waiting for follower1 (")
    assert waiting < text.index("every participant ready")  # said while it waited, then started
    assert "of at most 70 s" in text  # --start-timeout 40 + START_SLACK_S: longer than the default 62 s
    assert "restart" not in text  # waited for, not restarted
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["completeness"]["complete"]


def test_a_follower_its_vehicle_refuses_is_given_up_on_at_once_and_the_run_goes_on(tmp_path: Path) -> None:
    api_port = free_port(socket.SOCK_DGRAM)
    vehicle = _vehicle(api_port)
    swarm = Swarm(tmp_path / "run", str(_scenario(tmp_path, api_port, "ardupilot")), "--mode", "realtime",
                  "--duration", "3", "--start-timeout", "20")
    try:
        output, _ = swarm.process.communicate(timeout=150)
    finally:
        swarm.kill()
        vehicle.terminate()
        vehicle.wait(timeout=10)
    text = output.decode()
    # The results are incomplete (a follower was given up on): exit 2, with the reason in one line.
    assert swarm.process.returncode == ERROR_EXIT_CODE, text
    assert "follower1: its vehicle refused it" in text and "given up on, the run goes on" in text
    assert "restart 1" not in text  # never restarted
    assert "every participant ready" in text  # the leader and the recorder started the run without it
    completeness = json.loads((tmp_path / "run" / "summary.json").read_text())["completeness"]
    follower = completeness["processes"]["follower1"]
    assert follower["gave_up"] and follower["restarts"] == 0
    assert follower["exit_codes"] == [VEHICLE_REFUSED_EXIT_CODE] and "refused" in follower["gave_up_reason"]
    assert completeness["stop_reason"] == "end of run" and not completeness["complete"]
    assert any(p.startswith("follower1 was given up on after 0 restarts") for p in completeness["problems"])
    log = (tmp_path / "run" / "logs" / "follower1.log").read_text()
    assert "MAV_AUTOPILOT" in log  # why it was refused, in its own log
    assert run_ids_alive(swarm.run_id) == []


def test_sigint_while_waiting_for_external_vehicles_stops_every_child_and_says_why(tmp_path: Path) -> None:
    swarm = Swarm(tmp_path / "run", str(_scenario(tmp_path, free_port(socket.SOCK_DGRAM), "px4")), "--mode",
                  "realtime", "--duration", "3", "--start-timeout", "60")
    try:
        # Every process up (the proxy, the recorder, the leader, the follower waiting for its vehicle).
        status = swarm.wait_until(lambda s: all(p["pid"] for p in s["processes"].values()), 60, "every process")
        assert set(status["processes"]) == {"proxy", "recorder", "leader", "follower1"}  # no vehicle of its own
        assert status["epoch"] is None and status["agents"][0]["state"] == "starting"
        swarm.process.send_signal(signal.SIGINT)
        output, _ = swarm.process.communicate(timeout=15)
    finally:
        swarm.kill()
    text = output.decode()
    assert swarm.process.returncode == 130, text
    assert "swarm up: stopping every process: signal SIGINT" in text
    time.sleep(0.5)
    assert run_ids_alive(swarm.run_id) == []
    assert not (runs_registry() / f"{swarm.run_id}.json").exists()  # `swarm status` no longer finds it
