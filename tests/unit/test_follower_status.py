"""sim.results.runlog.FollowerStatus: a follower's status read once, its error norms from the one function.

The recorder's log row, the launcher's live table and the view's sample of the same status must show the same
four errors, and those must be the paper's norms computed by hand.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from agents import wire
from agents.kinds import Mode
from agents.leader_core import LeaderTrajectory
from agents.scenario import load_scenario
from sim.results.recorder import Recorder
from sim.results.runlog import ERROR_COLUMNS, FollowerStatus, formation_error
from sim.results.status import StatusBoard
from sim.view.model import sample_from_status

EX1 = load_scenario(Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "ex1.toml")
ROOT = "t/run1"


def _body(agent: int = 2, t: float = 0.4) -> dict[str, Any]:
    return {"agent": agent, "t": t, "pid": 100, "x": [0.3, -1.2, 2.5], "xi": [1.0, 0.5, -0.25],
            "S": [0.0, 1.0, 0.0, -1.0, 0.0, 0.5, 0.25, 0.0, 0.0], "D": [0.1, 0.2, 0.3], "u": [0.7], "source": "mpc",
            "solve_ms": 1.5, "sliding": 0.125, "feasible": True, "cS": 2.0, "cD": 3.0, "missed_deadlines": 0,
            "late_ticks": 0, "superseded": 0, "received": 7, "rejected": {"stale": 2}, "tick": 40, "instant": t,
            "solve_cpu_ms": 1.25, "weights": {"1-2": 0.5}, "fallbacks": 1, "silent_s": 0.0, "lift_off": False,
            "vehicle": {"kind": "plant"}}


def _by_hand(body: dict[str, Any]) -> dict[str, float]:
    xi0 = LeaderTrajectory.of(EX1).at(body["t"])
    d = EX1.agent(body["agent"]).displacement
    return {
        "formation_error": float(np.linalg.norm(np.array(body["x"]) - xi0 - d)),
        "leader_state_error": float(np.linalg.norm(np.array(body["xi"]) - xi0)),
        "dynamics_error": float(np.linalg.norm(np.array(body["S"]).reshape(3, 3) - EX1.leader_dynamics_matrix)),
        "displacement_error": float(np.linalg.norm(np.array(body["D"]) - d)),
    }


def test_the_status_is_read_once_into_typed_values() -> None:
    body = _body()
    status = FollowerStatus.from_report(body)
    assert (status.agent, status.t_s, status.source, status.received, status.fallbacks) == (2, 0.4, "mpc", 7, 1)
    assert status.dynamics_matrix_estimate.shape == (3, 3) and status.dynamics_matrix_estimate[1, 2] == 0.5
    assert status.solve_ms == 1.5 and status.solve_cpu_ms == 1.25 and status.weights == {"1-2": 0.5}
    older = {k: v for k, v in body.items() if k not in ("solve_cpu_ms", "lift_off", "silent_s", "weights")}
    old = FollowerStatus.from_report(older)  # an older follower's status: what it did not send has its default
    assert math.isnan(old.solve_cpu_ms) and not old.lift_off and old.silent_s == 0.0 and old.weights == {}


def test_the_log_the_table_and_the_view_show_the_same_errors_the_papers_norms() -> None:
    body = _body()
    expected = _by_hand(body)
    assert all(v > 0.1 for v in expected.values())  # none trivially zero
    payload = wire.encode_report("status", wire.STATUS_FIELDS, body)

    recorder = Recorder(EX1, 1, Mode.LOCKSTEP, EX1.timing.duration_s)
    assert recorder.take(f"{ROOT}/status/2", payload)
    (log_row,) = recorder.run_log().rows
    board = StatusBoard(EX1)
    board.take(f"{ROOT}/status/2", payload)
    table_row = board.rows({})[1]
    sample = sample_from_status(EX1, LeaderTrajectory.of(EX1), body)

    assert {c: log_row[c] for c in ERROR_COLUMNS} == expected
    assert {c: table_row[c] for c in ERROR_COLUMNS} == expected
    assert dict(zip(ERROR_COLUMNS, sample["err"], strict=True)) == expected
    assert table_row["messages_in"] == 7 and table_row["rejected"] == 2 and table_row["solve_ms"] == 1.5


def test_the_formation_error_is_over_the_full_state_and_nan_without_one() -> None:
    d = np.array([1.0, 0.0, 0.0])
    assert formation_error(d, np.array([4.0, 4.0, 0.0]), np.array([0.0, 0.0, 0.0])) == 5.0
    assert math.isnan(formation_error(d, None, np.zeros(3)))


def test_the_position_formation_error_is_over_the_first_n_entries_only() -> None:
    # x = [p; v] with n = 2: a 3-4-5 position error and a velocity error of 12 that must not count (13 with it).
    state, leader, d = np.array([3.0, 4.0, 12.0, 0.0]), np.zeros(4), np.zeros(4)
    assert formation_error(d, state, leader, position_dim=2) == 5.0
    assert formation_error(d, state, leader) == 13.0
