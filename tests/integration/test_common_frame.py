"""Several vehicles in one frame: ``[vehicles] origin`` and each vehicle's EKF origin (GPS_GLOBAL_ORIGIN), the bridge
against real ``python -m sim.vehicle`` processes with different homes over UDP."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from agents.errors import ScenarioError
from agents.scenario import load_scenario, resolve_scenario
from agents.scenario.parse import parse_scenario
from bridge.frames import EARTH_RADIUS_M, ned_offset_m
from bridge.link import MavlinkVehicleLink
from bridge.settings import LinkConfigError
from tests.integration.test_bridge import MASS_KG, _start_simulated_vehicle

HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home, the sim vehicle's too


@pytest.fixture
def closer() -> Iterator[contextlib.ExitStack]:
    with contextlib.ExitStack() as stack:
        yield stack


def test_the_offset_between_two_origins_is_the_flat_earth_one() -> None:
    north = (HOME[0] + math.degrees(120.0 / EARTH_RADIUS_M), HOME[1], HOME[2] + 3.0)
    np.testing.assert_allclose(ned_offset_m(north, HOME), [120.0, 0.0, -3.0], atol=1e-9)
    east = (HOME[0], HOME[1] + math.degrees(50.0 / (EARTH_RADIUS_M * math.cos(math.radians(HOME[0])))), HOME[2])
    np.testing.assert_allclose(ned_offset_m(east, HOME), [0.0, 50.0, 0.0], atol=1e-9)
    across = ned_offset_m((0.0, 179.9999, 0.0), (0.0, -179.9999, 0.0))  # across the antimeridian: 22 m, not 40000 km
    assert abs(across[1] + 2e-4 * math.pi / 180.0 * EARTH_RADIUS_M) < 1e-6


def test_a_bad_origin_is_refused_at_load_with_the_key() -> None:
    import tomllib

    data = tomllib.loads(Path(resolve_scenario("field_one")).read_text())
    del data["vehicles"]["placement"]  # the template places by initial state; a GPS origin is the other way
    for bad, rule in (([91.0, 0.0, 0.0], "latitude"), ([0.0, 0.0, 1e6], "altitude"), ([1.0, 2.0], "length|3")):
        data["vehicles"]["origin"] = bad
        with pytest.raises(ScenarioError, match=rule) as raised:
            parse_scenario(data)
        assert "vehicles.origin" in str(raised.value)
    data["vehicles"]["origin"] = list(HOME)
    assert parse_scenario(data).vehicles.origin == HOME
    assert load_scenario(resolve_scenario("field")).vehicles.origin is None  # SITL: one home, placed by state


@pytest.mark.slow
def test_a_vehicle_whose_ekf_origin_is_elsewhere_is_placed_in_the_common_frame(
        closer: contextlib.ExitStack, tmp_path: Path) -> None:
    # Vehicle B's EKF origin is 80 m north and 30 m east of the common origin (its own home); it rests at its own
    # origin, so in the common frame it is at N 80, E 30: NWU (80, -30, 0). Float32 telemetry and the flat-earth
    # offset: within 1 cm.
    b_home = (HOME[0] + math.degrees(80.0 / EARTH_RADIUS_M),
              HOME[1] + math.degrees(30.0 / (EARTH_RADIUS_M * math.cos(math.radians(HOME[0])))), HOME[2])
    port = _start_simulated_vehicle(closer, tmp_path / "b.log", "--estimator-noise-scale", "0", "--home",
                                    ",".join(f"{v:.9f}" for v in b_home))
    placed = MavlinkVehicleLink(url=f"udpin:127.0.0.1:{port}", autopilot="px4", mass_kg=MASS_KG, pre_stream_s=0.3,
                                common_origin=HOME)
    closer.callback(placed.close)
    placed.start(timeout_s=20.0)
    time.sleep(0.3)
    state = placed.state()
    assert state is not None
    np.testing.assert_allclose(state[:3], [80.0, -30.0, 0.0], atol=0.01)
    placed.close()
    # Without a common origin the same vehicle is at its own origin.
    port = _start_simulated_vehicle(closer, tmp_path / "b2.log", "--estimator-noise-scale", "0", "--home",
                                    ",".join(f"{v:.9f}" for v in b_home))
    own = MavlinkVehicleLink(url=f"udpin:127.0.0.1:{port}", autopilot="px4", mass_kg=MASS_KG, pre_stream_s=0.3)
    closer.callback(own.close)
    own.start(timeout_s=20.0)
    time.sleep(0.3)
    state = own.state()
    assert state is not None and np.linalg.norm(state[:3]) < 0.01


@pytest.mark.slow
def test_a_vehicle_given_its_local_origin_is_placed_there_and_not_also_by_gps(
        closer: contextlib.ExitStack, tmp_path: Path) -> None:
    # [vehicles] placement = "initial_state": the vehicle rests at its own origin; its link is told that origin
    # lies at NWU (10, 1.5, 0) of the scenario's frame, so that is where the follower sees it (float32: 1 cm).
    port = _start_simulated_vehicle(closer, tmp_path / "v.log", "--estimator-noise-scale", "0")
    placed = MavlinkVehicleLink(url=f"udpin:127.0.0.1:{port}", autopilot="px4", mass_kg=MASS_KG, pre_stream_s=0.3,
                                local_origin_nwu_m=(10.0, 1.5, 0.0))
    closer.callback(placed.close)
    placed.start(timeout_s=20.0)
    time.sleep(0.3)
    state = placed.state()
    assert state is not None
    np.testing.assert_allclose(state[:3], [10.0, 1.5, 0.0], atol=0.01)
    with pytest.raises(LinkConfigError, match=r"local_origin_nwu_m.*set one"):
        MavlinkVehicleLink(url="udpin:127.0.0.1:1", autopilot="px4", mass_kg=MASS_KG,
                           local_origin_nwu_m=(10.0, 1.5, 0.0), common_origin=HOME)
    with pytest.raises(LinkConfigError, match="local_origin_nwu_m"):
        MavlinkVehicleLink(url="udpin:127.0.0.1:1", autopilot="px4", mass_kg=MASS_KG,
                           local_origin_nwu_m=(math.nan, 0.0, 0.0))
