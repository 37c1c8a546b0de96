"""Follower prediction models of the form (1), and the two examples' followers.

Eq. (1): x_i = [x_{i,1}; ...; x_{i,r}] in R^{r n}, with chained integrators
    x_{i,l}' = x_{i,l+1}            (l = 1 .. r-1)
    x_{i,r}' = f_i(x_i) + G_i(x_i) u_i,    y_i = x_{i,1}.
The MPC (problem 16) and the fallback (Lemma 1, eq. 17) only need the highest derivative
``a_i(x, u) = x_{i,r}'``, so a model exposes that map, written once over a small "ops" namespace so the same
expression builds a CasADi graph and evaluates in numpy. Example 2's UAV is not affine in u (thrust direction
r(u_eta) times thrust), so a model also provides the two input maps Lemma 1 needs:
``invert(x, a_des)``, the input that realises a desired highest derivative (G^{-1} in eq. 17b), and
``steepest_input(x, s)``, the box-constrained input that makes s^T a(x, u) smallest (used to decide whether the
Lyapunov constraint (16g) is feasible at all, and to repair eq. 17 where its saturation breaks (16g)).

These are prediction models (what flies on the agent). The truth models live apart in ``sim/world/dynamics.py`` on
purpose, so a model mismatch stays visible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np


class NumpyOps:
    """numpy spelling of the few operations the models use."""

    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)

    @staticmethod
    def stack(items: list[Any]) -> np.ndarray:
        return np.array([float(v) for v in items])


class CasadiOps:
    """CasADi spelling of the same operations (imported lazily: the leader must not import CasADi)."""

    def __init__(self) -> None:
        import casadi as ca

        self.sin = ca.sin
        self.cos = ca.cos
        self._ca = ca

    def stack(self, items: list[Any]) -> Any:
        return self._ca.vertcat(*items)


NUMPY_OPS = NumpyOps()


@dataclass(frozen=True, eq=False)
class FollowerModel:
    """A follower of the form (1).

    Attributes:
        name: model identifier used in scenarios.
        order: r, the number of chained integrators.
        output_dim: n, the dimension of y_i and of each segment x_{i,l}.
        input_dim: m, the dimension of u_i (n for eq. 1 proper; 4 for the UAV).
        input_lower: (m,) lower input bounds (eq. 3, stored as the bound itself, e.g. -3).
        input_upper: (m,) upper input bounds.
    """

    name: str
    order: int
    output_dim: int
    input_dim: int
    input_lower: np.ndarray
    input_upper: np.ndarray

    @property
    def attitude_inputs(self) -> tuple[int, ...]:
        """Indices of the inputs an autopilot reaches through its attitude response (a lag); none by default."""
        return ()

    @property
    def state_dim(self) -> int:
        """r*n."""
        return self.order * self.output_dim

    def highest_derivative(self, x: Any, u: Any, ops: Any = NUMPY_OPS) -> Any:
        """x_{i,r}' = f_i(x) + G_i(x) u, (n,)."""
        raise NotImplementedError

    def invert(self, x: np.ndarray, desired_highest_derivative: np.ndarray) -> np.ndarray:
        """The unsaturated input v with highest_derivative(x, v) = desired (G^{-1}(...) of eq. 17b)."""
        raise NotImplementedError

    def steepest_input(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        """argmin over the input box of s^T highest_derivative(x, u)."""
        raise NotImplementedError

    def saturate(self, v: np.ndarray) -> np.ndarray:
        """sat(v, u_lower, u_upper) of eq. (17a): componentwise clipping (chi_j v_j in the paper's notation)."""
        return np.minimum(np.maximum(v, self.input_lower), self.input_upper)


@dataclass(frozen=True, eq=False)
class AffineScalarFollower(FollowerModel):
    """Example 1's third-order scalar followers: x_r' = f(x) + u (G = 1)."""

    drift: str = ""

    def highest_derivative(self, x: Any, u: Any, ops: Any = NUMPY_OPS) -> Any:
        return ops.stack([self._f(x, ops) + u[0]])

    def _f(self, x: Any, ops: Any) -> Any:
        x1, x2, x3 = x[0], x[1], x[2]
        if self.drift == "ex1_follower1":
            return x1 * x2 + x3 - x1**3  # f_1 = x11 x12 + x13 - x11^3
        if self.drift == "ex1_follower2":
            return x1 * ops.sin(x2) + ops.cos(x3) ** 2  # f_2 = x21 sin(x22) + cos^2(x23)
        if self.drift == "ex1_follower3":
            return -0.5 * (x1 + x2 - 1.0) ** 2 * (x3 - 1.0)  # f_3 = -1/2 (x31 + x32 - 1)^2 (x33 - 1)
        raise ValueError(f"unknown drift {self.drift!r}")

    def invert(self, x: np.ndarray, desired_highest_derivative: np.ndarray) -> np.ndarray:
        return np.array([desired_highest_derivative[0] - float(self._f(x, NUMPY_OPS))])

    def steepest_input(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        # s^T (f + u) is linear in u: the box vertex opposite to s.
        return np.where(s >= 0.0, self.input_lower, self.input_upper).astype(float)


def thrust_direction(phi: Any, theta: Any, psi: Any, ops: Any = NUMPY_OPS) -> Any:
    """r(u_eta) of Example 2: the body z axis in the world frame, R_z(psi) R_y(theta) R_x(phi) e_3."""
    return ops.stack(
        [
            ops.cos(psi) * ops.sin(theta) * ops.cos(phi) + ops.sin(psi) * ops.sin(phi),
            ops.sin(psi) * ops.sin(theta) * ops.cos(phi) - ops.cos(psi) * ops.sin(phi),
            ops.cos(theta) * ops.cos(phi),
        ]
    )


@dataclass(frozen=True, eq=False)
class UavTranslationalModel(FollowerModel):
    """Example 2: zeta' = v, v' = -g e_3 + r(u_eta) (m g + u_F) / m.

    State [position (3); velocity (3)] in the paper's world frame (x North, y West, z Up); input
    u = [u_F (N), phi, theta, psi (rad)]. u_F is the thrust deviation from hover (docs/paper-notes.md: the
    paper's bound |u_F| <= 4 N cannot hold a 2.618 kg vehicle up, so F = m g + u_F).
    """

    mass_kg: float = 2.618
    gravity_mps2: float = 9.81
    linear_drag_per_s: float = 0.0
    """k_d: a linear drag -k_d v on the acceleration (beyond the paper, whose model has none: 0 there). Real
    airframes and PX4 SIH (``SIH_KDV`` / ``SIH_MASS``, 1 1/s by default) have one; unmodelled, it is a
    velocity-dependent disturbance that a constant bias estimate only follows on average (docs/vehicle.md)."""

    @property
    def attitude_inputs(self) -> tuple[int, ...]:
        """phi, theta, psi: the attitude follows its setpoint with the autopilot's lag; u_F acts directly."""
        return (1, 2, 3)

    def highest_derivative(self, x: Any, u: Any, ops: Any = NUMPY_OPS) -> Any:
        thrust_n = self.mass_kg * self.gravity_mps2 + u[0]
        direction = thrust_direction(u[1], u[2], u[3], ops)
        gravity = ops.stack([0.0, 0.0, -self.gravity_mps2])
        acceleration = gravity + direction * (thrust_n / self.mass_kg)
        if self.linear_drag_per_s == 0.0:
            return acceleration  # the paper's model, bit for bit
        return acceleration - self.linear_drag_per_s * ops.stack([x[3], x[4], x[5]])

    def invert(self, x: np.ndarray, desired_highest_derivative: np.ndarray) -> np.ndarray:
        """Thrust and attitude (yaw 0) that realise ``desired`` when they can, and come closest when they cannot.

        The wanted thrust vector is T = m (a + g e3). When it points up (T_z >= 0) it is realised exactly: thrust
        |T| along r = T / |T|. When it points down (a wanted vertical acceleration below -g) no thrust can realise
        it: a multirotor cannot pull down. Then the body axis r is T mirrored into the upper half space,
        (T_x, T_y, -T_z) / |T| (the horizontal part of the wish keeps its direction; the further down the wish
        points, the more level the vehicle), and the thrust is F = r . T, the thrust along r closest to the wish:
        it falls as the wish points further down (a vehicle further above never gets more thrust), is negative
        once the wish points more down than sideways (saturated to the lower bound), and meets |T| at T_z = 0.
        """
        # Thrust vector m (a + g e3); its norm is the total thrust, its direction fixes roll and pitch at
        # yaw psi = 0 (the middle of the yaw box: yaw does not enter the translational error).
        wanted = desired_highest_derivative + np.array([0.0, 0.0, self.gravity_mps2])
        if self.linear_drag_per_s != 0.0:
            wanted = wanted + self.linear_drag_per_s * np.asarray(x[3:6], dtype=float)  # thrust also beats the drag
        thrust_vector = self.mass_kg * wanted
        thrust_n = float(np.linalg.norm(thrust_vector))
        if thrust_n < 1e-9:
            return np.array([-self.mass_kg * self.gravity_mps2, 0.0, 0.0, 0.0])
        zx, zy, zz = thrust_vector / thrust_n
        if zz < 0.0:  # downward wish: mirror the axis up; thrust r . T = |T| (zx^2 + zy^2 - zz^2)
            thrust_n *= zx * zx + zy * zy - zz * zz
            zz = -zz
        phi = math.asin(max(-1.0, min(1.0, -zy)))  # r_y = -sin(phi) at psi = 0
        theta = math.atan2(zx, zz)  # r_x / r_z = tan(theta)
        return np.array([thrust_n - self.mass_kg * self.gravity_mps2, phi, theta, 0.0])

    def steepest_input(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        # min over the box of s^T r(phi, theta, psi) F / m: for each candidate yaw the angle problem separates,
        # since cos(phi) > 0 on the box: s'^T r = cos(phi) (s'_x sin(theta) + s'_z cos(theta)) - s'_y sin(phi)
        # with s' = R_z(psi)^T s. Then F goes to the bound that makes the (linear in F) term smallest.
        lo, hi = self.input_lower, self.input_upper
        best_value, best_u = math.inf, None
        for psi in sorted({float(lo[3]), 0.0 if lo[3] <= 0.0 <= hi[3] else float(lo[3]), float(hi[3])}):
            c, sn = math.cos(psi), math.sin(psi)
            sx, sy, sz = c * s[0] + sn * s[1], -sn * s[0] + c * s[1], s[2]
            theta, m_theta = _min_sin_cos(sx, sz, float(lo[2]), float(hi[2]))
            phi, value = _min_sin_cos(-sy, m_theta, float(lo[1]), float(hi[1]))
            thrust_n = (
                self.mass_kg * self.gravity_mps2 + (hi[0] if value < 0.0 else lo[0])
            )
            total = value * thrust_n
            if total < best_value:
                best_value = total
                best_u = np.array([thrust_n - self.mass_kg * self.gravity_mps2, phi, theta, psi])
        assert best_u is not None
        return best_u


def _min_sin_cos(a: float, b: float, lo: float, hi: float) -> tuple[float, float]:
    """argmin and min of a sin(t) + b cos(t) over t in [lo, hi] (|t| < pi/2): endpoints or the interior minimum."""
    candidates = [lo, hi]
    if a != 0.0 or b != 0.0:
        t_star = math.atan2(-a, -b)  # where (a, b) . (sin, cos) is most negative
        if lo < t_star < hi:
            candidates.append(t_star)
    values = [a * math.sin(t) + b * math.cos(t) for t in candidates]
    k = int(np.argmin(values))
    return candidates[k], values[k]


EX1_DRIFTS = ("ex1_follower1", "ex1_follower2", "ex1_follower3")
MODEL_NAMES = (*EX1_DRIFTS, "uav")


def build_model(name: str, input_lower: np.ndarray, input_upper: np.ndarray, params: dict[str, float]) -> FollowerModel:
    """Construct a model by scenario name; ``params`` are model parameters (UAV: mass_kg, gravity_mps2,
    linear_drag_per_s)."""
    lower = np.asarray(input_lower, dtype=float)
    upper = np.asarray(input_upper, dtype=float)
    if name in EX1_DRIFTS:
        return AffineScalarFollower(name, 3, 1, 1, lower, upper, drift=name)
    if name == "uav":
        return UavTranslationalModel(
            name, 2, 3, 4, lower, upper,
            mass_kg=float(params.get("mass_kg", 2.618)), gravity_mps2=float(params.get("gravity_mps2", 9.81)),
            linear_drag_per_s=float(params.get("linear_drag_per_s", 0.0)),
        )
    raise ValueError(f"unknown model {name!r}; known: {', '.join(MODEL_NAMES)}")


def model_dims(name: str) -> tuple[int, int, int]:
    """(r, n, m) of a named model, for validating scenario shapes before construction."""
    if name in EX1_DRIFTS:
        return 3, 1, 1
    if name == "uav":
        return 2, 3, 4
    raise ValueError(name)
