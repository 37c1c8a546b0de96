"""The chaos bench's attacks from a shared host (issue 19, items 7, 8, 9), one sender each, as ``bench.attacks``.

  router-hold      2000 TCP connections to the router held open without a handshake (no login needed; those the
                   router closes are opened again) for the attack's 5 s, while `swarm status` is asked 3 times
                   with its default 3 s timeout; reports how many answered (a run with ``--listen tcp/...``; a
                   local run's router is a Unix socket in its private directory: no other user can connect).
  login-flood      follower 1's own login (a stolen one) sends node 1's estimates back at ~3000/s for 5 s, with
                   sequence numbers far ahead and with a newer incarnation (a fake restart); node 1 must be
                   heard again within seconds of the end (``agents.runtime.RealtimeOrder``; the excess is
                   dropped unread: ``rate``).
  replay-displace  right behind each delivery on rx/2/1 an older one is published again: refused by the access
                   control (only the proxy may deliver) in a secure run; in an insecure one, what the follower's
                   validation before its latest-value slot buys.
  shared-out       a second `swarm up` on the running swarm's ``--out``: it must be refused in one line, and the
                   running swarm's secrets and saved faults must not change.
"""

from __future__ import annotations

import contextlib
import hashlib
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack

from agents import wire
from agents.bus import Bus
from agents.kinds import Mode
from bench.attacks import ATTACK_S, Sender, Target, _session
from sim.cli.process import free_port
from sim.cli.rundir import unix_socket_path

ROOT = Path(__file__).resolve().parents[1]
HELD_CONNECTIONS = 2000


def _swarm(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout_s)


def refill_held(held: list[socket.socket], address: tuple[str, int], count: int) -> tuple[list[socket.socket], int]:
    """The TCP connections of ``held`` the far side has not closed, topped up to ``count`` new ones (no handshake
    sent on any: a held-open, half-done connection); returns them and how many were opened."""
    alive = []
    for connection in held:
        try:
            closed = connection.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
        except BlockingIOError:
            closed = False
        except OSError:
            closed = True
        if closed:
            connection.close()
        else:
            alive.append(connection)
    opened = 0
    while len(alive) < count:
        try:
            alive.append(socket.create_connection(address, timeout=2))
            opened += 1
        except OSError:
            break
    return alive, opened


def router_hold(target: Target, stop: threading.Event) -> dict[str, Any]:
    if unix_socket_path(target.endpoint) is not None:
        return {"skipped": "the router is a Unix socket in the run's private directory"}
    host, port = target.endpoint.split("/", 1)[1].rsplit(":", 1)
    held: list[socket.socket] = []
    opened = 0
    answered: list[bool] = []

    def ask() -> None:
        for _ in range(3):
            answered.append(_swarm("status", "--json", "--run-dir", str(target.out)).returncode == 0)

    asker = threading.Thread(target=ask, daemon=True)
    end = time.monotonic() + ATTACK_S
    try:
        while time.monotonic() < end or asker.is_alive():
            held, new = refill_held(held, (host, int(port)), HELD_CONNECTIONS)
            opened += new
            if not asker.is_alive() and not answered:
                asker.start()
            stop.wait(0.2)
    finally:
        for connection in held:
            connection.close()
    return {"opened": opened, "status_answered": f"{sum(answered)} of {len(answered)}"}


def login_flood(target: Target, stop: threading.Event) -> dict[str, Any]:
    heard: list[float] = []
    genuine: list[bytes] = []
    with _session(target) as attacker, _session(target) as listener:
        listener.subscribe(f"{target.root}/rx/2/1", lambda _k, _p: heard.append(time.monotonic()))
        attacker.subscribe(f"{target.root}/tx/1", lambda _k, p: genuine.append(p))
        deadline = time.monotonic() + 5.0
        while len(genuine) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        sent, end = 0, time.monotonic() + ATTACK_S
        while genuine and time.monotonic() < end and not stop.is_set():
            obj = msgpack.unpackb(genuine[-1], raw=False)
            for jump in (1, 10, 100, 1000, 10**4, 10**5):
                attacker.put(f"{target.root}/tx/1", msgpack.packb(wire.with_checksum({**obj, "seq": obj["seq"] + jump}),
                                                                  use_bin_type=True))
                attacker.put(f"{target.root}/tx/1", msgpack.packb(wire.with_checksum(
                    {**obj, "inc": (time.time_ns() // 1000) * 100, "seq": jump}), use_bin_type=True))
                sent += 2
            time.sleep(0.004)
        flood_end = time.monotonic()
        time.sleep(8.0)
    back = [t - flood_end for t in heard if t > flood_end + 0.1]
    return {"sent": sent, "rate_hz": round(sent / ATTACK_S), "node1_heard_again_after_s":
            round(back[0], 2) if back else None, "node1_deliveries_in_8_s_after": len(back)}


def replay_displace(target: Target, stop: threading.Event) -> dict[str, Any]:
    arrivals: queue.Queue[bytes] = queue.Queue()
    replays = 0
    with Bus(target.endpoint) if not target.secure else _session(target) as listener, _session(target) as attacker:
        listener.subscribe(f"{target.root}/rx/2/1", lambda _k, p: arrivals.put(p))
        old: list[bytes] = []
        seen: set[bytes] = set()
        end = time.monotonic() + ATTACK_S
        while time.monotonic() < end and not stop.is_set():
            try:
                payload = arrivals.get(timeout=0.5)
            except queue.Empty:
                continue
            digest = hashlib.blake2b(payload, digest_size=8).digest()
            if digest in seen:
                continue  # our own replay coming back
            seen.add(digest)
            old.append(payload)
            if len(old) > 10:
                attacker.put(f"{target.root}/rx/2/1", old[-10])
                replays += 1
    return {"replays": replays}


def _digests(target: Target) -> str:
    """The run's credentials and keys, and its saved faults (not the bridges' signing timestamps: they move)."""
    digest = hashlib.sha256()
    for path in sorted((target.out / "secrets").rglob("*")):
        if path.is_file() and path.suffix != ".timestamp":
            digest.update(path.read_bytes())
    with contextlib.suppress(OSError):
        digest.update((target.out / "proxy-faults.json").read_bytes())
    return digest.hexdigest()


def shared_out(target: Target, stop: threading.Event) -> dict[str, Any]:
    before = _digests(target)
    second = _swarm("up", "ex2", "--mode", Mode.REALTIME, "--out", str(target.out), "--quiet", "--no-gcs",
                    "--listen", f"tcp/127.0.0.1:{free_port()}", "--duration", "5", timeout_s=120)
    lines = second.stderr.strip().splitlines()
    return {"second_exit": second.returncode, "second_said": lines[-1][-160:] if lines else "",
            "secrets_unchanged": _digests(target) == before}


HOST_ATTACKS: dict[str, tuple[Sender, bool]] = {
    "router-hold": (router_hold, False),
    "login-flood": (login_flood, False),
    "replay-displace": (replay_displace, True),
    "shared-out": (shared_out, False),
}
"""name -> (sender, also run ``--insecure``), as ``bench.attacks.ATTACKS``."""
