"""The fault signals the benchmark sweeps, seeded and pure (time is an argument).

  g(t) in [0, 1]   deep fading: seeded knots every ``knot_s``, cosine-interpolated; a faulty weight becomes
                   a^f = a (eps + (1 - eps) g(t)), never zero, with a bounded derivative (Assumption 2 kept)
  on/off           an intermittent link: alternating exponential on and off dwell times with a long-run off
                   fraction f (an outage: nothing delivered while off)
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

import numpy as np

FADING_KNOT_S = 2.0
"""Time between two knots of the fading signal g(t)."""
ONOFF_CYCLE_S = 2.0
"""Mean length of one on + off cycle of an intermittent link."""


class SmoothFadingSignal:
    """g(t) in [0, 1]: seeded knots every ``knot_s``, cosine-interpolated (so g' is bounded: Assumption 2).

    Knot values are u^2 with u uniform in [0, 1], so deep fades are common: g < 0.01 at one knot in ten.
    """

    def __init__(self, seed: Sequence[int], knot_s: float = FADING_KNOT_S) -> None:
        self._rng = np.random.default_rng(list(seed))
        self._knot_s = knot_s
        self._knots = np.empty(0)

    def __call__(self, t_s: float) -> float:
        position = max(0.0, t_s) / self._knot_s
        k = math.floor(position)
        while k + 1 >= self._knots.size:
            self._knots = np.concatenate([self._knots, self._rng.random(64) ** 2])
        s = position - k
        blend = 0.5 * (1.0 - math.cos(math.pi * s))  # 0 at the knot k, 1 at k + 1, zero slope at both
        return float(self._knots[k] + (self._knots[k + 1] - self._knots[k]) * blend)


class OnOffSchedule:
    """An intermittent link: alternating on and off dwell times, exponential with means (1 - f) T and f T.

    ``off_fraction`` f is the long-run fraction of time off; T = ``cycle_s``. The first state is drawn from the
    stationary distribution (off with probability f).
    """

    def __init__(self, seed: Sequence[int], off_fraction: float, cycle_s: float = ONOFF_CYCLE_S) -> None:
        if not 0.0 <= off_fraction < 1.0:
            raise ValueError(f"off_fraction must lie in [0, 1), got {off_fraction}")
        self.off_fraction = off_fraction
        self._rng = np.random.default_rng(list(seed))
        self._mean_s = {False: (1.0 - off_fraction) * cycle_s, True: off_fraction * cycle_s}
        self._off = bool(self._rng.random() < off_fraction)
        self._switches: list[float] = []  # times at which the state flips, increasing
        self._first_off = self._off
        self._horizon_s = 0.0

    def off(self, t_s: float) -> bool:
        """Whether the link is cut at t_s."""
        if self.off_fraction == 0.0:
            return False
        while self._horizon_s <= t_s:
            self._horizon_s += float(self._rng.exponential(self._mean_s[self._off]))
            self._switches.append(self._horizon_s)
            self._off = not self._off
        flips = bisect.bisect_right(self._switches, t_s)
        return self._first_off != bool(flips % 2)
