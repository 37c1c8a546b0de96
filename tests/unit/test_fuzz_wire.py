"""A seeded slice of ``bench.fuzz`` on the wire decoders: valid, mutated and random messages are either decoded
or refused with a ``WireError`` reason, and nothing non-finite reaches a decoded value.

The full run (10^5 inputs a surface) is ``python -m bench.fuzz``; here 1500 inputs a surface, a fraction of a second
each, from a fixed seed so a failure reproduces.
"""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from agents import wire
from agents.errors import WireError
from agents.estimate import Estimate
from bench.fuzz.surfaces import run_surface

INPUTS = 1500


@pytest.mark.parametrize("surface", ["wire.estimate", "wire.delivery", "wire.clock", "wire.report", "wire.peek_kind"])
def test_a_wire_decoder_refuses_garbage_cleanly_and_lets_no_nan_through(surface: str) -> None:
    report = run_surface(surface, INPUTS, seed=7)
    assert report.inputs == INPUTS
    assert report.unexpected == 0, report.text()
    assert not report.non_finite, report.text()
    # The slice exercises both sides: some inputs decode, and a good part is refused.
    assert 0 < report.accepted < INPUTS and sum(report.rejections.values()) > INPUTS // 4, report.text()


def _estimate_map() -> dict[str, object]:
    estimate = Estimate(2, 0.5, np.zeros(3), np.eye(3), np.ones(3))
    return msgpack.unpackb(wire.encode_estimate(estimate, 1, 1, 0), raw=False)


@pytest.mark.parametrize("version", [True, 1.0, "1", [1], None])
def test_the_schema_version_must_be_the_integer_itself(version: object) -> None:
    # msgpack keeps bool, float and int apart; Python's True == 1.0 == 1 must not let another type through.
    obj = _estimate_map() | {"v": version}
    with pytest.raises(WireError, match=r"^version"):
        wire.EstimateDecoder(3).decode(msgpack.packb(obj, use_bin_type=True), 2)
    with pytest.raises(WireError, match=r"^version"):
        wire.peek_kind(msgpack.packb(obj, use_bin_type=True))


def test_the_integer_version_still_decodes() -> None:
    data = msgpack.packb(_estimate_map(), use_bin_type=True)
    assert wire.EstimateDecoder(3).decode(data, 2).estimate.source == 2
