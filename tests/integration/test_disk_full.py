"""A results directory that fills up mid-run, or cannot be written at all (issue 19, item 10), with real
`swarm up` processes on a small tmpfs (root only: skipped with the reason elsewhere, or where mount fails).

- Full mid-run: the recorder stops recording on purpose, in one line that the launcher repeats ("disk full"),
  keeping every row written before it whole in log.csv; it is not restarted (no crash loop into the same full
  disk); the swarm flies on to the end of the run; `swarm up` ends with the cause in one line (exit 2).
- Read-only, or full before the run: `swarm up` fails at start in one line, before any process starts.
"""

from __future__ import annotations

import contextlib
import csv
import json
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from bench import chaos_long
from bench.chaos_long import fill
from tests.integration.swarm_helpers import ROOT, Swarm, run_ids_alive, swarm_cmd

pytestmark = pytest.mark.slow
EX1 = ROOT / "deploy" / "scenarios" / "ex1.toml"


@contextlib.contextmanager
def small_disk(size: str) -> Iterator[Path]:
    """``bench.chaos_long.small_disk``, skipped with the reason where it cannot be mounted (not root, no tmpfs)."""
    try:
        disk = chaos_long.small_disk(size)
        mount = disk.__enter__()
    except OSError as exc:
        pytest.skip(exc.strerror or str(exc))
    try:
        yield mount
    finally:
        disk.__exit__(None, None, None)


def test_a_disk_that_fills_mid_run_stops_the_recording_in_one_line_and_the_swarm_flies_on() -> None:
    with small_disk("48m") as disk:
        out = disk / "run"
        swarm = Swarm(out, str(EX1), "--mode", "realtime", "--duration", "30")
        try:
            swarm.wait_until(lambda s: all(a.get("t_s", 0) >= 10.0 for a in s["agents"]), 90,
                             "every follower at t = 10 s")
            assert fill(disk) > 0
            output, _ = swarm.process.communicate(timeout=150)
        finally:
            swarm.kill()
        text = output.decode()
        assert not run_ids_alive(swarm.run_id)
        # The launcher says it once, from the recorder's own line, and never restarts the recorder.
        said = [line for line in text.splitlines() if "recording stopped" in line]
        assert said and "disk full" in said[0] and "given up on, the run goes on without it" in said[0], text
        assert "recorder exited with code" not in text and "Traceback" not in text, text
        stopped_at = float(re.search(r"recording stopped at t = ([0-9.]+) s", said[0]).group(1))
        assert 9.0 <= stopped_at <= 20.0, said[0]
        # The swarm flew on to the end of the run; the verdict is the cause in one line (exit 2).
        assert "stopped (end of run)" in text, text
        assert swarm.process.returncode == 2, text
        assert text.rstrip().splitlines()[-1].startswith("swarm up: error: results incomplete"), text
        verdict = text.rstrip().splitlines()[-1]
        assert "disk full" in verdict and "without a recorded cause" not in verdict, verdict  # the rows after it
        # Every row written before it: log.csv whole, in order, up to about when the disk filled.
        with (out / "log.csv").open(newline="") as handle:
            rows = list(csv.reader(handle))
        header, body = rows[0], rows[1:]
        assert body and all(len(r) == len(header) for r in body)
        times = [float(r[0]) for r in body]
        assert times == sorted(times) and stopped_at - 6.0 <= times[-1] <= stopped_at + 1.0
        kept = int(re.search(r"kept (\d+) rows in log.csv", said[0]).group(1))
        assert kept == len(body)
        recorder_log = (out / "logs" / "recorder.log").read_text()
        assert "recording stopped" in recorder_log and "Traceback" not in recorder_log
        if (out / "summary.json").exists():  # room made by dropping the journal: the summary of those rows
            summary = json.loads((out / "summary.json").read_text())
            assert "disk full" in summary["recorder"]["stopped"]
            gaps = [g for f in summary["completeness"]["followers"].values() for g in f["gaps"]]
            assert gaps and all(g["cause"] == "recording stopped" for g in gaps if g["from_s"] >= stopped_at)


def test_a_read_only_out_fails_at_start_in_one_line() -> None:
    with small_disk("4m") as disk:
        out = disk / "run"
        out.mkdir(mode=0o700)
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        for args in (("up", str(EX1), "--mode", "realtime", "--duration", "5", "--quiet", "--no-gcs"),
                     ("recorder", "--scenario", str(EX1), "--router", "tcp/127.0.0.1:9")):
            done = subprocess.run(swarm_cmd(*args, "--out", str(out)), cwd=ROOT, capture_output=True, text=True,
                                  timeout=60)
            lines = (done.stdout + done.stderr).strip().splitlines()
            assert done.returncode != 0 and len(lines) == 1, lines
            assert "Read-only file system" in lines[0] and str(out) in lines[0], lines
        assert list(out.iterdir()) == []  # nothing started, nothing written


def test_a_full_out_fails_at_start_in_one_line() -> None:
    with small_disk("1m") as disk:
        out = disk / "run"
        out.mkdir(mode=0o700)
        fill(disk)
        done = subprocess.run(swarm_cmd("up", str(EX1), "--out", str(out), "--mode", "realtime", "--duration", "5",
                                        "--quiet", "--no-gcs"), cwd=ROOT, capture_output=True, text=True, timeout=60)
        lines = (done.stdout + done.stderr).strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, lines
        assert lines[0] == f"swarm up: error: results directory {out} cannot be written: No space left on device"
        assert not (out / "logs").exists()  # no process was started
