"""The recorder's journal, the launcher's backlog and the completeness check (pure: no processes, no sockets)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from agents import wire
from agents.bus import KeySpace
from agents.scenario import Scenario
from sim.results.completeness import follower_completeness, run_completeness
from sim.results.journal import (
    KIND_MESSAGE,
    PAGE_RECORDS,
    Backlog,
    Journal,
    Record,
    decode_records,
    encode_record,
    iter_backlog,
)
from sim.results.recorder import Recorder

KEYS = KeySpace("t", "run1")
HEADER = {"run": "t/run1", "scenario": "ex1", "seed": 1, "mode": "lockstep", "duration_s": 1.0}


def _status(agent: int, t: float, pid: int = 100, missed: int = 0) -> bytes:
    body = {"agent": agent, "t": t, "pid": pid, "x": [0.1 * t] * 3, "xi": [0.0] * 3, "S": [0.0] * 9,
            "D": [0.0] * 3, "u": [0.0], "source": "mpc", "solve_ms": 1.0, "sliding": 0.0, "feasible": True,
            "cS": 1.0, "cD": 1.0, "missed_deadlines": missed, "late_ticks": 0, "superseded": 0, "received": 0,
            "rejected": {}, "tick": round(t / 0.01), "instant": t, "solve_cpu_ms": 1.0, "weights": {},
            "fallbacks": 0, "silent_s": 0.0, "lift_off": False, "vehicle": {}}
    return wire.encode_map("status", body)


def _health(agent: int, t: float) -> bytes:
    return wire.encode_map("health", {"agent": agent, "t": t, "pid": 100, "vehicle": {"lost": True}})


def test_a_torn_or_corrupt_tail_is_cut_off_and_whole_records_survive(tmp_path: Path) -> None:
    records = [Record(KIND_MESSAGE, f"k/{n}", bytes([n]) * (10 + n)) for n in range(5)]
    data = b"".join(encode_record(r) for r in records)
    for cut in range(1, len(encode_record(records[-1]))):  # a kill -9 anywhere inside the last write
        whole, end = decode_records(data[:-cut])
        assert whole == records[:-1] and end == len(data) - len(encode_record(records[-1]))
    flipped = bytearray(data)
    flipped[-3] ^= 0xFF  # a changed byte in the last record: its crc32 no longer matches
    assert decode_records(bytes(flipped))[0] == records[:-1]


def test_a_resumed_journal_continues_after_a_torn_tail_and_another_runs_is_not_resumed(tmp_path: Path) -> None:
    path = tmp_path / "recorder.journal"
    first = Journal(path)
    assert first.open(HEADER, resume=True) == []
    first.append(Record(KIND_MESSAGE, "a", b"1"))
    first.flush()
    first.append(Record(KIND_MESSAGE, "b", b"2"))  # buffered, never flushed: dies with the process
    with path.open("ab") as handle:
        handle.write(encode_record(Record(KIND_MESSAGE, "torn", b"x" * 50))[:20])
    second = Journal(path)
    assert second.open(HEADER, resume=True) == [Record(KIND_MESSAGE, "a", b"1")]
    assert second.torn_bytes == 20
    second.append(Record(KIND_MESSAGE, "c", b"3"))
    second.close()
    assert Journal(path).open(HEADER, resume=True) == [Record(KIND_MESSAGE, "a", b"1"), Record(KIND_MESSAGE, "c", b"3")]
    assert Journal(path).open({**HEADER, "seed": 2}, resume=True) == []  # another run's journal: started afresh
    assert Journal(path).open(HEADER, resume=True) == []
    assert Journal(path).open(HEADER, resume=False) == []  # the first recorder of a run never resumes


def test_a_restarted_recorder_has_what_an_undisturbed_one_has(ex1: Scenario, tmp_path: Path) -> None:
    messages = [(KEYS.status(a), _status(a, 0.2 * k)) for k in range(6) for a in (1, 2, 3)]
    messages.insert(4, (KEYS.status(1), wire.encode_map("bogus", {"agent": 1})))  # a rejection, counted once
    undisturbed = Recorder(ex1, 1, "lockstep", 1.0)
    for key, payload in messages:
        undisturbed.take(key, payload)
    # The first recorder journals the first 10 messages and dies; the launcher's backlog holds the last 12.
    journal = Journal(tmp_path / "recorder.journal")
    dead = Recorder(ex1, 1, "lockstep", 1.0)
    dead.resume(journal.open(HEADER, resume=False))
    dead.journal = journal
    for key, payload in messages[:10]:
        dead.take(key, payload)
    journal.flush()
    backlog = Backlog()
    for key, payload in messages[-12:]:
        backlog.add(key, payload, 0.0)
    backlog.recorder_starts = 2
    restarted = Recorder(ex1, 1, "lockstep", 1.0)
    restarted.resume(Journal(tmp_path / "recorder.journal").open(HEADER, resume=True))
    for _, records in iter_backlog(lambda key, payload, timeout_s: [(key, backlog.page(payload))], "b"):
        restarted.resume(records, from_launcher=True)
    assert restarted.status_rows == undisturbed.status_rows == 18
    assert restarted.rejected == undisturbed.rejected == {"kind": 1}
    assert restarted.assembly["resumed_records"] == 9 and restarted.assembly["recovered_from_launcher"] == 9
    assert restarted.assembly["duplicates"] == 3  # the overlap of journal and backlog, dropped by digest
    assert restarted.run_log().rows == undisturbed.run_log().rows


def test_the_backlog_pages_and_forgets_what_is_older_than_its_window() -> None:
    backlog = Backlog(window_s=10.0)
    for n in range(PAGE_RECORDS + 10):
        backlog.add("k", n.to_bytes(4, "little"), float(n) * 0.01)
    pages = list(iter_backlog(lambda key, payload, timeout_s: [(key, backlog.page(payload))], "k"))
    assert [len(records) for _, records in pages] == [PAGE_RECORDS, 10] and pages[-1][0]["end"]
    backlog.add("k", b"late", 100.0)  # 100 s later: everything before it is out of the window
    (header, records), = iter_backlog(lambda key, payload, timeout_s: [(key, backlog.page(payload))], "k")
    assert [r.payload for r in records] == [b"late"] and header["forgotten"]
    assert list(iter_backlog(lambda key, payload, timeout_s: [], "k")) == []  # no launcher: nothing


def _decoded(payload: bytes) -> dict[str, Any]:
    return wire.decode_map(payload, "status")


def test_every_gap_has_its_cause_and_only_unexplained_ones_make_a_run_incomplete(ex1: Scenario) -> None:
    # Instants every 0.2 s over 2 s: 11 expected. Rows: 0-0.4 (pid 1), a restart, 1.0-1.2 (pid 2), 1.6 after
    # 1 missed deadline at 1.4, a vehicle without state at 1.8, nothing at 2.0 (end).
    rows = [_decoded(_status(1, t, pid=1)) for t in (0.0, 0.2, 0.4)]
    rows += [_decoded(_status(1, t, pid=2)) for t in (1.0, 1.2)] + [_decoded(_status(1, 1.6, pid=2, missed=1))]
    f = follower_completeness(ex1, 1, "lockstep", 2.0, rows, health_times=[])
    assert (f["expected"], f["written"], f["missing"]) == (11, 6, 5)
    assert [(g["from_s"], g["to_s"], g["cause"]) for g in f["gaps"]] == [
        (0.6, 0.8, "restart"), (1.4, 1.4, "deadline"), (1.8, 2.0, "end")]
    assert f["unaccounted"] == 2 and f["incarnations"] == 2
    rows.append(_decoded(_status(1, 2.0, pid=2, missed=1)))
    f = follower_completeness(ex1, 1, "lockstep", 2.0, rows, health_times=[1.8])
    assert f["gaps"][-1] == {"from_s": 1.8, "to_s": 1.8, "rows": 1, "cause": "vehicle"} and f["unaccounted"] == 0
    # Realtime: a late loop reports the health of instant 1.8 at its tick, up to one period later (1.96).
    late = follower_completeness(ex1, 1, "lockstep", 2.0, rows, health_times=[1.96])
    assert late["gaps"][-1]["cause"] == "vehicle"
    lost = follower_completeness(ex1, 1, "lockstep", 2.0, rows, health_times=[2.0, 1.7])  # neither is its own
    assert lost["gaps"][-1]["cause"] == "lost" and lost["unaccounted"] == 1
    whole = [_decoded(_status(a, round(0.2 * k, 9))) for a in (1, 2, 3) for k in range(11)]
    assert run_completeness(ex1, "lockstep", 2.0, whole, {})["rows_complete"]
    verdict = run_completeness(ex1, "lockstep", 2.0, whole[1:], {})
    assert not verdict["rows_complete"] and "follower 1: 1 of 11" in verdict["problems"][0]


def test_the_recorder_counts_health_reports_as_gap_causes(ex1: Scenario) -> None:
    recorder = Recorder(ex1, 1, "lockstep", 1.0)
    recorder.take(KEYS.status(2), _health(2, 0.4))
    recorder.take(KEYS.status(1), _health(2, 0.4))  # on another follower's key: refused
    assert recorder.health_times == {2: [0.4]} and recorder.rejected == {"shape": 1}
