"""Faults set at runtime (`swarm fault`) outlive the proxy: saved at every change, taken back by a restarted one."""

from __future__ import annotations

import json
import math
import stat
from pathlib import Path
from typing import Any

import pytest

from agents import wire
from agents.bus import KeySpace
from agents.scenario import load_scenario
from sim.network.faults import FaultRequestError, LinkFaults
from sim.network.proxy import FAULT_STATE_ENV, Proxy, load_fault_state

ROOT = Path(__file__).resolve().parents[2]
EX2 = load_scenario(ROOT / "deploy" / "scenarios" / "ex2.toml")
KEYS = KeySpace("swarm", "restarts")


class PutBus:
    """The proxy's bus as far as construction and the admin need: what was put, by key."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes, express: bool = True) -> None:
        self.puts.append((key, payload))

    def events(self) -> list[dict[str, Any]]:
        return [wire.decode_map(p, "event") for k, p in self.puts if k == KEYS.events]


def _proxy(path: Path | None, keys: KeySpace = KEYS, epoch: float = 0.0) -> tuple[Proxy, PutBus]:
    bus = PutBus()
    proxy = Proxy(EX2, bus, keys, mode="realtime", seed=3, duration_s=60.0, epoch=epoch,  # type: ignore[arg-type]
                  fault_state=path)
    return proxy, bus


def _ask(proxy: Proxy, request: dict[str, Any]) -> dict[str, Any]:
    reply: dict[str, Any] = json.loads(proxy.handle_admin(json.dumps(request).encode()))
    return reply


def test_a_cut_and_a_fading_set_at_runtime_hold_in_a_restarted_proxy(tmp_path: Path) -> None:
    path = tmp_path / "proxy-faults.json"
    first, _ = _proxy(path)
    assert _ask(first, {"op": "set", "edge": "0-1", "cut_s": 3600})["ok"]
    assert _ask(first, {"op": "set", "edge": "1-2", "drop": 0.25, "weight_scale": 0.5})["ok"]
    assert stat.S_IMODE(path.stat().st_mode) == 0o600  # the run's directory may be readable by others
    now = first.now_s()
    del first  # kill -9: nothing more is written

    second, bus = _proxy(path)
    cut = second.faults.edges["0-1"].network_at(now + 10.0)
    assert cut is not None and cut.cut  # the outage still holds, until its own end
    assert second.faults.edges["0-1"].network_at(now + 3601.0) is None
    lossy = second.faults.edges["1-2"]
    assert lossy.runtime_scale == 0.5 and lossy.network_at(now + 1.0).drop == 0.25  # type: ignore[union-attr]
    assert second.faults.edges["1-3"].runtime_network is None  # untouched edges stay as scheduled
    assert [e["op"] for e in second.admin.events] == ["set", "set", "restore"]
    assert second.describe()["restored_faults"] is True
    # The restore is an event of the run, published once the recorder is back on this router.
    assert bus.events() == []
    second.on_alive(KEYS.alive("recorder"), True)
    second.on_alive(KEYS.alive("recorder"), True)
    (event,) = bus.events()
    assert event["op"] == "restore" and event["edges"] == ["0-1", "1-2"]


def test_a_clear_is_saved_too(tmp_path: Path) -> None:
    path = tmp_path / "proxy-faults.json"
    first, _ = _proxy(path)
    _ask(first, {"op": "set", "edge": "all", "cut_s": 100})
    _ask(first, {"op": "clear", "edge": "all"})
    second, _ = _proxy(path)
    assert all(f.runtime_network is None and f.runtime_scale == 1.0 for f in second.faults.edges.values())


def test_a_refused_request_writes_nothing_and_no_state_means_a_first_start(tmp_path: Path) -> None:
    path = tmp_path / "proxy-faults.json"
    first, _ = _proxy(path)
    assert not _ask(first, {"op": "set", "edge": "0-1", "drop": 2.0})["ok"]
    assert load_fault_state(path) is None
    second, _ = _proxy(path)
    assert second.restored is None and second.admin.events == []


def test_another_runs_state_or_a_broken_file_is_not_taken(tmp_path: Path) -> None:
    path = tmp_path / "proxy-faults.json"
    first, _ = _proxy(path)
    _ask(first, {"op": "set", "edge": "0-1", "cut_s": 100})
    other, _ = _proxy(path, KeySpace("swarm", "another-run"))
    assert other.restored is None and other.faults.edges["0-1"].runtime_network is None
    path.write_text("{\"version\": 1, \"run\": \"swarm/restarts\", \"faults\": {\"9-9\": {}}}")
    broken, _ = _proxy(path)
    assert broken.restored is None


def test_the_state_file_comes_from_the_environment_when_not_given(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "from-env.json"
    monkeypatch.setenv(FAULT_STATE_ENV, str(path))
    proxy, _ = _proxy(None)
    _ask(proxy, {"op": "set", "edge": "0-1", "delay_ms": 40})
    assert load_fault_state(path)["faults"]["0-1"]["network"]["delay_ms"] == 40  # type: ignore[index]


@pytest.mark.parametrize("state", [
    {"0-1": {"weight_scale": 0.0}},  # Assumption 2
    {"0-1": {"weight_scale": True}},
    {"0-1": {"network": {"drop": math.nan}}},
    {"0-1": {"network": {"teleport": 1.0}}},
    {"0-1": {"network": {"cut": 1}}},
])
def test_restore_refuses_a_state_it_cannot_take_and_changes_nothing(state: dict[str, Any]) -> None:
    faults = LinkFaults(EX2, 3)
    faults.set_runtime(["1-2"], weight_scale=0.5)
    with pytest.raises(FaultRequestError):
        faults.restore_runtime({"1-2": {"weight_scale": 0.25}, **state})
    assert faults.edges["1-2"].runtime_scale == 0.5
