"""``fate`` and the definitions the proxy and the reference loop share: the per-edge stream and the due tick.

"Lockstep = reference" (an ideal- or faulty-network lockstep run equals the in-process loop) holds only if the
proxy and ``LinkChannel`` draw each edge's fates from the same stream and round a delay to the same tick;
``tests/unit/test_lockstep_sync.py`` drives both and compares what arrives when.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.scenario import NetworkFault, load_scenario
from sim.network.fate import (
    CORRUPTION_STREAM,
    IDEAL_FATE,
    Fate,
    corrupt_bytes,
    due_tick,
    edge_rng,
    fate,
)

ROOT = Path(__file__).resolve().parents[2]
EX2 = load_scenario(ROOT / "deploy" / "scenarios" / "ex2.toml")


def test_an_ideal_link_or_an_outage_draws_nothing() -> None:
    # Drawing for them would shift every later fate of the edge: a cut would change what follows it.
    rng = np.random.default_rng(5)
    assert fate(None, rng) is IDEAL_FATE
    assert IDEAL_FATE.delays_s == (0.0,) and not IDEAL_FATE.corrupt  # delivered at once, intact
    assert fate(NetworkFault(edge="all", cut=True), rng) == Fate((), reason="cut")
    assert rng.random() == np.random.default_rng(5).random()


def test_every_message_draws_five_whatever_its_fate() -> None:
    # Faults that differ in one knob keep the others' sequence: after n messages the stream is 5 n draws on.
    rng = np.random.default_rng(5)
    for _ in range(10):
        fate(NetworkFault(edge="all", drop=0.5, duplicate=0.5), rng)
    reference = np.random.default_rng(5)
    reference.random(50)
    assert rng.random() == reference.random()


def test_the_knobs_act_as_their_names_say() -> None:
    rng = np.random.default_rng(1)
    fates = [fate(NetworkFault(edge="all", delay_ms=100.0, jitter_ms=20.0, duplicate=0.5), rng) for _ in range(400)]
    delays = [d for f in fates for d in f.delays_s]
    assert all(0.08 <= d <= 0.12 for d in delays)  # delay +- jitter, in seconds
    copies = sum(len(f.delays_s) == 2 for f in fates) / len(fates)
    assert 0.4 < copies < 0.6  # p = 0.5; 400 draws: the standard deviation is 0.025, so 4 sigma each side
    lost = [fate(NetworkFault(edge="all", drop=1.0), rng) for _ in range(5)]
    assert all(f == Fate((), reason="drop") for f in lost)


def test_a_delay_is_rounded_up_to_whole_ticks_after_the_next() -> None:
    h = 0.02
    assert due_tick(7, 0.0, h) == 8  # what is sent in tick k is used from tick k + 1
    assert due_tick(7, 0.2, h) == 18  # exactly 10 ticks
    assert due_tick(7, 0.14, h) == 15  # exactly 7 ticks, though 0.14 / 0.02 = 7.000000000000001 in floats
    assert due_tick(7, 0.201, h) == 19
    assert due_tick(7, 0.001, h) == 9


def test_edge_streams_differ_by_edge_seed_and_purpose() -> None:
    edge, other = EX2.edge("0-1"), EX2.edge("1-2")
    first = {edge_rng(3, edge).random(), edge_rng(3, other).random(), edge_rng(4, edge).random(),
             edge_rng(3, edge, CORRUPTION_STREAM).random()}
    assert len(first) == 4
    assert edge_rng(3, edge).random() == edge_rng(3, edge).random()


def test_corruption_flips_bytes_reproducibly() -> None:
    payload = bytes(range(200))
    one = corrupt_bytes(payload, np.random.default_rng(2))
    assert one == corrupt_bytes(payload, np.random.default_rng(2)) and len(one) == len(payload)
    assert 1 <= sum(a != b for a, b in zip(one, payload, strict=True)) <= 4  # 200 // 50 positions, maybe repeated
