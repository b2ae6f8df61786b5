"""Train, evaluate and package the shipped policies with the project's own ``swarmguard train``.

    nice -n 5 python -m agents.shipped.build --runs /work/runs-dynamics/shipped [--only coop_nav_n5]

For each recipe below: runs ``swarmguard train ...`` (the exact command is recorded), evaluates
the final policy greedily with :func:`agents.train.evaluate` on :data:`EVAL_EPISODES` episodes
(seed :data:`EVAL_SEED`) in each of its evaluation settings beside the references (random,
hover, the scripted go-to-landmark policies), copies ``checkpoints/policy.pt`` to
``agents/shipped/NAME.pt`` and writes ``NAME.json``: description, command, git commit, seed,
train config, training summary, evaluation figures and the file's SHA-256. ``--eval-only``
re-evaluates existing runs without training.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

SHIPPED_DIR = Path(__file__).resolve().parent
EVAL_EPISODES = 256
EVAL_SEED = 20261217
CURVE_EPISODES = 64
"""Episodes per greedy evaluation of each intermediate checkpoint (``policy_ep<k>.pt``): the learning curve."""
REFERENCES = ("random", "hover", "scripted_greedy", "scripted_index")

#: what every shipped run shares: multirotor dynamics, the designated local reward (the learners
#: do not learn mpe2's shared reward at N >= 5, docs/learning.md), perception noise 0.05 units
#: (0.5 m)
COMMON = ["--scenario", "cooperative_navigation", "--dynamics", "multirotor", "--scenario-param", "local_reward=designated",
          "--sensor-noise", "0.05", "--seed", "0", "--no-tensorboard", "--no-progress"]
#: the defended runs train under the paper's bias attack N(500, 1000) on floor(0.4 N) liars (the demo's default)
ATTACK = ["--attack", "bias", "--attack-param", "mu=500", "--attack-param", "sigma=1000"]
HP = ["--hp", "gamma=0.98", "--hp", "update_every=8"]

RECIPES: dict[str, dict] = {
    "coop_nav_n3": {
        "description": "defended (resilient: geometric median + state update), N=3, 1 liar, multirotor",
        "args": ["--algo", "resilient", "--agents", "3", "--malicious", "1", *ATTACK, "--episodes", "2048", *HP, "--checkpoint-every", "0"],
    },
    "coop_nav_n5": {
        "description": "defended (resilient: geometric median + state update), N=5, 2 liars, multirotor",
        # 2048 episodes ended at 1.9 m final coverage, 3072 at 1.6 m; a 6144-episode run of the same seed (its first
        # 3072 episodes identical) peaked at 3072-4096 (greedy -69.6 / -69.5) and fell to -73.7 (1.8 m) by 6144:
        # 3072, with a checkpoint every 1024 episodes whose greedy evaluations are the sidecar's learning curve
        "args": ["--algo", "resilient", "--agents", "5", "--malicious", "2", *ATTACK, "--episodes", "3072", *HP,
                 "--checkpoint-every", "1024"],
    },
    "coop_nav_n9": {
        "description": "defended (resilient: geometric median + state update), N=9, 3 liars, multirotor",
        # 768 and 2048 episodes ended at the hover level's final coverage (3.8 m; the reward, still improving,
        # above hover's); 6144, with a checkpoint every 1024 episodes whose greedy evaluations are the learning curve
        "args": ["--algo", "resilient", "--agents", "9", "--malicious", "3", *ATTACK, "--episodes", "6144", *HP,
                 "--checkpoint-every", "1024"],
    },
    "coop_nav_n5_maddpg_undefended": {
        "description": "undefended MADDPG (mean fusion), N=5, trained without liars, for comparison under attack",
        # trained clean: it navigates without liars, so what the attack costs it is a measured difference (trained
        # under the attack, 768 episodes, it did not navigate even without liars: docs/learning.md)
        "args": ["--algo", "maddpg", "--agents", "5", "--attack", "none", "--malicious", "0", "--episodes", "2048", *HP,
                 "--checkpoint-every", "1024"],
    },
}

#: evaluation settings: overrides of the run's own setting (the training attack)
SETTINGS: dict[str, dict] = {
    "attack": {},
    "clean": {"attack": "none", "malicious": 0},
}
EXTRA_SETTINGS: dict[str, dict[str, dict]] = {
    # the defended policies flown with mean fusion (no defense), and the undefended one under the defended
    # runs' attack with its own mean fusion and with the defense
    "coop_nav_n3": {"attack_mean_fusion": {"algo": "maddpg", "defense": "none"}},
    "coop_nav_n5": {"attack_mean_fusion": {"algo": "maddpg", "defense": "none"}},
    "coop_nav_n9": {"attack_mean_fusion": {"algo": "maddpg", "defense": "none"}},
    "coop_nav_n5_maddpg_undefended": {"attack_geomed_su": {"defense": "geomed_su"}},
}
PAPER_BIAS = {"attack": "bias", "attack_params": {"mu": 500, "sigma": 1000}}
CLEAN_TRAINED: dict[str, dict] = {"coop_nav_n5_maddpg_undefended": {**PAPER_BIAS, "malicious": 2}}
"""Recipes trained without liars, and the attack their ``attack`` settings add (the defended runs' attack)."""


def _git_commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=SHIPPED_DIR, capture_output=True, text=True, check=True).stdout.strip()
        # the shipped artifacts themselves (written by an earlier build in this tree) do not make the code dirty
        dirty = [ln for ln in subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=SHIPPED_DIR,
                                             capture_output=True, text=True, check=True).stdout.splitlines()
                 if not (ln[3:].startswith("agents/shipped/") and ln.endswith((".pt", ".json")))]
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def train_command(name: str, runs: Path) -> list[str]:
    return ["swarmguard", "train", *COMMON, *RECIPES[name]["args"], "--out", str(runs), "--name", name]


def evaluate_run(name: str, run: Path) -> dict:
    from agents.train import evaluate

    out = {"episodes": EVAL_EPISODES, "seed": EVAL_SEED, "references": list(REFERENCES), "settings": {}}
    if name in CLEAN_TRAINED:  # its own setting is the clean one; "attack" adds the defended runs' attack
        atk = CLEAN_TRAINED[name]
        settings = {"attack": atk, "clean": {}, **{k: {**atk, **v} for k, v in EXTRA_SETTINGS.get(name, {}).items()}}
    else:
        settings = {**SETTINGS, **EXTRA_SETTINGS.get(name, {})}
    for label, over in settings.items():
        res = evaluate(run, episodes=EVAL_EPISODES, seed=EVAL_SEED, overrides=over or None, references=REFERENCES)
        out["settings"][label] = {"overrides": over, **{k: v for k, v in res.items() if k not in ("run",)}}
        print(f"{name} {label}: reward {res['reward']:.1f} (scripted_greedy {res['scripted_greedy_reward']:.1f}, "
              f"hover {res['hover_reward']:.1f}, random {res['random_reward']:.1f}), final coverage "
              f"{res['final_coverage_m']:.2f} m", file=sys.stderr)
    return out


def learning_curve(run: Path) -> list[dict]:
    """Greedy evaluation (training setting, :data:`CURVE_EPISODES` episodes, seed :data:`EVAL_SEED`) of every
    intermediate checkpoint of ``run`` and its final policy: ``[{"episode", "reward", "final_coverage_m"}, ...]``."""
    import re

    from agents.train import evaluate

    cks = sorted(((int(re.fullmatch(r"policy_ep(\d+)\.pt", p.name).group(1)), p)
                  for p in (run / "checkpoints").glob("policy_ep*.pt") if re.fullmatch(r"policy_ep(\d+)\.pt", p.name)))
    if not cks:
        return []
    final = json.loads((run / "summary.json").read_text())["episodes"]
    out = []
    for ep, ck in [*cks, (final, run / "checkpoints" / "policy.pt")]:
        if out and out[-1]["episode"] == ep:
            continue
        res = evaluate(run, episodes=CURVE_EPISODES, seed=EVAL_SEED, checkpoint=ck, references=())
        out.append({"episode": ep, "reward": res["reward"], "final_coverage_m": res.get("final_coverage_m")})
        print(f"{run.name} curve: episode {ep}: greedy reward {res['reward']:.1f}", file=sys.stderr)
    return out


def build(name: str, runs: Path, *, eval_only: bool = False) -> Path:
    cmd = train_command(name, runs)
    run = runs / name
    commit = _git_commit()  # the code the training runs (recorded before it starts)
    if not eval_only:
        if run.exists():
            run.rename(run.with_name(f"{run.name}.old-{time.strftime('%Y%m%d-%H%M%S')}"))
        print("$", shlex.join(cmd), file=sys.stderr)
        subprocess.run(cmd, check=True)
    config = json.loads((run / "config.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    evaluation = evaluate_run(name, run)
    curve = learning_curve(run)
    pt = SHIPPED_DIR / f"{name}.pt"
    shutil.copyfile(run / "checkpoints" / "policy.pt", pt)
    side = {
        "name": name,
        "file": pt.name,
        "description": RECIPES[name]["description"],
        "command": shlex.join(cmd),
        "git_commit": commit if not eval_only else f"{commit} (evaluated; trained earlier)",
        "seed": config["train"]["seed"],
        "train_config": config["train"],
        "algo_config": config["algo_config"],
        "training": summary,
        "evaluation": evaluation,
        **({"learning_curve": {"episodes_per_point": CURVE_EPISODES, "seed": EVAL_SEED, "points": curve}} if curve else {}),
        "built": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "sha256": hashlib.sha256(pt.read_bytes()).hexdigest(),
    }
    (SHIPPED_DIR / f"{name}.json").write_text(json.dumps(side, indent=2, default=str) + "\n")
    return pt


def table() -> str:
    """The shipped policies' evaluation figures (from their sidecars) as a markdown table."""
    from agents.checkpoint import shipped_policies

    head = ["policy", "setting", "policy reward", "scripted greedy", "scripted by-index", "hover", "random",
            "final coverage (m)", "collisions / agent / episode"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for item in shipped_policies():
        ev = item["sidecar"].get("evaluation", {}).get("settings", {})
        for label, r in ev.items():
            vals = [r.get(c, float("nan")) for c in ("reward", "scripted_greedy_reward", "scripted_index_reward", "hover_reward",
                                                      "random_reward")]
            lines.append(f"| {item['name']} | {label} | " + " | ".join(f"{v:.1f}" for v in vals)
                         + f" | {r.get('final_coverage_m', float('nan')):.2f} | {r.get('collisions', float('nan')):.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", action="store_true", help="print the shipped policies' evaluation table and exit")
    ap.add_argument("--runs", type=Path, help="folder for the training runs (outside git)")
    ap.add_argument("--only", action="append", choices=sorted(RECIPES), help="build only this one (repeatable)")
    ap.add_argument("--eval-only", action="store_true", help="re-evaluate and re-package existing runs")
    args = ap.parse_args(argv)
    if args.table:
        print(table())
        return 0
    if args.runs is None:
        ap.error("--runs is required")
    import torch

    torch.set_num_threads(1)
    for name in args.only or list(RECIPES):
        print(build(name, args.runs, eval_only=args.eval_only))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
