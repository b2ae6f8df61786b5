"""``swarmguard train | eval | experiment | policies | export``: thin typer commands over agents.train /
agents.experiments / agents.checkpoint / agents.export.

Bad flags exit with status 2 and a message naming the flag/field; heavy
imports happen inside the commands.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from sim.interrupt import interruptible


def _kv(items: list[str] | None, flag: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items or []:
        if "=" not in item:
            raise typer.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint=flag)
        k, v = item.split("=", 1)
        out[k.strip()] = _num(v.strip())
    return out


def _num(v: str):
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    if v.lower() in ("true", "false"):
        return v.lower() == "true"
    return v


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _need(ref: str | Path | None, flag: str, *, policy: bool = False) -> None:
    """A file named on the command line exists (a policy reference may also be a shipped policy's name),
    checked before torch is imported; exit 2 naming it."""
    if ref is None:
        return
    p = Path(ref)
    if p.exists() or (policy and (Path(__file__).resolve().parent / "shipped" / f"{ref}.pt").is_file()):
        return
    what = "not a run folder, a checkpoint file or a shipped policy (`swarmguard policies`): no such file" if policy else "no such file"
    _fail(f"{flag}{' ' if flag else ''}{ref}: {what}")


def _starting(what: str) -> None:
    typer.echo(f"swarmguard {what}: starting ...", err=True)


#: TrainConfig fields a scenario file sets (``train --mission``) and the flags they replace
_MISSION_FLAGS = {"scenario": "--scenario", "agents": "--agents", "attack": "--attack", "malicious": "--malicious",
                  "max_cycles": "--max-cycles", "sensor_noise": "--sensor-noise"}


def mission_train_fields(path: str | Path) -> dict:
    """A ``.toml`` scenario file (``sim.mission``) -> TrainConfig fields: scenario, agents (coop-nav's N,
    predator-prey's predators), max_cycles, sensor_noise, seed, scenario_params (the file's scenario arguments,
    fixed landmarks) and attack / attack_params / malicious (the file's liar indices or fraction become a count:
    training draws the liars per episode). Raises ``ValueError`` naming ``--mission``."""
    import dataclasses

    from sim.attacks import n_liars
    from sim.mission import MissionFileError, load_mission

    try:
        m = load_mission(path)
    except (MissionFileError, ValueError, OSError) as exc:
        raise ValueError(f"--mission: {exc}") from None
    args = dict(m.scenario_args)
    size = "n_agents" if m.scenario == "cooperative_navigation" else "num_adversaries"
    agents = args.pop(size, m.n_agents if size == "n_agents" else None)
    out: dict = {"scenario": m.scenario, "max_cycles": m.max_cycles, "sensor_noise": m.sensor_noise}
    if agents is not None:
        out["agents"] = int(agents)
    if m.landmarks is not None:
        args["landmarks"] = [list(p) for p in m.landmarks]
    if args:
        out["scenario_params"] = args
    if m.seed is not None:
        out["seed"] = m.seed
    if m.attack is not None:
        model = m.attack.model
        out["attack"] = model.kind
        out["attack_params"] = dataclasses.asdict(model)
        team = out.get("agents", m.n_agents)
        out["malicious"] = len(m.attack.malicious) if m.attack.malicious is not None else n_liars(m.attack.fraction, team)
    else:
        out["attack"], out["malicious"] = "none", 0
    return out


def register(app: typer.Typer) -> None:
    """Add the learning commands to the ``swarmguard`` app."""

    @app.command("train")
    @interruptible
    def train_cmd(
        ctx: typer.Context,
        scenario: str = typer.Option("cooperative_navigation", help="cooperative_navigation | predator_prey"),
        algo: str = typer.Option("maddpg", help="a2c | ddpg | maddpg | resilient"),
        defense: str = typer.Option("none", help="none (mean) | geomed | geomed_su | geomed_su_excl | coord_median | "
                                                 "trimmed_mean | krum | multikrum | wmsr (resilient default: geomed_su)"),
        attack: str = typer.Option("none", help="none | bias | replacement | colluding | stealthy | on_off | self_position"),
        malicious: int = typer.Option(0, help="number of liars in the swarm"),
        agents: int = typer.Option(3, help="N (coop-nav agents; predator-prey predators)"),
        episodes: int = typer.Option(5000, help="training episodes, rounded up to a multiple of --n-envs (they run in batches: 200 with 32 envs -> 224)"),
        n_envs: int = typer.Option(32, "--n-envs", help="environments stepped together"),
        seed: int = typer.Option(0),
        max_cycles: int = typer.Option(None, help="episode length in steps (default 25 mpe, 60 multirotor)"),
        sensor_noise: float = typer.Option(0.0, help="perception noise std (world units)"),
        sensing_radius: float = typer.Option(None, help="partial sensing: perceive entities within this distance only"),
        sensing_dropout: float = typer.Option(0.0, help="partial sensing: probability of missing an entity per step"),
        hp: list[str] = typer.Option(None, "--hp", help="learner hyper-parameter KEY=VALUE (repeatable)"),
        attack_param: list[str] = typer.Option(None, "--attack-param", help="attack model field KEY=VALUE, e.g. mu=500"),
        defense_param: list[str] = typer.Option(None, "--defense-param", help="make_defense option KEY=VALUE"),
        scenario_param: list[str] = typer.Option(None, "--scenario-param",
                                                 help="scenario argument KEY=VALUE, e.g. local_reward=designated"),
        out: Path = typer.Option(Path("runs"), help="parent folder of the run folder"),
        name: str = typer.Option(None, help="run folder name (default: derived from the setting)"),
        checkpoint_every: int = typer.Option(1000, help="checkpoint every this many episodes (0 = final only)"),
        device: str = typer.Option("cpu"),
        threads: int = typer.Option(1, help="torch threads"),
        tensorboard: bool | None = typer.Option(None, "--tensorboard/--no-tensorboard",
                                                help="TensorBoard events in RUN/tb (default: when tensorboard is installed)"),
        progress: bool = typer.Option(True, help="show a progress bar"),
        dynamics: str = typer.Option("mpe", help="mpe (mpe2 point masses) | multirotor (velocity setpoints in m/s)"),
        dynamics_param: list[str] = typer.Option(None, "--dynamics-param",
                                                 help="multirotor parameter KEY=VALUE: tau_s, max_accel_m_s2, max_speed_m_s, "
                                                      "control_dt_s, world_scale_m"),
        actions: str = typer.Option("auto", help="auto | discrete | continuous (multirotor setpoints; ddpg/maddpg/resilient)"),
        mission: Path = typer.Option(None, "--mission", help="a .toml scenario file (mission_files/): scenario, agents, "
                                     "max cycles, sensor noise, seed, scenario arguments and the attack come from it "
                                     "(its liars become a --malicious count, drawn per episode)"),
    ) -> None:
        """Train one learner; prints the run folder and its summary."""
        _need(mission, "--mission")
        _starting("train")
        import torch

        from agents.train import TrainConfig, train

        try:
            fields = dict(scenario=scenario, attack=attack, malicious=malicious, agents=agents, max_cycles=max_cycles,
                          sensor_noise=sensor_noise, seed=seed, attack_params=_kv(attack_param, "--attack-param"),
                          scenario_params=_kv(scenario_param, "--scenario-param"))
            if mission is not None:
                def given(key: str) -> bool:  # set on the command line (not its default)
                    return getattr(ctx.get_parameter_source(key), "name", "DEFAULT") != "DEFAULT"

                from_file = mission_train_fields(mission)
                clash = [flag for key, flag in _MISSION_FLAGS.items()
                         if key in from_file and given(key)]
                if clash:
                    raise ValueError(f"--mission {mission} sets {', '.join(clash)}: leave {'it' if len(clash) == 1 else 'them'} out")
                if given("seed"):
                    from_file.pop("seed", None)  # an explicit --seed wins over the file's
                fields.update({k: ({**v, **fields[k]} if isinstance(v, dict) else v) for k, v in from_file.items()})
            cfg = TrainConfig(
                algo=algo, defense=defense, episodes=episodes, n_envs=n_envs,
                sensing_radius=sensing_radius, sensing_dropout=sensing_dropout,
                algo_params=_kv(hp, "--hp"), defense_params=_kv(defense_param, "--defense-param"),
                out_dir=str(out), run_name=name,
                checkpoint_every=checkpoint_every, device=device, tensorboard=tensorboard, progress=progress,
                dynamics=dynamics, dynamics_params=_kv(dynamics_param, "--dynamics-param"), actions=actions, **fields,
            )
            if threads < 1:
                raise ValueError(f"--threads must be >= 1, got {threads}")
        except ValueError as exc:
            _fail(str(exc))
        torch.set_num_threads(threads)
        try:
            run = train(cfg)
        except ValueError as exc:
            _fail(str(exc))
        typer.echo(str(run))
        typer.echo((run / "summary.json").read_text())

    @app.command("eval")
    def eval_cmd(
        run: str = typer.Argument(..., help="a run folder written by `swarmguard train`, a checkpoint file, or a shipped "
                                            "policy's name (`swarmguard policies`)"),
        episodes: int = typer.Option(100),
        seed: int = typer.Option(12345),
        checkpoint: Path = typer.Option(None, help="a checkpoint file (default: the run's final policy.pt)"),
        attack: str = typer.Option(None, help="evaluate under this attack instead of the run's"),
        malicious: int = typer.Option(None),
        defense: str = typer.Option(None, help="evaluate with this defense instead of the run's"),
        scenario_param: list[str] = typer.Option(
            None, "--scenario-param",
            help="evaluate with this scenario argument KEY=VALUE (over the run's), e.g. local_reward=collisions"),
        reference: list[str] = typer.Option(
            None, "--reference",
            help="reference policy on the same episodes (repeatable; default random): random | hover | scripted_greedy | "
                 "scripted_index | scripted_nearest (scripted: multirotor cooperative navigation)"),
        sensor_noise: float = typer.Option(None, help="evaluate with this perception noise instead of the run's"),
        sitl: bool = typer.Option(False, "--sitl", help="closed loop: the same episodes in the batched sim and through the "
                                                        "embedded SITL + gateway + fly (lock-step, simulated time), with and "
                                                        "without liars, beside the scripted reference (bridge.evaluate)"),
        seeds: int = typer.Option(3, "--seeds", help="--sitl: episodes (seeds 0..N-1) per row"),
        autopilot: str = typer.Option("px4", "--autopilot", help="--sitl: SITL flavour (px4 | ardupilot)"),
        sitl_reference: bool = typer.Option(True, "--sitl-reference/--no-sitl-reference",
                                            help="--sitl: also fly the scripted reference"),
    ) -> None:
        """Evaluate a trained policy greedily beside reference policies; prints one JSON line."""
        _need(run, "", policy=True)
        _need(checkpoint, "--checkpoint")
        _starting("eval")
        import torch

        if sitl:
            torch.set_num_threads(1)
            from agents.checkpoint import CheckpointError
            from bridge.evaluate import closed_loop_table, format_table

            if seeds < 1:
                _fail(f"--seeds must be >= 1, got {seeds}")
            try:
                res = closed_loop_table(run, tuple(range(seeds)), scripted=sitl_reference, autopilot=autopilot, progress=lambda m: typer.echo(m, err=True))
            except (ValueError, CheckpointError) as exc:
                _fail(str(exc))
            typer.echo(format_table(res))
            typer.echo(json.dumps({**res, "rows": [{k: v for k, v in r.items() if k != "episodes"} for r in res["rows"]]}))
            return

        from agents.checkpoint import CheckpointError
        from agents.train import evaluate

        torch.set_num_threads(1)
        over = {k: v for k, v in (("attack", attack), ("malicious", malicious), ("defense", defense),
                                  ("sensor_noise", sensor_noise)) if v is not None}
        if over.get("attack") == "none" and "malicious" not in over:
            over["malicious"] = 0
        try:
            if scenario_param:
                from agents.train import load_run_config

                over["scenario_params"] = {**load_run_config(run).scenario_params, **_kv(scenario_param, "--scenario-param")}
            res = evaluate(run, episodes=episodes, seed=seed, checkpoint=checkpoint, overrides=over,
                           references=tuple(reference) if reference else ("random",))
        except (ValueError, CheckpointError) as exc:
            _fail(str(exc))
        typer.echo(json.dumps(res))

    @app.command("experiment")
    @interruptible
    def experiment_cmd(
        name: str = typer.Argument(..., help="an experiment name (see `swarmguard experiment list`) or list"),
        quick: bool = typer.Option(False, help="CI size (few episodes, 2 seeds)"),
        seeds: int = typer.Option(None, help="seeds per setting (default 5, quick 2)"),
        episodes: int = typer.Option(None, help="override the episodes per run"),
        workers: int = typer.Option(None, help="parallel processes (default: CPU count)"),
        backend: str = typer.Option("local", help="local | ray"),
        out: Path = typer.Option(Path("runs/experiments")),
        only: list[str] = typer.Option(None, "--only", help="run only settings whose label contains this (repeatable)"),
        scenario_param: list[str] = typer.Option(
            None, "--scenario-param",
            help="scenario argument KEY=VALUE for every run, e.g. local_reward=collisions (use another --out)"),
        results: Path = typer.Option(None, "--results", help="also write RESULTS/<name>.json (the committed results file)"),
        eval_episodes: int = typer.Option(None, "--eval-episodes", help="greedy evaluation episodes per run (default 256)"),
    ) -> None:
        """Run a named experiment: train what is missing, evaluate, write results.json, table.md, curves.png."""
        if name != "list":
            _starting(f"experiment {name}")
        from agents.experiments import list_experiments, run_experiment

        if name == "list":
            for n, title, k in list_experiments():
                typer.echo(f"{n:14s} {k:2d} settings  {title}")
            return
        try:
            extra = {"scenario_params": _kv(scenario_param, "--scenario-param")} if scenario_param else None
            folder = run_experiment(name, quick=quick, seeds=seeds, episodes=episodes, workers=workers,
                                    backend=backend, out_dir=out, only=tuple(only) if only else None, extra=extra,
                                    results_dir=results, eval_episodes=eval_episodes)
        except (ValueError, RuntimeError) as exc:
            _fail(str(exc))
        typer.echo(str(folder))
        typer.echo((folder / "table.md").read_text())

    @app.command("report")
    def report_cmd(
        results: Path = typer.Option(Path("docs/results"), "--results", help="folder of the results files"),
        figures: Path = typer.Option(Path("docs/learning"), "--figures", help="where the curves go"),
    ) -> None:
        """Regenerate every table, plot and generated doc block from the results files (no training)."""
        from agents.report import report_all

        if not results.is_dir():
            _fail(f"--results {results}: not a folder")
        try:
            done = report_all(results, figures)
        except (ValueError, KeyError) as exc:
            _fail(f"{type(exc).__name__}: {exc}")
        for doc, names in done.items():
            typer.echo(f"{doc}: {', '.join(names) if names else 'no generated blocks'}")

    @app.command("policies")
    def policies_cmd(
        as_json: bool = typer.Option(False, "--json", help="print the sidecars as one JSON line"),
    ) -> None:
        """List the shipped policies (names for eval / export / fly --checkpoint) with their evaluation figures."""
        from agents.checkpoint import shipped_policies

        items = shipped_policies()
        if as_json:
            typer.echo(json.dumps({p["name"]: p["sidecar"] for p in items}, default=str))
            return
        if not items:
            typer.echo("no shipped policies")
            return
        for p in items:
            side = p["sidecar"]
            ev = side.get("evaluation", {})
            typer.echo(f"{p['name']:32s} {side.get('description', '')}")
            for setting, figs in ev.get("settings", {}).items():
                typer.echo(f"    {setting:24s} reward {figs.get('reward', float('nan')):8.1f}   "
                           f"final coverage {figs.get('final_coverage_m', float('nan')):5.2f} m")

    @app.command("export")
    def export_cmd(
        policy: str = typer.Argument(..., help="a run folder, a checkpoint file or a shipped policy's name"),
        fmt: str = typer.Option("torchscript", "--format", help="torchscript | onnx"),
        out: Path = typer.Option(None, help="model file to write (default: <name>.pt / <name>.onnx here)"),
    ) -> None:
        """Write the policy's actor alone (TorchScript or ONNX) and a sidecar JSON of its observation layout,
        units, action bounds and provenance."""
        _need(policy, "", policy=True)
        import torch

        from agents.checkpoint import CheckpointError
        from agents.export import FORMATS, export_policy

        torch.set_num_threads(1)
        if fmt not in FORMATS:
            _fail(f"--format must be one of {list(FORMATS)}, got {fmt!r}")
        if out is None:
            stem = Path(policy).name if Path(policy).exists() else policy
            out = Path(f"{Path(stem).stem}.{'pt' if fmt == 'torchscript' else 'onnx'}")
        try:
            model, side = export_policy(policy, out, fmt)
        except (ValueError, CheckpointError, RuntimeError) as exc:
            _fail(str(exc))
        typer.echo(str(model))
        typer.echo(str(side))
