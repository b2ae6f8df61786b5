"""Flight logs of any writer -> one normalized account per vehicle (floor 2: tlog, identity, decode).

Inputs, told apart by their content (not their name):

- **.tlog** (MAVLink records: 8-byte big-endian µs timestamp + one raw packet) of any writer:
  swarmguard's own links, MAVProxy, QGroundControl, MAVSDK or pymavlink recorders. Decoded
  with :class:`bridge.decode.Decoder` (CRC, optional signature check), several files merged
  on their common clock (the record timestamps: the recorder's wall clock, µs since the epoch).
- **ArduPilot DataFlash .bin** (pymavlink's ``DFReader_binary``): POS, GPS, ORGN, MODE, ARM,
  EV, MSG, VER, CMD, PARM. Its clock is GPS time (UTC) once the GPS has a fix, so a .bin
  merges with tlogs of the same flight.
- **PX4 ULog .ulg** (pyulog): vehicle_global_position, vehicle_gps_position / sensor_gps,
  home_position, vehicle_status, actuator_armed, logged messages. UTC from the GPS's
  ``time_utc_usec`` (else boot time; such a log is not mergeable and says so).

:func:`read_logs(paths) <read_logs>` returns a :class:`FlightLog`: per input what could be read
(``InputInfo``: format, records, clock, problems such as "log ends mid-packet at byte N",
``usable``), per vehicle a :class:`VehicleLog` (autopilot, vehicle type, mode timeline with
the flavour's mode names -- pymavlink's ``mode_string_v10`` / ``mode_mapping_bynumber``, PX4
``nav_state`` mapped to the same names --, armed intervals, GPS fix, home and its moves,
track, waypoints, STATUSTEXTs, COMMAND_ACK results, link gaps, message census per compid)
and the identity account of the tlogs.

**Identity on replay** (:func:`decide_link_bits`): swarmguard's links and MAVProxy write the
number of the link a packet came in on into the timestamp's low 2 bits; other writers
(QGroundControl, pymavlink's and MAVSDK-based recorders) do not, and their low bits are
random -- read as link numbers they would split one vehicle over four "sources" and raise
false identity conflicts. Per tlog: when every (sysid, compid) stream of a non-GCS sender with
at least :data:`LINK_BITS_MIN_RECORDS` records carries one link number throughout, the file
uses the convention (each record's source is ``(file, link)``); otherwise (or with no such
stream) the whole file is one source ``(file, 0)``. Ground-station senders (sysid 255, or
a HEARTBEAT of type GCS) are left out of the test: MAVProxy writes the packets it forwards
from its ``--out`` clients with the raw clock. ``link_bits=True/False`` overrides.
"""

from __future__ import annotations

import contextlib
import heapq
import io
import math
import os
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.decode import Decoder, dialect
from bridge.identity import IdentityRegistry, describe_source
from bridge.signing import SigningPolicy
from bridge.tlog import LINK_BITS, TlogError, iter_tlog

__all__ = ["FORMATS", "LINK_BITS_MIN_RECORDS", "FlightLog", "InputInfo", "LogError", "TlogScan", "VehicleLog",
           "decide_link_bits", "detect_format", "merged_records", "px4_nav_state_name", "read_logs", "scan_tlog"]

FORMATS = ("tlog", "dataflash", "ulog")
LINK_BITS_MIN_RECORDS = 8
"""A stream needs this many records before its constant low bits count as link numbers (random bits:
all equal with probability 4^-7)."""

_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_ULOG_MAGIC = b"ULog\x01\x12\x35"
_DF_HEAD = b"\xa3\x95"
_MAX_TEXTS = 300
"""STATUSTEXTs kept per vehicle (the rest counted)."""

# PX4 vehicle_status.nav_state (msg/VehicleStatus.msg, PX4 1.16) -> the names pymavlink's interpret_px4_mode gives
_PX4_NAV_STATE = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "MISSION", 4: "LOITER", 5: "RTL", 6: "POSCTL_SLOW", 10: "ACRO",
                  12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD", 15: "STABILIZED", 17: "TAKEOFF", 18: "LAND",
                  19: "FOLLOWME", 20: "PRECLAND", 21: "ORBIT", 22: "VTOL_TAKEOFF"}


def px4_nav_state_name(nav_state: int) -> str:
    """PX4 ``nav_state`` -> the mode name pymavlink gives the same mode in a HEARTBEAT (``NAV_STATE(n)`` if unknown)."""
    return _PX4_NAV_STATE.get(int(nav_state), f"NAV_STATE({int(nav_state)})")


class LogError(ValueError):
    """An input that is not a log of a known format (the message names the file and why)."""


# ---- the account ------------------------------------------------------------------------------


@dataclass
class InputInfo:
    """What could be read from one input file."""

    path: str
    format: str | None
    """``tlog``, ``dataflash``, ``ulog`` or None (not a log)."""
    bytes: int = 0
    records: int = 0
    """Records (tlog), messages (.bin) or topic samples + logged messages (.ulg) read."""
    bytes_read: int = 0
    """Bytes of whole records/messages read (the rest is what the problems describe)."""
    clock: str = ""
    """What the times of this input are: ``recorder wall clock (µs since the epoch)``, ``GPS time (UTC)``, ``boot time``."""
    mergeable: bool = True
    """Its times are absolute (UTC): it can be merged with other inputs on one clock."""
    problems: list[str] = field(default_factory=list)
    """Plain statements: "no MAVLink packets found", "log ends mid-packet at byte N", ..."""
    link_bits: bool | None = None
    """tlog: whether the records' low timestamp bits were read as link numbers."""
    link_bits_reason: str = ""
    first_s: float | None = None
    last_s: float | None = None

    @property
    def usable(self) -> bool:
        return self.records > 0

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "format": self.format, "bytes": self.bytes, "records": self.records, "bytes_read": self.bytes_read,
                "clock": self.clock, "mergeable": self.mergeable, "usable": self.usable, "problems": list(self.problems),
                "link_bits": self.link_bits, "link_bits_reason": self.link_bits_reason, "first_s": self.first_s, "last_s": self.last_s}


@dataclass
class VehicleLog:
    """Everything one sender (a sysid; for .bin/.ulg the logging vehicle) told, times in seconds on the log clock."""

    sysid: int
    label: str
    """``sysid N`` (tlogs) or ``sysid N (file)`` (a .bin/.ulg)."""
    inputs: list[str] = field(default_factory=list)
    role: str = "unknown"
    """``vehicle`` (an autopilot HEARTBEAT), ``ground station`` (GCS HEARTBEAT or sysid 255), ``component``, ``unknown``."""
    autopilot: int | None = None
    """MAV_AUTOPILOT of its autopilot HEARTBEAT (3 ArduPilot, 12 PX4)."""
    mav_type: int | None = None
    version: str = ""
    first_s: float | None = None
    last_s: float | None = None
    messages: int = 0
    census: dict[int, Counter] = field(default_factory=lambda: defaultdict(Counter))
    """compid -> message type -> count."""
    modes: list[tuple[float, str]] = field(default_factory=list)
    """(t, mode name) at every change."""
    armed: list[list[float | None]] = field(default_factory=list)
    """[armed at, disarmed at (None: still armed at the end)]."""
    fix: list[tuple[float, int]] = field(default_factory=list)
    """(t, GPS fix type) at every change."""
    homes: list[tuple[float, float, float, float]] = field(default_factory=list)
    """(t, lat, lon, alt AMSL) at every change of home (the first = home set)."""
    origins: list[tuple[float, float, float, float]] = field(default_factory=list)
    """(t, lat, lon, alt) of GPS_GLOBAL_ORIGIN / the EKF origin at every change."""
    home_nan_q: int = 0
    """HOME_POSITIONs whose quaternion was NaN (ArduPilot)."""
    track_t: list[float] = field(default_factory=list)
    track_lat: list[float] = field(default_factory=list)
    track_lon: list[float] = field(default_factory=list)
    track_alt: list[float] = field(default_factory=list)
    """Valid global positions (GLOBAL_POSITION_INT / POS / vehicle_global_position): degrees, metres AMSL."""
    track_source: str = ""
    positions_zero: int = 0
    """Positions with lat = lon = 0 (ArduPilot before the GPS fix): not positions, not in the track."""
    positions_bad: int = 0
    """Positions outside ±90/±180 or not finite."""
    waypoints: dict[int, tuple[float, float, float, int]] = field(default_factory=dict)
    """Mission item seq -> (lat, lon, alt, command) seen in the log (uploaded to or sent by the vehicle)."""
    texts: list[tuple[float, int, str]] = field(default_factory=list)
    texts_dropped: int = 0
    acks: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))
    """command name -> result name -> count (COMMAND_ACKs the vehicle sent)."""
    gaps: list[tuple[float, float]] = field(default_factory=list)
    """Silences longer than the gap threshold: (last message before, first after)."""
    _mode_key: Any = None
    _fix_type: int | None = None
    _text_id: int = 0

    @property
    def flavour(self) -> str:
        return {3: "ArduPilot", 12: "PX4"}.get(self.autopilot, "other" if self.autopilot is not None else "")

    def first_fix_s(self) -> float | None:
        return next((t for t, f in self.fix if f >= 3), None)

    def count(self, compid: int, name: str, t: float, n: int = 1) -> None:
        self.census[compid][name] += n
        self.messages += n
        if self.first_s is None or t < self.first_s:
            self.first_s = t
        if self.last_s is None or t > self.last_s:
            self.last_s = t

    def set_mode(self, t: float, name: str) -> None:
        if not self.modes or self.modes[-1][1] != name:
            self.modes.append((t, name))

    def set_armed(self, t: float, armed: bool) -> None:
        now_armed = bool(self.armed) and self.armed[-1][1] is None
        if armed and not now_armed:
            self.armed.append([t, None])
        elif not armed and now_armed:
            self.armed[-1][1] = t

    def set_fix(self, t: float, fix_type: int) -> None:
        if fix_type != self._fix_type:
            self._fix_type = fix_type
            self.fix.append((t, int(fix_type)))

    def set_home(self, t: float, lat: float, lon: float, alt: float) -> None:
        if not self.homes or self.homes[-1][1:] != (lat, lon, alt):
            self.homes.append((t, lat, lon, alt))

    def set_origin(self, t: float, lat: float, lon: float, alt: float) -> None:
        if not self.origins or self.origins[-1][1:] != (lat, lon, alt):
            self.origins.append((t, lat, lon, alt))

    def add_position(self, t: float, lat: float, lon: float, alt: float) -> None:
        if lat == 0.0 and lon == 0.0:
            self.positions_zero += 1
            return
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(alt)):
            self.positions_bad += 1
            return
        self.track_t.append(t)
        self.track_lat.append(lat)
        self.track_lon.append(lon)
        self.track_alt.append(alt)

    def add_text(self, t: float, severity: int, text: str) -> None:
        if len(self.texts) < _MAX_TEXTS:
            self.texts.append((t, int(severity), text))
        else:
            self.texts_dropped += 1

    def add_gap(self, t_before: float, t_after: float) -> None:
        self.gaps.append((t_before, t_after))


@dataclass
class FlightLog:
    """What :func:`read_logs` found in all its inputs."""

    inputs: list[InputInfo]
    vehicles: dict[str, VehicleLog]
    """label -> vehicle (every sender: vehicles, ground stations, components), in order of first appearance."""
    t0_s: float | None
    """Earliest time of all inputs (the report's zero)."""
    decoder: dict[str, int] = field(default_factory=dict)
    """The tlog decoder's counters (drops by reason)."""
    identity: IdentityRegistry | None = None
    """The tlogs' identity account (sources per the link-bits rule; observed, nothing dropped from the census)."""
    gaps: list[tuple[float, float]] = field(default_factory=list)
    """Silences of the whole tlog stream longer than the gap threshold."""
    clock_backwards: int = 0
    """Records whose timestamp is earlier than the one before (within one file)."""
    gap_s: float = 2.0
    peer_reports: int = 0
    """SWARM_PEER_REPORT messages decoded."""
    signed_frames: int = 0

    @property
    def usable(self) -> bool:
        return any(i.usable for i in self.inputs)


# ---- format detection and the tlog scan ----------------------------------------------------------


def detect_format(path: str | os.PathLike, head: bytes | None = None) -> str | None:
    """``tlog``, ``dataflash``, ``ulog`` from the first bytes (None: none of these)."""
    if head is None:
        try:
            with open(path, "rb") as f:
                head = f.read(16)
        except OSError as exc:
            raise LogError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if head.startswith(_ULOG_MAGIC):
        return "ulog"
    if head.startswith(_DF_HEAD) and len(head) > 2 and head[2] == 0x80:  # an FMT message first
        return "dataflash"
    if len(head) >= 9 and head[8] in (0xFD, 0xFE):
        return "tlog"
    return None


@dataclass
class TlogScan:
    """One pass over a tlog's raw records (no decoding): what the identity rule and the problems need."""

    records: list[tuple[int, bytes, int]]
    """(t_us, packet, low 2 bits) of every whole record."""
    bytes: int
    bytes_read: int
    problem: str | None
    """Why reading stopped before the end (None: read to the end)."""
    links: dict[tuple[int, int], Counter] = field(default_factory=dict)
    """(sysid, compid) -> low-bits value -> records."""
    gcs_sysids: set[int] = field(default_factory=set)


def scan_tlog(path: str | os.PathLike) -> TlogScan:
    """Read a tlog's whole records with :func:`bridge.tlog.iter_tlog` and say where and why it stopped."""
    p = Path(path)
    size = p.stat().st_size
    recs: list[tuple[int, bytes, int]] = []
    links: dict[tuple[int, int], Counter] = defaultdict(Counter)
    gcs: set[int] = set()
    off = 0
    problem = None
    try:
        for t_us, pkt, link in iter_tlog(p, strict=True, with_link=True):
            recs.append((t_us, pkt, link))
            off += 8 + len(pkt)
            if pkt[0] == 0xFD:
                s, c, mid, pay = pkt[5], pkt[6], pkt[7] | pkt[8] << 8 | pkt[9] << 16, 10
            else:
                s, c, mid, pay = pkt[3], pkt[4], pkt[5], 6
            links[(s, c)][link] += 1
            if mid == 0 and len(pkt) > pay + 4 and pkt[pay + 4] == _MAV_TYPE_GCS:
                gcs.add(s)
    except TlogError:
        rest = size - off
        head = off + 8
        if rest < 9 or _cut_packet(p, off, size):
            problem = f"log ends mid-packet at byte {off} ({rest} bytes of an incomplete record)"
        elif not recs:
            problem = "no MAVLink packets found" + (f" ({size} bytes that are not tlog records)" if size else "")
        else:
            problem = f"no MAVLink packet at byte {head} (record at byte {off}): stopped there, {rest} bytes not read"
    if not recs and problem is None:
        problem = "no MAVLink packets found (empty file)" if size == 0 else "no MAVLink packets found"
    return TlogScan(recs, size, off, problem, dict(links), gcs)


def _cut_packet(p: Path, off: int, size: int) -> bool:
    """The record at ``off`` starts like a MAVLink packet whose length runs past the end of the file."""
    with open(p, "rb") as f:
        f.seek(off)
        b = f.read(12)
    if len(b) < 9 or b[8] not in (0xFD, 0xFE):
        return False
    if len(b) < 10:
        return True
    n = (12 + b[9] + (13 if len(b) > 10 and b[10] & 1 else 0)) if b[8] == 0xFD else 8 + b[9]
    return off + 8 + n > size


def decide_link_bits(scan: TlogScan) -> tuple[bool, str]:
    """The identity rule (module docstring): ``(use link bits, why)``."""
    streams = {k: v for k, v in scan.links.items() if k[0] != 255 and k[0] not in scan.gcs_sysids
               and sum(v.values()) >= LINK_BITS_MIN_RECORDS}
    if not streams:
        return False, f"no non-GCS stream with >= {LINK_BITS_MIN_RECORDS} records: one source per file"
    mixed = sorted(k for k, v in streams.items() if len(v) > 1)
    if mixed:
        s, c = mixed[0]
        vals = sorted(scan.links[(s, c)])
        return False, (f"{len(mixed)} of {len(streams)} streams carry several low-bit values (e.g. {s}/{c}: {vals}): "
                       "not link numbers (a writer without MAVProxy's convention); one source per file")
    used = sorted({next(iter(v)) for v in streams.values()})
    return True, f"every one of {len(streams)} vehicle streams keeps one link number (links {used}): MAVProxy's / swarmguard's convention"


def merged_records(scans: Sequence[tuple[str, TlogScan, bool]]) -> Iterator[tuple[int, bytes, tuple[str, int]]]:
    """Records of several tlogs merged on their timestamps: ``(t_us, packet, source)``, source = ``(file, link or 0)``.

    Within a file the record order is kept (a clock that steps back stays where it was written)."""
    def one(name: str, scan: TlogScan, bits: bool) -> Iterator[tuple[int, bytes, tuple[str, int]]]:
        if bits:
            return ((t, pkt, (name, link)) for t, pkt, link in scan.records)
        src = (name, 0)
        return ((t, pkt, src) for t, pkt, _ in scan.records)

    its = [one(n, s, b) for n, s, b in scans]
    if len(its) == 1:
        return its[0]
    return heapq.merge(*its, key=lambda r: r[0])


# ---- reading --------------------------------------------------------------------------------------


def read_logs(paths: Sequence[str | os.PathLike], *, link_bits: bool | None = None, signing: SigningPolicy | None = None,
              gap_s: float = 2.0, on_record: Callable[[int], None] | None = None) -> FlightLog:
    """Read every input (see the module docstring); never raises for bad content (it is in ``inputs[i].problems``).

    ``link_bits``: None = per file by :func:`decide_link_bits`; ``signing``: verify signed tlogs (unsigned frames
    are still read unless the policy requires signing); ``gap_s``: silences longer than this are link gaps;
    ``on_record(n)``: progress, called every 4096 tlog records with the number read so far.
    Raises :class:`LogError` only for a path that cannot be opened."""
    if not (isinstance(gap_s, (int, float)) and math.isfinite(gap_s) and gap_s > 0):
        raise ValueError(f"gap_s must be a finite number > 0, got {gap_s!r}")
    infos: list[InputInfo] = []
    vehicles: dict[str, VehicleLog] = {}
    tl_scans: list[tuple[str, TlogScan, bool]] = []
    tl_infos: list[InputInfo] = []
    others: list[tuple[InputInfo, str]] = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise LogError(f"{p}: no such file")
        size = p.stat().st_size
        fmt = detect_format(p)
        info = InputInfo(str(p), fmt, size)
        infos.append(info)
        suffix = p.suffix.lower()
        if fmt is None:
            if size == 0:
                info.problems.append("empty file (0 bytes): no MAVLink packets found")
            elif suffix == ".bin":
                info.problems.append("not an ArduPilot DataFlash log (no FMT header at byte 0)")
            elif suffix == ".ulg":
                info.problems.append("not a PX4 ULog (no 'ULog' header at byte 0)")
            else:
                info.problems.append("no MAVLink packets found (not a tlog, DataFlash .bin or ULog)")
            continue
        if fmt == "tlog":
            scan = scan_tlog(p)
            info.records, info.bytes_read = len(scan.records), scan.bytes_read
            if scan.problem:
                info.problems.append(scan.problem)
            info.clock = "recorder wall clock (µs since the epoch)"
            if link_bits is None:
                bits, why = decide_link_bits(scan)
            else:
                bits, why = bool(link_bits), "set by the caller"
            info.link_bits, info.link_bits_reason = bits, why
            if scan.records:
                info.first_s, info.last_s = scan.records[0][0] / 1e6, max(r[0] for r in scan.records) / 1e6
                tl_scans.append((str(p), scan, bits))
                tl_infos.append(info)
        else:
            others.append((info, fmt))
    log = FlightLog(infos, vehicles, None, gap_s=gap_s)
    if tl_scans:
        _decode_tlogs(log, tl_scans, signing, on_record)
    for info, fmt in others:
        try:
            if fmt == "dataflash":
                _read_dataflash(log, info)
            else:
                _read_ulog(log, info)
        except Exception as exc:  # a corrupt file the library cannot read: a statement, never a crash
            info.problems.append(f"cannot be read: {type(exc).__name__}: {exc}")
    firsts = [v.first_s for v in vehicles.values() if v.first_s is not None]
    firsts += [i.first_s for i in infos if i.first_s is not None]
    log.t0_s = min(firsts) if firsts else None
    if sum(1 for i in infos if i.usable) > 1 and any(i.usable and not i.mergeable for i in infos):
        for i in infos:
            if i.usable and not i.mergeable:
                i.problems.append("its clock is boot time (no GPS time in the log): not on the other inputs' clock")
    return log


def _vehicle(log: FlightLog, label: str, sysid: int, path: str) -> VehicleLog:
    v = log.vehicles.get(label)
    if v is None:
        v = log.vehicles[label] = VehicleLog(sysid, label)
    if path not in v.inputs:
        v.inputs.append(path)
    return v


def _decode_tlogs(log: FlightLog, scans: list[tuple[str, TlogScan, bool]], signing: SigningPolicy | None,
                  on_record: Callable[[int], None] | None) -> None:
    """The decode pass over the merged records: census, per-vehicle account, identity (observed), gaps."""
    m = dialect()
    dec = Decoder(allowed_sysids=None, own_sysid=-1,  # -1: no sysid is "our echo": every sender is counted
                  signing=signing, identity=None)
    ident = IdentityRegistry()
    veh = log.vehicles
    bysys: dict[int, VehicleLog] = {}
    names: dict[int, str] = {}
    last_by_sys: dict[int, float] = {}
    counters = dec.counters
    gap = log.gap_s
    last_t = None
    last_in_file: dict[str, int] = {}
    n = 0
    gcs = {255}
    for _, sc, _ in scans:
        gcs |= sc.gcs_sysids
    names_ = [Path(n).name for n, _, _ in scans]
    src_names = {n: (Path(n).name if names_.count(Path(n).name) == 1 else n) for n, _, _ in scans}
    H = _TlogHandlers(m)
    handlers = H.table
    for t_us, pkt, src in merged_records(scans):
        n += 1
        if on_record is not None and n % 4096 == 0:
            on_record(n)
        t = t_us / 1e6
        prev = last_in_file.get(src[0])
        if prev is not None and t_us < prev:
            log.clock_backwards += 1
        last_in_file[src[0]] = t_us
        if last_t is not None and t - last_t > gap:
            log.gaps.append((last_t, t))
        if last_t is None or t > last_t:
            last_t = t
        if pkt[0] == 0xFD and pkt[2] & 1:
            log.signed_frames += 1
        unk = counters["drop_unknown_msg"]
        msgs = dec.feed(pkt, datagram=True, now_s=t)
        if not msgs:
            if counters["drop_unknown_msg"] != unk:  # a message id of no dialect we know: still in the census
                if pkt[0] == 0xFD:
                    s, c, mid = pkt[5], pkt[6], pkt[7] | pkt[8] << 8 | pkt[9] << 16
                else:
                    s, c, mid = pkt[3], pkt[4], pkt[5]
                v = bysys.get(s)
                if v is None:
                    v = bysys[s] = _vehicle(log, f"sysid {s}", s, src[0])
                v.count(c, _unknown_name(mid), t)
                _gap(v, last_by_sys, s, t, gap)
            continue
        for msg in msgs:
            hd = msg._header
            s, c, mid = hd.srcSystem, hd.srcComponent, hd.msgId
            v = bysys.get(s)
            if v is None:
                v = bysys[s] = _vehicle(log, f"sysid {s}", s, src[0])
            elif src[0] not in v.inputs:
                v.inputs.append(src[0])
            name = names.get(mid)
            if name is None:
                name = names[mid] = msg.get_type()
            v.count(c, name, t)
            _gap(v, last_by_sys, s, t, gap)
            if s not in gcs:  # ground stations are not vehicles the gateway binds (it drops sysid 255 as its own)
                ident.admit(s, c, (src_names[src[0]], src[1]), t, mid)
            h = handlers.get(mid)
            if h is not None:
                h(v, c, msg, t, log)
    if on_record is not None:
        on_record(n)
    for v in bysys.values():
        banner = next((x for _, _, x in v.texts if x.startswith(("ArduCopter", "ArduPlane", "ArduRover", "ArduSub", "APM:"))), "")
        if banner:
            v.version = banner
        if v.role == "unknown":
            v.role = "ground station" if v.sysid == 255 else "unknown"
    log.decoder = dict(counters)
    log.identity = ident


_OTHER_NAMES: dict[int, str] | None = None


def _unknown_name(mid: int) -> str:
    """Census name of a message id our dialect (common + swarmguard) does not decode: its name in pymavlink's
    ``all`` dialect (ArduPilot's AHRS, EKF_STATUS_REPORT, ... are ardupilotmega's), else ``UNKNOWN_<id>``."""
    global _OTHER_NAMES
    if _OTHER_NAMES is None:
        try:
            from pymavlink.dialects.v20 import all as _all

            _OTHER_NAMES = {k: c.msgname for k, c in _all.mavlink_map.items()}
        except Exception:  # pragma: no cover - a pymavlink without the 'all' dialect
            _OTHER_NAMES = {}
    name = _OTHER_NAMES.get(mid)
    return f"{name} (not decoded)" if name else f"UNKNOWN_{mid}"


def _gap(v: VehicleLog, last: dict[int, float], s: int, t: float, gap: float) -> None:
    p = last.get(s)
    if p is not None and t - p > gap:
        v.add_gap(p, t)
    if p is None or t > p:
        last[s] = t


class _TlogHandlers:
    """Per message id: what the account takes from it (everything else is only counted)."""

    def __init__(self, m: Any) -> None:
        self.m = m
        from pymavlink import mavutil

        self._mode_string = mavutil.mode_string_v10
        self._cmd_names = {k: v.name for k, v in m.enums.get("MAV_CMD", {}).items()}
        self._res_names = {k: v.name.replace("MAV_RESULT_", "") for k, v in m.enums.get("MAV_RESULT", {}).items()}
        self.table: dict[int, Callable[..., None]] = {
            m.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position,
            m.MAVLINK_MSG_ID_GPS_RAW_INT: self.gps_raw,
            m.MAVLINK_MSG_ID_HOME_POSITION: self.home,
            m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self.origin,
            m.MAVLINK_MSG_ID_STATUSTEXT: self.text,
            m.MAVLINK_MSG_ID_COMMAND_ACK: self.ack,
            m.MAVLINK_MSG_ID_MISSION_ITEM_INT: self.mission_item,
            m.MAVLINK_MSG_ID_MISSION_ITEM: self.mission_item,
            m.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.version,
        }
        peer = getattr(m, "MAVLINK_MSG_ID_SWARM_PEER_REPORT", None)
        if peer is not None:
            self.table[peer] = self.peer

    def heartbeat(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        if msg.type == _MAV_TYPE_GCS:
            if v.role == "unknown":
                v.role = "ground station"
            return
        if msg.autopilot == _MAV_AUTOPILOT_INVALID:
            if v.role == "unknown":
                v.role = "component"
            return
        v.role = "vehicle"
        v.autopilot, v.mav_type = msg.autopilot, msg.type
        key = (msg.base_mode, msg.custom_mode, msg.type, msg.autopilot)
        if key != v._mode_key:
            v._mode_key = key
            v.set_mode(t, self._mode_string(msg))
            v.set_armed(t, bool(msg.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED))

    def global_position(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        if compid != 1 and v.role == "vehicle":
            return
        if not v.track_source:
            v.track_source = "GLOBAL_POSITION_INT"
        v.add_position(t, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)

    def gps_raw(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        v.set_fix(t, msg.fix_type)

    def home(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        q = msg.q
        if any(x != x for x in q):
            v.home_nan_q += 1
        if msg.latitude == 0 and msg.longitude == 0:
            return
        v.set_home(t, msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def origin(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        if msg.latitude == 0 and msg.longitude == 0:
            return
        v.set_origin(t, msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def text(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        txt = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        txt = txt.rstrip("\x00")
        sid = getattr(msg, "id", 0)
        if sid and v.texts and v._text_id == sid and getattr(msg, "chunk_seq", 0) > 0:  # a long text's next chunk (PX4)
            t_, sev, prev = v.texts[-1]
            v.texts[-1] = (t_, sev, (prev + txt).rstrip())
            return
        v._text_id = sid
        v.add_text(t, msg.severity, txt.rstrip())

    def ack(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        cmd = self._cmd_names.get(msg.command, str(msg.command)).replace("MAV_CMD_", "")
        v.acks[cmd][self._res_names.get(msg.result, str(msg.result))] += 1

    def mission_item(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        lat, lon = (msg.x * 1e-7, msg.y * 1e-7) if is_int else (float(msg.x), float(msg.y))
        if lat == 0 and lon == 0:
            return
        # a GCS uploading: the item belongs to its target; a vehicle sending its mission: to itself
        owner = v
        if v.role != "vehicle" and getattr(msg, "target_system", 0):
            tgt = msg.target_system
            owner = log.vehicles.get(f"sysid {tgt}") or _vehicle(log, f"sysid {tgt}", tgt, v.inputs[0] if v.inputs else "")
        owner.waypoints[int(msg.seq)] = (lat, lon, float(msg.z), int(msg.command))

    def version(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        v.version = v.version or _sw_version(int(msg.flight_sw_version))

    def peer(self, v: VehicleLog, compid: int, msg: Any, t: float, log: FlightLog) -> None:
        log.peer_reports += 1


# ---- ArduPilot DataFlash (.bin) ---------------------------------------------------------------------

_DF_TYPES = ["POS", "GPS", "ORGN", "MODE", "ARM", "EV", "MSG", "VER", "CMD", "PARM"]


def _read_dataflash(log: FlightLog, info: InputInfo) -> None:
    from pymavlink import DFReader, mavutil

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):  # DFReader prints "bad header ..." per byte it skips
        r = DFReader.DFReader_binary(info.path, zero_time_base=False)
    counts = {r.id_to_name[i]: c for i, c in enumerate(r.counts) if c and i in r.id_to_name}
    info.records = sum(counts.values())
    sysid = 1
    msgs: list[Any] = []
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        while True:
            msg = r.recv_match(type=_DF_TYPES)
            if msg is None:
                break
            msgs.append(msg)
            if msg.get_type() == "PARM" and msg.Name == "SYSID_THISMAV":
                sysid = int(msg.Value)
    # where the last whole message ends (DFReader indexed every message's offset)
    ends = sorted((r.offsets[i][-1], r.offsets[i][-1] + r.formats[i].len) for i in range(len(r.counts))
                  if r.counts[i] > 0 and r.offsets[i] and i in r.formats)
    cut_at = None
    while ends and ends[-1][1] > info.bytes:  # indexed, but runs past the end of the file: cut mid-message
        cut_at = ends.pop()[0]
        info.records -= 1
    rest = info.bytes - ends[-1][1] if ends else info.bytes
    info.bytes_read = info.bytes - rest
    skipped = out.getvalue().count("bad header")
    if skipped:
        info.problems.append(f"{skipped} bytes skipped that were not DataFlash messages")
    if rest > 0:
        at = cut_at if cut_at is not None else info.bytes - rest
        info.problems.append(f"log ends mid-message at byte {at} ({info.bytes - at} bytes of an incomplete message)")
    if not info.records:
        info.problems.append("no DataFlash messages found")
        return
    gps_clock = any(m_.get_type() == "GPS" and getattr(m_, "GWk", 0) for m_ in msgs)
    info.clock = "GPS time (UTC, pymavlink DFReader)" if gps_clock else "boot time (no GPS week in the log)"
    info.mergeable = gps_clock
    name = Path(info.path).name
    v = _vehicle(log, f"sysid {sysid} ({name})", sysid, info.path)
    v.role = "vehicle"
    v.autopilot = 3
    v.mav_type = int(getattr(r, "mav_type", 0) or 0) or None
    v.track_source = "DataFlash POS"
    modes = mavutil.mode_mapping_bynumber(v.mav_type) if v.mav_type else None
    for k, c in counts.items():
        v.census[1][k] += c
        v.messages += c
    ts = [m_._timestamp for m_ in msgs]
    if ts:
        v.first_s, v.last_s = min(ts), max(ts)
        info.first_s, info.last_s = v.first_s, v.last_s
    for msg in msgs:
        ty, t = msg.get_type(), msg._timestamp
        if ty == "POS":
            v.add_position(t, float(msg.Lat), float(msg.Lng), float(msg.Alt))
        elif ty == "GPS":
            if getattr(msg, "I", 0) == 0:
                v.set_fix(t, int(msg.Status))
        elif ty == "ORGN":
            (v.set_origin if msg.Type == 0 else v.set_home)(t, float(msg.Lat), float(msg.Lng), float(msg.Alt))
        elif ty == "MODE":
            num = int(msg.ModeNum) if hasattr(msg, "ModeNum") else int(msg.Mode)
            v.set_mode(t, modes.get(num, f"Mode({num})") if modes else f"Mode({num})")
        elif ty == "ARM":
            v.set_armed(t, bool(msg.ArmState))
        elif ty == "EV":
            if msg.Id in (10, 11):  # ARMED / DISARMED
                v.set_armed(t, msg.Id == 10)
        elif ty == "MSG":
            v.add_text(t, 6, str(msg.Message))
        elif ty == "VER":
            v.version = str(getattr(msg, "FWS", "")) or v.version
        elif ty == "CMD":
            lat, lon = float(msg.Lat), float(msg.Lng)
            if not (lat == 0 and lon == 0):
                v.waypoints[int(msg.CNum)] = (lat, lon, float(msg.Alt), int(msg.CId))
    if not v.version:
        v.version = next((t_ for _, _, t_ in v.texts if t_.startswith("Ardu")), "")


# ---- PX4 ULog (.ulg) ----------------------------------------------------------------------------------


def _read_ulog(log: FlightLog, info: InputInfo) -> None:
    import numpy as np
    from pyulog import ULog

    u = ULog(info.path)
    data = {d.name: d.data for d in u.data_list if d.multi_id == 0}
    nsamples = sum(len(d.data["timestamp"]) for d in u.data_list)
    info.records = nsamples + len(u.logged_messages)
    info.bytes_read = info.bytes
    if getattr(u, "file_corruption", False):
        info.problems.append("the ULog is corrupt past some point (pyulog: file_corruption); read up to there")
    if not info.records:
        info.problems.append("no ULog data found")
        return
    # clock: UTC from the GPS (time_utc_usec - timestamp), else boot time
    off_us = None
    for name in ("vehicle_gps_position", "sensor_gps"):
        g = data.get(name)
        if g is not None and "time_utc_usec" in g:
            ok = np.nonzero(g["time_utc_usec"] > 0)[0]
            if ok.size:
                off_us = int(g["time_utc_usec"][ok[0]]) - int(g["timestamp"][ok[0]])
                break
    info.mergeable = off_us is not None
    info.clock = "GPS time (UTC, time_utc_usec)" if off_us is not None else "boot time (no GPS UTC in the log)"
    base = off_us if off_us is not None else 0

    def ts(arr: Any) -> Any:
        return (arr.astype(np.float64) + base) / 1e6

    st = data.get("vehicle_status")
    sysid = int(st["system_id"][0]) if st is not None and "system_id" in st and len(st["system_id"]) else int(u.initial_parameters.get("MAV_SYS_ID", 1))
    name = Path(info.path).name
    v = _vehicle(log, f"sysid {sysid} ({name})", sysid, info.path)
    v.role = "vehicle"
    v.autopilot = 12
    v.mav_type = int(st["system_type"][0]) if st is not None and "system_type" in st and len(st["system_type"]) else None
    v.version = str(u.msg_info_dict.get("ver_sw_release", "")) and _px4_release(u.msg_info_dict.get("ver_sw_release"))
    for d in u.data_list:
        v.census[1][d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"] += len(d.data["timestamp"])
    v.census[1]["logged_message"] += len(u.logged_messages)
    v.messages = sum(v.census[1].values())
    v.first_s, v.last_s = (u.start_timestamp + base) / 1e6, (u.last_timestamp + base) / 1e6
    info.first_s, info.last_s = v.first_s, v.last_s
    gp = data.get("vehicle_global_position")
    if gp is not None:
        v.track_source = "ULog vehicle_global_position"
        valid = gp.get("lat_lon_valid", np.ones(len(gp["timestamp"]), dtype=bool))
        for t, lat, lon, alt, ok in zip(ts(gp["timestamp"]), gp["lat"], gp["lon"], gp["alt"], valid):
            if ok:
                v.add_position(float(t), float(lat), float(lon), float(alt))
    g = data.get("vehicle_gps_position") or data.get("sensor_gps")
    if g is not None:
        for t, f in zip(ts(g["timestamp"]), g["fix_type"]):
            v.set_fix(float(t), int(f))
    hp = data.get("home_position")
    if hp is not None:
        valid = hp.get("valid_hpos", np.ones(len(hp["timestamp"]), dtype=bool))
        for t, lat, lon, alt, ok in zip(ts(hp["timestamp"]), hp["lat"], hp["lon"], hp["alt"], valid):
            if ok:
                v.set_home(float(t), float(lat), float(lon), float(alt))
    if st is not None:
        for t, nav, arm in zip(ts(st["timestamp"]), st["nav_state"], st["arming_state"]):
            v.set_mode(float(t), px4_nav_state_name(int(nav)))
            v.set_armed(float(t), int(arm) == 2)
    for lm in u.logged_messages:
        v.add_text((lm.timestamp + base) / 1e6, int(lm.log_level) - 48 if isinstance(lm.log_level, int) and lm.log_level >= 48 else int(getattr(lm, "log_level", 6)), lm.message.strip())


def _sw_version(r: int) -> str:
    """0xAABBCCTT (AUTOPILOT_VERSION.flight_sw_version, ULog ver_sw_release) -> ``A.B.C`` + the FIRMWARE_VERSION_TYPE."""
    kind = r & 0xFF
    tag = "" if kind >= 255 else (" RC" if kind >= 192 else " beta" if kind >= 128 else " alpha" if kind >= 64 else " dev")
    return f"{r >> 24 & 255}.{r >> 16 & 255}.{r >> 8 & 255}{tag}"


def _px4_release(rel: Any) -> str:
    """ULog ``ver_sw_release`` -> ``PX4 A.B.C RC``."""
    try:
        return "PX4 " + _sw_version(int(rel))
    except (TypeError, ValueError):
        return ""


def describe(source: Any) -> str:
    """A source as the report names it (``file link N``)."""
    return describe_source(source)


def iter_paths(paths: Iterable[str | os.PathLike]) -> list[str]:
    return [str(p) for p in paths]


_ = LINK_BITS
