"""The benchmark's fault signals are what they say: deep fading is seeded, smooth and in [0, 1]; an on/off
schedule is off for the requested fraction of the time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.resilience import signals


def test_fading_signal_is_seeded_smooth_and_in_range() -> None:
    g = signals.SmoothFadingSignal((1, 0, 1, 11))
    t = np.arange(0.0, 200.0, 0.01)
    values = np.array([g(x) for x in t])
    assert values.min() >= 0.0 and values.max() <= 1.0
    assert values.min() < 0.01  # deep fades happen (knots are u^2)
    # |g'| <= pi/2 per knot interval (cosine blend of a jump <= 1 over 2 s): bounded, as Assumption 2 wants.
    assert np.max(np.abs(np.diff(values))) / 0.01 <= math.pi / (2 * signals.FADING_KNOT_S) + 1e-6
    again = signals.SmoothFadingSignal((1, 0, 1, 11))
    assert [again(x) for x in t[:500]] == list(values[:500])


@pytest.mark.parametrize("fraction", [0.0, 0.25, 0.85])
def test_on_off_schedule_has_the_requested_off_fraction(fraction: float) -> None:
    schedule = signals.OnOffSchedule((3, 1, 2, 13), fraction)
    t = np.arange(0.0, 2000.0, 0.1)
    off = np.mean([schedule.off(x) for x in t])
    assert off == pytest.approx(fraction, abs=0.03)  # 1000 cycles of 2 s: the mean's spread is below 0.01
