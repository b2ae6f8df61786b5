"""Exact, batched geometric median (and the weighted coordinate-wise median).

The geometric median of points ``x_1..x_n`` with weights ``w_i >= 0`` minimises
``F(y) = sum_i w_i * ||y - x_i||``. ``F`` is convex; its minimiser is unique unless
the points are collinear (then it can be any point of a segment).

Solver (all problems at once, in a batch-last layout ``(d, n, problems)``):

1. start at the medoid (the data point of least F) and centre the problem there
   (this keeps float32 accurate: the honest cluster sits near 0 even when liars are
   1e3 away). Exact data-point certificate: ``x_k`` is *the* minimiser iff
   ``|| sum_{x_i != x_k} w_i (x_i - x_k)/||x_i - x_k|| || <= sum_{x_i == x_k} w_i``
   (the sub-gradient condition, eq. 19 of Lemma 1's proof); if the median is a data
   point it is the medoid. Medians sit exactly on a data point very often with liars
   present (65 % of problems at N=3), which is where plain Weiszfeld crawls;
2. otherwise leave the medoid by the minimiser of its local cone + quadratic model
   (d = 2) or the Vardi-Zhang step, then safeguarded Newton steps (Hessian
   ``sum_i w_i/d_i (I - u_i u_i^T)``) with a batched backtracking line search and the
   Vardi-Zhang step as the last resort, every candidate judged by the exact,
   cancellation-free change of F;
3. the data point nearest to the iterate is re-tested now and then and at
   convergence; a converged iterate stuck beside near-coincident points is tested
   with them merged and jumps off if that fails; converged problems leave the batch.

d = 2 with every weight equal (no mask, or nothing masked: the defenses' and the
benchmark's case) has its own solver, :func:`_solve_unit_2d`, with the same steps and
tests but no weight planes, no centred copy of the points in the iterations, its first
step's model solved from an isotropic start, converged problems tested in batches (the
periodic test only for those not converging quadratically, the stuck test only where a
gradient bound allows it) and noise-level uphill steps below ``tol`` taken instead of
patched out. ``FAST_2D = False`` sends it through the general solver (tests compare).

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

#: Newton step lengths tried at once (batched backtracking)
STEPS = (1.0, 0.5, 0.25, 0.1)
#: relative error the quadratic-convergence stopping rule aims at (one-pair estimates of
#: the rate are noisy, so this is far below the accuracy we promise)
QUAD_TOL = 1e-10

# The solver's constants, named once: the torch solvers here and the compiled kernels of
# agents.consensus.kernels (which receive them as arguments) read these definitions.
#: default ``tol`` (step below ``tol`` x the problem's scale = converged), by dtype
DEFAULT_TOL = {torch.float32: 1e-6, torch.float64: 1e-10}
#: relative slack of the data-point certificate ``|R| <= eta (1 + slack)``, by dtype
CERT_SLACK = {torch.float32: 2e-5, torch.float64: 1e-9}
#: coordinates beyond this (or nonzero below its inverse) are rescaled by a power of two
RESCALE_LIMIT = {torch.float32: 1e15, torch.float64: 1e150}
#: points closer than ``COINCIDE_ULPS * eps * (max|c| + scale)`` count as the same point
COINCIDE_ULPS = 64
#: 2-D Newton system singular when ``det H <= NEWTON2_DET_RTOL * trace(H)^2`` (~1e-12 S^2)
NEWTON2_DET_RTOL = 2.5e-13
#: d > 2 Newton system not positive definite when a Cholesky pivot is ``<= SPD_PIVOT_RTOL * S``
SPD_PIVOT_RTOL = 1e-12
#: the first step's local model (2-D) is degenerate when ``det(H + lam I) <= LEAVE_DET_RTOL * S^2``;
#: its secular equation starts at ``lam = LEAVE_LAM0 * S`` and takes LEAVE_NEWTON_ITERS Newton steps
LEAVE_DET_RTOL = 1e-12
LEAVE_LAM0 = 1e-12
LEAVE_NEWTON_ITERS = 4
#: stuck test: points within ``STUCK_MERGE`` x the nearest distance are merged; stuck when
#: ``|R| > eta (1 + STUCK_RTOL) + STUCK_ATOL * sum w``
STUCK_MERGE = 4.0
STUCK_RTOL = 1e-3
STUCK_ATOL = 1e-6
#: the data point nearest to the iterate is tested at iterations ``it % TEST_PERIOD == TEST_PERIOD - 1``
TEST_PERIOD = 3
#: observed quadratic convergence needs two full Newton steps with ``s2 / s1^2 * s2 <= QUAD_CONTRACT``
QUAD_CONTRACT = 0.25
#: ... and a last step ``s2 <= QUAD_LOCAL_STEP * (distance to the nearest data point)``: Newton's
#: quadratic regime is local to the nearest points (F's curvature changes at them); a rate L = s2/s1^2
#: measured from a first step outside it predicted 1e-11 m where the next step was 2e-6 m (d = 3,
#: 4 liars among 8 claims: the median-distance scale was ~750 m, so the relative stop alone was loose)
QUAD_LOCAL_STEP = 1e-4
#: weighted median: the half-weight point is found with this relative tolerance, by dtype
WMEDIAN_REL = {torch.float32: 1e-6, torch.float64: 1e-12}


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
    # fast path (the common case): everything finite, no mask, no weights -> nothing to check
    all_finite = bool(torch.isfinite(X.sum()))  # one reduction; NaN/inf anywhere make it non-finite
    if all_finite and weights is None and mask is None:
        return X, w, is_np
    used = w > 0
    if all_finite:
        finite = torch.ones(bshape, dtype=torch.bool, device=X.device)
    else:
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
    rel = WMEDIAN_REL.get(v.dtype, WMEDIAN_REL[torch.float32])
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
        init: optional ``(..., d)`` warm start (e.g. last step's median); rows with
            NaN/inf start cold. Used where the medoid fails its certificate.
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
    init_t = None if init is None else _init(init, X, bshape, d)
    if kernel_dispatch(Xf):
        y, info = _solve_kernel(Xf, wf, init_t, tol, max_iter)
        out = y.reshape(*bshape, d)
        if is_np:
            out = out.numpy()
        return (out, info) if return_info else out
    # keep squared distances inside the float range: rescale by a power of two if needed
    if Xf.numel():
        lo_, hi_ = torch.aminmax(Xf)
        amax = max(-float(lo_), float(hi_))
    else:
        amax = 0.0
    lim = RESCALE_LIMIT.get(Xf.dtype, RESCALE_LIMIT[torch.float64])
    k = 0
    if amax > lim or 0.0 < amax < 1.0 / lim:
        k = int(np.floor(np.log2(amax)))
        Xf = torch.ldexp(Xf, torch.tensor(-k, device=Xf.device))
        init_t = None if init_t is None else torch.ldexp(init_t, torch.tensor(-k, device=Xf.device))
    with torch.no_grad():
        y, info = _solve(Xf, wf, tol=tol, max_iter=max_iter, init=init_t)
    if k:
        y = torch.ldexp(y, torch.tensor(k, device=y.device))
    out = y.reshape(*bshape, d)
    if is_np:
        out = out.cpu().numpy()
    return (out, info) if return_info else out


#: send small CPU problems to the compiled kernel (agents.consensus.kernels; tests switch it off
#: to exercise the torch solvers): it runs the general solver's algorithm problem by problem,
#: free of the ~5 us per-op overhead that bounds the torch solvers on small batches
KERNEL_DISPATCH = True
#: the kernel runs batches of at most this many ``problems x reporters``: the largest measured
#: (bench/consensus.py --sections crossover, 1 torch thread: the kernel was faster up to it for
#: every N, d tried); larger batches stay with torch
KERNEL_MAX_WORK = 1 << 21
#: ... and, for float32, at most this many problems: torch's float32 solvers catch up between
#: 4096 problems (kernel 0.4-1.0x torch's time) and 16384 (0.6-1.5x, mostly > 1 for n <= 33; the
#: kernel computes in float64); for float64 the kernel stayed faster (0.25-0.98x at 16384)
KERNEL_MAX_PROBLEMS_F32 = 8192


def kernel_dispatch(Xf: Tensor) -> bool:
    """Does ``geometric_median`` send ``Xf (M, n, d)`` to the compiled kernel? CPU, float32 or
    float64, ``KERNEL_DISPATCH`` on, numba installed, ``M * n <= KERNEL_MAX_WORK`` and, for
    float32, ``M <= KERNEL_MAX_PROBLEMS_F32``. GPU tensors and big batches stay with torch."""
    if not KERNEL_DISPATCH or Xf.device.type != "cpu" or Xf.dtype not in (torch.float32, torch.float64):
        return False
    M, n, d = Xf.shape
    if M == 0 or M * n > KERNEL_MAX_WORK or (Xf.dtype == torch.float32 and M > KERNEL_MAX_PROBLEMS_F32):
        return False
    from . import kernels

    return kernels.available()


def _solve_kernel(Xf: Tensor, wf: Tensor, init_t: Tensor | None, tol, max_iter: int) -> tuple[Tensor, GeoMedInfo]:
    """:func:`_solve`'s algorithm in the compiled kernel: Xf (M, n, d), wf (M, n) -> (M, d)."""
    from . import kernels

    dtype = np.float32 if Xf.dtype == torch.float32 else np.float64
    Xn = np.ascontiguousarray(Xf.detach().numpy(), dtype=np.float64)
    Wn = np.ascontiguousarray(wf.detach().numpy(), dtype=np.float64)
    In = None if init_t is None else np.ascontiguousarray(init_t.detach().numpy(), dtype=np.float64)
    out, iters, kinds = kernels._solve_arrays(Xn, Wn, In, dtype, tol, max_iter)
    info = GeoMedInfo(int(iters.max()) if iters.size else 0, int((kinds == kernels.KIND_DATAPOINT).sum()),
                      int((kinds == kernels.KIND_UNCONVERGED).sum()))
    return torch.from_numpy(out).to(Xf.dtype), info


def _init(init, X: Tensor, bshape, d: int) -> Tensor:
    t, _ = _as_tensor(init, "init", X.device)
    t = torch.broadcast_to(t.to(X.dtype), (*bshape, d)).reshape(-1, d)
    return t


def _median_uniform(v: Tensor, valid: Tensor, nv: Tensor) -> Tensor:
    """Unweighted median along the last dim over ``valid`` entries (middle two averaged).
    v, valid (..., n), nv (...) the count of valid entries (>= 1) -> (...)."""
    big = torch.finfo(v.dtype).max
    vs = torch.sort(torch.where(valid, v, big), dim=-1).values
    shp = (*vs.shape[:-1], 1)
    lo = torch.div(nv - 1, 2, rounding_mode="floor")[..., None].expand(shp)
    hi = torch.div(nv, 2, rounding_mode="floor")[..., None].expand(shp)
    return (0.5 * (torch.gather(vs, -1, lo) + torch.gather(vs, -1, hi))).squeeze(-1)


# The solver works in a "batch-last" layout: points (d, n, A), weights (n, A). Reductions
# over the n reporters then add contiguous planes (20x faster in torch on CPU than reducing
# a short last dim), and selections are done with arithmetic masks instead of torch.where.


def _le_f(a: Tensor, b: Tensor) -> Tensor:
    """Float mask of ``a <= b`` (1.0 / 0.0). Comparisons that make bool tensors, and
    arithmetic with them, are ~25x slower than float arithmetic in CPU torch here."""
    return ((b - a).sign() + 1).clamp(max=1)


def _sq_norm_planes(D: Tensor) -> Tensor:
    """(d, ...) -> (...) sum of squares over the leading dim (fused, in place: fresh
    temporaries of this size cost more than the arithmetic in CPU torch here)."""
    out = D[0] * D[0]
    for i in range(1, D.shape[0]):
        out.addcmul_(D[i], D[i])
    return out


def _norm_planes(D: Tensor) -> Tensor:
    """(d, ...) -> (...) Euclidean norm over the leading dim."""
    return _sq_norm_planes(D).sqrt_()


def _take(t: Tensor, idx: Tensor) -> Tensor:
    """Select problems ``idx`` along the last (problem) dim. ``index_select`` on a 2-D
    view: 4-10x faster than advanced indexing or ``index_select`` on a 3-D tensor."""
    if t.ndim == 1:
        return t.index_select(0, idx)
    return t.reshape(-1, t.shape[-1]).index_select(1, idx).reshape(*t.shape[:-1], idx.numel())


def _put(t: Tensor, idx: Tensor, v: Tensor) -> None:
    """In place ``t[..., idx] = v`` along the last (problem) dim (contiguous ``t``)."""
    if t.ndim == 1:
        t.index_copy_(0, idx, v)
    else:
        t.view(-1, t.shape[-1]).index_copy_(1, idx, v.reshape(-1, idx.numel()))


def _test_at(Z: Tensor, w: Tensor, xk: Tensor | None, delta: Tensor, slack: float, dist: Tensor | None = None) -> Tensor:
    """Is the data point ``xk (d, A)`` the minimiser? Z (d, n, A), w (n, A), delta (A,) -> (A,) bool.
    ``xk=None`` means the origin (then ``dist`` may pass the norms of Z).

    Exact sub-gradient test: ``|| sum_{x_i != x_k} w_i u_ik || <= sum_{x_i == x_k} w_i``.
    """
    D = Z if xk is None else Z - xk[:, None, :]
    if dist is None:
        dist = _norm_planes(D)  # (n, A)
    wco = w * _le_f(dist, delta)
    mult = wco.sum(0)
    inv = (w - wco).div_(torch.maximum(dist, delta))
    G = torch.stack([(inv * D[j]).sum(0) for j in range(D.shape[0])])  # (d, A)
    g = _norm_planes(G)
    return g <= mult * (1 + slack)


def _onehot_min(v: Tensor) -> Tensor:
    """(n, A) -> (n, A) float one-hot of the first minimum along dim 0 (float ops only).

    A running "seen" plane instead of ``cumsum`` over dim 0 (which is not vectorised
    across the problems in CPU torch and cost ~10x more here)."""
    m = 1 - (v - v.amin(0)).sign()  # 1 at minima, 0 elsewhere
    if v.shape[0] > 32 or v.shape[1] < NETWORK_MIN_A:  # few problems: fewer ops wins
        return m * (2 - torch.cumsum(m, 0)).clamp(0, 1)
    seen = m[0].clone()
    for k in range(1, v.shape[0]):
        o = m[k] - m[k] * seen
        m[k] = o
        seen += o
    return m


#: sorting networks (odd-even transposition) replace torch.sort for the medoid's median
#: distance when there are many problems and few reporters (sort is ~8x slower there)
NETWORK_MAX_N = 16
NETWORK_MIN_A = 2048
#: up to this many pairwise elements the medoid's (n, n, M) block is built at once
SMALL_BLOCK = 1 << 16


def _median_planes(v: Tensor, pen: Tensor, nv: Tensor, all_valid: bool) -> Tensor:
    """Unweighted median over dim 0 of the valid entries (middle two averaged), as
    :func:`_median_uniform` but for the batch-last layout.
    v (n, A) values, pen (n, A) 0 for valid entries and a huge finite penalty for invalid
    ones, nv (A,) count of valid entries (>= 1) -> (A,)."""
    n, A = v.shape
    if n > NETWORK_MAX_N or A < NETWORK_MIN_A:
        return _median_uniform(v.T, (pen == 0).T, nv)
    r = list((v + pen).unbind(0)) if not all_valid else list(v.unbind(0))
    for rnd in range(n):
        for j in range(rnd % 2, n - 1, 2):
            a, b = r[j], r[j + 1]
            r[j], r[j + 1] = torch.minimum(a, b), torch.maximum(a, b)
    if all_valid:
        return 0.5 * (r[(n - 1) // 2] + r[n // 2])
    vs = torch.stack(r)
    lo = torch.div(nv - 1, 2, rounding_mode="floor")[None]
    hi = torch.div(nv, 2, rounding_mode="floor")[None]
    return (0.5 * (torch.gather(vs, 0, lo) + torch.gather(vs, 0, hi))).squeeze(0)


def _spd_solve_planes(pR: Tensor, u: Tensor, S: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
    """Solve ``H p = R`` with ``H = S I - sum_n pR_i u_j`` for small d, one unrolled
    Cholesky per problem on (A,) planes (far faster than batched LAPACK on tiny matrices).
    pR, u (d, n, A), S (A,), R (d, A) -> (p (d, A), ok (A,) positive definite)."""
    d = R.shape[0]
    tiny = torch.finfo(R.dtype).tiny
    h = [[None] * d for _ in range(d)]
    for i in range(d):
        for j in range(i, d):
            v = -(pR[i] * u[j]).sum(0)
            h[i][j] = v + S if i == j else v
    L = [[None] * d for _ in range(d)]
    ok = torch.ones_like(S, dtype=torch.bool)
    for j in range(d):
        acc = h[j][j]
        for k in range(j):
            acc = acc - L[j][k] * L[j][k]
        ok = ok & (acc > SPD_PIVOT_RTOL * S)
        L[j][j] = acc.clamp_min(tiny).sqrt()
        for i in range(j + 1, d):
            a = h[j][i]
            for k in range(j):
                a = a - L[i][k] * L[j][k]
            L[i][j] = a / L[j][j]
    z = [None] * d
    for i in range(d):
        a = R[i]
        for k in range(i):
            a = a - L[i][k] * z[k]
        z[i] = a / L[i][i]
    p = [None] * d
    for i in reversed(range(d)):
        a = z[i]
        for k in range(i + 1, d):
            a = a - L[k][i] * p[k]
        p[i] = a / L[i][i]
    return torch.stack(p), ok


def _hess_2d(D: Tensor, q: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``sum q_i (|D_i|^2 I - D_i D_i^T)`` entries (h00, h01, h11), each (A,).
    D (2, n, A), q (n, A)."""
    t0 = q * D[0]
    t1 = q * D[1]
    h11 = (t0 * D[0]).sum(0)
    h01 = (t0.mul_(D[1])).sum(0).neg_()
    h00 = (t1.mul_(D[1])).sum(0)
    return h00, h01, h11


def _newton_2d(D: Tensor, q: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
    """Newton direction in 2-D: ``H = sum q_i (|D_i|^2 I - D_i D_i^T)`` (q = w/d^3, which
    is ``sum w/d (I - u u^T)``), ``p = H^-1 R`` by Cramer's rule.
    D (2, n, A), q (n, A), R (2, A) -> (p (2, A) finite, ok (A,) H well conditioned)."""
    h00, h01, h11 = _hess_2d(D, q)
    det = h00 * h11 - h01 * h01
    tr = h00 + h11
    ok = det > (tr * tr) * NEWTON2_DET_RTOL  # as det > 1e-12 S^2 with S = tr (sum w/d)
    det = torch.where(ok, det, 1.0)
    p = torch.stack([h11 * R[0] - h01 * R[1], h00 * R[1] - h01 * R[0]]).div_(det)
    return p, ok


def _step_blm(D: Tensor, dist: Tensor, w: Tensor, delta: Tensor) -> tuple[Tensor, Tensor]:
    """Newton direction (VZ step where Newton is undefined) and the Vardi-Zhang step.

    D = Z - y (d, n, A), dist (n, A), w (n, A), delta (A,) -> (p (d, A), vz (d, A)).
    """
    d = D.shape[0]
    tiny = torch.finfo(D.dtype).tiny
    any_co = bool((dist.amin(0) <= delta).any())
    ds = torch.maximum(dist, delta)
    inv = w / ds
    if any_co:
        wco = w * _le_f(dist, delta)
        eta = wco.sum(0)
        inv = (w - wco) / ds
    R = torch.stack([(inv * D[j]).sum(0) for j in range(d)])  # (d, A): minus the gradient of the smooth part
    S = inv.sum(0).clamp_min(tiny)
    if any_co:
        fac = (1 - eta / _norm_planes(R).clamp_min(tiny)).clamp_min(0)
        vz = R * (fac / S)
    else:
        vz = R / S
    if d == 2:
        p, ok = _newton_2d(D, inv / (ds * ds), R)
        if any_co:
            ok = ok & (eta == 0)
        return torch.where(ok, p, vz), vz  # not lerp: p may be inf where not ok
    u = D / ds  # (d, n, A) unit vectors (garbage where coincident, but inv = 0 there)
    pR = inv * u  # (d, n, A): w u / ds, for the Hessian
    p, ok = _spd_solve_planes(pR, u, S, R)
    ok = ok & torch.isfinite(p).all(0)
    if any_co:
        ok = ok & (eta == 0)
    p = torch.where(ok, p, vz)
    return p, vz


def _leave_datapoint(D: Tensor, dist: Tensor, w: Tensor, delta: Tensor, newton_iters: int = LEAVE_NEWTON_ITERS) -> Tensor:
    """First step away from a data point that failed the certificate (2-D only).

    Minimises the local model ``eta ||s|| - R.s + 1/2 s^T H s`` (eta: weight sitting at
    the point, R, H: gradient and Hessian of the other terms): ``s = (H + lam I)^-1 R``
    with ``||s|| = eta / lam``, solved for lam by Newton on ``1/||s(lam)|| - lam/eta``
    (as in trust-region subproblems). Much closer to the median than the Vardi-Zhang
    step, which is the first-order version of the same model.
    D = Z - x_k (2, n, A), dist (n, A), w (n, A), delta (A,) -> s (2, A) (the VZ step
    where the model is degenerate or does not decrease F).
    """
    tiny = torch.finfo(D.dtype).tiny
    ds = torch.maximum(dist, delta)
    wco = w * _le_f(dist, delta)
    eta = wco.sum(0)
    inv = (w - wco) / ds
    R = torch.stack([(inv * D[0]).sum(0), (inv * D[1]).sum(0)])
    S = inv.sum(0).clamp_min(tiny)
    a, b, c = _hess_2d(D, inv.div_(ds * ds))
    r = _norm_planes(R)
    vz = R * ((1 - eta / r.clamp_min(tiny)).clamp_min(0) / S)
    lam = torch.zeros_like(S) + LEAVE_LAM0 * S
    etac = eta.clamp_min(tiny)
    for _ in range(newton_iters):
        ap, cp = a + lam, c + lam
        det = (ap * cp - b * b).clamp_min(tiny)
        s0 = (cp * R[0] - b * R[1]) / det
        s1 = (ap * R[1] - b * R[0]) / det
        ns2 = (s0 * s0 + s1 * s1).clamp_min(tiny)
        ns = ns2.sqrt()
        q0 = (cp * s0 - b * s1) / det
        q1 = (ap * s1 - b * s0) / det
        sMs = s0 * q0 + s1 * q1
        psi = 1 / ns - lam / etac
        dpsi = sMs / (ns2 * ns) - 1 / etac
        lam = (lam - psi / dpsi).clamp_min(0)
    ap, cp = a + lam, c + lam
    det = ap * cp - b * b
    ok = (det > (S * S) * LEAVE_DET_RTOL) & (eta > 0) & (r > eta)
    det = torch.where(ok, det, 1.0)
    s = torch.stack([(cp * R[0] - b * R[1]) / det, (ap * R[1] - b * R[0]) / det])
    ok = ok & torch.isfinite(s).all(0)
    s = torch.where(ok, s, vz)
    dF, _, _ = _delta_f(w, D, dist, s)
    return torch.where(dF < 0, s, vz)


def _delta_f(w: Tensor, D: Tensor, dist: Tensor, p: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """F(y + p) - F(y) without cancellation, with D = Z - y.

    Uses ``||x - y'|| - ||x - y|| = -(y' - y).(D + D') / (||D|| + ||D'||)``, which stays
    accurate in float32 even when far points dominate F.
    w (n, A), D (d, n, A), dist (n, A), p (d, A) -> (dF (A,), D' (d, n, A), ||D'|| (n, A)).
    """
    Dn = D - p[:, None, :]
    dn = _norm_planes(Dn)
    # p.(D + D') = 2 p.D - |p|^2 (D' = D - p), fused in place
    num = D[0] * p[0]
    for j in range(1, D.shape[0]):
        num.addcmul_(D[j], p[j])
    num.mul_(2).sub_(_sq_norm_planes(p))
    den = (dist + dn).clamp_min_(torch.finfo(D.dtype).tiny)
    return num.mul_(w).div_(den).sum(0).neg_(), Dn, dn


def _medoid_f(Xt: Tensor, wt: Tensor, unit: bool) -> Tensor:
    """F at every data point, ``Xt (d, n, M)``, ``wt (n, M)`` -> ``(n, M)`` (``unit``: all
    weights are 1), from the distance of each pair once (i < j) into preallocated buffers:
    an (n, n, M) block would be a fresh multi-MB allocation per call whose page faults
    cost more than the arithmetic."""
    d, n, M = Xt.shape
    dtype, dev = Xt.dtype, Xt.device
    Fk = torch.zeros(n, M, dtype=dtype, device=dev)
    Dbuf = torch.empty(d, n - 1, M, dtype=dtype, device=dev)
    sqb = torch.empty(n - 1, M, dtype=dtype, device=dev)
    for i in range(n - 1):
        m = n - 1 - i
        Db, sq = Dbuf[:, :m], sqb[:m]
        torch.sub(Xt[:, i + 1 :], Xt[:, i : i + 1, :], out=Db)
        torch.mul(Db[0], Db[0], out=sq)
        for j in range(1, d):
            sq.addcmul_(Db[j], Db[j])
        sq.sqrt_()  # (m, M): |x_j - x_i| for j > i
        if unit:
            Fk[i + 1 :] += sq
            Fk[i] += sq.sum(0)
        else:
            Fk[i + 1 :].addcmul_(sq, wt[i])
            Fk[i] += (sq * wt[i + 1 :]).sum(0)
    return Fk


# ----------------------------------------------------------------------------- d = 2, equal weights
# The common case (no mask, no weights: every defense call without lost messages, the
# benchmark) in the plane layout with no weight or penalty planes at all, no centred copy
# of the points carried through the iterations (data-point tests work on D = Z - y), and
# the 2x2 algebra on stacked (2, A) tensors (fewer, larger ops: small batches are bound by
# per-op overhead, ~5 us per torch op here, large ones by passes over the (n, A) planes).
# Measured against the general solver on the issue-3 workload (same run, 1 thread, CPU):
# 1.66x at N=9 (18,432 problems), 1.49x at N=3 and N=5 and at B=32, N=9 (576 problems).

#: use the equal-weight 2-D path where it applies (tests switch it off to compare)
FAST_2D = True
#: below this many problems the 2-D path keeps finished ones in the batch (frozen) until the
#: end: the ops cost per-call overhead, not size, there, and compaction is ~30 ops
COMPACT_MIN_A = 256
#: masked equal-weight 2-D problems go to the 2-D path grouped by their count of valid
#: reporters when there is one count or at least this many problems per count
MASKED_GROUP_MIN = 4096
LEAVE_ITERS = 1


def _median_all_valid(v: Tensor) -> Tensor:
    """Median over dim 0 of ``v (n, A)`` (middle two averaged) -> ``(A,)``."""
    n, A = v.shape
    if n > NETWORK_MAX_N or A < NETWORK_MIN_A:
        vs = torch.sort(v.T, dim=-1).values
        return 0.5 * (vs[:, (n - 1) // 2] + vs[:, n // 2])
    return _median_planes(v, None, None, True)


def _hess_unit(u: Tensor, inv: Tensor) -> tuple[Tensor, Tensor]:
    """``T = (sum inv u0^2, sum inv u1^2)`` (2, A) and ``m = sum inv u0 u1`` (A,) for the unit
    vectors ``u = inv * D`` (2, n, A), inv (n, A) = 1/|D|: the 2-D Hessian
    ``sum inv (I - u u^T)`` is ``[[T1, -m], [-m, T0]]``."""
    iu = u * inv
    T = (iu * u).sum(1)
    m = (iu[0].mul_(u[1])).sum(0)
    return T, m


def _argmin_point(X: Tensor, v: Tensor) -> Tensor:
    """Exact coordinates of the first point of least ``v``: X (d, n, A), v (n, A) -> (d, A).
    (Float ops only: -rank at the minima, 0 elsewhere, picks the first; a huge penalty
    hides the others from a min over the reporters.)"""
    n = v.shape[0]
    big = 0.25 * torch.finfo(v.dtype).max
    rank = torch.arange(n, 0, -1, dtype=v.dtype, device=v.device)[:, None]
    key = (v - v.amin(0)).sign_().sub_(1).mul_(rank)
    pen = (key - key.amin(0)).sign_().mul_(big)
    return (X + pen).amin(1)


def _solve_2x2(T: Tensor, m: Tensor, det: Tensor, R: Tensor) -> Tensor:
    """``[[T1, -m], [-m, T0]]^-1 R`` with its determinant ``det``: T, R (2, A), m, det (A,)."""
    return torch.addcmul(T * R, m, R.flip(0)).div_(det)


def _delta_f_unit(D: Tensor, dist: Tensor, p: Tensor, any_co: bool = True) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`_delta_f` with equal weights; also returns ``|p|^2 (A,)``. ``any_co=False``
    promises every ``dist`` > 0. D (2, n, A), dist (n, A), p (2, A)
    -> (dF (A,), D' (2, n, A), ||D'|| (n, A), |p|^2 (A,))."""
    Dn = D - p[:, None, :]
    dn = _norm_planes(Dn)
    p2 = _sq_norm_planes(p)
    p_2 = p * 2
    num = D[0] * p_2[0]
    num.addcmul_(D[1], p_2[1]).sub_(p2)
    den = dist + dn
    if any_co:
        den.clamp_min_(torch.finfo(D.dtype).tiny)
    return num.div_(den).sum(0).neg_(), Dn, dn, p2


def _step_unit_2d(D: Tensor, dist: Tensor, delta: Tensor, any_co: bool) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`_step_blm` with equal weights in 2-D: (Newton step or VZ, VZ step) (2, A), and
    R = minus the gradient (2, A), S = sum of 1/distance (A,), both over the points not
    within ``delta``."""
    tiny = torch.finfo(D.dtype).tiny
    if not any_co:  # every distance is above delta
        inv = dist.reciprocal()
    else:
        inv = torch.maximum(dist, delta).reciprocal_()
        co = _le_f(dist, delta)
        eta = co.sum(0)
        inv.mul_(1 - co)
    u = inv * D  # (2, n, A) unit vectors (0 at coincident points)
    R = u.sum(1)  # (2, A): minus the gradient of the smooth part
    S = inv.sum(0).clamp_min_(tiny)
    T, m = _hess_unit(u, inv)
    det = torch.addcmul(T[0] * T[1], m, m, value=-1)
    tr = T.sum(0)
    ok = det > tr.square_().mul_(NEWTON2_DET_RTOL)
    if any_co:
        ok &= eta == 0
        vz = R * ((1 - eta / _norm_planes(R).clamp_min_(tiny)).clamp_min_(0) / S)
    else:
        vz = R / S
    p = _solve_2x2(T, m, torch.where(ok, det, 1.0), R)
    return torch.where(ok, p, vz), vz, R, S


def _leave_unit_2d(Z, dc, inv, eta, R, r, S, newton_iters: int = LEAVE_ITERS):
    """:func:`_leave_datapoint` with equal weights, from the medoid certificate's sums.
    Z (2, n, A) centred at the medoid, dc (n, A) = |Z|, inv (n, A) = 1/dc (0 at coincident
    points), eta (A,) coincident count, R (2, A) = sum inv Z, r = |R|, S = sum inv
    -> (step (2, A), D' = Z - step, |D'|)."""
    tiny = torch.finfo(Z.dtype).tiny
    T, m = _hess_unit(inv * Z, inv)
    m2 = m * m
    vz = R * ((1 - eta / r.clamp_min(tiny)).clamp_min_(0) / S)
    # start: the root for an isotropic H = h I, h the curvature of H along R
    hR = torch.addcmul(T[1] * R[0].square(), T[0], R[1].square()).addcmul_(m * R[0], R[1], value=-2)
    lam = (eta * hR).div_((r - eta).clamp_min_(tiny) * r.square().clamp_min_(tiny)).clamp_min_(0)
    ietac = eta.clamp_min(tiny).reciprocal_()
    for _ in range(newton_iters):
        Tl = T + lam
        det = (Tl[0] * Tl[1]).sub_(m2).clamp_min_(tiny)
        s = _solve_2x2(Tl, m, det, R)
        ns2 = _sq_norm_planes(s).clamp_min_(tiny)
        ns = ns2.sqrt()
        sMs = (s * _solve_2x2(Tl, m, det, s)).sum(0)
        psi = ns.reciprocal().sub_(lam * ietac)
        dpsi = sMs.div_(ns2.mul_(ns)).sub_(ietac)
        lam = (lam - psi.div_(dpsi)).clamp_min_(0)
    Tl = T + lam
    det = (Tl[0] * Tl[1]).sub_(m2)
    ok = (det > (S * S) * LEAVE_DET_RTOL) & (eta > 0) & (r > eta)
    s = _solve_2x2(Tl, m, torch.where(ok, det, 1.0), R)
    ok &= torch.isfinite(s).all(0)
    s = torch.where(ok, s, vz)
    dF, Dn, dn, _ = _delta_f_unit(Z, dc, s)
    better = dF < 0
    if bool(better.all()):
        return s, Dn, dn
    s = torch.where(better, s, vz)
    D = Z - s[:, None, :]
    return s, D, _norm_planes(D)


def _certify_unit(D: Tensor, Dk: Tensor, delta: Tensor, slack: float) -> Tensor:
    """Is the data point at ``Dk (2, A)`` (relative to the iterate; D (2, n, A) = points
    relative to the iterate) the minimiser (equal weights)? -> (A,) bool."""
    Dt = D - Dk[:, None, :]
    dist = _norm_planes(Dt)
    co = _le_f(dist, delta)
    inv = (1 - co).div_(torch.maximum(dist, delta))
    return _norm_planes((inv * Dt).sum(1)) <= co.sum(0) * (1 + slack)


def _solve_unit_2d(
    Xt: Tensor, *, tol: float, slack: float, max_iter: int, init: Tensor | None
) -> tuple[Tensor, GeoMedInfo]:
    """:func:`_solve` for d = 2 with every weight equal: Xt (2, n, M) -> (M, 2)."""
    _, n, M = Xt.shape
    dtype, dev = Xt.dtype, Xt.device
    eps, tiny = torch.finfo(dtype).eps, torch.finfo(dtype).tiny
    # 1. the medoid, its certificate (whose sums are also the first step's)
    if n * n * M <= SMALL_BLOCK:
        P = torch.sub(Xt[0][:, None, :], Xt[0][None, :, :])
        P.mul_(P)
        diff = torch.sub(Xt[1][:, None, :], Xt[1][None, :, :])
        Fk = P.addcmul_(diff, diff).sqrt_().sum(0)
    else:
        Fk = _medoid_f(Xt, None, True)
    c = _argmin_point(Xt, Fk)  # (2, M) the medoid
    Z = Xt - c[:, None, :]
    dc = _norm_planes(Z)
    scale = _median_all_valid(dc)
    scale = torch.where(scale > 0, scale, dc.amax(0))
    scale = torch.where(scale > 0, scale, 1.0)
    delta = (c.abs().amax(0) + scale).mul_(COINCIDE_ULPS * eps)
    co = _le_f(dc, delta)
    eta = co.sum(0)
    inv = (1 - co).div_(torch.maximum(dc, delta))
    R = (inv * Z).sum(1)
    r = _norm_planes(R)
    hit = r <= eta * (1 + slack)
    result = c
    n_dp = int(hit.sum())
    if n_dp == M:
        return result.T, GeoMedInfo(0, n_dp, 0)
    active = torch.nonzero(~hit).squeeze(-1)
    A = active.numel()
    if A < M:
        Z, dc, inv, eta, R, r, delta, scale = (_take(t, active) for t in (Z, dc, inv, eta, R, r, delta, scale))
    if init is not None:
        y = _take(init.T.contiguous() - result, active)
        cold = ~torch.isfinite(y).all(0)  # NaN/inf init rows start cold
        if bool(cold.any()):
            yc, _, _ = _leave_unit_2d(Z, dc, inv, eta, R, r, inv.sum(0).clamp_min_(tiny))
            y = torch.where(cold, yc, y)
        D = Z - y[:, None, :]
        dist = _norm_planes(D)
    else:
        y, D, dist = _leave_unit_2d(Z, dc, inv, eta, R, r, inv.sum(0).clamp_min_(tiny))
    del Z, dc, inv, eta, R, r
    tsc = scale.mul_(tol)  # tol * scale
    quad_tol = QUAD_TOL / tol
    # frozen problems: `done` (final, await compaction) or `pend` (converged, await the
    # tests, which run in batches: each test pass costs ~50 ops whatever its size)
    done = torch.zeros(A, dtype=torch.bool, device=dev)
    pend = torch.zeros(A, dtype=torch.bool, device=dev)
    n_done = n_pend = 0
    prev = torch.zeros(A, dtype=dtype, device=dev)
    prev_full = torch.zeros(A, dtype=torch.bool, device=dev)
    it = 0
    while A > 0 and it < max_iter:
        it += 1
        co_a = dist.amin(0) <= delta  # the iterate sits on a data point
        any_co = bool(co_a.any())
        p, vz, R, S = _step_unit_2d(D, dist, delta, any_co)
        frozen = (done | pend) if n_done + n_pend else None
        if frozen is not None:
            p.mul_(~frozen)  # frozen problems stay put (D, dist too: the tests read them)
        dF, Dn, dn, p2 = _delta_f_unit(D, dist, p, any_co)
        # a step already below tol that F calls uphill is float noise at the optimum: taken
        acc = (dF < 0) | (p2 <= tsc.square())
        rej = ~acc if frozen is None else ~(acc | frozen)
        n_rej = int(rej.sum())
        if n_rej:
            # batched backtracking along the Newton direction, VZ as the last resort
            ri = torch.nonzero(rej).squeeze(-1)
            Dr, dr = _take(D, ri), _take(dist, ri)
            pr, vzr = _take(p, ri), _take(vz, ri)
            cands = torch.stack([t * pr for t in STEPS[1:]] + [vzr], dim=1)  # (2, K, Ar)
            Dnk = Dr[:, :, None, :] - cands[:, None]  # (2, n, K, Ar)
            dnk = _norm_planes(Dnk)
            numk = (cands[:, None] * (Dr[:, :, None, :] + Dnk)).sum(0)
            denk = (dr[:, None, :] + dnk).clamp_min(tiny)
            fk = -(numk / denk).sum(0)  # (K, Ar)
            best, kbest = fk.min(0)
            best_s = torch.gather(cands, 1, kbest[None, None, :].expand(2, 1, -1))[:, 0]
            best_s = best_s * (best < 0).to(dtype)
            _put(p, ri, best_s)
            p2 = _sq_norm_planes(p)
            Dnr = Dr - best_s[:, None, :]
            _put(Dn, ri, Dnr)
            _put(dn, ri, _norm_planes(Dnr))
        if frozen is not None:
            acc &= ~frozen
        D, dist = Dn, dn
        y += p
        step = p2.sqrt_()
        # converged: a step below tol, or observed quadratic convergence (two full Newton
        # steps s1, s2 with L = s2/s1^2) predicting the next step L*s2^2 below QUAD_TOL
        Ls = step / prev.square().clamp_min_(tiny)
        Ls.mul_(step)
        clean = acc & prev_full & (Ls <= QUAD_CONTRACT)  # two full Newton steps, contracting
        quad = clean & (Ls.mul_(step) <= quad_tol * tsc) & (step <= dist.amin(0).mul_(QUAD_LOCAL_STEP))
        conv = (step <= tsc) | quad
        if frozen is not None:
            conv &= ~frozen
        prev, prev_full = step, acc
        n_conv = int(conv.sum())
        if n_conv:
            pend |= conv
            n_pend += n_conv
        # 2. test the data point nearest to the iterate: for the converged (in batches),
        # and every third step for the others not in clean quadratic convergence (Newton
        # bounces near a data point that is the minimiser, so those are the candidates)
        if it % TEST_PERIOD == TEST_PERIOD - 1:
            test = pend | ~(done | clean)
            n_test = int(test.sum())
        elif n_pend and (n_pend >= 0.25 * A or n_done + n_pend == A or it == max_iter):
            test, n_test = pend, n_pend
        else:
            n_test = 0
        if n_test:
            if n_test == A:  # everyone: no gathers
                ti, Dt, dtt, delt, pendt = None, D, dist, delta, pend
            else:
                ti = torch.nonzero(test).squeeze(-1)
                Dt, dtt, delt, pendt = _take(D, ti), _take(dist, ti), _take(delta, ti), pend.index_select(0, ti)
            n_stuck = 0
            n_pend_t = 0
            if n_pend:
                # Only where the gradient may be large: stuck needs |grad F| > 1e-3 at the
                # iterate y' = y + p (below), and |grad F(y')| <= |R(y)| + 2 |p| S(y) since
                # each unit vector turns by at most 2 |p| / distance (frozen: p = 0); R
                # leaves out the points within delta of y, so those problems are tested.
                maybe = _norm_planes(R).addcmul_(step, S, value=2) > 1e-3
                if any_co:
                    maybe |= co_a
                n_pend_t = int((pend & maybe).sum())
            if n_pend_t:
                # 3. a converged iterate stuck beside a cluster of near-coincident points?
                # (see _solve) Tested with the points within 4x the nearest distance merged
                dl = torch.maximum(delt, STUCK_MERGE * dtt.amin(0))
                wco = _le_f(dtt, dl)
                eta_c = wco.sum(0)
                inv_c = (1 - wco).div_(torch.maximum(dtt, dl))
                Rc = (inv_c * Dt).sum(1)
                rc = _norm_planes(Rc)
                stuck = (rc > eta_c * (1 + STUCK_RTOL) + STUCK_ATOL * n) & pendt
                n_stuck = int(stuck.sum())
                if n_stuck:
                    sl = torch.nonzero(stuck).squeeze(-1)
                    si = sl if ti is None else ti.index_select(0, sl)
                    Sc = inv_c[:, sl].sum(0).clamp_min(tiny)
                    jump = Rc[:, sl] * ((1 - eta_c[sl] / rc[sl]) / Sc)
                    y[:, si] += jump
                    Dn_s = D[..., si] - jump[:, None, :]
                    D[..., si] = Dn_s
                    dist[:, si] = _norm_planes(Dn_s)
                    pend[si] = False
                    prev[si] = 0.0
            Dk = _argmin_point(Dt, dtt)
            okp = _certify_unit(Dt, Dk, delt, slack)
            if n_stuck:
                okp &= ~stuck  # they moved; their Dk is stale
            n_ok = int(okp.sum())
            if n_ok:
                if ti is None:
                    y.addcmul_(Dk, okp.to(dtype))
                    pend |= okp
                else:
                    hi = ti[okp]
                    y[:, hi] += Dk[:, okp]
                    pend[hi] = True
                n_dp += n_ok
            # every pending problem was tested: final now
            done |= pend
            pend.zero_()
            n_pend = 0
            n_done = int(done.sum())
        if n_done and (n_done == A or it == max_iter or (n_done >= 0.25 * A and A >= COMPACT_MIN_A)):
            di = torch.nonzero(done).squeeze(-1)
            result.index_add_(1, active.index_select(0, di), _take(y, di))  # result holds c there
            keep = torch.nonzero(~done).squeeze(-1)
            active = active.index_select(0, keep)
            D, dist, y, delta, tsc, prev = (_take(t, keep) for t in (D, dist, y, delta, tsc, prev))
            done, pend, prev_full = done[keep], pend[keep], prev_full[keep]
            n_done = 0
            A = active.numel()
    n_unconv = A
    if n_unconv:
        result.index_add_(1, active, y)
    return result.T, GeoMedInfo(it, n_dp, n_unconv)


def _solve_masked_2d(
    X: Tensor, valid: Tensor, *, tol: float, slack: float, max_iter: int, init: Tensor | None
) -> tuple[Tensor, GeoMedInfo]:
    """Equal weights where ``valid`` (a mask, e.g. excluded suspects), d = 2: the problems
    grouped by their count of valid reporters, each group's valid points gathered to the
    front and solved by :func:`_solve_unit_2d` (masked points have no influence, so this
    is the same problem). X (M, n, 2), valid (M, n) bool -> (M, 2)."""
    M, n, _ = X.shape
    nv = valid.sum(1)
    order = torch.sort((~valid).to(torch.uint8), dim=1, stable=True).indices  # valid first
    Xs = torch.gather(X, 1, order[..., None].expand(M, n, 2))
    out = torch.empty(M, 2, dtype=X.dtype, device=X.device)
    its = n_dp = n_unconv = 0
    for k in torch.unique(nv).tolist():
        idx = torch.nonzero(nv == k).squeeze(-1)
        Xk = Xs.index_select(0, idx)[:, :k]
        if k == 1:
            out.index_copy_(0, idx, Xk[:, 0])
            n_dp += idx.numel()
            continue
        yk, info = _solve_unit_2d(
            Xk.permute(2, 1, 0).contiguous(), tol=tol, slack=slack, max_iter=max_iter,
            init=None if init is None else init.index_select(0, idx),
        )
        out.index_copy_(0, idx, yk)
        its, n_dp, n_unconv = max(its, info.iterations), n_dp + info.n_at_datapoint, n_unconv + info.n_unconverged
    return out, GeoMedInfo(its, n_dp, n_unconv)


def _solve(X: Tensor, w: Tensor, *, tol, max_iter: int, init=None) -> tuple[Tensor, GeoMedInfo]:
    """X (M, n, d), w (M, n) (masked = 0, every row has a positive weight) -> (M, d)."""
    M, n, d = X.shape
    dtype, dev = X.dtype, X.device
    eps = torch.finfo(dtype).eps
    big = torch.finfo(dtype).max
    if tol is None:
        tol = DEFAULT_TOL.get(dtype, DEFAULT_TOL[torch.float32])
    slack = CERT_SLACK.get(dtype, CERT_SLACK[torch.float32])
    if n == 1:
        return X[:, 0, :].clone(), GeoMedInfo(0, M, 0)
    Xt = X.permute(2, 1, 0).contiguous()  # (d, n, M)
    wt = w.T.contiguous()  # (n, M)
    big = 0.25 * big  # a penalty that cannot overflow when added to a distance
    wmin, wmax = float(wt.amin()), float(wt.amax())
    all_valid = wmin > 0
    if all_valid:  # the common case: no bool planes (slow in CPU torch)
        uniform = wmin == wmax
        if uniform and d == 2 and FAST_2D:
            return _solve_unit_2d(Xt, tol=tol, slack=slack, max_iter=max_iter, init=init)
        valid_f = None
        invalid_pen = torch.zeros_like(wt)
        nv = torch.full((M,), n, dtype=torch.int64, device=dev)
    else:
        valid = wt > 0
        valid_f = valid.to(dtype)
        invalid_pen = (1 - valid_f) * big
        uniform = bool((~valid | (wt == wt.amax(0))).all())
        if uniform and d == 2 and FAST_2D:
            vm = w > 0
            counts = torch.unique(vm.sum(1))
            # one solver call per count: worth it for one count or large groups (each call
            # costs ~1000 ops of overhead)
            if counts.numel() == 1 or M >= MASKED_GROUP_MIN * counts.numel():
                return _solve_masked_2d(X, vm, tol=tol, slack=slack, max_iter=max_iter, init=init)
        nv = valid.sum(0)
    # medoid (data point of least F): if the median is a data point, it is the medoid.
    unit = uniform and all_valid
    if n * n * M <= SMALL_BLOCK:  # few problems: the whole (n, n, M) block at once (fewer ops)
        P = torch.sub(Xt[0][:, None, :], Xt[0][None, :, :])
        P.mul_(P)
        for j in range(1, d):
            diff = torch.sub(Xt[j][:, None, :], Xt[j][None, :, :])
            P.addcmul_(diff, diff)
        P.sqrt_()
        Fk = P.sum(0) if unit else (P * wt[:, None, :]).sum(0)
    else:
        Fk = _medoid_f(Xt, wt, unit)
    oh = _onehot_min(Fk.add_(invalid_pen))
    c = torch.stack([(Xt[j] * oh).sum(0) for j in range(d)])  # (d, M) the medoid
    Z = Xt - c[:, None, :]  # (d, n, M) centred
    dc = _norm_planes(Z)  # (n, M) distances to the medoid
    # scale: the (weighted) median distance to the medoid; the honest spread
    scale = _median_planes(dc, invalid_pen, nv, all_valid) if uniform else weighted_median_1d(dc.T, w)
    far = (dc if valid_f is None else dc * valid_f).amax(0)
    scale = torch.where(scale > 0, scale, far)
    scale = torch.where(scale > 0, scale, 1.0)
    # points closer than this are the same point (rounding of the centring included)
    delta = COINCIDE_ULPS * eps * (c.abs().amax(0) + scale)
    result = torch.empty(d, M, dtype=dtype, device=dev)
    n_dp = 0
    # 1. data-point certificate at the start candidate (medoid, or the point nearest the coordinate median)
    hit = _test_at(Z, wt, None, delta, slack, dist=dc)  # the medoid is the origin now
    result.copy_(c)  # certified medoids are final; the others are overwritten below
    n_dp += int(hit.sum())
    active = torch.nonzero(~hit).squeeze(-1)
    A = active.numel()
    if A < M:
        Z, wt, delta, scale, invalid_pen, dc = (_take(t, active) for t in (Z, wt, delta, scale, invalid_pen, dc))
    if init is not None:
        y = _take(init.T.contiguous() - c, active)
        cold = ~torch.isfinite(y).all(0)  # NaN/inf init rows start cold
        if bool(cold.any()):
            yc = _leave_datapoint(Z, dc, wt, delta) if d == 2 else _step_blm(Z, dc, wt, delta)[1]
            y = torch.where(cold, yc, y)
        D = Z - y[:, None, :]
        dist = _norm_planes(D)
    else:
        y = torch.zeros(d, A, dtype=dtype, device=dev)
        D = Z
        dist = dc
        # leave the medoid (it failed the test, so there is a descent step)
        if d == 2:
            y = _leave_datapoint(D, dist, wt, delta)
        else:
            _, y = _step_blm(D, dist, wt, delta)
        D = Z - y[:, None, :]
        dist = _norm_planes(D)
    done = torch.zeros(A, dtype=torch.bool, device=dev)
    prev = torch.zeros(A, dtype=dtype, device=dev)
    prev_full = torch.zeros(A, dtype=torch.bool, device=dev)
    it = 0
    while active.numel() > 0 and it < max_iter:
        it += 1
        p, vz = _step_blm(D, dist, wt, delta)
        dF, Dn, dn = _delta_f(wt, D, dist, p)
        acc = (dF < 0) & ~done
        rej = ~acc & ~done
        if bool(rej.any()):
            # a rejected step already below tol is float noise at the optimum: stop there
            # (backtracking would return a step of ~0 too; convergence then runs the same
            # cluster and data-point tests)
            tiny_p = rej & (_sq_norm_planes(p) <= (tol * scale).square())
            if bool(tiny_p.any()):
                tpi = torch.nonzero(tiny_p).squeeze(-1)
                p = p.clone()
                _put(p, tpi, torch.zeros(d, tpi.numel(), dtype=dtype, device=dev))
                _put(Dn, tpi, _take(D, tpi))
                _put(dn, tpi, _take(dist, tpi))
                acc = acc | tiny_p
                rej = rej & ~tiny_p
        any_done = bool(done.any())
        if not bool(rej.any()):
            # D, dist of finished problems are never read again (they only await
            # compaction), so they may move with the others
            step_v = torch.where(done, 0.0, p) if any_done else p
            D, dist = Dn, dn
        else:
            # batched backtracking along the Newton direction, VZ as the last resort
            ri = torch.nonzero(rej).squeeze(-1)
            Dr, dr, wr = _take(D, ri), _take(dist, ri), _take(wt, ri)
            pr, vzr = _take(p, ri), _take(vz, ri)
            # all candidates in one batched evaluation: (d, K, Ar)
            cands = torch.stack([t * pr for t in STEPS[1:]] + [vzr], dim=1)
            Dnk = Dr[:, :, None, :] - cands[:, None]  # (d, n, K, Ar)
            dnk = _norm_planes(Dnk)
            numk = (cands[:, None] * (Dr[:, :, None, :] + Dnk)).sum(0)
            denk = (dr[:, None, :] + dnk).clamp_min(torch.finfo(dtype).tiny)
            fk = -(wr[:, None, :] * numk / denk).sum(0)  # (K, Ar)
            best, kbest = fk.min(0)
            best_s = torch.gather(cands, 1, kbest[None, None, :].expand(d, 1, -1))[:, 0]
            best_s = best_s * (best < 0).to(dtype)
            step_v = torch.where(acc, p, 0.0)
            _put(step_v, ri, best_s)
            D, dist = Dn, dn  # rejected ones are overwritten next; finished ones are not read
            Dnr = Dr - best_s[:, None, :]
            _put(D, ri, Dnr)
            _put(dist, ri, _norm_planes(Dnr))
        y = y + step_v
        step = _norm_planes(step_v)
        # converged: a step below tol, or observed quadratic convergence (two full Newton
        # steps s1, s2 with L = s2/s1^2) predicting the next step L*s2^2 below QUAD_TOL
        L = step / prev.square().clamp_min(torch.finfo(dtype).tiny)
        quad = (acc & prev_full & (L * step <= QUAD_CONTRACT) & (L * step.square() <= QUAD_TOL * scale)
                & (step <= (dist + invalid_pen).amin(0) * QUAD_LOCAL_STEP))
        conv = ((step <= tol * scale) | quad) & ~done
        prev, prev_full = step, acc
        if bool(conv.any()):
            # 3. a tiny step may mean "stuck beside a cluster of near-coincident points"
            # (Weiszfeld/VZ steps shrink like the distance to them). Test the iterate with
            # the nearby points merged (radius 4x the nearest distance): at a true optimum
            # this passes trivially (the full gradient is ~0); if it fails, leave the
            # cluster by the merged Vardi-Zhang step and keep iterating.
            ci = torch.nonzero(conv).squeeze(-1)
            Dc, dcc, wc = _take(D, ci), _take(dist, ci), _take(wt, ci)
            dl = torch.maximum(_take(delta, ci), STUCK_MERGE * (dcc + _take(invalid_pen, ci)).amin(0))
            wco = wc * _le_f(dcc, dl)
            eta_c = wco.sum(0)
            inv_c = (wc - wco) / torch.maximum(dcc, dl)
            Rc = torch.stack([(inv_c * Dc[j]).sum(0) for j in range(d)])
            rc = _norm_planes(Rc)
            stuck = rc > eta_c * (1 + STUCK_RTOL) + STUCK_ATOL * wc.sum(0)
            if bool(stuck.any()):
                si = ci[stuck]
                Sc = inv_c[:, stuck].sum(0).clamp_min(torch.finfo(dtype).tiny)
                jump = Rc[:, stuck] * ((1 - eta_c[stuck] / rc[stuck]) / Sc)
                y[:, si] = y[:, si] + jump
                Dn_s = D[..., si] - jump[:, None, :]
                D[..., si] = Dn_s
                dist[:, si] = _norm_planes(Dn_s)
                conv[si] = False
                prev[si] = 0.0
        # 2. test the data point nearest to the iterate: now and then for all, always for
        # the converged (also catches a medoid mis-picked because float32 F cannot tell
        # close data points apart when far liars dominate F)
        test = ~done if it % TEST_PERIOD == TEST_PERIOD - 1 else conv
        n_test = int(test.sum())
        if n_test:
            if n_test == test.numel():  # everyone: no gathers
                ohn = _onehot_min(dist + invalid_pen)
                zt, wtt, dtt = Z, wt, delta
            else:
                ti = torch.nonzero(test).squeeze(-1)
                ohn = _onehot_min(_take(dist, ti) + _take(invalid_pen, ti))
                zt, wtt, dtt = _take(Z, ti), _take(wt, ti), _take(delta, ti)
            xn = torch.stack([(zt[j] * ohn).sum(0) for j in range(d)])
            okp = _test_at(zt, wtt, xn, dtt, slack)
            n_ok = int(okp.sum())
            if n_ok:
                if n_test == test.numel():
                    okf = okp.to(dtype)
                    y = torch.lerp(y, xn, okf)
                    conv |= okp
                else:
                    hi = ti[okp]
                    y[:, hi] = xn[:, okp]
                    conv[hi] = True
                n_dp += n_ok
        done |= conv
        nd = int(done.sum())
        if nd and (nd >= 0.25 * done.numel() or nd == done.numel() or it == max_iter):
            di = torch.nonzero(done).squeeze(-1)
            gi = active.index_select(0, di)
            result.index_add_(1, gi, _take(y, di))  # result holds c there
            keep = torch.nonzero(~done).squeeze(-1)
            active = active.index_select(0, keep)
            Z, D, dist, y, wt, delta, scale, invalid_pen = (
                _take(t, keep) for t in (Z, D, dist, y, wt, delta, scale, invalid_pen)
            )
            done, prev, prev_full = done[keep], prev[keep], prev_full[keep]
    n_unconv = int(active.numel())
    if n_unconv:
        result.index_add_(1, active, y)
    return result.T, GeoMedInfo(it, n_dp, n_unconv)
