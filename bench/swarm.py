"""Benchmark of the distributed runtime against its targets; prints its figures (and writes them as JSON).

Three measurements, each honest about what it includes. The machine has 2 cores and is shared with other
developers: every figure is a median over repeats (``--repeats``, default 3) and is printed with the machine's
load while it was taken (CPU busy %, and the share not ours: busy minus the CPU time of our own processes).

lockstep  ``swarm up ex2 --mode lockstep`` over 60 simulated seconds, with the default simulated MAVLink vehicles
          (``--vehicles sim``, run with ``--no-gcs`` so no UDP goes to 14550 on a shared machine; ``--gcs`` keeps
          it) and with ``--vehicles plant``, against the in-process ``swarm reproduce ex2`` in the same run
          (interleaved, so both see the same load; both write their figures). Wall time is split three ways:
            total     process start to exit of ``swarm up`` (start-up, the MAVLink handshake, the recorder writing
                      log.csv, summary.json and the figures, stopping every process: what a user waits for);
            run       the proxy log's "proxy up" line to the last follower's "stopping: end of run" line
                      (<out>/logs/*.log; includes the followers' start-up and vehicle handshake);
            ticking   first tick-0 status to the last tick's status on status/<i>, timestamped on arrival by a
                      client session of this script on the swarm's router: the lockstep clock alone.
          The ratio to real time is simulated seconds / wall seconds (target >= 10x on total). CPU % per process
          group while ticking is sampled from /proc, and an extra unmeasured run is profiled with py-spy --gil.
scale     the largest number of follower processes that run in real time with no missed MPC deadline, on
          scenarios from ``generate_scenario`` (a binary tree, or ``--topology ring``, of N followers; Example 2's
          UAV model flown as in-process plants by default, ``--model ex1`` for Example 1's scalar models; the
          leader pinned to follower 1, so it reaches everyone: Assumption 3). The per-follower load is set by the
          generated timing (default h = 0.05 s, delta = 0.2 s, T = 0.8 s; ``--observer-step``, ``--mpc-period``):
          the figure holds for that configuration only, and is printed with it. Each N runs ``swarm up GEN.toml
          --mode realtime --vehicles plant --duration D --quiet``, D = the steady window (15 s) + 2 s (+
          ``--startup-per-follower`` s per follower, default 0: the launcher fixes the epoch once every process
          is ready, so the run does not include the start-up). What counts as a missed deadline, and how it is
          read, is in ``_judge``; an idle-loop probe
          (``stall_probe``) gives the machine's own wake-up floor. RSS, PSS and USS (Private_Clean +
          Private_Dirty of /proc/<pid>/smaps_rollup) and CPU of every follower are sampled every 3 s while it
          runs (pids from the launcher's status queryable, which is what ``swarm status --json`` prints).
proxy     the proxy alone (``python -m sim.cli.proxy ... --mode realtime --listen ... --duration 3600``) on a
          generated 2-follower chain (leader -> 1 -> 2: tx/1 has one out-edge), driven by two client sessions of
          this process (agents.bus.Bus) with valid estimates (agents.wire.encode_estimate, increasing sequence):
            latency     one message every 0.5 ms, alternating between the proxy path (tx/1 -> rx/2/1) and a plain
                        Zenoh hop through the same router on another key; added latency = the difference of the
                        two distributions' quantiles (both distributions are reported);
            offered     paced sending at increasing rates: the highest rate delivered in full (>= 99 % within
                        1 s) is the sustained forwarding rate;
            blast       as fast as possible for a few seconds: the best 1-s rate at the receiver and by the
                        proxy's own counters (its proxy/faults queryable), with and without a receiver;
            profile     py-spy (all threads, then --gil) of the proxy draining a blast.

Usage:
    /work/venv/bin/python bench/swarm.py [--quick] [--only lockstep|scale|proxy] [--max-followers N]
        [--repeats R] [--topology tree|ring] [--model uav|ex1] [--observer-step H] [--mpc-period D]
        [--out DIR] [--keep-runs] [--no-profile]

Every process this script starts runs in its own process group and is stopped (SIGTERM, then SIGKILL of the
group) in a ``finally``; ports are picked free; a measurement that fails is reported and the others go on.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import math
import os
import re
import resource
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere: the project's packages come from this checkout

from agents import wire  # noqa: E402
from agents.bus import Bus, KeySpace  # noqa: E402
from agents.estimate import Estimate  # noqa: E402
from agents.scenario import load_scenario  # noqa: E402
from sim.results.json_values import json_safe  # noqa: E402

PYTHON = sys.executable
SWARM = str(Path(PYTHON).parent / "swarm") if (Path(PYTHON).parent / "swarm").exists() else None
DEFAULT_OUT = ROOT / "bench" / "results"
TARGETS = {"lockstep_ratio": 10.0, "followers": 100, "uss_mb": 50.0, "proxy_p99_added_ms": 1.0, "proxy_msgs_s": 50e3}


# ------------------------------------------------------------------------------------------------ scenarios
def _floats(values: Iterable[float]) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


EX1_LEADER = ("dynamics_matrix = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -1.16, -2.0]]",
              "initial_state = [1.0, 0.0, 0.0]")
EX1_DEFAULTS = ('input_lower = [-3.0]', 'input_upper = [3.0]', "c_xi = 2.0", "lambda = [1.0, 2.0]", "c = 2.0",
                "Q = 10.0", "R = 0.1", "c_S0 = 1.0", "c_Delta0 = 1.0")
EX2_LEADER = ("dynamics_matrix = [[0.0, 0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0, 0.0], "
              "[0.0, 0.0, 0.0, 0.0, 0.0, 1.0], [-0.0676, 0.0, 0.0, -0.104, 0.0, 0.0], "
              "[0.0, -0.0676, 0.0, 0.0, -0.104, 0.0], [0.0, 0.0, -0.0025, 0.0, 0.0, -0.02]]",
              "initial_state = [10.0, 0.0, 0.0, 0.0, 3.0, 1.2]")
EX2_DEFAULTS = ('model = "uav"', "model_params = { mass_kg = 2.618, gravity_mps2 = 9.81 }",
                "input_lower = [-4.0, -0.5, -0.5, -0.1]", "input_upper = [4.0, 0.5, 0.5, 0.1]", "c_xi = 1.2",
                "lambda = [1.0]", "c = 2.0", "Q = [2.0, 2.0, 5.0]", "R = [0.1, 10.0, 10.0, 10.0]", "c_S0 = 1.0",
                "c_Delta0 = 1.0")


def generate_scenario(n: int, topology: str, path: str | Path, *, model: str = "uav", observer_step_s: float = 0.05,
                      mpc_period_s: float = 0.2, horizon_s: float = 0.8, duration_s: float = 15.0,
                      seed: int = 1) -> Path:
    """Write a valid scenario TOML of ``n`` followers and return its path (it is loaded once to check it).

    ``model`` ``uav``: Example 2's UAV translational model, gains, bounds and leader, flown as in-process plants
    (``vehicles.kind = "plant"``); followers on a grid of 1.5 m (five abreast), each starting 0.5 m off its
    place. ``ex1``: Example 1's scalar models in turn (``ex1_follower1..3``), gains, bounds and leader. The UAV is
    the default because it hovers with u = 0: a follower that starts late (the launcher gives all processes one
    fixed start-up allowance) finds its plant where it was, while Example 1's chains of integrators drift open
    loop from t = 0 and, with zero initial estimates, can leave the region the bounded input holds (seen: a
    formation error of 1e5 in a loaded 10-follower run), which changes the load being measured.

    The leader is pinned to follower 1 (b_1 = 1); ``topology`` is ``tree`` (a binary tree: j = i // 2 -> i, depth
    log2 n, so estimates converge quickly everywhere) or ``ring`` (1 -> 2 -> ... -> n -> 1). Every follower has
    one in-neighbour (follower 1 of a ring two) and the leader reaches every follower (Assumption 3). No link
    faults: the figure is about the runtime's cost, not the channel.
    """
    if n < 1:
        raise ValueError("a scenario needs at least one follower")
    if topology not in ("tree", "ring"):
        raise ValueError(f"topology is tree or ring, got {topology!r}")
    if model not in ("uav", "ex1"):
        raise ValueError(f"model is uav or ex1, got {model!r}")
    leader, defaults = (EX2_LEADER, EX2_DEFAULTS) if model == "uav" else (EX1_LEADER, EX1_DEFAULTS)
    lines = [
        f'name = "bench-{topology}{n}-{model}"',
        f'description = "bench/swarm.py: {n} {model} followers in a {topology}, leader pinned to follower 1"',
        f"seed = {seed}", "",
        "[timing]", f"observer_step_s = {observer_step_s!r}", f"mpc_period_s = {mpc_period_s!r}",
        f"horizon_s = {horizon_s!r}", f"duration_s = {duration_s!r}", "",
        "[leader]", *leader, "", "[agent_defaults]", *defaults, "",
    ]
    for i in range(1, n + 1):
        wobble = 0.5 * (i % 3 - 1)
        if model == "uav":
            place = [1.5 * ((i - 1) % 5 - 2), -1.5 * ((i - 1) // 5), 0.0]
            initial = [10.0 + place[0] + wobble, place[1] - wobble, 0.0, 0.0, 0.0, 0.0]
            lines += ["[[agents]]", f"id = {i}", f"initial_state = {_floats(initial)}",
                      f"displacement = {_floats([*place, 0.0, 0.0, 0.0])}", ""]
        else:
            offset = 0.2 * ((i - 1) % 5 - 2)
            lines += ["[[agents]]", f"id = {i}", f'model = "ex1_follower{(i - 1) % 3 + 1}"',
                      f"initial_state = {_floats([1.0 + offset + 0.1 * wobble, 0.0, 0.0])}",
                      f"displacement = {_floats([offset, 0.0, 0.0])}", ""]
    if topology == "tree":
        edges = [(i // 2, i) for i in range(2, n + 1)]
    else:
        edges = [(i, i + 1) for i in range(1, n)] + ([(n, 1)] if n > 2 else [])
    lines += ["[graph]", "edges = ["]
    lines += [f"  {{ from = {j}, to = {i}, weight = 1.0 }}," for j, i in edges]
    lines += ["]", "pinning = [{ to = 1, weight = 1.0 }]", "", "[vehicles]", 'kind = "plant"', ""]
    target = Path(path)
    target.write_text("\n".join(lines))
    load_scenario(target)  # raises ScenarioError naming the key if the generator is wrong
    return target


# ------------------------------------------------------------------------------------------ processes, machine
class Processes:
    """Every process this script starts, each in its own process group, so ``stop_all`` can end whole trees."""

    def __init__(self) -> None:
        self.live: list[subprocess.Popen[bytes]] = []

    def start(self, argv: Sequence[str], log_path: Path) -> subprocess.Popen[bytes]:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with log_path.open("ab") as handle:
            process = subprocess.Popen(list(argv), cwd=ROOT, stdout=handle, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, start_new_session=True)
        self.live.append(process)
        return process

    def stop(self, process: subprocess.Popen[bytes], timeout_s: float = 8.0) -> None:
        """SIGTERM to the process group, then SIGKILL to whatever of the group is left."""
        pgid = process.pid  # start_new_session: the child leads its own group
        if process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pgid, signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=timeout_s)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pgid, signal.SIGKILL)  # grandchildren that outlived their parent
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(timeout=5.0)
        if process in self.live:
            self.live.remove(process)

    def stop_all(self) -> None:
        for process in list(self.live):
            self.stop(process, timeout_s=3.0)


PROCS = Processes()


def free_port() -> int:
    """A loopback TCP port nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, timeout_s: float, alive: Callable[[], bool]) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive():
            raise RuntimeError("the process exited before its router came up")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"nothing listened on port {port} within {timeout_s} s")


def _cpu_busy() -> tuple[float, float]:
    """(busy, total) jiffies of all CPUs since boot (/proc/stat)."""
    fields = [float(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle + iowait
    return sum(fields) - idle, sum(fields)


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)  # waited-for descendants (the launcher waits its own)
    return usage.ru_utime + usage.ru_stime


class LoadWindow:
    """The machine's load over one measurement: load average, CPU busy share, and how much of it was ours."""

    def __init__(self) -> None:
        self.started = time.monotonic()
        self.busy0, self.total0 = _cpu_busy()
        self.ours0 = _children_cpu_s() + time.process_time()
        self.load0 = os.getloadavg()[0]

    def finish(self) -> dict[str, Any]:
        wall = time.monotonic() - self.started
        busy, total = _cpu_busy()
        ours = _children_cpu_s() + time.process_time() - self.ours0
        cores = os.cpu_count() or 1
        busy_share = (busy - self.busy0) / max(1.0, total - self.total0)
        return {
            "loadavg_1m_start": round(self.load0, 2), "loadavg_1m_end": round(os.getloadavg()[0], 2),
            "cpu_busy_pct": round(100 * busy_share, 1),
            "ours_cpu_pct": round(100 * ours / max(1e-9, wall * cores), 1),
            "others_cpu_pct_est": round(max(0.0, 100 * busy_share - 100 * ours / max(1e-9, wall * cores)), 1),
        }


def machine() -> dict[str, Any]:
    psi = ""
    with contextlib.suppress(OSError):
        psi = Path("/proc/pressure/cpu").read_text().split("\n", 1)[0]
    mem_kb = 0
    with contextlib.suppress(OSError, ValueError, IndexError):
        mem_kb = int(Path("/proc/meminfo").read_text().split("\n", 1)[0].split()[1])
    return {"cpus": os.cpu_count(), "mem_gb": round(mem_kb / 2**20, 1), "loadavg": os.getloadavg(),
            "cpu_pressure": psi, "python": sys.version.split()[0]}


def read_memory(pid: int) -> dict[str, float] | None:
    """RSS, PSS and USS (Private_Clean + Private_Dirty) of a process in MB, from /proc/<pid>/smaps_rollup."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    kb: dict[str, int] = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].endswith(":") and parts[1].isdigit():
            kb[parts[0][:-1]] = int(parts[1])
    threads = 0
    with contextlib.suppress(OSError, ValueError):
        status = Path(f"/proc/{pid}/status").read_text()
        threads = int(re.search(r"^Threads:\s+(\d+)", status, re.M).group(1))  # type: ignore[union-attr]
    return {"rss_mb": kb.get("Rss", 0) / 1024, "pss_mb": kb.get("Pss", 0) / 1024,
            "uss_mb": (kb.get("Private_Clean", 0) + kb.get("Private_Dirty", 0)) / 1024, "threads": threads}


def read_cpu_s(pid: int) -> float | None:
    """utime + stime of a process (s), from /proc/<pid>/stat."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def read_epoch(pid: int) -> float | None:
    """The run's epoch (monotonic s) a launched process was given (its --epoch argument; not `launcher`)."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    for k, token in enumerate(argv[:-1]):
        if token == b"--epoch":
            with contextlib.suppress(ValueError):
                return float(argv[k + 1])
    return None


def pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def median(values: Iterable[float]) -> float:
    finite = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return float(statistics.median(finite)) if finite else math.nan


# ----------------------------------------------------------------------------------------------- bus monitor
class Monitor:
    """A client session on a swarm's router that timestamps samples on arrival (callbacks only append)."""

    def __init__(self, endpoint: str, keys: KeySpace, *, tx: bool = False, connect_timeout_s: float = 30.0) -> None:
        self.keys = keys
        self.bus = Bus(endpoint, connect_timeout_s=connect_timeout_s)
        self.status: list[tuple[float, str, bytes]] = []
        self.tx: list[tuple[float, str, bytes]] = []
        self.bus.subscribe(f"{keys.root}/status/*", lambda k, p: self.status.append((time.monotonic(), k, p)))
        if tx:
            self.bus.subscribe(f"{keys.root}/tx/*", lambda k, p: self.tx.append((time.monotonic(), k, p)))

    def launcher_status(self, timeout_s: float = 2.0) -> dict[str, Any] | None:
        """The launcher's status (what `swarm status --json` prints), or None."""
        try:
            replies = self.bus.query(self.keys.launcher, timeout_s=timeout_s)
        except Exception:
            return None
        for _, body in replies:
            with contextlib.suppress(ValueError):
                return json.loads(body)
        return None

    def statuses(self) -> list[tuple[float, dict[str, Any]]]:
        """(arrival, decoded) of every follower status."""
        out = []
        for arrival, _key, payload in list(self.status):
            try:
                kind, obj = wire.peek_kind(payload)
            except Exception:
                continue
            if kind == "status" and isinstance(obj.get("agent"), int):
                out.append((arrival, obj))
        return out

    def proxy_statuses(self) -> list[tuple[float, dict[str, Any]]]:
        out = []
        for arrival, _key, payload in list(self.status):
            with contextlib.suppress(Exception):
                kind, obj = wire.peek_kind(payload)
                if kind == "proxy":
                    out.append((arrival, obj))
        return out

    def close(self) -> None:
        self.bus.close()


def _open_monitor(endpoint: str, keys: KeySpace, process: subprocess.Popen[bytes], port: int,
                  tx: bool = False) -> Monitor:
    wait_for_port(port, 60.0, lambda: process.poll() is None)
    return Monitor(endpoint, keys, tx=tx)


# ------------------------------------------------------------------------------------------------- swarm up
LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


def _log_times(path: Path, needle: str) -> list[float]:
    """Wall-clock times (time.time() scale) of the log lines of ``path`` that contain ``needle``."""
    out = []
    with contextlib.suppress(OSError):
        for line in path.read_text(errors="replace").splitlines():
            match = LOG_TIME.match(line)
            if match and needle in line:
                out.append(dt.datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp())
    return out


def swarm_argv(*args: str) -> list[str]:
    return [SWARM, *args] if SWARM else [PYTHON, "-m", "sim.cli", *args]


@dataclass
class UpRun:
    """One `swarm up` run and what was seen of it."""

    argv: list[str]
    out: Path
    code: int = -1
    wall_s: float = math.nan
    started_wall: float = 0.0
    started_mono: float = 0.0
    monitor: Monitor | None = None
    samples: list[dict[str, Any]] = field(default_factory=list)
    error: str = ""


def run_swarm_up(scenario: str, out: Path, extra: Sequence[str], timeout_s: float, *, tx: bool = False,
                 sample_every_s: float = 0.0) -> UpRun:
    """Run `swarm up` to its end with a monitor session on its router; optionally sample its followers' pids."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_id = f"bench{os.getpid()}p{port}"
    keys = KeySpace("swarm", run_id)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    argv = swarm_argv("up", scenario, *extra, "--quiet", "--listen", endpoint, "--run", run_id, "--out", str(out))
    run = UpRun(argv, out)
    run.started_wall, run.started_mono = time.time(), time.monotonic()
    process = PROCS.start(argv, out / "launcher.out")
    try:
        try:
            run.monitor = _open_monitor(endpoint, keys, process, port, tx=tx)
        except Exception as exc:
            run.error = f"monitor: {exc}"
        deadline = run.started_mono + timeout_s
        next_sample = time.monotonic() + 1.0
        while process.poll() is None:
            if time.monotonic() > deadline:
                run.error = f"swarm up did not finish within {timeout_s:.0f} s"
                break
            if sample_every_s and run.monitor is not None and time.monotonic() >= next_sample:
                run.samples.append(_sample(run.monitor, process.pid))
                next_sample = time.monotonic() + sample_every_s
            time.sleep(0.05)
        if process.poll() is not None:
            run.wall_s = time.monotonic() - run.started_mono
    finally:
        PROCS.stop(process)
        run.code = process.returncode if process.returncode is not None else -1
        if run.monitor is not None:
            run.monitor.close()
    return run


def _sample(monitor: Monitor, launcher_pid: int) -> dict[str, Any]:
    """Pids from the launcher's status, and memory and CPU time of each running follower (and the others).

    ``bench`` is this script (its monitor session's callbacks and this sampling): our own interference.
    """
    status = monitor.launcher_status()
    at = time.monotonic()
    sample: dict[str, Any] = {"t": at, "procs": {}}
    if status is None:
        return sample
    if isinstance(status.get("epoch"), (int, float)):
        sample["epoch"] = float(status["epoch"])  # realtime: fixed by the launcher once every process is ready
    pids = {name: info.get("pid") for name, info in status.get("processes", {}).items()}
    pids.update({"launcher": launcher_pid, "bench": os.getpid()})
    for name, pid in pids.items():
        if not pid:
            continue
        memory = read_memory(pid)
        cpu = read_cpu_s(pid)
        if "epoch" not in sample and name.startswith("follower"):
            epoch = read_epoch(pid)  # now: the process is gone when the run is judged
            if epoch is not None:
                sample["epoch"] = epoch
        if memory is not None and cpu is not None:
            sample["procs"][name] = {"pid": pid, "cpu_s": cpu, **memory}
    return sample


def _phases(run: UpRun, duration_s: float) -> dict[str, Any]:
    """Wall-time splits of a lockstep run: total, log-based run phase, bus-timed ticking phase."""
    logs = run.out / "logs"
    proxy_up = _log_times(logs / "proxy.log", "proxy up")
    ends = [t for path in logs.glob("follower*.log") for t in _log_times(path, "stopping: end of run")]
    engaged = [t for path in logs.glob("follower*.log") for t in _log_times(path, "engaged:")]
    result: dict[str, Any] = {"total_wall_s": run.wall_s, "sim_s": duration_s}
    if proxy_up and ends:
        result["run_phase_s"] = max(ends) - proxy_up[0]
        result["startup_to_proxy_up_s"] = proxy_up[0] - run.started_wall
    if engaged and proxy_up:
        result["vehicle_handshake_done_s"] = max(engaged) - proxy_up[0]
    if run.monitor is not None:
        statuses = run.monitor.statuses()
        ticks = [s["tick"] for _, s in statuses]
        if ticks:
            first = min(a for a, s in statuses if s["tick"] == min(ticks))
            last_tick = max(ticks)
            last = max(a for a, s in statuses if s["tick"] == last_tick)
            span = (last_tick - min(ticks)) * _step_of(statuses)
            result["ticking_s"] = last - first
            result["ticking_sim_s"] = span
            result["ticking_ratio"] = span / (last - first) if last > first else math.nan
            result["before_first_tick_s"] = first - run.started_mono
            if not math.isnan(run.wall_s):
                result["after_last_tick_s"] = run.started_mono + run.wall_s - last
    for key, ratio in (("total_wall_s", "total_ratio"), ("run_phase_s", "run_phase_ratio")):
        if key in result and result[key] > 0:
            result[ratio] = duration_s / result[key]
    return result


def _step_of(statuses: list[tuple[float, dict[str, Any]]]) -> float:
    for _, s in statuses:
        if s.get("tick", 0) > 0:
            return float(s["t"]) / int(s["tick"])
    return 0.02


# ------------------------------------------------------------------------------------------------- lockstep
def bench_lockstep(cfg: argparse.Namespace, work: Path, report: Report) -> dict[str, Any]:
    duration = 10.0 if cfg.quick else 60.0
    repeats = 1 if cfg.quick else cfg.repeats
    variants = ["plant"] if cfg.quick else ["sim", "plant"]
    result: dict[str, Any] = {"duration_s": duration, "repeats": repeats, "reference": [], "runs": {}}
    gcs = [] if cfg.gcs else ["--no-gcs"]
    for k in range(repeats):
        # The baseline in the same run, interleaved with the distributed runs so both see the same load.
        out = work / f"reference{k}"
        argv = swarm_argv("reproduce", "ex2", "--duration", str(duration), "--out", str(out))
        load = LoadWindow()
        started = time.monotonic()
        try:
            completed = subprocess.run(argv, cwd=ROOT, capture_output=True, timeout=600)
            wall = time.monotonic() - started
            summary = json.loads((out / "summary.json").read_text())
            entry = {"total_wall_s": wall, "compute_wall_s": summary.get("wall_s"), "code": completed.returncode,
                     "total_ratio": duration / wall, "compute_ratio": duration / summary["wall_s"], **load.finish()}
        except Exception as exc:
            entry = {"error": f"{type(exc).__name__}: {exc}"}
            report.failure(f"lockstep reference {k}", exc)
        result["reference"].append(entry)
        report.line(f"  reference (swarm reproduce ex2, {duration:.0f} s, with figures) #{k + 1}: "
                    + _fmt_entry(entry, ("total_wall_s", "compute_wall_s", "total_ratio", "compute_ratio")))
        result["commands_reference"] = argv
        for vehicles in variants:
            out = work / f"lockstep-{vehicles}{k}"
            load = LoadWindow()
            extra = ["--mode", "lockstep", "--duration", str(duration), "--vehicles", vehicles, *gcs]
            try:
                run = run_swarm_up("ex2", out, extra, timeout_s=900, sample_every_s=1.0)
                if run.code != 0 or run.error:
                    raise RuntimeError(f"swarm up exited {run.code} {run.error}; see {out}/launcher.out")
                entry = {**_phases(run, duration), **load.finish(), "argv": run.argv}
                entry["final_formation_error"] = _final_errors(out)
                entry["cpu_pct_while_ticking"] = _cpu_shares(run)
            except Exception as exc:
                entry = {"error": f"{type(exc).__name__}: {exc}"}
                report.failure(f"lockstep {vehicles} {k}", exc)
            result["runs"].setdefault(vehicles, []).append(entry)
            report.line(f"  swarm up ex2 --mode lockstep --vehicles {vehicles} #{k + 1}: " + _fmt_entry(
                entry, ("total_wall_s", "run_phase_s", "ticking_s", "total_ratio", "run_phase_ratio", "ticking_ratio",
                        "cpu_busy_pct", "others_cpu_pct_est"))
                + (f"; CPU % while ticking {entry['cpu_pct_while_ticking']}" if "cpu_pct_while_ticking" in entry
                   else ""))
    summary: dict[str, Any] = {"reference": _medians(result["reference"])}
    for vehicles, entries in result["runs"].items():
        summary[vehicles] = _medians(entries)
    result["median"] = summary
    if cfg.profile:
        try:
            result["profile"] = _profile_lockstep(work, cfg.out, 10.0 if cfg.quick else 60.0, report)
        except Exception as exc:
            report.failure("lockstep profile", exc)
    return result


def _group(name: str) -> str:
    return name.rstrip("0123456789") + ("s" if name[-1:].isdigit() else "")


def _cpu_shares(run: UpRun) -> dict[str, float]:
    """CPU % (of one core) per process group between the first and last samples inside the ticking phase."""
    statuses = run.monitor.statuses() if run.monitor is not None else []
    if not statuses or len(run.samples) < 2:
        return {}
    first, last = min(a for a, _ in statuses), max(a for a, _ in statuses)
    inside = [s for s in run.samples if first <= s["t"] <= last and s["procs"]]
    if len(inside) < 2:
        return {}
    a, b = inside[0], inside[-1]
    shares: dict[str, float] = {}
    for name, proc in b["procs"].items():
        if name in a["procs"] and a["procs"][name]["pid"] == proc["pid"]:
            group = _group(name)
            shares[group] = shares.get(group, 0.0) + 100.0 * (proc["cpu_s"] - a["procs"][name]["cpu_s"]) / (
                b["t"] - a["t"])
    return {k: round(v, 1) for k, v in sorted(shares.items())}


def _profile_lockstep(work: Path, out_dir: Path, duration: float, report: Report) -> dict[str, Any]:
    """An extra (unmeasured) lockstep plant run with py-spy --gil on the proxy and follower 1 while it ticks."""
    py_spy = Path(PYTHON).parent / "py-spy"
    if not py_spy.exists():
        return {"error": "py-spy not installed"}
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = KeySpace("swarm", f"benchprof{os.getpid()}p{port}")
    out = work / "lockstep-profile"
    argv = swarm_argv("up", "ex2", "--mode", "lockstep", "--vehicles", "plant", "--duration", str(duration),
                      "--quiet", "--listen", endpoint, "--run", keys.run, "--out", str(out))
    process = PROCS.start(argv, work / "lockstep-profile.out")
    monitor = None
    result: dict[str, Any] = {"argv": argv}
    spies: list[tuple[str, subprocess.Popen[bytes], Path]] = []
    try:
        monitor = _open_monitor(endpoint, keys, process, port)
        deadline = time.monotonic() + 120
        while not monitor.statuses() and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.1)  # the first status: ticking has begun
        status = monitor.launcher_status() or {}
        pids = {name: info["pid"] for name, info in status.get("processes", {}).items() if info.get("pid")}
        seconds = max(3, int(duration / 6))  # well inside the ticking phase (~5x real time)
        for name in ("proxy", "follower1", "leader"):
            if name in pids:
                raw = out_dir / f"lockstep-pyspy-{name}.txt"
                spy_argv = [str(py_spy), "record", "-p", str(pids[name]), "-f", "raw", "-o", str(raw), "--duration",
                            str(seconds), "--rate", "200", "--gil", "--idle"]
                spies.append((name, PROCS.start(spy_argv, out_dir / f"py-spy-{name}.log"), raw))
        for name, spy, raw in spies:
            with contextlib.suppress(subprocess.TimeoutExpired):
                spy.wait(timeout=seconds + 30)
            result[name] = summarize_profile(raw) if raw.exists() else {"error": "no profile"}
            result[name]["raw"] = str(raw)
            if "self_pct" in result[name]:
                # --gil samples only while a thread of the process holds the GIL: the sample count is its busy time.
                result[name]["gil_held_pct"] = round(100.0 * result[name]["samples"] / (seconds * 200), 1)
                report.line(f"  py-spy --gil of the lockstep {name} while ticking ({result[name]['samples']} "
                            f"samples over {seconds} s at 200 Hz: GIL held ~{result[name]['gil_held_pct']}% of "
                            f"the time): inclusive")
                for fn, share in _informative(result[name]["inclusive_pct"])[:10]:
                    report.line(f"      {share:5.1f}%  {fn}")
        process.wait(timeout=duration * 2 + 120)
    finally:
        for _, spy, _ in spies:
            PROCS.stop(spy)
        PROCS.stop(process)
        if monitor is not None:
            monitor.close()
    return result


def _final_errors(out: Path) -> float | None:
    with contextlib.suppress(Exception):
        summary = json.loads((out / "summary.json").read_text())
        return max(a["formation_error_final"] for a in summary["agents"])
    return None


def _medians(entries: list[dict[str, Any]]) -> dict[str, float]:
    keys = {k for e in entries for k, v in e.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    return {k: median(e.get(k, math.nan) for e in entries) for k in sorted(keys)}


def _fmt_entry(entry: dict[str, Any], keys: Sequence[str]) -> str:
    if "error" in entry:
        return f"FAILED ({entry['error']})"
    parts = []
    for k in keys:
        v = entry.get(k)
        if isinstance(v, (int, float)):
            parts.append(f"{k}={v:.2f}")
    return ", ".join(parts)


# ---------------------------------------------------------------------------------------------------- scale
def _judge(run: UpRun, n: int, duration_s: float, step_s: float, period_s: float) -> dict[str, Any]:
    """Per-follower real-time figures of one run, and the verdict.

    Per MPC decision, from the follower's statuses (one per decision, published right after it) and its tx/<i>:
      own       the follower's own count (agents/follower.py: the decision was issued later than its MPC
                instant + delta, or the instant was skipped by a late loop); status k already includes decision
                k's miss and the instants skipped before it, so it is read as the increase from status k - 1;
      late      the status arrived at this script's session later than its MPC instant + delta: an upper bound
                on the decision's finish (it adds the hop to the router and this process's wake-up);
      off_grid  the status time is not its MPC instant (status "instant"): the loop was behind when the instant
                came and decided at a later tick (the follower's own check measures from the instant);
      skipped   gaps in its tx/<i> stamps larger than h with consecutive sequence numbers: the loop skipped
                ticks to catch up. Since commit 7d1313c the follower counts these itself (status "late_ticks",
                printed in parentheses): the two counts agree.
    A decision *missed* its deadline (finished later than its instant + delta) when the follower counted it, or
    when it was off the grid and late (the follower's reference was wrong there); a late on-grid decision that the
    follower did not count finished in time by its own clock and only reached this script late: not a miss.
    Verdicts: ``deadline`` (no missed decision) and ``strict`` (also no off-grid decision and no skipped tick:
    the loop never fell behind its tick schedule), each over the whole run and over the steady window that
    starts 1 s after the last follower's first MPC instant (the followers' first instants are their MPC phases,
    up to delta - h; nothing before is a property of a running swarm). This machine stalls every process for
    tens of ms twice a second (see ``stall_probe``),
    longer than h = 50 ms at times: a tick is then skipped whatever N is, so ``strict`` is printed beside the
    probe's floor of skipped ticks for an idle loop.
    Budget overruns (a solve slower than mpc.time_budget_s, replaced by the Lemma-1 fallback, source "timeout")
    are reported apart: the deadline was met, the MPC's answer was not used.
    """
    assert run.monitor is not None
    statuses = run.monitor.statuses()
    epoch = next((sample["epoch"] for sample in run.samples if "epoch" in sample), None)
    if epoch is None:
        raise RuntimeError("could not read the run's epoch from a follower's command line")
    by_agent: dict[int, list[tuple[float, dict[str, Any]]]] = {}
    for arrival, s in statuses:
        by_agent.setdefault(int(s["agent"]), []).append((arrival, s))
    first_t = {a: min(float(s["t"]) for _, s in rows) for a, rows in by_agent.items()}
    steady_from = (max(first_t.values()) + 1.0) if len(first_t) == n else math.inf
    per: dict[int, dict[str, Any]] = {}
    lateness_all: list[float] = []
    for agent in range(1, n + 1):
        rows = sorted(by_agent.get(agent, []), key=lambda r: float(r[1]["t"]))
        if not rows:
            per[agent] = {"ran": False}
            continue
        keys = ("missed", "late", "late_off_grid", "off_grid", "timeouts", "decisions")
        whole_counts = dict.fromkeys(keys, 0)
        steady_counts = dict.fromkeys(keys, 0)
        own_at_steady = own_late_at_steady = 0
        lateness = []
        for k, (arrival, s) in enumerate(rows):
            t = float(s["t"])
            # The status names the MPC instant it decided for (followers' instants are phased over delta in
            # realtime, agents/runtime.py: mpc_phase_ticks); older followers' instants are on the delta grid.
            instant = float(s["instant"]) if "instant" in s else math.floor(t / period_s + 1e-6) * period_s
            delay = arrival - (epoch + instant)
            lateness.append(delay)
            is_late, is_off = delay > period_s, abs(t - instant) > 1e-6
            # Status k carries decision k's own miss (and the instants skipped before it).
            before = int(rows[k - 1][1].get("missed_deadlines", 0)) if k > 0 else 0
            own_k = int(s.get("missed_deadlines", 0)) > before
            flags = {"missed": own_k or (is_off and is_late), "late": is_late, "late_off_grid": is_off and is_late,
                     "off_grid": is_off, "timeouts": s.get("source") == "timeout", "decisions": True}
            for key, flag in flags.items():
                whole_counts[key] += bool(flag)
                steady_counts[key] += bool(flag) and t >= steady_from
            if t < steady_from:
                own_at_steady = int(s.get("missed_deadlines", 0))
                own_late_at_steady = int(s.get("late_ticks", 0))
        last = rows[-1][1]
        lateness_all += lateness
        per[agent] = {
            "ran": True, "first_t": first_t[agent], "last_t": float(last["t"]), "statuses": len(rows),
            "own_missed": int(last.get("missed_deadlines", 0)),
            "own_missed_steady": int(last.get("missed_deadlines", 0)) - own_at_steady,
            # The follower's own count of skipped ticks (status "late_ticks", agents/follower.py since 7d1313c).
            "own_late_ticks": int(last.get("late_ticks", 0)),
            "own_late_ticks_steady": int(last.get("late_ticks", 0)) - own_late_at_steady,
            **whole_counts, **{f"{key}_steady": v for key, v in steady_counts.items()}, "pid": last.get("pid"),
            "lateness_ms_p50": 1e3 * pct(lateness, 50), "lateness_ms_max": 1e3 * max(lateness),
            "solve_ms_last": float(last.get("solve_ms", math.nan)),
        }
    skipped = _skipped_ticks(run.monitor, step_s, steady_from, epoch)
    for agent, (total, steady, lag) in skipped.items():
        if agent in per and per[agent]["ran"]:
            per[agent].update({"skipped_ticks": total, "skipped_ticks_steady": steady, "tick_lateness": lag})
    ran = [p for p in per.values() if p["ran"]]
    complete = [p for p in ran if p["last_t"] >= duration_s - period_s - 1e-6]

    def total(key: str) -> int:
        return int(sum(p.get(key, 0) for p in ran))

    counted = ("missed", "own_missed", "late", "late_off_grid", "off_grid", "skipped_ticks", "own_late_ticks",
               "timeouts", "decisions")
    whole = {k: total(k) for k in counted}
    steady = {k: total(f"{k}_steady") for k in counted}
    # Shares of MPC decisions that missed and of observer ticks skipped, in the steady window.
    steady["missed_share"] = steady["missed"] / max(1, steady["decisions"])
    steady["skipped_share"] = steady["skipped_ticks"] / max(1, steady["decisions"] * round(period_s / step_s))
    finished = run.code == 0 and not run.error and len(ran) == n and len(complete) == n
    tick_lag = [v for p in ran for v in p.get("tick_lateness", [])]
    # Every follower decided first at its first MPC instant: its phase, within the first delta (before the MPC
    # phases this was t = 0 for all; requiring t = 0 failed every phased run).
    started_on_time = bool(ran) and max(p["first_t"] for p in ran) < period_s - 1e-9
    verdict = {
        "n": n, "finished": finished, "followers_ran": len(ran), "followers_to_the_end": len(complete),
        "exit_code": run.code, "error": run.error,
        "last_first_mpc_instant_s": max(first_t.values()) if first_t else math.nan, "steady_from_s": steady_from,
        "whole_run": whole, "steady": steady,
        # deadline: no MPC decision finished later than its instant + delta (own count and seen on the bus);
        # strict: that, and the loop never fell behind its tick schedule (no off-grid decision, no skipped tick).
        "pass_deadline_whole_run": finished and started_on_time and whole["missed"] == 0
        and whole["own_missed"] == 0,
        "pass_deadline_steady": finished and math.isfinite(steady_from) and steady_from < duration_s - 5.0
        and steady["missed"] == 0,
        "pass_strict_whole_run": finished and started_on_time and all(
            whole[k] == 0 for k in ("missed", "own_missed", "off_grid", "skipped_ticks", "own_late_ticks")),
        "pass_strict_steady": finished and math.isfinite(steady_from) and steady_from < duration_s - 5.0 and all(
            steady[k] == 0 for k in ("missed", "off_grid", "skipped_ticks", "own_late_ticks")),
        "status_lateness_ms": {"p50": 1e3 * pct(lateness_all, 50), "p99": 1e3 * pct(lateness_all, 99),
                               "max": 1e3 * max(lateness_all) if lateness_all else math.nan},
        "tick_lateness_ms_steady": {"p50": 1e3 * pct(tick_lag, 50), "p99": 1e3 * pct(tick_lag, 99),
                                    "max": 1e3 * max(tick_lag) if tick_lag else math.nan},
    }
    for p in ran:
        p.pop("tick_lateness", None)
    verdict["per_follower"] = per
    return verdict


def _skipped_ticks(monitor: Monitor, step_s: float, steady_from: float,
                   epoch: float) -> dict[int, tuple[int, int, list[float]]]:
    """Per follower: (skipped ticks, of which in the steady window, tx lateness samples in the steady window).

    Estimates carry (incarnation, sequence, stamp): consecutive sequence numbers whose stamps differ by more than
    h mean the publisher skipped ticks; a sequence gap means the monitor lost a sample (not counted). Lateness
    is arrival at the monitor - (epoch + stamp): how long after its tick's time an estimate was on the wire.
    """
    last: dict[int, tuple[int, int, float]] = {}
    out: dict[int, tuple[int, int, list[float]]] = {}
    for arrival, key, payload in list(monitor.tx):
        tail = key.rsplit("/", 1)[1]
        if not tail.isdigit() or tail == "0":
            continue
        try:
            kind, obj = wire.peek_kind(payload)
            inc, seq, stamp = int(obj["inc"]), int(obj["seq"]), float(obj["t"])
        except Exception:
            continue
        if kind != "est":
            continue
        source = int(tail)
        total, steady, lateness = out.get(source, (0, 0, []))
        prev = last.get(source)
        if prev is not None and prev[0] == inc and seq == prev[1] + 1:
            gap = round((stamp - prev[2]) / step_s) - 1
            if gap > 0:
                total += gap
                steady += gap if stamp >= steady_from else 0
        last[source] = (inc, seq, stamp)
        if stamp >= steady_from:
            lateness.append(arrival - (epoch + stamp))
        out[source] = (total, steady, lateness)
    return out


def _memory_summary(samples: list[dict[str, Any]], n: int) -> dict[str, Any]:
    """Per process: the largest RSS/PSS/USS seen while it ran; then the median and max over followers."""
    worst: dict[str, dict[str, float]] = {}
    cpu: dict[str, list[tuple[float, float]]] = {}
    for sample in samples:
        for name, proc in sample["procs"].items():
            w = worst.setdefault(name, {"rss_mb": 0.0, "pss_mb": 0.0, "uss_mb": 0.0, "threads": 0})
            for key in w:
                w[key] = max(w[key], proc[key])
            cpu.setdefault(name, []).append((sample["t"], proc["cpu_s"]))
    followers = [v for k, v in worst.items() if k.startswith("follower")]

    def cpu_pct(name: str) -> float:
        points = cpu.get(name, [])
        if len(points) < 2:
            return math.nan
        (t0, c0), (t1, c1) = points[len(points) // 3], points[-1]  # skip the start-up third
        return 100.0 * (c1 - c0) / (t1 - t0) if t1 > t0 else math.nan

    follower_cpu = [cpu_pct(k) for k in cpu if k.startswith("follower")]
    out: dict[str, Any] = {"followers_sampled": len(followers), "samples": len(samples)}
    for key in ("rss_mb", "pss_mb", "uss_mb", "threads"):
        values = [f[key] for f in followers]
        out[f"follower_{key}_median"] = median(values)
        out[f"follower_{key}_max"] = max(values) if values else math.nan
    out["follower_cpu_pct_median"] = median(follower_cpu)
    out["follower_cpu_pct_sum"] = float(np.nansum(follower_cpu)) if follower_cpu else math.nan
    for name in ("proxy", "leader", "recorder", "launcher", "bench"):
        if name in worst:
            out[name] = {**{k: round(v, 1) for k, v in worst[name].items()}, "cpu_pct": round(cpu_pct(name), 1)}
    return out


def bench_scale(cfg: argparse.Namespace, work: Path, report: Report) -> dict[str, Any]:
    h, delta, horizon = cfg.observer_step, cfg.mpc_period, 0.8
    steady_s = 8.0 if cfg.quick else cfg.scale_duration
    ladder = [10] if cfg.quick else [n for n in (5, 10, 25, 50, 75, 100, 125, 150, 175, 200, 250, 300)
                                     if n <= cfg.max_followers]
    if not cfg.quick and cfg.max_followers not in ladder and cfg.max_followers > 10:
        ladder.append(cfg.max_followers)
    config = {
        "topology": cfg.topology,
        "models": ("uav: Example 2's UAV model, gains and bounds" if cfg.model == "uav"
                   else "ex1_follower1..3 in turn (Example 1's gains and bounds)"),
        "vehicles": "plant (in-process truth model in each follower)", "observer_step_s": h, "mpc_period_s": delta,
        "horizon_s": horizon, "mpc_time_budget_s": 0.05, "steady_window_s": steady_s,
        "startup_allowance_s_per_follower": cfg.startup_per_follower,
        "note": (f"per-follower load set by the generated timing: h = {h} s (observer, tx at 1/h Hz), "
                 f"delta = {delta} s (MPC), T = {horizon} s; the figure holds for this configuration"),
    }
    result: dict[str, Any] = {"config": config, "runs": []}
    report.line(f"  configuration: {config['note']}; {cfg.topology} topology, {config['models']}, plant vehicles")
    probe = stall_probe(h, min(steady_s, 12.0))
    result["stall_probe"] = probe
    report.line(f"  machine floor (an idle loop at h = {h} s for {probe.get('seconds', 0):.0f} s, no swarm): "
                + _probe_line(probe))
    verdicts = ("pass_deadline_steady", "pass_deadline_whole_run", "pass_strict_steady", "pass_strict_whole_run")
    passed: dict[str, list[int]] = {v: [] for v in verdicts}
    failed: list[int] = []

    def attempt(n: int, retry: bool = True) -> bool:
        # The launcher's start-up allowance is fixed (2.5 s), so the run is lengthened by an allowance per
        # follower: the steady window (after the last follower's first MPC instant) still lasts ~steady_s.
        # A whole number of MPC periods, so the last MPC instant is the end of the run.
        duration = round(math.ceil((steady_s + 2.0 + cfg.startup_per_follower * n) / delta - 1e-9) * delta, 6)
        scenario = generate_scenario(n, cfg.topology, work / f"bench-{cfg.topology}{n}.toml", model=cfg.model,
                                     observer_step_s=h, mpc_period_s=delta, horizon_s=horizon, duration_s=duration)
        entries = []
        for k in range(2 if retry else 1):
            out = work / f"scale{n}-{k}"
            load = LoadWindow()
            extra = ["--mode", "realtime", "--vehicles", "plant", "--duration", str(duration)]
            entry: dict[str, Any] = {"n": n, "attempt": k + 1, "duration_s": duration}
            try:
                run = run_swarm_up(str(scenario), out, extra, timeout_s=duration + 120 + 0.5 * n, tx=True,
                                   sample_every_s=3.0)
                entry["argv"] = run.argv
                entry["wall_s"] = run.wall_s
                entry.update(_judge(run, n, duration, h, delta))
                entry["memory"] = _memory_summary(run.samples, n)
                entry["proxy_stats"] = (run.monitor.proxy_statuses()[-1][1].get("stats", {})
                                        if run.monitor and run.monitor.proxy_statuses() else {})
            except Exception as exc:
                entry["error"] = f"{type(exc).__name__}: {exc}"
                report.failure(f"scale n={n} attempt {k + 1}", exc)
            entry["load"] = load.finish()
            result["runs"].append(entry)
            entries.append(entry)
            report.line("  " + _scale_line(entry))
            if entry.get("pass_deadline_steady"):
                break  # a second attempt is only for a failure that other users' load may have caused
        for v in verdicts:
            if any(e.get(v) for e in entries):
                passed[v].append(n)
        ok = any(e.get("pass_deadline_steady") for e in entries)
        if not ok:
            failed.append(n)
        # Worth a larger N? Only while the swarm still keeps up: every follower ran to the end and fewer than
        # 2 % of decisions missed (a shared machine makes "no miss at all" noisy; the trend is worth having).
        best = min((e["steady"]["missed_share"] for e in entries if "steady" in e), default=1.0)
        kept_up = any(e.get("finished") for e in entries) and best < 0.02
        soft[n] = best
        return ok or kept_up

    soft: dict[int, float] = {}
    for n in ladder:
        if not attempt(n, retry=not cfg.quick):
            break
    # Refine between the last pass and the first failure (two halvings at most: each run costs ~30-60 s).
    for _ in range(0 if cfg.quick else 2):
        low = max(passed["pass_deadline_steady"], default=0)
        high = min((f for f in failed if f > low), default=None)
        if high is None or high - low <= 10:
            break
        attempt(int(round((low + high) / 2 / 5) * 5))
    tried = sorted(soft)
    for v in verdicts:
        # Monotone: N counts only if every smaller N tried passed too (a lucky attempt above a failure does not).
        result[f"largest_{v.removeprefix('pass_')}"] = max(
            (n for n in passed[v] if all(m in passed[v] for m in tried if m < n)), default=0)
        result[f"largest_any_{v.removeprefix('pass_')}"] = max(passed[v], default=0)
    result["smallest_failing_deadline_steady"] = min(
        (f for f in failed if f > result["largest_deadline_steady"]), default=None)
    result["missed_share_by_n"] = soft
    result["largest_under_1pct_missed"] = max((n for n, share in soft.items() if share < 0.01), default=0)
    result["rule"] = ("N passes when one of at most two attempts has no missed deadline in the steady window "
                      "(a second attempt only after a failure, since other users load this machine), and the "
                      "figure is the largest N below which every N tried passed")
    return result


STALL_PROBE = """
import json, sys, time
h, seconds = float(sys.argv[1]), float(sys.argv[2])
start = time.monotonic()
cpu_start = time.process_time()
k, skipped, lags, stalls = 0, 0, [], []
while True:
    k += 1
    due = start + k * h
    if k * h > seconds:
        break
    wait = due - time.monotonic()
    if wait > 0:
        time.sleep(wait)
    now = time.monotonic()
    lag = now - due
    lags.append(lag)
    if lag > 0.008:
        stalls.append(now - lag)
    if lag > h:  # as the follower's loop does: skip to now
        skipped += int(lag // h)
        k += int(lag // h)
cpu_per_wake_us = 1e6 * (time.process_time() - cpu_start) / max(1, len(lags))
lags.sort()
bins = [0] * 10
for t in stalls:
    bins[int(((t % 0.5) / 0.05)) % 10] += 1
print(json.dumps({"seconds": seconds, "ticks": len(lags), "skipped_ticks": skipped,
                  "lag_ms_p50": 1e3 * lags[len(lags) // 2], "lag_ms_p99": 1e3 * lags[int(0.99 * len(lags))],
                  "lag_ms_max": 1e3 * lags[-1], "stalls_over_8ms": len(stalls),
                  "stall_phase_mod_0.5s_bins_50ms": bins, "cpu_us_per_wake_up": cpu_per_wake_us}))
"""


def stall_probe(step_s: float, seconds: float) -> dict[str, Any]:
    """How late an idle process wakes on this machine: a loop at ``step_s`` doing nothing, for ``seconds``.

    It also reports the loop's CPU time per wake-up: on this VM 0.2-0.4 ms (against microseconds on bare
    metal), the floor under every process that wakes at 1/h Hz, and so under the scale figure.

    It skips ticks as the follower does when it wakes more than a step late; the stalls' phase modulo 0.5 s
    shows whether they are periodic (on this VM they are: twice a second, machine-wide).
    """
    try:
        done = subprocess.run([PYTHON, "-c", STALL_PROBE, str(step_s), str(seconds)], capture_output=True, text=True,
                              timeout=seconds + 30)
        return json.loads(done.stdout)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def _probe_line(p: dict[str, Any]) -> str:
    if "error" in p:
        return f"FAILED ({p['error']})"
    return (f"wake-up lag p50/p99/max {p['lag_ms_p50']:.1f}/{p['lag_ms_p99']:.1f}/{p['lag_ms_max']:.1f} ms, "
            f"{p['skipped_ticks']} skipped ticks of {p['ticks']}, {p['stalls_over_8ms']} stalls > 8 ms, by phase "
            f"mod 0.5 s {p['stall_phase_mod_0.5s_bins_50ms']}; CPU per wake-up of this idle loop "
            f"{p.get('cpu_us_per_wake_up', math.nan):.0f} us")


def _scale_line(e: dict[str, Any]) -> str:
    if "error" in e and "whole_run" not in e:
        return f"N={e['n']}: FAILED ({e['error']})"
    m = e.get("memory", {})
    w, s = e["whole_run"], e["steady"]
    return (f"N={e['n']:>3} #{e.get('attempt', 1)} ({e['duration_s']:.0f} s): ran {e['followers_ran']}/{e['n']}, "
            f"to the end {e['followers_to_the_end']}; last start t={e['last_first_mpc_instant_s']:.1f} s; "
            f"whole run missed/own/late(off-grid)/off-grid/skipped(own)={w['missed']}/{w['own_missed']}/{w['late']}"
            f"({w['late_off_grid']})/{w['off_grid']}/{w['skipped_ticks']}({w['own_late_ticks']}), steady="
            f"{s['missed']}/{s['own_missed']}/{s['late']}({s['late_off_grid']})/{s['off_grid']}/"
            f"{s['skipped_ticks']}({s['own_late_ticks']}) "
            f"({100 * s['missed_share']:.2f}% of {s['decisions']} decisions missed, "
            f"{100 * s['skipped_share']:.2f}% of ticks skipped); "
            f"timeouts {w['timeouts']}; status lateness p50/p99/max "
            f"{e['status_lateness_ms']['p50']:.1f}/{e['status_lateness_ms']['p99']:.1f}/"
            f"{e['status_lateness_ms']['max']:.1f} ms; RSS med {m.get('follower_rss_mb_median', math.nan):.1f} MB, "
            f"USS med/max {m.get('follower_uss_mb_median', math.nan):.1f}/{m.get('follower_uss_mb_max', math.nan):.1f}"
            f" MB; follower CPU med {m.get('follower_cpu_pct_median', math.nan):.1f}%, proxy CPU "
            f"{m.get('proxy', {}).get('cpu_pct', math.nan)}%; busy {e['load']['cpu_busy_pct']}% (others ~"
            f"{e['load']['others_cpu_pct_est']}%) -> deadline {_pf(e, 'pass_deadline_steady')} (steady) "
            f"{_pf(e, 'pass_deadline_whole_run')} (whole run), strict {_pf(e, 'pass_strict_steady')} (steady) "
            f"{_pf(e, 'pass_strict_whole_run')} (whole run)")


def _pf(e: dict[str, Any], key: str) -> str:
    return "PASS" if e.get(key) else "FAIL"


# ---------------------------------------------------------------------------------------------------- proxy
def _estimate_bytes(dim: int, incarnation: int, first_seq: int, count: int) -> list[bytes]:
    """Valid tx/1 estimates (``dim`` states, as the generated scenario) with increasing sequence numbers."""
    rng = np.random.default_rng(7)
    xi, s_hat, delta = rng.normal(size=dim), rng.normal(size=(dim, dim)), np.zeros(dim)
    return [wire.encode_estimate(Estimate(1, 0.001 * k, xi, s_hat, delta), incarnation, first_seq + k, -1)
            for k in range(count)]


def _seq_of_delivery(payload: bytes) -> int:
    inner = wire.peek_kind(payload)[1]["est"]
    return int(wire.peek_kind(inner)[1]["seq"])


def _seq_of_estimate(payload: bytes) -> int:
    return int(wire.peek_kind(payload)[1]["seq"])


def _distribution(values_ms: Sequence[float]) -> dict[str, float]:
    return {"n": len(values_ms), "p50": pct(values_ms, 50), "p90": pct(values_ms, 90), "p99": pct(values_ms, 99),
            "p99.9": pct(values_ms, 99.9), "max": max(values_ms) if values_ms else math.nan,
            "mean": float(np.mean(values_ms)) if values_ms else math.nan}


class ProxyUnderTest:
    """`python -m sim.cli.proxy` alone on a generated 2-follower chain, with a sender and a receiver session."""

    def __init__(self, work: Path, tag: str, model: str) -> None:
        self.scenario = generate_scenario(2, "tree", work / f"proxy-chain2-{model}.toml", model=model,
                                          duration_s=3600.0)
        self.dim = load_scenario(self.scenario).leader_initial_state.shape[0]
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.keys = KeySpace("swarm", f"benchproxy{os.getpid()}{tag}")
        self.argv = [PYTHON, "-m", "sim.cli.proxy", "--scenario", str(self.scenario), "--run", self.keys.run,
                     "--mode", "realtime", "--listen", self.endpoint, "--duration", "3600", "--log-level", "WARNING"]
        self.process = PROCS.start(self.argv, work / f"proxy-{tag}.log")
        wait_for_port(self.port, 30.0, lambda: self.process.poll() is None)
        self.sender = Bus(self.endpoint)
        self.receiver = Bus(self.endpoint)
        self.incarnation = 1_000_000 + os.getpid()
        self.next_seq = 1

    def estimates(self, count: int) -> list[bytes]:
        batch = _estimate_bytes(self.dim, self.incarnation, self.next_seq, count)
        self.next_seq += count
        return batch

    def admin_stats(self) -> dict[str, Any]:
        """The proxy's counters now (its proxy/faults queryable, op list)."""
        replies = self.receiver.query(self.keys.faults, json.dumps({"op": "list"}).encode(), timeout_s=3.0)
        return json.loads(replies[0][1])["stats"] if replies else {}

    def close(self) -> None:
        for bus in (self.sender, self.receiver):
            with contextlib.suppress(Exception):
                bus.close()
        PROCS.stop(self.process)


CALM_MS = 2.0  # a plain loopback Zenoh hop above this was hit by a machine stall (measured here: p99 ~2 ms)


def _latency(proxy: ProxyUnderTest, samples: int, period_s: float) -> dict[str, Any]:
    """Interleaved paced sends: plain hop (bench key) and proxy path (tx/1 -> rx/2/1), one of each per period."""
    plain_key = f"{proxy.keys.root}/bench/plain"
    tx_key, rx_key = proxy.keys.tx(1), proxy.keys.rx(2, 1)
    arrivals: dict[str, list[tuple[int, bytes]]] = {"plain": [], "proxy": []}
    proxy.receiver.subscribe(plain_key, lambda _k, p: arrivals["plain"].append((time.perf_counter_ns(), p)))
    proxy.receiver.subscribe(rx_key, lambda _k, p: arrivals["proxy"].append((time.perf_counter_ns(), p)))
    # Warm up both paths (declarations, first-sample loss, caches), then forget what arrived.
    for payload in proxy.estimates(200):
        proxy.sender.put(plain_key, payload)
        proxy.sender.put(tx_key, payload)
        time.sleep(0.002)
    time.sleep(0.5)
    for v in arrivals.values():
        v.clear()
    batch = proxy.estimates(samples)
    sent: dict[str, dict[int, int]] = {"plain": {}, "proxy": {}}
    next_at = time.perf_counter()
    for k, payload in enumerate(batch):
        seq = proxy.next_seq - samples + k
        for kind, key in (("plain", plain_key), ("proxy", tx_key)):
            next_at += period_s / 2
            wait = next_at - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            sent[kind][seq] = time.perf_counter_ns()
            proxy.sender.put(key, payload)
    time.sleep(1.0)
    out: dict[str, Any] = {"samples_per_path": samples, "pace_ms": period_s * 1e3}
    by_seq: dict[str, dict[int, float]] = {}
    for kind in ("plain", "proxy"):
        latencies = by_seq.setdefault(kind, {})
        for arrival, payload in list(arrivals[kind]):
            seq = _seq_of_estimate(payload) if kind == "plain" else _seq_of_delivery(payload)
            if seq in sent[kind]:
                latencies[seq] = (arrival - sent[kind][seq]) / 1e6
        out[kind] = _distribution(list(latencies.values()))
        out[kind]["lost"] = samples - len(latencies)
    quantiles = ("p50", "p90", "p99", "p99.9", "mean")
    out["added_ms"] = {q: out["proxy"][q] - out["plain"][q] for q in quantiles}
    # This VM stalls every process for 10-100 ms twice a second (stall_probe): those stalls set both paths' p99.
    # Secondary figure: the same quantiles over the pairs (plain k, proxy k, sent 0.5 ms apart) whose plain hop
    # took under CALM_MS, i.e. with no machine stall at that moment; the proxy's own slow samples stay in.
    calm = [seq for seq, v in by_seq["plain"].items() if v < CALM_MS and seq in by_seq["proxy"]]
    calm_plain = _distribution([by_seq["plain"][q] for q in calm])
    calm_proxy = _distribution([by_seq["proxy"][q] for q in calm])
    out["calm_pairs"] = {"threshold_ms": CALM_MS, "pairs": len(calm), "plain": calm_plain, "proxy": calm_proxy,
                         "added_ms": {q: calm_proxy[q] - calm_plain[q] for q in quantiles}}
    _fresh_receiver(proxy)
    return out


def _counters(proxy: ProxyUnderTest, stop: threading.Event, series: list[tuple[float, int, int]]) -> None:
    """Poll the proxy's own counters (received, forwarded) every 0.25 s until stopped."""
    while not stop.is_set():
        with contextlib.suppress(Exception):
            stats = proxy.admin_stats()
            series.append((time.monotonic(), int(stats.get("received", 0)), int(stats.get("forwarded", 0))))
        stop.wait(0.25)


def _best_window_rate(series: Sequence[tuple[float, int, int]], window_s: float = 1.0) -> float:
    """The largest forwarding rate over any window of at least window_s in a counter series."""
    best = math.nan
    for i, (t0, _, f0) in enumerate(series):
        for t1, _, f1 in series[i + 1:]:
            if t1 - t0 >= window_s:
                rate = (f1 - f0) / (t1 - t0)
                best = rate if math.isnan(best) else max(best, rate)
                break
    return best


def _fresh_receiver(proxy: ProxyUnderTest) -> None:
    """Drop the receiver's subscriptions (a counting callback must not slow the next phase)."""
    proxy.receiver.close()
    proxy.receiver = Bus(proxy.endpoint)


def _blast(proxy: ProxyUnderTest, seconds: float, count: int, receive: bool) -> dict[str, Any]:
    """Send pre-encoded valid estimates on tx/1 as fast as possible; count deliveries and the proxy's counters.

    The sender shares the 2 cores with the proxy, so while it blasts the proxy is starved and queues (its inbox is
    unbounded); the rate that counts is the proxy's best 1-s forwarding rate (its own counters, polled), and at
    the receiver the best 1-s delivery count, both mostly reached while the backlog drains.
    """
    rx_key = proxy.keys.rx(2, 1)
    arrivals: list[int] = []
    if receive:
        proxy.receiver.subscribe(rx_key, lambda _k, _p: arrivals.append(time.perf_counter_ns()))
        time.sleep(0.3)
    batch = proxy.estimates(count)
    before = proxy.admin_stats()
    cpu_before = read_cpu_s(proxy.process.pid)
    series: list[tuple[float, int, int]] = []
    stop = threading.Event()
    poller = threading.Thread(target=_counters, args=(proxy, stop, series), daemon=True)
    poller.start()
    started = time.perf_counter()
    sent = 0
    key = proxy.keys.tx(1)
    for payload in batch:
        proxy.sender.put(key, payload)
        sent += 1
        if sent % 1000 == 0 and time.perf_counter() - started > seconds:
            break
    send_s = time.perf_counter() - started
    # Drain: wait until the proxy's forwarded counter stops moving for 1 s.
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        time.sleep(0.25)
        recent = [f for t, _, f in series if t > time.monotonic() - 1.0]
        if len(recent) >= 3 and recent[0] == recent[-1] and recent[-1] > before.get("forwarded", 0):
            break
    stop.set()
    poller.join()
    after = proxy.admin_stats()
    cpu_after = read_cpu_s(proxy.process.pid)
    forwarded = after.get("forwarded", 0) - before.get("forwarded", 0)
    # The sender shares the 2 cores with the proxy, so wall-clock rates measure the pair; the proxy's own CPU
    # time per forwarded message is what it would sustain on a core of its own (the two admin queries and the
    # status publication are included, so this slightly undercounts the rate).
    proxy_cpu_s = (cpu_after - cpu_before) if cpu_before is not None and cpu_after is not None else math.nan
    moving = [t for (t, _, f), (_, _, f_prev) in zip(series[1:], series[:-1], strict=True) if f != f_prev]
    drained_s = (max(moving) - min(moving) + 0.25) if moving else math.nan
    out: dict[str, Any] = {
        "sent": sent, "send_s": send_s, "send_rate_per_s": sent / send_s,
        "proxy_received": after.get("received", 0) - before.get("received", 0), "proxy_forwarded": forwarded,
        "proxy_rejected": {k: v - before.get("rejected", {}).get(k, 0) for k, v in after.get("rejected", {}).items()},
        "proxy_forward_rate_best_1s": _best_window_rate(series),
        "proxy_forward_rate_mean": forwarded / drained_s if drained_s and drained_s > 0 else math.nan,
        "forwarding_span_s": drained_s,
        "proxy_cpu_s": proxy_cpu_s,
        "proxy_cpu_us_per_forward": proxy_cpu_s / forwarded * 1e6 if forwarded else math.nan,
        "proxy_forwards_per_cpu_s": forwarded / proxy_cpu_s if proxy_cpu_s and proxy_cpu_s > 0 else math.nan,
    }
    if receive:
        _fresh_receiver(proxy)
        out["receiver_deliveries"] = len(arrivals)
        if len(arrivals) > 1:
            per_second: dict[int, int] = {}
            for a in arrivals:
                k = int((a - arrivals[0]) / 1e9)
                per_second[k] = per_second.get(k, 0) + 1
            seconds_seen = [per_second.get(k, 0) for k in range(max(per_second) + 1)]
            out["receiver_per_second"] = seconds_seen
            full = seconds_seen[:-1] or seconds_seen  # the last second is partial
            out["receiver_rate_best_1s"] = float(max(full))
    return out


def _offered(proxy: ProxyUnderTest, rates: Sequence[float], seconds: float) -> list[dict[str, Any]]:
    """Paced sending at each offered rate: is every message delivered, without a growing backlog?

    A rate is sustained when the sender achieved it (>= 90 %) and the receiver got >= 99 % of what was sent
    within 1 s after the last send. The proxy's own backlog (received - forwarded) at the end is reported too.
    """
    rx_key = proxy.keys.rx(2, 1)
    out = []
    for rate in rates:
        arrivals: list[int] = []
        proxy.receiver.subscribe(rx_key, lambda _k, _p, sink=arrivals: sink.append(time.perf_counter_ns()))
        time.sleep(0.3)
        arrivals.clear()
        batch = proxy.estimates(int(rate * seconds))
        before = proxy.admin_stats()
        key = proxy.keys.tx(1)
        started = time.perf_counter()
        sent = 0
        while sent < len(batch):
            due = min(len(batch), int(rate * (time.perf_counter() - started)) + 1)
            while sent < due:
                proxy.sender.put(key, batch[sent])
                sent += 1
            time.sleep(0.001)
        send_s = time.perf_counter() - started
        at_end = proxy.admin_stats()
        time.sleep(1.0)
        delivered = len(arrivals)
        after = proxy.admin_stats()
        _fresh_receiver(proxy)
        backlog = (at_end.get("received", 0) - before.get("received", 0)) - (
            at_end.get("forwarded", 0) - before.get("forwarded", 0))
        achieved = sent / send_s
        row = {
            "offered_per_s": rate, "achieved_send_per_s": achieved, "sent": sent, "delivered_within_1s": delivered,
            "backlog_at_end": backlog, "proxy_forwarded": after.get("forwarded", 0) - before.get("forwarded", 0),
        }
        # The proxy's inbox backlog alone is not enough: samples also wait in Zenoh for the callback thread.
        row["sustained"] = achieved >= 0.9 * rate and delivered >= 0.99 * sent
        out.append(row)
        # Let a backlog drain before the next step, so each rate starts from an empty inbox.
        deadline, last = time.monotonic() + 60.0, -1
        while time.monotonic() < deadline:
            forwarded = proxy.admin_stats().get("forwarded", 0)
            if forwarded == last:
                break
            last = forwarded
            time.sleep(0.3)
        if not row["sustained"] and len(out) >= 2 and not out[-2]["sustained"]:
            break  # two failures in a row: the ceiling is below
    return out


def _profile(proxy: ProxyUnderTest, seconds: float, out_dir: Path, gil: bool) -> dict[str, Any]:
    """py-spy the proxy while it forwards a blast and drains it (not a measured run: sampling perturbs it).

    ``gil``: sample only the thread holding the GIL (py-spy --gil), the serial resource of a Python proxy;
    otherwise every thread (the loop, and Zenoh's pyo3 callback threads).
    """
    py_spy = Path(PYTHON).parent / "py-spy"
    if not py_spy.exists():
        return {"error": "py-spy not installed"}
    raw = out_dir / f"proxy-pyspy{'-gil' if gil else ''}.txt"
    argv = [str(py_spy), "record", "-p", str(proxy.process.pid), "-f", "raw", "-o", str(raw),
            "--duration", str(int(seconds)), "--rate", "200", "--threads", *(["--gil"] if gil else [])]
    spy = PROCS.start(argv, out_dir / "py-spy.log")
    time.sleep(1.0)  # let py-spy attach
    # A short blast: most of the profile is the proxy draining its backlog alone (the sender is done).
    blast = _blast(proxy, seconds * 0.3, 400_000, receive=False)
    with contextlib.suppress(subprocess.TimeoutExpired):
        spy.wait(timeout=seconds + 20)
    PROCS.stop(spy)
    summary = summarize_profile(raw) if raw.exists() else {"error": f"no profile; see {out_dir / 'py-spy.log'}"}
    return {"argv": argv, "raw": str(raw), "blast_while_profiled": blast, **summary}


def _informative(inclusive: list[tuple[str, float]]) -> list[tuple[str, float]]:
    """Inclusive entries without the frames every sample of a thread has (runpy, main, run, thread names)."""
    boring = ("<frozen runpy>", "<module>", "thread (", "Thread._bootstrap", "Thread.run", " main (", ".run (")
    return [(name, share) for name, share in inclusive if not any(b in name or name.startswith(b.strip())
                                                                 for b in boring)]


def summarize_profile(raw: Path, top: int = 30) -> dict[str, Any]:
    """Self and inclusive sample shares per function from py-spy's raw (collapsed) output."""
    self_counts: dict[str, int] = {}
    incl_counts: dict[str, int] = {}
    total = 0
    for line in raw.read_text(errors="replace").splitlines():
        stack, _, count_text = line.rpartition(" ")
        if not count_text.isdigit():
            continue
        count = int(count_text)
        total += count
        frames = [re.sub(r":\d+\)$", ")", f.strip()) for f in stack.split(";") if f.strip()]
        frames = [re.sub(r"\(/[^)]*/(site-packages|lib/python3\.\d+|main)/", "(", f) for f in frames]
        if not frames:
            continue
        self_counts[frames[-1]] = self_counts.get(frames[-1], 0) + count
        for f in set(frames):
            incl_counts[f] = incl_counts.get(f, 0) + count

    def share(d: dict[str, int]) -> list[tuple[str, float]]:
        return [(k, round(100.0 * v / total, 1)) for k, v in sorted(d.items(), key=lambda kv: -kv[1])[:top]]

    return {"samples": total, "self_pct": share(self_counts), "inclusive_pct": share(incl_counts)}


def bench_proxy(cfg: argparse.Namespace, work: Path, report: Report) -> dict[str, Any]:
    samples = 1000 if cfg.quick else 5000
    blast_s = 2.0 if cfg.quick else 4.0
    repeats = 1 if cfg.quick else cfg.repeats
    rates = (5e3, 10e3, 20e3) if cfg.quick else (5e3, 10e3, 15e3, 20e3, 25e3, 30e3, 40e3, 50e3, 60e3)
    result: dict[str, Any] = {"latency": [], "offered": [], "blast_with_receiver": [], "blast_proxy_only": []}
    for k in range(repeats):
        proxy = None
        try:
            proxy = ProxyUnderTest(work, f"r{k}", cfg.model)
            result["argv"] = proxy.argv
            load = LoadWindow()
            lat = _latency(proxy, samples, 0.001)
            lat["load"] = load.finish()
            result["latency"].append(lat)
            report.line(f"  latency #{k + 1}: plain p50/p99 {lat['plain']['p50']:.3f}/{lat['plain']['p99']:.3f} ms, "
                        f"proxy p50/p99 {lat['proxy']['p50']:.3f}/{lat['proxy']['p99']:.3f} ms, added p50/p99 "
                        f"{lat['added_ms']['p50']:.3f}/{lat['added_ms']['p99']:.3f} ms (lost plain "
                        f"{lat['plain']['lost']}, proxy {lat['proxy']['lost']}); calm pairs "
                        f"({lat['calm_pairs']['pairs']} with plain < {CALM_MS} ms) added p50/p99 "
                        f"{lat['calm_pairs']['added_ms']['p50']:.3f}/{lat['calm_pairs']['added_ms']['p99']:.3f} ms, "
                        f"proxy p99 {lat['calm_pairs']['proxy']['p99']:.3f} ms; busy {lat['load']['cpu_busy_pct']}%")
            load = LoadWindow()
            sweep = _offered(proxy, rates, 1.5 if cfg.quick else 3.0)
            sustained = max((r["offered_per_s"] for r in sweep if r["sustained"]), default=0.0)
            result["offered"].append({"steps": sweep, "max_sustained_per_s": sustained, "load": load.finish()})
            report.line(f"  offered load #{k + 1}: " + ", ".join(
                f"{r['offered_per_s'] / 1e3:.0f}k->{r['delivered_within_1s'] / max(1, r['sent']) * 100:.0f}%"
                f"{'' if r['sustained'] else ' (not sustained)'}" for r in sweep)
                + f"; max sustained {sustained:.0f}/s; busy {result['offered'][-1]['load']['cpu_busy_pct']}%")
            for receive, name in ((True, "blast_with_receiver"), (False, "blast_proxy_only")):
                load = LoadWindow()
                blast = _blast(proxy, blast_s, int(blast_s * 150_000), receive=receive)
                blast["load"] = load.finish()
                result[name].append(blast)
                report.line(
                    f"  blast {'with receiver' if receive else 'no receiver'} #{k + 1}: sent {blast['sent']} at "
                    f"{blast['send_rate_per_s']:.0f}/s; proxy forwarded {blast['proxy_forwarded']} (best 1 s "
                    f"{blast['proxy_forward_rate_best_1s']:.0f}/s, mean {blast['proxy_forward_rate_mean']:.0f}/s over "
                    f"{blast['forwarding_span_s']:.1f} s)"
                    + (f"; receiver best 1 s {blast.get('receiver_rate_best_1s', math.nan):.0f}/s" if receive else "")
                    + f"; rejected {blast['proxy_rejected'] or 0}; "
                    f"proxy CPU {blast['proxy_cpu_us_per_forward']:.1f} us per forward = "
                    f"{blast['proxy_forwards_per_cpu_s']:.0f} per CPU-second; "
                    f"busy {blast['load']['cpu_busy_pct']}%")
        except Exception as exc:
            report.failure(f"proxy repeat {k}", exc)
        finally:
            if proxy is not None:
                proxy.close()
    if cfg.profile:
        for gil in (False, True):
            proxy = None
            try:
                proxy = ProxyUnderTest(work, f"prof{int(gil)}", cfg.model)
                prof = _profile(proxy, 6.0 if cfg.quick else 10.0, cfg.out, gil)
                result["profile_gil" if gil else "profile"] = prof
                if "self_pct" in prof:
                    report.line(f"  py-spy of the proxy draining a blast ({prof['samples']} samples, "
                                f"{'GIL holder only' if gil else 'all threads'}): self")
                    for name, share in prof["self_pct"][:10]:
                        report.line(f"      {share:5.1f}%  {name}")
                    report.line("    inclusive:")
                    for name, share in _informative(prof["inclusive_pct"])[:10]:
                        report.line(f"      {share:5.1f}%  {name}")
            except Exception as exc:
                report.failure(f"proxy profile (gil={gil})", exc)
            finally:
                if proxy is not None:
                    proxy.close()
    lat = result["latency"]
    result["median"] = {
        "plain_p50_ms": median(r["plain"]["p50"] for r in lat), "plain_p99_ms": median(r["plain"]["p99"] for r in lat),
        "proxy_p50_ms": median(r["proxy"]["p50"] for r in lat), "proxy_p99_ms": median(r["proxy"]["p99"] for r in lat),
        "added_p50_ms": median(r["added_ms"]["p50"] for r in lat),
        "added_p99_ms": median(r["added_ms"]["p99"] for r in lat),
        "calm_added_p50_ms": median(r["calm_pairs"]["added_ms"]["p50"] for r in lat),
        "calm_added_p99_ms": median(r["calm_pairs"]["added_ms"]["p99"] for r in lat),
        "calm_proxy_p99_ms": median(r["calm_pairs"]["proxy"]["p99"] for r in lat),
        "max_sustained_per_s": median(o["max_sustained_per_s"] for o in result["offered"]),
        "receiver_best_1s_per_s": median(b.get("receiver_rate_best_1s", math.nan)
                                         for b in result["blast_with_receiver"]),
        "forward_best_1s_proxy_only_per_s": median(b["proxy_forward_rate_best_1s"]
                                                   for b in result["blast_proxy_only"]),
        "send_rate_per_s": median(b["send_rate_per_s"] for b in result["blast_proxy_only"]),
        "forwards_per_cpu_s": median(b["proxy_forwards_per_cpu_s"] for b in result["blast_proxy_only"]),
    }
    return result


# --------------------------------------------------------------------------------------------------- report
class Report:
    """Prints as it goes and keeps the figures for the JSON file."""

    def __init__(self) -> None:
        self.failures: list[dict[str, str]] = []

    def line(self, text: str) -> None:
        print(text, flush=True)

    def failure(self, what: str, exc: BaseException) -> None:
        self.failures.append({"what": what, "error": f"{type(exc).__name__}: {exc}",
                              "traceback": traceback.format_exc(limit=6)})
        print(f"  ! {what} failed: {type(exc).__name__}: {exc}", flush=True)


def _verdicts(results: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(figure, measured, target, met) rows of the final table."""
    rows: list[tuple[str, str, str, str]] = []
    lock = results.get("lockstep", {}).get("median", {})
    ref = lock.get("reference", {})
    if ref:
        rows.append(("reproduce ex2 (in-process baseline) x real time, total / compute",
                     f"{ref.get('total_ratio', math.nan):.1f} / {ref.get('compute_ratio', math.nan):.1f}", "-", "-"))
    for vehicles in ("sim", "plant"):
        m = lock.get(vehicles)
        if not m:
            continue
        rows.append((f"lockstep ex2 --vehicles {vehicles}: x real time total / run / ticking",
                     f"{m.get('total_ratio', math.nan):.1f} / {m.get('run_phase_ratio', math.nan):.1f} / "
                     f"{m.get('ticking_ratio', math.nan):.1f}", ">= 10 (total)",
                     "yes" if m.get("total_ratio", 0) >= TARGETS["lockstep_ratio"] else "no"))
    scale = results.get("scale")
    if scale:
        best = scale.get("largest_deadline_steady", 0)
        cfg_note = scale.get("config", {})
        rows.append((f"real-time followers, no missed MPC deadline, steady (h={cfg_note.get('observer_step_s')}, "
                     f"delta={cfg_note.get('mpc_period_s')})",
                     f"{best} (first failing: {scale.get('smallest_failing_deadline_steady')})", ">= 100",
                     "yes" if best >= TARGETS["followers"] else "no"))
        shares = scale.get("missed_share_by_n", {})
        rows.append(("  largest N with < 1 % of decisions missed (steady); share by N",
                     f"{scale.get('largest_under_1pct_missed', 0)}; " + ", ".join(
                         f"{n}: {100 * v:.2f}%" for n, v in sorted(shares.items(), key=lambda kv: int(kv[0]))),
                     "-", "-"))
        rows.append(("  same, whole run incl. start-up / strict (no skipped tick) steady",
                     f"{scale.get('largest_deadline_whole_run', 0)} / {scale.get('largest_strict_steady', 0)}",
                     ">= 100", "yes" if min(scale.get("largest_deadline_whole_run", 0),
                                            scale.get("largest_strict_steady", 0)) >= TARGETS["followers"] else "no"))
        mem = [r["memory"] for r in scale["runs"] if r.get("memory", {}).get("followers_sampled")]
        if mem:
            uss = max(m["follower_uss_mb_max"] for m in mem)
            rss = median(m["follower_rss_mb_median"] for m in mem)
            rows.append(("follower USS max (RSS median)", f"{uss:.1f} MB ({rss:.1f} MB)", "<= 50 MB",
                         "yes" if uss <= TARGETS["uss_mb"] else "no"))
    proxy = results.get("proxy", {}).get("median")
    if proxy:
        rows.append(("proxy added latency p50 / p99", f"{proxy['added_p50_ms']:.3f} / {proxy['added_p99_ms']:.3f} ms",
                     "p99 <= 1 ms", "yes" if proxy["added_p99_ms"] <= TARGETS["proxy_p99_added_ms"] else "no"))
        rows.append((f"  same over calm pairs (plain hop < {CALM_MS} ms): added p50 / p99",
                     f"{proxy['calm_added_p50_ms']:.3f} / {proxy['calm_added_p99_ms']:.3f} ms", "p99 <= 1 ms",
                     "yes" if proxy["calm_added_p99_ms"] <= TARGETS["proxy_p99_added_ms"] else "no"))
        best_rate = max(proxy["max_sustained_per_s"], proxy["receiver_best_1s_per_s"],
                        proxy["forward_best_1s_proxy_only_per_s"])
        rows.append(("proxy msgs/s: sustained (paced) / best 1 s (blast, receiver / proxy counters)",
                     f"{proxy['max_sustained_per_s']:.0f} / {proxy['receiver_best_1s_per_s']:.0f} / "
                     f"{proxy['forward_best_1s_proxy_only_per_s']:.0f}",
                     ">= 50000", "yes" if best_rate >= TARGETS["proxy_msgs_s"] else "no"))
        rows.append(("  proxy forwards per CPU-second of its own (blast, no receiver; the sender shares the cores)",
                     f"{proxy['forwards_per_cpu_s']:.0f}", "-", "-"))
    return rows


def _commands(results: dict[str, Any]) -> dict[str, list[str]]:
    """One command line of each kind that was run."""
    out: dict[str, list[str]] = {"bench": results["argv"]}
    lock = results.get("lockstep", {})
    if "commands_reference" in lock:
        out["reference"] = lock["commands_reference"]
    for vehicles, entries in lock.get("runs", {}).items():
        argv = next((e["argv"] for e in entries if "argv" in e), None)
        if argv:
            out[f"lockstep {vehicles}"] = argv
    runs = [r for r in results.get("scale", {}).get("runs", []) if "argv" in r]
    if runs:
        out["scale (largest N tried)"] = max(runs, key=lambda r: r["n"])["argv"]
    if "argv" in results.get("proxy", {}):
        out["proxy"] = results["proxy"]["argv"]
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a small slice for a smoke run (< 2 min)")
    p.add_argument("--only", choices=("lockstep", "scale", "proxy"), help="run one measurement only")
    p.add_argument("--max-followers", type=int, default=150, help="largest N the scale ladder tries (default 150)")
    p.add_argument("--repeats", type=int, default=3, help="repeats of the lockstep and proxy figures (median)")
    p.add_argument("--topology", choices=("tree", "ring"), default="tree", help="generated scenario's graph")
    p.add_argument("--model", choices=("uav", "ex1"), default="uav",
                   help="followers of the generated scenarios (see generate_scenario)")
    p.add_argument("--observer-step", type=float, default=0.05, help="h of the generated scenario (s)")
    p.add_argument("--mpc-period", type=float, default=0.2, help="delta of the generated scenario (s)")
    p.add_argument("--scale-duration", type=float, default=15.0, help="steady window of each scale run (s)")
    p.add_argument("--startup-per-follower", type=float, default=0.0,
                   help="run lengthened by this per follower (s); 0: the launcher's epoch excludes the start-up")
    p.add_argument("--no-profile", dest="profile", action="store_false", help="skip the py-spy profile of the proxy")
    p.add_argument("--gcs", action="store_true", help="simulated vehicles open their GCS link (default --no-gcs)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where swarm.json goes (default bench/results)")
    p.add_argument("--keep-runs", action="store_true", help="keep every run's directory (under OUT/runs)")
    return p


def main(argv: list[str] | None = None) -> int:
    cfg = build_parser().parse_args(argv)
    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.out == DEFAULT_OUT and not (cfg.out / ".gitignore").exists():
        (cfg.out / ".gitignore").write_text("*\n")  # results are machine-specific: never committed by accident
    work = cfg.out / "runs" if cfg.keep_runs else Path(tempfile.mkdtemp(prefix="bench-swarm-"))
    work.mkdir(parents=True, exist_ok=True)
    report = Report()

    def on_signal(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)  # unwinds into the finally that stops every process

    signal.signal(signal.SIGTERM, on_signal)
    results: dict[str, Any] = {"started": dt.datetime.now().isoformat(timespec="seconds"), "machine": machine(),
                               "argv": [PYTHON, *sys.argv], "quick": cfg.quick}
    report.line(f"bench/swarm.py{' --quick' if cfg.quick else ''}: {results['machine']['cpus']} CPUs, load "
                f"{', '.join(f'{v:.2f}' for v in results['machine']['loadavg'])}; {results['machine']['cpu_pressure']}")
    started = time.monotonic()
    plan: list[tuple[str, Callable[[argparse.Namespace, Path, Report], dict[str, Any]]]] = [
        ("lockstep", bench_lockstep), ("proxy", bench_proxy), ("scale", bench_scale)]
    try:
        for name, bench in plan:
            if cfg.only and cfg.only != name:
                continue
            report.line(f"[{name}]")
            try:
                results[name] = bench(cfg, work, report)
            except Exception as exc:
                report.failure(name, exc)
    except KeyboardInterrupt:
        results["interrupted"] = True
        report.line("interrupted: stopping every process started (the figures below are partial)")
    finally:
        PROCS.stop_all()
        if not cfg.keep_runs:
            shutil.rmtree(work, ignore_errors=True)
    results["wall_s"] = time.monotonic() - started
    results["machine_end"] = machine()
    results["failures"] = report.failures
    commands = _commands(results)
    results["commands"] = commands
    rows = _verdicts(results)
    results["targets"] = [dict(zip(("figure", "measured", "target", "met"), r, strict=True)) for r in rows]
    path = cfg.out / "swarm.json"
    path.write_text(json.dumps(json_safe(results), indent=2) + "\n")
    width = max((len(r[0]) for r in rows), default=10)
    report.line("")
    report.line(f"{'figure':<{width}}  {'measured':<32} {'target':<14} met")
    for figure, measured, target, met in rows:
        report.line(f"{figure:<{width}}  {measured:<32} {target:<14} {met}")
    report.line("commands (one of each kind; ports, run ids and output directories differ per run):")
    for name, argv in commands.items():
        report.line(f"  {name}: {' '.join(str(a) for a in argv)}")
    report.line(f"{len(report.failures)} measurement(s) failed; figures in {path}; {results['wall_s']:.0f} s")
    return 1 if report.failures else 0


if __name__ == "__main__":
    sys.exit(main())
