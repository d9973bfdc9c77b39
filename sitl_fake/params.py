"""The vehicle's parameters: what PARAM_REQUEST_LIST returns and PARAM_SET changes.

Real PX4 names where PX4 has the concept (limits, battery, takeoff/RTL heights), `TM_*` for the
behaviour parameters that shape the trust features, `FORM_SLOT_*` for the vehicle's formation slot.
The simulation reads its limits from here every step, so a PARAM_SET takes effect at once.
Integer parameters travel bytewise-encoded in the float field, as PX4 does (and advertises).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

REAL32, INT32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32


@dataclass(frozen=True)
class ParamSpec:
    name: str  # at most 16 characters (PARAM_VALUE.param_id)
    default: float
    lo: float
    hi: float
    doc: str
    is_int: bool = False

    @property
    def mav_type(self) -> int:
        return INT32 if self.is_int else REAL32


SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("MAV_SYS_ID", 1, 1, 250, "MAVLink system id (set from the vehicle index; read-only here)", True),
    ParamSpec("MAV_TYPE", 2, 2, 2, "MAV_TYPE_QUADROTOR", True),
    ParamSpec("SYS_AUTOSTART", 4001, 4001, 4001, "airframe (4001: generic quadcopter)", True),
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, 0.5, 120, "takeoff height above home for a takeoff command without one, m"),
    ParamSpec("RTL_RETURN_ALT", 30, 2, 150, "height above home at which RTL flies back, m"),
    ParamSpec("COM_DISARM_LAND", 2, 0, 20, "disarm this long after landing, s"),
    ParamSpec("MPC_XY_CRUISE", 5, 0.5, 20, "horizontal speed of hold/RTL manoeuvres, m/s"),
    ParamSpec("MPC_XY_VEL_MAX", 14, 0.5, 20, "horizontal speed limit, m/s (PX4: 12; 14 leaves room to keep formation at 12)"),
    ParamSpec("MPC_ACC_HOR", 4, 0.5, 15, "horizontal acceleration limit, m/s^2"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3, 0.5, 8, "climb rate limit, m/s"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4, "descent rate limit, m/s"),
    ParamSpec("MPC_TKO_SPEED", 1.5, 0.5, 5, "takeoff climb rate, m/s"),
    ParamSpec("MPC_LAND_SPEED", 0.7, 0.2, 3, "final landing descent rate, m/s"),
    ParamSpec("MPC_YAWRAUTO_MAX", 45, 5, 360, "yaw rate limit when turning to the course, deg/s"),
    ParamSpec("BAT1_N_CELLS", 4, 1, 14, "battery cells in series", True),
    ParamSpec("BAT1_CAPACITY", 16000, 100, 100000, "battery capacity, mAh"),
    ParamSpec("BAT1_V_CHARGED", 4.2, 3.0, 4.5, "cell voltage when full, V"),
    ParamSpec("BAT1_V_EMPTY", 3.5, 2.5, 4.0, "cell voltage when empty, V"),
    ParamSpec("TM_CRUISE_SPD", 5, 0, 12, "behaviour: the vehicle's cruise speed along the team route, m/s"),
    ParamSpec("TM_FORM_ERR", 0.5, 0, 15, "behaviour: distance the vehicle keeps from its formation slot, m"),
    ParamSpec("TM_HDG_JIT", 0.01, 0, 1, "behaviour: circular variance of the heading sway about the course"),
    ParamSpec("FORM_SLOT_N", 0, -500, 500, "formation slot, north of the team centroid, m"),
    ParamSpec("FORM_SLOT_E", 0, -500, 500, "formation slot, east of the team centroid, m"),
    ParamSpec("FORM_SLOT_D", 0, -100, 100, "formation slot, below the team's altitude, m"),
)
BY_NAME: dict[str, ParamSpec] = {spec.name: spec for spec in SPECS}
INDEX: dict[str, int] = {spec.name: i for i, spec in enumerate(SPECS)}
READ_ONLY = frozenset({"MAV_SYS_ID", "MAV_TYPE", "SYS_AUTOSTART"})


def encode_value(spec: ParamSpec, value: float) -> float:
    """PARAM_VALUE.param_value: the float itself, or an int32's bytes reinterpreted as a float."""
    if spec.is_int:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(spec: ParamSpec, wire_value: float, wire_type: int) -> float:
    """The value a PARAM_SET carries; integers are accepted bytewise-encoded (PX4) or cast (ArduPilot style)."""
    if spec.is_int and wire_type == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
    return float(wire_value)


class ParamStore(dict):
    """One vehicle's parameter values by name (a dict, read every physics step); writes go through set()."""

    def __init__(self, overrides: dict[str, float] | None = None):
        super().__init__((spec.name, float(spec.default)) for spec in SPECS)
        for name, value in (overrides or {}).items():
            dict.__setitem__(self, name, self._checked(name, value))

    @staticmethod
    def _checked(name: str, value: float) -> float:
        spec = BY_NAME.get(name)
        if spec is None:
            raise KeyError(f"unknown parameter {name!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"parameter {name} must be finite, got {value}")
        value = min(max(value, spec.lo), spec.hi)
        return float(round(value)) if spec.is_int else value

    def set(self, name: str, value: float) -> float:
        """Set a writable parameter, clamped to its range; returns the value now held."""
        if name not in READ_ONLY:
            dict.__setitem__(self, name, self._checked(name, value))
        return self[name]

    def __setitem__(self, name: str, value: float) -> None:
        raise TypeError("use ParamStore.set(), which checks and clamps the value")

    def param_value(self, index: int) -> tuple:
        """PARAM_VALUE field values for the parameter at `index`."""
        spec = SPECS[index]
        return (spec.name.encode(), encode_value(spec, self[spec.name]), spec.mav_type, len(SPECS), index)
