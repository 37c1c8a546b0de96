"""PX4's multicopter position controller as used in the auto modes (Takeoff, Hold, Land, Return), simplified:
a P loop on position gives a velocity command with PX4-like speed limits, a P loop on velocity gives an
acceleration with acceleration and tilt limits, turned into attitude + normalized thrust. Pure functions.

Equations (NED, g along +z): v_cmd = K_P (p_target - p), limited; a_cmd = K_V (v_cmd - v), limited;
thrust acceleration f = a_cmd - g e_z; body z axis along -f at heading yaw; thrust u = |f| u_hover / g.
"""

from __future__ import annotations

import math

import numpy as np

from sim.vehicle.params import ParamStore
from sim.vehicle.physics import Actuation, VehicleState, quat_from_rotation_matrix

K_P_XY = 0.95  # MPC_XY_P
K_P_Z = 1.0  # MPC_Z_P
K_V_XY = 1.8  # MPC_XY_VEL_P_ACC
K_V_Z = 4.0  # MPC_Z_VEL_P_ACC
ACC_UP_MAX = 4.0  # MPC_ACC_UP_MAX [m/s^2]
ACC_DOWN_MAX = 3.0  # MPC_ACC_DOWN_MAX [m/s^2]


def velocity_control(
    velocity_cmd_ned: np.ndarray,
    state: VehicleState,
    yaw_rad: float,
    gravity_mps2: float,
    hover_thrust: float,
    acc_hor_max: float,
    tilt_max_rad: float,
) -> Actuation:
    """Attitude and thrust that track a velocity command (P on velocity, acceleration limits), pure.

    The commanded acceleration a_cmd is turned into the thrust acceleration f = a_cmd - g e_z; the body z axis
    is aligned with -f, the heading kept at yaw_rad, and the thrust is |f| u_hover / g (u_hover: what the
    controller believes, MPC_THR_HOVER).
    """
    g = gravity_mps2
    err = velocity_cmd_ned - state.velocity_ned_mps
    a_xy = K_V_XY * err[:2]
    a_z = min(ACC_DOWN_MAX, max(-ACC_UP_MAX, K_V_Z * err[2]))
    f_up = g - a_z  # vertical thrust acceleration needed, >= g - ACC_DOWN_MAX > 0
    a_xy_limit = min(acc_hor_max, f_up * math.tan(tilt_max_rad))
    norm_xy = math.hypot(a_xy[0], a_xy[1])
    if norm_xy > a_xy_limit:
        a_xy = a_xy * (a_xy_limit / norm_xy)
    f = np.array([a_xy[0], a_xy[1], a_z - g])  # thrust acceleration in NED (points up: negative z)
    mag = math.sqrt(float(f @ f))
    b3 = -f / mag  # body down axis in NED
    heading = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    b2 = np.cross(b3, heading)
    b2 /= math.sqrt(float(b2 @ b2))
    b1 = np.cross(b2, b3)
    q = quat_from_rotation_matrix(np.column_stack((b1, b2, b3)))
    thrust = min(1.0, max(0.0, mag * hover_thrust / g))
    return Actuation(q, thrust)


def position_velocity_command(
    target_ned: np.ndarray, state: VehicleState, max_xy: float, max_up: float, max_down: float
) -> np.ndarray:
    """Velocity command of the P position loop with PX4-like speed limits, shape (3,)."""
    err = target_ned - state.position_ned_m
    v_xy = K_P_XY * err[:2]
    norm_xy = math.hypot(v_xy[0], v_xy[1])
    if norm_xy > max_xy:
        v_xy = v_xy * (max_xy / norm_xy)
    v_z = min(max_down, max(-max_up, K_P_Z * err[2]))
    return np.array([v_xy[0], v_xy[1], v_z])


def landing_speed(height_m: float, params: ParamStore) -> float:
    """PX4 landing speed [m/s, down] over the height above home: MPC_Z_V_AUTO_DN down to MPC_LAND_SPEED.

    Linear in between MPC_LAND_ALT2 and MPC_LAND_ALT1.
    """
    fast, slow = params.get("MPC_Z_V_AUTO_DN"), params.get("MPC_LAND_SPEED")
    alt1, alt2 = params.get("MPC_LAND_ALT1"), params.get("MPC_LAND_ALT2")
    if height_m >= alt1:
        return fast
    if height_m <= alt2 or alt1 <= alt2:
        return slow
    return slow + (fast - slow) * (height_m - alt2) / (alt1 - alt2)
