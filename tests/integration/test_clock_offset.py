"""A process whose clock is off the run's is measured, corrected, and never logged at its own time (issue 19,
item 6), with real processes.

A field run by hand (Example 1 in realtime, in-process plants): every process is given t = 0 as a wall-clock
time (``--epoch ISO``), as on hosts synchronised by chrony. Follower 1 runs on a host whose wall clock is 3 s
ahead (the process run with ``time.time`` and ``time.time_ns`` 3 s ahead: no hook in the product), so it converts
the right t = 0 three seconds early, and numbers its messages (incarnations, ``agents.runtime.RealtimeOrder``) 3 s
in its receivers' future. On main it flew 3 s ahead of the run, and its rows, carrying its own time, hid it. Now,
through the proxy as over direct links (where the router's timestamps are the run's clock):

- the follower measures its offset from the deliveries and moves its t = 0 onto the run's clock, and its wall
  clock for the order of its messages (each said in its log, with the offset, to within 50 ms, after 100
  deliveries): its out-neighbours hear it again, nothing refused as out of order;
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
import sys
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


def _wall_ahead(argv: list[str], offset_s: float) -> list[str]:
    """``argv`` (``swarm_cmd``'s) run on a wall clock ``offset_s`` ahead: what the epoch's conversion, the
    incarnations and the orders read (the Zenoh router's timestamps are its own clock's, untouched)."""
    code = ("import runpy, sys, time; wall, wall_ns = time.time, time.time_ns; "
            f"time.time = lambda: wall() + {offset_s!r}; time.time_ns = lambda: wall_ns() + {round(offset_s * 1e9)}; "
            "sys.argv = ['swarm', *sys.argv[1:]]; runpy.run_module('sim.cli', run_name='__main__', alter_sys=True)")
    assert argv[1:3] == ["-m", "sim.cli"]
    return [sys.executable, "-c", code, *argv[3:]]


def _run(tmp_path: Path, ahead: str, *, routing: str = "proxy", wall: bool = False) -> Path:
    """Example 1 in realtime by hand, process ``ahead`` given a t = 0 ``OFFSET_S`` early (``wall``: run on a wall
    clock ``OFFSET_S`` ahead instead), the followers on ``routing``; returns the logs."""
    router = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.time() + START_IN_S
    run = f"clock{free_port()}"

    def common(name: str) -> list[str]:
        epoch_wall = t0 - (OFFSET_S if name == ahead and not wall else 0.0)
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
                                     "--mpc-phase", str(i - 1), "--routing", routing) for i in (1, 2, 3)},
    }
    if wall:
        commands[ahead] = _wall_ahead(commands[ahead], OFFSET_S)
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


@pytest.mark.parametrize("routing", ["direct", "proxy"])
def test_a_follower_on_a_host_three_seconds_ahead_corrects_its_clock_and_its_order_and_is_heard(
    tmp_path: Path, routing: str,
) -> None:
    logs = _run(tmp_path, "follower1", routing=routing, wall=True)
    follower1 = (logs / "follower1.log").read_text()
    run_clock = re.findall(r"this process's run clock is ([0-9.]+) s ahead of the run's \(the ([a-z' ]+);", follower1)
    wall = re.findall(r"this host's wall clock is ([0-9.]+) s ahead of the router's", follower1)
    assert run_clock and wall, follower1[-3000:]
    # 50 ms: the least transit and the 100 deliveries' spread stay in each minimum.
    assert abs(float(run_clock[0][0]) - OFFSET_S) < 0.05 and abs(float(wall[0]) - OFFSET_S) < 0.05, (run_clock, wall)
    assert run_clock[0][1] == ("router's timestamps" if routing == "direct" else "proxy's forwarding times")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    by_follower = summary["messages"]["per_follower"]
    refused_at = summary["messages"]["rejected_by_proxy"] if routing == "proxy" else {
        reason: sum(by_follower[i]["rejected"].get(reason, 0) for i in ("2", "3")) for reason in ("clock", "range")}
    # Its estimates stamped 3 s ahead are refused until it corrects itself (~1 s: 100 deliveries at 100 Hz)...
    assert refused_at.get("clock", 0) > 10, summary["messages"]
    # ... and none as out of order afterwards: numbered on the corrected wall clock, not 3 s in the future.
    assert refused_at.get("range", 0) == 0, summary["messages"]
    if routing == "direct":
        assert all("refusing node 1" in (logs / f"follower{i}.log").read_text() for i in (2, 3))
    assert all("run clock is" not in (logs / f"follower{i}.log").read_text() for i in (2, 3))  # theirs are right
    # The recorder, which knows the run's t = 0, refuses its statuses from the 3 s before it was corrected.
    assert summary["messages"]["rejected_by_recorder"].get("clock", 0) > 5, summary["messages"]
    rows = read_log(tmp_path / "run" / "log.csv")
    # After the correction it decides at the run's times again, up to the end of the run (not 3 s before it).
    assert max(float(r["t_s"]) for r in rows if r["agent"] == "1") > DURATION_S - 1.0
    for agent in ("1", "2", "3"):  # 2 and 3 hear only follower 1: they converge only if it is heard again
        late = [float(r["formation_error"]) for r in rows if r["agent"] == agent and float(r["t_s"]) >= DURATION_S - 3]
        assert late and max(late) < 0.5, (agent, late[-5:])
