"""The wire format: versioned msgpack maps, the only place values become bytes (and back).

Arrays travel as ``[shape, raw little-endian float64 bytes]``. Decoding validates everything before a value
may reach the math: size, msgpack well-formedness, schema version, message kind, field types, array shapes
against the scenario, finite values, the source id against the key it arrived on, and the (incarnation,
sequence) pair against the last one accepted from that source (stale, replayed or reordered messages are
dropped). Every rejection raises ``WireError`` with a short reason; receivers count them per reason.

Message kinds:
  est    an estimate on tx/<j>: src, inc (sender incarnation: start time in ns, so a restarted sender is newer),
         seq, tick (lockstep tick, -1 in realtime), t (sender time, s), xi, S, D (xi_hat_j, S_hat_j, Delta_hat_j),
         crc (CRC-32 of all of them: ``estimate_checksum``)
  join   a participant announcing itself on tx/<j> (lockstep) before it has a tick
  rx     what the proxy delivers on rx/<i>/<j>: edge "j-i", w (the edge weight at forwarding), ft (forwarding time)
         and est (the estimate's bytes, as sent)
  clock  a lockstep tick from the proxy to one participant (``Clock``): tick, t, end, inc (the incarnation it
         joined with), rx (the deliveries of the previous tick, by source)
  status a follower's report at an MPC instant on status/<i> (``STATUS_FIELDS``)
  health a follower's report when it has no vehicle state to decide on (agent, t, pid, vehicle)
  counters  a process's final (or, for the leader, periodic) realtime counters on status/<i> (``COUNTER_FIELDS``)
  proxy, event  the proxy's status and fault events (maps the proxy writes and the recorder/launcher read)
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from agents.errors import WireError
from agents.estimate import Estimate

VERSION = 1
MAX_MESSAGE_BYTES = 65536


def _pack_array(a: np.ndarray) -> list[Any]:
    return [list(a.shape), np.ascontiguousarray(a, dtype="<f8").tobytes()]


def _array_bytes(value: Any, shape: tuple[int, ...], name: str) -> bytes:
    """The raw bytes of a packed array, after its type and shape are checked."""
    if not (isinstance(value, list) and len(value) == 2 and isinstance(value[1], bytes)):
        raise WireError("type", f"{name} is not [shape, bytes]")
    if not isinstance(value[0], list) or tuple(value[0]) != shape:
        raise WireError("shape", f"{name} has shape {value[0]!r}, expected {list(shape)}")
    if len(value[1]) != 8 * math.prod(shape):
        raise WireError("shape", f"{name} carries {len(value[1])} bytes for shape {list(shape)}")
    return value[1]


def _unpack_arrays(obj: dict[str, Any], fields: tuple[tuple[str, tuple[int, ...]], ...]) -> list[np.ndarray]:
    """The named arrays of a message, checked for shape and finiteness.

    One copy and one finiteness check for all of them: per array, numpy's call overhead was most of an
    estimate's validation (the arrays of an Example 2 estimate: 12 us checked one by one, 4 us together).
    """
    raw = [_array_bytes(obj.get(name), shape, name) for name, shape in fields]
    flat = np.frombuffer(b"".join(raw), dtype="<f8").astype(float)
    # The ndarray method, not np.all(): the function's dispatch costs ~4 us per call on the per-message path.
    finite = bool(np.isfinite(flat).all())
    arrays, start = [], 0
    for (name, shape), data in zip(fields, raw, strict=True):
        array = flat[start:start + len(data) // 8].reshape(shape)
        if not finite and not np.isfinite(array).all():
            raise WireError("non_finite", f"{name} has non-finite values")
        arrays.append(array)
        start += len(data) // 8
    return arrays


def _loads(data: bytes) -> dict[str, Any]:
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError("oversized", f"{len(data)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, max_bin_len=MAX_MESSAGE_BYTES)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise WireError("malformed", type(exc).__name__) from None
    if not isinstance(obj, dict):
        raise WireError("malformed", "not a map")
    version = obj.get("v")
    # The integer itself: Python's True == 1.0 == 1 would let a bool or a float through as version 1.
    if isinstance(version, bool) or not isinstance(version, int) or version != VERSION:
        raise WireError("version", f"schema version {version!r}, expected {VERSION}")
    return obj


def _number(obj: dict[str, Any], key: str) -> float:
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise WireError("type", f"{key} is not a number")
    if not math.isfinite(value):
        raise WireError("non_finite", key)
    return float(value)


def _integer(obj: dict[str, Any], key: str) -> int:
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError("type", f"{key} is not an integer")
    return value


@dataclass(frozen=True, eq=False)
class WireEstimate:
    """A decoded, validated estimate with its transport fields."""

    estimate: Estimate
    incarnation: int
    sequence: int
    tick: int


def estimate_checksum(obj: dict[str, Any]) -> int:
    """CRC-32 of an estimate map's fields (src, inc, seq, tick, t and the arrays' bytes), what a link-layer CRC
    gives a radio frame: a corrupted byte is found and the estimate dropped ('checksum'), where a flipped float
    byte would otherwise pass every check and reach the observers (the proxy's corruption fault did: its honest
    senders were taken for insiders). No secret: it authenticates nothing (the logins do). Raises WireError for
    a map whose fields are not there to sum."""
    try:
        head = msgpack.packb([obj["src"], obj["inc"], obj["seq"], obj["tick"], obj["t"]])
        arrays = b"".join(obj[name][1] for name in ("xi", "S", "D"))
    except (KeyError, IndexError, TypeError, ValueError, OverflowError) as exc:
        raise WireError("type", f"an estimate's fields cannot be summed: {type(exc).__name__}") from None
    return zlib.crc32(arrays, zlib.crc32(head))


def with_checksum(obj: dict[str, Any]) -> dict[str, Any]:
    """An estimate map with its ``crc`` made for its fields (``encode_estimate``'s; also what a test or a
    crafted sender uses to change a field and still reach the checks after the checksum)."""
    return {**{k: v for k, v in obj.items() if k != "crc"}, "crc": estimate_checksum(obj)}


def encode_estimate(estimate: Estimate, incarnation: int, sequence: int, tick: int) -> bytes:
    """Bytes for tx/<j>."""
    return msgpack.packb(with_checksum({
        "v": VERSION, "k": "est", "src": estimate.source, "inc": incarnation, "seq": sequence, "tick": tick,
        "t": float(estimate.stamp_s), "xi": _pack_array(estimate.leader_state_estimate),
        "S": _pack_array(estimate.dynamics_matrix_estimate), "D": _pack_array(estimate.displacement_estimate),
    }), use_bin_type=True)


def encode_join(source: int, incarnation: int) -> bytes:
    return msgpack.packb({"v": VERSION, "k": "join", "src": source, "inc": incarnation}, use_bin_type=True)


def encode_delivery(edge: str, weight: float, forward_s: float, estimate_bytes: bytes) -> bytes:
    """Bytes for rx/<i>/<j>: the sender's estimate as sent, stamped with the edge weight."""
    return msgpack.packb({"v": VERSION, "k": "rx", "edge": edge, "w": float(weight), "ft": float(forward_s),
                          "est": estimate_bytes}, use_bin_type=True)


@dataclass(frozen=True, eq=False)
class Clock:
    """A lockstep clock from the proxy to one participant: run tick ``tick`` (t = tick h)."""

    tick: int
    """k, 0 <= k <= the run's last tick."""
    end: bool
    """The run is over (no tick to run)."""
    incarnation: int | None
    """The incarnation the participant joined with: a participant takes no clock meant for another run of it."""
    deliveries: dict[str, list[bytes]]
    """What the channel delivers at this tick, by source id (as text): the rx messages of tick k - 1."""


def encode_clock(tick: int, t_s: float, incarnation: int | None, deliveries: dict[str, list[bytes]] | None = None,
                 *, end: bool = False) -> bytes:
    """Bytes for rx/<i>/clock."""
    return msgpack.packb({"v": VERSION, "k": "clock", "tick": tick, "t": float(t_s), "end": end,
                          "rx": deliveries or {}, "inc": incarnation}, use_bin_type=True)


def decode_clock(data: bytes, last_tick: int) -> Clock:
    """Decode a clock; the tick must lie in 0..``last_tick`` (the run's; a later one is a forgery or a bug)."""
    obj = _loads(data)
    if obj.get("k") != "clock":
        raise WireError("kind", f"expected clock, got {obj.get('k')!r}")
    tick = _integer(obj, "tick")
    end = obj.get("end", False)
    if not isinstance(end, bool):
        raise WireError("type", "end is not a bool")
    if not (0 <= tick <= last_tick or end):
        raise WireError("range", f"tick {tick} outside the run's 0..{last_tick}")
    inc = obj.get("inc")
    if inc is not None and (isinstance(inc, bool) or not isinstance(inc, int)):
        raise WireError("type", "inc is not an integer")
    bundle = obj.get("rx", {})
    if not isinstance(bundle, dict) or not all(
            isinstance(k, str) and isinstance(v, list) and all(isinstance(d, bytes) for d in v)
            for k, v in bundle.items()):
        raise WireError("type", "rx is not a map of source -> list of bytes")
    return Clock(tick, end, inc, bundle)


# Field kinds of the report messages: what each field must be for the recorder, the figures and the launcher.
COUNT, INTEGER, NUMBER, FLAG, TEXT, STATE, LEADER, MATRIX, INPUT, WEIGHTS, COUNTS, MAP = (
    "count", "integer", "number", "flag", "text", "state", "leader", "matrix", "input", "weights", "counts", "map")

STATUS_FIELDS: dict[str, str] = {
    "agent": COUNT, "t": NUMBER, "tick": INTEGER, "pid": COUNT,
    "instant": NUMBER,  # the MPC instant t_m this decision is for
    "x": STATE, "xi": LEADER, "S": MATRIX, "D": LEADER, "u": INPUT,  # x_i, xi_hat_i, S_hat_i (flat), Delta_hat_i
    "source": TEXT, "lift_off": FLAG,  # lift_off: the input's tilt was scaled to lift off the ground
    "solve_ms": NUMBER, "solve_cpu_ms": NUMBER, "sliding": NUMBER, "feasible": FLAG,
    "cS": NUMBER, "cD": NUMBER,  # the adaptive gains c_S, c_Delta (eqs. 12, 14)
    "weights": WEIGHTS, "received": COUNT, "rejected": COUNTS, "fallbacks": COUNT,
    "missed_deadlines": COUNT, "late_ticks": COUNT, "superseded": COUNT,
    "silent_s": NUMBER,  # realtime: seconds since the last accepted in-neighbour estimate
    "vehicle": MAP,
}
"""A follower's status at an MPC instant (status/<i>): field -> kind."""

COUNTER_FIELDS: dict[str, str] = {
    "agent": COUNT, "t": NUMBER, "pid": COUNT, "final": FLAG, "received": COUNT, "rejected": COUNTS,
    "fallbacks": COUNT, "missed_deadlines": COUNT, "late_ticks": COUNT, "superseded": COUNT,
}
"""A follower's final realtime counters (status/<i>): field -> kind."""

LEADER_COUNTER_FIELDS: dict[str, str] = {
    "agent": COUNT, "t": NUMBER, "pid": COUNT, "final": FLAG, "published": COUNT, "late_ticks": COUNT,
}
"""The leader's realtime counters (status/0): field -> kind."""


@dataclass(frozen=True)
class ReportShape:
    """What the sizes of a report's arrays must be: from the scenario, for the agent the key names."""

    state_dim: int
    """r n, the size of x_i, xi_hat_i and Delta_hat_i."""
    input_dim: int
    """m_i, the size of agent i's input."""


def _valid_field(kind: str, value: Any, shape: ReportShape) -> bool:
    if kind in (COUNT, INTEGER):
        return isinstance(value, int) and not isinstance(value, bool) and (kind == INTEGER or value >= 0)
    if kind == NUMBER:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if kind == FLAG:
        return isinstance(value, bool)
    if kind == TEXT:
        return isinstance(value, str)
    if kind == MAP:
        return isinstance(value, dict)
    if kind in (WEIGHTS, COUNTS):
        want = COUNT if kind == COUNTS else NUMBER
        return isinstance(value, dict) and all(isinstance(k, str) and _valid_field(want, v, shape)
                                               for k, v in value.items())
    size = {STATE: shape.state_dim, LEADER: shape.state_dim, MATRIX: shape.state_dim ** 2,
            INPUT: shape.input_dim}[kind]
    return isinstance(value, list) and len(value) == size and all(_valid_field(NUMBER, v, shape) for v in value)


def check_report(obj: dict[str, Any], fields: dict[str, str], shape: ReportShape, key_agent: int) -> str | None:
    """Why a decoded report (status or counters) breaks its schema, or None if it is well-formed.

    Every field must be present with its kind and size (from ``shape``), and the agent must be the one whose
    key it arrived on (``key_agent``).
    """
    for name, kind in fields.items():
        if name not in obj:
            return f"no field {name}"
        if not _valid_field(kind, obj[name], shape):
            return f"field {name} is not a valid {kind}"
    if obj["agent"] != key_agent:
        return f"agent {obj['agent']} on the key of {key_agent}"
    return None


def encode_report(kind: str, fields: dict[str, str], body: dict[str, Any]) -> bytes:
    """Bytes of a report (``status``, ``counters``) with exactly the schema's fields (a bug otherwise)."""
    if set(body) != set(fields):
        raise ValueError(f"{kind} fields {sorted(set(body) ^ set(fields))} do not match the schema")
    return encode_map(kind, body)


def encode_map(kind: str, body: dict[str, Any]) -> bytes:
    """Free-form messages (status, events, admin); arrays must already be lists."""
    return msgpack.packb({"v": VERSION, "k": kind, **body}, use_bin_type=True)


def decode_map(data: bytes, kind: str) -> dict[str, Any]:
    """Decode a free-form message of the given kind (version and kind checked)."""
    obj = _loads(data)
    if obj.get("k") != kind:
        raise WireError("kind", f"expected {kind}, got {obj.get('k')!r}")
    return obj


def peek_kind(data: bytes) -> tuple[str, dict[str, Any]]:
    """Decode any message far enough to know its kind (version checked)."""
    obj = _loads(data)
    kind = obj.get("k")
    if not isinstance(kind, str):
        raise WireError("kind", "no kind")
    return kind, obj


class EstimateDecoder:
    """Validates estimates from a fixed set of sources with known shapes, remembering the last accepted order.

    Beyond types and shapes, the receiver may bound the meaning: ``plausible`` says why an estimate's values are
    out of the scenario's range (None if fine), ``max_incarnation`` and ``max_sequence`` bound the order numbers
    (a forged incarnation 2^64 - 1 would make every later genuine message "stale" for ever). Only an estimate
    that passes everything advances the remembered order.
    """

    def __init__(self, state_dim: int, *, plausible: Callable[[Estimate], str | None] | None = None,
                 max_incarnation: int | None = None, max_sequence: int | None = None,
                 order_bound: Callable[[int, int], str | None] | None = None) -> None:
        self.state_dim = state_dim
        self.plausible = plausible
        self.max_incarnation = max_incarnation
        self.max_sequence = max_sequence
        self.order_bound = order_bound
        """Why an (incarnation, sequence) cannot be a sender's now (None if it can): realtime senders count their
        sequence in steps of time since their incarnation started (``agents.runtime.RealtimeOrder``), so one
        flooding with a stolen login cannot push the remembered order beyond where the genuine sender will be
        a moment later, and the genuine one is accepted again as soon as the flood stops."""
        self.stale_after_s: float | None = None
        """If set, an order not after the remembered one is accepted once nothing has advanced that one for this
        long (receiver's monotonic clock): its sender is gone, or was a forger with a newer incarnation, and the
        live sender must be heard again. Safe with an ``order_bound`` that refuses orders too old for the time."""
        self.latest_stamp: Callable[[], float] | None = None
        """If set, the latest stamp a sender may give now (the receiver's run clock plus a bound): a sender whose
        clock runs ahead stamps its state from the run's future, and receivers never take an age below zero, so
        they would fly that far ahead of the leader (``sim.network.ratelimit.realtime_admission``)."""
        self._last: dict[int, tuple[int, int]] = {}
        self._accepted_at: dict[int, float] = {}

    def decode(self, data: bytes, expected_source: int, *, obj: dict[str, Any] | None = None) -> WireEstimate:
        """Decode an ``est`` message that arrived on the key of ``expected_source``; raises WireError."""
        obj = _loads(data) if obj is None else obj
        if obj.get("k") != "est":
            raise WireError("kind", f"expected est, got {obj.get('k')!r}")
        source = _integer(obj, "src")
        if source != expected_source:
            raise WireError("source", f"message claims source {source} on the key of {expected_source}")
        incarnation, sequence, tick = _integer(obj, "inc"), _integer(obj, "seq"), _integer(obj, "tick")
        stamp = _number(obj, "t")
        rn = self.state_dim
        xi, s_hat, delta = _unpack_arrays(obj, (("xi", (rn,)), ("S", (rn, rn)), ("D", (rn,))))
        checksum = obj.get("crc")
        if isinstance(checksum, bool) or not isinstance(checksum, int) or checksum != estimate_checksum(obj):
            raise WireError("checksum", "the estimate's CRC-32 does not match its fields: corrupted on the way")
        if self.max_incarnation is not None and not 0 <= incarnation <= self.max_incarnation:
            raise WireError("range", f"incarnation {incarnation} outside 0..{self.max_incarnation}")
        if self.max_sequence is not None and not 0 <= sequence <= self.max_sequence:
            raise WireError("range", f"sequence {sequence} outside 0..{self.max_sequence}")
        if self.latest_stamp is not None and stamp > (latest := self.latest_stamp()):
            raise WireError("clock", f"stamped t = {stamp:.3f} s, after the latest this receiver takes now "
                                     f"({latest:.3f} s): the sender's clock runs ahead of the run's")
        if self.order_bound is not None:
            why = self.order_bound(incarnation, sequence)
            if why is not None:
                raise WireError("range", why)
        order = (incarnation, sequence)
        last = self._last.get(source)
        now = time.monotonic() if self.stale_after_s is not None else 0.0
        if last is not None and order <= last and (
                self.stale_after_s is None or now - self._accepted_at[source] < self.stale_after_s):
            raise WireError("stale", f"sequence {order} not after {last}")
        estimate = Estimate(source, stamp, xi, s_hat, delta)
        why = self.plausible(estimate) if self.plausible is not None else None
        if why is not None:
            raise WireError("range", why)
        self._last[source] = order
        self._accepted_at[source] = now
        return WireEstimate(estimate, incarnation, sequence, tick)


@dataclass(frozen=True, eq=False)
class Delivery:
    """A validated rx message: the estimate and the weight of the edge that carried it."""

    estimate: WireEstimate
    weight: float
    forward_s: float


def decode_delivery(data: bytes, decoder: EstimateDecoder, source: int, target: int,
                    max_weight: float = math.inf) -> Delivery:
    """Decode rx/<target>/<source>; the embedded estimate is validated by ``decoder``, the weight must lie in
    (0, ``max_weight``]."""
    obj = _loads(data)
    if obj.get("k") != "rx":
        raise WireError("kind", f"expected rx, got {obj.get('k')!r}")
    if obj.get("edge") != f"{source}-{target}":
        raise WireError("edge", f"edge {obj.get('edge')!r} on the key of {source}-{target}")
    weight = _number(obj, "w")
    if weight <= 0.0:
        raise WireError("weight", f"edge weight {weight} <= 0 breaks Assumption 2")
    if weight > max_weight:
        raise WireError("range", f"edge weight {weight:g} beyond {max_weight:g}")
    forward = _number(obj, "ft")
    inner = obj.get("est")
    if not isinstance(inner, bytes):
        raise WireError("type", "est is not bytes")
    return Delivery(decoder.decode(inner, source), weight, forward)
