"""`MavlinkVehicleLink`: a follower's `agents.vehicle_link.VehicleLink` to a PX4 or ArduPilot multicopter.

What goes over the wire (MAVLink 2):

- out: HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER for component 191, else GCS); SET_ATTITUDE_TARGET
  (type_mask 7: attitude quaternion + normalized thrust, body rates ignored) streamed at ``stream_rate_hz``
  (realtime) or sent per tick (lockstep); COMMAND_LONG for DO_SET_MODE (176), COMPONENT_ARM_DISARM (400),
  SET_MESSAGE_INTERVAL (511); PARAM_REQUEST_READ / PARAM_SET.
- in: HEARTBEAT (mode, armed), LOCAL_POSITION_NED (the follower state), ATTITUDE_QUATERNION / ATTITUDE
  (status only), COMMAND_ACK, PARAM_VALUE, STATUSTEXT (logged). Anything malformed is counted and dropped.

This module is the link's state machine: the handshake (start() without arming, then arm() just before
closed-loop control), the setpoint stream, telemetry -> state, the watchdog (lost vehicle), failsafes, re-engage
and the safety envelope. Around it: `bridge.settings` (settings, errors), `bridge.profiles` (what differs between
autopilots, as data), `bridge.transport` (connection, parsing, signing, .tlog), `bridge.microservices` (commands
and parameters), `bridge.handshake` (set-up, mode and arming steps), `bridge.telemetry` (what the vehicle said),
`bridge.stream` (the held setpoint), `bridge.health` (lost, failsafe, breach), `bridge.envelope` (the limits),
`bridge.io_thread` (the I/O thread). All frame and thrust conversions are in `bridge.frames`.

Threads: the I/O thread (receives, sends the periodic heartbeat and setpoint, watches the vehicle's heartbeat and
the envelope); background workers for re-engage and hold (they wait for answers, which the I/O thread cannot);
the caller's thread (start / arm / tick / command / close, which send directly under the transport's send lock
and wait on the link's condition variable for what the I/O thread receives).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from agents.errors import SwarmError, VehicleLost
from agents.state_prediction import TimedState
from bridge import frames
from bridge._mavlink import mavutil
from bridge.envelope import SafetyEnvelope
from bridge.handshake import VehicleSetup
from bridge.health import LinkHealth
from bridge.io_thread import LinkIO
from bridge.microservices import CommandClient, ParameterClient
from bridge.parts import LinkParts
from bridge.profiles import profile_for
from bridge.recovery import Recovery
from bridge.settings import CommandRejected, HandshakeTimeout, LinkConfigError, LinkSettings, LinkSetupError
from bridge.stream import SetpointStream
from bridge.sync import LinkSync, Workers
from bridge.telemetry import Telemetry, VehicleView, neutral_setpoint
from bridge.transport import MavlinkTransport

_LOG = logging.getLogger(__name__)

_MAV = mavutil.mavlink

# Lockstep: the stamped replies carry the state, so the PX4 onboard streams above 1 Hz, paced by the wall
# clock, are only parsing work (~150 messages per wall second, more than the run's own traffic): stopped on
# this link (SET_MESSAGE_INTERVAL -1, per link as in PX4; a GCS link keeps its own). HEARTBEAT stays.
_LOCKSTEP_QUIET_STREAMS = (
    _MAV.MAVLINK_MSG_ID_ATTITUDE, _MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, _MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    _MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, _MAV.MAVLINK_MSG_ID_GPS_RAW_INT, _MAV.MAVLINK_MSG_ID_SYS_STATUS,
    _MAV.MAVLINK_MSG_ID_ALTITUDE, _MAV.MAVLINK_MSG_ID_VFR_HUD, _MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET,
)
_LOCKSTEP_RESEND_S = 0.5


class MavlinkVehicleLink:
    """A follower's vehicle over MAVLink: PX4 OFFBOARD or ArduPilot GUIDED_NOGPS, attitude + thrust setpoints.

    Construct with a `LinkSettings` or with its fields as keywords::

        link = MavlinkVehicleLink(url="udpin:0.0.0.0:14541", autopilot=Autopilot.PX4, mass_kg=2.618)
        link.start(timeout_s=30.0)  # handshake: control mode selected, setpoints streaming, NOT armed
        link.arm(timeout_s=10.0)    # just before closed-loop control starts (t = 0)
        link.command(np.array([u_F_n, phi_rad, theta_rad, psi_rad]))
        x_nwu = link.state()        # (6,) [position (m); velocity (m/s)] in NWU, or None
        link.close()

    Implements `agents.vehicle_link.VehicleLink`; also a context manager (close() on exit).
    """

    def __init__(
        self,
        settings: LinkSettings | None = None,
        /,
        *,
        logger: logging.Logger | None = None,
        **fields_: Any,
    ) -> None:
        if settings is None:
            settings = LinkSettings(**fields_)
        elif fields_:
            raise TypeError("pass either a LinkSettings or its fields as keywords, not both")
        self.settings: LinkSettings = settings
        self._profile = profile = profile_for(settings.autopilot)
        log = logger if logger is not None else _LOG
        sync = LinkSync()
        transport = MavlinkTransport(settings, log, sync.stop)
        vehicle = VehicleView(system_id=settings.target_system)

        def target() -> int:  # the vehicle's id once its heartbeat is seen (0 = broadcast before)
            return vehicle.system_id or 0

        tilt = settings.max_tilt_deg
        self._p = LinkParts(
            settings=settings, profile=profile, log=log, sync=sync, transport=transport, vehicle=vehicle,
            telemetry=Telemetry(None if settings.lockstep else settings.velocity_consistency_rad_s,
                                settings.local_origin_nwu_m),
            stream=SetpointStream(settings, transport, sync.lock),
            health=LinkHealth(log, profile.control_mode.name, settings.auto_reengage),
            commands=CommandClient(transport, sync, settings, target),
            params=ParameterClient(transport, sync, settings, profile, target),
            envelope=SafetyEnvelope(
                settings.max_altitude_m, settings.max_distance_m, None if tilt is None else math.radians(tilt)
            ),
        )
        p = self._p
        self._log, self._lock, self._sync = log, sync.lock, sync
        self._vehicle, self._telemetry, self._stream, self._health = vehicle, p.telemetry, p.stream, p.health
        self._setup = VehicleSetup(
            settings, profile, sync, vehicle, p.commands, p.params, log, lambda: vehicle.last_statustext
        )
        self._workers = Workers(sync.lock)  # "re-engage", "hold": mode changes that wait for answers
        self._recovery = Recovery(p, self._setup, self._workers)
        self._io = LinkIO(p, self._neutral_setpoint_locked, self._recovery.on_breach)
        self._closed = False
        self._opened = False
        self._ready = False  # start() done: control mode selected, setpoints streaming
        self._hover_thrust: float | None = settings.hover_thrust
        self._hover_thrust_source = "configuration" if settings.hover_thrust is not None else "unknown"
        self._tilt_compensation = bool(settings.angle_boost_compensation)
        self._take_off_altitude: float | None = None

    # ------------------------------------------------------------------------------------------------ public

    def start(self, timeout_s: float) -> None:
        """The handshake, without arming: connect, find the autopilot, configure it, stream, select the mode.

        Afterwards the vehicle is in OFFBOARD / GUIDED_NOGPS (both accept it disarmed) with the level hover
        setpoint (or the held command) streaming; call arm() just before closed-loop control starts. A vehicle
        already armed in the control mode (a restarted follower within the autopilot's stream timeout) is
        flown on at once. A vehicle armed in another mode (a pilot, or the autopilot's failsafe after a
        follower stopped) is refused with LinkSetupError naming its mode, unless ``take_armed_vehicle`` or
        ``auto_reengage``; then it is switched to the control mode.

        Raises HandshakeTimeout (a VehicleLost) naming the step that got no answer, LinkSetupError /
        CommandRejected if a step was refused, LinkConfigError / SigningKeyError for local problems. On
        failure the stream stops; call close() (or start() again, which reuses the open socket).
        """
        if self._closed:
            raise LinkSetupError("start", "the link is closed")
        if self._ready:
            return
        p, s = self._p, self.settings
        mode = self._profile.control_mode
        deadline = time.monotonic() + timeout_s
        if not self._opened:
            p.transport.open(deadline)
            self._opened = True
            p.stream.set_origin(time.monotonic())
            self._io.start()
        try:
            self._setup.wait_heartbeat(deadline, lambda: p.transport.counters()["bad_signature"])
            self._refuse_armed_elsewhere("start")  # before anything is streamed or set
            self._setup.request_streams(deadline)
            if s.common_origin is not None and not s.lockstep:
                self._place_in_common_frame(deadline)
            self._setup.ensure_required_params(deadline)
            hover = self._setup.read_hover_thrust(deadline)
            if hover is not None:
                with self._lock:
                    self._hover_thrust, self._hover_thrust_source = hover
            if s.lockstep:
                # A restarted follower finds this link's streams stopped by its predecessor, and the vehicle ahead
                # of the handshake's stamp 0 (no stamped reply): ask for the position until it has one.
                self._setup.set_message_intervals(
                    (_MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,), 1e6 / s.telemetry_rate_hz, deadline)
            self._tilt_compensation = self._setup.tilt_compensation(deadline)
            with self._lock:
                p.stream.begin_locked(time.monotonic(), self._neutral_setpoint_locked())
            self._wait_stream_and_telemetry(deadline)
            if s.lockstep:
                self._setup.set_message_intervals(_LOCKSTEP_QUIET_STREAMS, -1.0, deadline)
            self._refuse_armed_elsewhere("start")  # it may have been armed meanwhile
            self._setup.set_mode(mode, deadline, step=f"set mode {mode.name}")
            with self._lock:
                self._ready = True
                p.stream.handshake = False
                armed = p.vehicle.armed
                if armed:
                    p.health.engage(p.telemetry.state_nwu)
        except BaseException:
            with self._lock:
                p.stream.stop_locked()
            raise
        self._log.info(  # "engaged:" (armed, the link flies it) is what log readers look for
            "vehicle %s %s: %s, %s, hover thrust %.3f (%s)%s", p.vehicle.system_id, "engaged" if armed else "ready",
            mode.name, "armed (flown on)" if armed else "disarmed until arm()", self._hover_thrust,
            self._hover_thrust_source, ", thrust tilt-compensated" if self._tilt_compensation else "",
        )

    def arm(self, timeout_s: float) -> None:
        """Arm the vehicle in the control mode: call it just before closed-loop control starts (t = 0).

        Needs start(). A vehicle already armed in the control mode is left as it is; a disarmed one that left
        the control mode is put back first. Refusals of the arming command (pre-arm checks, EKF settling) are
        retried every second until ``timeout_s``. Raises like start(), and LinkSetupError if the vehicle is
        armed in another mode (unless ``take_armed_vehicle`` / ``auto_reengage``) or the envelope was breached.
        """
        p = self._p
        mode = self._profile.control_mode
        with self._lock:
            if not self._ready:
                raise LinkSetupError("arm", "call start() first")
            if p.health.breach is not None:
                raise LinkSetupError("arm", f"the safety envelope was breached ({p.health.breach})")
            if p.health.lost:
                raise HandshakeTimeout("arm", "the vehicle is lost (no heartbeat)")
            if p.health.engaged and p.vehicle.armed and p.vehicle.in_mode(mode):
                return
            if self.settings.lockstep:
                p.stream.handshake = True  # the vehicle sees a live stream while it arms
        deadline = time.monotonic() + timeout_s
        try:
            self._refuse_armed_elsewhere("arm")
            with self._lock:
                # Disarmed, it is on the ground: from arming to the first command it idles there, not hovers.
                on_ground = not p.vehicle.armed
                if on_ground and p.stream.held_is_neutral:
                    p.stream.idle_on_ground = True
            self._setup.set_mode(mode, deadline, step=f"arm: set mode {mode.name}")
            self._setup.arm(deadline)
            with self._lock:
                p.health.engage(p.telemetry.state_nwu)
                state = p.telemetry.state_nwu
                if on_ground and state is not None:
                    # Where the vehicle says its ground is, idling there at arming (bridge: ground idle).
                    self._take_off_altitude = float(state[2])
        finally:
            with self._lock:
                p.stream.handshake = False
        self._log.info("vehicle %s engaged: armed in %s, the link flies it", p.vehicle.system_id, mode.name)

    def take_off_altitude(self) -> float | None:
        """The vehicle's altitude (NWU z) when arm() armed it from disarmed (on the ground); None if it was found
        armed (flying) or not armed yet."""
        with self._lock:
            return self._take_off_altitude

    def tick(self, t_s: float) -> None:
        """Realtime: bookkeeping only. Lockstep: send the held setpoint stamped round(t_s * 1000) ms and wait
        for LOCAL_POSITION_NED stamped the same (the vehicle has then simulated up to t_s); raises VehicleLost
        after ``lockstep_timeout_s``."""
        if not self.settings.lockstep:
            return
        stamp_ms = round(t_s * 1000.0)
        telemetry, stream = self._telemetry, self._stream
        with self._lock:
            if stamp_ms < stream.lockstep_stamp_ms:
                raise ValueError(f"lockstep time went back: {stamp_ms} ms < {stream.lockstep_stamp_ms} ms")
            stream.lockstep_stamp_ms = stamp_ms
            count_before = telemetry.local_position_count
            setpoint = stream.held if stream.held is not None else self._neutral_setpoint_locked()
        deadline = time.monotonic() + self.settings.lockstep_timeout_s

        def arrived() -> bool:
            return telemetry.local_position_count > count_before and telemetry.stamp_ms == stamp_ms

        while True:
            # Resending the same stamp is safe: a vehicle already at that time only re-latches and answers.
            stream.send(setpoint, stamp_ms, self._vehicle.system_id)
            if self._sync.wait_until(arrived, min(deadline, time.monotonic() + _LOCKSTEP_RESEND_S)):
                return
            if time.monotonic() >= deadline:
                with self._lock:
                    seen = telemetry.stamp_ms
                raise VehicleLost(
                    f"lockstep tick t={t_s:.3f} s: no LOCAL_POSITION_NED stamped {stamp_ms} ms within "
                    f"{self.settings.lockstep_timeout_s} s (last stamp seen: {seen})"
                )

    def sample(self) -> TimedState | None:
        """The latest state x_i (6,) = [position (m); velocity (m/s)] in NWU, when it was taken and the command
        streamed since (``agents.vehicle_link.VehicleLink``), or None if none is fresh or the vehicle is lost.

        Realtime: fresh = LOCAL_POSITION_NED received within ``state_max_age_s``; taken = its ``time_boot_ms`` on
        this host's monotonic clock (``bridge.sample_time``), None with ``align_state`` off. Lockstep: the last
        stamped telemetry, untimed (its stamp is the tick).
        """
        s = self.settings
        with self._lock:
            if self._telemetry.state_nwu is None or self._health.lost:
                return None
            held = None if self._stream.held_input is None else self._stream.held_input.copy()
            if s.lockstep:
                return TimedState(self._telemetry.state_nwu.copy(), None, held)
            found = self._telemetry.realtime_state(time.monotonic(), max_age_s=s.state_max_age_s,
                                                   timed=s.align_state)
        return None if found is None else TimedState(found[0], found[1], held)

    def state(self) -> np.ndarray | None:
        """The latest state of ``sample`` as it was measured (for tools and tests: the follower uses ``sample``)."""
        found = self.sample()
        return None if found is None else found.state

    def command(self, u: np.ndarray) -> None:
        """Hold u (4,) = [u_F (N), phi, theta, psi (rad)] from now on and send it at once.

        Raises ValueError for a malformed u. Dropped (counted in ``commands_dropped``) while the vehicle is
        lost, after it returns until fresh telemetry has arrived (a command computed from an old state is never
        sent to a vehicle that has been out of contact), and after a breach of the safety envelope.
        """
        s = self.settings
        with self._lock:
            hover = self._hover_thrust  # the vehicle's value once start() read it, else the configured one
        if hover is None:
            raise LinkSetupError("command", "hover thrust unknown: call start() first or configure hover_thrust")
        setpoint = frames.setpoint_from_paper_input(
            u, mass_kg=s.mass_kg, gravity_mps2=s.gravity_mps2, hover_thrust_normalized=hover,
            tilt_compensation=self._tilt_compensation,
        )
        counts = self._p.counts
        with self._p.transport.send_lock:
            now_s = time.monotonic()
            with self._lock:
                if not self._health.accept_command(self._telemetry, self._vehicle.system_id):
                    counts["commands_dropped"] += 1
                    return
                self._stream.hold_locked(setpoint, u, now_s, stream=self._ready and not s.lockstep)
                if setpoint.thrust_clipped:
                    counts["thrust_clips"] += 1
                stamp_ms = self._stream.stamp_ms(now_s)
                target = self._vehicle.system_id if self._ready else None
                want_reengage = self._health.want_auto_reengage(now_s, self._workers.running("re-engage"))
            self._stream.send(setpoint, stamp_ms, target)
        if want_reengage:
            if s.lockstep:
                # Lockstep: the world waits for this tick, so re-engage within it, costing wall time but no
                # simulated time. In a worker it waited in wall time while the run went on at several times
                # real time: a restarted vehicle stayed on the ground 10-24 simulated seconds.
                self._recovery.reengage_worker()
            else:
                self._workers.start("re-engage", self._recovery.reengage_worker)

    def reengage(self, timeout_s: float) -> None:
        """Put the vehicle back under control (mode + arm) after a lost link or a failsafe (``bridge.recovery``)."""
        self._recovery.reengage(timeout_s)

    def status(self) -> dict[str, Any]:
        """Health and counters: connected, lost, engaged, failsafe_mode, envelope_breach, counters (see docs)."""
        now_s = time.monotonic()
        with self._lock:
            v, telemetry, health = self._vehicle, self._telemetry, self._health
            in_mode = v.in_mode(self._profile.control_mode)
            return {
                "connected": v.last_heartbeat_s is not None and not health.lost,
                "lost": health.lost,
                "ready": self._ready,
                "engaged": health.engaged and in_mode and v.armed and not health.lost,
                "needs_reengage": health.needs_reengage, "reengage_gave_up": health.gave_up,
                "awaiting_fresh_command": health.awaiting_fresh_command,
                "failsafe_mode": health.failsafe_mode,
                "envelope_breach": health.breach,
                "hold_mode": self._recovery.hold_mode,
                "mode": v.mode_name,
                "in_control_mode": in_mode,
                "armed": v.armed,
                "autopilot": self.settings.autopilot,
                "target_system": v.system_id,
                "hover_thrust": self._hover_thrust,
                "hover_thrust_source": self._hover_thrust_source,
                "tilt_compensation": self._tilt_compensation,
                "lockstep": self.settings.lockstep,
                "sim_time_ms": telemetry.stamp_ms if self.settings.lockstep else None,
                "heartbeat_age_s": None if v.last_heartbeat_s is None else now_s - v.last_heartbeat_s,
                "state_age_s": None if telemetry.received_s is None else now_s - telemetry.received_s,
                "attitude_paper_rad": telemetry.attitude_paper_rad,
                "velocity_bias_mps": None if telemetry.consistency is None else telemetry.consistency.bias.tolist(),
                "streaming": self._stream.streaming,
                "signing": self.settings.signing_key_path is not None,
                **self._p.counters_locked(),
                "last_statustext": v.last_statustext,
            }

    def close(self) -> None:
        """Hand a vehicle it flies to the autopilot's hold (realtime, ``hold_on_close``: ``bridge.recovery``), stop
        streaming and the I/O thread, persist the signing timestamp, close tlog and socket.

        Idempotent. Does not disarm unless ``disarm_on_close``: a flying multicopter would fall. Without a hold
        taken, the autopilot's own failsafe takes over when the stream stops (PX4: COM_OF_LOSS_T then
        COM_OBL_RC_ACT; ArduPilot: GUID_TIMEOUT).
        """
        with self._lock:
            if self._closed:
                return
        if self.settings.hold_on_close and self._ready:
            try:
                self._recovery.hand_over(self.settings.command_timeout_s * 3)
            except SwarmError as exc:
                self._log.warning("hand-over at the end failed: %s", exc)
        with self._lock:
            self._closed = True
            self._stream.stop_locked()
            armed = self._vehicle.armed
        if self.settings.disarm_on_close and armed and self._opened:
            try:
                self._setup.disarm(time.monotonic() + self.settings.command_timeout_s * 2)
            except SwarmError as exc:
                self._log.warning("disarm on close failed: %s", exc)
        self._sync.stop.set()
        self._io.join(timeout_s=2.0)
        self._workers.join(timeout_s=2.0)
        self._p.transport.close()

    def __enter__(self) -> MavlinkVehicleLink:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -------------------------------------------------------------------------------------------- helpers

    def _refuse_armed_elsewhere(self, step: str) -> None:
        s = self.settings
        self._setup.refuse_armed_elsewhere(step, may_take=s.take_armed_vehicle or s.auto_reengage)

    def _place_in_common_frame(self, deadline: float) -> None:
        assert self.settings.common_origin is not None
        offset_ned = self._setup.common_frame_offset(self._telemetry, self.settings.common_origin, deadline)
        with self._lock:
            self._telemetry.frame_offset_nwu = frames.ned_to_nwu(offset_ned)
            self._telemetry.forget()  # no sample from before the offset may be flown
        self._log.info("vehicle %s: its EKF origin is %.2f m N, %.2f m E, %.2f m up of the common origin",
                       self._vehicle.system_id, offset_ned[0], offset_ned[1], -offset_ned[2])

    def _wait_stream_and_telemetry(self, deadline: float) -> None:
        s = self.settings
        stream_start_s = time.monotonic()
        with self._lock:
            sent_before = self._stream.sent
        min_setpoints = max(1, int(s.pre_stream_s * s.stream_rate_hz * 0.8))

        def ready() -> bool:
            return (
                self._telemetry.state_nwu is not None
                and self._stream.sent - sent_before >= min_setpoints
                and time.monotonic() - stream_start_s >= s.pre_stream_s
            )

        if not self._sync.wait_until(ready, deadline):
            with self._lock:
                no_state = self._telemetry.state_nwu is None
            if no_state:
                raise HandshakeTimeout("telemetry", "no LOCAL_POSITION_NED from the vehicle (no position estimate?)")
            raise HandshakeTimeout("stream setpoints", f"start timeout before {s.pre_stream_s} s of stream")

    def _neutral_setpoint_locked(self) -> frames.AttitudeThrustSetpoint:
        # A disarmed vehicle is on the ground, and what it is sent there is what it flies at arming (the
        # autopilots take off at once if a hover thrust is being streamed then): the ground idle.
        on_ground = self._stream.idle_on_ground or not self._vehicle.armed
        weight_n = self.settings.mass_kg * self.settings.gravity_mps2 if on_ground else None
        return neutral_setpoint(self._hover_thrust, self._telemetry.attitude_paper_rad, on_ground_weight_n=weight_n)


__all__ = [
    "CommandRejected",
    "HandshakeTimeout",
    "LinkConfigError",
    "LinkSettings",
    "LinkSetupError",
    "MavlinkVehicleLink",
]
