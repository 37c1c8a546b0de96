"""The distributed swarm as real processes over Zenoh on loopback (issue 3's acceptance tests)."""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from agents.scenario import load_scenario
from bridge.tlog import read_follower_states, states_at
from sim.cli.process import t0_from_output
from sim.world.reference import run_reference
from tests.integration.swarm_helpers import ROOT, Swarm, read_log, run_ids_alive

pytestmark = pytest.mark.slow

EX1 = ROOT / "deploy" / "scenarios" / "ex1.toml"
EX2 = ROOT / "deploy" / "scenarios" / "ex2.toml"
TIMINGS = {"solve_ms", "solve_cpu_ms"}  # measured, not computed: they differ between any two runs
SKIP = TIMINGS | {"source"}  # 'source' is compared separately


def _reference_rows(path: Path, duration: float, tmp: Path, *, ground: bool = True) -> list[dict[str, str]]:
    # `swarm up`'s vehicles start on the ground (and ex1's followers have none): its reference has it too.
    scenario = load_scenario(path)
    result = run_reference(scenario, duration_s=duration, ground=ground)
    result.log.write(tmp, duration)
    return read_log(tmp / "log.csv")


def _max_differences(a: list[dict[str, str]], b: list[dict[str, str]]) -> dict[str, float]:
    assert len(a) == len(b) and len(a) > 0
    worst: dict[str, float] = {}
    for ra, rb in zip(a, b, strict=True):
        assert (ra["t_s"], ra["agent"]) == (rb["t_s"], rb["agent"])
        for key, value in ra.items():
            if key in SKIP:
                continue
            va, vb = float(value), float(rb[key])
            if math.isnan(va) and math.isnan(vb):
                continue
            worst[key] = max(worst.get(key, 0.0), abs(va - vb))
    return worst


@pytest.fixture(scope="module")
def ex1_lockstep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ex1-lockstep")
    Swarm(out, str(EX1), "--mode", "lockstep").wait(120)
    return out


def test_ex1_lockstep_equals_the_reference(ex1_lockstep: Path, tmp_path: Path) -> None:
    # Same discrete scheme, same float64 arithmetic, values carried bit-exactly by msgpack: every logged value
    # must agree within 1e-9 (measured: ~1e-14, from the order of float sums only).
    distributed = read_log(ex1_lockstep / "log.csv")
    reference = _reference_rows(EX1, load_scenario(EX1).timing.duration_s, tmp_path)
    worst = _max_differences(distributed, reference)
    assert max(worst.values()) < 1e-9, sorted(worst.items(), key=lambda kv: -kv[1])[:5]
    assert [r["source"] for r in distributed] == [r["source"] for r in reference]
    summary = json.loads((ex1_lockstep / "summary.json").read_text())
    assert summary["mode"] == "lockstep" and summary["scenario"] == "ex1"
    assert all(a["restarts"] == 0 for a in summary["agents"])
    assert summary["messages"]["delivered"] > 0 and summary["messages"]["rejected_by_followers"] == {}
    assert (ex1_lockstep / "figures" / "formation_errors.png").exists()


def test_same_seed_gives_identical_logs(ex1_lockstep: Path, tmp_path: Path) -> None:
    Swarm(tmp_path, str(EX1), "--mode", "lockstep").wait(120)
    a, b = read_log(ex1_lockstep / "log.csv"), read_log(tmp_path / "log.csv")
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert {k: v for k, v in ra.items() if k not in TIMINGS} == {k: v for k, v in rb.items() if k not in TIMINGS}


def test_ex2_lockstep_through_mavlink_vehicles_matches_the_reference(tmp_path: Path) -> None:
    # Every follower flies its own `swarm vehicle` through MAVLink. LOCAL_POSITION_NED carries float32, so the
    # state the MPC sees is rounded to ~1e-6 relative (|x| <= 20 m: ~2e-6 m) at every MPC instant; the stable
    # closed loop keeps that from growing. Tolerances: states and errors 1e-3, inputs 5e-2 (an input can move
    # within the solver's tolerance when the state moves by 1e-6 near an active bound). Measured: see notes.
    out = tmp_path / "run"
    Swarm(out, str(EX2), "--mode", "lockstep", "--duration", "30").wait(240)
    distributed = read_log(out / "log.csv")
    reference = _reference_rows(EX2, 30.0, tmp_path / "ref")
    worst = _max_differences(distributed, reference)
    for key, value in worst.items():
        bound = 5e-2 if key.startswith("u_") else 1e-3
        if key.startswith(("xi_hat", "c_", "xi0", "w_")) or key.endswith(("dynamics_error", "displacement_error")):
            bound = 1e-6  # the observers do not see the vehicle at all
        assert value < bound, (key, value)
    summary = json.loads((out / "summary.json").read_text())
    for agent in summary["agents"]:
        assert agent["formation_error_final"] < 2e-2
        assert agent["input_bound_violations"] == 0
    assert all((out / f"follower{i}.tlog").stat().st_size > 1000 for i in range(1, 6))
    # Every vehicle starts on its ground, at its take-off height, and never goes below it; follower 1, whose first
    # commands tilt too far to lift, is lifted off at once (it sat there ~9 s without the lift-off rule).
    assert min(float(r["x_2"]) for r in distributed) >= -1e-6  # float32 telemetry
    assert summary["agents"][0]["lift_off_instants"] >= 1
    one_at_10 = next(r for r in distributed if r["agent"] == "1" and float(r["t_s"]) >= 10.0)
    assert float(one_at_10["formation_error"]) < 0.1


def test_runtime_faults_change_weights_and_an_outage_delays_convergence(tmp_path: Path) -> None:
    swarm = Swarm(tmp_path / "run", str(EX2), "--mode", "realtime", "--duration", "22", "--vehicles", "plant")
    try:
        swarm.wait_until(lambda s: all(a.get("t_s", 0) >= 1.0 for a in s["agents"]), 30, "the run to start")
        # Bad requests change nothing and say why.
        bad = swarm.fault("set", "--edge", "1-2", "--drop", "1.5")
        assert bad.returncode == 2 and "[0, 1]" in bad.stderr
        assert "Assumption 2" in swarm.fault("set", "--edge", "1-2", "--weight-scale", "0").stderr
        assert "unknown edge" in swarm.fault("set", "--edge", "2-1", "--drop", "0.1").stderr
        # Fading on 1 -> 2: follower 2 must receive half its weight (1 + 0.5 sin(t) rand, so within [0.25, 0.75]).
        assert swarm.fault("set", "--edge", "1-2", "--weight-scale", "0.5").returncode == 0
        status = swarm.wait_until(
            lambda s: 0.2 < s["agents"][1].get("weights", {}).get("1-2", 9) < 0.8, 10, "faded weight on 1-2")
        # Outage on 1 -> 3, the only in-edge of follower 3, while the estimates are still converging.
        assert swarm.fault("set", "--edge", "1-3", "--cut-s", "5").returncode == 0
        cut_at = status["elapsed_s"]
        during = swarm.wait_until(lambda s: s["elapsed_s"] > cut_at + 4.0, 10, "the outage to last")
        # Follower 3 now holds follower 1's estimate from the cut and converges to that stale value; follower 1,
        # pinned, keeps converging (rate ~1/s): after 4 s their errors are more than 10x apart.
        three, one = during["agents"][2], during["agents"][0]
        assert three["dynamics_error"] > 10 * one["dynamics_error"], (three, one)
        assert swarm.fault("clear", "--all").returncode == 0
        cleared = swarm.wait_until(lambda s: s["agents"][1].get("weights", {}).get("1-2", 0) > 0.5, 10, "weights back")
        assert cleared["agents"][1]["weights"]["1-2"] >= 0.5
        swarm.wait(60)
    finally:
        swarm.kill()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    three = summary["agents"][2]
    assert three["dynamics_error_final"] < 1e-4  # reconverged after the outage
    ops = [e["op"] for e in summary["fault_events"]]
    assert ops == ["set", "set", "clear"]
    assert summary["messages"]["dropped_by_fault"].get("cut", 0) > 50  # ~5 s at 50 Hz


def test_a_killed_follower_is_restarted_and_reconverges(tmp_path: Path) -> None:
    swarm = Swarm(tmp_path / "run", str(EX2), "--mode", "realtime", "--duration", "24", "--vehicles", "plant")
    try:
        status = swarm.kill_at("follower4", 2.0, 30)
        pid = status["processes"]["follower4"]["pid"]
        restarted = swarm.wait_until(lambda s: s["processes"]["follower4"]["restarts"] == 1
                                     and s["processes"]["follower4"]["pid"] not in (None, pid), 20, "the restart")
        # The first start waited for the launcher's epoch; the restart is given it on its command line.
        argv = Path(f"/proc/{restarted['processes']['follower4']['pid']}/cmdline").read_bytes().split(b"\0")
        assert float(argv[argv.index(b"--epoch") + 1]) == status["epoch"]
        epoch_wall = time.time() - (time.monotonic() - status["epoch"])  # same host, same monotonic clock
        output = swarm.wait(60)
    finally:
        swarm.kill()
    # The launcher says when t = 0 was on the wall clock (to line the run up with the vehicles' own logs); both
    # come from the same epoch, so only the two clock readings apart differ (0.25 s: this VM stalls ~0.1 s).
    assert abs(t0_from_output(output) - epoch_wall) < 0.25
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    four = summary["agents"][3]
    assert four["restarts"] == 1
    # The epoch was fixed once every follower was ready: each made its first decision at its first MPC instant,
    # its phase (realtime MPC instants are phased over delta, sim/launch.py: mpc_phase), so none started late.
    from sim.cli.process import mpc_phase

    timing = load_scenario(EX2).timing
    rows = read_log(tmp_path / "run" / "log.csv")
    first = {a: min(float(r["t_s"]) for r in rows if r["agent"] == str(a)) for a in range(1, 6)}
    assert first == {a: pytest.approx(mpc_phase(a, timing.ticks_per_mpc) * timing.observer_step_s, abs=1e-9)
                     for a in range(1, 6)}
    assert len(set(first.values())) == 5  # the five followers decide on five different ticks
    # Every node's final real-time counters reached the summary; follower 4's are summed over its two
    # incarnations, the killed one's from its last status (kill -9 sends no final report).
    realtime = summary["realtime"]
    assert realtime["leader"]["final"] and set(realtime["followers"]) == {"1", "2", "3", "4", "5"}
    assert all(f["final"] and f["incarnations"] == 1 for a, f in realtime["followers"].items() if a != "4")
    assert realtime["followers"]["4"]["incarnations"] == 2 and not realtime["followers"]["4"]["final"]
    # Restarted with fresh (zero) estimates at ~3 s; ~20 s later they have reconverged (realtime floor ~1e-2).
    assert four["dynamics_error_final"] < 1e-3 and four["leader_state_error_final"] < 0.1
    assert four["formation_error_final"] < 0.2


def test_lockstep_a_killed_follower_rejoins_at_the_slowest_tick_and_reconverges(tmp_path: Path) -> None:
    # Lockstep has no global barrier (sim/network/lockstep.py): the others go on without the dead follower, its restart
    # rejoins at the slowest participant's tick with fresh estimates, and the run ends normally.
    swarm = Swarm(tmp_path / "run", str(EX2), "--mode", "lockstep", "--duration", "60", "--vehicles", "plant")
    try:
        swarm.kill_at("follower4", 4.0, 60)
        assert "stopped (end of run)" in swarm.wait(120)
    finally:
        swarm.kill()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["restarts"]["follower4"] == 1 and summary["stop_reason"] == "end of run"
    assert summary["messages"]["undeliverable"] > 0  # what 2 and 3 sent it while it was out
    rows = [r for r in read_log(tmp_path / "run" / "log.csv") if r["agent"] == "4"]
    times = [float(r["t_s"]) for r in rows]
    gap = max(range(1, len(times)), key=lambda k: times[k] - times[k - 1])
    assert times[gap] - times[gap - 1] > 1.0  # the MPC instants it missed while dead
    assert float(rows[gap]["leader_state_error"]) > 1.0  # it came back with fresh (zero) estimates ...
    four = summary["agents"][3]
    assert times[-1] == pytest.approx(60.0)  # ... ran to the end ...
    # ... and reconverged from its in-neighbours (the reference reaches ~1e-12 in 30 s from the start).
    assert four["leader_state_error_final"] < 1e-3 and four["dynamics_error_final"] < 1e-3


def test_sigterm_to_the_launcher_leaves_no_process(tmp_path: Path) -> None:
    swarm = Swarm(tmp_path / "run", str(EX1), "--mode", "realtime", "--duration", "300")
    try:
        # The run must have started (every participant ready, the recorder included: the epoch is fixed), or a
        # recorder still importing would stop in its set-up and rightly write nothing.
        swarm.wait_until(lambda s: all(a["alive"] for a in s["agents"]) and s["epoch"] is not None, 60,
                         "followers alive and the epoch fixed")
        assert len(run_ids_alive(swarm.run_id)) >= 6
        started = time.monotonic()
        swarm.process.send_signal(signal.SIGTERM)
        output, _ = swarm.process.communicate(timeout=15)
        assert time.monotonic() - started < 8.0  # 5 s for the children plus writing the results
        assert "signal SIGTERM" in output.decode()
        time.sleep(0.5)
        assert run_ids_alive(swarm.run_id) == []
    finally:
        swarm.kill()
    assert (tmp_path / "run" / "summary.json").exists()


def test_one_follower_flies_its_mavlink_vehicle_to_formation_in_realtime(tmp_path: Path) -> None:
    # The bridge's realtime path (20 Hz setpoint stream, offboard handshake, telemetry) against `swarm vehicle`.
    out = tmp_path / "run"
    output = Swarm(out, str(ROOT / "deploy" / "scenarios" / "ex2_one.toml"), "--mode", "realtime", "--duration",
                   "25").wait(90)
    summary = json.loads((out / "summary.json").read_text())
    (agent,) = summary["agents"]
    # Measured 0.016-0.02 m at 25 s in realtime; 0.5 m leaves margin for a loaded machine, against an initial
    # formation error of sqrt(1.1^2 + 3^2 + 1.2^2) = 3.4 (the leader starts moving at 3 m/s).
    assert agent["formation_error_final"] < 0.5
    assert agent["input_bound_violations"] == 0
    rows = read_log(out / "log.csv")
    assert float(rows[0]["formation_error"]) > 3.0
    vehicle = json.loads((out / "vehicle1.json").read_text())
    assert vehicle, "the vehicle wrote its counters at exit"
    # The state the MPC used is the vehicle's at each MPC instant (bridge/sample_time.py), not the last telemetry
    # sample, up to 33 ms old: at ~1.8 m/s up to 6 cm and, held, the velocity up to ~1e-2 m/s off. The truth:
    # the .tlog's samples interpolated at the instants (bridge/tlog.py). Measured after the move 0.03-1.1 mm
    # and 0.07-0.3 mm/s; before it 7-38 mm. Bounds 5 mm and 2 mm/s: the truth itself comes from 30 Hz samples.
    t0 = t0_from_output(output)
    sample_times, states = read_follower_states(out / "follower1.tlog")
    moving = [r for r in rows if r["source"] and float(r["t_s"]) >= 5.0]
    t = np.array([float(r["t_s"]) for r in moving])
    used = np.array([[float(r[f"x_{j}"]) for j in range(6)] for r in moving])
    truth = states_at(t0 + t, sample_times, states)
    assert np.median(np.linalg.norm(used[:, :3] - truth[:, :3], axis=1)) < 5e-3
    assert np.median(np.linalg.norm(used[:, 3:] - truth[:, 3:], axis=1)) < 2e-3


def test_external_router(tmp_path: Path) -> None:
    # `--router` makes every process, the proxy included, a client of an existing router (here a plain Zenoh
    # router process standing in for zenohd); the run must still equal the reference.
    import subprocess
    import sys

    from tests.integration.swarm_helpers import free_tcp_port

    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    code = (f"import sys, time, signal; sys.path.insert(0, {str(ROOT)!r}); from agents.bus import Bus; "
            f"b = Bus({endpoint!r}, router=True); signal.sigwait({{signal.SIGTERM}})")
    router = subprocess.Popen([sys.executable, "-c", code])
    try:
        time.sleep(1.0)
        swarm = Swarm(tmp_path / "run", str(EX1), "--mode", "lockstep", "--duration", "6", "--router", endpoint)
        swarm.wait(90)
    finally:
        router.terminate()
        router.wait(timeout=10)
    distributed = read_log(tmp_path / "run" / "log.csv")
    reference = _reference_rows(EX1, 6.0, tmp_path / "ref")
    assert max(_max_differences(distributed, reference).values()) < 1e-9
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["router"] == endpoint


def test_a_busy_listen_endpoint_is_refused_before_anything_starts(tmp_path: Path) -> None:
    # Another swarm (here a plain socket) already holds the port: `swarm up` must say so and start nothing,
    # instead of running its followers against whoever holds the port.
    import socket
    import subprocess

    from tests.integration.swarm_helpers import free_tcp_port, swarm_cmd

    port = free_tcp_port()
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", port))
        holder.listen()
        started = time.monotonic()
        out = subprocess.run(swarm_cmd("up", str(EX1), "--listen", f"tcp/127.0.0.1:{port}", "--out",
                                       str(tmp_path / "run"), "--quiet", "--no-gcs"),
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"tcp/127.0.0.1:{port} is already in use" in out.stderr
    assert "--listen" in out.stderr
    assert time.monotonic() - started < 15.0  # no child was started, so nothing to wait for
    assert not (tmp_path / "run" / "logs").exists()
