"""Our batched scenarios reproduce mpe2: same initial state + same actions
=> same positions, velocities, observations and rewards for 25 steps.

B mpe2 envs (different seeds) are run side by side with one batched env of B.
The "crowded" start squeezes everyone into a small box so contacts, collision
penalties, captures and (prey near the edge) boundary penalties all happen.

- float64, free-running: state and rewards to 1e-7, observations to 1e-6
  (mpe2 casts its observations to float32).
- float32 (the default), free-running: 1e-5 for N=3. For N=9 the stiff soft
  contacts amplify float32 rounding over 25 steps (measured up to ~2e-4), so
  the float32 N=9 check re-synchronises the state from mpe2 before every step
  and then requires 1e-5 for that step; so does the float32 3v1 run whose agents start
  on the obstacles (agent-obstacle contacts), measured up to ~7e-5 free-running.
- The paper's predator-prey setup (3 predators, 1 prey, 2 obstacles) is checked as well,
  with starts that make agent-obstacle contacts happen (asserted from mpe2's own state).
"""

import numpy as np
import pytest
import torch
from mpe2 import simple_spread_v3, simple_tag_v3

import sim

B = 3
STEPS = 25


def _mpe(name: str, n: int, continuous: bool):
    if name == "cooperative_navigation":
        return simple_spread_v3.parallel_env(N=n, continuous_actions=continuous), dict(n_agents=n)
    num_good = max(1, n // 3)
    return (
        simple_tag_v3.parallel_env(num_good=num_good, num_adversaries=n - num_good, continuous_actions=continuous),
        dict(n_agents=n, num_good=num_good),
    )


def _run(name: str, n: int, continuous: bool, crowded: bool, seed: int, dtype=torch.float64, resync=False, on_obstacles=False) -> dict:
    tol = 1e-7 if dtype == torch.float64 else 1e-5
    obs_tol = 1e-6 if dtype == torch.float64 else 1e-5
    envs = []
    for b in range(B):
        pe, kw = _mpe(name, n, continuous)
        pe.reset(seed=seed + b)
        envs.append(pe)
    rng = np.random.default_rng(seed)
    if crowded:
        # deterministic crowded start, written into mpe2's world directly
        for pe in envs:
            w = pe.unwrapped.world
            for a in w.agents:
                a.state.p_pos = rng.uniform(-0.25, 0.25, 2) if name == "cooperative_navigation" else rng.uniform(-0.12, 0.12, 2)
            if name == "predator_prey":
                w.agents[-1].state.p_pos = np.array([0.93, -0.2])  # prey near the edge ...
                w.agents[0].state.p_pos = np.array([0.84, -0.2])  # ... touched by a predator
    if on_obstacles:
        # every agent starts within 0.2 of an obstacle (size 0.2): agent-obstacle contacts
        for pe in envs:
            w = pe.unwrapped.world
            for i, a in enumerate(w.agents):
                a.state.p_pos = w.landmarks[i % len(w.landmarks)].state.p_pos + rng.uniform(-0.2, 0.2, 2)
    agent_pos = np.stack([np.stack([a.state.p_pos for a in pe.unwrapped.world.agents]) for pe in envs])
    lm_pos = np.stack([np.stack([lm.state.p_pos for lm in pe.unwrapped.world.landmarks]) for pe in envs])
    ours = sim.make_env(name, n_envs=B, continuous_actions=continuous, dtype=dtype, **kw)
    assert ours.agent_names == tuple(envs[0].possible_agents)
    obs = ours.set_state(torch.tensor(agent_pos), None, torch.tensor(lm_pos))
    mpe_obs = [{ag: pe.unwrapped.observe(ag) for ag in pe.agents} for pe in envs]
    stats = {"collisions": 0, "max_err": 0.0, "rewards": [], "obstacle_contacts": 0}
    sizes = np.array([a.size for a in envs[0].unwrapped.world.agents])
    lm_sizes = np.array([lm.size for lm in envs[0].unwrapped.world.landmarks])

    def mpe_state():
        pos = np.stack([np.stack([a.state.p_pos for a in pe.unwrapped.world.agents]) for pe in envs])
        vel = np.stack([np.stack([a.state.p_vel for a in pe.unwrapped.world.agents]) for pe in envs])
        return torch.tensor(pos, dtype=dtype), torch.tensor(vel, dtype=dtype)

    def compare(obs, rew=None, mpe_rew=None):
        pos, vel = mpe_state()
        torch.testing.assert_close(ours.agent_pos, pos, atol=tol, rtol=0)
        torch.testing.assert_close(ours.agent_vel, vel, atol=tol, rtol=0)
        for b in range(B):
            for i, ag in enumerate(ours.agent_names):
                d = ours.obs_dims[i]
                assert mpe_obs[b][ag].shape == (d,)
                np.testing.assert_allclose(obs[b, i, :d].numpy(), mpe_obs[b][ag], atol=obs_tol, rtol=0)
                assert (obs[b, i, d:] == 0).all()  # zero padding
                if rew is not None:
                    assert abs(rew[b, i].item() - mpe_rew[b][ag]) < tol, (b, ag, rew[b, i].item(), mpe_rew[b][ag])

    compare(obs)
    for t in range(STEPS):
        if continuous:
            # multiples of 1/1024: exact in float32, so mpe2's float32 a[2]-a[1] has no rounding
            act = (rng.integers(0, 1025, (B, n, 5)) / 1024).astype(np.float32)
        else:
            act = rng.integers(0, 5, (B, n))
        if resync:  # teacher forcing: start this step from mpe2's exact state
            ours.agent_pos, ours.agent_vel = mpe_state()
        mpe_rew, mpe_obs, done_flags = [], [], []
        for b, pe in enumerate(envs):
            o, r, term, trunc, _ = pe.step({ag: act[b, i] for i, ag in enumerate(pe.agents)})
            mpe_obs.append(o)
            mpe_rew.append(r)
            done_flags.append(all(trunc.values()))
        obs, rew, done, info = ours.step(torch.as_tensor(act))
        compare(obs, rew, mpe_rew)
        assert done.tolist() == done_flags == [t == STEPS - 1] * B
        stats["collisions"] += int(info["collisions"].sum())
        pos = mpe_state()[0].numpy()  # (B, N, 2): agents overlapping a colliding landmark in mpe2's own state
        if lm_sizes.size and name == "predator_prey":
            gap = np.linalg.norm(pos[:, :, None] - lm_pos[:, None], axis=-1) - (sizes[:, None] + lm_sizes[None])
            stats["obstacle_contacts"] += int((gap < 0).sum())
        stats["rewards"].append(rew)
    return stats


@pytest.mark.parametrize("continuous", [False, True], ids=["discrete", "continuous"])
@pytest.mark.parametrize("n", [3, 9])
@pytest.mark.parametrize("name", ["cooperative_navigation", "predator_prey"])
def test_matches_mpe2_float64(name, n, continuous):
    _run(name, n, continuous, crowded=False, seed=10 * n)
    stats = _run(name, n, continuous, crowded=True, seed=10 * n + 1)
    # the crowded start exercised the contact/collision/capture paths
    assert stats["collisions"] > 0
    if name == "predator_prey":
        # boundary penalty: prey rewards were not only multiples of 10 at some step
        prey = torch.stack(stats["rewards"])[..., -1]
        assert ((prey % 10).abs() > 1e-3).any()


@pytest.mark.parametrize("continuous", [False, True], ids=["discrete", "continuous"])
@pytest.mark.parametrize("n", [3, 9])
@pytest.mark.parametrize("name", ["cooperative_navigation", "predator_prey"])
def test_matches_mpe2_float32(name, n, continuous):
    for crowded in (False, True):
        stats = _run(name, n, continuous, crowded=crowded, seed=10 * n + crowded, dtype=torch.float32, resync=n > 3)
    assert stats["collisions"] > 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("continuous", [False, True], ids=["discrete", "continuous"])
def test_matches_mpe2_predator_prey_3v1(continuous, dtype):
    # the paper's predator-prey setup: 3 predators, 1 prey, 2 obstacles (mpe2 simple_tag_v3 defaults)
    _run("predator_prey", 4, continuous, crowded=False, seed=40, dtype=dtype)
    stats = _run("predator_prey", 4, continuous, crowded=True, seed=41, dtype=dtype)
    assert stats["collisions"] > 0
    prey = torch.stack(stats["rewards"])[..., -1]
    assert ((prey % 10).abs() > 1e-3).any()  # boundary penalty
    # float32 through stiff agent-obstacle contacts drifts like N=9 (~7e-5 over 25 steps): per-step check
    stats = _run("predator_prey", 4, continuous, crowded=False, seed=42, dtype=dtype, on_obstacles=True, resync=dtype == torch.float32)
    assert stats["obstacle_contacts"] > 0  # agent-obstacle contact forces were exercised
