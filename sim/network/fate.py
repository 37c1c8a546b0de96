"""What a network fault does to one message, and the random streams and tick rounding that decide it.

``fate`` is the one place that decides what happens to a message on a link: the in-process reference loop
(``sim.network.channel.LinkChannel``, in ticks) and the proxy (``sim.network.proxy``, in ticks in lockstep and in
seconds in realtime) both call it, so a fault means the same thing everywhere. For "lockstep = reference" the two
must also draw from the same per-edge stream (``edge_rng``) and round a delay to the same tick (``due_tick``):
both are defined here, once. Draws happen in a fixed order per message, so a seed reproduces a run.

Adding a network fault kind: its effect in ``fate`` and its entry in ``KNOBS`` here (the fault admin validates
runtime requests from it), a field of ``agents.scenario.NetworkFault`` with its scenario parsing, and its
`swarm fault` option (``sim/admin.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from agents.scenario import Edge, NetworkFault

FATE_STREAM: Final = 7
"""Last word of the seed of an edge's fate draws (``edge_rng``)."""
CORRUPTION_STREAM: Final = 99
"""Last word of the seed of the bytes an edge's corruption flips (``edge_rng``)."""

KNOBS: Final[dict[str, str]] = {
    "drop": "probability",
    "delay_ms": "milliseconds",
    "jitter_ms": "milliseconds",
    "duplicate": "probability",
    "reorder": "probability",
    "corrupt": "probability",
}
"""The numeric knobs of a ``NetworkFault`` that a runtime request may set, each with what it measures (a
probability lies in [0, 1], a duration in milliseconds is >= 0). An outage (``cut``) is set by its duration."""


@dataclass(frozen=True)
class Fate:
    """What happens to one message: the delays (s) of the copies delivered (none: lost), and corruption."""

    delays_s: tuple[float, ...]
    corrupt: bool = False
    reason: str = ""
    """Why nothing was delivered: 'cut' or 'drop' (empty when delivered)."""


IDEAL_FATE: Final = Fate((0.0,))
"""The fate of every message on an ideal link (no network fault in force): ``fate`` returns it and draws nothing,
so a caller may skip the call on its hot path."""


def edge_rng(seed: int, edge: Edge, stream: int = FATE_STREAM) -> np.random.Generator:
    """The seeded generator of one edge's draws: one stream per (run seed, edge, purpose).

    Per edge, so that in lockstep an edge's draws come in that edge's tick order whatever the interleaving of the
    participants; the proxy and the reference loop must build it the same way to take the same fates.
    """
    return np.random.default_rng([seed, edge.source, edge.target, stream])


def due_tick(sent_tick: int, delay_s: float, step_s: float) -> int:
    """The tick a message sent in ``sent_tick`` with ``delay_s`` is delivered for: k + 1 + ceil(delay / h).

    What is sent in tick k is used from tick k + 1 (the discrete scheme); a delay postpones it by whole ticks,
    rounded up (the 1e-9 keeps a delay of exactly n ticks, e.g. 200 ms at h = 20 ms, at n despite rounding).
    """
    return sent_tick + 1 + max(0, math.ceil(delay_s / step_s - 1e-9))


def fate(fault: NetworkFault | None, rng: np.random.Generator) -> Fate:
    """Decide a message's fate under ``fault`` (None: ideal link), drawing from the edge's ``rng``."""
    if fault is None:
        return IDEAL_FATE
    if fault.cut:
        return Fate((), reason="cut")
    draws = rng.random(5)  # always five draws, so faults that differ in one knob keep the others' sequence
    if draws[0] < fault.drop:
        return Fate((), reason="drop")
    delay_s = max(0.0, (fault.delay_ms + fault.jitter_ms * (2.0 * draws[1] - 1.0)) / 1000.0)
    if draws[2] < fault.reorder:
        delay_s += 2.0 * (fault.delay_ms + fault.jitter_ms + 10.0) / 1000.0  # held back past its successor
    copies = (delay_s, delay_s) if draws[3] < fault.duplicate else (delay_s,)
    return Fate(copies, corrupt=bool(draws[4] < fault.corrupt))


def corrupt_bytes(payload: bytes, rng: np.random.Generator) -> bytes:
    """A corrupted copy of ``payload``: one byte in 50 (at least one) inverted, at positions drawn from ``rng``
    (the edge's ``CORRUPTION_STREAM``). The receiver's validation then rejects it."""
    data = bytearray(payload)
    for index in rng.integers(0, len(data), size=max(1, len(data) // 50)):
        data[int(index)] ^= 0xFF
    return bytes(data)
