"""The emulated PX4 parameters: their table (name, default, type, effect), the store, and PX4's wire encoding
of INT32 values (bytewise in PARAM_VALUE's float field). Pure; the PARAM_* protocol is in
``sim.vehicle.microservices``.

To add a parameter: add a ``ParamSpec`` to ``PARAM_SPECS`` (and the row to docs/vehicle.md), and read it with
``ParamStore.get`` where it acts.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

MAV = mavlink2  # enum and message constants of the common dialect


@dataclass(frozen=True)
class ParamSpec:
    """One emulated PX4 parameter."""

    name: str
    """PX4 name (at most 16 characters)."""
    default: float
    """Default value (PX4's, unless the description says otherwise)."""
    is_int: bool
    """True for MAV_PARAM_TYPE_INT32 (sent bytewise, as PX4 does), False for MAV_PARAM_TYPE_REAL32."""
    description: str
    """What the simulator does with it."""


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_DISARM_LAND", 2.0, False, "auto-disarm delay after landing [s]; <= 0 disables"),
    ParamSpec("COM_DISARM_PRFLT", 10.0, False, "auto-disarm delay when armed but not taking off [s]; <= 0 disables"),
    ParamSpec(
        "COM_OBL_RC_ACT",
        5.0,
        True,
        "offboard-loss action: 0-2,5 Hold, 3 Return, 4 Land, 6 Terminate, 7 Disarm",
    ),
    ParamSpec("COM_OF_LOSS_T", 1.0, False, "offboard signal timeout [s]"),
    ParamSpec("LNDMC_TRIG_TIME", 1.0, False, "land detector: time the landed conditions must hold [s]"),
    ParamSpec("LNDMC_XY_VEL_MAX", 1.5, False, "land detector: horizontal speed limit [m/s]"),
    ParamSpec("LNDMC_Z_VEL_MAX", 0.5, False, "land detector: vertical speed limit [m/s]"),
    ParamSpec("MAV_SYS_ID", 1.0, True, "system id (read at start; a change needs a restart, as on PX4)"),
    ParamSpec("MAV_TYPE", 2.0, True, "MAV_TYPE_QUADROTOR"),
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, False, "default takeoff altitude above the current one [m]"),
    ParamSpec("MPC_ACC_HOR", 3.0, False, "horizontal acceleration limit of the internal controller [m/s^2]"),
    ParamSpec("MPC_LAND_ALT1", 10.0, False, "above this height, descend at MPC_Z_V_AUTO_DN [m]"),
    ParamSpec("MPC_LAND_ALT2", 5.0, False, "below this height, descend at MPC_LAND_SPEED [m]"),
    ParamSpec("MPC_LAND_SPEED", 0.7, False, "final landing descent speed [m/s]"),
    ParamSpec("MPC_MANTHR_MIN", 0.08, False, "land detector: minimal thrust outside climb-rate modes"),
    ParamSpec("MPC_THR_HOVER", 0.5, False, "hover thrust: the physics map F = m g u / MPC_THR_HOVER"),
    ParamSpec("MPC_THR_MIN", 0.12, False, "land detector: minimal thrust of climb-rate modes (with hover)"),
    ParamSpec("MPC_TILTMAX_AIR", 45.0, False, "tilt limit of the internal controller [deg]"),
    ParamSpec("MPC_TKO_SPEED", 1.5, False, "takeoff climb speed [m/s]"),
    ParamSpec("MPC_XY_CRUISE", 5.0, False, "horizontal speed limit in auto modes [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, False, "descent speed limit of hold [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, False, "climb speed limit of hold [m/s]"),
    ParamSpec("MPC_Z_V_AUTO_DN", 1.5, False, "landing descent speed above MPC_LAND_ALT1 [m/s]"),
    ParamSpec("NAV_MC_ALT_RAD", 0.8, False, "takeoff altitude acceptance radius [m]"),
    ParamSpec("SYS_AUTOSTART", 4001.0, True, "airframe id (4001: x500 quadrotor in PX4 SITL)"),
)


def float_bits_from_int(value: int) -> float:
    """PX4's bytewise INT32 encoding: the int32's bytes reinterpreted as the float32 param_value field."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def int_from_float_bits(value: float) -> int:
    """Inverse of the bytewise encoding: the float32 field's bytes read as an int32."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


class ParamStore:
    """The emulated PX4 parameters, indexed in name order (PX4 sorts its parameters by name)."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._specs = {spec.name: spec for spec in sorted(PARAM_SPECS, key=lambda s: s.name)}
        self._values: dict[str, float] = {name: spec.default for name, spec in self._specs.items()}
        for name, value in (overrides or {}).items():
            if name not in self._specs:
                raise KeyError(f"unknown parameter {name!r}")
            self._values[name] = float(int(value)) if self._specs[name].is_int else float(value)
        self.names: tuple[str, ...] = tuple(self._specs)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __len__(self) -> int:
        return len(self.names)

    def get(self, name: str) -> float:
        """Current value (ints as float)."""
        return self._values[name]

    def is_int(self, name: str) -> bool:
        """True for INT32 parameters."""
        return self._specs[name].is_int

    def index(self, name: str) -> int:
        """PARAM_VALUE param_index of a parameter."""
        return self.names.index(name)

    def set(self, name: str, value: float) -> None:
        """Store a value (callers validate); ints are truncated."""
        self._values[name] = float(int(value)) if self._specs[name].is_int else float(value)

    def wire_value(self, name: str) -> tuple[float, int]:
        """(param_value, param_type) as PX4 puts them in PARAM_VALUE (INT32 bytewise)."""
        if self.is_int(name):
            return float_bits_from_int(int(self._values[name])), MAV.MAV_PARAM_TYPE_INT32
        return self._values[name], MAV.MAV_PARAM_TYPE_REAL32
