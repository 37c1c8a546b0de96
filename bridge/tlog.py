"""Telemetry logs (.tlog) of a MAVLink link, both directions, readable by pymavlink and its tools.

Format (as MAVProxy and QGroundControl write it, and ``mavutil.mavlogfile`` reads it): for every frame, an
8-byte big-endian count of microseconds since the Unix epoch, then the raw MAVLink frame (with its signature
if signed). pymavlink's reader exposes the two low bits of the timestamp as ``msg._link``; the bridge uses
them to say which way a frame went: 0 = received from the vehicle, 1 = sent by the bridge.

pymavlink's own ``mavfile.setup_logfile`` does not fit: it logs only received frames, and not at all on UDP
links (``mavudp.recv_msg`` bypasses it).
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import threading
import time
from pathlib import Path
from typing import BinaryIO

_LOG = logging.getLogger(__name__)

DIRECTION_RECEIVED = 0
DIRECTION_SENT = 1
_FLUSH_INTERVAL_S = 1.0


class TlogWriter:
    """Appends timestamped frames to a .tlog file; thread-safe; a write error is logged once and stops it."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115  (closed in close())
        self._lock = threading.Lock()
        self._last_flush_s = time.monotonic()
        self.frames_written = 0

    def write(self, frame: bytes | bytearray, direction: int) -> None:
        """Log one raw frame; direction is DIRECTION_RECEIVED or DIRECTION_SENT."""
        usec = (int(time.time() * 1e6) & ~3) | (direction & 3)
        with self._lock:
            if self._file is None:
                return
            try:
                self._file.write(struct.pack(">Q", usec) + bytes(frame))
                self.frames_written += 1
                now_s = time.monotonic()
                if now_s - self._last_flush_s >= _FLUSH_INTERVAL_S:
                    self._file.flush()
                    self._last_flush_s = now_s
            except OSError as exc:
                _LOG.error("tlog %s: write failed (%s); logging stopped", self.path, exc.strerror)
                self._close_locked()

    def close(self) -> None:
        """Flush and close; idempotent."""
        with self._lock:
            self._close_locked()

    def _close_locked(self) -> None:
        if self._file is not None:
            with contextlib.suppress(OSError):
                self._file.close()
            self._file = None
