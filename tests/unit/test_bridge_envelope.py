"""bridge.envelope: the safety envelope's limits, from the take-off point, in the paper's NWU frame (z up)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.envelope import SafetyEnvelope

ORIGIN = np.array([10.0, -2.0, 1.0])  # the take-off point need not be the local frame's origin
ENVELOPE = SafetyEnvelope(max_altitude_m=30.0, max_distance_m=100.0, max_tilt_rad=math.radians(60.0))
LEVEL = (0.0, 0.0, 0.0)


def moved(dx_m: float, dy_m: float, dz_m: float) -> np.ndarray:
    """The take-off point moved by (dx, dy, dz) m in NWU."""
    return ORIGIN + np.array([dx_m, dy_m, dz_m])


def test_inside_the_envelope_is_no_breach() -> None:
    # 29.9 m up, 99.9 m away (a 3-4-5 triangle scaled), 59.9 deg: all just inside.
    position = ORIGIN + np.array([0.6 * 99.9, 0.8 * 99.9, 29.9])
    assert ENVELOPE.breach(position, ORIGIN, (math.radians(59.9), 0.0, 1.0)) is None
    assert ENVELOPE.breach(moved(0.0, 0.0, -50.0), ORIGIN, LEVEL) is None  # below: the ground's problem


def test_each_limit_is_breached_with_its_numbers() -> None:
    assert "30.5 m above" in ENVELOPE.breach(moved(0.0, 0.0, 30.5), ORIGIN, LEVEL)
    assert "100.5 m horizontally" in ENVELOPE.breach(moved(60.3, 80.4, 0.0), ORIGIN, LEVEL)
    # The tilt is the angle of the body up axis from vertical: cos(tilt) = cos(phi) cos(theta), so phi = theta =
    # 45 deg is a 60 deg tilt (acos(1/2)), not 45; psi (heading) does not tilt.
    tilt = ENVELOPE.breach(ORIGIN, ORIGIN, (math.radians(46.0), math.radians(46.0), 2.0))
    assert tilt is not None and "tilted 61.1 deg" in tilt
    assert ENVELOPE.breach(ORIGIN, ORIGIN, (math.radians(44.0), math.radians(44.0), 3.0)) is None


@pytest.mark.parametrize("field", ["max_altitude_m", "max_distance_m", "max_tilt_rad"])
def test_a_limit_of_none_is_not_checked(field: str) -> None:
    limits = {"max_altitude_m": 1.0, "max_distance_m": 1.0, "max_tilt_rad": 0.1, field: None}
    envelope = SafetyEnvelope(**limits)
    far = {"max_altitude_m": moved(0.0, 0.0, 5.0), "max_distance_m": moved(5.0, 0.0, 0.0)}
    attitude = (0.5, 0.0, 0.0) if field == "max_tilt_rad" else LEVEL
    assert envelope.breach(far.get(field, ORIGIN), ORIGIN, attitude) is None


def test_unknown_position_or_attitude_skips_that_check() -> None:
    assert ENVELOPE.breach(None, ORIGIN, LEVEL) is None
    assert ENVELOPE.breach(moved(0.0, 0.0, 40.0), None, LEVEL) is None  # no take-off point yet
    assert ENVELOPE.breach(ORIGIN, ORIGIN, None) is None
