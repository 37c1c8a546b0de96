"""`swarm`: the dispatcher. Global options come first (``swarm --log-level DEBUG status``), then a command.

``swarm reproduce`` is defined here; every other command's module parses the rest of its command line
(``PASSTHROUGH``). A global ``--log-level`` is handed on to a command that takes one.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import time
from pathlib import Path

from agents.scenario import builtin_scenarios, load_scenario, resolve_scenario
from sim.cli.common import ProgressBar, print_summary, run_command

PASSTHROUGH = {
    "up": "sim.cli.up:main",
    "agent": "sim.cli.agent:main",
    "leader": "sim.cli.leader:main",
    "proxy": "sim.cli.proxy:main",
    "recorder": "sim.cli.recorder:main",
    "status": "sim.cli.admin:status_main",
    "fault": "sim.cli.admin:fault_main",
    "acl": "sim.cli.acl:main",
    "vehicle": "sim.vehicle.cli:main",
    "bench": "sim.cli.bench:main",
    "sitl": "sim.cli.sitl:main",
    "view": "sim.cli.view:main",
    "export": "sim.cli.export:main",
}
"""Commands whose own module parses the rest of the command line (module:function)."""

TAKES_LOG_LEVEL = frozenset({"up", "agent", "leader", "proxy", "recorder", "vehicle", "sitl", "view"})
"""Pass-through commands that accept ``--log-level`` (the global one is handed on to them)."""


def _reproduce(args: argparse.Namespace) -> int:
    from sim.world.reference import run_reference

    scenario = load_scenario(resolve_scenario(args.scenario))
    duration = args.duration if args.duration is not None else scenario.timing.duration_s
    seed = args.seed if args.seed is not None else scenario.seed
    out = Path(args.out) if args.out else Path("runs") / f"{scenario.name}-reference-seed{seed}"
    started = time.monotonic()
    progress = ProgressBar(f"reproduce {scenario.name}")
    result = run_reference(scenario, seed=seed, duration_s=duration, progress=progress)
    summary = result.log.write(out, duration, extra={"wall_s": round(time.monotonic() - started, 3)})
    if not args.no_figures:
        from sim.results.figures import write_figures

        write_figures(result.log, out / "figures", parallel=True)
    print_summary(summary, out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser: global options and the list of commands."""
    parser = argparse.ArgumentParser(prog="swarm", description=__doc__.split("\n")[0])
    parser.add_argument("--log-level", help="log level of the command (INFO, DEBUG, WARNING, ...)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    rep = sub.add_parser("reproduce", help="run a scenario in the in-process reference simulation")
    rep.add_argument("scenario", help=f"a built-in scenario ({', '.join(builtin_scenarios())}) or a .toml")
    rep.add_argument("--out", help="results directory (default runs/<scenario>-reference-seed<N>)")
    rep.add_argument("--seed", type=int, help="overrides the scenario's seed")
    rep.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    rep.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    for name in PASSTHROUGH:
        sub.add_parser(name, help=f"see `swarm {name} --help`", add_help=False)
    return parser


def _split_globals(argv: list[str]) -> tuple[list[str], str | None, list[str]]:
    """(global options, the command or None, the command's own arguments)."""
    k = 0
    while k < len(argv):
        token = argv[k]
        if token == "--log-level":
            k += 2
        elif token.startswith("-"):
            k += 1
        else:
            return argv[:k], token, argv[k + 1:]
    return argv, None, []


def main(argv: list[str] | None = None) -> int:
    """`swarm [--log-level L] COMMAND ...`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    global_argv, command, rest = _split_globals(argv)
    if command in PASSTHROUGH:
        options = build_parser().parse_args([*global_argv, "reproduce", "-"])  # validates the global options
        if options.log_level and command in TAKES_LOG_LEVEL and "--log-level" not in rest:
            rest = ["--log-level", options.log_level, *rest]
        module, _, function = PASSTHROUGH[command].partition(":")
        return run_command(f"swarm {command}", lambda: getattr(importlib.import_module(module), function)(rest))
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=(args.log_level or "WARNING").upper(),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return run_command("swarm reproduce", lambda: _reproduce(args))


if __name__ == "__main__":
    sys.exit(main())
