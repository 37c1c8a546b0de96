"""Truth model of the simulated vehicle (sim.vehicle.physics): closed forms of constant-acceleration motion.

Reference for every expected value: Newton's second law with the model's own statement (module docstring),
a = [0, 0, g] - (g u / u_hover) R(q)[:, 2], integrated in closed form (p = p0 + v0 t + a t^2 / 2). Tolerances:
the zero-lag update is exact, so results agree with the closed forms to float64 rounding (1e-12 relative is
several orders above the ~1e-16 unit roundoff times the handful of operations involved). Where substeps are
used (attitude lag) the tolerance is stated with its source.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.vehicle.physics import (
    MAX_SUBSTEP_S,
    Actuation,
    PhysicsParams,
    VehicleState,
    acceleration_ned,
    advance,
    lag_body_rates,
    quat_from_euler,
    quat_from_rotation_matrix,
    quat_slerp,
    quat_to_euler,
    quat_to_rotation_matrix,
)

G = 9.81
AIR = PhysicsParams(ground_down_m=None)  # no ground: pure flight dynamics
LEVEL = quat_from_euler(0.0, 0.0, 0.0)


def in_air(position=(0.0, 0.0, -10.0), velocity=(0.0, 0.0, 0.0), params: PhysicsParams = AIR) -> VehicleState:
    return VehicleState.initial(position, velocity, 0.0, params)


def test_hover_thrust_holds_altitude() -> None:
    # u = u_hover gives F = m g exactly: zero acceleration, so nothing moves over 10 s
    s1, _ = advance(in_air(), Actuation(LEVEL, 0.5), 10.0, AIR)
    np.testing.assert_allclose(s1.position_ned_m, [0.0, 0.0, -10.0], atol=1e-12)
    np.testing.assert_allclose(s1.velocity_ned_mps, 0.0, atol=1e-12)


@pytest.mark.parametrize("hover", [0.3, 0.5, 0.7])
def test_thrust_above_hover_climbs_with_the_right_acceleration(hover: float) -> None:
    params = PhysicsParams(hover_thrust=hover, ground_down_m=None)
    u = 1.1 * hover  # 10 % above hover: a_up = g (u / u_hover - 1) = 0.1 g
    s1, _ = advance(in_air(params=params), Actuation(LEVEL, u), 1.0, params)
    a_up = G * (u / hover - 1.0)
    assert s1.velocity_ned_mps[2] == pytest.approx(-a_up * 1.0, rel=1e-12)
    assert s1.position_ned_m[2] == pytest.approx(-10.0 - 0.5 * a_up, rel=1e-12)
    np.testing.assert_allclose(s1.position_ned_m[:2], 0.0, atol=1e-15)


def test_max_thrust_is_m_g_over_hover() -> None:
    params = PhysicsParams(mass_kg=2.618, hover_thrust=0.5)
    assert params.max_thrust_n == pytest.approx(2.0 * 2.618 * G)
    # u = 1 (or more, clipped) accelerates up at g (1 / u_hover - 1) = g
    np.testing.assert_allclose(acceleration_ned(LEVEL, 1.5, params), [0.0, 0.0, -G], atol=1e-12)


@pytest.mark.parametrize("theta_deg", [2.0, 10.0, 30.0])
def test_pitch_forward_accelerates_north_with_g_tan_theta(theta_deg: float) -> None:
    theta = math.radians(theta_deg)
    # nose down is a negative FRD pitch; thrust u_hover / cos(theta) keeps the vertical balance, so the
    # horizontal component is g tan(theta) toward North (+x NED) at yaw 0
    q = quat_from_euler(0.0, -theta, 0.0)
    a = acceleration_ned(q, 0.5 / math.cos(theta), AIR)
    np.testing.assert_allclose(a, [G * math.tan(theta), 0.0, 0.0], atol=1e-12)
    s1, _ = advance(in_air(), Actuation(q, 0.5 / math.cos(theta)), 2.0, AIR)
    assert s1.position_ned_m[0] == pytest.approx(0.5 * G * math.tan(theta) * 4.0, rel=1e-12)
    assert s1.position_ned_m[2] == pytest.approx(-10.0, abs=1e-12)


def test_right_roll_accelerates_east() -> None:
    phi = math.radians(15.0)  # right wing down = positive roll
    q = quat_from_euler(phi, 0.0, 0.0)
    a = acceleration_ned(q, 0.5 / math.cos(phi), AIR)
    np.testing.assert_allclose(a, [0.0, G * math.tan(phi), 0.0], atol=1e-12)


def test_yaw_rotates_the_tilt_direction() -> None:
    # pitch forward while heading East (yaw +90 deg) accelerates East
    theta = math.radians(10.0)
    q = quat_from_euler(0.0, -theta, math.pi / 2.0)
    a = acceleration_ned(q, 0.5 / math.cos(theta), AIR)
    np.testing.assert_allclose(a, [0.0, G * math.tan(theta), 0.0], atol=1e-12)


def test_quaternion_conventions_round_trip() -> None:
    roll, pitch, yaw = 0.3, -0.2, 2.5
    q = quat_from_euler(roll, pitch, yaw)
    assert quat_to_euler(q) == pytest.approx((roll, pitch, yaw), abs=1e-12)
    r = quat_to_rotation_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(quat_from_rotation_matrix(r), q, atol=1e-12)
    # body x axis (forward) at yaw 90 deg, level, points East
    np.testing.assert_allclose(
        quat_to_rotation_matrix(quat_from_euler(0, 0, math.pi / 2))[:, 0], [0, 1, 0], atol=1e-12
    )


def test_exact_integration_matches_the_closed_form_over_many_steps() -> None:
    # one 3 s step and 3000 steps of 1 ms give the same parabola: the update has no integration error
    q = quat_from_euler(0.1, -0.05, 0.7)
    act = Actuation(q, 0.62)
    s0 = in_air(velocity=(1.0, -2.0, 0.5))
    a = acceleration_ned(q, 0.62, AIR)
    t = 3.0
    expected_p = s0.position_ned_m + s0.velocity_ned_mps * t + 0.5 * a * t * t
    expected_v = s0.velocity_ned_mps + a * t
    one, _ = advance(s0, act, t, AIR)
    many = s0
    for _ in range(3000):
        many, _ = advance(many, act, 0.001, AIR)
    np.testing.assert_allclose(one.position_ned_m, expected_p, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(one.velocity_ned_mps, expected_v, rtol=1e-12, atol=1e-12)
    # 3000 additions accumulate ~3000 ulp: 1e-10 relative is still far below any physical meaning
    np.testing.assert_allclose(many.position_ned_m, expected_p, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(many.velocity_ned_mps, expected_v, rtol=1e-10, atol=1e-10)


def test_zero_lag_applies_the_commanded_attitude_exactly() -> None:
    q = quat_from_euler(0.4, 0.1, -1.0)
    s1, _ = advance(in_air(), Actuation(q, 0.5), 0.01, AIR)
    np.testing.assert_array_equal(s1.attitude_q, q)
    assert lag_body_rates(s1.attitude_q, q, 0.0) == pytest.approx([0.0, 0.0, 0.0])


def test_attitude_lag_is_a_first_order_response_on_the_rotation() -> None:
    tau = 0.2
    params = PhysicsParams(attitude_lag_s=tau, ground_down_m=None)
    target = quat_from_euler(math.radians(20.0), 0.0, 0.0)
    s1, _ = advance(in_air(params=params), Actuation(target, 0.5), tau, params)
    # after one time constant the angle error is exp(-1) of the initial 20 deg (exact closed form of the lag)
    roll, _, _ = quat_to_euler(s1.attitude_q)
    assert math.degrees(roll) == pytest.approx(20.0 * (1.0 - math.exp(-1.0)), rel=1e-9)
    # the same through slerp directly
    np.testing.assert_allclose(s1.attitude_q, quat_slerp(LEVEL, target, 1.0 - math.exp(-1.0)), atol=1e-12)


def test_lagged_attitude_integration_converges_to_the_fine_reference() -> None:
    # substeps of <= 2 ms with the midpoint rule: compare with a 0.1 ms reference; second order means the
    # difference shrinks ~4x per halving and is far below a millimetre here
    tau = 0.1
    params = PhysicsParams(attitude_lag_s=tau, ground_down_m=None)
    act = Actuation(quat_from_euler(0.0, -math.radians(15.0), 0.0), 0.55)
    coarse, _ = advance(in_air(params=params), act, 1.0, params)
    fine = in_air(params=params)
    for _ in range(int(1.0 / (MAX_SUBSTEP_S / 20))):
        fine, _ = advance(fine, act, MAX_SUBSTEP_S / 20, params)
    np.testing.assert_allclose(coarse.position_ned_m, fine.position_ned_m, atol=1e-4)


def test_vehicle_rests_on_the_ground_until_thrust_lifts_it() -> None:
    params = PhysicsParams(ground_down_m=0.0)
    ground = VehicleState.initial((1.0, 2.0, 0.0), params=params)
    assert ground.on_ground
    # below hover, tilted: the net acceleration points into the ground -> no motion at all (no sliding)
    tilted = quat_from_euler(0.0, -math.radians(20.0), 0.0)
    s1, _ = advance(ground, Actuation(tilted, 0.45), 2.0, params)
    np.testing.assert_array_equal(s1.position_ned_m, [1.0, 2.0, 0.0])
    np.testing.assert_array_equal(s1.velocity_ned_mps, [0.0, 0.0, 0.0])
    assert s1.on_ground
    # exactly hover thrust still rests (zero net acceleration is not "up")
    s2, _ = advance(ground, Actuation(LEVEL, 0.5), 1.0, params)
    assert s2.on_ground and s2.position_ned_m[2] == 0.0
    # above hover it lifts off with the free-flight closed form
    s3, _ = advance(ground, Actuation(LEVEL, 0.6), 1.0, params)
    assert not s3.on_ground
    assert s3.position_ned_m[2] == pytest.approx(-0.5 * G * 0.2, rel=1e-12)


def test_falling_vehicle_stops_at_the_ground_at_the_exact_time() -> None:
    params = PhysicsParams(ground_down_m=0.0)
    # 1 s of free fall to the ground, flying North at 3 m/s
    s0 = VehicleState.initial((0.0, 0.0, -4.905), (3.0, 0.0, 0.0), params=params)
    s1, _ = advance(s0, Actuation(LEVEL, 0.0), 0.999, params)
    assert not s1.on_ground
    assert s1.position_ned_m[2] == pytest.approx(-4.905 + 0.5 * G * 0.999**2, rel=1e-12)
    s2, _ = advance(s0, Actuation(LEVEL, 0.0), 3.0, params)
    assert s2.on_ground
    # the horizontal motion stopped at impact (t = 1 s): 3 m, not 9 m
    np.testing.assert_allclose(s2.position_ned_m, [3.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_array_equal(s2.velocity_ned_mps, [0.0, 0.0, 0.0])


def test_ground_at_a_configured_height() -> None:
    params = PhysicsParams(ground_down_m=-2.0)  # ground 2 m above the NED origin
    s0 = VehicleState.initial((0.0, 0.0, 0.0), params=params)
    assert s0.on_ground and s0.position_ned_m[2] == -2.0


def test_body_rates_rotate_the_commanded_attitude() -> None:
    # a constant roll rate of 0.5 rad/s for 1 s rolls the command by 0.5 rad (substeps compose exactly)
    act = Actuation(LEVEL, 0.5, np.array([0.5, 0.0, 0.0]))
    s1, act1 = advance(in_air(), act, 1.0, AIR)
    assert quat_to_euler(act1.attitude_q)[0] == pytest.approx(0.5, abs=1e-9)
    np.testing.assert_allclose(s1.attitude_q, act1.attitude_q, atol=1e-12)


def test_invalid_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="hover_thrust"):
        PhysicsParams(hover_thrust=0.0)
    with pytest.raises(ValueError, match="attitude_lag_s"):
        PhysicsParams(attitude_lag_s=-1.0)
    with pytest.raises(ValueError, match="dt_s"):
        advance(in_air(), Actuation(LEVEL, 0.5), -0.1, AIR)
    with pytest.raises(ValueError, match="drag_per_s"):
        PhysicsParams(drag_per_s=-0.5)
    with pytest.raises(ValueError, match="drag_per_s"):
        PhysicsParams(drag_per_s=math.inf)


# ----------------------------------------------------------------------------------------------------------
# PX4 SIH: linear drag and the fake ground. Reference: sih.cpp (PX4-Autopilot src/modules/sih), _Fa_I = -KDV v
# and the grounded branch of equations_of_motion. Drag is integrated by midpoint substeps of 2 ms: for v' = -k v
# the per-step factor 1 - kh + (kh)^2/2 differs from exp(-kh) by (kh)^3/6, i.e. a relative error of
# t k^3 h^2 / 6 ~ 1e-6 after 1 s at k = 1 /s: 1e-5 is the bound used.


def test_drag_decays_the_horizontal_speed_exponentially_in_a_level_hover() -> None:
    params = PhysicsParams(ground_down_m=None, drag_per_s=1.0)
    s1, _ = advance(in_air(velocity=(3.0, -2.0, 0.0), params=params), Actuation(LEVEL, 0.5), 1.5, params)
    np.testing.assert_allclose(s1.velocity_ned_mps[:2], np.array([3.0, -2.0]) * math.exp(-1.5), rtol=1e-5)
    # p = p0 + v0 (1 - e^-kt) / k; the vertical stays balanced (hover thrust, no vertical speed, no drag)
    np.testing.assert_allclose(s1.position_ned_m[:2], np.array([3.0, -2.0]) * (1.0 - math.exp(-1.5)), rtol=1e-5)
    assert s1.position_ned_m[2] == pytest.approx(-10.0, abs=1e-12)


def test_drag_sets_the_terminal_climb_speed() -> None:
    # thrust 0.6 at hover 0.5: (0.2 g) up against k v: terminal climb 0.2 g / k = 3.924 m/s with k = 0.5 /s
    params = PhysicsParams(ground_down_m=None, drag_per_s=0.5)
    s1, _ = advance(in_air(params=params), Actuation(LEVEL, 0.6), 30.0, params)
    assert -s1.velocity_ned_mps[2] == pytest.approx(0.2 * G / 0.5, rel=1e-5)


def test_sih_fake_ground_freezes_a_tilted_vehicle_until_its_vertical_thrust_lifts_it() -> None:
    # the field incident (px4-sih-field5-follower3-stuck): tilted by 33 deg on the ground at 1.16 x hover, the
    # vertical thrust 1.16 cos 33 deg = 0.97 of the weight: SIH keeps it frozen there for good
    params = PhysicsParams(ground_down_m=0.0, attitude_lag_s=0.08, fake_ground=True)
    tilted = quat_from_euler(0.0, -math.radians(33.0), 0.0)
    resting = VehicleState((np.zeros(3)), np.zeros(3), tilted, True)
    s1, _ = advance(resting, Actuation(LEVEL, 0.58), 5.0, params)  # commanded level: it cannot turn
    np.testing.assert_array_equal(s1.attitude_q, resting.attitude_q)
    np.testing.assert_array_equal(s1.position_ned_m, np.zeros(3))
    assert s1.on_ground
    # the same on the project's ground without SIH's rule: the attitude follows the command and it lifts off
    plain = PhysicsParams(ground_down_m=0.0, attitude_lag_s=0.08)
    s2, _ = advance(resting, Actuation(LEVEL, 0.58), 5.0, plain)
    assert not s2.on_ground and s2.position_ned_m[2] < -1.0
    # enough thrust for the frozen tilt (0.62 / 0.5 cos 33 deg = 1.04 of the weight) lifts it, then it turns
    s3, _ = advance(resting, Actuation(LEVEL, 0.62), 2.0, params)
    assert not s3.on_ground and abs(quat_to_euler(s3.attitude_q)[1]) < math.radians(1.0)


def test_sih_fake_ground_leaves_a_level_take_off_as_before() -> None:
    # level on the ground above hover: SIH's rule does not apply, the motion is the plain ground's
    params = PhysicsParams(ground_down_m=0.0, fake_ground=True)
    ground = VehicleState.initial((0.0, 0.0, 0.0), params=params)
    s1, _ = advance(ground, Actuation(LEVEL, 0.6), 1.0, params)
    assert s1.position_ned_m[2] == pytest.approx(-0.5 * G * 0.2, rel=1e-9)  # 0.2 g up for 1 s, exact substeps
