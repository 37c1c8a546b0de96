"""Replay of real PX4 SIH and ArduCopter SITL flights through the simulated vehicle's response profiles
(sim.vehicle.profiles).

The recordings are found at ``../shared/data/autopilot-sitl`` beside the repository (or where the environment
variable ``ADO_SWARM_SITL_DATA`` points); a test that needs one skips, naming the path, when it is absent.

A recording (a follower's .tlog of this project flying the autopilot in OFFBOARD / GUIDED_NOGPS, both
directions) gives the SET_ATTITUDE_TARGETs the agent sent and the attitude the autopilot reported (ATTITUDE
from PX4, ATTITUDE_QUATERNION from ArduCopter). The recorded commands are fed, at their recorded times, into
the pure ``Autopilot`` with the ``px4`` / ``ardupilot`` profile (setpoint delay + first-order attitude lag),
and its attitude is compared with the recorded one at the recorded sample times.

Tolerance: RMS of the roll and pitch errors below 0.5 deg. The identification (``bench/identify_vehicle.py``)
fits this recording to 0.30 deg with its own delay and lag (72 ms, 68 ms); the profile's pair (80 ms, 80 ms)
is a compromise with a second recording, and replays this one to 0.38 / 0.31 deg (roll / pitch). The ``ideal``
profile (commanded attitude applied at once: 1.28 / 1.47 deg) must be at least 2.5 times worse, so the test
can fail. ArduCopter: the same bound (identified fit 0.34 deg with 78 + 136 ms; ``ardupilot`` replays it to
0.31 / 0.37 deg, ``ideal`` to 2.30 / 3.27 deg).

Translation (PX4 SIH's linear drag): from the recorded velocity at the start of each 1 s window, the recorded
commands flown through the ``px4`` profile (delay, lag, true hover thrust, drag; no ground) predict the
recorded velocity at the window's end. Bound: 0.25 m/s RMS per axis. What is left is the estimator's error,
which the prediction cannot know: its velocity error changes by ~0.07 m/s over 1 s (0.2 m/s std, 18 s period)
and its attitude error (~1 deg) moves the true thrust direction by ~0.17 m/s^2; measured 0.09-0.16 m/s
(field5-follower1) and 0.13-0.29 m/s over 2 s (ex2_one). Without the drag the same replay is off by 0.7-0.9
m/s: it must be at least 3 times worse.

Estimator noise: the profile's error model against the recordings' own statistics. At rest (56 s frozen on
SIH's fake ground, px4-sih-field5-follower3-stuck, so every reported change is error) the std of the reported
position per axis within a factor 1.6 of the model's: a 56 s record of a process of period 16-25 s holds only
a few independent samples (sampling error of its std ~30-40 %). Both the recorded and the model's
autocorrelation at 0.1 s above 0.9 (coloured, not white) and negative by 12 s. In flight the truth is unknown but
``v - dp/dt`` of what is reported is error only (the true velocity is the true position's derivative): its RMS
per axis on each PX4 recording within a factor 2 of the model's (the recordings themselves spread 0.11-0.37
m/s). The ``ideal`` profile (no error) would give 0 and fails this. The white part of the velocity error (second
differences at 30 Hz / sqrt(6)), mean over the axes, within a factor 1.6 of the model's.
"""

from __future__ import annotations

import os
import struct
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from bench.identify_vehicle import estimator_noise, velocity_white_std
from bench.identify_vehicle import read_recording as read_for_identification
from sim.vehicle.autopilot import Autopilot, OffboardSetpoint
from sim.vehicle.modes import NavState
from sim.vehicle.noise import EstimatorNoise, NoiseSpectrum
from sim.vehicle.params import ParamStore
from sim.vehicle.physics import PhysicsParams, VehicleState, quat_from_euler, quat_normalize, quat_to_euler
from sim.vehicle.profiles import ARDUPILOT, IDEAL, PX4, ResponseProfile

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("ADO_SWARM_SITL_DATA", ROOT / ".." / "shared" / "data" / "autopilot-sitl"))
TLOG = DATA / "px4-sih-ex2_one.tlog"
ARDUCOPTER_TLOG = DATA / "arducopter-ex2_one.tlog"
FIELD_TLOG = DATA / "px4-sih-field5-follower1.tlog"
STUCK_TLOG = DATA / "px4-sih-field5-follower3-stuck.tlog"
STUCK_STILL_S = (10.0, 66.0)  # armed, frozen tilted on SIH's ground (seconds after the tlog's first frame)
DIRECTION_SENT = 1  # the low two bits of a .tlog stamp: 1 = sent by the agent, 0 = received from the vehicle
PX4_OFFBOARD = 6 << 16
ARDUCOPTER_GUIDED_NOGPS = 20
# HEARTBEAT autopilot -> the custom_mode of flying on attitude setpoints
FLYING_MODE = {mavlink2.MAV_AUTOPILOT_PX4: PX4_OFFBOARD, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUCOPTER_GUIDED_NOGPS}



def need(path: Path) -> Path:
    """The recording, or skip naming where it was looked for."""
    if not path.exists():
        pytest.skip(f"recorded flight not available: {path.name} (looked in {DATA.resolve()})")
    return path


def read_tlog(path: Path) -> list[tuple[float, int, object]]:
    """(arrival time [s], direction, message) of every decodable frame of a .tlog (8-byte big-endian us stamp
    before each frame, the direction in its two low bits)."""
    data = path.read_bytes()
    parser = mavlink2.MAVLink(None)
    out = []
    i = 0
    while i + 9 < len(data):
        (stamp,) = struct.unpack(">Q", data[i : i + 8])
        i += 8
        magic = data[i]
        if magic == mavlink2.PROTOCOL_MARKER_V2:
            n = 12 + data[i + 1] + (13 if data[i + 2] & mavlink2.MAVLINK_IFLAG_SIGNED else 0)
        elif magic == mavlink2.PROTOCOL_MARKER_V1:
            n = 8 + data[i + 1]
        else:
            raise ValueError(f"{path}: no frame at byte {i}")
        try:
            msg = parser.decode(bytearray(data[i : i + n]))
            out.append((stamp / 1e6, stamp & 3, msg))
        except mavlink2.MAVError:
            pass  # a message of another dialect: not needed here
        i += n
    return out


def vehicle_to_agent_clock(arrivals_s: np.ndarray, stamps_ms: np.ndarray) -> np.ndarray:
    """Agent-clock time of vehicle stamps: the lower envelope of arrival - stamp, as a line (PX4 SIH's clock
    ran 1.6 % slow against the agent's in this recording, so one global offset would drift by 0.5 s)."""
    stamp_s = stamps_ms / 1000.0
    late = arrivals_s - stamp_s
    seconds = np.floor(stamp_s - stamp_s[0]).astype(int)
    lows = [np.flatnonzero(seconds == s)[np.argmin(late[seconds == s])] for s in np.unique(seconds)]
    slope, intercept = np.polyfit(stamp_s[lows], late[lows], 1)
    floor = intercept + slope * stamp_s
    return stamp_s + floor + float(np.min(late - floor))


def read_recording(path: Path) -> dict[str, np.ndarray]:
    """Commands (time, q, thrust) and recorded attitude (time, roll, pitch) over the armed offboard flight."""
    cmd_t, cmd_q, cmd_u, att, att_q, offboard = [], [], [], [], [], []
    for t, direction, msg in read_tlog(path):
        kind = msg.get_type()
        if direction == DIRECTION_SENT and kind == "SET_ATTITUDE_TARGET":
            cmd_t.append(t)
            cmd_q.append(quat_normalize(np.asarray(msg.q, dtype=float)))
            cmd_u.append(float(msg.thrust))
        elif direction != DIRECTION_SENT and kind == "ATTITUDE":
            att.append((t, msg.time_boot_ms, msg.roll, msg.pitch))
        elif direction != DIRECTION_SENT and kind == "ATTITUDE_QUATERNION":
            roll, pitch, _ = quat_to_euler(np.array([msg.q1, msg.q2, msg.q3, msg.q4]))
            att_q.append((t, msg.time_boot_ms, roll, pitch))
        elif direction != DIRECTION_SENT and kind == "HEARTBEAT" and msg.autopilot in FLYING_MODE:  # not a GCS
            flying = msg.custom_mode == FLYING_MODE[msg.autopilot] and msg.base_mode & 128
            offboard += [t] if flying else []
    a = np.asarray(att or att_q)
    return {
        "cmd_t": np.asarray(cmd_t),
        "cmd_q": np.asarray(cmd_q),
        "cmd_u": np.asarray(cmd_u),
        "att_t": vehicle_to_agent_clock(a[:, 0], a[:, 1]),
        "att_rp": a[:, 2:4],
        "flown": np.asarray([min(offboard), max(offboard)]),
    }


def replay_rms_deg(rec: dict[str, np.ndarray], profile: ResponseProfile) -> tuple[float, float]:
    """RMS roll and pitch errors [deg] of the profile's attitude against the recorded one."""
    lo, hi = rec["flown"]
    start, compare_from = lo, lo + 1.0  # one second of pre-roll fills the profile's delay line
    k0 = int(np.searchsorted(rec["att_t"], start))
    roll0, pitch0 = rec["att_rp"][k0]
    physics = PhysicsParams(
        hover_thrust=profile.true_hover_thrust(profile.default_hover_thrust),
        attitude_lag_s=profile.attitude_lag_s,
        ground_down_m=None,
    )
    state = VehicleState(np.zeros(3), np.zeros(3), quat_from_euler(roll0, pitch0, 0.0))
    ap = Autopilot(physics, ParamStore({"MPC_THR_HOVER": profile.default_hover_thrust}), state, profile=profile)

    def latch(i: int) -> None:
        ap.latch_offboard_setpoint(OffboardSetpoint(rec["cmd_q"][i], rec["cmd_u"][i], None, 7))

    first = max(0, int(np.searchsorted(rec["cmd_t"], start)) - 1)
    latch(first)
    assert ap.change_mode(NavState.OFFBOARD, signal_ok=True)
    assert ap.arm(signal_ok=True) == mavlink2.MAV_RESULT_ACCEPTED
    events = [(t, 1, i) for i, t in enumerate(rec["cmd_t"]) if start < t < hi]
    events += [(t, 0, k) for k, t in enumerate(rec["att_t"]) if compare_from <= t < hi - 0.5]
    errors = []
    for t, kind, index in sorted(events):
        ap.advance_to(t - start)
        if kind == 1:
            latch(index)
        else:
            roll, pitch, _ = quat_to_euler(ap.state.attitude_q)
            errors.append((roll - rec["att_rp"][index][0], pitch - rec["att_rp"][index][1]))
    assert ap.nav == NavState.OFFBOARD and ap.armed  # the stream kept OFFBOARD alive all along
    e = np.degrees(np.asarray(errors))
    assert len(e) > 1000  # ~30 s of attitude at 50-100 Hz
    return float(np.sqrt(np.mean(e[:, 0] ** 2))), float(np.sqrt(np.mean(e[:, 1] ** 2)))


@pytest.mark.parametrize(("path", "profile"), [(TLOG, PX4), (ARDUCOPTER_TLOG, ARDUPILOT)], ids=["px4", "ardupilot"])
def test_profile_predicts_the_recorded_attitude_and_ideal_does_not(path: Path, profile: ResponseProfile) -> None:
    recording = read_recording(need(path))
    roll, pitch = replay_rms_deg(recording, profile)
    ideal_roll, ideal_pitch = replay_rms_deg(recording, IDEAL)
    assert roll < 0.5 and pitch < 0.5, (roll, pitch)
    assert ideal_roll > 2.5 * roll and ideal_pitch > 2.5 * pitch, (ideal_roll, ideal_pitch)


def test_px4_profile_true_hover_thrust_is_below_its_parameter() -> None:
    # recorded: MPC_THR_HOVER reads 0.5, the identified true hover thrust is ~0.49
    assert PX4.true_hover_thrust(0.5) == pytest.approx(0.49, abs=0.005)
    assert IDEAL.true_hover_thrust(0.5) == 0.5
    # identified total lateness (delay + lag) of roll and pitch: 140 ms and 224 ms in two recordings
    assert 0.14 <= PX4.attitude_delay_s + PX4.attitude_lag_s <= 0.224


# ------------------------------------------------------------------------------------------------------ translation


def recorded_velocity(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(agent-clock times (k,), velocities NED (k, 3)) of the recording's LOCAL_POSITION_NED."""
    rows = [(t, m.time_boot_ms, m.vx, m.vy, m.vz) for t, d, m in read_tlog(path)
            if d != DIRECTION_SENT and m.get_type() == "LOCAL_POSITION_NED"]
    a = np.asarray(rows, dtype=float)
    return vehicle_to_agent_clock(a[:, 0], a[:, 1]), a[:, 2:5]


def velocity_prediction_rms(path: Path, profile: ResponseProfile, horizon_s: float = 1.0) -> np.ndarray:
    """RMS per axis [m/s] of the profile's velocity after horizon_s, from the recorded velocity and attitude at
    the start of each window, under the recorded commands, against the recorded velocity at its end."""
    rec = read_recording(path)
    vel_t, vel = recorded_velocity(path)
    lo, hi = rec["flown"]
    errors = []
    for t0 in np.arange(lo + 2.0, hi - horizon_s - 0.5, horizon_s):
        physics = PhysicsParams(
            hover_thrust=profile.true_hover_thrust(profile.default_hover_thrust),
            attitude_lag_s=profile.attitude_lag_s,
            ground_down_m=None,
            drag_per_s=profile.drag_per_s,
        )
        roll, pitch = rec["att_rp"][int(np.searchsorted(rec["att_t"], t0))]
        v0 = np.array([np.interp(t0, vel_t, vel[:, j]) for j in range(3)])
        state = VehicleState(np.zeros(3), v0, quat_from_euler(roll, pitch, 0.0))
        params = ParamStore({"MPC_THR_HOVER": profile.default_hover_thrust})
        ap = Autopilot(physics, params, state, profile=profile)
        i = max(0, int(np.searchsorted(rec["cmd_t"], t0)) - 1)
        ap.latch_offboard_setpoint(OffboardSetpoint(rec["cmd_q"][i], rec["cmd_u"][i], None, 7))
        assert ap.change_mode(NavState.OFFBOARD, signal_ok=True) and ap.arm(signal_ok=True) == 0
        for j in range(i + 1, len(rec["cmd_t"])):
            if rec["cmd_t"][j] >= t0 + horizon_s:
                break
            ap.advance_to(rec["cmd_t"][j] - t0)
            ap.latch_offboard_setpoint(OffboardSetpoint(rec["cmd_q"][j], rec["cmd_u"][j], None, 7))
        ap.advance_to(horizon_s)
        v1 = np.array([np.interp(t0 + horizon_s, vel_t, vel[:, j]) for j in range(3)])
        errors.append(ap.state.velocity_ned_mps - v1)
    e = np.asarray(errors)
    assert len(e) >= 10, len(e)  # at least 10 windows of flight
    return np.sqrt(np.mean(e * e, axis=0))


@pytest.mark.parametrize("path", [TLOG, FIELD_TLOG], ids=["ex2_one", "field5-follower1"])
def test_px4_profile_predicts_the_recorded_velocity_with_sih_drag(path: Path) -> None:
    rms = velocity_prediction_rms(need(path), PX4)
    no_drag = velocity_prediction_rms(path, replace(PX4, drag_per_s=0.0))
    assert np.all(rms < 0.25), rms
    assert np.all(no_drag > 3.0 * rms), (no_drag, rms)


# ------------------------------------------------------------------------------------------------ estimator noise


def consistency_rms(t_s: np.ndarray, p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """RMS per axis of v - dp/dt (central difference over 0.2 s) on a 50 ms grid: the estimator's error only."""
    grid = np.arange(t_s[0] + 0.2, t_s[-1] - 0.2, 0.05)
    out = []
    for axis in range(3):
        dp = (np.interp(grid + 0.1, t_s, p[:, axis]) - np.interp(grid - 0.1, t_s, p[:, axis])) / 0.2
        out.append(np.sqrt(np.mean((np.interp(grid, t_s, v[:, axis]) - dp) ** 2)))
    return np.asarray(out)


def model_consistency_rms(seconds: float = 600.0) -> np.ndarray:
    """consistency_rms of the px4 profile's errors on a still truth, sampled at LOCAL_POSITION_NED's 30 Hz."""
    noise = EstimatorNoise(PX4.estimator_noise, seed=11)
    t = np.arange(0.0, seconds, 1.0 / 30.0)
    samples = [noise.at(x) for x in t]
    return consistency_rms(t, np.array([s[0] for s in samples]), np.array([s[1] for s in samples]))


def test_px4_estimator_noise_matches_the_frozen_vehicle_at_rest() -> None:
    rec = read_for_identification(str(need(STUCK_TLOG)))
    fits = estimator_noise(rec, [(rec.t0 + STUCK_STILL_S[0], rec.t0 + STUCK_STILL_S[1])])
    model = PX4.estimator_noise
    for name, spec in (("pN", model.position_ne), ("pE", model.position_ne), ("pD", model.position_d)):
        fit = fits[name]
        assert spec.std / 1.6 <= fit.std <= spec.std * 1.6, (name, fit.std, spec.std)
        assert fit.acf[0] > 0.9 and min(fit.acf) < 0.0, (name, fit.acf)  # coloured, with a negative lobe by 12 s
        model_acf = spec.autocorrelation(np.array([0.1, 12.0]))
        assert model_acf[0] > 0.9 and model_acf[1] < 0.0, (name, model_acf)


@pytest.mark.parametrize("path", [TLOG, FIELD_TLOG], ids=["ex2_one", "field5-follower1"])
def test_px4_estimator_noise_matches_the_recorded_flight(path: Path) -> None:
    rec = read_for_identification(str(need(path)))
    recorded = []
    for lo, hi in rec.flown:
        m = (rec.pos_t >= lo) & (rec.pos_t < hi)
        recorded.append(consistency_rms(rec.pos_t[m], rec.pos_ned[m], rec.vel_ned[m]))
    flown = np.asarray(recorded).mean(axis=0)
    model = model_consistency_rms()
    assert np.all(model / 2.0 <= flown) and np.all(flown <= model * 2.0), (flown, model)


@pytest.mark.parametrize("path", [TLOG, FIELD_TLOG], ids=["ex2_one", "field5-follower1"])
def test_px4_velocity_noise_has_the_recorded_white_part(path: Path) -> None:
    # the second difference of consecutive velocities at 30 Hz / sqrt(6): the white part, which the slow
    # spectra do not give. Mean over the axes within a factor 1.6 (the axes spread 0.003-0.011 m/s recorded)
    rec = read_for_identification(str(need(path)))
    recorded = float(np.mean(velocity_white_std(rec, rec.flown)))
    noise = EstimatorNoise(PX4.estimator_noise, seed=2)
    v = np.array([noise.at(t)[1] for t in np.arange(0.0, 120.0, 1.0 / 30.0)])
    d2 = v[2:] - 2.0 * v[1:-1] + v[:-2]
    model = float(np.mean(np.sqrt(np.mean(d2 * d2, axis=0) / 6.0)))
    assert model / 1.6 <= recorded <= model * 1.6, (recorded, model)


def test_the_px4_noise_model_is_coloured_and_ideal_has_none() -> None:
    # needs no recording: the model's own shape (the recorded figures are in the tests above)
    assert IDEAL.estimator_noise is None
    spec: NoiseSpectrum = PX4.estimator_noise.position_ne
    assert float(spec.autocorrelation(np.array(1.0))) > 0.9  # 1 s apart, still nearly the same error
    assert 0.1 < float(np.mean(model_consistency_rms(120.0))) < 0.4
