"""Named experiments: grids of training runs, their greedy evaluation, and a results file.

``run_experiment(name, quick=False, seeds=None, workers=None, backend="local", out_dir=..., results_dir=None)``
trains every (setting, seed) of the experiment that is not already trained — in parallel
processes on this machine by default, or as Ray tasks with ``backend="ray"`` (optional extra
``swarmguard[ray]``; ``RAY_ADDRESS`` selects a cluster) —, evaluates each final policy
greedily on the fixed evaluation episodes (:data:`EVAL_EPISODES` episodes of seed
:data:`agents.train.EVAL_SEED`, the same starts for every line), measures the scripted
references on the same episodes, and writes ``<out_dir>/<name>[-quick]/results.json``
(and ``<results_dir>/<name>.json``: the small committed file every table and plot is made
from, see :mod:`agents.report`), plus ``table.md`` and ``curves.png`` beside it.

Runs live in ``<out_dir>/runs/<run name>``, named by their config (a readable prefix and a
hash of every field that changes what a run computes), so experiments that share a line (the
clean N=5 run is in most of them) share its runs. A finished run is reused only when its
recorded config equals the planned one; one written by another config is kept as
``<run>.stale-<time>`` and trained again. Interrupting keeps every finished run; running the
command again trains only what is missing.

Every experiment here is beyond the paper's literal setup in one respect: the reward is the
*designated* local reward (``local_reward="designated"``, agent i also pays its distance to
landmark i), with which the learners navigate (with mpe2's reward they stall at the hover
level for N >= 5, so a defense would protect policies that use nothing they perceive). Each
cooperative-navigation run is also scored on mpe2's reward (``eval_mpe2``). Perception noise
is :data:`SENSOR_NOISE` everywhere.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.train import EVAL_SEED, TrainConfig

BIAS = {"mu": 500.0, "sigma": 1000.0}
SENSOR_NOISE = 0.05
"""Perception noise std (world units, 2.5 % of the arena's width) in every experiment: each agent
perceives every entity it senses with N(0, 0.05^2) noise per coordinate and reports what it
perceives. Without noise the geometric median of the honest reports *is* the truth."""
DESIGNATED = {"local_reward": "designated"}
REPLACEMENT_NORMAL = {"distribution": "normal", **BIAS}
"""Fig 7's replacement: the paper's caption gives N(500, 1000) for the corrupted data."""
EVAL_EPISODES = 256
"""Greedy evaluation episodes per run (one batch, seed :data:`agents.train.EVAL_SEED`)."""
CURVE_POINTS = 60
"""Points per stored learning curve (results files stay small)."""


@dataclass(frozen=True)
class Setting:
    """One line of an experiment: a label, the TrainConfig fields that define it, its references."""

    label: str
    overrides: dict
    paper: float | None = None
    """The paper's average reward for this line (None where the paper gives none)."""
    clean_ref: str | None = None
    """Label of the attack-free line this one is compared with (paired by seed)."""
    undefended_ref: str | None = None
    """Label of the undefended line under the same attack (paired by seed)."""
    group: str = ""
    """Panel / table block the line belongs to (e.g. "radius 0.5")."""
    kind: str = ""
    """What the line is (``clean``, ``mean``, ``own``, ``geomed_su``, ...): colours and the headline."""


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    base: dict
    settings: tuple[Setting, ...]
    episodes: int = 2000
    seeds: int = 5
    quick_episodes: int = 64
    note: str = ""
    paper_figure: str = ""
    """The paper's figure this reproduces ("" = not in the paper)."""


# --- the rows -----------------------------------------------------------------------------------
ROWS: dict[str, tuple[str, dict]] = {
    "own": ("own perception only", {"algo": "maddpg", "defense": "own"}),
    "mean": ("mean (undefended MADDPG)", {"algo": "maddpg"}),
    "mean_su": ("mean + state update (flag β)", {"algo": "maddpg", "defense": "mean_su", "defense_params": {"beta": "flags"}}),
    "geomed": ("geometric median, no state update", {"algo": "maddpg", "defense": "geomed"}),
    "geomed_su": ("geometric median + state update, flag β (resilient)", {"algo": "resilient"}),
    "geomed_su_reward": ("geometric median + state update, paper's reward β",
                         {"algo": "resilient", "defense_params": {"beta": "reward", "calibration": "@clean"}}),
    "coord_median": ("coordinate median", {"algo": "maddpg", "defense": "coord_median"}),
    "trimmed_mean": ("trimmed mean", {"algo": "maddpg", "defense": "trimmed_mean"}),
    "krum": ("Krum", {"algo": "maddpg", "defense": "krum"}),
    "excl": ("residual exclusion (geomed_su_excl)", {"algo": "maddpg", "defense": "geomed_su_excl"}),
    "geomed_su_q": ("resilient + quorum 2β+1 (flag β)", {"algo": "resilient", "defense_params": {"quorum": "beta"}}),
    "geomed_su_qf": ("resilient + quorum 2f+1 (f = the liars)",
                     {"algo": "resilient", "defense_params": {"quorum": "@liars"}}),
    "excl_q": ("residual exclusion + quorum 2f+1 (f = the liars)",
               {"algo": "maddpg", "defense": "geomed_su_excl", "defense_params": {"quorum": "@liars"}}),
}
"""The ablation rows: key -> (label, TrainConfig fields). The quorum rows (beyond the paper, for partial
sensing) fuse an entity only where its reports can outvote the liars (>= 2f+1 of them); ``"@liars"`` is the
line's number of liars (the bound f a deployment assumes), filled in by :func:`_rows`. ``"@clean"`` is the clean line's run
folder of the same seed (the reward β is calibrated from it)."""
ABLATION = ("own", "mean", "mean_su", "geomed", "geomed_su", "geomed_su_reward", "coord_median", "trimmed_mean",
            "krum", "excl")
SWEEP = ("own", "mean", "geomed_su", "excl")


def _rows(att: dict, keys, *, clean: str, prefix: str = "", group: str = "", extra: dict | None = None,
          paper: dict | None = None) -> list[Setting]:
    """Settings for ``keys`` of :data:`ROWS` under attack fields ``att``."""
    out = []
    undefended = f"{prefix}{ROWS['mean'][0]}" if "mean" in keys else None
    for k in keys:
        label, ov = ROWS[k]
        fields = {**(extra or {}), **att, **ov}
        if "defense_params" in ov and "defense_params" in (extra or {}):
            fields["defense_params"] = {**extra["defense_params"], **ov["defense_params"]}
        if fields.get("defense_params", {}).get("quorum") == "@liars":
            fields["defense_params"] = {**fields["defense_params"], "quorum": int(att["malicious"])}
        out.append(Setting(f"{prefix}{label}", fields, (paper or {}).get(k), clean,
                           None if k == "mean" else undefended, group, k))
    return out


def _clean(label: str = "clean (MADDPG, no liars)", extra: dict | None = None, group: str = "", paper=None) -> Setting:
    return Setting(label, {**(extra or {}), "algo": "maddpg"}, paper, None, None, group, "clean")


def _bias(k: int, params=None) -> dict:
    return {"attack": "bias", "attack_params": dict(params or BIAS), "malicious": k}


def _grid_ablation() -> tuple[Setting, ...]:
    return (_clean(), *_rows(_bias(2), ABLATION, clean="clean (MADDPG, no liars)"))


SENSING_RADII = (0.8, 0.4)
SENSING_ABLATION_RADIUS = 0.8
"""The radius where the sweep's lines (clean, own-only, undefended, resilient) are joined by residual
exclusion and the geometric median without the state update."""


def _grid_sensing() -> tuple[Setting, ...]:
    out: list[Setting] = []
    for r in SENSING_RADII:
        g = f"radius {r:g}"
        ex = {"sensing_radius": r}
        clean = f"r={r:g}: clean (MADDPG, no liars)"
        out.append(_clean(clean, ex, g))
        keys = ("own", "mean", "geomed_su") + (("excl", "geomed") if r == SENSING_ABLATION_RADIUS else ()) + \
            ("geomed_su_qf", "excl_q")
        out += _rows(_bias(2), keys, clean=clean, prefix=f"r={r:g}: ", group=g, extra=ex)
    return tuple(out)


SENSING_HONEST_RADIUS = 0.8


def _grid_sensing_honest() -> tuple[Setting, ...]:
    """Partial sensing with 1 liar of 5 at radius 0.8, with the quorum lines (the clean line is the sensing
    experiment's r=0.8 clean run, the same config)."""
    r = SENSING_HONEST_RADIUS
    ex = {"sensing_radius": r}
    clean = f"r={r:g}: clean (MADDPG, no liars)"
    return (_clean(clean, ex), *_rows(_bias(1), ("own", "mean", "geomed_su", "excl", "geomed", "geomed_su_q", "geomed_su_qf",
                                                        "excl_q"),
                                      clean=clean, prefix=f"r={r:g}, 1 liar: ", extra=ex))


SENSING_N9_LIARS = 3


def _grid_sensing_n9() -> tuple[Setting, ...]:
    """Partial sensing at N = 9 (Fig 4a's team and liars, 3 of 9) at radius 0.8, 5000 episodes."""
    r, k = SENSING_HONEST_RADIUS, SENSING_N9_LIARS
    ex = {"sensing_radius": r, "agents": 9, "episodes": 5000}
    clean = f"N=9, r={r:g}: clean (MADDPG, no liars)"
    return (_clean(clean, ex), *_rows(_bias(k), ("own", "mean", "geomed_su", "excl", "geomed_su_qf", "excl_q"),
                                      clean=clean, prefix=f"N=9, r={r:g}, {k} liars: ", extra=ex))


ATTACKS = {
    "colluding": ("colluding, shift 0.3 (shared direction)", {"attack": "colluding", "attack_params": {"magnitude": 0.3}}),
    "stealthy": ("ALIE (z_max)", {"attack": "stealthy", "attack_params": {}}),
    "on_off": ("on-off bias N(500,1000), 5 on / 5 off",
               {"attack": "on_off", "attack_params": {"inner": {"model": "bias", **BIAS}, "on_steps": 5, "off_steps": 5}}),
    "self_position": ("self-position lie, offset (0.3, 0.3)",
                      {"attack": "self_position", "attack_params": {"offset": (0.3, 0.3)}}),
}


def _grid_attacks() -> tuple[Setting, ...]:
    out: list[Setting] = [_clean()]
    for key, (name, att) in ATTACKS.items():
        keys = ("mean", "geomed_su")  # residual exclusion's rates on these attacks: the detection study
        out += _rows({**att, "malicious": 2}, keys, clean="clean (MADDPG, no liars)", prefix=f"{name}: ", group=name)
    return tuple(out)


FIG7_LIARS = (3,)
"""60 % of N=5 (20 and 40 % were cut for time: the ablation's 40 % bias lines are their analogue)."""


def _grid_fig7() -> tuple[Setting, ...]:
    paper_base = {1: -72, 2: -85, 3: -59}
    out: list[Setting] = [_clean(paper=-17)]
    for k in FIG7_LIARS:
        att = {"attack": "replacement", "attack_params": REPLACEMENT_NORMAL, "malicious": k}
        keys = ABLATION if k == 3 else ("mean", "geomed_su")
        out += _rows(att, keys, clean="clean (MADDPG, no liars)", prefix=f"{20 * k}% liars: ", group=f"{20 * k}% liars",
                     paper={"mean": paper_base[k], "geomed_su": -17 if k < 3 else None})
    return tuple(out)


FIG6_LEVELS = ((0.0, 1.0), (500.0, 1000.0))
"""The paper's end points (its middle levels are not named; N(10,10) and N(100,100) were cut for time)."""


def _grid_fig6() -> tuple[Setting, ...]:
    paper_base = {(0.0, 1.0): -81, (500.0, 1000.0): -159}
    out: list[Setting] = [_clean(paper=-15)]
    for mu, sigma in FIG6_LEVELS:
        out += _rows(_bias(2, {"mu": mu, "sigma": sigma}), ABLATION, clean="clean (MADDPG, no liars)",  # N(500,1000): the ablation's runs
                     prefix=f"bias N({mu:g},{sigma:g}): ", group=f"N({mu:g},{sigma:g})",
                     paper={"mean": paper_base[(mu, sigma)], "geomed_su": -15})
    return tuple(out)


FIG5_N = (3, 5, 9)
FIG5_EPISODES = {3: 2000, 5: 2000, 9: 5000}
FIG5_ABLATION_N = (3, 5, 9)
"""Team sizes whose Fig 5 table has every ablation row (N = 5's are the ablation experiment's runs)."""


def _grid_fig5() -> tuple[Setting, ...]:
    paper_res = {3: -6, 5: -21, 7: -33, 9: -64}
    paper_base = {3: -41, 5: -62, 7: -93, 9: -122}
    out: list[Setting] = []
    for n in FIG5_N:
        k = max(1, round(0.4 * n))
        ex = {"agents": n, "episodes": FIG5_EPISODES[n]}
        clean = f"N={n}: clean (MADDPG, no liars)"
        out.append(_clean(clean, ex, f"N={n}"))
        keys = ABLATION if n in FIG5_ABLATION_N else ("mean", "geomed_su")
        out += _rows(_bias(k), keys, clean=clean, prefix=f"N={n}, {k} liars: ", group=f"N={n}",
                     extra=ex, paper={"mean": paper_base[n], "geomed_su": paper_res[n]})
    return tuple(out)


def _grid_fig4a() -> tuple[Setting, ...]:
    ex = {"agents": 9, "episodes": 5000}
    return (_clean(extra=ex), *_rows(_bias(3), ABLATION, clean="clean (MADDPG, no liars)", extra=ex,
                                     paper={"mean": -121, "geomed_su": -48}))


def _grid_fig4b() -> tuple[Setting, ...]:
    att = _bias(1)
    clean = "clean (MADDPG, no liars)"
    out = [_clean()]
    out += _rows(att, ABLATION, clean=clean, paper={"mean": 3, "geomed_su": 11})
    return tuple(out)


GRID_ORDER = ("ablation", "sensing", "fig4b", "beta", "attacks_eval", "fig7", "attacks", "fig5", "fig6", "fig4a")
"""The order the full grid was run in (priority first)."""


_COOP = {"scenario": "cooperative_navigation", "agents": 5, "sensor_noise": SENSOR_NOISE, "scenario_params": DESIGNATED}

EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment("ablation", "Ablation: cooperative navigation, N=5, 2 liars, bias N(500,1000), full sensing",
                   _COOP, _grid_ablation(),
                   note="Every member perceives every entity (noise 0.05): the setting of Figs 5-7 at N=5. "
                        "All lines are MADDPG; they differ only in how a member fuses the reports."),
        Experiment("sensing", "Partial sensing: cooperative navigation, N=5, 2 liars, bias N(500,1000), sensing radius 0.8 / 0.4",
                   _COOP, _grid_sensing(),
                   note="An agent perceives only entities within the radius (itself always) and reports only those; "
                        "entities nobody perceives show at relative position 0. The full-sensing lines are the "
                        "ablation experiment's."),
        Experiment("sensing_honest", "Partial sensing with one liar: cooperative navigation, N=5, 1 liar, "
                   "bias N(500,1000), sensing radius 0.8", _COOP, _grid_sensing_honest(),
                   note="Where consensus is needed, with fewer liars than the sensing sweep's 2: with 1 liar of 5 the "
                        "peers' reports of a landmark lack an honest majority half as often. The quorum lines fuse a "
                        "landmark only where its reports can outvote the liars (2f+1 of them; f the line's liars, or "
                        "the rounded flag β); the clean line is the sensing sweep's r=0.8 run."),
        Experiment("sensing_n9", "Partial sensing at N=9: cooperative navigation, 3 liars, bias N(500,1000), "
                   "sensing radius 0.8", {**_COOP, "agents": 9}, _grid_sensing_n9(), episodes=5000,
                   note="Fig 4a's team and liars (3 of 9) with partial sensing: more members see each landmark than at "
                        "N=5. The quorum lines fuse a landmark only where its reports can outvote the liars (2f+1 of "
                        "them, f = 3 minus the liars already excluded for exclusion + quorum). 5000 episodes, as Fig 4a."),
        Experiment("attacks", "Attacks beyond the paper: cooperative navigation, N=5, 2 liars, full sensing",
                   _COOP, _grid_attacks(),
                   note="Colluding liars share one shift per env and step; ALIE reports the honest mean + z_max "
                        "honest stds; on-off alternates the paper's bias with honest reports; the self-position "
                        "liar shifts only its own reported position. Detection: fraction of liars (TPR) and of "
                        "honest reporters (FPR) the defense suspects at each evaluation episode's last step."),
        Experiment("fig7", "Fig 7: cooperative navigation, N=5, replacement N(500,1000), 60 % liars",
                   _COOP, _grid_fig7(), paper_figure="7",
                   note="Liars report positions drawn from N(500, 1000) per coordinate instead of the truth. "
                        "At 60 % the liars are a majority: no median-based defense can hold. The 20 and 40 % levels were "
                        "cut for time (the ablation's 40 % bias lines are their analogue). Every ablation row at 60 %."),
        Experiment("fig6", "Fig 6: cooperative navigation, N=5, 2 liars, bias N(0,1) and N(500,1000)",
                   _COOP, _grid_fig6(), paper_figure="6",
                   note="The paper's two named end points; middle levels were cut for time. Every ablation row at both (at "
                        "N(500,1000) the ablation experiment's runs)."),
        Experiment("fig5", "Fig 5: cooperative navigation, N = 3, 5, 9, 40 % liars, bias N(500,1000)",
                   _COOP, _grid_fig5(), paper_figure="5",
                   note="40 % of N rounded: 1, 2, 4 liars. N=7 was cut; N=9 trains 5000 episodes, N=3 and 5 2000. Every "
                        "ablation row (N=5's are the ablation's runs)."),
        Experiment("fig4a", "Fig 4a: cooperative navigation, N=9, 3 liars, bias N(500,1000)",
                   {**_COOP, "agents": 9}, _grid_fig4a(), episodes=5000, paper_figure="4a",
                   note="The clean line is Fig 5's N=9 clean runs (the same config). Every ablation row; the A2C / DDPG "
                        "baselines were cut for time."),
        Experiment("fig4b", "Fig 4b: predator-prey, 3 predators, 1 prey, 1 liar, bias N(500,1000)",
                   {"scenario": "predator_prey", "agents": 3, "sensor_noise": SENSOR_NOISE}, _grid_fig4b(),
                   episodes=2000, paper_figure="4b",
                   note="Reward = the predators' mean per-agent return (mpe2's); the prey learns with the same "
                        "algorithm and is never attacked. 2000 episodes (the paper's 5000 and the A2C / DDPG baselines were "
                        "cut for time). Every ablation row."),
    )
}


# --- planning -------------------------------------------------------------------------------------
#: TrainConfig fields that do not change what a run computes
_NOT_RESULT_FIELDS = ("progress", "out_dir", "run_name", "tensorboard", "checkpoint_every", "log_every")


#: TrainConfig fields added after runs of the grid were trained, with the value that reproduces what
#: those runs computed: at that value a field is left out of the run name's hash (and of the reuse
#: check), so a run trained before the field existed keeps its folder name and stays reusable.
_LATER_FIELDS = {"dynamics": "mpe", "dynamics_params": {}, "actions": "discrete"}


def _result_fields(cfg: TrainConfig) -> dict:
    d = json.loads(json.dumps(cfg.to_dict(), default=str))
    return {k: v for k, v in d.items()
            if k not in _NOT_RESULT_FIELDS and not (k in _LATER_FIELDS and v == _LATER_FIELDS[k])}


def run_name(cfg: TrainConfig) -> str:
    """A run folder name from the config: readable prefix + hash of every result field but the seed."""
    fields = _result_fields(cfg)
    fields.pop("seed")
    digest = hashlib.sha1(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:10]
    att = "clean" if cfg.attack == "none" else f"{cfg.attack}{cfg.malicious}"
    sens = "" if cfg.sensing() is None else f"_r{cfg.sensing_radius}" + (f"_p{cfg.sensing_dropout}" if cfg.sensing_dropout else "")
    scen = {"cooperative_navigation": "cn", "predator_prey": "pp"}[cfg.scenario]
    return f"{scen}{cfg.agents}_{cfg.algo}_{cfg.defense}_{att}{sens}_e{cfg.episodes}_{digest}__s{cfg.seed}"


def plan(name: str, *, quick: bool = False, seeds: int | None = None, episodes: int | None = None,
         out_dir: str | Path = "runs/experiments", extra: dict | None = None,
         only: tuple[str, ...] | None = None) -> tuple[Path, list[tuple[str, int, TrainConfig]]]:
    """The experiment's folder and its ``(label, seed, TrainConfig)`` jobs (validated before anything runs).

    ``only``: keep the settings whose label contains one of these substrings, plus the clean lines
    they are compared with."""
    try:
        exp = EXPERIMENTS[name]
    except KeyError:
        raise ValueError(f"unknown experiment {name!r}; choose one of {sorted(EXPERIMENTS)}") from None
    n_seeds = seeds if seeds is not None else (2 if quick else exp.seeds)
    if n_seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {n_seeds}")
    folder = Path(out_dir) / (name + ("-quick" if quick else ""))
    runs_dir = Path(out_dir) / ("runs-quick" if quick else "runs")
    settings = [s for s in exp.settings if not only or any(o in s.label for o in only)]
    if not settings:
        raise ValueError(f"only={list(only or ())} matches no setting of {name}; labels: {[s.label for s in exp.settings]}")
    needed = {s.clean_ref for s in settings if s.clean_ref}
    settings = [s for s in exp.settings if s in settings or s.label in needed]
    by_label = {s.label: s for s in exp.settings}
    jobs: list[tuple[str, int, TrainConfig]] = []
    for seed in range(n_seeds):
        cfgs: dict[str, TrainConfig] = {}
        for s in sorted(settings, key=lambda s: "@clean" in json.dumps(s.overrides)):  # clean lines first
            fields = {**exp.base, **s.overrides, **(extra or {})}
            fields["episodes"] = episodes if episodes is not None else (
                exp.quick_episodes if quick else fields.get("episodes", exp.episodes))
            fields.update(seed=seed, progress=False, out_dir=str(runs_dir), checkpoint_every=0, tensorboard=False)
            dp = fields.get("defense_params") or {}
            if dp.get("calibration") == "@clean":
                ref = cfgs[by_label[s.clean_ref].label]
                fields["defense_params"] = {**dp, "calibration": str(Path(ref.out_dir).resolve() / str(ref.run_name))}
            cfg = TrainConfig.from_dict(fields)
            cfg = TrainConfig.from_dict({**cfg.to_dict(), "run_name": run_name(cfg)})
            cfgs[s.label] = cfg
        jobs += [(s.label, seed, cfgs[s.label]) for s in settings]
    return folder, jobs


def _depends(cfg: TrainConfig) -> bool:
    return "calibration" in cfg.defense_params


def _run_one(cfg: TrainConfig) -> str:
    import torch

    torch.set_num_threads(1)
    from agents.train import train

    return str(train(cfg))


def run_experiment(name: str, *, quick: bool = False, seeds: int | None = None, workers: int | None = None,
                   backend: str = "local", episodes: int | None = None, out_dir: str | Path = "runs/experiments",
                   extra: dict | None = None, progress: bool = True, skip_existing: bool = True,
                   only: tuple[str, ...] | None = None, results_dir: str | Path | None = None,
                   eval_episodes: int | None = None) -> Path:
    """Train, evaluate and collect the experiment; returns its folder (module docstring).

    ``backend``: "local" (a ``multiprocessing`` pool of ``workers`` processes, default the CPU
    count) or "ray". Runs whose calibration depends on another run's policy train after it.
    ``results_dir``: also write ``<results_dir>/<name>.json`` (the committed results file).
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if name in STUDIES:
        return run_study(name, quick=quick, seeds=seeds, out_dir=out_dir, results_dir=results_dir, progress=progress,
                         workers=workers, only=only)
    folder, jobs = plan(name, quick=quick, seeds=seeds, episodes=episodes, out_dir=out_dir, extra=extra, only=only)
    folder.mkdir(parents=True, exist_ok=True)
    seen: set[str] = set()
    todo = []
    for _, _, cfg in jobs:
        if cfg.run_name not in seen and not (skip_existing and _reusable(cfg)):
            todo.append(cfg)
        seen.add(str(cfg.run_name))
    title = EXPERIMENTS[name].title
    try:
        for phase in ([c for c in todo if not _depends(c)], [c for c in todo if _depends(c)]):
            if not phase:
                continue
            if backend == "ray":
                _run_ray(phase, progress, title)
            else:
                _run_local(phase, workers or os.cpu_count() or 1, progress, title)
    except KeyboardInterrupt:  # Ctrl-C / SIGTERM: finished runs stay (reused next time), no report from a partial grid
        from sim.interrupt import Interrupted

        done = sum(1 for _, _, cfg in jobs if _finished(cfg))
        raise Interrupted(kept=[f"{folder}: {done} of {len(jobs)} runs finished (the same command trains the rest)"],
                          result=folder) from None
    n_eval = eval_episodes or (32 if quick else EVAL_EPISODES)
    results = collect(name, jobs, eval_episodes=n_eval, progress=progress)
    results["quick"] = quick
    (folder / "results.json").write_text(json.dumps(results, indent=1))
    if results_dir is not None:
        Path(results_dir).mkdir(parents=True, exist_ok=True)
        (Path(results_dir) / f"{name}.json").write_text(json.dumps(results, indent=1))
    from agents.report import render_experiment

    render_experiment(results, folder / "table.md", folder / "curves.png")
    return folder


def _finished(cfg: TrainConfig) -> bool:
    """A run folder with a summary not marked interrupted (read only; :func:`_reusable` also checks the config)."""
    try:
        return not json.loads((Path(cfg.out_dir) / str(cfg.run_name) / "summary.json").read_text()).get("interrupted")
    except (OSError, ValueError, AttributeError):
        return False


def _reusable(cfg: TrainConfig) -> bool:
    """Whether the run folder of ``cfg`` already holds a finished run *of this config* (module doc)."""
    run = Path(cfg.out_dir) / str(cfg.run_name)
    if not (run / "summary.json").exists():
        return False
    try:
        if json.loads((run / "summary.json").read_text()).get("interrupted"):
            return False  # stopped by Ctrl-C / SIGTERM: trained again (over it)
    except (OSError, ValueError, AttributeError):
        return False
    want = _result_fields(cfg)
    try:
        have = json.loads((run / "config.json").read_text())["train"]
        # through TrainConfig: fields an older config.json lacks take their defaults
        have = _result_fields(TrainConfig.from_dict(have))
    except (OSError, ValueError, KeyError, TypeError):
        have = None
    if have == want:
        return True
    stale = run.with_name(f"{run.name}.stale-{time.strftime('%Y%m%d-%H%M%S')}")
    run.rename(stale)
    diff = ["config.json unreadable"] if have is None else sorted(k for k in want if have.get(k) != want[k])
    print(f"experiment: {run} was trained with a different config ({', '.join(diff)}); kept as {stale.name}, training again")
    return False


def _run_local(cfgs: list[TrainConfig], workers: int, progress: bool, title: str) -> None:
    import multiprocessing as mp

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    workers = max(1, min(workers, len(cfgs)))
    cols = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("runs"), TimeElapsedColumn())
    with Progress(*cols, disable=not progress) as bar:
        task = bar.add_task(title[:60], total=len(cfgs))
        if workers == 1:
            for cfg in cfgs:
                _run_one(cfg)
                bar.advance(task)
            return
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, maxtasksperchild=4) as pool:
            for _ in pool.imap_unordered(_run_one, cfgs):
                bar.advance(task)


def _run_ray(cfgs: list[TrainConfig], progress: bool = True, title: str = "") -> None:
    """One Ray task (1 CPU) per run, on the cluster at ``RAY_ADDRESS`` or a local one."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("backend='ray' needs Ray: pip install 'swarmguard[ray]'") from None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS") or None, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(_run_one)
    pending = [remote.remote(cfg) for cfg in cfgs]
    cols = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("runs (ray)"), TimeElapsedColumn())
    with Progress(*cols, disable=not progress) as bar:
        task = bar.add_task(title[:60], total=len(pending))
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            ray.get(done)  # re-raises a failed run's error here
            bar.advance(task, len(done))


# --- evaluation and collection --------------------------------------------------------------------
def evaluate_run(run: Path, cfg: TrainConfig, *, episodes: int = EVAL_EPISODES) -> dict[str, Any]:
    """Greedy evaluation of a finished run on the fixed episodes, cached in ``run/eval.json``:
    ``{"eval": {...}, "eval_mpe2": {...} | None}`` (``eval_mpe2``: cooperative navigation runs with
    another local reward, scored on mpe2's)."""
    import torch

    from agents.train import evaluate

    torch.set_num_threads(1)
    spec = {"episodes": episodes, "seed": EVAL_SEED, "version": 2}
    path = run / "eval.json"
    if path.is_file():
        try:
            data = json.loads(path.read_text())
            if data.get("spec") == spec:
                return data
        except ValueError:
            pass
    keep = ("reward", "reward_std", "collisions", "beta", "tpr", "fpr")
    mpe2 = cfg.scenario == "cooperative_navigation" and cfg.scenario_params.get("local_reward", "collisions") != "collisions"
    res = evaluate(run, episodes=episodes, seed=EVAL_SEED, n_envs=episodes, references=(),
                   also_score={"mpe2": {"local_reward": "collisions"}} if mpe2 else None)
    data: dict[str, Any] = {"spec": spec, "eval": {k: res[k] for k in keep},
                            "eval_mpe2": {"reward": res["reward_mpe2"]} if mpe2 else None}
    path.write_text(json.dumps(data, indent=1))
    return data


def _read_metrics(run: Path) -> list[dict[str, float]]:
    with open(run / "metrics.csv", newline="") as f:
        return [{k: float(v) if v not in ("", "nan") else float("nan") for k, v in r.items()} for r in csv.DictReader(f)]


def _smooth(y: list[float], frac: float = 0.05) -> list[float]:
    w = max(1, int(len(y) * frac))
    out, acc = [], 0.0
    for i, v in enumerate(y):
        acc += v
        if i >= w:
            acc -= y[i - w]
        out.append(acc / min(i + 1, w))
    return out


def _thin(xs: list[float], n: int = CURVE_POINTS) -> list[int]:
    if len(xs) <= n:
        return list(range(len(xs)))
    return sorted({round(i * (len(xs) - 1) / (n - 1)) for i in range(n)})


def _train_stats(rows: list[dict[str, float]], summary: dict) -> dict[str, Any]:
    r = [row["reward"] for row in rows]
    third = max(1, len(r) // 3)
    out = {"reward_mean": summary["reward_mean"], "reward_last10pct": summary["reward_last10pct"],
           "reward_mid_third": sum(r[third:2 * third]) / max(1, len(r[third:2 * third])),
           "reward_last_third": sum(r[-third:]) / third, "wall_s": summary["wall_s"], "episodes": summary["episodes"]}
    for key, name in (("consensus/beta", "beta"), ("detect/tpr", "tpr"), ("detect/fpr", "fpr")):
        vals = [row[key] for row in rows if key in row and row[key] == row[key]]
        out[name] = sum(vals) / len(vals) if vals else None
    return out


def collect(name: str, jobs: list[tuple[str, int, TrainConfig]], *, eval_episodes: int = EVAL_EPISODES,
            progress: bool = False) -> dict[str, Any]:
    """The experiment's results (module docstring; schema in :mod:`agents.report`) from its finished runs."""
    import subprocess

    exp = EXPERIMENTS[name]
    labels = {label for label, _, _ in jobs}
    settings = []
    for s in exp.settings:
        if s.label not in labels:
            continue
        runs = []
        curves = []
        episodes_axis: list[float] = []
        cfg0 = None
        for label, seed, cfg in jobs:
            if label != s.label:
                continue
            run = Path(cfg.out_dir) / str(cfg.run_name)
            if not (run / "summary.json").is_file():
                continue
            cfg0 = cfg0 or cfg
            rows = _read_metrics(run)
            summary = json.loads((run / "summary.json").read_text())
            ev = evaluate_run(run, cfg, episodes=eval_episodes)
            runs.append({"seed": seed, "run": run.name, "train": _train_stats(rows, summary),
                         "eval": ev["eval"], "eval_mpe2": ev["eval_mpe2"]})
            y = _smooth([row["reward"] for row in rows])
            idx = _thin(y)
            episodes_axis = [rows[i]["episode"] for i in idx] if not episodes_axis else episodes_axis
            curves.append([round(y[i], 3) for i in idx][:len(episodes_axis)])
        if cfg0 is None:
            continue
        n = min(len(c) for c in curves)
        settings.append({"label": s.label, "kind": s.kind, "group": s.group, "paper": s.paper, "clean_ref": s.clean_ref,
                         "undefended_ref": s.undefended_ref,
                         "config": {k: v for k, v in _result_fields(cfg0).items() if k != "seed"},
                         "runs": runs, "curve": {"episode": episodes_axis[:n], "seeds": [c[:n] for c in curves]}})
    cfgs = [cfg for _, _, cfg in jobs]
    try:
        here = Path(__file__).parent
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=here,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "agents", "sim"],
                               capture_output=True, text=True, cwd=here.parent, timeout=10).stdout.strip()
        commit += "+dirty" if commit and dirty else ""
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"experiment": name, "title": exp.title, "note": exp.note, "paper_figure": exp.paper_figure,
            "command": f"swarmguard experiment {name}", "code_commit": commit,
            "created": time.strftime("%Y-%m-%d %H:%M"),
            "eval": {"episodes": eval_episodes, "seed": EVAL_SEED,
                     "what": "greedy final policy, the run's own attack and defense, the same episode starts for every line"},
            "settings": settings, "references": reference_returns(cfgs, episodes=eval_episodes)}


# --- references -----------------------------------------------------------------------------------
REFERENCES = ("random", "hover", "nearest", "by_index", "hungarian")
"""Scripted reference policies of every results file: ``random`` (uniform actions), ``hover`` (the
no-op throughout), and for cooperative navigation the scripts of :class:`agents.policies.ScriptedNavigation`
(``nearest``, ``by_index``, ``hungarian``), all attack-free on the evaluation episodes."""


def _ref_key(cfg: TrainConfig) -> str:
    s = cfg.sensing()
    return f"N={cfg.agents}" + ("" if s is None else f", r={cfg.sensing_radius:g}" +
                                (f", p={cfg.sensing_dropout:g}" if cfg.sensing_dropout else ""))


def reference_returns(cfgs, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED) -> dict[str, dict[str, dict[str, float]]]:
    """Mean per-agent return (and, for designated-reward runs, on mpe2's reward) of each
    :data:`REFERENCES` policy, attack-free (mean fusion of noisy reports, the runs' sensing), on the
    evaluation episodes, for each team size and sensing among ``cfgs``:
    ``{"N=5": {"random": {"reward": -50.4, "reward_mpe2": -36.0}, ...}, "N=5, r=0.5": {...}}``."""
    import torch

    from agents.policies import HoverPolicy, RandomPolicy, ScriptedNavigation
    from agents.train import build_env

    torch.set_num_threads(1)
    out: dict[str, dict[str, dict[str, float]]] = {}
    liars = {}  # the experiment's number of liars at each key (its attacked lines'; the clean line has none)
    for run_cfg in cfgs:
        key = _ref_key(run_cfg)
        liars[key] = max(liars.get(key, 0), int(run_cfg.malicious or 0))
    for run_cfg in cfgs:
        key = _ref_key(run_cfg)
        if key in out:
            continue
        out[key] = {}
        variants = {"reward": run_cfg.scenario_params}
        if run_cfg.scenario == "cooperative_navigation" and run_cfg.scenario_params.get("local_reward", "collisions") != "collisions":
            variants["reward_mpe2"] = {**run_cfg.scenario_params, "local_reward": "collisions"}
        kinds = REFERENCES if run_cfg.scenario == "cooperative_navigation" else ("random", "hover")
        for col, sp in variants.items():
            fields = {**run_cfg.to_dict(), "attack": "none", "malicious": 0, "attack_params": {}, "algo": "maddpg",
                      "defense": "none", "defense_params": {}, "n_envs": episodes, "progress": False, "scenario_params": sp}
            env, team = build_env(TrainConfig.from_dict(fields), torch.Generator())
            for kind in kinds:
                if kind == "random":
                    pol = RandomPolicy(env.n_agents, generator=torch.Generator().manual_seed(seed)).act
                elif kind == "hover":
                    pol = HoverPolicy(env.n_agents).act
                else:
                    pol = ScriptedNavigation(kind, env.n_agents).act
                obs = env.reset(seed=seed)  # reseeds the env: every reference plays the same episodes
                ret = torch.zeros(env.n_envs, env.n_agents)
                own_view = anyone = peers_only = no_majority = 0.0
                p_nm = no_honest_majority(len(team), liars[key])
                for _ in range(env.max_cycles):
                    obs, r, done, info = env.step(pol(obs))
                    ret += r
                    if "sensed" in info and col == "reward":
                        lm = info["sensed"][:, team][:, :, env.n_agents:]  # (B, team, landmarks)
                        own_view += float(lm.float().mean()) / env.max_cycles
                        anyone += float(lm.any(1).float().mean()) / env.max_cycles
                        peers = lm.sum(1, keepdim=True) - lm.long()  # (B, team, landmarks): the other members who see it
                        only = ~lm & (peers > 0)
                        peers_only += float(only.float().mean()) / env.max_cycles
                        no_majority += float((only * p_nm[peers]).mean()) / env.max_cycles
                out[key].setdefault(kind, {})[col] = round(float(ret[:, team].mean()), 3)
                if own_view and kind in ("hover", "random"):
                    out[key].setdefault(f"coverage ({kind})", {}).update(
                        {"own view of a landmark": round(own_view, 3), "some member sees it": round(anyone, 3),
                         "only peers see it": round(peers_only, 3), "no honest majority": round(no_majority, 3),
                         "liars": liars[key]})
    return out


def no_honest_majority(n: int, k: int):
    """``p[m]``, m = 0 .. n - 1: the probability that of ``m`` reports an honest member of a team of ``n`` with ``k``
    liars (a uniformly random set, as ``sim.attacks.sample_malicious`` draws them) receives from its peers about an
    entity, at least half are lies -- where no median (geometric, coordinate-wise; any estimator with breakdown point
    1/2) can be trusted to outvote them. Hypergeometric: the ``m`` reporters are drawn from the ``n - 1`` peers, ``k``
    of whom lie. ``p[0] = 0`` (no report, nothing to be misled by)."""
    import torch

    p = torch.zeros(max(n, 1), dtype=torch.float64)
    for m in range(1, n):
        p[m] = sum(math.comb(k, l) * math.comb(n - 1 - k, m - l) for l in range((m + 1) // 2, min(k, m) + 1)) / math.comb(n - 1, m)
    return p


# --- studies without their own training: beta, synthetic detection -------------------------------
STUDIES = {
    "attacks_eval": "Attacks beyond the paper at deployment: the clean N=5 policies under each attack with each defense "
                    "(greedy, the fixed evaluation episodes, in-environment detection rates)",
    "beta": "The two beta estimates on the clean runs' policies with 0 .. N/2 liars (cooperative navigation N=5, "
            "predator-prey 3 v 1)",
    "detection": "Detection rates and consensus error of geomed_su_excl against sim.attacks (synthetic reports, "
                 "N=9, 3 liars, noise 0.01)",
}


def _meta(name: str, title: str, note: str, args: str = "") -> dict[str, Any]:
    import subprocess

    try:
        here = Path(__file__).parent
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=here,
                                timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"experiment": name, "title": title, "note": note, "command": f"swarmguard experiment {name}{' ' + args if args else ''}",
            "code_commit": commit, "created": time.strftime("%Y-%m-%d %H:%M")}


BETA_ATTACKS = {
    "cooperative_navigation": (("bias N(500,1000)", "bias", BIAS), ("colluding 0.3", "colluding", {"magnitude": 0.3})),
    "predator_prey": (("bias N(500,1000)", "bias", BIAS),),
}


BETA_SOURCES = (("cooperative_navigation", "ablation"), ("predator_prey", "fig4b"))
"""The beta study's scenarios and the experiment whose clean line provides each one's policies."""


def beta_study(*, quick: bool = False, seeds: int | None = None, out_dir: str | Path = "runs/experiments",
               episodes: int = EVAL_EPISODES, progress: bool = True, workers: int = 1,
               scenarios: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Both beta estimates with k = 0 .. floor(N/2) liars, on the policies of the clean lines of
    ``ablation`` (cooperative navigation, N=5) and ``fig4b`` (predator-prey), one run per seed.
    ``scenarios``: only these of :data:`BETA_SOURCES` (default both; the results say which ran).

    Per clean run and liar count, ``episodes`` fresh episodes (seed :data:`EVAL_SEED`, actions sampled
    from the policy as in training): the flag beta of ``geomed_su`` (mean over steps) with its TPR/FPR,
    and the pooled reward beta calibrated from that run (mean over steps and at the last step), once
    under plain mean fusion (the calibration's conditions) and once under ``geomed_su`` (what the
    resilient learner's estimator sees). Also the per-step cost of each estimate at B = 32."""
    import statistics
    import timeit

    import torch

    from agents.calibration import calibrate_reward_beta
    from agents.checkpoint import load_policy
    from agents.consensus import FlagBetaEstimator, PaperBetaEstimator, geometric_median, make_defense
    from agents.train import DefenseProbe, build_attack, build_env, penalties

    torch.set_num_threads(1)
    sources = [(sc, e) for sc, e in BETA_SOURCES if scenarios is None or sc in scenarios]
    if not sources:
        raise ValueError(f"beta: scenarios {list(scenarios or ())} match none of {[sc for sc, _ in BETA_SOURCES]}")
    rows = []
    for scenario, exp_name in sources:
        _, jobs = plan(exp_name, quick=quick, seeds=seeds, out_dir=out_dir, only=("clean (MADDPG",))
        todo = [cfg for _, _, cfg in jobs if not _reusable(cfg)]
        if todo:
            _run_local(todo, workers, progress, f"beta: {exp_name} clean runs")
        for label, attack, params in BETA_ATTACKS[scenario]:
            acc: dict[int, dict[str, list[float]]] = {}
            for _, seed, clean in jobs:
                run = Path(clean.out_dir) / str(clean.run_name)
                K = clean.agents // 2
                cal_cfg = TrainConfig.from_dict({**clean.to_dict(), "attack": attack, "attack_params": params, "malicious": 1})
                cal = calibrate_reward_beta(run, cal_cfg, episodes=128 if not quick else 16)
                policy = load_policy(run / "checkpoints" / "policy.pt")
                for k in range(K + 1):
                    fields = {**clean.to_dict(), "attack": attack if k else "none", "attack_params": params if k else {},
                              "malicious": k, "n_envs": episodes}
                    cfg = TrainConfig.from_dict(fields)
                    out = acc.setdefault(k, {key: [] for key in ("flags", "tpr", "fpr", "reward_mean_fusion",
                                                                 "reward_mean_fusion_last", "reward_defended")})
                    for fusion_name in ("mean", "geomed_su"):
                        fus = make_defense("geomed_su", beta="flags", sensor_noise=cfg.sensor_noise) \
                            if fusion_name == "geomed_su" else None
                        env, team = build_env(cfg, torch.Generator().manual_seed(EVAL_SEED), fusion=fus,
                                              attack=build_attack(cfg, cfg.agents))
                        est = PaperBetaEstimator(episodes, cfg.agents, cal, pool=True)
                        probe = DefenseProbe(fus, team)
                        g = torch.Generator().manual_seed(EVAL_SEED + 1)
                        obs = env.reset(seed=EVAL_SEED)
                        rb = []
                        for _ in range(env.max_cycles):
                            obs, r, _, info = env.step(policy.act(obs, generator=g))
                            est.update(r[:, team], penalties(info, r)[:, team])
                            rb.append(float(est.beta().mean()))
                            probe.step()
                        logs = probe.end_episode(info["malicious"])
                        if fusion_name == "mean":
                            out["reward_mean_fusion"].append(sum(rb) / len(rb))
                            out["reward_mean_fusion_last"].append(rb[-1])
                        else:
                            out["reward_defended"].append(sum(rb) / len(rb))
                            out["flags"].append(logs["consensus/beta"])
                            out["tpr"].append(logs["detect/tpr"])
                            out["fpr"].append(logs["detect/fpr"])
            for k, vals in sorted(acc.items()):
                rows.append({"scenario": scenario, "attack": label, "liars": k, **vals})
    # cost per step at the training batch size
    g = torch.Generator().manual_seed(0)
    B, R, E = 32, 5, 10
    rep = torch.randn(B, R, E, 2, generator=g)
    valid = torch.ones(B, R, E, dtype=torch.bool)
    med = geometric_median(rep.transpose(1, 2))
    flags = FlagBetaEstimator(sensor_noise=0.05)
    rew = PaperBetaEstimator(B, R, _cost_calibration(), pool=True)
    rr, pp = torch.randn(B, R, generator=g), torch.zeros(B, R)

    def t(fn):
        return statistics.median(timeit.repeat(fn, number=20, repeat=7)) / 20 * 1000

    cost = {"geometric median of the reports (the consensus itself)": t(lambda: geometric_median(rep.transpose(1, 2))),
            "flag beta: residual scoring + suspects": t(lambda: flags.observe(rep, med, valid)),
            "reward beta: update + pooled beta": t(lambda: (rew.update(rr, pp), rew.beta()))}
    which = {"cooperative_navigation": "the ablation (cooperative navigation, N=5, noise 0.05, designated reward)",
             "predator_prey": "fig4b (predator-prey, 3 predators)"}
    meta = _meta("beta", "The two β estimates: near 0 without liars, tracking the liars under attack",
                 f"Policies: the final policies of the clean lines ({len(jobs)} seeds) of "
                 + " and of ".join(which[sc] for sc, _ in sources) + ". The reward β is "
                 "calibrated from each clean run (128 episodes of seed 20000 per liar count, the same attack, mean "
                 "fusion) and measured on 256 other episodes (seed 12345), pooled over them.",
                 " ".join(f"--only {sc}" for sc in scenarios) if scenarios else "")
    return {"kind": "beta", **meta, "rows": rows, "cost_ms": cost,
            "eval": {"episodes": episodes, "seed": EVAL_SEED}}


def _cost_calibration():
    from agents.consensus import BetaCalibration

    return BetaCalibration(rho=[[-1.0] * 25, [-2.0] * 25, [-3.0] * 25])


DETECTION_ATTACKS = (
    ("BiasAttack() N(500, 1000)", "bias", {}),
    ("ReplacementAttack() U(−1, 1)", "replacement", {}),
    ("CollusionAttack(magnitude=1.0)", "colluding", {"magnitude": 1.0}),
    ("CollusionAttack(magnitude=0.2)", "colluding", {"magnitude": 0.2}),
    ("StealthyAttack() (ALIE z_max)", "stealthy", {}),
    ("StealthyAttack(z=3.0)", "stealthy", {"z": 3.0}),
    ("OnOffAttack(BiasAttack, 3 on / 5 off)", "on_off", {"inner": {"model": "bias"}, "on_steps": 3, "off_steps": 5}),
    ("SelfPositionLie(offset=(0.5, 0.5))", "self_position", {"offset": (0.5, 0.5)}),
    ("SelfPositionLie(offset=(0.05, 0))", "self_position", {"offset": (0.05, 0.0)}),
    ("no attack", None, {}),
)


def detection_study() -> dict[str, Any]:
    """:func:`agents.consensus.detection.detection_rates` for every attack of :data:`DETECTION_ATTACKS`
    (64 envs, 9 reporters, 18 entities, 25 steps, noise 0.01, 30 % liars), the consensus error of
    ``geomed_su_excl`` as it is, with the old state-update weights (``beta_from_exclusions=True``)
    and without the state update."""
    import torch

    from agents.consensus.detection import detection_rates
    from sim.attacks import attack_from_dict

    torch.set_num_threads(1)
    rows = []
    for label, model, params in DETECTION_ATTACKS:
        att = attack_from_dict({"model": model or "bias", **params, "fraction": 0.3}).model
        frac = 0.3 if model else 0.0
        res = {}
        for key, kw in (("now", {}), ("old", {"beta_from_exclusions": True}), ("no_su", {"state_update": False})):
            res[key] = detection_rates(att, fraction=frac, generator=torch.Generator().manual_seed(0), **kw)
        r = res["now"]
        rows.append({"attack": label, "tpr": r["tpr"] if model else float("nan"), "fpr": r["fpr"], "fpr_any": r["fpr_any"],
                     "steps_to_detect": r["steps_to_detect"], "err_mean": r["err_mean"], "err_defense": r["err_defense"],
                     "err_defense_old": res["old"]["err_defense"], "err_no_su": res["no_su"]["err_defense"]})
    meta = _meta("detection", "Detection rates (synthetic reports)",
                 "N = 9 reporters, 30 % liars (3), E = 18 entities moving, sensor noise σ = 0.01, 25 steps, 64 envs "
                 "(192 liars, 384 honest reporters); liars and corruption from sim.attacks; errors over the last "
                 "half of the steps, honest members' estimates.")
    return {"kind": "detection", **meta, "rows": rows}


ATTACKS_EVAL = {**{k: v for k, v in ATTACKS.items()},
                "bias": ("bias N(500,1000) (the training attack of the ablation)", {"attack": "bias", "attack_params": BIAS}),
                "replacement60": ("replacement N(500,1000), 60 % liars",
                                  {"attack": "replacement", "attack_params": REPLACEMENT_NORMAL, "malicious": 3})}
ATTACKS_EVAL_DEFENSES = (("mean", "mean (undefended)", {}), ("own", "own perception only", {}),
                         ("geomed_su", "geometric median + state update, flag β", {"beta": "flags"}),
                         ("geomed_su_excl", "residual exclusion", {}))


def attacks_eval_study(*, quick: bool = False, seeds: int | None = None, out_dir: str | Path = "runs/experiments",
                       episodes: int = EVAL_EPISODES, progress: bool = True, workers: int = 1) -> dict[str, Any]:
    """The clean lines' final policies of ``ablation`` (one per seed) under every attack of
    :data:`ATTACKS_EVAL` (2 liars unless stated) with every defense of :data:`ATTACKS_EVAL_DEFENSES`:
    greedy reward, mean beta and the per-reporter TPR / FPR on the fixed evaluation episodes. The
    policies never saw a liar; the defense alone stands between them and the attack."""
    import torch

    from agents.train import evaluate

    torch.set_num_threads(1)
    _, jobs = plan("ablation", quick=quick, seeds=seeds, out_dir=out_dir, only=("clean (MADDPG",))
    todo = [cfg for _, _, cfg in jobs if not _reusable(cfg)]
    if todo:
        _run_local(todo, workers, progress, "attacks_eval: ablation clean runs")
    rows = []
    for key, (label, att) in ATTACKS_EVAL.items():
        for dname, dlabel, dparams in ATTACKS_EVAL_DEFENSES:
            vals: dict[str, list[float]] = {"reward": [], "reward_mpe2": [], "beta": [], "tpr": [], "fpr": []}
            for _, seed, clean in jobs:
                run = Path(clean.out_dir) / str(clean.run_name)
                over = {"malicious": 2, **att, "defense": dname, "defense_params": dparams}
                res = evaluate(run, episodes=episodes, seed=EVAL_SEED, n_envs=episodes, references=(), overrides=over,
                               also_score={"mpe2": {"local_reward": "collisions"}})
                for k in ("reward", "reward_mpe2", "beta", "tpr", "fpr"):
                    vals[k].append(res[k])
            rows.append({"attack": label, "key": key, "liars": att.get("malicious", 2), "defense": dlabel,
                         "seeds": [seed for _, seed, _ in jobs], **vals})
    clean_vals = []
    for _, seed, clean in jobs:
        clean_vals.append(evaluate_run(Path(clean.out_dir) / str(clean.run_name), clean, episodes=episodes)["eval"]["reward"])
    meta = _meta("attacks_eval", "Attacks beyond the paper at deployment (clean-trained policies, N=5)",
                 "The 5 clean policies of the ablation (trained without liars) evaluated greedily on the 256 fixed "
                 "episodes with 2 of 5 liars (3 for the 60 % replacement) and each defense; noise 0.05, full sensing. "
                 "TPR / FPR: fraction of liars / honest reporters the defense suspects at each episode's last step "
                 "(defenses that name suspects).")
    return {"kind": "attacks_eval", **meta, "rows": rows, "clean": clean_vals,
            "eval": {"episodes": episodes, "seed": EVAL_SEED}}


def run_study(name: str, *, quick: bool = False, seeds: int | None = None, out_dir: str | Path = "runs/experiments",
              results_dir: str | Path | None = None, progress: bool = True, workers: int | None = None,
              only: tuple[str, ...] | None = None) -> Path:
    """Run a study of :data:`STUDIES` and write its results (as :func:`run_experiment`). ``only``: for
    ``beta``, the scenarios to study (``cooperative_navigation`` / ``predator_prey``); the others take none."""
    if only and name != "beta":
        raise ValueError(f"--only selects the beta study's scenarios; {name} takes none")
    n = 32 if quick else EVAL_EPISODES
    if name == "beta":
        res = beta_study(quick=quick, seeds=seeds, out_dir=out_dir, progress=progress, workers=workers or 1, episodes=n,
                         scenarios=only)
    elif name == "attacks_eval":
        res = attacks_eval_study(quick=quick, seeds=seeds, out_dir=out_dir, progress=progress, workers=workers or 1,
                                 episodes=n)
    else:
        res = detection_study()
    folder = Path(out_dir) / (name + ("-quick" if quick else ""))
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps(res, indent=1))
    if results_dir is not None:
        Path(results_dir).mkdir(parents=True, exist_ok=True)
        (Path(results_dir) / f"{name}.json").write_text(json.dumps(res, indent=1))
    from agents.report import render_experiment

    render_experiment(res, folder / "table.md")
    return folder


def list_experiments() -> list[tuple[str, str, int]]:
    """(name, title, number of settings) of every experiment and study (0 settings)."""
    return [(e.name, e.title, len(e.settings)) for e in EXPERIMENTS.values()] + [(k, v, 0) for k, v in STUDIES.items()]


__all__ = ["ABLATION", "EVAL_EPISODES", "EXPERIMENTS", "GRID_ORDER", "REFERENCES", "ROWS", "STUDIES", "Experiment",
           "Setting", "attacks_eval_study", "beta_study", "collect", "detection_study", "evaluate_run", "list_experiments", "plan",
           "reference_returns", "run_experiment", "run_name", "run_study"]
