"""A companion-computer emulator: the peer reports each real vehicle's sensors would give (floor 4).

Real ArduPilot / PX4 vehicles send no SWARM_PEER_REPORT and know no landmarks. On a real swarm each vehicle's
companion computer (its own MAVLink component, MAV_COMP_ID_ONBOARD_COMPUTER = 191, on the vehicle's sysid) would
sense its neighbours and the landmarks and report them. :class:`Companion` emulates those computers for a whole
swarm of autopilots:

- it reads each vehicle's own HEARTBEAT, GLOBAL_POSITION_INT and HOME_POSITION (compid 1 only) from the autopilot
  links (ArduPilot TCP 5760+10i / SERIAL1 5762+10i, PX4 UDP 14540+i or its GCS link 14550, any
  :mod:`bridge.links` URL), asking for the streams it needs (MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE)
  until they come;
- converts the positions to the mission's NED frame (:func:`sim.sitl.geo.geodetic_to_ned` about ``origin``, else
  the first valid home heard);
- at ``report_rate_hz`` runs **the SITL's own sensing and attack code** on those positions --
  :meth:`sim.sitl.vehicle.Swarm.peer_reports` (batched relative positions, ``peer_noise_std_m``,
  ``sensing_range_m``, ``sim.attacks.apply_attack`` on the liars' perceptions, SWARM_PEER_REPORT chunking) through
  :meth:`~sim.sitl.vehicle.Swarm.peer_reports_at`, the swarm's state set to the vehicles' real positions (as
  :func:`bridge.replay._sense` does for recorded flights);
- and sends, on each vehicle's behalf (its sysid, ``compid``), its reports and a HEARTBEAT (MAV_TYPE_ONBOARD_
  CONTROLLER) to the ``to`` links (the gateway's companion link, ``udpin://...?companion``), or, with no ``to``
  link, back on the vehicle's autopilot link.

A vehicle whose own position is older than ``max_age_s`` (or never came, or came without a GPS fix) sends no
reports and is in nobody's reports: the companion never reports from data nobody vouches for
(``reports_withheld_stale`` counts the vehicle-ticks). Each report carries the ``time_boot_ms`` of the reporter's
own GLOBAL_POSITION_INT it was computed from (the autopilot's clock, so the gateway's extrapolation is exact);
vehicles on one clock (the SITL's: their positions carry identical stamps) are all stamped with the group's latest
stamp, positions moved there with their velocities, so a report tick is one stamp (as the SITL's own reports); a
vehicle with no new position since its last report
waits (``reports_withheld_no_new_position``).

:class:`Companion` is a plain class (``handle(msg, now)``, ``tick(now) -> [(dest, sysid, msg)]``) driven by
:class:`CompanionEdge` on live links, or by a test's clock.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.decode import GCS_SYSID, dialect
from bridge.identity import IdentityRegistry
from bridge.links import Link, LinkError, open_link, parse_url, tick_loop
from bridge.signing import SigningPolicy

__all__ = ["COMPANION_COMPID", "COMPANION_COUNTERS", "Companion", "CompanionConfig", "CompanionEdge"]

m = dialect()

COMPANION_COMPID = 191
"""MAV_COMP_ID_ONBOARD_COMPUTER: the component the companion speaks as."""

COMPANION_COUNTERS = ("heartbeats_heard", "positions", "positions_no_fix", "positions_absurd", "homes", "homes_invalid",
                      "telemetry_not_autopilot", "report_ticks", "reports_sent", "reports_withheld_stale",
                      "reports_withheld_no_new_position", "heartbeats_sent", "requests_sent", "tx_failed", "errors")
"""``reports_sent``: SWARM_PEER_REPORT messages sent (chunks, per destination link); ``reports_withheld_stale``:
vehicle-ticks with no fresh own position (no reports from or about it); the rest as named."""

_NOT_VEHICLES = frozenset((m.MAV_TYPE_GCS, m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_TYPE_GIMBAL, m.MAV_TYPE_ADSB, m.MAV_TYPE_CAMERA,
                           m.MAV_TYPE_ANTENNA_TRACKER))
"""HEARTBEAT types from compid 1 that are not a vehicle's autopilot (a GCS, another companion...)."""


def _num(name: str, v: Any, *, low: float = 0.0, strict: bool = True, inf_ok: bool = False) -> None:
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v) and (inf_ok or math.isfinite(v))
    if not ok or (v <= low if strict else v < low):
        raise ValueError(f"CompanionConfig.{name} must be a number {'>' if strict else '>='} {low:g}, got {v!r}")


@dataclass(frozen=True)
class CompanionConfig:
    """What the emulated companion computers sense and how they lie. Bad values raise ``ValueError`` naming the field."""

    report_rate_hz: float = 10.0
    """SWARM_PEER_REPORT cycles per second (each fresh vehicle reports every fresh vehicle and landmark it senses)."""
    peer_noise_std_m: float = 0.0
    """Std-dev of the Gaussian noise on each sensed relative position, metres per axis (the SITL's model)."""
    sensing_range_m: float = math.inf
    """Entities farther than this (metres) are not in a vehicle's reports."""
    world_scale_m: float = 10.0
    """Metres per scenario unit (the attack parameters' unit, as ``swarmguard sitl``)."""
    byzantine: tuple[int, ...] = ()
    """Sysids whose companions falsify their reports."""
    attack: Mapping[str, Any] = field(default_factory=lambda: {"model": "bias", "mu": 0.5, "sigma": 0.1})
    """``sim.attacks.attack_from_dict`` fields of the liars' attack (``malicious`` is set from ``byzantine``)."""
    seed: int = 0
    """Seed of the sensing generator (noise, attacks)."""
    landmarks_ned_m: tuple[tuple[float, float, float], ...] = ()
    """Landmarks in the mission's NED frame (metres from ``origin``); usually from a mission file."""
    origin: tuple[float, float, float] | None = None
    """The frame's origin (lat_deg, lon_deg, alt_amsl_m): the mission's home; None = the first valid home heard."""
    sysids: tuple[int, ...] | None = None
    """Vehicles to speak for (None = every vehicle whose autopilot is heard)."""
    max_age_s: float = 1.0
    """A vehicle's own position older than this (companion seconds) is stale: it sends and appears in no reports."""
    compid: int = COMPANION_COMPID
    """Component id the reports and heartbeats are sent with."""
    heartbeat_rate_hz: float = 1.0
    """The companion components' HEARTBEAT rate."""
    telemetry_rate_hz: float = 20.0
    """GLOBAL_POSITION_INT rate asked of each autopilot (MAV_CMD_SET_MESSAGE_INTERVAL)."""
    request_every_s: float = 3.0
    """Re-ask a vehicle for its position / home this often while they do not come."""

    def __post_init__(self) -> None:
        _num("report_rate_hz", self.report_rate_hz)
        if self.report_rate_hz > 100:
            raise ValueError(f"CompanionConfig.report_rate_hz must be <= 100, got {self.report_rate_hz!r}")
        _num("peer_noise_std_m", self.peer_noise_std_m, strict=False)
        _num("sensing_range_m", self.sensing_range_m, inf_ok=True)
        _num("world_scale_m", self.world_scale_m)
        _num("max_age_s", self.max_age_s)
        _num("heartbeat_rate_hz", self.heartbeat_rate_hz)
        _num("telemetry_rate_hz", self.telemetry_rate_hz)
        _num("request_every_s", self.request_every_s)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"CompanionConfig.seed must be an integer >= 0, got {self.seed!r}")
        if isinstance(self.compid, bool) or not isinstance(self.compid, int) or not 1 <= self.compid <= 255:
            raise ValueError(f"CompanionConfig.compid must be 1..255, got {self.compid!r}")
        for name in ("byzantine",) + (("sysids",) if self.sysids is not None else ()):
            ids = tuple(getattr(self, name))
            if not all(isinstance(s, int) and not isinstance(s, bool) and 1 <= s <= 254 for s in ids) or len(set(ids)) != len(ids):
                raise ValueError(f"CompanionConfig.{name} must be distinct sysids 1..254, got {ids!r}")
            object.__setattr__(self, name, ids)
        if self.sysids is not None and set(self.byzantine) - set(self.sysids):
            raise ValueError(f"CompanionConfig.byzantine {sorted(set(self.byzantine) - set(self.sysids))} not in sysids {list(self.sysids)}")
        if self.origin is not None:
            o = tuple(float(v) for v in self.origin)
            if len(o) != 3 or not all(math.isfinite(v) for v in o) or not (-90 <= o[0] <= 90 and -180 <= o[1] <= 180):
                raise ValueError(f"CompanionConfig.origin must be (lat_deg, lon_deg, alt_amsl_m), got {self.origin!r}")
            object.__setattr__(self, "origin", o)
        lms = np.asarray(self.landmarks_ned_m, dtype=np.float64).reshape(-1, 3) if len(self.landmarks_ned_m) else np.zeros((0, 3))
        if not np.isfinite(lms).all():
            raise ValueError("CompanionConfig.landmarks_ned_m must be finite (north, east, down) points")
        object.__setattr__(self, "landmarks_ned_m", tuple(tuple(float(v) for v in p) for p in lms))
        if not isinstance(self.attack, Mapping):
            raise ValueError(f"CompanionConfig.attack must be a mapping of sim.attacks fields, got {self.attack!r}")
        object.__setattr__(self, "attack", dict(self.attack))
        if self.byzantine:
            self._attack_for(len(self.byzantine), tuple(range(len(self.byzantine))))  # fails early on bad attack fields

    def _attack_for(self, n: int, liar_idx: tuple[int, ...]) -> Any:
        from sim.attacks import attack_from_dict

        try:
            return attack_from_dict({**self.attack, "malicious": liar_idx}, where="--attack")
        except (ValueError, TypeError) as exc:
            raise ValueError(str(exc)) from None


@dataclass
class _Track:
    """What the companion knows of one vehicle (all from its autopilot, compid 1)."""

    sysid: int
    link: Any = None
    hb_t: float = -math.inf
    autopilot: int | None = None
    pos_ned_m: tuple[float, float, float] | None = None
    pos_t: float = -math.inf
    pos_tb_ms: int = -1
    vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    reported_tb_ms: int = -1
    home_t: float = -math.inf
    asked_t: float = -math.inf
    hist: dict[int, tuple[tuple[float, float, float], float]] = field(default_factory=dict)
    """time_boot_ms -> (position NED m, arrival s) of its last ``_HIST`` positions (clock groups, snapshots)."""


_HIST = 32
"""Positions kept per vehicle for the clock-group snapshot."""
_SAME_CLOCK = 3
"""Vehicles whose recent positions share this many identical time_boot_ms values share one clock (the SITL)."""


class Companion:
    """The emulated companion computers of a swarm (see the module docstring).

    ``handle(msg, now, link=None)`` takes an autopilot's message (``now``: companion seconds); ``tick(now)`` returns
    what is due, ``[(dest, sysid, msg)]`` with ``dest`` ``"to"`` (the report links) or ``"autopilot"`` (the vehicle's
    own link: stream requests, and the reports when there are no report links), each to be sent as (``sysid``,
    ``cfg.compid``).
    """

    def __init__(self, cfg: CompanionConfig, *, reports_to_autopilot: bool = False) -> None:
        import torch

        self.cfg = cfg
        self.reports_to_autopilot = reports_to_autopilot
        self.tracks: dict[int, _Track] = {}
        self.origin: tuple[float, float, float] | None = cfg.origin
        self.origin_source = "config" if cfg.origin is not None else None
        self.counters = dict.fromkeys(COMPANION_COUNTERS, 0)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self._swarms: dict[tuple[int, ...], Any] = {}
        self._cycles = 0
        self._t0: float | None = None
        self._next_report = -math.inf
        self._next_hb = -math.inf
        self.last_reporters: tuple[int, ...] = ()
        """Sysids that reported in the last report tick."""
        self.stale: dict[int, int] = {}
        """Sysid -> report ticks withheld because its own position was stale."""

    # ---- telemetry ---------------------------------------------------------------
    def _track(self, sysid: int) -> _Track | None:
        if not isinstance(sysid, int) or not 1 <= sysid <= 254 or sysid == GCS_SYSID:
            return None
        if self.cfg.sysids is not None and sysid not in self.cfg.sysids:
            return None
        t = self.tracks.get(sysid)
        if t is None and len(self.tracks) < 254:
            t = self.tracks[sysid] = _Track(sysid)
        return t

    def handle(self, msg: Any, now: float, link: Any = None) -> None:
        """One message from an autopilot link; never raises on bad content (counted)."""
        try:
            self._handle(msg, now, link)
        except (AttributeError, TypeError, ValueError, OverflowError):
            self.counters["errors"] += 1

    def _handle(self, msg: Any, now: float, link: Any) -> None:
        mid = msg.get_msgId()
        if mid not in (m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, m.MAVLINK_MSG_ID_HOME_POSITION):
            return
        c = self.counters
        if msg.get_srcComponent() != 1:
            c["telemetry_not_autopilot"] += 1  # e.g. another companion: nobody vouches for its telemetry
            return
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            if msg.type in _NOT_VEHICLES:
                return
            t = self._track(msg.get_srcSystem())
            if t is None:
                return
            c["heartbeats_heard"] += 1
            t.hb_t, t.autopilot = now, msg.autopilot
            if link is not None:
                t.link = link
            return
        t = self.tracks.get(msg.get_srcSystem())
        if t is None or t.hb_t == -math.inf:
            return  # a vehicle is one once its autopilot's HEARTBEAT is heard
        if link is not None:
            t.link = link
        if mid == m.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon = msg.latitude * 1e-7, msg.longitude * 1e-7
            if (msg.latitude == 0 and msg.longitude == 0) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
                c["homes_invalid"] += 1
                return
            c["homes"] += 1
            t.home_t = now
            if self.origin is None:
                self.origin = (lat, lon, msg.altitude * 1e-3)
                self.origin_source = f"HOME_POSITION of sysid {t.sysid}"
            return
        lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
        if msg.lat == 0 and msg.lon == 0:
            c["positions_no_fix"] += 1  # ArduPilot before its GPS fix sends zeros
            return
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            c["positions_absurd"] += 1
            return
        if self.origin is None:
            return  # no frame yet (no home heard, no mission origin)
        from sim.sitl.geo import geodetic_to_ned

        ned = geodetic_to_ned(lat, lon, msg.alt * 1e-3, *self.origin)
        if not all(math.isfinite(v) for v in ned) or math.hypot(ned[0], ned[1]) > 50_000.0:
            c["positions_absurd"] += 1
            return
        c["positions"] += 1
        tb = int(msg.time_boot_ms)
        t.pos_ned_m, t.pos_t, t.pos_tb_ms = ned, now, tb
        t.vel_ned_m_s = (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)
        t.hist[tb] = (ned, now)
        if len(t.hist) > _HIST:
            del t.hist[next(iter(t.hist))]

    # ---- sensing -----------------------------------------------------------------
    def _swarm(self, sysids: tuple[int, ...]) -> Any:
        """The SITL's sensing for these vehicles (cached per set; one generator for all)."""
        sw = self._swarms.get(sysids)
        if sw is None:
            from sim.sitl import SitlConfig, Swarm

            cfg = self.cfg
            liar_idx = tuple(k for k, s in enumerate(sysids) if s in cfg.byzantine)
            attack = cfg._attack_for(len(sysids), liar_idx) if liar_idx else None
            scfg = SitlConfig(n_vehicles=len(sysids), landmarks_ned_m=cfg.landmarks_ned_m, byzantine=tuple(k + 1 for k in liar_idx),
                              attack=attack, peer_noise_std_m=cfg.peer_noise_std_m, sensing_range_m=cfg.sensing_range_m,
                              world_scale_m=cfg.world_scale_m, seed=cfg.seed, peer_report_rate_hz=cfg.report_rate_hz)
            sw = Swarm(scfg, generator=self.generator)
            if len(self._swarms) > 64:
                self._swarms.clear()
            self._swarms[sysids] = sw
        return sw

    def _snapshot(self, fresh: list[_Track], now: float) -> list[tuple[tuple[float, float, float], int]]:
        """Per fresh vehicle: the position to sense from and the time_boot_ms to stamp its report with.

        Vehicles on one clock (their recent positions share ``_SAME_CLOCK`` time_boot_ms values: the SITL's vehicles,
        whose streams need not be in phase) are all taken at the group's latest stamp, each position moved there
        with its own velocity (at most ``max_age_s``): one report tick carries one stamp, as the SITL's own reports
        do, and the gateway places it in one cycle. Any other vehicle (a real autopilot, its own clock): its latest
        position and stamp."""
        out: list[tuple[tuple[float, float, float], int]] = [(t.pos_ned_m, t.pos_tb_ms) for t in fresh]  # type: ignore[misc]
        n = len(fresh)
        parent = list(range(n))

        def root(a: int) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        keys = [set(t.hist) for t in fresh]
        for a in range(n):
            for b in range(a + 1, n):
                if root(a) != root(b) and len(keys[a] & keys[b]) >= _SAME_CLOCK:
                    parent[root(b)] = root(a)
        groups: dict[int, list[int]] = {}
        for a in range(n):
            groups.setdefault(root(a), []).append(a)
        for members in groups.values():
            if len(members) < 2:
                continue
            tb = max(fresh[a].pos_tb_ms for a in members)
            if any((tb - fresh[a].pos_tb_ms) * 1e-3 > self.cfg.max_age_s for a in members):
                continue
            for a in members:
                t = fresh[a]
                dt = (tb - t.pos_tb_ms) * 1e-3
                p, v = t.pos_ned_m, t.vel_ned_m_s
                out[a] = ((p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt), tb)  # type: ignore[index]
        return out

    def sense(self, now: float) -> list[tuple[int, Any]]:
        """One report tick: ``[(sysid, SWARM_PEER_REPORT)]`` of the vehicles with a fresh own position.

        The SITL's :meth:`~sim.sitl.vehicle.Swarm.peer_reports` at the vehicles' real positions; its vehicle
        indices become the sysids (reporters and vehicle entity ids), each report's ``time_boot_ms`` the reporter's
        own position's (:meth:`_snapshot`)."""
        import torch

        cfg, c = self.cfg, self.counters
        fresh: list[_Track] = []
        for s, t in sorted(self.tracks.items()):
            if t.pos_ned_m is None or now - t.pos_t > cfg.max_age_s:
                if t.hb_t > -math.inf:
                    c["reports_withheld_stale"] += 1
                    self.stale[s] = self.stale.get(s, 0) + 1
                continue
            fresh.append(t)
        self.last_reporters = ()
        if not fresh:
            return []
        snap = self._snapshot(fresh, now)
        sysids = tuple(t.sysid for t in fresh)
        sw = self._swarm(sysids)
        sw.report_cycles = self._cycles  # one attack schedule across the cached per-set swarms
        out = sw.peer_reports_at(torch.tensor([p for p, _ in snap], dtype=sw.dtype), now - (self._t0 if self._t0 is not None else now))
        self._cycles = sw.report_cycles
        new = {k for k, t in enumerate(fresh) if snap[k][1] != t.reported_tb_ms}
        c["reports_withheld_no_new_position"] += len(fresh) - len(new)
        res: list[tuple[int, Any]] = []
        for k, msg in out:
            if k not in new:
                continue
            msg.time_boot_ms = snap[k][1] & 0xFFFFFFFF
            if msg.entity_kind == m.SWARM_ENTITY_VEHICLE:
                msg.ids = [sysids[e - 1] if j < msg.count else 0 for j, e in enumerate(msg.ids)]
            res.append((fresh[k].sysid, msg))
        for k in new:
            fresh[k].reported_tb_ms = snap[k][1]
        self.last_reporters = tuple(sorted(fresh[k].sysid for k in new))
        return res

    # ---- the clock ---------------------------------------------------------------
    def tick(self, now: float) -> list[tuple[str, int, Any]]:
        """What is due at ``now``: stream requests, heartbeats, a report tick."""
        cfg, c = self.cfg, self.counters
        if self._t0 is None:
            self._t0 = now
        out: list[tuple[str, int, Any]] = []
        for s, t in sorted(self.tracks.items()):
            if t.hb_t == -math.inf or now - t.asked_t < cfg.request_every_s:
                continue
            want_pos = now - t.pos_t > cfg.max_age_s
            want_home = self.origin is None and t.home_t == -math.inf
            if want_pos or want_home:
                t.asked_t = now
                interval_us = 1e6 / cfg.telemetry_rate_hz
                out.append(("autopilot", s, m.MAVLink_command_long_message(s, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                                           m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, interval_us, 0, 0, 0, 0, 0)))
                out.append(("autopilot", s, m.MAVLink_command_long_message(s, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                                                           m.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)))
                c["requests_sent"] += 2
        if now >= self._next_hb:
            self._next_hb = max(self._next_hb + 1.0 / cfg.heartbeat_rate_hz, now) if self._next_hb > -math.inf else now + 1.0 / cfg.heartbeat_rate_hz
            for s, t in sorted(self.tracks.items()):
                if now - t.hb_t <= 3.0:  # speak for a vehicle only while its autopilot is heard
                    hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3)
                    out.append(("to", s, hb))
                    out.append(("autopilot", s, hb))
        if now >= self._next_report:
            iv = 1.0 / cfg.report_rate_hz
            self._next_report = self._next_report + iv if self._next_report + iv > now else now + iv
            c["report_ticks"] += 1
            dest = "autopilot" if self.reports_to_autopilot else "to"
            out.extend((dest, s, msg) for s, msg in self.sense(now))
        return out

    def summary(self) -> dict[str, Any]:
        """JSON-able: counters, the frame's origin, per vehicle what is known."""
        return {"counters": dict(self.counters), "origin": self.origin, "origin_source": self.origin_source,
                "byzantine": list(self.cfg.byzantine),
                "vehicles": {str(s): {"position_ned_m": None if t.pos_ned_m is None else [round(v, 3) for v in t.pos_ned_m],
                                      "stale_ticks": self.stale.get(s, 0), "autopilot": t.autopilot}
                             for s, t in sorted(self.tracks.items())}}


class CompanionEdge:
    """:class:`Companion` on live links: ``urls`` the autopilots, ``to`` where the reports go ([] = the autopilots).

    ``await edge.run(stop, duration_s=...)``; ``signing``: a keyed :class:`~bridge.signing.SigningPolicy` signs every
    packet sent (each link with its own link id) and verifies what the autopilots send.
    """

    def __init__(self, urls: Iterable[str], companion: Companion, *, to: Iterable[str] = (), signing: SigningPolicy | None = None,
                 tick_hz: float = 50.0, on_tick: Callable[[float], None] | None = None) -> None:
        self.urls, self.to_urls = list(urls), list(to)
        if not self.urls:
            raise LinkError("at least one autopilot link URL is needed")
        for u in self.urls + self.to_urls:
            if parse_url(u).kind == "tlog":
                raise LinkError(f"{u}: the companion needs live links (a .tlog is read-only)")
        self.companion = companion
        companion.reports_to_autopilot = not self.to_urls
        self.signing = signing if signing is not None else SigningPolicy()
        self.identity = IdentityRegistry(companion.cfg.sysids)
        """Who is speaking on the autopilot links (a sysid bound to its link, as the gateway does)."""
        self.tick_hz = float(tick_hz)
        self.on_tick = on_tick
        self.links: list[Link] = []
        self.to_links: list[Link] = []
        self._enc: dict[int, Any] = {}

    async def start(self) -> None:
        try:
            for k, u in enumerate(self.urls):
                self.links.append(await open_link(u, self._on_message, allowed_sysids=self.companion.cfg.sysids, signing=self.signing,
                                                  identity=self.identity, link_id=k % 256))
            for k, u in enumerate(self.to_urls):
                self.to_links.append(await open_link(u, None, signing=self.signing, link_id=(len(self.urls) + k) % 256))
        except LinkError:
            self.close()
            raise

    def _on_message(self, msg: Any, t_us: int, link: Link) -> None:
        self.companion.handle(msg, time.monotonic(), link)

    def _pack(self, sysid: int, msg: Any, link: Link) -> bytes:
        enc = self._enc.get(sysid)
        if enc is None:
            enc = self._enc[sysid] = m.MAVLink(None, srcSystem=sysid, srcComponent=self.companion.cfg.compid)
        data = bytes(msg.pack(enc))
        enc.seq = (enc.seq + 1) % 256
        if link.signer is not None:
            data = link.signer.sign(data, msg.crc_extra)
        return data

    def send(self, dest: str, sysid: int, msg: Any) -> int:
        """Send one message as (``sysid``, compid); returns on how many links it went."""
        c = self.companion.counters
        if dest == "to":
            links = self.to_links
        else:
            t = self.companion.tracks.get(sysid)
            links = [t.link] if t is not None and t.link is not None else []
        sent = 0
        for link in links:
            try:
                ok = link.send_bytes(self._pack(sysid, msg, link), sysid)
            except Exception:
                ok = False
            sent += bool(ok)
            if not ok:
                c["tx_failed"] += 1
        if msg.get_msgId() == m.MAVLINK_MSG_ID_SWARM_PEER_REPORT:
            c["reports_sent"] += sent
        elif msg.get_msgId() == m.MAVLINK_MSG_ID_HEARTBEAT:
            c["heartbeats_sent"] += sent
        return sent

    async def run(self, stop: asyncio.Event | None = None, *, duration_s: float | None = None) -> None:
        if not self.links:
            await self.start()
        def tick() -> None:
            now = time.monotonic()
            for dest, sysid, msg in self.companion.tick(now):
                self.send(dest, sysid, msg)
            if self.on_tick is not None:
                self.on_tick(now)

        try:
            await tick_loop(tick, 1.0 / self.tick_hz, stop, duration_s=duration_s, tick_first=True)
        finally:
            self.close()

    def close(self) -> None:
        for link in self.links + self.to_links:
            link.close()

    def counters(self) -> dict[str, int]:
        """The companion's counters plus the links' (summed) and the identity registry's (``identity_`` prefix)."""
        tot = dict(self.companion.counters)
        for link in self.links + self.to_links:
            for k, v in link.counters.items():
                tot[f"link_{k}"] = tot.get(f"link_{k}", 0) + v
        for k, v in self.identity.counters.items():
            tot[f"identity_{k}"] = v
        return tot
