"""The scale measurement: the most real-time followers with no missed MPC deadline."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents import wire
from agents.kinds import Mode
from bench.swarm.machine import PYTHON, LoadWindow, median, pct
from bench.swarm.runs import Monitor, UpRun, run_swarm_up
from bench.swarm.scenarios import generate_scenario

if TYPE_CHECKING:  # report.py imports this package's figures; Report is only a type here
    from bench.swarm.report import Report


# ---------------------------------------------------------------------------------------------------- scale
def _judge(run: UpRun, n: int, duration_s: float, step_s: float, period_s: float) -> dict[str, Any]:
    """Per-follower real-time figures of one run, and the verdict.

    Per MPC decision, from the follower's statuses (one per decision, published right after it) and its tx/<i>:
      own       the follower's own count (agents/follower.py: the decision was issued later than its MPC
                instant + delta, or the instant was skipped by a late loop); status k already includes decision
                k's miss and the instants skipped before it, so it is read as the increase from status k - 1;
      late      the status arrived at this script's session later than its MPC instant + delta: an upper bound
                on the decision's finish (it adds the hop to the router and this process's wake-up);
      off_grid  the status time is not its MPC instant (status "instant"): the loop was behind when the instant
                came and decided at a later tick (the follower's own check measures from the instant);
      skipped   gaps in its tx/<i> stamps larger than h with consecutive sequence numbers: the loop skipped
                ticks to catch up. Since commit 7d1313c the follower counts these itself (status "late_ticks",
                printed in parentheses): the two counts agree.
    A decision *missed* its deadline (finished later than its instant + delta) when the follower counted it, or
    when it was off the grid and late (the follower's reference was wrong there); a late on-grid decision that the
    follower did not count finished in time by its own clock and only reached this script late: not a miss.
    Verdicts: ``deadline`` (no missed decision) and ``strict`` (also no off-grid decision and no skipped tick:
    the loop never fell behind its tick schedule), each over the whole run and over the steady window that
    starts 1 s after the last follower's first MPC instant (the followers' first instants are their MPC phases,
    up to delta - h; nothing before is a property of a running swarm). This machine stalls every process for
    tens of ms twice a second (see ``stall_probe``),
    longer than h = 50 ms at times: a tick is then skipped whatever N is, so ``strict`` is printed beside the
    probe's floor of skipped ticks for an idle loop.
    Budget overruns (a solve slower than mpc.time_budget_s, replaced by the Lemma-1 fallback, source "timeout")
    are reported apart: the deadline was met, the MPC's answer was not used.
    """
    assert run.monitor is not None
    statuses = run.monitor.statuses()
    epoch = next((sample["epoch"] for sample in run.samples if "epoch" in sample), None)
    if epoch is None:
        raise RuntimeError("could not read the run's epoch from a follower's command line")
    by_agent: dict[int, list[tuple[float, dict[str, Any]]]] = {}
    for arrival, s in statuses:
        by_agent.setdefault(int(s["agent"]), []).append((arrival, s))
    first_t = {a: min(float(s["t"]) for _, s in rows) for a, rows in by_agent.items()}
    steady_from = (max(first_t.values()) + 1.0) if len(first_t) == n else math.inf
    per: dict[int, dict[str, Any]] = {}
    lateness_all: list[float] = []
    for agent in range(1, n + 1):
        rows = sorted(by_agent.get(agent, []), key=lambda r: float(r[1]["t"]))
        if not rows:
            per[agent] = {"ran": False}
            continue
        keys = ("missed", "late", "late_off_grid", "off_grid", "timeouts", "decisions")
        whole_counts = dict.fromkeys(keys, 0)
        steady_counts = dict.fromkeys(keys, 0)
        own_at_steady = own_late_at_steady = 0
        lateness = []
        for k, (arrival, s) in enumerate(rows):
            t = float(s["t"])
            # The status names the MPC instant it decided for (followers' instants are phased over delta in
            # realtime, agents/runtime.py: mpc_phase_ticks); older followers' instants are on the delta grid.
            instant = float(s["instant"]) if "instant" in s else math.floor(t / period_s + 1e-6) * period_s
            delay = arrival - (epoch + instant)
            lateness.append(delay)
            is_late, is_off = delay > period_s, abs(t - instant) > 1e-6
            # Status k carries decision k's own miss (and the instants skipped before it).
            before = int(rows[k - 1][1].get("missed_deadlines", 0)) if k > 0 else 0
            own_k = int(s.get("missed_deadlines", 0)) > before
            flags = {"missed": own_k or (is_off and is_late), "late": is_late, "late_off_grid": is_off and is_late,
                     "off_grid": is_off, "timeouts": s.get("source") == "timeout", "decisions": True}
            for key, flag in flags.items():
                whole_counts[key] += bool(flag)
                steady_counts[key] += bool(flag) and t >= steady_from
            if t < steady_from:
                own_at_steady = int(s.get("missed_deadlines", 0))
                own_late_at_steady = int(s.get("late_ticks", 0))
        last = rows[-1][1]
        lateness_all += lateness
        per[agent] = {
            "ran": True, "first_t": first_t[agent], "last_t": float(last["t"]), "statuses": len(rows),
            "own_missed": int(last.get("missed_deadlines", 0)),
            "own_missed_steady": int(last.get("missed_deadlines", 0)) - own_at_steady,
            # The follower's own count of skipped ticks (status "late_ticks", agents/follower.py since 7d1313c).
            "own_late_ticks": int(last.get("late_ticks", 0)),
            "own_late_ticks_steady": int(last.get("late_ticks", 0)) - own_late_at_steady,
            **whole_counts, **{f"{key}_steady": v for key, v in steady_counts.items()}, "pid": last.get("pid"),
            "lateness_ms_p50": 1e3 * pct(lateness, 50), "lateness_ms_max": 1e3 * max(lateness),
            "solve_ms_last": float(last.get("solve_ms", math.nan)),
        }
    skipped = _skipped_ticks(run.monitor, step_s, steady_from, epoch)
    for agent, (total, steady, lag) in skipped.items():
        if agent in per and per[agent]["ran"]:
            per[agent].update({"skipped_ticks": total, "skipped_ticks_steady": steady, "tick_lateness": lag})
    ran = [p for p in per.values() if p["ran"]]
    complete = [p for p in ran if p["last_t"] >= duration_s - period_s - 1e-6]

    def total(key: str) -> int:
        return int(sum(p.get(key, 0) for p in ran))

    counted = ("missed", "own_missed", "late", "late_off_grid", "off_grid", "skipped_ticks", "own_late_ticks",
               "timeouts", "decisions")
    whole = {k: total(k) for k in counted}
    steady = {k: total(f"{k}_steady") for k in counted}
    # Shares of MPC decisions that missed and of observer ticks skipped, in the steady window.
    steady["missed_share"] = steady["missed"] / max(1, steady["decisions"])
    steady["skipped_share"] = steady["skipped_ticks"] / max(1, steady["decisions"] * round(period_s / step_s))
    finished = run.code == 0 and not run.error and len(ran) == n and len(complete) == n
    tick_lag = [v for p in ran for v in p.get("tick_lateness", [])]
    # Every follower decided first at its first MPC instant: its phase, within the first delta (before the MPC
    # phases this was t = 0 for all; requiring t = 0 failed every phased run).
    started_on_time = bool(ran) and max(p["first_t"] for p in ran) < period_s - 1e-9
    verdict = {
        "n": n, "finished": finished, "followers_ran": len(ran), "followers_to_the_end": len(complete),
        "exit_code": run.code, "error": run.error,
        "last_first_mpc_instant_s": max(first_t.values()) if first_t else math.nan, "steady_from_s": steady_from,
        "whole_run": whole, "steady": steady,
        # deadline: no MPC decision finished later than its instant + delta (own count and seen on the bus);
        # strict: that, and the loop never fell behind its tick schedule (no off-grid decision, no skipped tick).
        "pass_deadline_whole_run": finished and started_on_time and whole["missed"] == 0
        and whole["own_missed"] == 0,
        "pass_deadline_steady": finished and math.isfinite(steady_from) and steady_from < duration_s - 5.0
        and steady["missed"] == 0,
        "pass_strict_whole_run": finished and started_on_time and all(
            whole[k] == 0 for k in ("missed", "own_missed", "off_grid", "skipped_ticks", "own_late_ticks")),
        "pass_strict_steady": finished and math.isfinite(steady_from) and steady_from < duration_s - 5.0 and all(
            steady[k] == 0 for k in ("missed", "off_grid", "skipped_ticks", "own_late_ticks")),
        "status_lateness_ms": {"p50": 1e3 * pct(lateness_all, 50), "p99": 1e3 * pct(lateness_all, 99),
                               "max": 1e3 * max(lateness_all) if lateness_all else math.nan},
        "tick_lateness_ms_steady": {"p50": 1e3 * pct(tick_lag, 50), "p99": 1e3 * pct(tick_lag, 99),
                                    "max": 1e3 * max(tick_lag) if tick_lag else math.nan},
    }
    for p in ran:
        p.pop("tick_lateness", None)
    verdict["per_follower"] = per
    return verdict


def _skipped_ticks(monitor: Monitor, step_s: float, steady_from: float,
                   epoch: float) -> dict[int, tuple[int, int, list[float]]]:
    """Per follower: (skipped ticks, of which in the steady window, tx lateness samples in the steady window).

    Estimates carry (incarnation, sequence, stamp): consecutive sequence numbers whose stamps differ by more than
    h mean the publisher skipped ticks; a sequence gap means the monitor lost a sample (not counted). Lateness
    is arrival at the monitor - (epoch + stamp): how long after its tick's time an estimate was on the wire.
    """
    last: dict[int, tuple[int, int, float]] = {}
    out: dict[int, tuple[int, int, list[float]]] = {}
    for arrival, key, payload in list(monitor.tx):
        tail = key.rsplit("/", 1)[1]
        if not tail.isdigit() or tail == "0":
            continue
        try:
            kind, obj = wire.peek_kind(payload)
            inc, seq, stamp = int(obj["inc"]), int(obj["seq"]), float(obj["t"])
        except Exception:
            continue
        if kind != "est":
            continue
        source = int(tail)
        total, steady, lateness = out.get(source, (0, 0, []))
        prev = last.get(source)
        if prev is not None and prev[0] == inc and seq == prev[1] + 1:
            gap = round((stamp - prev[2]) / step_s) - 1
            if gap > 0:
                total += gap
                steady += gap if stamp >= steady_from else 0
        last[source] = (inc, seq, stamp)
        if stamp >= steady_from:
            lateness.append(arrival - (epoch + stamp))
        out[source] = (total, steady, lateness)
    return out


def _memory_summary(samples: list[dict[str, Any]], n: int) -> dict[str, Any]:
    """Per process: the largest RSS/PSS/USS seen while it ran; then the median and max over followers."""
    worst: dict[str, dict[str, float]] = {}
    cpu: dict[str, list[tuple[float, float]]] = {}
    for sample in samples:
        for name, proc in sample["procs"].items():
            w = worst.setdefault(name, {"rss_mb": 0.0, "pss_mb": 0.0, "uss_mb": 0.0, "threads": 0})
            for key in w:
                w[key] = max(w[key], proc[key])
            cpu.setdefault(name, []).append((sample["t"], proc["cpu_s"]))
    followers = [v for k, v in worst.items() if k.startswith("follower")]

    def cpu_pct(name: str) -> float:
        points = cpu.get(name, [])
        if len(points) < 2:
            return math.nan
        (t0, c0), (t1, c1) = points[len(points) // 3], points[-1]  # skip the start-up third
        return 100.0 * (c1 - c0) / (t1 - t0) if t1 > t0 else math.nan

    follower_cpu = [cpu_pct(k) for k in cpu if k.startswith("follower")]
    out: dict[str, Any] = {"followers_sampled": len(followers), "samples": len(samples)}
    for key in ("rss_mb", "pss_mb", "uss_mb", "threads"):
        values = [f[key] for f in followers]
        out[f"follower_{key}_median"] = median(values)
        out[f"follower_{key}_max"] = max(values) if values else math.nan
    out["follower_cpu_pct_median"] = median(follower_cpu)
    out["follower_cpu_pct_sum"] = float(np.nansum(follower_cpu)) if follower_cpu else math.nan
    for name in ("proxy", "leader", "recorder", "launcher", "bench"):
        if name in worst:
            out[name] = {**{k: round(v, 1) for k, v in worst[name].items()}, "cpu_pct": round(cpu_pct(name), 1)}
    return out


def bench_scale(cfg: argparse.Namespace, work: Path, report: Report) -> dict[str, Any]:
    """The ladder of N follower processes in real time, refined between the last pass and the first failure."""
    h, delta, horizon = cfg.observer_step, cfg.mpc_period, 0.8
    steady_s = 8.0 if cfg.quick else cfg.scale_duration
    ladder = [10] if cfg.quick else [n for n in (5, 10, 25, 50, 75, 100, 125, 150, 175, 200, 250, 300)
                                     if n <= cfg.max_followers]
    if not cfg.quick and cfg.max_followers not in ladder and cfg.max_followers > 10:
        ladder.append(cfg.max_followers)
    config = {
        "topology": cfg.topology,
        "models": ("uav: Example 2's UAV model, gains and bounds" if cfg.model == "uav"
                   else "ex1_follower1..3 in turn (Example 1's gains and bounds)"),
        "vehicles": "plant (in-process truth model in each follower)", "observer_step_s": h, "mpc_period_s": delta,
        "horizon_s": horizon, "mpc_time_budget_s": 0.05, "steady_window_s": steady_s,
        "startup_allowance_s_per_follower": cfg.startup_per_follower,
        "note": (f"per-follower load set by the generated timing: h = {h} s (observer, tx at 1/h Hz), "
                 f"delta = {delta} s (MPC), T = {horizon} s; the figure holds for this configuration"),
    }
    result: dict[str, Any] = {"config": config, "runs": []}
    report.line(f"  configuration: {config['note']}; {cfg.topology} topology, {config['models']}, plant vehicles")
    probe = stall_probe(h, min(steady_s, 12.0))
    result["stall_probe"] = probe
    report.line(f"  machine floor (an idle loop at h = {h} s for {probe.get('seconds', 0):.0f} s, no swarm): "
                + _probe_line(probe))
    verdicts = ("pass_deadline_steady", "pass_deadline_whole_run", "pass_strict_steady", "pass_strict_whole_run")
    passed: dict[str, list[int]] = {v: [] for v in verdicts}
    failed: list[int] = []

    def attempt(n: int, retry: bool = True) -> bool:
        # The launcher's start-up allowance is fixed (2.5 s), so the run is lengthened by an allowance per
        # follower: the steady window (after the last follower's first MPC instant) still lasts ~steady_s.
        # A whole number of MPC periods, so the last MPC instant is the end of the run.
        duration = round(math.ceil((steady_s + 2.0 + cfg.startup_per_follower * n) / delta - 1e-9) * delta, 6)
        scenario = generate_scenario(n, cfg.topology, work / f"bench-{cfg.topology}{n}.toml", model=cfg.model,
                                     observer_step_s=h, mpc_period_s=delta, horizon_s=horizon, duration_s=duration)
        entries = []
        for k in range(2 if retry else 1):
            out = work / f"scale{n}-{k}"
            load = LoadWindow()
            extra = ["--mode", Mode.REALTIME, "--vehicles", "plant", "--duration", str(duration)]
            entry: dict[str, Any] = {"n": n, "attempt": k + 1, "duration_s": duration}
            try:
                run = run_swarm_up(str(scenario), out, extra, timeout_s=duration + 120 + 0.5 * n, tx=True,
                                   sample_every_s=3.0)
                entry["argv"] = run.argv
                entry["wall_s"] = run.wall_s
                entry.update(_judge(run, n, duration, h, delta))
                entry["memory"] = _memory_summary(run.samples, n)
                entry["proxy_stats"] = (run.monitor.proxy_statuses()[-1][1].get("stats", {})
                                        if run.monitor and run.monitor.proxy_statuses() else {})
            except Exception as exc:
                entry["error"] = f"{type(exc).__name__}: {exc}"
                report.failure(f"scale n={n} attempt {k + 1}", exc)
            entry["load"] = load.finish()
            result["runs"].append(entry)
            entries.append(entry)
            report.line("  " + _scale_line(entry))
            if entry.get("pass_deadline_steady"):
                break  # a second attempt is only for a failure that other users' load may have caused
        for v in verdicts:
            if any(e.get(v) for e in entries):
                passed[v].append(n)
        ok = any(e.get("pass_deadline_steady") for e in entries)
        if not ok:
            failed.append(n)
        # Worth a larger N? Only while the swarm still keeps up: every follower ran to the end and fewer than
        # 2 % of decisions missed (a shared machine makes "no miss at all" noisy; the trend is worth having).
        best = min((e["steady"]["missed_share"] for e in entries if "steady" in e), default=1.0)
        kept_up = any(e.get("finished") for e in entries) and best < 0.02
        soft[n] = best
        return ok or kept_up

    soft: dict[int, float] = {}
    for n in ladder:
        if not attempt(n, retry=not cfg.quick):
            break
    # Refine between the last pass and the first failure (two halvings at most: each run costs ~30-60 s).
    for _ in range(0 if cfg.quick else 2):
        low = max(passed["pass_deadline_steady"], default=0)
        high = min((f for f in failed if f > low), default=None)
        if high is None or high - low <= 10:
            break
        attempt(int(round((low + high) / 2 / 5) * 5))
    tried = sorted(soft)
    for v in verdicts:
        # Monotone: N counts only if every smaller N tried passed too (a lucky attempt above a failure does not).
        result[f"largest_{v.removeprefix('pass_')}"] = max(
            (n for n in passed[v] if all(m in passed[v] for m in tried if m < n)), default=0)
        result[f"largest_any_{v.removeprefix('pass_')}"] = max(passed[v], default=0)
    result["smallest_failing_deadline_steady"] = min(
        (f for f in failed if f > result["largest_deadline_steady"]), default=None)
    result["missed_share_by_n"] = soft
    result["largest_under_1pct_missed"] = max((n for n, share in soft.items() if share < 0.01), default=0)
    result["rule"] = ("N passes when one of at most two attempts has no missed deadline in the steady window "
                      "(a second attempt only after a failure, since other users load this machine), and the "
                      "figure is the largest N below which every N tried passed")
    return result


STALL_PROBE = """
import json, sys, time
h, seconds = float(sys.argv[1]), float(sys.argv[2])
start = time.monotonic()
cpu_start = time.process_time()
k, skipped, lags, stalls = 0, 0, [], []
while True:
    k += 1
    due = start + k * h
    if k * h > seconds:
        break
    wait = due - time.monotonic()
    if wait > 0:
        time.sleep(wait)
    now = time.monotonic()
    lag = now - due
    lags.append(lag)
    if lag > 0.008:
        stalls.append(now - lag)
    if lag > h:  # as the follower's loop does: skip to now
        skipped += int(lag // h)
        k += int(lag // h)
cpu_per_wake_us = 1e6 * (time.process_time() - cpu_start) / max(1, len(lags))
lags.sort()
bins = [0] * 10
for t in stalls:
    bins[int(((t % 0.5) / 0.05)) % 10] += 1
print(json.dumps({"seconds": seconds, "ticks": len(lags), "skipped_ticks": skipped,
                  "lag_ms_p50": 1e3 * lags[len(lags) // 2], "lag_ms_p99": 1e3 * lags[int(0.99 * len(lags))],
                  "lag_ms_max": 1e3 * lags[-1], "stalls_over_8ms": len(stalls),
                  "stall_phase_mod_0.5s_bins_50ms": bins, "cpu_us_per_wake_up": cpu_per_wake_us}))
"""


def stall_probe(step_s: float, seconds: float) -> dict[str, Any]:
    """How late an idle process wakes on this machine: a loop at ``step_s`` doing nothing, for ``seconds``.

    It also reports the loop's CPU time per wake-up: on this VM 0.2-0.4 ms (against microseconds on bare
    metal), the floor under every process that wakes at 1/h Hz, and so under the scale figure.

    It skips ticks as the follower does when it wakes more than a step late; the stalls' phase modulo 0.5 s
    shows whether they are periodic (on this VM they are: twice a second, machine-wide).
    """
    try:
        done = subprocess.run([PYTHON, "-c", STALL_PROBE, str(step_s), str(seconds)], capture_output=True, text=True,
                              timeout=seconds + 30)
        return json.loads(done.stdout)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def _probe_line(p: dict[str, Any]) -> str:
    if "error" in p:
        return f"FAILED ({p['error']})"
    return (f"wake-up lag p50/p99/max {p['lag_ms_p50']:.1f}/{p['lag_ms_p99']:.1f}/{p['lag_ms_max']:.1f} ms, "
            f"{p['skipped_ticks']} skipped ticks of {p['ticks']}, {p['stalls_over_8ms']} stalls > 8 ms, by phase "
            f"mod 0.5 s {p['stall_phase_mod_0.5s_bins_50ms']}; CPU per wake-up of this idle loop "
            f"{p.get('cpu_us_per_wake_up', math.nan):.0f} us")


def _scale_line(e: dict[str, Any]) -> str:
    if "error" in e and "whole_run" not in e:
        return f"N={e['n']}: FAILED ({e['error']})"
    m = e.get("memory", {})
    w, s = e["whole_run"], e["steady"]
    return (f"N={e['n']:>3} #{e.get('attempt', 1)} ({e['duration_s']:.0f} s): ran {e['followers_ran']}/{e['n']}, "
            f"to the end {e['followers_to_the_end']}; last start t={e['last_first_mpc_instant_s']:.1f} s; "
            f"whole run missed/own/late(off-grid)/off-grid/skipped(own)={w['missed']}/{w['own_missed']}/{w['late']}"
            f"({w['late_off_grid']})/{w['off_grid']}/{w['skipped_ticks']}({w['own_late_ticks']}), steady="
            f"{s['missed']}/{s['own_missed']}/{s['late']}({s['late_off_grid']})/{s['off_grid']}/"
            f"{s['skipped_ticks']}({s['own_late_ticks']}) "
            f"({100 * s['missed_share']:.2f}% of {s['decisions']} decisions missed, "
            f"{100 * s['skipped_share']:.2f}% of ticks skipped); "
            f"timeouts {w['timeouts']}; status lateness p50/p99/max "
            f"{e['status_lateness_ms']['p50']:.1f}/{e['status_lateness_ms']['p99']:.1f}/"
            f"{e['status_lateness_ms']['max']:.1f} ms; RSS med {m.get('follower_rss_mb_median', math.nan):.1f} MB, "
            f"USS med/max {m.get('follower_uss_mb_median', math.nan):.1f}/{m.get('follower_uss_mb_max', math.nan):.1f}"
            f" MB; follower CPU med {m.get('follower_cpu_pct_median', math.nan):.1f}%, proxy CPU "
            f"{m.get('proxy', {}).get('cpu_pct', math.nan)}%; busy {e['load']['cpu_busy_pct']}% (others ~"
            f"{e['load']['others_cpu_pct_est']}%) -> deadline {_pf(e, 'pass_deadline_steady')} (steady) "
            f"{_pf(e, 'pass_deadline_whole_run')} (whole run), strict {_pf(e, 'pass_strict_steady')} (steady) "
            f"{_pf(e, 'pass_strict_whole_run')} (whole run)")


def _pf(e: dict[str, Any], key: str) -> str:
    return "PASS" if e.get(key) else "FAIL"
