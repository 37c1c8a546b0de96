"""The insider's three lies (issue 19, item 5), each with its sizes: what a node with its own login sends instead
of its genuine estimates, in-bounds and well-formed.

    leader-state   xi_hat_j + size on the first entry (m: the leader's x position)       a constant bias
    displacement   Delta_hat_j + size on the first entry (m)                              a constant bias
    dynamics       S_hat_j + size * (t - onset) on every entry (size per second)         a drift

One function (``lied``) changes the three estimates, for the in-process sweep (``Lie.transmit``, an
``Estimate``) and for the attack on a running swarm (``bench.attacks``, the wire's arrays).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agents.estimate import Estimate

KINDS = ("leader-state", "displacement", "dynamics")
ISSUE_SIZES = {"leader-state": 10.0, "displacement": 5.0, "dynamics": 0.02}
"""The sizes of the issue's measurements (m, m, 1/s)."""
SMALL_SIZES = {"leader-state": 0.5, "displacement": 0.25, "dynamics": 0.0005}
"""Lies within the tolerances of ex2.toml's [insider] (half of them; the drift for its first 2 s): what detection
cannot see, and trimming must contain."""
UNITS = {"leader-state": "m", "displacement": "m", "dynamics": "/s"}


def lied(kind: str, size: float, elapsed_s: float, leader_state: np.ndarray, dynamics_matrix: np.ndarray,
         displacement: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three estimates (xi_hat_j, S_hat_j, Delta_hat_j) with lie ``kind`` of ``size``, ``elapsed_s`` after its
    onset; new arrays (the inputs are not changed)."""
    xi, s, d = leader_state.copy(), dynamics_matrix.copy(), displacement.copy()
    if kind == "leader-state":
        xi[0] += size
    elif kind == "displacement":
        d[0] += size
    elif kind == "dynamics":
        s += size * max(0.0, elapsed_s)
    else:
        raise ValueError(f"no lie {kind!r} (lies: {', '.join(KINDS)})")
    return xi, s, d


@dataclass(frozen=True)
class Lie:
    """Node ``liar`` lies from run time ``onset_s`` on."""

    kind: str
    size: float
    liar: int = 1
    onset_s: float = 23.0

    @property
    def label(self) -> str:
        return f"{self.kind} {self.size:g} {UNITS[self.kind]}"

    def transmit(self) -> Callable[[str, Estimate], Estimate]:
        """A ``ClosedLoop`` ``transmit`` hook: the liar's messages from the onset, on every out-edge."""
        def hook(_edge: str, message: Estimate) -> Estimate:
            if message.source != self.liar or message.stamp_s < self.onset_s:
                return message
            xi, s, d = lied(self.kind, self.size, message.stamp_s - self.onset_s, message.leader_state_estimate,
                            message.dynamics_matrix_estimate, message.displacement_estimate)
            return dataclasses.replace(message, leader_state_estimate=xi, dynamics_matrix_estimate=s,
                                       displacement_estimate=d)
        return hook
