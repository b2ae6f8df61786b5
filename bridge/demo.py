"""``swarmguard demo``: the embedded SITL swarm, the consensus gateway and the policy loop, end to end.

:func:`run_demo` starts the project's SITL (:mod:`sim.sitl`, PX4 flavour, in
this process on a background thread) on free loopback ports, with some
vehicles Byzantine (their SWARM_PEER_REPORTs corrupted by a ``sim.attacks``
model), opens the gateway on the port the vehicles send to, arms / takes off /
flies them with the policy (a checkpoint, or the scripted go-to-landmark
fallback) for a bounded duration with a rich live view, and writes a run folder:

==================  ==============================================================
``config.json``     the demo's settings, liar sysids, landmarks
``traffic.tlog``    every MAVLink packet received and sent (replayable)
``truth.jsonl``     the simulator's truth log (true positions; never on the wire)
``consensus.csv``   per fused cycle and vehicle: consensus error vs truth (m) with
                    the defense and with plain averaging of the same reports
``demo.png``        true trajectories + consensus error over time (both fusions)
``summary.json``    the figures of the summary table
``gateway_summary.json``  the gateway's summary (schema ``swarmguard.summary/1``, as
                    ``gateway --summary-json``), with ``fly`` and ``demo`` sections
==================  ==============================================================

Error figures use the SITL's truth log only: the consensus error of a
receiver is the mean over every entity (vehicles and landmarks) of the
distance between its fused estimate and the true position at the report time.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bridge.fly import CheckpointPolicy, FlightController, FlyConfig, ScriptedPolicy, resolve_policy
from bridge.gateway import CycleResult, Edge, Gateway, GatewayConfig, StreamRequester
from bridge.replay import TlogWriter

__all__ = ["DemoConfig", "DemoResult", "run_demo", "consensus_errors", "read_truth"]


@dataclass(frozen=True)
class DemoConfig:
    """Settings of ``swarmguard demo``. Bad values raise ``ValueError`` naming the field."""

    vehicles: int = 5
    """Number of vehicles (sysid 1..N) and of landmarks."""
    byzantine: tuple[int, ...] | None = None
    """Sysids of the liars; None = ``malicious`` of them drawn with ``seed``."""
    malicious: int | None = None
    """Number of liars when ``byzantine`` is None; None = floor(0.4 N) (40 % of the swarm at N = 5)."""
    attack: str = "bias"
    """Attack model name (``sim.attacks``: bias, replacement, colluding, stealthy, on_off, self_position)."""
    attack_params: dict = field(default_factory=dict)
    """Fields of the attack model, in scenario units (x world_scale_m metres); missing ones take the model's defaults
    (``sim.attacks``: bias = the paper's N(500, 1000), the one place that defines it)."""
    defense: str = "geomed_su"
    """Gateway fusion (``agents.consensus.make_defense`` name)."""
    duration_s: float = 30.0
    """Wall seconds to fly."""
    policy: str = "auto"
    """``auto`` = the shipped defended policy for ``vehicles`` (``coop_nav_n3/5/9``; the scripted reference when none
    ships for that size), ``scripted``, or a checkpoint file / run folder / shipped name (``bridge.fly.resolve_policy``)."""
    out_dir: str | None = None
    """Run folder; None = ``runs/demo__<time>``."""
    speedup: float = 1.0
    """SITL simulated seconds per wall second."""
    world_scale_m: float = 10.0
    """Metres per scenario unit."""
    seed: int = 0
    """Seeds the landmark layout, the liar draw and the SITL's attack noise."""
    live: bool = True
    """Show the rich live view."""
    signing_key_file: str | None = None
    """MAVLink 2 signing key file (``bridge.signing.load_key``): the SITL and the gateway sign and require signatures."""
    allow_unsigned: bool = False
    """With a key: the gateway accepts unsigned packets too (counted)."""
    max_claim_distance_m: float = 1e6
    """The gateway's claim bound: offsets farther than this from the reporter are dropped and counted. The demo
    lets the paper's lies through (bias N(500, 1000) x 10 m: mostly 5-10 km, beyond the gateway's own default of
    3000 m, which would drop them before any fusion and leave the plain mean nothing to get wrong), so that what it
    shows is the geometric median against the plain mean on the same reports; 3000 shows the bound at work."""
    summary_json: str | None = None
    """Also write the gateway summary to this path (it is always in the run folder as ``gateway_summary.json``)."""

    def __post_init__(self) -> None:
        from sim.attacks import ATTACK_MODELS

        if isinstance(self.vehicles, bool) or not isinstance(self.vehicles, int) or not 2 <= self.vehicles <= 64:
            raise ValueError(f"DemoConfig.vehicles must be an int in 2..64, got {self.vehicles!r}")
        if self.byzantine is not None:
            b = tuple(self.byzantine)
            if any(isinstance(s, bool) or not isinstance(s, int) or not 1 <= s <= self.vehicles for s in b) or len(set(b)) != len(b):
                raise ValueError(f"DemoConfig.byzantine must be distinct sysids in 1..{self.vehicles}, got {self.byzantine!r}")
            object.__setattr__(self, "byzantine", tuple(sorted(b)))
        if self.malicious is None:
            object.__setattr__(self, "malicious", int(0.4 * self.vehicles))
        if isinstance(self.malicious, bool) or not isinstance(self.malicious, int) or not 0 <= self.malicious < self.vehicles:
            raise ValueError(f"DemoConfig.malicious must be an int in 0..{self.vehicles - 1}, got {self.malicious!r}")
        if self.attack not in ATTACK_MODELS:
            raise ValueError(f"DemoConfig.attack must be one of {sorted(ATTACK_MODELS)}, got {self.attack!r}")
        if not isinstance(self.attack_params, dict):
            raise ValueError("DemoConfig.attack_params must be a dict")
        for name in ("duration_s", "speedup", "world_scale_m", "max_claim_distance_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"DemoConfig.{name} must be a finite number > 0, got {v!r}")
        if self.duration_s > 24 * 3600:
            raise ValueError("DemoConfig.duration_s must be at most a day")
        from agents.consensus import DEFENSES

        if self.defense not in DEFENSES:
            raise ValueError(f"DemoConfig.defense must be one of {sorted(DEFENSES)}, got {self.defense!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"DemoConfig.seed must be an int >= 0, got {self.seed!r}")

    def liars(self) -> tuple[int, ...]:
        """The Byzantine sysids (explicit, or drawn from ``seed``)."""
        if self.byzantine is not None:
            return self.byzantine
        rng = np.random.default_rng(self.seed)
        return tuple(sorted(int(s) for s in rng.choice(np.arange(1, self.vehicles + 1), size=self.malicious, replace=False)))


@dataclass
class DemoResult:
    out_dir: Path
    summary: dict[str, Any]
    cycles: list[CycleResult]


# ---- truth and errors ---------------------------------------------------------------------


def read_truth(path: str | Path) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """The SITL truth log -> ``(header, t_s (T,), pos_ned_m (T, N, 3))``; bad lines are skipped."""
    header: dict[str, Any] = {}
    ts, ps = [], []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("kind") == "header":
                header = rec
            elif rec.get("kind") == "state":
                ts.append(float(rec["t"]))
                ps.append(rec["pos_ned_m"])
    if not ps:
        return header, np.zeros(0), np.zeros((0, 0, 3))
    return header, np.asarray(ts), np.asarray(ps, dtype=np.float64)


def consensus_errors(cycles: list[CycleResult], header: dict[str, Any], t_s: np.ndarray, pos: np.ndarray,
                     tol_ms: float = 3.0) -> list[dict[str, Any]]:
    """Per cycle and receiver: mean distance (m) of its fused / baseline estimates to the truth.

    A cycle is matched to the truth record whose time equals its ``time_boot_ms`` (within ``tol_ms``).
    """
    rows: list[dict[str, Any]] = []
    if not len(t_s):
        return rows
    lms = np.asarray(header.get("landmarks_ned_m", []), dtype=np.float64).reshape(-1, 3)
    liars = set(header.get("malicious_sysids", []))
    t_ms = t_s * 1000.0
    t0 = cycles[0].t if cycles else 0.0
    for k, c in enumerate(cycles):
        j = int(np.searchsorted(t_ms, c.time_boot_ms))
        cand = [i for i in (j - 1, j) if 0 <= i < len(t_ms)]
        if not cand:
            continue
        i = min(cand, key=lambda q: abs(t_ms[q] - c.time_boot_ms))
        if abs(t_ms[i] - c.time_boot_ms) > tol_ms:
            continue
        truth = np.full((len(c.entities), 3), np.nan)
        for e, (kind, ident) in enumerate(c.entities):
            if kind == 0 and 1 <= ident <= pos.shape[1]:
                truth[e] = pos[i, ident - 1]
            elif kind == 1 and ident < len(lms):
                truth[e] = lms[ident]
        for r, s in enumerate(c.sysids):
            err_d = np.linalg.norm(c.fused[r] - truth, axis=-1)
            err_b = np.linalg.norm(c.baseline[r] - truth, axis=-1) if c.baseline is not None else np.full(len(truth), np.nan)
            rows.append({"cycle": k, "t_s": round(c.t - t0, 4), "sim_t_s": round(float(t_s[i]), 4), "sysid": s,
                         "byzantine": int(s in liars), "err_defense_m": float(np.nanmean(err_d)) if np.isfinite(err_d).any() else math.nan,
                         "err_mean_m": float(np.nanmean(err_b)) if np.isfinite(err_b).any() else math.nan,
                         "suspect": int(bool(c.suspects[r])), "score": float(c.scores[r])})
    return rows


def _landmarks(cfg: DemoConfig, alt_m: float) -> tuple[tuple[float, float, float], ...]:
    """N landmarks uniform in [-1, 1]^2 scenario units (as cooperative navigation), NED metres."""
    g = torch.Generator().manual_seed(cfg.seed)
    xy = (torch.rand(cfg.vehicles, 2, generator=g, dtype=torch.float64) * 2 - 1) * cfg.world_scale_m
    return tuple((float(p[1]), float(p[0]), -alt_m) for p in xy)  # (north = y, east = x, down)


# ---- the run -----------------------------------------------------------------------------------


def run_demo(cfg: DemoConfig, console: Any = None, web: Any = None) -> DemoResult:
    """Run the demo (blocking; see the module docstring). Returns the run folder and the summary.
    Ctrl-C / SIGTERM (main thread) end the flight early; the run folder is still written (``interrupted`` in the summary).
    ``web``: a started :class:`bridge.web.MapServer` (``--web``) fed from the demo's edge."""
    from rich.console import Console

    console = console or Console()
    fly_cfg = FlyConfig(world_scale_m=cfg.world_scale_m, time_scale=cfg.speedup)
    checkpoint, which = resolve_policy(cfg.policy, cfg.vehicles)
    policy = CheckpointPolicy(checkpoint, fly_cfg) if checkpoint else ScriptedPolicy(fly_cfg)
    if checkpoint and policy.n_agents != cfg.vehicles:
        raise ValueError(f"--policy {checkpoint}: trained for {policy.n_agents} agents, the demo flies {cfg.vehicles} (use --vehicles {policy.n_agents})")
    console.print(f"policy: {which}")
    out = Path(cfg.out_dir) if cfg.out_dir else Path("runs") / f"demo__{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    liars = cfg.liars()
    lms = _landmarks(cfg, fly_cfg.takeoff_alt_m)
    (out / "config.json").write_text(json.dumps({"demo": asdict(cfg), "byzantine_sysids": list(liars), "landmarks_ned_m": lms,
                                                 "policy": checkpoint or "scripted", "policy_why": which}, indent=2))
    stopped: list[str] = []  # the signal that stopped the flight (Ctrl-C / SIGTERM), if one did
    cycles, ctl, counters, gw_summary = asyncio.run(_run(cfg, out, policy, fly_cfg, liars, lms, console, web, stopped))
    header, t_s, pos = read_truth(out / "truth.jsonl")
    rows = consensus_errors(cycles, header, t_s, pos)
    _write_csv(rows, out / "consensus.csv")
    summary = _summary(cfg, rows, cycles, liars, lms, pos, counters, ctl)
    summary["interrupted"] = bool(stopped)
    summary["signal"] = stopped[0] if stopped else None
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    gw_summary["demo"] = summary
    text = json.dumps(gw_summary, indent=2)
    (out / "gateway_summary.json").write_text(text)
    if cfg.summary_json:
        Path(cfg.summary_json).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.summary_json).write_text(text)
    _plot(out / "demo.png", rows, pos, lms, liars, cfg)
    _print_summary(console, summary, out)
    result = DemoResult(out, summary, cycles)
    if stopped:
        from sim.interrupt import Interrupted

        raise Interrupted(kept=[f"{out} (traffic.tlog, truth.jsonl, consensus.csv, demo.png, summary.json; {len(cycles)} cycles)"],
                          result=result, signal_name=stopped[0])
    return result


async def _run(cfg: DemoConfig, out: Path, policy: Any, fly_cfg: FlyConfig, liars: tuple[int, ...], lms: tuple, console: Any, web: Any = None,
               stopped: list[str] | None = None):
    from sim.attacks import attack_from_dict
    from sim.sitl import SitlConfig, SitlThread

    base = SitlConfig()
    origin = (base.home_lat_deg, base.home_lon_deg, base.home_alt_m)
    gw = Gateway(GatewayConfig(defense=cfg.defense, origin=origin, sysids=tuple(range(1, cfg.vehicles + 1)),
                               landmark_ids=tuple(range(len(lms))), max_claim_distance_m=cfg.max_claim_distance_m))
    ctl = FlightController(gw, policy, fly_cfg)
    recorder = TlogWriter(out / "traffic.tlog")
    from bridge.signing import SigningPolicy, load_key

    key = load_key(cfg.signing_key_file) if cfg.signing_key_file else None
    if cfg.allow_unsigned and key is None:
        raise ValueError("--allow-unsigned needs --signing-key-file")
    edge = Edge(["udpin://127.0.0.1:0"], gw, controllers=[StreamRequester(), ctl], recorder=recorder,
                signing=SigningPolicy(key, allow_unsigned=cfg.allow_unsigned))
    edge.keep_cycles = True
    if web is not None:  # the live map: frames from this edge, the demo's landmarks as waypoints
        web.feed(gw).attach(edge)
        web.set_meta(waypoints=[list(p) for p in lms])
    try:
        await edge.start()
        port = edge.links[0].local_port
        attack = None
        if liars:
            attack = attack_from_dict({"model": cfg.attack, **cfg.attack_params, "malicious": tuple(s - 1 for s in liars)}, where="--attack")
        scfg = SitlConfig(n_vehicles=cfg.vehicles, autopilot="px4", speedup=cfg.speedup, udp_remote_base=port, udp_remote_stride=0,
                          udp_local_base=0, world_scale_m=cfg.world_scale_m, byzantine=liars, attack=attack, seed=cfg.seed,
                          landmarks_ned_m=lms, takeoff_alt_m=fly_cfg.takeoff_alt_m, truth_log=str(out / "truth.jsonl"),
                          multirotor=getattr(getattr(policy, "policy", None), "multirotor", None))  # the policy's velocity loop
        with SitlThread(scfg, signing=SigningPolicy(key)) as sitl:  # its own policy: the SITL verifies on its own
            view = asyncio.ensure_future(_live(cfg, edge, ctl, sitl, liars, lms, console))
            stop = asyncio.Event()

            def on_signal(name: str) -> None:
                if stopped is not None and not stopped:
                    stopped.append(name)
                stop.set()

            from sim.interrupt import stop_signals

            try:
                with stop_signals(asyncio.get_running_loop(), on_signal):
                    await edge.run(stop, duration_s=cfg.duration_s)
            finally:
                view.cancel()
                try:
                    await view
                except (asyncio.CancelledError, Exception):
                    pass
    finally:
        edge.close()
        recorder.close()
    counters = edge.counters()
    counters["tlog_records"] = recorder.records
    from bridge.links import now_us

    gw_summary = gw.summary(now_us() / 1e6, identity=getattr(edge, "identity", None), links=counters, extra={"fly": ctl.report()})
    return edge.cycles, ctl, counters, gw_summary


def _live_table(cfg: DemoConfig, edge: Edge, ctl: FlightController, truth: np.ndarray | None, liars: tuple[int, ...], lms: tuple, t: float):
    from rich.table import Table

    gw = edge.gateway
    last = gw.last
    tab = Table(title=f"swarmguard demo  t={t:5.1f}/{cfg.duration_s:g}s  defense={cfg.defense}  attack={cfg.attack}  liars={list(liars)}")
    for col in ("sysid", "role", "phase", "dist to landmark (m)", f"err {cfg.defense} (m)", "err mean (m)", "suspect score"):
        tab.add_column(col, justify="right")
    lm = np.asarray(lms)
    for s in range(1, cfg.vehicles + 1):
        dist = "-"
        if truth is not None and truth.shape[0] >= s:
            p = truth[s - 1]
            dist = f"{np.linalg.norm(lm[:, :2] - p[None, :2], axis=-1).min():.2f}"
        ed = eb = sc = "-"
        if last is not None and s in last.sysids and truth is not None:
            r = last.sysids.index(s)
            tr = np.array([truth[e[1] - 1] if e[0] == 0 else lm[e[1]] for e in last.entities])
            ed = f"{np.nanmean(np.linalg.norm(last.fused[r] - tr, axis=-1)):.2f}"
            if last.baseline is not None:
                eb = f"{np.nanmean(np.linalg.norm(last.baseline[r] - tr, axis=-1)):.1f}"
            sc = f"{last.scores[r]:.0f}" + (" [red]SUSPECT[/red]" if last.suspects[r] else "")
        tab.add_row(str(s), "[red]byzantine[/red]" if s in liars else "honest", ctl.phase(s), dist, ed, eb, sc)
    return tab


async def _live(cfg: DemoConfig, edge: Edge, ctl: FlightController, sitl: Any, liars: tuple[int, ...], lms: tuple, console: Any) -> None:
    """Refresh the live view at 4 Hz; truth positions come from the simulator (not the wire)."""
    from rich.live import Live

    t0 = time.monotonic()

    def truth() -> np.ndarray | None:
        try:
            return sitl.call(lambda srv: srv.swarm.pos.numpy().copy(), timeout_s=1.0)
        except Exception:
            return None

    loop = asyncio.get_running_loop()
    if not cfg.live or not getattr(console, "is_terminal", True):  # no live frames into a pipe
        while True:
            await asyncio.sleep(3600)
    with Live(console=console, refresh_per_second=4, transient=False) as live:
        while True:
            tr = await loop.run_in_executor(None, truth)
            live.update(_live_table(cfg, edge, ctl, tr, liars, lms, time.monotonic() - t0))
            await asyncio.sleep(0.25)


def _write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    fields = ["cycle", "t_s", "sim_t_s", "sysid", "byzantine", "err_defense_m", "err_mean_m", "suspect", "score"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else ("" if isinstance(v, float) else v)) for k, v in r.items()})


def _summary(cfg: DemoConfig, rows: list[dict[str, Any]], cycles: list[CycleResult], liars: tuple[int, ...], lms: tuple,
             pos: np.ndarray, counters: dict[str, int], ctl: FlightController) -> dict[str, Any]:
    honest = [r for r in rows if not r["byzantine"]]
    mid = len(cycles) // 2
    half = [r for r in honest if r["cycle"] >= mid]

    def med(key: str, rs: list) -> float:
        v = [r[key] for r in rs if math.isfinite(r[key])]
        return float(np.median(v)) if v else math.nan

    lm = np.asarray(lms)
    final = {}
    start = {}
    cov = {}
    if pos.shape[0]:
        for s in range(1, cfg.vehicles + 1):
            final[s] = float(np.linalg.norm(lm[:, :2] - pos[-1, s - 1, None, :2], axis=-1).min())
            start[s] = float(np.linalg.norm(lm[:, :2] - pos[0, s - 1, None, :2], axis=-1).min())
        for when, k in (("start", 0), ("final", -1)):  # each landmark's nearest vehicle (what the policies are scored by)
            cov[when] = float(np.linalg.norm(lm[:, None, :2] - pos[k, None, :, :2], axis=-1).min(1).mean())
    named = sorted(s for s, r in zip(cycles[-1].sysids, cycles[-1].suspects) if r) if cycles else []
    return {
        "vehicles": cfg.vehicles, "byzantine_sysids": list(liars), "attack": cfg.attack if liars else "none",
        "attack_params": _resolved_attack_params(cfg) if liars else {},
        "defense": cfg.defense, "duration_s": cfg.duration_s, "cycles": len(cycles),
        "consensus_err_defense_median_m": med("err_defense_m", half), "consensus_err_mean_median_m": med("err_mean_m", half),
        "suspects_named": named, "suspects_match_liars": named == sorted(liars),
        "start_dist_to_nearest_landmark_m": start, "final_dist_to_nearest_landmark_m": final,
        "start_coverage_m": cov.get("start"), "final_coverage_m": cov.get("final"),
        "phases": {s: ctl.phase(s) for s in range(1, cfg.vehicles + 1)},
        "packets_rx": counters.get("rx_ok", 0), "packets_tx": counters.get("tx_packets", 0),
        "dropped": {k: v for k, v in counters.items() if k.startswith("drop_") and v},
        "claims_too_far": counters.get("gateway_claims_too_far", 0),
        "trustworthy_majority": None if not cycles else bool(cycles[-1].trusted),
        "tlog_records": counters.get("tlog_records", 0),
    }


def _resolved_attack_params(cfg: DemoConfig) -> dict[str, Any]:
    """The attack model's fields with its defaults filled in (what the liars flew)."""
    import dataclasses

    from sim.attacks import attack_from_dict

    model = attack_from_dict({"model": cfg.attack, **cfg.attack_params, "malicious": (0,)}, where="--attack").model
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(model).items()}


def _plot(path: Path, rows: list[dict[str, Any]], pos: np.ndarray, lms: tuple, liars: tuple[int, ...], cfg: DemoConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    lm = np.asarray(lms)
    ax.scatter(lm[:, 1], lm[:, 0], marker="x", s=80, c="k", label="landmarks")
    liar_dashes = ["--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (8, 2))]
    for s in range(1, pos.shape[1] + 1 if pos.ndim == 3 else 1):  # every vehicle its own colour; liars dashed, each its own dash
        bad = s in liars
        k = sorted(liars).index(s) if bad else 0
        ax.plot(pos[:, s - 1, 1], pos[:, s - 1, 0], ls=liar_dashes[k % len(liar_dashes)] if bad else "-", c=f"C{(s - 1) % 10}",
                marker="x" if bad else None, markevery=max(1, len(pos) // 6), lw=1.6 if bad else 1.2,
                label=f"sysid {s}" + (" (byzantine)" if bad else ""))
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("true trajectories (SITL truth log)")
    ax.axis("equal")
    ax.legend(fontsize=7)
    honest = [r for r in rows if not r["byzantine"]]
    if honest:
        cyc = sorted({r["cycle"] for r in honest})
        by = {c: [r for r in honest if r["cycle"] == c] for c in cyc}
        t = [by[c][0]["t_s"] for c in cyc]
        for key, lab in (("err_defense_m", cfg.defense), ("err_mean_m", "mean (no defense)")):
            y = [np.nanmedian([r[key] for r in by[c]]) for c in cyc]
            ax2.plot(t, np.maximum(y, 1e-4), label=lab)
        ax2.set_yscale("log")
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("consensus error vs truth (m), median over honest vehicles")
    ax2.set_title(f"{cfg.attack} attack, {len(liars)} liars of {cfg.vehicles}")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class _PlainTable:
    """The summary as ``figure: value`` lines, for a stdout that is not a terminal (no box, no wrapping)."""

    def __init__(self, title: str) -> None:
        self.lines = [title]

    def add_row(self, figure: str, value: str) -> None:
        self.lines.append(f"  {figure}: {value}")


def _print_summary(console: Any, s: dict[str, Any], out: Path) -> None:
    from rich.table import Table

    tty = getattr(console, "is_terminal", True)
    tab = Table(title="swarmguard demo summary") if tty else _PlainTable("swarmguard demo summary")
    if tty:
        tab.add_column("figure")
        tab.add_column("value", justify="right")
    tab.add_row("vehicles / byzantine", f"{s['vehicles']} / {s['byzantine_sysids']}")
    tab.add_row("attack / defense", f"{s['attack']} {s['attack_params']} / {s['defense']}")
    tab.add_row("fused cycles", str(s["cycles"]))
    tab.add_row(f"consensus error, {s['defense']} (median, honest, 2nd half)", f"{s['consensus_err_defense_median_m']:.3f} m")
    tab.add_row("consensus error, plain mean (same reports)", f"{s['consensus_err_mean_median_m']:.1f} m")
    tab.add_row("suspects named", f"{s['suspects_named']} ({'= liars' if s['suspects_match_liars'] else '!= liars'})")
    fin = s["final_dist_to_nearest_landmark_m"]
    st = s["start_dist_to_nearest_landmark_m"]
    if fin:
        byz = set(s["byzantine_sysids"])
        tab.add_row("dist to nearest landmark, start -> end (m)",
                    ", ".join(f"{k}{' (byz)' if k in byz else ''}: {st[k]:.1f}->{fin[k]:.2f}" for k in fin))
        tab.add_row("landmark coverage (mean dist to nearest vehicle), start -> end",
                    f"{s['start_coverage_m']:.2f} -> {s['final_coverage_m']:.2f} m")
    tab.add_row("packets rx / tx / tlog records", f"{s['packets_rx']} / {s['packets_tx']} / {s['tlog_records']}")
    if s["dropped"]:
        tab.add_row("dropped", str(s["dropped"]))
    if tty:
        console.print(tab)
    else:
        for line in tab.lines:
            console.print(line, markup=False, highlight=False, soft_wrap=True)
    console.print(f"run folder: {out}", soft_wrap=True)
