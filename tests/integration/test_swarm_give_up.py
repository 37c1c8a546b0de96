"""`swarm up` gives up at once on a follower its vehicle refuses, and the run goes on (issue 18 item 6: 8 refused
restarts of such a follower starved the others of CPU).

The vehicle is a real MAVLink vehicle process (``sim.vehicle``, which speaks as PX4) flown as an external vehicle
by a follower told it is ArduPilot: the follower's link refuses it at the heartbeat (the mode numbers and thrust
would be wrong), which no restart can change.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

from agents.scenario import BUILTIN_SCENARIO_DIR
from sim.cli.common import ERROR_EXIT_CODE, VEHICLE_REFUSED_EXIT_CODE
from sim.cli.process import free_port
from tests.integration.swarm_helpers import ROOT, Swarm, run_ids_alive


def _scenario(tmp_path: Path, api_port: int) -> Path:
    """ex2_one flying an external vehicle at ``api_port``, said to be ArduPilot."""
    text = (BUILTIN_SCENARIO_DIR / "ex2_one.toml").read_text()
    text = text.replace("[[agents]]\nid = 1\n", f'[[agents]]\nid = 1\nvehicle_url = "udpin:127.0.0.1:{api_port}"\n')
    text = text.replace('[vehicles]\nkind = "sim"\n', '[vehicles]\nkind = "external"\nautopilot = "ardupilot"\n')
    path = tmp_path / "refused.toml"
    path.write_text(text)
    return path


def test_a_follower_its_vehicle_refuses_is_given_up_on_at_once_and_the_run_goes_on(tmp_path: Path) -> None:
    api_port = free_port(socket.SOCK_DGRAM)
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "sim.vehicle", "--instance", "1", "--sysid", "1", "--api-remote-port", str(api_port),
         "--api-local-port", str(free_port(socket.SOCK_DGRAM)), "--no-gcs"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    swarm = Swarm(tmp_path / "run", str(_scenario(tmp_path, api_port)), "--mode", "realtime", "--duration", "3",
                  "--start-timeout", "20")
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
