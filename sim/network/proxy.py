"""The fault-injecting proxy: the swarm's Zenoh router, the channel of every edge, and the lockstep clock.

For every directed edge (j, i) of the scenario (pinning edges (0, i) included) the proxy takes what node j
publishes on ``tx/<j>``, validates it, decides its fate on that link (``sim.network.fate``: loss, delay with
jitter, duplication, reordering, outage, corruption) and delivers it on ``rx/<i>/<j>`` stamped with the edge's
weight at forwarding time (the paper's faulty weight a_ij^f(t), eq. 4). Faults come from the scenario's
schedule (``sim.network.faults``) and from ``swarm fault`` requests on the ``proxy/faults`` queryable
(``sim.network.admin``); every change is logged with its time and published on ``proxy/events``.

Time:
  lockstep  the proxy is the clock, one per participant (``sim.network.lockstep``: conservative
            synchronisation, no global barrier). Participant i gets ``rx/<i>/clock`` (k + 1), with its
            deliveries due by then inside it, once it and each of its in-neighbours has sent its tick-k estimate.
            Delays count in ticks. Participants that die (their liveliness token goes) or stop answering leave
            the tick set; a (re)starting participant sends ``join`` and is resynchronised at the slowest
            participant's tick.
  realtime  forward on receipt, or at receipt + delay from a timer heap; the run's monotonic clock is shared
            through ``--epoch`` (one host; see docs/architecture.md for several).
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents import wire
from agents.bounds import Plausibility, estimate_decoder
from agents.bus import Bus, KeySpace
from agents.errors import WireError
from agents.kinds import Mode
from agents.realtime import CLOCK_OFFSET_BOUND_S
from agents.scenario import Scenario
from sim.network.admin import FaultAdmin, describe_edges
from sim.network.fate import CORRUPTION_STREAM, IDEAL_FATE, corrupt_bytes, due_tick, edge_rng, fate
from sim.network.faults import FaultRequestError, LinkFaults
from sim.network.lockstep import ClockTick, LockstepClock, Output
from sim.network.ratelimit import realtime_admission

log = logging.getLogger("swarm.proxy")

REALTIME_END_GRACE_S = 10.0
"""Realtime: the proxy ends this long after the run's end (the last estimates and final counters are through)."""

FAULT_STATE_ENV = "SWARM_PROXY_FAULT_STATE"
"""The file where the proxy keeps the faults set at runtime (`swarm up` names one in the run's directory): a
restarted proxy takes them back from it, so a cut set with `swarm fault` outlives a crash of the router."""


def save_fault_state(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` (JSON) to ``path`` atomically, mode 0600: a temporary file renamed over the old one, so a
    proxy killed mid-write leaves the previous state whole. (Rare: only at a `swarm fault` change.)"""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # also when an older temporary file had other permissions
        os.write(fd, json.dumps(state).encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def load_fault_state(path: Path) -> dict[str, Any] | None:
    """The state ``save_fault_state`` wrote, or None when there is none yet (a first start)."""
    try:
        state = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    return state if isinstance(state, dict) else {}


LOUD_REFUSALS = {
    "mode": "start every process of a run with the same --mode",
    "clock": f"CLOCK OFFSET: synchronise its host's clock; refused while over {CLOCK_OFFSET_BOUND_S} s ahead",
}
"""Refusals said loudly, once per node: each is a misconfigured process, not a message to count and forget."""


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
        """The counters as plain JSON values."""
        return {
            "received": self.received, "forwarded": self.forwarded, "dropped_by_fault": dict(self.dropped_by_fault),
            "dropped_by_edge": dict(self.dropped_by_edge),
            "rejected": dict(self.rejected), "corrupted": self.corrupted, "duplicated": self.duplicated,
            "undeliverable": self.undeliverable,
        }


class Proxy:
    """The proxy's state and loop; ``run`` until stopped.

    ``bus`` needs ``put`` to construct (tests pass a fake) and ``subscribe``, ``watch_alive``, ``serve`` and
    ``token`` to ``run``. ``awaited`` (lockstep): liveliness tokens besides the participants' joins that must be up
    before tick 0, e.g. the recorder's: its subscriptions are declared before its token, so from then on it
    misses no status.
    """

    def __init__(self, scenario: Scenario, bus: Bus, keys: KeySpace, *, mode: Mode, seed: int,
                 duration_s: float, epoch: float, join_timeout_s: float = 120.0, tick_timeout_s: float = 10.0,
                 awaited: frozenset[str] = frozenset(), fault_state: str | os.PathLike[str] | None = None):
        self.scenario = scenario
        self.bus = bus
        self.keys = keys
        self.mode = mode
        self.seed = seed
        self.observer_step_s = scenario.timing.observer_step_s
        self.duration_s = duration_s
        self.total_ticks = round(duration_s / self.observer_step_s)
        self.epoch = epoch
        self.join_timeout_s = join_timeout_s
        self.tick_timeout_s = tick_timeout_s
        self.faults = LinkFaults(scenario, seed)
        self.fault_lock = threading.Lock()
        if fault_state is None:
            fault_state = os.environ.get(FAULT_STATE_ENV) or None
        self.fault_state_path = None if fault_state is None else Path(fault_state)
        self.admin = FaultAdmin(self.faults, self.fault_lock, now_s=self.now_s, describe=self.describe,
                                publish_event=self._publish_event,
                                persist=None if self.fault_state_path is None else self._persist_faults)
        self.restored: dict[str, Any] | None = None
        """The ``restore`` event when this proxy took back a previous one's runtime faults."""
        self._restore_unpublished = False
        self.stats = ProxyStats()
        self.out_edges: dict[int, list[str]] = {}
        self.edge_ends: dict[str, tuple[int, int]] = {}  # edge name -> (source, target), not parsed per message
        for e in scenario.edges:
            self.out_edges.setdefault(e.source, []).append(e.name)
            self.edge_ends[e.name] = (e.source, e.target)
        # rx/<i>/<j> of every edge, built once: forwarding is the per-message hot path (python -m bench.swarm).
        self.rx_keys = {e.name: keys.rx(e.target, e.source) for e in scenario.edges}
        # The same per-edge streams as the reference loop's channels: in lockstep an edge's messages come in tick
        # order whatever the interleaving of the participants, so fates and corrupted bytes are reproducible.
        self.rngs = {name: edge_rng(seed, f.edge) for name, f in self.faults.edges.items()}
        self.corrupt_rngs = {name: edge_rng(seed, f.edge, CORRUPTION_STREAM) for name, f in self.faults.edges.items()}
        # The same bounds as the followers': a well-formed absurd estimate is refused before it is forwarded.
        self.decoder = estimate_decoder(Plausibility(scenario, max(duration_s, scenario.timing.duration_s)),
                                        duration_s, self.observer_step_s)
        self.rate_limit = realtime_admission(self.decoder, self.observer_step_s, self.now_s) if mode == Mode.REALTIME \
            else None
        self.participants = set(range(0, scenario.num_followers + 1))
        self._said: set[tuple[int, str]] = set()
        """(node, reason) of the refusals said loudly: once each (another --mode, a clock that runs ahead)."""
        self.clock = LockstepClock.for_scenario(scenario, self.total_ticks, awaited)
        # Both modes validate and route samples on Zenoh's threads as they arrive (no queue and no hand-off to
        # another thread per message). This lock serialises them (the router has several threads) with the
        # main thread, which in realtime forwards delayed messages (the heap) and publishes the proxy's status,
        # and in lockstep is only the watchdog of joins and silent participants.
        self.lock = threading.Lock()
        self.finished = threading.Event()  # lockstep: the end clocks are sent (or the participants never joined)
        self.wake = threading.Event()
        self.stop_event = threading.Event()
        self.stop_reason = "end of run"
        self._order = itertools.count()
        self._pending: list[tuple[float, int, str, bytes]] = []  # realtime: (due time, order, edge, estimate bytes)
        self.clock_sent_at: dict[int, float] = {}  # lockstep: when each participant's last clock went (watchdog)
        self.ticking_since: float | None = None  # lockstep: when tick 0 went (the run's real-time factor)
        self.join_incarnation: dict[int, int] = {}
        self._restore_faults()

    @property
    def tick(self) -> int:
        """Lockstep: the slowest participant's tick (-1 until all have joined, and in realtime)."""
        return self.clock.tick

    # ---------------------------------------------------------------------------------------------- time
    def now_s(self) -> float:
        """The run's time: the tick's time in lockstep, the shared monotonic clock in realtime."""
        if self.mode == Mode.LOCKSTEP:
            return max(0, self.tick) * self.observer_step_s
        return time.monotonic() - self.epoch

    def _publish_event(self, event: dict[str, Any]) -> None:
        self.bus.put(self.keys.events, wire.encode_map("event", event))

    def _persist_faults(self, state: dict[str, Any]) -> None:
        """After every runtime fault change (under the fault lock, before the reply)."""
        assert self.fault_state_path is not None
        try:
            save_fault_state(self.fault_state_path, {**state, "run": self.keys.root})
        except OSError as exc:  # the fault is in force; only a restart would lose it
            log.error("could not save the runtime faults to %s: %s", self.fault_state_path, exc)

    def _restore_faults(self) -> None:
        """A restarted proxy takes back the runtime faults its predecessor saved, before it routes anything."""
        if self.fault_state_path is None:
            return
        try:
            state = load_fault_state(self.fault_state_path)
            if state is None:
                return
            if state.get("run") != self.keys.root:  # another run's file: not ours to take
                raise FaultRequestError(f"saved for run {state.get('run')!r}, not {self.keys.root!r}")
            with self.fault_lock:
                self.restored = self.admin.restore(state)
        except (OSError, ValueError, FaultRequestError) as exc:
            log.error("runtime faults in %s not restored: %s", self.fault_state_path, exc)
            return
        # Published when the recorder is back on this router (on_alive): now nobody would hear it.
        self._restore_unpublished = True
        log.warning("restored the runtime faults of a previous proxy from %s: %s", self.fault_state_path,
                    json.dumps(self.restored["changes"]))

    def handle_admin(self, payload: bytes) -> bytes:
        """The ``proxy/faults`` queryable: JSON requests {op: list|set|clear, ...} (``sim.network.admin``)."""
        return self.admin.handle(payload)

    def describe(self, tick: int | None = None) -> dict[str, Any]:
        """The proxy's status: every edge's faults, the recent fault events, the counters (at ``tick`` in
        lockstep, default the current one)."""
        tick = self.tick if tick is None else tick
        now = max(0, tick) * self.observer_step_s if self.mode == Mode.LOCKSTEP else self.now_s()
        return {"t_s": now, "mode": self.mode, "tick": tick, "edges": describe_edges(self.faults, now),
                "events": self.admin.events[-50:], "stats": self.stats.as_dict(),
                "restored_faults": self.restored is not None}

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
            if outcome.corrupt:
                self.stats.corrupted += 1
                body = corrupt_bytes(payload, self.corrupt_rngs[name])
            else:
                body = payload
            self.stats.duplicated += len(outcome.delays_s) - 1
            for delay_s in outcome.delays_s:
                if self.mode == Mode.LOCKSTEP:
                    # A participant out of the tick set gets no clock to carry it; restarted, it starts fresh.
                    if not self.clock.enqueue(self.edge_ends[name][1], due_tick(tick, delay_s, self.observer_step_s),
                                              name, body):
                        self.stats.undeliverable += 1
                elif delay_s <= 0.0:
                    self._forward(name, body, now)
                else:
                    heapq.heappush(self._pending, (now + delay_s, next(self._order), name, body))

    def _delivery(self, edge_name: str, payload: bytes, forward_s: float) -> bytes:
        """The rx message of an estimate on an edge, stamped with the edge's weight at forwarding time."""
        with self.fault_lock:
            weight = self.faults.weight(edge_name, forward_s)
        self.stats.forwarded += 1
        return wire.encode_delivery(edge_name, weight, forward_s, payload)

    def _forward(self, edge_name: str, payload: bytes, forward_s: float) -> None:
        # Not express: under load Zenoh then writes the deliveries queued behind a busy link in one go. Measured
        # (python -m bench.swarm --only proxy): 70 against 79-96 us of proxy CPU per delivery to a subscriber, receiver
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
        limited = self.rate_limit is not None and node in self.participants  # realtime: per-node rate limit
        if node not in self.participants or (limited and not self.rate_limit.check(node, time.monotonic())):
            self._reject("rate" if limited else "source")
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
                if self.mode != Mode.LOCKSTEP:
                    raise WireError("mode", f"node {node} joins as in lockstep; this run is {self.mode}")
                self.join_incarnation[node] = incarnation
                return "join", node, obj
            decoded = self.decoder.decode(payload, node, obj=obj)
            if (decoded.tick >= 0) != (self.mode == Mode.LOCKSTEP):
                raise WireError("mode", f"node {node} sends {Mode.LOCKSTEP if decoded.tick >= 0 else Mode.REALTIME} "
                                        f"estimates; this run is {self.mode}")
            return "est", node, decoded
        except WireError as exc:
            self._reject(exc.reason)
            if exc.reason in LOUD_REFUSALS and (node, exc.reason) not in self._said:
                self._said.add((node, exc.reason))
                log.error("refusing node %d: %s (%s)", node, exc, LOUD_REFUSALS[exc.reason])
            return None

    # --------------------------------------------------------------------------------------------- loops
    def on_alive(self, key: str, alive: bool) -> None:
        """A liveliness token came or went: an awaited one before tick 0, or a participant that is gone."""
        name = key.rsplit("/", 1)[1]
        if alive and name == "recorder" and self._restore_unpublished and self.restored is not None:
            self._restore_unpublished = False
            self._publish_event(self.restored)  # into the run's events.jsonl and summary.json fault_events
        if not name.isdigit():
            if alive and self.mode == Mode.LOCKSTEP and name in self.clock.awaited:
                with self.lock:
                    self._send(self.clock.token_up(name))
            return
        node = int(name)
        if alive:
            return
        with self.lock:
            if self.mode == Mode.LOCKSTEP and self.tick >= 0 and node in self.clock.active - self.clock.ended:
                log.warning("tick %d: participant %d is gone (liveliness): leaving it out",
                            self.clock.node_tick[node], node)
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
            if self.stop_event.is_set():
                return
            if self.finished.is_set():
                self._join_after_the_end(key, payload)
                return
            accepted = self._accept(key, payload)
            if accepted is None:
                return
            kind, node, decoded = accepted
            if not self.clock.started:  # phase 1: every participant says it is there; estimates wait
                if kind == "join":
                    self._send(self.clock.join(node))
                return
            if kind == "join":
                if node not in self.clock.ended:
                    log.warning("tick %d: participant %d (re)joined",
                                self.clock.node_tick[node] if node in self.clock.active else self.tick, node)
                self._send(self.clock.join(node))
                return
            verdict = self.clock.accept(node, decoded.tick)
            if verdict == "stale":
                self._reject("stale")
                return
            if verdict == "duplicate":
                return  # a duplicate of this tick's estimate
            self._route(node, payload, decoded.tick * self.observer_step_s, decoded.tick)
            self._send(self.clock.advance_from(node))

    def _join_after_the_end(self, key: str, payload: bytes) -> None:
        """A participant (re)started after the run's end gets the end clock, so it stops as the others did (it
        waited for a clock that would never come, and `swarm up` for it, 600 s). Estimates are not counted."""
        try:
            kind, _ = wire.peek_kind(payload)
        except WireError:
            return
        if kind == "join" and self.clock.finished and (accepted := self._accept(key, payload)) is not None:
            log.warning("participant %d joined after the end of the run: sending it the end", accepted[1])
            self._send(self.clock.join(accepted[1]))

    def _leave_out(self, nodes: set[int]) -> None:
        """Take ``nodes`` out of the tick set: nobody waits for them any more (under ``self.lock``)."""
        clocks, discarded = self.clock.leave_out(nodes)
        self.stats.undeliverable += discarded
        self._send(clocks)

    def _send(self, outputs: list[Output]) -> None:
        """Send the clocks the scheduler gave, in order, and the status at each MPC period the slowest participant
        enters (under ``self.lock``)."""
        if self.ticking_since is None and self.clock.started:
            log.info("lockstep: all %d participants joined: tick 0", len(self.clock.joined))
            self.ticking_since = time.monotonic()
        ticks_per_mpc = self.scenario.timing.ticks_per_mpc
        for output in outputs:
            if isinstance(output, ClockTick):
                self._send_clock(output)
            elif output.after // ticks_per_mpc > output.before // ticks_per_mpc:
                self.bus.put(self.keys.status("proxy"), wire.encode_map("proxy", self.describe(output.before)))
        if self.clock.finished and not self.finished.is_set():
            self._finish()

    def _finish(self) -> None:
        """Every participant has done the last tick (or left): the run's figure."""
        self.stop_reason = "end of run"
        self.finished.set()
        wall = time.monotonic() - (self.ticking_since or time.monotonic())
        simulated = self.total_ticks * self.observer_step_s
        log.info("lockstep: %d ticks (%.1f s simulated) in %.2f s: %.1fx real time", self.total_ticks, simulated,
                 wall, simulated / wall if wall > 0 else math.inf)

    def _send_clock(self, clock: ClockTick) -> None:
        """``rx/<i>/clock``: the tick, with the deliveries due by then, each stamped at forwarding time t_(k-1).

        Each participant's deliveries of the tick travel inside its clock message (one message per participant
        per tick instead of one per edge: the tick's cost is per-message overhead); each delivery is the same
        rx message, validated the same way, as on rx/<i>/<j> in realtime. Each clock echoes the incarnation its
        participant joined with: a participant takes no clock that was not meant for this run of it (a blind
        forgery, or one left over from before a restart).
        """
        due = list(clock.deliveries)
        if sum(len(body) for _, body in due) > wire.MAX_MESSAGE_BYTES // 2:
            # Too many for one message (long delays, duplicates): the newest of each source, which is all the
            # follower keeps (the observer holds the last value of each in-edge).
            newest = {name: (name, body) for name, body in due}
            self.stats.undeliverable += len(due) - len(newest)
            due = list(newest.values())
        forward_s = (clock.tick - 1) * self.observer_step_s
        rx: dict[str, list[bytes]] = {}  # the deliveries, by source
        for name, body in due:
            rx.setdefault(str(self.edge_ends[name][0]), []).append(self._delivery(name, body, forward_s))
        self.clock_sent_at[clock.node] = time.monotonic()
        self.bus.put(self.keys.rx_clock(clock.node), wire.encode_clock(
            clock.tick, clock.tick * self.observer_step_s, self.join_incarnation.get(clock.node), rx, end=clock.end))

    def run(self) -> None:
        """Serve until the end of the run (lockstep) or until stopped."""
        on_tx = self.on_tx_lockstep if self.mode == Mode.LOCKSTEP else self.on_tx_realtime
        self.bus.subscribe(f"{self.keys.root}/tx/*", on_tx)
        self.bus.watch_alive(f"{self.keys.root}/alive/*", self.on_alive)
        self.bus.serve(self.keys.faults, self.handle_admin)
        self.bus.token(self.keys.alive("proxy"))
        log.info("proxy up: mode %s, %d edges, endpoint %s, keys %s/**", self.mode, len(self.faults.edges),
                 self.bus.endpoint, self.keys.root)
        if self.mode == Mode.LOCKSTEP:
            self._watch_lockstep()
        else:
            self._run_realtime()

    def _run_realtime(self) -> None:
        """Forward delayed deliveries when due and publish the status every second (the rest is on_tx_realtime),
        until stopped or ``REALTIME_END_GRACE_S`` after the run's end (a field run has no launcher to stop it)."""
        last_stats = -math.inf
        while not self.stop_event.is_set():
            with self.lock:
                now = self.now_s()
                if now > self.duration_s + REALTIME_END_GRACE_S:
                    self.stop_reason = "end of run"
                    return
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
                if not self.clock.started:
                    if now > deadline:
                        missing = self.clock.missing()
                        self.stop_reason = (f"participants {missing} never joined" if missing else
                                            f"{', '.join(sorted(self.clock.awaited))} never came up")
                        log.error("lockstep: %s", self.stop_reason)
                        self.finished.set()
                    continue
                silent = {n for n in self.clock.awaiting() if now - self.clock_sent_at[n] > self.tick_timeout_s}
                if silent:
                    log.warning("tick %d: no estimate from %s in %.0f s: leaving them out", self.tick,
                                sorted(silent), self.tick_timeout_s)
                    self._leave_out(silent)
