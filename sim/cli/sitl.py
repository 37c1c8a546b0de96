"""`swarm sitl px4|ardupilot`: N real SITL instances on the field template's ports, until Ctrl-C or SIGTERM.

    swarm sitl px4 --count 5 --build ~/PX4-Autopilot/build/px4_sitl_default      # PX4 SIH x5
    swarm sitl ardupilot --count 3 --build ~/ardupilot                            # ArduCopter x3
    swarm up field.toml --vehicles external                                       # in another terminal

Instance i is follower i's vehicle (UDP 14540 + i); ``sim.sitl.fleet`` says what each autopilot is given.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from agents.errors import SwarmError
from agents.runtime import StopFlag
from sim.cli.common import configure_logging, run_command
from sim.sitl.fleet import AUTOPILOTS, SitlError, SitlFleet, parse_params, resolve_build
from sim.sitl.rest_offset import offset_fleet_rest_altitude

log = logging.getLogger("swarm.sitl")


def build_parser() -> argparse.ArgumentParser:
    """`swarm sitl`'s command line."""
    p = argparse.ArgumentParser(prog="swarm sitl", description=__doc__.split("\n")[0].split(": ", 1)[1])
    p.add_argument("autopilot", choices=sorted(map(str, AUTOPILOTS)), help="which SITL to start")
    p.add_argument("--count", type=int, default=1, help="number of instances (default 1)")
    p.add_argument("--first", type=int, default=1, help="first instance number = first follower id (default 1)")
    p.add_argument("--build", help="PX4: build/px4_sitl_default (or the source tree); ArduPilot: the source tree "
                                   "with build/sitl/bin/arducopter (default: $PX4_SITL_BUILD / $ARDUPILOT_SITL_BUILD)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="an autopilot parameter for every instance (repeatable; e.g. SIH_KDV=0)")
    p.add_argument("--workdir", type=Path, help="where the instances' working directories go (default: a new "
                                                "private temporary directory, removed at the end)")
    p.add_argument("--keep", action="store_true", help="keep the working directories (consoles, logs)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: until a signal)")
    p.add_argument("--ready-timeout", type=float, default=60.0, metavar="S",
                   help="seconds each instance may take to start (default 60)")
    p.add_argument("--rest-altitude-offset-m", type=float, default=0.0, metavar="M",
                   help="force each vehicle's estimator to read its resting altitude M higher (negative: lower), "
                        "once it has a position: the take-off a follower must find from the vehicle "
                        "(sim.sitl.rest_offset; default 0)")
    p.add_argument("--log-level", default="INFO")
    return p


def _run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level, "sitl")
    autopilot = AUTOPILOTS[args.autopilot]
    try:
        params = parse_params(args.param)
        fleet = SitlFleet(autopilot, resolve_build(autopilot, args.build), args.count, first=args.first,
                          params=params, workroot=args.workdir, keep=args.keep)
    except (ValueError, SitlError) as exc:
        raise SwarmError(str(exc)) from None
    stop = StopFlag().install()
    try:
        fleet.start(ready_timeout_s=args.ready_timeout)
        offset_fleet_rest_altitude(fleet, args.rest_altitude_offset_m)
    except (SitlError, ValueError) as exc:
        fleet.stop()
        raise SwarmError(str(exc)) from None
    stop.in_setup = False
    ports = ", ".join(f"{i.number}: udpin:0.0.0.0:{i.api_port}" for i in fleet.instances)
    print(f"swarm sitl: {args.count} {autopilot.name} instance(s) up; follower vehicle URLs {ports}; Ctrl-C stops",
          flush=True)
    ended = time.monotonic() + args.duration if args.duration is not None else None
    died = False
    try:
        while not stop.stopped:
            if fleet.dead():
                died = True
                stop.set("an instance exited")
                break
            if ended is not None and time.monotonic() >= ended:
                stop.set("end of --duration")
                break
            stop.sleep(0.5)
    finally:
        fleet.stop()
    log.info("sitl stopping: %s", stop.reason)
    return 1 if died else 0


def main(argv: list[str] | None = None) -> int:
    """`swarm sitl`: a missing build or a bad flag is one line on stderr and a non-zero exit."""
    args = build_parser().parse_args(argv)
    return run_command("swarm sitl", lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
