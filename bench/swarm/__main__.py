"""`python -m bench.swarm`: runs the measurements asked for and writes swarm.json."""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import bench.swarm
from bench.swarm.lockstep import bench_lockstep
from bench.swarm.machine import PROCS, PYTHON, ROOT, machine
from bench.swarm.proxy import bench_proxy
from bench.swarm.report import Report, commands_of, target_rows
from bench.swarm.scale import bench_scale
from sim.results.json_values import json_safe

DEFAULT_OUT = ROOT / "bench" / "results"


def build_parser() -> argparse.ArgumentParser:
    """The command line (the package docstring says what each measurement is)."""
    p = argparse.ArgumentParser(prog="python -m bench.swarm", description=(bench.swarm.__doc__ or "").split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a small slice for a smoke run (< 2 min)")
    p.add_argument("--only", choices=("lockstep", "scale", "proxy"), help="run one measurement only")
    p.add_argument("--max-followers", type=int, default=150, help="largest N the scale ladder tries (default 150)")
    p.add_argument("--repeats", type=int, default=3, help="repeats of the lockstep and proxy figures (median)")
    p.add_argument("--topology", choices=("tree", "ring"), default="tree", help="generated scenario's graph")
    p.add_argument("--model", choices=("uav", "ex1"), default="uav",
                   help="followers of the generated scenarios (see generate_scenario)")
    p.add_argument("--observer-step", type=float, default=0.05, help="h of the generated scenario (s)")
    p.add_argument("--mpc-period", type=float, default=0.2, help="delta of the generated scenario (s)")
    p.add_argument("--scale-duration", type=float, default=15.0, help="steady window of each scale run (s)")
    p.add_argument("--startup-per-follower", type=float, default=0.0,
                   help="run lengthened by this per follower (s); 0: the launcher's epoch excludes the start-up")
    p.add_argument("--no-profile", dest="profile", action="store_false", help="skip the py-spy profile of the proxy")
    p.add_argument("--gcs", action="store_true", help="simulated vehicles open their GCS link (default --no-gcs)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where swarm.json goes (default bench/results)")
    p.add_argument("--keep-runs", action="store_true", help="keep every run's directory (under OUT/runs)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the measurements asked for, print the table of figures and write swarm.json; 1 if one failed."""
    cfg = build_parser().parse_args(argv)
    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.out == DEFAULT_OUT and not (cfg.out / ".gitignore").exists():
        (cfg.out / ".gitignore").write_text("*\n")  # results are machine-specific: never committed by accident
    work = cfg.out / "runs" if cfg.keep_runs else Path(tempfile.mkdtemp(prefix="bench-swarm-"))
    work.mkdir(parents=True, exist_ok=True)
    report = Report()

    def on_signal(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)  # unwinds into the finally that stops every process

    signal.signal(signal.SIGTERM, on_signal)
    results: dict[str, Any] = {"started": dt.datetime.now().isoformat(timespec="seconds"), "machine": machine(),
                               "argv": [PYTHON, "-m", "bench.swarm", *sys.argv[1:]], "quick": cfg.quick}
    report.line(f"python -m bench.swarm{' --quick' if cfg.quick else ''}: {results['machine']['cpus']} CPUs, load "
                f"{', '.join(f'{v:.2f}' for v in results['machine']['loadavg'])}; {results['machine']['cpu_pressure']}")
    started = time.monotonic()
    plan: list[tuple[str, Callable[[argparse.Namespace, Path, Report], dict[str, Any]]]] = [
        ("lockstep", bench_lockstep), ("proxy", bench_proxy), ("scale", bench_scale)]
    try:
        for name, measure in plan:
            if cfg.only and cfg.only != name:
                continue
            report.line(f"[{name}]")
            try:
                results[name] = measure(cfg, work, report)
            except Exception as exc:
                report.failure(name, exc)
    except KeyboardInterrupt:
        results["interrupted"] = True
        report.line("interrupted: stopping every process started (the figures below are partial)")
    finally:
        PROCS.stop_all()
        if not cfg.keep_runs:
            shutil.rmtree(work, ignore_errors=True)
    results["wall_s"] = time.monotonic() - started
    results["machine_end"] = machine()
    results["failures"] = report.failures
    commands = commands_of(results)
    results["commands"] = commands
    rows = target_rows(results)
    results["targets"] = [dict(zip(("figure", "measured", "target", "met"), r, strict=True)) for r in rows]
    path = cfg.out / "swarm.json"
    path.write_text(json.dumps(json_safe(results), indent=2) + "\n")
    width = max((len(r[0]) for r in rows), default=10)
    report.line("")
    report.line(f"{'figure':<{width}}  {'measured':<32} {'target':<14} met")
    for figure, measured, target, met in rows:
        report.line(f"{figure:<{width}}  {measured:<32} {target:<14} {met}")
    report.line("commands (one of each kind; ports, run ids and output directories differ per run):")
    for name, argv in commands.items():
        report.line(f"  {name}: {' '.join(str(a) for a in argv)}")
    report.line(f"{len(report.failures)} measurement(s) failed; figures in {path}; {results['wall_s']:.0f} s")
    return 1 if report.failures else 0


if __name__ == "__main__":
    sys.exit(main())
