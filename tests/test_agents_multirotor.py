"""Learning in multirotor dynamics, checkpoint format v2 (and v1 still loading), the Policy API the
bridge calls (observation builder, velocity setpoints), the shipped policies and the export.

Training runs are real but short (quick sizes): they check that every learner trains in the
multirotor world with its action kind and writes a v2 checkpoint that acts like the learner.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import sim
from agents.checkpoint import (
    CheckpointError,
    load_policy,
    read_checkpoint,
    resolve_policy,
    save_checkpoint,
    shipped_names,
    shipped_policies,
)
from agents.learners import ActionSpace, make_learner
from agents.networks import AgentMLP
from agents.policies import GoToLandmarkPolicy, ObservationBuilder, greedy_assignment
from agents.train import TrainConfig, evaluate, train

QUICK = {"batch_size": 64, "update_every": 8, "learning_starts": 256}
CASES = {  # algo -> (actions resolved by "auto", n_envs)
    "a2c": ("discrete", 8),
    "ddpg": ("continuous", 8),
    "maddpg": ("continuous", 8),
    "resilient": ("continuous", 8),
}


@pytest.mark.parametrize("algo", list(CASES))
def test_learner_trains_in_multirotor(tmp_path, algo):
    kind, B = CASES[algo]
    cfg = TrainConfig(dynamics="multirotor", algo=algo, agents=3, episodes=32, n_envs=B, seed=0, out_dir=str(tmp_path),
                      run_name=algo, progress=False, checkpoint_every=16, tensorboard=False,
                      algo_params={} if algo == "a2c" else QUICK, attack="bias" if algo == "resilient" else "none",
                      malicious=1 if algo == "resilient" else 0, sensor_noise=0.05 if algo == "resilient" else 0.0)
    assert cfg.actions == kind and cfg.max_cycles == 60 and cfg.dynamics_params["max_speed_m_s"] == 5.0
    run = train(cfg)
    recorded = json.loads((run / "config.json").read_text())["train"]
    assert recorded["dynamics"] == "multirotor" and recorded["actions"] == kind and recorded["dynamics_params"]["tau_s"] == 0.5
    summary = json.loads((run / "summary.json").read_text())
    assert summary["updates"] > 0 and math.isfinite(summary["reward_mean"])
    ck = read_checkpoint(run)
    assert ck["version"] == 2 and ck["dynamics"]["kind"] == "multirotor" and ck["meta"]["dynamics"] == "multirotor"
    assert ck["actions"]["kind"] == ("velocity_setpoint" if kind == "continuous" else "discrete5")
    assert (run / "checkpoints" / "policy_ep16.pt").is_file()
    res = evaluate(run, episodes=16, seed=3, references=("random", "hover", "scripted_greedy"))
    for key in ("reward", "random_reward", "hover_reward", "scripted_greedy_reward", "final_coverage_m"):
        assert math.isfinite(res[key]), key
    # the scripted reference flies to the landmarks: far better than hovering
    assert res["scripted_greedy_reward"] > res["hover_reward"] + 10, res


def test_multirotor_config_validated_up_front():
    with pytest.raises(ValueError, match="a2c supports discrete actions only"):
        TrainConfig(dynamics="multirotor", algo="a2c", actions="continuous")
    with pytest.raises(ValueError, match="needs dynamics='multirotor'"):
        TrainConfig(actions="continuous")
    with pytest.raises(ValueError, match="need dynamics='multirotor'"):
        TrainConfig(dynamics_params={"tau_s": 1.0})
    with pytest.raises(ValueError, match="dynamics_params: MultirotorConfig: unknown field"):
        TrainConfig(dynamics="multirotor", dynamics_params={"tau": 1.0})
    with pytest.raises(ValueError, match="MultirotorConfig.max_speed_m_s"):
        TrainConfig(dynamics="multirotor", dynamics_params={"max_speed_m_s": -1})
    with pytest.raises(ValueError, match="TrainConfig.dynamics must be one of"):
        TrainConfig(dynamics="quad")
    # mpe runs keep their old resolved config (max_cycles 25, discrete)
    old = TrainConfig()
    assert (old.max_cycles, old.actions, old.dynamics, old.dynamics_params) == (25, "discrete", "mpe", {})
    assert TrainConfig.from_dict(old.to_dict()) == old


def test_cli_train_multirotor_flags(tmp_path):
    out = subprocess.run([sys.executable, "-m", "bridge.cli", "train", "--dynamics", "multirotor", "--dynamics-param", "tau_s=0",
                          "--out", str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 2 and "MultirotorConfig.tau_s" in out.stderr


# ---- checkpoint v2 / v1 ---------------------------------------------------------------------------


def test_checkpoint_v2_round_trip(tmp_path):
    spec = ActionSpace(kind="continuous", dim=2, high=5.0)
    learner = make_learner("maddpg", 3, 18, {}, generator=torch.Generator().manual_seed(0), actions=spec)
    mr = sim.physics.MultirotorConfig(max_speed_m_s=5.0, world_scale_m=10.0)
    path = save_checkpoint(tmp_path / "p.pt", learner, {"scenario": "cooperative_navigation", "algo": "maddpg"}, dynamics=mr)
    raw = torch.load(path, weights_only=True)  # plain types only
    assert raw["version"] == 2 and raw["actions"]["high"] == 5.0 and raw["dynamics"]["tau_s"] == 0.5
    assert raw["observation"]["layout"][2] == ["landmark_rel", 6] and raw["observation"]["world_scale_m"] == 10.0
    pol = load_policy(path)
    obs = torch.randn(11, 3, 18, generator=torch.Generator().manual_seed(1))
    assert torch.equal(pol.act(obs), learner.greedy(obs))
    assert pol.continuous and pol.world_scale_m == 10.0 and pol.control_dt_s == 0.1
    a = pol.act(obs)
    assert a.abs().max() <= 5.0
    vne = pol.velocity_setpoints(obs)  # (north, east) = (y, x)
    assert torch.equal(vne[..., 0], a[..., 1]) and torch.equal(vne[..., 1], a[..., 0])
    bad = obs.clone()
    bad[0, 1, 4] = float("nan")
    assert torch.equal(pol.act(bad)[0, 1], torch.zeros(2)) and pol.nonfinite_rows == 1
    with pytest.raises(ValueError, match="trained at world_scale_m=10.0"):
        pol.velocity_setpoints(obs, world_scale_m=2.0)
    with pytest.raises(ValueError, match="deterministic"):
        pol.act(obs, generator=torch.Generator())


def _v1_checkpoint(tmp_path, n=2):
    """A version-1 file exactly as the old code wrote it."""
    net = AgentMLP(n, 6 * n, 5, generator=torch.Generator().manual_seed(4))
    ck = {"format": "swarmguard.policy", "version": 1,
          "arch": {"kind": "agent_mlp", **net.arch(), "activation": "relu"},
          "actor": {k: v.detach().clone() for k, v in net.state_dict().items()}, "actions": "discrete5",
          "meta": {"algo": "a2c", "scenario": "cooperative_navigation", "train_config": {"agents": n, "scenario_params": {}}}}
    path = tmp_path / "v1.pt"
    torch.save(ck, path)
    return path, net


def test_checkpoint_v1_still_loads(tmp_path):
    path, net = _v1_checkpoint(tmp_path)
    ck = read_checkpoint(path)
    assert ck["version"] == 1 and ck["actions"] == {"kind": "discrete5"} and ck["dynamics"] == {"kind": "mpe"}
    pol = load_policy(path)
    obs = torch.randn(5, 2, 12, generator=torch.Generator().manual_seed(2))
    assert torch.equal(pol.act(obs), net(obs).argmax(-1))
    assert pol.world_scale_m is None and not pol.continuous
    with pytest.raises(ValueError, match="needs world_scale_m"):
        pol.velocity_setpoints(obs)
    # mpe: the velocity one mpe2 step gives, v' = 0.75 v + 0.5 dir units/s, in m/s (north, east)
    vne = pol.velocity_setpoints(obs, world_scale_m=2.0)
    dirs = torch.tensor(sim.scenarios.DISCRETE_DIRECTIONS)[pol.act(obs)]
    en = (0.75 * obs[..., 0:2] + 0.5 * dirs) * 2.0
    assert torch.allclose(vne, en.flip(-1), atol=1e-6)


def test_bad_checkpoints(tmp_path):
    path, _ = _v1_checkpoint(tmp_path)
    ck = torch.load(path, weights_only=True)
    for mutate, msg in ((lambda c: c.update(version=3), "version 3"),
                        (lambda c: c.update(version=2, actions={"kind": "velocity_setpoint", "dim": 2, "high": 5.0}), "velocity_setpoint"),
                        (lambda c: c.update(version=2, actions={"kind": "discrete5"}, dynamics={"kind": "warp"}), "dynamics"),
                        (lambda c: c.update(version=2, actions={"kind": "discrete5"},
                                            dynamics={"kind": "multirotor", "tau_s": -1}), "bad multirotor")):
        bad = dict(ck)
        mutate(bad)
        torch.save(bad, tmp_path / "bad.pt")
        with pytest.raises(CheckpointError, match=msg):
            read_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="no shipped policy named 'nope'"):
        resolve_policy("nope")


# ---- the bridge's side: observations from metres -------------------------------------------------


def test_observation_builder_equals_env_observation():
    """Own state + every receiver's estimate in metres NED -> exactly the env's observation."""
    n, B = 4, 3
    env = sim.make_env("cooperative_navigation", n_envs=B, n_agents=n, dynamics="multirotor", continuous_actions=True)
    env.reset(seed=2)
    env.step(torch.full((B, n, 2), 2.0))
    ent = torch.cat([env.agent_pos, env.landmark_pos], 1)  # (B, E, 2) units, x=east y=north
    ned = lambda xy: torch.stack([xy[..., 1], xy[..., 0]], -1) * 10.0  # noqa: E731
    est = ned(ent)[:, None].expand(B, n, 2 * n, 2)
    built = ObservationBuilder(n, 10.0)(ned(env.agent_pos), ned(env.agent_vel), est)
    assert torch.allclose(built, env._observe()[0], atol=1e-5)
    # 3-D NED inputs (down ignored), unbatched
    down = torch.zeros(n, 1)
    one = ObservationBuilder(n, 10.0)(torch.cat([ned(env.agent_pos)[0], down], -1), torch.cat([ned(env.agent_vel)[0], down], -1),
                                      torch.cat([est[0], torch.zeros(n, 2 * n, 1)], -1))
    assert torch.allclose(one[0], built[0], atol=1e-6)
    with pytest.raises(ValueError, match="est_ned_m"):
        ObservationBuilder(n, 10.0)(ned(env.agent_pos)[0], ned(env.agent_vel)[0], est[0, :, :n])


def test_scripted_references_and_greedy_assignment():
    d = torch.tensor([[[1.0, 0.1], [0.2, 5.0]]])
    assert greedy_assignment(d).tolist() == [[1, 0]]
    env = sim.make_env("cooperative_navigation", n_envs=64, n_agents=3, dynamics="multirotor", continuous_actions=True,
                       max_cycles=60)
    obs = env.reset(seed=0)
    pol = GoToLandmarkPolicy(3, assignment="index")
    for _ in range(60):
        obs, _, _, _ = env.step(pol.act(obs))
    # in 6 s nearly every vehicle has reached landmark i (bench/episode_length.py: 99 % within 5.4 s)
    d = (env.agent_pos - env.landmark_pos).norm(dim=-1)
    assert (d < 0.1).float().mean() >= 0.95 and d.median() < 0.02, d  # measured: 95.8 % within 1 m, median 14 cm


# ---- shipped ---------------------------------------------------------------------------------------

EXPECTED_SHIPPED = ("coop_nav_n3", "coop_nav_n5", "coop_nav_n9", "coop_nav_n5_maddpg_undefended")


def test_shipped_policies_load_and_act():
    names = shipped_names()
    assert set(EXPECTED_SHIPPED) <= set(names), names
    for item in shipped_policies():
        side, pt = item["sidecar"], item["path"]
        assert pt.stat().st_size < 400_000  # small
        for key in ("command", "git_commit", "seed", "training", "evaluation", "sha256", "train_config"):
            assert key in side, (item["name"], key)
        assert side["command"].startswith("swarmguard train ")
        pol = load_policy(item["name"])
        assert resolve_policy(item["name"]) == pt
        assert pol.continuous and pol.dynamics["kind"] == "multirotor" and pol.world_scale_m == 10.0
        n = pol.n_agents
        obs = torch.randn(4, n, pol.obs_dim, generator=torch.Generator().manual_seed(0)) * 0.5
        v = pol.velocity_setpoints(obs)
        assert v.shape == (4, n, 2) and torch.isfinite(v).all() and v.abs().max() <= 5.0
        ev = side["evaluation"]["settings"]
        assert {"attack", "clean"} <= set(ev)


def test_cli_policies_lists_shipped():
    out = subprocess.run([sys.executable, "-m", "bridge.cli", "policies"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for name in EXPECTED_SHIPPED:
        assert name in out.stdout


# ---- export -----------------------------------------------------------------------------------------


def _policies_to_export(tmp_path):
    learner = make_learner("ddpg", 3, 18, {}, generator=torch.Generator().manual_seed(5),
                           actions=ActionSpace(kind="continuous", dim=2, high=5.0))
    cont = save_checkpoint(tmp_path / "c.pt", learner, {"scenario": "cooperative_navigation"}, dynamics=sim.physics.MultirotorConfig())
    disc, _ = _v1_checkpoint(tmp_path, n=3)
    return [cont, disc]


def _random_obs(pol, B=9):
    obs = torch.randn(B, pol.n_agents, pol.obs_dim, generator=torch.Generator().manual_seed(7)) * 2
    obs[0, 0, 0] = float("nan")
    obs[1, 1, 3] = float("inf")
    return obs


def test_export_torchscript_equals_checkpoint(tmp_path):
    from agents.export import export_policy

    for ck in _policies_to_export(tmp_path):
        model, side = export_policy(ck, tmp_path / f"{ck.stem}.ts")
        pol = load_policy(ck)
        obs = _random_obs(pol)
        got = torch.jit.load(str(model))(obs)
        assert torch.equal(got, pol.act(obs))
        info = json.loads(side.read_text())
        assert info["input"]["shape"] == ["B", pol.n_agents, pol.obs_dim] and info["actions"] == pol.actions
        assert info["input"]["observation"]["layout"][0] == ["self_vel", 2]


def test_export_onnx_equals_checkpoint(tmp_path):
    pytest.importorskip("onnxscript")
    onnx = pytest.importorskip("onnx")
    from onnx.reference import ReferenceEvaluator

    from agents.export import export_policy

    for ck in _policies_to_export(tmp_path):
        model, _ = export_policy(ck, tmp_path / f"{ck.stem}.onnx", "onnx")
        pol = load_policy(ck)
        obs = _random_obs(pol)
        got = torch.as_tensor(ReferenceEvaluator(onnx.load(str(model))).run(None, {"obs": obs.numpy()})[0])
        want = pol.act(obs)
        assert got.dtype == want.dtype and torch.allclose(got.double(), want.double(), atol=1e-5)


def test_cli_export(tmp_path):
    ck = _policies_to_export(tmp_path)[0]
    out = subprocess.run([sys.executable, "-m", "bridge.cli", "export", str(ck), "--out", str(tmp_path / "x.pt")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert Path(tmp_path / "x.pt.json").is_file()
    bad = subprocess.run([sys.executable, "-m", "bridge.cli", "export", str(ck), "--format", "tflite"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--format must be one of" in bad.stderr
