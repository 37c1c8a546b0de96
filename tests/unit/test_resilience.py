"""The resilience benchmark (issue 5): its engine is the product's loop, its fault models are what they say, and
the orderings it reports hold on every seed of a small slice.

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

import numpy as np
import pytest

from agents.scenario import NetworkFault, Scenario
from sim import resilience as R
from sim.cli.bench import main as bench_main
from sim.world.reference import run_reference

SEEDS = (1, 2, 3)


def _slice() -> list[R.Task]:
    nocomp = R.uncompensated(R.ADAPTIVE)
    pairs = [
        (R.Case("ex1", "paper", "paper faults", 0.0), (R.ADAPTIVE, R.FIXED_1)),
        (R.Case("ex1", "fading", "eps=0.03", 0.03, paper_weights=False, fading_eps=0.03), (R.ADAPTIVE, R.FIXED_1)),
        (R.Case("ex2", "network", "loss=0.3, delay=200 ms", 0.3, loss=0.3, delay_ms=200.0), (R.ADAPTIVE, nocomp)),
        (R.Case("ex2", "bias", "bias 0.1 on 1-2", 0.1, bias=R.BIAS_PER_COMPONENT), (R.ADAPTIVE,)),
    ]
    return [R.Task(case, v, seed) for case, variants in pairs for v in variants for seed in SEEDS]


@pytest.fixture(scope="module")
def bench(ex1: Scenario, ex2: Scenario) -> R.BenchResult:
    # 27 observer-only runs of 40 s in this process: ~15 s on an idle core.
    return R.run_benchmark(_slice(), {"ex1": ex1, "ex2": ex2}, workers=1)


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
    case = R.Case("ex1", "paper", "paper faults", 0.0, duration_s=duration,
                  loss=0.3 if network else 0.0, delay_ms=60.0 if network else 0.0)
    outcome = R.run_task(R.Task(case, R.ADAPTIVE, 4), ex1)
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


def test_adaptive_is_never_slower_than_fixed_c1_inside_assumption_2(bench: R.BenchResult) -> None:
    result = R.compare(bench.records, R.ADAPTIVE.name, R.FIXED_1.name, R.ASSUMPTION_2_SWEEPS, R.SETTLE_PATHS)
    assert result["checked"] >= 30
    assert result["exceptions"] == []
    assert result["strictly_faster"] > result["checked"] / 2


def test_delay_compensation_lowers_the_leader_state_floor_on_every_seed(bench: R.BenchResult) -> None:
    [verdict] = R.delay_compensation_verdict(bench.records)
    assert verdict["example"] == "ex2" and verdict["seeds"] == len(SEEDS)
    assert verdict["ratio_min_over_seeds"] >= 10.0  # the issue's target; measured ~1e10
    assert verdict["floor_uncompensated"] > 0.1  # the lag v * delay is real (~0.45 here)
    assert verdict["floor_compensated"] < 1e-6
    assert not R.diverged_runs(bench.records)


def test_a_biased_value_is_the_known_failure_mode(bench: R.BenchResult) -> None:
    # Outside Assumption 2: the estimates converge, to the wrong value. The dynamics and displacement estimates
    # do not see the bias (only xi_hat is offset) and still converge.
    bias_norm = R.BIAS_PER_COMPONENT * math.sqrt(6)
    for r in (r for r in bench.records if r["sweep"] == "bias"):
        assert r["leader_state"]["floor"] > 0.3 * bias_norm
        assert r["leader_state"]["t_0.01"] is None
        assert r["dynamics"]["floor"] < 1e-8 and r["displacement"]["floor"] < 1e-8


def test_explicit_euler_breaks_where_the_product_scheme_does_not(ex2: Scenario) -> None:
    case = R.Case("ex2", "step", "h=50 ms", 0.05, step_s=0.05)
    assert R.run_task(R.Task(case, R.euler(R.ADAPTIVE), 1), ex2)["diverged"]
    product = R.run_task(R.Task(case, R.ADAPTIVE, 1), ex2)
    assert not product["diverged"]
    assert R.metrics(product)["all"]["t_0.0001"] < 20.0


def test_report_is_written(bench: R.BenchResult, tmp_path) -> None:  # type: ignore[no-untyped-def]
    report = R.write_report(bench, tmp_path, figures=True)
    text = report.read_text()
    assert "Issue 5 target" in text and "met" in text
    document = json.loads((tmp_path / "results.json").read_text())
    assert len(document["records"]) == len(bench.records)
    assert document["findings"]["adaptive_vs_fixed_1"]["exceptions"] == []
    assert (tmp_path / "results.csv").read_text().count("\n") == len(bench.records) + 1
    figures = {p.name for p in (tmp_path / "figures").glob("*.png")}
    assert {"delay_compensation.png", "sweep_network.png", "bias.png", "sweep_fading.png"} <= figures
    for name in figures:
        assert f"figures/{name}" in text or name in ("fault_signals.png",) or name.startswith("timeseries")


def test_fading_signal_is_seeded_smooth_and_in_range() -> None:
    g = R.SmoothFadingSignal((1, 0, 1, 11))
    t = np.arange(0.0, 200.0, 0.01)
    values = np.array([g(x) for x in t])
    assert values.min() >= 0.0 and values.max() <= 1.0
    assert values.min() < 0.01  # deep fades happen (knots are u^2)
    # |g'| <= pi/2 per knot interval (cosine blend of a jump <= 1 over 2 s): bounded, as Assumption 2 wants.
    assert np.max(np.abs(np.diff(values))) / 0.01 <= math.pi / (2 * R.FADING_KNOT_S) + 1e-6
    again = R.SmoothFadingSignal((1, 0, 1, 11))
    assert [again(x) for x in t[:500]] == list(values[:500])


@pytest.mark.parametrize("fraction", [0.0, 0.25, 0.85])
def test_on_off_schedule_has_the_requested_off_fraction(fraction: float) -> None:
    schedule = R.OnOffSchedule((3, 1, 2, 13), fraction)
    t = np.arange(0.0, 2000.0, 0.1)
    off = np.mean([schedule.off(x) for x in t])
    assert off == pytest.approx(fraction, abs=0.03)  # 1000 cycles of 2 s: the mean's spread is below 0.01


def test_settle_time_semantics() -> None:
    t = np.arange(0.0, 4.01, 1.0)
    assert R.settle_time(t, np.array([1.0, 1e-3, 1e-5, 1e-5, 1e-5]), 1e-4, 4.0) == 2.0
    assert R.settle_time(t, np.array([1.0, 1e-5, 1.0, 1e-5, 1e-5]), 1e-4, 4.0) == 3.0  # must *stay* below
    assert R.settle_time(t, np.array([1.0, 1e-5, 1e-5, 1e-5, 1.0]), 1e-4, 4.0) is None
    assert R.settle_time(t[:3], np.array([1e-5, 1e-5, 1e-5]), 1e-4, 4.0) is None  # diverged: stopped early


def test_plans_cover_the_issue() -> None:
    full = R.full_plan()
    sweeps = {t.case.sweep for t in full}
    assert sweeps >= {"fading", "onoff", "network", "step", "bias", "closed_loop", "tuning"}
    assert {t.case.fading_eps for t in full if t.case.sweep == "fading"} == set(R.FADING_EPS)
    assert {(t.case.loss, t.case.delay_ms) for t in full if t.case.sweep == "network"} == {
        (p, d) for p in R.LOSSES for d in R.DELAYS_MS}
    assert {0.001, 0.01, 0.05} <= {t.case.step_s for t in full if t.case.sweep == "step"}
    for case, variant in {(t.case, t.variant) for t in full}:
        assert len({t.seed for t in full if t.case == case and t.variant == variant}) >= 3
    quick = R.quick_plan()
    assert len(quick) < len(full) / 5


def test_cli_rejects_too_few_seeds(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_main(["resilience", "--seeds", "2"]) == 2
    assert "at least 3" in capsys.readouterr().err
