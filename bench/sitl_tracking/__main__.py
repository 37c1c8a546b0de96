"""Fly real PX4 SIH and ArduCopter SITL and the matching simulated profile in the same run; print the figures.

    python -m bench.sitl_tracking [--cases px4x1 px4x5 apx1 apx3] [--px4-build DIR] [--ardupilot-build DIR]
        [--duration 40] [--from 20] [--starts 10] [--out runs/sitl] [--param px4:SIH_KDV=0 ...] [--no-baseline]

For each case (autopilot x followers, on its field template) it starts the real instances (``swarm sitl``),
runs ``swarm up TEMPLATE --vehicles external`` against them, stops them, then runs the same template on the
project's simulated vehicle with that autopilot's profile (``--vehicles sim --vehicle-profile P``, realtime), and
prints per follower: median and final formation error over t >= ``--from`` (from the log, and from the
autopilot's own LOCAL_POSITION_NED in the .tlog), lowest altitude below the take-off point and highest above the
leader's highest, time to lift-off, fallbacks by reason and the longest run of them after t = 10 s, mode
changes, command smoothness (RMS change per MPC period), and the real / simulated ratios. ``--starts N`` then
starts each autopilot N more times for short runs and counts the lift-offs that keep the issue's bounds (left
the ground, tilt <= 15 deg until 0.5 m up, no envelope breach, never 0.3 m below the take-off point); the starts
cycle through ``--rest-offsets`` (default 0, +1, -1 m): the resting estimator's altitude forced that far off
before the follower arms (``sim.sitl.rest_offset``).

The baseline (``px4x1``, unless ``--no-baseline``): PX4's own offboard position control is given follower 1's
whole reference on a fresh SIH instance (``bench.sitl_tracking.own_control``), and both flights are measured the
same way, on what PX4 reports and on SIH's ground truth (HIL_STATE_QUATERNION, watched on the ground-station link
during our follower's flight): what the autopilot itself achieves on that path, in the same run.

The builds: ``--px4-build`` / ``$PX4_SITL_BUILD`` and ``--ardupilot-build`` / ``$ARDUPILOT_SITL_BUILD``
(``deploy/field/README.md``); a case whose build is missing is skipped with the reason. Everything is written
under ``--out`` (one directory per run, and ``sitl_tracking.json`` with every figure).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.kinds import Autopilot, Mode
from agents.scenario import load_scenario, resolve_scenario
from bench.sitl_tracking import own_control
from bench.sitl_tracking.metrics import FollowerFigures, follower_figures
from sim.cli.process import t0_from_output
from sim.sitl.fleet import AUTOPILOTS, GCS_PORT, SitlError, SitlFleet, parse_params, resolve_build
from sim.sitl.rest_offset import offset_fleet_rest_altitude

SWARM = [sys.executable, "-m", "sim.cli"]
TILT_LIMIT_DEG = 15.0
BELOW_LIMIT_M = 0.3


@dataclass(frozen=True)
class Case:
    """One flight: an autopilot, how many followers, the field template they fly, the matching profile."""

    name: str
    autopilot: Autopilot
    count: int
    scenario: str
    profile: str
    start_timeout_s: float


CASES = {
    "px4x1": Case("px4x1", Autopilot.PX4, 1, "field_one", "px4", 60.0),
    "px4x5": Case("px4x5", Autopilot.PX4, 5, "field", "px4", 60.0),
    "apx1": Case("apx1", Autopilot.ARDUPILOT, 1, "field_ardupilot_one", "ardupilot", 120.0),
    "apx3": Case("apx3", Autopilot.ARDUPILOT, 3, "field_ardupilot", "ardupilot", 120.0),
}


def _swarm_up(scenario: str, out: Path, duration_s: float, extra: list[str]) -> tuple[int, str]:
    argv = [*SWARM, "up", scenario, "--out", str(out), "--duration", repr(duration_s), *extra]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=duration_s + 400.0, check=False)
    (out.parent / f"{out.name}.out").write_text(done.stdout + done.stderr)
    return done.returncode, done.stdout


def _breached(out: Path) -> frozenset[int]:
    found = set()
    for log in (out / "logs").glob("follower*.log"):
        if "left the safety envelope" in log.read_text(errors="replace"):
            found.add(int(log.stem.removeprefix("follower")))
    return frozenset(found)


def _figures(out: Path, scenario: str, stdout: str, from_s: float) -> list[FollowerFigures]:
    try:
        t0 = t0_from_output(stdout)
    except ValueError:
        t0 = None
    return follower_figures(out, load_scenario(resolve_scenario(scenario)), from_s=from_s, t0_unix=t0,
                            breached=_breached(out))


def fly_real(case: Case, build: Path | None, params: list[tuple[str, float]], out: Path, duration_s: float,
             from_s: float, rest_offset_m: float = 0.0, *, truth: bool = False) -> list[FollowerFigures]:
    """One real flight of ``case`` (the instances are stopped whatever happens), each vehicle's resting altitude
    forced ``rest_offset_m`` off first; build None: only the figures of the flight already in ``out``
    (``--report``). ``truth`` (one PX4 SIH vehicle): its ground-station link is watched for SIH's truth too."""
    truth_file = out / "truth.npz"
    if build is not None:
        samples, stop = own_control.Samples(), threading.Event()
        with SitlFleet(AUTOPILOTS[case.autopilot], build, case.count, params=params) as fleet:
            offset_fleet_rest_altitude(fleet, rest_offset_m)
            watcher = threading.Thread(target=own_control.watch, args=(f"udpin:0.0.0.0:{GCS_PORT}", stop, samples),
                                       daemon=True)
            if truth:
                watcher.start()
            try:
                code, stdout = _swarm_up(case.scenario, out, duration_s,
                                         ["--vehicles", "external", "--start-timeout", repr(case.start_timeout_s)])
            finally:
                stop.set()
                if truth:
                    watcher.join(5.0)
        if code not in (0, 2):
            raise RuntimeError(f"swarm up exited {code}: see {out}.out")
        if truth and samples.estimate:
            samples.save(truth_file, t0_from_output(stdout))
    figures = _figures(out, case.scenario, (out.parent / f"{out.name}.out").read_text(), from_s)
    if truth and truth_file.exists() and len(figures) == 1:
        seen = own_control.own_control_figures(load_scenario(resolve_scenario(case.scenario)), figures[0].agent,
                                               np.load(truth_file), from_s)
        figures[0].median_error_truth_m = seen.median_error_truth_m
        figures[0].median_error_reported_m = seen.median_error_estimate_m
    return figures


def fly_baseline(case: Case, build: Path, params: list[tuple[str, float]], out: Path, duration_s: float,
                 from_s: float) -> own_control.OwnControlFigures:
    """PX4's own offboard position control on follower 1's reference of ``case``, on a fresh instance
    (``bench.sitl_tracking.own_control``)."""
    scenario = load_scenario(resolve_scenario(case.scenario))
    with SitlFleet(AUTOPILOTS[case.autopilot], build, 1, params=params) as fleet:
        return own_control.fly_own_control(f"udpin:0.0.0.0:{fleet.instances[0].api_port}", scenario,
                                           scenario.agents[0].id, duration_s, out, from_s=from_s)


def fly_simulated(case: Case, out: Path, duration_s: float, from_s: float, *,
                  fly: bool = True) -> list[FollowerFigures]:
    """The same template on the simulated vehicle with the autopilot's profile, realtime (``fly`` False: the
    figures of the run already in ``out``)."""
    if fly:
        code, _ = _swarm_up(case.scenario, out, duration_s,
                            ["--vehicles", "sim", "--vehicle-profile", case.profile, "--mode", Mode.REALTIME])
        if code not in (0, 2):
            raise RuntimeError(f"swarm up exited {code}: see {out}.out")
    return _figures(out, case.scenario, (out.parent / f"{out.name}.out").read_text(), from_s)


def _fmt(value: float | None, spec: str = ".3f") -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def _ratio(a: float | None, b: float | None) -> str:
    return "-" if a is None or b is None or b <= 0.0 else f"{a / b:.2f}"


def print_case(case: Case, real: list[FollowerFigures], sim: list[FollowerFigures]) -> None:
    """The per-follower table of one case."""
    print(f"\n{case.name}: {case.autopilot} x{case.count} on {case.scenario} (simulated profile {case.profile})")
    print("agent  median log  median ap  sim median  real/sim  final log  final ap  below  above  lift-off  "
          "tilt<0.5m  fb>10s  smooth u_F/roll (real, sim, ratio)  fallbacks  modes")
    by_id = {f.agent: f for f in sim}
    for f in real:
        s = by_id.get(f.agent)
        smooth = f"{f.smoothness['u_F_N']:.2f}N/{f.smoothness['roll_deg']:.2f}d"
        smooth_sim = "-" if s is None else f"{s.smoothness['u_F_N']:.2f}N/{s.smoothness['roll_deg']:.2f}d"
        ratio = "-" if s is None else (f"{_ratio(f.smoothness['u_F_N'], s.smoothness['u_F_N'])}/"
                                       f"{_ratio(f.smoothness['roll_deg'], s.smoothness['roll_deg'])}")
        print(f"{f.agent:5d}  {_fmt(f.median_error_log_m):>10}  {_fmt(f.median_error_autopilot_m):>9}  "
              f"{_fmt(None if s is None else s.median_error_log_m):>10}  "
              f"{_ratio(f.median_error_log_m, None if s is None else s.median_error_log_m):>8}  "
              f"{_fmt(f.final_error_log_m):>9}  {_fmt(f.final_error_autopilot_m):>8}  "
              f"{_fmt(f.lowest_below_take_off_m, '.2f'):>5}  {_fmt(f.highest_above_leader_m, '.1f'):>5}  "
              f"{_fmt(f.lift_off_s, '.1f'):>8}  {_fmt(f.max_tilt_until_lift_off_deg, '.1f'):>9}  "
              f"{f.longest_fallback_after_10_s:6.1f}  {smooth}, {smooth_sim}, {ratio}  "
              f"{f.fallbacks}  {' > '.join(m.split(' ', 1)[1] for m in f.mode_changes)}"
              f"{'  BREACH' if f.breach else ''}")


def print_baseline(ours: FollowerFigures, own: own_control.OwnControlFigures) -> None:
    """Our follower against PX4's own position control on the same reference and SIH (6-dim medians)."""
    print(f"  baseline, PX4's own offboard position control on follower {own.agent}'s reference: median "
          f"{own.median_error_estimate_m:.3f} m of its reported state (ours {_fmt(ours.median_error_reported_m)}: "
          f"{_ratio(ours.median_error_reported_m, own.median_error_estimate_m)}; the log's "
          f"{ours.median_error_log_m:.3f}), "
          f"{_fmt(own.median_error_truth_m)} m of SIH's truth (ours {_fmt(ours.median_error_truth_m)}: "
          f"{_ratio(ours.median_error_truth_m, own.median_error_truth_m)}); position alone "
          f"{own.median_position_error_estimate_m:.3f} / {_fmt(own.median_position_error_truth_m)} m")


def lift_off_ok(f: FollowerFigures) -> bool:
    """The issue's lift-off bounds: off the ground, tilt <= 15 deg until 0.5 m up, no breach, not 0.3 m below."""
    tilt_ok = f.max_tilt_until_lift_off_deg is not None and f.max_tilt_until_lift_off_deg <= TILT_LIMIT_DEG
    return f.lift_off_s is not None and tilt_ok and not f.breach and f.lowest_below_take_off_m <= BELOW_LIMIT_M


def main(argv: list[str] | None = None) -> int:
    """Fly the cases; print their tables and the lift-off counts; write sitl_tracking.json."""
    p = argparse.ArgumentParser(prog="python -m bench.sitl_tracking", description=__doc__.split("\n")[0])
    p.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    p.add_argument("--start-autopilots", nargs="*", choices=sorted(AUTOPILOTS),
                   help="the autopilots started --starts times (default: those of --cases)")
    p.add_argument("--px4-build")
    p.add_argument("--ardupilot-build")
    p.add_argument("--duration", type=float, default=40.0)
    p.add_argument("--from", dest="from_s", type=float, default=20.0)
    p.add_argument("--starts", type=int, default=10, help="repeated short starts per autopilot for lift-off")
    p.add_argument("--start-duration", type=float, default=8.0)
    p.add_argument("--rest-offsets", type=float, nargs="+", default=[0.0, 1.0, -1.0], metavar="M",
                   help="the starts' forced resting-altitude offsets, cycled (default 0 1 -1)")
    p.add_argument("--param", action="append", default=[], metavar="AUTOPILOT:NAME=VALUE",
                   help="a parameter for that autopilot's instances (repeatable), e.g. px4:SIH_KDV=0")
    p.add_argument("--no-sim", action="store_true", help="real SITL only")
    p.add_argument("--no-baseline", action="store_true",
                   help="do not fly PX4's own offboard position control on px4x1's reference")
    p.add_argument("--report", action="store_true", help="fly nothing: the figures of the runs already in --out")
    p.add_argument("--out", type=Path, default=Path("runs/sitl"))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    builds: dict[str, Path | str] = {}
    for name, given in ((Autopilot.PX4, args.px4_build), (Autopilot.ARDUPILOT, args.ardupilot_build)):
        try:
            builds[name] = resolve_build(AUTOPILOTS[name], given)
        except SitlError as exc:
            builds[name] = str(exc)
    params = {name: parse_params([item.split(":", 1)[1] for item in args.param if item.startswith(f"{name}:")])
              for name in AUTOPILOTS}
    results: dict[str, object] = {"started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                  "duration_s": args.duration, "from_s": args.from_s, "cases": {}, "starts": {}}
    for name in args.cases:
        case = CASES[name]
        build = None if args.report else builds[case.autopilot]
        if isinstance(build, str) or (args.report and not (args.out / f"{name}-real").is_dir()):
            print(f"\n{name}: skipped: {build or 'no run in --out'}")
            continue
        with_truth = case.autopilot == Autopilot.PX4 and case.count == 1  # SIH's truth; one vehicle on the GCS port
        real = fly_real(case, build, params[case.autopilot], args.out / f"{name}-real", args.duration, args.from_s,
                        truth=with_truth)
        sim_dir = args.out / f"{name}-sim"
        sim = [] if args.no_sim or (args.report and not sim_dir.is_dir()) else \
            fly_simulated(case, sim_dir, args.duration, args.from_s, fly=not args.report)
        print_case(case, real, sim)
        results["cases"][name] = {"real": [f.as_dict() for f in real], "sim": [f.as_dict() for f in sim]}  # type: ignore[index]
        baseline = args.out / f"{name}-px4-own.npz"
        if with_truth and not args.no_baseline and (baseline.exists() or not args.report):
            if args.report:  # a run directory from before the baseline has none: reported without it
                scenario = load_scenario(resolve_scenario(case.scenario))
                own = own_control.own_control_figures(scenario, real[0].agent, np.load(baseline), args.from_s)
            else:
                own = fly_baseline(case, build, params[case.autopilot], baseline,  # type: ignore[arg-type]
                                   args.duration, args.from_s)
            print_baseline(real[0], own)
            results["cases"][name]["px4_own_control"] = own.as_dict()  # type: ignore[index]
    start_autopilots = args.start_autopilots if args.start_autopilots is not None else \
        sorted({CASES[n].autopilot for n in args.cases})
    for autopilot in start_autopilots:
        build = None if args.report else builds[autopilot]
        if args.starts <= 0 or isinstance(build, str):
            continue
        case = next(c for c in CASES.values() if c.autopilot == autopilot and c.count == 1)
        outcomes = []
        for k in range(args.starts):
            run = args.out / f"{autopilot}-start{k + 1}"
            if args.report and not run.is_dir():
                break
            offset = args.rest_offsets[k % len(args.rest_offsets)]
            outcomes.extend(fly_real(case, build, params[autopilot], run, args.start_duration, 0.0, offset))
        if not outcomes:
            continue
        good = sum(lift_off_ok(f) for f in outcomes)
        tilts = [f.max_tilt_until_lift_off_deg for f in outcomes if f.max_tilt_until_lift_off_deg is not None]
        take_offs = [f.take_off_altitude_m for f in outcomes]
        print(f"\n{autopilot} lift-off: {good} of {len(outcomes)} starts within the bounds; take-off altitude "
              f"{min(take_offs):+.2f} to {max(take_offs):+.2f} m; max tilt until 0.5 m up "
              f"{max(tilts) if tilts else float('nan'):.1f} deg; lift-off after "
              f"{_fmt(min((f.lift_off_s for f in outcomes if f.lift_off_s is not None), default=None), '.1f')}-"
              f"{_fmt(max((f.lift_off_s for f in outcomes if f.lift_off_s is not None), default=None), '.1f')} s")
        results["starts"][autopilot] = [f.as_dict() for f in outcomes]  # type: ignore[index]
    (args.out / "sitl_tracking.json").write_text(json.dumps(results, indent=1))
    print(f"\nfigures: {args.out / 'sitl_tracking.json'}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MAVLINK20", "1")
    sys.exit(main())
