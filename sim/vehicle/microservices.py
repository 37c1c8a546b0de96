"""MAVLink request/answer protocols other than commands: parameters (PARAM_*), missions (answered empty),
time sync and ping; one handler per incoming message type in ``MESSAGE_HANDLERS``.

A handler is called as ``handler(node, link, msg, addr)`` and answers through ``node.send(link, reply,
[addr])``. To act on another incoming message type: write a handler and add it to the table (and, if the
message has target fields, to the node's ``TARGETED_MSG_TYPES``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle import ardupilot
from sim.vehicle.params import ParamRefused
from sim.vehicle.ports import VehicleNodePort

if TYPE_CHECKING:
    from sim.vehicle.links import Address, Link

logger = logging.getLogger(__name__)

MAV = mavlink2  # enum and message constants of the common dialect


# ---------------------------------------------------------------- parameters


def _send_param(node: VehicleNodePort, link: Link, addr: Address, name: str, by_name: bool = False) -> None:
    store = node.autopilot.params
    value, ptype = store.wire_value(name)
    index = store.index(name)
    if by_name and store.dialect.read_by_name_index is not None:
        index = store.dialect.read_by_name_index  # ArduPilot answers a read by name with 65535
    msg = link.mav.param_value_encode(name.encode(), value, ptype, len(store), index)
    node.send(link, msg, [addr])


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).rstrip("\x00")


def _on_param_request_list(node: VehicleNodePort, link: Link, msg: Any, addr: Address) -> None:
    for name in node.autopilot.params.names:
        _send_param(node, link, addr, name)


def _on_param_request_read(node: VehicleNodePort, link: Link, msg: Any, addr: Address) -> None:
    store = node.autopilot.params
    index = int(msg.param_index)
    if index >= 0:
        if index >= len(store):
            node.counters["param_unknown"] += 1
            return
        name = store.names[index]
    else:
        name = _param_name(msg.param_id)
        if name not in store:
            node.counters["param_unknown"] += 1
            node.statustext(MAV.MAV_SEVERITY_INFO, f"[pm] unknown param: {name}")
            return
    _send_param(node, link, addr, name, by_name=index < 0)


def _on_param_set(node: VehicleNodePort, link: Link, msg: Any, addr: Address) -> None:
    store = node.autopilot.params
    name = _param_name(msg.param_id)
    try:
        value = store.decode_set(name, float(msg.param_value), int(msg.param_type))
    except ParamRefused as refused:
        node.counters[refused.reason] += 1
        node.statustext(MAV.MAV_SEVERITY_WARNING, refused.text)
        logger.warning("PARAM_SET %s = %r (type %d) refused: %s", name, msg.param_value, msg.param_type, refused)
        if name in store:  # the unchanged value: how a refused set shows in MAVLink (the client's did not take)
            _send_param(node, link, addr, name, by_name=True)
        return
    node.catch_up()  # the old value applied until now
    store.set(name, value)
    node.autopilot.on_param_changed(name)
    logger.info("param %s set to %g", name, store.get(name))
    _send_param(node, link, addr, name, by_name=True)


# ---------------------------------------------------------------- ArduPilot's stream requests


def _on_request_data_stream(node: VehicleNodePort, link: Link, msg: Any, addr: Address) -> None:
    """REQUEST_DATA_STREAM (ArduPilot): start (at req_message_rate Hz) or stop a group of messages on this link;
    PX4 does not implement it (counted, ignored)."""
    if not node.speaks_ardupilot:
        node.counters["unhandled_message"] += 1
        return
    ids = ardupilot.data_stream_messages(int(msg.req_stream_id))
    if not ids:
        node.counters["data_stream_unknown"] += 1
        return
    rate_hz = int(msg.req_message_rate)
    interval = 1.0 / min(rate_hz, 400) if int(msg.start_stop) and rate_hz > 0 else 0.0
    for msg_id in ids:
        stream = link.streams[msg_id]
        stream.interval_s = interval
        stream.next_due = node.now_s()


# ---------------------------------------------------------------- mission (always empty)


def _on_mission_request_list(node: VehicleNodePort, link: Link, msg: Any, addr: Address) -> None:
    mission_type = int(getattr(msg, "mission_type", 0))
    reply = link.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0, mission_type)
    node.send(link, reply, [addr])


def _on_mission_count(node: VehicleNodePort, link: Link, msg: Any, addr: Address) -> None:
    mission_type = int(getattr(msg, "mission_type", 0))
    result = MAV.MAV_MISSION_ACCEPTED if int(msg.count) == 0 else MAV.MAV_MISSION_UNSUPPORTED
    reply = link.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type)
    node.send(link, reply, [addr])


def _on_mission_clear_all(node: VehicleNodePort, link: Link, msg: Any, addr: Address) -> None:
    mission_type = int(getattr(msg, "mission_type", 0))
    reply = link.mav.mission_ack_encode(
        msg.get_srcSystem(), msg.get_srcComponent(), MAV.MAV_MISSION_ACCEPTED, mission_type
    )
    node.send(link, reply, [addr])


# ---------------------------------------------------------------- time sync, ping


def _on_timesync(node: VehicleNodePort, link: Link, msg: Any, addr: Address) -> None:
    if int(msg.tc1) == 0:  # a request: answer with our time in ns, echoing theirs
        now_ns = int(node.now_s() * 1e9)
        node.send(link, link.mav.timesync_encode(now_ns, int(msg.ts1)), [addr])


def _on_ping(node: VehicleNodePort, link: Link, msg: Any, addr: Address) -> None:
    if int(msg.target_system) == 0 and int(msg.target_component) == 0:
        reply = link.mav.ping_encode(int(msg.time_usec), int(msg.seq), msg.get_srcSystem(), msg.get_srcComponent())
        node.send(link, reply, [addr])


MESSAGE_HANDLERS: dict[str, Callable[[VehicleNodePort, Link, Any, Address], None]] = {
    "PARAM_REQUEST_LIST": _on_param_request_list,
    "PARAM_REQUEST_READ": _on_param_request_read,
    "PARAM_SET": _on_param_set,
    "REQUEST_DATA_STREAM": _on_request_data_stream,
    "MISSION_REQUEST_LIST": _on_mission_request_list,
    "MISSION_COUNT": _on_mission_count,
    "MISSION_CLEAR_ALL": _on_mission_clear_all,
    "TIMESYNC": _on_timesync,
    "PING": _on_ping,
}
"""Incoming message type -> handler (setpoints and commands are the node's own)."""
