"""The paper's experiments (Figs 4a, 4b, 5, 6, 7) as named grids of training runs.

``run_experiment(name, quick=False, seeds=None, workers=None, backend="local")``
trains every (setting, seed) of the experiment — in parallel processes on this
machine by default, or as Ray tasks with ``backend="ray"`` (optional extra
``swarmguard[ray]``; ``RAY_ADDRESS`` selects a cluster) — then writes into
``<out_dir>/<name>[-quick]/``:

- ``runs/``        one run folder per (setting, seed) (see :mod:`agents.train`);
- ``curves.png``   learning curves, mean ± std over seeds, one line per setting;
- ``table.md``     our numbers beside the paper's;
- ``results.json`` the same numbers, machine-readable.

Reward figures are the team's mean per-agent episode return (mpe2 reward
conventions, see ``docs/learning.md``); "mean" is the average over all training
episodes (what the paper quotes), "final" the average over the last 10 %.

Sizes: the full size is the paper's (5000 episodes, 3 seeds); ``quick`` trains
few episodes with 2 seeds so the whole grid runs in CI (its numbers are a
smoke test, not results).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.train import TrainConfig

BIAS = {"mu": 500.0, "sigma": 1000.0}
SENSOR_NOISE = 0.05
"""Perception noise std (world units, 2.5 % of the arena's width) in every figure: each agent
perceives every entity with N(0, 0.05^2) noise per coordinate and reports what it perceives.
Without noise the geometric median of the honest reports *is* the truth and the defense's
job is trivial; with it, the state update's blend of own perception and consensus matters."""


@dataclass(frozen=True)
class Setting:
    """One line of a figure: a label, the TrainConfig fields that define it, the paper's number."""

    label: str
    overrides: dict
    paper: float | None = None
    """The paper's average reward for this line (None where the paper gives none)."""
    clean_ref: str | None = None
    """Label of the attack-free setting this defended line is compared with (the 10 % target)."""


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    base: dict
    settings: tuple[Setting, ...]
    episodes: int = 5000
    quick_episodes: int = 128
    note: str = ""
    quick_overrides: dict = field(default_factory=dict)


def _grid_fig5() -> tuple[Setting, ...]:
    paper_res = {3: -6, 5: -21, 7: -33, 9: -64}
    paper_base = {3: -41, 5: -62, 7: -93, 9: -122}
    out = []
    for n in (3, 5, 7, 9):
        k = max(1, round(0.4 * n))
        att = {"agents": n, "attack": "bias", "attack_params": BIAS, "malicious": k}
        out.append(Setting(f"N={n} clean", {"agents": n, "algo": "maddpg"}))
        out.append(Setting(f"N={n} MADDPG, {k} liars", {**att, "algo": "maddpg"}, paper_base[n]))
        out.append(Setting(f"N={n} resilient, {k} liars", {**att, "algo": "resilient"}, paper_res[n], f"N={n} clean"))
    return tuple(out)


FIG6_LEVELS = ((0.0, 1.0), (10.0, 10.0), (100.0, 100.0), (500.0, 1000.0))


def _grid_fig6() -> tuple[Setting, ...]:
    paper_base = (-81, -93, -102, -159)
    out = [Setting("clean", {"algo": "maddpg"}, -15)]
    for (mu, sigma), pb in zip(FIG6_LEVELS, paper_base):
        att = {"attack": "bias", "attack_params": {"mu": mu, "sigma": sigma}, "malicious": 2}
        out.append(Setting(f"MADDPG, bias N({mu:g},{sigma:g})", {**att, "algo": "maddpg"}, pb))
        out.append(Setting(f"resilient, bias N({mu:g},{sigma:g})", {**att, "algo": "resilient"}, -15, "clean"))
    return tuple(out)


REPLACEMENT_NORMAL = {"distribution": "normal", **BIAS}
"""Fig 7's replacement: the paper's caption gives N(500, 1000) for the corrupted data, so
liars report positions drawn from it in place of the truth (``ReplacementAttack``)."""


def _grid_fig7(params: dict | None) -> tuple[Setting, ...]:
    """Fig 7's grid; ``params`` = the replacement's attack_params (None: sim's default, no paper numbers)."""
    paper_base = {1: -72, 2: -85, 3: -59}
    paper = params is not None
    out = [Setting("clean", {"algo": "maddpg"}, -17 if paper else None)]
    for k in (1, 2, 3):
        att = {"attack": "replacement", "malicious": k, **({"attack_params": params} if params else {})}
        pct = 20 * k
        out.append(Setting(f"MADDPG, {pct}% liars", {**att, "algo": "maddpg"}, paper_base[k] if paper else None))
        out.append(Setting(f"resilient, {pct}% liars", {**att, "algo": "resilient"}, -17 if paper and k < 3 else None,
                           "clean" if k < 3 else None))
    return tuple(out)


def _grid_fig4(paper: dict[str, float | None], liars: int) -> tuple[Setting, ...]:
    att = {"attack": "bias", "attack_params": BIAS, "malicious": liars}
    return (
        Setting("A2C under attack", {**att, "algo": "a2c"}, paper["a2c"]),
        Setting("DDPG under attack", {**att, "algo": "ddpg"}, paper["ddpg"]),
        Setting("MADDPG under attack", {**att, "algo": "maddpg"}, paper["maddpg"]),
        Setting("resilient under attack", {**att, "algo": "resilient"}, paper["resilient"], "no attack (MADDPG)"),
        Setting("no attack (MADDPG)", {"algo": "maddpg"}, None),
    )


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment("fig4a", "Fig 4a: cooperative navigation, N=9, 3 liars, bias N(500,1000)",
                   {"scenario": "cooperative_navigation", "agents": 9, "sensor_noise": SENSOR_NOISE},
                   _grid_fig4({"a2c": -74, "ddpg": -100, "maddpg": -121, "resilient": -48}, 3)),
        Experiment("fig4b", "Fig 4b: predator-prey, 3 predators, 1 prey, 1 liar, bias N(500,1000)",
                   {"scenario": "predator_prey", "agents": 3, "sensor_noise": SENSOR_NOISE},
                   _grid_fig4({"a2c": -2, "ddpg": 1, "maddpg": 3, "resilient": 11}, 1),
                   note="Reward = the predators' mean per-agent return; the prey learns with the same algorithm."),
        Experiment("fig5", "Fig 5: cooperative navigation, N = 3, 5, 7, 9, 40 % liars, bias N(500,1000)",
                   {"scenario": "cooperative_navigation", "sensor_noise": SENSOR_NOISE}, _grid_fig5(),
                   note="40 % of N rounded: 1, 2, 3, 4 liars. Baseline = MADDPG."),
        Experiment("fig6", "Fig 6: cooperative navigation, N=5, 2 liars, bias from N(0,1) to N(500,1000)",
                   {"scenario": "cooperative_navigation", "agents": 5, "sensor_noise": SENSOR_NOISE}, _grid_fig6(),
                   note="The paper names only the end points; the middle levels N(10,10), N(100,100) are ours. "
                        "Paper numbers for the baseline are listed in order of increasing bias."),
        Experiment("fig7", "Fig 7: cooperative navigation, N=5, replacement attack N(500,1000), 20/40/60 % liars",
                   {"scenario": "cooperative_navigation", "agents": 5, "sensor_noise": SENSOR_NOISE},
                   _grid_fig7(REPLACEMENT_NORMAL),
                   note="Replacement as the paper's caption gives it: liars report positions drawn from N(500, 1000) "
                        "per coordinate instead of the truth. At 60 % the liars are a majority: no median-based "
                        "defense is expected to hold."),
        Experiment("fig7_in_arena", "Not in the paper: Fig 7's grid with in-arena replacement U(-1,1)^2",
                   {"scenario": "cooperative_navigation", "agents": 5, "sensor_noise": SENSOR_NOISE},
                   _grid_fig7(None),
                   note="Stealthier replacement (sim's ReplacementAttack default): fakes drawn uniformly inside the "
                        "arena, [-1, 1]^2, so no range check can reject them. No paper numbers."),
    )
}


# --- running ------------------------------------------------------------------------------------
def plan(name: str, *, quick: bool = False, seeds: int | None = None, episodes: int | None = None,
         out_dir: str | Path = "runs/experiments", extra: dict | None = None,
         only: tuple[str, ...] | None = None) -> tuple[Path, list[tuple[str, int, TrainConfig]]]:
    """The experiment's folder and its ``(label, seed, TrainConfig)`` jobs (validated before anything runs).

    ``only``: keep the settings whose label contains one of these substrings (the
    table still lists the others, as "not run")."""
    try:
        exp = EXPERIMENTS[name]
    except KeyError:
        raise ValueError(f"unknown experiment {name!r}; choose one of {sorted(EXPERIMENTS)}") from None
    n_seeds = seeds if seeds is not None else (2 if quick else 3)
    if n_seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {n_seeds}")
    n_ep = episodes if episodes is not None else (exp.quick_episodes if quick else exp.episodes)
    folder = Path(out_dir) / (name + ("-quick" if quick else ""))
    jobs = []
    settings = [s for s in exp.settings if not only or any(o in s.label for o in only)]
    if not settings:
        raise ValueError(f"only={list(only or ())} matches no setting of {name}; labels: {[s.label for s in exp.settings]}")
    for s in settings:
        for seed in range(n_seeds):
            fields = {**exp.base, **s.overrides, **(exp.quick_overrides if quick else {}), **(extra or {})}
            fields.update(episodes=n_ep, seed=seed, progress=False, out_dir=str(folder / "runs"),
                          run_name=f"{_slug(s.label)}__s{seed}", checkpoint_every=0)
            jobs.append((s.label, seed, TrainConfig.from_dict(fields)))
    return folder, jobs


def _slug(label: str) -> str:
    keep = "".join(c if c.isalnum() else "_" for c in label)
    while "__" in keep:
        keep = keep.replace("__", "_")
    return keep.strip("_")


def _run_one(cfg: TrainConfig) -> str:
    import torch

    torch.set_num_threads(1)
    from agents.train import train

    return str(train(cfg))


def run_experiment(name: str, *, quick: bool = False, seeds: int | None = None, workers: int | None = None,
                   backend: str = "local", episodes: int | None = None, out_dir: str | Path = "runs/experiments",
                   extra: dict | None = None, progress: bool = True, skip_existing: bool = True,
                   only: tuple[str, ...] | None = None) -> Path:
    """Train the experiment's grid and write its curves, table and results; returns its folder.

    ``backend``: "local" (a ``multiprocessing`` pool of ``workers`` processes,
    default the CPU count) or "ray".  Runs whose ``summary.json`` already exists
    are reused when ``skip_existing``.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    folder, jobs = plan(name, quick=quick, seeds=seeds, episodes=episodes, out_dir=out_dir, extra=extra, only=only)
    folder.mkdir(parents=True, exist_ok=True)
    todo = [cfg for _, _, cfg in jobs if not (skip_existing and _reusable(cfg))]
    if todo:
        try:
            if backend == "ray":
                _run_ray(todo, progress, EXPERIMENTS[name].title)
            else:
                _run_local(todo, workers or os.cpu_count() or 1, progress, EXPERIMENTS[name].title)
        except KeyboardInterrupt:  # Ctrl-C / SIGTERM: finished runs stay (reused next time), no report from a partial grid
            from sim.interrupt import Interrupted

            done = sum(1 for _, _, cfg in jobs if _finished(cfg))
            raise Interrupted(kept=[f"{folder}: {done} of {len(jobs)} runs finished (the same command trains the rest)"],
                              result=folder) from None
    return report(name, folder, jobs)


def _finished(cfg: TrainConfig) -> bool:
    """A run folder with a summary not marked interrupted (read only; :func:`_reusable` also checks the config)."""
    try:
        return not json.loads((Path(cfg.out_dir) / str(cfg.run_name) / "summary.json").read_text()).get("interrupted")
    except (OSError, ValueError, AttributeError):
        return False


#: TrainConfig fields that do not change what a run computes
_NOT_RESULT_FIELDS = ("progress", "out_dir", "run_name", "tensorboard", "checkpoint_every", "log_every")


def _reusable(cfg: TrainConfig) -> bool:
    """Whether the run folder of ``cfg`` already holds a finished run *of this config*.

    A finished folder written by a different config (older code defaults, another
    setting under the same label) is not reused: it is renamed to
    ``<name>.stale-<time>`` (never deleted) and the run is trained again."""
    run = Path(cfg.out_dir) / str(cfg.run_name)
    if not (run / "summary.json").exists():
        return False
    try:
        if json.loads((run / "summary.json").read_text()).get("interrupted"):
            return False  # stopped by Ctrl-C / SIGTERM: trained again (over it)
    except (OSError, ValueError, AttributeError):
        return False
    want = {k: v for k, v in json.loads(json.dumps(cfg.to_dict(), default=str)).items() if k not in _NOT_RESULT_FIELDS}
    try:
        have = json.loads((run / "config.json").read_text())["train"]
        # through TrainConfig: fields an older config.json lacks take their defaults
        have = json.loads(json.dumps(TrainConfig.from_dict(have).to_dict(), default=str))
        have = {k: v for k, v in have.items() if k not in _NOT_RESULT_FIELDS}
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


# --- reporting ----------------------------------------------------------------------------------
def _read_metrics(run: Path) -> tuple[list[float], list[float]]:
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return [float(r["episode"]) for r in rows], [float(r["reward"]) for r in rows]


def _mean_std(xs: list[float]) -> tuple[float, float]:
    m = sum(xs) / len(xs)
    s = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return m, s


def report(name: str, folder: Path, jobs: list[tuple[str, int, TrainConfig]]) -> Path:
    """Aggregate the finished runs of ``jobs`` into curves.png, table.md and results.json."""
    exp = EXPERIMENTS[name]
    by_label: dict[str, list[Path]] = {}
    for label, _, cfg in jobs:
        run = Path(cfg.out_dir) / cfg.run_name
        if (run / "summary.json").exists():
            by_label.setdefault(label, []).append(run)
    results: dict[str, Any] = {}
    curves: dict[str, tuple[list[float], list[float], list[float]]] = {}
    for s in exp.settings:
        runs = by_label.get(s.label, [])
        if not runs:
            continue
        sums = [json.loads((r / "summary.json").read_text()) for r in runs]
        m, sd = _mean_std([x["reward_mean"] for x in sums])
        fm, fsd = _mean_std([x["reward_last10pct"] for x in sums])
        results[s.label] = {"reward_mean": m, "reward_mean_std": sd, "reward_final": fm, "reward_final_std": fsd,
                            "seeds": len(runs), "episodes": sums[0]["episodes"], "paper": s.paper,
                            "wall_s_per_run": _mean_std([x["wall_s"] for x in sums])[0]}
        series = [_read_metrics(r) for r in runs]
        n = min(len(y) for _, y in series)
        x = series[0][0][:n]
        ys = [_smooth(y[:n]) for _, y in series]
        mean = [sum(col) / len(col) for col in zip(*ys)]
        std = [_mean_std(list(col))[1] for col in zip(*ys)]
        curves[s.label] = (x, mean, std)
    for s in exp.settings:
        if s.clean_ref and s.label in results and s.clean_ref in results:
            ref = results[s.clean_ref]
            for key in ("reward_mean", "reward_final"):
                gap = (results[s.label][key] - ref[key]) / abs(ref[key]) if ref[key] else float("nan")
                results[s.label][f"gap_vs_clean_{key.split('_')[1]}"] = gap
    ref = reference_returns([cfg for _, _, cfg in jobs])
    (folder / "results.json").write_text(json.dumps({"experiment": name, "title": exp.title, "results": results,
                                                     "random_policy": ref["random"], "hover_policy": ref["hover"]},
                                                    indent=2))
    changed = sorted({json.dumps(cfg.scenario_params, sort_keys=True) for _, _, cfg in jobs}
                     - {json.dumps(exp.base.get("scenario_params", {}), sort_keys=True)})
    note = f"Run with scenario_params {', '.join(changed)} (not the experiment's default)." if changed else ""
    _plot(folder / "curves.png", exp.title + (" [" + ", ".join(changed) + "]" if changed else ""), curves, ref)
    (folder / "table.md").write_text(_table(exp, results, ref, note))
    return folder


REFERENCES = ("random", "hover")
"""Scripted reference policies every table and plot shows: ``random`` = uniform random actions,
``hover`` = always the no-op action (agents move only where contacts push them apart; in
predator-prey the prey hovers too). A learner that ends near ``hover`` has learned little
more than to stop wandering."""


def reference_returns(cfgs, episodes: int = 256, seed: int = 0) -> dict[str, dict[str, float]]:
    """Mean per-agent return of each :data:`REFERENCES` policy, attack-free, for each team size among
    the runs ``cfgs`` (TrainConfigs, e.g. an experiment's jobs; their scenario and scenario_params
    are kept): ``{"random": {"N=5": -34.8, ...}, "hover": {...}}``."""
    import torch

    from agents.policies import RandomPolicy
    from agents.train import build_env

    out: dict[str, dict[str, float]] = {k: {} for k in REFERENCES}
    for run_cfg in cfgs:
        key = f"N={run_cfg.agents}"
        if key in out["random"]:
            continue
        fields = {**run_cfg.to_dict(), "attack": "none", "malicious": 0, "attack_params": {}, "algo": "maddpg",
                  "defense": "none", "defense_params": {}, "n_envs": episodes, "progress": False}
        env, team = build_env(TrainConfig.from_dict(fields), torch.Generator())
        hover = torch.zeros(env.n_envs, env.n_agents, dtype=torch.int64)
        policies = {"random": RandomPolicy(env.n_agents, generator=torch.Generator().manual_seed(seed)).act,
                    "hover": lambda obs: hover}
        for kind in REFERENCES:
            obs = env.reset(seed=seed)  # reseeds the env: every reference plays the same episodes
            ret = torch.zeros(env.n_envs, env.n_agents)
            for _ in range(env.max_cycles):
                obs, r, done, _ = env.step(policies[kind](obs))
                ret += r
            out[kind][key] = float(ret[:, team].mean())
    return out


def _smooth(y: list[float], frac: float = 0.05) -> list[float]:
    w = max(1, int(len(y) * frac))
    out, acc = [], 0.0
    for i, v in enumerate(y):
        acc += v
        if i >= w:
            acc -= y[i - w]
        out.append(acc / min(i + 1, w))
    return out


def _plot(path: Path, title: str, curves: dict, ref: dict[str, dict[str, float]] | None = None) -> None:
    """Mean ± std curves; a grid over team sizes (labels "N=k ...") gets one panel per N,
    with the same colour for the same line kind in every panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = ref or {}
    groups: dict[str, dict] = {}
    for label, c in curves.items():
        head, _, rest = label.partition(" ")
        key = head if head.startswith("N=") and rest else ""
        groups.setdefault(key, {})[rest if key else label] = c
    panels = list(groups.items()) if len(groups) > 1 else [("", curves)]
    colour: dict[str, Any] = {}  # one colour per line kind, in order of first appearance
    style: dict[str, dict[str, Any]] = {}  # ... and its own dash + marker, so lines on top of each other stay visible
    dashes = ["-", "--", "-.", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 1)), (0, (8, 2))]
    marks = ["o", "s", "^", "D", "v", "P", "X", "*"]
    for _, group in panels:
        for kind in group:
            if kind not in colour:
                i = len(colour)
                colour[kind] = plt.get_cmap("tab10")(i % 10)
                top = "resilient" in kind.lower()  # the paper's method is drawn over the others
                style[kind] = {"ls": dashes[i % len(dashes)], "marker": marks[i % len(marks)], "markersize": 3.5,
                               "lw": 2.0 if top else 1.3, "zorder": 4 if top else 2}
    cols = min(2, len(panels))
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(7.5 if cols == 1 else 10, 4.2 if rows == 1 else 3.2 * rows), dpi=110,
                             squeeze=False, sharex=True)
    for ax, (key, group) in zip(axes.flat, panels):
        for label, (x, m, sd) in group.items():
            st = style.get(label, {})
            ax.plot(x, m, label=label, color=colour.get(label), markevery=max(1, len(x) // 8), **st)
            ax.fill_between(x, [a - b for a, b in zip(m, sd)], [a + b for a, b in zip(m, sd)], alpha=0.15, color=colour.get(label))
        for kind, per_n in ref.items():
            shown = False
            for k, v in per_n.items():
                if key and k != key:
                    continue
                ax.axhline(v, color="black" if kind == "random" else "grey", ls="--" if kind == "random" else ":", lw=0.9,
                           label="_nolegend_" if shown else f"{kind} policy", zorder=1)
                shown = True
                ax.annotate(f"{kind} policy {k}", (0, v), fontsize=6, color="grey", va="bottom")
        ax.set_title(key or title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2 if len(group) + len(ref) > 5 else 1)
        ax.set_ylabel("mean episode reward (per agent)", fontsize=8)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("training episode")
    if len(panels) > 1:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _fmt(m: float, s: float) -> str:
    return f"{m:.1f} ± {s:.1f}"


def _table(exp: Experiment, results: dict, ref: dict[str, dict[str, float]] | None = None, note: str = "") -> str:
    lines = [f"### {exp.title}", ""]
    for text in (exp.note, note):
        if text:
            lines += [text, ""]
    lines += ["| setting | seeds | episodes | ours: mean over training | ours: last 10 % | paper (mean over training) | gap vs clean (mean / last 10 %) |",
              "|---|---|---|---|---|---|---|"]
    for s in exp.settings:
        r = results.get(s.label)
        if r is None:
            lines.append(f"| {s.label} | 0 | – | not run | not run | {s.paper if s.paper is not None else '–'} | – |")
            continue
        gap = "–"
        if "gap_vs_clean_mean" in r:
            gap = f"{100 * r['gap_vs_clean_mean']:+.1f} % / {100 * r['gap_vs_clean_final']:+.1f} %"
        lines.append(f"| {s.label} | {r['seeds']} | {r['episodes']} | {_fmt(r['reward_mean'], r['reward_mean_std'])} | "
                     f"{_fmt(r['reward_final'], r['reward_final_std'])} | {s.paper if s.paper is not None else '–'} | {gap} |")
    names = {"random": "random policy", "hover": "hover policy (no-op)"}
    for kind, per_n in (ref or {}).items():
        for k, v in per_n.items():
            lines.append(f"| {names.get(kind, kind)}, {k}, no attack (reference) | – | – | {v:.1f} | {v:.1f} | – | – |")
    conv = "the rewards of the scenario_params above" if note else "mpe2 conventions"
    lines += ["", f"Rewards: team mean per-agent episode return, {conv} (± = std over seeds). "
              "The paper's reward convention is not stated; compare orderings and gaps, not absolute values.", ""]
    return "\n".join(lines)


def list_experiments() -> list[tuple[str, str, int]]:
    """(name, title, number of settings) of every experiment."""
    return [(e.name, e.title, len(e.settings)) for e in EXPERIMENTS.values()]


__all__ = ["EXPERIMENTS", "REFERENCES", "Experiment", "Setting", "list_experiments", "plan", "reference_returns", "report",
           "run_experiment"]


