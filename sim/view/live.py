"""The view of a running swarm: a read-only Zenoh client of the run's router, with the run's admin login.

Why Zenoh and not the run directory: the recorder's journal is flushed every 0.5 s (2 Hz, below the page's
5 Hz) and log.csv is written only at the end; the followers' ``status/<i>`` messages arrive at every MPC instant.
The subscription's callback only appends the raw payload to a bounded queue (it runs on Zenoh's network thread,
which must be drained promptly: the followers publish with blocking congestion control); a worker thread decodes
and checks each status exactly as the recorder does (``valid_status``) and turns it into a sample. Another
thread asks the launcher (``launcher/status``: processes, follower states, vehicles) and the proxy
(``proxy/faults`` list: weights, faults in force) once a second. Nothing here publishes; the only request that
changes anything is ``fault``, the same JSON request `swarm fault set|clear` sends, to the same queryable, where
the proxy applies the same rules (``sim.network.admin.parse_fault_request``).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from typing import Any

from agents import wire
from agents.bus import Bus, KeySpace
from agents.errors import WireError
from agents.leader_core import LeaderTrajectory
from agents.scenario import Scenario
from sim.results.recorder import valid_status
from sim.view.model import Timeline, sample_from_status

log = logging.getLogger(__name__)

POLL_PERIOD_S = 1.0
"""How often the launcher's status and the proxy's fault list are asked for."""
MAX_RUN_S = 86_400.0
"""The latest run time a status may carry here (the view does not know the run's --duration)."""
QUEUE_LIMIT = 20_000
"""Raw statuses waiting to be decoded; beyond it the newest are dropped (the view falls behind, never the swarm)."""


class LiveFeed:
    """A running swarm's samples, status and faults, from its router (module docstring).

    Args:
        scenario: the run's scenario.
        keys: the run's key space (``prefix/run``).
        bus: a client session on the run's router with the admin's login; closed by ``close``.
        timeline: where the samples go.
    """

    def __init__(self, scenario: Scenario, keys: KeySpace, bus: Bus, timeline: Timeline) -> None:
        self.scenario = scenario
        self.keys = keys
        self.bus = bus
        self.timeline = timeline
        self.truth = LeaderTrajectory.of(scenario)
        self.raw: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=QUEUE_LIMIT)
        self.lock = threading.Lock()
        self.launcher: dict[str, Any] | None = None
        self.launcher_at: float | None = None
        self.faults: dict[str, Any] | None = None
        self.faults_at: float | None = None
        self.events: list[dict[str, Any]] = []
        self.heard_at: dict[int, float] = {}
        self.latest_t = 0.0
        self.dropped = 0
        self.rejected = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self) -> LiveFeed:
        """Subscribe and start the decoding and polling threads."""
        self.bus.subscribe(f"{self.keys.root}/status/*", self._on_status)
        self.bus.subscribe(self.keys.events, self._on_event)
        for target, name in ((self._decode_loop, "view-decode"), (self._poll_loop, "view-poll")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def _on_status(self, key: str, payload: bytes) -> None:
        try:
            self.raw.put_nowait((key, payload))
        except queue.Full:
            self.dropped += 1

    def _on_event(self, _key: str, payload: bytes) -> None:
        try:
            kind, obj = wire.peek_kind(payload)
        except WireError:
            return
        if kind == "event":
            with self.lock:
                self.events = [*self.events[-199:], {k: v for k, v in obj.items() if k != "k"}]

    def _decode_loop(self) -> None:
        while not self._stop.is_set():
            try:
                key, payload = self.raw.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                kind, obj = wire.peek_kind(payload)
                if kind != "status":
                    continue
                if not valid_status(self.scenario, key, obj, MAX_RUN_S):
                    self.rejected += 1
                    continue
                sample = sample_from_status(self.scenario, self.truth, obj)
            except (WireError, ValueError, KeyError, TypeError):
                self.rejected += 1
                continue
            self.timeline.add(sample)
            with self.lock:
                self.heard_at[sample["agent"]] = time.monotonic()
                self.latest_t = max(self.latest_t, sample["t"])

    def _ask(self, leaf: str, request: dict[str, Any] | None, timeout_s: float = 2.0) -> dict[str, Any] | None:
        payload = json.dumps(request).encode() if request is not None else b""
        try:
            replies = self.bus.query(f"{self.keys.root}/{leaf}", payload, timeout_s=timeout_s)
        except Exception as exc:  # a router that went away: the page says the source is missing
            log.warning("query %s failed: %s", leaf, exc)
            return None
        for _key, body in replies:
            try:
                reply = json.loads(body)
            except ValueError:
                continue
            if isinstance(reply, dict):
                return reply
        return None

    def _poll_loop(self) -> None:
        while not self._stop.is_set():
            launcher = self._ask("launcher/status", None)
            faults = self._ask("proxy/faults", {"op": "list"})
            now = time.monotonic()
            with self.lock:
                if launcher is not None:
                    self.launcher, self.launcher_at = launcher, now
                if faults is not None and faults.get("ok"):
                    self.faults, self.faults_at = faults, now
            self._stop.wait(POLL_PERIOD_S)

    def fault(self, request: dict[str, Any]) -> dict[str, Any]:
        """Send a checked `swarm fault` request to the proxy; its reply (``{"ok": false, ...}`` if none came)."""
        reply = self._ask("proxy/faults", request, timeout_s=3.0)
        if reply is None:
            return {"ok": False, "error": "the proxy did not answer (is the swarm still running?)"}
        if reply.get("ok"):
            with self.lock:
                self.faults, self.faults_at = reply, time.monotonic()
        return reply

    def snapshot(self) -> dict[str, Any]:
        """The run's current state: the launcher's status, the proxy's faults, events, ages of what was heard."""
        now = time.monotonic()
        with self.lock:
            return {
                "t": self.latest_t,
                "launcher": self.launcher,
                "launcher_age_s": None if self.launcher_at is None else now - self.launcher_at,
                "faults": self.faults, "faults_age_s": None if self.faults_at is None else now - self.faults_at,
                "events": list(self.events),
                "heard_age_s": {str(a): round(now - at, 3) for a, at in self.heard_at.items()},
                "view": {"dropped": self.dropped, "rejected": self.rejected, "queued": self.raw.qsize()},
            }

    def close(self) -> None:
        """Stop the threads and close the session."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=3.0)
        self.bus.close()
