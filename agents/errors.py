"""One exception base for the project, with dual inheritance so callers may catch the builtin kind too."""

from __future__ import annotations


class SwarmError(Exception):
    """Base of every error this project raises on purpose."""


class ScenarioError(SwarmError, ValueError):
    """A scenario file breaks a rule; the message names the key and the rule."""

    def __init__(self, key: str, rule: str) -> None:
        super().__init__(f"scenario key '{key}': {rule}")
        self.key = key
        self.rule = rule


class WireError(SwarmError, ValueError):
    """A message on the wire failed validation; ``reason`` is the counter it is filed under."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class RouterUnreachable(SwarmError, ConnectionError):
    """No Zenoh router answered at the endpoint (or it refused this process's credentials)."""


class VehicleLost(SwarmError, ConnectionError):
    """The vehicle stopped answering (no heartbeat within the configured time)."""
