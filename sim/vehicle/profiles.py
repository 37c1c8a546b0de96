"""Response profiles of the simulated vehicle: how far its flight differs from the ideal a controller assumes.

A controller that assumes the commanded attitude is the attitude and that MPC_THR_HOVER is the true hover
thrust tracks the project's ideal vehicle to millimetres and real autopilots to decimetres. The profiles make
the simulated vehicle as demanding as the real ones, with figures identified from recordings of real SITL
autopilots flying this project's agents (``python bench/identify_vehicle.py PATH.tlog`` prints them):

* ``ideal``: the commanded attitude is applied at once, and the true hover thrust is MPC_THR_HOVER (the
  physics follow the parameter when it is set). This is the vehicle's historical behaviour, exactly.
* ``px4``: PX4 SIH (x quad). The offboard setpoint takes effect ``attitude_delay_s`` late, then the attitude
  follows it as a first-order lag of time constant ``attitude_lag_s`` (``sim.vehicle.physics``: along the
  geodesic); the true hover thrust is ``hover_thrust_ratio`` times the initial MPC_THR_HOVER and does not
  change when the parameter is set (a parameter does not change a vehicle's mass).

Pure values only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ResponseProfile:
    """How the vehicle responds to its setpoints."""

    name: str
    """Profile name (``--profile``)."""
    attitude_delay_s: float
    """Pure delay between a SET_ATTITUDE_TARGET's arrival and the moment it acts (whole setpoint) [s]."""
    attitude_lag_s: float
    """Time constant of the first-order attitude response after the delay [s]; 0: applied at once."""
    hover_thrust_ratio: float | None
    """True hover thrust / initial MPC_THR_HOVER, fixed for the run; None: the truth is MPC_THR_HOVER at all
    times (it follows PARAM_SET)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.attitude_delay_s) and self.attitude_delay_s >= 0.0):
            raise ValueError(f"attitude_delay_s must be >= 0, got {self.attitude_delay_s!r}")
        if not (math.isfinite(self.attitude_lag_s) and self.attitude_lag_s >= 0.0):
            raise ValueError(f"attitude_lag_s must be >= 0, got {self.attitude_lag_s!r}")
        ratio = self.hover_thrust_ratio
        if ratio is not None and not (math.isfinite(ratio) and ratio > 0.0):
            raise ValueError(f"hover_thrust_ratio must be > 0 or None, got {ratio!r}")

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
)

PROFILES: dict[str, ResponseProfile] = {profile.name: profile for profile in (IDEAL, PX4)}
"""Profiles by name, as ``--profile`` selects them."""
