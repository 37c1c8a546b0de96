"""This machine's ceilings for the distributed runtime's targets: what the least work the design allows reaches here.

``bench/swarm.py`` measures the product against the runtime's targets (lockstep Example 2 >= 10x real time, >= 100
real-time follower processes, the proxy forwarding >= 50k messages/s). This script measures, on the same machine
and through the same bus (``agents.bus.Bus``: the product's Zenoh configuration, one-thread client sessions,
callbacks on Zenoh's thread, blocking congestion control), processes that do only what the design cannot avoid
and nothing else, so each target can be read against what is possible here at all. Every process is real: its
own OS process, a real Zenoh session, real loopback TCP. Each figure is an upper bound for the product (a lower
bound of its cost): null processes skip the product's validation, logging, fault logic and status reports.

followers  N null followers (``--followers``, default 100) in a binary tree, each its own process with a client
           session: it wakes every h (``time.sleep`` to the next tick, as the product's realtime loop does),
           publishes an estimate of Example 2's size on tx/<i> and keeps the latest estimate of its parent
           (i // 2) from a subscription, nothing else; a router-mode process between them routes in Zenoh only.
           The math a follower must do per simulated second (observer, MPC, plant) is measured in one process
           by the reference simulation (``sim.world.reference.ClosedLoop``) on the same scenario ``bench/swarm.py
           --only scale`` runs (h = 50 ms, delta = 0.2 s, T = 0.8 s), warm caches. Ceiling: the N for which
           N x (null + math) + the router's CPU fills every core: reached only at 100 % CPU, with no proxy
           logic, no recorder, no cache misses and no margin for a deadline.
lockstep   Example 2's participants (the leader and 5 followers) as null processes exchanging one clock and one
           reply per tick through a Python hub that sends tick k + 1 once every reply of tick k is in, for 3000
           ticks (60 s at h = 20 ms): the messaging's CPU per tick. Lower bound of a lockstep run's total wall
           time: null start-up (each process importing the product's modules and opening a session, all in
           parallel) + (messaging CPU + the reference's compute CPU) / cores, perfectly overlapped. No results
           or figures written, no vehicles: a MAVLink run adds five processes and the vehicles' handshake.
           The same with the product's math (lean participants, estimates routed along Example 2's graph
           inside the clock), and the product itself (``swarm up ex2 --mode lockstep --vehicles plant``) in
           the same run, so their ticking compares directly.
relay      a hub that re-publishes every tx sample unchanged on an rx key (the proxy's put: not express), a
           sender putting as fast as it can, a receiver counting: the best 1-s rate at the receiver and the
           hub's CPU per forward, against a plain hop through a router (no hub) in the same run.

Usage:
    /work/venv/bin/python bench/ceilings.py [--only followers|lockstep|relay] [--followers N] [--seconds S]
        [--ticks K] [--json PATH]

Every process is started in its own process group and killed in a ``finally``; ports are picked free.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere: the project's packages come from this checkout

import numpy as np  # noqa: E402

from agents import wire  # noqa: E402
from agents.bus import Bus  # noqa: E402
from agents.estimate import Estimate  # noqa: E402
from bench.swarm.machine import read_cpu_s  # noqa: E402  (the same /proc helper)
from sim.cli.process import free_port  # noqa: E402

PYTHON = sys.executable
TARGETS = {"followers": 100, "lockstep_x_real_time": 10.0, "relay_msgs_per_s": 50_000}
EX2_PARTICIPANTS = 6  # the leader and Example 2's five followers
EX2_STEP_S = 0.02


def example2_estimate(source: int, sequence: int) -> bytes:
    """An estimate as a follower of Example 2 sends it (6-state xi and D, 6x6 S): the wire size the design has."""
    rng = np.random.default_rng(source)
    estimate = Estimate(source, 0.0, rng.normal(size=6), rng.normal(size=(6, 6)), rng.normal(size=6))
    return wire.encode_estimate(estimate, 1, sequence, sequence)


# ------------------------------------------------------------------------------------------------ roles
class Schedule:
    """A realtime loop's ticks: tick k is due at ``start_at + k h`` on the wall clock every process shares.

    Iterating sleeps until each tick is due. Lateness is counted from the first tick the process was on time:
    start-up (imports, a session, the NLP) is not the loop being measured."""

    def __init__(self, start_at: float, step_s: float, seconds: float) -> None:
        self.start_at, self.step_s, self.seconds = start_at, step_s, seconds
        self.on_time = False
        self.ticks = 0
        """Ticks run since the first one on time."""
        self.late = 0
        """Of those, ticks begun more than one h after they were due (a real follower would miss them)."""

    def __iter__(self) -> Iterator[tuple[int, float]]:
        tick = 0
        while True:
            tick += 1
            due = self.start_at + tick * self.step_s
            if due > self.start_at + self.seconds:
                return
            wait = due - time.time()
            if wait > 0:
                self.on_time = True
                time.sleep(wait)
            elif self.on_time and wait < -self.step_s:
                self.late += 1
            self.ticks += int(self.on_time)
            yield tick, due


def role_follower(endpoint: str, ident: int, step_s: float, start_at: float, seconds: float) -> None:
    """A null follower: wake every h, publish one estimate, keep the parent's latest estimate; nothing else."""
    import agents.follower_core  # noqa: F401  (what a follower imports: numpy, CasADi, msgpack)

    latest: dict[str, bytes] = {}
    with Bus(endpoint) as bus:
        if ident > 1:
            bus.subscribe(f"null/tx/{ident // 2}", lambda _key, payload: latest.__setitem__("parent", payload))
        payload = example2_estimate(ident, 1)
        key = f"null/tx/{ident}"
        schedule = Schedule(start_at, step_s, seconds)
        for _tick, _due in schedule:
            bus.put(key, payload)
        print(json.dumps({"id": ident, "ticks": schedule.ticks, "late": schedule.late, "received": "parent" in latest}),
              flush=True)


def role_lean_follower(endpoint: str, ident: int, scenario_path: str, start_at: float, seconds: float) -> None:
    """A follower with the product's math and nothing else: decode the parent's estimate, step the observers
    (eqs. 9-15), solve the MPC (16) at its phased MPC instants on an in-process plant, publish its estimate. No
    proxy, no edge weights (1), no status, no recorder, no checkpoint, no catch-up: the least a follower does."""
    from agents.follower_core import FollowerCore
    from agents.scenario import load_scenario
    from sim.world.plant_link import PlantLink

    scenario = load_scenario(scenario_path)
    core = FollowerCore(scenario, ident)
    link = PlantLink(core.spec)
    link.start(0.0)
    decoder = wire.EstimateDecoder(core.state_dim)
    parent = ident // 2
    held: dict[str, Any] = {}

    def on_parent(_key: str, payload: bytes) -> None:
        with contextlib.suppress(wire.WireError):
            held["parent"] = decoder.decode(payload, parent).estimate

    step_s = core.step_s
    per_mpc = round(scenario.timing.mpc_period_s / step_s)
    phase = ident % per_mpc  # the product phases MPC instants over delta too
    with Bus(endpoint) as bus:
        if ident > 1:
            bus.subscribe(f"null/tx/{parent}", on_parent)
        key, missed, solves = f"null/tx/{ident}", 0, 0
        schedule = Schedule(start_at, step_s, seconds)
        for tick, due in schedule:
            t_s = tick * step_s
            message = held.get("parent")
            core.step_observer([] if message is None else [core.neighbour(message, 1.0, t_s)])
            if tick % per_mpc == phase:
                link.tick(t_s)
                link.command(core.decide(link.state()).input)
                if schedule.on_time:
                    solves += 1
                    missed += int(time.time() > due + scenario.timing.mpc_period_s)  # issued after t_m + delta
            bus.put(key, wire.encode_estimate(core.own_estimate(t_s), 1, tick, tick))  # sequence = tick
        print(json.dumps({"id": ident, "ticks": schedule.ticks, "late": schedule.late, "solves": solves,
                          "missed": missed, "received": "parent" in held}), flush=True)


def role_router(endpoint: str) -> None:
    """A router-mode session that only routes (Zenoh's own code): the floor under the proxy."""
    with Bus(endpoint, router=True):
        print("ready", flush=True)
        sys.stdin.read()  # until the parent closes our stdin


def role_participant(endpoint: str, ident: int) -> None:
    """A null lockstep participant: answer every clock with one estimate, on Zenoh's thread."""
    import agents.follower_core  # noqa: F401

    done = threading.Event()
    with Bus(endpoint) as bus:
        payload = example2_estimate(ident, 1)
        key = f"null/tx/{ident}"

        def on_clock(_key: str, clock: bytes) -> None:
            if clock == b"end":
                done.set()
            else:
                bus.put(key, payload)

        bus.subscribe(f"null/clock/{ident}", on_clock)
        bus.token(f"null/alive/{ident}")
        done.wait()


def role_hub(endpoint: str, participants: int, ticks: int, scenario_path: str = "") -> None:
    """Router and barrier clock: tick k + 1 goes to every participant once all replies of tick k are in.

    With a scenario (the lean run), the clock of participant i carries its in-neighbours' replies of tick k, as
    the proxy's does (no validation, no faults, no weights); without, one fixed estimate."""
    import msgpack

    in_sources: dict[int, list[int]] = {}
    if scenario_path:
        from agents.scenario import load_scenario

        scenario = load_scenario(scenario_path)
        in_sources = {a.id: [e.source for e in scenario.in_edges(a.id)] for a in scenario.agents}
    with Bus(endpoint, router=True) as bus:
        lock = threading.Lock()
        state = {"tick": -1, "replies": 0}
        started = threading.Event()
        finished = threading.Event()
        alive: set[str] = set()
        delivery = example2_estimate(0, 1)  # a clock carries the tick's deliveries: one estimate here
        replies: dict[int, bytes] = {}

        def send_clocks(tick: int) -> None:
            if not scenario_path:
                clock = tick.to_bytes(8, "little") + delivery
                for ident in range(participants):
                    bus.put(f"null/clock/{ident}", clock)
                return
            for ident in range(participants):
                bundle = {j: replies[j] for j in in_sources.get(ident, ()) if j in replies}
                bus.put(f"null/clock/{ident}", msgpack.packb({"tick": tick, "rx": bundle}))

        def on_reply(key: str, payload: bytes) -> None:
            with lock:
                replies[int(key.rsplit("/", 1)[1])] = payload
                state["replies"] += 1
                if state["replies"] < participants:
                    return
                state["replies"] = 0
                state["tick"] += 1
                if state["tick"] >= ticks:
                    finished.set()
                    return
                send_clocks(state["tick"])

        def on_alive(key: str, is_alive: bool) -> None:
            with lock:
                if is_alive:
                    alive.add(key)
                if len(alive) == participants and not started.is_set():
                    started.set()

        bus.subscribe("null/tx/*", on_reply)
        bus.watch_alive("null/alive/*", on_alive)
        print("ready", flush=True)
        started.wait(120)
        print(json.dumps({"event": "all alive", "t": time.time()}), flush=True)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        with lock:
            state["tick"] = 0
            send_clocks(0)
        finished.wait(600)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        print(json.dumps({"event": "done", "wall_s": wall, "hub_cpu_s": cpu, "t": time.time()}), flush=True)
        for ident in range(participants):
            bus.put(f"null/clock/{ident}", b"end")
        time.sleep(0.3)


def role_lean_participant(endpoint: str, ident: int, scenario_path: str) -> None:
    """A lockstep participant with the product's math and nothing else: the leader (eq. 2) or a follower
    (observers, MPC at MPC instants on an in-process plant); at every clock it takes the in-neighbours'
    estimates of the previous tick from the clock, steps, and answers with its own estimate."""
    import msgpack

    from agents.leader_core import VirtualLeader
    from agents.scenario import LEADER_ID, load_scenario

    scenario = load_scenario(scenario_path)
    step_s = scenario.timing.observer_step_s
    per_mpc = round(scenario.timing.mpc_period_s / step_s)
    done = threading.Event()
    if ident == LEADER_ID:
        leader = VirtualLeader(scenario.leader_dynamics_matrix, scenario.leader_initial_state, step_s)
        zeros = np.zeros_like(leader.state)

        def own(tick: int) -> bytes:
            while leader.tick < tick:
                leader.advance()
            estimate = Estimate(LEADER_ID, tick * step_s, leader.state, leader.dynamics_matrix, zeros)
            return wire.encode_estimate(estimate, 1, tick + 1, tick)

        def take(_tick: int, _deliveries: dict[int, bytes]) -> None:
            return None
    else:
        from agents.follower_core import FollowerCore
        from sim.world.plant_link import PlantLink

        core = FollowerCore(scenario, ident)
        link = PlantLink(core.spec)
        link.start(0.0)
        decoder = wire.EstimateDecoder(core.state_dim)
        held: dict[int, Estimate] = {}

        def take(tick: int, deliveries: dict[int, bytes]) -> None:
            for source, payload in deliveries.items():
                with contextlib.suppress(wire.WireError):
                    held[source] = decoder.decode(payload, source).estimate
            t_s = tick * step_s
            if tick > 0:
                core.step_observer([core.neighbour(held[j], 1.0, t_s - step_s) for j in core.in_sources if j in held])
            if tick % per_mpc == 0:
                link.tick(t_s)
                link.command(core.decide(link.state()).input)

        def own(tick: int) -> bytes:
            return wire.encode_estimate(core.own_estimate(tick * step_s), 1, tick + 1, tick)

    with Bus(endpoint) as bus:
        key = f"null/tx/{ident}"

        def on_clock(_key: str, clock: bytes) -> None:
            if clock == b"end":
                done.set()
                return
            message = msgpack.unpackb(clock, strict_map_key=False)
            take(message["tick"], message["rx"])
            bus.put(key, own(message["tick"]))

        bus.subscribe(f"null/clock/{ident}", on_clock)
        bus.token(f"null/alive/{ident}")
        done.wait()


def role_relay(endpoint: str) -> None:
    """Router that re-publishes every tx sample unchanged on rx, as the proxy's put does (not express)."""
    with Bus(endpoint, router=True) as bus:
        forwarded = [0]

        def on_tx(_key: str, payload: bytes) -> None:
            bus.put("null/rx/2/1", payload, express=False)
            forwarded[0] += 1

        bus.subscribe("null/tx/1", on_tx)
        print("ready", flush=True)
        sys.stdin.read()
        print(json.dumps({"forwarded": forwarded[0], "cpu_s": time.process_time()}), flush=True)


def role_sender(endpoint: str, seconds: float) -> None:
    """Put estimates on tx/1 as fast as the bus takes them (blocking congestion control: none dropped here)."""
    with Bus(endpoint) as bus:
        payload = example2_estimate(1, 1)
        time.sleep(0.5)  # the receiver's subscription reaches the router
        sent, end = 0, time.perf_counter() + seconds
        while time.perf_counter() < end:
            for _ in range(100):
                bus.put("null/tx/1", payload, express=False)
            sent += 100
        print(json.dumps({"sent": sent, "rate_per_s": sent / seconds}), flush=True)
        time.sleep(0.5)


def role_receiver(endpoint: str, key: str, seconds: float) -> None:
    """Count samples on key; report the best 1-s rate (4 quarter-second windows)."""
    count = [0]
    with Bus(endpoint) as bus:
        bus.subscribe(key, lambda _key, _payload: count.__setitem__(0, count[0] + 1))
        print("ready", flush=True)
        series: list[tuple[float, int]] = []
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            time.sleep(0.25)
            series.append((time.perf_counter(), count[0]))
        best = max(((b[1] - a[1]) / (b[0] - a[0]) for a, b in zip(series, series[4:], strict=False)), default=0.0)
        print(json.dumps({"received": count[0], "best_1s_per_s": best}), flush=True)


# ------------------------------------------------------------------------------------------------ harness
class Group:
    """Child processes of this script, each in its own session; all killed on exit."""

    def __init__(self) -> None:
        self.children: list[subprocess.Popen[str]] = []

    def start(self, *args: str) -> subprocess.Popen[str]:
        child = subprocess.Popen([PYTHON, __file__, "--role", *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 text=True, cwd=ROOT, start_new_session=True)
        self.children.append(child)
        return child

    def kill_all(self) -> None:
        for child in self.children:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.wait(timeout=5)


def expect_ready(child: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """Wait for the child's ``ready`` line."""
    assert child.stdout is not None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = child.stdout.readline()
        if line.strip() == "ready":
            return
        if not line and child.poll() is not None:
            raise RuntimeError(f"a child exited with {child.returncode} before it was ready")
    raise RuntimeError("a child was not ready in time")


def last_json(child: subprocess.Popen[str], timeout_s: float = 60.0) -> dict[str, Any]:
    """The last JSON line a child prints before it exits (closing its stdin: a router role ends then)."""
    out, _ = child.communicate(timeout=timeout_s)
    lines = [line for line in out.splitlines() if line.startswith("{")]
    if not lines:
        raise RuntimeError(f"a child printed no result (exit {child.returncode})")
    return json.loads(lines[-1])


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process that must still be running (``swarm.read_cpu_s``)."""
    seconds = read_cpu_s(pid)
    if seconds is None:
        raise RuntimeError(f"process {pid} exited while it was being measured")
    return seconds


def free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def cores() -> int:
    return len(os.sched_getaffinity(0))


# ------------------------------------------------------------------------------------------------ measurements
def follower_math_ms_per_s(step_s: float, seconds: float = 15.0, followers: int = 10) -> float:
    """CPU ms per follower per simulated second of the reference simulation on the scale scenario (warm)."""
    from agents.scenario import load_scenario
    from bench.swarm.scenarios import generate_scenario
    from sim.world.reference import ClosedLoop

    with tempfile.TemporaryDirectory() as tmp:
        scenario = load_scenario(generate_scenario(followers, "tree", Path(tmp) / "tree.toml",
                                                   observer_step_s=step_s))
    loop = ClosedLoop(scenario, seed=1)
    loop.start()
    started = time.process_time()
    while loop.t_s < seconds - 1e-9:
        loop.step()
    return (time.process_time() - started) * 1000.0 / (followers * seconds)


def measure_followers(n: int, seconds: float, *, lean: bool, step_s: float = 0.05) -> dict[str, Any]:
    """N null (or lean) followers for ``seconds`` after a start-up allowance; CPU sampled mid-run."""
    from bench.swarm.scenarios import generate_scenario

    group = Group()
    tmp = tempfile.TemporaryDirectory()
    try:
        scenario = generate_scenario(n, "tree", Path(tmp.name) / "tree.toml", observer_step_s=step_s)
        endpoint = free_endpoint()
        router = group.start("router", endpoint)
        expect_ready(router)
        # Every child imported, connected (and, lean, its NLP built) before the first tick.
        start_at = time.time() + 3.0 + (0.4 if lean else 0.12) * n
        followers = [group.start("lean", endpoint, str(i), str(scenario), repr(start_at), repr(seconds)) if lean
                     else group.start("follower", endpoint, str(i), str(step_s), repr(start_at), repr(seconds))
                     for i in range(1, n + 1)]
        time.sleep(max(0.0, start_at - time.time()) + min(3.0, seconds / 4))
        window = max(5.0, seconds / 2)
        pids = [f.pid for f in followers]
        before = {pid: cpu_s(pid) for pid in pids}
        router_before, wall_before = cpu_s(router.pid), time.perf_counter()
        time.sleep(window)
        wall = time.perf_counter() - wall_before
        per = sorted((cpu_s(pid) - before[pid]) * 1000.0 / wall for pid in pids)
        router_ms = (cpu_s(router.pid) - router_before) * 1000.0 / wall
        results = [last_json(f, timeout_s=seconds + 60) for f in followers]
        return {
            "n": n, "kind": "lean" if lean else "null", "step_s": step_s, "window_s": wall,
            "solves": sum(r.get("solves", 0) for r in results), "missed": sum(r.get("missed", 0) for r in results),
            "follower_cpu_ms_per_s": {"median": per[len(per) // 2], "min": per[0], "max": per[-1],
                                      "mean": sum(per) / len(per)},
            "router_cpu_ms_per_s": router_ms,
            "late_ticks": sum(r["late"] for r in results), "ticks": sum(r["ticks"] for r in results),
            "all_received": all(r["received"] for r in results if r["id"] > 1),
        }
    finally:
        group.kill_all()
        tmp.cleanup()


def measure_lockstep(ticks: int, *, lean: bool) -> dict[str, Any]:
    """Example 2's participants through a barrier hub, as null processes (start-up and messaging CPU per tick)
    or lean ones (the product's math on Example 2, its estimates routed along the graph)."""
    group = Group()
    try:
        endpoint = free_endpoint()
        ex2 = str(ROOT / "deploy" / "scenarios" / "ex2.toml")
        hub = group.start("hub", endpoint, str(EX2_PARTICIPANTS), str(ticks), *([ex2] if lean else []))
        expect_ready(hub)
        spawned = time.time()
        participants = [group.start("lean_participant", endpoint, str(i), ex2) if lean
                        else group.start("participant", endpoint, str(i)) for i in range(EX2_PARTICIPANTS)]
        assert hub.stdout is not None
        alive_at = json.loads(hub.stdout.readline())["t"]
        before = sum(cpu_s(p.pid) for p in participants)
        done = json.loads(hub.stdout.readline())
        after = sum(cpu_s(p.pid) for p in participants)
        messaging_cpu_s = after - before + done["hub_cpu_s"]
        for p in participants:
            p.wait(timeout=30)
        return {
            "kind": "lean" if lean else "null", "participants": EX2_PARTICIPANTS, "ticks": ticks,
            "startup_s": alive_at - spawned,
            "ticking_wall_s": done["wall_s"], "messaging_cpu_ms_per_tick": messaging_cpu_s * 1000.0 / ticks,
            "messaging_cpu_s": messaging_cpu_s,
        }
    finally:
        group.kill_all()


def example2_compute_cpu_s() -> float:
    """CPU seconds of the reference simulation of Example 2 over 60 s (the math of a lockstep run, one process)."""
    from agents.scenario import load_scenario
    from sim.world.reference import ClosedLoop

    loop = ClosedLoop(load_scenario(ROOT / "deploy" / "scenarios" / "ex2.toml"), seed=1)
    loop.start()
    started = time.process_time()
    while loop.t_s < 60.0 - 1e-9:
        loop.step()
    return time.process_time() - started


def measure_product_lockstep(ticks: int) -> dict[str, Any]:
    """The product in the same run: ``swarm up ex2 --mode lockstep --vehicles plant`` (bench/swarm.py's phases)."""
    from bench.swarm.machine import PROCS
    from bench.swarm.runs import phases, run_swarm_up

    duration_s = ticks * EX2_STEP_S
    with tempfile.TemporaryDirectory() as tmp:
        try:
            run = run_swarm_up("ex2", Path(tmp) / "up", ["--mode", "lockstep", "--duration", repr(duration_s),
                                                         "--vehicles", "plant"], timeout_s=600)
        finally:
            PROCS.stop_all()
        if run.code != 0 or run.error:
            raise RuntimeError(f"swarm up exited {run.code} {run.error}")
        return phases(run, duration_s)


def measure_relay(seconds: float, through_hub: bool) -> dict[str, Any]:
    """A blasting sender and a counting receiver, through a re-publishing hub or through a plain router."""
    group = Group()
    try:
        endpoint = free_endpoint()
        middle = group.start("relay" if through_hub else "router", endpoint)
        expect_ready(middle)
        receiver = group.start("receiver", endpoint, "null/rx/2/1" if through_hub else "null/tx/1",
                               repr(seconds + 3.0))
        expect_ready(receiver)
        cpu_before = cpu_s(middle.pid)
        sender = group.start("sender", endpoint, repr(seconds))
        sent = last_json(sender, timeout_s=seconds + 60)
        got = last_json(receiver, timeout_s=seconds + 60)
        hub_cpu = cpu_s(middle.pid) - cpu_before
        forwarded = last_json(middle, timeout_s=30).get("forwarded") if through_hub else None
        return {
            "through": "re-publishing hub" if through_hub else "plain router", "seconds": seconds,
            "send_rate_per_s": sent["rate_per_s"], "received": got["received"],
            "receiver_best_1s_per_s": got["best_1s_per_s"], "middle_cpu_s": hub_cpu, "forwarded": forwarded,
            "hub_cpu_us_per_forward": hub_cpu * 1e6 / forwarded if forwarded else None,
        }
    finally:
        group.kill_all()


# ------------------------------------------------------------------------------------------------ main
def _cpu_line(m: dict[str, Any]) -> str:
    c = m["follower_cpu_ms_per_s"]
    line = (f"{m['n']} {m['kind']} followers: CPU per process median {c['median']:.1f} ms/s (min {c['min']:.1f}, "
            f"max {c['max']:.1f}), router {m['router_cpu_ms_per_s']:.0f} ms/s, late ticks {m['late_ticks']} of "
            f"{m['ticks']}")
    if m["kind"] == "lean":
        line += f", MPC decisions missed {m['missed']} of {m['solves']} ({100.0 * m['missed'] / m['solves']:.1f} %)"
    return line


def run(only: str | None, followers: int, seconds: float, ticks: int) -> dict[str, Any]:
    """Every measurement asked for; prints each as it is taken and returns the figures."""
    n_cores = cores()
    out: dict[str, Any] = {"cores": n_cores, "targets": TARGETS}
    verdicts: list[tuple[str, str, str]] = []
    if only in (None, "followers"):
        null = measure_followers(followers, seconds, lean=False)
        print("followers: " + _cpu_line(null), flush=True)
        math_ms = follower_math_ms_per_s(null["step_s"])
        ceiling = (n_cores * 1000.0 - null["router_cpu_ms_per_s"]) / (null["follower_cpu_ms_per_s"]["median"] + math_ms)
        print(f"followers: a follower's math in one process, back to back (reference, warm caches) {math_ms:.1f} ms "
              f"per simulated s -> at most {ceiling:.0f} followers at 100 % of {n_cores} cores", flush=True)
        lean = [measure_followers(n, seconds, lean=True) for n in sorted({max(1, followers // 2), followers})]
        for m in lean:
            print("followers: " + _cpu_line(m), flush=True)
        out["followers"] = {"null": null, "math_ms_per_s": math_ms, "ceiling_followers_from_null": ceiling,
                            "lean": lean}
        worst = lean[-1]
        verdicts.append((f"lean followers at N = {worst['n']}: MPC decisions missed",
                         f"{100.0 * worst['missed'] / max(1, worst['solves']):.1f} %",
                         f"0 % at N >= {TARGETS['followers']}"))
    if only in (None, "lockstep"):
        null = measure_lockstep(ticks, lean=False)
        compute = example2_compute_cpu_s() * ticks / 3000
        simulated_s = ticks * EX2_STEP_S
        bound = null["startup_s"] + (null["messaging_cpu_s"] + compute) / n_cores
        print(f"lockstep: {EX2_PARTICIPANTS} null participants, {ticks} ticks: start-up {null['startup_s']:.2f} s, "
              f"barrier ticking {null['ticking_wall_s']:.2f} s, messaging CPU {null['messaging_cpu_ms_per_tick']:.2f} "
              f"ms per tick; Example 2's math in one process {compute:.2f} CPU-s -> a run takes >= {bound:.2f} s "
              f"({simulated_s / bound:.1f}x real time) with perfect overlap, no vehicles, no results", flush=True)
        lean = measure_lockstep(ticks, lean=True)
        print(f"lockstep: {EX2_PARTICIPANTS} lean participants (Example 2's math), {ticks} ticks: start-up "
              f"{lean['startup_s']:.2f} s, ticking {lean['ticking_wall_s']:.2f} s "
              f"({simulated_s / lean['ticking_wall_s']:.1f}x real time on ticking alone), CPU "
              f"{lean['messaging_cpu_ms_per_tick']:.2f} ms per tick", flush=True)
        product = measure_product_lockstep(ticks)
        print(f"lockstep: the product, swarm up ex2 --mode lockstep --vehicles plant: total "
              f"{product['total_wall_s']:.2f} s ({product.get('total_ratio', float('nan')):.1f}x), ticking "
              f"{product.get('ticking_s', float('nan')):.2f} s ({product.get('ticking_ratio', float('nan')):.1f}x): "
              f"ticking {product.get('ticking_s', float('nan')) / lean['ticking_wall_s']:.2f}x the lean run's",
              flush=True)
        out["lockstep"] = {"null": null, "reference_compute_cpu_s": compute, "null_lower_bound_total_s": bound,
                           "null_ceiling_x_real_time": simulated_s / bound, "lean": lean,
                           "lean_x_real_time_start_up_and_ticking":
                               simulated_s / (lean["startup_s"] + lean["ticking_wall_s"]),
                           "product": product}
        verdicts.append(("lean lockstep Example 2 (plants), x real time: start-up + ticking",
                         f"{out['lockstep']['lean_x_real_time_start_up_and_ticking']:.1f}x",
                         f">= {TARGETS['lockstep_x_real_time']:.0f}x total"))
    if only in (None, "relay"):
        plain = measure_relay(seconds / 3, through_hub=False)
        hub = measure_relay(seconds / 3, through_hub=True)
        out["relay"] = {"plain": plain, "hub": hub, "ceiling_msgs_per_s": hub["receiver_best_1s_per_s"]}
        print(f"relay: plain hop best 1 s {plain['receiver_best_1s_per_s']:.0f}/s (sender "
              f"{plain['send_rate_per_s']:.0f}/s); through a re-publishing Python hub "
              f"{hub['receiver_best_1s_per_s']:.0f}/s (sender "
              f"{hub['send_rate_per_s']:.0f}/s, hub {hub['hub_cpu_us_per_forward'] or float('nan'):.1f} us of CPU "
              f"per forward)", flush=True)
        verdicts.append(("null Python hub, forwards/s (best 1 s at the receiver)",
                         f"{hub['receiver_best_1s_per_s']:.0f}", f">= {TARGETS['relay_msgs_per_s']}"))
    print("")
    width = max((len(v[0]) for v in verdicts), default=10)
    print(f"{'ceiling on this machine':<{width}}  {'measured':<10} target")
    for figure, measured, target in verdicts:
        print(f"{figure:<{width}}  {measured:<10} {target}")
    out["verdicts"] = [dict(zip(("figure", "measured", "target"), v, strict=True)) for v in verdicts]
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=("followers", "lockstep", "relay"))
    parser.add_argument("--followers", type=int, default=100,
                        help="followers to run (default 100; lean ones also at half that)")
    parser.add_argument("--seconds", type=float, default=24.0, help="length of the follower and relay runs")
    parser.add_argument("--ticks", type=int, default=3000, help="lockstep ticks (3000 = Example 2's 60 s)")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--role", nargs="+", help=argparse.SUPPRESS)  # a child process of this script
    return parser


ROLES = {
    "follower": lambda a: role_follower(a[0], int(a[1]), float(a[2]), float(a[3]), float(a[4])),
    "lean": lambda a: role_lean_follower(a[0], int(a[1]), a[2], float(a[3]), float(a[4])),
    "router": lambda a: role_router(a[0]),
    "participant": lambda a: role_participant(a[0], int(a[1])),
    "hub": lambda a: role_hub(a[0], int(a[1]), int(a[2]), *a[3:]),
    "lean_participant": lambda a: role_lean_participant(a[0], int(a[1]), a[2]),
    "relay": lambda a: role_relay(a[0]),
    "sender": lambda a: role_sender(a[0], float(a[1])),
    "receiver": lambda a: role_receiver(a[0], a[1], float(a[2])),
}


def main(argv: Sequence[str] | None = None) -> int:
    cfg = build_parser().parse_args(argv)
    if cfg.role:
        ROLES[cfg.role[0]](cfg.role[1:])
        return 0
    figures = run(cfg.only, cfg.followers, cfg.seconds, cfg.ticks)
    if cfg.json:
        cfg.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
