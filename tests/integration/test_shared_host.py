"""A host shared with other users and other swarms (issue 19, items 7 and 9), with real `swarm up` processes.

- A run directory is claimed by one `swarm up` at a time (a lock file held while it runs): a second one on the
  same ``--out`` is refused in one line naming the holder's pid, before it deletes or rewrites anything; a
  directory of another user, or one others can write, is refused; whatever the umask, every file of a run is
  0600 and every directory 0700.
- A local run's router listens on a Unix socket inside that private directory: `nobody` cannot connect to it
  at all, while the run's own tools (`swarm status --run-dir`) find it. A multi-host run's TCP router keeps
  letting its sessions in while 2000 connections are held open without a handshake.

The second user is `nobody` (``runuser``), where the machine allows it (root); skipped with the reason where not.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import stat
import subprocess
import threading
import time
from pathlib import Path

import pytest

from bench.host_attacks import refill_held
from sim.cli.process import free_port
from tests.integration.swarm_helpers import ROOT, Swarm, swarm_cmd

pytestmark = pytest.mark.slow
EX1 = ROOT / "deploy" / "scenarios" / "ex1.toml"
NOBODY = "nobody"


def _can_switch_user() -> str | None:
    """Why a test cannot run a command as ``nobody`` here (None if it can)."""
    if os.geteuid() != 0:
        return "needs root to run a command as nobody (runuser)"
    if shutil.which("runuser") is None:
        return "runuser is not installed"
    return None


def _digests(directory: Path) -> dict[str, str]:
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file()}


def _wait_for(predicate, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def _up(out: Path, *args: str, umask: int | None = None) -> subprocess.Popen[str]:
    """`swarm up` on its default endpoint (no --listen): for a local run, its Unix socket."""
    return subprocess.Popen(swarm_cmd("up", str(EX1), "--out", str(out), "--quiet", "--no-gcs", *args), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=None if umask is None else (lambda: os.umask(umask)))


def test_a_second_swarm_up_on_a_running_runs_directory_is_refused_and_changes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "run"
    first = Swarm(out, str(EX1), "--mode", "realtime", "--duration", "12")
    try:
        _wait_for(lambda: (out / "swarm.json").exists() and (out / "secrets" / "users.txt").exists(), 60,
                  "the first run's secrets")
        fault = [*swarm_cmd("fault", "set", "--edge", "1-2", "--drop", "0.1", "--run-dir", str(out))]
        _wait_for(lambda: subprocess.run(fault, cwd=ROOT, capture_output=True, timeout=30).returncode == 0, 60,
                  "the proxy to take a runtime fault")
        _wait_for(lambda: (out / "proxy-faults.json").exists(), 10, "the saved runtime fault")
        before = _digests(out / "secrets")
        faults_before = (out / "proxy-faults.json").read_bytes()
        # Same --out, its own port and run id: on main this deleted the saved faults and rewrote every secret.
        second = subprocess.run(swarm_cmd("up", str(EX1), "--out", str(out), "--mode", "realtime", "--quiet",
                                          "--no-gcs", "--listen", f"tcp/127.0.0.1:{free_port()}"),
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert second.returncode == 2, second.stdout + second.stderr
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and f"pid {first.process.pid}" in lines[0] and "in use" in lines[0], second.stderr
        assert _digests(out / "secrets") == before
        assert (out / "proxy-faults.json").read_bytes() == faults_before
        first.wait(90)  # its processes still log in: the run completes (exit 0)
    finally:
        first.kill()
    # Once it has stopped, the directory is free again.
    again = _up(out, "--duration", "1")
    text, _ = again.communicate(timeout=90)
    assert again.returncode == 0, text


@pytest.mark.parametrize("how", ["owned by nobody", "writable by others"])
def test_a_runs_directory_that_is_not_private_is_refused(tmp_path: Path, how: str) -> None:
    out = tmp_path / "shared"
    out.mkdir()
    if how == "owned by nobody":
        if os.geteuid() != 0:
            pytest.skip("needs root to give a directory to nobody")
        os.chown(out, 65534, 65534)
    else:
        os.chmod(out, 0o777)  # on main: chmod'ed to 0700 and used, files planted meanwhile included
    up = _up(out, "--duration", "1")
    text, _ = up.communicate(timeout=60)
    assert up.returncode == 2, text
    assert len(text.strip().splitlines()) == 1, text
    assert ("belongs to another user" if how == "owned by nobody" else "can be written by others") in text
    assert list(out.iterdir()) == []  # nothing written: no secret for that user to read


def test_every_file_of_a_run_is_private_whatever_the_umask(tmp_path: Path) -> None:
    out = tmp_path / "run"
    up = _up(out, "--duration", "2", umask=0)
    text, _ = up.communicate(timeout=120)
    assert up.returncode == 0, text
    loose = [f"{p.relative_to(out)} {stat.S_IMODE(p.stat().st_mode):o}" for p in [out, *out.rglob("*")]
             if not p.is_socket() and stat.S_IMODE(p.stat().st_mode) & 0o077]
    assert loose == [], loose  # on main, with umask 0: log.csv, summary.json, the journal... 0666
    assert len(list((out / "secrets").rglob("*.json5"))) > 5


def _connect_unix_as_nobody(path: Path) -> subprocess.CompletedProcess[str]:
    probe = ("import socket, sys\ns = socket.socket(socket.AF_UNIX)\ntry:\n    s.connect(sys.argv[1])\n"
             "    print('connected')\nexcept OSError as e:\n    print(type(e).__name__, e.errno)\n")
    return subprocess.run(["runuser", "-u", NOBODY, "--", "/usr/bin/python3", "-c", probe, str(path)],
                          capture_output=True, text=True, timeout=30)


def test_a_local_runs_router_cannot_be_reached_by_another_user(tmp_path: Path) -> None:
    why = _can_switch_user()
    if why:
        pytest.skip(why)
    out = tmp_path / "run"
    up = _up(out, "--mode", "realtime", "--duration", "10")
    try:
        _wait_for(lambda: (out / "swarm.json").exists(), 60, "swarm.json")
        record = json.loads((out / "swarm.json").read_text())
        assert record["router"].startswith("unixsock-stream/"), record  # no TCP port at all
        path = Path(record["router"].split("/", 1)[1])
        _wait_for(path.exists, 30, "the router's socket")
        probe = _connect_unix_as_nobody(path)
        assert probe.stdout.strip() == "PermissionError 13", probe.stdout + probe.stderr
        status = subprocess.run(swarm_cmd("status", "--json", "--run-dir", str(out)), cwd=ROOT,
                                capture_output=True, text=True, timeout=30)
        assert status.returncode == 0 and json.loads(status.stdout)["run"] == record["run"], status.stderr
        text, _ = up.communicate(timeout=90)
        assert up.returncode == 0, text
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()


def _hold_connections(port: int, count: int, stop: threading.Event, opened: list[int]) -> None:
    """Keep ``count`` TCP connections to ``port`` open without a handshake, reopening any the router closes."""
    held: list[socket.socket] = []
    try:
        while not stop.is_set():
            held, new = refill_held(held, ("127.0.0.1", port), count)
            opened[0] += new
            stop.wait(0.2)
    finally:
        for connection in held:
            connection.close()


def test_a_tcp_router_lets_its_sessions_in_while_connections_are_held_open(tmp_path: Path) -> None:
    swarm = Swarm(tmp_path / "run", str(EX1), "--mode", "realtime", "--duration", "40")
    stop, opened = threading.Event(), [0]
    holder = threading.Thread(target=_hold_connections, args=(swarm.port, 2000, stop, opened), daemon=True)
    try:
        swarm.wait_until(lambda s: len(s.get("agents", [])) == 3, 60, "the swarm's status")
        holder.start()  # no login needed for a TCP connection: on main no new session got in
        _wait_for(lambda: opened[0] >= 2000, 60, "2000 connections held")
        outcomes = []
        for _ in range(3):  # `swarm status` as a user types it: its default 3 s timeout
            status = subprocess.run(swarm_cmd("status", "--json", "--run-dir", str(swarm.out)), cwd=ROOT,
                                    capture_output=True, text=True, timeout=60)
            outcomes.append(status.returncode == 0 or status.stderr[-300:])
        assert outcomes == [True, True, True], (opened, outcomes)
    finally:
        stop.set()
        holder.join(timeout=30)
        swarm.kill()
