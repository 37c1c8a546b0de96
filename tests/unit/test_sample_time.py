"""bridge.sample_time: the vehicle's stamps on our clock (pure, no I/O)."""

from __future__ import annotations

import pytest

from bridge.sample_time import SampleClock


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
