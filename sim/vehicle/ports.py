"""What the vehicle's message and command handlers need of its node: a port, so that they import no node.

``sim.vehicle.node.VehicleNode`` implements it; ``sim.vehicle.commands`` and ``sim.vehicle.microservices`` are
written against it (they used to name the node itself, an import circle: node -> commands -> node).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any, Protocol

from sim.vehicle.autopilot import Autopilot
from sim.vehicle.links import Address, Link
from sim.vehicle.telemetry import Telemetry


class NodeSettings(Protocol):
    """The node's settings the handlers read."""

    @property
    def telemetry_rate_scale(self) -> float:
        """Every default stream rate times this (``--telemetry-rate-scale``)."""
        ...


class VehicleNodePort(Protocol):
    """The vehicle node as its handlers see it."""

    autopilot: Autopilot
    """The autopilot behind the node (modes, parameters, commands)."""
    counters: Counter[str]
    """What the node counted (refused, malformed, handled messages by kind)."""
    telemetry: Telemetry
    """Builds the node's outgoing messages."""

    @property
    def config(self) -> NodeSettings:
        """The node's settings."""
        ...

    @property
    def speaks_ardupilot(self) -> bool:
        """True for the ArduCopter dialect."""
        ...

    def now_s(self) -> float:
        """Seconds since the node started."""
        ...

    def catch_up(self) -> None:
        """Realtime: advance the autopilot to now before acting."""
        ...

    def send(self, link: Link, msg: Any, destinations: Sequence[Address]) -> None:
        """Queue a message for destinations on a link."""
        ...

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT to every destination of every link."""
        ...
