"""The two beta estimates of Algorithm 1 lines 10-13: the paper's reward-based one (measured
calibration, pooled over the batch) and the one from the reporters' residual flags. Both must stay
near 0 without liars and track the number of liars under attack, in both scenarios."""

from __future__ import annotations

import json

import pytest
import torch

from agents.calibration import calibrate_reward_beta
from agents.consensus import BetaCalibration, PaperBetaEstimator, calibrated_beta, make_defense
from agents.policies import ScriptedChase, ScriptedNavigation
from agents.train import DefenseProbe, TrainConfig, build_attack, build_env, penalties

CN = {"scenario": "cooperative_navigation", "agents": 5, "sensor_noise": 0.05, "scenario_params": {"local_reward": "designated"},
      "progress": False}
PP = {"scenario": "predator_prey", "agents": 3, "sensor_noise": 0.05, "progress": False}
BIAS = {"mu": 500.0, "sigma": 1000.0}


def test_calibrated_beta_inverts_the_curve():
    cal = BetaCalibration(rho=[[-1.0, 2.0], [-2.0, 1.0], [-2.0, 0.0]])  # K = 2, T = 2; k=1 -> k=2 flat at t=1
    step = torch.tensor([1, 1, 1, 1, 1, 2, 2, 2, 9])
    rho = torch.tensor([0.0, -1.0, -1.5, -2.0, -5.0, 2.0, 1.0, 0.5, -1.0])
    got = calibrated_beta(rho.double(), step, cal)
    # t=1: above rho_0 -> 0, at rho_0 -> 0, midway -> 0.5, at rho_1 -> 1, the flat segment adds nothing;
    # t=2 (and any later step): 0, 1, 1.5, capped at K = 2
    assert got.tolist() == pytest.approx([0.0, 0.0, 0.5, 1.0, 1.0, 0.0, 1.0, 1.5, 2.0])
    floor = BetaCalibration(rho=cal.rho, integer=True)
    assert calibrated_beta(rho.double(), step, floor).tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 2.0]
    # a non-monotone curve is made non-increasing in k (cumulative minimum)
    wavy = BetaCalibration(rho=[[0.0], [-2.0], [-1.0]])
    assert calibrated_beta(torch.tensor([-1.0]).double(), torch.tensor([1]), wavy).item() == pytest.approx(0.5)
    for bad in ([[0.0]], [[0.0, 1.0], [0.0]], [[0.0], [float("nan")]]):
        with pytest.raises(ValueError, match="BetaCalibration"):
            BetaCalibration(rho=bad)
    assert BetaCalibration.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal
    with pytest.raises(ValueError, match="K=2"):
        PaperBetaEstimator(4, 3, cal)


def test_pooled_estimator_maps_the_batch_mean():
    cal = BetaCalibration(rho=[[-1.0] * 3, [-2.0] * 3])
    est = PaperBetaEstimator(4, 2, cal, pool=True)
    solo = PaperBetaEstimator(4, 2, cal)
    r = torch.tensor([[-1.0, -1.0], [-2.0, -2.0], [-3.0, -3.0], [0.0, 0.0]])  # env rho -1, -2, -3, 0: mean -1.5
    for e in (est, solo):
        e.update(r, torch.zeros_like(r))
    assert est.beta().tolist() == pytest.approx([0.5] * 4)
    assert solo.beta().tolist() == pytest.approx([0.0, 1.0, 1.0, 0.0])
    est.reset()
    assert est.beta().tolist() == [0.0] * 4


def _rollout_beta(base: dict, act, k: int, attack: str, params: dict, cal: BetaCalibration | None, *, defense=None,
                  seed: int = 1, B: int = 256):
    """Mean flag beta over the steps and the pooled reward beta at the last step, with k liars."""
    fields = {**base, "attack": attack if k else "none", "attack_params": params if k else {}, "malicious": k,
              "n_envs": B}
    cfg = TrainConfig.from_dict(fields)
    env, team = build_env(cfg, torch.Generator().manual_seed(seed), fusion=defense, attack=build_attack(cfg, base["agents"]))
    est = PaperBetaEstimator(B, base["agents"], cal, pool=True) if cal is not None else None
    probe = DefenseProbe(defense, team)
    obs = env.reset(seed=seed)
    for _ in range(env.max_cycles):
        obs, r, _, info = env.step(act(obs))
        if est is not None:
            est.update(r[:, team], penalties(info, r)[:, team])
        probe.step()
    logs = probe.end_episode(info["malicious"])
    return logs, (float(est.beta().mean()) if est is not None else None)


@pytest.mark.parametrize("scenario", ["cooperative_navigation", "predator_prey"])
def test_reward_beta_is_near_zero_clean_and_tracks_the_liars(scenario):
    """Calibrated on the scripted reference's episodes (seed 20000), measured on others (seed 1)."""
    base, act = (CN, ScriptedNavigation("by_index", 5)) if scenario == "cooperative_navigation" else (PP, ScriptedChase(3))
    cfg = TrainConfig.from_dict({**base, "attack": "bias", "attack_params": BIAS, "malicious": 1})
    cal = calibrate_reward_beta(None, cfg, act=act, episodes=256)
    K = base["agents"] // 2
    assert cal.max_beta == K and cal.steps == 25
    assert cal.rho[0][-1] > cal.rho[K][-1]  # the liars cost reward: the sign is right in both scenarios
    for k in range(K + 1):
        _, beta = _rollout_beta(base, act, k, "bias", BIAS, cal)
        assert abs(beta - k) < 0.35, (k, beta)


def test_predator_prey_penalty_is_team_contacts_not_captures():
    cfg = TrainConfig.from_dict({**PP, "n_envs": 64})
    env, team = build_env(cfg, torch.Generator().manual_seed(0))
    env.reset(seed=0)
    act = ScriptedChase(3)
    obs = env.reset(seed=0)
    caps = pens = 0
    for _ in range(25):
        obs, r, _, info = env.step(act(obs))
        caps += int(info["captures"].sum())
        pen = penalties(info, r)
        pens += int(pen[:, team].sum())
        # a capture raises every predator's reward and never its penalty
        assert ((pen[:, team] > 0) <= (info["collisions"][:, team] >= 0)).all()
    assert caps > 0
    pos = env.agent_pos
    d = torch.cdist(pos[:, :3], pos[:, :3])
    touching = ((d < 0.15) & ~torch.eye(3, dtype=torch.bool)).sum(-1)
    torch.testing.assert_close(info["penalties"][:, :3], touching)


@pytest.mark.parametrize("scenario,radius", [("cooperative_navigation", None), ("cooperative_navigation", 0.5),
                                             ("predator_prey", None)])
def test_flag_beta_is_zero_clean_and_counts_the_liars(scenario, radius):
    base = CN if scenario == "cooperative_navigation" else PP
    if radius:
        base = {**base, "sensing_radius": radius}
    K = base["agents"] // 2
    g = torch.Generator().manual_seed(5)
    n = base["agents"] + (1 if scenario == "predator_prey" else 0)

    def act(obs):
        return torch.randint(0, 5, (obs.shape[0], n), generator=g)

    for k in range(K + 1):
        fus = make_defense("geomed_su", beta="flags", sensor_noise=0.05)
        logs, _ = _rollout_beta(base, act, k, "bias", BIAS, None, defense=fus, B=64)
        if radius is None:
            assert abs(logs["consensus/beta"] - k) < 0.05, (k, logs)
            if k:
                assert logs["detect/tpr"] == 1.0
        else:  # partial sensing: only entities with >= 3 reports are scored, so fewer liars are caught
            assert logs["consensus/beta"] <= k + 0.05 and (k == 0 or logs["consensus/beta"] > 0.1), (k, logs)
        assert logs["detect/fpr"] <= (0.0 if radius is None else 0.05), (k, logs)
