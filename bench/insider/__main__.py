"""``python -m bench.insider [--quick] [--no-swarm | --swarm-only] [--out DIR]``: the insider benchmark.

Prints three tables and writes them as JSON to ``DIR/insider.json`` (default ``runs/bench-insider``):
  lies         per scenario and lie (``bench.insider.lies``: the issue's sizes and ones within the tolerances),
               in the reference closed loop, liar = follower 1 from t = 23 s: time to detect (first honest
               follower, and its last out-neighbour), nodes falsely accused, honest followers' largest
               formation error after the onset (m)
  false alarms per scenario, the resilience benchmark's faults (paper, fading, on-off, loss x delay) with no
               liar: detections (every one is false)
  swarm        one realtime ``swarm up`` per lie kind (the issue's sizes) and scenario, follower 1's own login
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from agents.scenario import load_scenario, resolve_scenario
from bench.insider.lies import ISSUE_SIZES, KINDS, SMALL_SIZES, Lie
from bench.insider.sweep import fault_cases, run_faults, run_lie

SCENARIOS = ("ex2", "ex2_redundant")
FALSE_ALARM_SCENARIOS = ("ex1", *SCENARIOS)
"""Example 1 too: its [insider] has its own tolerances (its lies would need other sizes)."""


def _num(value: Any, fmt: str = ".2f") -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, fmt)


def lie_table(quick: bool) -> list[dict[str, Any]]:
    rows = []
    for name in SCENARIOS:
        scenario = load_scenario(resolve_scenario(name))
        rows.append(run_lie(scenario, None))
        for kind in KINDS:
            for size in (ISSUE_SIZES[kind],) if quick else (ISSUE_SIZES[kind], SMALL_SIZES[kind]):
                rows.append(run_lie(scenario, Lie(kind, size)))
                print(f"  {name}: {rows[-1]['lie']} done", file=sys.stderr, flush=True)
    return rows


def false_alarm_table(quick: bool, seeds: tuple[int, ...]) -> list[dict[str, Any]]:
    rows = []
    for name in FALSE_ALARM_SCENARIOS:
        scenario = load_scenario(resolve_scenario(name))
        for case in fault_cases(name, quick):
            for seed in seeds:
                rows.append(run_faults(scenario, case, seed))
        print(f"  {name}: false alarms done", file=sys.stderr, flush=True)
    return rows


def swarm_table(out: Path) -> list[dict[str, Any]]:
    from bench.insider.swarm import run_swarm_lie  # starts real swarms: only when asked

    rows = []
    for name in SCENARIOS:
        for kind in KINDS:
            rows.append(run_swarm_lie(name, kind, ISSUE_SIZES[kind], out / f"{name}-{kind}"))
            print(f"  swarm {name}: {kind} done", file=sys.stderr, flush=True)
    return rows


def format_lies(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'scenario':<14} {'lie':<20} {'detect s':>8} {'all out s':>9} {'false':>5} {'honest max m':>12}"]
    for r in rows:
        lines.append(f"{r['scenario']:<14} {r['lie']:<20} {_num(r['time_to_detect_s']):>8} "
                     f"{_num(r['all_out_neighbours_s']):>9} {len(r['false_alarms']):>5} "
                     f"{_num(r['honest_max_error_m'], '.3f'):>12}")
    return "\n".join(lines)


def format_false_alarms(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'scenario':<14} {'faults':<26} {'runs':>4} {'false alarms':>12} {'final error m':>13}"]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["case"]), []).append(r)
    for (scenario, case), group in groups.items():
        lines.append(f"{scenario:<14} {case:<26} {len(group):>4} {sum(len(r['false_alarms']) for r in group):>12} "
                     f"{max(r['final_error_m'] for r in group):>13.4f}")
    return "\n".join(lines)


def format_swarm(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'scenario':<14} {'lie':<18} {'exit':>4} {'verdict':>11} {'detect s':>8} {'accused':>7} "
             f"{'events':>6} {'error before m':>14} {'error after m':>13} {'shift before m':>14} "
             f"{'shift after m':>13}"]
    for r in rows:
        verdict = "compromised" if r.get("compromised") else ("complete" if r.get("complete") else "incomplete")
        lines.append(f"{r['scenario']:<14} {r['lie']:<18} {r['exit_code']:>4} {verdict:>11} "
                     f"{_num(r.get('time_to_detect_s')):>8} {','.join(map(str, r.get('accused', []))) or '-':>7} "
                     f"{r.get('insider_events', 0):>6} {_num(r.get('honest_error_before_m'), '.3f'):>14} "
                     f"{_num(r.get('honest_max_error_m'), '.3f'):>13} "
                     f"{_num(r.get('honest_target_shift_before_m'), '.3f'):>14} "
                     f"{_num(r.get('honest_target_shift_m'), '.3f'):>13}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.insider", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the issue's sizes only, fewer fault cases, 1 seed")
    parser.add_argument("--no-swarm", action="store_true", help="skip the real swarm up runs")
    parser.add_argument("--swarm-only", action="store_true", help="only the real swarm up runs")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-insider"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"lies": [], "false_alarms": []}
    if not args.swarm_only:
        results["lies"] = lie_table(args.quick)
        print("Lies (reference closed loop, liar = follower 1 from t = 23 s, 12 s after):")
        print(format_lies(results["lies"]), flush=True)
        results["false_alarms"] = false_alarm_table(args.quick, (1,) if args.quick else (1, 2))
        print("\nFalse alarms (no liar; the resilience benchmark's faults, closed loop, 40 s):")
        print(format_false_alarms(results["false_alarms"]), flush=True)
    if not args.no_swarm:
        results["swarm"] = swarm_table(args.out)
        print("\nReal swarms (swarm up, realtime, MAVLink vehicles, secure; follower 1's own login from t = 23 s):")
        print(format_swarm(results["swarm"]), flush=True)
    (args.out / "insider.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    alarms = sum(len(r["false_alarms"]) for r in results["lies"] + results["false_alarms"])
    alarms += sum(1 for r in results.get("swarm", []) if r.get("accused") != [1])  # an honest node accused
    return 1 if alarms else 0


if __name__ == "__main__":
    sys.exit(main())
