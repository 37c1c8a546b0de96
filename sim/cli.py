"""`swarm`: the command line. Part of the composition root: it may import everything, nothing imports it."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path

from agents.errors import SwarmError

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"


def resolve_scenario(name_or_path: str) -> Path:
    """'ex1' -> deploy/scenarios/ex1.toml; anything else is a path."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        return candidate
    named = SCENARIO_DIR / f"{name_or_path}.toml"
    if not named.exists():
        known = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
        raise SwarmError(f"no scenario named {name_or_path!r} (known: {known}; or give a path to a .toml file)")
    return named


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


def _reproduce(args: argparse.Namespace) -> int:
    from agents.scenario import load_scenario
    from sim.reference import run_reference

    scenario = load_scenario(resolve_scenario(args.scenario))
    duration = args.duration if args.duration is not None else scenario.timing.duration_s
    seed = args.seed if args.seed is not None else scenario.seed
    out = Path(args.out) if args.out else Path("runs") / f"{scenario.name}-reference-seed{seed}"
    started = time.monotonic()
    progress = ProgressBar(f"reproduce {scenario.name}")
    result = run_reference(scenario, seed=seed, duration_s=duration, progress=progress)
    summary = result.log.write(out, duration, extra={"wall_s": round(time.monotonic() - started, 3)},
                               figures=not args.no_figures, parallel_figures=True)
    _print_summary(summary, out)
    return 0


def _print_summary(summary: dict, out: Path) -> None:  # type: ignore[type-arg]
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


def _passthrough(module: str) -> Callable[[list[str]], int]:
    def run(argv: list[str]) -> int:
        import importlib

        name, _, function = module.partition(":")
        return int(getattr(importlib.import_module(name), function or "main")(argv))

    return run


# Subcommands whose own module parses the rest of the command line.
PASSTHROUGH = {
    "acl": "sim.acl",
    "vehicle": "sim.vehicle.cli:main",
    "agent": "sim.agent_main",
    "leader": "agents.leader",
    "up": "sim.launch",
    "status": "sim.admin:status_main",
    "fault": "sim.admin:fault_main",
    "proxy": "sim.proxy",
    "recorder": "sim.recorder",
    "bench": "sim.bench_cli",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm", description=__doc__)
    parser.add_argument("--log-level", default="WARNING")
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("reproduce", help="run a scenario in the in-process reference simulation")
    rep.add_argument("scenario", help="ex1, ex2 or a path to a scenario .toml")
    rep.add_argument("--out", help="results directory (default runs/<scenario>-reference-seed<N>)")
    rep.add_argument("--seed", type=int, help="overrides the scenario's seed")
    rep.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    rep.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    rep.set_defaults(func=_reproduce)
    for name in PASSTHROUGH:
        sub.add_parser(name, help=f"see `swarm {name} --help`", add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Passthrough subcommands own their flags (e.g. `swarm vehicle --instance 1`).
    for k, token in enumerate(argv):
        if token in PASSTHROUGH:
            try:
                return _passthrough(PASSTHROUGH[token])(argv[k + 1:])
            except SwarmError as exc:
                print(f"swarm {token}: error: {exc}", file=sys.stderr)
                return 2
        if not token.startswith("-"):
            break
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return int(args.func(args))
    except SwarmError as exc:
        print(f"swarm: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
