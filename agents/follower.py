"""The follower process: one follower's observers and MPC on the bus, driving its vehicle through a link.

Lockstep (docs/architecture.md, "Time"): on ``rx/<i>/clock`` tick k the follower (k > 0) advances its observers from
t_{k-1} to t_k with what its in-neighbours sent in tick k - 1 (delivered before the clock), advances its
vehicle to t_k, decides a new input at MPC instants, and publishes its tick-k estimate on ``tx/<i>``, which
is also its acknowledgement of the tick; the tick runs in the clock's Zenoh callback (``ClockDriven``).
Realtime: the same steps on the monotonic clock every h, reading the newest delivery of each in-neighbour; a
missing or late message means the observer keeps what it last had. How it keeps time in either mode is the
participant skeleton it shares with the leader (``agents/participant.py``); this module is what it does per tick.
A late realtime loop does bounded work to catch up (``agents/realtime.py``): one decision for the latest due MPC
instant (the skipped ones count as missed deadlines), at most ``CATCH_UP_STEPS`` + 1 observer steps.

Every received message is validated (``agents.wire``); failures are counted per reason and never reach the
math. A status message (``status/<i>``) at every MPC instant carries what the recorder logs, with the counters
as they stand after that decision (its own deadline miss included); in realtime a final ``counters`` message
on the same key carries the counters at the end of the run.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np

from agents import wire
from agents.bounds import Plausibility, estimate_decoder
from agents.bus import Arrival, BusPort
from agents.errors import SwarmError, WireError
from agents.estimate import Estimate
from agents.follower_core import FollowerCore
from agents.ground import ground_at
from agents.kinds import Mode
from agents.mpc import ControlDecision
from agents.observer import NeighbourEstimate
from agents.participant import LockstepParticipant, RealtimeTicker
from agents.realtime import (
    catch_up_steps,
    deadline_missed,
    first_mpc_instant,
    instant_time,
    mpc_due,
    undecided_until,
)
from agents.run_clock import RunClock
from agents.runtime import ARM_LEAD_S, RealtimeOrder, RunSettings, StopFlag, incarnation, realtime_epoch
from agents.scenario import LEADER_ID
from agents.vehicle_link import VehicleLink

log = logging.getLogger("swarm.follower")

ARM_TIMEOUT_S = 30.0
"""How long arming may take (pre-arm checks are retried by the link until then)."""

NO_CLOCK_WARNING_S = 20.0
"""Lockstep: no clock this long after joining is reported (a proxy in realtime mode, or on another router)."""

NEIGHBOUR_SILENCE_S = 2.0
"""Realtime: no estimate from any in-neighbour for this long is reported loudly (a wrong router, a dead proxy)."""


class Follower:
    """Follower i as a process: ``run`` until the end of the run or a stop signal."""

    def __init__(self, core: FollowerCore, bus: BusPort, link: VehicleLink, settings: RunSettings,
                 stop: StopFlag) -> None:
        self.core = core
        self.bus = bus
        self.link = link
        self.settings = settings
        self.stop = stop
        self.keys = settings.keys
        self.id = core.id
        self.observer_step_s = core.observer_step_s
        self.ticks_per_mpc = core.scenario.timing.ticks_per_mpc
        self.plausibility = Plausibility(core.scenario, max(settings.duration_s, core.scenario.timing.duration_s))
        """What a neighbour's estimate and edge weight may be (``agents.bounds``)."""
        self.decoder = estimate_decoder(self.plausibility, settings.duration_s, core.observer_step_s)
        self._clock = RunClock(settings.mode == Mode.REALTIME and settings.routing == "direct")
        """Realtime: this process's run clock against the run's, the proxy's or the router's (``agents.run_clock``)."""
        self.order = RealtimeOrder(core.observer_step_s, wall_clock_s=self._clock.wall_s) \
            if settings.mode == Mode.REALTIME else None
        """Realtime: sequence numbers follow time, and so do the bounds on the neighbours' (``RealtimeOrder``)."""
        if self.order is not None:
            self.order.apply(self.decoder)
            if settings.routing == "direct":
                self.decoder.latest_stamp = self._clock.latest_stamp
        self._max_lead_s = (self.observer_step_s + core.scenario.mpc.time_budget_s) \
            if settings.routing == "direct" else math.inf
        """How long before the router's timestamp a neighbour's stamp may be (``message_age_s``): direct links,
        its loop's step and MPC budget between stamping and publishing; through the proxy, unbounded."""
        self.held: dict[int, tuple[Estimate, float, float | None]] = {}
        """Per in-neighbour: its last message, the edge weight, the instant of its router timestamp (or None)."""
        self.incarnation = incarnation()
        self.sequence = 0
        self.received = 0
        self.rejected: dict[str, int] = {}
        self.missed_deadlines = 0
        self.superseded = 0
        self.fallbacks = 0
        self.last_decision: ControlDecision | None = None
        self._lockstep = LockstepParticipant(bus, settings, self.id, self.incarnation, self.observer_step_s, stop,
                                             reject=self._reject, no_clock_warning_s=NO_CLOCK_WARNING_S)
        """Lockstep: the proxy's clock paces the ticks, which run in its callback (``agents.participant``)."""
        self._ticker: RealtimeTicker | None = None
        """Realtime: the tick grid once the epoch is known (``agents.participant``)."""
        self._latest: dict[int, tuple[wire.WireEstimate, float, Arrival]] = {}
        """Realtime: the newest *validated* delivery per in-neighbour (estimate, weight), filled on Zenoh's thread."""
        self._latest_lock = threading.Lock()
        self._inbox_counts: dict[str | None, int] = {}
        """Realtime: what the callback saw since the loop last looked, counted (None: accepted, else by reason)."""
        self._alive: set[str] = set()
        self._gone: set[str] = set()
        """Participants whose alive token went away: one that comes back is a restarted process."""
        self._restarted: set[int] = set()
        """Realtime: followers seen restarting since the loop last looked (``_on_alive``), for the insider checks."""
        self._last_heard: float | None = None
        """Monotonic time of the last accepted in-neighbour estimate (realtime)."""
        self._silent = False

    @property
    def late_ticks(self) -> int:
        """Realtime: ticks the loop skipped because it came back after they were due (the ticker counts them)."""
        return 0 if self._ticker is None else self._ticker.late_ticks

    # ----------------------------------------------------------------------------------------- receive
    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _validate(self, source: int, payload: bytes) -> tuple[wire.WireEstimate, float, float | None]:
        """A delivery from ``source`` decoded and validated: (estimate, edge weight, the proxy's forwarding time on
        the run's clock, None over direct links); raises WireError."""
        if self.settings.routing == "direct":
            weight = self.core.scenario.edge(f"{source}-{self.id}").weight  # nominal: no channel to stamp it
            return self.decoder.decode(payload, source), weight, None
        delivery = wire.decode_delivery(payload, self.decoder, source, self.id, self.plausibility.weight_bound)
        return delivery.estimate, delivery.weight, delivery.forward_s

    def _take(self, source: int, payload: bytes) -> None:
        """Lockstep: validate a delivery from ``source`` and hold it for the observer."""
        self.received += 1
        try:
            message, weight, _ = self._validate(source, payload)
        except WireError as exc:
            self._reject(exc.reason)
            return
        self._hold(source, message, weight, None)

    def _hold(self, source: int, message: wire.WireEstimate, weight: float, arrival: Arrival | None) -> None:
        """Hold a validated estimate for the observer (realtime: with the instant of its router timestamp on this
        run's clock, ``agents.observer.message_age_s``)."""
        self.core.insider.incarnation(source, message.incarnation, message.estimate.stamp_s)  # a restart settles again
        stamped = None if arrival is None or arrival.stamped_monotonic_s is None or self.settings.epoch is None \
            else arrival.stamped_monotonic_s - self.settings.epoch
        self.held[source] = (message.estimate, weight, stamped)
        self._last_heard = time.monotonic()
        if self._silent:
            self._silent = False
            log.warning("hearing in-neighbours again")

    def _source_of(self, key: str) -> int | None:
        tail = key.rsplit("/", 1)[1]
        if not tail.isdigit() or int(tail) not in self.core.in_sources:
            self._reject("source")
            return None
        return int(tail)

    # --------------------------------------------------------------------------------------------- step
    def _neighbours(self, now_s: float) -> list[NeighbourEstimate]:
        """The held value of every in-edge that has delivered at least once, in the scenario's edge order."""
        return [self.core.neighbour(*self.held[source][:2], now_s, self.held[source][2], max_lead_s=self._max_lead_s)
                for source in self.core.in_sources if source in self.held]

    def _publish(self, tick: int, t_s: float) -> None:
        self.sequence = self.sequence + 1 if self.order is None else self.order.sequence(self.incarnation,
                                                                                          self.sequence)
        payload = wire.encode_estimate(self.core.own_estimate(t_s), self.incarnation, self.sequence, tick)
        self.bus.put(self.keys.tx(self.id), payload)

    def _control(self, tick: int, t_s: float, instant_s: float | None = None) -> None:
        """Measure, decide, command, report. ``instant_s`` (realtime): the MPC instant this decision is due at;
        a decision issued later than it + delta counts as a missed deadline, in this decision's own status."""
        # Realtime: the state at t_k on this host's clock, not at whenever the last sample came (the link says when
        # it was taken; agents.state_prediction moves it).
        realtime = self.settings.mode == Mode.REALTIME and self.settings.epoch is not None
        sample = self.link.sample()
        state = None if sample is None else self.core.state_at(sample, self.settings.epoch + t_s if realtime else None)
        if state is None or not np.all(np.isfinite(state)):
            log.warning("t=%.2f: no fresh vehicle state: holding the last command", t_s)
            # Still say so: the status table must show a lost vehicle, not the last good row.
            health = {"agent": self.id, "t": t_s, "pid": os.getpid(), "vehicle": _jsonable(self.link.status())}
            self.bus.put(self.keys.status(self.id), wire.encode_map("health", health))
            return
        decision = self.core.decide(state)
        self.link.command(decision.input)
        if instant_s is not None and deadline_missed(time.monotonic() - self.settings.epoch, instant_s,
                                                     self.ticks_per_mpc * self.observer_step_s):
            self.missed_deadlines += 1
        self.last_decision = decision
        self.fallbacks += int(decision.fallback)
        o = self.core.observer
        status = {
            "agent": self.id, "t": t_s, "tick": tick, "pid": os.getpid(),
            "instant": t_s if instant_s is None else instant_s,  # the MPC instant t_m this decision is for
            "x": state.tolist(), "xi": o.leader_state_estimate.tolist(),
            "S": o.dynamics_matrix_estimate.reshape(-1).tolist(), "D": o.displacement_estimate.tolist(),
            "u": decision.input.tolist(), "source": decision.source,
            "lift_off": decision.lift_off, "solve_ms": decision.solve_s * 1000.0,
            "solve_cpu_ms": decision.solve_cpu_s * 1000.0,
            "sliding": decision.sliding_norm, "feasible": decision.lyapunov_feasible,
            "cS": o.dynamics_gain, "cD": o.displacement_gain,
            "weights": {f"{source}-{self.id}": held[1] for source, held in self.held.items()},
            "received": self.received, "rejected": {**self.rejected, **self.core.insider.counts()},
            "fallbacks": self.fallbacks,
            "missed_deadlines": self.missed_deadlines, "late_ticks": self.late_ticks, "superseded": self.superseded,
            "silent_s": self._silent_s(self.settings.epoch) if realtime else 0.0,
            "vehicle": _jsonable(self.link.status()),
        }
        self.bus.put(self.keys.status(self.id), wire.encode_report("status", wire.STATUS_FIELDS, status))

    # ---------------------------------------------------------------------------------------------- run
    def run(self) -> str:
        """Take part in the run; returns why it stopped."""
        self.stop.in_setup = False
        self.bus.watch_alive(self.keys.alive("*"), self._on_alive)
        if self.settings.mode == Mode.LOCKSTEP:
            self.link.arm(ARM_TIMEOUT_S)  # the vehicle's time only moves with the ticks: nothing flies before them
            self._ground_from_vehicle()
            self.bus.token(self.keys.alive(self.id))
            return self._run_lockstep()
        self.bus.token(self.keys.alive(self.id))
        return self._run_realtime()

    def _on_alive(self, key: str, alive: bool) -> None:
        name = key.rsplit("/", 1)[1]
        with self._latest_lock:
            if alive and name in self._gone and name.isdigit() and int(name) != self.id:
                self._restarted.add(int(name))  # a follower upstream may not be heard directly (insider checks)
            (self._gone.discard if alive else self._gone.add)(name)
            (self._alive.add if alive else self._alive.discard)(name)

    def _swarm_heard(self) -> bool:
        """Whether what this follower listens to exists: the proxy (links via the proxy), else an in-neighbour.

        The liveliness subscription's current tokens may not have arrived yet: ask the router before deciding.
        """
        def heard() -> bool:
            if self.settings.routing == "proxy":
                return "proxy" in self._alive
            return any(str(j) in self._alive for j in self.core.in_sources)

        if not heard():
            self._alive.update(key.rsplit("/", 1)[1] for key in self.bus.alive(self.keys.alive("*"), timeout_s=0.5))
        return heard()

    def _arm_for(self, epoch: float) -> bool:
        """Arm ``ARM_LEAD_S`` before t = 0, and only once the swarm is heard; False if stopped first."""
        if self.stop.sleep(epoch - ARM_LEAD_S - time.monotonic()):
            return False
        waited_since = time.monotonic()
        while not self._swarm_heard():
            if waited_since is not None and time.monotonic() - waited_since >= 1.0:
                what = "the proxy (alive/proxy)" if self.settings.routing == "proxy" else \
                    f"no in-neighbour of {list(self.core.in_sources)}"
                log.error("NOT ARMING: %s is not on the router %s under %s (wrong --router, --prefix or --run? the "
                          "proxy not running?); waiting", what, self.bus.endpoint, self.keys.root)
                waited_since = None
            if self.stop.sleep(0.1):
                return False
            if time.monotonic() - epoch > self.settings.duration_s:
                self.stop.set("end of run (never armed: the swarm was not heard)")
                return False
        self.link.arm(ARM_TIMEOUT_S)
        self._ground_from_vehicle()
        return True

    def _ground_from_vehicle(self) -> None:
        """The ground is where the vehicle says it is when armed on it, not the scenario's initial state
        (``agents.ground``); a vehicle found flying has none: no lift-off."""
        altitude = self.link.take_off_altitude()
        self.core.set_ground(ground_at(self.core.spec, altitude))
        if self.core.ground is not None:
            log.info("take-off point at z = %.3f m (the vehicle's altitude when armed): lifting off to %.2f m above "
                     "it before the formation's commands apply", self.core.ground.altitude_m,
                     self.core.ground.clearance_m)
        elif altitude is None and self.core.spec.model_name == "uav":
            log.warning("the vehicle was not armed from the ground (found flying): no lift-off")

    def _silent_s(self, epoch: float) -> float:
        """Realtime: seconds since the last accepted in-neighbour estimate (since t = 0 if none yet)."""
        return max(0.0, time.monotonic() - (self._last_heard if self._last_heard is not None else epoch))

    def _watch_silence(self, epoch: float) -> None:
        silent = self._silent_s(epoch)
        if silent > NEIGHBOUR_SILENCE_S and not self._silent:
            self._silent = True
            log.error("NO ESTIMATE from any in-neighbour %s for %.1f s: the observers hold what they had",
                      list(self.core.in_sources), silent)

    def _run_lockstep(self) -> str:
        return self._lockstep.run(self._lockstep_tick, take=self._take_clock_deliveries,
                                  subscription=self.keys.rx(self.id, "*"), other=self._unexpected)

    def _unexpected(self, _key: str, _payload: bytes) -> None:
        """Lockstep: a sample on ``rx/<i>/<j>``: the proxy delivers inside the clock message, so it is not from it."""
        self.received += 1
        self._reject("unexpected")

    def _take_clock_deliveries(self, clock: wire.Clock) -> None:
        """Lockstep: the deliveries inside the proxy's clock k (what the in-neighbours sent in tick k - 1)."""
        for source_text, deliveries in clock.deliveries.items():
            source = self._source_of(f"/{source_text}")
            if source is None:
                continue
            for delivery in deliveries:
                self._take(source, delivery)

    def _lockstep_tick(self, tick: int, first: bool) -> None:
        """One lockstep tick, on Zenoh's thread (``agents.participant.LockstepParticipant``); ``first``: the clock
        that answered this process's join."""
        t_s = tick * self.observer_step_s
        if not first and tick > 0:
            self.core.step_observer(self._neighbours((tick - 1) * self.observer_step_s))
        elif tick > 0:
            log.warning("joined the run at tick %d (t = %.2f s) with fresh estimates", tick, t_s)
        if tick % self.ticks_per_mpc == 0 or self.last_decision is None:
            # The input is held over delta (eq. 18): the vehicle only needs to reach t_k when it is measured.
            self.link.tick(t_s)
            self._control(tick, t_s)
        self._publish(tick, t_s)

    def _run_realtime(self) -> str:
        def on_delivery(key: str, payload: bytes, arrival: Arrival) -> None:
            # Validated before it may take the slot: a replayed or forged delivery arriving after a genuine one
            # must not displace it (it did: "NO ESTIMATE for 2.0 s"); only a valid, newer one replaces it.
            tail = key.rsplit("/", 1)[1]
            source = int(tail) if tail.isdigit() else None
            with self._latest_lock:
                if source not in self.core.in_sources:
                    if source is not None and source != self.id:
                        self._inbox_counts["source"] = self._inbox_counts.get("source", 0) + 1
                    return
                self._clock.before(arrival)  # direct links: the router's time bounds the stamp
                try:
                    message, weight, forward_s = self._validate(source, payload)
                except WireError as exc:
                    self._inbox_counts[exc.reason] = self._inbox_counts.get(exc.reason, 0) + 1
                    if exc.reason == "clock":
                        self._clock.refused(source, str(exc))
                    return
                self._inbox_counts[None] = self._inbox_counts.get(None, 0) + 1
                if source in self._latest:
                    self.superseded += 1  # a newer message came before the loop read this one: not an error
                self._latest[source] = (message, weight, arrival)
                self._clock.accepted(arrival, forward_s)

        pattern = self.keys.tx("*") if self.settings.routing == "direct" else self.keys.rx(self.id, "*")
        self.bus.subscribe_timed(pattern, on_delivery)
        epoch = realtime_epoch(self.settings, self.bus, self.stop)  # alive (ready): the launcher may now fix it
        if epoch is not None:
            with self._latest_lock:  # the stamps of what arrives while arming are bounded too
                self._clock.start(epoch)
        if epoch is None or not self._arm_for(epoch):
            return self.stop.reason
        self.settings = replace(self.settings, epoch=epoch)
        h, per_mpc = self.observer_step_s, self.ticks_per_mpc
        phase = self.settings.mpc_phase_ticks  # MPC instants at ticks m P + phase (RunSettings)
        ticker = self._ticker = RealtimeTicker(epoch, h, self.settings.duration_s, self.stop)  # joins at now's tick
        last_stepped: int | None = None
        next_instant = first_mpc_instant(ticker.tick - phase, per_mpc)  # instants before it: decided (or skipped)
        for tick in ticker:
            t_s = ticker.t_s
            with self._latest_lock:
                fresh, self._latest = self._latest, {}
                counts, self._inbox_counts = self._inbox_counts, {}
                restarted, self._restarted = self._restarted, set()
            for node in restarted:
                self.core.insider.upstream_restarted(node, t_s)
            for reason, count in counts.items():
                self.received += count
                if reason is not None:
                    self.rejected[reason] = self.rejected.get(reason, 0) + count
            for source, (message, weight, arrival) in fresh.items():
                self._hold(source, message, weight, arrival)
            with self._latest_lock:
                shift_s = self._clock.correction()
                if self._clock.wall_correction() is not None:
                    # A new incarnation numbered on the corrected wall clock (its order counts from its start).
                    self.incarnation, self.sequence = incarnation(self._clock.wall_s()), 0
            if shift_s is not None:
                # On the run's clock from here: t = 0 moved by the offset, the loop goes on from the run's now.
                last_stepped = ticker.rebase(shift_s)
                self.settings = replace(self.settings, epoch=ticker.epoch)
                with self._latest_lock:
                    self._clock.rebase(ticker.epoch)  # deliveries measured on the old clock are forgotten
                next_instant = first_mpc_instant(last_stepped - phase, per_mpc)
                continue
            if last_stepped is not None:
                # Cover the time since the last step so the observers' time stays the wall clock's (neighbours
                # held over it), with bounded work when late: more work when already late is positive feedback.
                past = last_stepped
                for steps in catch_up_steps(tick - last_stepped):
                    self.core.step_observer(self._neighbours(past * h), steps * h if steps > 1 else None)
                    past += steps
            last_stepped = tick
            self._watch_silence(ticker.epoch)
            self.link.tick(t_s)
            due = mpc_due(tick - phase, next_instant, per_mpc)
            if due.instant is not None:
                self.missed_deadlines += due.skipped  # before the status, which then carries them
                self._control(tick, t_s, instant_time(due.instant, per_mpc, h, phase))
                next_instant = due.instant + 1
            self._publish(-1, t_s)
        if ticker.ended:
            # Instants up to the end that the late loop jumped over are missed too.
            self.missed_deadlines += undecided_until(ticker.end_tick - phase, next_instant, per_mpc)
        self._report_counters(min(ticker.t_s, self.settings.duration_s))
        return self.stop.reason

    def _report_counters(self, t_s: float) -> None:
        """The final counters (``counters`` on status/<i>): what changed after the last status reaches the recorder."""
        counters = {
            "agent": self.id, "t": t_s, "pid": os.getpid(), "final": True, "received": self.received,
            "rejected": {**self.rejected, **self.core.insider.counts()}, "fallbacks": self.fallbacks,
            "missed_deadlines": self.missed_deadlines,
            "late_ticks": self.late_ticks, "superseded": self.superseded,
        }
        self.bus.put(self.keys.status(self.id), wire.encode_report("counters", wire.COUNTER_FIELDS, counters))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def run_follower(core: FollowerCore, bus: BusPort, link: VehicleLink, settings: RunSettings, stop: StopFlag, *,
                 start_timeout_s: float = 30.0) -> str:
    """Start the vehicle link (within ``start_timeout_s``), run the follower, always close the link; returns why
    it stopped."""
    try:
        link.start(timeout_s=start_timeout_s)
    except SwarmError as exc:
        log.error("follower %d: vehicle not ready: %s", core.id, exc)
        raise
    try:
        return Follower(core, bus, link, settings, stop).run()
    finally:
        link.close()


__all__ = ["LEADER_ID", "Follower", "run_follower"]
