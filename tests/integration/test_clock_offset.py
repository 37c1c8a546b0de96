"""A process whose clock is off the run's is measured, corrected, and never logged at its own time (issue 19,
item 6), with real processes.

A field run by hand (Example 1 in realtime, in-process plants): every process is given t = 0 as a wall-clock
time (``--epoch ISO``), as on hosts synchronised by chrony; follower 1 is given a t = 0 three seconds early, which
is what a host whose wall clock is 3 s ahead makes of the right one (it converts the time with its own clock).
No test hook is involved: the follower's only view of the run's clock is the proxy's forwarding time on every
delivery. On main it flew 3 s ahead of the run, and its rows, carrying its own time, hid it. Now:

- the follower measures its offset from the deliveries and moves its t = 0 onto the run's clock (said in its log,
  with the offset, to within 50 ms, after 100 deliveries);
- the recorder, which knows the run's t = 0, refuses every status from the future (``clock``): no row of
  follower 1 is logged at a time the run had not reached.

The leader, given t = 0 three seconds early, has no delivery to measure its clock by: the proxy, on the run's
clock, refuses its estimates stamped in the run's future and says so, rather than let the followers fly its
xi_0 of t + 3 s.
"""

from __future__ import annotations

import datetime as dt
import json
import re
import subprocess
import time
from pathlib import Path

import pytest

from sim.cli.process import free_port
from tests.integration.swarm_helpers import ROOT, read_log, swarm_cmd

pytestmark = pytest.mark.slow
OFFSET_S = 3.0
DURATION_S = 12.0
START_IN_S = 20.0  # imports and the MPC's build of three followers on a busy 2-core machine


def _iso(wall_s: float) -> str:
    return dt.datetime.fromtimestamp(wall_s, dt.UTC).isoformat().replace("+00:00", "Z")


def _run(tmp_path: Path, ahead: str) -> Path:
    """Example 1 in realtime by hand, process ``ahead`` given a t = 0 ``OFFSET_S`` early; returns the logs."""
    router = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.time() + START_IN_S
    run = f"clock{free_port()}"

    def common(name: str) -> list[str]:
        epoch_wall = t0 - (OFFSET_S if name == ahead else 0.0)
        return ["--scenario", "ex1", "--mode", "realtime", "--run", run, "--duration", str(DURATION_S),
                "--epoch", _iso(epoch_wall)]

    logs = tmp_path / "logs"
    logs.mkdir()
    commands = {
        "proxy": swarm_cmd("proxy", *common("proxy"), "--listen", router),
        "leader": swarm_cmd("leader", *common("leader"), "--router", router),
        "recorder": swarm_cmd("recorder", *common("recorder"), "--router", router, "--out", str(tmp_path / "run"),
                              "--no-figures"),
        **{f"follower{i}": swarm_cmd("agent", *common(f"follower{i}"), "--id", str(i), "--router", router,
                                     "--mpc-phase", str(i - 1)) for i in (1, 2, 3)},
    }
    processes: dict[str, subprocess.Popen[bytes]] = {}
    try:
        for name, argv in commands.items():
            with (logs / f"{name}.log").open("wb") as sink:
                processes[name] = subprocess.Popen(argv, cwd=ROOT, stdout=sink, stderr=subprocess.STDOUT)
            time.sleep(0.3 if name == "proxy" else 0.0)
        deadline = time.monotonic() + START_IN_S + DURATION_S + 60
        for process in processes.values():
            process.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
                process.wait()
    return logs


def test_a_follower_three_seconds_ahead_is_corrected_and_its_future_rows_refused(tmp_path: Path) -> None:
    logs = _run(tmp_path, "follower1")
    follower1 = (logs / "follower1.log").read_text()
    said = re.findall(r"CLOCK OFFSET: this process's run clock is ([0-9.]+) s ahead of", follower1)
    assert said, follower1[-3000:]  # on main: nothing measured, nothing said
    assert abs(float(said[0]) - OFFSET_S) < 0.05, said
    assert all("CLOCK OFFSET" not in (logs / f"follower{i}.log").read_text() for i in (2, 3))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    refused = summary["messages"]["rejected_by_recorder"].get("clock", 0)
    assert refused > 5, summary["messages"]  # its statuses from the 3 s before it was corrected
    rows = [r for r in read_log(tmp_path / "run" / "log.csv") if r["agent"] == "1"]
    # After the correction it decides at the run's times again, up to the end of the run (not 3 s before it).
    assert rows and max(float(r["t_s"]) for r in rows) > DURATION_S - 1.0
    late = [float(r["formation_error"]) for r in rows if float(r["t_s"]) >= DURATION_S - 3.0]
    assert late and max(late) < 0.5, late


def test_a_leader_three_seconds_ahead_is_refused_by_the_proxy_and_said_so_not_followed(tmp_path: Path) -> None:
    # The leader has no delivery to measure its clock by, and its xi_0 of t + 3 s would make every follower
    # fly 3 s ahead of the run's leader (the age of a message is never taken below zero). The proxy, on the
    # run's clock, refuses every estimate stamped beyond the bound, and says so once, naming the node.
    logs = _run(tmp_path, "leader")
    proxy = (logs / "proxy.log").read_text()
    assert "refusing node 0" in proxy and "CLOCK OFFSET" in proxy, proxy[-3000:]
    assert "refusing node 1" not in proxy  # the followers' clocks are the run's
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    refused = summary["messages"]["rejected_by_proxy"].get("clock", 0)
    ticks = DURATION_S / 0.02
    assert refused > 0.8 * ticks, summary["messages"]  # all the leader's estimates (a few may be late or lost)
    assert all("CLOCK OFFSET" not in (logs / f"follower{i}.log").read_text() for i in (1, 2, 3))
