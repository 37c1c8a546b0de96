"""sim.sitl.rest_offset refuses what it cannot do in one clear error, before touching any vehicle (the flights
themselves: tests/integration/test_sitl.py, marked sitl)."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from sim.sitl.fleet import GCS_PORT, PX4, Instance, SitlError, SitlFleet
from sim.sitl.rest_offset import MAX_OFFSET_M, offset_fleet_rest_altitude, offset_rest_altitude


@pytest.mark.parametrize("offset", [MAX_OFFSET_M + 0.1, -50.0, math.nan, math.inf])
def test_an_offset_beyond_the_bound_or_not_finite_is_refused(offset: float) -> None:
    with pytest.raises(ValueError, match="rest altitude offset"):
        offset_rest_altitude(PX4, 1, offset, timeout_s=0.5)


def test_a_taken_ground_station_port_is_one_clear_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        try:
            taken.bind(("127.0.0.1", GCS_PORT))
        except OSError:
            pytest.skip(f"UDP {GCS_PORT} is already taken on this machine")
        with pytest.raises(SitlError, match=f"UDP {GCS_PORT}.*close the ground station"):
            offset_rest_altitude(PX4, 1, 1.0, timeout_s=0.5)


def test_no_vehicle_on_the_ground_station_port_times_out_naming_what_it_waited_for() -> None:
    with pytest.raises(SitlError, match=f"no HEARTBEAT from system 2 on UDP {GCS_PORT}"):
        offset_rest_altitude(PX4, 1, 1.0, timeout_s=1.0)


def test_a_fleet_is_offset_instance_by_instance_and_not_at_all_for_zero(tmp_path: Path) -> None:
    fleet = SitlFleet(PX4, tmp_path, 2, first=3)
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        fleet.instances = [Instance(n, tmp_path, idle, 0.0) for n in (3, 4)]  # nothing answers for them
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
            try:
                taken.bind(("127.0.0.1", GCS_PORT))
            except OSError:
                pytest.skip(f"UDP {GCS_PORT} is already taken on this machine")
            assert offset_fleet_rest_altitude(fleet, 0.0, timeout_s=0.5) == []  # 0: the port is not even opened
        with pytest.raises(SitlError, match=f"no HEARTBEAT from system 4 on UDP {GCS_PORT}"):  # the first: 3 + 1
            offset_fleet_rest_altitude(fleet, 1.0, timeout_s=0.5)
    finally:
        idle.kill()
        idle.wait()
