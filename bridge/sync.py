"""The link's one lock: the I/O thread changes the link's state under it and notifies; callers wait on it.

One lock for everything the I/O thread learns (heartbeat, telemetry, acks, parameters) keeps every predicate a
waiter evaluates consistent. Lock order with the transport's send lock: send lock first, then this one.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

_MAX_WAIT_S = 0.1  # re-check the stop flag at least this often


class LinkSync:
    """The shared lock, its condition variable and the stop flag of one link."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)
        self.stop = threading.Event()

    def wait_until(self, predicate: Callable[[], bool], deadline: float) -> bool:
        """Wait (predicate evaluated under the lock) until it holds or the monotonic deadline passes.

        False at the deadline, or at once when the link is stopping."""
        with self.cond:
            while True:
                if predicate():
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0.0 or self.stop.is_set():
                    return False
                self.cond.wait(min(remaining, _MAX_WAIT_S))

    def pause(self, duration_s: float) -> None:
        """Sleep ``duration_s`` or until the link stops."""
        self.stop.wait(max(0.0, duration_s))


class Workers:
    """Named background threads (re-engage, hold): mode changes that wait for answers off the caller's thread."""

    def __init__(self, lock: threading.Lock) -> None:
        self._lock = lock
        self._threads: dict[str, threading.Thread] = {}

    def running(self, name: str) -> bool:
        """True while the worker ``name`` runs (lock held or not: a dict read)."""
        thread = self._threads.get(name)
        return thread is not None and thread.is_alive()

    def start(self, name: str, target: Callable[[], None]) -> None:
        """Run ``target`` on a new daemon thread named after ``name`` (lock not held)."""
        thread = threading.Thread(target=target, name=f"mavlink-{name}", daemon=True)
        with self._lock:
            self._threads[name] = thread
        thread.start()

    def join(self, timeout_s: float) -> None:
        """Wait for every worker but the calling thread (a worker may close the link)."""
        with self._lock:
            threads = list(self._threads.values())
        for thread in threads:
            if thread is not threading.current_thread():
                thread.join(timeout=timeout_s)

