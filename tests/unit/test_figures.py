"""The figures from a log whose followers have different rows (a late or restarted follower's are fewer)."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.scenario import load_scenario
from sim.results.figures import write_figures
from sim.world.reference import run_reference

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("example", ["ex1", "ex2"])
def test_every_figure_is_drawn_when_a_follower_misses_rows(example: str, tmp_path: Path) -> None:
    log = run_reference(load_scenario(ROOT / "deploy" / "scenarios" / f"{example}.toml"), duration_s=1.0).log
    before = len(log.rows)
    log.rows = [r for r in log.rows if not (r["agent"] == 2 and r["t_s"] < 0.5)]
    assert len(log.rows) < before
    paths = write_figures(log, tmp_path)
    assert sorted(p.name for p in paths) == ["estimation_errors.png", "formation_errors.png", "inputs.png",
                                            "outputs.png", "weights.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)
