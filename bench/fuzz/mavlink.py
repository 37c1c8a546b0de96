"""Harnesses of the MAVLink parsers: the simulated vehicle (and its PARAM_SET handler), the bridge."""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import random
import time
from typing import Any

from agents.kinds import Autopilot
from bench.fuzz.core import SPECIAL_FLOATS, Mutator, SurfaceReport, finite_tree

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
            if not finite_tree([s.position_ned_m, s.velocity_ned_mps, s.attitude_q, float(node.autopilot.t)]):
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
            if not finite_tree([store.get(spec.name) for spec in PARAM_SPECS]):
                report.non_finite["parameter"] += 1
    finally:
        vehicle_log.removeHandler(captured)


def _bridge_link(autopilot: Autopilot, key: bytes | None) -> Any:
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
    links = [(_bridge_link(Autopilot.PX4, None), FrameMaker(rng, (176, 400, 511, 512))),
             (_bridge_link(Autopilot.ARDUPILOT, None), FrameMaker(rng, (176, 400, 511, 512))),
             (_bridge_link(Autopilot.PX4, key), FrameMaker(rng, (176, 400, 511, 512), key))]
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
            sample = link.sample()  # what the follower reads, and what the launcher shows
            state = None if sample is None else dataclasses.astuple(sample)
            link.status()
        except Exception as exc:
            report.fail(f"(link {k % 3}: px4, ardupilot, signed) transport._ingest(bytes.fromhex({data.hex()!r}), "
                        "datagram=True, address=None), then LinkIO._handle, sample() and status()", exc)
            continue
        if not finite_tree(state):
            report.non_finite["bridge sample()"] += 1
        after = collections.Counter(p.transport.counters()) + collections.Counter({"malformed": p.counts["malformed"]})
        report.accepted += len(messages)
        report.rejections.update(after - before)
        t = p.telemetry
        for name in ("state_nwu", "attitude_paper_rad"):
            if not finite_tree(getattr(t, name)):
                report.non_finite[f"bridge telemetry.{name}"] += 1
                setattr(t, name, None)  # count each input that lets one through, not the ones after it
