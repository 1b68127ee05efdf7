"""A scene: elastic bodies, rigid platens and contact interfaces on one set of unknowns.

Global unknowns: each body's DOFs in turn, then two translation DOFs per platen. The
bodies' stiffness is block diagonal and constant (assembled once per distinct body);
contact adds a sparse, configuration-dependent part, assembled from COO triplets produced
vectorised over pairs.

Bodies whose contact nodes are not their unknowns (rigid disks: three DOFs move many
boundary nodes) give a *node map*. A scene with such a body evaluates contact on the
displacements of its contact node table, ``U_c = T U`` (``T`` sparse, constant), and maps
back by the chain rule, ``R += T^T R_c`` and ``K += T^T K_c T``: the contact kernel is the
same for every body model. Without mapped bodies ``T`` is the identity and is skipped
(the table's DOFs are the unknowns themselves).

The scene knows nothing about cases or files: :mod:`fem_contact.orchestration.build` wires
a validated case into a scene.
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from fem_contact.kernels import dense_jit
from fem_contact.kernels.laws import FLAG_SLIP, FLAG_YIELD_N, ContactLaw
from fem_contact.kernels.newton import SplitMatrix, block_maps
from fem_contact.model.contact import ContactInterface

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Platen:
    """A straight rigid segment with prescribed translation.

    ``normal`` points toward the bodies it touches; the segment is centred at ``point``.
    Its end points are oriented so that the normal is the segment's right-hand normal.
    """

    name: str
    point: tuple[float, float]
    normal: tuple[float, float]
    length: float

    def ends(self) -> np.ndarray:
        n = np.asarray(self.normal, dtype=float)
        n = n / np.linalg.norm(n)
        t = np.array([-n[1], n[0]])
        p = np.asarray(self.point, dtype=float)
        return np.array([p - 0.5 * self.length * t, p + 0.5 * self.length * t])


@dataclass
class Prescribed:
    """Prescribed values on global DOFs: ``U[dofs] = ref * amplitude(t)``."""

    name: str
    dofs: np.ndarray
    ref: np.ndarray
    amplitude: object  # callable t -> factor, or None for constant 1


# Above this fraction of the contact values given per pair (ContactEvaluation.K_pairs), the
# tangent pattern forms all values (the bonds' linear ones where none are given) and takes
# one product with M, instead of M's columns of the given pairs: on the 1250 rigid disks
# (577800 values, M 2.3 M entries) the columns cost 0.5, 1.5, 3.1 and 4.8 ms at 2, 10, 20
# and 30 % of the pairs, all the values 3.0-3.9 ms.
LIN_COLUMNS_MAX = 0.2


class TangentPattern:
    """The tangent ``base + T^T K_c T`` as a linear map of the contact entries' values, for
    one sparsity pattern.

    ``K_c`` is the sum of the contact interfaces' entries ``(rows, cols, vals)`` (duplicates
    add) in the contact node table's DOFs; ``T`` maps the unknowns to them (rigid bodies;
    None: the identity); ``base`` is the constant part (the bodies' stiffness and the
    stabilising springs; None: none), whose entries join the pattern. Built once
    (:meth:`__init__`: the pattern in canonical CSR order, the base's values on it and a
    sparse matrix ``M`` with ``data[hit] += M vals``), it is reused while the interfaces return
    the same rows and columns (the same contact pairs on the same segments: every iteration
    of a bonded assembly), so that an iteration costs one sparse mat-vec instead of a
    COO -> CSR conversion (a sort) and, with ``T``, two sparse matrix products. The result
    equals the direct assembly to round-off (a test); the scene always goes through one
    (a new one for new pairs: about the cost of the direct assembly's sort), so that the
    round-off of a tangent depends on its entries only (resumed runs are bit-identical).
    """

    def __init__(self, n, T, rows, cols, base=None):
        self.n = n
        self.rows = list(rows)
        self.cols = list(cols)
        self.base = base
        i64 = np.int64
        r = np.concatenate(self.rows).astype(i64, copy=False) if rows else np.zeros(0, i64)
        c = np.concatenate(self.cols).astype(i64, copy=False) if cols else np.zeros(0, i64)
        nv = len(r)
        if T is None:
            a, b, coef, src = r, c, np.ones(nv), np.arange(nv)
        else:  # T^T e_r e_c^T T: the products of T's entries in rows r and c
            Tc = sp.csr_matrix(T)
            Tc.sum_duplicates()
            a, b, coef, src = dense_jit.product_entries(
                r, c, Tc.indptr.astype(i64), Tc.indices.astype(i64), Tc.data)
        nb = 0
        if base is not None:  # the constant part's entries join the pattern
            Bc = sp.csr_matrix(base)
            Bc.sum_duplicates()
            nb = Bc.nnz
            brow = np.repeat(np.arange(n, dtype=i64), np.diff(Bc.indptr))
            a = np.concatenate([brow, a])
            b = np.concatenate([Bc.indices.astype(i64), b])
        # the distinct entries in row-major order and where each one lands (compiled: the
        # keys' np.unique and the hit entries' were 0.16 of the 0.24 s per pattern of the
        # 1250 rigid disks, 1.24 M keys; dense_jit.unique_entries)
        indptr, indices, pos = dense_jit.unique_entries(a, b, n)
        nu = len(indices)
        self.indices = indices.astype(np.int32)
        self.indptr = indptr.astype(np.int32)
        # M maps the contact values onto the pattern entries they reach (self.hit); a
        # matrix over all entries would visit every row of the constant part per product
        # (measured: 12.8 ms against 1.5 ms on the 1250 condensed disks)
        reached = np.zeros(nu, dtype=bool)
        reached[pos[nb:]] = True
        self.hit = np.flatnonzero(reached)
        prow = (np.cumsum(reached) - 1)[pos[nb:]]  # the hit entry of each product
        # M by rows: the products of each hit entry in the order of their values (src
        # ascending: canonical CSR; no two products of one value reach one entry)
        order, mptr = dense_jit.rows_order(prow, len(self.hit))
        self.M = sp.csr_matrix((coef[order], src[order], mptr), shape=(len(self.hit), nv))
        self.M.has_canonical_format = True
        # the constant part's values on the pattern
        self.base_data = (np.bincount(pos[:nb], weights=Bc.data, minlength=nu)
                          if nb else np.zeros(nu))
        # the entries contact reaches as a pattern of their own (sorted as the whole one's:
        # canonical CSR), for the tangent in parts (contact_matrix)
        hit_rows = np.searchsorted(indptr, self.hit, side="right") - 1
        self.c_indices = self.indices[self.hit]
        self.c_indptr = np.concatenate([[0], np.cumsum(np.bincount(hit_rows, minlength=n))]
                                       ).astype(np.int32)
        # where each interface's values start, for values given per pair
        self._offsets = np.concatenate([[0], np.cumsum([len(x) for x in self.rows])])[:-1]
        self._M_csc = None
        self._whole_view = None  # _contact_values' view of all the contact entries
        self._lin = None  # (ids, the linear values, as one vector, M times it)
        self._base_lin = None  # (its self._lin, the constant part plus M times the linear values)
        self._part = None  # contact_blocks' maps for the last split of the unknowns

    def matches(self, rows, cols, base=None) -> bool:
        """Whether ``rows``/``cols`` (one array per interface) and the constant part
        (the same object) are this pattern's."""
        return (self.base is base and _same_arrays(self.rows, rows)
                and _same_arrays(self.cols, cols))

    def _contact_values(self, vals, pairs=None, lins=None, part=None):
        """``M`` times the contact values, on every entry contact reaches or, with ``part``
        (:meth:`_partition`), on a split's block entries (``M``'s rows of them): ``vals``
        one array per interface, all its values; or, where ``pairs[i]`` is given, the
        values of those pairs only (36 each), the others' being ``lins[i]`` (its bonds'
        linear tangent, the first of its pairs): then ``M lin`` (formed once per set of
        linear values) plus ``M`` on the given pairs' columns times their difference from
        the linear values, added in place at the entries they reach (each entry's sum from
        zero, column after column, as scipy's product of the columns' matrix; without
        forming that matrix: its slicing was most of the 1250 condensed disks' ~0.7 ms per
        tangent)."""
        view = self._whole() if part is None else part
        if pairs is None or all(p is None for p in pairs):
            return view["M"] @ (np.concatenate(vals) if vals else np.zeros(0))
        self._contact_values_lin(lins)
        col, corr = self._formed(vals, pairs)
        if corr is None:  # many pairs formed: M on all values
            return view["M"] @ self._all_values(vals, pairs)
        if view["lin"] is None or view["lin"][0] is not self._lin:
            M_lin = self._lin[3]
            view["lin"] = (self._lin, M_lin if view["pos"] is None else M_lin[view["pos"]])
        base = view["lin"][1]
        data = base.copy()
        Mc = self._M_csc
        dense_jit.add_columns_at(data, base, view["acc"], view["seen"], view["where"],
                                 Mc.indptr, Mc.indices, Mc.data, col, corr)
        return data

    def _whole(self):
        """:meth:`_contact_values`' view of every entry contact reaches (M's own rows)."""
        if self._whole_view is None:
            nh = len(self.hit)
            self._whole_view = {"M": self.M, "pos": None, "where": np.arange(nh),
                                "lin": None, "acc": np.zeros(nh),
                                "seen": np.zeros(nh, dtype=bool)}
        return self._whole_view

    def _contact_values_lin(self, lins):
        """``M`` times the linear values (``lins``, one array per interface or None), made
        once per set of them (``self._lin``)."""
        key = [id(x) for x in lins]
        if self._lin is None or self._lin[0] != key:
            full = np.zeros(self.M.shape[1])
            for off, lin in zip(self._offsets, lins, strict=True):
                if lin is not None:
                    full[off:off + len(lin)] = lin
            # (the arrays are held: their ids stay theirs)
            self._lin = (key, list(lins), full, self.M @ full)
            if self._M_csc is None:
                self._M_csc = self.M.tocsc()

    def _formed(self, vals, pairs):
        """The columns of ``M`` of the given values and their differences from the linear
        values; ``(None, None)`` when they are more than LIN_COLUMNS_MAX of all (then ``M``
        on all values, :meth:`_all_values`, is faster)."""
        full = self._lin[2]
        if sum(len(v) for v in vals) > LIN_COLUMNS_MAX * len(full):
            return None, None
        cols = [off + (np.arange(len(v)) if p is None
                       else (36 * p[:, None] + np.arange(36)).reshape(-1))
                for off, v, p in zip(self._offsets, vals, pairs, strict=True)]
        col = np.concatenate(cols)
        return col, np.concatenate(vals) - full[col]

    def _all_values(self, vals, pairs):
        """Every contact value: the given ones, the linear ones elsewhere (the given pairs'
        rows of 36 written at once: no index of each value, ~0.13 ms of the 1250 condensed
        disks' tangents with many pairs formed)."""
        w = self._lin[2].copy()
        ends = list(self._offsets[1:]) + [len(w)]
        for off, end, v, p in zip(self._offsets, ends, vals, pairs, strict=True):
            if p is None:
                w[off:off + len(v)] = v
            elif len(p):
                w[off:end].reshape(-1, 36)[p] = v.reshape(-1, 36)
        return w

    def contact_matrix(self, vals, pairs=None, lins=None):
        """``T^T K_c T`` alone (without the constant part), on the entries contact reaches
        (``pairs``, ``lins``: as :meth:`matrix`)."""
        data = self._contact_values(vals, pairs, lins)
        K = sp.csr_matrix((data, self.c_indices, self.c_indptr), shape=(self.n, self.n),
                          copy=False)
        K.has_canonical_format = True
        return K

    def contact_blocks(self, vals, pairs, lins, free, fixed):
        """:meth:`contact_matrix`'s blocks ``[free][:, free]`` (CSR) and ``[free][:, fixed]``
        (CSC), canonical, their data views of one new array, made without the whole
        matrix (:meth:`_contact_values` on the blocks' entries): the same bits as the
        whole matrix's entries gathered (tested). On the 1250 condensed disks (255 k
        contact entries) the whole matrix and its gather were ~1 ms of each tangent's
        outside the solve."""
        part = self._partition(free, fixed)
        data = self._contact_values(vals, pairs, lins, part)
        out, start = [], 0
        for fmt, idx, ptr, shape in part["blocks"]:
            B = fmt((data[start:start + len(idx)], idx, ptr), shape=shape, copy=False)
            B.has_canonical_format = True
            start += len(idx)
            out.append(B)
        return tuple(out)

    def _partition(self, free, fixed):
        """The maps of :meth:`contact_blocks` for one split of the unknowns (made once per
        split: the stepper's is one pair of arrays per run)."""
        part = self._part
        if part is not None and (
                (part["free"] is free and part["fixed"] is fixed)
                or (np.array_equal(part["free"], free) and np.array_equal(part["fixed"], fixed))):
            return part
        maps = block_maps(self.c_indptr, self.c_indices, (self.n, self.n), free, fixed)
        # K_fd by columns (CSC): its product with the prescribed values' rate, the
        # stepper's q, visits its few columns instead of every free row (1250 condensed
        # disks: 35000 rows, 4 columns; ~60 -> ~10 us), with the same sums in the same
        # order (each row's terms in column order, from zero)
        fpos, fidx, fptr, fshape = maps[1]
        C = sp.csr_matrix((fpos + 1.0, fidx, fptr), shape=fshape).tocsc()
        C.sort_indices()
        maps[1] = (C.data.astype(np.int64) - 1, C.indices, C.indptr, fshape)
        pos = np.concatenate([m[0] for m in maps])
        where = np.full(len(self.hit), -1, dtype=np.int64)
        where[pos] = np.arange(len(pos))
        Mb = self.M[pos]
        Mb.has_canonical_format = True
        if self._M_csc is None:
            self._M_csc = self.M.tocsc()
        self._part = part = {
            "free": free, "fixed": fixed, "pos": pos, "where": where, "M": Mb,
            "blocks": [(sp.csr_matrix, *maps[0][1:]), (sp.csc_matrix, *maps[1][1:])],
            "lin": None,
            "acc": np.zeros(len(pos)), "seen": np.zeros(len(pos), dtype=bool)}
        return part

    def matrix(self, vals, pairs=None, lins=None):
        """The tangent ``base + T^T K_c T`` for the contact entries' values ``vals`` (one
        array per interface; with ``pairs`` and ``lins``, of the given pairs only, the
        others' values being their linear ones: ContactEvaluation.K_pairs, K_lin)."""
        if pairs is not None and any(p is not None for p in pairs):
            self._contact_values_lin(lins)
            col, corr = self._formed(vals, pairs)
            if corr is not None:
                # the constant part plus the linear values' entries (kept per set of linear
                # values), and the formed pairs' differences scattered column by column:
                # no matrix of the columns (measured on the 1250 rigid disks' run: 3.2 s of
                # its 2515 tangents in _contact_values and add.at)
                if self._base_lin is None or self._base_lin[0] is not self._lin:
                    b = self.base_data.copy()
                    np.add.at(b, self.hit, self._lin[3])
                    self._base_lin = (self._lin, b)
                data = self._base_lin[1].copy()
                Mc = self._M_csc
                dense_jit.add_columns(data, self.hit, Mc.indptr, Mc.indices, Mc.data, col,
                                      corr)
                return self._csr(data)
            contact = self.M @ self._all_values(vals, pairs)  # many formed: M on all values
        else:
            contact = self._contact_values(vals)
        data = self.base_data.copy()
        # (the hit entries are distinct: add.at is a faster scatter than fancy +=)
        np.add.at(data, self.hit, contact)
        return self._csr(data)

    def _csr(self, data):
        # the pattern's index arrays are shared by every matrix it makes (canonical: sorted,
        # no duplicates, so scipy does not sort them in place); only the data is new
        K = sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n),
                          copy=False)
        K.has_canonical_format = True
        return K


def _same_arrays(a, b) -> bool:
    return len(a) == len(b) and all(x is y or np.array_equal(x, y)
                                    for x, y in zip(a, b, strict=True))


@dataclass(frozen=True)
class _Memo:
    """The last :meth:`Scene.residual`: its U, R, tangent (None without), tangent form and
    info. Dropped by whatever changes what an evaluation reads or leaves behind
    (``begin_step``, ``commit``, ``freeze_breakage``, ``load_state_dict``, ``stabilise``,
    ``add_contact``, ``finalise``, ``set_last_flags``). It holds the last tangent (the
    caller's, not a copy) until the next evaluation."""

    U: np.ndarray
    R: np.ndarray
    K: object
    parts: bool
    info: dict
    # each interface's residual-only evaluation (ContactInterface._last_st), for a
    # tangent made afterwards from it (Scene.tangent)
    states: tuple = ()


@dataclass
class Scene:
    bodies: list = field(default_factory=list)  # ElasticBody
    body_names: list[str] = field(default_factory=list)
    platens: list[Platen] = field(default_factory=list)
    interfaces: list[ContactInterface] = field(default_factory=list)

    def __post_init__(self):
        self._finalised = False
        self.stabilisation = None  # (k (m,), dofs (m,), U at the start of the step)
        self.T = None  # contact node table DOFs <- unknowns (None: the identity)
        # wall time [s] spent in contact evaluation (search, kinematics, law, element
        # vectors) and in assembly (scatter, sparse matrix, node map) by residual()
        self.timing = {"contact": 0.0, "assembly": 0.0}
        # residual() calls computed, with a tangent, and answered by the last one (_memo)
        self.counts = {"residuals": 0, "tangents": 0, "repeated": 0, "tangents_after": 0}
        self._memo = None  # the last evaluation (_Memo) while the history it used holds
        self._pattern = None  # TangentPattern of the last tangent's contact entries
        self._K_base = None  # the tangent's constant part (_tangent_base)
        self._apply = None  # how K_bodies is applied (_bodies_apply)
        self.pattern_builds = 0  # how often one was built (a new set of contact pairs)

    def stabilise(self, names, factor: float):
        """Hold bodies that only contacts hold (no Dirichlet condition) with weak springs.

        The four extreme nodes of each named body (smallest and largest x and y) get
        springs of stiffness ``factor * K_ii`` to where they were at the start of the step
        (static stabilisation, like Abaqus' *Stabilize*, but on the body's rigid modes only,
        not on its deformation): the tangent is regular while the contacts are open, and
        the springs' force ``k (u - u_start)`` is reported (:meth:`stabilisation_force`) so
        that its effect on the equilibrium is measured, not assumed. (Springs on every DOF
        were measured to change the peak of a stiff-grain shear test by 4 %: the sum of
        many small springs is not small.) ``begin_step`` moves the anchors.
        """
        self._K_base = None
        self._memo = None
        if not names or factor <= 0:
            self.stabilisation = None
            return
        idx = []
        for n in names:
            b = self.bodies[self.body_index(n)]
            nodes = np.unique([np.argmin(b.X[:, 0]), np.argmax(b.X[:, 0]),
                               np.argmin(b.X[:, 1]), np.argmax(b.X[:, 1])])
            idx.append(self.body_offset[self.body_index(n)]
                       + np.stack([2 * nodes, 2 * nodes + 1], axis=1).ravel())
        idx = np.concatenate(idx)
        k = factor * np.abs(self.K_bodies.diagonal()[idx])
        self.stabilisation = (k, idx, np.zeros(self.n_dofs))

    def stabilisation_force(self, U) -> float:
        """Norm of the stabilising springs' forces at U (0 without stabilisation)."""
        if self.stabilisation is None:
            return 0.0
        k, idx, U_n = self.stabilisation
        return float(np.linalg.norm(k * (U[idx] - U_n[idx])))

    # ------------------------------------------------------------------ layout
    def finalise(self):
        """Fix the DOF layout and the contact node table (bodies' nodes, platen ends)."""
        offs = [0]
        for b in self.bodies:
            offs.append(offs[-1] + b.n_dofs)
        self.body_offset = np.array(offs[:-1], dtype=np.int64)
        self.platen_offset = offs[-1]
        self.n_dofs = offs[-1] + 2 * len(self.platens)
        node_off = [0]
        for b in self.bodies:
            node_off.append(node_off[-1] + b.n_nodes)
        self.node_offset = np.array(node_off[:-1], dtype=np.int64)
        n_body_nodes = node_off[-1]
        X = [b.X for b in self.bodies] + [p.ends() for p in self.platens]
        self.X = np.concatenate(X) if X else np.zeros((0, 2))
        dofs = [self.body_offset[i] + np.arange(b.n_dofs).reshape(-1, 2)
                if getattr(b, "node_map", None) is None or b.node_map() is None
                else np.zeros((b.n_nodes, 2), dtype=np.int64)  # replaced by _build_map
                for i, b in enumerate(self.bodies)]
        for j in range(len(self.platens)):
            pd = self.platen_offset + 2 * j + np.arange(2)
            dofs.append(np.stack([pd, pd]))
        self.dofs = np.concatenate(dofs).astype(np.int64) if dofs else np.zeros((0, 2), int)
        self.T = self.TT = None
        if any(getattr(b, "node_map", None) is not None and b.node_map() is not None
               for b in self.bodies):
            self._build_map()
        self.platen_node = {p.name: n_body_nodes + 2 * j + np.arange(2)
                            for j, p in enumerate(self.platens)}
        blocks = [b.K for b in self.bodies] + [sp.csr_matrix((2 * len(self.platens),) * 2)]
        self.K_bodies = sp.block_diag(blocks, format="csr")
        self._pattern = None  # built again for the new scene
        self._K_base = None
        self._apply = None  # (bodies applying their stiffness, the others' K) (_bodies_apply)
        self._memo = None
        self._finalised = True

    def _build_map(self):
        """``T`` (2 N_table x n_dofs): table node DOF ``2 i + c`` <- unknowns; the table's
        DOFs become ``arange(2 N).reshape(N, 2)`` (each node its own two entries)."""
        rows, cols, vals = [], [], []
        for i, b in enumerate(self.bodies):
            base_r = 2 * self.node_offset[i]
            m = b.node_map()
            if m is None:  # direct: node DOF = body DOF
                r = np.arange(b.n_dofs)
                rows.append(base_r + r)
                cols.append(self.body_offset[i] + r)
                vals.append(np.ones(b.n_dofs))
            else:
                c, v = m  # (2 n_nodes, w) local unknowns and coefficients
                w = c.shape[1]
                rows.append(base_r + np.repeat(np.arange(c.shape[0]), w))
                cols.append(self.body_offset[i] + c.reshape(-1))
                vals.append(v.reshape(-1))
        n_body_nodes = int(sum(b.n_nodes for b in self.bodies))
        for j in range(len(self.platens)):  # two end nodes sharing the platen's DOFs
            pd = self.platen_offset + 2 * j + np.arange(2)
            rows.append(2 * (n_body_nodes + 2 * j) + np.arange(4))
            cols.append(np.tile(pd, 2))
            vals.append(np.ones(4))
        N = len(self.X)
        self.T = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                               np.concatenate(cols))), shape=(2 * N, self.n_dofs))
        self.T.sum_duplicates()
        self.TT = self.T.T.tocsr()
        self.dofs = np.arange(2 * N, dtype=np.int64).reshape(N, 2)

    def contact_U(self, U):
        """Displacements of the contact node table, indexed by ``self.dofs``."""
        return U if self.T is None else self.T @ U

    def to_unknowns(self, c):
        """Map a vector on the table's DOFs (a force, a control's coefficients) to the
        unknowns: ``T^T c`` (``c`` itself without mapped bodies)."""
        return c if self.T is None else self.TT @ c

    @property
    def n_table_dofs(self) -> int:
        return self.n_dofs if self.T is None else self.T.shape[0]

    def body_index(self, name: str) -> int:
        return self.body_names.index(name)

    def body_nodes(self, name: str, local) -> np.ndarray:
        """Contact-table node indices of local nodes of a body."""
        return self.node_offset[self.body_index(name)] + np.asarray(local, dtype=np.int64)

    def body_dofs(self, name: str) -> np.ndarray:
        i = self.body_index(name)
        return self.body_offset[i] + np.arange(self.bodies[i].n_dofs)

    def platen_dofs(self, name: str) -> np.ndarray:
        j = [p.name for p in self.platens].index(name)
        return self.platen_offset + 2 * j + np.arange(2)

    def coarse_space(self, free):
        """The two-level solver's :class:`CoarseSpace` on the unknowns ``free`` (indices
        into the scene's DOFs), or None when no body is a group of condensed disks. A
        condensed copy all of whose unknowns are free is smoothed and brings its three
        rigid modes; every other free unknown (platens, rigid disks, other bodies, copies
        with a prescribed DOF) is a coarse unknown of its own."""
        from fem_contact.kernels.two_level import CoarseSpace

        free = np.asarray(free, dtype=np.int64)
        pos = -np.ones(self.n_dofs, dtype=np.int64)
        pos[free] = np.arange(len(free))
        smoothed = np.zeros(self.n_dofs, dtype=bool)
        rows, cols, vals, blocks, stiffness = [], [], [], [], []
        m = 0  # coarse unknowns so far
        for i, b in enumerate(self.bodies):
            if getattr(b, "model", None) != "condensed":
                continue
            Pg, bl = b.coarse_modes()
            off = self.body_offset[i]
            # a copy with a prescribed DOF is not smoothed (its free DOFs: coarse unknowns)
            dof_copy = np.repeat(b.node_copy, 2)
            copy_ok = np.ones(b.n_copies, dtype=bool)
            copy_ok[dof_copy[pos[off + np.arange(b.n_dofs)] < 0]] = False
            for dofs, Binv in bl:
                ok = copy_ok[dof_copy[dofs[:, 0]]]
                if np.any(ok):
                    blocks.append((pos[off + dofs[ok]], Binv))
                    smoothed[off + dofs[ok].ravel()] = True
                    stiffness.append(self._copies_stiffness(off + dofs[ok]))
            # the smoothed copies' rigid modes (their rows: all free)
            C = sp.csr_matrix(Pg)[:, np.nonzero(np.repeat(copy_ok, 3))[0]].tocoo()
            rows.append(pos[off + C.row])
            cols.append(m + C.col)
            vals.append(C.data)
            m += C.shape[1]
        if not blocks:
            return None
        rest = free[~smoothed[free]]
        rows.append(pos[rest])
        cols.append(m + np.arange(len(rest)))
        vals.append(np.ones(len(rest)))
        P = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(len(free), m + len(rest)))
        if any(S is None for S in stiffness):
            stiffness = []  # a template whose copies differ: K is not split
        else:
            stiffness = [(idx, S) for (idx, _), S in zip(blocks, stiffness, strict=True)]
        return CoarseSpace(P, blocks, stiffness)

    def _copies_stiffness(self, dofs):
        """The dense stiffness block (d, d) of the bodies' copies at ``dofs`` (copies, d),
        the same for every copy (checked exactly: they are one template's), or None."""
        c, d = dofs.shape
        S = self.K_bodies[dofs[0]][:, dofs[0]].toarray()
        sub = self.K_bodies[dofs.ravel()][:, dofs.ravel()].tocsr()
        rows = np.repeat(np.arange(c * d).reshape(c, d), d, axis=1).ravel()
        cols = np.tile(np.arange(c * d).reshape(c, d), (1, d)).ravel()
        same = sp.csr_matrix((np.broadcast_to(S.ravel(), (c, d * d)).ravel(), (rows, cols)),
                             shape=sub.shape)
        return S if (sub - same).count_nonzero() == 0 else None

    # ------------------------------------------------------------------ contact
    def add_contact(self, name, law: ContactLaw, slave, master, *, algorithm="modified",
                    weight=1.0, search_distance=None) -> ContactInterface:
        """Add one pass: ``slave`` = (body, boundary); ``master`` = (body, boundary) or platen.

        ``algorithm``: "one_pass" or "modified" (two-pass is two calls with weight 1/2).
        """
        self._memo = None
        sb, sbnd = slave
        body = self.bodies[self.body_index(sb)]
        if algorithm == "modified" and getattr(body, "order", 1) == 2:
            # the area split distributes reactions linearly along the master's straight
            # sub-segments, which is not consistent with quadratic loads: on Hertz it makes
            # the nodal pressures alternate by +-15% (p0 -3.3%), where one-pass is smooth
            # (p0 -0.4%). Like Zavarise & De Lorenzis (2009), the split is for P1 only.
            log.info("contact %s: P2 slave, 'modified' falls back to one-pass", name)
            algorithm = "one_pass"
        loc_nodes, w = body.tributary_weights(sbnd)
        slaves = self.body_nodes(sb, loc_nodes)
        # neighbours of each slave node along its own surface (for area splitting)
        segs_local = body.boundary_segments(sbnd)
        pos = -np.ones(body.n_nodes, dtype=np.int64)
        pos[loc_nodes] = np.arange(len(loc_nodes))
        nb = -np.ones((len(loc_nodes), 2), dtype=np.int64)
        nb[pos[segs_local[:, 1]], 0] = pos[segs_local[:, 0]]
        nb[pos[segs_local[:, 0]], 1] = pos[segs_local[:, 1]]
        if isinstance(master, str):
            segments = self.platen_node[master].reshape(1, 2)
        else:
            mb, mbnd = master
            segments = self.body_nodes(mb, self.bodies[self.body_index(mb)].boundary_segments(mbnd))
        iface = ContactInterface(name, self.X, self.dofs, slaves, weight * w, segments, law,
                                 algorithm=algorithm, search_distance=search_distance,
                                 slave_neighbours=nb)
        self.interfaces.append(iface)
        return iface

    # ------------------------------------------------------------------ physics
    def residual(self, U, tangent: bool = True, parts: bool = False, reuse: bool = False):
        """Internal force R(U) (n_dofs,) and tangent (CSR) or None; info dict. ``parts``:
        the tangent as a :class:`~fem_contact.kernels.newton.SplitMatrix`, the bodies'
        stiffness (:attr:`K_bodies` itself) and the contacts' part on the entries contact
        reaches, when there are no stabilising springs (else CSR as without it), for a
        linear solver that keeps the bodies' part apart (the two-level solver: adding the
        1250 condensed disks' 3.4 M constant entries to every tangent, gathering the free
        block and subtracting them again in the solver was ~39 ms per tangent).

        ``reuse``: when the last evaluation was at this U bit for bit (with a tangent of the
        same form if one is asked for) and nothing it read has changed since through the
        scene's methods (``begin_step``, ``commit``, ``freeze_breakage``, ...), answer with
        it, counted in ``counts["repeated"]``: the same R and K, and ``changes`` 0, as a new
        evaluation would give (the stepper's evaluation of the converged state Newton has
        just evaluated: 311 of 4656 in the 1250-disk rigid compression). An interface
        changed directly (e.g. its ``search_distance``) is not seen: do not ask then."""
        m = self._memo
        if (reuse and m is not None and (not tangent or (m.K is not None and m.parts == parts))
                and np.array_equal(m.U, U)):
            # the same U as the last evaluation, on the same history: its answer (what the
            # interfaces hold is already its trial history; their state flags equal its own,
            # so no contact changed state)
            self.counts["repeated"] += 1
            return m.R.copy(), (m.K if tangent else None), {**m.info, "changes": 0}
        t_start = time.perf_counter()
        t_contact = 0.0
        self.counts["residuals"] += 1
        self.counts["tangents"] += bool(tangent)
        R = self._bodies_apply(U)
        Uc = self.contact_U(U)
        nc = len(Uc)
        Rc = np.zeros(nc) if self.T is not None else R
        with_entries = []  # the evaluations with tangent entries
        failed = False
        reasons = []
        for iface in self.interfaces:
            t0 = time.perf_counter()
            ev = iface.evaluate(Uc, tangent=tangent, linear_apart=True, residual_out=Rc)
            t_contact += time.perf_counter() - t0
            bad_any = ev.failed is not None and bool(np.any(ev.failed))
            if bad_any:
                bad = iface.slaves[ev.pair_slave[np.asarray(ev.failed, bool)]]
                reasons.append(f"contact {iface.name!r} at node(s) "
                               f"{', '.join(str(int(b)) for b in bad[:5])}"
                               f"{' ...' if len(bad) > 5 else ''}")
            if len(ev.rows):
                # the residual vectors added into Rc pair after pair (what a compiled pass
                # of the bonds does in itself: the same bits either way)
                if not ev.scattered:
                    np.add.at(Rc, ev.rows, ev.res)
                if tangent:
                    with_entries.append(ev)
            failed |= bad_any
        if self.T is not None:
            R += self.TT @ Rc
        K = self._assemble(with_entries, parts) if tangent else None
        if self.stabilisation is not None:
            k, idx, U_n = self.stabilisation
            R[idx] += k * (U[idx] - U_n[idx])
        self.timing["contact"] += t_contact
        self.timing["assembly"] += time.perf_counter() - t_start - t_contact
        changes = sum(i.changes for i in self.interfaces)
        plastic = sum(int(np.count_nonzero(i._last_flags & (FLAG_YIELD_N | FLAG_SLIP)))
                      for i in self.interfaces)
        info = {"failed": failed, "changes": changes, "plastic": plastic,
                "signature": hash(b"".join(i._last_flags.tobytes() for i in self.interfaces))}
        if reasons:
            info["failed_reason"] = "local return mapping failed at " + "; ".join(reasons)
        self._memo = _Memo(U.copy(), R.copy(), K, parts, dict(info),
                           () if tangent else tuple(i._last_st for i in self.interfaces))
        return R, K, info

    def _assemble(self, evs, parts):
        """The tangent (as :meth:`residual` returns it) from the entries of the interfaces'
        evaluations ``evs`` (those with pairs)."""
        rows = [ev.K_rows for ev in evs]
        cols = [ev.K_cols for ev in evs]
        vals = [ev.K_vals for ev in evs]
        pairs = [ev.K_pairs for ev in evs]
        lins = [ev.K_lin for ev in evs]
        base = self._tangent_base()
        if parts and self.stabilisation is None:  # then base is K_bodies
            if not rows:
                return SplitMatrix(self.K_bodies, sp.csr_matrix(base.shape))
            # the rest made when asked for, and its blocks for the stepper's split without
            # it (the values are this evaluation's own arrays: they stay as they are)
            pat = self._contact_pattern(rows, cols, base)
            return SplitMatrix(self.K_bodies,
                               functools.partial(pat.contact_matrix, vals, pairs, lins),
                               functools.partial(pat.contact_blocks, vals, pairs, lins))
        return (self._contact_tangent(rows, cols, vals, base, pairs, lins) if rows
                else base.copy())

    def tangent(self, U, parts: bool = False):
        """The tangent at U: when the last evaluation was :meth:`residual` at this U bit for
        bit without a tangent, and nothing has changed since (as ``reuse``), it is made from
        that evaluation's kinematics and law output (ContactInterface.tangent_of_last: the
        same bits as an evaluation with the tangent, without the law's second evaluation);
        else by a new evaluation (which also makes the interfaces' trial history U's).
        Counted in ``counts["tangents"]`` either way (``counts["tangents_after"]``: made
        afterwards)."""
        m = self._memo
        if (m is not None and m.K is not None and m.parts == parts
                and np.array_equal(m.U, U)):  # made already
            return m.K
        if (m is not None and m.K is None and m.states
                and len(m.states) == len(self.interfaces)
                and all(i._last_st is st for i, st in zip(self.interfaces, m.states, strict=True))
                and np.array_equal(m.U, U)):
            t0 = time.perf_counter()
            evs = [i.tangent_of_last(linear_apart=True) for i in self.interfaces]
            t1 = time.perf_counter()
            if all(ev is not None for ev in evs):
                K = self._assemble([ev for ev in evs if len(ev.rows)], parts)
                self.counts["tangents"] += 1
                self.counts["tangents_after"] += 1
                self._memo = _Memo(m.U, m.R, K, parts, m.info)
                self.timing["contact"] += t1 - t0
                self.timing["assembly"] += time.perf_counter() - t1
                return K
        return self.residual(U, tangent=True, parts=parts)[1]

    def _bodies_apply(self, U):
        """``K_bodies U``: bodies that apply their stiffness themselves (condensed disk
        groups: one dense product per template) do, the others' by the sparse product."""
        if self._apply is None:
            fast = []
            for i, b in enumerate(self.bodies):
                sl = slice(int(self.body_offset[i]), int(self.body_offset[i]) + b.n_dofs)
                f = getattr(b, "stiffness_apply", None)
                if f is not None and f(np.zeros(b.n_dofs)) is not None:
                    fast.append((sl, f))
            keep = np.ones(self.n_dofs)  # the rows the sparse product still makes
            for sl, _ in fast:
                keep[sl] = 0.0
            K_rest = self.K_bodies
            if fast:
                K_rest = (sp.diags(keep) @ self.K_bodies).tocsr()
                K_rest.eliminate_zeros()
            self._apply = (fast, K_rest if K_rest.nnz or not fast else None)
        fast, K_rest = self._apply
        R = K_rest @ U if K_rest is not None else np.zeros(self.n_dofs)
        for sl, f in fast:
            R[sl] += f(U[sl])
        return R

    def _tangent_base(self):
        """The tangent's constant part: the bodies' stiffness and the stabilising springs
        (one object while they hold: the tangent pattern is built on it)."""
        if self._K_base is None:
            K = self.K_bodies
            if self.stabilisation is not None:
                k, idx, _ = self.stabilisation
                K = (K + sp.csr_matrix((k, (idx, idx)), shape=K.shape)).tocsr()
            self._K_base = K
        return self._K_base

    def _contact_tangent(self, rows, cols, vals, base, pairs=None, lins=None):
        """``base + T^T K_c T`` of the contact entries, always through a TangentPattern
        (built for new pairs, reused while they hold): the tangent's round-off then depends
        on the current entries only, not on what was evaluated before, so that a resumed
        run is bit for bit the uninterrupted one. The constant part is in the pattern (a
        sum of two sparse matrices per tangent was 15 ms of the 1250 condensed disks')."""
        return self._contact_pattern(rows, cols, base).matrix(vals, pairs, lins)

    def _contact_pattern(self, rows, cols, base):
        pat = self._pattern
        if pat is None or not pat.matches(rows, cols, base):
            pat = self._pattern = TangentPattern(self.n_dofs, self.T, rows, cols, base)
            self.pattern_builds += 1
        return pat

    def yielding_bonds(self) -> set:
        """(interface index, bond) of the bonds with a node yielding in the normal direction
        at the last evaluation, for interfaces that know their bonds (``bond_id``)."""
        out = set()
        for k, iface in enumerate(self.interfaces):
            bid = getattr(iface, "bond_id", None)
            if bid is None:
                continue
            y = (iface._last_flags & FLAG_YIELD_N) > 0
            out.update((k, int(b)) for b in np.unique(bid[y]))
        return out

    def last_flags(self) -> list:
        """The interfaces' state flags of the last evaluation (copies): what the next
        evaluation counts its ``changes`` against."""
        return [i._last_flags.copy() for i in self.interfaces]

    def set_last_flags(self, flags) -> None:
        """Put back :meth:`last_flags`, as if the evaluation they came from were the last
        (the stepper, when it takes a retried step's predictor from the first attempt)."""
        self._memo = None
        for iface, f in zip(self.interfaces, flags, strict=True):
            iface._last_flags = f.copy()

    def begin_step(self, U):
        self._memo = None
        if self.stabilisation is not None:
            self.stabilisation[2][:] = U
        Uc = self.contact_U(U)
        for iface in self.interfaces:
            iface.begin_step(Uc)

    def freeze_breakage(self, on: bool):
        """While on, a bond that breaks in an iteration stays broken for the rest of the
        attempt (the stepper's remedy for active-set cycling at bond breakage)."""
        self._memo = None
        for iface in self.interfaces:
            iface.freeze_breakage = on

    def commit(self):
        self._memo = None
        for iface in self.interfaces:
            iface.commit()

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """The history after a converged step (copies): every interface's committed state
        (:meth:`ContactInterface.state_dict`) and the stabilising springs' anchors. The
        rest of the scene (meshes, stiffness, bonds' set-up) is rebuilt from the case."""
        anchors = None if self.stabilisation is None else self.stabilisation[2].copy()
        return {"interfaces": [i.state_dict() for i in self.interfaces],
                "stabilisation_anchors": anchors}

    def load_state_dict(self, d) -> None:
        """Restore :meth:`state_dict` into a scene built the same way (``ValueError`` if it
        is not: other interfaces, slave counts or stabilisation)."""
        self._memo = None
        saved = d["interfaces"]
        if [s["name"] for s in saved] != [i.name for i in self.interfaces]:
            raise ValueError(f"contact interfaces {[s['name'] for s in saved]} saved, "
                             f"{[i.name for i in self.interfaces]} built")
        anchors = d.get("stabilisation_anchors")
        if (anchors is None) != (self.stabilisation is None):
            raise ValueError("stabilising springs: saved and built scenes differ")
        for iface, s in zip(self.interfaces, saved, strict=True):
            iface.load_state_dict(s)
        if anchors is not None:
            if np.shape(anchors) != (self.n_dofs,):
                raise ValueError("stabilising springs: saved anchors of another size")
            self.stabilisation[2][:] = anchors

    def fingerprint(self) -> str:
        """SHA-256 of what a saved history refers to: the DOF layout, the contact node
        table (reference coordinates, as read from the meshes), the sparsity of the bodies'
        stiffness and every interface's discrete set-up (slaves, segments, bonds). Two
        scenes built from the same case and the same meshes give the same value (values
        computed from these, such as the stiffness, are left out: they may differ in the
        last bit between machines without the model being another)."""
        import hashlib

        h = hashlib.sha256()

        def add(label, a):
            a = np.ascontiguousarray(a)
            h.update(f"{label}:{a.dtype.str}:{a.shape}".encode())
            h.update(a.tobytes())

        add("n_dofs", np.array([self.n_dofs]))
        add("X", self.X)
        add("dofs", self.dofs)
        if self.T is not None:
            add("T.indices", self.T.indices)
        K = self.K_bodies.tocsr()
        add("K.indptr", K.indptr)
        add("K.indices", K.indices)
        for iface in self.interfaces:
            for k, a in iface.setup_arrays().items():
                add(f"{iface.name}.{k}", a)
        if self.stabilisation is not None:
            add("stabilisation.dofs", self.stabilisation[1])
        return h.hexdigest()
