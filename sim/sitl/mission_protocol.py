"""The MAVLink mission protocol of one SITL vehicle (https://mavlink.io/en/services/mission.html).

Upload: GCS ``MISSION_COUNT`` -> vehicle ``MISSION_REQUEST_INT`` (seq 0; ArduCopter 4.7 asks with the
legacy ``MISSION_REQUEST``, as measured) -> GCS ``MISSION_ITEM_INT`` (or the legacy float
``MISSION_ITEM``; ArduPilot then warns once "got MISSION_ITEM; GCS should send MISSION_ITEM_INT")
-> ... -> vehicle ``MISSION_ACK`` (ArduPilot: "Flight plan received"). PX4 asks in the message kind the GCS
last used (``_int_mode``, float at boot: ``MISSION_REQUEST``; ``MISSION_ITEM_INT`` / ``MISSION_REQUEST_INT``
from the GCS switch it to ``MISSION_REQUEST_INT``), and a GCS ``MISSION_ACK`` UNSUPPORTED in the middle of
an upload makes it switch kinds and ask again (what MAVSDK does with a float request).
Each item is checked as it arrives; a bad one ends the transfer with a ``MISSION_ACK`` error
(``MAV_MISSION_UNSUPPORTED`` for a command the SITL does not fly, ``UNSUPPORTED_FRAME``,
``INVALID_PARAM1`` ... ``INVALID_PARAM7``, ``NO_SPACE``, ``DENIED`` for a second uploader,
``INVALID_SEQUENCE`` for an item out of order on ArduPilot) and a STATUSTEXT saying why; the
stored mission is unchanged. A missing item is requested again after ``retry_s`` (PX4 0.25 s,
ArduPilot 1 s); after ``timeout_s`` of silence (PX4 5 s, ArduPilot 8 s) the transfer is
abandoned (ArduPilot: ``MISSION_ACK`` OPERATION_CANCELLED and "Mission upload timeout"; PX4:
"Operation timeout").

Download: ``MISSION_REQUEST_LIST`` -> ``MISSION_COUNT`` -> ``MISSION_REQUEST_INT`` /
``MISSION_REQUEST`` (seq) -> ``MISSION_ITEM_INT`` / ``MISSION_ITEM`` -> GCS ``MISSION_ACK``.
``MISSION_CLEAR_ALL`` clears; ``MISSION_SET_CURRENT`` / ``MAV_CMD_DO_SET_MISSION_CURRENT`` set the
next item (the vehicle answers ``MISSION_CURRENT``).

ArduPilot flavour: item 0 is home. A fresh vehicle has a mission of 1 (home); a download's
item 0 is the current home; an upload's item 0 is accepted and ignored (home stays where it is);
after ``MISSION_CLEAR_ALL`` the count is 0 until home is written again (at the next arming), as
ArduCopter; a downloaded RTL item has frame 0 (ArduPilot stores no location for it).
Fence and rally lists (mission_type 1, 2) are always empty: clearing them (count 0) is
accepted, uploading points is refused with ``MAV_MISSION_UNSUPPORTED``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sim.sitl import dialect
from sim.sitl.geo import geodetic_to_ned

__all__ = ["MissionItem", "MissionProtocol", "NAV_COMMANDS", "DO_COMMANDS", "GLOBAL_FRAMES", "check_item"]

m = dialect.load()

MISSION, FENCE, RALLY = 0, 1, 2

NAV_COMMANDS = {16: "WP", 17: "LoitUnlim", 19: "LoitTime", 20: "RTL", 21: "Land", 22: "Takeoff"}
"""MAV_CMD ids of the navigation items the SITL flies (ArduPilot's short names)."""
DO_COMMANDS = {178: "ChangeSpeed"}
"""DO_ items the SITL executes."""
GLOBAL_FRAMES = frozenset({0, 3, 5, 6, 10, 11})
"""Frames of position items: AMSL (0, 5) or above home (3, 6; terrain 10, 11 = flat = above home)."""
AMSL_FRAMES = frozenset({0, 5})
_HERE_OK = frozenset({20, 21, 22})
"""Commands whose lat = lon = 0 means "where the vehicle is" (and RTL ignores its position)."""


@dataclass(frozen=True)
class MissionItem:
    """One stored item, as MISSION_ITEM_INT carries it (``x``/``y`` = lat/lon * 1e7 for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = MISSION

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7

    @property
    def here(self) -> bool:
        """lat = lon = 0 on a command where that means the current position."""
        return self.x == 0 and self.y == 0 and self.command in _HERE_OK

    @classmethod
    def from_msg(cls, msg: Any) -> "MissionItem":
        is_int = msg.get_msgId() == m.MAVLINK_MSG_ID_MISSION_ITEM_INT
        if is_int:
            x, y = int(msg.x), int(msg.y)
        else:  # legacy float MISSION_ITEM: lat/lon in degrees
            fx, fy = float(msg.x), float(msg.y)
            x = int(round(fx * 1e7)) if math.isfinite(fx) and abs(fx) < 200 else 2**31 - 1
            y = int(round(fy * 1e7)) if math.isfinite(fy) and abs(fy) < 400 else 2**31 - 1
        return cls(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
                   float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4), x, y, float(msg.z),
                   int(getattr(msg, "mission_type", 0) or 0))

    def to_msg(self, target: tuple[int, int], as_int: bool, current: int) -> Any:
        if as_int:
            return m.MAVLink_mission_item_int_message(target[0], target[1], self.seq, self.frame, self.command, current, self.autocontinue,
                                                      self.param1, self.param2, self.param3, self.param4, self.x, self.y, self.z, self.mission_type)
        return m.MAVLink_mission_item_message(target[0], target[1], self.seq, self.frame, self.command, current, self.autocontinue,
                                              self.param1, self.param2, self.param3, self.param4, self.x * 1e-7, self.y * 1e-7, self.z, self.mission_type)


_PX4_POSITION_FRAMES = frozenset({0, 3, 5, 6})
"""PX4 takes position items in GLOBAL / GLOBAL_RELATIVE_ALT (+ _INT); other items only in MAV_FRAME_MISSION (2)."""
_POSITION_COMMANDS = frozenset({16, 17, 19, 21, 22})
_PX4_INT_FRAME = {0: 5, 3: 6}
"""GLOBAL -> GLOBAL_INT, GLOBAL_RELATIVE_ALT -> GLOBAL_RELATIVE_ALT_INT."""


def check_item(item: MissionItem, home: tuple[float, float, float], max_distance_m: float, px4: bool = False) -> tuple[int, str] | None:
    """(MAV_MISSION_RESULT, reason) when ``item`` cannot be flown, else None. ``home`` = (lat, lon, alt AMSL).
    PX4 (``parse_mavlink_mission_item``): position items in frames 0/3/5/6 only, RTL and DO items in frame 2
    (MISSION) only -- QGC writes them so, a MAVProxy .waypoints RTL in frame 3 is refused; ArduPilot takes any."""
    cmd, seq = item.command, item.seq
    if cmd not in NAV_COMMANDS and cmd not in DO_COMMANDS:
        return m.MAV_MISSION_UNSUPPORTED, f"item {seq}: command {cmd} ({_cmd_name(cmd)}) not supported by this SITL"
    if px4:
        if cmd in _POSITION_COMMANDS and item.frame not in _PX4_POSITION_FRAMES and item.frame != 2:
            return m.MAV_MISSION_UNSUPPORTED_FRAME, f"item {seq}: frame {item.frame}"
        if cmd not in _POSITION_COMMANDS and item.frame != 2:
            return m.MAV_MISSION_UNSUPPORTED, f"item {seq}: {_cmd_name(cmd)} in frame {item.frame} (PX4: frame 2, MISSION)"
    p = (item.param1, item.param2, item.param3, item.param4)
    if cmd == 178:  # DO_CHANGE_SPEED: param2 speed > 0, or -1 (no change) / -2 (default)
        if not (math.isfinite(p[1]) and (p[1] > 0 or p[1] in (-1.0, -2.0))):
            return m.MAV_MISSION_INVALID_PARAM2, f"item {seq}: speed {p[1]!r} invalid"
        return None
    if item.frame not in GLOBAL_FRAMES and cmd != 20:  # RTL has no position: any frame (PX4: frame 2, checked above)
        return m.MAV_MISSION_UNSUPPORTED_FRAME, f"item {seq}: frame {item.frame} not supported (global frames only)"
    if cmd in (16, 19) and math.isfinite(p[0]) and p[0] < 0:
        return m.MAV_MISSION_INVALID_PARAM1, f"item {seq}: hold time {p[0]:g} s < 0"
    if cmd == 19 and not math.isfinite(p[0]):
        return m.MAV_MISSION_INVALID_PARAM1, f"item {seq}: loiter time must be a number"
    if not math.isfinite(item.z) or abs(item.z) > 10000.0:
        return m.MAV_MISSION_INVALID_PARAM7, f"item {seq}: altitude {item.z!r} out of range"
    if cmd == 20 or (item.here and not px4):  # PX4 takes lat = lon = 0 literally (measured: it heads for 0 N 0 E)
        return None
    if abs(item.x) > 900_000_000:
        return m.MAV_MISSION_INVALID_PARAM5_X, f"item {seq}: latitude {item.lat_deg:.7f} out of range"
    if abs(item.y) > 1_800_000_000:
        return m.MAV_MISSION_INVALID_PARAM6_Y, f"item {seq}: longitude {item.lon_deg:.7f} out of range"
    n, e, _ = geodetic_to_ned(item.lat_deg, item.lon_deg, home[2], *home)
    if not math.hypot(n, e) <= max_distance_m:
        return m.MAV_MISSION_INVALID_PARAM5_X, f"item {seq}: {math.hypot(n, e) / 1000:.1f} km from home (limit {max_distance_m:g} m)"
    return None


def _cmd_name(cmd: int) -> str:
    e = m.enums.get("MAV_CMD", {}).get(cmd)
    return e.name.replace("MAV_CMD_", "") if e is not None else "unknown"


class _Upload:
    __slots__ = ("partner", "mission_type", "count", "next_seq", "items", "last_rx", "last_tx", "requests", "warned")

    def __init__(self, partner: tuple[int, int], mission_type: int, count: int, now: float) -> None:
        self.partner, self.mission_type, self.count = partner, mission_type, count
        self.next_seq, self.items = 0, []
        self.last_rx = self.last_tx = now
        self.requests = 0
        self.warned = False


class MissionProtocol:
    """One vehicle's mission store and transfer state machine.

    ``home_fn()`` -> (lat, lon, alt AMSL) of the vehicle's home; ``text_fn(severity, text)`` -> the
    STATUSTEXT messages; ``on_change(kind, seq)`` is called when the mission is replaced or cleared
    (``"replaced"`` / ``"cleared"``) or the current item set (``"current"``).
    """

    def __init__(self, px4: bool, home_fn: Callable[[], tuple[float, float, float]], text_fn: Callable[[int, str], list[Any]],
                 on_change: Callable[[str, int], None], *, max_distance_m: float, max_items: int | None = None) -> None:
        self.px4 = px4
        self.home_fn, self.text_fn, self.on_change = home_fn, text_fn, on_change
        self.max_distance_m = max_distance_m
        self.max_items = max_items if max_items is not None else (500 if px4 else 700)
        self.retry_s = 0.25 if px4 else 1.0
        self.timeout_s = 5.0 if px4 else 8.0
        self.items: list[MissionItem] = [] if px4 else [self._home_item()]
        """The stored mission; on ArduPilot ``items[0]`` is a placeholder for home."""
        self.current = 0 if px4 else 1
        self.upload: _Upload | None = None
        self.int_mode = False
        """PX4: request items with MISSION_REQUEST_INT (True) or MISSION_REQUEST (False, at boot)."""
        self.counters = {"uploads": 0, "upload_errors": 0, "downloads": 0, "requests_resent": 0, "timeouts": 0}

    # ---- helpers --------------------------------------------------------------------------
    def _home_item(self) -> MissionItem:
        lat, lon, alt = self.home_fn()
        return MissionItem(0, 0, 16, 0, 1, 0.0, 0.0, 0.0, 0.0, int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt))

    def _item(self, seq: int) -> MissionItem:
        return self._home_item() if (seq == 0 and not self.px4) else self.items[seq]

    @property
    def count(self) -> int:
        """Items a download reports (ArduPilot: home included)."""
        return len(self.items)

    def nav_items(self) -> list[MissionItem]:
        """The items a flight executes (ArduPilot: without item 0)."""
        return self.items if self.px4 else self.items[1:]

    def has_mission(self) -> bool:
        return any(it.command in NAV_COMMANDS for it in self.nav_items())

    def first_nav_is_takeoff(self) -> bool:
        for it in self.nav_items():
            if it.command in NAV_COMMANDS:
                return it.command == 22
        return False

    def _ack(self, target: tuple[int, int], result: int, mission_type: int) -> Any:
        return m.MAVLink_mission_ack_message(target[0], target[1], result, mission_type)

    def _request(self, up: _Upload) -> Any:
        if not self.px4 or not self.int_mode:  # ArduCopter 4.7 always, PX4 in float mode, ask with MISSION_REQUEST
            return m.MAVLink_mission_request_message(up.partner[0], up.partner[1], up.next_seq, up.mission_type)
        return m.MAVLink_mission_request_int_message(up.partner[0], up.partner[1], up.next_seq, up.mission_type)

    def home_written(self) -> None:
        """ArduPilot: home was (re)written (arming, DO_SET_HOME): an empty mission gets its item 0 back."""
        if not self.px4 and not self.items:
            self.items = [self._home_item()]
            self.current = 1

    # ---- inbound --------------------------------------------------------------------------------
    def handle(self, msg: Any, now: float) -> list[Any]:
        """A MISSION_* message for this vehicle; returns the replies."""
        mid = msg.get_msgId()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = int(getattr(msg, "mission_type", 0) or 0)
        if self.px4 and mid in (m.MAVLINK_MSG_ID_MISSION_ITEM_INT, m.MAVLINK_MSG_ID_MISSION_REQUEST_INT):
            self.int_mode = True  # PX4 follows the GCS's message kind
        elif self.px4 and mid in (m.MAVLINK_MSG_ID_MISSION_ITEM, m.MAVLINK_MSG_ID_MISSION_REQUEST):
            self.int_mode = False
        if mid == m.MAVLINK_MSG_ID_MISSION_COUNT:
            return self._count(src, int(msg.count), mtype, now)
        if mid in (m.MAVLINK_MSG_ID_MISSION_ITEM_INT, m.MAVLINK_MSG_ID_MISSION_ITEM):
            return self._item_in(src, msg, now)
        if mid == m.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            if self.upload is not None:
                return [self._ack(src, m.MAV_MISSION_DENIED, mtype), *self.text_fn(6, "Mission download request ignored, already active")]
            self.counters["downloads"] += 1
            return [m.MAVLink_mission_count_message(src[0], src[1], self.count if mtype == MISSION else 0, mtype)]
        if mid in (m.MAVLINK_MSG_ID_MISSION_REQUEST_INT, m.MAVLINK_MSG_ID_MISSION_REQUEST):
            return self._request_in(src, int(msg.seq), mtype, mid == m.MAVLINK_MSG_ID_MISSION_REQUEST_INT)
        if mid == m.MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
            if self.upload is not None and self.upload.partner != src:
                return [self._ack(src, m.MAV_MISSION_DENIED, mtype)]
            self.upload = None
            if mtype in (MISSION, 255):
                self._replace([])  # ArduPilot too: 0 items until home is written again
                self.on_change("cleared", self.current)
            return [self._ack(src, m.MAV_MISSION_ACCEPTED, mtype)]
        if mid == m.MAVLINK_MSG_ID_MISSION_SET_CURRENT:
            return self.set_current(int(msg.seq))
        if mid == m.MAVLINK_MSG_ID_MISSION_ACK:
            up = self.upload
            if up is not None and up.partner == src and msg.type == m.MAV_MISSION_OPERATION_CANCELLED:
                self.upload = None  # the GCS gave up its upload
            elif up is not None and up.partner == src and msg.type == m.MAV_MISSION_UNSUPPORTED and self.px4:
                self.int_mode = not self.int_mode  # "INT or float mode is not supported": PX4 switches and asks again
                up.last_rx = up.last_tx = now
                return [self._request(up)]
            return []
        return []

    def _replace(self, items: list[MissionItem]) -> None:
        self.items = [MissionItem(k, it.frame, it.command, 0, it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)
                      for k, it in enumerate(items)]
        self.current = 0 if self.px4 else 1

    def set_current(self, seq: int) -> list[Any]:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: returns MISSION_CURRENT (+ STATUSTEXT when out of range)."""
        lo = 0 if self.px4 else 1
        if not lo <= seq < self.count:
            text = "WPM: WP CURR CMD: Not in list" if self.px4 else f"Mission: item {seq} not in mission of {self.count}"
            return [*self.text_fn(2 if self.px4 else 4, text), self.mission_current()]
        self.current = seq
        self.on_change("current", seq)
        return [self.mission_current()]

    def mission_current(self) -> Any:
        total = max(self.count - (0 if self.px4 else 1), 0) if self.has_mission() else 0
        return m.MAVLink_mission_current_message(self.current, total)

    def _count(self, src: tuple[int, int], count: int, mtype: int, now: float) -> list[Any]:
        if self.upload is not None and self.upload.partner != src:
            return [self._ack(src, m.MAV_MISSION_DENIED, mtype), *self.text_fn(2, "Mission upload refused: another upload is in progress")]
        self.upload = None
        if mtype in (FENCE, RALLY):
            if count == 0:
                return [self._ack(src, m.MAV_MISSION_ACCEPTED, mtype)]
            kind = "fence" if mtype == FENCE else "rally"
            return [self._ack(src, m.MAV_MISSION_UNSUPPORTED, mtype), *self.text_fn(4, f"Mission upload: {kind} points not supported by this SITL")]
        if mtype != MISSION:
            return [self._ack(src, m.MAV_MISSION_UNSUPPORTED, mtype), *self.text_fn(2, "Received unknown mission type, abort.")]
        if count > self.max_items:
            self.counters["upload_errors"] += 1
            text = "ERROR: Waypoint index exceeds list capacity" if self.px4 else f"Mission upload: {count} items exceed the capacity of {self.max_items}"
            return [self._ack(src, m.MAV_MISSION_NO_SPACE, mtype), *self.text_fn(2, text)]
        if count == 0:
            self._replace([] if self.px4 else [self._home_item()])
            self.on_change("cleared", self.current)
            return [self._ack(src, m.MAV_MISSION_ACCEPTED, mtype)]
        self.upload = _Upload(src, mtype, count, now)
        return [self._request(self.upload)]

    def _item_in(self, src: tuple[int, int], msg: Any, now: float) -> list[Any]:
        up = self.upload
        mtype = int(getattr(msg, "mission_type", 0) or 0)
        if up is None:
            text = "WPM: REJ. CMD: no upload in progress" if self.px4 else "Mission: item outside an upload"
            return [self._ack(src, m.MAV_MISSION_ERROR, mtype), *self.text_fn(4, text)]
        if src != up.partner:
            text = "REJ. WP CMD: partner id mismatch" if self.px4 else "Mission upload: item from another GCS"
            return [self._ack(src, m.MAV_MISSION_DENIED, mtype), *self.text_fn(2, text)]
        up.last_rx = now
        seq = int(msg.seq)
        if seq != up.next_seq:
            if seq < up.next_seq:
                return []  # a duplicate of an item already stored (our request was repeated)
            if self.px4:
                return [self._request(up)]  # PX4 asks again for the one it wants
            return [self._ack(src, m.MAV_MISSION_INVALID_SEQUENCE, mtype)]
        item = MissionItem.from_msg(msg)
        extra: list[Any] = []
        if not self.px4 and msg.get_msgId() == m.MAVLINK_MSG_ID_MISSION_ITEM and not up.warned:
            up.warned = True  # once per upload, as measured
            extra = self.text_fn(4, "got MISSION_ITEM; GCS should send MISSION_ITEM_INT")
        if not (seq == 0 and not self.px4):  # ArduPilot's item 0 is home: accepted, not used
            bad = check_item(item, self.home_fn(), self.max_distance_m, self.px4)
            if bad is not None:
                self.upload = None
                self.counters["upload_errors"] += 1
                text = f"IGN MISSION_ITEM: Invalid item ({bad[1]})" if self.px4 else f"Mission upload rejected: {bad[1]}"
                return [self._ack(src, bad[0], mtype), *self.text_fn(2 if self.px4 else 4, text)]
        up.items.append(item)
        up.next_seq += 1
        if up.next_seq < up.count:
            up.last_tx = now
            return [*extra, self._request(up)]
        self.upload = None
        items = list(up.items)
        if not self.px4:
            items[0] = self._home_item()
        self._replace(items)
        self.counters["uploads"] += 1
        self.on_change("replaced", self.current)
        done = [] if self.px4 else self.text_fn(6, "Flight plan received")
        return [*extra, self._ack(src, m.MAV_MISSION_ACCEPTED, mtype), *done]

    def _request_in(self, src: tuple[int, int], seq: int, mtype: int, as_int: bool) -> list[Any]:
        if self.upload is not None:
            return [self._ack(src, m.MAV_MISSION_DENIED, mtype)]
        if mtype != MISSION or not 0 <= seq < self.count:
            if self.px4:
                return [self._ack(src, m.MAV_MISSION_ERROR, mtype), *self.text_fn(2, "ERROR: wp index out of bounds")]
            return [m.MAVLink_mission_count_message(src[0], src[1], self.count if mtype == MISSION else 0, mtype),
                    self._ack(src, m.MAV_MISSION_INVALID_SEQUENCE, mtype)]
        it = self._item(seq)
        if self.px4 and it.frame in _PX4_INT_FRAME:  # PX4 returns global frames in the kind of the request (measured)
            f = _PX4_INT_FRAME[it.frame] if as_int else {v: k for k, v in _PX4_INT_FRAME.items()}.get(it.frame, it.frame)
            it = MissionItem(it.seq, f, it.command, it.current, it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)
        elif self.px4 and it.frame in _PX4_INT_FRAME.values() and not as_int:
            f = {v: k for k, v in _PX4_INT_FRAME.items()}[it.frame]
            it = MissionItem(it.seq, f, it.command, it.current, it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)
        if not self.px4 and it.command == 20:  # ArduPilot stores no location for RTL: it comes back in frame 0
            it = MissionItem(it.seq, 0, 20, it.current, it.autocontinue, it.param1, it.param2, it.param3, it.param4, 0, 0, 0.0)
        return [it.to_msg(src, as_int, 1 if seq == self.current else 0)]

    # ---- time ----------------------------------------------------------------------------------------
    def poll(self, now: float) -> list[Any]:
        """Re-requests and time-outs of an upload in progress."""
        up = self.upload
        if up is None:
            return []
        if now - up.last_rx > self.timeout_s:
            self.upload = None
            self.counters["timeouts"] += 1
            if self.px4:
                return self.text_fn(2, "Operation timeout")
            return [self._ack(up.partner, m.MAV_MISSION_OPERATION_CANCELLED, up.mission_type), *self.text_fn(4, "Mission upload timeout")]
        if now - up.last_tx >= self.retry_s:
            up.last_tx = now
            self.counters["requests_resent"] += 1
            return [self._request(up)]
        return []

    # ---- geometry for execution ------------------------------------------------------------------------
    @staticmethod
    def item_ned(item: MissionItem, home_cfg: tuple[float, float, float], vehicle_home_amsl: float,
                 here_ned: tuple[float, float, float]) -> tuple[float, float, float]:
        """The item's position in the swarm frame (NED from ``home_cfg``). lat = lon = 0 on takeoff/land
        (and a NaN-free RTL) = ``here_ned``; altitude frames: AMSL or above the vehicle's home."""
        alt_amsl = item.z if item.frame in AMSL_FRAMES else vehicle_home_amsl + item.z
        if item.here:
            return here_ned[0], here_ned[1], home_cfg[2] - alt_amsl
        return geodetic_to_ned(item.lat_deg, item.lon_deg, alt_amsl, *home_cfg)
