"""The proxy measurement: added latency, offered load, blasts and a py-spy profile."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents import wire
from agents.bus import Bus, KeySpace
from agents.estimate import Estimate
from agents.kinds import Mode
from agents.scenario import load_scenario
from bench.swarm.machine import PROCS, PYTHON, LoadWindow, median, pct, read_cpu_s, wait_for_port
from bench.swarm.profiles import informative_frames, summarize_profile
from bench.swarm.scenarios import generate_scenario
from sim.cli.process import free_port

if TYPE_CHECKING:  # report.py imports this package's figures; Report is only a type here
    from bench.swarm.report import Report


# ---------------------------------------------------------------------------------------------------- proxy
def _estimate_bytes(dim: int, incarnation: int, first_seq: int, count: int) -> list[bytes]:
    """Valid tx/1 estimates (``dim`` states, as the generated scenario) with increasing sequence numbers."""
    rng = np.random.default_rng(7)
    xi, s_hat, delta = rng.normal(size=dim), rng.normal(size=(dim, dim)), np.zeros(dim)
    return [wire.encode_estimate(Estimate(1, 0.001 * k, xi, s_hat, delta), incarnation, first_seq + k, -1)
            for k in range(count)]


def _seq_of_delivery(payload: bytes) -> int:
    inner = wire.peek_kind(payload)[1]["est"]
    return int(wire.peek_kind(inner)[1]["seq"])


def _seq_of_estimate(payload: bytes) -> int:
    return int(wire.peek_kind(payload)[1]["seq"])


def _distribution(values_ms: Sequence[float]) -> dict[str, float]:
    return {"n": len(values_ms), "p50": pct(values_ms, 50), "p90": pct(values_ms, 90), "p99": pct(values_ms, 99),
            "p99.9": pct(values_ms, 99.9), "max": max(values_ms) if values_ms else math.nan,
            "mean": float(np.mean(values_ms)) if values_ms else math.nan}


class ProxyUnderTest:
    """`python -m sim.cli.proxy` alone on a generated 2-follower chain, with a sender and a receiver session."""

    def __init__(self, work: Path, tag: str, model: str) -> None:
        self.scenario = generate_scenario(2, "tree", work / f"proxy-chain2-{model}.toml", model=model,
                                          duration_s=3600.0)
        self.dim = load_scenario(self.scenario).leader_initial_state.shape[0]
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.keys = KeySpace("swarm", f"benchproxy{os.getpid()}{tag}")
        self.argv = [PYTHON, "-m", "sim.cli.proxy", "--scenario", str(self.scenario), "--run", self.keys.run,
                     "--mode", Mode.REALTIME, "--listen", self.endpoint, "--duration", "3600", "--log-level", "WARNING"]
        self.process = PROCS.start(self.argv, work / f"proxy-{tag}.log")
        wait_for_port(self.port, 30.0, lambda: self.process.poll() is None)
        self.sender = Bus(self.endpoint)
        self.receiver = Bus(self.endpoint)
        self.incarnation = 1_000_000 + os.getpid()
        self.next_seq = 1

    def estimates(self, count: int) -> list[bytes]:
        """``count`` fresh valid estimates for tx/1 (sequence numbers continue from the last batch)."""
        batch = _estimate_bytes(self.dim, self.incarnation, self.next_seq, count)
        self.next_seq += count
        return batch

    def admin_stats(self) -> dict[str, Any]:
        """The proxy's counters now (its proxy/faults queryable, op list)."""
        replies = self.receiver.query(self.keys.faults, json.dumps({"op": "list"}).encode(), timeout_s=3.0)
        return json.loads(replies[0][1])["stats"] if replies else {}

    def close(self) -> None:
        """Close both sessions and stop the proxy."""
        for bus in (self.sender, self.receiver):
            with contextlib.suppress(Exception):
                bus.close()
        PROCS.stop(self.process)


CALM_MS = 2.0  # a plain loopback Zenoh hop above this was hit by a machine stall (measured here: p99 ~2 ms)


def _latency(proxy: ProxyUnderTest, samples: int, period_s: float) -> dict[str, Any]:
    """Interleaved paced sends: plain hop (bench key) and proxy path (tx/1 -> rx/2/1), one of each per period."""
    plain_key = f"{proxy.keys.root}/bench/plain"
    tx_key, rx_key = proxy.keys.tx(1), proxy.keys.rx(2, 1)
    arrivals: dict[str, list[tuple[int, bytes]]] = {"plain": [], "proxy": []}
    proxy.receiver.subscribe(plain_key, lambda _k, p: arrivals["plain"].append((time.perf_counter_ns(), p)))
    proxy.receiver.subscribe(rx_key, lambda _k, p: arrivals["proxy"].append((time.perf_counter_ns(), p)))
    # Warm up both paths (declarations, first-sample loss, caches), then forget what arrived.
    for payload in proxy.estimates(200):
        proxy.sender.put(plain_key, payload)
        proxy.sender.put(tx_key, payload)
        time.sleep(0.002)
    time.sleep(0.5)
    for v in arrivals.values():
        v.clear()
    batch = proxy.estimates(samples)
    sent: dict[str, dict[int, int]] = {"plain": {}, "proxy": {}}
    next_at = time.perf_counter()
    for k, payload in enumerate(batch):
        seq = proxy.next_seq - samples + k
        for kind, key in (("plain", plain_key), ("proxy", tx_key)):
            next_at += period_s / 2
            wait = next_at - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            sent[kind][seq] = time.perf_counter_ns()
            proxy.sender.put(key, payload)
    time.sleep(1.0)
    out: dict[str, Any] = {"samples_per_path": samples, "pace_ms": period_s * 1e3}
    by_seq: dict[str, dict[int, float]] = {}
    for kind in ("plain", "proxy"):
        latencies = by_seq.setdefault(kind, {})
        for arrival, payload in list(arrivals[kind]):
            seq = _seq_of_estimate(payload) if kind == "plain" else _seq_of_delivery(payload)
            if seq in sent[kind]:
                latencies[seq] = (arrival - sent[kind][seq]) / 1e6
        out[kind] = _distribution(list(latencies.values()))
        out[kind]["lost"] = samples - len(latencies)
    quantiles = ("p50", "p90", "p99", "p99.9", "mean")
    out["added_ms"] = {q: out["proxy"][q] - out["plain"][q] for q in quantiles}
    # This VM stalls every process for 10-100 ms twice a second (stall_probe): those stalls set both paths' p99.
    # Secondary figure: the same quantiles over the pairs (plain k, proxy k, sent 0.5 ms apart) whose plain hop
    # took under CALM_MS, i.e. with no machine stall at that moment; the proxy's own slow samples stay in.
    calm = [seq for seq, v in by_seq["plain"].items() if v < CALM_MS and seq in by_seq["proxy"]]
    calm_plain = _distribution([by_seq["plain"][q] for q in calm])
    calm_proxy = _distribution([by_seq["proxy"][q] for q in calm])
    out["calm_pairs"] = {"threshold_ms": CALM_MS, "pairs": len(calm), "plain": calm_plain, "proxy": calm_proxy,
                         "added_ms": {q: calm_proxy[q] - calm_plain[q] for q in quantiles}}
    _fresh_receiver(proxy)
    return out


def _counters(proxy: ProxyUnderTest, stop: threading.Event, series: list[tuple[float, int, int]]) -> None:
    """Poll the proxy's own counters (received, forwarded) every 0.25 s until stopped."""
    while not stop.is_set():
        with contextlib.suppress(Exception):
            stats = proxy.admin_stats()
            series.append((time.monotonic(), int(stats.get("received", 0)), int(stats.get("forwarded", 0))))
        stop.wait(0.25)


def _best_window_rate(series: Sequence[tuple[float, int, int]], window_s: float = 1.0) -> float:
    """The largest forwarding rate over any window of at least window_s in a counter series."""
    best = math.nan
    for i, (t0, _, f0) in enumerate(series):
        for t1, _, f1 in series[i + 1:]:
            if t1 - t0 >= window_s:
                rate = (f1 - f0) / (t1 - t0)
                best = rate if math.isnan(best) else max(best, rate)
                break
    return best


def _fresh_receiver(proxy: ProxyUnderTest) -> None:
    """Drop the receiver's subscriptions (a counting callback must not slow the next phase)."""
    proxy.receiver.close()
    proxy.receiver = Bus(proxy.endpoint)


def _blast(proxy: ProxyUnderTest, seconds: float, count: int, receive: bool) -> dict[str, Any]:
    """Send pre-encoded valid estimates on tx/1 as fast as possible; count deliveries and the proxy's counters.

    The sender shares the 2 cores with the proxy, so while it blasts the proxy is starved and queues (its inbox is
    unbounded); the rate that counts is the proxy's best 1-s forwarding rate (its own counters, polled), and at
    the receiver the best 1-s delivery count, both mostly reached while the backlog drains.
    """
    rx_key = proxy.keys.rx(2, 1)
    arrivals: list[int] = []
    if receive:
        proxy.receiver.subscribe(rx_key, lambda _k, _p: arrivals.append(time.perf_counter_ns()))
        time.sleep(0.3)
    batch = proxy.estimates(count)
    before = proxy.admin_stats()
    cpu_before = read_cpu_s(proxy.process.pid)
    series: list[tuple[float, int, int]] = []
    stop = threading.Event()
    poller = threading.Thread(target=_counters, args=(proxy, stop, series), daemon=True)
    poller.start()
    started = time.perf_counter()
    sent = 0
    key = proxy.keys.tx(1)
    for payload in batch:
        proxy.sender.put(key, payload)
        sent += 1
        if sent % 1000 == 0 and time.perf_counter() - started > seconds:
            break
    send_s = time.perf_counter() - started
    # Drain: wait until the proxy's forwarded counter stops moving for 1 s.
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        time.sleep(0.25)
        recent = [f for t, _, f in series if t > time.monotonic() - 1.0]
        if len(recent) >= 3 and recent[0] == recent[-1] and recent[-1] > before.get("forwarded", 0):
            break
    stop.set()
    poller.join()
    after = proxy.admin_stats()
    cpu_after = read_cpu_s(proxy.process.pid)
    forwarded = after.get("forwarded", 0) - before.get("forwarded", 0)
    # The sender shares the 2 cores with the proxy, so wall-clock rates measure the pair; the proxy's own CPU
    # time per forwarded message is what it would sustain on a core of its own (the two admin queries and the
    # status publication are included, so this slightly undercounts the rate).
    proxy_cpu_s = (cpu_after - cpu_before) if cpu_before is not None and cpu_after is not None else math.nan
    moving = [t for (t, _, f), (_, _, f_prev) in zip(series[1:], series[:-1], strict=True) if f != f_prev]
    drained_s = (max(moving) - min(moving) + 0.25) if moving else math.nan
    out: dict[str, Any] = {
        "sent": sent, "send_s": send_s, "send_rate_per_s": sent / send_s,
        "proxy_received": after.get("received", 0) - before.get("received", 0), "proxy_forwarded": forwarded,
        "proxy_rejected": {k: v - before.get("rejected", {}).get(k, 0) for k, v in after.get("rejected", {}).items()},
        "proxy_forward_rate_best_1s": _best_window_rate(series),
        "proxy_forward_rate_mean": forwarded / drained_s if drained_s and drained_s > 0 else math.nan,
        "forwarding_span_s": drained_s,
        "proxy_cpu_s": proxy_cpu_s,
        "proxy_cpu_us_per_forward": proxy_cpu_s / forwarded * 1e6 if forwarded else math.nan,
        "proxy_forwards_per_cpu_s": forwarded / proxy_cpu_s if proxy_cpu_s and proxy_cpu_s > 0 else math.nan,
    }
    if receive:
        _fresh_receiver(proxy)
        out["receiver_deliveries"] = len(arrivals)
        if len(arrivals) > 1:
            per_second: dict[int, int] = {}
            for a in arrivals:
                k = int((a - arrivals[0]) / 1e9)
                per_second[k] = per_second.get(k, 0) + 1
            seconds_seen = [per_second.get(k, 0) for k in range(max(per_second) + 1)]
            out["receiver_per_second"] = seconds_seen
            full = seconds_seen[:-1] or seconds_seen  # the last second is partial
            out["receiver_rate_best_1s"] = float(max(full))
    return out


def _offered(proxy: ProxyUnderTest, rates: Sequence[float], seconds: float) -> list[dict[str, Any]]:
    """Paced sending at each offered rate: is every message delivered, without a growing backlog?

    A rate is sustained when the sender achieved it (>= 90 %) and the receiver got >= 99 % of what was sent
    within 1 s after the last send. The proxy's own backlog (received - forwarded) at the end is reported too.
    """
    rx_key = proxy.keys.rx(2, 1)
    out = []
    for rate in rates:
        arrivals: list[int] = []
        proxy.receiver.subscribe(rx_key, lambda _k, _p, sink=arrivals: sink.append(time.perf_counter_ns()))
        time.sleep(0.3)
        arrivals.clear()
        batch = proxy.estimates(int(rate * seconds))
        before = proxy.admin_stats()
        key = proxy.keys.tx(1)
        started = time.perf_counter()
        sent = 0
        while sent < len(batch):
            due = min(len(batch), int(rate * (time.perf_counter() - started)) + 1)
            while sent < due:
                proxy.sender.put(key, batch[sent])
                sent += 1
            time.sleep(0.001)
        send_s = time.perf_counter() - started
        at_end = proxy.admin_stats()
        time.sleep(1.0)
        delivered = len(arrivals)
        after = proxy.admin_stats()
        _fresh_receiver(proxy)
        backlog = (at_end.get("received", 0) - before.get("received", 0)) - (
            at_end.get("forwarded", 0) - before.get("forwarded", 0))
        achieved = sent / send_s
        row = {
            "offered_per_s": rate, "achieved_send_per_s": achieved, "sent": sent, "delivered_within_1s": delivered,
            "backlog_at_end": backlog, "proxy_forwarded": after.get("forwarded", 0) - before.get("forwarded", 0),
        }
        # The proxy's inbox backlog alone is not enough: samples also wait in Zenoh for the callback thread.
        row["sustained"] = achieved >= 0.9 * rate and delivered >= 0.99 * sent
        out.append(row)
        # Let a backlog drain before the next step, so each rate starts from an empty inbox.
        deadline, last = time.monotonic() + 60.0, -1
        while time.monotonic() < deadline:
            forwarded = proxy.admin_stats().get("forwarded", 0)
            if forwarded == last:
                break
            last = forwarded
            time.sleep(0.3)
        if not row["sustained"] and len(out) >= 2 and not out[-2]["sustained"]:
            break  # two failures in a row: the ceiling is below
    return out


def _profile(proxy: ProxyUnderTest, seconds: float, out_dir: Path, gil: bool) -> dict[str, Any]:
    """py-spy the proxy while it forwards a blast and drains it (not a measured run: sampling perturbs it).

    ``gil``: sample only the thread holding the GIL (py-spy --gil), the serial resource of a Python proxy;
    otherwise every thread (the loop, and Zenoh's pyo3 callback threads).
    """
    py_spy = Path(PYTHON).parent / "py-spy"
    if not py_spy.exists():
        return {"error": "py-spy not installed"}
    raw = out_dir / f"proxy-pyspy{'-gil' if gil else ''}.txt"
    argv = [str(py_spy), "record", "-p", str(proxy.process.pid), "-f", "raw", "-o", str(raw),
            "--duration", str(int(seconds)), "--rate", "200", "--threads", *(["--gil"] if gil else [])]
    spy = PROCS.start(argv, out_dir / "py-spy.log")
    time.sleep(1.0)  # let py-spy attach
    # A short blast: most of the profile is the proxy draining its backlog alone (the sender is done).
    blast = _blast(proxy, seconds * 0.3, 400_000, receive=False)
    with contextlib.suppress(subprocess.TimeoutExpired):
        spy.wait(timeout=seconds + 20)
    PROCS.stop(spy)
    summary = summarize_profile(raw) if raw.exists() else {"error": f"no profile; see {out_dir / 'py-spy.log'}"}
    return {"argv": argv, "raw": str(raw), "blast_while_profiled": blast, **summary}



def bench_proxy(cfg: argparse.Namespace, work: Path, report: Report) -> dict[str, Any]:
    """The proxy alone: added latency, sustained and best forwarding rates, and its profile."""
    samples = 1000 if cfg.quick else 5000
    blast_s = 2.0 if cfg.quick else 4.0
    repeats = 1 if cfg.quick else cfg.repeats
    rates = (5e3, 10e3, 20e3) if cfg.quick else (5e3, 10e3, 15e3, 20e3, 25e3, 30e3, 40e3, 50e3, 60e3)
    result: dict[str, Any] = {"latency": [], "offered": [], "blast_with_receiver": [], "blast_proxy_only": []}
    for k in range(repeats):
        proxy = None
        try:
            proxy = ProxyUnderTest(work, f"r{k}", cfg.model)
            result["argv"] = proxy.argv
            load = LoadWindow()
            lat = _latency(proxy, samples, 0.001)
            lat["load"] = load.finish()
            result["latency"].append(lat)
            report.line(f"  latency #{k + 1}: plain p50/p99 {lat['plain']['p50']:.3f}/{lat['plain']['p99']:.3f} ms, "
                        f"proxy p50/p99 {lat['proxy']['p50']:.3f}/{lat['proxy']['p99']:.3f} ms, added p50/p99 "
                        f"{lat['added_ms']['p50']:.3f}/{lat['added_ms']['p99']:.3f} ms (lost plain "
                        f"{lat['plain']['lost']}, proxy {lat['proxy']['lost']}); calm pairs "
                        f"({lat['calm_pairs']['pairs']} with plain < {CALM_MS} ms) added p50/p99 "
                        f"{lat['calm_pairs']['added_ms']['p50']:.3f}/{lat['calm_pairs']['added_ms']['p99']:.3f} ms, "
                        f"proxy p99 {lat['calm_pairs']['proxy']['p99']:.3f} ms; busy {lat['load']['cpu_busy_pct']}%")
            load = LoadWindow()
            sweep = _offered(proxy, rates, 1.5 if cfg.quick else 3.0)
            sustained = max((r["offered_per_s"] for r in sweep if r["sustained"]), default=0.0)
            result["offered"].append({"steps": sweep, "max_sustained_per_s": sustained, "load": load.finish()})
            report.line(f"  offered load #{k + 1}: " + ", ".join(
                f"{r['offered_per_s'] / 1e3:.0f}k->{r['delivered_within_1s'] / max(1, r['sent']) * 100:.0f}%"
                f"{'' if r['sustained'] else ' (not sustained)'}" for r in sweep)
                + f"; max sustained {sustained:.0f}/s; busy {result['offered'][-1]['load']['cpu_busy_pct']}%")
            for receive, name in ((True, "blast_with_receiver"), (False, "blast_proxy_only")):
                load = LoadWindow()
                blast = _blast(proxy, blast_s, int(blast_s * 150_000), receive=receive)
                blast["load"] = load.finish()
                result[name].append(blast)
                report.line(
                    f"  blast {'with receiver' if receive else 'no receiver'} #{k + 1}: sent {blast['sent']} at "
                    f"{blast['send_rate_per_s']:.0f}/s; proxy forwarded {blast['proxy_forwarded']} (best 1 s "
                    f"{blast['proxy_forward_rate_best_1s']:.0f}/s, mean {blast['proxy_forward_rate_mean']:.0f}/s over "
                    f"{blast['forwarding_span_s']:.1f} s)"
                    + (f"; receiver best 1 s {blast.get('receiver_rate_best_1s', math.nan):.0f}/s" if receive else "")
                    + f"; rejected {blast['proxy_rejected'] or 0}; "
                    f"proxy CPU {blast['proxy_cpu_us_per_forward']:.1f} us per forward = "
                    f"{blast['proxy_forwards_per_cpu_s']:.0f} per CPU-second; "
                    f"busy {blast['load']['cpu_busy_pct']}%")
        except Exception as exc:
            report.failure(f"proxy repeat {k}", exc)
        finally:
            if proxy is not None:
                proxy.close()
    if cfg.profile:
        for gil in (False, True):
            proxy = None
            try:
                proxy = ProxyUnderTest(work, f"prof{int(gil)}", cfg.model)
                prof = _profile(proxy, 6.0 if cfg.quick else 10.0, cfg.out, gil)
                result["profile_gil" if gil else "profile"] = prof
                if "self_pct" in prof:
                    report.line(f"  py-spy of the proxy draining a blast ({prof['samples']} samples, "
                                f"{'GIL holder only' if gil else 'all threads'}): self")
                    for name, share in prof["self_pct"][:10]:
                        report.line(f"      {share:5.1f}%  {name}")
                    report.line("    inclusive:")
                    for name, share in informative_frames(prof["inclusive_pct"])[:10]:
                        report.line(f"      {share:5.1f}%  {name}")
            except Exception as exc:
                report.failure(f"proxy profile (gil={gil})", exc)
            finally:
                if proxy is not None:
                    proxy.close()
    lat = result["latency"]
    result["median"] = {
        "plain_p50_ms": median(r["plain"]["p50"] for r in lat), "plain_p99_ms": median(r["plain"]["p99"] for r in lat),
        "proxy_p50_ms": median(r["proxy"]["p50"] for r in lat), "proxy_p99_ms": median(r["proxy"]["p99"] for r in lat),
        "added_p50_ms": median(r["added_ms"]["p50"] for r in lat),
        "added_p99_ms": median(r["added_ms"]["p99"] for r in lat),
        "calm_added_p50_ms": median(r["calm_pairs"]["added_ms"]["p50"] for r in lat),
        "calm_added_p99_ms": median(r["calm_pairs"]["added_ms"]["p99"] for r in lat),
        "calm_proxy_p99_ms": median(r["calm_pairs"]["proxy"]["p99"] for r in lat),
        "max_sustained_per_s": median(o["max_sustained_per_s"] for o in result["offered"]),
        "receiver_best_1s_per_s": median(b.get("receiver_rate_best_1s", math.nan)
                                         for b in result["blast_with_receiver"]),
        "forward_best_1s_proxy_only_per_s": median(b["proxy_forward_rate_best_1s"]
                                                   for b in result["blast_proxy_only"]),
        "send_rate_per_s": median(b["send_rate_per_s"] for b in result["blast_proxy_only"]),
        "forwards_per_cpu_s": median(b["proxy_forwards_per_cpu_s"] for b in result["blast_proxy_only"]),
    }
    return result
