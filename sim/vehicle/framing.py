"""MAVLink bytes on UDP: cutting datagrams into frames, packing frames into datagrams, and MAVLink 2 signing
(the key file, our timestamps, and the verification of incoming signatures). Pure except for
``load_signing_key`` (reads a file); the wall clock the signing timestamps follow is passed in.

Signing timestamps (MAVLink 2 spec, "Message Signing"): 10 us units since 2015-01-01 00:00 UTC. Ours are
max(last + 1, wall clock now) (`ClockedSigning`): pymavlink only adds one per frame, which at the vehicle's
~150 frames/s falls ~1 s behind the wall clock every second, so a follower restarted after a minute took the
vehicle's stream for a replay ("bad new stream") and never flew again.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

MAV = mavlink2  # enum and message constants of the common dialect

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, MAVLink 2 signing timestamps count 10 us from here
UNSIGNED_ALLOWED_MSG_IDS = frozenset({MAV.MAVLINK_MSG_ID_HEARTBEAT, MAV.MAVLINK_MSG_ID_RADIO_STATUS})
MAX_DATAGRAM_BYTES = 1400  # frames sent in one tick share a datagram up to this size (below the Ethernet MTU)
TICKS_PER_S = 100_000  # signing timestamps count 10 us
NEW_STREAM_MAX_AGE_TICKS = 60 * TICKS_PER_S  # the spec: a new stream may start at most a minute behind us
MAX_LATE_TICKS = 10 * TICKS_PER_S
"""A frame that arrives this much later than its stream's quickest (against our wall clock) waited in a queue:
a stalled vehicle's backlog of commands 16-20 s old was executed once. Beyond the spec, which only asks that the
timestamps increase; relative to the stream's own least lag, so a sender's clock offset does not count."""
_WARNING_PERIOD_S = 5.0  # refusals are logged at most this often (a flood is counted, not logged per frame)

logger = logging.getLogger(__name__)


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


def signing_timestamp_at(unix_s: float) -> int:
    """Signing timestamp of a Unix time: 10 us units since 2015-01-01 (never negative)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * TICKS_PER_S))


class ClockedSigning(mavlink2.MAVLinkSigning):
    """pymavlink's per-link signing state whose timestamp never runs behind the wall clock.

    pymavlink stamps a frame with ``timestamp`` and then stores ``timestamp + 1``; reading it here gives the
    largest of that stored value, the shared floor (`SignatureChecker` raises it to every authentic incoming
    timestamp, as the spec asks) and the wall clock now, so each frame gets max(last + 1, now).
    """

    def __init__(self, wall_clock_s: Callable[[], float], floor: Callable[[], int]) -> None:
        self._wall_clock_s = wall_clock_s
        self._floor = floor
        self._stored = 0
        super().__init__()

    @property
    def timestamp(self) -> int:
        """The next frame's signing timestamp."""
        return max(self._stored, self._floor(), signing_timestamp_at(self._wall_clock_s()))

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._stored = value


class SignatureChecker:
    """Incoming MAVLink 2 signature verification for one key, shared by every link that key secures.

    The vehicle verifies signatures itself instead of through pymavlink's ``MAVLink.decode`` because pymavlink
    records a new stream's timestamp before checking the signature (one forged frame stamped 2^48 - 2 would
    then block the real sender for good) and cannot tell "unsigned" from "bad signature". Nothing changes
    unless the signature verifies. Replay protection follows the MAVLink 2 spec: per stream (the signature's
    link_id, sysid, compid) the timestamp must increase; a new stream may be at most ``max_new_stream_age``
    ticks behind ``own_timestamp()``. The streams belong to the key, not to a socket: a signed frame taken
    from one link (or its tlog) and sent to another is the replay it is. With ``wall_timestamp`` (our wall clock
    in signing ticks), a frame more than ``MAX_LATE_TICKS`` later than its stream's least lag is refused as late.
    ``now_s()`` only rate-limits the warnings.
    """

    def __init__(
        self,
        key: bytes,
        own_timestamp: Callable[[], int],
        now_s: Callable[[], float],
        max_new_stream_age: int = NEW_STREAM_MAX_AGE_TICKS,
        wall_timestamp: Callable[[], int] | None = None,
    ) -> None:
        self._key = key
        self._own_timestamp = own_timestamp
        self._now_s = now_s
        self._max_age = max_new_stream_age
        self._wall_timestamp = wall_timestamp
        self._streams: dict[tuple[int, int, int], int] = {}
        self._least_lag: dict[tuple[int, int, int], int] = {}  # per stream: min(wall - timestamp) accepted
        self._newest_seen = 0
        self._refused = 0
        self._warn_after_s = float("-inf")

    @property
    def newest_authentic_timestamp(self) -> int:
        """The newest timestamp of any frame accepted (our own outgoing ones are at least this)."""
        return self._newest_seen

    def check(self, frame: bytes, sysid: int, compid: int, where: str = "") -> str | None:
        """None if the signed frame is authentic and fresh, else the counter name of the rejection
        (``bad_signature``, ``signature_replayed``, ``signature_too_old``, ``signature_late``); ``where`` names
        the link and sender in the warning."""
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return self._refuse("bad_signature", where)
        stream = (frame[-13], sysid, compid)
        timestamp = int.from_bytes(frame[-12:-6], "little")
        last = self._streams.get(stream)
        if last is not None and timestamp <= last:
            return self._refuse("signature_replayed", where, f"{timestamp} <= {last} on stream {stream}")
        if last is None and timestamp + self._max_age < self._own_timestamp():
            return self._refuse("signature_too_old", where, f"new stream {stream} at {timestamp}")
        if self._wall_timestamp is not None:
            lag = self._wall_timestamp() - timestamp
            least = min(lag, self._least_lag.get(stream, lag))
            if lag > least + MAX_LATE_TICKS:
                return self._refuse("signature_late", where,
                                    f"{(lag - least) / TICKS_PER_S:.1f} s late on stream {stream}")
            self._least_lag[stream] = least
        self._streams[stream] = timestamp
        self._newest_seen = max(self._newest_seen, timestamp)
        return None

    def _refuse(self, reason: str, where: str, detail: str = "") -> str:
        self._refused += 1
        now = self._now_s()
        if now >= self._warn_after_s:
            self._warn_after_s = now + _WARNING_PERIOD_S
            logger.warning("refused a signed frame (%s) %s %s; %d refused so far", reason, where, detail,
                           self._refused)
        return reason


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
