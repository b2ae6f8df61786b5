"""Real-autopilot quirks the SITL can reproduce (``--realism``), so that tools built on it meet
the traffic of a real PX4 / ArduCopter, not an idealised one.

Measured on real SITLs here (``/work/ext/REAL_SITL.md``: ArduCopter 4.7.0-dev, PX4 1.16.0 RC SIH;
and ``bench/fidelity.py``): ArduCopter sends GLOBAL_POSITION_INT of lat = lon = alt = 0 until its
GPS has a fix (10.4 s after launch), sets home when its EKF origin is set (20.2 s, "Arm: AHRS:
waiting for home" until then), refuses arming until the EKF uses the GPS (43 s, "Arm: Need
Position Estimate"; no LOCAL_POSITION_NED before ~42 s), sends HOME_POSITION with a NaN
quaternion, and streams nothing until a GCS asks; PX4 (SIH) sends its first GLOBAL_POSITION_INT
~1 s after its first heartbeat (none before a valid position), refuses the first arming
("Arming denied: Resolve system health failures first", TEMPORARILY_REJECTED) and arms ~2.5 s
after its first heartbeat. (Both move home to where they arm: the SITL always does that.)

Every field is off by default; :func:`realism_preset` gives each flavour's set.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["Realism", "realism_preset", "parse_realism", "realism_from_dict", "PRESETS"]


@dataclass(frozen=True)
class Realism:
    """Which real-autopilot behaviours to reproduce. Times are simulated seconds since boot."""

    gps_fix_delay_s: float = 0.0
    """No GPS fix before this: GPS_RAW_INT fix_type 1, no home, arming refused, SYS_STATUS GPS unhealthy."""
    zero_position_before_fix: bool = False
    """Before the fix, send GLOBAL_POSITION_INT with lat = lon = alt = 0 (ArduPilot) instead of none (PX4)."""
    home_delay_s: float = 0.0
    """Home is set this long after the fix (ArduPilot: at the EKF origin, ~10 s later); until then arming says
    "waiting for home"."""
    arming_delay_s: float = 0.0
    """After the fix, arming is refused for this long more (EKF settling; ArduPilot "Need Position Estimate";
    ArduPilot's LOCAL_POSITION_NED starts then too)."""
    home_q_nan: bool = False
    """HOME_POSITION.q is four NaNs (ArduPilot) instead of [1, 0, 0, 0] (PX4)."""
    streams_on_request: bool = False
    """ArduPilot flavour: every stream but HEARTBEAT is off until a GCS asks (REQUEST_DATA_STREAM /
    SET_MESSAGE_INTERVAL), as ArduCopter's SRn_* = 0 defaults."""

    def __post_init__(self) -> None:
        for name in ("gps_fix_delay_s", "home_delay_s", "arming_delay_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 <= v <= 3600:
                raise ValueError(f"Realism.{name} must be a number of seconds in [0, 3600], got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("zero_position_before_fix", "home_q_nan", "streams_on_request"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"Realism.{name} must be true or false, got {getattr(self, name)!r}")

    @property
    def any(self) -> bool:
        return self != Realism()


PRESETS: dict[str, Realism] = {
    "none": Realism(),
    "ardupilot": Realism(gps_fix_delay_s=10.4, zero_position_before_fix=True, home_delay_s=9.8, arming_delay_s=32.8, home_q_nan=True,
                         streams_on_request=True),
    "px4": Realism(gps_fix_delay_s=1.0, arming_delay_s=1.5),
}
"""Named sets: each flavour's measured quirks (``real`` picks the one of the SITL's flavour)."""


def realism_preset(name: str, autopilot: str) -> Realism:
    """``none`` / ``px4`` / ``ardupilot`` / ``real`` (= the flavour's own)."""
    if name == "real":
        name = autopilot
    if name not in PRESETS:
        raise ValueError(f"--realism: unknown preset {name!r} (known: real, {', '.join(PRESETS)})")
    return PRESETS[name]


def realism_from_dict(data: Mapping[str, Any], where: str = "realism", base: Realism | None = None) -> Realism:
    names = {f.name for f in dataclasses.fields(Realism)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown field (known: {', '.join(sorted(names))})")
    return dataclasses.replace(base or Realism(), **dict(data))


def parse_realism(text: str, autopilot: str) -> Realism:
    """``--realism`` value: a preset and/or ``key=value`` items, e.g. ``real``, ``px4,gps_fix_delay_s=5``,
    ``home_q_nan=true,zero_position_before_fix=true``."""
    base = Realism()
    kv: dict[str, Any] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if "=" not in part:
            base = realism_preset(part, autopilot)
            continue
        k, v = (s.strip() for s in part.split("=", 1))
        low = v.lower()
        timed = ("gps_fix_delay_s", "home_delay_s", "arming_delay_s")
        if low in ("true", "yes", "on", "1") and k not in timed:
            kv[k] = True
        elif low in ("false", "no", "off", "0") and k not in timed:
            kv[k] = False
        else:
            try:
                kv[k] = float(v)
            except ValueError:
                raise ValueError(f"--realism: {part!r}: value must be a number or true/false") from None
    return realism_from_dict(kv, where="--realism", base=base)
