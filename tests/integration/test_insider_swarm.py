"""An insider in a real swarm (issue 19, item 5): follower 1's own login sends its genuine estimates with a lie.

`swarm up` in realtime on simulated MAVLink vehicles (the secure default), the lie from t = 23 s
(``bench.attacks.insider_lie``, driven by ``bench.insider.swarm``). On today's main nothing saw it: a 10 m
leader-state bias moved followers 2-5 by 7.8-8.8 m, exit 0, "complete". Now the liar's out-neighbours must stop
trusting it within 2 s, say so (an event, the status, summary.json) and the launcher must call the run
compromised (exit 2); on the redundant graph the honest followers' formation targets must stay within 0.5 m.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.insider.swarm import run_swarm_lie

pytestmark = pytest.mark.slow

DETECT_WITHIN_S = 2.0
"""The issue's bound, from the first status at or after the damage time to the first status that reports the
liar (both at MPC instants: one period, 0.2 s, of resolution)."""


def _check_reported(out: Path, result: dict) -> None:
    assert result["exit_code"] == 2, result  # a SwarmError: "results compromised"
    assert result["detected"] and result["time_to_detect_s"] <= DETECT_WITHIN_S, result
    assert result["accused"] == [1], result  # nobody honest accused
    assert result["compromised"] and result["complete"] is False, result
    assert result["insider_events"] >= 1, result  # events.jsonl
    assert result["attack"].get("lies", 0) > 50, result  # the lie was really sent (~50 per second)
    output = (out.parent / f"{out.name}.out").read_text()
    assert "results compromised" in output and "compromised: an insider was detected" in output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["messages"]["rejected_by_followers"].get("insider-1", 0) > 0  # the status's counts


def test_a_leader_state_lie_on_the_redundant_graph_is_caught_and_contained(tmp_path: Path) -> None:
    out = tmp_path / "redundant-leader-state"
    result = run_swarm_lie("ex2_redundant", "leader-state", 10.0, out)
    _check_reported(out, result)
    # What the lie did to the honest followers' formation targets (xi_hat + Delta_hat against the truth): the
    # issue's target, 0.5 m. Their vehicles' own tracking error is not the lie's (a loaded machine may not
    # have them converged at t = 23 s), so it is reported by the benchmark, not asserted here.
    assert result["honest_target_shift_m"] < 0.5, result


def test_a_displacement_lie_on_ex2_is_caught_and_its_out_neighbours_hold(tmp_path: Path) -> None:
    out = tmp_path / "ex2-displacement"
    result = run_swarm_lie("ex2", "displacement", 5.0, out)
    _check_reported(out, result)
    # Followers 2 and 3 hear follower 1 only: they hold on their own prediction, which is right, so their
    # targets do not move either (0.5 m as above).
    assert result["honest_target_shift_m"] < 0.5, result
