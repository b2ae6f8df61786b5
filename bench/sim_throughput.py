"""Env-steps per second of the batched core (sim.make_env) against mpe2's parallel_env, same run.

Cases: cooperative navigation N=3 and N=9 (mpe2 simple_spread_v3), predator-prey
3 predators + 1 prey (simple_tag_v3), cooperative navigation N=9 with the paper's
bias attack on 3 liars (our communication path; mpe2 has none, so its baseline is
plain simple_spread N=9), cooperative navigation N=9 in multirotor dynamics (continuous
velocity setpoints through sim.physics.velocity_loop; its row also carries our mpe-mode
N=9 figure from the same run, ``vs_mpe_mode``), and our PettingZoo adapter (B=1) at N=9.

One env-step = one environment advanced by one step (B envs stepped together
count B). Random actions are generated before timing; episode resets (every 25
steps) are inside the timed loop for both. 1 torch thread.

    python bench/sim_throughput.py [--quick] [--n-envs 1024] [--device cpu]

Ends with exactly one JSON line of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import Progress  # noqa: E402
from rich.table import Table  # noqa: E402

import sim  # noqa: E402
from sim.attacks import AttackConfig, BiasAttack  # noqa: E402

TARGET_CASE = "coop_nav_n9"
TARGET_RATIO = 200.0


def _mpe2_env(scenario: str, n: int):
    from mpe2 import simple_spread_v3, simple_tag_v3

    if scenario == "cooperative_navigation":
        return simple_spread_v3.parallel_env(N=n, max_cycles=25)
    return simple_tag_v3.parallel_env(num_good=1, num_adversaries=n - 1, max_cycles=25)


def _time_parallel_env(env, steps: int, seed: int) -> float:
    """env-steps/s of a PettingZoo ParallelEnv (one env, random discrete actions drawn up front, resets at episode end)."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    names = list(env.possible_agents)
    acts = [dict(zip(names, (int(a) for a in row), strict=True)) for row in rng.integers(0, 5, (steps, len(names)))]
    t0 = time.perf_counter()
    for a in acts:
        env.step(a)
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - t0)


def bench_mpe2(scenario: str, n: int, steps: int, seed: int = 0) -> float:
    """mpe2 parallel_env env-steps/s (one env, random discrete actions, resets every 25 steps)."""
    return _time_parallel_env(_mpe2_env(scenario, n), steps, seed)


def bench_ours(scenario: str, n: int, n_envs: int, steps: int, attack=None, seed: int = 0, device: str = "cpu",
               dynamics: str = "mpe") -> float:
    """Batched env-steps/s (n_envs envs stepped together, resets when done); multirotor dynamics
    steps continuous setpoints drawn uniformly in the action box."""
    g = torch.Generator(device=device).manual_seed(seed)
    cont = dynamics == "multirotor"
    env = sim.make_env(scenario, n_envs=n_envs, n_agents=n, attack=attack, generator=g, device=device, dynamics=dynamics,
                       continuous_actions=cont, max_cycles=25)
    env.reset(seed=seed)
    if cont:
        acts = (torch.rand((min(steps, 64), n_envs, n, 2), generator=g, device=device) * 2 - 1) * env.action_high
    else:
        acts = torch.randint(0, 5, (min(steps, 64), n_envs, n), generator=g, device=device)
    for i in range(5):  # warm-up
        env.step(acts[i])
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for i in range(steps):
        _, _, done, _ = env.step(acts[i % acts.shape[0]])
        if bool(done[0]):
            env.reset()
    return steps * n_envs / (time.perf_counter() - t0)


def bench_pettingzoo(scenario: str, n: int, steps: int, seed: int = 0) -> float:
    """Our PettingZoo adapter (B=1) env-steps/s, timed exactly as mpe2's."""
    return _time_parallel_env(sim.parallel_env(scenario, n_agents=n), steps, seed)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run (< ~60 s)")
    ap.add_argument("--n-envs", type=int, default=1024, help="B for the batched core (default 1024)")
    ap.add_argument("--device", default="cpu", help="torch device of the batched core (default cpu)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    mpe_steps = 300 if args.quick else 3000
    our_steps = 50 if args.quick else 400
    pz_steps = 300 if args.quick else 2000
    bias3 = AttackConfig(BiasAttack(mu=500.0, sigma=1000.0), malicious=(0, 1, 2))
    cases = [
        # name, scenario, N, attack, dynamics
        ("coop_nav_n3", "cooperative_navigation", 3, None, "mpe"),
        ("coop_nav_n9", "cooperative_navigation", 9, None, "mpe"),
        ("predator_prey_3v1", "predator_prey", 4, None, "mpe"),
        ("coop_nav_n9_bias_attack", "cooperative_navigation", 9, bias3, "mpe"),
        ("coop_nav_n9_multirotor", "cooperative_navigation", 9, None, "multirotor"),
    ]
    console = Console(stderr=True)
    results: dict[str, dict] = {}
    mpe_cache: dict[tuple[str, int], float] = {}
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("sim throughput", total=len(cases) + 1)
        for name, scen, n, attack, dyn in cases:
            progress.update(task, description=f"{name}: mpe2")
            if (scen, n) not in mpe_cache:
                mpe_cache[(scen, n)] = bench_mpe2(scen, n, mpe_steps)
            base = mpe_cache[(scen, n)]
            progress.update(task, description=f"{name}: ours B={args.n_envs}")
            ours = bench_ours(scen, n, args.n_envs, our_steps, attack=attack, device=args.device, dynamics=dyn)
            results[name] = {
                "unit": "env-steps/s",
                "ours": round(ours, 1),
                "mpe2": round(base, 1),
                "ratio": round(ours / base, 2),
                "n_envs": args.n_envs,
                "n_agents": n,
                "device": args.device,
            }
            if dyn != "mpe":
                mpe_mode = results["coop_nav_n9"]["ours"]
                results[name].update({"dynamics": dyn, "ours_mpe_mode": mpe_mode, "vs_mpe_mode": round(ours / mpe_mode, 2)})
            progress.advance(task)
        progress.update(task, description="pettingzoo adapter")
        pz = bench_pettingzoo("cooperative_navigation", 9, pz_steps)
        base = mpe_cache[("cooperative_navigation", 9)]
        results["pettingzoo_coop_nav_n9"] = {
            "unit": "env-steps/s",
            "ours": round(pz, 1),
            "mpe2": round(base, 1),
            "ratio": round(pz / base, 2),
            "n_envs": 1,
            "n_agents": 9,
            "device": "cpu",
        }
        progress.advance(task)

    table = Table(title=f"sim throughput (1 torch thread, {'quick' if args.quick else 'full'} run)")
    for col in ("case", "B", "ours env-steps/s", "mpe2 env-steps/s", "ratio"):
        table.add_column(col, justify="right" if col != "case" else "left")
    for name, r in results.items():
        table.add_row(name, str(r["n_envs"]), f"{r['ours']:,.0f}", f"{r['mpe2']:,.0f}", f"{r['ratio']:,.1f}x")
    console.print(table)
    ratio = results[TARGET_CASE]["ratio"]
    out = {
        "bench": "sim_throughput",
        "quick": args.quick,
        "torch_threads": torch.get_num_threads(),
        "baseline": "mpe2 1.1.1 parallel_env (1 env)",
        "cases": results,
        "target": {"case": TARGET_CASE, "ratio_min": TARGET_RATIO, "ratio": ratio, "met": ratio >= TARGET_RATIO},
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
