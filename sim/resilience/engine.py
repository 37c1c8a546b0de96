"""The benchmark's engine: configure a scenario for a case, run one task, run a plan (in worker processes).

What runs (``run_task``): the reference simulation's loop itself (``sim.world.reference.ClosedLoop``), given the swept
link faults (``sim.resilience.links``) and, where a case needs them, its hooks (a bias on a transmitted value,
the explicit-Euler counterfactual of ``sim.resilience.euler``). Tick k of the observer step h: each follower
advances its observers from (k-1)h to kh with ``agents.follower_core.FollowerCore.step_observer`` (the
product's exponential/RK4 scheme, neighbour values held, delay compensation as configured), holding the newest
message delivered on each in-edge and the edge weight stamped on it at delivery; then every node publishes, and
each link (``sim.network.LinkChannel``, the proxy's seeded ``fate``: loss, delay in ticks) decides when the
message arrives: sent in tick k with delay d, it is used from tick k + 1 + ceil(d/h), with age d at use. With
``closed_loop`` the MPC and the truth plants run as in ``run_reference``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from agents.estimate import Estimate
from agents.follower_core import FollowerCore
from agents.observer import NeighbourEstimate
from agents.scenario import Scenario
from sim.resilience.euler import euler_observer_step
from sim.resilience.links import edge_faults
from sim.resilience.metrics import DIVERGED_ERROR, ERROR_KINDS, RECORD_PERIOD_S, metrics
from sim.resilience.plan import BIAS_EDGE, Case, ObserverVariant, Task
from sim.resilience.results import BenchResult
from sim.results.runlog import errors
from sim.world.reference import ClosedLoop

MPC_TIME_BUDGET_S = 0.5
"""Closed loop: the MPC's wall-clock budget, raised from 50 ms so a loaded machine cannot change the results."""


def configure(scenario: Scenario, case: Case, variant: ObserverVariant) -> Scenario:
    """The scenario as this task runs it: observer step, observer options, initial (or fixed) gains, no insider
    checks (``agents.insider``)."""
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
        # The paper's observers, compared as they are: no insider checks (their false alarms under these faults
        # are bench.insider's measure; a slow fixed-gain variant can miss a settling deadline).
        insider=dataclasses.replace(scenario.insider, detect=False, trimmed_neighbours=0),
    )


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
        # The log's norms (sim.results.runlog.errors), the worst follower's of each.
        per_follower = [errors(sc, f.id, plants[index].state if plants else None, xi0, f.observer.leader_state_estimate,
                               f.observer.dynamics_matrix_estimate, f.observer.displacement_estimate)
                        for index, f in enumerate(followers)]
        worst = {kind: max(e[f"{kind}_error"] for e in per_follower) for kind in (*ERROR_KINDS, "formation")}
        if not plants:
            worst["formation"] = math.nan  # observers alone: no state to be in formation
        for key, value in worst.items():
            series[key].append(value)
        return all(math.isfinite(worst[k]) and worst[k] < DIVERGED_ERROR for k in ERROR_KINDS)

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


def _run_one(args: tuple[Task, Scenario]) -> dict[str, Any]:
    """``run_task`` with one argument, for ``ProcessPoolExecutor.map`` (a module-level function: picklable)."""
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
    """A task's relative cost: agents x observer ticks, closed loop (MPC and plants) 4x."""
    agents = 5.0 if task.case.example == "ex2" else 3.0
    return agents * task.case.duration_s / task.case.step_s * (4.0 if task.case.closed_loop else 1.0)


def default_workers() -> int:
    """Worker processes by default: one per CPU, at most 2."""
    return max(1, min(2, os.cpu_count() or 1))

