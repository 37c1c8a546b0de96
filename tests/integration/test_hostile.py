"""Hostile traffic on a running swarm's keys: nothing crashes, everything is counted, results are unaffected.

The second line of defence: the wire's validation, tested on a swarm without logins and access control
(`swarm up --insecure`), where anyone may publish anything. A default swarm refuses all of this traffic at the
router already (tests/integration/test_secure_swarm.py).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agents import wire
from agents.bus import Bus
from agents.scenario import load_scenario
from sim.world.reference import run_reference
from tests.integration.swarm_helpers import ROOT, Swarm, read_log

pytestmark = pytest.mark.slow
EX1 = ROOT / "deploy" / "scenarios" / "ex1.toml"


def _arr(a: np.ndarray) -> list:
    return [list(a.shape), np.ascontiguousarray(a, dtype="<f8").tobytes()]


def _estimate(src: int, seq: int, xi=None, S=None, D=None, version: int = 1) -> bytes:  # type: ignore[no-untyped-def]
    return msgpack.packb(wire.with_checksum({  # a forger makes its own CRC (no secret)
        "v": version, "k": "est", "src": src, "inc": 1, "seq": seq, "tick": 0, "t": 0.0,
        "xi": _arr(np.zeros(3) if xi is None else xi), "S": _arr(np.zeros((3, 3)) if S is None else S),
        "D": _arr(np.zeros(3) if D is None else D),
    }), use_bin_type=True)


def _attack(endpoint: str, root: str, stop: threading.Event, sent: dict[str, int]) -> None:
    rng = np.random.default_rng(0)
    with Bus(endpoint) as bus:
        captured: list[bytes] = []
        def capture(_key: str, payload: bytes) -> None:
            if len(captured) < 3 and msgpack.unpackb(payload).get("k") == "est":
                captured.append(payload)

        bus.subscribe(f"{root}/tx/1", capture)
        payloads = {
            "random": lambda: rng.bytes(int(rng.integers(1, 400))),
            "version": lambda: _estimate(2, 10**9, version=7),
            "shape": lambda: _estimate(2, 10**9, xi=np.zeros(5)),
            "nan": lambda: _estimate(2, 10**9, xi=np.array([np.nan, 0.0, 0.0])),
            "forged_source": lambda: _estimate(3, 10**9),
            "oversized": lambda: b"\x00" * 200_000,
        }
        while not stop.is_set():
            for name, make in payloads.items():
                bus.put(f"{root}/tx/2", make())
                sent[name] = sent.get(name, 0) + 1
            if captured:
                bus.put(f"{root}/tx/1", captured[0])  # a replayed (stale) sequence number
                sent["replay"] = sent.get("replay", 0) + 1
            bus.put(f"{root}/rx/2/1", rng.bytes(64))  # rx of a lockstep follower: not from the proxy
            bus.put(f"{root}/rx/3/clock", rng.bytes(32))  # a garbage clock
            bus.put(f"{root}/rx/3/clock", msgpack.packb({"v": 1, "k": "clock", "tick": 10**6}))  # a forged jump
            bus.put(f"{root}/rx/3/clock", msgpack.packb({"v": 1, "k": "clock", "tick": 5}))  # in range, blind
            bus.put(f"{root}/status/1", rng.bytes(50))
            # Right shapes, garbage scalars: accepted, it would have failed the recorder's results at the end.
            bus.put(f"{root}/status/1", msgpack.packb({
                "v": 1, "k": "status", "agent": 1, "t": 0.5, "x": [0.0] * 3, "xi": [0.0] * 3, "S": [0.0] * 9,
                "D": [0.0] * 3, "u": [0.0], "source": "mpc", "solve_ms": "fast", "sliding": 0.0, "feasible": True,
                "cS": 1.0, "cD": 1.0, "weights": {"0-1": "heavy"},
            }))
            sent["status_scalars"] = sent.get("status_scalars", 0) + 1
            time.sleep(0.01)


def test_hostile_traffic_is_rejected_counted_and_harmless(tmp_path: Path) -> None:
    out = tmp_path / "run"
    swarm = Swarm(out, str(EX1), "--mode", "lockstep", "--insecure")
    stop, sent = threading.Event(), {}
    attacker = threading.Thread(target=_attack, args=(swarm.endpoint, f"swarm/{swarm.run_id}", stop, sent))
    time.sleep(1.5)  # the proxy (the router) must be up before the attacker connects
    attacker.start()
    try:
        swarm.wait(180)
    finally:
        stop.set()
        attacker.join(timeout=10)
        swarm.kill()
    assert sum(sent.values()) > 100 and sent.get("replay", 0) > 0
    summary = json.loads((out / "summary.json").read_text())
    assert all(a["restarts"] == 0 for a in summary["agents"])
    rejected = summary["messages"]["rejected_by_proxy"]
    for reason in ("malformed", "version", "shape", "non_finite", "source", "stale", "oversized"):
        assert rejected.get(reason, 0) > 0, (reason, rejected)
    assert summary["messages"]["rejected_by_recorder"].get("shape", 0) > 0  # the garbage scalars, refused
    by_followers = summary["messages"]["rejected_by_followers"]
    assert by_followers.get("unexpected", 0) > 0 and by_followers.get("malformed", 0) > 0
    assert by_followers.get("range", 0) > 0  # the forged clock jump: beyond the run's last tick
    assert by_followers.get("source", 0) > 0  # the blind clock: not an answer to the follower's join
    # Results unaffected: the run still equals the reference to 1e-9.
    scenario = load_scenario(EX1)
    reference = run_reference(scenario)
    reference.log.write(tmp_path / "ref", scenario.timing.duration_s)
    a, b = read_log(out / "log.csv"), read_log(tmp_path / "ref" / "log.csv")
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        for key in ("formation_error", "leader_state_error", "u_0", "x_0"):
            assert abs(float(ra[key]) - float(rb[key])) < 1e-9
