"""Resilience benchmark (issue 5): where do the adaptive observers of eqs. (9)-(15) beat fixed gains, and against
which link faults? The engine runs the observers exactly as the product runs them, and writes the report.

What runs (``run_task``): the reference simulation's loop itself (``sim.reference.ClosedLoop``), given the swept
link faults and, where a case needs them, its hooks (a bias on a transmitted value, a counterfactual scheme).
Tick k of the observer step h: each follower advances its observers from (k-1)h to kh with
``agents.follower_core.FollowerCore.step_observer`` (the product's exponential/RK4 scheme, neighbour values held,
delay compensation as configured), holding the newest message delivered on each in-edge and the edge weight
stamped on it at delivery; then every node publishes, and each link (``sim.network.LinkChannel``, the proxy's
seeded ``fate``: loss, delay in ticks) decides when the message arrives: sent in tick k with delay d, it is used
from tick k + 1 + ceil(d/h), with age d at use. With ``closed_loop`` the MPC and the truth plants run as in
``run_reference``.

Faults swept (the faulty links are the paper's: those with a weight fault in the scenario):
  paper     a^f = a + amplitude sin(t) rand(t)                                     (Sec. V, eq. 4)
  fading    a^f = a (eps + (1 - eps) g(t)), g in [0, 1] smooth and seeded           (deep fading, Assumption 2 kept)
  onoff     link cut (nothing delivered, last value and weight held) for random dwell times, off-fraction f
  network   every link: loss probability p, constant delay d (``NetworkFault``)
  step      h in {1, 10, 50, 100} ms, with an explicit-Euler counterfactual of the same equations
  bias      a constant offset added to the leader-state estimate transmitted on one link (outside Assumption 2:
            a channel manipulation that is not a weight change)

Observers compared (``ObserverVariant``): the paper's adaptive c_S, c_Delta (c(0) = 1); fixed c = 1; fixed c = 10
(the tuned gain, chosen by the ``tuning`` sweep); each with or without delay compensation.

Metrics per run, on a 0.1 s grid, for e = max_i |xi_hat_i - xi_0|, max_i |S_hat_i - S_0|_F and
max_i |Delta_hat_i - Delta_i|: the time after which e stays below 1e-2 and 1e-4 until the end (None: not
settled), e at 10, 20 and 40 s, and the floor max e over the last 10 s. Closed loop: max_i |x_i - xi_0 - Delta_i|
at 10, 20 and 30 s.
"""

from __future__ import annotations

import bisect
import csv
import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.estimate import Estimate
from agents.follower_core import FollowerCore
from agents.observer import NeighbourEstimate, ObserverState, expm_action, observer_step
from agents.scenario import NetworkFault, Scenario
from sim.network.faults import EdgeFaults, LinkFaults
from sim.reference import ClosedLoop

log = logging.getLogger(__name__)

ERROR_KINDS = ("leader_state", "dynamics", "displacement")
ERROR_LABELS = {"leader_state": "leader state |xi_hat - xi_0|", "dynamics": "dynamics |S_hat - S_0|_F",
                "displacement": "displacement |Delta_hat - Delta|"}
THRESHOLDS = (1e-2, 1e-4)
SNAPSHOT_TIMES_S = (10.0, 20.0, 40.0)
FORMATION_TIMES_S = (10.0, 20.0, 30.0)
RECORD_PERIOD_S = 0.1
FLOOR_WINDOW_S = 10.0
DIVERGED_ERROR = 1e6
"""An estimation error above this (or not finite) ends the run as diverged."""
TUNED_GAIN = 10.0
"""The tuned fixed gain c_S = c_Delta (see the ``tuning`` sweep and docs/resilience.md)."""
BIAS_EDGE = "1-2"
BIAS_PER_COMPONENT = 0.1
"""The offset added to every component of the leader-state estimate transmitted on ``BIAS_EDGE``."""
FADING_KNOT_S = 2.0
ONOFF_CYCLE_S = 2.0
MPC_TIME_BUDGET_S = 0.5
"""Closed loop: the MPC's wall-clock budget, raised from 50 ms so a loaded machine cannot change the results."""


# --------------------------------------------------------------------------------------------------------
# Fault signals


class SmoothFadingSignal:
    """g(t) in [0, 1]: seeded knots every ``knot_s``, cosine-interpolated (so g' is bounded: Assumption 2).

    Knot values are u^2 with u uniform in [0, 1], so deep fades are common: g < 0.01 at one knot in ten.
    """

    def __init__(self, seed: Sequence[int], knot_s: float = FADING_KNOT_S) -> None:
        self._rng = np.random.default_rng(list(seed))
        self._knot_s = knot_s
        self._knots = np.empty(0)

    def __call__(self, t_s: float) -> float:
        position = max(0.0, t_s) / self._knot_s
        k = math.floor(position)
        while k + 1 >= self._knots.size:
            self._knots = np.concatenate([self._knots, self._rng.random(64) ** 2])
        s = position - k
        blend = 0.5 * (1.0 - math.cos(math.pi * s))  # 0 at the knot k, 1 at k + 1, zero slope at both
        return float(self._knots[k] + (self._knots[k + 1] - self._knots[k]) * blend)


class OnOffSchedule:
    """An intermittent link: alternating on and off dwell times, exponential with means (1 - f) T and f T.

    ``off_fraction`` f is the long-run fraction of time off; T = ``cycle_s``. The first state is drawn from the
    stationary distribution (off with probability f).
    """

    def __init__(self, seed: Sequence[int], off_fraction: float, cycle_s: float = ONOFF_CYCLE_S) -> None:
        if not 0.0 <= off_fraction < 1.0:
            raise ValueError(f"off_fraction must lie in [0, 1), got {off_fraction}")
        self.off_fraction = off_fraction
        self._rng = np.random.default_rng(list(seed))
        self._mean_s = {False: (1.0 - off_fraction) * cycle_s, True: off_fraction * cycle_s}
        self._off = bool(self._rng.random() < off_fraction)
        self._switches: list[float] = []  # times at which the state flips, increasing
        self._first_off = self._off
        self._horizon_s = 0.0

    def off(self, t_s: float) -> bool:
        """Whether the link is cut at t_s."""
        if self.off_fraction == 0.0:
            return False
        while self._horizon_s <= t_s:
            self._horizon_s += float(self._rng.exponential(self._mean_s[self._off]))
            self._switches.append(self._horizon_s)
            self._off = not self._off
        flips = bisect.bisect_right(self._switches, t_s)
        return self._first_off != bool(flips % 2)


class _SweptEdgeFaults(EdgeFaults):
    """One edge's faults for the benchmark: the scenario's (``base``) times a factor, plus an outage schedule."""

    def __init__(self, base: EdgeFaults, factor: Callable[[float], float] | None,
                 outage: OnOffSchedule | None, network: NetworkFault | None) -> None:
        super().__init__(base.edge)
        self._base = base
        self._factor = factor
        self._outage = outage
        self._network = network
        self._cut = NetworkFault(edge=base.edge.name, cut=True)

    def weight(self, t_s: float) -> float:
        value = self._base.weight(t_s)
        return value * self._factor(t_s) if self._factor is not None else value

    def network_at(self, t_s: float) -> NetworkFault | None:
        if self._outage is not None and self._outage.off(t_s):
            return self._cut  # the proxy's outage: nothing passes
        return self._network


# --------------------------------------------------------------------------------------------------------
# What is compared, and under what


@dataclass(frozen=True)
class ObserverVariant:
    """One observer configuration."""

    name: str
    adaptive: bool
    """The paper's adaptive c_S, c_Delta (eqs. 12, 14); False: fixed c = ``gain``."""
    gain: float = 1.0
    """c_S(0) = c_Delta(0)."""
    delay_compensation: bool = True
    scheme: str = "product"
    """'product' (agents.observer.observer_step) or 'euler' (explicit Euler counterfactual, not shipped)."""


ADAPTIVE = ObserverVariant("adaptive", True)
FIXED_1 = ObserverVariant("fixed c=1", False, 1.0)
FIXED_TUNED = ObserverVariant(f"fixed c={TUNED_GAIN:g}", False, TUNED_GAIN)
MAIN_VARIANTS = (ADAPTIVE, FIXED_1, FIXED_TUNED)


def uncompensated(variant: ObserverVariant) -> ObserverVariant:
    return dataclasses.replace(variant, name=f"{variant.name}, no delay comp.", delay_compensation=False)


def euler(variant: ObserverVariant) -> ObserverVariant:
    return dataclasses.replace(variant, name=f"{variant.name}, Euler (counterfactual)", scheme="euler")


def fixed(gain: float) -> ObserverVariant:
    return ObserverVariant(f"fixed c={gain:g}", False, gain)


@dataclass(frozen=True)
class Case:
    """One fault condition on one example."""

    example: str
    sweep: str
    label: str
    parameter: float
    """The swept value (for plots)."""
    paper_weights: bool = True
    """Keep the scenario's (the paper's) weight faults; False: nominal weights except the swept fault."""
    fading_eps: float | None = None
    off_fraction: float | None = None
    loss: float = 0.0
    delay_ms: float = 0.0
    step_s: float = 0.02
    bias: float = 0.0
    closed_loop: bool = False
    duration_s: float = 40.0


@dataclass(frozen=True)
class Task:
    case: Case
    variant: ObserverVariant
    seed: int


# --------------------------------------------------------------------------------------------------------
# The engine


def faulty_edges(scenario: Scenario) -> tuple[str, ...]:
    """The paper's faulty links: the edges that carry a weight fault in the scenario."""
    names = {f.edge for f in scenario.weight_faults}
    if "all" in names:
        return tuple(e.name for e in scenario.edges)
    return tuple(e.name for e in scenario.edges if e.name in names)


def configure(scenario: Scenario, case: Case, variant: ObserverVariant) -> Scenario:
    """The scenario as this task runs it: observer step, observer options, initial (or fixed) gains."""
    agents = tuple(
        dataclasses.replace(a, initial_dynamics_gain=variant.gain, initial_displacement_gain=variant.gain)
        for a in scenario.agents
    )
    return dataclasses.replace(
        scenario,
        agents=agents,
        timing=dataclasses.replace(scenario.timing, observer_step_s=case.step_s, duration_s=case.duration_s),
        observer=dataclasses.replace(scenario.observer, delay_compensation=variant.delay_compensation,
                                     adaptive_gains=variant.adaptive),
        weight_faults=scenario.weight_faults if case.paper_weights else (),
        network_faults=(),
        mpc=dataclasses.replace(scenario.mpc, time_budget_s=max(scenario.mpc.time_budget_s, MPC_TIME_BUDGET_S)),
    )


def edge_faults(scenario: Scenario, original: Scenario, case: Case, seed: int) -> dict[str, EdgeFaults]:
    """Per edge, the faults of this case (``scenario`` is configured, ``original`` names the faulty links)."""
    base = LinkFaults(scenario, seed)
    swept = set(faulty_edges(original))
    network = (
        NetworkFault(edge="all", drop=case.loss, delay_ms=case.delay_ms)
        if case.loss > 0.0 or case.delay_ms > 0.0 else None
    )
    out: dict[str, EdgeFaults] = {}
    for name, faults in base.edges.items():
        e = faults.edge
        factor = outage = None
        if name in swept and case.fading_eps is not None and case.fading_eps < 1.0:
            signal = SmoothFadingSignal((seed, e.source, e.target, 11))
            eps = case.fading_eps
            factor = _fading_factor(signal, eps)
        if name in swept and case.off_fraction:
            outage = OnOffSchedule((seed, e.source, e.target, 13), case.off_fraction)
        out[name] = _SweptEdgeFaults(faults, factor, outage, network) if factor or outage or network else faults
    return out


def _fading_factor(signal: SmoothFadingSignal, eps: float) -> Callable[[float], float]:
    return lambda t_s: eps + (1.0 - eps) * signal(t_s)  # weight = nominal (eps + (1 - eps) g(t))


class _NoMpc:
    """Stands in for the MPC when only the observers run."""


def run_task(task: Task, scenario: Scenario) -> dict[str, Any]:
    """Run one case with one observer variant and one seed; returns the metrics and the error series."""
    started = time.perf_counter()
    case, variant, seed = task.case, task.variant, task.seed
    sc = configure(scenario, case, variant)
    h = case.step_s
    ticks = round(case.duration_s / h)
    record_every = max(1, round(RECORD_PERIOD_S / h))
    bias = np.full(sc.leader_initial_state.shape, case.bias) if case.bias else None

    def transmit(name: str, message: Estimate) -> Estimate:
        if bias is not None and name == BIAS_EDGE:
            return dataclasses.replace(message, leader_state_estimate=message.leader_state_estimate + bias)
        return message

    def euler_step(f: FollowerCore, neighbours: list[NeighbourEstimate]) -> None:
        f.observer = euler_observer_step(f.observer, neighbours, f.spec.leader_state_gain, h,
                                         adaptive=variant.adaptive, delay_compensation=variant.delay_compensation)

    loop = ClosedLoop(sc, seed=seed, closed_loop=case.closed_loop, edge_faults=edge_faults(sc, scenario, case, seed),
                      transmit=transmit, observer_step=euler_step if variant.scheme == "euler" else None)
    followers, plants = loop.followers, loop.plants
    times: list[float] = []
    series: dict[str, list[float]] = {k: [] for k in (*ERROR_KINDS, "formation")}
    fallbacks = 0
    diverged = False

    def record(k: int) -> bool:
        times.append(round(k * h, 9))
        xi0 = loop.leader.state
        errors = {
            "leader_state": max(float(np.linalg.norm(f.observer.leader_state_estimate - xi0)) for f in followers),
            "dynamics": max(float(np.linalg.norm(f.observer.dynamics_matrix_estimate - sc.leader_dynamics_matrix))
                            for f in followers),
            "displacement": max(float(np.linalg.norm(f.observer.displacement_estimate - f.spec.displacement))
                                for f in followers),
            "formation": max(float(np.linalg.norm(p.state - xi0 - f.spec.displacement))
                             for p, f in zip(plants, followers, strict=True)) if plants else math.nan,
        }
        for key, value in errors.items():
            series[key].append(value)
        return all(math.isfinite(errors[k]) and errors[k] < DIVERGED_ERROR for k in ERROR_KINDS)

    def count_fallbacks() -> None:
        nonlocal fallbacks
        fallbacks += sum(int(d.fallback) for d in loop.decisions if d is not None)

    loop.start()
    if case.closed_loop:
        count_fallbacks()
    record(0)
    for k in range(1, ticks + 1):
        if loop.step() and case.closed_loop:
            count_fallbacks()
        if k % record_every == 0 and not record(k):
            diverged = True
            break
    channels = loop.channels.values()
    return {
        "task": task,
        "times": np.array(times),
        "series": {k: np.array(v) for k, v in series.items()},
        "diverged": diverged,
        "max_c_S": max(f.observer.dynamics_gain for f in followers),
        "max_c_Delta": max(f.observer.displacement_gain for f in followers),
        "mpc_fallbacks": fallbacks,
        "lost_fraction": sum(c.dropped for c in channels) / max(1, sum(c.sent for c in channels)),
        "wall_s": time.perf_counter() - started,
    }


def euler_observer_step(state: ObserverState, neighbours: Sequence[NeighbourEstimate], leader_state_gain: float,
                        step_s: float, *, adaptive: bool, delay_compensation: bool) -> ObserverState:
    """Counterfactual (not the product): one explicit Euler step of eqs. (9)-(14) with neighbours held.

        xi  <- xi + h (S_hat xi - c_xi eps_xi)
        S   <- S - h (c_S + |eps_S|^2) eps_S,     c_S <- c_S + h |eps_S|^2     (fixed: S <- S - h c_S eps_S)
        Delta likewise. Stable only while h d (c + |eps|^2) < 2 (d: the in-degree sum_j a_ij + b_i).
    """
    if not neighbours:
        return observer_step(state, [], leader_state_gain, step_s)
    degree = sum(nb.weight for nb in neighbours)
    s_hat, xi, delta_hat = state.dynamics_matrix_estimate, state.leader_state_estimate, state.displacement_estimate
    w_leader = sum(nb.weight * (expm_action(s_hat * nb.age_s, nb.leader_state_estimate)
                                if delay_compensation and nb.age_s > 0.0 else nb.leader_state_estimate)
                   for nb in neighbours)
    eps_xi = degree * xi - w_leader
    eps_s = degree * s_hat - sum(nb.weight * nb.dynamics_matrix_estimate for nb in neighbours)
    eps_d = degree * delta_hat - sum(nb.weight * nb.displacement_target for nb in neighbours)
    e_s, e_d = float(np.sum(eps_s * eps_s)), float(eps_d @ eps_d)
    rate_s = state.dynamics_gain + (e_s if adaptive else 0.0)
    rate_d = state.displacement_gain + (e_d if adaptive else 0.0)
    return ObserverState(
        xi + step_s * (s_hat @ xi - leader_state_gain * eps_xi),
        s_hat - step_s * rate_s * eps_s,
        delta_hat - step_s * rate_d * eps_d,
        state.dynamics_gain + (step_s * e_s if adaptive else 0.0),
        state.displacement_gain + (step_s * e_d if adaptive else 0.0),
    )


# --------------------------------------------------------------------------------------------------------
# Metrics


def settle_time(times: np.ndarray, values: np.ndarray, threshold: float, end_s: float) -> float | None:
    """The first grid time after which ``values`` stays below ``threshold`` until ``end_s``; None if never."""
    if times.size == 0 or times[-1] < end_s - 1e-9:
        return None  # diverged: the run stopped early
    above = np.nonzero(~(values < threshold))[0]
    if above.size == 0:
        return 0.0
    last = int(above[-1])
    return None if last == values.size - 1 else float(times[last + 1])


def value_at(times: np.ndarray, values: np.ndarray, t_s: float) -> float:
    """The recorded value at t_s (inf when the run diverged before t_s)."""
    index = int(np.searchsorted(times, t_s - 1e-9))
    if index >= times.size or abs(times[index] - t_s) > 1e-6:
        return math.inf
    return float(values[index])


def metrics(outcome: dict[str, Any]) -> dict[str, Any]:
    """The JSON record of one run."""
    task: Task = outcome["task"]
    case = task.case
    times, series = outcome["times"], outcome["series"]
    record: dict[str, Any] = {
        "example": case.example, "sweep": case.sweep, "case": case.label, "parameter": case.parameter,
        "observer": task.variant.name, "seed": task.seed, "step_s": case.step_s, "loss": case.loss,
        "delay_ms": case.delay_ms, "closed_loop": case.closed_loop, "duration_s": case.duration_s,
        "diverged": outcome["diverged"],
    }
    for kind in ERROR_KINDS:
        values = series[kind]
        entry: dict[str, Any] = {}
        for threshold in THRESHOLDS:
            entry[f"t_{threshold:g}"] = settle_time(times, values, threshold, case.duration_s)
        for t_s in SNAPSHOT_TIMES_S:
            if t_s <= case.duration_s + 1e-9:
                entry[f"at_{t_s:g}"] = value_at(times, values, t_s)
        tail = times >= case.duration_s - FLOOR_WINDOW_S - 1e-9
        entry["floor"] = float(np.max(values[tail])) if not outcome["diverged"] and tail.any() else math.inf
        record[kind] = entry
    record["all"] = {}  # all three estimates below the threshold
    for threshold in THRESHOLDS:
        settled = [record[kind][f"t_{threshold:g}"] for kind in ERROR_KINDS]
        record["all"][f"t_{threshold:g}"] = None if None in settled else max(settled)
    if case.closed_loop:
        record["formation"] = {f"at_{t:g}": value_at(times, series["formation"], t) for t in FORMATION_TIMES_S}
        record["mpc_fallbacks"] = outcome["mpc_fallbacks"]
    record["max_c_S"] = outcome["max_c_S"]
    record["max_c_Delta"] = outcome["max_c_Delta"]
    record["lost_fraction"] = round(outcome["lost_fraction"], 4)
    record["wall_s"] = round(outcome["wall_s"], 3)
    return record


# --------------------------------------------------------------------------------------------------------
# Plans

FADING_EPS = (1.0, 0.3, 0.1, 0.03, 0.01)
OFF_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 0.85)
LOSSES = (0.0, 0.1, 0.3, 0.6)
DELAYS_MS = (0.0, 50.0, 200.0)
STEPS_S = (0.001, 0.01, 0.05, 0.1)
TUNING_GAINS = (1.0, 3.0, 10.0, 30.0, 100.0)
FULL_SEEDS = (1, 2, 3, 4, 5)
QUICK_SEEDS = (1, 2, 3)
EXAMPLES = ("ex1", "ex2")


def _cases(example: str, sweeps: Iterable[str], *, fading: Sequence[float] = FADING_EPS,
           off: Sequence[float] = OFF_FRACTIONS, losses: Sequence[float] = LOSSES,
           delays: Sequence[float] = DELAYS_MS, steps: Sequence[float] = STEPS_S) -> list[tuple[Case, tuple]]:
    """(case, variants) pairs of the requested sweeps on one example."""
    out: list[tuple[Case, tuple]] = []
    for sweep in sweeps:
        if sweep == "paper":
            out.append((Case(example, "paper", "paper faults", 0.0), (*MAIN_VARIANTS, uncompensated(ADAPTIVE))))
        elif sweep == "tuning":
            out.append((Case(example, "tuning", "paper faults", 0.0), tuple(fixed(c) for c in TUNING_GAINS)))
        elif sweep == "fading":
            out += [(Case(example, "fading", f"eps={eps:g}", eps, paper_weights=False, fading_eps=eps),
                     MAIN_VARIANTS) for eps in fading]
        elif sweep == "onoff":
            out += [(Case(example, "onoff", f"off={f:g}", f, paper_weights=False, off_fraction=f), MAIN_VARIANTS)
                    for f in off]
        elif sweep == "network":
            variants = (*MAIN_VARIANTS, uncompensated(ADAPTIVE))
            out += [(Case(example, "network", f"loss={p:g}, delay={d:g} ms", p, loss=p, delay_ms=d), variants)
                    for d in delays for p in losses]
        elif sweep == "step":
            for h in steps:
                variants: tuple = MAIN_VARIANTS
                if h >= 0.01:
                    variants = (*MAIN_VARIANTS, euler(ADAPTIVE), euler(FIXED_TUNED))
                out.append((Case(example, "step", f"h={1000 * h:g} ms", h, step_s=h), variants))
        elif sweep == "bias":
            out.append((Case(example, "bias", f"bias {BIAS_PER_COMPONENT:g} on {BIAS_EDGE}", BIAS_PER_COMPONENT,
                             bias=BIAS_PER_COMPONENT), MAIN_VARIANTS))
        elif sweep == "closed_loop":
            loop = {"closed_loop": True, "duration_s": 30.0}
            out += [
                (Case(example, "closed_loop", "paper faults", 0.0, **loop), MAIN_VARIANTS),
                (Case(example, "closed_loop", "fading eps=0.01", 0.01, paper_weights=False, fading_eps=0.01,
                      **loop), MAIN_VARIANTS),
                (Case(example, "closed_loop", "off=0.85", 0.85, paper_weights=False, off_fraction=0.85, **loop),
                 MAIN_VARIANTS),
                (Case(example, "closed_loop", "loss=0.3, delay=200 ms", 0.3, loss=0.3, delay_ms=200.0, **loop),
                 (*MAIN_VARIANTS, uncompensated(ADAPTIVE))),
                (Case(example, "closed_loop", f"bias {BIAS_PER_COMPONENT:g} on {BIAS_EDGE}", BIAS_PER_COMPONENT,
                      bias=BIAS_PER_COMPONENT, **loop), MAIN_VARIANTS),
            ]
        else:
            raise ValueError(f"unknown sweep {sweep!r}")
    return out


def _tasks(pairs: Iterable[tuple[Case, tuple]], seeds: Sequence[int]) -> list[Task]:
    return [Task(case, variant, seed) for case, variants in pairs for variant in variants for seed in seeds]


def full_plan(seeds: Sequence[int] = FULL_SEEDS) -> list[Task]:
    """Every sweep of issue 5 on both examples (closed loop: Example 1)."""
    sweeps = ("paper", "tuning", "fading", "onoff", "network", "step", "bias")
    pairs = [p for ex in EXAMPLES for p in _cases(ex, sweeps)] + _cases("ex1", ("closed_loop",))
    tasks = _tasks(pairs, seeds)
    # The 1 ms runs cost 20x a 20 ms run: three seeds (the minimum) keep the benchmark inside its budget.
    return [t for t in tasks if not (t.case.step_s < 0.005 and t.seed not in seeds[:3])]


def quick_plan(seeds: Sequence[int] = QUICK_SEEDS) -> list[Task]:
    """A CI-sized slice: one or two points of every sweep, both examples, three seeds."""
    pairs: list[tuple[Case, tuple]] = []
    for ex in EXAMPLES:
        pairs += _cases(ex, ("paper", "bias"))
        pairs += _cases(ex, ("fading",), fading=(0.03,))
        pairs += _cases(ex, ("onoff",), off=(0.75,))
        pairs += _cases(ex, ("network",), losses=(0.3,), delays=(200.0,))
        pairs += _cases(ex, ("step",), steps=(0.05,))
    return _tasks(pairs, seeds)


# --------------------------------------------------------------------------------------------------------
# Running


@dataclass
class BenchResult:
    """All runs of one benchmark."""

    records: list[dict[str, Any]]
    outcomes: list[dict[str, Any]] = field(repr=False)
    wall_s: float
    workers: int
    quick: bool = False


def _run_one(args: tuple[Task, Scenario]) -> dict[str, Any]:
    return run_task(*args)


def run_benchmark(tasks: Sequence[Task], scenarios: dict[str, Scenario], *, workers: int = 1,
                  progress: Callable[[float], None] | None = None, quick: bool = False) -> BenchResult:
    """Run the tasks (in ``workers`` processes when > 1) and collect their metrics."""
    started = time.perf_counter()
    jobs = [(t, scenarios[t.case.example]) for t in tasks]
    # Expensive tasks first so the pool's tail is short.
    order = sorted(range(len(jobs)), key=lambda i: -_cost(jobs[i][0]))
    outcomes: list[dict[str, Any] | None] = [None] * len(jobs)
    if workers <= 1:
        for done, i in enumerate(order, 1):
            outcomes[i] = _run_one(jobs[i])
            if progress is not None:
                progress(done / len(jobs))
    else:
        import multiprocessing

        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for done, (i, outcome) in enumerate(zip(order, pool.map(_run_one, [jobs[i] for i in order]),
                                                    strict=True), 1):
                outcomes[i] = outcome
                if progress is not None:
                    progress(done / len(jobs))
    finished = [o for o in outcomes if o is not None]
    return BenchResult([metrics(o) for o in finished], finished, time.perf_counter() - started, workers, quick)


def _cost(task: Task) -> float:
    agents = 5.0 if task.case.example == "ex2" else 3.0
    return agents * task.case.duration_s / task.case.step_s * (4.0 if task.case.closed_loop else 1.0)


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


# --------------------------------------------------------------------------------------------------------
# Aggregation


def _key(record: dict[str, Any]) -> tuple[str, str, str, str]:
    return record["example"], record["sweep"], record["case"], record["observer"]


def group(records: Iterable[dict[str, Any]]) -> dict[tuple[str, str, str, str], list[dict[str, Any]]]:
    """Records per (example, sweep, case, observer), in plan order, one per seed."""
    out: dict[tuple[str, str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        out.setdefault(_key(r), []).append(r)
    return out


def field_of(record: dict[str, Any], path: str) -> float:
    """``'leader_state.t_0.0001'`` -> the value, None (not settled, diverged) -> inf."""
    kind, name = path.split(".", 1)
    value = record[kind].get(name) if kind in record else None
    return math.inf if value is None else float(value)


def stat(records: Sequence[dict[str, Any]], path: str, how: str = "median") -> float:
    values = np.array([field_of(r, path) for r in records])
    if how == "max":
        return float(np.max(values))
    if how == "min":
        return float(np.min(values))
    return float(np.median(values))  # inf when more than half the seeds did not settle


def cases_of(records: Iterable[dict[str, Any]], example: str, sweep: str) -> list[str]:
    seen: dict[str, None] = {}
    for r in records:
        if r["example"] == example and r["sweep"] == sweep:
            seen.setdefault(r["case"], None)
    return list(seen)


def observers_of(records: Iterable[dict[str, Any]], example: str, sweep: str) -> list[str]:
    seen: dict[str, None] = {}
    for r in records:
        if r["example"] == example and r["sweep"] == sweep:
            seen.setdefault(r["observer"], None)
    return list(seen)


ASSUMPTION_2_SWEEPS = ("paper", "fading", "onoff", "network", "step")
"""Sweeps whose faults keep Assumption 2 (weights keep their sign; outages and losses hold the last value)."""


def compare(records: Sequence[dict[str, Any]], better: str, worse: str, sweeps: Sequence[str],
            paths: Sequence[str], slack_s: float = RECORD_PERIOD_S + 1e-9) -> dict[str, Any]:
    """Per (example, case, seed, metric): is observer ``better`` no slower than ``worse`` (within ``slack_s``)?"""
    by_key = {(_key(r), r["seed"]): r for r in records}
    checked, exceptions, faster, ratios = 0, [], 0, []
    for r in records:
        if r["sweep"] not in sweeps or r["observer"] != better:
            continue
        other = by_key.get(((r["example"], r["sweep"], r["case"], worse), r["seed"]))
        if other is None:
            continue
        for path in paths:
            a, b = field_of(r, path), field_of(other, path)
            if math.isinf(a) and math.isinf(b):
                continue
            checked += 1
            if a > b + slack_s:
                exceptions.append({"example": r["example"], "sweep": r["sweep"], "case": r["case"],
                                   "seed": r["seed"], "metric": path, better: a, worse: b})
            elif a < b - slack_s:
                faster += 1
            if math.isfinite(a) and math.isfinite(b) and a > 0:
                ratios.append(b / a)
    return {"checked": checked, "exceptions": exceptions, "strictly_faster": faster,
            "median_speedup": float(np.median(ratios)) if ratios else math.nan}


SETTLE_PATHS = tuple(f"{k}.t_{t:g}" for k in ERROR_KINDS for t in THRESHOLDS)


def delay_compensation_verdict(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The leader-state floor with and without delay compensation, 200 ms on every link (issue 5 target)."""
    groups = group(records)
    out = []
    for example in EXAMPLES:
        for case in cases_of(records, example, "network"):
            on = groups.get((example, "network", case, ADAPTIVE.name))
            off = groups.get((example, "network", case, uncompensated(ADAPTIVE).name))
            if not on or not off:
                continue
            seeds_on = {r["seed"]: field_of(r, "leader_state.floor") for r in on}
            ratios = [field_of(r, "leader_state.floor") / max(seeds_on[r["seed"]], 1e-300)
                      for r in off if r["seed"] in seeds_on]
            out.append({
                "example": example, "case": case, "delay_ms": on[0]["delay_ms"], "loss": on[0]["loss"],
                "floor_compensated": stat(on, "leader_state.floor"),
                "floor_uncompensated": stat(off, "leader_state.floor"),
                "ratio_min_over_seeds": float(min(ratios)), "seeds": len(ratios),
            })
    return out


def diverged_runs(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{"example": r["example"], "sweep": r["sweep"], "case": r["case"], "observer": r["observer"],
             "seed": r["seed"]} for r in records if r["diverged"]]


def findings(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The measured claims the report states, computed from the records (also written to results.json)."""
    return {
        "adaptive_vs_fixed_1": compare(records, ADAPTIVE.name, FIXED_1.name, ASSUMPTION_2_SWEEPS, SETTLE_PATHS),
        "adaptive_vs_fixed_tuned": compare(records, ADAPTIVE.name, FIXED_TUNED.name, ASSUMPTION_2_SWEEPS,
                                           SETTLE_PATHS),
        "fixed_tuned_vs_adaptive": compare(records, FIXED_TUNED.name, ADAPTIVE.name, ASSUMPTION_2_SWEEPS,
                                           SETTLE_PATHS),
        "delay_compensation": delay_compensation_verdict(records),
        "diverged": diverged_runs(records),
        "tuning": tuning_summary(records),
    }


def tuning_summary(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per example, the median time until all three errors stay below 1e-4 for each fixed gain tried."""
    groups = group(records)
    out: dict[str, dict[str, float]] = {}
    for example in EXAMPLES:
        for observer in observers_of(records, example, "tuning"):
            runs = groups[(example, "tuning", "paper faults", observer)]
            out.setdefault(example, {})[observer.split("=")[1]] = stat(runs, "all.t_0.0001")
    return out


# --------------------------------------------------------------------------------------------------------
# Output: results.json, results.csv, series CSV, figures, report.md

STYLE = {
    ADAPTIVE.name: {"color": "tab:blue", "marker": "o", "ls": "-"},
    FIXED_1.name: {"color": "tab:orange", "marker": "^", "ls": "-"},
    FIXED_TUNED.name: {"color": "tab:green", "marker": "s", "ls": "-"},
    uncompensated(ADAPTIVE).name: {"color": "tab:blue", "marker": "o", "ls": "--"},
    euler(ADAPTIVE).name: {"color": "tab:purple", "marker": "x", "ls": ":"},
    euler(FIXED_TUNED).name: {"color": "tab:red", "marker": "x", "ls": ":"},
}
DELAY_COLORS = {0.0: "tab:gray", 50.0: "tab:olive", 200.0: "tab:red"}
NOT_SETTLED_Y = 60.0
"""Where a run that did not settle (or diverged) is drawn on the settling-time axes."""


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _flat(record: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in record.items():
        if isinstance(v, dict):
            for name, value in v.items():
                out[f"{k}.{name}"] = value
        else:
            out[k] = v
    return out


def write_results(result: BenchResult, out_dir: Path) -> dict[str, Any]:
    """results.json (meta, findings, records), results.csv and series_seed<N>.csv; returns the findings."""
    out_dir.mkdir(parents=True, exist_ok=True)
    found = findings(result.records)
    meta = {
        "benchmark": "resilience", "quick": result.quick, "runs": len(result.records),
        "wall_s": round(result.wall_s, 1), "workers": result.workers, "thresholds": THRESHOLDS,
        "record_period_s": RECORD_PERIOD_S,
        "floor_window_s": FLOOR_WINDOW_S, "tuned_gain": TUNED_GAIN, "bias_edge": BIAS_EDGE,
        "bias_per_component": BIAS_PER_COMPONENT, "fading_knot_s": FADING_KNOT_S, "onoff_cycle_s": ONOFF_CYCLE_S,
        "null_means": "not settled within the run (settling times) or diverged (values)",
    }
    document = {"meta": meta, "findings": found, "records": result.records}
    (out_dir / "results.json").write_text(json.dumps(_json_safe(document), indent=1) + "\n")
    rows = [_flat(_json_safe(r)) for r in result.records]  # blank cells: not settled / diverged
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    with (out_dir / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    first_seed = min((r["seed"] for r in result.records), default=0)
    with (out_dir / f"series_seed{first_seed}.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["example", "sweep", "case", "observer", "t_s", *ERROR_KINDS, "formation"])
        for outcome in result.outcomes:
            task: Task = outcome["task"]
            if task.seed != first_seed:
                continue
            s = outcome["series"]
            for index, t_s in enumerate(outcome["times"]):
                writer.writerow([task.case.example, task.case.sweep, task.case.label, task.variant.name, t_s,
                                 *(f"{s[k][index]:.6g}" for k in ERROR_KINDS),
                                 "" if math.isnan(s["formation"][index]) else f"{s['formation'][index]:.6g}"])
    return found


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 10, "axes.titlesize": 11, "legend.fontsize": 8.5})
    return plt


def _settle_axes(ax, records, example: str, sweep: str, path: str, x_of: Callable[[str], float],  # type: ignore[no-untyped-def]
                 observers: Sequence[str] | None = None) -> None:
    """Median settling time (bars: min..max over seeds) against the swept parameter, one line per observer."""
    groups = group(records)
    cases = cases_of(records, example, sweep)
    for observer in observers or observers_of(records, example, sweep):
        xs, med, low, high, unsettled = [], [], [], [], []
        for case in cases:
            runs = groups.get((example, sweep, case, observer))
            if not runs:
                continue
            m, lo, hi = (min(stat(runs, path, how), NOT_SETTLED_Y) for how in ("median", "min", "max"))
            xs.append(x_of(case))
            med.append(m)
            low.append(m - lo)
            high.append(hi - m)
            unsettled.append(m >= NOT_SETTLED_Y)
        if not xs:
            continue
        style = STYLE.get(observer, {"color": "gray", "marker": ".", "ls": "-"})
        ax.errorbar(xs, med, yerr=[low, high], color=style["color"], ls=style["ls"], marker=style["marker"],
                    ms=5, capsize=3, lw=1.4, label=observer)
        bad = [(x, y) for x, y, u in zip(xs, med, unsettled, strict=True) if u]
        if bad:
            ax.scatter(*zip(*bad, strict=True), s=90, facecolors="none", edgecolors=style["color"], lw=1.5)
    ax.axhline(40.0, color="k", lw=0.6, ls=":")
    ax.set_yscale("log")
    ax.set_ylim(0.08, NOT_SETTLED_Y * 1.6)
    ax.grid(alpha=0.3, which="both")


def _series_of(result: BenchResult, example: str, sweep: str, case: str, observer: str, seed: int | None = None):  # type: ignore[no-untyped-def]
    for outcome in result.outcomes:
        t: Task = outcome["task"]
        if (t.case.example, t.case.sweep, t.case.label, t.variant.name) == (example, sweep, case, observer) and (
            seed is None or t.seed == seed
        ):
            return outcome
    return None


def write_figures(result: BenchResult, out_dir: Path) -> list[Path]:
    """The report's PNGs; returns their paths."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    records = result.records
    paths: list[Path] = []
    sweeps = {r["sweep"] for r in records}

    def having(sweep: str) -> list[str]:
        return [e for e in EXAMPLES if any(r["example"] == e and r["sweep"] == sweep for r in records)]

    def save(fig, name: str) -> None:  # type: ignore[no-untyped-def]
        path = out_dir / name
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)

    def grid(sweep: str, x_of: Callable[[str], float], xlabel: str, name: str, title: str,
             xscale: str = "linear", invert: bool = False, observers: Sequence[str] | None = None) -> None:
        examples = having(sweep)
        fig, axes = plt.subplots(len(examples), 3, figsize=(13, 3.6 * len(examples) + 0.6), squeeze=False)
        for row, example in enumerate(examples):
            for col, kind in enumerate(ERROR_KINDS):
                ax = axes[row][col]
                _settle_axes(ax, records, example, sweep, f"{kind}.t_0.0001", x_of, observers)
                ax.set_xscale(xscale)
                if invert:
                    ax.invert_xaxis()
                ax.set_title(f"{example}: {ERROR_LABELS[kind]}")
                ax.set_xlabel(xlabel)
                if col == 0:
                    ax.set_ylabel("time to stay < 1e-4 [s]")
        axes[0][0].legend(loc="lower left")
        fig.suptitle(f"{title}\nmedian over seeds, bars min..max; circled at {NOT_SETTLED_Y:g} s: not settled "
                     "within 40 s (dotted line) or diverged", fontsize=11)
        fig.tight_layout()
        save(fig, name)

    def parameter(sweep: str) -> Callable[[str], float]:
        table = {r["case"]: r["parameter"] for r in records if r["sweep"] == sweep}
        return lambda case: float(table[case])

    if "fading" in sweeps:
        grid("fading", parameter("fading"), "eps (deepest fade: weight = eps x nominal)", "sweep_fading.png",
             "Deep fading on the faulty links: weight = nominal (eps + (1 - eps) g(t))", xscale="log", invert=True)
    if "onoff" in sweeps:
        grid("onoff", parameter("onoff"), "fraction of time the faulty links are cut", "sweep_onoff.png",
             "Intermittent near-outage on the faulty links (cut: nothing delivered, last value held)")
    if "step" in sweeps:
        grid("step", lambda case: 1000.0 * parameter("step")(case), "observer step h [ms]", "sweep_step.png",
             "Observer step h (paper faults): product scheme against an explicit-Euler counterfactual",
             xscale="log")
    if "tuning" in sweeps:
        _tuning_figure(plt, result, having("tuning"), save)
    if "network" in sweeps:
        _network_figure(plt, result, having("network"), save)
        _delay_series_figure(plt, result, having("network"), save)
    if "bias" in sweeps:
        _bias_figure(plt, result, having("bias"), save)
    if "closed_loop" in sweeps:
        _closed_loop_figure(plt, result, save)
    if "fading" in sweeps or "onoff" in sweeps:
        _fault_signal_figure(plt, save)
    if "fading" in sweeps:
        deepest = min(r["parameter"] for r in records if r["sweep"] == "fading")
        _timeseries_figure(plt, result, having("fading"), save, "fading", f"eps={deepest:g}")
    return paths


def _tuning_figure(plt, result: BenchResult, examples: Sequence[str], save) -> None:  # type: ignore[no-untyped-def]
    groups = group(result.records)
    fig, axes = plt.subplots(1, len(examples), figsize=(6.2 * len(examples), 4.2), squeeze=False)
    for ax, example in zip(axes[0], examples, strict=True):
        gains = [float(o.split("=")[1]) for o in observers_of(result.records, example, "tuning")]
        for kind, color in zip(ERROR_KINDS, ("tab:blue", "tab:orange", "tab:green"), strict=True):
            med = [min(stat(groups[(example, "tuning", "paper faults", fixed(c).name)], f"{kind}.t_0.0001"),
                       NOT_SETTLED_Y) for c in gains]
            ax.plot(gains, med, marker="o", color=color, label=ERROR_LABELS[kind])
        adaptive = groups.get((example, "paper", "paper faults", ADAPTIVE.name))
        if adaptive:
            for kind, color in zip(ERROR_KINDS, ("tab:blue", "tab:orange", "tab:green"), strict=True):
                ax.axhline(stat(adaptive, f"{kind}.t_0.0001"), color=color, ls="--", lw=0.9)
        ax.axvline(TUNED_GAIN, color="k", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("fixed gain c_S = c_Delta")
        ax.set_ylabel("time to stay < 1e-4 [s]")
        ax.set_title(f"{example}, paper faults (dashed: adaptive; dotted: chosen c)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="lower left")
    fig.tight_layout()
    save(fig, "tuning.png")


def _network_figure(plt, result: BenchResult, examples: Sequence[str], save) -> None:  # type: ignore[no-untyped-def]
    records = result.records
    groups = group(records)
    fig, axes = plt.subplots(len(examples), 2, figsize=(13, 3.9 * len(examples) + 0.4), squeeze=False)
    for row, example in enumerate(examples):
        cases = cases_of(records, example, "network")
        by_delay: dict[float, list[str]] = {}
        for case in cases:
            r = groups[(example, "network", case, ADAPTIVE.name)][0]
            by_delay.setdefault(r["delay_ms"], []).append(case)
        ax = axes[row][0]
        for delay, delay_cases in sorted(by_delay.items()):
            color = DELAY_COLORS.get(delay, "tab:brown")
            losses = [groups[(example, "network", c, ADAPTIVE.name)][0]["loss"] for c in delay_cases]
            for observer, ls in ((ADAPTIVE.name, "-"), (uncompensated(ADAPTIVE).name, "--")):
                if any((example, "network", c, observer) not in groups for c in delay_cases):
                    continue
                floors = [max(stat(groups[(example, "network", c, observer)], "leader_state.floor"), 1e-13)
                          for c in delay_cases]
                label = f"delay {delay:g} ms, {'compensated' if ls == '-' else 'not compensated'}"
                ax.plot(losses, floors, color=color, ls=ls, marker="o", label=label)
        ax.set_yscale("log")
        ax.annotate("compensated (solid): every delay at rounding level, lines overlap", xy=(0.02, 0.12),
                    xycoords="axes fraction", fontsize=8.5)
        ax.set_xlabel("loss probability (every link)")
        ax.set_ylabel("leader-state floor (max over 30-40 s)")
        ax.set_title(f"{example}: leader-state error floor, adaptive observer")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7.5, ncol=2, loc="center right")
        ax = axes[row][1]
        worst = max(by_delay)
        delay_cases = by_delay[worst]
        losses = [groups[(example, "network", c, ADAPTIVE.name)][0]["loss"] for c in delay_cases]
        for observer in (*(v.name for v in MAIN_VARIANTS), uncompensated(ADAPTIVE).name):
            if any((example, "network", c, observer) not in groups for c in delay_cases):
                continue
            style = STYLE[observer]
            med = [min(stat(groups[(example, "network", c, observer)], "all.t_0.0001"), NOT_SETTLED_Y)
                   for c in delay_cases]
            ax.plot(losses, med, color=style["color"], ls=style["ls"], marker=style["marker"], label=observer)
        ax.axhline(40.0, color="k", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_ylim(0.5, NOT_SETTLED_Y * 1.6)
        ax.set_xlabel("loss probability (every link)")
        ax.set_ylabel("time until all three < 1e-4 [s]")
        ax.set_title(f"{example}: delay {worst:g} ms ({NOT_SETTLED_Y:g} s: never)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, "sweep_network.png")


def _delay_series_figure(plt, result: BenchResult, examples: Sequence[str], save) -> None:  # type: ignore[no-untyped-def]
    fig, axes = plt.subplots(1, len(examples), figsize=(6.5 * len(examples), 4.0), squeeze=False)
    for ax, example in zip(axes[0], examples, strict=True):
        cases = [c for c in cases_of(result.records, example, "network") if "delay=200" in c]
        for case, color in zip(sorted({cases[0], cases[-1]}, key=cases.index), ("tab:blue", "tab:red"),
                               strict=False):
            for observer, ls in ((ADAPTIVE.name, "-"), (uncompensated(ADAPTIVE).name, "--")):
                outcome = _series_of(result, example, "network", case, observer)
                if outcome is None:
                    continue
                ax.semilogy(outcome["times"], np.maximum(outcome["series"]["leader_state"], 1e-13), color=color,
                            ls=ls, label=f"{case}, {'compensated' if ls == '-' else 'not compensated'}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("max_i |xi_hat_i - xi_0|")
        ax.set_title(f"{example}: delay compensation, 200 ms on every link (adaptive, first seed)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, "delay_compensation.png")


def _bias_figure(plt, result: BenchResult, examples: Sequence[str], save) -> None:  # type: ignore[no-untyped-def]
    fig, axes = plt.subplots(1, len(examples), figsize=(6.5 * len(examples), 4.0), squeeze=False)
    for ax, example in zip(axes[0], examples, strict=True):
        for case in cases_of(result.records, example, "bias"):
            for observer in (v.name for v in MAIN_VARIANTS):
                outcome = _series_of(result, example, "bias", case, observer)
                if outcome is None:
                    continue
                style = STYLE[observer]
                ax.semilogy(outcome["times"], np.maximum(outcome["series"]["leader_state"], 1e-13),
                            color=style["color"], label=f"{observer}: leader state")
                ax.semilogy(outcome["times"], np.maximum(outcome["series"]["dynamics"], 1e-13),
                            color=style["color"], ls=":", lw=0.9, label=f"{observer}: dynamics")
            dim = 3 if example == "ex1" else 6
            ax.axhline(BIAS_PER_COMPONENT * math.sqrt(dim), color="k", ls="--", lw=0.8, label="|bias|")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("max over followers")
        ax.set_title(f"{example}: bias {BIAS_PER_COMPONENT:g} per component on link {BIAS_EDGE} (first seed)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7.5, ncol=2)
    fig.tight_layout()
    save(fig, "bias.png")


def _closed_loop_figure(plt, result: BenchResult, save) -> None:  # type: ignore[no-untyped-def]
    records = result.records
    examples = [e for e in EXAMPLES if any(r["example"] == e and r["sweep"] == "closed_loop" for r in records)]
    for example in examples:
        cases = cases_of(records, example, "closed_loop")
        columns = 3
        rows = (len(cases) + columns) // columns  # one spare panel for the legend
        fig, axes = plt.subplots(rows, columns, figsize=(13, 3.4 * rows + 0.5), squeeze=False)
        flat = [ax for line in axes for ax in line]
        handles: dict[str, Any] = {}
        for ax, case in zip(flat, cases, strict=False):
            for observer in observers_of(records, example, "closed_loop"):
                outcome = _series_of(result, example, "closed_loop", case, observer)
                if outcome is None:
                    continue
                style = STYLE.get(observer, {"color": "gray", "ls": "-"})
                (line,) = ax.semilogy(outcome["times"], outcome["series"]["formation"], color=style["color"],
                                      ls=style["ls"], label=observer)
                handles.setdefault(observer, line)
            ax.set_title(case)
            ax.set_ylim(3e-4, 2.0)  # one scale for every panel
            ax.set_xlabel("t [s]")
            ax.set_ylabel("max_i |x_i - xi_0 - Delta_i|")
            ax.grid(alpha=0.3, which="both")
        for ax in flat[len(cases):]:
            ax.axis("off")
        flat[-1].legend(list(handles.values()), list(handles), loc="center", fontsize=10)
        fig.suptitle(f"{example} closed loop (MPC + plants): formation error, first seed", fontsize=11)
        fig.tight_layout()
        save(fig, f"closed_loop_{example}.png")


def _fault_signal_figure(plt, save) -> None:  # type: ignore[no-untyped-def]
    t = np.arange(0.0, 40.0, 0.02)
    fig, axes = plt.subplots(1, 2, figsize=(13, 3.4))
    signal = SmoothFadingSignal((1, 0, 1, 11))
    for eps, color in ((0.3, "tab:green"), (0.03, "tab:orange"), (0.01, "tab:red")):
        axes[0].semilogy(t, [eps + (1 - eps) * signal(x) for x in t], color=color, label=f"eps = {eps:g}")
    axes[0].set_title("deep fading: weight / nominal (one seed, one link)")
    axes[0].set_xlabel("t [s]")
    axes[0].grid(alpha=0.3, which="both")
    axes[0].legend()
    for k, f in enumerate((0.25, 0.5, 0.85)):
        schedule = OnOffSchedule((1, 0, 1, 13), f)
        axes[1].plot(t, [2 * k + (0.0 if schedule.off(x) else 1.0) for x in t], label=f"off-fraction {f:g}")
    axes[1].set_yticks([0, 1, 2, 3, 4, 5], ["off", "on", "off", "on", "off", "on"])
    axes[1].set_title("intermittent near-outage: link state (one seed, one link)")
    axes[1].set_xlabel("t [s]")
    axes[1].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    save(fig, "fault_signals.png")


def _timeseries_figure(plt, result: BenchResult, examples: Sequence[str], save, sweep: str, case: str) -> None:  # type: ignore[no-untyped-def]
    fig, axes = plt.subplots(len(examples), 3, figsize=(13, 3.3 * len(examples) + 0.5), squeeze=False, sharex=True)
    for row, example in enumerate(examples):
        for col, kind in enumerate(ERROR_KINDS):
            ax = axes[row][col]
            for observer in (v.name for v in MAIN_VARIANTS):
                outcome = _series_of(result, example, sweep, case, observer)
                if outcome is None:
                    continue
                style = STYLE[observer]
                ax.semilogy(outcome["times"], np.maximum(outcome["series"][kind], 1e-13), color=style["color"],
                            label=observer)
            for threshold in THRESHOLDS:
                ax.axhline(threshold, color="k", lw=0.6, ls=":")
            ax.set_title(f"{example}: {ERROR_LABELS[kind]}")
            ax.grid(alpha=0.3, which="both")
            if row == len(examples) - 1:
                ax.set_xlabel("t [s]")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{sweep} {case}: estimation errors (max over followers, first seed)", fontsize=11)
    fig.tight_layout()
    save(fig, f"timeseries_{sweep}.png")


def _t(value: float, end_s: float = 40.0) -> str:
    return f">{end_s:g}" if math.isinf(value) else f"{value:.1f}"


def _e(value: float) -> str:
    return "diverged" if math.isinf(value) else f"{value:.1e}"


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


SWEEP_TITLES = {
    "paper": "Paper faults (baseline)",
    "tuning": "Tuning the fixed gain",
    "fading": "Deep fading on the faulty links",
    "onoff": "Intermittent near-outage on the faulty links",
    "network": "Network: loss x delay on every link",
    "step": "Observer step h",
    "bias": "Outside Assumption 2: a biased transmitted value",
    "closed_loop": "Closed loop (MPC + plants)",
}
SWEEP_NOTES = {
    "paper": "The paper's own faults (Sec. V): a^f = a + amplitude sin(t) rand(t) on the faulty links, weights in "
             "[0.5, 1.5]; ideal network. The no-compensation row isolates what holding the neighbours' values over "
             "a 20 ms step costs without the beyond-paper propagation.",
    "tuning": "Fixed gains c_S = c_Delta = c on the paper's faults. The leader-state observer's gain c_xi is the "
              "paper's (fixed for every observer compared), so past some c only S_hat and Delta_hat get faster.",
    "fading": "The faulty links' weights are nominal (eps + (1 - eps) g(t)), g a seeded smooth signal in [0, 1] "
              f"(cosine-interpolated knots u^2 every {FADING_KNOT_S:g} s): deep but never zero (Assumption 2 "
              "holds; eps = 1 is the fault-free graph). Other links nominal; ideal network.",
    "onoff": "The faulty links are cut for random dwell times (exponential, mean cycle "
             f"{ONOFF_CYCLE_S:g} s) with the given long-run off fraction. A cut is the proxy's outage: nothing is "
             "delivered, the receiver keeps the last value and the weight stamped on it (what the product does; a "
             "weight of eps while off would be the fading sweep). Other links nominal.",
    "network": "Every link loses each message with the given probability and delivers the rest after the given "
               "delay (no jitter), through the proxy's `fate`; the paper's weight faults stay on. Delay "
               "compensation is compared on the adaptive observer.",
    "step": "The observer step h with the paper's faults, ideal network. The product integrates S and Delta with "
            "the exponential rule and the leader state with RK4; the explicit-Euler rows are a counterfactual "
            "(not shipped) showing what a naive discretisation of the same equations does.",
    "bias": f"Outside Assumption 2: every component of the leader-state estimate sent on link {BIAS_EDGE} carries "
            f"+{BIAS_PER_COMPONENT:g} (a channel manipulation that is not a weight change). The estimates converge, "
            "to the wrong value, whatever the gains: the known failure mode.",
    "closed_loop": "Example 1 with its MPC and truth plants in the most telling cases (30 s). Follower 2's drift "
                   "cos^2(x23) leaves a residual of ~2e-3 under sample-and-hold whatever the observer (Theorem 2's "
                   "ultimate bound), so differences show in the transient.",
}
SWEEP_FIGURES = {"fading": ["sweep_fading.png", "timeseries_fading.png"], "onoff": ["sweep_onoff.png"],
                 "network": ["sweep_network.png", "delay_compensation.png"], "step": ["sweep_step.png"],
                 "bias": ["bias.png"], "tuning": ["tuning.png"], "closed_loop": ["closed_loop_ex1.png"]}


def _settling_table(records: Sequence[dict[str, Any]], example: str, sweep: str) -> list[str]:
    groups = group(records)
    header = ["case", "observer", *(f"{k.split('_')[0]} < {t:g}" for k in ERROR_KINDS for t in THRESHOLDS)]
    rows = []
    for case in cases_of(records, example, sweep):
        for observer in observers_of(records, example, sweep):
            runs = groups.get((example, sweep, case, observer))
            if not runs:
                continue
            end = runs[0]["duration_s"]
            cells = [f"{_t(stat(runs, p), end)} ({_t(stat(runs, p, 'max'), end)})" for p in SETTLE_PATHS]
            rows.append([case, observer, *cells])
    return _table(header, rows)


def _values_table(records: Sequence[dict[str, Any]], example: str, sweep: str) -> list[str]:
    groups = group(records)
    end = max((r["duration_s"] for r in records if r["sweep"] == sweep), default=40.0)
    times = [t for t in SNAPSHOT_TIMES_S if t <= end + 1e-9]
    header = ["case", "observer", *(f"{k.split('_')[0]} @{t:g}s" for k in ERROR_KINDS for t in times)]
    rows = []
    for case in cases_of(records, example, sweep):
        for observer in observers_of(records, example, sweep):
            runs = groups.get((example, sweep, case, observer))
            if runs:
                rows.append([case, observer, *(_e(stat(runs, f"{k}.at_{t:g}")) for k in ERROR_KINDS for t in times)])
    return _table(header, rows)


def _compact_table(records: Sequence[dict[str, Any]], example: str) -> list[str]:
    """Per case: time until the leader-state estimate, and until both S_hat and Delta_hat, stay below 1e-4."""
    groups = group(records)
    observers = [v.name for v in MAIN_VARIANTS]
    rows = []
    for sweep in ("paper", "fading", "onoff", "network", "step", "bias"):
        for case in cases_of(records, example, sweep):
            row = [SWEEP_TITLES[sweep].split(":")[0].split(" (")[0], case]
            for paths in (("leader_state.t_0.0001",), ("dynamics.t_0.0001", "displacement.t_0.0001")):
                values = []
                for observer in observers:
                    runs = groups.get((example, sweep, case, observer))
                    values.append(max(stat(runs, p) for p in paths) if runs else math.nan)
                best = min((v for v in values if math.isfinite(v)), default=math.nan)
                row += ["" if math.isnan(v) else f"**{_t(v)}**" if v <= best + 1e-9 else _t(v) for v in values]
            rows.append(row)
    header = ["sweep", "case", *(f"xi: {o}" for o in observers), *(f"S, Delta: {o}" for o in observers)]
    return _table(header, rows)


def _claims(found: dict[str, Any]) -> list[str]:
    """The report's measured statements, generated from ``findings``."""
    lines = []
    a1 = found["adaptive_vs_fixed_1"]
    lines.append(
        f"- **Adaptive vs fixed c = 1** (sweeps inside Assumption 2: {', '.join(ASSUMPTION_2_SWEEPS)}; every seed, "
        f"error and threshold; {a1['checked']} comparisons): adaptive was slower by more than one 0.1 s record step "
        f"in {len(a1['exceptions'])}, strictly faster in {a1['strictly_faster']}; median speed-up "
        f"{a1['median_speedup']:.2f}x."
    )
    for x in a1["exceptions"][:8]:
        lines.append(f"  - exception: {x['example']} {x['sweep']} {x['case']} seed {x['seed']} {x['metric']}: "
                     f"{x[ADAPTIVE.name]:.1f} s vs {x[FIXED_1.name]:.1f} s")
    at = found["adaptive_vs_fixed_tuned"]
    ta = found["fixed_tuned_vs_adaptive"]
    lines.append(
        f"- **Adaptive vs tuned fixed c = {TUNED_GAIN:g}** ({at['checked']} comparisons): adaptive was faster "
        f"in {at['strictly_faster']}, slower in {len(at['exceptions'])}; median speed-up of c = {TUNED_GAIN:g} "
        f"over adaptive {ta['median_speedup']:.2f}x. Adaptivity does not beat the tuned fixed gain "
        f"{'anywhere' if at['strictly_faster'] == 0 else 'except in the cases listed'} in these sweeps."
    )
    for x in ta["exceptions"][:6]:  # where c = 10 was slower than adaptive
        lines.append(f"  - adaptive faster: {x['example']} {x['sweep']} {x['case']} seed {x['seed']} "
                     f"{x['metric']}: {x[ADAPTIVE.name]:.1f} s vs {x[FIXED_TUNED.name]:.1f} s")
    target = [d for d in found["delay_compensation"] if d["example"] == "ex2" and d["delay_ms"] == 200.0]
    for d in found["delay_compensation"]:
        if d["delay_ms"] == 200.0 and d["loss"] == 0.0:
            lines.append(
                f"- **Delay compensation, {d['example']}, 200 ms on every link**: leader-state floor "
                f"{d['floor_uncompensated']:.2e} without, {d['floor_compensated']:.2e} with compensation "
                f"(ratio >= {d['ratio_min_over_seeds']:.1e} on every seed)."
            )
    if target:
        worst = min(d["ratio_min_over_seeds"] for d in target)
        verdict = "met" if worst >= 10.0 else "NOT met"
        losses = ", ".join(f"{d['loss']:g}" for d in target)
        lines.append(f"- **Issue 5 target** (Example 2, 200 ms delay, floor down >= 10x): {verdict}; the smallest "
                     f"ratio over losses {{{losses}}} and seeds is {worst:.1e}.")
    for example, times in found["tuning"].items():
        lines.append(f"- **Tuning, {example}** (paper faults, time until all three < 1e-4, median): "
                     + ", ".join(f"c = {c}: {_t(v)} s" for c, v in times.items())
                     + f"; the chosen c = {TUNED_GAIN:g}.")
    product = [d for d in found["diverged"] if "Euler" not in d["observer"]]
    counterfactual = sorted({(d["example"], d["case"], d["observer"]) for d in found["diverged"]
                             if "Euler" in d["observer"]})
    lines.append(f"- **Divergence**: {len(product)} runs of the product's observers diverged"
                 + (f" ({', '.join(sorted({d['example'] + ' ' + d['case'] + ' ' + d['observer'] for d in product}))})"
                    if product else "") + ".")
    if counterfactual:
        lines.append("- **Explicit-Euler counterfactual** (not the product) diverged in: "
                     + "; ".join(f"{e} {c} {o.split(',')[0]}" for e, c, o in counterfactual) + ".")
    return lines


def write_report(result: BenchResult, out_dir: Path, figures: bool = True) -> Path:
    """Write results.json, results.csv, the series CSV, figures/*.png and report.md into out_dir."""
    found = write_results(result, out_dir)
    figure_paths = write_figures(result, out_dir / "figures") if figures else []
    have = {p.name for p in figure_paths}
    records = result.records
    seeds = sorted({r["seed"] for r in records})
    examples = [e for e in EXAMPLES if any(r["example"] == e for r in records)]
    sweeps = [s for s in SWEEP_TITLES if any(r["sweep"] == s for r in records)]
    lines = [
        f"# Resilience benchmark{' (quick slice)' if result.quick else ''}",
        "",
        f"{len(records)} runs, seeds {', '.join(map(str, seeds))}, {result.wall_s:.0f} s wall time on "
        f"{result.workers} worker process(es). Generated by `swarm bench resilience"
        f"{' --quick' if result.quick else ''}`; method and interpretation: `docs/resilience.md`.",
        "",
        "Observers run exactly as the product runs them (`FollowerCore.step_observer`: the exponential rule for "
        "S and Delta, RK4 for the leader state, neighbour values and weights held between deliveries, delay "
        "compensation on unless stated) on the reference simulation's tick loop, with the proxy's seeded per-link "
        f"`fate` for loss and delay. Errors are the maximum over followers, recorded every {RECORD_PERIOD_S:g} s; "
        "a settling time is the time after which the error stays below the threshold until the end of the run "
        f"(`>40`: never); the floor is the largest error over the last {FLOOR_WINDOW_S:g} s.",
        "",
        "## What the benchmark shows",
        "",
        *_claims(found),
        "",
    ]
    for example in examples:
        lines += [f"### {example}: time until the estimates stay below 1e-4 [s], median over seeds (bold: "
                  "fastest; xi: leader state; S, Delta: the slower of the dynamics-matrix and displacement "
                  "estimates)", "", *_compact_table(records, example), ""]
    for sweep in sweeps:
        lines += [f"## {SWEEP_TITLES[sweep]}", "", SWEEP_NOTES[sweep], ""]
        lines += [f"![{name}](figures/{name})" for name in SWEEP_FIGURES.get(sweep, []) if name in have]
        lines.append("")
        if sweep == "network" and found["delay_compensation"]:
            lines += ["### Delay compensation: leader-state floor (max over the last 10 s; median over seeds)", ""]
            lines += _table(
                ["example", "delay [ms]", "loss", "compensated", "not compensated", "ratio (smallest over seeds)"],
                ([d["example"], f"{d['delay_ms']:g}", f"{d['loss']:g}", _e(d["floor_compensated"]),
                  _e(d["floor_uncompensated"]), f"{d['ratio_min_over_seeds']:.1e}"]
                 for d in found["delay_compensation"]))
            lines.append("")
        for example in examples:
            if not cases_of(records, example, sweep):
                continue
            if sweep == "closed_loop":
                lines += [f"### {example}: formation error max_i |x_i - xi_0 - Delta_i| (median over seeds)", ""]
                lines += _formation_table(records, example)
                lines.append("")
            lines += [f"### {example}: settling times [s], median (worst) over seeds", ""]
            lines += _settling_table(records, example, sweep)
            lines += ["", f"### {example}: errors at fixed times (median over seeds)", ""]
            lines += _values_table(records, example, sweep)
            lines.append("")
    if "fault_signals.png" in have:
        lines += ["## Fault signals used", "", "![fault_signals](figures/fault_signals.png)", ""]
    lines += ["## Runtime", "", f"{len(records)} runs in {result.wall_s:.0f} s on {result.workers} worker(s); "
              f"sum of run times {sum(r['wall_s'] for r in records):.0f} s.", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines))
    return path


def _formation_table(records: Sequence[dict[str, Any]], example: str) -> list[str]:
    groups = group(records)
    rows = []
    for case in cases_of(records, example, "closed_loop"):
        for observer in observers_of(records, example, "closed_loop"):
            runs = groups.get((example, "closed_loop", case, observer))
            if runs:
                rows.append([case, observer, *(_e(stat(runs, f"formation.at_{t:g}")) for t in FORMATION_TIMES_S),
                             str(int(np.median([r["mpc_fallbacks"] for r in runs])))])
    return _table(["case", "observer", *(f"@{t:g}s" for t in FORMATION_TIMES_S), "fallbacks (median)"], rows)


def headline(records: Sequence[dict[str, Any]]) -> list[str]:
    """The report's measured statements as plain console lines."""
    return [line.replace("**", "") for line in _claims(findings(records)) if not line.startswith("  ")]


def load_result(out_dir: Path) -> BenchResult:
    """A finished benchmark read back from its results.json and series CSV (to re-draw the report)."""
    document = json.loads((out_dir / "results.json").read_text())
    records = document["records"]
    meta = document["meta"]
    cases = {(r["example"], r["sweep"], r["case"]): Case(r["example"], r["sweep"], r["case"], r["parameter"],
                                                        step_s=r["step_s"], loss=r["loss"], delay_ms=r["delay_ms"],
                                                        closed_loop=r["closed_loop"], duration_s=r["duration_s"])
             for r in records}
    series_files = sorted(out_dir.glob("series_seed*.csv"))
    outcomes: list[dict[str, Any]] = []
    if series_files:
        seed = int(series_files[0].stem.removeprefix("series_seed"))
        columns: dict[tuple[str, str, str, str], list[list[float]]] = {}
        with series_files[0].open(newline="") as handle:
            for row in csv.DictReader(handle):
                key = (row["example"], row["sweep"], row["case"], row["observer"])
                columns.setdefault(key, []).append(
                    [float(row["t_s"]), *(float(row[k]) for k in ERROR_KINDS),
                     float(row["formation"]) if row["formation"] else math.nan])
        for (example, sweep, label, observer), values in columns.items():
            array = np.array(values)
            outcomes.append({
                "task": Task(cases[(example, sweep, label)], ObserverVariant(observer, adaptive=False), seed),
                "times": array[:, 0],
                "series": {k: array[:, 1 + j] for j, k in enumerate((*ERROR_KINDS, "formation"))},
            })
    return BenchResult(records, outcomes, float(meta["wall_s"]), int(meta["workers"]), bool(meta["quick"]))
