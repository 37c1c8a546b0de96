"""The proxy's fault admin (`swarm fault`): what a request may set, and that a refused one changes nothing."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path
from typing import Any

import pytest

from agents.scenario import load_scenario
from sim.network.admin import FaultAdmin, describe_edges, parse_fault_request
from sim.network.fate import KNOBS
from sim.network.faults import FaultRequestError, LinkFaults

ROOT = Path(__file__).resolve().parents[2]
EX2 = load_scenario(ROOT / "deploy" / "scenarios" / "ex2.toml")


def _admin(now_s: float = 1.5) -> tuple[FaultAdmin, list[dict[str, Any]]]:
    faults = LinkFaults(EX2, 3)
    published: list[dict[str, Any]] = []
    admin = FaultAdmin(faults, threading.Lock(), now_s=lambda: now_s,
                       describe=lambda: {"edges": describe_edges(faults, now_s)}, publish_event=published.append)
    return admin, published


def _ask(admin: FaultAdmin, request: dict[str, Any]) -> dict[str, Any]:
    return json.loads(admin.handle(json.dumps(request).encode()))


@pytest.mark.parametrize(("request_", "message"), [
    ({"edge": "9-9", "drop": 0.1}, "unknown edge"),
    ({"edge": "0-1"}, "nothing to set"),
    ({"edge": "0-1", "drop": 1.5}, "probability"),
    ({"edge": "0-1", "corrupt": True}, "finite number"),
    ({"edge": "0-1", "delay_ms": -1.0}, ">= 0"),
    ({"edge": "0-1", "jitter_ms": math.inf}, "finite number"),
    ({"edge": "0-1", "cut_s": 0.0}, "positive duration"),
    ({"edge": "0-1", "weight_scale": "half"}, "must be a number"),
    # Well-formed and absurd: accepted once (delay_ms = 1e308), or a crash (a 400-digit integer).
    ({"edge": "0-1", "delay_ms": 1e308}, "at most 60000 ms"),
    ({"edge": "0-1", "cut_s": 1e9}, "at most 86400"),
    ({"edge": "0-1", "drop": 10**400}, "integer of 401 digits"),
    ({"edge": "0-1", "weight_scale": 1e300}, r"within \+-1000"),
])
def test_a_malformed_request_is_refused_with_the_option_named(request_: dict[str, Any], message: str) -> None:
    with pytest.raises(FaultRequestError, match=message):
        parse_fault_request(request_, LinkFaults(EX2, 3))


def test_every_network_knob_can_be_set_and_all_means_every_edge() -> None:
    faults = LinkFaults(EX2, 3)
    edges, changes = parse_fault_request({"edge": "all", **{k: 0.5 for k in KNOBS}, "cut_s": 2}, faults)
    assert edges == sorted(faults.edges) and changes == {**{k: 0.5 for k in KNOBS}, "cut_s": 2.0}


def test_a_set_starts_now_merges_with_the_edges_runtime_fault_and_is_an_event() -> None:
    admin, published = _admin(now_s=1.5)
    assert _ask(admin, {"op": "set", "edge": "0-1", "delay_ms": 40.0})["ok"]
    reply = _ask(admin, {"op": "set", "edge": "0-1", "drop": 0.25, "cut_s": 0.5})
    [edge] = [e for e in reply["edges"] if e["edge"] == "0-1"]
    # The second request keeps the first's delay; the cut lasts 0.5 s from now (t = 1.5 s).
    assert edge["network_now"] == {"drop": 0.25, "delay_ms": 40.0, "jitter_ms": 0.0, "duplicate": 0.0,
                                   "reorder": 0.0, "corrupt": 0.0, "cut": True, "until_s": 2.0}
    assert [(e["op"], e["t_s"], e["edges"]) for e in published] == [("set", 1.5, ["0-1"]), ("set", 1.5, ["0-1"])]
    assert admin.events == published


def _clocked_admin() -> tuple[FaultAdmin, list[float]]:
    """An admin whose run clock is ``clock[0]``, for requests at different times."""
    faults, clock = LinkFaults(EX2, 3), [1.5]
    admin = FaultAdmin(faults, threading.Lock(), now_s=lambda: clock[0],
                       describe=lambda: {"edges": describe_edges(faults, clock[0])}, publish_event=lambda e: None)
    return admin, clock


def test_a_cut_ends_by_itself_and_what_is_set_with_it_or_after_it_holds() -> None:
    # One window for both used to end with the cut: a drop set after a cut had ended never took effect (the
    # merged fault kept the cut's past end), and one set with a cut ended with it.
    admin, clock = _clocked_admin()
    edges = admin.faults.edges
    assert _ask(admin, {"op": "set", "edge": "0-1", "cut_s": 5.0})["ok"]
    assert edges["0-1"].network_at(3.0).cut  # type: ignore[union-attr]
    assert edges["0-1"].network_at(6.6) is None  # over, and nothing else was set
    clock[0] = 10.0
    assert _ask(admin, {"op": "set", "edge": "0-1", "drop": 0.3})["ok"]
    after = edges["0-1"].network_at(10.5)
    assert after is not None and after.drop == 0.3 and not after.cut
    assert _ask(admin, {"op": "set", "edge": "1-2", "drop": 0.2, "cut_s": 1.0})["ok"]
    during, later = edges["1-2"].network_at(10.5), edges["1-2"].network_at(12.0)
    assert during is not None and during.cut and during.stop_s == 11.0
    assert later is not None and later.drop == 0.2 and not later.cut and math.isinf(later.stop_s)


def test_a_set_on_all_edges_merges_into_each_edges_own_fault() -> None:
    # It merged into the first edge's fault and gave that to every edge: 1-2's loss and delay were lost.
    admin, _ = _clocked_admin()
    assert _ask(admin, {"op": "set", "edge": "1-2", "drop": 0.5, "delay_ms": 150.0})["ok"]
    assert _ask(admin, {"op": "set", "edge": "all", "corrupt": 0.2})["ok"]
    mixed, plain = admin.faults.edges["1-2"].network_at(2.0), admin.faults.edges["0-1"].network_at(2.0)
    assert mixed is not None and (mixed.drop, mixed.delay_ms, mixed.corrupt) == (0.5, 150.0, 0.2)
    assert plain is not None and (plain.drop, plain.delay_ms, plain.corrupt) == (0.0, 0.0, 0.2)


def test_a_restarted_proxy_takes_back_a_cut_and_what_holds_after_it() -> None:
    admin, _ = _clocked_admin()
    assert _ask(admin, {"op": "set", "edge": "2-4", "delay_ms": 80.0, "cut_s": 2.0})["ok"]
    state = json.loads(json.dumps(admin.faults.runtime_state()))  # what is written to the run's directory
    restored = LinkFaults(EX2, 3)
    assert restored.restore_runtime(state) == ["2-4"]
    for t_s in (2.0, 3.4, 3.6, 100.0):
        assert restored.edges["2-4"].network_at(t_s) == admin.faults.edges["2-4"].network_at(t_s)
    assert restored.edges["2-4"].network_at(2.0).cut  # type: ignore[union-attr]
    assert restored.edges["2-4"].network_at(3.6).delay_ms == 80.0  # type: ignore[union-attr]


def test_a_weight_fault_that_breaks_assumption_2_changes_nothing() -> None:
    admin, published = _admin()
    for scale in (0.0, -0.5, 1.5):
        reply = _ask(admin, {"op": "set", "edge": "all", "weight_scale": scale, "drop": 0.5})
        assert not reply["ok"] and "scale" in reply["error"]
    assert published == [] and all(f.runtime_network is None and f.runtime_scale == 1.0
                                    for f in admin.faults.edges.values())
    assert _ask(admin, {"op": "set", "edge": "1-2", "weight_scale": 0.5})["ok"]
    assert admin.faults.weight("1-2", 0.0) == pytest.approx(0.5 * EX2.edge("1-2").weight, rel=1e-15)


def test_clear_list_and_bad_requests() -> None:
    admin, published = _admin()
    _ask(admin, {"op": "set", "edge": "all", "drop": 0.5})
    assert _ask(admin, {"op": "clear", "edge": "2-4"})["ok"]
    assert admin.faults.edges["2-4"].runtime_network is None and admin.faults.edges["0-1"].runtime_network
    assert not _ask(admin, {"op": "clear", "edge": "7-8"})["ok"] and len(published) == 2
    assert "edges" in json.loads(admin.handle(b""))  # an empty request lists
    assert json.loads(admin.handle(b"[1]"))["error"] == "a request is a JSON object"
    assert "unknown op" in _ask(admin, {"op": "drop"})["error"]
    assert not json.loads(admin.handle(b"{not json"))["ok"]


def test_a_deeply_nested_or_mistyped_request_is_refused_not_a_crash() -> None:
    # Both raised out of the handler (RecursionError, TypeError: unhashable list) before.
    admin, events = _admin()
    assert json.loads(admin.handle(b"[" * 100_000)) == {"ok": False, "error": "the request nests too deeply"}
    reply = _ask(admin, {"op": "clear", "edge": ["0-1"]})
    assert not reply["ok"] and "an edge is J-I" in reply["error"] and events == []
