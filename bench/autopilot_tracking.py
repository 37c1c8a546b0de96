"""How well the agents track autopilot-like vehicles: realtime `swarm up` runs on the vehicle's response profiles.

For every scenario and profile (``sim.vehicle --profile ideal|px4|ardupilot``: the delays, lags and hover-thrust
errors identified from real PX4 SIH and ArduCopter SITL flights) it runs

    swarm up SCENARIO --mode realtime --duration D --vehicle-profile PROFILE --out OUT/SCENARIO-PROFILE

one swarm at a time, and prints the median formation error over t >= ``--from`` (20 s) per follower and
profile as a table; ``OUT/tracking.json`` keeps every figure. The formation error is the recorder's (the state
each follower measured at its MPC instants, against the leader's true state and the follower's displacement).

``--mpc KEY=VALUE`` (repeatable) flies a copy of each scenario with those keys set in its ``[mpc]`` table
(e.g. ``--mpc bias_estimation=true --mpc attitude_delay_s=0.16``), written to OUT/SCENARIO.toml: the shipped
scenario files stay as they are.

Usage:
    python -m bench.autopilot_tracking [--scenarios ex2_one ex2] [--profiles ideal px4 ardupilot]
        [--duration 40] [--from 20] [--out runs/tracking] [--mpc KEY=VALUE ...] [--repeat N]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from agents.kinds import Mode
from sim.cli.process import free_port

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "deploy" / "scenarios"
SWARM = [sys.executable, "-m", "sim.cli"]


def scenario_with_mpc(source: Path, settings: list[str], out: Path) -> Path:
    """A copy of ``source`` with ``settings`` (TOML ``key = value`` lines) in its ``[mpc]`` table."""
    if not settings:
        return source
    lines = source.read_text().splitlines()
    extra = [f"{key.strip()} = {value.strip()}" for key, value in (s.split("=", 1) for s in settings)]
    if "[mpc]" in (line.strip() for line in lines):
        at = [line.strip() for line in lines].index("[mpc]") + 1
        lines[at:at] = extra
    else:
        lines += ["", "[mpc]", *extra]
    out.mkdir(parents=True, exist_ok=True)
    path = out / source.name
    path.write_text("\n".join(lines) + "\n")
    return path


def medians(log_csv: Path, from_s: float) -> dict[int, float]:
    """Median formation error over t >= ``from_s`` per follower, from a run's log.csv."""
    errors: dict[int, list[float]] = {}
    with log_csv.open() as handle:
        for row in csv.DictReader(handle):
            if float(row["t_s"]) >= from_s and row["formation_error"] not in ("", "nan"):
                errors.setdefault(int(row["agent"]), []).append(float(row["formation_error"]))
    return {agent: statistics.median(values) for agent, values in sorted(errors.items())}


def stalls(out: Path) -> dict[int, int]:
    """MPC instants per follower without a fresh vehicle state (a starved vehicle or link: CPU load shows here)."""
    counts = {}
    for log in sorted((out / "logs").glob("follower*.log")):
        counts[int(log.stem.removeprefix("follower"))] = log.read_text(errors="replace").count("no fresh vehicle state")
    return counts


def fly(scenario: Path, profile: str, duration_s: float, from_s: float, out: Path) -> dict[str, object]:
    """One realtime swarm; returns its per-follower medians, fallbacks and wall time."""
    command = [*SWARM, "up", str(scenario), "--mode", Mode.REALTIME, "--duration", str(duration_s),
               "--vehicle-profile", profile, "--out", str(out), "--listen", f"tcp/127.0.0.1:{free_port()}",
               "--quiet", "--no-gcs"]
    started, load_before = time.monotonic(), os.getloadavg()[0]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, env={**os.environ}, check=False)
    (out / "launcher.out").parent.mkdir(parents=True, exist_ok=True)
    (out / "launcher.out").write_text(done.stdout + done.stderr)
    result: dict[str, object] = {"command": " ".join(command), "returncode": done.returncode,
                                 "wall_s": round(time.monotonic() - started, 1),
                                 "load_1min": [round(load_before, 1), round(os.getloadavg()[0], 1)],
                                 "stalls": stalls(out)}
    if (out / "log.csv").exists():
        result["median_formation_error_m"] = medians(out / "log.csv", from_s)
    if (out / "summary.json").exists():
        summary = json.loads((out / "summary.json").read_text())
        result["fallbacks"] = {a["id"]: a.get("mpc_fallbacks") for a in summary.get("agents", [])}
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.autopilot_tracking", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=["ex2_one", "ex2"])
    parser.add_argument("--profiles", nargs="+", default=["ideal", "px4", "ardupilot"])
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--from", dest="from_s", type=float, default=20.0, help="first t counted (s)")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "tracking")
    parser.add_argument("--mpc", action="append", default=[], metavar="KEY=VALUE",
                        help="set this [mpc] key in a copy of each scenario")
    parser.add_argument("--repeat", type=int, default=1, help="runs per scenario and profile")
    args = parser.parse_args(argv)
    results: dict[str, dict[str, list[dict[str, object]]]] = {}
    for name in args.scenarios:
        source = Path(name) if name.endswith(".toml") else SCENARIOS / f"{name}.toml"
        scenario = scenario_with_mpc(source, args.mpc, args.out / "scenarios")
        for profile in args.profiles:
            for k in range(args.repeat):
                out = args.out / f"{source.stem}-{profile}" / (f"run{k}" if args.repeat > 1 else "")
                result = fly(scenario, profile, args.duration, args.from_s, out)
                results.setdefault(source.stem, {}).setdefault(profile, []).append(result)
                print(f"{source.stem:8s} {profile:9s} {json.dumps(result.get('median_formation_error_m'))}"
                      f" rc={result['returncode']} {result['wall_s']} s, stalls {json.dumps(result['stalls'])},"
                      f" load {result['load_1min']}", flush=True)
    print(f"\nmedian formation error over t >= {args.from_s:g} s [m], per follower (runs separated by /)")
    print(f"| scenario | follower | {' | '.join(args.profiles)} |")
    print(f"| --- | --- | {' | '.join('---' for _ in args.profiles)} |")
    for name, by_profile in results.items():
        followers = sorted({int(f) for runs in by_profile.values() for r in runs
                            for f in (r.get("median_formation_error_m") or {})})
        for follower in followers:
            cells = []
            for profile in args.profiles:
                values = [(r.get("median_formation_error_m") or {}).get(follower) for r in by_profile.get(profile, [])]
                cells.append(" / ".join("-" if v is None else f"{v:.2e}" for v in values))
            print(f"| {name} | {follower} | {' | '.join(cells)} |")
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"duration_s": args.duration, "from_s": args.from_s, "mpc": args.mpc, "results": results}
    (args.out / "tracking.json").write_text(json.dumps(report, indent=1, default=str))
    print(f"\nwritten {args.out / 'tracking.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
