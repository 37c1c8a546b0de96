"""The plans cover every sweep with at least three seeds per (case, observer), and the CLI refuses fewer seeds
(orderings are only claimed when they hold across seeds)."""

from __future__ import annotations

import pytest

from sim.cli.bench import main as bench_main
from sim.resilience import plan


def test_plans_cover_every_sweep() -> None:
    full = plan.full_plan()
    sweeps = {t.case.sweep for t in full}
    assert sweeps >= {"fading", "onoff", "network", "step", "bias", "closed_loop", "tuning"}
    assert {t.case.fading_eps for t in full if t.case.sweep == "fading"} == set(plan.FADING_EPS)
    assert {(t.case.loss, t.case.delay_ms) for t in full if t.case.sweep == "network"} == {
        (p, d) for p in plan.LOSSES for d in plan.DELAYS_MS}
    assert {0.001, 0.01, 0.05} <= {t.case.step_s for t in full if t.case.sweep == "step"}
    for case, variant in {(t.case, t.variant) for t in full}:
        assert len({t.seed for t in full if t.case == case and t.variant == variant}) >= 3
    quick = plan.quick_plan()
    assert len(quick) < len(full) / 5


def test_cli_rejects_too_few_seeds(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_main(["resilience", "--seeds", "2"]) == 2
    assert "at least 3" in capsys.readouterr().err
