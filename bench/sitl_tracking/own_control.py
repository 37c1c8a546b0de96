"""The baseline: the autopilot's own offboard position control flown on the same reference, same SITL, same run.

Our follower's figure says how well it tracks; against what? Here PX4 itself is given the follower's whole
reference, xi_0(t) + Delta_i (eq. 2 and the slot, exactly, no observer in between), as position, velocity and
acceleration setpoints (SET_POSITION_TARGET_LOCAL_NED at 50 Hz in OFFBOARD), and its own cascaded position /
velocity controller flies it. The figure is the same as the log's: the 6-dim |x - xi_0 - Delta_i| over t >=
``from_s``, of the state the autopilot reports (LOCAL_POSITION_NED), and, on PX4 SIH, also of the simulator's
ground truth (HIL_STATE_QUATERNION: its true position and velocity, which no estimate on the vehicle sees).

The truth's position is taken relative to the true position at rest before arming, the vehicle's local origin,
so a resting estimate that is off (SIH's EKF reads -0.7 to +0.5 m at rest) counts as error, as it should.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.leader_core import LeaderTrajectory
from agents.scenario import Scenario
from bridge import frames

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported
from pymavlink import mavutil

SETPOINT_PERIOD_S = 0.02
"""50 Hz: well above PX4's 2 Hz offboard timeout, at the rate of its estimate."""
PRE_STREAM_S = 2.0
"""PX4 accepts OFFBOARD only once setpoints are streaming (COM_OF_LOSS_T); this long before arming."""
USE_POSITION_VELOCITY_ACCELERATION = 0b0000_1000_0000_0000  # type_mask: ignore only the yaw rate
HIL_STATE_QUATERNION_ID = 115
LOCAL_POSITION_NED_ID = 32


@dataclass
class OwnControlFigures:
    """What the autopilot's own controller did on the follower's reference."""

    agent: int
    median_error_estimate_m: float
    """6-dim |x - xi_0 - Delta| of the reported state, t >= from_s (the log's figure, for our follower)."""
    median_position_error_estimate_m: float
    median_error_truth_m: float | None
    """The same of the simulator's truth (HIL_STATE_QUATERNION); None where the autopilot sends none."""
    median_position_error_truth_m: float | None
    samples: int

    def as_dict(self) -> dict[str, Any]:
        """For JSON."""
        return asdict(self)


class SlotReference:
    """Follower ``agent_id``'s slot in its vehicle's local frame (NED): xi_0(t) (eq. 2) plus Delta_i, with the
    acceleration S_0 xi_0(t) for the feed-forward; the vehicle's origin is where ``[vehicles] placement`` puts it."""

    def __init__(self, scenario: Scenario, agent_id: int) -> None:
        spec = scenario.agent(agent_id)
        self.leader = LeaderTrajectory.of(scenario)
        self.dynamics_matrix = scenario.leader_dynamics_matrix
        self.displacement = spec.displacement
        self.n = spec.displacement.shape[0] // 2
        placed = scenario.vehicles.local_origin_nwu_m(spec.initial_state)
        self.origin_nwu = np.zeros(self.n) if placed is None else placed

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration (NED) at ``t_s``."""
        leader = self.leader.at(t_s)
        slot, n = leader + self.displacement, self.n
        acceleration = (self.dynamics_matrix @ leader)[n:]
        return frames.nwu_to_ned(slot[:n] - self.origin_nwu), frames.nwu_to_ned(slot[n:]), \
            frames.nwu_to_ned(acceleration)


class Samples:
    """What one link received: LOCAL_POSITION_NED (arrival, stamp, x..vz) and HIL_STATE_QUATERNION (arrival,
    lat, lon, alt, vn, ve, vd)."""

    def __init__(self) -> None:
        self.estimate: list[tuple[float, ...]] = []
        self.truth: list[tuple[float, ...]] = []

    def take(self, link: Any, timeout_s: float) -> None:
        """One message from ``link`` if one comes within ``timeout_s``."""
        msg = link.recv_match(type=["LOCAL_POSITION_NED", "HIL_STATE_QUATERNION"], blocking=True, timeout=timeout_s)
        if msg is None:
            return
        arrival = time.time()
        if msg.get_type() == "LOCAL_POSITION_NED":
            self.estimate.append((arrival, msg.time_boot_ms / 1e3, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        else:
            self.truth.append((arrival, msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3,
                               msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0))

    def save(self, out: Path, t0: float) -> None:
        """To ``out`` (.npz), with the run's t = 0 on the wall clock."""
        np.savez(out, t0=np.array(t0), estimate=np.array(self.estimate).reshape(-1, 8),
                 truth=np.array(self.truth).reshape(-1, 7))


def _connect(url: str, source_system: int, timeout_s: float) -> Any:
    link = mavutil.mavlink_connection(url, source_system=source_system)
    if link.wait_heartbeat(timeout=timeout_s) is None:
        link.close()
        raise RuntimeError(f"no heartbeat on {url} within {timeout_s:.0f} s")
    for message_id in (HIL_STATE_QUATERNION_ID, LOCAL_POSITION_NED_ID):
        link.mav.command_long_send(link.target_system, link.target_component,
                                   mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, message_id,
                                   SETPOINT_PERIOD_S * 1e6, 0, 0, 0, 0, 0)
    return link


def watch(url: str, stop: threading.Event, samples: Samples, *, connect_timeout_s: float = 60.0) -> None:
    """Record what the autopilot at ``url`` (its ground-station link) sends until ``stop``, asking it for its
    truth too: our follower's flight, watched from the side (a thread's target)."""
    link = _connect(url, 246, connect_timeout_s)
    try:
        while not stop.is_set():
            samples.take(link, 0.05)
    finally:
        link.close()


def fly_own_control(url: str, scenario: Scenario, agent_id: int, duration_s: float, out: Path,
                    *, from_s: float = 20.0, connect_timeout_s: float = 60.0) -> OwnControlFigures:
    """Fly the autopilot at ``url`` (PX4, OFFBOARD) on follower ``agent_id``'s reference for ``duration_s``, land
    it, save the samples to ``out`` (.npz) and return the figures."""
    link = _connect(url, 245, connect_timeout_s)
    samples = Samples()
    try:
        t0 = _fly(link, scenario, agent_id, duration_s, samples)
        link.mav.command_long_send(link.target_system, link.target_component, mavutil.mavlink.MAV_CMD_NAV_LAND,
                                   0, 0, 0, 0, 0, 0, 0, 0)
    finally:
        link.close()
    samples.save(out, t0)
    return own_control_figures(scenario, agent_id, np.load(out), from_s)


def _fly(link: Any, scenario: Scenario, agent_id: int, duration_s: float, samples: Samples) -> float:
    reference = SlotReference(scenario, agent_id)
    t0: float | None = None
    armed = False
    next_setpoint = time.time()
    deadline = time.time() + duration_s + 60.0
    while time.time() < deadline:
        now = time.time()
        if t0 is None and len(samples.estimate) > 25 and len(samples.truth) > 25:
            t0 = now + PRE_STREAM_S
        if t0 is not None and now >= next_setpoint:
            next_setpoint = now + SETPOINT_PERIOD_S
            t = max(0.0, now - t0)
            if t >= duration_s:
                return t0
            position, velocity, acceleration = reference.at(t)
            link.mav.set_position_target_local_ned_send(
                0, link.target_system, link.target_component, mavutil.mavlink.MAV_FRAME_LOCAL_NED,
                USE_POSITION_VELOCITY_ACCELERATION, *position, *velocity, *acceleration, 0.0, 0.0)
            if not armed and now >= t0:
                px4_offboard = (mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)  # PX4 main mode 6
                link.mav.command_long_send(link.target_system, link.target_component,
                                           mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, *px4_offboard, 0, 0, 0, 0, 0)
                link.mav.command_long_send(link.target_system, link.target_component,
                                           mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
                armed = True
        samples.take(link, 0.005)
    raise RuntimeError("the autopilot sent no position and truth: not flown" if t0 is None else
                       f"not flown to the end within {duration_s + 60.0:.0f} s")


def own_control_figures(scenario: Scenario, agent_id: int, saved: Any, from_s: float) -> OwnControlFigures:
    """The figures of a saved own-control flight (``fly_own_control``'s .npz)."""
    t0 = float(saved["t0"])
    estimate = saved["estimate"]
    offset = np.min(estimate[:, 0] - estimate[:, 1])  # the least delayed sample puts the stamps on the wall clock
    estimate_times = estimate[:, 1] + offset - t0
    latency = float(np.median(estimate[:, 0] - estimate[:, 1] - offset))
    err_estimate = _errors(scenario, agent_id, estimate_times, estimate[:, 2:8], from_s)
    err_truth = None
    truth = saved["truth"]
    if len(truth) and np.any(truth[:, 0] < t0):
        # HIL_STATE_QUATERNION carries no stamp on SIH: its arrival less the estimate's median latency.
        rest = tuple(truth[truth[:, 0] < t0][-1, 1:4])
        positions = np.array([frames.ned_offset_m(tuple(row), rest) for row in truth[:, 1:4]])
        states = np.column_stack([positions, truth[:, 4:7]])
        err_truth = _errors(scenario, agent_id, truth[:, 0] - latency - t0, states, from_s)
    return OwnControlFigures(
        agent=agent_id, median_error_estimate_m=float(np.median(np.linalg.norm(err_estimate, axis=1))),
        median_position_error_estimate_m=float(np.median(np.linalg.norm(err_estimate[:, :3], axis=1))),
        median_error_truth_m=None if err_truth is None else float(np.median(np.linalg.norm(err_truth, axis=1))),
        median_position_error_truth_m=None if err_truth is None else
        float(np.median(np.linalg.norm(err_truth[:, :3], axis=1))),
        samples=len(err_estimate))


def _errors(scenario: Scenario, agent_id: int, times: np.ndarray, states_ned: np.ndarray,
            from_s: float) -> np.ndarray:
    keep = times >= from_s
    reference = SlotReference(scenario, agent_id)
    wanted = np.array([np.concatenate(reference.at(float(t))[:2]) for t in times[keep]])
    return states_ned[keep] - wanted.reshape(-1, 6)


__all__ = ["OwnControlFigures", "Samples", "SlotReference", "fly_own_control", "own_control_figures", "watch"]
