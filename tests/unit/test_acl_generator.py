"""`swarm acl`: the shipped per-role router config is the generator's output; credentials are private."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from agents.bus import role_environment
from sim.cli.acl import main
from sim.network.acl import SHIPPED_DICTIONARY, render, router_config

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
    assert names == ["proxy", "ground", "node0", "node1", "node2", "node3"]
    passwords = [line.split(":", 1)[1] for line in users]
    assert len(set(passwords)) == len(passwords) and min(len(p) for p in passwords) >= 24
    for path in [tmp_path / "users.txt", *(tmp_path / "clients").iterdir()]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    assert passwords[3] in (tmp_path / "clients" / "node1.json5").read_text()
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
