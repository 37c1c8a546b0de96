"""The emulated PX4 parameters: their table (name, default, type, valid range, effect), the store, the rules a
PARAM_SET must pass, and PX4's wire encoding of INT32 values (bytewise in PARAM_VALUE's float field). Pure; the
PARAM_* protocol is in ``sim.vehicle.microservices``.

A PARAM_SET is refused (``ParamRefused``) for an unknown name, the wrong MAV_PARAM_TYPE, a value that is not
finite, or one outside the parameter's range. Real PX4 checks only the first two (``mavlink_parameters.cpp``
stores any value of the right type, NaN and 1e30 included; its metadata ranges are enforced by ground stations,
not by the firmware), and so does ArduPilot for most parameters: the simulated vehicle is stricter on purpose,
so that a forged or mistyped set cannot, say, turn the offboard-loss failsafe off with COM_OF_LOSS_T = 1e30.

To add a parameter: add a ``ParamSpec`` to ``PARAM_SPECS`` (and the row to docs/vehicle.md), and read it with
``ParamStore.get`` where it acts.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

MAV = mavlink2  # enum and message constants of the common dialect

def as_float32(value: float) -> float:
    """``value`` rounded to float32, as it travels in PARAM_SET / PARAM_VALUE."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


def _number_text(value: float) -> str:
    """A bound as people write it: 9999999, not 1e+07; 0.05, not 0.050000."""
    return str(int(value)) if value.is_integer() else f"{value:g}"


@dataclass(frozen=True)
class ParamSpec:
    """One emulated PX4 parameter."""

    name: str
    """PX4 name (at most 16 characters)."""
    default: float
    """Default value (PX4's, unless the description says otherwise)."""
    is_int: bool
    """True for MAV_PARAM_TYPE_INT32 (sent bytewise, as PX4 does), False for MAV_PARAM_TYPE_REAL32."""
    minimum: float
    """Smallest value a PARAM_SET may set (inclusive)."""
    maximum: float
    """Largest value a PARAM_SET may set (inclusive)."""
    source: str
    """Where the range comes from: the PX4 parameter metadata (``@min`` / ``@max`` in a ``*_params.c`` file or
    ``min`` / ``max`` in a ``*_params.yaml`` one, as in PX4's parameter reference), or the simulator's own bound
    where PX4 gives none."""
    description: str
    """What the simulator does with it."""
    wire_type: int | None = None
    """MAV_PARAM_TYPE in PARAM_VALUE / PARAM_SET; None: INT32 if ``is_int`` else REAL32 (PX4 has only these).
    ArduPilot's integers are INT8, INT16 or INT32."""
    stands_for: str | None = None
    """The internal (PX4) parameter whose value this one is, e.g. ArduPilot's MOT_THST_HOVER for MPC_THR_HOVER:
    the autopilot reads the internal name, clients see this one."""

    def __post_init__(self) -> None:
        if len(self.name) > 16:
            raise ValueError(f"parameter name {self.name!r} is longer than 16 characters")
        if not (math.isfinite(self.minimum) and math.isfinite(self.maximum) and self.minimum <= self.maximum):
            raise ValueError(f"{self.name}: range [{self.minimum}, {self.maximum}] is not a finite interval")
        if self.is_int and not (self.minimum.is_integer() and self.maximum.is_integer()):
            raise ValueError(f"{self.name}: an INT32 parameter needs integer bounds")
        if not self.minimum <= self.default <= self.maximum:
            raise ValueError(f"{self.name}: default {self.default} outside [{self.minimum}, {self.maximum}]")

    @property
    def range_text(self) -> str:
        """The range as written in refusals and docs, e.g. ``[0, 60]``."""
        return f"[{_number_text(self.minimum)}, {_number_text(self.maximum)}]"

    @property
    def param_type(self) -> int:
        """The MAV_PARAM_TYPE it travels as."""
        if self.wire_type is not None:
            return self.wire_type
        return MAV.MAV_PARAM_TYPE_INT32 if self.is_int else MAV.MAV_PARAM_TYPE_REAL32

    def violation(self, value: float) -> str | None:
        """Why ``value`` (already decoded) may not be set, or None. REAL32 bounds are compared in float32: the
        float32 nearest 0.8 is 0.800000012, and a client that sends 0.8 means the bound."""
        if not math.isfinite(value):
            return "not finite"
        low, high = self.minimum, self.maximum
        if not self.is_int:
            low, high = as_float32(low), as_float32(high)
        if not low <= value <= high:
            return f"not in {self.range_text}"
        return None


PARAM_SPECS: tuple[ParamSpec, ...] = (
    # commander_params.yaml gives COM_DISARM_* no range (<= 0 disables): the bounds are the simulator's, which
    # only refuse absurd values (a negative value disables already)
    ParamSpec("COM_DISARM_LAND", 2.0, False, -1.0, 3600.0, "PX4: none; [-1, 3600] here",
              "auto-disarm delay after landing [s]; <= 0 disables"),
    ParamSpec("COM_DISARM_PRFLT", 10.0, False, -1.0, 3600.0, "PX4: none; [-1, 3600] here",
              "auto-disarm delay when armed but not taking off [s]; <= 0 disables"),
    ParamSpec("COM_OBL_RC_ACT", 5.0, True, 0.0, 7.0, "PX4 commander_params.yaml (enum 0-7)",
              "offboard-loss action: 0-2,5 Hold, 3 Return, 4 Land, 6 Terminate, 7 Disarm"),
    ParamSpec("COM_OF_LOSS_T", 1.0, False, 0.0, 60.0, "PX4 commander_params.yaml",
              "offboard signal timeout [s]"),
    ParamSpec("LNDMC_TRIG_TIME", 1.0, False, 0.1, 10.0, "PX4 land_detector_params_mc.c",
              "land detector: time the landed conditions must hold [s]"),
    # land_detector_params_mc.yaml: LNDMC_XY_VEL_MAX has no range, LNDMC_Z_VEL_MAX min 0 and no max
    ParamSpec("LNDMC_XY_VEL_MAX", 1.5, False, 0.0, 10.0, "PX4: none; [0, 10] here",
              "land detector: horizontal speed limit [m/s]"),
    ParamSpec("LNDMC_Z_VEL_MAX", 0.5, False, 0.0, 10.0, "PX4: min 0; max 10 here",
              "land detector: vertical speed limit [m/s]"),
    ParamSpec("MAV_SYS_ID", 1.0, True, 1.0, 250.0, "PX4 mavlink_params.c",
              "system id (read at start; a change needs a restart, as on PX4)"),
    ParamSpec("MAV_TYPE", 2.0, True, 0.0, 22.0, "PX4 mavlink_params.c", "MAV_TYPE_QUADROTOR"),
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, False, 0.0, 80.0, "PX4 mission_params.c",
              "default takeoff altitude above the current one [m]"),
    ParamSpec("MPC_ACC_HOR", 3.0, False, 2.0, 15.0, "PX4 multicopter_autonomous_params.yaml",
              "horizontal acceleration limit of the internal controller [m/s^2]"),
    ParamSpec("MPC_LAND_ALT1", 10.0, False, 0.0, 122.0, "PX4 multicopter_takeoff_land_params.yaml",
              "above this height, descend at MPC_Z_V_AUTO_DN [m]"),
    ParamSpec("MPC_LAND_ALT2", 5.0, False, 0.0, 122.0, "PX4 multicopter_takeoff_land_params.yaml",
              "below this height, descend at MPC_LAND_SPEED [m]"),
    # multicopter_takeoff_land_params.yaml: min 0.6 and no max; 4 is MPC_Z_V_AUTO_DN's maximum
    ParamSpec("MPC_LAND_SPEED", 0.7, False, 0.6, 4.0, "PX4: min 0.6; max 4 here",
              "final landing descent speed [m/s]"),
    ParamSpec("MPC_MANTHR_MIN", 0.08, False, 0.0, 1.0, "PX4 multicopter_stabilized_mode_params.yaml",
              "land detector: minimal thrust outside climb-rate modes"),
    # PX4's range; with --profile ardupilot this stands for MOT_THST_HOVER, whose learner keeps it in
    # [0.125, 0.6875] (AP_MOTORS_THST_HOVER_MIN / _MAX), inside this range
    ParamSpec("MPC_THR_HOVER", 0.5, False, 0.1, 0.8, "PX4 multicopter_position_control_params.yaml",
              "hover thrust: the physics map F = m g u / MPC_THR_HOVER"),
    ParamSpec("MPC_THR_MIN", 0.12, False, 0.05, 0.5, "PX4 multicopter_position_control_limits_params.yaml",
              "land detector: minimal thrust of climb-rate modes (with hover)"),
    ParamSpec("MPC_TILTMAX_AIR", 45.0, False, 20.0, 89.0, "PX4 multicopter_position_control_limits_params.yaml",
              "tilt limit of the internal controller [deg]"),
    ParamSpec("MPC_TKO_SPEED", 1.5, False, 1.0, 5.0, "PX4 multicopter_takeoff_land_params.yaml",
              "takeoff climb speed [m/s]"),
    ParamSpec("MPC_XY_CRUISE", 5.0, False, 3.0, 20.0, "PX4 multicopter_autonomous_params.yaml",
              "horizontal speed limit in auto modes [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, False, 0.5, 4.0, "PX4 multicopter_position_control_limits_params.yaml",
              "descent speed limit of hold [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, False, 0.5, 8.0, "PX4 multicopter_position_control_limits_params.yaml",
              "climb speed limit of hold [m/s]"),
    ParamSpec("MPC_Z_V_AUTO_DN", 1.5, False, 0.5, 4.0, "PX4 multicopter_autonomous_params.yaml",
              "landing descent speed above MPC_LAND_ALT1 [m/s]"),
    ParamSpec("NAV_MC_ALT_RAD", 0.8, False, 0.05, 200.0, "PX4 navigator_params.c",
              "takeoff altitude acceptance radius [m]"),
    ParamSpec("SYS_AUTOSTART", 4001.0, True, 0.0, 9999999.0, "PX4 system_params.c",
              "airframe id (4001: x500 quadrotor in PX4 SITL)"),
)


PARAM_ENCODE_BYTEWISE = "bytewise"
"""PX4: an integer's bytes are the float32 field's (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)."""
PARAM_ENCODE_C_CAST = "c_cast"
"""ArduPilot: an integer is cast to float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)."""


@dataclass(frozen=True)
class ParamDialect:
    """The parameters a client sees: the table and the integer encoding."""

    specs: tuple[ParamSpec, ...]
    """The public table (PARAM_REQUEST_LIST lists it, in name order)."""
    encoding: str
    """``PARAM_ENCODE_BYTEWISE`` or ``PARAM_ENCODE_C_CAST``."""
    read_by_name_index: int | None = None
    """param_index of a PARAM_VALUE answering a read by name; None: the parameter's index (PX4). ArduPilot
    answers 65535."""


class ParamRefused(ValueError):
    """A PARAM_SET the vehicle refuses; ``reason`` is the counter it is filed under, ``text`` the STATUSTEXT.
    (A ``ValueError`` only: the vehicle imports nothing from ``agents``, the project's error base included.)"""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason
        self.text = text


def float_bits_from_int(value: int) -> float:
    """PX4's bytewise INT32 encoding: the int32's bytes reinterpreted as the float32 param_value field."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def int_from_float_bits(value: float) -> int:
    """Inverse of the bytewise encoding: the float32 field's bytes read as an int32."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


PX4_PARAMS = ParamDialect(PARAM_SPECS, PARAM_ENCODE_BYTEWISE)
"""What PX4 shows: the internal table itself, INT32 bytewise."""


class ParamStore:
    """The emulated parameters, indexed in name order (PX4 and ArduPilot sort their parameters by name).

    The autopilot reads and writes PX4's names (``PARAM_SPECS``, always all present); a client sees the
    dialect's table, whose rows either stand for an internal parameter (``ParamSpec.stands_for``: one value,
    two names) or hold a value of their own (ArduPilot's GUID_OPTIONS).
    """

    def __init__(self, overrides: dict[str, float] | None = None, dialect: ParamDialect = PX4_PARAMS) -> None:
        self.dialect = dialect
        self._internal = {spec.name: spec for spec in PARAM_SPECS}
        self._specs = {spec.name: spec for spec in sorted(dialect.specs, key=lambda s: s.name)}
        self._values: dict[str, float] = {name: spec.default for name, spec in self._internal.items()}
        for name, spec in self._specs.items():
            if spec.stands_for is not None:
                self._values[spec.stands_for] = spec.default  # the dialect's default wins (MOT_THST_HOVER 0.39)
            elif name not in self._internal:
                self._values[name] = spec.default
        for name, value in (overrides or {}).items():
            if name not in self._internal and name not in self._specs:
                raise KeyError(f"unknown parameter {name!r}")
            self.set(name, value)
        self.names: tuple[str, ...] = tuple(self._specs)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __len__(self) -> int:
        return len(self.names)

    def _key(self, name: str) -> str:
        spec = self._specs.get(name)
        return spec.stands_for if spec is not None and spec.stands_for is not None else name

    def internal_name(self, name: str) -> str:
        """The name the autopilot knows a public parameter by (itself unless it stands for another)."""
        return self._key(name)

    def get(self, name: str) -> float:
        """Current value (ints as float), by internal or public name."""
        return self._values[self._key(name)]

    def get_or(self, name: str, default: float) -> float:
        """Current value, or ``default`` for a parameter this dialect does not have."""
        return self._values.get(self._key(name), default)

    def is_int(self, name: str) -> bool:
        """True for integer parameters."""
        spec = self._specs.get(name) or self._internal[self._key(name)]
        return spec.is_int

    def index(self, name: str) -> int:
        """PARAM_VALUE param_index of a parameter."""
        return self.names.index(name)

    def set(self, name: str, value: float) -> None:
        """Store a value (callers validate); ints are truncated."""
        self._values[self._key(name)] = float(int(value)) if self.is_int(name) else float(value)

    def spec(self, name: str) -> ParamSpec:
        """The public table row of a parameter."""
        return self._specs[name]

    def decode_set(self, name: str, param_value: float, param_type: int) -> float:
        """The value a PARAM_SET asks for, decoded (the dialect's integer encoding) and checked; raises
        ``ParamRefused`` for an unknown name, the wrong type, a value that is not finite, not an integer (C-cast
        encoding) or outside the range. Stores nothing."""
        spec = self._specs.get(name)
        if spec is None:
            raise ParamRefused("param_unknown", f"[pm] unknown param: {name}")
        if param_type != spec.param_type:
            raise ParamRefused("param_type_mismatch", f"[pm] param types mismatch param: {name}")
        value = float(param_value)
        if spec.is_int and self.dialect.encoding == PARAM_ENCODE_BYTEWISE:
            # the range is checked after decoding: an INT32 travels as its bytes, so 4 sent as a float reads
            # 1082130432
            value = float(int_from_float_bits(param_value))
        elif spec.is_int and math.isfinite(value) and not value.is_integer():
            raise ParamRefused("param_rejected", f"[pm] {name} refused: not an integer")
        why = spec.violation(value)
        if why is not None:
            raise ParamRefused("param_rejected", f"[pm] {name} refused: {why}")
        return value

    def wire_value(self, name: str) -> tuple[float, int]:
        """(param_value, param_type) as the autopilot puts them in PARAM_VALUE (integers bytewise or C-cast)."""
        spec = self._specs[name]
        value = self.get(name)
        if spec.is_int and self.dialect.encoding == PARAM_ENCODE_BYTEWISE:
            return float_bits_from_int(int(value)), spec.param_type
        return value, spec.param_type
