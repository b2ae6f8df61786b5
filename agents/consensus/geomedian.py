"""Exact, batched geometric median (and the weighted coordinate-wise median it starts from).

The geometric median of points ``x_1..x_n`` with weights ``w_i >= 0`` minimises
``F(y) = sum_i w_i * ||y - x_i||``. ``F`` is convex; its minimiser is unique unless
the points are collinear (then it can be any point of a segment).

Solver (per problem, all problems at once in torch):

1. centre every problem at its weighted coordinate-wise median ``c`` (this keeps
   float32 accurate: the honest cluster sits near 0 even when liars are 1e3 away);
2. exact data-point test: a data point ``x_k`` is *the* minimiser iff
   ``|| sum_{x_i != x_k} w_i (x_i - x_k)/||x_i - x_k|| || <= sum_{x_i == x_k} w_i``
   (the sub-gradient condition, Lemma 1's eq. 19).  For ``n <= ALL_POINTS_MAX_N``
   every point is tested up front; otherwise the points nearest to the iterate are
   tested during and after the iterations.  Medians sit exactly on a data point
   very often with liars present (65 % of problems at N=3), which is where plain
   Weiszfeld crawls;
3. for the rest, safeguarded Newton steps (the Hessian is
   ``sum_i w_i/d_i (I - u_i u_i^T)``) with a Weiszfeld / Vardi-Zhang step as the
   fallback whenever Newton does not decrease ``F``; converged problems leave the
   active set, so stragglers do not slow the batch down.

Shapes: ``points (..., n, d)``, ``weights``/``mask`` ``(..., n)``, result ``(..., d)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "geometric_median",
    "coordinate_median",
    "weighted_median_1d",
    "GeoMedInfo",
    "prepare_inputs",
]

#: test every data point up front when n is at most this (cost O(n^2 d) per problem)
ALL_POINTS_MAX_N = 12


@dataclass(frozen=True)
class GeoMedInfo:
    """Diagnostics of one :func:`geometric_median` call."""

    iterations: int
    """Solver iterations run (over the whole batch; converged problems drop out)."""
    n_at_datapoint: int
    """Problems whose minimiser was certified to be a data point."""
    n_unconverged: int
    """Problems that hit ``max_iter`` before the step fell below ``tol`` (should be 0)."""


def _as_tensor(x, name: str, device=None) -> tuple[Tensor, bool]:
    is_np = isinstance(x, np.ndarray)
    if isinstance(x, Tensor):
        t = x
    elif is_np or isinstance(x, (list, tuple, float, int)):
        t = torch.as_tensor(np.asarray(x))
    else:
        raise TypeError(f"{name}: expected a torch.Tensor or numpy array, got {type(x).__name__}")
    if device is not None:
        t = t.to(device)
    return t, is_np


def prepare_inputs(points, weights=None, mask=None, *, device=None, name="geometric_median"):
    """Validate and normalise ``points``/``weights``/``mask``.

    Returns ``(X (..., n, d) float, w (..., n) float, was_numpy)`` where ``w`` already
    carries the mask (masked reporters have weight 0) and masked points are zeroed.
    Raises ``ValueError`` naming the argument on bad shapes, negative or non-finite
    weights, non-finite unmasked points, or problems with no usable reporter.
    """
    X, is_np = _as_tensor(points, "points", device)
    if X.ndim < 2:
        raise ValueError(f"{name}: points must have shape (..., n, d), got {tuple(X.shape)}")
    if not X.is_floating_point():
        X = X.to(torch.float64)
    n, d = X.shape[-2], X.shape[-1]
    if n < 1 or d < 1:
        raise ValueError(f"{name}: points must have n >= 1 reporters and d >= 1 dims, got {tuple(X.shape)}")
    bshape = X.shape[:-1]
    if weights is None:
        w = torch.ones(bshape, dtype=X.dtype, device=X.device)
    else:
        w, _ = _as_tensor(weights, "weights", X.device)
        w = w.to(X.dtype)
        try:
            w = torch.broadcast_to(w, bshape)
        except RuntimeError:
            raise ValueError(f"{name}: weights shape {tuple(w.shape)} does not broadcast to {tuple(bshape)}") from None
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
            raise ValueError(f"{name}: weights must be finite and >= 0")
    if mask is not None:
        m, _ = _as_tensor(mask, "mask", X.device)
        if m.dtype != torch.bool:
            raise ValueError(f"{name}: mask must be boolean (True = use this reporter), got {m.dtype}")
        try:
            m = torch.broadcast_to(m, bshape)
        except RuntimeError:
            raise ValueError(f"{name}: mask shape {tuple(m.shape)} does not broadcast to {tuple(bshape)}") from None
        w = torch.where(m, w, torch.zeros((), dtype=w.dtype, device=w.device))
    used = w > 0
    finite = torch.isfinite(X).all(dim=-1)
    if bool((used & ~finite).any()):
        raise ValueError(
            f"{name}: {int((used & ~finite).sum())} unmasked points are NaN/inf; mask them out "
            "(the defenses in agents.consensus.defenses drop and count such reports)"
        )
    if not bool(finite.all()):
        X = torch.where(finite[..., None], X, torch.zeros((), dtype=X.dtype, device=X.device))
    empty = ~used.any(dim=-1)
    if bool(empty.any()):
        raise ValueError(
            f"{name}: {int(empty.sum())} of {empty.numel()} problems have every reporter masked "
            "(or zero weight); there is no median to take"
        )
    return X, w.contiguous(), is_np


def weighted_median_1d(v: Tensor, w: Tensor) -> Tensor:
    """Weighted median along the last dim: ``v, w (..., n)`` -> ``(...)``.

    Entries with weight 0 are ignored. When the cumulative weight hits exactly half
    (e.g. an even count of equal weights) the two middle values are averaged, so the
    unweighted case equals numpy's ``median``.
    """
    big = torch.finfo(v.dtype).max
    vv = torch.where(w > 0, v, torch.full((), big, dtype=v.dtype, device=v.device))
    vs, idx = torch.sort(vv, dim=-1)
    ws = torch.gather(w, -1, idx)
    cw = torch.cumsum(ws, dim=-1)
    half = 0.5 * cw[..., -1:]
    # lower: first index with cum >= half; upper: first index with cum > half
    rel = 1e-12 if v.dtype == torch.float64 else 1e-6
    lo = torch.searchsorted(cw, half * (1 - rel))
    hi = torch.searchsorted(cw, half * (1 + rel), right=True)
    n = v.shape[-1]
    lo = lo.clamp(max=n - 1)
    hi = hi.clamp(max=n - 1)
    vlo = torch.gather(vs, -1, lo)
    vhi = torch.gather(vs, -1, hi)
    # guard: hi may land on a zero-weight (sentinel) entry when cum == total
    vhi = torch.where(vhi == big, vlo, vhi)
    return (0.5 * (vlo + vhi)).squeeze(-1)


def coordinate_median(points, weights=None, mask=None, *, device=None):
    """Coordinate-wise (weighted) median: ``points (..., n, d)`` -> ``(..., d)``.

    numpy in -> numpy out; ``mask (..., n)`` drops reporters.
    """
    X, w, is_np = prepare_inputs(points, weights, mask, device=device, name="coordinate_median")
    out = weighted_median_1d(X.transpose(-1, -2), w[..., None, :].expand(*X.shape[:-2], X.shape[-1], X.shape[-2]))
    return out.cpu().numpy() if is_np else out


def _delta_f(Z: Tensor, w: Tensor, y: Tensor, D: Tensor, dist: Tensor, y_new: Tensor) -> Tensor:
    """F(y_new) - F(y) computed without cancellation. D = Z - y (M, n, d), dist = ||D|| (M, n)."""
    Dn = Z - y_new[:, None, :]
    dn = torch.linalg.vector_norm(Dn, dim=-1)
    den = dist + dn
    num = ((y_new - y)[:, None, :] * (D + Dn)).sum(-1)
    term = torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(den))
    return -(w * term).sum(-1)


def _datapoint_test(Z: Tensor, w: Tensor, cand: Tensor, delta: Tensor) -> Tensor:
    """Sub-gradient optimality test at candidate data points.

    Z (M, n, d), w (M, n), cand (M, K) indices, delta (M,) coincidence distance.
    Returns ok (M, K) bool: True where ``Z[cand]`` minimises F (and has weight > 0).
    """
    M, n, d = Z.shape
    K = cand.shape[1]
    zc = torch.gather(Z, 1, cand[..., None].expand(M, K, d))  # (M, K, d)
    D = Z[:, None, :, :] - zc[:, :, None, :]  # (M, K, n, d): x_i - x_k
    dist = torch.linalg.vector_norm(D, dim=-1)  # (M, K, n)
    coinc = dist <= delta[:, None, None]
    wi = w[:, None, :]
    mult = torch.where(coinc, wi, torch.zeros_like(wi)).sum(-1)  # (M, K)
    inv = torch.where(coinc, torch.zeros_like(dist), wi / torch.where(coinc, torch.ones_like(dist), dist))
    G = (inv[..., None] * D).sum(-2)  # (M, K, d)
    g = torch.linalg.vector_norm(G, dim=-1)
    wk = torch.gather(w, 1, cand)
    slack = 1e-9 if Z.dtype == torch.float64 else 2e-5
    return (wk > 0) & (g <= mult * (1 + slack))


def _first_true(ok: Tensor) -> tuple[Tensor, Tensor]:
    """ok (M, K) -> (any (M,), index of first True (M,))."""
    anyok = ok.any(-1)
    K = ok.shape[-1]
    ar = torch.arange(K, 0, -1, device=ok.device)
    first = torch.argmax(ok.to(torch.int64) * ar, dim=-1)
    return anyok, first


def _iterate(Z: Tensor, w: Tensor, y: Tensor, delta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """One safeguarded Newton / Vardi-Zhang step. Returns (y_new, step_norm (M,), nearest (M,))."""
    M, n, d = Z.shape
    D = Z - y[:, None, :]  # (M, n, d): x_i - y
    dist = torch.linalg.vector_norm(D, dim=-1)  # (M, n)
    nearest = torch.argmin(torch.where(w > 0, dist, torch.full_like(dist, float("inf"))), dim=-1)
    coinc = dist <= delta[:, None]
    safe = torch.where(coinc, torch.ones_like(dist), dist)
    inv = torch.where(coinc, torch.zeros_like(dist), w / safe)  # (M, n)
    eta = torch.where(coinc, w, torch.zeros_like(w)).sum(-1)  # (M,)
    R = (inv[..., None] * D).sum(1)  # (M, d) = -grad of the smooth part
    S = inv.sum(-1).clamp_min(torch.finfo(Z.dtype).tiny)
    r = torch.linalg.vector_norm(R, dim=-1)
    # Vardi-Zhang: y + max(0, 1 - eta/r) * R / S
    fac = torch.where(r > 0, (1 - eta / torch.where(r > 0, r, torch.ones_like(r))).clamp_min(0), torch.zeros_like(r))
    y_vz = y + (fac / S)[:, None] * R
    # Newton: H = S I - sum_i (w_i/d_i^3) D_i D_i^T ; p = H^-1 R
    c3 = inv / (safe * safe)
    H = -torch.einsum("mn,mni,mnj->mij", c3, D, D)
    H.diagonal(dim1=-2, dim2=-1).add_(S[:, None] * (1 + 1e-9))
    if d == 2:
        a, b, cc = H[:, 0, 0], H[:, 0, 1], H[:, 1, 1]
        det = a * cc - b * b
        ok = det > (S * S) * 1e-12
        det = torch.where(ok, det, torch.ones_like(det))
        p = torch.stack([cc * R[:, 0] - b * R[:, 1], a * R[:, 1] - b * R[:, 0]], dim=-1) / det[:, None]
    else:
        sol, info = torch.linalg.solve_ex(H, R[..., None])
        p = sol[..., 0]
        ok = info == 0
    ok = ok & (eta == 0) & torch.isfinite(p).all(-1)
    y_nt = torch.where(ok[:, None], y + p, y_vz)
    # exact change of F (accurate in float32 even when far points dominate F):
    # ||x - y'|| - ||x - y|| = -(y' - y).(D + D') / (||D|| + ||D'||)
    df_nt = _delta_f(Z, w, y, D, dist, y_nt)
    df_vz = _delta_f(Z, w, y, D, dist, y_vz)
    use_nt = df_nt <= df_vz
    best = torch.where(use_nt, df_nt, df_vz)
    y_new = torch.where(use_nt[:, None], y_nt, y_vz)
    improved = best < 0
    y_new = torch.where(improved[:, None], y_new, y)
    step = torch.where(improved, torch.linalg.vector_norm(y_new - y, dim=-1), torch.zeros_like(best))
    return y_new, step, nearest


def geometric_median(
    points,
    weights=None,
    mask=None,
    *,
    tol: float | None = None,
    max_iter: int = 200,
    init=None,
    device=None,
    return_info: bool = False,
):
    """Exact batched geometric median.

    Args:
        points: ``(..., n, d)`` tensor or numpy array (any leading batch dims).
        weights: optional ``(..., n)`` non-negative weights (broadcastable).
        mask: optional ``(..., n)`` bool, True = use that reporter.
        tol: stop when a step is below ``tol`` times the problem's scale (the weighted
            median distance of the points from their coordinate-wise median);
            default ``1e-6`` (float32) / ``1e-10`` (float64).
        max_iter: cap on iterations (never reached on the benchmark workload).
        init: optional ``(..., d)`` warm start (e.g. last step's median).
        device: compute on this device (default: the input's).
        return_info: also return a :class:`GeoMedInfo`.

    Returns:
        ``(..., d)`` medians, same dtype as the input (float64 for integer input);
        numpy in -> numpy out. Raises ``ValueError`` when every reporter of some
        problem is masked, on NaN/inf unmasked points, or on bad weights.
    """
    X, w, is_np = prepare_inputs(points, weights, mask, device=device)
    bshape = X.shape[:-2]
    n, d = X.shape[-2], X.shape[-1]
    Xf = X.reshape(-1, n, d)
    wf = w.reshape(-1, n)
    with torch.no_grad():
        y, info = _solve(Xf, wf, tol=tol, max_iter=max_iter, init=None if init is None else _init(init, X, bshape, d))
    out = y.reshape(*bshape, d)
    if is_np:
        out = out.cpu().numpy()
    return (out, info) if return_info else out


def _init(init, X: Tensor, bshape, d: int) -> Tensor:
    t, _ = _as_tensor(init, "init", X.device)
    t = torch.broadcast_to(t.to(X.dtype), (*bshape, d)).reshape(-1, d)
    return t


def _solve(X: Tensor, w: Tensor, *, tol, max_iter: int, init=None) -> tuple[Tensor, GeoMedInfo]:
    """X (M, n, d), w (M, n) (masked = 0) -> (M, d)."""
    M, n, d = X.shape
    dtype = X.dtype
    eps = torch.finfo(dtype).eps
    if tol is None:
        tol = 1e-10 if dtype == torch.float64 else 1e-6
    c = weighted_median_1d(X.transpose(1, 2), w[:, None, :].expand(M, d, n))  # (M, d)
    Z = X - c[:, None, :]
    dist0 = torch.linalg.vector_norm(Z, dim=-1)
    scale = weighted_median_1d(dist0, w)
    far = torch.where(w > 0, dist0, torch.zeros_like(dist0)).amax(-1)
    scale = torch.where(scale > 0, scale, far)
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    cmag = c.abs().amax(-1)
    # points closer than this are the same point (rounding of the centring included)
    delta = 64 * eps * (cmag + scale)
    y = torch.zeros_like(c) if init is None else (init - c)
    result = torch.empty_like(c)
    done = torch.zeros(M, dtype=torch.bool, device=X.device)
    n_dp = 0
    if n == 1:
        return X[:, 0, :].clone(), GeoMedInfo(0, M, 0)
    # 1. data-point certificate
    if n <= ALL_POINTS_MAX_N:
        cand = torch.arange(n, device=X.device).expand(M, n)
        ok = _datapoint_test(Z, w, cand, delta)
        anyok, first = _first_true(ok)
        if bool(anyok.any()):
            result[anyok] = X[anyok, first[anyok], :]
            done |= anyok
            n_dp += int(anyok.sum())
    active = torch.nonzero(~done).squeeze(-1)
    Za, wa, ya, da, sa = Z[active], w[active], y[active], delta[active], scale[active]
    it = 0
    check_every = 4
    while active.numel() > 0 and it < max_iter:
        ya, step, nearest = _iterate(Za, wa, ya, da)
        it += 1
        conv = step <= tol * sa
        if n > ALL_POINTS_MAX_N and (it % check_every == 0 or bool(conv.any())):
            # test the data point nearest to the iterate
            okp = _datapoint_test(Za, wa, nearest[:, None], da)[:, 0]
            if bool(okp.any()):
                ya = torch.where(okp[:, None], Za[torch.arange(len(nearest), device=X.device), nearest], ya)
                n_dp += int(okp.sum())
            conv = conv | okp
        if bool(conv.any()) or it % check_every == 0:
            fin = conv if it < max_iter else torch.ones_like(conv)
            idx = active[fin]
            result[idx] = ya[fin] + c[idx]
            keep = ~fin
            active, Za, wa, ya, da, sa = active[keep], Za[keep], wa[keep], ya[keep], da[keep], sa[keep]
    n_unconv = int(active.numel())
    if n_unconv:
        result[active] = ya + c[active]
    return result, GeoMedInfo(it, n_dp, n_unconv)
