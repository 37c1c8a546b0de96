"""Telemetry logs (.tlog) of a MAVLink link, both directions, readable by pymavlink and its tools.

Format (as MAVProxy and QGroundControl write it, and ``mavutil.mavlogfile`` reads it): for every frame, an
8-byte big-endian count of microseconds since the Unix epoch, then the raw MAVLink frame (with its signature
if signed). pymavlink's reader exposes the two low bits of the timestamp as ``msg._link``; the bridge uses
them to say which way a frame went: 0 = received from the vehicle, 1 = sent by the bridge.

pymavlink's own ``mavfile.setup_logfile`` does not fit: it logs only received frames, and not at all on UDP
links (``mavudp.recv_msg`` bypasses it).

Read back after a run (``read_follower_states``, ``states_at``): the vehicle's state at given instants, from
the telemetry the bridge received; ``bench/realtime_truth.py`` and the realtime MAVLink test compare it with
the state each MPC decision used. With the project's simulated vehicles the telemetry is the simulated state
(the truth up to float32 and 30 Hz sampling); with a real vehicle it is the autopilot's estimate.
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

import numpy as np

from bridge import frames
from bridge._mavlink import mavutil

_LOG = logging.getLogger(__name__)

DIRECTION_RECEIVED = 0
DIRECTION_SENT = 1
_FLUSH_INTERVAL_S = 1.0


PRIVATE_DIR_MODE = 0o700
PRIVATE_FILE_MODE = 0o600


def make_private_dirs(directory: Path) -> None:
    """Create ``directory`` and its missing parents, each 0700 whatever the umask; existing ones are left as
    they are (they are not ours to change)."""
    missing = [d for d in (directory, *directory.parents) if not d.exists()]
    for d in reversed(missing):
        try:
            d.mkdir(mode=PRIVATE_DIR_MODE)
        except FileExistsError:
            continue  # made by someone else meanwhile: not ours
        os.chmod(d, PRIVATE_DIR_MODE)


class TlogWriter:
    """Appends timestamped frames to a .tlog file; thread-safe; a write error is logged once and stops it.

    The file is private to its user (0600, whatever the umask; directories it creates 0700): it holds every
    signed frame of the link, and a frame read from it is what a replay would send. A replay is refused by
    the receiver's per-stream timestamps, but a tlog is also the whole flight's telemetry.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        make_private_dirs(self.path.parent)
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, PRIVATE_FILE_MODE)
        try:
            os.fchmod(fd, PRIVATE_FILE_MODE)  # an existing file keeps its mode through O_CREAT; the umask too
        except OSError:
            os.close(fd)
            raise
        self._file: BinaryIO | None = os.fdopen(fd, "wb")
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


def read_frames(tlog: str | os.PathLike[str]) -> list[tuple[int, int, bytes]]:
    """Every (microseconds since the Unix epoch, direction, raw frame) of a .tlog, in order; a truncated last
    record (a run killed mid-write) is left out. The frames are the bytes on the wire, signature included."""
    data = Path(tlog).read_bytes()
    out: list[tuple[int, int, bytes]] = []
    i = 0
    while i + 8 + 2 < len(data):
        (stamp,) = struct.unpack_from(">Q", data, i)
        start = i + 8
        magic, payload_len = data[start], data[start + 1]
        if magic == 0xFD:  # MAVLink 2: 10-byte header, CRC, and the 13-byte signature if flagged
            length = 12 + payload_len + (13 if data[start + 2] & 0x01 else 0)
        elif magic == 0xFE:  # MAVLink 1: 6-byte header, CRC
            length = 8 + payload_len
        else:
            _LOG.warning("tlog %s: no frame at byte %d; reading stopped", tlog, start)
            break
        if start + length > len(data):
            break
        out.append((stamp & ~3, stamp & 3, data[start : start + length]))
        i = start + length
    return out


def read_follower_states(tlog: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """(sample times, states) of every LOCAL_POSITION_NED a bridge's .tlog received, after a run.

    States in the paper's NWU frame, as the bridge hands them to the follower. Sample times on the .tlog's wall
    clock: ``time_boot_ms`` plus the offset of the least delayed sample (minimum of arrival - stamp).
    """
    reader = mavutil.mavlink_connection(str(tlog))
    arrivals, stamps, states = [], [], []
    while (msg := reader.recv_match(type="LOCAL_POSITION_NED")) is not None:
        arrivals.append(msg._timestamp)
        stamps.append(msg.time_boot_ms / 1000.0)
        states.append(frames.follower_state_nwu_from_local_position_ned(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
    if not states:
        raise ValueError(f"{tlog}: no LOCAL_POSITION_NED")
    arrival, stamp = np.asarray(arrivals), np.asarray(stamps)
    return stamp + np.min(arrival - stamp), np.asarray(states)


def states_at(times: np.ndarray, sample_times: np.ndarray, states: np.ndarray) -> np.ndarray:
    """The vehicle's state at each of ``times`` from the samples on both sides of it (after a run: both known).

    Position by cubic Hermite interpolation with the sampled velocities, velocity linearly: exact for constant
    acceleration. (Moving only the earlier sample along its velocity would hold the velocity, off by a x dt.)
    """
    after = np.clip(np.searchsorted(sample_times, times), 1, len(states) - 1)
    before = after - 1
    n = states.shape[1] // 2
    span = (sample_times[after] - sample_times[before])[:, None]
    s = (times[:, None] - sample_times[before][:, None]) / span
    p0, p1 = states[before][:, :n], states[after][:, :n]
    v0, v1 = states[before][:, n:], states[after][:, n:]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    position = h00 * p0 + h10 * span * v0 + h01 * p1 + h11 * span * v1
    return np.hstack([position, (1 - s) * v0 + s * v1])
