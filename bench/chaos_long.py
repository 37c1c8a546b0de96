"""The chaos bench's long and storage cases (issue 19, items 10 and 11): memory per process over a soak, a
results directory that fills mid-run, and what they need (RSS sampling, a small tmpfs to fill).

- ``RssSampler``: every process of a running ``swarm up`` (the launcher and each child, by the pids of the
  launcher's status), its resident set size every ``every_s``, from the warm-up to shortly before the run's end
  (the recorder reads its log back for the figures after the run: not the run's memory). ``verdict`` compares
  the first and the last sample of each process: flat within ``RSS_TOLERANCE``.
- ``small_disk``: a tmpfs of a given size, mounted for the case and unmounted whatever happens (root only);
  ``fill``: a file written into it until the filesystem is full.
"""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

RSS_TOLERANCE = 0.10
"""A process's memory is flat when its RSS at the end is within 10 % of its RSS at the start of the soak."""
SOAK_WARMUP_S = 180.0
"""The soak's start sample is taken this far into the run: the launcher's backlog of recent messages
(``BACKLOG_WINDOW_S`` = 120 s) and the recorder's digests of them fill up to their bound by then, by design."""
SOAK_STOP_BEFORE_END_S = 10.0
"""The last sample is taken this long before the run's end (the processes then stop and write their results)."""


def rss_kb(pid: int) -> int | None:
    """The resident set size of ``pid`` in kB (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


class RssSampler:
    """RSS of every process of a run, sampled on its own thread (module docstring)."""

    def __init__(self, pids: dict[str, int], run_t: Callable[[], float], until_run_t: float,
                 every_s: float = 10.0) -> None:
        """``pids``: name -> pid; ``run_t()``: the run's time now; sampling stops at ``until_run_t``."""
        self.pids = pids
        self.run_t = run_t
        self.until_run_t = until_run_t
        self.every_s = every_s
        self.samples: dict[str, list[tuple[float, int]]] = {name: [] for name in pids}
        self.stop = threading.Event()

    def sample(self) -> None:
        """One sample of every process still alive."""
        t = round(self.run_t(), 1)
        for name, pid in self.pids.items():
            kb = rss_kb(pid)
            if kb is not None:
                self.samples[name].append((t, kb))

    def run(self) -> None:
        """Sample until ``until_run_t`` (or ``stop``)."""
        while not self.stop.is_set() and self.run_t() < self.until_run_t:
            self.sample()
            self.stop.wait(self.every_s)

    def verdict(self) -> dict[str, Any]:
        """Per process: RSS at the first and last sample (MB), their ratio, flat or not; and overall."""
        out: dict[str, Any] = {}
        for name, samples in self.samples.items():
            if len(samples) < 2:
                out[name] = {"samples": len(samples), "flat": None}
                continue
            (t0, first), (t1, last) = samples[0], samples[-1]
            ratio = last / first
            out[name] = {"from_s": t0, "to_s": t1, "start_mb": round(first / 1024, 1),
                         "end_mb": round(last / 1024, 1), "peak_mb": round(max(kb for _, kb in samples) / 1024, 1),
                         "ratio": round(ratio, 3), "flat": abs(ratio - 1.0) <= RSS_TOLERANCE}
        judged = [v["flat"] for v in out.values() if v.get("flat") is not None]
        return {"processes": out, "flat": bool(judged) and all(judged)}


def soak_pids(status: dict[str, Any], launcher_pid: int) -> dict[str, int]:
    """The processes to sample: the launcher and every running child in its status."""
    pids = {"launcher": launcher_pid}
    pids.update({name: p["pid"] for name, p in status.get("processes", {}).items() if p.get("pid")})
    return pids


def memory_table(results: list[dict[str, Any]]) -> str:
    """The soak rows' memory per process as a Markdown table (empty if no soak ran)."""
    lines: list[str] = []
    for r in results:
        memory = r.get("memory")
        if not memory:
            continue
        if not lines:
            lines = ["| case | process | RSS at start [MB] | RSS at end [MB] | end / start | peak [MB] | flat |",
                     "| --- " * 7 + "|"]
        for name, p in sorted(memory["processes"].items()):
            if p.get("flat") is None:
                lines.append(f"| {r['case']} | {name} | - | - | - | - | {p['samples']} samples |")
                continue
            lines.append(f"| {r['case']} | {name} | {p['start_mb']} (t = {p['from_s']:g} s) | {p['end_mb']} "
                         f"(t = {p['to_s']:g} s) | {p['ratio']:.3f} | {p['peak_mb']} | {p['flat']} |")
    return "\n".join(lines)


def mount_problem() -> str | None:
    """Why a small tmpfs cannot be mounted here (None if it can be tried)."""
    return None if os.geteuid() == 0 else "needs root to mount a small tmpfs to fill"


@contextlib.contextmanager
def small_disk(size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` (e.g. "48m"), unmounted (lazily) on the way out whatever happens; ``OSError`` with
    the reason if it cannot be mounted."""
    problem = mount_problem()
    if problem:
        raise OSError(errno.EPERM, problem)
    mount = Path(tempfile.mkdtemp(prefix="swarm-disk-"))
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        mount.rmdir()
        raise OSError(errno.EPERM, f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)
        with contextlib.suppress(OSError):
            mount.rmdir()


def fill(directory: Path) -> int:
    """Write ``directory/filler`` until its filesystem is full (every last byte); the bytes written."""
    written = 0
    chunk = bytes(1 << 16)
    with (directory / "filler").open("wb", buffering=0) as handle:
        for size in (1 << 16, 1 << 12, 1 << 9, 1):
            while True:
                try:
                    written += handle.write(chunk[:size]) or 0
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    break
    return written
