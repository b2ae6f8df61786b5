"""The consensus gateway: fuse the swarm's SWARM_PEER_REPORTs into robust per-vehicle estimates.

:class:`Gateway` is a plain class driven by ``handle(msg, now) -> [CycleResult]``
(tests and :mod:`bridge.replay` drive it without sockets); :class:`Edge` is its
asyncio edge over :mod:`bridge.links`. ``now`` is the gateway clock in seconds
(the links' arrival time, the tlog timestamp), so a replay reproduces a live run.

What it does, message by message (docs/bridge.md and docs/reliability.md have the rules
and the figures):

- **membership**: a roster (``sysids``, from ``--sysids`` or a mission file) admits those
  sysids on their first vehicle HEARTBEAT and nothing else; without one an unknown sysid
  is admitted only after it behaves like a vehicle for ``admit_after_s`` (HEARTBEATs of a
  vehicle MAV_TYPE from compid 1, its own position, and, once the swarm reports vehicles,
  ``admit_witnesses`` admitted reporters that see it where it says it is, or that have
  mentioned it elsewhere for ``admit_after_s``: then it joins disputed), at most
  ``max_vehicles`` of them. Vehicles not heard for ``member_timeout_s``, reporters silent
  for ``active_age_s`` and landmarks nobody claims for ``entity_timeout_s`` leave;
- **swarm frame**: local NED metres from ``origin`` (config / mission file), else from the
  first *valid* home of an admitted vehicle: HOME_POSITION with a real lat/lon (its ``q``
  is ignored; ArduPilot sends NaN) or a GLOBAL_POSITION_INT after the GPS fix (GPS_RAW_INT
  ``fix_type >= 3`` where the vehicle sends it; never lat = lon = 0). Set once: the frame
  stays put when an autopilot moves its home. Own positions from GLOBAL_POSITION_INT, or
  LOCAL_POSITION_NED + that vehicle's HOME_POSITION when no GLOBAL_POSITION_INT is fresh;
  positions farther than ``max_own_distance_m`` from the origin are absurd and dropped;
- **reassembly**: SWARM_PEER_REPORT chunks per (sysid, kind, time_boot_ms), at most
  ``max_pending_reports`` in progress per (sysid, kind); malformed chunks (bad kind,
  ``n_chunks`` out of range, chunk index >= n_chunks, a count that does not fit) and
  chunks that contradict a report in progress are dropped and counted, never displacing it.
  A complete report's offsets become absolute claims: the reporter's own position,
  extrapolated to the report's ``time_boot_ms`` with its velocity, plus the offset; entries
  with a NaN/inf offset or one farther than ``max_claim_distance_m`` are dropped and counted;
- **cycles**: a cycle is one report tick. Each report's tick is placed with the reporter's
  clock (see :meth:`Gateway._relation`): reports with the same ``time_boot_ms`` are one
  tick; vehicles seen sharing one clock (the SITL, time-synchronised companions) are
  ordered by ``time_boot_ms``; other clocks are mapped to the gateway clock by a per-vehicle
  offset (minimum arrival - stamp) onto a grid of ticks one report period long, cut in the
  largest gap between the vehicles' report phases. A cycle is fused as soon as every
  expected reporter's report of that tick is in (expected: admitted vehicles that reported
  within ``active_age_s``, and newcomers once; the very first cycle waits for the whole
  roster), when a report of a later tick arrives, or ``cycle_timeout_s`` after its tick's
  end; ticks are never mixed; a vehicle that sends no peer reports holds nothing back;
- **fusion** (:meth:`Gateway._fuse_claims`, the one call to swap for compiled kernels):
  per entity the masked geometric median of the claims (the previous cycle's medians are
  passed as a warm start for the kernels), and each receiver's fused estimate with the
  defense (``make_defense(defense)``; the state update mixes in the receiver's own claim);
  a ``baseline`` (plain mean) on the same claims;
- **scores and the majority verdict**: reporters are scored with the residual (Lemma 1)
  CUSUM of ``agents.consensus.ResidualScorer`` against the median, state kept per sysid.
  A cycle has *no trustworthy majority* when more than half of its reporters would be
  suspects, or when the consensus contradicts vehicles' own telemetry (their
  GLOBAL_POSITION_INT about themselves) that another reporter confirms; then nobody is
  named and no score moves (``fly`` holds).

Everything numeric is float64; assembly in preallocated numpy arrays, fusion in torch on
``device`` (B = 1 swarm, R reporters, E entities, d = 3).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from bridge.identity import IdentityRegistry
from bridge.links import GCS_SYSID, Link, LinkError, dialect, now_us, open_link, tick_loop
from bridge.signing import SigningPolicy

__all__ = ["CycleResult", "Edge", "GATEWAY_COUNTERS", "Gateway", "GatewayConfig", "StreamRequester", "VehicleState",
           "config_from_dict", "entity_name", "gateway_config_from_dict", "report_latencies", "SUMMARY_SCHEMA"]

_m = dialect()
_PEER = _m.MAVLINK_MSG_ID_SWARM_PEER_REPORT
_GPI = _m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_LPN = _m.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_HOME = _m.MAVLINK_MSG_ID_HOME_POSITION
_HB = _m.MAVLINK_MSG_ID_HEARTBEAT
_GPS = _m.MAVLINK_MSG_ID_GPS_RAW_INT
_VEH = _m.SWARM_ENTITY_VEHICLE
_LM = _m.SWARM_ENTITY_LANDMARK
_PER_CHUNK = 16
_PEER_WIRE = np.dtype([("time_boot_ms", "<u4"), ("north_m", "<f4", (_PER_CHUNK,)), ("east_m", "<f4", (_PER_CHUNK,)),
                       ("down_m", "<f4", (_PER_CHUNK,)), ("ids", "<u2", (_PER_CHUNK,)), ("entity_kind", "u1"), ("chunk", "u1"),
                       ("n_chunks", "u1"), ("count", "u1")])
"""SWARM_PEER_REPORT's MAVLink 2 payload in wire order (MAVLink 2 drops trailing zero bytes: pad to ``itemsize``)."""


_PEER_WIRE_PREFIXED = np.dtype([("head", "V4"), *[(n, _PEER_WIRE.fields[n][0]) for n in _PEER_WIRE.names]])
"""A decoded chunk's ``_payload`` as kept (compid and the 3 msgid bytes, then the wire payload, padded)."""
_PEER_UNPACK = _m.MAVLink_swarm_peer_report_message.unpacker.unpack
_PEER_UNPACK_FROM = _m.MAVLink_swarm_peer_report_message.unpacker.unpack_from
_PEER_FULL = _PEER_WIRE.itemsize + 4
_PEER_PAD = bytes(_PEER_WIRE.itemsize)


def _wire_payload(msg: Any, count: int) -> Any:
    """What :meth:`Gateway._on_peer` keeps of one SWARM_PEER_REPORT chunk: its wire payload (pymavlink's decode and
    the decoder's fast path keep it in ``_payload``, a bytearray that starts with the header's compid and msgid) when
    the message's count, ids and offsets are still exactly that payload's unpack (NaN never compares equal: such a
    chunk is read from its fields), else ``(count, ids, north_m, east_m, down_m)`` as the fields give them."""
    pl = getattr(msg, "_payload", None)
    ids, n, e, d = msg.ids, msg.north_m, msg.east_m, msg.down_m
    if type(pl) is bytearray and 4 <= len(pl) <= _PEER_FULL:
        try:
            # (a full-length payload, the usual case: unpacked in place; else padded as the wire's truncation left it)
            t = _PEER_UNPACK_FROM(pl, 4) if len(pl) == _PEER_FULL else _PEER_UNPACK(bytes(pl[4:]) + _PEER_PAD[len(pl) - 4:])
            if (t[68] == count and len(n) == len(e) == len(d) == len(ids) == _PER_CHUNK
                    and t[1:65] == (*n, *e, *d, *ids)):
                return pl
        except TypeError:  # fields that are not sequences: as given (the tick's conversion decides)
            pass
    return (count, ids, n, e, d)


def _payload_array(chunks: list[bytearray]) -> np.ndarray:
    """Decoded chunks' ``_payload`` bytes (:func:`_wire_payload`) -> one :data:`_PEER_WIRE_PREFIXED` structured array
    (nc,), each padded to full length; over a writable buffer (the array type the compiled flush was compiled for)."""
    size = _PEER_WIRE.itemsize + 4
    return np.frombuffer(bytearray().join(ch if len(ch) == size else ch + _PEER_PAD[: size - len(ch)] for ch in chunks),
                         dtype=_PEER_WIRE_PREFIXED)


def _peer_fields(payload: bytearray) -> tuple:
    """``(count, ids, north_m, east_m, down_m)`` (lists, as the message's fields) of a decoded SWARM_PEER_REPORT's
    ``_payload`` (pymavlink's: compid and the 3 msgid bytes, then the payload as sent)."""
    a = np.frombuffer(bytes(payload[4:]) + bytes(_PEER_WIRE.itemsize + 4 - len(payload)), dtype=_PEER_WIRE)[0]
    return int(a["count"]), a["ids"].tolist(), a["north_m"].tolist(), a["east_m"].tolist(), a["down_m"].tolist()
_EARTH_RADIUS_M = 6378137.0
_TEL_COLS = 8
SUMMARY_SCHEMA = "swarmguard.summary/1"
"""``schema`` value of :meth:`Gateway.summary` (docs/bridge.md documents the fields)."""


def _vehicle_types() -> frozenset[int]:
    """MAV_TYPE values of things that fly, drive or swim (not GCS, gimbals, cameras, ADS-B, ...)."""
    names = ("FIXED_WING", "QUADROTOR", "COAXIAL", "HELICOPTER", "AIRSHIP", "FREE_BALLOON", "ROCKET", "GROUND_ROVER",
             "SURFACE_BOAT", "SUBMARINE", "HEXAROTOR", "OCTOROTOR", "TRICOPTER", "FLAPPING_WING", "KITE",
             "VTOL_TAILSITTER_DUOROTOR", "VTOL_TAILSITTER_QUADROTOR", "VTOL_TILTROTOR", "VTOL_FIXEDROTOR",
             "VTOL_TAILSITTER", "VTOL_TILTWING", "PARAFOIL", "DODECAROTOR", "DECAROTOR", "GENERIC_MULTIROTOR")
    return frozenset(getattr(_m, f"MAV_TYPE_{n}") for n in names if hasattr(_m, f"MAV_TYPE_{n}"))


VEHICLE_MAV_TYPES = _vehicle_types()
"""HEARTBEAT ``type`` values that count as a vehicle for admission."""

GATEWAY_COUNTERS = (
    "messages",
    "messages_bad",
    "messages_not_in_roster",
    "telemetry_not_autopilot",
    "heartbeats",
    "heartbeats_not_vehicle",
    "vehicles_admitted",
    "vehicles_left",
    "vehicles_over_cap",
    "vehicles_admitted_disputed",
    "positions",
    "positions_no_fix",
    "positions_absurd",
    "positions_bad_time",
    "positions_no_origin",
    "homes",
    "homes_invalid",
    "fields_nan",
    "fields_absurd",
    "report_chunks",
    "chunks_not_admitted",
    "chunks_bad",
    "chunks_mismatch",
    "chunks_duplicate",
    "chunks_bad_time",
    "chunks_no_slot",
    "reports_complete",
    "reports_incomplete",
    "reports_duplicate",
    "reports_no_own_position",
    "reports_bad_time",
    "reports_late",
    "claims",
    "claims_nan",
    "claims_too_far",
    "claims_unknown_entity",
    "landmarks_added",
    "landmarks_removed",
    "cycles",
    "cycles_by_timeout",
    "cycles_untrusted",
    "cycles_ambiguous",
    "clock_resets",
    "relayouts",
    "defense_dropped",
)
"""The gateway's counters (``Gateway.counters``); docs/reliability.md says what each counts."""


def _pos_num(name: str, v: Any, low: float | None = 0.0, strict: bool = True) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"GatewayConfig.{name} must be a finite number, got {v!r}")
    if low is not None and (v < low or (strict and v == low)):
        raise ValueError(f"GatewayConfig.{name} must be {'>' if strict else '>='} {low}, got {v!r}")
    return float(v)


def _int_in(name: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"GatewayConfig.{name} must be an int in {lo}..{hi}, got {v!r}")
    return v


@dataclass(frozen=True)
class GatewayConfig:
    """Settings of the consensus gateway. Bad values raise ``ValueError`` naming the field."""

    defense: str = "geomed_su"
    """Fusion: a name for ``agents.consensus.make_defense`` (geomed, geomed_su, geomed_su_excl, mean, krum, ...)."""
    defense_params: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments for ``make_defense`` (e.g. ``{"beta": 1}`` for geomed_su)."""
    baseline: str | None = "mean"
    """A second fusion computed from the same reports for comparison (None = off)."""
    max_report_age_s: float = 0.5
    """A report (or own position) older than this (gateway clock, s) is not used; pending chunks expire after it."""
    cycle_timeout_s: float = 0.05
    """Fuse a cycle at most this long after its tick's end (or after it opened), even if expected reporters are missing."""
    active_age_s: float = 2.0
    """A vehicle that delivered a report within this many seconds is waited for (a newcomer: in one cycle)."""
    report_period_s: float = 0.1
    """Report period assumed until the vehicles' own are measured (s; the first tick grid of unsynchronised clocks)."""
    sysids: tuple[int, ...] | None = None
    """The roster: only these vehicle sysids are admitted (on their first vehicle HEARTBEAT). None = admission by behaviour."""
    landmark_ids: tuple[int, ...] | None = None
    """Landmark ids of the mission (e.g. from a mission file); claims of other ids are dropped. None = any id < max_landmarks."""
    max_landmarks: int = 256
    """Landmark ids >= this in a report are dropped and counted (and at most this many landmarks are tracked)."""
    landmark_quorum: float = 0.5
    """Without ``landmark_ids``, a landmark id is fused once more than this fraction of a cycle's reporters claimed it."""
    origin: tuple[float, float, float] | None = None
    """Swarm-frame origin (lat_deg, lon_deg, alt_amsl_m); None = the first valid home of an admitted vehicle."""
    max_claim_distance_m: float = 3000.0
    """Claims (offsets) farther than this from their reporter are dropped and counted."""
    max_own_distance_m: float = 20000.0
    """Own positions farther than this from the swarm-frame origin are absurd: dropped and counted."""
    max_vehicles: int = 32
    """Without a roster, at most this many vehicles are admitted."""
    admit_after_s: float = 3.0
    """Without a roster, an unknown sysid must behave like a vehicle this long before it is admitted."""
    admit_witnesses: int = 1
    """Without a roster, once admitted vehicles report other vehicles, a newcomer needs this many of them to see it
    within ``telemetry_tolerance_m`` of where it says it is (0 = off)."""
    member_timeout_s: float = 5.0
    """A vehicle not heard for this long leaves the layout (a roster vehicle comes back on its next HEARTBEAT)."""
    entity_timeout_s: float = 5.0
    """A landmark not claimed for this long leaves the layout."""
    max_pending_reports: int = 4
    """Reports in reassembly per (vehicle, entity kind); chunks of a further one are dropped and counted."""
    telemetry_tolerance_m: float = 5.0
    """Majority verdict: a claim about a vehicle (or the consensus) farther than this from the vehicle's own telemetry
    contradicts it."""
    majority_check: bool = True
    """Compute the majority verdict (off: every cycle is trusted)."""
    residual_noise_m: float = 0.0
    """Std-dev (m) of honest reporters' sensing noise, for the residual threshold."""
    residual_r_min_m: float = 0.5
    """Floor on the residual radius (m): telemetry quantisation and timing jitter."""
    residual_alarm: float = 6.9
    """CUSUM level (nats) above which a reporter is named a suspect."""
    device: str = "cpu"
    """Torch device of the fusion."""
    kernels: bool = True
    """On the CPU, fuse and score each cycle with the compiled kernels (``agents.consensus.kernels``, numba; compiled
    or loaded from numba's cache when the gateway starts) where they apply: the median, ``geomed`` / ``geomed_su``
    (fixed beta), the ``mean`` baseline, the verdict's flags and the residual scores; other defenses and baselines
    run on torch. False (or numba missing, or another device): everything on torch. Both give the same numbers
    (<= 1e-6 m, tested)."""

    def __post_init__(self) -> None:
        from agents.consensus import DEFENSES

        for name in ("defense", "baseline"):
            v = getattr(self, name)
            if v is None and name == "baseline":
                continue
            if not isinstance(v, str) or (v not in DEFENSES and v != "none"):
                raise ValueError(f"GatewayConfig.{name} must be one of {sorted(DEFENSES)}, got {v!r}")
        if not isinstance(self.defense_params, Mapping):
            raise ValueError(f"GatewayConfig.defense_params must be a mapping, got {type(self.defense_params).__name__}")
        object.__setattr__(self, "defense_params", dict(self.defense_params))
        for name in ("max_report_age_s", "cycle_timeout_s", "active_age_s", "report_period_s", "max_claim_distance_m",
                     "max_own_distance_m", "member_timeout_s", "entity_timeout_s", "telemetry_tolerance_m", "residual_r_min_m",
                     "residual_alarm"):
            _pos_num(name, getattr(self, name))
        _pos_num("admit_after_s", self.admit_after_s, strict=False)
        _pos_num("residual_noise_m", self.residual_noise_m, strict=False)
        q = _pos_num("landmark_quorum", self.landmark_quorum, strict=False)
        if q >= 1.0:
            raise ValueError(f"GatewayConfig.landmark_quorum must be in [0, 1), got {self.landmark_quorum!r}")
        if self.sysids is not None:
            ids = tuple(self.sysids)
            if not ids or not all(isinstance(s, int) and not isinstance(s, bool) and 1 <= s <= 254 for s in ids):
                raise ValueError(f"GatewayConfig.sysids must be sysids in 1..254, got {self.sysids!r}")
            object.__setattr__(self, "sysids", tuple(sorted(set(ids))))
        _int_in("max_landmarks", self.max_landmarks, 0, 65535)
        if self.landmark_ids is not None:
            ids = tuple(self.landmark_ids)
            if not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= 65535 for s in ids):
                raise ValueError(f"GatewayConfig.landmark_ids must be ids in 0..65535, got {self.landmark_ids!r}")
            object.__setattr__(self, "landmark_ids", tuple(sorted(set(ids))))
        _int_in("max_vehicles", self.max_vehicles, 1, 254)
        _int_in("admit_witnesses", self.admit_witnesses, 0, 254)
        _int_in("max_pending_reports", self.max_pending_reports, 1, 64)
        if not isinstance(self.majority_check, bool):
            raise ValueError(f"GatewayConfig.majority_check must be a bool, got {self.majority_check!r}")
        if not isinstance(self.kernels, bool):
            raise ValueError(f"GatewayConfig.kernels must be a bool, got {self.kernels!r}")
        if self.origin is not None:
            o = tuple(self.origin)
            if len(o) != 3:
                raise ValueError(f"GatewayConfig.origin must be (lat_deg, lon_deg, alt_amsl_m), got {self.origin!r}")
            lat, lon, alt = (_pos_num("origin", v, low=None) for v in o)
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                raise ValueError(f"GatewayConfig.origin: latitude/longitude out of range: {self.origin!r}")
            object.__setattr__(self, "origin", (lat, lon, alt))
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError):
            raise ValueError(f"GatewayConfig.device is not a torch device: {self.device!r}") from None


def config_from_dict(cls: type, data: Mapping[str, Any], where: str) -> Any:
    """Build the frozen config dataclass ``cls`` from a mapping; unknown keys raise ``ValueError`` naming them."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{where} must be a table/mapping, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(data) - names)
    if bad:
        raise ValueError(f"{where}.{bad[0]}: unknown field (known: {', '.join(sorted(names))})")
    d = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
    return cls(**d)


def gateway_config_from_dict(data: Mapping[str, Any], where: str = "gateway") -> GatewayConfig:
    """A :class:`GatewayConfig` from a mapping; unknown keys raise ``ValueError`` naming them."""
    return config_from_dict(GatewayConfig, data, where)


def entity_name(key: tuple[int, int]) -> str:
    """``(0, 3)`` -> ``"veh3"``, ``(1, 0)`` -> ``"lm0"``."""
    return f"veh{key[1]}" if key[0] == _VEH else f"lm{key[1]}"


# ==== per-vehicle state ====================================================================


class _Pending:
    """One report in reassembly: (kind, time_boot_ms), its chunk mask and each chunk's entries as sent (converted to
    arrays once per cycle, with every other report of the tick: :meth:`Gateway._flush_claims`)."""

    __slots__ = ("tb", "n", "got", "first_t", "chunks")

    def __init__(self, tb: int, n: int, now: float) -> None:
        self.tb, self.n, self.got, self.first_t = tb, n, 0, now
        self.chunks: list[Any] = [None] * n


class VehicleState:
    """What the gateway knows of one sysid (swarm frame, NED metres; times on the gateway clock, s)."""

    __slots__ = ("sysid", "state", "admitted", "admitted_t", "first_heard", "last_heard", "rx", "mean_dt_s",
                 "mav_type", "autopilot", "base_mode", "custom_mode", "hb_count", "first_hb_t",
                 "geo", "geo_t", "fix_type", "pos_ned_m", "vel_ned_m_s", "pos_boot_ms", "pos_t", "gpi_t", "positions",
                 "home_geo", "home_local", "home_t", "clock_off", "clock_t", "clock_votes", "clock_vote_s", "clock_group",
                 "report_period_s", "report_dtb_ms", "last_report_T", "last_report_tb", "last_report_t", "reports", "kinds_expect",
                 "last_done", "last_fused_tb", "pending", "witnesses", "mentioned_t")

    def __init__(self, sysid: int, now: float = -math.inf, period_s: float = 0.1) -> None:
        self.sysid = sysid
        self.state = "heard"
        """heard (no vehicle HEARTBEAT yet) | candidate | admitted | refused (over the cap) | left (timed out)."""
        self.admitted = False
        self.admitted_t = -math.inf
        self.first_heard = now
        self.last_heard = now
        self.rx = 0
        """Messages handled from this sysid."""
        self.mean_dt_s = math.inf
        """EMA of the time between its messages (rate = 1 / this)."""
        self.mav_type: int | None = None
        self.autopilot: int | None = None
        self.base_mode = 0
        self.custom_mode = 0
        self.hb_count = 0
        self.first_hb_t: float | None = None
        self.geo: tuple[float, float, float] | None = None
        """Last valid (lat_deg, lon_deg, alt_amsl_m) from GLOBAL_POSITION_INT."""
        self.geo_t = -math.inf
        self.fix_type: int | None = None
        """GPS_RAW_INT fix_type (None = never sent)."""
        self.pos_ned_m: np.ndarray | None = None
        """(3,) last own position in the swarm frame."""
        self.vel_ned_m_s = np.zeros(3)
        """(3,) last own velocity."""
        self.pos_boot_ms = 0
        """time_boot_ms of the last own position."""
        self.pos_t = -math.inf
        """Gateway clock of the last own position."""
        self.gpi_t = -math.inf
        """Gateway clock of the last GLOBAL_POSITION_INT used."""
        self.positions = 0
        self.home_geo: tuple[float, float, float] | None = None
        """(lat, lon, alt AMSL) of its HOME_POSITION."""
        self.home_local: tuple[float, float, float] | None = None
        """HOME_POSITION x, y, z (home in its local frame; None when NaN)."""
        self.home_t = -math.inf
        self.clock_off: float | None = None
        """Gateway clock minus its time_boot_ms (s): the minimum seen, creeping up slowly."""
        self.clock_t = -math.inf
        self.clock_votes = 0
        self.clock_vote_s = 0.0
        self.clock_group: int | None = None
        """Vehicles seen stamping reports with one clock share a group (the sysid that anchored it)."""
        self.report_period_s = period_s
        """Measured report period (gateway clock, EMA)."""
        self.report_dtb_ms = period_s * 1e3
        """Measured report period on its own clock (time_boot_ms steps, EMA)."""
        self.last_report_T = -math.inf
        self.last_report_tb = -1
        self.last_report_t = -math.inf
        """Gateway clock of its last complete report (activity)."""
        self.reports = 0
        self.kinds_expect = 0b11
        """Entity kinds (bit 0 vehicles, bit 1 landmarks) its report of a tick is expected to hold."""
        self.last_done: dict[int, int] = {}
        self.last_fused_tb = -1
        self.pending: dict[int, list[_Pending]] = {_VEH: [], _LM: []}
        self.witnesses: set[int] = set()
        """Admitted reporters that saw it where it says it is (admission without a roster)."""
        self.mentioned_t: float | None = None
        """When an admitted reporter first mentioned it as a candidate, wherever it placed it (admission without a roster)."""

    @property
    def rate_hz(self) -> float:
        """Its message rate (EMA)."""
        return 0.0 if not self.mean_dt_s > 0 or math.isinf(self.mean_dt_s) else 1.0 / self.mean_dt_s


class _Contrib:
    __slots__ = ("tb", "kinds", "done", "t")

    def __init__(self, tb: int, t: float) -> None:
        self.tb, self.kinds, self.done, self.t = tb, 0, False, t


class _Anchor:
    __slots__ = ("sysid", "tb", "T", "group")

    def __init__(self, sysid: int, tb: int, T: float, group: int | None) -> None:
        self.sysid, self.tb, self.T, self.group = sysid, tb, T, group


class _Cycle:
    """The open cycle: its anchor (first report), contributors, expected reporters, deadline."""

    __slots__ = ("anchor", "k", "contrib", "expected", "n_done", "deadline", "opened_t", "meta", "chunks", "chunk_rep", "wire")

    def __init__(self, anchor: _Anchor, k: int, expected: set[int], opened_t: float, deadline: float) -> None:
        self.anchor = anchor
        self.k = k
        # every report placed in this tick, assembled as it completes (flushed into the layout at the fusion):
        self.meta: list[tuple[int, int, float, float, float]] = []
        """(sysid, kind, own north, east, down at the report's time) per report."""
        self.chunks: list[Any] = []
        """Every report's chunks in order (:func:`_wire_payload`'s), ``chunk_rep`` the report of each."""
        self.chunk_rep: list[int] = []
        self.wire = True
        """All chunks are wire payloads (the compiled flush can take the tick)."""
        self.contrib: dict[int, _Contrib] = {}
        self.expected = expected
        self.n_done = 0
        self.opened_t = opened_t
        self.deadline = deadline


@dataclass
class CycleResult:
    """One fused report cycle (tick). R reporters (= receivers), E entities, NED metres in the swarm frame."""

    t: float
    """Gateway clock (s) of the fusion."""
    time_boot_ms: int
    """The tick's time_boot_ms (its first report's; every report of a shared-clock tick carries it)."""
    sysids: tuple[int, ...]
    """(R,) reporter/receiver sysids, ascending: the expected reporters and every one that contributed."""
    entities: tuple[tuple[int, int], ...]
    """(E,) entity keys ``(kind, id)``: admitted vehicles (kind 0, sysid) then fused landmarks (kind 1, id)."""
    reports: np.ndarray
    """(R, E, 3) absolute claims of this tick (NaN = not reported)."""
    fused: np.ndarray
    """(R, E, 3) each receiver's fused estimate (defense)."""
    baseline: np.ndarray | None
    """(R, E, 3) the baseline fusion of the same reports, or None."""
    reference: np.ndarray
    """(E, 3) geometric median of the valid claims (the residual reference)."""
    suspects: np.ndarray
    """(R,) bool, reporters whose residual CUSUM is above the alarm (all False without a trustworthy majority)."""
    scores: np.ndarray
    """(R,) residual CUSUM (nats)."""
    flags: np.ndarray
    """(R,) entities flagged in this cycle per reporter."""
    mask: np.ndarray
    """(R,) bool, reporters whose report of this tick is in."""
    own_pos: np.ndarray
    """(R, 3) each vehicle's own position (telemetry; NaN = none)."""
    own_vel: np.ndarray
    """(R, 3) each vehicle's own velocity (telemetry)."""
    trusted: bool = True
    """The majority verdict: False = no trustworthy majority (nobody named; ``fly`` holds)."""
    verdict: str = "ok"
    """Why: ``ok``, or the reason there is no trustworthy majority (or an ambiguity note)."""
    disputed: tuple[int, ...] = ()
    """Vehicles whose own telemetry the consensus contradicts."""
    report_t: np.ndarray | None = None
    """(R,) gateway clock at which each reporter's report of this tick was complete (NaN = none)."""
    compute_s: float = 0.0
    """Wall seconds the fusion and scoring of this cycle took (perf_counter)."""
    tick: int = 0
    """Index of this cycle (0, 1, ...)."""

    def entity_index(self) -> dict[tuple[int, int], int]:
        return {k: i for i, k in enumerate(self.entities)}


def report_latencies(cycle: CycleResult) -> np.ndarray:
    """Seconds from each included report's arrival to its fused estimate: ``t - report_t + compute_s`` over ``mask``."""
    if cycle.report_t is None:
        return np.zeros(0)
    return (cycle.t - cycle.report_t[cycle.mask]) + cycle.compute_s


# ==== the gateway =========================================================================


_CLOCK_JUMP_S = 3.0
"""A time_boot_ms more than this off its vehicle's clock is believed only when 3 messages in a row agree (a reboot);
a few seconds, so that a SITL at a speedup, whose clock leaps ahead after the machine stalls, stays believed."""
_CLOCK_CREEP = 0.5
"""How fast (s per s) a vehicle's clock offset may grow (delay changes, a clock slower than the gateway's); it drops
at once (the offset is a minimum: the least-delayed message)."""


class Gateway:
    """The socket-free consensus gateway (see module docstring).

    ``handle(msg, now)`` -> list of :class:`CycleResult` fused at this message
    (usually empty); ``poll(now)`` fuses an overdue cycle without a message.
    Attributes: ``vehicles`` (sysid -> :class:`VehicleState`), ``last`` (the
    latest CycleResult), ``counters``, ``origin`` (+ ``origin_source``),
    ``members()``, ``landmarks()``; :meth:`summary` for ``--summary-json``.
    """

    def __init__(self, cfg: GatewayConfig | None = None) -> None:
        from agents.consensus import ResidualConfig, ResidualScorer, make_defense

        self.cfg = cfg or GatewayConfig()
        c = self.cfg
        self.device = torch.device(c.device)
        self.defense = make_defense(c.defense, **c.defense_params)
        self.baseline = make_defense(c.baseline) if c.baseline not in (None, "none") else None
        self.scorer = ResidualScorer(ResidualConfig(sensor_noise=c.residual_noise_m, r_min=c.residual_r_min_m, alarm=c.residual_alarm))
        self._thr = float(self.scorer.cfg.threshold(3))
        self._max_claim2 = c.max_claim_distance_m ** 2
        self.allowed = None if c.sysids is None else frozenset(c.sysids)
        self._lm_allowed = None if c.landmark_ids is None else frozenset(c.landmark_ids)
        self.origin: tuple[float, float, float] | None = c.origin
        self.origin_source: str | None = "config" if c.origin is not None else None
        self._set_geo_ref()
        self.vehicles: dict[int, VehicleState] = {}
        self.mentioned: set[int] = set()
        """Vehicle sysids that reporters' peer reports mention but this gateway never heard itself (see :meth:`unheard`)."""
        self._vs: list[VehicleState | None] = [None] * 256
        self.counters = dict.fromkeys(GATEWAY_COUNTERS, 0)
        self.last: CycleResult | None = None
        self.last_trusted_t = -math.inf
        self.untrusted_since: float | None = None
        self._n_admitted = 0
        self._last_veh_report_t = -math.inf
        self._next_maint = -math.inf
        self._tick = 0
        self._t0: float | None = None
        self._cyc: _Cycle | None = None
        self._last_anchor: _Anchor | None = None
        self._last_contrib: set[int] = set()
        self._prev_open_t = -math.inf
        self._last_T = -math.inf
        self._grid_P = self.cfg.report_period_s
        self._grid_C: float | None = None
        self._max_chunks = -(-max(254, c.max_landmarks, max(c.landmark_ids or (0,)) + 1) // _PER_CHUNK)
        # layout: admitted vehicles (sorted; they are the rows too) and tracked landmarks (sorted)
        self._veh: list[int] = []
        self._veh_idx = np.zeros(0, dtype=np.int64)  # the same, as an index array
        self._lms: list[int] = []
        self._veh_col = np.full(256, -1, dtype=np.int64)
        self._lm_col = np.full(65536, -1, dtype=np.int64)
        self._claims = np.zeros((0, 0, 3))
        self._valid = np.zeros((0, 0), dtype=bool)
        self._far = np.zeros((0, 0), dtype=bool)
        self._warm = np.zeros((0, 3))
        self._lm_est = np.zeros(0, dtype=bool)
        self._lm_seen_t = np.zeros(0)
        # residual-score state per sysid (rows 0..255) and layout column
        # own telemetry per sysid (what VehicleState's pos_ned_m / vel_ned_m_s view): north, east, down (NaN = none
        # yet), vn, ve, vd, its time_boot_ms in s, the gateway clock it arrived at; and each sysid's clock offset
        self._tel_tab = np.full((256, _TEL_COLS), np.nan)
        self._tel_tab[:, 3:6] = 0.0
        self._tel_tab[:, 7] = -math.inf
        self._clk = np.full(256, np.nan)
        self._s_llr = np.zeros(256, dtype=np.float32)
        self._s_flags = np.zeros(256, dtype=np.int64)
        self._s_checks = np.zeros(256, dtype=np.int64)
        self._s_steps = np.zeros(256, dtype=np.int64)
        self._s_llre = np.zeros((256, 0), dtype=np.float32)
        self._s_rsum = np.zeros((256, 0, 3), dtype=np.float64)
        self._s_rcnt = np.zeros((256, 0), dtype=np.float64)
        self._aranges: dict[int, np.ndarray] = {}
        self._kfu_kind: int | None = None
        self._layout_v = 0  # bumped by every relayout (the cycle's entity tuple is rebuilt only then)
        self._entities_key: tuple | None = None
        self._cols_key: tuple | None = None
        self._cols: tuple[np.ndarray, np.ndarray] = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
        self._entities: tuple = ()
        if self.allowed is not None:  # the roster's vehicles are entities from the start (rows once admitted)
            self._relayout(sorted(self.allowed), [])
        self._dispatch = {_HB: self._on_heartbeat, _GPI: self._on_gpi, _LPN: self._on_lpn, _HOME: self._on_home,
                          _GPS: self._on_gps, _PEER: self._on_peer}
        self._lanes = np.arange(_PER_CHUNK)
        self._flush_counts = np.zeros(3, dtype=np.int64)
        self._kern = self._start_kernels()
        from agents.consensus import AggregatorDefense

        self._kern_base = isinstance(self.baseline, AggregatorDefense) and self.baseline.name == "mean"

    # ---- helpers --------------------------------------------------------------------
    def _start_kernels(self) -> Any:
        """The compiled kernels module when this gateway uses it (compiled or loaded from numba's cache now, with a
        note on stderr when that is a first compile), else None (the torch path)."""
        if not self.cfg.kernels or self.device.type != "cpu":
            return None
        from agents.consensus import kernels

        if not kernels.available():
            return None
        only = kernels.GATEWAY_KERNELS
        if not kernels.compiled(only) and kernels.needs_compile(only):
            print("swarmguard: compiling fusion kernels... (numba; once after an install or an update, then cached)",
                  file=sys.stderr, flush=True)
        kernels.compile_kernels(only)
        return kernels

    def _arange(self, n: int) -> np.ndarray:
        a = self._aranges.get(n)
        if a is None:
            a = self._aranges[n] = np.arange(n, dtype=np.int64)
        return a

    def _own(self, rows_sys: list[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((R, 3) own positions (NaN = none), (R, 3) own velocities) of the vehicles ``rows_sys`` (sysids)."""
        t = self._tel_tab[rows_sys]
        return t[:, 0:3], t[:, 3:6]

    def _set_geo_ref(self) -> None:
        o = self.origin
        if o is None:
            self._lat0 = self._lon0 = self._alt0 = self._k_n = self._k_e = 0.0
            return
        self._lat0, self._lon0, self._alt0 = o
        self._k_n = math.pi / 180.0 * _EARTH_RADIUS_M
        self._k_e = self._k_n * math.cos(math.radians(o[0]))

    def _to_ned(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """The swarm frame (flat earth about the origin, as ``sim.sitl.geo.geodetic_to_ned``)."""
        return (lat - self._lat0) * self._k_n, (lon - self._lon0) * self._k_e, self._alt0 - alt

    def _set_origin(self, geo: tuple[float, float, float], source: str) -> None:
        self.origin, self.origin_source = geo, source
        self._set_geo_ref()

    @staticmethod
    def _geo_ok(lat_e7: int, lon_e7: int) -> bool:
        return not (lat_e7 == 0 and lon_e7 == 0) and -900000000 <= lat_e7 <= 900000000 and -1800000000 <= lon_e7 <= 1800000000

    def _new_vehicle(self, sysid: Any, now: float) -> VehicleState | None:
        if not isinstance(sysid, int) or not 1 <= sysid <= 254:
            self.counters["messages_bad"] += 1
            return None
        if self.allowed is not None and sysid not in self.allowed:
            self.counters["messages_not_in_roster"] += 1
            return None
        v = VehicleState(sysid, now, self.cfg.report_period_s)
        v.vel_ned_m_s = self._tel_tab[sysid, 3:6]  # (its position views the row once it has one)
        self.vehicles[sysid] = self._vs[sysid] = v
        return v

    def members(self) -> tuple[int, ...]:
        """Admitted sysids, ascending (the layout's vehicles are these and, with a roster, the whole roster)."""
        return tuple(s for s in self._veh if self._vs[s] is not None and self._vs[s].admitted)

    def landmarks(self) -> tuple[int, ...]:
        """Landmark ids currently fused (established), ascending."""
        return tuple(i for k, i in enumerate(self._lms) if self._lm_est[k])

    def _clock(self, v: VehicleState, tb_ms: int, now: float) -> bool:
        """Track ``v``'s clock offset (gateway clock - time_boot_ms); False = an implausible stamp (dropped)."""
        s = now - tb_ms * 1e-3
        off = v.clock_off
        if off is None:
            v.clock_off, v.clock_t = s, now
            self._clk[v.sysid] = s
            return True
        d = s - off
        if d < -_CLOCK_JUMP_S or d > _CLOCK_JUMP_S:
            # a stamp far in the future (d < 0) or past (d > 0, e.g. a reboot): believe it only when it repeats
            if v.clock_votes and abs(s - v.clock_vote_s) < 0.5 * _CLOCK_JUMP_S:
                v.clock_votes += 1
            else:
                v.clock_votes, v.clock_vote_s = 1, s
            if v.clock_votes < 3:
                return False
            self.counters["clock_resets"] += 1
            v.clock_off, v.clock_t, v.clock_votes, v.clock_group = s, now, 0, None
            v.last_done.clear()
            v.last_fused_tb = v.last_report_tb = -1
            v.last_report_T = -math.inf
            self._clk[v.sysid] = s
            return True
        v.clock_votes = 0
        if d < 0.0:
            v.clock_off = s
        else:
            v.clock_off = off + min(d, _CLOCK_CREEP * max(0.0, now - v.clock_t))
        v.clock_t = now
        self._clk[v.sysid] = v.clock_off
        return True

    # ---- messages ---------------------------------------------------------------------
    def handle(self, msg: Any, now: float) -> list[CycleResult]:
        """One decoded message received at gateway time ``now`` (s); returns the cycles fused now."""
        c = self.counters
        c["messages"] += 1
        out: list[CycleResult] = []
        cyc = self._cyc
        if cyc is not None and now >= cyc.deadline:
            c["cycles_by_timeout"] += 1
            out = self._fuse(now)
        if now >= self._next_maint:
            self._maintain(now)
        try:
            hd = msg._header  # (what pymavlink's get_srcSystem / get_msgId read)
            sysid, mid = hd.srcSystem, hd.msgId
        except AttributeError:
            try:
                sysid = msg.get_srcSystem()
                mid = msg.get_msgId()
            except Exception:
                c["messages_bad"] += 1
                return out
        v = self._vs[sysid] if isinstance(sysid, int) and 0 <= sysid < 256 else None
        if v is None:
            v = self._new_vehicle(sysid, now)
            if v is None:
                return out
        dt = now - v.last_heard
        v.mean_dt_s = dt if not v.rx else v.mean_dt_s + 0.05 * ((dt if dt < 10.0 else 10.0) - v.mean_dt_s)
        v.last_heard = now
        v.rx += 1
        h = self._dispatch.get(mid)
        if h is not None:
            try:
                r = h(v, msg, now)
            except (AttributeError, TypeError, ValueError, OverflowError, IndexError):
                c["messages_bad"] += 1  # a message object that does not quack like pymavlink's
                return out
            if r:
                if not out:
                    return r
                out.extend(r)
        return out

    def poll(self, now: float) -> list[CycleResult]:
        """Fuse the open cycle if it is overdue (call from a timer when traffic may stop); run the timeouts."""
        out: list[CycleResult] = []
        if self._cyc is not None and now >= self._cyc.deadline:
            self.counters["cycles_by_timeout"] += 1
            out = self._fuse(now)
        if now >= self._next_maint:
            self._maintain(now)
        return out

    def _on_heartbeat(self, v: VehicleState, msg: Any, now: float) -> None:
        c = self.counters
        if msg.get_srcComponent() != 1:
            c["telemetry_not_autopilot"] += 1
            return
        c["heartbeats"] += 1
        v.mav_type, v.autopilot, v.base_mode, v.custom_mode = msg.type, msg.autopilot, msg.base_mode, msg.custom_mode
        if msg.type not in VEHICLE_MAV_TYPES:
            c["heartbeats_not_vehicle"] += 1
            return
        if v.first_hb_t is None:
            v.first_hb_t = now
            if v.state in ("heard", "left"):
                v.state = "candidate"
        v.hb_count += 1
        if not v.admitted:
            self._try_admit(v, now)

    def _try_admit(self, v: VehicleState, now: float) -> None:
        cfg = self.cfg
        if self.allowed is None:
            if v.hb_count < (2 if cfg.admit_after_s > 0 else 1) or v.first_hb_t is None or now - v.first_hb_t < cfg.admit_after_s:
                return
            if now - v.geo_t > max(1.0, cfg.max_report_age_s) and now - v.pos_t > max(1.0, cfg.max_report_age_s):
                return  # no own position lately
            if self._n_admitted >= cfg.max_vehicles:
                if v.state != "refused":
                    v.state = "refused"
                    self.counters["vehicles_over_cap"] += 1
                return
            if cfg.admit_witnesses and now - self._last_veh_report_t <= cfg.active_age_s and len(v.witnesses) < cfg.admit_witnesses:
                # the swarm reports vehicles and nobody admitted sees this one where it says it is. A sysid nobody admitted
                # mentions stays out (an invention); one they have mentioned for admit_after_s, only elsewhere, joins as
                # disputed: else a liar admitted first, whose claims are all off, would keep every honest vehicle out.
                # Once a member, its telemetry faces the majority verdict like anyone's.
                if v.mentioned_t is None or now - v.mentioned_t < cfg.admit_after_s:
                    return
                self.counters["vehicles_admitted_disputed"] += 1
        self._admit(v, now)

    def _admit(self, v: VehicleState, now: float) -> None:
        v.admitted, v.state, v.admitted_t = True, "admitted", now
        v.last_report_t, v.kinds_expect = -math.inf, 0b11
        self._n_admitted += 1
        self.counters["vehicles_admitted"] += 1
        # (the origin comes from what an admitted vehicle sends from now on: a home or position heard before it was
        # admitted may be anybody's)
        if v.sysid not in self._veh:
            self._relayout(sorted(self._veh + [v.sysid]), self._lms)
        if self._cyc is not None:
            self._cyc.expected.add(v.sysid)

    def _leave(self, v: VehicleState) -> None:
        v.admitted, v.state = False, "left"
        v.first_hb_t, v.hb_count = None, 0
        v.witnesses.clear()
        v.mentioned_t = None
        for slots in v.pending.values():
            slots.clear()
        self._n_admitted -= 1
        self.counters["vehicles_left"] += 1

    def _on_gps(self, v: VehicleState, msg: Any, now: float) -> None:
        if msg.get_srcComponent() == 1:
            v.fix_type = int(msg.fix_type)

    def _on_gpi(self, v: VehicleState, msg: Any, now: float) -> None:
        c = self.counters
        if msg.get_srcComponent() != 1:
            c["telemetry_not_autopilot"] += 1
            return
        lat_e7, lon_e7 = msg.lat, msg.lon
        if lat_e7 == 0 and lon_e7 == 0:
            c["positions_no_fix"] += 1  # ArduPilot before its GPS fix: all zeros
            return
        if not self._geo_ok(lat_e7, lon_e7):
            c["positions_absurd"] += 1
            return
        tb = msg.time_boot_ms
        if not self._clock(v, tb, now):
            c["positions_bad_time"] += 1
            return
        lat, lon, alt = lat_e7 * 1e-7, lon_e7 * 1e-7, msg.alt * 1e-3
        v.geo, v.geo_t = (lat, lon, alt), now
        if self.origin is None:
            if v.admitted and (v.fix_type is None or v.fix_type >= 3):
                self._set_origin(v.geo, f"GLOBAL_POSITION_INT of sysid {v.sysid} after GPS fix")
            else:
                c["positions_no_origin"] += 1
                return
        n, e, d = self._to_ned(lat, lon, alt)
        lim = self.cfg.max_own_distance_m
        if n * n + e * e + d * d > lim * lim:
            c["positions_absurd"] += 1
            return
        s = v.sysid
        self._tel_tab[s] = (n, e, d, msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01, tb * 1e-3, now)
        if v.pos_ned_m is None:
            v.pos_ned_m = self._tel_tab[s, 0:3]
        v.pos_boot_ms, v.pos_t, v.gpi_t = tb, now, now
        v.positions += 1
        c["positions"] += 1

    def _on_lpn(self, v: VehicleState, msg: Any, now: float) -> None:
        c = self.counters
        if msg.get_srcComponent() != 1:
            c["telemetry_not_autopilot"] += 1
            return
        x, y, z = msg.x, msg.y, msg.z
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            c["fields_nan"] += 1
            return
        if now - v.gpi_t <= self.cfg.max_report_age_s or v.home_geo is None or v.home_local is None or self.origin is None:
            return  # GLOBAL_POSITION_INT is fresh, or no home to place its local frame
        tb = msg.time_boot_ms
        if not self._clock(v, tb, now):
            c["positions_bad_time"] += 1
            return
        hn, he, hd = self._to_ned(*v.home_geo)
        hx, hy, hz = v.home_local
        n, e, d = hn - hx + x, he - hy + y, hd - hz + z
        lim = self.cfg.max_own_distance_m
        if not n * n + e * e + d * d <= lim * lim:
            c["positions_absurd"] += 1
            return
        vx, vy, vz = msg.vx, msg.vy, msg.vz
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
            c["fields_nan"] += 1
            vx = vy = vz = 0.0
        elif vx * vx + vy * vy + vz * vz > 400.0 ** 2:
            c["fields_absurd"] += 1
            vx = vy = vz = 0.0
        s = v.sysid
        self._tel_tab[s] = (n, e, d, vx, vy, vz, tb * 1e-3, now)
        if v.pos_ned_m is None:
            v.pos_ned_m = self._tel_tab[s, 0:3]
        v.pos_boot_ms, v.pos_t = tb, now
        v.positions += 1
        c["positions"] += 1

    def _on_home(self, v: VehicleState, msg: Any, now: float) -> None:
        c = self.counters
        if msg.get_srcComponent() != 1:
            c["telemetry_not_autopilot"] += 1
            return
        lat_e7, lon_e7 = msg.latitude, msg.longitude
        if not self._geo_ok(lat_e7, lon_e7):
            c["homes_invalid"] += 1
            return
        c["homes"] += 1
        v.home_geo, v.home_t = (lat_e7 * 1e-7, lon_e7 * 1e-7, msg.altitude * 1e-3), now
        x, y, z = msg.x, msg.y, msg.z  # its q (ArduPilot: NaN) is not used
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
            v.home_local = (float(x), float(y), float(z))
        else:
            v.home_local = None
            c["fields_nan"] += 1
        if self.origin is None and v.admitted:
            self._set_origin(v.home_geo, f"HOME_POSITION of sysid {v.sysid}")

    # ---- reassembly -------------------------------------------------------------------
    def _on_peer(self, v: VehicleState, msg: Any, now: float) -> list[CycleResult] | None:
        c = self.counters
        c["report_chunks"] += 1
        if not v.admitted:
            c["chunks_not_admitted"] += 1
            return None
        kind, chunk, n, count, tb = msg.entity_kind, msg.chunk, msg.n_chunks, msg.count, msg.time_boot_ms
        if (kind != _VEH and kind != _LM) or not 1 <= n <= self._max_chunks or not 0 <= chunk < n \
                or not 0 <= count <= _PER_CHUNK or (chunk < n - 1 and count != _PER_CHUNK):
            c["chunks_bad"] += 1
            return None
        if v.last_done.get(kind) == tb:
            c["chunks_duplicate"] += 1  # the report of this tick is already complete
            return None
        slots = v.pending[kind]
        if n == 1 and not slots:  # a report in one chunk, none in reassembly (up to 16 entities): no slot
            if v.clock_off is not None and not -_CLOCK_JUMP_S <= now - (tb * 1e-3 + v.clock_off) <= _CLOCK_JUMP_S:
                c["chunks_bad_time"] += 1  # a time_boot_ms far from this vehicle's clock: not one of its reports
                return None
            return self._report(v, kind, tb, [_wire_payload(msg, count)], now)
        slot = None
        for s in slots:
            if s.tb == tb:
                slot = s
                break
        if slot is None:
            if v.clock_off is not None and not -_CLOCK_JUMP_S <= now - (tb * 1e-3 + v.clock_off) <= _CLOCK_JUMP_S:
                c["chunks_bad_time"] += 1  # a time_boot_ms far from this vehicle's clock: not one of its reports
                return None
            age = self.cfg.max_report_age_s
            if slots and now - slots[0].first_t > age:
                kept = [s for s in slots if now - s.first_t <= age]
                c["reports_incomplete"] += len(slots) - len(kept)
                slots[:] = kept
            if len(slots) >= self.cfg.max_pending_reports:
                # full: keep the reports nearest the tick this vehicle is due to report (its last + its period); a
                # good report in progress is never displaced by a chunk of a less likely tick
                due = v.last_report_tb + v.report_dtb_ms if v.last_report_tb >= 0 else v.pos_boot_ms
                worst = max(slots, key=lambda x: abs(x.tb - due))
                if abs(tb - due) >= abs(worst.tb - due):
                    c["chunks_no_slot"] += 1
                    return None
                slots.remove(worst)
                c["reports_incomplete"] += 1
            slot = _Pending(tb, n, now)
            slots.append(slot)
        elif slot.n != n:
            c["chunks_mismatch"] += 1  # contradicts the report in progress: dropped, the report is kept
            return None
        bit = 1 << chunk
        if slot.got & bit:
            c["chunks_duplicate"] += 1
            return None
        # converted per tick (:meth:`_entries`): a decoded message's wire payload when its fields are still exactly that
        # payload's unpack (checked: a message edited after decoding is read from its fields), else its fields as given
        slot.chunks[chunk] = _wire_payload(msg, count)
        slot.got |= bit
        if slot.got != (1 << n) - 1:
            return None
        slots.remove(slot)
        return self._report(v, kind, slot.tb, slot.chunks, now)

    def _report(self, v: VehicleState, kind: int, tb: int, chs: list, now: float) -> list[CycleResult] | None:
        """A complete report of ``v`` (its tick ``tb``, its chunks): place it in its tick, add it to the cycle's."""
        c = self.counters
        cfg = self.cfg
        c["reports_complete"] += 1
        age = cfg.max_report_age_s
        dt = (tb - v.pos_boot_ms) * 1e-3
        if v.pos_ned_m is None or now - v.pos_t > age or not -age <= dt <= age:
            c["reports_no_own_position"] += 1
            return None
        if not self._clock(v, tb, now):
            c["reports_bad_time"] += 1
            return None
        T = tb * 1e-3 + v.clock_off
        v.last_done[kind] = tb
        v.last_report_t = now
        v.reports += 1
        if kind == _VEH:
            self._last_veh_report_t = now
        if tb != v.last_report_tb:
            dT = T - v.last_report_T
            if 1e-3 < dT < 5.0:
                v.report_period_s += 0.25 * (dT - v.report_period_s)
            dtb = tb - v.last_report_tb
            if v.last_report_tb >= 0 and 0 < dtb < 5000:
                v.report_dtb_ms += 0.25 * (dtb - v.report_dtb_ms)
            v.last_report_T, v.last_report_tb = T, tb
        out, e = self._place(v, tb, T, now)
        if e is None:
            return out
        cyc = self._cyc
        p, w = v.pos_ned_m, v.vel_ned_m_s
        r = len(cyc.meta)
        cyc.meta.append((v.sysid, kind, p[0] + w[0] * dt, p[1] + w[1] * dt, p[2] + w[2] * dt))
        cyc.chunks.extend(chs)
        if len(chs) == 1:
            cyc.chunk_rep.append(r)
            if type(chs[0]) is not bytearray:
                cyc.wire = False
        else:
            cyc.chunk_rep.extend([r] * len(chs))
            if cyc.wire and not all(type(ch) is bytearray for ch in chs):
                cyc.wire = False
        e.kinds |= 1 << kind
        if not e.done and (e.kinds & v.kinds_expect) == v.kinds_expect:
            e.done = True
            e.t = now
            if v.sysid in cyc.expected:
                cyc.n_done += 1
            if cyc.n_done >= len(cyc.expected) and (self._tick > 0 or self._all_roster_in(cyc)):
                out.extend(self._fuse(now))
        return out

    def _flush_claims(self, cyc: _Cycle, now: float) -> None:
        """Write the cycle's reports into the preallocated claim arrays: one vectorised pass over every entry
        (per message the gateway only keeps the chunks; per cycle O(entries) numpy work in a few calls)."""
        if not cyc.meta:
            return
        c = self.counters
        meta = np.array(cyc.meta, dtype=np.float64)  # (n_reports, 5)
        chunks, chunk_rep, wire = cyc.chunks, cyc.chunk_rep, cyc.wire
        cyc.meta, cyc.chunks, cyc.chunk_rep, cyc.wire = [], [], [], True
        if not chunks:
            return
        if wire and self._kern is not None and self._flush_compiled(chunks, chunk_rep, meta):
            return
        got = self._entries(chunks, chunk_rep, wire)
        if got is None:
            return
        ids, rel, rep = got
        k = len(ids)
        c["claims"] += k
        sys_ = meta[rep, 0].astype(np.int64)
        is_veh = meta[rep, 1] == _VEH
        own = meta[rep, 2:]
        d2 = (rel * rel).sum(1)  # NaN / inf for entries that are not numbers (float32 values cannot overflow it)
        ok = np.isfinite(d2)
        n_ok = int(ok.sum())
        if n_ok < k:
            c["claims_nan"] += k - n_ok
        far = ok & (d2 > self._max_claim2)
        n_far = int(far.sum())
        if n_far:
            c["claims_too_far"] += n_far
        cols = np.full(k, -1, dtype=np.int64)
        vi = np.minimum(ids, 255)
        cols[is_veh] = np.where(ids[is_veh] < 256, self._veh_col[vi[is_veh]], -1)
        lm = ~is_veh
        if lm.any():
            cols[lm] = self._lm_cols(ids[lm], ok[lm], now)
        unknown = ok & (cols < 0)
        n_unk = int(unknown.sum())
        if n_unk:
            c["claims_unknown_entity"] += n_unk
            w = unknown & is_veh
            if w.any():
                self.mentioned.update(int(i) for i in np.unique(ids[w]) if 0 <= i < 256 and self._vs[int(i)] is None
                                      and (self.allowed is None or int(i) in self.allowed))
                self._witness(sys_[w], ids[w], own[w] + rel[w], now)
            ok &= ~unknown
        rows = self._veh_col[sys_]
        ok &= rows >= 0  # (a reporter that left the layout meanwhile)
        if not ok.any():
            return
        r, cc = rows[ok], cols[ok]
        self._claims[r, cc] = own[ok] + rel[ok]
        # too-far claims never reach a fusion, but count as evidence against their reporter
        self._valid[r, cc] = ~far[ok]
        self._far[r, cc] = far[ok]

    def _flush_compiled(self, chunks: list[bytearray], chunk_rep: list[int], meta: np.ndarray) -> bool:
        """:meth:`_flush_claims` in one compiled call (``kernels.layout_claims``) for a tick whose chunks are all wire
        payloads and whose entries all name entities with a column; False (nothing written) otherwise: the general
        path then counts the unknown entities, adds landmarks and handles chunks given as fields."""
        a = _payload_array(chunks)
        rep_sys = meta[:, 0].astype(np.int64)
        rep_kind = meta[:, 1].astype(np.int64)
        counts = self._flush_counts
        counts[:] = 0
        if not self._kern.layout_claims(a["ids"], a["north_m"], a["east_m"], a["down_m"], a["count"],
                                        np.array(chunk_rep, dtype=np.int64), rep_sys, rep_kind, np.ascontiguousarray(meta[:, 2:]), self._veh_col,
                                        self._lm_col, self._max_claim2, self._claims, self._valid, self._far, counts):
            return False
        k, bad, nfar = counts.tolist()
        c = self.counters
        c["claims"] += k
        if bad:
            c["claims_nan"] += bad
        if nfar:
            c["claims_too_far"] += nfar
        return True

    def _entries(self, chunks: list, chunk_rep: list[int], wire: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Every entry of a tick's chunks (``chunk_rep``: the report of each) -> ``(ids (k,) int64, offsets (k, 3)
        float64, report index (k,))``, None when there is none. Chunks as kept by :meth:`_on_peer` (``wire``: all
        wire payloads), else ``(count, ids, north_m, east_m, down_m)``."""
        rep = np.array(chunk_rep, dtype=np.int64)  # (nc,) report of each chunk
        if wire:  # decoded from the wire: one view of the tick's payloads
            a = _payload_array(chunks)
            cnt = a["count"].astype(np.int64)
            sel = self._lanes[None, :] < cnt[:, None]  # (nc, 16) the entries in use
            if not sel.any():
                return None
            rel = np.stack([a["north_m"][sel], a["east_m"][sel], a["down_m"][sel]], 1).astype(np.float64)
            return a["ids"][sel].astype(np.int64), rel, np.broadcast_to(rep[:, None], sel.shape)[sel]
        chunks = [_peer_fields(ch) if type(ch) is bytearray else ch for ch in chunks]
        try:  # the common case, full-length arrays of numbers: one conversion per field for the whole tick
            cnt = np.array([ch[0] for ch in chunks], dtype=np.int64)
            ids = np.array([ch[1] for ch in chunks], dtype=np.int64)
            rel = np.array([ch[2:] for ch in chunks], dtype=np.float64)  # (nc, 3, 16)
            ok = ids.shape == (len(chunks), _PER_CHUNK) and rel.shape == (len(chunks), 3, _PER_CHUNK)
        except (ValueError, TypeError, OverflowError):
            ok = False
        if not ok:  # ragged or odd arrays: entry by entry, as sent
            ids_l: list = []
            rel_l: list = []
            rep_l: list = []
            for r, ch in zip(chunk_rep, chunks):
                k = ch[0]
                ids_l.extend(ch[1][:k])
                rel_l.extend(zip(ch[2][:k], ch[3][:k], ch[4][:k]))
                rep_l.extend([r] * k)
            if not ids_l:
                return None
            return (np.array(ids_l, dtype=np.int64), np.array(rel_l, dtype=np.float64).reshape(-1, 3),
                    np.array(rep_l, dtype=np.int64))
        sel = self._lanes[None, :] < cnt[:, None]  # (nc, 16) the entries in use
        if not sel.any():
            return None
        return ids[sel], rel.transpose(0, 2, 1)[sel], np.broadcast_to(rep[:, None], sel.shape)[sel]

    def _lm_cols(self, ids: np.ndarray, ok: np.ndarray, now: float) -> np.ndarray:
        """Layout columns of landmark ids (-1 = not allowed); new allowed ids get a column."""
        cfg = self.cfg
        ids_c = np.minimum(ids, 65535)
        cols = self._lm_col[ids_c]
        new = ok & (cols < 0)
        if new.any():
            cand = np.unique(ids_c[new])
            if self._lm_allowed is not None:
                cand = [int(i) for i in cand if int(i) in self._lm_allowed]
            else:
                cand = [int(i) for i in cand if i < cfg.max_landmarks]
            room = cfg.max_landmarks - len(self._lms) if self._lm_allowed is None else len(cand)
            cand = cand[:max(0, room)]
            if cand:
                self.counters["landmarks_added"] += len(cand)
                self._relayout(self._veh, sorted(self._lms + cand), new_lm_t=now)
                cols = self._lm_col[ids_c]
        return cols

    def unheard(self) -> list[int]:
        """Sysids that reporters mention in their peer reports but that this gateway has not heard (e.g. it listens
        to one vehicle's port of a swarm that sends each vehicle to its own port)."""
        return sorted(i for i in self.mentioned if self._vs[i] is None)

    def _witness(self, reporters: np.ndarray, ids: np.ndarray, claims: np.ndarray, now: float) -> None:
        """Admission without a roster: admitted ``reporters`` saw candidate vehicles ``ids`` at ``claims`` (NED m)."""
        if self.allowed is not None or not self.cfg.admit_witnesses:
            return
        tol = self.cfg.telemetry_tolerance_m
        for s, i, p in zip(reporters.tolist(), ids.tolist(), claims):
            u = self._vs[i] if 0 <= i < 256 else None
            if u is None or u.admitted or u.first_hb_t is None:
                continue
            if u.mentioned_t is None:
                u.mentioned_t = now
            if u.pos_ned_m is None:
                continue
            if float(np.linalg.norm(p - u.pos_ned_m)) <= tol + float(np.linalg.norm(u.vel_ned_m_s)) * self.cfg.max_report_age_s:
                u.witnesses.add(s)

    # ---- ticks ------------------------------------------------------------------------
    def _tick_of(self, T: float) -> int:
        """Index of the tick that gateway-clock time ``T`` falls in on the tick grid (period P, cut C)."""
        return math.floor((T - self._grid_C) / self._grid_P)

    def _relation(self, a: _Anchor, k0: int, v: VehicleState, tb: int, T: float) -> int:
        """Where ``v``'s report (time_boot_ms ``tb``, gateway-clock time ``T``) is relative to tick ``k0`` anchored
        by ``a``: 0 = the same tick, -1 = an earlier (already fused) one, +1 = a later one.

        Same ``time_boot_ms`` as the anchor -> the same tick. A vehicle seen sharing the anchor's clock: ordered by
        ``time_boot_ms``. Any other clock: the tick grid (ticks of one report period P on the gateway clock, cut in
        the largest gap between the vehicles' report phases, see :meth:`_regrid`).
        """
        if tb == a.tb:
            return 0
        if v.clock_group is not None and v.clock_group == a.group:
            return 1 if tb > a.tb else -1
        k = self._tick_of(T)
        return 0 if k == k0 else (1 if k > k0 else -1)

    def _regrid(self, now: float) -> None:
        """After a fusion: the grid's period = the reporters' median report period; its cut moves into the largest
        gap between their report phases when one comes within P/8 of it (clocks drift; the first reports)."""
        lim = now - self.cfg.active_age_s
        act = [u for u in (self._vs[s] for s in self._veh) if u is not None and u.admitted and u.last_report_t >= lim
               and math.isfinite(u.last_report_T)]
        if not act:
            return
        P, C = self._grid_P, self._grid_C
        C += math.floor((self._last_T - C) / P) * P  # keep the cut near the present (same boundaries)
        periods = sorted(u.report_period_s for u in act)
        newP = min(max(periods[len(periods) // 2], 1e-3), 5.0)
        if abs(newP - P) > 0.02 * P:
            P = newP
        ph = sorted(((u.last_report_T - C) / P) % 1.0 for u in act)
        if min(min(p, 1.0 - p) for p in ph) < 0.125:
            gaps = [(ph[(i + 1) % len(ph)] - ph[i]) % 1.0 or 1.0 for i in range(len(ph))]
            g = max(range(len(ph)), key=gaps.__getitem__)
            C += ((ph[g] + gaps[g] / 2.0) % 1.0) * P
        self._grid_P, self._grid_C = P, C

    def _place(self, v: VehicleState, tb: int, T: float, now: float) -> tuple[list[CycleResult], _Contrib | None]:
        """Put ``v``'s report of tick ``tb`` in the open cycle (fusing it first when the report is of a later tick)."""
        out: list[CycleResult] = []
        cyc = self._cyc
        if self._grid_C is None:  # the first report: a grid of the assumed period, this report early in its tick
            self._grid_P = min(max(v.report_period_s, 1e-3), 5.0)
            self._grid_C = T - 0.25 * self._grid_P
        if cyc is not None:
            e = cyc.contrib.get(v.sysid)
            if e is not None:
                if e.tb == tb:
                    return out, e
                rel = 1 if tb > e.tb else -1  # its own clock orders its own reports
            else:
                rel = self._relation(cyc.anchor, cyc.k, v, tb, T)
            if rel < 0:
                self.counters["reports_late"] += 1
                return out, None
            if rel == 0:
                self._join(cyc, v, tb)
                return out, self._contrib(cyc, v, tb, now)
            out = self._fuse(now)
        # no open cycle: a report of the tick fused last is late
        if 0 <= v.last_fused_tb and tb <= v.last_fused_tb:
            self.counters["reports_late"] += 1
            return out, None
        la = self._last_anchor
        k = self._tick_of(T)
        if la is not None:
            k_last = self._tick_of(self._last_T)
            if v.sysid in self._last_contrib:
                k = max(k, k_last + 1)  # a later report of its own: a later tick
            elif self._relation(la, k_last, v, tb, T) <= 0:
                self.counters["reports_late"] += 1
                return out, None
            k = max(k, k_last + 1)
        a = _Anchor(v.sysid, tb, T, v.clock_group)
        # expected: vehicles that reported lately, and newcomers admitted since the previous cycle opened (one chance:
        # a vehicle that never reports holds back at most one cycle)
        expected = {v.sysid}
        lim = now - self.cfg.active_age_s
        for s in self._veh:
            u = self._vs[s]
            if u is None or not u.admitted:
                continue
            if u.last_report_t >= lim or (u.last_report_t == -math.inf and u.admitted_t > self._prev_open_t):
                expected.add(s)
        self._prev_open_t = now
        end = self._grid_C + (k + 1) * self._grid_P  # the tick's end on the gateway clock
        cyc = self._cyc = _Cycle(a, k, expected, now, max(now, end) + self.cfg.cycle_timeout_s)
        return out, self._contrib(cyc, v, tb, now)

    def _all_roster_in(self, cyc: _Cycle) -> bool:
        """The very first cycle waits for the whole roster (or its deadline): at start-up the vehicles are heard one
        after the other and the first reporter must not make a cycle of its own."""
        return self.allowed is not None and all(s in cyc.contrib and cyc.contrib[s].done for s in self.allowed)

    def _join(self, cyc: _Cycle, v: VehicleState, tb: int) -> None:
        a = cyc.anchor
        if tb == a.tb and v.sysid != a.sysid:  # one clock stamps both: remember they share it
            av = self._vs[a.sysid]
            if av is not None and av.clock_group is None:
                av.clock_group = a.sysid
            a.group = av.clock_group if av is not None else a.sysid
            v.clock_group = a.group

    @staticmethod
    def _contrib(cyc: _Cycle, v: VehicleState, tb: int, now: float) -> _Contrib:
        e = cyc.contrib.get(v.sysid)
        if e is None:
            e = cyc.contrib[v.sysid] = _Contrib(tb, now)
        return e

    # ---- layout -------------------------------------------------------------------------
    _now_hint = -math.inf

    def _relayout(self, veh: list[int], lms: list[int], new_lm_t: float | None = None) -> None:
        """Change the layout (vehicles = rows and first columns, then landmarks); per-column state is carried over."""
        self.counters["relayouts"] += 1
        self._layout_v += 1
        old_cols = [self._veh_col[s] for s in veh] + [self._lm_col[i] for i in lms]
        V, E = len(veh), len(veh) + len(lms)
        src = np.asarray(old_cols, dtype=np.int64)
        keep = src >= 0
        rows_src = src[:V]
        rkeep = rows_src >= 0
        claims = np.zeros((V, E, 3))
        valid = np.zeros((V, E), dtype=bool)
        far = np.zeros((V, E), dtype=bool)
        if rkeep.any() and keep.any():
            rr = np.nonzero(rkeep)[0]
            cc = np.nonzero(keep)[0]
            ix = np.ix_(rows_src[rr], src[cc])
            claims[np.ix_(rr, cc)] = self._claims[ix]
            valid[np.ix_(rr, cc)] = self._valid[ix]
            far[np.ix_(rr, cc)] = self._far[ix]
        warm = np.full((E, 3), np.nan)
        warm[keep] = self._warm[src[keep]]
        llre = np.zeros((256, E), dtype=np.float32)
        rsum = np.zeros((256, E, 3))
        rcnt = np.zeros((256, E))
        llre[:, keep] = self._s_llre[:, src[keep]]
        rsum[:, keep] = self._s_rsum[:, src[keep]]
        rcnt[:, keep] = self._s_rcnt[:, src[keep]]
        nV_old = len(self._veh)
        lsrc = src[V:] - nV_old  # old landmark index or < 0
        lkeep = src[V:] >= 0
        est = np.zeros(len(lms), dtype=bool)
        seen = np.full(len(lms), self._now_hint if new_lm_t is None else new_lm_t)
        est[lkeep] = self._lm_est[lsrc[lkeep]]
        seen[lkeep] = self._lm_seen_t[lsrc[lkeep]]
        if self._lm_allowed is not None:
            est[:] = True
        self._veh_col[:] = -1
        self._lm_col[:] = -1
        if veh:
            self._veh_col[veh] = np.arange(V)
        if lms:
            self._lm_col[lms] = V + np.arange(len(lms))
        self._veh, self._lms = list(veh), list(lms)
        self._veh_idx = np.array(veh, dtype=np.int64)
        self._claims, self._valid, self._far, self._warm = claims, valid, far, warm
        self._s_llre, self._s_rsum, self._s_rcnt = llre, rsum, rcnt
        self._lm_est, self._lm_seen_t = est, seen

    def _maintain(self, now: float) -> None:
        """Timeouts (at most twice a second): silent vehicles and unclaimed landmarks leave, stale chunks expire."""
        self._next_maint = now + 0.5
        self._now_hint = now
        cfg = self.cfg
        veh = self._veh
        gone = []
        for v in self.vehicles.values():
            if now - v.last_heard > cfg.member_timeout_s:
                if v.admitted:
                    gone.append(v.sysid)
                    self._leave(v)
                elif v.state in ("candidate", "refused"):
                    v.state, v.first_hb_t, v.hb_count = "left", None, 0
                    v.witnesses.clear()
                    v.mentioned_t = None
            for slots in v.pending.values():
                if slots and now - slots[0].first_t > cfg.max_report_age_s:
                    kept = [s for s in slots if now - s.first_t <= cfg.max_report_age_s]
                    self.counters["reports_incomplete"] += len(slots) - len(kept)
                    slots[:] = kept
        lm_keep = [i for k, i in enumerate(self._lms) if now - self._lm_seen_t[k] <= cfg.entity_timeout_s]
        if gone or len(lm_keep) != len(self._lms):
            self.counters["landmarks_removed"] += len(self._lms) - len(lm_keep)
            cyc = self._cyc
            if cyc is not None:
                for s in gone:
                    cyc.expected.discard(s)
                    if cyc.contrib.pop(s, None) is not None and s in cyc.expected:
                        cyc.n_done -= 1
            keep = [s for s in veh if s not in gone or (self.allowed is not None and s in self.allowed)]
            self._relayout(keep, lm_keep)

    # ---- fusion -------------------------------------------------------------------------
    def _fuse(self, now: float) -> list[CycleResult]:
        """Fuse the open cycle: its tick's claims, the expected reporters as receivers."""
        cyc = self._cyc
        if cyc is None:
            return []
        self._flush_claims(cyc, now)
        self._cyc = None
        self._now_hint = now
        cfg = self.cfg
        c = self.counters
        t0 = time.perf_counter()
        vcol = self._veh_col
        contrib = {s: e for s, e in cyc.contrib.items() if vcol[s] >= 0}
        in_tick = set(contrib)
        rows_sys = sorted(s for s in (cyc.expected | in_tick) if vcol[s] >= 0 and self._vs[s].admitted)
        self._last_anchor = cyc.anchor
        self._last_contrib = in_tick
        Ts = [self._vs[s].last_report_T for s in contrib if self._vs[s].last_report_tb == contrib[s].tb]
        self._last_T = max(Ts) if Ts else cyc.anchor.T
        self._regrid(now)
        for s, e in contrib.items():
            u = self._vs[s]
            u.last_fused_tb = e.tb
            if e.kinds:
                u.kinds_expect = e.kinds
        if not contrib or not rows_sys:
            return []
        idx = np.array(rows_sys, dtype=np.int64)
        rows = vcol[idx]
        in_rows = [s in in_tick for s in rows_sys]
        mask = np.array(in_rows)
        V = len(self._veh)
        # landmarks: established ones, plus those more than the quorum of this tick's reporters claimed
        n_rep = sum(in_rows)
        if self._lms:
            claimed = self._valid[rows[mask] if n_rep < len(rows) else rows, V:].sum(0)
            if self._lm_allowed is None:  # a quorum of this tick's reporters establishes (and keeps) a landmark
                quorum = claimed > cfg.landmark_quorum * n_rep
                self._lm_est |= quorum
                self._lm_seen_t[quorum] = now
            else:
                self._lm_seen_t[claimed > 0] = now
        key = (self._layout_v, self._lm_est.tobytes())
        if key != self._cols_key:  # the cycle's columns: the vehicles, the established landmarks
            lm_cols = V + np.nonzero(self._lm_est)[0]
            self._cols_key, self._cols = key, (lm_cols, np.concatenate([self._arange(V), lm_cols]))
        lm_cols, cols = self._cols
        own_pos, own_vel = self._own(idx)
        tick_T = cyc.anchor.T
        if self._kern is not None:
            claims, fused, base, ref, trusted, verdict, disputed, suspects, scores, flags = self._cycle_kernels(
                rows_sys, idx, rows, mask, cols, tick_T, now)
        else:
            ix = np.ix_(rows, cols)
            valid = self._valid[ix] & mask[:, None]
            far = self._far[ix] & mask[:, None]
            raw = self._claims[ix]
            claims = np.where(valid[..., None], raw, np.nan)
            self._valid[rows[mask]] = False
            self._far[rows[mask]] = False
            ref, fused = self._fuse_claims(claims, valid, self._warm[cols])
            fin = np.isfinite(ref).all(-1)
            self._warm[cols[fin]] = ref[fin]
            base = self._baseline(claims, valid, ref)
            scored = valid | far
            sclaims = np.where(scored[..., None], raw, np.nan)
            trusted, verdict, disputed, flags_n = self._verdict(rows_sys, mask, sclaims, scored, claims, valid, ref, tick_T, now)
            suspects, scores, flags = self._score(rows_sys, mask, sclaims, scored, ref, cols, trusted, flags_n)
        c["cycles"] += 1
        if not trusted:
            c["cycles_untrusted"] += 1
            if self.untrusted_since is None:
                self.untrusted_since = now
        else:
            self.last_trusted_t = now
            self.untrusted_since = None
            if verdict != "ok":
                c["cycles_ambiguous"] += 1
        report_t = np.array([contrib[s].t if s in contrib else np.nan for s in rows_sys])
        if key != self._entities_key:
            self._entities_key = key
            self._entities = tuple((_VEH, s) for s in self._veh) + tuple((_LM, self._lms[k - V]) for k in lm_cols.tolist())
        entities = self._entities
        out = CycleResult(now, cyc.anchor.tb, tuple(rows_sys), entities, claims, fused, base, ref, suspects, scores, flags,
                          mask, own_pos, own_vel, trusted=trusted, verdict=verdict, disputed=disputed, report_t=report_t,
                          compute_s=time.perf_counter() - t0, tick=self._tick)
        self._tick += 1
        self.last = out
        if now >= self._next_maint:
            self._maintain(now)
        return [out]

    def _kernel_fusion(self) -> tuple[float, bool] | None:
        """``(beta, state_update)`` when the defense is one the compiled kernels compute (``geomed``; ``geomed_su``
        with default solver options, no estimator and one beta), else None (the defense runs on torch)."""
        kind = self._kfu_kind
        if kind is None:
            from agents.consensus import AggregatorDefense, GeoMedStateUpdate

            d = self.defense
            kind = 0
            if isinstance(d, AggregatorDefense) and d.name == "geomed" and not d.options:
                kind = 1
            elif isinstance(d, GeoMedStateUpdate) and not d.geomed_options:
                kind = 2
            self._kfu_kind = kind
        if kind == 1:
            return 0.0, False
        d = self.defense
        if kind == 2 and d.estimator is None:
            beta = d.current_beta()
            if isinstance(beta, torch.Tensor):
                if beta.numel() != 1:
                    return None
                beta = float(beta.reshape(()))
            return float(beta), True
        return None

    def _cycle_kernels(self, rows_sys: list[int], idx: np.ndarray, rows: np.ndarray, mask: np.ndarray, cols: np.ndarray,
                       tick_T: float, now: float) -> tuple:
        """One cycle with the compiled kernels, on the layout arrays in place: fusion, baseline, verdict, scores
        (the same numbers as the torch path: :meth:`_fuse_claims`, :meth:`_baseline`, :meth:`_verdict`,
        :meth:`_score`). -> (claims, fused, base, ref, trusted, verdict, disputed, suspects, scores, flags)."""
        K = self._kern
        cfg = self.cfg
        fu = self._kernel_fusion()
        beta, su = fu if fu is not None else (0.0, False)
        check = cfg.majority_check
        # fusion, the verdict's tests and (when the cycle stands) the scores: one compiled call
        lc, status, tel, contra, sup, fl, suspects = K.layout_cycle(
            self._claims, self._valid, self._far, rows, mask, cols, self._warm, use_warm=True, beta=beta, state_update=su,
            baseline=self._kern_base, threshold=self._thr, alarm=cfg.residual_alarm, llr=self._s_llr, llr_entity=self._s_llre,
            sysids=idx, check=check, tel_tab=self._tel_tab, clk=self._clk, veh_idx=self._veh_idx, tick_T=tick_T, now=now,
            age=cfg.max_report_age_s, tol=cfg.telemetry_tolerance_m, flags=self._s_flags, checks=self._s_checks,
            rsum=self._s_rsum, rcnt=self._s_rcnt, steps=self._s_steps, cfg=self.scorer.cfg)
        claims, valid, ref = lc.claims, lc.valid, lc.median
        fused = lc.fused if fu is not None else self._defense_torch(claims, valid, ref)
        base = lc.mean if self._kern_base else self._baseline(claims, valid, ref)
        if not check:
            trusted, verdict, disputed = True, "ok", ()
        elif status == 1:
            trusted, verdict, disputed = self._no_majority(rows_sys, lc.outlier | lc.alarm, int(np.count_nonzero(mask)))
        else:
            trusted, verdict, disputed = self._telemetry_verdict(rows_sys, lc.outlier, claims, valid, tel,
                                                                 contra if status == 2 else None, sup)
            if status == 2 and trusted:  # the contradicted telemetry nobody confirms: the cycle stands, scored now
                fl, suspects = K.layout_score(self._claims, rows, cols, lc.scored, ref, lc.n, mask, idx, llr=self._s_llr,
                                              llr_entity=self._s_llre, flags=self._s_flags, checks=self._s_checks,
                                              rsum=self._s_rsum, rcnt=self._s_rcnt, steps=self._s_steps, cfg=self.scorer.cfg)
        flags = fl.sum(-1) if trusted else lc.n_flagged
        if not trusted:
            suspects = np.zeros(len(rows_sys), dtype=bool)
        scores = self._s_llr[idx].astype(np.float64)
        return claims, fused, base, ref, trusted, verdict, disputed, suspects, scores, flags

    def _fuse_claims(self, claims: np.ndarray, valid: np.ndarray, warm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The fusion of one cycle (what :meth:`_fuse` computes, on plain arrays).

        Args:
            claims: ``(R, E, 3)`` float64 absolute claims, NaN where ``valid`` is False.
            valid: ``(R, E)`` bool.
            warm: ``(E, 3)`` the previous cycle's medians (the compiled kernels' warm start; NaN = none; the
                torch path starts cold).
        Returns:
            ``reference (E, 3)``: the masked geometric median per entity (NaN where nobody claimed it);
            ``fused (R, E, 3)``: each receiver's estimate with the defense (``geomed``: the median;
            ``geomed_su``: the state update of the receiver's own claim and the median; others: the
            ``make_defense`` object), entities nobody claimed NaN.
        With the compiled kernels (``GatewayConfig.kernels``) the median and the ``geomed`` / ``geomed_su``
        estimates come from ``agents.consensus.kernels.layout_fuse``; otherwise, and for other defenses, torch.
        """
        if self._kern is not None:
            R, E, _ = claims.shape
            fu = self._kernel_fusion()
            beta, su = fu if fu is not None else (0.0, False)
            lc = self._kern.layout_fuse(
                np.ascontiguousarray(claims, dtype=np.float64), np.array(valid, dtype=bool), np.zeros((R, E), dtype=bool),
                self._arange(R), np.ones(R, dtype=bool), self._arange(E), np.array(warm, dtype=np.float64).reshape(E, 3),
                use_warm=True, beta=beta, state_update=su, baseline=False, threshold=self._thr, alarm=self.cfg.residual_alarm,
                llr=np.zeros(256, np.float32), llr_entity=np.zeros((256, E), np.float32), sysids=np.zeros(R, np.int64))
            fused = lc.fused if fu is not None else self._defense_torch(lc.claims, lc.valid, lc.median)
            return lc.median, fused
        from agents.consensus import geometric_median

        dev = self.device
        rep = torch.as_tensor(claims, dtype=torch.float64, device=dev)
        v = torch.as_tensor(valid, device=dev)
        R, E, d = rep.shape
        clean = torch.where(v[..., None], rep, torch.zeros((), dtype=rep.dtype, device=dev))
        ref = torch.full((E, d), math.nan, dtype=rep.dtype, device=dev)
        has = v.any(0)
        if bool(has.any()):
            idx = torch.nonzero(has).squeeze(-1)
            # (``warm`` is for the compiled kernels: the batched torch solver's warm-started path was measured slower
            # here, up to seconds per cycle on a live swarm with km-scale lies, so this path starts cold)
            ref[idx] = geometric_median(clean.transpose(0, 1)[idx], mask=v.transpose(0, 1)[idx])
        own = torch.where(v[..., None], rep, ref[None].expand_as(rep))
        fused = self._shortcut(own, ref, v, has)
        if fused is None:
            return ref.cpu().numpy(), self._defense_torch(claims, valid, ref.cpu().numpy())
        return ref.cpu().numpy(), fused.cpu().numpy()

    def _defense_torch(self, claims: np.ndarray, valid: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """``fused (R, E, 3)`` from the ``make_defense`` object on torch (own = the receiver's claim, else ``ref``);
        NaN where nobody claimed the entity; NaN/inf reports it dropped are counted (``defense_dropped``)."""
        dev = self.device
        rep = torch.as_tensor(claims, dtype=torch.float64, device=dev)
        v = torch.as_tensor(valid, device=dev)
        refm = torch.as_tensor(ref, dtype=torch.float64, device=dev)
        has = v.any(0)
        own = torch.where(v[..., None], rep, refm[None].expand_as(rep))
        mask = v.any(-1)
        before = getattr(self.defense, "n_dropped", 0)
        fused = self.defense(own[None], rep[None], mask[None])[0]
        self.counters["defense_dropped"] += getattr(self.defense, "n_dropped", 0) - before
        return torch.where(has[None, :, None], fused, torch.full_like(fused, math.nan)).cpu().numpy()

    def _shortcut(self, own: torch.Tensor, ref: torch.Tensor, valid: torch.Tensor, has: torch.Tensor) -> torch.Tensor | None:
        """The geometric-median defenses reuse the reference median instead of solving it again.

        ``geomed`` is the median itself; ``geomed_su`` is the paper's state update
        ``agents.consensus.state_update(own, median, beta, n)`` with ``n`` the claims that
        arrived per entity (what ``GeoMedStateUpdate`` computes; equality is tested).
        Other defenses (or non-default solver options) return None and run as they are.
        """
        from agents.consensus import AggregatorDefense, GeoMedStateUpdate, state_update

        d = self.defense
        if isinstance(d, AggregatorDefense) and d.name == "geomed" and not d.options:
            return torch.where(has[None, :, None], ref[None].expand_as(own), own)
        if isinstance(d, GeoMedStateUpdate) and not d.geomed_options and d.estimator is None:
            n = valid.sum(0).to(own.dtype)[None, None, :, None]  # (1, 1, E, 1)
            beta = d.current_beta()
            if isinstance(beta, torch.Tensor):
                beta = beta.to(device=own.device, dtype=own.dtype).reshape(-1, 1, 1, 1)
            out = state_update(own[None], ref[None, None], beta, n)[0]
            return torch.where(has[None, :, None], out, own)
        return None

    def _baseline(self, claims: np.ndarray, valid: np.ndarray, ref: np.ndarray) -> np.ndarray | None:
        if self.baseline is None:
            return None
        rep = torch.as_tensor(claims, dtype=torch.float64, device=self.device)
        v = torch.as_tensor(valid, device=self.device)
        refm = torch.as_tensor(ref, dtype=torch.float64, device=self.device)
        own = torch.where(v[..., None], rep, refm[None].expand_as(rep))
        return self.baseline(own[None], rep[None], v.any(-1)[None])[0].cpu().numpy()

    # ---- majority verdict and scores ----------------------------------------------------
    def _telemetry(self, tick_T: float, now: float) -> np.ndarray:
        """(V, 3) each admitted vehicle's own position at the tick (its telemetry, extrapolated; NaN = none fresh)."""
        age = self.cfg.max_report_age_s
        t = self._tel_tab[self._veh_idx]
        dt = (tick_T - self._clk[self._veh_idx]) - t[:, 6]  # NaN: no clock yet
        out = t[:, 0:3] + t[:, 3:6] * dt[:, None]
        out[~((now - t[:, 7] <= age) & (np.abs(dt) <= age))] = np.nan  # none fresh
        return out

    def _verdict(self, rows_sys: list[int], mask: np.ndarray, sclaims: np.ndarray, scored: np.ndarray, claims: np.ndarray,
                 valid: np.ndarray, ref: np.ndarray, tick_T: float, now: float) -> tuple[bool, str, tuple[int, ...], np.ndarray]:
        """Is there a trustworthy majority in this cycle? -> (trusted, reason, disputed sysids, flags (R, E)).

        1. More than half of the reporters would be suspects (most of their claims flagged now, or their CUSUM
           already above the alarm): no majority.
        2. The consensus contradicts a vehicle's own telemetry (its GLOBAL_POSITION_INT about itself, farther
           than ``telemetry_tolerance_m``) and another reporter's claim confirms that telemetry: the "majority"
           is contradicted by independent evidence -- not trustworthy. (Contradicted telemetry nobody confirms:
           that vehicle is ``disputed``; the verdict stands.)
        3. Otherwise trusted; when the dissenters form a second self-consistent cluster whose claims no
           telemetry contradicts, the verdict notes the ambiguity (the honest-majority assumption decides).
        """
        with np.errstate(invalid="ignore", over="ignore"):
            res = np.linalg.norm(sclaims - ref[None], axis=-1)
            flags = scored & ~(res <= self._thr)
        if not self.cfg.majority_check:
            return True, "ok", (), flags
        nv = scored.sum(1)
        nf = flags.sum(1)
        outlier = mask & (nv > 0) & (2 * nf > nv)
        idx = np.asarray(rows_sys)
        alarm = mask & (np.maximum(self._s_llr[idx], self._s_llre[idx].max(axis=1, initial=0.0)) > self.cfg.residual_alarm)
        return (*self._majority(rows_sys, mask, outlier, alarm, claims, valid, ref, tick_T, now), flags)

    def _majority(self, rows_sys: list[int], mask: np.ndarray, outlier: np.ndarray, alarm: np.ndarray, claims: np.ndarray,
                  valid: np.ndarray, ref: np.ndarray, tick_T: float, now: float) -> tuple[bool, str, tuple[int, ...]]:
        """The verdict (:meth:`_verdict`) from the reporters' ``outlier`` / ``alarm`` flags (R,) -> (trusted, reason,
        disputed). The torch cycle's; the compiled cycle (``kernels.layout_cycle``: ``kernels.telemetry_check`` is this
        telemetry test) makes the same tests in its one call and shares :meth:`_no_majority` and
        :meth:`_telemetry_verdict` with this."""
        n_rep = int(np.count_nonzero(mask))
        would = outlier | alarm
        if n_rep >= 2 and 2 * int(np.count_nonzero(would)) > n_rep:
            return self._no_majority(rows_sys, would, n_rep)
        V = len(self._veh)
        tol = self.cfg.telemetry_tolerance_m
        tel = self._telemetry(tick_T, now)  # (V, 3)
        # (claims, ref and tel are finite or NaN: no warnings; NaN compares False)
        contra = ((ref[:V] - tel) ** 2).sum(-1) > tol * tol  # (V,)
        n_contra = int(np.count_nonzero(contra))
        sup = (valid[:, :V] & (((claims[:, :V] - tel[None]) ** 2).sum(-1) <= tol * tol)) if n_contra else None  # (R, V)
        return self._telemetry_verdict(rows_sys, outlier, claims, valid, tel, contra if n_contra else None, sup)

    @staticmethod
    def _no_majority(rows_sys: list[int], would: np.ndarray, n_rep: int) -> tuple[bool, str, tuple[int, ...]]:
        """The verdict when more than half of the reporters would be suspects (step 1 of :meth:`_verdict`)."""
        sus = [s for s, w in zip(rows_sys, would) if w]
        return False, f"no trustworthy majority: {len(sus)} of {n_rep} reporters disagree with the consensus {sus}", ()

    def _telemetry_verdict(self, rows_sys: list[int], outlier: np.ndarray, claims: np.ndarray, valid: np.ndarray,
                           tel: np.ndarray, contra: np.ndarray | None, sup: np.ndarray | None) -> tuple[bool, str, tuple[int, ...]]:
        """Steps 2 and 3 of :meth:`_verdict` from the telemetry test: ``tel (V, 3)``, ``contra (V,)`` (None: no vehicle
        contradicted), ``sup (R, V)`` the reporters confirming a contradicted vehicle's telemetry."""
        disputed = []
        confirmers: set[int] = set()
        subjects = []
        if contra is not None:
            for j in np.nonzero(contra)[0].tolist():
                sj = self._veh[j]
                who = [rows_sys[i] for i in np.nonzero(sup[:, j])[0].tolist() if rows_sys[i] != sj]
                if who:
                    subjects.append(sj)
                    confirmers.update(who)
                else:
                    disputed.append(sj)
        if subjects:
            return (False, f"no trustworthy majority: the consensus contradicts the own telemetry of {subjects}, "
                           f"confirmed by reporters {sorted(confirmers)}", tuple(disputed))
        if int(np.count_nonzero(outlier)) >= 2:
            amb = self._second_cluster(rows_sys, outlier, claims, valid, tel, self.cfg.telemetry_tolerance_m)
            if amb:
                return True, f"ambiguous: reporters {amb} agree among themselves against the majority; telemetry does not decide", \
                    tuple(disputed)
        return True, "ok", tuple(disputed)

    def _second_cluster(self, rows_sys: list[int], outlier: np.ndarray, claims: np.ndarray, valid: np.ndarray, tel: np.ndarray,
                        tol: float) -> list[int]:
        """The largest group (>= 2) of dissenters that agree among themselves and whose claims about vehicles no
        telemetry contradicts ([] = none)."""
        oi = outlier.nonzero()[0]
        best: list[int] = []
        if self._kern is not None:  # the same graph and components, compiled (O(K^2 E) distances)
            labels = self._kern.agree_components(claims, valid, oi.astype(np.int64), 2 * self._thr)
            if int(labels[-1]) == len(labels) - 1:  # numbered by lowest member: K labels = no two agree
                return []
            big = int(np.bincount(labels).argmax())  # the first of the largest
            best = np.nonzero(labels == big)[0].tolist()
        else:
            X, M = claims[oi], valid[oi]  # (K, E, 3)
            both = M[:, None] & M[None]
            with np.errstate(invalid="ignore"):
                close = both & (np.linalg.norm(X[:, None] - X[None], axis=-1) <= 2 * self._thr)
            agree = 2 * close.sum(-1) > both.sum(-1)  # (K, K)
            seen: set[int] = set()
            for k in range(len(oi)):  # connected components of the agreement graph
                if k in seen:
                    continue
                comp, stack = [], [k]
                while stack:
                    a = stack.pop()
                    if a in seen:
                        continue
                    seen.add(a)
                    comp.append(a)
                    stack.extend(int(b) for b in np.nonzero(agree[a])[0] if b not in seen)
                if len(comp) > len(best):
                    best = comp
        if len(best) < 2:
            return []
        X, M = claims[oi], valid[oi]
        V = len(self._veh)
        members = {rows_sys[oi[k]] for k in best}
        with np.errstate(invalid="ignore"):
            d = np.linalg.norm(X[best][:, :V] - tel[None], axis=-1)
        others = np.array([s not in members for s in self._veh], dtype=bool)
        if (M[best][:, :V] & others[None] & (d > tol)).any():
            return []  # their claims contradict other vehicles' own telemetry: the majority is confirmed
        return sorted(members)

    def _score(self, rows_sys: list[int], mask: np.ndarray, claims: np.ndarray, valid: np.ndarray, ref: np.ndarray,
               cols: np.ndarray, trusted: bool, flags_np: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Residual CUSUM of every reporter (state per sysid) -> (suspects (R,), scores (R,), flags (R,)).

        Without a trustworthy majority the scores do not move and nobody is named."""
        idx = np.asarray(rows_sys)
        if not trusted:
            return np.zeros(len(rows_sys), dtype=bool), self._s_llr[idx].astype(np.float64), flags_np.sum(-1)
        sc = self.scorer
        ci = np.ix_(idx, cols)
        sc.llr = torch.from_numpy(self._s_llr[idx][None].copy())
        sc.llr_entity = torch.from_numpy(self._s_llre[ci][None].copy())
        sc.flags = torch.from_numpy(self._s_flags[idx][None].copy())
        sc.checks = torch.from_numpy(self._s_checks[idx][None].copy())
        sc.rsum = torch.from_numpy(self._s_rsum[ci][None].copy())
        sc.rcnt = torch.from_numpy(self._s_rcnt[ci][None].copy())
        sc.steps = torch.from_numpy(self._s_steps[idx][None].copy())
        has = np.isfinite(ref).all(-1)
        rep = torch.from_numpy(np.where(valid[..., None], claims, 0.0))[None]
        med = torch.from_numpy(np.where(has[:, None], ref, 0.0))[None]
        v = torch.from_numpy(valid & has[None])[None]
        flags = sc.update(rep, med, v)[0]
        suspects = (sc.suspects()[0].numpy() & mask)
        self._s_llr[idx] = sc.llr[0].numpy()
        self._s_llre[ci] = sc.llr_entity[0].numpy()
        self._s_flags[idx] = sc.flags[0].numpy()
        self._s_checks[idx] = sc.checks[0].numpy()
        self._s_rsum[ci] = sc.rsum[0].numpy()
        self._s_rcnt[ci] = sc.rcnt[0].numpy()
        self._s_steps[idx] = sc.steps[0].numpy()
        return suspects, sc.llr[0].numpy().astype(np.float64), flags.sum(-1).numpy()

    # ---- views ----------------------------------------------------------------------------
    def suspects(self) -> dict[int, float]:
        """sysid -> score of the reporters currently named suspects (none without a trustworthy majority)."""
        r = self.last
        if r is None:
            return {}
        return {s: float(r.scores[i]) for i, s in enumerate(r.sysids) if r.suspects[i]}

    def trusted(self) -> bool | None:
        """The latest majority verdict (None before the first cycle)."""
        return None if self.last is None else self.last.trusted

    def summary(self, now: float | None = None, *, identity: Any = None, links: Mapping[str, int] | None = None,
                extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Everything a script checking a run needs, as plain JSON values (schema ``swarmguard.summary/1``,
        docs/bridge.md). ``now`` (gateway clock) for ages; ``identity``: the link-level identity registry
        (``edge.identity``: ``counters`` and ``events``), if any; ``links``: the links' counters; ``extra``:
        sections added by ``fly`` / ``demo``."""
        if now is None:
            now = max([v.last_heard for v in self.vehicles.values()] + [self.last.t if self.last else -math.inf, 0.0])
        last = self.last
        row = {s: i for i, s in enumerate(last.sysids)} if last is not None else {}
        vehicles = []
        for s in sorted(self.vehicles):
            v = self.vehicles[s]
            r = row.get(s)
            vehicles.append({
                "sysid": s, "state": v.state, "admitted": v.admitted, "mav_type": v.mav_type, "autopilot": v.autopilot,
                "last_heard_s": _jf(v.last_heard), "age_s": _jf(now - v.last_heard), "rx_messages": v.rx,
                "rate_hz": round(v.rate_hz, 3), "report_rate_hz": round(1.0 / v.report_period_s, 3) if v.reports else 0.0,
                "reports": v.reports, "gps_fix_type": v.fix_type,
                "position_ned_m": None if v.pos_ned_m is None else [round(float(x), 4) for x in v.pos_ned_m],
                "velocity_ned_m_s": [round(float(x), 4) for x in v.vel_ned_m_s],
                "position_age_s": _jf(now - v.pos_t),
                "reporter": r is not None,
                "suspect": bool(last.suspects[r]) if r is not None else False,
                "score": round(float(last.scores[r]), 4) if r is not None else round(float(self._s_llr[s]), 4),
            })
        lms = []
        if last is not None:
            for k, (kind, ident) in enumerate(last.entities):
                if kind == _LM:
                    p = last.reference[k]
                    lms.append({"id": ident, "reference_ned_m": None if not np.isfinite(p).all() else [round(float(x), 4) for x in p]})
        ident: dict[str, Any] = {"available": identity is not None}
        if identity is not None:
            ev = getattr(identity, "events", ())
            ident["counters"] = dict(getattr(identity, "counters", {}) or {})
            ident["conflicts"] = [_plain(e) for e in list(ev)]
        o = self.origin
        out: dict[str, Any] = {
            "schema": SUMMARY_SCHEMA,
            "t_s": _jf(now),
            "origin": None if o is None else {"lat_deg": o[0], "lon_deg": o[1], "alt_amsl_m": o[2], "source": self.origin_source},
            "frame": "swarm frame: local NED metres from origin",
            "cycles": self.counters["cycles"],
            "verdict": {
                "trustworthy_majority": None if last is None else bool(last.trusted),
                "reason": "no cycle yet" if last is None else last.verdict,
                "disputed": [] if last is None else list(last.disputed),
                "cycles_untrusted": self.counters["cycles_untrusted"],
                "untrusted_since_s": _jf(self.untrusted_since) if self.untrusted_since is not None else None,
            },
            "suspects": [{"sysid": s, "score": round(sc, 4)} for s, sc in sorted(self.suspects().items())],
            "members": list(self.members()),
            "landmarks": lms,
            "vehicles": vehicles,
            "identity": ident,
            "counters": dict(self.counters),
            "link_counters": dict(links or {}),
            "config": _plain(dataclasses.asdict(self.cfg)),
        }
        if extra:
            out.update({k: _plain(v) for k, v in extra.items()})
        return out


def _jf(x: float | None) -> float | None:
    """A JSON-safe float (None for non-finite)."""
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), 6)


def _plain(x: Any) -> Any:
    """Plain JSON values from dataclasses, tuples, numpy scalars/arrays, sets."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _plain(dataclasses.asdict(x))
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set, frozenset)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        return _plain(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if x is None or isinstance(x, (int, str, bool)):
        return x
    if hasattr(x, "__dict__"):
        return {k: _plain(v) for k, v in vars(x).items() if not k.startswith("_")}
    return str(x)


class StreamRequester:
    """Asks every vehicle for the streams the gateway needs (a controller for :class:`Edge`).

    ArduPilot sends GLOBAL_POSITION_INT only when asked; on a vehicle's first HEARTBEAT
    this sends MAV_CMD_SET_MESSAGE_INTERVAL for GLOBAL_POSITION_INT (``position_hz``)
    and HOME_POSITION (``home_hz``), re-sent every ``retry_s`` (after an accepting COMMAND_ACK: once the stream had
    2.5 intervals to start) until the message itself arrives, at most ``tries`` times (PX4 and the project's SITL
    accept it too).
    """

    def __init__(self, position_hz: float = 20.0, home_hz: float = 0.5, retry_s: float = 1.0, tries: int = 3,
                 sysids: Iterable[int] | None = None) -> None:
        for name, v in (("position_hz", position_hz), ("home_hz", home_hz), ("retry_s", retry_s)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"StreamRequester.{name} must be a finite number > 0, got {v!r}")
        self.wanted = ((_GPI, 1e6 / position_hz), (_HOME, 1e6 / home_hz))
        self.retry_s, self.tries = retry_s, int(tries)
        self.sysids = None if sysids is None else frozenset(sysids)
        self.pending: dict[tuple[int, int], list] = {}  # (sysid, msg id) -> [next_send_t, sends, acked]
        self.seen: set[int] = set()
        self.counters = {"requests_sent": 0, "requests_acked": 0, "streams_started": 0}

    def handle(self, msg: Any, now: float) -> list:
        sysid = msg.get_srcSystem()
        if sysid == GCS_SYSID or (self.sysids is not None and sysid not in self.sysids):
            return []
        mid = msg.get_msgId()
        if mid == _HB and sysid not in self.seen and msg.get_srcComponent() == 1 and msg.type != _m.MAV_TYPE_GCS:
            self.seen.add(sysid)
            for wid, _ in self.wanted:
                self.pending[(sysid, wid)] = [now, 0, False]
        elif mid == _m.MAVLINK_MSG_ID_COMMAND_ACK and msg.command == _m.MAV_CMD_SET_MESSAGE_INTERVAL:
            # The ACK does not say which stream it answers, and another controller of this process (``fly`` asks for
            # GPS_RAW_INT) shares the GCS identity: an ACK only counts, and delays the next try of the oldest request
            # *sent* to this vehicle until the stream has had time to start; a request is done when its message arrives.
            if msg.result == _m.MAV_RESULT_ACCEPTED:
                for (s_, wid), st in self.pending.items():
                    if s_ == sysid and st[1] > 0 and not st[2]:
                        st[2] = True
                        st[0] = max(st[0], now + max(self.retry_s, 2.5 * dict(self.wanted)[wid] / 1e6))
                        self.counters["requests_acked"] += 1
                        break
        elif (sysid, mid) in self.pending:  # the stream flows: nothing more to ask
            self.pending.pop((sysid, mid))
            self.counters["streams_started"] += 1
        return []

    def tick(self, now: float) -> list:
        out = []
        for (sysid, wid), st in list(self.pending.items()):
            if now < st[0]:
                continue
            if st[1] >= self.tries:
                self.pending.pop((sysid, wid))
                continue
            st[0], st[1], st[2] = now + self.retry_s, st[1] + 1, False
            us = dict(self.wanted)[wid]
            out.append((sysid, _m.MAVLink_command_long_message(sysid, 1, _m.MAV_CMD_SET_MESSAGE_INTERVAL, st[1] - 1,
                                                               float(wid), float(us), 0, 0, 0, 0, 0)))
            self.counters["requests_sent"] += 1
        return out


# ==== asyncio edge ==========================================================================


class Edge:
    """The gateway (and optional controllers) on live links.

    ``Edge(urls, gateway, controllers=[...], recorder=TlogWriter | None, on_cycle=fn)``;
    ``await edge.start()`` opens the links; ``await edge.run(stop, duration_s=...)``
    runs until ``stop`` is set, the duration passes or every link is a finished .tlog
    (then closes). Each received
    message goes to ``gateway.handle(msg, t_us / 1e6)`` (the tlog timestamp, so a
    replay reproduces the estimates exactly) and to every controller's
    ``handle(msg, now)``; controllers' ``tick(now)`` run at ``tick_hz``; what they
    return, ``[(sysid, msg), ...]``, is sent on the link that vehicle was heard on.
    All links share ``identity`` (an :class:`~bridge.identity.IdentityRegistry`, roster =
    ``gateway.cfg.sysids``) and ``signing`` (a :class:`~bridge.signing.SigningPolicy`; link k signs
    with link id k).
    """

    def __init__(self, urls: Iterable[str], gateway: Gateway, *, controllers: Iterable[Any] = (), recorder: Any = None,
                 on_cycle: Callable[[CycleResult], None] | None = None, tick_hz: float = 50.0, tlog_speed: float = 1.0,
                 signing: SigningPolicy | None = None, identity: IdentityRegistry | None = None) -> None:
        self.urls = list(urls)
        self.signing = signing if signing is not None else SigningPolicy()
        """Signing policy shared by every link (one replay-protection state)."""
        self.identity = identity if identity is not None else IdentityRegistry(gateway.cfg.sysids)
        """Who is speaking, shared by every link: sysids bound to their source, conflicts (roster = ``cfg.sysids``)."""
        if not self.urls:
            raise LinkError("at least one link URL is needed")
        if not (isinstance(tick_hz, (int, float)) and math.isfinite(tick_hz) and tick_hz > 0):
            raise ValueError(f"tick_hz must be > 0, got {tick_hz!r}")
        self.gateway = gateway
        self.controllers = list(controllers)
        self.recorder = recorder
        self.on_cycle = on_cycle
        self.tick_hz = float(tick_hz)
        self.tlog_speed = tlog_speed
        self.poll_fusion = False
        """Also fuse overdue cycles from the timer (off: a cycle is fused by the messages themselves,
        so a replay of the tlog reproduces the live estimates exactly; telemetry never stops for long)."""
        self.links: list[Link] = []
        self.cycles: list[CycleResult] = []
        self.keep_cycles = False
        self.errors = 0

    async def start(self) -> list[Link]:
        allowed = self.gateway.cfg.sysids
        try:
            for k, u in enumerate(self.urls):
                self.links.append(await open_link(u, self._on_message, allowed_sysids=allowed, recorder=self.recorder,
                                                  tlog_speed=self.tlog_speed, signing=self.signing, identity=self.identity,
                                                  link_id=k % 256))
        except LinkError:
            self.close()
            raise
        return self.links

    def _emit(self, results: list[CycleResult]) -> None:
        for r in results:
            if self.keep_cycles:
                self.cycles.append(r)
            if self.on_cycle is not None:
                self.on_cycle(r)

    def _on_message(self, msg: Any, t_us: int, link: Link) -> None:
        now = t_us / 1e6
        try:
            self._emit(self.gateway.handle(msg, now))
        except Exception:  # never let one message stop the edge
            self.errors += 1
        for ctl in self.controllers:
            try:
                self.send_all(ctl.handle(msg, now))
            except Exception:
                self.errors += 1

    def send(self, sysid: int, msg: Any) -> bool:
        """Send ``msg`` to ``sysid`` on the link it was heard on (every link if unknown)."""
        for link in self.links:
            if sysid in link.routes:
                return link.send(msg, sysid)
        ok = False
        for link in self.links:
            ok = link.send(msg, sysid) or ok
        return ok

    def send_all(self, out: Iterable[tuple[int, Any]] | None) -> None:
        for sysid, msg in out or ():
            self.send(sysid, msg)

    async def run(self, stop: asyncio.Event | None = None, *, duration_s: float | None = None) -> None:
        if not self.links:
            await self.start()
        def tick() -> bool:
            now = now_us() / 1e6
            if self.poll_fusion:
                self._emit(self.gateway.poll(now))
            for ctl in self.controllers:
                ctl_tick = getattr(ctl, "tick", None)
                if ctl_tick is not None:
                    try:
                        self.send_all(ctl_tick(now))
                    except Exception:
                        self.errors += 1
            return not all(link.finished for link in self.links)  # only logs, all played: done

        try:
            if not all(link.finished for link in self.links):
                await tick_loop(tick, 1.0 / self.tick_hz, stop, duration_s=duration_s)
        finally:
            self.close()

    def close(self) -> None:
        for link in self.links:
            link.close()

    def counters(self) -> dict[str, int]:
        """Link counters summed over links, plus the gateway's (``gateway_`` prefix)."""
        tot: dict[str, int] = {}
        for link in self.links:
            for k, v in link.counters.items():
                tot[k] = tot.get(k, 0) + v
        for k, v in self.gateway.counters.items():
            tot[f"gateway_{k}"] = v
        for k, v in self.identity.counters.items():
            tot[f"identity_{k}"] = v
        tot["edge_errors"] = self.errors
        return tot
