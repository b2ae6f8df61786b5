"""Stacked per-agent MLPs, Gumbel-softmax, configs and the replay buffer."""

import pytest
import torch

from agents.buffer import ReplayBuffer, RolloutBuffer
from agents.learners import config_class, make_learner
from agents.learners.common import config_from_dict, gumbel_softmax, sample_actions
from agents.learners.ddpg import DDPGConfig
from agents.networks import AgentMLP, LoopMLP


def test_stacked_mlp_equals_per_agent_loop():
    g = torch.Generator().manual_seed(0)
    net = AgentMLP(4, 7, 5, hidden=16, generator=g)
    loop = LoopMLP(4, 7, 5, hidden=16).load_from(net)
    x = torch.randn(3, 6, 4, 7, generator=g)  # two leading batch dims
    assert net(x).shape == (3, 6, 4, 5)
    torch.testing.assert_close(net(x), loop(x), rtol=1e-5, atol=1e-5)


def test_agents_are_independent():
    g = torch.Generator().manual_seed(1)
    net = AgentMLP(3, 4, 2, hidden=8, generator=g)
    x = torch.randn(10, 3, 4, generator=g)
    net(x)[:, 1].sum().backward()
    for w in net.weights:
        assert w.grad[1].abs().sum() > 0
        assert w.grad[0].abs().sum() == 0 and w.grad[2].abs().sum() == 0


def test_shared_input_matches_concatenation():
    g = torch.Generator().manual_seed(2)
    n, ds, dx = 3, 12, 6
    net = AgentMLP(n, ds + dx, 1, hidden=16, generator=g)
    shared = torch.randn(5, ds, generator=g)
    x = torch.randn(5, n, dx, generator=g)
    full = torch.cat([shared.unsqueeze(1).expand(5, n, ds), x], -1)
    torch.testing.assert_close(net(x, shared=shared), net(full), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(net(x, shared_proj=net.project_shared(shared)), net(full), rtol=1e-5, atol=1e-5)


def test_bad_shapes_are_clear_errors():
    net = AgentMLP(3, 4, 2)
    with pytest.raises(ValueError, match="expects input"):
        net(torch.zeros(2, 4, 4))
    with pytest.raises(ValueError, match="positive"):
        AgentMLP(0, 4, 2)


def test_gumbel_uses_explicit_generator():
    logits = torch.randn(64, 3, 5)
    a = gumbel_softmax(logits, hard=True, generator=torch.Generator().manual_seed(5))
    b = gumbel_softmax(logits, hard=True, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b)
    assert torch.all(a.sum(-1) == 1) and set(a.unique().tolist()) <= {0.0, 1.0}
    s = sample_actions(torch.tensor([[0.0, 10.0, 0.0, 0.0, 0.0]]).expand(1000, 5), torch.Generator().manual_seed(0))
    assert (s == 1).float().mean() > 0.99


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="unknown field"):
        config_from_dict(DDPGConfig, {"lr": 1.0})
    with pytest.raises(ValueError, match="batch_size"):
        config_from_dict(DDPGConfig, {"batch_size": "many"})
    with pytest.raises(ValueError, match="gamma"):
        DDPGConfig(gamma=1.5)
    assert config_from_dict(DDPGConfig, {"batch_size": "64", "tau": "0.5"}) == DDPGConfig(batch_size=64, tau=0.5)
    with pytest.raises(ValueError, match="unknown algo"):
        config_class("ppo")


def test_replay_buffer_wraps_and_drops_nonfinite():
    buf = ReplayBuffer(5, 2, 3)
    g = torch.Generator().manual_seed(0)
    for k in range(3):
        obs = torch.full((2, 2, 3), float(k))
        buf.add(obs, torch.zeros(2, 2, dtype=torch.long), torch.zeros(2, 2), obs, torch.zeros(2, dtype=torch.bool))
    assert len(buf) == 5 and buf.pos == 1  # 6 added into 5 slots
    assert sorted(buf.obs[:, 0, 0].tolist()) == [0.0, 1.0, 1.0, 2.0, 2.0]
    bad = torch.zeros(2, 2, 3)
    bad[0, 1, 2] = float("nan")
    assert buf.add(bad, torch.zeros(2, 2, dtype=torch.long), torch.zeros(2, 2), bad, torch.zeros(2)) == 1
    assert buf.dropped == 1
    b = buf.sample(7, g)
    assert b.obs.shape == (7, 2, 3) and b.actions.dtype == torch.long and torch.isfinite(b.obs).all()
    with pytest.raises(ValueError, match="obs/next_obs"):
        buf.add(torch.zeros(2, 3, 3), torch.zeros(2, 2, dtype=torch.long), torch.zeros(2, 2), torch.zeros(2, 3, 3), torch.zeros(2))


def test_rollout_buffer_full_and_clear():
    ro = RolloutBuffer(2, 3, 2, 4)
    for _ in range(2):
        ro.add(torch.zeros(3, 2, 4), torch.zeros(3, 2, dtype=torch.long), torch.zeros(3, 2), torch.ones(3, 2, 4), torch.zeros(3))
    assert ro.full() and torch.all(ro.last_obs == 1)
    with pytest.raises(RuntimeError, match="full"):
        ro.add(torch.zeros(3, 2, 4), torch.zeros(3, 2, dtype=torch.long), torch.zeros(3, 2), torch.ones(3, 2, 4), torch.zeros(3))
    ro.clear()
    assert not ro.full()
    with pytest.raises(RuntimeError, match="no step"):
        ro.last_obs


@pytest.mark.parametrize("algo", ["a2c", "ddpg", "maddpg", "resilient"])
def test_update_is_finite_and_changes_actor_with_huge_inputs(algo):
    """Corrupted observations (bias N(500, 1000)) must not produce NaN weights."""
    g = torch.Generator().manual_seed(0)
    n, d, b = 3, 18, 8
    hp = {} if algo == "a2c" else {"batch_size": 16, "learning_starts": 1, "update_every": 8}
    if algo == "a2c":
        hp = {"n_steps": 2}
    L = make_learner(algo, n, d, hp, n_envs=b, generator=g)
    before = [w.detach().clone() for w in L.actor.weights]
    logs = {}
    for _ in range(4):
        obs = torch.randn(b, n, d, generator=g) * 1000 + 500
        nxt = torch.randn(b, n, d, generator=g) * 1000 + 500
        a = L.act(obs)
        assert a.shape == (b, n) and a.dtype == torch.long and int(a.min()) >= 0 and int(a.max()) < 5
        logs.update(L.observe(obs, a, torch.randn(b, n, generator=g), nxt, torch.zeros(b, dtype=torch.bool)))
    assert logs and all(torch.isfinite(torch.tensor(v)) for v in logs.values()), logs
    assert L.n_updates > 0
    assert all(torch.isfinite(w).all() for w in L.actor.weights)
    assert any(not torch.equal(w0, w) for w0, w in zip(before, L.actor.weights))


def test_time_limit_is_bootstrapped_not_terminal():
    """The env's done is a truncation: learners keep bootstrapping through it."""
    import sim

    env = sim.make_env("cooperative_navigation", n_envs=4, n_agents=3, max_cycles=3, generator=torch.Generator().manual_seed(0))
    env.reset(seed=0)
    for _ in range(3):
        obs, r, done, info = env.step(torch.zeros(4, 3, dtype=torch.long))
        assert info["terminated"].shape == (4,) and not info["terminated"].any()
    assert done.all()
    L = make_learner("maddpg", 3, env.obs_dim, {"learning_starts": 100}, n_envs=4)
    z = torch.zeros(4, 3, env.obs_dim)
    a = torch.zeros(4, 3, dtype=torch.long)
    L.observe(z, a, torch.zeros(4, 3), z, torch.ones(4, dtype=torch.bool), info["terminated"])
    L.observe(z, a, torch.zeros(4, 3), z, torch.ones(4, dtype=torch.bool))  # None = no terminal states
    L.observe(z, a, torch.zeros(4, 3), z, torch.ones(4, dtype=torch.bool), torch.ones(4, dtype=torch.bool))
    assert L.buffer.dones[:8].sum() == 0 and L.buffer.dones[8:12].sum() == 4
    with pytest.raises(ValueError, match="terminated"):
        L.observe(z, a, torch.zeros(4, 3), z, torch.ones(4, dtype=torch.bool), torch.ones(3, dtype=torch.bool))


def test_gae_cuts_the_chain_at_done_and_bootstraps_unless_terminated():
    from agents.learners.a2c import gae

    T, B, N, g, lam = 3, 2, 1, 0.9, 0.5
    r = torch.tensor([1.0, 2.0, 3.0]).view(T, 1, 1).expand(T, B, N)
    v = torch.tensor([0.5, 0.25, 0.125]).view(T, 1, 1).expand(T, B, N)
    nv = torch.tensor([7.0, 0.125, 4.0]).view(T, 1, 1).expand(T, B, N)  # nv[0] = V(final obs of episode 1)
    done = torch.tensor([[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    term = torch.tensor([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])  # env 0 truncated, env 1 terminal
    adv = gae(r, v, nv, done, term, g, lam)
    d2 = 3.0 + g * 4.0 - 0.125
    d1 = 2.0 + g * 0.125 - 0.25
    torch.testing.assert_close(adv[2, :, 0], torch.tensor([d2, d2]))
    torch.testing.assert_close(adv[1, :, 0], torch.tensor([d1 + g * lam * d2] * 2))
    # step 0 ends an episode: no chain from step 1; truncated bootstraps V(final obs) = 7, terminal does not
    torch.testing.assert_close(adv[0, :, 0], torch.tensor([1.0 + g * 7.0 - 0.5, 1.0 - 0.5]))


def test_a2c_bootstraps_the_episode_end_inside_a_rollout(monkeypatch):
    """n_steps=7 over 25-step episodes: the episode end falls inside a rollout; the
    advantages A2C computes equal a hand computation from the recorded trace, where the
    last step of an episode bootstraps from V(its real final obs), not the next reset's."""
    import copy

    import sim
    import agents.learners.a2c as a2c_mod

    B, N, T, G, LAM = 2, 3, 7, 0.95, 0.9
    env = sim.make_env("cooperative_navigation", n_envs=B, n_agents=N, generator=torch.Generator().manual_seed(0))
    L = make_learner("a2c", N, env.obs_dim, {"n_steps": T, "gamma": G, "gae_lambda": LAM, "normalize_advantages": False},
                     n_envs=B, generator=torch.Generator().manual_seed(1))
    advs, critics, trace = [], [], []
    real_gae, real_update = a2c_mod.gae, L.update
    monkeypatch.setattr(a2c_mod, "gae", lambda *a: advs.append(real_gae(*a)) or advs[-1])
    monkeypatch.setattr(L, "update", lambda: critics.append(copy.deepcopy(L.critic)) or real_update())
    obs = env.reset(seed=0)
    for _ in range(2):
        for _t in range(env.max_cycles):
            a = L.act(obs)
            nobs, r, done, info = env.step(a)
            L.observe(obs, a, r, nobs, done, info["terminated"])
            trace.append((obs, r, nobs, bool(done.all())))
            obs = nobs
        obs = env.reset()
    assert len(advs) == 7 and [i for i, s in enumerate(trace) if s[3]] == [24, 49]
    for u, adv in enumerate(advs):
        seg = trace[u * T:(u + 1) * T]
        with torch.no_grad():
            V = [critics[u](o).squeeze(-1) for o, _, _, _ in seg]
            Vn = [critics[u](no).squeeze(-1) for _, _, no, _ in seg]
        for t in range(T):
            want, coef = torch.zeros(B, N), 1.0
            for k in range(t, T):
                want = want + coef * (seg[k][1] + G * Vn[k] - V[k])
                if seg[k][3]:
                    break
                coef *= G * LAM
            torch.testing.assert_close(adv[t], want, rtol=1e-5, atol=1e-5)
