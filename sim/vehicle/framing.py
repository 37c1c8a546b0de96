"""MAVLink bytes on UDP: cutting datagrams into frames, packing frames into datagrams, and MAVLink 2 signing
(the key file, our timestamps, and the verification of incoming signatures). Pure except for
``load_signing_key`` (reads a file) and ``signing_timestamp_now`` (reads the wall clock).
"""

from __future__ import annotations

import hashlib
import hmac
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

MAV = mavlink2  # enum and message constants of the common dialect

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, MAVLink 2 signing timestamps count 10 us from here
UNSIGNED_ALLOWED_MSG_IDS = frozenset({MAV.MAVLINK_MSG_ID_HEARTBEAT, MAV.MAVLINK_MSG_ID_RADIO_STATUS})
MAX_DATAGRAM_BYTES = 1400  # frames sent in one tick share a datagram up to this size (below the Ethernet MTU)


def split_frames(datagram: bytes) -> Iterator[tuple[str, bytes]]:
    """Cut a UDP datagram into candidate MAVLink frames.

    Yields ("frame", bytes) for each frame whose length fits, ("bad_prefix", junk) for bytes that do not
    start a frame, ("truncated", rest) for a frame cut short by the end of the datagram.
    """
    n = len(datagram)
    i = 0
    while i < n:
        magic = datagram[i]
        if magic == mavlink2.PROTOCOL_MARKER_V2:
            if n - i < 10:
                yield "truncated", datagram[i:]
                return
            length = 10 + datagram[i + 1] + 2
            if datagram[i + 2] & mavlink2.MAVLINK_IFLAG_SIGNED:
                length += mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
        elif magic == mavlink2.PROTOCOL_MARKER_V1:
            if n - i < 6:
                yield "truncated", datagram[i:]
                return
            length = 6 + datagram[i + 1] + 2
        else:
            j = i + 1
            while j < n and datagram[j] not in (mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2):
                j += 1
            yield "bad_prefix", datagram[i:j]
            i = j
            continue
        if i + length > n:
            yield "truncated", datagram[i:]
            return
        yield "frame", datagram[i : i + length]
        i += length


def load_signing_key(path: Path) -> bytes:
    """Read a MAVLink 2 signing key: a file of exactly 32 raw bytes, or a text file of 64 hex characters."""
    raw = path.read_bytes()
    if len(raw) == 32:
        return raw
    try:
        text = raw.decode("ascii").strip()
        if len(text) == 64:
            return bytes.fromhex(text)
    except (UnicodeDecodeError, ValueError):
        pass
    # never echo the content: it may be a (malformed) secret
    raise ValueError(f"signing key file {path} must hold 32 raw bytes or 64 hex characters")


def signing_timestamp_now() -> int:
    """Signing timestamp for now: 10 us units since 2015-01-01 (wall clock: restarts never go back)."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


class SignatureChecker:
    """Incoming MAVLink 2 signature verification for one link (one UDP socket, possibly many peers).

    The vehicle verifies signatures itself instead of through pymavlink's ``MAVLink.decode`` because pymavlink
    records a new stream's timestamp before checking the signature (a forged frame could then block the real
    sender) and cannot tell "unsigned" from "bad signature". Replay protection follows the MAVLink 2 spec: per
    stream (link_id, sysid, compid) the timestamp must increase; a new stream may be at most one minute behind
    our own timestamp.
    """

    def __init__(self, key: bytes, own_timestamp: Callable[[], int], bump_timestamp: Callable[[int], None]) -> None:
        self._key = key
        self._own_timestamp = own_timestamp
        self._bump_timestamp = bump_timestamp
        self._streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes, sysid: int, compid: int) -> str | None:
        """None if the signed frame is authentic and fresh, else the counter name of the rejection."""
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return "bad_signature"
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, sysid, compid)
        last = self._streams.get(stream)
        if last is not None and timestamp <= last:
            return "signature_replayed"
        if last is None and timestamp + 6_000_000 < self._own_timestamp():
            return "signature_too_old"
        self._streams[stream] = timestamp
        self._bump_timestamp(timestamp)
        return None


def pack_datagrams(frames: Sequence[bytes], max_bytes: int = MAX_DATAGRAM_BYTES) -> list[bytes]:
    """Join frames in order into datagrams of at most max_bytes (a longer frame travels alone), as PX4's UDP
    link packs several messages per datagram."""
    out: list[bytes] = []
    chunk: list[bytes] = []
    size = 0
    for frame in frames:
        if chunk and size + len(frame) > max_bytes:
            out.append(b"".join(chunk))
            chunk, size = [], 0
        chunk.append(frame)
        size += len(frame)
    if chunk:
        out.append(b"".join(chunk))
    return out
