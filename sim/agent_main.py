"""`swarm agent`: one follower process against any vehicle (composition root: picks the vehicle link)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from agents.bus import DEFAULT_ENDPOINT, Bus, KeySpace
from agents.errors import SwarmError
from agents.follower import run_follower
from agents.follower_core import FollowerCore
from agents.runtime import EPOCH_HELP, RunSettings, StopFlag, epoch_argument, initial_epoch
from agents.scenario import load_scenario


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm agent", description="Run one follower (observers + MPC + vehicle link).")
    p.add_argument("--id", type=int, required=True, help="follower id i (1..M)")
    p.add_argument("--scenario", required=True, help="scenario .toml (or ex1/ex2)")
    p.add_argument("--vehicle", help="MAVLink URL of the vehicle (udpin:0.0.0.0:14541, tcp:host:5760, /dev/ttyACM0);"
                                     " without it the follower drives an in-process truth plant")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--run", default="default", help="run id (keys <prefix>/<run>/...)")
    p.add_argument("--prefix", default="swarm")
    p.add_argument("--router", default=DEFAULT_ENDPOINT, help="Zenoh router (the proxy or zenohd) to connect to")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="realtime")
    p.add_argument("--links", choices=("proxy", "direct"), help="default: the scenario's runtime.links")
    p.add_argument("--duration", type=float, help="default: the scenario's")
    p.add_argument("--epoch", type=epoch_argument, help=EPOCH_HELP)
    p.add_argument("--checkpoint", type=Path, help="plant checkpoint file (in-process plants survive restarts)")
    p.add_argument("--tlog", type=Path, help="write the MAVLink link's .tlog here")
    p.add_argument("--signing-key", type=Path, help="MAVLink 2 signing key file")
    p.add_argument("--auto-reengage", action="store_true",
                   help="re-enter offboard and re-arm by itself after a failsafe (simulation only)")
    p.add_argument("--mpc-phase", type=int, default=0, metavar="TICKS",
                   help="realtime: MPC instants at m*delta + TICKS*h, 0 <= TICKS < delta/h (default 0; `swarm up` "
                        "spreads the followers' phases over delta)")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format=f"%(asctime)s follower{args.id} %(levelname)s %(message)s")
    log = logging.getLogger("swarm.agent")
    from sim.cli import resolve_scenario

    scenario = load_scenario(resolve_scenario(args.scenario))
    if not 1 <= args.id <= scenario.num_followers:
        print(f"swarm agent: error: --id {args.id}: the scenario has followers 1..{scenario.num_followers}",
              file=sys.stderr)
        return 2
    ticks_per_mpc = scenario.timing.ticks_per_mpc
    if not 0 <= args.mpc_phase < ticks_per_mpc:
        print(f"swarm agent: error: --mpc-phase {args.mpc_phase}: must lie in 0..{ticks_per_mpc - 1} "
              f"(delta / h = {ticks_per_mpc} ticks per MPC period)", file=sys.stderr)
        return 2
    spec = scenario.agent(args.id)
    stop = StopFlag().install()
    if args.vehicle:
        from bridge.link import MavlinkVehicleLink

        model = spec.model()
        link = MavlinkVehicleLink(
            # The MPC's own model moves a telemetry sample to the MPC instant (bridge/sample_time.py).
            acceleration=lambda x, u: model.highest_derivative(x, u),
            url=args.vehicle, autopilot=args.autopilot,
            mass_kg=float(spec.model_params.get("mass_kg", 2.618)),
            gravity_mps2=float(spec.model_params.get("gravity_mps2", 9.81)),
            source_system=200 + args.id, hover_thrust=scenario.vehicles.hover_thrust,
            lockstep=args.mode == "lockstep", tlog_path=str(args.tlog) if args.tlog else None,
            signing_key_path=str(args.signing_key) if args.signing_key else None,
            auto_reengage=args.auto_reengage,
        )
    else:
        from sim.plant_link import PlantLink

        # Realtime: checkpoint at most once a second (it is on the control path); lockstep: at every command.
        link = PlantLink(spec, args.checkpoint, min_interval_s=1.0 if args.mode == "realtime" else 0.0)
    settings = RunSettings(
        KeySpace(args.prefix, args.run), args.mode, args.duration or scenario.timing.duration_s,
        initial_epoch(args.epoch), args.links or scenario.runtime.links, mpc_phase_ticks=args.mpc_phase,
    )
    core = FollowerCore(scenario, args.id)
    try:
        with Bus(args.router) as bus:
            reason = run_follower(core, bus, link, settings, stop)
    except SwarmError as exc:  # no vehicle, or --epoch launcher with no launcher: say so, no traceback
        log.error("follower %d: %s", args.id, exc)
        return 1
    log.info("follower %d stopping: %s", args.id, reason)
    return 0


if __name__ == "__main__":
    sys.exit(main())
