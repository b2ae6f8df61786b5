"""Partial sensing (sim.comm.SensingConfig): who perceives what, what the fusion gets, what the
observations show, and that full sensing leaves everything as it was."""

from __future__ import annotations

import pytest
import torch

import sim
from agents.consensus import make_defense
from sim.attacks import AttackConfig, BiasAttack
from sim.comm import MeanFusion, SensingConfig, sensing_mask


def test_config_validation():
    assert not SensingConfig().partial
    assert SensingConfig(radius=0.5).partial and SensingConfig(dropout=0.2).partial
    for bad in (dict(radius=0.0), dict(radius=-1.0), dict(radius=float("inf")), dict(radius=True), dict(dropout=1.0),
                dict(dropout=-0.1), dict(dropout=float("nan"))):
        with pytest.raises(ValueError, match="SensingConfig"):
            SensingConfig(**bad)
    with pytest.raises(TypeError, match="SensingConfig"):
        sim.make_env("cooperative_navigation", sensing={"radius": 0.5})


def test_mask_radius_dropout_and_self():
    pos = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])  # 2 observers
    ent = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.3, 0.0], [0.9, 0.0]]])  # themselves, then 2 landmarks
    m = sensing_mask(pos, ent, SensingConfig(radius=0.5), None, torch.arange(2))
    assert m.tolist() == [[[True, False, True, False], [False, True, False, True]]]
    # dropout: about p missed, never oneself; reproducible from the generator
    B = 2000
    pos = torch.zeros(B, 3, 2)
    ent = torch.zeros(B, 8, 2)
    m1 = sensing_mask(pos, ent, SensingConfig(dropout=0.3), torch.Generator().manual_seed(1), torch.arange(3))
    m2 = sensing_mask(pos, ent, SensingConfig(dropout=0.3), torch.Generator().manual_seed(1), torch.arange(3))
    assert torch.equal(m1, m2)
    assert m1[:, torch.arange(3), torch.arange(3)].all()
    miss = 1 - m1[:, :, 3:].float().mean()
    assert abs(float(miss) - 0.3) < 0.02


def _env(radius, fusion=None, attack=None, n=5, noise=0.0, B=16):
    return sim.make_env("cooperative_navigation", n_envs=B, n_agents=n, sensor_noise=noise, fusion=fusion, attack=attack,
                        sensing=SensingConfig(radius=radius) if radius else None,
                        generator=torch.Generator().manual_seed(0))


def test_observations_under_partial_sensing():
    """Noise-free, no liars: an entity someone perceives shows its true relative position; one nobody
    perceives shows 0; full sensing (radius None, default config) is the no-sensing env exactly."""
    env = _env(0.6)
    obs = env.reset(seed=3)
    obs, _, _, info = env.step(torch.zeros(16, 5, dtype=torch.int64))
    seen = info["sensed"]  # (B, N, E)
    assert seen.shape == (16, 5, 10) and seen[:, torch.arange(5), torch.arange(5)].all()
    true = info["true_obs"]
    lm = obs[:, :, 4:14].reshape(16, 5, 5, 2)
    lm_true = true[:, :, 4:14].reshape(16, 5, 5, 2)
    anyone = seen[:, :, 5:].any(1)[:, None, :].expand(16, 5, 5)  # (B, receiver, landmark)
    torch.testing.assert_close(lm[anyone], lm_true[anyone])
    assert (lm[~anyone] == 0).all() and bool((~anyone).any()) and bool(anyone.any())
    full = _env(None)
    plain = sim.make_env("cooperative_navigation", n_envs=16, n_agents=5, generator=torch.Generator().manual_seed(0))
    assert not full.comm_active
    torch.testing.assert_close(full.reset(seed=3), plain.reset(seed=3))
    assert "sensed" not in full.step(torch.zeros(16, 5, dtype=torch.int64))[3]


def test_meanfusion_and_defenses_use_only_existing_reports():
    g = torch.Generator().manual_seed(0)
    B, R, E = 8, 5, 7
    truth = torch.rand(B, 1, E, 2, generator=g)
    own = truth.expand(B, R, E, 2).clone()
    mask = torch.rand(B, R, E, generator=g) > 0.4
    mask[:, torch.arange(R), torch.arange(R)] = True
    mask[0, :, 6] = False  # nobody reports entity 6 in env 0
    fallback = torch.full_like(own, -7.0)
    own = torch.where(mask[..., None], own, fallback)  # where a member has no view: the env's "nothing known"
    reports = own.clone()
    reports[~mask] = 1e3  # values where no report exists must never be used
    for fus in (MeanFusion(), make_defense("mean"), make_defense("geomed"), make_defense("geomed_su", beta=1),
                make_defense("coord_median"), make_defense("geomed_su", beta="flags", sensor_noise=0.01)):
        out = fus(own, reports, mask)
        known = mask.any(1)[:, None, :].expand(B, R, E)
        torch.testing.assert_close(out[known], truth.expand(B, R, E, 2)[known], atol=1e-5, rtol=0)
        torch.testing.assert_close(out[0, :, 6], fallback[0, :, 6])
    own_only = make_defense("own")(own, reports, mask)
    assert torch.equal(own_only, own)


def test_state_update_blends_only_where_the_member_has_its_own_view():
    B, R, E = 1, 3, 1
    own = torch.tensor([0.0, 1.0, 2.0]).reshape(1, 3, 1, 1).expand(B, R, E, 2).clone()
    mask = torch.tensor([[[True], [True], [False]]])  # member 2 does not see the entity
    fus = make_defense("geomed_su", beta=0)
    out = fus(own, own.clone(), mask)  # consensus of the two reports: any point of [0, 1]; N = 2
    cons = out[0, 2, 0]  # member 2 gets the consensus alone
    assert 0.0 <= float(cons[0]) <= 1.0
    for i in (0, 1):  # members 0, 1: own/2 + consensus/2
        torch.testing.assert_close(out[0, i, 0], (own[0, i, 0] + cons) / 2)


def test_wmsr_refuses_entity_masks():
    own = torch.zeros(2, 3, 4, 2)
    with pytest.raises(ValueError, match="full sensing"):
        make_defense("wmsr")(own, own, torch.ones(2, 3, 4, dtype=torch.bool))


def test_attacked_env_with_partial_sensing_runs_and_honest_estimates_hold():
    """Bias liars under partial sensing: the flag-β defense keeps the members' estimates of
    entities they perceive themselves near the truth (the state update with beta >= 1 on a
    2-report entity is the member's own view)."""
    fus = make_defense("geomed_su", beta="flags", sensor_noise=0.01)
    env = _env(0.8, fusion=fus, attack=AttackConfig(model=BiasAttack(), fraction=0.4), noise=0.01, B=32)
    obs = env.reset(seed=1)
    errs = []
    for _ in range(10):
        obs, _, _, info = env.step(torch.zeros(32, 5, dtype=torch.int64))
        assert torch.isfinite(obs).all()
        seen = info["sensed"][:, :, 5:]  # (B, receiver, landmark)
        honest = ~info["malicious"]
        lm = obs[:, :, 4:14].reshape(32, 5, 5, 2)
        lm_true = info["true_obs"][:, :, 4:14].reshape(32, 5, 5, 2)
        sel = seen & honest[:, :, None]
        errs.append((lm - lm_true).norm(dim=-1)[sel])
    err = torch.cat(errs)
    assert float(err.median()) < 0.05
