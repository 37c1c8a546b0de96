"""The follower's state at the MPC instant, from a measured sample and when it was taken (pure math).

A vehicle's state is measured at its own instants: through MAVLink the newest LOCAL_POSITION_NED is up to one
telemetry period old (33 ms at PX4's 30 Hz) when the follower decides for t_k. The link measures (the sample and
the instant it was taken, on this host's monotonic clock: ``bridge.sample_time.SampleClock``); the follower
predicts, with its own model (the MPC's ``highest_derivative``) under the command the link says it is streaming.
Why the velocity is moved too, and the figures: docs/architecture.md, "Time".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

MAX_PREDICTION_S = 0.5
"""A sample further than this from the instant is not the state there (the held-input extrapolation's error
grows with dt^2): the follower then has no state and holds its last command. 15 telemetry periods of PX4."""


@dataclass(frozen=True)
class TimedState:
    """What a vehicle link measured: x_i (r*n,) in the paper's frame, and when."""

    state: np.ndarray
    taken_s: float | None
    """This host's monotonic time the sample was taken; None: it is the state at the instant asked for (a plant
    advanced there by ``tick``, a lockstep vehicle stamped with the tick, or alignment switched off)."""
    input_held: np.ndarray | None = None
    """The paper-frame u the link is streaming to the vehicle (None: a neutral setpoint, or nothing)."""


def state_at(state: np.ndarray, sample_s: float, at_s: float, acceleration: np.ndarray | None = None,
             order: int = 2) -> np.ndarray:
    """x_i at ``at_s`` from a sample of x_i = [position; velocity] taken at ``sample_s`` (eq. 1 with r = 2).

    With ``acceleration`` (the model's x_i'' under the held input, constant over the move: exact for Example 2's
    UAV, whose acceleration depends on the input only) position += v dt + a dt^2 / 2 and velocity += a dt;
    without it the velocity is held, off by |a| dt (~1e-2 m/s at 0.3 m/s^2 and 33 ms). Works backwards too (a
    sample newer than the instant).
    """
    if order != 2:
        raise ValueError(f"only states [position; velocity] (order 2) can be moved in time, got order {order}")
    n = state.shape[0] // 2
    dt = at_s - sample_s
    moved = np.array(state, dtype=float, copy=True)
    moved[:n] += moved[n:] * dt
    if acceleration is not None:
        moved[:n] += 0.5 * acceleration * dt * dt
        moved[n:] += acceleration * dt
    return moved


def predicted_state(
    sample: TimedState,
    at_s: float | None,
    acceleration: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
    *,
    order: int = 2,
    max_prediction_s: float = MAX_PREDICTION_S,
) -> np.ndarray | None:
    """x_i at ``at_s`` (this host's monotonic time), or None if the sample is more than ``max_prediction_s``
    away from it. An untimed sample, or no instant, is taken as it is. ``acceleration(x, u)``: the follower
    model's x_i'' (None, or no input held: the velocity is held)."""
    if sample.taken_s is None or at_s is None:
        return np.array(sample.state, dtype=float, copy=True)
    if abs(at_s - sample.taken_s) > max_prediction_s:
        return None
    accel = None
    if acceleration is not None and sample.input_held is not None:
        accel = np.asarray(acceleration(sample.state, sample.input_held), dtype=float)
    return state_at(sample.state, sample.taken_s, at_s, accel, order)


__all__ = ["MAX_PREDICTION_S", "TimedState", "predicted_state", "state_at"]
