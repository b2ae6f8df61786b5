"""The SITL swarm: MAVLink vehicle state machines over one batched physics step.

No sockets here. :class:`Swarm` owns the state of all N vehicles as tensors
(batch dimension = vehicle) and steps them together with
:func:`sim.physics.integrate` / :func:`sim.physics.contact_forces`;
:class:`Vehicle` is one vehicle's MAVLink behaviour (modes, commands,
setpoints, stream scheduling). Both are driven by plain calls that tests make
directly:

- ``swarm.handle(i, msg, now) -> [msg, ...]``: a decoded MAVLink message
  received by vehicle index ``i`` at simulated time ``now`` (s); returns the
  replies (COMMAND_ACK, requested messages...).
- ``swarm.tick(now) -> [(i, msg), ...]``: advance physics to ``now`` and
  return the telemetry due (HEARTBEAT, SYS_STATUS, GLOBAL_POSITION_INT,
  LOCAL_POSITION_NED, ATTITUDE, HOME_POSITION, EXTENDED_SYS_STATE,
  SWARM_PEER_REPORT).

Messages are pymavlink message objects of the swarmguard dialect (see
:mod:`sim.sitl.dialect`); the network edge (:mod:`sim.sitl.net`) encodes them
with one ``MAVLink`` object per vehicle (sysid i+1, compid 1).

Control: every vehicle tracks a commanded velocity
``v_cmd = vel_ff + gain * (target - pos)`` (per axis; gain 0 = pure velocity),
speed-limited, with a dead-beat velocity loop limited to ``max_accel_m_s2``
producing the force fed to ``integrate`` (plus soft contact forces between
vehicles). Disarmed vehicles in the air fall; the ground (down = 0) stops them.
"""

from __future__ import annotations

import json
import math
from dataclasses import fields, is_dataclass
from typing import Any

import torch
from torch import Tensor

from sim import physics
from sim.sitl import dialect
from sim.sitl.config import SitlConfig
from sim.sitl.geo import ned_to_geodetic

__all__ = ["Swarm", "Vehicle", "COUNTER_NAMES", "px4_custom_mode"]

m = dialect.load()

# ---- modes ------------------------------------------------------------------
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_RTL, PX4_AUTO_LAND = 1, 2, 3, 4, 5, 6
AP_STABILIZE, AP_ALT_HOLD, AP_AUTO, AP_GUIDED, AP_LOITER, AP_RTL, AP_LAND, AP_POSHOLD, AP_BRAKE = 0, 2, 3, 4, 5, 6, 9, 16, 17


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT.custom_mode: ``main << 16 | sub << 24``."""
    return (main << 16) | (sub << 24)


# ---- control phases (per-vehicle int tensor) ---------------------------------
IDLE, HOLD, SETPOINT, TAKEOFF, LAND, RTL = 0, 1, 2, 3, 4, 5

# type_mask bits of SET_POSITION_TARGET_*
_IGN_POS = (1, 2, 4)
_IGN_VEL = (8, 16, 32)
_IGN_ACC = 64 | 128 | 256
_FORCE = 512
_IGN_YAW = 1024
_IGN_YAW_RATE = 2048

COUNTER_NAMES = (
    "rx_messages",
    "rx_unknown_target",
    "rx_nan",
    "rx_bad_setpoint",
    "rx_setpoint_ignored",
    "rx_unhandled",
    "commands",
    "commands_unsupported",
    "offboard_failsafes",
    "tx_messages",
)
"""Per-vehicle counters kept by the state machine (the network edge adds its own)."""

_ACK = m.MAV_RESULT_ACCEPTED
_TEMP_REJECTED = m.MAV_RESULT_TEMPORARILY_REJECTED
_DENIED = m.MAV_RESULT_DENIED
_UNSUPPORTED = m.MAV_RESULT_UNSUPPORTED
_FAILED = m.MAV_RESULT_FAILED

# streams a vehicle schedules: msg id -> name of the config rate that sets its default
_STREAMS = {
    m.MAVLINK_MSG_ID_HEARTBEAT: "heartbeat_rate_hz",
    m.MAVLINK_MSG_ID_SYS_STATUS: "status_rate_hz",
    m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "status_rate_hz",
    m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "telemetry_rate_hz",
    m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "telemetry_rate_hz",
    m.MAVLINK_MSG_ID_ATTITUDE: "telemetry_rate_hz",
    m.MAVLINK_MSG_ID_HOME_POSITION: "home_rate_hz",
}


_STREAM_IDS = tuple(_STREAMS)
_STREAM_COL = {mid: k for k, mid in enumerate(_STREAM_IDS)}


def _default_interval(cfg: SitlConfig, mid: int) -> float:
    rate = getattr(cfg, _STREAMS[mid])
    return 1.0 / rate if rate > 0 else math.inf


def _is_finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


class Vehicle:
    """One vehicle's MAVLink behaviour. Created by :class:`Swarm`; state lives in the swarm's tensors row ``index``."""

    def __init__(self, swarm: "Swarm", index: int) -> None:
        self.swarm = swarm
        self.cfg = swarm.cfg
        self.index = index
        self.sysid = index + 1
        self.px4 = self.cfg.autopilot == "px4"
        self.armed = False
        self.main_mode = PX4_MAIN_AUTO if self.px4 else AP_STABILIZE
        self.sub_mode = PX4_AUTO_LOITER if self.px4 else 0
        self.last_setpoint_t = -math.inf
        self.pending: tuple[tuple[float, float, float], tuple[float, float, float], tuple[bool, bool, bool], tuple[bool, bool, bool], float | None] | None = None
        self.yaw_rad = 0.0
        self.takeoff_alt_m = self.cfg.takeoff_alt_m
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)
        self.unhandled_types: dict[str, int] = {}
        """Message types received but not acted on, with counts (diagnostics)."""
        self.params = self._default_params()

    # ---- mode helpers ---------------------------------------------------------
    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode for the current flight mode."""
        if self.px4:
            return px4_custom_mode(self.main_mode, self.sub_mode if self.main_mode == PX4_MAIN_AUTO else 0)
        return self.main_mode

    @property
    def offboard(self) -> bool:
        """True in the setpoint-driven mode (PX4 OFFBOARD, ArduPilot GUIDED)."""
        return self.main_mode == (PX4_MAIN_OFFBOARD if self.px4 else AP_GUIDED)

    @property
    def phase(self) -> int:
        return int(self.swarm.phase[self.index])

    def _set_phase(self, phase: int) -> None:
        self.swarm.phase[self.index] = phase

    def _hold_here(self) -> None:
        """Hold at the braking stop point (as PX4 Hold / ArduCopter's stopping point): pos + v |v| / (2 max_accel)."""
        s, i = self.swarm, self.index
        v = s.vel[i]
        s.target[i] = s.pos[i] + v * (torch.linalg.vector_norm(v) / (2.0 * self.cfg.max_accel_m_s2))
        s.target[i, 2] = torch.clamp(s.target[i, 2], max=0.0)  # never a stop point below the ground
        s.vel_ff[i] = 0.0
        s.gain[i] = self.cfg.position_gain_1_s
        self._set_phase(HOLD if s.airborne(i) else IDLE)

    def _enter_land(self) -> None:
        s, i = self.swarm, self.index
        s.target[i] = s.pos[i]
        s.gain[i] = torch.tensor([self.cfg.position_gain_1_s, self.cfg.position_gain_1_s, 0.0], dtype=s.dtype, device=s.device)
        s.vel_ff[i] = torch.tensor([0.0, 0.0, self.cfg.land_speed_m_s], dtype=s.dtype, device=s.device)
        self._set_phase(LAND)

    def _enter_rtl(self) -> None:
        s, i = self.swarm, self.index
        tgt = s.spawn[i].clone()
        tgt[2] = min(float(s.pos[i, 2]), -self.cfg.takeoff_alt_m)
        s.target[i] = tgt
        s.vel_ff[i] = 0.0
        s.gain[i] = self.cfg.position_gain_1_s
        self._set_phase(RTL)

    def _enter_takeoff(self, alt_m: float) -> None:
        s, i = self.swarm, self.index
        tgt = s.pos[i].clone()
        tgt[2] = float(s.spawn[i, 2]) - alt_m
        s.target[i] = tgt
        s.vel_ff[i] = 0.0
        s.gain[i] = self.cfg.position_gain_1_s
        self._set_phase(TAKEOFF)

    def set_mode(self, main: int, sub: int, now: float) -> int:
        """Switch flight mode; returns a MAV_RESULT."""
        if self.px4:
            if main == PX4_MAIN_OFFBOARD:
                if now - self.last_setpoint_t > self.cfg.offboard_timeout or self.pending is None:
                    return _TEMP_REJECTED  # PX4: offboard needs a live setpoint stream
                self.main_mode, self.sub_mode = main, 0
                self._apply_setpoint(*self.pending)
                return _ACK
            if main == PX4_MAIN_AUTO:
                if sub in (0, PX4_AUTO_LOITER, PX4_AUTO_READY, PX4_AUTO_MISSION):
                    self.main_mode, self.sub_mode = main, PX4_AUTO_LOITER
                    self._hold_here()
                elif sub == PX4_AUTO_TAKEOFF:
                    if not self.armed:
                        return _TEMP_REJECTED
                    self.main_mode, self.sub_mode = main, sub
                    self._enter_takeoff(self.takeoff_alt_m)
                elif sub == PX4_AUTO_LAND:
                    self.main_mode, self.sub_mode = main, sub
                    self._enter_land()
                elif sub == PX4_AUTO_RTL:
                    self.main_mode, self.sub_mode = main, sub
                    self._enter_rtl()
                else:
                    return _UNSUPPORTED
                return _ACK
            if main in (PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_STABILIZED, PX4_MAIN_ACRO):
                self.main_mode, self.sub_mode = main, 0
                self._hold_here()  # no RC input: hold where it is
                return _ACK
            return _UNSUPPORTED
        # ArduCopter
        if main == AP_GUIDED:
            self.main_mode = main
            self._hold_here()
            return _ACK
        if main in (AP_STABILIZE, AP_ALT_HOLD, AP_LOITER, AP_POSHOLD, AP_BRAKE, AP_AUTO):
            self.main_mode = main
            self._hold_here()
            return _ACK
        if main == AP_LAND:
            self.main_mode = main
            self._enter_land()
            return _ACK
        if main == AP_RTL:
            self.main_mode = main
            self._enter_rtl()
            return _ACK
        return _UNSUPPORTED

    # ---- message handling -------------------------------------------------------
    def handle(self, msg: Any, now: float) -> list[Any]:
        """React to one received MAVLink message; returns the replies. Never raises on bad content."""
        self.counters["rx_messages"] += 1
        mid = msg.get_msgId()
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, self.sysid):
            self.counters["rx_unknown_target"] += 1
            return []
        tcomp = getattr(msg, "target_component", None)
        if tcomp is not None and tcomp not in (0, 1) and mid != m.MAVLINK_MSG_ID_COMMAND_ACK:
            self.counters["rx_unknown_target"] += 1
            return []
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            return []
        if mid == m.MAVLINK_MSG_ID_COMMAND_LONG:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            return self._command(msg.command, p, now, msg, False)
        if mid == m.MAVLINK_MSG_ID_COMMAND_INT:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            return self._command(msg.command, p, now, msg, True)
        if mid == m.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            return self._setpoint_local(msg, now)
        if mid == m.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT:
            return self._setpoint_global(msg, now)
        if mid == m.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:
                return [m.MAVLink_timesync_message(int(round(self.swarm.sim_time * 1e9)), msg.ts1)]
            return []
        if mid == m.MAVLINK_MSG_ID_PING:
            if msg.target_system == 0 and msg.target_component == 0:  # a ping request: answer it
                return [m.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())]
            return []
        if mid == m.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            return [self._param_value(k) for k in range(len(self.params))]
        if mid == m.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            names = list(self.params)
            pid = _param_name(msg.param_id)
            if 0 <= msg.param_index < len(names):
                return [self._param_value(msg.param_index)]
            if pid in self.params:
                return [self._param_value(names.index(pid))]
            return []
        if mid == m.MAVLINK_MSG_ID_PARAM_SET:
            return self._param_set(msg)
        if mid == m.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            return [m.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type)]
        if mid in (m.MAVLINK_MSG_ID_SYSTEM_TIME, m.MAVLINK_MSG_ID_COMMAND_ACK, m.MAVLINK_MSG_ID_REQUEST_DATA_STREAM):
            if mid == m.MAVLINK_MSG_ID_REQUEST_DATA_STREAM:
                return self._request_data_stream(msg)
            return []
        self.counters["rx_unhandled"] += 1
        t = msg.get_type()
        self.unhandled_types[t] = self.unhandled_types.get(t, 0) + 1
        return []

    def _ack(self, msg: Any, command: int, result: int) -> Any:
        return m.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _command(self, cmd: int, p: tuple[float, ...], now: float, msg: Any, is_int: bool) -> list[Any]:
        self.counters["commands"] += 1
        s, i = self.swarm, self.index
        out: list[Any] = []
        if cmd == m.MAV_CMD_COMPONENT_ARM_DISARM:
            if not _is_finite(p[0]) or p[0] not in (0.0, 1.0):
                self.counters["rx_nan"] += 0 if _is_finite(p[0]) else 1
                return [self._ack(msg, cmd, _DENIED)]
            force = p[1] == 21196.0
            if p[0] == 1.0:
                if not self.armed:
                    if s.airborne(i) and not force:
                        return [self._ack(msg, cmd, _DENIED)]
                    self.armed = True
                    s.armed[i] = True
                    if self.offboard and self.pending is not None:
                        self._apply_setpoint(*self.pending)  # armed in OFFBOARD/GUIDED: follow the live setpoint
                    else:
                        self._hold_here()
                    out.append(self.home_position(now))
            else:
                if self.armed:
                    if s.airborne(i) and not force:
                        return [self._ack(msg, cmd, _DENIED)]
                    self._disarm()
            return [self._ack(msg, cmd, _ACK), *out]
        if cmd == m.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return [self._ack(msg, cmd, _DENIED)]
            alt = p[6]
            if not _is_finite(alt):
                alt_m = self.takeoff_alt_m
            elif self.px4:
                # PX4: param7 is AMSL; below home it falls back to MIS_TAKEOFF_ALT (as PX4's commander does)
                home_amsl = self.cfg.home_alt_m - float(s.spawn[i, 2])
                alt_m = float(alt) - home_amsl if float(alt) > home_amsl + 0.1 else self.takeoff_alt_m
            else:
                alt_m = float(alt)  # ArduPilot: param7 above home
            if not 0.1 <= alt_m <= 1000.0:
                return [self._ack(msg, cmd, _DENIED)]
            if self.px4:
                self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF
            elif self.main_mode != AP_GUIDED:
                return [self._ack(msg, cmd, _FAILED)]  # ArduCopter: takeoff only in GUIDED
            self._enter_takeoff(alt_m)
            return [self._ack(msg, cmd, _ACK)]
        if cmd == m.MAV_CMD_NAV_LAND:
            r = self.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND, now) if self.px4 else self.set_mode(AP_LAND, 0, now)
            return [self._ack(msg, cmd, r)]
        if cmd == m.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            r = self.set_mode(PX4_MAIN_AUTO, PX4_AUTO_RTL, now) if self.px4 else self.set_mode(AP_RTL, 0, now)
            return [self._ack(msg, cmd, r)]
        if cmd == m.MAV_CMD_DO_SET_MODE:
            if not _is_finite(p[0], p[1], p[2]):
                self.counters["rx_nan"] += 1
                return [self._ack(msg, cmd, _DENIED)]
            if not int(p[0]) & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return [self._ack(msg, cmd, _UNSUPPORTED)]
            r = self.set_mode(int(p[1]), int(p[2]), now)
            return [self._ack(msg, cmd, r)]
        if cmd == m.MAV_CMD_REQUEST_MESSAGE:
            if not _is_finite(p[0]):
                self.counters["rx_nan"] += 1
                return [self._ack(msg, cmd, _DENIED)]
            reply = self.make_message(int(p[0]), now)
            if reply is None:
                return [self._ack(msg, cmd, _UNSUPPORTED)]
            return [self._ack(msg, cmd, _ACK), reply]
        if cmd in (m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, m.MAV_CMD_GET_HOME_POSITION):
            mid = m.MAVLINK_MSG_ID_AUTOPILOT_VERSION if cmd == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else m.MAVLINK_MSG_ID_HOME_POSITION
            return [self._ack(msg, cmd, _ACK), self.make_message(mid, now)]
        if cmd == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not _is_finite(p[0], p[1]):
                self.counters["rx_nan"] += 1
                return [self._ack(msg, cmd, _DENIED)]
            mid, us = int(p[0]), float(p[1])
            if mid not in _STREAM_COL:
                return [self._ack(msg, cmd, _UNSUPPORTED)]
            if us < 0:
                self.set_interval(mid, math.inf, now)
            elif us == 0:
                self.set_interval(mid, _default_interval(self.cfg, mid), now)
            else:
                self.set_interval(mid, max(us * 1e-6, 1e-3), now)
            return [self._ack(msg, cmd, _ACK)]
        if cmd == m.MAV_CMD_DO_CHANGE_SPEED:
            return [self._ack(msg, cmd, self._change_speed(p[0], p[1]))]
        self.counters["commands_unsupported"] += 1
        return [self._ack(msg, cmd, _UNSUPPORTED)]

    def _change_speed(self, kind: float, speed: float) -> int:
        """MAV_CMD_DO_CHANGE_SPEED: param1 SPEED_TYPE (0 air / 1 ground = horizontal, 2 climb, 3 descent),
        param2 m/s (-1 no change, -2 back to the default ``max_speed_m_s``); capped at ``max_speed_m_s``."""
        if not _is_finite(kind, speed):
            self.counters["rx_nan"] += 1
            return _DENIED
        if kind not in (0.0, 1.0, 2.0, 3.0) or not (speed > 0 or speed in (-1.0, -2.0)):
            return _DENIED
        if speed == -1.0:
            return _ACK
        col = 0 if kind <= 1.0 else int(kind) - 1
        cap = self.cfg.max_speed_m_s
        self.swarm.speed_limits[self.index, col] = cap if speed == -2.0 else min(float(speed), cap)
        return _ACK

    def speed_limit(self) -> tuple[float, float, float]:
        """Current (horizontal, climb, descent) speed limits, m/s."""
        return tuple(self.swarm.speed_limits[self.index].tolist())  # type: ignore[return-value]

    def set_interval(self, mid: int, interval_s: float, now: float) -> None:
        """Send stream ``mid`` every ``interval_s`` simulated seconds from ``now`` (inf = off)."""
        col = _STREAM_COL[mid]
        self.swarm.intervals[self.index, col] = interval_s
        self.swarm.next_due[self.index, col] = now

    def interval(self, mid: int) -> float:
        """Current interval of stream ``mid`` in seconds (inf = off)."""
        return float(self.swarm.intervals[self.index, _STREAM_COL[mid]])

    def _disarm(self) -> None:
        s, i = self.swarm, self.index
        self.armed = False
        s.armed[i] = False
        s.vel_ff[i] = 0.0
        s.gain[i] = 0.0
        self._set_phase(IDLE)
        if not self.px4 and self.main_mode in (AP_LAND, AP_RTL):
            self.main_mode = AP_LAND if self.main_mode == AP_LAND else AP_STABILIZE

    def _request_data_stream(self, msg: Any) -> list[Any]:
        rate = float(msg.req_message_rate)
        interval = (1.0 / rate if rate > 0 else math.inf) if msg.start_stop else math.inf
        for mid in (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, m.MAVLINK_MSG_ID_ATTITUDE):
            self.set_interval(mid, interval, self.swarm.sim_time)
        return []

    # ---- setpoints --------------------------------------------------------------
    def _parse_mask(self, mask: int) -> tuple[tuple[bool, bool, bool], tuple[bool, bool, bool], bool] | None:
        use_pos = tuple(not (mask & b) for b in _IGN_POS)
        use_vel = tuple(not (mask & b) for b in _IGN_VEL)
        if mask & _FORCE or not (any(use_pos) or any(use_vel)):
            return None  # force/acceleration-only setpoints are not supported
        return use_pos, use_vel, not (mask & _IGN_YAW)  # type: ignore[return-value]

    def _setpoint_local(self, msg: Any, now: float) -> list[Any]:
        parsed = self._parse_mask(msg.type_mask)
        if parsed is None:
            self.counters["rx_bad_setpoint"] += 1
            return []
        use_pos, use_vel, use_yaw = parsed
        pos = (msg.x, msg.y, msg.z)
        vel = (msg.vx, msg.vy, msg.vz)
        used = [pos[k] for k in range(3) if use_pos[k]] + [vel[k] for k in range(3) if use_vel[k]] + ([msg.yaw] if use_yaw else [])
        if not _is_finite(*used):
            self.counters["rx_nan"] += 1
            return []
        s, i = self.swarm, self.index
        frame = msg.coordinate_frame
        cur = s.pos[i].tolist()
        spawn = s.spawn[i].tolist()
        if frame in (m.MAV_FRAME_LOCAL_NED,):
            pos_sw = tuple(pos[k] + spawn[k] for k in range(3))
        elif frame in (m.MAV_FRAME_LOCAL_OFFSET_NED,):
            pos_sw = tuple(pos[k] + cur[k] for k in range(3))
        elif frame in (m.MAV_FRAME_BODY_NED, m.MAV_FRAME_BODY_OFFSET_NED, m.MAV_FRAME_BODY_FRD):
            c, sn = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            vel = (c * vel[0] - sn * vel[1], sn * vel[0] + c * vel[1], vel[2])
            rp = (c * pos[0] - sn * pos[1], sn * pos[0] + c * pos[1], pos[2])
            pos_sw = tuple(rp[k] + cur[k] for k in range(3))  # ArduCopter: rotated by yaw, from the current position
        else:
            self.counters["rx_bad_setpoint"] += 1
            return []
        return self._accept_setpoint(pos_sw, vel, use_pos, use_vel, msg.yaw if use_yaw else None, now)

    def _setpoint_global(self, msg: Any, now: float) -> list[Any]:
        parsed = self._parse_mask(msg.type_mask)
        if parsed is None:
            self.counters["rx_bad_setpoint"] += 1
            return []
        use_pos, use_vel, use_yaw = parsed
        vel = (msg.vx, msg.vy, msg.vz)
        used = ([msg.alt] if use_pos[2] else []) + [vel[k] for k in range(3) if use_vel[k]] + ([msg.yaw] if use_yaw else [])
        if not _is_finite(*used):
            self.counters["rx_nan"] += 1
            return []
        if (use_pos[0] or use_pos[1]) and not (abs(msg.lat_int) <= 900_000_000 and abs(msg.lon_int) <= 1_800_000_000):
            self.counters["rx_bad_setpoint"] += 1  # latitude beyond +-90 deg / longitude beyond +-180 deg
            return []
        from sim.sitl.geo import geodetic_to_ned

        c = self.cfg
        frame = msg.coordinate_frame
        if frame in (m.MAV_FRAME_GLOBAL_INT, m.MAV_FRAME_GLOBAL):
            alt_amsl = msg.alt
        elif frame in (m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_FRAME_GLOBAL_RELATIVE_ALT, m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, m.MAV_FRAME_GLOBAL_TERRAIN_ALT):
            alt_amsl = c.home_alt_m - float(self.swarm.spawn[self.index, 2]) + msg.alt
        else:
            self.counters["rx_bad_setpoint"] += 1
            return []
        pos_sw = geodetic_to_ned(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt_amsl, c.home_lat_deg, c.home_lon_deg, c.home_alt_m)
        return self._accept_setpoint(pos_sw, vel, use_pos, use_vel, msg.yaw if use_yaw else None, now)

    def _accept_setpoint(self, pos_sw, vel, use_pos, use_vel, yaw, now: float) -> list[Any]:
        if any(use_pos):
            cur = self.swarm.pos[self.index].tolist()
            tgt = [float(pos_sw[k]) if use_pos[k] else cur[k] for k in range(3)]
            if not math.hypot(*tgt) <= self.cfg.max_distance_m:  # absurd target (3e38, antipode...): drop, count
                self.counters["rx_bad_setpoint"] += 1
                return []
        sp = (tuple(pos_sw), tuple(vel), use_pos, use_vel, yaw)
        if self.px4:
            self.pending = sp  # PX4 keeps the latest setpoint even outside offboard
            self.last_setpoint_t = now
            self.swarm.last_setpoint_t[self.index] = now
            if self.offboard:
                self._apply_setpoint(*sp)
            return []
        if not self.offboard:
            self.counters["rx_setpoint_ignored"] += 1  # ArduPilot ignores them outside GUIDED
            return []
        self.last_setpoint_t = now
        self.swarm.last_setpoint_t[self.index] = now
        self.pending = sp
        self._apply_setpoint(*sp)
        return []

    def _apply_setpoint(self, pos_sw, vel, use_pos, use_vel, yaw) -> None:
        s, i, kp = self.swarm, self.index, self.cfg.position_gain_1_s
        cur = s.pos[i].tolist()
        target, ff, gain = [], [], []
        for k in range(3):
            if use_pos[k]:
                target.append(pos_sw[k])
                gain.append(kp)
            else:
                target.append(cur[k])
                gain.append(0.0 if use_vel[k] else kp)  # neither: hold this axis
            ff.append(vel[k] if use_vel[k] else 0.0)
        s.target[i] = torch.tensor(target, dtype=s.dtype, device=s.device)
        s.vel_ff[i] = torch.tensor(ff, dtype=s.dtype, device=s.device)
        s.gain[i] = torch.tensor(gain, dtype=s.dtype, device=s.device)
        if yaw is not None:
            self.yaw_rad = math.remainder(float(yaw), 2 * math.pi)
        # PX4: offboard needs the setpoint stream whatever it holds; ArduCopter's GUID_TIMEOUT applies to
        # velocity (and acceleration) targets only: a position target is kept until reached
        s.sp_timeout[i] = self.px4 or any(use_vel)
        self._set_phase(SETPOINT)

    # ---- events from the physics tick --------------------------------------------
    def on_takeoff_done(self) -> None:
        if self.px4:
            self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_LOITER
        self._set_phase(HOLD)  # keep holding the takeoff target

    def on_rtl_home(self) -> None:
        self._enter_land()
        if self.px4:
            self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_LAND

    def on_landed(self) -> None:
        self._disarm()  # PX4 and ArduPilot disarm on landing

    def on_offboard_loss(self) -> None:
        self.counters["offboard_failsafes"] += 1
        sp, self.pending = self.pending, None
        if self.px4:
            self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_LOITER  # failsafe: Hold
            self._hold_here()
            return
        # ArduCopter stays in GUIDED: velocity targets are zeroed (GUID_TIMEOUT); a position part is kept
        if sp is not None and any(sp[2]):
            s, i, kp = self.swarm, self.index, self.cfg.position_gain_1_s
            keep = torch.tensor(sp[2], dtype=torch.bool, device=s.device)
            v = s.vel[i]
            stop = s.pos[i] + v * (torch.linalg.vector_norm(v) / (2.0 * self.cfg.max_accel_m_s2))
            s.target[i] = torch.where(keep, s.target[i], stop)
            s.vel_ff[i] = 0.0
            s.gain[i] = kp
            s.sp_timeout[i] = False  # flies on to the position target, no further timeout
            return
        self._hold_here()  # velocity-only: stops

    # ---- params ----------------------------------------------------------------------
    def _default_params(self) -> dict[str, float]:
        if self.px4:
            return {"MAV_SYS_ID": float(self.sysid), "MIS_TAKEOFF_ALT": self.cfg.takeoff_alt_m, "COM_OF_LOSS_T": self.cfg.offboard_timeout, "MPC_XY_VEL_MAX": self.cfg.max_speed_m_s, "MPC_LAND_SPEED": self.cfg.land_speed_m_s}
        return {"SYSID_THISMAV": float(self.sysid), "GUID_TIMEOUT": self.cfg.offboard_timeout, "WPNAV_SPEED": self.cfg.max_speed_m_s * 100, "LAND_SPEED": self.cfg.land_speed_m_s * 100}

    def _param_value(self, k: int) -> Any:
        name = list(self.params)[k]
        return m.MAVLink_param_value_message(name.encode(), float(self.params[name]), m.MAV_PARAM_TYPE_REAL32, len(self.params), k)

    def _param_set(self, msg: Any) -> list[Any]:
        name = _param_name(msg.param_id)
        if name not in self.params or not _is_finite(msg.param_value):
            if not _is_finite(msg.param_value):
                self.counters["rx_nan"] += 1
            return []
        if name in ("MAV_SYS_ID", "SYSID_THISMAV"):
            return [self._param_value(list(self.params).index(name))]  # read-only here
        val = float(msg.param_value)
        if name == "MIS_TAKEOFF_ALT":
            if not 0.1 <= val <= 1000:
                return [self._param_value(list(self.params).index(name))]
            self.takeoff_alt_m = val
        self.params[name] = val
        return [self._param_value(list(self.params).index(name))]

    # ---- telemetry ---------------------------------------------------------------
    def heartbeat(self) -> Any:
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.offboard or (self.px4 and self.main_mode == PX4_MAIN_AUTO) or (not self.px4 and self.main_mode in (AP_AUTO, AP_RTL, AP_LAND)):
            base |= m.MAV_MODE_FLAG_GUIDED_ENABLED | m.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
        status = m.MAV_STATE_ACTIVE if self.armed else m.MAV_STATE_STANDBY
        ap = m.MAV_AUTOPILOT_PX4 if self.px4 else m.MAV_AUTOPILOT_ARDUPILOTMEGA
        return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, ap, base, self.custom_mode, status, 3)

    def home_position(self, now: float) -> Any:
        s, i, c = self.swarm, self.index, self.cfg
        lat, lon, alt = ned_to_geodetic(s.spawn[i], c.home_lat_deg, c.home_lon_deg, c.home_alt_m)
        return m.MAVLink_home_position_message(int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), int(round(float(alt) * 1000)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(round(s.sim_time * 1e6)))

    def make_message(self, mid: int, now: float) -> Any | None:
        """Build message ``mid`` from the current state (for REQUEST_MESSAGE); None if not supported."""
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if mid == m.MAVLINK_MSG_ID_HOME_POSITION:
            return self.home_position(now)
        if mid == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            )
            ver = (1 << 24) | (15 << 16) | (0 << 8) | 255 if self.px4 else (4 << 24) | (6 << 16) | (0 << 8) | 255
            return m.MAVLink_autopilot_version_message(caps, ver, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5347000000000000 + self.sysid)
        if mid in _STREAM_COL:
            snap = self.swarm.snapshot()
            return self.swarm._telemetry(self.index, mid, now, snap)
        return None


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


class Swarm:
    """All vehicles of one SITL run: batched state + per-vehicle MAVLink state machines.

    Tensors (float64, CPU, batch dimension = vehicle ``N``):
    ``pos``/``vel`` ``(N, 3)`` NED metres / m/s in the swarm frame (origin = home);
    ``spawn`` ``(N, 3)`` each vehicle's local-frame origin; ``target``/``vel_ff``/
    ``gain`` ``(N, 3)`` the control law; ``armed`` ``(N,)`` bool; ``phase`` ``(N,)`` int;
    ``last_setpoint_t`` ``(N,)``; ``intervals``/``next_due`` ``(N, S)`` the telemetry
    schedule of S streams (seconds, inf = off); ``landmarks`` ``(M, 3)``.
    Per-tick work (control, physics, events, the schedule, peer sensing and attacks)
    is batched; Python runs per message built and per event that fires.
    """

    dtype = torch.float64

    def __init__(self, cfg: SitlConfig, *, generator: torch.Generator | None = None, truth_log: Any = None, device: torch.device | str = "cpu") -> None:
        """``generator``: the swarm's RNG (sensor noise, attacks; default seeded with ``cfg.seed``, on ``device``);
        ``truth_log``: a text stream for the JSON-lines truth log; ``device``: where the state tensors live."""
        self.cfg = cfg
        self.device = torch.device(device)
        n = cfg.n_vehicles
        self.n = n
        self.generator = generator if generator is not None else torch.Generator(device=self.device).manual_seed(cfg.seed)
        if cfg.spawn_ned_m is not None:
            spawn = torch.tensor(cfg.spawn_ned_m, dtype=self.dtype, device=self.device)
        else:
            cols = math.ceil(math.sqrt(n))
            idx = torch.arange(n, device=self.device)
            rows, colsi = idx // cols, idx % cols
            off = (cols - 1) / 2.0
            spawn = torch.stack([(rows.to(self.dtype) - off) * cfg.spawn_spacing_m, (colsi.to(self.dtype) - off) * cfg.spawn_spacing_m, torch.zeros(n, dtype=self.dtype, device=self.device)], dim=-1)
        self.spawn = spawn
        self.pos = spawn.clone()
        self.vel = torch.zeros(n, 3, dtype=self.dtype, device=self.device)
        self.target = spawn.clone()
        self.vel_ff = torch.zeros(n, 3, dtype=self.dtype, device=self.device)
        self.gain = torch.zeros(n, 3, dtype=self.dtype, device=self.device)
        self.accel = torch.zeros(n, 3, dtype=self.dtype, device=self.device)
        self.armed = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.phase = torch.zeros(n, dtype=torch.int64, device=self.device)
        self.landmarks = torch.tensor(cfg.landmarks_ned_m, dtype=self.dtype, device=self.device).reshape(-1, 3)
        self.malicious = torch.zeros(1, n, dtype=torch.bool, device=self.device)
        for sid in cfg.byzantine:
            self.malicious[0, sid - 1] = True
        self.attack = cfg.attack
        if cfg.byzantine and self.attack is None:
            from sim.attacks import BiasAttack

            self.attack = BiasAttack()
        self.damping = 1.0 - (1.0 - cfg.damping) ** (cfg.physics_dt_s / physics.DT)
        self.sim_time = 0.0
        self.steps = 0
        self.report_cycles = 0
        self.next_report = 0.0
        self.time_skipped_s = 0.0
        # stream schedule (N, S): interval (s, inf = off) and next due time of every vehicle's streams
        self.intervals = torch.tensor([[_default_interval(cfg, mid) for mid in _STREAM_IDS]] * n, dtype=self.dtype, device=self.device)
        self.next_due = torch.zeros(n, len(_STREAM_IDS), dtype=self.dtype, device=self.device)
        self.last_setpoint_t = torch.full((n,), -math.inf, dtype=self.dtype, device=self.device)
        self.sp_timeout = torch.ones(n, dtype=torch.bool, device=self.device)
        """(N,) the active setpoint falls under the offboard-loss timeout (PX4: always; ArduCopter: velocity targets only)."""
        self.speed_limits = torch.full((n, 3), cfg.max_speed_m_s, dtype=self.dtype, device=self.device)
        """(N, 3) per-vehicle horizontal / climb / descent speed limits, m/s (MAV_CMD_DO_CHANGE_SPEED; <= max_speed_m_s)."""
        self.vehicles = [Vehicle(self, i) for i in range(n)]
        self.truth_log = truth_log
        if truth_log is not None:
            self._log({"kind": "header", "config": _jsonable(cfg), "malicious_sysids": list(cfg.byzantine), "attack": _jsonable(self.attack), "landmarks_ned_m": self.landmarks.tolist(), "spawn_ned_m": self.spawn.tolist()})

    # ---- helpers ------------------------------------------------------------------
    def airborne(self, i: int) -> bool:
        """True when vehicle index i is more than 5 cm above the ground."""
        return float(self.pos[i, 2]) < -0.05

    def counters(self) -> dict[str, int]:
        """Counters summed over all vehicles."""
        tot = dict.fromkeys(COUNTER_NAMES, 0)
        for v in self.vehicles:
            for k, val in v.counters.items():
                tot[k] += val
        return tot

    def handle(self, i: int, msg: Any, now: float) -> list[Any]:
        """Vehicle index ``i`` received ``msg`` at simulated time ``now``; returns its replies."""
        out = self.vehicles[i].handle(msg, now)
        self.vehicles[i].counters["tx_messages"] += len(out)
        return out

    # ---- physics ------------------------------------------------------------------
    def step_physics(self) -> None:
        """One batched physics step of ``physics_dt_s`` for all vehicles."""
        c = self.cfg
        dt = c.physics_dt_s
        v_cmd = self.vel_ff + self.gain * (self.target - self.pos)  # (N, 3)
        lim = self.speed_limits  # (N, 3): horizontal, up, down (DO_CHANGE_SPEED)
        hspeed = torch.linalg.vector_norm(v_cmd[:, :2], dim=-1, keepdim=True)
        v_cmd = torch.cat([v_cmd[:, :2] * torch.clamp(lim[:, :1] / torch.clamp(hspeed, min=1e-9), max=1.0),
                           torch.maximum(torch.minimum(v_cmd[:, 2:], lim[:, 2:]), -lim[:, 1:2])], dim=-1)
        speed = torch.linalg.vector_norm(v_cmd, dim=-1, keepdim=True)
        v_cmd = v_cmd * torch.clamp(c.max_speed_m_s / torch.clamp(speed, min=1e-9), max=1.0)
        # dead-beat velocity loop: the velocity change is limited to max_accel_m_s2; the
        # compensation of integrate's damping drag (vel * damping / dt) is not (it is what
        # keeps a multirotor at speed), so the commanded speed is reached up to max_speed_m_s
        dv = (v_cmd - self.vel) / dt
        dnorm = torch.linalg.vector_norm(dv, dim=-1, keepdim=True)
        acc = dv * torch.clamp(c.max_accel_m_s2 / torch.clamp(dnorm, min=1e-9), max=1.0) + self.vel * (self.damping / dt)
        grounded = self.pos[:, 2] >= -1e-6
        gravity = torch.tensor([0.0, 0.0, 9.81], dtype=self.dtype, device=self.device)
        # disarmed: motors off -> fall (the ground stops it); grounded & disarmed: nothing
        acc = torch.where(self.armed[:, None], acc, torch.where(grounded[:, None], torch.zeros_like(acc), gravity.expand_as(acc)))
        force = acc * c.mass_kg + physics.contact_forces(self.pos, c.vehicle_radius_m, True, contact_force=c.contact_force, contact_margin=c.contact_margin_m)
        pos, vel = physics.integrate(self.pos, self.vel, force, mass=c.mass_kg, damping=self.damping, dt=dt, max_speed=c.max_speed_m_s)
        below = pos[:, 2] > 0.0
        pos[:, 2] = torch.clamp(pos[:, 2], max=0.0)
        vel[:, 2] = torch.where(below, torch.clamp(vel[:, 2], max=0.0), vel[:, 2])
        vel = torch.where((~self.armed & (pos[:, 2] >= 0.0))[:, None], torch.zeros_like(vel), vel)
        self.accel = (vel - self.vel) / dt
        self.pos, self.vel = pos, vel
        self.sim_time += dt
        self.steps += 1

    def _events(self, now: float) -> None:
        """Phase transitions detected in batch; Python only for the vehicles where one fires."""
        err = torch.linalg.vector_norm(self.target - self.pos, dim=-1)
        herr = torch.linalg.vector_norm((self.target - self.pos)[:, :2], dim=-1)
        takeoff_done = (self.phase == TAKEOFF) & (err < 0.1)
        rtl_home = (self.phase == RTL) & (herr < 0.3)
        landed = (self.phase == LAND) & (self.pos[:, 2] >= -1e-3)
        for i in takeoff_done.nonzero().flatten().tolist():
            self.vehicles[i].on_takeoff_done()
        for i in rtl_home.nonzero().flatten().tolist():
            self.vehicles[i].on_rtl_home()
        for i in landed.nonzero().flatten().tolist():
            self.vehicles[i].on_landed()
        lost = (self.phase == SETPOINT) & self.sp_timeout & (now - self.last_setpoint_t > self.cfg.offboard_timeout)
        for i in lost.nonzero().flatten().tolist():
            if self.vehicles[i].offboard:
                self.vehicles[i].on_offboard_loss()

    def advance(self, now: float, max_steps: int = 1000) -> None:
        """Step physics until the swarm's time reaches ``now`` (at most ``max_steps``; the rest is skipped and counted)."""
        dt = self.cfg.physics_dt_s
        k = 0
        while self.sim_time + 0.5 * dt <= now:
            if k >= max_steps:
                self.time_skipped_s += now - self.sim_time
                self.sim_time = now
                break
            self.step_physics()
            k += 1

    # ---- telemetry ----------------------------------------------------------------
    def boot_ms(self) -> int:
        """``time_boot_ms`` of the current state: the simulated time physics has reached (a multiple of ``physics_dt_s``)."""
        return int(round(self.sim_time * 1000.0)) & 0xFFFFFFFF

    def snapshot(self) -> dict[str, list]:
        """Python lists of the state needed to build telemetry (one tensor->list conversion per tick)."""
        c = self.cfg
        lat, lon, alt = ned_to_geodetic(self.pos, c.home_lat_deg, c.home_lon_deg, c.home_alt_m)
        local = self.pos - self.spawn
        g = 9.81
        a = self.accel
        yaw = torch.tensor([v.yaw_rad for v in self.vehicles], dtype=self.dtype, device=self.device)
        cy, sy = torch.cos(yaw), torch.sin(yaw)
        a_fwd = a[:, 0] * cy + a[:, 1] * sy
        a_right = -a[:, 0] * sy + a[:, 1] * cy
        pitch = -torch.atan2(a_fwd, torch.full_like(a_fwd, g))
        roll = torch.atan2(a_right, torch.full_like(a_right, g))
        return {
            "lat_e7": torch.round(lat * 1e7).to(torch.int64).tolist(),
            "lon_e7": torch.round(lon * 1e7).to(torch.int64).tolist(),
            "alt_mm": torch.round(alt * 1000).to(torch.int64).tolist(),
            "rel_alt_mm": torch.round((self.spawn[:, 2] - self.pos[:, 2]) * 1000).to(torch.int64).tolist(),
            "vel_cm": torch.round(self.vel * 100).clamp(-32767, 32767).to(torch.int64).tolist(),
            "local": local.tolist(),
            "vel": self.vel.tolist(),
            "roll": roll.tolist(),
            "pitch": pitch.tolist(),
            "yaw": yaw.tolist(),
            "down": self.pos[:, 2].tolist(),
        }

    def _telemetry(self, i: int, mid: int, now: float, snap: dict[str, list]) -> Any:
        v = self.vehicles[i]
        tb = self.boot_ms()
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            return v.heartbeat()
        if mid == m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            vc = snap["vel_cm"][i]
            hdg = int(round(math.degrees(snap["yaw"][i]) * 100)) % 36000
            return m.MAVLink_global_position_int_message(tb, snap["lat_e7"][i], snap["lon_e7"][i], snap["alt_mm"][i], snap["rel_alt_mm"][i], vc[0], vc[1], vc[2], hdg)
        if mid == m.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, vv = snap["local"][i], snap["vel"][i]
            return m.MAVLink_local_position_ned_message(tb, p[0], p[1], p[2], vv[0], vv[1], vv[2])
        if mid == m.MAVLINK_MSG_ID_ATTITUDE:
            return m.MAVLink_attitude_message(tb, snap["roll"][i], snap["pitch"][i], snap["yaw"][i], 0.0, 0.0, 0.0)
        if mid == m.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (
                m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL | m.MAV_SYS_STATUS_SENSOR_3D_MAG
                | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | m.MAV_SYS_STATUS_SENSOR_GPS | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                | m.MAV_SYS_STATUS_AHRS | m.MAV_SYS_STATUS_SENSOR_BATTERY
            )
            return m.MAVLink_sys_status_message(sensors, sensors, sensors, 100, 16200, 500 if v.armed else 0, 100, 0, 0, 0, 0, 0, 0)
        if mid == m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            ph = v.phase
            if ph == TAKEOFF:
                landed = m.MAV_LANDED_STATE_TAKEOFF
            elif ph == LAND:
                landed = m.MAV_LANDED_STATE_LANDING
            elif snap["down"][i] < -0.05:
                landed = m.MAV_LANDED_STATE_IN_AIR
            else:
                landed = m.MAV_LANDED_STATE_ON_GROUND
            return m.MAVLink_extended_sys_state_message(m.MAV_VTOL_STATE_UNDEFINED, landed)
        if mid == m.MAVLINK_MSG_ID_HOME_POSITION:
            return v.home_position(now)
        return None

    def peer_reports(self, now: float) -> list[tuple[int, Any]]:
        """One report cycle: every vehicle's SWARM_PEER_REPORTs (vehicles incl. itself, then landmarks).

        Sensed relative positions (N, E, 3), E = N vehicles + M landmarks, are computed in
        batch; liars' absolute perceptions are corrupted with :func:`sim.attacks.apply_attack`
        on the horizontal plane in scenario units (x = east, y = north).
        """
        c = self.cfg
        n, mlm = self.n, self.landmarks.shape[0]
        ents = torch.cat([self.pos, self.landmarks], dim=0)  # (E, 3)
        true_rel = ents[None, :, :] - self.pos[:, None, :]  # (N, E, 3)
        sensed = true_rel
        if c.peer_noise_std_m > 0:
            sensed = sensed + c.peer_noise_std_m * torch.randn(sensed.shape, generator=self.generator, dtype=self.dtype, device=self.device)
            idx = torch.arange(n, device=self.device)
            sensed[idx, idx] = 0.0  # a vehicle knows it is where it is
        sent = sensed
        if self.attack is not None and bool(self.malicious.any()):
            from sim.attacks import apply_attack

            absn = sensed + self.pos[:, None, :]  # absolute NED perception
            xy = torch.stack([absn[..., 1], absn[..., 0]], dim=-1) / c.world_scale_m  # (N, E, 2) scenario units
            lied = apply_attack(xy[None], self.malicious, self.attack, self.generator, self.report_cycles, self_entity=torch.arange(n, device=self.device))[0]
            absn = absn.clone()
            absn[..., 1] = lied[..., 0] * c.world_scale_m
            absn[..., 0] = lied[..., 1] * c.world_scale_m
            sent = torch.where(self.malicious[0][:, None, None], absn - self.pos[:, None, :], sensed)
        dist = torch.linalg.vector_norm(true_rel, dim=-1)
        visible = dist <= c.sensing_range_m  # (N, E); self always (dist 0)
        self.report_cycles += 1
        if self.truth_log is not None:
            liars = self.malicious[0].nonzero().flatten().tolist()
            self._log({
                "kind": "state", "t": round(self.sim_time, 4), "pos_ned_m": self.pos.tolist(), "vel_ned_m_s": self.vel.tolist(),
                "armed": self.armed.tolist(),
                "lies": [{"sysid": j + 1, "true_rel_ned_m": true_rel[j].tolist(), "sent_rel_ned_m": sent[j].tolist()} for j in liars],
            })
        tb = self.boot_ms()
        sent_l = sent.tolist()
        vis_l = visible.tolist()
        out: list[tuple[int, Any]] = []
        kinds = ((m.SWARM_ENTITY_VEHICLE, 0, n, 1), (m.SWARM_ENTITY_LANDMARK, n, n + mlm, -n))
        for i in range(n):
            row, vis = sent_l[i], vis_l[i]
            for kind, lo, hi, id_off in kinds:
                ents_i = [e for e in range(lo, hi) if vis[e]]
                if not ents_i:
                    continue
                chunks = [ents_i[k:k + dialect.PEER_REPORT_MAX] for k in range(0, len(ents_i), dialect.PEER_REPORT_MAX)]
                for ci, ch in enumerate(chunks):
                    pad = dialect.PEER_REPORT_MAX - len(ch)
                    ids = [e + id_off for e in ch] + [0] * pad
                    north = [row[e][0] for e in ch] + [0.0] * pad
                    east = [row[e][1] for e in ch] + [0.0] * pad
                    down = [row[e][2] for e in ch] + [0.0] * pad
                    out.append((i, m.MAVLink_swarm_peer_report_message(tb, kind, ci, len(chunks), len(ch), ids, north, east, down)))
        return out

    def tick(self, now: float) -> list[tuple[int, Any]]:
        """Advance to simulated time ``now`` and return the messages due, as ``(vehicle index, msg)``."""
        self.advance(now)
        self._events(now)
        due = (self.next_due <= now) & torch.isfinite(self.intervals)  # (N, S)
        out: list[tuple[int, Any]] = []
        pairs = due.nonzero().tolist()
        if pairs:
            snap = self.snapshot()
            for i, k in pairs:
                msg = self._telemetry(i, _STREAM_IDS[k], now, snap)
                if msg is not None:
                    out.append((i, msg))
            # keep the phase; if we fell behind by more than one interval, resync
            nd = self.next_due + self.intervals
            self.next_due = torch.where(due, torch.where(nd > now, nd, now + self.intervals), self.next_due)
        if self.cfg.peer_report_rate_hz > 0 and now >= self.next_report:
            out.extend(self.peer_reports(now))
            iv = 1.0 / self.cfg.peer_report_rate_hz
            self.next_report = self.next_report + iv if self.next_report + iv > now else now + iv
        for i, _ in out:
            self.vehicles[i].counters["tx_messages"] += 1
        return out

    def _log(self, rec: dict) -> None:
        try:
            self.truth_log.write(json.dumps(rec, separators=(",", ":")) + "\n")
        except (OSError, ValueError):
            pass


def _jsonable(obj: Any) -> Any:
    """Plain JSON value for configs and attack models (dataclasses recursed, ``model`` kind added)."""
    if obj is None or isinstance(obj, (int, str, bool)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else str(obj)
    if is_dataclass(obj) and not isinstance(obj, type):
        d = {f.name: _jsonable(getattr(obj, f.name)) for f in fields(obj)}
        kind = getattr(obj, "kind", None)
        if isinstance(kind, str):
            d["model"] = kind
        return d
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    return repr(obj)
