"""The child processes of ``python -m bench.ceilings``: null and lean followers, participants, hubs, relays.

Each is started as ``python -m bench.ceilings.roles ROLE ARG ...`` (from the repository root), prints ``ready``
once its session is open where the measurement needs it, and its figures as one JSON line at the end.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from agents import wire
from agents.bus import Bus
from agents.estimate import Estimate

EX2_STEP_S = 0.02


def example2_estimate(source: int, sequence: int) -> bytes:
    """An estimate as a follower of Example 2 sends it (6-state xi and D, 6x6 S): the wire size the design has."""
    rng = np.random.default_rng(source)
    estimate = Estimate(source, 0.0, rng.normal(size=6), rng.normal(size=(6, 6)), rng.normal(size=6))
    return wire.encode_estimate(estimate, 1, sequence, sequence)


# ------------------------------------------------------------------------------------------------ roles
class Schedule:
    """A realtime loop's ticks: tick k is due at ``start_at + k h`` on the wall clock every process shares.

    Iterating sleeps until each tick is due. Lateness is counted from the first tick the process was on time:
    start-up (imports, a session, the NLP) is not the loop being measured."""

    def __init__(self, start_at: float, step_s: float, seconds: float) -> None:
        self.start_at, self.observer_step_s, self.seconds = start_at, step_s, seconds
        self.on_time = False
        self.ticks = 0
        """Ticks run since the first one on time."""
        self.late = 0
        """Of those, ticks begun more than one h after they were due (a real follower would miss them)."""

    def __iter__(self) -> Iterator[tuple[int, float]]:
        tick = 0
        while True:
            tick += 1
            due = self.start_at + tick * self.observer_step_s
            if due > self.start_at + self.seconds:
                return
            wait = due - time.time()
            if wait > 0:
                self.on_time = True
                time.sleep(wait)
            elif self.on_time and wait < -self.observer_step_s:
                self.late += 1
            self.ticks += int(self.on_time)
            yield tick, due


def role_follower(endpoint: str, ident: int, step_s: float, start_at: float, seconds: float) -> None:
    """A null follower: wake every h, publish one estimate, keep the parent's latest estimate; nothing else."""
    import agents.follower_core  # noqa: F401  (what a follower imports: numpy, CasADi, msgpack)

    latest: dict[str, bytes] = {}
    with Bus(endpoint) as bus:
        if ident > 1:
            bus.subscribe(f"null/tx/{ident // 2}", lambda _key, payload: latest.__setitem__("parent", payload))
        payload = example2_estimate(ident, 1)
        key = f"null/tx/{ident}"
        schedule = Schedule(start_at, step_s, seconds)
        for _tick, _due in schedule:
            bus.put(key, payload)
        print(json.dumps({"id": ident, "ticks": schedule.ticks, "late": schedule.late, "received": "parent" in latest}),
              flush=True)


def role_lean_follower(endpoint: str, ident: int, scenario_path: str, start_at: float, seconds: float) -> None:
    """A follower with the product's math and nothing else: decode the parent's estimate, step the observers
    (eqs. 9-15), solve the MPC (16) at its phased MPC instants on an in-process plant, publish its estimate. No
    proxy, no edge weights (1), no status, no recorder, no checkpoint, no catch-up: the least a follower does."""
    from agents.follower_core import FollowerCore
    from agents.scenario import load_scenario
    from sim.world.plant_link import PlantLink

    scenario = load_scenario(scenario_path)
    core = FollowerCore(scenario, ident)
    link = PlantLink(core.spec)
    link.start(0.0)
    decoder = wire.EstimateDecoder(core.state_dim)
    parent = ident // 2
    held: dict[str, Any] = {}

    def on_parent(_key: str, payload: bytes) -> None:
        with contextlib.suppress(wire.WireError):
            held["parent"] = decoder.decode(payload, parent).estimate

    step_s = core.observer_step_s
    per_mpc = round(scenario.timing.mpc_period_s / step_s)
    phase = ident % per_mpc  # the product phases MPC instants over delta too
    with Bus(endpoint) as bus:
        if ident > 1:
            bus.subscribe(f"null/tx/{parent}", on_parent)
        key, missed, solves = f"null/tx/{ident}", 0, 0
        schedule = Schedule(start_at, step_s, seconds)
        for tick, due in schedule:
            t_s = tick * step_s
            message = held.get("parent")
            core.step_observer([] if message is None else [core.neighbour(message, 1.0, t_s)])
            if tick % per_mpc == phase:
                link.tick(t_s)
                link.command(core.decide(link.state()).input)
                if schedule.on_time:
                    solves += 1
                    missed += int(time.time() > due + scenario.timing.mpc_period_s)  # issued after t_m + delta
            bus.put(key, wire.encode_estimate(core.own_estimate(t_s), 1, tick, tick))  # sequence = tick
        print(json.dumps({"id": ident, "ticks": schedule.ticks, "late": schedule.late, "solves": solves,
                          "missed": missed, "received": "parent" in held}), flush=True)


def role_router(endpoint: str) -> None:
    """A router-mode session that only routes (Zenoh's own code): the floor under the proxy."""
    with Bus(endpoint, router=True):
        print("ready", flush=True)
        sys.stdin.read()  # until the parent closes our stdin


def role_participant(endpoint: str, ident: int) -> None:
    """A null lockstep participant: answer every clock with one estimate, on Zenoh's thread."""
    import agents.follower_core  # noqa: F401

    done = threading.Event()
    with Bus(endpoint) as bus:
        payload = example2_estimate(ident, 1)
        key = f"null/tx/{ident}"

        def on_clock(_key: str, clock: bytes) -> None:
            if clock == b"end":
                done.set()
            else:
                bus.put(key, payload)

        bus.subscribe(f"null/clock/{ident}", on_clock)
        bus.token(f"null/alive/{ident}")
        done.wait()


def role_hub(endpoint: str, participants: int, ticks: int, scenario_path: str = "") -> None:
    """Router and barrier clock: tick k + 1 goes to every participant once all replies of tick k are in.

    With a scenario (the lean run), the clock of participant i carries its in-neighbours' replies of tick k, as
    the proxy's does (no validation, no faults, no weights); without, one fixed estimate."""
    import msgpack

    in_sources: dict[int, list[int]] = {}
    if scenario_path:
        from agents.scenario import load_scenario

        scenario = load_scenario(scenario_path)
        in_sources = {a.id: [e.source for e in scenario.in_edges(a.id)] for a in scenario.agents}
    with Bus(endpoint, router=True) as bus:
        lock = threading.Lock()
        state = {"tick": -1, "replies": 0}
        started = threading.Event()
        finished = threading.Event()
        alive: set[str] = set()
        delivery = example2_estimate(0, 1)  # a clock carries the tick's deliveries: one estimate here
        replies: dict[int, bytes] = {}

        def send_clocks(tick: int) -> None:
            if not scenario_path:
                clock = tick.to_bytes(8, "little") + delivery
                for ident in range(participants):
                    bus.put(f"null/clock/{ident}", clock)
                return
            for ident in range(participants):
                bundle = {j: replies[j] for j in in_sources.get(ident, ()) if j in replies}
                bus.put(f"null/clock/{ident}", msgpack.packb({"tick": tick, "rx": bundle}))

        def on_reply(key: str, payload: bytes) -> None:
            with lock:
                replies[int(key.rsplit("/", 1)[1])] = payload
                state["replies"] += 1
                if state["replies"] < participants:
                    return
                state["replies"] = 0
                state["tick"] += 1
                if state["tick"] >= ticks:
                    finished.set()
                    return
                send_clocks(state["tick"])

        def on_alive(key: str, is_alive: bool) -> None:
            with lock:
                if is_alive:
                    alive.add(key)
                if len(alive) == participants and not started.is_set():
                    started.set()

        bus.subscribe("null/tx/*", on_reply)
        bus.watch_alive("null/alive/*", on_alive)
        print("ready", flush=True)
        started.wait(120)
        print(json.dumps({"event": "all alive", "t": time.time()}), flush=True)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        with lock:
            state["tick"] = 0
            send_clocks(0)
        finished.wait(600)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        print(json.dumps({"event": "done", "wall_s": wall, "hub_cpu_s": cpu, "t": time.time()}), flush=True)
        for ident in range(participants):
            bus.put(f"null/clock/{ident}", b"end")
        time.sleep(0.3)


def role_lean_participant(endpoint: str, ident: int, scenario_path: str) -> None:
    """A lockstep participant with the product's math and nothing else: the leader (eq. 2) or a follower
    (observers, MPC at MPC instants on an in-process plant); at every clock it takes the in-neighbours'
    estimates of the previous tick from the clock, steps, and answers with its own estimate."""
    import msgpack

    from agents.leader_core import VirtualLeader
    from agents.scenario import LEADER_ID, load_scenario

    scenario = load_scenario(scenario_path)
    step_s = scenario.timing.observer_step_s
    per_mpc = round(scenario.timing.mpc_period_s / step_s)
    done = threading.Event()
    if ident == LEADER_ID:
        leader = VirtualLeader(scenario.leader_dynamics_matrix, scenario.leader_initial_state, step_s)

        def own(tick: int) -> bytes:
            leader.seek(tick)
            return wire.encode_estimate(leader.estimate(), 1, tick + 1, tick)

        def take(_tick: int, _deliveries: dict[int, bytes]) -> None:
            return None
    else:
        from agents.follower_core import FollowerCore
        from sim.world.plant_link import PlantLink

        core = FollowerCore(scenario, ident)
        link = PlantLink(core.spec)
        link.start(0.0)
        decoder = wire.EstimateDecoder(core.state_dim)
        held: dict[int, Estimate] = {}

        def take(tick: int, deliveries: dict[int, bytes]) -> None:
            for source, payload in deliveries.items():
                with contextlib.suppress(wire.WireError):
                    held[source] = decoder.decode(payload, source).estimate
            t_s = tick * step_s
            if tick > 0:
                core.step_observer([core.neighbour(held[j], 1.0, t_s - step_s) for j in core.in_sources if j in held])
            if tick % per_mpc == 0:
                link.tick(t_s)
                link.command(core.decide(link.state()).input)

        def own(tick: int) -> bytes:
            return wire.encode_estimate(core.own_estimate(tick * step_s), 1, tick + 1, tick)

    with Bus(endpoint) as bus:
        key = f"null/tx/{ident}"

        def on_clock(_key: str, clock: bytes) -> None:
            if clock == b"end":
                done.set()
                return
            message = msgpack.unpackb(clock, strict_map_key=False)
            take(message["tick"], message["rx"])
            bus.put(key, own(message["tick"]))

        bus.subscribe(f"null/clock/{ident}", on_clock)
        bus.token(f"null/alive/{ident}")
        done.wait()


def role_relay(endpoint: str) -> None:
    """Router that re-publishes every tx sample unchanged on rx, as the proxy's put does (not express)."""
    with Bus(endpoint, router=True) as bus:
        forwarded = [0]

        def on_tx(_key: str, payload: bytes) -> None:
            bus.put("null/rx/2/1", payload, express=False)
            forwarded[0] += 1

        bus.subscribe("null/tx/1", on_tx)
        print("ready", flush=True)
        sys.stdin.read()
        print(json.dumps({"forwarded": forwarded[0], "cpu_s": time.process_time()}), flush=True)


def role_sender(endpoint: str, seconds: float) -> None:
    """Put estimates on tx/1 as fast as the bus takes them (blocking congestion control: none dropped here)."""
    with Bus(endpoint) as bus:
        payload = example2_estimate(1, 1)
        time.sleep(0.5)  # the receiver's subscription reaches the router
        sent, end = 0, time.perf_counter() + seconds
        while time.perf_counter() < end:
            for _ in range(100):
                bus.put("null/tx/1", payload, express=False)
            sent += 100
        print(json.dumps({"sent": sent, "rate_per_s": sent / seconds}), flush=True)
        time.sleep(0.5)


def role_receiver(endpoint: str, key: str, seconds: float) -> None:
    """Count samples on key; report the best 1-s rate (4 quarter-second windows)."""
    count = [0]
    with Bus(endpoint) as bus:
        bus.subscribe(key, lambda _key, _payload: count.__setitem__(0, count[0] + 1))
        print("ready", flush=True)
        series: list[tuple[float, int]] = []
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            time.sleep(0.25)
            series.append((time.perf_counter(), count[0]))
        best = max(((b[1] - a[1]) / (b[0] - a[0]) for a, b in zip(series, series[4:], strict=False)), default=0.0)
        print(json.dumps({"received": count[0], "best_1s_per_s": best}), flush=True)

ROLES: dict[str, Callable[[list[str]], None]] = {
    "follower": lambda a: role_follower(a[0], int(a[1]), float(a[2]), float(a[3]), float(a[4])),
    "lean": lambda a: role_lean_follower(a[0], int(a[1]), a[2], float(a[3]), float(a[4])),
    "router": lambda a: role_router(a[0]),
    "participant": lambda a: role_participant(a[0], int(a[1])),
    "hub": lambda a: role_hub(a[0], int(a[1]), int(a[2]), *a[3:]),
    "lean_participant": lambda a: role_lean_participant(a[0], int(a[1]), a[2]),
    "relay": lambda a: role_relay(a[0]),
    "sender": lambda a: role_sender(a[0], float(a[1])),
    "receiver": lambda a: role_receiver(a[0], a[1], float(a[2])),
}
"""Role name -> how its command-line arguments (all strings) become the role's call."""


def main(argv: Sequence[str] | None = None) -> int:
    """Run the role named first in ``argv`` with the rest as its arguments."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in ROLES:
        print(f"usage: python -m bench.ceilings.roles {{{'|'.join(ROLES)}}} ARG ...", file=sys.stderr)
        return 2
    ROLES[args[0]](args[1:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
