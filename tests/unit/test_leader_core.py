"""The virtual leader (eq. 2) and its trajectory at any time, the truth the recorder and the insider checks use."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.leader_core import CHECKPOINT_TICKS, LeaderTrajectory, VirtualLeader
from agents.observer import expm
from agents.scenario import load_scenario

EX2 = load_scenario(Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "ex2.toml")
H = EX2.timing.observer_step_s


def _recursion(ticks: int) -> list[np.ndarray]:
    leader = VirtualLeader(EX2.leader_dynamics_matrix, EX2.leader_initial_state, H)
    states = [leader.state]
    for _ in range(ticks):
        leader.advance()
        states.append(leader.state)
    return states


def test_on_the_grid_it_is_the_leader_process_own_recursion_in_any_order_of_queries() -> None:
    # What the leader publishes at tick k, to the bit, whether asked forward, back across checkpoints, or again.
    ticks = 3 * CHECKPOINT_TICKS + 17
    states = _recursion(ticks)
    trajectory = LeaderTrajectory.of(EX2)
    rng = np.random.default_rng(5)
    order = [ticks, 0, CHECKPOINT_TICKS - 1, CHECKPOINT_TICKS, 2 * CHECKPOINT_TICKS + 3, 5,
             *rng.integers(0, ticks + 1, 40)]
    for tick in order:
        np.testing.assert_array_equal(trajectory.at(int(tick) * H), states[int(tick)])
    assert len(trajectory._checkpoints) == ticks // CHECKPOINT_TICKS + 1  # bounded: one state per checkpoint


def test_between_ticks_it_is_the_flow_from_the_nearest_tick_and_before_zero_the_start() -> None:
    # exp(S_0 t) xi_0(0) directly: the recursion's rounding over 1234 products is ~1e-13 of |xi_0| ~ 10, so 1e-9.
    for t_s in (0.013, 1234.5 * H, 24.6789):
        np.testing.assert_allclose(LeaderTrajectory.of(EX2).at(t_s), expm(EX2.leader_dynamics_matrix * t_s)
                                   @ EX2.leader_initial_state, rtol=0.0, atol=1e-9)
    np.testing.assert_array_equal(LeaderTrajectory.of(EX2).at(-3.0), EX2.leader_initial_state)


def test_the_largest_entry_is_the_grids() -> None:
    ticks = 2 * CHECKPOINT_TICKS
    assert LeaderTrajectory.of(EX2).largest_entry(ticks * H) == max(float(np.max(np.abs(s))) for s in _recursion(ticks))
