"""`swarm export mcap RUN_DIR [--out FILE] [--scenario S]`: a finished run as an MCAP file (sim/export/mcap.py)
that Foxglove and PlotJuggler open; log.csv and the tlogs stay as they are."""

from __future__ import annotations

import argparse
from pathlib import Path

from sim.export.mcap import export_run
from sim.export.rundir import RunDirError


def main(argv: list[str] | None = None) -> int:
    """`swarm export mcap`: 0 once written, 2 for a directory that is no run."""
    p = argparse.ArgumentParser(prog="swarm export", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="format", required=True)
    m = sub.add_parser("mcap", help="write RUN_DIR/run.mcap (foxglove.SceneUpdate, plots, foxglove.Log)")
    m.add_argument("run_dir", type=Path, help="a run's output directory (with log.csv)")
    m.add_argument("--out", type=Path, help="the MCAP file (default RUN_DIR/run.mcap)")
    m.add_argument("--scenario", help="the run's scenario, a built-in name or .toml (default: summary.json's)")
    args = p.parse_args(argv)
    try:
        path, counts = export_run(args.run_dir, args.out, args.scenario)
    except RunDirError as exc:
        print(f"swarm export: {exc}")
        return 2
    print(f"swarm export: {path}: {sum(counts.values())} messages on {len(counts)} topics "
          f"(open it in Foxglove or PlotJuggler)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
