"""The proxy's fault-admin queryable (``proxy/faults``, what `swarm fault` talks to): requests parsed, validated
and applied to the run's link faults.

A request is a JSON object ``{"op": "list" | "set" | "clear", ...}``; a ``set`` names an edge ('J-I' or 'all')
and at least one change: a network knob of ``sim.network.fate.KNOBS``, an outage ``cut_s`` (seconds from now)
or a fading ``weight_scale`` in (0, 1] (Assumption 2: a faulty weight keeps its nominal sign). The reply is JSON,
``{"ok": true, ...the proxy's description}`` or ``{"ok": false, "error": ...}``; a refused request changes
nothing. Every change is an event with its time, logged and published.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable
from typing import Any

from sim.network.fate import KNOBS
from sim.network.faults import FaultRequestError, LinkFaults

log = logging.getLogger(__name__)


def _option(name: str) -> str:
    """The `swarm fault` option of a request field."""
    return f"--{name.replace('_', '-')}"


STATE_VERSION = 1
"""The version of ``FaultAdmin.state()`` (a restarted proxy refuses another)."""

MAX_DELAY_MS = 60_000.0
"""A runtime delay or jitter beyond a minute is no link fault (delay_ms = 1e308 was accepted): use cut_s."""
MAX_CUT_S = 86_400.0
MAX_WEIGHT_SCALE = 1e3


def _number(value: Any, option: str, rule: str) -> float:
    """A finite float from a request's value, or FaultRequestError (bools, strings, 400-digit integers, NaN)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FaultRequestError(f"{option} {rule}, got {value!r}")
    if isinstance(value, int) and abs(value) > 10**15:
        raise FaultRequestError(f"{option} {rule}, got an integer of {len(str(abs(value)))} digits")
    if not math.isfinite(value):
        raise FaultRequestError(f"{option} {rule}, got {value!r}")
    return float(value)


def parse_fault_request(request: dict[str, Any], faults: LinkFaults) -> tuple[list[str], dict[str, Any]]:
    """Validate a `swarm fault set` request; returns the edges and the changes. Raises FaultRequestError."""
    edge = request.get("edge")
    if edge == "all":
        edges = sorted(faults.edges)
    elif isinstance(edge, str) and edge in faults.edges:
        edges = [edge]
    else:
        raise FaultRequestError(f"unknown edge {edge!r}; edges are J-I (link from J to I, 0 = leader): "
                                f"{', '.join(sorted(faults.edges))}, or all")
    changes: dict[str, Any] = {}
    for name, measure in KNOBS.items():
        if request.get(name) is None:
            continue
        value = _number(request[name], _option(name), "must be a finite number")
        if measure == "probability" and not 0.0 <= value <= 1.0:
            raise FaultRequestError(f"{_option(name)} is a probability: it must lie in [0, 1], got {value}")
        if measure != "probability" and not 0.0 <= value <= MAX_DELAY_MS:
            raise FaultRequestError(f"{_option(name)} must be >= 0 and at most {MAX_DELAY_MS:g} ms, got {value:g}")
        changes[name] = value
    if request.get("cut_s") is not None:
        cut = _number(request["cut_s"], "--cut-s", "must be a positive duration in seconds")
        if not 0.0 < cut <= MAX_CUT_S:
            raise FaultRequestError(f"--cut-s must be a positive duration in seconds, at most {MAX_CUT_S:g}, got "
                                    f"{cut:g}")
        changes["cut_s"] = cut
    if request.get("weight_scale") is not None:
        scale = _number(request["weight_scale"], "--weight-scale", "must be a number (finite)")
        if abs(scale) > MAX_WEIGHT_SCALE:
            raise FaultRequestError(f"--weight-scale must lie within +-{MAX_WEIGHT_SCALE:g}, got {scale:g}")
        changes["weight_scale"] = scale  # its range is LinkFaults.set_runtime's (Assumption 2)
    if not changes:
        options = " ".join(_option(name) for name in (*KNOBS, "weight_scale", "cut_s"))
        raise FaultRequestError(f"nothing to set: give at least one of {options}")
    return edges, changes


def describe_edges(faults: LinkFaults, now_s: float) -> list[dict[str, Any]]:
    """Every edge's faults at ``now_s``: nominal and current weight, runtime scale, network fault in force."""
    edges = []
    for name in sorted(faults.edges):
        f = faults.edges[name]
        network = f.network_at(now_s)
        edges.append({
            "edge": name, "nominal_weight": f.edge.weight, "weight_now": f.weight(now_s),
            "runtime_weight_scale": f.runtime_scale,
            "network_now": None if network is None else {
                **{k: getattr(network, k) for k in KNOBS}, "cut": network.cut,
                "until_s": None if math.isinf(network.stop_s) else network.stop_s,
            },
            "scheduled_weight_faults": [wf.kind for wf, _ in f.weight_faults],
        })
    return edges


class FaultAdmin:
    """The handler of the ``proxy/faults`` queryable.

    Args:
        faults: the run's link faults, changed in place.
        lock: guards ``faults``; the proxy holds it too while it reads them to forward.
        now_s: the run's time, called as ``now_s() -> float`` (a runtime fault starts then).
        describe: the proxy's description, called as ``describe() -> dict``, sent back with every reply.
        publish_event: called as ``publish_event(event)`` with every change, once recorded.
        persist: called as ``persist(state)`` (under ``lock``) with ``state()`` after every change, before the
            reply: a request answered ok survives the proxy (``restore``).
    """

    def __init__(self, faults: LinkFaults, lock: threading.Lock, *, now_s: Callable[[], float],
                 describe: Callable[[], dict[str, Any]], publish_event: Callable[[dict[str, Any]], None],
                 persist: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.faults = faults
        self.lock = lock
        self.events: list[dict[str, Any]] = []
        self._now_s = now_s
        self._describe = describe
        self._publish_event = publish_event
        self._persist = persist

    def state(self) -> dict[str, Any]:
        """What a restarted proxy needs (plain JSON): the runtime faults and the recent events."""
        return {"version": STATE_VERSION, "faults": self.faults.runtime_state(), "events": self.events[-50:]}

    def restore(self, state: dict[str, Any]) -> dict[str, Any]:
        """Take back a ``state()`` (a previous incarnation's, under ``lock``); returns the ``restore`` event,
        recorded but not published (the caller publishes it once someone listens). Raises FaultRequestError
        on a state this run cannot take, changing nothing."""
        if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
            raise FaultRequestError(f"runtime fault state: not version {STATE_VERSION}")
        events = state.get("events", [])
        if not isinstance(events, list) or not all(isinstance(e, dict) for e in events):
            raise FaultRequestError("runtime fault state: events are not a list of objects")
        edges = self.faults.restore_runtime(state.get("faults", {}))
        now = self._now_s()
        self.events = [*events, {"t_s": round(now, 6), "op": "restore", "edges": edges,
                                 "changes": self.faults.runtime_state()}]
        log.warning("runtime faults restored at t=%.3f s on %s", now, ",".join(edges) or "no edge")
        return self.events[-1]

    def handle(self, payload: bytes) -> bytes:
        """One request (JSON bytes) -> its reply (JSON bytes); a refused request changes nothing."""
        try:
            request = json.loads(payload.decode() or "{}")
            if not isinstance(request, dict):
                raise FaultRequestError("a request is a JSON object")
            op = request.get("op", "list")
            with self.lock:
                if op == "list":
                    return json.dumps({"ok": True, **self._describe()}).encode()
                if op == "set":
                    self.set(request)
                elif op == "clear":
                    self.clear(request)
                else:
                    raise FaultRequestError(f"unknown op {op!r} (list, set, clear)")
                return json.dumps({"ok": True, **self._describe()}).encode()
        except (FaultRequestError, ValueError) as exc:
            return json.dumps({"ok": False, "error": str(exc)}).encode()
        except RecursionError:  # e.g. b"[" * 100000: json's parser recurses
            return json.dumps({"ok": False, "error": "the request nests too deeply"}).encode()

    def set(self, request: dict[str, Any]) -> None:
        """Apply a ``set`` request (under ``self.lock``); raises FaultRequestError, changing nothing."""
        now = self._now_s()
        edges, changes = parse_fault_request(request, self.faults)
        knobs = {k: v for k, v in changes.items() if k in KNOBS}
        self.faults.set_runtime(edges, weight_scale=changes.get("weight_scale"), knobs=knobs,
                                cut_s=changes.get("cut_s"), now_s=now)
        self._event("set", edges, changes, now)

    def clear(self, request: dict[str, Any]) -> None:
        """Apply a ``clear`` request (under ``self.lock``): the edge's runtime faults are gone."""
        edge = request.get("edge")
        if not isinstance(edge, str):
            raise FaultRequestError(f"an edge is J-I (or all), got {edge!r}")
        edges = sorted(self.faults.edges) if edge == "all" else [edge]
        self.faults.clear_runtime(edges)  # raises on an unknown edge, changing nothing
        self._event("clear", edges, {}, self._now_s())

    def _event(self, op: str, edges: list[str], changes: dict[str, Any], now: float) -> None:
        event = {"t_s": round(now, 6), "op": op, "edges": edges, "changes": changes}
        self.events.append(event)
        log.warning("fault %s at t=%.3f s on %s: %s", op, now, ",".join(edges), changes or "-")
        if self._persist is not None:
            self._persist(self.state())
        self._publish_event(event)
