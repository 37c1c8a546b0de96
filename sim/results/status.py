"""The live view of a running swarm: what the launcher knows from the network, and the table it prints.

``StatusBoard`` takes the followers' statuses, their liveliness and the proxy's status as they arrive (each
checked as the recorder checks it: a forged or malformed report changes nothing); ``format_table`` is the table
``swarm up`` shows and ``swarm status`` prints. The launcher's board also keeps every message the recorder logs
in its ``backlog`` for a restarted recorder (``sim.results.journal``).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Collection, Mapping
from typing import Any, Protocol

from agents import wire
from agents.errors import WireError
from agents.leader_core import LeaderTrajectory
from agents.scenario import Scenario
from sim.results.completeness import suspects
from sim.results.journal import Backlog
from sim.results.recorder import health_agent, valid_counters, valid_status
from sim.results.runlog import ERROR_COLUMNS, FollowerStatus

STALE_AFTER_S = 3.0
"""A running follower's last report older than this (15 MPC periods of the shipped scenarios) is stale."""


class Supervised(Protocol):
    """What the table needs of a supervised process."""

    @property
    def pid(self) -> int | None: ...

    restarts: int


class StatusBoard:
    """What the launcher knows of the swarm from the network (statuses, liveliness)."""

    def __init__(self, scenario: Scenario, duration_s: float | None = None) -> None:
        self.scenario = scenario
        self.duration_s = scenario.timing.duration_s if duration_s is None else duration_s
        self.truth = LeaderTrajectory.of(scenario)
        self.lock = threading.Lock()
        self.last: dict[int, dict[str, Any]] = {}
        self.vehicle: dict[int, dict[str, Any]] = {}
        self.heard_at: dict[int, float] = {}
        """Monotonic time of each follower's last accepted report (status or health)."""
        self.alive: set[str] = set()
        self.alive_since: dict[str, float] = {}
        """Monotonic time each live token (last) appeared: a restarted process is ready once its new one is."""
        self.proxy: dict[str, Any] = {}
        self.backlog = Backlog()
        """What a restarted recorder needs (valid reports, the proxy's status and events), recent first kept."""

    def take(self, key: str, payload: bytes) -> None:
        try:
            kind, obj = wire.peek_kind(payload)
        except WireError:
            return
        keep = True
        with self.lock:
            if kind == "status" and valid_status(self.scenario, key, obj, self.duration_s):
                # (the recorder counts the invalid ones)
                self.last[obj["agent"]] = obj
                self.vehicle[obj["agent"]] = obj["vehicle"]
                self.heard_at[obj["agent"]] = time.monotonic()
            elif kind == "health" and health_agent(self.scenario, key, obj, self.duration_s) is not None:
                self.vehicle[obj["agent"]] = obj["vehicle"]
                self.heard_at[obj["agent"]] = time.monotonic()
            elif kind == "proxy" and key.endswith("/status/proxy") and isinstance(obj.get("stats"), dict):
                self.proxy = obj
            else:
                keep = kind == "counters" and valid_counters(self.scenario, key, obj)
        if keep:
            self.backlog.add(key, payload, time.monotonic())

    def take_event(self, key: str, payload: bytes) -> None:
        """A fault event on proxy/events: only kept for a restarted recorder (the table does not show them)."""
        self.backlog.add(key, payload, time.monotonic())

    def on_alive(self, key: str, alive: bool) -> None:
        name = key.rsplit("/", 1)[1]
        with self.lock:
            (self.alive.add if alive else self.alive.discard)(name)
            if alive:
                self.alive_since[name] = time.monotonic()
            else:
                self.alive_since.pop(name, None)

    def rows(self, children: Mapping[str, Supervised], now: float | None = None,
             given_up: Collection[str] = ()) -> list[dict[str, Any]]:
        """One row of the table per follower: its process, its state, the age of its last report, its latest
        status. What a follower that is not ``live`` reported is not current: its row says so (``state``
        ``dead``, ``gave up``, ``stale``, with ``age_s``) and its vehicle is shown as last heard, not as now.
        ``given_up``: the children the launcher gave up on."""
        now = time.monotonic() if now is None else now
        out = []
        with self.lock:
            dropped = self.proxy.get("stats", {}).get("dropped_by_edge", {})
            if not isinstance(dropped, dict):
                dropped = {}
            for spec in self.scenario.agents:
                s = self.last.get(spec.id)
                child = children.get(f"follower{spec.id}")
                heard = self.heard_at.get(spec.id)
                age = None if heard is None else max(0.0, now - heard)
                alive = str(spec.id) in self.alive
                state = "gave up" if f"follower{spec.id}" in given_up else _state(child, alive, age)
                vehicle = _vehicle_text(self.vehicle.get(spec.id, {}))
                if state != "live" and vehicle != "-":
                    vehicle = f"last {vehicle}, {age or 0.0:.0f} s ago"
                row: dict[str, Any] = {
                    "agent": spec.id, "alive": alive, "state": state,
                    "age_s": None if age is None else round(age, 3),
                    "pid": child.pid if child else None, "restarts": child.restarts if child else 0,
                    "dropped": sum(n for edge, n in dropped.items() if isinstance(edge, str)
                                   and edge.endswith(f"-{spec.id}") and isinstance(n, int)),
                    "vehicle": vehicle,
                }
                if s is not None:
                    status = FollowerStatus.from_report(s)
                    err = status.errors(self.scenario, self.truth.at(status.t_s))  # as the log's rows
                    row.update({
                        "t_s": status.t_s,
                        **{name: err[name] for name in ERROR_COLUMNS},
                        "solve_ms": status.solve_ms, "fallbacks": status.fallbacks,
                        "messages_in": status.received, "rejected": sum(status.rejected.values()),
                        "distrusts": suspects(status.rejected),  # agents.insider: in-neighbours it left out
                        "weights": status.weights,
                    })
                out.append(row)
        return out


def _state(child: Supervised | None, alive: bool, age_s: float | None) -> str:
    """``live``, ``starting`` (nothing reported yet), ``stale`` (running, silent) or ``dead``."""
    if (child is not None and child.pid is None) or (child is None and not alive and age_s is not None):
        return "dead"  # its process is down (a restart may be due): nothing it reported is current
    if age_s is None:
        return "starting"
    return "stale" if age_s > STALE_AFTER_S else "live"


def _vehicle_text(status: dict[str, Any]) -> str:
    """A vehicle link's status in a few characters: LOST, or mode and armed state."""
    if not status:
        return "-"
    if status.get("kind") == "plant":
        return "plant"
    if status.get("lost"):
        return "LOST"
    mode = str(status.get("mode") or "?")
    return f"{mode}{'/armed' if status.get('armed') else ''}"


def format_table(rows: list[dict[str, Any]], header: str) -> str:
    """The live status table."""
    lines = [header, f"{'agent':>5} {'state':>11} {'pid':>7} {'rst':>3} {'t [s]':>7} {'formation':>10} "
                     f"{'leader':>10} {'dynamics':>10} {'displace':>10} {'solve ms':>8} {'fallbk':>6} "
                     f"{'msgs in':>7} {'dropped':>7} {'reject':>6} {'distrust':>8}  vehicle"]
    def num(r: dict[str, Any], key: str, fmt: str) -> str:
        v = r.get(key)
        if isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v)):
            return format(v, fmt)
        return format("-", f">{fmt.split('.')[0].rstrip('de')}")

    for r in rows:
        lines.append(
            f"{r['agent']:>5} {_state_text(r):>11} {r.get('pid') or '-'!s:>7} {r['restarts']:>3} "
            f"{num(r, 't_s', '7.2f')} {num(r, 'formation_error', '10.3e')} {num(r, 'leader_state_error', '10.3e')} "
            f"{num(r, 'dynamics_error', '10.3e')} {num(r, 'displacement_error', '10.3e')} {num(r, 'solve_ms', '8.3f')} "
            f"{num(r, 'fallbacks', '6d')} {num(r, 'messages_in', '7d')} {num(r, 'dropped', '7d')} "
            f"{num(r, 'rejected', '6d')} {_distrust_text(r):>8}  {r.get('vehicle', '-')}"
        )
    return "\n".join(lines)


def _distrust_text(row: dict[str, Any]) -> str:
    """The in-neighbours a follower no longer trusts (``agents.insider``), ``-`` for none: ``!1,3``."""
    nodes = row.get("distrusts")
    if not isinstance(nodes, list) or not nodes:
        return "-"
    return "!" + ",".join(str(j) for j in nodes)[:7]


def _state_text(row: dict[str, Any]) -> str:
    """A row's state with the age of its last report where it is not current (``dead 12s``)."""
    state = row.get("state")
    if not isinstance(state, str):  # a row without one (fuzzed, or an older launcher's): its liveliness
        return "yes" if row.get("alive") else "no"
    age = row.get("age_s")
    if state in ("live", "starting") or not isinstance(age, (int, float)) or not math.isfinite(age):
        return state[:11]
    return f"{state} {age:.0f}s"[:11]
