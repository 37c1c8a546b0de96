"""Insiders: plausibility bounds from the scenario, per-neighbour consistency checks, W-MSR trimming (pure numpy).

Beyond the paper, which assumes honest neighbours (docs/resilience.md, "Insiders"). A node that logs in with its
own credentials can send well-formed, in-bounds estimates that are wrong; eqs. (9)-(15) then carry the lie to
every follower downstream. What follower i can predict of an honest in-neighbour j from the scenario alone is
where the observers of j converge (Theorem 1) and the envelopes they stay in on the way:

    leader state      xi_hat_j(t)  -> xi_0(t) = exp(S_0 t) xi_0(0)          the fixed point of (9) on eq. (2)
    dynamics matrix   S_hat_j      -> S_0, every entry between 0 and S_0's   (11): a positive-gain consensus from 0
    displacement      Delta_hat_j  -> Delta_j, Delta_hat_j - Delta_j inside the hull of 0 and every -Delta_k
                                                                            (13): the same, from 0

So per neighbour and message, the residuals (largest entry, in the estimate's own units)

    r_xi = |xi_hat_j(t_j) - xi_0(t_j)|,   r_S = |S_hat_j - S_0|,   r_Delta = |Delta_hat_j - Delta_j|

at the message's stamp t_j. Until a residual has settled (stayed below half its tolerance for 2 s) the envelopes
alone bound it: the leader's reachable set (within 2 max_t |xi_0(t)| + tolerance of its trajectory) and the hulls
above widened by the tolerance. Once settled it must stay within its tolerance, and by ``settle_s`` it must be
within its tolerance (and is settled from then on); again after the neighbour restarts (a new incarnation on
the wire: its estimates start again from zero), or after a follower upstream of it in the graph does (which
pulls it off its fixed point too). The leader's own message must match xi_0(t_0) and S_0 from the
start. A neighbour that breaks a bound is distrusted for the rest of the run: its terms leave the sums (8),
(10), (13a), and a follower left with no trusted in-neighbour holds: its estimates become its own prediction
from the scenario (xi_0(t), S_0, Delta_i), so nothing a liar put into them within the tolerances before it was
caught stays, and its own out-neighbours see it consistent.

W-MSR trimming (LeBlanc, Zhang, Koutsoukos, Sundaram, "Resilient asymptotic consensus in robust networks",
2013), for lies too small to be detected: per entry, among the trusted follower neighbours' values, the F
largest above follower i's own value and the F smallest below it are left out of (8), (10), (13a); the leader's
value (the b_i term) never is. Left out means replaced by i's own value, whose term a_ij (own - own) is zero:
the in-degree d_i and the observers' integration are unchanged. A detected liar uses up one of the F.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.estimate import Estimate
from agents.leader_core import LeaderTrajectory
from agents.observer import NeighbourEstimate, ObserverState, expm_action
from agents.scenario import LEADER_ID, Scenario
from agents.scenario.model import reached_from

REACHABLE_SET_FACTOR = 2.0
"""Before it settles, a neighbour's xi_hat_j may be this many times the leader's largest state entry (plus the
tolerance) from the leader's trajectory: it starts at zero, one such distance away, and may overshoot."""
MAX_RESTARTS = 3
"""How many times a neighbour may come back as a new process (incarnation) and settle again; a liar faking
restarts gains at most this many settling windows."""
SETTLE_FRACTION = 0.5
"""A residual has settled once it is below this fraction of its tolerance (hysteresis: no honest flapping)..."""
SETTLE_DWELL_S = 2.0
"""... and has stayed there this long (a delayed transient can dip below it and overshoot again)."""
QUANTITIES = ("leader state", "dynamics matrix", "displacement")


@dataclass(frozen=True)
class Detection:
    """Follower i stopped trusting in-neighbour ``neighbour`` at run time ``t_s``: ``check`` broke ``bound``."""

    neighbour: int
    t_s: float
    check: str
    """Which estimate and rule: e.g. "leader state beyond tolerance", "displacement did not settle"."""
    residual: float
    bound: float

    def text(self) -> str:
        return (f"neighbour {self.neighbour} distrusted at t = {self.t_s:.2f} s: {self.check} "
                f"({self.residual:.3g} > {self.bound:.3g})")


@dataclass
class _Neighbour:
    """What follower i tracks of one in-neighbour."""

    window_start_s: float = 0.0
    settled: set[str] = field(default_factory=set)
    below_since: dict[str, float] = field(default_factory=dict)
    """Per quantity, since when its residual has stayed below half its tolerance (not yet settled)."""
    restarts: int = 0
    incarnation: int | None = None
    last_message: Estimate | None = None
    """The last message checked (the same held message comes every step)."""
    left_out: int = 0
    """Steps its (distrusted) message was left out of the observers."""

    def reopen(self, t_s: float) -> None:
        """Its estimates settle again from run time ``t_s`` (within the envelopes until then)."""
        self.settled.clear()
        self.below_since.clear()
        self.window_start_s = t_s


class InsiderMonitor:
    """Follower i's checks of its in-neighbours' messages (module docstring) and who it no longer trusts."""

    def __init__(self, scenario: Scenario, agent_id: int) -> None:
        self.options = scenario.insider
        self.agent_id = agent_id
        self.leader = LeaderTrajectory.of(scenario) if self.options.detect else None
        timing = scenario.timing
        self.leader_largest = 0.0 if self.leader is None else \
            self.leader.largest_entry(timing.duration_s + 2 * timing.observer_step_s)
        """max_t |xi_0(t)| (largest entry) over the scenario's duration: the reachable set's scale."""
        self.dynamics_matrix = scenario.leader_dynamics_matrix
        self.displacements = {a.id: a.displacement for a in scenario.agents}
        every = np.stack([-a.displacement for a in scenario.agents] + [np.zeros_like(scenario.agents[0].displacement)])
        # The hulls of (11) and (13) from zero initial estimates, entry by entry.
        self._dynamics_low = np.minimum(0.0, self.dynamics_matrix)
        self._dynamics_high = np.maximum(0.0, self.dynamics_matrix)
        self._displacement_low = every.min(axis=0)
        self._displacement_high = every.max(axis=0)
        self._neighbours: dict[int, _Neighbour] = {}
        self._downstream = _downstream(scenario)
        self.distrusted: dict[int, Detection] = {}
        """In-neighbour -> why it is no longer trusted (in order of detection)."""

    def incarnation(self, source: int, incarnation: int, t_s: float) -> None:
        """A message of ``source``'s process ``incarnation`` (the wire's: its start time) arrived at run time
        ``t_s``: a new one is a restarted process, whose observers start again from zero, so its estimates
        settle again from ``t_s`` (at most ``MAX_RESTARTS`` times: the liar has the login and could fake it)."""
        nb = self._neighbours.setdefault(source, _Neighbour())
        if nb.incarnation is not None and incarnation != nb.incarnation and nb.restarts < MAX_RESTARTS:
            nb.restarts += 1
            nb.reopen(t_s)
            self.upstream_restarted(source, t_s)
        nb.incarnation = incarnation

    def upstream_restarted(self, node: int, t_s: float) -> None:
        """Follower ``node`` restarted at run time ``t_s`` (seen as its new incarnation, or its alive token coming
        back): its observers start again from zero and pull every follower downstream of it in the graph off its
        fixed point for a while, so those in-neighbours settle again from ``t_s`` (an honest follower two hops
        from a restart was accused 11 s after it). ``node`` itself is not reopened here (its own restarts are
        counted in ``incarnation``), so a liar gains nothing for itself by restarting."""
        for j in self._downstream.get(node, frozenset()):
            nb = self._neighbours.get(j)
            if j != node and nb is not None and j not in self.distrusted:
                nb.reopen(t_s)

    def trusts(self, source: int) -> bool:
        return source not in self.distrusted

    def check(self, message: Estimate, now_s: float) -> Detection | None:
        """Check a held message at run time ``now_s``; the new detection if it breaks a bound, else None.

        Each message is checked once (the same held message object is passed every step); a distrusted
        neighbour's later messages are not checked again.
        """
        if self.leader is None or message.source in self.distrusted:
            return None
        nb = self._neighbours.setdefault(message.source, _Neighbour())
        if message is nb.last_message:
            return None
        # By identity, not by stamp: a liar's message may carry the stamp of the genuine one it replaces.
        nb.last_message = message
        found = self._breach(message, nb, now_s)
        if found is None:
            return None
        detection = Detection(message.source, now_s, *found)
        self.distrusted[message.source] = detection
        return detection

    def _breach(self, message: Estimate, nb: _Neighbour, now_s: float) -> tuple[str, float, float] | None:
        o = self.options
        assert self.leader is not None
        xi_residual = float(np.max(np.abs(message.leader_state_estimate - self.leader.at(message.stamp_s))))
        s_residual = float(np.max(np.abs(message.dynamics_matrix_estimate - self.dynamics_matrix)))
        if message.source == LEADER_ID:  # the leader sends xi_0 and S_0 themselves: nothing to settle
            for name, residual, bound in (("leader state", xi_residual, o.leader_state_tolerance),
                                          ("dynamics matrix", s_residual, o.dynamics_tolerance)):
                if residual > bound:
                    return f"{name} of the leader beyond tolerance", residual, bound
            return None
        d_error = message.displacement_estimate - self.displacements[message.source]
        d_residual = float(np.max(np.abs(d_error)))
        tolerances = (o.leader_state_tolerance, o.dynamics_tolerance, o.displacement_tolerance)
        residuals = (xi_residual, s_residual, d_residual)
        envelopes = (
            REACHABLE_SET_FACTOR * self.leader_largest + o.leader_state_tolerance - xi_residual,
            _hull_margin(message.dynamics_matrix_estimate, self._dynamics_low, self._dynamics_high,
                         o.dynamics_tolerance),
            _hull_margin(d_error, self._displacement_low, self._displacement_high, o.displacement_tolerance),
        )
        for name, residual, tolerance, margin in zip(QUANTITIES, residuals, tolerances, envelopes, strict=True):
            if name not in nb.settled and residual > SETTLE_FRACTION * tolerance:
                nb.below_since.pop(name, None)
            if name in nb.settled:
                if residual > tolerance:  # eqs. (9)-(14) keep a settled honest estimate at its fixed point
                    return f"{name} beyond tolerance", residual, tolerance
            elif margin < 0.0:
                return f"{name} outside the scenario's envelope", -margin, 0.0
            elif residual <= SETTLE_FRACTION * tolerance:
                below_since = nb.below_since.setdefault(name, now_s)
                if now_s - below_since >= SETTLE_DWELL_S:
                    nb.settled.add(name)
            elif now_s - nb.window_start_s >= o.settle_s:
                if residual > tolerance:
                    return f"{name} did not settle by {o.settle_s:g} s", residual, tolerance
                nb.settled.add(name)  # slow (deep fading), but within tolerance: it must stay there
        return None

    def held_state(self, state: ObserverState, t_s: float) -> ObserverState:
        """The safe hold at run time ``t_s``: no trusted in-neighbour is left, so follower i's own prediction from
        the scenario (xi_0(t), S_0, Delta_i) replaces the estimates; what a liar put into them before it was
        caught (within the tolerances) does not stay (the adaptive gains are kept as they are)."""
        assert self.leader is not None
        return ObserverState(self.leader.at(t_s), self.dynamics_matrix.copy(),
                             self.displacements[self.agent_id].copy(), state.dynamics_gain, state.displacement_gain)

    def leave_out(self, neighbours: Sequence[NeighbourEstimate]) -> list[NeighbourEstimate]:
        """The neighbours still trusted (a distrusted one's message is counted as left out)."""
        kept = []
        for nb in neighbours:
            if nb.source in self.distrusted:
                self._neighbours[nb.source].left_out += 1
            else:
                kept.append(nb)
        return kept

    def counts(self) -> dict[str, int]:
        """Per distrusted neighbour j, ``insider-j``: the steps its messages were left out (status ``rejected``)."""
        return {f"insider-{j}": max(1, self._neighbours[j].left_out) for j in self.distrusted}


def _downstream(scenario: Scenario) -> dict[int, frozenset[int]]:
    """Per follower k, the followers its estimates reach along the graph's edges (k -> j -> ...)."""
    return {spec.id: reached_from(scenario.edges, spec.id) for spec in scenario.agents}


def _hull_margin(values: np.ndarray, low: np.ndarray, high: np.ndarray, tolerance: float) -> float:
    """How far inside [low - tolerance, high + tolerance] every entry of ``values`` is (negative: outside)."""
    return float(min(np.min(values - (low - tolerance)), np.min((high + tolerance) - values)))


def trimmed(own: np.ndarray, values: np.ndarray, most: int) -> np.ndarray:
    """W-MSR per entry: ``values`` (k, m) with, in each column, the ``most`` largest values above ``own`` (m,) and
    the ``most`` smallest below it replaced by ``own`` (fewer if fewer lie beyond it)."""
    k = values.shape[0]
    if most <= 0 or k == 0:
        return values
    rank = np.argsort(np.argsort(values, axis=0, kind="stable"), axis=0, kind="stable")
    high = (values > own) & (rank >= k - most)
    low = (values < own) & (rank < most)
    return np.where(high | low, own, values)


def resilient_neighbours(state: ObserverState, neighbours: Sequence[NeighbourEstimate], most: int,
                         delay_compensation: bool) -> list[NeighbourEstimate]:
    """The neighbour values of eqs. (8), (10), (13a) after W-MSR trimming of ``most`` (F) per side and entry.

    The leader's edge is kept as it is. The follower neighbours' leader-state estimates are compared after being
    carried over their age with S_hat_i (as the observer would, ``delay_compensation``), and are returned so
    carried (age 0): the observer's arithmetic on them is the same.
    """
    followers = [nb for nb in neighbours if nb.source != LEADER_ID]
    if most <= 0 or not followers:
        return list(neighbours)
    s_hat = state.dynamics_matrix_estimate
    leader_states = np.stack([
        expm_action(s_hat * nb.age_s, nb.leader_state_estimate) if delay_compensation and nb.age_s > 0.0
        else nb.leader_state_estimate for nb in followers])
    xi = trimmed(state.leader_state_estimate, leader_states, most)  # (8)
    dynamics = np.stack([nb.dynamics_matrix_estimate.reshape(-1) for nb in followers])
    s = trimmed(s_hat.reshape(-1), dynamics, most)  # (10)
    d = trimmed(state.displacement_estimate, np.stack([nb.displacement_target for nb in followers]), most)  # (13a)
    out = [nb for nb in neighbours if nb.source == LEADER_ID]
    for k, nb in enumerate(followers):
        out.append(NeighbourEstimate(nb.weight, xi[k], s[k].reshape(s_hat.shape), d[k],
                                     age_s=0.0 if delay_compensation else nb.age_s, source=nb.source))
    return out
