"""The benchmark's findings: records grouped per (example, sweep, case, observer), statistics over seeds, and
the orderings the report claims (adaptive against fixed gains, delay compensation, divergence, tuning), each
computed from the records so that a claim is only made where it holds.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from sim.resilience.metrics import ERROR_KINDS, RECORD_PERIOD_S, THRESHOLDS
from sim.resilience.plan import ADAPTIVE, EXAMPLES, FIXED_1, FIXED_TUNED, uncompensated


def _key(record: dict[str, Any]) -> tuple[str, str, str, str]:
    return record["example"], record["sweep"], record["case"], record["observer"]


def group(records: Iterable[dict[str, Any]]) -> dict[tuple[str, str, str, str], list[dict[str, Any]]]:
    """Records per (example, sweep, case, observer), in plan order, one per seed."""
    out: dict[tuple[str, str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        out.setdefault(_key(r), []).append(r)
    return out


def field_of(record: dict[str, Any], path: str) -> float:
    """``'leader_state.t_0.0001'`` -> the value, None (not settled, diverged) -> inf."""
    kind, name = path.split(".", 1)
    value = record[kind].get(name) if kind in record else None
    return math.inf if value is None else float(value)


def stat(records: Sequence[dict[str, Any]], path: str, how: str = "median") -> float:
    """The median (or ``how`` = 'min', 'max') of ``field_of(record, path)`` over the records (seeds)."""
    values = np.array([field_of(r, path) for r in records])
    if how == "max":
        return float(np.max(values))
    if how == "min":
        return float(np.min(values))
    return float(np.median(values))  # inf when more than half the seeds did not settle


def cases_of(records: Iterable[dict[str, Any]], example: str, sweep: str) -> list[str]:
    """The case labels of one sweep on one example, in plan order."""
    seen: dict[str, None] = {}
    for r in records:
        if r["example"] == example and r["sweep"] == sweep:
            seen.setdefault(r["case"], None)
    return list(seen)


def observers_of(records: Iterable[dict[str, Any]], example: str, sweep: str) -> list[str]:
    """The observer names run in one sweep on one example, in plan order."""
    seen: dict[str, None] = {}
    for r in records:
        if r["example"] == example and r["sweep"] == sweep:
            seen.setdefault(r["observer"], None)
    return list(seen)


ASSUMPTION_2_SWEEPS = ("paper", "fading", "onoff", "network", "step")
"""Sweeps whose faults keep Assumption 2 (weights keep their sign; outages and losses hold the last value)."""


def compare(records: Sequence[dict[str, Any]], better: str, worse: str, sweeps: Sequence[str],
            paths: Sequence[str], slack_s: float = RECORD_PERIOD_S + 1e-9) -> dict[str, Any]:
    """Per (example, case, seed, metric): is observer ``better`` no slower than ``worse`` (within ``slack_s``)?"""
    by_key = {(_key(r), r["seed"]): r for r in records}
    checked, exceptions, faster, ratios = 0, [], 0, []
    for r in records:
        if r["sweep"] not in sweeps or r["observer"] != better:
            continue
        other = by_key.get(((r["example"], r["sweep"], r["case"], worse), r["seed"]))
        if other is None:
            continue
        for path in paths:
            a, b = field_of(r, path), field_of(other, path)
            if math.isinf(a) and math.isinf(b):
                continue
            checked += 1
            if a > b + slack_s:
                exceptions.append({"example": r["example"], "sweep": r["sweep"], "case": r["case"],
                                   "seed": r["seed"], "metric": path, better: a, worse: b})
            elif a < b - slack_s:
                faster += 1
            if math.isfinite(a) and math.isfinite(b) and a > 0:
                ratios.append(b / a)
    return {"checked": checked, "exceptions": exceptions, "strictly_faster": faster,
            "median_speedup": float(np.median(ratios)) if ratios else math.nan}


SETTLE_PATHS = tuple(f"{k}.t_{t:g}" for k in ERROR_KINDS for t in THRESHOLDS)


def delay_compensation_verdict(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The leader-state floor with and without delay compensation per network case (the benchmark's target: with
    200 ms on every link, Example 2's floor down >= 10x)."""
    groups = group(records)
    out = []
    for example in EXAMPLES:
        for case in cases_of(records, example, "network"):
            on = groups.get((example, "network", case, ADAPTIVE.name))
            off = groups.get((example, "network", case, uncompensated(ADAPTIVE).name))
            if not on or not off:
                continue
            seeds_on = {r["seed"]: field_of(r, "leader_state.floor") for r in on}
            ratios = [field_of(r, "leader_state.floor") / max(seeds_on[r["seed"]], 1e-300)
                      for r in off if r["seed"] in seeds_on]
            out.append({
                "example": example, "case": case, "delay_ms": on[0]["delay_ms"], "loss": on[0]["loss"],
                "floor_compensated": stat(on, "leader_state.floor"),
                "floor_uncompensated": stat(off, "leader_state.floor"),
                "ratio_min_over_seeds": float(min(ratios)), "seeds": len(ratios),
            })
    return out


def diverged_runs(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The runs that diverged (example, sweep, case, observer, seed)."""
    return [{"example": r["example"], "sweep": r["sweep"], "case": r["case"], "observer": r["observer"],
             "seed": r["seed"]} for r in records if r["diverged"]]


def findings(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The measured claims the report states, computed from the records (also written to results.json)."""
    return {
        "adaptive_vs_fixed_1": compare(records, ADAPTIVE.name, FIXED_1.name, ASSUMPTION_2_SWEEPS, SETTLE_PATHS),
        "adaptive_vs_fixed_tuned": compare(records, ADAPTIVE.name, FIXED_TUNED.name, ASSUMPTION_2_SWEEPS,
                                           SETTLE_PATHS),
        "fixed_tuned_vs_adaptive": compare(records, FIXED_TUNED.name, ADAPTIVE.name, ASSUMPTION_2_SWEEPS,
                                           SETTLE_PATHS),
        "delay_compensation": delay_compensation_verdict(records),
        "diverged": diverged_runs(records),
        "tuning": tuning_summary(records),
    }


def tuning_summary(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per example, the median time until all three errors stay below 1e-4 for each fixed gain tried."""
    groups = group(records)
    out: dict[str, dict[str, float]] = {}
    for example in EXAMPLES:
        for observer in observers_of(records, example, "tuning"):
            runs = groups[(example, "tuning", "paper faults", observer)]
            out.setdefault(example, {})[observer.split("=")[1]] = stat(runs, "all.t_0.0001")
    return out

