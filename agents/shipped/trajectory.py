"""Where a cooperative-navigation policy's agents go, step by step: the diagnostic behind the shipped
policies' "stops short" readings (docs/learning.md, shipped policies).

    python -m agents.shipped.trajectory coop_nav_n9            # a shipped name, a checkpoint or a run folder
    python -m agents.shipped.trajectory RUN --checkpoint RUN/checkpoints/policy_ep2048.pt --episodes 64

Flies the policy greedily in its own training setting (attack, defense, dynamics) on ``--episodes``
episodes (seed :data:`agents.shipped.build.EVAL_SEED`, the shipped evaluation's starts) and prints,
every ``--every`` steps and at the last: the mean distance of each agent to its own (designated)
landmark, the landmark coverage (mean over landmarks of the nearest agent's distance) and the mean
speed, in metres with multirotor dynamics. Then, for the action the policy would take after the last
step: the mean commanded speed and the mean cosine between the command and the direction to the
agent's own landmark. Ends with one JSON line of the last step's figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from agents.shipped.build import EVAL_SEED


@torch.no_grad()
def trajectory(run: str | Path, *, checkpoint: str | Path | None = None, episodes: int = 64, every: int = 6,
               seed: int = EVAL_SEED, out=sys.stdout) -> dict:
    """Fly ``episodes`` greedy episodes of one batch; print the per-step table; return the last step's figures."""
    from agents.checkpoint import load_policy
    from agents.train import build_attack, build_defense, build_env, load_run_config, replace_n_envs, team_size

    if episodes < 1 or every < 1:
        raise ValueError(f"episodes and every must be >= 1, got {episodes}, {every}")
    cfg = load_run_config(run)
    if cfg.scenario != "cooperative_navigation":
        raise ValueError(f"{run}: a {cfg.scenario} policy; this diagnostic is for cooperative navigation")
    policy = load_policy(checkpoint or (Path(run) / "checkpoints" / "policy.pt" if Path(run).is_dir() else run))
    scale = cfg.multirotor().world_scale_m if cfg.dynamics == "multirotor" else 1.0
    unit = "m" if cfg.dynamics == "multirotor" else "units"
    defense, _ = build_defense(replace_n_envs(cfg, episodes), team_size(cfg))
    env, _ = build_env(cfg, torch.Generator().manual_seed(seed), n_envs=episodes, fusion=defense,
                       attack=build_attack(cfg, team_size(cfg)))
    n = env.n_agents
    obs = env.reset(seed=seed)
    print(f"step | to own landmark ({unit}) | coverage ({unit}) | speed ({unit}/s)", file=out)
    row = {}
    for t in range(env.max_cycles):
        obs, _, done, _ = env.step(policy.act(obs))
        own = float((env.agent_pos - env.landmark_pos[:, :n]).norm(dim=-1).mean()) * scale
        cov = float(torch.cdist(env.landmark_pos, env.agent_pos).min(-1).values.mean()) * scale
        speed = float(env.agent_vel.norm(dim=-1).mean()) * scale
        row = {"step": t, "own_landmark": own, "coverage": cov, "speed": speed}
        if t % every == 0 or t == env.max_cycles - 1 or bool(done.all()):
            print(f"{t:4d} | {own:8.2f} | {cov:8.2f} | {speed:6.2f}", file=out)
        if bool(done.all()):
            break
    a = torch.as_tensor(policy.act(obs), dtype=torch.float32)
    to_lm = env.landmark_pos[:, :n] - env.agent_pos
    cos = (a * to_lm).sum(-1) / (a.norm(dim=-1) * to_lm.norm(dim=-1)).clamp_min(1e-9)
    row.update(unit=unit, command_speed=float(a.norm(dim=-1).mean()), command_cosine=float(cos.mean()),
               episodes=episodes, seed=seed)
    cmd_unit = "m/s" if policy.continuous and cfg.dynamics == "multirotor" else "(the action's own unit)"
    print(f"next command: speed {row['command_speed']:.2f} {cmd_unit}, cosine to the own landmark "
          f"{row['command_cosine']:.2f}", file=out)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="run folder, checkpoint file or shipped policy name")
    ap.add_argument("--checkpoint", help="a checkpoint of that run instead of its final policy")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--every", type=int, default=6, help="print every this many steps")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    try:
        row = trajectory(args.run, checkpoint=args.checkpoint, episodes=args.episodes, every=args.every)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
