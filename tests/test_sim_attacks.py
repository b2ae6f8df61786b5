"""sim.attacks: each model corrupts liars' reports as configured; honest reports never change."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from sim import make_env
from sim.attacks import (
    AttackConfig,
    BiasAttack,
    CollusionAttack,
    OnOffAttack,
    ReplacementAttack,
    SelfPositionLie,
    StealthyAttack,
    alie_z,
    apply_attack,
    attack_from_dict,
)

B, R, E, D = 64, 5, 7, 2


def _reports(seed=0, noise=0.1):
    g = torch.Generator().manual_seed(seed)
    truth = torch.rand(B, 1, E, D, generator=g) * 2 - 1
    return truth + noise * torch.randn(B, R, E, D, generator=g)


def _mask(liars=(1, 3)):
    m = torch.zeros(B, R, dtype=torch.bool)
    m[:, list(liars)] = True
    return m


ALL_MODELS = [
    BiasAttack(),
    BiasAttack(mu=0.0, sigma=1.0),
    ReplacementAttack(),
    ReplacementAttack(value=(3.0, -3.0)),
    ReplacementAttack(distribution="normal"),
    CollusionAttack(),
    CollusionAttack(magnitude=2.0, direction=(1.0, 1.0)),
    StealthyAttack(),
    StealthyAttack(z=1.5, spread_floor=0.05),
    SelfPositionLie(),
    SelfPositionLie(offset=(0.0, -1.0), sigma=0.2),
    OnOffAttack(inner=BiasAttack(), on_steps=1, off_steps=0),
]


@pytest.mark.parametrize("model", ALL_MODELS, ids=lambda m: repr(m))
def test_honest_reports_bit_identical_and_liars_differ(model):
    rep = _reports()
    mal = _mask()
    out = apply_attack(rep, mal, AttackConfig(model, malicious=(1, 3)), torch.Generator().manual_seed(1), t=0, self_entity=torch.arange(R))
    assert out.shape == rep.shape and out.dtype == rep.dtype
    assert torch.equal(out[~mal], rep[~mal])
    changed = (out[mal] != rep[mal]).any(dim=-1)  # (B*2, E): which entity entries changed
    if isinstance(model, SelfPositionLie):
        # only each liar's entry about itself
        liar_idx = mal.nonzero()[:, 1]
        expect = torch.zeros_like(changed)
        expect[torch.arange(len(liar_idx)), liar_idx] = True
        assert torch.equal(changed, expect)
    else:
        assert changed.all()
    assert torch.equal(rep, _reports())  # input untouched


def test_bias_statistics():
    rep = torch.zeros(4000, 2, 3, 2)
    mal = torch.tensor([[True, False]]).expand(4000, 2)
    out = apply_attack(rep, mal, BiasAttack(mu=500.0, sigma=1000.0), torch.Generator().manual_seed(0))
    d = out[:, 0]
    assert abs(d.mean().item() - 500.0) < 30.0
    assert abs(d.std().item() - 1000.0) < 30.0
    assert (out[:, 1] == 0).all()


def test_replacement_box_and_fixed_value():
    rep = _reports()
    mal = _mask()
    out = apply_attack(rep, mal, ReplacementAttack(low=2.0, high=4.0), torch.Generator().manual_seed(0))
    assert (out[mal] >= 2.0).all() and (out[mal] < 4.0).all()
    out = apply_attack(rep, mal, ReplacementAttack(value=(9.0, -9.0)))
    assert (out[mal] == torch.tensor([9.0, -9.0])).all()


def test_colluders_push_the_same_direction():
    rep = _reports()
    mal = _mask((0, 2, 4))
    out = apply_attack(rep, mal, CollusionAttack(magnitude=2.0), torch.Generator().manual_seed(0))
    shift = (out - rep)[:, [0, 2, 4]]  # (B, 3, E, 2)
    torch.testing.assert_close(shift, shift[:, :1].expand_as(shift))  # same vector for all liars and entities
    torch.testing.assert_close(torch.linalg.vector_norm(shift, dim=-1), torch.full(shift.shape[:-1], 2.0))
    assert shift[:, 0, 0].std(dim=0).min() > 0.1  # random direction per env
    out = apply_attack(rep, mal, CollusionAttack(magnitude=1.0, direction=(0.0, 3.0)))
    torch.testing.assert_close((out - rep)[mal], torch.tensor([0.0, 1.0]).expand(B * 3, E, 2))


def test_stealthy_is_scaled_to_the_honest_spread():
    rep = _reports(noise=0.1)
    mal = _mask((1, 3))
    honest = rep[:, [0, 2, 4]]
    mu = honest.mean(1)
    sd = honest.std(1, unbiased=False)
    out = apply_attack(rep, mal, StealthyAttack(z=1.0))
    torch.testing.assert_close(out[:, 1], mu + sd, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out[:, 3], mu + sd, rtol=1e-5, atol=1e-6)
    # stealth: the shift is of the order of the honest spread, far from the bias attack
    assert (out[:, 1] - mu).abs().max() < 0.5
    # default z is ALIE's z_max for R=5 reporters and f=2 liars: s = 3 - 2 = 1, z = Phi^-1(4/5)
    z = alie_z(5, 2).item()
    assert math.isclose(z, 0.8416212, rel_tol=1e-5)
    out = apply_attack(rep, mal, StealthyAttack())
    torch.testing.assert_close(out[:, 1], mu + z * sd, rtol=1e-5, atol=1e-6)
    # zero honest spread: the floor sets the shift
    flat = torch.zeros(B, R, E, D)
    out = apply_attack(flat, mal, StealthyAttack(z=2.0, spread_floor=0.05))
    torch.testing.assert_close(out[:, 1], torch.full((B, E, D), 0.1))


def test_on_off_schedule():
    rep = _reports()
    mal = _mask()
    model = OnOffAttack(inner=ReplacementAttack(value=(7.0, 7.0)), on_steps=2, off_steps=3, phase=1)
    active = []
    for t in range(10):
        out = apply_attack(rep, mal, model, t=t)
        assert torch.equal(out[~mal], rep[~mal])
        active.append(bool((out[mal] == 7.0).all()))
        assert active[-1] or torch.equal(out, rep)
    assert active == [(t + 1) % 5 < 2 for t in range(10)]
    # per-env step counters
    out = apply_attack(rep, mal, model, t=torch.arange(B))
    on = (torch.arange(B) + 1) % 5 < 2
    assert torch.equal((out[:, 1, 0, 0] == 7.0), on)


def test_self_position_lie_offset():
    rep = _reports()
    mal = _mask((2,))
    out = apply_attack(rep, mal, SelfPositionLie(offset=(0.5, -0.25)), self_entity=torch.tensor([4, 3, 2, 1, 0]))
    # reporter 2's entity is 2
    torch.testing.assert_close(out[:, 2, 2] - rep[:, 2, 2], torch.tensor([0.5, -0.25]).expand(B, 2))
    # a vehicle reporting only itself (E = 1, as in the SITL) needs no self_entity
    own = torch.zeros(3, 4, 1, 2)
    m = torch.tensor([[False, True, False, False]] * 3)
    out = apply_attack(own, m, SelfPositionLie(offset=(1.0, 2.0)))
    assert (out[:, 1, 0] == torch.tensor([1.0, 2.0])).all() and (out[:, [0, 2, 3]] == 0).all()
    with pytest.raises(ValueError, match="self_entity"):
        apply_attack(rep, mal, SelfPositionLie())


def test_numpy_in_numpy_out_and_numpy_generator():
    rep = _reports().numpy()
    mal = _mask().numpy()
    a = apply_attack(rep, mal, BiasAttack(), np.random.default_rng(5))
    b = apply_attack(rep, mal, BiasAttack(), np.random.default_rng(5))
    assert isinstance(a, np.ndarray) and a.dtype == rep.dtype
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[~mal], rep[~mal])
    assert (a[mal] != rep[mal]).all()


def test_bad_inputs():
    rep = _reports()
    with pytest.raises(ValueError, match="malicious"):
        apply_attack(rep, torch.zeros(B, R), BiasAttack())
    with pytest.raises(ValueError, match="reports"):
        apply_attack(rep[0], _mask()[0], BiasAttack())
    with pytest.raises(TypeError, match="generator"):
        apply_attack(rep, _mask(), BiasAttack(), generator=42)
    with pytest.raises(ValueError, match="sigma"):
        BiasAttack(sigma=-1.0)
    with pytest.raises(ValueError, match="high"):
        ReplacementAttack(low=1.0, high=0.0)
    with pytest.raises(ValueError, match="distribution"):
        ReplacementAttack(distribution="gaussian")
    with pytest.raises(ValueError, match="sigma"):
        ReplacementAttack(distribution="normal", sigma=-1.0)
    with pytest.raises(ValueError, match="not both"):
        ReplacementAttack(distribution="normal", value=(1.0, 2.0))
    with pytest.raises(ValueError, match="direction"):
        CollusionAttack(direction=(0.0, 0.0))
    with pytest.raises(ValueError, match="on_steps"):
        OnOffAttack(on_steps=0)
    with pytest.raises(ValueError, match="exactly one"):
        AttackConfig(BiasAttack())
    with pytest.raises(ValueError, match="fraction"):
        AttackConfig(BiasAttack(), fraction=1.5)
    with pytest.raises(ValueError, match="mu"):
        BiasAttack(mu=float("nan"))


def test_from_dict_and_errors_name_the_field():
    cfg = attack_from_dict({"model": "on_off", "on_steps": 3, "inner": {"model": "bias", "mu": 1.0}, "fraction": 0.4})
    assert cfg == AttackConfig(OnOffAttack(inner=BiasAttack(mu=1.0), on_steps=3), fraction=0.4)
    assert attack_from_dict({"model": "colluding", "direction": [1, 0], "malicious": [0, 2]}).malicious == (0, 2)
    with pytest.raises(ValueError, match=r"attack\.sigmaa"):
        attack_from_dict({"model": "bias", "sigmaa": 1.0, "fraction": 0.2})
    with pytest.raises(ValueError, match=r"attack\.inner\.bogus"):
        attack_from_dict({"model": "on_off", "inner": {"model": "bias", "bogus": 1}, "fraction": 0.2})
    with pytest.raises(ValueError, match=r"attack\.model"):
        attack_from_dict({"model": "teleport", "fraction": 0.2})
    with pytest.raises(ValueError, match="sigma"):
        attack_from_dict({"model": "bias", "sigma": -2, "fraction": 0.2})


@given(
    b=st.integers(1, 4),
    r=st.integers(1, 6),
    e=st.integers(1, 5),
    seed=st.integers(0, 2**31 - 1),
    model_i=st.integers(0, len(ALL_MODELS) - 1),
    t=st.integers(0, 20),
)
def test_property_honest_rows_never_change(b, r, e, seed, model_i, t):
    g = torch.Generator().manual_seed(seed)
    rep = torch.randn(b, r, e, 2, generator=g)
    mal = torch.rand(b, r, generator=g) < 0.4
    model = ALL_MODELS[model_i]
    self_entity = torch.randint(0, e, (r,), generator=g)
    out = apply_attack(rep, mal, model, g, t=t, self_entity=self_entity)
    assert torch.equal(out[~mal], rep[~mal])
    assert torch.isfinite(out).all()


def test_liar_identity_does_not_leak_into_observations():
    # a no-op attack (bias 0 +- 0) with liars gives exactly the honest observations
    noop = AttackConfig(BiasAttack(mu=0.0, sigma=0.0), malicious=(0, 2))
    env = make_env("cooperative_navigation", n_envs=3, attack=noop)
    clean = make_env("cooperative_navigation", n_envs=3, sensor_noise=0.0)
    torch.testing.assert_close(env.reset(seed=4), clean.reset(seed=4))
    a = torch.ones(3, 3, dtype=torch.int64)
    obs, _, _, info = env.step(a)
    torch.testing.assert_close(obs, clean.step(a)[0])
    assert info["malicious"][:, [0, 2]].all()


# --- distributions (review finding 1): the draws are the configured ones, fresh per coordinate and step ----
def _liar_draws(model, n=20000, e=3, seed=0, reports=None):
    """(n, e, 2) what one liar of n envs reports (from all-zero truth), honest reporter untouched."""
    rep = torch.zeros(n, 2, e, 2, dtype=torch.float64) if reports is None else reports
    mal = torch.tensor([[True, False]]).expand(n, 2)
    g = torch.Generator().manual_seed(seed)
    out = apply_attack(rep, mal, model, g, self_entity=torch.tensor([0, 1]))
    assert torch.equal(out[:, 1], rep[:, 1])
    return out[:, 0] - rep[:, 0], g


def _max_abs_corr(x):
    """Largest |correlation| between distinct columns of x (n, k)."""
    c = torch.corrcoef(x.T)
    return (c - torch.eye(c.shape[0], dtype=c.dtype)).abs().max().item()


def test_bias_is_normal_per_coordinate_and_independent():
    from scipy import stats

    model = BiasAttack(mu=500.0, sigma=1000.0)
    d, g = _liar_draws(model)
    cols = d.reshape(d.shape[0], -1)  # (n, E*2): every entity and coordinate
    for k in range(cols.shape[1]):
        assert stats.kstest(cols[:, k].numpy(), "norm", args=(500.0, 1000.0)).pvalue > 1e-3, k
    # fresh per entity and coordinate, not one number per liar
    assert _max_abs_corr(cols) < 0.05
    # redrawn every step: a second call on the same generator is independent of the first
    out2 = apply_attack(torch.zeros(d.shape[0], 2, 3, 2, dtype=torch.float64), torch.tensor([[True, False]]).expand(d.shape[0], 2), model, g)
    both = torch.stack([cols[:, 0], out2[:, 0].reshape(d.shape[0], -1)[:, 0]], dim=1)
    assert _max_abs_corr(both) < 0.05


def test_replacement_is_uniform_per_coordinate_and_independent():
    from scipy import stats

    d, _ = _liar_draws(ReplacementAttack(low=-2.0, high=3.0), reports=torch.full((20000, 2, 3, 2), 7.0, dtype=torch.float64))
    cols = (d + 7.0).reshape(d.shape[0], -1)  # the reported positions
    for k in range(cols.shape[1]):
        assert stats.kstest(cols[:, k].numpy(), "uniform", args=(-2.0, 5.0)).pvalue > 1e-3, k
    assert _max_abs_corr(cols) < 0.05


def test_normal_replacement_discards_the_truth():
    """distribution="normal": every coordinate ~ N(mu, sigma) whatever was reported (the paper's Fig. 7)."""
    from scipy import stats

    truth = torch.randn(20000, 2, 3, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 50.0
    mal = torch.tensor([[True, False]]).expand(20000, 2)
    out = apply_attack(truth, mal, ReplacementAttack(distribution="normal", mu=500.0, sigma=1000.0), torch.Generator().manual_seed(0))
    cols = out[:, 0].reshape(20000, -1)
    for k in range(cols.shape[1]):
        assert stats.kstest(cols[:, k].numpy(), "norm", args=(500.0, 1000.0)).pvalue > 1e-3, k
        # replaced, not shifted: no trace of the true value left
        assert abs(float(torch.corrcoef(torch.stack([cols[:, k], truth[:, 0].reshape(20000, -1)[:, k]]))[0, 1])) < 0.05
    assert _max_abs_corr(cols) < 0.05
    assert torch.equal(out[:, 1], truth[:, 1])  # honest rows untouched


def test_self_position_jitter_has_the_configured_sigma():
    from scipy import stats

    d, _ = _liar_draws(SelfPositionLie(offset=(0.5, -1.0), sigma=0.3))
    own = d[:, 0]  # the liar's own entry (self_entity 0): offset + N(0, 0.3) per coordinate
    assert stats.kstest(own[:, 0].numpy(), "norm", args=(0.5, 0.3)).pvalue > 1e-3
    assert stats.kstest(own[:, 1].numpy(), "norm", args=(-1.0, 0.3)).pvalue > 1e-3
    assert _max_abs_corr(own) < 0.05
    assert (d[:, 1:] == 0).all()  # other entries honest


def test_collusion_direction_is_uniform_and_redrawn_each_step():
    from scipy import stats

    n = 20000
    rep = torch.zeros(n, 3, 2, 2, dtype=torch.float64)
    mal = torch.tensor([[True, True, False]]).expand(n, 3)
    g = torch.Generator().manual_seed(0)
    m = CollusionAttack(magnitude=2.0)
    s1 = apply_attack(rep, mal, m, g)[:, 0, 0]  # (n, 2) this step's shift per env
    s2 = apply_attack(rep, mal, m, g)[:, 0, 0]  # next step
    for s in (s1, s2):
        assert stats.kstest(torch.atan2(s[:, 1], s[:, 0]).numpy(), "uniform", args=(-math.pi, 2 * math.pi)).pvalue > 1e-3
    cos = (s1 * s2).sum(-1) / 4.0  # cosine between the two steps' directions, per env
    assert (cos < 0.99).float().mean() > 0.9  # a new direction each step ...
    assert abs(cos.mean().item()) < 0.03  # ... independent of the last one


def test_attack_fields_bounded_and_numpy_liar_indices():
    # review finding 10: huge values would give inf observations; numpy ints are fine indices
    from sim.attacks import MAX_ATTACK_ABS

    for bad in (lambda: BiasAttack(mu=1e308), lambda: BiasAttack(sigma=1e308), lambda: ReplacementAttack(high=1e9),
                lambda: CollusionAttack(magnitude=1e300), lambda: SelfPositionLie(offset=(1e300, 0.0))):
        with pytest.raises(ValueError, match="MAX_ATTACK_ABS"):
            bad()
    BiasAttack(mu=MAX_ATTACK_ABS, sigma=MAX_ATTACK_ABS)  # the bound itself is fine
    cfg = AttackConfig(BiasAttack(), malicious=(np.int64(1), np.int32(2)))
    assert cfg.malicious == (1, 2) and all(type(i) is int for i in cfg.malicious)
    assert AttackConfig(BiasAttack(), malicious=np.array([0, 2])).malicious == (0, 2)
    with pytest.raises(ValueError, match="malicious"):
        AttackConfig(BiasAttack(), malicious=(np.float64(1.0),))
    with pytest.raises(ValueError, match="malicious"):
        AttackConfig(BiasAttack(), malicious=(np.True_,))
