"""A two-level solver for assemblies of stiff deformable bodies: rigid-body modes as the
coarse space, each body's own stiffness as the smoother.

The Newton system of condensed disks is ``K = blockdiag(S_i) + K_c``: the disks'
condensed stiffnesses, constant, and the contacts between them. The grains are much
stiffer than their contacts, so the error of any approximation splits into a part that
moves each disk rigidly, which only the contacts resist (the *coarse* problem: the rigid
model's tangent ``P^T K P``, 3 unknowns per disk), and a deformation of each disk, which
its own ``S_i`` resists almost alone (the *smoother*: ``S_i`` with its rigid modes pinned,
inverted once per template). One iteration is the symmetric two-level cycle

    y  = P Ac^-1 P^T r              (coarse)
    y += B^-1 (r - K y)             (smoother, block by block)
    y += P Ac^-1 P^T (r - K y)      (coarse again)

applied to the residual of ``K x = b`` (preconditioned Richardson). Measured on the
1250-disk macro specimen (65000 unknowns): the residual falls by ~1e-3 per iteration, to
round-off (relative 3e-12, as the direct solve) in 5 iterations.

The coarse matrix is factorised with :class:`DirectSolver` ("auto": its ordering is kept,
and its factorisation reused for a bit-identical ``K``). A singular coarse matrix (a free
rigid mode) raises :class:`SingularTangentError` as the direct solve would. If the
iteration does not reach ``ACCEPT`` (e.g. a contact so stiff or so soft that the
splitting no longer holds) the system is solved directly instead and ``n_fallbacks``
counts it.

This module sees matrices and index arrays only; :meth:`Scene.coarse_space` builds them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from fem_contact.errors import SingularTangentError
from fem_contact.kernels.newton import _SINGULAR_HINT, DirectSolver

log = logging.getLogger(__name__)

# Stop, per right-hand side, when the normwise backward error
#     eta = |K x - b| / (| |K| |x| | + |b|)
# is at most ETA_STOP (round-off: the direct solve of the macro specimen gives 1.3e-16 for
# its residual and for a unit load alike, while their relative residuals |K x - b| / |b|
# are 3.6e-12 and 4.4e-8: the latter depends on the load, eta does not), or when an
# iteration no longer halves the largest eta; accept if eta is at most ETA_ACCEPT, else
# solve directly.
ETA_STOP = 1e-15
ETA_ACCEPT = 1e-13
MAX_ITERATIONS = 30


# a coarse diagonal (P^T K P)_jj at most this fraction of sum_i P_ij^2 |K_ii| is singular.
# Measured on 4 x 8 condensed disks: every disk floating (the disks' stiffness alone)
# gives at most 1.6e-16 (round-off of the rigid modes in S); each disk held only by
# springs of 1e-8 K_ii on two nodes at least 8e-10; the macro case's tangent at least
# 1.1e-5.
COARSE_RATIO_MIN = 1e-13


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

    @property
    def n(self) -> int:
        return self.P.shape[0]


class TwoLevelSolver:
    """Solves ``K x = b`` by the two-level iteration of the module doc; the interface of
    :class:`DirectSolver` (``solve``, ``ordering``, ``forget``, ``release``, counters)."""

    method = "two_level"

    def __init__(self, space: CoarseSpace):
        self.space = space
        self.P = space.P.tocsr()
        self.PT = self.P.T.tocsr()
        self._P2T = self.P.multiply(self.P).T.tocsr()
        self._coarse = DirectSolver("auto")
        self._direct = None  # for the fallback, made on first use
        self._K = None  # the last matrix whose coarse matrix was formed
        self._Ac = None
        self.n_factorisations = 0
        self.n_reuses = 0
        self.n_fallbacks = 0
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
        self._K = None
        self._Ac = None
        if self._direct is not None:
            self._direct.forget()

    def release(self) -> None:
        self.forget()

    # -- the iteration
    def _smooth(self, r):
        out = np.zeros_like(r)
        for idx, Binv in self.space.blocks:
            # (copies, d[, k]) <- B_inv (d, d) applied copy by copy
            out[idx] = r[idx] @ Binv.T if r.ndim == 1 else np.matmul(Binv, r[idx])
        return out

    def _prepare(self, K):
        """``(Ac, KP)``: the coarse matrix of K and ``K P``, formed again only for a new K."""
        from fem_contact.kernels.newton import _same_matrix

        if self._K is not None and _same_matrix(K, self._K):
            self.n_reuses += 1
            return self._Ac, self._KP
        self.n_factorisations += 1
        KP = (K @ self.P).tocsr()
        Ac = (self.PT @ KP).tocsc()
        # a coarse unknown whose stiffness is what cancellation leaves of its terms is a
        # free rigid mode (the equilibration of the coarse factorisation would hide it: it
        # scales every diagonal to 1); the terms' scale: sum_i P_ij^2 |K_ii|
        ref = self._P2T @ np.abs(K.diagonal())
        d = np.abs(Ac.diagonal())
        bad = d <= COARSE_RATIO_MIN * ref
        if np.any(bad):
            j = int(np.argmax(bad))
            raise SingularTangentError(
                f"singular tangent (two-level: coarse unknown {j} of {len(d)} has stiffness "
                f"{d[j]:.2e}, {d[j] / ref[j] if ref[j] else 0.0:.1e} of its scale: a free "
                "rigid-body mode): " + _SINGULAR_HINT)
        self._K, self._Ac, self._KP = K.copy(), Ac, KP
        return Ac, KP

    @staticmethod
    def _norms(a):
        return np.linalg.norm(a.reshape(a.shape[0], -1), axis=0)

    def solve(self, K, b):
        b = np.asarray(b, dtype=float)
        if b.size == 0:
            return b.copy()
        K = sp.csr_matrix(K, dtype=float)
        if K.shape[0] != self.space.n:
            raise ValueError(f"two-level solver: a system of {K.shape[0]} unknowns for a "
                             f"coarse space of {self.space.n}")
        Ac, KP = self._prepare(K)
        nb = self._norms(b)
        x = np.zeros_like(b)
        r = b.copy()  # b - K x, updated as x is (K P z is KP z: no pass over K)
        eta = np.ones(1)
        den = None
        it = 0
        for it in range(1, MAX_ITERATIONS + 1):
            z = self._coarse.solve(Ac, self.PT @ r)
            y = self.P @ z
            r = r - KP @ z
            s = self._smooth(r)
            y += s
            r -= K @ s
            z = self._coarse.solve(Ac, self.PT @ r)
            y += self.P @ z
            r -= KP @ z
            x += y
            if den is None:  # |K| |x| hardly changes after the first iteration (1e-3)
                den = self._norms(abs(K) @ np.abs(x)) + nb
                den[den == 0.0] = 1.0
            prev = eta.max()
            eta = self._norms(r) / den
            if not np.all(np.isfinite(eta)) or eta.max() <= ETA_STOP or eta.max() > 0.5 * prev:
                break
        if np.all(np.isfinite(x)):  # the backward error of the result, from scratch
            den = self._norms(abs(K) @ np.abs(x)) + nb
            den[den == 0.0] = 1.0
            eta = self._norms(b - K @ x) / den
        self.iterations = (self.iterations + [it])[-50:]
        if np.all(np.isfinite(eta)) and eta.max() <= ETA_ACCEPT and np.all(np.isfinite(x)):
            self.fill = self._coarse.fill
            return x
        self.n_fallbacks += 1
        log.info("two-level solver: backward error %.2e after %d iterations; solving "
                 "directly", float(np.max(eta)), it)
        if self._direct is None:
            self._direct = DirectSolver("auto")
        x = self._direct.solve(K.tocsc(), b)
        if not np.all(np.isfinite(x)):  # pragma: no cover - DirectSolver checks already
            raise SingularTangentError("singular tangent (non-finite solution)")
        return x
