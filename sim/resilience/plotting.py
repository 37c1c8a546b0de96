"""What the benchmark's figures share: the Agg pyplot, one style per observer, the settling-time axes, and
finding a run's error series. matplotlib is imported only when a figure is drawn.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from sim.resilience.analysis import cases_of, group, observers_of, stat
from sim.resilience.plan import ADAPTIVE, FIXED_1, FIXED_TUNED, Task, euler, uncompensated
from sim.resilience.results import BenchResult

ERROR_LABELS = {"leader_state": "leader state |xi_hat - xi_0|", "dynamics": "dynamics |S_hat - S_0|_F",
                "displacement": "displacement |Delta_hat - Delta|"}
STYLE = {
    ADAPTIVE.name: {"color": "tab:blue", "marker": "o", "ls": "-"},
    FIXED_1.name: {"color": "tab:orange", "marker": "^", "ls": "-"},
    FIXED_TUNED.name: {"color": "tab:green", "marker": "s", "ls": "-"},
    uncompensated(ADAPTIVE).name: {"color": "tab:blue", "marker": "o", "ls": "--"},
    euler(ADAPTIVE).name: {"color": "tab:purple", "marker": "x", "ls": ":"},
    euler(FIXED_TUNED).name: {"color": "tab:red", "marker": "x", "ls": ":"},
}
NOT_SETTLED_Y = 60.0
"""Where a run that did not settle (or diverged) is drawn on the settling-time axes."""


def pyplot():  # type: ignore[no-untyped-def]
    """matplotlib.pyplot with the Agg backend (no screen needed) and the benchmark's font sizes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 10, "axes.titlesize": 11, "legend.fontsize": 8.5})
    return plt


def settle_axes(ax, records, example: str, sweep: str, path: str, x_of: Callable[[str], float],  # type: ignore[no-untyped-def]
                observers: Sequence[str] | None = None) -> None:
    """Median settling time (bars: min..max over seeds) against the swept parameter, one line per observer."""
    groups = group(records)
    cases = cases_of(records, example, sweep)
    for observer in observers or observers_of(records, example, sweep):
        xs, med, low, high, unsettled = [], [], [], [], []
        for case in cases:
            runs = groups.get((example, sweep, case, observer))
            if not runs:
                continue
            m, lo, hi = (min(stat(runs, path, how), NOT_SETTLED_Y) for how in ("median", "min", "max"))
            xs.append(x_of(case))
            med.append(m)
            low.append(m - lo)
            high.append(hi - m)
            unsettled.append(m >= NOT_SETTLED_Y)
        if not xs:
            continue
        style = STYLE.get(observer, {"color": "gray", "marker": ".", "ls": "-"})
        ax.errorbar(xs, med, yerr=[low, high], color=style["color"], ls=style["ls"], marker=style["marker"],
                    ms=5, capsize=3, lw=1.4, label=observer)
        bad = [(x, y) for x, y, u in zip(xs, med, unsettled, strict=True) if u]
        if bad:
            ax.scatter(*zip(*bad, strict=True), s=90, facecolors="none", edgecolors=style["color"], lw=1.5)
    ax.axhline(40.0, color="k", lw=0.6, ls=":")
    ax.set_yscale("log")
    ax.set_ylim(0.08, NOT_SETTLED_Y * 1.6)
    ax.grid(alpha=0.3, which="both")


def series_of(result: BenchResult, example: str, sweep: str, case: str, observer: str,
              seed: int | None = None) -> dict[str, Any] | None:
    """The outcome (times, error series) of one run, the first seed's unless ``seed`` is given; None if absent."""
    for outcome in result.outcomes:
        t: Task = outcome["task"]
        if (t.case.example, t.case.sweep, t.case.label, t.variant.name) == (example, sweep, case, observer) and (
            seed is None or t.seed == seed
        ):
            return outcome
    return None


