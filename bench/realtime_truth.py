"""Logged against true formation error of a realtime run through MAVLink, from the followers' .tlog files.

In realtime the log records the state each follower's MPC used. This script rebuilds the vehicle's state at each
MPC instant from the telemetry itself: every LOCAL_POSITION_NED of the follower's .tlog (what the bridge
received), its ``time_boot_ms`` mapped to the .tlog's wall clock (offset = the minimum of arrival - stamp, the
least delayed sample), interpolated between the samples on both sides of the instant ``t0 + t_k``, where t0 is
the wall-clock time of t = 0 that ``swarm up`` prints. With the project's simulated vehicles the telemetry is
the simulated state, so this is the truth up to float32 and the 30 Hz sampling; with a real vehicle it is the
autopilot's estimate.

Prints, per follower, the medians over t >= ``--from`` of the logged error, the true error, and the distance
between the position the MPC used and the true one (which shows a measurement taken at the wrong time).

Usage:
    swarm up ex2 --mode realtime --duration 22 --out RUN | tee RUN.out
    /work/venv/bin/python bench/realtime_truth.py RUN deploy/scenarios/ex2.toml --launcher-output RUN.out
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere: the project's packages come from this checkout

from agents.scenario import load_scenario  # noqa: E402
from bridge import frames  # noqa: E402
from bridge._mavlink import mavutil  # noqa: E402


def t0_from_launcher_output(text: str) -> float:
    """The Unix time of t = 0 from ``swarm up``'s ``t = 0 at 2026-12-13T22:08:59.359Z`` line."""
    found = re.search(r"t = 0 at (\S+)Z", text)
    if not found:
        raise ValueError("no 't = 0 at ...Z' line: a realtime `swarm up` prints one once every process is ready")
    return dt.datetime.fromisoformat(found.group(1)).replace(tzinfo=dt.UTC).timestamp()


def telemetry(tlog: Path) -> tuple[np.ndarray, np.ndarray]:
    """(wall-clock sample times, states in the paper's NWU frame) of every LOCAL_POSITION_NED in a .tlog."""
    reader = mavutil.mavlink_connection(str(tlog))
    arrivals, stamps, states = [], [], []
    while (msg := reader.recv_match(type="LOCAL_POSITION_NED")) is not None:
        arrivals.append(msg._timestamp)
        stamps.append(msg.time_boot_ms / 1000.0)
        states.append(frames.follower_state_nwu_from_local_position_ned(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
    if not states:
        raise ValueError(f"{tlog}: no LOCAL_POSITION_NED")
    arrival, stamp = np.asarray(arrivals), np.asarray(stamps)
    return stamp + np.min(arrival - stamp), np.asarray(states)


def true_states(times: np.ndarray, sample_times: np.ndarray, states: np.ndarray) -> np.ndarray:
    """The state at each of ``times`` from the samples on both sides of it (the run is over: both are known).

    Position by cubic Hermite interpolation with the sampled velocities, velocity linearly: exact for constant
    acceleration. (Moving only the earlier sample along its velocity would hold the velocity, off by a x dt.)
    """
    after = np.clip(np.searchsorted(sample_times, times), 1, len(states) - 1)
    before = after - 1
    n = states.shape[1] // 2
    span = (sample_times[after] - sample_times[before])[:, None]
    s = (times[:, None] - sample_times[before][:, None]) / span
    p0, p1 = states[before][:, :n], states[after][:, :n]
    v0, v1 = states[before][:, n:], states[after][:, n:]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    position = h00 * p0 + h10 * span * v0 + h01 * p1 + h11 * span * v1
    return np.hstack([position, (1 - s) * v0 + s * v1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="the run's --out directory (log.csv, follower<i>.tlog)")
    parser.add_argument("scenario", type=Path)
    parser.add_argument("--launcher-output", type=Path, required=True, help="what `swarm up` printed")
    parser.add_argument("--from", dest="from_s", type=float, default=12.0, help="first t_k counted (s)")
    args = parser.parse_args(argv)
    t0 = t0_from_launcher_output(args.launcher_output.read_text())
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
        sample_times, states = telemetry(args.run / f"follower{agent.id}.tlog")
        truth = true_states(t0 + t, sample_times, states)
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
