"""`swarm up --view` and `swarm view RUN_DIR` in a real browser: headless Chromium (Debian's package) driven by
playwright's Python client over the DevTools protocol (playwright downloads no browser here: executable_path).

One realtime Example 2 swarm (60 s, 5 followers, simulated MAVLink vehicles, secure by default) with its view; the page
itself is asked, through its DOM, whether the five followers are drawn (SVG circles in both formation views), the
numbers move (the clock and the formation errors change between two looks, at >= 5 updates per second), and a
fault set from the page's form reaches its edge on the page and `swarm fault list`; then the finished run is
opened from its directory and its time slider moves the drawing. Screenshots go to pytest's tmp dir and to
test-artifacts/view/ (gitignored). Skipped, with the reason, where Chromium or playwright is missing
(README: "The live view").
"""

from __future__ import annotations

import http.client
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.integration.swarm_helpers import ROOT, Swarm, swarm_cmd

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
"""What Chromium needs as root here (--headless and a fresh --user-data-dir are given by playwright's launch)."""
ARTIFACTS = ROOT / "test-artifacts" / "view"

try:
    from playwright.sync_api import Page, sync_playwright
except ImportError:  # pragma: no cover - the test extra installs it
    sync_playwright = None  # type: ignore[assignment]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(CHROMIUM is None, reason="no Chromium: `apt-get install -y chromium` (README, The live view)"),
    pytest.mark.skipif(sync_playwright is None, reason="no playwright: `pip install -e '.[test]'` (the Python "
                       "client only; it drives the installed Chromium, no browser download)"),
]


def _screenshot(page: Page, tmp: Path, name: str) -> None:
    path = tmp / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(path, ARTIFACTS / path.name)


def _wait_file(path: Path, timeout_s: float, swarm: Swarm) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.is_file():
            try:
                return json.loads(path.read_text())
            except ValueError:
                pass
        assert swarm.process.poll() is None, "swarm up ended before its view came up"
        time.sleep(0.2)
    raise AssertionError(f"no {path} after {timeout_s} s")


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("view")
    out = tmp / "run"
    swarm = Swarm(out, "ex2", "--mode", "realtime", "--duration", "60", "--view")
    try:
        view = _wait_file(out / "view.json", 60.0, swarm)
        with sync_playwright() as p:  # type: ignore[misc]
            context = p.chromium.launch_persistent_context(
                str(tmp / "profile"), executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS,
                viewport={"width": 1400, "height": 1100})
            try:
                yield {"swarm": swarm, "out": out, "url": view["url"], "tmp": tmp, "context": context}
            finally:
                context.close()
    finally:
        if swarm.process.poll() is None:
            swarm.process.terminate()
            swarm.process.wait(timeout=30)


def _until(page: Page, expression: str, timeout_ms: float) -> None:
    """Poll ``expression`` (a JS function body's value) from the test, not with page.wait_for_function: the page's
    Content-Security-Policy forbids the string evaluation that playwright's in-page polling uses."""
    deadline = time.monotonic() + timeout_ms / 1000.0
    while not page.evaluate(f"() => Boolean({expression})"):
        if time.monotonic() > deadline:
            raise AssertionError(f"not true after {timeout_ms / 1000:.0f} s: {expression}")
        page.wait_for_timeout(200)


def _followers_drawn(page: Page, view: str) -> list[str]:
    return page.eval_on_selector_all(f"svg#{view} circle.follower", "els => els.map(e => e.dataset.agent)")


def _numbers(page: Page) -> tuple[float, list[str]]:
    t = float(page.get_attribute("#clock", "data-t") or "nan")
    return t, page.eval_on_selector_all("#agents tbody td.ferr", "els => els.map(e => e.textContent)")


def test_the_page_draws_five_followers_whose_numbers_move(live: dict[str, Any]) -> None:
    page = live["context"].new_page()
    page.goto(live["url"])
    # The swarm starts (vehicles, MPC builds: up to a minute on this loaded 2-core VM), then every follower reports.
    _until(page, "document.querySelectorAll('svg#top circle.follower').length === 5", 120_000)
    assert sorted(_followers_drawn(page, "top")) == ["1", "2", "3", "4", "5"]
    assert sorted(_followers_drawn(page, "side")) == ["1", "2", "3", "4", "5"]
    assert page.locator("svg#top rect.slot").count() == 5 and page.locator("svg#top path.leader").count() == 1
    assert page.text_content("#mode") == "realtime"
    t1, errors1 = _numbers(page)
    page.wait_for_timeout(3000)
    t2, errors2 = _numbers(page)
    # The clock follows the run's time (realtime: ~3 s later, at least 1.5 s on a loaded machine) and the five
    # formation errors are new values, not the first ones drawn again.
    assert t2 - t1 >= 1.5, (t1, t2)
    assert len(errors2) == 5 and errors1 != errors2, (errors1, errors2)
    # The page's own count of data updates over its last 2 s: statuses at 5 Hz per follower, polled at 10 Hz.
    rate = float(page.get_attribute("#updates", "data-hz") or 0)
    assert rate >= 5.0, f"{rate} updates/s"
    # The graph: every edge of Example 2 with its current weight (Example 2's faults keep them in (0, 1.5]).
    edges = page.eval_on_selector_all("svg#graph g.edge", "els => els.map(e => [e.dataset.edge, e.dataset.weight])")
    assert sorted(e for e, _ in edges) == ["0-1", "1-2", "1-3", "2-4", "3-4", "3-5", "4-5"]
    assert all(0.0 < float(w) <= 1.5 for _, w in edges), edges
    _screenshot(page, live["tmp"], "live")
    page.close()


def _fault_list(out: Path) -> dict[str, dict[str, Any]]:
    reply = subprocess.run(swarm_cmd("fault", "list", "--json", "--run-dir", str(out)), cwd=ROOT,
                           capture_output=True, text=True, timeout=30)
    assert reply.returncode == 0, reply.stderr
    return {e["edge"]: e for e in json.loads(reply.stdout)["edges"]}


def test_a_fault_set_from_the_page_shows_on_its_edge_and_in_swarm_fault_list(live: dict[str, Any]) -> None:
    page = live["context"].new_page()
    page.goto(live["url"])
    page.wait_for_selector("#fault-card:not([hidden])", timeout=30_000)
    page.select_option("#fault-edge", "2-4")
    page.fill("#fault-drop", "0.3")
    page.fill("#fault-delay_ms", "20")
    page.click("#fault-set")
    _until(page, "document.getElementById('fault-result').textContent.includes('done')", 15_000)
    edge = "svg#graph g.edge[data-edge='2-4']"
    _until(page, f"(document.querySelector(\"{edge}\")?.dataset.fault || '').includes('drop=0.3')",
                           10_000)
    assert "delay_ms=20" in (page.get_attribute(edge, "data-fault") or "")
    assert "faulty" in (page.get_attribute(edge, "class") or "")
    listed = _fault_list(live["out"])
    assert listed["2-4"]["network_now"]["drop"] == 0.3 and listed["2-4"]["network_now"]["delay_ms"] == 20.0
    assert listed["1-2"]["network_now"] is None  # only the edge asked for
    _screenshot(page, live["tmp"], "fault-set")
    # A request the proxy refuses (Assumption 2: a weight keeps its sign) is shown, and changes nothing.
    page.fill("#fault-drop", "")
    page.fill("#fault-delay_ms", "")
    page.fill("#fault-weight_scale", "-1")
    page.click("#fault-set")
    _until(page, "document.getElementById('fault-result').textContent.includes('refused')",
                           15_000)
    assert _fault_list(live["out"])["2-4"]["runtime_weight_scale"] == 1.0
    page.click("#fault-clear")
    _until(page, f"document.querySelector(\"{edge}\")?.dataset.fault === ''", 10_000)
    assert _fault_list(live["out"])["2-4"]["network_now"] is None
    page.close()


def test_without_the_token_the_page_is_read_only(live: dict[str, Any]) -> None:
    base = live["url"].split("#")[0]
    page = live["context"].new_page()
    page.goto(base)
    _until(page, "document.querySelectorAll('svg#top circle.follower').length === 5", 30_000)
    assert page.is_hidden("#fault-card") and page.text_content("#access") == "read-only"
    status = page.evaluate("""async () => (await fetch('/api/fault', {method: 'POST',
        headers: {'Content-Type': 'application/json'},
        body: JSON.stringify({op: 'set', edge: '1-2', drop: 1})})).status""")
    assert status == 403
    page.close()
    port = int(base.rsplit(":", 1)[1].strip("/"))
    token = live["url"].split("#token=")[1]

    def post(body: bytes, **headers: str) -> int:
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        connection.request("POST", "/api/fault", body, {"Content-Type": "application/json", **headers})
        code = connection.getresponse().status
        connection.close()
        return code

    good = json.dumps({"op": "set", "edge": "1-2", "drop": 1.0}).encode()
    assert post(good, Host="attacker.example:80", **{"X-Swarm-Token": token}) == 421  # DNS rebinding
    assert post(good, Origin="http://attacker.example", **{"X-Swarm-Token": token}) == 403
    assert post(good, **{"X-Swarm-Token": token[:-1] + "x"}) == 403
    assert post(b'{"op": "set", "edge": "9-9", "drop": 1}', **{"X-Swarm-Token": token}) == 400
    assert post(b'{"op": "set", "edge": "1-2", "drop": true}', **{"X-Swarm-Token": token}) == 400
    assert post(b'{"op": "set", "edge": "1-2", "rm": "-rf"}', **{"X-Swarm-Token": token}) == 400
    assert _fault_list(live["out"])["1-2"]["network_now"] is None  # none of them reached the proxy


def test_the_finished_run_opens_with_a_time_slider(live: dict[str, Any]) -> None:
    swarm: Swarm = live["swarm"]
    swarm.wait(180)
    out: Path = live["out"]
    assert not (out / "view.json").exists()  # the live view stopped with the run
    viewer = subprocess.Popen([sys.executable, "-m", "sim.cli.view", str(out), "--no-nice"], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = viewer.stdout.readline() if viewer.stdout else ""
        assert "finished run" in line, line
        url = line.split()[-1]
        page = live["context"].new_page()
        page.goto(url)
        _until(page, "Number(document.getElementById('slider').max) > 30", 30_000)
        assert page.is_visible("#slider") and page.is_hidden("#fault-card")
        page.evaluate("() => { const s = document.getElementById('slider'); s.value = '12';"
                      " s.dispatchEvent(new Event('input')); }")
        assert float(page.get_attribute("#clock", "data-t") or "nan") == pytest.approx(12.0, abs=0.2)
        assert sorted(_followers_drawn(page, "top")) == ["1", "2", "3", "4", "5"]
        times = page.eval_on_selector_all("#agents tbody td.t", "els => els.map(e => Number(e.textContent))")
        assert all(11.0 <= t <= 12.0 for t in times), times  # each follower's last instant at or before 12 s
        # The page's faults, from the run's events.jsonl: the slider shows those up to its time only.
        events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
        cleared = next(e["t_s"] for e in events if e["op"] == "clear" and e["edges"] == ["2-4"])
        shown = page.text_content("#events") or ""
        assert "set 2-4" in shown and ("clear 2-4" in shown) == (cleared <= 12.0)
        # The fault on its edge while it was in force (halfway between the page's set and clear), gone after.
        set_t = next(e["t_s"] for e in events if e["op"] == "set" and e["edges"] == ["2-4"])
        page.evaluate(f"() => {{ const s = document.getElementById('slider'); s.value = '{(set_t + cleared) / 2}';"
                      " s.dispatchEvent(new Event('input')); }")
        edge = "svg#graph g.edge[data-edge='2-4']"
        assert "drop=0.3" in (page.get_attribute(edge, "data-fault") or ""), (set_t, cleared)
        page.evaluate("() => { const s = document.getElementById('slider'); s.value = s.max;"
                      " s.dispatchEvent(new Event('input')); }")
        assert "clear 2-4" in (page.text_content("#events") or "")
        assert page.get_attribute(edge, "data-fault") == ""
        _screenshot(page, live["tmp"], "replay")
        page.close()
    finally:
        viewer.terminate()
        _, err = viewer.communicate(timeout=10)
    assert viewer.returncode == 0 and "stopped (signal SIGTERM)" in err, err
