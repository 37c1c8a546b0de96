"""A stolen login's flood and a replayed delivery do not silence a node (issue 19, item 8), with real processes.

Example 1 in realtime (in-process plants, 3 followers; node 1 feeds followers 2 and 3).

- Flood: an attacker logged in as node 1 (its credentials read from the run directory, as a compromised node
  would) sends node 1's own estimates back at ~3000/s for 4 s, with sequence numbers far ahead and with a
  newer incarnation (a fake restart). On main the first kind pushed node 1's remembered order so far ahead,
  and the second made its incarnation old, that its genuine estimates were refused as stale for the rest of
  the run. Now a realtime order follows time (``agents.runtime.RealtimeOrder``) and a remembered order that
  nothing advances gives way: follower 2 hears node 1 again within seconds of the flood's end; the excess is
  dropped unread by the proxy (``rate``).
- Replay (``--insecure``, where anyone may publish deliveries): right after each genuine delivery on
  rx/2/1 an older one is published again. On main it took the latest-value slot before it was validated, and
  being stale, the genuine one was lost: follower 2 heard nothing from node 1 ("NO ESTIMATE"). Now a delivery
  is validated before it may take the slot.
"""

from __future__ import annotations

import json
import queue
import time
from pathlib import Path

import msgpack
import pytest

from agents import wire
from agents.bus import Bus
from tests.integration.swarm_helpers import ROOT, Swarm

pytestmark = pytest.mark.slow
EX1 = ROOT / "deploy" / "scenarios" / "ex1.toml"
FLOOD_S = 4.0


def _wait_for(predicate, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def _seq(delivery: bytes) -> tuple[int, int]:
    inner = msgpack.unpackb(msgpack.unpackb(delivery, raw=False)["est"], raw=False)
    return inner["inc"], inner["seq"]


def test_a_flood_with_a_stolen_login_does_not_silence_the_node_once_it_stops(tmp_path: Path) -> None:
    swarm = Swarm(tmp_path / "run", str(EX1), "--mode", "realtime", "--duration", "26")
    clients = swarm.out / "secrets" / "clients"
    root = f"swarm/{swarm.run_id}"
    try:
        swarm.wait_until(lambda s: len(s["agents"]) == 3 and all(a.get("t_s", 0) >= 3 for a in s["agents"]), 90,
                         "every follower at t = 3 s")
        heard: list[float] = []
        genuine: list[bytes] = []
        with Bus(swarm.endpoint, config_file=clients / "node2.json5") as listener, \
                Bus(swarm.endpoint, config_file=clients / "node1.json5") as attacker:
            listener.subscribe(f"{root}/rx/2/1", lambda _k, _p: heard.append(time.monotonic()))
            attacker.subscribe(f"{root}/tx/1", lambda _k, p: genuine.append(p))
            _wait_for(lambda: len(genuine) > 5, 10, "node 1's estimates")
            sent, end = 0, time.monotonic() + FLOOD_S
            while time.monotonic() < end:
                obj = msgpack.unpackb(genuine[-1], raw=False)
                for jump in (1, 10, 100, 1000, 10**4, 10**5):
                    # A CRC is no secret: the forger makes its own (wire.with_checksum).
                    attacker.put(f"{root}/tx/1", msgpack.packb(wire.with_checksum({**obj, "seq": obj["seq"] + jump}),
                                                               use_bin_type=True))
                    restart = (time.time_ns() // 1000) * 100  # a newer incarnation: a fake restart of node 1
                    attacker.put(f"{root}/tx/1", msgpack.packb(wire.with_checksum({**obj, "inc": restart, "seq": jump}),
                                                               use_bin_type=True))
                    sent += 2
                time.sleep(0.004)  # ~3000 messages/s
            flood_end = time.monotonic()
            time.sleep(8.0)
        after = [t for t in heard if t > flood_end + 3.5]  # 2 s of slack, then node 1 at 50 Hz again
        assert sent > 1500
        assert len(after) > 40, f"{len(after)} deliveries of node 1 to follower 2 in the 4.5 s from 3.5 s after " \
                                 f"the flood (on main: none, its genuine estimates refused as stale)"
        swarm.wait(60)
        summary = json.loads((swarm.out / "summary.json").read_text())
        assert summary["messages"]["rejected_by_proxy"].get("rate", 0) > 1000, summary["messages"]
    finally:
        swarm.kill()


def test_a_replayed_delivery_does_not_displace_a_genuine_one(tmp_path: Path) -> None:
    swarm = Swarm(tmp_path / "run", str(EX1), "--mode", "realtime", "--duration", "16", "--insecure")
    root = f"swarm/{swarm.run_id}"
    try:
        swarm.wait_until(lambda s: len(s["agents"]) == 3 and all(a.get("t_s", 0) >= 2 for a in s["agents"]), 90,
                         "every follower at t = 2 s")
        arrivals: queue.Queue[bytes] = queue.Queue()
        replays = 0
        with Bus(swarm.endpoint) as listener, Bus(swarm.endpoint) as attacker:
            listener.subscribe(f"{root}/rx/2/1", lambda _k, p: arrivals.put(p))
            old: list[bytes] = []
            seen: set[tuple[int, int]] = set()
            end = time.monotonic() + 6.0
            while time.monotonic() < end:
                try:
                    payload = arrivals.get(timeout=0.5)
                except queue.Empty:
                    continue
                if _seq(payload) in seen:
                    continue  # our own replay coming back
                seen.add(_seq(payload))
                old.append(payload)
                if len(old) > 10:
                    attacker.put(f"{root}/rx/2/1", old[-10])  # right behind the genuine one: 10 ticks old
                    replays += 1
        assert replays > 100
        swarm.process.communicate(timeout=60)  # its exit status is not the point here (a loaded machine: rows late)
        log = (swarm.out / "logs" / "follower2.log").read_text()
        assert "NO ESTIMATE" not in log, log[-2000:]
        per = json.loads((swarm.out / "summary.json").read_text())["messages"]["per_follower"]
        accepted = {i: per[i]["received"] - sum(per[i]["rejected"].values()) for i in ("2", "3")}
        assert per["2"]["rejected"].get("stale", 0) > 100, per
        # Follower 3 hears node 1 unattacked: follower 2 must have taken as many of node 1's genuine estimates
        # (on main ~300 fewer: the replay behind each took the slot first).
        assert accepted["2"] >= accepted["3"] - 25, (accepted, per)
    finally:
        swarm.kill()
