"""The report: printed as it goes, and the final table of figures against their targets."""

from __future__ import annotations

import math
import traceback
from typing import Any

from bench.swarm.machine import median
from bench.swarm.proxy import CALM_MS

TARGETS = {"lockstep_ratio": 10.0, "followers": 100, "uss_mb": 50.0, "proxy_p99_added_ms": 1.0, "proxy_msgs_s": 50e3}


# --------------------------------------------------------------------------------------------------- report
class Report:
    """Prints as it goes and keeps the figures for the JSON file."""

    def __init__(self) -> None:
        self.failures: list[dict[str, str]] = []

    def line(self, text: str) -> None:
        """Print one line of the report now."""
        print(text, flush=True)

    def failure(self, what: str, exc: BaseException) -> None:
        """Record a failed measurement (with its traceback) and print it; the others go on."""
        self.failures.append({"what": what, "error": f"{type(exc).__name__}: {exc}",
                              "traceback": traceback.format_exc(limit=6)})
        print(f"  ! {what} failed: {type(exc).__name__}: {exc}", flush=True)


def target_rows(results: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(figure, measured, target, met) rows of the final table."""
    rows: list[tuple[str, str, str, str]] = []
    lock = results.get("lockstep", {}).get("median", {})
    ref = lock.get("reference", {})
    if ref:
        rows.append(("reproduce ex2 (in-process baseline) x real time, total / compute",
                     f"{ref.get('total_ratio', math.nan):.1f} / {ref.get('compute_ratio', math.nan):.1f}", "-", "-"))
    for vehicles in ("sim", "plant"):
        m = lock.get(vehicles)
        if not m:
            continue
        rows.append((f"lockstep ex2 --vehicles {vehicles}: x real time total / run / ticking",
                     f"{m.get('total_ratio', math.nan):.1f} / {m.get('run_phase_ratio', math.nan):.1f} / "
                     f"{m.get('ticking_ratio', math.nan):.1f}", ">= 10 (total)",
                     "yes" if m.get("total_ratio", 0) >= TARGETS["lockstep_ratio"] else "no"))
    scale = results.get("scale")
    if scale:
        best = scale.get("largest_deadline_steady", 0)
        cfg_note = scale.get("config", {})
        rows.append((f"real-time followers, no missed MPC deadline, steady (h={cfg_note.get('observer_step_s')}, "
                     f"delta={cfg_note.get('mpc_period_s')})",
                     f"{best} (first failing: {scale.get('smallest_failing_deadline_steady')})", ">= 100",
                     "yes" if best >= TARGETS["followers"] else "no"))
        shares = scale.get("missed_share_by_n", {})
        rows.append(("  largest N with < 1 % of decisions missed (steady); share by N",
                     f"{scale.get('largest_under_1pct_missed', 0)}; " + ", ".join(
                         f"{n}: {100 * v:.2f}%" for n, v in sorted(shares.items(), key=lambda kv: int(kv[0]))),
                     "-", "-"))
        rows.append(("  same, whole run incl. start-up / strict (no skipped tick) steady",
                     f"{scale.get('largest_deadline_whole_run', 0)} / {scale.get('largest_strict_steady', 0)}",
                     ">= 100", "yes" if min(scale.get("largest_deadline_whole_run", 0),
                                            scale.get("largest_strict_steady", 0)) >= TARGETS["followers"] else "no"))
        mem = [r["memory"] for r in scale["runs"] if r.get("memory", {}).get("followers_sampled")]
        if mem:
            uss = max(m["follower_uss_mb_max"] for m in mem)
            rss = median(m["follower_rss_mb_median"] for m in mem)
            rows.append(("follower USS max (RSS median)", f"{uss:.1f} MB ({rss:.1f} MB)", "<= 50 MB",
                         "yes" if uss <= TARGETS["uss_mb"] else "no"))
    proxy = results.get("proxy", {}).get("median")
    if proxy:
        rows.append(("proxy added latency p50 / p99", f"{proxy['added_p50_ms']:.3f} / {proxy['added_p99_ms']:.3f} ms",
                     "p99 <= 1 ms", "yes" if proxy["added_p99_ms"] <= TARGETS["proxy_p99_added_ms"] else "no"))
        rows.append((f"  same over calm pairs (plain hop < {CALM_MS} ms): added p50 / p99",
                     f"{proxy['calm_added_p50_ms']:.3f} / {proxy['calm_added_p99_ms']:.3f} ms", "p99 <= 1 ms",
                     "yes" if proxy["calm_added_p99_ms"] <= TARGETS["proxy_p99_added_ms"] else "no"))
        best_rate = max(proxy["max_sustained_per_s"], proxy["receiver_best_1s_per_s"],
                        proxy["forward_best_1s_proxy_only_per_s"])
        rows.append(("proxy msgs/s: sustained (paced) / best 1 s (blast, receiver / proxy counters)",
                     f"{proxy['max_sustained_per_s']:.0f} / {proxy['receiver_best_1s_per_s']:.0f} / "
                     f"{proxy['forward_best_1s_proxy_only_per_s']:.0f}",
                     ">= 50000", "yes" if best_rate >= TARGETS["proxy_msgs_s"] else "no"))
        rows.append(("  proxy forwards per CPU-second of its own (blast, no receiver; the sender shares the cores)",
                     f"{proxy['forwards_per_cpu_s']:.0f}", "-", "-"))
    return rows


def commands_of(results: dict[str, Any]) -> dict[str, list[str]]:
    """One command line of each kind that was run."""
    out: dict[str, list[str]] = {"bench": results["argv"]}
    lock = results.get("lockstep", {})
    if "commands_reference" in lock:
        out["reference"] = lock["commands_reference"]
    for vehicles, entries in lock.get("runs", {}).items():
        argv = next((e["argv"] for e in entries if "argv" in e), None)
        if argv:
            out[f"lockstep {vehicles}"] = argv
    runs = [r for r in results.get("scale", {}).get("runs", []) if "argv" in r]
    if runs:
        out["scale (largest N tried)"] = max(runs, key=lambda r: r["n"])["argv"]
    if "argv" in results.get("proxy", {}):
        out["proxy"] = results["proxy"]["argv"]
    return out
