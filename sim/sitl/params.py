"""Typed autopilot parameters of the SITL vehicles (the ones each flavour's GCS and the SITL's features use).

Names, types and defaults are the autopilots' own (PX4 1.16 ``*_params.c``,
ArduCopter 4.7 ``Parameters.cpp`` / ``AC_WPNav``); every parameter here changes
what the SITL does (speeds, altitudes, timeouts, delays) except the identity
ones (``MAV_SYS_ID`` ...), which are read-only. ``PARAM_VALUE`` encodes values
as each autopilot does: PX4 bytewise (an INT32's four bytes in the float field,
``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``), ArduPilot as a C cast
(the integer's value as a float, ``PARAM_ENCODE_C_CAST``); MAVProxy, QGC and
MAVSDK decode both by the autopilot type in the HEARTBEAT.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

__all__ = ["ParamSpec", "ParamTable", "PX4_PARAMS", "AP_PARAMS", "REAL32", "INT8", "INT16", "INT32", "UINT8"]

# MAV_PARAM_TYPE
UINT8, INT8, UINT16, INT16, UINT32, INT32, REAL32 = 1, 2, 3, 4, 5, 6, 9
_INT_RANGE = {UINT8: (0, 255), INT8: (-128, 127), UINT16: (0, 65535), INT16: (-32768, 32767), UINT32: (0, 2**32 - 1), INT32: (-(2**31), 2**31 - 1)}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), MAV_PARAM_TYPE, default, valid range (inclusive), read-only flag."""

    name: str
    type: int
    default: float
    low: float = -math.inf
    high: float = math.inf
    read_only: bool = False


def _p(name: str, t: int, default: float, low: float = -math.inf, high: float = math.inf, ro: bool = False) -> ParamSpec:
    return ParamSpec(name, t, default, low, high, ro)


PX4_PARAMS = (
    _p("MAV_SYS_ID", INT32, 1, 1, 250, ro=True),
    _p("MAV_COMP_ID", INT32, 1, 1, 250, ro=True),
    _p("MAV_TYPE", INT32, 2, ro=True),
    _p("SYS_AUTOSTART", INT32, 10040, ro=True),  # sihsim_quadx
    _p("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.1, 1000.0),
    _p("MPC_XY_CRUISE", REAL32, 5.0, 0.1, 50.0),
    _p("MPC_XY_VEL_MAX", REAL32, 12.0, 0.1, 50.0),
    _p("MPC_Z_VEL_MAX_UP", REAL32, 3.0, 0.1, 20.0),
    _p("MPC_Z_VEL_MAX_DN", REAL32, 1.5, 0.1, 20.0),
    _p("MPC_TKO_SPEED", REAL32, 1.5, 0.1, 20.0),
    _p("MPC_LAND_SPEED", REAL32, 0.7, 0.1, 10.0),
    _p("MPC_LAND_ALT1", REAL32, 10.0, 0.0, 1000.0),
    _p("MPC_LAND_ALT2", REAL32, 5.0, 0.0, 1000.0),
    _p("NAV_ACC_RAD", REAL32, 2.0, 0.05, 200.0),  # PX4 SITL (multicopter defaults); the parameter's own default is 10
    _p("NAV_MC_ALT_RAD", REAL32, 0.8, 0.05, 200.0),
    _p("RTL_RETURN_ALT", REAL32, 30.0, 0.0, 1000.0),  # PX4 SITL sihsim_quadx (measured); the parameter's own default is 60
    _p("RTL_DESCEND_ALT", REAL32, 10.0, 0.0, 1000.0),  # ditto, 30
    _p("RTL_LAND_DELAY", REAL32, 0.0, -1.0, 300.0),
    _p("RTL_MIN_DIST", REAL32, 10.0, 0.5, 100.0),
    _p("RTL_CONE_ANG", INT32, 45, 0, 90),
    _p("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0),
    _p("COM_DISARM_LAND", REAL32, 2.0, -1.0, 20.0),
    _p("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 20.0),
)
"""PX4 parameters the SITL has (PX4 1.16 names, types, and the defaults PX4 SITL sihsim_quadx reports)."""

AP_PARAMS = (
    _p("MAV_SYSID", INT16, 1, 1, 255, ro=True),
    _p("MAV_GCS_SYSID", INT16, 255, 1, 255),
    _p("FRAME_CLASS", INT8, 1, ro=True),
    _p("FRAME_TYPE", INT8, 0, ro=True),  # ArduPilot SITL's copter.parm: PLUS
    _p("GUID_TIMEOUT", REAL32, 3.0, 0.1, 5.0),
    _p("WPNAV_SPEED", REAL32, 1000.0, 10.0, 5000.0),
    _p("WPNAV_SPEED_UP", REAL32, 250.0, 10.0, 1000.0),
    _p("WPNAV_SPEED_DN", REAL32, 150.0, 10.0, 500.0),
    _p("WPNAV_RADIUS", REAL32, 200.0, 5.0, 1000.0),
    _p("LAND_SPEED", INT16, 50, 30, 200),
    _p("LAND_SPEED_HIGH", INT16, 0, 0, 500),
    _p("LAND_ALT_LOW", INT16, 1000, 100, 10000),
    _p("PILOT_SPEED_UP", INT16, 250, 50, 500),
    _p("PILOT_SPEED_DN", INT16, 0, 0, 500),
    _p("RTL_ALT", INT32, 1500, 30, 300000),
    _p("RTL_ALT_FINAL", INT16, 0, 0, 1000),
    _p("RTL_CLIMB_MIN", INT16, 0, 0, 3000),
    _p("RTL_CONE_SLOPE", REAL32, 3.0, 0.0, 10.0),
    _p("RTL_LOIT_TIME", INT32, 5000, 0, 60000),
    _p("RTL_SPEED", INT16, 0, 0, 2000),
    _p("DISARM_DELAY", INT8, 10, 0, 127),
    _p("CIRCLE_RADIUS", REAL32, 1000.0, 0.0, 200000.0),
    _p("CIRCLE_RATE", REAL32, 20.0, -90.0, 90.0),
    _p("AUTO_OPTIONS", INT32, 0, 0, 2**31 - 1),
    _p("FENCE_ENABLE", INT8, 0, 0, 1),
    _p("ARMING_CHECK", INT32, 1, 0, 2**31 - 1),
)
"""ArduCopter parameters the SITL has (ArduCopter 4.7 names, types, defaults; lengths in cm, times in ms as there)."""


class ParamTable:
    """One vehicle's parameters: typed values, the wire encoding of its flavour, validation.

    ``overrides`` replace defaults (e.g. ``MAV_SYS_ID`` = the vehicle's sysid, config-derived values).
    """

    def __init__(self, px4: bool, overrides: dict[str, float] | None = None) -> None:
        self.px4 = px4
        self.specs = {s.name: s for s in (PX4_PARAMS if px4 else AP_PARAMS)}
        self.names = list(self.specs)
        self.values: dict[str, float] = {n: float(s.default) for n, s in self.specs.items()}
        for k, v in (overrides or {}).items():
            if k not in self.specs:
                raise KeyError(f"unknown parameter {k!r}")
            self.values[k] = self._coerce(self.specs[k], v)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __contains__(self, name: object) -> bool:
        return name in self.values

    def __len__(self) -> int:
        return len(self.names)

    @staticmethod
    def _coerce(spec: ParamSpec, v: float) -> float:
        return float(round(v)) if spec.type != REAL32 else float(struct.unpack("<f", struct.pack("<f", v))[0])

    def index(self, name: str) -> int:
        return self.names.index(name)

    def wire_value(self, name: str) -> float:
        """The float that goes into PARAM_VALUE.param_value (PX4: bytewise for integers; ArduPilot: the value)."""
        spec, v = self.specs[name], self.values[name]
        if self.px4 and spec.type != REAL32:
            return struct.unpack("<f", struct.pack("<i" if spec.type == INT32 else "<I", int(v)))[0]
        return v

    def decode(self, name: str, wire: float, wire_type: int) -> float | None:
        """The value a PARAM_SET carries for ``name`` (None if it is not a finite number)."""
        spec = self.specs[name]
        if self.px4 and spec.type != REAL32 and wire_type in (INT32, UINT32, INT16, UINT16, INT8, UINT8):
            raw = struct.pack("<f", wire)
            v = float(struct.unpack("<i", raw)[0])
        else:
            v = float(wire)
        return v if math.isfinite(v) else None

    def set(self, name: str, value: float) -> str | None:
        """Set a validated value; returns None on success, else why not (read-only, out of range)."""
        spec = self.specs[name]
        if spec.read_only:
            return "read-only"
        if spec.type != REAL32:
            if value != round(value):
                return f"{value:g} is not an integer"
            lo, hi = _INT_RANGE[spec.type]
            if not lo <= value <= hi:
                return f"{value:g} out of the type's range"
        if not spec.low <= value <= spec.high:
            return f"{value:g} out of range [{spec.low:g}, {spec.high:g}]"
        self.values[name] = self._coerce(spec, value)
        return None
