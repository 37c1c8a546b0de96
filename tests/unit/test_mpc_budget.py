"""The realtime MPC budget is on the solving thread's CPU time: preemption is not the solver's (defect: a loaded
machine made solves time out). The solver is wrapped so that a solve takes a known wall or CPU time."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from agents.mpc import FormationMpc
from agents.scenario import Scenario


class _Slowed:
    """The CasADi solver, preceded by ``sleep_s`` of sleeping (wall time, no CPU) or ``spin_s`` of busy work."""

    def __init__(self, solver: Any, *, sleep_s: float = 0.0, spin_s: float = 0.0) -> None:
        self.solver, self.sleep_s, self.spin_s = solver, sleep_s, spin_s

    def __call__(self, **args: Any) -> Any:
        time.sleep(self.sleep_s)  # as if preempted: the thread uses no CPU meanwhile
        until = time.thread_time() + self.spin_s
        while time.thread_time() < until:
            pass
        return self.solver(**args)

    def stats(self) -> dict[str, Any]:
        return self.solver.stats()


def _problem(ex1: Scenario) -> tuple[FormationMpc, tuple[np.ndarray, ...]]:
    spec = ex1.agent(1)
    mpc = FormationMpc(spec, ex1.timing, ex1.mpc)
    xi = ex1.leader_initial_state
    # Estimates converged, the follower 0.1 off its place: (16g) is feasible, the solver is asked.
    args = (xi + spec.displacement + np.array([0.1, 0.0, 0.0]), xi, ex1.leader_dynamics_matrix, spec.displacement)
    return mpc, args


def test_a_solve_preempted_past_the_budget_is_still_applied(ex1: Scenario) -> None:
    mpc, args = _problem(ex1)
    assert mpc.decide(*args).source == "mpc"  # the baseline: a quick solve is used
    # Each solve sleeps 300 ms (wall time, as if preempted) and uses a few ms of CPU, against a 100 ms budget.
    # On this VM a thread's CPU clock also runs while the host has its virtual CPU descheduled: measured jumps
    # of 10-20 ms in isolation and > 100 ms once in CI. So five tries: a wall-time budget would refuse all five.
    mpc.time_budget_s = 0.1
    solver = mpc._solver
    decisions = []
    for _ in range(5):
        mpc._solver = _Slowed(solver, sleep_s=0.3)
        decisions.append(mpc.decide(*args))
    assert all(d.solve_s > 0.25 for d in decisions)  # the wall time is what is reported
    assert sum(d.source == "mpc" for d in decisions) >= 3  # but not held against the budget


def test_a_solve_using_more_cpu_than_the_budget_falls_back_to_lemma_1(ex1: Scenario) -> None:
    mpc, args = _problem(ex1)
    mpc.time_budget_s = 0.1
    mpc._solver = _Slowed(mpc._solver, spin_s=0.2)  # twice the budget in CPU time
    decision = mpc.decide(*args)
    assert decision.source == "timeout" and decision.fallback
    assert np.all(decision.input >= ex1.agent(1).input_lower) and np.all(decision.input <= ex1.agent(1).input_upper)


def test_no_budget_means_no_timeout(ex1: Scenario) -> None:
    mpc, args = _problem(ex1)
    assert mpc.time_budget_s is None  # lockstep's MPC: deterministic, the iteration limit is the budget
    mpc._solver = _Slowed(mpc._solver, spin_s=0.04)
    assert mpc.decide(*args).source == "mpc"


def test_cpu_time_of_a_solve_is_close_to_its_wall_time_on_an_idle_thread(ex1: Scenario) -> None:
    # thread_time only counts the calling thread: if the solver ran work on other threads the budget would
    # undercount. On an unloaded thread CPU and wall time of a solve agree; this checks they are not far apart
    # (CPU >= 30 % of wall: loose, a loaded CI machine preempts).
    mpc, args = _problem(ex1)
    mpc.decide(*args)
    wall = time.perf_counter()
    cpu = time.thread_time()
    for _ in range(20):
        mpc.decide(*args)
    wall, cpu = time.perf_counter() - wall, time.thread_time() - cpu
    assert cpu >= 0.3 * wall, (cpu, wall)
