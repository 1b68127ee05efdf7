"""Right-preconditioned GMRES to round-off, for a solver that iterates on K x = b with a
preconditioner close to K^-1 (the two-level cycle of kernels/two_level.py).

Tried and not kept: the direct solver answering a new tangent by GMRES preconditioned by
the factors of an earlier one (1250 rigid disks in compression: 1428 of 1546 solves without
a factorisation, the same path to 1e-13 in the peak, but 7.7 SuperLU solves per column at
0.53 ms each, so the linear solve took 22.1 s against 22.3 s).

Sees callables and vectors only. Convergence is judged by the normwise backward error

    eta = |K x - b| / (| |K| |x| | + |b|)

which does not depend on the load's size: the solvers stop at ETA_STOP and accept a
result whose true backward error (recomputed from scratch, not GMRES's recurrence) is at
most their ETA_ACCEPT.
"""

from __future__ import annotations

import numpy as np

# round-off: the direct solve of the macro specimen gives 1.3e-16 for its residual and for a
# unit load alike (their relative residuals |K x - b| / |b| are 3.6e-12 and 4.4e-8)
ETA_STOP = 1e-15


def gmres(apply, scale, b, budget, eta_stop=ETA_STOP, atol=0.0):
    """GMRES on ``K x = b`` (one column) from x = 0, right-preconditioned: ``apply(v)``
    returns ``(z, K z)`` with ``z = M v``; ``scale(x)`` is ``| |K| |x| |``. Stops when its
    residual is at most ``eta_stop`` times the backward error's scale (taken after the
    first iteration: it hardly changes later), or at most ``atol`` (an inexact Newton's
    linear tolerance), or after ``budget`` iterations. Classical
    Gram-Schmidt twice (the basis stays orthogonal to round-off, as with modified
    Gram-Schmidt twice, in two matrix-vector products per pass), Givens rotations. Returns
    ``(x, iterations)``."""
    n = b.shape[0]
    beta = float(np.linalg.norm(b))
    if beta == 0.0:
        return np.zeros(n), 0
    m = budget
    V = np.empty((m + 1, n))
    Z = np.empty((m, n))
    H = np.zeros((m + 1, m))
    cs, sn = np.zeros(m), np.zeros(m)
    g = np.zeros(m + 1)
    g[0] = beta
    V[0] = b / beta
    den = None
    j = 0
    for j in range(m):
        Z[j], w = apply(V[j])
        Vj = V[:j + 1]
        for _ in range(2):  # classical Gram-Schmidt twice, as matrix-vector products
            h = Vj @ w
            H[:j + 1, j] += h
            w -= h @ Vj
        H[j + 1, j] = float(np.linalg.norm(w))
        if H[j + 1, j] > 0.0:
            V[j + 1] = w / H[j + 1, j]
        for i in range(j):  # the Givens rotations so far
            H[i, j], H[i + 1, j] = (cs[i] * H[i, j] + sn[i] * H[i + 1, j],
                                    -sn[i] * H[i, j] + cs[i] * H[i + 1, j])
        rho = float(np.hypot(H[j, j], H[j + 1, j]))
        cs[j], sn[j] = (H[j, j] / rho, H[j + 1, j] / rho) if rho > 0 else (1.0, 0.0)
        H[j, j], H[j + 1, j] = rho, 0.0
        g[j + 1] = -sn[j] * g[j]
        g[j] = cs[j] * g[j]
        if den is None:
            x1 = Z[0] * (g[0] / H[0, 0]) if H[0, 0] else np.zeros(n)
            den = scale(x1) + beta
        if abs(g[j + 1]) <= max(eta_stop * den, atol):  # |g[j + 1]| = |b - K x_j|
            break
    k = j + 1
    y = np.linalg.solve(np.triu(H[:k, :k]), g[:k]) if k else np.zeros(0)
    return Z[:k].T @ y, k


def refined(apply, mul, scale, b, budget, restarts, eta_accept, atol=0.0):
    """:func:`gmres` restarted from the true residual ``b - K x`` (iterative refinement)
    at most ``restarts`` times, until the true backward error is at most ``eta_accept``
    or the true residual ``|b - K x|`` at most ``atol`` (GMRES itself stops at half of it,
    so that the true residual, which can exceed GMRES's own by round-off, seldom needs a
    restart). ``mul(x)`` is ``K x``. Returns ``(x, eta, iterations, restarts used, met)``;
    ``met``: one of the two was reached (else the caller solves otherwise); eta may be
    above ``eta_accept`` or not finite."""
    x = np.zeros(b.shape[0])
    r, k, nb = b, 0, float(np.linalg.norm(b))
    eta = np.inf
    used = 0
    met = False
    for restart in range(restarts + 1):
        dx, kr = gmres(apply, scale, r, budget, atol=0.5 * atol)
        k += kr
        x += dx
        if not np.all(np.isfinite(x)):
            return x, np.inf, k, used, False
        r = b - mul(x)
        den = scale(x) + nb
        rn = float(np.linalg.norm(r))
        eta = rn / (den if den > 0.0 else 1.0)
        met = bool(eta <= eta_accept or rn <= atol)
        if met:
            break
        if restart < restarts:
            used += 1
    return x, eta, k, used, met
