"""The in-process sweep: each lie of each size on each scenario in the reference closed loop
(``sim.world.reference.ClosedLoop``), and the paper's faults without a liar (false alarms).

Per run: when the liar's out-neighbours stopped trusting it (time to detect, from the onset), whom else anyone
stopped trusting (an honest node accused: a false alarm), and how far the honest followers got from formation
after the onset: max over t >= onset of |p_i - p_0 - Delta_i| (positions, m), the truth plants' own.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

from agents.scenario import Scenario
from bench.insider.lies import Lie
from sim.resilience.engine import configure
from sim.resilience.links import edge_faults
from sim.resilience.plan import ADAPTIVE, DELAYS_MS, FADING_EPS, LOSSES, OFF_FRACTIONS, Case
from sim.results.runlog import formation_error
from sim.world.reference import ClosedLoop

END_AFTER_ONSET_S = 12.0
"""How long each run goes on after the lie's onset (the issue saw the damage within 8 s)."""


def run_lie(scenario: Scenario, lie: Lie | None, *, seed: int = 1, end_s: float | None = None) -> dict[str, Any]:
    """One closed-loop run of ``scenario`` with ``lie`` (None: honest), the measures above."""
    started = time.perf_counter()
    onset_s = lie.onset_s if lie is not None else 23.0
    end_s = onset_s + END_AFTER_ONSET_S if end_s is None else end_s
    loop = ClosedLoop(scenario, seed=seed, transmit=lie.transmit() if lie is not None else None)
    liar = lie.liar if lie is not None else None
    honest = [f for f in loop.followers if f.id != liar]
    worst = {f.id: 0.0 for f in honest}
    loop.start()
    for _ in range(round(end_s / loop.observer_step_s)):
        loop.step()
        if loop.t_s >= onset_s:
            for index, f in enumerate(loop.followers):
                if f.id in worst:
                    worst[f.id] = max(worst[f.id], _position_error(loop, index))
    detections = [(f.id, d) for f in honest for d in f.insider.distrusted.values()]
    of_liar = [d.t_s - onset_s for _, d in detections if d.neighbour == liar]
    out_neighbours = {e.target for e in scenario.edges if e.source == liar} if liar is not None else set()
    caught_by = {i for i, d in detections if d.neighbour == liar}
    return {
        "scenario": scenario.name, "lie": lie.label if lie is not None else "none",
        "detected": bool(of_liar), "time_to_detect_s": min(of_liar) if of_liar else math.nan,
        "all_out_neighbours_s": max(of_liar) if caught_by >= out_neighbours and of_liar else math.nan,
        "false_alarms": [f"{i} distrusts {d.neighbour} at {d.t_s:.2f} s: {d.check}" for i, d in detections
                         if d.neighbour != liar],
        "holding": [f.id for f in honest if f.holding],
        "honest_max_error_m": max(worst.values()), "per_follower_m": worst,
        "wall_s": time.perf_counter() - started,
    }


def _position_error(loop: ClosedLoop, index: int) -> float:
    """|p_i - p_0 - Delta_i| of the truth plant of follower ``loop.followers[index]`` (m)."""
    core = loop.followers[index]
    return formation_error(core.spec.displacement, loop.plants[index].state, loop.leader.state,
                           position_dim=core.position_dim)


def fault_cases(example: str, quick: bool) -> list[Case]:
    """The resilience benchmark's faults (``sim.resilience.plan``): the paper's, fading, on-off, loss x delay."""
    fading = (0.1, 0.01) if quick else FADING_EPS
    off = (0.5, 0.85) if quick else OFF_FRACTIONS
    network = [(0.3, 200.0)] if quick else [(p, d) for p in LOSSES for d in DELAYS_MS]
    cases = [Case(example, "paper", "paper faults", 0.0, closed_loop=True)]
    cases += [Case(example, "fading", f"fading eps={eps:g}", eps, paper_weights=False, fading_eps=eps,
                   closed_loop=True) for eps in fading]
    cases += [Case(example, "onoff", f"off={f:g}", f, paper_weights=False, off_fraction=f, closed_loop=True)
              for f in off]
    cases += [Case(example, "network", f"loss={p:g}, delay={d:g} ms", p, loss=p, delay_ms=d, closed_loop=True)
              for p, d in network]
    return cases


def run_faults(scenario: Scenario, case: Case, seed: int) -> dict[str, Any]:
    """The resilience benchmark's run of ``case`` (its own configuration and link faults), honest, with the
    scenario's insider detection: every detection is a false alarm."""
    started = time.perf_counter()
    sc = dataclasses.replace(configure(scenario, case, ADAPTIVE), insider=scenario.insider)  # checks back on
    loop = ClosedLoop(sc, seed=seed, closed_loop=case.closed_loop, edge_faults=edge_faults(sc, scenario, case, seed))
    loop.start()
    worst = 0.0
    for _ in range(round(case.duration_s / case.step_s)):
        loop.step()
    for index in range(len(loop.followers)):
        worst = max(worst, _position_error(loop, index))
    alarms = [f"{f.id} distrusts {d.neighbour} at {d.t_s:.2f} s: {d.check} ({d.residual:.3g} > {d.bound:.3g})"
              for f in loop.followers for d in f.insider.distrusted.values()]
    return {"scenario": scenario.name, "case": case.label, "seed": seed, "false_alarms": alarms,
            "final_error_m": worst, "wall_s": time.perf_counter() - started}
