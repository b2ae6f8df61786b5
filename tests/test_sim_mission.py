"""sim.mission: every shipped scenario file loads and runs; bad files name the bad field."""

from pathlib import Path

import pytest
import torch

from sim.attacks import AttackConfig, BiasAttack, CollusionAttack, OnOffAttack
from sim.mission import MissionFileError, load_mission

FILES = sorted((Path(__file__).resolve().parents[1] / "mission_files").glob("*.toml"))


def test_there_are_scenario_files():
    assert len(FILES) >= 5


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_shipped_files_load_and_run(path):
    m = load_mission(path)
    env = m.make_env(n_envs=2)
    obs = env.reset(seed=m.seed)
    assert obs.shape == (2, m.n_agents, env.obs_dim)
    obs, rew, done, info = env.step(torch.zeros(2, m.n_agents, dtype=torch.int64))
    assert torch.isfinite(obs).all() and torch.isfinite(rew).all()
    if m.attack is not None and m.attack.malicious is not None:
        assert info["malicious"][:, list(m.attack.malicious)].all()
    pz = m.parallel_env()
    o, _ = pz.reset(seed=0)
    assert set(o) == set(pz.possible_agents)


def test_paper_file_contents():
    m = load_mission(next(p for p in FILES if p.name == "coop_nav_n9_bias_paper.toml"))
    assert (m.scenario, m.n_agents, m.max_cycles) == ("cooperative_navigation", 9, 25)
    assert m.attack == AttackConfig(BiasAttack(mu=500.0, sigma=1000.0), malicious=(0, 1, 2))
    m = load_mission(next(p for p in FILES if p.name == "coop_nav_n3_fixed_landmarks_onoff.toml"))
    assert m.attack.model == OnOffAttack(inner=CollusionAttack(magnitude=0.5, direction=(1.0, 0.0)), on_steps=5, off_steps=5)
    env = m.make_env(n_envs=3)
    env.reset(seed=1)
    torch.testing.assert_close(env.landmark_pos, torch.tensor(m.landmarks).expand(3, 3, 2))
    pz = m.parallel_env()
    pz.reset(seed=2)
    torch.testing.assert_close(pz.vec_env.landmark_pos[0], torch.tensor(m.landmarks))


def _write(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


GOOD = '[mission]\nscenario = "cooperative_navigation"\n'


@pytest.mark.parametrize(
    "text,field",
    [
        ('[mision]\nscenario = "x"\n', "mision"),
        ("[scenario]\nlocal_ratio = 0.5\n", "mission: missing"),
        ('[mission]\nscenario = "spread"\n', "mission.scenario"),
        (GOOD + "n_agents = 'nine'\n", "mission.n_agents"),
        (GOOD + "n_agent = 3\n", "mission.n_agent"),
        (GOOD + "max_cycles = 0\n", "mission.max_cycles"),
        (GOOD + "sensor_noise = -0.1\n", "mission.sensor_noise"),
        (GOOD + "continuous_actions = 1\n", "mission.continuous_actions"),
        (GOOD + "[scenario]\nlocal_ratio = 1.5\n", "scenario.local_ratio"),
        (GOOD + "[scenario]\nnum_good = 2\n", "scenario.num_good"),
        ('[mission]\nscenario = "predator_prey"\nn_agents = 1\n', "mission.n_agents"),
        ('[mission]\nscenario = "predator_prey"\n[scenario]\nnum_obstacles = -1\n', "scenario.num_obstacles"),
        (GOOD + "[world]\nlandmarks = [[0, 0]]\n", "world.landmarks"),
        (GOOD + "[world]\nlandmarks = [[0, 0], [1, 1], [2]]\n", "world.landmarks[2]"),
        (GOOD + "[world]\nobstacles = []\n", "world.obstacles"),
        (GOOD + '[attack]\nmodel = "bias"\nmu = 1.0\n', "exactly one"),
        (GOOD + '[attack]\nmodel = "bias"\nmuu = 1.0\nfraction = 0.3\n', "attack.muu"),
        (GOOD + '[attack]\nmodel = "bias"\nsigma = -1.0\nfraction = 0.3\n', "sigma"),
        (GOOD + '[attack]\nmodel = "lie"\nfraction = 0.3\n', "attack.model"),
        (GOOD + '[attack]\nmodel = "bias"\nmalicious = [7]\n', "attack.malicious"),
        (GOOD + '[attack]\nmodel = "on_off"\nfraction = 0.3\n[attack.inner]\nmodel = "bias"\nmu = "x"\n', "BiasAttack.mu"),
        ("[mission\n", "TOML syntax error"),
    ],
)
def test_bad_files_name_the_field(tmp_path, text, field):
    p = _write(tmp_path, text)
    with pytest.raises(MissionFileError) as exc:
        load_mission(p)
    msg = str(exc.value)
    assert msg.startswith(str(p)) and field in msg, msg


def test_missing_file(tmp_path):
    with pytest.raises(MissionFileError, match="cannot read"):
        load_mission(tmp_path / "nope.toml")


def test_predator_prey_n_agents_sets_adversaries(tmp_path):
    p = _write(tmp_path, '[mission]\nscenario = "predator_prey"\nn_agents = 6\n[scenario]\nnum_good = 2\n')
    m = load_mission(p)
    env = m.make_env()
    assert env.agent_names == ("adversary_0", "adversary_1", "adversary_2", "adversary_3", "agent_0", "agent_1")


# --- review findings ------------------------------------------------------------------------------
PP = '[mission]\nscenario = "predator_prey"\nn_agents = 4\n'


@pytest.mark.parametrize(
    "text,field",
    [
        # finding 2: vectors must be 2-D, caught at load time with the file and field
        (GOOD + '[attack]\nmodel = "replacement"\nvalue = [1.0, 2.0, 3.0]\nmalicious = [0]\n', "attack.value has 3 coordinates"),
        (GOOD + '[attack]\nmodel = "self_position"\noffset = [1.0]\nmalicious = [0]\n', "attack.offset has 1 coordinates"),
        (GOOD + '[attack]\nmodel = "colluding"\ndirection = [1.0, 0.0, 0.0]\nmalicious = [0]\n', "attack.direction has 3"),
        (GOOD + '[attack]\nmodel = "on_off"\nmalicious = [0]\n[attack.inner]\nmodel = "replacement"\nvalue = [1.0]\n',
         "attack.inner.value has 1"),
        # finding 10: only the swarm (predators) reports; values must be finite and bounded
        (PP + '[attack]\nmodel = "bias"\nmalicious = [3]\n', "attack.malicious: agent 3 (agent_0) is not in the reporting swarm"),
        (GOOD + '[attack]\nmodel = "bias"\nmu = 1e308\nsigma = 1e308\nmalicious = [0]\n', "MAX_ATTACK_ABS"),
        (GOOD + "n_agents = 5000\n", "mission.n_agents must be <= 1024"),
        (GOOD + '[attack]\nmodel = "replacement"\ndistribution = "cauchy"\nmalicious = [0]\n', "distribution must be one of"),
    ],
)
def test_more_bad_files_name_the_field(tmp_path, text, field):
    p = _write(tmp_path, text)
    with pytest.raises(MissionFileError) as exc:
        load_mission(p)
    msg = str(exc.value)
    assert msg.startswith(str(p)) and field in msg, msg


def test_utf8_bom_is_accepted(tmp_path):
    # finding 10: files saved by Windows editors start with a byte-order mark
    p = tmp_path / "bom.toml"
    p.write_bytes(b"\xef\xbb\xbf" + (GOOD + "n_agents = 4\n").encode())
    assert load_mission(p).n_agents == 4


def test_file_seed_is_applied(tmp_path):
    # finding 9: Mission.make_env()/parallel_env() use the file's seed
    p = _write(tmp_path, GOOD + 'seed = 1234\nsensor_noise = 0.05\n[attack]\nmodel = "bias"\nfraction = 0.34\n')
    m = load_mission(p)
    ref = m.make_env(n_envs=3, generator=torch.Generator())  # caller's generator wins
    expect = ref.reset(seed=1234)
    torch.testing.assert_close(m.make_env(n_envs=3).reset(), expect, rtol=0, atol=0)
    a, b = m.parallel_env(), m.parallel_env()
    oa, _ = a.reset()
    ob, _ = b.reset()
    ref_pz = m.parallel_env(generator=torch.Generator())
    oref, _ = ref_pz.reset(seed=1234)
    for agent in oa:
        assert (oa[agent] == ob[agent]).all() and (oa[agent] == oref[agent]).all()


def test_env_level_errors_name_the_file(tmp_path):
    # finding 3 from a file: a stealthy attack with exact sensors would do nothing
    p = _write(tmp_path, GOOD + '[attack]\nmodel = "stealthy"\nmalicious = [0]\n')
    m = load_mission(p)  # the SITL may add its own peer noise, so the file itself loads
    with pytest.raises(MissionFileError, match=r"bad\.toml: attack\.spread_floor"):
        m.make_env()
    with pytest.raises(MissionFileError, match=r"bad\.toml: attack\.spread_floor"):
        m.parallel_env()
    assert m.make_env(sensor_noise=0.1).sensor_noise == 0.1
