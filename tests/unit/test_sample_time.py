"""bridge.sample_time: the vehicle's stamps on our clock, and the state moved to an instant (pure, no I/O)."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.sample_time import SampleClock, state_at


def test_the_offset_is_the_least_delayed_sample() -> None:
    # Vehicle clock = ours - 100 s; transport delays 3, 0.2 and 7 ms: the 0.2 ms one says best how they relate.
    clock = SampleClock()
    for stamp, delay in ((10.0, 0.003), (10.033, 0.0002), (10.066, 0.007)):
        clock.add(stamp, stamp + 100.0 + delay)
    assert clock.local(10.1) == pytest.approx(110.1002, abs=1e-9)


def test_no_offset_before_a_sample_and_after_a_reset() -> None:
    clock = SampleClock()
    assert clock.local(1.0) is None
    clock.add(1.0, 5.0)
    clock.reset()
    assert clock.local(1.0) is None


def test_a_stamp_going_backwards_starts_a_new_clock() -> None:
    # A rebooted autopilot counts from 0 again: its old offset (4 s) must not survive in the minimum.
    clock = SampleClock()
    clock.add(100.0, 104.0)
    clock.add(0.5, 200.5)
    assert clock.local(1.0) == pytest.approx(201.0)


def test_the_window_follows_a_drifting_clock() -> None:
    # The offset grows by 1 ms per sample (a fast drift): after a full window only the newer offsets count.
    clock = SampleClock(window=10)
    for k in range(30):
        clock.add(float(k), float(k) + 0.001 * k)
    assert clock.local(30.0) == pytest.approx(30.0 + 0.020)


def test_state_at_moves_the_position_along_the_velocity_and_holds_the_velocity() -> None:
    sample = np.array([1.0, -2.0, 3.0, 0.5, 0.0, -1.0])
    moved = state_at(sample, 10.0, 10.03)
    np.testing.assert_allclose(moved, [1.015, -2.0, 2.97, 0.5, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(state_at(sample, 10.0, 9.98)[:3], [0.99, -2.0, 3.02], atol=1e-12)  # backwards
    np.testing.assert_array_equal(sample, [1.0, -2.0, 3.0, 0.5, 0.0, -1.0])  # the input is not modified


def test_state_at_with_the_models_acceleration_moves_the_velocity_too() -> None:
    # Constant acceleration (Example 2's UAV under a held input): the move is exact, forwards and backwards.
    sample, a = np.array([1.0, -2.0, 3.0, 0.5, 0.0, -1.0]), np.array([0.2, -0.4, 1.0])
    for dt in (0.03, -0.02):
        moved = state_at(sample, 10.0, 10.0 + dt, acceleration=a)
        np.testing.assert_allclose(moved[:3], sample[:3] + sample[3:] * dt + 0.5 * a * dt * dt, atol=1e-12)
        np.testing.assert_allclose(moved[3:], sample[3:] + a * dt, atol=1e-12)


def test_state_at_refuses_a_state_of_another_order() -> None:
    with pytest.raises(ValueError, match="order 2"):
        state_at(np.zeros(3), 0.0, 1.0, order=3)
