"""When a telemetry sample was taken, on this host's clock (the follower moves it to its MPC instant).

An autopilot stamps LOCAL_POSITION_NED with its own clock (``time_boot_ms``, the estimate's time). PX4 sends it
at 30 Hz on an onboard link, so the newest sample is up to 33 ms old when a follower measures x_i(t_k); at
Example 2's speeds (~1.8 m/s) that is up to 6 cm. Worse, the MPC steers the sample onto the reference, so the
vehicle runs ahead by |v| x the age, and the log (which records the sample) does not show it. With delta = 0.2 s
= 6 telemetry periods the age at each MPC instant is fixed per vehicle and run. Measured (Example 2, realtime,
true state rebuilt from the follower's .tlog at the printed t = 0, ``bench/realtime_truth.py``): true formation
error 2.8-3.3e-2 for one follower with the sample as it is, 2.4e-3 with it moved to the instant; for five,
7.9e-3 to 3.9e-2 before, 1.9-2.5e-3 after. The velocity must move too (with the follower's model under the held
input): moving only the position left five followers at 2.8e-3 to 2.0e-2 (docs/architecture.md, "Time").

This module is pure: no I/O, no clock reads. ``SampleClock`` maps the vehicle's stamps to this host's monotonic
clock; ``agents.state_prediction`` moves a sample to the instant the MPC decides for, with the follower's model.
"""

from __future__ import annotations

import collections
import math

OFFSET_WINDOW = 150
"""Samples the clock offset is the minimum over (5 s of LOCAL_POSITION_NED at 30 Hz): long enough that one
sample with little delay is in it, short enough to follow the drift between the two clocks (~10-100 ppm)."""


class SampleClock:
    """The vehicle's stamps on this host's monotonic clock, from the samples' arrival times.

    offset = min over recent samples of (arrival - stamp): the sample that waited least (in the vehicle's send
    queue, on the wire, in our reader thread) says best how the two clocks relate. What remains is the least
    transport delay (~0.1 ms on loopback, ~0.5 ms for a message over a 921600-baud UART), so a sample is taken
    to be that much younger than it is: the state is then moved slightly too little, never too far. A stamp
    that goes backwards (the autopilot rebooted, or another vehicle answers) starts the window again.
    """

    def __init__(self, window: int = OFFSET_WINDOW) -> None:
        self._offsets: collections.deque[float] = collections.deque(maxlen=window)
        self._last_stamp_s = -math.inf

    def add(self, stamp_s: float, arrival_s: float) -> None:
        """One sample: its stamp on the vehicle's clock and its arrival on ours (seconds)."""
        if stamp_s < self._last_stamp_s:
            self._offsets.clear()
        self._last_stamp_s = stamp_s
        self._offsets.append(arrival_s - stamp_s)

    def local(self, stamp_s: float) -> float | None:
        """The stamp on our clock, or None before the first sample."""
        if not self._offsets:
            return None
        return stamp_s + min(self._offsets)

    def reset(self) -> None:
        """Forget the offset (the link was lost: what answers next may be a rebooted autopilot)."""
        self._offsets.clear()
        self._last_stamp_s = -math.inf


__all__ = ["OFFSET_WINDOW", "SampleClock"]
