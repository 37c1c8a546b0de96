"""Fuzz harnesses for every input surface: what arrives from the network, a file or a radio must be refused cleanly.

Surfaces (each fed seeded inputs: valid ones, structured mutations of valid ones, byte mutations, random bytes):
  wire.estimate, wire.delivery, wire.clock, wire.report, wire.peek_kind   ``agents/wire.py``'s decoders
  status_board   ``sim.results.status.StatusBoard.take``, then ``rows`` and ``format_table``
  recorder       ``sim.results.recorder.Recorder.take``, then ``write`` to a temporary directory
  admin          ``sim.network.admin.FaultAdmin.handle`` (JSON requests)
  scenario       ``agents.scenario.parse_scenario`` / ``load_scenario`` on mutated built-in scenarios
  vehicle        ``sim.vehicle.node.VehicleNode.handle_datagram`` (MAVLink 2 datagrams, plain and signed)
  vehicle.param_set   the vehicle's PARAM_SET handler: adversarial values, names and types; every stored value
                 must stay finite and in its range, a refusal change nothing and show the current value
  bridge         ``bridge.transport.MavlinkTransport``'s parser, then the link's message handling

Structured mutation flips types, puts huge, NaN, infinite or negative numbers, changes shapes, drops keys and
adds nested junk. A surface's only allowed refusal is its documented one (``WireError``, ``ScenarioError``, a
reply ``{"ok": false}``, a counted drop); anything else is an unexpected exception, printed with a reproducer.
What a surface accepts is checked too: no NaN or infinity may reach a decoded value.

Usage: python bench/fuzz.py [--quick] [--surfaces NAME ...] [--seed N]   (10^5 inputs a surface, --quick 10^4)
"""

from __future__ import annotations

import argparse
import collections
import copy
import json
import logging
import math
import random
import sys
import tempfile
import time
import tomllib
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents import wire
from agents.errors import ScenarioError, WireError
from agents.estimate import Estimate
from agents.scenario import BUILTIN_SCENARIO_DIR, Scenario, load_scenario, parse_scenario

SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e9, -1.0, 0.5, 2.0**53)
SPECIAL_INTS = (0, 1, -1, 2, 3, 7, 255, 256, 65535, 2**31 - 1, -2**31, 2**32, 2**53, 2**63 - 1, -2**63, 2**64 - 1)
MAX_FAILURES_KEPT = 3
"""Reproducers kept per distinct failure (exception type and where it was raised)."""


@dataclass
class SurfaceReport:
    """The figures of one surface's run."""

    name: str
    inputs: int = 0
    accepted: int = 0
    rejections: collections.Counter[str] = field(default_factory=collections.Counter)
    """Refusals by reason (the surface's own reason names)."""
    failures: dict[str, list[str]] = field(default_factory=dict)
    """Unexpected exception (type @ file:line) -> reproducers with their traceback."""
    failure_counts: collections.Counter[str] = field(default_factory=collections.Counter)
    non_finite: collections.Counter[str] = field(default_factory=collections.Counter)
    """Accepted inputs that let a NaN or an infinity through, by where it was found."""
    notes: collections.Counter[str] = field(default_factory=collections.Counter)
    """Observations that are not failures (e.g. a figure computed from huge accepted values overflowing)."""
    seconds: float = 0.0

    def reject(self, reason: str) -> None:
        """Count a clean refusal."""
        self.rejections[reason] += 1

    def fail(self, reproducer: str, exc: BaseException) -> None:
        """Record an unexpected exception with a reproducer (the input as Python source and the call)."""
        frame = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        where = f"{Path(frame.filename).name}:{frame.lineno}" if frame else "?"
        signature = f"{type(exc).__name__} @ {where}"
        self.failure_counts[signature] += 1
        kept = self.failures.setdefault(signature, [])
        if len(kept) < MAX_FAILURES_KEPT:
            tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)[-6:])
            kept.append(f"{reproducer}\n{tb}")

    @property
    def unexpected(self) -> int:
        """How many inputs raised an unexpected exception."""
        return sum(self.failure_counts.values())

    def text(self, verbose: bool = True) -> str:
        """The report as printed."""
        lines = [f"== {self.name}: {self.inputs} inputs in {self.seconds:.1f} s, {self.accepted} accepted, "
                 f"{sum(self.rejections.values())} rejected, {self.unexpected} unexpected, "
                 f"{sum(self.non_finite.values())} non-finite accepted"]
        lines += [f"   rejected {reason}: {n}" for reason, n in self.rejections.most_common(25)]
        if len(self.rejections) > 25:
            lines.append(f"   ... {len(self.rejections) - 25} more reasons")
        lines += [f"   NON-FINITE {where}: {n}" for where, n in self.non_finite.most_common()]
        lines += [f"   note {what}: {n}" for what, n in self.notes.most_common()]
        for signature, n in self.failure_counts.most_common():
            lines.append(f"   UNEXPECTED {signature}: {n}")
            if verbose:
                lines += ["      " + line for text in self.failures[signature][:1] for line in text.splitlines()]
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ mutation


class Mutator:
    """Seeded structured and byte-level mutations; ``rng`` is the only source of randomness."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng

    def junk(self, depth: int = 0) -> Any:
        """A value of a random type: special numbers, text, bytes, or (nested) containers."""
        r = self.rng
        choice = r.randrange(10 if depth < 3 else 7)
        if choice == 0:
            return None
        if choice == 1:
            return r.choice((True, False))
        if choice == 2:
            return r.choice(SPECIAL_INTS) if r.random() < 0.7 else r.randint(-10**6, 10**6)
        if choice == 3:
            return r.choice(SPECIAL_FLOATS) if r.random() < 0.7 else r.uniform(-1e3, 1e3)
        if choice == 4:
            return r.choice(("", "all", "0-1", "1-2", "est", "status", "\x00", "é" * 3, "x" * 300, "nan", "-1"))
        if choice == 5:
            return r.randbytes(r.choice((0, 1, 8, 48, 288, 1000)))
        if choice == 6:
            return [r.choice(SPECIAL_FLOATS) for _ in range(r.choice((0, 1, 3, 6, 36, 37)))]
        if choice == 7:
            return [self.junk(depth + 1) for _ in range(r.randrange(4))]
        if choice == 8:
            return {str(self.junk(depth + 1))[:20]: self.junk(depth + 1) for _ in range(r.randrange(4))}
        nested: Any = self.junk(depth + 1)
        for _ in range(r.choice((2, 50, 200))):
            nested = [nested]
        return nested

    def _containers(self, obj: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[tuple[Any, ...], Any]]:
        if isinstance(obj, (dict, list)):
            yield path, obj
            items = obj.items() if isinstance(obj, dict) else enumerate(obj)
            for key, value in items:
                yield from self._containers(value, (*path, key))

    def mutate(self, obj: Any, max_ops: int = 3) -> Any:
        """A deep copy of ``obj`` with 1..max_ops structured changes at random places."""
        obj = copy.deepcopy(obj)
        r = self.rng
        for _ in range(r.randint(1, max_ops)):
            containers = [c for _, c in self._containers(obj)]
            if not containers:
                return self.junk()
            target = r.choice(containers)
            keys = list(target.keys()) if isinstance(target, dict) else list(range(len(target)))
            op = r.randrange(8)
            if not keys or op == 0:  # add a key / element
                if isinstance(target, dict):
                    target[r.choice(("extra", "v", "k", "", "x" * 40)) if r.random() < 0.5 else "junk"] = self.junk()
                else:
                    target.append(self.junk())
                continue
            key = r.choice(keys)
            value = target[key]
            if op == 1:  # drop it
                del target[key]
            elif op == 2:  # a value of another type
                target[key] = self.junk()
            elif op == 3:  # a special number in place of a number
                target[key] = r.choice(SPECIAL_FLOATS + SPECIAL_INTS)
            elif op == 4 and isinstance(value, list):  # wrong shape
                target[key] = value[: r.randrange(len(value) + 1)] if r.random() < 0.5 else value + value[:2] + [0]
            elif op == 5 and isinstance(value, (int, float)) and not isinstance(value, bool):  # sign, scale
                target[key] = r.choice((-value, value * 1e12, value + 0.5, -1, value - 1, value + 1))
            elif op == 6 and isinstance(value, (bytes, str)) and value:  # change text / raw bytes
                pos = r.randrange(len(value))
                target[key] = value[:pos] + value[pos + 1:] if r.random() < 0.5 else value * 2
            else:  # nested junk
                target[key] = [value, self.junk()] if r.random() < 0.5 else {"x": value}
        return obj

    def mutate_bytes(self, data: bytes) -> bytes:
        """``data`` with 1..4 flips, insertions, deletions, truncations or splices."""
        buf = bytearray(data)
        r = self.rng
        for _ in range(r.randint(1, 4)):
            op = r.randrange(6)
            pos = r.randrange(len(buf) + 1)
            if op == 0 and buf:
                buf[min(pos, len(buf) - 1)] ^= 1 << r.randrange(8)
            elif op == 1 and buf:
                buf[min(pos, len(buf) - 1)] = r.choice((0x00, 0xFF, 0x7F, 0x80, 0xC1, 0xDC, 0xDE, 0xFD, 0xFE))
            elif op == 2:
                buf[pos:pos] = r.randbytes(r.randint(1, 8))
            elif op == 3:
                del buf[pos:pos + r.randint(1, 8)]
            elif op == 4:
                del buf[pos:]
            else:
                buf[pos:pos] = buf[r.randrange(len(buf) + 1):][: r.randint(1, 32)]
        return bytes(buf)


def packb(obj: Any) -> bytes | None:
    """msgpack bytes of ``obj``, or None if msgpack cannot carry it (an int beyond 64 bits)."""
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return None


def variant(m: Mutator, valid: dict[str, Any]) -> bytes:
    """One input derived from a valid message: itself, a structured mutation, a byte mutation or random bytes."""
    roll = m.rng.random()
    if roll < 0.15:
        return msgpack.packb(valid, use_bin_type=True)
    if roll < 0.7:
        packed = packb(m.mutate(valid))
        if packed is not None:
            return packed
    if roll < 0.95:
        return m.mutate_bytes(msgpack.packb(valid, use_bin_type=True))
    return m.rng.randbytes(m.rng.choice((0, 1, 2, 16, 300)))


def _finite_tree(value: Any) -> bool:
    """True if no float in a decoded value (arrays, lists, maps) is NaN or infinite."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, np.ndarray):
        return bool(np.isfinite(value).all())
    if isinstance(value, dict):
        return all(_finite_tree(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(_finite_tree(v) for v in value)
    return True


def builtin(name: str) -> Scenario:
    """A built-in scenario (``ex1``, ``ex2``, ...)."""
    return load_scenario(BUILTIN_SCENARIO_DIR / f"{name}.toml")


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
        data = variant(m, _estimate_map(rng, k + 1))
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
        if not (_finite_tree([e.stamp_s, e.leader_state_estimate, e.dynamics_matrix_estimate,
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
            inner = variant(m, _estimate_map(rng, k + 1))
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
        if not _finite_tree([got.weight, got.forward_s, e.stamp_s, e.leader_state_estimate,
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


def _status_map(rng: random.Random, agent: int, t_s: float) -> dict[str, Any]:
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


def _counters_map(agent: int, t_s: float) -> dict[str, Any]:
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
        valid = _status_map(rng, 1, rng.uniform(0, 30)) if is_status else _counters_map(1, rng.uniform(0, 30))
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
        if not _finite_tree(typed):
            report.non_finite["report field"] += 1


def fuzz_wire_peek(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """peek_kind on anything: every message kind, mutated, and random bytes."""
    m = Mutator(rng)
    for k in range(n):
        valid = rng.choice((_estimate_map(rng, k + 1), _status_map(rng, 1, 1.0), _counters_map(0, 1.0),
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


# ------------------------------------------------------------------------------------------------ results, admin

RUN_KEY = "swarm/fuzz"


def _results_input(rng: random.Random, m: Mutator, t_s: float) -> tuple[str, bytes]:
    """A (key, payload) the launcher or the recorder could receive, valid or mutated."""
    agent = rng.choice((1, 2, 3, 4, 5, 1, 0, 6, 99))
    roll = rng.random()
    if roll < 0.45:
        valid = _status_map(rng, agent, t_s)
    elif roll < 0.6:
        valid = {"v": 1, "k": "health", "agent": agent, "t": t_s, "pid": 7, "vehicle": {"lost": True}}
    elif roll < 0.75:
        valid = _counters_map(agent, t_s)
    elif roll < 0.9:
        valid = {"v": 1, "k": "proxy", "stats": {
            "received": 10, "forwarded": 9, "dropped_by_fault": {"drop": 1}, "dropped_by_edge": {"0-1": 1},
            "corrupted": 0, "duplicated": 0, "undeliverable": 0, "rejected": {"malformed": 1}}}
    else:
        valid = {"v": 1, "k": "event", "t_s": t_s, "op": "set", "edges": ["0-1"], "changes": {"drop": 0.1}}
    kind = valid["k"]
    keys = {"proxy": f"{RUN_KEY}/status/proxy", "event": f"{RUN_KEY}/proxy/events"}
    key = keys.get(kind, f"{RUN_KEY}/status/{agent}")
    if rng.random() < 0.05:
        # Keys the subscriptions (status/**, proxy/events) can deliver, with odd last chunks.
        key = rng.choice((f"{RUN_KEY}/status/-1", f"{RUN_KEY}/status/1" + "0" * 30, f"{RUN_KEY}/status/1/2",
                          f"{RUN_KEY}/status/x", f"{RUN_KEY}/status/proxy", f"{RUN_KEY}/proxy/events"))
    return key, variant(m, valid)


class _Child:
    """A supervised process as the status table sees it."""

    pid = 4242
    restarts = 1


def fuzz_status_board(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """StatusBoard.take, then rows and format_table (Example 2, its 5 followers)."""
    from sim.results.status import StatusBoard, format_table

    scenario = builtin("ex2")
    m = Mutator(rng)
    board = StatusBoard(scenario)
    children = {f"follower{i}": _Child() for i in range(1, 6)}
    rows: list[dict[str, Any]] = []
    for k in range(n):
        if k % 500 == 0:
            board = StatusBoard(scenario)  # a new run: the truth starts again at t = 0
        key, data = _results_input(rng, m, (k % 500) * scenario.timing.duration_s / 500)
        report.inputs += 1
        before = (dict(board.last), dict(board.vehicle), board.proxy)
        try:
            board.take(key, data)
            changed = (board.last, board.vehicle, board.proxy) != before
            if changed or k % 10 == 0:  # an unchanged board gives the table it gave
                rows = board.rows(children)  # type: ignore[arg-type]
                format_table(rows, "fuzz")
        except Exception as exc:
            report.fail(f"StatusBoard(load_scenario('ex2')).take({key!r}, bytes.fromhex({data.hex()!r})); "
                        "then rows({}) and format_table", exc)
            continue
        report.accepted += changed
        if not changed:
            report.reject("ignored")
        numbers = [v for row in rows for v in row.values() if isinstance(v, float)]
        if not _finite_tree(numbers):  # errors of accepted values near 1e308 overflow: shown as inf, not a crash
            report.notes["table figure overflowed to inf"] += 1


def fuzz_recorder(rng: random.Random, n: int, report: SurfaceReport, batch: int = 50) -> None:
    """Recorder.take on batches of inputs, each batch then written (log.csv, summary.json, events.jsonl)."""
    from sim.results.recorder import Recorder

    scenario = builtin("ex2")
    m = Mutator(rng)
    with tempfile.TemporaryDirectory(prefix="fuzz-recorder-") as tmp:
        out = Path(tmp)
        for start in range(0, n, batch):
            recorder = Recorder(scenario, 1, rng.choice(("lockstep", "realtime")))
            taken: list[tuple[str, bytes]] = []
            for k in range(min(batch, n - start)):
                key, data = _results_input(rng, m, k * scenario.timing.duration_s / batch)
                taken.append((key, data))
                report.inputs += 1
                refused = sum(recorder.rejected.values())
                try:
                    recorder.take(key, data)
                except Exception as exc:
                    report.fail(f"Recorder(load_scenario('ex2'), 1, 'realtime').take({key!r}, "
                                f"bytes.fromhex({data.hex()!r}))", exc)
                    continue
                report.accepted += sum(recorder.rejected.values()) == refused  # (health reports count as taken)
            for reason, count in recorder.rejected.items():
                report.rejections[reason] += count
            try:
                recorder.write(out, scenario.timing.duration_s)
                json.loads((out / "summary.json").read_text())
            except Exception as exc:
                takes = "; ".join(f"r.take({key!r}, bytes.fromhex({data.hex()!r}))" for key, data in taken)
                report.fail(f"r = Recorder(load_scenario('ex2'), 1, {recorder.mode!r}); {takes}; "
                            f"r.write(Path(tmp), {scenario.timing.duration_s})", exc)


def _json_text(m: Mutator, obj: Any) -> bytes:
    """JSON bytes of ``obj`` as a client could send them, sometimes with a 400-digit number or deep nesting."""
    text = json.dumps(obj, default=lambda value: value.hex() if isinstance(value, bytes) else repr(value))
    roll = m.rng.random()
    if roll < 0.05:
        text = text.replace("0.1", "1" + "0" * 400, 1).replace("0.5", "-1" + "0" * 400, 1)
    elif roll < 0.07:
        text = "[" * m.rng.choice((10, 5000, 100000)) + "]" * m.rng.choice((0, 10))
    data = text.encode()
    return m.mutate_bytes(data) if m.rng.random() < 0.15 else data


def fuzz_admin(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """FaultAdmin.handle (the proxy's fault queryable) on Example 2's links."""
    import threading

    from sim.network.admin import FaultAdmin, describe_edges
    from sim.network.fate import KNOBS
    from sim.network.faults import LinkFaults

    scenario = builtin("ex2")
    m = Mutator(rng)

    def fresh() -> FaultAdmin:
        faults = LinkFaults(scenario, 3)
        return FaultAdmin(faults, threading.Lock(), now_s=lambda: 1.5,
                          describe=lambda: {"edges": describe_edges(faults, 1.5)}, publish_event=lambda _e: None)

    admin = fresh()
    edges = sorted(admin.faults.edges)
    for k in range(n):
        if k % 1000 == 0:
            admin = fresh()
        op = rng.choice(("set", "set", "set", "clear", "list"))
        valid: dict[str, Any] = {"op": op, "edge": rng.choice([*edges, "all"])}
        if op == "set":
            for name in rng.sample([*KNOBS, "cut_s", "weight_scale"], rng.randint(1, 3)):
                valid[name] = rng.choice((0.1, 0.5, 1.0, 20.0))
        data = _json_text(m, m.mutate(valid) if rng.random() < 0.7 else valid)
        report.inputs += 1
        try:
            reply = json.loads(admin.handle(data))
            ok = reply["ok"]
        except Exception as exc:
            report.fail(f"FaultAdmin(...).handle({data[:2000]!r})", exc)
            continue
        if ok is True:
            report.accepted += 1
        else:
            words = str(reply.get("error", "?")).split()
            report.reject(" ".join(w for w in words[:4] if not any(c in w for c in "'\"{[(0123456789")))


# ------------------------------------------------------------------------------------------------ scenario


def _rule_reason(exc: ScenarioError) -> str:
    """A ScenarioError's rule, its numbers and quoted values dropped, as a reason name."""
    words = [w for w in exc.rule.split() if not any(c.isdigit() for c in w) and "'" not in w][:5]
    return " ".join(words).rstrip(":,;")


def _scenario_arrays(s: Scenario) -> list[Any]:
    arrays: list[Any] = [s.leader_dynamics_matrix, s.leader_initial_state, [e.weight for e in s.edges],
                         [s.timing.observer_step_s, s.timing.mpc_period_s, s.timing.horizon_s, s.timing.duration_s]]
    for a in s.agents:
        arrays += [a.initial_state, a.input_lower, a.input_upper, a.displacement, a.sliding_lambdas,
                   a.state_weight, a.input_weight, [a.leader_state_gain, a.control_gain]]
    return arrays


def fuzz_scenario(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """parse_scenario on mutated built-in documents; one in ten through load_scenario from mutated TOML text."""
    m = Mutator(rng)
    texts = {p.stem: p.read_text() for p in sorted(BUILTIN_SCENARIO_DIR.glob("*.toml"))}
    docs = {name: tomllib.loads(text) for name, text in texts.items()}
    with tempfile.TemporaryDirectory(prefix="fuzz-scenario-") as tmp:
        path = Path(tmp) / "mutated.toml"
        for _ in range(n):
            name = rng.choice(sorted(docs))
            from_text = rng.random() < 0.1
            report.inputs += 1
            try:
                if from_text:
                    data = m.mutate_bytes(texts[name].encode())
                    path.write_bytes(data)
                    scenario = load_scenario(path)
                else:
                    doc = m.mutate(docs[name], max_ops=2)
                    scenario = parse_scenario(doc)
            except ScenarioError as exc:
                report.reject(_rule_reason(exc))
                continue
            except Exception as exc:
                repro = (f"Path('x.toml').write_bytes({data!r}); load_scenario('x.toml')" if from_text
                         else f"parse_scenario({doc!r})")
                report.fail(repro[:20000], exc)
                continue
            report.accepted += 1
            if not _finite_tree(_scenario_arrays(scenario)):
                report.non_finite["scenario value"] += 1


# ------------------------------------------------------------------------------------------------ MAVLink

INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
              "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
              "int64_t": (-2**63, 2**63 - 1)}
VEHICLE_MESSAGES = ("HEARTBEAT", "SET_ATTITUDE_TARGET", "SET_ATTITUDE_TARGET", "COMMAND_LONG", "COMMAND_LONG",
                    "COMMAND_INT", "SET_MODE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET",
                    "MISSION_REQUEST_LIST", "MISSION_COUNT", "MISSION_CLEAR_ALL", "TIMESYNC", "PING",
                    "RADIO_STATUS", "SYSTEM_TIME", "MANUAL_CONTROL", "SET_POSITION_TARGET_LOCAL_NED")
BRIDGE_MESSAGES = ("HEARTBEAT", "LOCAL_POSITION_NED", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE",
                   "COMMAND_ACK", "PARAM_VALUE", "STATUSTEXT", "SYS_STATUS", "RADIO_STATUS", "EXTENDED_SYS_STATE")
PARAM_NAMES = (b"MPC_THR_HOVER", b"COM_OBL_RC_ACT", b"MAV_SYS_ID", b"COM_OF_LOSS_T", b"MOT_THST_HOVER",
               b"GUID_OPTIONS", b"", b"\xff\xfe", b"X" * 16)


class FrameMaker:
    """MAVLink 2 frames of chosen messages with adversarial field values, packed with a valid CRC."""

    def __init__(self, rng: random.Random, commands: tuple[int, ...], key: bytes | None = None) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        self.rng = rng
        self.mavlink2 = mavlink2
        self.commands = commands
        self.boot_ms = 0
        self.tx = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.autopilot = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        if key is not None:
            for mav in (self.tx, self.autopilot):
                mav.signing.secret_key, mav.signing.sign_outgoing = key, True
                mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)

    def _value(self, name: str, ftype: str, length: int) -> Any:
        r = self.rng
        if length and ftype == "char":
            return r.choice(PARAM_NAMES) if "id" in name else r.randbytes(r.randrange(length + 1))
        if length:
            return [self._value(name, ftype, 0) for _ in range(length)]
        if ftype in ("float", "double"):
            if r.random() < 0.5:
                return r.choice((*SPECIAL_FLOATS[:3], 0.0, 1.0, 0.5, 4.0, 6.0, 1e+38, -1e+38, 2.0, 3.0, 21196.0))
            return r.uniform(-2.0, 2.0)
        low, high = INT_RANGES[ftype]
        if name == "target_system":
            return r.choice((0, 1, 1, 1, 2, 255))
        if name == "target_component":
            return r.choice((0, 1, 1, 190))
        if name == "command":
            return r.choice(self.commands) if r.random() < 0.9 else r.randint(low, high)
        if name == "type_mask":
            return r.choice((7, 0, 128, 0x47, 0x80 | 7, 255))
        if name == "time_boot_ms" and r.random() < 0.8:  # mostly the lockstep clock moving on, as a follower's
            self.boot_ms += r.choice((0, 20, 20, 20, 200, 5000))
            return self.boot_ms % 2**32
        if name == "custom_mode":
            return r.choice((6 << 16, 4 << 16 | 3 << 24, 4, 0, high))
        return r.choice((low, high, 0, 1, 2, 3)) if r.random() < 0.6 else r.randint(low, high)

    def message(self, name: str) -> Any:
        """A message of type ``name`` with random, often extreme, field values."""
        cls = getattr(self.mavlink2, f"MAVLink_{name.lower()}_message")
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        values = [self._value(f, t, lengths[f]) for f, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
        return cls(*values)

    def frame(self, names: tuple[str, ...], *, from_autopilot: bool = False) -> bytes:
        """One packed frame (retried until the values fit their fields)."""
        mav = self.autopilot if from_autopilot else self.tx
        for _ in range(20):
            try:
                return bytes(self.message(self.rng.choice(names)).pack(mav))
            except Exception:  # a value out of its field's range: pymavlink's struct.error and friends
                continue
        return bytes(self.mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav))

    def fix_crc(self, frame: bytes) -> bytes:
        """The frame with its checksum recomputed, so a mutated header or payload reaches the decoder."""
        if len(frame) < 12 or frame[0] != self.mavlink2.PROTOCOL_MARKER_V2:
            return frame
        from pymavlink.generator.mavcrc import x25crc

        length, msg_id = frame[1], frame[7] | frame[8] << 8 | frame[9] << 16
        cls = self.mavlink2.mavlink_map.get(msg_id)
        if cls is None or len(frame) < 12 + length:
            return frame
        crc = x25crc(frame[1:10 + length])
        crc.accumulate(bytes([cls.crc_extra]))
        return frame[:10 + length] + crc.crc.to_bytes(2, "little") + frame[12 + length:]

    def datagram(self, names: tuple[str, ...], m: Mutator, *, from_autopilot: bool = False) -> bytes:
        """1-3 frames, valid or mutated (CRC fixed or not), or random bytes."""
        frames = [self.frame(names, from_autopilot=from_autopilot) for _ in range(self.rng.choice((1, 1, 1, 2, 3)))]
        roll = self.rng.random()
        if roll < 0.4:
            return b"".join(frames)
        if roll < 0.9:
            k = self.rng.randrange(len(frames))
            mutated = m.mutate_bytes(frames[k])
            frames[k] = self.fix_crc(mutated) if self.rng.random() < 0.6 else mutated
            return b"".join(frames)
        return self.rng.randbytes(self.rng.choice((1, 10, 12, 280)))


DROP_WORDS = ("bad", "truncated", "unknown", "wrong", "invalid", "stale", "jump", "unsigned", "decode", "error",
              "unsupported", "mismatch", "rejected", "prefix")
"""Vehicle counters that count a refused frame or message (the others count what it did with one)."""
REFUSED_RESULTS = ("command_result_1", "command_result_2", "command_result_3", "command_result_4")
"""MAV_RESULT temporarily rejected, denied, unsupported, failed."""


class _NullSocket:
    """A socket that sends nowhere (the harness reads the vehicle's counters, not its replies)."""

    def sendto(self, data: bytes, addr: Any) -> int:
        return len(data)

    def close(self) -> None:
        pass


class _RecordingSocket(_NullSocket):
    """A socket that keeps the datagrams sent (the harness reads the vehicle's replies)."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data: bytes, addr: Any) -> int:
        self.sent.append(bytes(data))
        return len(data)


class _SteppingClock:
    """A monotonic clock that moves 1 ms each time it is read."""

    def __init__(self) -> None:
        self.t_s = 0.0

    def __call__(self) -> float:
        self.t_s += 0.001
        return self.t_s


class _Captured(logging.Handler):
    """Keeps the last exception logged (the vehicle logs a handler's exception and goes on)."""

    def __init__(self) -> None:
        super().__init__()
        self.exc: BaseException | None = None

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info and record.exc_info[1] is not None:
            self.exc = record.exc_info[1]


def _vehicle_node(lockstep: bool, key: bytes | None, socket_type: type[_NullSocket] = _NullSocket) -> Any:
    """A simulated vehicle (sysid 1) whose links have no real sockets, as ``VehicleNode.open`` would set them up."""
    from sim.vehicle.autopilot import Autopilot
    from sim.vehicle.links import Link, LinkConfig
    from sim.vehicle.node import NodeConfig, VehicleNode
    from sim.vehicle.params import ParamStore
    from sim.vehicle.physics import PhysicsParams, VehicleState
    from sim.vehicle.telemetry import STREAM_DEFAULT_HZ, GeoOrigin, Stream, default_interval_s

    physics = PhysicsParams()
    autopilot = Autopilot(physics, ParamStore({}), VehicleState.initial((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0,
                                                                           physics))
    configs = (LinkConfig("api", ("127.0.0.1", 0), ("127.0.0.1", 9), 0),
               LinkConfig("gcs", ("127.0.0.1", 0), ("127.0.0.1", 9), 1))
    node = VehicleNode(NodeConfig(sysid=1, links=configs, origin=GeoOrigin(), lockstep=lockstep, signing_key=key),
                       autopilot, clock=_SteppingClock(), wall_clock=lambda: 1.7e9)
    for config in configs:
        link = Link(config, socket_type(), 1)  # type: ignore[arg-type]
        if key is not None:
            node._links._setup_signing(link, key)
        node._links.links.append(link)
        for msg_id in STREAM_DEFAULT_HZ:
            link.streams[msg_id] = Stream(default_interval_s(msg_id, link.is_api, 1.0), node.now_s())
    return node


def fuzz_vehicle(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """VehicleNode.handle_datagram on three vehicles: realtime, lockstep, and signed."""
    from sim.vehicle.commands import COMMAND_HANDLERS

    key = bytes(range(32))
    m = Mutator(rng)
    nodes = [(_vehicle_node(False, None), FrameMaker(rng, tuple(COMMAND_HANDLERS))),
             (_vehicle_node(True, None), FrameMaker(rng, tuple(COMMAND_HANDLERS))),
             (_vehicle_node(False, key), FrameMaker(rng, tuple(COMMAND_HANDLERS), key))]
    captured = _Captured()
    vehicle_log = logging.getLogger("sim.vehicle")
    vehicle_log.addHandler(captured)
    ignore = ("tx_messages", "tx_datagrams", "rx_messages", "rx_datagrams")
    try:
        for k in range(n):
            node, maker = nodes[k % 3]
            link = node._links.links[rng.randrange(2)]
            data = maker.datagram(VEHICLE_MESSAGES, m)
            before = collections.Counter(node.counters)
            report.inputs += 1
            try:
                node.handle_datagram(link, data, ("127.0.0.1", 14540))
                node._links.flush()
            except Exception as exc:
                report.fail(f"node.handle_datagram(link, bytes.fromhex({data.hex()!r}), ('127.0.0.1', 14540))", exc)
                continue
            delta = node.counters - before
            if delta["handler_error"] and captured.exc is not None:
                report.fail(f"(vehicle {k % 3}: realtime, lockstep, signed) node.handle_datagram(link, "
                            f"bytes.fromhex({data.hex()!r}), addr)", captured.exc)
            report.accepted += delta["rx_messages"]
            for reason, count in delta.items():
                if reason in ignore or reason == "handler_error":
                    continue
                if any(word in reason for word in DROP_WORDS) or reason in REFUSED_RESULTS:
                    report.rejections[reason] += count
                else:  # what the vehicle did with an accepted message (a setpoint, an accepted command, ...)
                    report.notes[reason] += count
            s = node.autopilot.state
            if not _finite_tree([s.position_ned_m, s.velocity_ned_mps, s.attitude_q, float(node.autopilot.t)]):
                report.non_finite["vehicle state"] += 1
                nodes[k % 3] = (_vehicle_node(k % 3 == 1, key if k % 3 == 2 else None), maker)
    finally:
        vehicle_log.removeHandler(captured)


PARAM_TYPES = tuple(range(1, 11))
"""MAV_PARAM_TYPE UINT8 (1) .. REAL64 (10)."""


def _param_set_input(rng: random.Random, specs: tuple[Any, ...]) -> tuple[bytes, float, int]:
    """(param_id, param_value, param_type) of a PARAM_SET: a known name mostly, its type mostly, an adversarial
    value: the bounds and their neighbours, specials, huge, tiny, an INT32's bytes or a real-valued float."""
    from sim.vehicle.params import as_float32, float_bits_from_int

    r = rng
    spec = r.choice(specs)
    roll = r.random()
    if roll < 0.85:
        name = spec.name.encode()
    elif roll < 0.9:
        name = spec.name.lower().encode()
    elif roll < 0.95:
        name = (spec.name + "\x00" + r.choice(("X", "\xff", "_HASH_CHECK")))[:16].encode("latin-1")
    else:
        name = r.choice((b"", b"_HASH_CHECK", b"X" * 16, b"\xff\xfe", b"MOT_THST_HOVER", b"GUID_OPTIONS"))
    wanted = 6 if spec.is_int else 9  # MAV_PARAM_TYPE_INT32, _REAL32
    ptype = wanted if r.random() < 0.85 else r.choice(PARAM_TYPES)
    low, high = spec.minimum, spec.maximum
    if ptype == 6 and r.random() < 0.8:  # PX4's bytewise INT32
        number = r.choice((int(low), int(high), int(low) - 1, int(high) + 1, 0, -1, 2**31 - 1, -2**31,
                           int(spec.default), r.randint(int(low), int(high)), r.randint(-2**31, 2**31 - 1)))
        return name, float_bits_from_int(number), ptype
    specials = (math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38, -3.4e38, 1e-45, -0.0, 0.0, -1.0,
                low, high, math.nextafter(low, -math.inf), math.nextafter(high, math.inf),
                as_float32(low), as_float32(high), spec.default)
    value = r.choice(specials) if r.random() < 0.6 else r.uniform(low - (high - low), high + (high - low))
    return name, as_float32(value) if math.isfinite(value) and abs(value) < 3.4e38 else value, ptype


def fuzz_vehicle_param_set(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """The vehicle's PARAM_SET handler: whatever arrives, every stored value stays finite and in its range; a
    refused set changes nothing and is answered with the current value (unknown names: a warning only)."""
    from sim.vehicle.params import PARAM_SPECS, as_float32, int_from_float_bits

    m = Mutator(rng)
    maker = FrameMaker(rng, ())
    node = _vehicle_node(False, None, _RecordingSocket)
    store = node.autopilot.params
    link = node._links.links[0]
    parser = maker.mavlink2.MAVLink(None)
    captured = _Captured()
    vehicle_log = logging.getLogger("sim.vehicle")
    vehicle_log.addHandler(captured)
    refusals = ("param_unknown", "param_type_mismatch", "param_rejected")
    warning = maker.mavlink2.MAV_SEVERITY_WARNING
    try:
        for k in range(n):
            name, value, ptype = _param_set_input(rng, PARAM_SPECS)
            # mostly for us (system 1 or broadcast, component 1 or all), sometimes for another one
            target = (rng.choice((1, 1, 1, 0)), rng.choice((1, 1, 1, 0))) if rng.random() < 0.9 else (2, 190)
            msg = maker.mavlink2.MAVLink_param_set_message(*target, name, value, ptype)
            frame = bytes(msg.pack(maker.tx))
            if rng.random() < 0.1:  # a damaged frame, its checksum fixed half the time
                frame = m.mutate_bytes(frame)
                frame = maker.fix_crc(frame) if rng.random() < 0.5 else frame
            repro = f"node.handle_datagram(link, bytes.fromhex({frame.hex()!r}), addr)  # PARAM_SET #{k}"
            before_values = {spec.name: store.get(spec.name) for spec in PARAM_SPECS}
            before = collections.Counter(node.counters)
            link.sock.sent.clear()
            captured.exc = None
            report.inputs += 1
            try:
                node.handle_datagram(link, frame, ("127.0.0.1", 14540))
                node._links.flush()
                replies = [r for d in link.sock.sent for r in parser.parse_buffer(d) or []]
            except Exception as exc:
                report.fail(repro, exc)
                continue
            delta = node.counters - before
            if delta["handler_error"] and captured.exc is not None:
                report.fail(repro, captured.exc)
                continue
            changed = {key for key, old in before_values.items() if repr(store.get(key)) != repr(old)}
            values = [r for r in replies if r.get_type() == "PARAM_VALUE"]
            refused = [reason for reason in refusals if delta[reason]]
            try:
                for spec in PARAM_SPECS:  # the invariant: every value finite and in its range, whatever came
                    if spec.violation(store.get(spec.name)) is not None:
                        raise AssertionError(f"{spec.name} = {store.get(spec.name)!r} stored")
                for pv in values:  # an answer, refusal or not, shows the value now held (float32 on the wire)
                    if pv.param_id not in before_values:
                        raise AssertionError(f"PARAM_VALUE of an unknown parameter {pv.param_id!r}")
                    spec = store.spec(pv.param_id)
                    shown = float(int_from_float_bits(pv.param_value) if spec.is_int else pv.param_value)
                    if repr(shown) != repr(as_float32(store.get(pv.param_id))):
                        raise AssertionError(f"answered {shown!r}, holds {store.get(pv.param_id)!r}")
                if refused:
                    if changed:
                        raise AssertionError(f"refused ({refused}) but {sorted(changed)} changed")
                    if not any(r.get_type() == "STATUSTEXT" and r.severity == warning for r in replies):
                        raise AssertionError("refused without a STATUSTEXT warning")
                    if refused != ["param_unknown"] and not values:
                        raise AssertionError("refused without a PARAM_VALUE of the current value")
                elif len(changed) > 1:
                    raise AssertionError(f"one PARAM_SET changed {sorted(changed)}")
            except AssertionError as exc:
                report.fail(repro, exc)
                continue
            for reason in refused:
                report.reject(reason)
            dropped = [reason for reason in delta if reason not in refusals and any(w in reason for w in DROP_WORDS)]
            for reason in dropped:
                report.reject(reason)
            if not refused and values:
                report.accepted += 1
            elif not refused and not dropped:
                report.notes["decoded as another message"] += 1
            if not _finite_tree([store.get(spec.name) for spec in PARAM_SPECS]):
                report.non_finite["parameter"] += 1
    finally:
        vehicle_log.removeHandler(captured)


def _bridge_link(autopilot: str, key: bytes | None) -> Any:
    """A bridge link whose transport parses bytes handed to it (no socket), pymavlink's parser as open() sets it."""
    from types import SimpleNamespace

    from bridge._mavlink import mavutil
    from bridge.link import MavlinkVehicleLink

    link = MavlinkVehicleLink(url="udpin:127.0.0.1:14540", autopilot=autopilot, mass_kg=2.618,
                              logger=logging.getLogger("fuzz.bridge"))
    mav = mavutil.mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    mav.robust_parsing = True
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id == 109
    link._p.transport._conn = SimpleNamespace(mav=mav, udp_server=False)
    return link


def fuzz_bridge(rng: random.Random, n: int, report: SurfaceReport) -> None:
    """The bridge's parser (MavlinkTransport._ingest) and message handling (LinkIO._handle): PX4, ArduPilot, signed."""
    key = bytes(range(32, 64))
    m = Mutator(rng)
    links = [(_bridge_link("px4", None), FrameMaker(rng, (176, 400, 511, 512))),
             (_bridge_link("ardupilot", None), FrameMaker(rng, (176, 400, 511, 512))),
             (_bridge_link("px4", key), FrameMaker(rng, (176, 400, 511, 512), key))]
    for link, maker in links:  # the autopilot's heartbeat: the link knows its vehicle from then on
        hb = maker.mavlink2.MAVLink_heartbeat_message(2, 12, 1 | 128, 6 << 16, 4, 3)
        link._io._handle(link._p.transport._ingest(bytes(hb.pack(maker.autopilot)), datagram=True, address=None))
    for k in range(n):
        link, maker = links[k % 3]
        p = link._p
        data = maker.datagram(BRIDGE_MESSAGES, m, from_autopilot=rng.random() < 0.9)
        before = collections.Counter(p.transport.counters()) + collections.Counter({"malformed": p.counts["malformed"]})
        report.inputs += 1
        try:
            messages = p.transport._ingest(data, datagram=True, address=None)
            link._io._handle(messages)
            state = link.state()  # what the follower reads, and what the launcher shows
            link.status()
        except Exception as exc:
            report.fail(f"(link {k % 3}: px4, ardupilot, signed) transport._ingest(bytes.fromhex({data.hex()!r}), "
                        "datagram=True, address=None), then LinkIO._handle, state() and status()", exc)
            continue
        if not _finite_tree(state):
            report.non_finite["bridge state()"] += 1
        after = collections.Counter(p.transport.counters()) + collections.Counter({"malformed": p.counts["malformed"]})
        report.accepted += len(messages)
        report.rejections.update(after - before)
        t = p.telemetry
        for name in ("state_nwu", "attitude_paper_rad"):
            if not _finite_tree(getattr(t, name)):
                report.non_finite[f"bridge telemetry.{name}"] += 1
                setattr(t, name, None)  # count each input that lets one through, not the ones after it


# ------------------------------------------------------------------------------------------------ main

SURFACES: dict[str, Callable[[random.Random, int, SurfaceReport], None]] = {
    "wire.estimate": fuzz_wire_estimate, "wire.delivery": fuzz_wire_delivery, "wire.clock": fuzz_wire_clock,
    "wire.report": fuzz_wire_report, "wire.peek_kind": fuzz_wire_peek, "status_board": fuzz_status_board,
    "recorder": fuzz_recorder, "admin": fuzz_admin, "scenario": fuzz_scenario, "vehicle": fuzz_vehicle,
    "vehicle.param_set": fuzz_vehicle_param_set, "bridge": fuzz_bridge,
}


def run_surface(name: str, n: int, seed: int) -> SurfaceReport:
    """Fuzz one surface with ``n`` inputs from ``seed``; the report of what happened."""
    report = SurfaceReport(name)
    started = time.perf_counter()
    quiet = [logging.getLogger(name) for name in ("sim", "bridge", "agents", "fuzz")]
    propagate = [log.propagate for log in quiet]
    silent = logging.NullHandler()
    try:
        for log in quiet:  # the surfaces log what they refuse; thousands of lines would bury the report
            log.propagate = False
            log.addHandler(silent)
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            SURFACES[name](random.Random(f"{seed}:{name}"), n, report)
    finally:
        for log, value in zip(quiet, propagate, strict=True):
            log.propagate = value
            log.removeHandler(silent)
    report.seconds = time.perf_counter() - started
    return report


def main(argv: list[str] | None = None) -> int:
    """Run the harnesses; exit 1 if any surface raised an unexpected exception or let a non-finite value through."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10^4 inputs a surface instead of 10^5")
    parser.add_argument("--inputs", type=int, default=None, help="inputs a surface (overrides --quick)")
    parser.add_argument("--surfaces", nargs="+", choices=sorted(SURFACES), default=list(SURFACES))
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    n = args.inputs or (10_000 if args.quick else 100_000)
    bad = 0
    for name in args.surfaces:
        report = run_surface(name, n, args.seed)
        print(report.text(), flush=True)
        bad += report.unexpected + sum(report.non_finite.values())
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
