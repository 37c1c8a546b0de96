"""agents/bus.py against real Zenoh sessions on loopback: direct callbacks, and stopping a clock-driven process."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

from agents.bus import Bus
from tests.integration.swarm_helpers import ROOT, free_tcp_port


def _thread_name() -> str:
    return Path(f"/proc/self/task/{threading.get_native_id()}/comm").read_text().strip()


def test_callbacks_run_on_zenohs_own_thread_in_arrival_order() -> None:
    # On Zenoh's thread (named by its runtime pool: app-*, rx-*), not on the extra Python thread zenoh-python
    # uses by default, which would cost a thread wake-up per message (agents/bus.py).
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    received: list[tuple[str, int]] = []
    threads: set[str] = set()
    done = threading.Event()

    def on_sample(key: str, payload: bytes) -> None:
        threads.add(_thread_name())
        received.append((key, int(payload)))
        if len(received) == 300:
            done.set()

    with Bus(endpoint, router=True) as router, Bus(endpoint) as client:
        client.subscribe("t/cb/*", on_sample)
        time.sleep(0.5)  # the first samples after declaring can be lost (DESIGN section 10)
        for k in range(300):
            router.put(f"t/cb/{k % 3}", str(k).encode())
        assert done.wait(10.0), f"{len(received)} of 300 samples arrived"
    assert [value for _, value in received] == list(range(300))
    assert {key for key, _ in received} == {"t/cb/0", "t/cb/1", "t/cb/2"}
    assert threads and all(name.split("-")[0] in ("app", "rx", "net") for name in threads), threads


def test_a_clock_driven_process_waiting_for_its_clock_stops_on_sigterm_and_says_why() -> None:
    # What a lockstep follower does while it waits for a clock that never comes (the proxy is gone).
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from agents.bus import Bus
        from agents.runtime import ClockDriven, StopFlag
        stop = StopFlag().install()
        stop.in_setup = False
        with Bus({endpoint!r}, router=True) as bus:
            driver = ClockDriven(stop)
            bus.subscribe("t/never", driver.callback(lambda key, payload: print("a step", flush=True)))
            print("waiting", flush=True)
            print(f"stopped: {{driver.serve(lambda: None)}}", flush=True)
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
    assert "stopped: signal SIGTERM" in output and "a step" not in output


def test_a_one_thread_client_can_put_many_messages_from_inside_a_callback() -> None:
    # Its puts are only queued until the callback returns (the same thread writes the socket): with Zenoh's
    # default send queue the third express put would wait 5 s for room (agents/bus.py: make_config). In a
    # process of its own: Zenoh's runtime is built once per process, by its first session.
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    code = textwrap.dedent(f"""
        import sys, threading, time
        sys.path.insert(0, {str(ROOT)!r})
        from agents.bus import Bus
        done = threading.Event()
        with Bus({endpoint!r}) as client:
            def burst(_key, _payload):
                started = time.monotonic()
                for k in range(12):
                    client.put(f"t/burst/{{k}}", b"x" * 200)
                print(f"took {{time.monotonic() - started:.3f}}", flush=True)
                done.set()
            client.subscribe("t/go", burst)
            print("ready", flush=True)
            done.wait(20)
            time.sleep(0.5)
    """)
    got: list[bytes] = []
    arrived = threading.Event()

    def on_burst(_key: str, payload: bytes) -> None:
        got.append(payload)
        if len(got) == 12:
            arrived.set()

    with Bus(endpoint, router=True) as router:
        router.subscribe("t/burst/*", on_burst)
        process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                   text=True)
        try:
            assert process.stdout is not None
            assert process.stdout.readline().strip() == "ready"
            time.sleep(0.5)  # the first samples after declaring can be lost (DESIGN section 10)
            router.put("t/go", b"")
            took = process.stdout.readline().strip()
            assert arrived.wait(10.0), f"{len(got)} of 12 arrived"
            output, _ = process.communicate(timeout=10)
        finally:
            process.kill()
    assert took.startswith("took "), took + output
    assert float(took.split()[1]) < 1.0, f"12 puts inside a callback: {took} s"
