"""A slow, independent scipy reference for the geometric median of one point set (tests, bench).

Exactness comes from two scipy steps plus the exact data-point certificate:

1. every data point is tested against the sub-gradient optimality condition
   ``|| sum_{x_i != x_k} w_i u_ik || <= sum_{x_i == x_k} w_i`` (if one passes it is
   the minimiser, exactly);
2. otherwise ``scipy.optimize.minimize(method="trust-exact")`` on F, whose accuracy is
   limited by F's rounding (about 1e-6 relative when far liars dominate F), then
3. ``scipy.optimize.root`` on the gradient (``hybr`` with the analytic Hessian), which
   is not limited by F's rounding and lands at ~1e-15.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize, root

__all__ = ["scipy_geometric_median"]


def scipy_geometric_median(points: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Reference geometric median of ``points (n, d)`` (float64 numpy) -> ``(d,)``."""
    X = np.asarray(points, dtype=np.float64)
    n, d = X.shape
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    keep = w > 0
    X, w = X[keep], w[keep]
    n = len(X)
    if n == 0:
        raise ValueError("scipy_geometric_median: no point with positive weight")
    tiny = 1e-14 * (1.0 + np.abs(X).max())
    for k in range(n):
        D = X - X[k]
        dist = np.linalg.norm(D, axis=1)
        co = dist <= tiny
        g = (w[~co, None] * D[~co] / dist[~co, None]).sum(0)
        if np.linalg.norm(g) <= w[co].sum() * (1 + 1e-12):
            return X[k].copy()

    def f(y):
        return float((w * np.linalg.norm(X - y, axis=1)).sum())

    def grad(y):
        D = y - X
        dd = np.linalg.norm(D, axis=1)
        return (w[:, None] * D / dd[:, None]).sum(0)

    def hess(y):
        D = y - X
        dd = np.linalg.norm(D, axis=1)
        u = D / dd[:, None]
        return np.einsum("i,ijk->jk", w / dd, np.eye(d)[None] - u[:, :, None] * u[:, None, :])

    y0 = np.median(X, axis=0)
    spread = np.median(np.linalg.norm(X - y0, axis=1))
    y0 = y0 + 1e-3 * max(spread, 1e-12)  # off any data point
    r = minimize(f, y0, jac=grad, hess=hess, method="trust-exact", options={"gtol": 1e-13})
    y = r.x
    s = root(grad, y, jac=hess, method="hybr", options={"xtol": 1e-15})
    if np.all(np.isfinite(s.x)) and np.linalg.norm(grad(s.x)) <= np.linalg.norm(grad(y)):
        y = s.x
    return y
