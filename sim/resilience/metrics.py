"""The metrics of one run, from its error series on a ``RECORD_PERIOD_S`` grid.

Errors (maximum over followers i): e_xi = |xi_hat_i - xi_0|, e_S = |S_hat_i - S_0|_F, e_Delta = |Delta_hat_i -
Delta_i| and, in closed loop, the formation error |x_i - xi_0 - Delta_i| (eq. 5). Per error: the settling time
after which e stays below each of ``THRESHOLDS`` until the end (None: not settled, or diverged), e at
``SNAPSHOT_TIMES_S``, and the floor max e over the last ``FLOOR_WINDOW_S``; closed loop: the formation error at
``FORMATION_TIMES_S``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sim.resilience.plan import Task

ERROR_KINDS = ("leader_state", "dynamics", "displacement")
THRESHOLDS = (1e-2, 1e-4)
SNAPSHOT_TIMES_S = (10.0, 20.0, 40.0)
FORMATION_TIMES_S = (10.0, 20.0, 30.0)
RECORD_PERIOD_S = 0.1
FLOOR_WINDOW_S = 10.0
DIVERGED_ERROR = 1e6
"""An estimation error above this (or not finite) ends the run as diverged."""


def settle_time(times: np.ndarray, values: np.ndarray, threshold: float, end_s: float) -> float | None:
    """The first grid time after which ``values`` stays below ``threshold`` until ``end_s``; None if never."""
    if times.size == 0 or times[-1] < end_s - 1e-9:
        return None  # diverged: the run stopped early
    above = np.nonzero(~(values < threshold))[0]
    if above.size == 0:
        return 0.0
    last = int(above[-1])
    return None if last == values.size - 1 else float(times[last + 1])


def value_at(times: np.ndarray, values: np.ndarray, t_s: float) -> float:
    """The recorded value at t_s (inf when the run diverged before t_s)."""
    index = int(np.searchsorted(times, t_s - 1e-9))
    if index >= times.size or abs(times[index] - t_s) > 1e-6:
        return math.inf
    return float(values[index])


def metrics(outcome: dict[str, Any]) -> dict[str, Any]:
    """The JSON record of one run."""
    task: Task = outcome["task"]
    case = task.case
    times, series = outcome["times"], outcome["series"]
    record: dict[str, Any] = {
        "example": case.example, "sweep": case.sweep, "case": case.label, "parameter": case.parameter,
        "observer": task.variant.name, "seed": task.seed, "step_s": case.step_s, "loss": case.loss,
        "delay_ms": case.delay_ms, "closed_loop": case.closed_loop, "duration_s": case.duration_s,
        "diverged": outcome["diverged"],
    }
    for kind in ERROR_KINDS:
        values = series[kind]
        entry: dict[str, Any] = {}
        for threshold in THRESHOLDS:
            entry[f"t_{threshold:g}"] = settle_time(times, values, threshold, case.duration_s)
        for t_s in SNAPSHOT_TIMES_S:
            if t_s <= case.duration_s + 1e-9:
                entry[f"at_{t_s:g}"] = value_at(times, values, t_s)
        tail = times >= case.duration_s - FLOOR_WINDOW_S - 1e-9
        entry["floor"] = float(np.max(values[tail])) if not outcome["diverged"] and tail.any() else math.inf
        record[kind] = entry
    record["all"] = {}  # all three estimates below the threshold
    for threshold in THRESHOLDS:
        settled = [record[kind][f"t_{threshold:g}"] for kind in ERROR_KINDS]
        record["all"][f"t_{threshold:g}"] = None if None in settled else max(settled)
    if case.closed_loop:
        record["formation"] = {f"at_{t:g}": value_at(times, series["formation"], t) for t in FORMATION_TIMES_S}
        record["mpc_fallbacks"] = outcome["mpc_fallbacks"]
    record["max_c_S"] = outcome["max_c_S"]
    record["max_c_Delta"] = outcome["max_c_Delta"]
    record["lost_fraction"] = round(outcome["lost_fraction"], 4)
    record["wall_s"] = round(outcome["wall_s"], 3)
    return record

