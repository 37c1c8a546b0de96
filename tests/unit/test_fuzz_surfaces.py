"""A seeded slice of ``bench.fuzz`` on the other input surfaces: the launcher's status table, the recorder, the
fault admin, the scenario loader, the simulated vehicle's and the bridge's MAVLink parsers, and the vehicle's
PARAM_SET handler.

Each surface gets 1500 inputs (the status table 1000): valid, structurally mutated, byte-mutated, random, from a
fixed seed. It must refuse every bad one its documented way (a ``ScenarioError``, a ``{"ok": false}`` reply, a
counted drop), never with another exception, and let no NaN or infinity into what it accepts. The surfaces where
the fuzzer found a bug are marked xfail (strict: the mark must go once the bug is fixed), the bug named in the
reason.
"""

from __future__ import annotations

import random
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from bench.fuzz.core import Mutator
from bench.fuzz.mavlink import FrameMaker
from bench.fuzz.surfaces import run_surface
from tests.unit.test_fuzz_wire import INPUTS

KNOWN_BUGS: dict[str, str] = {}
"""Surface -> the bug the fuzzer found there, while one is open (none now)."""


def _surface(name: str) -> Any:
    if name in KNOWN_BUGS:
        return pytest.param(name, marks=pytest.mark.xfail(strict=True, reason=KNOWN_BUGS[name]))
    return pytest.param(name)


@pytest.mark.parametrize("surface", [_surface(name) for name in (
    "status_board", "recorder", "admin", "scenario", "vehicle", "vehicle.param_set", "bridge")])
def test_a_surface_refuses_garbage_cleanly_and_lets_no_nan_through(surface: str) -> None:
    inputs = INPUTS * 2 // 3 if surface == "status_board" else INPUTS  # each of its inputs redraws the table
    report = run_surface(surface, inputs, seed=7)
    assert report.inputs == inputs
    assert report.unexpected == 0, report.text()
    assert not report.non_finite, report.text()
    # The slice reaches past the first check: some inputs are taken, and some refused.
    assert report.accepted > 0 and sum(report.rejections.values()) > 0, report.text()


def test_the_mutator_is_seeded_and_changes_what_it_mutates() -> None:
    doc = {"a": [1.0, 2.0], "b": {"c": "text"}}
    first, again = (Mutator(random.Random(3)).mutate(doc) for _ in range(2))
    assert repr(first) == repr(again)  # repr: a NaN never equals itself
    mutants = [Mutator(random.Random(seed)).mutate(doc) for seed in range(50)]
    assert sum(repr(m) != repr(doc) for m in mutants) >= 45
    assert doc == {"a": [1.0, 2.0], "b": {"c": "text"}}  # the original is never changed


def test_a_fixed_checksum_lets_a_mutated_frame_reach_the_decoder() -> None:
    maker = FrameMaker(random.Random(1), (400,))
    frame = bytearray(maker.frame(("HEARTBEAT",)))
    frame[10] ^= 0xFF  # a payload byte: the CRC no longer matches
    parser = mavlink2.MAVLink(None)
    with pytest.raises(mavlink2.MAVError, match="CRC"):
        parser.decode(bytearray(frame))
    assert parser.decode(bytearray(maker.fix_crc(bytes(frame)))).get_type() == "HEARTBEAT"


def test_the_param_set_surface_catches_a_vehicle_that_stores_what_it_is_sent(monkeypatch: pytest.MonkeyPatch) -> None:
    # the harness must be able to fail: a store that takes any value of the right type (real PX4's behaviour,
    # COM_OF_LOSS_T = 1e30 included) lets out-of-range and non-finite values in, and the surface says so
    from sim.vehicle.params import ParamStore, int_from_float_bits

    def take_anything(self: ParamStore, name: str, param_value: float, param_type: int) -> float:
        spec = self.spec(name)  # an unknown name still raises KeyError: the handler's bug to report
        return float(int_from_float_bits(param_value)) if spec.is_int else float(param_value)

    monkeypatch.setattr(ParamStore, "decode_set", take_anything)
    report = run_surface("vehicle.param_set", 300, seed=7)
    assert report.unexpected > 0
    assert any(" stored" in text for texts in report.failures.values() for text in texts), report.text()
