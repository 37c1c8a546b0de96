"""Logged against true formation error of a realtime run through MAVLink, from the followers' .tlog files.

In realtime the log records the state each follower's MPC used. This script rebuilds the vehicle's state at each
MPC instant from the telemetry itself (``bridge.tlog.read_follower_states`` and ``states_at``: the .tlog's
samples interpolated at t0 + t_k, t0 the wall-clock time of t = 0 that ``swarm up`` prints,
``sim.cli.process.t0_from_output``).

Prints, per follower, the medians over t >= ``--from`` of the logged error, the true error, and the distance
between the position the MPC used and the true one (which shows a measurement taken at the wrong time).

Usage:
    swarm up ex2 --mode realtime --duration 22 --out RUN | tee RUN.out
    python -m bench.realtime_truth RUN deploy/scenarios/ex2.toml --launcher-output RUN.out
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from agents.scenario import load_scenario
from bridge.tlog import read_follower_states, states_at
from sim.cli.process import t0_from_output


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.realtime_truth", description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="the run's --out directory (log.csv, follower<i>.tlog)")
    parser.add_argument("scenario", type=Path)
    parser.add_argument("--launcher-output", type=Path, required=True, help="what `swarm up` printed")
    parser.add_argument("--from", dest="from_s", type=float, default=12.0, help="first t_k counted (s)")
    args = parser.parse_args(argv)
    t0 = t0_from_output(args.launcher_output.read_text())
    scenario = load_scenario(args.scenario)
    rows = list(csv.DictReader((args.run / "log.csv").open()))
    rn = scenario.leader_initial_state.shape[0]
    for agent in scenario.agents:
        mine = [r for r in rows if int(r["agent"]) == agent.id and r["source"] and float(r["t_s"]) >= args.from_s]
        if not mine:
            print(f"follower {agent.id}: no rows after t = {args.from_s} s")
            continue
        t = np.array([float(r["t_s"]) for r in mine])
        used = np.array([[float(r[f"x_{j}"]) for j in range(rn)] for r in mine])
        leader = np.array([[float(r[f"xi0_{j}"]) for j in range(rn)] for r in mine])
        logged = np.array([float(r["formation_error"]) for r in mine])
        sample_times, states = read_follower_states(args.run / f"follower{agent.id}.tlog")
        truth = states_at(t0 + t, sample_times, states)
        true_error = np.linalg.norm(truth - leader - agent.displacement, axis=1)
        n = rn // 2
        offset = np.linalg.norm(used[:, :n] - truth[:, :n], axis=1)
        velocity_offset = np.linalg.norm(used[:, n:] - truth[:, n:], axis=1)
        print(f"follower {agent.id}: formation error logged {np.median(logged):.2e}, true {np.median(true_error):.2e} "
              f"(max {true_error.max():.2e}); the MPC's state against the true one: position "
              f"{np.median(offset) * 1e3:.2f} mm, velocity {np.median(velocity_offset) * 1e3:.2f} mm/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
