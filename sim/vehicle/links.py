"""The vehicle's UDP links (API/offboard and GCS): sockets, peers, MAVLink decoding and authentication of
what arrives, and the outbox of what leaves (several frames per datagram, as PX4's UDP link sends them).

Like PX4, a link sends first to its configured remote and answers whoever sends to it: every source that sent
a valid (and, with signing, authentic) frame in the last ``PEER_EXPIRY_S`` also receives the link's
telemetry. Malformed input never raises out of here: everything dropped is counted by reason.
"""

from __future__ import annotations

import logging
import socket
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.framing import (
    UNSIGNED_ALLOWED_MSG_IDS,
    ClockedSigning,
    SignatureChecker,
    pack_datagrams,
    signing_timestamp_at,
    split_frames,
)
from sim.vehicle.telemetry import Stream

logger = logging.getLogger(__name__)

COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1, as PX4's autopilot
MAX_PEERS_PER_LINK = 16
PEER_EXPIRY_S = 30.0
MAX_DATAGRAMS_PER_DRAIN = 256  # bounded so one flooding peer cannot starve telemetry

Address = tuple[str, int]


@dataclass(frozen=True)
class LinkConfig:
    """One UDP link of the vehicle."""

    name: str
    """'api' (offboard / MAVSDK, PX4 SITL 14540 + i) or 'gcs' (QGroundControl / MAVProxy, 14550)."""
    bind_addr: Address
    """Local (host, port) the vehicle sends from and listens on."""
    remote_addr: Address
    """Where the vehicle sends first (heartbeats and telemetry) before anyone talks to it."""
    link_id: int
    """MAVLink 2 signing link id of this link."""


class Link:
    """Runtime state of one UDP link: its socket, encoder (sequence numbers, signing), peers and streams."""

    def __init__(self, config: LinkConfig, sock: socket.socket, sysid: int) -> None:
        self.config = config
        self.sock = sock
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT_ID)
        self.peers: dict[Address, float] = {}
        self.streams: dict[int, Stream] = {}
        self.checker: SignatureChecker | None = None

    @property
    def is_api(self) -> bool:
        """True for the API/offboard link."""
        return self.config.name == "api"

    def destinations(self) -> list[Address]:
        """The configured remote plus everyone who talked to us recently (deduplicated)."""
        out = [self.config.remote_addr]
        out.extend(addr for addr in self.peers if addr != self.config.remote_addr)
        return out


MessageHandler = Callable[[Link, Any, Address], None]
"""Called with (link, decoded message, sender) for every accepted frame."""


class LinkSet:
    """All UDP links of one vehicle and its outbox.

    counters is the node's counter set (shared, so all drops of the vehicle are in one place); now_s() the
    node's clock (peer expiry); wall_clock_s() the Unix time the signing timestamps follow.
    """

    def __init__(
        self,
        configs: Sequence[LinkConfig],
        sysid: int,
        signing_key: bytes | None,
        counters: Counter[str],
        now_s: Callable[[], float],
        wall_clock_s: Callable[[], float] = time.time,
    ) -> None:
        self._configs = tuple(configs)
        self._sysid = sysid
        self._signing_key = signing_key
        self.counters = counters
        self._now_s = now_s
        self._wall_clock_s = wall_clock_s
        self._checker: SignatureChecker | None = None
        self.links: list[Link] = []
        self._parser = mavlink2.MAVLink(None)  # decode only; signatures are checked by SignatureChecker
        self._outbox: dict[tuple[Link, Address], list[bytes]] = {}

    # ---------------------------------------------------------------- lifecycle

    def open(self) -> None:
        """Bind the sockets (non-blocking); on a failure every socket is closed and an OSError naming the link
        and its address raised.

        Exclusive: no SO_REUSEADDR / SO_REUSEPORT, so while the vehicle runs no other socket (any user's) can
        bind its ports, and a port someone else holds is an error, never a shared socket.
        """
        for link_cfg in self._configs:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.setblocking(False)
                # room for bursts (the kernel caps this at net.core.rmem_max)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                sock.bind(link_cfg.bind_addr)
            except OSError as exc:
                sock.close()
                self.close()
                host, port = link_cfg.bind_addr
                raise OSError(exc.errno, f"{link_cfg.name} link, UDP {host}:{port}: {exc.strerror}") from None
            link = Link(link_cfg, sock, self._sysid)
            if self._signing_key is not None:
                self._setup_signing(link, self._signing_key)
            self.links.append(link)

    def _setup_signing(self, link: Link, key: bytes) -> None:
        if self._checker is None:
            # One replay state for the key, shared by every link: a frame accepted on one link is refused
            # as a replay on the other. Its own timestamp: any link's (they share the clock and the floor).
            self._checker = SignatureChecker(key, lambda: signing.timestamp, self._now_s,
                                             wall_timestamp=lambda: signing_timestamp_at(self._wall_clock_s()))
        checker = self._checker
        # MAVLink 2: our next timestamp is at least the newest authentic one seen (the checker's floor).
        signing = ClockedSigning(self._wall_clock_s, lambda: checker.newest_authentic_timestamp)
        signing.secret_key = key
        signing.sign_outgoing = True
        signing.link_id = link.config.link_id
        link.mav.signing = signing
        link.checker = checker

    def close(self) -> None:
        """Close every socket; idempotent."""
        for link in self.links:
            link.sock.close()
        self.links = []

    # ---------------------------------------------------------------- receive path

    def drain(self, link: Link, on_message: MessageHandler) -> None:
        """Read what is waiting on a link's socket; each datagram's answers leave at once (lockstep clients
        wait for them)."""
        for _ in range(MAX_DATAGRAMS_PER_DRAIN):
            try:
                data, addr = link.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. an ICMP error surfaced on the socket
                self.counters["rx_socket_error"] += 1
                logger.debug("recv error on %s: %s", link.config.name, exc)
                return
            self.counters["rx_datagrams"] += 1
            self.handle_datagram(link, data, (addr[0], addr[1]), on_message)
            self.flush()

    def handle_datagram(self, link: Link, data: bytes, addr: Address, on_message: MessageHandler) -> None:
        """Parse, authenticate and dispatch every frame of a datagram; nothing in it can raise out of here."""
        for kind, chunk in split_frames(data):
            if kind != "frame":
                self.counters[kind] += 1
                continue
            try:
                msg = self._accept_frame(link, chunk, addr)
                if msg is not None:
                    on_message(link, msg, addr)
            except Exception:  # a bug in one handler must not take the vehicle down; count and log it
                self.counters["handler_error"] += 1
                logger.exception("error handling a frame from %s:%d", *addr)

    def _accept_frame(self, link: Link, frame: bytes, addr: Address) -> Any:
        """The decoded message of an acceptable frame (and its sender noted as a peer), else None (counted)."""
        if frame[0] == mavlink2.PROTOCOL_MARKER_V2 and frame[2] & ~mavlink2.MAVLINK_IFLAG_SIGNED:
            self.counters["bad_incompat_flags"] += 1
            return None
        try:
            msg = self._parser.decode(bytearray(frame))
        except mavlink2.MAVError as exc:
            text = str(exc.message if hasattr(exc, "message") else exc)
            self.counters["bad_crc" if "CRC" in text else "decode_error"] += 1
            return None
        except Exception:  # e.g. a string field that is not valid UTF-8 inside a frame with a valid CRC
            self.counters["decode_error"] += 1
            return None
        if isinstance(msg, mavlink2.MAVLink_unknown):
            self.counters["unknown_message_id"] += 1
            return None
        signed = frame[0] == mavlink2.PROTOCOL_MARKER_V2 and bool(frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED)
        if link.checker is not None:
            msg_id = msg.get_msgId()
            if signed:
                where = f"on link {link.config.name} from {addr[0]}:{addr[1]}"
                rejection = link.checker.check(frame, msg.get_srcSystem(), msg.get_srcComponent(), where)
                if rejection is not None:
                    # A frame whose signature fails is dropped whatever it is: never taken for an unsigned one.
                    self.counters[rejection] += 1
                    return None
            elif msg_id not in UNSIGNED_ALLOWED_MSG_IDS:
                self.counters["unsigned_rejected"] += 1
                return None
        self.counters["rx_messages"] += 1
        self._note_peer(link, addr)
        return msg

    def _note_peer(self, link: Link, addr: Address) -> None:
        now = self._now_s()
        if addr in link.peers or len(link.peers) < MAX_PEERS_PER_LINK:
            link.peers[addr] = now
        stale = [a for a, seen in link.peers.items() if now - seen > PEER_EXPIRY_S]
        for a in stale:
            del link.peers[a]

    # ---------------------------------------------------------------- send path

    def send(self, link: Link, msg: Any, destinations: Sequence[Address]) -> None:
        """Pack once (one sequence number, one signature) and queue the frame for each destination."""
        try:
            buf = msg.pack(link.mav)
        except Exception:  # a value out of a field's range: a bug, but never fatal
            self.counters["tx_pack_error"] += 1
            logger.exception("cannot pack %s", msg.get_type())
            return
        link.mav.seq = (link.mav.seq + 1) % 256
        for dest in destinations:
            self._outbox.setdefault((link, dest), []).append(buf)
            self.counters["tx_messages"] += 1

    def flush(self) -> None:
        """Send the queued frames, several per UDP datagram (framing.MAX_DATAGRAM_BYTES)."""
        if not self._outbox:
            return
        outbox, self._outbox = self._outbox, {}
        for (link, dest), frames in outbox.items():
            for datagram in pack_datagrams(frames):
                try:
                    link.sock.sendto(datagram, dest)
                    self.counters["tx_datagrams"] += 1
                except OSError as exc:
                    self.counters["tx_error"] += 1
                    logger.debug("send to %s:%d failed: %s", *dest, exc)
