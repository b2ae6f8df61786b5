"""One MAVLink client that records what an autopilot answers, to diff a real PX4 / ArduCopter SITL
against the matching flavour of the project's SITL.

    python bench/fidelity.py record --url tcp:127.0.0.1:5760 --flavour ardupilot --out real_ap.json   # a real ArduCopter
    python bench/fidelity.py record --url udpin:127.0.0.1:14540 --flavour px4 --out real_px4.json     # a real PX4
    python bench/fidelity.py record --sitl ardupilot --realism real --out sitl_ap.json                # the project's SITL, in-process
    python bench/fidelity.py diff real_ap.json sitl_ap.json [--markdown table.md]
    python bench/fidelity.py --quick     # record both flavours of the project's SITL (no flight) and diff them

What it records (everything with bounded waits; a missing answer is recorded as such):

- the first HEARTBEAT (autopilot, type, base_mode, custom_mode, system_status);
- the telemetry set and rates (Hz) a client gets without asking, then after the requests MAVProxy
  makes (REQUEST_DATA_STREAM all at 4 Hz) and after SET_MESSAGE_INTERVAL(VFR_HUD, 2 Hz);
- GPS fix / home behaviour: GLOBAL_POSITION_INT before the fix (all zeros?), the time to a 3-D fix,
  HOME_POSITION (q, when it first arrives), whether home moves when arming elsewhere;
- parameters: count, and MAV_PARAM_TYPE and value of the ones the SITL has;
- COMMAND_ACK results (and the STATUSTEXTs within 1 s) of everyday commands and mode changes;
- the mission handshake: count of a fresh vehicle, an upload (the message sequence and ACK), the
  download, an unsupported item, an unanswered upload (re-request interval, what ends it), clear,
  set current;
- with ``--fly``: arming (retried until accepted, with the refusals' reasons), takeoff, DO_REPOSITION,
  RTL (modes seen, highest altitude, mode after landing, landing-to-disarm time), a mission flown in
  AUTO / AUTO.MISSION (MISSION_ITEM_REACHED sequence) and the preflight auto-disarm delay.

``diff`` flattens two records and prints one row per key: both values and whether they agree (rates
within 25 %, times within 35 %, everything else equal). Ends with one JSON line (the counts).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import sys
import time
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
GCS_SYS, GCS_COMP = 255, 190
SITL_PARAMS = {
    "px4": ["MAV_SYS_ID", "MAV_COMP_ID", "MAV_TYPE", "SYS_AUTOSTART", "MIS_TAKEOFF_ALT", "MPC_XY_CRUISE", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP",
            "MPC_Z_VEL_MAX_DN", "MPC_TKO_SPEED", "MPC_LAND_SPEED", "MPC_LAND_ALT1", "MPC_LAND_ALT2", "NAV_ACC_RAD", "NAV_MC_ALT_RAD", "RTL_RETURN_ALT",
            "RTL_DESCEND_ALT", "RTL_LAND_DELAY", "RTL_MIN_DIST", "RTL_CONE_ANG", "COM_OF_LOSS_T", "COM_DISARM_LAND", "COM_DISARM_PRFLT"],
    "ardupilot": ["MAV_SYSID", "MAV_GCS_SYSID", "FRAME_CLASS", "FRAME_TYPE", "GUID_TIMEOUT", "WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN", "WPNAV_RADIUS",
                  "LAND_SPEED", "LAND_SPEED_HIGH", "LAND_ALT_LOW", "PILOT_SPEED_UP", "PILOT_SPEED_DN", "RTL_ALT", "RTL_ALT_FINAL", "RTL_CLIMB_MIN",
                  "RTL_CONE_SLOPE", "RTL_LOIT_TIME", "RTL_SPEED", "DISARM_DELAY", "CIRCLE_RADIUS", "CIRCLE_RATE", "AUTO_OPTIONS", "FENCE_ENABLE", "ARMING_CHECK"],
}
M_PER_DEG = 111_194.9


class Probe:
    """A GCS (sysid 255, compid 190) on one link, keeping every message from the vehicle with its arrival time."""

    def __init__(self, url: str, connect_timeout_s: float = 60.0) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYS, source_component=GCS_COMP, dialect="ardupilotmega", autoreconnect=True)
        self.t0 = time.monotonic()
        self.log: list[tuple[float, Any]] = []
        self.next_hb = 0.0
        self.sysid: int | None = None
        hb = self.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.type != mav.MAV_TYPE_GCS, connect_timeout_s)
        if hb is None:
            raise TimeoutError(f"no autopilot HEARTBEAT on {url} within {connect_timeout_s} s")
        self.sysid = hb.get_srcSystem()
        self.first_hb = hb
        self.conn.target_system, self.conn.target_component = self.sysid, 1

    def now(self) -> float:
        return time.monotonic() - self.t0

    def _heartbeat(self) -> None:
        if time.monotonic() >= self.next_hb:
            self.next_hb = time.monotonic() + 1.0
            self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)

    def pump(self, seconds: float, until=None) -> list[Any]:
        """Messages from the vehicle for ``seconds`` (or until ``until(msg)``)."""
        out = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._heartbeat()
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            if self.sysid is not None and m.get_srcSystem() != self.sysid:
                continue
            self.log.append((self.now(), m))
            out.append(m)
            if until is not None and until(m):
                break
        return out

    def wait(self, pred, seconds: float) -> Any:
        got = self.pump(seconds, until=pred)
        return got[-1] if got and pred(got[-1]) else None

    @staticmethod
    def texts(msgs: list[Any]) -> list[str]:
        """STATUSTEXTs, MAVLink 2 chunks (same nonzero id) joined."""
        out: list[str] = []
        last = 0
        for m in msgs:
            if m.get_type() != "STATUSTEXT":
                continue
            cid = getattr(m, "id", 0)
            if cid and cid == last and getattr(m, "chunk_seq", 0) > 0:
                out[-1] += m.text
            else:
                out.append(m.text)
            last = cid
        return out

    def command(self, cmd: int, *p: float, frame: int | None = None, x: int = 0, y: int = 0, wait_s: float = 3.0) -> dict:
        """Send a COMMAND_LONG (or COMMAND_INT with ``frame``); the ACK's result and the STATUSTEXTs within 1 s."""
        pp = list(p) + [0.0] * (7 - len(p))
        if frame is None:
            self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *pp)
        else:
            self.conn.mav.command_int_send(self.sysid, 1, frame, cmd, 0, 0, *pp[:4], x, y, pp[6])
        got = self.pump(wait_s, until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd and m.result != mav.MAV_RESULT_IN_PROGRESS)
        ack = [m for m in got if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        got += self.pump(1.0)
        return {"result": _result_name(ack[-1].result) if ack else "no ACK", "texts": self.texts(got)}

    def rates(self, seconds: float) -> dict[str, float]:
        got = self.pump(seconds)
        counts: dict[str, int] = {}
        for m in got:
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        return {k: round(v / seconds, 2) for k, v in sorted(counts.items())}

    def last(self, mtype: str, since: float = 0.0) -> Any:
        """The newest ``mtype`` message received after ``since`` (s since connect), or None."""
        for t, m in reversed(self.log):
            if t < since:
                return None
            if m.get_type() == mtype:
                return m
        return None

    def position(self) -> tuple[float, float, float] | None:
        """Last (lat, lon, relative alt m) seen."""
        for _, m in reversed(self.log):
            if m.get_type() == "GLOBAL_POSITION_INT" and (m.lat or m.lon):
                return m.lat * 1e-7, m.lon * 1e-7, m.relative_alt * 1e-3
        return None

    def mode(self) -> tuple[int, bool] | None:
        for _, m in reversed(self.log):
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                return m.custom_mode, bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        return None


def _result_name(r: int) -> str:
    e = mav.enums["MAV_RESULT"].get(r)
    return e.name.replace("MAV_RESULT_", "") if e else str(r)


def _mission_result_name(r: int) -> str:
    e = mav.enums["MAV_MISSION_RESULT"].get(r)
    return e.name.replace("MAV_MISSION_", "") if e else str(r)


def _mode_name(px4: bool, custom_mode: int) -> str:
    from sim.sitl.flavours import mode_name

    return mode_name(px4, (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF) if px4 else mode_name(False, custom_mode)


def _mode_change(p: Probe, px4: bool, name: str) -> dict:
    """A mode change's ACK and texts, and the mode the HEARTBEAT shows 1.5 s later."""
    r = _set_mode(p, px4, name)
    p.pump(1.5)
    md = p.mode()
    r["heartbeat_mode"] = _mode_name(px4, md[0]) if md else None
    return r


def _set_mode(p: Probe, px4: bool, name: str) -> dict:
    from sim.sitl.flavours import AP_MODES, PX4_AUTO_SUB, PX4_MAIN

    if px4:
        main, _, sub = name.partition(".")
        return p.command(mav.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN[main], PX4_AUTO_SUB[sub] if sub else 0)
    num = {v: k for k, v in AP_MODES.items()}[name]
    return p.command(mav.MAV_CMD_DO_SET_MODE, 1, num)


def _item(seq: int, cmd: int, lat: float = 0.0, lon: float = 0.0, alt: float = 0.0, frame: int = 3) -> Any:
    return mav.MAVLink_mission_item_int_message(0, 1, seq, frame, cmd, 0, 1, 0, 0, 0, 0, int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0)


def _upload(p: Probe, items: list[Any], timeout_s: float = 10.0) -> dict:
    """Answer the vehicle's requests; returns the message sequence, the ACK and the STATUSTEXTs meanwhile."""
    seq_log: list[str] = []
    t0 = p.now()
    p.conn.mav.mission_count_send(p.sysid, 1, len(items), 0)
    end = time.monotonic() + timeout_s
    ack = None
    while time.monotonic() < end:
        got = p.pump(0.5, until=lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"))
        for m in got:
            t = m.get_type()
            if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                seq_log.append(f"{t}({m.seq})")
                it = items[m.seq]
                it.target_system = p.sysid
                if t == "MISSION_REQUEST":
                    p.conn.mav.send(mav.MAVLink_mission_item_message(p.sysid, 1, it.seq, it.frame, it.command, 0, 1, 0, 0, 0, 0, it.x * 1e-7, it.y * 1e-7, it.z, 0))
                else:
                    p.conn.mav.send(it)
            elif t == "MISSION_ACK":
                ack = _mission_result_name(m.type)
                seq_log.append(f"MISSION_ACK({ack})")
        if ack is not None:
            break
    p.pump(0.5)
    return {"sequence": seq_log, "ack": ack or "no ACK", "texts": p.texts([m for t, m in p.log if t >= t0])}


def _download(p: Probe) -> dict:
    p.conn.mav.mission_request_list_send(p.sysid, 1, 0)
    cnt = p.wait(lambda m: m.get_type() == "MISSION_COUNT", 3.0)
    if cnt is None:
        return {"count": "no MISSION_COUNT"}
    items = []
    for k in range(cnt.count):
        p.conn.mav.mission_request_int_send(p.sysid, 1, k, 0)
        it = p.wait(lambda m: m.get_type() == "MISSION_ITEM_INT" and m.seq == k, 3.0)
        items.append(None if it is None else {"command": it.command, "frame": it.frame})
    p.conn.mav.mission_ack_send(p.sysid, 1, 0, 0)
    return {"count": cnt.count, "items": items}


def record(url: str, flavour: str, fly: bool, listen_s: float = 8.0, unrequested_s: float = 3.0) -> dict:
    px4 = flavour == "px4"
    p = Probe(url)
    hb = p.first_hb
    rec: dict[str, Any] = {"url": url, "flavour": flavour}
    rec["heartbeat"] = {"autopilot": hb.autopilot, "type": hb.type, "base_mode": hb.base_mode, "custom_mode": hb.custom_mode,
                        "mode": _mode_name(px4, hb.custom_mode), "system_status": hb.system_status, "mavlink_version": hb.mavlink_version}
    # ---- boot: what comes without asking; GPS fix and home
    boot = p.rates(unrequested_s)  # short, so that ArduPilot's pre-fix traffic comes after the request below
    rec["telemetry_unrequested_hz"] = boot
    # ---- what MAVProxy asks for at connect (ArduPilot streams nothing until asked)
    p.conn.mav.request_data_stream_send(p.sysid, 1, mav.MAV_DATA_STREAM_ALL, 4, 1)
    fix = p.wait(lambda m: (m.get_type() == "GPS_RAW_INT" and m.fix_type >= 3) or (m.get_type() == "GLOBAL_POSITION_INT" and (m.lat or m.lon)), 90.0)
    gpi = [m for _, m in p.log if m.get_type() == "GLOBAL_POSITION_INT"]
    t_fix = next((t for t, m in p.log if (m.get_type() == "GPS_RAW_INT" and m.fix_type >= 3) or (m.get_type() == "GLOBAL_POSITION_INT" and (m.lat or m.lon))), None)
    rec["gps"] = {
        "global_position_before_fix": ("zeros" if gpi and not (gpi[0].lat or gpi[0].lon) else ("none" if not gpi else "valid at once")),
        "seconds_to_fix_since_connect": round(t_fix, 1) if fix is not None and t_fix is not None else "no fix within 90 s",
    }
    p.pump(1.0)
    rec["telemetry_after_request_data_stream_4hz"] = p.rates(listen_s)
    rec["set_message_interval_vfr_hud_2hz"] = p.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_VFR_HUD, 500_000)
    rec["vfr_hud_after_interval_hz"] = p.rates(5.0).get("VFR_HUD", 0.0)
    # ---- home
    streamed = p.last("HOME_POSITION")
    rec["get_home_position"] = p.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)
    home = p.last("HOME_POSITION") or p.wait(lambda m: m.get_type() == "HOME_POSITION", 3.0)
    rec["home"] = {"streamed_before_request": streamed is not None, "received": home is not None,
                   "q": None if home is None else ["nan" if math.isnan(v) else round(v, 3) for v in home.q]}
    # ---- parameters
    p.conn.mav.param_request_list_send(p.sysid, 1)
    params: dict[str, Any] = {}
    count = None
    end = time.monotonic() + 60.0
    while time.monotonic() < end and (count is None or len(params) < count):
        got = p.pump(1.0)
        pv = [m for m in got if m.get_type() == "PARAM_VALUE"]
        for m in pv:
            params[m.param_id] = m
            count = m.param_count
        if not pv and count is not None:
            break
    rec["params"] = {"count": count, "received": len(params)}
    for name in SITL_PARAMS[flavour]:
        m = params.get(name)
        if m is None:
            rec["params"][name] = "absent"
            continue
        v = m.param_value
        if px4 and m.param_type != mav.MAV_PARAM_TYPE_REAL32:
            v = struct.unpack("<i", struct.pack("<f", v))[0]
        rec["params"][name] = {"type": mav.enums["MAV_PARAM_TYPE"][m.param_type].name.replace("MAV_PARAM_TYPE_", ""), "value": round(float(v), 4)}
    # ---- AUTOPILOT_VERSION, everyday commands, modes
    rec["request_autopilot_version"] = p.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    av = [m for _, m in p.log if m.get_type() == "AUTOPILOT_VERSION"]
    if av:
        caps = av[-1].capabilities
        rec["capabilities"] = sorted(e.name.replace("MAV_PROTOCOL_CAPABILITY_", "") for k, e in mav.enums["MAV_PROTOCOL_CAPABILITY"].items() if caps & k and k < 2**32)
    cmds = {}
    cmds["unknown_command_31000"] = p.command(31000)
    cmds["takeoff_disarmed"] = p.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 5.0)
    cmds["arm_bad_param_3"] = p.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 3)
    cmds["set_interval_unknown_message"] = p.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 100_000)
    cmds["mission_start_no_mission"] = p.command(mav.MAV_CMD_MISSION_START)
    cmds["reposition_disarmed"] = p.command(mav.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, 0, 0, 10.0, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                            x=int(hb_lat(p) * 1e7), y=int(hb_lon(p) * 1e7))
    rec["commands"] = cmds
    modes = (["AUTO.LOITER", "AUTO.MISSION", "OFFBOARD", "POSCTL", "ALTCTL", "MANUAL", "STABILIZED", "AUTO.RTL", "AUTO.LAND", "AUTO.TAKEOFF", "AUTO.LOITER"] if px4
             else ["GUIDED", "AUTO", "LOITER", "ALT_HOLD", "POSHOLD", "BRAKE", "CIRCLE", "LAND", "RTL", "ACRO", "SMART_RTL", "STABILIZE", "GUIDED"])
    rec["mode_changes_disarmed"] = {name: _mode_change(p, px4, name) for name in modes}
    # ---- mission handshake
    lat0, lon0 = hb_lat(p), hb_lon(p)
    dlat = 20.0 / M_PER_DEG
    dlon = 20.0 / (M_PER_DEG * math.cos(math.radians(lat0)))
    mis: dict[str, Any] = {"fresh": _download(p)}
    # the items as QGC writes them (RTL in the MISSION frame: PX4 takes it in no other)
    items = [_item(0, 22, lat0, lon0, 5.0), _item(1, 16, lat0 + dlat, lon0, 5.0), _item(2, 16, lat0 + dlat, lon0 + dlon, 5.0), _item(3, 20, frame=2)]
    if not px4:
        items = [_item(0, 16, lat0, lon0, 0.0, frame=0)] + [_item(k + 1, it.command, it.x * 1e-7, it.y * 1e-7, it.z, it.frame) for k, it in enumerate(items)]
    mis["upload"] = _upload(p, items)
    mis["download"] = _download(p)
    bad = list(items[:-1]) + [_item(len(items) - 1, 31000, frame=2)]
    mis["upload_unsupported_command"] = _upload(p, bad)
    rtl3 = list(items[:-1]) + [_item(len(items) - 1, 20, frame=3)]
    mis["upload_rtl_in_global_frame"] = _upload(p, rtl3)
    # an upload nobody answers: how often the vehicle asks again, and what ends it
    p.conn.mav.mission_count_send(p.sysid, 1, 3, 0)
    t_start = p.now()
    got = p.pump(11.0, until=lambda m: m.get_type() == "MISSION_ACK")
    reqs = [t for t, m in p.log if t >= t_start and m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")]
    acks = [m for m in got if m.get_type() == "MISSION_ACK"]
    mis["unanswered_upload"] = {
        "requests": len(reqs), "request_interval_s": round((reqs[-1] - reqs[0]) / (len(reqs) - 1), 2) if len(reqs) > 1 else None,
        "ended_by": (f"MISSION_ACK({_mission_result_name(acks[0].type)})" if acks else "nothing"), "texts": p.texts(got),
        "ended_after_s": round(p.now() - t_start, 1) if acks else None,
    }
    p.pump(2.0)
    mis["upload_again"] = _upload(p, items)
    p.conn.mav.mission_set_current_send(p.sysid, 1, 1)
    cur = p.wait(lambda m: m.get_type() == "MISSION_CURRENT", 3.0)
    mis["set_current_1"] = None if cur is None else cur.seq
    p.conn.mav.mission_clear_all_send(p.sysid, 1, 0)
    ack = p.wait(lambda m: m.get_type() == "MISSION_ACK", 3.0)
    mis["clear_all"] = None if ack is None else _mission_result_name(ack.type)
    mis["count_after_clear"] = _download(p).get("count")
    rec["mission"] = mis
    if fly:
        rec["flight"] = _fly(p, px4, items)
    rec["statustexts_seen"] = sorted(set(p.texts([m for _, m in p.log])))
    return rec


def hb_lat(p: Probe) -> float:
    pos = p.position()
    return pos[0] if pos else 47.397742


def hb_lon(p: Probe) -> float:
    pos = p.position()
    return pos[1] if pos else 8.545594


def _arm(p: Probe, px4: bool, timeout_s: float = 120.0) -> dict:
    """Arm (GUIDED first on ArduPilot), retried every 2 s until accepted; the refusals' reasons."""
    _set_mode(p, px4, "AUTO.LOITER" if px4 else "GUIDED")
    reasons: list[str] = []
    t0 = p.now()
    while p.now() - t0 < timeout_s:
        r = p.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if r["result"] == "ACCEPTED":
            return {"seconds": round(p.now() - t0, 1), "refusals": sorted(set(reasons))}
        reasons += r["texts"] or [r["result"]]
        p.pump(1.0)
    return {"seconds": "never", "refusals": sorted(set(reasons))}


def _climb(p: Probe, alt: float, timeout_s: float = 40.0) -> bool:
    return p.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.relative_alt > (alt - 0.4) * 1000, timeout_s) is not None


def _timeline(p: Probe, px4: bool, since: float) -> list[str]:
    """Mode / armed changes (from HEARTBEATs) since ``since``, with the altitude then."""
    out, last, alt = [], None, 0.0
    for t, m in p.log:
        if t < since:
            continue
        if m.get_type() == "GLOBAL_POSITION_INT":
            alt = m.relative_alt * 1e-3
        elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
            cur = (_mode_name(px4, m.custom_mode), bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED))
            if cur != last:
                out.append(f"{t - since:.1f}s {cur[0]} {'armed' if cur[1] else 'disarmed'} {alt:.1f}m")
                last = cur
    return out


def _fly(p: Probe, px4: bool, items: list[Any]) -> dict:
    fl: dict[str, Any] = {}
    t_fly = p.now()
    if px4:  # PX4's default RTL climbs to 60 m: shorter for the run (same on both sides)
        p.conn.mav.param_set_send(p.sysid, 1, b"RTL_RETURN_ALT", 15.0, mav.MAV_PARAM_TYPE_REAL32)
        p.pump(1.0)
    p.conn.mav.mission_clear_all_send(p.sysid, 1, 0)
    p.pump(1.0)
    # preflight auto-disarm
    a = _arm(p, px4)
    fl["arming"] = a
    t_arm = p.now()
    disarm = p.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, 25.0)
    fl["auto_disarm_on_ground_s"] = round(p.now() - t_arm, 1) if disarm is not None else "not within 25 s"
    # takeoff, reposition, RTL
    p.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)
    home0 = p.last("HOME_POSITION")
    _arm(p, px4)
    fl["takeoff"] = p.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 5.0 if not px4 else math.nan)
    fl["reached_takeoff_alt"] = _climb(p, 5.0 if not px4 else 2.5)
    fl["mode_after_takeoff"] = _mode_name(px4, p.mode()[0]) if p.mode() else None
    lat0, lon0, _ = p.position() or (47.397742, 8.545594, 0)
    dlat = 20.0 / M_PER_DEG
    fl["reposition"] = p.command(mav.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, 0, 0, 6.0, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 x=int((lat0 + dlat) * 1e7), y=int(lon0 * 1e7))
    fl["mode_after_reposition"] = _mode_name(px4, p.mode()[0]) if p.mode() else None
    arrived = p.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and abs(m.lat * 1e-7 - lat0 - dlat) * M_PER_DEG < 1.5, 40.0)
    fl["reposition_arrived"] = arrived is not None
    fl["rtl"] = p.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    modes, top, t_touch, t_disarm = [], 0.0, None, None
    end = time.monotonic() + 240.0
    while time.monotonic() < end:
        for m in p.pump(0.5):
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                name = _mode_name(px4, m.custom_mode)
                if not modes or modes[-1] != name:
                    modes.append(name)
                if not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and t_disarm is None:
                    t_disarm = p.now()
            elif m.get_type() == "GLOBAL_POSITION_INT":
                top = max(top, m.relative_alt * 1e-3)
                if t_touch is None and m.relative_alt < 150 and top > 3.0:
                    t_touch = p.now()
        if t_disarm is not None:
            break
    fl["rtl_modes"] = modes
    fl["rtl_highest_alt_m"] = round(top, 1)
    fl["touchdown_to_disarm_s"] = round(t_disarm - t_touch, 1) if (t_disarm and t_touch) else None
    fl["mode_after_landing"] = modes[-1] if modes else None
    p.pump(2.0)
    # land away from home, arm there: does home follow (PX4 sets home at arming)?
    home1 = None
    if not px4:
        _set_mode(p, px4, "GUIDED")
    a3 = _arm(p, px4, timeout_s=30.0)
    if a3["seconds"] != "never":
        p.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 5.0 if not px4 else math.nan)
        _climb(p, 2.5)
        lat1, lon1, _ = p.position() or (lat0, lon0, 0)
        p.command(mav.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, 0, 0, 3.0, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=int((lat1 - dlat) * 1e7), y=int(lon1 * 1e7))
        p.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and abs(m.lat * 1e-7 - lat1 + dlat) * M_PER_DEG < 1.5, 40.0)
        p.command(mav.MAV_CMD_NAV_LAND)
        p.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, 60.0)
        p.pump(1.0)
        _arm(p, px4, timeout_s=30.0)
        p.pump(1.0)
        p.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)
        home1 = p.last("HOME_POSITION")
        p.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    fl["home_moved_with_arming_elsewhere"] = None
    if home0 is not None and home1 is not None:
        fl["home_moved_with_arming_elsewhere"] = abs(home1.latitude - home0.latitude) > 50 or abs(home1.longitude - home0.longitude) > 50
    # a mission in AUTO / AUTO.MISSION
    up = _upload(p, items)
    fl["mission_upload"] = up["ack"]
    t_start_mission = p.now()
    if px4:
        _set_mode(p, px4, "AUTO.LOITER")
        a2 = _arm(p, px4)
        fl["mission_start"] = _set_mode(p, px4, "AUTO.MISSION") if a2["seconds"] != "never" else "not armed"
    else:
        _arm(p, px4)
        p.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 5.0)
        _climb(p, 5.0)
        fl["mission_start"] = _set_mode(p, px4, "AUTO")
    t0 = p.now()
    end = time.monotonic() + 200.0
    disarmed = False
    while time.monotonic() < end and not disarmed:
        for m in p.pump(0.5):
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and p.now() - t0 > 5:
                disarmed = True
    fl["mission_items_reached"] = [m.seq for t, m in p.log if t >= t_start_mission and m.get_type() == "MISSION_ITEM_REACHED"]
    fl["mission_mode_at_end"] = _mode_name(px4, p.mode()[0]) if p.mode() else None
    fl["timeline"] = _timeline(p, px4, t_fly)
    return fl


# ---- the project's SITL, in-process ------------------------------------------------------------------


def _sitl_record(flavour: str, realism: str, fly: bool, speedup: float) -> dict:
    from sim.sitl.config import SitlConfig
    from sim.sitl.net import SitlThread, free_port_block
    from sim.sitl.realism import parse_realism

    r = parse_realism(realism, flavour) if realism else None
    kw: dict[str, Any] = {"realism": r} if r is not None else {}
    if flavour == "px4":
        base = free_port_block(1, kind="udp")
        cfg = SitlConfig(n_vehicles=1, udp_remote_base=base, udp_local_base=0, speedup=speedup, telemetry_rate_hz=None, **kw)
        url = f"udpin:127.0.0.1:{base}"
    else:
        base = free_port_block(1, kind="tcp", stride=10)
        cfg = SitlConfig(n_vehicles=1, autopilot="ardupilot", tcp_base=base, speedup=speedup, telemetry_rate_hz=None, **kw)
        url = f"tcp:127.0.0.1:{base}"
    with SitlThread(cfg):
        rec = record(url, flavour, fly)
    rec["sitl"] = {"realism": realism or "none", "speedup": speedup}
    return rec


# ---- diff ------------------------------------------------------------------------------------------------


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    else:
        out[prefix] = d
    return out


_SKIP = ("url", "sitl.", "statustexts_seen")


def _same(key: str, a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) and not isinstance(b, bool):
        if key.endswith("_hz") or "_hz." in key or "telemetry" in key:
            return abs(a - b) <= 0.25 * max(abs(a), abs(b)) + 0.1
        if key.endswith("_s") or "seconds" in key:
            return abs(a - b) <= 0.35 * max(abs(a), abs(b)) + 0.5
        return abs(a - b) <= 1e-3 * max(1.0, abs(a))
    return a == b


def diff(a: dict, b: dict) -> list[tuple[str, Any, Any, bool]]:
    fa, fb = _flatten(a), _flatten(b)
    rows = []
    for k in sorted(set(fa) | set(fb)):
        if k.startswith(_SKIP):
            continue
        va, vb = fa.get(k, "—"), fb.get(k, "—")
        rows.append((k, va, vb, _same(k, va, vb)))
    return rows


def _fmt(v: Any) -> str:
    s = json.dumps(v) if not isinstance(v, str) else v
    return s.replace("|", "\\|")


def markdown(rows: list[tuple[str, Any, Any, bool]], left: str, right: str) -> str:
    lines = [f"| key | {left} | {right} | same |", "|---|---|---|---|"]
    for k, a, b, same in rows:
        lines.append(f"| `{k}` | {_fmt(a)} | {_fmt(b)} | {'yes' if same else '**no**'} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="record both flavours of the project's SITL (no flight) and diff them")
    sub = ap.add_subparsers(dest="cmd")
    r = sub.add_parser("record")
    r.add_argument("--url", help="pymavlink URL of the autopilot (tcp:127.0.0.1:5760, udpin:127.0.0.1:14540)")
    r.add_argument("--sitl", choices=["px4", "ardupilot"], help="run the project's SITL of this flavour in-process instead of --url")
    r.add_argument("--flavour", choices=["px4", "ardupilot"], help="the autopilot at --url")
    r.add_argument("--realism", default="", help="--sitl only: the SITL's --realism value (e.g. real)")
    r.add_argument("--speedup", type=float, default=1.0, help="--sitl only")
    r.add_argument("--fly", action="store_true", help="also arm, take off, reposition, RTL and fly a mission")
    r.add_argument("--out", required=True)
    d = sub.add_parser("diff")
    d.add_argument("a")
    d.add_argument("b")
    d.add_argument("--markdown", help="write the table here")
    args = ap.parse_args()
    if args.cmd == "record":
        if bool(args.url) == bool(args.sitl):
            ap.error("record needs exactly one of --url / --sitl")
        rec = _sitl_record(args.sitl, args.realism, args.fly, args.speedup) if args.sitl else record(args.url, args.flavour or "px4", args.fly)
        with open(args.out, "w") as f:
            json.dump(rec, f, indent=1, sort_keys=True)
        print(json.dumps({"bench": "fidelity", "recorded": args.out, "keys": len(_flatten(rec))}))
        return
    if args.cmd == "diff":
        a, b = (json.load(open(x)) for x in (args.a, args.b))
        rows = diff(a, b)
        table = markdown(rows, os.path.basename(args.a), os.path.basename(args.b))
        if args.markdown:
            with open(args.markdown, "w") as f:
                f.write(table + "\n")
        print(table)
        print(json.dumps({"bench": "fidelity", "rows": len(rows), "same": sum(r[3] for r in rows), "different": sum(not r[3] for r in rows)}))
        return
    if args.quick:
        recs = {fl: _sitl_record(fl, "real", False, 2.0) for fl in ("px4", "ardupilot")}
        rows = diff(recs["px4"], recs["ardupilot"])
        print(markdown(rows, "sitl px4", "sitl ardupilot"))
        print(json.dumps({"bench": "fidelity", "quick": True, "rows": len(rows), "same": sum(r[3] for r in rows), "different": sum(not r[3] for r in rows),
                          "note": "both flavours of the project's SITL against each other (no real autopilot); record --url for the real ones"}))
        return
    ap.print_help()


if __name__ == "__main__":
    main()
