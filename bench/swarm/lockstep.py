"""The lockstep measurement: `swarm up ex2 --mode lockstep` against `swarm reproduce ex2`."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.bus import KeySpace
from agents.kinds import Mode
from bench.swarm.machine import PROCS, PYTHON, ROOT, LoadWindow, median, swarm_argv
from bench.swarm.profiles import informative_frames, summarize_profile
from bench.swarm.runs import UpRun, open_monitor, phases, run_swarm_up
from sim.cli.process import free_port

if TYPE_CHECKING:  # report.py imports this package's figures; Report is only a type here
    from bench.swarm.report import Report


# ------------------------------------------------------------------------------------------------- lockstep
def bench_lockstep(cfg: argparse.Namespace, work: Path, report: Report) -> dict[str, Any]:
    """Lockstep Example 2 through `swarm up` (MAVLink vehicles and plants) against `swarm reproduce ex2`."""
    duration = 10.0 if cfg.quick else 60.0
    repeats = 1 if cfg.quick else cfg.repeats
    variants = ["plant"] if cfg.quick else ["sim", "plant"]
    result: dict[str, Any] = {"duration_s": duration, "repeats": repeats, "reference": [], "runs": {}}
    gcs = [] if cfg.gcs else ["--no-gcs"]
    for k in range(repeats):
        # The baseline in the same run, interleaved with the distributed runs so both see the same load.
        out = work / f"reference{k}"
        argv = swarm_argv("reproduce", "ex2", "--duration", str(duration), "--out", str(out))
        load = LoadWindow()
        started = time.monotonic()
        try:
            completed = subprocess.run(argv, cwd=ROOT, capture_output=True, timeout=600)
            wall = time.monotonic() - started
            summary = json.loads((out / "summary.json").read_text())
            entry = {"total_wall_s": wall, "compute_wall_s": summary.get("wall_s"), "code": completed.returncode,
                     "total_ratio": duration / wall, "compute_ratio": duration / summary["wall_s"], **load.finish()}
        except Exception as exc:
            entry = {"error": f"{type(exc).__name__}: {exc}"}
            report.failure(f"lockstep reference {k}", exc)
        result["reference"].append(entry)
        report.line(f"  reference (swarm reproduce ex2, {duration:.0f} s, with figures) #{k + 1}: "
                    + _fmt_entry(entry, ("total_wall_s", "compute_wall_s", "total_ratio", "compute_ratio")))
        result["commands_reference"] = argv
        for vehicles in variants:
            out = work / f"lockstep-{vehicles}{k}"
            load = LoadWindow()
            extra = ["--mode", Mode.LOCKSTEP, "--duration", str(duration), "--vehicles", vehicles, *gcs]
            try:
                run = run_swarm_up("ex2", out, extra, timeout_s=900, sample_every_s=1.0)
                if run.code != 0 or run.error:
                    raise RuntimeError(f"swarm up exited {run.code} {run.error}; see {out}/launcher.out")
                entry = {**phases(run, duration), **load.finish(), "argv": run.argv}
                entry["final_formation_error"] = _final_errors(out)
                entry["cpu_pct_while_ticking"] = _cpu_shares(run)
            except Exception as exc:
                entry = {"error": f"{type(exc).__name__}: {exc}"}
                report.failure(f"lockstep {vehicles} {k}", exc)
            result["runs"].setdefault(vehicles, []).append(entry)
            report.line(f"  swarm up ex2 --mode lockstep --vehicles {vehicles} #{k + 1}: " + _fmt_entry(
                entry, ("total_wall_s", "run_phase_s", "ticking_s", "total_ratio", "run_phase_ratio", "ticking_ratio",
                        "cpu_busy_pct", "others_cpu_pct_est"))
                + (f"; CPU % while ticking {entry['cpu_pct_while_ticking']}" if "cpu_pct_while_ticking" in entry
                   else ""))
    summary: dict[str, Any] = {"reference": _medians(result["reference"])}
    for vehicles, entries in result["runs"].items():
        summary[vehicles] = _medians(entries)
    result["median"] = summary
    if cfg.profile:
        try:
            result["profile"] = _profile_lockstep(work, cfg.out, 10.0 if cfg.quick else 60.0, report)
        except Exception as exc:
            report.failure("lockstep profile", exc)
    return result


def _group(name: str) -> str:
    return name.rstrip("0123456789") + ("s" if name[-1:].isdigit() else "")


def _cpu_shares(run: UpRun) -> dict[str, float]:
    """CPU % (of one core) per process group between the first and last samples inside the ticking phase."""
    statuses = run.monitor.statuses() if run.monitor is not None else []
    if not statuses or len(run.samples) < 2:
        return {}
    first, last = min(a for a, _ in statuses), max(a for a, _ in statuses)
    inside = [s for s in run.samples if first <= s["t"] <= last and s["procs"]]
    if len(inside) < 2:
        return {}
    a, b = inside[0], inside[-1]
    shares: dict[str, float] = {}
    for name, proc in b["procs"].items():
        if name in a["procs"] and a["procs"][name]["pid"] == proc["pid"]:
            group = _group(name)
            shares[group] = shares.get(group, 0.0) + 100.0 * (proc["cpu_s"] - a["procs"][name]["cpu_s"]) / (
                b["t"] - a["t"])
    return {k: round(v, 1) for k, v in sorted(shares.items())}


def _profile_lockstep(work: Path, out_dir: Path, duration: float, report: Report) -> dict[str, Any]:
    """An extra (unmeasured) lockstep plant run with py-spy --gil on the proxy and follower 1 while it ticks."""
    py_spy = Path(PYTHON).parent / "py-spy"
    if not py_spy.exists():
        return {"error": "py-spy not installed"}
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = KeySpace("swarm", f"benchprof{os.getpid()}p{port}")
    out = work / "lockstep-profile"
    argv = swarm_argv("up", "ex2", "--mode", Mode.LOCKSTEP, "--vehicles", "plant", "--duration", str(duration),
                      "--quiet", "--listen", endpoint, "--run", keys.run, "--out", str(out))
    process = PROCS.start(argv, work / "lockstep-profile.out")
    monitor = None
    result: dict[str, Any] = {"argv": argv}
    spies: list[tuple[str, subprocess.Popen[bytes], Path]] = []
    try:
        monitor = open_monitor(endpoint, keys, process, port, out)
        deadline = time.monotonic() + 120
        while not monitor.statuses() and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.1)  # the first status: ticking has begun
        status = monitor.launcher_status() or {}
        pids = {name: info["pid"] for name, info in status.get("processes", {}).items() if info.get("pid")}
        seconds = max(3, int(duration / 6))  # well inside the ticking phase (~5x real time)
        for name in ("proxy", "follower1", "leader"):
            if name in pids:
                raw = out_dir / f"lockstep-pyspy-{name}.txt"
                spy_argv = [str(py_spy), "record", "-p", str(pids[name]), "-f", "raw", "-o", str(raw), "--duration",
                            str(seconds), "--rate", "200", "--gil", "--idle"]
                spies.append((name, PROCS.start(spy_argv, out_dir / f"py-spy-{name}.log"), raw))
        for name, spy, raw in spies:
            with contextlib.suppress(subprocess.TimeoutExpired):
                spy.wait(timeout=seconds + 30)
            result[name] = summarize_profile(raw) if raw.exists() else {"error": "no profile"}
            result[name]["raw"] = str(raw)
            if "self_pct" in result[name]:
                # --gil samples only while a thread of the process holds the GIL: the sample count is its busy time.
                result[name]["gil_held_pct"] = round(100.0 * result[name]["samples"] / (seconds * 200), 1)
                report.line(f"  py-spy --gil of the lockstep {name} while ticking ({result[name]['samples']} "
                            f"samples over {seconds} s at 200 Hz: GIL held ~{result[name]['gil_held_pct']}% of "
                            f"the time): inclusive")
                for fn, share in informative_frames(result[name]["inclusive_pct"])[:10]:
                    report.line(f"      {share:5.1f}%  {fn}")
        process.wait(timeout=duration * 2 + 120)
    finally:
        for _, spy, _ in spies:
            PROCS.stop(spy)
        PROCS.stop(process)
        if monitor is not None:
            monitor.close()
    return result


def _final_errors(out: Path) -> float | None:
    with contextlib.suppress(Exception):
        summary = json.loads((out / "summary.json").read_text())
        return max(a["formation_error_final"] for a in summary["agents"])
    return None


def _medians(entries: list[dict[str, Any]]) -> dict[str, float]:
    keys = {k for e in entries for k, v in e.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    return {k: median(e.get(k, math.nan) for e in entries) for k in sorted(keys)}


def _fmt_entry(entry: dict[str, Any], keys: Sequence[str]) -> str:
    if "error" in entry:
        return f"FAILED ({entry['error']})"
    parts = []
    for k in keys:
        v = entry.get(k)
        if isinstance(v, (int, float)):
            parts.append(f"{k}={v:.2f}")
    return ", ".join(parts)
