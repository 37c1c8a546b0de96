"""The processes this benchmark starts and what it reads of them and of the machine (/proc, load)."""

from __future__ import annotations

import contextlib
import math
import os
import re
import resource
import signal
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
PYTHON = sys.executable
SWARM = str(Path(PYTHON).parent / "swarm") if (Path(PYTHON).parent / "swarm").exists() else None


# ------------------------------------------------------------------------------------------ processes, machine
class Processes:
    """Every process this script starts, each in its own process group, so ``stop_all`` can end whole trees."""

    def __init__(self) -> None:
        self.live: list[subprocess.Popen[bytes]] = []

    def start(self, argv: Sequence[str], log_path: Path) -> subprocess.Popen[bytes]:
        """Start ``argv`` in its own session with stdout and stderr appended to ``log_path``."""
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
        """Stop every process still live (at exit, on error or interrupt)."""
        for process in list(self.live):
            self.stop(process, timeout_s=3.0)


PROCS = Processes()


def wait_for_port(port: int, timeout_s: float, alive: Callable[[], bool]) -> None:
    """Return once something listens on loopback ``port``; raise if ``alive()`` turns false or time runs out."""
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
        """The window's figures, from its start to now."""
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
    """CPUs, memory, load average, CPU pressure and Python version: printed with every figure."""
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
    """The ``q``-th percentile of ``values`` (NaN for none)."""
    return float(np.percentile(values, q)) if len(values) else math.nan


def median(values: Iterable[float]) -> float:
    """The median of the finite numbers among ``values`` (NaN for none)."""
    finite = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return float(statistics.median(finite)) if finite else math.nan


def swarm_argv(*args: str) -> list[str]:
    """The `swarm` command line: the installed entry point beside this Python, else ``python -m sim.cli``."""
    return [SWARM, *args] if SWARM else [PYTHON, "-m", "sim.cli", *args]
