"""A run's results: log.csv, summary.json and the figures, the same for `swarm reproduce` and `swarm up`.

log.csv has one row per follower per MPC instant (columns in ``RunLog.columns``); summary.json the figures a
user checks first (final errors, input bound violations, solver statistics); figures/*.png the paper's plots.
"""

from __future__ import annotations

import csv
import json
import math
import os
from array import array
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.follower_core import FollowerCore
from agents.mpc import ControlDecision
from agents.scenario import Scenario
from sim.network.faults import LinkFaults
from sim.results.json_values import json_safe

# An applied input counts as outside its bounds only beyond float rounding.
BOUND_SLACK = 1e-9


ERROR_COLUMNS = ("formation_error", "leader_state_error", "dynamics_error", "displacement_error")
"""The error norms ``errors`` computes, in the order of log.csv's columns (the status table and the view use it)."""


def formation_error(displacement: np.ndarray, state: np.ndarray | None, leader_state: np.ndarray, *,
                    position_dim: int | None = None) -> float:
    """||x_i - xi_0 - Delta_i|| over the full state (eq. 5); NaN without a state (an observers-only run).
    ``position_dim`` n: over the first n entries only, x_{i,1} (the position: what "m from formation" means)."""
    if state is None:
        return math.nan
    entries = slice(None) if position_dim is None else slice(0, position_dim)
    return float(np.linalg.norm((state - leader_state - displacement)[entries]))


def errors(scenario: Scenario, agent_id: int, state: np.ndarray | None, leader_state: np.ndarray,
           xi_hat: np.ndarray, s_hat: np.ndarray, delta_hat: np.ndarray) -> dict[str, float]:
    """The four error norms of the log: the one place they are computed (the reference's rows, the recorder's,
    the live table's and the view's, the last three through ``FollowerStatus.errors``)."""
    spec = scenario.agent(agent_id)
    out = {
        "leader_state_error": float(np.linalg.norm(xi_hat - leader_state)),
        "dynamics_error": float(np.linalg.norm(s_hat - scenario.leader_dynamics_matrix)),
        "displacement_error": float(np.linalg.norm(delta_hat - spec.displacement)),
    }
    out["formation_error"] = formation_error(spec.displacement, state, leader_state)
    return out


@dataclass(frozen=True, eq=False)
class FollowerStatus:
    """A follower's status at an MPC instant (``agents.wire.STATUS_FIELDS``) as typed values, read once.

    Built from a report already checked (``sim.results.recorder.valid_status``: its fields have their kinds and
    sizes); the recorder's rows, the launcher's table and the view read it instead of the message's keys, and its
    error norms come from ``errors`` like the reference's.
    """

    agent: int
    t_s: float
    state: np.ndarray
    """x_i(t) as the follower measured it."""
    leader_state_estimate: np.ndarray
    dynamics_matrix_estimate: np.ndarray
    """S_hat_i, (n, n) (the message carries it flat)."""
    displacement_estimate: np.ndarray
    input: np.ndarray
    source: str
    solve_ms: float
    solve_cpu_ms: float
    """NaN from a follower that does not send it (an older one)."""
    sliding_norm: float
    feasible: bool
    dynamics_gain: float
    displacement_gain: float
    lift_off: bool
    weights: Mapping[str, float]
    received: int
    rejected: Mapping[str, int]
    fallbacks: int
    silent_s: float

    @classmethod
    def from_report(cls, obj: Mapping[str, Any]) -> FollowerStatus:
        """The typed status of a checked ``status`` report."""
        xi = np.asarray(obj["xi"], dtype=float)
        rn = xi.shape[0]
        return cls(
            agent=int(obj["agent"]), t_s=float(obj["t"]), state=np.asarray(obj["x"], dtype=float),
            leader_state_estimate=xi, dynamics_matrix_estimate=np.asarray(obj["S"], dtype=float).reshape(rn, rn),
            displacement_estimate=np.asarray(obj["D"], dtype=float), input=np.asarray(obj["u"], dtype=float),
            source=str(obj["source"]), solve_ms=float(obj["solve_ms"]),
            solve_cpu_ms=float(obj.get("solve_cpu_ms", math.nan)), sliding_norm=float(obj["sliding"]),
            feasible=bool(obj["feasible"]), dynamics_gain=float(obj["cS"]), displacement_gain=float(obj["cD"]),
            lift_off=bool(obj.get("lift_off", False)), weights=obj.get("weights", {}),
            received=int(obj["received"]), rejected=obj["rejected"], fallbacks=int(obj["fallbacks"]),
            silent_s=float(obj.get("silent_s", 0.0)),
        )

    def errors(self, scenario: Scenario, leader_state: np.ndarray) -> dict[str, float]:
        """The four error norms against the true xi_0 at this status's time (``errors``)."""
        return errors(scenario, self.agent, self.state, leader_state, self.leader_state_estimate,
                      self.dynamics_matrix_estimate, self.displacement_estimate)


class RunLog:
    """Rows of a run, in memory until written."""

    def __init__(self, scenario: Scenario, seed: int, mode: str) -> None:
        self.scenario = scenario
        self.seed = seed
        self.mode = mode
        self.rows: list[dict[str, Any]] = []
        self.edge_names = [e.name for e in scenario.edges]
        m = scenario.agents[0].input_lower.shape[0]
        rn = scenario.leader_initial_state.shape[0]
        self.columns = (
            ["t_s", "agent", *ERROR_COLUMNS]
            + [f"u_{j}" for j in range(m)]
            + ["fallback", "lift_off", "source", "solve_ms", "solve_cpu_ms", "sliding_norm", "lyapunov_feasible",
               "c_S", "c_Delta"]
            + [f"x_{j}" for j in range(rn)] + [f"xi0_{j}" for j in range(rn)] + [f"xi_hat_{j}" for j in range(rn)]
            + [f"w_{name}" for name in self.edge_names]
        )

    def record(self, t_s: float, follower: FollowerCore, state: np.ndarray, leader_state: np.ndarray,
               decision: ControlDecision, faults: LinkFaults | None, held: Mapping[str, Any] | None) -> None:
        """One row at an MPC instant (reference simulation: weights from the fault model)."""
        o = follower.observer
        weights = (
            {name: faults.weight(name, max(0.0, t_s - follower.observer_step_s)) for name in self.edge_names}
            if faults else {}
        )
        self.add_row(t_s, follower.id, state, leader_state, o.leader_state_estimate, o.dynamics_matrix_estimate,
                     o.displacement_estimate, decision.input, decision.source, decision.solve_s,
                     decision.sliding_norm, decision.lyapunov_feasible, o.dynamics_gain, o.displacement_gain, weights,
                     solve_cpu_s=decision.solve_cpu_s, lift_off=decision.lift_off)

    def record_observers(self, t_s: float, followers: Iterable[FollowerCore], leader_state: np.ndarray,
                         faults: LinkFaults) -> None:
        """Rows of an observers-only run (no states, no inputs)."""
        for f in followers:
            o = f.observer
            weights = {name: faults.weight(name, max(0.0, t_s - f.observer_step_s)) for name in self.edge_names}
            self.add_row(t_s, f.id, None, leader_state, o.leader_state_estimate, o.dynamics_matrix_estimate,
                         o.displacement_estimate, None, "", 0.0, math.nan, True, o.dynamics_gain,
                         o.displacement_gain, weights)

    def add_row(self, t_s: float, agent_id: int, state: np.ndarray | None, leader_state: np.ndarray,
                xi_hat: np.ndarray, s_hat: np.ndarray, delta_hat: np.ndarray, u: np.ndarray | None, source: str,
                solve_s: float, sliding_norm: float, feasible: bool, c_s: float, c_delta: float,
                weights: Mapping[str, float], *, solve_cpu_s: float = 0.0, lift_off: bool = False) -> None:
        """Append one row from raw values (the recorder of `swarm up` builds rows from messages)."""
        m = self.scenario.agents[0].input_lower.shape[0]
        rn = leader_state.shape[0]
        row: dict[str, Any] = {"t_s": round(t_s, 9), "agent": agent_id}
        row.update(errors(self.scenario, agent_id, state, leader_state, xi_hat, s_hat, delta_hat))
        for j in range(m):
            row[f"u_{j}"] = float(u[j]) if u is not None else math.nan
        row["fallback"] = int(source not in ("mpc", ""))
        row["lift_off"] = int(lift_off)
        row["source"] = source
        row["solve_ms"] = solve_s * 1000.0
        row["solve_cpu_ms"] = solve_cpu_s * 1000.0
        row["sliding_norm"] = sliding_norm
        row["lyapunov_feasible"] = int(bool(feasible))
        row["c_S"] = c_s
        row["c_Delta"] = c_delta
        for j in range(rn):
            row[f"x_{j}"] = float(state[j]) if state is not None else math.nan
            row[f"xi0_{j}"] = float(leader_state[j])
            row[f"xi_hat_{j}"] = float(xi_hat[j])
        for name in self.edge_names:
            row[f"w_{name}"] = weights.get(name, math.nan)
        self.rows.append(row)

    def add_status(self, status: FollowerStatus, leader_state: np.ndarray, weights: Mapping[str, float]) -> None:
        """Append the row of a follower's status (`swarm up`'s recorder), with the weights in force at its time."""
        self.add_row(
            status.t_s, status.agent, status.state, leader_state, status.leader_state_estimate,
            status.dynamics_matrix_estimate, status.displacement_estimate, status.input, status.source,
            status.solve_ms / 1000.0, status.sliding_norm, status.feasible, status.dynamics_gain,
            status.displacement_gain, weights, solve_cpu_s=status.solve_cpu_ms / 1000.0, lift_off=status.lift_off,
        )

    # ------------------------------------------------------------------------------------------------
    def summary(self, duration_s: float, extra: Mapping[str, Any] | None = None,
                stats: Mapping[int, AgentStats] | None = None) -> dict[str, Any]:
        """summary.json's content, from the rows, or from ``stats`` accumulated as they were written (the
        recorder's log streams to disk: ``sim.results.stream``)."""
        if stats is None:
            stats = {spec.id: AgentStats(spec) for spec in self.scenario.agents}
            for r in self.rows:
                if r["agent"] in stats:
                    stats[r["agent"]].add(r)
        agents = [stats[spec.id].result() if spec.id in stats else {"id": spec.id, "rows": 0}
                  for spec in self.scenario.agents]
        out: dict[str, Any] = {
            "scenario": self.scenario.name, "seed": self.seed, "duration_s": duration_s, "mode": self.mode,
            "agents": agents,
        }
        if extra:
            out.update(extra)
        return out

    def write(self, out_dir: Path, duration_s: float, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Write log.csv and summary.json into out_dir; returns the summary (figures: ``sim.results.figures``)."""
        out_dir.mkdir(parents=True, exist_ok=True)
        with (out_dir / "log.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self.columns)
            writer.writeheader()
            for row in self.rows:
                writer.writerow({k: format_value(v) for k, v in row.items()})
        summary = self.summary(duration_s, extra)
        write_summary(out_dir, summary)
        return summary


def write_summary(out_dir: Path, summary: Mapping[str, Any]) -> None:
    """summary.json (whole or not at all: written beside it, then renamed, so a full disk leaves no torn one)."""
    path, tmp = out_dir / "summary.json", out_dir / "summary.json.tmp"
    try:
        tmp.write_text(json.dumps(json_safe(summary), indent=2) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def format_value(value: Any) -> Any:
    """A log.csv cell: floats as their shortest round-trip text (the log keeps every bit)."""
    if isinstance(value, float):
        return repr(value)
    return value



class AgentStats:
    """One follower's summary figures, accumulated row by row in O(1) memory per row (two floats: the solve
    times, for their percentiles), so that a log streamed to disk need not be held to be summarised."""

    def __init__(self, spec: Any) -> None:
        self.spec = spec
        self.rows = 0
        self.last: dict[str, Any] | None = None
        self.violations = 0
        self.solve_ms: array[float] = array("d")
        self.solve_cpu_ms: array[float] = array("d")
        self.sources: dict[str, int] = {}
        self.mpc_solves = 0
        self.fallbacks = 0
        self.lift_off = 0
        self.nan_values = 0

    def add(self, r: Mapping[str, Any]) -> None:
        """One row of this follower (in log order: the last one added at the latest time is the final one)."""
        self.rows += 1
        if self.last is None or r["t_s"] >= self.last["t_s"]:
            self.last = {k: r[k] for k in ("t_s", "formation_error", "leader_state_error", "dynamics_error",
                                           "displacement_error")}
        spec = self.spec
        for j in range(spec.input_lower.shape[0]):
            u = r[f"u_{j}"]
            if not math.isnan(u) and not (spec.input_lower[j] - BOUND_SLACK <= u <= spec.input_upper[j] + BOUND_SLACK):
                self.violations += 1
        source = r["source"]
        if source == "mpc":
            self.solve_ms.append(r["solve_ms"])
            self.solve_cpu_ms.append(r["solve_cpu_ms"])
        if source:
            self.sources[source] = self.sources.get(source, 0) + 1
            self.mpc_solves += source != "infeasible"
        self.fallbacks += r["fallback"]
        self.lift_off += r.get("lift_off", 0)
        self.nan_values += sum(1 for k in ("formation_error", "leader_state_error")
                               if isinstance(r[k], float) and math.isnan(r[k]))

    def result(self) -> dict[str, Any]:
        """summary.json's entry for this follower."""
        if self.last is None:
            return {"id": self.spec.id, "rows": 0}
        last, solve_ms, solve_cpu_ms = self.last, self.solve_ms, self.solve_cpu_ms
        return {
            "id": self.spec.id,
            "formation_error_final": last["formation_error"],
            "leader_state_error_final": last["leader_state_error"],
            "dynamics_error_final": last["dynamics_error"],
            "displacement_error_final": last["displacement_error"],
            "input_bound_violations": self.violations,
            "mpc_solves": self.mpc_solves,
            "mpc_fallbacks": self.fallbacks,
            "fallbacks_by_reason": {k: v for k, v in self.sources.items() if k != "mpc"},
            "lyapunov_infeasible_instants": self.sources.get("infeasible", 0),
            "lift_off_instants": self.lift_off,
            "mpc_solve_ms_p50": float(np.percentile(solve_ms, 50)) if solve_ms else math.nan,
            "mpc_solve_ms_p99": float(np.percentile(solve_ms, 99)) if solve_ms else math.nan,
            # CPU time: what a solve costs, without the preemption its wall time includes under load.
            "mpc_solve_cpu_ms_p50": float(np.percentile(solve_cpu_ms, 50)) if solve_cpu_ms else math.nan,
            "mpc_solve_cpu_ms_p99": float(np.percentile(solve_cpu_ms, 99)) if solve_cpu_ms else math.nan,
            "nan_values": self.nan_values,
        }
