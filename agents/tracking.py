"""Tracking a real autopilot (beyond the paper): a disturbance estimate and the setpoint delay, pure numpy.

The paper's prediction model (16c) assumes the commanded attitude acts at once and the hover thrust is exact. A
real autopilot applies a setpoint d_a late and follows it with an attitude lag tau_a, and its true hover thrust
is off its parameter by a few per cent (a constant vertical acceleration of ~0.2-0.6 m/s^2). Two mechanisms, both
off unless the scenario's ``[mpc]`` turns them on:

* **Offset-free control** (``bias_estimation``): a constant disturbance w on the highest derivative,
      x_r' = a(x, u) + w,
  is estimated from the follower's own measurements. Between two MPC instants t_{k-1}, t_k the model predicts
  x^0_k from x_{k-1} under the inputs that acted (with w = 0); w shifts the top segment by w (t_k - t_{k-1})
  (exactly so when a does not depend on x, as for the UAV), so one sample is
      w~_k = (x_{k,r} - x^0_{k,r}) / (t_k - t_{k-1}),
  low-passed with time constant tau_w,
      w_k = w_{k-1} + (t_k - t_{k-1}) / (tau_w + t_k - t_{k-1}) (w~_k - w_{k-1}),
  and bounded: a sample with a component beyond w_max is not taken (not a constant disturbance but a failsafe,
  a lost link or a collision), so every |w_k| component stays within w_max (a convex combination of samples).
  The MPC's prediction model and Lemma 1's control treat w_k as a known disturbance (``agents.mpc``).
* **Delay compensation** (``attitude_delay_s``, ``attitude_lag_s``): a setpoint sent at t_k acts from
  t_k + d_a, and its attitude inputs (``model.attitude_inputs``) follow it as a first-order lag,
      y' = (u_y - y) / tau_a.
  The MPC decides at t_k for t_k + d_a: from the state predicted there under the setpoints already sent (the
  lag integrated exactly, with w), and the leader estimate propagated to t_k + d_a (16d). The MPC's own model of
  the new input stays instant (the paper's); the lag counts in the prediction of the initial state and of the
  disturbance samples, so neither the delay nor the lag is mistaken for a disturbance. (Treating the lag as
  extra delay, deciding for t_k + d_a + tau_a, was tried first: it destabilised a vehicle without a lag.)
  The inputs that act directly (the UAV's thrust) may have a delay d_F of their own (``thrust_delay_s``:
  ArduCopter's thrust acts at once, its attitude 80 ms later); every prediction then switches each input at its
  own time (``acting_schedule``). Modelled as acting d_a late, a thrust that acts at once is 80 ms early every
  period: the disturbance samples take the difference for a disturbance, and the vertical loop rang at 2.5 Hz
  on ArduCopter SITL (0.3-0.6 N of thrust change per period against 0.01 N on the simulated vehicle).

Time is an argument (the MPC instant t_k, in the run's seconds).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from agents.models import FollowerModel
from agents.scenario import MpcOptions

HISTORY = 8
"""Decided inputs kept: enough to cover the delay plus one MPC period at any plausible delay / delta ratio."""

MAX_SAMPLE_GAP_PERIODS = 3.0
"""A disturbance sample over more than this many MPC periods (a lost vehicle, a restart) is not taken."""

MAX_SUBSTEP_S = 0.05
"""Longest RK4 step of the predictions (exact anyway for the UAV at a constant attitude)."""

LAG_SUBSTEPS = 0.25
"""RK4 steps of at most this many attitude time constants under a lag (error ~1e-6 of the lag's effect)."""


@dataclass(frozen=True)
class TrackingSettings:
    """What the tracker compensates; built from ``MpcOptions`` (``from_options``)."""

    bias_estimation: bool
    """Estimate the constant disturbance w on the highest derivative."""
    bias_time_constant_s: float
    """tau_w, the low-pass time constant of the estimate [s]."""
    bias_limit: float
    """w_max, the bound of each component of the estimate and of a sample taken (m/s^2 for the UAV)."""
    delay_s: float
    """d_a, the setpoints' delay [s]: the MPC decides for t_k + d_a; 0: none."""
    lag_s: float
    """tau_a, the attitude inputs' lag in the predictions [s]; 0: none."""
    direct_delay_s: float | None = None
    """d_F, the delay of the inputs that act directly (not ``model.attitude_inputs``) [s]; None: d_a."""

    @property
    def active(self) -> bool:
        """Whether anything is compensated at all."""
        return self.bias_estimation or self.delay_s > 0.0 or self.lag_s > 0.0 or bool(self.direct_delay_s)

    def input_delays(self, model: FollowerModel) -> np.ndarray:
        """Each input's delay (m,): d_a for the attitude inputs, d_F (or d_a) for the others."""
        delays = np.full(model.input_dim, self.delay_s if self.direct_delay_s is None else self.direct_delay_s)
        delays[list(model.attitude_inputs)] = self.delay_s
        return delays


def from_options(options: MpcOptions) -> TrackingSettings:
    """The tracker's settings from a scenario's ``[mpc]`` options."""
    return TrackingSettings(
        bias_estimation=options.bias_estimation,
        bias_time_constant_s=options.bias_time_constant_s,
        bias_limit=options.bias_limit_mps2,
        delay_s=options.attitude_delay_s,
        lag_s=options.attitude_lag_s,
        direct_delay_s=options.thrust_delay_s,
    )


def acting_schedule(decisions: list[tuple[float, np.ndarray]], delays: np.ndarray,
                    initial_input: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """The setpoint acting from each change on: input j of a decision made at t acts from t + delays[j].

    ``decisions``: (time decided [s], input (m,)) in time order. Returns (time [s], acting input (m,)) in time
    order, as ``propagate`` takes it; before the first change ``initial_input`` acts.
    """
    changes = sorted({t + float(d) for t, _ in decisions for d in delays})
    schedule = []
    for when in changes:
        acting = np.asarray(initial_input, dtype=float).copy()
        for t, u in decisions:
            due = t + delays <= when + 1e-12
            acting[due] = u[due]
        schedule.append((when, acting))
    return schedule


def propagate(model: FollowerModel, state: np.ndarray, start_s: float, end_s: float,
              inputs: list[tuple[float, np.ndarray]], disturbance: np.ndarray, initial_input: np.ndarray,
              lag_s: float = 0.0, attitude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """x(end_s) from x(start_s) = ``state`` under x_r' = a(x, u~(t)) + w, by RK4 on each constant-setpoint segment.

    ``inputs``: (time it starts acting [s], setpoint (m,)) in time order; before the first, ``initial_input``
    acts. u~ is the setpoint with its ``model.attitude_inputs`` lagged: y' = (u_y - y) / lag_s, y(start_s) =
    ``attitude`` (default: the acting setpoint's), integrated exactly (an exponential per segment).
    Returns (x(end_s) (r*n,), y(end_s)).
    """
    r, n = model.order, model.output_dim
    lagged = list(model.attitude_inputs)
    x = np.asarray(state, dtype=float).copy()
    acting = initial_input
    for t, u in inputs:
        if t <= start_s:
            acting = u
    y = acting[lagged].copy() if attitude is None or lag_s <= 0.0 else np.asarray(attitude, dtype=float).copy()
    if end_s <= start_s:
        return x, y

    def rhs(x_now: np.ndarray, u: np.ndarray) -> np.ndarray:
        top = np.asarray(model.highest_derivative(x_now, u), dtype=float) + disturbance  # x_r' = a(x, u) + w
        return np.concatenate([x_now[n:], top]) if r > 1 else top

    # Segment boundaries: the start, every setpoint change inside (start, end), the end.
    changes = [(t, u) for t, u in inputs if start_s < t < end_s]
    edges = [start_s, *(t for t, _ in changes), end_s]
    segment_inputs = [acting, *(u for _, u in changes)]
    longest = MAX_SUBSTEP_S if lag_s <= 0.0 else min(MAX_SUBSTEP_S, LAG_SUBSTEPS * lag_s)
    for (t0, t1), u in zip(itertools.pairwise(edges), segment_inputs, strict=True):
        steps = max(1, int(np.ceil((t1 - t0) / longest - 1e-9)))
        tau = (t1 - t0) / steps
        target, y0 = u[lagged], y

        def applied(since_s: float, u: np.ndarray = u, target: np.ndarray = target, y0: np.ndarray = y0) -> np.ndarray:
            v = u.copy()
            if lag_s > 0.0:
                v[lagged] = target + (y0 - target) * np.exp(-since_s / lag_s)  # the lag's exact response
            return v

        for j in range(steps):
            a, b = j * tau, (j + 0.5) * tau
            k1 = rhs(x, applied(a))
            u_mid = applied(b)
            k2 = rhs(x + 0.5 * tau * k1, u_mid)
            k3 = rhs(x + 0.5 * tau * k2, u_mid)
            k4 = rhs(x + tau * k3, applied(a + tau))
            x = x + (tau / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        y = applied(t1 - t0)[lagged]
    return x, y


@dataclass(frozen=True)
class TrackingPlan:
    """What the MPC is given at t_k instead of the bare measurement."""

    state: np.ndarray
    """x at t_k + d, predicted (r*n,); the measurement itself when d = 0."""
    lead_s: float
    """d: how far ahead of t_k the MPC decides (the leader estimate is propagated as far)."""
    disturbance: np.ndarray | None
    """w_k (n,), or None without bias estimation."""


class DisturbanceTracker:
    """The disturbance estimate and the delayed input schedule of one follower; ``plan`` then ``sent`` at each t_k."""

    def __init__(self, model: FollowerModel, settings: TrackingSettings, mpc_period_s: float) -> None:
        self.model = model
        self.settings = settings
        self.mpc_period_s = mpc_period_s
        self.disturbance = np.zeros(model.output_dim)
        """w, the current estimate (n,)."""
        self.samples = 0
        """Disturbance samples taken."""
        self.rejected_samples = 0
        """Disturbance samples beyond the bound, not taken."""
        self._decisions: list[tuple[float, np.ndarray]] = []  # (time decided, input)
        self._delays = settings.input_delays(model)
        self._inputs: list[tuple[float, np.ndarray]] = []  # the acting schedule of _decisions
        # The previous measurement (t_{k-1}, x_{k-1}) and the lagged inputs then (None: settled on the setpoint).
        self._last: tuple[float, np.ndarray, np.ndarray | None] | None = None
        self._neutral = np.zeros(model.input_dim)  # what acts before the first decision (the bridge's level hover)

    def plan(self, t_s: float, state: np.ndarray, *, sample_disturbance: bool = True) -> TrackingPlan:
        """Take the measurement x(t_k): update w (unless ``sample_disturbance`` is False: e.g. at the ground,
        where the contact force, not a disturbance, explains the motion), and predict the state at t_k + d_a."""
        state = np.asarray(state, dtype=float)
        s, n = self.settings, self.model.output_dim
        attitude = self._attitude_now(t_s, state, sample_disturbance)
        self._last = (t_s, state.copy(), attitude)
        w = self.disturbance if s.bias_estimation else np.zeros(n)
        predicted = state if s.delay_s <= 0.0 else propagate(
            self.model, state, t_s, t_s + s.delay_s, self._inputs, w, self._neutral, s.lag_s, attitude)[0]
        return TrackingPlan(predicted, s.delay_s, self.disturbance.copy() if s.bias_estimation else None)

    def sent(self, t_s: float, u: np.ndarray) -> None:
        """The input decided at t_k (sent now): its attitude acts from t_k + d_a, the rest from t_k + d_F."""
        self._decisions.append((t_s, np.asarray(u, dtype=float).copy()))
        del self._decisions[:-HISTORY]
        self._inputs = acting_schedule(self._decisions, self._delays, self._neutral)

    def _attitude_now(self, t_s: float, state: np.ndarray, sample_disturbance: bool) -> np.ndarray | None:
        """The lagged inputs at t_k, predicted from t_{k-1}; there, a disturbance sample is taken too."""
        if self._last is None:
            return None  # the first instant: the neutral setpoint has been acting (settled)
        last_t, last_x, last_attitude = self._last
        gap = t_s - last_t
        if gap <= 0.0 or gap > MAX_SAMPLE_GAP_PERIODS * self.mpc_period_s:
            return None  # too long ago to sample (a lost vehicle, a restart): the acting setpoint has settled
        r, n = self.model.order, self.model.output_dim
        nominal, attitude = propagate(self.model, last_x, last_t, t_s, self._inputs, np.zeros(n), self._neutral,
                                      self.settings.lag_s, last_attitude)
        if self.settings.bias_estimation and sample_disturbance:
            sample = (state[(r - 1) * n:] - nominal[(r - 1) * n:]) / gap  # w~_k
            if np.all(np.abs(sample) <= self.settings.bias_limit):
                alpha = gap / (self.settings.bias_time_constant_s + gap)
                self.disturbance = self.disturbance + alpha * (sample - self.disturbance)
                self.samples += 1
            else:
                self.rejected_samples += 1
        return attitude
