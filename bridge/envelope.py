"""The safety envelope: how far from its take-off point, how high and how tilted a vehicle may fly.

Pure: positions in the paper's world frame NWU (z up), the take-off point given, the attitude as the paper's ZYX
Euler angles (phi, theta, psi). The tilt is the angle between the body up axis and the world up axis: with
r = R_z(psi) R_y(theta) R_x(phi) e3 (the paper's thrust direction), cos(tilt) = r . e3 = cos(phi) cos(theta).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SafetyEnvelope:
    """Limits relative to the take-off point; None = no limit on that quantity."""

    max_altitude_m: float | None
    """Highest height above the take-off point, m."""
    max_distance_m: float | None
    """Largest horizontal distance from the take-off point, m."""
    max_tilt_rad: float | None
    """Largest tilt of the body up axis from vertical, rad."""

    def breach(
        self,
        position_nwu_m: np.ndarray | None,
        origin_nwu_m: np.ndarray | None,
        attitude_paper_rad: tuple[float, float, float] | None,
    ) -> str | None:
        """Why the vehicle is outside the envelope (a sentence with the numbers), or None if it is inside.

        ``position_nwu_m``, ``origin_nwu_m`` : (3,) ndarray or None (unknown: that check is skipped).
        """
        if position_nwu_m is not None and origin_nwu_m is not None:
            offset = np.asarray(position_nwu_m, float)[:3] - np.asarray(origin_nwu_m, float)[:3]
            height_m = float(offset[2])
            if self.max_altitude_m is not None and height_m > self.max_altitude_m:
                return f"{height_m:.1f} m above the take-off point (max_altitude_m {self.max_altitude_m:g})"
            distance_m = math.hypot(float(offset[0]), float(offset[1]))
            if self.max_distance_m is not None and distance_m > self.max_distance_m:
                return (
                    f"{distance_m:.1f} m horizontally from the take-off point "
                    f"(max_distance_m {self.max_distance_m:g})"
                )
        if attitude_paper_rad is not None and self.max_tilt_rad is not None:
            phi_rad, theta_rad, _psi = attitude_paper_rad
            tilt_rad = math.acos(max(-1.0, min(1.0, math.cos(phi_rad) * math.cos(theta_rad))))
            if tilt_rad > self.max_tilt_rad:
                return (
                    f"tilted {math.degrees(tilt_rad):.1f} deg from vertical "
                    f"(max_tilt_deg {math.degrees(self.max_tilt_rad):g})"
                )
        return None


__all__ = ["SafetyEnvelope"]
