"""Truth model of the simulated PX4-like multicopter: translational dynamics driven by attitude and thrust.

Pure functions and frozen values only: no sockets, no clocks; time enters as ``dt_s``.

Frames: world = local NED (x North, y East, z Down), body = FRD (x Forward, y Right, z Down). A quaternion
``q = [w, x, y, z]`` is the rotation from NED to body, i.e. ``R(q)`` maps body vectors into NED (the MAVLink
SET_ATTITUDE_TARGET / ATTITUDE_QUATERNION convention).

Equations::

    p' = v                                               position_ned_m, velocity_ned_mps
    v' = g_ned + R(q_actual) @ [0, 0, -F/m]              g_ned = [0, 0, +g]; thrust acts along body -z
    F  = m g u / u_hover                                 u: normalized collective thrust in [0, 1],
                                                         u_hover = MPC_THR_HOVER
    =>  v' = [0, 0, g] - (g u / u_hover) * R(q_actual)[:, 2]     (the mass cancels)

With linear drag (``drag_per_s`` k > 0, PX4 SIH's ``SIH_KDV / SIH_MASS``) the acceleration gets ``- k v``.

The largest thrust is therefore ``F_max = m g / u_hover`` (u = 1): 2 m g for the default hover thrust 0.5.

Attitude response: ``q_actual`` follows the commanded attitude ``q_cmd`` with a first-order lag of time
constant ``tau`` acting on the rotation itself (not on Euler angles): the rotation error shrinks along the
geodesic (great circle) as ``exp(-t / tau)``, i.e.
``q_actual(t) = slerp(q_actual(0), q_cmd, 1 - exp(-t / tau))`` for a constant command. With ``tau = 0`` the
commanded attitude is applied instantly.

Integration: with ``tau = 0`` and no commanded body rates, attitude and thrust are constant over a step, so
the acceleration is constant and the update ``v += a dt; p += v dt + a dt^2 / 2`` is exact. Otherwise the step
is cut into substeps of at most ``MAX_SUBSTEP_S`` (2 ms); inside each, the acceleration is evaluated at the
substep's midpoint attitude (known in closed form) and held (midpoint rule, second order, unconditionally
stable since the translational part has no feedback).

Ground contact (a flat ground at NED down coordinate ``ground_down_m``; ``None`` disables it): when the
vehicle is at the ground (``p_d >= ground_down_m``) and its net vertical acceleration points down, into the
ground (``a_d >= 0``), it rests: ``p_d`` is clamped to the ground and the whole velocity is zero (no sliding).
It lifts off as soon as the net acceleration points up. A vehicle reaching the ground in flight stops there (a
fully inelastic impact, found at the exact crossing time of the constant-acceleration parabola).

PX4 SIH's fake ground (``fake_ground``, ``src/modules/sih/sih.cpp`` ``equations_of_motion``): while the vehicle
rests on the ground as above, judged at its *actual* attitude, SIH zeroes the body rates and integrates nothing,
so the attitude is frozen: a vehicle that tilted while its thrust briefly exceeded its weight and then sank back
stays tilted, and lifts off only once ``(g u / u_hover) cos(tilt) > g``.

Drag (``drag_per_s`` > 0) is integrated in substeps of at most ``MAX_SUBSTEP_S`` with the acceleration at the
substep's midpoint velocity (second order), since the exact exponential solution has no closed-form ground
crossing; with ``drag_per_s`` = 0 and no fake ground the integration is exactly the one above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

MAX_SUBSTEP_S = 0.002
"""Longest substep used when the attitude changes within a step (attitude lag or commanded body rates)."""

_GROUND_EPS_M = 1e-9
"""Distance to the ground below which the vehicle counts as touching it (absorbs rounding)."""


# ----------------------------------------------------------------------------------------------------------
# Quaternion helpers, all [w, x, y, z], NED -> FRD (body attitude)
# ----------------------------------------------------------------------------------------------------------


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with a non-negative scalar part (q and -q are the same rotation), shape (4,)."""
    q = np.asarray(q, dtype=float)
    n = math.sqrt(float(q @ q))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError("quaternion has no direction (zero or non-finite norm)")
    q = q / n
    return -q if q[0] < 0.0 else q


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (apply b first, then a), shape (4,)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse rotation of a unit quaternion, shape (4,)."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_to_rotation_matrix(q: np.ndarray) -> np.ndarray:
    """R (3, 3) mapping body FRD vectors into NED for the attitude q."""
    w, x, y, z = q
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def body_z_axis_ned(q: np.ndarray) -> np.ndarray:
    """Third column of R(q): the body down axis expressed in NED, shape (3,)."""
    w, x, y, z = q
    return np.array([2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)])


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Attitude from Tait-Bryan angles in the aerospace ZYX order (yaw, then pitch, then roll), shape (4,).

    Positive roll is right wing down, positive pitch is nose up, positive yaw is clockwise seen from above.
    """
    cr, sr = math.cos(roll_rad / 2.0), math.sin(roll_rad / 2.0)
    cp, sp = math.cos(pitch_rad / 2.0), math.sin(pitch_rad / 2.0)
    cy, sy = math.cos(yaw_rad / 2.0), math.sin(yaw_rad / 2.0)
    return quat_normalize(
        np.array(
            [
                cr * cp * cy + sr * sp * sy,
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
            ]
        )
    )


def quat_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of the attitude q, ZYX order; pitch is clamped to [-pi/2, pi/2]."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sin_pitch = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(sin_pitch)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Exponential map: the rotation of angle |rotvec| about rotvec's direction, shape (4,)."""
    angle = math.sqrt(float(rotvec @ rotvec))
    if angle < 1e-12:
        # first-order expansion keeps tiny rotations exact to rounding
        return quat_normalize(np.array([1.0, rotvec[0] / 2.0, rotvec[1] / 2.0, rotvec[2] / 2.0]))
    s = math.sin(angle / 2.0) / angle
    return np.array([math.cos(angle / 2.0), rotvec[0] * s, rotvec[1] * s, rotvec[2] * s])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Logarithmic map of a unit quaternion along the shortest rotation: axis * angle, shape (3,)."""
    q = q if q[0] >= 0.0 else -q
    v = np.asarray(q[1:], dtype=float)
    sin_half = math.sqrt(float(v @ v))
    if sin_half < 1e-12:
        return 2.0 * v
    angle = 2.0 * math.atan2(sin_half, float(q[0]))
    return v * (angle / sin_half)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Rotation a fraction s of the way from q0 to q1 along the shortest geodesic, shape (4,)."""
    delta = quat_multiply(quat_conjugate(q0), q1)  # rotation from q0 to q1, in q0's body axes
    return quat_normalize(quat_multiply(q0, quat_from_rotvec(s * quat_to_rotvec(delta))))


def lagged_attitude(q_actual: np.ndarray, q_cmd: np.ndarray, dt_s: float, lag_s: float) -> np.ndarray:
    """Exact solution of the first-order rotation lag after dt_s under a constant command, shape (4,)."""
    if lag_s <= 0.0:
        return q_cmd
    return quat_slerp(q_actual, q_cmd, 1.0 - math.exp(-dt_s / lag_s))


def lag_body_rates(q_actual: np.ndarray, q_cmd: np.ndarray, lag_s: float) -> np.ndarray:
    """Body angular velocity (rad/s, FRD) of the lag response at the current instant, shape (3,).

    d/dt of ``slerp(q, q_cmd, 1 - exp(-t/tau))`` at t = 0 is a rotation about the error axis at
    ``angle / tau``.
    """
    if lag_s <= 0.0:
        return np.zeros(3)
    return quat_to_rotvec(quat_multiply(quat_conjugate(q_actual), q_cmd)) / lag_s


# ----------------------------------------------------------------------------------------------------------
# Parameters, state, actuation
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PhysicsParams:
    """Constants of the truth model; change one with ``dataclasses.replace`` (e.g. a new MPC_THR_HOVER)."""

    mass_kg: float = 2.618
    """Vehicle mass; only sets the force scale (F = m g u / u_hover), the kinematics do not depend on it."""
    gravity_mps2: float = 9.81
    """Gravitational acceleration g (acts along +z NED)."""
    hover_thrust: float = 0.5
    """Normalized thrust that balances gravity (PX4's MPC_THR_HOVER); in (0, 1]."""
    attitude_lag_s: float = 0.0
    """Time constant of the first-order attitude response; 0 applies the commanded attitude instantly."""
    ground_down_m: float | None = 0.0
    """NED down coordinate of a flat ground; None: no ground at all (free fall is unbounded)."""
    drag_per_s: float = 0.0
    """Linear drag per unit mass k [1/s]: v' gets -k v (PX4 SIH: SIH_KDV / SIH_MASS); 0: no drag."""
    fake_ground: bool = False
    """PX4 SIH's ground: while resting on it (the net vertical acceleration into the ground at the *actual*
    attitude) the attitude is frozen and the body rates are zero, so a vehicle tilted on the ground stays
    tilted until its vertical thrust alone exceeds its weight."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mass_kg) and self.mass_kg > 0.0):
            raise ValueError(f"mass_kg must be a positive number, got {self.mass_kg!r}")
        if not (math.isfinite(self.gravity_mps2) and self.gravity_mps2 > 0.0):
            raise ValueError(f"gravity_mps2 must be a positive number, got {self.gravity_mps2!r}")
        if not (math.isfinite(self.hover_thrust) and 0.0 < self.hover_thrust <= 1.0):
            raise ValueError(f"hover_thrust must be in (0, 1], got {self.hover_thrust!r}")
        if not (math.isfinite(self.attitude_lag_s) and self.attitude_lag_s >= 0.0):
            raise ValueError(f"attitude_lag_s must be >= 0, got {self.attitude_lag_s!r}")
        if self.ground_down_m is not None and not math.isfinite(self.ground_down_m):
            raise ValueError(f"ground_down_m must be finite or None, got {self.ground_down_m!r}")
        if not (math.isfinite(self.drag_per_s) and 0.0 <= self.drag_per_s <= 100.0):
            raise ValueError(f"drag_per_s must be in [0, 100], got {self.drag_per_s!r}")

    @property
    def max_thrust_n(self) -> float:
        """Thrust at u = 1: m g / u_hover."""
        return self.mass_kg * self.gravity_mps2 / self.hover_thrust


@dataclass(frozen=True)
class VehicleState:
    """Kinematic state of the vehicle. Arrays are never mutated in place (values in, values out)."""

    position_ned_m: np.ndarray
    """(3,) position in local NED [m]."""
    velocity_ned_mps: np.ndarray
    """(3,) velocity in local NED [m/s]."""
    attitude_q: np.ndarray
    """(4,) actual attitude [w, x, y, z], NED -> FRD."""
    on_ground: bool = False
    """True while resting on the ground (contact with a net downward acceleration)."""

    @staticmethod
    def initial(
        position_ned_m: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
        velocity_ned_mps: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        params: PhysicsParams | None = None,
    ) -> VehicleState:
        """A level vehicle at a position; below-ground positions are lifted to the ground (resting)."""
        p = np.array(position_ned_m, dtype=float)
        v = np.array(velocity_ned_mps, dtype=float)
        on_ground = False
        ground = None if params is None else params.ground_down_m
        if ground is not None and p[2] >= ground - _GROUND_EPS_M and v[2] >= 0.0:
            p[2] = ground
            v = np.zeros(3)  # starts resting (a disarmed vehicle has no thrust)
            on_ground = True
        return VehicleState(p, v, quat_from_euler(0.0, 0.0, yaw_rad), on_ground)


@dataclass(frozen=True)
class Actuation:
    """What the attitude controller is asked to hold: attitude (or body rates) and collective thrust."""

    attitude_q: np.ndarray
    """(4,) commanded attitude [w, x, y, z]; with body rates set, the attitude they start from."""
    thrust: float
    """Normalized collective thrust; clipped to [0, 1] when applied."""
    body_rates_radps: np.ndarray | None = None
    """(3,) commanded body rates FRD [rad/s] (the commanded attitude rotates at them); None: hold it."""


def specific_thrust_mps2(thrust: float, params: PhysicsParams) -> float:
    """Thrust per unit mass F/m = g u / u_hover for the normalized thrust u (clipped to [0, 1])."""
    u = min(1.0, max(0.0, thrust))
    return params.gravity_mps2 * u / params.hover_thrust


def acceleration_ned(attitude_q: np.ndarray, thrust: float, params: PhysicsParams) -> np.ndarray:
    """v' = [0, 0, g] - (g u / u_hover) R(q)[:, 2], shape (3,) [m/s^2]."""
    a = -specific_thrust_mps2(thrust, params) * body_z_axis_ned(attitude_q)  # thrust along body -z
    a[2] += params.gravity_mps2  # gravity along +z NED
    return a


# ----------------------------------------------------------------------------------------------------------
# Integration
# ----------------------------------------------------------------------------------------------------------


def _first_ground_crossing(p_d: float, v_d: float, a_d: float, ground: float, dt: float) -> float | None:
    """Earliest t in (0, dt] with p_d + v_d t + a_d t^2 / 2 = ground, starting above it; None if none."""
    c = p_d - ground  # <= 0: above the ground
    roots: list[float] = []
    if abs(a_d) < 1e-12:
        if v_d > 0.0:
            roots.append(-c / v_d)
    else:
        disc = v_d * v_d - 2.0 * a_d * c
        if disc < 0.0:
            return None
        sq = math.sqrt(disc)
        # numerically stable pair of roots of (a/2) t^2 + v t + c = 0
        qq = -0.5 * (v_d + math.copysign(sq, v_d)) if v_d != 0.0 else -0.5 * sq
        if qq != 0.0:
            roots.append(c / qq)
        roots.append(qq / (0.5 * a_d))
    candidates = [t for t in roots if 1e-15 < t <= dt]
    return min(candidates) if candidates else None


def constant_acceleration_motion(
    p: np.ndarray, v: np.ndarray, a: np.ndarray, dt: float, ground: float | None
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Exact motion under a constant acceleration for dt with the ground rule -> (p, v, on_ground).

    NED (``ground`` is the ground's down coordinate, None for no ground). The reference simulation's truth plant
    uses it too (``sim.world.dynamics``), so the two worlds have one ground.
    """
    if ground is None:
        return p + v * dt + a * (0.5 * dt * dt), v + a * dt, False
    if p[2] >= ground - _GROUND_EPS_M and v[2] >= -_GROUND_EPS_M:
        # touching the ground and not moving up: an impact stops any downward motion
        if a[2] >= 0.0:
            p_rest = p.copy()
            p_rest[2] = ground
            return p_rest, np.zeros(3), True  # rests: no sliding
        p = p.copy()
        p[2] = ground
        if v[2] > 0.0:
            v = np.zeros(3)  # the impact ends the downward motion before lifting off again
        # lifts off: the net acceleration points up and the vertical speed is ~0, so no further crossing
        return p + v * dt + a * (0.5 * dt * dt), v + a * dt, False
    if p[2] > ground:
        p = p.copy()
        p[2] = ground  # moving up from (rounding-level) inside the ground: start exactly at it
    t_hit = _first_ground_crossing(float(p[2]), float(v[2]), float(a[2]), ground, dt)
    if t_hit is None:
        return p + v * dt + a * (0.5 * dt * dt), v + a * dt, False
    p_hit = p + v * t_hit + a * (0.5 * t_hit * t_hit)
    p_hit[2] = ground
    # fully inelastic impact, then the remaining time starts at rest on the ground
    return constant_acceleration_motion(p_hit, np.zeros(3), a, dt - t_hit, ground)


def advance(
    state: VehicleState, actuation: Actuation, dt_s: float, params: PhysicsParams
) -> tuple[VehicleState, Actuation]:
    """Integrate the truth model for dt_s under a held actuation.

    Returns the new state and the actuation at the end of the step (the commanded attitude moves only when
    body rates are commanded). Exact for zero lag without body rates; otherwise midpoint substeps of <= 2 ms.
    """
    if dt_s < 0.0 or not math.isfinite(dt_s):
        raise ValueError(f"dt_s must be finite and >= 0, got {dt_s!r}")
    if dt_s == 0.0:
        return state, actuation
    lag = params.attitude_lag_s
    rates = actuation.body_rates_radps
    ground = params.ground_down_m
    q_cmd = actuation.attitude_q
    if params.fake_ground or params.drag_per_s > 0.0:
        return _advance_substeps(state, actuation, dt_s, params)
    if rates is None and (lag == 0.0 or np.array_equal(state.attitude_q, q_cmd)):
        # attitude and thrust constant over the step: the acceleration is constant, integrate exactly
        a = acceleration_ned(q_cmd, actuation.thrust, params)
        p, v, on_ground = constant_acceleration_motion(
            state.position_ned_m, state.velocity_ned_mps, a, dt_s, ground
        )
        return VehicleState(p, v, q_cmd, on_ground), actuation
    n = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
    h = dt_s / n
    p, v, q = state.position_ned_m, state.velocity_ned_mps, state.attitude_q
    on_ground = state.on_ground
    step_rotation = None if rates is None else quat_from_rotvec(rates * h)
    half_rotation = None if rates is None else quat_from_rotvec(rates * (h / 2.0))
    for _ in range(n):
        q_cmd_mid = q_cmd if half_rotation is None else quat_multiply(q_cmd, half_rotation)
        q_mid = lagged_attitude(q, q_cmd_mid, h / 2.0, lag)  # closed-form attitude at the substep midpoint
        a = acceleration_ned(q_mid, actuation.thrust, params)
        p, v, on_ground = constant_acceleration_motion(p, v, a, h, ground)
        q = lagged_attitude(q, q_cmd_mid, h, lag)
        if step_rotation is not None:
            q_cmd = quat_normalize(quat_multiply(q_cmd, step_rotation))
    if lag == 0.0:
        q = q_cmd
    return VehicleState(p, v, quat_normalize(q), on_ground), replace(actuation, attitude_q=q_cmd)


def frozen_on_fake_ground(state: VehicleState, thrust: float, params: PhysicsParams) -> bool:
    """True while SIH's fake ground holds the vehicle: touching the ground, not moving up, and the thrust at the
    actual attitude not lifting it (``fake_ground`` only)."""
    ground = params.ground_down_m
    if not params.fake_ground or ground is None:
        return False
    p_d, v_d = float(state.position_ned_m[2]), float(state.velocity_ned_mps[2])
    if p_d < ground - _GROUND_EPS_M or v_d < -_GROUND_EPS_M:
        return False
    return float(acceleration_ned(state.attitude_q, thrust, params)[2]) >= 0.0


def _advance_substeps(
    state: VehicleState, actuation: Actuation, dt_s: float, params: PhysicsParams
) -> tuple[VehicleState, Actuation]:
    """``advance`` with drag and / or SIH's fake ground: midpoint substeps of <= MAX_SUBSTEP_S."""
    n = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
    h = dt_s / n
    lag, rates, ground, k = params.attitude_lag_s, actuation.body_rates_radps, params.ground_down_m, params.drag_per_s
    p, v, q, q_cmd = state.position_ned_m, state.velocity_ned_mps, state.attitude_q, actuation.attitude_q
    on_ground = state.on_ground
    step_rotation = None if rates is None else quat_from_rotvec(rates * h)
    half_rotation = None if rates is None else quat_from_rotvec(rates * (h / 2.0))
    for _ in range(n):
        q_cmd_mid = q_cmd if half_rotation is None else quat_multiply(q_cmd, half_rotation)
        frozen = frozen_on_fake_ground(VehicleState(p, v, q, on_ground), actuation.thrust, params)
        if frozen:
            # SIH integrates nothing on its ground: position, attitude and (zero) velocity stay
            p = p.copy()
            p[2] = ground
            v, on_ground = np.zeros(3), True
        else:
            q_mid = lagged_attitude(q, q_cmd_mid, h / 2.0, lag)
            a_thrust = acceleration_ned(q_mid, actuation.thrust, params)
            v_mid = v + (a_thrust - k * v) * (h / 2.0)  # drag at the substep's midpoint velocity
            p, v, on_ground = constant_acceleration_motion(p, v, a_thrust - k * v_mid, h, ground)
            q = lagged_attitude(q, q_cmd_mid, h, lag)
        if step_rotation is not None:
            q_cmd = quat_normalize(quat_multiply(q_cmd, step_rotation))
        if lag == 0.0 and not frozen:
            q = q_cmd
    return VehicleState(p, v, quat_normalize(q), on_ground), replace(actuation, attitude_q=q_cmd)


def quat_from_rotation_matrix(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] of a rotation matrix R (3, 3) mapping body to NED (Shepperd's method)."""
    m = np.asarray(rot, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    return quat_normalize(q)
