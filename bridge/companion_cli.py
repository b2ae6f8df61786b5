"""``swarmguard companion``: the companion-computer emulator on the command line (floor 6, beside bridge/commands.py).

Registered from bridge/cli.py with one line, so the command lives apart from the other bridge commands.
"""

from __future__ import annotations

import asyncio
import math
import signal
from typing import Any, Optional

import typer

__all__ = ["register"]


def build_config(*, byzantine: str, attack: str, peer_noise: float, sensing_range: float, world_scale: float, report_rate: float,
                 sysids: str, mission: str | None, origin: str | None, max_age: float, seed: int, compid: int) -> Any:
    """The flags -> a :class:`bridge.companion.CompanionConfig` (``ValueError`` naming the flag)."""
    from bridge.commands import parse_origin
    from bridge.companion import CompanionConfig
    from sim.sitl.cli import parse_attack, parse_ids
    from sim.sitl.missions import MissionError, load_mission

    kw: dict[str, Any] = {}
    roster = None
    if mission:
        try:
            ms = load_mission(mission, world_scale_m=world_scale, seed=seed)
        except MissionError as exc:
            raise ValueError(f"--mission: {exc}") from None
        kw["landmarks_ned_m"] = ms.landmarks_ned_m
        if ms.home is not None:
            kw["origin"] = tuple(ms.home)
        if ms.n_agents:
            roster = tuple(range(1, ms.n_agents + 1))
    o = parse_origin(origin)
    if o is not None:
        kw["origin"] = o
    if sysids:
        try:
            roster = parse_ids(sysids)
        except ValueError as exc:
            raise ValueError(str(exc).replace("--byzantine", "--sysids")) from None
    byz = parse_ids(byzantine) if byzantine else ()
    att = parse_attack(attack)
    try:
        return CompanionConfig(report_rate_hz=report_rate, peer_noise_std_m=peer_noise, sensing_range_m=sensing_range,
                               world_scale_m=world_scale, byzantine=byz, attack=att, seed=seed, sysids=roster,
                               max_age_s=max_age, compid=compid, **kw)
    except ValueError as exc:
        msg = str(exc)
        for field, flag in (("report_rate_hz", "--report-rate"), ("peer_noise_std_m", "--peer-noise"), ("sensing_range_m", "--sensing-range"),
                            ("world_scale_m", "--world-scale"), ("max_age_s", "--max-age"), ("byzantine", "--byzantine"),
                            ("sysids", "--sysids"), ("compid", "--compid"), ("seed", "--seed")):
            msg = msg.replace(f"CompanionConfig.{field}", flag)
        raise ValueError(msg) from None


def register(app: typer.Typer) -> None:
    """Add ``swarmguard companion`` to the CLI."""

    @app.command("companion")
    def companion(
        urls: list[str] = typer.Argument(..., help="Autopilot links: tcp://127.0.0.1:5762 (ArduPilot SERIAL1, 5760+10i in the project's SITL), udpin://127.0.0.1:14550 (PX4's GCS link), udpin://127.0.0.1:14540 ..."),
        to: list[str] = typer.Option([], "--to", help="Where the reports go (repeatable), e.g. udpout://127.0.0.1:14600 = the gateway's udpin://127.0.0.1:14600?companion link (default: back on each vehicle's autopilot link)."),
        byzantine: str = typer.Option("", "--byzantine", help="Sysids whose companions lie, e.g. 2 or 2,4-5."),
        attack: str = typer.Option("bias,mu=0.5,sigma=0.1", "--attack", help="The liars' attack: model[,key=value...] (sim.attacks; scenario units x --world-scale)."),
        peer_noise: float = typer.Option(0.0, "--peer-noise", help="Std-dev (m) of the noise on sensed relative positions."),
        sensing_range: float = typer.Option(math.inf, "--sensing-range", help="Metres; farther entities are not reported."),
        world_scale: float = typer.Option(10.0, "--world-scale", help="Metres per scenario unit (.toml missions, attack parameters)."),
        mission: Optional[str] = typer.Option(None, "--mission", help="Mission file (.plan/.waypoints/.toml): landmarks, roster, origin."),
        origin: Optional[str] = typer.Option(None, "--origin", help="Frame origin lat,lon,alt (default: the mission's home, else the first valid home heard)."),
        report_rate: float = typer.Option(10.0, "--report-rate", help="Report cycles per second."),
        sysids: str = typer.Option("", "--sysids", help="Speak only for these vehicles, e.g. 1-3 (default: the mission's, else every vehicle heard)."),
        max_age: float = typer.Option(1.0, "--max-age", help="A vehicle's own position older than this (s) is stale: no reports from or about it."),
        compid: int = typer.Option(191, "--compid", help="Component id to speak as (191 = MAV_COMP_ID_ONBOARD_COMPUTER)."),
        seed: int = typer.Option(0, "--seed", help="Seed of the sensing noise and attacks."),
        signing_key_file: Optional[str] = typer.Option(None, "--signing-key-file", help="MAVLink 2 signing key file: sign everything sent, verify what the autopilots send."),
        allow_unsigned: bool = typer.Option(False, "--allow-unsigned", help="With --signing-key-file: accept unsigned autopilot packets (counted)."),
        duration: Optional[float] = typer.Option(None, "--duration", help="Stop after this many seconds (default: Ctrl-C)."),
        summary_json: Optional[str] = typer.Option(None, "--summary-json", help="Write the counters and what was known per vehicle to this JSON file."),
    ) -> None:
        """Emulate each vehicle's companion computer: read real autopilots' positions, send the SWARM_PEER_REPORTs
        their sensors would give (liars included) on their behalf (sysid, compid 191)."""
        import json

        import torch
        from rich.console import Console

        torch.set_num_threads(1)
        from bridge.commands import _signing
        from bridge.companion import Companion, CompanionEdge
        from bridge.links import LinkError, parse_url

        console = Console(stderr=True, soft_wrap=True, highlight=False)
        try:
            try:
                for u in list(urls) + list(to):
                    if parse_url(u).kind == "tlog":
                        raise ValueError(f"{u}: the companion needs live links (a .tlog is read-only)")
                if duration is not None and not (math.isfinite(duration) and duration > 0):
                    raise ValueError(f"--duration must be > 0, got {duration}")
                cfg = build_config(byzantine=byzantine, attack=attack, peer_noise=peer_noise, sensing_range=sensing_range,
                                   world_scale=world_scale, report_rate=report_rate, sysids=sysids, mission=mission, origin=origin,
                                   max_age=max_age, seed=seed, compid=compid)
                signing = _signing(signing_key_file, allow_unsigned)
                comp = Companion(cfg)
                edge = CompanionEdge(urls, comp, to=to, signing=signing)
            except (ValueError, LinkError) as exc:
                console.print(f"[red]error:[/red] {exc}")
                raise typer.Exit(2) from None
            state: dict[str, Any] = {"signal": None}

            async def main() -> None:
                stop = asyncio.Event()
                loop = asyncio.get_running_loop()
                for sig in (signal.SIGINT, signal.SIGTERM):
                    try:
                        loop.add_signal_handler(sig, lambda s=sig: (state.__setitem__("signal", s), stop.set()))
                    except (NotImplementedError, RuntimeError):
                        pass
                await edge.start()
                console.print(f"[bold]swarmguard companion[/bold]: {len(urls)} autopilot link(s) -> "
                              f"{', '.join(to) if to else 'the autopilot links'}; compid {cfg.compid}, {cfg.report_rate_hz:g} Hz, "
                              f"{len(cfg.landmarks_ned_m)} landmarks, liars {list(cfg.byzantine) or 'none'}"
                              f"{', signing ' + signing.mode if signing.mode != 'off' else ''}. Ctrl-C to stop.")
                await edge.run(stop, duration_s=duration)

            try:
                asyncio.run(main())
            except LinkError as exc:
                console.print(f"[red]error:[/red] {exc}")
                raise typer.Exit(2) from None
        except KeyboardInterrupt:
            console.print("interrupted")
            raise typer.Exit(130) from None
        c = edge.counters()
        console.print("counters: " + ", ".join(f"{k}={v}" for k, v in c.items() if v))
        stale = {s: n for s, n in comp.stale.items() if n}
        if stale:
            console.print("stale (ticks without a fresh own position, no reports): " + ", ".join(f"sysid {s}: {n}" for s, n in sorted(stale.items())))
        if summary_json:
            with open(summary_json, "w", encoding="utf-8") as f:
                json.dump({**comp.summary(), "counters": c}, f, indent=1)
        if state["signal"] is not None:
            console.print("interrupted")
            raise typer.Exit(130)
