"""The vehicle's state at given instants, rebuilt from the telemetry a follower's bridge logged (.tlog).

Every LOCAL_POSITION_NED of the .tlog (what the bridge received), its ``time_boot_ms`` mapped to the .tlog's wall
clock (offset = the minimum of arrival - stamp: the least delayed sample), interpolated between the samples on
both sides of each instant. The instants come from a run's log (t_k) and the wall-clock time of its t = 0, which
``swarm up`` prints. With the project's simulated vehicles the telemetry is the simulated state, so this is the
truth up to float32 and 30 Hz sampling; with a real vehicle it is the autopilot's estimate. Used by
``bench/realtime_truth.py`` and the realtime MAVLink test: after the run, not by anything that flies.
"""

from __future__ import annotations

import datetime as dt
import re
from pathlib import Path

import numpy as np

from bridge import frames
from bridge._mavlink import mavutil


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


__all__ = ["t0_from_launcher_output", "telemetry", "true_states"]
