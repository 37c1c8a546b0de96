"""A benchmark's results on disk: results.json (meta, findings, records), results.csv (the records flattened) and
series_seed<N>.csv (the first seed's error series), and the ``BenchResult`` read back from them.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.resilience.analysis import findings
from sim.resilience.metrics import ERROR_KINDS, FLOOR_WINDOW_S, RECORD_PERIOD_S, THRESHOLDS
from sim.resilience.plan import BIAS_EDGE, BIAS_PER_COMPONENT, TUNED_GAIN, Case, ObserverVariant, Task
from sim.resilience.signals import FADING_KNOT_S, ONOFF_CYCLE_S
from sim.results.json_values import json_safe


@dataclass
class BenchResult:
    """All runs of one benchmark."""

    records: list[dict[str, Any]]
    outcomes: list[dict[str, Any]] = field(repr=False)
    wall_s: float
    workers: int
    quick: bool = False



def _flat(record: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in record.items():
        if isinstance(v, dict):
            for name, value in v.items():
                out[f"{k}.{name}"] = value
        else:
            out[k] = v
    return out


def write_results(result: BenchResult, out_dir: Path) -> dict[str, Any]:
    """results.json (meta, findings, records), results.csv and series_seed<N>.csv; returns the findings."""
    out_dir.mkdir(parents=True, exist_ok=True)
    found = findings(result.records)
    meta = {
        "benchmark": "resilience", "quick": result.quick, "runs": len(result.records),
        "wall_s": round(result.wall_s, 1), "workers": result.workers, "thresholds": THRESHOLDS,
        "record_period_s": RECORD_PERIOD_S,
        "floor_window_s": FLOOR_WINDOW_S, "tuned_gain": TUNED_GAIN, "bias_edge": BIAS_EDGE,
        "bias_per_component": BIAS_PER_COMPONENT, "fading_knot_s": FADING_KNOT_S, "onoff_cycle_s": ONOFF_CYCLE_S,
        "null_means": "not settled within the run (settling times) or diverged (values)",
    }
    document = {"meta": meta, "findings": found, "records": result.records}
    (out_dir / "results.json").write_text(json.dumps(json_safe(document), indent=1) + "\n")
    rows = [_flat(json_safe(r)) for r in result.records]  # blank cells: not settled / diverged
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    with (out_dir / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    first_seed = min((r["seed"] for r in result.records), default=0)
    with (out_dir / f"series_seed{first_seed}.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["example", "sweep", "case", "observer", "t_s", *ERROR_KINDS, "formation"])
        for outcome in result.outcomes:
            task: Task = outcome["task"]
            if task.seed != first_seed:
                continue
            s = outcome["series"]
            for index, t_s in enumerate(outcome["times"]):
                writer.writerow([task.case.example, task.case.sweep, task.case.label, task.variant.name, t_s,
                                 *(f"{s[k][index]:.6g}" for k in ERROR_KINDS),
                                 "" if math.isnan(s["formation"][index]) else f"{s['formation'][index]:.6g}"])
    return found



def load_result(out_dir: Path) -> BenchResult:
    """A finished benchmark read back from its results.json and series CSV (to re-draw the report)."""
    document = json.loads((out_dir / "results.json").read_text())
    records = document["records"]
    meta = document["meta"]
    cases = {(r["example"], r["sweep"], r["case"]): Case(r["example"], r["sweep"], r["case"], r["parameter"],
                                                        step_s=r["step_s"], loss=r["loss"], delay_ms=r["delay_ms"],
                                                        closed_loop=r["closed_loop"], duration_s=r["duration_s"])
             for r in records}
    series_files = sorted(out_dir.glob("series_seed*.csv"))
    outcomes: list[dict[str, Any]] = []
    if series_files:
        seed = int(series_files[0].stem.removeprefix("series_seed"))
        columns: dict[tuple[str, str, str, str], list[list[float]]] = {}
        with series_files[0].open(newline="") as handle:
            for row in csv.DictReader(handle):
                key = (row["example"], row["sweep"], row["case"], row["observer"])
                columns.setdefault(key, []).append(
                    [float(row["t_s"]), *(float(row[k]) for k in ERROR_KINDS),
                     float(row["formation"]) if row["formation"] else math.nan])
        for (example, sweep, label, observer), values in columns.items():
            array = np.array(values)
            outcomes.append({
                "task": Task(cases[(example, sweep, label)], ObserverVariant(observer, adaptive=False), seed),
                "times": array[:, 0],
                "series": {k: array[:, 1 + j] for j, k in enumerate((*ERROR_KINDS, "formation"))},
            })
    return BenchResult(records, outcomes, float(meta["wall_s"]), int(meta["workers"]), bool(meta["quick"]))
