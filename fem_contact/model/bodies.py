"""Elastic bodies: plane-strain linear elasticity on a scikit-fem triangle mesh.

An :class:`ElasticBody` wraps an ``skfem.MeshTri`` (straight P1 or P2 elements) or an
``skfem.MeshTri2`` (isoparametric, curved P2 elements) with named boundaries
(``mesh.boundaries``: name -> facet indices) and provides, in the conventions of
``docs/architecture.md``:

* *nodes*: P1 -> the mesh vertices; P2 -> the vertices, then one node per facet (the
  edge's midside node; for ``MeshTri2`` the mesh's own, possibly curved, p2 node);
* ``X`` (n_nodes, 2) reference coordinates and node-interleaved DOFs
  (DOF ``2*i`` = ``u_x`` of node ``i``, ``2*i + 1`` = ``u_y``);
* ``K``: the stiffness (scipy CSR, read-only, thickness included), assembled once with
  scikit-fem and shared by all bodies with the same geometry up to translation, material,
  thickness and order (module-level cache, see :func:`clear_stiffness_cache`);
* boundary queries (reference configuration, cached per boundary): nodes, straight contact
  segments oriented counter-clockwise (outward normal = right-hand normal), tributary
  weights, Dirichlet DOFs;
* post-processing: element and nodal stresses (vectorised over elements), VTK cells.

scikit-fem's ``ElementVector`` numbering is already node-interleaved for these meshes
(``Dofs`` numbers nodal DOFs as ``(n_comp, n_vertices)`` in Fortran order, then facet DOFs
the same way), but the body does not rely on that: it builds the map body DOF -> skfem DOF
from ``basis.nodal_dofs`` / ``basis.facet_dofs`` (:attr:`ElasticBody.skfem_dofs`) and
permutes if it is not the identity.
"""

from __future__ import annotations

import copy
import hashlib
import logging
import time

import numpy as np
import scipy.sparse as sp
import skfem
from skfem.models.elasticity import lame_parameters, linear_elasticity

from fem_contact.errors import CaseError, MeshError

log = logging.getLogger(__name__)

__all__ = ["ElasticBody", "clear_stiffness_cache", "stiffness_cache_size"]

# hash of (connectivity, E, nu, thickness, order) -> [(centred nodes, read-only CSR K)]:
# bodies equal up to translation share one stiffness matrix (thickness included)
_STIFFNESS_CACHE: dict[str, list[tuple[np.ndarray, sp.csr_matrix]]] = {}

# 1D Gauss-Legendre rule on [0, 1] for boundary (arc-length) integrals of P2 facets
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


def clear_stiffness_cache() -> None:
    """Forget every memoised stiffness matrix (bodies keep theirs)."""
    _STIFFNESS_CACHE.clear()


def stiffness_cache_size() -> int:
    """Number of distinct stiffness matrices currently memoised."""
    return sum(len(v) for v in _STIFFNESS_CACHE.values())


def _assemble_stiffness(basis: skfem.CellBasis, E: float, nu: float, thickness: float):
    """Plane-strain stiffness in skfem's DOF numbering (CSR, thickness included)."""
    lam, mu = lame_parameters(E, nu)  # 3D Lame parameters = plane strain
    K = skfem.asm(linear_elasticity(lam, mu), basis)
    return (thickness * K).tocsr()


def _freeze(K: sp.csr_matrix) -> sp.csr_matrix:
    K.sum_duplicates()
    K.sort_indices()
    for arr in (K.data, K.indices, K.indptr):
        arr.flags.writeable = False
    return K


def _stiffness_key(conn, E, nu, thickness, order, curved) -> str:
    """Hash of connectivity and parameters; the geometry is compared within the bucket."""
    h = hashlib.sha1()
    h.update(np.asarray([conn.shape[0], conn.shape[1], order, int(curved)]).tobytes())
    h.update(np.asarray([E, nu, thickness], dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(conn, dtype=np.int64).tobytes())
    return h.hexdigest()


def _cache_lookup(key: str, Xc: np.ndarray):
    """Memoised K of a body with connectivity/parameter hash ``key`` and centred nodes Xc.

    Geometry matches if every centred coordinate agrees to 1e-10 of the body's size: a
    tolerance rather than a hash of rounded coordinates, so that round-off of a translation
    can never straddle a rounding boundary.
    """
    tol = 1e-10 * max(float(np.abs(Xc).max()), np.finfo(float).tiny)
    for Xc_ref, K in _STIFFNESS_CACHE.get(key, ()):
        if Xc_ref.shape == Xc.shape and np.abs(Xc_ref - Xc).max() <= tol:
            return K
    return None


def _von_mises(sxx, syy, sxy, szz):
    return np.sqrt(0.5 * ((sxx - syy) ** 2 + (syy - szz) ** 2 + (szz - sxx) ** 2) + 3.0 * sxy**2)


# from this many displacement fields of one body on, ElasticBody.nodal_stresses takes them
# from its stress operator
STRESS_OPERATOR_MIN = 16


def _stress_dict(sxx, syy, sxy, szz) -> dict[str, np.ndarray]:
    return {"sigma_xx": sxx, "sigma_yy": syy, "sigma_xy": sxy, "sigma_zz": szz,
            "von_mises": _von_mises(sxx, syy, sxy, szz)}


class ElasticBody:
    """A plane-strain linear elastic body discretised with P1 or P2 triangles.

    Parameters
    ----------
    mesh: ``skfem.MeshTri`` (straight) or ``skfem.MeshTri2`` (curved, isoparametric P2);
        ``mesh.boundaries`` maps names to facet indices.
    E, nu: Young's modulus [Pa] and Poisson's ratio (plane strain, ``-1 < nu < 0.5``).
    thickness: out-of-plane thickness [m]; ``K`` and the tributary weights include it.
    order: 1 or 2; default 2 for ``MeshTri2``, 1 otherwise. ``order=1`` on a ``MeshTri2``
        uses its vertices only (straight-sided triangles).
    name: label used in messages and error keys (``bodies.<name>``).

    Attributes
    ----------
    X (n_nodes, 2), n_nodes, n_dofs, K (CSR, read-only), conn (n_elements, 3 | 6) element
    nodes in skfem's local order (vertices, then edges (0,1), (1,2), (0,2)), n_elements,
    area (n_elements,) reference element areas, skfem_dofs (n_dofs,) skfem DOF of each body
    DOF, mesh (the skfem mesh used), boundary_names.
    """

    def __init__(
        self,
        mesh,
        E: float,
        nu: float,
        thickness: float = 1.0,
        order: int | None = None,
        name: str = "body",
    ):
        self.name = str(name)
        key = f"bodies.{self.name}"
        if not isinstance(mesh, skfem.MeshTri1):
            raise MeshError(
                f"expected an skfem MeshTri or MeshTri2, got {type(mesh).__name__}", key=key
            )
        quadratic_mesh = isinstance(mesh, skfem.MeshTri2)
        if order is None:
            order = 2 if quadratic_mesh else 1
        if order not in (1, 2):
            raise CaseError(f"element order must be 1 or 2, got {order!r}", key=f"{key}.order")
        if not (np.isfinite(E) and E > 0):
            raise CaseError(f"Young's modulus must be positive, got {E!r}", key=f"{key}.E")
        if not (np.isfinite(nu) and -1.0 < nu < 0.5):
            raise CaseError(f"Poisson's ratio must be in (-1, 0.5), got {nu!r}", key=f"{key}.nu")
        if not (np.isfinite(thickness) and thickness > 0):
            raise CaseError(
                f"thickness must be positive, got {thickness!r}", key=f"{key}.thickness"
            )
        if mesh.t.shape[1] == 0:
            raise MeshError("mesh has no elements", key=key)
        tv = mesh.t
        pv = mesh.p[:, : mesh.nvertices]
        d1 = pv[:, tv[1]] - pv[:, tv[0]]
        d2 = pv[:, tv[2]] - pv[:, tv[0]]
        a2 = np.abs(d1[0] * d2[1] - d1[1] * d2[0])
        scale2 = np.maximum((d1**2).sum(0), (d2**2).sum(0))
        bad = ~(a2 > 1e-12 * scale2)
        if np.any(bad):
            raise MeshError(
                f"{int(bad.sum())} degenerate element(s), e.g. {np.flatnonzero(bad)[:5]}", key=key
            )
        boundaries = dict(mesh.boundaries or {})
        if quadratic_mesh and order == 1:
            log.info("body %s: order 1 on a quadratic mesh uses straight-sided triangles", name)
            nv = mesh.nvertices
            mesh = skfem.MeshTri1(mesh.p[:, :nv], mesh.t, _boundaries=boundaries or None,
                                 sort_t=False)
            quadratic_mesh = False
        self.mesh = mesh
        self.E = float(E)
        self.nu = float(nu)
        self.thickness = float(thickness)
        self.order = int(order)
        self.curved = bool(quadratic_mesh)

        nf = mesh.nfacets
        self._boundaries = {}
        for bname, facets in boundaries.items():
            f = np.asarray(facets).astype(np.int64).ravel()
            if f.size and (f.min() < 0 or f.max() >= nf):
                raise MeshError(
                    f"boundary {bname!r} has facet indices outside [0, {nf})",
                    key=f"{key}.boundaries.{bname}",
                )
            self._boundaries[str(bname)] = f

        # --- skfem bases: vector basis for K, scalar bases for stress evaluation
        selem = skfem.ElementTriP2() if order == 2 else skfem.ElementTriP1()
        vbasis = skfem.Basis(mesh, skfem.ElementVector(selem))
        self._basis = vbasis
        nv = mesh.nvertices
        n_nodes = nv + (nf if order == 2 else 0)
        skd = np.empty(2 * n_nodes, dtype=np.int64)
        for c in range(2):
            parts = [vbasis.nodal_dofs[c]]
            if order == 2:
                parts.append(vbasis.facet_dofs[c])
            skd[c::2] = np.concatenate(parts)
        if vbasis.N != 2 * n_nodes or np.unique(skd).size != skd.size:
            raise MeshError("unexpected scikit-fem DOF layout", key=key)  # pragma: no cover
        self.skfem_dofs = skd
        self._identity = bool(np.array_equal(skd, np.arange(skd.size)))
        inv = np.empty_like(skd)
        inv[skd] = np.arange(skd.size)
        # element connectivity in body node numbering, skfem's local node order
        self.conn = np.ascontiguousarray((inv[vbasis.element_dofs[0::2]] // 2).T)
        self.n_nodes = int(n_nodes)
        self.n_dofs = 2 * self.n_nodes
        self.n_elements = int(mesh.t.shape[1])
        if self.curved:
            X = mesh.p.T[:n_nodes]  # MeshTri2.doflocs follow ElementTriP2's Dofs order
        else:
            X = vbasis.doflocs[:, skd[0::2]].T
        self.X = np.array(X, dtype=float)

        # --- stress evaluation data (reference config, translation invariant)
        avg = skfem.Basis(mesh, selem, intorder=2)
        detJ = np.asarray(mesh.mapping().detDF(avg.X))
        if detJ.ndim == 1:
            detJ = np.broadcast_to(detJ[:, None], avg.dx.shape)
        bad = (detJ.min(axis=1) * detJ.max(axis=1) <= 0) | (np.abs(detJ).min(axis=1) == 0)
        if np.any(bad):
            raise MeshError(
                f"{int(bad.sum())} inverted curved element(s), e.g. {np.flatnonzero(bad)[:5]}",
                key=key,
            )
        self.area = avg.dx.sum(axis=1)
        self._w_avg = avg.dx / self.area[:, None]  # (nel, nq)
        self._dN_avg = self._grads(avg)  # (nel, nq, nloc, 2)
        nodal_q = (np.asarray(selem.doflocs, dtype=float).T, np.full(len(selem.doflocs), 0.5))
        nodal = skfem.Basis(mesh, selem, quadrature=nodal_q)
        self._check_scalar_layout(avg)
        self._dN_nodal = self._grads(nodal)  # (nel, nloc, nloc, 2)
        wsum = np.bincount(
            self.conn.ravel(), np.repeat(self.area, self.conn.shape[1]), minlength=n_nodes
        )
        self._node_wsum = np.where(wsum > 0, wsum, 1.0)
        self._stress_op = None  # stress_operator(), made on first use

        # --- stiffness, memoised
        self._cache_key = _stiffness_key(
            self.conn, self.E, self.nu, self.thickness, self.order, self.curved
        )
        Xc = self.X - self.X.mean(axis=0)
        K = _cache_lookup(self._cache_key, Xc)
        if K is None:
            t0 = time.perf_counter()
            K = _assemble_stiffness(vbasis, self.E, self.nu, self.thickness)
            if not self._identity:
                K = K[skd][:, skd].tocsr()
            K = _freeze(K)
            _STIFFNESS_CACHE.setdefault(self._cache_key, []).append((Xc, K))
            self.assembly_time = time.perf_counter() - t0
            log.debug(
                "body %s: assembled P%d stiffness, %d DOFs, %d nnz in %.3f s",
                name,
                order,
                self.n_dofs,
                K.nnz,
                self.assembly_time,
            )
        else:
            self.assembly_time = 0.0
            log.debug("body %s: reusing memoised stiffness (%d DOFs)", name, self.n_dofs)
        self.K = K
        self._bcache: dict[tuple, object] = {}

    # ------------------------------------------------------------------ setup helpers
    def _grads(self, sbasis):
        """Scalar shape-function gradients at the basis' points: (nel, nq, nloc, 2)."""
        g = np.stack([sbasis.basis[j][0].grad for j in range(sbasis.Nbfun)])  # (nloc,2,nel,nq)
        return np.ascontiguousarray(np.transpose(g, (2, 3, 0, 1)))

    def _check_scalar_layout(self, sbasis):
        """The scalar basis' local nodes must be the vector basis' (same Dofs pattern)."""
        nv = self.mesh.nvertices
        sd = np.empty(self.n_nodes, dtype=np.int64)
        sd[:nv] = sbasis.nodal_dofs[0]
        if self.order == 2:
            sd[nv:] = sbasis.facet_dofs[0]
        inv = np.empty_like(sd)
        inv[sd] = np.arange(sd.size)
        if not np.array_equal(inv[sbasis.element_dofs].T, self.conn):
            raise MeshError("scalar/vector DOF layouts differ", key=f"bodies.{self.name}")

    @property
    def boundary_names(self) -> list[str]:
        return sorted(self._boundaries)

    def _facets(self, name: str) -> np.ndarray:
        try:
            return self._boundaries[name]
        except KeyError:
            avail = ", ".join(self.boundary_names) or "none"
            raise MeshError(
                f"body {self.name!r} has no boundary {name!r} (available: {avail})",
                key=f"bodies.{self.name}.boundaries",
            ) from None

    def _oriented_facets(self, name: str):
        """(a, b, mid) per facet of the boundary, oriented with the body on the left."""
        ck = ("oriented", name)
        if ck in self._bcache:
            return self._bcache[ck]
        f = self._facets(name)
        m = self.mesh
        f2t = m.f2t[:, f]
        if np.any(f2t[1] != -1):
            raise MeshError(
                f"boundary {name!r} contains {int(np.sum(f2t[1] != -1))} interior facet(s); "
                "contact segments need boundary facets",
                key=f"bodies.{self.name}.boundaries.{name}",
            )
        a = m.facets[0, f].astype(np.int64)
        b = m.facets[1, f].astype(np.int64)
        tri = m.t[:, f2t[0]].astype(np.int64)
        c = tri.sum(axis=0) - a - b  # opposite vertex
        X = self.X
        ab = X[b] - X[a]
        ac = X[c] - X[a]
        flip = (ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]) < 0
        a, b = np.where(flip, b, a), np.where(flip, a, b)
        mid = m.nvertices + f if self.order == 2 else None
        # order the facets along chains (setup only, once per boundary)
        order = _chain_order(a, b)
        res = (a[order], b[order], None if mid is None else mid[order], f[order])
        self._bcache[ck] = res
        return res

    # ------------------------------------------------------------------ boundary queries
    def boundary_nodes(self, name: str) -> np.ndarray:
        """Sorted node indices on the named boundary (P2: with midside nodes)."""
        f = self._facets(name)
        nodes = [self.mesh.facets[:, f].ravel()]
        if self.order == 2:
            nodes.append(self.mesh.nvertices + f)
        return np.unique(np.concatenate(nodes).astype(np.int64))

    def boundary_segments(self, name: str) -> np.ndarray:
        """(m, 2) node pairs of straight segments, counter-clockwise around the body.

        The body lies on the left of each segment, so its outward normal is
        ``(t_y, -t_x)``. A P2 facet gives (vertex, midside) and (midside, vertex). Segments
        are ordered along the boundary's chains (consecutive segments share a node).
        """
        a, b, mid, _ = self._oriented_facets(name)
        if mid is None:
            seg = np.column_stack((a, b))
        else:
            seg = np.column_stack((a, mid, mid, b)).reshape(-1, 2)
        return seg.copy()

    def tributary_weights(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(nodes, w): nodal weights [m^2] integrating a uniform traction on the boundary.

        ``w_i = t * int N_i ds`` over the named boundary in the reference configuration:
        P1 -> half the adjacent facet lengths; straight P2 facets -> length x (1/6, 2/3, 1/6);
        curved (``MeshTri2``) facets -> the same integral along the quadratic geometry by
        8-point Gauss quadrature. ``w.sum()`` is the boundary length times the thickness.
        """
        ck = ("weights", name)
        if ck not in self._bcache:
            f = self._facets(name)
            m = self.mesh
            X = self.X
            a = m.facets[0, f].astype(np.int64)
            b = m.facets[1, f].astype(np.int64)
            if self.order == 1:
                L = np.linalg.norm(X[b] - X[a], axis=1)
                idx = np.concatenate((a, b))
                val = np.concatenate((0.5 * L, 0.5 * L))
            else:
                c = m.nvertices + f
                s = _GL_X[:, None, None]
                # x(s) = N_a xa + N_c xc + N_b xb, N_a = (1-s)(1-2s), N_c = 4s(1-s), N_b = s(2s-1)
                dx = (4 * s - 3) * X[a] + (4 - 8 * s) * X[c] + (4 * s - 1) * X[b]  # (nq, m, 2)
                J = np.linalg.norm(dx, axis=2)  # (nq, m)
                sq = _GL_X[:, None]
                Na, Nc, Nb = (1 - sq) * (1 - 2 * sq), 4 * sq * (1 - sq), sq * (2 * sq - 1)
                wJ = _GL_W[:, None] * J
                idx = np.concatenate((a, c, b))
                val = np.concatenate(((Na * wJ).sum(0), (Nc * wJ).sum(0), (Nb * wJ).sum(0)))
            w = np.bincount(idx, val * self.thickness, minlength=self.n_nodes)
            nodes = self.boundary_nodes(name)
            self._bcache[ck] = (nodes, w[nodes])
        nodes, w = self._bcache[ck]
        return nodes.copy(), w.copy()

    def dirichlet_dofs(self, boundary: str, comp: int) -> np.ndarray:
        """Sorted local DOFs of component ``comp`` (0 = x, 1 = y) on the named boundary."""
        if comp not in (0, 1) or isinstance(comp, bool):
            raise MeshError(
                f"displacement component must be 0 (x) or 1 (y), got {comp!r}",
                key=f"bodies.{self.name}.boundaries.{boundary}",
            )
        return 2 * self.boundary_nodes(boundary) + int(comp)

    # ------------------------------------------------------------------ mechanics
    def internal_force(self, u: np.ndarray) -> np.ndarray:
        """Internal force ``K @ u`` [N] (node-interleaved)."""
        return self.K @ u

    def strain_energy(self, u: np.ndarray) -> float:
        """Strain energy ``u.K.u / 2`` [J]."""
        return 0.5 * float(u @ (self.K @ u))

    def _stress_at(self, u: np.ndarray, dN: np.ndarray):
        """Stress components at the points of dN (nel, nq, nloc, 2): each (nel, nq)."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.n_dofs,):
            raise ValueError(f"displacement must have shape ({self.n_dofs},), got {u.shape}")
        Ue = u.reshape(-1, 2)[self.conn]  # (nel, nloc, 2)
        return self._hooke(np.einsum("eja,eqjb->eqab", Ue, dN))  # du_a/dx_b

    def _hooke(self, G):
        """Plane-strain stresses (sxx, syy, sxy, szz) of displacement gradients G
        (..., 2, 2), ``G[..., a, b] = du_a/dx_b``."""
        exx, eyy = G[..., 0, 0], G[..., 1, 1]
        gxy = G[..., 0, 1] + G[..., 1, 0]
        lam, mu = lame_parameters(self.E, self.nu)
        tr = exx + eyy
        return lam * tr + 2 * mu * exx, lam * tr + 2 * mu * eyy, mu * gxy, lam * tr

    def stress(self, u: np.ndarray) -> dict[str, np.ndarray]:
        """Element-averaged plane-strain stresses, each (n_elements,) [Pa].

        Keys: sigma_xx, sigma_yy, sigma_xy, sigma_zz (= nu (sigma_xx + sigma_yy)), von_mises.
        """
        comps = self._stress_at(u, self._dN_avg)
        return _stress_dict(*((c * self._w_avg).sum(axis=1) for c in comps))

    def nodal_stress(self, u: np.ndarray) -> dict[str, np.ndarray]:
        """Nodal stresses, each (n_nodes,) [Pa]: each element's stress at its own nodes,
        averaged over the elements around a node with area weights; von_mises is computed
        from the averaged components."""
        comps = self._stress_at(u, self._dN_nodal)  # (nel, nloc) each
        idx = self.conn.ravel()
        wa = self.area[:, None]
        return _stress_dict(*(
            np.bincount(idx, (c * wa).ravel(), minlength=self.n_nodes) / self._node_wsum
            for c in comps
        ))

    def nodal_stresses(self, ud) -> dict[str, np.ndarray]:
        """:meth:`nodal_stress` of N displacement fields ``ud`` (N, n_nodes, 2) at once, each
        (N n_nodes,): from STRESS_OPERATOR_MIN fields on by the body's stress operator
        (:meth:`stress_operator`: one matrix product per component; 1250 condensed disks'
        snapshot 0.21 -> 0.02 s, equal to 5e-16), else element by element."""
        if ud.shape[0] >= STRESS_OPERATOR_MIN:
            op = self.stress_operator()
            u2 = ud.reshape(ud.shape[0], -1)
            return _stress_dict(*((u2 @ op[c]).reshape(-1) for c in range(4)))
        return self._nodal_stresses_by_elements(ud)

    def stress_operator(self) -> np.ndarray:
        """(4, 2 n, n): the nodal stresses sigma_xx, sigma_yy, sigma_xy, sigma_zz of a
        displacement field (2 n values, node-major), linear in it: the element-by-element
        answer for the 2 n unit fields, made once."""
        if self._stress_op is None:
            n = self.n_nodes
            st = self._nodal_stresses_by_elements(np.eye(2 * n).reshape(2 * n, n, 2))
            self._stress_op = np.stack([st[k].reshape(2 * n, n) for k in
                                        ("sigma_xx", "sigma_yy", "sigma_xy", "sigma_zz")])
        return self._stress_op

    def _nodal_stresses_by_elements(self, ud):
        """:meth:`nodal_stresses` by elements: gradients, Hooke's law, area-weighted nodal
        averages, vectorised over fields and elements."""
        N, n = ud.shape[0], self.n_nodes
        G = np.einsum("neja,eqjb->neqab", ud[:, self.conn], self._dN_nodal)
        idx = (self.conn.ravel()[None, :] + n * np.arange(N)[:, None]).ravel()
        wa = self.area[None, :, None]
        wsum = np.tile(self._node_wsum, N)
        return _stress_dict(*(np.bincount(idx, (c * wa).ravel(), minlength=N * n) / wsum
                              for c in self._hooke(G)))

    # ------------------------------------------------------------------ output / copies
    def vtk_cells(self) -> tuple[str, np.ndarray]:
        """(cell_type, connectivity) in body node numbering, counter-clockwise cells:
        "triangle" (n_el, 3) for P1, "triangle6" (n_el, 6) for P2 (VTK order: vertices,
        then the midside nodes of edges (0,1), (1,2), (2,0))."""
        conn = self.conn
        X = self.X
        d1 = X[conn[:, 1]] - X[conn[:, 0]]
        d2 = X[conn[:, 2]] - X[conn[:, 0]]
        cw = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) < 0
        if self.order == 1:
            perm = np.array([0, 2, 1])
            cell = "triangle"
        else:
            # skfem local edges: 3 = (0,1), 4 = (1,2), 5 = (0,2); reversed: (0,2), (2,1), (1,0)
            perm = np.array([0, 2, 1, 5, 4, 3])
            cell = "triangle6"
        out = conn.copy()
        out[cw] = conn[cw][:, perm]
        return cell, out

    def translated(self, offset, name: str | None = None) -> ElasticBody:
        """A copy with ``X`` shifted by ``offset`` (2,), sharing ``K`` and all reference data."""
        offset = np.asarray(offset, dtype=float).reshape(2)
        new = copy.copy(self)
        new.X = self.X + offset
        new.mesh = self.mesh.translated(offset)
        new._basis = None  # rebuilt on demand for the translated mesh
        new.assembly_time = 0.0
        if name is not None:
            new.name = str(name)
        return new

    @property
    def basis(self) -> skfem.CellBasis:
        """The skfem vector basis of :attr:`mesh` (skfem DOF numbering, see skfem_dofs)."""
        if self._basis is None:
            selem = skfem.ElementTriP2() if self.order == 2 else skfem.ElementTriP1()
            self._basis = skfem.Basis(self.mesh, skfem.ElementVector(selem))
        return self._basis

    def to_skfem(self, u: np.ndarray) -> np.ndarray:
        """Body (node-interleaved) vector -> skfem DOF numbering."""
        out = np.empty_like(np.asarray(u))
        out[self.skfem_dofs] = u
        return out

    def from_skfem(self, u_sk: np.ndarray) -> np.ndarray:
        """skfem DOF numbering -> body (node-interleaved) vector."""
        return np.asarray(u_sk)[self.skfem_dofs]

    def __repr__(self) -> str:
        kind = "curved P2" if self.curved else f"P{self.order}"
        return (
            f"ElasticBody({self.name!r}, {kind}, {self.n_nodes} nodes, {self.n_elements} "
            f"elements, E={self.E:g}, nu={self.nu:g}, t={self.thickness:g})"
        )


def _chain_order(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Order of oriented edges a->b along chains: open chains from their start, then loops.

    Falls back to the given order if some node has more than one outgoing edge (a boundary
    touching itself at a vertex). Setup-time only.
    """
    m = a.size
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    if np.unique(a).size != m or np.unique(b).size != m:
        log.debug("boundary with a pinch node: segments kept in facet order")
        return np.arange(m)
    nxt_of_node = {int(n): i for i, n in enumerate(a)}
    starts = sorted(set(range(m)) - {nxt_of_node[int(n)] for n in b if int(n) in nxt_of_node})
    seen = np.zeros(m, dtype=bool)
    order: list[int] = []

    def walk(i):
        while i is not None and not seen[i]:
            seen[i] = True
            order.append(i)
            i = nxt_of_node.get(int(b[i]))

    for s in starts:
        walk(s)
    for i in np.argsort(a, kind="stable"):  # remaining closed loops, from their lowest node
        if not seen[i]:
            walk(int(i))
    return np.asarray(order, dtype=np.int64)
