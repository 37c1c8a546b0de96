"""Range-checked parameters of the simulated vehicle: every parameter has a type and a valid range, and a
PARAM_SET that is not finite, out of range, of the wrong type or for an unknown name is refused.

The ranges are PX4's parameter metadata (``@min`` / ``@max`` of the ``*_params.c`` files, ``min`` / ``max`` of the
``*_params.yaml`` ones; the rows cite the file). A refused set leaves the value unchanged and is answered the
way MAVLink shows a refusal: a PARAM_VALUE with the current value (the client sees its value did not take),
plus a STATUSTEXT warning that names the parameter and the rule, and a counter. The in-process tests drive a
real ``VehicleNode`` with frames packed by pymavlink and read its replies back with pymavlink's parser; no
sockets (``tests/integration/test_vehicle_params.py`` does the same over UDP to ``python -m sim.vehicle``).
"""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.autopilot import Autopilot
from sim.vehicle.links import Link, LinkConfig
from sim.vehicle.node import NodeConfig, VehicleNode
from sim.vehicle.params import PARAM_SPECS, ParamRefused, ParamSpec, ParamStore, float_bits_from_int
from sim.vehicle.physics import PhysicsParams, VehicleState
from sim.vehicle.telemetry import GeoOrigin

MAV = mavlink2
REAL32 = MAV.MAV_PARAM_TYPE_REAL32
INT32 = MAV.MAV_PARAM_TYPE_INT32
CLIENT = ("127.0.0.1", 14540)


def _f32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


# ------------------------------------------------------------------------------------------------ the table


def test_every_parameter_has_a_type_a_finite_range_that_holds_its_default_and_a_source() -> None:
    names = [spec.name for spec in PARAM_SPECS]
    assert len(names) == len(set(names)) == len(ParamStore())
    for spec in PARAM_SPECS:
        assert len(spec.name) <= 16  # PARAM_SET's param_id is char[16]
        assert math.isfinite(spec.minimum) and math.isfinite(spec.maximum)
        assert spec.minimum <= spec.default <= spec.maximum, spec.name
        assert spec.source, spec.name
        if spec.is_int:
            assert spec.minimum.is_integer() and spec.maximum.is_integer(), spec.name


@pytest.mark.parametrize(
    ("name", "low", "high"),
    [
        # PX4 commander_params.yaml: COM_OF_LOSS_T min 0, max 60; COM_OBL_RC_ACT an enum 0..7
        ("COM_OF_LOSS_T", 0.0, 60.0),
        ("COM_OBL_RC_ACT", 0.0, 7.0),
        # PX4 multicopter_position_control_params.yaml: MPC_THR_HOVER min 0.1, max 0.8
        ("MPC_THR_HOVER", 0.1, 0.8),
        # PX4 mavlink_params.c: MAV_SYS_ID 1..250
        ("MAV_SYS_ID", 1.0, 250.0),
        # PX4 multicopter_position_control_limits_params.yaml: MPC_TILTMAX_AIR 20..89 deg
        ("MPC_TILTMAX_AIR", 20.0, 89.0),
    ],
)
def test_ranges_are_px4_metadata(name: str, low: float, high: float) -> None:
    spec = ParamStore().spec(name)
    assert (spec.minimum, spec.maximum) == (low, high)
    assert "PX4" in spec.source


def test_a_spec_whose_default_is_outside_its_range_is_a_programming_error() -> None:
    with pytest.raises(ValueError, match="outside"):
        ParamSpec("X", 5.0, False, 0.0, 1.0, "test", "test")
    with pytest.raises(ValueError, match="integer bounds"):
        ParamSpec("X", 1.0, True, 0.0, 1.5, "test", "test")


# ------------------------------------------------------------------------------------------------ the rules


def test_decode_set_refuses_each_rule_with_its_counter_and_a_text_naming_the_parameter() -> None:
    store = ParamStore()
    cases = [
        ("NO_SUCH_PARAM", 1.0, REAL32, "param_unknown", "[pm] unknown param: NO_SUCH_PARAM"),
        ("COM_OF_LOSS_T", 2.0, INT32, "param_type_mismatch", "[pm] param types mismatch param: COM_OF_LOSS_T"),
        ("COM_OF_LOSS_T", 1e30, REAL32, "param_rejected", "[pm] COM_OF_LOSS_T refused: not in [0, 60]"),
        ("COM_OF_LOSS_T", math.nan, REAL32, "param_rejected", "[pm] COM_OF_LOSS_T refused: not finite"),
        ("COM_OF_LOSS_T", -math.inf, REAL32, "param_rejected", "[pm] COM_OF_LOSS_T refused: not finite"),
        ("COM_OF_LOSS_T", -1.0, REAL32, "param_rejected", "[pm] COM_OF_LOSS_T refused: not in [0, 60]"),
        ("SYS_AUTOSTART", float_bits_from_int(-1), INT32, "param_rejected",
         "[pm] SYS_AUTOSTART refused: not in [0, 9999999]"),
    ]
    for name, value, ptype, reason, text in cases:
        with pytest.raises(ParamRefused) as refused:
            store.decode_set(name, value, ptype)
        assert (refused.value.reason, refused.value.text) == (reason, text)
        assert len(text) <= 50  # STATUSTEXT carries 50 characters: the name and the rule must fit
    assert store.get("COM_OF_LOSS_T") == 1.0  # decode_set stores nothing


def test_every_refusal_text_fits_a_statustext() -> None:
    for spec in PARAM_SPECS:
        for text in (f"[pm] {spec.name} refused: not in {spec.range_text}",
                     f"[pm] param types mismatch param: {spec.name}"):
            assert len(text) <= 50, text


def test_real32_bounds_are_compared_in_float32() -> None:
    # 0.8 travels as float32 0.800000012 > 0.8: the bound itself must be accepted, the next float32 not
    store = ParamStore()
    assert store.decode_set("MPC_THR_HOVER", _f32(0.8), REAL32) == _f32(0.8)
    assert store.decode_set("MPC_THR_HOVER", _f32(0.1), REAL32) == _f32(0.1)
    above = struct.unpack("<f", struct.pack("<i", struct.unpack("<i", struct.pack("<f", 0.8))[0] + 1))[0]
    with pytest.raises(ParamRefused, match="not in"):
        store.decode_set("MPC_THR_HOVER", above, REAL32)


def test_int32_is_checked_after_decoding_its_bytes() -> None:
    store = ParamStore()
    assert store.decode_set("COM_OBL_RC_ACT", float_bits_from_int(4), INT32) == 4.0  # PX4's bytewise encoding
    # 4 sent as a real-valued float (ArduPilot's habit) reads 1082130432 from its bytes: out of range
    with pytest.raises(ParamRefused, match=r"not in \[0, 7\]"):
        store.decode_set("COM_OBL_RC_ACT", 4.0, INT32)
    with pytest.raises(ParamRefused, match=r"not in \[0, 7\]"):
        store.decode_set("COM_OBL_RC_ACT", float_bits_from_int(8), INT32)


# ------------------------------------------------------------------------------------------------ in-process node


class _Recorder:
    """A socket that keeps what the vehicle sends."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data: bytes, addr: Any) -> int:
        self.sent.append(bytes(data))
        return len(data)

    def close(self) -> None:
        pass


class _Clock:
    def __init__(self) -> None:
        self.t_s = 0.0

    def __call__(self) -> float:
        self.t_s += 0.001
        return self.t_s


class _Vehicle:
    """A ``VehicleNode`` with one API link on a recording socket, and a pymavlink client to talk to it."""

    def __init__(self) -> None:
        physics = PhysicsParams()
        state = VehicleState.initial((0.0, 0.0, -10.0), (0.0, 0.0, 0.0), 0.0, physics)
        config = LinkConfig("api", ("127.0.0.1", 0), CLIENT, 0)
        self.node = VehicleNode(NodeConfig(sysid=1, links=(config,), origin=GeoOrigin()),
                                Autopilot(physics, ParamStore({}), state), clock=_Clock(), wall_clock=lambda: 1.7e9)
        self.sock = _Recorder()
        self.link = Link(config, self.sock, 1)  # type: ignore[arg-type]
        self.node._links.links.append(self.link)  # as VehicleNode.open does, without binding a socket
        self.client = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
        self.parser = mavlink2.MAVLink(None)

    def param_set(self, name: str, value: float, ptype: int) -> list[Any]:
        """Send one PARAM_SET; the messages the vehicle answers with."""
        frame = self.client.param_set_encode(1, 1, name.encode(), value, ptype).pack(self.client)
        self.sock.sent.clear()
        self.node.handle_datagram(self.link, bytes(frame), CLIENT)
        self.node._links.flush()
        return [msg for datagram in self.sock.sent for msg in self.parser.parse_buffer(datagram) or []]


def _one(messages: list[Any], mtype: str) -> Any:
    found = [m for m in messages if m.get_type() == mtype]
    assert len(found) == 1, [m.get_type() for m in messages]
    return found[0]


def test_an_out_of_range_set_is_answered_with_the_unchanged_value_a_warning_and_a_count() -> None:
    vehicle = _Vehicle()
    for value in (1e30, math.nan, -1.0):
        replies = vehicle.param_set("COM_OF_LOSS_T", value, REAL32)
        pv = _one(replies, "PARAM_VALUE")
        assert (pv.param_id, pv.param_value, pv.param_type) == ("COM_OF_LOSS_T", 1.0, REAL32)  # did not take
        text = _one(replies, "STATUSTEXT")
        assert text.severity == MAV.MAV_SEVERITY_WARNING
        assert "COM_OF_LOSS_T" in text.text and ("not finite" in text.text or "not in [0, 60]" in text.text)
    assert vehicle.node.counters["param_rejected"] == 3
    assert vehicle.node.autopilot.loss_timeout_s == 1.0  # the offboard-loss failsafe still fires after 1 s
    # a valid value takes, and is read back
    pv = _one(vehicle.param_set("COM_OF_LOSS_T", 2.5, REAL32), "PARAM_VALUE")
    assert pv.param_value == 2.5 and vehicle.node.autopilot.loss_timeout_s == 2.5
    assert vehicle.node.counters["param_rejected"] == 3


def test_a_wrong_type_is_answered_with_the_current_value_and_an_unknown_name_with_a_warning_only() -> None:
    vehicle = _Vehicle()
    replies = vehicle.param_set("COM_OBL_RC_ACT", 4.0, REAL32)  # an INT32 parameter sent as REAL32
    pv = _one(replies, "PARAM_VALUE")
    assert pv.param_type == INT32 and struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 5  # Hold
    assert "param types mismatch param: COM_OBL_RC_ACT" in _one(replies, "STATUSTEXT").text
    replies = vehicle.param_set("NO_SUCH_PARAM", 1.0, REAL32)
    assert not [m for m in replies if m.get_type() == "PARAM_VALUE"]  # there is no value to show
    assert "unknown param: NO_SUCH_PARAM" in _one(replies, "STATUSTEXT").text
    assert vehicle.node.counters["param_type_mismatch"] == 1 and vehicle.node.counters["param_unknown"] == 1
    # the INT32 set in PX4's encoding takes
    pv = _one(vehicle.param_set("COM_OBL_RC_ACT", float_bits_from_int(4), INT32), "PARAM_VALUE")
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
    assert vehicle.node.autopilot.params.get("COM_OBL_RC_ACT") == 4.0


def test_an_out_of_range_hover_thrust_does_not_reach_the_physics() -> None:
    vehicle = _Vehicle()
    before = vehicle.node.autopilot.physics.hover_thrust
    for value in (0.0, 0.9, 1e30, -0.5):
        assert _one(vehicle.param_set("MPC_THR_HOVER", value, REAL32), "PARAM_VALUE").param_value == 0.5
    assert vehicle.node.autopilot.physics.hover_thrust == before
    _one(vehicle.param_set("MPC_THR_HOVER", 0.6, REAL32), "PARAM_VALUE")
    assert vehicle.node.autopilot.physics.hover_thrust == pytest.approx(0.6)  # ideal profile: follows the parameter


def test_the_ardupilot_table_is_arducopters_and_c_cast() -> None:
    from sim.vehicle.ardupilot import ARDUPILOT_PARAM_SPECS, ARDUPILOT_PARAMS

    internal = {spec.name for spec in PARAM_SPECS}
    for spec in ARDUPILOT_PARAM_SPECS:
        assert spec.stands_for is None or spec.stands_for in internal, spec.name
        assert spec.param_type in (MAV.MAV_PARAM_TYPE_INT8, MAV.MAV_PARAM_TYPE_INT16, MAV.MAV_PARAM_TYPE_INT32,
                                   MAV.MAV_PARAM_TYPE_REAL32), spec.name
    store = ParamStore({"MPC_THR_HOVER": 0.39}, ARDUPILOT_PARAMS)
    assert "MPC_THR_HOVER" not in store and "MOT_THST_HOVER" in store  # clients see ArduPilot's names only
    assert store.wire_value("GUID_OPTIONS") == (0.0, MAV.MAV_PARAM_TYPE_INT32)  # C-cast: 0 is 0.0, not its bytes
    assert store.decode_set("GUID_OPTIONS", 8.0, MAV.MAV_PARAM_TYPE_INT32) == 8.0
    for bad, reason in ((8.5, "not an integer"), (1e30, "not in"), (math.nan, "not finite")):
        with pytest.raises(ParamRefused, match=reason):
            store.decode_set("GUID_OPTIONS", bad, MAV.MAV_PARAM_TYPE_INT32)
    with pytest.raises(ParamRefused, match="mismatch"):
        store.decode_set("ATC_ANGLE_BOOST", 1.0, MAV.MAV_PARAM_TYPE_INT32)  # it is an INT8
    store.set("MOT_THST_HOVER", 0.37)
    assert store.get("MPC_THR_HOVER") == 0.37  # one value, two names: the autopilot reads PX4's
    store.set("GUID_TIMEOUT", 2.0)
    assert store.get("COM_OF_LOSS_T") == 2.0
