"""Tests of fem_contact.model.bodies.ElasticBody (plane-strain P1 / P2 / curved P2)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spl
import skfem
from skfem.models.elasticity import lame_parameters, linear_elasticity

from fem_contact.errors import CaseError, MeshError
from fem_contact.model import bodies
from fem_contact.model.bodies import ElasticBody

E, NU, T = 2.0e9, 0.3, 0.05


# ---------------------------------------------------------------------- meshes
def block(nx=6, ny=4, Lx=2.0, Ly=1.0, distort=0.0, seed=0):
    m = skfem.MeshTri.init_tensor(np.linspace(0, Lx, nx + 1), np.linspace(0, Ly, ny + 1))
    if distort:
        p = m.p.copy()
        rng = np.random.default_rng(seed)
        inner = m.interior_nodes()
        h = min(Lx / nx, Ly / ny)
        p[:, inner] += distort * h * rng.uniform(-1, 1, (2, inner.size))
        m = skfem.MeshTri(p, m.t)
    return m.with_boundaries(
        {
            "left": lambda x: np.isclose(x[0], 0.0),
            "right": lambda x: np.isclose(x[0], Lx),
            "bottom": lambda x: np.isclose(x[1], 0.0),
            "top": lambda x: np.isclose(x[1], Ly),
        }
    )


def disk2(nrefs=2, radius=1.0, centre=(0.0, 0.0)):
    """Curved quadratic disk (MeshTri2: boundary p2 nodes on the circle)."""
    m = skfem.MeshTri2.init_circle(nrefs)
    m = skfem.MeshTri2(doflocs=m.p * radius + np.asarray(centre)[:, None], t=m.t)
    return m.with_boundaries({"outer": m.boundary_facets()})


def disk1(nrefs=2):
    m = skfem.MeshTri.init_circle(nrefs)
    return m.with_boundaries({"outer": m.boundary_facets()})


def elasticity_matrix(E=E, nu=NU):
    lam, mu = lame_parameters(E, nu)
    return lam, mu


def solve_dirichlet(K, f, fixed, values):
    n = K.shape[0]
    u = np.zeros(n)
    u[fixed] = values
    free = np.setdiff1d(np.arange(n), fixed)
    rhs = f[free] - K[free][:, fixed] @ u[fixed]
    u[free] = spl.spsolve(K[free][:, free].tocsc(), rhs)
    return u


CASES = {
    "P1": lambda: ElasticBody(block(distort=0.25), E, NU, T, order=1, name="p1"),
    "P2": lambda: ElasticBody(block(distort=0.25), E, NU, T, order=2, name="p2"),
    "P2curved": lambda: ElasticBody(disk2(2), E, NU, T, name="c2"),
}


# ---------------------------------------------------------------------- layout
@pytest.mark.parametrize("case", sorted(CASES))
def test_layout_consistent_with_skfem(case):
    b = CASES[case]()
    elem = skfem.ElementTriP2() if b.order == 2 else skfem.ElementTriP1()
    basis = skfem.Basis(b.mesh, skfem.ElementVector(elem))
    lam, mu = lame_parameters(E, NU)
    K_sk = T * skfem.asm(linear_elasticity(lam, mu), basis)
    rng = np.random.default_rng(1)
    u_sk = rng.standard_normal(basis.N)
    u = b.from_skfem(u_sk)
    assert np.isclose(u @ (b.K @ u), u_sk @ (K_sk @ u_sk), rtol=1e-12)
    assert np.allclose(b.to_skfem(u), u_sk)
    # node coordinates agree with skfem's DOF locations
    assert np.allclose(basis.doflocs[:, b.skfem_dofs].T, np.repeat(b.X, 2, axis=0))
    # semantic interleaving: 2i = u_x, 2i+1 = u_y of node i
    tx = np.zeros(b.n_dofs)
    tx[0::2] = 1.0
    rot = np.zeros(b.n_dofs)
    rot[0::2], rot[1::2] = -b.X[:, 1], b.X[:, 0]
    scale = np.abs(b.K).sum()
    assert np.abs(b.K @ tx).max() < 1e-12 * scale
    assert np.abs(b.K @ rot).max() < 1e-12 * scale
    stretch = np.zeros(b.n_dofs)
    stretch[0::2] = 1e-3 * b.X[:, 0]
    assert np.abs(b.K @ stretch).max() > 1e-6 * scale * 1e-3
    assert b.n_dofs == 2 * b.n_nodes == b.K.shape[0] == b.K.shape[1]


def test_p2_nodes_vertices_then_midside():
    m = block(4, 3)
    b = ElasticBody(m, E, NU, order=2)
    nv = m.nvertices
    assert b.n_nodes == nv + m.nfacets
    assert np.allclose(b.X[:nv], m.p.T)
    assert np.allclose(b.X[nv:], 0.5 * (m.p[:, m.facets[0]] + m.p[:, m.facets[1]]).T)
    c = disk2(2)
    bc = ElasticBody(c, E, NU)
    assert bc.curved and bc.order == 2
    assert np.array_equal(bc.X, c.p.T)  # the mesh's own (curved) p2 nodes
    mid = c.nvertices + c.boundaries["outer"]
    assert np.allclose(np.linalg.norm(bc.X[mid], axis=1), 1.0)


# ---------------------------------------------------------------------- patch test
@pytest.mark.parametrize("case", sorted(CASES))
def test_patch_linear_field(case):
    b = CASES[case]()
    A = np.array([[1.0e-3, -0.4e-3], [0.7e-3, -0.6e-3]])
    u = (b.X @ A.T + np.array([0.1, -0.2])).ravel()
    r = b.internal_force(u)
    bnd = np.unique(np.concatenate([b.boundary_nodes(n) for n in b.boundary_names]))
    inner = np.setdiff1d(np.arange(b.n_nodes), bnd)
    assert inner.size > 0
    inner_dofs = np.concatenate((2 * inner, 2 * inner + 1))
    assert np.abs(r[inner_dofs]).max() < 1e-9 * np.abs(r).max()
    lam, mu = lame_parameters(E, NU)
    eps = 0.5 * (A + A.T)
    sig = lam * np.trace(eps) * np.eye(2) + 2 * mu * eps
    szz = lam * np.trace(eps)
    s = b.stress(u)
    ns = b.nodal_stress(u)
    for d in (s, ns):
        assert np.allclose(d["sigma_xx"], sig[0, 0], rtol=1e-9, atol=0)
        assert np.allclose(d["sigma_yy"], sig[1, 1], rtol=1e-9, atol=0)
        assert np.allclose(d["sigma_xy"], sig[0, 1], rtol=1e-9, atol=0)
        assert np.allclose(d["sigma_zz"], szz, rtol=1e-9, atol=0)
    assert s["sigma_xx"].shape == (b.n_elements,) and ns["sigma_xx"].shape == (b.n_nodes,)
    # energy of a uniform state
    W = 0.5 * (np.sum(sig * eps)) * b.area.sum() * T
    assert np.isclose(b.strain_energy(u), W, rtol=1e-9)


@pytest.mark.parametrize("order", [1, 2])
def test_patch_boundary_forces_equal_tributary_tractions(order):
    """K u of a uniform stress state = sum over sides of w_side (sigma . n_side)."""
    b = ElasticBody(block(distort=0.25), E, NU, T, order=order)
    A = np.array([[1.0e-3, 0.3e-3], [-0.2e-3, 0.5e-3]])
    u = (b.X @ A.T).ravel()
    lam, mu = lame_parameters(E, NU)
    eps = 0.5 * (A + A.T)
    sig = lam * np.trace(eps) * np.eye(2) + 2 * mu * eps
    f = np.zeros((b.n_nodes, 2))
    normals = {"left": (-1, 0), "right": (1, 0), "bottom": (0, -1), "top": (0, 1)}
    for side, n in normals.items():
        nodes, w = b.tributary_weights(side)
        f[nodes] += w[:, None] * (sig @ np.asarray(n, float))[None, :]
    r = b.internal_force(u).reshape(-1, 2)
    assert np.allclose(r, f, rtol=0, atol=1e-9 * np.abs(f).max())


def test_nodal_stress_uniform_exact_and_vectorised_shape():
    for b in (CASES["P1"](), CASES["P2"](), CASES["P2curved"]()):
        u = np.zeros(b.n_dofs)
        u[1::2] = -2e-3 * b.X[:, 1]
        ns = b.nodal_stress(u)
        lam, mu = lame_parameters(E, NU)
        assert np.allclose(ns["sigma_yy"], -(lam + 2 * mu) * 2e-3, rtol=1e-10)
        assert np.allclose(ns["sigma_xx"], -lam * 2e-3, rtol=1e-10)
        assert np.allclose(ns["sigma_xy"], 0.0, atol=1e-6)
        sxx, syy, szz = -lam * 2e-3, -(lam + 2 * mu) * 2e-3, -lam * 2e-3
        vm = np.sqrt(0.5 * ((sxx - syy) ** 2 + (syy - szz) ** 2 + (szz - sxx) ** 2))
        assert np.allclose(ns["von_mises"], vm, rtol=1e-9)
        assert np.allclose(b.stress(u)["von_mises"], vm, rtol=1e-9)


@pytest.mark.parametrize("n_fields", [3, bodies.STRESS_OPERATOR_MIN + 4])
def test_nodal_stresses_of_many_fields_are_each_fields_nodal_stress(n_fields):
    """ElasticBody.nodal_stresses: N random fields at once (element by element below
    STRESS_OPERATOR_MIN, by the stress operator from it on) give each field's
    nodal_stress to round-off."""
    rng = np.random.default_rng(11)
    for b in (CASES["P1"](), CASES["P2curved"]()):
        ud = 1e-3 * rng.standard_normal((n_fields, b.n_nodes, 2))
        got = b.nodal_stresses(ud)
        for k in ("sigma_xx", "sigma_yy", "sigma_xy", "sigma_zz", "von_mises"):
            want = np.concatenate([b.nodal_stress(u.ravel())[k] for u in ud])
            assert np.abs(got[k] - want).max() <= 1e-13 * np.abs(want).max(), k
    assert (b._stress_op is not None) == (n_fields >= bodies.STRESS_OPERATOR_MIN)


# ---------------------------------------------------------------------- uniaxial
@pytest.mark.parametrize("order", [1, 2])
def test_uniaxial_plane_strain(order):
    Lx, Ly = 2.0, 1.0
    b = ElasticBody(block(8, 4, Lx, Ly, distort=0.2), E, NU, T, order=order)
    d = 2e-3
    left = b.dirichlet_dofs("left", 0)
    right = b.dirichlet_dofs("right", 0)
    bottom = b.dirichlet_dofs("bottom", 1)
    fixed = np.concatenate((left, right, bottom))
    vals = np.concatenate((np.zeros(left.size), np.full(right.size, d), np.zeros(bottom.size)))
    fixed, ix = np.unique(fixed, return_index=True)
    u = solve_dirichlet(b.K, np.zeros(b.n_dofs), fixed, vals[ix])
    eps = d / Lx
    s = b.stress(u)
    sxx = E / (1 - NU**2) * eps
    assert np.allclose(s["sigma_xx"], sxx, rtol=1e-8)
    assert np.allclose(s["sigma_yy"], 0.0, atol=1e-8 * sxx)
    assert np.allclose(s["sigma_zz"], NU * sxx, rtol=1e-8)
    # lateral contraction of plane strain
    top = b.boundary_nodes("top")
    assert np.allclose(u[2 * top + 1], -NU / (1 - NU) * eps * Ly, rtol=1e-8)
    # reaction on the right = sigma_xx * Ly * t
    R = b.internal_force(u)[right].sum()
    assert np.isclose(R, sxx * Ly * T, rtol=1e-8)


# ---------------------------------------------------------------------- convergence
def _h1_error(body, u, grad_exact):
    elem = skfem.ElementTriP2() if body.order == 2 else skfem.ElementTriP1()
    basis = skfem.Basis(body.mesh, skfem.ElementVector(elem), intorder=6)
    uh = basis.interpolate(body.to_skfem(u))

    @skfem.Functional
    def err(w):
        G = grad_exact(w.x)
        return sum((w["uh"].grad[i][j] - G[i][j]) ** 2 for i in range(2) for j in range(2))

    return np.sqrt(err.assemble(basis, uh=uh))


def _manufactured():
    """u = (phi, phi), phi = sin(pi x) sin(pi y); f = -div sigma(u)."""
    lam, mu = lame_parameters(1.0, 0.3)
    pi = np.pi

    def f(x):
        phi = np.sin(pi * x[0]) * np.sin(pi * x[1])
        cc = np.cos(pi * x[0]) * np.cos(pi * x[1])
        fx = 2 * mu * pi**2 * phi + (lam + mu) * pi**2 * (phi - cc)
        return np.array([fx, fx])

    def grad(x):
        gx = pi * np.cos(pi * x[0]) * np.sin(pi * x[1])
        gy = pi * np.sin(pi * x[0]) * np.cos(pi * x[1])
        return [[gx, gy], [gx, gy]]

    return f, grad


def _solve_manufactured(body, f):
    elem = skfem.ElementTriP2() if body.order == 2 else skfem.ElementTriP1()
    basis = skfem.Basis(body.mesh, skfem.ElementVector(elem), intorder=6)

    @skfem.LinearForm
    def load(v, w):
        F = f(w.x)
        return F[0] * v[0] + F[1] * v[1]

    rhs = body.from_skfem(skfem.asm(load, basis))
    bnd = np.unique(np.concatenate([body.boundary_nodes(n) for n in body.boundary_names]))
    fixed = np.sort(np.concatenate((2 * bnd, 2 * bnd + 1)))
    return solve_dirichlet(body.K, rhs, fixed, 0.0)


def test_convergence_p2_vs_p1():
    f, grad = _manufactured()
    hs, errs = [], {1: [], 2: []}
    for n in (4, 8, 16):
        m = block(n, n, 1.0, 1.0)
        hs.append(1.0 / n)
        for order in (1, 2):
            b = ElasticBody(m, 1.0, 0.3, 1.0, order=order)
            errs[order].append(_h1_error(b, _solve_manufactured(b, f), grad))
    rate1 = np.polyfit(np.log(hs), np.log(errs[1]), 1)[0]
    rate2 = np.polyfit(np.log(hs), np.log(errs[2]), 1)[0]
    assert 0.9 < rate1 < 1.2, rate1
    assert 1.8 < rate2 < 2.3, rate2
    assert errs[2][-1] < 0.1 * errs[1][-1]


def test_convergence_curved_p2_disk():
    """Isoparametric P2 on the curved disk keeps the optimal H1 rate 2."""
    lam, mu = lame_parameters(1.0, 0.3)

    # u = (x^3 y, x y^2 + y^3): smooth, not in P2
    def f(x):
        X, Y = x
        # div sigma = mu lap u + (lam + mu) grad div u
        lap = np.array([6 * X * Y, 2 * X + 6 * Y])
        div_grad = np.array([6 * X * Y + 2 * Y, 3 * X**2 + 2 * X + 6 * Y])
        return -(mu * lap + (lam + mu) * div_grad)

    def grad(x):
        X, Y = x
        return [[3 * X**2 * Y, X**3], [Y**2, 2 * X * Y + 3 * Y**2]]

    def exact(X):
        return np.column_stack((X[:, 0] ** 3 * X[:, 1], X[:, 0] * X[:, 1] ** 2 + X[:, 1] ** 3))

    hs, errs = [], []
    for nrefs in (1, 2, 3):
        b = ElasticBody(disk2(nrefs), 1.0, 0.3, 1.0)
        elem = skfem.ElementVector(skfem.ElementTriP2())
        basis = skfem.Basis(b.mesh, elem, intorder=6)

        @skfem.LinearForm
        def load(v, w):
            F = f(w.x)
            return F[0] * v[0] + F[1] * v[1]

        rhs = b.from_skfem(skfem.asm(load, basis))
        bnd = b.boundary_nodes("outer")
        fixed = np.sort(np.concatenate((2 * bnd, 2 * bnd + 1)))
        vals = exact(b.X).ravel()[fixed]
        u = solve_dirichlet(b.K, rhs, fixed, vals)
        hs.append(2.0**-nrefs)
        errs.append(_h1_error(b, u, grad))
    rate = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert 1.8 < rate < 2.4, rate


# ---------------------------------------------------------------------- boundaries
def test_tributary_weights_sum_and_pattern():
    Lx, Ly = 2.0, 1.0
    for order in (1, 2):
        b = ElasticBody(block(6, 4, Lx, Ly, distort=0.2), E, NU, T, order=order)
        total = sum(b.tributary_weights(s)[1].sum() for s in b.boundary_names)
        assert np.isclose(total, 2 * (Lx + Ly) * T, rtol=1e-12)
        nodes, w = b.tributary_weights("top")
        assert np.array_equal(nodes, b.boundary_nodes("top"))
        assert np.isclose(w.sum(), Lx * T)
        h = Lx / 6
        mid = nodes >= b.mesh.nvertices
        if order == 1:
            assert np.allclose(np.sort(w), np.sort([h / 2, h / 2] + [h] * 5) * T)
        else:
            assert np.allclose(w[mid], 2 / 3 * h * T)
            assert np.allclose(np.sort(w[~mid]), np.sort([h / 6, h / 6] + [h / 3] * 5) * T)


def test_tributary_weights_curved_match_skfem_facet_integral():
    m = disk2(2, radius=0.5)
    b = ElasticBody(m, E, NU, T)
    nodes, w = b.tributary_weights("outer")
    fb = skfem.FacetBasis(m, skfem.ElementTriP2(), facets=m.boundaries["outer"], intorder=16)
    ref = T * skfem.asm(skfem.LinearForm(lambda v, _: v), fb)
    assert np.allclose(w, ref[nodes], rtol=0, atol=1e-12 * w.max())
    assert np.allclose(np.delete(ref, nodes), 0.0)
    # arc length of the curved boundary, far closer to the circle than the chord polygon
    arc = w.sum() / T
    L_circle = 2 * np.pi * 0.5
    f = m.boundaries["outer"]
    poly = np.linalg.norm(b.X[m.facets[0, f]] - b.X[m.facets[1, f]], axis=1).sum()
    assert abs(arc - L_circle) < 0.01 * abs(poly - L_circle)


@pytest.mark.parametrize("kind", ["P1", "P2", "curved"])
def test_disk_segments_outward_and_chained(kind):
    centre = np.array([0.3, -0.2])
    if kind == "curved":
        b = ElasticBody(disk2(2, 1.0, centre), E, NU, T)
    else:
        b = ElasticBody(disk1(2), E, NU, T, order=1 if kind == "P1" else 2).translated(centre)
    seg = b.boundary_segments("outer")
    nf = len(b.mesh.boundaries["outer"])
    assert seg.shape == (nf * b.order, 2)
    x1, x2 = b.X[seg[:, 0]], b.X[seg[:, 1]]
    t = x2 - x1
    n = np.column_stack((t[:, 1], -t[:, 0]))
    assert np.all(np.einsum("ij,ij->i", n, 0.5 * (x1 + x2) - centre) > 0)
    # one closed counter-clockwise chain
    assert np.array_equal(seg[1:, 0], seg[:-1, 1]) and seg[-1, 1] == seg[0, 0]
    area2 = np.sum(x1[:, 0] * x2[:, 1] - x2[:, 0] * x1[:, 1])
    assert area2 > 0
    assert set(seg.ravel()) == set(b.boundary_nodes("outer"))


@pytest.mark.parametrize("order", [1, 2])
def test_block_top_segments_point_up(order):
    b = ElasticBody(block(5, 3, distort=0.2), E, NU, T, order=order)
    seg = b.boundary_segments("top")
    assert seg.shape == (5 * order, 2)
    t = b.X[seg[:, 1]] - b.X[seg[:, 0]]
    n = np.column_stack((t[:, 1], -t[:, 0])) / np.linalg.norm(t, axis=1)[:, None]
    assert np.allclose(n, [0.0, 1.0])
    assert np.array_equal(seg[1:, 0], seg[:-1, 1])  # an open chain, in order
    nb = b.boundary_segments("bottom")
    tb = b.X[nb[:, 1]] - b.X[nb[:, 0]]
    assert np.all(tb[:, 0] > 0)  # CCW: bottom runs +x, outward normal -y


def test_boundary_nodes_and_dirichlet_dofs():
    m = block(4, 2)
    b1 = ElasticBody(m, E, NU, order=1)
    b2 = ElasticBody(m, E, NU, order=2)
    n1 = b1.boundary_nodes("left")
    assert np.allclose(b1.X[n1, 0], 0.0) and n1.size == 3 and np.all(np.diff(n1) > 0)
    n2 = b2.boundary_nodes("left")
    assert n2.size == 5 and np.allclose(b2.X[n2, 0], 0.0) and np.all(np.diff(n2) > 0)
    assert np.array_equal(b2.dirichlet_dofs("left", 1), 2 * n2 + 1)
    assert np.array_equal(b2.dirichlet_dofs("left", 0), 2 * n2)


# ---------------------------------------------------------------------- cache
def test_stiffness_cache_reuse(monkeypatch):
    calls = []
    real = bodies._assemble_stiffness

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(bodies, "_assemble_stiffness", counting)
    bodies.clear_stiffness_cache()
    m = block(5, 4, distort=0.2, seed=3)
    b1 = ElasticBody(m, E, NU, T, order=2, name="a")
    b2 = ElasticBody(m.translated((10.0, -3.7)), E, NU, T, order=2, name="b")
    assert len(calls) == 1 and b2.K is b1.K
    b3 = b1.translated((1.0, 2.0))
    assert len(calls) == 1 and b3.K is b1.K
    assert np.allclose(b3.X, b1.X + [1.0, 2.0]) and np.allclose(b1.X, b2.X - [10.0, -3.7])
    u = np.random.default_rng(0).standard_normal(b1.n_dofs)
    assert np.allclose(b3.stress(u)["von_mises"], b1.stress(u)["von_mises"])
    # any difference in parameters or order assembles anew
    ElasticBody(m, 1.1 * E, NU, T, order=2)
    ElasticBody(m, E, NU, 2 * T, order=2)
    ElasticBody(m, E, NU, T, order=1)
    ElasticBody(block(5, 4, distort=0.2, seed=4), E, NU, T, order=2)
    assert len(calls) == 5
    assert bodies.stiffness_cache_size() == 5
    with pytest.raises(ValueError):
        b1.K.data[0] = 0.0  # shared matrix is read-only


# ---------------------------------------------------------------------- misc
@pytest.mark.parametrize("case", sorted(CASES))
def test_vtk_cells(case):
    b = CASES[case]()
    cell, conn = b.vtk_cells()
    assert cell == ("triangle" if b.order == 1 else "triangle6")
    assert conn.shape == (b.n_elements, 3 * b.order)
    X = b.X
    d1, d2 = X[conn[:, 1]] - X[conn[:, 0]], X[conn[:, 2]] - X[conn[:, 0]]
    assert np.all(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0] > 0)
    assert np.array_equal(np.unique(conn), np.arange(b.n_nodes))
    if b.order == 2:
        for k, (i, j) in enumerate([(0, 1), (1, 2), (2, 0)]):
            mid = X[conn[:, 3 + k]]
            chord_mid = 0.5 * (X[conn[:, i]] + X[conn[:, j]])
            h = np.linalg.norm(X[conn[:, i]] - X[conn[:, j]], axis=1)
            # the node of edge (i, j): at the chord midpoint, up to the curvature sagitta
            assert np.all(np.linalg.norm(mid - chord_mid, axis=1) < 0.1 * h)
        if not b.curved:
            for k, (i, j) in enumerate([(0, 1), (1, 2), (2, 0)]):
                assert np.allclose(X[conn[:, 3 + k]], 0.5 * (X[conn[:, i]] + X[conn[:, j]]))


def test_bad_input():
    m = block(2, 2)
    b = ElasticBody(m, E, NU)
    with pytest.raises(MeshError, match="available: bottom, left, right, top"):
        b.boundary_nodes("topp")
    with pytest.raises(MeshError):
        b.boundary_segments("nope")
    with pytest.raises(MeshError):
        b.dirichlet_dofs("left", 2)
    with pytest.raises(MeshError):
        ElasticBody(skfem.MeshQuad(), E, NU)
    with pytest.raises(CaseError):
        ElasticBody(m, E, NU, order=3)
    with pytest.raises(CaseError):
        ElasticBody(m, -E, NU)
    with pytest.raises(CaseError):
        ElasticBody(m, E, 0.5)
    with pytest.raises(CaseError):
        ElasticBody(m, E, NU, thickness=0.0)
    inner = m.with_boundaries({"inner": np.setdiff1d(np.arange(m.nfacets), m.boundary_facets())})
    with pytest.raises(MeshError, match="interior facet"):
        ElasticBody(inner, E, NU).boundary_segments("inner")
    with pytest.raises(MeshError):
        ElasticBody(m.with_boundaries({"bad": np.array([m.nfacets + 3])}), E, NU)
    flat = skfem.MeshTri(np.array([[0.0, 1.0, 2.0], [0.0, 0.0, 0.0]]), np.array([[0], [1], [2]]))
    with pytest.raises(MeshError, match="degenerate"):
        ElasticBody(flat, E, NU)


def test_order1_on_quadratic_mesh_uses_vertices():
    c = disk2(2)
    b = ElasticBody(c, E, NU, T, order=1)
    assert b.order == 1 and not b.curved and b.n_nodes == c.nvertices
    assert b.boundary_names == ["outer"]
    assert np.allclose(b.X, c.p[:, : c.nvertices].T)


def test_nodal_stress_is_area_weighted_average_p1():
    b = ElasticBody(block(4, 3, distort=0.3), E, NU, T, order=1)
    u = np.random.default_rng(5).standard_normal(b.n_dofs) * 1e-3
    s = b.stress(u)["sigma_xy"]
    ns = b.nodal_stress(u)["sigma_xy"]
    for node in range(b.n_nodes):  # reference computation, loops are fine in a test
        els = np.flatnonzero((b.conn == node).any(axis=1))
        ref = np.sum(b.area[els] * s[els]) / np.sum(b.area[els])
        assert np.isclose(ns[node], ref, rtol=1e-12)
    # element areas are the triangles' areas
    X = b.X
    d1, d2 = X[b.conn[:, 1]] - X[b.conn[:, 0]], X[b.conn[:, 2]] - X[b.conn[:, 0]]
    assert np.allclose(b.area, 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]))


def test_p2_element_average_and_nodal_values_of_quadratic_field():
    """u_x = x^2: eps_xx = 2x, linear; element average = 2 x_centroid, nodal value = 2 x_node."""
    b = ElasticBody(block(4, 3, distort=0.3), E, NU, T, order=2)
    u = np.zeros(b.n_dofs)
    u[0::2] = b.X[:, 0] ** 2
    lam, mu = lame_parameters(E, NU)
    xc = b.X[b.conn[:, :3], 0].mean(axis=1)
    assert np.allclose(b.stress(u)["sigma_xx"], (lam + 2 * mu) * 2 * xc, rtol=1e-10)
    assert np.allclose(b.stress(u)["sigma_yy"], lam * 2 * xc, rtol=1e-10)
    ns = b.nodal_stress(u)  # continuous field: every element gives the same nodal value
    assert np.allclose(ns["sigma_xx"], (lam + 2 * mu) * 2 * b.X[:, 0], rtol=1e-9, atol=1e-3)
