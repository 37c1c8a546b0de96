"""agents.run_clock.RunClock: over direct links the router's timestamps are the run's clock (times are arguments).

The run's true wall-clock t = 0 is T0; this host's monotonic clock reads wall - W. A host whose wall clock is
``error_s`` ahead converted the run's ISO t = 0 with it, so its epoch on its monotonic clock is ``error_s`` early,
and it reads wall - monotonic as W + error_s: the router's timestamps (the router's clock, true) come out on the
true run clock, and its own receipt times ``error_s`` ahead of it.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from agents.bus import Arrival
from agents.estimate import Estimate
from agents.realtime import CLOCK_OFFSET_BOUND_S, CLOCK_SAMPLES
from agents.run_clock import RunClock
from agents.scenario import BUILTIN_SCENARIO_DIR, load_scenario
from agents.wire import EstimateDecoder, WireError, encode_estimate

T0_WALL, W = 1.8e9, 1.79e9  # the run's t = 0 on the wall clock; wall - monotonic on this host
TRANSIT_S = 2e-4


def _clock(error_s: float, direct: bool = True) -> RunClock:
    clock = RunClock(direct)
    clock.start(T0_WALL - W - error_s, wall_minus_monotonic_s=W + error_s)
    return clock


def _arrival(run_s: float, wall_error_s: float = 0.0) -> Arrival:
    """A delivery the router stamped at true run time ``run_s``, received ``TRANSIT_S`` later by a host whose
    wall clock is ``wall_error_s`` ahead."""
    stamp_wall = T0_WALL + run_s
    return Arrival(stamp_wall + TRANSIT_S - W, 0.0, stamp_wall, stamp_wall + TRANSIT_S + wall_error_s)


@pytest.mark.parametrize("error_s", [1.0, -0.6])
def test_a_host_clock_off_is_measured_against_the_routers_timestamps_and_corrected(error_s: float) -> None:
    clock = _clock(error_s)
    for k in range(CLOCK_SAMPLES - 1):
        clock.before(_arrival(5.0 + 0.011 * k))
        clock.accepted(_arrival(5.0 + 0.011 * k), None)
        assert clock.correction() is None  # not before enough deliveries
    clock.before(_arrival(6.0))
    clock.accepted(_arrival(6.0), None)
    correction = clock.correction()
    # Tolerance: the least transit stays in the minimum (0.2 ms here).
    assert correction == pytest.approx(error_s + TRANSIT_S, abs=1e-6)
    assert clock.corrections == 1


def test_a_clock_within_the_bound_is_not_corrected() -> None:
    clock = _clock(0.1)
    for k in range(CLOCK_SAMPLES):
        clock.before(_arrival(5.0 + 0.011 * k))
        clock.accepted(_arrival(5.0 + 0.011 * k), None)
    assert clock.correction() is None and clock.corrections == 0


def test_through_the_proxy_its_forwarding_times_are_the_run_clock_not_the_routers() -> None:
    clock = _clock(0.0, direct=False)
    clock.before(_arrival(5.0))
    assert clock.latest_stamp() == math.inf  # the proxy bounds the stamps there
    for k in range(CLOCK_SAMPLES):
        clock.accepted(_arrival(5.0 + 0.011 * k), 5.0 + 0.011 * k - 3.0)  # a proxy 3 s behind this clock
    assert clock.correction() == pytest.approx(3.0 + TRANSIT_S, abs=1e-6)


def test_a_neighbour_stamp_beyond_the_routers_time_is_refused_as_clock_whatever_this_hosts_clock() -> None:
    scenario = load_scenario(BUILTIN_SCENARIO_DIR / "ex1.toml")
    n = scenario.leader_initial_state.shape[0]
    for own_error_s in (0.0, 1.0):  # this host's own clock error cancels out of the bound
        clock = _clock(own_error_s)
        decoder = EstimateDecoder(n)
        decoder.latest_stamp = clock.latest_stamp
        clock.before(_arrival(10.0))
        assert clock.latest_stamp() == pytest.approx(10.0 + CLOCK_OFFSET_BOUND_S, abs=1e-6)
        for sequence, (stamp_s, refused) in enumerate(((9.99, False), (10.0 + CLOCK_OFFSET_BOUND_S + 0.05, True))):
            message = Estimate(0, stamp_s, np.zeros(n), np.zeros((n, n)), np.zeros(n))
            payload = encode_estimate(message, 1, sequence + 1, -1)
            if refused:
                with pytest.raises(WireError) as excinfo:
                    decoder.decode(payload, 0)
                assert excinfo.value.reason == "clock"
            else:
                assert decoder.decode(payload, 0).estimate.stamp_s == stamp_s


def test_a_host_wall_clock_off_is_corrected_for_the_order_of_its_messages() -> None:
    # Its incarnations and sequences are on the wall clock (RealtimeOrder): 3 s ahead, its receivers would
    # refuse them for good. Measured against the router's timestamps, in either routing (here: the proxy's).
    clock = _clock(3.0, direct=False)
    for k in range(CLOCK_SAMPLES):
        assert clock.wall_correction() is None
        clock.accepted(_arrival(5.0 + 0.011 * k, 3.0), None)
    assert clock.wall_correction() == pytest.approx(3.0 + TRANSIT_S, abs=1e-6)
    assert clock.wall_s() - time.time() == pytest.approx(-3.0 - TRANSIT_S, abs=0.05)  # 50 ms: this test's run
    for k in range(CLOCK_SAMPLES):  # measured again on the corrected clock: nothing more to correct
        clock.accepted(_arrival(7.0 + 0.011 * k, 3.0), None)
    assert clock.wall_correction() is None and clock.wall_error_s == pytest.approx(3.0 + TRANSIT_S, abs=1e-6)


def test_after_its_correction_the_routers_times_stay_the_run_clocks_and_nothing_more_is_corrected() -> None:
    # The router's timestamps are converted with the t = 0 as it was converted (its error cancels the wall's);
    # converted with the corrected one they would be 1 s early: the leader refused, the clock corrected back.
    clock = _clock(1.0)
    for k in range(CLOCK_SAMPLES):
        clock.before(_arrival(5.0 + 0.011 * k))
        clock.accepted(_arrival(5.0 + 0.011 * k), None)
    shift = clock.correction()
    assert shift == pytest.approx(1.0 + TRANSIT_S, abs=1e-6)
    clock.rebase(T0_WALL - W - 1.0 + shift)
    clock.before(_arrival(7.0))
    assert clock.latest_stamp() == pytest.approx(7.0 + CLOCK_OFFSET_BOUND_S, abs=1e-6)
    for k in range(CLOCK_SAMPLES):
        clock.before(_arrival(7.0 + 0.011 * k))
        clock.accepted(_arrival(7.0 + 0.011 * k), None)
    assert clock.correction() is None and clock.corrections == 1
