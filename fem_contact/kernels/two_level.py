"""A two-level solver for assemblies of stiff deformable bodies: rigid-body modes as the
coarse space, each body's own stiffness as the smoother.

The Newton system of condensed disks is ``K = blockdiag(S_i) + K_c``: the disks'
condensed stiffnesses, constant, and the contacts between them. The grains are much
stiffer than their contacts, so the error of any approximation splits into a part that
moves each disk rigidly, which only the contacts resist (the *coarse* problem: the rigid
model's tangent ``P^T K P``, 3 unknowns per disk), and a deformation of each disk, which
its own ``S_i`` resists almost alone (the *smoother*: ``S_i`` with its rigid modes pinned,
inverted once per template). One iteration is the two-level cycle

    y  = P Ac^-1 P^T r              (coarse)
    y += B^-1 (r - K y)             (smoother, block by block)

as the preconditioner of GMRES (right-preconditioned, so that the true residual is
minimised). Its error propagation ``(I - B^-1 K)(I - P Ac^-1 P^T K)`` has the spectrum of
the symmetric cycle's (a second coarse correction after the smoother: ``Pi S Pi`` with the
projection ``Pi = I - P Ac^-1 P^T K``, ``S = I - B^-1 K``, against ``S Pi``: the same
eigenvalues, ``Pi`` being idempotent), which only CG needs; it costs one coarse solve per
iteration instead of two. Measured on the macro specimen's elastic tangent (``fem-contact
bench two_level``'s system): 4 iterations either way; the smoother first and the coarse
correction after needs 6. Measured on the 1250-disk macro specimen (65000 unknowns): at an elastic
state the residual falls by ~1e-3 per iteration, to round-off in 4 iterations; past the
peak of the tension case a few bond nodes have softening tangents that rival their
disk's stiffness, where the cycle alone (Richardson) grows the error by 1.5 per
iteration, and GMRES takes 9-10 iterations.

The coarse matrix is factorised with :class:`DirectSolver` ("auto": its ordering is kept,
and its factorisation reused for a bit-identical ``K``). A singular coarse matrix (a free
rigid mode) raises :class:`SingularTangentError` as the direct solve would. If the
iteration does not reach ``ETA_ACCEPT`` in ``MAX_ITERATIONS``, restarted from its true
residual up to ``MAX_RESTARTS`` times (grains as compliant as their contacts, where the
splitting no longer holds) the system is solved directly instead and ``n_fallbacks``
counts it.

This module sees matrices and index arrays only; :meth:`Scene.coarse_space` builds them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from fem_contact.errors import SingularTangentError
from fem_contact.kernels import dense_jit, krylov
from fem_contact.kernels.newton import (
    _SINGULAR_HINT,
    DirectSolver,
    SplitMatrix,
    _same_matrix,
    _same_memory,
)

log = logging.getLogger(__name__)

# GMRES (kernels/krylov.py) stops, per right-hand side, at a normwise backward error of
# krylov.ETA_STOP or after MAX_ITERATIONS; accept if it is at most ETA_ACCEPT, else solve
# directly.
ETA_ACCEPT = 1e-13
MAX_ITERATIONS = 30
# GMRES's own residual (the Arnoldi recurrence, with K z of the cycle formed as
# K P c + K s) can say ETA_STOP while the true one, |b - K x|, is far larger: where the
# preconditioned vectors z are much larger than x and cancel in it (a nearly singular
# coarse matrix past the peak), the round-off of each K z, ~ eps |K| |z|, is carried with
# the large coefficients. Measured on the 1250 condensed disks in compression: 30 direct
# fallbacks in 415 steps, each after 6-7 iterations at a true backward error ~1.3e-9.
# GMRES is then restarted from the true residual (iterative refinement with the two-level
# solver), at most MAX_RESTARTS times, before the direct fallback.
MAX_RESTARTS = 2


# a new K_c that differs from the last in more than this fraction of its entries gets its
# coarse products formed anew rather than refreshed where it changed
CHANGED_MAX = 0.05


# a coarse diagonal (P^T K P)_jj at most this fraction of sum_i P_ij^2 |K_ii| is singular.
# Measured on 4 x 8 condensed disks: every disk floating (the disks' stiffness alone)
# gives at most 1.6e-16 (round-off of the rigid modes in S); each disk held only by
# springs of 1e-8 K_ii on two nodes at least 8e-10; the macro case's tangent at least
# 1.1e-5.
COARSE_RATIO_MIN = 1e-13


def copies_range(idx) -> tuple[int, int] | None:
    """``(start, stop)`` when the copies' unknowns ``idx`` (copies, d) are one contiguous
    range in copy and template order (then ``v[start:stop]`` reshaped is ``v[idx]``, a
    view), else None."""
    if not idx.size:
        return None
    a = int(idx.flat[0])
    return (a, a + idx.size) if np.array_equal(idx.ravel(), np.arange(a, a + idx.size)) else None


def apply_copies(blocks, v, ranges=None):
    """``A v`` for a block-diagonal ``A`` of copies: ``blocks`` ``[(idx (copies, d), A_t (d,
    d)), ...]``, one dense product per template; ``ranges`` (:func:`copies_range` of each
    ``idx``, or None) lets contiguous copies be a view of ``v``, not a gather and a scatter
    (measured: 0.50 -> 0.24 ms per product, 1250 copies of 52 unknowns); where they cover
    all of ``v`` the products are written into the result itself (no zeroed vector, no
    product's own array copied into it: 0.75 -> 0.62 ms, medians of 400 interleaved)."""
    out = None
    if ranges is not None and ranges and all(r is not None for r in ranges):
        spans = sorted(ranges)
        if (spans[0][0] == 0 and spans[-1][1] == v.shape[0]
                and all(a[1] == b[0] for a, b in zip(spans[:-1], spans[1:], strict=True))):
            out = np.empty_like(v)
    if out is None:
        out = np.zeros_like(v)
    for j, (idx, A) in enumerate(blocks):
        rng = ranges[j] if ranges is not None else None
        if rng is not None:
            np.matmul(v[rng[0]:rng[1]].reshape(idx.shape), A.T,
                      out=out[rng[0]:rng[1]].reshape(idx.shape))
        else:
            out[idx] = v[idx] @ A.T
    return out


class _CoarseProducts:
    """``K P`` and ``P^T K P`` as linear maps of the values of K (CSR), for one pattern of
    K: ``(K P).data = A1 @ K.data``, ``(P^T K P).data = A2 @ K.data`` (each entry of K
    times the products of the two P entries of its row and column). Two sparse products
    per new tangent (scipy's ``csr_matmat``, with its symbolic pass, twice) were 22 ms of
    the 1250 condensed disks' 46 ms preparation; these are two matrix-vector products.
    The patterns are the structural ones (an entry that cancels to 0.0 stays, explicit).
    The sums run in another order than scipy's products: the same values to round-off."""

    def __init__(self, K, P):
        K = K.tocsr()
        P = P.tocsr()
        n, m = P.shape
        self.indptr, self.indices = K.indptr.copy(), K.indices.copy()
        nnz = len(K.indices)
        e_row = np.repeat(np.arange(n, dtype=np.int64), np.diff(K.indptr))
        e_col = K.indices.astype(np.int64)

        def expand(rows):
            """For each entry e of K, the P entries of row ``rows[e]``: (entry, position in
            P.data) pairs."""
            cnt = np.diff(P.indptr)[rows]
            e = np.repeat(np.arange(len(rows), dtype=np.int64), cnt)
            first = np.repeat(np.cumsum(cnt) - cnt, cnt)
            pos = np.repeat(P.indptr[rows].astype(np.int64), cnt) + (np.arange(len(e)) - first)
            return e, pos

        # K P: entry (i, l) gets K_e P[c_e, l]
        e1, q1 = expand(e_col)
        key1 = e_row[e1] * m + P.indices[q1]
        self.kp_keys, inv1 = np.unique(key1, return_inverse=True)
        self.A1 = sp.csr_matrix((P.data[q1], (inv1, e1)), shape=(len(self.kp_keys), nnz))
        kp_rows = self.kp_keys // m
        self.kp_indptr = np.concatenate([[0], np.cumsum(np.bincount(kp_rows, minlength=n))]
                                        ).astype(np.int32)
        self.kp_indices = (self.kp_keys % m).astype(np.int32)
        # P^T K P (CSC): entry (k, l) gets P[i_e, k] K_e P[c_e, l]
        f, q2 = expand(e_row[e1])  # over the (e, l) pairs: the P entries of e's row
        e2 = e1[f]
        key2 = P.indices[q1][f] * m + P.indices[q2]  # column l, row k: CSC order
        self.ac_keys, inv2 = np.unique(key2, return_inverse=True)
        self.A2 = sp.csr_matrix((P.data[q1][f] * P.data[q2], (inv2, e2)),
                                shape=(len(self.ac_keys), nnz))
        ac_cols = self.ac_keys // m
        self.ac_indptr = np.concatenate([[0], np.cumsum(np.bincount(ac_cols, minlength=m))]
                                        ).astype(np.int32)
        self.ac_indices = (self.ac_keys % m).astype(np.int32)
        self.shape_kp, self.shape_ac = (n, m), (m, m)
        # refresh(): the maps' patterns by columns and the rows' stamps, made on first use
        self._cols = None
        self._tick = 0
        # the positions of K's diagonal entries in K.data (-1: none), for diagonal()
        self.is_diag = e_row == e_col  # per entry of K

    def diagonal(self, K, changed, d):
        """``K.diagonal()`` of a K of this pattern (canonical: one entry per position) that
        differs from the one whose diagonal ``d`` is (kept, changed in place) at the
        entries ``changed`` only: the same values (``0.0 +`` each, as scipy sums them)."""
        e = changed[self.is_diag[changed]]
        if len(e):
            d[np.searchsorted(self.indptr, e, side="right") - 1] = 0.0 + K.data[e]
        return d

    def matches(self, K) -> bool:
        return (np.array_equal(K.indptr, self.indptr)
                and np.array_equal(K.indices, self.indices))

    def refresh(self, K, changed, KP, Ac) -> None:
        """``KP`` and ``Ac`` (of this pattern, from :meth:`__call__`) made K's in place,
        where K's values differ from theirs only at the entries ``changed``: the entries
        of ``K P`` and ``P^T K P`` those reach are summed again (each as ``A1 @ K.data``
        and ``A2 @ K.data`` sum it: the same bits as :meth:`__call__` on K), the others
        kept. A tangent after a contact state change differs from the one before in a few
        hundred of the 1250 condensed disks' 0.46 M contact entries."""
        if self._cols is None:  # the maps by columns (which products an entry reaches)
            A1c, A2c = self.A1.tocsc(), self.A2.tocsc()
            self._cols = (A1c.indptr, A1c.indices, A2c.indptr, A2c.indices,
                          np.zeros(self.A1.shape[0], dtype=np.int64),
                          np.zeros(self.A2.shape[0], dtype=np.int64))
        c1p, c1i, c2p, c2i, stamp1, stamp2 = self._cols
        self._tick += 1
        x = K.data
        dense_jit.refresh_rows(c1p, c1i, changed, self.A1.indptr, self.A1.indices,
                               self.A1.data, x, KP.data, stamp1, self._tick)
        dense_jit.refresh_rows(c2p, c2i, changed, self.A2.indptr, self.A2.indices,
                               self.A2.data, x, Ac.data, stamp2, self._tick)

    def __call__(self, K):
        """``(K P, P^T K P)``: CSR and CSC, canonical."""
        KP = sp.csr_matrix((self.A1 @ K.data, self.kp_indices, self.kp_indptr),
                           shape=self.shape_kp)
        Ac = sp.csc_matrix((self.A2 @ K.data, self.ac_indices, self.ac_indptr),
                           shape=self.shape_ac)
        KP.has_canonical_format = True
        Ac.has_canonical_format = True
        return KP, Ac


@dataclass
class CoarseSpace:
    """What the two-level solver needs to know of the scene, on the free unknowns.

    ``P`` (n, m): the coarse basis (sparse): the rigid modes of each smoothed body (3
    columns: u_x, u_y, theta) and a unit column for every unknown outside the smoothed
    bodies (platens, rigid disks, anything else: solved exactly on the coarse level);
    ``blocks``: ``[(idx, B_inv), ...]``, one entry per template: ``idx`` (copies, d) the
    free unknowns of each copy in the template's order, ``B_inv`` (d, d) the inverse of
    the template's smoother (its stiffness with its rigid modes pinned)."""

    P: sp.csr_matrix
    blocks: list
    # ``[(idx, S), ...]``: the smoothed copies' own stiffness, one dense (d, d) ``S`` per
    # template with the copies' unknowns ``idx`` (copies, d) (the blocks' order); empty: K
    # is not split (see TwoLevelSolver)
    stiffness: list = field(default_factory=list)

    @property
    def n(self) -> int:
        return self.P.shape[0]


class TwoLevelSolver:
    """Solves ``K x = b`` by the two-level iteration of the module doc; the interface of
    :class:`DirectSolver` (``solve``, ``ordering``, ``forget``, ``release``, counters)."""

    method = "two_level"
    takes_parts = True  # a SplitMatrix (bodies + rest) is used as its parts
    inexact = True  # solve(..., atol=) and solve_bordered(..., atol=): Newton's tolerances

    def __init__(self, space: CoarseSpace):
        self.space = space
        self.P = space.P.tocsr()
        self.PT = self.P.T.tocsr()
        self._P2T = self.P.multiply(self.P).T.tocsr()
        # K = S + K_c: the smoothed copies' stiffness S (constant, one dense block per
        # template: applied by one matrix product per template) and the rest K_c (contacts,
        # springs, unsmoothed bodies: on the 1250 condensed disks 0.23 M of K's 3.6 M
        # entries). S P = 0 (rigid modes), so K P = K_c P: measured 25.6 -> 2.6 ms, and a
        # product with K 3.3 -> 0.26 + 0.45 ms; forming K_c = K - S costs 12.6 ms.
        self._S = None
        self._S_diag = None
        # contiguous copies (copies_range) of the blocks, the same for the stiffness'
        self._ranges = [copies_range(idx) for idx, _ in space.blocks]
        self._bodies = None  # (a SplitMatrix's bodies part, its part outside S)
        if space.stiffness:
            n = space.n
            rows, cols, vals = [], [], []
            for idx, S in space.stiffness:
                d = idx.shape[1]
                rows.append(np.repeat(idx, d, axis=1).ravel())
                cols.append(np.tile(idx, (1, d)).ravel())
                vals.append(np.broadcast_to(S.ravel(), (idx.shape[0], d * d)).ravel())
            self._S = sp.csr_matrix((np.concatenate(vals),
                                     (np.concatenate(rows), np.concatenate(cols))),
                                    shape=(n, n))
            self._S_diag = self._S.diagonal()
            self._S_abs = [(idx, np.abs(S)) for idx, S in space.stiffness]
        self._coarse = DirectSolver("auto")
        # low-rank updates of the coarse factors within a step (not carried across steps:
        # this solver's state is not in the checkpoint). A tangent's ~20 coarse solves
        # (the GMRES cycles) each pay the update's extra products and residual check; with
        # the columns solved one by one that cost more than the factorisations saved (100
        # path steps of the 1250 condensed disks: linear solve 22.2 -> 29.3 s), with the
        # compiled block solve of the columns it is a little less: 60 path steps, linear
        # solve medians of three 28.5 -> 25.7 s, then three interleaved pairs 31.4 -> 29.8,
        # 29.6 -> 28.9, 23.0 -> 21.5 s (2026-12-21, a noisy machine)
        self._coarse.low_rank = True
        self._coarse_solve = None  # b -> x with the coarse matrix's factors (_prepare)
        self._direct = None  # for the fallback, made on first use
        self._K = None  # the last matrix whose coarse matrix was formed
        self._products = None  # _CoarseProducts for the pattern of K_c
        self._Ac = None
        self._KP = None
        self._absKc = None  # |K_c| (the backward error's scale), kept with K_c
        self._dc = None  # K_c's diagonal, kept with it
        self.n_factorisations = 0
        self.n_reuses = 0
        self.n_refreshed = 0  # new coarse matrices made in place where K_c changed
        self.n_fallbacks = 0
        self.n_restarts = 0  # GMRES restarted from the true residual (MAX_RESTARTS)
        self.n_bordered = 0  # bordered systems solved in one run (solve_bordered)
        self.n_bordered_fallbacks = 0  # ... answered None: solved as two columns instead
        self._diag_max = 0.0  # max K_ii of the last prepared K (the border's scaling)
        self.iterations = []  # per solve: iterations of the two-level cycle (recent ones)
        self.fill = 0

    # -- DirectSolver's interface
    @property
    def ordering(self):
        """The coarse matrix' ordering (kept for the run; settable, as a resumed run does)."""
        return self._coarse.ordering

    @ordering.setter
    def ordering(self, perm) -> None:
        self._coarse.ordering = perm
        self.forget()

    def forget(self) -> None:
        self._coarse.forget()
        self._K = self._Ac = self._KP = self._absKc = None
        if self._direct is not None:
            self._direct.forget()

    def begin_step(self) -> None:
        """DirectSolver.begin_step for the coarse factors (and the fallback's)."""
        self._coarse.begin_step()
        if self._direct is not None:
            self._direct.begin_step()

    def release(self) -> None:
        self.forget()

    # -- the iteration
    def _smooth(self, r):
        if r.ndim == 1:
            return apply_copies(self.space.blocks, r, self._ranges)
        out = np.zeros_like(r)
        for idx, Binv in self.space.blocks:
            # (copies, d, k) <- B_inv (d, d) applied copy by copy
            out[idx] = np.matmul(Binv, r[idx])
        return out

    def _bodies_rest(self, bodies):
        """``bodies - S`` (the bodies' stiffness that is not smoothed: copies with a
        prescribed DOF, other bodies), None when it is empty; formed once per matrix."""
        if self._bodies is None or self._bodies[0] is not bodies:
            D = (bodies - self._S).tocsr()
            D.eliminate_zeros()
            self._bodies = (bodies, D if D.nnz else None)
        return self._bodies[1]

    def _mul(self, Kc, v):
        """``K v = S v + K_c v`` (one vector)."""
        if self._S is None:
            return Kc @ v
        return apply_copies(self.space.stiffness, v, self._ranges) + Kc @ v

    def _abs_mul(self, ax):
        """``|S| ax + |K_c| ax`` for ``ax >= 0`` (at least ``|K| ax``)."""
        y = self._absKc @ ax
        if self._S is not None:
            y += apply_copies(self._S_abs, ax, self._ranges)
        return y

    def _scale(self, x):
        """``| |K| |x| |``, the backward error's scale, as ``|S| |x| + |K_c| |x|`` (at least
        ``|K| |x|``, the same where S and K_c do not overlap or agree in sign)."""
        return float(np.linalg.norm(self._abs_mul(np.abs(x))))

    def _prepare(self, K):
        """``(Kc, Ac, KP)``: K's part ``K_c = K - S`` (K itself when not split), the coarse
        matrix of K and ``K P = K_c P``, formed again only for a new K."""
        # K_c is made here (no copy needed to recognise the next K); S is constant
        if isinstance(K, SplitMatrix):  # the bodies' part apart: K_c = rest + (bodies - S)
            if self._S is None:
                K = K.tocsr()
                Kc = K
            else:
                D = self._bodies_rest(K.bodies)
                if D is None:
                    done = self._prepare_changed(K.rest)
                    if done is not None:
                        return done
                    # K_c's own values; its index arrays are the scene's, shared by its
                    # tangents while the contact pairs hold (canonical: never sorted in
                    # place), so that the next K_c is known to have this pattern by them
                    R = K.rest
                    Kc = sp.csr_matrix((R.data.copy(), R.indices, R.indptr), shape=R.shape,
                                       copy=False)
                    Kc.has_canonical_format = R.has_canonical_format
                else:
                    Kc = (K.rest + D).tocsr()
        else:
            Kc = (K - self._S).tocsr() if self._S is not None else K
        if self._K is not None and _same_matrix(Kc, self._K):
            # the same coarse matrix: the same coarse solve (asking the coarse solver again
            # made a new low-rank update of the kept factors for it, 15 ms)
            self.n_reuses += 1
            return self._K, self._Ac, self._KP
        self.n_factorisations += 1
        if self._products is None or not self._products.matches(Kc):
            self._products = _CoarseProducts(Kc, self.P)
        KP, Ac = self._products(Kc)
        self._K = Kc if self._S is not None else K.copy()
        self._absKc = None
        return self._finish(Kc, KP, Ac, None)

    def _prepare_changed(self, R):
        """:meth:`_prepare` for a bodies' part that is all S (``K_c = R``, the rest of a
        SplitMatrix) with the pattern of the last ``K_c`` (the same index arrays), or None:
        the last ``K_c``, its coarse products and ``|K_c|`` made R's in place at the
        entries whose bits differ (:meth:`_CoarseProducts.refresh`: the same bits as
        forming them anew), instead of a copy of R, a comparison with the last ``K_c``,
        both products and ``|K_c|`` over all entries (on the 1250 condensed disks, 0.46 M
        entries: ~15 of the ~30 ms of a new tangent's preparation). The coarse matrix's
        factors are the coarse DirectSolver's (its low-rank updates) as before."""
        K0, pr = self._K, self._products
        # (K_c, its products, |K_c| and its diagonal are kept or dropped together)
        if (K0 is None or pr is None or R.shape != K0.shape or not R.has_canonical_format
                or not (_same_memory(R.indptr, K0.indptr)
                        and _same_memory(R.indices, K0.indices))):
            return None
        changed = np.flatnonzero(R.data.view(np.uint64) != K0.data.view(np.uint64))
        if not len(changed):  # the same coarse matrix (as _same_matrix says)
            self.n_reuses += 1
            return self._K, self._Ac, self._KP
        if len(changed) > CHANGED_MAX * len(R.data):
            return None
        self.n_factorisations += 1
        K0.data[changed] = R.data[changed]
        pr.refresh(K0, changed, self._KP, self._Ac)
        self._absKc.data[changed] = np.abs(K0.data[changed])
        self.n_refreshed += 1
        return self._finish(K0, self._KP, self._Ac, changed)

    def _finish(self, Kc, KP, Ac, changed):
        """The rest of :meth:`_prepare` for a new ``K_c`` (``self._K``) and its products:
        the singular coarse unknown's check, ``max K_ii``, ``|K_c|`` (when not kept) and
        the coarse factors. ``changed``: the entries where K_c was made in place (its
        diagonal kept there), None for a K_c formed anew. If any of it fails, nothing of
        this K_c is kept (it may have been made in place): the next K is prepared anew."""
        try:
            return self._finish_checked(Kc, KP, Ac, changed)
        except BaseException:
            self._K = self._Ac = self._KP = self._absKc = self._dc = None
            raise

    def _finish_checked(self, Kc, KP, Ac, changed):
        if changed is None:
            self._dc = Kc.diagonal()
        else:
            self._products.diagonal(Kc, changed, self._dc)
        diag = self._dc if self._S is None else self._dc + self._S_diag
        # a coarse unknown whose stiffness is what cancellation leaves of its terms is a
        # free rigid mode (the equilibration of the coarse factorisation would hide it: it
        # scales every diagonal to 1); the terms' scale: sum_i P_ij^2 |K_ii|
        ref = self._P2T @ np.abs(diag)
        self._diag_max = float(np.abs(diag).max(initial=0.0))
        d = np.abs(Ac.diagonal())
        bad = d <= COARSE_RATIO_MIN * ref
        if np.any(bad):
            j = int(np.argmax(bad))
            raise SingularTangentError(
                f"singular tangent (two-level: coarse unknown {j} of {len(d)} has stiffness "
                f"{d[j]:.2e}, {d[j] / ref[j] if ref[j] else 0.0:.1e} of its scale: a free "
                "rigid-body mode): " + _SINGULAR_HINT)
        self._Ac, self._KP = Ac, KP
        if self._absKc is None:
            # the backward error's scale (with |S|); abs() would copy the index arrays too
            Kk = self._K
            self._absKc = sp.csr_matrix((np.abs(Kk.data), Kk.indices, Kk.indptr),
                                        shape=Kk.shape)
        self._coarse_solve = self._coarse.factors(Ac)
        return self._K, Ac, KP

    def _cycle(self, Kc, Ac, KP, v):
        """The two-level cycle applied to v: ``(z, K z)`` with ``z ~ K^-1 v`` (one product
        with K: the smoother's; the coarse correction's ``K P c`` is ``KP c``)."""
        c = self._coarse_solve(self.PT @ v)
        KPc = KP @ c
        s = self._smooth(v - KPc)
        return self.P @ c + s, KPc + self._mul(Kc, s)

    def solve_bordered(self, K, q, c, d, f, h, atol=None):
        """``(x, t)`` solving the bordered system of path following

            [K    q] [x]   [f]
            [c^T  d] [t] = [h]

        by one GMRES run on it, or None (then the caller solves ``K [a b] = [f -q]`` and
        eliminates ``t``: its two columns cost two GMRES runs). The preconditioner is the
        block factorisation of the bordered matrix with the two-level cycle ``M`` for
        ``K^-1``: ``w = M q`` once (one cycle), ``s = d - c.w``; then per iteration ``z_1 =
        M v_1``, ``z_2 = (v_2 - c.z_1) / s``, ``z_1 -= w z_2``: one cycle, as a column of
        :meth:`solve`, so the bordered system takes about as many iterations as one column
        (the border is a rank-two change of a preconditioned operator close to I). The
        border is scaled to the size of K (its row by ``max K_ii / max |c|``, ``t`` by
        ``max |q| / max K_ii``) so that the normwise backward error weighs it as a row of K.
        None also when ``s`` is 0 or not finite, or when GMRES does not reach ETA_ACCEPT
        (then the caller's two columns, with :meth:`solve`'s direct fallback).

        ``atol = (a_f, a_h)``: an inexact Newton's tolerances (newton.LINEAR_FORCING), GMRES
        may stop once ``|K x + q t - f| <= a_f`` and ``|c.x + d t - h| <= a_h`` (as one
        norm of the scaled system: the smaller of ``a_f`` and ``a_h`` times the row's
        scale), before the backward error reaches round-off."""
        q = np.asarray(q, dtype=float)
        c = np.asarray(c, dtype=float)
        f = np.asarray(f, dtype=float)
        if not isinstance(K, SplitMatrix):
            K = sp.csr_matrix(K, dtype=float)
        n = self.space.n
        if K.shape[0] != n or q.shape != (n,) or c.shape != (n,) or f.shape != (n,):
            raise ValueError("two-level solver: a bordered system of the wrong size")
        Kc, Ac, KP = self._prepare(K)
        qmax, cmax, kmax = float(np.abs(q).max(initial=0.0)), float(np.abs(c).max(
            initial=0.0)), self._diag_max
        if not (qmax > 0.0 and cmax > 0.0 and kmax > 0.0 and np.isfinite(qmax * cmax * kmax)):
            return None
        alpha, beta = kmax / cmax, kmax / qmax  # row and column scaling of the border
        qs, cs, ds = beta * q, alpha * c, alpha * beta * float(d)

        def cycle(v):
            return self._cycle(Kc, Ac, KP, v)

        w, Kw = cycle(qs)
        sch = ds - float(cs @ w)
        if not np.isfinite(sch) or sch == 0.0:
            return None

        def apply(v):
            z1, Kz1 = cycle(v[:n])
            z2 = (v[n] - float(cs @ z1)) / sch
            z1 = z1 - w * z2
            Az = np.empty(n + 1)
            Az[:n] = Kz1 - Kw * z2 + qs * z2
            Az[n] = float(cs @ z1) + ds * z2
            z = np.empty(n + 1)
            z[:n], z[n] = z1, z2
            return z, Az

        def mul(x):
            y = np.empty(n + 1)
            y[:n] = self._mul(Kc, x[:n]) + qs * x[n]
            y[n] = float(cs @ x[:n]) + ds * x[n]
            return y

        aq, ac = np.abs(qs), np.abs(cs)

        def scale(x):
            ax, at = np.abs(x[:n]), abs(float(x[n]))
            y = self._abs_mul(ax) + aq * at
            yn = float(ac @ ax) + abs(ds) * at
            return float(np.sqrt(float(y @ y) + yn * yn))

        b = np.empty(n + 1)
        b[:n], b[n] = f, alpha * float(h)
        tol = 0.0 if atol is None else min(float(atol[0]), alpha * float(atol[1]))
        x, eta, k, used, met = krylov.refined(apply, mul, scale, b, MAX_ITERATIONS,
                                              MAX_RESTARTS, ETA_ACCEPT, atol=tol)
        self.n_restarts += used
        self.iterations = (self.iterations + [k + 1])[-50:]  # + the cycle for w
        self.n_bordered += 1
        if not (met and np.all(np.isfinite(x))):
            log.info("two-level solver: bordered system at backward error %.2e after %d "
                     "iterations; solving its two columns", float(eta), k)
            self.n_bordered_fallbacks += 1
            return None
        self.fill = self._coarse.fill
        return x[:n], beta * float(x[n])

    def solve(self, K, b, atol=None):
        """``K^-1 b`` (columns of b one at a time), to round-off or, with ``atol`` (an
        inexact Newton's tolerance: newton.LINEAR_FORCING), until ``|K x - b| <= atol``
        per column; solved directly where GMRES reaches neither."""
        b = np.asarray(b, dtype=float)
        if b.size == 0:
            return b.copy()
        if not isinstance(K, SplitMatrix):
            K = sp.csr_matrix(K, dtype=float)
        if K.shape[0] != self.space.n:
            raise ValueError(f"two-level solver: a system of {K.shape[0]} unknowns for a "
                             f"coarse space of {self.space.n}")
        Kc, Ac, KP = self._prepare(K)
        B = b.reshape(b.shape[0], -1)
        X = np.zeros_like(B)
        eta = np.full(B.shape[1], np.inf)
        met = np.zeros(B.shape[1], dtype=bool)
        it = 0
        # column by column: scipy's product of a sparse matrix with a block of two vectors
        # costs 3.5 x one product (measured, 65000 unknowns), not 2 x
        for c in range(B.shape[1]):
            X[:, c], eta[c], k, used, met[c] = krylov.refined(
                lambda v: self._cycle(Kc, Ac, KP, v), lambda x: self._mul(Kc, x),
                self._scale, B[:, c], MAX_ITERATIONS, MAX_RESTARTS, ETA_ACCEPT,
                atol=0.0 if atol is None else float(atol))
            self.n_restarts += used
            it = max(it, k)
        x = X.reshape(b.shape)
        self.iterations = (self.iterations + [it])[-50:]
        if np.all(met) and np.all(np.isfinite(x)):
            self.fill = self._coarse.fill
            return x
        self.n_fallbacks += 1
        log.info("two-level solver: backward error %.2e after %d iterations; solving "
                 "directly", float(np.max(eta)), it)
        if self._direct is None:
            self._direct = DirectSolver("auto")
        x = self._direct.solve(K.tocsr().tocsc(), b)
        if not np.all(np.isfinite(x)):  # pragma: no cover - DirectSolver checks already
            raise SingularTangentError("singular tangent (non-finite solution)")
        return x
