"""Refused parameter sets over UDP: a pymavlink ground station talks to ``python -m sim.vehicle``.

It sets COM_OF_LOSS_T (PX4 range [0, 60] s) to 1e30, NaN and -1, each refused: the answer is a PARAM_VALUE with
the unchanged value and a STATUSTEXT warning naming the parameter and the rule; then a valid value, which takes.
Each is read back with PARAM_REQUEST_READ, and the refusals are counted in the vehicle's stats. The 1e30 is
what an attacker would send to switch the offboard-loss failsafe off for good; the test checks the failsafe
still fires after the unchanged timeout.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.integration.test_vehicle import MAV, PX4_AUTO_LAND, PX4_OFFBOARD, Client, VehicleProcess


@pytest.fixture
def vehicle(tmp_path: Path) -> Iterator[VehicleProcess]:
    # land on offboard loss (--failsafe land), in the air without ground
    process = VehicleProcess(tmp_path, "params", "--no-ground", "--init-ned", "0,0,-20", "--failsafe", "land")
    yield process
    process.stop()


@pytest.fixture
def client(vehicle: VehicleProcess) -> Iterator[Client]:
    gcs = Client(vehicle.api_remote)
    gcs.wait("HEARTBEAT", timeout_s=10.0)
    yield gcs
    gcs.close()


def _read(client: Client, name: str) -> Any:
    client.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
    return client.wait("PARAM_VALUE", lambda m: m.param_id == name)


def _set(client: Client, name: str, value: float) -> tuple[Any, list[str]]:
    """PARAM_SET; the PARAM_VALUE answering it and the STATUSTEXTs that came with it."""
    before = len(client.statustexts)
    client.conn.mav.param_set_send(1, 1, name.encode(), value, MAV.MAV_PARAM_TYPE_REAL32)
    pv = client.wait("PARAM_VALUE", lambda m: m.param_id == name)
    client.drain(0.2)  # the STATUSTEXT goes to every destination; let it arrive
    return pv, [m.text for m in client.statustexts[before:]]


def test_out_of_range_sets_are_refused_with_the_current_value_and_a_valid_one_takes(
    vehicle: VehicleProcess, client: Client
) -> None:
    assert _read(client, "COM_OF_LOSS_T").param_value == 1.0
    for value, rule in ((1e30, "not in [0, 60]"), (math.nan, "not finite"), (-1.0, "not in [0, 60]")):
        pv, texts = _set(client, "COM_OF_LOSS_T", value)
        assert pv.param_value == 1.0  # the value did not take: that is how the client sees the refusal
        assert f"[pm] COM_OF_LOSS_T refused: {rule}" in texts
        assert _read(client, "COM_OF_LOSS_T").param_value == 1.0
    pv, texts = _set(client, "COM_OF_LOSS_T", 2.5)
    assert pv.param_value == 2.5 and not [t for t in texts if "refused" in t]
    assert _read(client, "COM_OF_LOSS_T").param_value == 2.5
    assert vehicle.stop() == 0
    assert vehicle.counters()["param_rejected"] == 3


def test_after_a_refused_1e30_the_offboard_loss_failsafe_still_fires(client: Client) -> None:
    pv, _ = _set(client, "COM_OF_LOSS_T", 1e30)
    assert pv.param_value == 1.0
    client.stream(0.5, 0.5)  # a setpoint stream, then OFFBOARD and arm, as a companion computer does
    assert client.set_mode(6).result == MAV.MAV_RESULT_ACCEPTED
    assert client.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    client.stream(0.5, 0.5)
    client.wait_mode(PX4_OFFBOARD)
    stopped = time.monotonic()
    client.wait_mode(PX4_AUTO_LAND, timeout_s=4.0)  # COM_OF_LOSS_T is still 1 s (the heartbeat is 1 Hz)
    assert time.monotonic() - stopped < 3.5

