"""Shared fixtures: the shipped scenarios, loaded once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "deploy" / "scenarios"


@pytest.fixture(scope="session")
def ex1() -> Scenario:
    return load_scenario(SCENARIOS / "ex1.toml")


@pytest.fixture(scope="session")
def ex2() -> Scenario:
    return load_scenario(SCENARIOS / "ex2.toml")
