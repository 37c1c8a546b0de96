"""The take-off from where the vehicle says it is, and the end-of-run hand-over to the autopilot's hold: the bridge
against a real ``python -m sim.vehicle --profile px4`` process over UDP (realtime)."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from agents.follower_core import FollowerCore
from agents.ground import ground_at
from agents.scenario import load_scenario, resolve_scenario
from bridge.link import MavlinkVehicleLink
from tests.integration.test_bridge import MASS_KG, _start_simulated_vehicle

pytestmark = pytest.mark.slow


@pytest.fixture
def closer() -> Iterator[contextlib.ExitStack]:
    with contextlib.ExitStack() as stack:
        yield stack


def test_a_follower_lifts_off_from_the_altitude_its_vehicle_reports_and_is_held_at_the_end(
        closer: contextlib.ExitStack, tmp_path: Path) -> None:
    # PX4 SIH's EKF reads +0.85 m at rest (seen): the scenario's ground (z = 0) would be 0.85 m below the vehicle,
    # the old contact tolerance (5 cm) never met, and the formation's full tilt sent on the ground. The ground
    # is where the vehicle says it is when armed: +0.9 m here (the estimator's noise off: exact to float32).
    port = _start_simulated_vehicle(closer, tmp_path / "vehicle.log", "--profile", "px4", "--estimator-noise-scale",
                                    "0", "--altitude-offset-m", "0.9")
    link = MavlinkVehicleLink(url=f"udpin:127.0.0.1:{port}", autopilot="px4", mass_kg=MASS_KG, pre_stream_s=0.5)
    closer.callback(link.close)
    link.start(timeout_s=20.0)
    assert link.take_off_altitude() is None  # not armed yet
    link.arm(timeout_s=10.0)
    take_off = link.take_off_altitude()
    assert take_off == pytest.approx(0.9, abs=1e-3)
    scenario = load_scenario(resolve_scenario("ex2_one"))
    core = FollowerCore(scenario, 1, ground=ground_at(scenario.agent(1), take_off))
    tilts, lifted_at = [], None
    started = time.monotonic()
    while time.monotonic() - started < 6.0 and lifted_at is None:
        state = link.state()
        assert state is not None
        decision = core.decide(state)
        link.command(decision.input)
        phi, theta, _ = link.status()["attitude_paper_rad"]
        tilts.append(math.degrees(math.acos(math.cos(phi) * math.cos(theta))))
        if state[2] >= take_off + 0.5:
            lifted_at = time.monotonic() - started
        time.sleep(0.2)
    # Lifting at full thrust, level: 0.5 m in ~1-1.5 s (the px4 profile's 160 ms of delay and lag included).
    # Bounds: within 4 s, and at most 2 deg of tilt (level commands; the reported attitude's lag only).
    assert lifted_at is not None and lifted_at < 4.0, (lifted_at, tilts)
    assert max(tilts) < 2.0 and core.lift_offs >= 3
    link.close()
    assert link.status()["hold_mode"] == "LOITER"  # PX4's Hold, taken before the stream stopped
