"""Telemetry logs (.tlog): replay through the gateway (the format itself is :mod:`bridge.tlog`).

Format (MAVProxy/QGroundControl's): a sequence of records, each an 8-byte
big-endian timestamp in microseconds since the Unix epoch followed by one raw
MAVLink packet (v1 ``0xFE`` or v2 ``0xFD``, signature included). pymavlink's
``mavutil.mavlink_connection("x.tlog")`` reads what :class:`TlogWriter` writes.

:class:`TlogWriter` is what the links use (``link.recorder``) to log both the
packets they receive and the ones they send (pymavlink's ``setup_logfile``
logs nothing on UDP links and never what is sent). The bridge's own packets
carry sysid 255, so a replay tells them apart.

:func:`replay` feeds a log through a fresh :class:`bridge.gateway.Gateway`, each
message at its recorded time (``t_us / 1e6``, the clock the live edge uses),
so the fused estimates of a live run are reproduced exactly; ``speed`` paces
it (1 = real time, 0 = as fast as possible). :func:`write_cycles_csv` and
:func:`plot_cycles` turn the result into a CSV and a PNG of fused vs reported
positions and suspects.
"""

from __future__ import annotations

import csv
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge.gateway import CycleResult, Gateway, GatewayConfig, entity_name
from bridge.decode import GCS_SYSID, Decoder
from bridge.identity import IdentityRegistry
from bridge.signing import SigningPolicy
from bridge.tlog import TlogError, TlogWriter, iter_tlog, read_tlog

__all__ = ["TlogError", "TlogWriter", "ReplayResult", "iter_tlog", "read_tlog", "replay", "write_cycles_csv", "plot_cycles"]

@dataclass
class ReplayResult:
    """What :func:`replay` produced."""

    cycles: list[CycleResult]
    """Every fused cycle, in order."""
    gateway: Gateway
    """The gateway after the replay (counters, vehicles, last)."""
    counters: dict[str, int] = field(default_factory=dict)
    """Decoder counters (drops by reason) plus ``records``, ``own_packets``."""
    wall_s: float = 0.0
    identity: IdentityRegistry | None = None
    """Who was speaking in the log (bindings, conflicts)."""


def replay(path: str | os.PathLike, cfg: GatewayConfig | None = None, *, speed: float = 0.0,
           on_cycle: Callable[[CycleResult], None] | None = None, strict: bool = True,
           max_records: int | None = None, clock: Callable[[], float] = time.perf_counter,
           sleep: Callable[[float], None] = time.sleep, signing: SigningPolicy | None = None,
           link_bits: bool = True) -> ReplayResult:
    """Feed a .tlog through a fresh gateway; see the module docstring.

    ``speed``: 0 = as fast as possible, 1 = real time, 2 = twice as fast, ...
    Packets the bridge sent (sysid 255) are skipped and counted (``own_packets``).
    ``clock``/``sleep`` are the pacing clock (seconds) and sleep function.
    ``signing``: verify a signed log (use ``timeline="log"``: replay protection on the log's own
    timeline). Each record's source for the identity registry is ``(path, link number)``
    (``ReplayResult.identity``), as a .tlog link of the live edge binds it; ``link_bits=False`` makes the
    whole file one source (logs whose timestamps' low bits are not link numbers: older swarmguard logs).
    """
    if not isinstance(speed, (int, float)) or isinstance(speed, bool) or not speed >= 0 or speed == float("inf"):
        raise ValueError(f"replay: speed must be a finite number >= 0 (0 = as fast as possible), got {speed!r}")
    gw = Gateway(cfg)
    identity = IdentityRegistry(gw.cfg.sysids)
    dec = Decoder(allowed_sysids=gw.cfg.sysids, own_sysid=GCS_SYSID, signing=signing, identity=identity)
    name = str(path)
    cycles: list[CycleResult] = []
    t0_wall = clock()
    t0_log: int | None = None
    records = 0
    for t_us, pkt, link_no in iter_tlog(path, strict=strict, with_link=True):
        if max_records is not None and records >= max_records:
            break
        records += 1
        if speed > 0:
            if t0_log is None:
                t0_log = t_us
            due = (t_us - t0_log) / 1e6 / speed
            lag = due - (clock() - t0_wall)
            if lag > 0:
                sleep(min(lag, 5.0))
        for msg in dec.feed(pkt, datagram=True, source=(name, link_no if link_bits else 0), now_s=t_us / 1e6):
            for r in gw.handle(msg, t_us / 1e6):
                cycles.append(r)
                if on_cycle is not None:
                    on_cycle(r)
    counters = dict(dec.counters)
    counters["records"] = records
    counters["own_packets"] = counters.get("drop_own_echo", 0)
    return ReplayResult(cycles, gw, counters, clock() - t0_wall, identity)


# ---- outputs -------------------------------------------------------------------------------

CSV_FIELDS = ("cycle", "t_s", "receiver", "entity", "reported_north_m", "reported_east_m", "reported_down_m",
              "fused_north_m", "fused_east_m", "fused_down_m", "baseline_north_m", "baseline_east_m", "baseline_down_m",
              "suspect", "score")


def write_cycles_csv(cycles: list[CycleResult], path: str | os.PathLike) -> Path:
    """One row per (cycle, receiver, entity): the receiver's own claim ("reported"),
    its fused estimate and the baseline's; plus whether the receiver is a suspect and its score."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    t0 = cycles[0].t if cycles else 0.0
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for k, c in enumerate(cycles):
            names = [entity_name(e) for e in c.entities]
            base = c.baseline if c.baseline is not None else np.full_like(c.fused, np.nan)
            for ri, s in enumerate(c.sysids):
                sus, sc = int(bool(c.suspects[ri])), round(float(c.scores[ri]), 4)
                for ei, name in enumerate(names):
                    rp, fu, ba = c.reports[ri, ei], c.fused[ri, ei], base[ri, ei]
                    w.writerow([k, round(c.t - t0, 4), s, name, *(_fmt(v) for v in rp), *(_fmt(v) for v in fu),
                                *(_fmt(v) for v in ba), sus, sc])
    return p


def _fmt(v: float) -> str:
    return "" if not np.isfinite(v) else f"{v:.4f}"


def plot_cycles(cycles: list[CycleResult], path: str | os.PathLike, *, title: str = "") -> Path | None:
    """PNG: left, every claim (dots, liars' far ones clipped to the view) and the fused
    estimates (lines) of every entity, east vs north; right, reporters' residual scores over time."""
    if not cycles:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    last = cycles[-1]
    ents = last.entities
    t0 = cycles[0].t
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    fused_all = []
    for c in cycles:
        ei = c.entity_index()
        f = np.full((len(ents), 3), np.nan)
        med = np.nanmedian(c.fused, axis=0) if np.isfinite(c.fused).any() else np.full((len(c.entities), 3), np.nan)
        for j, e in enumerate(ents):
            if e in ei:
                f[j] = med[ei[e]]
        fused_all.append(f)
    F = np.stack(fused_all)  # (T, E, 3)
    finite = F[np.isfinite(F).all(-1)]
    if finite.size:
        lo, hi = finite.min(0), finite.max(0)
        pad = max(2.0, 0.2 * float(np.max(hi - lo)))
    else:
        lo, hi, pad = np.zeros(3), np.zeros(3), 10.0
    for c in cycles[:: max(1, len(cycles) // 60)]:
        R = c.reports.reshape(-1, 3)
        ok = np.isfinite(R).all(-1)
        ax.scatter(R[ok, 1], R[ok, 0], s=3, c="0.7", alpha=0.4)
    for j, e in enumerate(ents):
        if e[0] == 1:  # landmarks: where the swarm puts them (static), as markers
            ax.scatter(F[-1:, j, 1], F[-1:, j, 0], marker="x", s=70, label=entity_name(e))
        else:
            ax.plot(F[:, j, 1], F[:, j, 0], lw=1.5, label=entity_name(e))
    ax.set_xlim(lo[1] - pad, hi[1] + pad)
    ax.set_ylim(lo[0] - pad, hi[0] + pad)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("fused (median over receivers) vs claims (grey)")
    ax.legend(fontsize=7, ncol=2)
    sys_all = sorted({s for c in cycles for s in c.sysids})
    for s in sys_all:
        ts = [c.t - t0 for c in cycles if s in c.sysids]
        sc = [float(c.scores[c.sysids.index(s)]) for c in cycles if s in c.sysids]
        sus = any(bool(c.suspects[c.sysids.index(s)]) for c in cycles[-1:] if s in c.sysids)
        ax2.plot(ts, sc, label=f"sysid {s}" + (" (suspect)" if sus else ""))
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("residual CUSUM (nats)")
    ax2.set_title("reporter scores")
    ax2.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
