"""An in-process truth plant behind the vehicle-link port: Example 1's followers have no vehicle.

The plant is the world, not the follower: its state survives a follower crash through a small checkpoint file
(written at every command), so a restarted follower finds its system where it left it, as a real vehicle would
be. Lockstep and realtime both advance the plant to the time given to ``tick`` under the held input.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from agents.scenario import AgentSpec
from sim.dynamics import Plant


class PlantLink:
    """``agents.vehicle_link.VehicleLink`` over ``sim.dynamics.Plant``."""

    def __init__(self, spec: AgentSpec, checkpoint: Path | None = None) -> None:
        self.plant = Plant.for_agent(spec)
        self.time_s = 0.0
        self.held = np.zeros(spec.input_lower.shape)
        self.checkpoint = checkpoint
        self.resumed = False

    def start(self, timeout_s: float) -> None:
        if self.checkpoint is not None and self.checkpoint.exists():
            data = json.loads(self.checkpoint.read_text())
            self.plant.state = np.array(data["state"], dtype=float)
            self.time_s = float(data["t"])
            self.held = np.array(data["u"], dtype=float)
            self.resumed = True

    def tick(self, t_s: float) -> None:
        if t_s > self.time_s:
            self.plant.advance(self.held, t_s - self.time_s)
            self.time_s = t_s

    def state(self) -> np.ndarray | None:
        return self.plant.state.copy()

    def command(self, u: np.ndarray) -> None:
        self.held = np.asarray(u, dtype=float).copy()
        if self.checkpoint is not None:
            tmp = self.checkpoint.with_suffix(".tmp")
            tmp.write_text(json.dumps({"t": self.time_s, "state": self.plant.state.tolist(), "u": self.held.tolist()}))
            os.replace(tmp, self.checkpoint)

    def status(self) -> dict[str, Any]:
        return {"kind": "plant", "connected": True, "resumed": self.resumed, "t": self.time_s}

    def close(self) -> None:
        pass
