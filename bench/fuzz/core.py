"""What every harness shares: the report of a surface, the seeded mutator, msgpack helpers."""

from __future__ import annotations

import collections
import contextlib
import copy
import math
import random
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from agents.scenario import BUILTIN_SCENARIO_DIR, Scenario, load_scenario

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


def variant(m: Mutator, valid: dict[str, Any], seal: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> bytes:
    """One input derived from a valid message: itself, a structured mutation, a byte mutation or random bytes.
    ``seal``: remakes a mutated map's checksum (half the structured mutations), so that they reach the checks
    after it, as a forger's would (``agents.wire.with_checksum``)."""
    roll = m.rng.random()
    if roll < 0.15:
        return msgpack.packb(valid, use_bin_type=True)
    if roll < 0.7:
        mutated = m.mutate(valid)
        if seal is not None and isinstance(mutated, dict) and m.rng.random() < 0.5:
            with contextlib.suppress(Exception):  # a map without the fields to sum stays as it is
                mutated = seal(mutated)
        packed = packb(mutated)
        if packed is not None:
            return packed
    if roll < 0.95:
        return m.mutate_bytes(msgpack.packb(valid, use_bin_type=True))
    return m.rng.randbytes(m.rng.choice((0, 1, 2, 16, 300)))


def finite_tree(value: Any) -> bool:
    """True if no float in a decoded value (arrays, lists, maps) is NaN or infinite."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, np.ndarray):
        return bool(np.isfinite(value).all())
    if isinstance(value, dict):
        return all(finite_tree(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(finite_tree(v) for v in value)
    return True


def builtin(name: str) -> Scenario:
    """A built-in scenario (``ex1``, ``ex2``, ...)."""
    return load_scenario(BUILTIN_SCENARIO_DIR / f"{name}.toml")
