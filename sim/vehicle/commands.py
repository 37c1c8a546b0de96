"""COMMAND_LONG / COMMAND_INT commands the vehicle accepts: one handler per MAV_CMD in ``COMMAND_HANDLERS``.

Every command is answered with a COMMAND_ACK (by the node) carrying the handler's MAV_RESULT; a command not
in the table is answered UNSUPPORTED, as PX4 does. To add a command: write ``_cmd_<name>(req) -> MAV_RESULT``
and add it to the table. The autopilot side of a command (arming rules, modes) is in
``sim.vehicle.autopilot``; the handlers only decode the parameters.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle import ardupilot
from sim.vehicle.modes import NavState
from sim.vehicle.ports import VehicleNodePort
from sim.vehicle.telemetry import STREAM_DEFAULT_HZ, default_interval_s

if TYPE_CHECKING:
    from sim.vehicle.links import Address, Link

MAV = mavlink2  # enum and message constants of the common dialect

ACCEPTED = MAV.MAV_RESULT_ACCEPTED
DENIED = MAV.MAV_RESULT_DENIED
UNSUPPORTED = MAV.MAV_RESULT_UNSUPPORTED
FAILED = MAV.MAV_RESULT_FAILED

FORCE_MAGIC = 21196  # ARM_DISARM param2 that forces (PX4 still checks external arm commands)
QGC_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER: PX4 tells QGroundControl why a mode change failed


@dataclass(frozen=True)
class CommandRequest:
    """One command as a handler sees it."""

    node: VehicleNodePort
    """The vehicle (its autopilot, links and telemetry)."""
    link: Link
    """The link it arrived on."""
    addr: Address
    """Its sender (answers go there)."""
    params: Sequence[float]
    """param1..param7 (COMMAND_INT: x, y as floats, z as param7)."""
    signal_ok: bool
    """A live offboard setpoint stream (what OFFBOARD requires)."""
    source_component: int
    """The sender's component id."""


def as_int(value: float) -> int | None:
    """A command parameter as the nearest int, or None when not finite (NaN means "unset" in MAVLink)."""
    return round(value) if math.isfinite(value) else None


def _cmd_arm_disarm(req: CommandRequest) -> int:
    ap = req.node.autopilot
    p = req.params
    action = as_int(p[0])
    forced = as_int(p[1]) == FORCE_MAGIC
    if action == 1:
        # ArduCopter arms in GUIDED_NOGPS without a setpoint stream (PX4 needs one for OFFBOARD)
        return ap.arm(req.signal_ok or req.node.speaks_ardupilot)
    if action == 0:
        return ap.disarm(forced)
    ap.say(MAV.MAV_SEVERITY_CRITICAL, f"Unsupported ARM_DISARM param: {p[0]:.3f}")
    return UNSUPPORTED


def _ardupilot_set_mode(req: CommandRequest) -> int:
    """ArduCopter's DO_SET_MODE: param1 base mode (CUSTOM_MODE_ENABLED), param2 the mode number; FAILED for a
    mode it does not know or cannot enter now (GCS_MAVLINK::_set_mode_common)."""
    base, number = as_int(req.params[0]), as_int(req.params[1])
    mode = None if base is None or number is None else ardupilot.requested_mode(base, number)
    if mode is None:
        return FAILED
    ap = req.node.autopilot
    # GUIDED_NOGPS is entered without a setpoint stream (it levels and holds until one arrives)
    if not ap.change_mode(mode.flies_as, signal_ok=True):
        return FAILED
    ap.mode_number = mode.number
    return ACCEPTED


def _cmd_do_set_mode(req: CommandRequest) -> int:
    if req.node.speaks_ardupilot:
        return _ardupilot_set_mode(req)
    # PX4 casts the params to uint8; a non-finite one reads as 0 here
    base, main, sub = ((as_int(x) or 0) & 0xFF for x in req.params[:3])
    from_qgc = req.source_component == QGC_COMPONENT_ID
    return req.node.autopilot.set_mode(base, main, sub, req.signal_ok, from_qgc)


def _cmd_nav_takeoff(req: CommandRequest) -> int:
    return req.node.autopilot.takeoff(float(req.params[6]), req.signal_ok)


def _cmd_nav_land(req: CommandRequest) -> int:
    return req.node.autopilot.command_mode(NavState.AUTO_LAND, req.signal_ok)


def _cmd_nav_return_to_launch(req: CommandRequest) -> int:
    return req.node.autopilot.command_mode(NavState.AUTO_RTL, req.signal_ok)


def _cmd_do_flighttermination(req: CommandRequest) -> int:
    return req.node.autopilot.flight_termination(req.params[0] > 0.5)


def _cmd_run_prearm_checks(req: CommandRequest) -> int:
    return ACCEPTED


def _cmd_set_message_interval(req: CommandRequest) -> int:
    """MAV_CMD_SET_MESSAGE_INTERVAL on the link it arrived on (PX4: per MAVLink instance)."""
    msg_id, interval_us = as_int(req.params[0]), float(req.params[1])
    if msg_id == MAV.MAVLINK_MSG_ID_HEARTBEAT or msg_id not in STREAM_DEFAULT_HZ or not math.isfinite(interval_us):
        return FAILED  # PX4 refuses to change the heartbeat and unknown streams
    link = req.link
    stream = link.streams[msg_id]
    if interval_us < -0.00001:
        stream.interval_s = 0.0  # -1: stop the stream
    elif interval_us > 0.00001:
        # at most 1 kHz (the loop's tick floor is 2 ms anyway), at least once in ~11 days
        stream.interval_s = min(1e6, max(1e-3, interval_us / 1e6))
    else:
        stream.interval_s = default_interval_s(
            msg_id, link.is_api, req.node.config.telemetry_rate_scale, silent=req.node.speaks_ardupilot
        )
    stream.next_due = req.node.now_s()
    return ACCEPTED


def send_message_interval(req: CommandRequest, msg_id: int | None) -> int:
    """MESSAGE_INTERVAL of a stream on this link to the requester (-1: not streamed)."""
    if msg_id is None or not 0 <= msg_id <= 0xFFFF:
        return FAILED
    link = req.link
    stream = link.streams.get(msg_id)
    interval_us = -1 if stream is None or stream.interval_s <= 0.0 else min(2**31 - 1, int(stream.interval_s * 1e6))
    req.node.send(link, link.mav.message_interval_encode(msg_id, interval_us), [req.addr])
    return ACCEPTED


def send_requested(req: CommandRequest, msg_id: int | None) -> int:
    """MAV_CMD_REQUEST_MESSAGE: the message first, then ACCEPTED; DENIED for a message we cannot make."""
    node = req.node
    node.catch_up()
    msg = node.telemetry.build(msg_id, req.link.mav) if msg_id is not None else None
    if msg is None:
        return DENIED
    node.send(req.link, msg, [req.addr])
    return ACCEPTED


def _cmd_get_message_interval(req: CommandRequest) -> int:
    return send_message_interval(req, as_int(req.params[0]))


def _cmd_request_message(req: CommandRequest) -> int:
    msg_id = as_int(req.params[0])
    if msg_id == MAV.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
        return send_message_interval(req, as_int(req.params[1]))
    return send_requested(req, msg_id)


def _cmd_request_autopilot_capabilities(req: CommandRequest) -> int:
    return send_requested(req, MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION)


def _cmd_get_home_position(req: CommandRequest) -> int:
    return send_requested(req, MAV.MAVLINK_MSG_ID_HOME_POSITION)


COMMAND_HANDLERS: dict[int, Callable[[CommandRequest], int]] = {
    MAV.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
    MAV.MAV_CMD_DO_SET_MODE: _cmd_do_set_mode,
    MAV.MAV_CMD_NAV_TAKEOFF: _cmd_nav_takeoff,
    MAV.MAV_CMD_NAV_LAND: _cmd_nav_land,
    MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_nav_return_to_launch,
    MAV.MAV_CMD_DO_FLIGHTTERMINATION: _cmd_do_flighttermination,
    MAV.MAV_CMD_RUN_PREARM_CHECKS: _cmd_run_prearm_checks,
    MAV.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
    MAV.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
    MAV.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
    MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_autopilot_capabilities,
    MAV.MAV_CMD_GET_HOME_POSITION: _cmd_get_home_position,
}
"""MAV_CMD -> handler returning the MAV_RESULT of the COMMAND_ACK."""
