"""The link's transport: a pymavlink connection (UDP, TCP, serial), parsing, sending, signing, .tlog.

What it guarantees:

- Malformed input never raises: pymavlink's robust parsing turns it into BAD_DATA, counted by reason (``garbage``
  for bytes that are not MAVLink, ``bad_crc``, ``bad_signature``, ``malformed``) and dropped. A datagram that ends
  in a partial frame is dropped (``truncated``) so it cannot swallow the next one.
- udpin answers only peers that sent valid MAVLink (pymavlink would answer any sender), and its socket is
  exclusive: bound without SO_REUSEADDR (pymavlink sets it), so no other process, of this user or another,
  can bind the port beside it, and a port already taken is a `LinkSetupError` naming it.
- TCP (ArduPilot SITL): the link is the client and reconnects once a second after the server closes.
- Signing: with a key, every frame sent is signed and unsigned input is dropped except RADIO_STATUS (SiK radios
  inject it unsigned) unless ``accept_unsigned``. Outgoing timestamps follow the wall clock and are persisted
  so they never go back; incoming signatures are verified before anything about the frame is recorded
  (`bridge.signing`). A signed frame that fails is dropped whatever its message (it is never taken for an
  unsigned one), counted by reason (`SIGNING_COUNTERS`), and logged as a warning (rate-limited).
- .tlog: every frame sent and every valid frame received, with its direction.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from bridge._mavlink import mavutil
from bridge.settings import HandshakeTimeout, LinkSettings, LinkSetupError
from bridge.signing import (
    REJECTIONS,
    SignedStreams,
    SigningTimestampStore,
    WallClockSigning,
    load_signing_key,
)
from bridge.tlog import DIRECTION_RECEIVED, DIRECTION_SENT, TlogWriter

_MAV = mavutil.mavlink
_MSG_ID_RADIO_STATUS = 109  # injected unsigned by SiK radios; accepted unsigned, as ArduPilot does
_TCP_RECONNECT_PERIOD_S = 1.0
_SIGNING_SAVE_PERIOD_S = 5.0
_UDP_DATAGRAMS_PER_POLL = 256  # bounded, so the periodic sends stay on time under a flood
_SIGNING_WARNING_PERIOD_S = 5.0  # a flood of forgeries is one warning line per this, not one per frame

SIGNING_COUNTERS = (*REJECTIONS, "unsigned_rejected")
"""Why a frame was dropped by signing: `bridge.signing.REJECTIONS`, or unsigned and not allowed."""
COUNTERS = (
    "garbage", "bad_crc", "bad_signature", "malformed", "truncated", "unknown_messages", "send_errors",
    *SIGNING_COUNTERS,
)
"""The transport's counters, as `MavlinkTransport.counters` reports them; ``bad_signature`` is every frame
dropped by signing (a bad or missing signature), the sum of `SIGNING_COUNTERS`."""


def _udp_server_address(url: str) -> tuple[str, int] | None:
    """(host, port) a UDP URL listens on (``udpin:`` and pymavlink's ``udp:``), else None."""
    for prefix in ("udpin:", "udp:"):
        if url.startswith(prefix):
            host, _, port = url[len(prefix) :].rpartition(":")
            try:
                return host, int(port)
            except ValueError:
                return None  # pymavlink's own parsing reports it
    return None


def _open_exclusive_udp_server(url: str, address: tuple[str, int], ids: dict[str, int]) -> Any:
    """pymavlink's udpin connection on a socket bound without SO_REUSEADDR.

    pymavlink's mavudp sets SO_REUSEADDR before binding a udpin socket; on Linux that lets a second socket
    (any local user's) that also sets it bind the same port and take the datagrams. So the socket is bound
    here, exclusively, and handed to a mavudp built as a client (which binds nothing), then made a server.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        reason = "already in use (another process holds it)" if exc.errno == errno.EADDRINUSE else exc.strerror
        raise LinkSetupError("connect", f"cannot bind UDP {address[0]}:{address[1]} for {url}: {reason}") from None
    sock.setblocking(False)
    conn = mavutil.mavudp(f"{address[0]}:{address[1]}", input=False, **ids)
    conn.port.close()
    conn.port = sock
    conn.fd = sock.fileno()
    conn.udp_server = True
    return conn


class MavlinkTransport:
    """One MAVLink connection: open, poll for parsed messages, send, close. Thread-safe for sending."""

    def __init__(
        self,
        settings: LinkSettings,
        log: logging.Logger,
        stop: threading.Event,
        wall_clock_s: Callable[[], float] = time.time,
    ) -> None:
        """``stop``: set when the link closes (a poll waiting on a closed TCP link returns at once);
        ``wall_clock_s``: the Unix time the signing timestamps follow (injectable for tests)."""
        self._settings = settings
        self._wall_clock_s = wall_clock_s
        self._streams: SignedStreams | None = None
        self._signing: WallClockSigning | None = None
        self._signed_frame_refused = False
        self._next_signing_warning_s = 0.0
        self._stop = stop
        self._log = log
        self._conn: Any = None  # a pymavlink mavfile
        self._tcp_address: tuple[str, int] | None = None
        self._tcp_down_since_s: float | None = None
        self._tlog: TlogWriter | None = None
        self._signing_store: SigningTimestampStore | None = None
        self._next_signing_save_s = 0.0
        self.send_lock = threading.RLock()
        """Held while a frame goes out; callers hold it across choosing a setpoint and sending it, so an older
        setpoint never follows a newer one. Taken before the link's lock, never after."""
        self._count_lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()

    @property
    def is_open(self) -> bool:
        """True once open() succeeded."""
        return self._conn is not None

    @property
    def mav(self) -> Any:
        """pymavlink's MAVLink object of the connection (its ``*_encode`` methods build messages)."""
        return self._conn.mav

    def open(self, deadline: float) -> None:
        """Open the connection (TCP: retried until ``deadline``), set up signing and the .tlog.

        Raises LinkSetupError for a connection that cannot be opened, HandshakeTimeout for a TCP server that
        did not accept before the deadline, SigningKeyError for a bad key file (before any socket is opened).
        """
        s = self._settings
        url = s.url
        key = load_signing_key(s.signing_key_path) if s.signing_key_path is not None else None
        if url.startswith("tcp:"):
            host, _, port = url[4:].rpartition(":")
            self._tcp_address = (host, int(port))
        ids = {"source_system": s.source_system, "source_component": s.source_component}
        while True:
            try:
                if url.startswith("tcp:"):
                    # retries=0: one attempt, no pymavlink sleeps or prints; we retry until the deadline.
                    conn = mavutil.mavlink_connection(url, retries=0, **ids)
                elif (server := _udp_server_address(url)) is not None:
                    conn = _open_exclusive_udp_server(url, server, ids)
                elif url.startswith(("udpout:", "udpbcast:")):
                    conn = mavutil.mavlink_connection(url, **ids)
                else:
                    conn = mavutil.mavlink_connection(url, baud=s.baud, **ids)  # a serial device
                break
            except ImportError as exc:  # pyserial is an optional dependency of pymavlink
                raise LinkSetupError("connect", f"cannot open {url}: {exc}") from exc
            except (OSError, ValueError) as exc:
                if not url.startswith("tcp:") or isinstance(exc, ValueError):
                    raise LinkSetupError("connect", f"cannot open {url}: {exc}") from exc
                if time.monotonic() >= deadline:
                    raise HandshakeTimeout("connect", f"cannot connect to {url}: {exc}") from exc
                time.sleep(0.5)
        conn.mav.robust_parsing = True  # malformed input becomes BAD_DATA (counted), never an exception
        self._conn = conn
        if key is not None:
            assert s.signing_key_path is not None
            ts_path = s.signing_timestamp_path or s.signing_key_path.with_name(
                s.signing_key_path.name + ".timestamp"
            )
            self._signing_store = SigningTimestampStore(ts_path)
            self.install_signing(conn.mav, key, self._signing_store.initial_timestamp(self._wall_clock_s()))
            del key
            self._next_signing_save_s = time.monotonic() + _SIGNING_SAVE_PERIOD_S
        if s.tlog_path is not None:
            self._tlog = TlogWriter(s.tlog_path)

    def counters(self) -> dict[str, int]:
        """The transport's counters (`COUNTERS`)."""
        with self._count_lock:
            return {name: self._counts[name] for name in COUNTERS}

    def send(self, msg: Any) -> bool:
        """Send one message (signed if signing is on) and log it to the .tlog; False if the send failed."""
        with self.send_lock:
            try:
                self._conn.mav.send(msg)
            except (OSError, ValueError) as exc:
                self._count("send_errors")
                self._log.debug("send failed: %s", exc)
                return False
            frame = msg.get_msgbuf()
        if self._tlog is not None:
            self._tlog.write(frame, DIRECTION_SENT)
        return True

    def poll(self, timeout_s: float) -> list[Any]:
        """Wait up to ``timeout_s`` for input; the valid messages it held (BAD_DATA and UNKNOWN_* counted)."""
        conn = self._conn
        port = getattr(conn, "port", None)
        if self._tcp_address is not None and port is None:
            self._tcp_reconnect()
            self._wait(timeout_s)
            return []
        fd = port.fileno() if isinstance(port, socket.socket) else getattr(conn, "fd", None)
        if fd is None:
            self._wait(min(timeout_s, 0.01))  # serial port without a file descriptor: poll
        else:
            readable, _, _ = select.select([fd], [], [], timeout_s)
            if not readable:
                return []
        if isinstance(conn, mavutil.mavudp):
            return self._receive_datagrams(conn)
        if self._tcp_address is not None:
            return self._receive_tcp(conn)
        data = conn.recv(4096)
        return self._ingest(bytes(data), datagram=False, address=None) if data else []

    def save_signing_timestamp_if_due(self, now_s: float) -> None:
        """Persist the signing timestamp every few seconds (a restart must not reuse one)."""
        if self._signing_store is not None and now_s >= self._next_signing_save_s:
            self.save_signing_timestamp()
            self._next_signing_save_s = now_s + _SIGNING_SAVE_PERIOD_S

    def save_signing_timestamp(self) -> None:
        """Persist the signing timestamp now (no-op without signing)."""
        if self._signing_store is not None and self._conn is not None:
            self._signing_store.save(self._conn.mav.signing.timestamp)

    def close(self) -> None:
        """Persist the signing timestamp, close the .tlog and the connection."""
        self.save_signing_timestamp()
        if self._tlog is not None:
            self._tlog.close()
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()

    # ------------------------------------------------------------------------------------------- signing

    def install_signing(self, mav: Any, key: bytes, initial_timestamp: int) -> None:
        """Sign with ``key`` on pymavlink's MAVLink object ``mav`` and verify what it parses, as open() does
        (public so that a harness parsing bytes without a socket, such as ``bench/fuzz.py``, runs this path)."""
        signing = WallClockSigning(self._wall_clock_s)
        signing.secret_key = key
        signing.sign_outgoing = True
        signing.allow_unsigned_callback = self._allow_unsigned
        signing.link_id = self._settings.signing_link_id
        signing.timestamp = initial_timestamp
        mav.signing = signing
        self._signing = signing
        self._streams = SignedStreams(key, lambda: signing.timestamp)
        # pymavlink's decode calls mav.check_signature for every signed frame; ours verifies before it records
        # anything (pymavlink's records the stream's timestamp first).
        mav.check_signature = self._check_signature

    def _check_signature(self, msgbuf: bytearray, sysid: int, compid: int) -> bool:
        """pymavlink's check_signature: True for an authentic, fresh frame (and only then is state changed)."""
        assert self._streams is not None
        rejection, timestamp = self._streams.check(msgbuf, sysid, compid)
        if rejection is None:
            assert self._signing is not None
            self._signing.observe(timestamp)
            return True
        # pymavlink asks _allow_unsigned next: a signed frame that failed must not pass as an unsigned one.
        self._signed_frame_refused = True
        self._refused(rejection, f"link {msgbuf[-13]} sys {sysid} comp {compid}, timestamp {timestamp}")
        return False

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        """pymavlink's allow_unsigned_callback: after a refused signed frame, or for an unsigned one."""
        if self._signed_frame_refused:
            self._signed_frame_refused = False
            return False
        if self._settings.accept_unsigned or msg_id == _MSG_ID_RADIO_STATUS:
            return True
        self._refused("unsigned_rejected", f"message id {msg_id}")
        return False

    def _refused(self, reason: str, detail: str) -> None:
        self._count(reason)
        now_s = time.monotonic()
        if now_s >= self._next_signing_warning_s:
            self._next_signing_warning_s = now_s + _SIGNING_WARNING_PERIOD_S
            counts = self.counters()
            so_far = ", ".join(f"{name} {counts[name]}" for name in SIGNING_COUNTERS if counts[name])
            self._log.warning("MAVLink frame refused by signing: %s (%s); so far %s", reason, detail, so_far)

    # ------------------------------------------------------------------------------------------- receiving

    def _wait(self, duration_s: float) -> None:
        self._stop.wait(max(0.0, duration_s))

    def _count(self, name: str, n: int = 1) -> None:
        with self._count_lock:
            self._counts[name] += n

    def _receive_datagrams(self, conn: Any) -> list[Any]:
        messages: list[Any] = []
        for _ in range(_UDP_DATAGRAMS_PER_POLL):
            try:
                data, address = conn.port.recvfrom(65535)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED, errno.EINVAL):
                    break
                raise
            messages.extend(self._ingest(data, datagram=True, address=address))
        return messages

    def _receive_tcp(self, conn: Any) -> list[Any]:
        try:
            data = conn.port.recv(65536)
        except BlockingIOError:
            return []
        except OSError as exc:
            data = b""
            self._log.warning("TCP link error: %s", exc)
        if not data:
            assert self._tcp_address is not None
            self._log.warning("TCP link to %s:%d closed; reconnecting", *self._tcp_address)
            try:
                conn.port.close()
            finally:
                conn.port = None
                conn.fd = None
            return []
        return self._ingest(data, datagram=False, address=None)

    def _tcp_reconnect(self) -> None:
        now_s = time.monotonic()
        if self._tcp_down_since_s is not None and now_s - self._tcp_down_since_s < _TCP_RECONNECT_PERIOD_S:
            return
        self._tcp_down_since_s = now_s
        assert self._tcp_address is not None
        try:
            sock = socket.create_connection(self._tcp_address, timeout=1.0)
        except OSError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn.port = sock
        self._conn.fd = sock.fileno()
        self._tcp_down_since_s = None
        self._log.info("TCP link to %s:%d reconnected", *self._tcp_address)

    def _ingest(self, data: bytes, *, datagram: bool, address: Any) -> list[Any]:
        conn = self._conn
        parsed = conn.mav.parse_buffer(data) or []
        if datagram and conn.mav.buf_len() > 0:
            # A datagram carries whole frames: a tail is garbage, and must not swallow the next datagram.
            self._reset_parser(conn.mav)
            self._count("truncated")
        messages = []
        for msg in parsed:
            msg_type = msg.get_type()
            if msg_type == "BAD_DATA":
                self._count(self._bad_data_reason(msg))
                continue
            if self._tlog is not None:
                self._tlog.write(msg.get_msgbuf(), DIRECTION_RECEIVED)
            if msg_type.startswith("UNKNOWN_"):
                self._count("unknown_messages")
            else:
                messages.append(msg)
        # With signing, a peer is a sender of a verified frame (an unsigned RADIO_STATUS is accepted, but
        # makes nobody a peer, unless accept_unsigned); without it, a sender of valid MAVLink.
        any_sender = self._streams is None or self._settings.accept_unsigned
        valid = any(m.get_type() != "BAD_DATA" and (any_sender or m.get_signed()) for m in parsed)
        if valid and address is not None and getattr(conn, "udp_server", False):
            # udpin answers every peer it heard from; only peers that sent valid MAVLink are peers.
            conn.clients.add(address)
            conn.clients_last_alive[address] = time.time()
        return messages

    @staticmethod
    def _bad_data_reason(msg: Any) -> str:
        reason = str(getattr(msg, "reason", ""))
        if reason.startswith("Bad prefix"):
            return "garbage"
        if "CRC" in reason:
            return "bad_crc"
        if "signature" in reason:
            return "bad_signature"
        return "malformed"

    @staticmethod
    def _reset_parser(mav: Any) -> None:
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = _MAV.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False


__all__ = ["COUNTERS", "SIGNING_COUNTERS", "MavlinkTransport"]
