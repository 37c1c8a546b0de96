"""The fault-injecting proxy: the swarm's Zenoh router, the channel of every edge, and the lockstep clock.

For every directed edge (j, i) of the scenario (pinning edges (0, i) included) the proxy takes what node j
publishes on ``tx/<j>``, validates it, decides its fate on that link (``sim.network.fate``: loss, delay with
jitter, duplication, reordering, outage, corruption) and delivers it on ``rx/<i>/<j>`` stamped with the edge's
weight at forwarding time (the paper's faulty weight a_ij^f(t), eq. 4). Faults come from the scenario's
schedule and from ``swarm fault`` requests on the ``proxy/faults`` queryable; every change is logged with
its time and published on ``proxy/events``.

Time (DESIGN section 3):
  lockstep  the proxy is the clock, one per participant (conservative synchronisation, no global barrier):
            participant i may do tick k + 1 once it and each of its in-neighbours has sent its tick-k estimate,
            since everything due to i by tick k + 1 was sent at tick k or before. The proxy then sends
            ``rx/<i>/clock`` (k + 1) with those deliveries inside it. Participants therefore run up to
            ``LOCKSTEP_WINDOW_MPC_PERIODS`` MPC periods apart (the window bounds the leader, which has no
            in-neighbour, and the proxy's queues), and a participant's inputs, hence the run's log, are the
            same whatever the interleaving. Delays count in ticks. Participants that die (their liveliness token
            goes) leave the tick set; a (re)starting participant sends ``join`` and is resynchronised at the
            slowest participant's tick.
  realtime  forward on receipt, or at receipt + delay from a timer heap; the run's monotonic clock is shared
            through ``--epoch`` (one host; see docs/architecture.md for several).
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from agents import wire
from agents.bus import DEFAULT_ENDPOINT, Bus, KeySpace
from agents.errors import SwarmError, WireError
from agents.runtime import EPOCH_FROM_LAUNCHER, EPOCH_HELP, await_epoch, epoch_argument
from agents.scenario import NetworkFault, Scenario, load_scenario
from sim.faults import FaultRequestError, LinkFaults
from sim.network import fate

LOCKSTEP_WINDOW_MPC_PERIODS = 2
"""Lockstep: how far (in MPC periods) a participant may run ahead of the slowest one. Wider lets the ticks that
solve the MPC overlap with others' cheap ticks; it also bounds the proxy's queues."""

log = logging.getLogger("swarm.proxy")

NETWORK_FIELDS = ("drop", "delay_ms", "jitter_ms", "duplicate", "reorder", "corrupt")
# What ``fate`` decides on an edge with no network fault in force: computed by ``fate`` itself (it draws nothing
# for an ideal link), so the forwarding fast path below cannot drift from it.
IDEAL_FATE = fate(None, np.random.default_rng(0))


@dataclass
class ProxyStats:
    """Counters the proxy reports (status table, summary.json ``messages``)."""

    received: int = 0
    forwarded: int = 0
    dropped_by_fault: dict[str, int] = field(default_factory=dict)
    dropped_by_edge: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    corrupted: int = 0
    duplicated: int = 0
    undeliverable: int = 0
    """Lockstep: deliveries discarded because their participant was out of the tick set (gone, silent), or
    older ones of a source that would not fit in one clock message (the follower keeps only the newest)."""

    def as_dict(self) -> dict[str, Any]:
        return {
            "received": self.received, "forwarded": self.forwarded, "dropped_by_fault": dict(self.dropped_by_fault),
            "dropped_by_edge": dict(self.dropped_by_edge),
            "rejected": dict(self.rejected), "corrupted": self.corrupted, "duplicated": self.duplicated,
            "undeliverable": self.undeliverable,
        }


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
    for name in NETWORK_FIELDS:
        if request.get(name) is None:
            continue
        value = request[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise FaultRequestError(f"--{name.replace('_', '-')} must be a finite number, got {value!r}")
        if name in ("drop", "duplicate", "reorder", "corrupt") and not 0.0 <= value <= 1.0:
            raise FaultRequestError(f"--{name} is a probability: it must lie in [0, 1], got {value}")
        if name in ("delay_ms", "jitter_ms") and value < 0.0:
            raise FaultRequestError(f"--{name.replace('_', '-')} must be >= 0, got {value}")
        changes[name] = float(value)
    if request.get("cut_s") is not None:
        cut = request["cut_s"]
        if isinstance(cut, bool) or not isinstance(cut, (int, float)) or not math.isfinite(cut) or cut <= 0.0:
            raise FaultRequestError(f"--cut-s must be a positive duration in seconds, got {cut!r}")
        changes["cut_s"] = float(cut)
    if request.get("weight_scale") is not None:
        scale = request["weight_scale"]
        if isinstance(scale, bool) or not isinstance(scale, (int, float)):
            raise FaultRequestError(f"--weight-scale must be a number, got {scale!r}")
        changes["weight_scale"] = float(scale)
    if not changes:
        raise FaultRequestError("nothing to set: give at least one of --drop --delay-ms --jitter-ms "
                                "--weight-scale --cut-s --duplicate --reorder --corrupt")
    return edges, changes


class Proxy:
    """The proxy's state and loop; ``run`` until stopped."""

    def __init__(self, scenario: Scenario, bus: Bus, keys: KeySpace, *, mode: str, seed: int,
                 duration_s: float, epoch: float, join_timeout_s: float = 120.0, tick_timeout_s: float = 10.0,
                 awaited: frozenset[str] = frozenset()):
        self.scenario = scenario
        self.bus = bus
        self.keys = keys
        self.mode = mode
        self.seed = seed
        self.step_s = scenario.timing.observer_step_s
        self.total_ticks = round(duration_s / self.step_s)
        self.epoch = epoch
        self.join_timeout_s = join_timeout_s
        # Lockstep: liveliness tokens (besides the participants' joins) that must be up before tick 0, e.g. the
        # recorder's: its subscriptions are declared before its token, so from then on it misses no status.
        self.awaited = set(awaited)
        self.tick_timeout_s = tick_timeout_s
        self.faults = LinkFaults(scenario, seed)
        self.fault_lock = threading.Lock()
        self.stats = ProxyStats()
        self.events: list[dict[str, Any]] = []
        self.out_edges: dict[int, list[str]] = {}
        self.out_nodes: dict[int, list[int]] = {}
        self.in_nodes: dict[int, list[int]] = {}
        self.edge_ends: dict[str, tuple[int, int]] = {}  # edge name -> (source, target), not parsed per message
        for e in scenario.edges:
            self.out_edges.setdefault(e.source, []).append(e.name)
            self.out_nodes.setdefault(e.source, []).append(e.target)
            self.in_nodes.setdefault(e.target, []).append(e.source)
            self.edge_ends[e.name] = (e.source, e.target)
        # rx/<i>/<j> of every edge, built once: forwarding is the per-message hot path (bench/swarm.py).
        self.rx_keys = {e.name: keys.rx(e.target, e.source) for e in scenario.edges}
        self.rngs = {name: np.random.default_rng([seed, f.edge.source, f.edge.target, 7])
                     for name, f in self.faults.edges.items()}
        # Per edge, like the fates: in lockstep an edge's messages come in tick order, whatever the interleaving
        # of the participants, so the corrupted bytes are reproducible.
        self.corrupt_rngs = {name: np.random.default_rng([seed, f.edge.source, f.edge.target, 99])
                             for name, f in self.faults.edges.items()}
        self.decoder = wire.EstimateDecoder(scenario.leader_initial_state.shape[0])
        self.participants = set(range(0, scenario.num_followers + 1))
        # Both modes validate and route samples on Zenoh's threads as they arrive (no queue and no hand-off to
        # another thread per message). This lock serialises them (the router has several threads) with the
        # main thread, which in realtime forwards delayed messages (the heap) and publishes the proxy's status,
        # and in lockstep is only the watchdog of joins and silent participants.
        self.lock = threading.Lock()
        self.finished = threading.Event()  # lockstep: the end clocks are sent (or the participants never joined)
        self.wake = threading.Event()
        self.stop_event = threading.Event()
        self.stop_reason = "end of run"
        self.tick = -1  # lockstep: the slowest participant's tick (-1 until all have joined)
        self._order = itertools.count()
        self._pending: list[tuple[float, int, str, bytes]] = []  # realtime: (due time, order, edge, estimate bytes)
        # Lockstep, per participant: deliveries waiting for it (due tick, order, edge, bytes), the tick of its
        # last clock, the tick of its last estimate, and when that clock was sent (the watchdog's).
        self._queues: dict[int, list[tuple[int, int, str, bytes]]] = {}
        self.node_tick: dict[int, int] = {}
        self.done_tick: dict[int, int] = {}
        self.clock_sent_at: dict[int, float] = {}
        self.active: set[int] = set()  # in the tick set
        self.ended: set[int] = set()  # sent the end of the run
        self.window_ticks = max(1, LOCKSTEP_WINDOW_MPC_PERIODS * scenario.timing.ticks_per_mpc)
        self.ticking_since = 0.0
        self.joined: set[int] = set()
        self.join_incarnation: dict[int, int] = {}

    # ---------------------------------------------------------------------------------------------- time
    def now_s(self) -> float:
        """The run's time: the tick's time in lockstep, the shared monotonic clock in realtime."""
        if self.mode == "lockstep":
            return max(0, self.tick) * self.step_s
        return time.monotonic() - self.epoch

    # ------------------------------------------------------------------------------------------- admin
    def handle_admin(self, payload: bytes) -> bytes:
        """The ``proxy/faults`` queryable: JSON requests {op: list|set|clear, ...}."""
        try:
            request = json.loads(payload.decode() or "{}")
            if not isinstance(request, dict):
                raise FaultRequestError("a request is a JSON object")
            op = request.get("op", "list")
            with self.fault_lock:
                if op == "list":
                    return json.dumps({"ok": True, **self.describe()}).encode()
                if op == "set":
                    self._set(request)
                elif op == "clear":
                    self._clear(request)
                else:
                    raise FaultRequestError(f"unknown op {op!r} (list, set, clear)")
                return json.dumps({"ok": True, **self.describe()}).encode()
        except (FaultRequestError, ValueError) as exc:
            return json.dumps({"ok": False, "error": str(exc)}).encode()

    def _set(self, request: dict[str, Any]) -> None:
        now = self.now_s()
        edges, changes = parse_fault_request(request, self.faults)
        network = None
        net_changes = {k: v for k, v in changes.items() if k in NETWORK_FIELDS or k == "cut_s"}
        if net_changes:
            # Merge with what is already set at runtime on the (first) edge; a cut lasts cut_s from now.
            base = self.faults.edges[edges[0]].runtime_network or NetworkFault(edge=edges[0], start_s=now)
            fields = {k: v for k, v in net_changes.items() if k != "cut_s"}
            network = replace(base, start_s=now, **fields)
            if "cut_s" in net_changes:
                network = replace(network, cut=True, stop_s=now + net_changes["cut_s"])
        self.faults.set_runtime(edges, weight_scale=changes.get("weight_scale"), network=network)
        self._event("set", edges, changes, now)

    def _clear(self, request: dict[str, Any]) -> None:
        edge = request.get("edge")
        edges = sorted(self.faults.edges) if edge == "all" else [edge]
        self.faults.clear_runtime(edges)  # raises on an unknown edge, changing nothing
        self._event("clear", edges, {}, self.now_s())

    def _event(self, op: str, edges: list[str], changes: dict[str, Any], now: float) -> None:
        event = {"t_s": round(now, 6), "op": op, "edges": edges, "changes": changes}
        self.events.append(event)
        log.warning("fault %s at t=%.3f s on %s: %s", op, now, ",".join(edges), changes or "-")
        self.bus.put(self.keys.events, wire.encode_map("event", event))

    def describe(self) -> dict[str, Any]:
        now = self.now_s()
        edges = []
        for name in sorted(self.faults.edges):
            f = self.faults.edges[name]
            network = f.network_at(now)
            edges.append({
                "edge": name, "nominal_weight": f.edge.weight, "weight_now": f.weight(now),
                "runtime_weight_scale": f.runtime_scale,
                "network_now": None if network is None else {
                    **{k: getattr(network, k) for k in NETWORK_FIELDS}, "cut": network.cut,
                    "until_s": None if math.isinf(network.stop_s) else network.stop_s,
                },
                "scheduled_weight_faults": [wf.kind for wf, _ in f.weight_faults],
            })
        return {"t_s": now, "mode": self.mode, "tick": self.tick, "edges": edges, "events": self.events[-50:],
                "stats": self.stats.as_dict()}

    # ---------------------------------------------------------------------------------------- forwarding
    def _reject(self, reason: str) -> None:
        self.stats.rejected[reason] = self.stats.rejected.get(reason, 0) + 1

    def _route(self, source: int, payload: bytes, now: float, tick: int = -1) -> None:
        """Decide the fate of a validated estimate on each out-edge of its source (lockstep: of its ``tick``)."""
        for name in self.out_edges.get(source, []):
            with self.fault_lock:
                network = self.faults.edges[name].network_at(now)
                outcome = IDEAL_FATE if network is None else fate(network, self.rngs[name])
            if not outcome.delays_s:
                self.stats.dropped_by_fault[outcome.reason] = self.stats.dropped_by_fault.get(outcome.reason, 0) + 1
                self.stats.dropped_by_edge[name] = self.stats.dropped_by_edge.get(name, 0) + 1
                continue
            body = self._corrupt(payload, name) if outcome.corrupt else payload
            self.stats.duplicated += len(outcome.delays_s) - 1
            for delay_s in outcome.delays_s:
                if self.mode == "lockstep":
                    due = tick + 1 + max(0, math.ceil(delay_s / self.step_s - 1e-9))
                    target = self.edge_ends[name][1]
                    if target not in self.active:
                        self.stats.undeliverable += 1  # it gets no clock to carry it; restarted, it starts fresh
                        continue
                    heapq.heappush(self._queues.setdefault(target, []), (due, next(self._order), name, body))
                elif delay_s <= 0.0:
                    self._forward(name, body, now)
                else:
                    heapq.heappush(self._pending, (now + delay_s, next(self._order), name, body))

    def _corrupt(self, payload: bytes, edge_name: str) -> bytes:
        self.stats.corrupted += 1
        data = bytearray(payload)
        rng = self.corrupt_rngs[edge_name]
        for index in rng.integers(0, len(data), size=max(1, len(data) // 50)):
            data[int(index)] ^= 0xFF
        return bytes(data)

    def _delivery(self, edge_name: str, payload: bytes, forward_s: float) -> bytes:
        """The rx message of an estimate on an edge, stamped with the edge's weight at forwarding time."""
        with self.fault_lock:
            weight = self.faults.weight(edge_name, forward_s)
        self.stats.forwarded += 1
        return wire.encode_delivery(edge_name, weight, forward_s, payload)

    def _forward(self, edge_name: str, payload: bytes, forward_s: float) -> None:
        # Not express: under load Zenoh then writes the deliveries queued behind a busy link in one go. Measured
        # (bench/swarm.py --only proxy): 70 against 79-96 us of proxy CPU per delivery to a subscriber, receiver
        # rate 18-19k against 13k msg/s, the same added latency p50 (0.2-0.35 ms) on an idle link.
        self.bus.put(self.rx_keys[edge_name], self._delivery(edge_name, payload, forward_s), express=False)

    def _accept(self, key: str, payload: bytes) -> tuple[str, int, Any] | None:
        """Validate a tx sample; returns (kind, source, decoded) or None (counted)."""
        self.stats.received += 1
        try:
            node = int(key.rsplit("/", 1)[1])
        except ValueError:
            self._reject("source")
            return None
        if node not in self.participants:
            self._reject("source")
            return None
        try:
            kind, obj = wire.peek_kind(payload)
            if kind == "join":
                if obj.get("src") != node:
                    raise WireError("source", "join from another node's key")
                incarnation = obj.get("inc")
                if isinstance(incarnation, bool) or not isinstance(incarnation, int):
                    raise WireError("type", "join without an integer incarnation")
                # A restarted sender has a larger incarnation; an older one is a replay. Estimates keep their
                # (incarnation, sequence) order across joins, so a replayed join cannot reopen old sequences.
                if incarnation < self.join_incarnation.get(node, -1):
                    raise WireError("stale", f"join of an older incarnation of node {node}")
                self.join_incarnation[node] = incarnation
                return "join", node, obj
            return "est", node, self.decoder.decode(payload, node, obj=obj)
        except WireError as exc:
            self._reject(exc.reason)
            return None

    # --------------------------------------------------------------------------------------------- loops
    def on_alive(self, key: str, alive: bool) -> None:
        name = key.rsplit("/", 1)[1]
        if not name.isdigit():
            if name in self.awaited and alive and self.mode == "lockstep":
                with self.lock:
                    self.awaited.discard(name)
                    self._maybe_start()
            return
        node = int(name)
        if alive:
            return
        with self.lock:
            if self.mode == "lockstep" and self.tick >= 0 and node in self.active - self.ended:
                log.warning("tick %d: participant %d is gone (liveliness): leaving it out", self.node_tick[node],
                            node)
                self._leave_out({node})

    def on_tx_realtime(self, key: str, payload: bytes) -> None:
        """Realtime: validate and route one tx sample at once (on Zenoh's thread)."""
        with self.lock:
            now = self.now_s()
            accepted = self._accept(key, payload)
            if accepted is not None and accepted[0] == "est":
                due_before = self._pending[0][0] if self._pending else math.inf
                self._route(accepted[1], payload, now)
                if self._pending and self._pending[0][0] < due_before:
                    self.wake.set()  # an earlier delayed delivery: the loop must wake sooner

    def on_tx_lockstep(self, key: str, payload: bytes) -> None:
        """Lockstep: take one tx sample on Zenoh's thread, and send the clocks it makes due at once.

        The tick loop is this callback: no hand-off to another thread per message. On this VM every thread
        wake-up costs 0.1-0.4 ms of CPU, and a tick brings one message per participant (docs/performance.md).
        """
        with self.lock:
            if self.finished.is_set() or self.stop_event.is_set():
                return
            accepted = self._accept(key, payload)
            if accepted is None:
                return
            kind, node, decoded = accepted
            if self.tick < 0:  # phase 1: every participant says it is there
                if kind == "join":
                    self.joined.add(node)
                    self._maybe_start()
                return
            if kind == "join":
                self._rejoin(node)
                return
            if node not in self.active or decoded.tick != self.node_tick[node]:
                self._reject("stale")
                return
            if self.done_tick[node] == decoded.tick:
                return  # a duplicate of this tick's estimate
            self.done_tick[node] = decoded.tick
            self._route(node, payload, decoded.tick * self.step_s, decoded.tick)
            self._advance({node, *self.out_nodes.get(node, ())})

    def _maybe_start(self) -> None:
        """Tick 0 once every participant has joined and every awaited token is up (under ``self.lock``)."""
        if self.tick >= 0 or self.joined != self.participants or self.awaited:
            return
        log.info("lockstep: all %d participants joined: tick 0", len(self.joined))
        self.ticking_since = time.monotonic()
        self.tick = 0
        for each in sorted(self.participants):
            self.active.add(each)
            self.done_tick[each] = -1
            self._send_clock(each, 0)

    def _rejoin(self, node: int) -> None:
        """A (re)started participant: its next clock, at its own tick if it is still in the tick set (its
        previous process died before its liveliness did), else at the slowest participant's."""
        if node in self.ended:
            self._send_clock(node, self.total_ticks, end=True)
            return
        if node not in self.active:
            self.active.add(node)
            self.node_tick[node] = self.tick
            self.done_tick[node] = self.tick - 1
        log.warning("tick %d: participant %d (re)joined", self.node_tick[node], node)
        self._send_clock(node, self.node_tick[node])

    def _leave_out(self, nodes: set[int]) -> None:
        """Take ``nodes`` out of the tick set: nobody waits for them any more (under ``self.lock``)."""
        self.active -= nodes
        waiting = set()
        for node in nodes:
            waiting.update(self.out_nodes.get(node, ()))
            self.stats.undeliverable += len(self._queues.pop(node, []))
        self._advance(waiting)

    def _ready(self, node: int) -> bool:
        """Whether ``node`` may do its next tick: it and its active in-neighbours are done with its current one,
        and the next is inside the window over the slowest participant."""
        tick = self.node_tick[node]
        if self.done_tick[node] < tick or tick + 1 > self.tick + self.window_ticks:
            return False
        return all(self.done_tick[j] >= tick for j in self.in_nodes.get(node, ()) if j in self.active)

    def _advance(self, candidates: set[int]) -> None:
        """Send every clock that has become due among ``candidates`` and, when the slowest participant moves,
        among those the window held back (under ``self.lock``)."""
        while True:
            for node in sorted(candidates):
                if node not in self.active or node in self.ended or not self._ready(node):
                    continue
                if self.node_tick[node] >= self.total_ticks:
                    self.ended.add(node)
                    self._send_clock(node, self.total_ticks, end=True)
                    continue
                self._deliver_and_tick(node)
            # Always: the slowest may have moved without any candidate (it left the tick set, or it ended).
            running = [self.node_tick[n] for n in self.active if n not in self.ended]
            slowest = min(running) if running else self.total_ticks
            if slowest <= self.tick:
                break
            if slowest // self.scenario.timing.ticks_per_mpc > self.tick // self.scenario.timing.ticks_per_mpc:
                self.bus.put(self.keys.status("proxy"), wire.encode_map("proxy", self.describe()))
            self.tick = slowest
            candidates = {n for n in self.active if n not in self.ended and self.done_tick[n] == self.node_tick[n]}
        if self.active <= self.ended and not self.finished.is_set():
            self._finish()

    def _deliver_and_tick(self, node: int) -> None:
        """Clock k + 1 of ``node`` with what is due to it by then, stamped at forwarding time t_k.

        Each participant's deliveries of the tick travel inside its clock message (one message per participant
        per tick instead of one per edge: the tick's cost is per-message overhead); each delivery is the same
        rx message, validated the same way, as on rx/<i>/<j> in realtime.
        """
        tick = self.node_tick[node]
        forward_s = tick * self.step_s
        due: list[tuple[str, bytes]] = []
        queue = self._queues.get(node, [])
        while queue and queue[0][0] <= tick + 1:
            _, _, name, body = heapq.heappop(queue)
            due.append((name, body))
        if sum(len(body) for _, body in due) > wire.MAX_MESSAGE_BYTES // 2:
            # Too many for one message (long delays, duplicates): the newest of each source, which is all the
            # follower keeps (the observer holds the last value of each in-edge).
            newest = {name: (name, body) for name, body in due}
            self.stats.undeliverable += len(due) - len(newest)
            due = list(newest.values())
        bundle: dict[str, list[bytes]] = {}
        for name, body in due:
            bundle.setdefault(str(self.edge_ends[name][0]), []).append(self._delivery(name, body, forward_s))
        self._send_clock(node, tick + 1, bundle)

    def _finish(self) -> None:
        """Every participant has done the last tick (or left): the end clocks, and the run's figure."""
        for node in sorted(self.participants - self.ended):
            self._send_clock(node, self.total_ticks, end=True)
        self.stop_reason = "end of run"
        self.tick = self.total_ticks
        self.finished.set()
        wall = time.monotonic() - self.ticking_since
        simulated = self.total_ticks * self.step_s
        log.info("lockstep: %d ticks (%.1f s simulated) in %.2f s: %.1fx real time", self.total_ticks, simulated,
                 wall, simulated / wall if wall > 0 else math.inf)

    def run(self) -> None:
        """Serve until the end of the run (lockstep) or until stopped."""
        on_tx = self.on_tx_lockstep if self.mode == "lockstep" else self.on_tx_realtime
        self.bus.subscribe(f"{self.keys.root}/tx/*", on_tx)
        self.bus.watch_alive(f"{self.keys.root}/alive/*", self.on_alive)
        self.bus.serve(self.keys.faults, self.handle_admin)
        self.bus.token(self.keys.alive("proxy"))
        log.info("proxy up: mode %s, %d edges, endpoint %s, keys %s/**", self.mode, len(self.faults.edges),
                 self.bus.endpoint, self.keys.root)
        if self.mode == "lockstep":
            self._watch_lockstep()
        else:
            self._run_realtime()

    def _run_realtime(self) -> None:
        """Forward delayed deliveries when due and publish the status every second (the rest is on_tx_realtime)."""
        last_stats = -math.inf
        while not self.stop_event.is_set():
            with self.lock:
                now = self.now_s()
                while self._pending and self._pending[0][0] <= now:
                    _, _, name, body = heapq.heappop(self._pending)
                    self._forward(name, body, now)
                timeout = min(0.05, self._pending[0][0] - now) if self._pending else 0.05
                self.wake.clear()
                status = None
                if now - last_stats >= 1.0:
                    last_stats = now
                    status = wire.encode_map("proxy", self.describe())
            if status is not None:
                self.bus.put(self.keys.status("proxy"), status)
            self.wake.wait(max(0.0, timeout))

    def _watch_lockstep(self) -> None:
        """The lockstep watchdog (the ticks themselves run in ``on_tx_lockstep``): give up on participants that
        never join, and leave out of the tick set those that stop answering their clock."""
        deadline = time.monotonic() + self.join_timeout_s
        while not self.stop_event.is_set() and not self.finished.wait(0.2):
            with self.lock:
                now = time.monotonic()
                if self.tick < 0:
                    if now > deadline:
                        missing = sorted(self.participants - self.joined)
                        self.stop_reason = (f"participants {missing} never joined" if missing else
                                            f"{', '.join(sorted(self.awaited))} never came up")
                        log.error("lockstep: %s", self.stop_reason)
                        self.finished.set()
                    continue
                silent = {n for n in self.active - self.ended if self.done_tick[n] < self.node_tick[n]
                          and now - self.clock_sent_at[n] > self.tick_timeout_s}
                if silent:
                    log.warning("tick %d: no estimate from %s in %.0f s: leaving them out", self.tick,
                                sorted(silent), self.tick_timeout_s)
                    self._leave_out(silent)

    def _send_clock(self, node: int, tick: int, bundle: dict[str, list[bytes]] | None = None,
                    end: bool = False) -> None:
        # Each clock echoes the incarnation its participant joined with: a participant takes no clock that was
        # not meant for this run of it (a blind forgery, or one left over from before a restart).
        self.node_tick[node] = tick
        self.clock_sent_at[node] = time.monotonic()
        body = {"tick": tick, "t": tick * self.step_s, "end": end, "rx": bundle or {},
                "inc": self.join_incarnation.get(node)}
        self.bus.put(self.keys.rx_clock(node), wire.encode_map("clock", body))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm proxy", description="The fault-injecting Zenoh router of a swarm.")
    p.add_argument("--scenario", required=True)
    p.add_argument("--run", required=True, help="run id (key space <prefix>/<run>)")
    p.add_argument("--prefix", default="swarm")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--listen", default=DEFAULT_ENDPOINT, help="endpoint of the embedded router")
    p.add_argument("--router", help="use an external router at this endpoint instead of embedding one")
    p.add_argument("--seed", type=int)
    p.add_argument("--duration", type=float)
    p.add_argument("--epoch", type=epoch_argument, help=EPOCH_HELP)
    p.add_argument("--await", dest="awaited", action="append", default=[], metavar="NAME",
                   help="lockstep: also wait for the liveliness token alive/NAME before tick 0 (e.g. recorder)")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    """`swarm proxy`. Realtime ``--epoch launcher`` (how `swarm up` starts it): route as the router at once, but
    start the proxy's own clock (forwarding, fault schedules) only when the launcher has fixed the epoch."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s proxy %(levelname)s %(message)s")
    scenario = load_scenario(args.scenario)
    keys = KeySpace(args.prefix, args.run)
    endpoint = args.router or args.listen
    # Zenoh's thread pools even as a client of an external router: the proxy forwards and sends the clocks from
    # its callbacks, many messages per callback (agents/bus.py: make_config).
    with Bus(endpoint, router=args.router is None, single_thread=False) as bus:
        from_launcher = args.epoch == EPOCH_FROM_LAUNCHER
        epoch = args.epoch if isinstance(args.epoch, float) else time.monotonic()
        if from_launcher and args.mode == "realtime":
            early_stop = threading.Event()
            signal.signal(signal.SIGTERM, lambda _signum, _frame: early_stop.set())
            signal.signal(signal.SIGINT, lambda _signum, _frame: early_stop.set())
            try:
                awaited = await_epoch(bus, keys, early_stop)
            except SwarmError as exc:
                log.error("proxy: %s", exc)
                return 1
            if awaited is None:
                log.info("proxy stopping before the run started (signal)")
                return 0
            epoch = awaited
        proxy = Proxy(scenario, bus, keys, mode=args.mode,
                      seed=scenario.seed if args.seed is None else args.seed,
                      duration_s=args.duration or scenario.timing.duration_s,
                      epoch=epoch, awaited=frozenset(args.awaited))

        def stop(signum: int, _frame: object) -> None:
            proxy.stop_reason = f"signal {signal.Signals(signum).name}"
            proxy.stop_event.set()

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        proxy.run()
        if proxy.stop_reason != "end of run" and not proxy.stop_event.is_set():
            log.error("proxy stopping: %s", proxy.stop_reason)
            return 1
        if proxy.mode == "lockstep" and not proxy.stop_event.is_set():
            # Stay up (as the router) until the launcher stops us, so the others can finish and report.
            proxy.stop_event.wait()
        log.info("proxy stopping: %s; %s", proxy.stop_reason, json.dumps(proxy.stats.as_dict()))
        bus.put(keys.status("proxy"), wire.encode_map("proxy", proxy.describe()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
