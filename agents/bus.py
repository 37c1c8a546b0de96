"""The message bus: the only module of agents/ that imports zenoh.

Roles: the proxy opens the session in router mode (the embedded default: it listens on a loopback endpoint,
nothing to install); every other process opens a client session connected to that router or to an external
one (stock zenohd, another proxy). Multicast scouting is off and endpoints are explicit, so a swarm never
discovers another by accident. Keys live under ``<prefix>/<run>/`` (``KeySpace``).

Callbacks run on Zenoh's threads holding the GIL, so they only copy bytes into a queue or a latest-value slot;
validation and math happen in the owning process's loop.

Zenoh's async runtime: a client session here runs all of Zenoh's tasks on one worker thread (``CLIENT_RUNTIME``)
unless ``ZENOH_RUNTIME`` is already set. Measured on this 2-core machine (ping-pong through a router, FIFO
handlers): 63-78 us of CPU and 0.2-0.3 ms per round trip against 130-160 us and 0.45-0.55 ms with Zenoh's default
pools, because a Python process's messages are serialised by the GIL anyway and every extra thread is a wake-up.
The router (the proxy) keeps the default pools: one stalled client must not stall the routing of everyone else.
A callback must therefore never block on Zenoh (no blocking put from inside a callback): with one worker the
callback holds the only thread that could unblock it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
CLIENT_RUNTIME = "(app: (worker_threads: 1), rx: (handover: app), acc: (handover: app), tx: (handover: app))"
"""ZENOH_RUNTIME for client sessions (zenoh-runtime's RON syntax): one worker thread for every Zenoh task."""


def _configure_runtime(router: bool) -> None:
    """Choose Zenoh's thread pools before the process's first session (the runtime is built once, from the env)."""
    if not router and not os.environ.get("ZENOH_RUNTIME"):
        os.environ["ZENOH_RUNTIME"] = CLIENT_RUNTIME
    elif router and os.environ.get("ZENOH_RUNTIME") == CLIENT_RUNTIME:
        del os.environ["ZENOH_RUNTIME"]  # our client default, inherited from a parent client (the launcher)


@dataclass(frozen=True)
class KeySpace:
    """Key expressions of one run."""

    prefix: str
    run: str

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.run}"

    def tx(self, node: int | str) -> str:
        return f"{self.root}/tx/{node}"

    def rx(self, target: int | str, source: int | str) -> str:
        return f"{self.root}/rx/{target}/{source}"

    def rx_clock(self, target: int | str) -> str:
        return f"{self.root}/rx/{target}/clock"

    def status(self, node: int | str) -> str:
        return f"{self.root}/status/{node}"

    def alive(self, name: int | str) -> str:
        return f"{self.root}/alive/{name}"

    @property
    def faults(self) -> str:
        return f"{self.root}/proxy/faults"

    @property
    def events(self) -> str:
        return f"{self.root}/proxy/events"

    @property
    def launcher(self) -> str:
        return f"{self.root}/launcher/status"

    @property
    def epoch(self) -> str:
        """The launcher's realtime epoch (queryable and publication; agents.runtime.await_epoch)."""
        return f"{self.root}/launcher/epoch"


def make_config(mode: str, endpoint: str, listen: bool) -> zenoh.Config:
    """A Zenoh config: ``mode`` 'router' listens on endpoint, 'client' connects to it; no multicast scouting."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    else:
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("listen/endpoints", "[]")
    return conf


class Inbox:
    """The samples of one FIFO subscription (``Bus.subscribe_fifo``)."""

    def __init__(self, subscriber: Any) -> None:
        self._subscriber = subscriber

    def get(self) -> tuple[str, bytes]:
        """The next (key, payload), blocking until one arrives.

        A Python signal handler still runs while this blocks, and an exception it raises ends the wait (that
        is how a loop blocked here is stopped: ``agents.runtime.StopFlag.interruptible``).
        """
        sample = self._subscriber.recv()
        return str(sample.key_expr), sample.payload.to_bytes()

    def poll(self) -> tuple[str, bytes] | None:
        """The next (key, payload) if one is waiting, else None."""
        sample = self._subscriber.try_recv()
        return None if sample is None else (str(sample.key_expr), sample.payload.to_bytes())


class Bus:
    """A Zenoh session with the few operations the processes use; a context manager."""

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, *, router: bool = False, connect_timeout_s: float = 10.0):
        self.endpoint = endpoint
        _configure_runtime(router)
        conf = make_config("router" if router else "client", endpoint, listen=router)
        deadline = time.monotonic() + connect_timeout_s
        while True:
            try:
                self.session = zenoh.open(conf)
                break
            except zenoh.ZError as exc:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"cannot reach the Zenoh router at {endpoint}: {exc}") from None
                time.sleep(0.1)
                conf = make_config("router" if router else "client", endpoint, listen=router)
        self._publishers: dict[tuple[str, bool], Any] = {}
        self._declared: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def put(self, key: str, payload: bytes, *, express: bool = True) -> None:
        """Publish bytes on key (publishers are declared once per key).

        ``express`` (the default) sends at once, one write per message; without it Zenoh may batch messages
        that are queued while the link is busy into one write (throughput under load).
        """
        publisher = self._publishers.get((key, express))
        if publisher is None:
            with self._lock:
                publisher = self._publishers.get((key, express))
                if publisher is None:
                    # block: never drop under load, or lockstep would lose determinism.
                    publisher = self.session.declare_publisher(
                        key, express=express, congestion_control=zenoh.CongestionControl.BLOCK
                    )
                    self._publishers[(key, express)] = publisher
        publisher.put(payload)

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> None:
        """Call ``callback(key, payload)`` for every sample on key_expr (on a Zenoh thread: keep it short)."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # a callback must never take Zenoh's thread down
                log.exception("subscriber callback failed on %s", sample.key_expr)

        self._declared.append(self.session.declare_subscriber(key_expr, on_sample))

    def subscribe_queue(self, key_expr: str, sink: queue.Queue | None = None) -> queue.Queue:  # type: ignore[type-arg]
        """Every sample on key_expr, in arrival order, as (key, payload) items of a queue."""
        target: queue.Queue = sink if sink is not None else queue.Queue()  # type: ignore[type-arg]
        self.subscribe(key_expr, lambda key, payload: target.put((key, payload)))
        return target

    def subscribe_fifo(self, key_expr: str, capacity: int = 256) -> Inbox:
        """Every sample on key_expr, in arrival order, read with ``Inbox.get`` by the owning loop.

        Zenoh's own FIFO channel: no Python callback runs on Zenoh's thread and no GIL hand-off per sample,
        which halves the per-message CPU against a callback feeding a queue (module docstring). When
        ``capacity`` samples are waiting, Zenoh holds further ones back (it does not drop them).
        """
        subscriber = self.session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity))
        self._declared.append(subscriber)
        return Inbox(subscriber)

    def token(self, key: str) -> None:
        """Declare a liveliness token (it disappears when this session closes or the process dies)."""
        self._declared.append(self.session.liveliness().declare_token(key))

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> None:
        """``callback(key, alive)`` for every liveliness change under key_expr, current tokens included."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback failed")

        self._declared.append(self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True))

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens currently alive under key_expr."""
        replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]

    def serve(self, key: str, handler: Callable[[bytes], bytes]) -> None:
        """Answer queries on key with ``handler(request_payload) -> reply_payload``."""

        def on_query(query: zenoh.Query) -> None:
            request = query.payload.to_bytes() if query.payload is not None else b""
            try:
                reply = handler(request)
            except Exception as exc:
                log.exception("query handler failed")
                reply = json.dumps({"ok": False, "error": f"internal error: {exc}"}).encode()
            query.reply(key, reply)

        self._declared.append(self.session.declare_queryable(key, on_query))

    def query(self, selector: str, payload: bytes = b"", timeout_s: float = 3.0) -> list[tuple[str, bytes]]:
        """Send a query; returns (key, payload) of every reply received within the timeout."""
        replies = self.session.get(selector, payload=payload, timeout=timeout_s)
        out = []
        for reply in replies:
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return out

    def close(self) -> None:
        """Undeclare everything and close the session (an open session can hang a process at exit)."""
        if self._closed:
            return
        self._closed = True
        for entity in reversed(self._declared):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        for publisher in self._publishers.values():
            with contextlib.suppress(Exception):
                publisher.undeclare()
        try:
            self.session.close()
        except Exception:
            log.debug("session close failed", exc_info=True)
