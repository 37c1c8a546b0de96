"""`swarm up`: start a whole swarm as separate processes, supervise it, show its status, write its results.

Processes (started by module name, each with its own log under <out>/logs/): the proxy (which embeds the Zenoh
router unless --router names an external one), the recorder, one simulated MAVLink vehicle per UAV follower
(`swarm vehicle`; Example 2 by default), the leader, and one follower per agent. A follower, leader, vehicle or
recorder that dies is restarted with exponential backoff and counted (a restarted recorder resumes its journal and
the launcher's backlog: ``sim.results.journal``); in realtime so is the proxy, the embedded router, whose clients
reconnect by themselves; in lockstep it is also the clock, so its death ends the run. summary.json's
``completeness`` says what is missing and why; incomplete results at the end of a run are an error (exit 2).
On Ctrl-C, SIGTERM or the end of the run every child is stopped within 5 s (SIGTERM, then SIGKILL); children
also get SIGKILL from the kernel if the launcher itself dies (PR_SET_PDEATHSIG), so none is left behind.

Realtime start: the run's epoch (t = 0 on the monotonic clock) is fixed only when every follower, the leader
and the recorder are ready (their liveliness tokens ``alive/<node>``; a follower declares its token once its
vehicle link is up and its MPC built), ``EPOCH_MARGIN_S`` in the future. Until then the proxy, the leader and
the followers run with ``--epoch launcher``: ready, they wait for it (``agents.runtime.await_epoch``), which the
launcher publishes on ``<run>/launcher/epoch`` and answers there as a queryable. A process restarted after that
gets ``--epoch SECONDS``. (Lockstep needs no epoch: the proxy's tick is the clock.)
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from agents.bus import CONFIG_ENV, Bus, KeySpace, role_environment
from agents.errors import SwarmError
from agents.runtime import ARM_LEAD_S, EPOCH_FROM_LAUNCHER, epoch_reply
from agents.scenario import LEADER_ID, VEHICLE_KINDS, VEHICLE_PROFILES
from sim.cli.admin import register_run, unregister_run
from sim.cli.common import add_run_arguments, print_summary, resolve_run
from sim.cli.process import (
    T0_LINE,
    Child,
    external_vehicle_url,
    free_port,
    mpc_phase,
    ready_timeout_s,
    safe_output_dir,
    with_epoch,
)
from sim.network.acl import RUN_FILE, node_user, write_run_secrets
from sim.network.proxy import FAULT_STATE_ENV
from sim.results.completeness import launcher_verdict
from sim.results.journal import backlog_key
from sim.results.status import StatusBoard, format_table

log = logging.getLogger("swarm.up")

FAULT_STATE_FILE = "proxy-faults.json"
"""In the run's directory: the runtime faults, which a restarted proxy takes back."""
MAX_RESTARTS = 8  # a child that keeps dying is broken, not unlucky: give up on the run
EPOCH_MARGIN_S = 0.3  # realtime: the epoch is this far after the last participant is ready (time to hear it)
ARMING_MARGIN_S = ARM_LEAD_S + 1.0
"""Realtime with MAVLink vehicles: the epoch this far ahead, so that the followers (arming ``ARM_LEAD_S`` before
t = 0) are armed when it comes."""


class Launcher:
    """Builds, starts, supervises and stops a swarm."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        options = resolve_run(args)
        self.scenario_path = options.scenario_path
        self.scenario = options.scenario
        self.seed = options.seed
        self.mode = options.mode
        self.duration = options.duration_s
        self.out = safe_output_dir(args.out, Path("runs") / f"{self.scenario.name}-{self.mode}-seed{self.seed}")
        self.run_id = options.run or f"{self.scenario.name}-{os.getpid()}-{int(time.time()) % 100000}"
        self.prefix = options.prefix
        self.keys = KeySpace(self.prefix, self.run_id)
        self.external_router = args.router
        self.endpoint = args.router or args.listen or self.scenario.runtime.listen
        uav = self.scenario.agents[0].model_name == "uav"
        self.vehicles = (args.vehicles or self.scenario.vehicles.kind) if uav else "plant"
        self.vehicle_profile = args.vehicle_profile or self.scenario.vehicles.profile
        self.children: dict[str, Child] = {}
        self.stop_reason = ""
        self.stop_event = threading.Event()
        self.board = StatusBoard(self.scenario, self.duration)
        self.started = time.monotonic()
        self.epoch: float | None = None  # realtime: None until every participant is ready (_fix_epoch)
        self.ready_by = math.inf

    # ------------------------------------------------------------------------------------------ build
    def _py(self, module: str, *rest: str) -> list[str]:
        return [sys.executable, "-m", module, *rest]

    def build(self) -> None:
        """The children's command lines and environments; secure (the default): this run's credentials first.

        Secure: every node gets its own Zenoh login and the embedded router enforces the default-deny rules of
        ``sim.network.acl`` for this run id (an external ``--router`` keeps the credentials the user gives in
        ``SWARM_ZENOH_CONFIG_<ID>``), and each simulated vehicle and its follower share a fresh MAVLink 2
        signing key. Everything secret is under ``<out>/secrets/`` (mode 700, files 600).
        """
        common = ["--scenario", str(self.scenario_path), "--run", self.run_id, "--prefix", self.prefix]
        logs = self.out / "logs"
        self.secure = not self.args.insecure
        self.secrets: dict[str, Path] = {}
        if self.secure:
            nodes = [LEADER_ID, *(a.id for a in self.scenario.agents)]
            simulated = [a.id for a in self.scenario.agents] if self.vehicles == "sim" else []
            self.secrets = write_run_secrets(self.out / "secrets", self.prefix, self.run_id, nodes, self.endpoint,
                                             simulated)
        own_login = self.secure and not self.external_router  # the embedded router enforces this run's rules

        def login(user: str) -> Path | None:
            return self.secrets[user] if own_login else None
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
        # The proxy saves the faults set at runtime (`swarm fault`) here, and a restarted one takes them back
        # (``sim.network.proxy``): given in its environment only, by ``env``, which execs it (same pid).
        fault_state = ["env", f"{FAULT_STATE_ENV}={self.out.resolve() / FAULT_STATE_FILE}"]
        self.children["proxy"] = Child("proxy", [*fault_state, *self._py("sim.cli.proxy", *common, *proxy)],
                                       logs / "proxy.log",
                                       restartable=False, essential=True, roles=("proxy",),
                                       zenoh_config=login("router"))
        self.children["recorder"] = Child("recorder", self._py(
            "sim.cli.recorder", *common, "--router", self.endpoint, "--mode", self.mode, "--seed", str(self.seed),
            "--duration", str(self.duration), "--out", str(self.out)), logs / "recorder.log", restartable=True,
            roles=("recorder", "ground"), zenoh_config=login("recorder"))
        for spec in self.scenario.agents:
            agent_args = [*common, "--id", str(spec.id),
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
                    "--mass-kg", repr(float(spec.model_params["mass_kg"])),
                    "--gravity", repr(float(spec.model_params["gravity_mps2"])),
                    "--hover-thrust", repr(self.scenario.vehicles.hover_thrust),
                    "--profile", self.vehicle_profile,
                    *(["--attitude-lag-s", repr(lag)] if (lag := self.scenario.vehicles.attitude_lag_s) is not None
                      else []),
                    "--seed", str(self.seed * 100 + spec.id), "--stats-file", str(self.out / f"vehicle{spec.id}.json"),
                ]
                # Every vehicle starts on the ground, in every mode; its follower lifts off (agents.ground).
                vehicle += ["--ground-down-m", repr(float(ned[2]))]
                if self.mode == "lockstep":
                    vehicle.append("--lockstep")
                if self.args.no_gcs:
                    vehicle.append("--no-gcs")
                if self.secure:
                    # The vehicle obeys only signed frames (its follower) and the bridge believes only signed
                    # telemetry (its vehicle); a GCS without the key sees the telemetry but cannot command.
                    key = str(self.secrets[f"vehicle{spec.id}"])
                    vehicle += ["--signing-key", key]
                    agent_args += ["--signing-key", key]
                self.children[f"vehicle{spec.id}"] = Child(
                    f"vehicle{spec.id}", self._py("sim.vehicle", *vehicle), logs / f"vehicle{spec.id}.log",
                    restartable=True)
                agent_args += ["--vehicle", f"udpin:127.0.0.1:{api_port}", "--auto-reengage",
                               "--tlog", str(self.out / f"follower{spec.id}.tlog")]
                if self.vehicle_profile == "ardupilot":  # that profile speaks as ArduCopter (docs/vehicle.md)
                    agent_args += ["--autopilot", "ardupilot"]
            elif self.vehicles == "external":
                # Vehicles this launcher does not own (PX4/ArduPilot SITL, real ones): never re-engaged by itself.
                agent_args += ["--vehicle", external_vehicle_url(spec.vehicle_url, spec.id),
                               "--autopilot", self.scenario.vehicles.autopilot,
                               "--tlog", str(self.out / f"follower{spec.id}.tlog")]
            else:
                agent_args += ["--checkpoint", str(self.out / f"plant{spec.id}.json")]
            if self.mode == "realtime":
                # Spread the followers' MPC instants over delta (tick phases 0..P-1 in turn): otherwise every
                # solve of the swarm lands on the same tick, and the last to run waits for all the others.
                agent_args += ["--mpc-phase", str(mpc_phase(spec.id, self.scenario.timing.ticks_per_mpc))]
            self.children[f"follower{spec.id}"] = Child(
                f"follower{spec.id}", self._py("sim.cli.agent", *agent_args), logs / f"follower{spec.id}.log",
                restartable=True, roles=(node_user(spec.id), "agent"), zenoh_config=login(node_user(spec.id)))
        self.children["leader"] = Child("leader", self._py(
            "sim.cli.leader", *common, "--router", self.endpoint, *timing, "--log-level", self.args.log_level),
            logs / "leader.log", restartable=True, roles=(node_user(LEADER_ID), "agent"),
            zenoh_config=login(node_user(LEADER_ID)))

    # -------------------------------------------------------------------------------------------- run
    def _run_record(self) -> dict[str, Any]:
        """What `swarm status` and `swarm fault` need to find this run (``sim.cli.admin.find_run``)."""
        admin = self.secrets.get("admin") if not self.external_router else None
        record = {"run": self.run_id, "prefix": self.prefix, "router": self.endpoint, "out": str(self.out.resolve()),
                  "pid": os.getpid(), "secure": self.secure, "admin": str(admin.resolve()) if admin else None}
        (self.out / RUN_FILE).write_text(json.dumps(record, indent=2) + "\n")
        return record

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
        (self.out / FAULT_STATE_FILE).unlink(missing_ok=True)  # a previous run's runtime faults are not this one's
        if not self.external_router:
            self._check_listen_free()
        self.build()
        order = ["proxy", "recorder"] + [n for n in self.children if n.startswith("vehicle")] + ["leader"] + \
            [n for n in self.children if n.startswith("follower")]
        self.children["proxy"].start()
        self._wait_for_router()
        if self.secrets and not self.external_router:
            credentials: str | Path | None = self.secrets["launcher"]
        else:  # a ground-station process, like the recorder: its own credentials if the user gave them
            credentials = role_environment(("launcher", "ground")).get(CONFIG_ENV)
        bus = Bus(self.endpoint, config_file=credentials)
        registered = register_run(self._run_record())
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
            if self.secure:
                router = " (the external router's own)" if self.external_router else ""
                signing = ", MAVLink signing" if self.vehicles == "sim" else ""
                print(f"swarm up: secure: per-node logins, default-deny access control{router}{signing}; "
                      f"credentials in {self.out / 'secrets'}; `swarm status|fault --run-dir {self.out}`", flush=True)
            else:
                print("swarm up: INSECURE (--insecure): no logins, no access control, no MAVLink signing: any "
                      "local process can publish on the swarm's keys and command the vehicles", flush=True)
            code = self._supervise(bus)
        finally:
            self._stop_all()
            bus.close()
            unregister_run(registered)
        self._finish()
        return code

    def _not_ready(self) -> list[str]:
        """Realtime participants (child names) whose liveliness token the launcher has not seen, or has seen go."""
        needed = {"0": "leader", "recorder": "recorder", **{str(a.id): f"follower{a.id}" for a in self.scenario.agents}}
        with self.board.lock:
            return [name for token, name in needed.items() if token not in self.board.alive]

    def _fix_epoch(self, bus: Bus) -> None:
        """Everyone is ready: fix the epoch a margin from now, tell them, and give it to every later restart."""
        self.epoch = time.monotonic() + (EPOCH_MARGIN_S if self.vehicles == "plant" else ARMING_MARGIN_S)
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
        """Restart what dies (with backoff), end the run when every participant is done or something gave up.

        It also keeps what a restarted recorder needs (``StatusBoard.backlog``: the statuses, already
        subscribed, and the proxy's events) and serves it on ``backlog_key``.
        """
        last_table = 0.0
        tty = sys.stdout.isatty() and not self.args.quiet
        participants = [n for n in self.children if n.startswith(("follower", "leader"))]
        self.gave_up: list[str] = []
        self.router_outages: list[list[float]] = []  # run times [from, to] the router was down (realtime)
        self.board.backlog.recorder_starts = 1  # run() started the first one
        bus.subscribe(self.keys.events, self.board.take_event)
        bus.serve(backlog_key(self.keys), self.board.backlog.page)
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
                        if name == "recorder":
                            self.board.backlog.recorder_starts += 1  # it resumes its journal
                        child.start()
                    continue
                code = child.process.returncode
                child.exit_codes.append(code)
                if code == 0 and name in participants:
                    child.finished = True  # the run ended for it
                    continue
                if code == 0 and name == "proxy" and self.epoch is not None and now > self.epoch + self.duration:
                    child.finished = True  # a realtime proxy ends by itself after the run: not an outage
                    continue
                # Realtime, embedded router: the proxy may come back and the clients reconnect by themselves. In
                # lockstep it is also the clock, whose state (who acknowledged which tick) dies with it.
                router_restart = (name == "proxy" and self.mode == "realtime" and self.epoch is not None
                                  and not self.external_router)
                if child.essential and not router_restart:
                    self.stop_reason = f"{name} exited with code {code} (see {child.log_path})"
                    return 1
                if (child.restartable or router_restart) and child.restarts >= MAX_RESTARTS:
                    self.gave_up.append(name)
                    self.stop_reason = f"{name} died {child.restarts + 1} times (see {child.log_path})"
                    return 1
                if (child.restartable or router_restart) and not self.stop_event.is_set():
                    if router_restart:
                        # What was published until every follower is heard again is lost (1 s: in flight before).
                        self.router_outages.append([now - self.epoch - 1.0, math.inf])  # type: ignore[operator]
                    child.restarts += 1
                    delay = min(8.0, 0.5 * 2 ** (child.restarts - 1))
                    log.warning("%s exited with code %s: restart %d in %.1f s", name, code, child.restarts, delay)
                    print(f"swarm up: {name} exited with code {code}; restart {child.restarts} in {delay:.1f} s",
                          flush=True)
                    child.process = None
                    child.next_start = now + delay
            if self.router_outages and math.isinf(self.router_outages[-1][1]) and self.children["proxy"].running():
                self._close_router_outage(now)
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

    def _close_router_outage(self, now: float) -> None:
        """The router is back: the outage ends once every follower has been heard from since it began."""
        began = self.router_outages[-1][0] + 1.0
        with self.board.lock:
            heard = all(float(self.board.last.get(a.id, {}).get("t", -1.0)) > began for a in self.scenario.agents)
        if heard:
            self.router_outages[-1][1] = now - (self.epoch or now)

    def _recorder_ready(self, timeout_s: float) -> bool:
        """End of run: a recorder that died, or is still starting after a restart, must be up to write the
        results (SIGTERM during its set-up would stop it with nothing written). Starts it if it is down."""
        child = self.children.get("recorder")
        if child is None:
            return False
        fresh_after = -math.inf
        if not child.running():
            fresh_after = time.monotonic()
            if child.process is not None:
                child.exit_codes.append(child.process.returncode)
            child.restarts += 1
            self.board.backlog.recorder_starts += 1
            log.warning("the recorder is down at the end of the run: starting it to write the results")
            child.start()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and child.running():
            with self.board.lock:
                since = self.board.alive_since.get("recorder")
            # A token older than this start is the dead predecessor's, not yet seen to go.
            if since is not None and since > fresh_after:
                return True
            time.sleep(0.05)
        return False

    def _stop_all(self) -> None:
        """SIGTERM in dependency order (participants; the recorder and the vehicles, which need nothing from
        each other; the proxy, the router of all of them), then SIGKILL.

        Interrupted (Ctrl-C, SIGTERM, a failure): everything is down within 5 s, each child with its share of
        the time. At the normal end of a run the recorder may take longer: it is writing the results, and one
        that died, or is restarting, is (re)started and waited for first (``_recorder_ready``).
        """
        vehicles = [n for n in self.children if n.startswith("vehicle")]
        end_of_run = self.stop_reason == "end of run"
        groups: list[dict[str, float]] = [
            {n: 1.5 for n in self.children if n.startswith(("follower", "leader"))},
            # Vehicles first: waited for (briefly) while the recorder writes the results.
            {**{n: 0.6 for n in vehicles}, "recorder": 60.0 if end_of_run else 1.8},
            {"proxy": 0.6},
        ]
        for k, group in enumerate(groups):
            if k == 1 and end_of_run and "recorder" in self.children and not self._recorder_ready(60.0):
                log.error("the recorder did not come up to write the results (see %s)",
                          self.children["recorder"].log_path)
            started = time.monotonic()
            for name in group:
                child = self.children.get(name)
                if child is not None and child.running():
                    child.process.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
            for name, share_s in group.items():
                child = self.children.get(name)
                if child is None or child.process is None:
                    continue
                try:
                    child.process.wait(timeout=max(0.05, started + share_s - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop on SIGTERM: SIGKILL", name)
                    child.process.kill()
                    child.process.wait()

    def _finish(self) -> None:
        """Complete summary.json with what the launcher knows (restarts, exit codes, the stop reason) and the
        verdict ``completeness.complete``; at the end of a run, incomplete results are a ``SwarmError`` (exit
        code 2, one line): no summary, rows missing without a recorded cause beyond the tolerance, or a
        process that was given up on."""
        summary_path = self.out / "summary.json"
        wall = time.monotonic() - self.started
        end_of_run = self.stop_reason == "end of run"
        if not summary_path.exists():
            print(f"swarm up: stopped ({self.stop_reason}); the recorder wrote no results (see {self.out}/logs)")
            if end_of_run:
                raise SwarmError(f"results incomplete: the recorder wrote no summary.json (see {self.out}/logs)")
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
        processes = {name: {"restarts": c.restarts, "exit_codes": list(c.exit_codes),
                            "gave_up": name in getattr(self, "gave_up", [])} for name, c in self.children.items()}
        outages = [(a, b if math.isfinite(b) else self.duration) for a, b in getattr(self, "router_outages", [])]
        problems = launcher_verdict(summary, processes, self.stop_reason, outages)
        summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"swarm up: stopped ({self.stop_reason}) after {wall:.1f} s wall")
        print_summary(summary, self.out)
        if problems and end_of_run:
            raise SwarmError(f"results incomplete ({summary_path}: completeness): {'; '.join(problems)}")


def build_parser() -> argparse.ArgumentParser:
    """`swarm up`'s command line (the run flags are ``sim.cli.common``'s, as in every process command)."""
    p = argparse.ArgumentParser(prog="swarm up", description=__doc__.split("\n")[0])
    add_run_arguments(p, scenario_positional=True, scenario_default="ex2", run_default=None, epoch=False)
    p.add_argument("--out", help="results directory (default runs/<scenario>-<mode>-seed<N>)")
    p.add_argument("--listen", help="endpoint of the embedded router (default: the scenario's [runtime] listen)")
    p.add_argument("--vehicles", choices=VEHICLE_KINDS,
                   help="UAVs: 'sim' (a simulated MAVLink vehicle per follower), 'plant' (in-process plants) or "
                        "'external' (vehicles at the scenario's vehicle_url, default PX4 SITL's "
                        "udpin:0.0.0.0:14540+i); default: the scenario's [vehicles] kind")
    p.add_argument("--vehicle-profile", choices=VEHICLE_PROFILES,
                   help="simulated vehicles' response: ideal, px4 or ardupilot (default: the scenario's [vehicles] "
                        "profile)")
    p.add_argument("--no-gcs", action="store_true", help="simulated vehicles open no GCS link (UDP 14550)")
    p.add_argument("--quiet", action="store_true", help="no live table")
    p.add_argument("--insecure", action="store_true",
                   help="debugging only: no per-node logins, no access control in the embedded router, no MAVLink "
                        "signing (any local process can then publish on the swarm's keys and command the vehicles)")
    for action in p._actions:
        if action.dest == "router":  # the one flag whose meaning differs for the launcher
            action.help = ("use an external Zenoh router at this endpoint instead of embedding one; a router with "
                           "logins takes each child's credentials from SWARM_ZENOH_CONFIG_<ID>: PROXY, RECORDER, "
                           "LAUNCHER, NODE<i> (0 = the leader), else GROUND and AGENT (see `swarm acl`)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level="WARNING", format="%(asctime)s up %(levelname)s %(message)s")
    launcher = Launcher(args)  # a bad scenario or flag: SwarmError, one line (sim.cli.common.run_command)

    def stop(signum: int, _frame: object) -> None:
        launcher.stop_reason = f"signal {signal.Signals(signum).name}"
        launcher.stop_event.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    return launcher.run()


if __name__ == "__main__":
    sys.exit(main())
