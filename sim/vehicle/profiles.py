"""Response profiles of the simulated vehicle: how far its flight differs from the ideal a controller assumes.

A controller that assumes the commanded attitude is the attitude and that MPC_THR_HOVER is the true hover
thrust tracks the project's ideal vehicle to millimetres and real autopilots to decimetres. The profiles make
the simulated vehicle as demanding as the real ones, with figures identified from recordings of real SITL
autopilots flying this project's agents (``python -m bench.identify_vehicle PATH.tlog`` prints them):

* ``ideal``: the commanded attitude is applied at once, and the true hover thrust is MPC_THR_HOVER (the
  physics follow the parameter when it is set). This is the vehicle's historical behaviour, exactly.
* ``px4``: PX4 SIH (x quad). The offboard setpoint takes effect ``attitude_delay_s`` late, then the attitude
  follows it as a first-order lag of time constant ``attitude_lag_s`` (``sim.vehicle.physics``: along the
  geodesic); the true hover thrust is ``hover_thrust_ratio`` times the initial MPC_THR_HOVER and does not
  change when the parameter is set (a parameter does not change a vehicle's mass). SIH's linear drag
  (SIH_KDV / SIH_MASS, ``drag_per_s``) and fake ground (``fake_ground``); the EKF's coloured errors on the
  reported position and velocity, and on the attitude the controller believes (``estimator_noise``,
  ``sim.vehicle.noise``).
* ``ardupilot``: ArduCopter SITL (quad), speaking as ArduCopter (``dialect``: ``sim.vehicle.ardupilot``), in
  GUIDED_NOGPS with GUID_OPTIONS 8 (thrust, not climb rate): its identified delay and lag; the offboard thrust
  boosted by the *actual* tilt (ATC_ANGLE_BOOST, ``AC_AttitudeControl_Multi::get_throttle_boosted``); the
  true hover thrust below the parameter (MOT_THST_HOVER 0.39 against ~0.36), and hover-thrust learning
  (MOT_HOVER_LEARN, ``Copter::update_throttle_hover``) moving MPC_THR_HOVER, which stands for MOT_THST_HOVER
  here, toward the throttle flown in level hover; the EKF altitude rising on the ground as the thrust unloads it
  (``ground_unload_m``).

Pure values and functions only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from sim.vehicle.noise import EstimatorNoiseModel, NoiseSpectrum
from sim.vehicle.physics import VehicleState, body_z_axis_ned, quat_to_euler

FAST_TILT_DEG = 1.0
"""Std of the px4 profile's fast roll / pitch estimate error [deg] (a 1 s process)."""
HOVER_LEARN_TC_S = 10.0  # AP_MOTORS_THST_HOVER_TC: time constant of ArduPilot's hover-throttle learner
HOVER_LEARN_RANGE = (0.125, 0.6875)  # AP_MOTORS_THST_HOVER_MIN / _MAX
HOVER_LEARN_MAX_SPEED_MPS = 0.6  # learns only while the vertical speed is below 60 cm/s ...
HOVER_LEARN_MAX_TILT_RAD = math.radians(5.0)  # ... and roll and pitch are within 5 deg


class Dialect(StrEnum):
    """The autopilot a simulated vehicle speaks as: the words of ``agents.kinds.Autopilot``, which the vehicle
    cannot import (it imports no ``agents``); equal as strings, and a test keeps the two the same."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"


@dataclass(frozen=True)
class ResponseProfile:
    """How the vehicle responds to its setpoints."""

    name: str
    """Profile name (``--profile``)."""
    attitude_delay_s: float
    """Pure delay between a SET_ATTITUDE_TARGET's arrival and the moment its attitude acts [s]."""
    attitude_lag_s: float
    """Time constant of the first-order attitude response after the delay [s]; 0: applied at once."""
    hover_thrust_ratio: float | None
    """True hover thrust / initial MPC_THR_HOVER, fixed for the run; None: the truth is MPC_THR_HOVER at all
    times (it follows PARAM_SET)."""
    default_hover_thrust: float = 0.5
    """MPC_THR_HOVER at boot when ``--hover-thrust`` is not given (PX4: 0.5; ArduCopter's MOT_THST_HOVER: 0.39)."""
    angle_boost: bool = False
    """Offboard thrust divided by the actual cos(tilt) (ArduPilot ATC_ANGLE_BOOST)."""
    hover_learning: bool = False
    """MPC_THR_HOVER learns the throttle flown in level hover (ArduPilot MOT_HOVER_LEARN = 2)."""
    drag_per_s: float = 0.0
    """Linear drag per unit mass [1/s] (PX4 SIH: SIH_KDV / SIH_MASS); ``--drag-per-s`` overrides it."""
    fake_ground: bool = False
    """PX4 SIH's ground: attitude frozen and body rates zero while resting on it (``sim.vehicle.physics``)."""
    estimator_noise: EstimatorNoiseModel | None = None
    """The estimator's error processes (``sim.vehicle.noise``); None: what is reported is the truth (plus the
    white ``--noise-std``, if given)."""
    dialect: Dialect = Dialect.PX4
    """What the vehicle speaks: ``px4`` (PX4's modes, parameters and streams) or ``ardupilot`` (ArduCopter's)."""
    thrust_delay_s: float | None = None
    """Pure delay of the setpoint's thrust [s]; None: the attitude's (the whole setpoint acts at once)."""
    ground_unload_m: float = 0.0
    """On the ground, the reported altitude rises by up to this much as the vertical thrust approaches the weight
    (ArduCopter SITL: +0.05 to +0.12 m before lift-off)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.attitude_delay_s) and self.attitude_delay_s >= 0.0):
            raise ValueError(f"attitude_delay_s must be >= 0, got {self.attitude_delay_s!r}")
        if not (math.isfinite(self.attitude_lag_s) and self.attitude_lag_s >= 0.0):
            raise ValueError(f"attitude_lag_s must be >= 0, got {self.attitude_lag_s!r}")
        thrust_delay = self.thrust_delay_s
        if thrust_delay is not None and not (math.isfinite(thrust_delay) and thrust_delay >= 0.0):
            raise ValueError(f"thrust_delay_s must be >= 0 or None, got {thrust_delay!r}")
        ratio = self.hover_thrust_ratio
        if ratio is not None and not (math.isfinite(ratio) and ratio > 0.0):
            raise ValueError(f"hover_thrust_ratio must be > 0 or None, got {ratio!r}")
        if not (math.isfinite(self.drag_per_s) and 0.0 <= self.drag_per_s <= 100.0):
            raise ValueError(f"drag_per_s must be in [0, 100], got {self.drag_per_s!r}")
        if self.dialect not in tuple(Dialect):
            raise ValueError(f"dialect must be 'px4' or 'ardupilot', got {self.dialect!r}")
        if not (math.isfinite(self.ground_unload_m) and 0.0 <= self.ground_unload_m <= 1.0):
            raise ValueError(f"ground_unload_m must be in [0, 1], got {self.ground_unload_m!r}")

    @property
    def setpoint_thrust_delay_s(self) -> float:
        """The thrust's delay in effect: its own, else the attitude's."""
        return self.attitude_delay_s if self.thrust_delay_s is None else self.thrust_delay_s

    def true_hover_thrust(self, mpc_thr_hover: float) -> float:
        """The physics' hover thrust for an initial MPC_THR_HOVER, clipped to (0, 1]."""
        if self.hover_thrust_ratio is None:
            return mpc_thr_hover
        return min(1.0, mpc_thr_hover * self.hover_thrust_ratio)


IDEAL = ResponseProfile("ideal", attitude_delay_s=0.0, attitude_lag_s=0.0, hover_thrust_ratio=None)

PX4 = ResponseProfile(
    "px4",
    # PX4 SIH's roll and pitch, one delay and lag for both (bench/identify_vehicle.py on two recordings, 96 s
    # of OFFBOARD flight): 72 ms + 68 ms (ex2_one), 106 ms + 118 ms (ex2 follower 1, noisier); the replay of
    # both through this profile is within 0.38 / 0.31 deg and 0.72 / 1.40 deg RMS (roll / pitch), against
    # 1.28 / 1.47 and 1.72 / 3.38 deg for the ideal response. Yaw is barely excited there and not fitted: it
    # gets the same response (the lag acts on the whole rotation).
    attitude_delay_s=0.08,
    attitude_lag_s=0.08,
    # true hover ~0.49 against MPC_THR_HOVER 0.5: least squares with a linear drag term 0.492-0.500, and the
    # open-loop hover at u = 0.5 climbing steadily at 0.19 m/s against that drag gives 0.491
    hover_thrust_ratio=0.98,
    # SIH_KDV 1.0 N/(m/s) on SIH_MASS 1 kg; identified (bench/identify_vehicle.py) as 1.04 / 1.04 (N / E) and
    # 0.93 (D) 1/s on px4-sih-field5-follower1, 1.01 / 0.95 and 0.69 on px4-sih-ex2_one, 0.92 / 1.04 and 0.92 on
    # px4-sih-ex2-follower1
    drag_per_s=1.0,
    fake_ground=True,
    # PX4's EKF output error (bench/identify_vehicle.py --rest 10:66 on px4-sih-field5-follower3-stuck: 56 s
    # frozen on SIH's ground, so every change reported is error): position N / E / D std 0.21 / 0.18 / 0.28 m,
    # autocorrelation below zero after 6-10 s (second-order spectra of period 16-25 s, damping 0.2-0.6);
    # velocity 0.26 / 0.26 / 0.15 m/s there; in flight its v - dp/dt (error only) is 0.13-0.18 / 0.24-0.37 /
    # 0.14-0.19 m/s (N / E / D) on three recordings, which the horizontal std 0.2 m/s gives (0.18 / 0.22); attitude
    # roll / pitch 1.0 / 0.9 deg, yaw 1.7 deg. The attitude error is what the controller believes wrongly: the
    # vehicle flies the command turned by it, and reports the command's response (see Autopilot)
    estimator_noise=EstimatorNoiseModel(
        position_ne=NoiseSpectrum(0.20, 18.0, 0.4),
        position_d=NoiseSpectrum(0.28, 25.0, 0.2),
        velocity_ne=NoiseSpectrum(0.20, 18.0, 0.35),
        velocity_d=NoiseSpectrum(0.15, 18.0, 0.55),
        attitude_rp=NoiseSpectrum(math.radians(0.95), 20.0, 0.35),
        attitude_yaw=NoiseSpectrum(math.radians(1.7), 20.0, 0.4),
        # the recorded velocity's second differences at 30 Hz, / sqrt(6): 0.006 / 0.011 / 0.008 m/s at rest,
        # 0.003 / 0.011 / 0.009 in flight (px4-sih-field5-follower1), where the spectra above give ~0.0003
        velocity_white=0.008,
        # SIH's tilt estimate also follows its accelerometer and gyro noise (0.5-1.7 m/s^2, 0.03-0.14 rad/s per
        # sample) within a second; flown, it is what makes real PX4's setpoints change 3-4 times more per MPC
        # period than without it (bench.sitl_tracking: 0.7-0.85 N and 2.5-2.8 deg of roll per 0.2 s)
        attitude_rp_fast=NoiseSpectrum(math.radians(FAST_TILT_DEG), 1.0, 0.5),
        # and its velocity answers the accelerometer's noise within a second: on SIH's ground (the stuck
        # recording, 56 s still) the velocity's part faster than a 0.25 / 0.5 / 1 s moving mean is 0.007 / 0.011
        # / 0.017 (N), 0.013 / 0.020 / 0.030 (E), 0.009 / 0.015 / 0.023 m/s (D), where the white part alone gives
        # 0.008 at each; this spectrum with it gives 0.009 / 0.015 / 0.023 (fitted on D, N and E taken alike).
        # Without it real PX4's thrust setpoints changed 3.4-4.5 times more per MPC period than the profile's
        velocity_fast=NoiseSpectrum(0.037, 1.0, 1.0),
    ),
)

ARDUPILOT = ResponseProfile(
    "ardupilot",
    # ArduCopter SITL's roll and pitch (bench/identify_vehicle.py, one recording, 34 s of GUIDED_NOGPS):
    # one delay and lag for both 78 ms + 136 ms (per axis 80 + 132, 78 + 138)
    attitude_delay_s=0.08,
    attitude_lag_s=0.135,
    # its thrust acts at once: the vertical acceleration fits the thrust sent 0.00 s before best (residual
    # 0.029 m/s^2, 0.035 at 20 ms either way; bench.identify_vehicle on a GUIDED_NOGPS flight of field_ardupilot_one)
    thrust_delay_s=0.0,
    # MOT_THST_HOVER 0.39 at boot; true hover 0.367 identified (boosted thrust, with or without a drag term
    # 0.367-0.368), where ArduCopter's own learner was heading (0.368)
    hover_thrust_ratio=0.367 / 0.39,
    default_hover_thrust=0.39,
    angle_boost=True,
    hover_learning=True,
    # ArduCopter SITL's quad drags too: 0.30-0.33 1/s horizontally (bench.identify_vehicle on arducopter-ex2_one;
    # 0.08 vertically): one coefficient, the horizontal one, as the field template's model has
    drag_per_s=0.3,
    dialect=Dialect.ARDUPILOT,
    # arducopter-ex2_one: armed at MOT_THST_HOVER on the ground, the EKF altitude rose to +0.12 m before
    # lift-off; arducopter-field1-liftoff-breach: +0.10-0.11 m at 0.95 of the weight. Its EKF is otherwise
    # nearly noiseless (v - dp/dt 0.01-0.03 m/s in flight): no estimator noise
    ground_unload_m=0.12,
)

PROFILES: dict[str, ResponseProfile] = {profile.name: profile for profile in (IDEAL, PX4, ARDUPILOT)}
"""Profiles by name, as ``--profile`` selects them."""


def ground_unload_height_m(profile: ResponseProfile, vertical_thrust_ratio: float) -> float:
    """How far the reported altitude rises on the ground: ``ground_unload_m`` times the vertical thrust / weight
    (clipped to [0, 1]): the ground stops pushing as the thrust takes the weight."""
    return profile.ground_unload_m * min(1.0, max(0.0, vertical_thrust_ratio))


def angle_boost_factor(attitude_q: np.ndarray) -> float:
    """ArduPilot's thrust boost for the actual attitude: 1 / cos(tilt), cos(tilt) limited to [0.1, 1], faded out
    beyond ~84 deg of tilt (inverted_factor = 10 cos(tilt), limited to [0, 1])."""
    cos_tilt = float(body_z_axis_ned(attitude_q)[2])  # body down axis . NED down = cos(roll) cos(pitch)
    inverted_factor = min(1.0, max(0.0, 10.0 * cos_tilt))
    return inverted_factor / min(1.0, max(0.1, cos_tilt))


def hover_learning_applies(state: VehicleState) -> bool:
    """ArduCopter learns only in a level, slow hover: |v_down| < 0.6 m/s, |roll| and |pitch| < 5 deg."""
    if abs(float(state.velocity_ned_mps[2])) >= HOVER_LEARN_MAX_SPEED_MPS:
        return False
    roll, pitch, _ = quat_to_euler(state.attitude_q)
    return abs(roll) < HOVER_LEARN_MAX_TILT_RAD and abs(pitch) < HOVER_LEARN_MAX_TILT_RAD


def learned_hover_thrust(hover: float, throttle: float, dt_s: float) -> float:
    """One step of ArduPilot's learner: hover += dt / (dt + TC) (throttle - hover), within its range."""
    hover += dt_s / (dt_s + HOVER_LEARN_TC_S) * (throttle - hover)
    return min(HOVER_LEARN_RANGE[1], max(HOVER_LEARN_RANGE[0], hover))
