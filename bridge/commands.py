"""``swarmguard gateway | fly | replay | demo``: thin typer commands over :mod:`bridge`.

Flags are validated before anything starts; errors print one line naming the
flag. Heavy imports happen inside the commands. Exit status (docs/bridge.md):
0 ok, 1 runtime failure (e.g. a vehicle failed to arm or take off), 2 usage or
input error (bad flag, bad file, a checkpoint that does not match the swarm),
130 interrupted (Ctrl-C / SIGTERM) -- the outputs (tlog, CSV, ``--summary-json``)
are written on every path.
"""

from __future__ import annotations

import ast
import math
from typing import Any, Optional

import typer

from sim.interrupt import Interrupted, interruptible, stop_signals

__all__ = ["register", "parse_origin", "parse_params"]


def _one_thread() -> None:
    """The gateway's problems are tiny (a few hundred points): torch's intra-op threads only
    add synchronisation (measured: a batched 3x3 solve takes ~5 ms with 2 threads on a loaded
    2-core machine vs ~25 us with 1), so the bridge's commands run torch single-threaded."""
    import torch

    torch.set_num_threads(1)


def _exists(ref: str) -> bool:
    """A checkpoint reference that can resolve (a path, a run folder or a shipped policy's name), checked before torch."""
    from pathlib import Path

    import agents

    return Path(ref).exists() or (Path(agents.__file__).parent / "shipped" / f"{ref}.pt").is_file()


def _check_inputs(console: Any, urls: list[str] = (), **files: str | None) -> None:
    """Files named on the command line exist (``.tlog`` links, ``flag=path``), checked before any heavy import
    (torch, numba, pymavlink), so a typo is an error at once. Exits 2 naming the flag or link."""
    from pathlib import Path

    for u in urls:
        path = u[len("file://"):] if u.startswith("file://") else (u if "://" not in u else None)
        if path is not None and not Path(path).is_file():
            _fail(console, f"{u}: no such file")
    for flag, path in files.items():
        if not path:
            continue
        name = "--" + flag.rstrip("_").replace("_", "-")
        if flag == "checkpoint":
            if not _exists(path):
                _fail(console, f"{name} {path}: no checkpoint there (no such file, run folder or shipped policy)")
        elif not Path(path).is_file():
            _fail(console, f"{name} {path}: cannot read it (no such file)")


def _fail(console: Any, msg: str) -> None:
    console.print(f"[red]error:[/red] {msg}")
    raise typer.Exit(2)


def parse_origin(text: str | None) -> tuple[float, float, float] | None:
    """``"47.39,8.54,488"`` -> ``(47.39, 8.54, 488.0)``; raises ``ValueError`` naming ``--origin``."""
    if text is None or not text.strip():
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--origin: {text!r} is not lat,lon,alt") from None
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"--origin: {text!r} is not three finite numbers lat,lon,alt")
    return vals  # type: ignore[return-value]


def parse_params(text: str, flag: str) -> dict[str, Any]:
    """``"beta=1,tol=1e-6"`` -> ``{"beta": 1, "tol": 1e-6}`` (values are Python literals)."""
    out: dict[str, Any] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if "=" not in part:
            raise ValueError(f"{flag}: {part!r} is not key=value")
        k, v = (s.strip() for s in part.split("=", 1))
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def mission_fields(path: str | None) -> dict[str, Any]:
    """What a mission file tells the gateway: the roster (``sysids`` 1..n of its vehicle count), the landmark ids
    (0..L-1) and the origin (its home), each only when the file has it. Raises ``ValueError`` naming ``--mission``."""
    if not path:
        return {}
    from sim.sitl.missions import MissionError, load_mission

    try:
        mis = load_mission(path)
    except MissionError as exc:
        raise ValueError(f"--mission: {exc}") from None
    out: dict[str, Any] = {}
    if mis.n_agents:
        out["sysids"] = tuple(range(1, mis.n_agents + 1))
    if mis.landmarks_ned_m:
        out["landmark_ids"] = tuple(range(len(mis.landmarks_ned_m)))
    if mis.home is not None:
        out["origin"] = tuple(mis.home)
    return out


def _gateway_cfg(defense: str, defense_params: str, max_age: float, sysids: str, origin: str | None, baseline: str,
                 mission: str | None = None, max_claim_m: float | None = None):
    from bridge.gateway import GatewayConfig
    from sim.sitl.cli import parse_ids

    fields = mission_fields(mission)
    try:
        ids = parse_ids(sysids) if sysids else None
    except ValueError as exc:
        raise ValueError(str(exc).replace("--byzantine", "--sysids")) from None
    if ids:
        fields["sysids"] = ids
    o = parse_origin(origin)
    if o is not None:
        fields["origin"] = o
    if max_claim_m is not None:
        fields["max_claim_distance_m"] = max_claim_m
    try:
        return GatewayConfig(defense=defense, defense_params=parse_params(defense_params, "--defense-params"), max_report_age_s=max_age,
                             baseline=None if baseline in ("", "none") else baseline, **fields)
    except ValueError as exc:
        msg = str(exc).replace("GatewayConfig.max_claim_distance_m", "--max-claim-distance")
        raise ValueError(msg.replace("GatewayConfig.", "--").replace("_", "-")) from None


def _signing(key_file: str | None, allow_unsigned: bool, urls: list[str] | None = None) -> Any:
    """``--signing-key-file`` / ``--allow-unsigned`` -> a :class:`bridge.signing.SigningPolicy` (ValueError naming the flag).

    Only .tlog links: replay protection on the logs' own timeline (a log verified later is not "too old")."""
    from bridge.links import parse_url
    from bridge.signing import SigningError, SigningPolicy

    logs = bool(urls) and all(parse_url(u).kind == "tlog" for u in urls)
    try:
        return SigningPolicy.from_key_file(key_file, allow_unsigned=allow_unsigned, timeline="log" if logs else "live")
    except SigningError as exc:
        raise ValueError(str(exc) if str(exc).startswith("--") else f"--signing-key-file: {exc}") from None


_KEY_HELP = "MAVLink 2 signing key file (a passphrase line as MAVProxy's 'signing setup', 64 hex digits, or 32 raw bytes; docs/bridge.md): sign what is sent, drop unsigned/forged/replayed input."
_UNSIGNED_HELP = "With --signing-key-file: accept unsigned packets too (counted as rx_unsigned); wrongly signed ones are still dropped."
_WEB_HELP = "Serve a live map of the swarm (read-only page + /state.json) from this process; docs/bridge.md."
_WEB_ADDR_HELP = "Where the live map listens, HOST:PORT (port 0 = any free port); loopback only unless --web-allow-remote."
_WEB_REMOTE_HELP = "Let --web-addr be a non-loopback address (anyone who reaches it can read the map); prints a warning."


def _open_web(on: bool, addr: str, allow_remote: bool, console: Any, *, mode: str = "live", waypoints: Any = None, title: str = "swarmguard") -> Any:
    """``--web`` / ``--web-addr`` / ``--web-allow-remote`` -> a started :class:`bridge.web.MapServer` (None without ``--web``);
    prints its URL (and the warning for a non-loopback address); a bad address is a usage error (exit 2)."""
    if not on:
        return None
    from bridge.web import WebError, open_map

    try:
        srv = open_map(addr, allow_remote=allow_remote, mode=mode, waypoints=waypoints, title=title)
    except WebError as exc:
        _fail(console, str(exc))
    if srv.warning:
        console.print(f"[yellow]warning[/yellow] {srv.warning}")
    console.print(f"live map: {srv.url}")
    return srv


def _mission_waypoints(path: str | None) -> list:
    """A mission file's landmarks (NED m) for the map ([] without one; the flags were checked already)."""
    if not path:
        return []
    from sim.sitl.missions import load_mission

    try:
        return [list(p) for p in load_mission(path).landmarks_ned_m]
    except Exception:
        return []


def _suspect_table(gw: Any, counters: dict[str, int], title: str, conflicts: int = 0):
    from rich.table import Table

    from bridge.gateway import entity_name

    tab = Table(title=title)
    for col in ("sysid", "state", "position N,E,D (m)", "suspect", "score"):
        tab.add_column(col, justify="right")
    last = gw.last
    for s, v in sorted(gw.vehicles.items()):
        pos = "-" if v.pos_ned_m is None else ", ".join(f"{x:.1f}" for x in v.pos_ned_m)
        sus, sc = "-", "-"
        if last is not None and s in last.sysids:
            r = last.sysids.index(s)
            sus = "[red]yes[/red]" if last.suspects[r] else "no"
            sc = f"{last.scores[r]:.1f}"
        tab.add_row(str(s), v.state, pos, sus, sc)
    if last is not None:
        lms = [entity_name(e) for e in last.entities if e[0] == 1]
        verdict = "majority ok" if last.trusted and last.verdict == "ok" else f"[red]{last.verdict}[/red]" if not last.trusted \
            else f"[yellow]{last.verdict}[/yellow]"
        ident = f", identity conflicts {conflicts}" if conflicts else ""
        tab.caption = f"{verdict}\ncycles {counters.get('gateway_cycles', 0)}, landmarks {len(lms)}, rx {counters.get('rx_ok', 0)}{ident}, " + \
            ", ".join(f"{k}={v}" for k, v in counters.items() if (k.startswith("drop_") or k.startswith("gateway_claims_")) and v)
    return tab


def _identity_conflicts(edge: Any) -> int:
    """Identity conflicts counted by the links' identity registry (``edge.identity``), 0 if there is none."""
    ident = getattr(edge, "identity", None)
    if ident is None:
        return 0
    cnt = getattr(ident, "counters", None) or {}
    n = sum(int(v) for k, v in cnt.items() if "conflict" in str(k))
    return n or len(getattr(ident, "events", ()) or ())


def describe_link(link: Any) -> str:
    """One phrase per opened link: only server sockets say "listening" (a TCP client names where it connected)."""
    ep = link.endpoint
    if ep.kind == "udpin":
        return f"listening on UDP {ep.host}:{link.local_port}"
    if ep.kind == "tcpin":
        return f"listening on TCP {ep.host}:{link.local_port}"
    if ep.kind == "tcp":
        return f"connected to TCP {ep.host}:{ep.port}"
    if ep.kind == "udpout":
        return f"sending to UDP {ep.host}:{ep.port} (local port {link.local_port})"
    return f"reading {ep.path}"


def unheard_warning(gw: Any, urls: list[str]) -> str:
    """The warning when reporters mention vehicles this gateway does not hear, with the likely fix."""
    heard = sorted(gw.vehicles)
    return (f"[yellow]warning:[/yellow] peer reports mention sysids {gw.unheard()} that this gateway does not hear "
            f"(it hears {heard} on {', '.join(urls)}); a PX4-flavour `swarmguard sitl` sends vehicle i to port 14540+i: "
            "listen on every port (e.g. udpin://127.0.0.1:14540-14543) or start the SITL with --udp-remote-stride 0")


def expand_urls(urls: list[str]) -> list[str]:
    """``udpin://127.0.0.1:14540-14543`` -> one URL per port (at most 256); other URLs unchanged."""
    import re

    out: list[str] = []
    for u in urls:
        m = re.fullmatch(r"(\w+://[^/]*:)(\d+)-(\d+)", u)
        if m is None:
            out.append(u)
            continue
        lo, hi = int(m.group(2)), int(m.group(3))
        if not (0 < lo <= hi <= 65535) or hi - lo >= 256:
            raise ValueError(f"link {u!r}: a port range is LOW-HIGH with 1 <= LOW <= HIGH <= 65535, at most 256 ports")
        out.extend(f"{m.group(1)}{p}" for p in range(lo, hi + 1))
    return out


def _run_edge(urls: list[str], gw: Any, controllers: list, tlog: str | None, duration: float | None, title: str, console: Any,
              on_cycle: Any = None, tlog_speed: float = 1.0, fly: Any = None, live: bool = True, signing: Any = None,
              web: Any = None) -> tuple[Any, dict[str, Any]]:
    """Run the Edge until Ctrl-C / SIGTERM, ``duration`` or the end of every .tlog link.

    With ``fly`` (a FlightController) every stop goes through its exit sequence first (brake, hold or land,
    until acknowledged or its exit timeout; a second Ctrl-C stops at once). Returns ``(edge, state)``:
    ``state["signal"]`` = the signal name if interrupted, ``state["reason"]`` = why it stopped."""
    import asyncio

    from rich.live import Live

    from bridge.gateway import Edge
    from bridge.links import now_us
    from bridge.replay import TlogWriter

    rec = TlogWriter(tlog) if tlog else None
    edge = Edge(urls, gw, controllers=controllers, recorder=rec, on_cycle=on_cycle, tlog_speed=tlog_speed, signing=signing)
    if web is not None:  # the live map (bridge.web): frames from this edge's gateway, links and identity registry
        web.feed(gw).attach(edge)
    state: dict[str, Any] = {"signal": None, "reason": "input finished"}

    async def main() -> None:
        loop = asyncio.get_running_loop()
        requested = asyncio.Event()  # begin the exit
        halt = asyncio.Event()  # stop the edge now

        def on_signal(name: str) -> None:
            if requested.is_set():
                halt.set()  # a second signal: stop at once
            if state["signal"] is None:
                state["signal"], state["reason"] = name, f"interrupted ({name})"
            requested.set()

        stops = stop_signals(loop, on_signal)
        stops.__enter__()
        try:
            await edge.start()
        except BaseException:
            stops.__exit__(None, None, None)
            raise
        console.print("; ".join(describe_link(link) for link in edge.links) + "; Ctrl-C to stop")

        async def view() -> None:
            with Live(console=console, refresh_per_second=2) as lv:
                while True:
                    lv.update(_suspect_table(gw, edge.counters(), title, _identity_conflicts(edge)))
                    await asyncio.sleep(0.5)

        run = asyncio.ensure_future(edge.run(halt))
        task = asyncio.ensure_future(view()) if live and console.is_terminal else None  # no frames into a pipe
        t_end = None if duration is None else loop.time() + duration
        warned = False
        try:
            while not run.done():
                try:
                    await asyncio.wait_for(requested.wait(), 0.1)
                except asyncio.TimeoutError:
                    pass
                if not warned and gw.unheard():
                    warned = True
                    console.print(unheard_warning(gw, urls))
                if requested.is_set():
                    break
                if t_end is not None and loop.time() >= t_end:
                    state["reason"] = f"--duration {duration:g} s"
                    break
                if fly is not None and fly.preflight_error is not None:
                    state["reason"] = "preflight failed"
                    break
            if fly is not None and not run.done():
                fly.begin_exit(now_us() / 1e6, reason=state["reason"])
                deadline = loop.time() + fly.cfg.exit_brake_s + fly.cfg.exit_timeout_s + 1.0
                while not run.done() and not halt.is_set() and not fly.exit_done(now_us() / 1e6) and loop.time() < deadline:
                    await asyncio.sleep(0.05)
            halt.set()
            await run
        finally:
            halt.set()
            if task is not None:
                task.cancel()
                try:
                    await task
                except (asyncio.CancelledError, Exception):
                    pass
            stops.__exit__(None, None, None)

    try:
        asyncio.run(main())
    finally:
        edge.close()
        if rec is not None:
            rec.close()
    return edge, state


def _summary_now(urls: list[str]) -> float | None:
    """The clock for the summary's ages: wall time for live links, the log's own (None) when every link is a .tlog."""
    from bridge.links import now_us, parse_url

    return None if all(parse_url(u).kind == "tlog" for u in urls) else now_us() / 1e6


def write_summary(path: str | None, gw: Any, edge: Any, now: float | None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """``--summary-json``: the gateway's summary (+ ``extra`` sections) as JSON; returns it."""
    import json
    from pathlib import Path

    summ = gw.summary(now, identity=getattr(edge, "identity", None), links=edge.counters() if edge is not None else None, extra=extra)
    if path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(summ, indent=2))
    return summ


def _print_verdict(console: Any, gw: Any, urls: list[str] | None = None) -> None:
    if gw.unheard():
        console.print(unheard_warning(gw, urls or []))
    last = gw.last
    if last is None:
        console.print("no fused cycle")
        return
    if not last.trusted:
        console.print(f"[red]{last.verdict}[/red] (last cycle); nobody named")
    else:
        named = sorted(gw.suspects())
        console.print(f"suspects {named}" + ("" if last.verdict == "ok" else f" [yellow]({last.verdict})[/yellow]"))


def _mission_landmarks(path: str | None) -> list | None:
    """A mission file's landmarks (NED m from its home) for the report's map, or None."""
    if not path:
        return None
    from sim.sitl.missions import MissionError, load_mission

    try:
        return [list(x) for x in load_mission(path).landmarks_ned_m] or None
    except MissionError as exc:
        raise ValueError(f"--mission: {exc}") from None


def _truth_rows(path: str) -> Any:
    """``--truth``: a function cycles -> per (cycle, receiver) errors vs the SITL truth log (the demo's own function)."""
    from pathlib import Path

    from bridge.demo import consensus_errors, read_truth

    if not Path(path).is_file():
        raise ValueError(f"--truth {path}: no such file")
    header, t_s, pos = read_truth(path)
    if not len(t_s):
        raise ValueError(f"--truth {path}: no state records (not a SITL truth log)")
    return lambda cycles: consensus_errors(cycles, header, t_s, pos)


def _consensus_errors() -> Any:
    from bridge.demo import consensus_errors

    return consensus_errors


def _synth_cfg(byzantine: str, malicious: int | None, attack: str, noise: float, rate: float, rng: float, seed: int, scale: float) -> Any:
    from bridge.replay import SynthConfig
    from sim.sitl.cli import parse_attack

    d = parse_attack(attack)
    model = d.pop("model", "bias")
    if model == "bias":
        d = {"mu": 500.0, "sigma": 1000.0, **d}
    return SynthConfig.from_flags(byzantine=byzantine, malicious=malicious, attack={"model": model, **d}, peer_noise_std_m=noise,
                                  report_rate_hz=rate, sensing_range_m=rng, seed=seed, world_scale_m=scale)


def register(app: typer.Typer) -> None:
    """Add ``gateway``, ``fly``, ``replay`` and ``demo`` to the CLI."""

    @app.command("gateway")
    @interruptible
    def gateway(
        urls: list[str] = typer.Argument(..., help="Links: udpin://HOST:PORT, udpout://, tcp://, tcpin:// (one per vehicle or one shared; udpin://HOST:14540-14543 = one per port), or .tlog files."),
        defense: str = typer.Option("geomed_su", "--defense", help="Fusion (agents.consensus.make_defense name: geomed, geomed_su, geomed_su_excl, mean, krum...)."),
        defense_params: str = typer.Option("", "--defense-params", help="key=value,... for the defense (e.g. beta=1)."),
        baseline: str = typer.Option("mean", "--baseline", help="Comparison fusion of the same reports ('none' = off)."),
        max_age: float = typer.Option(0.5, "--max-age", help="Reports older than this (s) are not used."),
        sysids: str = typer.Option("", "--sysids", help="The roster: fuse only these vehicle sysids, e.g. 1-5 (default: the mission file's, else admission by behaviour)."),
        mission: Optional[str] = typer.Option(None, "--mission", help="Mission file (.plan/.waypoints/.toml): roster, landmark ids and origin."),
        origin: Optional[str] = typer.Option(None, "--origin", help="Swarm-frame origin lat,lon,alt (default: the mission's home, else the first valid home heard)."),
        max_claim: float = typer.Option(3000.0, "--max-claim-distance", help="Claims farther than this (m) from their reporter are dropped and counted."),
        tlog: Optional[str] = typer.Option(None, "--tlog", help="Record all traffic to this .tlog."),
        csv_out: Optional[str] = typer.Option(None, "--csv", help="Write every fused cycle to this CSV at the end."),
        summary_json: Optional[str] = typer.Option(None, "--summary-json", help="Write the run's summary (counters, suspects, verdict, vehicles, identity) to this JSON file."),
        duration: Optional[float] = typer.Option(None, "--duration", help="Stop after this many seconds (default: Ctrl-C, or the end of the .tlog inputs)."),
        request_streams: bool = typer.Option(True, "--request-streams/--no-request-streams", help="Ask each vehicle for GLOBAL_POSITION_INT / HOME_POSITION (ArduPilot needs it)."),
        tlog_speed: float = typer.Option(1.0, "--tlog-speed", help=".tlog links: 1 = as recorded, 0 = as fast as possible."),
        signing_key_file: Optional[str] = typer.Option(None, "--signing-key-file", help=_KEY_HELP),
        allow_unsigned: bool = typer.Option(False, "--allow-unsigned", help=_UNSIGNED_HELP),
        live: bool = typer.Option(True, "--live/--no-live", help="Rich live view."),
        web: bool = typer.Option(False, "--web", help=_WEB_HELP),
        web_addr: str = typer.Option("127.0.0.1:8765", "--web-addr", help=_WEB_ADDR_HELP),
        web_allow_remote: bool = typer.Option(False, "--web-allow-remote", help=_WEB_REMOTE_HELP),
    ) -> None:
        """Fuse the swarm's SWARM_PEER_REPORTs with a Byzantine-resilient consensus; show suspects and the majority verdict live."""
        from rich.console import Console

        console = Console(stderr=True, soft_wrap=True)
        _check_inputs(console, urls, mission=mission, signing_key_file=signing_key_file)
        console.print("swarmguard gateway: starting ...", highlight=False)
        _one_thread()
        from bridge.gateway import Gateway
        from bridge.links import LinkError, parse_url

        console = Console(stderr=True, soft_wrap=True)
        try:
            urls = expand_urls(urls)
            for u in urls:
                parse_url(u)
            if not (math.isfinite(tlog_speed) and tlog_speed >= 0):
                raise ValueError(f"--tlog-speed must be a finite number >= 0, got {tlog_speed}")
            if duration is not None and not (math.isfinite(duration) and duration > 0):
                raise ValueError(f"--duration must be > 0, got {duration}")
            gw = Gateway(_gateway_cfg(defense, defense_params, max_age, sysids, origin, baseline, mission, max_claim))
            signing = _signing(signing_key_file, allow_unsigned, urls)
        except (ValueError, LinkError) as exc:
            _fail(console, str(exc))
        cycles: list = []
        keep = csv_out is not None
        srv = _open_web(web, web_addr, web_allow_remote, console, waypoints=_mission_waypoints(mission), title=f"swarmguard gateway ({defense})")
        try:
            from bridge.gateway import StreamRequester

            ctls = [StreamRequester(sysids=gw.cfg.sysids)] if request_streams else []
            edge, state = _run_edge(urls, gw, ctls, tlog, duration, f"swarmguard gateway ({defense})", console,
                                    on_cycle=cycles.append if keep else None, tlog_speed=tlog_speed, live=live, signing=signing, web=srv)
        except LinkError as exc:
            _fail(console, str(exc))
            return
        finally:
            if srv is not None:
                srv.close()
        if keep:
            from bridge.replay import write_cycles_csv

            write_cycles_csv(cycles, csv_out)
            console.print(f"wrote {len(cycles)} cycles to {csv_out}")
        write_summary(summary_json, gw, edge, _summary_now(urls))
        if summary_json:
            console.print(f"wrote the summary to {summary_json}")
        _print_verdict(console, gw, urls)
        console.print("counters: " + ", ".join(f"{k}={v}" for k, v in edge.counters().items() if v))
        if state["signal"] is not None:
            raise Interrupted(kept=[tlog, csv_out, summary_json], signal_name=state["signal"])
        console.print(f"stopped: {state['reason']}")

    _POLICY_HELP = ("auto = the shipped defended policy for the swarm's size (coop_nav_n3/n5/n9; `swarmguard policies`), "
                    "scripted = the scripted go-to-landmark reference, or a checkpoint file / run folder / shipped name.")

    @app.command("fly")
    @interruptible
    def fly(
        urls: list[str] = typer.Argument(..., help="Links to the vehicles (udpin://, udpout://, tcp://, tcpin://; udpin://HOST:14540-14543 = one per port)."),
        policy: str = typer.Option("auto", "--policy", help=_POLICY_HELP),
        checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help="A checkpoint file, run folder or shipped name (= --policy PATH)."),
        defense: str = typer.Option("geomed_su", "--defense", help="Gateway fusion."),
        world_scale: Optional[float] = typer.Option(None, "--world-scale", help="Metres per scenario unit (default: a multirotor checkpoint's trained scale, else 10)."),
        alt: float = typer.Option(2.5, "--alt", help="Takeoff / cruise altitude above home (m)."),
        max_speed: float = typer.Option(5.0, "--max-speed", help="Horizontal speed limit (m/s)."),
        rate: float = typer.Option(10.0, "--rate", help="Policy steps per second (vehicle time)."),
        time_scale: float = typer.Option(1.0, "--time-scale", help="Vehicle seconds per wall second (SITL speedup)."),
        sysids: str = typer.Option("", "--sysids", help="The roster: fly and fuse only these sysids (default: the mission file's, else every vehicle admitted)."),
        mission: Optional[str] = typer.Option(None, "--mission", help="Mission file (.plan/.waypoints/.toml): roster, landmark ids and origin."),
        origin: Optional[str] = typer.Option(None, "--origin", help="Swarm-frame origin lat,lon,alt (scenario (0,0))."),
        max_claim: float = typer.Option(3000.0, "--max-claim-distance", help="Claims farther than this (m) from their reporter are dropped and counted."),
        telemetry_timeout: float = typer.Option(0.5, "--telemetry-timeout", help="Fail-safe: hold a vehicle whose own telemetry is older than this (s)."),
        fusion_timeout: float = typer.Option(0.5, "--fusion-timeout", help="Fail-safe: hold a vehicle in no fused cycle for this long (s)."),
        stream_stop: float = typer.Option(2.0, "--stream-stop", help="Fail-safe: still stale this long after the hold (s) -> stop its setpoints (the autopilot's failsafe takes over)."),
        land_on_exit: bool = typer.Option(False, "--land-on-exit", help="On Ctrl-C / SIGTERM / the end: land instead of brake-and-hold."),
        tlog: Optional[str] = typer.Option(None, "--tlog", help="Record all traffic to this .tlog."),
        summary_json: Optional[str] = typer.Option(None, "--summary-json", help="Write the run's summary (gateway + fly section) to this JSON file."),
        duration: Optional[float] = typer.Option(None, "--duration", help="Stop after this many seconds (default: Ctrl-C)."),
        signing_key_file: Optional[str] = typer.Option(None, "--signing-key-file", help=_KEY_HELP),
        allow_unsigned: bool = typer.Option(False, "--allow-unsigned", help=_UNSIGNED_HELP),
        live: bool = typer.Option(True, "--live/--no-live", help="Rich live view."),
        web: bool = typer.Option(False, "--web", help=_WEB_HELP),
        web_addr: str = typer.Option("127.0.0.1:8765", "--web-addr", help=_WEB_ADDR_HELP),
        web_allow_remote: bool = typer.Option(False, "--web-allow-remote", help=_WEB_REMOTE_HELP),
    ) -> None:
        """Arm, take off and fly the swarm with a policy on the gateway's fused estimates (PX4 offboard / ArduPilot GUIDED), with fail-safes."""
        from rich.console import Console

        console = Console(stderr=True, soft_wrap=True)
        _check_inputs(console, checkpoint=checkpoint, mission=mission, signing_key_file=signing_key_file)
        console.print("swarmguard fly: starting ...", highlight=False)
        _one_thread()
        from agents.checkpoint import CheckpointError
        from bridge.fly import FlightController, FlyConfig, policy_for_swarm
        from bridge.gateway import Gateway
        from bridge.links import LinkError, parse_url

        console = Console(stderr=True, soft_wrap=True)
        try:
            urls = expand_urls(urls)
            for u in urls:
                if parse_url(u).kind == "tlog":
                    raise ValueError(f"{u}: fly needs live links (a .tlog is read-only; see 'swarmguard gateway' / 'replay')")
            if duration is not None and not (math.isfinite(duration) and duration > 0):
                raise ValueError(f"--duration must be > 0, got {duration}")
            fcfg = FlyConfig(world_scale_m=world_scale, takeoff_alt_m=alt, max_speed_m_s=max_speed, policy_rate_hz=rate, time_scale=time_scale,
                             telemetry_timeout_s=telemetry_timeout, fusion_timeout_s=fusion_timeout, stream_stop_s=stream_stop,
                             land_on_exit=land_on_exit)
            gw = Gateway(_gateway_cfg(defense, "", 0.5, sysids, origin, "none", mission, max_claim))
            roster = gw.cfg.sysids
            n_known = len(roster) if roster is not None else (len(gw.cfg.landmark_ids) if gw.cfg.landmark_ids is not None else None)
            pol, which = policy_for_swarm(checkpoint or policy, n_known, fcfg)
            console.print(f"policy: {which}")
            checkpoint = getattr(pol, "source", None)
            if checkpoint and roster is not None and len(roster) != pol.n_agents:
                raise ValueError(f"--checkpoint {checkpoint}: trained for {pol.n_agents} agents, the roster has {len(roster)} vehicles {list(roster)}")
            if checkpoint and gw.cfg.landmark_ids is not None and len(gw.cfg.landmark_ids) != pol.n_agents:
                raise ValueError(f"--checkpoint {checkpoint}: trained for {pol.n_agents} landmarks, the mission has {len(gw.cfg.landmark_ids)}")
            ctl = FlightController(gw, pol, fcfg, sysids=roster,
                                   on_event=lambda e: console.print(f"[yellow]warning[/yellow] t={e['t_s']:.2f} sysid {e['sysid']}: {e['event']} {e['detail']}"))
            signing = _signing(signing_key_file, allow_unsigned)
        except (ValueError, LinkError, CheckpointError) as exc:
            msg = str(exc).replace("FlyConfig.telemetry_timeout_s", "--telemetry-timeout").replace("FlyConfig.fusion_timeout_s", "--fusion-timeout")
            _fail(console, msg.replace("FlyConfig.stream_stop_s", "--stream-stop").replace("FlyConfig.", "--"))
            return
        srv = _open_web(web, web_addr, web_allow_remote, console, waypoints=_mission_waypoints(mission), title="swarmguard fly")
        try:
            from bridge.gateway import StreamRequester

            edge, state = _run_edge(urls, gw, [StreamRequester(sysids=roster), ctl], tlog, duration, "swarmguard fly", console, fly=ctl, live=live,
                                    signing=signing, web=srv)
        except LinkError as exc:
            _fail(console, str(exc))
            return
        finally:
            if srv is not None:
                srv.close()
        write_summary(summary_json, gw, edge, _summary_now(urls), extra={"fly": ctl.report()})
        if summary_json:
            console.print(f"wrote the summary to {summary_json}")
        console.print("phases: " + ", ".join(f"{s}={ctl.phase(s)}" for s in sorted(ctl.vehicles)))
        for s, did in ctl.exit_report().items():
            console.print(f"exit, sysid {s}: {did}")
        console.print("controller: " + ", ".join(f"{k}={v}" for k, v in ctl.counters.items()))
        _print_verdict(console, gw, urls)
        console.print("counters: " + ", ".join(f"{k}={v}" for k, v in edge.counters().items() if v))
        if ctl.preflight_error is not None:
            _fail(console, f"--policy {checkpoint}: {ctl.preflight_error} (nobody was armed)")
        if state["signal"] is not None:
            raise Interrupted(kept=[tlog, summary_json], signal_name=state["signal"])
        console.print(f"stopped: {state['reason']}")
        if ctl.counters["vehicles_failed"]:
            console.print("[red]error:[/red] " + "; ".join(f"sysid {s}: {v.failure}" for s, v in sorted(ctl.vehicles.items()) if v.failure))
            raise typer.Exit(1)

    @app.command("replay")
    @interruptible
    def replay_cmd(
        logs: list[str] = typer.Argument(..., help="Flight logs: .tlog of any writer (several are merged on their clock), ArduPilot DataFlash .bin, PX4 .ulg."),
        report: Optional[str] = typer.Option(None, "--report", "--out", help="Folder for the report (default runs/replay__<log>__<time>/)."),
        truth: Optional[str] = typer.Option(None, "--truth", help="The SITL's truth log (truth.jsonl of a demo run): consensus errors vs the truth."),
        defense: str = typer.Option("geomed_su", "--defense", help="Gateway fusion."),
        defense_params: str = typer.Option("", "--defense-params", help="key=value,... for the defense."),
        max_age: float = typer.Option(0.5, "--max-age", help="Reports older than this (s) are masked out."),
        origin: Optional[str] = typer.Option(None, "--origin", help="Frame origin lat,lon,alt (default: the mission's home, else the first valid home in the log)."),
        sysids: str = typer.Option("", "--sysids", help="The roster, e.g. 1-5 (default: the mission file's, else admission by behaviour)."),
        mission: Optional[str] = typer.Option(None, "--mission", help="Mission file: roster, landmark ids, landmarks and origin."),
        web: bool = typer.Option(False, "--web", help="Also play the replay on the live map (play / pause / seek) until Ctrl-C; docs/bridge.md."),
        web_addr: str = typer.Option("127.0.0.1:8765", "--web-addr", help=_WEB_ADDR_HELP),
        web_allow_remote: bool = typer.Option(False, "--web-allow-remote", help=_WEB_REMOTE_HELP),
        max_claim: float = typer.Option(3000.0, "--max-claim-distance", help="Claims farther than this (m) from their reporter are dropped and counted."),
        link_bits: str = typer.Option("auto", "--link-bits", help="Identity: read the timestamps' low 2 bits as link numbers: auto (per file, docs/bridge.md), on, off."),
        gap: float = typer.Option(2.0, "--gap", help="A sender silent for longer than this (s) is a link gap."),
        signing_key_file: Optional[str] = typer.Option(None, "--signing-key-file", help="Verify a signed log with this key (unsigned frames are still read and counted)."),
        to: Optional[str] = typer.Option(None, "--to", help="Re-broadcast the recorded packets to a live link: udpout://HOST:PORT, tcp://HOST:PORT, HOST:PORT or a port (127.0.0.1)."),
        speed: Optional[float] = typer.Option(None, "--speed", help="Pacing: 1 = as recorded, 2 = twice as fast, 0 = as fast as possible (default 1 with --to, else 0)."),
        include_gcs: bool = typer.Option(False, "--include-gcs", help="With --to: also send the ground stations' packets (commands!), which are left out by default."),
        synthesize: bool = typer.Option(False, "--synthesize-reports", help="Build the peer reports each vehicle would have sent from the recorded positions, with liars, and score the defense on them."),
        byzantine: str = typer.Option("", "--byzantine", help="With --synthesize-reports: liar sysids among the vehicles numbered 1..N in the report's order, e.g. 2 or 2,4."),
        malicious: Optional[int] = typer.Option(None, "--malicious", help="With --synthesize-reports and no --byzantine: this many liars drawn with --seed (default 40 %, rounded down)."),
        attack: str = typer.Option("bias", "--attack", help="With --synthesize-reports: model[,key=value...] of sim.attacks (scenario units; default bias N(500, 1000))."),
        peer_noise: float = typer.Option(0.0, "--peer-noise", help="With --synthesize-reports: sensing noise std (m) per axis."),
        report_rate: float = typer.Option(10.0, "--report-rate", help="With --synthesize-reports: report ticks per second."),
        sensing_range: float = typer.Option(1e9, "--sensing-range", help="With --synthesize-reports: entities farther than this (m) are not reported."),
        seed: int = typer.Option(0, "--seed", help="With --synthesize-reports: the noise and attack RNG seed."),
        world_scale: float = typer.Option(10.0, "--world-scale", help="With --synthesize-reports: metres per scenario unit of the attack's parameters."),
    ) -> None:
        """Forensic report of any flight log (vehicles, modes, armed, GPS, home, tracks, link gaps, consensus); --to re-broadcasts it."""
        from pathlib import Path

        from rich.console import Console

        console = Console(stderr=True, soft_wrap=True)
        for log in logs:
            if not Path(log).is_file():  # before any heavy import
                _fail(console, f"{log}: no such file")
        console.print(f"replaying {', '.join(logs)} ...")
        _one_thread()
        from rich.progress import Progress

        from bridge.logs import LogError
        from bridge.replay import TlogError, forensic_report, parse_target, rebroadcast

        srv = None
        try:
            if link_bits not in ("auto", "on", "off"):
                raise ValueError(f"--link-bits must be auto, on or off, got {link_bits!r}")
            bits = None if link_bits == "auto" else link_bits == "on"
            if not (math.isfinite(gap) and gap > 0):
                raise ValueError(f"--gap must be a number > 0 (s), got {gap}")
            if speed is not None and not (math.isfinite(speed) and speed >= 0):
                raise ValueError(f"--speed must be a finite number >= 0, got {speed}")
            cfg = _gateway_cfg(defense, defense_params, max_age, sysids, origin, "mean", mission, max_claim)
            signing = _signing(signing_key_file, True, ["x.tlog"]) if signing_key_file else None
            target = parse_target(to) if to is not None else None
            synth_cfg = _synth_cfg(byzantine, malicious, attack, peer_noise, report_rate, sensing_range, seed, world_scale) if synthesize else None
            landmarks = _mission_landmarks(mission)
            truth_rows = _truth_rows(truth) if truth else None
            if web and target is not None:
                raise ValueError("--web and --to: re-broadcast to a live gateway and open the map there")
            srv = _open_web(web, web_addr, web_allow_remote, console, mode="replay", waypoints=_mission_waypoints(mission),
                            title=f"replay of {Path(logs[0]).name}" + (f" (+{len(logs) - 1})" if len(logs) > 1 else ""))
        except (ValueError, LogError) as exc:
            _fail(console, str(exc))
            return
        feed = srv.feed() if srv is not None else None
        if target is not None:
            try:
                c = rebroadcast(logs, target, speed=1.0 if speed is None else speed, include_gcs=include_gcs, link_bits=bits)
            except (TlogError, ValueError) as exc:
                _fail(console, str(exc))
                return
            except KeyboardInterrupt:
                raise Interrupted(kept=["nothing (a re-broadcast writes no files)"]) from None
            console.print(f"re-broadcast to {target}: {c['sent']} of {c['records']} records sent ({c['skipped_gcs']} ground-station packets left out, "
                          f"{c['errors']} errors), {c['log_s']:.1f} s of log in {c['wall_s']:.1f} s")
            if c["errors"] and not c["sent"]:
                raise typer.Exit(1)
            if report is None and not synthesize:
                return
        seen: list[Any] = []

        def on_cycle(c: Any) -> None:
            seen.append(c)
            if feed is not None:
                feed.on_cycle(c)

        try:
            with Progress(console=console, transient=True) as prog:
                task = prog.add_task("reading", total=None)
                res = forensic_report(logs, report, cfg, link_bits=bits, signing=signing, gap_s=gap, truth_rows=truth_rows,
                                      landmarks_ned_m=landmarks, synthesize=synth_cfg, errors_fn=_consensus_errors() if synth_cfg else None,
                                      on_record=lambda n: prog.update(task, completed=n, description=f"{n} records"),
                                      on_cycle=on_cycle)
        except (ValueError, LogError, TlogError) as exc:  # incl. --byzantine outside the log's vehicles
            if srv is not None:
                srv.close()
            _fail(console, str(exc))
            return
        except KeyboardInterrupt:  # Ctrl-C / SIGTERM: the cycles fused so far (no report from a partial read)
            if srv is not None:
                srv.close()
            from bridge.replay import plot_cycles, run_folder, write_cycles_csv
            from sim.interrupt import Interrupted

            o = Path(report) if report else run_folder(logs)
            o.mkdir(parents=True, exist_ok=True)
            write_cycles_csv(seen, o / "consensus.csv")
            png = plot_cycles(seen, o / "consensus.png", title=f"{Path(logs[0]).name}: {defense} (interrupted)")
            kept = f"{o / 'consensus.csv'}" + (f" and {png}" if png else "") + f" ({len(seen)} cycles)"
            raise Interrupted(kept=[kept]) from None
        for i in res.report["inputs"]:
            for prob in i["problems"]:
                console.print(f"[yellow]{Path(i['path']).name}:[/yellow] {prob}")
        if not res.usable:
            if srv is not None:
                srv.close()
            _fail(console, "nothing could be read: " + "; ".join(f"{Path(i['path']).name}: {', '.join(i['problems']) or 'no records'}" for i in res.report["inputs"]))
            return
        rep = res.report
        veh = [v for v in rep["vehicles"] if v["role"] == "vehicle"]
        console.print(f"{sum(i['records'] for i in rep['inputs'])} records, {len(veh)} vehicle(s): " +
                      ", ".join(f"{v['label']} {v['flavour'] or ''} {v['vehicle_type'] or ''}".strip() for v in veh))
        c = rep["consensus"]
        if c is not None:
            console.print(f"{c['cycles']} fused cycles; verdict {c['verdict']}; suspects {c['suspects']}")
        s = rep["synthesized"]
        if s is not None:
            h = s["honest"]
            def fmt(x: float | None, spec: str, unit: str = "") -> str:  # None: no liars (no TPR), no honest vehicle (no error, no FPR)
                return "n/a" if x is None else format(x, spec) + unit

            console.print(f"synthesized: liars {s['byzantine']}, honest consensus error {fmt(h['defense_m'], '.3g', ' m')} (defense) vs "
                          f"{fmt(h['baseline_m'], '.3g', ' m')} (plain mean); TPR {fmt(s['tpr'], '.3f')}, FPR {fmt(s['fpr'], '.3f')}")
        for k, p in res.files.items():
            console.print(f"wrote {p}")
        if srv is not None:
            from bridge.web import identity_view, origin_view, serve_until_interrupted

            rp = res.replay
            srv.set_meta(done=True, origin=origin_view(rp.gateway if rp is not None else None),
                         identity=identity_view(rp.identity if rp is not None else None))
            console.print(f"the replay is on the map at {srv.url} (play / pause / seek); Ctrl-C to stop")
            serve_until_interrupted(srv)

    @app.command("demo")
    @interruptible
    def demo(
        vehicles: int = typer.Option(5, "--vehicles", "-n", help="Vehicles (and landmarks)."),
        byzantine: str = typer.Option("", "--byzantine", help="Liar sysids, e.g. 2,4 (default: --malicious of them at random)."),
        malicious: Optional[int] = typer.Option(None, "--malicious", help="Number of liars when --byzantine is not given (default 40 %, rounded down)."),
        attack: str = typer.Option("bias", "--attack", help="Attack: model[,key=value...] (scenario units); 'bias' alone = the paper's N(500, 1000) (sim.attacks.BiasAttack's defaults, as sitl --attack), e.g. bias,mu=50,sigma=10 or replacement,low=-50,high=50."),
        defense: str = typer.Option("geomed_su", "--defense", help="Gateway fusion (geomed, geomed_su, geomed_su_excl, mean, krum, ...)."),
        duration: float = typer.Option(30.0, "--duration", help="Seconds to fly."),
        policy: str = typer.Option("auto", "--policy", help=_POLICY_HELP),
        checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help="A checkpoint file, run folder or shipped name (= --policy PATH)."),
        out: Optional[str] = typer.Option(None, "--out", help="Run folder (default runs/demo__<time>)."),
        speedup: float = typer.Option(1.0, "--speedup", help="SITL simulated seconds per wall second."),
        seed: int = typer.Option(0, "--seed", help="Landmarks, liar draw and attack noise."),
        world_scale: float = typer.Option(10.0, "--world-scale", help="Metres per scenario unit (about 2 lets a checkpoint see mpe2's dynamics)."),
        live: bool = typer.Option(True, "--live/--no-live", help="Rich live view."),
        signing_key_file: Optional[str] = typer.Option(None, "--signing-key-file", help="MAVLink 2 signing key file: the SITL and the gateway both sign, and require signed input (docs/bridge.md)."),
        allow_unsigned: bool = typer.Option(False, "--allow-unsigned", help=_UNSIGNED_HELP),
        max_claim: float = typer.Option(1e6, "--max-claim-distance", help="The gateway's claim bound (m). The demo lets the paper's 5-10 km lies through so that the median meets them (the gateway's own default, 3000, drops them first)."),
        summary_json: Optional[str] = typer.Option(None, "--summary-json", help="Also write the gateway summary here (always in the run folder as gateway_summary.json)."),
        web: bool = typer.Option(False, "--web", help=_WEB_HELP),
        web_addr: str = typer.Option("127.0.0.1:8765", "--web-addr", help=_WEB_ADDR_HELP),
        web_allow_remote: bool = typer.Option(False, "--web-allow-remote", help=_WEB_REMOTE_HELP),
    ) -> None:
        """Fly the embedded SITL swarm with Byzantine liars through the consensus gateway; write a run folder."""
        from rich.console import Console

        console = Console(soft_wrap=True)
        _check_inputs(console, checkpoint=checkpoint, signing_key_file=signing_key_file)
        console.print(f"swarmguard demo: starting {vehicles} vehicles for {duration:g} s ...", highlight=False)
        _one_thread()
        from agents.checkpoint import CheckpointError
        from bridge.demo import DemoConfig, run_demo
        from sim.sitl.cli import parse_attack, parse_ids

        try:
            byz = parse_ids(byzantine) if byzantine else None
            d = parse_attack(attack)
            model = d.pop("model", "bias")  # 'bias' alone: BiasAttack's defaults, the paper's N(500, 1000) (as sitl --attack)
            cfg = DemoConfig(vehicles=vehicles, byzantine=byz, malicious=0 if byz is not None else malicious, attack=model, attack_params=d,
                             defense=defense, duration_s=duration, policy=checkpoint or policy, out_dir=out, speedup=speedup, seed=seed, live=live,
                             world_scale_m=world_scale, max_claim_distance_m=max_claim, summary_json=summary_json,
                             signing_key_file=signing_key_file, allow_unsigned=allow_unsigned)
            _signing(signing_key_file, allow_unsigned)
            from sim.attacks import attack_from_dict

            attack_from_dict({"model": model, **d, "malicious": (0,)}, where="--attack")
        except ValueError as exc:
            _fail(console, str(exc).replace("DemoConfig.max_claim_distance_m", "--max-claim-distance").replace("DemoConfig.", "--")
                  .replace("duration_s", "duration").replace("world_scale_m", "world-scale"))
            return
        srv = _open_web(web, web_addr, web_allow_remote, console, title=f"swarmguard demo ({defense})")
        try:
            run_demo(cfg, console, web=srv)
        except (ValueError, CheckpointError) as exc:
            _fail(console, str(exc))
        finally:
            if srv is not None:
                srv.close()
