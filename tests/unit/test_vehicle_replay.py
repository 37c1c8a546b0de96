"""Replay of real PX4 SIH and ArduCopter SITL flights through the simulated vehicle's response profiles
(sim.vehicle.profiles).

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
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.autopilot import Autopilot, OffboardSetpoint
from sim.vehicle.modes import NavState
from sim.vehicle.params import ParamStore
from sim.vehicle.physics import PhysicsParams, VehicleState, quat_from_euler, quat_normalize, quat_to_euler
from sim.vehicle.profiles import ARDUPILOT, IDEAL, PX4, ResponseProfile

DATA = Path("/work/shared/data/autopilot-sitl")
TLOG = DATA / "px4-sih-ex2_one.tlog"
ARDUCOPTER_TLOG = DATA / "arducopter-ex2_one.tlog"
DIRECTION_SENT = 1  # the low two bits of a .tlog stamp: 1 = sent by the agent, 0 = received from the vehicle
PX4_OFFBOARD = 6 << 16
ARDUCOPTER_GUIDED_NOGPS = 20
# HEARTBEAT autopilot -> the custom_mode of flying on attitude setpoints
FLYING_MODE = {mavlink2.MAV_AUTOPILOT_PX4: PX4_OFFBOARD, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUCOPTER_GUIDED_NOGPS}

pytestmark = pytest.mark.skipif(not TLOG.exists(), reason=f"recorded autopilot flights not available ({DATA})")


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
    if not path.exists():
        pytest.skip(f"recorded flight not available ({path})")
    recording = read_recording(path)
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
