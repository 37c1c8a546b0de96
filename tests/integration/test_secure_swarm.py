"""A default `swarm up` is secure: the attacks a local process could make on a swarm are refused, harmlessly.

Each test runs a real swarm (Example 1 in lockstep, ~10 s; Example 2 with one MAVLink vehicle in lockstep,
~13 s) and attacks it while it runs. The Zenoh attacker is stronger than an anonymous local process (which
cannot even connect): it holds follower 1's own credentials, read from the run directory, as a compromised
node would. Every forgery carries a marker, and a listener session (any identity may read) must never see one
while it sees the swarm's own traffic; the run must equal the reference as without the attacker.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from agents.bus import CONFIG_ENV, Bus
from bench.attacks import STRANGER_SYSTEM, flag_value, process_argv, stranger_commands
from tests.integration.swarm_helpers import ROOT, Swarm, read_log, swarm_cmd
from tests.integration.test_swarm import EX1, _max_differences, _reference_rows

pytestmark = pytest.mark.slow
EX2_ONE = ROOT / "deploy" / "scenarios" / "ex2_one.toml"
MARK = b"FORGED-BY-THE-ATTACKER"


@pytest.fixture(autouse=True)
def _no_inherited_credentials(monkeypatch: pytest.MonkeyPatch) -> None:
    # The attacker and the listener use exactly the credentials a test gives them, nothing from the environment.
    for name in list(os.environ):
        if name.startswith(CONFIG_ENV):
            monkeypatch.delenv(name)


def _wait_for(path: Path, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def _connect(endpoint: str, credentials: Path | None, timeout_s: float = 20.0) -> Bus:
    return Bus(endpoint, connect_timeout_s=timeout_s, config_file=credentials)


def _zenoh_attack(swarm: Swarm, stop: threading.Event, report: dict[str, object]) -> None:
    """Every Zenoh attack, repeated until ``stop``, from a session logged in as follower 1."""
    root = f"swarm/{swarm.run_id}"
    clients = swarm.out / "secrets" / "clients"
    _wait_for(clients / "node1.json5")
    with _connect(swarm.endpoint, clients / "node1.json5") as bus:
        session = bus.session
        # Impersonate the proxy's and the launcher's queryables: a query must never reach these.
        session.declare_queryable(f"{root}/proxy/faults", lambda q: q.reply(f"{root}/proxy/faults", MARK))
        session.declare_queryable(f"{root}/launcher/epoch", lambda q: q.reply(f"{root}/launcher/epoch", MARK))
        session.liveliness().declare_token(f"{root}/alive/2")  # another node's liveliness
        forged_keys = [
            f"{root}/*/1", f"{root}/*/1/0", "**", f"{root}/**",  # wildcards covering other nodes' keys
            f"{root}/tx/2", f"{root}/tx/0", f"{root}/status/2",  # other nodes' estimates and statuses
            f"{root}/status/proxy", f"{root}/status/*", f"{root}/proxy/events",  # the proxy's status and events
            f"{root}/rx/0/clock", f"{root}/rx/2/clock", f"{root}/rx/2/1",  # clocks and deliveries
            f"{root}/launcher/epoch",  # the realtime epoch
        ]
        cut = json.dumps({"op": "set", "edge": "all", "cut_s": 1000.0}).encode()
        rounds, replies = 0, 0
        while not stop.is_set():
            for key in forged_keys:
                bus.put(key, MARK + key.encode())
            # Refused: the proxy never answers (only the attacker's own queryable does, inside its own session).
            replies += sum(MARK not in p for _, p in bus.query(f"{root}/proxy/faults", cut, timeout_s=0.2))
            rounds += 1
            time.sleep(0.05)
        report.update(rounds=rounds, fault_replies=replies)


@contextlib.contextmanager
def _listener(swarm: Swarm) -> Iterator[dict[str, list[bytes]]]:
    """A session logged in as the recorder, receiving everything under the run's keys: {key: payloads}."""
    received: dict[str, list[bytes]] = {}
    _wait_for(swarm.out / "secrets" / "clients" / "recorder.json5")
    with _connect(swarm.endpoint, swarm.out / "secrets" / "clients" / "recorder.json5") as bus:
        bus.subscribe(f"swarm/{swarm.run_id}/**", lambda key, p: received.setdefault(key, []).append(p))
        yield received


def test_a_default_swarm_refuses_forged_traffic_and_its_results_are_unaffected(tmp_path: Path) -> None:
    swarm = Swarm(tmp_path / "run", str(EX1), "--mode", "lockstep", "--duration", "4")
    stop, report = threading.Event(), {}
    attacker = threading.Thread(target=_zenoh_attack, args=(swarm, stop, report), daemon=True)
    try:
        with _listener(swarm) as received:
            attacker.start()
            # No login, no session: the raw anonymous query that used to cut a link cannot even be made.
            with pytest.raises(ConnectionError):
                _connect(swarm.endpoint, None, timeout_s=1.0)
            record = swarm.wait_until(lambda s: s["processes"]["proxy"]["pid"], 60, "the swarm's status")
            assert record["run"] == swarm.run_id  # `swarm status` found the run's admin login by itself
            # `swarm fault` with nothing but the run's directory: run id, router and admin login from swarm.json.
            listed = subprocess.run(swarm_cmd("fault", "list", "--json", "--run-dir", str(swarm.out)), cwd=ROOT,
                                    capture_output=True, text=True, timeout=30)
            assert listed.returncode == 0 and json.loads(listed.stdout)["ok"], listed.stderr
            swarm.wait(120)
            stop.set()
            attacker.join(timeout=10)
    finally:
        stop.set()
        swarm.kill()
    assert report.get("rounds", 0) > 10 and report["fault_replies"] == 0, report
    forged = {key for key, payloads in received.items() if any(MARK in p for p in payloads)}
    assert forged == set()
    assert any(key.endswith("/tx/1") for key in received)  # the listener heard the swarm: a refusal is the ACL
    out = tmp_path / "run"
    distributed = read_log(out / "log.csv")
    reference = _reference_rows(EX1, 4.0, tmp_path / "ref")
    assert max(_max_differences(distributed, reference).values()) < 1e-9  # as without an attacker
    summary = json.loads((out / "summary.json").read_text())
    assert summary["fault_events"] == [] and all(a["restarts"] == 0 for a in summary["agents"])
    assert summary["messages"]["rejected_by_proxy"] == {} and summary["messages"]["rejected_by_followers"] == {}
    for path in [out / "secrets", *(out / "secrets").rglob("*")]:
        assert path.stat().st_mode & 0o077 == 0, path  # owner only


def _mavlink_attack(vehicle_port: int, bridge_port: int, stop: threading.Event, sent: dict[str, int]) -> None:
    """Unsigned MAVLink 2 from an unknown system to the vehicle (disarm, arm, take off to 45 m, land), and
    unsigned LOCAL_POSITION_NED posing as the vehicle to the follower's bridge (45 m up, moving fast)."""
    from pymavlink.dialects.v20 import common as mavlink2

    stranger = mavlink2.MAVLink(None, srcSystem=STRANGER_SYSTEM, srcComponent=190)
    as_vehicle = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    commands = stranger_commands()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        while not stop.is_set():
            for command, params in commands:
                msg = stranger.command_long_encode(1, 1, command, 0, *params)
                sock.sendto(msg.pack(stranger), ("127.0.0.1", vehicle_port))
                sent["commands"] = sent.get("commands", 0) + 1
            spoof = as_vehicle.local_position_ned_encode(int(time.monotonic() * 1000) & 0xFFFFFFFF,
                                                         0.0, 0.0, -45.0, 10.0, 0.0, -10.0)
            sock.sendto(spoof.pack(as_vehicle), ("127.0.0.1", bridge_port))
            sent["telemetry"] = sent.get("telemetry", 0) + 1
            time.sleep(0.02)


def test_mavlink_from_anyone_but_the_follower_and_its_vehicle_is_ignored(tmp_path: Path) -> None:
    # Example 2 with one follower flying its simulated vehicle; the run signs MAVLink 2 between the two. Without
    # signing, the forced disarm or the 45 m take-off would take the vehicle away and the spoofed position would
    # be the state the MPC sees: either breaks the agreement with the reference below.
    swarm = Swarm(tmp_path / "run", str(EX2_ONE), "--mode", "lockstep", "--duration", "4")
    stop, sent = threading.Event(), {}
    try:
        status = swarm.wait_until(lambda s: s["processes"]["vehicle1"]["pid"] and s["processes"]["follower1"]["pid"],
                                  60, "the vehicle and the follower")
        vehicle = process_argv(status["processes"]["vehicle1"]["pid"])
        follower = process_argv(status["processes"]["follower1"]["pid"])
        assert "--signing-key" in vehicle
        assert flag_value(vehicle, "--signing-key") == flag_value(follower, "--signing-key")
        bridge_port = int(flag_value(follower, "--vehicle").rsplit(":", 1)[1])
        attacker = threading.Thread(target=_mavlink_attack, daemon=True,
                                    args=(int(flag_value(vehicle, "--api-local-port")), bridge_port, stop, sent))
        attacker.start()
        swarm.wait(120)
    finally:
        stop.set()
        swarm.kill()
    assert sent.get("commands", 0) > 20 and sent.get("telemetry", 0) > 5, sent
    out = tmp_path / "run"
    counters = json.loads((out / "vehicle1.json").read_text())["counters"]
    assert counters.get("unsigned_rejected", 0) > 0, counters
    # Tolerances as for Example 2 through MAVLink vehicles in test_swarm.py (float32 telemetry): 1e-3, inputs 5e-2.
    worst = _max_differences(read_log(out / "log.csv"), _reference_rows(EX2_ONE, 4.0, tmp_path / "ref"))
    for key, value in worst.items():
        assert value < (5e-2 if key.startswith("u_") else 1e-3), (key, value)


def _anonymous(endpoint: str, deadline: float) -> Bus:
    """An anonymous session on the swarm's router, retried until ``deadline`` (the router may not be up yet)."""
    while True:
        try:
            return _connect(endpoint, None, timeout_s=1.0)
        except ConnectionError:
            assert time.monotonic() < deadline, "no anonymous session within 30 s"


def test_insecure_turns_it_all_off(tmp_path: Path) -> None:
    # `--insecure` (debugging): no credentials written, an anonymous session joins and reads and writes freely.
    swarm = Swarm(tmp_path / "run", str(EX1), "--mode", "lockstep", "--duration", "2", "--insecure")
    heard: list[tuple[str, bytes]] = []
    try:
        deadline = time.monotonic() + 30
        # Two sessions: what the writer puts reaches the listener only through the router, which must let it by.
        with _anonymous(swarm.endpoint, deadline) as listener, _anonymous(swarm.endpoint, deadline) as writer:
            listener.subscribe(f"swarm/{swarm.run_id}/tx/*", lambda key, payload: heard.append((key, payload)))
            time.sleep(0.5)
            writer.put(f"swarm/{swarm.run_id}/tx/9", MARK)  # accepted by the router (the proxy drops it: no node 9)
            output = swarm.wait(120)
    finally:
        swarm.kill()
    assert "INSECURE" in output
    assert (f"swarm/{swarm.run_id}/tx/9", MARK) in heard, "the anonymous put did not arrive"
    assert any(key != f"swarm/{swarm.run_id}/tx/9" for key, _ in heard), "the anonymous reader saw no swarm traffic"
    assert not (tmp_path / "run" / "secrets").exists()
    assert json.loads((tmp_path / "run" / "swarm.json").read_text())["secure"] is False
