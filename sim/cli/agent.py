"""`swarm agent`: one follower process against any vehicle (composition root: picks the vehicle link)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from agents.bus import Bus, KeySpace
from agents.errors import SwarmError
from agents.follower import run_follower
from agents.follower_core import FollowerCore
from agents.kinds import Autopilot, Mode, words
from agents.runtime import RunSettings, StopFlag, initial_epoch
from agents.scenario import AgentSpec, Scenario
from agents.scenario.model import ROUTINGS
from agents.vehicle_link import VehicleLink
from sim.cli.common import (
    VEHICLE_REFUSED_EXIT_CODE,
    DeprecatedAlias,
    add_run_arguments,
    configure_logging,
    resolve_run,
    run_command,
)

log = logging.getLogger("swarm.agent")

DEFAULT_START_TIMEOUT_S = 30.0
"""How long the vehicle link may take to come up (ArduPilot SITL has a position only ~41 s after boot)."""


def build_parser() -> argparse.ArgumentParser:
    """`swarm agent`'s command line (the run flags are ``sim.cli.common``'s)."""
    p = argparse.ArgumentParser(prog="swarm agent", description="Run one follower (observers + MPC + vehicle link).")
    p.add_argument("--id", type=int, required=True, help="follower id i (1..M)")
    add_run_arguments(p)
    p.add_argument("--vehicle", help="MAVLink URL of the vehicle (udpin:0.0.0.0:14541, tcp:host:5760, /dev/ttyACM0);"
                                     " default: the scenario's agents[i].vehicle_url; with neither, the follower "
                                     "drives an in-process truth plant")
    p.add_argument("--autopilot", choices=words(Autopilot),
                   help="the vehicle's autopilot (default: the scenario's [vehicles] autopilot)")
    p.add_argument("--routing", choices=ROUTINGS,
                   help="how the estimates travel: through the proxy, or direct (default: the scenario's [runtime] "
                        "routing)")
    p.add_argument("--links", choices=ROUTINGS, action=DeprecatedAlias, dest="routing", help=argparse.SUPPRESS)
    p.add_argument("--start-timeout", type=float, default=DEFAULT_START_TIMEOUT_S, metavar="S",
                   help=f"seconds the vehicle link may take to come up (default {DEFAULT_START_TIMEOUT_S:g}; "
                        "ArduPilot SITL needs ~60)")
    p.add_argument("--checkpoint", type=Path, help="plant checkpoint file (in-process plants survive restarts)")
    p.add_argument("--tlog", type=Path, help="write the MAVLink link's .tlog here")
    p.add_argument("--signing-key", type=Path, help="MAVLink 2 signing key file")
    p.add_argument("--auto-reengage", action="store_true",
                   help="re-enter offboard and re-arm by itself after a failsafe (simulation only)")
    p.add_argument("--mpc-phase", type=int, default=0, metavar="TICKS",
                   help="realtime: MPC instants at m*delta + TICKS*h, 0 <= TICKS < delta/h (default 0; `swarm up` "
                        "spreads the followers' phases over delta)")
    return p


def vehicle_link(args: argparse.Namespace, scenario: Scenario, spec: AgentSpec, mode: Mode) -> VehicleLink:
    """The follower's vehicle: MAVLink at ``--vehicle`` (or the scenario's ``vehicle_url``), else a plant."""
    url = args.vehicle or spec.vehicle_url
    if url:
        from bridge.link import MavlinkVehicleLink

        if spec.model_name != "uav":
            raise SwarmError(f"--vehicle: follower {spec.id} is a {spec.model_name} model, not a UAV")

        return MavlinkVehicleLink(
            url=url, autopilot=Autopilot(args.autopilot) if args.autopilot else scenario.vehicles.autopilot,
            mass_kg=float(spec.model_params["mass_kg"]), gravity_mps2=float(spec.model_params["gravity_mps2"]),
            source_system=200 + args.id, hover_thrust=scenario.vehicles.hover_thrust,
            lockstep=mode == Mode.LOCKSTEP, tlog_path=str(args.tlog) if args.tlog else None,
            signing_key_path=str(args.signing_key) if args.signing_key else None,
            auto_reengage=args.auto_reengage, common_origin=scenario.vehicles.origin,
            local_origin_nwu_m=None if (placed := scenario.vehicles.local_origin_nwu_m(spec.initial_state)) is None
            else tuple(float(v) for v in placed),
            # The scenario's safety envelope where it sets one (else the link's defaults).
            **{name: value for name in ("max_altitude_m", "max_distance_m", "max_tilt_deg")
               if (value := getattr(scenario.vehicles, name)) is not None},
        )
    from sim.world.plant_link import PlantLink

    # Realtime: checkpoint at most once a second (it is on the control path); lockstep: at every command.
    return PlantLink(spec, args.checkpoint, min_interval_s=1.0 if mode == Mode.REALTIME else 0.0)


def _run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level, f"follower{args.id}")
    options = resolve_run(args)
    scenario = options.scenario
    if not 1 <= args.id <= scenario.num_followers:
        print(f"swarm agent: error: --id {args.id}: the scenario has followers 1..{scenario.num_followers}",
              file=sys.stderr)
        return 2
    ticks_per_mpc = scenario.timing.ticks_per_mpc
    if not 0 <= args.mpc_phase < ticks_per_mpc:
        print(f"swarm agent: error: --mpc-phase {args.mpc_phase}: must lie in 0..{ticks_per_mpc - 1} "
              f"(delta / h = {ticks_per_mpc} ticks per MPC period)", file=sys.stderr)
        return 2
    if not args.start_timeout > 0.0:
        print(f"swarm agent: error: --start-timeout must be > 0 s, got {args.start_timeout}", file=sys.stderr)
        return 2
    spec = scenario.agent(args.id)
    stop = StopFlag().install()
    link = vehicle_link(args, scenario, spec, options.mode)
    settings = RunSettings(
        KeySpace(options.prefix, options.run or "default"), options.mode, options.duration_s,
        initial_epoch(args.epoch), args.routing or scenario.runtime.routing, mpc_phase_ticks=args.mpc_phase,
    )
    # Real vehicles start on the ground, and so do the simulated ones and the plants of `swarm up`: the follower
    # takes its ground from the vehicle when it arms it (Follower._ground_from_vehicle).
    core = follower_core(scenario, args.id, options.mode)
    try:
        with Bus(options.router) as bus:
            reason = run_follower(core, bus, link, settings, stop, start_timeout_s=args.start_timeout)
    except SwarmError as exc:
        from bridge.settings import LinkSetupError  # here, not on top: a plant follower never loads pymavlink

        if not isinstance(exc, LinkSetupError):
            raise
        # The vehicle said no: a restart would be refused again, so this exit code tells `swarm up` to give up.
        print(f"swarm agent: error: the vehicle refused follower {args.id}: {exc}", file=sys.stderr, flush=True)
        return VEHICLE_REFUSED_EXIT_CODE
    log.info("follower %d stopping: %s", args.id, reason)
    return 0


def follower_core(scenario: Scenario, agent_id: int, mode: Mode) -> FollowerCore:
    """Follower ``agent_id``'s math; realtime: its MPC's solves are bounded by ``[mpc] time_budget_s`` of CPU
    time (a late decision is Lemma 1's); lockstep: no budget, so a run is the same on any machine."""
    budget = scenario.mpc.time_budget_s if mode == Mode.REALTIME else None
    return FollowerCore(scenario, agent_id, time_budget_s=budget)


def main(argv: list[str] | None = None) -> int:
    """`swarm agent`: a bad flag, scenario, vehicle or router is one line on stderr and a non-zero exit."""
    args = build_parser().parse_args(argv)
    return run_command("swarm agent", lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
