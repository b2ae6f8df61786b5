"""The SITL as a PX4 / ArduCopter would answer, driven in lock-step without sockets: the mission protocol,
AUTO flying it, DO_REPOSITION and guided items, RTL / land / auto-disarm, STATUSTEXT reasons, typed
parameters, the telemetry set and its rates, the realism options, FTP and SET_MODE."""

from __future__ import annotations

import math
import struct

import pytest
import torch

from sim.sitl.config import SitlConfig, config_from_dict
from sim.sitl.flavours import px4_custom_mode
from sim.sitl.geo import ned_to_geodetic
from sim.sitl.mission_protocol import MissionItem
from sim.sitl.params import INT16, INT32, REAL32
from sim.sitl.realism import Realism, parse_realism
from sim.sitl.vehicle import Swarm, m

NAN = float("nan")
GCS = (255, 190)


class Gcs:
    """A ground station talking to vehicle index ``i`` of a socket-free swarm, in simulated time."""

    def __init__(self, sw: Swarm, i: int = 0, src: tuple[int, int] = GCS) -> None:
        self.sw, self.i, self.src = sw, i, src
        self.t = 0.0
        self.log: list[tuple[float, object]] = []

    def send(self, msg) -> list:
        msg._header = m.MAVLink_header(msg.id, srcSystem=self.src[0], srcComponent=self.src[1])
        out = self.sw.handle(self.i, msg, self.t)
        self.log.extend((self.t, x) for x in out)
        return out

    def cmd(self, command: int, *params: float, frame: int | None = None, x: int = 0, y: int = 0):
        p = list(params) + [0.0] * (7 - len(params))
        if frame is None:
            return self.send(m.MAVLink_command_long_message(self.i + 1, 1, command, 0, *p))
        return self.send(m.MAVLink_command_int_message(self.i + 1, 1, frame, command, 0, 0, *p[:4], x, y, p[6]))

    def run(self, seconds: float, dt: float = 0.02, until=None) -> list:
        out = []
        for _ in range(int(round(seconds / dt))):
            self.t += dt
            got = [x for j, x in self.sw.tick(self.t) if j == self.i]
            self.log.extend((self.t, x) for x in got)
            out.extend(got)
            if until is not None and until():
                break
        return out

    def texts(self) -> list[str]:
        return texts([x for _, x in self.log])

    def upload(self, items: list[MissionItem] | list[tuple], mission_type: int = 0) -> int:
        """The GCS side of an upload; returns the MISSION_ACK type."""
        items = [it if isinstance(it, MissionItem) else item(k, *it) for k, it in enumerate(items)]
        out = self.send(m.MAVLink_mission_count_message(self.i + 1, 1, len(items), mission_type))
        for _ in range(len(items) + 2):
            ack = [x for x in out if x.get_type() == "MISSION_ACK"]
            if ack:
                return ack[0].type
            req = [x for x in out if x.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")]  # ArduPilot asks with MISSION_REQUEST
            assert req, out
            out = self.send(items[req[0].seq].to_msg((self.i + 1, 1), True, 0))
        raise AssertionError("upload did not end")

    def download(self) -> list:
        out = self.send(m.MAVLink_mission_request_list_message(self.i + 1, 1, 0))
        n = [x for x in out if x.get_type() == "MISSION_COUNT"][0].count
        got = []
        for k in range(n):
            got.append([x for x in self.send(m.MAVLink_mission_request_int_message(self.i + 1, 1, k, 0)) if x.get_type() == "MISSION_ITEM_INT"][0])
        self.send(m.MAVLink_mission_ack_message(self.i + 1, 1, 0, 0))
        return got

    @property
    def v(self):
        return self.sw.vehicles[self.i]


def ack(replies) -> int:
    a = [r for r in replies if r.get_type() == "COMMAND_ACK"]
    assert len(a) == 1, replies
    return a[0].result


def texts(replies) -> list[str]:
    """STATUSTEXTs, MAVLink 2 chunks (same nonzero id) joined."""
    out: list[str] = []
    last_id = 0
    for r in replies:
        if r.get_type() != "STATUSTEXT":
            continue
        if r.id and r.id == last_id and r.chunk_seq > 0:
            out[-1] += r.text
        else:
            out.append(r.text)
        last_id = r.id
    return [t.rstrip("\t") for t in out]  # PX4's texts end in a tab (checked in test_px4_texts_end_in_a_tab)


def latlon(cfg: SitlConfig, n: float, e: float) -> tuple[int, int]:
    lat, lon, _ = ned_to_geodetic(torch.tensor([n, e, 0.0], dtype=torch.float64), cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)
    return int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7))


def item(seq: int, command: int, x: int = 0, y: int = 0, z: float = 0.0, frame: int | None = None, p1: float = 0.0, p2: float = 0.0) -> MissionItem:
    """A mission item as QGC writes it: position items in GLOBAL_RELATIVE_ALT (3), RTL and DO items in MISSION (2)."""
    if frame is None:
        frame = 3 if command in (16, 17, 19, 21, 22) else 2
    return MissionItem(seq, frame, command, 0, 1, p1, p2, 0.0, 0.0, x, y, z)


def square(cfg: SitlConfig, side: float = 20.0, alt: float = 5.0, home_item: bool = False, end: int = 20) -> list[MissionItem]:
    """Takeoff, three corners of a square, RTL (or LAND: end=21); ArduPilot: item 0 = home placeholder."""
    # takeoff at home's lat/lon, as QGC writes it (PX4 takes 0, 0 literally; ArduPilot reads it as "here")
    its = [(22, *latlon(cfg, 0, 0), alt), (16, *latlon(cfg, side, 0), alt), (16, *latlon(cfg, side, side), alt), (16, *latlon(cfg, 0, side), alt), (end, 0, 0, 0)]
    if home_item:
        its = [(16, 0, 0, 0)] + its
    return [item(k, *it) for k, it in enumerate(its)]


def swarm(ap: str, **kw) -> Swarm:
    return Swarm(SitlConfig(n_vehicles=1, autopilot=ap, **kw))  # type: ignore[arg-type]


# ---- the mission protocol ------------------------------------------------------------------------


def test_fresh_vehicle_mission_lists_px4_empty_ardupilot_home_only():
    for ap, n in (("px4", 0), ("ardupilot", 1)):
        g = Gcs(swarm(ap))
        got = g.download()
        assert len(got) == n
        if ap == "ardupilot":
            home = got[0]
            assert (home.seq, home.command, home.frame) == (0, 16, 0)
            assert home.x == round(g.sw.cfg.home_lat_deg * 1e7) and home.y == round(g.sw.cfg.home_lon_deg * 1e7)
            assert home.z == pytest.approx(g.sw.cfg.home_alt_m, abs=0.01)


@pytest.mark.parametrize("ap", ["px4", "ardupilot"])
def test_upload_download_round_trip_and_clear(ap):
    g = Gcs(swarm(ap))
    its = square(g.sw.cfg, home_item=ap == "ardupilot")
    assert g.upload(its) == m.MAV_MISSION_ACCEPTED
    got = g.download()
    assert [x.command for x in got] == [it.command for it in its]
    for x, it in zip(got[1:] if ap == "ardupilot" else got, its[1:] if ap == "ardupilot" else its):
        if ap == "ardupilot" and it.command == 20:  # ArduPilot keeps no location for RTL: frame 0 (measured)
            assert (x.x, x.y, x.z, x.frame) == (0, 0, 0.0, 0)
            continue
        frame = {0: 5, 3: 6}.get(it.frame, it.frame) if ap == "px4" else it.frame  # PX4 answers REQUEST_INT with _INT frames (measured)
        assert (x.x, x.y, x.z, x.frame) == (it.x, it.y, it.z, frame)
    # legacy float MISSION_REQUEST -> MISSION_ITEM with degrees
    legacy = [x for x in g.send(m.MAVLink_mission_request_message(1, 1, 2, 0)) if x.get_type() == "MISSION_ITEM"][0]
    assert legacy.x == pytest.approx(its[2].x * 1e-7, abs=1e-6)
    # clear: empty on both (ArduCopter too reports 0 items until home is written again, at the next arming)
    out = g.send(m.MAVLink_mission_clear_all_message(1, 1, 0))
    assert [x.type for x in out if x.get_type() == "MISSION_ACK"] == [m.MAV_MISSION_ACCEPTED]
    assert len(g.download()) == 0
    if ap == "ardupilot":
        g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4)
        g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert [(x.seq, x.command) for x in g.download()] == [(0, 16)]


@pytest.mark.parametrize("ap", ["px4", "ardupilot"])
def test_upload_errors_are_refused_with_a_result_and_a_reason(ap):
    g = Gcs(swarm(ap, max_distance_m=1000.0))
    cfg = g.sw.cfg
    lat, lon = latlon(cfg, 10, 0)
    lead = [item(0, 16)] if ap == "ardupilot" else []

    def bad(it: MissionItem) -> int:
        its = lead + [MissionItem(len(lead), *[getattr(it, f) for f in ("frame", "command", "current", "autocontinue", "param1", "param2", "param3", "param4", "x", "y", "z")])]
        return g.upload(its)

    cases = [
        (item(0, 183, lat, lon, 5, frame=2), m.MAV_MISSION_UNSUPPORTED, "not supported"),  # DO_SET_SERVO
        (item(0, 18, lat, lon, 5), m.MAV_MISSION_UNSUPPORTED, "LOITER_TURNS"),
        (item(0, 16, lat, lon, 5, frame=1), m.MAV_MISSION_UNSUPPORTED_FRAME, "frame 1"),
        (item(0, 16, 950_000_000, lon, 5), m.MAV_MISSION_INVALID_PARAM5_X, "latitude"),
        (item(0, 16, lat, 1_900_000_000, 5), m.MAV_MISSION_INVALID_PARAM6_Y, "longitude"),
        (item(0, 16, *latlon(cfg, 5000, 0), 5), m.MAV_MISSION_INVALID_PARAM5_X, "km from home"),
        (item(0, 16, lat, lon, NAN), m.MAV_MISSION_INVALID_PARAM7, "altitude"),
        (item(0, 19, lat, lon, 5, p1=NAN), m.MAV_MISSION_INVALID_PARAM1, "loiter time"),
        (item(0, 178, frame=2, p2=-7.0), m.MAV_MISSION_INVALID_PARAM2, "speed"),
    ]
    if ap == "px4":  # PX4 takes a takeoff at lat = lon = 0 literally (it heads for 0 N 0 E, measured): refused here
        cases += [(item(0, 22, 0, 0, 5.0), m.MAV_MISSION_INVALID_PARAM5_X, "km from home"),
                  (item(0, 20, frame=3), m.MAV_MISSION_UNSUPPORTED, "frame 3")]
    for it, result, why in cases:
        n_before = len(g.texts())
        assert bad(it) == result, (it, why)
        said = g.texts()[n_before:]
        prefix = "IGN MISSION_ITEM: Invalid item" if ap == "px4" else "Mission upload rejected"  # PX4's wording, with the reason
        assert said and why in said[-1] and said[-1].startswith(prefix), said
    assert len(g.download()) == (0 if ap == "px4" else 1)  # nothing was stored
    # too many items
    out = g.send(m.MAVLink_mission_count_message(1, 1, 10_000, 0))
    assert [x.type for x in out if x.get_type() == "MISSION_ACK"] == [m.MAV_MISSION_NO_SPACE] and texts(out)
    # fence / rally: clearing (count 0) is fine, points are not supported
    assert g.upload([], mission_type=1) == m.MAV_MISSION_ACCEPTED
    out = g.send(m.MAVLink_mission_count_message(1, 1, 3, 2))
    assert [x.type for x in out if x.get_type() == "MISSION_ACK"] == [m.MAV_MISSION_UNSUPPORTED] and "rally" in texts(out)[0]


def test_upload_sequence_partner_and_timeouts():
    for ap in ("px4", "ardupilot"):
        g = Gcs(swarm(ap))
        other = Gcs(g.sw, src=(254, 1))
        its = square(g.sw.cfg, home_item=ap == "ardupilot")
        # ArduCopter 4.7 asks with the legacy MISSION_REQUEST; PX4 too at boot, and with MISSION_REQUEST_INT once the GCS
        # has sent MISSION_ITEM_INT (its _int_mode follows the GCS)
        req_types = ("MISSION_REQUEST", "MISSION_REQUEST_INT")
        out = g.send(m.MAVLink_mission_count_message(1, 1, len(its), 0))
        assert [x.get_type() for x in out if x.get_type() in req_types] == ["MISSION_REQUEST"] and [x.seq for x in out if x.get_type() in req_types] == [0]
        # a second GCS cannot upload meanwhile
        out2 = other.send(m.MAVLink_mission_count_message(1, 1, 2, 0))
        assert [x.type for x in out2 if x.get_type() == "MISSION_ACK"] == [m.MAV_MISSION_DENIED]
        out = g.send(its[0].to_msg((1, 1), True, 0))
        assert [x.get_type() for x in out if x.get_type() in req_types] == (["MISSION_REQUEST_INT"] if ap == "px4" else ["MISSION_REQUEST"])
        req_type = "MISSION_REQUEST_INT" if ap == "px4" else "MISSION_REQUEST"
        # an item out of order: PX4 asks again for the one it wants, ArduPilot says INVALID_SEQUENCE
        out = g.send(its[3].to_msg((1, 1), True, 0))
        if ap == "px4":
            assert [x.seq for x in out if x.get_type() == req_type] == [1]
        else:
            assert [x.type for x in out if x.get_type() == "MISSION_ACK"] == [m.MAV_MISSION_INVALID_SEQUENCE]
        # silence: the vehicle asks again after the retry time, gives up after the protocol timeout
        retry, timeout = (0.25, 5.0) if ap == "px4" else (1.0, 8.0)
        reqs = [(round(g.t, 2), x.seq) for x in g.run(timeout + 1.0) if x.get_type() == req_type]
        assert reqs and all(s == 1 for _, s in reqs)
        assert len(reqs) == pytest.approx(timeout / retry, abs=2)
        assert g.v.mission.upload is None and g.v.mission.counters["timeouts"] == 1
        assert ("Operation timeout" if ap == "px4" else "Mission upload timeout") in g.texts()
        if ap == "ardupilot":
            assert any(x.get_type() == "MISSION_ACK" and x.type == m.MAV_MISSION_OPERATION_CANCELLED for _, x in g.log)
        # a retried request answered twice does not break the upload
        assert g.upload(its) == m.MAV_MISSION_ACCEPTED


@pytest.mark.parametrize("ap", ["px4", "ardupilot"])
def test_set_current_valid_and_invalid(ap):
    g = Gcs(swarm(ap))
    g.upload(square(g.sw.cfg, home_item=ap == "ardupilot"))
    out = g.send(m.MAVLink_mission_set_current_message(1, 1, 2))
    assert [x.seq for x in out if x.get_type() == "MISSION_CURRENT"] == [2] and g.v.mission.current == 2
    out = g.send(m.MAVLink_mission_set_current_message(1, 1, 40))
    assert [x.seq for x in out if x.get_type() == "MISSION_CURRENT"] == [2] and texts(out)
    assert ack(g.cmd(m.MAV_CMD_DO_SET_MISSION_CURRENT, 3)) == m.MAV_RESULT_ACCEPTED and g.v.mission.current == 3
    assert ack(g.cmd(m.MAV_CMD_DO_SET_MISSION_CURRENT, 99)) == m.MAV_RESULT_DENIED


# ---- AUTO flies the mission ------------------------------------------------------------------------


def test_auto_is_refused_without_a_mission():
    """Measured on both: disarmed, either takes AUTO / AUTO.MISSION without a mission (they check when arming);
    armed, PX4 refuses it ("Switching to Mission is currently not available", MISSION_START "Mission start denied!
    No valid mission") and ArduCopter too ("Mode change to AUTO failed: init failed")."""
    g = Gcs(swarm("px4"))
    assert ack(g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4, 4)) == m.MAV_RESULT_ACCEPTED and g.v.in_auto
    out = g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack(out) == m.MAV_RESULT_TEMPORARILY_REJECTED and texts(out) == ["Arming denied: Resolve system health failures first"]
    out = g.cmd(m.MAV_CMD_MISSION_START)
    assert ack(out) == m.MAV_RESULT_DENIED and texts(out) == ["Mission start denied! No valid mission"]
    g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4, 3)
    g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    out = g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4, 4)
    assert ack(out) == m.MAV_RESULT_TEMPORARILY_REJECTED and texts(out) == ["Switching to Mission is currently not available"]
    assert g.v.custom_mode == px4_custom_mode(4, 3)
    a = Gcs(swarm("ardupilot"))
    assert ack(a.cmd(m.MAV_CMD_DO_SET_MODE, 1, 3)) == m.MAV_RESULT_ACCEPTED and a.v.in_auto
    assert ack(a.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_FAILED  # AUTO is not armable
    a.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4)
    assert ack(a.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_ACCEPTED
    for out in (a.cmd(m.MAV_CMD_DO_SET_MODE, 1, 3), a.cmd(m.MAV_CMD_MISSION_START)):
        assert ack(out) == m.MAV_RESULT_FAILED and texts(out) == ["Mode change to AUTO failed: init failed"]
    assert a.v.custom_mode == 4


def _reached(g: Gcs) -> list[int]:
    return [x.seq for _, x in g.log if x.get_type() == "MISSION_ITEM_REACHED"]


def test_px4_arms_in_mission_mode_and_flies_takeoff_waypoints_rtl():
    sw = swarm("px4", params={"RTL_RETURN_ALT": 12.0})
    g = Gcs(sw)
    cfg = sw.cfg
    assert g.upload(square(cfg, side=30.0)) == m.MAV_MISSION_ACCEPTED
    assert ack(g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4, 4)) == m.MAV_RESULT_ACCEPTED  # AUTO.MISSION on the ground, disarmed
    assert ack(g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_ACCEPTED  # arming in Mission starts it
    g.run(120.0, until=lambda: not g.v.armed)
    assert _reached(g) == [0, 1, 2, 3]
    assert g.v.custom_mode == px4_custom_mode(4, 5)  # the RTL item switched to Return, and it stays there
    assert not g.v.armed and float(sw.pos[0, 2]) == 0.0
    assert torch.linalg.vector_norm(sw.pos[0, :2] - sw.home[0, :2]).item() < 1.5
    assert {"Landing detected", "Disarmed by landing"} <= set(g.texts())


def test_ardupilot_auto_needs_takeoff_first_waits_for_throttle_then_flies_and_lands():
    sw = swarm("ardupilot")
    g = Gcs(sw)
    its = square(sw.cfg, side=20.0, home_item=True, end=21)
    no_takeoff = [its[0]] + [MissionItem(k, *[getattr(it, f) for f in ("frame", "command", "current", "autocontinue", "param1", "param2", "param3", "param4", "x", "y", "z")])
                             for k, it in enumerate(its[2:], start=1)]
    assert g.upload(no_takeoff) == m.MAV_MISSION_ACCEPTED
    # arming in AUTO is refused (AUTO_OPTIONS = 0), so: GUIDED, arm, then AUTO
    assert ack(g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 3)) == m.MAV_RESULT_ACCEPTED  # disarmed: any mode
    out = g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack(out) == m.MAV_RESULT_FAILED and texts(out) == ["Arm: AUTO mode not armable"]
    g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4)
    assert ack(g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_ACCEPTED
    out = g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 3)  # armed on the ground, the first item is no takeoff
    assert ack(out) == m.MAV_RESULT_FAILED and texts(out) == ["Auto: Missing Takeoff Cmd"]
    assert g.upload(its) == m.MAV_MISSION_ACCEPTED
    assert ack(g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 3)) == m.MAV_RESULT_ACCEPTED
    g.run(2.0)
    assert float(sw.pos[0, 2]) == 0.0 and g.v.armed  # throttle low (no RC): the takeoff waits, as ArduCopter
    assert ack(g.cmd(m.MAV_CMD_MISSION_START)) == m.MAV_RESULT_ACCEPTED  # sets auto_armed
    g.run(150.0, until=lambda: not g.v.armed)
    assert _reached(g) == [1, 2, 3, 4, 5]  # the LAND item completes with the landing
    assert g.v.custom_mode == 3 and not g.v.armed  # AUTO, disarmed by the LAND item's landing
    assert torch.linalg.vector_norm(sw.pos[0, :2] - torch.tensor([0.0, 20.0], dtype=torch.float64)).item() < 2.1  # lands "here": within WPNAV_RADIUS of the last WP
    said = g.texts()
    assert "Mission: 1 Takeoff" in said and "Reached command #4" in said and "Mission: 5 Land" in said and said[-1] == "Disarming motors"


def test_mission_hold_time_change_speed_and_loiter_unlimited():
    sw = swarm("px4", params={"NAV_ACC_RAD": 1.0})
    g = Gcs(sw)
    cfg = sw.cfg
    its = [item(0, 22, *latlon(cfg, 0, 0), 5.0), item(1, 178, frame=2, p1=1, p2=2.0), item(2, 16, *latlon(cfg, 30, 0), 5.0, p1=3.0, p2=1.0), item(3, 17, *latlon(cfg, 30, 10), 5.0)]
    assert g.upload(its) == m.MAV_MISSION_ACCEPTED
    g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4, 4)
    g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    speeds, track = [], []
    for _ in range(600):
        g.run(0.1)
        track.append((g.t, (sw.pos[0] - sw.home[0]).tolist()))
    for t, x in g.log:
        if x.get_type() == "VFR_HUD" and 8.0 < t < 15.0:
            speeds.append(x.groundspeed)
    assert max(speeds) == pytest.approx(2.0, abs=0.05)  # DO_CHANGE_SPEED 2 m/s
    reached = [(t, x.seq) for t, x in g.log if x.get_type() == "MISSION_ITEM_REACHED"]
    assert [s_ for _, s_ in reached] == [0, 1, 2]  # item 3 (loiter unlimited) never completes
    t_arrive = next(t for t, p in track if math.dist(p[:2], [30.0, 0.0]) < 1.0)
    assert dict((s_, t) for t, s_ in reached)[2] - t_arrive >= 2.9  # reported after its 3 s hold
    assert track[-1][1] == pytest.approx([30.0, 10.0, -5.0], abs=0.3)
    assert g.v.in_auto and g.v.armed and g.v.mission.current == 3  # loiter unlimited: stays


# ---- guided commands ---------------------------------------------------------------------------------


def _airborne(ap: str, alt: float = 5.0, **kw) -> Gcs:
    g = Gcs(swarm(ap, **kw))
    if ap == "ardupilot":
        g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4)
    assert ack(g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_ACCEPTED
    p7 = alt if ap == "ardupilot" else g.sw.cfg.home_alt_m + alt
    assert ack(g.cmd(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, p7)) == m.MAV_RESULT_ACCEPTED
    g.run(8.0)
    assert float(g.sw.pos[0, 2]) == pytest.approx(-alt, abs=0.15)
    return g


@pytest.mark.parametrize("ap", ["px4", "ardupilot"])
def test_do_reposition_flies_there_and_holds(ap):
    g = _airborne(ap)
    cfg = g.sw.cfg
    lat, lon = latlon(cfg, 15.0, -10.0)
    if ap == "ardupilot":  # COMMAND_LONG is not accepted (ArduPilot takes DO_REPOSITION as COMMAND_INT only)
        assert ack(g.cmd(m.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, lat * 1e-7, lon * 1e-7, 8.0)) == m.MAV_RESULT_UNSUPPORTED
        g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 5)  # LOITER: without the CHANGE_MODE flag it is refused
        out = g.cmd(m.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 0, 0, 8.0, frame=m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=lat, y=lon)
        assert ack(out) == m.MAV_RESULT_FAILED and texts(out)
    z = 8.0 if ap == "ardupilot" else cfg.home_alt_m + 8.0  # PX4 reads the altitude as AMSL whatever the frame (measured)
    out = g.cmd(m.MAV_CMD_DO_REPOSITION, -1, m.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, 0, 0, 0, z, frame=m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=lat, y=lon)
    assert ack(out) == m.MAV_RESULT_ACCEPTED
    assert g.v.custom_mode == (px4_custom_mode(4, 3) if ap == "px4" else 4)  # Hold / GUIDED
    g.run(25.0)
    assert (g.sw.pos[0] - g.sw.home[0]).tolist() == pytest.approx([15.0, -10.0, -8.0], abs=0.35)
    # absurd targets are refused with a reason
    out = g.cmd(m.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, 0, 0, 8.0, frame=m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=lat + 900_000_000, y=lon)
    assert ack(out) != m.MAV_RESULT_ACCEPTED and texts(out)
    if ap == "px4":  # "8 m" in GLOBAL_RELATIVE_ALT_INT is 8 m AMSL to PX4: below the ground, so it lands there and disarms
        out = g.cmd(m.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, 0, 0, 8.0, frame=m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=lat, y=lon)
        assert ack(out) == m.MAV_RESULT_ACCEPTED
        g.run(30.0, until=lambda: not g.v.armed)
        assert not g.v.armed and abs(float(g.sw.pos[0, 2])) < 0.05 and "Disarmed by landing" in g.texts()
    # disarmed: both accept it (measured), switching to Hold / GUIDED, and nothing flies
    g2 = Gcs(swarm(ap))
    out = g2.cmd(m.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, 0, 0, z, frame=m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=lat, y=lon)
    assert ack(out) == m.MAV_RESULT_ACCEPTED and g2.v.custom_mode == (px4_custom_mode(4, 3) if ap == "px4" else 4)
    g2.run(1.0)
    assert float(g2.sw.pos[0, 2]) == 0.0


def test_ardupilot_guided_mission_item_current_2_and_3():
    g = _airborne("ardupilot")
    lat, lon = latlon(g.sw.cfg, -12.0, 6.0)
    goto = m.MAVLink_mission_item_int_message(1, 1, 0, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 2, 0, 0, 0, 0, 0, lat, lon, 7.0, 0)
    out = g.send(goto)
    assert [x.type for x in out if x.get_type() == "MISSION_ACK"] == [m.MAV_MISSION_ACCEPTED]
    g.run(20.0)
    assert (g.sw.pos[0] - g.sw.home[0]).tolist() == pytest.approx([-12.0, 6.0, -7.0], abs=0.35)
    alt = m.MAVLink_mission_item_int_message(1, 1, 0, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 3, 0, 0, 0, 0, 0, 0, 0, 3.0, 0)
    assert [x.type for x in g.send(alt) if x.get_type() == "MISSION_ACK"] == [m.MAV_MISSION_ACCEPTED]
    g.run(10.0)
    assert (g.sw.pos[0] - g.sw.home[0]).tolist() == pytest.approx([-12.0, 6.0, -3.0], abs=0.35)
    g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 5)  # LOITER: guided items are refused outside GUIDED
    out = g.send(goto)
    assert [x.type for x in out if x.get_type() == "MISSION_ACK"] == [m.MAV_MISSION_ERROR] and texts(out)


# ---- RTL, landing, auto-disarm ---------------------------------------------------------------------------


def _rtl_profile(g: Gcs, seconds: float) -> tuple[float, list[tuple[float, int, bool]]]:
    """Highest altitude above home and the (t, custom_mode, armed) changes while flying ``seconds``."""
    top, changes = 0.0, []
    last = None
    for _ in range(int(seconds / 0.02)):
        g.run(0.02)
        top = max(top, float(g.sw.home[0, 2] - g.sw.pos[0, 2]))
        cur = (g.v.custom_mode, g.v.armed)
        if cur != last:
            changes.append((round(g.t, 2), *cur))
            last = cur
        if not g.v.armed:
            break
    return top, changes


def test_ardupilot_rtl_climbs_to_rtl_alt_loiters_lands_stays_in_rtl_and_disarms():
    g = _airborne("ardupilot", alt=4.0)
    lat, lon = latlon(g.sw.cfg, 25.0, 0.0)
    g.send(m.MAVLink_mission_item_int_message(1, 1, 0, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 2, 0, 0, 0, 0, 0, lat, lon, 4.0, 0))
    g.run(10.0)
    assert ack(g.cmd(m.MAV_CMD_NAV_RETURN_TO_LAUNCH)) == m.MAV_RESULT_ACCEPTED
    top, changes = _rtl_profile(g, 120.0)
    assert top == pytest.approx(15.0, abs=0.35)  # RTL_ALT 1500 cm (the cone allows 25 m * 3)
    assert changes[-1][1:] == (6, False)  # still RTL, disarmed on landing
    assert float(g.sw.pos[0, 2]) == 0.0 and torch.linalg.vector_norm(g.sw.pos[0, :2]).item() < 0.6
    # close to home the cone (RTL_CONE_SLOPE 3) lowers the return altitude: 2 m away -> 6 m
    g = _airborne("ardupilot", alt=3.0)
    g.send(m.MAVLink_mission_item_int_message(1, 1, 0, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 2, 0, 0, 0, 0, 0, *latlon(g.sw.cfg, 2.0, 0.0), 3.0, 0))
    g.run(8.0)
    g.cmd(m.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    top, _ = _rtl_profile(g, 60.0)
    assert top == pytest.approx(6.0, abs=0.35)


def test_px4_rtl_climbs_to_the_return_altitude_stays_in_return_disarms_after_com_disarm_land():
    g = _airborne("px4", alt=4.0, params={"RTL_RETURN_ALT": 20.0, "MPC_Z_VEL_MAX_UP": 5.0})
    lat, lon = latlon(g.sw.cfg, 30.0, 10.0)
    g.cmd(m.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, 0, 0, g.sw.cfg.home_alt_m + 4.0, frame=m.MAV_FRAME_GLOBAL_INT, x=lat, y=lon)
    g.run(15.0)
    assert ack(g.cmd(m.MAV_CMD_NAV_RETURN_TO_LAUNCH)) == m.MAV_RESULT_ACCEPTED
    top, changes = _rtl_profile(g, 150.0)
    assert top == pytest.approx(20.0, abs=0.35)  # RTL_RETURN_ALT (farther than RTL_MIN_DIST: no cone)
    assert [c[1] for c in changes] == [px4_custom_mode(4, 5)] * len(changes)  # AUTO.RTL all the way, not AUTO.LAND
    log = g.log
    t_land = next(t for t, x in log if x.get_type() == "STATUSTEXT" and x.text == "Landing detected\t")
    t_disarm = next(t for t, x in log if x.get_type() == "STATUSTEXT" and x.text == "Disarmed by landing\t")
    assert t_disarm - t_land == pytest.approx(2.0, abs=0.05)  # COM_DISARM_LAND


@pytest.mark.parametrize("ap", ["px4", "ardupilot"])
def test_armed_on_the_ground_without_takeoff_disarms_after_the_preflight_delay(ap):
    g = Gcs(swarm(ap))
    if ap == "ardupilot":
        g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4)
    g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    g.run(9.5)
    assert g.v.armed
    g.run(1.0)
    assert not g.v.armed  # PX4 COM_DISARM_PRFLT / ArduCopter DISARM_DELAY: 10 s
    assert g.texts()[-1] == ("Disarmed by auto preflight disarming" if ap == "px4" else "Disarming motors")


def test_ardupilot_loiter_without_rc_descends_and_circle_flies_the_circle():
    g = _airborne("ardupilot", alt=10.0)
    g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 7)  # CIRCLE: radius CIRCLE_RADIUS 10 m, 20 deg/s
    g.run(5.0)
    centre = g.sw.circle[0, :2]
    radii = []
    for _ in range(100):
        g.run(0.1)
        radii.append(torch.linalg.vector_norm(g.sw.pos[0, :2] - centre).item())
    assert min(radii) == pytest.approx(10.0, abs=0.5) and max(radii) == pytest.approx(10.0, abs=0.5)
    assert float(g.sw.pos[0, 2]) == pytest.approx(-10.0, abs=0.2)
    assert ack(g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 5)) == m.MAV_RESULT_ACCEPTED  # LOITER, throttle low: descends, lands
    g.run(30.0, until=lambda: not g.v.armed)
    assert float(g.sw.pos[0, 2]) == 0.0
    g.run(12.0, until=lambda: not g.v.armed)
    assert not g.v.armed  # landed in LOITER: DISARM_DELAY


# ---- STATUSTEXT for every denial ---------------------------------------------------------------------


@pytest.mark.parametrize("ap", ["px4", "ardupilot"])
def test_every_refused_command_says_why(ap):
    g = Gcs(swarm(ap))
    refused = [
        g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 3),  # bad param
        g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 99, 0),  # unknown mode
        g.cmd(m.MAV_CMD_DO_SET_MODE, 0, 4, 0),  # no custom mode flag
        g.cmd(m.MAV_CMD_DO_CHANGE_SPEED, 7, 2),
        g.cmd(m.MAV_CMD_DO_CHANGE_SPEED, 1, NAN),
        g.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 1000),
        g.cmd(m.MAV_CMD_REQUEST_MESSAGE, NAN),
        g.cmd(m.MAV_CMD_DO_FLIGHTTERMINATION, 1),
        g.cmd(m.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 95.0, 0, 0),
        g.cmd(m.MAV_CMD_MISSION_START, 0, 0) if ap == "px4" else g.cmd(m.MAV_CMD_MISSION_START, 1, 0),  # ArduCopter: first item not supported
    ]
    if ap == "ardupilot":
        refused.append(g.cmd(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5))  # disarmed (PX4 takes it disarmed: Takeoff mode)
        assert ack(g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 1)) == m.MAV_RESULT_ACCEPTED  # ACRO disarmed: taken, as ArduCopter
        refused.append(g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1))  # ... but the SITL does not fly it
    g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4, 3) if ap == "px4" else g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4)
    g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    g.cmd(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5 if ap == "ardupilot" else g.sw.cfg.home_alt_m + 5)
    g.run(6.0)
    refused.append(g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 0))  # disarm in the air
    if ap == "ardupilot":
        refused.append(g.cmd(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5))  # already flying
        refused += [g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 1), g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 21)]  # armed: ACRO, SMART_RTL refused
    else:  # armed, PX4 checks modes: offboard without setpoints, POSCTL without RC
        refused += [g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 6, 0), g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 3, 0)]
    for out in refused:
        assert ack(out) != m.MAV_RESULT_ACCEPTED, out
        said = texts(out)
        assert said and all(said), out
    assert g.v.counters["commands_denied"] == len(refused)
    if ap == "px4":
        assert texts(refused[-2]) == ["Switching to Offboard is currently not available"]
        assert texts(refused[-1]) == ["Switching to Position is currently not available"]
        assert texts(refused[-3]) == ["Disarming denied: not landed"]
        assert texts(refused[0]) == ["Unsupported ARM_DISARM param: 3.000"]
    else:
        assert texts(refused[-2]) == ["Mode change to ACRO failed: not supported by this SITL"]
        assert texts(refused[-5]) == ["Arm: ACRO mode not flown by this SITL"]


# ---- parameters ------------------------------------------------------------------------------------------


def test_typed_parameters_px4_bytewise_ardupilot_cast():
    g = Gcs(Swarm(SitlConfig(n_vehicles=2)), i=1)
    vals = g.send(m.MAVLink_param_request_list_message(2, 1))
    by = {x.param_id: x for x in vals}
    sysid = by["MAV_SYS_ID"]
    assert sysid.param_type == INT32 and struct.unpack("<i", struct.pack("<f", sysid.param_value))[0] == 2
    assert by["MIS_TAKEOFF_ALT"].param_type == REAL32 and by["RTL_CONE_ANG"].param_type == INT32
    assert {x.param_count for x in vals} == {len(vals)} and sorted(x.param_index for x in vals) == list(range(len(vals)))
    # PX4: an INT32 set bytewise; a REAL32 set changes what the vehicle does
    wire = struct.unpack("<f", struct.pack("<i", 30))[0]
    out = g.send(m.MAVLink_param_set_message(2, 1, b"RTL_CONE_ANG", wire, INT32))
    assert struct.unpack("<i", struct.pack("<f", out[0].param_value))[0] == 30 and g.v.params["RTL_CONE_ANG"] == 30
    g.send(m.MAVLink_param_set_message(2, 1, b"MIS_TAKEOFF_ALT", 6.0, REAL32))
    g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    g.cmd(m.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7)
    g.run(8.0)
    assert float(g.sw.pos[1, 2]) == pytest.approx(-6.0, abs=0.15)
    # read-only, unknown, out of range: the value stays and a STATUSTEXT says why
    out = g.send(m.MAVLink_param_set_message(2, 1, b"MAV_SYS_ID", struct.unpack("<f", struct.pack("<i", 9))[0], INT32))
    assert "read-only" in texts(out)[0] and g.v.params["MAV_SYS_ID"] == 2
    assert texts(g.send(m.MAVLink_param_set_message(2, 1, b"NO_SUCH_PARAM", 1.0, REAL32))) == ["[pm] unknown param: NO_SUCH_PARAM"]
    out = g.send(m.MAVLink_param_set_message(2, 1, b"MIS_TAKEOFF_ALT", -5.0, REAL32))
    assert out[0].param_value == 6.0 and "out of range" in texts(out)[0]
    # ArduPilot: integer types, value as a float (C cast)
    a = Gcs(swarm("ardupilot"))
    by = {x.param_id: x for x in a.send(m.MAVLink_param_request_list_message(1, 1))}
    assert (by["MAV_SYSID"].param_type, by["MAV_SYSID"].param_value) == (INT16, 1.0)
    assert (by["RTL_ALT"].param_type, by["RTL_ALT"].param_value) == (INT32, 1500.0)
    out = a.send(m.MAVLink_param_set_message(1, 1, b"RTL_ALT", 800.0, INT32))
    assert out[0].param_value == 800.0 and a.v.params["RTL_ALT"] == 800
    one = a.send(m.MAVLink_param_request_read_message(1, 1, b"WPNAV_SPEED", -1))
    assert one[0].param_id == "WPNAV_SPEED" and one[0].param_value == 1000.0


def test_config_params_are_validated():
    with pytest.raises(ValueError, match="not a px4 parameter"):
        SitlConfig(params={"RTL_ALT": 10})
    with pytest.raises(ValueError, match="read-only"):
        SitlConfig(autopilot="ardupilot", params={"MAV_SYSID": 3})
    with pytest.raises(ValueError, match="out of range"):
        SitlConfig(params={"MIS_TAKEOFF_ALT": -1.0})
    with pytest.raises(ValueError, match="finite"):
        SitlConfig(params={"MIS_TAKEOFF_ALT": NAN})
    cfg = config_from_dict({"autopilot": "ardupilot", "params": {"RTL_ALT": 900}, "realism": {"home_q_nan": True},
                            "link_faults": [{"loss_pct": 10.0, "vehicles": [1]}]})
    assert cfg.params == {"RTL_ALT": 900} and cfg.realism.home_q_nan and cfg.link_faults[0].loss_pct == 10.0
    with pytest.raises(ValueError, match="sitl.realism.nope"):
        config_from_dict({"realism": {"nope": 1}})


# ---- telemetry -----------------------------------------------------------------------------------------------


def _rates(sw: Swarm, seconds: float = 10.0) -> dict[str, float]:
    counts: dict[str, int] = {}
    t = sw.sim_time
    for _ in range(int(seconds / 0.02)):
        t += 0.02
        for i, x in sw.tick(t):
            if i == 0:
                counts[x.get_type()] = counts.get(x.get_type(), 0) + 1
    return {k: v / seconds for k, v in counts.items()}


def test_standard_telemetry_set_at_the_flavours_default_rates():
    px4 = _rates(Swarm(SitlConfig(n_vehicles=1, telemetry_rate_hz=None, peer_report_rate_hz=0)))
    want = {"HEARTBEAT": 1, "SYS_STATUS": 5, "EXTENDED_SYS_STATE": 5, "GLOBAL_POSITION_INT": 50, "LOCAL_POSITION_NED": 30, "ATTITUDE": 50,
            "HOME_POSITION": 0.5, "VFR_HUD": 10, "GPS_RAW_INT": 8, "BATTERY_STATUS": 0.5, "SYSTEM_TIME": 1, "MISSION_CURRENT": 1}
    assert set(px4) == set(want)
    for k, r in want.items():  # ATTITUDE 100 Hz is capped at one per 50 Hz tick
        assert px4[k] == pytest.approx(r, rel=0.1, abs=0.15), k
    ap = _rates(Swarm(SitlConfig(n_vehicles=1, autopilot="ardupilot", peer_report_rate_hz=0)))
    assert ap["GLOBAL_POSITION_INT"] == pytest.approx(20, rel=0.05) and ap["VFR_HUD"] == pytest.approx(4, rel=0.1)
    assert set(ap) == set(want) - {"EXTENDED_SYS_STATE"}  # ArduCopter sends it only when asked


def test_request_data_stream_ardupilot_groups_px4_ignores_it_set_message_interval_both():
    sw = Swarm(SitlConfig(n_vehicles=1, autopilot="ardupilot", realism=Realism(streams_on_request=True), peer_report_rate_hz=0))
    assert set(_rates(sw, 3.0)) == {"HEARTBEAT"}  # ArduCopter's SRn_* = 0: nothing until asked
    g = Gcs(sw)
    g.send(m.MAVLink_request_data_stream_message(1, 1, 6, 10, 1))  # POSITION 10 Hz
    g.send(m.MAVLink_request_data_stream_message(1, 1, 11, 2, 1))  # EXTRA2 (VFR_HUD) 2 Hz
    r = _rates(sw, 5.0)
    assert r["GLOBAL_POSITION_INT"] == pytest.approx(10, rel=0.1) and r["LOCAL_POSITION_NED"] == pytest.approx(10, rel=0.1)
    assert r["VFR_HUD"] == pytest.approx(2, rel=0.15) and "ATTITUDE" not in r
    g.send(m.MAVLink_request_data_stream_message(1, 1, 0, 4, 1))  # ALL at 4 Hz (MAVProxy's default)
    r = _rates(sw, 5.0)
    assert all(r[k] == pytest.approx(4, rel=0.15) for k in ("ATTITUDE", "SYS_STATUS", "GPS_RAW_INT", "SYSTEM_TIME", "BATTERY_STATUS"))
    px = Swarm(SitlConfig(n_vehicles=1, peer_report_rate_hz=0))
    gp = Gcs(px)
    gp.send(m.MAVLink_request_data_stream_message(1, 1, 0, 1, 1))
    assert px.vehicles[0].counters["rx_unhandled"] == 1 and _rates(px, 2.0)["GLOBAL_POSITION_INT"] == pytest.approx(20, rel=0.1)
    assert ack(gp.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_VFR_HUD, 500_000)) == m.MAV_RESULT_ACCEPTED
    iv = [x for x in gp.cmd(m.MAV_CMD_GET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_VFR_HUD) if x.get_type() == "MESSAGE_INTERVAL"][0]
    assert iv.interval_us == 500_000 and _rates(px, 4.0)["VFR_HUD"] == pytest.approx(2, rel=0.15)


def test_sys_status_health_bits_and_the_geofence_bit():
    """MAVProxy warns "fence breach" when the geofence health bit is clear (present or not); never here."""
    for ap, params in (("px4", {}), ("ardupilot", {}), ("ardupilot", {"FENCE_ENABLE": 1})):
        sw = Swarm(SitlConfig(n_vehicles=1, autopilot=ap, params=params))
        st = [x for i, x in sw.tick(0.0) if x.get_type() == "SYS_STATUS"][0]
        fence = m.MAV_SYS_STATUS_GEOFENCE
        assert st.onboard_control_sensors_health & fence  # MAVProxy: "fence breach" when this bit is clear
        assert bool(st.onboard_control_sensors_enabled & fence) == bool(params)
        gps = m.MAV_SYS_STATUS_SENSOR_GPS
        assert st.onboard_control_sensors_health & gps and st.onboard_control_sensors_present & gps


# ---- realism ---------------------------------------------------------------------------------------------------


def test_ardupilot_realism_zero_positions_before_fix_nan_q_home_at_fix_arming_refused():
    cfg = SitlConfig(n_vehicles=1, autopilot="ardupilot", realism=Realism(gps_fix_delay_s=3.0, zero_position_before_fix=True, home_delay_s=0.5,
                                                                            arming_delay_s=2.0, home_q_nan=True))
    sw = Swarm(cfg)
    g = Gcs(sw)
    early = g.run(2.9)
    gpi = [x for x in early if x.get_type() == "GLOBAL_POSITION_INT"]
    assert gpi and all((x.lat, x.lon, x.alt, x.relative_alt) == (0, 0, 0, 0) for x in gpi)
    assert not [x for x in early if x.get_type() in ("HOME_POSITION", "LOCAL_POSITION_NED")]
    assert all(x.fix_type == 1 for x in early if x.get_type() == "GPS_RAW_INT")
    g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 0)
    out = g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack(out) == m.MAV_RESULT_FAILED and texts(out) == ["Arm: AHRS: waiting for home"]
    later = g.run(1.0)  # fix at 3.0 s, home (the EKF origin) at 3.5 s
    home = [(t, x) for t, x in g.log if x.get_type() == "HOME_POSITION"]
    assert home and home[0][0] >= 3.5 and all(math.isnan(q) for q in home[0][1].q) and home[0][1].latitude == round(cfg.home_lat_deg * 1e7)
    assert [x for x in later if x.get_type() == "GLOBAL_POSITION_INT"][-1].lat == round(cfg.home_lat_deg * 1e7)
    assert not [x for x in later if x.get_type() == "LOCAL_POSITION_NED"]  # not before the EKF uses the GPS
    out = g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack(out) == m.MAV_RESULT_FAILED and texts(out) == ["Arm: Need Position Estimate"]  # EKF still settling (arming_delay_s)
    g.run(1.3)
    assert ack(g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_ACCEPTED
    assert [x for x in g.run(0.5) if x.get_type() == "LOCAL_POSITION_NED"]


@pytest.mark.parametrize("ap", ["px4", "ardupilot"])
def test_no_position_before_fix_and_home_moves_to_where_it_arms(ap):
    sw = Swarm(SitlConfig(n_vehicles=1, autopilot=ap, realism=Realism(gps_fix_delay_s=1.0)))
    g = Gcs(sw)
    assert not [x for x in g.run(0.9) if x.get_type() == "GLOBAL_POSITION_INT"]  # none before a fix (without zero_position_before_fix)
    g.run(0.5)
    if ap == "ardupilot":
        g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4)
    g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    g.cmd(m.MAV_CMD_NAV_TAKEOFF, *([NAN] * 7 if ap == "px4" else [0, 0, 0, 0, 0, 0, 2.5]))
    g.run(4.0)
    lat, lon = latlon(sw.cfg, 12.0, 5.0)
    g.cmd(m.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, 0, 0, 2.5, frame=m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=lat, y=lon)
    g.run(12.0)
    g.cmd(m.MAV_CMD_NAV_LAND)
    g.run(15.0, until=lambda: not g.v.armed)
    assert not g.v.armed
    out = g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # neither arms in its Land mode
    assert ack(out) != m.MAV_RESULT_ACCEPTED and texts(out) == (["Arming denied: not armable in Land mode"] if ap == "px4" else ["Arm: LAND mode not armable"])
    g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4, 3) if ap == "px4" else g.cmd(m.MAV_CMD_DO_SET_MODE, 1, 4)
    q = [x for x in g.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) if x.get_type() == "HOME_POSITION"][0]
    assert list(q.q) == [1.0, 0.0, 0.0, 0.0]
    assert (q.latitude, q.longitude) == pytest.approx((lat, lon), abs=60)  # home moved to where it armed again (both autopilots)
    if ap == "ardupilot":  # and ArduPilot's mission item 0 is that home
        assert (g.download()[0].x, g.download()[0].y) == (q.latitude, q.longitude)


def test_realism_presets_and_parsing():
    assert parse_realism("real", "ardupilot").zero_position_before_fix and parse_realism("real", "px4").arming_delay_s == 1.5
    r = parse_realism("px4,gps_fix_delay_s=4,home_q_nan=true", "px4")
    assert (r.arming_delay_s, r.gps_fix_delay_s, r.home_q_nan) == (1.5, 4.0, True)
    for bad, why in (("nope", "unknown preset"), ("gps_fix_delay_s=x", "number"), ("wat=1", "unknown field"), ("gps_fix_delay_s=-1", "seconds")):
        with pytest.raises(ValueError, match=why):
            parse_realism(bad, "px4")


# ---- other protocol corners -------------------------------------------------------------------------------


def test_ftp_is_nakked_at_once_and_set_mode_message_works():
    g = Gcs(swarm("ardupilot"))
    req = bytearray(251)
    req[0:2] = (7).to_bytes(2, "little")
    req[3], req[4] = 4, 16  # OpenFileRO "@PARAM/param.pck"
    req[12:28] = b"@PARAM/param.pck"
    out = g.send(m.MAVLink_file_transfer_protocol_message(0, 1, 1, list(req)))
    pl = bytes(out[0].payload)
    assert int.from_bytes(pl[0:2], "little") == 8 and pl[3] == 129 and pl[5] == 4 and pl[12] == 10  # NAK FileNotFound
    out = g.send(m.MAVLink_set_mode_message(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))
    assert ack(out) == m.MAV_RESULT_ACCEPTED and g.v.custom_mode == 4
    hb = g.v.heartbeat()
    assert hb.base_mode == 89  # ArduCopter GUIDED, disarmed: CUSTOM | STABILIZE | GUIDED | MANUAL_INPUT


def test_resting_swarm_skips_physics_exactly():
    """All disarmed on the ground: the skipped steps are those the batched physics would have computed."""
    cfg = SitlConfig(n_vehicles=4, spawn_spacing_m=0.5)  # close enough for contact forces to act
    a, b = Swarm(cfg), Swarm(cfg)
    for _ in range(20):
        a.step_physics()
        b._resting = False
        b.step_physics()
    assert a._resting and torch.equal(a.pos, b.pos) and torch.equal(a.vel, b.vel) and a.steps == b.steps


def test_contact_forces_are_skipped_only_out_of_contact_range():
    """The physics step skips contact_forces when no two vehicles are within range; the result equals the full step."""
    from sim import physics
    from sim.sitl.dynamics import multirotor_step

    kw = dict(dt=0.02, damping=0.06, max_speed=12.0, max_accel=8.0, mass=1.0, radius=0.3, contact_force=100.0, contact_margin=1e-3)
    pos = torch.tensor([[0.0, 0.0, -5.0], [0.0, 0.75, -5.0], [3.0, 0.0, -5.0]], dtype=torch.float64)  # 0.75 m: beyond 0.6 + 0.04
    vel = torch.tensor([[0.5, 0.0, 0.0], [0.0, -0.5, 0.0], [0.0, 0.0, 0.1]], dtype=torch.float64)
    armed = torch.ones(3, dtype=torch.bool)
    p1, v1, _ = multirotor_step(pos, vel, vel, armed, **kw)
    f = vel * (kw["damping"] / kw["dt"]) + physics.contact_forces(pos, 0.3, True)
    p2, v2 = physics.integrate(pos, vel, f, damping=kw["damping"], dt=kw["dt"], max_speed=12.0)
    assert torch.allclose(p1, p2, atol=1e-15, rtol=0) and torch.allclose(v1, v2, atol=1e-15, rtol=0)
    close = pos.clone()
    close[1, 1] = 0.5  # in contact: pushed apart
    p3, v3, _ = multirotor_step(close, vel, vel, armed, **kw)
    assert v3[1, 1] > v1[1, 1] + 0.1 and v3[0, 1] < -0.1


def test_px4_texts_end_in_a_tab_ardupilot_texts_do_not():
    """PX4 sends its mavlink_log texts with the events interface's trailing tab (REAL_SITL.md), chunked past 50."""
    px, ap = Gcs(swarm("px4")), Gcs(swarm("ardupilot"))
    raw_px = [x.text for x in px.cmd(m.MAV_CMD_MISSION_START) if x.get_type() == "STATUSTEXT"]
    raw_ap = [x.text for x in ap.cmd(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) if x.get_type() == "STATUSTEXT"]
    assert raw_px == ["Mission start denied! No valid mission\t"] and raw_ap == ["Takeoff: Vehicle not armed"]
