"""Assemblies of disks: many copies of one meshed disk, as full, condensed or rigid bodies.

A :class:`DiskTemplate` is one scikit-fem disk (centred at the origin) with its boundary
ring in counter-clockwise order; every disk of an assembly is a translated copy of it, so
everything per disk (stiffness, condensation, windows) is computed once and broadcast.

A :class:`DiskGroup` is all the copies as *one* scene body (no Python loop over disks):

* ``full``: every FE node of every copy is an unknown; ``K = I_N (x) K_template``;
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
disks against rigid platens. Bonds are geometric (half-width ``lambda R`` about the
initial contact point of each pair, as in ``orchestration.build._bond``).
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem_contact.model.bodies import ElasticBody
from fem_contact.model.contact import ContactInterface

log = logging.getLogger(__name__)

BODY_MODELS = ("full", "condensed", "rigid")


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


class DiskGroup:
    """All copies of a template at ``centres`` (N, 2), as one scene body (see module doc).

    Scene protocol: ``n_nodes``, ``n_dofs``, ``X`` (the contact node table's part),
    ``K`` (constant), ``order``, ``thickness``, :meth:`node_map`, :meth:`output`.
    """

    def __init__(self, template: DiskTemplate, centres, model: str = "rigid",
                 name: str = "assembly"):
        if model not in BODY_MODELS:
            raise ValueError(f"unknown body model {model!r}; choose one of {BODY_MODELS}")
        self.template = t = template
        self.centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        self.model = model
        self.name = name
        self.order = t.body.order
        self.thickness = t.thickness
        N = len(self.centres)
        self.n_copies = N
        b = t.body
        if model == "full":
            self.local = np.arange(b.n_nodes)  # table slot -> template node
            Kt = b.K
        else:
            self.local = t.ring[t.retained_ring]
            Kt = sp.csr_matrix(t.condensation()[0]) if model == "condensed" else None
        n_loc = len(self.local)
        self.n_local = n_loc
        self.slot = -np.ones(b.n_nodes, dtype=np.int64)  # template node -> table slot
        self.slot[self.local] = np.arange(n_loc)
        Xl = b.X[self.local]
        self.X = (self.centres[:, None, :] + Xl[None, :, :]).reshape(-1, 2)
        self.n_nodes = N * n_loc
        self.n_elements = N * b.n_elements  # of the output mesh
        if model == "rigid":
            self.n_dofs = 3 * N
            self.K = sp.csr_matrix((self.n_dofs, self.n_dofs))
        else:
            self.n_dofs = 2 * self.n_nodes
            self.K = sp.kron(sp.identity(N, format="csr"), Kt, format="csr")

    # ------------------------------------------------------------------ maps
    def table_nodes(self, copies, template_nodes):
        """Group-local table node of template node(s) of copy(ies) (broadcast; -1: none)."""
        s = self.slot[np.asarray(template_nodes)]
        return np.where(s >= 0, np.asarray(copies) * self.n_local + s, -1)

    def node_map(self):
        """None (the table's DOFs are unknowns), or for rigid disks (cols, coef)
        (2 n_nodes, 2): ``u_x = u_c - theta (Y - Y_c)``, ``u_y = v_c + theta (X - X_c)``."""
        if self.model != "rigid":
            return None
        N, n = self.n_copies, self.n_local
        Xl = self.template.body.X[self.local]  # relative to the centre
        j = np.repeat(np.arange(N), n)
        cols = np.empty((2 * N * n, 2), dtype=np.int64)
        coef = np.empty((2 * N * n, 2))
        cols[0::2, 0], cols[0::2, 1] = 3 * j, 3 * j + 2
        cols[1::2, 0], cols[1::2, 1] = 3 * j + 1, 3 * j + 2
        coef[0::2, 0], coef[0::2, 1] = 1.0, -np.tile(Xl[:, 1], N)
        coef[1::2, 0], coef[1::2, 1] = 1.0, np.tile(Xl[:, 0], N)
        return cols, coef

    # ------------------------------------------------------------------ output
    def template_displacements(self, u) -> np.ndarray:
        """(N, n_template_nodes, 2) displacement of every FE node of every copy."""
        b = self.template.body
        N = self.n_copies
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

    def output(self, u):
        """(points (N n_t, 2), (cell type, connectivity), point fields) of all copies:
        displacement and stress (nodal average per disk; NaN for rigid disks)."""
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
            st = _nodal_stress_batched(b, ud)
            stress = np.stack([st["sigma_xx"], st["sigma_yy"], st["sigma_xy"],
                               st["sigma_zz"]], axis=1)
            vm = st["von_mises"]
        fields = {"displacement": ud.reshape(-1, 2), "stress": stress, "von_mises": vm}
        return pts, (ctype, cells), fields


def _nodal_stress_batched(body: ElasticBody, ud):
    """Nodal stresses (as :meth:`ElasticBody.nodal_stress`) of N displacement fields
    (N, n, 2) of one body, vectorised over copies and elements."""
    from skfem.models.elasticity import lame_parameters

    from fem_contact.model.bodies import _stress_dict

    N, n = ud.shape[0], body.n_nodes
    Ue = ud[:, body.conn]  # (N, nel, nloc, 2)
    G = np.einsum("neja,eqjb->neqab", Ue, body._dN_nodal)
    exx, eyy = G[..., 0, 0], G[..., 1, 1]
    gxy = G[..., 0, 1] + G[..., 1, 0]
    lam, mu = lame_parameters(body.E, body.nu)
    tr = exx + eyy
    comps = (lam * tr + 2 * mu * exx, lam * tr + 2 * mu * eyy, mu * gxy, lam * tr)
    idx = (body.conn.ravel()[None, :] + n * np.arange(N)[:, None]).ravel()
    wa = body.area[None, :, None]
    wsum = np.tile(body._node_wsum, N)
    return _stress_dict(*(np.bincount(idx, (c * wa).ravel(), minlength=N * n) / wsum
                          for c in comps))


# ---------------------------------------------------------------------------------- contacts
def _bond_fraction(Xs, centre, weights, thickness, lam_r):
    """Fraction of each slave node's tributary length inside the bond (half-width lam_r
    about ``centre``): the bonded area is 2 lam_r t whatever the mesh."""
    dist = np.linalg.norm(Xs - centre, axis=1)
    L = weights / thickness
    return np.clip((lam_r - (dist - 0.5 * L)) / L, 0.0, 1.0)


def pair_contacts(name, group: DiskGroup, node_offset: int, X_table, dofs_table, pairs, law,
                  *, algorithm="modified", bond=None, bond_scale=None, search_distance=None):
    """One interface for all disk pairs ``pairs`` (P, 2) (i < j): disk i's window nodes
    toward j are slaves against disk j's window segments toward i; contact group = pair.

    ``bond``: (radius_factor, tolerance) or None; a pair whose gap is within the tolerance
    is bonded over ``radius_factor * R`` about its contact point (scaled per pair by
    ``bond_scale`` (P,), the bond-size scatter). Returns the interface (bonds set).
    """
    t = group.template
    C = group.centres
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    P = len(pairs)
    i, j = pairs[:, 0], pairs[:, 1]
    e = C[j] - C[i]
    dist = np.linalg.norm(e, axis=1)
    phi = np.arctan2(e[:, 1], e[:, 0])
    th = t.ring_theta
    inr = np.zeros(len(t.ring), dtype=bool)
    inr[t.retained_ring] = True
    # slave ring nodes of disk i toward j; master ring segments of disk j toward i
    s_mask = (_angle_diff(th[None, :], phi[:, None]) <= t.window) & inr[None, :]
    m_node = (_angle_diff(th[None, :], phi[:, None] + np.pi) <= t.window) & inr[None, :]
    rs = t.ring_segments
    m_mask = m_node[:, rs[:, 0]] & m_node[:, rs[:, 1]]
    if not (s_mask.any(axis=1).all() and m_mask.any(axis=1).all()):
        raise ValueError(f"contact {name}: a pair has no window nodes (window too narrow "
                         "for the packing's directions?)")
    sp_, sk = np.nonzero(s_mask)  # pair, ring position
    mp_, mk = np.nonzero(m_mask)
    slaves = node_offset + group.table_nodes(i[sp_], t.ring[sk])
    seg = np.stack([group.table_nodes(j[mp_], t.ring[rs[mk, 0]]),
                    group.table_nodes(j[mp_], t.ring[rs[mk, 1]])], axis=1) + node_offset
    w = t.ring_weight[sk].copy()
    # neighbours of each slave along its own ring, within the same pair's window
    S = len(sp_)
    nring = len(t.ring)
    pos = -np.ones((P, nring), dtype=np.int64)
    pos[sp_, sk] = np.arange(S)
    nb = np.stack([pos[sp_, (sk - 1) % nring], pos[sp_, (sk + 1) % nring]], axis=1)
    iface = ContactInterface(name, X_table, dofs_table, slaves, w, seg, law,
                             algorithm=algorithm, search_distance=search_distance,
                             slave_neighbours=nb, slave_group=sp_, seg_group=mp_)
    if bond is not None:
        radius_factor, tol = bond
        gap = dist - 2.0 * t.radius
        closed = gap <= tol
        lam = radius_factor * t.radius * (np.ones(P) if bond_scale is None
                                          else np.asarray(bond_scale, float))
        cpt = C[i] + (t.radius + 0.5 * gap)[:, None] * (e / dist[:, None])
        frac = _bond_fraction(X_table[slaves], cpt[sp_], w, t.thickness, lam[sp_])
        bonded = (frac > 0.0) & closed[sp_]
        iface.weights = np.where(bonded, w * frac, w)
        iface.bond_id = sp_
        iface.bond_frame = -(e / dist[:, None])[sp_]  # master j's outward normal toward i
        iface.set_bonds(bonded)
        iface.n_bonds = int(closed.sum())
    iface.pairs = pairs
    return iface


def platen_contacts(name, group: DiskGroup, node_offset: int, X_table, dofs_table, platens,
                    law, *, algorithm="one_pass", bond=None, search_distance=None):
    """One interface for disks against rigid platens: ``platens`` is a list of
    (platen table nodes (2,), outward normal of the platen (2,), disks (k,)); the slaves
    are those disks' window nodes facing the platen (contact group = platen)."""
    t = group.template
    C = group.centres
    th = t.ring_theta
    inr = np.zeros(len(t.ring), dtype=bool)
    inr[t.retained_ring] = True
    sl, grp, seg_rows, bonded_info = [], [], [], []
    for g, (pnodes, normal, disks) in enumerate(platens):  # a few platens: set-up only
        n = np.asarray(normal, float) / np.linalg.norm(normal)
        phi = np.arctan2(-n[1], -n[0])  # from the disk centre toward the platen
        mask = (_angle_diff(th, phi) <= t.window) & inr
        k = np.nonzero(mask)[0]
        d = np.asarray(disks, dtype=np.int64)
        sl.append((np.repeat(d, len(k)), np.tile(k, len(d))))
        grp.append(np.full(len(d) * len(k), g))
        seg_rows.append(np.asarray(pnodes, dtype=np.int64).reshape(1, 2))
        bonded_info.append((d, n))
    dsk = np.concatenate([s[0] for s in sl])
    ks = np.concatenate([s[1] for s in sl])
    grp = np.concatenate(grp)
    slaves = node_offset + group.table_nodes(dsk, t.ring[ks])
    w = t.ring_weight[ks].copy()
    nring = len(t.ring)
    key = dsk * nring + ks
    order = np.argsort(key)

    def find(k2):
        p = np.searchsorted(key[order], k2)
        p = np.clip(p, 0, len(key) - 1)
        hit = key[order][p] == k2
        return np.where(hit, order[p], -1)

    nb = np.stack([find(dsk * nring + (ks - 1) % nring), find(dsk * nring + (ks + 1) % nring)],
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
        gap = np.einsum("ij,ij->i", C[dsk] - ends[:, 0], nvec) - t.radius
        cpt = C[dsk] - t.radius * nvec
        frac = _bond_fraction(X_table[slaves], cpt, w, t.thickness, radius_factor * t.radius)
        bonded = (frac > 0.0) & (gap <= tol)
        iface.weights = np.where(bonded, w * frac, w)
        iface.bond_id = dsk * len(platens) + grp
        iface.bond_frame = nvec  # the platen's normal
        iface.set_bonds(bonded)
    return iface
