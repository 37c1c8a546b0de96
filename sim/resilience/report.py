"""The benchmark's report: report.md, with the measured claims generated from the findings (so a claim is only
stated where the records support it), a compact table per example, and per sweep its notes, figures and tables;
``headline`` gives the same claims as console lines.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim.resilience.analysis import ASSUMPTION_2_SWEEPS, SETTLE_PATHS, cases_of, findings, group, observers_of, stat
from sim.resilience.figures import write_figures
from sim.resilience.metrics import (
    ERROR_KINDS,
    FLOOR_WINDOW_S,
    FORMATION_TIMES_S,
    RECORD_PERIOD_S,
    SNAPSHOT_TIMES_S,
    THRESHOLDS,
)
from sim.resilience.plan import (
    ADAPTIVE,
    BIAS_EDGE,
    BIAS_PER_COMPONENT,
    EXAMPLES,
    FIXED_1,
    FIXED_TUNED,
    MAIN_VARIANTS,
    TUNED_GAIN,
)
from sim.resilience.results import BenchResult, write_results
from sim.resilience.signals import FADING_KNOT_S, ONOFF_CYCLE_S


def _t(value: float, end_s: float = 40.0) -> str:
    return f">{end_s:g}" if math.isinf(value) else f"{value:.1f}"


def _e(value: float) -> str:
    return "diverged" if math.isinf(value) else f"{value:.1e}"


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


SWEEP_TITLES = {
    "paper": "Paper faults (baseline)",
    "tuning": "Tuning the fixed gain",
    "fading": "Deep fading on the faulty links",
    "onoff": "Intermittent near-outage on the faulty links",
    "network": "Network: loss x delay on every link",
    "step": "Observer step h",
    "bias": "Outside Assumption 2: a biased transmitted value",
    "closed_loop": "Closed loop (MPC + plants)",
}
SWEEP_NOTES = {
    "paper": "The paper's own faults (Sec. V): a^f = a + amplitude sin(t) rand(t) on the faulty links, weights in "
             "[0.5, 1.5]; ideal network. The no-compensation row isolates what holding the neighbours' values over "
             "a 20 ms step costs without the beyond-paper propagation.",
    "tuning": "Fixed gains c_S = c_Delta = c on the paper's faults. The leader-state observer's gain c_xi is the "
              "paper's (fixed for every observer compared), so past some c only S_hat and Delta_hat get faster.",
    "fading": "The faulty links' weights are nominal (eps + (1 - eps) g(t)), g a seeded smooth signal in [0, 1] "
              f"(cosine-interpolated knots u^2 every {FADING_KNOT_S:g} s): deep but never zero (Assumption 2 "
              "holds; eps = 1 is the fault-free graph). Other links nominal; ideal network.",
    "onoff": "The faulty links are cut for random dwell times (exponential, mean cycle "
             f"{ONOFF_CYCLE_S:g} s) with the given long-run off fraction. A cut is the proxy's outage: nothing is "
             "delivered, the receiver keeps the last value and the weight stamped on it (what the product does; a "
             "weight of eps while off would be the fading sweep). Other links nominal.",
    "network": "Every link loses each message with the given probability and delivers the rest after the given "
               "delay (no jitter), through the proxy's `fate`; the paper's weight faults stay on. Delay "
               "compensation is compared on the adaptive observer.",
    "step": "The observer step h with the paper's faults, ideal network. The product integrates S and Delta with "
            "the exponential rule and the leader state with RK4; the explicit-Euler rows are a counterfactual "
            "(not shipped) showing what a naive discretisation of the same equations does.",
    "bias": f"Outside Assumption 2: every component of the leader-state estimate sent on link {BIAS_EDGE} carries "
            f"+{BIAS_PER_COMPONENT:g} (a channel manipulation that is not a weight change). The estimates converge, "
            "to the wrong value, whatever the gains: the known failure mode.",
    "closed_loop": "Example 1 with its MPC and truth plants in the most telling cases (30 s). Follower 2's drift "
                   "cos^2(x23) leaves a residual of ~2e-3 under sample-and-hold whatever the observer (Theorem 2's "
                   "ultimate bound), so differences show in the transient.",
}
SWEEP_FIGURES = {"fading": ["sweep_fading.png", "timeseries_fading.png"], "onoff": ["sweep_onoff.png"],
                 "network": ["sweep_network.png", "delay_compensation.png"], "step": ["sweep_step.png"],
                 "bias": ["bias.png"], "tuning": ["tuning.png"], "closed_loop": ["closed_loop_ex1.png"]}


def _settling_table(records: Sequence[dict[str, Any]], example: str, sweep: str) -> list[str]:
    groups = group(records)
    header = ["case", "observer", *(f"{k.split('_')[0]} < {t:g}" for k in ERROR_KINDS for t in THRESHOLDS)]
    rows = []
    for case in cases_of(records, example, sweep):
        for observer in observers_of(records, example, sweep):
            runs = groups.get((example, sweep, case, observer))
            if not runs:
                continue
            end = runs[0]["duration_s"]
            cells = [f"{_t(stat(runs, p), end)} ({_t(stat(runs, p, 'max'), end)})" for p in SETTLE_PATHS]
            rows.append([case, observer, *cells])
    return _table(header, rows)


def _values_table(records: Sequence[dict[str, Any]], example: str, sweep: str) -> list[str]:
    groups = group(records)
    end = max((r["duration_s"] for r in records if r["sweep"] == sweep), default=40.0)
    times = [t for t in SNAPSHOT_TIMES_S if t <= end + 1e-9]
    header = ["case", "observer", *(f"{k.split('_')[0]} @{t:g}s" for k in ERROR_KINDS for t in times)]
    rows = []
    for case in cases_of(records, example, sweep):
        for observer in observers_of(records, example, sweep):
            runs = groups.get((example, sweep, case, observer))
            if runs:
                rows.append([case, observer, *(_e(stat(runs, f"{k}.at_{t:g}")) for k in ERROR_KINDS for t in times)])
    return _table(header, rows)


def _compact_table(records: Sequence[dict[str, Any]], example: str) -> list[str]:
    """Per case: time until the leader-state estimate, and until both S_hat and Delta_hat, stay below 1e-4."""
    groups = group(records)
    observers = [v.name for v in MAIN_VARIANTS]
    rows = []
    for sweep in ("paper", "fading", "onoff", "network", "step", "bias"):
        for case in cases_of(records, example, sweep):
            row = [SWEEP_TITLES[sweep].split(":")[0].split(" (")[0], case]
            for paths in (("leader_state.t_0.0001",), ("dynamics.t_0.0001", "displacement.t_0.0001")):
                values = []
                for observer in observers:
                    runs = groups.get((example, sweep, case, observer))
                    values.append(max(stat(runs, p) for p in paths) if runs else math.nan)
                best = min((v for v in values if math.isfinite(v)), default=math.nan)
                row += ["" if math.isnan(v) else f"**{_t(v)}**" if v <= best + 1e-9 else _t(v) for v in values]
            rows.append(row)
    header = ["sweep", "case", *(f"xi: {o}" for o in observers), *(f"S, Delta: {o}" for o in observers)]
    return _table(header, rows)


def _claims(found: dict[str, Any]) -> list[str]:
    """The report's measured statements, generated from ``findings``."""
    lines = []
    a1 = found["adaptive_vs_fixed_1"]
    lines.append(
        f"- **Adaptive vs fixed c = 1** (sweeps inside Assumption 2: {', '.join(ASSUMPTION_2_SWEEPS)}; every seed, "
        f"error and threshold; {a1['checked']} comparisons): adaptive was slower by more than one 0.1 s record step "
        f"in {len(a1['exceptions'])}, strictly faster in {a1['strictly_faster']}; median speed-up "
        f"{a1['median_speedup']:.2f}x."
    )
    for x in a1["exceptions"][:8]:
        lines.append(f"  - exception: {x['example']} {x['sweep']} {x['case']} seed {x['seed']} {x['metric']}: "
                     f"{x[ADAPTIVE.name]:.1f} s vs {x[FIXED_1.name]:.1f} s")
    at = found["adaptive_vs_fixed_tuned"]
    ta = found["fixed_tuned_vs_adaptive"]
    lines.append(
        f"- **Adaptive vs tuned fixed c = {TUNED_GAIN:g}** ({at['checked']} comparisons): adaptive was faster "
        f"in {at['strictly_faster']}, slower in {len(at['exceptions'])}; median speed-up of c = {TUNED_GAIN:g} "
        f"over adaptive {ta['median_speedup']:.2f}x. Adaptivity does not beat the tuned fixed gain "
        f"{'anywhere' if at['strictly_faster'] == 0 else 'except in the cases listed'} in these sweeps."
    )
    for x in ta["exceptions"][:6]:  # where c = 10 was slower than adaptive
        lines.append(f"  - adaptive faster: {x['example']} {x['sweep']} {x['case']} seed {x['seed']} "
                     f"{x['metric']}: {x[ADAPTIVE.name]:.1f} s vs {x[FIXED_TUNED.name]:.1f} s")
    target = [d for d in found["delay_compensation"] if d["example"] == "ex2" and d["delay_ms"] == 200.0]
    for d in found["delay_compensation"]:
        if d["delay_ms"] == 200.0 and d["loss"] == 0.0:
            lines.append(
                f"- **Delay compensation, {d['example']}, 200 ms on every link**: leader-state floor "
                f"{d['floor_uncompensated']:.2e} without, {d['floor_compensated']:.2e} with compensation "
                f"(ratio >= {d['ratio_min_over_seeds']:.1e} on every seed)."
            )
    if target:
        worst = min(d["ratio_min_over_seeds"] for d in target)
        verdict = "met" if worst >= 10.0 else "NOT met"
        losses = ", ".join(f"{d['loss']:g}" for d in target)
        lines.append(f"- **Delay-compensation target** (Example 2, 200 ms delay, floor down >= 10x): {verdict}; the "
                     f"smallest ratio over losses {{{losses}}} and seeds is {worst:.1e}.")
    for example, times in found["tuning"].items():
        lines.append(f"- **Tuning, {example}** (paper faults, time until all three < 1e-4, median): "
                     + ", ".join(f"c = {c}: {_t(v)} s" for c, v in times.items())
                     + f"; the chosen c = {TUNED_GAIN:g}.")
    product = [d for d in found["diverged"] if "Euler" not in d["observer"]]
    counterfactual = sorted({(d["example"], d["case"], d["observer"]) for d in found["diverged"]
                             if "Euler" in d["observer"]})
    lines.append(f"- **Divergence**: {len(product)} runs of the product's observers diverged"
                 + (f" ({', '.join(sorted({d['example'] + ' ' + d['case'] + ' ' + d['observer'] for d in product}))})"
                    if product else "") + ".")
    if counterfactual:
        lines.append("- **Explicit-Euler counterfactual** (not the product) diverged in: "
                     + "; ".join(f"{e} {c} {o.split(',')[0]}" for e, c, o in counterfactual) + ".")
    return lines


def write_report(result: BenchResult, out_dir: Path, figures: bool = True) -> Path:
    """Write results.json, results.csv, the series CSV, figures/*.png and report.md into out_dir."""
    found = write_results(result, out_dir)
    figure_paths = write_figures(result, out_dir / "figures") if figures else []
    have = {p.name for p in figure_paths}
    records = result.records
    seeds = sorted({r["seed"] for r in records})
    examples = [e for e in EXAMPLES if any(r["example"] == e for r in records)]
    sweeps = [s for s in SWEEP_TITLES if any(r["sweep"] == s for r in records)]
    lines = [
        f"# Resilience benchmark{' (quick slice)' if result.quick else ''}",
        "",
        f"{len(records)} runs, seeds {', '.join(map(str, seeds))}, {result.wall_s:.0f} s wall time on "
        f"{result.workers} worker process(es). Generated by `swarm bench resilience"
        f"{' --quick' if result.quick else ''}`; method and interpretation: `docs/resilience.md`.",
        "",
        "Observers run exactly as the product runs them (`FollowerCore.step_observer`: the exponential rule for "
        "S and Delta, RK4 for the leader state, neighbour values and weights held between deliveries, delay "
        "compensation on unless stated) on the reference simulation's tick loop, with the proxy's seeded per-link "
        f"`fate` for loss and delay. Errors are the maximum over followers, recorded every {RECORD_PERIOD_S:g} s; "
        "a settling time is the time after which the error stays below the threshold until the end of the run "
        f"(`>40`: never); the floor is the largest error over the last {FLOOR_WINDOW_S:g} s.",
        "",
        "## What the benchmark shows",
        "",
        *_claims(found),
        "",
    ]
    for example in examples:
        lines += [f"### {example}: time until the estimates stay below 1e-4 [s], median over seeds (bold: "
                  "fastest; xi: leader state; S, Delta: the slower of the dynamics-matrix and displacement "
                  "estimates)", "", *_compact_table(records, example), ""]
    for sweep in sweeps:
        lines += [f"## {SWEEP_TITLES[sweep]}", "", SWEEP_NOTES[sweep], ""]
        lines += [f"![{name}](figures/{name})" for name in SWEEP_FIGURES.get(sweep, []) if name in have]
        lines.append("")
        if sweep == "network" and found["delay_compensation"]:
            lines += ["### Delay compensation: leader-state floor (max over the last 10 s; median over seeds)", ""]
            lines += _table(
                ["example", "delay [ms]", "loss", "compensated", "not compensated", "ratio (smallest over seeds)"],
                ([d["example"], f"{d['delay_ms']:g}", f"{d['loss']:g}", _e(d["floor_compensated"]),
                  _e(d["floor_uncompensated"]), f"{d['ratio_min_over_seeds']:.1e}"]
                 for d in found["delay_compensation"]))
            lines.append("")
        for example in examples:
            if not cases_of(records, example, sweep):
                continue
            if sweep == "closed_loop":
                lines += [f"### {example}: formation error max_i |x_i - xi_0 - Delta_i| (median over seeds)", ""]
                lines += _formation_table(records, example)
                lines.append("")
            lines += [f"### {example}: settling times [s], median (worst) over seeds", ""]
            lines += _settling_table(records, example, sweep)
            lines += ["", f"### {example}: errors at fixed times (median over seeds)", ""]
            lines += _values_table(records, example, sweep)
            lines.append("")
    if "fault_signals.png" in have:
        lines += ["## Fault signals used", "", "![fault_signals](figures/fault_signals.png)", ""]
    lines += ["## Runtime", "", f"{len(records)} runs in {result.wall_s:.0f} s on {result.workers} worker(s); "
              f"sum of run times {sum(r['wall_s'] for r in records):.0f} s.", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines))
    return path


def _formation_table(records: Sequence[dict[str, Any]], example: str) -> list[str]:
    groups = group(records)
    rows = []
    for case in cases_of(records, example, "closed_loop"):
        for observer in observers_of(records, example, "closed_loop"):
            runs = groups.get((example, "closed_loop", case, observer))
            if runs:
                rows.append([case, observer, *(_e(stat(runs, f"formation.at_{t:g}")) for t in FORMATION_TIMES_S),
                             str(int(np.median([r["mpc_fallbacks"] for r in runs])))])
    return _table(["case", "observer", *(f"@{t:g}s" for t in FORMATION_TIMES_S), "fallbacks (median)"], rows)


def headline(records: Sequence[dict[str, Any]]) -> list[str]:
    """The report's measured statements as plain console lines."""
    return [line.replace("**", "") for line in _claims(findings(records)) if not line.startswith("  ")]

