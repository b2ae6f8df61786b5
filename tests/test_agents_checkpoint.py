"""Checkpoints round-trip into load_policy; the CLI and experiment plumbing on tiny real runs."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from agents.checkpoint import CheckpointError, load_policy, read_checkpoint, save_checkpoint
from agents.experiments import plan, run_experiment
from agents.learners import make_learner
from agents.train import TrainConfig, evaluate, train
from bridge.cli import app

# xdist (`--dist loadgroup`): this module's tests on one worker, so that its module fixture (`tiny_run`, a short training run) runs once, not on
# every worker that takes one of them
pytestmark = pytest.mark.xdist_group("agents_checkpoint")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    cfg = TrainConfig(scenario="cooperative_navigation", algo="resilient", agents=3, attack="bias", malicious=1,
                      episodes=48, n_envs=8, seed=0, out_dir=str(out), run_name="tiny", progress=False,
                      checkpoint_every=16, algo_params={"batch_size": 32, "learning_starts": 100})
    return train(cfg)


def test_checkpoint_round_trip(tmp_path):
    L = make_learner("maddpg", 3, 18, generator=torch.Generator().manual_seed(0))
    path = save_checkpoint(tmp_path / "p.pt", L, {"algo": "maddpg", "note": "x"})
    raw = torch.load(path, weights_only=True)  # readable without swarmguard code
    assert raw["format"] == "swarmguard.policy" and raw["version"] == 2 and raw["arch"]["n_agents"] == 3
    assert raw["actions"] == {"kind": "discrete5"} and raw["dynamics"] == {"kind": "mpe"}
    assert raw["actor"]["weights.0"].shape == (3, 18, 64)
    pol = load_policy(path)
    obs = torch.randn(16, 3, 18, generator=torch.Generator().manual_seed(1))
    assert torch.equal(pol.act(obs), L.greedy(obs))
    torch.testing.assert_close(pol.logits(obs), L.actor(obs).detach())
    assert pol.meta["note"] == "x"
    # numpy in, (N, D) single observation in
    assert pol.act(obs.numpy()).shape == (16, 3)
    assert pol.act(obs[0]).shape == (1, 3)


def test_policy_guards_bad_observations(tmp_path):
    L = make_learner("ddpg", 2, 12, generator=torch.Generator().manual_seed(0))
    pol = load_policy(save_checkpoint(tmp_path / "p.pt", L))
    obs = torch.randn(4, 2, 12)
    obs[1, 0, 3] = float("nan")
    a = pol.act(obs)
    assert a[1, 0] == 0 and pol.nonfinite_rows == 1  # no-op (hover), counted
    with pytest.raises(ValueError, match="expects obs"):
        pol.act(torch.zeros(4, 3, 12))
    # shorter observations are zero-padded like the env pads them
    torch.testing.assert_close(pol.logits(obs[..., :10].nan_to_num()), pol.logits(torch.nn.functional.pad(obs[..., :10].nan_to_num(), (0, 2))))


def test_bad_checkpoints_are_clear_errors(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_policy(tmp_path / "junk.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a swarmguard"):
        load_policy(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_policy(tmp_path / "missing.pt")


def test_run_folder_contents(tiny_run):
    cfg = json.loads((tiny_run / "config.json").read_text())
    assert cfg["train"]["defense"] == "geomed_su" and cfg["algo_config"]["batch_size"] == 32
    header = (tiny_run / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[:6] == ["episode", "env_steps", "reward", "reward_std", "collisions", "wall_s"]
    assert "consensus/beta" in header
    names = sorted(p.name for p in (tiny_run / "checkpoints").iterdir())
    assert names == ["policy.pt", "policy_ep16.pt", "policy_ep32.pt", "policy_ep48.pt"]
    ck = read_checkpoint(tiny_run)  # a run folder resolves to its final policy
    assert ck["meta"]["algo"] == "resilient" and ck["meta"]["agent_names"] == ["agent_0", "agent_1", "agent_2"]
    assert load_policy(tiny_run).act(np.zeros((2, 3, 18), dtype=np.float32)).shape == (2, 3)


def test_cli_eval_and_errors(tiny_run):
    r = CliRunner().invoke(app, ["eval", str(tiny_run), "--episodes", "16", "--attack", "none"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["episodes"] == 16 and res["setting"]["attack"] == "none" and "random_reward" in res
    r = CliRunner().invoke(app, ["eval", str(tiny_run), "--episodes", "16", "--attack", "none",
                                 "--scenario-param", "local_reward=designated"])
    assert r.exit_code == 0, r.output
    des = json.loads(r.stdout.strip().splitlines()[-1])
    assert des["setting"]["scenario_params"] == {"local_reward": "designated"}
    assert des["reward"] < res["reward"]  # same policy, same episodes; the designated reward adds a distance penalty
    for args, msg in ((["train", "--algo", "ppo"], "algo"), (["train", "--attack", "bias"], "malicious"),
                      (["train", "--hp", "lr"], "KEY=VALUE"), (["train", "--hp", "nope=1"], "nope"),
                      (["train", "--malicious", "5", "--agents", "3", "--attack", "bias"], "exceed"),
                      (["experiment", "fig9"], "unknown experiment"), (["eval", "/no/such/run"], "not a run folder"),
                      (["train", "--scenario-param", "nope=1"], "unknown field(s) ['nope']"),
                      (["train", "--scenario-param", "local_reward=bogus"], "local_reward must be one of"),
                      (["train", "--scenario", "predator_prey", "--scenario-param", "num_adversaries=2"],
                       "set by TrainConfig.agents"),
                      (["experiment", "fig7", "--quick", "--scenario-param", "nope=1"], "unknown field(s) ['nope']")):
        r = CliRunner().invoke(app, args)
        assert r.exit_code != 0, args
        assert msg in r.output, (args, r.output)


def test_cli_train_writes_run(tmp_path):
    r = CliRunner().invoke(app, ["train", "--agents", "2", "--episodes", "16", "--n-envs", "8", "--out", str(tmp_path),
                                 "--name", "cli", "--no-progress", "--algo", "a2c", "--hp", "n_steps=5"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "cli" / "checkpoints" / "policy.pt").exists()


def test_experiment_with_scenario_params(tmp_path):
    """--scenario-param reaches every run and the references."""
    r = CliRunner().invoke(app, ["experiment", "fig7", "--quick", "--episodes", "16", "--seeds", "1", "--workers", "1",
                                 "--only", "clean", "--scenario-param", "local_reward=collisions", "--out", str(tmp_path),
                                 "--eval-episodes", "8"])
    assert r.exit_code == 0, r.output
    runs = [p for p in (tmp_path / "runs-quick").iterdir() if (p / "summary.json").is_file()]
    assert len(runs) == 1
    cfg = json.loads((runs[0] / "config.json").read_text())["train"]
    assert cfg["scenario_params"] == {"local_reward": "collisions"}
    from agents.experiments import plan, reference_returns

    plain = [c for _, _, c in plan("fig7", quick=True, out_dir=tmp_path, extra={"scenario_params": {"local_reward": "collisions"}})[1]]
    des = reference_returns([plan("fig7")[1][0][2]], episodes=32)["N=5"]
    col = reference_returns(plain[:1], episodes=32)["N=5"]
    assert des["hover"]["reward"] < col["hover"]["reward"]  # the designated reward adds a distance penalty
    assert des["hover"]["reward_mpe2"] == pytest.approx(col["hover"]["reward"])  # ... and is also scored on mpe2's
    assert "reward_mpe2" not in col["hover"]


def test_experiment_grid_and_report(tmp_path):
    folder, jobs = plan("fig5", quick=True, out_dir=tmp_path)
    assert len(jobs) == (11 + 11 + 11) * 2 and {c.agents for _, _, c in jobs} == {3, 5, 9}  # every ablation row at N = 3, 5, 9
    assert {c.malicious for _, _, c in jobs if c.agents == 5 and c.attack == "bias"} == {2}
    assert {c.episodes for _, _, c in plan("fig5", out_dir=tmp_path)[1] if c.agents == 9} == {5000}
    with pytest.raises(ValueError, match="unknown experiment"):
        plan("nope")
    _, part = plan("fig5", quick=True, out_dir=tmp_path, only=("N=3",))
    assert len(part) == 11 * 2 and {c.agents for _, _, c in part} == {3}
    with pytest.raises(ValueError, match="matches no setting"):
        plan("fig5", only=("N=11",))
    four = ("own perception", "mean (undefended", "flag β (resilient)", "residual exclusion")  # of its 10 ablation rows
    folder = run_experiment("fig7", quick=True, seeds=1, episodes=16, workers=1, out_dir=tmp_path, progress=False,
                            extra={"n_envs": 8}, eval_episodes=8, only=four)
    table = (folder / "table.md").read_text()
    res = json.loads((folder / "results.json").read_text())
    labels = [s["label"] for s in res["settings"]]
    assert labels == ["clean (MADDPG, no liars)", "60% liars: own perception only", "60% liars: mean (undefended MADDPG)",
                      "60% liars: geometric median + state update, flag β (resilient)",
                      "60% liars: residual exclusion (geomed_su_excl)"]
    assert "| 60% liars: mean (undefended MADDPG) | 1 | 16 |" in table and "| -59 |" in table  # the paper's number
    assert "| hover (no-op) |" in table and "| script: Hungarian assignment (scipy) |" in table
    assert (folder / "curves.png").stat().st_size > 1000
    # fig7 replaces positions with the caption's N(500, 1000)
    attacked = [c for _, _, c in plan("fig7", out_dir=tmp_path)[1] if c.attack != "none"]
    assert len(attacked) == 10 * 5 and all(c.attack == "replacement" and c.malicious == 3 and
                                          c.attack_params == {"distribution": "normal", "mu": 500.0, "sigma": 1000.0}
                                          for c in attacked)
    # every experiment runs with perception noise (the defense is trivial without it)
    from agents.experiments import EXPERIMENTS, SENSOR_NOISE

    assert SENSOR_NOISE > 0
    for name in EXPERIMENTS:
        assert {c.sensor_noise for _, _, c in plan(name, out_dir=tmp_path)[1]} == {SENSOR_NOISE}, name


def test_reference_policies_match_a_direct_computation():
    """hover = the no-op action every step (agents move only where contact forces push them apart)."""
    import torch

    from agents.experiments import EXPERIMENTS, REFERENCES, plan, reference_returns
    from agents.train import TrainConfig, build_env

    ref = reference_returns([c for _, _, c in plan("fig7")[1]], episodes=64, seed=3)
    assert set(ref) == {"N=5"} and set(ref["N=5"]) == set(REFERENCES)
    cfg = TrainConfig.from_dict({**EXPERIMENTS["fig7"].base, "n_envs": 64, "progress": False})
    env, team = build_env(cfg, torch.Generator().manual_seed(3))
    env.reset(seed=3)
    start = env.scenario.reward(env.agent_pos, env.landmark_pos)[0]  # (B, N)
    ret = torch.zeros_like(start)
    for _ in range(25):
        ret += env.step(torch.zeros(64, 5, dtype=torch.int64))[1]
    hover = ref["N=5"]["hover"]["reward"]
    assert hover == pytest.approx(float(ret[:, team].mean()), rel=1e-5)
    # without contacts nobody would move at all; contacts only push agents apart, off the start state
    assert abs(hover - float(25 * start[:, team].mean())) < 0.2 * abs(hover)
    assert hover > ref["N=5"]["random"]["reward"]  # random agents drift away from the landmarks
    assert ref["N=5"]["hungarian"]["reward"] > hover


def test_experiment_reuses_only_runs_of_the_same_config(tmp_path, capsys):
    kw = dict(quick=True, seeds=1, episodes=16, workers=1, out_dir=tmp_path, progress=False, only=("clean",),
              eval_episodes=8)
    run_experiment("fig7", extra={"n_envs": 8}, **kw)
    (run,) = [p for p in (tmp_path / "runs-quick").iterdir()]
    summary = run / "summary.json"
    first = summary.read_text()
    mtime = summary.stat().st_mtime_ns
    run_experiment("fig7", extra={"n_envs": 8, "progress": True}, **kw)  # progress does not change the result
    assert summary.stat().st_mtime_ns == mtime
    run_experiment("fig7", extra={"n_envs": 8, "sensor_noise": 0.0}, **kw)  # another config: another run folder
    assert len(list((tmp_path / "runs-quick").iterdir())) == 2 and summary.stat().st_mtime_ns == mtime
    # a folder of this name written by another config (e.g. older code defaults) is kept aside, not reused
    cfg_path = run / "config.json"
    data = json.loads(cfg_path.read_text())
    data["train"]["max_cycles"] = 30
    cfg_path.write_text(json.dumps(data))
    run_experiment("fig7", extra={"n_envs": 8}, **kw)
    stale = [p for p in (tmp_path / "runs-quick").iterdir() if ".stale-" in p.name]
    assert len(stale) == 1 and (stale[0] / "summary.json").read_text() == first
    assert "max_cycles" in capsys.readouterr().out and summary.is_file()


def test_experiment_backend_errors(tmp_path):
    with pytest.raises(ValueError, match="backend"):
        run_experiment("fig7", backend="slurm", out_dir=tmp_path)
    try:
        import ray  # noqa: F401
    except ImportError:
        with pytest.raises(RuntimeError, match=r"swarmguard\[ray\]"):
            run_experiment("fig7", quick=True, seeds=1, episodes=16, backend="ray", out_dir=tmp_path, progress=False)


def test_tensorboard_events_when_installed(tmp_path, monkeypatch):
    """TensorBoard is in the test extras: runs write tb/ events by default; required-but-missing is an error."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    import agents.train as tr

    cfg = dict(scenario="cooperative_navigation", algo="ddpg", agents=2, episodes=16, n_envs=8, out_dir=str(tmp_path),
               progress=False, checkpoint_every=0, algo_params={"batch_size": 32, "learning_starts": 50})
    run = train(TrainConfig(**cfg, run_name="tb"))
    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert {"reward/episode", "collisions/episode", "loss/critic"} <= set(tags), tags
    rows = (run / "metrics.csv").read_text().splitlines()[1:]
    assert [e.step for e in acc.Scalars("reward/episode")] == [int(r.split(",")[0]) for r in rows]
    assert not (train(TrainConfig(**cfg, run_name="off", tensorboard=False)) / "tb").exists()
    monkeypatch.setattr(tr, "tensorboard_available", lambda: False)
    assert not (train(TrainConfig(**cfg, run_name="auto")) / "tb").exists()
    with pytest.raises(RuntimeError, match=r"swarmguard\[tensorboard\]"):
        train(TrainConfig(**cfg, run_name="req", tensorboard=True))


@pytest.mark.slow
def test_ray_backend_runs_the_same_grid(tmp_path):
    """The Ray backend trains the same jobs as the local pool (slow: starts a local Ray; ray is an optional extra)."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        kw = dict(quick=True, seeds=1, episodes=16, out_dir=tmp_path, progress=False, extra={"n_envs": 8}, only=("clean",))
        folder = run_experiment("fig7", backend="ray", **kw)
    finally:
        ray.shutdown()
    res = json.loads((folder / "results.json").read_text())["results"]
    assert res["clean"]["seeds"] == 1
    local = run_experiment("fig7", backend="local", workers=1, skip_existing=False, **{**kw, "out_dir": tmp_path / "local"})
    res_local = json.loads((local / "results.json").read_text())["results"]
    assert res["clean"]["reward_mean"] == pytest.approx(res_local["clean"]["reward_mean"], abs=1e-6)  # same seed, same run


def test_evaluate_also_scores_the_same_episodes_with_another_reward(tmp_path):
    """also_score re-scores the states of the one rollout: equal to a separate rollout under that reward
    (for a defense that does not read rewards), and the run's own reward is unchanged."""
    cfg = dict(scenario="cooperative_navigation", algo="maddpg", agents=3, episodes=16, n_envs=8, out_dir=str(tmp_path),
               progress=False, checkpoint_every=0, sensor_noise=0.05, scenario_params={"local_reward": "designated"},
               tensorboard=False)
    run = train(TrainConfig(**cfg, run_name="d"))
    both = evaluate(run, episodes=16, n_envs=16, references=(), also_score={"mpe2": {"local_reward": "collisions"}})
    own = evaluate(run, episodes=16, n_envs=16, references=())
    other = evaluate(run, episodes=16, n_envs=16, references=(), overrides={"scenario_params": {"local_reward": "collisions"}})
    assert both["reward"] == pytest.approx(own["reward"])
    assert both["reward_mpe2"] == pytest.approx(other["reward"]) and both["reward_mpe2"] > both["reward"]
