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
from dataclasses import dataclass, field, replace as dataclass_replace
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

__all__ = ["TlogError", "TlogWriter", "ReplayResult", "ReportResult", "SynthConfig", "SynthResult", "synthesize_reports", "forensic_report", "iter_tlog", "parse_target",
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
                    synthesize: "SynthConfig | None" = None, errors_fn: Callable[..., list[dict[str, Any]]] | None = None,
                    on_cycle: Callable[[CycleResult], None] | None = None,
                    on_record: Callable[[int], None] | None = None) -> ReportResult:
    """Read ``paths`` (:func:`bridge.logs.read_logs`), run the consensus analysis when the tlogs hold peer reports
    (:func:`replay` with ``cfg``), optionally the synthesized-liars evaluation (``synthesize``: a
    :class:`bridge.replay.SynthConfig`), and write the report into ``out_dir`` (default :func:`run_folder`).

    ``truth_rows(cycles)``: per (cycle, receiver) errors vs a truth log (``bridge.demo.consensus_errors`` rows);
    ``errors_fn``: the error function for the synthesized evaluation (``bridge.demo.consensus_errors``).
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
        synth = synthesize_reports(flight, synthesize, cfg, origin=origin, landmarks_ned_m=landmarks_ned_m, errors_fn=errors_fn)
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


# ---- real trajectories, synthetic liars ----------------------------------------------------------------


@dataclass(frozen=True)
class SynthConfig:
    """How :func:`synthesize_reports` builds the peer reports the recorded vehicles would have sent."""

    byzantine: tuple[int, ...] = ()
    """Liars, as synthetic sysids 1..N (the report's vehicles in order; ``mapping`` in the result)."""
    malicious: int | None = None
    """Number of liars drawn with ``seed`` when ``byzantine`` is empty (None: 40 %, rounded down, as the demo)."""
    attack: tuple[tuple[str, Any], ...] = (("model", "bias"), ("mu", 500.0), ("sigma", 1000.0))
    """``sim.attacks.attack_from_dict`` table (scenario units, x ``world_scale_m``), as items."""
    peer_noise_std_m: float = 0.0
    """The SITL's sensing noise (m, per axis; ``SitlConfig.peer_noise_std_m``)."""
    report_rate_hz: float = 10.0
    """Report ticks per second (the SITL's ``peer_report_rate_hz``)."""
    sensing_range_m: float = math.inf
    """Entities farther than this are not reported (``SitlConfig.sensing_range_m``)."""
    seed: int = 0
    """The sensing/attack RNG (the SITL's generator) and the liar draw."""
    world_scale_m: float = 10.0
    """Metres per scenario unit of the attack's parameters (``SitlConfig.world_scale_m``)."""
    max_gap_s: float = 2.0
    """A tick is used only where every vehicle has a recorded position within this many seconds."""

    def __post_init__(self) -> None:
        for name in ("peer_noise_std_m", "world_scale_m", "report_rate_hz", "max_gap_s"):
            v = getattr(self, name)
            low = ">= 0" if name == "peer_noise_std_m" else "> 0"
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) or (name != "peer_noise_std_m" and v == 0):
                raise ValueError(f"SynthConfig.{name} must be a finite number {low}, got {v!r}")
        if not (isinstance(self.sensing_range_m, (int, float)) and self.sensing_range_m > 0):
            raise ValueError(f"SynthConfig.sensing_range_m must be > 0, got {self.sensing_range_m!r}")
        if self.malicious is not None and not (isinstance(self.malicious, int) and self.malicious >= 0):
            raise ValueError(f"SynthConfig.malicious must be an int >= 0, got {self.malicious!r}")

    @classmethod
    def from_flags(cls, *, byzantine: str = "", malicious: int | None = None, attack: dict[str, Any] | None = None, **kw: Any) -> "SynthConfig":
        """From the CLI's flags (``--byzantine 2,4`` sysids, ``--malicious K``); raises ``ValueError`` naming the flag."""
        from sim.attacks import attack_from_dict
        from sim.sitl.cli import parse_ids

        ids = parse_ids(byzantine) if byzantine else ()
        att = dict(attack or {"model": "bias", "mu": 500.0, "sigma": 1000.0})
        attack_from_dict({**att, "malicious": (0,)}, where="--attack")  # validate now
        try:
            return cls(byzantine=tuple(ids), malicious=malicious, attack=tuple(att.items()), **kw)
        except ValueError as exc:
            msg = str(exc)
            for fld, flag in _SYNTH_FLAGS.items():
                msg = msg.replace(f"SynthConfig.{fld}", flag)
            raise ValueError(msg) from None


_SYNTH_FLAGS = {"peer_noise_std_m": "--peer-noise", "report_rate_hz": "--report-rate", "sensing_range_m": "--sensing-range",
                "world_scale_m": "--world-scale", "malicious": "--malicious"}
"""SynthConfig field -> the ``swarmguard replay`` flag that sets it (for error messages)."""


@dataclass
class SynthResult:
    """What :func:`synthesize_reports` measured (``summary`` goes into the report)."""

    summary: dict[str, Any]
    rows: list[dict[str, Any]]
    """Per (cycle, receiver): errors with the defense and the baseline vs the recorded truth, suspect, score."""
    cycles: list[CycleResult]

    def write_csv(self, path: str | os.PathLike) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        keys = ["cycle", "t_s", "sim_t_s", "sysid", "byzantine", "err_defense_m", "err_mean_m", "suspect", "score"]
        with open(p, "w", newline="") as f:
            w = csv.DictWriter(f, keys, extrasaction="ignore")
            w.writeheader()
            w.writerows(self.rows)
        return p

    def plot(self, path: str | os.PathLike) -> Path | None:
        """Consensus error over time, defense (solid) vs plain mean (dotted), per honest vehicle."""
        liars = set(self.summary["byzantine"])
        if not any(r["sysid"] not in liars for r in self.rows):  # nothing to draw: no cycles, or every vehicle lies
            return None
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        for s in sorted({r["sysid"] for r in self.rows}):
            if s in liars:
                continue
            rs = [r for r in self.rows if r["sysid"] == s]
            (ln,) = ax.plot([r["sim_t_s"] for r in rs], [max(r["err_defense_m"], 1e-4) for r in rs], lw=1.2, label=f"sysid {s} defense")
            ax.plot([r["sim_t_s"] for r in rs], [max(r["err_mean_m"], 1e-4) for r in rs], ":", c=ln.get_color(), lw=1.0, label=f"sysid {s} plain mean")
        ax.set_yscale("log")
        ax.set_xlabel("t (s from the log's start)")
        ax.set_ylabel("consensus error (m)")
        ax.set_title(f"synthesized reports, liars {sorted(liars)}: {self.summary['defense']} vs plain mean")
        ax.grid(True, lw=0.4, alpha=0.5)
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        p = Path(path)
        fig.savefig(p, dpi=110)
        plt.close(fig)
        return p if p.is_file() else None


def _sensing_swarm(n: int, landmarks: np.ndarray, liars: tuple[int, ...], scfg: SynthConfig) -> Any:
    """The SITL's sensing + attack model (``sim.sitl.Swarm.peer_reports``: noise, range, ``sim.attacks`` on the
    liars' perceptions, SWARM_PEER_REPORT chunking), driven with recorded positions instead of its physics."""
    from sim.attacks import attack_from_dict
    from sim.sitl import SitlConfig, Swarm

    att = dict(scfg.attack)
    attack = attack_from_dict({**att, "malicious": tuple(s - 1 for s in liars)}, where="--attack") if liars else None
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=tuple(tuple(map(float, x)) for x in landmarks), byzantine=liars, attack=attack,
                     peer_noise_std_m=scfg.peer_noise_std_m, sensing_range_m=scfg.sensing_range_m, world_scale_m=scfg.world_scale_m,
                     seed=scfg.seed, peer_report_rate_hz=scfg.report_rate_hz)
    return Swarm(cfg)


def _sense(swarm: Any, pos_ned_m: np.ndarray, t_s: float) -> list[tuple[int, Any]]:
    """One report tick of the SITL's sensing at the recorded positions ``(N, 3)`` NED m: ``[(vehicle index, msg)]``.

    The SITL's own sensing at the recorded positions and time (``Swarm.peer_reports_at``: the same code the simulated
    vehicles and the companion emulator use)."""
    return swarm.peer_reports_at(pos_ned_m, t_s)


def synthesize_reports(flight: FlightLog, scfg: SynthConfig, gw_cfg: GatewayConfig | None = None, *,
                       origin: tuple[float, float, float] | None = None, landmarks_ned_m: Sequence[Sequence[float]] | None = None,
                       errors_fn: Callable[..., list[dict[str, Any]]] | None = None) -> SynthResult:
    """Real trajectories, synthetic liars: the peer reports each recorded vehicle would have sent, fused and scored.

    The vehicles with a track become synthetic sysids 1..N (in the report's order); ticks at ``report_rate_hz``
    where every vehicle has a recorded position within ``max_gap_s`` (positions interpolated linearly in the
    frame); per tick each vehicle's GLOBAL_POSITION_INT (its recorded position and velocity) and the SITL's
    sensing of every vehicle and landmark (:func:`_sense`) with the liars' ``sim.attacks`` corruption, encoded
    as real MAVLink 2 bytes, decoded by :class:`bridge.decode.Decoder` and fed to a fresh
    :class:`bridge.gateway.Gateway` (roster 1..N, ``gw_cfg``'s defense and baseline, the frame's origin).
    ``errors_fn(cycles, header, t_s, pos)`` (``bridge.demo.consensus_errors``) gives per (cycle, receiver) the
    errors vs the recorded positions; TPR/FPR compare each cycle's suspects with the liars."""
    from bridge.decode import dialect
    from bridge.report import choose_origin, track_ned

    m = dialect()
    vs = [v for v in flight.vehicles.values() if v.role == "vehicle" and len(v.track_t) >= 2]
    if len(vs) < 2:
        raise ValueError(f"--synthesize-reports needs at least 2 vehicles with recorded positions, the log has {len(vs)}")
    o, _src = choose_origin(flight, origin)
    n = len(vs)
    mapping = {v.label: k + 1 for k, v in enumerate(vs)}
    liars = tuple(scfg.byzantine)
    if not liars:
        k = n * 2 // 5 if scfg.malicious is None else scfg.malicious
        rng = np.random.default_rng(scfg.seed)
        liars = tuple(sorted(int(x) + 1 for x in rng.choice(n, size=min(k, n), replace=False))) if k else ()
    bad = [s for s in liars if not 1 <= s <= n]
    if bad:
        raise ValueError(f"--byzantine {bad}: the log has {n} vehicles with positions (synthetic sysids 1..{n}: {mapping})")
    lms = np.asarray(landmarks_ned_m if landmarks_ned_m else np.zeros((0, 3)), dtype=np.float64).reshape(-1, 3)
    tracks = [(np.asarray(v.track_t), track_ned(v.track_lat, v.track_lon, v.track_alt, o)) for v in vs]
    t_lo, t_hi = max(t[0] for t, _ in tracks), min(t[-1] for t, _ in tracks)
    period = 1.0 / scfg.report_rate_hz
    grid = np.arange(t_lo, t_hi + 1e-9, period) if t_hi > t_lo else np.zeros(0)
    ok = np.ones(len(grid), dtype=bool)
    pos = np.zeros((len(grid), n, 3))
    vel = np.zeros((len(grid), n, 3))
    for k, (t, P) in enumerate(tracks):
        j = np.clip(np.searchsorted(t, grid), 1, len(t) - 1)
        near = np.minimum(np.abs(t[j] - grid), np.abs(t[j - 1] - grid))
        ok &= (near <= scfg.max_gap_s) & (t[j] - t[j - 1] <= 2 * scfg.max_gap_s)
        for ax in range(3):
            pos[:, k, ax] = np.interp(grid, t, P[:, ax])
        dt = np.maximum(t[j] - t[j - 1], 1e-3)
        vel[:, k, :] = (P[j] - P[j - 1]) / dt[:, None]
    grid, pos, vel = grid[ok], pos[ok], vel[ok]
    if not len(grid):
        raise ValueError("--synthesize-reports: the vehicles' recorded positions never overlap in time")
    t0 = flight.t0_s or grid[0]
    gcfg = dataclass_replace(gw_cfg or GatewayConfig(), sysids=tuple(range(1, n + 1)), origin=tuple(o),
                             landmark_ids=tuple(range(len(lms))) if len(lms) else None)
    gw = Gateway(gcfg)
    dec = Decoder(allowed_sysids=gcfg.sysids, own_sysid=GCS_SYSID)
    encs = [m.MAVLink(None, srcSystem=k + 1, srcComponent=1) for k in range(n)]
    swarm = _sensing_swarm(n, lms, liars, scfg)
    autop = [v.autopilot if v.autopilot is not None else m.MAV_AUTOPILOT_GENERIC for v in vs]
    from sim.sitl.geo import ned_to_geodetic
    import torch

    cycles: list[CycleResult] = []
    last_hb = -math.inf

    def feed(k: int, msg: Any, now: float) -> None:
        data = bytes(msg.pack(encs[k]))
        encs[k].seq = (encs[k].seq + 1) % 256
        for d in dec.feed(data, datagram=True, now_s=now):
            cycles.extend(gw.handle(d, now))

    for g in range(len(grid)):
        rel_t = float(grid[g] - t0)
        now = float(grid[g])
        tb = int(round(rel_t * 1000.0)) & 0xFFFFFFFF
        if now - last_hb >= 1.0 or g == 0:
            last_hb = now
            for k in range(n):
                feed(k, m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, autop[k], m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 128, 0, 4, 3), now)
        lat, lon, alt = ned_to_geodetic(torch.as_tensor(pos[g]), o[0], o[1], o[2])
        for k in range(n):
            vc = np.clip(np.round(vel[g, k] * 100), -32767, 32767).astype(int)
            feed(k, m.MAVLink_global_position_int_message(tb, int(round(float(lat[k]) * 1e7)), int(round(float(lon[k]) * 1e7)),
                                                          int(round(float(alt[k]) * 1000)), int(round(-pos[g, k, 2] * 1000)),
                                                          int(vc[0]), int(vc[1]), int(vc[2]), 0), now)
        swarm.sim_time = rel_t
        for k, msg in _sense(swarm, pos[g], rel_t):
            feed(k, msg, now)
    cycles.extend(gw.poll(float(grid[-1]) + 1.0))
    header = {"landmarks_ned_m": lms.tolist(), "malicious_sysids": list(liars)}
    rows = errors_fn(cycles, header, grid - t0, pos) if errors_fn is not None else []
    for r in rows:
        r["sim_t_s"] = round(float(r["sim_t_s"]), 3)
    per = []
    tp = fn = fp = tn = 0
    for s in range(1, n + 1):
        flags = [bool(c.suspects[c.sysids.index(s)]) for c in cycles if s in c.sysids and c.mask[c.sysids.index(s)]]
        liar = s in liars
        k = sum(flags)
        per.append({"sysid": s, "label": vs[s - 1].label, "liar": liar, "cycles": len(flags), "suspect_cycles": k,
                    "tpr": (k / len(flags) if flags else None) if liar else None, "fpr": None if liar else (k / len(flags) if flags else None)})
        if liar:
            tp, fn = tp + k, fn + len(flags) - k
        else:
            fp, tn = fp + k, tn + len(flags) - k
    hd = [r["err_defense_m"] for r in rows if not r["byzantine"] and math.isfinite(r["err_defense_m"])]
    hb = [r["err_mean_m"] for r in rows if not r["byzantine"] and math.isfinite(r["err_mean_m"])]
    per_d = [_nanmed(np.array([r["err_defense_m"] for r in rows if r["sysid"] == s], float)) for s in range(1, n + 1) if s not in liars]
    per_b = [_nanmed(np.array([r["err_mean_m"] for r in rows if r["sysid"] == s], float)) for s in range(1, n + 1) if s not in liars]
    summ = gw.summary(float(grid[-1]))
    summary = {
        "method": "recorded positions (interpolated to the report ticks) -> the SITL's sensing + sim.attacks (sim.sitl.Swarm.peer_reports) "
                  "-> SWARM_PEER_REPORT + GLOBAL_POSITION_INT bytes -> Decoder -> Gateway; truth = the recorded positions",
        "vehicles": mapping, "byzantine": list(liars), "attack": ",".join(f"{k}={v}" if k != "model" else str(v) for k, v in scfg.attack),
        "world_scale_m": scfg.world_scale_m, "peer_noise_std_m": scfg.peer_noise_std_m, "report_rate_hz": scfg.report_rate_hz,
        "sensing_range_m": scfg.sensing_range_m if math.isfinite(scfg.sensing_range_m) else None, "seed": scfg.seed,
        "landmarks": len(lms), "cycles": len(cycles), "ticks": int(len(grid)),
        "window_s": [round(float(grid[0] - t0), 3), round(float(grid[-1] - t0), 3)],
        "defense": gcfg.defense, "baseline": gcfg.baseline,
        "honest": {"defense_m": _nanmed(np.array(per_d, float)), "baseline_m": _nanmed(np.array(per_b, float)),
                   "defense_p95_m": float(np.percentile(hd, 95)) if hd else None, "baseline_p95_m": float(np.percentile(hb, 95)) if hb else None,
                   "what": "median over cycles per honest vehicle, then the median over honest vehicles (p95: over all honest vehicle-cycles)"},
        "per_reporter": per, "tpr": tp / (tp + fn) if tp + fn else None, "fpr": fp / (fp + tn) if fp + tn else None,
        "cycles_untrusted": (summ.get("verdict") or {}).get("cycles_untrusted"),
        "suspects_last": [d["sysid"] for d in summ.get("suspects", [])],
        "gateway_counters": {k: v for k, v in summ.get("counters", {}).items() if v},
    }
    return SynthResult(summary, rows, cycles)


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
