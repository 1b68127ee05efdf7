"""Small kernels compiled with numba. Most are dense kernels whose rounding does not depend
on the BLAS thread count: the dense part of the low-rank updates of
:class:`~fem_contact.kernels.newton.DirectSolver` (the capacitance system's LU and solves,
and ``y - Z w``), with their preparation (the changed entries of ``K - K0``, the unknowns
they reach, the capacitance matrix) and the check of each solve. The sparse ones that
follow them fill vectors in a fixed order (:func:`add_columns`, :func:`coo_matvec`,
:func:`refresh_rows`). The last three build the
tangent's sparsity pattern (:class:`~fem_contact.model.scene.TangentPattern`): T's
products, the distinct entries, and a counting sort of rows.

Why not BLAS/LAPACK: OpenBLAS splits its work between threads above a size threshold, and
the result's last bits depend on the split. Measured (OpenBLAS of numpy 2.4 and scipy, 2
cores, ``OPENBLAS_NUM_THREADS`` 1 against 2): the LU of a 150 x 150 matrix, a product of
4000 x 150 by 150, and SuperLU's solve of 150 right-hand sides at once differ in the last
bits; 100 x 100 and single right-hand sides do not. A run resumed in a fresh process (its
own thread count) then parts from the uninterrupted one at round-off, and a softening
specimen's path can follow it (``tests/test_resume.py``). These loops run in one fixed
order whatever the machine.
"""

from __future__ import annotations

import numpy as np

try:  # pragma: no cover - numba is a dependency
    import numba
except ImportError:  # pragma: no cover
    numba = None


def _jit(f):
    if numba is None:  # pragma: no cover - plain Python: slow, the same answers
        return f
    return numba.njit(cache=True, error_model="numpy")(f)


@_jit
def lu_factor(C):
    """LU with partial pivoting of a square C (not changed): ``(LU, piv)``, LAPACK's
    ``getf2`` layout (unit lower factor below the diagonal, row ``j`` swapped with
    ``piv[j]`` at step ``j``)."""
    k = C.shape[0]
    A = C.copy()
    piv = np.empty(k, dtype=np.int64)
    for j in range(k):
        p = j
        m = abs(A[j, j])
        for i in range(j + 1, k):
            v = abs(A[i, j])
            if v > m:
                m = v
                p = i
        piv[j] = p
        if p != j:
            for c in range(k):
                t = A[j, c]
                A[j, c] = A[p, c]
                A[p, c] = t
        d = A[j, j]
        if d != 0.0:
            for i in range(j + 1, k):
                A[i, j] = A[i, j] / d
            for i in range(j + 1, k):
                lij = A[i, j]
                if lij != 0.0:
                    for c in range(j + 1, k):
                        A[i, c] = A[i, c] - lij * A[j, c]
    return A, piv


@_jit
def lu_solve(LU, piv, b):
    """``C^-1 b`` for one right-hand side b (k,) with :func:`lu_factor`'s factors."""
    k = LU.shape[0]
    x = b.copy()
    for j in range(k):
        p = piv[j]
        if p != j:
            t = x[j]
            x[j] = x[p]
            x[p] = t
    for i in range(k):
        s = x[i]
        for c in range(i):
            s = s - LU[i, c] * x[c]
        x[i] = s
    for i in range(k - 1, -1, -1):
        s = x[i]
        for c in range(i + 1, k):
            s = s - LU[i, c] * x[c]
        x[i] = s / LU[i, i]
    return x


@_jit
def add_columns(data, hit, indptr, indices, values, col, corr):
    """``data[hit] += M[:, col] @ corr`` for a CSC matrix ``M`` (``indptr``, ``indices``,
    ``values``), column after column in the order of ``col``, without forming the columns'
    matrix (the tangent pattern's correction for the contact pairs off their linear
    tangent: :meth:`~fem_contact.model.scene.TangentPattern.matrix`)."""
    for q in range(col.shape[0]):
        c = col[q]
        v = corr[q]
        for k in range(indptr[c], indptr[c + 1]):
            data[hit[indices[k]]] += values[k] * v


@_jit
def add_columns_at(out, base, acc, seen, where, indptr, indices, values, col, corr):
    """``out[p] = base[p] + (M[:, col] @ corr)[e]`` at the places ``p = where[e] >= 0`` of
    the entries ``e`` the columns reach (CSC ``M``: ``indptr``, ``indices``, ``values``);
    ``out`` elsewhere as given. Each entry's sum is accumulated from zero column after
    column in the order of ``col``, then added to ``base``: the bits of :func:`add_columns`
    into a zero vector plus ``base`` (the tangent pattern's blocks, made in place:
    :meth:`~fem_contact.model.scene.TangentPattern.contact_blocks`). ``acc`` (float) and
    ``seen`` (bool), of ``out``'s length, are scratch: zero and False on entry and on
    return."""
    n = 0
    for q in range(col.shape[0]):
        n += indptr[col[q] + 1] - indptr[col[q]]
    touched = np.empty(n, dtype=np.int64)
    nt = 0
    for q in range(col.shape[0]):
        c = col[q]
        v = corr[q]
        for k in range(indptr[c], indptr[c + 1]):
            p = where[indices[k]]
            if p < 0:
                continue
            if not seen[p]:
                seen[p] = True
                touched[nt] = p
                nt += 1
            acc[p] += values[k] * v
    for j in range(nt):
        p = touched[j]
        out[p] = base[p] + acc[p]
        acc[p] = 0.0
        seen[p] = False


@_jit
def minus_rows_at(y, ZT, rows, w):
    """``y - ZT[rows]^T w`` for y (n,), ZT (m, n), rows (k,) and w (k,), summed over the
    rows in order, without gathering them (the low-rank updates' kept columns of K0^-1:
    up to 600 x n)."""
    x = y.copy()
    n = y.shape[0]
    for j in range(rows.shape[0]):
        wj = w[j]
        r = rows[j]
        for i in range(n):
            x[i] = x[i] - wj * ZT[r, i]
    return x


@_jit
def coo_matmat(ri, ci, v, M, k):
    """``D @ M`` for the (k, k) matrix D of the entries ``(ri, ci, v)``, given in CSR order
    (rows ascending, columns ascending within a row), and a dense M (k, m): the sums of
    scipy's ``csr_matrix @ M`` in the same order (row ``ri[e]`` of the product gets ``v[e]
    M[ci[e]]`` added, entry after entry), without making the sparse matrix."""
    P = np.zeros((k, M.shape[1]))
    for e in range(ri.shape[0]):
        a = v[e]
        i = ri[e]
        j = ci[e]
        for c in range(M.shape[1]):
            P[i, c] += a * M[j, c]
    return P


@_jit
def coo_matvec(ri, ci, v, x, k):
    """``D @ x`` for :func:`coo_matmat`'s D and a vector x (k,): scipy's ``csr_matvec``
    sums (each row from 0.0, its entries in order)."""
    y = np.zeros(k)
    e = 0
    m = ri.shape[0]
    for i in range(k):
        s = 0.0
        while e < m and ri[e] == i:
            s += v[e] * x[ci[e]]
            e += 1
        y[i] = s
    return y


@_jit
def changed_entries(data, data0, indices, indptr):
    """The entries of ``A - A0`` that are not zero, for two CSC matrices of one pattern
    (``indices``, ``indptr``) with values ``data`` and ``data0``: ``(r, c, dv)``, their
    rows, columns and ``data - data0``, in storage order (what ``np.nonzero`` of the
    difference picks, NaN included)."""
    m = 0
    for e in range(data.shape[0]):
        if data[e] - data0[e] != 0.0:
            m += 1
    r = np.empty(m, dtype=np.int64)
    c = np.empty(m, dtype=np.int64)
    dv = np.empty(m)
    q = 0
    for col in range(indptr.shape[0] - 1):
        for e in range(indptr[col], indptr[col + 1]):
            d = data[e] - data0[e]
            if d != 0.0:
                r[q] = indices[e]
                c[q] = col
                dv[q] = d
                q += 1
    return r, c, dv


@_jit
def update_entries(r, c, dv, n):
    """The unknowns ``S`` (sorted) that the entries ``(r, c, dv)`` of an (n, n) matrix
    reach (``np.union1d(r, c)``), and the entries at their positions in S, ``(ri, ci,
    dv)``, in CSR order: by row, then column, ties as given (``np.lexsort((ci, ri))``, made
    by two stable counting sorts)."""
    pos = np.full(n, -1, dtype=np.int64)
    m = r.shape[0]
    for e in range(m):
        pos[r[e]] = 0
        pos[c[e]] = 0
    k = 0
    for i in range(n):
        if pos[i] >= 0:
            k += 1
    S = np.empty(k, dtype=np.int64)
    k = 0
    for i in range(n):
        if pos[i] >= 0:
            pos[i] = k
            S[k] = i
            k += 1
    # by column first, then stably by row
    count = np.zeros(k + 1, dtype=np.int64)
    for e in range(m):
        count[pos[c[e]] + 1] += 1
    for i in range(k):
        count[i + 1] += count[i]
    by_col = np.empty(m, dtype=np.int64)
    for e in range(m):
        j = pos[c[e]]
        by_col[count[j]] = e
        count[j] += 1
    count[:] = 0
    for e in range(m):
        count[pos[r[e]] + 1] += 1
    for i in range(k):
        count[i + 1] += count[i]
    ri = np.empty(m, dtype=np.int64)
    ci = np.empty(m, dtype=np.int64)
    dvo = np.empty(m)
    for q in range(m):
        e = by_col[q]
        i = pos[r[e]]
        t = count[i]
        count[i] += 1
        ri[t] = i
        ci[t] = pos[c[e]]
        dvo[t] = dv[e]
    return S, ri, ci, dvo


@_jit
def capacitance(ri, ci, dv, ZT, rows, S):
    """``I + D M`` with ``M[j, c] = ZT[rows[c], S[j]]`` (the kept columns of K0^-1 at the
    unknowns S, gathered row after row of ZT) and D of the entries ``(ri, ci, dv)`` in CSR
    order: the sums of :func:`coo_matmat`, then the identity added (``np.eye(k) + P``:
    the same bits)."""
    k = S.shape[0]
    M = np.empty((k, k))
    for c in range(k):
        rc = rows[c]
        for j in range(k):
            M[j, c] = ZT[rc, S[j]]
    P = coo_matmat(ri, ci, dv, M, k)
    for i in range(k):
        for c in range(k):
            P[i, c] = (1.0 if i == c else 0.0) + P[i, c]
    return P


@_jit
def update_solve(y, S, ri, ci, dv, LU, piv, ZT, rows):
    """The low-rank update's answer for each column of ``y = K0^-1 b`` (n, m): ``x = y -
    ZT[rows]^T w`` with ``w = C^-1 (D y[S])`` (:func:`coo_matvec`, :func:`lu_solve` with
    C's factors), the rows of ZT read once for all columns, each column's sums in the
    order of :func:`minus_rows_at` (the same bits)."""
    n, nb = y.shape
    k = S.shape[0]
    W = np.empty((k, nb))
    for col in range(nb):
        yS = np.empty(k)
        for j in range(k):
            yS[j] = y[S[j], col]
        w = lu_solve(LU, piv, coo_matvec(ri, ci, dv, yS, k))
        for j in range(k):
            W[j, col] = w[j]
    X = np.empty((nb, n))  # the columns of x, each contiguous
    if nb != 2:
        for col in range(nb):
            X[col] = minus_rows_at(np.ascontiguousarray(y[:, col]), ZT, rows,
                                   np.ascontiguousarray(W[:, col]))
        return np.ascontiguousarray(X.T)
    # the path's two columns (R and q) in one sweep of each row of ZT
    for col in range(nb):
        for i in range(n):
            X[col, i] = y[i, col]
    X0 = X[0]
    X1 = X[1]
    for j in range(rows.shape[0]):
        r = rows[j]
        w0 = W[j, 0]
        w1 = W[j, 1]
        for i in range(n):
            z = ZT[r, i]
            X0[i] = X0[i] - w0 * z
            X1[i] = X1[i] - w1 * z
    return np.ascontiguousarray(X.T)


@_jit
def _ratio(rr, bb):
    """``|r| / |b|`` from their squares: 0 for ``r = 0``, inf for a non-finite r or for
    ``r != 0`` with ``b = 0``."""
    if not np.isfinite(rr):
        return np.inf
    if rr == 0.0:
        return 0.0
    if bb == 0.0:
        return np.inf
    return np.sqrt(rr) / np.sqrt(bb)


@_jit
def residual_ratio(indptr, indices, data, x, b):
    """``max_j |A x_j - b_j| / |b_j|`` over the columns of x and b (n, m) for a CSC
    matrix A, without temporaries beyond one vector (the low-rank updates' check of each
    solve); inf when an entry of x is not finite or a residual overflows, and when ``|b_j|
    = 0`` and ``|A x_j - b_j| > 0``. The product's sums in scipy's CSC order (column after
    column)."""
    n, m = x.shape
    worst = 0.0
    y = np.empty(n)
    for col in range(m):
        y[:] = 0.0
        for j in range(indptr.shape[0] - 1):
            xj = x[j, col]
            if not np.isfinite(xj):
                return np.inf
            for e in range(indptr[j], indptr[j + 1]):
                y[indices[e]] += data[e] * xj
        rr = 0.0
        bb = 0.0
        for i in range(n):
            d = y[i] - b[i, col]
            rr += d * d
            bb += b[i, col] * b[i, col]
        worst = max(worst, _ratio(rr, bb))
    return worst


@_jit
def residual_ratio_rows(indptr, indices, data, x, b):
    """:func:`residual_ratio` for a CSR matrix A: each row's product summed left to right
    (scipy's CSR order), no scatter."""
    n, m = x.shape
    for col in range(m):
        for j in range(n):
            if not np.isfinite(x[j, col]):
                return np.inf
    worst = 0.0
    for col in range(m):
        rr = 0.0
        bb = 0.0
        for i in range(indptr.shape[0] - 1):
            s = 0.0
            for e in range(indptr[i], indptr[i + 1]):
                s += data[e] * x[indices[e], col]
            d = s - b[i, col]
            rr += d * d
            bb += b[i, col] * b[i, col]
        worst = max(worst, _ratio(rr, bb))
    return worst


@_jit
def refresh_rows(colptr, rowidx, changed, indptr, indices, data, x, out, stamp, tick):
    """``out[r] = A[r] . x`` again for the rows ``r`` of A that the entries ``changed`` of x
    reach: A by rows (``indptr, indices, data``, CSR) and its pattern by columns
    (``colptr, rowidx``, CSC); ``stamp`` (A's rows, int64) marks the rows done with
    ``tick``, new per call. Each row is summed left to right from 0.0, as scipy's CSR
    matrix-vector product does: the same bits as ``A @ x`` where x changed, the other rows
    kept. Returns the number of rows done."""
    done = 0
    for e in changed:
        for p in range(colptr[e], colptr[e + 1]):
            r = rowidx[p]
            if stamp[r] == tick:
                continue
            stamp[r] = tick
            s = 0.0
            for q in range(indptr[r], indptr[r + 1]):
                s += data[q] * x[indices[q]]
            out[r] = s
            done += 1
    return done


@_jit
def unique_entries(a, b, n):
    """The distinct entries ``(a[k], b[k])`` (rows ``a`` and columns ``b`` in [0, n)) in
    row-major order, as CSR index arrays ``(indptr, indices)`` (int64), and each entry's
    position among them (``pos``): ``np.unique(a * n + b, return_inverse=True)`` (its keys
    ``indices`` by rows, its inverse ``pos``), by two stable counting sorts (by column,
    then by row) instead of one comparison sort of all the keys (the tangent pattern of
    the 1250 rigid disks: 1.24 M entries; :class:`~fem_contact.model.scene.TangentPattern`).
    """
    N = a.shape[0]
    by_col, _ = rows_order(b, n)
    by_row, _ = rows_order(a[by_col], n)
    indptr = np.zeros(n + 1, dtype=np.int64)
    indices = np.empty(N, dtype=np.int64)
    pos = np.empty(N, dtype=np.int64)
    m = 0
    last_r = -1
    last_c = -1
    for q in range(N):
        k = by_col[by_row[q]]
        r = a[k]
        c = b[k]
        if r != last_r or c != last_c:
            indices[m] = c
            indptr[r + 1] += 1
            m += 1
            last_r = r
            last_c = c
        pos[k] = m - 1
    for i in range(n):
        indptr[i + 1] += indptr[i]
    return indptr, indices[:m].copy(), pos


@_jit
def product_entries(r, c, indptr, indices, data):
    """The entries of ``T^T e_r e_c^T T`` for each pair ``(r[k], c[k])`` of rows of a
    canonical CSR matrix ``T`` (``indptr``, ``indices``, ``data``): ``(a, b, coef, src)``,
    row ``a`` and column ``b`` of each product ``T[r, a] T[c, b]``, its value and the
    pair ``k`` it comes from; pair after pair, each pair's products by T's entries of row
    ``r[k]`` then of row ``c[k]`` (the tangent pattern's contact entries in the unknowns:
    :class:`~fem_contact.model.scene.TangentPattern`)."""
    nv = r.shape[0]
    N = 0
    for k in range(nv):
        N += (indptr[r[k] + 1] - indptr[r[k]]) * (indptr[c[k] + 1] - indptr[c[k]])
    a = np.empty(N, dtype=np.int64)
    b = np.empty(N, dtype=np.int64)
    coef = np.empty(N)
    src = np.empty(N, dtype=np.int64)
    m = 0
    for k in range(nv):
        for p in range(indptr[r[k]], indptr[r[k] + 1]):
            for q in range(indptr[c[k]], indptr[c[k] + 1]):
                a[m] = indices[p]
                b[m] = indices[q]
                coef[m] = data[p] * data[q]
                src[m] = k
                m += 1
    return a, b, coef, src


@_jit
def rows_order(rows, n):
    """The stable order of ``rows`` (ints in [0, n)) by value, and where each row's run
    starts (``n + 1``): a counting sort, ``np.argsort(rows, kind="stable")`` and the CSR
    row pointer of a matrix with those rows."""
    N = rows.shape[0]
    start = np.zeros(n + 1, dtype=np.int64)
    for k in range(N):
        start[rows[k] + 1] += 1
    for i in range(n):
        start[i + 1] += start[i]
    fill = start[:n].copy()
    order = np.empty(N, dtype=np.int64)
    for k in range(N):
        i = rows[k]
        order[fill[i]] = k
        fill[i] += 1
    return order, start
