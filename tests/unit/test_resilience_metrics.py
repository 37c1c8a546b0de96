"""A run's settling time: the first grid time after which the error *stays* below the threshold until the end;
None when it never does or the run stopped early (diverged)."""

from __future__ import annotations

import numpy as np

from sim.resilience import metrics


def test_settle_time_semantics() -> None:
    t = np.arange(0.0, 4.01, 1.0)
    assert metrics.settle_time(t, np.array([1.0, 1e-3, 1e-5, 1e-5, 1e-5]), 1e-4, 4.0) == 2.0
    assert metrics.settle_time(t, np.array([1.0, 1e-5, 1.0, 1e-5, 1e-5]), 1e-4, 4.0) == 3.0  # must *stay* below
    assert metrics.settle_time(t, np.array([1.0, 1e-5, 1e-5, 1e-5, 1.0]), 1e-4, 4.0) is None
    assert metrics.settle_time(t[:3], np.array([1e-5, 1e-5, 1e-5]), 1e-4, 4.0) is None  # diverged: stopped early
