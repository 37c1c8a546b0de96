"""A run survives kill -9 of its router (realtime) and of a simulated vehicle, and says what it lost."""

from __future__ import annotations

import json
import os
import signal
import stat
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from tests.integration.swarm_helpers import ROOT, Swarm, read_log

pytestmark = pytest.mark.slow

EX1 = ROOT / "deploy" / "scenarios" / "ex1.toml"
EX2 = ROOT / "deploy" / "scenarios" / "ex2.toml"
EX2_ONE = ROOT / "deploy" / "scenarios" / "ex2_one.toml"


def test_realtime_the_router_is_restarted_the_clients_reconnect_and_the_outage_is_recorded(tmp_path: Path) -> None:
    out = tmp_path / "run"
    swarm = Swarm(out, str(EX1), "--mode", "realtime", "--duration", "16")
    try:
        swarm.kill_at("proxy", 4.0, 60)
        output = swarm.wait(90)  # exit 0: the results are complete, the lost rows explained by the outage
    finally:
        swarm.kill()
    assert "stopped (end of run)" in output
    summary = json.loads((out / "summary.json").read_text())
    completeness = summary["completeness"]
    assert summary["restarts"]["proxy"] == 1 and completeness["complete"]
    ((began, ended),) = completeness["router_outages_s"]
    assert 3.0 < began < ended < 12.0  # seen and closed once every follower was heard again
    for f in completeness["followers"].values():
        assert f["missing_by_cause"].get("router", 0) > 0 and f["unaccounted"] <= f["tolerance"]
    # The followers heard each other again through the new router: the leader-state estimates, which drift
    # without neighbours, are back at the realtime floor (measured 6e-6 to 3e-5; 1e-3 leaves margin for load).
    assert all(a["leader_state_error_final"] < 1e-3 for a in summary["agents"])
    rows = read_log(out / "log.csv")
    assert max(float(r["t_s"]) for r in rows) == pytest.approx(16.0, abs=0.25)


def _restarted_vehicle_times(tlog: Path, system: int) -> tuple[int, int]:
    """From a follower's .tlog (the vehicle's stamps are the lockstep sim time): the sim time (ms) at which a
    restarted vehicle was first back (its first position stamped past the last one of the vehicle it replaced)
    and the sim time of the last position before its first armed heartbeat."""
    log = mavutil.mavlink_connection(str(tlog))
    last_ms, before_ms, back_ms, armed_ms = 0, None, None, None
    flown = False
    try:
        while (msg := log.recv_msg()) is not None and armed_ms is None:
            if msg.get_srcSystem() != system or msg._link != 0:  # received from the vehicle
                continue
            if msg.get_type() == "LOCAL_POSITION_NED":
                last_ms = msg.time_boot_ms
                if before_ms is not None and back_ms is None and last_ms > before_ms:
                    back_ms = last_ms
            elif msg.get_type() == "HEARTBEAT" and msg.type != mavutil.mavlink.MAV_TYPE_GCS:
                armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                if armed and before_ms is None:
                    flown = True
                elif not armed and flown and before_ms is None:
                    before_ms = last_ms  # the new vehicle's first heartbeat
                elif armed and back_ms is not None:
                    armed_ms = last_ms
    finally:
        log.close()
    assert back_ms is not None and armed_ms is not None, (before_ms, back_ms)
    return back_ms, armed_ms


def test_realtime_faults_set_at_runtime_hold_after_the_router_is_killed(tmp_path: Path) -> None:
    out = tmp_path / "run"
    swarm = Swarm(out, str(EX2), "--mode", "realtime", "--duration", "20", "--vehicles", "plant")
    try:
        swarm.wait_until(lambda s: all(a.get("t_s", 0) >= 2.0 for a in s["agents"]), 60, "the run")
        # An hour-long outage of 1 -> 3 (follower 3's only in-edge) and a fading of 1 -> 2.
        assert swarm.fault("set", "--edge", "1-3", "--cut-s", "3600").returncode == 0
        assert swarm.fault("set", "--edge", "1-2", "--weight-scale", "0.5").returncode == 0
        status = swarm.status()
        os.kill(status["processes"]["proxy"]["pid"], signal.SIGKILL)
        swarm.wait_until(lambda s: s["processes"]["proxy"]["restarts"] == 1 and s["processes"]["proxy"]["running"]
                         and s["elapsed_s"] > status["elapsed_s"] + 3.0, 30, "the router back")

        def listed() -> dict[str, Any]:
            reply = swarm.fault("list", "--json")
            assert reply.returncode == 0, reply.stderr
            return dict(json.loads(reply.stdout))

        # The new proxy (its counters start at zero) drops 1 -> 3 again: the cut holds.
        deadline = time.monotonic() + 15.0
        while (now := listed())["stats"]["dropped_by_edge"].get("1-3", 0) == 0 and time.monotonic() < deadline:
            time.sleep(0.5)
        assert now["stats"]["dropped_by_edge"].get("1-3", 0) > 0 and now["stats"]["forwarded"] > 0, now["stats"]
        edges = {e["edge"]: e for e in now["edges"]}
        assert edges["1-3"]["network_now"]["cut"] and edges["1-3"]["network_now"]["until_s"] > 3000.0
        assert edges["1-2"]["runtime_weight_scale"] == 0.5 and edges["2-4"]["network_now"] is None
        swarm.wait(90)
    finally:
        swarm.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["restarts"]["proxy"] == 1
    ops = [e["op"] for e in summary["fault_events"]]
    assert ops[-1] == "restore" and ops.count("set") == 2, summary["fault_events"]
    assert summary["fault_events"][-1]["edges"] == ["1-2", "1-3"]
    assert "restored the runtime faults" in (out / "logs" / "proxy.log").read_text()
    assert stat.S_IMODE((out / "proxy-faults.json").stat().st_mode) == 0o600


def test_a_restarted_simulated_vehicle_is_flown_again_by_its_follower(tmp_path: Path) -> None:
    out = tmp_path / "run"
    swarm = Swarm(out, str(EX2), "--mode", "lockstep", "--duration", "40")  # measured: vehicle 3 at 1e-3 m at 40 s
    try:
        swarm.kill_at("vehicle3", 5.0, 90)
        swarm.wait(180)
    finally:
        swarm.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["restarts"]["vehicle3"] == 1 and summary["restarts"]["follower3"] == 0
    assert summary["completeness"]["complete"]
    assert "re-engaging on the next command (auto_reengage)" in (out / "logs" / "follower3.log").read_text()
    assert "vehicle 3 re-engaged" in (out / "logs" / "follower3.log").read_text()
    # The new vehicle starts disarmed at the scenario's start pose, on the ground (its take-off height, z = 0).
    rows = [r for r in read_log(out / "log.csv") if r["agent"] == "3"]
    grounded = [float(r["t_s"]) for r in rows if abs(float(r["x_2"])) < 1e-3 and float(r["t_s"]) > 5.0]
    assert grounded, "the restarted vehicle was never seen on the ground at its start pose"
    assert max(float(r["formation_error"]) for r in rows if float(r["t_s"]) in grounded) > 5.0
    # In lockstep the follower re-engages it within the tick that first sees it back (the world waits for that
    # tick): armed at the simulated instant it is back. Before, the re-engage ran in a worker waiting in wall
    # time while the run went on at several times real time: 10-24 simulated seconds on the ground.
    back_ms, armed_ms = _restarted_vehicle_times(out / "follower3.tlog", system=3)
    assert 5000 <= back_ms <= armed_ms <= back_ms + 200, (back_ms, armed_ms)  # within one MPC period (measured 0)
    assert summary["agents"][2]["formation_error_final"] < 0.05


def test_lockstep_with_one_follower_a_killed_follower_rejoins_and_the_run_ends(tmp_path: Path) -> None:
    out = tmp_path / "run"
    started = time.monotonic()
    swarm = Swarm(out, str(EX2_ONE), "--mode", "lockstep", "--duration", "30")
    try:
        swarm.kill_at("follower1", 5.0, 90)
        # Before: the leader, alone in the tick set, ran to the end in half a second; the restarted follower
        # (which also found its vehicle's position stream stopped) waited for a clock that never came, and
        # `swarm up` for its 600 s timeout. Measured now: 10 s wall for the whole 30 s run.
        swarm.wait(60)
    finally:
        swarm.kill()
    assert time.monotonic() - started < 60.0
    summary = json.loads((out / "summary.json").read_text())
    completeness = summary["completeness"]
    assert summary["restarts"]["follower1"] == 1 and completeness["complete"]
    (follower,) = completeness["followers"].values()
    assert follower["incarnations"] == 2 and set(follower["missing_by_cause"]) == {"restart"}
    assert follower["missing"] <= 5  # the ticks between the kill and the rejoin (measured: 2 MPC instants)
    proxy_log = (out / "logs" / "proxy.log").read_text()
    assert "participant 1 is gone" in proxy_log and "participant 1 (re)joined" in proxy_log
    # Flown on from where its vehicle was: back in formation (undisturbed: ~1e-3 at 30 s).
    assert summary["agents"][0]["formation_error_final"] < 0.05
