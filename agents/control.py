"""The sliding variable, the Lyapunov constraint (16g) and Lemma 1's feasible control (17), pure numpy.

With the tracking error e = x_i - xi_hat_i - Delta_hat_i split into r segments e_1..e_r of size n:
    s_i = sum_{l=0}^{r-2} lambda_{i,l} e_{l+1} + e_r                                              (16b)
    (16g), index corrected (docs/paper-notes.md): with a_i(x, u) = f_i(x) + G_i(x) u = x_{i,r}',
    s^T ( sum_{l=0}^{r-2} lambda_{i,l} e_{l+2} + a_i(x, u_0) - (S_hat_i xi_hat_i)_r ) <= -c_i |s|^2
    Lemma 1:  v^a = -c_i s - sum_l lambda_{i,l} e_{l+2} - f_i + (S_hat_i xi_hat_i)_r               (17c)
              v^d = -k_s chi_lower^{-1} sgn(s)                                                    (17d)
              v   = G_i^{-1} (v^a + v^d),  u^0 = sat(v, u_lower, u_upper)                        (17a, b)
In terms of the highest derivative, (17b) asks for a_i(x, v) = -c_i s - b + v^d with
b = sum_l lambda_{i,l} e_{l+2} - (S_hat_i xi_hat_i)_r, which is how it is computed here (``model.invert``).

Lemma 1 claims u^0 always meets (16g). Under tight bounds it does not (measured: docs/paper-notes.md): early in both
examples no input in the box meets (16g). So the fallback reports whether (16g) is feasible at all (its
left side minimised over the box by ``model.steepest_input``) and whether u^0 meets it; where (16g) is
feasible but the saturation of u^0 breaks it (possible when the input map is not affine, as for the UAV),
the fallback applies the steepest input instead, which does meet it. Where (16g) is infeasible, u^0 is kept
only if it still makes V = |s|^2 / 2 decrease, else the steepest input is applied (it decreases V whenever any
input of the box does). Either way the input lies in the box. ``altitude_guard`` (beyond the paper, optional)
keeps a UAV able to stop above an altitude floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.models import FollowerModel, UavTranslationalModel

# Slack on (16g) when checking a candidate: float rounding, not a modelling tolerance.
LYAPUNOV_TOLERANCE = 1e-9


@dataclass(frozen=True, eq=False)
class TrackingTerms:
    """The pieces of (16b) and (16g) at t_k, from x_i and the estimates."""

    sliding: np.ndarray
    """s_i(t_k) (n,)."""
    drift: np.ndarray
    """b = sum_l lambda_l e_{l+2} - (S_hat xi_hat)_r (n,): (16g) reads s^T (b + a(x, u)) <= -c |s|^2."""


def tracking_terms(
    model: FollowerModel,
    state: np.ndarray,
    leader_state_estimate: np.ndarray,
    dynamics_matrix_estimate: np.ndarray,
    displacement_estimate: np.ndarray,
    sliding_lambdas: np.ndarray,
) -> TrackingTerms:
    """Evaluate s_i (16b) and the input-free part of (16g) at the current instant."""
    r, n = model.order, model.output_dim
    error = (state - leader_state_estimate - displacement_estimate).reshape(r, n)
    sliding = error[r - 1] + sum(sliding_lambdas[l] * error[l] for l in range(r - 1))
    leader_top_derivative = (dynamics_matrix_estimate @ leader_state_estimate)[(r - 1) * n:]  # xi_0,r^p'(t_k)
    drift = sum((sliding_lambdas[l] * error[l + 1] for l in range(r - 1)), np.zeros(n)) - leader_top_derivative
    return TrackingTerms(sliding=sliding, drift=drift)


def lyapunov_margin(model: FollowerModel, state: np.ndarray, u: np.ndarray, terms: TrackingTerms,
                    control_gain: float) -> float:
    """Left minus right side of (16g): s^T (b + a(x, u)) + c |s|^2; <= 0 means the constraint holds."""
    s = terms.sliding
    return float(s @ (terms.drift + model.highest_derivative(state, u)) + control_gain * (s @ s))


def lyapunov_rate(model: FollowerModel, state: np.ndarray, u: np.ndarray, terms: TrackingTerms) -> float:
    """dV/dt = s^T s' of V = |s|^2 / 2 under input u at t_k (estimates held): s^T (b + a(x, u))."""
    s = terms.sliding
    return float(s @ (terms.drift + model.highest_derivative(state, u)))


@dataclass(frozen=True, eq=False)
class FallbackResult:
    """Lemma 1's control and what is known about (16g) at this instant."""

    input: np.ndarray
    """The applied input (m,), inside the box."""
    lyapunov_feasible: bool
    """Some input in the box meets (16g)."""
    meets_lyapunov: bool
    """``input`` meets (16g)."""
    repaired: bool
    """The steepest input replaced eq. (17)'s saturated input: that broke a feasible (16g), or, (16g) being
    infeasible, did not make V decrease."""


def feasible_control(
    model: FollowerModel,
    state: np.ndarray,
    terms: TrackingTerms,
    control_gain: float,
    switching_gain: float,
    saturation_lower: float,
) -> FallbackResult:
    """Lemma 1's feasible control u^0(t_k | t_k) of eq. (17), with the feasibility facts above."""
    s = terms.sliding
    switching = -(switching_gain / saturation_lower) * np.sign(s)  # v^d (17d), chi_lower = saturation_lower I
    desired = -control_gain * s - terms.drift + switching  # a_i(x, v) = v^a + v^d + f_i (17b, c)
    candidate = model.saturate(model.invert(state, desired))  # (17a)
    if not np.all(np.isfinite(candidate)):
        candidate = model.saturate(np.zeros(model.input_dim))
    meets = lyapunov_margin(model, state, candidate, terms, control_gain) <= LYAPUNOV_TOLERANCE
    if meets:
        return FallbackResult(candidate, True, True, False)
    steepest = model.saturate(model.steepest_input(state, s))
    feasible = lyapunov_margin(model, state, steepest, terms, control_gain) <= LYAPUNOV_TOLERANCE
    if feasible:
        return FallbackResult(steepest, True, True, True)
    # (16g) is out of reach: keep (17) if it still makes V = |s|^2 / 2 decrease, else the box's steepest descent
    # of V (which decreases V whenever any input of the box does).
    if lyapunov_rate(model, state, candidate, terms) < 0.0:
        return FallbackResult(candidate, False, False, False)
    return FallbackResult(steepest, False, False, True)


def altitude_guard(model: FollowerModel, state: np.ndarray, u: np.ndarray, floor_m: float,
                   hold_s: float) -> np.ndarray | None:
    """Full level thrust if holding ``u`` for ``hold_s`` would leave the UAV unable to stop above ``floor_m``.

    Beyond the paper (optional). With the most upward acceleration the box allows level, a_b = u_F_max / m, a
    vehicle at altitude z sinking at w = -z' > 0 can stop above z - w^2 / (2 a_b). The state at the end of the
    held move (z, z' under ``u``, constant acceleration) must keep that above the floor; along the move the
    stopping altitude only falls while sinking, so the end is the worst point. If it would not, brake now:
    a state from which braking stops above the floor stays so under braking, so by induction the vehicle
    never goes below the floor (no attitude lag; a linear drag, which only shortens a sinking vehicle's stop, is
    left out of the braking). Returns None when ``u`` is safe.
    """
    if not isinstance(model, UavTranslationalModel):
        raise ValueError(f"an altitude floor needs the UAV model, not {model.name!r}")
    brake = np.array([float(model.input_upper[0]), 0.0, 0.0, 0.0])
    at_rest = np.array(state, dtype=float)
    at_rest[3:6] = 0.0  # a drag only helps a sinking vehicle brake: leave it out of the braking (conservative)
    braking_mps2 = float(model.highest_derivative(at_rest, brake)[2])  # u_F_max / m, level
    if braking_mps2 <= 0.0:
        raise ValueError("an altitude floor needs an upper thrust bound above hover")
    z, w = float(state[2]), float(state[5])
    a = float(model.highest_derivative(state, u)[2])
    z_end, w_end = z + w * hold_s + 0.5 * a * hold_s**2, w + a * hold_s
    stopping_end = z_end - max(0.0, -w_end) ** 2 / (2.0 * braking_mps2)
    return None if stopping_end >= floor_m else brake

