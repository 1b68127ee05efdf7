"""Full Newton on a consistent tangent, with line search; sees only callbacks.

``fun(u, tangent)`` returns ``(R, K, info)``: the residual (n,), the tangent (sparse (n, n)
or None when ``tangent=False``) and a dict that may carry ``failed`` (a local return mapping
failed: the step must be cut back) and ``changes`` (contact-state changes, for logging).

Convergence (all on the free unknowns):

* residual: ``|R| <= max(rtol * ref, atol)``, ``ref`` the larger of the caller's reference
  force norm and the current force scale ``info["force_scale"]`` (the norm of the reaction
  forces at the iterate); without a force scale, the first residual of the step. (The first
  residual is a poor scale with stiff penalties: a prescribed jump makes it orders of
  magnitude larger than the forces in the converged state.)
* energy: ``|du . R| <= etol * |du_0 . R_0|``, the energy norm of the first correction.

Both must hold. The line search is a backtracking on ``|R|`` (it does not need a positive
definite tangent, so it works on softening branches), used only when the full step does not
reduce the residual.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem_contact.errors import SingularTangentError
from fem_contact.kernels import dense_jit, triangular_jit

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NewtonOptions:
    max_iterations: int = 25
    rtol: float = 1e-8
    atol: float = 1e-10
    etol: float = 1e-16
    line_search: bool = True
    ls_max: int = 8
    ls_beta: float = 1e-4
    # stop an attempt that stagnates (e.g. a cycling active set): from iteration
    # stall_after on, when the last stall_window residuals are no better than half the
    # best one before them, so that the stepper cuts back instead of iterating on
    stall_after: int = 10
    stall_window: int = 5
    # stop an attempt earlier when in ls_stall consecutive iterations the line search
    # found no step longer than ls_stall_alpha and no contact changed its state (the
    # iterate sits among the kinks of many yielding contacts: a smaller load step is what
    # helps, measured on the macro lattice); 0: off
    ls_stall: int = 0
    ls_stall_alpha: float = 1.0 / 16.0
    # with ls_stall on: stop a line search that has found no trial below the start by
    # ls_stall_alpha (see _ls_hopeless); off by default: measured, it saves a quarter of
    # the residual evaluations of the macro compression but makes the macro tension case
    # stall at its peak
    ls_giveup: bool = False
    linear_solver: str = "auto"
    # low-rank updates of kept SuperLU factors (DirectSolver._updated) in a run's solver;
    # false: factorise every new matrix (solver.low_rank_updates)
    low_rank: bool = True


@dataclass
class NewtonResult:
    u: np.ndarray
    converged: bool
    iterations: int
    reason: str
    rows: list[dict] = field(default_factory=list)
    info: dict = field(default_factory=dict)


class SplitMatrix:
    """A matrix kept as ``bodies + rest`` (CSR each, the same shape): a tangent in parts
    (``Scene.residual(..., parts=True)``) and its free block (the stepper's). The
    two-level solver uses the parts (its smoother is the bodies' stiffness); every other
    solver takes :meth:`tocsr`.

    ``rest`` may be given as a callable that makes it when it is first asked for, and
    ``blocks`` as a callable ``(free, fixed) -> (rest_ff, rest_fd)`` (or None) that makes
    the rest's blocks without the whole rest: the scene's tangent pattern does
    (TangentPattern.contact_blocks), so that the stepper's split of each tangent is not a
    gather of the whole rest (:meth:`rest_blocks`)."""

    def __init__(self, bodies, rest, blocks=None):
        if callable(rest):
            self._rest, self._make_rest = None, rest
        else:
            if bodies.shape != rest.shape:
                raise ValueError(f"SplitMatrix: parts of shapes {bodies.shape} and "
                                 f"{rest.shape}")
            self._rest, self._make_rest = rest, None
        self.bodies = bodies
        self._blocks = blocks
        self._whole = None

    @property
    def rest(self):
        if self._rest is None:
            self._rest = self._make_rest()
            self._make_rest = None
        return self._rest

    @property
    def shape(self):
        return self.bodies.shape

    def rest_blocks(self, free, fixed):
        """``(rest[free][:, free], rest[free][:, fixed])`` made without the whole rest
        where the maker offers them, else None."""
        return None if self._blocks is None else self._blocks(free, fixed)

    def tocsr(self):
        """The sum (formed once)."""
        if self._whole is None:
            self._whole = (self.bodies + self.rest).tocsr()
        return self._whole

    def tocsc(self):
        return self.tocsr().tocsc()

    def __matmul__(self, x):
        return self.bodies @ x + self.rest @ x


def block_maps(indptr, indices, shape, free, fixed):
    """The blocks ``K[free][:, free]`` and ``K[free][:, fixed]`` of a CSR pattern (canonical)
    as maps of its entries: ``(pos, indices, indptr, shape)`` per block, the block's data
    being ``K.data[pos]`` (canonical CSR each)."""
    nnz = len(indices)
    # the blocks of a matrix whose values are the entries' positions (+1: no explicit zero
    # can be lost)
    P = sp.csr_matrix((np.arange(1, nnz + 1, dtype=float), indices, indptr), shape=shape)
    rows = P[free]
    out = []
    for B in (rows[:, free], rows[:, fixed]):
        B.sum_duplicates()  # canonical (sorted; no duplicates: positions are unique)
        out.append((B.data.astype(np.int64) - 1, B.indices, B.indptr, B.shape))
    return out


def _nested_dissection(K):
    """METIS nested-dissection ordering of the symmetrised graph of K, or None."""
    try:
        import pymetis
    except ImportError:  # pragma: no cover - pymetis is a dependency; fall back anyway
        return None
    A = (abs(K) + abs(K.T)).tocsr()
    A.setdiag(0)
    A.eliminate_zeros()
    perm, _ = pymetis.nested_dissection(pymetis.CSRAdjacency(A.indptr, A.indices))
    return np.asarray(perm, dtype=np.int64)


# SuperLU's threshold for keeping a diagonal pivot ("auto"): an off-diagonal pivot is
# taken only where the diagonal is below this fraction of its column's largest entry
DIAG_PIVOT_THRESH = 0.01


def _equilibrated(A):
    """``(D A D, s)`` with ``D = diag(s)``, ``s = 1 / sqrt(|diag A|)`` (1 where the diagonal
    is 0): the symmetric diagonal scaling that puts every unknown on one scale before the
    factorisation (CSC in, CSC out). Unknowns of different units are the reason: a rigid
    disk's rotation has a diagonal ~k R^2 against ~k for its translations (1e-7 apart for
    R = 0.5 mm), and its coupling entries ~k R are larger than its own diagonal, so that
    threshold pivoting leaves the diagonal and the fill grows (measured on the 1250-disk
    rigid specimen: 988,639 entries in L + U and 140 ms per factorisation unscaled, 266,998
    and 23 ms scaled, no off-diagonal pivot). Solve ``A x = b`` as
    ``x = s * solve(D A D, s * b)``."""
    d = np.abs(A.diagonal())
    s = np.ones_like(d)
    pos = d > 0
    s[pos] = 1.0 / np.sqrt(d[pos])
    A = A.copy()
    # stored zeros are structure to SuperLU, and fill: the tangent pattern keeps the
    # contact entries that are zero (a bond's frame has zero components; measured on
    # 6 x 12 full P2 disks: 2.7 s per factorisation with them, 0.75 s without)
    A.eliminate_zeros()
    A.data *= s[A.indices] * np.repeat(s, np.diff(A.indptr))
    return A, s


PIVOT_RATIO_MIN = 1e-10
# the methods without SuperLU's pivot check: a solution whose relative residual
# |K x - b| / |b| exceeds this is taken as the solve of a singular tangent
RESIDUAL_MAX = 1e-8
LINEAR_SOLVERS = ("auto", "superlu", "umfpack", "pardiso")
_SINGULAR_HINT = ("a rigid-body mode is free; a body without Dirichlet conditions needs "
                  "closed contacts or bonds, or solver.stabilisation > 0")


class LinearSolverUnavailable(ImportError):
    """An optional linear solver was asked for but its package cannot be imported."""


def _check_pivots(lu, U=None):
    """SuperLU factorises an exactly singular matrix without complaint once round-off has
    touched it (a free rigid-body mode gives a pivot of eps |K|), and the solve returns a
    huge, meaningless correction. A pivot below PIVOT_RATIO_MIN of the largest is taken as
    singular. Measured on the equilibrated matrices of "auto" (every hard case and variant,
    `fem-contact bench hard`): the floating disk without stabilisation gives 7e-14, the
    smallest legitimate ratio is 9e-7 (the same disk with 1e-8 stabilising springs against
    a 1e13 Pa/m penalty), the 1e21 Pa/m penalty 5e-6. (Unscaled, as "superlu" factorises,
    they were 1e-20 and 1e-12.)"""
    d = np.abs((lu.U if U is None else U).diagonal())
    if d.size and d.min() < PIVOT_RATIO_MIN * d.max():
        raise SingularTangentError(
            f"singular tangent (smallest pivot {d.min():.2e} of the largest {d.max():.2e}): "
            + _SINGULAR_HINT)


def _check_residual(K, x, b, method):
    """The singularity check of the methods without SuperLU's pivots: the solution must be
    finite, with a relative residual (per right-hand side) of at most RESIDUAL_MAX. A free
    rigid mode gives a residual of the order of b's component along it."""
    if not np.all(np.isfinite(x)):
        raise SingularTangentError(f"singular tangent ({method}: non-finite solution): "
                                   + _SINGULAR_HINT)
    r = (K @ x - b).reshape(b.shape[0], -1)
    rn = np.linalg.norm(r, axis=0)
    bn = np.linalg.norm(b.reshape(b.shape[0], -1), axis=0)
    bad = rn > RESIDUAL_MAX * bn
    if np.any(bad):
        j = int(np.argmax(bad))
        raise SingularTangentError(
            f"singular tangent ({method}: relative residual "
            f"{rn[j] / max(bn[j], 1e-300):.2e} > {RESIDUAL_MAX:.0e}): " + _SINGULAR_HINT)


def _import_optional(method):
    """The package of an optional method, or LinearSolverUnavailable saying what to do."""
    try:
        if method == "pardiso":
            import pypardiso  # loads MKL's mkl_rt: ImportError without it too

            return pypardiso
        import scikits.umfpack

        return scikits.umfpack
    except ImportError as exc:
        dist, hint = {
            "pardiso": ("pypardiso", "pip install fem_contact[fast]"),
            "umfpack": ("scikit-umfpack", "pip install scikit-umfpack (it builds against "
                        "SuiteSparse: needs swig and the UMFPACK headers)")}[method]
        raise LinearSolverUnavailable(
            f"linear solver {method!r} (solver.linear_solver) needs the package {dist!r}, "
            f"which cannot be imported ({exc}): {hint}; or use \"auto\"") from exc


class _Pattern:
    """The sparsity pattern of a CSC matrix (its own copy)."""

    def __init__(self, A):
        self.shape, self.nnz = A.shape, A.nnz
        self.indptr, self.indices = A.indptr.copy(), A.indices.copy()


def _same_pattern(a, b) -> bool:
    return (b is not None and a.shape == b.shape and a.nnz == b.nnz
            and np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices))


def _same_memory(a, b) -> bool:
    """Whether arrays a and b are views of the same memory (scipy keeps a view of the
    index arrays it is given, not the arrays themselves). ``a`` is kept alive by the
    caller, so no other array can have its address."""
    return (a.shape == b.shape and a.dtype == b.dtype
            and a.__array_interface__["data"][0] == b.__array_interface__["data"][0])


def _same_matrix(a, b) -> bool:
    """The same compressed arrays (both CSC, or both CSR) bit for bit: pattern and values
    (-0.0 is not 0.0 here)."""
    return (_same_pattern(a, b)
            and np.array_equal(a.data.view(np.uint64), b.data.view(np.uint64)))


class _Pardiso:
    """MKL PARDISO through one pypardiso solver, with the phases chosen here: analysis +
    factorisation (12) for a new pattern, factorisation alone (22) for new values on the
    analysed pattern, then solves (33) with those factors.

    pypardiso's own ``solve(A, b)`` picks the phase itself: it compares A with the matrix
    last given to ``factorize()`` (its arrays, or their SHA-1 above 5e7 nonzeros), and a
    matrix that differs is analysed, factorised and solved, but not kept as the factorised
    one, so that the next solve with the *old* matrix would use the new factors. Calling
    the phases here avoids that; pypardiso's ``_check_A`` (CSC: MKL's transposed solve;
    sorted indices) is repeated before every call, since MKL resets that flag (iparm 12).
    Without those private methods (another pypardiso) the public calls are used: every new
    matrix goes to ``factorize()`` (phase 12) before ``solve()``."""

    def __init__(self, lib):
        self.ps = lib.PyPardisoSolver()
        self.error = lib.pardiso_wrapper.PyPardisoError
        self.private = all(hasattr(self.ps, a) for a in ("_check_A", "_check_b",
                                                         "_call_pardiso"))
        self.pattern = None  # the analysed pattern (phase 12)

    def _call(self, A, b, phase):
        self.ps._check_A(A)
        self.ps.set_phase(phase)
        return self.ps._call_pardiso(A, b)

    def factorise(self, A) -> int:
        """Factorise A (CSC, kept unchanged by the caller); returns the number of perturbed
        pivots (MKL replaces a pivot below 1e-13 of the scaled matrix's norm)."""
        if not self.private:
            self.ps.factorize(A)
        elif _same_pattern(A, self.pattern):
            self._call(A, np.zeros((A.shape[0], 1), order="F"), 22)
        else:
            self.pattern = None
            self._call(A, np.zeros((A.shape[0], 1), order="F"), 12)
            self.pattern = _Pattern(A)
        return int(self.ps.get_iparm(14))

    def solve(self, A, b):
        if not self.private:
            return self.ps.solve(A, b)
        return self._call(A, self.ps._check_b(A, b), 33)

    def free(self):
        self.pattern = None
        self.ps.free_memory(everything=True)


# low-rank updates of kept factors (DirectSolver._updated): at most this many unknowns in
# the difference and this many kept columns of K0^-1 (a column costs a solve, ~0.35 ms
# against ~11 ms for a factorisation of the 1250-disk rigid tangent: `fem-contact bench
# updates`; refusing updates that need more than 32 new columns was measured slower, 765
# against 278 factorisations in the 1250-disk compression), and this relative residual per
# solve (an inexact Newton step: the next residual is within 1e-9 of the current one of
# the exact step's; the updates refused in that run had residuals of 6e-3 to 1e3, the
# others below 1e-10)
UPDATE_MAX = 200
UPDATE_COLUMNS_MAX = 600
UPDATE_RESIDUAL_MAX = 1e-9
# the columns of K0^-1 computed for one kept factorisation may cost at most this many
# factorisations (DirectSolver._factor_cost single solves each) per matrix its updates
# answer, this one included: an update must pay for its columns with the factorisations
# saved (the micro compression's updates each needed the 164 columns of a new step: 210 ms
# against a 23 ms factorisation). Measured on the 1250-disk rigid compression, one run
# each: budget 1: 940 factorisations and 538 updates, linear solve 13.7 s; 4: 265 and 1207,
# 9.6 s; none: 252 and 1219, 10.8 s; no updates: 1453 factorisations, 16.5 s
UPDATE_BUDGET = 4.0
# kept factors are carried across steps (DirectSolver.begin_step) when their matrix has at
# most this many entries: it is saved in every checkpoint (12 bytes an entry: 0.7 MB for
# the 1250-disk rigid specimen's 55k). Measured on its compression: 265 -> 8
# factorisations, 1207 -> 1520 updates, linear solve 15.7 -> 13.0 s, the curve to 4e-11
KEEP_ENTRIES_MAX = 300_000


_THREADS = None


def _one_blas_thread():
    """A context in which the BLAS libraries (numpy's and scipy's OpenBLAS, which SuperLU
    calls) use one thread: threadpoolctl's controller, made once (its scan of the loaded
    libraries costs ~1.6 ms; a limit then ~30 us)."""
    global _THREADS
    if _THREADS is None:
        from threadpoolctl import ThreadpoolController
        _THREADS = ThreadpoolController()
    return _THREADS.limit(limits=1, user_api="blas")


def blas_on_one_thread():
    """A context for a whole run in which OpenBLAS and BLIS (numpy's and scipy's BLAS) use
    one thread, so that its results do not depend on the machine's core count: their calls
    above a size split the work between threads and round by the split (measured: the 1250
    condensed disks' history differed at 5e-11 of the peak stress between 1 and 2 threads,
    from the first path step on: the two-level solver's products and Gram-Schmidt go
    through BLAS; and its whole compression, back to back: linear solve 254.5 s on two
    threads, 200.1 s on one). MKL is left alone, so that PARDISO keeps its threads
    (:func:`_one_blas_thread`, around the block solves only, holds MKL too); the compiled
    kernels (numba) are serial."""
    from threadpoolctl import ThreadpoolController
    return ThreadpoolController().select(internal_api=["openblas", "blis"]).limit(limits=1)


class _Columns:
    """Columns of ``K0^-1`` (``solve``: b -> K0^-1 b with K0's factors) for the unknowns
    asked so far, computed once each, in blocks; stored as rows of ``ZT`` (capacity doubled
    as needed), which the low-rank updates read in place through :meth:`rows`."""

    def __init__(self, solve, n):
        self.solve, self.n = solve, n
        self.where = np.full(n, -1, dtype=np.int64)  # unknown -> row of self.ZT
        self.ZT = np.empty((0, n))
        self.k = 0  # rows in use

    def rows(self, S):
        """The rows of ``self.ZT`` that hold ``(K0^-1 P_S)^T`` (the columns of the unknowns
        ``S``, the new ones computed now), or None above UPDATE_COLUMNS_MAX."""
        new = S[self.where[S] < 0]
        if len(new):
            k = self.k
            if k + len(new) > UPDATE_COLUMNS_MAX:
                return None
            if k + len(new) > self.ZT.shape[0]:
                ZT = np.empty((min(max(2 * (k + len(new)), 64), UPDATE_COLUMNS_MAX), self.n))
                ZT[:k] = self.ZT[:k]
                self.ZT = ZT
            # one block solve: compiled loops over the factors (their rounding does not
            # depend on the thread count, as that of SuperLU's BLAS-3 calls on many
            # right-hand sides does: docs/linear_solvers.md) where the factors are
            # SuperLU's, else on one BLAS thread (measured on the 1250-disk rigid tangent:
            # 16 unit columns 10.0 ms with SuperLU's solve, 2.0 ms compiled)
            E = np.zeros((self.n, len(new)))
            E[new, np.arange(len(new))] = 1.0
            block = getattr(self.solve, "block", None)
            if block is not None:
                Z = block(E)
            else:
                with _one_blas_thread():
                    Z = self.solve(E)
            self.ZT[k:k + len(new)] = Z.T
            self.where[new] = np.arange(k, k + len(new))
            self.k = k + len(new)
        return self.where[S]


class DirectSolver:
    """Sparse direct solves of the Newton systems, ordering kept between calls.

    ``method``: ``"auto"`` (SuperLU on a METIS nested-dissection ordering, computed once for
    a given number of unknowns and reused: contact changes perturb the graph only a little),
    ``"superlu"`` (SuperLU with its own COLAMD ordering), ``"umfpack"`` (scikit-umfpack),
    ``"pardiso"`` (Intel MKL PARDISO through pypardiso: ``pip install fem_contact[fast]``;
    its analysis is kept while the sparsity pattern does not change). The optional packages
    are imported on construction; a missing one raises :class:`LinearSolverUnavailable`
    (an ImportError) saying what to install. Measured (``fem-contact bench solvers``,
    docs/linear_solvers.md): on the Hertz tangent (8k DOFs) COLAMD 90 ms per factorisation,
    nested dissection 41 ms (ordering 46 ms once).

    A singular tangent raises :class:`SingularTangentError` with every method: SuperLU by
    its pivots (PIVOT_RATIO_MIN), PARDISO by its perturbed pivots, and PARDISO and UMFPACK
    by the solution too (finite, relative residual at most RESIDUAL_MAX).

    Factorisation reuse: when ``K`` has bit for bit the pattern and the values of the last
    factorised matrix (as with rigid bodies and elastic contacts or bonds in bond frames,
    whose tangent does not depend on the displacements), the kept factorisation is used
    again: the same factors, so the same answer as a new factorisation. A value that
    differs in one bit is a new matrix. ``n_factorisations`` and ``n_reuses`` count both.
    """

    def __init__(self, method: str = "auto"):
        if method not in LINEAR_SOLVERS:
            raise ValueError(f"unknown linear solver {method!r}: one of "
                             f"{', '.join(map(repr, LINEAR_SOLVERS))}")
        self.method = method
        self._perm = None
        lib = _import_optional(method) if method in ("umfpack", "pardiso") else None
        self._umfpack = lib if method == "umfpack" else None
        self._pardiso = _Pardiso(lib) if method == "pardiso" else None
        self._K = None  # the last factorised matrix (CSC, own copy)
        # the same matrix by rows (own copy) when it came in as CSR, else None: a CSR
        # tangent is compared with it and updated from it without a conversion to CSC
        self._K_rows = None
        self._factor = None  # b -> x with its factors
        self._cols = None  # _Columns of K^-1 for low-rank updates of those factors
        # low-rank updates of the kept factors (see _updated): on for the SuperLU methods
        self.low_rank = method in ("auto", "superlu")
        self.n_factorisations = 0
        self.n_reuses = 0
        self.n_updates = 0  # solves answered by a low-rank update of the kept factors
        self.n_update_fallbacks = 0  # updates refused by their checks (then factorised)
        self._base_ok = False  # the kept factors may be updated (see begin_step)
        self._answered = 0  # matrices answered by updates of the kept factors
        self._factor_cost = 1.0  # a factorisation's cost in solves (see _superlu)
        # carry kept factors across step boundaries (begin_step), saved with the stepper's
        # state (state_dict): set by the stepper for its own solver
        self.keep_across_steps = False
        self.fill = 0  # entries of L + U of the last SuperLU factorisation

    @property
    def ordering(self) -> np.ndarray | None:
        """The fill-reducing ordering in use (``"auto"``), or None before the first solve;
        settable, so that a resumed run factorises exactly as the interrupted one did."""
        return self._perm

    @ordering.setter
    def ordering(self, perm) -> None:
        self._perm = None if perm is None else np.asarray(perm, dtype=np.int64)
        self.forget()  # the kept factors may be those of another ordering

    def forget(self) -> None:
        """Drop the kept factorisation: the next solve factorises (the ordering of "auto"
        and the analysis of "pardiso" are kept)."""
        self._K = None
        self._K_rows = None
        self._factor = None

    def begin_step(self) -> None:
        """A step boundary (where a run can be resumed). With ``keep_across_steps`` and
        kept factors that :meth:`state_dict` can save (of at most ``KEEP_ENTRIES_MAX``
        entries), nothing changes: they go on being updated, and a run resumed here starts
        from the same factors and columns (:meth:`load_state_dict`). Otherwise, from here
        on, update only factors made (or matched bit for bit) after this call, with columns
        of their inverse computed after it, so that a step's solves, its retries' too,
        depend on that step's matrices only, as those of a run resumed at its start do
        (factors matched bit for bit are those a new factorisation would give). The
        stepper calls it at the first attempt of every step."""
        if self._savable():
            return
        self._base_ok = False
        self._cols = None
        self._answered = 0

    def _savable(self) -> bool:
        """Kept factors that are carried across steps (see :meth:`begin_step`)."""
        return (self.keep_across_steps and self.low_rank and self._factor is not None
                and self._K is not None and self._K.nnz <= KEEP_ENTRIES_MAX
                and self.method in ("auto", "superlu"))

    def state_dict(self) -> dict | None:
        """What the solves after a step boundary depend on, beyond the ordering: the kept
        matrix K0 (its factors are made again from it, bit for bit the same), the unknowns
        whose columns of K0^-1 are kept (in their order; computed again, the same bits:
        each column of the compiled block solve is computed as if alone) and the update
        counters; None when the factors are not carried across steps (:meth:`begin_step`)."""
        if not self._savable():
            return None
        K = self._K
        cols = self._cols
        kept = np.zeros(0, dtype=np.int64)
        if cols is not None and cols.k:
            kept = np.flatnonzero(cols.where >= 0)
            kept = kept[np.argsort(cols.where[kept])]
        return {"data": K.data, "indices": K.indices, "indptr": K.indptr,
                "n": int(K.shape[0]), "columns": kept, "answered": int(self._answered),
                "base_ok": bool(self._base_ok)}

    def load_state_dict(self, st: dict | None) -> None:
        """Take back a :meth:`state_dict` (after the ordering): K0 factorised again, its
        kept columns computed again. None: no kept factors."""
        self.forget()
        self._cols = None
        self._answered = 0
        self._base_ok = False
        if st is None:
            return
        n = int(st["n"])
        K = sp.csc_matrix((np.asarray(st["data"], dtype=float),
                           np.asarray(st["indices"]), np.asarray(st["indptr"])), shape=(n, n))
        self._guarded(lambda: self._keep_factors(K))
        cols = np.asarray(st["columns"], dtype=np.int64)
        if cols.size:
            self._cols = _Columns(self._factor, n)
            self._cols.rows(cols)
        self._answered = int(st["answered"])
        self._base_ok = bool(st["base_ok"])

    def release(self) -> None:
        """Drop the kept factorisation, and PARDISO's analysis and memory (also done when
        the solver is deleted)."""
        self.forget()
        if self._pardiso is not None:
            try:
                self._pardiso.free()
            except Exception:  # pragma: no cover - e.g. at interpreter exit
                pass

    def __del__(self):
        if getattr(self, "_pardiso", None) is not None:
            self.release()

    def _superlu(self, A, perm=None, **options):
        """SuperLU on the equilibrated ``A`` (:func:`_equilibrated`; ``A[perm][:, perm]``
        when an ordering ``perm`` is given, factorised in that order), its pivots checked: a
        function b -> x for A. Records the factors' size in ``self.fill`` (entries of L +
        U). Its ``block`` attribute solves a block of many right-hand sides with the same
        factors in one compiled pass (:class:`~fem_contact.kernels.triangular_jit.
        FactorSolve`, made on first use; SuperLU's own solve goes column by column)."""
        Ap = A if perm is None else A[perm][:, perm].tocsc()
        As, s = _equilibrated(Ap)
        lu = spla.splu(As, **options)
        L, U = lu.L, lu.U  # each a copy of SuperLU's factors: made once here
        _check_pivots(lu, U)
        self.fill = int(L.nnz + U.nnz)
        # the factorisation's cost in single solves with its factors, for the budget of
        # the low-rank updates' columns (_updated): its multiply-adds (sum over pivots of
        # the entries below the pivot in L times those right of it in U) over twice the
        # entries of L + U. Measured, factorisation / solve times: 18.7 on the 1250-disk
        # rigid tangent (this estimate 15.8), 18.1 on the two FE disks of the micro
        # compression (19.2)
        below = np.diff(L.indptr) - 1
        right = np.bincount(U.indices, minlength=U.shape[0]) - 1
        ops = float(np.dot(below.astype(float), right.astype(float)))
        self._factor_cost = max(ops / (2.0 * max(self.fill, 1)), 1.0)
        blocks = []  # the FactorSolve, once made

        if perm is None:
            def solve(b):
                w = s if b.ndim == 1 else s[:, None]
                return w * lu.solve(w * b)
        else:
            def solve(b):
                w = s if b.ndim == 1 else s[:, None]
                x = np.empty_like(b)
                x[perm] = w * lu.solve(w * b[perm])
                return x

        def block(B):
            if not blocks:  # (L and U again from lu: the closure keeps no copy of them)
                blocks.append(triangular_jit.FactorSolve(lu, s, perm))
            return blocks[0](B)

        solve.block = block
        return solve

    def _factorise(self, K):
        """A function b -> x with the factors of K (CSC, not changed afterwards), after the
        method's singularity check of the factorisation."""
        if self.method == "auto":
            if self._perm is None or len(self._perm) != K.shape[0]:
                self._perm = _nested_dissection(K)
            p = self._perm
            if p is None:
                return self._superlu(K)
            return self._superlu(K, p, permc_spec="NATURAL",
                                 diag_pivot_thresh=DIAG_PIVOT_THRESH)
        if self.method == "superlu":
            return self._superlu(K)
        if self.method == "umfpack":
            lu = self._umfpack.splu(K)

            def solve_umfpack(b):
                x = lu.solve(b)
                _check_residual(K, x, b, "umfpack")
                return x

            return solve_umfpack
        if not np.diff(K.indptr).all():  # pypardiso refuses (MKL would crash)
            raise SingularTangentError("singular tangent (pardiso: an empty column): "
                                       + _SINGULAR_HINT)
        pa = self._pardiso
        n_perturbed = pa.factorise(K)
        if n_perturbed:
            raise SingularTangentError(
                f"singular tangent (pardiso: {n_perturbed} perturbed pivot(s)): "
                + _SINGULAR_HINT)

        def solve_pardiso(b):
            x = pa.solve(K, b)
            _check_residual(K, x, b, "pardiso")
            return x

        return solve_pardiso

    def _guarded(self, fn):
        """``fn()`` with the singular tangent's errors turned into SingularTangentError
        (the kept factors dropped): SuperLU's RuntimeError and rank warning, PARDISO's."""
        errors = (RuntimeError, spla.MatrixRankWarning)
        if self._pardiso is not None:
            errors += (self._pardiso.error,)
        with warnings.catch_warnings():
            warnings.simplefilter("error", spla.MatrixRankWarning)
            if self._umfpack is not None:
                # scikit-umfpack warns above an estimated condition number of 1e12 (the
                # Hertz penalty is far above) and zeroes the inf/nan of an exactly singular
                # solve: the residual check judges instead
                warnings.filterwarnings("ignore", module=r"scikits\.umfpack")
            try:
                return fn()
            except SingularTangentError:
                self.forget()
                raise
            except errors as exc:
                self.forget()
                raise SingularTangentError(f"singular tangent ({exc})") from exc

    def _keep_factors(self, Kk):
        """Factorise ``Kk`` (CSC, or canonical CSR converted here; kept unchanged) and keep
        its factors as the ones later matrices reuse or update; returns them (b -> x)."""
        self.forget()
        self.n_factorisations += 1
        rows = Kk if Kk.format == "csr" else None
        Kk = sp.csc_matrix(Kk) if rows is not None else Kk
        self._factor = self._factorise(Kk)
        self._K = Kk
        self._K_rows = rows
        self._base_ok = True
        self._cols = None  # columns of the previous factors' inverse: not these
        self._answered = 0
        return self._factor

    def _updated(self, K, own=False):
        """``b -> x`` for K by a low-rank update of the kept factors of ``K0``, or None
        (then K is factorised). K - K0 is nonzero only in the rows and columns of a few
        unknowns S (the contacts that changed state since K0: a median of 12 of 3750
        unknowns between consecutive tangents of the 1250-disk rigid compression), so that
        with ``Z = K0^-1 P`` (P: the columns of I on S; kept per unknown while K0 is) and
        ``D = (K - K0)[S, S]``, ``K x = b`` is ``x = y - Z w`` with ``y = K0^-1 b`` and the
        capacitance system ``(I + D Z[S]) w = D y[S]`` (Woodbury). Refused, so that K is
        factorised instead, when S has more than ``UPDATE_MAX`` unknowns, when the kept
        columns would exceed ``UPDATE_COLUMNS_MAX``, or when the capacitance matrix has a
        pivot below PIVOT_RATIO_MIN of its largest (det K = det K0 det C: a singular tangent
        is then caught by the factorisation's own check). Each solve is checked: a relative
        residual above ``UPDATE_RESIDUAL_MAX`` (an ill-conditioned capacitance matrix near
        a limit point) factorises K and solves again. ``own``: K is not shared with the
        caller, and is kept for that check without a copy. K is CSC, or CSR when the kept
        matrix is known by rows too (``_K_rows``): the changed entries are the same either
        way, and ``update_entries`` orders them alike (by row, then column)."""
        by_rows = K.format == "csr"
        K0 = self._K_rows if by_rows else self._K
        if _same_pattern(K, K0):  # the usual case: only values changed
            r, c, dv = dense_jit.changed_entries(K.data, K0.data, K.indices, K.indptr)
            if by_rows:  # (the kernel's rows are the stored indices: here columns)
                r, c = c, r
        else:
            D = (K - K0).tocoo()
            keep = D.data != 0
            r, c, dv = (D.row[keep].astype(np.int64), D.col[keep].astype(np.int64),
                        D.data[keep])
        if not len(dv):  # the same values (explicit zeros or -0.0 aside)
            return self._factor
        # S = union(r, c); D's entries at their positions in S, in CSR order (compiled:
        # np.union1d, two searchsorted and a lexsort were 0.14 s of the 1250-disk rigid
        # compression's 689 updates)
        S, ri, ci, dv = dense_jit.update_entries(r, c, dv, K.shape[0])
        if len(S) > UPDATE_MAX:
            return None
        if self._cols is None:
            self._cols = _Columns(self._factor, K.shape[0])
        cols = self._cols
        n_new = int(np.count_nonzero(cols.where[S] < 0))
        if cols.k + n_new > UPDATE_BUDGET * self._factor_cost * (1 + self._answered):
            # the columns would cost more than the factorisations the updates of these
            # factors have saved (and this one would): factorise
            return None
        rows = cols.rows(S)
        if rows is None:
            return None
        ZT = cols.ZT  # its rows ``rows`` are K0^-1's columns for S (not gathered)
        # the dense part without BLAS: its rounding would depend on the thread count
        # (kernels/dense_jit.py); D = (K - K0)[S, S] by its entries in CSR order, with the
        # sums of scipy's CSR products (the same bits as a csr_matrix of them, without
        # making one: 1.1 s of the 1250-disk rigid compression's 1520 updates)
        C = dense_jit.capacitance(ri, ci, dv, ZT, rows, S)
        lu, piv = dense_jit.lu_factor(C)
        d = np.abs(np.diag(lu))
        if not np.all(np.isfinite(d)) or d.min() < PIVOT_RATIO_MIN * d.max():
            return None
        ref, Kk = self._factor, (K if own else K.copy())

        def solve(b):
            y = ref(b)
            # every column at once, ZT's kept rows read once (the path's two: R and q)
            x = dense_jit.update_solve(y.reshape(len(y), -1), S, ri, ci, dv, lu, piv, ZT,
                                       rows).reshape(y.shape)
            # |K x - b| / |b| per column, x finite (compiled, without temporaries: numpy's
            # product and norms were 0.28 ms of the rigid specimen's 2-column solves)
            ratio = dense_jit.residual_ratio_rows if by_rows else dense_jit.residual_ratio
            worst = ratio(Kk.indptr, Kk.indices, Kk.data, x.reshape(len(x), -1),
                          b.reshape(len(b), -1))
            if worst <= UPDATE_RESIDUAL_MAX:
                return x
            # the update lost accuracy: factorise K (kept from now on) and solve again
            self.n_update_fallbacks += 1
            log.debug("low-rank update: relative residual %.2e; factorising", worst)
            return self._keep_factors(Kk)(b)

        return solve

    def factors(self, K):
        """A function ``b -> x`` with the factors of K: made now, or the kept ones when K is
        the last factorised matrix bit for bit (counted in ``n_reuses``), with the checks of
        :meth:`solve`. For many solves with one matrix (the two-level solver's coarse
        solves: converting and comparing K at each of them was 0.8 of their 1.33 ms)."""
        given = K
        if isinstance(K, SplitMatrix):
            K = K.tocsr()
        if (sp.issparse(K) and K.format == "csr" and K.dtype == np.float64
                and K.has_canonical_format):
            # a CSR tangent (the stepper's, the coarse space's): compared with the kept
            # matrix and updated by rows while that is known by rows too, converted to CSC
            # only to be factorised (the conversion was 0.27 ms of each of the 1250 rigid
            # disks' 690 solves)
            rows = K
            K = None
        else:
            rows = None
            K = sp.csc_matrix(K, dtype=float)
        # the caller's arrays may change after this call: a CSR matrix (as given, or a
        # SplitMatrix's cached sum) is copied where it is kept, and so is a CSC matrix of
        # floats as given; a conversion to CSC made here is this call's own, kept without
        # a copy
        src = rows if rows is not None else K
        own = rows is None and not np.may_share_memory(K.data, getattr(given, "data", None))

        def csc():
            nonlocal K
            if K is None:
                K = sp.csc_matrix(rows)
            return K

        def ensure():
            by_rows = rows is not None and self._K_rows is not None
            if self._factor is not None and (
                    _same_matrix(rows, self._K_rows) if by_rows else _same_matrix(csc(),
                                                                                  self._K)):
                self.n_reuses += 1
                self._base_ok = True
                return self._factor
            if (self.low_rank and self._base_ok and self._factor is not None
                    and src.shape == self._K.shape):
                # a matrix converted here (csc()) is this call's own
                up = (self._updated(rows, own) if by_rows
                      else self._updated(csc(), own or rows is not None))
                if up is not None:
                    self.n_updates += 1
                    self._answered += 1
                    return up
            if rows is not None:  # kept by rows too (converted by _keep_factors)
                return self._keep_factors(rows if own else rows.copy())
            return self._keep_factors(K if own else K.copy())  # the caller's may change

        factor = self._guarded(ensure)

        def solve(b):
            b = np.asarray(b, dtype=float)
            if b.size == 0:
                return b.copy()
            x = self._guarded(lambda: factor(b))
            if not np.all(np.isfinite(x)):
                raise SingularTangentError("singular tangent (non-finite solution)")
            return x

        return solve

    def solve(self, K, b):
        if b.size == 0:
            return b.copy()
        return self.factors(K)(b)


def _kink_reason(R) -> str:
    return ("converged at a kink: the contact states alternated between two sets; the "
            f"iterate within the residual tolerance taken (|R| = {np.linalg.norm(R):.3e})")


#: how an attempt that offers its iterate within the tolerance ended (``_offer_iterate``)
_ACCEPT_HOW = {
    "cycling": None,  # _kink_reason
    "stall": "the line search stalled (every correction from there crosses kinks)",
    "stagnation": "Newton stagnated",
}


def _accept_reason(how: str, R) -> str:
    if _ACCEPT_HOW[how] is None:
        return _kink_reason(R)
    return (f"converged at the residual tolerance: {_ACCEPT_HOW[how]}; the iterate within "
            f"the residual tolerance taken (|R| = {np.linalg.norm(R):.3e})")


def _offer_iterate(info: dict, recent, evaluate, it: int, rows: list, how: str) -> dict:
    """``info`` of a failed attempt, with ``info["kink_accept"]`` when one of its last
    iterates met the residual tolerance (:func:`_kink_point`): a function that evaluates
    that iterate again (``evaluate(u, t)`` -> ``(R, info)``, so that the contacts' trial
    state is its own) and returns it as a converged result, for the stepper's last resort
    (``solver.cycle_accept``). ``how``: "cycling" (a cycle at a kink), "stall" (a stalled
    line search) or "stagnation"."""
    kink = _kink_point(recent)
    if kink is None:
        return info

    def accept(u_k=kink[0], t_k=kink[1]):
        R_k, info_k = evaluate(u_k, t_k)
        return NewtonResult(u_k, True, it, _accept_reason(how, R_k), rows, info_k)

    return {**info, "kink_accept": accept}


CYCLE = 4  # iterates an A B A B cycle spans

# Inexact Newton with an iterative linear solver (one with ``inexact = True``: the
# two-level solver of condensed disks). Its system is solved until the residual left,
# |K du + R|, is below what Newton's own convergence tests can see, not to round-off: at
# most LINEAR_FORCING of the tolerance on |R|, and at most sqrt(etol) |R_0| (R_0: the
# attempt's first residual), which the energy test |du.R| <= etol |du_0.R_0| asks of
# the residual where the tangent's compliance is about the same for both. The second is
# the smaller on the macro specimen. Looser, relative to |R| (1e-3 or 1e-4 of it), cost
# 14-19 % more Newton iterations (the contact law is piecewise linear: an exact solve
# between kinks converges in one iteration) on another path, for no clear gain in time.
# A direct solver solves exactly whatever it is asked (docs/linear_solvers.md, "Inexact
# Newton").
LINEAR_FORCING = 1e-2


def _linear_tol(solver, opts: NewtonOptions, tol: float, r0: float) -> float | None:
    """The residual ``|K du + R|`` an inexact ``solver`` may leave, None for an exact one."""
    if not getattr(solver, "inexact", False):
        return None
    return min(LINEAR_FORCING * tol, math.sqrt(opts.etol) * r0)


def _cycling(sigs, hist, changes) -> str | None:
    """Active-set cycling: the contact states alternate A B A B over the last four
    iterations while the residual does not fall (a plain Newton would go on forever)."""
    if len(sigs) < CYCLE or None in sigs[-CYCLE:]:
        return None
    a, b, c, d = sigs[-CYCLE:]
    if a == c and b == d and a != b and hist[-1] > 0.5 * hist[-3]:
        return (f"active-set cycling: the contact states alternate between two sets "
                f"while |R| stays at {hist[-1]:.3e}")
    return None


def _kink_point(recent):
    """The iterate of an active-set cycle to accept, or None: among ``recent``, the last
    ``CYCLE`` iterates as ``(merit, ok, u, t)``, the one of smallest merit that met the
    residual tolerance (and the path constraint).

    Such a cycle is a contact at the kink of its law: a bond on its yield surface, elastic
    in one set and yielding in the other. From the elastic iterate, Newton's correction
    makes it yield and the force drops; from the yielding one, the softening tangent
    unloads it. Neither set holds an exact equilibrium nearby, and cutting back does not
    help, because the step's own start is such a point: on the 1250-disk compression with
    ``solver.growth = 1.25`` the residual of the first iterate went to 3.2e-5 N (tolerance
    7.2e-5 N) as the step was cut from 1.9e-12 to 3.7e-15 m, and every attempt cycled
    until the run failed. The iterate that meets the residual tolerance is an equilibrium
    to that tolerance, which is what convergence promises. A failed result then carries
    ``info["kink_accept"]``: a function that evaluates that iterate again (so that the
    contacts' trial state is its own) and returns it as a converged result; the stepper
    calls it only as a last resort, when the step would otherwise fail (solver.cycle_accept),
    so that runs that converge without it are unchanged."""
    ok = [r for r in recent[-CYCLE:] if r[1]]
    if not ok:
        return None
    best = min(ok, key=lambda r: r[0])
    return best[2], best[3]


def newton(fun, u0, opts: NewtonOptions, *, ref_norm: float = 0.0,
           solver: DirectSolver | None = None) -> NewtonResult:
    """Solve R(u) = 0 from u0. Never raises on non-convergence: see ``result.reason``.

    ``solver`` is reused across calls (its ordering is kept); default: a new one.
    """
    solver = solver or DirectSolver(opts.linear_solver)
    u = np.array(u0, dtype=float)
    R, K, info = fun(u, True)
    rows: list[dict] = []
    e0 = None
    e_last = None  # energy norm |du . R| of the last correction
    short = 0  # consecutive short line-search steps (NewtonOptions.ls_stall)
    ref = max(ref_norm, float(np.linalg.norm(R)))
    sigs: list = []
    recent: list = []  # the last CYCLE iterates, (|R|, residual met, u, None)

    def evaluate(u_k, t_k):  # an offered iterate again (_offer_iterate)
        R_k, _, info_k = fun(u_k, False)  # the contacts' trial state: its own
        return R_k, info_k

    for it in range(opts.max_iterations + 1):
        rn = float(np.linalg.norm(R))
        sigs.append(info.get("signature"))
        if "force_scale" in info:
            ref = max(ref_norm, float(info["force_scale"]))
        # this iterate's row of newton.csv (every exit below appends it)
        row = {"iteration": it, "residual": rn, "ref": ref, "energy": e_last or 0.0,
               "alpha": 0.0, "changes": info.get("changes", 0)}
        if info.get("failed", False):
            rows.append(row)
            return NewtonResult(u, False, it, info.get("failed_reason",
                                                       "local return mapping failed"),
                                rows, info)
        if not np.isfinite(rn):
            return NewtonResult(u, False, it, "non-finite residual", rows, info)
        tol = max(opts.rtol * ref, opts.atol, info.get("noise_floor", 0.0))
        res_ok = rn <= tol
        recent = (recent + [(rn, res_ok, u, None)])[-CYCLE:]
        # converged on the residual and on the energy norm of the last correction: no
        # further factorisation is needed to find out
        if (res_ok and e_last is not None and e_last <= opts.etol * e0) or rn == 0.0 or (
                res_ok and rn <= max(opts.atol, info.get("noise_floor", 0.0))):
            rows.append(row)
            return NewtonResult(u, True, it, "converged", rows, info)
        hist = [r["residual"] for r in rows] + [rn]
        w = opts.stall_window
        if it >= opts.stall_after and len(hist) > w and min(hist[-w:]) > 0.5 * min(hist[:-w]):
            rows.append(row)
            if res_ok:  # at round-off: the energy norm cannot fall further (E_n = 1e21)
                return NewtonResult(u, True, it, "converged (residual; energy norm at "
                                    "round-off)", rows, info)
            return NewtonResult(u, False, it, f"stagnated: no residual decrease in {w} "
                                f"iterations (|R| = {rn:.3e}; contact states changing: "
                                f"{info.get('changes', 0)})", rows,
                                _offer_iterate(info, recent, evaluate, it, rows, "stagnation"))
        cyc = _cycling(sigs, hist, info.get("changes", 0))
        if cyc and not res_ok:
            rows.append(row)
            return NewtonResult(u, False, it, cyc, rows,
                                _offer_iterate(info, recent, evaluate, it, rows, "cycling"))
        short = _ls_short(opts, rows, info, short)
        if opts.ls_stall and short >= opts.ls_stall and not res_ok:
            rows.append(row)
            return NewtonResult(u, False, it, _ls_stall_reason(opts, rn, info), rows,
                                _offer_iterate(info, recent, evaluate, it, rows, "stall"))
        if it == opts.max_iterations:
            rows.append(row)
            break
        a = _linear_tol(solver, opts, tol, rows[0]["residual"] if rows else rn)
        du = -(solver.solve(K, R) if a is None else solver.solve(K, R, atol=a))
        energy = abs(float(du @ R))
        if e0 is None:
            e0 = max(energy, 1e-300)
        row["energy"] = energy
        if res_ok and energy <= opts.etol * e0:
            rows.append(row)
            return NewtonResult(u, True, it, "converged", rows, info)
        e_last = energy
        alpha = 1.0
        u_new = u + du
        R_new, K_new, info_new = fun(u_new, True)
        rn_new = float(np.linalg.norm(R_new))
        if opts.line_search and not (rn_new <= (1.0 - opts.ls_beta) * rn) and rn > 0:
            # trials without the tangent (cheaper); the accepted point is evaluated again
            # with it unless it was the last one evaluated with it, so that the contacts'
            # trial history is that of the accepted point
            best = (rn_new, alpha, u_new, R_new, K_new, info_new)
            last = 1.0
            for _ in range(opts.ls_max):
                alpha *= 0.5
                u_try = u + alpha * du
                R_try, _, info_try = fun(u_try, False)
                last = alpha
                rn_try = float(np.linalg.norm(R_try))
                if np.isfinite(rn_try) and rn_try < best[0]:
                    best = (rn_try, alpha, u_try, R_try, None, info_try)
                if rn_try <= (1.0 - opts.ls_beta * alpha) * rn:
                    break
                if _ls_hopeless(opts, alpha, best[0], rn):
                    break
            rn_new, alpha, u_new, R_new, K_new, info_new = best
            if K_new is None or last != alpha:
                R_new, K_new, info_new = fun(u_new, True)
                rn_new = float(np.linalg.norm(R_new))
        row["alpha"] = alpha
        rows.append(row)
        u, R, K, info = u_new, R_new, K_new, info_new
    return NewtonResult(u, False, opts.max_iterations, "no convergence in "
                        f"{opts.max_iterations} iterations (|R| = {np.linalg.norm(R):.3e})",
                        rows, info)


def _ls_hopeless(opts: NewtonOptions, alpha: float, best: float, start: float) -> bool:
    """With ``opts.ls_giveup`` and ``opts.ls_stall`` on: the line search has halved the
    step down to ``ls_stall_alpha`` without any trial below the starting merit. It stops
    there and takes the best trial, as it would after ``ls_max`` failed halvings: halving
    on could only find a step the stall rule counts as short anyway (measured on the
    1250-disk compression:
    223 of 1337 iterations ended at 1/256, each after 8 trials and a new tangent, a third
    of all residual evaluations; on 10 x 20 disks the rule saves 25 % of the evaluations
    and costs 18 % more iterations, the same peak). The 1250-disk tension case stalls at its
    peak with it (10 cut-backs in a row), and completes without: opt-in."""
    return (opts.ls_giveup and opts.ls_stall > 0 and alpha <= opts.ls_stall_alpha
            and not best < start)


def _ls_short(opts: NewtonOptions, rows: list[dict], info: dict, count: int) -> int:
    """The number of consecutive iterations, up to the current iterate, whose line search
    took at most ``opts.ls_stall_alpha`` of the Newton step while no contact changed its
    state (0 when ``opts.ls_stall`` is off)."""
    if opts.ls_stall <= 0 or not rows:
        return 0
    if rows[-1]["alpha"] <= opts.ls_stall_alpha and info.get("changes", 0) == 0:
        return count + 1
    return 0


def _ls_stall_reason(opts: NewtonOptions, rn: float, info: dict) -> str:
    return (f"line search stalled: {opts.ls_stall} iterations in a row with steps of at "
            f"most {opts.ls_stall_alpha:g} of Newton's and no contact state change "
            f"(|R| = {rn:.3e})")


#: ``fun(u, t, LAZY)``: the residual now, the tangent when a solve needs it (a fun may
#: return a :class:`LazyTangent` in place of K, and None for q; one that does not know
#: LAZY takes it as True)
LAZY = "lazy"
G_RTOL = 1e-6  # the path constraint is met when |g| <= G_RTOL times its scale


class LazyTangent:
    """``(K, q)`` made on the first :meth:`get` (``make()``), for an iterate whose
    tangent may not be needed: the one that converges, or a full step that the line
    search then shortens (measured on the 1250-disk rigid compression: 969 of its 2515
    tangents)."""

    def __init__(self, make):
        self._make, self._value = make, None

    def get(self):
        if self._value is None:
            self._value = self._make()
        return self._value


def newton_path(fun, constraint, u0, t0, opts: NewtonOptions, *, ref_norm: float = 0.0,
                solver: DirectSolver | None = None) -> NewtonResult:
    """Newton on the extended system R(u, t) = 0, g(u, t) = 0 (path following).

    ``fun(u, t, tangent)`` returns ``(R, K, q, info)`` with ``q = dR/dt`` (n,) (None when
    ``tangent=False``); ``constraint(u, t)`` returns ``(g, g_u, g_t)``: the path constraint
    (arc length, or an indirectly controlled displacement) and its gradient. Each
    iteration solves the bordered system

        [K    q  ] [du]   [-R]
        [g_u  g_t] [dt] = [-g]

    by two solves with one factorisation (Batoz & Dhatt): ``K a = -R``, ``K b = -q``,
    ``dt = -(g + g_u.a) / (g_u.b + g_t)``, ``du = a + b dt``. It stays regular at limit
    points, where K alone is singular. A constraint object may instead offer candidate
    values of ``dt`` (``constraint.roots(u, t, a, b)``): the spherical arc length solves
    its quadratic exactly (Crisfield), so that every iterate lies on the sphere, and the
    root with the smaller residual is taken. Convergence is judged on R exactly as in
    :func:`newton` (the constraint only selects the point on the path; it is satisfied
    to round-off after a few iterations). The line search backtracks on ``|R| + F |g|``
    (``F``: the current force scale over the constraint's scale, so that both count).

    Returns a :class:`NewtonResult` whose ``info["t"]`` is the converged load factor; a
    converged one's ``info["solved"]`` is the matrix K of its last solve (None if it made
    none): the stepper's next predictor (stepping.Stepper._next_predictor).
    """
    solver = solver or DirectSolver(opts.linear_solver)
    u = np.array(u0, dtype=float)
    t = float(t0)
    R, K, q, info = fun(u, t, LAZY)
    g, g_u, g_t = constraint(u, t)
    rows: list[dict] = []
    e0 = None
    e_last = None
    short = 0
    ref = max(ref_norm, float(np.linalg.norm(R)))
    sigs: list = []
    recent: list = []  # the last CYCLE iterates, (merit, residual and constraint met, u, t)
    solved = None  # the tangent K of the last solve (info["solved"] on convergence)

    def merit(R_, g_):
        return float(np.linalg.norm(R_)) + scale * abs(g_)

    def evaluate(u_k, t_k):  # an offered iterate again (_offer_iterate)
        R_k, _, _, info_k = fun(u_k, t_k, False)  # the contacts' trial state
        return R_k, {**info_k, "t": t_k}

    for it in range(opts.max_iterations + 1):
        rn = float(np.linalg.norm(R))
        sigs.append(info.get("signature"))
        if "force_scale" in info:
            ref = max(ref_norm, float(info["force_scale"]))
        gs = info.get("constraint_scale", 1.0)
        scale = max(ref, opts.atol) / gs
        row = {"iteration": it, "residual": rn, "ref": ref, "energy": e_last or 0.0,
               "alpha": 0.0, "changes": info.get("changes", 0), "t": t, "constraint": g}
        if info.get("failed", False):
            rows.append(row)
            return NewtonResult(u, False, it, info.get("failed_reason",
                                                       "local return mapping failed"),
                                rows, {**info, "t": t})
        if not np.isfinite(rn) or not np.isfinite(t):
            rows.append(row)
            return NewtonResult(u, False, it, "non-finite residual", rows, {**info, "t": t})
        tol = max(opts.rtol * ref, opts.atol, info.get("noise_floor", 0.0))
        res_ok = rn <= tol
        g_ok = abs(g) <= G_RTOL * gs
        recent = (recent + [(rn + scale * abs(g), res_ok and g_ok, u, t)])[-CYCLE:]
        if res_ok and g_ok and ((e_last is not None and e_last <= opts.etol * e0)
                                or rn <= max(opts.atol, info.get("noise_floor", 0.0))
                                or rn == 0.0):
            rows.append(row)
            return NewtonResult(u, True, it, "converged", rows,
                                {**info, "t": t, "solved": solved})
        hist = [r["residual"] + scale * abs(r["constraint"]) for r in rows] + [merit(R, g)]
        w = opts.stall_window
        if it >= opts.stall_after and len(hist) > w and min(hist[-w:]) > 0.5 * min(hist[:-w]):
            rows.append(row)
            if res_ok and g_ok:  # at round-off
                return NewtonResult(u, True, it, "converged (residual; energy norm at "
                                    "round-off)", rows, {**info, "t": t})
            return NewtonResult(u, False, it, f"stagnated: no residual decrease in {w} "
                                f"iterations (|R| = {rn:.3e}; contact states changing: "
                                f"{info.get('changes', 0)})", rows,
                                _offer_iterate({**info, "t": t}, recent, evaluate, it, rows,
                                               "stagnation"))
        cyc = _cycling(sigs, hist, info.get("changes", 0))
        if cyc and not res_ok:
            rows.append(row)
            return NewtonResult(u, False, it, cyc, rows,
                                _offer_iterate({**info, "t": t}, recent, evaluate, it, rows,
                                               "cycling"))
        short = _ls_short(opts, rows, info, short)
        if opts.ls_stall and short >= opts.ls_stall and not res_ok:
            rows.append(row)
            return NewtonResult(u, False, it, _ls_stall_reason(opts, rn, info), rows,
                                _offer_iterate({**info, "t": t}, recent, evaluate, it, rows,
                                               "stall"))
        if it == opts.max_iterations:
            rows.append(row)
            break
        if isinstance(K, LazyTangent):
            K, q = K.get()
        solved = K
        dt = None
        pre = None  # (dt, R, K, q, info) evaluated while choosing a root
        bordered = None
        if not hasattr(constraint, "roots") and hasattr(solver, "solve_bordered"):
            # a linear constraint and a solver that solves the bordered system in one run
            # (the two-level solver: one GMRES run instead of one per column)
            a = _linear_tol(solver, opts, tol, rows[0]["residual"] if rows else rn)
            # (inexact: the constraint's row to LINEAR_FORCING of its own tolerance)
            kw = {} if a is None else {"atol": (a, LINEAR_FORCING * G_RTOL * gs)}
            bordered = solver.solve_bordered(K, q, g_u, g_t, -R, -g, **kw)
        if bordered is not None:
            du, dt = bordered
        else:
            ab = solver.solve(K, -np.column_stack([R, q]))
            a, b = ab[:, 0], ab[:, 1]
        if bordered is None and hasattr(constraint, "roots"):
            # e.g. the spherical constraint solved exactly
            roots = constraint.roots(u, t, a, b)
            if roots:
                # both roots are on the sphere; the one nearer the path is the one whose
                # residual is smaller (at a yield corner the root "most along the last
                # direction" is the one that unloads, and Newton then cycles: measured)
                best = None
                for r_ in roots:
                    ev = fun(u + a + b * r_, t + r_, True)
                    rn_ = float(np.linalg.norm(ev[0]))
                    if np.isfinite(rn_) and (best is None or rn_ < best[0]):
                        best = (rn_, r_, ev)
                if best is not None:
                    dt, pre = best[1], best[2]
        if dt is None:
            den = float(g_u @ b) + g_t
            if den == 0.0 or not np.isfinite(den):
                raise SingularTangentError("singular bordered system: the path constraint "
                                           "does not control the load factor here")
            dt = -(g + float(g_u @ a)) / den
        if bordered is None:
            du = a + b * dt
        energy = abs(float(du @ R))
        if e0 is None:
            e0 = max(energy, 1e-300)
        e_last = energy
        row["energy"] = energy
        alpha = 1.0
        m0 = merit(R, g)
        u_new, t_new = u + du, t + dt
        R_new, K_new, q_new, info_new = pre if pre is not None else fun(u_new, t_new, LAZY)
        g_new, gu_new, gt_new = constraint(u_new, t_new)
        m_new = merit(R_new, g_new)
        if opts.line_search and not (m_new <= (1.0 - opts.ls_beta) * m0) and m0 > 0:
            best = (m_new, alpha, u_new, t_new, R_new, K_new, q_new, info_new,
                    g_new, gu_new, gt_new)
            last = 1.0
            for _ in range(opts.ls_max):  # trials without the tangent, as in newton()
                alpha *= 0.5
                u_try, t_try = u + alpha * du, t + alpha * dt
                R_try, _, _, info_try = fun(u_try, t_try, False)
                last = alpha
                g_try, gu_try, gt_try = constraint(u_try, t_try)
                m_try = merit(R_try, g_try)
                if np.isfinite(m_try) and m_try < best[0]:
                    best = (m_try, alpha, u_try, t_try, R_try, None, None, info_try,
                            g_try, gu_try, gt_try)
                if m_try <= (1.0 - opts.ls_beta * alpha) * m0:
                    break
                if _ls_hopeless(opts, alpha, best[0], m0):
                    break
            (m_new, alpha, u_new, t_new, R_new, K_new, q_new, info_new,
             g_new, gu_new, gt_new) = best
            if K_new is None or last != alpha:
                # (the last trial's point: its evaluation answers again, stepper's reuse)
                R_new, K_new, q_new, info_new = fun(u_new, t_new, LAZY)
        row["alpha"] = alpha
        rows.append(row)
        u, t, R, K, q, info = u_new, t_new, R_new, K_new, q_new, info_new
        g, g_u, g_t = g_new, gu_new, gt_new
    return NewtonResult(u, False, opts.max_iterations, "no convergence in "
                        f"{opts.max_iterations} iterations (|R| = {np.linalg.norm(R):.3e})",
                        rows, {**info, "t": t})
