"""The estimate decoder on its own: what it accepts comes back bit for bit; what it refuses names the field."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from agents import wire
from agents.errors import WireError
from agents.estimate import Estimate

DIM = 3


def _estimate(seq: int = 1, **arrays: np.ndarray) -> bytes:
    rng = np.random.default_rng(seq)
    values = {"xi": rng.normal(size=DIM), "S": rng.normal(size=(DIM, DIM)), "D": rng.normal(size=DIM)} | arrays
    return wire.encode_estimate(Estimate(2, 0.5, values["xi"], values["S"], values["D"]), 1, seq, -1)


def test_accepted_arrays_round_trip_exactly_and_are_independent() -> None:
    xi, s_hat, delta = np.array([1e-300, -0.0, 1e300]), np.arange(9.0).reshape(3, 3) / 7, np.array([3.0, 2, 1])
    decoded = wire.EstimateDecoder(DIM).decode(_estimate(xi=xi, S=s_hat, D=delta), 2).estimate
    # Bit-exact: the wire carries raw float64 bytes, so nothing may round.
    assert decoded.leader_state_estimate.tobytes() == xi.tobytes()
    assert decoded.dynamics_matrix_estimate.tobytes() == s_hat.tobytes()
    assert decoded.displacement_estimate.tobytes() == delta.tobytes()
    assert decoded.dynamics_matrix_estimate.shape == (3, 3)
    # The three arrays share one buffer; writing one must not change another.
    decoded.leader_state_estimate[:] = 7.0
    assert decoded.dynamics_matrix_estimate.tobytes() == s_hat.tobytes()
    assert decoded.displacement_estimate.tobytes() == delta.tobytes()


@pytest.mark.parametrize("field", ["xi", "S", "D"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_value_names_its_array(field: str, bad: float) -> None:
    shape = (DIM, DIM) if field == "S" else (DIM,)
    array = np.ones(shape)
    array.flat[-1] = bad
    with pytest.raises(WireError, match=f"^non_finite: {field} ") as caught:
        wire.EstimateDecoder(DIM).decode(_estimate(**{field: array}), 2)
    assert caught.value.reason == "non_finite"


def test_wrong_shape_and_wrong_byte_count_are_refused_as_shape() -> None:
    decoder = wire.EstimateDecoder(DIM)
    with pytest.raises(WireError, match=r"^shape: S has shape"):
        decoder.decode(_estimate(S=np.ones((DIM, DIM + 1))), 2)
    obj = msgpack.unpackb(_estimate(), raw=False)
    obj["D"] = [[DIM], b"\x00" * (8 * DIM - 1)]
    with pytest.raises(WireError, match=r"^shape: D carries 23 bytes"):
        decoder.decode(msgpack.packb(obj, use_bin_type=True), 2)
    obj["D"] = "not an array"
    with pytest.raises(WireError, match=r"^type: D is not"):
        decoder.decode(msgpack.packb(obj, use_bin_type=True), 2)


def test_a_refused_message_does_not_advance_the_sequence() -> None:
    decoder = wire.EstimateDecoder(DIM)
    with pytest.raises(WireError):
        decoder.decode(_estimate(seq=5, xi=np.array([0.0, np.nan, 0.0])), 2)
    decoder.decode(_estimate(seq=4), 2)  # still accepted: the refused seq 5 was not remembered
    with pytest.raises(WireError, match=r"^stale"):
        decoder.decode(_estimate(seq=4), 2)


def test_the_proxys_corruption_never_passes_the_checksum_and_a_remade_one_reaches_the_later_checks() -> None:
    # The proxy's corruption fault inverts one byte in 50: a flipped float byte passed every check before and
    # reached the observers (the honest senders of a PX4 SIH x5 run were taken for insiders). A CRC-32 misses
    # one corruption in 2^32: none of these 2000.
    from sim.network.fate import corrupt_bytes

    rng = np.random.default_rng(7)
    genuine = _estimate()
    reasons: dict[str, int] = {}
    for _ in range(2000):
        with pytest.raises(WireError) as excinfo:
            wire.EstimateDecoder(DIM).decode(corrupt_bytes(genuine, rng), 2)
        reasons[excinfo.value.reason] = reasons.get(excinfo.value.reason, 0) + 1
    # About a third (727 with this seed) change only values, which nothing but the CRC sees: accepted before.
    assert reasons.get("checksum", 0) > 500, reasons
    obj = msgpack.unpackb(genuine, raw=False)
    forged = {**obj, "seq": obj["seq"] + 1}
    with pytest.raises(WireError) as excinfo:
        wire.EstimateDecoder(DIM).decode(msgpack.packb(forged, use_bin_type=True), 2)
    assert excinfo.value.reason == "checksum"
    remade = msgpack.packb(wire.with_checksum(forged), use_bin_type=True)
    assert wire.EstimateDecoder(DIM).decode(remade, 2).sequence == obj["seq"] + 1  # no secret: judged on the rest
