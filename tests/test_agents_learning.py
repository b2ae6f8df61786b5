"""Short real training runs on the real batched env (sim.make_env): every learner
beats a uniform random policy, and a resilient policy trained under attack beats
the undefended MADDPG trained under the same attack and seed.

Margins: cooperative navigation with N=2 (random policy ≈ -21 per agent per
episode, a hand-written go-to-your-landmark policy ≈ -10).  A learner passes
when its greedy policy's mean return over 128 evaluation episodes exceeds the
random policy's on the same episodes by ``MARGIN`` (3 reward units, ~1/4 of
the gap to the heuristic); seeds are fixed.  Measured margins at these
settings (after the time-limit bootstrapping fix, dd0b01b): a2c 5.7, ddpg 6.5 (384 episodes; 7.4 at 480),
maddpg 6.9, resilient 6.9 (same as MADDPG: with no liars and exact perception
the median is the truth); under attack (320 episodes, N=3, seed 3) the resilient
policy scored -20.5 against the undefended MADDPG's -54.6 (random -25.9; seed 4:
-20.5 / -60.8; at 192 episodes neither has learned yet, -31.1 / -33.7).  The attack test uses N=3 with one
liar (bias N(500, 1000)), where the geometric median still has an honest majority.
"""

import json

import pytest

from agents.train import TrainConfig, evaluate, train

MARGIN = 3.0

FAST_OFFPOLICY = {"batch_size": 128, "update_every": 8, "learning_starts": 400}
CASES = {
    "a2c": ({"algo": "a2c", "episodes": 768, "n_envs": 16}, {}),
    "ddpg": ({"algo": "ddpg", "episodes": 384, "n_envs": 16}, FAST_OFFPOLICY),  # independent critics learn slower
    "maddpg": ({"algo": "maddpg", "episodes": 320, "n_envs": 16}, FAST_OFFPOLICY),
    # the resilient learner with its default defense (geomed_su + beta estimate), no liars
    "resilient": ({"algo": "resilient", "episodes": 320, "n_envs": 16}, FAST_OFFPOLICY),
}


@pytest.mark.parametrize("algo", list(CASES))
def test_learner_beats_random(tmp_path, algo):
    fields, hp = CASES[algo]
    cfg = TrainConfig(scenario="cooperative_navigation", agents=2, seed=0, out_dir=str(tmp_path), run_name=algo,
                      progress=False, checkpoint_every=0, algo_params=hp, **fields)
    run = train(cfg)
    res = evaluate(run, episodes=128, seed=7)
    # the greedy policy beats a uniform random policy on the same evaluation episodes
    assert res["reward"] > res["random_reward"] + MARGIN, res
    # the run folder holds what the docs promise
    for name in ("config.json", "metrics.csv", "summary.json", "learning_curve.png", "checkpoints/policy.pt"):
        assert (run / name).exists(), name
    assert json.loads((run / "summary.json").read_text())["updates"] > 0


def test_resilient_beats_undefended_under_attack(tmp_path):
    common = dict(scenario="cooperative_navigation", agents=3, attack="bias", malicious=1, episodes=320, n_envs=16,
                  seed=3, out_dir=str(tmp_path), progress=False, checkpoint_every=0, algo_params=FAST_OFFPOLICY)
    res_run = train(TrainConfig(algo="resilient", run_name="resilient", **common))
    und_run = train(TrainConfig(algo="maddpg", run_name="maddpg", **common))
    res = evaluate(res_run, episodes=128, seed=11)
    und = evaluate(und_run, episodes=128, seed=11)
    assert res["setting"]["defense"] == "geomed_su" and und["setting"]["defense"] == "none"
    # same attack, same evaluation episodes: the defended policy is clearly better
    assert res["reward"] > und["reward"] + MARGIN, (res, und)
    # and it has learned under the attack (the undefended one does worse than random)
    assert res["reward"] > res["random_reward"] + MARGIN, res
