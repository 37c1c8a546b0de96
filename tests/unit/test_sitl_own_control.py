"""The own-control baseline of bench.sitl_tracking: the reference PX4 is given, and the figures of its flight."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agents.scenario import load_scenario
from bench.sitl_tracking.own_control import Samples, SlotReference, own_control_figures
from bridge.frames import EARTH_RADIUS_M

ROOT = Path(__file__).resolve().parents[2]
FIELD_ONE = load_scenario(ROOT / "deploy" / "scenarios" / "field_one.toml")
SLOT = SlotReference(FIELD_ONE, 1)


def test_the_reference_starts_at_the_slot_in_the_placed_vehicles_frame_and_its_derivatives_agree() -> None:
    # field_one places vehicle 1's origin at its agent's initial position (10, 0, 0) NWU; its slot at t = 0 is
    # xi_0(0) + Delta_1 = (10, 1.1, 0) NWU, i.e. 1.1 m west: NED (0, -1.1, 0), moving at (0, -3, -1.2) NED.
    position, velocity, _ = SLOT.at(0.0)
    np.testing.assert_allclose(position, [0.0, -1.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(velocity, [0.0, -3.0, -1.2], atol=1e-12)
    # Central differences over 1 ms: the velocity is the position's derivative and the acceleration the
    # velocity's (to 1e-6: the O(dt^2) error of the difference, on accelerations below 1 m/s^2).
    for t in (3.0, 17.5, 31.0):
        p_before, v_before, _ = SLOT.at(t - 1e-3)
        p_after, v_after, _ = SLOT.at(t + 1e-3)
        _, v, a = SLOT.at(t)
        np.testing.assert_allclose((p_after - p_before) / 2e-3, v, atol=1e-6)
        np.testing.assert_allclose((v_after - v_before) / 2e-3, a, atol=1e-6)


def _flight(tmp_path: Path, offset_ned: np.ndarray, truth_offset_ned: np.ndarray) -> Path:
    """A saved flight exactly on the reference but ``offset_ned`` off in the estimate and ``truth_offset_ned`` in
    the truth, 50 Hz for 30 s: the estimate arriving 0-10 ms after its stamp (the first at once), the truth,
    which has no stamp, 5 ms after its time."""
    samples = Samples()
    t0, boot_at_t0 = 1_000_000.0, 500.0
    lat0, lon0, alt0 = 47.0, 8.0, 400.0
    rng = np.random.default_rng(3)
    for k, t in enumerate(np.arange(-3.0, 30.0, 0.02)):
        p, v, _ = SLOT.at(max(t, 0.0))
        jitter = 0.0 if k == 0 else float(rng.uniform(0.0, 0.01))
        arrival = t0 + t + jitter
        samples.estimate.append((arrival, boot_at_t0 + t, *(p + offset_ned), *v))
        north, east, down = p + truth_offset_ned if t >= 0.0 else np.zeros(3)  # at rest on the origin before
        samples.truth.append((t0 + t + 0.005, lat0 + math.degrees(north / EARTH_RADIUS_M),
                              lon0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(lat0)))),
                              alt0 - down, *v))
    out = tmp_path / "flight.npz"
    samples.save(out, t0)
    return out


def test_a_flight_on_the_reference_has_the_offset_it_was_given_as_its_error(tmp_path: Path) -> None:
    estimate_off = np.array([0.1, 0.0, 0.0])
    truth_off = np.array([0.0, 0.3, -0.4])
    figures = own_control_figures(FIELD_ONE, 1, np.load(_flight(tmp_path, estimate_off, truth_off)), 20.0)
    assert figures.samples == pytest.approx(500, abs=2)  # t = 20..30 s at 50 Hz
    # Tolerances: the stamps are put on the wall clock by the least delayed sample (exact here), the truth's
    # arrival less the estimate's median delay (5 ms against 5 ms: < 1 ms off, < 1.2 mm at <= 1.2 m/s after
    # t = 20 s), and the truth's geodetic round trip is exact to ~1e-6 m.
    assert figures.median_error_estimate_m == pytest.approx(0.1, abs=0.003)
    assert figures.median_position_error_estimate_m == pytest.approx(0.1, abs=0.003)
    assert figures.median_error_truth_m == pytest.approx(0.5, abs=0.003)


def test_a_flight_off_the_reference_is_measured_off(tmp_path: Path) -> None:
    # The measure must fail a vehicle that is not on its slot: 1 m north in the estimate and in the truth.
    far = np.array([1.0, 0.0, 0.0])
    figures = own_control_figures(FIELD_ONE, 1, np.load(_flight(tmp_path, far, far)), 20.0)
    assert figures.median_error_estimate_m == pytest.approx(1.0, abs=0.003)
    assert figures.median_error_truth_m == pytest.approx(1.0, abs=0.003)
