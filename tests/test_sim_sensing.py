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


def _quorum_scene():
    """1 env, 5 members, 3 entities: entity 0 reported by all 5 (1 liar among them), entity 1 by
    members 0 and 4 (the liar), entity 2 by member 4 alone (the liar). Member 4 lies by +100."""
    B, R, E = 1, 5, 3
    truth = torch.tensor([[1.0, 1.0], [2.0, -1.0], [-1.0, 2.0]])
    own = truth[None, None].expand(B, R, E, 2).clone()
    mask = torch.zeros(B, R, E, dtype=torch.bool)
    mask[0, :, 0] = True
    mask[0, [0, 4], 1] = True
    mask[0, 4, 2] = True
    own = torch.where(mask[..., None], own, torch.zeros_like(own))  # "nothing known" where unseen
    reports = own.clone()
    reports[0, 4] += 100.0
    return truth, own, reports, mask


@pytest.mark.parametrize("quorum", [1, "beta"])
def test_quorum_trusts_only_entities_that_can_outvote_the_liars(quorum):
    truth, own, reports, mask = _quorum_scene()
    plain = make_defense("geomed_su", beta=1)(own, reports, mask)
    fus = make_defense("geomed_su", beta=1, quorum=quorum)  # f = 1 (given, or round(beta) = 1): 3 reports needed
    out = fus(own, reports, mask)
    # entity 0 (5 reports, 1 liar): fused as without the quorum, near the truth for every member
    torch.testing.assert_close(out[0, :, 0], plain[0, :, 0])
    assert float((out[0, :4, 0] - truth[0]).norm(dim=-1).max()) < 1.0
    # entity 1 (2 reports): below the quorum -> own perception: member 0 its own view, the others "nothing known"
    torch.testing.assert_close(out[0, :, 1], own[0, :, 1])
    # without the quorum members 1-3, who have no view of their own, take the 2-report consensus (1 of them a lie)
    assert not torch.allclose(plain[0, 1:4, 1], own[0, 1:4, 1])
    # entity 2 (the liar's report alone): nobody but the liar takes it
    torch.testing.assert_close(out[0, :, 2], own[0, :, 2])
    assert float(plain[0, 0, 2].norm()) > 50.0


def test_quorum_beta_follows_the_estimate_and_zero_liars_fuse_everything():
    truth, own, reports, mask = _quorum_scene()
    fus = make_defense("geomed_su", beta=0, quorum="beta")  # round(0) = 0 liars: 1 report is a quorum
    torch.testing.assert_close(fus(own, reports, mask), make_defense("geomed_su", beta=0)(own, reports, mask))
    fus.set_beta(torch.tensor([1.6]))  # round(1.6) = 2: 5 reports needed; entity 0 still fused
    out = fus(own, reports, mask)
    torch.testing.assert_close(out[0, 1:4, 1], own[0, 1:4, 1])
    fus.set_beta(torch.tensor([2.6]))  # 7 reports needed: nothing is fused, everyone keeps its own perception
    torch.testing.assert_close(fus(own, reports, mask), own)


def test_quorum_with_residual_exclusion_counts_the_liars_still_trusted():
    truth, own, reports, mask = _quorum_scene()
    fus = make_defense("geomed_su_excl", sensor_noise=0.01, quorum=1)
    out = fus(own, reports, mask)  # nobody excluded yet: entities 1 and 2 are below the quorum of 3
    torch.testing.assert_close(out[0, :, 1:], own[0, :, 1:])
    for _ in range(30):  # entity 0 names the liar over time
        out = fus(own, reports, mask)
    assert fus.suspects()[0].tolist() == [False, False, False, False, True]
    # the liar excluded, f - 1 = 0 liars remain trusted: member 0's report of entity 1 alone reaches everyone
    assert float((out[0, :, 1] - truth[1]).norm(dim=-1).max()) < 1e-5
    torch.testing.assert_close(out[0, :, 2], own[0, :, 2])  # entity 2: no trusted report


@pytest.mark.parametrize("bad", [-1, 1.5, True, "flags"])
def test_quorum_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="quorum"):
        make_defense("geomed_su", quorum=bad)
    with pytest.raises(ValueError, match="quorum"):
        make_defense("geomed_su_excl", sensor_noise=0.01, quorum="beta" if bad == "flags" else bad)
