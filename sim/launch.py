"""`swarm up`: start a whole swarm as separate processes, supervise it, show its status, write its results.

Processes (started by module name, each with its own log under <out>/logs/): the proxy (which embeds the Zenoh
router unless --router names an external one), the recorder, one simulated MAVLink vehicle per UAV follower
(`swarm vehicle`; Example 2 by default), the leader, and one follower per agent. A follower, leader or vehicle
that dies is restarted with exponential backoff and counted; the proxy is the router and the clock, so its
death ends the run. On Ctrl-C, SIGTERM or the end of the run every child is stopped within 5 s (SIGTERM, then
SIGKILL); children also get SIGKILL from the kernel if the launcher itself dies (PR_SET_PDEATHSIG), so none
is left behind.

Realtime start: the run's epoch (t = 0 on the monotonic clock) is fixed only when every follower, the leader
and the recorder are ready (their liveliness tokens ``alive/<node>``; a follower declares its token once its
vehicle link is up and its MPC built), ``EPOCH_MARGIN_S`` in the future. Until then the proxy, the leader and
the followers run with ``--epoch launcher``: ready, they wait for it (``agents.runtime.await_epoch``), which the
launcher publishes on ``<run>/launcher/epoch`` and answers there as a queryable. A process restarted after that
gets ``--epoch SECONDS``. (Lockstep needs no epoch: the proxy's tick is the clock.)
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import datetime as dt
import json
import logging
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents import wire
from agents.bus import CONFIG_ENV, DEFAULT_ENDPOINT, Bus, KeySpace, role_environment
from agents.errors import SwarmError, WireError
from agents.runtime import EPOCH_FROM_LAUNCHER, epoch_reply
from agents.scenario import LEADER_ID, Scenario, load_scenario
from sim.cli import resolve_scenario
from sim.network.acl import node_user

log = logging.getLogger("swarm.up")

MAX_RESTARTS = 8  # a child that keeps dying is broken, not unlucky: give up on the run
EPOCH_MARGIN_S = 0.3  # realtime: the epoch is this far after the last participant is ready (time to hear it)


def ready_timeout_s(followers: int) -> float:
    """How long a realtime swarm may take to become ready (imports, MPC builds, vehicle handshakes; 2 cores)."""
    return 60.0 + 2.0 * followers


T0_LINE = "t = 0 at "
"""What precedes the wall-clock time of the realtime t = 0 (ISO 8601, UTC, ``Z``) in ``swarm up``'s output."""


def t0_from_output(text: str) -> float:
    """The Unix time of t = 0 from what ``swarm up`` printed (its ``t = 0 at 2026-12-13T22:08:59.359Z``)."""
    found = re.search(re.escape(T0_LINE) + r"(\S+)Z", text)
    if not found:
        raise ValueError(f"no '{T0_LINE}...Z' line: a realtime `swarm up` prints one once every process is ready")
    return dt.datetime.fromisoformat(found.group(1)).replace(tzinfo=dt.UTC).timestamp()


def with_epoch(argv: list[str], epoch: float) -> list[str]:
    """argv with ``--epoch launcher`` replaced by the fixed epoch (what a restarted child is given)."""
    out = list(argv)
    for k in range(len(out) - 1):
        if out[k] == "--epoch" and out[k + 1] == EPOCH_FROM_LAUNCHER:
            out[k + 1] = repr(epoch)
    return out


def mpc_phase(agent_id: int, ticks_per_mpc: int) -> int:
    """The realtime MPC phase (in ticks within delta) `swarm up` gives follower ``agent_id``: round robin."""
    return (agent_id - 1) % ticks_per_mpc


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port nothing listens on right now (loopback)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _die_with_parent() -> None:
    # Linux: the child gets SIGKILL if the launcher dies, even by SIGKILL (no orphans).
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1


@dataclass
class Child:
    """One supervised process."""

    name: str
    argv: list[str]
    log_path: Path
    restartable: bool
    essential: bool = False
    roles: tuple[str, ...] = ()
    """Its Zenoh identities, most specific first (``("node3", "agent")``, ``("proxy",)``), which pick the first
    ``SWARM_ZENOH_CONFIG_<ROLE>`` set; empty: no Zenoh."""
    process: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    next_start: float = 0.0
    finished: bool = False
    exit_codes: list[int] = field(default_factory=list)

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        handle = self.log_path.open("ab")
        env = role_environment(self.roles) if self.roles else None
        self.process = subprocess.Popen(self.argv, stdout=handle, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                        preexec_fn=_die_with_parent, env=env)
        handle.close()

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None and self.process.poll() is None else None

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None


class StatusBoard:
    """What the launcher knows of the swarm from the network (statuses, liveliness)."""

    def __init__(self, scenario: Scenario) -> None:
        from sim.recorder import LeaderTruth, valid_status

        self.scenario = scenario
        self._valid_status = valid_status
        self.truth = LeaderTruth(scenario)
        self.lock = threading.Lock()
        self.last: dict[int, dict[str, Any]] = {}
        self.vehicle: dict[int, dict[str, Any]] = {}
        self.alive: set[str] = set()
        self.proxy: dict[str, Any] = {}

    def take(self, key: str, payload: bytes) -> None:
        try:
            kind, obj = wire.peek_kind(payload)
        except WireError:
            return
        with self.lock:
            if kind == "status" and self._valid_status(self.scenario, key, obj):  # (the recorder counts the rest)
                self.last[obj["agent"]] = obj
                self.vehicle[obj["agent"]] = obj.get("vehicle", {})
            elif kind == "health" and isinstance(obj.get("agent"), int):
                self.vehicle[obj["agent"]] = obj.get("vehicle", {})
            elif kind == "proxy":
                self.proxy = obj

    def on_alive(self, key: str, alive: bool) -> None:
        with self.lock:
            (self.alive.add if alive else self.alive.discard)(key.rsplit("/", 1)[1])

    def rows(self, children: dict[str, Child]) -> list[dict[str, Any]]:
        out = []
        with self.lock:
            dropped = self.proxy.get("stats", {}).get("dropped_by_edge", {})
            for spec in self.scenario.agents:
                s = self.last.get(spec.id)
                child = children.get(f"follower{spec.id}")
                row: dict[str, Any] = {
                    "agent": spec.id, "alive": str(spec.id) in self.alive,
                    "pid": child.pid if child else None, "restarts": child.restarts if child else 0,
                    "dropped": sum(n for edge, n in dropped.items() if edge.endswith(f"-{spec.id}")),
                    "vehicle": _vehicle_text(self.vehicle.get(spec.id, {})),
                }
                if s is not None:
                    rn = self.scenario.leader_initial_state.shape[0]
                    xi0 = self.truth.at(float(s["t"]))
                    row.update({
                        "t_s": float(s["t"]),
                        "formation_error": float(np.linalg.norm(np.asarray(s["x"]) - xi0 - spec.displacement)),
                        "leader_state_error": float(np.linalg.norm(np.asarray(s["xi"]) - xi0)),
                        "dynamics_error": float(np.linalg.norm(
                            np.asarray(s["S"]).reshape(rn, rn) - self.scenario.leader_dynamics_matrix)),
                        "displacement_error": float(np.linalg.norm(np.asarray(s["D"]) - spec.displacement)),
                        "solve_ms": float(s["solve_ms"]), "fallbacks": int(s["fallbacks"]),
                        "messages_in": int(s["received"]), "rejected": sum(s["rejected"].values()),
                        "weights": s.get("weights", {}),
                    })
                out.append(row)
        return out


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
    lines = [header, f"{'agent':>5} {'alive':>5} {'pid':>7} {'rst':>3} {'t [s]':>7} {'formation':>10} "
                     f"{'leader':>10} {'dynamics':>10} {'displace':>10} {'solve ms':>8} {'fallbk':>6} "
                     f"{'msgs in':>7} {'dropped':>7} {'reject':>6}  vehicle"]
    def num(r: dict[str, Any], key: str, fmt: str) -> str:
        v = r.get(key)
        if isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v)):
            return format(v, fmt)
        return format("-", f">{fmt.split('.')[0].rstrip('de')}")

    for r in rows:
        lines.append(
            f"{r['agent']:>5} {('yes' if r['alive'] else 'no'):>5} {r.get('pid') or '-'!s:>7} {r['restarts']:>3} "
            f"{num(r, 't_s', '7.2f')} {num(r, 'formation_error', '10.3e')} {num(r, 'leader_state_error', '10.3e')} "
            f"{num(r, 'dynamics_error', '10.3e')} {num(r, 'displacement_error', '10.3e')} {num(r, 'solve_ms', '8.3f')} "
            f"{num(r, 'fallbacks', '6d')} {num(r, 'messages_in', '7d')} {num(r, 'dropped', '7d')} "
            f"{num(r, 'rejected', '6d')}  {r.get('vehicle', '-')}"
        )
    return "\n".join(lines)


class Launcher:
    """Builds, starts, supervises and stops a swarm."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.scenario_path = resolve_scenario(args.scenario)
        self.scenario = load_scenario(self.scenario_path)
        self.seed = args.seed if args.seed is not None else self.scenario.seed
        self.mode = args.mode or self.scenario.runtime.mode
        self.duration = args.duration if args.duration is not None else self.scenario.timing.duration_s
        self.out = Path(args.out) if args.out else Path("runs") / f"{self.scenario.name}-{self.mode}-seed{self.seed}"
        self.run_id = args.run or f"{self.scenario.name}-{os.getpid()}-{int(time.time()) % 100000}"
        self.keys = KeySpace(args.prefix, self.run_id)
        self.external_router = args.router
        self.endpoint = args.router or args.listen
        vehicles = args.vehicles or ("sim" if self.scenario.agents[0].model_name == "uav" else "plant")
        self.vehicles = vehicles if self.scenario.agents[0].model_name == "uav" else "plant"
        self.children: dict[str, Child] = {}
        self.stop_reason = ""
        self.stop_event = threading.Event()
        self.board = StatusBoard(self.scenario)
        self.started = time.monotonic()
        self.epoch: float | None = None  # realtime: None until every participant is ready (_fix_epoch)
        self.ready_by = math.inf

    # ------------------------------------------------------------------------------------------ build
    def _py(self, module: str, *rest: str) -> list[str]:
        return [sys.executable, "-m", module, *rest]

    def build(self) -> None:
        common = ["--scenario", str(self.scenario_path), "--run", self.run_id, "--prefix", self.args.prefix]
        logs = self.out / "logs"
        if self.mode == "realtime":
            epoch_arg = EPOCH_FROM_LAUNCHER  # fixed when everyone is ready (_fix_epoch)
        else:
            startup_s = 4.0 if self.vehicles == "sim" else 2.5
            self.epoch = time.monotonic() + startup_s  # lockstep ignores it (the proxy's tick is the clock)
            epoch_arg = repr(self.epoch)
        timing = ["--mode", self.mode, "--duration", str(self.duration), "--epoch", epoch_arg]
        # Lockstep: no tick before the recorder listens (it would miss the first statuses of a fast run).
        proxy = ["--seed", str(self.seed), *timing, "--await", "recorder", "--log-level", self.args.log_level]
        proxy += ["--router", self.external_router] if self.external_router else ["--listen", self.endpoint]
        self.children["proxy"] = Child("proxy", self._py("sim.network.proxy", *common, *proxy), logs / "proxy.log",
                                       restartable=False, essential=True, roles=("proxy",))
        self.children["recorder"] = Child("recorder", self._py(
            "sim.recorder", *common, "--router", self.endpoint, "--mode", self.mode, "--seed", str(self.seed),
            "--duration", str(self.duration), "--out", str(self.out)), logs / "recorder.log", restartable=True,
            roles=("ground",))
        for spec in self.scenario.agents:
            agent_args = [*common[:2], "--run", self.run_id, "--prefix", self.args.prefix, "--id", str(spec.id),
                          "--router", self.endpoint, *timing, "--log-level", self.args.log_level]
            if self.vehicles == "sim":
                api_port, api_local, gcs_local = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM), \
                    free_port(socket.SOCK_DGRAM)
                from bridge.frames import local_position_ned_from_follower_state_nwu

                ned = local_position_ned_from_follower_state_nwu(spec.initial_state)
                vehicle = [
                    "--instance", str(spec.id), "--sysid", str(spec.id), "--api-remote-port", str(api_port),
                    "--api-local-port", str(api_local), "--gcs-local-port", str(gcs_local),
                    "--init-ned", ",".join(repr(float(v)) for v in ned[:3]),
                    "--init-vel-ned", ",".join(repr(float(v)) for v in ned[3:]),
                    "--mass-kg", repr(float(spec.model_params.get("mass_kg", 2.618))),
                    "--gravity", repr(float(spec.model_params.get("gravity_mps2", 9.81))),
                    "--hover-thrust", repr(self.scenario.vehicles.hover_thrust),
                    "--attitude-lag-s", repr(self.scenario.vehicles.attitude_lag_s),
                    "--seed", str(self.seed * 100 + spec.id), "--stats-file", str(self.out / f"vehicle{spec.id}.json"),
                ]
                if self.mode == "lockstep":
                    # The paper's UAVs start at z = 0 and dip a few cm below early on: keep the ground 1 m under.
                    vehicle += ["--lockstep", "--ground-down-m", "1.0"]
                if self.args.no_gcs:
                    vehicle.append("--no-gcs")
                self.children[f"vehicle{spec.id}"] = Child(
                    f"vehicle{spec.id}", self._py("sim.vehicle", *vehicle), logs / f"vehicle{spec.id}.log",
                    restartable=True)
                agent_args += ["--vehicle", f"udpin:127.0.0.1:{api_port}", "--auto-reengage",
                               "--tlog", str(self.out / f"follower{spec.id}.tlog")]
            else:
                agent_args += ["--checkpoint", str(self.out / f"plant{spec.id}.json")]
            if self.mode == "realtime":
                # Spread the followers' MPC instants over delta (tick phases 0..P-1 in turn): otherwise every
                # solve of the swarm lands on the same tick, and the last to run waits for all the others.
                agent_args += ["--mpc-phase", str(mpc_phase(spec.id, self.scenario.timing.ticks_per_mpc))]
            self.children[f"follower{spec.id}"] = Child(
                f"follower{spec.id}", self._py("sim.agent_main", *agent_args), logs / f"follower{spec.id}.log",
                restartable=True, roles=(node_user(spec.id), "agent"))
        self.children["leader"] = Child("leader", self._py(
            "agents.leader", *common, "--router", self.endpoint, *timing, "--log-level", self.args.log_level),
            logs / "leader.log", restartable=True, roles=(node_user(LEADER_ID), "agent"))

    # -------------------------------------------------------------------------------------------- run
    def _check_listen_free(self) -> None:
        """Refuse to start when something already listens on the embedded router's endpoint.

        Otherwise the proxy fails to bind while every other process connects to whoever holds the port
        (typically another `swarm up`) and the run ends with nothing recorded.
        """
        if not self._router_accepts(timeout_s=0.5):
            return
        raise SwarmError(f"{self.endpoint} is already in use (another swarm? `swarm status --router "
                         f"{self.endpoint}` shows it): stop it, or give this run its own --listen "
                         f"tcp/127.0.0.1:PORT")

    def _router_accepts(self, timeout_s: float) -> bool:
        """Whether something accepts TCP connections on the router's endpoint now (tcp/HOST:PORT)."""
        host, port = self.endpoint.split("/", 1)[1].rsplit(":", 1)
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
                return True
        except OSError:
            return False

    def _wait_for_router(self, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.children["proxy"].running():
                raise SwarmError(f"the proxy exited at start; see {self.children['proxy'].log_path}")
            if self._router_accepts(timeout_s=0.2):
                return
            time.sleep(0.05)
        raise SwarmError(f"the router at {self.endpoint} did not come up within {timeout_s} s")

    def status_json(self) -> dict[str, Any]:
        return {
            "run": self.run_id, "key_prefix": self.keys.root, "router": self.endpoint, "mode": self.mode,
            "scenario": self.scenario.name, "seed": self.seed, "out": str(self.out),
            "elapsed_s": round(time.monotonic() - self.started, 3), "epoch": self.epoch,
            "processes": {name: {"pid": c.pid, "restarts": c.restarts, "running": c.running()}
                          for name, c in self.children.items()},
            "agents": self.board.rows(self.children), "proxy": self.board.proxy.get("stats", {}),
        }

    def run(self) -> int:
        self.out.mkdir(parents=True, exist_ok=True)
        for name in ("log.csv", "summary.json"):
            (self.out / name).unlink(missing_ok=True)
        for stale in self.out.glob("plant*.json"):
            stale.unlink()  # a previous run's plants: a new run starts from the scenario's initial states
        if not self.external_router:
            self._check_listen_free()
        self.build()
        order = ["proxy", "recorder"] + [n for n in self.children if n.startswith("vehicle")] + ["leader"] + \
            [n for n in self.children if n.startswith("follower")]
        self.children["proxy"].start()
        self._wait_for_router()
        # The launcher is a ground-station process, like the recorder: its own credentials if the user gave them.
        ground = role_environment("ground")
        if CONFIG_ENV in ground:
            os.environ[CONFIG_ENV] = ground[CONFIG_ENV]
        bus = Bus(self.endpoint)
        try:
            bus.subscribe(f"{self.keys.root}/status/*", self.board.take)
            bus.watch_alive(f"{self.keys.root}/alive/*", self.board.on_alive)
            bus.serve(self.keys.launcher, lambda _req: json.dumps(self.status_json()).encode())
            bus.serve(self.keys.epoch, lambda _req: epoch_reply(self.epoch))  # before anyone asks
            self.ready_by = time.monotonic() + ready_timeout_s(len(self.scenario.agents))
            for name in order[1:]:
                self.children[name].start()
            what = f"{self.scenario.name}, {self.mode}, seed {self.seed}, {len(self.scenario.agents)} followers"
            print(f"swarm up: {what} ({self.vehicles} vehicles); router {self.endpoint}; keys {self.keys.root}/**;"
                  f" results -> {self.out}", flush=True)
            code = self._supervise(bus)
        finally:
            self._stop_all()
            bus.close()
        self._finish()
        return code

    def _not_ready(self) -> list[str]:
        """Realtime participants (child names) whose liveliness token the launcher has not seen, or has seen go."""
        needed = {"0": "leader", "recorder": "recorder", **{str(a.id): f"follower{a.id}" for a in self.scenario.agents}}
        with self.board.lock:
            return [name for token, name in needed.items() if token not in self.board.alive]

    def _fix_epoch(self, bus: Bus) -> None:
        """Everyone is ready: fix the epoch a margin from now, tell them, and give it to every later restart."""
        self.epoch = time.monotonic() + EPOCH_MARGIN_S
        for child in self.children.values():
            child.argv = with_epoch(child.argv, self.epoch)
        bus.put(self.keys.epoch, epoch_reply(self.epoch))  # the waiting processes subscribe to it
        # The wall-clock time of t = 0 as well: what lines the run's log up with the vehicles' own logs (a .tlog
        # stamps wall time; PX4's ULog its boot time, which the .tlog relates to wall time).
        t0 = dt.datetime.fromtimestamp(time.time() + (self.epoch - time.monotonic()), dt.UTC)
        print(f"swarm up: every participant ready after {time.monotonic() - self.started:.1f} s; "
              f"{T0_LINE}{t0.isoformat(timespec='milliseconds').replace('+00:00', 'Z')}", flush=True)

    def _start_when_ready(self, bus: Bus, now: float) -> str | None:
        """Realtime, before the epoch: fix it once everyone is ready; the reason to give up if that takes too long."""
        missing = self._not_ready()
        if not missing:
            self._fix_epoch(bus)
        elif now > self.ready_by:
            return f"not ready after {now - self.started:.0f} s: {', '.join(missing)} (see {self.out / 'logs'})"
        return None

    def _supervise(self, bus: Bus) -> int:
        last_table = 0.0
        tty = sys.stdout.isatty() and not self.args.quiet
        participants = [n for n in self.children if n.startswith(("follower", "leader"))]
        while not self.stop_event.is_set():
            now = time.monotonic()
            if self.epoch is None:
                failure = self._start_when_ready(bus, now)
                if failure:
                    self.stop_reason = failure
                    return 1
            for name, child in self.children.items():
                if child.finished or child.process is None or child.running():
                    if child.process is None and now >= child.next_start and child.restarts:
                        child.start()
                    continue
                code = child.process.returncode
                child.exit_codes.append(code)
                if code == 0 and name in participants:
                    child.finished = True  # the run ended for it
                    continue
                if child.essential:
                    self.stop_reason = f"{name} exited with code {code} (see {child.log_path})"
                    return 1
                if child.restartable and child.restarts >= MAX_RESTARTS:
                    self.stop_reason = f"{name} died {child.restarts + 1} times (see {child.log_path})"
                    return 1
                if child.restartable and not self.stop_event.is_set():
                    child.restarts += 1
                    delay = min(8.0, 0.5 * 2 ** (child.restarts - 1))
                    log.warning("%s exited with code %s: restart %d in %.1f s", name, code, child.restarts, delay)
                    print(f"swarm up: {name} exited with code {code}; restart {child.restarts} in {delay:.1f} s",
                          flush=True)
                    child.process = None
                    child.next_start = now + delay
            if all(self.children[n].finished for n in participants):
                self.stop_reason = "end of run"
                return 0
            if self.epoch is not None and now > self.epoch + self.duration + (
                    60.0 if self.mode == "realtime" else 600.0):
                self.stop_reason = "the run did not finish in time"
                return 1
            if not self.args.quiet and now - last_table > (1.0 if tty else 10.0):
                last_table = now
                header = f"[{now - self.started:6.1f} s] {self.scenario.name} {self.mode} run {self.run_id}"
                table = format_table(self.board.rows(self.children), header)
                if tty:
                    sys.stdout.write("\x1b[H\x1b[J" + table + "\n")
                else:
                    sys.stdout.write(table + "\n")
                sys.stdout.flush()
            self.stop_event.wait(0.1)
        return 130

    def _stop_all(self) -> None:
        """SIGTERM in dependency order (participants; the recorder and the vehicles, which need nothing from
        each other; the proxy, the router of all of them), then SIGKILL.

        Interrupted (Ctrl-C, SIGTERM, a failure): everything is down within 5 s, each child with its share of
        the time. At the normal end of a run the recorder may take longer: it is writing the results.
        """
        vehicles = [n for n in self.children if n.startswith("vehicle")]
        groups: list[dict[str, float]] = [
            {n: 1.5 for n in self.children if n.startswith(("follower", "leader"))},
            # Vehicles first: waited for (briefly) while the recorder writes the results.
            {**{n: 0.6 for n in vehicles}, "recorder": 1.8 if self.stop_reason != "end of run" else 60.0},
            {"proxy": 0.6},
        ]
        for group in groups:
            started = time.monotonic()
            for name in group:
                child = self.children[name]
                if child.running():
                    child.process.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
            for name, share_s in group.items():
                child = self.children[name]
                if child.process is None:
                    continue
                try:
                    child.process.wait(timeout=max(0.05, started + share_s - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop on SIGTERM: SIGKILL", name)
                    child.process.kill()
                    child.process.wait()

    def _finish(self) -> None:
        summary_path = self.out / "summary.json"
        wall = time.monotonic() - self.started
        if not summary_path.exists():
            print(f"swarm up: stopped ({self.stop_reason}); the recorder wrote no results (see {self.out}/logs)")
            return
        summary = json.loads(summary_path.read_text())
        summary["mode"] = self.mode
        summary["wall_s"] = round(wall, 3)
        summary["stop_reason"] = self.stop_reason
        summary["router"] = self.endpoint
        summary["key_prefix"] = self.keys.root
        summary["restarts"] = {name: c.restarts for name, c in self.children.items()}
        for agent in summary.get("agents", []):
            agent["restarts"] = self.children[f"follower{agent['id']}"].restarts
        summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        from sim.cli import _print_summary

        print(f"swarm up: stopped ({self.stop_reason}) after {wall:.1f} s wall")
        _print_summary(summary, self.out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm up", description=__doc__.split("\n")[0])
    p.add_argument("scenario", nargs="?", default="ex2", help="ex1, ex2 or a scenario .toml (default ex2)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), help="default: the scenario's (lockstep)")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--seed", type=int)
    p.add_argument("--out", help="results directory (default runs/<scenario>-<mode>-seed<N>)")
    p.add_argument("--router", help="use an external Zenoh router at this endpoint (e.g. tcp/127.0.0.1:7447); "
                   "a router with logins takes each child's credentials from SWARM_ZENOH_CONFIG_<ID>: PROXY, "
                   "GROUND, NODE<i> (0 = the leader), else AGENT (see `swarm acl`)")
    p.add_argument("--listen", default=DEFAULT_ENDPOINT, help=f"endpoint of the embedded router ({DEFAULT_ENDPOINT})")
    p.add_argument("--prefix", default="swarm", help="Zenoh key prefix (swarms sharing a router need different runs)")
    p.add_argument("--run", help="run id (default: generated)")
    p.add_argument("--vehicles", choices=("plant", "sim"), help="UAVs: simulated MAVLink vehicles (default) or plants")
    p.add_argument("--no-gcs", action="store_true", help="simulated vehicles open no GCS link (UDP 14550)")
    p.add_argument("--quiet", action="store_true", help="no live table")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level="WARNING", format="%(asctime)s up %(levelname)s %(message)s")
    launcher = Launcher(args)

    def stop(signum: int, _frame: object) -> None:
        launcher.stop_reason = f"signal {signal.Signals(signum).name}"
        launcher.stop_event.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    return launcher.run()


if __name__ == "__main__":
    sys.exit(main())
