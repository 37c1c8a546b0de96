"""The estimator's coloured errors (sim.vehicle.noise) against their own stated statistics.

Reference: the stationary second-order Gauss-Markov process e'' + 2 zeta omega e' + omega^2 e = q w, whose
variance is q^2 / (4 zeta omega^3) and whose autocorrelation is exp(-zeta omega tau) (cos(omega_d tau) +
zeta / sqrt(1 - zeta^2) sin(omega_d tau)) (any text on linear stochastic systems, e.g. Gelb, Applied Optimal
Estimation, ch. 3). Tolerances: the discretisation is exact (the covariance identity holds to rounding, 1e-12);
the sample statistics of a 600 s record of a process whose correlation time is ~1 s carry ~600 independent
samples: a std error of ~3 % on the standard deviation (bound 10 %) and ~0.04 on an autocorrelation (bound 0.12).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.vehicle.noise import STEP_S, EstimatorNoise, EstimatorNoiseModel, NoiseSpectrum, discretize
from sim.vehicle.profiles import PX4

SPEC = NoiseSpectrum(0.2, 2.0, 0.3)


def uniform(spec: NoiseSpectrum) -> EstimatorNoiseModel:
    return EstimatorNoiseModel(spec, spec, spec, spec, spec, spec)


def test_the_discrete_process_keeps_the_stationary_covariance_exactly() -> None:
    phi, sqrt_q, p = discretize(SPEC, STEP_S)
    np.testing.assert_allclose(phi @ p @ phi.T + sqrt_q @ sqrt_q.T, p, atol=1e-12)
    assert p[0, 0] == pytest.approx(SPEC.std**2)


def test_the_sampled_noise_has_its_std_and_autocorrelation() -> None:
    noise = EstimatorNoise(uniform(SPEC), seed=7)
    samples = np.array([noise.at(k * STEP_S)[0][0] for k in range(60_000)])  # 600 s of the north position
    assert samples.std() == pytest.approx(SPEC.std, rel=0.10)
    z = samples - samples.mean()
    for lag_s in (0.25, 0.5, 1.0, 1.5):
        k = round(lag_s / STEP_S)
        measured = float(np.mean(z[:-k] * z[k:]) / np.var(z))
        assert measured == pytest.approx(float(SPEC.autocorrelation(np.array(lag_s))), abs=0.12), lag_s
    # not white: neighbouring samples are nearly equal, and a quarter period later it is negative
    assert float(SPEC.autocorrelation(np.array(0.01))) > 0.99
    assert float(SPEC.autocorrelation(np.array(0.75))) < 0.0


def test_the_noise_depends_only_on_seed_and_time() -> None:
    a, b, c = EstimatorNoise(PX4.estimator_noise, 3), EstimatorNoise(PX4.estimator_noise, 3), EstimatorNoise(
        PX4.estimator_noise, 4)
    for t in (0.013, 0.5, 0.77):  # a is asked at more instants than b: the same values at the same times
        a.at(t)
    for got, want in zip(a.at(1.234), b.at(1.234), strict=True):
        np.testing.assert_array_equal(got, want)
    assert not np.array_equal(a.at(2.0)[0], c.at(2.0)[0])


def test_scaling_keeps_the_shape_and_zero_is_silent() -> None:
    model = PX4.estimator_noise
    assert model.scaled(0.5).position_ne == NoiseSpectrum(0.5 * model.position_ne.std, model.position_ne.period_s,
                                                          model.position_ne.damping)
    silent = EstimatorNoise(model.scaled(0.0), 1)
    assert all(not np.any(part) for part in silent.at(3.0))
    with pytest.raises(ValueError, match="std"):
        NoiseSpectrum(-1.0, 1.0, 0.5)
    with pytest.raises(ValueError, match="damping"):
        NoiseSpectrum(0.1, 1.0, math.nan)


def test_the_fast_tilt_part_leaves_the_other_channels_as_they_were() -> None:
    # The px4 profile's fast roll / pitch error is drawn from a stream of its own: with it, every other channel
    # is bit for bit what it was without it (lockstep runs and their figures stay reproducible), and its own
    # std is the one asked for (2 x 10^4 steps of a 1 s process: within 10 %).
    assert PX4.estimator_noise is not None and PX4.estimator_noise.attitude_rp_fast is not None
    without = dataclasses.replace(PX4.estimator_noise, attitude_rp_fast=None)
    fast = dataclasses.replace(PX4.estimator_noise, attitude_rp_fast=NoiseSpectrum(math.radians(1.0), 1.0, 0.5))
    a, b = EstimatorNoise(without, 7), EstimatorNoise(fast, 7)
    extra = []
    for k in range(1, 20_000):
        (pa, va, ra), (pb, vb, rb) = a.at(k * 0.01), b.at(k * 0.01)
        assert (pa == pb).all() and (va == vb).all() and ra[2] == rb[2]
        extra.append(rb[:2] - ra[:2])
    std_deg = math.degrees(float(np.std(np.array(extra))))
    assert abs(std_deg - 1.0) < 0.1
