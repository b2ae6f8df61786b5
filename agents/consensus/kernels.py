"""Compiled kernels (numba) for small consensus problems: the gateway's cycle in a few calls.

The torch solvers of :mod:`agents.consensus.geomedian` are batched over problems; on a
small batch (the MAVLink gateway's 18 entities of one cycle, an RL rollout's few hundred
medians) they are bound by the ~5 us cost of each of their ~900 torch calls, not by the
arithmetic. These kernels run the same algorithms problem by problem in compiled loops:

- :func:`geometric_median_np` — the exact geometric median of
  :func:`agents.consensus.geomedian.geometric_median`'s general solver (``_solve``):
  the medoid start and its data-point certificate, the first step off the medoid (the
  local model's secular equation in 2-D, the Vardi-Zhang step otherwise), Newton steps
  with the batched backtracking (``STEPS``, the Vardi-Zhang step as the last resort),
  every candidate judged by the cancellation-free change of F, the stopping rules (a
  step below ``tol`` x scale, observed quadratic convergence), the stuck-beside-a-cluster
  test and the nearest-data-point test every ``TEST_PERIOD``-th iteration and at
  convergence; any d, masks and weights; optional warm start; each problem stops on its
  own. Its constants are geomedian's (``STEPS``, ``QUAD_TOL``, ``DEFAULT_TOL``, ...),
  passed in as arguments so one definition drives both. ``geometric_median`` itself
  dispatches small CPU problems here (see ``geomedian.kernel_dispatch``).
- :func:`state_update_np` — Algorithm 1 line 21 (``resilience.state_update``).
- :class:`ResidualState`, :func:`residual_update_np`, :func:`residual_suspects_np` —
  ``resilience.ResidualScorer.update`` / ``suspects`` / ``score`` for one swarm (the
  Lemma-1 flags, both CUSUMs, the drift sums and the drift test), same float32 CUSUM
  arithmetic.
- :func:`fuse_cycle` — one gateway cycle in one compiled call: per entity the median of
  the finite claims, the residual update and suspects, the state update per receiver,
  the plain-mean baseline.

numba is imported and the kernels compiled on first use (never at ``import agents``),
with ``cache=True``: the first call in a fresh checkout compiles (tens of seconds on this
machine, see docs/consensus.md), later processes load the cache. The cache lives in
``__pycache__`` beside this file, or numba's user-wide cache when that is not writable,
or ``$TMPDIR/swarmguard-numba-<uid>`` when neither is (``NUMBA_CACHE_DIR`` overrides).
:func:`compile_kernels` compiles (or loads) everything up front, e.g. at gateway start.

Arithmetic is float64, single-threaded and free of fast-math, so results are
deterministic. The kernels hold the GIL-free parts (``nogil``) and keep no state
between calls except what the caller passes (:class:`ResidualState`): calls on
different arrays may run in parallel threads; one ``ResidualState`` must not be updated
from two threads at once.
"""

from __future__ import annotations

import math
import os
import tempfile
import threading
from dataclasses import dataclass

import numpy as np

__all__ = [
    "available",
    "compile_kernels",
    "geometric_median_np",
    "state_update_np",
    "ResidualState",
    "residual_update_np",
    "residual_suspects_np",
    "CycleFusion",
    "fuse_cycle",
    "LayoutCycle",
    "layout_fuse",
    "layout_score",
    "layout_cycle",
    "agree_components",
    "telemetry_check",
    "layout_claims",
    "needs_compile",
    "compiled",
    "WARMABLE",
    "GATEWAY_KERNELS",
    "KIND_INTERIOR",
    "KIND_DATAPOINT",
    "KIND_UNCONVERGED",
    "KIND_EMPTY",
]

#: per-problem outcome codes (``return_info=True``): converged off the data points,
KIND_INTERIOR = 0
#: certified to be a data point,
KIND_DATAPOINT = 1
#: hit ``max_iter``,
KIND_UNCONVERGED = 2
#: no valid point (median NaN).
KIND_EMPTY = 3

# ============================================================================ kernel sources
# Plain Python over numpy arrays, compiled by numba on first use (``_compile``). Shapes in
# the comments: m valid points of one problem, d coordinates. Names follow the torch
# functions of geomedian.py they compute (``_test_at`` -> _k_certify, ``_step_blm`` ->
# _k_step, ``_delta_f`` -> _k_delta_f, ``_leave_datapoint`` -> _k_leave_2d).

# indices into the float parameter vector (built by _gm_params from geomedian's constants)
_P_TOL, _P_SLACK, _P_EPS, _P_TINY, _P_QUAD_TOL, _P_COINCIDE, _P_DET2, _P_SPD = 0, 1, 2, 3, 4, 5, 6, 7
_P_LEAVE_DET, _P_LEAVE_LAM0, _P_STUCK_MERGE, _P_STUCK_RTOL, _P_STUCK_ATOL, _P_QUAD_CONTRACT = 8, 9, 10, 11, 12, 13
_P_WMED_REL, _P_LIM, _P_QUAD_LOCAL = 14, 15, 16
_N_PARAMS = 17
# indices into the int parameter vector
_I_MAX_ITER, _I_TEST_PERIOD, _I_LEAVE_ITERS = 0, 1, 2


def _k_dists(D, m, d, out):
    """out[i] = |D[i]| for i < m."""
    for i in range(m):
        s = D[i, 0] * D[i, 0]
        for j in range(1, d):
            s += D[i, j] * D[i, j]
        out[i] = math.sqrt(s)


def _k_certify(Z, w, m, d, k, delta, slack, G):
    """Is data point k (k < 0: the origin) the minimiser? The sub-gradient certificate
    ``|| sum_{x_i != x_k} w_i u_ik || <= sum_{x_i == x_k} w_i`` (points within delta of
    x_k count as x_k). Z (m, d) centred points, w (m,), G (d,) scratch."""
    for j in range(d):
        G[j] = 0.0
    mult = 0.0
    for i in range(m):
        s = 0.0
        for j in range(d):
            t = Z[i, j] - Z[k, j] if k >= 0 else Z[i, j]
            s += t * t
        di = math.sqrt(s)
        if di <= delta:
            mult += w[i]
        else:
            inv = w[i] / di
            for j in range(d):
                t = Z[i, j] - Z[k, j] if k >= 0 else Z[i, j]
                G[j] += inv * t
    g = 0.0
    for j in range(d):
        g += G[j] * G[j]
    return math.sqrt(g) <= mult * (1.0 + slack)


def _k_argmin(v, m):
    """First index of the least v[:m]."""
    k = 0
    for i in range(1, m):
        if v[i] < v[k]:
            k = i
    return k


def _k_sort(v, m):
    """In-place insertion sort of v[:m] (m is small)."""
    for i in range(1, m):
        x = v[i]
        j = i - 1
        while j >= 0 and v[j] > x:
            v[j + 1] = v[j]
            j -= 1
        v[j + 1] = x


def _k_select(a, m, k):
    """Rearrange a[:m] so that a[k] is its k-th smallest value, everything before it <= it and
    everything after it >= it (quickselect, three-way partition about a median-of-three pivot:
    O(m) expected, duplicates cheap); returns a[k]."""
    lo = 0
    hi = m - 1
    while hi > lo:
        mid = (lo + hi) // 2
        x, y, z = a[lo], a[mid], a[hi]
        if x > y:
            x, y = y, x
        if y > z:
            y = z
            if x > y:
                y = x
        piv = y
        lt = lo
        gt = hi
        i = lo
        while i <= gt:
            v = a[i]
            if v < piv:
                a[i] = a[lt]
                a[lt] = v
                lt += 1
                i += 1
            elif v > piv:
                a[i] = a[gt]
                a[gt] = v
                gt -= 1
            else:
                i += 1
        if k < lt:
            hi = lt - 1
        elif k > gt:
            lo = gt + 1
        else:
            break
    return a[k]


def _k_median(v, m, tmp):
    """Median of v[:m], the middle two averaged (``_median_uniform``; by selection, the same
    values a sort would pick)."""
    for i in range(m):
        tmp[i] = v[i]
    k = (m - 1) // 2
    lo = _k_select(tmp, m, k)
    hi = lo
    if m % 2 == 0:
        hi = tmp[k + 1]
        for i in range(k + 2, m):
            if tmp[i] < hi:
                hi = tmp[i]
    return 0.5 * (lo + hi)


def _k_wmedian(v, w, m, rel, tmp, order):
    """Weighted median of v[:m] (``weighted_median_1d``): the two values where the
    cumulative weight crosses half (within ``rel``) averaged."""
    for i in range(m):
        tmp[i] = v[i]
        order[i] = i
    for i in range(1, m):  # insertion argsort (stable)
        x, o = tmp[i], order[i]
        j = i - 1
        while j >= 0 and tmp[j] > x:
            tmp[j + 1] = tmp[j]
            order[j + 1] = order[j]
            j -= 1
        tmp[j + 1] = x
        order[j + 1] = o
    tot = 0.0
    for i in range(m):
        tot += w[order[i]]
    half = 0.5 * tot
    lo_t, hi_t = half * (1.0 - rel), half * (1.0 + rel)
    lo, hi = m - 1, m - 1
    cw = 0.0
    found_lo = False
    for i in range(m):
        cw += w[order[i]]
        if not found_lo and cw >= lo_t:
            lo = i
            found_lo = True
        if cw > hi_t:
            hi = i
            break
    return 0.5 * (tmp[lo] + tmp[hi])


def _k_step(D, dist, w, m, d, delta, prm, p, vz, R, inv, H, L, z):
    """Newton direction (the Vardi-Zhang step where Newton is undefined) into p and the
    Vardi-Zhang step into vz (``_step_blm``); returns (R = minus the smooth gradient in R, S).
    One pass over the points accumulates R, S, eta and the Hessian (each sum in point order)."""
    tiny = prm[_P_TINY]
    any_co = False
    eta = 0.0
    S = 0.0
    for j in range(d):
        R[j] = 0.0
    h00 = 0.0
    h01 = 0.0
    h02 = 0.0
    h11 = 0.0
    h12 = 0.0
    h22 = 0.0
    if d > 3:
        for a in range(d):
            for b in range(a, d):
                H[a, b] = 0.0
    for i in range(m):
        di = dist[i]
        ds = max(di, delta)
        if di <= delta:  # a point at the iterate (no weight in the smooth part)
            any_co = True
            eta += w[i]
            iv = 0.0
        else:
            iv = w[i] / ds
        inv[i] = iv
        S += iv
        for j in range(d):
            R[j] += iv * D[i, j]
        if d == 2:
            # H = sum q (|D|^2 I - D D^T), q = inv / ds^2 (= sum inv (I - u u^T))
            q = iv / (ds * ds)
            t0 = q * D[i, 0]
            t1 = q * D[i, 1]
            h11 += t0 * D[i, 0]
            h01 += t0 * D[i, 1]
            h00 += t1 * D[i, 1]
        elif d == 3:
            # H = S I - sum inv u u^T, u = D / ds
            u0 = D[i, 0] / ds
            u1 = D[i, 1] / ds
            u2 = D[i, 2] / ds
            pr = iv * u0
            h00 -= pr * u0
            h01 -= pr * u1
            h02 -= pr * u2
            pr = iv * u1
            h11 -= pr * u1
            h12 -= pr * u2
            pr = iv * u2
            h22 -= pr * u2
        else:
            for a in range(d):
                pr = iv * (D[i, a] / ds)
                for b in range(a, d):
                    H[a, b] -= pr * (D[i, b] / ds)
    S = max(S, tiny)
    if any_co:
        rn = 0.0
        for j in range(d):
            rn += R[j] * R[j]
        fac = max(1.0 - eta / max(math.sqrt(rn), tiny), 0.0)
        for j in range(d):
            vz[j] = R[j] * (fac / S)
    else:
        for j in range(d):
            vz[j] = R[j] / S
    ok = True
    if d == 2:
        # Cramer's rule
        h01 = -h01
        det = h00 * h11 - h01 * h01
        tr = h00 + h11
        ok = det > (tr * tr) * prm[_P_DET2]
        if any_co:
            ok = ok and eta == 0.0
        if ok:
            p[0] = (h11 * R[0] - h01 * R[1]) / det
            p[1] = (h00 * R[1] - h01 * R[0]) / det
    else:
        # unrolled Cholesky (``_spd_solve_planes``)
        if d == 3:
            H[0, 0] = h00
            H[0, 1] = h01
            H[0, 2] = h02
            H[1, 1] = h11
            H[1, 2] = h12
            H[2, 2] = h22
        for a in range(d):
            H[a, a] += S
        for j in range(d):
            acc = H[j, j]
            for k in range(j):
                acc = acc - L[j, k] * L[j, k]
            ok = ok and acc > prm[_P_SPD] * S
            L[j, j] = math.sqrt(max(acc, tiny))
            for i in range(j + 1, d):
                a_ = H[j, i]
                for k in range(j):
                    a_ = a_ - L[i, k] * L[j, k]
                L[i, j] = a_ / L[j, j]
        for i in range(d):
            a_ = R[i]
            for k in range(i):
                a_ = a_ - L[i, k] * z[k]
            z[i] = a_ / L[i, i]
        for i in range(d - 1, -1, -1):
            a_ = z[i]
            for k in range(i + 1, d):
                a_ = a_ - L[k, i] * p[k]
            p[i] = a_ / L[i, i]
        for j in range(d):
            ok = ok and math.isfinite(p[j])
        if any_co:
            ok = ok and eta == 0.0
    if not ok:
        for j in range(d):
            p[j] = vz[j]
    return S


def _k_delta_f(w, D, dist, m, d, p, Dn, dn, tiny):
    """F(y + p) - F(y) without cancellation (``_delta_f``), D = Z - y; writes D' = D - p
    into Dn and |D'| into dn."""
    p2 = 0.0
    for j in range(d):
        p2 += p[j] * p[j]
    dF = 0.0
    for i in range(m):
        s = 0.0
        num = 0.0
        for j in range(d):
            t = D[i, j] - p[j]
            Dn[i, j] = t
            s += t * t
            num += D[i, j] * p[j]
        dn[i] = math.sqrt(s)
        num = num * 2.0 - p2
        den = max(dist[i] + dn[i], tiny)
        dF += (num * w[i]) / den
    return -dF


def _k_leave_2d(D, dist, w, m, delta, prm, leave_iters, s, vz, R, Dn, dn):
    """First step off a data point that failed the certificate, 2-D (``_leave_datapoint``):
    the minimiser of ``eta |s| - R.s + 1/2 s^T H s`` by Newton on its secular equation,
    the Vardi-Zhang step where the model is degenerate or does not decrease F. -> s (2,)."""
    tiny = prm[_P_TINY]
    eta = 0.0
    S = 0.0
    R[0] = 0.0
    R[1] = 0.0
    a = 0.0
    b = 0.0
    c = 0.0
    for i in range(m):
        ds = max(dist[i], delta)
        if dist[i] <= delta:
            eta += w[i]
            continue
        inv = w[i] / ds
        S += inv
        R[0] += inv * D[i, 0]
        R[1] += inv * D[i, 1]
        q = inv / (ds * ds)
        t0 = q * D[i, 0]
        t1 = q * D[i, 1]
        c += t0 * D[i, 0]
        b += t0 * D[i, 1]
        a += t1 * D[i, 1]
    b = -b
    S = max(S, tiny)
    r = math.sqrt(R[0] * R[0] + R[1] * R[1])
    fac = max(1.0 - eta / max(r, tiny), 0.0)
    vz[0] = R[0] * (fac / S)
    vz[1] = R[1] * (fac / S)
    lam = 0.0 + prm[_P_LEAVE_LAM0] * S
    etac = max(eta, tiny)
    for _ in range(leave_iters):
        ap = a + lam
        cp = c + lam
        det = max(ap * cp - b * b, tiny)
        s0 = (cp * R[0] - b * R[1]) / det
        s1 = (ap * R[1] - b * R[0]) / det
        ns2 = max(s0 * s0 + s1 * s1, tiny)
        ns = math.sqrt(ns2)
        q0 = (cp * s0 - b * s1) / det
        q1 = (ap * s1 - b * s0) / det
        sMs = s0 * q0 + s1 * q1
        psi = 1.0 / ns - lam / etac
        dpsi = sMs / (ns2 * ns) - 1.0 / etac
        lam = max(lam - psi / dpsi, 0.0)
    ap = a + lam
    cp = c + lam
    det = ap * cp - b * b
    ok = det > (S * S) * prm[_P_LEAVE_DET] and eta > 0.0 and r > eta
    if ok:
        s[0] = (cp * R[0] - b * R[1]) / det
        s[1] = (ap * R[1] - b * R[0]) / det
        ok = math.isfinite(s[0]) and math.isfinite(s[1])
    if not ok:
        s[0] = vz[0]
        s[1] = vz[1]
    if not _k_delta_f(w, D, dist, m, D.shape[1], s, Dn, dn, tiny) < 0.0:
        s[0] = vz[0]
        s[1] = vz[1]


def _k_solve_one(xs, w, m, d, init_row, use_init, prm, iprm, steps, out_row, Z, D, Dn, dist, dn, dc, F, tmp, order,
                 inv, c, y, p, vz, R, G, H, L, z, cand):
    """The geometric median of one problem: xs (m, d) valid points, w (m,) > 0 weights.
    Writes out_row (d,); returns (iterations, KIND_*). Mirrors geomedian._solve."""
    tol = prm[_P_TOL]
    slack = prm[_P_SLACK]
    tiny = prm[_P_TINY]
    max_iter = iprm[_I_MAX_ITER]
    period = iprm[_I_TEST_PERIOD]
    if m == 1:
        for j in range(d):
            out_row[j] = xs[0, j]
        return 0, KIND_DATAPOINT
    uniform = True
    wsum = 0.0
    for i in range(m):
        wsum += w[i]
        if w[i] != w[0]:
            uniform = False
    warm = use_init
    if warm:
        for j in range(d):
            warm = warm and math.isfinite(init_row[j])
    if warm:
        # 1. warm start: the centre is the data point nearest to it (O(m), no medoid: the
        # data-point tests at the centre, every TEST_PERIOD-th step and at convergence still
        # certify a median that sits on a data point)
        for i in range(m):
            s = 0.0
            for j in range(d):
                t = xs[i, j] - init_row[j]
                s += t * t
            F[i] = s
    else:
        # 1. cold: the medoid, F at every data point from the distance of each pair once
        for i in range(m):
            F[i] = 0.0
        for i in range(m - 1):
            for k in range(i + 1, m):
                s = 0.0
                for j in range(d):
                    t = xs[k, j] - xs[i, j]
                    s += t * t
                s = math.sqrt(s)
                if uniform:
                    F[k] += s
                    F[i] += s
                else:
                    F[k] += s * w[i]
                    F[i] += s * w[k]
    kc = _k_argmin(F, m)
    cmax = 0.0
    for j in range(d):
        c[j] = xs[kc, j]
        cmax = max(cmax, abs(c[j]))
    for i in range(m):
        for j in range(d):
            Z[i, j] = xs[i, j] - c[j]
    _k_dists(Z, m, d, dc)
    # scale: the (weighted) median distance to the centre (medoid or nearest to the warm start)
    if uniform:
        scale = _k_median(dc, m, tmp)
    else:
        scale = _k_wmedian(dc, w, m, prm[_P_WMED_REL], tmp, order)
    if not scale > 0.0:
        far = 0.0
        for i in range(m):
            far = max(far, dc[i])
        scale = far if far > 0.0 else 1.0
    delta = prm[_P_COINCIDE] * prm[_P_EPS] * (cmax + scale)
    if _k_certify(Z, w, m, d, np.int64(-1), delta, slack, G):
        for j in range(d):
            out_row[j] = c[j]
        return 0, KIND_DATAPOINT
    # 2. the start: warm (init - c), else the first step off the medoid
    if warm:
        for j in range(d):
            y[j] = init_row[j] - c[j]
    elif d == 2:
        _k_leave_2d(Z, dc, w, m, delta, prm, iprm[_I_LEAVE_ITERS], y, vz, R, Dn, dn)
    else:
        _k_step(Z, dc, w, m, d, delta, prm, p, vz, R, inv, H, L, z)
        for j in range(d):
            y[j] = vz[j]
    for i in range(m):
        for j in range(d):
            D[i, j] = Z[i, j] - y[j]
    _k_dists(D, m, d, dist)
    tsc = tol * scale
    prev = 0.0
    prev_full = False
    kind = KIND_UNCONVERGED
    it = 0
    while it < max_iter:
        it += 1
        _k_step(D, dist, w, m, d, delta, prm, p, vz, R, inv, H, L, z)
        dF = _k_delta_f(w, D, dist, m, d, p, Dn, dn, tiny)
        acc = dF < 0.0
        take = acc  # the full step is taken: D' (in Dn, dn) becomes D
        if not acc:
            p2 = 0.0
            for j in range(d):
                p2 += p[j] * p[j]
            if p2 <= tsc * tsc:  # a rejected step below tol is float noise at the optimum
                for j in range(d):
                    p[j] = 0.0
                acc = True
                # D, dist stay (D' = D)
            else:
                # backtracking along the Newton direction, the Vardi-Zhang step as the last resort
                best = 0.0
                kbest = -1
                nk = steps.shape[0]
                for kk in range(nk):
                    for j in range(d):
                        cand[j] = steps[kk] * p[j] if kk < nk - 1 else vz[j]
                    fk = 0.0
                    for i in range(m):
                        s = 0.0
                        num = 0.0
                        for j in range(d):
                            t = D[i, j] - cand[j]
                            s += t * t
                            num += cand[j] * (D[i, j] + t)
                        den = max(dist[i] + math.sqrt(s), tiny)
                        fk += (w[i] * num) / den
                    fk = -fk
                    if kbest < 0 or fk < best:
                        best = fk
                        kbest = kk
                for j in range(d):
                    bs = steps[kbest] * p[j] if kbest < nk - 1 else vz[j]
                    p[j] = bs * (1.0 if best < 0.0 else 0.0)
                for i in range(m):
                    for j in range(d):
                        D[i, j] = D[i, j] - p[j]
                _k_dists(D, m, d, dist)
        if take:
            D, Dn = Dn, D
            dist, dn = dn, dist
        s = 0.0
        for j in range(d):
            y[j] += p[j]
            s += p[j] * p[j]
        step = math.sqrt(s)
        # converged: a step below tol, or observed quadratic convergence (two full Newton
        # steps s1, s2 with L = s2/s1^2) predicting the next step L*s2^2 below QUAD_TOL
        Lr = step / max(prev * prev, tiny)
        quad = acc and prev_full and Lr * step <= prm[_P_QUAD_CONTRACT] and Lr * (step * step) <= prm[_P_QUAD_TOL] * scale
        if quad:  # ... and only inside the quadratic regime of the nearest data point
            dmin = dist[0]
            for i in range(1, m):
                dmin = min(dmin, dist[i])
            quad = step <= prm[_P_QUAD_LOCAL] * dmin
        conv = step <= tsc or quad
        prev = step
        prev_full = acc
        if conv:
            # 3. stuck beside a cluster of near-coincident points? test with them merged
            dmin = dist[0]
            for i in range(1, m):
                dmin = min(dmin, dist[i])
            dl = max(delta, prm[_P_STUCK_MERGE] * dmin)
            eta_c = 0.0
            Sc = 0.0
            for j in range(d):
                R[j] = 0.0
            for i in range(m):
                if dist[i] <= dl:
                    eta_c += w[i]
                else:
                    ic = w[i] / max(dist[i], dl)
                    Sc += ic
                    for j in range(d):
                        R[j] += ic * D[i, j]
            rc = 0.0
            for j in range(d):
                rc += R[j] * R[j]
            rc = math.sqrt(rc)
            if rc > eta_c * (1.0 + prm[_P_STUCK_RTOL]) + prm[_P_STUCK_ATOL] * wsum:
                Sc = max(Sc, tiny)
                f = (1.0 - eta_c / rc) / Sc
                for j in range(d):
                    jump = R[j] * f
                    y[j] += jump
                    for i in range(m):
                        D[i, j] = D[i, j] - jump
                _k_dists(D, m, d, dist)
                conv = False
                prev = 0.0
        # 2. the data point nearest to the iterate: every period-th step and at convergence
        if it % period == period - 1 or conv:
            kn = _k_argmin(dist, m)
            if _k_certify(Z, w, m, d, kn, delta, slack, G):
                for j in range(d):
                    y[j] = Z[kn, j]
                conv = True
                kind = KIND_DATAPOINT
        if conv:
            if kind != KIND_DATAPOINT:
                kind = KIND_INTERIOR
            break
    for j in range(d):
        out_row[j] = c[j] + y[j]
    return it, kind


def _k_new_work(N, d):
    """Scratch buffers for _k_solve_one (one set per call)."""
    return (np.empty((N, d)), np.empty((N, d)), np.empty((N, d)), np.empty(N), np.empty(N), np.empty(N),
            np.empty(N), np.empty(N), np.empty(N, np.int64), np.empty(N), np.empty(d), np.empty(d), np.empty(d),
            np.empty(d), np.empty(d), np.empty(d), np.empty((d, d)), np.empty((d, d)), np.empty(d), np.empty(d))


def _k_rescale(amax, lim):
    """Power-of-two exponent k so that coordinates / 2^k keep squared distances in range (0: none). Callers scale
    with ``ldexp(v, -k)`` (exact, and finite where ``2^-k`` itself is not: subnormal inputs), as geomedian does."""
    if amax > lim or (0.0 < amax < 1.0 / lim):
        return int(math.floor(math.log2(amax)))
    return 0


def _k_geomed_batch(X, W, init, use_init, prm, iprm, steps, out, iters, kinds):
    """All problems: X (P, N, d), W (P, N) weights (0 = unused), init (P, d) (NaN rows: cold),
    -> out (P, d), iters (P,), kinds (P,). Returns the count of unused-weight-free points
    that are NaN/inf (the caller raises; nothing is solved then)."""
    P, N, d = X.shape
    amax = 0.0
    bad = 0
    for q in range(P):
        for i in range(N):
            if W[q, i] > 0.0:
                for j in range(d):
                    v = X[q, i, j]
                    if not math.isfinite(v):
                        bad += 1
                        break
                    amax = max(amax, abs(v))
    if bad:
        return bad
    k = _k_rescale(amax, prm[_P_LIM])
    (Z, D, Dn, dist, dn, dc, F, tmp, order, inv, c, y, p, vz, R, G, H, L, z, cand) = _k_new_work(N, d)
    xs = np.empty((N, d))
    ws = np.empty(N)
    irow = np.empty(d)
    for q in range(P):
        m = np.int64(0)  # not a literal: numba would compile the callees for Literal[int](0) too
        for i in range(N):
            if W[q, i] > 0.0:
                for j in range(d):
                    xs[m, j] = math.ldexp(X[q, i, j], -k) if k != 0 else X[q, i, j]
                ws[m] = W[q, i]
                m += 1
        if m == 0:
            for j in range(d):
                out[q, j] = np.nan
            iters[q] = 0
            kinds[q] = KIND_EMPTY
            continue
        if use_init:
            for j in range(d):
                irow[j] = math.ldexp(init[q, j], -k) if k != 0 else init[q, j]
        it, kind = _k_solve_one(xs, ws, m, d, irow, use_init, prm, iprm, steps, out[q], Z, D, Dn, dist, dn, dc, F,
                                tmp, order, inv, c, y, p, vz, R, G, H, L, z, cand)
        if k != 0:
            for j in range(d):
                out[q, j] = math.ldexp(out[q, j], k)
        iters[q] = it
        kinds[q] = kind
    return 0


def _k_state_update(own, cons, beta, n, out):
    """Algorithm 1 line 21 per (receiver, entity): own (R, E, d), cons (E, d), n (E,) float,
    beta float -> out (R, E, d). (``resilience.state_update``: beta clamped to
    [0, min(N/2, N-1)], w_own = (1 + beta) / max(N, 1).)"""
    R, E, d = own.shape
    for e in range(E):
        ne = n[e]
        hi = min(ne / 2.0, max(ne - 1.0, 0.0))
        b = max(min(beta, hi), 0.0)
        w_own = (1.0 + b) / max(ne, 1.0)
        w_c = 1.0 - w_own
        for r in range(R):
            for j in range(d):
                out[r, e, j] = w_own * own[r, e, j] + w_c * cons[e, j]


def _k_residual_update(reports, median, valid, thr, a, b_, drift, llr, llr_e, flags, checks, rsum, rcnt, steps_,
                       flag):
    """ResidualScorer.update for one swarm: reports (R, E, d), median (E, d), valid (R, E)
    -> flag (R, E); updates llr (R,) f32, llr_e (R, E) f32, flags, checks (R,) i64,
    rsum (R, E, d), rcnt (R, E), steps_ (R,) i64 in place (same float32 CUSUM arithmetic)."""
    R, E, d = reports.shape
    a32 = np.float32(a)
    b32 = np.float32(b_)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    for r in range(R):
        nf = 0
        nc = 0
        for e in range(E):
            v = valid[r, e]
            s = 0.0
            for j in range(d):
                t = reports[r, e, j] - median[e, j]
                s += t * t
            fl = v and math.sqrt(s) > thr
            flag[r, e] = fl
            if v:
                nc += 1
            if fl:
                nf += 1
            fe = one if fl else zero
            ve = one if v else zero
            x = llr_e[r, e] + (a32 * fe + b32 * (ve - fe))
            llr_e[r, e] = x if x > zero else zero
            if drift and v and not fl:
                for j in range(d):
                    rsum[r, e, j] += reports[r, e, j] - median[e, j]
                rcnt[r, e] += 1.0
        x = llr[r] + (a32 * np.float32(nf) + b32 * np.float32(nc - nf))
        llr[r] = x if x > zero else zero
        flags[r] += nf
        checks[r] += nc
        if drift and nc > 0:
            steps_[r] += 1


def _k_residual_suspects(llr, llr_e, rsum, rcnt, steps_, alarm, drift, sigma, zq, min_steps, sus, score, stat,
                         thr_out):
    """ResidualScorer.suspects / score / drift_stat for one swarm -> sus (R,) bool,
    score (R,) f64, stat (R,), thr_out (R,)."""
    R, E, d = rsum.shape
    alarm32 = np.float32(alarm)
    col = np.empty(R)
    tmp = np.empty(R)
    for r in range(R):
        stat[r] = 0.0
    if drift:
        for e in range(E):
            for j in range(d):
                nv = np.int64(0)
                for r in range(R):
                    if rcnt[r, e] > 0.0:
                        col[nv] = rsum[r, e, j] / max(rcnt[r, e], 1.0)
                        nv += 1
                if nv == 0:
                    continue
                centre = _k_median(col, nv, tmp)  # (the middle two averaged, by selection: O(R))
                for r in range(R):
                    cnt = rcnt[r, e]
                    if cnt > 0.0:
                        dv = (rsum[r, e, j] / max(cnt, 1.0) - centre) * (math.sqrt(cnt) / sigma)
                        stat[r] += dv * dv
    for r in range(R):
        m = llr[r]
        for e in range(E):
            if llr_e[r, e] > m:
                m = llr_e[r, e]
        s = llr[r] > alarm32 or m > alarm32
        sc = np.float64(m)
        if drift:
            nh = 0
            for e in range(E):
                if rcnt[r, e] > 0.0:
                    nh += 1
            k = max(float(nh * d), 1.0)
            t = 1.0 - 2.0 / (9.0 * k) + zq * math.sqrt(2.0 / (9.0 * k))
            thr = k * (t * t * t)
            thr_out[r] = thr
            s = s or (stat[r] > thr and steps_[r] >= min_steps)
            sc += max(stat[r] / thr - 1.0, 0.0)
        else:
            thr_out[r] = np.inf
        sus[r] = s
        score[r] = sc


def _k_fuse_cycle(claims, mask, use_mask, init, use_init, prm, iprm, steps, beta, do_su, thr, a, b_, drift, alarm,
                  sigma, zq, min_steps, llr, llr_e, flags, checks, rsum, rcnt, steps_, med, fused, mean, flag, valid, n,
                  sus, score, stat, thr_out, iters, kinds):
    """One gateway cycle (see fuse_cycle). claims (R, E, d), mask (R, E) bool (read if use_mask);
    a, b_, alarm: the CUSUM constants, rounded to float32 here (float64 arguments: numba types
    numpy float32 scalars on its slow path, ~us each call)."""
    R, E, d = claims.shape
    a32 = np.float32(a)
    b32 = np.float32(b_)
    alarm32 = np.float32(alarm)
    # validity and the batch-wide rescale of the median solver
    amax = 0.0
    for r in range(R):
        for e in range(E):
            ok = mask[r, e] if use_mask else True
            if ok:
                for j in range(d):
                    if not math.isfinite(claims[r, e, j]):
                        ok = False
            valid[r, e] = ok
            if ok:
                for j in range(d):
                    amax = max(amax, abs(claims[r, e, j]))
    k = _k_rescale(amax, prm[_P_LIM])
    (Z, D, Dn, dist, dn, dc, F, tmp, order, inv, c, y, p, vz, R_, G, H, L, z, cand) = _k_new_work(R, d)
    xs = np.empty((R, d))
    ws = np.ones(R)
    irow = np.empty(d)
    sm = np.empty(d)
    for e in range(E):
        m = np.int64(0)  # not a literal: numba would compile the callees for Literal[int](0) too
        for j in range(d):
            sm[j] = 0.0
        for r in range(R):
            if valid[r, e]:
                for j in range(d):
                    xs[m, j] = math.ldexp(claims[r, e, j], -k) if k != 0 else claims[r, e, j]
                    sm[j] += claims[r, e, j]
                m += 1
        n[e] = m
        if m == 0:
            for j in range(d):
                med[e, j] = np.nan
                mean[e, j] = np.nan
            iters[e] = 0
            kinds[e] = KIND_EMPTY
            continue
        for j in range(d):
            mean[e, j] = sm[j] / m
        if use_init:
            for j in range(d):
                irow[j] = math.ldexp(init[e, j], -k) if k != 0 else init[e, j]
        it, kind = _k_solve_one(xs, ws, m, d, irow, use_init, prm, iprm, steps, med[e], Z, D, Dn, dist, dn, dc, F,
                                tmp, order, inv, c, y, p, vz, R_, G, H, L, z, cand)
        if k != 0:
            for j in range(d):
                med[e, j] = math.ldexp(med[e, j], k)
        iters[e] = it
        kinds[e] = kind
    # residuals against the median (0 where an entity has no claim: nothing is valid there)
    refc = np.zeros((E, d))
    for e in range(E):
        if n[e] > 0:
            for j in range(d):
                refc[e, j] = med[e, j]
    _k_residual_update(claims, refc, valid, thr, a, b_, drift, llr, llr_e, flags, checks, rsum, rcnt, steps_, flag)
    _k_residual_suspects(llr, llr_e, rsum, rcnt, steps_, alarm, drift, sigma, zq, min_steps, sus, score, stat,
                         thr_out)
    for r in range(R):
        anyv = False
        for e in range(E):
            if valid[r, e]:
                anyv = True
        sus[r] = sus[r] and anyv
    # per receiver: own claim (the median where it has none), state update where the entity has claims
    for e in range(E):
        ne = float(n[e])
        hi = min(ne / 2.0, max(ne - 1.0, 0.0))
        b = max(min(beta, hi), 0.0)
        w_own = (1.0 + b) / max(ne, 1.0)
        w_c = 1.0 - w_own
        for r in range(R):
            for j in range(d):
                own = claims[r, e, j] if valid[r, e] else med[e, j]
                if n[e] == 0 or not do_su:
                    fused[r, e, j] = own if n[e] == 0 else med[e, j]
                else:
                    fused[r, e, j] = w_own * own + w_c * med[e, j]



# ---------------------------------------------------------------- the gateway's cycle on its layout
# bridge.gateway keeps its claims in preallocated layout arrays (rows = vehicles, columns =
# vehicles then landmarks) and its residual state per sysid; these kernels read and write
# them in place through index arrays (no gathers in Python). Indices into the layout fuse
# parameters (``_LF_*``).
_LF_BETA, _LF_THR, _LF_ALARM = 0, 1, 2


def _k_layout_fuse(claims, valid, far, rows, rmask, cols, warm, use_warm, prm, iprm, steps, fprm, do_su, base_on,
                   s_llr, s_llre, sysids, out_claims, out_valid, out_scored, ref, fused, base, nflag, outlier, alarm_o,
                   n, iters, kinds):
    """One gateway cycle's fusion on the layout (bridge.gateway ``_fuse``): reporter r is layout
    row ``rows[r]`` (its report of this tick is in where ``rmask[r]``), entity e layout column
    ``cols[e]``; claims (V, Ef, d), valid / far (V, Ef) bool (far: too-far claims, scored but never
    fused); warm (Ef, d) the previous medians per column (read where ``use_warm``, NaN rows cold;
    updated in place where this cycle has a median). Writes out_claims (R, E, d) (NaN = no valid
    claim), out_valid / out_scored (R, E), ref (E, d) the median of the valid claims (NaN where
    none), fused (R, E, d) (``do_su``: the state update of each receiver's own claim, the median
    where it has none, with the median; else the median; NaN where no median), base (R, E, d) the
    plain mean of the valid claims (if ``base_on``), nflag (R,) its scored claims beyond the residual
    threshold ``fprm[_LF_THR]`` (NaN residuals beyond), outlier (R,) (most of them), alarm_o (R,) (its CUSUM,
    per reporter or per entity over every column of ``s_llr`` / ``s_llre`` at ``sysids[r]``, above
    ``fprm[_LF_ALARM]``), n (E,) valid claims, iters / kinds (E,); clears valid / far of the rows
    that reported."""
    V, Ef, d = claims.shape
    R = rows.shape[0]
    E = cols.shape[0]
    thr = fprm[_LF_THR]
    amax = 0.0
    for r in range(R):
        row = rows[r]
        rm = rmask[r]
        for e in range(E):
            col = cols[e]
            v = rm and valid[row, col]
            out_valid[r, e] = v
            out_scored[r, e] = v or (rm and far[row, col])
            if v:
                for j in range(d):
                    x = claims[row, col, j]
                    out_claims[r, e, j] = x
                    amax = max(amax, abs(x))
            else:
                for j in range(d):
                    out_claims[r, e, j] = np.nan
    k = _k_rescale(amax, prm[_P_LIM])
    (Z, D, Dn, dist, dn, dc, F, tmp, order, inv, c, y, p, vz, R_, G, H, L, z, cand) = _k_new_work(max(R, 1), d)
    xs = np.empty((max(R, 1), d))
    ws = np.ones(max(R, 1))
    irow = np.empty(d)
    sm = np.empty(d)
    for e in range(E):
        m = np.int64(0)  # not a literal (see _k_geomed_batch)
        for j in range(d):
            sm[j] = 0.0
        for r in range(R):
            if out_valid[r, e]:
                for j in range(d):
                    x = out_claims[r, e, j]
                    xs[m, j] = math.ldexp(x, -k) if k != 0 else x
                    sm[j] += x
                m += 1
        n[e] = m
        if m == 0:
            for j in range(d):
                ref[e, j] = np.nan
                sm[j] = np.nan
            iters[e] = 0
            kinds[e] = KIND_EMPTY
        else:
            for j in range(d):
                sm[j] = sm[j] / m
                irow[j] = np.nan
            if use_warm:
                for j in range(d):
                    irow[j] = math.ldexp(warm[cols[e], j], -k) if k != 0 else warm[cols[e], j]
            it, kind = _k_solve_one(xs, ws, m, d, irow, use_warm, prm, iprm, steps, ref[e], Z, D, Dn, dist, dn, dc, F,
                                    tmp, order, inv, c, y, p, vz, R_, G, H, L, z, cand)
            if k != 0:
                for j in range(d):
                    ref[e, j] = math.ldexp(ref[e, j], k)
            iters[e] = it
            kinds[e] = kind
            for j in range(d):
                warm[cols[e], j] = ref[e, j]
        if base_on:
            for r in range(R):
                for j in range(d):
                    base[r, e, j] = sm[j]
    # fused: own claim (the median where it has none); the state update (one implementation:
    # _k_state_update) or the median where the entity has a median
    for r in range(R):
        for e in range(E):
            if out_valid[r, e]:
                for j in range(d):
                    fused[r, e, j] = out_claims[r, e, j]
            else:
                for j in range(d):
                    fused[r, e, j] = ref[e, j]
    if do_su:
        nf = np.empty(E)
        for e in range(E):
            nf[e] = float(n[e])
        own = fused.copy()
        _k_state_update(own, ref, fprm[_LF_BETA], nf, fused)
        for e in range(E):
            if n[e] == 0:
                for r in range(R):
                    for j in range(d):
                        fused[r, e, j] = own[r, e, j]
    else:
        for e in range(E):
            if n[e] > 0:
                for r in range(R):
                    for j in range(d):
                        fused[r, e, j] = ref[e, j]
    # the verdict's residual flags: scored claims (valid and too-far ones) beyond the threshold
    alarm32 = np.float32(fprm[_LF_ALARM])
    for r in range(R):
        row = rows[r]
        ns = 0
        nfl = 0
        for e in range(E):
            if out_scored[r, e]:
                ns += 1
                col = cols[e]
                s = 0.0
                for j in range(d):
                    t = claims[row, col, j] - ref[e, j]
                    s += t * t
                if not math.sqrt(s) <= thr:
                    nfl += 1
        nflag[r] = nfl
        outlier[r] = rmask[r] and ns > 0 and 2 * nfl > ns
        sy = sysids[r]
        mx = np.float32(0.0)
        for q in range(s_llre.shape[1]):
            if s_llre[sy, q] > mx:
                mx = s_llre[sy, q]
        if s_llr[sy] > mx:
            mx = s_llr[sy]
        alarm_o[r] = rmask[r] and mx > alarm32  # (float32, as numpy compares the float32 state)
    # the rows that reported are consumed
    for r in range(R):
        if rmask[r]:
            row = rows[r]
            for q in range(Ef):
                valid[row, q] = False
                far[row, q] = False


def _k_layout_score(claims, rows, cols, scored, ref, n, rmask, sysids, thr, a, b_, drift, alarm, sigma, zq, min_steps,
                    s_llr, s_llre, s_flags, s_checks, s_rsum, s_rcnt, s_steps, flag, sus):
    """The residual (Lemma 1) update of one cycle on the gateway's per-sysid state: the scored
    claims (``scored`` (R, E), read from the layout arrays as in _k_layout_fuse) of entities with a
    median against ``ref`` (E, d); the state rows ``sysids[r]``, columns ``cols[e]`` of s_llr (256,)
    f32, s_llre (256, Ef) f32, s_flags / s_checks / s_steps (256,) i64, s_rsum (256, Ef, d),
    s_rcnt (256, Ef) are gathered, updated by _k_residual_update and written back. -> flag (R, E)
    this cycle's flags, sus (R,) the suspects (_k_residual_suspects over these rows and columns)
    among the rows that reported."""
    R = rows.shape[0]
    E = cols.shape[0]
    d = claims.shape[2]
    rep = np.empty((R, E, d))
    med = np.zeros((E, d))
    v = np.empty((R, E), np.bool_)
    llr = np.empty(R, np.float32)
    llr_e = np.empty((R, E), np.float32)
    flags = np.empty(R, np.int64)
    checks = np.empty(R, np.int64)
    steps_ = np.empty(R, np.int64)
    rsum = np.empty((R, E, d))
    rcnt = np.empty((R, E))
    for e in range(E):
        if n[e] > 0:
            for j in range(d):
                med[e, j] = ref[e, j]
    for r in range(R):
        row = rows[r]
        sy = sysids[r]
        llr[r] = s_llr[sy]
        flags[r] = s_flags[sy]
        checks[r] = s_checks[sy]
        steps_[r] = s_steps[sy]
        for e in range(E):
            col = cols[e]
            v[r, e] = scored[r, e] and n[e] > 0
            llr_e[r, e] = s_llre[sy, col]
            rcnt[r, e] = s_rcnt[sy, col]
            for j in range(d):
                rep[r, e, j] = claims[row, col, j]
                rsum[r, e, j] = s_rsum[sy, col, j]
    _k_residual_update(rep, med, v, thr, a, b_, drift, llr, llr_e, flags, checks, rsum, rcnt, steps_, flag)
    score = np.empty(R)
    stat = np.empty(R)
    thr_out = np.empty(R)
    _k_residual_suspects(llr, llr_e, rsum, rcnt, steps_, alarm, drift, sigma, zq, min_steps, sus, score, stat, thr_out)
    for r in range(R):
        sus[r] = sus[r] and rmask[r]
        sy = sysids[r]
        s_llr[sy] = llr[r]
        s_flags[sy] = flags[r]
        s_checks[sy] = checks[r]
        s_steps[sy] = steps_[r]
        for e in range(E):
            col = cols[e]
            s_llre[sy, col] = llr_e[r, e]
            s_rcnt[sy, col] = rcnt[r, e]
            for j in range(d):
                s_rsum[sy, col, j] = rsum[r, e, j]


def _k_agree_components(X, M, oi, radius, labels):
    """The majority verdict's second-cluster test (bridge.gateway ``_second_cluster``): reporters
    ``oi`` (K,) of X (R, E, d) / M (R, E) agree when more than half of the entities both claim are
    within ``radius`` of each other (decided pair by pair, stopping once the count decides); labels
    (K,) <- the connected components of that graph, numbered in order of their lowest member.
    Returns the number of components."""
    K = oi.shape[0]
    E = X.shape[1]
    d = X.shape[2]
    r2 = radius * radius
    agree = np.zeros((K, K), np.bool_)
    for a in range(K):
        ia = oi[a]
        nb = 0
        for e in range(E):
            if M[ia, e]:
                nb += 1
        agree[a, a] = nb > 0
        for b in range(a + 1, K):
            ib = oi[b]
            both = 0
            for e in range(E):
                if M[ia, e] and M[ib, e]:
                    both += 1
            close = 0
            left = both
            ok = False
            for e in range(E):
                if M[ia, e] and M[ib, e]:
                    left -= 1
                    s = 0.0
                    for j in range(d):
                        t = X[ia, e, j] - X[ib, e, j]
                        s += t * t
                    if math.sqrt(s) <= radius:
                        close += 1
                    if 2 * close > both:
                        ok = True
                        break
                    if 2 * (close + left) <= both:
                        break
            agree[a, b] = ok
            agree[b, a] = ok
    for a in range(K):
        labels[a] = -1
    nl = 0
    stack = np.empty(K, np.int64)
    for a in range(K):
        if labels[a] >= 0:
            continue
        labels[a] = nl
        top = 0
        stack[0] = a
        top = 1
        while top > 0:
            top -= 1
            u = stack[top]
            for b in range(K):
                if agree[u, b] and labels[b] < 0:
                    labels[b] = nl
                    stack[top] = b
                    top += 1
        nl += 1
    return nl

def _k_layout_claims(ids, north, east, down, count, chunk_rep, rep_sys, rep_kind, rep_own, veh_col, lm_col, max_claim2,
                     claims, valid, far, out):
    """A gateway tick's peer-report entries written into its layout (bridge.gateway ``_flush_claims``):
    chunk c (of report ``chunk_rep[c]``: reporter sysid ``rep_sys``, entity kind ``rep_kind`` (0
    vehicles, 1 landmarks), own position ``rep_own`` (n_rep, 3)) holds ``count[c]`` entries of ids
    (nc, L) and float32 offsets north / east / down (nc, L) m. An entry is ok when its squared
    offset (float64) is finite, far when that exceeds ``max_claim2``; its column is
    ``veh_col[id]`` (ids >= 256: none) or ``lm_col[id]``, its row ``veh_col[sysid]``. Returns 1,
    writing nothing, when an ok entry has no column (unknown entity: the caller's general path
    counts it and may add a landmark); else writes claims[row, col] = own + offset, valid = not
    far, far (later entries win), out[0..2] += entries, not-ok entries, far entries, and returns 0."""
    nc = ids.shape[0]
    for c in range(nc):
        kind = rep_kind[chunk_rep[c]]
        for j in range(count[c]):
            x = np.float64(north[c, j])
            y = np.float64(east[c, j])
            z = np.float64(down[c, j])
            d2 = x * x + y * y + z * z
            if not math.isfinite(d2):
                continue
            i = ids[c, j]
            if kind == 0:
                col = veh_col[i] if i < 256 else -1
            else:
                col = lm_col[i]
            if col < 0:
                return 1
    k = 0
    bad = 0
    nfar = 0
    for c in range(nc):
        r = chunk_rep[c]
        kind = rep_kind[r]
        row = veh_col[rep_sys[r]]
        for j in range(count[c]):
            k += 1
            x = np.float64(north[c, j])
            y = np.float64(east[c, j])
            z = np.float64(down[c, j])
            d2 = x * x + y * y + z * z
            if not math.isfinite(d2):
                bad += 1
                continue
            is_far = d2 > max_claim2
            if is_far:
                nfar += 1
            if row < 0:
                continue
            i = ids[c, j]
            col = veh_col[i] if kind == 0 else lm_col[i]
            claims[row, col, 0] = rep_own[r, 0] + x
            claims[row, col, 1] = rep_own[r, 1] + y
            claims[row, col, 2] = rep_own[r, 2] + z
            valid[row, col] = not is_far
            far[row, col] = is_far
    out[0] += k
    out[1] += bad
    out[2] += nfar
    return 0

def _k_telemetry_check(tel_tab, clk, veh_idx, tick_T, now, age, ref, claims, valid, tol, tel, contra, sup):
    """The majority verdict's telemetry test (bridge.gateway ``_telemetry`` / ``_majority``): tel (V, 3) <- each
    vehicle ``veh_idx[j]``'s own position at ``tick_T`` from its telemetry row ``tel_tab[s] = (n, e, d, vn, ve, vd,
    T, arrival)`` and clock offset ``clk[s]`` (NaN where none is fresh within ``age`` s); contra (V,) <- the consensus
    ``ref[j]`` farther than ``tol`` from it; sup (R, V) <- (columns that contradict) reporter r's valid claim about
    vehicle j within ``tol`` of its telemetry. Returns the number of contradicted vehicles."""
    V = veh_idx.shape[0]
    R = claims.shape[0]
    tol2 = tol * tol
    nc = 0
    for j in range(V):
        s = veh_idx[j]
        dt = (tick_T - clk[s]) - tel_tab[s, 6]
        fresh = (now - tel_tab[s, 7] <= age) and (abs(dt) <= age)  # NaN: False
        d2 = 0.0
        for k in range(3):
            if fresh:
                tel[j, k] = tel_tab[s, k] + tel_tab[s, 3 + k] * dt
            else:
                tel[j, k] = np.nan
            t = ref[j, k] - tel[j, k]
            d2 += t * t
        contra[j] = d2 > tol2  # NaN: False
        if contra[j]:
            nc += 1
    for r in range(R):
        for j in range(V):
            ok = False
            if contra[j] and valid[r, j]:
                d2 = 0.0
                for k in range(3):
                    t = claims[r, j, k] - tel[j, k]
                    d2 += t * t
                ok = d2 <= tol2
            sup[r, j] = ok
    return nc


def _k_layout_cycle(claims, valid, far, rows, rmask, cols, warm, use_warm, prm, iprm, steps, fprm, do_su, base_on,
                    s_llr, s_llre, sysids, out_claims, out_valid, out_scored, ref, fused, base, nflag, outlier, alarm_o,
                    n, iters, kinds, check, tel_tab, clk, veh_idx, tick_T, now, age, tol, tel, contra, sup,
                    thr, a, b_, drift, alarm, sigma, zq, min_steps, s_flags, s_checks, s_rsum, s_rcnt, s_steps, flag, sus):
    """One whole gateway cycle in one call (bridge.gateway ``_cycle_kernels``): _k_layout_fuse, then (``check``: the
    majority verdict on) the no-majority test (2 x the reporters of this tick that are outliers or in alarm > those
    reporters, with at least 2) and _k_telemetry_check, then, when the cycle is trusted, _k_layout_score. Returns
    0: scored (trusted; no telemetry contradicted; ``check`` off: always); 1: no trustworthy majority (not scored;
    tel / contra / sup not written); 2: some vehicle's own telemetry is contradicted (tel / contra / sup written, not
    scored: the caller decides the verdict and scores if it stands)."""
    _k_layout_fuse(claims, valid, far, rows, rmask, cols, warm, use_warm, prm, iprm, steps, fprm, do_su, base_on,
                   s_llr, s_llre, sysids, out_claims, out_valid, out_scored, ref, fused, base, nflag, outlier, alarm_o,
                   n, iters, kinds)
    if check:
        n_rep = 0
        n_would = 0
        for r in range(rows.shape[0]):
            if rmask[r]:
                n_rep += 1
            if outlier[r] or alarm_o[r]:
                n_would += 1
        if n_rep >= 2 and 2 * n_would > n_rep:
            return 1
        if _k_telemetry_check(tel_tab, clk, veh_idx, tick_T, now, age, ref, out_claims, out_valid, tol, tel, contra,
                              sup) > 0:
            return 2
    _k_layout_score(claims, rows, cols, out_scored, ref, n, rmask, sysids, thr, a, b_, drift, alarm, sigma, zq, min_steps,
                    s_llr, s_llre, s_flags, s_checks, s_rsum, s_rcnt, s_steps, flag, sus)
    return 0


_SOURCES = (
    "_k_dists", "_k_certify", "_k_argmin", "_k_sort", "_k_select", "_k_median", "_k_wmedian", "_k_step", "_k_delta_f",
    "_k_leave_2d", "_k_solve_one", "_k_new_work", "_k_rescale", "_k_geomed_batch", "_k_state_update",
    "_k_residual_update", "_k_residual_suspects", "_k_fuse_cycle", "_k_layout_fuse", "_k_layout_score",
    "_k_agree_components", "_k_layout_claims", "_k_telemetry_check", "_k_layout_cycle",
)
#: the kernels called from Python (the rest are helpers called only from compiled code)
_ENTRY_POINTS = ("_k_geomed_batch", "_k_state_update", "_k_residual_update", "_k_residual_suspects", "_k_fuse_cycle",
                 "_k_layout_fuse", "_k_layout_score", "_k_agree_components", "_k_layout_claims", "_k_telemetry_check",
                 "_k_layout_cycle")
#: the plain Python sources (slow, but the same code: tests may run them uncompiled)
PY_SOURCES = {name: globals()[name] for name in _SOURCES}

# ============================================================================ lazy compilation

_LOCK = threading.RLock()
_COMPILED = False
_AVAILABLE: bool | None = None


def available() -> bool:
    """True when numba can be imported (the kernels can run)."""
    global _AVAILABLE
    if _AVAILABLE is None:
        import importlib.util

        _AVAILABLE = importlib.util.find_spec("numba") is not None
    return _AVAILABLE


def _writable(path: str) -> bool:
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return False
    return os.access(path, os.W_OK | os.X_OK)


def _cache_dir_fallback() -> None:
    """Point numba's cache somewhere writable when neither its in-tree ``__pycache__`` nor
    its user-wide cache is (``NUMBA_CACHE_DIR`` set by the user wins)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__")
    if _writable(here):
        return
    user = os.path.join(os.path.expanduser("~"), ".cache", "numba")
    if _writable(user):
        return
    os.environ["NUMBA_CACHE_DIR"] = os.path.join(tempfile.gettempdir(), f"swarmguard-numba-{os.getuid()}")


def _compile() -> None:
    """Replace the kernel sources in this module by numba dispatchers (once, thread-safe).
    numba compiles each on its first call (or loads it from the cache)."""
    global _COMPILED
    if _COMPILED:
        return
    with _LOCK:
        if _COMPILED:
            return
        if not available():
            raise RuntimeError("agents.consensus.kernels needs numba (pip install numba); it is not installed")
        _cache_dir_fallback()
        import numba

        if os.environ.get("NUMBA_CACHE_DIR") and not numba.config.CACHE_DIR:
            numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
        g = globals()
        for name in _SOURCES:
            # internal helpers are only called from compiled code: no Python wrapper (faster compile)
            internal = name not in _ENTRY_POINTS
            g[name] = numba.njit(cache=True, nogil=True, error_model="numpy", no_cpython_wrapper=internal)(PY_SOURCES[name])
        _COMPILED = True


#: what :func:`compile_kernels` can warm up, by public name -> its compiled entry point
WARMABLE = {"geometric_median_np": "_k_geomed_batch", "fuse_cycle": "_k_fuse_cycle", "state_update_np": "_k_state_update",
            "residual_suspects_np": "_k_residual_suspects", "layout_fuse": "_k_layout_fuse",
            "layout_score": "_k_layout_score", "agree_components": "_k_agree_components",
            "layout_claims": "_k_layout_claims", "telemetry_check": "_k_telemetry_check", "layout_cycle": "_k_layout_cycle"}
#: the kernels :class:`bridge.gateway.Gateway` calls (all it compiles at start-up)
GATEWAY_KERNELS = ("layout_cycle", "layout_fuse", "layout_score", "agree_components", "layout_claims", "telemetry_check")


def _names(only) -> tuple[str, ...]:
    names = tuple(WARMABLE) if only is None else tuple(only)
    bad = [n for n in names if n not in WARMABLE]
    if bad:
        raise ValueError(f"compile_kernels: unknown kernel(s) {bad}; known: {sorted(WARMABLE)}")
    return names


def needs_compile(only=None) -> bool:
    """Best guess (before :func:`compile_kernels`) whether the kernels ``only`` (names of :data:`WARMABLE`; None =
    all) must be compiled (slow: a fresh checkout or a changed kernels.py) rather than loaded from numba's cache:
    True unless each one's entry point has a cache index at least as new as this file."""
    import glob

    if not available():
        return False
    src = os.path.abspath(__file__)
    try:
        mtime = os.path.getmtime(src)
    except OSError:
        return True
    _cache_dir_fallback()
    dirs = [os.path.join(os.path.dirname(src), "__pycache__")]
    if os.environ.get("NUMBA_CACHE_DIR"):
        dirs.append(os.environ["NUMBA_CACHE_DIR"])
    dirs.append(os.path.join(os.path.expanduser("~"), ".cache", "numba"))
    stem = os.path.splitext(os.path.basename(src))[0]
    for name in (WARMABLE[n] for n in _names(only)):
        found = False
        for d in dirs:
            for f in glob.glob(os.path.join(d, "**", f"{stem}.{name}-*.nbi"), recursive=True):
                try:
                    if os.path.getmtime(f) >= mtime:
                        found = True
                        break
                except OSError:
                    pass
            if found:
                break
        if not found:
            return True
    return False


_WARMED: set[str] = set()


def compiled(only=None) -> bool:
    """True once :func:`compile_kernels` has warmed the kernels ``only`` (None = all) in this process."""
    return all(n in _WARMED for n in _names(only))


def _warm(name: str) -> None:
    """One call of kernel ``name`` on tiny inputs of the dtypes and layouts its callers pass (C-contiguous float64,
    bool masks, int64 indices): numba compiles (or loads) that one specialisation."""
    pts = np.zeros((2, 3, 3))
    pts[:, 1] = 1.0
    V, Ef = 3, 4
    cl = np.zeros((V, Ef, 3))
    cl[1] = 1.0
    rows = np.arange(V, dtype=np.int64)
    sy = np.arange(1, V + 1, dtype=np.int64)
    if name == "geometric_median_np":
        for dd in (2, 3):
            geometric_median_np(pts[..., :dd].copy(), np.ones((2, 3), bool), init=np.zeros((2, dd)))
    elif name == "fuse_cycle":
        fuse_cycle(pts.transpose(1, 0, 2).copy(), state=ResidualState.zeros(3, 2, 3))
    elif name == "state_update_np":
        state_update_np(pts.transpose(1, 0, 2).copy(), pts[0, :2], 1.0, np.ones(2))
    elif name == "residual_suspects_np":
        residual_suspects_np(ResidualState.zeros(3, 2, 3), _default_cfg())
    elif name in ("layout_fuse", "layout_score"):  # the gateway's layout kernels, on the dtypes it passes
        va = np.ones((V, Ef), np.bool_)
        cols = np.arange(Ef, dtype=np.int64)
        llr, llre = np.zeros(256, np.float32), np.zeros((256, Ef), np.float32)
        lc = layout_fuse(cl, va, np.zeros((V, Ef), np.bool_), rows, np.ones(V, np.bool_), cols, np.full((Ef, 3), np.nan),
                         use_warm=True, beta=1.0, state_update=True, baseline=True, threshold=1.0, alarm=6.9, llr=llr,
                         llr_entity=llre, sysids=sy)
        if name == "layout_score":
            layout_score(cl, rows, cols, lc.scored, lc.median, lc.n, np.ones(V, np.bool_), sy, llr=llr, llr_entity=llre,
                         flags=np.zeros(256, np.int64), checks=np.zeros(256, np.int64), rsum=np.zeros((256, Ef, 3)),
                         rcnt=np.zeros((256, Ef)), steps=np.zeros(256, np.int64), cfg=_default_cfg())
    elif name == "agree_components":
        agree_components(cl, np.ones((V, Ef), np.bool_), rows, 1.0)
    elif name == "layout_cycle":
        Vx = np.ones((V, Ef), np.bool_)
        cols = np.arange(Ef, dtype=np.int64)
        layout_cycle(cl, Vx, np.zeros((V, Ef), np.bool_), rows, np.ones(V, np.bool_), cols, np.full((Ef, 3), np.nan),
                     use_warm=True, beta=1.0, state_update=True, baseline=True, threshold=1.0, alarm=6.9,
                     llr=np.zeros(256, np.float32), llr_entity=np.zeros((256, Ef), np.float32), sysids=sy, check=True,
                     tel_tab=np.zeros((256, 8)), clk=np.zeros(256), veh_idx=sy, tick_T=0.0, now=0.0, age=1.0, tol=1.0,
                     flags=np.zeros(256, np.int64), checks=np.zeros(256, np.int64), rsum=np.zeros((256, Ef, 3)),
                     rcnt=np.zeros((256, Ef)), steps=np.zeros(256, np.int64), cfg=_default_cfg())
    elif name == "telemetry_check":
        telemetry_check(np.zeros((256, 8)), np.zeros(256), rows, 0.0, 0.0, 1.0, np.zeros((Ef, 3)), cl, np.ones((V, Ef), np.bool_),
                        1.0)
    elif name == "layout_claims":  # on the field views of the gateway's structured payload array (strided)
        wire = np.dtype([("t", "<u4"), ("north_m", "<f4", (16,)), ("east_m", "<f4", (16,)), ("down_m", "<f4", (16,)),
                         ("ids", "<u2", (16,)), ("k", "u1"), ("c", "u1"), ("n", "u1"), ("count", "u1")])
        a = np.zeros(2, dtype=wire)
        a["count"] = 1
        vc, lc = np.full(256, -1, np.int64), np.full(65536, -1, np.int64)
        vc[:3], lc[:1] = np.arange(3), 3
        layout_claims(a["ids"], a["north_m"], a["east_m"], a["down_m"], a["count"], np.zeros(2, np.int64), sy[:1].copy(),
                      np.zeros(1, np.int64), np.zeros((1, 3)), vc, lc, 1e12, cl, np.ones((V, Ef), np.bool_),
                      np.zeros((V, Ef), np.bool_), np.zeros(3, np.int64))


def compile_kernels(only=None) -> float:
    """Compile (or load from the cache) the kernels ``only`` (names of :data:`WARMABLE`, e.g.
    :data:`GATEWAY_KERNELS`; None = every one) for the signatures the API uses, now; returns the seconds it took
    (0 when this process already did). Call it at start-up so the first real call is fast. Each kernel is compiled
    on its own (numba compiles per function): what is not named is compiled on its first call, if ever."""
    import time

    names = [n for n in _names(only) if n not in _WARMED]
    if not names:
        return 0.0
    t = time.perf_counter()
    with _LOCK:
        for n in names:
            if n not in _WARMED:
                _warm(n)
                _WARMED.add(n)
    return time.perf_counter() - t


# ============================================================================ numpy API


def _gm_params(dtype, tol, max_iter):
    """The parameter vectors of the median kernel from geomedian's constants for ``dtype``
    (float32 inputs are solved with float32's tol/slack/eps, in float64 arithmetic)."""
    import torch

    from . import geomedian as gm

    tdt = torch.float32 if dtype == np.float32 else torch.float64
    fi = np.finfo(np.float32 if dtype == np.float32 else np.float64)
    prm = np.empty(_N_PARAMS)
    prm[_P_TOL] = gm.DEFAULT_TOL[tdt] if tol is None else float(tol)
    prm[_P_SLACK] = gm.CERT_SLACK[tdt]
    prm[_P_EPS] = float(fi.eps)
    prm[_P_TINY] = float(fi.tiny)
    prm[_P_QUAD_TOL] = gm.QUAD_TOL
    prm[_P_COINCIDE] = gm.COINCIDE_ULPS
    prm[_P_DET2] = gm.NEWTON2_DET_RTOL
    prm[_P_SPD] = gm.SPD_PIVOT_RTOL
    prm[_P_LEAVE_DET] = gm.LEAVE_DET_RTOL
    prm[_P_LEAVE_LAM0] = gm.LEAVE_LAM0
    prm[_P_STUCK_MERGE] = gm.STUCK_MERGE
    prm[_P_STUCK_RTOL] = gm.STUCK_RTOL
    prm[_P_STUCK_ATOL] = gm.STUCK_ATOL
    prm[_P_QUAD_CONTRACT] = gm.QUAD_CONTRACT
    prm[_P_WMED_REL] = gm.WMEDIAN_REL[tdt]
    prm[_P_LIM] = gm.RESCALE_LIMIT[tdt]
    prm[_P_QUAD_LOCAL] = gm.QUAD_LOCAL_STEP
    iprm = np.array([int(max_iter), gm.TEST_PERIOD, gm.LEAVE_NEWTON_ITERS], dtype=np.int64)
    steps = np.array(list(gm.STEPS[1:]) + [0.0])  # the last candidate is the Vardi-Zhang step
    return prm, iprm, steps


_PARAM_CACHE: dict = {}


def _params(dtype, tol, max_iter):
    key = (np.dtype(dtype).type, tol, max_iter)
    got = _PARAM_CACHE.get(key)
    if got is None:
        got = _PARAM_CACHE[key] = _gm_params(np.dtype(dtype).type, tol, max_iter)
    return got


def _check_tol_iter(tol, max_iter, where: str) -> None:
    if tol is not None and (isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 < tol < 1)):
        raise ValueError(f"{where}: tol must be a number in (0, 1) or None, got {tol!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"{where}: max_iter must be an int >= 1, got {max_iter!r}")


def _float_array(x, name: str, where: str) -> np.ndarray:
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{where}: {name} must be a numpy array, got {type(x).__name__}")
    if x.dtype.kind in "iub":
        x = x.astype(np.float64)
    elif x.dtype not in (np.float32, np.float64):
        raise ValueError(f"{where}: {name} must be float64 (or float32), got {x.dtype}")
    return x


def _solve_arrays(X: np.ndarray, W: np.ndarray, init: np.ndarray | None, dtype, tol, max_iter):
    """X (P, N, d) float64 C-contiguous, W (P, N) float64 >= 0 (0 = unused), init (P, d)
    float64 or None -> (out (P, d) float64, iters (P,) int32, kinds (P,) int8). Raises
    ValueError when a used point is NaN/inf."""
    _compile()
    prm, iprm, steps = _params(dtype, tol, max_iter)
    P, N, d = X.shape
    out = np.empty((P, d))
    iters = np.empty(P, np.int32)
    kinds = np.empty(P, np.int8)
    use_init = init is not None
    ini = init if use_init else np.empty((0, d))
    bad = _k_geomed_batch(X, W, ini, use_init, prm, iprm, steps, out, iters, kinds)
    if bad:
        raise ValueError(
            f"geometric_median: {bad} unmasked points are NaN/inf; mask them out "
            "(the defenses in agents.consensus.defenses drop and count such reports)"
        )
    return out, iters, kinds


def geometric_median_np(points, valid=None, init=None, *, weights=None, tol=None, max_iter: int = 200,
                        return_info: bool = False):
    """Exact geometric medians of many small problems, compiled (same algorithm and numbers
    as :func:`agents.consensus.geometric_median`).

    Args:
        points: ``(P, N, d)`` float64 (float32 is solved with float32's tolerances and
            returned as float32; integers become float64), any units (m in the gateway).
        valid: ``(P, N)`` bool, True = use that point (default: all). Points not valid may
            hold anything (NaN included); a *valid* NaN/inf point raises ``ValueError``.
        init: ``(P, d)`` warm start (e.g. the previous cycle's medians) or None; rows with
            NaN/inf start cold. Warm and cold starts converge to the same median.
        weights: ``(P, N)`` non-negative weights (default equal); weight 0 = not valid.
        tol: relative step tolerance (default 1e-10 float64, 1e-6 float32).
        max_iter: iteration cap per problem (each problem stops on its own).
        return_info: also return ``(iterations (P,) int32, kinds (P,) int8)``, kinds one
            of ``KIND_INTERIOR``, ``KIND_DATAPOINT``, ``KIND_UNCONVERGED``, ``KIND_EMPTY``.

    Returns ``(P, d)`` medians; problems with no valid point give NaN (``KIND_EMPTY``).
    """
    where = "geometric_median_np"
    _check_tol_iter(tol, max_iter, where)
    X = _float_array(points, "points", where)
    if X.ndim != 3 or X.shape[1] < 1 or X.shape[2] < 1:
        raise ValueError(f"{where}: points must have shape (P, N, d) with N, d >= 1, got {X.shape}")
    dtype = X.dtype.type
    P, N, d = X.shape
    X = np.ascontiguousarray(X, dtype=np.float64)
    W = np.ones((P, N))
    if weights is not None:
        w = _float_array(np.asarray(weights), "weights", where)
        if w.shape != (P, N):
            raise ValueError(f"{where}: weights must have shape {(P, N)}, got {w.shape}")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValueError(f"{where}: weights must be finite and >= 0")
        W = np.ascontiguousarray(w, dtype=np.float64)
    if valid is not None:
        v = np.asarray(valid)
        if v.dtype != np.bool_:
            raise ValueError(f"{where}: valid must be a bool array (True = use that point), got {v.dtype}")
        if v.shape != (P, N):
            raise ValueError(f"{where}: valid must have shape {(P, N)}, got {v.shape}")
        W = np.where(v, W, 0.0)
    ini = None
    if init is not None:
        ini = _float_array(np.asarray(init), "init", where)
        if ini.shape != (P, d):
            raise ValueError(f"{where}: init must have shape {(P, d)}, got {ini.shape}")
        ini = np.ascontiguousarray(ini, dtype=np.float64)
    out, iters, kinds = _solve_arrays(X, W, ini, dtype, tol, max_iter)
    if dtype == np.float32:
        out = out.astype(np.float32)
    return (out, iters, kinds) if return_info else out


def state_update_np(own, consensus, beta: float, n) -> np.ndarray:
    """Algorithm 1 line 21, compiled: ``(1+beta)/N * own + (N-beta-1)/N * consensus``.

    own ``(R, E, d)`` float64 (each receiver's own claim), consensus ``(E, d)`` float64,
    beta a float >= 0 (clamped to ``[0, min(N/2, N-1)]`` per entity), n ``(E,)`` the
    number of claims N per entity (0 allowed: weight 1 on own). -> ``(R, E, d)`` float64.
    Equal to ``resilience.state_update(own[None], consensus[None, None], beta, n[None, None, :, None])[0]``.
    """
    where = "state_update_np"
    own = np.ascontiguousarray(_float_array(own, "own", where), dtype=np.float64)
    cons = np.ascontiguousarray(_float_array(consensus, "consensus", where), dtype=np.float64)
    if own.ndim != 3:
        raise ValueError(f"{where}: own must be (R, E, d), got {own.shape}")
    R, E, d = own.shape
    if cons.shape != (E, d):
        raise ValueError(f"{where}: consensus must be (E, d)={(E, d)}, got {cons.shape}")
    nn = np.ascontiguousarray(np.broadcast_to(np.asarray(n, dtype=np.float64), (E,)))
    b = float(beta)
    if not math.isfinite(b) or b < 0:
        raise ValueError(f"{where}: beta must be finite and >= 0, got {beta!r}")
    _compile()
    out = np.empty((R, E, d))
    _k_state_update(own, cons, b, nn, out)
    return out


@dataclass
class ResidualState:
    """One swarm's :class:`~agents.consensus.resilience.ResidualScorer` state (numpy; the
    scorer's tensors without the batch dim). Updated in place by :func:`residual_update_np`
    and :func:`fuse_cycle`; not thread-safe (one updater at a time)."""

    llr: np.ndarray
    """(R,) float32 per-reporter Lemma-1 CUSUM (nats)."""
    llr_entity: np.ndarray
    """(R, E) float32 per-(reporter, entity) CUSUM."""
    flags: np.ndarray
    """(R,) int64 cumulative flagged (reporter, entity) pairs."""
    checks: np.ndarray
    """(R,) int64 cumulative tested pairs."""
    rsum: np.ndarray
    """(R, E, d) float64 sum of unflagged residual vectors (drift test)."""
    rcnt: np.ndarray
    """(R, E) float64 count of unflagged residuals."""
    steps: np.ndarray
    """(R,) int64 cycles with at least one valid report."""

    @classmethod
    def zeros(cls, R: int, E: int, d: int = 3) -> "ResidualState":
        return cls(np.zeros(R, np.float32), np.zeros((R, E), np.float32), np.zeros(R, np.int64),
                   np.zeros(R, np.int64), np.zeros((R, E, d)), np.zeros((R, E)), np.zeros(R, np.int64))

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.rsum.shape

    def reset(self) -> None:
        for a in (self.llr, self.llr_entity, self.flags, self.checks, self.rsum, self.rcnt, self.steps):
            a[...] = 0

    def __setattr__(self, name, value) -> None:
        object.__setattr__(self, "_checked", None)  # a field changed: check again
        object.__setattr__(self, name, value)

    def _check(self, R: int, E: int, d: int, where: str) -> None:
        if self.__dict__.get("_checked") == (R, E, d):
            return
        want = {"llr": ((R,), np.float32), "llr_entity": ((R, E), np.float32), "flags": ((R,), np.int64),
                "checks": ((R,), np.int64), "rsum": ((R, E, d), np.float64), "rcnt": ((R, E), np.float64),
                "steps": ((R,), np.int64)}
        for name, (shape, dt) in want.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != dt or not a.flags.c_contiguous:
                raise ValueError(f"{where}: state.{name} must be a C-contiguous {np.dtype(dt).name} array of shape "
                                 f"{shape} (ResidualState.zeros(R={R}, E={E}, d={d})), got "
                                 f"{getattr(a, 'dtype', type(a))} {getattr(a, 'shape', '')}")
        object.__setattr__(self, "_checked", (R, E, d))


def _default_cfg():
    from .resilience import ResidualConfig

    return ResidualConfig()


def _residual_consts(cfg, d: int):
    """Constants of ResidualScorer for ``cfg`` (its own definitions)."""
    from .resilience import ResidualConfig, ResidualScorer

    last = _RES_LAST
    if last[0] is cfg and last[1] == d:  # the same config object as the last call (a gateway, every cycle)
        return last[2]
    if not isinstance(cfg, ResidualConfig):
        raise ValueError(f"cfg must be a ResidualConfig, got {type(cfg).__name__}")
    key = (cfg, d)
    got = _RES_CACHE.get(key)
    if got is None:
        sc = ResidualScorer(cfg)
        # a, b, alarm: float64 here, rounded to float32 inside the kernels (the scorer's float32 CUSUM)
        got = _RES_CACHE[key] = (
            float(cfg.threshold(d)), float(sc._a), float(sc._b), bool(cfg.drift), float(cfg.alarm),
            float(max(cfg.sensor_noise, cfg.r_min)), float(sc._zq), int(cfg.drift_min_steps),
        )
    _RES_LAST[:] = [cfg, d, got]
    return got


_RES_CACHE: dict = {}
_RES_LAST: list = [None, None, None]
_NO_MASK = np.ones((0, 0), np.bool_)


def residual_update_np(state: ResidualState, reports, median, valid, cfg=None) -> np.ndarray:
    """``ResidualScorer.update`` for one swarm, compiled: reports ``(R, E, d)`` float64,
    median ``(E, d)`` float64 (the consensus the residuals are measured against), valid
    ``(R, E)`` bool (which reports take part; invalid entries may hold NaN), cfg a
    ``ResidualConfig`` (default ``ResidualConfig()``). Updates ``state`` in place and
    returns this step's flags ``(R, E)`` bool. A valid report or a median of an entity with
    a valid report that is NaN/inf raises ``ValueError``."""
    where = "residual_update_np"
    cfg = cfg if cfg is not None else _default_cfg()
    rep = np.ascontiguousarray(_float_array(reports, "reports", where), dtype=np.float64)
    if rep.ndim != 3:
        raise ValueError(f"{where}: reports must be (R, E, d), got {rep.shape}")
    R, E, d = rep.shape
    med = np.ascontiguousarray(_float_array(median, "median", where), dtype=np.float64)
    if med.shape != (E, d):
        raise ValueError(f"{where}: median must be (E, d)={(E, d)}, got {med.shape}")
    v = np.asarray(valid)
    if v.dtype != np.bool_ or v.shape != (R, E):
        raise ValueError(f"{where}: valid must be a bool (R, E)={(R, E)} array, got {v.dtype} {v.shape}")
    v = np.ascontiguousarray(v)
    if not (np.isfinite(rep).all(-1) | ~v).all() or not (np.isfinite(med).all(-1) | ~v.any(0)).all():
        raise ValueError(f"{where}: a valid report (or the median of an entity with one) is NaN/inf")
    state._check(R, E, d, where)
    thr, a, b_, drift, _, _, _, _ = _residual_consts(cfg, d)
    _compile()
    flag = np.empty((R, E), np.bool_)
    _k_residual_update(rep, med, v, thr, a, b_, drift, state.llr, state.llr_entity, state.flags, state.checks,
                       state.rsum, state.rcnt, state.steps, flag)
    return flag


def residual_suspects_np(state: ResidualState, cfg=None) -> tuple[np.ndarray, np.ndarray]:
    """``ResidualScorer.suspects()`` and ``score()`` for one swarm, compiled:
    -> ``(suspects (R,) bool, score (R,) float64)`` (CUSUM alarms or the drift test)."""
    cfg = cfg if cfg is not None else _default_cfg()
    R, E, d = state.shape
    state._check(R, E, d, "residual_suspects_np")
    _, _, _, drift, alarm, sigma, zq, min_steps = _residual_consts(cfg, d)
    _compile()
    sus = np.empty(R, np.bool_)
    score = np.empty(R)
    stat = np.empty(R)
    thr = np.empty(R)
    _k_residual_suspects(state.llr, state.llr_entity, state.rsum, state.rcnt, state.steps, alarm, drift, sigma, zq,
                         min_steps, sus, score, stat, thr)
    return sus, score


@dataclass(frozen=True)
class CycleFusion:
    """What :func:`fuse_cycle` returns (numpy arrays; units those of the claims, e.g. m)."""

    median: np.ndarray
    """(E, d) float64 geometric median of each entity's valid claims; NaN where none."""
    fused: np.ndarray
    """(R, E, d) float64 each receiver's fused estimate: the state update of its own claim
    (the median where it has none) and the median (``state_update=False``: the median);
    NaN where the entity has no valid claim."""
    mean: np.ndarray
    """(E, d) float64 plain mean of the valid claims (the no-defense baseline); NaN where none."""
    flags: np.ndarray
    """(R, E) bool this cycle's Lemma-1 flags (residual above the threshold)."""
    suspects: np.ndarray
    """(R,) bool reporters with an alarm (either CUSUM or the drift test) that reported this cycle."""
    scores: np.ndarray
    """(R,) float64 ``ResidualScorer.score()``: CUSUM nats + drift excess."""
    valid: np.ndarray
    """(R, E) bool the claims used (finite and not masked)."""
    n: np.ndarray
    """(E,) int64 valid claims per entity (the state update's N)."""
    iterations: np.ndarray
    """(E,) int32 solver iterations per entity (0: the medoid was certified)."""
    kinds: np.ndarray
    """(E,) int8 KIND_* per entity."""


def fuse_cycle(claims, valid=None, *, state: ResidualState, cfg=None, beta: float = 0.0, state_update: bool = True,
               init=None, tol=None, max_iter: int = 200) -> CycleFusion:
    """One gateway cycle in one compiled call (the gateway's ``_fuse_arrays`` for the
    ``geomed`` / ``geomed_su`` defenses with a fixed beta).

    Args:
        claims: ``(R, E, d)`` float64: reporter r's absolute claim of entity e (m, swarm
            frame); NaN/inf = no claim (dropped, like the defenses do).
        valid: optional ``(R, E)`` bool, False masks a claim out as well (e.g. stale).
        state: the swarm's :class:`ResidualState` (``ResidualState.zeros(R, E, d)``),
            updated in place (flags, CUSUMs, drift sums).
        cfg: ``ResidualConfig`` of the residual scorer (default ``ResidualConfig()``).
        beta: the state update's beta (>= 0; clamped per entity to ``[0, min(N/2, N-1)]``).
        state_update: False = every receiver gets the median (the ``geomed`` defense).
        init: ``(E, d)`` warm start, e.g. the previous cycle's ``median`` (NaN rows: cold).
        tol, max_iter: as :func:`geometric_median_np`.

    Returns a :class:`CycleFusion`. Entities with no valid claim give NaN medians, means and
    fused estimates and take no part in the residual test; nothing raises on NaN claims.
    """
    where = "fuse_cycle"
    _check_tol_iter(tol, max_iter, where)
    cfg = cfg if cfg is not None else _default_cfg()
    X = np.ascontiguousarray(_float_array(claims, "claims", where), dtype=np.float64)
    if X.ndim != 3 or X.shape[2] < 1:
        raise ValueError(f"{where}: claims must be (R, E, d), got {X.shape}")
    R, E, d = X.shape
    if valid is None:
        mask = _NO_MASK
    else:
        mask = np.asarray(valid)
        if mask.dtype != np.bool_ or mask.shape != (R, E):
            raise ValueError(f"{where}: valid must be a bool (R, E)={(R, E)} array, got {mask.dtype} {mask.shape}")
        mask = np.ascontiguousarray(mask)
    if not isinstance(state, ResidualState):
        raise ValueError(f"{where}: state must be a ResidualState, got {type(state).__name__}")
    state._check(R, E, d, where)
    b = float(beta)
    if not math.isfinite(b) or b < 0:
        raise ValueError(f"{where}: beta must be finite and >= 0, got {beta!r}")
    use_init = init is not None
    if use_init:
        ini = np.ascontiguousarray(_float_array(np.asarray(init), "init", where), dtype=np.float64)
        if ini.shape != (E, d):
            raise ValueError(f"{where}: init must have shape {(E, d)}, got {ini.shape}")
    else:
        ini = np.empty((0, d))
    prm, iprm, steps = _params(np.float64, tol, max_iter)
    thr, a, b_, drift, alarm, sigma, zq, min_steps = _residual_consts(cfg, d)
    _compile()
    med = np.empty((E, d))
    fused = np.empty((R, E, d))
    mean = np.empty((E, d))
    flag = np.empty((R, E), np.bool_)
    vout = np.empty((R, E), np.bool_)
    n = np.empty(E, np.int64)
    sus = np.empty(R, np.bool_)
    score = np.empty(R)
    stat = np.empty(R)
    thr_out = np.empty(R)
    iters = np.empty(E, np.int32)
    kinds = np.empty(E, np.int8)
    _k_fuse_cycle(X, mask, valid is not None, ini, use_init, prm, iprm, steps, b, bool(state_update), thr, a, b_,
                  drift, alarm, sigma, zq, min_steps, state.llr, state.llr_entity, state.flags, state.checks, state.rsum, state.rcnt,
                  state.steps, med, fused, mean, flag, vout, n, sus, score, stat, thr_out, iters, kinds)
    return CycleFusion(med, fused, mean, flag, sus, score, vout, n, iters, kinds)


@dataclass(frozen=True)
class LayoutCycle:
    """What :func:`layout_fuse` returns (R reporters, E entities of the cycle, d coordinates)."""

    claims: np.ndarray
    """(R, E, d) the valid claims (NaN = none)."""
    valid: np.ndarray
    """(R, E) bool claims fused."""
    scored: np.ndarray
    """(R, E) bool claims scored (the valid ones and the too-far ones)."""
    median: np.ndarray
    """(E, d) geometric median of the valid claims (NaN where none)."""
    fused: np.ndarray
    """(R, E, d) each receiver's estimate (the state update or the median; NaN where no median)."""
    mean: np.ndarray | None
    """(R, E, d) the plain mean of the valid claims (the baseline), or None."""
    n_flagged: np.ndarray
    """(R,) int64 scored claims beyond the residual threshold (NaN residuals included)."""
    outlier: np.ndarray
    """(R,) bool reporters of this tick with most of their scored claims flagged."""
    alarm: np.ndarray
    """(R,) bool reporters of this tick whose CUSUM (per reporter, or per entity over every column) is above the alarm."""
    n: np.ndarray
    """(E,) int64 valid claims per entity."""
    iterations: np.ndarray
    """(E,) int32 median iterations."""
    kinds: np.ndarray
    """(E,) int8 KIND_* per entity."""


def _layout_outputs(R: int, E: int, d: int, baseline: bool) -> tuple:
    """The output arrays of _k_layout_fuse, in its argument order (out_claims ... kinds)."""
    return (np.empty((R, E, d)), np.empty((R, E), np.bool_), np.empty((R, E), np.bool_), np.empty((E, d)),
            np.empty((R, E, d)), np.empty((R, E, d)) if baseline else np.empty((0, 0, d)), np.empty(R, np.int64),
            np.empty(R, np.bool_), np.empty(R, np.bool_), np.empty(E, np.int64), np.empty(E, np.int32), np.empty(E, np.int8))


def _layout_result(out: tuple, baseline: bool) -> "LayoutCycle":
    """:class:`LayoutCycle` of the arrays :func:`_layout_outputs` made (the mean None without ``baseline``)."""
    out_claims, out_valid, out_scored, med, fused, base, nflag, outlier, alarm_o, n, iters, kinds = out
    return LayoutCycle(out_claims, out_valid, out_scored, med, fused, base if baseline else None, nflag, outlier, alarm_o, n,
                       iters, kinds)


def layout_fuse(claims, valid, far, rows, rmask, cols, warm, *, use_warm: bool, beta: float, state_update: bool,
                baseline: bool, threshold: float, alarm: float, llr, llr_entity, sysids, tol=None,
                max_iter: int = 200) -> LayoutCycle:
    """One cycle of :class:`bridge.gateway.Gateway` on its layout arrays, in one compiled call.

    Reporter r is layout row ``rows[r]`` (int64 (R,); its report of this tick is in where
    ``rmask[r]``, bool (R,)), entity e layout column ``cols[e]`` (int64 (E,)). ``claims (V, Ef,
    d)`` float64 absolute claims (m), ``valid`` / ``far`` ``(V, Ef)`` bool (far: beyond the
    claim bound: scored, never fused); ``warm (Ef, d)`` float64: the previous medians per
    column (the warm start where ``use_warm``; NaN rows start cold), overwritten with this
    cycle's medians; ``llr (256,)`` / ``llr_entity (256, Ef)`` float32 the residual CUSUMs
    per sysid, ``sysids (R,)`` int64 each row's. Per entity the geometric median of the valid
    claims (:func:`geometric_median_np`'s algorithm), each receiver's state update
    (:func:`state_update_np` with ``beta``; ``state_update=False``: the median), the plain mean
    (``baseline``), and the majority verdict's residual flags against ``threshold`` (m) and
    the CUSUM ``alarm``. The rows that reported have ``valid`` / ``far`` cleared (consumed).
    Arguments are not checked (the gateway's own arrays): dtypes and shapes as stated.
    """
    _compile()
    prm, iprm, steps = _params(np.float64, tol, max_iter)
    R, E = rows.shape[0], cols.shape[0]
    d = claims.shape[2]
    fprm = np.array([float(beta), float(threshold), float(alarm)])
    out = _layout_outputs(R, E, d, baseline)
    out_claims, out_valid, out_scored, med, fused, base, nflag, outlier, alarm_o, n, iters, kinds = out
    _k_layout_fuse(claims, valid, far, rows, rmask, cols, warm, bool(use_warm), prm, iprm, steps, fprm, bool(state_update),
                   bool(baseline), llr, llr_entity, sysids, out_claims, out_valid, out_scored, med, fused, base, nflag,
                   outlier, alarm_o, n, iters, kinds)
    return _layout_result(out, baseline)


def layout_cycle(claims, valid, far, rows, rmask, cols, warm, *, use_warm: bool, beta: float, state_update: bool,
                 baseline: bool, threshold: float, alarm: float, llr, llr_entity, sysids, check: bool, tel_tab, clk,
                 veh_idx, tick_T: float, now: float, age: float, tol: float, flags, checks, rsum, rcnt, steps, cfg=None,
                 max_iter: int = 200):
    """A whole gateway cycle in one compiled call: :func:`layout_fuse`, then (``check``) the majority verdict's
    no-majority test and :func:`telemetry_check` (``tel_tab``, ``clk``, ``veh_idx`` (V,) the vehicles' sysids, the
    layout's first V columns, ``tick_T``, ``now``, ``age``, ``tol``), then :func:`layout_score` (the state arrays
    ``llr`` ... ``steps`` updated in place) when the cycle stands. -> ``(LayoutCycle, status, tel, contra, sup, flag,
    suspects)``: status 0 = trusted and scored (``flag (R, E)``, ``suspects (R,)``), 1 = no trustworthy majority
    (nothing scored; tel, contra, sup unset), 2 = telemetry contradicted (``tel (V, 3)``, ``contra (V,)``, ``sup (R,
    V)`` as :func:`telemetry_check`; nothing scored: the caller's verdict decides). Unchecked, like :func:`layout_fuse`."""
    _compile()
    cfg = cfg if cfg is not None else _default_cfg()
    d = claims.shape[2]
    thr, a, b_, drift, alarm_s, sigma, zq, min_steps = _residual_consts(cfg, d)
    prm, iprm, isteps = _params(np.float64, None, max_iter)
    R, E, V = rows.shape[0], cols.shape[0], veh_idx.shape[0]
    fprm = np.array([float(beta), float(threshold), float(alarm)])
    out = _layout_outputs(R, E, d, baseline)
    out_claims, out_valid, out_scored, med, fused, base, nflag, outlier, alarm_o, n, iters, kinds = out
    tel = np.empty((V, 3))
    contra = np.zeros(V, np.bool_)
    sup = np.zeros((R, V), np.bool_)
    flag = np.zeros((R, E), np.bool_)
    sus = np.zeros(R, np.bool_)
    status = _k_layout_cycle(claims, valid, far, rows, rmask, cols, warm, bool(use_warm), prm, iprm, isteps, fprm,
                             bool(state_update), bool(baseline), llr, llr_entity, sysids, out_claims, out_valid, out_scored,
                             med, fused, base, nflag, outlier, alarm_o, n, iters, kinds, bool(check), tel_tab, clk, veh_idx,
                             float(tick_T), float(now), float(age), float(tol), tel, contra, sup, thr, a, b_, drift, alarm_s,
                             sigma, zq, min_steps, flags, checks, rsum, rcnt, steps, flag, sus)
    return _layout_result(out, baseline), int(status), tel, contra, sup, flag, sus


def layout_score(claims, rows, cols, scored, median, n, rmask, sysids, *, llr, llr_entity, flags, checks, rsum, rcnt,
                 steps, cfg=None) -> tuple[np.ndarray, np.ndarray]:
    """The residual scoring of one :func:`layout_fuse` cycle on per-sysid state, compiled:
    ``ResidualScorer.update`` of the scored claims (read from the layout arrays as there) of
    entities with a median, against ``median`` (E, d), on the state rows ``sysids`` and columns
    ``cols`` of ``llr (256,)`` f32, ``llr_entity (256, Ef)`` f32, ``flags`` / ``checks`` /
    ``steps (256,)`` int64, ``rsum (256, Ef, d)``, ``rcnt (256, Ef)`` float64 (updated in place),
    then ``ResidualScorer.suspects`` over those rows and columns. -> ``(flags (R, E) bool of this
    cycle, suspects (R,) bool among the rows in rmask)``. Unchecked, like :func:`layout_fuse`."""
    cfg = cfg if cfg is not None else _default_cfg()
    d = claims.shape[2]
    thr, a, b_, drift, alarm, sigma, zq, min_steps = _residual_consts(cfg, d)
    _compile()
    R, E = rows.shape[0], cols.shape[0]
    flag = np.empty((R, E), np.bool_)
    sus = np.empty(R, np.bool_)
    _k_layout_score(claims, rows, cols, scored, median, n, rmask, sysids, thr, a, b_, drift, alarm, sigma, zq, min_steps,
                    llr, llr_entity, flags, checks, rsum, rcnt, steps, flag, sus)
    return flag, sus


def layout_claims(ids, north, east, down, count, chunk_rep, rep_sys, rep_kind, rep_own, veh_col, lm_col, max_claim2: float,
                  claims, valid, far, counts) -> bool:
    """A gateway tick's peer-report entries into its layout arrays, compiled (see ``_k_layout_claims``):
    ``ids`` (nc, L) uint16, ``north`` / ``east`` / ``down`` (nc, L) float32, ``count`` (nc,) uint8
    (the structured payload array's field views), ``chunk_rep`` (nc,) int64, ``rep_sys`` /
    ``rep_kind`` (n_rep,) int64, ``rep_own`` (n_rep, 3) float64, ``veh_col`` (256,) / ``lm_col``
    (65536,) int64, layout ``claims`` / ``valid`` / ``far`` (updated), ``counts`` (3,) int64 += entries,
    not-finite, too far. -> False, writing nothing, when an entry names an entity without a column
    (the caller's general path handles the tick). Unchecked, like :func:`layout_fuse`."""
    _compile()
    return _k_layout_claims(ids, north, east, down, count, chunk_rep, rep_sys, rep_kind, rep_own, veh_col, lm_col,
                            float(max_claim2), claims, valid, far, counts) == 0


def telemetry_check(tel_tab, clk, veh_idx, tick_T: float, now: float, age: float, ref, claims, valid, tol: float):
    """The majority verdict's telemetry test in one call (the gateway's ``_telemetry`` and contradiction test):
    ``tel_tab (256, 8)`` float64 telemetry rows per sysid ``(n, e, d, vn, ve, vd, T s, arrival s)``, ``clk (256,)``
    the vehicles' clock offsets, ``veh_idx (V,)`` int64 the vehicles (layout columns 0..V-1 of ``ref (E, 3)`` /
    ``claims (R, E, 3)`` / ``valid (R, E)``). -> ``(tel (V, 3): each vehicle's own position at tick_T, NaN where
    no telemetry is fresh within age s; contra (V,) bool: the consensus farther than tol m from it; sup (R, V)
    bool: reporter r's claim about a contradicted vehicle j within tol of its telemetry; n_contra)``."""
    _compile()
    V, R = veh_idx.shape[0], claims.shape[0]
    tel = np.empty((V, 3))
    contra = np.empty(V, np.bool_)
    sup = np.empty((R, V), np.bool_)
    nc = _k_telemetry_check(tel_tab, clk, veh_idx, float(tick_T), float(now), float(age), ref, claims, valid, float(tol),
                            tel, contra, sup)
    return tel, contra, sup, nc


def agree_components(claims, valid, members, radius: float) -> np.ndarray:
    """Connected components of the agreement graph of reporters ``members`` (int64 (K,) rows of
    ``claims (R, E, d)`` float64 / ``valid (R, E)`` bool): two agree when more than half of the
    entities both claim lie within ``radius`` of each other. -> labels (K,) int64, components
    numbered in the order of their lowest member (the gateway's second-cluster test)."""
    _compile()
    labels = np.empty(members.shape[0], np.int64)
    _k_agree_components(claims, valid, members, float(radius), labels)
    return labels
