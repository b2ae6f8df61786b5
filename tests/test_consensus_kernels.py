"""The compiled kernels (agents.consensus.kernels) against the torch implementations they compile.

- the median kernel vs the torch general solver (the same algorithm: equal to float
  rounding), vs the torch API's default path (2-D fast path) and vs scipy, on the
  simulator's attacks (sim.attacks) at position scale, with masks, all-masked problems,
  co-located points, N = 1, 2;
- warm start = cold start, NaN init rows start cold, each problem stops on its own;
- ``state_update_np`` = ``resilience.state_update``; ``residual_update_np`` /
  ``residual_suspects_np`` = ``ResidualScorer`` (the float32 CUSUMs bit for bit);
- ``fuse_cycle`` = the gateway's torch computation of a cycle, over several cycles;
- ``geometric_median`` dispatches small CPU problems to the kernel;
- clear errors; determinism; ``import agents`` does not import numba.

numba compiles once per session (or loads its cache); sizes are small.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("numba")

import agents.consensus.geomedian as gm  # noqa: E402
from agents.consensus import kernels as K  # noqa: E402
from agents.consensus import ResidualConfig, ResidualScorer, geometric_median, state_update  # noqa: E402
from agents.consensus.reference import scipy_geometric_median  # noqa: E402
from sim.attacks import (  # noqa: E402
    BiasAttack,
    CollusionAttack,
    OnOffAttack,
    ReplacementAttack,
    SelfPositionLie,
    StealthyAttack,
    apply_attack,
)

ATTACKS = {
    "bias": BiasAttack(),  # the paper's N(500, 1000)
    "replacement": ReplacementAttack(low=-100.0, high=100.0),
    "replacement_normal": ReplacementAttack(distribution="normal"),
    "colluding": CollusionAttack(magnitude=5.0),
    "alie": StealthyAttack(),
    "alie_z3": StealthyAttack(z=3.0),
    "on_off": OnOffAttack(BiasAttack(), on_steps=1, off_steps=1),
    "self_position": SelfPositionLie(offset=(2.0, -2.0, 1.0)),
}


def claims(B, R, E, d, attack, seed, sigma=0.5, frac=0.4, t=0):
    """(B, R, E, d) float64 claims at position scale (truth U(-100, 100) m, honest noise sigma m),
    round(frac R) liars corrupted by the simulator's attack code."""
    g = torch.Generator().manual_seed(seed)
    truth = torch.rand(B, 1, E, d, generator=g, dtype=torch.float64) * 200 - 100
    rep = truth + sigma * torch.randn(B, R, E, d, generator=g, dtype=torch.float64)
    mal = torch.zeros(B, R, dtype=torch.bool)
    mal[:, : int(round(frac * R))] = True
    model = ATTACKS[attack]
    if isinstance(model, SelfPositionLie) and d != 3:
        model = SelfPositionLie(offset=(2.0,) * d)
    self_ent = torch.arange(R) % E
    return apply_attack(rep, mal, model, g, t=t, self_entity=self_ent).numpy()


def problems(X):
    """(B, R, E, d) claims -> (B*E, R, d) median problems."""
    B, R, E, d = X.shape
    return np.ascontiguousarray(X.transpose(0, 2, 1, 3).reshape(B * E, R, d))


def torch_general(P, valid=None, init=None, dtype=torch.float64):
    """The torch general solver (_solve), not the kernel."""
    old = gm.KERNEL_DISPATCH, gm.FAST_2D
    gm.KERNEL_DISPATCH, gm.FAST_2D = False, False
    try:
        m = None if valid is None else torch.tensor(valid)
        i = None if init is None else torch.tensor(init, dtype=dtype)
        return geometric_median(torch.tensor(P, dtype=dtype), mask=m, init=i).double().numpy()
    finally:
        gm.KERNEL_DISPATCH, gm.FAST_2D = old


def torch_default(P, valid=None, dtype=torch.float64):
    """The torch API with its own dispatch to the kernel off (the 2-D fast path where it applies)."""
    old = gm.KERNEL_DISPATCH
    gm.KERNEL_DISPATCH = False
    try:
        m = None if valid is None else torch.tensor(valid)
        return geometric_median(torch.tensor(P, dtype=dtype), mask=m).double().numpy()
    finally:
        gm.KERNEL_DISPATCH = old


def objective(P, y, valid=None):
    dist = np.linalg.norm(P - y[:, None], axis=-1)
    return (dist if valid is None else np.where(valid, dist, 0.0)).sum(-1)


def mask_for(P, rng, drop=0.15):
    """Random valid mask; every problem keeps at least its last (honest) reporter."""
    v = rng.random(P.shape[:2]) > drop
    v[:, -1] = True
    return v


# ----------------------------------------------------------------------------- the median


@pytest.mark.parametrize("attack", sorted(ATTACKS))
@pytest.mark.parametrize("R,E,d", [(9, 18, 3), (9, 9, 2), (5, 6, 4), (16, 8, 3)])
def test_kernel_equals_torch_on_attack_workloads(attack, R, E, d):
    """float64: the kernel and the torch general solver are one algorithm (agree to rounding,
    pinned at <= 1e-6 m); the torch API's default path and scipy agree too."""
    rng = np.random.default_rng(R * 100 + E + d)
    X = claims(2, R, E, d, attack, seed=R + E + d, t=1)
    P = problems(X)
    for valid in (None, mask_for(P, rng)):
        yk, iters, kinds = K.geometric_median_np(P, valid, return_info=True)
        assert np.isfinite(yk).all() and (kinds != K.KIND_UNCONVERGED).all()
        yg = torch_general(P, valid)
        assert np.abs(yk - yg).max() <= 1e-6, np.abs(yk - yg).max()
        yd = torch_default(P, valid)
        assert np.abs(yk - yd).max() <= 1e-6, np.abs(yk - yd).max()
        for i in range(0, len(P), 7):
            pts = P[i] if valid is None else P[i][valid[i]]
            ref = scipy_geometric_median(pts)
            assert np.abs(yk[i] - ref).max() <= 1e-6, (i, np.abs(yk[i] - ref).max())


@pytest.mark.parametrize("attack", ["bias", "alie", "colluding"])
def test_kernel_float32_matches_torch_float32_and_scipy(attack):
    """float32 inputs: solved with float32's tolerances (in float64 arithmetic), returned as
    float32; within the project's float32 tolerance of torch float32 and of scipy."""
    X = claims(2, 9, 18, 3, attack, seed=3).astype(np.float32)
    P = problems(X)
    yk = K.geometric_median_np(P)
    assert yk.dtype == np.float32
    yt = torch_default(P, dtype=torch.float32)
    Pr = P.astype(np.float64)
    ref = np.stack([scipy_geometric_median(p) for p in Pr])
    spread = np.median(np.linalg.norm(Pr - ref[:, None], axis=-1), axis=-1)
    scale = np.maximum(np.linalg.norm(ref, axis=-1), spread)
    for y in (yk, yt):
        assert (np.linalg.norm(y.astype(np.float64) - ref, axis=-1) / scale).max() <= 1e-5
    assert (np.linalg.norm(yk.astype(np.float64) - yt, axis=-1) / scale).max() <= 2e-5


def test_kernel_on_hard_sets_data_points_small_n_and_masks():
    """Co-located points (the median on a data point, bit-exact), n = 1, 2, collinear sets,
    all-masked problems (NaN, KIND_EMPTY), masked rows holding NaN, one valid point."""
    rng = np.random.default_rng(0)
    # median on a coincident cluster: returned exactly, certified at the medoid
    P = np.array([[[0.3, -0.7, 5.0]] * 5 + [[500.0, 20.0, 1.0], [-800.0, 3.0, 0.0], [1.0, 900.0, 2.0], [40.0, 40.0, 40.0]]])
    y, it, kind = K.geometric_median_np(P, return_info=True)
    assert np.array_equal(y[0], P[0, 0]) and kind[0] == K.KIND_DATAPOINT and it[0] == 0
    # N = 1 and N = 2 (any point of the segment minimises: same F as torch)
    one = rng.normal(size=(4, 1, 3))
    assert np.array_equal(K.geometric_median_np(one), one[:, 0])
    two = rng.normal(size=(6, 2, 3)) * 50
    y2 = K.geometric_median_np(two)
    np.testing.assert_allclose(objective(two, y2), np.linalg.norm(two[:, 0] - two[:, 1], axis=-1), rtol=1e-12)
    np.testing.assert_allclose(y2, torch_general(two), atol=1e-9)
    # collinear: F equals the reference's
    t = rng.normal(size=(5, 7, 1))
    line = np.concatenate([t, 2 * t + 1, -t], -1)
    yl = K.geometric_median_np(line)
    ref = np.stack([scipy_geometric_median(x) for x in line])
    assert np.all(objective(line, yl) <= objective(line, ref) * (1 + 1e-9) + 1e-12)
    # masks: NaN rows masked out, an all-masked problem, a problem with one valid point
    X = claims(1, 9, 6, 3, "bias", seed=5)
    P = problems(X)
    valid = np.ones(P.shape[:2], bool)
    valid[0] = False  # all masked
    valid[1, :8] = False  # one valid point
    valid[2, 3] = False
    P[2, 3] = np.nan
    P[0] = np.nan
    y, it, kind = K.geometric_median_np(P, valid, return_info=True)
    assert np.isnan(y[0]).all() and kind[0] == K.KIND_EMPTY
    assert np.array_equal(y[1], P[1, 8]) and kind[1] == K.KIND_DATAPOINT
    assert np.isfinite(y[1:]).all()
    np.testing.assert_allclose(y[1:], torch_general(np.where(valid[1:, :, None], P[1:], 0.0), valid[1:]), atol=1e-9)
    # the torch API keeps raising on all-masked problems (through the kernel too)
    with pytest.raises(ValueError, match="every reporter masked"):
        geometric_median(torch.tensor(np.nan_to_num(P)), mask=torch.tensor(valid))
    # huge coordinates are rescaled by a power of two (exactly)
    vast = np.array([[[1e200, 0.0], [3e200, 0.0], [3e200, 1e200]]])
    np.testing.assert_allclose(K.geometric_median_np(vast) / 1e200, K.geometric_median_np(vast / 1e200), rtol=1e-12)


def test_weights_equal_repeated_points():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(1, 7, 3)) * 10
    w = rng.integers(1, 4, (1, 7)).astype(np.float64)
    rep = np.repeat(X[0], w[0].astype(int), axis=0)[None]
    np.testing.assert_allclose(K.geometric_median_np(X, weights=w), K.geometric_median_np(rep), atol=1e-8)
    old = gm.KERNEL_DISPATCH
    gm.KERNEL_DISPATCH = False
    try:
        yt = geometric_median(torch.tensor(X), weights=torch.tensor(w)).numpy()
    finally:
        gm.KERNEL_DISPATCH = old
    np.testing.assert_allclose(K.geometric_median_np(X, weights=w), yt, atol=1e-9)


@pytest.mark.parametrize("d", [2, 3])
def test_warm_start_gives_the_cold_answer_and_nan_rows_start_cold(d):
    X = claims(2, 9, 18, d, "bias", seed=11)
    P = problems(X)
    cold, it_c, kind_c = K.geometric_median_np(P, return_info=True)
    rng = np.random.default_rng(1)
    init = cold + rng.normal(0, 0.3, cold.shape)  # the previous cycle's medians, moved
    init[::5] = np.nan  # entities with no previous median
    warm, it_w, kind_w = K.geometric_median_np(P, init=init, return_info=True)
    # the same median: both stop within the solver's accuracy (the quadratic-convergence stop
    # leaves up to ~1e-8 x the honest spread here), far inside the 1e-6 m contract
    assert np.abs(warm - cold).max() <= 1e-6
    assert np.array_equal(warm[::5], cold[::5]) and np.array_equal(it_w[::5], it_c[::5])  # cold rows: same path
    # the torch solvers take the same warm start (NaN rows cold there too)
    np.testing.assert_allclose(torch_general(P, init=init), warm, atol=1e-6)
    old = gm.KERNEL_DISPATCH
    gm.KERNEL_DISPATCH = False
    try:
        yt = geometric_median(torch.tensor(P), init=torch.tensor(init)).numpy()
    finally:
        gm.KERNEL_DISPATCH = old
    assert np.isfinite(yt).all() and np.abs(yt - cold).max() <= 1e-6
    # starting at the answer: no more iterations than cold
    again, it_a, _ = K.geometric_median_np(P, init=cold, return_info=True)
    assert np.abs(again - cold).max() <= 1e-6 and (it_a <= it_c + 1).all()


def test_each_problem_stops_on_its_own_and_max_iter():
    X = claims(1, 9, 18, 3, "bias", seed=4)
    P = problems(X)
    P[0, :5] = P[0, 5]  # a median on a data point: certified at the medoid, 0 iterations
    y, it, kind = K.geometric_median_np(P, return_info=True)
    assert it[0] == 0 and kind[0] == K.KIND_DATAPOINT
    assert len(set(it.tolist())) > 1  # not all problems ran the same number of iterations
    y1, it1, kind1 = K.geometric_median_np(P, max_iter=1, return_info=True)
    assert it1.max() == 1 and (kind1 == K.KIND_UNCONVERGED).any() and np.isfinite(y1).all()


def test_deterministic():
    X = claims(2, 9, 18, 3, "alie", seed=9)
    P = problems(X)
    a = K.geometric_median_np(P)
    b = K.geometric_median_np(P.copy())
    assert np.array_equal(a, b)


def test_errors_are_named():
    P = np.zeros((2, 3, 3))
    with pytest.raises(ValueError, match=r"points must have shape \(P, N, d\)"):
        K.geometric_median_np(np.zeros((3, 3)))
    with pytest.raises(TypeError, match="points must be a numpy array"):
        K.geometric_median_np([[[0.0, 0.0]]])
    with pytest.raises(ValueError, match="float64"):
        K.geometric_median_np(P.astype(np.complex128))
    with pytest.raises(ValueError, match="valid must be a bool"):
        K.geometric_median_np(P, np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"valid must have shape \(2, 3\)"):
        K.geometric_median_np(P, np.ones((2, 4), bool))
    with pytest.raises(ValueError, match=r"init must have shape \(2, 3\)"):
        K.geometric_median_np(P, init=np.zeros((2, 2)))
    bad = P.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="1 unmasked points are NaN/inf"):
        K.geometric_median_np(bad)
    v = np.ones((2, 3), bool)
    v[1, 2] = False
    assert np.isfinite(K.geometric_median_np(bad, v)).all()  # masked NaN: fine
    with pytest.raises(ValueError, match="weights must be finite and >= 0"):
        K.geometric_median_np(P, weights=-np.ones((2, 3)))
    with pytest.raises(ValueError, match="tol"):
        K.geometric_median_np(P, tol=2.0)
    with pytest.raises(ValueError, match="max_iter"):
        K.geometric_median_np(P, max_iter=0)
    st = K.ResidualState.zeros(3, 2, 3)
    with pytest.raises(ValueError, match=r"claims must be \(R, E, d\)"):
        K.fuse_cycle(np.zeros((3, 2)), state=st)
    with pytest.raises(ValueError, match=r"state.llr must be a C-contiguous float32 array of shape \(4,\)"):
        K.fuse_cycle(np.zeros((4, 2, 3)), state=st)
    with pytest.raises(ValueError, match="beta must be finite and >= 0"):
        K.fuse_cycle(np.zeros((3, 2, 3)), state=st, beta=float("nan"))
    with pytest.raises(ValueError, match=r"consensus must be \(E, d\)"):
        K.state_update_np(np.zeros((3, 2, 3)), np.zeros((3, 3)), 1.0, np.ones(2))
    with pytest.raises(ValueError, match="a valid report"):
        K.residual_update_np(st, np.full((3, 2, 3), np.nan), np.zeros((2, 3)), np.ones((3, 2), bool))


# ----------------------------------------------------------------------------- dispatch


def test_geometric_median_dispatches_small_cpu_problems_to_the_kernel(monkeypatch):
    calls = []
    real = K._solve_arrays
    monkeypatch.setattr(K, "_solve_arrays", lambda *a, **k: calls.append(a[0].shape) or real(*a, **k))
    monkeypatch.setattr(gm, "KERNEL_DISPATCH", True)
    X = torch.tensor(problems(claims(1, 9, 18, 3, "bias", seed=1)))
    y, info = geometric_median(X, return_info=True)
    assert calls == [(18, 9, 3)]
    assert info.n_unconverged == 0 and 0 <= info.n_at_datapoint <= 18
    np.testing.assert_allclose(y.numpy(), torch_general(X.numpy()), atol=1e-9)
    # numpy in -> numpy out, batch dims kept, float32 kept
    yn = geometric_median(X.numpy().reshape(2, 9, 9, 3).astype(np.float32))
    assert isinstance(yn, np.ndarray) and yn.shape == (2, 9, 3) and yn.dtype == np.float32
    # above the crossover, torch runs
    monkeypatch.setattr(gm, "KERNEL_MAX_WORK", 10)
    n = len(calls)
    geometric_median(X)
    assert len(calls) == n
    assert gm.kernel_dispatch(X.reshape(-1, 9, 3)[:1]) and not gm.kernel_dispatch(X.reshape(-1, 9, 3))
    monkeypatch.setattr(gm, "KERNEL_MAX_WORK", 1 << 21)
    assert gm.kernel_dispatch(torch.zeros(8192, 9, 2)) and not gm.kernel_dispatch(torch.zeros(8193, 9, 3))
    assert gm.kernel_dispatch(torch.zeros(16384, 33, 3, dtype=torch.float64))
    assert not gm.kernel_dispatch(torch.zeros(1 << 17, 17, 3, dtype=torch.float64))
    assert not gm.kernel_dispatch(torch.zeros(4, 9, 3, dtype=torch.float16))
    assert not gm.kernel_dispatch(torch.zeros(4, 9, 3, device="meta"))  # not CPU (GPU tensors): torch


def test_import_agents_does_not_import_numba():
    code = "import sys, agents, agents.consensus, agents.consensus.kernels; print('numba' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False"


# ----------------------------------------------------------------------------- state update, residuals


def test_state_update_equals_resilience():
    rng = np.random.default_rng(3)
    own = rng.normal(size=(9, 18, 3)) * 50
    cons = rng.normal(size=(18, 3)) * 50
    n = rng.integers(0, 10, 18).astype(np.float64)
    for beta in (0.0, 1.0, 2.5, 7.0):
        got = K.state_update_np(own, cons, beta, n)
        want = state_update(torch.tensor(own)[None], torch.tensor(cons)[None, None], beta,
                            torch.tensor(n)[None, None, :, None])[0].numpy()
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("drift", [True, False])
def test_residual_update_and_suspects_equal_resilience(drift):
    """Several steps of a stealthy + a bias attack with masks: the numpy state equals the
    ResidualScorer's (the float32 CUSUMs bit for bit), flags, suspects and scores too."""
    R, E, d = 9, 18, 3
    cfg = ResidualConfig(sensor_noise=0.5, r_min=0.5, drift=drift, drift_min_steps=2)
    sc = ResidualScorer(cfg)
    st = K.ResidualState.zeros(R, E, d)
    rng = np.random.default_rng(4)
    for t in range(8):
        X = claims(1, R, E, d, "alie_z3" if t % 2 else "bias", seed=t, frac=0.3)[0]
        valid = rng.random((R, E)) > 0.1
        X[~valid] = np.nan
        med = K.geometric_median_np(np.ascontiguousarray(X.transpose(1, 0, 2)), np.ascontiguousarray(valid.T))
        med_c = np.where(np.isnan(med), 0.0, med)
        valid &= ~np.isnan(med).any(-1)[None]
        flags = K.residual_update_np(st, X, med_c, valid, cfg)
        want = sc.update(torch.tensor(np.where(valid[..., None], X, 0.0))[None], torch.tensor(med_c)[None],
                         torch.tensor(valid)[None])[0].numpy()
        np.testing.assert_array_equal(flags, want)
        np.testing.assert_array_equal(st.llr, sc.llr[0].numpy())
        np.testing.assert_array_equal(st.llr_entity, sc.llr_entity[0].numpy())
        np.testing.assert_array_equal(st.flags, sc.flags[0].numpy())
        np.testing.assert_array_equal(st.checks, sc.checks[0].numpy())
        np.testing.assert_allclose(st.rsum, sc.rsum[0].numpy(), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(st.rcnt, sc.rcnt[0].numpy())
        np.testing.assert_array_equal(st.steps, sc.steps[0].numpy())
        sus, score = K.residual_suspects_np(st, cfg)
        np.testing.assert_array_equal(sus, sc.suspects()[0].numpy())
        np.testing.assert_allclose(score, sc.score()[0].numpy(), rtol=1e-12, atol=1e-12)
    assert sus[:3].all() and not sus[3:].any()  # the liars, found


# ----------------------------------------------------------------------------- the whole cycle


def torch_cycle(rep_np, scorer, beta, do_su):
    """The gateway's cycle in torch (bridge/gateway.py _fuse_arrays + _shortcut, geomed_su)."""
    from agents.consensus import make_defense

    rep = torch.tensor(rep_np)
    R, E, d = rep.shape
    valid = torch.isfinite(rep).all(-1)
    mask = valid.any(-1)
    clean = torch.where(valid[..., None], rep, 0.0)
    ref = torch.full((E, d), float("nan"), dtype=torch.float64)
    has = valid.any(0)
    old = gm.KERNEL_DISPATCH
    gm.KERNEL_DISPATCH = False
    try:
        if bool(has.any()):
            idx = torch.nonzero(has).squeeze(-1)
            ref[idx] = geometric_median(clean.transpose(0, 1)[idx], mask=valid.transpose(0, 1)[idx])
    finally:
        gm.KERNEL_DISPATCH = old
    ref_c = torch.where(has[:, None], ref, torch.zeros_like(ref))
    flags = scorer.update(clean[None], ref_c[None], (valid & has[None])[None])[0]
    suspects = scorer.suspects()[0] & mask
    own = torch.where(valid[..., None], rep, ref[None].expand_as(rep))
    if do_su:
        n = valid.sum(0).to(own.dtype)[None, None, :, None]
        fused = torch.where(has[None, :, None], state_update(own[None], ref[None, None], beta, n)[0], own)
    else:
        fused = torch.where(has[None, :, None], ref[None].expand_as(own), own)
    base = make_defense("mean")(own[None], rep[None], mask[None])[0]
    return ref.numpy(), fused.numpy(), base.numpy(), flags.numpy(), suspects.numpy(), scorer.score()[0].numpy()


@pytest.mark.parametrize("do_su,beta", [(True, 1.0), (False, 0.0)])
def test_fuse_cycle_equals_the_gateway_torch_cycle(do_su, beta):
    R, E, d = 9, 18, 3
    cfg = ResidualConfig(sensor_noise=0.0, r_min=0.5, alarm=6.9)
    sc = ResidualScorer(cfg)
    st = K.ResidualState.zeros(R, E, d)
    rng = np.random.default_rng(7)
    prev = None
    for t in range(6):
        X = claims(1, R, E, d, "bias" if t % 3 else "colluding", seed=20 + t, sigma=0.2)[0]
        X[rng.random((R, E)) < 0.1] = np.nan  # lost claims
        X[:, 4] = np.nan  # an entity nobody reports
        X[5] = np.nan  # a reporter with nothing this cycle
        out = K.fuse_cycle(X, state=st, cfg=cfg, beta=beta, state_update=do_su, init=prev)
        med, fused, base, flags, sus, score = torch_cycle(X, sc, beta, do_su)
        assert np.isnan(out.median[4]).all() and np.isnan(out.fused[:, 4]).all() and np.isnan(out.mean[4]).all()
        np.testing.assert_allclose(out.median, med, rtol=0, atol=1e-6)
        np.testing.assert_allclose(out.fused, fused, rtol=0, atol=1e-6)
        np.testing.assert_allclose(out.mean, base[0], rtol=1e-12, atol=1e-9)
        assert np.allclose(base, base[:1], equal_nan=True)  # the baseline is the same for every receiver
        np.testing.assert_array_equal(out.flags, flags)
        np.testing.assert_array_equal(out.suspects, sus)
        np.testing.assert_allclose(out.scores, score, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(out.valid, np.isfinite(X).all(-1))
        np.testing.assert_array_equal(out.n, np.isfinite(X).all(-1).sum(0))
        np.testing.assert_array_equal(st.llr, sc.llr[0].numpy())
        prev = out.median  # warm start from the previous cycle (NaN rows: cold)
    assert out.suspects[:4].all()  # the liars (4 of 9 colluding also drag the median onto some honest ones)
    # an extra mask drops claims like NaN does
    m = np.ones((R, E), bool)
    m[0] = False
    st2 = K.ResidualState.zeros(R, E, d)
    a = K.fuse_cycle(X, m, state=st2, cfg=cfg)
    Xm = X.copy()
    Xm[0] = np.nan
    b = K.fuse_cycle(Xm, state=K.ResidualState.zeros(R, E, d), cfg=cfg)
    np.testing.assert_array_equal(np.nan_to_num(a.median), np.nan_to_num(b.median))


def test_quadratic_stop_waits_for_the_local_regime():
    """4 liars among 8 claims (losses left half): the median-distance scale is ~750 m, and
    the rate measured from a first Newton step outside the quadratic regime predicted 1e-11 m
    where the next step was 2e-6 m. The stop now waits for a step small next to the nearest
    data point: torch (general and fast paths) and the kernel land on scipy's median."""
    pts = np.array([[1063.85708467, 771.71841536, -136.75816639], [346.52147275, -189.67161478, 1637.53564164],
                    [1989.09113228, -188.74394471, -287.01405546], [-638.53642398, 2678.75302147, -611.51082514],
                    [-32.35628036, -77.68855086, -34.83938549], [-32.20670168, -77.9374274, -35.07675303],
                    [-32.34537768, -77.91222038, -34.83419972], [-32.02404988, -77.61276431, -34.97207697]])
    ref = scipy_geometric_median(pts)
    for P in (pts[None], pts[None, :, :2]):
        r = ref if P.shape[-1] == 3 else scipy_geometric_median(P[0])
        for y in (K.geometric_median_np(P), torch_general(P), torch_default(P)):
            assert np.abs(y[0] - r).max() <= 1e-8, np.abs(y[0] - r).max()
