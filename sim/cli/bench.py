"""`swarm bench ...`: benchmarks of the observers on the reference simulation (composition root, like sim/cli.py).

    swarm bench resilience [--quick] [--out DIR] [--workers N] [--seeds N] [--no-figures] [--replot DIR]
    python -m sim.cli.bench resilience --quick

The work is in ``sim.resilience``; this module only parses arguments, loads the scenarios and prints progress.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from agents.errors import SwarmError


class _Progress:
    """One line per 10 % on stderr."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.started = time.monotonic()
        self._decile = -1

    def __call__(self, fraction: float) -> None:
        if int(fraction * 10) > self._decile:
            self._decile = int(fraction * 10)
            print(f"{self.label}: {100 * fraction:.0f}% ({time.monotonic() - self.started:.0f} s)", file=sys.stderr,
                  flush=True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log-level", default="WARNING")
    sub = parser.add_subparsers(dest="benchmark", required=True)
    res = sub.add_parser("resilience", help="fault sweeps: adaptive vs fixed-gain observers, delay compensation")
    res.add_argument("--quick", action="store_true", help="a CI-sized slice (under 2 minutes)")
    res.add_argument("--out", help="results directory (default runs/bench-resilience[-quick])")
    res.add_argument("--workers", type=int, default=None, help="worker processes (default: min(2, CPUs))")
    res.add_argument("--seeds", type=int, default=None, help="number of seeds (default 5, quick 3; minimum 3)")
    res.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    res.add_argument("--replot", metavar="DIR", help="re-draw the report of a finished run in DIR (no new runs)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return _resilience(args)
    except SwarmError as exc:
        print(f"swarm bench: error: {exc}", file=sys.stderr)
        return 2


def _resilience(args: argparse.Namespace) -> int:
    from agents.scenario import load_scenario, resolve_scenario
    from sim.resilience.engine import default_workers, run_benchmark
    from sim.resilience.plan import EXAMPLES, FULL_SEEDS, QUICK_SEEDS, full_plan, quick_plan
    from sim.resilience.report import headline, write_report
    from sim.resilience.results import load_result

    if args.replot:
        result = load_result(Path(args.replot))
        print(f"report: {write_report(result, Path(args.replot), figures=not args.no_figures)}")
        return 0
    if args.seeds is not None and args.seeds < 3:
        raise SwarmError("--seeds must be at least 3 (orderings are only claimed when they hold across seeds)")
    scenarios = {name: load_scenario(resolve_scenario(name)) for name in EXAMPLES}
    if args.quick:
        seeds = tuple(range(1, 1 + (args.seeds or len(QUICK_SEEDS))))
        tasks = quick_plan(seeds)
    else:
        seeds = tuple(range(1, 1 + (args.seeds or len(FULL_SEEDS))))
        tasks = full_plan(seeds)
    workers = args.workers if args.workers is not None else default_workers()
    out = Path(args.out) if args.out else Path("runs") / f"bench-resilience{'-quick' if args.quick else ''}"
    print(f"bench resilience{' --quick' if args.quick else ''}: {len(tasks)} runs, seeds {seeds[0]}..{seeds[-1]}, "
          f"{workers} worker(s) -> {out}", file=sys.stderr)
    result = run_benchmark(tasks, scenarios, workers=workers, progress=_Progress("bench resilience"),
                           quick=args.quick)
    report = write_report(result, out, figures=not args.no_figures)
    print(f"{len(result.records)} runs in {result.wall_s:.0f} s; report: {report}")
    for line in headline(result.records):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
