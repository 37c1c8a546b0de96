"""MAVLink 2 signing: the secret key from a file and a signing timestamp that never goes backwards.

A signed frame carries (link_id, 48-bit timestamp in 10 us units since 2015-01-01 00:00 UTC, 6-byte
truncated SHA-256 of key + frame). A receiver drops a frame whose timestamp is not newer than the last one it
accepted on that (link_id, system, component) stream, so a sender that restarts must resume above every
timestamp it used before, even if its wall clock went back (no RTC on a companion computer, NTP step).
pymavlink starts from the wall clock and adds one per signed frame; this module persists the last timestamp
(plus a margin that covers the frames sent between two saves) and starts from max(wall clock, persisted + 1).

The key is 32 bytes, read from a file holding either the 32 raw bytes or 64 hex characters (whitespace
ignored). It is never logged; error messages name the file, never its content.
"""

from __future__ import annotations

import logging
import os
import stat
import tempfile
import time
from pathlib import Path

from agents.errors import SwarmError

_LOG = logging.getLogger(__name__)

SIGNING_KEY_LENGTH_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01 00:00:00 UTC, the MAVLink signing epoch
SIGNING_TICKS_PER_S = 100_000  # the timestamp counts 10 us ticks
# Persisted = used + margin, the margin above the frames signed between two saves (pymavlink adds 1 a frame).
SIGNING_TIMESTAMP_SAVE_MARGIN_TICKS = 100_000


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
