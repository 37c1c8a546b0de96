"""bridge.health: who flies the vehicle, failsafes seen only in the heartbeat's mode, loss, return and breach.

Pure: heartbeats are fed as `VehicleView` updates with their times; no sockets, no clock.
"""

from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
import pytest

from bridge._mavlink import mavutil
from bridge.health import LinkHealth
from bridge.profiles import PX4
from bridge.telemetry import Telemetry, VehicleView

MAV = mavutil.mavlink
OFFBOARD = 6 << 16
AUTO_LOITER = 0x03040000
AUTO_LAND = 0x06040000


class Vehicle:
    """A PX4 whose heartbeats go through a VehicleView and a LinkHealth, as the I/O thread feeds them."""

    def __init__(self, health: LinkHealth) -> None:
        self.view = VehicleView(system_id=1)
        self.health = health

    def heartbeat(self, custom_mode: int, armed: bool, now_s: float) -> None:
        base_mode = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        msg = SimpleNamespace(
            autopilot=MAV.MAV_AUTOPILOT_PX4, type=MAV.MAV_TYPE_QUADROTOR, base_mode=base_mode,
            custom_mode=custom_mode, system_status=MAV.MAV_STATE_ACTIVE, get_type=lambda: "HEARTBEAT",
        )
        was_in_mode = self.view.in_mode(PX4.control_mode)
        self.view.update(msg, now_s)
        self.health.on_heartbeat(self.view, was_in_mode, self.view.in_mode(PX4.control_mode), now_s)


@pytest.fixture
def health() -> LinkHealth:
    return LinkHealth(logging.getLogger("test.health"), "OFFBOARD", auto_reengage=False)


def test_leaving_the_control_mode_while_armed_is_a_failsafe_reported_once(
    health: LinkHealth, caplog: pytest.LogCaptureFixture
) -> None:
    vehicle = Vehicle(health)
    vehicle.heartbeat(OFFBOARD, armed=True, now_s=0.0)
    health.engage(np.array([1.0, 2.0, 3.0]))
    caplog.set_level(logging.WARNING, logger="test.health")
    vehicle.heartbeat(AUTO_LOITER, armed=True, now_s=1.0)
    assert health.failsafe_mode == "LOITER" and health.needs_reengage
    vehicle.heartbeat(AUTO_LOITER, armed=True, now_s=2.0)
    vehicle.heartbeat(AUTO_LAND, armed=True, now_s=3.0)  # the failsafe escalates: the status follows
    assert health.failsafe_mode == "LAND"
    assert [r.getMessage() for r in caplog.records if "left OFFBOARD for LOITER" in r.getMessage()] != []
    assert len(caplog.records) == 1  # one WARNING per departure, not one per heartbeat
    vehicle.heartbeat(OFFBOARD, armed=True, now_s=4.0)  # handed back
    assert health.failsafe_mode is None and not health.needs_reengage


def test_a_vehicle_we_do_not_fly_is_not_reported(health: LinkHealth) -> None:
    vehicle = Vehicle(health)
    vehicle.heartbeat(OFFBOARD, armed=False, now_s=0.0)  # after start(), before arm()
    vehicle.heartbeat(AUTO_LOITER, armed=False, now_s=1.0)
    assert health.failsafe_mode is None and not health.needs_reengage


def test_a_return_out_of_the_control_mode_needs_reengage_and_fresh_telemetry(health: LinkHealth) -> None:
    vehicle = Vehicle(health)
    vehicle.heartbeat(OFFBOARD, armed=True, now_s=0.0)
    health.engage(np.zeros(3))
    assert health.check_timeout(0.0, now_s=2.5, timeout_s=2.0) and health.lost
    assert not health.check_timeout(0.0, now_s=3.0, timeout_s=2.0)  # lost once, not again
    vehicle.heartbeat(AUTO_LOITER, armed=True, now_s=4.0)
    assert not health.lost and health.needs_reengage and health.failsafe_mode == "LOITER"
    telemetry = Telemetry()
    assert not health.accept_command(telemetry, 1)  # nothing newer than the return yet
    telemetry.on_local_position(SimpleNamespace(x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0, time_boot_ms=4100), 4.1)
    assert health.accept_command(telemetry, 1)
    assert not health.want_auto_reengage(4.2, worker_running=False)  # auto_reengage is off


def test_auto_reengage_is_paced_and_a_breach_is_final() -> None:
    health = LinkHealth(logging.getLogger("test.health"), "OFFBOARD", auto_reengage=True)
    vehicle = Vehicle(health)
    vehicle.heartbeat(OFFBOARD, armed=True, now_s=0.0)
    health.engage(np.zeros(3))
    vehicle.heartbeat(AUTO_LOITER, armed=True, now_s=1.0)
    assert health.want_auto_reengage(1.1, worker_running=False)
    assert not health.want_auto_reengage(1.2, worker_running=False)  # at most every 2 s
    assert health.want_auto_reengage(3.2, worker_running=False)
    health.on_breach("31.0 m above the take-off point")
    assert not health.needs_reengage and not health.want_auto_reengage(10.0, worker_running=False)
    assert not health.accept_command(Telemetry(), 1)


def test_the_take_off_point_is_where_the_link_first_flew_the_vehicle(health: LinkHealth) -> None:
    health.engage(np.array([1.0, 2.0, 0.5, 9.0, 9.0, 9.0]))  # a state: the position is its first 3
    health.engage(np.array([5.0, 5.0, 5.0]))  # a re-engage in flight keeps the take-off point
    np.testing.assert_array_equal(health.origin_nwu_m, [1.0, 2.0, 0.5])
