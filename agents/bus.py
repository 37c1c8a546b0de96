"""The message bus: the only module of agents/ that imports zenoh.

Roles: the proxy opens the session in router mode (the embedded default: it listens on a loopback endpoint,
nothing to install); every other process opens a client session connected to that router or to an external
one (stock zenohd, another proxy). Multicast scouting is off and endpoints are explicit, so a swarm never
discovers another by accident. Keys live under ``<prefix>/<run>/`` (``KeySpace``).

Callbacks run directly on Zenoh's network thread (``direct``), not on the extra Python thread zenoh-python
gives callbacks by default: one thread wake-up less per message, and a wake-up costs 0.1-0.4 ms of CPU on this
VM. Measured over a lockstep Example 2 run: a follower's context switches per tick 3.5 -> 1.25. A callback holds
that thread while it runs: it must be short (realtime: copy into a latest-value slot) or be the whole of what
the process does at that moment (a lockstep tick, ``agents.runtime.ClockDriven``).

Zenoh's async runtime: a client session here runs all of Zenoh's tasks on one worker thread (``CLIENT_RUNTIME``)
unless ``ZENOH_RUNTIME`` is already set. Measured on this 2-core machine (ping-pong through a router, FIFO
handlers): 63-78 us of CPU and 0.2-0.3 ms per round trip against 130-160 us and 0.45-0.55 ms with Zenoh's default
pools, because a Python process's messages are serialised by the GIL anyway and every extra thread is a wake-up.
The proxy keeps the default pools, as the router and as a client of an external one: one stalled client must
not stall the routing of everyone else, and it sends many messages from its callbacks. In a one-thread session
a callback must never wait on Zenoh (no query, no put that waits for room in a full queue): it holds the only
thread that could unblock it. Its puts are only queued until it returns, so such sessions get a deeper send
queue (``make_config``): a lockstep tick puts two or three messages.

Sample times (docs/multihost.md): a Zenoh router stamps every sample that reaches it without a timestamp with its
hybrid logical clock (client sessions do not stamp theirs; router sessions stamp their own puts), so what a
client receives carries the time at which the router took it in (direct links) or the proxy, the router, sent it
(proxied links), on the router's clock. ``subscribe_timed`` hands that up, made into an age on the receiver's
monotonic clock against the stamping clock's time (``StampClocks``), so that no other host's clock enters it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import zenoh

from agents.errors import RouterUnreachable

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
CLIENT_RUNTIME = "(app: (worker_threads: 1), rx: (handover: app), acc: (handover: app), tx: (handover: app))"
"""ZENOH_RUNTIME for client sessions (zenoh-runtime's RON syntax): one worker thread for every Zenoh task."""


def _configure_runtime(single_thread: bool) -> None:
    """Choose Zenoh's thread pools before the process's first session (the runtime is built once, from the env)."""
    if single_thread and not os.environ.get("ZENOH_RUNTIME"):
        os.environ["ZENOH_RUNTIME"] = CLIENT_RUNTIME
    elif not single_thread and os.environ.get("ZENOH_RUNTIME") == CLIENT_RUNTIME:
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


def direct(callback: Callable[[Any], None]) -> Any:
    """A zenoh-python callback handler that runs on Zenoh's own thread (module docstring).

    zenoh-python marks ``indirect=False`` unstable; should a release drop it, this falls back to its default
    (the callback on a Python thread of zenoh-python's), which is slower but the same behaviour.
    """
    try:
        return zenoh.handlers.Callback(callback, indirect=False)
    except TypeError:
        return callback


CONFIG_ENV = "SWARM_ZENOH_CONFIG"
"""A Zenoh JSON5 config file every session of the process starts from (credentials for a router that
authenticates, TLS): the swarm's own settings (mode, endpoints, scouting) are applied over it."""


def role_environment(roles: str | Sequence[str], environ: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a process of ``roles`` (most specific first, e.g. ``("node3", "agent")``): the first
    ``SWARM_ZENOH_CONFIG_<ROLE>`` set becomes its ``SWARM_ZENOH_CONFIG`` (how `swarm up` gives each child its
    own credentials: per node, else per role; `swarm acl` writes both kinds)."""
    env = dict(os.environ if environ is None else environ)
    for role in (roles,) if isinstance(roles, str) else roles:
        specific = env.get(f"{CONFIG_ENV}_{role.upper()}")
        if specific:
            env[CONFIG_ENV] = specific
            break
    return env


SINGLE_THREAD_TX_QUEUE = 16
"""Batches in a one-thread session's data queue (Zenoh's default is 2; its maximum 16)."""


ROUTER_LIMITS: dict[str, int] = {
    "transport/unicast/accept_timeout": 10000,
    "transport/unicast/accept_pending": 10000,
    "transport/unicast/max_links": 1,
}
"""A router's bounds on connections that never finish their handshake. With Zenoh's default of 100 pending at
most, 2000 TCP connections held open (no login needed) kept every new session out, `swarm status` and restarted
followers included. With 10000, measured here with 2000 held and those the router closes opened again: 30 of 30
sessions got in within 3 s with Zenoh's 10 s handshake timeout (kept, explicit), 27 of 30 with 2 s (each
timeout's burst of 2000 reconnections overflows the kernel's accept backlog and delays a genuine SYN by 1-3 s).
A local run's router is not reachable by TCP at all (``sim.cli.rundir``)."""


def make_config(mode: str, endpoint: str, listen: bool, single_thread: bool = False,
                config_file: str | os.PathLike[str] | None = None) -> zenoh.Config:
    """A Zenoh config: ``mode`` 'router' listens on endpoint, 'client' connects to it; no multicast scouting.

    It starts from ``config_file`` if given, else from the file named by ``SWARM_ZENOH_CONFIG`` if set (e.g.
    ``transport/auth/usrpwd`` credentials, or a router's logins and access control: the file `swarm up` writes
    for its embedded router, or ``deploy/zenoh/router-acl.json5``).

    ``single_thread``: the session's callbacks run on the only thread that also writes its sockets, so a put
    made inside a callback can only be queued until the callback returns. Every express put takes a batch of
    the queue, and with Zenoh's 2 batches the third put of one callback would wait for room that cannot come
    until Zenoh gives up on it (5 s, ``congestion_control/block/wait_before_close``).
    """
    path = os.fspath(config_file) if config_file is not None else os.environ.get(CONFIG_ENV)
    if path:
        try:
            conf = zenoh.Config.from_file(path)
        except Exception as exc:
            where = path if config_file is not None else f"{CONFIG_ENV}={path}"
            raise RouterUnreachable(f"{where}: not a usable Zenoh config: {exc}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if single_thread:
        conf.insert_json5("transport/link/tx/queue/size/data", str(SINGLE_THREAD_TX_QUEUE))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode == "router":
        # Zenoh's default, made explicit: a config file must not turn off the stamps the ages are measured by.
        conf.insert_json5("timestamping/enabled", "true")
        for key, value in ROUTER_LIMITS.items():
            conf.insert_json5(key, json.dumps(value))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    else:
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("listen/endpoints", "[]")
    return conf


STAMP_WINDOW_S = 10.0
"""How long a minimum of ``StampClocks`` lasts: long enough to see some undelayed samples, short enough that
two hosts' clocks (tens of ppm apart without synchronisation) drift by well under a millisecond meanwhile."""


@dataclass
class StampClocks:
    """How far this host's wall clock is ahead of each clock that stamps samples (one per Zenoh timestamp id: in
    practice the router's), estimated one way, from samples alone: pure, times are arguments.

    ``lag = received_wall_s - stamp_s`` is that offset plus the sample's transit; its minimum over recent samples
    is the offset plus the least transit. ``age_s`` subtracts it, so it is the time since the stamp as the
    stamping clock counts it, short of the least transit (a fraction of a millisecond on a LAN): it never counts
    the receiver's own clock error, and never exceeds the true age by more than the minimum's staleness.
    Two windows of ``window_s`` (the current and the last) bound how long an old minimum stays after a clock
    step or drift.
    """

    window_s: float = STAMP_WINDOW_S
    _windows: dict[bytes, list[float]] = field(default_factory=dict)
    """Per stamping clock: [start of the current window (wall s), its minimum lag, the last window's]."""

    def age_s(self, clock_id: bytes, stamp_s: float, received_wall_s: float) -> float:
        """The sample's age at receipt (s, >= 0) on the clock that stamped it; updates that clock's minimum."""
        lag = received_wall_s - stamp_s
        window = self._windows.get(clock_id)
        if window is None:
            window = self._windows[clock_id] = [received_wall_s, lag, math.inf]
        elif not 0.0 <= received_wall_s - window[0] < self.window_s:  # (a clock step back starts one too)
            window[:] = [received_wall_s, lag, window[1]]
        elif lag < window[1]:
            window[1] = lag
        return max(0.0, lag - min(window[1], window[2]))


@dataclass(frozen=True)
class Arrival:
    """When a sample arrived, for ``subscribe_timed``'s callbacks."""

    monotonic_s: float
    """This host's monotonic clock at receipt."""
    stamp_age_s: float | None
    """How old the sample's Zenoh timestamp was at receipt, on the stamping clock (``StampClocks``); None if the
    sample had no timestamp (a router with ``timestamping`` off)."""
    stamp_wall_s: float | None = None
    """The Zenoh timestamp itself: the stamping clock's wall time (s since 1970; the router's clock)."""
    received_wall_s: float | None = None
    """This host's wall clock at receipt."""

    @property
    def stamped_monotonic_s(self) -> float | None:
        """The instant of the sample's timestamp on this host's monotonic clock (None without one)."""
        return None if self.stamp_age_s is None else self.monotonic_s - self.stamp_age_s


class BusPort(Protocol):
    """What the leader and the follower processes use of a session (``Bus`` is it; the unit tests drive the
    processes through fakes of it)."""

    endpoint: str

    def put(self, key: str, payload: bytes, *, express: bool = True) -> None:
        """Publish ``payload`` on ``key``."""

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> None:
        """Every sample on ``key_expr``: ``callback(key, payload)`` on Zenoh's thread."""

    def subscribe_timed(self, key_expr: str, callback: Callable[[str, bytes, Arrival], None]) -> None:
        """Like ``subscribe``, with each sample's ``Arrival``."""

    def token(self, key: str) -> None:
        """Declare a liveliness token for as long as the session lives."""

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> None:
        """``callback(key, alive)`` as tokens under ``key_expr`` appear and go."""

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The tokens under ``key_expr`` now, as the router knows them."""

    def query(self, selector: str, payload: bytes = b"", timeout_s: float = 3.0) -> list[tuple[str, bytes]]:
        """Ask the queryables on ``selector``; their (key, payload) replies."""


class Bus:
    """A Zenoh session with the few operations the processes use; a context manager. Implements ``BusPort``."""

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, *, router: bool = False, connect_timeout_s: float = 10.0,
                 single_thread: bool | None = None, config_file: str | os.PathLike[str] | None = None):
        """``router``: open the session in router mode, listening on ``endpoint``; else a client connecting there.
        ``single_thread`` (default: clients) runs Zenoh on one thread (``CLIENT_RUNTIME``, module docstring); the
        proxy asks for Zenoh's pools even as a client, because it sends many messages from its callbacks.
        ``config_file``: the Zenoh config (credentials) to start from instead of ``SWARM_ZENOH_CONFIG``'s."""
        self.endpoint = endpoint
        single_thread = not router if single_thread is None else single_thread
        _configure_runtime(single_thread)
        conf = make_config("router" if router else "client", endpoint, listen=router, single_thread=single_thread,
                           config_file=config_file)
        deadline = time.monotonic() + connect_timeout_s
        while True:
            try:
                self.session = zenoh.open(conf)
                break
            except zenoh.ZError as exc:
                if time.monotonic() > deadline:
                    login = os.fspath(config_file) if config_file is not None else os.environ.get(CONFIG_ENV)
                    source = "" if config_file is not None else f"{CONFIG_ENV}="
                    hint = (f" (a router that requires a login also refuses wrong credentials: see {source}"
                            f"{login})" if login else " (a router that requires a login needs credentials in "
                            f"{CONFIG_ENV}; `swarm up` writes them under its output directory)")
                    # Zenoh's message ends with the Rust source location: of no use to an operator.
                    detail = str(exc).split("  at /")[0].split(" at /")[0].strip()
                    raise RouterUnreachable(f"cannot reach the Zenoh router at {endpoint}: {detail}{hint}") from None
                time.sleep(0.1)
                conf = make_config("router" if router else "client", endpoint, listen=router,
                                   single_thread=single_thread, config_file=config_file)
        self._publishers: dict[tuple[str, bool], Any] = {}
        self._declared: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False
        self._stamp_clocks = StampClocks()
        """Offsets to the clocks that stamp what this session receives (``subscribe_timed``)."""
        self._stamp_lock = threading.Lock()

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
        """Call ``callback(key, payload)`` for every sample on key_expr, in arrival order, on Zenoh's thread."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # a callback must never take Zenoh's thread down
                log.exception("subscriber callback failed on %s", sample.key_expr)

        self._declared.append(self.session.declare_subscriber(key_expr, direct(on_sample)))

    def subscribe_timed(self, key_expr: str, callback: Callable[[str, bytes, Arrival], None]) -> None:
        """Like ``subscribe``, with each sample's ``Arrival``: its Zenoh timestamp (the router's, module docstring)
        as an age against the clock that made it, and this host's monotonic time of receipt."""
        clocks, lock = self._stamp_clocks, self._stamp_lock

        def on_sample(sample: zenoh.Sample) -> None:
            received_wall_s, received_s = time.time(), time.monotonic()
            try:
                stamp = sample.timestamp
                if stamp is None:
                    age_s = stamp_s = None
                else:
                    stamp_s = stamp.get_time_as_ntp64().as_secs_f64()
                    with lock:  # a router session's callbacks may run on several of Zenoh's threads
                        age_s = clocks.age_s(bytes(stamp.get_id()), stamp_s, received_wall_s)
                arrival = Arrival(received_s, age_s, stamp_s, received_wall_s)
                callback(str(sample.key_expr), sample.payload.to_bytes(), arrival)
            except Exception:  # a callback must never take Zenoh's thread down
                log.exception("subscriber callback failed on %s", sample.key_expr)

        self._declared.append(self.session.declare_subscriber(key_expr, direct(on_sample)))

    def subscribe_queue(self, key_expr: str, sink: queue.Queue | None = None) -> queue.Queue:  # type: ignore[type-arg]
        """Every sample on key_expr, in arrival order, as (key, payload) items of a queue."""
        target: queue.Queue = sink if sink is not None else queue.Queue()  # type: ignore[type-arg]
        self.subscribe(key_expr, lambda key, payload: target.put((key, payload)))
        return target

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

        self._declared.append(self.session.liveliness().declare_subscriber(key_expr, direct(on_sample), history=True))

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

        self._declared.append(self.session.declare_queryable(key, direct(on_query)))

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
