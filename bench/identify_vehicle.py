"""Identify a real autopilot's response from a .tlog of this project's follower link, and print the figures.

    python -m bench.identify_vehicle PATH.tlog [PATH.tlog ...] [--rest T0:T1]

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

Horizontal drag: along N and E, ``a = -(g u / u_hover) R(q)[:, 2] - k v`` with the identified u_hover; k by least
squares per axis (PX4 SIH's SIH_KDV / SIH_MASS acts on N, E and D alike).

Estimator noise (``--rest T0:T1``, seconds after the tlog's first frame, repeatable; default: the disarmed
stretches): over a stretch where the vehicle is known to be still (disarmed on the ground, or frozen on SIH's
fake ground), every change of the reported position, velocity and attitude is the estimator's error. Per channel,
its standard deviation and its autocorrelation up to 12 s, and the second-order Gauss-Markov spectrum
(``sim.vehicle.noise``: natural period, damping) whose autocorrelation is nearest. In flight the truth is not
known, but ``v - dp/dt`` (the reported velocity against the derivative of the reported position over 0.2 s) is
error only, since the true velocity is the true position's derivative: its RMS is printed for the flown intervals.

Reporting latency: the age of each sample at arrival beyond the lower envelope (what the autopilot adds between
its estimate's timestamp and the frame leaving), and the shift between the reported velocity and the
acceleration the reported attitude predicts (0 if position and attitude are reported with the same latency).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass

import numpy as np

from agents.kinds import Autopilot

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
    pos_ned: np.ndarray
    """(k, 3) recorded position NED [m]."""
    pos_arrival_t: np.ndarray
    """(k,) arrival time of each LOCAL_POSITION_NED [s, Unix]."""
    att_arrival_t: np.ndarray
    """(m,) arrival time of each attitude sample [s, Unix]."""
    disarmed: list[tuple[float, float]]
    """Intervals [start, end) disarmed (from the HEARTBEAT), on the agent's clock."""
    t0: float
    """Arrival time of the tlog's first frame [s, Unix] (``--rest`` is relative to it)."""
    flown: list[tuple[float, float]]
    """Intervals [start, end) armed in the offboard mode with setpoints arriving."""
    autopilot: Autopilot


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
    armed_beats: list[tuple[float, bool]] = []
    autopilot = Autopilot.PX4
    t0: float | None = None
    while True:
        msg = log.recv_match()
        if msg is None:
            break
        kind, t, sent = msg.get_type(), float(msg._timestamp), getattr(msg, "_link", 0) == 1
        t0 = t if t0 is None else t0
        if sent and kind == "SET_ATTITUDE_TARGET":
            cmd.append((t, *quat_to_euler(np.asarray(msg.q, dtype=float)), float(msg.thrust)))
        elif not sent and kind == "ATTITUDE":
            att.append((t, int(msg.time_boot_ms), msg.roll, msg.pitch, msg.yaw))
        elif not sent and kind == "ATTITUDE_QUATERNION":  # ArduCopter streams this one, not ATTITUDE
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4])
            att_q.append((t, int(msg.time_boot_ms), *quat_to_euler(q)))
        elif not sent and kind == "LOCAL_POSITION_NED":
            pos.append((t, int(msg.time_boot_ms), msg.vx, msg.vy, msg.vz, msg.x, msg.y, msg.z))
        elif not sent and kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.type != 6:
            if msg.autopilot == 3:  # MAV_AUTOPILOT_ARDUPILOTMEGA
                autopilot = Autopilot.ARDUPILOT
                flying = msg.custom_mode == ARDUCOPTER_GUIDED_NOGPS
            else:
                flying = msg.custom_mode == PX4_OFFBOARD
            beats.append((t, flying and bool(msg.base_mode & SAFETY_ARMED)))
            armed_beats.append((t, not msg.base_mode & SAFETY_ARMED))
    att = att or att_q
    if not cmd or not att or not pos:
        raise ValueError(f"{path}: no SET_ATTITUDE_TARGET, ATTITUDE or LOCAL_POSITION_NED")
    a = np.array(att)
    p = np.array(pos)
    c = np.array(cmd)
    att_t = vehicle_to_agent_clock(a[:, 0], a[:, 1])
    pos_t = vehicle_to_agent_clock(p[:, 0], p[:, 1])
    flown = _flown_intervals(beats, c[:, 0])
    disarmed = _intervals(armed_beats)
    return Recording(
        c[:, 0], c[:, 1:4], c[:, 4], att_t, a[:, 2:5], pos_t, p[:, 2:5], p[:, 5:8], p[:, 0], a[:, 0], disarmed,
        float(t0 or 0.0), flown, autopilot,
    )


def _intervals(beats: list[tuple[float, bool]]) -> list[tuple[float, float]]:
    """The intervals (between heartbeats) over which the flag held."""
    out: list[tuple[float, float]] = []
    start: float | None = None
    for t, flag in beats:
        if flag and start is None:
            start = t
        elif not flag and start is not None:
            out.append((start, t))
            start = None
    if start is not None and beats:
        out.append((start, beats[-1][0]))
    return out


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
        tilt_factor = 1.0 if rec.autopilot == Autopilot.ARDUPILOT else np.cos(roll) * np.cos(pitch)
        xs.append((u * tilt_factor)[keep])
        vs.append(vd[keep])
        ys.append(G_MPS2 - a_down[keep])
    x, v, y = np.concatenate(xs), np.concatenate(vs), np.concatenate(ys)
    (k, k_drag), *_ = np.linalg.lstsq(np.column_stack([x, v]), y, rcond=None)
    residual = y - k * x - k_drag * v
    k_no_drag = float(x @ y / (x @ x))
    return HoverFit(G_MPS2 / k, float(k_drag), G_MPS2 / k_no_drag, float(np.sqrt(np.mean(residual**2))))


def thrust_delay(rec: Recording, candidates_s: np.ndarray | None = None) -> tuple[float, float]:
    """The thrust's own delay [s] and the RMS residual there [m/s^2]: the shift d (below 0.125 s: a thrust ringing at
    2 delta fits as well shifted by delta) that best fits a_down = k u(t - d) + b, a_down from v_down (10 ms grid,
    50 ms mean), 10 s after lift-off on. ArduCopter SITL: 0 ms (its attitude: 80 ms); PX4 SIH: a flat fit."""
    delays = np.arange(0.0, 0.125, 0.01) if candidates_s is None else candidates_s
    grids, accelerations = [], []
    for lo, hi in rec.flown:
        if hi - lo < 15.0:
            continue
        grid = np.arange(lo + 10.0, hi - 0.5, 0.01)
        v_down = np.interp(grid, rec.pos_t, rec.vel_ned[:, 2])
        a_down = np.convolve(np.gradient(v_down, 0.01), np.ones(5) / 5.0, "same")
        grids.append(grid[5:-5])
        accelerations.append(a_down[5:-5])
    if not grids:
        return math.nan, math.nan
    grid, a_down = np.concatenate(grids), np.concatenate(accelerations)
    fits = []
    for d in delays:
        idx = np.searchsorted(rec.cmd_t, grid - d, side="right") - 1
        u = rec.cmd_thrust[np.clip(idx, 0, None)]
        design = np.column_stack([u, np.ones_like(u)])
        coef, *_ = np.linalg.lstsq(design, a_down, rcond=None)
        fits.append((float(np.sqrt(np.mean((a_down - design @ coef) ** 2))), float(d)))
    rms, best = min(fits)
    return best, rms


def horizontal_drag(rec: Recording, hover_thrust_n: float, thrust_delay_s: float) -> tuple[float, float]:
    """k_N, k_E [1/s] of a = -(g u / u_hover) R(q)[:, 2] - k v over the flown intervals (least squares)."""
    ks = []
    for axis in (0, 1):
        xs, ys = [], []
        for lo, hi in rec.flown:
            m = (rec.pos_t >= lo + 1.0) & (rec.pos_t < hi - 0.5)
            t, v = rec.pos_t[m], rec.vel_ned[m, axis]
            if t.size < 30:
                continue
            a = (np.interp(t + 0.1, t, v) - np.interp(t - 0.1, t, v)) / 0.2
            idx = np.searchsorted(rec.cmd_t, t - thrust_delay_s, side="right") - 1
            u = rec.cmd_thrust[np.clip(idx, 0, None)]
            roll, pitch, yaw = (np.interp(t, rec.att_t, rec.att_euler[:, j]) for j in range(3))
            # body down axis in NED, north and east components (ZYX Euler)
            cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
            body_z = cy * sp * cr + sy * sr if axis == 0 else sy * sp * cr - cy * sr
            if rec.autopilot == Autopilot.ARDUPILOT:
                u = u / np.maximum(0.1, cr * cp)  # boosted by the actual tilt
            thrust_acc = -G_MPS2 * u / hover_thrust_n * body_z
            keep = (t > t[0] + 0.2) & (t < t[-1] - 0.2)
            xs.append(v[keep])
            ys.append((a - thrust_acc)[keep])
        x, y = np.concatenate(xs), np.concatenate(ys)
        ks.append(float(-(x @ y) / (x @ x)))
    return ks[0], ks[1]


@dataclass(frozen=True)
class NoiseFit:
    """One channel's estimator error over the still stretches."""

    std: float
    """Standard deviation about each stretch's mean."""
    period_s: float
    """Natural period of the nearest second-order Gauss-Markov spectrum [s]."""
    damping: float
    """Its damping ratio."""
    acf: np.ndarray
    """The measured autocorrelation at ``ACF_LAGS_S``."""


MIN_SPECTRUM_STRETCH_S = 20.0
"""Shortest still stretch a noise spectrum is fitted on [s]."""
ACF_LAGS_S = np.array([0.1, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0, 12.0])
"""Lags at which the noise autocorrelation is measured and fitted [s]."""


def _model_acf(lags_s: np.ndarray, period_s: float, damping: float) -> np.ndarray:
    omega = 2.0 * math.pi / period_s
    zeta = min(damping, 0.999)
    omega_d = omega * math.sqrt(1.0 - zeta * zeta)
    return np.exp(-zeta * omega * lags_s) * (
        np.cos(omega_d * lags_s) + zeta / math.sqrt(1.0 - zeta * zeta) * np.sin(omega_d * lags_s)
    )


def measured_acf(series: list[tuple[np.ndarray, np.ndarray]], lags_s: np.ndarray, step_s: float = 0.05) -> np.ndarray:
    """Autocorrelation at lags_s of (time, value) stretches, each resampled on step_s and taken about its mean;
    pooled over the stretches long enough for a lag."""
    out = []
    for lag in lags_s:
        k = round(lag / step_s)
        num, den = 0.0, 0.0
        for t, y in series:
            grid = np.arange(t[0], t[-1], step_s)
            if grid.size <= k + 10:
                continue
            z = np.interp(grid, t, y)
            z = z - z.mean()
            num += float(np.sum(z[:-k] * z[k:])) if k > 0 else float(z @ z)
            den += float(z @ z) * (grid.size - k) / grid.size
        out.append(num / den if den > 0 else math.nan)
    return np.array(out)


def fit_noise(series: list[tuple[np.ndarray, np.ndarray]]) -> NoiseFit:
    """Std and the nearest spectrum (grid search over period 1-60 s, damping 0.05-1) of still stretches."""
    values = np.concatenate([y - y.mean() for _, y in series])
    acf = measured_acf(series, ACF_LAGS_S)
    ok = np.isfinite(acf)
    best = (math.inf, 1.0, 1.0)
    for period in np.geomspace(1.0, 60.0, 80):
        for damping in np.linspace(0.05, 1.0, 39):
            err = float(np.sum((_model_acf(ACF_LAGS_S[ok], period, damping) - acf[ok]) ** 2))
            best = min(best, (err, float(period), float(damping)))
    return NoiseFit(float(values.std()), best[1], best[2], acf)


def still_stretches(rec: Recording, rest: list[tuple[float, float]] | None) -> list[tuple[float, float]]:
    """The stretches known still: ``rest`` (seconds after the tlog's first frame), else the disarmed ones >= 2 s."""
    if rest:
        return [(rec.t0 + lo, rec.t0 + hi) for lo, hi in rest]
    return [(lo + 0.3, hi - 0.3) for lo, hi in rec.disarmed if hi - lo >= 2.6]


def estimator_noise(rec: Recording, stretches: list[tuple[float, float]]) -> dict[str, NoiseFit]:
    """NoiseFit per channel (pN, pE, pD, vN, vE, vD, roll, pitch, yaw) over the still stretches."""
    fits = {}
    for j, name in enumerate(("pN", "pE", "pD", "vN", "vE", "vD", "roll", "pitch", "yaw")):
        t_all, y_all = (rec.pos_t, rec.pos_ned[:, j]) if j < 3 else (
            (rec.pos_t, rec.vel_ned[:, j - 3]) if j < 6 else (rec.att_t, rec.att_euler[:, j - 6]))
        series = []
        for lo, hi in stretches:
            m = (t_all >= lo) & (t_all < hi)
            if m.sum() > 20:
                series.append((t_all[m], y_all[m]))
        if series:
            fits[name] = fit_noise(series)
    return fits


def velocity_consistency_rms(rec: Recording, intervals: list[tuple[float, float]]) -> np.ndarray:
    """RMS of v - dp/dt (central difference over 0.2 s) per axis N, E, D over intervals: estimator error only."""
    res = []
    for lo, hi in intervals:
        m = (rec.pos_t >= lo) & (rec.pos_t < hi)
        if m.sum() < 30:
            continue
        t = rec.pos_t[m]
        grid = np.arange(t[0] + 0.2, t[-1] - 0.2, 0.05)
        for_axes = []
        for axis in range(3):
            p_ = rec.pos_ned[m, axis]
            dp = (np.interp(grid + 0.1, t, p_) - np.interp(grid - 0.1, t, p_)) / 0.2
            for_axes.append(np.interp(grid, t, rec.vel_ned[m, axis]) - dp)
        res.append(np.column_stack(for_axes))
    if not res:
        return np.full(3, math.nan)
    r = np.concatenate(res)
    return np.sqrt(np.mean(r * r, axis=0))


def velocity_white_std(rec: Recording, intervals: list[tuple[float, float]]) -> np.ndarray:
    """The white part of the velocity error per axis [m/s]: RMS of the second difference of consecutive
    LOCAL_POSITION_NED velocities / sqrt(6) (a white sequence's second difference has 6 times its variance; the
    motion and the slow error hardly show in it at 30 Hz)."""
    res = []
    for lo, hi in intervals:
        v = rec.vel_ned[(rec.pos_t >= lo) & (rec.pos_t < hi)]
        if len(v) > 10:
            res.append(v[2:] - 2.0 * v[1:-1] + v[:-2])
    if not res:
        return np.full(3, math.nan)
    d2 = np.concatenate(res)
    return np.sqrt(np.mean(d2 * d2, axis=0) / 6.0)


def arrival_age_ms(arrival_t: np.ndarray, sample_t: np.ndarray) -> tuple[float, float]:
    """Median and 90th percentile of each sample's age at arrival beyond the lower envelope [ms]."""
    late = arrival_t - sample_t
    return float(np.median(late) * 1e3), float(np.percentile(late, 90) * 1e3)


def _parse_rest(text: str) -> tuple[float, float]:
    lo, hi = (float(x) for x in text.split(":"))
    if not hi > lo:
        raise argparse.ArgumentTypeError(f"--rest wants T0:T1 with T1 > T0, got {text!r}")
    return lo, hi


def _print_noise(rec: Recording, rest: list[tuple[float, float]] | None) -> None:
    stretches = still_stretches(rec, rest)
    still_s = sum(hi - lo for lo, hi in stretches)
    fits = estimator_noise(rec, stretches) if stretches else {}
    # a spectrum of periods of tens of seconds needs a still stretch of that length: shorter ones (the few
    # seconds disarmed before a flight) give the std only, and even that is low (the slow part is missing)
    long_enough = max((hi - lo for lo, hi in stretches), default=0.0) >= MIN_SPECTRUM_STRETCH_S
    note = "" if long_enough else f"; shorter than {MIN_SPECTRUM_STRETCH_S:g} s: std only, a lower bound"
    print(f"  estimator noise over {still_s:.1f} s still ({'--rest' if rest else 'disarmed'}{note}):")
    for name, fit in fits.items():
        unit, scale = ("deg", math.degrees(1.0)) if name in ("roll", "pitch", "yaw") else ("", 1.0)
        spectrum = (
            f", spectrum period {fit.period_s:.1f} s damping {fit.damping:.2f}; "
            f"acf at {'/'.join(f'{x:g}' for x in ACF_LAGS_S)} s: {' '.join(f'{x:.2f}' for x in fit.acf)}"
            if long_enough else ""
        )
        print(f"    {name:5s}: std {fit.std * scale:.3f} {unit or ('m' if name[0] == 'p' else 'm/s')}{spectrum}")
    flown_rms = velocity_consistency_rms(rec, rec.flown)
    still_rms = velocity_consistency_rms(rec, stretches) if stretches else np.full(3, math.nan)
    print(
        "  v - dp/dt rms N/E/D: flown " + " / ".join(f"{x:.3f}" for x in flown_rms)
        + " m/s, still " + " / ".join(f"{x:.3f}" for x in still_rms) + " m/s"
    )
    white_flown = velocity_white_std(rec, rec.flown)
    white_still = velocity_white_std(rec, stretches) if stretches else np.full(3, math.nan)
    print(
        "  white part of the velocity error N/E/D: flown " + " / ".join(f"{x:.4f}" for x in white_flown)
        + " m/s, still " + " / ".join(f"{x:.4f}" for x in white_still) + " m/s"
    )
    pos_age = arrival_age_ms(rec.pos_arrival_t, rec.pos_t)
    att_age = arrival_age_ms(rec.att_arrival_t, rec.att_t)
    print(
        f"  age at arrival beyond the envelope, median / p90: LOCAL_POSITION_NED {pos_age[0]:.1f} / {pos_age[1]:.1f} "
        f"ms, attitude {att_age[0]:.1f} / {att_age[1]:.1f} ms"
    )


def main(argv: list[str] | None = None) -> int:
    """Print the identified attitude response and hover thrust of each tlog."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("tlogs", nargs="+", help=".tlog files of a follower link")
    parser.add_argument(
        "--rest", type=_parse_rest, action="append", metavar="T0:T1",
        help="a stretch (s after the tlog's first frame) where the vehicle is still, for the estimator noise "
        "(repeatable; default: the disarmed stretches)",
    )
    parser.add_argument("--no-attitude", action="store_true", help="skip the (slow) attitude delay and lag fit")
    args = parser.parse_args(argv)
    for path in args.tlogs:
        rec = read_recording(path)
        flown_s = sum(hi - lo for lo, hi in rec.flown)
        print(f"{os.path.basename(path)} ({rec.autopilot}): {rec.cmd_t.size} setpoints, flown {flown_s:.1f} s")
        delay = 0.08
        if rec.flown and not args.no_attitude:
            fits = []
            for axes, name in (((0,), "roll"), ((1,), "pitch"), ((2,), "yaw"), ((0, 1), "roll+pitch")):
                fit = fit_axis(rec, axes)
                fits.append(fit)
                print(f"  {name:10s}: delay {fit.delay_s * 1e3:5.0f} ms, lag tau {fit.lag_s * 1e3:5.0f} ms, rms "
                      f"{math.degrees(fit.rms_rad):.3f} deg (ideal: {math.degrees(fit.ideal_rms_rad):.3f} deg)")
            delay = fits[3].delay_s
        if rec.flown:
            (own_delay, own_rms), at_attitude = thrust_delay(rec), thrust_delay(rec, np.array([delay]))[1]
            print(f"  thrust delay {own_delay * 1e3:.0f} ms (vertical acceleration fit rms {own_rms:.4f} m/s^2, "
                  f"{at_attitude:.4f} at the attitude's {delay * 1e3:.0f} ms): [mpc] thrust_delay_s")
            hover = hover_thrust(rec, delay)
            k_n, k_e = horizontal_drag(rec, hover.hover_thrust, delay)
            print(
                f"  hover thrust {hover.hover_thrust:.4f} with linear drag {hover.drag_per_s:.2f} 1/s "
                f"(rms {hover.rms_mps2:.3f} m/s^2; without the drag term {hover.hover_thrust_no_drag:.4f}), "
                f"thrust delayed {delay * 1e3:.0f} ms; horizontal drag N {k_n:.2f} E {k_e:.2f} 1/s"
            )
        _print_noise(rec, args.rest)
    return 0


if __name__ == "__main__":
    sys.exit(main())
