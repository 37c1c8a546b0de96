"""A velocity consistent with the position the autopilot reports (pure math: time is an argument).

A real autopilot's estimator reports position and velocity that disagree: on PX4 SIH the position (which the
EKF pulls toward its GPS) minus the integral of the reported velocity wanders by 1-1.8 m over 40 s, i.e. the
velocity is off by 0.05-0.25 m/s for seconds at a time (measured over 10 s windows of a real flight). The
paper's sliding variable s = e_v + lambda e_p (16b) is zero when e_p = -e_v / lambda, so a velocity off by b
leaves the follower b / lambda off its slot in position, which is what is measured and flown to: 0.2-0.5 m on
real PX4, with no such error on a simulated vehicle whose velocity is the derivative of its position.

So the bridge hands the follower the reported velocity less a bias b^ estimated so that the velocity
integrates to the reported position: per axis, a complementary filter (a second-order loop of bandwidth omega,
damping 1) on the position,

    p^' = (v_reported - b^) + 2 omega (p_reported - p^),      b^' = -omega^2 (p_reported - p^),

whose velocity v_reported - b^ keeps the estimator's low noise at high frequency and follows the position's
derivative below omega. On a vehicle whose velocity is consistent (the project's simulated one) b^ stays ~0.
The position handed over is the reported one, unchanged.
"""

from __future__ import annotations

import math

import numpy as np

BANDWIDTH_RAD_S = 3.0
"""omega: the bias is followed within ~0.5 s (the inconsistency changes over seconds: measured on PX4 SIH, 5 s
windows after the filter: 0.02-0.11 m/s at 1 rad/s, 0.002-0.04 m/s at 3 rad/s, with no more velocity noise)."""

MAX_GAP_S = 0.5
"""A gap between samples longer than this (a lost link, a reboot) restarts the filter from the sample."""

MAX_BIAS_MPS = 2.0
"""|b^| per axis is bounded: beyond it the estimator is not biased but failing, and the link's health says so."""


class VelocityConsistency:
    """The complementary filter of the module docstring, one per link; ``update`` at every position sample."""

    def __init__(self, bandwidth_rad_s: float = BANDWIDTH_RAD_S) -> None:
        if not (math.isfinite(bandwidth_rad_s) and bandwidth_rad_s > 0.0):
            raise ValueError(f"bandwidth must be > 0 rad/s, got {bandwidth_rad_s!r}")
        self.bandwidth_rad_s = bandwidth_rad_s
        self.bias = np.zeros(3)
        """b^ (3,), the reported velocity's estimated bias [m/s], in the frame it is given in."""
        self._position: np.ndarray | None = None  # p^
        self._velocity: np.ndarray | None = None  # the last reported velocity
        self._stamp_s: float | None = None

    def reset(self) -> None:
        """Forget everything (the vehicle was lost): the next sample starts the filter afresh."""
        self.bias = np.zeros(3)
        self._position = self._velocity = None
        self._stamp_s = None

    def update(self, stamp_s: float, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Take a sample taken at ``stamp_s`` (the vehicle's clock); returns the corrected velocity (3,)."""
        position = np.asarray(position, dtype=float)
        velocity = np.asarray(velocity, dtype=float)
        gap = None if self._stamp_s is None else stamp_s - self._stamp_s
        if self._position is None or gap is None or not 0.0 < gap <= MAX_GAP_S:
            if gap is not None and gap == 0.0 and self._position is not None:
                return velocity - self.bias  # the same sample again: nothing new to learn
            self._position, self._stamp_s, self._velocity = position.copy(), stamp_s, velocity.copy()
            if gap is not None and gap > MAX_GAP_S:
                self.bias = np.zeros(3)
            return velocity - self.bias
        omega = self.bandwidth_rad_s
        # p^ carried to this sample with the mean of the two reported velocities (exact at constant acceleration:
        # the last one alone would read the curvature of a turn as a bias, v' dt / 2).
        assert self._velocity is not None
        predicted = self._position + gap * (0.5 * (self._velocity + velocity) - self.bias)
        innovation = position - predicted  # p - p^
        self._position = predicted + gap * 2.0 * omega * innovation
        self.bias = np.clip(self.bias - gap * omega * omega * innovation, -MAX_BIAS_MPS, MAX_BIAS_MPS)
        self._stamp_s, self._velocity = stamp_s, velocity.copy()
        return velocity - self.bias


__all__ = ["BANDWIDTH_RAD_S", "VelocityConsistency"]
