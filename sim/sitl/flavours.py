"""What differs between the PX4 and ArduCopter flavours of the SITL: mode numbers and names,
which modes the SITL flies, and the wording and result codes of denials.

Mode numbers are the autopilots' own (PX4 ``px4_custom_mode.h`` main/sub modes,
ArduCopter ``mode.h`` ``Mode::Number``); names are the ones each GCS shows
(pymavlink's ``px4_map`` / ``mode_mapping_acm``). Denial texts follow each
autopilot's wording (PX4 ``Commander.cpp`` / ``mavlink_mission.cpp``, ArduCopter
``mode.cpp`` / ``AP_Arming``); where the real autopilot sends no STATUSTEXT for a
denial the SITL still sends one, in the same style (docs/sitl.md lists them).
"""

from __future__ import annotations

__all__ = [
    "AP_MODES", "AP_SUPPORTED", "AP_ARMABLE", "PX4_MAIN", "PX4_AUTO_SUB", "PX4_NAV_NAMES",
    "px4_custom_mode", "px4_mode_name", "ap_mode_name", "mode_name", "Denial", "denial",
]

# ---- PX4 -------------------------------------------------------------------------------------
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7, "RATTITUDE": 8}
"""PX4 custom main modes (``px4_custom_mode.h``)."""
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6, "FOLLOW_TARGET": 8, "PRECLAND": 9}
"""PX4 AUTO sub modes."""
_PX4_MAIN_NAMES = {v: k for k, v in PX4_MAIN.items()}
_PX4_SUB_NAMES = {v: k for k, v in PX4_AUTO_SUB.items()}

PX4_NAV_NAMES = {
    (1, 0): "Manual", (2, 0): "Altitude", (3, 0): "Position", (4, 4): "Mission", (4, 3): "Hold", (4, 5): "Return",
    (5, 0): "Acro", (6, 0): "Offboard", (7, 0): "Stabilized", (4, 2): "Takeoff", (4, 6): "Land", (4, 8): "Follow Target",
    (4, 9): "Precision Landing",
}
"""PX4's user-facing mode names (``nav_state_names`` in ``lib/modes/ui.hpp``), used in its STATUSTEXTs."""


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT.custom_mode: ``main << 16 | sub << 24``."""
    return (main << 16) | (sub << 24)


def px4_mode_name(main: int, sub: int = 0) -> str:
    """``AUTO.MISSION``, ``OFFBOARD``... (pymavlink / QGC style)."""
    name = _PX4_MAIN_NAMES.get(main, f"MAIN{main}")
    if main == PX4_MAIN["AUTO"]:
        return f"AUTO.{_PX4_SUB_NAMES.get(sub, f'SUB{sub}')}"
    return name


# ---- ArduCopter --------------------------------------------------------------------------------
AP_MODES = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 7: "CIRCLE", 9: "LAND",
    11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB",
    20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE",
    27: "AUTO_RTL", 28: "TURTLE",
}
"""ArduCopter ``Mode::Number`` -> name."""
AP_SUPPORTED = frozenset({0, 2, 3, 4, 5, 6, 7, 9, 16, 17})
"""ArduCopter modes the SITL flies: STABILIZE, ALT_HOLD, LOITER, POSHOLD (no RC: throttle low, they descend),
AUTO, GUIDED, RTL, CIRCLE, LAND, BRAKE. Other existing modes are refused with a reason."""
AP_ARMABLE = frozenset({0, 2, 4, 5, 16})
"""ArduCopter modes that allow arming from a GCS (``Mode::allows_arming``; AUTO only with AUTO_OPTIONS bit 0)."""


def ap_mode_name(num: int) -> str:
    return AP_MODES.get(num, f"Mode({num})")


def mode_name(px4: bool, main: int, sub: int = 0) -> str:
    """The mode's GCS name for either flavour."""
    return px4_mode_name(main, sub) if px4 else ap_mode_name(main)


# ---- denials ---------------------------------------------------------------------------------------
class Denial:
    """A refused command: the MAV_RESULT (COMMAND_ACK) and the STATUSTEXT that says why."""

    __slots__ = ("result", "text", "severity")

    def __init__(self, result: int, text: str, severity: int) -> None:
        self.result, self.text, self.severity = result, text, severity

    def __repr__(self) -> str:
        return f"Denial({self.result}, {self.text!r})"


# MAV_RESULT / MAV_SEVERITY numbers (common.xml), kept here so this module needs no dialect
_TEMP, _DENIED, _UNSUP, _FAILED = 1, 2, 3, 4
_CRIT, _WARN, _INFO = 2, 4, 6

# key -> (px4 (result, text, severity), ardupilot (result, text, severity)); {…} filled by denial()
_DENIALS: dict[str, tuple[tuple[int, str, int], tuple[int, str, int]]] = {
    "arm_flying": ((_DENIED, "Arming denied: already flying", _CRIT), (_FAILED, "Arm: Vehicle is flying", _CRIT)),
    "arm_mode": ((_DENIED, "Arming denied: not armable in {mode} mode", _CRIT), (_FAILED, "Arm: {mode} mode not armable", _CRIT)),
    "arm_unsupported_mode": ((_DENIED, "Arming denied: {mode} not flown by this SITL", _CRIT), (_FAILED, "Arm: {mode} mode not flown by this SITL", _CRIT)),
    "arm_no_fix": ((_TEMP, "Arming denied: Resolve system health failures first", _CRIT), (_FAILED, "Arm: Need Position Estimate", _CRIT)),
    "arm_no_home": ((_TEMP, "Arming denied: Resolve system health failures first", _CRIT), (_FAILED, "Arm: AHRS: waiting for home", _CRIT)),
    "arm_param": ((_DENIED, "Unsupported ARM_DISARM param: {value:.3f}", _CRIT), (_UNSUP, "Arm: unsupported ARM_DISARM param {value:g}", _CRIT)),
    "disarm_flying": ((_DENIED, "Disarming denied: not landed", _CRIT), (_FAILED, "Disarm: Vehicle is flying", _CRIT)),
    "takeoff_disarmed": ((_DENIED, "Takeoff denied: disarmed", _CRIT), (_FAILED, "Takeoff: Vehicle not armed", _WARN)),
    "takeoff_mode": ((_DENIED, "Takeoff denied: mode {mode}", _CRIT), (_FAILED, "Takeoff: not supported in {mode}", _WARN)),
    "takeoff_flying": ((_DENIED, "Takeoff denied: already flying", _CRIT), (_FAILED, "Takeoff: already flying", _WARN)),
    "takeoff_alt": ((_DENIED, "Takeoff denied: altitude {alt} m out of range", _CRIT), (_FAILED, "Takeoff: altitude {alt} m out of range", _WARN)),
    "mode_unavailable": ((_TEMP, "Switching to {mode} is currently not available", _CRIT), (_FAILED, "Mode change to {mode} failed: {why}", _WARN)),
    "mode_unknown": ((_UNSUP, "Unknown mode {mode}", _CRIT), (_UNSUP, "No such mode {mode}", _WARN)),
    "mode_no_mission": ((_TEMP, "Switching to Mission is currently not available", _CRIT), (_FAILED, "Mode change to AUTO failed: init failed", _WARN)),
    "start_no_mission": ((_DENIED, "Mission start denied! No valid mission", _CRIT), (_FAILED, "Mode change to AUTO failed: init failed", _WARN)),
    "mode_no_takeoff": ((_TEMP, "Mission start denied! First item is not a takeoff", _CRIT), (_FAILED, "Auto: Missing Takeoff Cmd", _CRIT)),
    "no_offboard": ((_TEMP, "Switching to Offboard is currently not available", _CRIT), (_FAILED, "Mode change to GUIDED failed: no target", _WARN)),
    "reposition_disarmed": ((_DENIED, "Reposition denied: disarmed", _CRIT), (_FAILED, "Reposition: Vehicle not armed", _WARN)),
    "reposition_mode": ((_DENIED, "Reposition denied: mode {mode}", _CRIT), (_FAILED, "Reposition: not in GUIDED (flags 0)", _WARN)),
    "bad_location": ((_DENIED, "Command denied: location out of range", _CRIT), (_DENIED, "Command: location out of range", _WARN)),
    "bad_param": ((_DENIED, "Command {cmd} denied: invalid parameter", _CRIT), (_DENIED, "Command {cmd}: invalid parameter", _WARN)),
    "unsupported": ((_UNSUP, "Command {cmd} not supported by this SITL", _INFO), (_UNSUP, "Command {cmd} not supported by this SITL", _INFO)),
    "speed": ((_DENIED, "Change speed denied: invalid speed or type", _CRIT), (_FAILED, "Change speed: invalid speed or type", _WARN)),
    "interval": ((_FAILED, "Message {mid} has no stream here", _INFO), (_DENIED, "No ap_message for mavlink id ({mid})", _INFO)),
}


def denial(key: str, px4: bool, **fmt: object) -> Denial:
    """The :class:`Denial` for situation ``key`` in the flavour's wording (``fmt`` fills ``{mode}``...)."""
    result, text, sev = _DENIALS[key][0 if px4 else 1]
    return Denial(result, text.format(**fmt), sev)
