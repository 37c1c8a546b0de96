"""`python -m bench.ceilings`: the measurements and the table of ceilings (the package docstring says what each is)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import bench.ceilings
from agents.kinds import Mode
from bench.swarm.machine import read_cpu_s
from sim.cli.process import free_port

PYTHON = sys.executable
ROOT = Path(__file__).resolve().parents[2]
TARGETS = {"followers": 100, "lockstep_x_real_time": 10.0, "relay_msgs_per_s": 50_000}
EX2_PARTICIPANTS = 6  # the leader and Example 2's five followers
EX2_STEP_S = 0.02


# ------------------------------------------------------------------------------------------------ harness
class Group:
    """Child processes of this script, each in its own session; all killed on exit."""

    def __init__(self) -> None:
        self.children: list[subprocess.Popen[str]] = []

    def start(self, *args: str) -> subprocess.Popen[str]:
        """Start the role ``args[0]`` (``bench.ceilings.roles``) with the rest as its arguments."""
        # -m from the repository root: the child imports bench and the project's packages as this process does.
        child = subprocess.Popen([PYTHON, "-m", "bench.ceilings.roles", *args], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
        self.children.append(child)
        return child

    def kill_all(self) -> None:
        """SIGKILL every child's process group and reap it."""
        for child in self.children:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.wait(timeout=5)


def expect_ready(child: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """Wait for the child's ``ready`` line."""
    assert child.stdout is not None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = child.stdout.readline()
        if line.strip() == "ready":
            return
        if not line and child.poll() is not None:
            raise RuntimeError(f"a child exited with {child.returncode} before it was ready")
    raise RuntimeError("a child was not ready in time")


def last_json(child: subprocess.Popen[str], timeout_s: float = 60.0) -> dict[str, Any]:
    """The last JSON line a child prints before it exits (closing its stdin: a router role ends then)."""
    out, _ = child.communicate(timeout=timeout_s)
    lines = [line for line in out.splitlines() if line.startswith("{")]
    if not lines:
        raise RuntimeError(f"a child printed no result (exit {child.returncode})")
    return json.loads(lines[-1])


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process that must still be running (``swarm.read_cpu_s``)."""
    seconds = read_cpu_s(pid)
    if seconds is None:
        raise RuntimeError(f"process {pid} exited while it was being measured")
    return seconds


def free_endpoint() -> str:
    """A loopback TCP Zenoh endpoint on a port free now."""
    return f"tcp/127.0.0.1:{free_port()}"


def cores() -> int:
    """The cores this process may run on (its affinity, not the machine's count)."""
    return len(os.sched_getaffinity(0))


# ------------------------------------------------------------------------------------------------ measurements
def follower_math_ms_per_s(step_s: float, seconds: float = 15.0, followers: int = 10) -> float:
    """CPU ms per follower per simulated second of the reference simulation on the scale scenario (warm)."""
    from agents.scenario import load_scenario
    from bench.swarm.scenarios import generate_scenario
    from sim.world.reference import ClosedLoop

    with tempfile.TemporaryDirectory() as tmp:
        scenario = load_scenario(generate_scenario(followers, "tree", Path(tmp) / "tree.toml",
                                                   observer_step_s=step_s))
    loop = ClosedLoop(scenario, seed=1)
    loop.start()
    started = time.process_time()
    while loop.t_s < seconds - 1e-9:
        loop.step()
    return (time.process_time() - started) * 1000.0 / (followers * seconds)


def measure_followers(n: int, seconds: float, *, lean: bool, step_s: float = 0.05) -> dict[str, Any]:
    """N null (or lean) followers for ``seconds`` after a start-up allowance; CPU sampled mid-run."""
    from bench.swarm.scenarios import generate_scenario

    group = Group()
    tmp = tempfile.TemporaryDirectory()
    try:
        scenario = generate_scenario(n, "tree", Path(tmp.name) / "tree.toml", observer_step_s=step_s)
        endpoint = free_endpoint()
        router = group.start("router", endpoint)
        expect_ready(router)
        # Every child imported, connected (and, lean, its NLP built) before the first tick.
        start_at = time.time() + 3.0 + (0.4 if lean else 0.12) * n
        followers = [group.start("lean", endpoint, str(i), str(scenario), repr(start_at), repr(seconds)) if lean
                     else group.start("follower", endpoint, str(i), str(step_s), repr(start_at), repr(seconds))
                     for i in range(1, n + 1)]
        time.sleep(max(0.0, start_at - time.time()) + min(3.0, seconds / 4))
        window = max(5.0, seconds / 2)
        pids = [f.pid for f in followers]
        before = {pid: cpu_s(pid) for pid in pids}
        router_before, wall_before = cpu_s(router.pid), time.perf_counter()
        time.sleep(window)
        wall = time.perf_counter() - wall_before
        per = sorted((cpu_s(pid) - before[pid]) * 1000.0 / wall for pid in pids)
        router_ms = (cpu_s(router.pid) - router_before) * 1000.0 / wall
        results = [last_json(f, timeout_s=seconds + 60) for f in followers]
        return {
            "n": n, "kind": "lean" if lean else "null", "step_s": step_s, "window_s": wall,
            "solves": sum(r.get("solves", 0) for r in results), "missed": sum(r.get("missed", 0) for r in results),
            "follower_cpu_ms_per_s": {"median": per[len(per) // 2], "min": per[0], "max": per[-1],
                                      "mean": sum(per) / len(per)},
            "router_cpu_ms_per_s": router_ms,
            "late_ticks": sum(r["late"] for r in results), "ticks": sum(r["ticks"] for r in results),
            "all_received": all(r["received"] for r in results if r["id"] > 1),
        }
    finally:
        group.kill_all()
        tmp.cleanup()


def measure_lockstep(ticks: int, *, lean: bool) -> dict[str, Any]:
    """Example 2's participants through a barrier hub, as null processes (start-up and messaging CPU per tick)
    or lean ones (the product's math on Example 2, its estimates routed along the graph)."""
    group = Group()
    try:
        endpoint = free_endpoint()
        ex2 = str(ROOT / "deploy" / "scenarios" / "ex2.toml")
        hub = group.start("hub", endpoint, str(EX2_PARTICIPANTS), str(ticks), *([ex2] if lean else []))
        expect_ready(hub)
        spawned = time.time()
        participants = [group.start("lean_participant", endpoint, str(i), ex2) if lean
                        else group.start("participant", endpoint, str(i)) for i in range(EX2_PARTICIPANTS)]
        assert hub.stdout is not None
        alive_at = json.loads(hub.stdout.readline())["t"]
        before = sum(cpu_s(p.pid) for p in participants)
        done = json.loads(hub.stdout.readline())
        after = sum(cpu_s(p.pid) for p in participants)
        messaging_cpu_s = after - before + done["hub_cpu_s"]
        for p in participants:
            p.wait(timeout=30)
        return {
            "kind": "lean" if lean else "null", "participants": EX2_PARTICIPANTS, "ticks": ticks,
            "startup_s": alive_at - spawned,
            "ticking_wall_s": done["wall_s"], "messaging_cpu_ms_per_tick": messaging_cpu_s * 1000.0 / ticks,
            "messaging_cpu_s": messaging_cpu_s,
        }
    finally:
        group.kill_all()


def example2_compute_cpu_s() -> float:
    """CPU seconds of the reference simulation of Example 2 over 60 s (the math of a lockstep run, one process)."""
    from agents.scenario import load_scenario
    from sim.world.reference import ClosedLoop

    loop = ClosedLoop(load_scenario(ROOT / "deploy" / "scenarios" / "ex2.toml"), seed=1)
    loop.start()
    started = time.process_time()
    while loop.t_s < 60.0 - 1e-9:
        loop.step()
    return time.process_time() - started


def measure_product_lockstep(ticks: int) -> dict[str, Any]:
    """The product in the same run: ``swarm up ex2 --mode lockstep --vehicles plant`` (bench.swarm's phases)."""
    from bench.swarm.machine import PROCS
    from bench.swarm.runs import phases, run_swarm_up

    duration_s = ticks * EX2_STEP_S
    with tempfile.TemporaryDirectory() as tmp:
        try:
            run = run_swarm_up("ex2", Path(tmp) / "up", ["--mode", Mode.LOCKSTEP, "--duration", repr(duration_s),
                                                         "--vehicles", "plant"], timeout_s=600)
        finally:
            PROCS.stop_all()
        if run.code != 0 or run.error:
            raise RuntimeError(f"swarm up exited {run.code} {run.error}")
        return phases(run, duration_s)


def measure_relay(seconds: float, through_hub: bool) -> dict[str, Any]:
    """A blasting sender and a counting receiver, through a re-publishing hub or through a plain router."""
    group = Group()
    try:
        endpoint = free_endpoint()
        middle = group.start("relay" if through_hub else "router", endpoint)
        expect_ready(middle)
        receiver = group.start("receiver", endpoint, "null/rx/2/1" if through_hub else "null/tx/1",
                               repr(seconds + 3.0))
        expect_ready(receiver)
        cpu_before = cpu_s(middle.pid)
        sender = group.start("sender", endpoint, repr(seconds))
        sent = last_json(sender, timeout_s=seconds + 60)
        got = last_json(receiver, timeout_s=seconds + 60)
        hub_cpu = cpu_s(middle.pid) - cpu_before
        forwarded = last_json(middle, timeout_s=30).get("forwarded") if through_hub else None
        return {
            "through": "re-publishing hub" if through_hub else "plain router", "seconds": seconds,
            "send_rate_per_s": sent["rate_per_s"], "received": got["received"],
            "receiver_best_1s_per_s": got["best_1s_per_s"], "middle_cpu_s": hub_cpu, "forwarded": forwarded,
            "hub_cpu_us_per_forward": hub_cpu * 1e6 / forwarded if forwarded else None,
        }
    finally:
        group.kill_all()


# ------------------------------------------------------------------------------------------------ main
def _cpu_line(m: dict[str, Any]) -> str:
    c = m["follower_cpu_ms_per_s"]
    line = (f"{m['n']} {m['kind']} followers: CPU per process median {c['median']:.1f} ms/s (min {c['min']:.1f}, "
            f"max {c['max']:.1f}), router {m['router_cpu_ms_per_s']:.0f} ms/s, late ticks {m['late_ticks']} of "
            f"{m['ticks']}")
    if m["kind"] == "lean":
        line += f", MPC decisions missed {m['missed']} of {m['solves']} ({100.0 * m['missed'] / m['solves']:.1f} %)"
    return line


def run(only: str | None, followers: int, seconds: float, ticks: int) -> dict[str, Any]:
    """Every measurement asked for; prints each as it is taken and returns the figures."""
    n_cores = cores()
    out: dict[str, Any] = {"cores": n_cores, "targets": TARGETS}
    verdicts: list[tuple[str, str, str]] = []
    if only in (None, "followers"):
        null = measure_followers(followers, seconds, lean=False)
        print("followers: " + _cpu_line(null), flush=True)
        math_ms = follower_math_ms_per_s(null["step_s"])
        ceiling = (n_cores * 1000.0 - null["router_cpu_ms_per_s"]) / (null["follower_cpu_ms_per_s"]["median"] + math_ms)
        print(f"followers: a follower's math in one process, back to back (reference, warm caches) {math_ms:.1f} ms "
              f"per simulated s -> at most {ceiling:.0f} followers at 100 % of {n_cores} cores", flush=True)
        lean = [measure_followers(n, seconds, lean=True) for n in sorted({max(1, followers // 2), followers})]
        for m in lean:
            print("followers: " + _cpu_line(m), flush=True)
        out["followers"] = {"null": null, "math_ms_per_s": math_ms, "ceiling_followers_from_null": ceiling,
                            "lean": lean}
        worst = lean[-1]
        verdicts.append((f"lean followers at N = {worst['n']}: MPC decisions missed",
                         f"{100.0 * worst['missed'] / max(1, worst['solves']):.1f} %",
                         f"0 % at N >= {TARGETS['followers']}"))
    if only in (None, "lockstep"):
        null = measure_lockstep(ticks, lean=False)
        compute = example2_compute_cpu_s() * ticks / 3000
        simulated_s = ticks * EX2_STEP_S
        bound = null["startup_s"] + (null["messaging_cpu_s"] + compute) / n_cores
        print(f"lockstep: {EX2_PARTICIPANTS} null participants, {ticks} ticks: start-up {null['startup_s']:.2f} s, "
              f"barrier ticking {null['ticking_wall_s']:.2f} s, messaging CPU {null['messaging_cpu_ms_per_tick']:.2f} "
              f"ms per tick; Example 2's math in one process {compute:.2f} CPU-s -> a run takes >= {bound:.2f} s "
              f"({simulated_s / bound:.1f}x real time) with perfect overlap, no vehicles, no results", flush=True)
        lean = measure_lockstep(ticks, lean=True)
        print(f"lockstep: {EX2_PARTICIPANTS} lean participants (Example 2's math), {ticks} ticks: start-up "
              f"{lean['startup_s']:.2f} s, ticking {lean['ticking_wall_s']:.2f} s "
              f"({simulated_s / lean['ticking_wall_s']:.1f}x real time on ticking alone), CPU "
              f"{lean['messaging_cpu_ms_per_tick']:.2f} ms per tick", flush=True)
        product = measure_product_lockstep(ticks)
        print(f"lockstep: the product, swarm up ex2 --mode lockstep --vehicles plant: total "
              f"{product['total_wall_s']:.2f} s ({product.get('total_ratio', float('nan')):.1f}x), ticking "
              f"{product.get('ticking_s', float('nan')):.2f} s ({product.get('ticking_ratio', float('nan')):.1f}x): "
              f"ticking {product.get('ticking_s', float('nan')) / lean['ticking_wall_s']:.2f}x the lean run's",
              flush=True)
        out["lockstep"] = {"null": null, "reference_compute_cpu_s": compute, "null_lower_bound_total_s": bound,
                           "null_ceiling_x_real_time": simulated_s / bound, "lean": lean,
                           "lean_x_real_time_start_up_and_ticking":
                               simulated_s / (lean["startup_s"] + lean["ticking_wall_s"]),
                           "product": product}
        verdicts.append(("lean lockstep Example 2 (plants), x real time: start-up + ticking",
                         f"{out['lockstep']['lean_x_real_time_start_up_and_ticking']:.1f}x",
                         f">= {TARGETS['lockstep_x_real_time']:.0f}x total"))
    if only in (None, "relay"):
        plain = measure_relay(seconds / 3, through_hub=False)
        hub = measure_relay(seconds / 3, through_hub=True)
        out["relay"] = {"plain": plain, "hub": hub, "ceiling_msgs_per_s": hub["receiver_best_1s_per_s"]}
        print(f"relay: plain hop best 1 s {plain['receiver_best_1s_per_s']:.0f}/s (sender "
              f"{plain['send_rate_per_s']:.0f}/s); through a re-publishing Python hub "
              f"{hub['receiver_best_1s_per_s']:.0f}/s (sender "
              f"{hub['send_rate_per_s']:.0f}/s, hub {hub['hub_cpu_us_per_forward'] or float('nan'):.1f} us of CPU "
              f"per forward)", flush=True)
        verdicts.append(("null Python hub, forwards/s (best 1 s at the receiver)",
                         f"{hub['receiver_best_1s_per_s']:.0f}", f">= {TARGETS['relay_msgs_per_s']}"))
    print("")
    width = max((len(v[0]) for v in verdicts), default=10)
    print(f"{'ceiling on this machine':<{width}}  {'measured':<10} target")
    for figure, measured, target in verdicts:
        print(f"{figure:<{width}}  {measured:<10} {target}")
    out["verdicts"] = [dict(zip(("figure", "measured", "target"), v, strict=True)) for v in verdicts]
    return out


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    parser = argparse.ArgumentParser(prog="python -m bench.ceilings",
                                     description=(bench.ceilings.__doc__ or "").split("\n\n")[0])
    parser.add_argument("--only", choices=("followers", "lockstep", "relay"))
    parser.add_argument("--followers", type=int, default=100,
                        help="followers to run (default 100; lean ones also at half that)")
    parser.add_argument("--seconds", type=float, default=24.0, help="length of the follower and relay runs")
    parser.add_argument("--ticks", type=int, default=3000, help="lockstep ticks (3000 = Example 2's 60 s)")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    return parser




def main(argv: Sequence[str] | None = None) -> int:
    """Take the measurements asked for, print the table and optionally write the figures as JSON."""
    cfg = build_parser().parse_args(argv)
    figures = run(cfg.only, cfg.followers, cfg.seconds, cfg.ticks)
    if cfg.json:
        cfg.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
