"""`swarm proxy`: the fault-injecting Zenoh router of a swarm (the forwarding itself is ``sim.network.proxy``)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time

from agents import wire
from agents.bus import Bus, KeySpace
from agents.errors import SwarmError
from agents.kinds import Mode
from agents.runtime import EPOCH_FROM_LAUNCHER, await_epoch
from sim.cli.common import DEFAULT_RUN, add_run_arguments, configure_logging, resolve_run, run_command
from sim.network.proxy import Proxy

log = logging.getLogger("swarm.proxy")


def build_parser() -> argparse.ArgumentParser:
    """`swarm proxy`'s command line (the run flags are ``sim.cli.common``'s)."""
    p = argparse.ArgumentParser(prog="swarm proxy", description="The fault-injecting Zenoh router of a swarm.")
    add_run_arguments(p)
    p.add_argument("--listen", help="endpoint of the embedded router (default: the scenario's [runtime] listen)")
    p.add_argument("--await", dest="awaited", action="append", default=[], metavar="NAME",
                   help="lockstep: also wait for the liveliness token alive/NAME before tick 0 (e.g. recorder)")
    for action in p._actions:
        if action.dest == "router":
            action.help = "use an external router at this endpoint instead of embedding one"
    return p


def _run(args: argparse.Namespace) -> int:
    """Realtime ``--epoch launcher`` (how `swarm up` starts it): route as the router at once, but start the
    proxy's own clock (forwarding, fault schedules) only when the launcher has fixed the epoch."""
    configure_logging(args.log_level, "proxy")
    options = resolve_run(args)
    keys = KeySpace(options.prefix, options.run or DEFAULT_RUN)
    embedded = not options.router_given
    endpoint = options.router if options.router_given else (args.listen or options.scenario.runtime.listen)
    # Zenoh's thread pools even as a client of an external router: the proxy forwards and sends the clocks from
    # its callbacks, many messages per callback (agents/bus.py: make_config).
    with Bus(endpoint, router=embedded, single_thread=False) as bus:
        from_launcher = args.epoch == EPOCH_FROM_LAUNCHER
        epoch = args.epoch if isinstance(args.epoch, float) else time.monotonic()
        if from_launcher and options.mode == Mode.REALTIME:
            early_stop = threading.Event()
            signal.signal(signal.SIGTERM, lambda _signum, _frame: early_stop.set())
            signal.signal(signal.SIGINT, lambda _signum, _frame: early_stop.set())
            try:
                awaited = await_epoch(bus, keys, early_stop)
            except SwarmError as exc:
                log.error("proxy: %s", exc)
                return 1
            if awaited is None:
                log.info("proxy stopping before the run started (signal)")
                return 0
            epoch = awaited
        proxy = Proxy(options.scenario, bus, keys, mode=options.mode, seed=options.seed,
                      duration_s=options.duration_s, epoch=epoch, awaited=frozenset(args.awaited))

        def stop(signum: int, _frame: object) -> None:
            proxy.stop_reason = f"signal {signal.Signals(signum).name}"
            proxy.stop_event.set()

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        proxy.run()
        if proxy.stop_reason != "end of run" and not proxy.stop_event.is_set():
            log.error("proxy stopping: %s", proxy.stop_reason)
            return 1
        if proxy.mode == Mode.LOCKSTEP and not proxy.stop_event.is_set():
            # Stay up (as the router) until the launcher stops us, so the others can finish and report.
            proxy.stop_event.wait()
        log.info("proxy stopping: %s; %s", proxy.stop_reason, json.dumps(proxy.stats.as_dict()))
        bus.put(keys.status("proxy"), wire.encode_map("proxy", proxy.describe()))
    return 0


def main(argv: list[str] | None = None) -> int:
    """`swarm proxy`: a bad scenario or an unreachable router is one line on stderr and exit code 1."""
    args = build_parser().parse_args(argv)
    return run_command("swarm proxy", lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main())
