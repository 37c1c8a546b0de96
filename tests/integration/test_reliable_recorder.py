"""Nothing recorded is lost when the recorder dies: kill -9 mid-run, and the results equal an undisturbed run's."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest

from tests.integration.swarm_helpers import ROOT, Swarm, read_log

pytestmark = pytest.mark.slow

EX1 = ROOT / "deploy" / "scenarios" / "ex1.toml"
TIMINGS = {"solve_ms", "solve_cpu_ms"}  # measured, not computed: they differ between any two runs
DURATION = "40"  # simulated seconds: ~5 s of ticking here, time to kill the recorder well inside the run


def _without_timings(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in rows]


def test_a_recorder_killed_mid_run_resumes_and_the_log_equals_an_undisturbed_runs(tmp_path: Path) -> None:
    undisturbed = tmp_path / "undisturbed"
    Swarm(undisturbed, str(EX1), "--mode", "lockstep", "--duration", DURATION).wait(120)
    out = tmp_path / "killed"
    swarm = Swarm(out, str(EX1), "--mode", "lockstep", "--duration", DURATION)
    try:
        swarm.kill_at("recorder", 4.0, 60)
        output = swarm.wait(120)
    finally:
        swarm.kill()
    assert "stopped (end of run)" in output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["restarts"]["recorder"] >= 1
    # The restarted recorder replayed its predecessor's journal, and took from the launcher what that one had
    # not flushed and what was published while none listened (the run went on: lockstep waits for no recorder).
    assert summary["recorder"]["incarnation"] >= 2 and summary["recorder"]["resumed_records"] > 0
    # Bit-identical values (same seed, lockstep): rows, weights, errors; only measured solve times differ.
    assert _without_timings(read_log(out / "log.csv")) == _without_timings(read_log(undisturbed / "log.csv"))
    assert (out / "events.jsonl").read_text() == (undisturbed / "events.jsonl").read_text()
    completeness = summary["completeness"]
    assert completeness["complete"] and completeness["rows_complete"]
    assert all(f["missing"] == 0 and f["written"] == f["expected"] == 201 for f in completeness["followers"].values())
    assert completeness["processes"]["recorder"]["exit_codes"][:1] == [-signal.SIGKILL]
