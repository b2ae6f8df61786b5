"""Fusion-protocol defenses: protocol, fallbacks, bad input, the paper's state update and beta,
residual exclusion and its detection rates against sim.attacks, and a real env run."""

from __future__ import annotations

import math

import pytest
import torch

from agents.consensus import (
    DEFENSES,
    BetaConfig,
    PaperBetaEstimator,
    ResidualConfig,
    c_alpha,
    clamp_beta,
    geometric_median,
    lemma1_threshold,
    make_defense,
    noise_radius,
    paper_beta,
    state_update,
)
from agents.consensus.detection import detection_rates
from sim.attacks import (
    AttackConfig,
    BiasAttack,
    CollusionAttack,
    OnOffAttack,
    ReplacementAttack,
    SelfPositionLie,
    StealthyAttack,
    apply_attack,
)
from sim.comm import Fusion, MeanFusion


def scene(B=16, R=9, E=18, d=2, noise=0.01, seed=0, n_liars=3):
    g = torch.Generator().manual_seed(seed)
    truth = torch.rand(B, 1, E, d, generator=g) * 2 - 1
    own = truth + noise * torch.randn(B, R, E, d, generator=g)
    mal = torch.zeros(B, R, dtype=torch.bool)
    mal[:, :n_liars] = True
    rep = apply_attack(own, mal, BiasAttack(), g)
    return truth, own, rep, mal, g


@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_protocol_shapes_fallback_and_nan(name):
    kw = {"sensor_noise": 0.01} if name == "geomed_su_excl" else {}
    fus = make_defense(name, **kw)
    assert isinstance(fus, Fusion)
    truth, own, rep, mal, g = scene()
    out = fus(own, rep, None)
    assert out.shape == own.shape and torch.isfinite(out).all()
    if name not in ("mean", "mean_su"):  # robust: honest members' estimates near the truth despite 3/9 liars
        assert (out[~mal] - truth.expand_as(out)[~mal]).norm(dim=-1).max() < 0.2
    mask = torch.ones(16, 9, dtype=torch.bool)
    mask[0] = False  # nothing arrived in env 0 -> own perception
    bad = rep.clone()
    bad[1, 4, 2] = float("nan")
    bad[2, 5, 0, 1] = float("inf")
    out = fus(own, bad, mask)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[0], own[0])
    assert fus.n_dropped == 2
    fus.reset(torch.zeros(16, dtype=torch.bool))
    fus.reset()


def test_mean_defense_equals_sim_meanfusion():
    _, own, rep, _, _ = scene()
    mask = torch.rand(16, 9, generator=torch.Generator().manual_seed(1)) > 0.3
    mask[3] = False
    for m in (None, mask):
        torch.testing.assert_close(make_defense("mean")(own, rep, m), MeanFusion()(own, rep, m), rtol=1e-5, atol=1e-3)


def test_bad_names_options_and_shapes():
    with pytest.raises(ValueError, match="unknown defense"):
        make_defense("median_of_means")
    with pytest.raises(ValueError, match="unknown option"):
        make_defense("krum", beta=1)
    with pytest.raises(ValueError, match="unknown option"):
        make_defense("geomed_su_excl", sensor_nosie=0.1)
    with pytest.raises(ValueError, match="alpha"):
        make_defense("geomed_su_excl", alpha=0.5)
    with pytest.raises(ValueError, match="beta"):
        make_defense("geomed_su", beta=-1)
    fus = make_defense("geomed")
    with pytest.raises(ValueError, match="own must have"):
        fus(torch.zeros(2, 3, 4, 2), torch.zeros(2, 3, 4, 2)[:, :2], None)
    with pytest.raises(ValueError, match="mask must be"):
        fus(torch.zeros(2, 3, 4, 2), torch.zeros(2, 3, 4, 2), torch.ones(2, 3))


def test_state_update_is_algorithm1_line21():
    own = torch.randn(4, 5, 6, 2)
    cons = torch.randn(4, 1, 6, 2)
    out = state_update(own, cons, 2.0, 5)
    torch.testing.assert_close(out, 3 / 5 * own + 2 / 5 * cons)
    torch.testing.assert_close(state_update(own, cons, 0.0, 5), 1 / 5 * own + 4 / 5 * cons)
    # beta clamped to [0, min(N/2, N-1)]
    torch.testing.assert_close(state_update(own, cons, 99.0, 5), state_update(own, cons, 2.5, 5))
    assert clamp_beta(torch.tensor([-1.0, 1.0, 9.0]), 3).tolist() == [0.0, 1.0, 1.5]
    assert clamp_beta(torch.tensor(1.0), 2).item() == 1.0  # N-1 = 1 = N/2
    # the defense: s_hat = (1+beta)/N own + (N-beta-1)/N geomed, N = arrived reports
    truth, own, rep, mal, _ = scene()
    fus = make_defense("geomed_su", beta=2)
    med = geometric_median(rep.transpose(1, 2))[:, None]
    torch.testing.assert_close(fus(own, rep, None), 3 / 9 * own + 6 / 9 * med)
    fus.set_beta(torch.full((16,), 1.0))
    torch.testing.assert_close(fus(own, rep, None), 2 / 9 * own + 7 / 9 * med)


def test_paper_beta_estimator():
    cfg = BetaConfig(rho_clean=-10.0, rho_attacked=-50.0, integer=True)
    rho = torch.tensor([0.0, -10.0, -20.0, -30.0, -50.0, -90.0], dtype=torch.float64)
    assert paper_beta(rho, 9, cfg).tolist() == [0.0, 0.0, 1.0, 2.0, 4.0, 4.0]
    real = paper_beta(rho, 9, BetaConfig(rho_clean=-10.0, rho_attacked=-50.0, integer=False))
    assert real.tolist() == pytest.approx([0.0, 0.0, 1.125, 2.25, 4.5, 4.5])
    with pytest.raises(ValueError, match="rho_attacked"):
        BetaConfig(rho_clean=0.0, rho_attacked=1.0)
    est = PaperBetaEstimator(3, 4, cfg)
    assert est.beta().tolist() == [0.0, 0.0, 0.0]
    est.update(torch.full((3, 4), -30.0), torch.full((3, 4), 0.0))
    est.update(torch.full((3, 4), -20.0), torch.full((3, 4), 10.0))  # rho = -25 - 5 = -30
    assert est.rho().tolist() == pytest.approx([-30.0] * 3)
    assert est.beta().tolist() == [1.0, 1.0, 1.0]  # floor(4/2 * 0.5)
    est.reset(torch.tensor([True, False, False]))
    assert est.beta().tolist() == [0.0, 1.0, 1.0]
    fus = make_defense("geomed_su", estimator=est)
    _, own, rep, _, _ = scene(B=3, R=4, n_liars=1)
    med = geometric_median(rep.transpose(1, 2))[:, None]
    w = torch.tensor([1 / 4, 2 / 4, 2 / 4])[:, None, None, None]
    torch.testing.assert_close(fus(own, rep, None), w * own + (1 - w) * med)


def test_lemma1_threshold_values():
    assert c_alpha(0.4) == pytest.approx(0.6 / math.sqrt(0.2))
    assert noise_radius(1.0, 2, 0.999) == pytest.approx(math.sqrt(-2 * math.log(0.001)))  # chi2_2 quantile
    from scipy.stats import chi2

    for d in (1, 2, 3, 4):  # the chi2_d quantile (scipy.special's inverse incomplete gamma) against scipy.stats
        for q in (0.5, 0.9, 0.999, 0.999999):
            assert noise_radius(2.0, d, q) == pytest.approx(2.0 * math.sqrt(chi2.ppf(q, d)), rel=1e-12)
    assert lemma1_threshold(0.01, 2) == pytest.approx((1 + c_alpha(0.4)) * 0.01 * 3.7169, rel=1e-3)
    assert lemma1_threshold(0.0, 2, r_min=1e-3) == pytest.approx((1 + c_alpha(0.4)) * 1e-3)
    with pytest.raises(ValueError, match="alpha"):
        c_alpha(0.5)
    with pytest.raises(ValueError, match="p_liar"):
        ResidualConfig(p_honest=0.5, p_liar=0.4)


ATTACKS = {
    "bias": BiasAttack(),
    "replacement": ReplacementAttack(),
    "colluding": CollusionAttack(magnitude=0.5),
    "stealthy": StealthyAttack(z=3.0),
    "on_off": OnOffAttack(inner=BiasAttack(), on_steps=3, off_steps=5, phase=2),
    "self_position": SelfPositionLie(offset=(0.5, 0.5)),
}


@pytest.mark.parametrize("name", sorted(ATTACKS))
def test_detection_rates_per_reporter(name):
    """Per-reporter TPR/FPR of geomed_su_excl against the simulation's attack models
    (N=9, 3 liars, E=18, sensor noise 0.01, 20 steps, 24 envs)."""
    r = detection_rates(ATTACKS[name], n_envs=24, steps=20, generator=torch.Generator().manual_seed(7))
    assert r["liars"] == 72 and r["honest"] == 144
    assert r["tpr"] >= 0.95, r
    assert r["fpr"] <= 0.01, r
    assert r["fpr_any"] <= 0.05, r
    assert r["err_defense"] < 0.02, r


def test_no_attack_no_false_alarms_and_reset_clears_suspects():
    r = detection_rates(BiasAttack(), fraction=0.0, n_envs=24, steps=20, generator=torch.Generator().manual_seed(3))
    assert r["fpr_any"] == 0.0
    truth, own, rep, mal, g = scene(B=4)
    fus = make_defense("geomed_su_excl", sensor_noise=0.01)
    fus(own, rep, None)
    assert torch.equal(fus.suspects(), mal)
    fus.reset(torch.tensor([True, False, False, True]))
    s = fus.suspects()
    assert not s[0].any() and not s[3].any() and torch.equal(s[1], mal[1])
    # honest again after the reset: nobody is excluded in the reset envs
    fus(own, own, None)
    assert not fus.suspects()[[0, 3]].any()


def test_in_a_real_env_the_suspects_are_the_liars():
    import sim

    fus = make_defense("geomed_su_excl", sensor_noise=0.01)
    env = sim.make_env(
        "cooperative_navigation", n_envs=8, n_agents=5, fusion=fus, sensor_noise=0.01,
        attack=AttackConfig(model=BiasAttack(), fraction=0.4), generator=torch.Generator().manual_seed(0),
    )
    env.reset(seed=0)
    g = torch.Generator().manual_seed(1)
    for _ in range(5):
        obs, _, _, info = env.step(torch.randint(0, 5, (8, 5), generator=g))
    assert torch.isfinite(obs).all()
    assert torch.equal(fus.suspects(), info["malicious"])
    # the robust observations stay close to the true ones; the mean's would not
    assert (obs - info["true_obs"]).abs().max() < 0.2
