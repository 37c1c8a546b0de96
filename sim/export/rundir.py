"""A finished run read back from its directory: log.csv's rows grouped by MPC instant, events.jsonl, the scenario.

Used by `swarm export mcap` and by `swarm view RUN_DIR` (the replay). Positions are in the paper's world frame
(NWU: x North, y West, z Up; docs/architecture.md, "Frames and thrust"): a follower's state x_i (r*n,) holds n position
components then their derivatives (eq. 1), so the position is x_i[:n] with n = len(x_i) / r and
r = len(lambda_i) + 1 (the sliding variable's order, eq. 16b); n < 3 is padded with zeros. Its slot is
xi_0 + Delta_i (the formation it must hold, eq. 5), the virtual leader's position xi_0[:n].
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.errors import ScenarioError, SwarmError
from agents.scenario import Scenario, load_scenario, resolve_scenario
from agents.scenario.model import AgentSpec
from sim.results.runlog import ERROR_COLUMNS  # the four error norms of log.csv (one definition)


class RunDirError(SwarmError, ValueError):
    """A directory that is not a readable run (no log.csv, an unknown scenario)."""


def position_dims(spec: AgentSpec) -> int:
    """n, the number of position components of follower ``spec``'s state (module docstring)."""
    order = len(spec.sliding_lambdas) + 1
    return max(1, spec.initial_state.shape[0] // order)


def position_xyz(state: np.ndarray, n: int) -> tuple[float, float, float]:
    """The first ``n`` components of ``state`` as (x, y, z) in metres, zero-padded to three."""
    head = [float(v) for v in state[:min(n, 3)]]
    return (*head, *([0.0] * (3 - len(head))))  # type: ignore[return-value]


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


@dataclass
class Row:
    """One row of log.csv: follower ``agent`` at MPC instant ``t_s``."""

    t_s: float
    agent: int
    errors: dict[str, float]
    """The four error norms (``ERROR_COLUMNS``)."""
    input: list[float]
    """u_i applied (m,)."""
    fallback: bool
    solve_ms: float
    state: np.ndarray
    """x_i (r*n,)."""
    leader: np.ndarray
    """xi_0(t), the virtual leader's true state (r*n,)."""
    weights: dict[str, float]
    """The edges' weights at t (NaN before the first message on that edge)."""
    source: str


@dataclass
class RunData:
    """A finished run: scenario, rows in time order, events (events.jsonl) and the summary."""

    directory: Path
    scenario: Scenario
    rows: list[Row]
    events: list[dict[str, Any]]
    summary: dict[str, Any]

    @property
    def mode(self) -> str:
        """lockstep or realtime (the summary's; ``unknown`` without one)."""
        return str(self.summary.get("mode", "unknown"))

    def slot(self, row: Row) -> tuple[float, float, float]:
        """Follower ``row.agent``'s slot xi_0 + Delta_i at ``row.t_s`` (x, y, z), metres."""
        spec = self.scenario.agent(row.agent)
        return position_xyz(row.leader + spec.displacement, position_dims(spec))

    def position(self, row: Row) -> tuple[float, float, float]:
        """Follower ``row.agent``'s position at ``row.t_s`` (x, y, z), metres."""
        return position_xyz(row.state, position_dims(self.scenario.agent(row.agent)))

    def leader_position(self, row: Row) -> tuple[float, float, float]:
        """The virtual leader's position xi_0[:n] at ``row.t_s``."""
        return position_xyz(row.leader, position_dims(self.scenario.agent(row.agent)))


def _indexed(header: list[str], prefix: str) -> list[str]:
    names = [h for h in header if h.startswith(prefix) and h[len(prefix):].isdigit()]
    return sorted(names, key=lambda h: int(h[len(prefix):]))


def read_rows(path: Path) -> list[Row]:
    """log.csv's rows, in file order (time, then agent)."""
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        header = list(reader.fieldnames or [])
        missing = [c for c in ("t_s", "agent", *ERROR_COLUMNS) if c not in header]
        if missing:
            raise RunDirError(f"{path} lacks the column(s) {', '.join(missing)}: not a run's log.csv")
        inputs, states, leader = _indexed(header, "u_"), _indexed(header, "x_"), _indexed(header, "xi0_")
        weights = [h for h in header if h.startswith("w_")]
        rows = []
        for rec in reader:
            rows.append(Row(
                t_s=_number(rec["t_s"]), agent=int(rec["agent"]),
                errors={c: _number(rec[c]) for c in ERROR_COLUMNS},
                input=[_number(rec[c]) for c in inputs], fallback=rec.get("fallback") == "1",
                solve_ms=_number(rec.get("solve_ms", "nan")),
                state=np.array([_number(rec[c]) for c in states]),
                leader=np.array([_number(rec[c]) for c in leader]),
                weights={c[2:]: _number(rec[c]) for c in weights}, source=rec.get("source", "")))
    return rows


def read_events(path: Path) -> list[dict[str, Any]]:
    """events.jsonl's fault events (a missing file is none; an unreadable line is skipped)."""
    if not path.is_file():
        return []
    events = []
    for line in path.read_text().splitlines():
        try:
            event = json.loads(line)
        except ValueError:
            continue
        if isinstance(event, dict):
            events.append(event)
    return events


def read_run(directory: Path, scenario: str | Path | None = None) -> RunData:
    """The run in ``directory``; ``scenario`` (a built-in name or a .toml) defaults to summary.json's name.

    Raises RunDirError for a directory without log.csv or a scenario that cannot be found.
    """
    log_csv = directory / "log.csv"
    if not log_csv.is_file():
        raise RunDirError(f"{directory} has no log.csv: not a finished run's directory")
    summary: dict[str, Any] = {}
    if (directory / "summary.json").is_file():
        try:
            summary = json.loads((directory / "summary.json").read_text())
        except ValueError:
            summary = {}
    name = scenario or summary.get("scenario")
    if not name:
        raise RunDirError(f"{directory}: summary.json names no scenario: give --scenario")
    try:
        loaded = load_scenario(resolve_scenario(name))
    except ScenarioError as exc:
        raise RunDirError(f"{directory}: cannot load its scenario {name!r} ({exc}): give --scenario PATH.toml") \
            from None
    rows = read_rows(log_csv)
    return RunData(directory, loaded, rows, read_events(directory / "events.jsonl"), summary)
