"""An in-process truth plant behind the vehicle-link port: Example 1's followers have no vehicle.

The plant is the world, not the follower: its state survives a follower crash through a small checkpoint file,
so a restarted follower finds its system where it left it, as a real vehicle would be. Lockstep and realtime
both advance the plant to the time given to ``tick`` under the held input.

The checkpoint is written at a command (the state at the command's time and the input held from then on) at
most every ``min_interval_s`` of wall time (realtime: 1 s; it is on the control path), and always at close.
It is one padded JSON record rewritten in place with a single ``pwrite`` (about 1 us): a process killed with
SIGKILL dies between system calls, so the record is whole. Writing a temporary file and renaming it over the
old one cost ~190 us here, a quarter of a lockstep follower's CPU at every command.
After a kill -9 the restarted plant resumes from the last checkpoint, up to ~1 s before the crash, and is
integrated from the checkpoint's time to the restarted follower's run time under the checkpoint's input: a
continuous trajectory of the same system, which forgets the commands of that last second (as if the vehicle
had held the older command through them).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.scenario import AgentSpec
from agents.state_prediction import TimedState
from sim.world.dynamics import Plant

CHECKPOINT_RECORD_BYTES = 1024
"""The checkpoint record's least size (within one page, so that one ``pwrite`` writes it whole)."""


class PlantLink:
    """``agents.vehicle_link.VehicleLink`` over ``sim.world.dynamics.Plant``."""

    def __init__(self, spec: AgentSpec, checkpoint: Path | None = None, *, min_interval_s: float = 0.0,
                 ground: bool = True) -> None:
        """``min_interval_s``: the least wall time between two checkpoint writes at commands (0: every one);
        ``ground``: a UAV starts on the ground (``Plant.for_agent``), as a real vehicle does."""
        self.plant = Plant.for_agent(spec, ground=ground)
        self.time_s = 0.0
        self.held = np.zeros(spec.input_lower.shape)
        self.checkpoint = checkpoint
        self.min_interval_s = min_interval_s
        self.resumed = False
        self._written_at = -math.inf  # monotonic time of the last checkpoint write
        self._started = False
        self._fd: int | None = None
        self._record_size = CHECKPOINT_RECORD_BYTES

    def start(self, timeout_s: float) -> None:
        if self.checkpoint is not None and self.checkpoint.exists():
            data = json.loads(self.checkpoint.read_text())
            self.plant.state = np.array(data["state"], dtype=float)
            self.time_s = float(data["t"])
            self.held = np.array(data["u"], dtype=float)
            self.resumed = True
        self._started = True

    def tick(self, t_s: float) -> None:
        if t_s > self.time_s:
            self.plant.advance(self.held, t_s - self.time_s)
            self.time_s = t_s

    def sample(self) -> TimedState:
        """The plant's state, untimed: ``tick(t_s)`` advanced it to the instant."""
        return TimedState(self.plant.state.copy(), None, self.held.copy())

    def state(self) -> np.ndarray:
        """The plant's state x_i (for tools and tests: the follower uses ``sample``)."""
        return self.plant.state.copy()

    def command(self, u: np.ndarray) -> None:
        self.held = np.asarray(u, dtype=float).copy()
        if self.checkpoint is not None and time.monotonic() - self._written_at >= self.min_interval_s:
            self._write_checkpoint(self.checkpoint)

    def _write_checkpoint(self, path: Path) -> None:
        record = json.dumps({"t": self.time_s, "state": self.plant.state.tolist(), "u": self.held.tolist()}).encode()
        if self._fd is None:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
            self._record_size = max(self._record_size, os.fstat(self._fd).st_size)
        # Padded with spaces (JSON allows trailing whitespace) to at least the longest record yet, so a shorter
        # record leaves no tail of an older one.
        self._record_size = max(self._record_size, len(record))
        os.pwrite(self._fd, record.ljust(self._record_size), 0)
        self._written_at = time.monotonic()

    def status(self) -> dict[str, Any]:
        return {"kind": "plant", "connected": True, "resumed": self.resumed, "t": self.time_s}

    def arm(self, timeout_s: float) -> None:
        """An in-process plant needs no arming."""

    def take_off_altitude(self) -> float | None:
        """The plant's altitude at the start (it starts on its ground); None for a plant resumed mid-flight from
        its checkpoint, or one that is not a UAV (no altitude)."""
        if self.resumed or self.plant.state.shape[0] != 6:
            return None
        return float(self.plant.state[2])

    def close(self) -> None:
        # The newest state for whoever runs this plant next (only if it ran: never overwrite with a fresh plant).
        if self.checkpoint is not None and self._started:
            self._write_checkpoint(self.checkpoint)
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
