"""The view of a finished run, from its directory (log.csv, events.jsonl, summary.json): every sample at once,
the page's time slider chooses the instant. Read-only: a finished run has no proxy to set faults on."""

from __future__ import annotations

from typing import Any

from sim.export.rundir import RunData
from sim.view.model import Timeline, sample_from_row


class ReplayFeed:
    """A finished run's samples and what its summary says was missing (``summary.json: completeness``)."""

    def __init__(self, run: RunData, timeline: Timeline) -> None:
        self.run = run
        self.timeline = timeline
        for row in run.rows:
            timeline.add(sample_from_row(run.scenario, row))
        self.end_t = max((row.t_s for row in run.rows), default=0.0)

    def snapshot(self) -> dict[str, Any]:
        """What the summary says about the run as a whole (its processes, restarts, completeness)."""
        completeness = self.run.summary.get("completeness") or {}
        processes = completeness.get("processes") if isinstance(completeness, dict) else None
        return {
            "t": self.end_t, "launcher": None, "faults": None,
            "events": self.run.events, "heard_age_s": {},
            "summary": {"stop_reason": self.run.summary.get("stop_reason"),
                        "complete": completeness.get("complete") if isinstance(completeness, dict) else None,
                        "processes": processes if isinstance(processes, dict) else {},
                        "restarts": self.run.summary.get("restarts")},
        }

    def fault(self, _request: dict[str, Any]) -> dict[str, Any]:
        """Refused: the run is over."""
        return {"ok": False, "error": "a finished run: faults can be set only on a running swarm"}

    def close(self) -> None:
        """Nothing to release."""
