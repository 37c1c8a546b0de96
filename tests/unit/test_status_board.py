"""The live table (``sim.results.status``): a follower that is not live is never shown as if it were; its row
says dead, given up or stale, with the age of its last report, and its vehicle's mode as last heard."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from agents import wire
from agents.scenario import load_scenario
from sim.results.status import STALE_AFTER_S, StatusBoard, format_table

EX1 = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "ex1.toml"
ROOT = "t/run1"


@dataclass
class _Process:
    pid: int | None
    restarts: int = 0


def _status(agent: int, t: float) -> bytes:
    body = {"agent": agent, "t": t, "pid": 100, "x": [0.0] * 3, "xi": [0.0] * 3, "S": [0.0] * 9, "D": [0.0] * 3,
            "u": [0.0], "source": "mpc", "solve_ms": 1.0, "sliding": 0.0, "feasible": True, "cS": 1.0, "cD": 1.0,
            "missed_deadlines": 0, "late_ticks": 0, "superseded": 0, "received": 0, "rejected": {},
            "tick": round(t / 0.01), "instant": t, "solve_cpu_ms": 1.0, "weights": {}, "fallbacks": 0,
            "silent_s": 0.0, "lift_off": False, "vehicle": {"mode": "OFFBOARD", "armed": True}}
    return wire.encode_map("status", body)


def _board() -> StatusBoard:
    board = StatusBoard(load_scenario(EX1))
    for agent in (1, 2, 3):
        board.take(f"{ROOT}/status/{agent}", _status(agent, 1.0))
        board.on_alive(f"{ROOT}/alive/{agent}", True)
    return board


def test_a_dead_followers_row_says_so_with_the_age_of_its_last_report() -> None:
    board = _board()
    heard = board.heard_at[1]
    board.heard_at[2] = board.heard_at[3] = heard + 12.0  # the others have just reported
    board.on_alive(f"{ROOT}/alive/1", False)
    rows = board.rows({"follower1": _Process(None, restarts=1), "follower2": _Process(202),
                       "follower3": _Process(303)}, now=heard + 12.4)
    dead, live = rows[0], rows[1]
    assert dead["state"] == "dead" and dead["age_s"] == 12.4 and not dead["alive"]
    assert dead["vehicle"] == "last OFFBOARD/armed, 12 s ago"  # not its mode now: it has not said for 12 s
    assert live["vehicle"] == "OFFBOARD/armed" and live["pid"] == 202
    table = format_table(rows, "header")
    assert "dead 12s" in table.splitlines()[2] and "live" in table.splitlines()[3]


def test_a_running_but_silent_follower_is_stale_and_a_given_up_one_says_so() -> None:
    board = _board()
    now = board.heard_at[1] + STALE_AFTER_S + 1.0
    board.heard_at[2] = now - 0.1
    rows = board.rows({"follower1": _Process(101), "follower2": _Process(202), "follower3": _Process(None)},
                      now=now, given_up=["follower3"])
    assert [r["state"] for r in rows] == ["stale", "live", "gave up"]
    assert rows[0]["vehicle"].startswith("last OFFBOARD/armed") and rows[1]["vehicle"] == "OFFBOARD/armed"
    assert rows[2]["vehicle"].startswith("last ")


def test_a_follower_not_heard_yet_is_starting_and_a_row_without_a_state_shows_its_liveliness() -> None:
    board = StatusBoard(load_scenario(EX1))
    (row, *_) = board.rows({"follower1": _Process(101)})
    assert row["state"] == "starting" and row["age_s"] is None and row["vehicle"] == "-"
    old_row = {"agent": 1, "alive": True, "restarts": 0}  # an older launcher's, through `swarm status`
    assert format_table([old_row], "h").splitlines()[2].split()[1] == "yes"
