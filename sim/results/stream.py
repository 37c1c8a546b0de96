"""The recorder's results as the run goes: log.csv and events.jsonl written while it runs, in bounded memory.

A recorder that kept every status until the end grew by ~6.8 kB per status (25 a second in Example 2: ~10 MB a
minute) and, when the disk filled, had nothing on it but its journal. Here every accepted status becomes its
log.csv row within ``REORDER_S`` of run time (rows are held that long so that they go out in (t, agent) order,
as the reference's do, with each instant's weights merged over the followers that reported them), the
summary's per-follower figures are accumulated as rows go out (``sim.results.runlog.AgentStats``), and what the
completeness check needs is kept as three numbers per row. What stays in memory per row is ~40 bytes.

Writes are whole batches at a known offset (``AppendFile``): a batch that fails (``ENOSPC``, ``EROFS``, ``EIO``)
is cut off again, so log.csv is always readable up to its last complete row, and the failure is raised as
``StorageError`` with the path and the cause: the recorder then stops recording on purpose
(``sim.cli.recorder``) instead of dying with a torn file and being restarted into the same full disk.
"""

from __future__ import annotations

import csv
import errno
import heapq
import io
import json
import os
import time
from array import array
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from agents.scenario import Scenario
from sim.results.runlog import AgentStats, FollowerStatus, RunLog, format_value

REORDER_S = 5.0
"""A status is written this long (run time) after the latest one seen: late arrivals still go out in order."""
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EFBIG, errno.EACCES,
                            errno.EPERM})
"""The write errors that say the results directory cannot take more (full, read-only, failing, not ours)."""


class LeaderState(Protocol):
    """The leader's true state at a run time."""

    def at(self, t_s: float) -> np.ndarray:
        """xi_0(t_s)."""


class StorageError(OSError):
    """A write to the results directory failed for good: ``path`` and the OS's reason (``strerror``)."""

    def __init__(self, path: Path, cause: OSError) -> None:
        super().__init__(cause.errno, cause.strerror or str(cause), str(path))
        self.path = path

    def line(self) -> str:
        """The cause in one line ("disk full" first when it is)."""
        what = "disk full" if self.errno in (errno.ENOSPC, errno.EDQUOT) else "cannot write"
        return f"{what}: {self.path}: {self.strerror}"


def is_storage_error(exc: BaseException) -> bool:
    """Whether ``exc`` is a write failure of the results directory (``STORAGE_ERRNOS``)."""
    return isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS


class AppendFile:
    """A file written in whole batches: a failed batch is truncated away, so what is on disk is whole."""

    def __init__(self, path: Path, header: bytes = b"") -> None:
        self.path = path
        self._fd: int | None = None
        self._good = 0
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
        except OSError as exc:
            raise StorageError(path, exc) from None
        if header:
            self.write(header)

    @property
    def size(self) -> int:
        """Bytes on disk, every one of them part of a whole batch."""
        return self._good

    def write(self, data: bytes) -> None:
        """Append ``data`` entirely, or not at all (``StorageError``)."""
        if self._fd is None or not data:
            return
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self._fd, view):]  # a nearly full disk takes part of a write, then refuses
        except OSError as exc:
            try:  # cut the partial batch off (truncating needs no space)
                os.ftruncate(self._fd, self._good)
                os.lseek(self._fd, self._good, os.SEEK_SET)
            except OSError:
                pass
            raise StorageError(self.path, exc) from None
        self._good += len(data)

    def close(self) -> None:
        """Close (the data is already with the OS: nothing is buffered here)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class CompletenessRows:
    """Per follower, what ``sim.results.completeness`` needs of each row: its instant, pid and missed deadlines."""

    def __init__(self) -> None:
        self._rows: dict[int, tuple[array[float], array[int], array[int]]] = {}

    def add(self, status: dict[str, Any]) -> None:
        """Keep one accepted status's three numbers."""
        instants, pids, missed = self._rows.setdefault(int(status["agent"]), (array("d"), array("q"), array("q")))
        instants.append(float(status["instant"]))
        pid = status.get("pid")
        pids.append(pid if isinstance(pid, int) and not isinstance(pid, bool) and abs(pid) < 2**62 else -1)
        missed.append(min(int(status.get("missed_deadlines", 0) or 0), 2**62))

    def __len__(self) -> int:
        return sum(len(rows[0]) for rows in self._rows.values())

    def statuses(self) -> list[dict[str, Any]]:
        """The rows as the minimal statuses ``run_completeness`` reads (built at the end, once)."""
        return [{"agent": agent, "instant": t, "pid": pid, "missed_deadlines": m}
                for agent, (instants, pids, missed) in sorted(self._rows.items())
                for t, pid, m in zip(instants, pids, missed, strict=True)]


class RecentDigests:
    """The digests of the messages taken in the last ``window_s`` (monotonic): enough to drop what the launcher's
    backlog (``BACKLOG_WINDOW_S``) repeats, without remembering every message of the run."""

    def __init__(self, window_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.window_s = window_s
        self._clock = clock
        self._order: deque[tuple[float, bytes]] = deque()
        self._set: set[bytes] = set()

    def __contains__(self, digest: bytes) -> bool:
        return digest in self._set

    def __len__(self) -> int:
        return len(self._set)

    def add(self, digest: bytes) -> None:
        """Remember ``digest`` now; forget what is older than the window."""
        now = self._clock()
        self._order.append((now, digest))
        self._set.add(digest)
        while self._order and now - self._order[0][0] > self.window_s:
            self._set.discard(self._order.popleft()[1])


class LogStream:
    """log.csv's rows in (t, agent) order as statuses arrive (module docstring), and the summary's figures.

    ``path`` None: the rows are kept in memory instead (``rows``; unit tests and the in-process reference).
    """

    def __init__(self, scenario: Scenario, seed: int, mode: str, truth: LeaderState, path: Path | None = None,
                 reorder_s: float = REORDER_S) -> None:
        """``truth``: the leader's state at a run time (``agents.leader_core.LeaderTrajectory``)."""
        self.scenario = scenario
        self.reorder_s = reorder_s
        self._log = RunLog(scenario, seed, mode)
        self.columns = self._log.columns
        self.stats = {spec.id: AgentStats(spec) for spec in scenario.agents}
        self._truth = truth
        self._pending: dict[float, list[dict[str, Any]]] = {}
        self._times: list[float] = []  # a heap of the pending instants
        self._latest = -float("inf")
        self._emitted_to = -float("inf")
        self._buffer = io.StringIO()
        self._writer = csv.writer(self._buffer)
        self.rows_out = 0
        """Rows that went out (to the buffer or, with ``path``, towards the file)."""
        self.out_of_order = 0
        """Rows that arrived later than ``reorder_s`` after a later instant's (written where they arrive)."""
        self.file: AppendFile | None = None
        self._rows_in_buffer = 0
        self.rows_on_disk = 0
        if path is not None:
            self._writer.writerow(self.columns)
            self.file = AppendFile(path, self._take_buffer())

    def _take_buffer(self) -> bytes:
        data = self._buffer.getvalue().encode()
        self._buffer = io.StringIO()  # a fresh one: a truncated StringIO keeps its largest batch's memory
        self._writer = csv.writer(self._buffer)
        return data

    @property
    def latest_s(self) -> float:
        """The latest row time seen (0 before any)."""
        return max(0.0, self._latest)

    @property
    def rows(self) -> list[dict[str, Any]]:
        """In memory (no ``path``): the rows that went out."""
        return self._log.rows

    def add(self, status: dict[str, Any]) -> None:
        """One accepted status; rows more than ``reorder_s`` older than the latest go out."""
        t = round(float(status["t"]), 9)
        if t <= self._emitted_to:
            self.out_of_order += 1  # its instant already went out: it goes out alone, now
            self._emit(t, [status])
        else:
            if t not in self._pending:
                self._pending[t] = []
                heapq.heappush(self._times, t)
            self._pending[t].append(status)
        self._latest = max(self._latest, t)
        while self._times and self._times[0] < self._latest - self.reorder_s:
            self._emit_next()

    def _emit_next(self) -> None:
        t = heapq.heappop(self._times)
        self._emitted_to = max(self._emitted_to, t)
        self._emit(t, self._pending.pop(t))

    def _emit(self, t: float, statuses: list[dict[str, Any]]) -> None:
        weights: dict[str, float] = {}
        for s in statuses:
            weights.update(s.get("weights", {}))
        leader = self._truth.at(t)
        for s in sorted((FollowerStatus.from_report(s) for s in statuses), key=lambda s: s.agent):
            self._log.add_status(s, leader, weights)
            row = self._log.rows[-1]
            stats = self.stats.get(row["agent"])
            if stats is not None:
                stats.add(row)
            self.rows_out += 1
            if self.file is not None:
                self._log.rows.pop()  # on its way to disk: not kept
                self._writer.writerow([format_value(row[c]) for c in self.columns])
                self._rows_in_buffer += 1

    def flush(self, *, everything: bool = False) -> None:
        """Write the rows that went out (``everything``: every pending row first: the end, or recording stops).

        ``StorageError`` if the file refuses them: those rows are then not on disk, and the file stays whole."""
        if everything:
            while self._times:
                self._emit_next()
        if self.file is not None and self._rows_in_buffer:
            data, rows = self._take_buffer(), self._rows_in_buffer
            self._rows_in_buffer = 0
            self.file.write(data)
            self.rows_on_disk += rows

    def close(self) -> None:
        """Every row out and written, the file closed (``StorageError`` as ``flush``)."""
        try:
            self.flush(everything=True)
        finally:
            if self.file is not None:
                self.file.close()


class EventStream:
    """events.jsonl as the proxy's events arrive (whole lines: a failed write leaves the file whole)."""

    def __init__(self, path: Path | None) -> None:
        self.file = AppendFile(path) if path is not None else None
        self._lines: list[bytes] = []
        self.on_disk = 0

    def add(self, event: dict[str, Any]) -> None:
        """One event (written at the next ``flush``)."""
        self._lines.append((json.dumps({k: v for k, v in event.items() if k != "v"}) + "\n").encode())

    def flush(self) -> None:
        """Write what was added (``StorageError`` if refused: those events are then not on disk)."""
        if self.file is not None and self._lines:
            lines, self._lines = self._lines, []
            self.file.write(b"".join(lines))
            self.on_disk += len(lines)
        elif self.file is None:
            self._lines.clear()

    def close(self) -> None:
        """Flush and close."""
        try:
            self.flush()
        finally:
            if self.file is not None:
                self.file.close()


def sort_log(path: Path) -> None:
    """Put a log.csv with rows written out of order back in (t, agent) order (rare: only late rows need it)."""
    with path.open(newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        rows = sorted(reader, key=lambda r: (float(r[0]), int(r[1])))
    tmp = path.with_suffix(".csv.tmp")
    try:  # beside it, then renamed: a disk that fills meanwhile leaves the unsorted (whole) log
        with tmp.open("w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(header)
            writer.writerows(rows)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_log(path: Path, scenario: Scenario, seed: int, mode: str, max_rows: int | None = None) -> RunLog:
    """log.csv back as a ``RunLog`` (for the figures, at the end of a run). ``max_rows``: keep every k-th row of
    each follower so that at most about that many are held (a figure shows no more; a 30-minute run's 45k rows
    as dicts took ~120 MB)."""
    ints = {"agent", "fallback", "lift_off", "lyapunov_feasible"}
    step = 1
    if max_rows is not None:
        with path.open("rb") as handle:
            total = sum(1 for _ in handle) - 1
        step = max(1, -(-total // max_rows))
    seen: dict[str, int] = {}
    log = RunLog(scenario, seed, mode)
    with path.open(newline="") as handle:
        for row in csv.DictReader(handle):
            index = seen[row["agent"]] = seen.get(row["agent"], -1) + 1
            if index % step:
                continue
            log.rows.append({k: (v if k == "source" else int(v) if k in ints else float(v))
                             for k, v in row.items()})
    return log
