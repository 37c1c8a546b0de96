"""``python -m sim.vehicle --profile px4`` as PX4 SIH over UDP: the fake ground that froze follower 3 of
``px4-sih-field5-follower3-stuck`` tilted, the EKF altitude offset at rest (``--altitude-offset-m``), and the
estimator noise on what is reported. Lockstep, so every figure is exact and the machine's load does not matter;
the estimator noise is off where a figure is asserted to float32 precision (it is on in the last test).
"""

from __future__ import annotations

import math

import pytest

from tests.integration.test_vehicle import MAV, PX4_OFFBOARD, Client, VehicleProcess, connect, spawn  # noqa: F401

NOISE_OFF = ("--estimator-noise-scale", "0")


def quat_pitch(pitch_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(pitch_rad / 2.0), 0.0, math.sin(pitch_rad / 2.0), 0.0)


def step(c: Client, t_ms: int, thrust: float, q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)) -> tuple:
    """One lockstep setpoint at t_ms; the LOCAL_POSITION_NED and ATTITUDE stamped t_ms."""
    c.setpoint(thrust, q=q, t_ms=t_ms)
    lpn = c.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == t_ms, timeout_s=3.0)
    att = c.wait("ATTITUDE", lambda m: m.time_boot_ms == t_ms, timeout_s=3.0)
    return lpn, att


def test_a_vehicle_tilted_on_sihs_ground_freezes_and_never_lifts_off(spawn, connect) -> None:  # noqa: F811
    vehicle = spawn("--profile", "px4", "--lockstep", *NOISE_OFF)
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    tilt = quat_pitch(math.radians(-34.0))
    for _ in range(8):  # the handshake stream (stamp 0): tilted at 0.58, as the stuck follower was commanded
        c.setpoint(0.58, q=tilt, t_ms=0)
    assert c.set_mode(6).result == MAV.MAV_RESULT_ACCEPTED
    assert c.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == MAV.MAV_RESULT_ACCEPTED
    # 0.58 / 0.49 of the weight hops it up a few cm while it tilts; past acos(0.49 / 0.58) = 32 deg it sinks
    # back at 0.02 g and freezes where it lands
    for t_ms in range(50, 4001, 50):
        lpn, att = step(c, t_ms, 0.58, tilt)
    frozen_pitch = att.pitch
    assert math.degrees(frozen_pitch) < -32.0 and abs(lpn.z) < 1e-6, (math.degrees(att.pitch), lpn.z)
    # level commands at the same thrust for 3 s: SIH integrates nothing on its ground, so it stays as it is
    for t_ms in range(4050, 7001, 50):
        lpn, att = step(c, t_ms, 0.58)
    assert att.pitch == pytest.approx(frozen_pitch, abs=1e-6) and abs(lpn.z) < 1e-6
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == (0.0, 0.0, 0.0)  # SIH zeroes the body rates
    # enough thrust for the frozen tilt (0.62 cos 34 deg / 0.49 = 1.05 of the weight) lifts it and it levels
    for t_ms in range(7050, 9001, 50):
        lpn, att = step(c, t_ms, 0.62)
    assert lpn.z < -0.2 and abs(math.degrees(att.pitch)) < 2.0, (lpn.z, math.degrees(att.pitch))
    assert vehicle.stop() == 0


def test_the_reported_altitude_offset_leaves_the_truth_where_it_is(spawn, connect) -> None:  # noqa: F811
    vehicle = spawn("--profile", "px4", "--lockstep", "--altitude-offset-m", "0.85", *NOISE_OFF)
    c = connect(vehicle.api_remote)
    c.wait("HEARTBEAT", timeout_s=10.0)
    lpn, _ = step(c, 100, 0.0)
    assert lpn.z == pytest.approx(-0.85, abs=1e-6)  # the EKF reads 0.85 m up at rest (the stuck follower did)
    gpi = c.wait("GLOBAL_POSITION_INT", timeout_s=3.0)
    assert gpi.alt == 488850 and gpi.relative_alt == 0  # AMSL 488 m + 0.85; home carries the same offset
    assert vehicle.stop() == 0
    assert vehicle.stats()["position_ned_m"] == [0.0, 0.0, 0.0]  # the vehicle is on the ground all along


def test_the_estimator_noise_is_reported_and_reproducible(spawn, connect) -> None:  # noqa: F811
    zs = []
    for _ in range(2):
        vehicle = spawn("--profile", "px4", "--lockstep", "--seed", "5")
        c = connect(vehicle.api_remote)
        c.wait("HEARTBEAT", timeout_s=10.0)
        zs.append([step(c, t_ms, 0.0)[0].z for t_ms in range(100, 3001, 100)])
        assert vehicle.stop() == 0
        assert vehicle.stats()["position_ned_m"] == [0.0, 0.0, 0.0]
    assert zs[0] == zs[1]  # the seed and the stamp decide it
    assert 0.01 < max(abs(z) for z in zs[0]) < 1.5  # on the order of the EKF's 0.28 m, not zero, not wild
    assert abs(zs[0][1] - zs[0][0]) < 0.05  # coloured: 0.1 s apart the error has barely moved
