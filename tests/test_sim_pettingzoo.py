"""sim.parallel_env passes PettingZoo's own API and seed tests, and matches mpe2's parallel_env."""

import numpy as np
import pytest
from mpe2 import simple_spread_v3, simple_tag_v3
from pettingzoo.test import parallel_api_test, parallel_seed_test

import sim
from sim import AttackConfig, BiasAttack

CASES = [
    ("cooperative_navigation", {}),
    ("cooperative_navigation", {"n_agents": 5, "continuous_actions": True}),
    ("predator_prey", {}),
    ("predator_prey", {"continuous_actions": True, "attack": AttackConfig(BiasAttack(), malicious=(0,))}),
]


@pytest.mark.parametrize("name,kwargs", CASES)
def test_parallel_api(name, kwargs):
    parallel_api_test(sim.parallel_env(name, **kwargs), num_cycles=300)


@pytest.mark.parametrize("name,kwargs", CASES)
def test_parallel_seed(name, kwargs):
    parallel_seed_test(lambda: sim.parallel_env(name, **kwargs), num_cycles=200)


@pytest.mark.parametrize("name", ["cooperative_navigation", "predator_prey"])
def test_spaces_and_names_match_mpe2(name):
    ours = sim.parallel_env(name)
    ref = (simple_spread_v3 if name == "cooperative_navigation" else simple_tag_v3).parallel_env()
    ref.reset(seed=0)
    ours.reset(seed=0)
    assert ours.possible_agents == ref.possible_agents
    for a in ref.possible_agents:
        assert ours.observation_space(a).shape == ref.observation_space(a).shape
        assert ours.action_space(a) == ref.action_space(a)
    assert ours.state().shape == ref.state().shape


def test_truncation_infos_and_errors():
    env = sim.parallel_env("cooperative_navigation", max_cycles=3, attack={"model": "bias", "malicious": [2]})
    obs, infos = env.reset(seed=1)
    assert set(obs) == set(env.possible_agents)
    assert [infos[a]["malicious"] for a in env.possible_agents] == [False, False, True]
    assert infos["agent_0"]["attack"].malicious == (2,)
    with pytest.raises(ValueError, match="agent_1"):
        env.step({"agent_0": 0, "agent_2": 0})
    with pytest.raises(ValueError, match="int"):
        env.step({a: 0.5 for a in env.agents})
    for t in range(3):
        obs, rew, term, trunc, info = env.step({a: 1 for a in env.agents})
        assert all(v == (t == 2) for v in trunc.values()) and not any(term.values())
        assert "true_obs" in info["agent_0"] and info["agent_0"]["true_obs"].shape == (18,)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    with pytest.raises(ValueError, match="render_mode"):
        sim.parallel_env("cooperative_navigation", render_mode="human")


def test_same_trajectory_as_mpe2_parallel_env():
    ours = sim.parallel_env("cooperative_navigation")
    ref = simple_spread_v3.parallel_env()
    ref_obs, _ = ref.reset(seed=3)
    ours.reset(seed=3)
    w = ref.unwrapped.world
    obs = ours.vec_env.set_state(
        np.stack([a.state.p_pos for a in w.agents])[None], None, np.stack([lm.state.p_pos for lm in w.landmarks])[None]
    )
    rng = np.random.default_rng(0)
    for _ in range(25):
        acts = {a: int(rng.integers(5)) for a in ref.agents}
        ref_obs, ref_rew, _, ref_trunc, _ = ref.step(acts)
        obs, rew, _, trunc, _ = ours.step(acts)
        for a in acts:
            np.testing.assert_allclose(obs[a], ref_obs[a], atol=1e-5)
            assert abs(rew[a] - ref_rew[a]) < 1e-5
        assert trunc == ref_trunc


def test_reset_and_step_infos_have_the_same_keys():
    # review finding 12: true_obs in reset() infos too (when the comm path is on), never when it is off
    for kwargs, has_true in [({"attack": {"model": "bias", "malicious": [0]}}, True), ({"sensor_noise": 0.1}, True), ({}, False)]:
        env = sim.parallel_env("predator_prey", **kwargs)
        obs, infos = env.reset(seed=0)
        _, _, _, _, step_infos = env.step({a: 0 for a in env.agents})
        for a in env.possible_agents:
            assert set(infos[a]) == set(step_infos[a]), (kwargs, a)
            assert ("true_obs" in infos[a]) == has_true
            if has_true:
                assert infos[a]["true_obs"].shape == obs[a].shape == env.observation_space(a).shape
                honest_prey = a == "agent_0" and "attack" in kwargs  # the prey hears only prey: exact
                assert np.array_equal(infos[a]["true_obs"], obs[a]) == honest_prey, (kwargs, a)
    # at reset, true_obs is the observation of the true state: the clean env's
    env = sim.parallel_env("cooperative_navigation", attack={"model": "bias", "malicious": [1]})
    clean = sim.parallel_env("cooperative_navigation")
    _, infos = env.reset(seed=3)
    clean_obs, _ = clean.reset(seed=3)
    for a in clean_obs:
        np.testing.assert_array_equal(infos[a]["true_obs"], clean_obs[a])
