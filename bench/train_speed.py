"""MADDPG training speed on cooperative navigation, N=9 (the issue's target: 5000 episodes <= 5 min).

Measures, in one process with 1 torch thread:
1. the per-update time of :class:`agents.learners.MADDPG` (stacked per-agent
   networks, one batched matmul per layer, shared joint-observation GEMM)
   against a naive implementation (one ``nn.Sequential`` per actor/critic, one
   Adam each, a Python loop over agents — how most MADDPG code is written),
   same batch, same data;
2. a real training run (``agents.train.train``) of K episodes, from which the
   steady-state seconds per episode (after the replay warm-up) give the
   projected wall time of 5000 episodes; without ``--quick`` the run *is*
   5000 episodes and the measured time is reported.

Ends with one JSON line (units in the key names).

    python bench/train_speed.py --quick
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
from torch import nn  # noqa: E402

from agents.learners import make_learner  # noqa: E402
from agents.learners.common import gumbel_softmax, polyak  # noqa: E402
from agents.networks import LoopMLP  # noqa: E402


class NaiveMADDPG:
    """Reference MADDPG with one network and one optimiser per agent, updated in a loop over agents."""

    def __init__(self, n: int, d: int, a: int = 5, hidden: int = 64, lr: float = 1e-2, gamma: float = 0.95, tau: float = 0.01):
        torch.manual_seed(0)  # bench-only: nn.Linear's init uses the global RNG
        self.n, self.d, self.a, self.gamma, self.tau = n, d, a, gamma, tau
        self.actors = LoopMLP(n, d, a, hidden=hidden).nets
        self.critics = LoopMLP(n, n * (d + a), 1, hidden=hidden).nets
        self.t_actors = copy.deepcopy(self.actors)
        self.t_critics = copy.deepcopy(self.critics)
        self.a_opt = [torch.optim.Adam(m.parameters(), lr=lr) for m in self.actors]
        self.c_opt = [torch.optim.Adam(m.parameters(), lr=lr) for m in self.critics]
        self.g = torch.Generator().manual_seed(0)

    def update(self, obs, act, rew, nobs, done):
        S, n, A = obs.shape[0], self.n, self.a
        act_oh = nn.functional.one_hot(act, A).float()
        with torch.no_grad():
            nact = torch.stack([nn.functional.one_hot(self.t_actors[j](nobs[:, j]).argmax(-1), A).float() for j in range(n)], 1)
        obs_flat, nobs_flat = obs.reshape(S, -1), nobs.reshape(S, -1)
        for i in range(n):
            with torch.no_grad():
                q_next = self.t_critics[i](torch.cat([nobs_flat, nact.reshape(S, -1)], -1)).squeeze(-1)
                y = rew[:, i] + self.gamma * (1 - done) * q_next
            q = self.critics[i](torch.cat([obs_flat, act_oh.reshape(S, -1)], -1)).squeeze(-1)
            loss = ((q - y) ** 2).mean()
            self.c_opt[i].zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(self.critics[i].parameters(), 0.5)
            self.c_opt[i].step()
            logits = self.actors[i](obs[:, i])
            pi = gumbel_softmax(logits, hard=True, generator=self.g)
            joint = torch.cat([act_oh[:, :i], pi.unsqueeze(1), act_oh[:, i + 1:]], 1)
            a_loss = -self.critics[i](torch.cat([obs_flat, joint.reshape(S, -1)], -1)).mean() + 1e-3 * (logits**2).mean()
            self.a_opt[i].zero_grad()
            a_loss.backward()
            nn.utils.clip_grad_norm_(self.actors[i].parameters(), 0.5)
            self.a_opt[i].step()
        for tgt, src in ((self.t_critics, self.critics), (self.t_actors, self.actors)):
            polyak(tgt, src, self.tau)


def time_continuous_update(n: int, d: int, batch: int, reps: int) -> float:
    """ms per update of MADDPG with continuous actions (multirotor velocity setpoints), same data sizes."""
    from agents.learners import ActionSpace

    g = torch.Generator().manual_seed(0)
    size = 4096
    learner = make_learner("maddpg", n, d, {"batch_size": batch}, generator=torch.Generator().manual_seed(1),
                           actions=ActionSpace(kind="continuous", dim=2, high=5.0))
    learner.buffer.add(torch.randn(size, n, d, generator=g), (torch.rand(size, n, 2, generator=g) * 2 - 1) * 5,
                       torch.randn(size, n, generator=g), torch.randn(size, n, d, generator=g), torch.zeros(size))
    for _ in range(3):
        learner.update()
    t = time.perf_counter()
    for _ in range(reps):
        learner.update()
    return (time.perf_counter() - t) / reps * 1e3


def time_updates(n: int, d: int, batch: int, reps: int) -> tuple[float, float]:
    """(batched ms/update, naive ms/update) on identical random replay data."""
    g = torch.Generator().manual_seed(0)
    size = 4096
    data = (torch.randn(size, n, d, generator=g), torch.randint(0, 5, (size, n), generator=g),
            torch.randn(size, n, generator=g), torch.randn(size, n, d, generator=g), torch.zeros(size))
    fast = make_learner("maddpg", n, d, {"batch_size": batch}, generator=torch.Generator().manual_seed(1))
    fast.buffer.add(*data)
    naive = NaiveMADDPG(n, d)
    idx = torch.randint(0, size, (reps + 3, batch), generator=g)

    def naive_step(k):
        j = idx[k]
        naive.update(data[0][j], data[1][j], data[2][j], data[3][j], data[4][j])

    res = []
    for fn in (lambda k: fast.update(), naive_step):
        for k in range(3):
            fn(k)
        t = time.perf_counter()
        for k in range(reps):
            fn(k + 3)
        res.append((time.perf_counter() - t) / reps * 1e3)
    return res[0], res[1]


def time_training(episodes: int, n: int, out: Path) -> dict:
    from agents.train import TrainConfig, train

    cfg = TrainConfig(scenario="cooperative_navigation", algo="maddpg", agents=n, episodes=episodes, n_envs=32,
                      seed=0, out_dir=str(out), run_name="bench", progress=False, checkpoint_every=0)
    t = time.perf_counter()
    run = train(cfg)
    wall = time.perf_counter() - t
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    summary = json.loads((run / "summary.json").read_text())
    # steady state: the second half of the run (replay warm-up is over)
    half = len(rows) // 2
    e0, w0 = float(rows[half]["episode"]), float(rows[half]["wall_s"])
    e1, w1 = float(rows[-1]["episode"]), float(rows[-1]["wall_s"])
    s_per_ep = (w1 - w0) / max(e1 - e0, 1)
    return {"wall_s": wall, "episodes": int(e1), "steady_s_per_episode": s_per_ep, "updates": summary["updates"],
            "env_steps_per_s": summary["env_steps_per_s"], "reward_first": summary["reward_first"],
            "reward_last10pct": summary["reward_last10pct"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short run (< ~60 s): 640 training episodes, projected")
    p.add_argument("--agents", type=int, default=9)
    p.add_argument("--updates-only", action="store_true", help="time the updates only (no training run)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    n, d = args.agents, 6 * args.agents
    reps = 10 if args.quick else 30
    res = {"bench": "train_speed", "scenario": "cooperative_navigation", "algo": "maddpg", "n_agents": n, "torch_threads": 1}
    for batch in (256, 1024):
        fast_ms, naive_ms = time_updates(n, d, batch, reps if batch == 256 else max(3, reps // 3))
        res[f"update_ms_batch{batch}"] = round(fast_ms, 2)
        res[f"naive_loop_update_ms_batch{batch}"] = round(naive_ms, 2)
        res[f"update_speedup_vs_naive_batch{batch}"] = round(naive_ms / fast_ms, 2)
        print(f"batch {batch}: stacked {fast_ms:.1f} ms/update, naive per-agent loop {naive_ms:.1f} ms/update", file=sys.stderr)
        if batch == 256:
            # interleaved with the discrete figure: the continuous (multirotor) learner's update, same sizes
            cont_ms = time_continuous_update(n, d, batch, reps)
            res["update_ms_batch256_continuous"] = round(cont_ms, 2)
            res["continuous_over_discrete_update_batch256"] = round(cont_ms / fast_ms, 2)
            print(f"batch {batch}: continuous-action MADDPG {cont_ms:.1f} ms/update", file=sys.stderr)
    if args.updates_only:
        print(json.dumps(res))
        return 0
    episodes = 640 if args.quick else 5000
    with tempfile.TemporaryDirectory() as tmp:
        tr = time_training(episodes, n, Path(tmp))
    projected = tr["steady_s_per_episode"] * 5000
    res.update({
        "train_episodes_run": tr["episodes"],
        "train_wall_s": round(tr["wall_s"], 1),
        "train_steady_s_per_episode": round(tr["steady_s_per_episode"], 4),
        "projected_5000_episodes_s": round(projected if args.quick else tr["wall_s"], 1),
        "projection": "steady-state rate x 5000" if args.quick else "measured",
        "target_5000_episodes_s": 300,
        "ratio_target_over_projected": round(300 / (projected if args.quick else tr["wall_s"]), 2),
        "env_steps_per_s": tr["env_steps_per_s"],
        "updates": tr["updates"],
        "reward_first": round(tr["reward_first"], 2),
        "reward_last10pct": round(tr["reward_last10pct"], 2),
    })
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
