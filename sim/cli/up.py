"""`swarm up`: start a whole swarm as separate processes, supervise it, show its status, write its results.

A pipeline of named steps (``up``): the run's configuration from the flags and the scenario (``RunConfig``),
a clean results directory, the listen endpoint checked free, the run's secrets, the plan (``sim.cli.plan``:
every process with its arguments, environment and role), the router up, the launcher's own session, every other
process started, supervised until the run ends or fails (``sim.cli.supervisor``: roles, restarts with backoff,
give-up), everything stopped, the results completed. Each process has its own log under <out>/logs/.
summary.json's ``completeness`` says what is missing and why; incomplete results at the end of a run are an
error (exit 2). On Ctrl-C, SIGTERM or the end of the run every child is stopped within 5 s (SIGTERM, then
SIGKILL) and the launcher says why it stopped; children also get SIGKILL from the kernel if the launcher itself
dies (PR_SET_PDEATHSIG), so none is left behind.

Realtime start (``EpochGate``): the run's epoch (t = 0 on the monotonic clock) is fixed only when every follower,
the leader and the recorder are ready (their liveliness tokens ``alive/<node>``; a follower declares its token
once its vehicle link is up with a position and its MPC built), ``EPOCH_MARGIN_S`` in the future. Until then the
proxy, the leader and the followers run with ``--epoch launcher``: ready, they wait for it
(``agents.runtime.await_epoch``), which the launcher publishes on ``<run>/launcher/epoch`` and answers there as
a queryable. A process restarted after that gets ``--epoch SECONDS``. The launcher waits at least the
followers' ``--start-timeout`` (external vehicles: ``EXTERNAL_START_TIMEOUT_S``) and says whom it is still
waiting for. (Lockstep needs no epoch: the proxy's tick is the clock.)
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from agents.bus import CONFIG_ENV, Bus, role_environment
from agents.errors import SwarmError
from agents.ground import slots_below_ground
from agents.runtime import ARM_LEAD_S, epoch_reply
from agents.scenario import LEADER_ID, VEHICLE_KINDS, VEHICLE_PROFILES
from sim.cli.admin import register_run, unregister_run
from sim.cli.common import add_run_arguments, print_summary
from sim.cli.plan import EXTERNAL_START_TIMEOUT_S, FAULT_STATE_FILE, Plan, Role, RunConfig, plan_run
from sim.cli.process import T0_LINE, external_vehicle_url
from sim.cli.rundir import PRIVATE_UMASK, check_private, claim_run_dir, prepare_socket, unix_accepts, unix_socket_path
from sim.cli.supervisor import Child, Supervisor
from sim.cli.view import start_viewer, stop_viewer
from sim.network.acl import RUN_FILE, write_run_secrets
from sim.results.completeness import launcher_verdict
from sim.results.journal import backlog_key
from sim.results.runlog import write_summary
from sim.results.status import StatusBoard, format_table

log = logging.getLogger("swarm.up")

EPOCH_MARGIN_S = 0.3  # realtime: the epoch is this far after the last participant is ready (time to hear it)
ARMING_MARGIN_S = ARM_LEAD_S + 1.0
"""Realtime with MAVLink vehicles: the epoch this far ahead, so that the followers (arming ``ARM_LEAD_S`` before
t = 0) are armed when it comes."""
WAITING_REPORT_S = 5.0
"""Realtime start: how often the launcher says whom it is still waiting for."""
ROUTER_START_TIMEOUT_S = 15.0


# ----------------------------------------------------------------------------------------- the steps
def prepare_output(config: RunConfig) -> None:
    """The results directory, without a previous run's results, plants' checkpoints or runtime faults.

    Called once the directory is claimed (``sim.cli.rundir.claim_run_dir``: this user's, private, locked).
    """
    out = config.out
    check_private(out, "results directory")
    os.chmod(out, 0o700)  # logs, tlogs (signed setpoints) and secrets: private to the user who ran it
    for name in ("log.csv", "summary.json", FAULT_STATE_FILE):
        (out / name).unlink(missing_ok=True)
    for stale in out.glob("plant*.json"):
        stale.unlink()  # a new run starts from the scenario's initial states


def router_accepts(endpoint: str, timeout_s: float) -> bool:
    """Whether something accepts connections on ``endpoint`` (tcp/HOST:PORT, unixsock-stream/PATH) now."""
    socket_path = unix_socket_path(endpoint)
    if socket_path is not None:
        return unix_accepts(socket_path, timeout_s)
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except OSError:
        return False


def check_listen_free(config: RunConfig) -> None:
    """Refuse to start when something already listens on the embedded router's endpoint.

    Otherwise the proxy fails to bind while every other process connects to whoever holds the port
    (typically another `swarm up`) and the run ends with nothing recorded.
    """
    if config.external_router or not router_accepts(config.endpoint, timeout_s=0.5):
        return
    raise SwarmError(f"{config.endpoint} is already in use (another swarm? `swarm status --router "
                     f"{config.endpoint}` shows it): stop it, or give this run its own --listen "
                     f"tcp/127.0.0.1:PORT")


def write_secrets(config: RunConfig) -> dict[str, Path]:
    """Secure (the default): this run's credentials and signing keys under ``<out>/secrets/`` (mode 700, files
    600); insecure: none."""
    if not config.secure:
        return {}
    nodes = [LEADER_ID, *(a.id for a in config.scenario.agents)]
    return write_run_secrets(config.out / "secrets", config.prefix, config.run_id, nodes, config.endpoint,
                             config.simulated_vehicles)


def wait_for_router(config: RunConfig, proxy: Child, stop: threading.Event) -> None:
    """Until the router accepts connections; ``SwarmError`` if the proxy exits or it takes too long."""
    deadline = time.monotonic() + ROUTER_START_TIMEOUT_S
    while time.monotonic() < deadline and not stop.is_set():
        if not proxy.running():
            raise SwarmError(f"the proxy exited at start; see {proxy.log_path}")
        if router_accepts(config.endpoint, timeout_s=0.2):
            return
        time.sleep(0.05)
    if not stop.is_set():
        raise SwarmError(f"the router at {config.endpoint} did not come up within {ROUTER_START_TIMEOUT_S} s")


def launcher_session(config: RunConfig, secrets: dict[str, Path]) -> Bus:
    """The launcher's own Zenoh session: its login on the embedded router, else the user's ground credentials."""
    if secrets and not config.external_router:
        credentials: str | Path | None = secrets["launcher"]
    else:
        credentials = role_environment(("launcher", "ground")).get(CONFIG_ENV)
    return Bus(config.endpoint, config_file=credentials)


def run_record(config: RunConfig, secrets: dict[str, Path]) -> dict[str, Any]:
    """What `swarm status` and `swarm fault` need to find this run (``sim.cli.admin.find_run``), also written
    to the run's directory."""
    admin = secrets.get("admin") if not config.external_router else None
    record = {"run": config.run_id, "prefix": config.prefix, "router": config.endpoint,
              "out": str(config.out.resolve()), "pid": os.getpid(), "secure": config.secure,
              "admin": str(admin.resolve()) if admin else None}
    (config.out / RUN_FILE).write_text(json.dumps(record, indent=2) + "\n")
    return record


def announce(config: RunConfig) -> None:
    """What runs, where, how secure, and whether the formation goes below the ground."""
    what = f"{config.scenario.name}, {config.mode}, seed {config.seed}, {len(config.scenario.agents)} followers"
    print(f"swarm up: {what} ({config.vehicles} vehicles); router {config.endpoint}; keys {config.keys.root}/**;"
          f" results -> {config.out}", flush=True)
    if config.secure:
        router = " (the external router's own)" if config.external_router else ""
        signing = ", MAVLink signing" if config.vehicles == "sim" else ""
        print(f"swarm up: secure: per-node logins, default-deny access control{router}{signing}; "
              f"credentials in {config.out / 'secrets'}; `swarm status|fault --run-dir {config.out}`", flush=True)
        if config.vehicles == "external":
            # What the run cannot protect: a link to a vehicle it does not own, unless that vehicle has a key.
            urls = sorted({external_vehicle_url(a.vehicle_url, a.id) for a in config.scenario.agents})
            print(f"swarm up: NOT protected: the MAVLink links to the external vehicles ({', '.join(urls)}) are "
                  "unsigned (provision each autopilot and its `swarm agent --signing-key` with one key: "
                  "docs/field.md, Signing); any process that reaches those ports can read the telemetry and "
                  "command the vehicles", flush=True)
    else:
        print("swarm up: INSECURE (--insecure): no logins, no access control, no MAVLink signing: any "
              "local process can publish on the swarm's keys and command the vehicles", flush=True)
    below = slots_below_ground(config.scenario, config.duration_s) if config.vehicles != "plant" else None
    if below is not None:
        t_s, agents = below
        print(f"swarm up: note: from t = {t_s:.1f} s the leader's trajectory puts the slots of followers "
              f"{', '.join(map(str, agents))} below the ground they start on: their vehicles are held at their "
              f"altitude floor there, off formation (a --duration up to {t_s:.0f} s stays above it)", flush=True)


# ------------------------------------------------------------------------------------ realtime start
class EpochGate:
    """Realtime, before t = 0: fixes the epoch once every participant is ready; says whom it waits for."""

    def __init__(self, plan: Plan, board: StatusBoard, supervisor: Supervisor, started: float) -> None:
        self.plan = plan
        self.board = board
        self.supervisor = supervisor
        self.started = started
        self.ready_by = started + plan.ready_timeout_s
        self._next_report = started + WAITING_REPORT_S

    @property
    def open(self) -> bool:
        """The epoch is still to be fixed."""
        return self.supervisor.epoch is None

    def not_ready(self) -> list[str]:
        """Participants (child names) whose liveliness token the launcher has not seen, or has seen go; not one
        given up on (a follower its vehicle refused): the others start without it."""
        given_up = set(self.supervisor.gave_up)
        with self.board.lock:
            return [name for token, name in self.plan.ready_tokens.items()
                    if token not in self.board.alive and name not in given_up]

    def step(self, bus: Bus, now: float) -> str | None:
        """Fix the epoch if everyone is ready; the reason to give up if that takes too long."""
        missing = self.not_ready()
        if not missing:
            self.fix(bus)
        elif now > self.ready_by:
            logs = self.plan.config.out / "logs"
            return f"not ready after {now - self.started:.0f} s: {', '.join(missing)} (see {logs})"
        elif now >= self._next_report:
            self._next_report = now + WAITING_REPORT_S
            print(f"swarm up: waiting for {', '.join(missing)} ({now - self.started:.0f} s of at most "
                  f"{self.plan.ready_timeout_s:.0f} s; a follower is ready once its vehicle link is up with a "
                  f"position and its MPC is built)", flush=True)
        return None

    def fix(self, bus: Bus) -> float:
        """Fix the epoch a margin from now, tell everyone, give it to every later (re)start; returns it."""
        margin = EPOCH_MARGIN_S if self.plan.config.vehicles == "plant" else ARMING_MARGIN_S
        epoch = time.monotonic() + margin
        self.supervisor.fix_epoch(epoch)
        bus.put(self.plan.config.keys.epoch, epoch_reply(epoch))  # the waiting processes subscribe to it
        # The wall-clock time of t = 0 as well: what lines the run's log up with the vehicles' own logs (a .tlog
        # stamps wall time; PX4's ULog its boot time, which the .tlog relates to wall time).
        t0 = dt.datetime.fromtimestamp(time.time() + (epoch - time.monotonic()), dt.UTC)
        print(f"swarm up: every participant ready after {time.monotonic() - self.started:.1f} s; "
              f"{T0_LINE}{t0.isoformat(timespec='milliseconds').replace('+00:00', 'Z')}", flush=True)
        return epoch


# ------------------------------------------------------------------------------------------- the run
class Launch:
    """A planned run carried out: its supervisor, what it knows from the network, and what it tells the user."""

    def __init__(self, plan: Plan, stop: StopSignal, *, quiet: bool = False) -> None:
        self.plan = plan
        self.config = plan.config
        self.stop = stop
        self.quiet = quiet
        self.started = time.monotonic()
        self.board = StatusBoard(self.config.scenario, self.config.duration_s)
        self.supervisor = Supervisor(plan, on_start=self._on_start, heard_from_all_since=self._heard_since)
        self.gate = EpochGate(plan, self.board, self.supervisor, self.started)
        self.stop_reason = ""

    @property
    def children(self) -> dict[str, Child]:
        return self.supervisor.children

    @property
    def epoch(self) -> float | None:
        return self.supervisor.epoch

    def _on_start(self, child: Child) -> None:
        if child.spec.role is Role.RECORDER:
            self.board.backlog.recorder_starts += 1  # it resumes its journal and asks for the backlog

    def _heard_since(self, run_t: float) -> bool:
        with self.board.lock:
            return all(float(self.board.last.get(a.id, {}).get("t", -1.0)) > run_t
                       for a in self.config.scenario.agents)

    def _rows(self) -> list[dict[str, Any]]:
        return self.board.rows(self.children, given_up=self.supervisor.gave_up)

    def status_json(self) -> dict[str, Any]:
        """The launcher's status queryable (`swarm status`)."""
        c = self.config
        return {
            "run": c.run_id, "key_prefix": c.keys.root, "router": c.endpoint, "mode": c.mode,
            "scenario": c.scenario.name, "seed": c.seed, "out": str(c.out),
            "elapsed_s": round(time.monotonic() - self.started, 3), "epoch": self.epoch,
            "processes": {name: {"pid": ch.pid, "restarts": ch.restarts, "running": ch.running(),
                                 **({"gave_up": ch.gave_up} if ch.gave_up else {})}
                          for name, ch in self.children.items()},
            "agents": self._rows(), "proxy": self.board.proxy.get("stats", {}),
        }

    def listen(self, bus: Bus) -> None:
        """Subscribe to what the board shows and serve what the launcher answers, before anyone asks."""
        keys = self.config.keys
        bus.subscribe(f"{keys.root}/status/*", self.board.take)
        bus.watch_alive(f"{keys.root}/alive/*", self.board.on_alive)
        bus.serve(keys.launcher, lambda _req: json.dumps(self.status_json()).encode())
        bus.serve(keys.epoch, lambda _req: epoch_reply(self.epoch))
        # What a restarted recorder needs: the statuses (already subscribed) and the proxy's events.
        bus.subscribe(keys.events, self.board.take_event)
        bus.serve(backlog_key(keys), self.board.backlog.page)

    def supervise(self, bus: Bus) -> int:
        """Until the run ends, fails or is interrupted: the epoch gate, the supervisor, the live table."""
        self.board.backlog.recorder_starts = 1  # the first one is running
        last_table = 0.0
        tty = sys.stdout.isatty() and not self.quiet
        while not self.stop.is_set():
            now = time.monotonic()
            if self.gate.open:
                failure = self.gate.step(bus, now)
                if failure:
                    self.stop_reason = failure
                    return 1
            outcome = self.supervisor.poll(now)
            if outcome is not None:
                code, self.stop_reason = outcome
                return code
            if not self.quiet and now - last_table > (1.0 if tty else 10.0):
                last_table = now
                self._print_table(now, tty)
            self.stop.wait(0.1)
        self.stop_reason = self.stop.reason or "stopped"
        return 130

    def _print_table(self, now: float, tty: bool) -> None:
        c = self.config
        table = format_table(self._rows(),
                             f"[{now - self.started:6.1f} s] {c.scenario.name} {c.mode} run {c.run_id}")
        sys.stdout.write(("\x1b[H\x1b[J" if tty else "") + table + "\n")
        sys.stdout.flush()

    def stop_all(self) -> None:
        """Every child down (``Supervisor.stop_all``), saying why first."""
        if self.stop_reason != "end of run":
            print(f"swarm up: stopping every process: {self.stop_reason}", flush=True)

        def recorder_alive_since() -> float | None:
            with self.board.lock:
                return self.board.alive_since.get("recorder")
        self.supervisor.stop_all(self.stop_reason == "end of run", recorder_alive_since)

    def finish(self) -> None:
        """Complete summary.json with what the launcher knows (restarts, exit codes, who was given up on and
        why, the stop reason) and the verdict ``completeness.complete``; at the end of a run, incomplete results
        are a ``SwarmError`` (exit code 2, one line): no summary, rows missing without a recorded cause beyond
        the tolerance, or a process that was given up on."""
        c = self.config
        summary_path = c.out / "summary.json"
        wall = time.monotonic() - self.started
        end_of_run = self.stop_reason == "end of run"
        stopped = self.children["recorder"].gave_up if "recorder" in self.children else None
        why = f"the recorder was given up on: {stopped}" if stopped else "the recorder wrote no summary.json"
        if not summary_path.exists():
            print(f"swarm up: stopped ({self.stop_reason}); {why} (see {c.out}/logs)")
            if end_of_run:
                raise SwarmError(f"results incomplete: {why} (see {c.out}/logs)")
            return
        summary = json.loads(summary_path.read_text())
        summary.update(mode=c.mode, wall_s=round(wall, 3), stop_reason=self.stop_reason, router=c.endpoint,
                       key_prefix=c.keys.root, restarts={name: ch.restarts for name, ch in self.children.items()})
        for agent in summary.get("agents", []):
            agent["restarts"] = self.children[f"follower{agent['id']}"].restarts
        outages = self.supervisor.outages.closed(c.duration_s)
        problems = launcher_verdict(summary, self.supervisor.processes(), self.stop_reason, outages)
        try:
            write_summary(c.out, summary)
        except OSError as exc:  # the disk the recorder filled: the verdict is still said, here
            print(f"swarm up: could not complete {summary_path}: {exc.strerror or exc}", flush=True)
        print(f"swarm up: stopped ({self.stop_reason}) after {wall:.1f} s wall")
        print_summary(summary, c.out)
        if problems and end_of_run:
            verdict = "compromised" if summary["completeness"].get("compromised") else "incomplete"  # agents.insider
            raise SwarmError(f"results {verdict} ({summary_path}: completeness): {'; '.join(problems)}")


class StopSignal(threading.Event):
    """Set by SIGINT or SIGTERM (``install``) with the signal's name as its ``reason``."""

    def __init__(self) -> None:
        super().__init__()
        self.reason = ""

    def install(self) -> StopSignal:
        def stop(signum: int, _frame: object) -> None:
            self.reason = f"signal {signal.Signals(signum).name}"
            self.set()

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        return self


def up(args: argparse.Namespace, stop: StopSignal) -> int:
    """`swarm up`'s pipeline (module docstring); ``stop`` set (a signal) stops the run."""
    os.umask(PRIVATE_UMASK)  # every file of the run 0600, every directory 0700, in this process and its children
    config = RunConfig.from_args(args)  # a bad scenario or flag: SwarmError, one line
    claim = claim_run_dir(config.out)  # refused if not private or in use, before anything in it is touched
    try:
        return _up(config, args, stop)
    finally:
        claim.release()


def _up(config: RunConfig, args: argparse.Namespace, stop: StopSignal) -> int:
    """``up`` once the run directory is claimed."""
    prepare_output(config)
    if not config.external_router:
        prepare_socket(config.endpoint)
    check_listen_free(config)
    secrets = write_secrets(config)
    plan = plan_run(config, secrets, now=time.monotonic())
    launch = Launch(plan, stop, quiet=args.quiet)
    registered = None
    viewer = None
    bus: Bus | None = None
    code = 130
    try:
        launch.supervisor.start("proxy")
        wait_for_router(config, launch.children["proxy"], stop)
        if not stop.is_set():
            bus = launcher_session(config, secrets)
            registered = register_run(run_record(config, secrets))
            launch.listen(bus)
            # The view first: its start-up (imports, its session) then overlaps the followers' and not t >= 0.
            viewer = start_viewer(config.out, config.scenario_path) if args.view else None
            launch.supervisor.start(*plan.names(Role.RECORDER, Role.VEHICLE, Role.LEADER, Role.FOLLOWER))
            announce(config)
            code = launch.supervise(bus)
    except SwarmError as exc:
        launch.stop_reason = str(exc)
        raise
    finally:
        launch.stop_reason = launch.stop_reason or stop.reason or "the launcher failed"
        stop_viewer(viewer)
        launch.stop_all()
        if bus is not None:
            bus.close()
        unregister_run(registered)
    launch.finish()
    return code


ROUTER_HELP = ("use an external Zenoh router at this endpoint instead of embedding one; a router with logins takes "
               "each child's credentials from SWARM_ZENOH_CONFIG_<ID>: PROXY, RECORDER, LAUNCHER, NODE<i> (0 = the "
               "leader), else GROUND and AGENT (see `swarm acl`)")


def build_parser() -> argparse.ArgumentParser:
    """`swarm up`'s command line (the run flags are ``sim.cli.common``'s, as in every process command)."""
    p = argparse.ArgumentParser(prog="swarm up", description=__doc__.split("\n")[0])
    add_run_arguments(p, scenario_positional=True, scenario_default="ex2", run_default=None, epoch=False,
                      router_help=ROUTER_HELP)
    p.add_argument("--out", help="results directory (default runs/<scenario>-<mode>-seed<N>)")
    p.add_argument("--listen", help="endpoint of the embedded router (default: the scenario's [runtime] listen)")
    p.add_argument("--vehicles", choices=VEHICLE_KINDS,
                   help="UAVs: 'sim' (a simulated MAVLink vehicle per follower), 'plant' (in-process plants) or "
                        "'external' (vehicles at the scenario's vehicle_url, default PX4 SITL's "
                        "udpin:0.0.0.0:14540+i); default: the scenario's [vehicles] kind")
    p.add_argument("--vehicle-profile", choices=VEHICLE_PROFILES,
                   help="simulated vehicles' response: ideal, px4 or ardupilot (default: the scenario's [vehicles] "
                        "profile)")
    p.add_argument("--start-timeout", type=float, metavar="S",
                   help="seconds each follower's vehicle may take to come up with a position, given to every "
                        "follower; the launcher waits for them at least that long (default: the followers' own, "
                        f"{EXTERNAL_START_TIMEOUT_S:g} with --vehicles external: ArduCopter SITL needs ~41 s)")
    p.add_argument("--no-gcs", action="store_true", help="simulated vehicles open no GCS link (UDP 14550)")
    p.add_argument("--quiet", action="store_true", help="no live table")
    p.add_argument("--view", action="store_true", help="also serve the run's page (`swarm view`) on 127.0.0.1")
    p.add_argument("--insecure", action="store_true",
                   help="debugging only: no per-node logins, no access control in the embedded router, no MAVLink "
                        "signing (any local process can then publish on the swarm's keys and command the vehicles)")
    return p


def main(argv: list[str] | None = None) -> int:
    """`swarm up`: the run's exit code (0, 1 on a failure, 130 interrupted; a ``SwarmError`` is 2)."""
    args = build_parser().parse_args(argv)
    if args.start_timeout is not None and not args.start_timeout > 0.0:
        raise SwarmError(f"--start-timeout must be > 0 s, got {args.start_timeout}")
    logging.basicConfig(level="WARNING", format="%(asctime)s up %(levelname)s %(message)s")
    return up(args, StopSignal().install())


if __name__ == "__main__":
    sys.exit(main())
