"""The telemetry streams each SITL vehicle schedules, their default rates per flavour, and
ArduPilot's REQUEST_DATA_STREAM groups.

Default rates (Hz, simulated time; a stream is sent at most once per tick):

- PX4 flavour: the rates of PX4's ``onboard`` MAVLink mode, the one PX4 SITL runs on the
  14580 -> 14540 offboard/API link (``mavlink_main.cpp``, ``configure_streams_to_default``),
  for the messages the SITL produces;
- ArduPilot flavour: ArduCopter streams nothing but HEARTBEAT until a GCS asks (its
  ``SRn_*`` defaults are 0); MAVProxy, QGC and MAVSDK ask at connect. Since the bridge and
  simple pymavlink scripts do not ask, the SITL's default streams them at the rates
  MAVProxy requests (4 Hz per REQUEST_DATA_STREAM group); ``realism.streams_on_request``
  starts with everything off, as the real one.

The position streams (GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE) run at
``SitlConfig.telemetry_rate_hz`` when it is set (default 20 Hz), else at the flavour's
rates above; SYS_STATUS / EXTENDED_SYS_STATE at ``status_rate_hz`` when set.
``SET_MESSAGE_INTERVAL`` and ``REQUEST_DATA_STREAM`` override per vehicle.
"""

from __future__ import annotations

import math

__all__ = ["STREAM_NAMES", "POSITION_STREAMS", "STATUS_STREAMS", "default_rates", "AP_DATA_STREAMS"]

# name -> (PX4 onboard-mode rate, ArduPilot default-profile rate), Hz
_RATES: dict[str, tuple[float, float]] = {
    "HEARTBEAT": (1.0, 1.0),
    "SYS_STATUS": (5.0, 4.0),
    "EXTENDED_SYS_STATE": (5.0, 0.0),  # ArduCopter sends it only when asked (SET_MESSAGE_INTERVAL / REQUEST_MESSAGE)
    "GLOBAL_POSITION_INT": (50.0, 4.0),
    "LOCAL_POSITION_NED": (30.0, 4.0),
    "ATTITUDE": (100.0, 4.0),
    "HOME_POSITION": (0.5, 0.5),
    "VFR_HUD": (10.0, 4.0),
    "GPS_RAW_INT": (8.0, 4.0),  # PX4 SIH's GPS: ~8 Hz (measured)
    "BATTERY_STATUS": (0.5, 4.0),
    "SYSTEM_TIME": (1.0, 4.0),
    "MISSION_CURRENT": (1.0, 4.0),
    # sent only when asked (SET_MESSAGE_INTERVAL, ArduPilot's REQUEST_DATA_STREAM groups): PX4 streams the last
    # four by default too (SERVO_OUTPUT_RAW 10, SCALED_PRESSURE 1, VIBRATION 0.5 Hz), the SITL does not (traffic)
    "NAV_CONTROLLER_OUTPUT": (0.0, 0.0),
    "POWER_STATUS": (0.0, 0.0),
    "RC_CHANNELS": (0.0, 0.0),
    "RAW_IMU": (0.0, 0.0),
    "SERVO_OUTPUT_RAW": (0.0, 0.0),
    "SCALED_PRESSURE": (0.0, 0.0),
    "VIBRATION": (0.0, 0.0),
}

STREAM_NAMES = tuple(_RATES)
"""Every scheduled stream, in schedule-column order."""
POSITION_STREAMS = ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE")
"""Streams whose rate ``telemetry_rate_hz`` sets."""
STATUS_STREAMS = ("SYS_STATUS", "EXTENDED_SYS_STATE")
"""Streams whose rate ``status_rate_hz`` sets."""

AP_DATA_STREAMS: dict[int, tuple[str, ...]] = {
    1: ("RAW_IMU", "SCALED_PRESSURE"),  # MAV_DATA_STREAM_RAW_SENSORS
    2: ("SYS_STATUS", "POWER_STATUS", "MISSION_CURRENT", "GPS_RAW_INT", "NAV_CONTROLLER_OUTPUT"),  # EXTENDED_STATUS
    3: ("SERVO_OUTPUT_RAW", "RC_CHANNELS"),  # RC_CHANNELS
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),  # POSITION
    10: ("ATTITUDE",),  # EXTRA1
    11: ("VFR_HUD",),  # EXTRA2
    12: ("SYSTEM_TIME", "BATTERY_STATUS", "VIBRATION"),  # EXTRA3
}
"""ArduCopter's REQUEST_DATA_STREAM groups (``GCS_MAVLink_Parameters.cpp``), restricted to the messages
the SITL sends; MAV_DATA_STREAM_ALL (0) is every group. EXTENDED_SYS_STATE is in none (ArduCopter sends
it only when asked for it by SET_MESSAGE_INTERVAL / REQUEST_MESSAGE)."""


def default_rates(px4: bool, telemetry_rate_hz: float | None, status_rate_hz: float | None, heartbeat_rate_hz: float,
                  home_rate_hz: float | None, streams_on_request: bool = False) -> dict[str, float]:
    """Rate (Hz, 0 = off) of every stream at boot."""
    col = 0 if px4 else 1
    out = {name: r[col] for name, r in _RATES.items()}
    if not px4 and streams_on_request:
        out = dict.fromkeys(out, 0.0)
    else:
        if telemetry_rate_hz is not None:
            out.update(dict.fromkeys(POSITION_STREAMS, telemetry_rate_hz))
        if status_rate_hz is not None:
            out.update({k: status_rate_hz for k in STATUS_STREAMS if out[k] > 0})
        if home_rate_hz is not None:
            out["HOME_POSITION"] = home_rate_hz
    out["HEARTBEAT"] = heartbeat_rate_hz
    return out


def interval_s(rate_hz: float) -> float:
    return 1.0 / rate_hz if rate_hz > 0 else math.inf
