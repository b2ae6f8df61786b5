"""Per-vehicle link faults of the SITL: packet loss, latency and jitter, duplication, reordering and
scheduled outages, seeded and reproducible (``--link-fault``, ``SitlConfig.link_faults``).

A fault acts on MAVLink packets (not datagrams) at the SITL's network edge, in the directions it
names: ``tx`` (vehicle -> ground), ``rx`` (ground -> vehicle) or ``both``. Times are simulated
seconds/milliseconds (as every SITL timeout and rate), so a run at ``--speedup 2`` has the same
faults per simulated second. For every packet the channel draws the same five uniforms from its
own ``random.Random`` (seeded with the fault's ``seed``, the vehicle's sysid and the direction),
whatever the outcome, so a run with the same seed and the same packet sequence makes the same
decisions:

- inside an outage window ``[start, start + duration)`` (seconds since the SITL started) every
  packet is dropped;
- else lost with probability ``loss_pct`` / 100;
- else delayed by ``latency_ms + U(0, jitter_ms)`` (later packets may overtake an earlier one
  when the jitter exceeds their spacing);
- with probability ``reorder_pct`` / 100 held back ``reorder_ms`` more, so the packets after it
  overtake it;
- with probability ``duplicate_pct`` / 100 sent twice (the copy ``dup_gap_ms`` later).

The channel is pure (:meth:`FaultChannel.plan` returns what to send when); :mod:`sim.sitl.net`
schedules the sends and counts (``fault_*`` counters).
"""

from __future__ import annotations

import dataclasses
import math
import random
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["LinkFault", "FaultChannel", "FAULT_COUNTER_NAMES", "parse_link_fault", "link_fault_from_dict", "fault_for"]

FAULT_COUNTER_NAMES = ("fault_dropped", "fault_outage_dropped", "fault_delayed", "fault_duplicated", "fault_reordered")
"""Counters of the link-fault layer (summed over vehicles and directions)."""


@dataclass(frozen=True)
class LinkFault:
    """One link-fault spec. ``vehicles`` = the sysids it applies to (empty = every vehicle)."""

    loss_pct: float = 0.0
    """Probability (%) that a packet is lost."""
    latency_ms: float = 0.0
    """Delay added to every packet, simulated milliseconds."""
    jitter_ms: float = 0.0
    """Extra delay, uniform in [0, jitter_ms), per packet."""
    duplicate_pct: float = 0.0
    """Probability (%) that a packet is sent twice."""
    dup_gap_ms: float = 1.0
    """How much later the duplicate goes out."""
    reorder_pct: float = 0.0
    """Probability (%) that a packet is held back ``reorder_ms`` so later ones overtake it."""
    reorder_ms: float = 30.0
    """Hold-back of a reordered packet."""
    outages: tuple[tuple[float, float], ...] = ()
    """(start_s, duration_s) windows, simulated seconds since start, in which every packet is dropped."""
    direction: Literal["both", "tx", "rx"] = "both"
    """Which way it acts: tx = vehicle to ground, rx = ground to vehicle."""
    vehicles: tuple[int, ...] = ()
    """Sysids it applies to; () = all."""
    seed: int = 0
    """Seed of the fault's random draws (with the sysid and the direction)."""

    def __post_init__(self) -> None:
        for name in ("loss_pct", "duplicate_pct", "reorder_pct"):
            _num(name, getattr(self, name), 0.0, 100.0)
        for name in ("latency_ms", "jitter_ms", "dup_gap_ms", "reorder_ms"):
            _num(name, getattr(self, name), 0.0, 60_000.0)
        out = []
        try:
            windows = list(self.outages)
        except TypeError:
            raise ValueError("LinkFault.outages must be a list of (start_s, duration_s)") from None
        for w in windows:
            try:
                a, d = (float(x) for x in w)
            except (TypeError, ValueError):
                raise ValueError(f"LinkFault.outages: {w!r} is not (start_s, duration_s)") from None
            if not (math.isfinite(a) and math.isfinite(d) and a >= 0 and d > 0):
                raise ValueError(f"LinkFault.outages: {w!r} needs start >= 0 and duration > 0 (seconds)")
            out.append((a, d))
        object.__setattr__(self, "outages", tuple(out))
        if self.direction not in ("both", "tx", "rx"):
            raise ValueError(f"LinkFault.direction must be both, tx or rx, got {self.direction!r}")
        veh = tuple(self.vehicles)
        for s in veh:
            if isinstance(s, bool) or not isinstance(s, int) or not 1 <= s <= 255:
                raise ValueError(f"LinkFault.vehicles: {s!r} is not a sysid")
        object.__setattr__(self, "vehicles", veh)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"LinkFault.seed must be a non-negative integer, got {self.seed!r}")

    def applies(self, sysid: int, direction: str) -> bool:
        return (not self.vehicles or sysid in self.vehicles) and self.direction in ("both", direction)

    def in_outage(self, t_s: float) -> bool:
        return any(a <= t_s < a + d for a, d in self.outages)


def _num(name: str, v: Any, lo: float, hi: float) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"LinkFault.{name} must be a number in [{lo:g}, {hi:g}], got {v!r}")


class FaultChannel:
    """One direction of one vehicle's link under a :class:`LinkFault`."""

    def __init__(self, fault: LinkFault, sysid: int, direction: str) -> None:
        self.fault = fault
        self.rng = random.Random(f"swarmguard-link-fault:{fault.seed}:{sysid}:{direction}")
        self.counters = dict.fromkeys(FAULT_COUNTER_NAMES, 0)

    def delays(self, now_s: float) -> list[float]:
        """Delays (simulated s) at which copies of one packet sent at ``now_s`` leave; [] = dropped."""
        f, r = self.fault, self.rng
        u_loss, u_jit, u_reo, u_dup, u_jit2 = r.random(), r.random(), r.random(), r.random(), r.random()
        if f.outages and f.in_outage(now_s):
            self.counters["fault_outage_dropped"] += 1
            return []
        if u_loss * 100.0 < f.loss_pct:
            self.counters["fault_dropped"] += 1
            return []
        d = (f.latency_ms + u_jit * f.jitter_ms) * 1e-3
        if u_reo * 100.0 < f.reorder_pct:
            d += f.reorder_ms * 1e-3
            self.counters["fault_reordered"] += 1
        out = [d]
        if u_dup * 100.0 < f.duplicate_pct:
            out.append(d + (f.dup_gap_ms + u_jit2 * f.jitter_ms) * 1e-3)
            self.counters["fault_duplicated"] += 1
        if d > 0:
            self.counters["fault_delayed"] += 1
        return out

    def plan(self, items: list[Any], now_s: float) -> list[tuple[float, list[Any]]]:
        """Group ``items`` (packets, in order) by the delay they leave with: ``[(delay_s, [items...]), ...]``
        sorted by delay; items with equal delays keep their order."""
        groups: dict[float, list[Any]] = {}
        for it in items:
            for d in self.delays(now_s):
                groups.setdefault(d, []).append(it)
        return sorted(groups.items(), key=lambda kv: kv[0])


def fault_for(faults: tuple[LinkFault, ...], sysid: int, direction: str) -> LinkFault | None:
    """The spec that applies to ``sysid`` in ``direction`` (specs are checked not to overlap)."""
    for f in faults:
        if f.applies(sysid, direction):
            return f
    return None


def check_faults(faults: tuple[LinkFault, ...], n_vehicles: int) -> None:
    """Each (vehicle, direction) may be named by at most one spec; sysids must exist."""
    for f in faults:
        for s in f.vehicles:
            if s > n_vehicles:
                raise ValueError(f"SitlConfig.link_faults: sysid {s} is not a vehicle (1..{n_vehicles})")
    for sysid in range(1, n_vehicles + 1):
        for d in ("tx", "rx"):
            hits = [f for f in faults if f.applies(sysid, d)]
            if len(hits) > 1:
                raise ValueError(f"SitlConfig.link_faults: two specs apply to sysid {sysid} ({d}); give each vehicle one")


def link_fault_from_dict(data: Mapping[str, Any], where: str = "link_fault") -> LinkFault:
    names = {f.name for f in dataclasses.fields(LinkFault)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown field (known: {', '.join(sorted(names))})")
    d = dict(data)
    for k in ("outages", "vehicles"):
        if k in d and isinstance(d[k], list):
            d[k] = tuple(tuple(x) if isinstance(x, list) else x for x in d[k])
    return LinkFault(**d)


def _ids(text: str) -> tuple[int, ...]:
    """``2;4-6`` -> (2, 4, 5, 6) (``;`` separates, since ``,`` separates the fault's items)."""
    out: list[int] = []
    for p in (x.strip() for x in text.split(";")):
        if not p:
            continue
        lo, sep, hi = p.partition("-")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ValueError(f"bad range {p!r}")
        out.extend(range(a, b + 1))
    return tuple(out)


_ALIASES = {"loss": "loss_pct", "latency": "latency_ms", "jitter": "jitter_ms", "dup": "duplicate_pct", "duplicate": "duplicate_pct",
            "reorder": "reorder_pct", "dir": "direction", "vehicle": "vehicles", "sysid": "vehicles"}


def parse_link_fault(text: str) -> LinkFault:
    """``--link-fault`` value, e.g. ``loss=30``, ``latency=80,jitter=20,dup=2,reorder=5``,
    ``outage=20+10,outage=60+5,vehicles=2-3,dir=tx,seed=7`` (loss/dup/reorder in %, latency/jitter
    in ms, outage START+DURATION in simulated s)."""
    d: dict[str, Any] = {}
    outages: list[tuple[float, float]] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if "=" not in part:
            raise ValueError(f"--link-fault: {part!r} is not key=value")
        k, v = (s.strip() for s in part.split("=", 1))
        k = _ALIASES.get(k, k)
        try:
            if k == "outage" or k == "outages":
                a, _, b = v.partition("+")
                outages.append((float(a), float(b)))
            elif k == "vehicles":
                d[k] = _ids(v)
            elif k == "direction":
                d[k] = v
            elif k == "seed":
                d[k] = int(v)
            else:
                d[k] = float(v)
        except ValueError as exc:
            raise ValueError(f"--link-fault: {part!r}: {exc}") from None
    if outages:
        d["outages"] = tuple(outages)
    try:
        return link_fault_from_dict(d, where="--link-fault")
    except TypeError as exc:  # pragma: no cover - defensive
        raise ValueError(f"--link-fault: {exc}") from None
