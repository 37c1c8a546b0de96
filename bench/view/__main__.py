"""`python -m bench.view [--runs N] [--duration S] [--out DIR]` (the package docstring says what is measured)."""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from agents.kinds import Mode
from sim.cli.process import free_port

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]
TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S  # utime + stime


def _watch_page(out: Path, process: subprocess.Popen[bytes], profile: Path) -> dict[str, Any]:
    """Open the run's page in headless Chromium until the run ends; the page's update rates and the view's CPU."""
    from playwright.sync_api import sync_playwright

    while not (out / "view.json").is_file():
        if process.poll() is not None:
            return {}
        time.sleep(0.2)
    view = json.loads((out / "view.json").read_text())
    rates: list[float] = []
    cpu: float | None = None
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(str(profile), executable_path=CHROMIUM, headless=True,
                                                       args=FLAGS)
        page = context.new_page()
        page.goto(view["url"])
        started = None
        while process.poll() is None:
            time.sleep(1.0)
            cpu = _cpu_s(view["pid"]) or cpu
            try:
                t = float(page.get_attribute("#clock", "data-t") or "0")
                hz = float(page.get_attribute("#updates", "data-hz") or "0")
                total = int(page.get_attribute("#updates", "data-total") or "0")
            except Exception:  # the page between two renders, or the browser gone
                continue
            if t > 1.0:  # from t = 0 on (before it the followers are starting and report nothing)
                rates.append(hz)
                started = started or (time.monotonic(), total)
                last = (time.monotonic(), total)
        context.close()
    mean = (last[1] - started[1]) / max(1e-9, last[0] - started[0]) if started else None
    return {"page_hz_mean": mean, "page_hz_min": min(rates) if rates else None,
            "page_hz_p50": statistics.median(rates) if rates else None, "view_cpu_s": cpu}


VARIANTS = ("none", "view", "browser")
"""No viewer; `swarm up --view` with no browser on the page; `--view` and headless Chromium showing the page."""


def one_run(out: Path, duration_s: float, variant: str) -> dict[str, Any]:
    """One `swarm up` realtime Example 2 run as ``variant`` (``VARIANTS``); its figures."""
    view = variant != "none"
    argv = [sys.executable, "-m", "sim.cli", "up", "ex2", "--mode", Mode.REALTIME, "--duration", str(duration_s),
            "--listen", f"tcp/127.0.0.1:{free_port()}", "--out", str(out), "--quiet", "--no-gcs"]
    started = time.monotonic()
    load = os.getloadavg()[0]
    process = subprocess.Popen([*argv, *(["--view"] if view else [])], cwd=ROOT, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    page = _watch_page(out, process, out.parent / f"{out.name}-profile") if variant == "browser" else {}
    code = process.wait()
    summary = json.loads((out / "summary.json").read_text())
    with (out / "log.csv").open() as handle:
        rows = sum(1 for _ in csv.DictReader(handle))
    missed = int(summary.get("realtime", {}).get("missed_deadlines", 0))
    return {"variant": variant, "exit": code, "wall_s": round(time.monotonic() - started, 1), "load_1min": load,
            "missed": missed, "decisions": rows + missed, "missed_pct": 100.0 * missed / max(1, rows + missed),
            "solve_p99_ms": max(a.get("mpc_solve_ms_p99", 0.0) for a in summary["agents"]), **page}


def main(argv: list[str] | None = None) -> int:
    """Run the pairs, print the table, write view.json."""
    p = argparse.ArgumentParser(prog="python -m bench.view", description=__doc__)
    p.add_argument("--runs", type=int, default=2, help="rounds (each runs every variant once, in turn)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    p.add_argument("--duration", type=float, default=30.0, help="simulated = wall seconds per run")
    p.add_argument("--out", type=Path, help="where to keep the runs (default: a temporary directory)")
    args = p.parse_args(argv)
    base = args.out or Path(tempfile.mkdtemp(prefix="bench-view-"))
    results = []
    variants = [v for v in args.variants.split(",") if v]
    if not variants or any(v not in VARIANTS for v in variants):
        p.error(f"--variants: of {', '.join(VARIANTS)}")
    for k in range(args.runs):
        for variant in variants:
            result = one_run(base / f"{variant}{k}", args.duration, variant)
            results.append(result)
            print(json.dumps(result), flush=True)
    print(f"\nrealtime Example 2, {args.duration:g} s, 5 followers; {args.runs} round(s); runs in {base}")
    print(f"{'variant':>7} {'missed':>7} {'of':>6} {'%':>6} {'p99 ms':>8} {'load':>5} {'page Hz mean':>13} "
          f"{'min':>5} {'view CPU s':>10}")
    def num(r: dict[str, Any], key: str, fmt: str) -> str:
        return format(r[key], fmt) if r.get(key) is not None else "-"

    for r in results:
        print(f"{r['variant']:>7} {r['missed']:>7} {r['decisions']:>6} {r['missed_pct']:>6.2f} "
              f"{r['solve_p99_ms']:>8.1f} {r['load_1min']:>5.1f} {num(r, 'page_hz_mean', '13.1f')} "
              f"{num(r, 'page_hz_min', '5.1f')} {num(r, 'view_cpu_s', '10.2f')}")
    for variant in variants:
        chosen = [r for r in results if r["variant"] == variant]
        print(f"{variant}: missed {sum(r['missed'] for r in chosen)} of {sum(r['decisions'] for r in chosen)} "
              "decisions")
    (base / "view.json").write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
