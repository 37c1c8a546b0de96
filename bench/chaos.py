"""Chaos benchmark: kill -9 each kind of process, and break the links, in a running swarm; prints what it cost.

Every case is one ``swarm up`` of Example 2 in realtime with its simulated MAVLink vehicles (``--no-gcs``), over
``--duration`` simulated seconds (default 45, ``--quick`` 40). The swarm has converged by ~22 s (formation error
~2e-3 m); at ``--at`` (default 24 s, ``--quick`` 23 s; read from the launcher's status table) the case does its
damage:

  kill-<process>  SIGKILL of follower 3, the leader, the recorder, vehicle 3 or the proxy (the embedded router),
                  once; ``swarm up`` restarts it.
  loss-30         30 % loss on every link (``swarm fault set --edge all --drop 0.3``) until the end.
  delay-100       100 ms delay with 30 ms jitter on every link until the end.
  cut-<edge>      a 5 s outage of one edge (``--cut-s 5``): every edge (``--quick``: the pinning edge 0-1 and
                  the edge 3-5).
  attack-<name>   5 s of one forged-message attack (``bench.attacks``: forged estimates and statuses, a
                  proxy-kind status, a far-future status time, epoch and clock forgeries, wildcard puts, a fault
                  query without the admin login, MAVLink from an unknown system, spoofed LOCAL_POSITION_NED),
                  against the default (secure) swarm; ``attack-<name>-insecure`` the same against
                  ``swarm up --insecure`` where the logins, the access control or MAVLink signing are what
                  refuses it (what the defence buys); and a shared host's attacks (``bench.host_attacks``:
                  2000 held router connections, a flood with a stolen login, a replayed delivery, a second
                  ``swarm up`` on the running swarm's ``--out``; ``--only host``).

  kill-follower3-at-70, kill-follower3-at-300
                  the same kill at t = 70 s and t = 300 s (runs of 100 s and 330 s): a follower restarted
                  late must fly again (issue 19, item 2).
  disk-full       the results directory on a 48 MB tmpfs, filled at ``--at`` (root only; otherwise the row says
                  why it was skipped): the recorder stops recording in one line, keeps its rows, is not
                  restarted; the swarm flies on; exit 2 with the cause (issue 19, item 10).
  soak            one run of ``--soak-minutes`` (default 30) with the RSS of every process (the launcher and
                  each child) sampled every 10 s from ``bench.chaos_long.SOAK_WARMUP_S`` (180 s) to 10 s before
                  the end; flat if end / start is within 10 % for each (issue 19, item 11).

For each case it prints the time to recover (from the damage until the largest formation error over the
followers is back below ``THRESHOLD_M`` for good; 0 if it never left; "no" if it had not come back by the end),
the peak error after the damage, the final formation error (the largest over the followers), the exit code of
``swarm up``, and what was lost: rows missing from log.csv per cause (``summary.json: completeness``), and
whether the results were complete. The undisturbed case runs first as the baseline. Writes chaos.json.

``--quick`` leaves out the soak and the kill at t = 300 s.

Usage (from the repository root):
    python -m bench.chaos --quick            # ~25 min on this 2-core machine (full: ~75 min, the soak 32)
    python -m bench.chaos --only soak --soak-minutes 8
    python -m bench.chaos --only disk-full,kill-follower3-at-70
    python -m bench.chaos --only kill-proxy,cut-0-1
    python -m bench.chaos --only attacks     # the attack rows (and the baseline)
    python -m bench.chaos --only host        # a shared host's attacks (bench.host_attacks) and the baseline
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.bus import Bus, KeySpace
from agents.kinds import Mode
from bench.attacks import ATTACKS, Sender, Target
from bench.chaos_long import (
    SOAK_STOP_BEFORE_END_S,
    SOAK_WARMUP_S,
    RssSampler,
    fill,
    memory_table,
    mount_problem,
    small_disk,
    soak_pids,
)
from bench.host_attacks import HOST_ATTACKS
from bench.swarm.runs import admin_login
from sim.cli.process import free_port

ROOT = Path(__file__).resolve().parents[1]

THRESHOLD_M = 0.05
"""Recovered: the largest formation error is below this again (25x the converged realtime floor, ~2e-3 m)."""
EDGES = ("0-1", "1-2", "1-3", "2-4", "3-4", "3-5", "4-5")
QUICK_EDGES = ("0-1", "3-5")
HIDDEN_REPORT_KEYS = ("rounds", "captured", "accepted", "error")
"""An attack's report keys the table leaves out (or shows its own way); the others it shows as they are."""


@dataclass(frozen=True)
class Damage:
    """What a case may use when it acts: the swarm's status, `swarm fault`, and the target of an attack."""

    status: dict[str, Any]
    fault: Callable[..., int]
    target: Target
    reports: dict[str, Any]
    """An attack's report, filled in by its thread (``attack``)."""
    threads: list[threading.Thread]
    launcher_pid: int = 0
    run_t: float = 0.0
    """The run time the case acts at (the slowest follower's)."""
    duration_s: float = 0.0


@dataclass(frozen=True)
class Case:
    """One chaos case: its name, what it does once the swarm is at ``--at``, and whether the swarm is insecure."""

    name: str
    act: Callable[[Damage], None]
    insecure: bool = False
    at_s: float | None = None
    """Its own damage time (else ``--at``)."""
    duration_s: float | None = None
    """Its own run length (else ``--duration``)."""
    disk: str | None = None
    """Its results directory on a tmpfs of this size (``bench.chaos_long.small_disk``)."""


def _kill(process: str) -> Case:
    def act(damage: Damage) -> None:
        pid = damage.status["processes"][process]["pid"]
        if pid is None:
            raise RuntimeError(f"{process} is not running")
        os.kill(pid, signal.SIGKILL)

    return Case(f"kill-{process}", act)


def _kill_at(process: str, at_s: float) -> Case:
    """``process`` killed once at ``at_s``, in a run that lasts 30 s beyond it."""
    return Case(f"kill-{process}-at-{at_s:g}", _kill(process).act, at_s=at_s, duration_s=at_s + 30.0)


def _fill_disk(damage: Damage) -> None:
    damage.reports["filled_bytes"] = fill(damage.target.out.parent)


def _soak(damage: Damage) -> None:
    """Sample every process's RSS on a thread from now to shortly before the end (``bench.chaos_long``)."""
    started, at = time.monotonic(), damage.run_t
    sampler = RssSampler(soak_pids(damage.status, damage.launcher_pid), lambda: at + time.monotonic() - started,
                         damage.duration_s - SOAK_STOP_BEFORE_END_S)

    def sample() -> None:
        sampler.run()
        damage.reports["memory"] = sampler.verdict()

    thread = threading.Thread(target=sample, name="soak-rss", daemon=True)
    damage.threads.append(thread)
    thread.start()


def long_cases(quick: bool, soak_minutes: float) -> list[Case]:
    """The late kills, the full disk and the soak (``--quick``: without the soak and the kill at 300 s)."""
    soak_s = soak_minutes * 60.0
    out = [_kill_at("follower3", 70.0)] + ([] if quick else [_kill_at("follower3", 300.0)])
    out.append(Case("disk-full", _fill_disk, disk="48m"))
    if not quick:
        out.append(Case("soak", _soak, at_s=min(SOAK_WARMUP_S, soak_s / 3), duration_s=soak_s))
    return out


def _fault(name: str, *args: str) -> Case:
    def act(damage: Damage) -> None:
        if damage.fault("set", *args) != 0:
            raise RuntimeError(f"swarm fault set {' '.join(args)} was refused")

    return Case(name, act)


def _attack(name: str, sender: Sender, insecure: bool) -> Case:
    """The attack ``sender`` on its own thread from the damage time (``bench.attacks.ATTACK_S``)."""
    def act(damage: Damage) -> None:
        def attack() -> None:
            try:
                damage.reports.update(sender(damage.target, threading.Event()))
            except Exception as exc:  # the row says so; the run goes on
                damage.reports["error"] = f"{type(exc).__name__}: {exc}"

        thread = threading.Thread(target=attack, name=f"attack-{name}", daemon=True)
        damage.threads.append(thread)
        thread.start()

    return Case(f"attack-{name}" + ("-insecure" if insecure else ""), act, insecure)


def attack_cases(attacks: dict[str, tuple[Sender, bool]] | None = None) -> list[Case]:
    """One case per attack in a secure swarm, then the insecure ones where the run's security is the defence."""
    attacks = {**ATTACKS, **HOST_ATTACKS} if attacks is None else attacks
    secure = [_attack(name, sender, False) for name, (sender, _) in attacks.items()]
    return secure + [_attack(name, sender, True) for name, (sender, both) in attacks.items() if both]


def cases(quick: bool, soak_minutes: float = 30.0) -> list[Case]:
    """Every case in order, the baseline first."""
    out = [Case("baseline", lambda _damage: None)]
    out += [_kill(p) for p in ("follower3", "leader", "recorder", "vehicle3", "proxy")]
    out += [_fault("loss-30", "--edge", "all", "--drop", "0.3"),
            _fault("delay-100", "--edge", "all", "--delay-ms", "100", "--jitter-ms", "30")]
    out += [_fault(f"cut-{e}", "--edge", e, "--cut-s", "5") for e in (QUICK_EDGES if quick else EDGES)]
    return out + long_cases(quick, soak_minutes) + attack_cases()


def stop_swarm_up(up: subprocess.Popen[bytes]) -> None:
    """A ``swarm up`` still running (a case that went wrong): SIGTERM, as Ctrl-C would, then SIGKILL after 20 s."""
    if up.poll() is None:
        up.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            up.wait(timeout=20)
        if up.poll() is None:
            up.kill()


def run_case(case: Case, cfg: argparse.Namespace, out: Path) -> dict[str, Any]:
    """One ``swarm up`` with ``case`` applied at its time; the figures of the result (a ``disk`` case on its
    tmpfs, copied out afterwards)."""
    if case.disk is None:
        return _run_case(case, cfg, out)
    problem = mount_problem()
    if problem:
        return {"case": case.name, "exit_code": None, "skipped": problem}
    with small_disk(case.disk) as disk:
        try:
            return _run_case(case, cfg, disk / "run")
        finally:
            shutil.rmtree(out, ignore_errors=True)
            shutil.copytree(disk / "run", out, dirs_exist_ok=True, ignore=shutil.ignore_patterns("*.tlog"))


def _run_case(case: Case, cfg: argparse.Namespace, out: Path) -> dict[str, Any]:
    port = free_port()
    endpoint, run_id = f"tcp/127.0.0.1:{port}", f"chaos-{case.name}-{os.getpid()}"
    duration = case.duration_s if case.duration_s is not None else cfg.duration
    at = case.at_s if case.at_s is not None else cfg.at
    argv = [sys.executable, "-m", "sim.cli", "up", "ex2", "--mode", Mode.REALTIME, "--duration", str(duration),
            "--out", str(out), "--listen", endpoint, "--run", run_id, "--quiet", "--no-gcs",
            *(["--insecure"] if case.insecure else [])]
    log_path = cfg.out / f"{case.name}.out"
    code, acted_at, reports, wall_s = run_with_damage(case, argv, at, duration, endpoint, run_id, out, log_path)
    result: dict[str, Any] = {"case": case.name, "exit_code": code, "acted_at_s": acted_at, "wall_s": wall_s}
    if "memory" in reports:
        result["memory"] = reports.pop("memory")
    if case.disk is not None:  # what the launcher said about it, in its own words
        said = [line for line in log_path.read_text().splitlines() if "recording stopped" in line]
        reports["said"] = said[0][:160] if said else "nothing about the recording"
    if reports:
        result["attack"] = dict(reports)
    result.update(_judge(out, acted_at if acted_at is not None else at))
    return result


def run_with_damage(case: Case, argv: list[str], at: float, duration: float, endpoint: str, run_id: str,
                    out: Path, log_path: Path) -> tuple[int, float | None, dict[str, Any], float]:
    """Run ``swarm up`` (``argv``, its output to ``log_path``), do ``case``'s damage once every follower is at
    ``at``, wait for the end (its threads too), and stop it whatever happens: (exit code, run time acted, what
    the damage reported, wall seconds)."""
    started = time.monotonic()
    reports: dict[str, Any] = {}
    threads: list[threading.Thread] = []
    with log_path.open("w") as log:
        up = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        try:
            acted_at = _act_when_due(case, at, duration, endpoint, run_id, up, out, reports, threads)
            code = up.wait(timeout=duration + 180)
            for thread in threads:
                thread.join(timeout=30)
        finally:
            stop_swarm_up(up)
    return code, acted_at, reports, round(time.monotonic() - started, 1)


def _act_when_due(case: Case, at: float, duration: float, endpoint: str, run_id: str,
                  up: subprocess.Popen[bytes], out: Path, reports: dict[str, Any],
                  threads: list[threading.Thread]) -> float | None:
    """Wait (querying the launcher's status) until every follower is at ``at``, then act; the run time."""
    keys = KeySpace("swarm", run_id)

    def fault(*args: str) -> int:
        done = subprocess.run([sys.executable, "-m", "sim.cli", "fault", *args, "--router", endpoint, "--run",
                               run_id], cwd=ROOT, capture_output=True, text=True, timeout=30)
        return done.returncode

    deadline = time.monotonic() + 120 + at * 2
    admin = None if case.insecure else admin_login(out, deadline)
    bus: Bus | None = None
    try:
        while time.monotonic() < deadline and up.poll() is None:
            if bus is None:
                with contextlib.suppress(Exception):
                    bus = Bus(endpoint, connect_timeout_s=2.0, config_file=admin)
                if bus is None:
                    time.sleep(0.5)
                    continue
            replies = bus.query(keys.launcher, timeout_s=2.0)
            if replies:
                status = json.loads(replies[0][1])
                times = [a.get("t_s", 0.0) for a in status["agents"]]
                if times and min(times) >= at:
                    target = Target(endpoint, keys.root, out, not case.insecure, status)
                    case.act(Damage(status, fault, target, reports, threads, up.pid, float(min(times)), duration))
                    return float(min(times))
            time.sleep(0.25)
    finally:
        if bus is not None:
            bus.close()
    return None


def _judge(out: Path, acted_at: float) -> dict[str, Any]:
    """Recovery, errors and losses from the case's log.csv and summary.json."""
    summary_path, log_path = out / "summary.json", out / "log.csv"
    if not summary_path.exists() or not log_path.exists():
        return {"recovered_s": None, "final_error_m": None, "peak_error_m": None, "lost": "no results"}
    summary = json.loads(summary_path.read_text())
    worst: dict[int, float] = {}  # per MPC period (realtime instants are phased within it): the largest error
    with log_path.open() as handle:
        for row in csv.DictReader(handle):
            period = round(float(row["t_s"]) / 0.2 - 0.49)
            worst[period] = max(worst.get(period, 0.0), float(row["formation_error"]))
    after = sorted((p * 0.2, e) for p, e in worst.items() if p * 0.2 >= acted_at - 1e-9)
    above = [t for t, e in after if e > THRESHOLD_M]
    recovered: float | str
    if not above:
        recovered = 0.0
    elif after and above[-1] == after[-1][0]:
        recovered = "no"
    else:
        recovered = round(above[-1] + 0.2 - acted_at, 1)
    completeness = summary.get("completeness", {})
    missing: dict[str, int] = {}
    gap_s = 0.0  # the longest run of a follower's missing rows after the damage: how long it was not heard
    for f in completeness.get("followers", {}).values():
        for cause, rows in f.get("missing_by_cause", {}).items():
            missing[cause] = missing.get(cause, 0) + rows
        for gap in f.get("gaps", []):
            if gap["to_s"] >= acted_at - 1e-9:
                gap_s = max(gap_s, gap["to_s"] - gap["from_s"] + 0.2)
    finals = [a.get("formation_error_final") for a in summary.get("agents", [])]
    messages = summary.get("messages", {})
    refused = {where: dict(messages.get(f"rejected_by_{where}", {})) for where in ("proxy", "followers", "recorder")}
    with contextlib.suppress(OSError, ValueError):
        counters = json.loads((out / "vehicle3.json").read_text()).get("counters", {})
        refused["vehicle3"] = {k: v for k, v in counters.items() if k.startswith("unsigned") and v}
    return {
        "refused": {where: reasons for where, reasons in refused.items() if reasons},
        "recovered_s": recovered, "longest_gap_s": round(gap_s, 1),
        "peak_error_m": max((e for _, e in after), default=None),
        "final_error_m": max((f for f in finals if f is not None), default=None),
        "missing_rows": missing, "complete": completeness.get("complete"), "problems": completeness.get("problems"),
        "restarts": {k: v for k, v in summary.get("restarts", {}).items() if v},
        "recorder": summary.get("recorder"),
    }


def _fmt(value: Any, fmt: str) -> str:
    return format(value, fmt) if isinstance(value, (int, float)) else str(value)


def table(results: list[dict[str, Any]]) -> str:
    """The results as a Markdown table."""
    lines = ["| case | at t [s] | recovered after [s] | longest row gap [s] | peak error [m] | final error [m] | "
             "exit | rows missing (cause: rows) | complete | refused (where: reason n) |", "| --- " * 10 + "|"]
    for r in results:
        if r.get("skipped"):
            lines.append(f"| {r['case']} | - | - | - | - | - | - | - | skipped: {r['skipped']} | - |")
            continue
        missing = ", ".join(f"{c}: {n}" for c, n in sorted(r.get("missing_rows", {}).items())) or "none"
        refused = "; ".join(f"{where}: " + ", ".join(f"{k} {n}" for k, n in sorted(reasons.items()))
                            for where, reasons in sorted(r.get("refused", {}).items())) or "-"
        attack = r.get("attack", {})
        if "accepted" in attack:  # the fault query: did the proxy take it?
            refused += f"; fault sets accepted: {attack['accepted']}"
        if attack.get("error"):
            refused += f"; attack failed: {attack['error']}"
        refused += "".join(f"; {k}: {v}" for k, v in attack.items() if k not in HIDDEN_REPORT_KEYS)
        lines.append(f"| {r['case']} | {_fmt(r.get('acted_at_s'), '.1f')} | {_fmt(r.get('recovered_s'), '')} | "
                     f"{_fmt(r.get('longest_gap_s'), '.1f')} | {_fmt(r.get('peak_error_m'), '.2g')} | "
                     f"{_fmt(r.get('final_error_m'), '.2g')} | "
                     f"{r['exit_code']} | {missing} | {r.get('complete')} | {refused} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The bench's command line."""
    p = argparse.ArgumentParser(prog="python -m bench.chaos", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="two edge outages instead of all seven (~25 min)")
    p.add_argument("--only", help="comma-separated case names (baseline, kill-proxy, cut-0-1, attack-fault-query,"
                                  " ...; attacks: the baseline and every attack row)")
    p.add_argument("--duration", type=float, help="simulated seconds of each run (default 45; --quick 40)")
    p.add_argument("--at", type=float, help="run time of the damage (default 24 s, --quick 23: converged)")
    p.add_argument("--soak-minutes", type=float, default=30.0, help="the soak row's run length (default 30)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "chaos", help="runs and chaos.json")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the cases in turn; print one line per case, then the table."""
    cfg = build_parser().parse_args(argv)
    cfg.duration = cfg.duration if cfg.duration is not None else (40.0 if cfg.quick else 45.0)
    cfg.at = cfg.at if cfg.at is not None else (23.0 if cfg.quick else 24.0)

    def interrupted(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt  # so the running case's `swarm up` is stopped (run_case's finally)

    signal.signal(signal.SIGTERM, interrupted)
    chosen = cases(cfg.quick, cfg.soak_minutes)
    if cfg.only:
        names = set(cfg.only.split(","))
        if "attacks" in names:
            names |= {"baseline", *(c.name for c in attack_cases())}
        if "host" in names:  # the shared host's attacks (bench.host_attacks) and the baseline
            names |= {"baseline", *(c.name for c in attack_cases(HOST_ATTACKS))}
        chosen = [c for c in cases(False, cfg.soak_minutes) if c.name in names]
    cfg.out.mkdir(parents=True, exist_ok=True)
    results = []
    for case in chosen:
        result = run_case(case, cfg, cfg.out / case.name)
        results.append(result)
        print(json.dumps({k: v for k, v in result.items() if k not in ("recorder", "memory")}), flush=True)
        (cfg.out / "chaos.json").write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))
    memory = memory_table(results)
    if memory:
        print("\n" + memory)
    return 0


if __name__ == "__main__":
    sys.exit(main())
