"""`swarm up`'s plan: what runs, with which arguments, environment and role, decided before anything starts.

``RunConfig`` is what the command line and the scenario decide (mode, vehicles, endpoint, security, ...);
``plan_run`` turns it into a ``Plan``: one ``ChildSpec`` per process, in start order (the proxy, which embeds
the Zenoh router unless ``--router`` names an external one; the recorder; one simulated MAVLink vehicle per UAV
follower with ``--vehicles sim``; the leader; one follower per agent), the lockstep epoch, and what a realtime
start waits for. It starts nothing and writes nothing: the run's secrets, the free ports and the clock are
given to it, so a unit test builds the plan of any run and reads it (``tests/unit/test_launch_plan.py``).
``sim.cli.supervisor`` runs a plan; ``sim.cli.up`` is the pipeline between the two.
"""

from __future__ import annotations

import argparse
import enum
import os
import socket
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from agents.bus import KeySpace
from agents.kinds import Autopilot, Mode
from agents.runtime import EPOCH_FROM_LAUNCHER
from agents.scenario import LEADER_ID, AgentSpec, Scenario
from agents.scenario.model import Runtime
from bridge.frames import local_position_ned_from_follower_state_nwu
from sim.cli.common import resolve_run
from sim.cli.process import external_vehicle_url, free_port, mpc_phase, ready_timeout_s, safe_output_dir
from sim.cli.rundir import local_router_endpoint
from sim.network.acl import node_user
from sim.network.proxy import FAULT_STATE_ENV

FAULT_STATE_FILE = "proxy-faults.json"
"""In the run's directory: the runtime faults, which a restarted proxy takes back."""
EXTERNAL_START_TIMEOUT_S = 60.0
"""``--vehicles external`` without ``--start-timeout``: how long each follower's vehicle may take to have a
position (ArduCopter SITL has one ~41 s after boot; `swarm agent`'s own default, 30 s, is for simulated ones)."""
START_SLACK_S = 30.0
"""Beyond the vehicles' start timeout, what a follower needs to become ready: imports and the MPC's build on
a loaded 2-core machine."""
LOCKSTEP_STARTUP_S = {"sim": 4.0, "plant": 2.5, "external": 2.5}
"""Lockstep: the epoch this far after the plan (ignored by the processes, whose clock is the proxy's tick)."""


class Role(enum.Enum):
    """What a child is to the run: decides its restart policy (``sim.cli.supervisor``) and its stop order."""

    PROXY = "proxy"
    """The fault-injecting proxy, the embedded router and, in lockstep, the clock."""
    RECORDER = "recorder"
    VEHICLE = "vehicle"
    """A simulated MAVLink vehicle (``--vehicles sim``)."""
    LEADER = "leader"
    FOLLOWER = "follower"

    @property
    def participant(self) -> bool:
        """A node of the formation: the run is over when every participant has finished."""
        return self in (Role.LEADER, Role.FOLLOWER)


@dataclass(frozen=True)
class ChildSpec:
    """One process of the plan."""

    name: str
    """``proxy``, ``recorder``, ``leader``, ``follower<i>``, ``vehicle<i>``: its name in logs and status."""
    role: Role
    argv: tuple[str, ...]
    log_path: Path
    environment: Mapping[str, str] = field(default_factory=dict)
    """Set in its environment on top of the launcher's (and of what ``zenoh_roles`` picks)."""
    zenoh_roles: tuple[str, ...] = ()
    """Its Zenoh identities, most specific first (``("node3", "agent")``), which pick the first
    ``SWARM_ZENOH_CONFIG_<ROLE>`` set; empty: no Zenoh."""
    zenoh_config: Path | None = None
    """Its Zenoh config file (this run's credentials, or the embedded router's logins and rules), which wins
    over ``zenoh_roles``."""
    ready_token: str | None = None
    """Realtime: the liveliness token (``alive/<token>``) it declares once ready, which the epoch waits for."""


@dataclass(frozen=True)
class RunConfig:
    """What the command line and the scenario decide about a run, before anything is planned."""

    scenario: Scenario
    scenario_path: Path
    seed: int
    mode: Mode
    duration_s: float
    out: Path
    run_id: str
    prefix: str
    endpoint: str
    """Where every client connects: the external router, or the embedded one's listen endpoint."""
    external_router: str | None
    vehicles: str
    """``sim``, ``plant`` or ``external`` (``plant`` whatever is asked for a model that is not a UAV)."""
    vehicle_profile: str
    secure: bool
    no_gcs: bool
    log_level: str
    start_timeout_s: float | None
    """The followers' ``--start-timeout`` (``None``: their own default)."""

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RunConfig:
        """The run of `swarm up`'s parsed flags (``SwarmError`` for a bad scenario or flag)."""
        options = resolve_run(args)
        scenario = options.scenario
        uav = scenario.agents[0].model_name == "uav"
        start_timeout = args.start_timeout
        vehicles = (args.vehicles or scenario.vehicles.kind) if uav else "plant"
        if start_timeout is None and vehicles == "external":
            start_timeout = EXTERNAL_START_TIMEOUT_S
        out = safe_output_dir(args.out, Path("runs") / f"{scenario.name}-{options.mode}-seed{options.seed}")
        run_id = options.run or f"{scenario.name}-{os.getpid()}-{int(time.time()) % 100000}"
        # A local run (no --listen, the scenario's listen left at its loopback default): a Unix socket in the run's
        # private directory, which no other user of the host can connect to (sim.cli.rundir).
        local = scenario.runtime.listen == Runtime.listen
        endpoint = args.router or args.listen or (local_router_endpoint(out, run_id) if local else
                                                  scenario.runtime.listen)
        return cls(
            scenario=scenario, scenario_path=options.scenario_path, seed=options.seed, mode=options.mode,
            duration_s=options.duration_s, out=out, run_id=run_id, prefix=options.prefix, endpoint=endpoint,
            external_router=args.router, vehicles=vehicles,
            vehicle_profile=args.vehicle_profile or scenario.vehicles.profile, secure=not args.insecure,
            no_gcs=args.no_gcs, log_level=args.log_level, start_timeout_s=start_timeout,
        )

    @property
    def keys(self) -> KeySpace:
        return KeySpace(self.prefix, self.run_id)

    @property
    def own_logins(self) -> bool:
        """Secure with the embedded router, which enforces this run's logins and rules."""
        return self.secure and not self.external_router

    @property
    def simulated_vehicles(self) -> list[int]:
        """The followers whose vehicle `swarm up` starts (each gets a MAVLink signing key when secure)."""
        return [a.id for a in self.scenario.agents] if self.vehicles == "sim" else []


@dataclass(frozen=True)
class Plan:
    """Every process of a run in start order, and what its start waits for."""

    config: RunConfig
    children: tuple[ChildSpec, ...]
    epoch: float | None
    """Lockstep: the fixed epoch on every command line; realtime: ``None`` (fixed once everyone is ready)."""
    ready_timeout_s: float
    """Realtime: how long every participant may take to be ready before the run is given up."""

    def child(self, name: str) -> ChildSpec:
        """The child called ``name`` (``KeyError`` if the plan has none)."""
        for spec in self.children:
            if spec.name == name:
                return spec
        raise KeyError(name)

    def names(self, *roles: Role) -> list[str]:
        """The children of ``roles``, in start order."""
        return [c.name for c in self.children if c.role in roles]

    @property
    def ready_tokens(self) -> dict[str, str]:
        """Realtime: liveliness token -> child name, for every child the epoch waits for."""
        return {c.ready_token: c.name for c in self.children if c.ready_token is not None}


def _py(module: str, *rest: str) -> tuple[str, ...]:
    return (sys.executable, "-m", module, *rest)


def plan_run(config: RunConfig, secrets: Mapping[str, Path], *, now: float,
             port: Callable[[int], int] = free_port) -> Plan:
    """The plan of ``config``'s run: pure but for ``port`` (a free port of a socket kind; tests give their own).

    ``secrets``: the run's credentials by identity (``sim.network.acl.write_run_secrets``; empty when
    insecure). Secure (the default): every node gets its own Zenoh login and the embedded router enforces the
    default-deny rules of this run id (an external ``--router`` keeps the credentials the user gives in
    ``SWARM_ZENOH_CONFIG_<ID>``), and each simulated vehicle and its follower share a MAVLink 2 signing key.
    ``now``: the monotonic clock, from which the lockstep epoch is set.
    """
    c = config
    if c.mode == Mode.REALTIME:
        epoch, epoch_arg = None, EPOCH_FROM_LAUNCHER  # fixed when everyone is ready (sim.cli.up: EpochGate)
    else:
        epoch = now + LOCKSTEP_STARTUP_S[c.vehicles]  # lockstep ignores it (the proxy's tick is the clock)
        epoch_arg = repr(epoch)
    common = ("--scenario", str(c.scenario_path), "--run", c.run_id, "--prefix", c.prefix)
    timing = ("--mode", c.mode, "--duration", str(c.duration_s), "--epoch", epoch_arg)

    def login(user: str) -> Path | None:
        return secrets[user] if c.own_logins else None

    realtime = c.mode == Mode.REALTIME
    children = [_proxy(c, common, timing, login("router")), ChildSpec(
        "recorder", Role.RECORDER, _py("sim.cli.recorder", *common, "--router", c.endpoint, "--mode", c.mode,
                                       "--seed", str(c.seed), "--duration", str(c.duration_s), "--out", str(c.out)),
        c.out / "logs" / "recorder.log", zenoh_roles=("recorder", "ground"), zenoh_config=login("recorder"),
        ready_token="recorder" if realtime else None)]
    followers = []
    for spec in c.scenario.agents:
        vehicle, follower = _follower(c, spec, common, timing, secrets, port)
        children += [vehicle] if vehicle is not None else []
        user = node_user(spec.id)
        followers.append(ChildSpec(
            f"follower{spec.id}", Role.FOLLOWER, _py("sim.cli.agent", *follower),
            c.out / "logs" / f"follower{spec.id}.log", zenoh_roles=(user, "agent"), zenoh_config=login(user),
            ready_token=str(spec.id) if realtime else None))
    user = node_user(LEADER_ID)
    children.append(ChildSpec(
        "leader", Role.LEADER, _py("sim.cli.leader", *common, "--router", c.endpoint, *timing, "--log-level",
                                   c.log_level),
        c.out / "logs" / "leader.log", zenoh_roles=(user, "agent"), zenoh_config=login(user),
        ready_token=str(LEADER_ID) if realtime else None))
    ready_s = ready_timeout_s(len(c.scenario.agents))
    if c.start_timeout_s is not None:  # a follower is ready only once its vehicle has a position
        ready_s = max(ready_s, c.start_timeout_s + START_SLACK_S)
    return Plan(c, (*children, *followers), epoch, ready_s)


def _proxy(c: RunConfig, common: tuple[str, ...], timing: tuple[str, ...], login: Path | None) -> ChildSpec:
    # Lockstep: no tick before the recorder listens (it would miss the first statuses of a fast run).
    argv = [*common, "--seed", str(c.seed), *timing, "--await", "recorder", "--log-level", c.log_level]
    argv += ["--router", c.external_router] if c.external_router else ["--listen", c.endpoint]
    # The proxy saves the faults set at runtime (`swarm fault`) there, and a restarted one takes them back.
    environment = {FAULT_STATE_ENV: str(c.out.resolve() / FAULT_STATE_FILE)}
    return ChildSpec("proxy", Role.PROXY, _py("sim.cli.proxy", *argv), c.out / "logs" / "proxy.log",
                     environment=environment, zenoh_roles=("proxy",), zenoh_config=login)


def _follower(c: RunConfig, spec: AgentSpec, common: tuple[str, ...], timing: tuple[str, ...],
              secrets: Mapping[str, Path], port: Callable[[int], int]) -> tuple[ChildSpec | None, list[str]]:
    """Follower ``spec``'s simulated vehicle (or None) and its own arguments, for the kind of vehicles run."""
    args = [*common, "--id", str(spec.id), "--router", c.endpoint, *timing, "--log-level", c.log_level]
    vehicle = None
    if c.vehicles == "sim":
        vehicle, api_port = _simulated_vehicle(c, spec, secrets, port)
        if c.secure:
            # The vehicle obeys only signed frames (its follower) and the bridge believes only signed telemetry
            # (its vehicle); a GCS without the key sees the telemetry but cannot command.
            args += ["--signing-key", str(secrets[f"vehicle{spec.id}"])]
        args += ["--vehicle", f"udpin:127.0.0.1:{api_port}", "--auto-reengage",
                 "--tlog", str(c.out / f"follower{spec.id}.tlog")]
        if c.vehicle_profile == Autopilot.ARDUPILOT:  # named after ArduCopter, it speaks as it (docs/vehicle.md)
            args += ["--autopilot", Autopilot.ARDUPILOT]
    elif c.vehicles == "external":
        # Vehicles this launcher does not own (PX4/ArduPilot SITL, real ones): never re-engaged by itself.
        args += ["--vehicle", external_vehicle_url(spec.vehicle_url, spec.id),
                 "--autopilot", c.scenario.vehicles.autopilot, "--tlog", str(c.out / f"follower{spec.id}.tlog")]
    else:
        args += ["--checkpoint", str(c.out / f"plant{spec.id}.json")]
    if c.start_timeout_s is not None:
        args += ["--start-timeout", repr(c.start_timeout_s)]
    if c.mode == Mode.REALTIME:
        # Spread the followers' MPC instants over delta (tick phases 0..P-1 in turn): otherwise every solve
        # of the swarm lands on the same tick, and the last to run waits for all the others.
        args += ["--mpc-phase", str(mpc_phase(spec.id, c.scenario.timing.ticks_per_mpc))]
    return vehicle, args


def _simulated_vehicle(c: RunConfig, spec: AgentSpec, secrets: Mapping[str, Path],
                       port: Callable[[int], int]) -> tuple[ChildSpec, int]:
    """Follower ``spec``'s simulated MAVLink vehicle, and the UDP port its follower listens on."""
    api_port, api_local, gcs_local = port(socket.SOCK_DGRAM), port(socket.SOCK_DGRAM), port(socket.SOCK_DGRAM)
    ned = local_position_ned_from_follower_state_nwu(spec.initial_state)
    if c.scenario.vehicles.local_origin_nwu_m(spec.initial_state) is not None:
        ned = (0.0, 0.0, *ned[2:])  # as a real one, its local frame starts where it is; its link places it there
    argv = [
        "--instance", str(spec.id), "--sysid", str(spec.id), "--api-remote-port", str(api_port),
        "--api-local-port", str(api_local), "--gcs-local-port", str(gcs_local),
        "--init-ned", ",".join(repr(float(v)) for v in ned[:3]),
        "--init-vel-ned", ",".join(repr(float(v)) for v in ned[3:]),
        "--mass-kg", repr(float(spec.model_params["mass_kg"])),
        "--gravity", repr(float(spec.model_params["gravity_mps2"])),
        "--hover-thrust", repr(c.scenario.vehicles.hover_thrust), "--profile", c.vehicle_profile,
        *(["--attitude-lag-s", repr(lag)] if (lag := c.scenario.vehicles.attitude_lag_s) is not None else []),
        "--seed", str(c.seed * 100 + spec.id), "--stats-file", str(c.out / f"vehicle{spec.id}.json"),
        # Every vehicle starts on the ground, in every mode; its follower lifts off (agents.ground).
        "--ground-down-m", repr(float(ned[2])),
    ]
    if c.mode == Mode.LOCKSTEP:
        argv.append("--lockstep")
    if c.no_gcs:
        argv.append("--no-gcs")
    if c.secure:
        argv += ["--signing-key", str(secrets[f"vehicle{spec.id}"])]
    return ChildSpec(f"vehicle{spec.id}", Role.VEHICLE, _py("sim.vehicle", *argv),
                     c.out / "logs" / f"vehicle{spec.id}.log"), api_port
