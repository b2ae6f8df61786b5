"""``swarmguard sitl``: start a swarm of loopback MAVLink vehicles. Thin layer over :mod:`sim.sitl`."""

from __future__ import annotations

import ast
import math
from typing import Any, Optional

import typer

from sim.interrupt import Interrupted, interruptible

__all__ = ["register", "mission_liars", "parse_attack", "parse_ids"]


def parse_ids(text: str) -> tuple[int, ...]:
    """``"2,5-7"`` -> ``(2, 5, 6, 7)``; raises ``ValueError`` naming the bad part."""
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ValueError(f"--byzantine: {part!r} is not a sysid or a range like 2-4") from None
    return tuple(out)


def _value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_attack(text: str) -> dict[str, Any]:
    """``"bias,mu=0.5,sigma=0.1"`` or ``"model=replacement,low=-1,high=1"`` -> a dict for ``sim.attacks.attack_from_dict``.

    Values are Python literals (numbers, tuples like ``(1.0,0.0)``); ``inner.<k>=v`` fills an on_off
    attack's inner model.
    """
    d: dict[str, Any] = {}
    parts = _split_top(text)
    if parts and "=" not in parts[0]:
        d["model"] = parts.pop(0).strip()
    for part in parts:
        if "=" not in part:
            raise ValueError(f"--attack: {part!r} is not key=value")
        k, v = (s.strip() for s in part.split("=", 1))
        if k.startswith("inner."):
            d.setdefault("inner", {})[k[6:]] = _value(v)
        else:
            d[k] = _value(v)
    return d


def _split_top(text: str) -> list[str]:
    """Split on commas outside parentheses/brackets."""
    parts, depth, cur = [], 0, []
    for ch in text:
        if ch in "([":
            depth += 1
        elif ch in ")]":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    if "".join(cur).strip():
        parts.append("".join(cur))
    return [p for p in parts if p.strip()]


def mission_liars(attack_cfg: Any, n_vehicles: int, seed: int) -> tuple[int, ...]:
    """Sysids of a scenario file's liars: its ``malicious`` indices + 1, or ``fraction`` of the swarm drawn with ``seed``."""
    import torch

    from sim.attacks import n_liars

    if attack_cfg.malicious is not None:
        bad = [i for i in attack_cfg.malicious if i >= n_vehicles]
        if bad:
            raise ValueError(f"--mission: attack.malicious index {bad[0]} is not one of the {n_vehicles} vehicles")
        return tuple(sorted(i + 1 for i in attack_cfg.malicious))
    k = n_liars(attack_cfg.fraction, n_vehicles)
    g = torch.Generator().manual_seed(seed)
    return tuple(sorted(int(i) + 1 for i in torch.randperm(n_vehicles, generator=g)[:k]))


def _fidelity_options(autopilot: str, realism: str, link_fault: list[str], param: list[str]) -> dict[str, Any]:
    """SitlConfig fields from --realism, --link-fault and --param (ValueError naming the option on bad input)."""
    from sim.sitl.linkfault import parse_link_fault
    from sim.sitl.realism import parse_realism

    kw: dict[str, Any] = {}
    if realism:
        kw["realism"] = parse_realism(realism, autopilot)
    if link_fault:
        kw["link_faults"] = tuple(parse_link_fault(t) for t in link_fault)
    if param:
        params: dict[str, float] = {}
        for item in param:
            name, sep, val = item.partition("=")
            try:
                if not sep:
                    raise ValueError
                params[name.strip()] = float(val)
            except ValueError:
                raise ValueError(f"--param: {item!r} is not NAME=NUMBER") from None
        kw["params"] = params
    return kw


def register(app: typer.Typer) -> None:
    """Add ``swarmguard sitl`` and ``swarmguard dialect`` to the CLI."""
    register_dialect(app)

    @app.command("sitl")
    @interruptible
    def sitl(
        vehicles: Optional[int] = typer.Option(None, "--vehicles", "-n", help="Number of vehicles (sysid 1..N); default: the .toml mission's n_agents, else 3."),
        autopilot: str = typer.Option("px4", "--autopilot", help="px4 (UDP 14540+i) or ardupilot (TCP 5760+10i)."),
        speedup: float = typer.Option(1.0, "--speedup", help="Simulated seconds per wall second."),
        mission: Optional[str] = typer.Option(None, "--mission", help="Landmarks from a .plan, .waypoints or .toml file (mission_files/); default: cooperative navigation's N landmarks drawn with --seed."),
        byzantine: str = typer.Option("", "--byzantine", help="Sysids that falsify their peer reports, e.g. 2,4-5."),
        attack: str = typer.Option("bias", "--attack", help="Attack of the Byzantine vehicles: model[,key=value...] (sim.attacks models; scenario units x --world-scale); 'bias' alone = the paper's N(500, 1000), sim.attacks.BiasAttack's defaults, as in `swarmguard demo`."),
        host: str = typer.Option("127.0.0.1", "--host", help="Address to bind/send to."),
        udp_remote_base: int = typer.Option(14540, "--udp-remote-base", help="PX4: vehicle i sends to this port + i*stride."),
        udp_remote_stride: int = typer.Option(1, "--udp-remote-stride", help="PX4: port step (0: all vehicles to one port, e.g. QGC's 14550)."),
        udp_local_base: int = typer.Option(14580, "--udp-local-base", help="PX4: vehicle i binds this port + i (0: ephemeral)."),
        gcs_link_base: Optional[int] = typer.Option(None, "--gcs-link-base", help="PX4: a second link per vehicle like PX4 SITL's GCS link: vehicle i binds this port + i (PX4: 18570; 0: ephemeral) and sends to --gcs-link-port."),
        gcs_link_port: int = typer.Option(14550, "--gcs-link-port", help="PX4: where every vehicle's GCS link sends (PX4: 14550)."),
        tcp_base: int = typer.Option(5760, "--tcp-base", help="ArduPilot: vehicle i listens on this port + 10*i (0: ephemeral)."),
        telemetry_rate: float = typer.Option(20.0, "--telemetry-rate", help="Hz of GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE."),
        tick_rate: float = typer.Option(50.0, "--tick-rate", help="Hz of the simulator loop."),
        peer_rate: float = typer.Option(10.0, "--peer-rate", help="Hz of SWARM_PEER_REPORT cycles (0: off, as a real autopilot; `swarmguard companion` then sends them)."),
        peer_noise: float = typer.Option(0.0, "--peer-noise", help="Std-dev (m) of the noise on sensed relative positions."),
        sensing_range: float = typer.Option(math.inf, "--sensing-range", help="Metres; farther entities are not reported."),
        world_scale: float = typer.Option(10.0, "--world-scale", help="Metres per scenario unit (.toml scenarios, attack parameters)."),
        truth_log: Optional[str] = typer.Option(None, "--truth-log", help="Write the JSON-lines truth log (true positions, liars, what they sent) here."),
        seed: int = typer.Option(0, "--seed", help="Seed of the simulator's generator (noise, attacks) and of a .toml scenario's drawn landmarks."),
        max_distance: float = typer.Option(5000.0, "--max-distance", help="Metres from home: farther mission landmarks are an error, farther setpoint targets are dropped."),
        duration: Optional[float] = typer.Option(None, "--duration", help="Stop after this many wall seconds (default: until Ctrl-C)."),
        signing_key_file: Optional[str] = typer.Option(None, "--signing-key-file", help="MAVLink 2 signing key file (passphrase line, 64 hex digits or 32 raw bytes; docs/bridge.md): sign everything sent."),
        require_signing: bool = typer.Option(False, "--require-signing", help="With --signing-key-file: drop unsigned input too (default: accept it, counted)."),
        realism: str = typer.Option("", "--realism", help="Real-autopilot quirks: real (the flavour's), px4, ardupilot, and/or key=value (gps_fix_delay_s=10.4, zero_position_before_fix=true, home_delay_s, arming_delay_s, home_q_nan, streams_on_request)."),
        link_fault: list[str] = typer.Option([], "--link-fault", help="Link faults, repeatable: loss=PCT,latency=MS,jitter=MS,dup=PCT,reorder=PCT,outage=START+DUR,dir=tx|rx|both,vehicles=2;4-5,seed=N (simulated time)."),
        param: list[str] = typer.Option([], "--param", help="Initial autopilot parameter NAME=VALUE, repeatable (e.g. RTL_RETURN_ALT=15)."),
        autopilot_rates: bool = typer.Option(False, "--autopilot-rates", help="Position streams at the flavour's own default rates instead of --telemetry-rate."),
    ) -> None:
        """Start N simulated multirotors speaking MAVLink 2 on loopback (PX4 or ArduPilot flavour)."""
        from rich.console import Console

        console = Console(stderr=True, soft_wrap=True, highlight=False)
        from pathlib import Path

        for flag, path in (("--mission", mission), ("--signing-key-file", signing_key_file)):
            if path and not Path(path).is_file():  # before any heavy import
                console.print(f"[red]error:[/red] {flag} {path}: no such file")
                raise typer.Exit(2)
        console.print("swarmguard sitl: starting ...")
        try:
            from sim.sitl.config import SitlConfig
            from sim.sitl.missions import MissionError, load_mission
            from sim.sitl.net import serve

            try:
                kw: dict[str, Any] = {}
                ms = None
                if mission:
                    ms = load_mission(mission, world_scale_m=world_scale, seed=seed, max_distance_m=max_distance)
                    kw["landmarks_ned_m"] = ms.landmarks_ned_m
                    if not ms.landmarks_ned_m:
                        console.print(f"[yellow]warning:[/yellow] {mission}: no landmarks (no position items)")
                    if ms.home is not None:
                        kw["home_lat_deg"], kw["home_lon_deg"], kw["home_alt_m"] = ms.home
                n_vehicles = vehicles if vehicles is not None else (ms.n_agents if ms is not None and ms.n_agents else 3)
                if ms is None:  # cooperative navigation's landmarks (one per vehicle), as a .toml scenario draws them
                    from sim.sitl.missions import scenario_landmarks

                    if n_vehicles >= 1:  # (the scenario needs 2 agents: one vehicle gets the first of 2 landmarks)
                        kw["landmarks_ned_m"] = scenario_landmarks(max(2, n_vehicles), world_scale_m=world_scale, seed=seed,
                                                                   max_distance_m=max_distance)[:n_vehicles]
                byz = parse_ids(byzantine)
                attack_cfg = None
                if byz:
                    from sim.attacks import attack_from_dict

                    d = parse_attack(attack)
                    attack_cfg = attack_from_dict({**d, "malicious": tuple(b - 1 for b in byz)}, where="--attack")
                    attack = repr(attack_cfg.model)  # the resolved model, defaults filled in
                elif ms is not None and ms.attack is not None:
                    attack_cfg = ms.attack
                    byz = mission_liars(ms.attack, n_vehicles, seed)
                    attack = f"{ms.attack.model!r} (the file's [attack])"
                from bridge.signing import SigningError, SigningPolicy

                if require_signing and not signing_key_file:
                    raise ValueError("--require-signing needs --signing-key-file")
                try:
                    signing = SigningPolicy.from_key_file(signing_key_file, allow_unsigned=not require_signing) if signing_key_file else None
                except SigningError as exc:
                    raise ValueError(f"--signing-key-file: {exc}") from None
                kw.update(_fidelity_options(autopilot, realism, link_fault, param))
                cfg = SitlConfig(
                    n_vehicles=n_vehicles, autopilot=autopilot, speedup=speedup, host=host,  # type: ignore[arg-type]
                    udp_remote_base=udp_remote_base, udp_remote_stride=udp_remote_stride, udp_local_base=udp_local_base,
                    udp_gcs_local_base=gcs_link_base, udp_gcs_remote_port=gcs_link_port,
                    tcp_base=tcp_base, telemetry_rate_hz=None if autopilot_rates else telemetry_rate, tick_rate_hz=tick_rate, peer_report_rate_hz=peer_rate,
                    peer_noise_std_m=peer_noise, sensing_range_m=sensing_range, world_scale_m=world_scale, byzantine=byz,
                    attack=attack_cfg, truth_log=truth_log, seed=seed, max_distance_m=max_distance, **kw,
                )
            except (ValueError, MissionError) as exc:
                console.print(f"[red]error:[/red] {exc}")
                raise typer.Exit(2) from None

            def ready(eps: list[str]) -> None:
                where = mission or f"cooperative navigation's, drawn with --seed {seed}; --mission FILE for others"
                console.print(f"[bold]swarmguard sitl[/bold]: {cfg.n_vehicles} {cfg.autopilot} vehicles, {len(cfg.landmarks_ned_m)} landmarks ({where}), speedup {cfg.speedup:g}")
                for e in eps:
                    console.print(f"  {e}")
                if byz:
                    console.print(f"  byzantine sysids {list(byz)}: {attack}")
                if signing is not None:
                    console.print(f"  MAVLink 2 signing: {signing.mode}")
                console.print("Ctrl-C to stop.")

            got: list[str] = []
            try:
                counters = serve(cfg, duration_s=duration, on_ready=ready, signing=signing, on_signal=got.append)
            except OSError as exc:
                console.print(f"[red]error:[/red] {exc.strerror if exc.strerror else exc} (--udp-local-base / --tcp-base pick other ports)")
                raise typer.Exit(2) from None
            nz = {k: v for k, v in counters.items() if v}
            console.print("counters: " + ", ".join(f"{k}={v}" for k, v in nz.items()))
            if got:
                raise Interrupted(kept=[f"truth log {truth_log}" if truth_log else ""], signal_name=got[0])
            console.print("stopped" + (f": --duration {duration:g} s" if duration is not None else ""))
        except Interrupted:
            raise
        except KeyboardInterrupt:
            # Ctrl-C before serve() installed its handlers (config, mission, imports, binding): no traceback
            raise Interrupted(kept=[]) from None


def register_dialect(app: typer.Typer) -> None:
    """Add ``swarmguard dialect`` (the SWARM_PEER_REPORT dialect for standard MAVLink tools)."""

    @app.command("dialect", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def dialect_cmd(
        ctx: typer.Context,
        action: str = typer.Argument(..., help="path | export DIR | run TOOL ARGS..."),
    ) -> None:
        """The swarmguard MAVLink dialect for pymavlink tools: `path` prints the generated module, `export DIR`
        writes swarmguard.py and the XML definitions into DIR (for MAVLINK_DIALECT / MDEF), `run TOOL ARGS`
        runs a pymavlink tool (mavlogdump.py, mavproxy.py ...) with the dialect registered in-process."""
        from rich.console import Console

        from sim.sitl import dialect

        console = Console(stderr=True, soft_wrap=True, highlight=False)
        args = list(ctx.args)
        try:
            if action == "path":
                print(dialect.module_path())
            elif action == "export":
                if len(args) != 1:
                    raise ValueError("usage: swarmguard dialect export DIR")
                for line in dialect.export(args[0]):
                    print(line)
            elif action == "run":
                if not args:
                    raise ValueError("usage: swarmguard dialect run TOOL [ARGS...]  (e.g. mavlogdump.py --dialect swarmguard x.tlog)")
                raise typer.Exit(dialect.run_tool(args))
            else:
                raise ValueError(f"unknown action {action!r} (path, export DIR, run TOOL ...)")
        except (ValueError, OSError) as exc:
            console.print(f"[red]error:[/red] {exc}")
            raise typer.Exit(2) from None
