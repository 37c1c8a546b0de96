"""Property tests of bridge.frames: the NWU/FLU <-> NED/FRD, attitude and thrust conventions.

References the numbers are checked against (independent of the module under test):
- The paper's model v' = -g_vec + r(phi, theta, psi) F / m, with r = R_z(psi) R_y(theta) R_x(phi) e3 built
  here from elementary rotation matrices.
- MAVLink SET_ATTITUDE_TARGET.q: "Attitude quaternion (w, x, y, z order, zero-rotation is 1, 0, 0, 0) from
  MAV_FRAME_LOCAL_NED to MAV_FRAME_BODY_FRD"; PX4 builds it as matrix::Quatf(Eulerf(roll, pitch, yaw)), the
  Hamilton quaternion of R_z(yaw) R_y(pitch) R_x(roll) taking FRD vectors to NED. The test rotates vectors by
  the Hamilton product q v q* written out here, not by the module's matrix.
- Thrust acts along body -z in FRD (PX4 fill_thrust: thrust_body[2] = -thrust).
Random angles come from a seeded numpy Generator, so a failure reproduces.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge import frames

N_SAMPLES = 500
C_NWU_NED = np.diag([1.0, -1.0, -1.0])  # rotation by pi about x


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def rot_x(a: float) -> np.ndarray:
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def rot_y(a: float) -> np.ndarray:
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def rot_z(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def hamilton(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def rotate_by_quaternion(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v' = q (0, v) q*, the Hamilton convention PX4's matrix library uses for body -> world."""
    q_conj = np.array([q[0], -q[1], -q[2], -q[3]])
    return hamilton(hamilton(q, np.concatenate([[0.0], v])), q_conj)[1:]


def random_paper_angles(rng: np.random.Generator) -> tuple[float, float, float]:
    # Pitch away from +-pi/2, where ZYX Euler angles are not unique (gimbal lock).
    phi = rng.uniform(-math.pi + 1e-3, math.pi - 1e-3)
    theta = rng.uniform(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3)
    psi = rng.uniform(-math.pi + 1e-3, math.pi - 1e-3)
    return phi, theta, psi


def test_nwu_ned_examples_and_round_trip(rng: np.random.Generator) -> None:
    np.testing.assert_array_equal(frames.nwu_to_ned(np.array([1.0, 2.0, 3.0])), [1.0, -2.0, -3.0])
    for _ in range(N_SAMPLES):
        v = rng.normal(size=3) * 100.0
        np.testing.assert_array_equal(frames.ned_to_nwu(frames.nwu_to_ned(v)), v)
        np.testing.assert_array_equal(frames.nwu_to_ned(v), C_NWU_NED @ v)


def test_follower_state_from_local_position_ned(rng: np.random.Generator) -> None:
    # 10 m up, 2 m East, flying North at 1 m/s and climbing at 0.5 m/s: NED (0, 2, -10), (1, 0, -0.5).
    state = frames.follower_state_nwu_from_local_position_ned(0.0, 2.0, -10.0, 1.0, 0.0, -0.5)
    np.testing.assert_array_equal(state, [0.0, -2.0, 10.0, 1.0, 0.0, 0.5])
    for _ in range(N_SAMPLES):
        x_nwu = rng.normal(size=6) * 10.0
        fields = frames.local_position_ned_from_follower_state_nwu(x_nwu)
        np.testing.assert_allclose(frames.follower_state_nwu_from_local_position_ned(*fields), x_nwu, atol=0)


def test_level_attitude_is_identity_quaternion() -> None:
    np.testing.assert_array_equal(frames.attitude_quaternion_ned_frd_from_paper(0.0, 0.0, 0.0), [1, 0, 0, 0])
    setpoint = frames.level_hover_setpoint(0.5)
    assert setpoint.q_ned_frd == (1.0, 0.0, 0.0, 0.0)
    assert setpoint.thrust_normalized == 0.5


def test_quaternions_are_unit_and_euler_round_trips(rng: np.random.Generator) -> None:
    for _ in range(N_SAMPLES):
        phi, theta, psi = random_paper_angles(rng)
        q = frames.attitude_quaternion_ned_frd_from_paper(phi, theta, psi)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-14
        np.testing.assert_allclose(
            frames.paper_euler_from_quaternion_ned_frd(q), (phi, theta, psi), atol=1e-9
        )
        roll, pitch, yaw = frames.euler_ned_frd_from_paper(phi, theta, psi)
        assert (roll, pitch, yaw) == (phi, -theta, -psi)
        np.testing.assert_allclose(
            frames.euler_ned_frd_from_quaternion(frames.quaternion_from_euler_ned_frd(roll, pitch, yaw)),
            (roll, pitch, yaw),
            atol=1e-9,
        )


def test_rotation_matrix_is_the_conjugated_paper_rotation(rng: np.random.Generator) -> None:
    # R_NED<-FRD = C R_NWU<-FLU C, with R_NWU<-FLU = R_z(psi) R_y(theta) R_x(phi) (the paper's ZYX angles).
    for _ in range(N_SAMPLES):
        phi, theta, psi = random_paper_angles(rng)
        r_nwu_flu = rot_z(psi) @ rot_y(theta) @ rot_x(phi)
        q = frames.attitude_quaternion_ned_frd_from_paper(phi, theta, psi)
        np.testing.assert_allclose(
            frames.rotation_ned_from_frd(q), C_NWU_NED @ r_nwu_flu @ C_NWU_NED, atol=1e-12
        )
        # and r() is the third column of R_NWU<-FLU: the body up axis in the world.
        np.testing.assert_allclose(frames.thrust_direction_nwu(phi, theta, psi), r_nwu_flu[:, 2], atol=1e-12)


def test_thrust_direction_from_quaternion_matches_paper_r(rng: np.random.Generator) -> None:
    for _ in range(N_SAMPLES):
        phi, theta, psi = random_paper_angles(rng)
        q = frames.attitude_quaternion_ned_frd_from_paper(phi, theta, psi)
        # Thrust along body -z (FRD), rotated to NED by the Hamilton product, versus r() mapped to NED.
        thrust_dir_ned = rotate_by_quaternion(q, np.array([0.0, 0.0, -1.0]))
        expected_ned = frames.nwu_to_ned(frames.thrust_direction_nwu(phi, theta, psi))
        np.testing.assert_allclose(thrust_dir_ned, expected_ned, atol=1e-12)
        np.testing.assert_allclose(frames.thrust_direction_ned_from_quaternion(q), expected_ned, atol=1e-12)


def paper_acceleration_nwu(u: np.ndarray, mass_kg: float, g: float) -> np.ndarray:
    """v' = -g_vec + r(phi, theta, psi) (m g + u_F) / m, the paper's model (NWU)."""
    u_f, phi, theta, psi = u
    r = rot_z(psi) @ rot_y(theta) @ rot_x(phi) @ np.array([0.0, 0.0, 1.0])
    return -np.array([0.0, 0.0, g]) + r * (mass_kg * g + u_f) / mass_kg


def autopilot_acceleration_ned(
    setpoint: frames.AttitudeThrustSetpoint, mass_kg: float, g: float, hover: float
):
    """What a PX4-like vehicle does with the setpoint: force T/T_hover * m g along body -z, gravity +D."""
    force_n = setpoint.thrust_normalized / hover * mass_kg * g
    direction_ned = rotate_by_quaternion(np.array(setpoint.q_ned_frd), np.array([0.0, 0.0, -1.0]))
    return np.array([0.0, 0.0, g]) + direction_ned * force_n / mass_kg


def test_setpoint_reproduces_the_paper_model(rng: np.random.Generator) -> None:
    mass_kg, g, hover = 2.618, 9.81, 0.42
    for _ in range(N_SAMPLES):
        phi, theta, psi = random_paper_angles(rng)
        # Deviations small enough that T stays inside [0, 1] (no clip): |u_F| < m g (1/hover - 1).
        u = np.array([rng.uniform(-4.0, 4.0), phi, theta, psi])
        setpoint = frames.setpoint_from_paper_input(
            u, mass_kg=mass_kg, gravity_mps2=g, hover_thrust_normalized=hover
        )
        assert not setpoint.thrust_clipped
        np.testing.assert_allclose(
            autopilot_acceleration_ned(setpoint, mass_kg, g, hover),
            frames.nwu_to_ned(paper_acceleration_nwu(u, mass_kg, g)),
            atol=1e-12,
        )


def test_pitch_forward_accelerates_north() -> None:
    mass_kg, g, hover = 2.618, 9.81, 0.5
    u = np.array([0.0, 0.0, 0.2, 0.0])  # theta > 0 at psi = 0
    assert paper_acceleration_nwu(u, mass_kg, g)[0] > 0.0  # the paper's model: +x (North)
    assert frames.thrust_direction_nwu(0.0, 0.2, 0.0)[0] > 0.0
    setpoint = frames.setpoint_from_paper_input(
        u, mass_kg=mass_kg, gravity_mps2=g, hover_thrust_normalized=hover
    )
    assert autopilot_acceleration_ned(setpoint, mass_kg, g, hover)[0] > 0.0  # NED North
    # In FRD terms this is nose down: NED pitch < 0.
    assert frames.euler_ned_frd_from_quaternion(np.array(setpoint.q_ned_frd))[1] < 0.0


def test_positive_roll_accelerates_toward_minus_y_east() -> None:
    mass_kg, g, hover = 2.618, 9.81, 0.5
    u = np.array([0.0, 0.2, 0.0, 0.0])  # phi > 0
    assert paper_acceleration_nwu(u, mass_kg, g)[1] < 0.0  # toward -y (East)
    setpoint = frames.setpoint_from_paper_input(
        u, mass_kg=mass_kg, gravity_mps2=g, hover_thrust_normalized=hover
    )
    assert autopilot_acceleration_ned(setpoint, mass_kg, g, hover)[1] > 0.0  # NED East
    # Right wing down in FRD: NED roll > 0.
    assert frames.euler_ned_frd_from_quaternion(np.array(setpoint.q_ned_frd))[0] > 0.0


def test_positive_paper_yaw_turns_left_toward_west() -> None:
    # psi = +90 deg (NWU, counter-clockwise seen from above) faces West: NED yaw -90 deg; pitching forward
    # then accelerates West (+y NWU, -E NED).
    u = np.array([0.0, 0.0, 0.2, math.pi / 2])
    setpoint = frames.setpoint_from_paper_input(
        u, mass_kg=1.0, gravity_mps2=9.81, hover_thrust_normalized=0.5
    )
    yaw_ned = frames.euler_ned_frd_from_quaternion(np.array(setpoint.q_ned_frd))[2]
    assert yaw_ned == pytest.approx(-math.pi / 2, abs=1e-12)
    assert autopilot_acceleration_ned(setpoint, 1.0, 9.81, 0.5)[1] < 0.0


def test_hover_thrust_maps_to_zero_deviation_and_back(rng: np.random.Generator) -> None:
    mass_kg, g = 2.618, 9.81
    for hover in (0.3, 0.5, 0.71):
        assert frames.thrust_normalized_from_deviation(0.0, mass_kg, g, hover) == pytest.approx(
            hover, abs=1e-15
        )
        assert frames.thrust_deviation_from_normalized(hover, mass_kg, g, hover) == pytest.approx(
            0.0, abs=1e-12
        )
        # Linear: the full weight more doubles the thrust.
        assert frames.thrust_normalized_from_deviation(mass_kg * g, mass_kg, g, hover) == pytest.approx(
            2 * hover
        )
        for u_f in rng.uniform(-20.0, 20.0, size=50):
            t = frames.thrust_normalized_from_deviation(u_f, mass_kg, g, hover)
            assert frames.thrust_deviation_from_normalized(t, mass_kg, g, hover) == pytest.approx(
                u_f, abs=1e-9
            )


def test_thrust_clips_to_unit_interval_and_reports_it() -> None:
    mass_kg, g, hover = 2.618, 9.81, 0.5
    weight_n = mass_kg * g
    high = frames.setpoint_from_paper_input(
        np.array([2 * weight_n, 0, 0, 0]), mass_kg=mass_kg, gravity_mps2=g, hover_thrust_normalized=hover
    )
    assert (high.thrust_normalized, high.thrust_clipped) == (1.0, True)
    low = frames.setpoint_from_paper_input(
        np.array([-2 * weight_n, 0, 0, 0]), mass_kg=mass_kg, gravity_mps2=g, hover_thrust_normalized=hover
    )
    assert (low.thrust_normalized, low.thrust_clipped) == (0.0, True)
    # The paper's bound |u_F| <= 4 N stays far inside [0, 1] for a 2.618 kg vehicle at hover 0.5.
    inside = frames.setpoint_from_paper_input(
        np.array([4.0, 0, 0, 0]), mass_kg=mass_kg, gravity_mps2=g, hover_thrust_normalized=hover
    )
    assert not inside.thrust_clipped
    assert inside.thrust_normalized == pytest.approx(0.5 * (weight_n + 4.0) / weight_n)


def test_tilt_compensation_undoes_an_angle_boost(rng: np.random.Generator) -> None:
    # ArduPilot's angle boost divides by cos(tilt) = cos(phi) cos(theta); the compensated command times the
    # boost must give back the uncompensated thrust.
    for _ in range(100):
        phi, theta, psi = (rng.uniform(-0.6, 0.6) for _ in range(3))
        u = np.array([1.0, phi, theta, psi])
        plain = frames.setpoint_from_paper_input(
            u, mass_kg=2.0, gravity_mps2=9.81, hover_thrust_normalized=0.4
        )
        comp = frames.setpoint_from_paper_input(
            u, mass_kg=2.0, gravity_mps2=9.81, hover_thrust_normalized=0.4, tilt_compensation=True
        )
        cos_tilt = frames.thrust_direction_nwu(phi, theta, psi)[2]
        assert comp.thrust_normalized / cos_tilt == pytest.approx(plain.thrust_normalized, rel=1e-12)


@pytest.mark.parametrize(
    "bad",
    [np.zeros(3), np.zeros((2, 2)), np.array([np.nan, 0, 0, 0]), np.array([0, np.inf, 0, 0])],
)
def test_malformed_input_is_rejected(bad: np.ndarray) -> None:
    with pytest.raises(ValueError):
        frames.setpoint_from_paper_input(bad, mass_kg=1.0, gravity_mps2=9.81, hover_thrust_normalized=0.5)
