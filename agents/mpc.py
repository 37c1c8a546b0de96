"""The Lyapunov-constrained MPC of problem (16), built once per follower as a parametric CasADi NLP.

    min_U  int_{t_k}^{t_k+T} |s^p|_Q^2 + |u^p|_R^2 dt                                              (16a)
    s^p    = sum_{l=0}^{r-2} lambda_l (x^p_{l+1} - xi^p_{0,l+1} - Delta_hat_{l+1})
             + (x^p_r - xi^p_{0,r} - Delta_hat_r)                                                     (16b)
    x^p'   = chained integrators with x^p_r' = f(x^p) + G(x^p) u^p,  x^p(t_k) = x_i(t_k)            (16c, e)
    xi^p'  = S_hat_i(t_k) xi^p,  xi^p(t_k) = xi_hat_i(t_k)                                           (16d, f)
    u^p in Omega_u                                                                                   (16h)
    (16g)  s^T(t_k) ( sum_l lambda_l e_{l+2}(t_k) + a(x(t_k), u^p(t_k)) - xi^p_{0,r}'(t_k) ) <= -c |s(t_k)|^2

Discretisation (docs/paper-notes.md): the input is N = T / delta moves, each held for delta (eq. 18 holds the
applied input for delta, docs/paper-notes.md); x^p by RK4 with ``substeps_per_move`` steps per move; xi^p is
linear, so it is computed exactly (exp(S_hat tau)) in numpy and passed as a parameter; the cost integral by
Simpson's rule on the RK4 grid (exact for u, which is piecewise constant).

Every call returns a ``ControlDecision`` saying where the input came from. With ``[mpc] lyapunov = "hard"`` (the
paper's form, the default) the solver is not asked to solve an infeasible problem: if no input in the box meets
(16g) (checked with ``model.steepest_input``), Lemma 1's control is applied and counted. With ``"soft"``,
(16g) / |s(t_k)| <= sigma, sigma >= 0, with LYAPUNOV_PENALTY * sigma added to the cost (an exact penalty), so the
MPC also solves where (16g) is infeasible. A solver failure, a solution outside the box or breaking (16g), or (if a
time budget is set, realtime only) a slow solve all fall back to Lemma 1 too. The budget is on the calling
thread's CPU time, checked when the solve returns: time the process spends preempted under CPU load is not
the solver's doing, and counting it made loaded solves spuriously fall back as 'timeout'.

Beyond the paper, with ``[mpc] bias_estimation``: a known disturbance w (n,) on the highest derivative,
x^p_r' = f + G u^p + w in (16c), and s^T w added to (16g)'s left side (and to Lemma 1's control), so the
constraint holds for the disturbed plant (``agents/tracking.py`` estimates w). Without it the NLP is the paper's.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from agents.control import (
    LYAPUNOV_TOLERANCE,
    FallbackResult,
    TrackingTerms,
    altitude_guard,
    feasible_control,
    lyapunov_margin,
    lyapunov_rate,
    tracking_terms,
)
from agents.models import CasadiOps, FollowerModel
from agents.observer import leader_prediction
from agents.scenario import AgentSpec, MpcOptions, Timing

# A solution may sit on a bound up to the solver's tolerance; beyond this it is not applied.
BOUND_TOLERANCE = 1e-7
# SQP stopping tolerance (primal and dual): at 1e-6 most warm-started solves stop after 2 iterations; the first
# input then agrees with a tight IPOPT solve to ~1e-4 (bench/mpc.py measures it).
SQP_TOLERANCE = 1e-6
# L1 penalty on the slack of soft (16g), per unit of d|s|/dt (the constraint is divided by |s|). Exact where
# (16g) is feasible when it exceeds the constraint's multiplier there: measured over both examples' closed loops,
# at most 0.035 (Example 1) and 20 (Example 2, near the edge of feasibility). Where (16g) is infeasible it makes
# the first move all but minimise the violation, i.e. descend V as fast as the box allows.
LYAPUNOV_PENALTY = 1e3


def _matrix_root(weight: np.ndarray) -> np.ndarray:
    """L with L^T L = W for a symmetric positive semidefinite weight W."""
    values, vectors = np.linalg.eigh(weight)
    return (vectors * np.sqrt(np.maximum(values, 0.0))).T


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level stdout: qpOASES prints its licence banner when built, whatever its print level."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).fflush(None)  # flush C stdio while it still points at /dev/null
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


@dataclass(frozen=True, eq=False)
class ControlDecision:
    """The input to apply over [t_k, t_k + delta) and how it was obtained."""

    input: np.ndarray
    """u_i(t_k) (m,), always inside the input box."""
    source: str
    """'mpc', or the fallback's reason: 'infeasible', 'solver_failed', 'timeout', 'invalid_solution', or
    'altitude_guard' (braking to keep the optional altitude floor)."""
    solve_s: float
    """Wall time spent in the NLP solver (0 when it was not called); the budget is checked on CPU time."""
    iterations: int
    lyapunov_feasible: bool
    meets_lyapunov: bool
    sliding_norm: float
    solve_cpu_s: float = 0.0
    """This thread's CPU time in the solver (``time.thread_time``): the wall time minus preemption, what the
    realtime budget bounds; on a loaded machine the two differ several-fold."""
    lift_off: bool = False
    """The decided input's tilt was scaled down so the vehicle lifts off the ground (``agents.ground``)."""

    @property
    def fallback(self) -> bool:
        return self.source != "mpc"


class FormationMpc:
    """Problem (16) for one follower; call ``decide`` at every MPC instant t_k."""

    def __init__(self, spec: AgentSpec, timing: Timing, options: MpcOptions, *, tight: bool = False,
                 min_altitude_m: float | None = None, time_budget_s: float | None = None) -> None:
        """Build the NLP once. ``tight`` builds an IPOPT reference with strict tolerances (benchmarks, tests).

        ``min_altitude_m`` (UAV only, beyond the paper, off by default): an altitude floor (e.g. the take-off
        height) kept by ``agents.control.altitude_guard`` on every decision, MPC or fallback.
        ``time_budget_s`` (realtime, ``[mpc] time_budget_s``): a solve that uses more of its thread's CPU time
        (``time.thread_time``, so a preempted solve is not counted against itself) falls back ('timeout'); None:
        no budget, the iteration limit bounds the solve (lockstep: deterministic).
        """
        self.min_altitude_m = min_altitude_m
        self.spec = spec
        self.model: FollowerModel = spec.model()
        self.options = options
        self.moves = timing.moves
        self.mpc_period_s = timing.mpc_period_s
        """delta (16): the input is held over it."""
        self.substeps = options.substeps_per_move
        self.grid_points = self.moves * self.substeps + 1
        self.time_budget_s = time_budget_s
        self._warm_u: np.ndarray | None = None
        self._warm_lam_x: np.ndarray | None = None
        self._warm_lam_g: np.ndarray | None = None
        self.soft = options.lyapunov == "soft"
        self.with_disturbance = options.bias_estimation
        self.input_reference = options.input_reference
        """(16a)'s input cost about the reference trajectory's input (``reference_inputs``), not zero."""
        """The NLP takes a known disturbance w (``decide(disturbance=...)``); built only when asked, so the
        paper's problem stays exactly as it was otherwise."""
        self._build(tight)

    # ------------------------------------------------------------------------------------------------
    def _build(self, tight: bool) -> None:
        model, spec = self.model, self.spec
        r, n, m = model.order, model.output_dim, model.input_dim
        rn = r * n
        ops = CasadiOps()
        u_moves = ca.SX.sym("u", m, self.moves)
        x0 = ca.SX.sym("x0", rn)
        leader = ca.SX.sym("leader", rn, self.grid_points)  # xi^p at the RK4 grid (16d, f)
        displacement = ca.SX.sym("displacement", rn)
        sliding0 = ca.SX.sym("s0", n)  # s(t_k) and b of (16g), evaluated in numpy
        drift0 = ca.SX.sym("b0", n)
        lambdas = [float(v) for v in spec.sliding_lambdas]

        # Offset-free control (agents/tracking.py): a known disturbance w on the highest derivative, x_r' = a + w.
        disturbance = ca.SX.sym("w", n) if self.with_disturbance else None

        def rhs(x: ca.SX, u: ca.SX) -> ca.SX:
            top = model.highest_derivative(x, u, ops)
            if disturbance is not None:
                top = top + disturbance
            return ca.vertcat(x[n:], top) if r > 1 else top

        def sliding(x: ca.SX, xi: ca.SX) -> ca.SX:
            e = x - xi - displacement
            s = e[(r - 1) * n: r * n]
            for l in range(r - 1):
                s = s + lambdas[l] * e[l * n:(l + 1) * n]
            return s

        tau = self.mpc_period_s / self.substeps
        x = x0
        slidings = [sliding(x, leader[:, 0])]
        for k in range(self.moves):
            u = u_moves[:, k]
            for _ in range(self.substeps):
                k1 = rhs(x, u)
                k2 = rhs(x + 0.5 * tau * k1, u)
                k3 = rhs(x + 0.5 * tau * k2, u)
                k4 = rhs(x + tau * k3, u)
                x = x + (tau / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
                slidings.append(sliding(x, leader[:, len(slidings)]))
        # The cost as a sum of squares r^T r: Simpson's rule on the grid (substeps even) or the trapezoid rule,
        # with r_j = sqrt(w_j) L_Q s_j (L_Q^T L_Q = Q) and sqrt(delta) L_R u_k for the inputs (exact: piecewise
        # constant). (A Gauss-Newton Hessian 2 J_r^T J_r was tried: p50 0.38 ms but a long iteration tail, p99 5 ms;
        # the exact Hessian is kept for its robustness.)
        points = len(slidings)
        if self.substeps % 2 == 0:
            weights = [(tau / 3.0) * (1.0 if j in (0, points - 1) else (4.0 if j % 2 else 2.0)) for j in range(points)]
        else:
            weights = [0.5 * tau * (1.0 if j in (0, points - 1) else 2.0) for j in range(points)]
        root_q = ca.DM(_matrix_root(spec.state_weight))
        root_r = ca.DM(_matrix_root(spec.input_weight))
        residuals = [math.sqrt(w) * ca.mtimes(root_q, s_j) for w, s_j in zip(weights, slidings, strict=True)]
        # The input cost about u_ref (zero: the paper's |u|_R^2; with [mpc] input_reference the input that holds
        # the reference trajectory, passed in per move: ``reference_inputs``).
        input_reference = ca.SX.sym("u_ref", m, self.moves) if self.input_reference else ca.SX.zeros(m, self.moves)
        residuals += [math.sqrt(self.mpc_period_s) * ca.mtimes(root_r, u_moves[:, k] - input_reference[:, k])
                      for k in range(self.moves)]
        residual = ca.vertcat(*residuals)
        cost = ca.dot(residual, residual)
        # (16g) on the first move only.
        lyapunov = ca.dot(sliding0, drift0 + model.highest_derivative(x0, u_moves[:, 0], ops)) + \
            spec.control_gain * ca.dot(sliding0, sliding0)
        params = ca.vertcat(x0, ca.vec(leader), displacement, sliding0, drift0)
        decision = ca.vec(u_moves)
        if self.soft:
            # (16g) / |s(t_k)| <= slack, slack >= 0, + LYAPUNOV_PENALTY * slack in the cost. Divided by |s| the
            # constraint reads d|s|/dt <= -c |s| + slack: its multiplier stays bounded as s -> 0 (the raw form's
            # grows like 1 / |s|), so one penalty is exact from far away down to the formation.
            slack = ca.SX.sym("slack")
            inverse_sliding_norm = ca.SX.sym("inv_s")
            lyapunov = lyapunov * inverse_sliding_norm - slack
            # The whole objective times 1 / (1 + |s|^2) (same minimiser, same exactness): far away the cost is
            # ~1e5 and the SQP's absolute tolerances and qpOASES failed on cold starts (half of 80 instants 60 m
            # off; all 80 solve scaled).
            cost_scale = ca.SX.sym("cost_scale")
            cost = cost_scale * (cost + LYAPUNOV_PENALTY * slack)
            params = ca.vertcat(params, inverse_sliding_norm, cost_scale)
            decision = ca.vertcat(decision, slack)
        if disturbance is not None:
            params = ca.vertcat(params, disturbance)
        if self.input_reference:
            params = ca.vertcat(params, ca.vec(input_reference))
        nlp = {"x": decision, "p": params, "f": cost, "g": lyapunov}
        if self.options.solver == "ipopt" or tight:
            opts = {
                "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": 1e-10 if tight else 1e-8, "ipopt.max_iter": 500,
            }
            self._solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        else:
            opts = {
                "qpsol": "qpoases", "print_header": False, "print_iteration": False, "print_time": False,
                "print_status": False, "max_iter": self.options.max_iterations, "error_on_fail": False,
                "qpsol_options": {"printLevel": "none", "error_on_fail": False},
                "tol_pr": SQP_TOLERANCE, "tol_du": SQP_TOLERANCE, "min_step_size": 1e-12,
            }
            with _quiet_stdout():
                self._solver = ca.nlpsol("mpc", "sqpmethod", nlp, opts)
        self._lbx = np.tile(self.model.input_lower, self.moves)
        self._ubx = np.tile(self.model.input_upper, self.moves)
        if self.soft:
            self._lbx = np.append(self._lbx, 0.0)
            self._ubx = np.append(self._ubx, np.inf)

    # ------------------------------------------------------------------------------------------------
    def decide(
        self,
        state: np.ndarray,
        leader_state_estimate: np.ndarray,
        dynamics_matrix_estimate: np.ndarray,
        displacement_estimate: np.ndarray,
        disturbance: np.ndarray | None = None,
    ) -> ControlDecision:
        """Solve (16) at t_k from x_i(t_k) and the observer's estimates; never returns an input outside the box.

        ``disturbance`` (n,): a known w on the highest derivative, x_r' = a(x, u) + w (agents/tracking.py), used by
        the prediction model, (16g) and Lemma 1's control; only with ``[mpc] bias_estimation`` (else ignored).
        """
        decision = self._decide(state, leader_state_estimate, dynamics_matrix_estimate, displacement_estimate,
                                disturbance)
        if self.min_altitude_m is None:
            return decision
        brake = altitude_guard(self.model, state, decision.input, self.min_altitude_m, self.mpc_period_s)
        if brake is None:
            return decision
        self._remember(brake)
        return replace(decision, input=brake, source="altitude_guard")

    def _decide(
        self,
        state: np.ndarray,
        leader_state_estimate: np.ndarray,
        dynamics_matrix_estimate: np.ndarray,
        displacement_estimate: np.ndarray,
        disturbance: np.ndarray | None,
    ) -> ControlDecision:
        model, spec, opts = self.model, self.spec, self.options
        terms = tracking_terms(model, state, leader_state_estimate, dynamics_matrix_estimate,
                               displacement_estimate, spec.sliding_lambdas)
        w = None
        if self.with_disturbance:
            w = np.zeros(model.output_dim) if disturbance is None else np.asarray(disturbance, dtype=float)
            # s' = b + a(x, u) + w: the disturbance is part of (16g)'s input-free term, for the MPC and Lemma 1.
            terms = TrackingTerms(sliding=terms.sliding, drift=terms.drift + w)
        fallback = feasible_control(model, state, terms, spec.control_gain, opts.fallback_switching_gain,
                                    opts.fallback_saturation_lower)
        sliding_norm = float(np.linalg.norm(terms.sliding))
        if not fallback.lyapunov_feasible and not self.soft:
            self._remember(fallback.input)
            return self._from_fallback(fallback, "infeasible", 0.0, 0, sliding_norm)

        leader = leader_prediction(dynamics_matrix_estimate, leader_state_estimate,
                                   self.mpc_period_s / self.substeps, self.grid_points)
        params = np.concatenate([state, leader.reshape(-1), displacement_estimate, terms.sliding, terms.drift])
        x_init = self._warm_start(fallback.input)
        if self.soft:
            inverse_sliding_norm = 1.0 / sliding_norm if sliding_norm > 0.0 else 0.0  # s = 0: (16g) reads 0 <= 0
            params = np.append(params, [inverse_sliding_norm, 1.0 / (1.0 + sliding_norm**2)])
            first = x_init[: model.input_dim]
            slack0 = lyapunov_margin(model, state, first, terms, spec.control_gain) * inverse_sliding_norm
            x_init = np.append(x_init, max(0.0, slack0))  # the slack the warm start needs
        if w is not None:
            params = np.append(params, w)
        if self.input_reference:
            params = np.append(params, self.reference_inputs(leader, dynamics_matrix_estimate, displacement_estimate,
                                                             w).reshape(-1, order="F"))
        args = {"x0": x_init, "p": params, "lbx": self._lbx, "ubx": self._ubx, "lbg": -np.inf, "ubg": 0.0}
        if self._warm_lam_x is not None:
            args["lam_x0"] = self._warm_lam_x
            args["lam_g0"] = self._warm_lam_g
        started = time.perf_counter()
        started_cpu = time.thread_time()  # the solver runs on this thread (qpOASES and CasADi's VM: no threads)
        try:
            solution = self._solver(**args)
            stats = self._solver.stats()
            iterations = int(stats.get("iter_count", 0))
        except RuntimeError:
            elapsed, elapsed_cpu = time.perf_counter() - started, time.thread_time() - started_cpu
            self._remember(fallback.input)
            return self._from_fallback(fallback, "solver_failed", elapsed, 0, sliding_norm, elapsed_cpu)
        elapsed = time.perf_counter() - started
        elapsed_cpu = time.thread_time() - started_cpu
        u_all = np.asarray(solution["x"]).reshape(-1)
        if not stats.get("success", False) or not np.all(np.isfinite(u_all)):
            self._remember(fallback.input)
            return self._from_fallback(fallback, "solver_failed", elapsed, iterations, sliding_norm, elapsed_cpu)
        if self.time_budget_s is not None and elapsed_cpu > self.time_budget_s:
            self._remember(fallback.input)
            return self._from_fallback(fallback, "timeout", elapsed, iterations, sliding_norm, elapsed_cpu)
        u_first = u_all[: model.input_dim]
        inside = np.all(u_all >= self._lbx - BOUND_TOLERANCE) and np.all(u_all <= self._ubx + BOUND_TOLERANCE)
        applied = model.saturate(u_first)  # removes sub-tolerance excursions only
        meets = lyapunov_margin(model, state, applied, terms, spec.control_gain) <= max(
            LYAPUNOV_TOLERANCE, 1e-7 * (1.0 + sliding_norm**2)
        )
        # Soft (16g) where it is infeasible: the solution must still make V = |s|^2 / 2 fall wherever some input
        # of the box does (the fallback's input does exactly then), as the fallback guarantees.
        acceptable = meets if fallback.lyapunov_feasible else (
            lyapunov_rate(model, state, applied, terms) < 0.0
            or lyapunov_rate(model, state, fallback.input, terms) >= 0.0
        )
        if not inside or not acceptable:
            self._remember(fallback.input)
            return self._from_fallback(fallback, "invalid_solution", elapsed, iterations, sliding_norm, elapsed_cpu)
        self._warm_u = np.clip(u_all[: self.moves * model.input_dim], self._lbx[: self.moves * model.input_dim],
                               self._ubx[: self.moves * model.input_dim])
        self._warm_lam_x = np.asarray(solution["lam_x"]).reshape(-1)
        self._warm_lam_g = np.asarray(solution["lam_g"]).reshape(-1)
        return ControlDecision(applied, "mpc", elapsed, iterations, fallback.lyapunov_feasible, meets, sliding_norm,
                               elapsed_cpu)

    def reference_inputs(self, leader: np.ndarray, dynamics_matrix_estimate: np.ndarray,
                         displacement_estimate: np.ndarray, disturbance: np.ndarray | None) -> np.ndarray:
        """u_ref (m, moves): per move, the input that gives the reference xi^p + Delta_hat its own highest
        derivative at the move's midpoint (``model.invert``, the known disturbance taken off), inside the box.

        ``leader``: xi^p on the RK4 grid (16d, f). The reference's highest derivative is the top segment of
        S_hat xi^p (Delta_hat is constant).
        """
        model = self.model
        n, rn = model.output_dim, model.state_dim
        out = np.empty((model.input_dim, self.moves))
        for k in range(self.moves):
            point = leader[min(k * self.substeps + self.substeps // 2, leader.shape[0] - 1)]
            reference = point + displacement_estimate
            wanted = (dynamics_matrix_estimate @ point)[rn - n:]
            if disturbance is not None:
                wanted = wanted - disturbance
            u = model.invert(reference, wanted)
            out[:, k] = model.saturate(u) if np.all(np.isfinite(u)) else 0.0
        return out

    def _warm_start(self, fallback_input: np.ndarray) -> np.ndarray:
        """The last solution's inputs shifted by one move (its last move repeated), or the fallback held."""
        m = self.model.input_dim
        if self._warm_u is None:
            return np.tile(fallback_input, self.moves)
        return np.concatenate([self._warm_u[m:], self._warm_u[-m:]])

    def _remember(self, applied: np.ndarray) -> None:
        self._warm_u = np.tile(applied, self.moves)
        self._warm_lam_x = None
        self._warm_lam_g = None

    @staticmethod
    def _from_fallback(fallback: FallbackResult, source: str, elapsed: float, iterations: int,
                       sliding_norm: float, elapsed_cpu: float = 0.0) -> ControlDecision:
        return ControlDecision(fallback.input, source, elapsed, iterations, fallback.lyapunov_feasible,
                               fallback.meets_lyapunov, sliding_norm, elapsed_cpu)


__all__ = ["ControlDecision", "FormationMpc", "TrackingTerms"]
