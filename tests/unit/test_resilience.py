"""The resilience benchmark: its engine is the product's loop, and the orderings it reports hold on every seed
of a small slice.

Only orderings that hold robustly are asserted (measured margins in docs/resilience.md):
- inside Assumption 2, the adaptive observer is never slower than fixed c = 1 (measured 1.4x faster, median);
- with 200 ms on every link, delay compensation lowers Example 2's leader-state floor by far more than 10x
  (measured 0.45 -> 1e-11);
- a biased transmitted value leaves a leader-state floor of the order of the bias whatever the gains;
- the explicit-Euler counterfactual of the adaptive law diverges on Example 2 at h = 50 ms where the product's
  exponential rule does not (h d (c + |eps|^2) ~ 3.4 > 2 at follower 4's displacement estimate).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

from agents.scenario import NetworkFault, Scenario
from sim.resilience import analysis, engine, metrics, report, results
from sim.resilience.plan import ADAPTIVE, BIAS_PER_COMPONENT, FIXED_1, Case, Task, euler, uncompensated
from sim.world.reference import run_reference

SEEDS = (1, 2, 3)


def _slice() -> list[Task]:
    nocomp = uncompensated(ADAPTIVE)
    pairs = [
        (Case("ex1", "paper", "paper faults", 0.0), (ADAPTIVE, FIXED_1)),
        (Case("ex1", "fading", "eps=0.03", 0.03, paper_weights=False, fading_eps=0.03), (ADAPTIVE, FIXED_1)),
        (Case("ex2", "network", "loss=0.3, delay=200 ms", 0.3, loss=0.3, delay_ms=200.0), (ADAPTIVE, nocomp)),
        (Case("ex2", "bias", "bias 0.1 on 1-2", 0.1, bias=BIAS_PER_COMPONENT), (ADAPTIVE,)),
    ]
    return [Task(case, v, seed) for case, variants in pairs for v in variants for seed in SEEDS]


@pytest.fixture(scope="module")
def bench(ex1: Scenario, ex2: Scenario) -> results.BenchResult:
    # 27 observer-only runs of 40 s in this process: ~15 s on an idle core.
    return engine.run_benchmark(_slice(), {"ex1": ex1, "ex2": ex2}, workers=1)


def _reference_max(rows: list[dict], column: str) -> dict[float, float]:
    out: dict[float, float] = {}
    for r in rows:
        out[r["t_s"]] = max(out.get(r["t_s"], 0.0), r[column])
    return out


@pytest.mark.parametrize("network", [False, True])
def test_engine_is_the_reference_loop(ex1: Scenario, network: bool) -> None:
    # The benchmark drives the reference loop (ClosedLoop) with its own edge faults; with the same faults it must
    # compute the same numbers as run_reference (equal to rounding), ideal network and lossy, delayed network.
    duration = 8.0
    case = Case("ex1", "paper", "paper faults", 0.0, duration_s=duration,
                  loss=0.3 if network else 0.0, delay_ms=60.0 if network else 0.0)
    outcome = engine.run_task(Task(case, ADAPTIVE, 4), ex1)
    scenario = ex1
    if network:
        scenario = dataclasses.replace(ex1, network_faults=(NetworkFault(edge="all", drop=0.3, delay_ms=60.0),))
    rows = run_reference(scenario, seed=4, duration_s=duration, closed_loop=False).log.rows
    for kind, column in (("leader_state", "leader_state_error"), ("dynamics", "dynamics_error"),
                         ("displacement", "displacement_error")):
        reference = _reference_max(rows, column)
        times = outcome["times"]
        compared = 0
        for t_s, value in reference.items():
            index = int(np.argmin(np.abs(times - t_s)))
            assert abs(times[index] - t_s) < 1e-9
            assert outcome["series"][kind][index] == pytest.approx(value, rel=1e-12, abs=1e-300)
            compared += 1
        assert compared == round(duration / ex1.timing.mpc_period_s) + 1


def test_adaptive_is_never_slower_than_fixed_c1_inside_assumption_2(bench: results.BenchResult) -> None:
    result = analysis.compare(bench.records, ADAPTIVE.name, FIXED_1.name, analysis.ASSUMPTION_2_SWEEPS,
                              analysis.SETTLE_PATHS)
    assert result["checked"] >= 30
    assert result["exceptions"] == []
    assert result["strictly_faster"] > result["checked"] / 2


def test_delay_compensation_lowers_the_leader_state_floor_on_every_seed(bench: results.BenchResult) -> None:
    [verdict] = analysis.delay_compensation_verdict(bench.records)
    assert verdict["example"] == "ex2" and verdict["seeds"] == len(SEEDS)
    assert verdict["ratio_min_over_seeds"] >= 10.0  # the benchmark's target; measured ~1e10
    assert verdict["floor_uncompensated"] > 0.1  # the lag v * delay is real (~0.45 here)
    assert verdict["floor_compensated"] < 1e-6
    assert not analysis.diverged_runs(bench.records)


def test_a_biased_value_is_the_known_failure_mode(bench: results.BenchResult) -> None:
    # Outside Assumption 2: the estimates converge, to the wrong value. The dynamics and displacement estimates
    # do not see the bias (only xi_hat is offset) and still converge.
    bias_norm = BIAS_PER_COMPONENT * math.sqrt(6)
    biased = [r for r in bench.records if r["sweep"] == "bias"]
    assert len(biased) == len(SEEDS)  # one biased run a seed: an empty loop would check nothing
    for r in biased:
        assert r["leader_state"]["floor"] > 0.3 * bias_norm
        assert r["leader_state"]["t_0.01"] is None
        assert r["dynamics"]["floor"] < 1e-8 and r["displacement"]["floor"] < 1e-8


def test_explicit_euler_breaks_where_the_product_scheme_does_not(ex2: Scenario) -> None:
    case = Case("ex2", "step", "h=50 ms", 0.05, step_s=0.05)
    assert engine.run_task(Task(case, euler(ADAPTIVE), 1), ex2)["diverged"]
    product = engine.run_task(Task(case, ADAPTIVE, 1), ex2)
    assert not product["diverged"]
    assert metrics.metrics(product)["all"]["t_0.0001"] < 20.0


def delay_compensation_verdict(text: str) -> str | None:
    """The report's verdict on the delay-compensation target ("met" or "NOT met"), None if the line is missing."""
    match = re.search(r"^- \*\*Delay-compensation target\*\* \([^)]*\): (met|NOT met);", text, re.M)
    return match.group(1) if match else None


def test_the_verdict_reader_tells_met_from_not_met() -> None:
    line = "- **Delay-compensation target** (Example 2, 200 ms delay, floor down >= 10x): {}; the smallest ratio"
    assert delay_compensation_verdict(line.format("met")) == "met"
    assert delay_compensation_verdict(line.format("NOT met")) == "NOT met"
    assert delay_compensation_verdict("no such line; met") is None


def test_report_is_written(bench: results.BenchResult, tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = report.write_report(bench, tmp_path, figures=True)
    text = path.read_text()
    assert delay_compensation_verdict(text) == "met"
    document = json.loads((tmp_path / "results.json").read_text())
    assert len(document["records"]) == len(bench.records)
    assert document["findings"]["adaptive_vs_fixed_1"]["exceptions"] == []
    assert (tmp_path / "results.csv").read_text().count("\n") == len(bench.records) + 1
    figures = {p.name for p in (tmp_path / "figures").glob("*.png")}
    assert {"delay_compensation.png", "sweep_network.png", "bias.png", "sweep_fading.png"} <= figures
    for name in figures:
        assert f"figures/{name}" in text or name in ("fault_signals.png",) or name.startswith("timeseries")
