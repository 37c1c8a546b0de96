"""Helpers for tests that run whole swarms as real processes on loopback."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from sim.cli.process import free_port as free_tcp_port  # the one definition (TCP by default)

ROOT = Path(__file__).resolve().parents[2]


def swarm_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sim.cli", *args]


class Swarm:
    """A `swarm up` process in the background."""

    def __init__(self, out: Path, *args: str) -> None:
        self.out = out
        self.port = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.run_id = f"t{os.getpid()}-{self.port}"
        self.argv = swarm_cmd("up", *args, "--out", str(out), "--listen", self.endpoint, "--run", self.run_id,
                              "--quiet", "--no-gcs")
        self.process = subprocess.Popen(self.argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)

    def wait(self, timeout_s: float) -> str:
        try:
            output, _ = self.process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.send_signal(signal.SIGTERM)
            output, _ = self.process.communicate(timeout=15)
            raise AssertionError(f"swarm up did not finish in {timeout_s} s:\n{output.decode()}") from None
        text = output.decode()
        assert self.process.returncode == 0, text
        return text

    def status(self) -> dict[str, Any]:
        out = subprocess.run(swarm_cmd("status", "--json", "--router", self.endpoint, "--run", self.run_id),
                             cwd=ROOT, capture_output=True, text=True, timeout=20)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    def fault(self, *args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(swarm_cmd("fault", *args, "--router", self.endpoint, "--run", self.run_id),
                              cwd=ROOT, capture_output=True, text=True, timeout=20)

    def wait_until(self, predicate, timeout_s: float, what: str) -> dict[str, Any]:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + timeout_s
        last: dict[str, Any] = {}
        while time.monotonic() < deadline:
            try:
                last = self.status()
                if predicate(last):
                    return last
            except (AssertionError, subprocess.TimeoutExpired, json.JSONDecodeError):
                pass
            time.sleep(0.3)
        raise AssertionError(f"timed out waiting for {what}; last status: {json.dumps(last)[:2000]}")

    def kill_at(self, process: str, t_s: float, timeout_s: float) -> dict[str, Any]:
        """SIGKILL the child ``process`` once every follower is at ``t_s``; the status it was found in."""
        status = self.wait_until(lambda s: all(a.get("t_s", 0) >= t_s for a in s["agents"]), timeout_s,
                                 f"every follower at t = {t_s} s")
        os.kill(status["processes"][process]["pid"], signal.SIGKILL)
        return status

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def read_log(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def run_ids_alive(run_id: str) -> list[str]:
    """Command lines of processes that still carry the run id."""
    out = subprocess.run(["pgrep", "-af", run_id], capture_output=True, text=True)
    return [line for line in out.stdout.splitlines() if "pgrep" not in line]
