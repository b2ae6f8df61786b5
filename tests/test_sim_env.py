"""sim.make_env / VecEnv: the contract (shapes, done, info, seeding, errors) and the comm path."""

import numpy as np
import pytest
import torch

import sim
from sim import AttackConfig, BiasAttack, ReplacementAttack, make_env


@pytest.mark.parametrize(
    "name,n,obs_dims",
    [
        ("cooperative_navigation", 3, (18,) * 3),
        ("cooperative_navigation", 9, (54,) * 9),
        ("predator_prey", 4, (16, 16, 16, 14)),
    ],
)
def test_contract_shapes_and_episode_end(name, n, obs_dims):
    env = make_env(name, n_envs=5, n_agents=n, max_cycles=4)
    assert (env.n_envs, env.n_agents, env.n_actions, env.max_cycles) == (5, n, 5, 4)
    assert env.obs_dims == obs_dims and env.obs_dim == max(obs_dims)
    obs = env.reset(seed=1)
    assert obs.shape == (5, n, env.obs_dim) and obs.dtype == torch.float32
    g = torch.Generator().manual_seed(0)
    for t in range(4):
        obs, rew, done, info = env.step(torch.randint(0, 5, (5, n), generator=g))
        assert obs.shape == (5, n, env.obs_dim)
        assert rew.shape == (5, n) and rew.dtype == torch.float32
        assert done.shape == (5,) and done.dtype == torch.bool
        assert done.all().item() == (t == 3)
        assert info["malicious"].shape == (5, n) and not info["malicious"].any()
        assert info["true_obs"].shape == obs.shape and torch.equal(info["true_obs"], obs)
        assert info["collisions"].shape == (5, n)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(torch.zeros(5, n, dtype=torch.int64))
    env.reset()
    env.step(torch.zeros(5, n, dtype=torch.int64))


def test_predator_prey_names_and_padding():
    env = make_env("predator_prey", n_envs=2)
    assert env.agent_names == ("adversary_0", "adversary_1", "adversary_2", "agent_0")
    obs = env.reset(seed=0)
    assert (obs[:, 3, 14:] == 0).all()
    with pytest.raises(ValueError, match="num_adversaries"):
        make_env("predator_prey", n_agents=5, num_adversaries=2)
    assert make_env("predator_prey", n_agents=6, num_good=2).agent_names[-2:] == ("agent_0", "agent_1")


def test_seeding_is_reproducible_and_explicit():
    a = make_env("cooperative_navigation", n_envs=3)
    b = make_env("cooperative_navigation", n_envs=3)
    torch.testing.assert_close(a.reset(seed=7), b.reset(seed=7))
    assert not torch.equal(a.reset(seed=7), a.reset(seed=8))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    c = make_env("cooperative_navigation", n_envs=3, generator=g1)
    d = make_env("cooperative_navigation", n_envs=3, generator=g2)
    torch.testing.assert_close(c.reset(), d.reset())


def test_bad_inputs_give_clear_errors():
    env = make_env("cooperative_navigation", n_envs=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\[0, 5\)"):
        env.step(torch.full((2, 3), 5))
    with pytest.raises(ValueError, match="int"):
        env.step(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="B, N"):
        env.step(torch.zeros(3, 3, dtype=torch.int64))
    cont = make_env("cooperative_navigation", n_envs=2, continuous_actions=True)
    cont.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        cont.step(torch.full((2, 3, 5), float("nan")))
    # out-of-range continuous actions are clipped to [0, 1], as mpe2's wrapper does
    o1 = cont.step(torch.full((2, 3, 5), 3.0))[0]
    cont.reset(seed=0)
    o2 = cont.step(torch.ones(2, 3, 5))[0]
    torch.testing.assert_close(o1, o2)
    with pytest.raises(ValueError, match="unknown scenario"):
        make_env("nope")
    with pytest.raises(TypeError, match="local_ratoi"):
        make_env("cooperative_navigation", local_ratoi=0.2)
    with pytest.raises(ValueError, match="local_ratio"):
        make_env("cooperative_navigation", local_ratio=2.0)
    with pytest.raises(ValueError, match="sensor_noise"):
        make_env("cooperative_navigation", sensor_noise=-1.0)
    with pytest.raises(ValueError, match="out of range"):
        make_env("cooperative_navigation", attack=AttackConfig(BiasAttack(), malicious=(5,)))
    with pytest.raises(ValueError, match="NaN"):
        env.set_state(torch.full((2, 3, 2), float("nan")))


def test_numpy_actions_accepted():
    env = make_env("cooperative_navigation", n_envs=2)
    env.reset(seed=0)
    obs, *_ = env.step(np.zeros((2, 3), dtype=np.int64))
    assert obs.shape == (2, 3, 18)


def test_attack_corrupts_obs_liars_only_in_info():
    cfg = AttackConfig(BiasAttack(mu=5.0, sigma=1.0), malicious=(1,))
    env = make_env("cooperative_navigation", n_envs=4, n_agents=3, attack=cfg)
    clean = make_env("cooperative_navigation", n_envs=4, n_agents=3)
    obs = env.reset(seed=0)
    clean_obs = clean.reset(seed=0)
    torch.testing.assert_close(env.agent_pos, clean.agent_pos)
    a = torch.zeros(4, 3, dtype=torch.int64)
    obs, rew, _, info = env.step(a)
    clean_obs, clean_rew, _, _ = clean.step(a)
    # same physics and rewards; true_obs equals the clean obs
    torch.testing.assert_close(rew, clean_rew)
    torch.testing.assert_close(info["true_obs"], clean_obs)
    # own vel/pos are true; relative positions are shifted by the mean of the bias (1 of 3 reporters lies)
    torch.testing.assert_close(obs[..., :4], clean_obs[..., :4])
    shift = (obs[..., 4:14] - clean_obs[..., 4:14]).mean()
    assert 5.0 / 3 - 0.5 < shift.item() < 5.0 / 3 + 0.5
    # comm slots stay zero; liars visible in info only
    assert (obs[..., 14:] == 0).all()
    assert info["malicious"][:, 1].all() and not info["malicious"][:, [0, 2]].any()
    assert info["attack"] is cfg


def test_fraction_draws_liars_per_env_from_the_swarm():
    cfg = AttackConfig(ReplacementAttack(), fraction=0.5)
    env = make_env("predator_prey", n_envs=64, attack=cfg)
    env.reset(seed=0)
    m = env.malicious
    assert (m.sum(1) == 2).all()  # floor(0.5 * 3 predators + 0.5) = 2
    assert not m[:, 3].any()  # the prey is not in the swarm
    assert len({tuple(r.tolist()) for r in m}) > 1  # drawn per env


def test_sensor_noise_without_attack_and_custom_fusion():
    calls = []

    class OwnOnly:
        def __call__(self, own, reports, mask):
            calls.append(reports.shape)
            return own

        def reset(self, env_mask=None):
            calls.append("reset")

    env = make_env("predator_prey", n_envs=2, sensor_noise=0.1, fusion=OwnOnly())
    env.reset(seed=0)
    _, _, _, info = env.step(torch.zeros(2, 4, dtype=torch.int64))
    assert "reset" in calls and (2, 3, 6, 2) in calls  # fusion serves the 3 predators
    diff = (info["true_obs"] - env._observe()[0]).abs()
    assert diff[..., 4:].max() > 0  # noisy relative positions
    assert diff[..., :4].max() == 0  # own state true


def test_device_and_dtype_honoured():
    env = make_env("cooperative_navigation", n_envs=2, device="cpu", dtype=torch.float64)
    obs = env.reset(seed=0)
    assert obs.dtype == torch.float64 and obs.device.type == "cpu"
    assert env.device == torch.device("cpu")


def test_exports():
    assert callable(sim.make_env) and callable(sim.apply_attack)
    assert set(sim.SCENARIO_NAMES) == {"cooperative_navigation", "predator_prey"}


def test_predator_prey_reports_stay_within_teams():
    # a lying predator corrupts the predators' estimates only; the prey hears only prey
    cfg = AttackConfig(ReplacementAttack(value=(5.0, 5.0)), malicious=(0,))
    env = make_env("predator_prey", n_envs=3, attack=cfg)
    env.reset(seed=0)
    obs, _, _, info = env.step(torch.zeros(3, 4, dtype=torch.int64))
    true_obs = info["true_obs"]
    torch.testing.assert_close(obs[:, 3], true_obs[:, 3])  # prey: exact
    # predators: every entity estimate is the mean of 3 reports, one of them (5, 5)
    ent = torch.cat([env.agent_pos, env.landmark_pos], dim=1)  # (B, E, 2)
    expect = (2 * ent + 5.0) / 3  # (B, E, 2)
    rel_obstacles = obs[:, :3, 4:8].reshape(3, 3, 2, 2)
    torch.testing.assert_close(rel_obstacles, expect[:, None, 4:] - env.agent_pos[:, :3, None], atol=1e-5, rtol=0)


# --- review findings ------------------------------------------------------------------------------
def test_attack_vectors_must_be_2d_and_name_the_field():
    # finding 2: wrong-length vectors fail when the env is built, naming attack.<field>
    from sim import CollusionAttack, OnOffAttack, SelfPositionLie

    for model, field in [
        (ReplacementAttack(value=(1.0, 2.0, 3.0)), r"attack\.value"),
        (SelfPositionLie(offset=(1.0,)), r"attack\.offset"),
        (CollusionAttack(direction=(1.0, 0.0, 0.0)), r"attack\.direction"),
        (OnOffAttack(inner=ReplacementAttack(value=(1.0,))), r"attack\.inner\.value"),
    ]:
        with pytest.raises(ValueError, match=field):
            make_env("cooperative_navigation", attack=AttackConfig(model, malicious=(0,)))


def test_stealthy_without_any_spread_is_an_error():
    # finding 3: StealthyAttack() with noise-free sensors would shift by z * 0 = nothing
    from sim import StealthyAttack

    with pytest.raises(ValueError, match=r"attack\.spread_floor.*sensor_noise"):
        make_env("cooperative_navigation", attack=AttackConfig(StealthyAttack(), malicious=(0,)))
    from sim import OnOffAttack

    with pytest.raises(ValueError, match=r"attack\.inner\.spread_floor"):
        make_env("cooperative_navigation", attack=AttackConfig(OnOffAttack(inner=StealthyAttack()), malicious=(0,)))
    # either a floor or sensor noise gives it something to scale
    for kw in (dict(attack=AttackConfig(StealthyAttack(spread_floor=0.05), malicious=(0,))),
               dict(attack=AttackConfig(StealthyAttack(), malicious=(0,)), sensor_noise=0.05)):
        env = make_env("cooperative_navigation", n_envs=4, **kw)
        env.reset(seed=0)
        obs, _, _, info = env.step(torch.zeros(4, 3, dtype=torch.int64))
        assert (obs - info["true_obs"]).abs().max() > 1e-3


def test_attack_does_not_change_episode_starts():
    # finding 4: states and comm (liars, noise, attack draws) use separate generators
    attacked = make_env("predator_prey", n_envs=4, sensor_noise=0.05,
                        attack=AttackConfig(BiasAttack(), fraction=0.5))
    clean = make_env("predator_prey", n_envs=4)
    g = torch.Generator().manual_seed(0)
    for ep in range(4):
        seed = 11 if ep == 0 else None
        attacked.reset(seed=seed)
        clean.reset(seed=seed)
        assert torch.equal(attacked.agent_pos, clean.agent_pos), ep
        assert torch.equal(attacked.landmark_pos, clean.landmark_pos), ep
        for _ in range(25):
            a = torch.randint(0, 5, (4, 4), generator=g)
            attacked.step(a)
            clean.step(a)
    # the comm stream is reproducible too: same seed, same liars and observations
    other = make_env("predator_prey", n_envs=4, sensor_noise=0.05, attack=AttackConfig(BiasAttack(), fraction=0.5))
    o1, o2 = attacked.reset(seed=5), other.reset(seed=5)
    assert torch.equal(o1, o2) and torch.equal(attacked.malicious, other.malicious)
    assert not torch.equal(o1, attacked.reset(seed=6))
    # a user generator gives the same starts with and without an attack as well
    a = make_env("cooperative_navigation", n_envs=2, generator=torch.Generator().manual_seed(3),
                 attack=AttackConfig(BiasAttack(), fraction=0.4), sensor_noise=0.1)
    c = make_env("cooperative_navigation", n_envs=2, generator=torch.Generator().manual_seed(3))
    for _ in range(3):
        a.reset(), c.reset()
        assert torch.equal(a.agent_pos, c.agent_pos)


def test_set_state_without_landmarks_from_numpy():
    # finding 5: L = 0 (predator-prey without obstacles) from numpy arrays
    env = make_env("predator_prey", n_envs=2, num_obstacles=0)
    obs = env.set_state(np.zeros((2, 4, 2)), None, np.zeros((2, 0, 2)))
    assert obs.shape == (2, 4, env.obs_dim)
    env.step(np.zeros((2, 4), dtype=np.int64))


@pytest.mark.parametrize("dt", [np.uint8, np.int8, np.int16, np.int32, np.int64])
def test_any_int_action_dtype(dt):
    # finding 6: uint8 indexed as a boolean mask before
    env = make_env("cooperative_navigation", n_envs=2)
    ref = make_env("cooperative_navigation", n_envs=2)
    env.reset(seed=0), ref.reset(seed=0)
    a = np.array([[0, 1, 2], [3, 4, 0]])
    torch.testing.assert_close(env.step(a.astype(dt))[0], ref.step(torch.as_tensor(a))[0])


def test_non_finite_fusion_output_is_an_error_naming_the_fusion():
    # finding 7
    class Broken:
        def __call__(self, own, reports, mask):
            out = reports.clone()
            out[0, 0, 0, 0] = float("nan")
            return out

    env = make_env("cooperative_navigation", n_envs=2, sensor_noise=0.1, fusion=Broken())
    with pytest.raises(ValueError, match="Broken.*NaN or inf"):
        env.reset(seed=0)
    env = make_env("cooperative_navigation", n_envs=2, sensor_noise=0.1, fusion=lambda o, r, m: r * float("inf"))
    with pytest.raises(ValueError, match="fusion <lambda>"):
        env.reset(seed=0)

    def expanded_nan(own, reports, mask):  # a broadcast view (like MeanFusion's) with one bad env
        mean = reports.mean(dim=1, keepdim=True).clone()
        mean[1, 0, 2, 1] = float("nan")
        return mean.expand_as(reports)

    env = make_env("cooperative_navigation", n_envs=2, sensor_noise=0.1, fusion=expanded_nan)
    with pytest.raises(ValueError, match="fusion expanded_nan"):
        env.reset(seed=0)


def test_info_malicious_is_a_copy():
    # finding 8
    env = make_env("cooperative_navigation", n_envs=2, attack=AttackConfig(BiasAttack(), malicious=(1,)))
    env.reset(seed=0)
    _, _, _, info = env.step(torch.zeros(2, 3, dtype=torch.int64))
    info["malicious"][:] = False
    assert env.malicious[:, 1].all()
    _, _, _, info = env.step(torch.zeros(2, 3, dtype=torch.int64))
    assert info["malicious"][:, 1].all()


def test_minor_validation():
    # finding 10: prey cannot be liars; float32/float64 only; bounded n_agents
    with pytest.raises(ValueError, match=r"agent 3 \(agent_0\) is not in the reporting swarm"):
        make_env("predator_prey", attack=AttackConfig(BiasAttack(), malicious=(3,)))
    make_env("predator_prey", attack=AttackConfig(BiasAttack(), malicious=(np.int64(2),)))
    for dt in (torch.bfloat16, torch.float16, torch.int64, "float32"):
        with pytest.raises(ValueError, match="float32 or torch.float64"):
            make_env("cooperative_navigation", dtype=dt)
    with pytest.raises(ValueError, match="MAX_AGENTS"):
        make_env("cooperative_navigation", n_agents=10**6)
    with pytest.raises(ValueError, match="MAX_AGENTS"):
        make_env("predator_prey", n_agents=10**6)
    with pytest.raises(ValueError, match="MAX_LANDMARKS"):
        make_env("predator_prey", num_obstacles=10**6)
    from sim.scenarios import MAX_AGENTS

    assert make_env("cooperative_navigation", n_agents=MAX_AGENTS).n_agents == MAX_AGENTS


def test_generator_device_must_match_env_device():
    # finding 11 (the device comparison itself, then a real mismatch where a GPU exists)
    from sim.env import _same_device

    assert _same_device("cpu", torch.device("cpu"))
    assert not _same_device("cpu", "cuda:0") and not _same_device("cuda:0", "cuda:1")
    assert _same_device("cuda:1", torch.device("cuda", 1))
    with pytest.raises(TypeError, match="comm_generator"):
        make_env("cooperative_navigation", comm_generator=np.random.default_rng(0))
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="generator is on cpu"):
            make_env("cooperative_navigation", device="cuda", generator=torch.Generator())
        with pytest.raises(ValueError, match="generator is on cuda"):
            make_env("cooperative_navigation", generator=torch.Generator(device="cuda"))


def test_designated_local_reward():
    """local_reward="designated": agent i also pays its distance to landmark i; the default is mpe2's."""
    agents = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])
    landmarks = torch.tensor([[[0.0, 1.0], [1.0, 0.0]]])
    plain = make_env("cooperative_navigation", n_envs=1, n_agents=2)
    des = make_env("cooperative_navigation", n_envs=1, n_agents=2, local_reward="designated")
    # global: landmark 0 is 1 from agent 0, landmark 1 is on agent 1 -> -1; no collisions
    assert plain.scenario.reward(agents, landmarks)[0].tolist() == [[-0.5, -0.5]]
    assert des.scenario.reward(agents, landmarks)[0].tolist() == [[-1.0, -0.5]]
    # the same landmarks in the other order: the global reward is the same, the designated one is not
    swapped = landmarks.flip(1)
    assert plain.scenario.reward(agents, swapped)[0].tolist() == [[-0.5, -0.5]]
    r = des.scenario.reward(agents, swapped)[0]
    assert r[0].tolist() == pytest.approx([-1.0, -0.5 - 0.5 * 2**0.5])
    with pytest.raises(ValueError, match="local_reward must be one of"):
        make_env("cooperative_navigation", n_envs=1, n_agents=2, local_reward="nearest")
