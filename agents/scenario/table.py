"""The TOML reader of scenario files: a table that reports unknown keys, and number/vector/matrix checks.

Every check raises ``ScenarioError`` naming the offending key (dotted path, e.g. ``agents[2].input_lower``).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from agents.errors import ScenarioError
from agents.scenario.limits import MAX_MAGNITUDE

log = logging.getLogger("swarm.scenario")


class _Table:
    """A TOML table that remembers which keys were read, so unknown keys can be reported."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(path, "must be a table")
        self.data = data
        self.path = path
        self.used: set[str] = set()

    def renamed(self, old: str, new: str) -> None:
        """Read the key ``old`` of a scenario written for an earlier version as ``new``, with a warning that
        names both; both given is an error (which one was meant?)."""
        if old not in self.data:
            return
        if new in self.data:
            raise ScenarioError(self.key(old), f"is the old name of {self.key(new)}, which is given too: keep only "
                                               f"{new}")
        log.warning("scenario key %s is deprecated: it is now %s (read as that; rename it, the old name will "
                    "go)", self.key(old), self.key(new))
        self.data = {(new if name == old else name): value for name, value in self.data.items()}

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        self.used.add(name)
        if name not in self.data:
            if default is ...:
                raise ScenarioError(self.key(name), "missing required key")
            return default
        return self.data[name]

    def number(self, name: str, default: Any = ..., *, positive: bool = False, minimum: float | None = None) -> float:
        value = self.raw(name, default)
        value = _finite(value, self.key(name))
        if positive and value <= 0.0:
            raise ScenarioError(self.key(name), f"must be positive, got {value}")
        if minimum is not None and value < minimum:
            raise ScenarioError(self.key(name), f"must be >= {minimum}, got {value}")
        return value

    def probability(self, name: str) -> float:
        value = self.number(name, 0.0)
        if not 0.0 <= value <= 1.0:
            raise ScenarioError(self.key(name), f"is a probability: must lie in [0, 1], got {value}")
        return value

    def integer(self, name: str, default: Any = ..., *, minimum: int | None = None,
                maximum: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(self.key(name), f"must be an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise ScenarioError(self.key(name), f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise ScenarioError(self.key(name), f"must be <= {maximum} (a resource limit), got {value}")
        return value

    def string(self, name: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise ScenarioError(self.key(name), f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ScenarioError(self.key(name), f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def boolean(self, name: str, default: Any = ...) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise ScenarioError(self.key(name), f"must be true or false, got {value!r}")
        return value

    def vector(self, name: str, length: int, default: Any = ...) -> np.ndarray:
        value = self.raw(name, default)
        return _vector(value, length, self.key(name))

    def table(self, name: str, default: Any = ...) -> _Table:
        value = self.raw(name, default)
        return _Table(value, self.key(name))

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ScenarioError(self.key(unknown[0]), "unknown key (check the spelling; see docs/scenarios.md)")


def _finite(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(key, f"must be a number, got {value!r}")
    if isinstance(value, int) and abs(value) > MAX_MAGNITUDE:
        raise ScenarioError(key, f"must lie within +-{MAX_MAGNITUDE:g}, got {value}")
    if not math.isfinite(float(value)):
        raise ScenarioError(key, f"must be a finite number, got {value!r}")
    if abs(float(value)) > MAX_MAGNITUDE:
        raise ScenarioError(key, f"must lie within +-{MAX_MAGNITUDE:g}, got {value!r}")
    return float(value)


def _vector(value: Any, length: int, key: str) -> np.ndarray:
    if not isinstance(value, list):
        raise ScenarioError(key, f"must be a list of {length} numbers, got {value!r}")
    if len(value) != length:
        raise ScenarioError(key, f"wrong dimension: expected {length} numbers, got {len(value)}")
    return np.array([_finite(v, f"{key}[{k}]") for k, v in enumerate(value)])


def _matrix(value: Any, rows: int, key: str, *, allow_diagonal: bool) -> np.ndarray:
    """A rows x rows matrix, or (if allowed) its diagonal as a list of rows numbers, or a scalar when rows = 1."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and rows == 1:
        return np.array([[_finite(value, key)]])
    if not isinstance(value, list) or not value:
        raise ScenarioError(key, f"must be a {rows}x{rows} matrix (list of rows) or its diagonal")
    if all(not isinstance(v, list) for v in value):
        if not allow_diagonal:
            raise ScenarioError(key, f"must be a {rows}x{rows} matrix (list of rows)")
        return np.diag(_vector(value, rows, key))
    if len(value) != rows:
        raise ScenarioError(key, f"wrong dimension: expected {rows} rows, got {len(value)}")
    return np.array([_vector(row, rows, f"{key}[{k}]") for k, row in enumerate(value)])


def _parse_edge_name(text: Any, key: str) -> tuple[int, int]:
    if not isinstance(text, str) or text.count("-") != 1:
        raise ScenarioError(key, f"an edge is spelled 'J-I' (the link from J to I, 0 = leader), got {text!r}")
    left, right = text.split("-")
    if not (left.isdigit() and right.isdigit()):
        raise ScenarioError(key, f"an edge is spelled 'J-I' with integer ids, got {text!r}")
    return int(left), int(right)
