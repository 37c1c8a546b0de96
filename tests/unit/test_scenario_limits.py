"""Scenario files that used to crash or run unbounded: each is now one clear ScenarioError naming the key and,
for resources, the limit (the loader's limits are in agents/scenario/limits.py)."""

from __future__ import annotations

import os
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from agents.errors import ScenarioError
from agents.scenario import BUILTIN_SCENARIO_DIR, load_scenario, parse_scenario

EX2 = tomllib.loads((BUILTIN_SCENARIO_DIR / "ex2.toml").read_text())


def _with(path: list[Any], value: Any) -> dict[str, Any]:
    data: Any = tomllib.loads((BUILTIN_SCENARIO_DIR / "ex2.toml").read_text())
    node = data
    for step in path[:-1]:
        node = node.setdefault(step, {}) if isinstance(step, str) else node[step]
    node[path[-1]] = value
    return data


CASES = [
    (["seed"], -1, "seed", "must be >= 0"),
    (["leader", "initial_state"], [1e300, *EX2["leader"]["initial_state"][1:]], "leader.initial_state", r"1e\+09"),
    (["agent_defaults", "c"], 1e300, "c", r"1e\+09"),
    (["timing", "duration_s"], 1e7, "timing.duration_s", "resource limit"),
    (["timing", "observer_step_s"], 1e-9, "timing", "resource limit|whole multiple"),
    (["timing", "horizon_s"], 1000.0, "timing.horizon_s", "resource limit"),
    (["observer", "substeps"], 10**6, "observer.substeps", "resource limit"),
    (["mpc", "substeps_per_move"], 10**6, "mpc.substeps_per_move", "resource limit"),
    (["mpc", "max_iterations"], 0, "mpc.max_iterations", "must be >= 1"),
    (["seed"], 2**70, "seed", "resource limit|1e\\+09|<="),
]


@pytest.mark.parametrize(("path", "value", "key", "rule"), CASES, ids=[".".join(map(str, c[0])) for c in CASES])
def test_a_bad_or_unbounded_value_is_one_error_with_its_key(path: list[Any], value: Any, key: str, rule: str) -> None:
    data = _with(path, value)
    if path[0] == "agent_defaults" and "agent_defaults" not in EX2:
        data["agents"][0][path[-1]] = value
        del data["agent_defaults"]
    with pytest.raises(ScenarioError) as raised:
        parse_scenario(data)
    assert key in raised.value.key and re.search(rule, str(raised.value)), str(raised.value)


def test_too_many_followers_is_refused_with_the_limit() -> None:
    data = _with(["seed"], 1)
    data["agents"] = [dict(data["agents"][0], id=k + 1) for k in range(2000)]
    with pytest.raises(ScenarioError, match="at most 200"):
        parse_scenario(data)


def test_files_that_are_not_scenarios_fail_cleanly(tmp_path: Path) -> None:
    not_utf8 = tmp_path / "latin1.toml"
    not_utf8.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # reading it would block for ever
    directory = tmp_path / "dir.toml"
    directory.mkdir()
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * 1_100_000 + "\n")
    for path, rule in ((not_utf8, "not UTF-8"), (fifo, "not a regular file"), (directory, "not a regular file"),
                       (big, "resource limit"), (tmp_path / "missing.toml", "does not exist")):
        with pytest.raises(ScenarioError, match=rule):
            load_scenario(path)
