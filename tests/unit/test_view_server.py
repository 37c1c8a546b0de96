"""`swarm view`'s server without a browser: the finished-run page's data equal log.csv, the admin token, the Host
and Origin checks and the fault request's shape (what the browser test also checks against a live swarm, here
where no Chromium is installed)."""

from __future__ import annotations

import http.client
import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from agents.scenario import load_scenario, resolve_scenario
from sim.export.rundir import read_run
from sim.view.model import Timeline, describe
from sim.view.replay import ReplayFeed
from sim.view.server import FaultRequestInvalid, ViewServer, check_fault_request
from sim.world.reference import run_reference

EDGES = {"0-1", "1-2", "1-3", "2-4", "3-4", "3-5", "4-5"}


class Recording(ReplayFeed):
    """A finished run whose fault requests are recorded instead of refused (to see what reaches the feed)."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.requests: list[dict[str, Any]] = []

    def fault(self, request: dict[str, Any]) -> dict[str, Any]:
        self.requests.append(request)
        return {"ok": True, "t_s": 0.0, "edges": []}


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ViewServer, Recording, Path]]:
    out = tmp_path_factory.mktemp("run")
    run_reference(load_scenario(resolve_scenario("ex2")), seed=1, duration_s=1.0).log.write(out, 1.0)
    run = read_run(out)
    timeline = Timeline()
    feed = Recording(run, timeline)
    server = ViewServer(0, describe(run.scenario, source="replay", mode="reference", run="r", writable=True),
                        timeline, feed, token="secret-token")
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server, feed, out
    server.shutdown()
    server.server_close()


def _request(server: ViewServer, method: str, path: str, body: bytes | None = None,
             **headers: str) -> tuple[int, dict[str, Any]]:
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    connection.request(method, path, body, {"Host": f"127.0.0.1:{server.port}", **headers})
    response = connection.getresponse()
    data = response.read()
    connection.close()
    return response.status, json.loads(data) if response.getheader("Content-Type") == "application/json" else {}


def test_the_page_data_are_log_csv_paged_in_order(served: tuple[ViewServer, Recording, Path]) -> None:
    server, _, out = served
    code, first = _request(server, "GET", "/api/data?since=0")
    assert code == 200
    rows = read_run(out).rows
    assert [(s["t"], s["agent"]) for s in first["samples"]] == [(round(r.t_s, 6), r.agent) for r in rows]
    assert first["samples"][-1]["err"][0] == pytest.approx(rows[-1].errors["formation_error"])
    code, rest = _request(server, "GET", f"/api/data?since={first['seq']}")
    assert code == 200 and rest["samples"] == []
    assert _request(server, "GET", "/api/data?since=-1")[0] == 400


def test_only_its_own_host_and_the_token_may_set_a_fault(served: tuple[ViewServer, Recording, Path]) -> None:
    server, feed, _ = served
    body = json.dumps({"op": "set", "edge": "1-2", "drop": 0.5}).encode()
    json_type = {"Content-Type": "application/json"}
    assert _request(server, "GET", "/api/meta", Host="rebound.example:80")[0] == 421
    assert _request(server, "POST", "/api/fault", body, **json_type)[0] == 403
    assert _request(server, "POST", "/api/fault", body, **json_type, **{"X-Swarm-Token": "wrong"})[0] == 403
    token = {"X-Swarm-Token": "secret-token"}
    assert _request(server, "POST", "/api/fault", body, **json_type, **token, Origin="http://evil.example")[0] == 403
    assert _request(server, "POST", "/api/fault", body, **{"Content-Type": "text/plain"}, **token)[0] == 415
    assert feed.requests == []
    assert _request(server, "POST", "/api/fault", body, **json_type, **token,
                    Origin=f"http://localhost:{server.port}")[0] == 200
    assert feed.requests == [{"op": "set", "edge": "1-2", "drop": 0.5}]


@pytest.mark.parametrize("body", [
    [], {"op": "delete", "edge": "1-2"}, {"op": "set", "edge": "5-1"}, {"op": "set", "edge": "1-2; rm"},
    {"op": "set", "edge": "1-2", "drop": True}, {"op": "set", "edge": "1-2", "drop": "0.5"},
    {"op": "set", "edge": "1-2", "drop": float("nan")}, {"op": "set", "edge": "1-2", "extra": 1},
    {"op": "clear", "edge": "1-2", "drop": 0.5},
])
def test_a_malformed_fault_request_is_refused_before_the_proxy(body: Any) -> None:
    with pytest.raises(FaultRequestInvalid):
        check_fault_request(body, EDGES)


def test_a_well_formed_request_is_passed_on_as_swarm_fault_sends_it() -> None:
    assert check_fault_request({"op": "set", "edge": "all", "cut_s": 2, "weight_scale": 0.5}, EDGES) == {
        "op": "set", "edge": "all", "weight_scale": 0.5, "cut_s": 2.0}
    assert check_fault_request({"op": "clear", "edge": "3-5"}, EDGES) == {"op": "clear", "edge": "3-5"}
