"""agents.runtime.ClockDriven: a lockstep participant stepping on Zenoh's thread, with no Zenoh (plain threads)."""

from __future__ import annotations

import threading
import time

import pytest

from agents.runtime import ClockDriven, StopFlag


def test_serve_announces_until_joined_then_waits_and_returns_the_stop_reason() -> None:
    stop = StopFlag()
    driver = ClockDriven(stop)
    announced: list[float] = []

    def announce() -> None:
        announced.append(time.monotonic())
        if len(announced) == 3:
            driver.joined.set()  # the first clock came
            threading.Timer(0.3, stop.set, args=("end of run",)).start()

    assert driver.serve(announce, announce_every_s=0.05) == "end of run"
    assert len(announced) == 3  # no announcement once joined


def test_a_step_in_flight_finishes_before_serve_returns_and_none_runs_after() -> None:
    # The caller closes the vehicle link as soon as serve returns: no step may still be using it.
    stop = StopFlag()
    driver = ClockDriven(stop)
    driver.joined.set()
    events: list[str] = []

    def step(_key: str, _payload: bytes) -> None:
        events.append("step started")
        stop.set("signal SIGTERM")  # the stop comes while the step runs
        time.sleep(0.3)
        events.append("step finished")

    on_sample = driver.callback(step)
    threading.Thread(target=on_sample, args=("k", b"")).start()
    reason = driver.serve(lambda: None)
    events.append("serve returned")
    on_sample("k", b"")  # a clock after the shutdown: not stepped
    assert reason == "signal SIGTERM"
    assert events == ["step started", "step finished", "serve returned"]


def test_a_step_that_raises_stops_the_process_and_serve_raises_it() -> None:
    stop = StopFlag()
    driver = ClockDriven(stop)
    driver.joined.set()

    def step(_key: str, _payload: bytes) -> None:
        raise RuntimeError("vehicle link lost")

    threading.Timer(0.1, driver.callback(step), args=("k", b"")).start()
    with pytest.raises(RuntimeError, match="vehicle link lost"):
        driver.serve(lambda: None)
    assert stop.stopped and "vehicle link lost" in stop.reason
