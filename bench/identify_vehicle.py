"""Identify a real autopilot's response from a .tlog of this project's follower link, and print the figures.

    python bench/identify_vehicle.py PATH.tlog [PATH.tlog ...]

Input: a .tlog written by ``swarm agent --tlog`` (both directions; pymavlink's ``_link`` is 1 for frames the
agent sent, 0 for frames it received). Commands are the agent's SET_ATTITUDE_TARGETs (quaternion + thrust);
responses are the vehicle's ATTITUDE (Euler angles, ~100 Hz) and LOCAL_POSITION_NED (velocity, ~30 Hz), while
the HEARTBEAT shows OFFBOARD (PX4) or GUIDED_NOGPS (ArduCopter) and armed.

Time base: every sample is put on the agent's clock (the tlog's stamps). A vehicle sample stamped
``time_boot_ms`` happened at the lower envelope of (arrival - stamp), fitted as a line (the vehicle's clock can
run at another rate: PX4 SIH's ran 1.6 % slow here): the transport delay on loopback is then the smallest one
seen (~0), so what is left is the vehicle's own response.

Attitude model, per Euler axis (roll, pitch, yaw; ZYX, NED/FRD):

    theta'(t) = (theta_cmd(t - d) - theta(t)) / tau

theta_cmd held between setpoints (zero-order hold, as the autopilot holds the last one), a pure delay d and a
first-order lag tau; (d, tau) per axis, and one pair for roll and pitch together (what the simulated vehicle's
``px4`` profile uses for its single attitude lag), by grid search minimising the RMS error against the
recorded angle, simulated at 1 ms from the recorded angle at the start of each flown segment. "ideal" is
theta = theta_cmd (d = tau = 0).

Hover thrust: along the vertical, with u the commanded normalised thrust, phi / theta the recorded attitude,

    g - a_down = (g / u_hover) u cos(phi) cos(theta)

        + k_drag v_down

u_hover and k_drag by least squares, with a_down the derivative of the recorded down velocity over 0.2 s and
u delayed by the identified roll+pitch delay. The drag term matters: Example 2 climbs at ~1 m/s for tens of
seconds, and without it the fit reads the thrust that holds the climb against drag as hover thrust.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass

import numpy as np

G_MPS2 = 9.80665  # PX4's and ArduPilot's CONSTANTS_ONE_G / GRAVITY_MSS
PX4_OFFBOARD = 6 << 16
ARDUCOPTER_GUIDED_NOGPS = 20
SAFETY_ARMED = 128


@dataclass(frozen=True)
class Recording:
    """What one tlog holds, every time on the agent's clock [s, Unix]."""

    cmd_t: np.ndarray
    """(n,) times the agent sent a SET_ATTITUDE_TARGET."""
    cmd_euler: np.ndarray
    """(n, 3) commanded roll, pitch, yaw [rad]."""
    cmd_thrust: np.ndarray
    """(n,) commanded normalised thrust."""
    att_t: np.ndarray
    """(m,) vehicle time of each ATTITUDE sample, moved onto the agent's clock."""
    att_euler: np.ndarray
    """(m, 3) recorded roll, pitch, yaw [rad]."""
    pos_t: np.ndarray
    """(k,) vehicle time of each LOCAL_POSITION_NED sample on the agent's clock."""
    vel_ned: np.ndarray
    """(k, 3) recorded velocity NED [m/s]."""
    flown: list[tuple[float, float]]
    """Intervals [start, end) armed in the offboard mode with setpoints arriving."""
    autopilot: str
    """'px4' or 'ardupilot' (from the HEARTBEAT)."""


def quat_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a [w, x, y, z] quaternion, ZYX."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def vehicle_to_agent_clock(arrivals_s: np.ndarray, stamps_ms: np.ndarray) -> np.ndarray:
    """The agent-clock time of each vehicle stamp: the lower envelope of (arrival, stamp), a straight line.

    The vehicle's clock may run at another rate than the agent's (PX4 SIH's ran 1.6 % slow here), so the
    offset is fitted as a line through the per-second minima of arrival - stamp (the samples that waited
    least on the way), not taken as one global minimum.
    """
    stamp_s = stamps_ms / 1000.0
    late = arrivals_s - stamp_s
    bins = np.floor((stamp_s - stamp_s[0]) / 1.0).astype(int)
    xs, ys = [], []
    for b in np.unique(bins):
        m = np.flatnonzero(bins == b)
        k = m[np.argmin(late[m])]
        xs.append(stamp_s[k])
        ys.append(late[k])
    if len(xs) < 2:
        return stamp_s + float(np.min(late))
    slope, intercept = np.polyfit(xs, ys, 1)
    floor = intercept + slope * stamp_s
    return stamp_s + floor + float(np.min(late - floor))  # the line moved down onto the lowest sample


def read_recording(path: str) -> Recording:
    """Read the commands, responses and flown intervals of one tlog."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil  # imported here: it reads MAVLINK20 at import

    log = mavutil.mavlink_connection(path, dialect="common")
    cmd: list[tuple[float, float, float, float, float]] = []
    att: list[tuple[float, int, float, float, float]] = []
    att_q: list[tuple[float, int, float, float, float]] = []
    pos: list[tuple[float, int, float, float, float]] = []
    beats: list[tuple[float, bool]] = []
    autopilot = "px4"
    while True:
        msg = log.recv_match()
        if msg is None:
            break
        kind, t, sent = msg.get_type(), float(msg._timestamp), getattr(msg, "_link", 0) == 1
        if sent and kind == "SET_ATTITUDE_TARGET":
            cmd.append((t, *quat_to_euler(np.asarray(msg.q, dtype=float)), float(msg.thrust)))
        elif not sent and kind == "ATTITUDE":
            att.append((t, int(msg.time_boot_ms), msg.roll, msg.pitch, msg.yaw))
        elif not sent and kind == "ATTITUDE_QUATERNION":  # ArduCopter streams this one, not ATTITUDE
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4])
            att_q.append((t, int(msg.time_boot_ms), *quat_to_euler(q)))
        elif not sent and kind == "LOCAL_POSITION_NED":
            pos.append((t, int(msg.time_boot_ms), msg.vx, msg.vy, msg.vz))
        elif not sent and kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.type != 6:
            if msg.autopilot == 3:  # MAV_AUTOPILOT_ARDUPILOTMEGA
                autopilot = "ardupilot"
                flying = msg.custom_mode == ARDUCOPTER_GUIDED_NOGPS
            else:
                flying = msg.custom_mode == PX4_OFFBOARD
            beats.append((t, flying and bool(msg.base_mode & SAFETY_ARMED)))
    att = att or att_q
    if not cmd or not att or not pos:
        raise ValueError(f"{path}: no SET_ATTITUDE_TARGET, ATTITUDE or LOCAL_POSITION_NED")
    a = np.array(att)
    p = np.array(pos)
    c = np.array(cmd)
    att_t = vehicle_to_agent_clock(a[:, 0], a[:, 1])
    pos_t = vehicle_to_agent_clock(p[:, 0], p[:, 1])
    flown = _flown_intervals(beats, c[:, 0])
    return Recording(c[:, 0], c[:, 1:4], c[:, 4], att_t, a[:, 2:5], pos_t, p[:, 2:5], flown, autopilot)


def _flown_intervals(beats: list[tuple[float, bool]], cmd_t: np.ndarray) -> list[tuple[float, float]]:
    """Armed-in-offboard intervals (between heartbeats) that have setpoints, cut where setpoints stop > 0.5 s."""
    intervals: list[tuple[float, float]] = []
    start: float | None = None
    for t, flying in beats:
        if flying and start is None:
            start = t
        elif not flying and start is not None:
            intervals.append((start, t))
            start = None
    if start is not None:
        intervals.append((start, beats[-1][0]))
    out = []
    for lo, hi in intervals:
        ts = cmd_t[(cmd_t >= lo) & (cmd_t < hi)]
        if ts.size < 20:
            continue
        gaps = np.flatnonzero(np.diff(ts) > 0.5)
        edges = [ts[0], *[x for g in gaps for x in (ts[g], ts[g + 1])], ts[-1]]
        out.extend((edges[i], edges[i + 1]) for i in range(0, len(edges), 2) if edges[i + 1] - edges[i] > 2.0)
    return out


def unwrap_like(reference: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """angles moved by multiples of 2 pi to lie within pi of reference (yaw across +-pi)."""
    return reference + (angles - reference + math.pi) % (2.0 * math.pi) - math.pi


def simulate_axis(
    cmd_t: np.ndarray, cmd: np.ndarray, t0: float, theta0: float, t_out: np.ndarray, delay_s: float, lag_s: float
) -> np.ndarray:
    """theta at t_out of theta' = (theta_cmd(t - d) - theta) / tau from theta(t0) = theta0, ZOH commands."""
    dt = 0.001
    grid = np.arange(t0, t_out[-1] + dt, dt)
    idx = np.searchsorted(cmd_t, grid - delay_s, side="right") - 1
    u = np.where(idx >= 0, cmd[np.clip(idx, 0, None)], theta0)
    if lag_s <= 0.0:
        theta = u
    else:
        alpha = 1.0 - math.exp(-dt / lag_s)  # exact for a command held over dt
        theta = np.empty_like(u)
        x = theta0
        for i, ui in enumerate(u):
            theta[i] = x
            x += alpha * (ui - x)
    return np.interp(t_out, grid, theta)


@dataclass(frozen=True)
class AxisFit:
    """The identified response of one axis."""

    delay_s: float
    lag_s: float
    rms_rad: float
    ideal_rms_rad: float


def fit_axis(rec: Recording, axes: tuple[int, ...]) -> AxisFit:
    """Grid search of one (d, tau) for the given axes together, over every flown interval of the recording."""
    segments = []
    for (lo, hi), axis in ((interval, axis) for interval in rec.flown for axis in axes):
        m = (rec.att_t >= lo + 0.5) & (rec.att_t < hi)
        c = (rec.cmd_t >= lo - 1.0) & (rec.cmd_t < hi)
        if m.sum() < 50:
            continue
        t_out = rec.att_t[m]
        measured = rec.att_euler[m, axis]
        cmd = unwrap_like(np.full(c.sum(), measured[0]), rec.cmd_euler[c, axis])
        segments.append((rec.cmd_t[c], cmd, t_out, measured))

    def rms(delay_s: float, lag_s: float) -> float:
        err = []
        for cmd_t, cmd, t_out, measured in segments:
            pred = simulate_axis(cmd_t, cmd, t_out[0], measured[0], t_out, delay_s, lag_s)
            err.append(unwrap_like(pred, measured) - pred)
        e = np.concatenate(err)
        return float(np.sqrt(np.mean(e * e)))

    best = (math.inf, 0.0, 0.0)
    for d in np.arange(0.0, 0.301, 0.01):
        for tau in np.arange(0.0, 0.301, 0.01):
            best = min(best, (rms(d, tau), d, tau))
    _, d0, tau0 = best
    for d in np.arange(max(0.0, d0 - 0.01), d0 + 0.0101, 0.002):  # refine to 2 ms
        for tau in np.arange(max(0.0, tau0 - 0.01), tau0 + 0.0101, 0.002):
            best = min(best, (rms(d, tau), d, tau))
    value, d, tau = best
    return AxisFit(float(d), float(tau), value, rms(0.0, 0.0))


@dataclass(frozen=True)
class HoverFit:
    """The identified vertical thrust model g - a_down = (g / u_hover) u cos(phi) cos(theta) + k_drag v_down."""

    hover_thrust: float
    """u_hover with the linear drag term."""
    drag_per_s: float
    """k_drag [1/s]: linear drag per unit mass (PX4 SIH has one; without it u_hover is biased up in climbs)."""
    hover_thrust_no_drag: float
    """u_hover fitted without the drag term."""
    rms_mps2: float
    """RMS residual of the fit with drag."""


def hover_thrust(rec: Recording, thrust_delay_s: float) -> HoverFit:
    """Least squares over the flown intervals (a_down: central difference of v_down over 0.2 s)."""
    xs, vs, ys = [], [], []
    for lo, hi in rec.flown:
        m = (rec.pos_t >= lo + 1.0) & (rec.pos_t < hi)
        t, vd = rec.pos_t[m], rec.vel_ned[m, 2]
        if t.size < 30:
            continue
        idx = np.searchsorted(rec.cmd_t, t - thrust_delay_s, side="right") - 1
        u = rec.cmd_thrust[np.clip(idx, 0, None)]
        roll = np.interp(t, rec.att_t, rec.att_euler[:, 0])
        pitch = np.interp(t, rec.att_t, rec.att_euler[:, 1])
        a_down = (np.interp(t + 0.1, t, vd) - np.interp(t - 0.1, t, vd)) / 0.2
        keep = (t > t[0] + 0.2) & (t < t[-1] - 0.2)
        # ArduCopter's angle boost divides the thrust by the actual cos(tilt): its vertical part is u itself
        tilt_factor = 1.0 if rec.autopilot == "ardupilot" else np.cos(roll) * np.cos(pitch)
        xs.append((u * tilt_factor)[keep])
        vs.append(vd[keep])
        ys.append(G_MPS2 - a_down[keep])
    x, v, y = np.concatenate(xs), np.concatenate(vs), np.concatenate(ys)
    (k, k_drag), *_ = np.linalg.lstsq(np.column_stack([x, v]), y, rcond=None)
    residual = y - k * x - k_drag * v
    k_no_drag = float(x @ y / (x @ x))
    return HoverFit(G_MPS2 / k, float(k_drag), G_MPS2 / k_no_drag, float(np.sqrt(np.mean(residual**2))))


def main(argv: list[str] | None = None) -> int:
    """Print the identified attitude response and hover thrust of each tlog."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("tlogs", nargs="+", help=".tlog files of a follower link")
    args = parser.parse_args(argv)
    for path in args.tlogs:
        rec = read_recording(path)
        flown_s = sum(hi - lo for lo, hi in rec.flown)
        print(f"{os.path.basename(path)} ({rec.autopilot}): {rec.cmd_t.size} setpoints, flown {flown_s:.1f} s")
        fits = []
        for axes, name in (((0,), "roll"), ((1,), "pitch"), ((2,), "yaw"), ((0, 1), "roll+pitch")):
            fit = fit_axis(rec, axes)
            fits.append(fit)
            print(
                f"  {name:10s}: delay {fit.delay_s * 1e3:5.0f} ms, lag tau {fit.lag_s * 1e3:5.0f} ms, "
                f"rms {math.degrees(fit.rms_rad):.3f} deg (ideal response: {math.degrees(fit.ideal_rms_rad):.3f} deg)"
            )
        delay = fits[3].delay_s
        hover = hover_thrust(rec, delay)
        print(
            f"  hover thrust {hover.hover_thrust:.4f} with linear drag {hover.drag_per_s:.2f} 1/s "
            f"(rms {hover.rms_mps2:.3f} m/s^2; without the drag term {hover.hover_thrust_no_drag:.4f}), "
            f"thrust delayed {delay * 1e3:.0f} ms"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
