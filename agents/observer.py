"""The adaptive distributed observers of eqs. (9)-(15), one follower at a time, pure numpy.

For follower i with in-neighbours j (weights a_ij(t)) and, if pinned, the leader (weight b_i(t)):

    eps_xi_i    = sum_j a_ij (xi_hat_i - xi_hat_j) + b_i (xi_hat_i - xi_0)                      (8)
    xi_hat_i'   = S_hat_i xi_hat_i - c_xi_i eps_xi_i                                              (9)
    eps_S_i     = sum_j a_ij (S_hat_i - S_hat_j) + b_i (S_hat_i - S_0)                             (10)
    S_hat_i'    = -(c_S_i + c_S_i') eps_S_i,            c_S_i' = vec(eps_S_i)^T vec(eps_S_i)      (11), (12)
    eps_Delta_i = sum_j a_ij (Delta_hat_i - Delta_hat_j - Delta_ij) + b_i (Delta_hat_i - Delta_i)  (13a)
    Delta_hat_i' = -(c_Delta_i + c_Delta_i') eps_Delta_i, c_Delta_i' = eps_Delta_i^T eps_Delta_i  (13), (14)

Discretisation (docs/architecture.md, "Time"): the observer advances in steps of h; over a step the
weights and the neighbours' values are held at what was last received (zero-order hold). Then each local error
is affine in the follower's own estimate, eps = d * own - w with the in-degree d = sum_j a_ij + b_i and
w = sum_j a_ij (neighbour term) + b_i (leader term), and for S and Delta the error only shrinks along its
initial direction: eps(t) = phi(t) eps(0) with
    phi' = -d (c + |eps(0)|^2 phi^2) phi,   c' = |eps(0)|^2 phi^2.
We integrate that scalar pair with a midpoint exponential rule (phi <- phi exp(-k tau)), which is
unconditionally stable however large the adaptive gain grows, and exact as tau -> 0. The leader-state
estimate uses classical RK4 with S_hat interpolated over the substep. With ``delay_compensation`` each
neighbour's leader-state estimate is first propagated over its age with exp(S_hat_i age), and keeps being
propagated with S_hat_i over the step (beyond the paper: docs/architecture.md, "Delay compensation").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class ObserverState:
    """What follower i's observer carries from step to step."""

    leader_state_estimate: np.ndarray
    """xi_hat_i, (r*n,)."""
    dynamics_matrix_estimate: np.ndarray
    """S_hat_i, (r*n, r*n)."""
    displacement_estimate: np.ndarray
    """Delta_hat_i, (r*n,)."""
    dynamics_gain: float
    """c_S_i (eq. 12)."""
    displacement_gain: float
    """c_Delta_i (eq. 14)."""

    @staticmethod
    def initial(state_dim: int, dynamics_gain: float = 1.0, displacement_gain: float = 1.0) -> ObserverState:
        """Zero estimates and the given initial gains (c(0) >= 1): the paper leaves them open."""
        return ObserverState(
            np.zeros(state_dim), np.zeros((state_dim, state_dim)), np.zeros(state_dim),
            float(dynamics_gain), float(displacement_gain),
        )

    def is_finite(self) -> bool:
        """Every estimate and gain is finite (what the MPC may be given)."""
        return bool(np.isfinite(self.leader_state_estimate).all() and np.isfinite(self.dynamics_matrix_estimate).all()
                    and np.isfinite(self.displacement_estimate).all()
                    and math.isfinite(self.dynamics_gain) and math.isfinite(self.displacement_gain))


@dataclass(frozen=True, eq=False)
class NeighbourEstimate:
    """What follower i last received over one in-edge, with the edge's weight at delivery.

    For the leader's edge (0, i): the estimates are the leader's true xi_0 and S_0, and
    ``displacement_target`` is Delta_i (known to a pinned follower). For a follower edge (j, i): xi_hat_j,
    S_hat_j, and ``displacement_target`` = Delta_hat_j + Delta_ij (i knows Delta_ij = Delta_i - Delta_j).
    """

    weight: float
    leader_state_estimate: np.ndarray
    dynamics_matrix_estimate: np.ndarray
    displacement_target: np.ndarray
    age_s: float = 0.0
    """How old the leader-state estimate is at the start of the step (used by delay compensation)."""
    source: int = -1
    """The in-neighbour j it came from (0: the leader; -1: not said), for the insider checks (``agents.insider``)."""


def message_age_s(now_s: float, stamp_s: float, stamped_s: float | None = None, *,
                  max_lead_s: float = math.inf) -> float:
    """How old a neighbour's message is at ``now_s`` (s, >= 0), the age its leader-state estimate is carried over.

    ``stamp_s`` is the sender's own time stamp and ``now_s`` the receiver's time, each on its host's run clock:
    across hosts their difference carries the two clocks' offset. ``stamped_s`` is the instant of the Zenoh
    router's timestamp on the delivery, brought to the receiver's run clock (``agents.bus.Arrival``), or None
    (lockstep and the reference simulation, whose times are ticks: the age is the stamp's, as it always was).

    The message is at least as old as the router's timestamp says, and older by what happened before the router
    stamped it, which only the sender's stamp tells: that lead is taken, but never below zero (a stamp from the
    sender's future: its clock is ahead) and never above ``max_lead_s``. With direct links the router stamped the
    sender's own put, so the lead is the sender's stamp-to-publish time, bounded (``agents.follower``); through
    the proxy it includes the proxy's emulated delay, which only the proxy knows: unbounded, so a sender whose
    clock is behind still makes its messages look older by its offset (docs/multihost.md).
    """
    by_stamp = now_s - stamp_s
    if stamped_s is None:
        return max(0.0, by_stamp)
    by_router = max(0.0, now_s - stamped_s)
    return by_router + min(max(0.0, by_stamp - by_router), max_lead_s)


def _infinity_norm(matrix: np.ndarray) -> float:
    """The largest absolute row sum (0 for an empty matrix): what decides how the exponential is computed."""
    return float(np.max(np.sum(np.abs(matrix), axis=1))) if matrix.size else 0.0


def expm(matrix: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a degree-12 Taylor series (small, well-scaled inputs)."""
    norm = _infinity_norm(matrix)
    squarings = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    scaled = matrix / (2.0**squarings)
    result = np.eye(matrix.shape[0])
    term = np.eye(matrix.shape[0])
    for k in range(1, 13):
        term = term @ scaled / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


ACTION_NORM_LIMIT = 0.5
"""``expm_action`` sums the series on the vector up to this norm of the matrix (beyond, it uses ``expm``)."""


def expm_action(matrix: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """exp(matrix) @ vector without forming exp(matrix): the Taylor series applied to the vector.

    For the small arguments of the delay compensation (S_hat times a message's age, a few h): each term is one
    matrix-vector product, and the sum stops once a term no longer changes it (relative 2^-53), typically after
    8-10 terms, against 12 matrix products and a matrix-vector product for ``expm(matrix) @ vector``. The
    error is below the last term's, i.e. rounding. Larger arguments go to ``expm`` (scaling and squaring).
    """
    if _infinity_norm(matrix) > ACTION_NORM_LIMIT:
        return expm(matrix) @ vector
    result = vector.copy()
    term = vector
    scale = float(np.max(np.abs(vector))) if vector.size else 0.0
    for k in range(1, 30):
        term = matrix @ term / k
        result = result + term
        if float(np.max(np.abs(term))) <= 1.1e-16 * scale:
            break
    return result


def _adaptive_decay(phi_sq_scale: float, degree: float, gain: float, tau: float,
                    adaptive: bool = True) -> tuple[float, float]:
    """Advance (phi, c) of phi' = -d (c + e phi^2) phi, c' = e phi^2 from phi = 1 over tau; returns (phi, c).

    ``phi_sq_scale`` is e = |eps(0)|^2. Midpoint exponential rule: the decay rate is evaluated at the half step.
    With ``adaptive`` False the gain is a constant c (the fixed-gain observer, S' = -c eps): phi = exp(-d c tau).
    """
    if phi_sq_scale == 0.0 or degree == 0.0:
        return 1.0, gain
    if not adaptive:
        return math.exp(-degree * gain * tau), gain
    rate0 = degree * (gain + phi_sq_scale)
    phi_half = math.exp(-0.5 * rate0 * tau)
    gain_half = gain + phi_sq_scale * (1.0 - math.exp(-rate0 * tau)) / (2.0 * rate0)
    rate = degree * (gain_half + phi_sq_scale * phi_half * phi_half)
    phi = math.exp(-rate * tau)
    gain_new = gain + phi_sq_scale * (1.0 - phi * phi) / (2.0 * rate)
    return phi, gain_new


def observer_step(
    state: ObserverState,
    neighbours: Sequence[NeighbourEstimate],
    leader_state_gain: float,
    step_s: float,
    substeps: int = 1,
    delay_compensation: bool = True,
    adaptive_gains: bool = True,
    exact_leader_state: bool = False,
) -> ObserverState:
    """Advance follower i's observers over one step h with neighbours held (eqs. 9-15).

    Args:
        state: the observer's state at the start of the step.
        neighbours: every in-edge that has delivered at least once (the leader's edge included if pinned).
        leader_state_gain: c_xi_i.
        step_s: h.
        substeps: integration substeps within h.
        delay_compensation: propagate neighbours' leader-state estimates with S_hat_i (see module docstring).
        adaptive_gains: False freezes c_S, c_Delta at their current values (the fixed-gain comparison observer).
        exact_leader_state: advance eq. (9) exactly with S_hat held at its mean over each substep instead of by
            RK4. RK4 is only stable for tau (|S_hat| + c_xi d) below ~2.8 (a 1 s step diverges in Example 1);
            this is stable for any step, for the long catch-up step of a late realtime loop.

    Returns:
        The state at the end of the step. Pure: the input state is not modified.
    """
    if not neighbours:
        # No in-neighbour has spoken yet: the local errors are undefined, the estimates only follow (9)'s
        # own dynamics with S_hat_i.
        xi = state.leader_state_estimate
        return ObserverState(
            expm(state.dynamics_matrix_estimate * step_s) @ xi, state.dynamics_matrix_estimate,
            state.displacement_estimate, state.dynamics_gain, state.displacement_gain,
        )
    degree = sum(nb.weight for nb in neighbours)  # d_i = sum_j a_ij(t) + b_i(t), held over the step
    s_hat = state.dynamics_matrix_estimate
    w_dynamics = sum(nb.weight * nb.dynamics_matrix_estimate for nb in neighbours)
    w_displacement = sum(nb.weight * nb.displacement_target for nb in neighbours)
    if delay_compensation:
        w_leader = sum(
            nb.weight * _propagated(s_hat, nb.leader_state_estimate, nb.age_s) for nb in neighbours
        )
    else:
        w_leader = sum(nb.weight * nb.leader_state_estimate for nb in neighbours)

    # eqs. (10)-(12): eps_S = d S_hat - w_S shrinks along its direction; same for (13)-(14).
    eps_dynamics0 = degree * s_hat - w_dynamics
    eps_displacement0 = degree * state.displacement_estimate - w_displacement
    e_dynamics = float(np.sum(eps_dynamics0 * eps_dynamics0))  # vec(eps_S)^T vec(eps_S)
    e_displacement = float(eps_displacement0 @ eps_displacement0)

    tau = step_s / substeps
    xi = state.leader_state_estimate
    c_dynamics, c_displacement = state.dynamics_gain, state.displacement_gain
    phi_dynamics, phi_displacement = 1.0, 1.0
    s_start = s_hat
    c_xi = leader_state_gain
    for _ in range(substeps):
        # S_hat over the substep: S_hat = (w_S + phi eps_S(0)) / d, phi from the adaptive decay.
        phi_next, c_dynamics = _adaptive_decay(e_dynamics * phi_dynamics**2, degree, c_dynamics, tau, adaptive_gains)
        phi_before, phi_dynamics = phi_dynamics, phi_dynamics * phi_next
        s_end = (w_dynamics + phi_dynamics * eps_dynamics0) / degree
        if exact_leader_state:
            # S_hat's time average over the substep (phi decays exponentially within it): the matrix that,
            # held, has the same integral as S_hat(t) (first Magnus term), far better than the endpoints' mean.
            s_held = (w_dynamics + phi_before * _mean_decay(phi_next) * eps_dynamics0) / degree
        phi_next, c_displacement = _adaptive_decay(
            e_displacement * phi_displacement**2, degree, c_displacement, tau, adaptive_gains
        )
        phi_displacement *= phi_next
        s_mid = 0.5 * (s_start + s_end)
        # eq. (9) by RK4: xi' = S_hat xi - c_xi (d xi - w_xi); with compensation w_xi' = S_hat w_xi.
        if exact_leader_state:
            xi, w_leader = _exact_leader_state(xi, w_leader, s_held, c_xi, degree, tau, delay_compensation)
        elif delay_compensation:
            xi, w_leader = _rk4_compensated(xi, w_leader, s_start, s_mid, s_end, c_xi, degree, tau)
        else:
            xi = _rk4_held(xi, w_leader, s_start, s_mid, s_end, c_xi, degree, tau)
        s_start = s_end
    displacement = (w_displacement + phi_displacement * eps_displacement0) / degree
    return ObserverState(xi, s_start, displacement, c_dynamics, c_displacement)


def _propagated(s_hat: np.ndarray, value: np.ndarray, age_s: float) -> np.ndarray:
    """A neighbour's leader-state estimate carried over its age with the local dynamics estimate."""
    return expm_action(s_hat * age_s, value) if age_s > 0.0 else value


def _mean_decay(phi: float) -> float:
    """The mean of exp(-k t) over [0, tau] when exp(-k tau) = phi: (1 - phi) / (-ln phi), 1 for phi = 1."""
    if phi >= 1.0 - 1e-12:
        return 1.0
    if phi <= 0.0:
        return 0.0
    return (1.0 - phi) / -math.log(phi)


def _exact_leader_state(xi: np.ndarray, w: np.ndarray, s_hat: np.ndarray, c_xi: float, degree: float, tau: float,
                        compensated: bool) -> tuple[np.ndarray, np.ndarray]:
    """eq. (9) over tau with S_hat held: xi' = (S_hat - c_xi d I) xi + c_xi w, and w' = S_hat w if compensated.

    Linear with constant coefficients, so solved exactly with one exponential of the stacked system.
    """
    rn = xi.shape[0]
    block = np.zeros((2 * rn, 2 * rn)) if compensated else np.zeros((rn + 1, rn + 1))
    block[:rn, :rn] = s_hat - c_xi * degree * np.eye(rn)
    if compensated:
        block[:rn, rn:] = c_xi * np.eye(rn)
        block[rn:, rn:] = s_hat
        z = expm(block * tau) @ np.concatenate([xi, w])
        return z[:rn], z[rn:]
    block[:rn, rn] = c_xi * w  # w held: the constant input, as an extra state fixed at 1
    z = expm(block * tau) @ np.concatenate([xi, [1.0]])
    return z[:rn], w


def _rk4_held(xi, w, s0, s_mid, s1, c_xi, degree, tau):  # type: ignore[no-untyped-def]
    def rhs(x: np.ndarray, s: np.ndarray) -> np.ndarray:
        return s @ x - c_xi * (degree * x - w)

    k1 = rhs(xi, s0)
    k2 = rhs(xi + 0.5 * tau * k1, s_mid)
    k3 = rhs(xi + 0.5 * tau * k2, s_mid)
    k4 = rhs(xi + tau * k3, s1)
    return xi + (tau / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _rk4_compensated(xi, w, s0, s_mid, s1, c_xi, degree, tau):  # type: ignore[no-untyped-def]
    def rhs(x: np.ndarray, ww: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return s @ x - c_xi * (degree * x - ww), s @ ww

    k1x, k1w = rhs(xi, w, s0)
    k2x, k2w = rhs(xi + 0.5 * tau * k1x, w + 0.5 * tau * k1w, s_mid)
    k3x, k3w = rhs(xi + 0.5 * tau * k2x, w + 0.5 * tau * k2w, s_mid)
    k4x, k4w = rhs(xi + tau * k3x, w + tau * k3w, s1)
    return (
        xi + (tau / 6.0) * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
        w + (tau / 6.0) * (k1w + 2.0 * k2w + 2.0 * k3w + k4w),
    )


def leader_prediction(dynamics_matrix_estimate: np.ndarray, leader_state_estimate: np.ndarray, step_s: float,
                      points: int) -> np.ndarray:
    """xi_0^p at t_k + j*step_s, j = 0..points-1, from eq. (16d) xi_0^p' = S_hat_i xi_0^p, exactly: (points, r*n)."""
    transition = expm(dynamics_matrix_estimate * step_s)
    out = np.empty((points, leader_state_estimate.shape[0]))
    out[0] = leader_state_estimate
    for j in range(1, points):
        out[j] = transition @ out[j - 1]
    return out
