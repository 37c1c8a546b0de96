"""The UDP ``VehicleNode``: one simulated vehicle's MAVLink face (links, setpoints, lockstep time, commands,
telemetry streams) around the pure ``Autopilot``, a single-threaded ``select`` loop; and ``main(argv)``, the
``swarm vehicle`` / ``python -m sim.vehicle`` command line.

Incoming messages are dispatched by type: SET_ATTITUDE_TARGET (setpoints and lockstep time) and the commands
(COMMAND_LONG, COMMAND_INT, SET_MODE; handlers in ``sim.vehicle.commands``) here, the other protocols in
``sim.vehicle.microservices``. Outgoing telemetry is encoded by ``sim.vehicle.telemetry``.

pymavlink: the MAVLink 2 ``common`` dialect is imported directly (``pymavlink.dialects.v20.common``), which
is MAVLink 2 whatever the MAVLINK20 environment variable says; ``mavutil`` (which reads that variable at
import) is not used, so this package sets no process-wide state.
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import socket
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim.vehicle.autopilot import Autopilot, OffboardSetpoint
from sim.vehicle.commands import COMMAND_HANDLERS, UNSUPPORTED, CommandRequest
from sim.vehicle.links import COMPONENT_ID, Address, Link, LinkConfig, LinkSet
from sim.vehicle.microservices import MESSAGE_HANDLERS
from sim.vehicle.modes import NavState
from sim.vehicle.noise import EstimatorNoise, EstimatorNoiseModel
from sim.vehicle.physics import quat_from_euler, quat_normalize
from sim.vehicle.profiles import Dialect
from sim.vehicle.telemetry import STREAM_DEFAULT_HZ, GeoOrigin, Stream, Telemetry, default_interval_s

logger = logging.getLogger(__name__)

MAV = mavlink2  # enum and message constants of the common dialect

MIN_TICK_S = 0.002
MAX_TICK_S = 0.02
MAX_LOCKSTEP_JUMP_MS = 60_000  # a lockstep setpoint may advance sim time by at most this much
HOUSEKEEPING_PERIOD_S = 0.05  # longest sleep: failsafe and timers are checked at least this often

TARGETED_MSG_TYPES = frozenset(
    {
        "COMMAND_LONG",
        "COMMAND_INT",
        "SET_ATTITUDE_TARGET",
        "PARAM_REQUEST_LIST",
        "PARAM_REQUEST_READ",
        "PARAM_SET",
        "MISSION_REQUEST_LIST",
        "MISSION_COUNT",
        "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT",
        "SET_MODE",
        "REQUEST_DATA_STREAM",
    }
)
"""Message types with target_system / target_component: dropped (``wrong_target``) unless for us."""


@dataclass(frozen=True)
class NodeConfig:
    """Everything the node needs besides the autopilot."""

    sysid: int
    """Our MAVLink system id."""
    links: tuple[LinkConfig, ...]
    """The UDP links (API first)."""
    origin: GeoOrigin
    """Geodetic position of the local NED origin."""
    lockstep: bool = False
    """Physics time advances only with stamped SET_ATTITUDE_TARGETs (see docs/vehicle.md)."""
    signing_key: bytes | None = field(default=None, repr=False)
    """MAVLink 2 signing secret (never logged)."""
    noise_std: float = 0.0
    """Standard deviation of the reported position [m] and velocity [m/s] noise."""
    seed: int = 0
    """Seed of the measurement noise."""
    telemetry_rate_scale: float = 1.0
    """Multiplies every default stream rate except HEARTBEAT (for large swarms on small machines)."""
    stats_file: Path | None = None
    """Where to write the counters as JSON at exit."""
    instance: int = 0
    """PX4 SITL instance number (only reported)."""
    estimator_noise: EstimatorNoiseModel | None = None
    """The estimator's coloured errors on what is reported (the profile's, ``sim.vehicle.noise``); None: none."""
    altitude_offset_m: float = 0.0
    """The reported altitude is this much above the truth (an EKF's altitude at rest is not 0)."""
    ekf_gps_delay_s: float = 0.0
    """Position messages exist only this long after start (ArduCopter: once its EKF uses GPS) [s, wall]."""


class VehicleNode:
    """The MAVLink face of one simulated vehicle: owns the links, the clock use and the main loop."""

    def __init__(
        self,
        config: NodeConfig,
        autopilot: Autopilot,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.autopilot = autopilot
        self.counters: Counter[str] = Counter()
        self.stop_reason: str | None = None
        self._clock = clock
        self._t0 = clock()
        self._links = LinkSet(config.links, config.sysid, config.signing_key, self.counters, self.now_s)
        self._last_proof_wall: float | None = None
        self._sim_ms = 0  # lockstep physics time [ms]
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._ekf_announced = config.ekf_gps_delay_s <= 0.0
        estimator = None
        if config.estimator_noise is not None:
            estimator = EstimatorNoise(config.estimator_noise, config.seed)
            autopilot.attitude_error = lambda t_s: quat_from_euler(*estimator.at(t_s)[2])
        self.telemetry = Telemetry(
            autopilot,
            config.origin,
            config.sysid,
            config.instance,
            config.noise_std,
            config.seed,
            self.time_boot_ms,
            self._signal_ok,
            wall_clock,
            estimator,
            config.altitude_offset_m,
            self.position_valid,
        )
        autopilot.set_origin_altitude(config.origin.alt_m)

    @property
    def speaks_ardupilot(self) -> bool:
        """True for the ArduCopter dialect (modes, parameters, streams)."""
        return self.autopilot.profile.dialect == Dialect.ARDUPILOT

    def position_valid(self) -> bool:
        """The position messages exist (ArduCopter: ``ekf_gps_delay_s`` after start, in wall time as SITL's)."""
        return self.now_s() >= self.config.ekf_gps_delay_s

    # ---------------------------------------------------------------- lifecycle

    def open(self) -> None:
        """Bind the sockets (non-blocking) and the self-pipe that wakes the loop on a signal."""
        self._links.open()
        now = self.now_s()
        scale = self.config.telemetry_rate_scale
        for link in self._links.links:
            for msg_id in STREAM_DEFAULT_HZ:
                interval = default_interval_s(msg_id, link.is_api, scale, silent=self.speaks_ardupilot)
                link.streams[msg_id] = Stream(interval, now)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)

    def close(self) -> None:
        """Close every socket; idempotent."""
        self._links.close()
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None

    def __enter__(self) -> VehicleNode:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wakeup_fd(self) -> int:
        """File descriptor for ``signal.set_wakeup_fd`` so a signal interrupts the select at once."""
        assert self._wake_w is not None, "open() first"
        return self._wake_w.fileno()

    def request_stop(self, reason: str) -> None:
        """Ask the loop to end after the current iteration (safe from a signal handler)."""
        if self.stop_reason is None:
            self.stop_reason = reason

    # ---------------------------------------------------------------- time

    def now_s(self) -> float:
        """Seconds since the node started (wall, monotonic)."""
        return self._clock() - self._t0

    def time_boot_ms(self) -> int:
        """time_boot_ms of outgoing messages: physics time (lockstep: the sim time in ms)."""
        if self.config.lockstep:
            return self._sim_ms
        return int(self.autopilot.t * 1000.0)

    def catch_up(self) -> None:
        """Realtime: advance the autopilot to now before acting (in lockstep only setpoints move time)."""
        if not self.config.lockstep:
            self.autopilot.advance_to(self.now_s())

    def _signal_ok(self) -> bool:
        """Offboard signal good enough to enter OFFBOARD / arm in it: a proof-of-life setpoint within
        COM_OF_LOSS_T of wall time (in lockstep this is what counts the stamped-0 handshake stream)."""
        if self._last_proof_wall is None:
            return False
        return self.now_s() < self._last_proof_wall + self.autopilot.loss_timeout_s

    # ---------------------------------------------------------------- main loop

    def run(self) -> str:
        """Serve until request_stop(); returns the stop reason."""
        links = self._links.links
        assert links, "open() first"
        assert self._wake_r is not None
        readers = [*(link.sock for link in links), self._wake_r]
        by_sock = {link.sock: link for link in links}
        self._log_start()
        while self.stop_reason is None:
            now = self.now_s()
            if not self.config.lockstep:
                self.autopilot.advance_to(now)
            if not self._ekf_announced and self.position_valid():
                self._ekf_announced = True
                self.statustext(MAV.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")  # as ArduCopter says it
            self._send_due_streams(now)
            self._flush_statustexts()
            self._links.flush()
            # wake on a grid of the fastest stream's period so that streams falling due within one tick go
            # out together (one wakeup, one datagram per peer): wakeups dominate the CPU use of a process
            # that mostly sleeps
            tick = self._tick_s()
            wake = min(math.ceil(self._next_due(now) / tick - 1e-9) * tick, now + HOUSEKEEPING_PERIOD_S)
            timeout = max(0.0, wake - self.now_s())
            try:
                readable, _, _ = select.select(readers, [], [], timeout)
            except InterruptedError:  # pragma: no cover - PEP 475 retries, kept for clarity
                continue
            for sock in readable:
                if sock is self._wake_r:
                    with contextlib.suppress(OSError):
                        self._wake_r.recv(4096)
                    continue
                self._links.drain(by_sock[sock], self._dispatch)
        self._links.flush()
        logger.info("stopping: %s", self.stop_reason)
        return self.stop_reason

    def _log_start(self) -> None:
        cfg = self.config
        for link in self._links.links:
            logger.info(
                "link %s: local %s:%d, sends to %s:%d",
                link.config.name,
                *link.config.bind_addr,
                *link.config.remote_addr,
            )
        logger.info(
            "vehicle instance %d sysid %d ready (%s, signing %s, noise std %.3g)",
            cfg.instance,
            cfg.sysid,
            "lockstep" if cfg.lockstep else "realtime clock",
            "on" if cfg.signing_key is not None else "off",
            cfg.noise_std,
        )

    def _tick_s(self) -> float:
        """Scheduling grid: the shortest active stream interval, kept within [2 ms, 20 ms]."""
        shortest = min(
            (st.interval_s for link in self._links.links for st in link.streams.values() if st.interval_s > 0.0),
            default=MAX_TICK_S,
        )
        return min(MAX_TICK_S, max(MIN_TICK_S, shortest))

    def _next_due(self, now: float) -> float:
        nxt = now + 1.0
        for link in self._links.links:
            for stream in link.streams.values():
                if stream.interval_s > 0.0 and stream.next_due < nxt:
                    nxt = stream.next_due
        return nxt

    # ---------------------------------------------------------------- receive path

    def handle_datagram(self, link: Link, data: bytes, addr: Address) -> None:
        """Parse, authenticate and dispatch every frame of a datagram; nothing in it can raise out of here."""
        self._links.handle_datagram(link, data, addr, self._dispatch)

    def _addressed_to_us(self, msg: Any) -> bool:
        target_system = getattr(msg, "target_system", 0)
        if target_system not in (0, self.config.sysid):
            return False
        return getattr(msg, "target_component", 0) in (0, COMPONENT_ID)

    def _dispatch(self, link: Link, msg: Any, addr: Address) -> None:
        mtype = msg.get_type()
        if mtype in TARGETED_MSG_TYPES and not self._addressed_to_us(msg):
            self.counters["wrong_target"] += 1
            return
        own = {
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
        }.get(mtype)
        if own is not None:
            own(link, msg, addr)
        elif mtype in MESSAGE_HANDLERS:
            MESSAGE_HANDLERS[mtype](self, link, msg, addr)
        elif mtype == "HEARTBEAT":
            self.counters["rx_heartbeat"] += 1
        else:
            self.counters["unhandled_message"] += 1

    # ---------------------------------------------------------------- setpoints and lockstep

    def _on_set_attitude_target(self, link: Link, msg: Any, addr: Address) -> None:
        mask = int(msg.type_mask)
        use_attitude = not mask & MAV.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
        use_rates = not mask & MAV.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE and not (
            mask & MAV.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
        )
        has_thrust = not mask & MAV.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
        setpoint = self._make_setpoint(msg, mask, use_attitude, use_rates, has_thrust)
        if setpoint == "invalid":
            self.counters["setpoint_invalid"] += 1
            return
        if self.config.lockstep:
            stamp = int(msg.time_boot_ms)
            if stamp < self._sim_ms:
                self.counters["setpoint_stale"] += 1
                return
            if stamp - self._sim_ms > MAX_LOCKSTEP_JUMP_MS:
                # a protocol error: integrating it could keep the vehicle busy for minutes
                self.counters["setpoint_jump_too_large"] += 1
                return
            if stamp > self._sim_ms:
                # integrate under the setpoint latched so far, then latch the new one at T
                self.autopilot.advance_to(stamp / 1000.0)
                self._sim_ms = stamp
                self.counters["lockstep_steps"] += 1
        self.counters["setpoints"] += 1
        if isinstance(setpoint, OffboardSetpoint):
            if not self.config.lockstep:
                self.autopilot.advance_to(self.now_s())  # the old setpoint held until this instant
            self._last_proof_wall = self.now_s()
            self.autopilot.latch_offboard_setpoint(setpoint)
            if not (self.autopilot.armed and self.autopilot.nav == NavState.OFFBOARD):
                self.counters["setpoint_not_applied"] += 1
        elif not has_thrust:
            self.counters["setpoint_no_thrust"] += 1  # current PX4: no proof of life without a thrust source
        else:
            self.counters["setpoint_no_attitude_or_rates"] += 1
        if self.config.lockstep:
            self._send_lockstep_reply(link, addr)

    def _make_setpoint(
        self, msg: Any, mask: int, use_attitude: bool, use_rates: bool, has_thrust: bool
    ) -> OffboardSetpoint | str | None:
        """Validate a SET_ATTITUDE_TARGET: an OffboardSetpoint, None (no proof of life), or 'invalid'."""
        thrust = float(msg.thrust)
        if has_thrust and not math.isfinite(thrust):
            return "invalid"
        if not (has_thrust and (use_attitude or use_rates)):
            return None
        if use_attitude:
            q = np.array(msg.q, dtype=float)
            if not np.all(np.isfinite(q)) or float(q @ q) < 1e-6:
                return "invalid"
            if self.speaks_ardupilot and abs(math.sqrt(float(q @ q)) - 1.0) > 1e-3:
                return "invalid"  # ArduPilot ignores a quaternion that is not unit length within 1e-3
            return OffboardSetpoint(quat_normalize(q), min(1.0, max(0.0, thrust)), None, mask)
        rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate], dtype=float)
        if mask & MAV.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE:
            rates[2] = 0.0
        if not np.all(np.isfinite(rates)):
            return "invalid"
        # body rates start from the attitude currently flown
        start = self.autopilot.state.attitude_q
        return OffboardSetpoint(start, min(1.0, max(0.0, thrust)), rates, mask)

    def _send_lockstep_reply(self, link: Link, addr: Address) -> None:
        for msg_id in (
            MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
            MAV.MAVLINK_MSG_ID_ATTITUDE,
        ):
            msg = self.telemetry.build(msg_id, self._links.links[0].mav)
            if msg is not None:
                self.send(link, msg, [addr])

    # ---------------------------------------------------------------- commands

    def _on_command_long(self, link: Link, msg: Any, addr: Address) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._handle_command(link, msg, addr, int(msg.command), params)

    def _on_command_int(self, link: Link, msg: Any, addr: Address) -> None:
        # x, y are degE7 for global frames; only param1-4 and z (param7) matter to the commands emulated
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._handle_command(link, msg, addr, int(msg.command), params)

    def _on_set_mode(self, link: Link, msg: Any, addr: Address) -> None:
        # PX4 (and ArduPilot) turn the deprecated SET_MODE into MAV_CMD_DO_SET_MODE and acknowledge that command
        custom = int(msg.custom_mode)
        if self.speaks_ardupilot:  # param2 is the mode number itself
            params = (float(msg.base_mode), float(custom), 0.0, 0.0, 0.0, 0.0, 0.0)
        else:
            params = (float(msg.base_mode), float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF), 0.0, 0.0,
                      0.0, 0.0)
        self._handle_command(link, msg, addr, MAV.MAV_CMD_DO_SET_MODE, params)

    def _handle_command(self, link: Link, msg: Any, addr: Address, command: int, p: Sequence[float]) -> None:
        self.catch_up()
        handler = COMMAND_HANDLERS.get(command)
        result = UNSUPPORTED
        if handler is not None:
            request = CommandRequest(self, link, addr, p, self._signal_ok(), msg.get_srcComponent())
            result = handler(request)
        self.counters[f"command_result_{result}"] += 1
        if result == UNSUPPORTED:
            self.counters["command_unsupported"] += 1
            logger.debug("unsupported command %d from %s:%d", command, *addr)
        ack = link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self.send(link, ack, [addr])
        self._flush_statustexts()

    # ---------------------------------------------------------------- send path

    def send(self, link: Link, msg: Any, destinations: Sequence[Address]) -> None:
        """Queue a message for destinations on a link (sent at the next flush, one datagram per peer)."""
        self._links.send(link, msg, destinations)

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT (cut to 50 characters) to every destination of every link."""
        for link in self._links.links:
            self.send(link, link.mav.statustext_encode(severity, text[:50].encode()), link.destinations())

    def _flush_statustexts(self) -> None:
        for severity, text in self.autopilot.drain_messages():
            self.statustext(severity, text)

    def _send_due_streams(self, now: float) -> None:
        horizon = now + 1e-4  # due within rounding of the tick grid
        for link in self._links.links:
            dests: list[Address] | None = None
            for msg_id, stream in link.streams.items():
                if stream.interval_s <= 0.0 or stream.next_due > horizon:
                    continue
                # keep the phase but never try to catch up a backlog of missed slots
                stream.next_due = max(stream.next_due + stream.interval_s, now)
                msg = self.telemetry.build(msg_id, link.mav)
                if msg is None:
                    continue
                if dests is None:
                    dests = link.destinations()
                self.send(link, msg, dests)

    # ---------------------------------------------------------------- stats

    def stats(self) -> dict[str, Any]:
        """Counters and a summary of the final state (what --stats-file writes)."""
        ap = self.autopilot
        return {
            "counters": dict(sorted(self.counters.items())),
            "stop_reason": self.stop_reason,
            "sim_time_s": ap.t,
            "armed": ap.armed,
            "nav_state": ap.nav.label,
            "position_ned_m": [float(x) for x in ap.state.position_ned_m],
            "velocity_ned_mps": [float(x) for x in ap.state.velocity_ned_mps],
            "mode_changes": [[t, label] for t, label in ap.mode_changes],
        }
