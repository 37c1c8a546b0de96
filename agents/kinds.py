"""The words for a run's mode and a vehicle's autopilot, one enum each (no other imports: everything may use them).

``StrEnum``: a member equals its old string (``Mode.LOCKSTEP == "lockstep"``), hashes as it, and prints, formats
and serialises (JSON, msgpack, CSV, argv) as it, so scenario values, command lines and output files are what
they were; only the code stops spelling the words by hand. The simulated vehicle, which imports nothing of
``agents``, has its own copy of the autopilot words (``sim.vehicle.profiles.Dialect``; a test keeps them equal).
"""

from __future__ import annotations

from enum import StrEnum
from typing import TypeVar

_Kind = TypeVar("_Kind", bound=StrEnum)


class Mode(StrEnum):
    """How a run keeps time (docs/architecture.md, "Time")."""

    LOCKSTEP = "lockstep"
    """The proxy's clock paces every participant, tick by tick: deterministic, equal to the reference."""
    REALTIME = "realtime"
    """Every process on the monotonic clock from the run's epoch."""


class Autopilot(StrEnum):
    """The autopilot a vehicle runs (its modes, parameters and thrust semantics: ``bridge.profiles``)."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"


def words(kind: type[_Kind]) -> tuple[str, ...]:
    """The members' strings as plain ``str``: argparse's ``choices`` (its error message prints each with repr,
    which for a member is ``<Mode.LOCKSTEP: 'lockstep'>``)."""
    return tuple(member.value for member in kind)


__all__ = ["Autopilot", "Mode", "words"]
