"""Harnesses of ``agents/wire.py``'s decoders: estimates, deliveries, clock, reports, peek_kind."""

from __future__ import annotations

import random
from typing import Any

import msgpack
import numpy as np

from agents import wire
from agents.errors import WireError
from agents.estimate import Estimate
from bench.fuzz.core import Mutator, SurfaceReport, finite_tree, variant

# ------------------------------------------------------------------------------------------------ wire

RN = 6  # Example 2's r n


def _estimate_map(rng: random.Random, seq: int, src: int = 2) -> dict[str, Any]:
    values = np.array([rng.uniform(-5, 5) for _ in range(RN + RN * RN + RN)])
    est = Estimate(src, 0.02 * seq, values[:RN], values[RN:RN + RN * RN].reshape(RN, RN), values[-RN:])
    return msgpack.unpackb(wire.encode_estimate(est, 7, seq, seq), raw=False)


def fuzz_wire_estimate(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """EstimateDecoder.decode on tx/2 with Example 2's shapes."""
    m = Mutator(rng)
    for k in range(n):
        if k % 200 == 0:  # a new receiver: one accepted forged sequence makes every later one stale
            decoder = wire.EstimateDecoder(RN, max_incarnation=2**62, max_sequence=2**62)
        data = variant(m, _estimate_map(rng, k + 1), wire.with_checksum)
        report.inputs += 1
        try:
            got = decoder.decode(data, 2)
        except WireError as exc:
            report.reject(exc.reason)
            continue
        except Exception as exc:
            report.fail(f"wire.EstimateDecoder({RN}).decode(bytes.fromhex({data.hex()!r}), 2)", exc)
            continue
        report.accepted += 1
        e = got.estimate
        if not (finite_tree([e.stamp_s, e.leader_state_estimate, e.dynamics_matrix_estimate,
                              e.displacement_estimate])):
            report.non_finite["estimate"] += 1


def fuzz_wire_delivery(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """decode_delivery on rx/1/2 (the edge 2-1), the embedded estimate mutated too."""
    m = Mutator(rng)
    for k in range(n):
        if k % 200 == 0:  # a new receiver: one accepted forged sequence makes every later one stale
            decoder = wire.EstimateDecoder(RN, max_incarnation=2**62, max_sequence=2**62)
        inner = msgpack.packb(_estimate_map(rng, k + 1), use_bin_type=True)
        if rng.random() < 0.3:
            inner = variant(m, _estimate_map(rng, k + 1), wire.with_checksum)
        valid = msgpack.unpackb(wire.encode_delivery("2-1", rng.uniform(0.1, 3.0), 0.02 * k, inner), raw=False)
        data = variant(m, valid)
        report.inputs += 1
        try:
            got = wire.decode_delivery(data, decoder, 2, 1, max_weight=10.0)
        except WireError as exc:
            report.reject(exc.reason)
            continue
        except Exception as exc:
            report.fail(f"wire.decode_delivery(bytes.fromhex({data.hex()!r}), wire.EstimateDecoder({RN}), 2, 1)", exc)
            continue
        report.accepted += 1
        e = got.estimate.estimate
        if not finite_tree([got.weight, got.forward_s, e.stamp_s, e.leader_state_estimate,
                             e.dynamics_matrix_estimate, e.displacement_estimate]):
            report.non_finite["delivery"] += 1


def fuzz_wire_clock(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """decode_clock with a run of 1500 ticks."""
    m = Mutator(rng)
    for k in range(n):
        rx = {str(j): [msgpack.packb(_estimate_map(rng, k + 1, j))] for j in range(rng.randrange(3))}
        valid = msgpack.unpackb(wire.encode_clock(k % 1600, 0.02 * k, 5, rx, end=rng.random() < 0.05), raw=False)
        data = variant(m, valid)
        report.inputs += 1
        try:
            clock = wire.decode_clock(data, 1500)
        except WireError as exc:
            report.reject(exc.reason)
            continue
        except Exception as exc:
            report.fail(f"wire.decode_clock(bytes.fromhex({data.hex()!r}), 1500)", exc)
            continue
        report.accepted += 1
        ok = (isinstance(clock.tick, int) and (clock.end or 0 <= clock.tick <= 1500)
              and all(isinstance(d, bytes) for v in clock.deliveries.values() for d in v))
        if not ok:
            report.non_finite["clock fields"] += 1


def status_map(rng: random.Random, agent: int, t_s: float) -> dict[str, Any]:
    """A valid follower status as a wire map (every field the launcher and the recorder read)."""
    def vec(size: int) -> list[float]:
        return [rng.uniform(-3, 3) for _ in range(size)]

    body = {
        "agent": agent, "t": t_s, "tick": round(t_s / 0.02), "pid": 4242, "instant": t_s, "x": vec(RN),
        "xi": vec(RN), "S": vec(RN * RN), "D": vec(RN), "u": vec(4), "source": rng.choice(("mpc", "fallback")),
        "lift_off": False, "solve_ms": 1.2, "solve_cpu_ms": 1.1, "sliding": 0.3, "feasible": True, "cS": 1.5, "cD": 1.2,
        "weights": {"0-1": 1.0}, "received": 10, "rejected": {"stale": 1}, "fallbacks": 0, "missed_deadlines": 0,
        "late_ticks": 0, "superseded": 0, "silent_s": 0.0,
        "vehicle": {"kind": "sim", "mode": "OFFBOARD", "armed": True, "lost": False},
    }
    return {"v": wire.VERSION, "k": "status", **body}


def counters_map(agent: int, t_s: float) -> dict[str, Any]:
    """A valid counters report of ``agent`` (0: the leader's fields) as a wire map."""
    fields = wire.LEADER_COUNTER_FIELDS if agent == 0 else wire.COUNTER_FIELDS
    body = {name: (t_s if kind == wire.NUMBER else True if kind == wire.FLAG else {"stale": 2}
                   if kind == wire.COUNTS else agent if name == "agent" else 3) for name, kind in fields.items()}
    return {"v": wire.VERSION, "k": "counters", **body}


def fuzz_wire_report(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """peek_kind then check_report (status and counters schemas) on status/1."""
    m = Mutator(rng)
    shape = wire.ReportShape(RN, 4)
    for _ in range(n):
        is_status = rng.random() < 0.6
        valid = status_map(rng, 1, rng.uniform(0, 30)) if is_status else counters_map(1, rng.uniform(0, 30))
        fields = wire.STATUS_FIELDS if is_status else wire.COUNTER_FIELDS
        data = variant(m, valid)
        report.inputs += 1
        try:
            _, obj = wire.peek_kind(data)
            why = wire.check_report(obj, fields, shape, 1)
        except WireError as exc:
            report.reject(exc.reason)
            continue
        except Exception as exc:
            report.fail(f"wire.check_report(wire.peek_kind(bytes.fromhex({data.hex()!r}))[1], "
                        f"wire.{'STATUS' if is_status else 'COUNTER'}_FIELDS, wire.ReportShape({RN}, 4), 1)", exc)
            continue
        if why is not None:
            words = why.split()
            report.reject(f"invalid field: {words[1]}" if words[0] == "field" else f"missing field: {words[2]}"
                          if words[0] == "no" else "agent not the key's")
            continue
        report.accepted += 1
        typed = [obj[name] for name, kind in fields.items() if kind != wire.MAP]
        if not finite_tree(typed):
            report.non_finite["report field"] += 1


def fuzz_wire_peek(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """peek_kind on anything: every message kind, mutated, and random bytes."""
    m = Mutator(rng)
    for k in range(n):
        valid = rng.choice((_estimate_map(rng, k + 1), status_map(rng, 1, 1.0), counters_map(0, 1.0),
                            {"v": 1, "k": rng.choice(("join", "health", "proxy", "event")), "src": 1}))
        data = variant(m, valid)
        report.inputs += 1
        try:
            kind, obj = wire.peek_kind(data)
        except WireError as exc:
            report.reject(exc.reason)
            continue
        except Exception as exc:
            report.fail(f"wire.peek_kind(bytes.fromhex({data.hex()!r}))", exc)
            continue
        report.accepted += 1
        if not isinstance(kind, str) or not isinstance(obj, dict):
            report.non_finite["kind"] += 1
