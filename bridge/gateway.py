"""The consensus gateway: fuse the swarm's SWARM_PEER_REPORTs into robust per-vehicle estimates.

:class:`Gateway` is a plain class driven by ``handle(msg, now) -> [CycleResult]``
(tests and :mod:`bridge.replay` drive it without sockets); :class:`Edge` is its
asyncio edge over :mod:`bridge.links`.

What it does, message by message:

- tracks every vehicle's own position in one common frame, **the swarm frame:
  local NED metres from** ``origin`` (lat, lon, alt AMSL; default the first
  HOME_POSITION or GLOBAL_POSITION_INT heard), from
  GLOBAL_POSITION_INT (preferred) or LOCAL_POSITION_NED + that vehicle's
  HOME_POSITION (each vehicle's local frame has its own origin);
- reassembles each vehicle's report cycle (SWARM_PEER_REPORT chunks with the same
  ``time_boot_ms``) and turns every offset into an absolute claim: the reporter's
  own position, extrapolated to the report's ``time_boot_ms`` with its velocity,
  plus the offset;
- fuses a cycle when every active reporter has delivered a new report (or
  ``cycle_timeout_s`` after the cycle's first one): for every entity (vehicles by
  sysid, then landmarks by index) all reporters' claims go through the defense
  (``agents.consensus.make_defense(defense)``: geometric median, state update,
  any aggregator), which gives each *receiving* vehicle its fused estimate
  (the state update mixes in the receiver's own claim). Reports older than
  ``max_report_age_s`` are masked out; missing entities are NaN (dropped by the
  defenses). A ``baseline`` fusion (plain mean) runs on the same reports;
- scores reporters with the residual (Lemma 1) CUSUM of
  ``agents.consensus.ResidualScorer`` against the geometric median: ``suspects``
  and their scores.

Everything is float64 torch on ``device`` with the batch dimension first
(B = 1 swarm, R reporters, E entities, d = 3).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from bridge.identity import IdentityRegistry
from bridge.links import GCS_SYSID, Link, LinkError, dialect, now_us, open_link
from bridge.signing import SigningPolicy

__all__ = ["CycleResult", "Edge", "Gateway", "GatewayConfig", "StreamRequester", "VehicleState", "config_from_dict",
           "gateway_config_from_dict", "entity_name"]

_m = dialect()
_PEER = _m.MAVLINK_MSG_ID_SWARM_PEER_REPORT
_GPI = _m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_LPN = _m.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_HOME = _m.MAVLINK_MSG_ID_HOME_POSITION
_HB = _m.MAVLINK_MSG_ID_HEARTBEAT
_VEH = _m.SWARM_ENTITY_VEHICLE
_LM = _m.SWARM_ENTITY_LANDMARK

GATEWAY_COUNTERS = (
    "messages",
    "positions",
    "report_chunks",
    "reports_complete",
    "reports_superseded",
    "reports_bad_chunk",
    "reports_no_own_position",
    "report_entries_unknown_entity",
    "cycles",
    "cycles_by_timeout",
    "stale_reports_masked",
    "defense_dropped",
)


def _pos_num(name: str, v: Any, low: float | None = 0.0, strict: bool = True) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"GatewayConfig.{name} must be a finite number, got {v!r}")
    if low is not None and (v < low or (strict and v == low)):
        raise ValueError(f"GatewayConfig.{name} must be {'>' if strict else '>='} {low}, got {v!r}")
    return float(v)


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
    """A reporter's last report older than this (gateway clock, s) is masked out of the fusion."""
    cycle_timeout_s: float = 0.05
    """Fuse this long after a cycle's first new report even if some active reporters have not reported."""
    active_age_s: float = 2.0
    """A vehicle heard within this many seconds counts as active (the cycle waits for it)."""
    sysids: tuple[int, ...] | None = None
    """Vehicle sysids accepted; None = any (except the bridge's own 255)."""
    max_landmarks: int = 256
    """Landmark ids >= this in a report are dropped and counted."""
    origin: tuple[float, float, float] | None = None
    """Swarm-frame origin (lat_deg, lon_deg, alt_amsl_m); None = the first HOME_POSITION or GLOBAL_POSITION_INT heard."""
    residual_noise_m: float = 0.0
    """Std-dev (m) of honest reporters' sensing noise, for the residual threshold."""
    residual_r_min_m: float = 0.5
    """Floor on the residual radius (m): telemetry quantisation and timing jitter."""
    residual_alarm: float = 6.9
    """CUSUM level (nats) above which a reporter is named a suspect."""
    device: str = "cpu"
    """Torch device of the fusion."""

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
        _pos_num("max_report_age_s", self.max_report_age_s)
        _pos_num("cycle_timeout_s", self.cycle_timeout_s)
        _pos_num("active_age_s", self.active_age_s)
        _pos_num("residual_noise_m", self.residual_noise_m, strict=False)
        _pos_num("residual_r_min_m", self.residual_r_min_m)
        _pos_num("residual_alarm", self.residual_alarm)
        if self.sysids is not None:
            ids = tuple(self.sysids)
            if not ids or not all(isinstance(s, int) and not isinstance(s, bool) and 1 <= s <= 254 for s in ids):
                raise ValueError(f"GatewayConfig.sysids must be sysids in 1..254, got {self.sysids!r}")
            object.__setattr__(self, "sysids", tuple(sorted(set(ids))))
        if isinstance(self.max_landmarks, bool) or not isinstance(self.max_landmarks, int) or not 0 <= self.max_landmarks <= 65535:
            raise ValueError(f"GatewayConfig.max_landmarks must be an int in 0..65535, got {self.max_landmarks!r}")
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


@dataclass
class VehicleState:
    """What the gateway knows of one vehicle (swarm frame, NED metres)."""

    sysid: int
    pos_ned_m: np.ndarray | None = None
    """(3,) last position."""
    vel_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """(3,) last velocity."""
    pos_boot_ms: int = 0
    """time_boot_ms of the last position."""
    pos_t: float = -math.inf
    """Gateway clock (s) of the last position."""
    gpi_t: float = -math.inf
    """Gateway clock of the last GLOBAL_POSITION_INT."""
    home_geo: tuple[float, float, float] | None = None
    """(lat, lon, alt AMSL) of its HOME_POSITION."""
    home_local: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """HOME_POSITION x, y, z (home in its local frame)."""
    last_seen: float = -math.inf
    autopilot: int | None = None
    base_mode: int = 0
    custom_mode: int = 0
    # report reassembly: kind -> [time_boot_ms, n_chunks, {chunk: msg}]
    pending: dict = field(default_factory=dict)
    # completed reports: kind -> (t_recv, time_boot_ms, ids (k,) int, abs (k, 3))
    reports: dict = field(default_factory=dict)
    new_kinds: set = field(default_factory=set)
    kinds_seen: set = field(default_factory=set)


@dataclass
class CycleResult:
    """One fused report cycle. R reporters (= receivers), E entities, NED metres in the swarm frame."""

    t: float
    """Gateway clock (s) of the fusion."""
    time_boot_ms: int
    """Latest report time_boot_ms in the cycle (the SITL stamps a cycle with one value)."""
    sysids: tuple[int, ...]
    """(R,) reporter/receiver sysids, ascending."""
    entities: tuple[tuple[int, int], ...]
    """(E,) entity keys ``(kind, id)``: vehicles (kind 0, sysid) then landmarks (kind 1, index)."""
    reports: np.ndarray
    """(R, E, 3) absolute claims (NaN = not reported / stale)."""
    fused: np.ndarray
    """(R, E, 3) each receiver's fused estimate (defense)."""
    baseline: np.ndarray | None
    """(R, E, 3) the baseline fusion of the same reports, or None."""
    reference: np.ndarray
    """(E, 3) geometric median of the valid claims (the residual reference)."""
    suspects: np.ndarray
    """(R,) bool, reporters whose residual CUSUM is above the alarm."""
    scores: np.ndarray
    """(R,) residual CUSUM (nats)."""
    flags: np.ndarray
    """(R,) entities flagged in this cycle per reporter."""
    mask: np.ndarray
    """(R,) bool, reporters that took part."""
    own_pos: np.ndarray
    """(R, 3) each vehicle's own position (telemetry)."""
    own_vel: np.ndarray
    """(R, 3) each vehicle's own velocity (telemetry)."""

    def entity_index(self) -> dict[tuple[int, int], int]:
        return {k: i for i, k in enumerate(self.entities)}


class Gateway:
    """The socket-free consensus gateway (see module docstring).

    ``handle(msg, now)`` -> list of :class:`CycleResult` fused at this message
    (usually empty); ``poll(now)`` fuses an overdue cycle without a message.
    Attributes: ``vehicles`` (sysid -> :class:`VehicleState`), ``last`` (the
    latest CycleResult), ``counters``, ``origin``.
    """

    def __init__(self, cfg: GatewayConfig | None = None) -> None:
        from agents.consensus import ResidualConfig, ResidualScorer, make_defense

        self.cfg = cfg or GatewayConfig()
        c = self.cfg
        self.device = torch.device(c.device)
        self.defense = make_defense(c.defense, **c.defense_params)
        self.baseline = make_defense(c.baseline) if c.baseline is not None else None
        self.scorer = ResidualScorer(ResidualConfig(sensor_noise=c.residual_noise_m, r_min=c.residual_r_min_m, alarm=c.residual_alarm))
        self.allowed = None if c.sysids is None else frozenset(c.sysids)
        self.origin: tuple[float, float, float] | None = c.origin
        self.vehicles: dict[int, VehicleState] = {}
        self.counters = dict.fromkeys(GATEWAY_COUNTERS, 0)
        self.last: CycleResult | None = None
        self.cycle_open_t: float | None = None
        self._layout: tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]] | None = None
        self._veh_col = np.full(256, -1, dtype=np.int64)
        self._lm_col = np.full(65536, -1, dtype=np.int64)
        self._score_sysids: tuple[int, ...] = ()

    # ---- helpers --------------------------------------------------------------------
    def _vehicle(self, sysid: int) -> VehicleState | None:
        if sysid == GCS_SYSID or (self.allowed is not None and sysid not in self.allowed) or not 1 <= sysid <= 254:
            return None
        v = self.vehicles.get(sysid)
        if v is None:
            v = self.vehicles[sysid] = VehicleState(sysid)
        return v

    def _to_ned(self, lat: float, lon: float, alt: float) -> np.ndarray:
        from sim.sitl.geo import geodetic_to_ned

        assert self.origin is not None
        return np.array(geodetic_to_ned(lat, lon, alt, *self.origin), dtype=np.float64)

    # ---- messages ---------------------------------------------------------------------
    def handle(self, msg: Any, now: float) -> list[CycleResult]:
        """One decoded message received at gateway time ``now`` (s); returns the cycles fused now."""
        self.counters["messages"] += 1
        out: list[CycleResult] = []
        if self.cycle_open_t is not None and now - self.cycle_open_t >= self.cfg.cycle_timeout_s:
            self.counters["cycles_by_timeout"] += 1
            out.extend(self._fuse(now))
        try:
            sysid = msg.get_srcSystem()
            mid = msg.get_msgId()
        except Exception:
            return out
        v = self._vehicle(sysid)
        if v is None:
            return out
        v.last_seen = now
        if mid == _PEER:
            if self._peer(v, msg, now):
                if self.cycle_open_t is None:
                    self.cycle_open_t = now
                if self._all_reported(now):
                    out.extend(self._fuse(now))
        elif mid == _GPI:
            if self.origin is None:
                self.origin = (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            v.pos_ned_m = self._to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            v.vel_ned_m_s = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64) * 0.01
            v.pos_boot_ms, v.pos_t, v.gpi_t = msg.time_boot_ms, now, now
            self.counters["positions"] += 1
        elif mid == _LPN:
            if v.home_geo is not None and self.origin is not None and now - v.gpi_t > self.cfg.max_report_age_s:
                base = self._to_ned(*v.home_geo) - np.asarray(v.home_local)
                v.pos_ned_m = base + np.array([msg.x, msg.y, msg.z], dtype=np.float64)
                v.vel_ned_m_s = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
                v.pos_boot_ms, v.pos_t = msg.time_boot_ms, now
                self.counters["positions"] += 1
        elif mid == _HOME:
            v.home_geo = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            v.home_local = (float(msg.x), float(msg.y), float(msg.z))
            if self.origin is None:
                self.origin = v.home_geo
        elif mid == _HB:
            v.autopilot, v.base_mode, v.custom_mode = msg.autopilot, msg.base_mode, msg.custom_mode
        return out

    def poll(self, now: float) -> list[CycleResult]:
        """Fuse the open cycle if it is overdue (call from a timer when traffic may stop)."""
        if self.cycle_open_t is not None and now - self.cycle_open_t >= self.cfg.cycle_timeout_s:
            self.counters["cycles_by_timeout"] += 1
            return self._fuse(now)
        return []

    def _peer(self, v: VehicleState, msg: Any, now: float) -> bool:
        """Reassemble chunks; returns True when a (vehicle, kind) report completed."""
        c = self.counters
        c["report_chunks"] += 1
        kind, chunk, n_chunks, count = msg.entity_kind, msg.chunk, msg.n_chunks, msg.count
        if kind not in (_VEH, _LM) or n_chunks < 1 or chunk >= n_chunks or count > 16:
            c["reports_bad_chunk"] += 1
            return False
        pend = v.pending.get(kind)
        if pend is None or pend[0] != msg.time_boot_ms or pend[1] != n_chunks:
            if pend is not None and pend[2]:
                c["reports_superseded"] += 1
            pend = v.pending[kind] = [msg.time_boot_ms, n_chunks, {}]
        pend[2][chunk] = msg
        if len(pend[2]) < n_chunks:
            return False
        del v.pending[kind]
        if v.pos_ned_m is None or now - v.pos_t > self.cfg.max_report_age_s:
            c["reports_no_own_position"] += 1
            return False
        tb = pend[0]
        ids, rel = [], []
        for k in range(n_chunks):
            mm = pend[2][k]
            n = mm.count
            ids.extend(mm.ids[:n])
            rel.append(np.stack([mm.north_m[:n], mm.east_m[:n], mm.down_m[:n]], axis=-1) if n else np.zeros((0, 3)))
        rel_a = np.concatenate(rel, axis=0).astype(np.float64) if rel else np.zeros((0, 3))
        dt = (tb - v.pos_boot_ms) * 1e-3
        if abs(dt) > self.cfg.max_report_age_s:
            dt = 0.0
        own = v.pos_ned_m + v.vel_ned_m_s * dt
        v.reports[kind] = (now, tb, np.asarray(ids, dtype=np.int64), own[None, :] + rel_a)
        v.new_kinds.add(kind)
        v.kinds_seen.add(kind)
        c["reports_complete"] += 1
        return True

    def _all_reported(self, now: float) -> bool:
        for v in self.vehicles.values():
            if now - v.last_seen > self.cfg.active_age_s or not v.kinds_seen:
                continue
            if not v.kinds_seen <= v.new_kinds:
                return False
        return True

    # ---- fusion -------------------------------------------------------------------------
    def _relayout(self, veh: tuple[int, ...], lms: tuple[int, ...]) -> None:
        self._veh_col[:] = -1
        self._lm_col[:] = -1
        self._veh_col[list(veh)] = np.arange(len(veh))
        if lms:
            self._lm_col[list(lms)] = len(veh) + np.arange(len(lms))

    def _fuse(self, now: float) -> list[CycleResult]:
        self.cycle_open_t = None
        c = self.counters
        cfg = self.cfg
        reporters = tuple(sorted(s for s, v in self.vehicles.items() if v.reports))
        for v in self.vehicles.values():
            v.new_kinds.clear()
        if not reporters:
            return []
        # entity layout: known vehicles (with a position or reports) + landmarks ever reported
        veh = tuple(sorted(s for s, v in self.vehicles.items() if v.pos_ned_m is not None or v.reports))
        lm_ids: set[int] = set()
        for s in reporters:
            r = self.vehicles[s].reports.get(_LM)
            if r is not None:
                lm_ids.update(int(i) for i in r[2][r[2] < cfg.max_landmarks])
        if self._layout is not None:
            lm_ids.update(self._layout[1])
        lms = tuple(sorted(lm_ids))
        if self._layout is None or self._layout[0] != veh or self._layout[1] != lms:
            self._relayout(veh, lms)
            self._layout = (veh, lms, reporters)
        R, E = len(reporters), len(veh) + len(lms)
        reports = np.full((R, E, 3), np.nan)
        tb_max = 0
        for ri, s in enumerate(reporters):
            for kind, (t_recv, tb, ids, absp) in self.vehicles[s].reports.items():
                if now - t_recv > cfg.max_report_age_s:
                    c["stale_reports_masked"] += 1
                    continue
                tb_max = max(tb_max, tb)
                if kind == _VEH:
                    cols = np.where(ids < 256, self._veh_col[np.clip(ids, 0, 255)], -1)
                else:
                    cols = np.where(ids < cfg.max_landmarks, self._lm_col[np.clip(ids, 0, 65535)], -1)
                ok = cols >= 0
                if not ok.all():
                    c["report_entries_unknown_entity"] += int((~ok).sum())
                reports[ri, cols[ok]] = absp[ok]
        own_pos = np.stack([self.vehicles[s].pos_ned_m for s in reporters])
        own_vel = np.stack([self.vehicles[s].vel_ned_m_s for s in reporters])
        res = self._fuse_arrays(reports)
        c["cycles"] += 1
        entities = tuple((_VEH, s) for s in veh) + tuple((_LM, i) for i in lms)
        out = CycleResult(now, tb_max, reporters, entities, reports, *res, own_pos=own_pos, own_vel=own_vel)
        self.last = out
        return [out]

    def _fuse_arrays(self, reports_np: np.ndarray) -> tuple:
        """(R, E, 3) claims -> fused, baseline, reference, suspects, scores, flags, mask."""
        from agents.consensus import geometric_median

        dev = self.device
        rep = torch.as_tensor(reports_np, dtype=torch.float64, device=dev)  # (R, E, 3)
        R, E, d = rep.shape
        valid = torch.isfinite(rep).all(-1)  # (R, E)
        mask = valid.any(-1)  # (R,)
        clean = torch.where(valid[..., None], rep, torch.zeros((), dtype=rep.dtype, device=dev))
        # residual reference: geometric median per entity with at least one claim
        ref = torch.full((E, d), math.nan, dtype=rep.dtype, device=dev)
        has = valid.any(0)  # (E,)
        if bool(has.any()):
            idx = torch.nonzero(has).squeeze(-1)
            ref[idx] = geometric_median(clean.transpose(0, 1)[idx], mask=valid.transpose(0, 1)[idx])
        # scores, per reporter slot; reset when the reporter set changes
        sysids = self._layout[2] if self._layout else ()
        if sysids != self._score_sysids:
            self.scorer = type(self.scorer)(self.scorer.cfg)
            self._score_sysids = sysids
        ref_c = torch.where(has[:, None], ref, torch.zeros_like(ref))
        flags = self.scorer.update(clean[None], ref_c[None], (valid & has[None])[None])[0]  # (R, E)
        suspects = self.scorer.suspects()[0] & mask
        scores = self.scorer.llr[0].to(torch.float64)
        own = torch.where(valid[..., None], rep, ref[None].expand_as(rep))
        own_b = own[None]
        fused = self._shortcut(own, ref, valid, has)
        if fused is None:
            before = self.defense.n_dropped
            fused = self.defense(own_b, rep[None], mask[None])[0]
            self.counters["defense_dropped"] += self.defense.n_dropped - before
        base = self.baseline(own_b, rep[None], mask[None])[0].cpu().numpy() if self.baseline is not None else None
        return (fused.cpu().numpy(), base, ref.cpu().numpy(), suspects.cpu().numpy(), scores.cpu().numpy(),
                flags.sum(-1).cpu().numpy(), mask.cpu().numpy())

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

    # ---- views ----------------------------------------------------------------------------
    def suspects(self) -> dict[int, float]:
        """sysid -> score of the reporters currently named suspects."""
        r = self.last
        if r is None:
            return {}
        return {s: float(r.scores[i]) for i, s in enumerate(r.sysids) if r.suspects[i]}


class StreamRequester:
    """Asks every vehicle for the streams the gateway needs (a controller for :class:`Edge`).

    ArduPilot sends GLOBAL_POSITION_INT only when asked; on a vehicle's first HEARTBEAT
    this sends MAV_CMD_SET_MESSAGE_INTERVAL for GLOBAL_POSITION_INT (``position_hz``)
    and HOME_POSITION (``home_hz``), re-sent every ``retry_s`` until a COMMAND_ACK
    accepts it, at most ``tries`` times (PX4 and the project's SITL accept it too).
    """

    def __init__(self, position_hz: float = 20.0, home_hz: float = 0.5, retry_s: float = 1.0, tries: int = 3,
                 sysids: Iterable[int] | None = None) -> None:
        for name, v in (("position_hz", position_hz), ("home_hz", home_hz), ("retry_s", retry_s)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"StreamRequester.{name} must be a finite number > 0, got {v!r}")
        self.wanted = ((_GPI, 1e6 / position_hz), (_HOME, 1e6 / home_hz))
        self.retry_s, self.tries = retry_s, int(tries)
        self.sysids = None if sysids is None else frozenset(sysids)
        self.pending: dict[tuple[int, int], list] = {}  # (sysid, msg id) -> [next_send_t, sends]
        self.seen: set[int] = set()
        self.counters = {"requests_sent": 0, "requests_acked": 0}

    def handle(self, msg: Any, now: float) -> list:
        sysid = msg.get_srcSystem()
        if sysid == GCS_SYSID or (self.sysids is not None and sysid not in self.sysids):
            return []
        mid = msg.get_msgId()
        if mid == _HB and sysid not in self.seen and msg.get_srcComponent() == 1 and msg.type != _m.MAV_TYPE_GCS:
            self.seen.add(sysid)
            for wid, _ in self.wanted:
                self.pending[(sysid, wid)] = [now, 0]
        elif mid == _m.MAVLINK_MSG_ID_COMMAND_ACK and msg.command == _m.MAV_CMD_SET_MESSAGE_INTERVAL:
            if msg.result == _m.MAV_RESULT_ACCEPTED:
                for key in [k for k in self.pending if k[0] == sysid]:
                    # the ACK does not say which stream: accept the oldest pending one
                    self.pending.pop(key)
                    self.counters["requests_acked"] += 1
                    break
        return []

    def tick(self, now: float) -> list:
        out = []
        for (sysid, wid), st in list(self.pending.items()):
            if now < st[0]:
                continue
            if st[1] >= self.tries:
                self.pending.pop((sysid, wid))
                continue
            st[0], st[1] = now + self.retry_s, st[1] + 1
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
        stop = stop or asyncio.Event()
        period = 1.0 / self.tick_hz
        t_end = None if duration_s is None else time.monotonic() + duration_s
        try:
            while not stop.is_set():
                if t_end is not None and time.monotonic() >= t_end:
                    break
                if all(link.finished for link in self.links):  # only logs, all played
                    break
                try:
                    await asyncio.wait_for(stop.wait(), timeout=period)
                    break
                except asyncio.TimeoutError:
                    pass
                now = now_us() / 1e6
                if self.poll_fusion:
                    self._emit(self.gateway.poll(now))
                for ctl in self.controllers:
                    tick = getattr(ctl, "tick", None)
                    if tick is not None:
                        try:
                            self.send_all(tick(now))
                        except Exception:
                            self.errors += 1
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
