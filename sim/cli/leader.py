"""`swarm leader`: the virtual leader process (node 0); the process itself is ``agents.leader.run_leader``."""

from __future__ import annotations

import argparse
import logging
import sys

from agents.bus import Bus, KeySpace
from agents.leader import run_leader
from agents.runtime import RunSettings, StopFlag, initial_epoch
from sim.cli.common import DEFAULT_RUN, add_run_arguments, configure_logging, resolve_run, run_command

log = logging.getLogger("swarm.leader")


def build_parser() -> argparse.ArgumentParser:
    """`swarm leader`'s command line (the run flags are ``sim.cli.common``'s)."""
    p = argparse.ArgumentParser(prog="swarm leader", description="The virtual leader (node 0) of a swarm.")
    add_run_arguments(p, seed=False)
    return p


def _run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level, "leader")
    options = resolve_run(args)
    stop = StopFlag().install()
    settings = RunSettings(KeySpace(options.prefix, options.run or DEFAULT_RUN), options.mode, options.duration_s,
                           initial_epoch(args.epoch))
    with Bus(options.router) as bus:
        reason = run_leader(options.scenario, bus, settings, stop)
    log.info("leader stopping: %s", reason)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`swarm leader`: a bad scenario or an unreachable router is one line on stderr and exit code 1."""
    args = build_parser().parse_args(argv)
    return run_command("swarm leader", lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
