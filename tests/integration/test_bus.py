"""agents/bus.py against real Zenoh sessions on loopback: the FIFO inbox and stopping a loop blocked on it."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

from agents.bus import Bus
from tests.integration.swarm_helpers import ROOT, free_tcp_port


def test_fifo_inbox_keeps_arrival_order_and_polls_without_blocking() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with Bus(endpoint, router=True) as router, Bus(endpoint) as client:
        inbox = router.subscribe_fifo("t/fifo/*", capacity=512)
        time.sleep(0.5)  # the first samples after declaring can be lost (DESIGN section 10)
        assert inbox.poll() is None
        for k in range(300):
            client.put(f"t/fifo/{k % 3}", str(k).encode())
        received = [inbox.get() for _ in range(300)]
    assert [int(payload) for _, payload in received] == list(range(300))
    assert {key for key, _ in received} == {"t/fifo/0", "t/fifo/1", "t/fifo/2"}


def test_a_loop_blocked_on_the_inbox_stops_on_sigterm_and_says_why() -> None:
    # What a lockstep follower does while it waits for a clock that never comes (the proxy is gone).
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from agents.bus import Bus
        from agents.runtime import StopFlag, StopRequested
        stop = StopFlag().install()
        stop.in_setup = False
        with Bus({endpoint!r}, router=True) as bus:
            inbox = bus.subscribe_fifo("t/never")
            print("waiting", flush=True)
            try:
                with stop.interruptible():
                    inbox.get()
                print("got a sample", flush=True)
            except StopRequested as exc:
                print(f"stopped: {{exc}}", flush=True)
    """)
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    try:
        assert process.stdout is not None
        assert process.stdout.readline().strip() == "waiting"
        time.sleep(0.5)
        sent = time.monotonic()
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=10)
        assert time.monotonic() - sent < 5.0
    finally:
        process.kill()
    assert process.returncode == 0, output
    assert "stopped: signal SIGTERM" in output
