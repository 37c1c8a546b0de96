"""What every `swarm` process command shares: one definition of each run flag, its default, and the errors.

Every process of a run (``swarm up``, ``agent``, ``leader``, ``proxy``, ``recorder``) takes the same run flags
with the same defaults, shown in ``--help``: the scenario (``ex1``, ``ex2``, a built-in name or a path), the run
id, and the defaults a scenario gives under ``[runtime]`` (mode, key prefix, router endpoint) and ``[timing]``
(duration) and its seed. A field operator who starts the processes by hand with the same scenario therefore gets
the same mode, keys and router in every one of them.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.errors import SwarmError
from agents.kinds import Mode, words
from agents.runtime import EPOCH_HELP, epoch_argument
from agents.scenario import Scenario, builtin_scenarios, load_scenario, resolve_scenario

DEFAULT_RUN = "default"
"""The run id of a process started by hand (``swarm up`` generates one per run and gives it to its children)."""

MODES = words(Mode)
"""``--mode``'s choices."""


class DeprecatedAlias(argparse.Action):
    """An old flag name that still works, saying which one replaced it (on stderr, once per use)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        replaced_by = "--" + self.dest.replace("_", "-")
        print(f"{parser.prog}: warning: {option_string} is deprecated: use {replaced_by}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_run_arguments(parser: argparse.ArgumentParser, *, scenario_positional: bool = False,
                      scenario_default: str | None = None, run_default: str | None = DEFAULT_RUN,
                      epoch: bool = True, seed: bool = True, router_help: str | None = None) -> None:
    """Add the run flags every process command shares (see the module docstring) to ``parser``.

    Flags whose default is the scenario's are left ``None`` here and filled in by ``resolve_run``.
    ``router_help``: the ``--router`` help of a command for which the flag means more (``swarm up``).
    """
    names = ", ".join(builtin_scenarios())
    if scenario_positional:
        parser.add_argument("scenario", nargs="?", default=scenario_default,
                            help=f"a built-in scenario ({names}) or a scenario .toml (default {scenario_default})")
    else:
        parser.add_argument("--scenario", required=scenario_default is None, default=scenario_default,
                            help=f"a built-in scenario ({names}) or a scenario .toml")
    parser.add_argument("--run", default=run_default,
                        help=f"run id: keys <prefix>/<run>/... (default {run_default or 'generated'})")
    parser.add_argument("--prefix", help="Zenoh key prefix (default: the scenario's [runtime] key_prefix)")
    parser.add_argument("--router", help=router_help or "Zenoh router to connect to (default: the scenario's "
                                                       "[runtime] listen)")
    parser.add_argument("--mode", choices=MODES, help="lockstep or realtime (default: the scenario's [runtime] mode)")
    parser.add_argument("--duration", type=float, help="seconds of the run (default: the scenario's [timing])")
    if seed:
        parser.add_argument("--seed", type=int, help="the run's seed (default: the scenario's)")
    if epoch:
        parser.add_argument("--epoch", type=epoch_argument, help=EPOCH_HELP)
    parser.add_argument("--log-level", default="INFO", help="INFO (default), DEBUG, WARNING, ...")


@dataclass(frozen=True)
class RunOptions:
    """The run flags after the scenario's defaults are applied."""

    scenario: Scenario
    scenario_path: Path
    run: str | None
    prefix: str
    router: str
    """The endpoint a client connects to (the scenario's ``[runtime] listen`` unless ``--router``)."""
    router_given: bool
    """``--router`` was given (the proxy and ``swarm up`` then use an external router instead of embedding one)."""
    mode: Mode
    duration_s: float
    seed: int


def resolve_run(args: argparse.Namespace) -> RunOptions:
    """Load the scenario named by ``args`` and fill the flags left to its defaults; ``ScenarioError`` if bad."""
    path = resolve_scenario(args.scenario)
    scenario = load_scenario(path)
    runtime = scenario.runtime
    duration = args.duration if args.duration is not None else scenario.timing.duration_s
    if not duration > 0.0:
        raise SwarmError(f"--duration must be > 0 s, got {args.duration}")
    seed = getattr(args, "seed", None)
    return RunOptions(
        scenario=scenario, scenario_path=path, run=args.run,
        prefix=args.prefix if args.prefix is not None else runtime.key_prefix,
        router=args.router if args.router is not None else runtime.listen,
        router_given=args.router is not None,
        mode=Mode(args.mode) if args.mode is not None else runtime.mode,
        duration_s=float(duration), seed=seed if seed is not None else scenario.seed,
    )


def configure_logging(level: str, name: str) -> None:
    """Log lines of a process: time, the process's name, level, message."""
    logging.basicConfig(level=level.upper(), format=f"%(asctime)s {name} %(levelname)s %(message)s")


ERROR_EXIT_CODE = 2
"""Exit code of a command that could not do what was asked (a ``SwarmError``), as argparse's for a bad flag."""


VEHICLE_REFUSED_EXIT_CODE = 3
"""Exit code of a follower whose vehicle refused it (a refused command or arming, the wrong autopilot, a vehicle
armed in another mode, a breached envelope): starting it again would be refused again, so ``swarm up`` gives up
on it at once instead of restarting it (docs/architecture.md, "The launcher: a plan and a supervisor")."""

STORAGE_EXIT_CODE = 4
"""Exit code of a recorder whose results directory refused a write (disk full, read-only, failing): it stopped
recording on purpose, keeping what it had written; a restart would fail again, so ``swarm up`` does not restart
it and the swarm flies on (``sim.cli.recorder``)."""

RECORDING_STOPPED = "recording stopped"
"""How the recorder's one line about it begins (the launcher repeats that line from the recorder's log)."""


def run_command(prog: str, body: Callable[[], int]) -> int:
    """Run a command's body; a ``SwarmError`` (bad scenario, unreachable router, ...) is one line on stderr and
    ``ERROR_EXIT_CODE``, never a traceback."""
    try:
        return int(body())
    except SwarmError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr, flush=True)
        return ERROR_EXIT_CODE


class ProgressBar:
    """A one-line progress bar on stderr (a plain line per 10% when stderr is not a terminal)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.started = time.monotonic()
        self.tty = sys.stderr.isatty()
        self._last_decile = -1

    def __call__(self, fraction: float) -> None:
        elapsed = time.monotonic() - self.started
        if self.tty:
            filled = int(30 * fraction)
            bar = "#" * filled + "." * (30 - filled)
            sys.stderr.write(f"\r{self.label} [{bar}] {100 * fraction:5.1f}% {elapsed:5.1f}s")
            if fraction >= 1.0:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif int(fraction * 10) > self._last_decile:
            self._last_decile = int(fraction * 10)
            print(f"{self.label}: {100 * fraction:.0f}% ({elapsed:.1f}s)", file=sys.stderr, flush=True)


def print_summary(summary: dict[str, Any], out: Path) -> None:
    """The run's results table: one row per follower from summary.json."""
    run = f"{summary['scenario']} ({summary['mode']}, seed {summary['seed']}, {summary['duration_s']} s)"
    print(f"{run}: results in {out}")
    print(f"{'agent':>5} {'formation':>10} {'leader':>10} {'dynamics':>10} {'displace':>10} {'viol':>5} "
          f"{'solves':>6} {'fallbk':>6} {'p50 ms':>7} {'p99 ms':>7} {'cpu p50':>7}")
    for a in summary["agents"]:
        if "formation_error_final" not in a:
            print(f"{a['id']:>5}  (no data)")
            continue
        print(f"{a['id']:>5} {a['formation_error_final']:10.3e} {a['leader_state_error_final']:10.3e} "
              f"{a['dynamics_error_final']:10.3e} {a['displacement_error_final']:10.3e} "
              f"{a['input_bound_violations']:>5} {a['mpc_solves']:>6} {a['mpc_fallbacks']:>6} "
              f"{(a['mpc_solve_ms_p50'] or float('nan')):7.3f} {(a['mpc_solve_ms_p99'] or float('nan')):7.3f} "
              f"{(a.get('mpc_solve_cpu_ms_p50') or float('nan')):7.3f}")
