"""The SITL swarm: MAVLink vehicle state machines over one batched physics step.

No sockets here. :class:`Swarm` owns the state of all N vehicles as tensors
(batch dimension = vehicle) and steps them together (guidance in
:meth:`Swarm.guidance`, physics in :func:`sim.sitl.dynamics.multirotor_step`);
:class:`Vehicle` is one vehicle's MAVLink behaviour (modes, commands, setpoints,
missions, parameters, stream scheduling). Both are driven by plain calls that
tests make directly:

- ``swarm.handle(i, msg, now) -> [msg, ...]``: a decoded MAVLink message
  received by vehicle index ``i`` at simulated time ``now`` (s); returns the
  replies (COMMAND_ACK, STATUSTEXT, mission items, requested messages...).
- ``swarm.tick(now) -> [(i, msg), ...]``: advance physics to ``now`` and
  return what is due (telemetry streams, events' STATUSTEXTs, mission
  re-requests, SWARM_PEER_REPORT cycles).

Messages are pymavlink message objects of the swarmguard dialect (see
:mod:`sim.sitl.dialect`); the network edge (:mod:`sim.sitl.net`) encodes them
with one ``MAVLink`` object per vehicle (sysid i+1, compid 1).

Control: every vehicle tracks a commanded velocity
``v_cmd = vel_ff + gain * (target - pos)`` (per axis; gain 0 = pure velocity),
limited by its speed limits (DO_CHANGE_SPEED) and those of the manoeuvre
(mission cruise speed, climb and descent speeds from the parameters); landings
descend with the flavour's two-stage profile; CIRCLE flies the circle. What a
mode does is in docs/sitl.md.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import fields, is_dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sim import physics
from sim.sitl import dialect, streams
from sim.sitl.config import SitlConfig
from sim.sitl.dynamics import limit_velocity, multirotor_step
from sim.sitl.flavours import AP_ARMABLE, AP_MODES, AP_SUPPORTED, PX4_NAV_NAMES, Denial, denial, mode_name, px4_custom_mode
from sim.sitl.geo import geodetic_to_ned, ned_to_geodetic
from sim.sitl.mission_protocol import DO_COMMANDS, NAV_COMMANDS, MissionItem, MissionProtocol
from sim.sitl.params import ParamTable

__all__ = ["Swarm", "Vehicle", "COUNTER_NAMES", "px4_custom_mode"]

m = dialect.load()

# ---- modes ------------------------------------------------------------------
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_RTL, PX4_AUTO_LAND = 1, 2, 3, 4, 5, 6
AP_STABILIZE, AP_ALT_HOLD, AP_AUTO, AP_GUIDED, AP_LOITER, AP_RTL, AP_CIRCLE, AP_LAND, AP_POSHOLD, AP_BRAKE = 0, 2, 3, 4, 5, 6, 7, 9, 16, 17
_AP_GUIDED_FLAG_MODES = frozenset({3, 4, 5, 6, 7, 16, 17, 19, 21, 23, 27})
"""ArduCopter modes whose HEARTBEAT has MAV_MODE_FLAG_GUIDED_ENABLED (``GCS_MAVLINK_Copter::base_mode``)."""
_AP_NO_RC_DESCEND = frozenset({AP_STABILIZE, AP_ALT_HOLD, AP_LOITER, AP_POSHOLD})
"""ArduCopter modes that follow the pilot's throttle: with no RC (throttle low) they descend and land."""

# ---- control phases (per-vehicle int tensor) ---------------------------------
IDLE, HOLD, SETPOINT, TAKEOFF, LAND, GOTO, CIRCLE = 0, 1, 2, 3, 4, 5, 6

# type_mask bits of SET_POSITION_TARGET_*
_IGN_POS = (1, 2, 4)
_IGN_VEL = (8, 16, 32)
_FORCE = 512
_IGN_YAW = 1024

COUNTER_NAMES = (
    "rx_messages",
    "rx_unknown_target",
    "rx_nan",
    "rx_bad_setpoint",
    "rx_setpoint_ignored",
    "rx_unhandled",
    "commands",
    "commands_unsupported",
    "commands_denied",
    "offboard_failsafes",
    "missions_uploaded",
    "statustexts",
    "tx_messages",
)
"""Per-vehicle counters kept by the state machine (the network edge adds its own)."""

_ACK = m.MAV_RESULT_ACCEPTED
_DENIED = m.MAV_RESULT_DENIED
_UNSUPPORTED = m.MAV_RESULT_UNSUPPORTED

_STREAM_IDS = tuple(getattr(m, f"MAVLINK_MSG_ID_{name}") for name in streams.STREAM_NAMES)
_STREAM_COL = {mid: k for k, mid in enumerate(_STREAM_IDS)}
_STREAM_BY_NAME = dict(zip(streams.STREAM_NAMES, _STREAM_IDS))

_LAND_DETECT_S = {"px4": 1.0, "ardupilot": 2.4}
"""Time on the ground before a landing is detected, per flavour (ArduCopter: LAND_DETECTOR_TRIGGER_SEC 1 s after its
motors reach their lower limit: measured 2.7 s from 0.15 m above the ground to the disarm on the real SITL, so 2.4 s on
the ground; PX4: see docs/sitl.md's fidelity table)."""
_FLOWN_ALT_M = 0.3
"""Above this the vehicle counts as having taken off since arming."""
_BIG = 1e9


def _is_finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


class Vehicle:
    """One vehicle's MAVLink behaviour. Created by :class:`Swarm`; state lives in the swarm's tensors row ``index``."""

    def __init__(self, swarm: "Swarm", index: int) -> None:
        self.swarm = swarm
        self.cfg = c = swarm.cfg
        self.index = index
        self.sysid = index + 1
        self.px4 = c.autopilot == "px4"
        self.armed = False
        self.main_mode = PX4_MAIN_AUTO if self.px4 else AP_STABILIZE
        self.sub_mode = PX4_AUTO_LOITER if self.px4 else 0
        self.last_setpoint_t = -math.inf
        self.pending: tuple | None = None
        self.yaw_rad = 0.0
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)
        self.unhandled_types: dict[str, int] = {}
        """Message types received but not acted on, with counts (diagnostics)."""
        self.outbox: list[Any] = []
        """Messages raised by events (STATUSTEXT, MISSION_CURRENT ...), sent with the next tick."""
        self.params = ParamTable(self.px4, self._param_overrides())
        self.mission = MissionProtocol(self.px4, self.home_geodetic, self.statustext, self._on_mission_change, max_distance_m=c.max_distance_m)
        self.nav: tuple | None = None
        """What the vehicle is flying beyond a plain phase: ("mission", seq, stage), ("rtl", stage), ("reposition",), ("land",)."""
        self.gps_fix = c.realism.gps_fix_delay_s <= 0.0
        self.home_set = self.gps_fix and c.realism.home_delay_s <= 0.0
        self.home_t = c.realism.gps_fix_delay_s + c.realism.home_delay_s
        self.arm_ready_t = c.realism.gps_fix_delay_s + c.realism.arming_delay_s
        self.auto_armed = False
        """ArduCopter's ``auto_armed``: set by a GUIDED takeoff, MISSION_START, raised throttle (RC override) or flight;
        until then an AUTO takeoff on the ground waits (the SITL's RC throttle is low, as ArduPilot SITL's)."""
        self._apply_params()

    # ---- parameters --------------------------------------------------------------------------
    def _param_overrides(self) -> dict[str, float]:
        c = self.cfg
        if self.px4:
            d = {"MAV_SYS_ID": self.sysid, "MIS_TAKEOFF_ALT": c.takeoff_alt_m, "COM_OF_LOSS_T": c.offboard_timeout, "MPC_XY_VEL_MAX": c.max_speed_m_s}
            if c.land_speed_m_s is not None:
                d["MPC_LAND_SPEED"] = c.land_speed_m_s
        else:
            d = {"MAV_SYSID": self.sysid, "GUID_TIMEOUT": c.offboard_timeout}
            if c.land_speed_m_s is not None:
                d["LAND_SPEED"] = round(c.land_speed_m_s * 100)
        d.update(c.params)
        return d

    def _apply_params(self) -> None:
        """Copy the parameters that steer the batched control into the swarm's tensors."""
        s, i, p = self.swarm, self.index, self.params
        if self.px4:
            slow, fast = p["MPC_LAND_SPEED"], p["MPC_Z_VEL_MAX_DN"]
            low, high = p["MPC_LAND_ALT2"], max(p["MPC_LAND_ALT1"], p["MPC_LAND_ALT2"])
            s.offboard_timeout[i] = p["COM_OF_LOSS_T"]
            prflt = p["COM_DISARM_PRFLT"]
        else:
            slow = p["LAND_SPEED"] / 100.0
            fast = (p["LAND_SPEED_HIGH"] or p["WPNAV_SPEED_DN"]) / 100.0
            low = high = p["LAND_ALT_LOW"] / 100.0
            s.offboard_timeout[i] = p["GUID_TIMEOUT"]
            prflt = p["DISARM_DELAY"]
        s.land_speed[i] = torch.tensor([slow, max(fast, slow), low, high], dtype=s.dtype, device=s.device)
        s.prflt_s[i] = prflt if prflt > 0 else math.inf

    @property
    def takeoff_alt_m(self) -> float:
        return self.params["MIS_TAKEOFF_ALT"] if self.px4 else self.cfg.takeoff_alt_m

    def cruise_m_s(self) -> tuple[float, float, float]:
        """(horizontal, climb, descent) speeds of autonomous flight (missions, RTL, reposition)."""
        p = self.params
        if self.px4:
            return p["MPC_XY_CRUISE"], p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"]
        return p["WPNAV_SPEED"] / 100.0, p["WPNAV_SPEED_UP"] / 100.0, p["WPNAV_SPEED_DN"] / 100.0

    # ---- mode helpers ---------------------------------------------------------
    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode for the current flight mode."""
        if self.px4:
            return px4_custom_mode(self.main_mode, self.sub_mode if self.main_mode == PX4_MAIN_AUTO else 0)
        return self.main_mode

    @property
    def mode_name(self) -> str:
        return mode_name(self.px4, self.main_mode, self.sub_mode)

    def _px4_label(self, main: int, sub: int) -> str:
        return PX4_NAV_NAMES.get((main, sub if main == PX4_MAIN_AUTO else 0), mode_name(True, main, sub))

    @property
    def offboard(self) -> bool:
        """True in the setpoint-driven mode (PX4 OFFBOARD, ArduPilot GUIDED)."""
        return self.main_mode == (PX4_MAIN_OFFBOARD if self.px4 else AP_GUIDED)

    @property
    def in_auto(self) -> bool:
        """PX4 AUTO.MISSION / ArduCopter AUTO."""
        return (self.main_mode, self.sub_mode) == (PX4_MAIN_AUTO, PX4_AUTO_MISSION) if self.px4 else self.main_mode == AP_AUTO

    @property
    def phase(self) -> int:
        return int(self.swarm.phase[self.index])

    def _set_phase(self, phase: int) -> None:
        self.swarm.phase[self.index] = phase

    def _nav_limits(self, h: float = math.inf, up: float = math.inf, down: float = math.inf) -> None:
        self.swarm.nav_limits[self.index] = torch.tensor([h, up, down], dtype=self.swarm.dtype, device=self.swarm.device)

    def _hold_here(self) -> None:
        """Hold at the braking stop point (as PX4 Hold / ArduCopter's stopping point): pos + v |v| / (2 max_accel)."""
        s, i = self.swarm, self.index
        v = s.vel[i]
        s.target[i] = s.pos[i] + v * (torch.linalg.vector_norm(v) / (2.0 * self.cfg.max_accel_m_s2))
        s.target[i, 2] = torch.clamp(s.target[i, 2], max=0.0)  # never a stop point below the ground
        s.vel_ff[i] = 0.0
        s.gain[i] = self.cfg.position_gain_1_s
        self._nav_limits()
        self.nav = None
        self._set_phase(HOLD if s.airborne(i) else IDLE)

    def _enter_land(self, nav: tuple | None = ("land",)) -> None:
        s, i = self.swarm, self.index
        s.target[i] = s.pos[i]
        s.gain[i] = torch.tensor([self.cfg.position_gain_1_s, self.cfg.position_gain_1_s, 0.0], dtype=s.dtype, device=s.device)
        s.vel_ff[i] = 0.0  # the descent speed comes from the landing profile (Swarm.guidance)
        self._nav_limits()
        self.nav = nav
        self._set_phase(LAND)

    def _goto(self, target: tuple[float, float, float], *, accept_h: float, accept_v: float, speeds: tuple[float, float, float] | None = None) -> None:
        """Fly to ``target`` (swarm NED) at the autonomous speeds; :meth:`on_reached` fires within the acceptance radii."""
        s, i = self.swarm, self.index
        s.target[i] = torch.tensor(target, dtype=s.dtype, device=s.device)
        s.vel_ff[i] = 0.0
        s.gain[i] = self.cfg.position_gain_1_s
        s.accept[i] = torch.tensor([accept_h, accept_v], dtype=s.dtype, device=s.device)
        self._nav_limits(*(speeds or self.cruise_m_s()))
        self._set_phase(GOTO)

    def _enter_takeoff(self, alt_m: float, nav: tuple | None = None) -> None:
        s, i = self.swarm, self.index
        tgt = s.pos[i].clone()
        tgt[2] = float(s.home[i, 2]) - alt_m
        s.target[i] = tgt
        s.vel_ff[i] = 0.0
        s.gain[i] = self.cfg.position_gain_1_s
        s.accept[i] = torch.tensor([_BIG, 0.1], dtype=s.dtype, device=s.device)
        climb = self.params["MPC_TKO_SPEED"] if self.px4 else self.params["WPNAV_SPEED_UP"] / 100.0
        self._nav_limits(up=climb)
        self.nav = nav
        self._set_phase(TAKEOFF)

    # ---- STATUSTEXT / denials -----------------------------------------------------------------
    def statustext(self, severity: int, text: str) -> list[Any]:
        """STATUSTEXT message(s) for ``text`` (MAVLink 2 chunks of 50 characters with a shared id). PX4's texts
        end in a tab (its events-interface marker, sent as is)."""
        self.counters["statustexts"] += 1
        if self.px4:
            text += "\t"
        raw = text.encode("utf-8", "replace")
        if len(raw) <= 50:
            return [m.MAVLink_statustext_message(severity, raw, 0, 0)]
        self.swarm.text_id = self.swarm.text_id % 65535 + 1
        chunks = [raw[k:k + 50] for k in range(0, len(raw), 50)]
        return [m.MAVLink_statustext_message(severity, ch, self.swarm.text_id, k) for k, ch in enumerate(chunks)]

    def _say(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT for the next tick (events, not replies)."""
        self.outbox.extend(self.statustext(severity, text))

    def _deny(self, msg: Any, cmd: int, d: Denial) -> list[Any]:
        self.counters["commands_denied"] += 1
        return [self._ack(msg, cmd, d.result), *self.statustext(d.severity, d.text)]

    # ---- modes ----------------------------------------------------------------------------------
    def set_mode(self, main: int, sub: int, now: float) -> Denial | None:
        """Switch flight mode; returns None when done, else the :class:`Denial` (result and reason)."""
        return self._set_mode_px4(main, sub, now) if self.px4 else self._set_mode_ap(main, now)

    def _set_mode_px4(self, main: int, sub: int, now: float) -> Denial | None:
        s, i = self.swarm, self.index
        if main == PX4_MAIN_AUTO and sub == 0:
            sub = PX4_AUTO_LOITER
        label = self._px4_label(main, sub)
        known = (main, sub if main == PX4_MAIN_AUTO else 0) in PX4_NAV_NAMES
        if not self.armed and known and not s.airborne(i):
            # disarmed, PX4 takes any mode (measured: MANUAL, POSCTL, OFFBOARD without setpoints, AUTO.MISSION without
            # a mission are all ACCEPTED and shown); what it needs is checked when arming
            self.main_mode, self.sub_mode = main, (sub if main == PX4_MAIN_AUTO else 0)
            self._hold_here()
            return None
        if main == PX4_MAIN_OFFBOARD:
            if now - self.last_setpoint_t > float(s.offboard_timeout[i]) or self.pending is None:
                return denial("no_offboard", True)  # PX4: offboard needs a live setpoint stream
            self.main_mode, self.sub_mode = main, 0
            self.nav = None
            self._apply_setpoint(*self.pending)
            return None
        if main == PX4_MAIN_AUTO:
            if sub in (PX4_AUTO_LOITER, PX4_AUTO_READY):
                self.main_mode, self.sub_mode = main, PX4_AUTO_LOITER
                self._hold_here()
            elif sub == PX4_AUTO_MISSION:
                if not self.mission.has_mission():
                    return denial("mode_no_mission", True)
                self.main_mode, self.sub_mode = main, sub
                if self.armed:
                    self._mission_start(now)
                else:
                    self._hold_here()
            elif sub == PX4_AUTO_TAKEOFF:
                if not self.armed:
                    return denial("mode_unavailable", True, mode=label)
                self.main_mode, self.sub_mode = main, sub
                self._enter_takeoff(self.takeoff_alt_m)
            elif sub == PX4_AUTO_LAND:
                self.main_mode, self.sub_mode = main, sub
                if self.armed:
                    self._say(6, "Landing at current position")
                self._enter_land()
            elif sub == PX4_AUTO_RTL:
                if not self.home_set:
                    return denial("mode_unavailable", True, mode=label)
                self.main_mode, self.sub_mode = main, sub
                if self.armed:
                    self._say(6, "Returning to launch")
                self._rtl_start(now)
            else:
                return denial("mode_unavailable", True, mode=label)
            return None
        if main in (PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_STABILIZED, PX4_MAIN_ACRO):
            return denial("mode_unavailable", True, mode=label)  # these need manual control input; there is no RC
        return denial("mode_unknown", True, mode=f"{main}/{sub}")

    def _set_mode_ap(self, num: int, now: float) -> Denial | None:
        name = AP_MODES.get(num)
        if name is None:
            return denial("mode_unknown", False, mode=num)
        if num not in AP_SUPPORTED:
            if not self.armed and not self.swarm.airborne(self.index):
                self.main_mode = num  # disarmed, ArduCopter takes any mode (measured); arming in it is refused below
                self._hold_here()
                return None
            return denial("mode_unavailable", False, mode=name, why="not supported by this SITL")
        s, i = self.swarm, self.index
        if num == AP_AUTO:
            if not self.mission.has_mission():
                if self.armed:  # ModeAuto::init fails without a mission; disarmed, ArduCopter ignores the checks
                    return denial("mode_no_mission", False)
                self.main_mode = num
                self._hold_here()
                return None
            landed = not s.airborne(i)
            if self.armed and landed and not self.mission.first_nav_is_takeoff():
                return denial("mode_no_takeoff", False)
            self.main_mode = num
            if self.armed:
                self._mission_start(now)
            else:
                self._hold_here()
            return None
        if num in (AP_RTL, AP_LAND, AP_CIRCLE, AP_LOITER, AP_POSHOLD, AP_BRAKE, AP_GUIDED) and not self.gps_fix:
            return denial("mode_unavailable", False, mode=name, why="requires position")
        self.main_mode = num
        if num == AP_GUIDED or num == AP_BRAKE:
            self._hold_here()
        elif num == AP_LAND:
            self._enter_land()
        elif num == AP_RTL:
            self._rtl_start(now)
        elif num == AP_CIRCLE:
            self._circle_start()
        elif num in _AP_NO_RC_DESCEND:
            self._no_rc_descend()
        return None

    def _no_rc_descend(self) -> None:
        """ArduCopter's pilot-throttle modes with the RC throttle low (no RC here): hold horizontally, descend at
        PILOT_SPEED_DN (0 = PILOT_SPEED_UP) and land; STABILIZE the same (motors at idle would drop it harder)."""
        s, i = self.swarm, self.index
        if not self.armed or not s.airborne(i):
            self._hold_here()
            return
        p = self.params
        dn = (p["PILOT_SPEED_DN"] or p["PILOT_SPEED_UP"]) / 100.0
        s.target[i] = s.pos[i]
        s.gain[i] = torch.tensor([self.cfg.position_gain_1_s, self.cfg.position_gain_1_s, 0.0], dtype=s.dtype, device=s.device)
        s.vel_ff[i] = torch.tensor([0.0, 0.0, dn], dtype=s.dtype, device=s.device)
        self._nav_limits()
        self.nav = ("descend",)
        self._set_phase(HOLD)

    def _circle_start(self) -> None:
        """ArduCopter CIRCLE: centre CIRCLE_RADIUS ahead of the vehicle, rate CIRCLE_RATE deg/s, current altitude."""
        s, i = self.swarm, self.index
        r = self.params["CIRCLE_RADIUS"] / 100.0
        yaw = self.yaw_rad
        s.circle[i] = torch.tensor([float(s.pos[i, 0]) + r * math.cos(yaw), float(s.pos[i, 1]) + r * math.sin(yaw), r,
                                    math.radians(self.params["CIRCLE_RATE"])], dtype=s.dtype, device=s.device)
        s.target[i] = s.pos[i]
        s.vel_ff[i] = 0.0
        s.gain[i] = self.cfg.position_gain_1_s
        self._nav_limits(self.cruise_m_s()[0])
        self.nav = None
        self._set_phase(CIRCLE if self.armed and s.airborne(i) else IDLE)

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
        if tcomp is not None and tcomp not in (0, 1) and mid not in (m.MAVLINK_MSG_ID_COMMAND_ACK, m.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL):
            self.counters["rx_unknown_target"] += 1
            return []
        h = _HANDLERS.get(mid)
        if h is not None:
            return h(self, msg, now)
        self.counters["rx_unhandled"] += 1
        t = msg.get_type()
        self.unhandled_types[t] = self.unhandled_types.get(t, 0) + 1
        return []

    def _h_ignore(self, msg: Any, now: float) -> list[Any]:
        return []

    def _h_command_long(self, msg: Any, now: float) -> list[Any]:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        return self._command(msg.command, p, now, msg, None)

    def _h_command_int(self, msg: Any, now: float) -> list[Any]:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        return self._command(msg.command, p, now, msg, msg.frame)

    def _h_set_mode(self, msg: Any, now: float) -> list[Any]:
        """Legacy SET_MODE (id 11): custom_mode as the HEARTBEAT's; answered with a COMMAND_ACK for DO_SET_MODE (as ArduPilot)."""
        if not msg.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._deny(msg, m.MAV_CMD_DO_SET_MODE, denial("mode_unknown", self.px4, mode=f"base_mode {msg.base_mode}"))
        cm = int(msg.custom_mode)
        main, sub = ((cm >> 16) & 0xFF, (cm >> 24) & 0xFF) if self.px4 else (cm, 0)
        d = self.set_mode(main, sub, now)
        return [self._ack(msg, m.MAV_CMD_DO_SET_MODE, _ACK)] if d is None else self._deny(msg, m.MAV_CMD_DO_SET_MODE, d)

    def _h_timesync(self, msg: Any, now: float) -> list[Any]:
        if msg.tc1 == 0:
            return [m.MAVLink_timesync_message(int(round(self.swarm.sim_time * 1e9)), msg.ts1)]
        return []

    def _h_ping(self, msg: Any, now: float) -> list[Any]:
        if msg.target_system == 0 and msg.target_component == 0:  # a ping request: answer it
            return [m.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())]
        return []

    def _h_param_request_list(self, msg: Any, now: float) -> list[Any]:
        return [self._param_value(k) for k in range(len(self.params))]

    def _h_param_request_read(self, msg: Any, now: float) -> list[Any]:
        pid = _param_name(msg.param_id)
        if 0 <= msg.param_index < len(self.params):
            return [self._param_value(msg.param_index)]
        if pid in self.params:
            return [self._param_value(self.params.index(pid))]
        return self.statustext(4, f"Unknown parameter {pid}" if not self.px4 else f"[pm] unknown param: {pid}")

    def _h_mission(self, msg: Any, now: float) -> list[Any]:
        mid = msg.get_msgId()
        if mid == m.MAVLINK_MSG_ID_MISSION_ITEM_INT and msg.current in (2, 3) and getattr(msg, "mission_type", 0) == 0:
            return self._guided_item(msg, now)
        out = self.mission.handle(msg, now)
        if self.mission.upload is not None:
            self.swarm.uploading.add(self.index)
        return out

    def _h_request_data_stream(self, msg: Any, now: float) -> list[Any]:
        if self.px4:  # PX4 dropped REQUEST_DATA_STREAM (use SET_MESSAGE_INTERVAL)
            self.counters["rx_unhandled"] += 1
            self.unhandled_types["REQUEST_DATA_STREAM"] = self.unhandled_types.get("REQUEST_DATA_STREAM", 0) + 1
            return []
        rate = float(msg.req_message_rate)
        interval = (1.0 / rate if rate > 0 else math.inf) if msg.start_stop else math.inf
        groups = streams.AP_DATA_STREAMS
        ids = [k for k in groups] if msg.req_stream_id == 0 else [msg.req_stream_id]
        for sid in ids:
            for name in groups.get(sid, ()):
                self.set_interval(_STREAM_BY_NAME[name], interval, self.swarm.sim_time)
        return []

    def _h_ftp(self, msg: Any, now: float) -> list[Any]:
        """MAVLink FTP is not served: every request gets a NAK (FileNotFound for opens, UnknownCommand else),
        so MAVProxy / QGC fall back to the parameter protocol at once instead of timing out."""
        if msg.target_system not in (0, self.sysid):
            return []
        pl = bytes(msg.payload)
        if len(pl) < 12:
            return []
        seq = int.from_bytes(pl[0:2], "little")
        session, opcode = pl[2], pl[3]
        err = 10 if opcode in (4, 5, 6, 11) else 7  # OpenFileRO/ReadFile/CreateFile/OpenFileWO: FileNotFound; else UnknownCommand
        if opcode in (1, 2):  # TerminateSession / ResetSessions: acknowledge
            reply = bytearray(251)
            reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
            reply[2], reply[3], reply[5] = session, 128, opcode
        else:
            reply = bytearray(251)
            reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
            reply[2], reply[3], reply[4], reply[5], reply[12] = session, 129, 1, opcode, err
        return [m.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(), list(reply))]

    def _ack(self, msg: Any, command: int, result: int) -> Any:
        return m.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    # ---- commands ------------------------------------------------------------------------------------
    def _command(self, cmd: int, p: tuple[float, ...], now: float, msg: Any, frame: int | None) -> list[Any]:
        """``frame`` = COMMAND_INT's frame (its x/y are then lat/lon * 1e7), None for COMMAND_LONG."""
        self.counters["commands"] += 1
        h = _COMMANDS.get(cmd)
        if h is None:
            self.counters["commands_unsupported"] += 1
            return self._deny(msg, cmd, denial("unsupported", self.px4, cmd=cmd))
        return h(self, cmd, p, now, msg, frame)

    def _bad(self, msg: Any, cmd: int, *vals: float) -> list[Any] | None:
        if not _is_finite(*vals):
            self.counters["rx_nan"] += 1
            return self._deny(msg, cmd, denial("bad_param", self.px4, cmd=cmd))
        return None

    def _c_arm(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        s, i = self.swarm, self.index
        if not _is_finite(p[0]) or p[0] not in (0.0, 1.0):
            self.counters["rx_nan"] += 0 if _is_finite(p[0]) else 1
            return self._deny(msg, cmd, denial("arm_param", self.px4, value=p[0]))
        force = p[1] == 21196.0
        out: list[Any] = []
        if p[0] == 1.0:
            if not self.armed:
                d = None if force else self._arm_check(now)
                if d is not None:
                    return self._deny(msg, cmd, d)
                self._arm(now)
                out.extend(self.outbox)
                self.outbox.clear()
                out.append(self.home_position(now))
        elif self.armed:
            if s.airborne(i) and not force:
                return self._deny(msg, cmd, denial("disarm_flying", self.px4))
            self._disarm("external command" if self.px4 else "")
            out.extend(self.outbox)
            self.outbox.clear()
        return [self._ack(msg, cmd, _ACK), *out]

    def _arm_check(self, now: float) -> Denial | None:
        s, i = self.swarm, self.index
        if s.airborne(i):
            return denial("arm_flying", self.px4)
        if not self.px4 and not self.home_set:
            return denial("arm_no_home", False)
        if not self.gps_fix or now < self.arm_ready_t:
            return denial("arm_no_fix", self.px4)
        if self.px4:
            if (self.main_mode, self.sub_mode) in ((PX4_MAIN_AUTO, PX4_AUTO_RTL), (PX4_MAIN_AUTO, PX4_AUTO_LAND)):
                return denial("arm_mode", True, mode=self._px4_label(self.main_mode, self.sub_mode))
            if self.main_mode in (PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_STABILIZED, PX4_MAIN_ACRO):
                return denial("arm_no_fix", True)  # no manual control input: a health failure to PX4
            if self.main_mode == PX4_MAIN_OFFBOARD and (now - self.last_setpoint_t > float(s.offboard_timeout[i]) or self.pending is None):
                return denial("arm_no_fix", True)
            if self.in_auto and not self.mission.has_mission():
                return denial("arm_no_fix", True)
        elif self.main_mode not in AP_SUPPORTED:
            return denial("arm_unsupported_mode", False, mode=AP_MODES.get(self.main_mode, str(self.main_mode)))
        elif self.main_mode not in AP_ARMABLE and not (self.main_mode == AP_AUTO and int(self.params["AUTO_OPTIONS"]) & 1):
            return denial("arm_mode", False, mode=AP_MODES.get(self.main_mode, str(self.main_mode)))
        return None

    def _arm(self, now: float) -> None:
        s, i = self.swarm, self.index
        self.armed = True
        self.auto_armed = False
        s.armed[i] = True
        s.flown[i] = False
        s.ground_since[i] = math.inf
        if self.gps_fix:  # both autopilots set home where they arm (PX4 COM_HOME_EN, ArduPilot: "home is where it arms")
            s.home[i] = s.pos[i]
            self.home_set = True
            self.mission.home_written()
        self._say(6, "Armed by external command" if self.px4 else "Arming motors")
        if self.offboard and self.pending is not None:
            self._apply_setpoint(*self.pending)  # armed in OFFBOARD/GUIDED: follow the live setpoint
        elif self.in_auto and self.px4:
            self._mission_start(now)  # PX4: arming in Mission mode starts the mission
        elif self.px4 and (self.main_mode, self.sub_mode) == (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF):
            self._enter_takeoff(self.takeoff_alt_m)  # armed in Takeoff mode: it takes off
        else:
            self._hold_here()

    def _disarm(self, reason: str) -> None:
        s, i = self.swarm, self.index
        was = self.armed
        self.armed = False
        s.armed[i] = False
        s.vel_ff[i] = 0.0
        s.gain[i] = 0.0
        s.ground_since[i] = math.inf
        self._nav_limits()
        self.nav = None
        self._set_phase(IDLE)
        self.swarm.timers.pop(i, None)
        if was:
            self._say(6, f"Disarmed by {reason}" if self.px4 else "Disarming motors")

    def _c_takeoff(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        s, i = self.swarm, self.index
        if not self.armed:
            if self.px4:  # PX4 accepts it disarmed (measured): the mode becomes Takeoff, which takes off when armed
                self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF
                return [self._ack(msg, cmd, _ACK)]
            return self._deny(msg, cmd, denial("takeoff_disarmed", False))
        alt = p[6]
        if not _is_finite(alt):
            alt_m = self.takeoff_alt_m
            if self.px4:
                self._say(6, f"Using default takeoff altitude: {alt_m:.1f} m")
        elif self.px4:
            # PX4: param7 is AMSL; below home it falls back to MIS_TAKEOFF_ALT (as PX4's commander does)
            home_amsl = self.home_amsl()
            alt_m = float(alt) - home_amsl if float(alt) > home_amsl + 0.1 else self.takeoff_alt_m
        else:
            alt_m = float(alt)  # ArduPilot: param7 above home
        if not 0.1 <= alt_m <= 1000.0:
            return self._deny(msg, cmd, denial("takeoff_alt", self.px4, alt=f"{alt_m:g}"))
        if self.px4:
            self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF
            out = list(self.outbox)
            self.outbox.clear()
            self.auto_armed = True
            self._enter_takeoff(alt_m)
            return [self._ack(msg, cmd, _ACK), *out]
        else:
            if self.main_mode != AP_GUIDED:
                return self._deny(msg, cmd, denial("takeoff_mode", False, mode=AP_MODES.get(self.main_mode, self.main_mode)))
            if s.airborne(i):
                return self._deny(msg, cmd, denial("takeoff_flying", False))
        self.auto_armed = True
        self._enter_takeoff(alt_m)
        return [self._ack(msg, cmd, _ACK)]

    def _c_land(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        d = self.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND, now) if self.px4 else self.set_mode(AP_LAND, 0, now)
        return [self._ack(msg, cmd, _ACK)] if d is None else self._deny(msg, cmd, d)

    def _c_rtl(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        d = self.set_mode(PX4_MAIN_AUTO, PX4_AUTO_RTL, now) if self.px4 else self.set_mode(AP_RTL, 0, now)
        return [self._ack(msg, cmd, _ACK)] if d is None else self._deny(msg, cmd, d)

    def _c_set_mode(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        bad = self._bad(msg, cmd, p[0], p[1], p[2])
        if bad is not None:
            return bad
        if not int(p[0]) & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._deny(msg, cmd, denial("mode_unknown", self.px4, mode=f"base_mode {int(p[0])}"))
        d = self.set_mode(int(p[1]), int(p[2]), now)
        return [self._ack(msg, cmd, _ACK)] if d is None else self._deny(msg, cmd, d)

    def _c_mission_start(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        """MAV_CMD_MISSION_START: AUTO / AUTO.MISSION. PX4: from item param1 (0 = the current one); ArduCopter:
        param1 = param2 = 0 only (else DENIED), sets auto_armed (the takeoff starts without raising the throttle)."""
        if not self.px4:
            if not (p[0] == 0 and p[1] == 0):
                return self._deny(msg, cmd, denial("bad_param", False, cmd=cmd))
            self.auto_armed = self.armed
            if self.in_auto and self.armed:
                self._mission_start(now)
                return [self._ack(msg, cmd, _ACK)]
        else:
            if not self.mission.has_mission():
                return self._deny(msg, cmd, denial("start_no_mission", True))
            first = int(p[0]) if _is_finite(p[0]) and p[0] > 0 else None
            if first is not None and first < self.mission.count:
                self.mission.current = first
        d = self.set_mode(PX4_MAIN_AUTO, PX4_AUTO_MISSION, now) if self.px4 else self.set_mode(AP_AUTO, 0, now)
        return [self._ack(msg, cmd, _ACK)] if d is None else self._deny(msg, cmd, d)

    def _h_rc_override(self, msg: Any, now: float) -> list[Any]:
        """RC_CHANNELS_OVERRIDE: only the throttle's effect on ArduCopter's auto_armed is modelled (MAVProxy ``rc 3 1500``)."""
        if not self.px4 and self.armed and 1100 <= int(msg.chan3_raw) < 65535:
            was = self.auto_armed
            self.auto_armed = True
            if not was and self.nav is not None and self.nav[0] == "mission_wait_throttle" and self.in_auto:
                self._mission_run(now)
        return []

    def _c_set_current(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        bad = self._bad(msg, cmd, p[0])
        if bad is not None:
            return bad
        replies = self.mission.set_current(int(p[0]))
        ok = self.mission.current == int(p[0])
        return [self._ack(msg, cmd, _ACK if ok else _DENIED), *replies]

    def _c_request_message(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        bad = self._bad(msg, cmd, p[0])
        if bad is not None:
            return bad
        reply = self.make_message(int(p[0]), now)
        if reply is None:
            return self._deny(msg, cmd, denial("interval", self.px4, mid=int(p[0])))
        return [self._ack(msg, cmd, _ACK), reply]

    def _c_capabilities(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        mid = m.MAVLINK_MSG_ID_AUTOPILOT_VERSION if cmd == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else m.MAVLINK_MSG_ID_HOME_POSITION
        reply = self.make_message(mid, now)
        return [self._ack(msg, cmd, _ACK), reply] if reply is not None else [self._ack(msg, cmd, m.MAV_RESULT_FAILED)]

    def _c_set_interval(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        bad = self._bad(msg, cmd, p[0], p[1])
        if bad is not None:
            return bad
        mid, us = int(p[0]), float(p[1])
        if mid not in _STREAM_COL:
            return self._deny(msg, cmd, denial("interval", self.px4, mid=mid))
        if us < 0:
            self.set_interval(mid, math.inf, now)
        elif us == 0:
            self.set_interval(mid, self.swarm.default_interval(mid), now)
        else:
            self.set_interval(mid, max(us * 1e-6, 1e-3), now)
        return [self._ack(msg, cmd, _ACK)]

    def _c_get_interval(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        bad = self._bad(msg, cmd, p[0])
        if bad is not None:
            return bad
        mid = int(p[0])
        if mid not in _STREAM_COL:
            return [self._ack(msg, cmd, _ACK), m.MAVLink_message_interval_message(mid & 0xFFFF, 0)]
        iv = self.interval(mid)
        us = -1 if not math.isfinite(iv) else int(round(iv * 1e6))
        return [self._ack(msg, cmd, _ACK), m.MAVLink_message_interval_message(mid, us)]

    def _c_change_speed(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        kind, speed = p[0], p[1]
        if not _is_finite(kind, speed):
            self.counters["rx_nan"] += 1
            return self._deny(msg, cmd, denial("speed", self.px4))
        if kind not in (0.0, 1.0, 2.0, 3.0) or not (speed > 0 or speed in (-1.0, -2.0)):
            return self._deny(msg, cmd, denial("speed", self.px4))
        if speed != -1.0:
            col = 0 if kind <= 1.0 else int(kind) - 1
            cap = self.cfg.max_speed_m_s
            self.swarm.speed_limits[self.index, col] = cap if speed == -2.0 else min(float(speed), cap)
        return [self._ack(msg, cmd, _ACK)]

    def _c_set_home(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        """MAV_CMD_DO_SET_HOME: param1 = 1 -> here, else lat/lon/alt (AMSL)."""
        s, i, c = self.swarm, self.index, self.cfg
        if _is_finite(p[0]) and p[0] == 1.0:
            if not self.gps_fix:
                return self._deny(msg, cmd, denial("bad_location", self.px4))
            s.home[i] = s.pos[i]
        else:
            lat, lon = (p[4] * 1e-7, p[5] * 1e-7) if frame is not None else (p[4], p[5])
            if not _is_finite(lat, lon, p[6]) or abs(lat) > 90 or abs(lon) > 180:
                return self._deny(msg, cmd, denial("bad_location", self.px4))
            ned = geodetic_to_ned(lat, lon, p[6], c.home_lat_deg, c.home_lon_deg, c.home_alt_m)
            if not math.hypot(*ned) <= c.max_distance_m:
                return self._deny(msg, cmd, denial("bad_location", self.px4))
            s.home[i] = torch.tensor(ned, dtype=s.dtype, device=s.device)
        self.home_set = True
        self.mission.home_written()
        return [self._ack(msg, cmd, _ACK), self.home_position(now)]

    def _c_reposition(self, cmd: int, p: tuple, now: float, msg: Any, frame: int | None) -> list[Any]:
        """MAV_CMD_DO_REPOSITION: fly to lat/lon/alt and hold there. p1 ground speed (-1 default), p2 flags
        (bit 0 CHANGE_MODE), p4 yaw (NaN = keep). PX4: switches to Hold (AUTO.LOITER); ArduPilot: GUIDED (needs
        GUIDED or the CHANGE_MODE flag; only as COMMAND_INT, as ArduPilot)."""
        s, i = self.swarm, self.index
        if frame is None and not self.px4:
            self.counters["commands_unsupported"] += 1
            return self._deny(msg, cmd, denial("unsupported", False, cmd=cmd))
        flags = int(p[1]) if _is_finite(p[1]) else 0
        if not self.px4 and not self.offboard and not flags & 1:
            return self._deny(msg, cmd, denial("reposition_mode", False))
        cur = s.pos[i].tolist()
        tgt = self._command_location(p, frame, cur)
        if tgt is None:
            return self._deny(msg, cmd, denial("bad_location", self.px4))
        if not self.armed:  # both accept it disarmed (measured): PX4 switches to Hold, ArduCopter to GUIDED; nothing flies
            if self.px4:
                self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_LOITER
                self._hold_here()
            elif not self.offboard:
                self.main_mode = AP_GUIDED
                self._hold_here()
            return [self._ack(msg, cmd, _ACK)]
        if self.px4:
            self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_LOITER
        elif not self.offboard:
            self.main_mode = AP_GUIDED
        if _is_finite(p[3]):
            self.yaw_rad = math.remainder(math.radians(float(p[3])), 2 * math.pi)
        h, up, dn = self.cruise_m_s()
        if _is_finite(p[0]) and p[0] > 0:
            h = min(float(p[0]), self.cfg.max_speed_m_s)
        self.nav = ("reposition",)
        self._goto(tgt, accept_h=0.3, accept_v=0.3, speeds=(h, up, dn))
        return [self._ack(msg, cmd, _ACK)]

    def _command_location(self, p: tuple, frame: int | None, cur: list[float]) -> tuple[float, float, float] | None:
        """The (lat, lon, alt) of a command as a swarm-frame point; NaN / INT32_MAX lat-lon (ArduPilot also 0,0) =
        keep current, NaN alt = keep current. None when out of range or farther than max_distance_m from home.

        PX4 takes the altitude as AMSL whatever the COMMAND_INT frame says (``MavlinkReceiver::handle_message_command_int``
        copies z into param7, the navigator reads it as AMSL; measured: a DO_REPOSITION to "6 m" in
        GLOBAL_RELATIVE_ALT_INT descends to the ground and lands), so a target below the ground is the ground there."""
        c = self.cfg
        if frame is not None:
            if self.px4:
                keep_ll = (p[4] == float(2**31 - 1) and p[5] == float(2**31 - 1)) or not _is_finite(p[4], p[5])
            else:
                keep_ll = p[4] in (0.0, float(2**31 - 1)) and p[5] in (0.0, float(2**31 - 1)) or not _is_finite(p[4], p[5])
            lat, lon = p[4] * 1e-7, p[5] * 1e-7
            rel = frame in (m.MAV_FRAME_GLOBAL_RELATIVE_ALT, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_FRAME_GLOBAL_TERRAIN_ALT, m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
            if frame not in (m.MAV_FRAME_GLOBAL, m.MAV_FRAME_GLOBAL_INT) and not rel:
                return None
            rel = rel and not self.px4
        else:
            keep_ll = not _is_finite(p[4], p[5]) or (p[4] == 0.0 and p[5] == 0.0)
            lat, lon, rel = p[4], p[5], False  # PX4 COMMAND_LONG: degrees, altitude AMSL
        if keep_ll:
            n, e = cur[0], cur[1]
        else:
            if abs(lat) > 90 or abs(lon) > 180:
                return None
            n, e, _ = geodetic_to_ned(lat, lon, c.home_alt_m, c.home_lat_deg, c.home_lon_deg, c.home_alt_m)
        if _is_finite(p[6]):
            alt_amsl = self.home_amsl() + p[6] if rel else p[6]
            d = c.home_alt_m - alt_amsl
        else:
            d = cur[2]
        if self.px4 and d > 0 and math.isfinite(d):
            d = 0.0  # PX4 flies down to it: the ground
        if d > 0 or not math.hypot(n, e, d) <= c.max_distance_m:
            return None
        return (n, e, d)

    # ---- ArduPilot guided MISSION_ITEM_INT (current = 2 go-to, 3 change altitude) -------------------------
    def _guided_item(self, msg: Any, now: float) -> list[Any]:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        ack = lambda r: m.MAVLink_mission_ack_message(src[0], src[1], r, 0)  # noqa: E731
        if self.px4:  # PX4 has no guided mission items: a plain (bad) upload item
            return self.mission.handle(msg, now)
        if not self.offboard:
            return [ack(m.MAV_MISSION_ERROR), *self.statustext(4, "Guided: vehicle not in GUIDED mode")]
        cur = self.swarm.pos[self.index].tolist()
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        if msg.current == 3:  # change altitude only
            p = (p[0], p[1], p[2], p[3], 0.0, 0.0, p[6])
        tgt = self._command_location(p, msg.frame, cur)
        if tgt is None:
            return [ack(m.MAV_MISSION_INVALID_PARAM5_X), *self.statustext(4, "Guided: location out of range")]
        if not self.armed:
            return [ack(m.MAV_MISSION_ERROR), *self.statustext(4, "Guided: vehicle not armed")]
        # a guided position target: as SET_POSITION_TARGET position-only (no GUID_TIMEOUT), at WPNAV speeds;
        # ArduCopter reports its arrival with MISSION_ITEM_REACHED 0
        self.nav = ("guided_item",)
        self._goto(tgt, accept_h=0.3, accept_v=0.3)
        return [ack(m.MAV_MISSION_ACCEPTED)]

    # ---- missions ------------------------------------------------------------------------------------------
    def _on_mission_change(self, kind: str, seq: int) -> None:
        if kind == "replaced":
            self.counters["missions_uploaded"] += 1
        self.outbox.append(self.mission.mission_current())
        if self.in_auto and self.armed and kind in ("replaced", "current"):
            self._mission_run(self.swarm.sim_time)
        elif self.in_auto and kind == "cleared" and self.armed:
            self._hold_here()

    def _mission_start(self, now: float) -> None:
        """Start (or resume) the mission at the current item. PX4 on the ground without a takeoff item inserts one
        (to MIS_TAKEOFF_ALT), as PX4's navigator."""
        s, i = self.swarm, self.index
        if self.px4:
            self._say(6, "Executing Mission")
        if self.px4 and not s.airborne(i):
            items = self.mission.nav_items()
            cur = self.mission.current
            if cur < len(items) and items[cur].command != 22:
                self._enter_takeoff(self.takeoff_alt_m, nav=("mission_takeoff",))
                return
        self._mission_run(now)

    def _mission_run(self, now: float) -> None:
        """Execute items from ``mission.current`` until one needs flying (or the mission ends)."""
        ms = self.mission
        items = ms.items
        while True:
            seq = ms.current
            if seq >= len(items) or (not self.px4 and seq < 1):
                self._mission_end(now)
                return
            it = items[seq]
            if not self.px4:
                self._say(6, f"Mission: {seq} {NAV_COMMANDS.get(it.command) or DO_COMMANDS.get(it.command, str(it.command))}")
            if it.command == 178:
                if it.param2 > 0:
                    self.swarm.cruise_override[self.index] = min(it.param2, self.cfg.max_speed_m_s)
                elif it.param2 == -2:
                    self.swarm.cruise_override[self.index] = math.inf
                self._item_done(seq)  # DO items complete at once (both autopilots report it)
                ms.current += 1
                self.outbox.append(ms.mission_current())
                continue
            self._mission_item(it, now)
            return

    def _item_target(self, it: MissionItem) -> tuple[float, float, float]:
        c = self.cfg
        return MissionProtocol.item_ned(it, (c.home_lat_deg, c.home_lon_deg, c.home_alt_m), self.home_amsl(), tuple(self.swarm.pos[self.index].tolist()))

    def _cruise(self) -> tuple[float, float, float]:
        h, up, dn = self.cruise_m_s()
        ov = float(self.swarm.cruise_override[self.index])
        return (min(ov, self.cfg.max_speed_m_s) if math.isfinite(ov) else h), up, dn

    def _mission_item(self, it: MissionItem, now: float) -> None:
        s, i = self.swarm, self.index
        seq = it.seq
        if it.command == 22:  # takeoff: climb where it is
            alt = float(s.home[i, 2]) - self._item_target(it)[2]  # metres above this vehicle's home
            if float(s.home[i, 2]) - float(s.pos[i, 2]) >= alt - 0.5 and s.airborne(i):  # already there (ArduCopter: done at once)
                self._mission_reached(seq, now)
                return
            if not self.px4 and not self.auto_armed:
                self.nav = ("mission_wait_throttle", seq)  # ArduCopter: on the ground, throttle low: waits
                self._set_phase(IDLE)
                return
            if self.px4:
                self._say(6, f"Climb to {alt:.1f} meters above home")
            self._enter_takeoff(max(alt, 0.5), nav=("mission", seq))
            return
        if it.command == 20:  # RTL: ArduCopter flies it in AUTO; PX4 switches to Return
            if self.px4:
                self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_RTL
            self._rtl_start(now, mission_seq=seq if not self.px4 else None)
            return
        tgt = self._item_target(it)
        if it.command == 21:  # land: over the point at the current altitude, then down
            if it.here:
                self._enter_land(nav=("mission_land", seq))
                return
            tgt = (tgt[0], tgt[1], float(s.pos[i, 2]))
            self.nav = ("mission_land_approach", seq)
            self._goto(tgt, accept_h=0.5, accept_v=_BIG, speeds=self._cruise())
            return
        radius = it.param2 if (it.command == 16 and _is_finite(it.param2) and it.param2 > 0) else (
            self.params["NAV_ACC_RAD"] if self.px4 else self.params["WPNAV_RADIUS"] / 100.0)
        alt_rad = self.params["NAV_MC_ALT_RAD"] if self.px4 else 1.0
        self.nav = ("mission", seq)
        self._goto(tgt, accept_h=radius, accept_v=alt_rad, speeds=self._cruise())

    def _mission_reached(self, seq: int, now: float) -> None:
        """Item ``seq``'s position is reached: ArduCopter says so now; MISSION_ITEM_REACHED goes out when the item
        completes (after its hold time), as both autopilots report it."""
        ms = self.mission
        if not self.px4:
            self._say(6, f"Reached command #{seq}")
        it = ms.items[seq] if seq < len(ms.items) else None
        hold = 0.0
        if it is not None and it.command in (16, 19) and _is_finite(it.param1):
            hold = max(float(it.param1), 0.0)
        if it is not None and it.command == 17:
            self.nav = ("mission_loiter", seq)
            self._hold_target()
            return  # loiter unlimited: the mission stays here
        if hold > 0:
            self.nav = ("mission_hold", seq)
            self._hold_target()
            self.swarm.timers[self.index] = (now + hold, lambda t: self._mission_next(t) if self.nav == ("mission_hold", seq) else None)
            return
        self._mission_next(now)

    def _item_done(self, seq: int) -> None:
        self.outbox.append(m.MAVLink_mission_item_reached_message(seq))

    def _hold_target(self) -> None:
        """Keep holding the current target (phase HOLD) without re-planning."""
        self._set_phase(HOLD if self.swarm.airborne(self.index) else IDLE)

    def _mission_next(self, now: float) -> None:
        if not self.in_auto:
            return
        self._item_done(self.mission.current)
        self.mission.current += 1
        self.outbox.append(self.mission.mission_current())
        self._mission_run(now)

    def _mission_end(self, now: float) -> None:
        s, i = self.swarm, self.index
        if self.px4:
            self._say(6, "Mission finished, loitering" if s.airborne(i) else "Mission finished, landed")
        self.mission.current = max(len(self.mission.items) - 1, 0)
        if s.airborne(i):
            self._hold_here()  # ArduCopter loiters in AUTO, PX4 holds in AUTO.MISSION
        elif not self.px4 and self.armed:
            self._disarm("")

    # ---- RTL --------------------------------------------------------------------------------------------------
    def home_amsl(self) -> float:
        return self.cfg.home_alt_m - float(self.swarm.home[self.index, 2])

    def _rtl_alt(self) -> float:
        """Return altitude above home: ArduCopter max(RTL_ALT, current) with RTL_CONE_SLOPE; PX4 with RTL_CONE_ANG
        (``RTL::calculate_return_alt_from_cone_half_angle``)."""
        s, i, p = self.swarm, self.index, self.params
        cur = float(s.home[i, 2]) - float(s.pos[i, 2])
        dist = float(torch.linalg.vector_norm(s.pos[i, :2] - s.home[i, :2]))
        if self.px4:
            acc, max_alt = p["NAV_ACC_RAD"], p["RTL_RETURN_ALT"]
            if p["RTL_CONE_ANG"] <= 0:
                return max(cur, max_alt)
            if dist <= acc:
                alt = 2.0 * dist
            else:
                alt = max_alt
                if dist <= p["RTL_MIN_DIST"]:
                    half = math.radians(min(max(p["RTL_CONE_ANG"], 1.0), 89.0))
                    alt = min(dist / math.tan(half), alt)
                alt = max(alt, 2.0 * acc)
            return min(max(alt, cur), max(max_alt, cur))
        min_alt = max(0.3, cur + max(0.0, p["RTL_CLIMB_MIN"] / 100.0))
        alt = max(p["RTL_ALT"] / 100.0, min_alt)
        if p["RTL_CONE_SLOPE"] >= 0.5:
            alt = min(alt, max(dist * p["RTL_CONE_SLOPE"], min_alt))
        return alt

    def _rtl_start(self, now: float, mission_seq: int | None = None) -> None:
        s, i = self.swarm, self.index
        if not self.armed or not s.airborne(i):
            if self.armed:
                self._enter_land(nav=("rtl", "land", mission_seq))
            else:
                self._hold_here()
            return
        alt = self._rtl_alt()
        cur = s.pos[i].tolist()
        target_d = float(s.home[i, 2]) - alt
        self.nav = ("rtl", "climb", mission_seq)
        h, up, dn = self.cruise_m_s()
        if not self.px4 and self.params["RTL_SPEED"] > 0:
            h = self.params["RTL_SPEED"] / 100.0
        self._goto((cur[0], cur[1], min(target_d, cur[2])), accept_h=_BIG, accept_v=0.3, speeds=(h, up, dn))

    def _rtl_reached(self, now: float) -> None:
        s, i = self.swarm, self.index
        stage, mseq = self.nav[1], self.nav[2]
        if stage == "climb":
            home = s.home[i].tolist()
            self.nav = ("rtl", "return", mseq)
            h, up, dn = self.cruise_m_s()
            if not self.px4 and self.params["RTL_SPEED"] > 0:
                h = self.params["RTL_SPEED"] / 100.0
            self._goto((home[0], home[1], float(s.pos[i, 2])), accept_h=0.5 if not self.px4 else 1.0, accept_v=_BIG, speeds=(h, up, dn))
            return
        if stage == "return":
            if self.px4:
                delay = self.params["RTL_LAND_DELAY"]
                if delay != 0:  # descend to RTL_DESCEND_ALT and wait (forever if < 0)
                    d_alt = min(self.params["RTL_DESCEND_ALT"], float(s.home[i, 2]) - float(s.pos[i, 2]))
                    self.nav = ("rtl", "descend", mseq)
                    home = s.home[i].tolist()
                    self._goto((home[0], home[1], home[2] - d_alt), accept_h=_BIG, accept_v=0.3)
                    return
                self._enter_land(nav=("rtl", "land", mseq))
                return
            self.nav = ("rtl", "loiter", mseq)
            self._hold_target()
            wait = self.params["RTL_LOIT_TIME"] / 1000.0
            self.swarm.timers[i] = (now + wait, self._rtl_after_loiter)
            return
        if stage == "descend":
            self.nav = ("rtl", "loiter", mseq)
            self._hold_target()
            delay = self.params["RTL_LAND_DELAY"]
            if delay > 0:
                self.swarm.timers[i] = (now + delay, self._rtl_after_loiter)
            else:
                self._say(6, "RTL: completed, loitering")

    def _rtl_after_loiter(self, now: float) -> None:
        if self.nav is None or self.nav[0] != "rtl":
            return
        mseq = self.nav[2]
        if not self.px4 and self.params["RTL_ALT_FINAL"] > 0:  # ArduCopter: stop at RTL_ALT_FINAL instead of landing
            s, i = self.swarm, self.index
            home = s.home[i].tolist()
            self.nav = ("rtl", "final", mseq)
            self._goto((home[0], home[1], home[2] - self.params["RTL_ALT_FINAL"] / 100.0), accept_h=_BIG, accept_v=0.1)
            return
        self._enter_land(nav=("rtl", "land", mseq))

    # ---- setpoints --------------------------------------------------------------
    def _parse_mask(self, mask: int) -> tuple[tuple[bool, bool, bool], tuple[bool, bool, bool], bool] | None:
        use_pos = tuple(not (mask & b) for b in _IGN_POS)
        use_vel = tuple(not (mask & b) for b in _IGN_VEL)
        if mask & _FORCE or not (any(use_pos) or any(use_vel)):
            return None  # force/acceleration-only setpoints are not supported
        return use_pos, use_vel, not (mask & _IGN_YAW)  # type: ignore[return-value]

    def _h_setpoint_local(self, msg: Any, now: float) -> list[Any]:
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

    def _h_setpoint_global(self, msg: Any, now: float) -> list[Any]:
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
        c = self.cfg
        frame = msg.coordinate_frame
        if frame in (m.MAV_FRAME_GLOBAL_INT, m.MAV_FRAME_GLOBAL):
            alt_amsl = msg.alt
        elif frame in (m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_FRAME_GLOBAL_RELATIVE_ALT, m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, m.MAV_FRAME_GLOBAL_TERRAIN_ALT):
            alt_amsl = self.home_amsl() + msg.alt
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
        self._nav_limits()
        self.nav = None
        self._set_phase(SETPOINT)

    # ---- events from the physics tick --------------------------------------------
    def on_reached(self, now: float) -> None:
        """The TAKEOFF / GOTO target was reached (within the acceptance radii)."""
        nav = self.nav
        ph = self.phase
        if nav is not None and nav[0] == "rtl":
            if nav[1] == "final":
                self._hold_target()
                return
            self._rtl_reached(now)
            return
        if nav is not None and nav[0] == "mission" and self.in_auto:
            if ph == TAKEOFF:
                self._set_phase(HOLD)
            self._mission_reached(nav[1], now)
            return
        if nav is not None and nav[0] == "mission_takeoff" and self.in_auto:
            self._set_phase(HOLD)
            self._mission_run(now)
            return
        if nav is not None and nav[0] == "mission_land_approach" and self.in_auto:
            self._enter_land(nav=("mission_land", nav[1]))
            return
        if ph == TAKEOFF:
            if self.px4 and (self.main_mode, self.sub_mode) == (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF):
                self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_LOITER
            self._set_phase(HOLD)  # keep holding the takeoff target
            return
        if nav == ("guided_item",):
            self._item_done(0)
        self._hold_target()  # reposition / guided target reached: hold there

    def on_land_detected(self, now: float) -> None:
        """On the ground for the land detector's time after flying (or in a landing)."""
        s, i = self.swarm, self.index
        s.landed[i] = True
        nav = self.nav
        if nav is not None and nav[0] == "mission_land":
            self._item_done(nav[1])
        if nav is not None and nav[0] == "rtl" and len(nav) > 2 and nav[2] is not None:
            self._item_done(nav[2])  # ArduCopter: the RTL item completes with the landing
        landing = self.phase == LAND or (nav is not None and nav[0] in ("descend",))
        if self.px4:
            self._say(6, "Landing detected")
            delay = self.params["COM_DISARM_LAND"]
            if nav is not None and nav[0] == "mission_land":
                self._say(6, "Mission finished, landed")
            self._set_phase(IDLE)
            s.vel_ff[i] = 0.0
            if delay >= 0:
                s.timers[i] = (now + delay, lambda t: self._disarm("landing") if self.armed and not s.airborne(i) else None)
            return
        # ArduCopter: LAND, RTL and AUTO's land disarm at once; other modes wait DISARM_DELAY (throttle low)
        if landing or self.main_mode in (AP_LAND, AP_RTL) or (self.main_mode == AP_AUTO and nav is not None and nav[0] in ("mission_land", "rtl")):
            self._disarm("")
            if self.main_mode == AP_AUTO:
                self.mission.current = max(len(self.mission.items) - 1, 1)
            return
        self._set_phase(IDLE)
        delay = self.params["DISARM_DELAY"]
        if delay > 0:
            s.timers[i] = (now + delay, lambda t: self._disarm("") if self.armed and not s.airborne(i) else None)

    def on_preflight_timeout(self, now: float) -> None:
        """Armed on the ground without taking off for COM_DISARM_PRFLT / DISARM_DELAY: auto-disarm."""
        self._disarm("auto preflight disarming")

    def on_offboard_loss(self) -> None:
        self.counters["offboard_failsafes"] += 1
        sp, self.pending = self.pending, None
        if self.px4:
            self.main_mode, self.sub_mode = PX4_MAIN_AUTO, PX4_AUTO_LOITER  # failsafe: Hold
            self._hold_here()
            self._say(4, "Failsafe activated: No offboard signal")  # hold as COM_OBL_RC_ACT 0 (Position->Hold without RC)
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

    def on_gps_fix(self, now: float) -> None:
        """Realism: the GPS got its 3-D fix."""
        self.gps_fix = True

    def on_home(self, now: float) -> None:
        """Realism: home is set here (PX4 at the first fix, ArduPilot when its EKF origin is set)."""
        s, i = self.swarm, self.index
        if not self.home_set:
            s.home[i] = s.pos[i]
            self.home_set = True
            self.outbox.append(self.home_position(now))

    # ---- params ----------------------------------------------------------------------
    def _param_value(self, k: int) -> Any:
        name = self.params.names[k]
        spec = self.params.specs[name]
        return m.MAVLink_param_value_message(name.encode(), self.params.wire_value(name), spec.type, len(self.params), k)

    def _h_param_set(self, msg: Any, now: float) -> list[Any]:
        name = _param_name(msg.param_id)
        if name not in self.params:
            return self.statustext(4, f"[pm] unknown param: {name}" if self.px4 else f"Param set: unknown parameter {name}")
        k = self.params.index(name)
        val = self.params.decode(name, msg.param_value, msg.param_type)
        if val is None:
            self.counters["rx_nan"] += 1
            return [self._param_value(k), *self.statustext(4, f"Param set {name}: not a number")]
        why = self.params.set(name, val)
        if why is not None:
            return [self._param_value(k), *self.statustext(4, f"Param set {name}: {why}")]
        self._apply_params()
        return [self._param_value(k)]

    # ---- telemetry ---------------------------------------------------------------
    def heartbeat(self) -> Any:
        if self.px4:
            base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
            if self.offboard or self.main_mode == PX4_MAIN_AUTO:
                base |= m.MAV_MODE_FLAG_GUIDED_ENABLED | m.MAV_MODE_FLAG_AUTO_ENABLED
            ap = m.MAV_AUTOPILOT_PX4
        else:  # GCS_MAVLINK_Copter::base_mode
            base = m.MAV_MODE_FLAG_STABILIZE_ENABLED | m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self.main_mode in _AP_GUIDED_FLAG_MODES:
                base |= m.MAV_MODE_FLAG_GUIDED_ENABLED
            ap = m.MAV_AUTOPILOT_ARDUPILOTMEGA
        if self.armed:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
        status = m.MAV_STATE_ACTIVE if self.armed else m.MAV_STATE_STANDBY
        return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, ap, base, self.custom_mode, status, 3)

    def home_geodetic(self) -> tuple[float, float, float]:
        """(lat, lon, alt AMSL) of this vehicle's home."""
        c = self.cfg
        lat, lon, alt = ned_to_geodetic(self.swarm.home[self.index], c.home_lat_deg, c.home_lon_deg, c.home_alt_m)
        return float(lat), float(lon), float(alt)

    def home_position(self, now: float) -> Any:
        s, i = self.swarm, self.index
        lat, lon, alt = self.home_geodetic()
        q = [math.nan] * 4 if self.cfg.realism.home_q_nan else [1.0, 0.0, 0.0, 0.0]
        local = (s.home[i] - s.spawn[i]).tolist()
        return m.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), local[0], local[1], local[2],
                                               q, 0.0, 0.0, 0.0, int(round(s.sim_time * 1e6)))

    def make_message(self, mid: int, now: float) -> Any | None:
        """Build message ``mid`` from the current state (for REQUEST_MESSAGE); None if not supported."""
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if mid == m.MAVLINK_MSG_ID_HOME_POSITION:
            return self.home_position(now) if self.home_set else None
        if mid == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | m.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | m.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | (m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if self.px4 else 0)  # ArduCopter 4.7 sets neither encode bit
            )
            ver = (1 << 24) | (16 << 16) | (0 << 8) | 255 if self.px4 else (4 << 24) | (7 << 16) | (0 << 8) | 0
            return m.MAVLink_autopilot_version_message(caps, ver, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5347000000000000 + self.sysid)
        if mid == m.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self.mission.mission_current()
        if mid in _STREAM_COL:
            snap = self.swarm.snapshot()
            return self.swarm._telemetry(self.index, mid, now, snap)
        return None

    def set_interval(self, mid: int, interval_s: float, now: float) -> None:
        """Send stream ``mid`` every ``interval_s`` simulated seconds from ``now`` (inf = off)."""
        col = _STREAM_COL[mid]
        self.swarm.intervals[self.index, col] = interval_s
        self.swarm.next_due[self.index, col] = now

    def interval(self, mid: int) -> float:
        """Current interval of stream ``mid`` in seconds (inf = off)."""
        return float(self.swarm.intervals[self.index, _STREAM_COL[mid]])

    def speed_limit(self) -> tuple[float, float, float]:
        """Current (horizontal, climb, descent) speed limits, m/s."""
        return tuple(self.swarm.speed_limits[self.index].tolist())  # type: ignore[return-value]


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


_HANDLERS: dict[int, Callable[[Vehicle, Any, float], list[Any]]] = {
    m.MAVLINK_MSG_ID_HEARTBEAT: Vehicle._h_ignore,
    m.MAVLINK_MSG_ID_SYSTEM_TIME: Vehicle._h_ignore,
    m.MAVLINK_MSG_ID_COMMAND_ACK: Vehicle._h_ignore,
    m.MAVLINK_MSG_ID_COMMAND_LONG: Vehicle._h_command_long,
    m.MAVLINK_MSG_ID_COMMAND_INT: Vehicle._h_command_int,
    m.MAVLINK_MSG_ID_SET_MODE: Vehicle._h_set_mode,
    m.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: Vehicle._h_setpoint_local,
    m.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: Vehicle._h_setpoint_global,
    m.MAVLINK_MSG_ID_TIMESYNC: Vehicle._h_timesync,
    m.MAVLINK_MSG_ID_PING: Vehicle._h_ping,
    m.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: Vehicle._h_param_request_list,
    m.MAVLINK_MSG_ID_PARAM_REQUEST_READ: Vehicle._h_param_request_read,
    m.MAVLINK_MSG_ID_PARAM_SET: Vehicle._h_param_set,
    m.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: Vehicle._h_request_data_stream,
    m.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: Vehicle._h_ftp,
    m.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE: Vehicle._h_rc_override,
    **{mid: Vehicle._h_mission for mid in (
        m.MAVLINK_MSG_ID_MISSION_COUNT, m.MAVLINK_MSG_ID_MISSION_ITEM_INT, m.MAVLINK_MSG_ID_MISSION_ITEM,
        m.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, m.MAVLINK_MSG_ID_MISSION_REQUEST_INT, m.MAVLINK_MSG_ID_MISSION_REQUEST,
        m.MAVLINK_MSG_ID_MISSION_CLEAR_ALL, m.MAVLINK_MSG_ID_MISSION_SET_CURRENT, m.MAVLINK_MSG_ID_MISSION_ACK)},
}
"""Message id -> handler."""

_COMMANDS: dict[int, Callable[..., list[Any]]] = {
    m.MAV_CMD_COMPONENT_ARM_DISARM: Vehicle._c_arm,
    m.MAV_CMD_NAV_TAKEOFF: Vehicle._c_takeoff,
    m.MAV_CMD_NAV_LAND: Vehicle._c_land,
    m.MAV_CMD_NAV_RETURN_TO_LAUNCH: Vehicle._c_rtl,
    m.MAV_CMD_DO_SET_MODE: Vehicle._c_set_mode,
    m.MAV_CMD_DO_REPOSITION: Vehicle._c_reposition,
    m.MAV_CMD_MISSION_START: Vehicle._c_mission_start,
    m.MAV_CMD_DO_SET_MISSION_CURRENT: Vehicle._c_set_current,
    m.MAV_CMD_REQUEST_MESSAGE: Vehicle._c_request_message,
    m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: Vehicle._c_capabilities,
    m.MAV_CMD_GET_HOME_POSITION: Vehicle._c_capabilities,
    m.MAV_CMD_SET_MESSAGE_INTERVAL: Vehicle._c_set_interval,
    m.MAV_CMD_GET_MESSAGE_INTERVAL: Vehicle._c_get_interval,
    m.MAV_CMD_DO_CHANGE_SPEED: Vehicle._c_change_speed,
    m.MAV_CMD_DO_SET_HOME: Vehicle._c_set_home,
}
"""MAV_CMD -> handler (COMMAND_LONG and COMMAND_INT alike); anything else is UNSUPPORTED with a STATUSTEXT."""


class Swarm:
    """All vehicles of one SITL run: batched state + per-vehicle MAVLink state machines.

    Tensors (float64, CPU, batch dimension = vehicle ``N``):
    ``pos``/``vel`` ``(N, 3)`` NED metres / m/s in the swarm frame (origin = the configured home);
    ``spawn`` ``(N, 3)`` each vehicle's local-frame origin (LOCAL_POSITION_NED); ``home`` ``(N, 3)``
    each vehicle's home (HOME_POSITION, RTL, relative altitude); ``target``/``vel_ff``/``gain``
    ``(N, 3)`` the control law; ``speed_limits``/``nav_limits`` ``(N, 3)`` (horizontal, climb,
    descent) m/s; ``accept`` ``(N, 2)`` acceptance radii of the current target; ``land_speed``
    ``(N, 4)`` the landing profile (slow, fast, low alt, high alt); ``circle`` ``(N, 4)``
    (centre N, centre E, radius, rate rad/s); ``armed``/``flown``/``landed`` ``(N,)`` bool;
    ``phase`` ``(N,)`` int; ``ground_since``/``prflt_s``/``offboard_timeout``/``last_setpoint_t``
    ``(N,)``; ``intervals``/``next_due`` ``(N, S)`` the telemetry schedule of S streams (seconds,
    inf = off); ``landmarks`` ``(M, 3)``. Per-tick work (guidance, physics, events, the schedule,
    peer sensing and attacks) is batched; Python runs per message built and per event that fires.
    """

    dtype = torch.float64

    def __init__(self, cfg: SitlConfig, *, generator: torch.Generator | None = None, truth_log: Any = None, device: torch.device | str = "cpu") -> None:
        """``generator``: the swarm's RNG (sensor noise, attacks; default seeded with ``cfg.seed``, on ``device``);
        ``truth_log``: a text stream for the JSON-lines truth log; ``device``: where the state tensors live."""
        self.cfg = cfg
        self.device = torch.device(device)
        n = cfg.n_vehicles
        self.n = n
        self.px4 = cfg.autopilot == "px4"
        dt, dev = self.dtype, self.device
        self.generator = generator if generator is not None else torch.Generator(device=self.device).manual_seed(cfg.seed)
        if cfg.spawn_ned_m is not None:
            spawn = torch.tensor(cfg.spawn_ned_m, dtype=dt, device=dev)
        else:
            cols = math.ceil(math.sqrt(n))
            idx = torch.arange(n, device=dev)
            rows, colsi = idx // cols, idx % cols
            off = (cols - 1) / 2.0
            spawn = torch.stack([(rows.to(dt) - off) * cfg.spawn_spacing_m, (colsi.to(dt) - off) * cfg.spawn_spacing_m, torch.zeros(n, dtype=dt, device=dev)], dim=-1)
        self.spawn = spawn
        self.home = spawn.clone()
        self.pos = spawn.clone()
        self.vel = torch.zeros(n, 3, dtype=dt, device=dev)
        self.target = spawn.clone()
        self.vel_ff = torch.zeros(n, 3, dtype=dt, device=dev)
        self.gain = torch.zeros(n, 3, dtype=dt, device=dev)
        self.accel = torch.zeros(n, 3, dtype=dt, device=dev)
        self.armed = torch.zeros(n, dtype=torch.bool, device=dev)
        self.flown = torch.zeros(n, dtype=torch.bool, device=dev)
        self.landed = torch.zeros(n, dtype=torch.bool, device=dev)
        self.phase = torch.zeros(n, dtype=torch.int64, device=dev)
        self.accept = torch.full((n, 2), _BIG, dtype=dt, device=dev)
        self.nav_limits = torch.full((n, 3), math.inf, dtype=dt, device=dev)
        self.cruise_override = torch.full((n,), math.inf, dtype=dt, device=dev)
        self.land_speed = torch.zeros(n, 4, dtype=dt, device=dev)
        self.circle = torch.zeros(n, 4, dtype=dt, device=dev)
        self.ground_since = torch.full((n,), math.inf, dtype=dt, device=dev)
        self.prflt_s = torch.full((n,), math.inf, dtype=dt, device=dev)
        self.offboard_timeout = torch.full((n,), cfg.offboard_timeout, dtype=dt, device=dev)
        self.landmarks = torch.tensor(cfg.landmarks_ned_m, dtype=dt, device=dev).reshape(-1, 3)
        self.malicious = torch.zeros(1, n, dtype=torch.bool, device=dev)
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
        self.text_id = 0
        self._resting = False
        """All disarmed, still on the ground, apart: physics steps would change nothing and are skipped."""
        self.timers: dict[int, tuple[float, Callable[[float], Any]]] = {}
        """Vehicle index -> (due time, callback(now)): holds, loiters, disarm delays."""
        self.uploading: set[int] = set()
        """Vehicles with a mission upload in progress (polled for re-requests and time-outs)."""
        self.land_detect_s = _LAND_DETECT_S[cfg.autopilot]
        self.gps_fix_pending = cfg.realism.gps_fix_delay_s > 0
        self.home_pending = cfg.realism.gps_fix_delay_s + cfg.realism.home_delay_s > 0
        self._rates = streams.default_rates(self.px4, cfg.telemetry_rate_hz, cfg.status_rate_hz, cfg.heartbeat_rate_hz, cfg.home_rate_hz,
                                            cfg.realism.streams_on_request)
        # stream schedule (N, S): interval (s, inf = off) and next due time of every vehicle's streams
        self.intervals = torch.tensor([[streams.interval_s(self._rates[name]) for name in streams.STREAM_NAMES]] * n, dtype=dt, device=dev)
        self.next_due = torch.zeros(n, len(_STREAM_IDS), dtype=dt, device=dev)
        self.last_setpoint_t = torch.full((n,), -math.inf, dtype=dt, device=dev)
        self.sp_timeout = torch.ones(n, dtype=torch.bool, device=dev)
        """(N,) the active setpoint falls under the offboard-loss timeout (PX4: always; ArduCopter: velocity targets only)."""
        self.speed_limits = torch.full((n, 3), cfg.max_speed_m_s, dtype=dt, device=dev)
        """(N, 3) per-vehicle horizontal / climb / descent speed limits, m/s (MAV_CMD_DO_CHANGE_SPEED; <= max_speed_m_s)."""
        self.vehicles = [Vehicle(self, i) for i in range(n)]
        self.truth_log = truth_log
        if truth_log is not None:
            self._log({"kind": "header", "config": _jsonable(cfg), "malicious_sysids": list(cfg.byzantine), "attack": _jsonable(self.attack), "landmarks_ned_m": self.landmarks.tolist(), "spawn_ned_m": self.spawn.tolist()})

    # ---- helpers ------------------------------------------------------------------
    def airborne(self, i: int) -> bool:
        """True when vehicle index i is more than 5 cm above the ground."""
        return float(self.pos[i, 2]) < -0.05

    def default_interval(self, mid: int) -> float:
        """The boot-time interval (s) of stream ``mid`` (what SET_MESSAGE_INTERVAL with 0 restores)."""
        name = streams.STREAM_NAMES[_STREAM_COL[mid]]
        return streams.interval_s(self._rates[name])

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

    # ---- guidance and physics ------------------------------------------------------
    def guidance(self) -> Tensor:
        """The commanded velocity (N, 3) of every vehicle: position/velocity law, landing profile, circles, limits."""
        v_cmd = self.vel_ff + self.gain * (self.target - self.pos)
        ph = self.phase
        land = ph == LAND
        if bool(land.any()):
            h = -self.pos[:, 2]  # height above the (flat) ground
            ls = self.land_speed
            span = torch.clamp(ls[:, 3] - ls[:, 2], min=1e-6)
            frac = torch.clamp((h - ls[:, 2]) / span, 0.0, 1.0)
            vd = ls[:, 0] + frac * (ls[:, 1] - ls[:, 0])
            v_cmd[:, 2] = torch.where(land, vd, v_cmd[:, 2])
        circ = ph == CIRCLE
        if bool(circ.any()):
            c = self.circle
            rel = self.pos[:, :2] - c[:, :2]
            r = torch.clamp(torch.linalg.vector_norm(rel, dim=-1), min=1e-6)
            u = rel / r[:, None]
            tangent = torch.stack([-u[:, 1], u[:, 0]], dim=-1) * (c[:, 3] * c[:, 2])[:, None]
            radial = u * (self.cfg.position_gain_1_s * (c[:, 2] - r))[:, None]
            v_cmd[:, :2] = torch.where(circ[:, None], tangent + radial, v_cmd[:, :2])
        return limit_velocity(v_cmd, torch.minimum(self.speed_limits, self.nav_limits), self.cfg.max_speed_m_s)

    def step_physics(self) -> None:
        """One batched step of ``physics_dt_s``: guidance, then :func:`sim.sitl.dynamics.multirotor_step`.

        While every vehicle is disarmed, at rest on the ground, the step is skipped: it would change nothing
        (``multirotor_step`` moves positions by the old velocity, zero, and zeroes the velocity of disarmed
        vehicles on the ground, whatever force acts); a test pins the equality."""
        c = self.cfg
        if self._resting:
            if not bool(self.armed.any()):
                self.sim_time += c.physics_dt_s
                self.steps += 1
                return
            self._resting = False
        v_cmd = self.guidance()
        self.pos, self.vel, self.accel = multirotor_step(
            self.pos, self.vel, v_cmd, self.armed, dt=c.physics_dt_s, damping=self.damping, max_speed=c.max_speed_m_s,
            max_accel=c.max_accel_m_s2, mass=c.mass_kg, radius=c.vehicle_radius_m, contact_force=c.contact_force,
            contact_margin=c.contact_margin_m, loop=c.multirotor)
        self.sim_time += c.physics_dt_s
        self.steps += 1
        if not bool(self.armed.any()) and bool((self.pos[:, 2] >= 0.0).all()) and not bool(self.vel.any()):
            self.accel.zero_()
            self._resting = True

    def _events(self, now: float) -> None:
        """Phase transitions detected in batch; Python only for the vehicles where one fires."""
        if self.timers:
            self._run_timers(now)
        if self.gps_fix_pending and now >= self.cfg.realism.gps_fix_delay_s:
            self.gps_fix_pending = False
            for v in self.vehicles:
                v.on_gps_fix(now)
        if self.home_pending and now >= self.vehicles[0].home_t:
            self.home_pending = False
            for v in self.vehicles:
                v.on_home(now)
        if not bool(self.armed.any()):
            self.ground_since.fill_(math.inf)
            return  # nothing armed: no takeoff, landing, failsafe or target to watch
        ph = self.phase
        d = self.target - self.pos
        herr = torch.linalg.vector_norm(d[:, :2], dim=-1)
        nav = (ph == TAKEOFF) | (ph == GOTO)
        reached = nav & (herr < self.accept[:, 0]) & (d[:, 2].abs() < self.accept[:, 1])
        air = self.pos[:, 2] < -_FLOWN_ALT_M
        newly = self.armed & air & ~self.flown
        self.flown |= self.armed & air
        if bool(newly.any()):
            for i in newly.nonzero().flatten().tolist():
                v = self.vehicles[i]
                v.auto_armed = True
                if v.px4:
                    v._say(6, "Takeoff detected")
        on_ground = self.pos[:, 2] >= -0.05
        armed_g = self.armed & on_ground & (ph != TAKEOFF)
        self.ground_since = torch.where(armed_g, torch.where(torch.isinf(self.ground_since), torch.full_like(self.ground_since, now), self.ground_since),
                                        torch.full_like(self.ground_since, math.inf))
        dur = now - self.ground_since
        self.landed &= ~air
        land_evt = armed_g & ~self.landed & (self.flown | (ph == LAND)) & (dur >= self.land_detect_s)
        prflt = armed_g & ~self.flown & (ph != LAND) & (dur >= self.prflt_s)
        lost = (ph == SETPOINT) & self.sp_timeout & (now - self.last_setpoint_t > self.offboard_timeout)
        any_evt = reached | land_evt | prflt | lost
        if bool(any_evt.any()):
            for i in reached.nonzero().flatten().tolist():
                self.vehicles[i].on_reached(now)
            for i in land_evt.nonzero().flatten().tolist():
                self.vehicles[i].on_land_detected(now)
            for i in prflt.nonzero().flatten().tolist():
                if self.vehicles[i].armed:
                    self.vehicles[i].on_preflight_timeout(now)
            for i in lost.nonzero().flatten().tolist():
                if self.vehicles[i].offboard:
                    self.vehicles[i].on_offboard_loss()

    def _run_timers(self, now: float) -> None:
        for i, (due, fn) in list(self.timers.items()):
            if now >= due and self.timers.get(i, (None,))[0] == due:
                del self.timers[i]
                fn(now)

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
        speed = torch.linalg.vector_norm(self.vel[:, :2], dim=-1)
        return {
            "lat_e7": torch.round(lat * 1e7).to(torch.int64).tolist(),
            "lon_e7": torch.round(lon * 1e7).to(torch.int64).tolist(),
            "alt_mm": torch.round(alt * 1000).to(torch.int64).tolist(),
            "rel_alt_mm": torch.round((self.home[:, 2] - self.pos[:, 2]) * 1000).to(torch.int64).tolist(),
            "vel_cm": torch.round(self.vel * 100).clamp(-32767, 32767).to(torch.int64).tolist(),
            "local": local.tolist(),
            "vel": self.vel.tolist(),
            "roll": roll.tolist(),
            "pitch": pitch.tolist(),
            "yaw": yaw.tolist(),
            "down": self.pos[:, 2].tolist(),
            "gspeed": speed.tolist(),
            "alt": alt.tolist(),
            "climb": (-self.vel[:, 2]).tolist(),
        }

    def _telemetry(self, i: int, mid: int, now: float, snap: dict[str, list]) -> Any:
        v = self.vehicles[i]
        tb = self.boot_ms()
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            return v.heartbeat()
        if mid == m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            vc = snap["vel_cm"][i]
            hdg = int(round(math.degrees(snap["yaw"][i]) * 100)) % 36000
            if not v.gps_fix:
                if not self.cfg.realism.zero_position_before_fix:
                    return None  # PX4: no global position before a fix
                return m.MAVLink_global_position_int_message(tb, 0, 0, 0, 0, 0, 0, 0, hdg)
            return m.MAVLink_global_position_int_message(tb, snap["lat_e7"][i], snap["lon_e7"][i], snap["alt_mm"][i], snap["rel_alt_mm"][i], vc[0], vc[1], vc[2], hdg)
        if mid == m.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if not self.px4 and (not v.gps_fix or self.sim_time < v.arm_ready_t):
                return None  # ArduPilot: no local position before its EKF uses the GPS
            p, vv = snap["local"][i], snap["vel"][i]
            return m.MAVLink_local_position_ned_message(tb, p[0], p[1], p[2], vv[0], vv[1], vv[2])
        if mid == m.MAVLINK_MSG_ID_ATTITUDE:
            return m.MAVLink_attitude_message(tb, snap["roll"][i], snap["pitch"][i], snap["yaw"][i], 0.0, 0.0, 0.0)
        if mid == m.MAVLINK_MSG_ID_SYS_STATUS:
            present = (
                m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL | m.MAV_SYS_STATUS_SENSOR_3D_MAG
                | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | m.MAV_SYS_STATUS_SENSOR_GPS | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                | m.MAV_SYS_STATUS_AHRS | m.MAV_SYS_STATUS_SENSOR_BATTERY | m.MAV_SYS_STATUS_PREARM_CHECK
            )
            # the geofence bit: present and enabled only with FENCE_ENABLE (ArduPilot), always healthy (no breach), as
            # ArduPilot reports it; MAVProxy says "fence breach" whenever the health bit is clear, present or not
            fence = m.MAV_SYS_STATUS_GEOFENCE if (not self.px4 and v.params["FENCE_ENABLE"]) else 0
            enabled = present | fence
            health = present | m.MAV_SYS_STATUS_GEOFENCE
            if not v.gps_fix:
                health &= ~(m.MAV_SYS_STATUS_SENSOR_GPS | m.MAV_SYS_STATUS_PREARM_CHECK)
            if not v.armed:
                enabled &= ~m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            return m.MAVLink_sys_status_message(present | fence, enabled, health, 100, 16200, 500 if v.armed else 0, 100, 0, 0, 0, 0, 0, 0)
        if mid == m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            ph = v.phase
            if ph == TAKEOFF:
                landed = m.MAV_LANDED_STATE_TAKEOFF
            elif ph == LAND and snap["down"][i] < -0.05:
                landed = m.MAV_LANDED_STATE_LANDING
            elif snap["down"][i] < -0.05:
                landed = m.MAV_LANDED_STATE_IN_AIR
            else:
                landed = m.MAV_LANDED_STATE_ON_GROUND
            return m.MAVLink_extended_sys_state_message(m.MAV_VTOL_STATE_UNDEFINED, landed)
        if mid == m.MAVLINK_MSG_ID_HOME_POSITION:
            return v.home_position(now) if v.home_set else None
        if mid == m.MAVLINK_MSG_ID_VFR_HUD:
            hdg = int(round(math.degrees(snap["yaw"][i]))) % 360
            return m.MAVLink_vfr_hud_message(snap["gspeed"][i], snap["gspeed"][i], hdg, 50 if v.armed else 0, snap["alt"][i], snap["climb"][i])
        if mid == m.MAVLINK_MSG_ID_GPS_RAW_INT:
            if v.gps_fix:  # ArduPilot SITL's simulated GPS reports RTK fixed (6), PX4 SIH a 3-D fix
                return m.MAVLink_gps_raw_int_message(int(round(self.sim_time * 1e6)), 3 if self.px4 else 6, snap["lat_e7"][i], snap["lon_e7"][i], snap["alt_mm"][i],
                                                     70, 110, int(round(snap["gspeed"][i] * 100)), int(round(math.degrees(snap["yaw"][i]) * 100)) % 36000, 12)
            return m.MAVLink_gps_raw_int_message(int(round(self.sim_time * 1e6)), 1, 0, 0, 0, 65535, 65535, 0, 65535, 0)
        if mid == m.MAVLINK_MSG_ID_BATTERY_STATUS:
            return m.MAVLink_battery_status_message(0, m.MAV_BATTERY_FUNCTION_ALL, m.MAV_BATTERY_TYPE_LIPO, 32767, [4050, 4050, 4050, 4050] + [65535] * 6,
                                                    500 if v.armed else 0, -1, -1, 100)
        if mid == m.MAVLINK_MSG_ID_SYSTEM_TIME:
            return m.MAVLink_system_time_message(0, tb)  # no wall clock in simulated time (as a SITL without a GPS time)
        if mid == m.MAVLINK_MSG_ID_MISSION_CURRENT:
            return v.mission.mission_current()
        return self._telemetry_extra(i, v, mid, tb, snap)

    def _telemetry_extra(self, i: int, v: "Vehicle", mid: int, tb: int, snap: dict[str, list]) -> Any:
        """The messages sent only when asked for (SET_MESSAGE_INTERVAL / ArduPilot's stream groups)."""
        us = int(round(self.sim_time * 1e6))
        if mid == m.MAVLINK_MSG_ID_RC_CHANNELS:  # no RC: sticks centred, throttle low (as ArduPilot SITL's defaults)
            ch = [1500, 1500, 1000, 1500] + [1500] * 12 + [0, 0]
            return m.MAVLink_rc_channels_message(tb, 16, *ch, 255)
        if mid == m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            pwm = 1500 if v.armed else 1000
            return m.MAVLink_servo_output_raw_message(us & 0xFFFFFFFF, 0, pwm, pwm, pwm, pwm, 0, 0, 0, 0)
        if mid == m.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT:
            d = (self.target[i] - self.pos[i]).tolist()
            bearing = int(round(math.degrees(math.atan2(d[1], d[0])))) % 360
            return m.MAVLink_nav_controller_output_message(math.degrees(snap["roll"][i]), math.degrees(snap["pitch"][i]), bearing, bearing,
                                                           min(int(round(math.hypot(d[0], d[1]))), 65535), -d[2], 0.0, 0.0)
        if mid == m.MAVLINK_MSG_ID_POWER_STATUS:
            return m.MAVLink_power_status_message(5000, 0, 0)
        if mid == m.MAVLINK_MSG_ID_RAW_IMU:
            a = self.accel[i].tolist()
            mg = [int(round(x / 9.81 * 1000)) for x in (a[0], a[1], a[2] - 9.81)]
            return m.MAVLink_raw_imu_message(us, *mg, 0, 0, 0, 200, 0, 400)
        if mid == m.MAVLINK_MSG_ID_SCALED_PRESSURE:  # ISA pressure at the vehicle's altitude
            hpa = 1013.25 * (1.0 - 2.25577e-5 * snap["alt"][i]) ** 5.25588
            return m.MAVLink_scaled_pressure_message(tb, hpa, 0.0, 2500)
        if mid == m.MAVLINK_MSG_ID_VIBRATION:
            return m.MAVLink_vibration_message(us, 0.01, 0.01, 0.01, 0, 0, 0)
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
        sent_np = sent.detach().cpu().numpy()
        vis_np = visible.detach().cpu().numpy()
        out: list[tuple[int, Any]] = []
        for kind, lo, hi, id_off in ((m.SWARM_ENTITY_VEHICLE, 0, n, 1), (m.SWARM_ENTITY_LANDMARK, n, n + mlm, -n)):
            if hi <= lo:
                continue
            if bool(vis_np[:, lo:hi].all()):  # everyone sees everything (no sensing range): one batch for all reporters
                out.extend(self._report_chunks(kind, id_off, tb, sent_np[:, lo:hi], np.arange(lo, hi), range(n)))
                continue
            for i in range(n):
                idx = np.nonzero(vis_np[i, lo:hi])[0] + lo
                if idx.size:
                    out.extend(self._report_chunks(kind, id_off, tb, sent_np[i:i + 1, idx], idx, (i,)))
        return out

    def peer_reports_at(self, pos_ned_m: Any, t_s: float) -> list[tuple[int, Any]]:
        """:meth:`peer_reports` with the state set to given positions ``(N, 3)`` NED m and simulated time ``t_s``:
        the sensing of vehicles whose positions come from elsewhere (recorded flights, real autopilots' telemetry)."""
        self.pos = torch.as_tensor(pos_ned_m, dtype=self.dtype, device=self.device).clone()
        self.sim_time = float(t_s)
        return self.peer_reports(t_s)

    @staticmethod
    def _report_chunks(kind: int, id_off: int, tb: int, rel: np.ndarray, ents: np.ndarray, reporters) -> list[tuple[int, Any]]:
        """SWARM_PEER_REPORTs of ``reporters`` (R of them) about entities ``ents`` (K), ``rel`` (R, K, 3) NED offsets:
        chunks of PEER_REPORT_MAX, the last one zero-padded."""
        cap = dialect.PEER_REPORT_MAX
        r, k = rel.shape[0], rel.shape[1]
        nch = -(-k // cap)
        pad = np.zeros((r, nch * cap, 3))
        pad[:, :k] = rel
        grid = pad.reshape(r, nch, cap, 3).transpose(3, 0, 1, 2).tolist()  # [axis][reporter][chunk][slot]
        ids = np.zeros(nch * cap, dtype=np.int64)
        ids[:k] = ents + id_off
        ids_l = ids.reshape(nch, cap).tolist()
        counts = [cap] * (nch - 1) + [k - cap * (nch - 1)]
        make = m.MAVLink_swarm_peer_report_message
        out = []
        for j, i in enumerate(reporters):
            north, east, down = grid[0][j], grid[1][j], grid[2][j]
            for c in range(nch):
                out.append((i, make(tb, kind, c, nch, counts[c], ids_l[c], north[c], east[c], down[c])))
        return out

    def tick(self, now: float) -> list[tuple[int, Any]]:
        """Advance to simulated time ``now`` and return the messages due, as ``(vehicle index, msg)``."""
        self.advance(now)
        self._events(now)
        out: list[tuple[int, Any]] = []
        if self.uploading:
            for i in list(self.uploading):
                v = self.vehicles[i]
                out.extend((i, x) for x in v.mission.poll(now))
                if v.mission.upload is None:
                    self.uploading.discard(i)
        for v in self.vehicles:
            if v.outbox:
                out.extend((v.index, x) for x in v.outbox)
                v.outbox.clear()
        due = (self.next_due <= now) & torch.isfinite(self.intervals)  # (N, S)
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
