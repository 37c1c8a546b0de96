"""`swarm up` runs watched from a client session on their router: statuses, samples, phases."""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import math
import os
import re
import shutil
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents import wire
from agents.bus import Bus, KeySpace
from bench.swarm.machine import PROCS, read_cpu_s, read_epoch, read_memory, swarm_argv, wait_for_port
from sim.cli.process import free_port
from sim.network.acl import RUN_FILE


# ----------------------------------------------------------------------------------------------- bus monitor
class Monitor:
    """A client session on a swarm's router that timestamps samples on arrival (callbacks only append)."""

    def __init__(self, endpoint: str, keys: KeySpace, *, tx: bool = False, connect_timeout_s: float = 30.0,
                 config_file: Path | None = None) -> None:
        self.keys = keys
        self.bus = Bus(endpoint, connect_timeout_s=connect_timeout_s, config_file=config_file)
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
        """(arrival, decoded) of every proxy status."""
        out = []
        for arrival, _key, payload in list(self.status):
            with contextlib.suppress(Exception):
                kind, obj = wire.peek_kind(payload)
                if kind == "proxy":
                    out.append((arrival, obj))
        return out

    def close(self) -> None:
        """Close the session."""
        self.bus.close()


def admin_login(out: Path, deadline: float) -> Path | None:
    """A secure run's admin credentials file, from the run record `swarm up` writes in ``out``; None for an
    insecure run (or no record by ``deadline``, monotonic s).

    A secure router refuses an anonymous session, and only ``admin`` may query the launcher's status.
    """
    record_path = out / RUN_FILE
    while not record_path.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    with contextlib.suppress(OSError, ValueError):
        admin = json.loads(record_path.read_text()).get("admin")
        return Path(admin) if admin else None
    return None


def open_monitor(endpoint: str, keys: KeySpace, process: subprocess.Popen[bytes], port: int, out: Path,
                 tx: bool = False) -> Monitor:
    """A Monitor on the router of ``process`` (a `swarm up` writing to ``out``) once its port listens, logged in
    as the run's admin when the run is secure."""
    wait_for_port(port, 60.0, lambda: process.poll() is None)
    return Monitor(endpoint, keys, tx=tx, config_file=admin_login(out, time.monotonic() + 30.0))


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
            run.monitor = open_monitor(endpoint, keys, process, port, out, tx=tx)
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


def phases(run: UpRun, duration_s: float) -> dict[str, Any]:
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
