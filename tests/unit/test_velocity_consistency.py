"""The bridge's velocity consistent with the reported position (bridge/consistency.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.consistency import MAX_BIAS_MPS, MAX_GAP_S, VelocityConsistency

RATE_HZ = 30.0  # PX4's LOCAL_POSITION_NED rate on its onboard link


def _fly(filter_: VelocityConsistency, seconds: float, bias: np.ndarray, start_s: float = 0.0) -> np.ndarray:
    """A vehicle circling at 1 m/s whose reported velocity is off by ``bias``; the last corrected velocity."""
    corrected = np.zeros(3)
    for k in range(int(seconds * RATE_HZ)):
        t = start_s + k / RATE_HZ
        velocity = np.array([math.cos(t), math.sin(t), 0.2])
        position = np.array([math.sin(t), 1.0 - math.cos(t), 0.2 * t])
        corrected = filter_.update(t, position, velocity + bias)
        true_velocity = velocity
    return corrected - true_velocity


def test_a_biased_velocity_is_corrected_to_the_position_s_derivative() -> None:
    # 0.25 m/s off (the worst 10 s window on PX4 SIH): at 3 rad/s, damping 1, the bias is learnt within ~2 s;
    # after 5 s what is left is the discretisation's (1 / 30 s steps): below 1 mm/s.
    f = VelocityConsistency(3.0)
    left = _fly(f, 5.0, np.array([0.25, -0.1, 0.05]))
    assert np.max(np.abs(left)) < 1e-3
    np.testing.assert_allclose(f.bias, [0.25, -0.1, 0.05], atol=1e-3)


def test_a_consistent_velocity_is_left_as_it_is() -> None:
    # The project's simulated vehicle reports the derivative of its position: the correction stays at the
    # discretisation error of the circle's curvature over one 1/30 s step (~1e-3 m/s at 1 m/s, 1 rad/s).
    f = VelocityConsistency(3.0)
    left = _fly(f, 10.0, np.zeros(3))
    assert np.max(np.abs(left)) < 2e-3


def test_a_gap_or_a_reset_starts_afresh_and_the_bias_is_bounded() -> None:
    f = VelocityConsistency(3.0)
    _fly(f, 5.0, np.array([0.3, 0.0, 0.0]))
    assert f.bias[0] == pytest.approx(0.3, abs=1e-3)
    # A gap longer than MAX_GAP_S (a lost link): the next sample restarts the filter and forgets the bias.
    out = f.update(5.0 + MAX_GAP_S + 1.0, np.zeros(3), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(out, [1.0, 0.0, 0.0])
    f.reset()
    np.testing.assert_array_equal(f.bias, np.zeros(3))
    # An estimator that has failed (a position jumping away at 100 m/s): the bias stays within its bound.
    for k in range(300):
        f.update(k / RATE_HZ, np.array([100.0 * k / RATE_HZ, 0.0, 0.0]), np.zeros(3))
    assert np.all(np.abs(f.bias) <= MAX_BIAS_MPS)


def test_the_bandwidth_must_be_positive() -> None:
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="bandwidth"):
            VelocityConsistency(bad)
