"""Robust aggregators for ablations, one interface: ``points (..., n, d)``, ``mask (..., n)`` -> ``(..., d)``.

Every aggregator takes ``(points, mask=None, **options)``, any leading batch dims,
torch tensors or numpy arrays (numpy in -> numpy out), and raises ``ValueError``
when a problem has no unmasked reporter. ``f`` is the number of Byzantine reporters
an aggregator is told to tolerate; when it is too large for a problem's count of
valid reporters it is reduced to the largest value that aggregator supports there.

==============  ==============================================================
name            rule
==============  ==============================================================
mean            average of the valid reports (the no-defense baseline)
geomed          geometric median (:func:`agents.consensus.geomedian.geometric_median`)
coord_median    coordinate-wise median (two middle values averaged for even n)
trimmed_mean    per coordinate, drop the ``f`` largest and ``f`` smallest, average the rest
krum            the report with the least sum of squared distances to its n-f-2 nearest
multikrum       average of the ``m`` reports with the best Krum scores (m default n-f)
wmsr            W-MSR: per coordinate drop up to ``f`` values above and ``f`` below a
                reference (the receiver's own value), average the rest with the reference
==============  ==============================================================
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .geomedian import coordinate_median, geometric_median, prepare_inputs

__all__ = ["AGGREGATORS", "aggregate", "mean", "coord_median", "trimmed_mean", "krum", "multikrum", "wmsr", "geomed"]


def _out(t: Tensor, is_np: bool):
    return t.cpu().numpy() if is_np else t


def _default_f(nv: Tensor) -> Tensor:
    """Largest f with f < n/2: (n-1)//2."""
    return torch.div(nv - 1, 2, rounding_mode="floor").clamp_min(0)


def _f_tensor(f, nv: Tensor, cap: Tensor) -> Tensor:
    if f is None:
        ft = _default_f(nv)
    else:
        if isinstance(f, bool) or not isinstance(f, int) or f < 0:
            raise ValueError(f"f must be an int >= 0, got {f!r}")
        ft = torch.full_like(nv, f)
    return torch.minimum(ft, cap).clamp_min(0)


def mean(points, mask=None, weights=None):
    """Weighted mean of the valid reports: ``(..., n, d)`` -> ``(..., d)``."""
    X, w, is_np = prepare_inputs(points, weights, mask, name="mean")
    out = (w[..., None] * X).sum(-2) / w.sum(-1, keepdim=True)
    return _out(out, is_np)


def geomed(points, mask=None, weights=None, **kw):
    """Geometric median (see :func:`geometric_median`)."""
    return geometric_median(points, weights=weights, mask=mask, **kw)


def coord_median(points, mask=None, weights=None):
    """Coordinate-wise (weighted) median."""
    return coordinate_median(points, weights=weights, mask=mask)


def _sorted_valid(X: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Sort each coordinate with invalid entries last. X (..., n, d), valid (..., n) -> (sorted (..., n, d), nv (...))."""
    big = torch.finfo(X.dtype).max
    Xs = torch.where(valid[..., None], X, torch.full((), big, dtype=X.dtype, device=X.device))
    Xs, _ = torch.sort(Xs, dim=-2)
    return Xs, valid.sum(-1)


def trimmed_mean(points, mask=None, f: int | None = None):
    """Coordinate-wise trimmed mean: drop the ``f`` smallest and ``f`` largest valid values.

    ``f`` defaults to ``(n_valid - 1) // 2`` (then it equals the median for odd n) and
    is capped at that value per problem. ``(..., n, d)`` -> ``(..., d)``.
    """
    X, w, is_np = prepare_inputs(points, None, mask, name="trimmed_mean")
    valid = w > 0
    Xs, nv = _sorted_valid(X, valid)
    ft = _f_tensor(f, nv, _default_f(nv))
    rank = torch.arange(X.shape[-2], device=X.device)
    keep = (rank >= ft[..., None]) & (rank < (nv - ft)[..., None])  # (..., n)
    kw = keep.to(X.dtype)[..., None]
    out = (torch.where(keep[..., None], Xs, torch.zeros_like(Xs))).sum(-2) / kw.sum(-2)
    return _out(out, is_np)


def _krum_scores(X: Tensor, valid: Tensor, f) -> tuple[Tensor, Tensor, Tensor]:
    """Krum scores (..., n) (inf for invalid), nv (...), f used (...)."""
    n = X.shape[-2]
    D2 = torch.cdist(X, X).square() if X.shape[-1] > 0 else None
    inf = torch.full((), float("inf"), dtype=X.dtype, device=X.device)
    pair_ok = valid[..., :, None] & valid[..., None, :] & ~torch.eye(n, dtype=torch.bool, device=X.device)
    D2 = torch.where(pair_ok, D2, inf)
    D2s, _ = torch.sort(D2, dim=-1)
    nv = valid.sum(-1)
    # Krum needs n > 2f + 2: cap f at (nv - 3) // 2
    ft = _f_tensor(f, nv, torch.div(nv - 3, 2, rounding_mode="floor").clamp_min(0))
    k = (nv - ft - 2).clamp_min(1)  # neighbours counted
    k = torch.minimum(k, (nv - 1).clamp_min(0))
    rank = torch.arange(n, device=X.device)
    take = rank < k[..., None, None]
    score = torch.where(take & torch.isfinite(D2s), D2s, torch.zeros_like(D2s)).sum(-1)
    score = torch.where(valid, score, inf)
    return score, nv, ft


def krum(points, mask=None, f: int | None = None):
    """Krum (Blanchard et al. 2017): the valid report minimising the sum of squared
    distances to its ``n - f - 2`` nearest valid neighbours. ``(..., n, d)`` -> ``(..., d)``."""
    X, w, is_np = prepare_inputs(points, None, mask, name="krum")
    score, _, _ = _krum_scores(X, w > 0, f)
    best = torch.argmin(score, dim=-1)
    out = torch.gather(X, -2, best[..., None, None].expand(*X.shape[:-2], 1, X.shape[-1])).squeeze(-2)
    return _out(out, is_np)


def multikrum(points, mask=None, f: int | None = None, m: int | None = None):
    """Multi-Krum: mean of the ``m`` valid reports with the best Krum scores
    (``m`` defaults to ``n_valid - f``). ``(..., n, d)`` -> ``(..., d)``."""
    X, w, is_np = prepare_inputs(points, None, mask, name="multikrum")
    score, nv, ft = _krum_scores(X, w > 0, f)
    if m is None:
        mt = nv - ft
    else:
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"multikrum: m must be an int >= 1, got {m!r}")
        mt = torch.minimum(torch.full_like(nv, m), nv)
    order = torch.argsort(score, dim=-1)
    rank = torch.empty_like(order)
    rank.scatter_(-1, order, torch.arange(X.shape[-2], device=X.device).expand_as(order).contiguous())
    sel = (rank < mt[..., None]).to(X.dtype)
    out = (sel[..., None] * X).sum(-2) / sel.sum(-1, keepdim=True)
    return _out(out, is_np)


def wmsr(points, mask=None, f: int | None = None, reference=None):
    """W-MSR-style trimming around a reference value (the receiver's own).

    Per coordinate: of the valid values, remove the ``f`` largest that are above the
    reference and the ``f`` smallest that are below it (fewer if fewer exist), then
    average the remaining values together with the reference itself.

    Args:
        points: ``(..., n, d)`` neighbours' values.
        reference: ``(..., d)`` the receiver's own value; default: the coordinate-wise median.
        f: trimmed per side, default ``(n_valid - 1) // 2``.
    Returns ``(..., d)``.
    """
    X, w, is_np = prepare_inputs(points, None, mask, name="wmsr")
    valid = w > 0
    if reference is None:
        ref = coordinate_median(X, mask=valid)
    else:
        ref = torch.as_tensor(reference, device=X.device).to(X.dtype)
        try:
            ref = torch.broadcast_to(ref, (*X.shape[:-2], X.shape[-1]))
        except RuntimeError:
            raise ValueError(f"wmsr: reference shape {tuple(ref.shape)} does not match {(*X.shape[:-2], X.shape[-1])}") from None
    nv = valid.sum(-1)
    ft = _f_tensor(f, nv, nv)[..., None]  # (..., 1)
    r = ref[..., None]  # (..., d, 1)
    Xc = X.transpose(-1, -2)  # (..., d, n)
    v = valid[..., None, :]
    n = X.shape[-2]
    n_below = (v & (Xc < r)).sum(-1, keepdim=True)  # (..., d, 1)
    n_above = (v & (Xc > r)).sum(-1, keepdim=True)
    n_valid = nv[..., None, None]
    # one sort per coordinate; invalid values go last. Sorted ranks [0, n_below) are below
    # the reference, [n_valid - n_above, n_valid) above it.
    big = torch.finfo(X.dtype).max
    xs = torch.sort(torch.where(v, Xc, big), dim=-1).values
    rank = torch.arange(n, device=X.device)
    ftt = ft[..., None]
    lo = torch.minimum(ftt, n_below)  # dropped from the bottom
    hi = n_valid - torch.minimum(ftt, n_above)  # ranks >= hi dropped from the top
    keep = (rank >= lo) & (rank < hi)
    kept = torch.where(keep, xs, 0.0)
    out = (kept.sum(-1) + ref) / (keep.sum(-1) + 1)
    return _out(out, is_np)


AGGREGATORS: dict[str, Callable] = {
    "mean": mean,
    "geomed": geomed,
    "coord_median": coord_median,
    "trimmed_mean": trimmed_mean,
    "krum": krum,
    "multikrum": multikrum,
    "wmsr": wmsr,
}


def aggregate(name: str, points, mask=None, **kw):
    """Dispatch by name: ``aggregate("krum", points, mask, f=2)``."""
    try:
        fn = AGGREGATORS[name]
    except KeyError:
        raise ValueError(f"unknown aggregator {name!r}; choose one of {sorted(AGGREGATORS)}") from None
    return fn(points, mask, **kw)
