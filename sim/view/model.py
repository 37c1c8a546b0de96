"""What the page draws, as plain JSON: the run's static description (``describe``) and its samples (``Timeline``).

A sample is one follower at one MPC instant: ``{"seq", "t", "agent", "pos", "slot", "leader", "err", "u",
"fallback", "source", "solve_ms", "weights"}``, positions (x, y, z) in metres in the paper's NWU frame, ``slot``
= xi_0 + Delta_i (eq. 5), ``err`` the four norms of log.csv in ``ERROR_COLUMNS`` order (formation, leader state,
dynamics matrix, displacement; sim.results.runlog.errors). A live run's samples come from the followers' status
messages (``sample_from_status``), a finished run's from log.csv (``sample_from_row``): the same numbers.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from typing import Any

from agents.leader_core import LeaderTrajectory
from agents.scenario import Scenario
from sim.export.rundir import ERROR_COLUMNS, Row, position_dims, position_xyz
from sim.results.runlog import FollowerStatus

MAX_SAMPLES = 60_000
"""Samples a live view keeps (5 followers at 5 Hz: 40 minutes), the oldest dropped first."""


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _xyz(values: tuple[float, float, float]) -> list[float | None]:
    return [_finite(v) for v in values]


def describe(scenario: Scenario, *, source: str, mode: str, run: str, writable: bool) -> dict[str, Any]:
    """The page's static description of a run: followers with their input bounds, edges, who may set faults."""
    return {
        "run": run, "scenario": scenario.name, "source": source, "mode": mode, "writable": writable,
        "duration_s": scenario.timing.duration_s, "mpc_period_s": scenario.timing.mpc_period_s,
        "followers": [{"id": a.id, "input_lower": [float(v) for v in a.input_lower],
                       "input_upper": [float(v) for v in a.input_upper]} for a in scenario.agents],
        "edges": [{"name": e.name, "source": e.source, "target": e.target, "weight": e.weight}
                  for e in scenario.edges],
        "errors": list(ERROR_COLUMNS),
    }


def sample_from_row(scenario: Scenario, row: Row) -> dict[str, Any]:
    """A sample from one row of log.csv."""
    spec = scenario.agent(row.agent)
    n = position_dims(spec)
    return {
        "t": round(row.t_s, 6), "agent": row.agent, "pos": _xyz(position_xyz(row.state, n)),
        "slot": _xyz(position_xyz(row.leader + spec.displacement, n)), "leader": _xyz(position_xyz(row.leader, n)),
        "err": [_finite(row.errors[c]) for c in ERROR_COLUMNS], "u": [_finite(v) for v in row.input],
        "fallback": row.fallback, "source": row.source, "solve_ms": _finite(row.solve_ms),
        "weights": {k: _finite(v) for k, v in row.weights.items() if k.endswith(f"-{row.agent}")},
    }


def sample_from_status(scenario: Scenario, truth: LeaderTrajectory, status: dict[str, Any]) -> dict[str, Any]:
    """A sample from a follower's status (already checked with ``sim.results.recorder.valid_status``)."""
    s = FollowerStatus.from_report(status)
    spec = scenario.agent(s.agent)
    leader = truth.at(s.t_s)
    err = s.errors(scenario, leader)
    n = position_dims(spec)
    return {
        "t": round(s.t_s, 6), "agent": s.agent, "pos": _xyz(position_xyz(s.state, n)),
        "slot": _xyz(position_xyz(leader + spec.displacement, n)), "leader": _xyz(position_xyz(leader, n)),
        "err": [_finite(err[c]) for c in ERROR_COLUMNS], "u": [_finite(float(v)) for v in s.input],
        "fallback": s.source not in ("mpc", ""), "source": s.source, "solve_ms": _finite(s.solve_ms),
        "weights": {str(k): _finite(float(v)) for k, v in s.weights.items()},
        "silent_s": _finite(s.silent_s),
    }


class Timeline:
    """Samples in arrival order, each numbered (``seq``), at most ``limit`` kept; thread-safe."""

    def __init__(self, limit: int = MAX_SAMPLES) -> None:
        self._samples: deque[dict[str, Any]] = deque(maxlen=limit)
        self._lock = threading.Lock()
        self._seq = 0

    def add(self, sample: dict[str, Any]) -> None:
        """Append one sample (numbered here)."""
        with self._lock:
            self._seq += 1
            self._samples.append({**sample, "seq": self._seq})

    @property
    def seq(self) -> int:
        """The number of the newest sample (0 before the first)."""
        with self._lock:
            return self._seq

    def since(self, seq: int, limit: int = 5000) -> list[dict[str, Any]]:
        """The samples numbered above ``seq``, oldest first, at most ``limit`` (the oldest of them: a client pages
        on with the last one's ``seq``)."""
        with self._lock:
            if seq >= self._seq:
                return []
            newer = min(self._seq - seq, len(self._samples))
            start = len(self._samples) - newer
            return [self._samples[k] for k in range(start, min(start + limit, len(self._samples)))]
