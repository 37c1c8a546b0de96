"""Real ``swarm up`` runs (realtime, MAVLink vehicles, secure default) with one lie each, sent with follower 1's
own login from the damage time (``bench.attacks.insider_lie``); judged from the run's own results.

Per run: the launcher's exit code and verdict, when summary.json's ``insider`` first reports the liar (from the
first lie; status resolution, one MPC period), whom it accuses, and the honest followers' largest formation
error in log.csv after the damage (the follower's own measured state: its vehicle's telemetry), and how far the
lie moved their formation targets (``target_shift_m``).
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from agents.kinds import Mode
from bench.attacks import insider_lie
from bench.chaos import _attack, run_with_damage
from sim.cli.process import free_port

AT_S = 23.0
"""The damage time (the chaos bench's: converged)."""
DURATION_S = 35.0
LIE_S = 12.0
"""How long the lie lasts from the damage time (to the run's end)."""


def run_swarm_lie(scenario: str, kind: str, size: float, out: Path, *, at_s: float = AT_S,
                  duration_s: float = DURATION_S, lie_s: float = LIE_S) -> dict[str, Any]:
    """One realtime ``swarm up scenario`` with lie ``kind`` of ``size`` from ``at_s``; the judged result."""
    port = free_port()
    endpoint, run_id = f"tcp/127.0.0.1:{port}", f"insider-{kind}-{os.getpid()}"
    argv = [sys.executable, "-m", "sim.cli", "up", scenario, "--mode", Mode.REALTIME, "--duration", str(duration_s),
            "--out", str(out), "--listen", endpoint, "--run", run_id, "--quiet", "--no-gcs"]
    case = _attack(f"insider-{kind}", insider_lie(kind, size, lie_s), False)
    out.parent.mkdir(parents=True, exist_ok=True)
    code, acted_at, reports, wall_s = run_with_damage(case, argv, at_s, duration_s, endpoint, run_id, out,
                                                      out.parent / f"{out.name}.out")
    result: dict[str, Any] = {"scenario": scenario, "lie": f"{kind} {size:g}", "exit_code": code,
                              "acted_at_s": acted_at, "attack": reports, "wall_s": wall_s}
    result.update(judge(out, acted_at if acted_at is not None else at_s, liar=1,
                        first_lie_s=reports.get("first_lie_t_s")))
    return result


def judge(out: Path, acted_at_s: float, liar: int, first_lie_s: float | None = None) -> dict[str, Any]:
    """Detection and honest displacement from a run's summary.json and log.csv. Time to detect: from the run time
    the first lie is stamped with (``first_lie_s``; the attacker's own session takes a moment to log in and
    hear a genuine message on a loaded machine), else from the damage time."""
    summary_path, log_path = out / "summary.json", out / "log.csv"
    if not summary_path.exists() or not log_path.exists():
        return {"detected": False, "note": "no results"}
    summary = json.loads(summary_path.read_text())
    insider = summary.get("insider", {})
    of_liar = [d["reported_at_s"] for d in insider.get("detections", []) if d["neighbour"] == liar]
    before, after, shift, shift_before = 0.0, 0.0, 0.0, 0.0
    with log_path.open() as handle:
        for row in csv.DictReader(handle):
            if int(row["agent"]) == liar:
                continue
            t, error = float(row["t_s"]), float(row["formation_error"])
            if acted_at_s - 5.0 <= t < acted_at_s:
                before = max(before, error)
                shift_before = max(shift_before, target_shift_m(row))
            elif t >= acted_at_s:
                after = max(after, error)
                shift = max(shift, target_shift_m(row))
    completeness = summary.get("completeness", {})
    events = (out / "events.jsonl").read_text().splitlines() if (out / "events.jsonl").exists() else []
    return {
        "detected": bool(of_liar),
        "time_to_detect_s": round(min(of_liar) - (acted_at_s if first_lie_s is None else first_lie_s), 2)
        if of_liar else math.nan,
        "from_damage_s": round(min(of_liar) - acted_at_s, 2) if of_liar else math.nan,
        "accused": insider.get("accused", []),
        "insider_events": sum(1 for line in events if '"insider"' in line),
        "compromised": bool(completeness.get("compromised")), "complete": completeness.get("complete"),
        "honest_error_before_m": before, "honest_max_error_m": after, "honest_target_shift_m": shift,
        "honest_target_shift_before_m": shift_before,
    }


def target_shift_m(row: dict[str, str]) -> float:
    """How far a log row's estimates move the follower's formation target xi_hat_i + Delta_hat_i from the true
    xi_0 + Delta_i (position, m; at most): |xi_hat_i - xi_0| over the positions plus |Delta_hat_i - Delta_i|.

    What a lie can do to an honest follower, whatever its vehicle's own tracking error (a realtime run on a
    loaded machine may not have converged yet when the lie starts)."""
    leader = math.sqrt(sum((float(row[f"xi_hat_{k}"]) - float(row[f"xi0_{k}"])) ** 2 for k in range(3)))
    return leader + float(row["displacement_error"])
