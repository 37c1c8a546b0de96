"""`swarm acl`: the shipped per-role router config is the generator's output; credentials are private; the
rules are default deny, and no identity's allow list covers another identity's keys."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
import zenoh

from agents.bus import role_environment
from sim.cli.acl import main
from sim.network.acl import SHIPPED_DICTIONARY, access_control, render, router_config, write_run_secrets

ROOT = Path(__file__).resolve().parents[2]


def test_the_shipped_router_config_is_what_the_generator_writes() -> None:
    # One source of truth for the rules: editing deploy/zenoh/router-acl.json5 by hand makes this fail.
    shipped = (ROOT / "deploy" / "zenoh" / "router-acl.json5").read_text()
    assert shipped == render(router_config(SHIPPED_DICTIONARY), " --out deploy/zenoh")


def test_per_node_credentials_are_owner_only_and_never_silently_replaced(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["ex1", "--out", str(tmp_path)]) == 0
    users = (tmp_path / "users.txt").read_text().splitlines()
    names = [line.split(":", 1)[0] for line in users]
    assert names == ["proxy", "recorder", "launcher", "admin", "node0", "node1", "node2", "node3"]
    passwords = [line.split(":", 1)[1] for line in users]
    assert len(set(passwords)) == len(passwords) and min(len(p) for p in passwords) >= 24
    for path in [tmp_path / "users.txt", *(tmp_path / "clients").iterdir()]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    assert passwords[5] in (tmp_path / "clients" / "node1.json5").read_text()
    # A second run would rotate every password under running vehicles: refused unless --force.
    assert main(["ex1", "--out", str(tmp_path)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (tmp_path / "users.txt").read_text().splitlines() == users
    assert main(["ex1", "--out", str(tmp_path), "--force"]) == 0
    assert (tmp_path / "users.txt").read_text().splitlines() != users


def test_the_most_specific_identity_set_wins() -> None:
    env = {"SWARM_ZENOH_CONFIG_AGENT": "agent.json5", "SWARM_ZENOH_CONFIG_NODE2": "node2.json5"}
    assert role_environment(("node2", "agent"), env)["SWARM_ZENOH_CONFIG"] == "node2.json5"
    assert role_environment(("node3", "agent"), env)["SWARM_ZENOH_CONFIG"] == "agent.json5"
    assert "SWARM_ZENOH_CONFIG" not in role_environment("ground", env)


def _ingress(acl: dict, user: str, message: str) -> list[str]:
    """The key expressions ``user`` may send ``message`` on (every allow rule of its policies)."""
    rules = {r["id"]: r for r in acl["rules"]}
    return [key for policy in acl["policies"] if user in policy["subjects"] for rule_id in policy["rules"]
            if "ingress" in rules[rule_id]["flows"] and message in rules[rule_id]["messages"]
            for key in rules[rule_id]["key_exprs"]]


def test_the_per_node_rules_are_default_deny_and_linear_in_the_nodes() -> None:
    nodes = list(range(11))  # the leader and 10 followers
    acl = access_control("swarm", nodes, run="r1")
    assert acl["default_permission"] == "deny" and {r["permission"] for r in acl["rules"]} == {"allow"}
    # 2 shared rules, 3 per node, 9 for the services: O(N), where a default allow needed O(N^2) denies.
    assert len(acl["rules"]) == 2 + 3 * len(nodes) + 9
    assert _ingress(acl, "node3", "put") == ["swarm/r1/tx/3", "swarm/r1/status/3"]
    assert _ingress(acl, "node3", "liveliness_token") == ["swarm/r1/alive/3"]
    assert _ingress(acl, "admin", "query") == ["swarm/r1/proxy/faults", "swarm/r1/launcher/status"]
    for user in ("proxy", "recorder", "launcher", *(f"node{n}" for n in nodes)):
        assert "swarm/r1/proxy/faults" not in _ingress(acl, user, "query"), user
    assert _ingress(acl, "launcher", "put") == ["swarm/r1/launcher/epoch"]


def test_no_allow_rule_of_a_node_covers_another_identitys_key() -> None:
    # Zenoh lets a message through when an allow rule's key expression includes the message's key. So node 1
    # can send a key (a wildcard one too: swarm/r1/*/1, **) only if one of its keys includes it; checked here
    # against every key another identity sends, with zenoh's own key-expression algebra.
    nodes = [0, 1, 2, 3]
    acl = access_control("swarm", nodes, run="r1")
    users = ["proxy", "recorder", "launcher", "admin", *(f"node{n}" for n in nodes)]
    sent = {user: {(m, k) for m in ("put", "liveliness_token", "declare_queryable", "query")
                   for k in _ingress(acl, user, m)} for user in users}
    for user in users:
        for other in users:
            if other == user:
                continue
            for message, own in sent[user]:
                for other_message, theirs in sent[other]:
                    if message == other_message and message != "query":  # two may ask the same queryable
                        assert not zenoh.KeyExpr(own).intersects(zenoh.KeyExpr(theirs)), (user, own, other, theirs)
    for forged in ("swarm/r1/*/1", "swarm/r1/*/1/0", "**", "swarm/r1/**", "swarm/*/tx/1"):
        assert not any(zenoh.KeyExpr(own).includes(zenoh.KeyExpr(forged)) for _, own in sent["node1"]), forged


def test_a_runs_secrets_are_fresh_and_owner_only(tmp_path: Path) -> None:
    first = write_run_secrets(tmp_path / "s", "swarm", "r1", [0, 1, 2], "tcp/127.0.0.1:7447", vehicles=[1, 2])
    keys = {name: first[name].read_bytes() for name in ("vehicle1", "vehicle2")}
    assert all(len(key) == 32 for key in keys.values()) and keys["vehicle1"] != keys["vehicle2"]
    assert stat.S_IMODE((tmp_path / "s").stat().st_mode) == 0o700
    for path in (tmp_path / "s").rglob("*"):
        assert stat.S_IMODE(path.stat().st_mode) & 0o077 == 0, path
    router = json.loads("{" + first["router"].read_text().split("\n{", 1)[1])  # the JSON under the header
    assert router["access_control"]["default_permission"] == "deny"
    assert Path(router["transport"]["auth"]["usrpwd"]["dictionary_file"]) == (tmp_path / "s" / "users.txt").resolve()
    again = write_run_secrets(tmp_path / "s", "swarm", "r2", [0, 1, 2], "tcp/127.0.0.1:7447", vehicles=[1, 2])
    assert again["vehicle1"].read_bytes() != keys["vehicle1"]  # every run its own keys and passwords
