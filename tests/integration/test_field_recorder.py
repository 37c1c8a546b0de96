"""A field run's recorder, started by hand with the run's --epoch, ends by itself after the run and writes its
results (it used to wait for a SIGTERM that no launcher sends)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from agents import wire
from agents.bus import Bus, KeySpace
from tests.integration.swarm_helpers import ROOT, free_tcp_port


def test_a_realtime_recorder_with_an_epoch_ends_by_itself_and_writes_the_results(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    keys = KeySpace("swarm", "field1")
    with Bus(endpoint, router=True) as router:
        epoch = time.monotonic() + 3.0  # this host's monotonic clock, as a restarted process is given it
        recorder = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "recorder", "--scenario", "ex1", "--mode", "realtime", "--run",
             keys.run, "--router", endpoint, "--duration", "1", "--epoch", repr(epoch), "--out",
             str(tmp_path / "run"), "--no-figures"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        try:
            # One follower's counters, so that the results have something in them.
            time.sleep(2.0)
            # Non-zero counts, each different: the summary must carry these very numbers, not defaults.
            body = {"agent": 1, "t": 1.0, "pid": 1, "final": True, "received": 0, "rejected": {}, "fallbacks": 0,
                    "missed_deadlines": 2, "late_ticks": 3, "superseded": 1}
            router.put(keys.status(1), wire.encode_report("counters", wire.COUNTER_FIELDS, body))
            # The run ends at epoch + 1 s; the recorder 12 s after that (after the proxy): at ~16 s from now.
            output, _ = recorder.communicate(timeout=45)
        finally:
            if recorder.poll() is None:
                recorder.kill()
    text = output.decode()
    assert "recorder stopping: end of run" in text, text[-2000:]
    summary_path = tmp_path / "run" / "summary.json"
    assert summary_path.exists(), text[-2000:]
    realtime = json.loads(summary_path.read_text())["realtime"]
    assert realtime["followers"] == {"1": {"missed_deadlines": 2, "late_ticks": 3, "superseded": 1, "final": True,
                                           "incarnations": 1}}, realtime
    assert (realtime["missed_deadlines"], realtime["late_ticks"]) == (2, 3), realtime
