"""deploy/zenoh/router-acl.json5 and `swarm acl SCENARIO` enforced by a real Zenoh router: logins, and what each
role or node may publish (default deny)."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from agents.bus import CONFIG_ENV, Bus
from sim.cli.acl import main as acl_main
from tests.integration.swarm_helpers import ROOT, Swarm, free_tcp_port, read_log
from tests.integration.test_swarm import EX1, _max_differences, _reference_rows

pytestmark = pytest.mark.slow

PASSWORDS = {"proxy": "proxy-secret", "agent": "agent-secret", "ground": "ground-secret"}


def _credentials(tmp: Path, user: str, password: str) -> Path:
    path = tmp / f"{user}-{password}.json5"
    path.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}))
    return path


@contextlib.contextmanager
def _router(config: Path) -> Iterator[str]:
    """A router process serving ``config`` (SWARM_ZENOH_CONFIG) on a free loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    code = (f"import sys, signal; sys.path.insert(0, {str(ROOT)!r}); from agents.bus import Bus; "
            f"b = Bus({endpoint!r}, router=True); print('up', flush=True); signal.sigwait({{signal.SIGTERM}})")
    router = subprocess.Popen([sys.executable, "-c", code], env={**_env(), CONFIG_ENV: str(config)},
                              stdout=subprocess.PIPE, text=True)
    assert router.stdout is not None and router.stdout.readline().strip() == "up"
    try:
        yield endpoint
    finally:
        router.terminate()
        router.wait(timeout=10)


@pytest.fixture
def acl_router(tmp_path: Path) -> Iterator[str]:
    """The shipped ACL config, its dictionary file moved to tmp, served by a router process on a free port."""
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{user}:{password}\n" for user, password in PASSWORDS.items()))
    shipped = (ROOT / "deploy" / "zenoh" / "router-acl.json5").read_text()
    assert "/etc/ado-swarm/zenoh-users.txt" in shipped
    config = tmp_path / "router-acl.json5"
    config.write_text(shipped.replace("/etc/ado-swarm/zenoh-users.txt", str(users)))
    with _router(config) as endpoint:
        yield endpoint


@pytest.fixture
def node_acl(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """`swarm acl ex1` (one identity per node) served by a router; yields (endpoint, clients directory)."""
    out = tmp_path / "acl"
    assert acl_main(["ex1", "--out", str(out)]) == 0
    with _router(out / "router-acl.json5") as endpoint:
        yield endpoint, out / "clients"


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith(CONFIG_ENV)}


def _bus(endpoint: str, tmp: Path, user: str, password: str, monkeypatch: pytest.MonkeyPatch) -> Bus:
    monkeypatch.setenv(CONFIG_ENV, str(_credentials(tmp, user, password)))
    return Bus(endpoint, connect_timeout_s=2.0)


def test_a_session_without_the_right_password_cannot_connect(acl_router: str, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConnectionError, match=CONFIG_ENV):  # the error points at where the credentials come from
        _bus(acl_router, tmp_path, "agent", "wrong", monkeypatch)
    monkeypatch.delenv(CONFIG_ENV)
    with pytest.raises(ConnectionError, match=CONFIG_ENV):
        Bus(acl_router, connect_timeout_s=2.0)  # no credentials at all
    _bus(acl_router, tmp_path, "agent", PASSWORDS["agent"], monkeypatch).close()


def test_each_role_may_publish_only_its_own_keys(acl_router: str, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    # A follower's credentials cannot forge a delivery or the launcher's epoch; the proxy's cannot forge an
    # estimate. What is allowed arrives (so a denial is the ACL, not a dead link).
    received: dict[str, list[bytes]] = {}
    arrived = threading.Event()

    def on_sample(key: str, payload: bytes) -> None:
        received.setdefault(key.split("/", 2)[2], []).append(payload)
        arrived.set()

    listener = _bus(acl_router, tmp_path, "ground", PASSWORDS["ground"], monkeypatch)
    agent = _bus(acl_router, tmp_path, "agent", PASSWORDS["agent"], monkeypatch)
    proxy = _bus(acl_router, tmp_path, "proxy", PASSWORDS["proxy"], monkeypatch)
    try:
        listener.subscribe("swarm/acl/**", on_sample)
        time.sleep(1.0)  # the first samples after declaring can be lost
        for _ in range(3):
            agent.put("swarm/acl/tx/1", b"estimate from the agent")
            agent.put("swarm/acl/rx/2/1", b"delivery forged by the agent")
            agent.put("swarm/acl/launcher/epoch", b"epoch forged by the agent")
            proxy.put("swarm/acl/rx/2/1", b"delivery from the proxy")
            proxy.put("swarm/acl/tx/3", b"estimate forged by the proxy")
            listener.put("swarm/acl/launcher/epoch", b"epoch from the ground")
            time.sleep(0.3)
        assert arrived.wait(5.0)
        time.sleep(0.5)
    finally:
        for bus in (listener, agent, proxy):
            bus.close()
    payloads = {key: {p.decode() for p in values} for key, values in received.items()}
    assert payloads == {
        "tx/1": {"estimate from the agent"},
        "rx/2/1": {"delivery from the proxy"},
        "launcher/epoch": {"epoch from the ground"},
    }


def test_a_swarm_runs_through_the_acl_router_with_one_login_per_role(acl_router: str, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    # `swarm up --router` gives each child the credentials of its role (SWARM_ZENOH_CONFIG_<ROLE>): everything
    # the swarm legitimately sends passes the ACL, so the run equals the reference as without it.
    for role, password in PASSWORDS.items():
        monkeypatch.setenv(f"{CONFIG_ENV}_{role.upper()}", str(_credentials(tmp_path, role, password)))
    _assert_ex1_swarm_equals_the_reference(acl_router, tmp_path)


def _assert_ex1_swarm_equals_the_reference(endpoint: str, tmp_path: Path) -> None:
    """A 4 s Example 1 lockstep swarm through the router at ``endpoint`` equals the reference (within 1e-9, as
    without a router in between), and the proxy refused nothing it was sent."""
    Swarm(tmp_path / "run", str(EX1), "--mode", "lockstep", "--duration", "4", "--router", endpoint).wait(120)
    distributed = read_log(tmp_path / "run" / "log.csv")
    reference = _reference_rows(EX1, 4.0, tmp_path / "ref")
    assert max(_max_differences(distributed, reference).values()) < 1e-9
    messages = json.loads((tmp_path / "run" / "summary.json").read_text())["messages"]
    assert messages["delivered"] > 0 and messages["rejected_by_proxy"] == {}


def _node_bus(endpoint: str, clients: Path, user: str, monkeypatch: pytest.MonkeyPatch) -> Bus:
    monkeypatch.setenv(CONFIG_ENV, str(clients / f"{user}.json5"))
    return Bus(endpoint, connect_timeout_s=2.0)


def test_a_node_may_publish_only_its_own_estimate_status_and_token(node_acl: tuple[str, Path],
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    # Per node, follower 1's credentials cannot forge follower 2's estimate, status or liveliness, nor the
    # leader's estimate, nor cover them with a wildcard put; follower 2's own arrive (so a denial is the ACL,
    # not a dead link).
    endpoint, clients = node_acl
    received: dict[str, set[str]] = {}
    alive: set[str] = set()
    listener = _node_bus(endpoint, clients, "recorder", monkeypatch)
    node1 = _node_bus(endpoint, clients, "node1", monkeypatch)
    node2 = _node_bus(endpoint, clients, "node2", monkeypatch)
    try:
        listener.subscribe("swarm/acl/**", lambda k, p: received.setdefault(k.split("/", 2)[2], set()).add(p.decode()))
        listener.watch_alive("swarm/acl/alive/*", lambda k, up: alive.add(k.rsplit("/", 1)[1]) if up else None)
        time.sleep(1.0)  # the first samples after declaring can be lost
        node1.token("swarm/acl/alive/1")
        node1.token("swarm/acl/alive/2")
        for _ in range(3):
            node1.put("swarm/acl/tx/1", b"estimate of 1")
            node1.put("swarm/acl/status/1", b"status of 1")
            node1.put("swarm/acl/tx/2", b"estimate of 2 forged by 1")
            node1.put("swarm/acl/status/2", b"status of 2 forged by 1")
            node1.put("swarm/acl/tx/0", b"leader estimate forged by 1")
            node1.put("swarm/acl/rx/2/1", b"delivery forged by 1")
            for wildcard in ("swarm/acl/*/1", "swarm/acl/*/1/0", "**", "swarm/*/tx/2"):
                node1.put(wildcard, b"wildcard put by 1")
            node2.put("swarm/acl/tx/2", b"estimate of 2")
            time.sleep(0.3)
        time.sleep(0.5)
    finally:
        for bus in (listener, node1, node2):
            bus.close()
    assert received == {"tx/1": {"estimate of 1"}, "status/1": {"status of 1"}, "tx/2": {"estimate of 2"}}
    assert alive == {"1"}


def test_a_swarm_runs_through_the_per_node_acl_with_one_login_per_node(node_acl: tuple[str, Path],
                                                                       tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    # `swarm up --router` gives follower i SWARM_ZENOH_CONFIG_NODE<i> (before _AGENT), the recorder _RECORDER,
    # itself _LAUNCHER: everything each legitimately sends passes its default-deny rules, so the run equals the
    # reference.
    endpoint, clients = node_acl
    for client in clients.glob("*.json5"):
        monkeypatch.setenv(f"{CONFIG_ENV}_{client.stem.upper()}", str(client))
    _assert_ex1_swarm_equals_the_reference(endpoint, tmp_path)
