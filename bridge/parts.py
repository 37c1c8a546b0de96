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
from bridge.transport import MavlinkTransport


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
