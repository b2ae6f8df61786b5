"""Robust aggregators: against plain numpy/scipy definitions, masks == dropping, robustness."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from scipy import stats

from agents.consensus import AGGREGATORS, aggregate

rng = np.random.default_rng(0)


def krum_ref(X, f):
    n = len(X)
    k = n - f - 2
    D = ((X[:, None] - X[None]) ** 2).sum(-1)
    scores = [np.sort(np.delete(D[i], i))[:k].sum() for i in range(n)]
    return X[int(np.argmin(scores))], np.argsort(scores, kind="stable")


def test_mean_coord_median_trimmed_mean_match_numpy_scipy():
    X = rng.normal(size=(20, 9, 3))
    np.testing.assert_allclose(aggregate("mean", X), X.mean(1))
    np.testing.assert_allclose(aggregate("coord_median", X), np.median(X, 1))
    for f in (0, 1, 2, 4):
        np.testing.assert_allclose(aggregate("trimmed_mean", X, f=f), stats.trim_mean(X, f / 9, axis=1), atol=1e-12)


def test_krum_and_multikrum_match_brute_force():
    X = rng.normal(size=(15, 9, 2))
    X[:, :3] += 50.0
    for f in (1, 2, 3):
        out = aggregate("krum", X, f=f)
        mk = aggregate("multikrum", X, f=f, m=4)
        for b in range(len(X)):
            best, order = krum_ref(X[b], f)
            np.testing.assert_allclose(out[b], best)
            np.testing.assert_allclose(mk[b], X[b][order[:4]].mean(0))


def test_wmsr_matches_definition():
    X = rng.normal(size=(10, 7, 2))
    ref = rng.normal(size=(10, 2))
    f = 2
    out = aggregate("wmsr", X, f=f, reference=ref)
    for b, c in itertools.product(range(10), range(2)):
        v, r = X[b, :, c], ref[b, c]
        above = np.sort(v[v > r])[::-1]
        below = np.sort(v[v < r])
        keep = list(above[f:]) + list(below[f:]) + list(v[v == r])
        np.testing.assert_allclose(out[b, c], (sum(keep) + r) / (len(keep) + 1))


@pytest.mark.parametrize("name", sorted(AGGREGATORS))
def test_mask_equals_dropping_and_shapes(name):
    X = torch.tensor(rng.normal(size=(4, 3, 9, 2)))
    mask = torch.ones(4, 3, 9, dtype=torch.bool)
    mask[..., [2, 5]] = False
    kw = {"reference": torch.zeros(4, 3, 2, dtype=torch.float64)} if name == "wmsr" else {}
    out = aggregate(name, X, mask, **kw)
    assert out.shape == (4, 3, 2) and torch.isfinite(out).all()
    kept = X[..., [0, 1, 3, 4, 6, 7, 8], :]
    torch.testing.assert_close(out, aggregate(name, kept, None, **kw), atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="masked"):
        aggregate(name, X, torch.zeros(4, 3, 9, dtype=torch.bool), **kw)


@pytest.mark.parametrize("name", ["geomed", "coord_median", "trimmed_mean", "krum", "multikrum", "wmsr"])
def test_robust_against_minority_of_far_liars(name):
    B, N = 200, 9
    truth = rng.uniform(-1, 1, (B, 1, 2))
    X = truth + 0.01 * rng.normal(size=(B, N, 2))
    X[:, :3] += rng.normal(500, 1000, (B, 3, 2))
    kw = {"reference": X[:, 4]} if name == "wmsr" else {}
    err = np.linalg.norm(aggregate(name, X, **kw) - truth[:, 0], axis=-1)
    mean_err = np.linalg.norm(aggregate("mean", X) - truth[:, 0], axis=-1)
    assert err.max() < 0.1 and mean_err.mean() > 100


def test_unknown_names_and_bad_options():
    with pytest.raises(ValueError, match="unknown aggregator"):
        aggregate("median_of_means", np.zeros((3, 2)))
    with pytest.raises(ValueError, match="f must be"):
        aggregate("krum", np.zeros((5, 2)), f=-1)
    with pytest.raises(ValueError, match="m must be"):
        aggregate("multikrum", np.zeros((5, 2)), m=0)
