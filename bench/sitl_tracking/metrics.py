"""Per-follower figures of one finished run (its directory): what bench.sitl_tracking prints and compares.

From ``log.csv`` (the state each follower's MPC saw at its instants) and from each follower's ``.tlog`` (every
LOCAL_POSITION_NED the autopilot sent: its own estimate, before the bridge aligns or corrects anything), against
the leader's true trajectory (eq. 2: xi_0(t) = exp(S_0 t) xi_0(0), the scenario's) plus the follower's slot.
"""

from __future__ import annotations

import csv
import math
import os
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.leader_core import LeaderTrajectory
from agents.scenario import Scenario
from bridge.tlog import read_follower_states

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported (bridge does it too)

LIFT_OFF_HEIGHT_M = 0.5
"""Above the take-off point by this much the vehicle has lifted off (the issue's tilt bound holds until then)."""


@dataclass
class FollowerFigures:
    """What one follower did in one run."""

    agent: int
    median_error_log_m: float
    final_error_log_m: float
    median_error_autopilot_m: float | None
    """From the autopilot's own LOCAL_POSITION_NED (the .tlog), t >= from_s; None without a .tlog."""
    final_error_autopilot_m: float | None
    take_off_altitude_m: float
    lowest_below_take_off_m: float
    """How far below the take-off point it went (positive: below)."""
    highest_above_leader_m: float
    """Its highest altitude minus the leader's highest (positive: above)."""
    lift_off_s: float | None
    """When it was LIFT_OFF_HEIGHT_M above the take-off point; None if never."""
    max_tilt_until_lift_off_deg: float | None
    """The largest tilt the autopilot reported (ATTITUDE) from arming until LIFT_OFF_HEIGHT_M up."""
    fallbacks: dict[str, int] = field(default_factory=dict)
    longest_fallback_after_10_s: float = 0.0
    mode_changes: list[str] = field(default_factory=list)
    smoothness: dict[str, float] = field(default_factory=dict)
    """RMS change of each input per MPC period over t >= from_s: u_F [N], roll, pitch [deg]."""
    breach: bool = False
    median_error_truth_m: float | None = None
    """The 6-dim median of the simulator's true state (PX4 SIH's HIL_STATE_QUATERNION), where watched."""
    median_error_reported_m: float | None = None
    """The 6-dim median of the state as the autopilot reported it (LOCAL_POSITION_NED, before the bridge's
    velocity consistency), where watched: the measure of the own-control baseline."""

    def as_dict(self) -> dict[str, Any]:
        """For JSON."""
        return asdict(self)


def leader_positions(scenario: Scenario, times_s: np.ndarray) -> np.ndarray:
    """The leader's true position at each time (eq. 2: ``agents.leader_core.LeaderTrajectory``)."""
    leader = LeaderTrajectory.of(scenario)
    n = scenario.leader_initial_state.shape[0] // 2
    return np.array([leader.at(float(t))[:n] for t in times_s])


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "log.csv").open() as handle:
        return list(csv.DictReader(handle))


def _vector(row: dict[str, str], prefix: str, count: int) -> np.ndarray:
    return np.array([float(row[f"{prefix}_{k}"]) for k in range(count)])


def _longest_run(times: np.ndarray, flags: np.ndarray, period_s: float) -> float:
    longest, start = 0.0, None
    for t, flag in zip(times, flags, strict=True):
        if flag and start is None:
            start = t
        if not flag and start is not None:
            longest, start = max(longest, t - start), None
    if start is not None:
        longest = max(longest, times[-1] - start + period_s)
    return float(longest)


def _tlog_modes_and_tilts(tlog: Path, t0_unix: float | None) -> tuple[list[str], list[tuple[float, float]]]:
    """Mode changes (in order, with the run's time) and (run time, tilt deg) of every attitude message (a breach
    of the envelope shows in the follower's log, not the tlog: ``follower_figures(breached=...)``)."""
    from pymavlink import mavutil

    reader = mavutil.mavlink_connection(str(tlog))
    modes: list[str] = []
    tilts: list[tuple[float, float]] = []
    last = None
    while (msg := reader.recv_match(type=["HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION"])) is not None:
        t = msg._timestamp - t0_unix if t0_unix is not None else msg._timestamp
        if msg.get_type() == "ATTITUDE":  # PX4 streams it; ArduPilot sends the quaternion the bridge asks for
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(msg.roll) * math.cos(msg.pitch)))))
            tilts.append((t, tilt))
        elif msg.get_type() == "ATTITUDE_QUATERNION":  # the body z axis' angle from the vertical
            cos_tilt = 1.0 - 2.0 * (msg.q2 * msg.q2 + msg.q3 * msg.q3)
            tilts.append((t, math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))))
        elif msg.get_srcComponent() == 1 and msg.autopilot != 8:  # the autopilot, not a GCS (MAV_AUTOPILOT_INVALID)
            name = mavutil.mode_string_v10(msg) + ("/armed" if msg.base_mode & 128 else "")
            if name != last:
                modes.append(f"{t:.1f}s {name}")
                last = name
    return modes, tilts


def follower_figures(run: Path, scenario: Scenario, *, from_s: float = 20.0, t0_unix: float | None = None,
                     breached: frozenset[int] = frozenset()) -> list[FollowerFigures]:
    """Every follower's figures of the run in ``run`` (``t0_unix``: the run's t = 0 on the wall clock, to put
    the .tlog on the run's time; without it the .tlog figures are left out)."""
    rows = _rows(run)
    period = scenario.timing.mpc_period_s
    leader_rows = {round(float(r["t_s"]), 6): _vector(r, "xi0", 6) for r in rows}
    leader_top = max(float(v[2]) for v in leader_rows.values()) if leader_rows else 0.0
    out = []
    for spec in scenario.agents:
        mine = [r for r in rows if int(r["agent"]) == spec.id]
        if not mine:
            continue
        t = np.array([float(r["t_s"]) for r in mine])
        x = np.array([_vector(r, "x", 6) for r in mine])
        u = np.array([_vector(r, "u", 4) for r in mine])
        error = np.array([float(r["formation_error"]) for r in mine])
        late = t >= from_s
        take_off = float(x[0, 2])
        lifted = np.nonzero(x[:, 2] >= take_off + LIFT_OFF_HEIGHT_M)[0]
        lift_off_s = float(t[lifted[0]]) if lifted.size else None
        source = [r["source"] for r in mine]
        fallback = np.array([s != "mpc" for s in source])
        after_10 = t >= 10.0
        steps = np.diff(u[late], axis=0) if late.sum() > 1 else np.zeros((1, 4))
        figures = FollowerFigures(
            agent=spec.id,
            median_error_log_m=float(np.median(error[late])) if late.any() else math.nan,
            final_error_log_m=float(error[-1]),
            median_error_autopilot_m=None, final_error_autopilot_m=None,
            take_off_altitude_m=take_off,
            lowest_below_take_off_m=float(take_off - x[:, 2].min()),
            highest_above_leader_m=float(x[:, 2].max() - leader_top),
            lift_off_s=lift_off_s, max_tilt_until_lift_off_deg=None,
            fallbacks=dict(Counter(s for s in source if s != "mpc")),
            longest_fallback_after_10_s=_longest_run(t[after_10], fallback[after_10], period) if after_10.any()
            else 0.0,
            smoothness={"u_F_N": float(np.sqrt(np.mean(steps[:, 0] ** 2))),
                        "roll_deg": float(np.degrees(np.sqrt(np.mean(steps[:, 1] ** 2)))),
                        "pitch_deg": float(np.degrees(np.sqrt(np.mean(steps[:, 2] ** 2))))},
            breach=spec.id in breached,
        )
        tlog = run / f"follower{spec.id}.tlog"
        if t0_unix is not None and tlog.exists():
            placed = scenario.vehicles.local_origin_nwu_m(spec.initial_state)
            _autopilot_errors(figures, tlog, scenario, spec.displacement[:3],
                              np.zeros(3) if placed is None else placed, t0_unix, from_s, t[-1])
            modes, tilts = _tlog_modes_and_tilts(tlog, t0_unix)
            figures.mode_changes = modes
            until = lift_off_s if lift_off_s is not None else t[-1]
            during = [tilt for when, tilt in tilts if -3.0 <= when <= until]
            figures.max_tilt_until_lift_off_deg = max(during) if during else None
        out.append(figures)
    return out


def _autopilot_errors(figures: FollowerFigures, tlog: Path, scenario: Scenario, displacement: np.ndarray,
                      local_origin_nwu: np.ndarray, t0_unix: float, from_s: float, end_s: float) -> None:
    # The tlog has the vehicle's own frame; ``local_origin_nwu`` is where [vehicles] placement puts its origin.
    sample_times, states = read_follower_states(tlog)
    run_times = sample_times - t0_unix
    keep = (run_times >= from_s) & (run_times <= end_s)
    if not keep.any():
        return
    times = run_times[keep][:: max(1, int(keep.sum() // 400))]  # ~400 samples: the leader's exp is per sample
    positions = states[keep][:: max(1, int(keep.sum() // 400))][:, :3] + local_origin_nwu
    wanted = leader_positions(scenario, times) + displacement
    errors = np.linalg.norm(positions - wanted, axis=1)
    figures.median_error_autopilot_m = float(np.median(errors))
    figures.final_error_autopilot_m = float(errors[-1])


__all__ = ["LIFT_OFF_HEIGHT_M", "FollowerFigures", "follower_figures", "leader_positions"]
