"""Is a run's log complete? Rows expected and written per follower, every gap with its cause, and the verdict.

A follower decides at its MPC instants t_m = m delta + phi (phi: its realtime phase, 0 in lockstep) for
0 <= t_m <= duration, and each decision is one status, hence one row of log.csv. A missing instant is a gap,
explained by what the statuses around it say:

- ``restart``: the rows on either side come from different incarnations (pids): the follower was down.
- ``deadline``: the same incarnation counted at least that many missed deadlines across it (a late realtime
  loop decides only the latest due instant; agents/realtime.py).
- ``vehicle``: the follower reported no fresh vehicle state (``health``) inside it and held its command.
- ``start`` / ``end``: no row before / after it (a follower that came late, or stopped early or for good), and
  no other cause.
- ``router``: it lies inside an outage of the router that the launcher saw and repaired (``explain_outages``).
- ``recording stopped``: after the recorder stopped recording on purpose (its disk full: ``sim.cli.recorder``).
- ``lost``: none of these: produced and not recorded, or not produced for no recorded reason.

``unaccounted`` = rows in ``lost``, ``start`` and ``end`` gaps: the results are incomplete when it exceeds
the tolerance (``tolerance_rows``: 0 in lockstep, which is deterministic; in realtime 1 % of the expected rows,
rounded up: a loaded machine can make a follower hear the realtime epoch late and miss its first instant).
Pure: it takes the accepted statuses and health reports as values.

An insider (``agents.insider``) is a verdict of its own: a follower that stopped trusting an in-neighbour says so
in its status's ``rejected`` counts (``insider-<j>``); ``insider_summary`` collects who and from when, and
``launcher_verdict`` calls such a run ``compromised`` (a problem: `swarm up` exits non-zero).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from agents.kinds import Mode
from agents.scenario import Scenario

UNACCOUNTED_CAUSES = ("lost", "start", "end")
REALTIME_TOLERANCE = 0.01
"""Realtime: the fraction of a follower's expected rows that may be missing without a recorded cause."""


INSIDER_PREFIX = "insider-"
"""A follower's ``rejected`` count under ``insider-<j>``: the steps it left in-neighbour j's messages out."""


def suspects(rejected: Mapping[str, Any]) -> list[int]:
    """The in-neighbours a follower's ``rejected`` counts say it no longer trusts."""
    return sorted(int(k[len(INSIDER_PREFIX):]) for k in rejected
                  if isinstance(k, str) and k.startswith(INSIDER_PREFIX) and k[len(INSIDER_PREFIX):].isdigit())


def insider_summary(statuses: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """summary.json's ``insider``: each (follower, distrusted neighbour) with the run time of the first status
    that said so (within one MPC period of the detection), and every node so accused."""
    first: dict[tuple[int, int], float] = {}
    for s in statuses:
        for j in suspects(s.get("rejected", {})):
            key = (int(s["agent"]), j)
            first[key] = min(first.get(key, math.inf), float(s["t"]))
    detections = [{"follower": i, "neighbour": j, "reported_at_s": round(t, 3)}
                  for (i, j), t in sorted(first.items(), key=lambda item: (item[1], item[0]))]
    return {"detected": bool(detections), "accused": sorted({j for _, j in first}), "detections": detections}


def insider_events(summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The detections as events for events.jsonl (beside the proxy's fault events)."""
    return [{"k": "insider", "t": d["reported_at_s"], "follower": d["follower"], "neighbour": d["neighbour"],
             "text": f"follower {d['follower']} no longer trusts node {d['neighbour']}"}
            for d in summary.get("detections", [])]


def _key(t_s: float) -> int:
    return round(t_s * 1e6)  # microseconds: instants are multiples of h >= 1 ms


def expected_instants(scenario: Scenario, duration_s: float, phase_s: float) -> list[float]:
    """t_m = m delta + phase_s for every m with t_m <= duration_s (1e-9 s of rounding slack)."""
    delta = scenario.timing.mpc_period_s
    count = math.floor((duration_s - phase_s) / delta + 1e-9) + 1
    return [m * delta + phase_s for m in range(max(0, count))]


def tolerance_rows(mode: Mode, expected: int) -> int:
    """How many rows of a follower may be missing without a recorded cause (module docstring)."""
    return 0 if mode == Mode.LOCKSTEP else math.ceil(REALTIME_TOLERANCE * expected - 1e-9)


def follower_completeness(scenario: Scenario, agent: int, mode: Mode, duration_s: float,
                          statuses: Iterable[Mapping[str, Any]], health_times: Iterable[float]) -> dict[str, Any]:
    """Rows expected, written, duplicated and missing of follower ``agent``, with every gap and its cause."""
    rows = sorted(statuses, key=lambda s: float(s["instant"]))
    h = scenario.timing.observer_step_s
    delta = scenario.timing.mpc_period_s
    phase_s = 0.0
    if rows and mode == Mode.REALTIME:
        phase_s = round((float(rows[0]["instant"]) % delta) / h) * h
        phase_s = 0.0 if abs(phase_s - delta) < 1e-9 else phase_s
    instants = expected_instants(scenario, duration_s, phase_s)
    by_instant: dict[int, Mapping[str, Any]] = {}
    duplicates = 0
    for s in rows:
        key = _key(float(s["instant"]))
        duplicates += key in by_instant
        by_instant.setdefault(key, s)
    health = sorted(health_times)
    gaps: list[dict[str, Any]] = []
    previous: Mapping[str, Any] | None = None
    run: list[float] = []

    def close_gap(following: Mapping[str, Any] | None) -> None:
        if not run:
            return
        gaps.append({"from_s": round(run[0], 6), "to_s": round(run[-1], 6), "rows": len(run),
                     "cause": _cause(previous, following, len(run), run[0], run[-1], health, delta)})
        run.clear()

    for t in instants:
        found = by_instant.get(_key(t))
        if found is None:
            run.append(t)
            continue
        close_gap(found)
        previous = found
    close_gap(None)
    written = sum(1 for t in instants if _key(t) in by_instant)
    unaccounted = sum(g["rows"] for g in gaps if g["cause"] in UNACCOUNTED_CAUSES)
    by_cause: dict[str, int] = {}
    for g in gaps:
        by_cause[g["cause"]] = by_cause.get(g["cause"], 0) + g["rows"]
    return {
        "expected": len(instants), "written": written, "missing": len(instants) - written,
        "duplicates": duplicates, "unaccounted": unaccounted, "tolerance": tolerance_rows(mode, len(instants)),
        "missing_by_cause": by_cause, "incarnations": len({s.get("pid") for s in rows}), "gaps": gaps,
    }


def _cause(before: Mapping[str, Any] | None, after: Mapping[str, Any] | None, rows: int, from_s: float,
           to_s: float, health: list[float], period_s: float) -> str:
    if after is None:
        return "end"
    if before is not None and before.get("pid") != after.get("pid"):
        return "restart"
    # An incarnation counts its missed deadlines from zero: before its first row, all of them are the gap's.
    missed_before = int(before.get("missed_deadlines", 0)) if before is not None else 0
    if int(after.get("missed_deadlines", 0)) - missed_before >= rows:
        return "deadline"
    if before is None:
        return "start"
    # A health report carries the tick it was made at, up to one MPC period after the instant it was due for.
    if any(from_s - 1e-9 <= t < to_s + period_s - 1e-9 for t in health):
        return "vehicle"
    return "lost"


def _problems(followers: Mapping[str, Mapping[str, Any]]) -> list[str]:
    return [f"follower {a}: {f['unaccounted']} of {f['expected']} rows missing without a recorded cause "
            f"(tolerance {f['tolerance']})" for a, f in followers.items() if f["unaccounted"] > f["tolerance"]]


def explain_outages(completeness: dict[str, Any], outages: Iterable[tuple[float, float]], cause: str,
                    replace: tuple[str, ...] = ("lost",)) -> None:
    """Give ``cause`` to every gap (of a cause in ``replace``) lying inside one of ``outages`` ((from_s, to_s) run
    times), in place, and recount what is unaccounted (the launcher knows when the router was down, the recorder
    when it stopped recording because its disk was full: ``replace`` then includes ``end``)."""
    spans = list(outages)
    for f in completeness.get("followers", {}).values():
        for gap in f["gaps"]:
            if gap["cause"] in replace and any(a - 1e-9 <= gap["from_s"] and gap["to_s"] <= b + 1e-9 for a, b in spans):
                gap["cause"] = cause
        by_cause: dict[str, int] = {}
        for gap in f["gaps"]:
            by_cause[gap["cause"]] = by_cause.get(gap["cause"], 0) + gap["rows"]
        f["missing_by_cause"] = by_cause
        f["unaccounted"] = sum(g["rows"] for g in f["gaps"] if g["cause"] in UNACCOUNTED_CAUSES)
    completeness["problems"] = _problems(completeness.get("followers", {}))
    completeness["rows_complete"] = not completeness["problems"]


def run_completeness(scenario: Scenario, mode: Mode, duration_s: float, statuses: Iterable[Mapping[str, Any]],
                     health: Mapping[int, list[float]]) -> dict[str, Any]:
    """Per follower ``follower_completeness`` and whether every follower's unaccounted rows are within tolerance."""
    by_agent: dict[int, list[Mapping[str, Any]]] = {spec.id: [] for spec in scenario.agents}
    for s in statuses:
        by_agent.setdefault(int(s["agent"]), []).append(s)
    followers = {str(a): follower_completeness(scenario, a, mode, duration_s, rows, health.get(a, []))
                 for a, rows in sorted(by_agent.items())}
    problems = _problems(followers)
    return {"rows_complete": not problems, "problems": problems, "followers": followers}


def launcher_verdict(summary: dict[str, Any], processes: dict[str, dict[str, Any]], stop_reason: str,
                     router_outages: list[tuple[float, float]]) -> list[str]:
    """Complete ``summary["completeness"]`` (in place) with what the launcher knows and return its problems.

    ``processes``: per child, ``restarts``, ``exit_codes``, ``gave_up`` and, if so, ``gave_up_reason``;
    ``router_outages``: run times
    (from_s, to_s) the router was down, which explain the rows lost meanwhile (the recorder cannot know). The
    results are ``complete`` with no problem: rows within tolerance, no process given up on, a normal end.
    """
    completeness = summary.setdefault("completeness", {"rows_complete": False, "problems": ["no row check"]})
    completeness["stop_reason"] = stop_reason
    completeness["processes"] = processes
    if router_outages:
        explain_outages(completeness, router_outages, "router")
        completeness["router_outages_s"] = [[round(a, 3), round(b, 3)] for a, b in router_outages]
    problems = list(completeness.get("problems", []))
    problems += [f"{name} was given up on after {p['restarts']} restarts"
                 + (f" ({p['gave_up_reason']})" if p.get("gave_up_reason") else "")
                 for name, p in processes.items() if p.get("gave_up")]
    stopped = summary.get("recorder", {}).get("stopped")
    if stopped and not processes.get("recorder", {}).get("gave_up"):  # (given up on: its line is said above)
        problems.append(f"the recorder stopped recording: {stopped}")
    if stop_reason != "end of run":
        problems.append(f"the run did not end normally: {stop_reason}")
    insider = summary.get("insider", {})
    if insider.get("detected"):
        completeness["compromised"] = True
        first = insider["detections"][0]
        problems.append(f"compromised: an insider was detected (nodes {insider['accused']} distrusted; first: "
                        f"follower {first['follower']} at t = {first['reported_at_s']:g} s)")
    completeness["problems"] = problems
    completeness["complete"] = not problems
    return problems
