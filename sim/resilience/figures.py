"""The report's figures: settling time against each swept parameter (fading, on/off, step), the fixed-gain
tuning, the network sweep, and the time series of the delay-compensation, bias, closed-loop and deepest-fade runs
(first seed), with the fault signals used. ``write_figures`` draws every figure the records allow.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim.resilience.analysis import cases_of, group, observers_of, stat
from sim.resilience.metrics import ERROR_KINDS, THRESHOLDS
from sim.resilience.plan import (
    ADAPTIVE,
    BIAS_EDGE,
    BIAS_PER_COMPONENT,
    EXAMPLES,
    MAIN_VARIANTS,
    TUNED_GAIN,
    fixed,
    uncompensated,
)
from sim.resilience.plotting import ERROR_LABELS, NOT_SETTLED_Y, STYLE, pyplot, series_of, settle_axes
from sim.resilience.results import BenchResult
from sim.resilience.signals import OnOffSchedule, SmoothFadingSignal

DELAY_COLORS = {0.0: "tab:gray", 50.0: "tab:olive", 200.0: "tab:red"}


def write_figures(result: BenchResult, out_dir: Path) -> list[Path]:
    """The report's PNGs; returns their paths."""
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    records = result.records
    paths: list[Path] = []
    sweeps = {r["sweep"] for r in records}

    def having(sweep: str) -> list[str]:
        return [e for e in EXAMPLES if any(r["example"] == e and r["sweep"] == sweep for r in records)]

    def save(fig, name: str) -> None:  # type: ignore[no-untyped-def]
        path = out_dir / name
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)

    def grid(sweep: str, x_of: Callable[[str], float], xlabel: str, name: str, title: str,
             xscale: str = "linear", invert: bool = False, observers: Sequence[str] | None = None) -> None:
        examples = having(sweep)
        fig, axes = plt.subplots(len(examples), 3, figsize=(13, 3.6 * len(examples) + 0.6), squeeze=False)
        for row, example in enumerate(examples):
            for col, kind in enumerate(ERROR_KINDS):
                ax = axes[row][col]
                settle_axes(ax, records, example, sweep, f"{kind}.t_0.0001", x_of, observers)
                ax.set_xscale(xscale)
                if invert:
                    ax.invert_xaxis()
                ax.set_title(f"{example}: {ERROR_LABELS[kind]}")
                ax.set_xlabel(xlabel)
                if col == 0:
                    ax.set_ylabel("time to stay < 1e-4 [s]")
        axes[0][0].legend(loc="lower left")
        fig.suptitle(f"{title}\nmedian over seeds, bars min..max; circled at {NOT_SETTLED_Y:g} s: not settled "
                     "within 40 s (dotted line) or diverged", fontsize=11)
        fig.tight_layout()
        save(fig, name)

    def parameter(sweep: str) -> Callable[[str], float]:
        table = {r["case"]: r["parameter"] for r in records if r["sweep"] == sweep}
        return lambda case: float(table[case])

    if "fading" in sweeps:
        grid("fading", parameter("fading"), "eps (deepest fade: weight = eps x nominal)", "sweep_fading.png",
             "Deep fading on the faulty links: weight = nominal (eps + (1 - eps) g(t))", xscale="log", invert=True)
    if "onoff" in sweeps:
        grid("onoff", parameter("onoff"), "fraction of time the faulty links are cut", "sweep_onoff.png",
             "Intermittent near-outage on the faulty links (cut: nothing delivered, last value held)")
    if "step" in sweeps:
        grid("step", lambda case: 1000.0 * parameter("step")(case), "observer step h [ms]", "sweep_step.png",
             "Observer step h (paper faults): product scheme against an explicit-Euler counterfactual",
             xscale="log")
    if "tuning" in sweeps:
        _tuning_figure(plt, result, having("tuning"), save)
    if "network" in sweeps:
        _network_figure(plt, result, having("network"), save)
        _delay_series_figure(plt, result, having("network"), save)
    if "bias" in sweeps:
        _bias_figure(plt, result, having("bias"), save)
    if "closed_loop" in sweeps:
        _closed_loop_figure(plt, result, save)
    if "fading" in sweeps or "onoff" in sweeps:
        _fault_signal_figure(plt, save)
    if "fading" in sweeps:
        deepest = min(r["parameter"] for r in records if r["sweep"] == "fading")
        _timeseries_figure(plt, result, having("fading"), save, "fading", f"eps={deepest:g}")
    return paths


def _tuning_figure(plt, result: BenchResult, examples: Sequence[str], save) -> None:  # type: ignore[no-untyped-def]
    groups = group(result.records)
    fig, axes = plt.subplots(1, len(examples), figsize=(6.2 * len(examples), 4.2), squeeze=False)
    for ax, example in zip(axes[0], examples, strict=True):
        gains = [float(o.split("=")[1]) for o in observers_of(result.records, example, "tuning")]
        for kind, color in zip(ERROR_KINDS, ("tab:blue", "tab:orange", "tab:green"), strict=True):
            med = [min(stat(groups[(example, "tuning", "paper faults", fixed(c).name)], f"{kind}.t_0.0001"),
                       NOT_SETTLED_Y) for c in gains]
            ax.plot(gains, med, marker="o", color=color, label=ERROR_LABELS[kind])
        adaptive = groups.get((example, "paper", "paper faults", ADAPTIVE.name))
        if adaptive:
            for kind, color in zip(ERROR_KINDS, ("tab:blue", "tab:orange", "tab:green"), strict=True):
                ax.axhline(stat(adaptive, f"{kind}.t_0.0001"), color=color, ls="--", lw=0.9)
        ax.axvline(TUNED_GAIN, color="k", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("fixed gain c_S = c_Delta")
        ax.set_ylabel("time to stay < 1e-4 [s]")
        ax.set_title(f"{example}, paper faults (dashed: adaptive; dotted: chosen c)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="lower left")
    fig.tight_layout()
    save(fig, "tuning.png")


def _network_figure(plt, result: BenchResult, examples: Sequence[str], save) -> None:  # type: ignore[no-untyped-def]
    records = result.records
    groups = group(records)
    fig, axes = plt.subplots(len(examples), 2, figsize=(13, 3.9 * len(examples) + 0.4), squeeze=False)
    for row, example in enumerate(examples):
        cases = cases_of(records, example, "network")
        by_delay: dict[float, list[str]] = {}
        for case in cases:
            r = groups[(example, "network", case, ADAPTIVE.name)][0]
            by_delay.setdefault(r["delay_ms"], []).append(case)
        ax = axes[row][0]
        for delay, delay_cases in sorted(by_delay.items()):
            color = DELAY_COLORS.get(delay, "tab:brown")
            losses = [groups[(example, "network", c, ADAPTIVE.name)][0]["loss"] for c in delay_cases]
            for observer, ls in ((ADAPTIVE.name, "-"), (uncompensated(ADAPTIVE).name, "--")):
                if any((example, "network", c, observer) not in groups for c in delay_cases):
                    continue
                floors = [max(stat(groups[(example, "network", c, observer)], "leader_state.floor"), 1e-13)
                          for c in delay_cases]
                label = f"delay {delay:g} ms, {'compensated' if ls == '-' else 'not compensated'}"
                ax.plot(losses, floors, color=color, ls=ls, marker="o", label=label)
        ax.set_yscale("log")
        ax.annotate("compensated (solid): every delay at rounding level, lines overlap", xy=(0.02, 0.12),
                    xycoords="axes fraction", fontsize=8.5)
        ax.set_xlabel("loss probability (every link)")
        ax.set_ylabel("leader-state floor (max over 30-40 s)")
        ax.set_title(f"{example}: leader-state error floor, adaptive observer")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7.5, ncol=2, loc="center right")
        ax = axes[row][1]
        worst = max(by_delay)
        delay_cases = by_delay[worst]
        losses = [groups[(example, "network", c, ADAPTIVE.name)][0]["loss"] for c in delay_cases]
        for observer in (*(v.name for v in MAIN_VARIANTS), uncompensated(ADAPTIVE).name):
            if any((example, "network", c, observer) not in groups for c in delay_cases):
                continue
            style = STYLE[observer]
            med = [min(stat(groups[(example, "network", c, observer)], "all.t_0.0001"), NOT_SETTLED_Y)
                   for c in delay_cases]
            ax.plot(losses, med, color=style["color"], ls=style["ls"], marker=style["marker"], label=observer)
        ax.axhline(40.0, color="k", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_ylim(0.5, NOT_SETTLED_Y * 1.6)
        ax.set_xlabel("loss probability (every link)")
        ax.set_ylabel("time until all three < 1e-4 [s]")
        ax.set_title(f"{example}: delay {worst:g} ms ({NOT_SETTLED_Y:g} s: never)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, "sweep_network.png")


def _delay_series_figure(plt, result: BenchResult, examples: Sequence[str], save) -> None:  # type: ignore[no-untyped-def]
    fig, axes = plt.subplots(1, len(examples), figsize=(6.5 * len(examples), 4.0), squeeze=False)
    for ax, example in zip(axes[0], examples, strict=True):
        cases = [c for c in cases_of(result.records, example, "network") if "delay=200" in c]
        for case, color in zip(sorted({cases[0], cases[-1]}, key=cases.index), ("tab:blue", "tab:red"),
                               strict=False):
            for observer, ls in ((ADAPTIVE.name, "-"), (uncompensated(ADAPTIVE).name, "--")):
                outcome = series_of(result, example, "network", case, observer)
                if outcome is None:
                    continue
                ax.semilogy(outcome["times"], np.maximum(outcome["series"]["leader_state"], 1e-13), color=color,
                            ls=ls, label=f"{case}, {'compensated' if ls == '-' else 'not compensated'}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("max_i |xi_hat_i - xi_0|")
        ax.set_title(f"{example}: delay compensation, 200 ms on every link (adaptive, first seed)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, "delay_compensation.png")


def _bias_figure(plt, result: BenchResult, examples: Sequence[str], save) -> None:  # type: ignore[no-untyped-def]
    fig, axes = plt.subplots(1, len(examples), figsize=(6.5 * len(examples), 4.0), squeeze=False)
    for ax, example in zip(axes[0], examples, strict=True):
        for case in cases_of(result.records, example, "bias"):
            for observer in (v.name for v in MAIN_VARIANTS):
                outcome = series_of(result, example, "bias", case, observer)
                if outcome is None:
                    continue
                style = STYLE[observer]
                ax.semilogy(outcome["times"], np.maximum(outcome["series"]["leader_state"], 1e-13),
                            color=style["color"], label=f"{observer}: leader state")
                ax.semilogy(outcome["times"], np.maximum(outcome["series"]["dynamics"], 1e-13),
                            color=style["color"], ls=":", lw=0.9, label=f"{observer}: dynamics")
            dim = 3 if example == "ex1" else 6
            ax.axhline(BIAS_PER_COMPONENT * math.sqrt(dim), color="k", ls="--", lw=0.8, label="|bias|")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("max over followers")
        ax.set_title(f"{example}: bias {BIAS_PER_COMPONENT:g} per component on link {BIAS_EDGE} (first seed)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7.5, ncol=2)
    fig.tight_layout()
    save(fig, "bias.png")


def _closed_loop_figure(plt, result: BenchResult, save) -> None:  # type: ignore[no-untyped-def]
    records = result.records
    examples = [e for e in EXAMPLES if any(r["example"] == e and r["sweep"] == "closed_loop" for r in records)]
    for example in examples:
        cases = cases_of(records, example, "closed_loop")
        columns = 3
        rows = (len(cases) + columns) // columns  # one spare panel for the legend
        fig, axes = plt.subplots(rows, columns, figsize=(13, 3.4 * rows + 0.5), squeeze=False)
        flat = [ax for line in axes for ax in line]
        handles: dict[str, Any] = {}
        for ax, case in zip(flat, cases, strict=False):
            for observer in observers_of(records, example, "closed_loop"):
                outcome = series_of(result, example, "closed_loop", case, observer)
                if outcome is None:
                    continue
                style = STYLE.get(observer, {"color": "gray", "ls": "-"})
                (line,) = ax.semilogy(outcome["times"], outcome["series"]["formation"], color=style["color"],
                                      ls=style["ls"], label=observer)
                handles.setdefault(observer, line)
            ax.set_title(case)
            ax.set_ylim(3e-4, 2.0)  # one scale for every panel
            ax.set_xlabel("t [s]")
            ax.set_ylabel("max_i |x_i - xi_0 - Delta_i|")
            ax.grid(alpha=0.3, which="both")
        for ax in flat[len(cases):]:
            ax.axis("off")
        flat[-1].legend(list(handles.values()), list(handles), loc="center", fontsize=10)
        fig.suptitle(f"{example} closed loop (MPC + plants): formation error, first seed", fontsize=11)
        fig.tight_layout()
        save(fig, f"closed_loop_{example}.png")


def _fault_signal_figure(plt, save) -> None:  # type: ignore[no-untyped-def]
    t = np.arange(0.0, 40.0, 0.02)
    fig, axes = plt.subplots(1, 2, figsize=(13, 3.4))
    signal = SmoothFadingSignal((1, 0, 1, 11))
    for eps, color in ((0.3, "tab:green"), (0.03, "tab:orange"), (0.01, "tab:red")):
        axes[0].semilogy(t, [eps + (1 - eps) * signal(x) for x in t], color=color, label=f"eps = {eps:g}")
    axes[0].set_title("deep fading: weight / nominal (one seed, one link)")
    axes[0].set_xlabel("t [s]")
    axes[0].grid(alpha=0.3, which="both")
    axes[0].legend()
    for k, f in enumerate((0.25, 0.5, 0.85)):
        schedule = OnOffSchedule((1, 0, 1, 13), f)
        axes[1].plot(t, [2 * k + (0.0 if schedule.off(x) else 1.0) for x in t], label=f"off-fraction {f:g}")
    axes[1].set_yticks([0, 1, 2, 3, 4, 5], ["off", "on", "off", "on", "off", "on"])
    axes[1].set_title("intermittent near-outage: link state (one seed, one link)")
    axes[1].set_xlabel("t [s]")
    axes[1].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    save(fig, "fault_signals.png")


def _timeseries_figure(plt, result: BenchResult, examples: Sequence[str], save, sweep: str, case: str) -> None:  # type: ignore[no-untyped-def]
    fig, axes = plt.subplots(len(examples), 3, figsize=(13, 3.3 * len(examples) + 0.5), squeeze=False, sharex=True)
    for row, example in enumerate(examples):
        for col, kind in enumerate(ERROR_KINDS):
            ax = axes[row][col]
            for observer in (v.name for v in MAIN_VARIANTS):
                outcome = series_of(result, example, sweep, case, observer)
                if outcome is None:
                    continue
                style = STYLE[observer]
                ax.semilogy(outcome["times"], np.maximum(outcome["series"][kind], 1e-13), color=style["color"],
                            label=observer)
            for threshold in THRESHOLDS:
                ax.axhline(threshold, color="k", lw=0.6, ls=":")
            ax.set_title(f"{example}: {ERROR_LABELS[kind]}")
            ax.grid(alpha=0.3, which="both")
            if row == len(examples) - 1:
                ax.set_xlabel("t [s]")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{sweep} {case}: estimation errors (max over followers, first seed)", fontsize=11)
    fig.tight_layout()
    save(fig, f"timeseries_{sweep}.png")

