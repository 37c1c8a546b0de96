"""The recorder's write path when the disk fills (ENOSPC injected), and its memory over a long run (issue 19,
items 10 and 11): log.csv streamed in order and whole, the recording stopped on purpose, bounded buffers."""

from __future__ import annotations

import csv
import errno
import json
import logging
import os
import random
import tracemalloc
from pathlib import Path
from typing import Any

import pytest

from agents.bus import KeySpace
from agents.leader_core import LeaderTrajectory
from agents.scenario import Scenario
from sim.cli import recorder as recorder_cli
from sim.cli.common import STORAGE_EXIT_CODE
from sim.cli.plan import Role
from sim.cli.supervisor import Action, ExitContext, RestartPolicy, last_line_with
from sim.results import stream
from sim.results.completeness import launcher_verdict
from sim.results.journal import Journal
from sim.results.recorder import Recorder
from sim.results.stream import LogStream, RecentDigests, StorageError
from tests.unit.test_reliable_journal import HEADER, _status

KEYS = KeySpace("t", "run1")


def _messages(count: int, agents: tuple[int, ...] = (1, 2, 3), shuffle: int = 0) -> list[tuple[str, bytes]]:
    """``count`` instants of every agent's status (0.2 s apart), delivered slightly out of order if ``shuffle``."""
    out = [(KEYS.status(a), _status(a, round(0.2 * k, 9))) for k in range(count) for a in agents]
    rng = random.Random(7)
    for i in range(0, len(out) - shuffle, max(1, shuffle)):  # swaps within a few instants: well inside REORDER_S
        j = i + rng.randrange(shuffle + 1)
        out[i], out[j] = out[j], out[i]
    return out


def test_the_streamed_log_is_the_log_kept_in_memory(ex1: Scenario, tmp_path: Path) -> None:
    messages = _messages(6, shuffle=4)
    in_memory, streamed = Recorder(ex1, 1, "lockstep", 1.0), Recorder(ex1, 1, "lockstep", 1.0, out=tmp_path / "s")
    for key, payload in messages:
        in_memory.take(key, payload)
        streamed.take(key, payload)
    expected = in_memory.write(tmp_path / "m", 1.0)
    got = streamed.write(tmp_path / "s", 1.0)
    assert (tmp_path / "s" / "log.csv").read_bytes() == (tmp_path / "m" / "log.csv").read_bytes()
    assert json.dumps(got, sort_keys=True) == json.dumps(expected, sort_keys=True)
    assert [{k: repr(v) for k, v in r.items()} for r in streamed.run_log().rows] == [
        {k: repr(v) for k, v in r.items()} for r in in_memory.run_log().rows]  # read back: the same values
    assert got["recorder"]["rows_out_of_order"] == 0


def test_a_row_later_than_the_reorder_window_still_ends_up_in_order(ex1: Scenario, tmp_path: Path) -> None:
    recorder = Recorder(ex1, 1, "lockstep", 60.0, out=tmp_path)
    late = (KEYS.status(2), _status(2, 0.2))
    for key, payload in _messages(60):
        if (key, payload) != late:
            recorder.take(key, payload)
    recorder.take(*late)  # 11.6 s after its instant's rows went out
    summary = recorder.write(tmp_path, 60.0)
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert [(float(r["t_s"]), int(r["agent"])) for r in rows] == sorted((float(r["t_s"]), int(r["agent"]))
                                                                       for r in rows)
    assert len(rows) == 180 and summary["recorder"]["rows_out_of_order"] == 1


class _FullDisk:
    """``os.write`` for files under ``root``: takes ``room`` more bytes in all, then refuses (ENOSPC)."""

    def __init__(self, root: Path, room: int) -> None:
        self.root, self.room = str(root), room
        self.real = os.write
        self.refused = 0

    def __call__(self, fd: int, data: Any) -> int:
        if not os.readlink(f"/proc/self/fd/{fd}").startswith(self.root):
            return self.real(fd, data)
        if self.room <= 0:
            self.refused += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        taken = self.real(fd, bytes(data[:self.room]))  # a nearly full disk takes part of the write
        self.room -= taken
        return taken


def test_a_full_disk_leaves_a_whole_log_and_the_write_fails_with_the_cause(ex1: Scenario, tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    recorder = Recorder(ex1, 1, "lockstep", 60.0, out=tmp_path)
    full = _FullDisk(tmp_path, room=20_000)
    monkeypatch.setattr(stream.os, "write", full)
    with pytest.raises(StorageError) as caught:
        for key, payload in _messages(300):
            recorder.take(key, payload)
            recorder.flush()
    assert caught.value.errno == errno.ENOSPC and full.refused == 1
    assert caught.value.line() == f"disk full: {tmp_path / 'log.csv'}: No space left on device"
    text = (tmp_path / "log.csv").read_bytes().decode()
    assert text.endswith("\r\n")  # the partly taken batch was cut off again: no torn row
    rows = list(csv.DictReader(text.splitlines()))
    assert len(rows) == recorder.stream.rows_on_disk > 0
    assert all(len(r) == len(recorder.stream.columns) and None not in r.values() for r in rows)


def test_a_recorder_whose_disk_fills_stops_recording_on_purpose_keeping_its_rows(
        ex1: Scenario, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    recorder = Recorder(ex1, 1, "lockstep", 60.0, out=tmp_path)
    journal = Journal(tmp_path / "recorder.journal")
    recorder.resume(journal.open(HEADER, resume=False))
    recorder.journal = journal
    messages = _messages(100)
    for key, payload in messages[:150]:  # 10 s of rows on disk, the last 5 s of them still held for order
        recorder.take(key, payload)
    recorder.flush()
    on_disk = recorder.stream.rows_on_disk
    assert 0 < on_disk < 150 and (tmp_path / "recorder.journal").stat().st_size > 0
    # The disk is full; writing the journal fails (ENOSPC) as the recorder's loop flushes.
    monkeypatch.setattr(journal, "flush", lambda *_a: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space")))
    with pytest.raises(OSError) as caught:
        recorder.take(*messages[150])
        recorder.flush()
    with caplog.at_level(logging.ERROR, logger="swarm.recorder"):
        code = recorder_cli._stop_recording(recorder, journal, tmp_path, caught.value, recorder_cli.RunEpoch(None))
    assert code == STORAGE_EXIT_CODE
    assert not (tmp_path / "recorder.journal").exists()  # room for the rows held back and for the summary
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert len(rows) == 151  # every status taken before the disk filled, and the one that filled it
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "disk full" in summary["recorder"]["stopped"]
    (line,) = [r.getMessage() for r in caplog.records]
    assert line.startswith("recording stopped: disk full: ") and "kept 151 rows in log.csv" in line
    assert "the swarm flies on" in line


def test_a_recorder_stopped_by_its_disk_is_not_restarted() -> None:
    run = ExitContext("realtime", False, True, False)
    verdict = RestartPolicy().on_exit(Role.RECORDER, STORAGE_EXIT_CODE, 0, run)
    assert verdict.action is Action.GIVE_UP and "disk full or read-only" in verdict.reason
    assert RestartPolicy().on_exit(Role.RECORDER, 1, 0, run).action is Action.RESTART  # a crash still is


def test_the_launcher_repeats_the_recorders_line(tmp_path: Path) -> None:
    log = tmp_path / "recorder.log"
    log.write_text("12:00 recorder INFO up\n12:01 recorder ERROR recording stopped at t = 9.0 s: disk full: x\n")
    assert last_line_with(log, "recording stopped") == "recording stopped at t = 9.0 s: disk full: x"
    assert last_line_with(tmp_path / "absent.log", "recording stopped") is None


def test_a_long_run_keeps_the_recorders_buffers_bounded(ex2: Scenario, tmp_path: Path) -> None:
    """100k statuses (over an hour of Example 2's five followers at 5 Hz) through the stream: what it holds
    back stays within the reorder window, and memory grows by a few tens of bytes per row, not kB."""
    status = json.loads(json.dumps({
        "agent": 1, "t": 0.0, "instant": 0.0, "pid": 7, "x": [0.0] * 6, "xi": [0.0] * 6, "S": [0.0] * 36,
        "D": [0.0] * 6, "u": [0.0] * 4, "source": "mpc", "solve_ms": 1.0, "solve_cpu_ms": 1.0, "sliding": 0.0,
        "feasible": True, "cS": 1.0, "cD": 1.0, "weights": {}, "missed_deadlines": 0, "received": 0,
        "rejected": {}, "fallbacks": 0}))
    log = LogStream(ex2, 1, "realtime", LeaderTrajectory.of(ex2), tmp_path / "log.csv")
    rows = stream.CompletenessRows()
    followers = ex2.num_followers

    def feed(start: int, count: int) -> None:
        for n in range(start, start + count):
            s = dict(status, agent=1 + n % followers, t=0.2 * (n // followers), instant=0.2 * (n // followers))
            log.add(s)
            rows.add(s)
            if n % 500 == 0:
                log.flush()
                assert len(log._pending) <= log.reorder_s / 0.2 + 2

    feed(0, 80_000)  # 80k rows: nothing but the reorder window held back
    tracemalloc.start()  # (slow: over a slice) what the recorder's results code holds after 100k rows
    feed(80_000, 20_000)  # its arrays grow (are reallocated) here: traced whole
    ours = [tracemalloc.Filter(True, f"{Path(stream.__file__).parent}/*")]
    held = sum(t.size for t in tracemalloc.take_snapshot().filter_traces(ours).traces)
    tracemalloc.stop()
    log.close()
    assert log.rows == [] and log.rows_on_disk == 100_000
    assert held / 100_000 < 100, f"{held / 100_000:.0f} bytes per row"  # was ~6800 (every status kept)


def test_the_digests_kept_against_duplicates_are_those_of_the_backlogs_window() -> None:
    now = [0.0]
    seen = RecentDigests(180.0, clock=lambda: now[0])
    for n in range(100_000):  # 25 a second for 4000 s
        now[0] = n / 25.0
        seen.add(n.to_bytes(16, "little"))
    assert len(seen) <= 180 * 25 + 1
    assert (99_999).to_bytes(16, "little") in seen and (0).to_bytes(16, "little") not in seen


def test_a_recording_stopped_at_the_end_of_the_run_is_a_problem_of_the_verdict() -> None:
    """A disk that fills as the results are written (the recorder was not given up on, it was stopping)."""
    def summary() -> dict[str, Any]:
        return {"completeness": {"rows_complete": True, "problems": []},
                "recorder": {"stopped": "disk full: /r/summary.json: No space left on device"}}

    processes: dict[str, dict[str, Any]] = {"recorder": {"restarts": 0, "exit_codes": [4], "gave_up": False}}
    problems = launcher_verdict(summary(), processes, "end of run", [])
    assert problems == ["the recorder stopped recording: disk full: /r/summary.json: No space left on device"]
    given_up = {"recorder": {**processes["recorder"], "gave_up": True, "gave_up_reason": "recording stopped ..."}}
    assert len(launcher_verdict(summary(), given_up, "end of run", [])) == 1  # said once, not twice


def test_the_figures_read_back_at_most_about_max_rows(ex1: Scenario, tmp_path: Path) -> None:
    recorder = Recorder(ex1, 1, "lockstep", 60.0, out=tmp_path)
    for key, payload in _messages(300):  # 900 rows
        recorder.take(key, payload)
    recorder.write(tmp_path, 60.0)
    assert len(recorder.run_log().rows) == 900
    rows = recorder.run_log(max_rows=100).rows
    assert len(rows) == 3 * 34 and {r["agent"] for r in rows} == {1, 2, 3}  # every 9th of each follower
    assert [r["t_s"] for r in rows if r["agent"] == 1][:3] == [0.0, 1.8, 3.6]
