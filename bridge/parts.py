"""The parts one link is made of, shared by its state machine (`bridge.link`) and its I/O thread."""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field

from bridge.envelope import SafetyEnvelope
from bridge.health import LinkHealth
from bridge.microservices import CommandClient, ParameterClient
from bridge.profiles import AutopilotProfile
from bridge.settings import LinkSettings
from bridge.stream import SetpointStream
from bridge.sync import LinkSync
from bridge.telemetry import Telemetry, VehicleView
from bridge.transport import SIGNING_COUNTERS, MavlinkTransport


@dataclass
class LinkParts:
    """One link's components; everything the I/O thread changes is changed under ``sync.lock``."""

    settings: LinkSettings
    profile: AutopilotProfile
    log: logging.Logger
    sync: LinkSync
    transport: MavlinkTransport
    vehicle: VehicleView
    telemetry: Telemetry
    stream: SetpointStream
    health: LinkHealth
    commands: CommandClient
    params: ParameterClient
    envelope: SafetyEnvelope
    counts: collections.Counter[str] = field(default_factory=collections.Counter)
    """The link's own counters (the transport keeps its own)."""

    def counters_locked(self) -> dict[str, int]:
        """Every counter of the link, for status() (lock held; the transport's take their own lock)."""
        transport, counts = self.transport.counters(), self.counts
        return {
            "setpoints_sent": self.stream.sent,
            "telemetry_received": counts["telemetry_received"],
            "local_position_received": self.telemetry.local_position_count,
            "heartbeats_received": self.vehicle.heartbeats_received,
            **{name: transport[name] for name in ("garbage", "bad_crc", "bad_signature")},
            # why signed frames were refused (bad_signature is their total): a forgery, a replay, a stale stream
            **{name: transport.get(name, 0) for name in SIGNING_COUNTERS},
            "malformed": transport["malformed"] + counts["malformed"],
            "truncated": transport["truncated"],
            "unknown_messages": transport["unknown_messages"],
            "thrust_clips": counts["thrust_clips"],
            "commands_dropped": counts["commands_dropped"],
            "send_errors": transport["send_errors"],
            "io_errors": counts["io_errors"],
            "identity_changed": counts["identity_changed"],
        }
