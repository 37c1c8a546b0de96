"""Meaning, not just types: well-formed messages with absurd values are refused and counted, and no NaN reaches
the MPC (agents/bounds.py, the observer's finiteness guard)."""

from __future__ import annotations

import numpy as np
import pytest

from agents import wire
from agents.bounds import INCARNATION_HORIZON, Plausibility, estimate_decoder
from agents.errors import WireError
from agents.estimate import Estimate
from agents.follower_core import FollowerCore
from agents.observer import NeighbourEstimate
from agents.runtime import incarnation
from agents.scenario import Scenario
from sim.world.reference import ClosedLoop


def _bytes(scenario: Scenario, inc: int, seq: int, *, xi: float = 0.1, s_hat: float = 0.1, d: float = 0.1) -> bytes:
    n = scenario.leader_initial_state.shape[0]
    estimate = Estimate(2, 0.5, np.full(n, xi), np.full((n, n), s_hat), np.full(n, d))
    return wire.encode_estimate(estimate, inc, seq, -1)


@pytest.mark.parametrize("field", ["xi", "s_hat", "d"])
def test_a_finite_but_absurd_estimate_is_refused_as_out_of_range(ex2: Scenario, field: str) -> None:
    # S = 1e300 passed every type check and drove followers 2 and 3 to NaN and death (a forged tx/1).
    decoder = estimate_decoder(Plausibility(ex2, 60.0), 60.0, 0.02)
    with pytest.raises(WireError) as raised:
        decoder.decode(_bytes(ex2, incarnation(), 1, **{field: 1e300}), 2)
    assert raised.value.reason == "range"
    # ... and it did not advance the remembered order: the genuine message with the same numbers is accepted.
    assert decoder.decode(_bytes(ex2, incarnation(), 1), 2).sequence == 1


def test_a_forged_incarnation_or_sequence_cannot_make_genuine_messages_stale(ex2: Scenario) -> None:
    # inc = 2^64 - 1 made 1,012 later genuine estimates "stale", even after the sender restarted.
    decoder = estimate_decoder(Plausibility(ex2, 60.0), 60.0, 0.02)
    now = incarnation()
    for forged_inc, forged_seq in ((2**64 - 1, 1), (now + 2 * INCARNATION_HORIZON, 1), (now, 2**62)):
        with pytest.raises(WireError) as raised:
            decoder.decode(_bytes(ex2, forged_inc, forged_seq), 2)
        assert raised.value.reason == "range"
    assert decoder.decode(_bytes(ex2, now, 5), 2).sequence == 5


def test_an_absurd_edge_weight_is_refused(ex2: Scenario) -> None:
    bounds = Plausibility(ex2, 60.0)
    decoder = estimate_decoder(bounds, 60.0, 0.02)
    for weight, reason in ((1e300, "range"), (0.0, "weight")):
        delivery = wire.encode_delivery("2-3", weight, 0.5, _bytes(ex2, incarnation(), 1))
        with pytest.raises(WireError) as raised:
            wire.decode_delivery(delivery, decoder, 2, 3, bounds.weight_bound)
        assert raised.value.reason == reason


@pytest.mark.parametrize("example", ["ex1", "ex2"])
def test_every_genuine_estimate_of_a_whole_run_is_plausible(example: str, request: pytest.FixtureRequest) -> None:
    # The bounds must never refuse what the paper's examples send, from the zero start to the end (a refusal
    # would break lockstep = reference). Example 2's leader moves at 3 m/s: its state grows with the run.
    scenario: Scenario = request.getfixturevalue(example)
    bounds = Plausibility(scenario, scenario.timing.duration_s)
    loop = ClosedLoop(scenario, seed=1, closed_loop=False)  # the observers alone: the estimates are what matter
    loop.start()
    largest, ticks = 0.0, round(scenario.timing.duration_s / scenario.timing.observer_step_s)
    for _ in range(ticks):
        loop.step()
        for follower in loop.followers:
            estimate = follower.own_estimate(loop.t_s)
            assert bounds.why_implausible(estimate) is None, (follower.id, loop.t_s)
            largest = max(largest, float(np.max(np.abs(estimate.leader_state_estimate))))
    assert loop.t_s == pytest.approx(scenario.timing.duration_s)
    assert largest < bounds.state_bound / 100  # far inside: the bound leaves two orders of magnitude


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_an_observer_step_that_would_not_be_finite_keeps_the_estimates(ex2: Scenario) -> None:
    core = FollowerCore(ex2, 1)
    before = core.observer
    n = core.state_dim
    poisoned = NeighbourEstimate(float("inf"), np.ones(n), np.ones((n, n)), np.ones(n))
    core.step_observer([poisoned])
    assert core.observer is before and core.observer_guards == 1
    core.step_observer([NeighbourEstimate(1.0, np.ones(n), np.eye(n), np.ones(n))])
    assert core.observer is not before and core.observer.is_finite() and core.observer_guards == 1
