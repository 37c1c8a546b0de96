"""MAVLink 2 signing: the secret key from a file, timestamps that follow time, and incoming signatures checked.

A signed frame carries (link_id, 48-bit timestamp in 10 us units since 2015-01-01 00:00 UTC, 6-byte
truncated SHA-256 of key + frame). The rules of the MAVLink 2 spec ("Message Signing", mavlink.io), as kept
here:

- Outgoing: each frame's timestamp is max(last + 1, wall clock now) (`WallClockSigning`). pymavlink only adds
  one per frame, so at 50-100 frames/s its timestamp falls ~1 s behind the wall clock per second, and a peer
  restarted a minute later takes the stream for a replay. A sender that restarts must also resume above every
  timestamp it used before, even if its wall clock went back (no RTC on a companion computer, NTP step): the
  last timestamp is persisted (plus a margin that covers the frames sent between two saves) and a session
  starts from max(wall clock, persisted + 1) (`SigningTimestampStore`).
- Incoming (`SignedStreams`): the signature is verified first, and only a verified frame changes any state.
  Per stream (link_id, sysid, compid) its timestamp must be newer than the last one accepted; a stream not
  seen before may be at most `NEW_STREAM_WINDOW_TICKS` (one minute) behind our own timestamp. After a verified
  frame our own timestamp is at least its. pymavlink records the stream's timestamp *before* checking the
  signature, so one forged frame stamped 2^48 - 2 would make it refuse its real peer for good.

The key is 32 bytes, read from a file holding either the 32 raw bytes or 64 hex characters (whitespace
ignored). It is never logged; error messages name the file, never its content.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import stat
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from agents.errors import SwarmError
from bridge._mavlink import mavutil

_LOG = logging.getLogger(__name__)

SIGNING_KEY_LENGTH_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01 00:00:00 UTC, the MAVLink signing epoch
SIGNING_TICKS_PER_S = 100_000  # the timestamp counts 10 us ticks
# Persisted = used + margin, the margin above the frames signed between two saves (pymavlink adds 1 a frame).
SIGNING_TIMESTAMP_SAVE_MARGIN_TICKS = 100_000
NEW_STREAM_WINDOW_TICKS = 60 * SIGNING_TICKS_PER_S
"""How far behind our own timestamp a stream not seen before may start (the spec's one minute)."""
SIGNATURE_BLOCK_BYTES = 13  # link_id (1), timestamp (6), signature (6)

REJECTIONS = ("signature_forged", "signature_replayed", "signature_too_old")
"""Why `SignedStreams.check` refuses a signed frame: its signature does not verify with the key; its timestamp
is not newer than the last one accepted on its stream; its stream is new and starts too far in the past."""


class SigningKeyError(SwarmError, ValueError):
    """The signing key file is missing or malformed (the message names the file, never the key)."""


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte secret key from a file of 32 raw bytes or 64 hex characters.

    Warns if the file is readable by group or others (as ssh does for private keys).
    """
    key_path = Path(path)
    try:
        raw = key_path.read_bytes()
        mode = key_path.stat().st_mode
    except OSError as exc:
        raise SigningKeyError(f"cannot read signing key file {key_path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        _LOG.warning("signing key file %s is accessible by group/others; chmod 600 it", key_path)
    if len(raw) == SIGNING_KEY_LENGTH_BYTES:
        return raw
    text = b"".join(raw.split())
    if len(text) == 2 * SIGNING_KEY_LENGTH_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(
        f"signing key file {key_path} must hold {SIGNING_KEY_LENGTH_BYTES} raw bytes or "
        f"{2 * SIGNING_KEY_LENGTH_BYTES} hex characters ({len(raw)} bytes found)"
    )


def signing_timestamp_from_unix(unix_time_s: float) -> int:
    """The signing timestamp (10 us ticks since 2015-01-01) of a Unix time in s; 0 before the epoch."""
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S))


class SigningTimestampStore:
    """The last signing timestamp of one link, persisted in a small text file (written atomically)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    def load(self) -> int | None:
        """The persisted timestamp, or None if there is none (or it is unreadable, which is logged)."""
        try:
            text = self.path.read_text(encoding="ascii").strip()
        except FileNotFoundError:
            return None
        except OSError as exc:
            _LOG.warning("cannot read signing timestamp file %s: %s", self.path, exc.strerror)
            return None
        try:
            return int(text)
        except ValueError:
            _LOG.warning("signing timestamp file %s is not an integer; ignoring it", self.path)
            return None

    def save(self, timestamp: int) -> None:
        """Persist timestamp + margin, never lowering what is stored; errors are logged, not raised."""
        value = int(timestamp) + SIGNING_TIMESTAMP_SAVE_MARGIN_TICKS
        previous = self.load()
        if previous is not None and previous >= value:
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Write then rename, so a crash mid-write leaves the old value rather than an empty file.
            fd, tmp_name = tempfile.mkstemp(prefix=self.path.name, dir=self.path.parent)
            with os.fdopen(fd, "w", encoding="ascii") as tmp:
                tmp.write(f"{value}\n")
            os.replace(tmp_name, self.path)
        except OSError as exc:
            _LOG.warning("cannot persist signing timestamp to %s: %s", self.path, exc.strerror)

    def initial_timestamp(self, unix_time_s: float | None = None) -> int:
        """Where a new session starts: max(wall clock, persisted + 1)."""
        now_ticks = signing_timestamp_from_unix(time.time() if unix_time_s is None else unix_time_s)
        persisted = self.load()
        if persisted is not None and persisted >= now_ticks:
            _LOG.info("signing timestamp resumes from the persisted value (wall clock is behind it)")
            return persisted + 1
        return now_ticks


class WallClockSigning(mavutil.mavlink.MAVLinkSigning):
    """pymavlink's signing state with a timestamp that follows the wall clock: max(last + 1, now).

    pymavlink signs a frame with ``signing.timestamp`` and then adds one to it; here reading it gives
    max(what was set, the newest verified incoming timestamp (`observe`), the wall clock now), so the frame is
    stamped max(last + 1, now) and the rest of pymavlink is unchanged. ``wall_clock_s`` is injectable (tests
    simulate a long uptime without waiting for it). The incoming floor is kept apart from the value pymavlink
    sets so the receiving thread never overwrites a sender's increment (and vice versa).
    """

    def __init__(self, wall_clock_s: Callable[[], float] = time.time) -> None:
        self._wall_clock_s = wall_clock_s
        self._next_ticks = 0
        self._floor_ticks = 0
        super().__init__()

    @property
    def timestamp(self) -> int:
        """The timestamp the next signed frame gets."""
        now_ticks = signing_timestamp_from_unix(self._wall_clock_s())
        return max(self._next_ticks, self._floor_ticks, now_ticks)

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._next_ticks = int(value)

    def observe(self, timestamp: int) -> None:
        """A verified incoming frame's timestamp: ours is at least it from now on (the spec's rule)."""
        if timestamp > self._floor_ticks:
            self._floor_ticks = timestamp


class SignedStreams:
    """Incoming signature verification and replay state of one key, for every stream it signs.

    The state belongs to the key and the stream (link_id, sysid, compid), not to a socket: a frame seen on one
    link is a replay on every other link verified with the same key. ``own_timestamp()`` is our current
    signing timestamp (the new-stream window is measured from it).
    """

    def __init__(
        self,
        key: bytes,
        own_timestamp: Callable[[], int],
        new_stream_window_ticks: int = NEW_STREAM_WINDOW_TICKS,
    ) -> None:
        self._key = key
        self._own_timestamp = own_timestamp
        self._window_ticks = new_stream_window_ticks
        self._newest: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes | bytearray, sysid: int, compid: int) -> tuple[str | None, int]:
        """(None, timestamp) if the signed ``frame`` is authentic and fresh (then recorded), else (one of
        `REJECTIONS`, timestamp); nothing is recorded for a refused frame."""
        if len(frame) <= SIGNATURE_BLOCK_BYTES:
            return "signature_forged", 0
        timestamp = int.from_bytes(frame[-12:-6], "little")
        # Authenticity first: a frame that does not verify must not touch the streams (or anything else).
        expected = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return "signature_forged", timestamp
        stream = (frame[-SIGNATURE_BLOCK_BYTES], sysid, compid)
        newest = self._newest.get(stream)
        if newest is not None:
            if timestamp <= newest:
                return "signature_replayed", timestamp
        elif timestamp + self._window_ticks < self._own_timestamp():
            return "signature_too_old", timestamp
        self._newest[stream] = timestamp
        return None, timestamp
