"""The recorder: writes a distributed run's log from what crosses the network.

It subscribes to every follower's ``status/<i>`` (one per MPC instant), the proxy's ``status/proxy`` and
``proxy/events``, writes log.csv and events.jsonl as they arrive (``sim.results.stream``: in bounded memory),
and on stop completes the same results as ``swarm reproduce`` (log.csv, summary.json)
plus ``messages`` (sent, delivered, dropped by fault, rejected by reason) and ``events.jsonl`` (fault changes).
In realtime, ``realtime`` holds each node's real-time counters (missed MPC deadlines, late ticks) as last
reported by each of its incarnations (a restarted process counts from zero), summed: a follower's final
``counters`` message (or its last status), the leader's ``counters`` on status/0.
The leader's state in the log is the truth xi_0(t), computed here exactly as the reference does.

Nothing it accepted is lost when it dies: with a ``Journal`` every accepted message (and every rejection) is
appended to ``<out>/recorder.journal`` as it arrives; a restarted recorder ``resume``s from it and from the
launcher's backlog (``sim.results.journal``), dropping what it already has by payload digest, so its results
are those of a recorder that never died. ``summary.json: completeness`` says what is missing and why
(``sim.results.completeness``) and ``recorder`` how the log was assembled (incarnations, records resumed).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

from agents import wire
from agents.errors import WireError
from agents.kinds import Mode
from agents.leader_core import LeaderTrajectory
from agents.realtime import CLOCK_OFFSET_BOUND_S
from agents.scenario import Scenario
from sim.results.completeness import INSIDER_PREFIX, insider_events, insider_summary, run_completeness, suspects
from sim.results.journal import BACKLOG_WINDOW_S, KIND_MESSAGE, KIND_REJECTION, Journal, Record
from sim.results.runlog import RunLog, write_summary
from sim.results.stream import CompletenessRows, EventStream, LogStream, RecentDigests, read_log, sort_log

DEDUP_WINDOW_S = BACKLOG_WINDOW_S + 60.0
"""A taken message's digest is kept this long: what the launcher's backlog can repeat, and the start-up's margin."""
COUNTERS = ("missed_deadlines", "late_ticks", "superseded")
"""The real-time counters a follower reports (the leader reports late_ticks)."""


def report_shape(scenario: Scenario, agent: int) -> wire.ReportShape:
    """The array sizes a report of ``agent`` must have (its own input size: followers may differ)."""
    return wire.ReportShape(scenario.leader_initial_state.shape[0], scenario.agent(agent).input_lower.shape[0])


def _key_agent(scenario: Scenario, key: str, *, leader: bool = False) -> int | None:
    """The node a status key names (status/<i>), if it is a follower of the scenario (or the leader)."""
    tail = key.rsplit("/", 1)[1]
    if not tail.isdigit() or len(tail) > 6:
        return None
    agent = int(tail)
    return agent if (leader and agent == 0) or 1 <= agent <= scenario.num_followers else None


def run_time_bound(scenario: Scenario, duration_s: float) -> float:
    """The latest time a report of a run of ``duration_s`` may carry (one MPC period of slack)."""
    return duration_s + scenario.timing.mpc_period_s


def valid_status(scenario: Scenario, key: str, obj: dict[str, Any], duration_s: float | None = None) -> bool:
    """Whether a decoded ``status`` message on ``key`` is one a follower of ``scenario`` could have sent.

    Every field of ``agents.wire.STATUS_FIELDS`` with its kind and size (the log, the figures and the launcher's
    status table read them: a status that would fail there is refused as it arrives), the agent the key's, and
    its time inside the run (0..duration + delta: the leader's truth at a forged t = 1e12 would take hours).
    """
    agent = _key_agent(scenario, key)
    if agent is None or wire.check_report(obj, wire.STATUS_FIELDS, report_shape(scenario, agent), agent):
        return False
    end = run_time_bound(scenario, scenario.timing.duration_s if duration_s is None else duration_s)
    return 0.0 <= obj["t"] <= end and 0.0 <= obj["instant"] <= end


def health_agent(scenario: Scenario, key: str, obj: dict[str, Any], duration_s: float) -> int | None:
    """The follower of a ``health`` report (no fresh vehicle state), if it is well-formed and on its own key."""
    agent, t_s = obj.get("agent"), obj.get("t")
    if (isinstance(agent, int) and not isinstance(agent, bool) and key.endswith(f"/status/{agent}")
            and 1 <= agent <= scenario.num_followers and isinstance(obj.get("vehicle"), dict)
            and isinstance(t_s, (int, float)) and 0.0 <= t_s <= run_time_bound(scenario, duration_s)):
        return agent
    return None


def valid_counters(scenario: Scenario, key: str, obj: dict[str, Any]) -> bool:
    """Whether a decoded ``counters`` message on ``key`` is one a follower (or, on status/0, the leader) sent."""
    agent = _key_agent(scenario, key, leader=True)
    if agent is None:
        return False
    fields = wire.LEADER_COUNTER_FIELDS if agent == 0 else wire.COUNTER_FIELDS
    shape = report_shape(scenario, max(agent, 1))
    return wire.check_report(obj, fields, shape, agent) is None


def _plain(value: Any, depth: int = 0) -> bool:
    """Whether ``value`` is plain, finite JSON (maps with text keys, lists, text, finite numbers, bools, null),
    nested at most 16 deep: what events.jsonl and summary.json can hold as it is (bytes, NaN could not)."""
    if depth > 16:
        return False
    if value is None or isinstance(value, (bool, str)):
        return True
    if isinstance(value, (int, float)):
        return math.isfinite(value) and abs(value) < 1e300 if isinstance(value, float) else abs(value) < 2**63
    if isinstance(value, list):
        return all(_plain(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v, depth + 1) for k, v in value.items())
    return False


class Recorder:
    """Takes statuses and events; log.csv and events.jsonl go to ``out`` as it runs (``sim.results.stream``:
    bounded memory, whole files if the disk fills), ``write`` completes the run's results.

    ``out`` None: the rows are kept in memory (``run_log``), nothing is written until ``write``.
    """

    def __init__(self, scenario: Scenario, seed: int, mode: Mode, duration_s: float | None = None,
                 out: Path | None = None) -> None:
        self.scenario = scenario
        self.seed = seed
        self.mode = mode
        self.duration_s = scenario.timing.duration_s if duration_s is None else duration_s
        self.out = out
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        self.stream = LogStream(scenario, seed, mode, LeaderTrajectory.of(scenario),
                                out / "log.csv" if out is not None else None)
        self.event_stream = EventStream(out / "events.jsonl" if out is not None else None)
        self.completeness_rows = CompletenessRows()
        """Per accepted status, its instant, pid and missed deadlines (not the status: it is on its way to disk)."""
        self._insider_first: dict[tuple[int, int], float] = {}
        self.proxy: dict[str, Any] = {}
        self.events: list[dict[str, Any]] = []
        self.rejected: dict[str, int] = {}
        self.last_by_agent: dict[int, dict[str, Any]] = {}
        # The latest counters per node (0 = the leader) and incarnation (pid): a final `counters` message wins
        # over statuses; a restarted process starts counting from zero, so incarnations are summed.
        self.counters: dict[int, dict[Any, dict[str, Any]]] = {}
        self.health_times: dict[int, list[float]] = {}
        """Per follower, the times it reported no fresh vehicle state (``health``): the cause of a gap."""
        self.journal: Journal | None = None
        self._seen = RecentDigests(DEDUP_WINDOW_S)
        self._last_rejection = ""
        self._received_run_s: float | None = None
        self.assembly = {"incarnation": 1, "resumed_records": 0, "recovered_from_launcher": 0, "duplicates": 0,
                         "torn_bytes": 0}
        """How this log was put together (summary.json: ``recorder``)."""

    def take(self, key: str, payload: bytes, received_run_s: float | None = None) -> bool:
        """Take one message as it arrived on ``key`` (at run time ``received_run_s`` on the run's clock if known:
        realtime, live); False if it was refused or already taken."""
        digest = hashlib.blake2b(key.encode() + b"\0" + payload, digest_size=16).digest()
        if digest in self._seen:
            self.assembly["duplicates"] += 1  # the launcher's backlog overlaps what this recorder has
            return False
        self._received_run_s = received_run_s
        accepted = self._take(key, payload)
        if accepted:
            self._seen.add(digest)
        if self.journal is not None:
            self.journal.append(Record(KIND_MESSAGE, key, payload) if accepted else
                                Record(KIND_REJECTION, self._last_rejection))
        return accepted

    def resume(self, records: list[Record], *, from_launcher: bool = False) -> None:
        """Replay what an earlier recorder journaled (or the launcher kept), as if it arrived now, unjournaled
        if it came from this recorder's own journal."""
        journal, self.journal = self.journal, (self.journal if from_launcher else None)
        try:
            for record in records:
                if record.kind == KIND_REJECTION:
                    self.rejected[record.key] = self.rejected.get(record.key, 0) + 1
                elif record.kind == KIND_MESSAGE and self.take(record.key, record.payload):
                    self.assembly["recovered_from_launcher" if from_launcher else "resumed_records"] += 1
        finally:
            self.journal = journal

    def _reject(self, reason: str) -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self._last_rejection = reason
        return False

    def _take(self, key: str, payload: bytes) -> bool:
        try:
            kind, obj = wire.peek_kind(payload)
        except WireError as exc:
            return self._reject(exc.reason)
        if key.endswith("/proxy/events") and kind == "event":
            if not _plain(obj):  # it goes to events.jsonl and summary.json as it is
                return self._reject("shape")
            self.events.append(obj)
            self.event_stream.add(obj)
        elif key.endswith("/status/proxy") and kind == "proxy":
            if not (_plain(obj) and isinstance(obj.get("stats"), dict)):
                return self._reject("shape")
            self.proxy = obj
        elif kind == "health":
            # No fresh vehicle state: no row, but the gap's cause (the launcher shows it live).
            agent = health_agent(self.scenario, key, obj, self.duration_s)
            if agent is None:
                return self._reject("shape")
            self.health_times.setdefault(agent, []).append(float(obj["t"]))
        elif kind == "status":
            if not valid_status(self.scenario, key, obj, self.duration_s):
                return self._reject("shape")
            if self._received_run_s is not None and obj["t"] > self._received_run_s + CLOCK_OFFSET_BOUND_S:
                # From a clock ahead of the run's: its error would be logged at a time other than the run's.
                return self._reject("clock")
            self.stream.add(obj)
            self.completeness_rows.add(obj)
            for j in suspects(obj.get("rejected", {})):  # agents.insider: the first report of each distrust
                pair = (int(obj["agent"]), j)
                self._insider_first[pair] = min(self._insider_first.get(pair, math.inf), float(obj["t"]))
            self.last_by_agent[int(obj["agent"])] = obj
            latest = self.counters.setdefault(int(obj["agent"]), {})
            if not latest.get(obj.get("pid"), {}).get("final"):
                latest[obj.get("pid")] = obj
        elif kind == "counters":
            if not valid_counters(self.scenario, key, obj):
                return self._reject("shape")
            self.counters.setdefault(int(obj["agent"]), {})[obj.get("pid")] = obj
        else:
            return self._reject("kind")
        return True

    def realtime_counters(self) -> dict[str, Any]:
        """Per node, the real-time counters summed over its incarnations, and the totals.

        ``final``: every incarnation's count is from its final report (else some are from its last status).
        """
        def node(agent: int, keys: tuple[str, ...]) -> dict[str, Any] | None:
            reports = list(self.counters.get(agent, {}).values())
            if not reports:
                return None
            out: dict[str, Any] = {k: sum(int(r.get(k, 0)) for r in reports) for k in keys}
            out.update(final=all(bool(r.get("final")) for r in reports), incarnations=len(reports))
            return out

        followers = {str(spec.id): f for spec in self.scenario.agents if (f := node(spec.id, COUNTERS)) is not None}
        return {
            "missed_deadlines": sum(f["missed_deadlines"] for f in followers.values()),
            "late_ticks": sum(f["late_ticks"] for f in followers.values()),
            "leader": node(0, ("late_ticks",)),
            "followers": followers,
        }

    @property
    def status_rows(self) -> int:
        """How many statuses were accepted (each is one row of log.csv)."""
        return len(self.completeness_rows)

    def flush(self) -> None:
        """Write the journal's records and the rows and events that went out (``StorageError``: refused)."""
        if self.journal is not None:
            self.journal.flush()
        self.stream.flush()
        self.event_stream.flush()

    def flush_due(self, now_s: float) -> None:
        """``flush`` if the journal's ``FLUSH_INTERVAL_S`` has passed (``now_s``: monotonic)."""
        if self.journal is None or self.journal.due(now_s):
            self.flush()

    def run_log(self, max_rows: int | None = None) -> RunLog:
        """The whole log: in memory (no ``out``; every pending row goes out first), else read back from log.csv
        (at the end, for the figures; ``max_rows``: about that many, every k-th of each follower)."""
        if self.out is None:
            self.stream.flush(everything=True)
            log = RunLog(self.scenario, self.seed, self.mode)
            log.rows = list(self.stream.rows)
            return log
        return read_log(self.out / "log.csv", self.scenario, self.seed, self.mode, max_rows)

    def insider_statuses(self) -> list[dict[str, Any]]:
        """The first status of each distrust, as ``insider_summary`` reads statuses."""
        return [{"agent": i, "t": t, "rejected": {f"{INSIDER_PREFIX}{j}": 1}}
                for (i, j), t in self._insider_first.items()]

    def messages(self) -> dict[str, Any]:
        stats = self.proxy.get("stats", {})
        followers = {str(a): {"received": s.get("received", 0), "rejected": s.get("rejected", {})}
                     for a, s in sorted(self.last_by_agent.items())}
        rejected_by_followers: dict[str, int] = {}
        for f in followers.values():
            for reason, count in f["rejected"].items():
                rejected_by_followers[reason] = rejected_by_followers.get(reason, 0) + count
        return {
            "sent": stats.get("received", 0), "delivered": stats.get("forwarded", 0),
            "dropped_by_fault": stats.get("dropped_by_fault", {}), "corrupted": stats.get("corrupted", 0),
            "duplicated": stats.get("duplicated", 0), "undeliverable": stats.get("undeliverable", 0),
            "rejected_by_proxy": stats.get("rejected", {}), "rejected_by_followers": rejected_by_followers,
            "rejected_by_recorder": dict(self.rejected), "per_follower": followers,
        }

    def write(self, out: Path, duration_s: float, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Complete the results in ``out``: every row and event written, the insider events, summary.json."""
        out.mkdir(parents=True, exist_ok=True)
        insider = insider_events(insider_summary(self.insider_statuses()))
        if self.out is None:  # nothing streamed: the in-memory log, written as the reference writes it
            with (out / "events.jsonl").open("w") as handle:
                for event in self.events + insider:
                    handle.write(json.dumps({k: v for k, v in event.items() if k != "v"}) + "\n")
            info = self.summary_extra()
            info.update(extra or {})
            return self.run_log().write(out, duration_s, extra=info)
        for event in insider:
            self.event_stream.add(event)
        self.stream.close()
        self.event_stream.close()
        if self.stream.out_of_order:
            sort_log(out / "log.csv")  # late rows went where they arrived
        info = self.summary_extra()
        info.update(extra or {})
        summary = RunLog(self.scenario, self.seed, self.mode).summary(duration_s, info, stats=self.stream.stats)
        write_summary(out, summary)
        return summary

    def summary_extra(self) -> dict[str, Any]:
        """What summary.json has beyond the reference's: messages, fault events, realtime counters (realtime)."""
        info: dict[str, Any] = {"messages": self.messages(), "fault_events": [
            {k: v for k, v in e.items() if k not in ("v", "k")} for e in self.events]}
        info["insider"] = insider_summary(self.insider_statuses())  # agents.insider: who stopped trusting whom, when
        info["completeness"] = run_completeness(self.scenario, self.mode, self.duration_s,
                                                self.completeness_rows.statuses(), self.health_times)
        info["recorder"] = {**self.assembly, "rows_out_of_order": self.stream.out_of_order}
        if self.mode == Mode.REALTIME:
            info["realtime"] = self.realtime_counters()
        return info
