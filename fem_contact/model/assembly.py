"""Assemblies of disks: copies of meshed template disks, as full, condensed or rigid bodies.

A :class:`DiskTemplate` is one scikit-fem disk (centred at the origin) with its boundary
ring in counter-clockwise order; every disk of an assembly is a translated copy of the
template of its *size class* (one class for lattices of equal disks, a few for random
polydisperse packings), so everything per disk (stiffness, condensation, windows) is
computed once per class and broadcast over its copies.

A :class:`DiskGroup` is all the copies as *one* scene body (no Python loop over disks):

* ``full``: every FE node of every copy is an unknown; ``K`` is block diagonal, one
  template stiffness per copy (``K = I_N (x) K_template`` for one class);
* ``condensed``: only the boundary nodes that can touch (the contact windows) are unknowns;
  the interior is eliminated exactly by static condensation,
  ``S = K_bb - K_bi K_ii^-1 K_ib`` (computed once per template, dense, reused for every
  copy), and recovered for output by ``u_i = -K_ii^-1 K_ib u_b``. For linear bodies this is
  the full model to round-off;
* ``rigid``: three unknowns per disk ``(u_x, u_y, theta)`` at its centre; its contact nodes
  move rigidly, ``u = u_c + theta e_z x (X - X_c)`` (small rotation, like the small-strain
  FE bodies). The contact node table gets the same window nodes as ``condensed``; the
  scene maps them by :meth:`DiskGroup.node_map` (``U_table = T q``).

:func:`pair_contacts` builds one :class:`~fem_contact.model.contact.ContactInterface` for
all disk-disk pairs (one contact group per pair), :func:`platen_contacts` one for the
disks against rigid platens. Bonds are geometric (half-width ``lambda min(R_i, R_j)``
about the initial contact point of each pair, as in ``orchestration.build._bond`` and in
bonded-particle models).
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem_contact.kernels.two_level import apply_copies, copies_range
from fem_contact.model.bodies import ElasticBody
from fem_contact.model.contact import ContactInterface

log = logging.getLogger(__name__)

BODY_MODELS = ("full", "condensed", "rigid")
#: rigid grains are written to VTK as a fan of this many triangles about the centre (their
#: motion is three numbers; the meshed template, refined at the contacts, would make the
#: bodies file ~30 x larger: 15.6 MB per step for the 1250-disk specimen, measured)
RIGID_OUTPUT_SEGMENTS = 32


def _angle_diff(a, b):
    """|a - b| wrapped to [0, pi]."""
    d = np.mod(a - b + np.pi, 2 * np.pi) - np.pi
    return np.abs(d)


class DiskTemplate:
    """One meshed disk centred at the origin, shared by all copies.

    ``directions`` [rad]: the directions in which a copy can touch a neighbour or a platen
    (the lattice's); a boundary node is in a *window* when it lies within ``window`` [rad]
    of one of them. ``directions=None``: the whole boundary can touch.
    """

    def __init__(self, body: ElasticBody, radius: float, directions=None, window=np.pi / 6):
        self.body = body
        self.radius = float(radius)
        self.window = float(window)
        self.thickness = body.thickness
        seg = body.boundary_segments("surface")  # CCW, consecutive
        self.ring = seg[:, 0].copy()  # ring node k -> body node
        self.ring_segments = np.column_stack([np.arange(len(seg)),
                                              np.roll(np.arange(len(seg)), -1)])
        if not np.array_equal(self.ring[self.ring_segments[:, 1]], seg[:, 1]):
            raise ValueError("disk template: the boundary is not one closed chain")
        nodes, w = body.tributary_weights("surface")
        wmap = np.zeros(body.n_nodes)
        wmap[nodes] = w
        self.ring_weight = wmap[self.ring]
        Xr = body.X[self.ring]
        self.ring_theta = np.arctan2(Xr[:, 1], Xr[:, 0])
        self.directions = None if directions is None else np.asarray(directions, float)
        if self.directions is None:
            in_win = np.ones(len(self.ring), dtype=bool)
        else:
            in_win = (_angle_diff(self.ring_theta[:, None], self.directions[None, :])
                      <= self.window).any(axis=1)
        self.retained_ring = np.nonzero(in_win)[0]  # ring positions kept by condensed/rigid
        self._condensed = None

    # ------------------------------------------------------------------ condensation
    def condensation(self):
        """(S, P): the boundary stiffness (2 n_b x 2 n_b, dense) of the retained nodes and
        the interior recovery P (2 n_i x 2 n_b, dense), ``u_i = P u_b``; computed once."""
        if self._condensed is None:
            t0 = time.perf_counter()
            b = self.body
            rn = self.ring[self.retained_ring]
            bd = np.stack([2 * rn, 2 * rn + 1], axis=1).ravel()
            mask = np.ones(b.n_dofs, dtype=bool)
            mask[bd] = False
            idof = np.nonzero(mask)[0]
            K = b.K.tocsr()
            Kbb = K[bd][:, bd].toarray()
            Kib = K[idof][:, bd].toarray()
            lu = spla.splu(K[idof][:, idof].tocsc())
            P = -lu.solve(Kib)
            S = Kbb + K[bd][:, idof] @ P
            S = 0.5 * (S + S.T)  # symmetric to round-off; make it exactly so
            self._condensed = (S, P, bd, idof)
            log.info("condensed disk: %d boundary DOFs of %d in %.3f s", len(bd), b.n_dofs,
                     time.perf_counter() - t0)
        return self._condensed

    def rigid_modes(self) -> np.ndarray:
        """(2 n_b, 3): the rigid motions (u_x, u_y, theta about the centre, small rotation)
        of the retained boundary nodes, in the condensed stiffness' DOF order."""
        X = self.body.X[self.ring[self.retained_ring]]
        Rm = np.zeros((2 * len(X), 3))
        Rm[0::2, 0] = 1.0
        Rm[1::2, 1] = 1.0
        Rm[0::2, 2], Rm[1::2, 2] = -X[:, 1], X[:, 0]
        return Rm

    def smoother_inverse(self) -> np.ndarray:
        """The inverse of ``S + beta Q Q^T`` (dense, once per template): the condensed
        stiffness with its rigid modes (``Q``: their orthonormal basis) pinned by a
        stiffness ``beta`` = the mean diagonal of ``S``. The two-level solver's smoother
        (kernels/two_level.py): the coarse level takes the rigid modes, so any beta > 0
        does (measured: beta / mean diag = 1 and 0.1 converge alike)."""
        if getattr(self, "_smoother", None) is None:
            S = np.asarray(self.condensation()[0])
            Q, _ = np.linalg.qr(self.rigid_modes())
            beta = float(np.mean(np.diag(S)))
            self._smoother = np.linalg.inv(S + beta * (Q @ Q.T))
        return self._smoother


class DiskGroup:
    """All copies of one or more templates at ``centres`` (N, 2), as one scene body (see
    module doc).

    ``template``: a :class:`DiskTemplate` (every copy the same disk), or a sequence of them,
    one per size class, with ``classes`` (N,) the class of each copy (default all 0).
    Copy ``c``'s table nodes are ``copy_offset[c] + arange(n_local_class[classes[c]])``
    (``table_nodes`` maps a template node of a copy to its table node through the padded
    slot table ``slot_table`` (n_classes, max template nodes)); ``K`` is block diagonal in
    copy order, one block per copy (its class's stiffness or condensed stiffness); a rigid
    copy has three unknowns whatever its class. With one template everything is as for
    equal disks: ``n_local`` is the (one) number of table nodes per copy and ``template``
    the template; with several ``n_local`` is None and ``template`` is the first one.

    Scene protocol: ``n_nodes``, ``n_dofs``, ``X`` (the contact node table's part),
    ``K`` (constant), ``order``, ``thickness``, :meth:`node_map`, :meth:`output`.
    """

    def __init__(self, template, centres, model: str = "rigid", name: str = "assembly",
                 classes=None):
        if model not in BODY_MODELS:
            raise ValueError(f"unknown body model {model!r}; choose one of {BODY_MODELS}")
        templates = [template] if isinstance(template, DiskTemplate) else list(template)
        if not templates:
            raise ValueError("a disk group needs at least one template")
        self.templates = templates
        self.template = t = templates[0]
        self.n_classes = nk = len(templates)
        self.centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        self.model = model
        self.name = name
        self.order = t.body.order
        self.thickness = t.thickness
        if any(tk.body.order != self.order or tk.thickness != self.thickness
               for tk in templates):
            raise ValueError("the templates of a disk group must share element order and "
                             "thickness")
        N = len(self.centres)
        self.n_copies = N
        cl = (np.zeros(N, dtype=np.int64) if classes is None
              else np.asarray(classes, dtype=np.int64).reshape(-1))
        if cl.shape != (N,) or (N and (cl.min() < 0 or cl.max() >= nk)):
            raise ValueError(f"classes must be (N,) = ({N},) integers in [0, {nk})")
        self.classes = cl
        self.radii = np.array([tk.radius for tk in templates])[cl]
        locs, Kts = [], []
        for tk in templates:  # set-up, once per size class
            b = tk.body
            if model == "full":
                locs.append(np.arange(b.n_nodes))  # table slot -> template node
                Kts.append(b.K)
            else:
                locs.append(tk.ring[tk.retained_ring])
                Kts.append(sp.csr_matrix(tk.condensation()[0]) if model == "condensed"
                           else None)
        self.locals = locs
        self.local = locs[0]
        self.n_local_class = np.array([len(x) for x in locs], dtype=np.int64)
        self.n_local = int(self.n_local_class[0]) if nk == 1 else None
        nt = np.array([tk.body.n_nodes for tk in templates], dtype=np.int64)
        self.slot_table = -np.ones((nk, int(nt.max())), dtype=np.int64)
        for k, x in enumerate(locs):
            self.slot_table[k, x] = np.arange(len(x))
        self.slot = self.slot_table[0, :nt[0]]  # template node -> table slot (class 0)
        counts = self.n_local_class[cl]
        self.copy_offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.n_nodes = int(counts.sum())
        self.node_copy = np.repeat(np.arange(N), counts)  # table node -> copy
        if nk == 1:
            Xl = t.body.X[self.local]
            self.X_local = np.tile(Xl, (N, 1))
            self.X = (self.centres[:, None, :] + Xl[None, :, :]).reshape(-1, 2)
        else:
            Xpad = np.zeros((nk, int(self.n_local_class.max()), 2))
            for k, tk in enumerate(templates):
                Xpad[k, :len(locs[k])] = tk.body.X[locs[k]]
            rank = np.arange(self.n_nodes) - self.copy_offset[self.node_copy]
            self.X_local = Xpad[cl[self.node_copy], rank]  # relative to the copy's centre
            self.X = self.centres[self.node_copy] + self.X_local
        self.n_elements = int(np.array([tk.body.n_elements for tk in templates])[cl].sum())
        if model == "rigid":
            self.n_dofs = 3 * N
            self.K = sp.csr_matrix((self.n_dofs, self.n_dofs))
        else:
            self.n_dofs = 2 * self.n_nodes
            if nk == 1:
                self.K = sp.kron(sp.identity(N, format="csr"), Kts[0], format="csr")
            else:  # block diagonal in copy order: one COO block per class, shifted
                rows, cols, vals = [], [], []
                d0 = 2 * self.copy_offset
                for k, Kt in enumerate(Kts):
                    ck = np.nonzero(cl == k)[0]
                    if not len(ck):
                        continue
                    c = sp.coo_matrix(Kt)
                    rows.append((d0[ck][:, None] + c.row[None, :]).ravel())
                    cols.append((d0[ck][:, None] + c.col[None, :]).ravel())
                    vals.append(np.tile(c.data, len(ck)))
                self.K = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                               np.concatenate(cols))),
                                       shape=(self.n_dofs, self.n_dofs))
        self._ring_tables = None
        self._stiffness_blocks = None  # stiffness_apply's blocks

    def stiffness_apply(self, u):
        """``K u`` by one dense matrix product per class of condensed copies (their blocks
        are the template's condensed stiffness: 1250 copies of 52 x 52, 0.45 ms against
        3.3 ms for the sparse product of the 3.4 M entries; the two-level solver's
        :func:`~fem_contact.kernels.two_level.apply_copies`); None for other models (their
        blocks are sparse: the sparse product)."""
        if self.model != "condensed":
            return None
        if self._stiffness_blocks is None:  # per class: (its copies' DOFs, S), made once
            blocks = []
            for k, tk in enumerate(self.templates):
                ck = np.nonzero(self.classes == k)[0]
                if len(ck):
                    S = tk.condensation()[0]
                    blocks.append((2 * self.copy_offset[ck][:, None]
                                   + np.arange(S.shape[0])[None, :], S))
            self._stiffness_blocks = (blocks, [copies_range(idx) for idx, _ in blocks])
        blocks, ranges = self._stiffness_blocks
        return apply_copies(blocks, np.asarray(u, dtype=float), ranges)

    @property
    def n_output_nodes(self) -> int:
        """Points of :meth:`output`: every FE node of every copy, or for rigid copies the
        centre and the fan's rim (``n_nodes`` is the contact node table's part)."""
        if self.model == "rigid":
            return int(np.array([len(_rigid_fan(tk)[0]) for tk in self.templates])
                       [self.classes].sum())
        return int(np.array([tk.body.n_nodes for tk in self.templates])[self.classes].sum())

    @property
    def n_output_elements(self) -> int:
        """Cells of :meth:`output`."""
        if self.model == "rigid":
            return int(np.array([len(_rigid_fan(tk)[1]) for tk in self.templates])
                       [self.classes].sum())
        return int(np.array([tk.body.n_elements for tk in self.templates])
                   [self.classes].sum())

    # ------------------------------------------------------------------ maps
    def table_nodes(self, copies, template_nodes):
        """Group-local table node of template node(s) of copy(ies) (broadcast; -1: none)."""
        copies = np.asarray(copies)
        if self.n_classes == 1:
            s = self.slot[np.asarray(template_nodes)]
            return np.where(s >= 0, copies * self.n_local + s, -1)
        s = self.slot_table[self.classes[copies], np.asarray(template_nodes)]
        return np.where(s >= 0, self.copy_offset[copies] + s, -1)

    def ring_tables(self):
        """Per class ring data padded to the longest ring (n_classes, n_ring_max): ring
        node -> template node, its angle, weight, retained flag, the ring's segments
        (n_classes, n_ring_max, 2) and their validity, the ring lengths, windows, radii."""
        if self._ring_tables is None:
            T = self.templates
            nr = np.array([len(tk.ring) for tk in T], dtype=np.int64)
            m = int(nr.max())
            nk = len(T)
            ring = np.zeros((nk, m), dtype=np.int64)
            th = np.zeros((nk, m))
            w = np.zeros((nk, m))
            inr = np.zeros((nk, m), dtype=bool)
            rs = np.zeros((nk, m, 2), dtype=np.int64)
            sv = np.zeros((nk, m), dtype=bool)
            for k, tk in enumerate(T):  # a handful of classes
                n = nr[k]
                ring[k, :n], th[k, :n], w[k, :n] = tk.ring, tk.ring_theta, tk.ring_weight
                inr[k, tk.retained_ring] = True
                rs[k, :n], sv[k, :n] = tk.ring_segments, True
            self._ring_tables = {
                "ring": ring, "theta": th, "weight": w, "retained": inr, "segments": rs,
                "seg_valid": sv, "n_ring": nr,
                "window": np.array([tk.window for tk in T]),
                "radius": np.array([tk.radius for tk in T])}
        return self._ring_tables

    def node_map(self):
        """None (the table's DOFs are unknowns), or for rigid disks (cols, coef)
        (2 n_nodes, 2): ``u_x = u_c - theta (Y - Y_c)``, ``u_y = v_c + theta (X - X_c)``."""
        if self.model != "rigid":
            return None
        return self._rigid_map()

    def _rigid_map(self):
        """(cols, coef) (2 n_nodes, 2): each table DOF as a rigid motion of its copy's
        (u_c, v_c, theta) at 3 c .. 3 c + 2 (the rigid model's unknowns; the condensed
        model's coarse space)."""
        n_t = self.n_nodes
        Xl = self.X_local  # relative to the centre
        j = self.node_copy
        cols = np.empty((2 * n_t, 2), dtype=np.int64)
        coef = np.empty((2 * n_t, 2))
        cols[0::2, 0], cols[0::2, 1] = 3 * j, 3 * j + 2
        cols[1::2, 0], cols[1::2, 1] = 3 * j + 1, 3 * j + 2
        coef[0::2, 0], coef[0::2, 1] = 1.0, -Xl[:, 1]
        coef[1::2, 0], coef[1::2, 1] = 1.0, Xl[:, 0]
        return cols, coef

    def coarse_modes(self):
        """For the two-level solver (condensed copies only): ``(P, blocks)`` with ``P``
        (n_dofs, 3 N) the rigid motions of every copy's DOFs (its columns: u_x, u_y, theta
        of copy c at 3 c .. 3 c + 2) and ``blocks`` ``[(dofs (copies, d), B_inv (d, d)),
        ...]`` one entry per class: the group-local DOFs of its copies in template order
        and the template's :meth:`DiskTemplate.smoother_inverse`."""
        if self.model != "condensed":
            raise ValueError(f"coarse modes are for condensed disks, not {self.model!r}")
        cols, coef = self._rigid_map()
        rows = np.repeat(np.arange(self.n_dofs), cols.shape[1])
        P = sp.csr_matrix((coef.ravel(), (rows, cols.ravel())),
                          shape=(self.n_dofs, 3 * self.n_copies))
        blocks = []
        for k, tk in enumerate(self.templates):
            ck = np.nonzero(self.classes == k)[0]
            if not len(ck):
                continue
            d = 2 * int(self.n_local_class[k])
            blocks.append((2 * self.copy_offset[ck][:, None] + np.arange(d)[None, :],
                           tk.smoother_inverse()))
        return P, blocks

    # ------------------------------------------------------------------ output
    def _class_displacements(self, u, k):
        """(copies of class k, (N_k, n_template_nodes_k, 2) displacements of their FE
        nodes)."""
        tk = self.templates[k]
        b = tk.body
        ck = np.nonzero(self.classes == k)[0]
        if self.model == "rigid":
            q = u.reshape(-1, 3)[ck]
            ux = q[:, 0:1] - q[:, 2:3] * b.X[None, :, 1]
            uy = q[:, 1:2] + q[:, 2:3] * b.X[None, :, 0]
            return ck, np.stack([ux, uy], axis=2)
        n = int(self.n_local_class[k])
        ub = u[(2 * self.copy_offset[ck])[:, None] + np.arange(2 * n)[None, :]]
        if self.model == "full":
            return ck, ub.reshape(len(ck), b.n_nodes, 2)
        S, P, bd, idof = tk.condensation()
        full = np.empty((len(ck), b.n_dofs))
        full[:, bd] = ub
        full[:, idof] = ub @ P.T
        return ck, full.reshape(len(ck), b.n_nodes, 2)

    def template_displacements(self, u) -> np.ndarray:
        """(N, n_template_nodes, 2) displacement of every FE node of every copy. Several
        classes: (N, largest template, 2), copy c's first rows its class's nodes, the rest
        padded with its :meth:`centre_displacements`."""
        b = self.template.body
        N = self.n_copies
        if self.n_classes > 1:
            nt = max(tk.body.n_nodes for tk in self.templates)
            out = np.repeat(self.centre_displacements(u)[:, None, :], nt, axis=1)
            for k, tk in enumerate(self.templates):
                ck, ud = self._class_displacements(u, k)
                out[ck, :tk.body.n_nodes] = ud
            return out
        if self.model == "full":
            return u.reshape(N, b.n_nodes, 2)
        if self.model == "rigid":
            q = u.reshape(N, 3)
            X = b.X
            ux = q[:, 0:1] - q[:, 2:3] * X[None, :, 1]
            uy = q[:, 1:2] + q[:, 2:3] * X[None, :, 0]
            return np.stack([ux, uy], axis=2)
        S, P, bd, idof = self.template.condensation()
        ub = u.reshape(N, 2 * self.n_local)
        full = np.empty((N, b.n_dofs))
        full[:, bd] = ub
        full[:, idof] = ub @ P.T
        return full.reshape(N, b.n_nodes, 2)

    def centre_displacements(self, u) -> np.ndarray:
        """(N, 2) displacement of each copy's centre: the rigid unknowns, or for FE disks
        that of its template's node nearest the centre."""
        if self.model == "rigid":
            return u.reshape(-1, 3)[:, :2].copy()
        out = np.zeros((self.n_copies, 2))
        for k, tk in enumerate(self.templates):
            ic = int(np.argmin(np.linalg.norm(tk.body.X, axis=1)))
            if self.model == "condensed":
                # that node's two DOFs only: boundary unknowns, or their interior recovery's
                # two rows (the whole recovery was 2.9 ms of each force-chain snapshot of
                # the 1250 condensed disks)
                ck = np.nonzero(self.classes == k)[0]
                n = int(self.n_local_class[k])
                ub = u[(2 * self.copy_offset[ck])[:, None] + np.arange(2 * n)[None, :]]
                _, P, bd, idof = tk.condensation()
                for j, d in enumerate((2 * ic, 2 * ic + 1)):
                    at = np.flatnonzero(bd == d)
                    out[ck, j] = (ub[:, at[0]] if len(at)
                                  else ub @ P[np.searchsorted(idof, d)])
                continue
            ck, ud = self._class_displacements(u, k)
            out[ck] = ud[:, ic]
        return out

    def output(self, u):
        """(points (N n_t, 2), (cell type, connectivity), point fields) of all copies:
        displacement and stress (nodal average per disk; NaN for rigid disks). Several
        classes: copy after copy, each with its class's mesh. Rigid copies: a fan of
        :data:`RIGID_OUTPUT_SEGMENTS` triangles between the centre and ring nodes of the
        template (their motion is exact at every point; stress NaN)."""
        if self.model == "rigid":
            return self._output_rigid(u)
        if self.n_classes > 1:
            return self._output_classes(u)
        b = self.template.body
        N, nt = self.n_copies, b.n_nodes
        ud = self.template_displacements(u)
        pts = (self.centres[:, None, :] + b.X[None]).reshape(-1, 2)
        ctype, conn = b.vtk_cells()
        cells = (conn[None] + (nt * np.arange(N))[:, None, None]).reshape(-1, conn.shape[1])
        if self.model == "rigid":
            stress = np.full((N * nt, 4), np.nan)
            vm = np.full(N * nt, np.nan)
        else:
            st = b.nodal_stresses(ud)
            stress = np.stack([st["sigma_xx"], st["sigma_yy"], st["sigma_xy"],
                               st["sigma_zz"]], axis=1)
            vm = st["von_mises"]
        fields = {"displacement": ud.reshape(-1, 2), "stress": stress, "von_mises": vm}
        return pts, (ctype, cells), fields

    def _output_classes(self, u):
        T = self.templates
        nt = np.array([tk.body.n_nodes for tk in T], dtype=np.int64)[self.classes]
        off = np.concatenate([[0], np.cumsum(nt)[:-1]]).astype(np.int64)
        n_pts = int(nt.sum())
        pts = np.empty((n_pts, 2))
        disp = np.empty((n_pts, 2))
        stress = np.full((n_pts, 4), np.nan)
        vm = np.full(n_pts, np.nan)
        cells, cell_copy, ctypes = [], [], set()
        for k, tk in enumerate(T):  # once per size class
            b = tk.body
            ck, ud = self._class_displacements(u, k)
            if not len(ck):
                continue
            idx = off[ck][:, None] + np.arange(b.n_nodes)[None, :]
            pts[idx] = self.centres[ck][:, None, :] + b.X[None]
            disp[idx] = ud
            if self.model != "rigid":
                st = b.nodal_stresses(ud)
                stress[idx.ravel()] = np.stack([st["sigma_xx"], st["sigma_yy"],
                                                st["sigma_xy"], st["sigma_zz"]], axis=1)
                vm[idx.ravel()] = st["von_mises"]
            ctype, conn = b.vtk_cells()
            ctypes.add(ctype)
            cells.append((conn[None] + off[ck][:, None, None]).reshape(-1, conn.shape[1]))
            cell_copy.append(np.repeat(ck, len(conn)))
        if len(ctypes) != 1:
            raise ValueError(f"the templates' cell types differ: {sorted(ctypes)}")
        order = np.argsort(np.concatenate(cell_copy), kind="stable")  # copy after copy
        cells = np.concatenate(cells)[order]
        fields = {"displacement": disp, "stress": stress, "von_mises": vm}
        return pts, (ctypes.pop(), cells), fields


    def _output_rigid(self, u):
        q = u.reshape(-1, 3)
        fans = [_rigid_fan(tk) for tk in self.templates]
        npt = np.array([len(f[0]) for f in fans], dtype=np.int64)[self.classes]
        off = np.concatenate([[0], np.cumsum(npt)[:-1]]).astype(np.int64)
        n_pts = int(npt.sum())
        pts = np.empty((n_pts, 2))
        disp = np.empty((n_pts, 2))
        cells, cell_copy = [], []
        for k, (Xo, tri) in enumerate(fans):  # once per size class
            ck = np.nonzero(self.classes == k)[0]
            if not len(ck):
                continue
            idx = off[ck][:, None] + np.arange(len(Xo))[None, :]
            pts[idx] = self.centres[ck][:, None, :] + Xo[None]
            qk = q[ck]
            disp[idx, 0] = qk[:, 0:1] - qk[:, 2:3] * Xo[None, :, 1]
            disp[idx, 1] = qk[:, 1:2] + qk[:, 2:3] * Xo[None, :, 0]
            cells.append((tri[None] + off[ck][:, None, None]).reshape(-1, 3))
            cell_copy.append(np.repeat(ck, len(tri)))
        order = np.argsort(np.concatenate(cell_copy), kind="stable")  # copy after copy
        fields = {"displacement": disp, "stress": np.full((n_pts, 4), np.nan),
                  "von_mises": np.full(n_pts, np.nan)}
        return pts, ("triangle", np.concatenate(cells)[order]), fields


def _rigid_fan(template: DiskTemplate):
    """(points (m + 1, 2) relative to the centre: the centre, then m ring nodes evenly
    spaced along the ring; triangles (m, 3)), m = min(RIGID_OUTPUT_SEGMENTS, ring)."""
    nr = len(template.ring)
    m = min(RIGID_OUTPUT_SEGMENTS, nr)
    pick = template.ring[np.floor(np.arange(m) * nr / m).astype(np.int64)]
    Xo = np.vstack([np.zeros((1, 2)), template.body.X[pick]])
    i = np.arange(m)
    tri = np.stack([np.zeros(m, dtype=np.int64), 1 + i, 1 + (i + 1) % m], axis=1)
    return Xo, tri


# ---------------------------------------------------------------------------------- contacts
def _bond_fraction(Xs, centre, weights, thickness, lam_r):
    """Fraction of each slave node's tributary length inside the bond (half-width lam_r
    about ``centre``): the bonded area is about 2 lam_r t whatever the mesh (exactly where
    the tributary lengths are centred on their nodes; measured up to 2.2 % off on the macro
    lattice's meshes otherwise: :func:`_moment_weights` then makes it exact)."""
    dist = np.linalg.norm(Xs - centre, axis=1)
    L = weights / thickness
    return np.clip((lam_r - (dist - 0.5 * L)) / L, 0.0, 1.0)


def _moment_weights(Xs, centre, tangent, weights, bonded, bond, thickness, lam_r):
    """The bonded nodes' weights ``w`` (S,) such that each bond (nodes of one ``bond`` id)
    integrates exactly to its second moment: area ``2 lam t``, first moment 0 and second
    moment ``(2 lam)^3 t / 12`` about its centre along its tangent (``s``: a node's distance
    along it from ``centre``; ``lam``: the bond's half-width ``lam_r``). Then a bond's
    elastic force and moment under any rigid relative motion of its two sides (a linear
    gap along it) are the continuous bond's, whatever the contact mesh.

    The least-squares change of the given (tributary) weights that does so, ``w + a + b s
    + c s^2`` per bond. A bond that cannot hold all three with positive weights (fewer than
    three nodes, or nodes bunched at one end) holds area and centroid (``w + a + b s``);
    one that cannot hold even these keeps its weights. Unbonded nodes keep theirs."""
    w = np.array(weights, dtype=float)
    idx = np.nonzero(bonded)[0]
    if len(idx) == 0:
        return w
    _, inv = np.unique(np.asarray(bond)[idx], return_inverse=True)
    nb = int(inv.max()) + 1
    lam = np.zeros(nb)
    lam[inv] = np.asarray(lam_r, dtype=float)[idx]
    # dimensionless: x = s / lam, weights in units of lam t (a well-scaled Gram matrix)
    x = np.einsum("ij,ij->i", Xs[idx] - centre[idx], tangent[idx]) / lam[inv]
    unit = lam[inv] * thickness
    px = x[:, None] ** np.arange(5)[None, :]
    G = np.stack([np.bincount(inv, weights=px[:, k], minlength=nb) for k in range(5)], 1)
    have = np.stack([np.bincount(inv, weights=w[idx] / unit * px[:, k], minlength=nb)
                     for k in range(3)], axis=1)
    want = np.array([2.0, 0.0, 2.0 / 3.0])  # int_{-1}^{1} x^k dx
    count = np.bincount(inv, minlength=nb)
    done = np.zeros(nb, dtype=bool)
    held = {}
    for m in (3, 2):  # the second moment too where the nodes allow, else area and centroid
        gram = np.stack([G[:, j:j + m] for j in range(m)], axis=1)  # (nb, m, m)
        ok = ~done & (count >= m)
        ok[ok] = np.linalg.cond(gram[ok]) < 1e10
        if not ok.any():
            continue
        coef = np.zeros((nb, m))
        coef[ok] = np.linalg.solve(gram[ok], (want[:m] - have[ok, :m])[..., None])[..., 0]
        new = w[idx] + unit * (coef[inv] * px[:, :m]).sum(axis=1)
        neg = np.bincount(inv, weights=(new <= 0).astype(float), minlength=nb) > 0
        keep = ok & ~neg
        w[idx] = np.where(keep[inv], new, w[idx])
        done |= keep
        held[m] = int(keep.sum())
    log.debug("bond weights: of %d bonds %d hold their second moment, %d area and centroid "
              "only", nb, held.get(3, 0), held.get(2, 0))
    return w


def pair_contacts(name, group: DiskGroup, node_offset: int, X_table, dofs_table, pairs, law,
                  *, algorithm="modified", bond=None, bond_scale=None, search_distance=None,
                  moments=False):
    """One interface for all disk pairs ``pairs`` (P, 2) (i < j): disk i's window nodes
    toward j are slaves against disk j's window segments toward i; contact group = pair.
    Each disk takes its own class's ring and window (unequal disks: their own angles).

    ``bond``: (radius_factor, tolerance) or None; a pair whose gap
    ``|c_i - c_j| - R_i - R_j`` is within the tolerance is bonded over
    ``radius_factor * min(R_i, R_j)`` about its contact point (``R_i + gap / 2`` from
    ``c_i`` on the line of centres; scaled per pair by ``bond_scale`` (P,), the bond-size
    scatter). ``moments``: the bonded nodes' weights integrate each bond exactly to its
    second moment (:func:`_moment_weights`), else the tributary lengths cut at the bond's
    edge. Returns the interface (bonds set).
    """
    rt = group.ring_tables()
    C = group.centres
    cl = group.classes
    Rk = rt["radius"]
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    P = len(pairs)
    i, j = pairs[:, 0], pairs[:, 1]
    ci, cj = cl[i], cl[j]
    e = C[j] - C[i]
    dist = np.linalg.norm(e, axis=1)
    phi = np.arctan2(e[:, 1], e[:, 0])
    th, inr, win = rt["theta"], rt["retained"], rt["window"]
    # slave ring nodes of disk i toward j; master ring segments of disk j toward i
    s_mask = (_angle_diff(th[ci], phi[:, None]) <= win[ci][:, None]) & inr[ci]
    m_node = (_angle_diff(th[cj], phi[:, None] + np.pi) <= win[cj][:, None]) & inr[cj]
    rs = rt["segments"][cj]  # (P, n_ring_max, 2)
    m_mask = (np.take_along_axis(m_node, rs[..., 0], axis=1)
              & np.take_along_axis(m_node, rs[..., 1], axis=1) & rt["seg_valid"][cj])
    if not (s_mask.any(axis=1).all() and m_mask.any(axis=1).all()):
        raise ValueError(f"contact {name}: a pair has no window nodes (window too narrow "
                         "for the packing's directions?)")
    sp_, sk = np.nonzero(s_mask)  # pair, ring position
    mp_, mk = np.nonzero(m_mask)
    ring = rt["ring"]
    slaves = node_offset + group.table_nodes(i[sp_], ring[ci[sp_], sk])
    seg = np.stack([group.table_nodes(j[mp_], ring[cj[mp_], rs[mp_, mk, 0]]),
                    group.table_nodes(j[mp_], ring[cj[mp_], rs[mp_, mk, 1]])],
                   axis=1) + node_offset
    w = rt["weight"][ci[sp_], sk].copy()
    # neighbours of each slave along its own ring, within the same pair's window
    S = len(sp_)
    nring = rt["n_ring"][ci[sp_]]
    pos = -np.ones((P, ring.shape[1]), dtype=np.int64)
    pos[sp_, sk] = np.arange(S)
    nb = np.stack([pos[sp_, (sk - 1) % nring], pos[sp_, (sk + 1) % nring]], axis=1)
    iface = ContactInterface(name, X_table, dofs_table, slaves, w, seg, law,
                             algorithm=algorithm, search_distance=search_distance,
                             slave_neighbours=nb, slave_group=sp_, seg_group=mp_)
    if bond is not None:
        radius_factor, tol = bond
        Ri, Rj = Rk[ci], Rk[cj]
        gap = dist - (Ri + Rj)
        closed = gap <= tol
        lam = radius_factor * np.minimum(Ri, Rj) * (np.ones(P) if bond_scale is None
                                                     else np.asarray(bond_scale, float))
        cpt = C[i] + (Ri + 0.5 * gap)[:, None] * (e / dist[:, None])
        frac = _bond_fraction(X_table[slaves], cpt[sp_], w, group.thickness, lam[sp_])
        bonded = (frac > 0.0) & closed[sp_]
        iface.weights = np.where(bonded, w * frac, w)
        if moments:
            tang = np.stack([-e[:, 1], e[:, 0]], axis=1) / dist[:, None]
            iface.weights = _moment_weights(X_table[slaves], cpt[sp_], tang[sp_],
                                            iface.weights, bonded, sp_, group.thickness,
                                            lam[sp_])
        iface.bond_id = sp_
        iface.bond_frame = -(e / dist[:, None])[sp_]  # master j's outward normal toward i
        iface.set_bonds(bonded)
        iface.n_bonds = int(closed.sum())
    iface.pairs = pairs
    return iface


def platen_contacts(name, group: DiskGroup, node_offset: int, X_table, dofs_table, platens,
                    law, *, algorithm="one_pass", bond=None, search_distance=None,
                    moments=False):
    """One interface for disks against rigid platens: ``platens`` is a list of
    (platen table nodes (2,), outward normal of the platen (2,), disks (k,)); the slaves
    are those disks' window nodes facing the platen (contact group = platen). A bond is
    made for a disk whose circle touches the platen's line within the tolerance, over
    ``radius_factor * R`` of that disk; ``moments`` as for :func:`pair_contacts`."""
    rt = group.ring_tables()
    C = group.centres
    cl = group.classes
    th, inr, win, Rk = rt["theta"], rt["retained"], rt["window"], rt["radius"]
    sl, grp, seg_rows, bonded_info = [], [], [], []
    for g, (pnodes, normal, disks) in enumerate(platens):  # a few platens: set-up only
        n = np.asarray(normal, float) / np.linalg.norm(normal)
        phi = np.arctan2(-n[1], -n[0])  # from the disk centre toward the platen
        d = np.asarray(disks, dtype=np.int64)
        for k in range(group.n_classes):  # and a few size classes
            dk = d[cl[d] == k] if group.n_classes > 1 else d
            kk = np.nonzero((_angle_diff(th[k], phi) <= win[k]) & inr[k])[0]
            sl.append((np.repeat(dk, len(kk)), np.tile(kk, len(dk))))
            grp.append(np.full(len(dk) * len(kk), g))
        seg_rows.append(np.asarray(pnodes, dtype=np.int64).reshape(1, 2))
        bonded_info.append((d, n))
    dsk = np.concatenate([s[0] for s in sl])
    ks = np.concatenate([s[1] for s in sl])
    grp = np.concatenate(grp)
    ck = cl[dsk]
    slaves = node_offset + group.table_nodes(dsk, rt["ring"][ck, ks])
    w = rt["weight"][ck, ks].copy()
    nmax = rt["ring"].shape[1]
    nring = rt["n_ring"][ck]
    key = dsk * nmax + ks
    order = np.argsort(key)

    def find(k2):
        p = np.searchsorted(key[order], k2)
        p = np.clip(p, 0, len(key) - 1)
        hit = key[order][p] == k2
        return np.where(hit, order[p], -1)

    nb = np.stack([find(dsk * nmax + (ks - 1) % nring), find(dsk * nmax + (ks + 1) % nring)],
                  axis=1)
    seg = np.concatenate(seg_rows)
    iface = ContactInterface(name, X_table, dofs_table, slaves, w, seg, law,
                             algorithm=algorithm, search_distance=search_distance,
                             slave_neighbours=nb, slave_group=grp,
                             seg_group=np.arange(len(seg)))
    if bond is not None:
        radius_factor, tol = bond
        nvec = np.stack([np.asarray(bi[1]) for bi in bonded_info])[grp]  # toward the bodies
        ends = X_table[seg[grp]]  # (S, 2, 2) platen end points
        # a disk is bonded to the platen if its circle touches the platen's line within tol
        # (analytic, not the mesh's chord sag); contact point: its centre moved by R
        R = Rk[ck]
        gap = np.einsum("ij,ij->i", C[dsk] - ends[:, 0], nvec) - R
        cpt = C[dsk] - R[:, None] * nvec
        frac = _bond_fraction(X_table[slaves], cpt, w, group.thickness, radius_factor * R)
        bonded = (frac > 0.0) & (gap <= tol)
        bond_id = dsk * len(platens) + grp
        iface.weights = np.where(bonded, w * frac, w)
        if moments:
            tang = np.stack([-nvec[:, 1], nvec[:, 0]], axis=1)
            iface.weights = _moment_weights(X_table[slaves], cpt, tang, iface.weights, bonded,
                                            bond_id, group.thickness, radius_factor * R)
        iface.bond_id = bond_id
        iface.bond_frame = nvec  # the platen's normal
        iface.set_bonds(bonded)
    return iface
