"""Replay flight logs: through the gateway, as a forensic report, with synthetic liars, or re-broadcast.

Format (MAVProxy/QGroundControl's .tlog): a sequence of records, each an 8-byte big-endian
timestamp in microseconds since the Unix epoch followed by one raw MAVLink packet (v1 ``0xFE``
or v2 ``0xFD``, signature included); :mod:`bridge.tlog` reads and writes it. :mod:`bridge.logs`
reads every input (tlogs of any writer, DataFlash .bin, ULog .ulg) into one per-vehicle account.

- :func:`replay` feeds one or several tlogs (merged on their timestamps) through a fresh
  :class:`bridge.gateway.Gateway`, each message at its recorded time (``t_us / 1e6``, the clock
  the live edge uses), so the fused estimates of a live run are reproduced exactly; ``speed``
  paces it (1 = real time, 0 = as fast as possible). Identity: each record's source is
  ``(file, link number)`` when the file follows the link-bits convention, else ``(file, 0)``
  (:func:`bridge.logs.decide_link_bits`, per file; ``link_bits=`` overrides).
- :func:`forensic_report` writes the report of any log (``report.json``, ``report.md``,
  ``report.png``; with peer reports also the consensus analysis: ``consensus.csv``,
  ``consensus.png``; with ``synthesize=`` the evaluation of the defense on the recorded
  trajectories: ``synthesized.csv``). Only files actually written are listed.
- :func:`rebroadcast` sends the recorded packets, as recorded (original sysids, signatures),
  with their original timing to a live link.
- :func:`write_cycles_csv` and :func:`plot_cycles` turn cycles into a CSV and a PNG.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge.decode import GCS_SYSID, Decoder
from bridge.gateway import CycleResult, Gateway, GatewayConfig, entity_name
from bridge.identity import IdentityRegistry
from bridge.logs import FlightLog, TlogScan, decide_link_bits, merged_records, read_logs, scan_tlog
from bridge.plots import finish_map, map_axes
from bridge.report import build_report, plot_report, report_markdown
from bridge.signing import SigningPolicy
from bridge.tlog import TlogError, TlogWriter, iter_tlog, read_tlog

__all__ = ["TlogError", "TlogWriter", "ReplayResult", "ReportResult", "forensic_report", "iter_tlog", "parse_target",
           "read_tlog", "rebroadcast", "replay", "run_folder", "write_cycles_csv", "plot_cycles"]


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
    link_bits: dict[str, tuple[bool, str]] = field(default_factory=dict)
    """Per file: whether its timestamps' low bits were read as link numbers, and why."""
    last_t_s: float | None = None
    """Time of the last record fed (the gateway clock at the end)."""


def _paths(paths: Any) -> list[str]:
    if isinstance(paths, (str, os.PathLike)):
        return [str(paths)]
    return [str(p) for p in paths]


def _scans(paths: list[str], strict: bool, link_bits: bool | None) -> list[tuple[str, TlogScan, bool, str]]:
    out = []
    for name in paths:
        p = Path(name)
        if not p.is_file():
            raise TlogError(f"{p}: cannot read (no such file)")
        scan = scan_tlog(p)
        if scan.problem and (strict or not scan.records):
            raise TlogError(f"{p}: {scan.problem}")
        bits, why = decide_link_bits(scan) if link_bits is None else (bool(link_bits), "set by the caller")
        out.append((name, scan, bits, why))
    return out


def replay(path: Any, cfg: GatewayConfig | None = None, *, speed: float = 0.0,
           on_cycle: Callable[[CycleResult], None] | None = None, strict: bool = True,
           max_records: int | None = None, clock: Callable[[], float] = time.perf_counter,
           sleep: Callable[[float], None] = time.sleep, signing: SigningPolicy | None = None,
           link_bits: bool | None = None) -> ReplayResult:
    """Feed one .tlog or several (merged on their timestamps) through a fresh gateway; see the module docstring.

    ``speed``: 0 = as fast as possible, 1 = real time, 2 = twice as fast, ...
    Packets the bridge sent (sysid 255) are skipped and counted (``own_packets``).
    ``clock``/``sleep`` are the pacing clock (seconds) and sleep function.
    ``signing``: verify a signed log (use ``timeline="log"``: replay protection on the log's own
    timeline). ``strict``: a file that stops before its end (cut, trailing garbage) raises
    :class:`TlogError` naming the byte; else its whole records are replayed. ``link_bits``: None =
    decided per file (:func:`bridge.logs.decide_link_bits`), True/False for every file.
    ``on_cycle(cycle)`` is called for every fused cycle as it is produced (live views use it).
    """
    if not isinstance(speed, (int, float)) or isinstance(speed, bool) or not speed >= 0 or speed == float("inf"):
        raise ValueError(f"replay: speed must be a finite number >= 0 (0 = as fast as possible), got {speed!r}")
    scans = _scans(_paths(path), strict, link_bits)
    gw = Gateway(cfg)
    identity = IdentityRegistry(gw.cfg.sysids)
    dec = Decoder(allowed_sysids=gw.cfg.sysids, own_sysid=GCS_SYSID, signing=signing, identity=identity)
    cycles: list[CycleResult] = []
    t0_wall = clock()
    t0_log: int | None = None
    records = 0
    last_t = None
    for t_us, pkt, src in merged_records([(n, s, b) for n, s, b, _ in scans]):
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
        now = t_us / 1e6
        last_t = now
        for msg in dec.feed(pkt, datagram=True, source=src, now_s=now):
            for r in gw.handle(msg, now):
                cycles.append(r)
                if on_cycle is not None:
                    on_cycle(r)
    counters = dict(dec.counters)
    counters["records"] = records
    counters["own_packets"] = counters.get("drop_own_echo", 0)
    return ReplayResult(cycles, gw, counters, clock() - t0_wall, identity, {n: (b, w) for n, _, b, w in scans}, last_t)


# ---- the forensic report ---------------------------------------------------------------------------


@dataclass
class ReportResult:
    """What :func:`forensic_report` did."""

    report: dict[str, Any]
    """The report (``swarmguard.replay_report/1``), as written to report.json."""
    flight: FlightLog
    out_dir: Path | None
    """The run folder (None: nothing was written -- the input was unusable)."""
    files: dict[str, Path] = field(default_factory=dict)
    """What was written (only files that exist)."""
    replay: ReplayResult | None = None
    """The gateway replay, when the logs hold peer reports."""
    synthesized: Any = None
    """The synthesized-liars evaluation, when asked for."""

    @property
    def usable(self) -> bool:
        return self.flight.usable


def run_folder(paths: Sequence[str], root: str | os.PathLike = "runs") -> Path:
    """``runs/replay__<first log's stem>__<YYYYmmdd-HHMMSS>`` (``+N`` when several logs)."""
    stem = Path(paths[0]).stem if paths else "log"
    stem = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem)[:60] or "log"
    more = f"+{len(paths) - 1}" if len(paths) > 1 else ""
    return Path(root) / f"replay__{stem}{more}__{time.strftime('%Y%m%d-%H%M%S')}"


def consensus_section(res: ReplayResult, truth_rows: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The report's consensus analysis of a replay: cycles, verdict, suspects, per-sysid scores, errors vs a truth log."""
    gw = res.gateway
    cyc = res.cycles
    summ = gw.summary(res.last_t_s, identity=res.identity)
    per: dict[int, dict[str, Any]] = {}
    for c in cyc:
        for r, s in enumerate(c.sysids):
            if not c.mask[r]:
                continue
            row = per.setdefault(int(s), {"cycles": 0, "suspect_cycles": 0, "final_score": 0.0})
            row["cycles"] += 1
            row["suspect_cycles"] += int(bool(c.suspects[r]))
            row["final_score"] = float(c.scores[r])
    for row in per.values():
        row["suspect_fraction"] = row["suspect_cycles"] / row["cycles"] if row["cycles"] else 0.0
    out: dict[str, Any] = {
        "defense": gw.cfg.defense, "baseline": gw.cfg.baseline, "cycles": len(cyc),
        "verdict": summ["verdict"]["reason"] if summ.get("verdict") else None,
        "trustworthy_majority": (summ.get("verdict") or {}).get("trustworthy_majority"),
        "suspects": [d["sysid"] for d in summ.get("suspects", [])],
        "members": summ.get("members"),
        "scores": {str(k): v for k, v in sorted(per.items())},
        "gateway_summary": summ,
    }
    if truth_rows:
        errs: dict[str, dict[str, Any]] = {}
        by: dict[int, list[dict[str, Any]]] = {}
        for row in truth_rows:
            by.setdefault(int(row["sysid"]), []).append(row)
        hd, hb = [], []
        for s, rows in sorted(by.items()):
            d = np.array([r["err_defense_m"] for r in rows], float)
            b = np.array([r["err_mean_m"] for r in rows], float)
            liar = bool(rows[0].get("byzantine"))
            errs[str(s)] = {"byzantine": liar, "cycles": len(rows), "median_err_defense_m": _nanmed(d), "median_err_baseline_m": _nanmed(b)}
            if not liar:
                hd.append(errs[str(s)]["median_err_defense_m"])
                hb.append(errs[str(s)]["median_err_baseline_m"])
        out["errors"] = errs
        out["errors_summary"] = {"honest_defense_m": _nanmed(np.array(hd, float)), "honest_baseline_m": _nanmed(np.array(hb, float)),
                                 "what": "median over cycles per vehicle, then over honest vehicles; error = mean distance of a vehicle's fused "
                                         "estimates of every entity to the truth log"}
    return out


def _nanmed(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)] if a.size else a
    return float(np.median(a)) if a.size else None


def forensic_report(paths: Any, out_dir: str | os.PathLike | None = None, cfg: GatewayConfig | None = None, *,
                    link_bits: bool | None = None, signing: SigningPolicy | None = None, gap_s: float = 2.0,
                    truth_rows: Callable[[list[CycleResult]], list[dict[str, Any]]] | None = None,
                    landmarks_ned_m: Sequence[Sequence[float]] | None = None, origin_source: str = "",
                    synthesize: Any = None, on_cycle: Callable[[CycleResult], None] | None = None,
                    on_record: Callable[[int], None] | None = None) -> ReportResult:
    """Read ``paths`` (:func:`bridge.logs.read_logs`), run the consensus analysis when the tlogs hold peer reports
    (:func:`replay` with ``cfg``), optionally the synthesized-liars evaluation (``synthesize``: a
    :class:`bridge.replay.SynthConfig`), and write the report into ``out_dir`` (default :func:`run_folder`).

    ``truth_rows(cycles)``: per (cycle, receiver) errors vs a truth log (``bridge.demo.consensus_errors`` rows).
    Nothing is written when no input could be read (``ReportResult.out_dir`` None, ``usable`` False)."""
    ps = _paths(paths)
    flight = read_logs(ps, link_bits=link_bits, signing=signing, gap_s=gap_s, on_record=on_record)
    cfg = cfg or GatewayConfig()
    if not flight.usable:
        rep = build_report(flight)
        return ReportResult(rep, flight, None)
    res = None
    consensus = None
    tlogs = [i.path for i in flight.inputs if i.format == "tlog" and i.usable]
    if flight.peer_reports and tlogs:
        res = replay(tlogs, cfg, strict=False, signing=signing, link_bits=link_bits, on_cycle=on_cycle)
        consensus = consensus_section(res, truth_rows(res.cycles) if truth_rows is not None and res.cycles else None)
    if cfg.origin is not None:
        origin, osrc = cfg.origin, origin_source or "--origin / mission file"
    elif res is not None and res.gateway.origin is not None:
        origin, osrc = res.gateway.origin, f"the gateway's ({res.gateway.origin_source})"
    else:
        origin, osrc = None, ""
    synth = None
    if synthesize is not None:
        synth = synthesize_reports(flight, synthesize, cfg, origin=origin)
    out = Path(out_dir) if out_dir is not None else run_folder(ps)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    rep = build_report(flight, origin=origin, origin_source=osrc, consensus=consensus,
                       synthesized=None if synth is None else synth.summary, landmarks_ned_m=landmarks_ned_m)
    png = plot_report(flight, rep, out / "report.png")
    if png is not None:
        files["map"] = png
    if res is not None and res.cycles:
        files["consensus_csv"] = write_cycles_csv(res.cycles, out / "consensus.csv")
        cp = plot_cycles(res.cycles, out / "consensus.png", title=f"{Path(ps[0]).name}: {cfg.defense}")
        if cp is not None:
            files["consensus_png"] = cp
    if synth is not None:
        files["synthesized_csv"] = synth.write_csv(out / "synthesized.csv")
        sp = synth.plot(out / "synthesized.png")
        if sp is not None:
            files["synthesized_png"] = sp
    files["json"] = out / "report.json"
    files["markdown"] = out / "report.md"
    rep["files"] = {k: str(v) for k, v in files.items()}
    (out / "report.json").write_text(json.dumps(rep, indent=1, default=_jsonable))
    (out / "report.md").write_text(report_markdown(rep))
    files = {k: v for k, v in files.items() if Path(v).is_file()}
    return ReportResult(rep, flight, out, files, res, synth)


def _jsonable(x: Any) -> Any:
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (set, frozenset, tuple)):
        return list(x)
    return str(x)


def synthesize_reports(flight: FlightLog, cfg: Any, gw_cfg: GatewayConfig, *, origin: Any = None) -> Any:
    """Placeholder until the SITL's shared sensing function is available (see the module docstring)."""
    raise NotImplementedError("--synthesize-reports needs sim.sitl.sensing (the SITL's shared sensing + attack step)")


# ---- re-broadcast -------------------------------------------------------------------------------------


def parse_target(text: str) -> str:
    """``--to`` -> a link URL: ``udpout://H:P`` / ``tcp://H:P`` as given, ``udp://H:P`` or ``H:P`` = udpout, a bare
    port = ``udpout://127.0.0.1:PORT`` (loopback unless an address is named). Raises ``ValueError`` naming ``--to``."""
    from bridge.links import LinkError, parse_url

    t = (text or "").strip()
    if not t:
        raise ValueError("--to: give a URL, e.g. udpout://127.0.0.1:14550 or tcp://127.0.0.1:5760")
    if t.isdigit():
        t = f"udpout://127.0.0.1:{t}"
    elif t.lower().startswith("udp://"):
        t = "udpout://" + t[6:]
    elif "://" not in t:
        t = "udpout://" + t
    try:
        ep = parse_url(t)
    except LinkError as exc:
        raise ValueError(f"--to: {exc}") from None
    if ep.kind not in ("udpout", "tcp"):
        raise ValueError(f"--to {text!r}: re-broadcast sends to a peer: use udpout://HOST:PORT or tcp://HOST:PORT")
    return ep.url


def rebroadcast(paths: Any, url: str, *, speed: float = 1.0, include_gcs: bool = False, link_bits: bool | None = None,
                max_records: int | None = None, clock: Callable[[], float] = time.monotonic,
                stop: Callable[[], bool] | None = None, timeout_s: float = 5.0) -> dict[str, Any]:
    """Send the recorded packets of ``paths`` (merged on their timestamps) to ``url`` as recorded (original sysids,
    sequence numbers and signatures), paced at ``speed`` (1 = the recorded timing, 0 = as fast as possible).

    Packets of ground stations (sysid 255, or a GCS HEARTBEAT's sysid) are left out unless ``include_gcs``: a log's
    commands must not reach a live vehicle by accident. Returns counters (``sent``, ``skipped_gcs``, ``errors``,
    ``records``, ``wall_s``, ``log_s``). ``stop()``: checked between packets (Ctrl-C)."""
    if not isinstance(speed, (int, float)) or isinstance(speed, bool) or not speed >= 0 or not math.isfinite(speed):
        raise ValueError(f"--speed must be a finite number >= 0 (0 = as fast as possible), got {speed!r}")
    scans = _scans(_paths(paths), False, link_bits)
    gcs = {255}
    for _, s, _, _ in scans:
        gcs |= s.gcs_sysids
    return asyncio.run(_rebroadcast(scans, url, speed, gcs, include_gcs, max_records, clock, stop, timeout_s))


async def _rebroadcast(scans: list, url: str, speed: float, gcs: set[int], include_gcs: bool, max_records: int | None,
                       clock: Callable[[], float], stop: Callable[[], bool] | None, timeout_s: float) -> dict[str, Any]:
    from bridge.links import open_link

    link = await open_link(url, None, timeout_s=timeout_s)
    c = {"url": url, "records": 0, "sent": 0, "skipped_gcs": 0, "errors": 0, "bytes": 0}
    t0w = clock()
    t0 = t_last = None
    try:
        for t_us, pkt, _src in merged_records([(n, s, b) for n, s, b, _ in scans]):
            if max_records is not None and c["records"] >= max_records:
                break
            if stop is not None and stop():
                break
            c["records"] += 1
            sysid = pkt[5] if pkt[0] == 0xFD else pkt[3]
            if sysid in gcs and not include_gcs:
                c["skipped_gcs"] += 1
                continue
            if t0 is None:
                t0 = t_us
            t_last = t_us
            if speed > 0:
                lag = (t_us - t0) / 1e6 / speed - (clock() - t0w)
                if lag > 0:
                    await asyncio.sleep(min(lag, 5.0))
            elif c["records"] % 256 == 0:
                await asyncio.sleep(0)
            if link.send_bytes(bytes(pkt)):
                c["sent"] += 1
                c["bytes"] += len(pkt)
            else:
                c["errors"] += 1
        await asyncio.sleep(0.05)  # let the transport flush
    finally:
        link.close()
    c["wall_s"] = round(clock() - t0w, 3)
    c["log_s"] = round((t_last - t0) / 1e6, 3) if t0 is not None and t_last is not None else 0.0
    return c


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
    map_axes(ax, "fused (median over receivers) vs claims (grey)")
    ax.set_autoscale_on(False)
    finish_map(ax, legend=False)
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
    return p if p.is_file() else None
