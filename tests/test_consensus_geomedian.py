"""Geometric median: exactness vs the scipy reference, edge cases, dtype/IO, and properties (hypothesis).

Tests of the public behaviour run through both solvers behind ``geometric_median``: the
torch solvers (``torch``) and the compiled kernel that small CPU problems are dispatched to
(``kernel``, agents.consensus.kernels); tests of a torch solver's own code paths pin
``torch``. Kernel-specific tests: tests/test_consensus_kernels.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.consensus import c_alpha, coordinate_median, geometric_median
from agents.consensus.reference import scipy_geometric_median


@pytest.fixture(params=["torch", "kernel"])
def solver(request, monkeypatch):
    """Run the test through the torch solvers or through the compiled kernel."""
    import agents.consensus.geomedian as gm

    if request.param == "kernel":
        pytest.importorskip("numba")
        monkeypatch.setattr(gm, "KERNEL_DISPATCH", True)
        monkeypatch.setattr(gm, "KERNEL_MAX_WORK", 1 << 40)
        monkeypatch.setattr(gm, "KERNEL_MAX_PROBLEMS_F32", 1 << 40)
    else:
        monkeypatch.setattr(gm, "KERNEL_DISPATCH", False)
    return request.param


@pytest.fixture
def torch_solver(monkeypatch):
    """Pin the torch solvers (the test is about their code paths)."""
    import agents.consensus.geomedian as gm

    monkeypatch.setattr(gm, "KERNEL_DISPATCH", False)


def workload(B, N, d, rng, frac=0.4):
    """Issue-3 workload: honest truth + N(0, 1), round(frac N) liars with bias N(500, 1000)."""
    E = 2 * N
    truth = rng.uniform(-1, 1, (B, E, 1, d))
    X = truth + rng.normal(0, 1, (B, E, N, d))
    k = int(round(frac * N))
    X[:, :, :k] += rng.normal(500, 1000, (B, E, k, d))
    return X.reshape(-1, N, d)


def rel_err(y, ref, X):
    spread = np.median(np.linalg.norm(X - ref[:, None], axis=-1), axis=-1)
    return np.linalg.norm(y - ref, axis=-1) / np.maximum(np.linalg.norm(ref, axis=-1), spread)


def objective(X, y):
    return np.linalg.norm(X - y, axis=-1).sum(-1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("N,d", [(3, 2), (5, 4), (9, 2), (17, 2), (33, 4)])
@pytest.mark.usefixtures("solver")
def test_matches_scipy_reference_on_benchmark_workload(N, d, dtype):
    rng = np.random.default_rng(N * 10 + d)
    X = workload(3, N, d, rng)[:40]
    Xt = torch.tensor(X, dtype=dtype)
    y, info = geometric_median(Xt, return_info=True)
    assert y.dtype == dtype and y.shape == (len(X), d)
    assert info.n_unconverged == 0
    Xr = Xt.double().numpy()  # the exact minimiser of the (rounded) input
    ref = np.stack([scipy_geometric_median(x) for x in Xr])
    err = rel_err(y.double().numpy(), ref, Xr)
    assert err.max() <= 1e-5, err.max()
    # and it is a minimiser: F no larger than the reference's (up to rounding)
    f_ours, f_ref = objective(Xr, y.double().numpy()[:, None]), objective(Xr, ref[:, None])
    assert np.all(f_ours <= f_ref * (1 + 1e-6))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.usefixtures("solver")
def test_matches_scipy_with_small_sensor_noise(dtype):
    """The simulator's case: honest spread 0.01 (not 1) next to liars ~1e3 away. float32 F
    cannot tell close data points apart there; the solver must still land on the exact one."""
    g = torch.Generator().manual_seed(0)
    truth = torch.rand(64, 1, 18, 2, generator=g) * 2 - 1
    X = truth + 0.01 * torch.randn(64, 9, 18, 2, generator=g)
    X[:, :4] += 500 + 1000 * torch.randn(64, 4, 18, 2, generator=g)
    X = X.transpose(1, 2).reshape(-1, 9, 2).to(dtype)[:300]
    y = geometric_median(X)
    Xr = X.double().numpy()
    ref = np.stack([scipy_geometric_median(x) for x in Xr])
    assert rel_err(y.double().numpy(), ref, Xr).max() <= 1e-5


@pytest.mark.usefixtures("solver")
def test_median_on_a_data_point_is_exact():
    # 5 honest points at the same place + 4 liars: the median is that point, bit-exact
    X = torch.tensor([[[0.3, -0.7]] * 5 + [[500.0, 20.0], [-800.0, 3.0], [1.0, 900.0], [40.0, 40.0]]], dtype=torch.float64)
    y = geometric_median(X)
    assert torch.equal(y[0], X[0, 0])
    # the optimality test also certifies a strict data-point median (3 points, wide angle)
    X = torch.tensor([[[0.0, 0.0], [1.0, 0.05], [-1.0, 0.05]]], dtype=torch.float64)
    assert torch.equal(geometric_median(X)[0], X[0, 0])


@pytest.mark.usefixtures("solver")
def test_small_and_degenerate_sets_are_finite():
    assert torch.equal(geometric_median(torch.tensor([[1.5, -2.0]])), torch.tensor([1.5, -2.0]))
    two = torch.tensor([[0.0, 0.0], [2.0, 2.0]], dtype=torch.float64)
    y = geometric_median(two)  # any point of the segment minimises; we get a finite one on it
    assert torch.isfinite(y).all() and math.isclose(objective(two.numpy(), y.numpy()), math.sqrt(8), rel_tol=1e-12)
    same = torch.ones(4, 3)
    assert torch.equal(geometric_median(same), torch.ones(3))
    line = torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [10.0, 10.0]], dtype=torch.float64)
    y = geometric_median(line)
    f_best = objective(line.numpy(), np.array([1.5, 1.5]))
    assert torch.isfinite(y).all() and objective(line.numpy(), y.numpy()) <= f_best * (1 + 1e-12)
    huge = torch.tensor([[1e6, 1e6], [1e6 + 1, 1e6], [1e6, 1e6 + 1]], dtype=torch.float32)
    y = geometric_median(huge)
    assert torch.isfinite(y).all() and (y - 1e6).abs().max() < 1.0
    # squared distances would overflow float32 here; the solver rescales by a power of two
    vast = torch.tensor([[1e38, 0.0], [3e38, 0.0], [3e38, 1e38]], dtype=torch.float32)
    torch.testing.assert_close(geometric_median(vast) / 1e38, geometric_median(vast.double() / 1e38).float())


@pytest.mark.usefixtures("solver")
def test_mask_weights_and_batch_dims():
    rng = np.random.default_rng(0)
    X = torch.tensor(rng.normal(size=(2, 3, 7, 2)))
    mask = torch.tensor(rng.random((2, 3, 7)) > 0.3)
    mask[..., 0] = True
    y = geometric_median(X, mask=mask)
    assert y.shape == (2, 3, 2)
    for i in range(2):
        for j in range(3):
            sub = X[i, j][mask[i, j]].numpy()
            np.testing.assert_allclose(y[i, j].numpy(), scipy_geometric_median(sub), atol=1e-7)
    # integer weights == repeating points
    w = torch.tensor(rng.integers(1, 4, (7,)), dtype=torch.float64)
    rep = torch.repeat_interleave(X[0, 0], w.long(), dim=0)
    np.testing.assert_allclose(geometric_median(X[0, 0], weights=w).numpy(), geometric_median(rep).numpy(), atol=1e-8)
    # masked-out NaNs are ignored; numpy in -> numpy out
    Xn = X.numpy().copy()
    Xn[0, 0, 1] = np.nan
    m = mask.numpy().copy()
    m[0, 0, 1] = False
    out = geometric_median(Xn, mask=m)
    assert isinstance(out, np.ndarray) and np.isfinite(out).all()


@pytest.mark.usefixtures("solver")
def test_bad_input_gives_clear_errors():
    with pytest.raises(ValueError, match="every reporter masked"):
        geometric_median(torch.zeros(2, 3, 2), mask=torch.zeros(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="NaN"):
        geometric_median(torch.tensor([[0.0, float("nan")], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="weights"):
        geometric_median(torch.zeros(3, 2), weights=torch.tensor([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match=r"\(\.\.\., n, d\)"):
        geometric_median(torch.zeros(3))
    with pytest.raises(ValueError, match="mask must be boolean"):
        geometric_median(torch.zeros(3, 2), mask=torch.ones(3))


def test_coordinate_median_matches_numpy():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(50, 6, 3))
    np.testing.assert_allclose(coordinate_median(X), np.median(X, axis=1))
    np.testing.assert_allclose(coordinate_median(X[:, :5]), np.median(X[:, :5], axis=1))


# ----------------------------------------------------------------------------- properties

coords = st.floats(-100, 100, allow_nan=False, width=64)


def point_sets(min_n=1, max_n=9, d=2):
    return st.integers(min_n, max_n).flatmap(lambda n: arrays(np.float64, (n, d), elements=coords))


def _close(a, b, X, tol=1e-6):
    scale = 1.0 + np.abs(X).max()
    return np.linalg.norm(np.asarray(a) - np.asarray(b)) <= tol * scale


def _unique(X):
    """Skip collinear sets (their median may be a whole segment)."""
    if len(X) < 3:
        return False
    Y = X - X.mean(0)
    s = np.linalg.svd(Y, compute_uv=False)
    return s[-1] > 1e-3 * max(s[0], 1e-12)


@pytest.mark.parametrize("v", [2.2250738585e-311, 5e-324, 1e-310, 1e300])
@pytest.mark.usefixtures("solver")
def test_subnormal_and_huge_coordinates(v):
    """Found by hypothesis: three equal subnormal points gave NaN in the kernel (its 2^-k scale factor overflowed to
    inf); both solvers scale with ldexp per coordinate and return the point itself."""
    X = np.full((3, 2), v)
    np.testing.assert_array_equal(np.asarray(geometric_median(X)), X[0])
    Y = np.array([[v, 0.0], [0.0, v], [-v, -v], [v, v]])
    y = np.asarray(geometric_median(Y))
    assert np.isfinite(y).all() and np.abs(y).max() <= v


@settings(max_examples=40, deadline=None)
@given(point_sets(3, 9), st.randoms(use_true_random=False))
@pytest.mark.usefixtures("solver")
def test_permutation_invariance(X, rnd):
    perm = list(range(len(X)))
    rnd.shuffle(perm)
    a = geometric_median(X)
    b = geometric_median(X[perm])
    if _unique(X):
        assert _close(a, b, X)
    else:
        assert abs(objective(X, a) - objective(X, b)) <= 1e-9 * (1 + objective(X, a))


@settings(max_examples=40, deadline=None)
@given(point_sets(3, 9), arrays(np.float64, (2,), elements=coords), st.floats(0, 2 * math.pi))
@pytest.mark.usefixtures("solver")
def test_translation_and_rotation_equivariance(X, t, theta):
    Rm = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    a = geometric_median(X)
    b = geometric_median(X @ Rm.T + t)
    if _unique(X):
        assert _close(a @ Rm.T + t, b, X + t)
    assert abs(objective(X @ Rm.T + t, b) - objective(X, a)) <= 1e-8 * (1 + objective(X, a))


@settings(max_examples=40, deadline=None)
@given(point_sets(3, 12))
@pytest.mark.usefixtures("solver")
def test_agrees_with_scipy_reference(X):
    y = geometric_median(X)
    ref = scipy_geometric_median(X)
    assert objective(X, y) <= objective(X, ref) * (1 + 1e-9) + 1e-9
    if _unique(X):
        assert _close(y, ref, X, tol=1e-5)


@settings(max_examples=40, deadline=None)
@given(
    st.integers(5, 15),
    st.floats(0.05, 0.45),
    st.integers(0, 2**31 - 1),
    st.floats(1.0, 1e4),
)
@pytest.mark.usefixtures("solver")
def test_lemma1_breakdown(n, alpha, seed, far):
    """Fewer than alpha*n arbitrary outliers: the median stays within C_alpha * r of a ball
    B(z, r) holding the rest (Lemma 1, contrapositive)."""
    rng = np.random.default_rng(seed)
    k = int(math.ceil(alpha * n)) - 1  # strictly fewer than alpha * n outliers
    r = 1.0
    z = rng.uniform(-5, 5, 2)
    ang = rng.uniform(0, 2 * np.pi, n - k)
    rad = r * np.sqrt(rng.uniform(0, 1, n - k))
    inliers = z + np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    outliers = rng.normal(0, far, (k, 2)) + far  # arbitrary, possibly colluding far away
    X = np.concatenate([inliers, outliers])
    y = geometric_median(X)
    assert np.linalg.norm(y - z) <= c_alpha(alpha) * r * (1 + 1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.usefixtures("torch_solver")
def test_large_batch_paths_agree_with_small_batches(dtype, masked):
    """Big batches take other code paths (sorting-network scale, pairwise medoid loop,
    loop one-hot); they must give the same exact medians as small batches and scipy."""
    rng = np.random.default_rng(7 + masked)
    X = torch.tensor(workload(150, 9, 2, rng)[:2600], dtype=dtype)  # > NETWORK_MIN_A problems
    mask = None
    if masked:
        mask = torch.tensor(rng.random((len(X), 9)) > 0.2)
        mask[:, 5] = True  # every problem keeps an honest reporter
    big = geometric_median(X, mask=mask)
    small = torch.cat([geometric_median(X[a : a + 40], mask=None if mask is None else mask[a : a + 40]) for a in range(0, len(X), 40)])
    assert torch.isfinite(big).all()
    Xr = X.double().numpy()
    mr = np.ones((len(X), 9), bool) if mask is None else mask.numpy()
    idx = np.arange(0, len(X), 37)
    ref = np.stack([scipy_geometric_median(Xr[i][mr[i]]) for i in idx])
    spread = np.array([np.median(np.linalg.norm(Xr[i][mr[i]] - r, axis=-1)) for i, r in zip(idx, ref)])
    scale = np.maximum(np.linalg.norm(ref, axis=-1), spread)
    for y in (big, small):
        err = np.linalg.norm(y.double().numpy()[idx] - ref, axis=-1) / scale
        assert err.max() <= 1e-5, err.max()
    ys, yb = small.double().numpy(), big.double().numpy()
    spread_all = np.median(np.linalg.norm(Xr - ys[:, None], axis=-1), axis=-1)
    assert (np.linalg.norm(yb - ys, axis=-1) / np.maximum(np.linalg.norm(ys, axis=-1), spread_all)).max() <= 2e-5


# ----------------------------------------------------------------------------- the 2-D equal-weight path


def _adversarial_2d(rng, offset):
    """Hard 2-D sets: coincident clusters (the median on them or beside them), collinear
    sets, n = 2, near-coincident points next to far liars (where the float32 medoid can
    miss the data point that is the median), mirror-symmetric ties, a large offset (within
    the dtype's resolution of the spread)."""
    sets = []
    for _ in range(40):
        n = int(rng.integers(3, 12))
        X = rng.normal(0, 1, (n, 2))
        k = int(rng.integers(1, n))
        X[:k] = X[0]  # a coincident cluster
        X[n - 1] += rng.normal(0, 1000, 2)
        sets.append(X)
    for _ in range(20):
        n = int(rng.integers(3, 10))
        t = rng.normal(0, 1, (n, 1))
        sets.append(np.concatenate([t, 2 * t + 1], 1))  # collinear
    for _ in range(10):
        sets.append(rng.normal(0, 1, (2, 2)))  # n = 2: a whole segment minimises
    for _ in range(30):
        n = 9
        X = 0.01 * rng.normal(0, 1, (n, 2)) + rng.uniform(-1, 1, 2)
        X[:4] += rng.normal(500, 1000, (4, 2))  # the simulator's case: tiny spread, far liars
        sets.append(X)
    for _ in range(10):
        a = rng.uniform(0, 2 * np.pi)
        sq = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)], [-np.cos(a), -np.sin(a)], [np.sin(a), -np.cos(a)]])
        sets.append(np.concatenate([sq, sq[:1]]))  # symmetric: every corner has the same F
    for _ in range(10):
        sets.append(rng.normal(0, 1, (7, 2)) + offset)
    return sets


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.usefixtures("torch_solver")
def test_fast_2d_path_agrees_with_general_path_and_scipy(dtype, monkeypatch):
    """Equal weights in 2-D take their own solver (FAST_2D); it must give the general
    solver's exact medians, and scipy's, on the benchmark workload and on hard sets."""
    import agents.consensus.geomedian as gm

    rng = np.random.default_rng(11)
    work = [x for N in (3, 5, 9) for x in workload(2, N, 2, rng)[:60]]
    sets = work + _adversarial_2d(rng, 1e3 if dtype == torch.float32 else 1e6)
    groups: dict[int, list] = {}
    for x in sets:
        groups.setdefault(len(x), []).append(x)
    for n, xs in groups.items():
        X = torch.tensor(np.stack(xs), dtype=dtype)
        assert gm.FAST_2D
        fast, info = geometric_median(X, return_info=True)
        monkeypatch.setattr(gm, "FAST_2D", False)
        general = geometric_median(X)
        monkeypatch.setattr(gm, "FAST_2D", True)
        assert torch.isfinite(fast).all() and info.n_unconverged == 0
        Xr = X.double().numpy()
        ref = np.stack([scipy_geometric_median(x) for x in Xr])
        f_ref = objective(Xr, ref[:, None])
        for y in (fast, general):
            yr = y.double().numpy()
            f = objective(Xr, yr[:, None])
            assert np.all(f <= f_ref * (1 + 1e-6) + 1e-12), (n, (f / f_ref).max())
            unique = np.array([_unique(x) for x in Xr])
            if unique.any():
                assert rel_err(yr[unique], ref[unique], Xr[unique]).max() <= 1e-5, n
        if unique.any():
            fr, gr = fast.double().numpy()[unique], general.double().numpy()[unique]
            assert rel_err(fr, gr, Xr[unique]).max() <= 2e-5, n


@pytest.mark.usefixtures("torch_solver")
def test_fast_2d_path_data_points_warm_start_and_uniform_weights():
    # a median on a coincident cluster is returned bit-exact
    X = torch.tensor([[[0.3, -0.7]] * 3 + [[500.0, 20.0], [-800.0, 3.0]]], dtype=torch.float32)
    assert torch.equal(geometric_median(X)[0], X[0, 0])
    # equal weights other than 1 (and an all-True mask) are the same problem
    rng = np.random.default_rng(5)
    X = torch.tensor(workload(4, 9, 2, rng), dtype=torch.float32)
    y = geometric_median(X)
    torch.testing.assert_close(geometric_median(X, weights=torch.full((9,), 2.5)), y, rtol=0, atol=0)
    torch.testing.assert_close(geometric_median(X, mask=torch.ones(len(X), 9, dtype=torch.bool)), y, rtol=0, atol=0)
    # warm start from a nearby point converges to the same medians
    y0 = y + 0.05 * torch.randn(y.shape, generator=torch.Generator().manual_seed(0))
    yw = geometric_median(X, init=y0)
    Xr = X.double().numpy()
    assert rel_err(yw.double().numpy(), y.double().numpy(), Xr).max() <= 2e-5


def test_argmin_point_is_exact_and_takes_the_first_minimum():
    from agents.consensus.geomedian import _argmin_point

    g = torch.Generator().manual_seed(3)
    v = torch.randint(0, 4, (7, 500), generator=g).float()  # many ties
    X = torch.randn(2, 7, 500, generator=g) * 1e3
    idx = v.argmin(0)  # torch returns the first minimal index
    want = torch.gather(X, 1, idx[None, None].expand(2, 1, 500))[:, 0]
    assert torch.equal(_argmin_point(X, v), want)


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.usefixtures("torch_solver")
def test_mispicked_medoid_is_corrected_by_the_data_point_test(fast, monkeypatch):
    """float32 F cannot tell the two honest data points 1e-4 apart (far liars dominate it),
    so the medoid is the wrong one; the minimiser is the single point at index 2. The
    nearest-data-point test in the iterations must land on it exactly."""
    import agents.consensus.geomedian as gm

    monkeypatch.setattr(gm, "FAST_2D", fast)
    X = np.array(
        [[0.368532121, -0.290391892], [0.368532121, -0.290391892], [0.368585676, -0.290301502],
         [0.421409607, -0.244272351], [0.340405732, -0.275551081], [1581.47595, -835.324524],
         [-173.649887, -770.667053], [1108.78943, 477.181946], [-370.390320, 1009.87573]],
        dtype=np.float32,
    )
    Fk = torch.cdist(torch.tensor(X), torch.tensor(X)).sum(0).numpy()  # float32 F at each point
    assert Fk.argmin() != 2  # the float32 medoid is not the minimiser
    ref = scipy_geometric_median(X.astype(np.float64))
    assert np.array_equal(ref, X[2].astype(np.float64))  # the minimiser is that data point
    y, info = geometric_median(torch.tensor(X), return_info=True)
    assert info.n_at_datapoint == 1 and info.iterations >= 1
    np.testing.assert_allclose(y.numpy(), X[2], rtol=0, atol=1e-7)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.usefixtures("torch_solver")
def test_masked_equal_weight_2d_groups_agree_with_general_path(dtype, monkeypatch):
    """Masked 2-D problems (suspects excluded) go to the 2-D path grouped by their count of
    valid reporters (one count, or many problems per count); same medians as the general
    solver and scipy."""
    import agents.consensus.geomedian as gm

    calls = []
    real = gm._solve_masked_2d
    monkeypatch.setattr(gm, "_solve_masked_2d", lambda *a, **k: calls.append(1) or real(*a, **k))
    rng = np.random.default_rng(13)
    big = torch.tensor(workload(460, 9, 2, rng), dtype=dtype)  # 8280 problems: two counts
    mbig = torch.ones(big.shape[:2], dtype=torch.bool)
    r = torch.tensor(rng.random(len(big)))
    mbig[r < 0.6, :4] = False
    mbig[r >= 0.6, 1:4] = False
    small = torch.tensor(workload(6, 9, 2, rng), dtype=dtype)  # one count
    msmall = torch.ones(small.shape[:2], dtype=torch.bool)
    msmall[:, [0, 2, 7]] = False
    for X, mask in ((big, mbig), (small, msmall)):
        n_calls = len(calls)
        y = geometric_median(X, mask=mask)
        assert len(calls) == n_calls + 1  # the grouped 2-D path ran
        monkeypatch.setattr(gm, "FAST_2D", False)
        yg = geometric_median(X, mask=mask)
        monkeypatch.setattr(gm, "FAST_2D", True)
        Xr, mr = X.double().numpy(), mask.numpy()
        idx = np.arange(0, len(X), max(1, len(X) // 150))
        ref = np.stack([scipy_geometric_median(Xr[i][mr[i]]) for i in idx])
        spread = np.array([np.median(np.linalg.norm(Xr[i][mr[i]] - r_, axis=-1)) for i, r_ in zip(idx, ref)])
        scale = np.maximum(np.linalg.norm(ref, axis=-1), spread)
        for out in (y, yg):
            assert torch.isfinite(out).all()
            assert (np.linalg.norm(out.double().numpy()[idx] - ref, axis=-1) / scale).max() <= 1e-5
        yd, gd = y.double().numpy(), yg.double().numpy()
        spread_all = np.array([np.median(np.linalg.norm(Xr[i][mr[i]] - gd[i], axis=-1)) for i in range(len(X))])
        assert (np.linalg.norm(yd - gd, axis=-1) / np.maximum(np.linalg.norm(gd, axis=-1), spread_all)).max() <= 2e-5


@pytest.mark.usefixtures("torch_solver")
@pytest.mark.parametrize("d", [2, 3])
def test_warm_start_at_a_far_data_point_still_finds_the_median_elsewhere(d):
    # the warm centre is the data point nearest the start, not the medoid: start every problem on a liar's
    # claim (far from the median) or on a point that is not the median, and get the cold answer anyway
    rng = np.random.default_rng(11)
    X = rng.normal(0.0, 1.0, (64, 9, d))
    X[:, :3] += 400.0  # three colluding liars
    X[:32, 3:6] = X[:32, 3:4]  # a coincident honest cluster: the median is that data point
    Xt = torch.tensor(X)
    cold = geometric_median(Xt)
    for start in (Xt[:, 0], Xt[:, 8], torch.full((64, d), 1e4, dtype=torch.float64)):
        warm = geometric_median(Xt, init=start.clone())
        assert rel_err(warm.numpy(), cold.numpy(), X).max() <= 1e-8
        if kernels_ok():  # the compiled solver's warm start: the same centre rule
            from agents.consensus import kernels

            assert rel_err(kernels.geometric_median_np(X, init=start.numpy().copy()), cold.numpy(), X).max() <= 1e-8
    mixed = Xt[:, 0].clone()
    mixed[::3] = math.nan  # NaN rows start cold, the others warm
    assert rel_err(geometric_median(Xt, init=mixed).numpy(), cold.numpy(), X).max() <= 1e-8


def kernels_ok() -> bool:
    try:
        from agents.consensus import kernels
    except ImportError:
        return False
    return kernels.available()
