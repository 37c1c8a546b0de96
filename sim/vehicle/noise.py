"""The autopilot estimator's errors on what it reports: correlated (coloured) noise, not white.

An EKF's output error is the response of its filter to sensor noise, so it is low-pass: on PX4 SIH at rest the
reported position wanders by ~0.2-0.3 m with a period of several seconds, the velocity by ~0.15-0.26 m/s
(``python -m bench.identify_vehicle --rest``). Each channel (N, E, D position; N, E, D velocity; roll, pitch, yaw) is
modelled as an independent second-order Gauss-Markov process, white noise through a damped oscillator::

    e'' + 2 zeta omega e' + omega^2 e = q w(t)         w: unit white noise, omega = 2 pi / period_s
    var(e) = std^2 (stationary), so q^2 = 4 zeta omega^3 std^2

whose autocorrelation is ``exp(-zeta omega tau) (cos(omega_d tau) + zeta / sqrt(1 - zeta^2) sin(omega_d tau))``
with ``omega_d = omega sqrt(1 - zeta^2)``: it falls below zero around a quarter of a period, as the recorded one
does. On top, the velocity carries a small white part (``velocity_white``, one independent draw per 10 ms
step: what the recorded velocity's second differences at 30 Hz show, 0.003-0.011 m/s). The process is advanced
exactly on a fixed grid of ``STEP_S`` (transition ``Phi = expm(A h)``, process
covariance ``P - Phi P Phi^T`` with the stationary covariance ``P = diag(std^2, omega^2 std^2)``) from a seeded
generator, so the noise at a time depends only on the seed and that time (lockstep runs are reproducible).
Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STEP_S = 0.01
"""Grid of the noise processes [s]: finer than the fastest stream (ATTITUDE at 100 Hz)."""


@dataclass(frozen=True)
class NoiseSpectrum:
    """One channel's error process."""

    std: float
    """Stationary standard deviation (m, m/s or rad); 0: no noise on the channel."""
    period_s: float
    """Natural period 2 pi / omega [s]."""
    damping: float
    """Damping ratio zeta in (0, 1]; 1 is the critically damped limit (no negative lobe)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.std) and 0.0 <= self.std <= 100.0):
            raise ValueError(f"std must be in [0, 100], got {self.std!r}")
        if not (math.isfinite(self.period_s) and 0.02 <= self.period_s <= 1000.0):
            raise ValueError(f"period_s must be in [0.02, 1000], got {self.period_s!r}")
        if not (math.isfinite(self.damping) and 0.01 <= self.damping <= 1.0):
            raise ValueError(f"damping must be in [0.01, 1], got {self.damping!r}")

    def autocorrelation(self, lag_s: np.ndarray) -> np.ndarray:
        """The process's autocorrelation at the lags (s), shape of lag_s."""
        omega = 2.0 * math.pi / self.period_s
        zeta = min(self.damping, 0.999)  # the critically damped limit, without dividing by zero
        omega_d = omega * math.sqrt(1.0 - zeta * zeta)
        tau = np.abs(np.asarray(lag_s, dtype=float))
        return np.exp(-zeta * omega * tau) * (
            np.cos(omega_d * tau) + zeta / math.sqrt(1.0 - zeta * zeta) * np.sin(omega_d * tau)
        )


@dataclass(frozen=True)
class EstimatorNoiseModel:
    """The error processes of the reported position, velocity and attitude."""

    position_ne: NoiseSpectrum
    """North and east position [m] (two independent channels)."""
    position_d: NoiseSpectrum
    """Down position [m]."""
    velocity_ne: NoiseSpectrum
    """North and east velocity [m/s]."""
    velocity_d: NoiseSpectrum
    """Down velocity [m/s]."""
    attitude_rp: NoiseSpectrum
    """Roll and pitch [rad]."""
    attitude_yaw: NoiseSpectrum
    """Yaw [rad]."""
    velocity_white: float = 0.0
    """Std of the white part of the velocity error [m/s], N, E and D alike (a new draw every ``STEP_S``)."""
    attitude_rp_fast: NoiseSpectrum | None = None
    """A fast part of the roll and pitch error [rad], added to ``attitude_rp`` (an EKF's tilt estimate also
    follows its accelerometer's and gyro's noise within a second, which the vehicle then flies); None: none."""

    velocity_fast: NoiseSpectrum | None = None
    """A fast part of the velocity error [m/s], N, E and D alike, added to ``velocity_ne`` / ``velocity_d`` (the
    EKF's velocity answers its accelerometer's noise within a second, which the slow spectra leave out); None:
    none."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.velocity_white) and 0.0 <= self.velocity_white <= 100.0):
            raise ValueError(f"velocity_white must be in [0, 100], got {self.velocity_white!r}")

    def channels(self) -> tuple[NoiseSpectrum, ...]:
        """The nine channels in the order of ``EstimatorNoise.at``: p N E D, v N E D, roll, pitch, yaw."""
        p, pd, v, vd, rp, yaw = (
            self.position_ne, self.position_d, self.velocity_ne, self.velocity_d, self.attitude_rp, self.attitude_yaw
        )
        return (p, p, pd, v, v, vd, rp, rp, yaw)

    def scaled(self, factor: float) -> EstimatorNoiseModel:
        """Every std times ``factor`` (the spectra's shapes kept): ``--estimator-noise-scale``."""
        if not (math.isfinite(factor) and 0.0 <= factor <= 100.0):
            raise ValueError(f"noise scale must be in [0, 100], got {factor!r}")

        def scale(spec: NoiseSpectrum) -> NoiseSpectrum:
            return NoiseSpectrum(spec.std * factor, spec.period_s, spec.damping)

        return EstimatorNoiseModel(*(scale(s) for s in (
            self.position_ne, self.position_d, self.velocity_ne, self.velocity_d, self.attitude_rp,
            self.attitude_yaw)), velocity_white=self.velocity_white * factor,
            attitude_rp_fast=None if self.attitude_rp_fast is None else scale(self.attitude_rp_fast),
            velocity_fast=None if self.velocity_fast is None else scale(self.velocity_fast))


def _expm2(a: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix: scaling and squaring of a 16-term Taylor series."""
    norm = float(np.max(np.sum(np.abs(a), axis=1)))
    squarings = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    m = a / (2.0**squarings)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 17):
        term = term @ m / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def discretize(spec: NoiseSpectrum, step_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Phi, L, P) of one channel over step_s: x' = Phi x + L w with w ~ N(0, I); P the stationary covariance.

    x = [e, e'] (2,); Phi, L, P (2, 2); L is a square root of the process covariance P - Phi P Phi^T.
    """
    omega = 2.0 * math.pi / spec.period_s
    a = np.array([[0.0, 1.0], [-omega * omega, -2.0 * spec.damping * omega]])
    phi = _expm2(a * step_s)
    p = np.diag([spec.std**2, (omega * spec.std) ** 2])
    q = p - phi @ p @ phi.T
    q = 0.5 * (q + q.T)
    eigval, eigvec = np.linalg.eigh(q)
    sqrt_q = eigvec @ np.diag(np.sqrt(np.clip(eigval, 0.0, None)))  # PSD square root (rounding can go < 0)
    return phi, sqrt_q, p


class EstimatorNoise:
    """The nine error processes of one vehicle, advanced on the ``STEP_S`` grid from a seeded generator.

    ``at(t_s)`` returns the errors at the grid point at or before t_s; times must not go back (an earlier time
    returns the current values). Stateful, but the values depend only on (model, seed, t).
    """

    def __init__(self, model: EstimatorNoiseModel, seed: int, step_s: float = STEP_S) -> None:
        self.model = model
        self.step_s = step_s
        self._rng = np.random.default_rng([seed, 0x45_4B_46])  # a stream of its own ("EKF")
        parts = [discretize(spec, step_s) for spec in model.channels()]
        self._phi = np.stack([p[0] for p in parts])  # (9, 2, 2)
        self._sqrt_q = np.stack([p[1] for p in parts])
        # start in the stationary distribution: a run's first samples are as noisy as its last
        stationary = np.stack([np.sqrt(np.diag(p[2])) for p in parts])  # (9, 2), independent e and e'
        self._x = stationary * self._rng.standard_normal((len(parts), 2))
        self._white = np.zeros(3)
        self._k = 0
        # The fast parts, each from a stream of its own: the nine channels above stay what they were.
        self._fast = _FastPart.of(model.attitude_rp_fast, 2, [seed, 0x46_41_53_54], step_s)  # "FAST"
        self._velocity_fast = _FastPart.of(model.velocity_fast, 3, [seed, 0x56_46_53_54], step_s)  # "VFST"

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position (3,) [m], velocity (3,) [m/s], roll/pitch/yaw (3,) [rad]) errors at t_s."""
        k = math.floor(t_s / self.step_s + 1e-9)
        while self._k < k:
            w = self._rng.standard_normal(self._x.shape)
            self._x = np.einsum("cij,cj->ci", self._phi, self._x) + np.einsum("cij,cj->ci", self._sqrt_q, w)
            if self.model.velocity_white > 0.0:
                self._white = self._rng.normal(0.0, self.model.velocity_white, 3)
            for part in (self._fast, self._velocity_fast):
                if part is not None:
                    part.step()
            self._k += 1
        e = self._x[:, 0]
        attitude = e[6:9].copy()
        if self._fast is not None:
            attitude[:2] += self._fast.errors()
        velocity = e[3:6] + self._white
        if self._velocity_fast is not None:
            velocity = velocity + self._velocity_fast.errors()
        return e[0:3].copy(), velocity, attitude


class _FastPart:
    """``count`` independent channels of one spectrum, from a generator of their own."""

    def __init__(self, spec: NoiseSpectrum, count: int, seed: list[int], step_s: float) -> None:
        self._rng = np.random.default_rng(seed)
        self._phi, self._sqrt_q, p = discretize(spec, step_s)
        self._x = np.sqrt(np.diag(p)) * self._rng.standard_normal((count, 2))  # stationary from the start

    @classmethod
    def of(cls, spec: NoiseSpectrum | None, count: int, seed: list[int], step_s: float) -> _FastPart | None:
        """The part, or None where there is no spectrum (or a zero one)."""
        return None if spec is None or spec.std <= 0.0 else cls(spec, count, seed, step_s)

    def step(self) -> None:
        """Advance one grid step."""
        self._x = self._x @ self._phi.T + self._rng.standard_normal(self._x.shape) @ self._sqrt_q.T

    def errors(self) -> np.ndarray:
        """The channels' current errors (count,)."""
        return self._x[:, 0].copy()
