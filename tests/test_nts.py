"""Verification ladder rung 2: the NTS element (DESIGN 4).

Residual = gradient of the penalty energy (frictionless); tangent = central finite
differences at generic configurations, for tilted and rotated segments, near and across
segment ends; stick and slip; the interface-level assembly (one-pass and modified).
"""

import numpy as np
import pytest
import scipy.sparse as sp

from fem_contact.kernels import nts
from fem_contact.kernels.laws import CoulombPenalty, FrictionlessPenalty
from fem_contact.model.scene import Platen, Scene

H = 1e-7


def _random_pairs(rng, n, xi_range=(0.1, 0.9), gap=(-0.05, -0.01)):
    """Slave nodes slightly penetrating random tilted segments, projection in xi_range."""
    ang = rng.uniform(0, 2 * np.pi, n)
    L = rng.uniform(0.5, 2.0, n)
    t = np.stack([np.cos(ang), np.sin(ang)], 1)
    nrm = np.stack([t[:, 1], -t[:, 0]], 1)
    x1 = rng.normal(size=(n, 2))
    x2 = x1 + L[:, None] * t
    xi = rng.uniform(*xi_range, n)
    g = rng.uniform(*gap, n)
    xs = x1 + (xi * L)[:, None] * t + g[:, None] * nrm
    return np.concatenate([xs, x1, x2], 1)


def _split(u):
    return u[:, 0:2], u[:, 2:4], u[:, 4:6]


def _element(u, law, xi_ref, state, area=0.3):
    kin = nts.kinematics(*_split(u), xi_ref)
    eps_n = -kin.g / law.l_n
    eps_t = state["eps_t"] + kin.s / law.l_t
    out = law.update(eps_n, eps_t, state)
    return nts.element_vectors(kin, out.sigma_n, out.tau, out.D, np.full(len(u), area),
                               law.l_n, law.l_t), out


def _fd_jac(fun, u, h=H):
    n = u.shape[0]
    J = np.zeros((n, 6, 6))
    for j in range(6):
        up, um = u.copy(), u.copy()
        up[:, j] += h
        um[:, j] -= h
        J[:, :, j] = (fun(up) - fun(um)) / (2 * h)
    return J


@pytest.mark.parametrize("xi_range", [(0.1, 0.9), (-0.02, 0.02), (0.98, 1.03)],
                         ids=["generic", "near_start", "across_end"])
def test_kinematics_derivatives_fd(xi_range):
    rng = np.random.default_rng(1)
    u = _random_pairs(rng, 20, xi_range)
    xi_ref = rng.uniform(0, 1, 20)
    k = nts.kinematics(*_split(u), xi_ref)
    for f, grad, hess in [("g", "dg", "d2g"), ("s", "ds", "d2s"), ("xi", None, None)]:
        def val(v, f=f):
            return getattr(nts.kinematics(*_split(v), xi_ref), f)
        G = np.stack([(val(u + H * e) - val(u - H * e)) / (2 * H)
                      for e in np.eye(6)[:, None, :]], axis=1)
        if grad is None:
            continue
        assert np.allclose(G, getattr(k, grad), atol=1e-6), f
        Hfd = _fd_jac(lambda v, grad=grad: getattr(nts.kinematics(*_split(v), xi_ref), grad), u)
        assert np.allclose(Hfd, getattr(k, hess), atol=1e-5), f


def test_gap_and_projection_values():
    xs = np.array([[0.25, -0.1]])
    x1 = np.array([[0.0, 0.0]])
    x2 = np.array([[1.0, 0.0]])  # normal of a left-to-right segment points down (-y)
    k = nts.kinematics(xs, x1, x2, np.array([0.0]))
    assert k.xi[0] == pytest.approx(0.25)
    assert k.g[0] == pytest.approx(0.1)  # on the normal's side: open
    assert np.allclose(k.normal[0], [0.0, -1.0])
    assert k.s[0] == pytest.approx(0.25)


def test_frictionless_residual_is_energy_gradient():
    rng = np.random.default_rng(2)
    u = _random_pairs(rng, 30)
    law = FrictionlessPenalty(E_n=1e3)
    st = law.initial_state(30)
    area = 0.3

    def energy(v):
        g = nts.kinematics(*_split(v), np.zeros(30)).g
        return area * 0.5 * law.E_n * np.minimum(g, 0.0) ** 2

    (res, _), _ = _element(u, law, np.zeros(30), st, area)
    G = np.stack([(energy(u + H * e) - energy(u - H * e)) / (2 * H)
                  for e in np.eye(6)[:, None, :]], axis=1)
    assert np.allclose(res, G, rtol=1e-6, atol=1e-6 * np.abs(res).max())


@pytest.mark.parametrize("branch", ["frictionless", "stick", "slip_pos", "slip_neg"])
def test_element_tangent_fd(branch):
    rng = np.random.default_rng(3)
    n = 25
    u = _random_pairs(rng, n)
    if branch == "frictionless":
        law = FrictionlessPenalty(E_n=1e3)
        xi_ref = rng.uniform(0, 1, n)
    else:
        law = CoulombPenalty(E_n=1e3, E_t=2e3, mu=0.4)
        kin = nts.kinematics(*_split(u), np.zeros(n))
        if branch == "stick":  # tiny slip: |tau| well below mu sigma
            xi_ref = kin.xi + 1e-4 * rng.choice([-1, 1], n)
        else:  # large slip of a chosen sign
            sgn = 1.0 if branch == "slip_pos" else -1.0
            xi_ref = kin.xi - sgn * rng.uniform(0.2, 0.4, n)
    st = law.initial_state(n)
    (res, K), out = _element(u, law, xi_ref, st)
    slipping = (out.flags & 2).astype(bool)
    if branch == "stick":
        assert not slipping.any()
    elif branch.startswith("slip"):
        assert slipping.all()
    J = _fd_jac(lambda v: _element(v, law, xi_ref, st)[0][0], u)
    assert np.allclose(K, J, rtol=1e-5, atol=1e-5 * np.abs(K).max())
    if branch.startswith("slip"):
        assert not np.allclose(K, np.transpose(K, (0, 2, 1)))  # unsymmetric


class SurfaceBody:
    """A stand-in body: a polyline surface with a small spring stiffness (tests only)."""

    def __init__(self, pts, closed=False, k=0.0):
        self.X = np.asarray(pts, float)
        self.n_nodes = len(pts)
        self.n_dofs = 2 * len(pts)
        self.K = sp.identity(self.n_dofs, format="csr") * k
        idx = np.arange(len(pts))
        self.segs = np.stack([idx[:-1], idx[1:]], 1)
        if closed:
            self.segs = np.vstack([self.segs, [[len(pts) - 1, 0]]])

    def boundary_segments(self, name):
        return self.segs

    def tributary_weights(self, name):
        L = np.linalg.norm(self.X[self.segs[:, 1]] - self.X[self.segs[:, 0]], axis=1)
        w = np.bincount(self.segs.ravel(), weights=np.repeat(L / 2, 2), minlength=self.n_nodes)
        nodes = np.unique(self.segs)
        return nodes, w[nodes]


def _two_surfaces(algorithm, law, curved=False):
    rng = np.random.default_rng(4)
    # master: a bottom surface traversed right-to-left so its normal points up (+y)
    xm = np.sort(rng.uniform(-1, 1, 9))[::-1]
    xm[0], xm[-1] = 1.2, -1.2
    ym = 0.05 * np.sin(3 * xm) if curved else np.zeros_like(xm)
    master = SurfaceBody(np.stack([xm, ym], 1))
    # slave: a top surface traversed left-to-right (normal down), slightly penetrating
    xs = np.sort(rng.uniform(-0.9, 0.9, 7))
    ys = (0.05 * np.sin(3 * xs) if curved else 0.0) - 0.01 + 0.003 * rng.normal(size=7)
    slave = SurfaceBody(np.stack([xs, ys], 1))
    sc = Scene(bodies=[slave, master], body_names=["s", "m"])
    sc.finalise()
    sc.add_contact("c", law, ("s", "top"), ("m", "top"), algorithm=algorithm,
                   search_distance=0.5)
    return sc


def _fd_global(sc, U, h):
    """Central finite differences of a scene's assembled residual, (n_dofs, n_dofs)."""
    J = np.zeros((sc.n_dofs, sc.n_dofs))
    for j in range(sc.n_dofs):
        e = np.zeros(sc.n_dofs)
        e[j] = h
        J[:, j] = (sc.residual(U + e, tangent=False)[0]
                   - sc.residual(U - e, tangent=False)[0]) / (2 * h)
    return J


@pytest.mark.parametrize("algorithm", ["one_pass", "modified"])
@pytest.mark.parametrize("lawname", ["frictionless", "coulomb"])
@pytest.mark.parametrize("curved", [False, True])
def test_interface_tangent_fd(algorithm, lawname, curved):
    """Global assembled tangent of an interface equals FD of its assembled residual."""
    law = (FrictionlessPenalty(E_n=1e3) if lawname == "frictionless"
           else CoulombPenalty(E_n=1e3, E_t=5e2, mu=0.3))
    sc = _two_surfaces(algorithm, law, curved)
    U0 = np.zeros(sc.n_dofs)
    sc.begin_step(U0)
    rng = np.random.default_rng(5)
    U = 1e-3 * rng.normal(size=sc.n_dofs)
    U[0:sc.bodies[0].n_dofs:2] += 0.02  # slide the slave to the right: some nodes slip
    R, K, _ = sc.residual(U)
    K = K.toarray()
    assert np.abs(R).max() > 0
    J = _fd_global(sc, U, 1e-7)
    assert np.allclose(K, J, rtol=1e-5, atol=1e-6 * np.abs(K).max())


def test_platen_master_is_rigid_translation():
    """A platen's two end nodes share its DOFs: forces sum to the platen's resultant."""
    slave = SurfaceBody([[-0.5, 0.01], [0.0, 0.012], [0.5, 0.01]])
    sc = Scene(bodies=[slave], body_names=["s"],
               platens=[Platen("p", (0.0, 0.0), (0.0, -1.0), 4.0)])
    sc.finalise()
    # the platen (y = 0, normal pointing down toward the body) is penetrated by ~0.01
    sc.add_contact("c", FrictionlessPenalty(E_n=1e4), ("s", "top"), "p", algorithm="one_pass")
    U = np.zeros(sc.n_dofs)
    sc.begin_step(U)
    R, K, _ = sc.residual(U)
    pd = sc.platen_dofs("p")
    sd = sc.body_dofs("s")
    # action = reaction: the platen's resultant balances the slave nodes' forces
    assert R[pd[1]] == pytest.approx(-R[sd[1::2]].sum())
    assert R[sd[1::2]].sum() > 0  # internal force: the slave is pushed down (-y)
    assert R[pd[1]] < 0


@pytest.mark.parametrize("algorithm", ["one_pass", "modified"])
def test_bonded_interface_tangent_fd(algorithm):
    """Intact bonds use the fixed bond frame: assembled tangent = FD, elastic and yielding."""
    from fem_contact.kernels.elastoplastic import ElastoPlastic

    law = ElastoPlastic.from_paper("micro")
    sc = _two_surfaces(algorithm, law, curved=True)
    iface = sc.interfaces[0]
    iface.set_bonds(np.ones(len(iface.slaves), dtype=bool))
    assert iface.bonded.any() and np.any(iface.bond_n != 0)
    U0 = np.zeros(sc.n_dofs)
    sc.begin_step(U0)
    rng = np.random.default_rng(7)
    for scale in (1e-9, 1e-7):  # elastic, then yielding (contact displacement ~ 6e-8 m)
        U = scale * rng.normal(size=sc.n_dofs)
        R, K, _ = sc.residual(U)
        flags = iface.last.law.flags
        K = K.toarray()
        J = _fd_global(sc, U, 1e-12 if scale < 1e-8 else 1e-11)
        assert np.allclose(K, J, rtol=1e-4, atol=1e-5 * np.abs(K).max()), scale
        if scale > 1e-8:
            assert np.any(flags & 4)  # some bond yielded in the normal direction


@pytest.mark.parametrize("algorithm", ["one_pass", "modified"])
def test_partly_bonded_interface_tangent_fd(algorithm):
    """Bonded nodes (fixed frames, no search) and unbonded ones (searched, projected) in
    one evaluation: the assembled tangent of both kinds of pairs together = FD."""
    from fem_contact.kernels.elastoplastic import ElastoPlastic

    law = ElastoPlastic.from_paper("micro")
    sc = _two_surfaces(algorithm, law, curved=False)
    iface = sc.interfaces[0]
    bonded = np.arange(len(iface.slaves)) % 2 == 0
    iface.set_bonds(bonded)
    g_ref = iface.initial_gaps()
    sc.begin_step(np.zeros(sc.n_dofs))
    rng = np.random.default_rng(8)
    U = 1e-9 * rng.normal(size=sc.n_dofs)
    U[0:sc.bodies[0].n_dofs:2] += 2e-9  # the slave slides a little
    # the unbonded nodes lifted to just touch the (flat, normal +y) master
    U[sc.dofs[iface.slaves[~bonded], 1]] += -g_ref[~bonded] - 3e-8
    R, K, _ = sc.residual(U)
    ev = iface.last
    in_pairs = np.zeros(len(iface.slaves), dtype=bool)
    in_pairs[ev.pair_slave] = True
    assert in_pairs[bonded].all() and in_pairs[~bonded].any()
    free_pairs = ~bonded[ev.pair_slave]
    assert np.all(ev.law.sigma_n[free_pairs] > 0)  # the unbonded pairs carry load
    J = _fd_global(sc, U, 1e-11)
    K = K.toarray()
    assert np.allclose(K, J, rtol=1e-4, atol=1e-5 * np.abs(K).max())


def test_compiled_fixed_frame_tangents_are_element_vectors_bit_for_bit():
    """elastoplastic_jit.fixed_frame_tangents (the formed bonds' tangents): the tangents
    of nts.element_vectors for pairs with fixed frames, bit for bit, for a subset of the
    pairs, a general D (all four entries, signed zeros, a NaN) and per-pair weights."""
    from fem_contact.kernels import elastoplastic_jit as jit

    if not jit.AVAILABLE:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(11)
    m = 40
    dg, ds = rng.standard_normal((m, 6)), rng.standard_normal((m, 6))
    D = rng.standard_normal((m, 2, 2)) * 1e9
    D[3] = [[-0.0, 0.0], [0.0, -0.0]]
    D[5, 0, 1] = np.nan
    w = rng.random(m) * 1e-7
    a = np.sort(rng.choice(m, 17, replace=False))
    kin = nts.Kinematics(np.zeros(len(a)), np.zeros(len(a)), np.zeros(len(a)),
                         np.zeros((len(a), 2)), np.zeros((len(a), 2)), np.ones(len(a)),
                         dg[a], ds[a], np.zeros((0, 6, 6)), np.zeros((0, 6, 6)),
                         fixed=np.ones(len(a), dtype=bool))
    sn, tau = rng.standard_normal(len(a)), rng.standard_normal(len(a))
    want = nts.element_vectors(kin, sn, tau, D[a], w[a], 2.5e-4, 1.5e-4)[1]
    got = jit.fixed_frame_tangents(a, dg, ds, D, w, 2.5e-4, 1.5e-4)
    assert got.shape == want.shape
    assert np.array_equal(got.view(np.uint64), want.view(np.uint64))
