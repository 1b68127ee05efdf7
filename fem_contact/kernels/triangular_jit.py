"""Solves with SuperLU's factors, compiled with numba: ``A^-1 B`` for a block ``B`` of
right-hand sides from the factors ``Pr A Pc = L U`` that :func:`scipy.sparse.linalg.splu`
returns, its row and column permutations and any symmetric scaling and ordering of A
folded into one gather before and one scatter after the two triangular sweeps.

Why not SuperLU's own solve: it runs one sweep per right-hand side through its
supernodes' dense blocks, ~0.7 ms for one right-hand side and ~0.8 ms per column of a
block of 16 on the 1250-disk rigid tangent (3750 unknowns, 267k entries in L + U); the
low-rank updates of :class:`~fem_contact.kernels.newton.DirectSolver` need blocks of new
columns of ``K0^-1`` at every contact state change (one or two right-hand sides stay with
SuperLU's solve, as fast or faster there). Here one pass over the factors' entries
updates all columns of a row at once (the columns are the contiguous inner loop), and the
forward sweep skips the rows of L whose right-hand sides are all zero (a unit column of
the low-rank updates touches only the rows below it in the elimination tree).
``fem-contact bench triangular`` measures it against SuperLU's solve.

The loops run in one fixed order (no BLAS): the answer does not depend on the machine's
thread count (``kernels/dense_jit.py`` says why that matters for resumed runs).
"""

from __future__ import annotations

import numpy as np

from fem_contact.kernels.dense_jit import _jit  # numba.njit, or plain Python without it


@_jit
def _sweeps(Lp, Li, Lx, Up, Ui, Ux, Ud, gather, scale_in, scatter, scale_out, B, X):
    """``X[scatter[i]] = scale_out[i] * Z[i]`` with ``L U Z = C``, ``C[i] = scale_in[i] *
    B[gather[i]]`` (rows of the (n, k) blocks B and X); L (strictly lower: its unit
    diagonal not stored) and U (strictly upper, its diagonal ``Ud``) by columns (CSC
    arrays)."""
    n, k = B.shape
    W = np.empty((n, k))
    for i in range(n):
        g = gather[i]
        s = scale_in[i]
        for c in range(k):
            W[i, c] = s * B[g, c]
    # forward: L y = c, column after column (a row of zeros adds nothing below it)
    for j in range(n):
        nonzero = False
        for c in range(k):
            if W[j, c] != 0.0:
                nonzero = True
                break
        if not nonzero:
            continue
        for p in range(Lp[j], Lp[j + 1]):
            i = Li[p]
            lij = Lx[p]
            for c in range(k):
                W[i, c] = W[i, c] - lij * W[j, c]
    # backward: U z = y, column after column from the last
    for j in range(n - 1, -1, -1):
        d = Ud[j]
        for c in range(k):
            W[j, c] = W[j, c] / d
        for p in range(Up[j], Up[j + 1]):
            i = Ui[p]
            uij = Ux[p]
            for c in range(k):
                W[i, c] = W[i, c] - uij * W[j, c]
    for i in range(n):
        t = scatter[i]
        s = scale_out[i]
        for c in range(k):
            X[t, c] = s * W[i, c]


@_jit
def _split(indptr, indices, data, lower):
    """The strictly lower (``lower``) or upper part of a square CSC matrix (CSC arrays, row
    indices int32, each column's entries in their stored order) and its diagonal."""
    n = indptr.shape[0] - 1
    count = 0
    for j in range(n):
        for p in range(indptr[j], indptr[j + 1]):
            i = indices[p]
            if (i > j) if lower else (i < j):
                count += 1
    sp = np.zeros(n + 1, dtype=np.int64)
    si = np.empty(count, dtype=np.int32)
    sx = np.empty(count)
    diag = np.zeros(n)
    q = 0
    for j in range(n):
        for p in range(indptr[j], indptr[j + 1]):
            i = indices[p]
            if i == j:
                diag[j] += data[p]
            elif (i > j) if lower else (i < j):
                si[q] = i
                sx[q] = data[p]
                q += 1
        sp[j + 1] = q
    return sp, si, sx, diag


def _strict(M, lower):
    """The strictly lower (or upper) part of the CSC matrix M as CSC arrays, and its
    diagonal."""
    M = M.tocsc()
    return _split(M.indptr.astype(np.int64), M.indices.astype(np.int64),
                  np.ascontiguousarray(M.data, dtype=float), lower)


class FactorSolve:
    """``b -> A^-1 b`` (b (n,) or (n, k)) with the factors of ``lu = splu(As)``, where
    ``As = D A[p][:, p] D`` (``D = diag(s)``; ``p``: an ordering applied before SuperLU, or
    None; ``s``: the equilibration, or None): ``x[p] = s * As^-1 (s * b[p])``, as the
    caller's solve with ``lu.solve`` gives (to round-off: the sums run in another order).
    ``lu.L`` and ``lu.U`` (copies of SuperLU's factors) are read once, here."""

    def __init__(self, lu, s=None, p=None):
        L, U = lu.L, lu.U
        n = L.shape[0]
        self.n = n
        Lp, Li, Lx, Ld = _strict(L, lower=True)
        if not np.all(Ld == 1.0):  # pragma: no cover - SuperLU's L has a unit diagonal
            raise ValueError("SuperLU's L factor without a unit diagonal")
        Up, Ui, Ux, Ud = _strict(U, lower=False)
        self._factors = (Lp, Li, Lx, Up, Ui, Ux, np.ascontiguousarray(Ud))
        p = np.arange(n) if p is None else np.asarray(p, dtype=np.int64)
        s = np.ones(n) if s is None else np.asarray(s, dtype=float)
        # Pr As Pc = L U (scipy's convention: Pr[perm_r[i], i] = 1, Pc[i, perm_c[i]] = 1):
        # As y = c is L U z = Pr c, y = Pc z. With y and c in As's numbering (row i of As is
        # row p[i] of A): W[perm_r[i]] = s[i] b[p[i]], then x[p[i]] = s[i] z[perm_c[i]]
        inv_r = np.empty(n, dtype=np.int64)
        inv_r[lu.perm_r] = np.arange(n)
        self._gather = np.ascontiguousarray(p[inv_r])
        self._scale_in = np.ascontiguousarray(s[inv_r])
        # x[p[i]] = s[i] z[perm_c[i]]: row j = perm_c[i] of z goes to p[i], scaled by s[i]
        inv_c = np.empty(n, dtype=np.int64)
        inv_c[lu.perm_c] = np.arange(n)
        self._scatter = np.ascontiguousarray(p[inv_c])
        self._scale_out = np.ascontiguousarray(s[inv_c])

    def __call__(self, b):
        b = np.asarray(b, dtype=float)
        B = b.reshape(self.n, -1)
        if not B.flags.c_contiguous:
            B = np.ascontiguousarray(B)
        X = np.empty_like(B)
        _sweeps(*self._factors, self._gather, self._scale_in, self._scatter,
                self._scale_out, B, X)
        return X.reshape(b.shape)
