"""How long multirotor episodes must be: arrival times of the scripted by-index policy.

Each agent flies to landmark i with the bridge's scripted law (setpoint = 1/s x error, capped at
max_speed_m_s) through sim.physics.velocity_loop at the default MultirotorConfig, from the
scenario's random starts (B episodes), and from the worst case (opposite corners of the arena).
Reports when agents first come within 0.1 unit (1 m) of their landmark.

    python bench/episode_length.py [--quick]

Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

import sim  # noqa: E402
from agents.policies import GoToLandmarkPolicy  # noqa: E402


def arrival_times(env, steps: int) -> torch.Tensor:
    """(B, N) seconds until agent i is first within 0.1 unit of landmark i (inf = never)."""
    pol = GoToLandmarkPolicy(env.n_agents, assignment="index")
    obs = env._observe()[0]
    arrive = torch.full((env.n_envs, env.n_agents), float("inf"))
    for t in range(steps):
        obs, _, _, _ = env.step(pol.act(obs))
        near = (env.agent_pos - env.landmark_pos).norm(dim=-1) < 0.1
        arrive = torch.where(near & torch.isinf(arrive), torch.full_like(arrive, (t + 1) * env.dt_s), arrive)
    return arrive


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="256 episodes instead of 4096")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    B, steps = (256 if args.quick else 4096), 200
    env = sim.make_env("cooperative_navigation", n_envs=B, n_agents=5, dynamics="multirotor", continuous_actions=True,
                       max_cycles=steps)
    env.reset(seed=0)
    t = arrival_times(env, steps).flatten()
    q = torch.quantile(t[torch.isfinite(t)], torch.tensor([0.5, 0.9, 0.99, 1.0])).tolist()
    corner = sim.make_env("cooperative_navigation", n_envs=1, n_agents=2, dynamics="multirotor", continuous_actions=True,
                          max_cycles=steps)
    corner.reset(seed=0)
    corner.set_state(torch.tensor([[[-1.0, -1.0], [1.0, 1.0]]]), None, torch.tensor([[[1.0, 1.0], [-1.0, -1.0]]]))
    worst = float(arrival_times(corner, steps).max())
    out = {"bench": "episode_length", "quick": args.quick, "episodes": B, "n_agents": 5,
           "multirotor": env.multirotor.to_dict(),
           "arrival_s": {"median": round(q[0], 2), "p90": round(q[1], 2), "p99": round(q[2], 2), "max": round(q[3], 2)},
           "never_arrived": int((~torch.isfinite(t)).sum()), "corner_to_corner_s": round(worst, 2),
           "corner_to_corner_m": round(2 * 2 ** 0.5 * env.multirotor.world_scale_m, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
