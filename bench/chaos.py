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

For each case it prints the time to recover (from the damage until the largest formation error over the
followers is back below ``THRESHOLD_M`` for good; 0 if it never left; "no" if it had not come back by the end),
the peak error after the damage, the final formation error (the largest over the followers), the exit code of
``swarm up``, and what was lost: rows missing from log.csv per cause (``summary.json: completeness``), and
whether the results were complete. The undisturbed case runs first as the baseline. Writes chaos.json.

Usage (from the repository root):
    python -m bench.chaos --quick            # ~25 min on this 2-core machine (full: ~30 min)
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
from bench.attacks import ATTACKS, Sender, Target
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


@dataclass(frozen=True)
class Case:
    """One chaos case: its name, what it does once the swarm is at ``--at``, and whether the swarm is insecure."""

    name: str
    act: Callable[[Damage], None]
    insecure: bool = False


def _kill(process: str) -> Case:
    def act(damage: Damage) -> None:
        pid = damage.status["processes"][process]["pid"]
        if pid is None:
            raise RuntimeError(f"{process} is not running")
        os.kill(pid, signal.SIGKILL)

    return Case(f"kill-{process}", act)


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


def cases(quick: bool) -> list[Case]:
    """Every case in order, the baseline first."""
    out = [Case("baseline", lambda _damage: None)]
    out += [_kill(p) for p in ("follower3", "leader", "recorder", "vehicle3", "proxy")]
    out += [_fault("loss-30", "--edge", "all", "--drop", "0.3"),
            _fault("delay-100", "--edge", "all", "--delay-ms", "100", "--jitter-ms", "30")]
    out += [_fault(f"cut-{e}", "--edge", e, "--cut-s", "5") for e in (QUICK_EDGES if quick else EDGES)]
    return out + attack_cases()


def stop_swarm_up(up: subprocess.Popen[bytes]) -> None:
    """A ``swarm up`` still running (a case that went wrong): SIGTERM, as Ctrl-C would, then SIGKILL after 20 s."""
    if up.poll() is None:
        up.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            up.wait(timeout=20)
        if up.poll() is None:
            up.kill()


def run_case(case: Case, cfg: argparse.Namespace, out: Path) -> dict[str, Any]:
    """One ``swarm up`` with ``case`` applied at ``cfg.at``; the figures of the result."""
    port = free_port()
    endpoint, run_id = f"tcp/127.0.0.1:{port}", f"chaos-{case.name}-{os.getpid()}"
    argv = [sys.executable, "-m", "sim.cli", "up", "ex2", "--mode", "realtime", "--duration", str(cfg.duration),
            "--out", str(out), "--listen", endpoint, "--run", run_id, "--quiet", "--no-gcs",
            *(["--insecure"] if case.insecure else [])]
    started = time.monotonic()
    reports: dict[str, Any] = {}
    threads: list[threading.Thread] = []
    with (out.parent / f"{case.name}.out").open("w") as log:
        up = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        acted_at: float | None = None
        try:
            acted_at = _act_when_due(case, cfg, endpoint, run_id, up, out, reports, threads)
            code = up.wait(timeout=cfg.duration + 180)
            for thread in threads:
                thread.join(timeout=30)
        finally:
            stop_swarm_up(up)
    result: dict[str, Any] = {"case": case.name, "exit_code": code, "acted_at_s": acted_at,
                              "wall_s": round(time.monotonic() - started, 1)}
    if reports:
        result["attack"] = dict(reports)
    result.update(_judge(out, acted_at if acted_at is not None else cfg.at))
    return result


def _act_when_due(case: Case, cfg: argparse.Namespace, endpoint: str, run_id: str, up: subprocess.Popen[bytes],
                  out: Path, reports: dict[str, Any], threads: list[threading.Thread]) -> float | None:
    """Wait (querying the launcher's status) until every follower is at ``cfg.at``, then act; the run time."""
    keys = KeySpace("swarm", run_id)

    def fault(*args: str) -> int:
        done = subprocess.run([sys.executable, "-m", "sim.cli", "fault", *args, "--router", endpoint, "--run",
                               run_id], cwd=ROOT, capture_output=True, text=True, timeout=30)
        return done.returncode

    deadline = time.monotonic() + 120 + cfg.at * 2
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
                if times and min(times) >= cfg.at:
                    target = Target(endpoint, keys.root, out, not case.insecure, status)
                    case.act(Damage(status, fault, target, reports, threads))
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
    chosen = cases(cfg.quick)
    if cfg.only:
        names = set(cfg.only.split(","))
        if "attacks" in names:
            names |= {"baseline", *(c.name for c in attack_cases())}
        if "host" in names:  # the shared host's attacks (bench.host_attacks) and the baseline
            names |= {"baseline", *(c.name for c in attack_cases(HOST_ATTACKS))}
        chosen = [c for c in cases(False) if c.name in names]
    cfg.out.mkdir(parents=True, exist_ok=True)
    results = []
    for case in chosen:
        result = run_case(case, cfg, cfg.out / case.name)
        results.append(result)
        print(json.dumps({k: v for k, v in result.items() if k != "recorder"}), flush=True)
        (cfg.out / "chaos.json").write_text(json.dumps(results, indent=2) + "\n")
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
