"""What the recorder has accepted, kept on disk as it goes, and what the launcher keeps for a restarted recorder.

Both hold *messages as they crossed the network* (key and payload bytes), so a restarted recorder replays them
through the same validation as live ones and its results cannot differ from an uninterrupted recorder's.

- ``Journal``: ``<out>/recorder.journal``, append-only, one framed record per accepted message (and per
  rejection, so the counts survive too). Flushed by the recorder at least every ``FLUSH_INTERVAL_S`` (no fsync:
  it protects against the recorder process dying, not the host). A record is ``<I length><I crc32><body>``;
  a process killed while writing leaves at most a torn last record, which ``open`` cuts off before appending.
- ``Backlog``: the launcher's window of the run's recent messages (it subscribes to the same keys). A recorder
  that starts asks for it after declaring its own subscriptions (``backlog_key``), so what was published while
  no recorder listened, and what the dead one had not flushed yet, is recovered; ``Recorder`` drops what it
  already has (by payload digest). Pages of at most ``PAGE_RECORDS`` messages keep each reply small.
"""

from __future__ import annotations

import contextlib
import json
import struct
import threading
import time
import zlib
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from agents.bus import KeySpace

JOURNAL_NAME = "recorder.journal"
FLUSH_INTERVAL_S = 0.5
"""The recorder writes its buffered records at least this often (and whenever its inbox is idle)."""

_FRAME = struct.Struct("<II")
_KEY_LEN = struct.Struct("<H")
KIND_MESSAGE = b"m"
KIND_REJECTION = b"r"
KIND_HEADER = b"h"
PAGE_RECORDS = 256
BACKLOG_WINDOW_S = 120.0
"""How long the launcher keeps a message: well beyond a recorder's restart backoff (8 s) and start-up."""
BACKLOG_MAX_BYTES = 64 * 1024 * 1024


@dataclass(frozen=True)
class Record:
    """One journal entry: a message (``key``, ``payload``), a rejection (``key`` = the reason) or the header."""

    kind: bytes
    key: str
    payload: bytes = b""


def encode_record(record: Record) -> bytes:
    """The framed bytes of ``record`` (length, crc32, kind, key length, key, payload)."""
    key = record.key.encode()
    body = record.kind + _KEY_LEN.pack(len(key)) + key + record.payload
    return _FRAME.pack(len(body), zlib.crc32(body)) + body


def decode_records(data: bytes) -> tuple[list[Record], int]:
    """The whole records at the start of ``data`` and the length they span (a torn or corrupt tail stops it)."""
    records: list[Record] = []
    offset = 0
    while offset + _FRAME.size <= len(data):
        length, crc = _FRAME.unpack_from(data, offset)
        start, end = offset + _FRAME.size, offset + _FRAME.size + length
        if end > len(data) or length < 1 + _KEY_LEN.size:
            break
        body = data[start:end]
        if zlib.crc32(body) != crc:
            break
        (key_len,) = _KEY_LEN.unpack_from(body, 1)
        if 1 + _KEY_LEN.size + key_len > length:
            break
        key_end = 1 + _KEY_LEN.size + key_len
        records.append(Record(body[:1], body[1 + _KEY_LEN.size:key_end].decode(errors="replace"), body[key_end:]))
        offset = end
    return records, offset


class Journal:
    """The recorder's append-only journal (module docstring). ``open`` returns what an earlier recorder wrote."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._handle: BinaryIO | None = None
        self._buffer = bytearray()
        self._flushed_at = -float("inf")
        self.torn_bytes = 0
        """Bytes of a torn last record cut off at open (a recorder killed while writing)."""

    def open(self, header: dict[str, Any], *, resume: bool) -> list[Record]:
        """Open for appending. ``resume``: keep an earlier journal of the same run (same ``header``) and return
        its records to replay; otherwise, or if it is another run's, start it afresh (returns [])."""
        old: list[Record] = []
        keep = False
        if resume and self.path.exists():
            data = self.path.read_bytes()
            records, end = decode_records(data)
            if records and records[0].kind == KIND_HEADER and json.loads(records[0].payload) == header:
                keep, old = True, records[1:]
                self.torn_bytes = len(data) - end
                with self.path.open("r+b") as handle:
                    handle.truncate(end)  # a torn tail would glue itself to the next record
        if not keep:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_bytes(encode_record(Record(KIND_HEADER, "header", json.dumps(header).encode())))
        self._handle = self.path.open("ab")
        return old

    def append(self, record: Record) -> None:
        """Buffer one record (written at the next ``flush``)."""
        self._buffer += encode_record(record)

    def due(self, now_s: float) -> bool:
        """Whether ``FLUSH_INTERVAL_S`` has passed since the last flush (``now_s``: monotonic time)."""
        return now_s - self._flushed_at >= FLUSH_INTERVAL_S

    def flush_due(self, now_s: float) -> None:
        """Flush if ``due``."""
        if self.due(now_s):
            self.flush(now_s)

    def flush(self, now_s: float | None = None) -> None:
        """Write the buffered records (one write: a SIGKILL leaves at most the last record torn)."""
        self._flushed_at = time.monotonic() if now_s is None else now_s
        if self._handle is not None and self._buffer:
            self._handle.write(self._buffer)
            self._handle.flush()
            self._buffer.clear()

    def discard(self) -> int:
        """Recording has stopped for good (the disk is full): close and delete the journal, which only a
        restarted recorder would read, to make room for the log's last rows and the summary; its size."""
        size = 0
        if self._handle is not None:
            with contextlib.suppress(OSError):  # its unwritten tail may fail again: it is being deleted anyway
                self._handle.close()
            self._handle = None
        self._buffer.clear()
        try:
            size = self.path.stat().st_size
            self.path.unlink()
        except OSError:
            pass
        return size

    def close(self) -> None:
        self.flush()
        if self._handle is not None:
            self._handle.close()
            self._handle = None


def backlog_key(keys: KeySpace) -> str:
    """The launcher's queryable of recent messages (under launcher/**, which only the ground station serves)."""
    return f"{keys.root}/launcher/backlog"


class Backlog:
    """The launcher's window of recent messages, served to a (re)starting recorder in pages."""

    def __init__(self, window_s: float = BACKLOG_WINDOW_S, max_bytes: int = BACKLOG_MAX_BYTES) -> None:
        self.window_s = window_s
        self.max_bytes = max_bytes
        self._items: deque[tuple[int, float, bytes]] = deque()  # (index, monotonic arrival, framed record)
        self._next = 0
        self._bytes = 0
        self._lock = threading.Lock()
        self.recorder_starts = 0
        """How many times the launcher has started a recorder (1: the first; more: a restarted one resumes)."""

    def add(self, key: str, payload: bytes, now_s: float) -> None:
        """Keep one message that arrived at ``now_s`` (monotonic); forget what is older than the window."""
        framed = encode_record(Record(KIND_MESSAGE, key, payload))
        with self._lock:
            self._items.append((self._next, now_s, framed))
            self._next += 1
            self._bytes += len(framed)
            while self._items and (self._bytes > self.max_bytes or now_s - self._items[0][1] > self.window_s):
                self._bytes -= len(self._items.popleft()[2])

    def page(self, request: bytes) -> bytes:
        """The reply to a recorder's request (the ASCII index to start from): a JSON header line, then records."""
        try:
            start = max(0, int(request.decode() or "0"))
        except (UnicodeDecodeError, ValueError):
            start = 0
        with self._lock:
            chosen = [framed for index, _, framed in self._items if index >= start][:PAGE_RECORDS]
            first = self._items[0][0] if self._items else self._next
            begin = max(start, first)
            header = {"next": begin + len(chosen), "end": begin + len(chosen) >= self._next,
                      "recorder_starts": self.recorder_starts, "forgotten": start < first}
        return json.dumps(header).encode() + b"\n" + b"".join(chosen)


def parse_page(reply: bytes) -> tuple[dict[str, Any], list[Record]]:
    """A backlog page as (header, records); ``ValueError`` if it is not one."""
    line, sep, rest = reply.partition(b"\n")
    if not sep:
        raise ValueError("no header line")
    header = json.loads(line)
    if not isinstance(header, dict) or not isinstance(header.get("next"), int):
        raise ValueError("bad header")
    records, _ = decode_records(rest)
    return header, [r for r in records if r.kind == KIND_MESSAGE]


def iter_backlog(query: Any, key: str, timeout_s: float = 2.0) -> Iterator[tuple[dict[str, Any], list[Record]]]:
    """Every page of the launcher's backlog: ``query(key, payload, timeout_s)`` as ``agents.bus.Bus.query``.

    Yields nothing when no launcher answers (a recorder started by hand).
    """
    start = 0
    for _ in range(100_000):  # bounded: a page always advances
        replies = query(key, str(start).encode(), timeout_s)
        if not replies:
            return
        try:
            header, records = parse_page(replies[0][1])
        except (ValueError, json.JSONDecodeError):
            return
        yield header, records
        if header.get("end") or header["next"] <= start:
            return
        start = header["next"]
