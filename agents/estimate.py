"""The estimate a node transmits (light: no CasADi, so the leader and the proxy can import it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Estimate:
    """What a node transmits on tx/<j>: its estimates at time ``stamp_s`` (the leader sends xi_0, S_0)."""

    source: int
    stamp_s: float
    leader_state_estimate: np.ndarray
    dynamics_matrix_estimate: np.ndarray
    displacement_estimate: np.ndarray
