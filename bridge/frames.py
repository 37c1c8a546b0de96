"""Frames, attitude and thrust conventions between the paper's model and MAVLink: the one place they meet.

Frames
------
- World: the paper's NWU (x North, y West, z Up); MAVLink's local frame is NED (x North, y East, z Down).
  NWU -> NED is the rotation by pi about the x axis, C = diag(1, -1, -1), its own inverse:
  (x, y, z)_NWU -> (N, E, D) = (x, -y, -z).
- Body: the paper's FLU (Forward, Left, Up); MAVLink's body frame is FRD. FLU -> FRD is the same C.

Attitude
--------
The paper's UAV model (Example 2) is

    v' = -g_vec + r(phi, theta, psi) * F / m,      g_vec = [0, 0, g]  (NWU),   F = m*g + u_F,
    r = R_z(psi) R_y(theta) R_x(phi) e3
      = [cos(psi) sin(theta) cos(phi) + sin(psi) sin(phi),
         sin(psi) sin(theta) cos(phi) - cos(psi) sin(phi),
         cos(theta) cos(phi)],

i.e. r is the body z axis (FLU, up) in NWU for the ZYX Euler angles (phi, theta, psi) = (roll, pitch, yaw) of
the body FLU in NWU. Conjugating by C, R_NED<-FRD = C R_NWU<-FLU C = R_z(-psi) R_y(-theta) R_x(phi): the same
attitude has NED/FRD ZYX Euler angles (roll, pitch, yaw) = (phi, -theta, -psi).

SET_ATTITUDE_TARGET.q = [w, x, y, z] is the rotation from MAV_FRAME_LOCAL_NED to MAV_FRAME_BODY_FRD, i.e. the
body attitude in NED as PX4 keeps it (``matrix::Quatf(Eulerf(roll, pitch, yaw))``): v_NED = q * v_FRD * q^-1
with q = q_z(yaw) q_y(pitch) q_x(roll). Thrust acts along body -z (FRD), which is body +z (FLU): its direction
in NED is R(q) [0, 0, -1] = C r.

Thrust
------
SET_ATTITUDE_TARGET.thrust is collective thrust normalized to [0, 1]; PX4's MPC_THR_HOVER (ArduPilot's
MOT_THST_HOVER) is the normalized thrust that holds the vehicle. The bridge maps linearly (a documented
choice, see docs/field.md):

    T = T_hover * (m*g + u_F) / (m*g),      u_F = (T / T_hover - 1) * m*g,

then clips T to [0, 1]. ArduPilot multiplies the commanded throttle by 1 / cos(tilt) when ATC_ANGLE_BOOST is
on (``AC_AttitudeControl_Multi::get_throttle_boosted``, applied by GUIDED's thrust path); the paper's F
already acts along the tilted body axis, so for ArduPilot the bridge pre-multiplies by
cos(tilt) = cos(phi) cos(theta) = r_z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# NWU <-> NED (and FLU <-> FRD): rotation by pi about x; diagonal, so applying it is an elementwise product.
_NWU_NED_SIGNS = np.array([1.0, -1.0, -1.0])

# PX4/MAVSDK attitude + thrust setpoint: ignore the three body rates (bits 1, 2, 4), keep thrust and attitude.
TYPE_MASK_ATTITUDE_THRUST = 0b0000_0111
# ATTITUDE_TARGET_TYPEMASK bits the bridge must never set: throttle ignore (64), attitude ignore (128).
TYPE_MASK_THROTTLE_IGNORE = 64
TYPE_MASK_ATTITUDE_IGNORE = 128


EARTH_RADIUS_M = 6_371_000.0
"""Mean Earth radius: the flat-earth offset between two origins a few km apart is exact to ~1e-4 of it."""


def ned_offset_m(origin: tuple[float, float, float], common: tuple[float, float, float]) -> np.ndarray:
    """Where ``origin`` (lat, lon deg, alt AMSL m) lies in the local NED frame of ``common``, flat-earth (3,)."""
    lat, lon, alt = origin
    lat0, lon0, alt0 = common
    north = math.radians(lat - lat0) * EARTH_RADIUS_M
    east = math.radians((lon - lon0 + 180.0) % 360.0 - 180.0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return np.array([north, east, -(alt - alt0)])


def nwu_to_ned(vector_nwu: np.ndarray) -> np.ndarray:
    """A position/velocity/acceleration (3,) from NWU to NED: (x, y, z) -> (x, -y, -z)."""
    return np.asarray(vector_nwu, dtype=float) * _NWU_NED_SIGNS


def ned_to_nwu(vector_ned: np.ndarray) -> np.ndarray:
    """A vector (3,) from NED to NWU: (N, E, D) -> (N, -E, -D); the rotation is its own inverse."""
    return np.asarray(vector_ned, dtype=float) * _NWU_NED_SIGNS


def follower_state_nwu_from_local_position_ned(
    x_m: float, y_m: float, z_m: float, vx_mps: float, vy_mps: float, vz_mps: float
) -> np.ndarray:
    """The follower state x_i (6,) = [position (m); velocity (m/s)] in NWU from LOCAL_POSITION_NED."""
    position_ned_m = np.array([x_m, y_m, z_m], dtype=float)
    velocity_ned_mps = np.array([vx_mps, vy_mps, vz_mps], dtype=float)
    return np.concatenate([ned_to_nwu(position_ned_m), ned_to_nwu(velocity_ned_mps)])


def local_position_ned_from_follower_state_nwu(state_nwu: np.ndarray) -> tuple[float, ...]:
    """Inverse of `follower_state_nwu_from_local_position_ned`: (x, y, z, vx, vy, vz) in NED from x_i (6,)."""
    state_nwu = np.asarray(state_nwu, dtype=float).reshape(6)
    return (*nwu_to_ned(state_nwu[:3]), *nwu_to_ned(state_nwu[3:]))


def thrust_direction_nwu(phi_rad: float, theta_rad: float, psi_rad: float) -> np.ndarray:
    """The paper's r(phi, theta, psi) (3,): the unit body z axis (FLU up) in NWU."""
    c_phi, s_phi = math.cos(phi_rad), math.sin(phi_rad)
    c_theta, s_theta = math.cos(theta_rad), math.sin(theta_rad)
    c_psi, s_psi = math.cos(psi_rad), math.sin(psi_rad)
    return np.array(
        [
            c_psi * s_theta * c_phi + s_psi * s_phi,
            s_psi * s_theta * c_phi - c_psi * s_phi,
            c_theta * c_phi,
        ]
    )


def euler_ned_frd_from_paper(phi_rad: float, theta_rad: float, psi_rad: float) -> tuple[float, float, float]:
    """NED/FRD ZYX Euler angles (roll, pitch, yaw) in rad of the paper's attitude (phi, theta, psi)."""
    return phi_rad, -theta_rad, -psi_rad


def paper_euler_from_ned_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """The paper's (phi, theta, psi) in rad from NED/FRD ZYX Euler angles (inverse of the above)."""
    return roll_rad, -pitch_rad, -yaw_rad


def quaternion_from_euler_ned_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Unit quaternion [w, x, y, z] (4,) of the body FRD attitude in NED: q_z(yaw) q_y(pitch) q_x(roll)."""
    cr, sr = math.cos(roll_rad / 2.0), math.sin(roll_rad / 2.0)
    cp, sp = math.cos(pitch_rad / 2.0), math.sin(pitch_rad / 2.0)
    cy, sy = math.cos(yaw_rad / 2.0), math.sin(yaw_rad / 2.0)
    q = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    # The product of unit quaternions is unit up to rounding; normalize so the wire value is unit to float32.
    return q / np.linalg.norm(q)


def euler_ned_frd_from_quaternion(q_wxyz: np.ndarray) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) in rad, NED/FRD, of a quaternion [w, x, y, z] (normalized first).

    pitch is in [-pi/2, pi/2]; roll and yaw in (-pi, pi]. At pitch = +-pi/2 roll and yaw are not unique.
    """
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    roll_rad = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch_rad = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw_rad = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll_rad, pitch_rad, yaw_rad


def rotation_ned_from_frd(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) taking body FRD vectors to NED for the attitude quaternion [w, x, y, z]."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def thrust_direction_ned_from_quaternion(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit thrust direction (3,) in NED: body -z (FRD) rotated to NED, R(q) [0, 0, -1]."""
    return -rotation_ned_from_frd(q_wxyz)[:, 2]


def attitude_quaternion_ned_frd_from_paper(phi_rad: float, theta_rad: float, psi_rad: float) -> np.ndarray:
    """SET_ATTITUDE_TARGET.q [w, x, y, z] (4,) for the paper's attitude (phi, theta, psi) in rad."""
    return quaternion_from_euler_ned_frd(*euler_ned_frd_from_paper(phi_rad, theta_rad, psi_rad))


def paper_euler_from_quaternion_ned_frd(q_wxyz: np.ndarray) -> tuple[float, float, float]:
    """The paper's (phi, theta, psi) in rad from an ATTITUDE_QUATERNION / SET_ATTITUDE_TARGET q."""
    return paper_euler_from_ned_frd(*euler_ned_frd_from_quaternion(q_wxyz))


def thrust_normalized_from_deviation(
    thrust_deviation_n: float, mass_kg: float, gravity_mps2: float, hover_thrust_normalized: float
) -> float:
    """Unclipped normalized thrust T = T_hover * (m*g + u_F) / (m*g) for the deviation u_F in N."""
    weight_n = mass_kg * gravity_mps2
    return hover_thrust_normalized * (weight_n + thrust_deviation_n) / weight_n


def thrust_deviation_from_normalized(
    thrust_normalized: float, mass_kg: float, gravity_mps2: float, hover_thrust_normalized: float
) -> float:
    """The deviation from hover u_F in N of a normalized thrust T (inverse of the above)."""
    weight_n = mass_kg * gravity_mps2
    return (thrust_normalized / hover_thrust_normalized - 1.0) * weight_n


def clip_thrust_normalized(thrust_normalized: float) -> tuple[float, bool]:
    """(T clipped to [0, 1], whether it was clipped); a NaN is an error, not a clip."""
    if math.isnan(thrust_normalized):
        raise ValueError("normalized thrust is NaN")
    clipped = min(1.0, max(0.0, thrust_normalized))
    return clipped, clipped != thrust_normalized


@dataclass(frozen=True)
class AttitudeThrustSetpoint:
    """What one SET_ATTITUDE_TARGET carries, computed from the paper's input u = [u_F, phi, theta, psi]."""

    q_ned_frd: tuple[float, float, float, float]
    """Body FRD attitude in local NED, [w, x, y, z], unit."""
    thrust_normalized: float
    """Collective thrust in [0, 1] after any tilt compensation and the clip."""
    thrust_clipped: bool
    """True if the unclipped value was outside [0, 1]."""
    input_paper: tuple[float, float, float, float]
    """The input it was made from: (u_F in N, phi, theta, psi in rad)."""


def setpoint_from_paper_input(
    u: np.ndarray,
    *,
    mass_kg: float,
    gravity_mps2: float,
    hover_thrust_normalized: float,
    tilt_compensation: bool = False,
) -> AttitudeThrustSetpoint:
    """The attitude + thrust setpoint for the paper's input u (4,) = [u_F (N), phi, theta, psi (rad)].

    tilt_compensation multiplies T by cos(phi) cos(theta) before the clip, undoing an autopilot's 1/cos(tilt)
    angle boost (ArduPilot ATC_ANGLE_BOOST) so the thrust along the body axis stays m*g + u_F.
    Raises ValueError if u is not 4 finite numbers.
    """
    u = np.asarray(u, dtype=float)
    if u.shape != (4,):
        raise ValueError(f"input u must have shape (4,) = [u_F, phi, theta, psi], got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"input u must be finite, got {u.tolist()}")
    thrust_deviation_n, phi_rad, theta_rad, psi_rad = (float(v) for v in u)
    thrust = thrust_normalized_from_deviation(
        thrust_deviation_n, mass_kg, gravity_mps2, hover_thrust_normalized
    )
    if tilt_compensation:
        thrust *= math.cos(phi_rad) * math.cos(theta_rad)  # = r_z, the cosine of the tilt
    thrust_clipped, was_clipped = clip_thrust_normalized(thrust)
    q = attitude_quaternion_ned_frd_from_paper(phi_rad, theta_rad, psi_rad)
    return AttitudeThrustSetpoint(
        q_ned_frd=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        thrust_normalized=thrust_clipped,
        thrust_clipped=was_clipped,
        input_paper=(thrust_deviation_n, phi_rad, theta_rad, psi_rad),
    )


def ground_idle_setpoint(weight_n: float, yaw_paper_rad: float = 0.0) -> AttitudeThrustSetpoint:
    """Level attitude at the given paper yaw with zero thrust (the motors at the autopilot's idle): the vehicle
    stays on the ground. u = [-m g, 0, 0, psi], F = 0."""
    q = attitude_quaternion_ned_frd_from_paper(0.0, 0.0, yaw_paper_rad)
    return AttitudeThrustSetpoint(
        q_ned_frd=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        thrust_normalized=0.0,
        thrust_clipped=False,
        input_paper=(-weight_n, 0.0, 0.0, yaw_paper_rad),
    )


def level_hover_setpoint(
    hover_thrust_normalized: float, yaw_paper_rad: float = 0.0
) -> AttitudeThrustSetpoint:
    """Level attitude at the given paper yaw psi with hover thrust: u = [0, 0, 0, psi]."""
    q = attitude_quaternion_ned_frd_from_paper(0.0, 0.0, yaw_paper_rad)
    return AttitudeThrustSetpoint(
        q_ned_frd=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        thrust_normalized=hover_thrust_normalized,
        thrust_clipped=False,
        input_paper=(0.0, 0.0, 0.0, yaw_paper_rad),
    )
